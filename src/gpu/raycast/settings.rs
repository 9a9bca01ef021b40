//! What a frame looks like: materials, shading, slicer planes, the render
//! settings and the specialization they select.

use super::*;

/// How one material looks.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Material {
    /// Linear RGB in [0, 1].
    pub colour: [f32; 3],
    /// Opacity at certainty ≥ `ramp_hi`, per reference step (one voxel).
    pub max_opacity: f32,
    /// Certainty where the opacity ramp starts (opacity 0 at or below).
    pub ramp_lo: f32,
    /// Certainty where the ramp reaches `max_opacity` (> `ramp_lo`).
    pub ramp_hi: f32,
    pub enabled: bool,
}

impl Material {
    /// Ramp 0.4 → 0.8 (certainty 0.5 is the classifier's decision boundary),
    /// opacity 0.5 per voxel.
    pub fn new(colour: [f32; 3]) -> Material {
        Material {
            colour,
            max_opacity: 0.5,
            ramp_lo: 0.4,
            ramp_hi: 0.8,
            enabled: true,
        }
    }

    pub(super) fn validate(&self) -> Result<(), RenderError> {
        let finite = self.colour.iter().all(|c| c.is_finite())
            && self.max_opacity.is_finite()
            && self.ramp_lo.is_finite()
            && self.ramp_hi.is_finite();
        if !finite || !(0.0..=1.0).contains(&self.max_opacity) || self.ramp_hi <= self.ramp_lo {
            return Err(RenderError::Invalid(format!(
                "material {self:?}: needs finite values, max_opacity in [0, 1] and ramp_hi > ramp_lo"
            )));
        }
        Ok(())
    }
}

/// Blinn-Phong coefficients (head light).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Shading {
    pub enabled: bool,
    pub ambient: f32,
    pub diffuse: f32,
    pub specular: f32,
    pub shininess: f32,
}

impl Default for Shading {
    fn default() -> Self {
        Shading {
            enabled: true,
            ambient: 0.3,
            diffuse: 0.7,
            specular: 0.2,
            shininess: 32.0,
        }
    }
}

/// The three axis-aligned slicer planes (the 2-D views' positions) drawn
/// into the 3-D view as greyscale planes of the data, composited where each
/// ray crosses them, in depth order with the volume's samples; clipped by the
/// box and the cutting planes like the volume.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct SlicerPlanes {
    /// Positions along x, y and z in box millimetres (0..dims × spacing).
    pub position_mm: [f32; 3],
    /// Which of the three planes are drawn.
    pub enabled: [bool; 3],
    /// Opacity of the planes (1 = opaque: hides what lies behind).
    pub opacity: f32,
    /// Raw data values shown black and white (luminance for RGB); None:
    /// the texture's full range (0..255 for u8, 0..65535 for u16, ...).
    pub window: Option<(f32, f32)>,
}

impl Default for SlicerPlanes {
    /// All three off.
    fn default() -> Self {
        SlicerPlanes {
            position_mm: [0.0; 3],
            enabled: [false; 3],
            opacity: 1.0,
            window: None,
        }
    }
}

impl SlicerPlanes {
    /// Whether any plane is drawn.
    pub fn any(&self) -> bool {
        self.enabled.iter().any(|&e| e)
    }

    pub(super) fn validate(&self) -> Result<(), RenderError> {
        let window_ok = self
            .window
            .is_none_or(|(lo, hi)| lo.is_finite() && hi.is_finite() && hi > lo);
        if !(self.position_mm.iter().all(|p| p.is_finite())
            && (0.0..=1.0).contains(&self.opacity)
            && window_ok)
        {
            return Err(RenderError::Invalid(format!(
                "slicer planes {self:?}: need finite positions, opacity in [0, 1] and a window with white > black"
            )));
        }
        Ok(())
    }
}

#[derive(Clone, Debug, PartialEq)]
pub struct RenderSettings {
    pub width: u32,
    pub height: u32,
    pub camera: OrbitCamera,
    /// Ray step in voxels of the smallest spacing (0.5 = half a voxel).
    pub step_voxels: f32,
    /// At most [`MAX_PLANES`].
    pub planes: Vec<CuttingPlane>,
    pub shading: Shading,
    /// Stop a ray once its opacity exceeds this.
    pub early_termination_alpha: f32,
    /// RGB volumes: colour from the data, opacity from the classifier.
    pub colour_from_data: bool,
    /// Slicer planes shown in 3-D (default: none).
    pub slices: SlicerPlanes,
    /// How POST reads a sample's value and six neighbours.
    pub post_fetch: PostFetch,
}

/// How a POST ray sample reads the volume at itself and its six ±1 voxel
/// neighbours. Both give the same features (the packed path interpolates
/// with full f32 weights, the sampler with the device's sub-texel
/// precision: 8 bits on lavapipe), so the choice is speed against memory.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Hash)]
pub enum PostFetch {
    /// Packed on CPU devices (lavapipe) for 8- and 16-bit scalar volumes,
    /// trilinear elsewhere.
    #[default]
    Auto,
    /// Seven trilinear lookups of the volume texture (56 texels).
    Trilinear,
    /// Eight texel fetches of the neighbourhood image
    /// (shaders/neighbourhood.comp): each texel holds a voxel and its six
    /// face neighbours, 8 bytes a voxel for 8-bit data, 16 for 16-bit,
    /// built once per volume. Falls back to trilinear for other volumes
    /// (R32F, RGB), sides within 2 of max3DImageDimension and devices
    /// without shaderStorageImageWriteWithoutFormat; [`PostFetch::Auto`]
    /// also where the image cannot be allocated.
    Packed,
}

impl Default for RenderSettings {
    fn default() -> Self {
        RenderSettings {
            width: 512,
            height: 512,
            camera: OrbitCamera::default(),
            step_voxels: 0.5,
            planes: Vec::new(),
            shading: Shading::default(),
            early_termination_alpha: 0.99,
            colour_from_data: false,
            slices: SlicerPlanes::default(),
            post_fetch: PostFetch::Auto,
        }
    }
}

impl RenderSettings {
    pub(super) fn validate(&self) -> Result<(), RenderError> {
        self.camera.validate()?;
        if self.width == 0
            || self.height == 0
            || self.width > MAX_FRAME_SIDE
            || self.height > MAX_FRAME_SIDE
        {
            return Err(RenderError::Invalid(format!(
                "frame size {}x{} (each side 1..={MAX_FRAME_SIDE})",
                self.width, self.height
            )));
        }
        // Below 1/64 voxel a 256³ ray would need > 28 000 steps.
        if !(self.step_voxels.is_finite() && self.step_voxels >= 1.0 / 64.0) {
            return Err(RenderError::Invalid(format!(
                "step {} voxels (must be ≥ 1/64)",
                self.step_voxels
            )));
        }
        if self.planes.len() > MAX_PLANES {
            return Err(RenderError::Invalid(format!(
                "{} cutting planes (at most {MAX_PLANES})",
                self.planes.len()
            )));
        }
        for p in &self.planes {
            if !(p.normal.is_finite() && p.offset_mm.is_finite() && p.normal.length() > 0.0) {
                return Err(RenderError::Invalid(format!(
                    "cutting plane {p:?}: needs a finite non-zero normal"
                )));
            }
        }
        self.slices.validate()?;
        if !(0.0..=1.0).contains(&self.early_termination_alpha) {
            return Err(RenderError::Invalid(format!(
                "early termination opacity {} (must be in [0, 1])",
                self.early_termination_alpha
            )));
        }
        Ok(())
    }
}

/// The k ≤ 8 with `shininess` = 2^k exactly, if any: the specular power by
/// k squarings instead of `pow`, which lavapipe evaluates as exp2(y log2 x)
/// (≈ 10 % of a shaded PRE frame at the default 32).
pub(super) fn specular_squarings(shininess: f32) -> u32 {
    (1..=8u32)
        .find(|&k| shininess == (1u32 << k) as f32)
        .unwrap_or(0)
}

/// First `constant_id` of [`RaySpecialization`] (0..=9 are the feature and
/// MLP constants of [`ClassifySpecialization`]).
pub(super) const RAY_SPEC_FIRST_ID: usize = 16;

impl RaySpecialization {
    pub(super) fn new(
        materials: usize,
        settings: &RenderSettings,
        colour_from_data: bool,
        skip: bool,
    ) -> Self {
        RaySpecialization {
            materials: materials.clamp(1, MAX_MATERIALS) as u32,
            shade: settings.shading.enabled.into(),
            colour_from_data: colour_from_data.into(),
            skip: skip.into(),
            step_kind: if settings.step_voxels == 1.0 {
                1
            } else if settings.step_voxels == 0.5 {
                2
            } else {
                0
            },
            slices: settings.slices.any().into(),
            specular_squarings: specular_squarings(settings.shading.shininess),
            full_normals: 0,
            packed_bits: 0,
        }
    }

    /// All specialization words, `constant_id` = index: `classify` (or
    /// zeros) at 0..=9, this block from [`RAY_SPEC_FIRST_ID`].
    pub(super) fn words(&self, classify: Option<&ClassifySpecialization>) -> Vec<u32> {
        let mut words = vec![0u32; RAY_SPEC_FIRST_ID];
        if let Some(c) = classify {
            words[..c.words().len()].copy_from_slice(c.words());
        }
        words.extend_from_slice(bytemuck::cast_slice(std::slice::from_ref(self)));
        words
    }
}
