//! The procedural default data set: a head-like phantom that a 1-D transfer
//! function cannot classify, with its ground truth and ready-made paint
//! strokes, generated deterministically from a seed.
//!
//! # Anatomy
//! All shapes are defined in normalised coordinates q ∈ [-1, 1]³ over a cubic
//! field of view of `size × min(spacing)` mm, so the anatomy is the same in
//! millimetres whatever the spacing and the same (only coarser) at smaller
//! sizes. From the inside out:
//!
//! | tissue     | truth | scalar mean | RGB mean        | what sets it apart                 |
//! |------------|-------|-------------|-----------------|------------------------------------|
//! | lesion     | 2     | 160         | (170, 110, 105) | uniform blob, overlaps brain and skull |
//! | brain      | 1     | 105         | (200, 150, 140) | strong smooth-noise texture, inside |
//! | skull      | 3     | 215         | (225, 215, 190) | thin bright shell of varying width  |
//! | scalp      | 4     | 105         | (200, 165, 125) | same mean as brain, voxel speckle   |
//! | background | 0     | 12          | (35, 50, 95)    | air (scalar) / blue gel (RGB)       |
//!
//! Brain and scalp have the same mean intensity (and the same red channel),
//! so any single intensity interval that captures the brain captures the
//! scalp too; the partial-volume rim between brain and skull passes through
//! the lesion's intensities. Position, the neighbourhood and the gradient
//! tell them apart. On top come a smooth multiplicative bias field (up to
//! about ±13 % inside the head) and additive Gaussian noise (σ = 7 scalar, 6 per
//! RGB channel), then rounding and clamping to u8. Boundaries are partial-
//! volume blended over one voxel; the truth label is the tissue at the voxel
//! centre.
//!
//! # Strokes
//! The built-in strokes are placed on the truth by
//! [`crate::paint::phantom_strokes`] (paint's module, so the data layer does
//! not depend on painting).
//!
//! Everything is a pure function of `(PhantomParams)`: voxel values come from
//! hashes of the voxel index and lattice coordinates, not from a sequential
//! generator, so the parallel fill gives identical bytes on any thread count.

use rayon::prelude::*;

use super::VoxelData;
use super::{axis_aligned_affine, check_spacing, checked_len, DType, Result, Volume, VolumeError};

/// Smallest `size` accepted: below it the skull is thinner than a voxel and
/// no stroke fits.
pub const MIN_SIZE: usize = 16;

/// Ground-truth labels of the phantom (the values stored in [`Phantom::truth`]).
/// Brain and lesion carry the numbers of the paint materials they are painted
/// as (material 1 and 2).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
#[repr(u8)]
pub enum Tissue {
    Background = 0,
    Brain = 1,
    Lesion = 2,
    Skull = 3,
    Scalp = 4,
}

impl Tissue {
    pub const ALL: [Tissue; 5] = [
        Tissue::Background,
        Tissue::Brain,
        Tissue::Lesion,
        Tissue::Skull,
        Tissue::Scalp,
    ];

    /// The truth label value.
    pub const fn label(self) -> u8 {
        self as u8
    }
}

/// What to generate.
#[derive(Debug, Clone, PartialEq)]
pub struct PhantomParams {
    /// Voxels along each axis of the smallest spacing; axes with a coarser
    /// spacing get proportionally fewer voxels (same field of view in mm).
    pub size: usize,
    pub seed: u64,
    pub spacing_mm: [f32; 3],
    /// Three-channel u8 "colour cryosection" instead of a scalar u8 volume.
    pub rgb: bool,
}

impl Default for PhantomParams {
    fn default() -> Self {
        PhantomParams {
            size: 128,
            seed: 0x5EED_2005,
            spacing_mm: [1.0, 1.0, 1.0],
            rgb: false,
        }
    }
}

/// A generated phantom: the volume, its truth on the same grid (x fastest,
/// values of [`Tissue`]) and what made it (the strokes are placed from
/// both: [`crate::paint::phantom_strokes`]).
#[derive(Debug, Clone)]
pub struct Phantom {
    pub volume: Volume,
    pub truth: Vec<u8>,
    pub params: PhantomParams,
}

impl Phantom {
    /// Voxels whose truth is `tissue`.
    pub fn truth_mask(&self, tissue: Tissue) -> Vec<bool> {
        self.truth.iter().map(|&t| t == tissue.label()).collect()
    }

    /// Voxels whose truth is any of `tissues`.
    pub fn truth_mask_any(&self, tissues: &[Tissue]) -> Vec<bool> {
        self.truth
            .iter()
            .map(|&t| tissues.iter().any(|s| s.label() == t))
            .collect()
    }

    /// Number of voxels of each tissue, indexed by label.
    pub fn tissue_counts(&self) -> [usize; 5] {
        let mut counts = [0usize; 5];
        for &t in &self.truth {
            counts[t as usize] += 1;
        }
        counts
    }
}

/// Generates the phantom. Errors for a size below [`MIN_SIZE`] along any
/// axis, an invalid spacing, or a grid above the volume size limit
/// ([`super::max_bytes`]).
pub fn generate(params: &PhantomParams) -> Result<Phantom> {
    check_spacing(params.spacing_mm.map(|s| s as f64))?;
    let dims = grid_dims(params)?;
    let channels = if params.rgb { 3 } else { 1 };
    let n_voxels = checked_len(dims, 1, DType::U8)?;
    checked_len(dims, channels, DType::U8)?;

    let geometry = Geometry::new(dims, params.spacing_mm, params.size);
    let anatomy = Anatomy::new(params.seed, &geometry);

    let slice_len = dims[0] * dims[1];
    let mut data = vec![0u8; n_voxels * channels];
    let mut truth = vec![0u8; n_voxels];
    data.par_chunks_mut(slice_len * channels)
        .zip(truth.par_chunks_mut(slice_len))
        .enumerate()
        .for_each(|(z, (data_slice, truth_slice))| {
            for y in 0..dims[1] {
                for x in 0..dims[0] {
                    let i = y * dims[0] + x;
                    let index = (z * slice_len + i) as u64;
                    let q = geometry.q_of([x, y, z]);
                    let out = &mut data_slice[i * channels..(i + 1) * channels];
                    truth_slice[i] = anatomy.voxel(q, index, out);
                }
            }
        });

    let volume = Volume::new(
        dims,
        params.spacing_mm,
        axis_aligned_affine(params.spacing_mm),
        channels,
        VoxelData::U8(data),
    )?;
    Ok(Phantom {
        volume,
        truth,
        params: params.clone(),
    })
}

/// The phantom evaluated box by box, for volumes too large to hold (a
/// 1024³ phantom streamed to a chunked store): the same bytes as
/// [`generate`] (every voxel is a pure function of its index), no strokes.
pub struct PhantomRegions {
    geometry: Geometry,
    anatomy: Anatomy,
    channels: usize,
    spacing_mm: [f32; 3],
}

impl PhantomRegions {
    pub fn new(params: &PhantomParams) -> Result<PhantomRegions> {
        check_spacing(params.spacing_mm.map(|s| s as f64))?;
        let dims = grid_dims(params)?;
        let geometry = Geometry::new(dims, params.spacing_mm, params.size);
        let anatomy = Anatomy::new(params.seed, &geometry);
        Ok(PhantomRegions {
            geometry,
            anatomy,
            channels: if params.rgb { 3 } else { 1 },
            spacing_mm: params.spacing_mm,
        })
    }

    pub fn dims(&self) -> [usize; 3] {
        self.geometry.dims
    }
    pub fn channels(&self) -> usize {
        self.channels
    }
    /// The affine [`generate`] gives the phantom.
    pub fn world_from_voxel(&self) -> glam::DMat4 {
        axis_aligned_affine(self.spacing_mm)
    }
    pub fn spacing_mm(&self) -> [f32; 3] {
        self.spacing_mm
    }

    /// Voxels (channels interleaved) and truth labels of the `size` box at
    /// `origin`, x fastest.
    ///
    /// # Panics
    /// If the box is not inside the volume.
    pub fn region(&self, origin: [usize; 3], size: [usize; 3]) -> (Vec<u8>, Vec<u8>) {
        let dims = self.geometry.dims;
        assert!(
            (0..3).all(|a| origin[a] + size[a] <= dims[a]),
            "box outside the phantom"
        );
        let ch = self.channels;
        let n: usize = size.iter().product();
        let mut data = vec![0u8; n * ch];
        let mut truth = vec![0u8; n];
        let mut i = 0;
        for z in origin[2]..origin[2] + size[2] {
            for y in origin[1]..origin[1] + size[1] {
                for x in origin[0]..origin[0] + size[0] {
                    let index = ((z * dims[1] + y) * dims[0] + x) as u64;
                    let q = self.geometry.q_of([x, y, z]);
                    truth[i] = self
                        .anatomy
                        .voxel(q, index, &mut data[i * ch..(i + 1) * ch]);
                    i += 1;
                }
            }
        }
        (data, truth)
    }
}

fn grid_dims(params: &PhantomParams) -> Result<[usize; 3]> {
    let too_small = || {
        VolumeError::Invalid(format!(
            "phantom size {} with spacing {:?} mm gives fewer than {MIN_SIZE} voxels along an axis",
            params.size, params.spacing_mm
        ))
    };
    let s_min = params
        .spacing_mm
        .iter()
        .copied()
        .fold(f32::INFINITY, f32::min) as f64;
    let mut dims = [0usize; 3];
    for (d, &s) in dims.iter_mut().zip(&params.spacing_mm) {
        *d = (params.size as f64 * s_min / s as f64).round() as usize;
        if *d < MIN_SIZE {
            return Err(too_small());
        }
    }
    Ok(dims)
}

/// Maps voxel indices to normalised coordinates.
struct Geometry {
    dims: [usize; 3],
    spacing_mm: [f32; 3],
    /// Half the field of view (mm).
    half_fov_mm: f32,
    /// One voxel (mean spacing) in normalised units: the partial-volume ramp.
    voxel_q: f32,
}

impl Geometry {
    fn new(dims: [usize; 3], spacing_mm: [f32; 3], size: usize) -> Geometry {
        let s_min = spacing_mm.iter().copied().fold(f32::INFINITY, f32::min);
        let half_fov_mm = 0.5 * size as f32 * s_min;
        let mean_spacing = spacing_mm.iter().sum::<f32>() / 3.0;
        Geometry {
            dims,
            spacing_mm,
            half_fov_mm,
            voxel_q: mean_spacing / half_fov_mm,
        }
    }

    /// Normalised coordinate of a voxel centre along `axis`.
    fn q_axis(&self, axis: usize, i: usize) -> f32 {
        let s = self.spacing_mm[axis];
        ((i as f32 + 0.5) * s - 0.5 * self.dims[axis] as f32 * s) / self.half_fov_mm
    }

    fn q_of(&self, v: [usize; 3]) -> [f32; 3] {
        [
            self.q_axis(0, v[0]),
            self.q_axis(1, v[1]),
            self.q_axis(2, v[2]),
        ]
    }
}

// Salts keep the noise fields independent of one another.
const SALT_SURFACE: u64 = 0x9E37_79B9_7F4A_7C15;
const SALT_SKULL: u64 = 0xC2B2_AE3D_27D4_EB4F;
const SALT_SCALP_WIDTH: u64 = 0x1656_67B1_9E37_79F9;
const SALT_BRAIN_TEX: u64 = 0x27D4_EB2F_1656_67C5;
const SALT_BRAIN_FINE: u64 = 0x85EB_CA77_C2B2_AE63;
const SALT_SCALP_TEX: u64 = 0xFF51_AFD7_ED55_8CCD;
const SALT_SKULL_TEX: u64 = 0xC4CE_B9FE_1A85_EC53;
const SALT_LESION: u64 = 0x2545_F491_4F6C_DD1D;
const SALT_LESION_TEX: u64 = 0x94D0_49BB_1331_11EB;
const SALT_BIAS: u64 = 0x5851_F42D_4C95_7F2D;
const SALT_NOISE: u64 = 0x1405_7B7E_F767_814F;

const BRAIN_CENTRE: [f32; 3] = [0.0, 0.0, 0.04];
const BRAIN_AXES: [f32; 3] = [0.60, 0.70, 0.56];
const LESION_RADIUS: f32 = 0.10;
const SKULL_WIDTH: f32 = 0.085;
const SCALP_WIDTH: f32 = 0.11;

/// Base value per tissue: index by `Tissue as usize`.
const SCALAR_MEANS: [[f32; 3]; 5] = [
    [12.0, 0.0, 0.0],
    [105.0, 0.0, 0.0],
    [160.0, 0.0, 0.0],
    [215.0, 0.0, 0.0],
    [105.0, 0.0, 0.0],
];
const RGB_MEANS: [[f32; 3]; 5] = [
    [35.0, 50.0, 95.0],
    [200.0, 150.0, 140.0],
    [170.0, 110.0, 105.0],
    [225.0, 215.0, 190.0],
    [200.0, 165.0, 125.0],
];
const SCALAR_NOISE_SIGMA: f32 = 7.0;
const RGB_NOISE_SIGMA: f32 = 6.0;

struct Anatomy {
    seed: u64,
    voxel_q: f32,
    lesion_centre: [f32; 3],
}

impl Anatomy {
    fn new(seed: u64, geometry: &Geometry) -> Anatomy {
        // The lesion is centred on the mid Z slice so the axial mid slice
        // shows it (and carries its strokes).
        let z_mid = geometry.q_axis(2, geometry.dims[2] / 2);
        Anatomy {
            seed,
            voxel_q: geometry.voxel_q,
            lesion_centre: [0.28, -0.22, z_mid],
        }
    }

    fn noise(&self, salt: u64, q: [f32; 3], frequency: f32) -> f32 {
        value_noise(self.seed ^ salt, q.map(|c| c * frequency))
    }

    /// Fraction of a voxel inside a surface with signed distance `sd`
    /// (negative inside): a linear ramp one voxel wide.
    fn inside(&self, sd: f32) -> f32 {
        (0.5 - sd / self.voxel_q).clamp(0.0, 1.0)
    }

    /// Writes the channel values of the voxel at `q` (linear index `index`)
    /// into `out` and returns its truth label.
    fn voxel(&self, q: [f32; 3], index: u64, out: &mut [u8]) -> u8 {
        let p = [
            q[0] - BRAIN_CENTRE[0],
            q[1] - BRAIN_CENTRE[1],
            q[2] - BRAIN_CENTRE[2],
        ];
        let sd_brain = ellipsoid_sd(p, BRAIN_AXES) + 0.025 * self.noise(SALT_SURFACE, q, 6.0);
        let skull_width = SKULL_WIDTH * (1.0 + 0.25 * self.noise(SALT_SKULL, q, 3.0));
        let scalp_width = SCALP_WIDTH * (1.0 + 0.2 * self.noise(SALT_SCALP_WIDTH, q, 2.5));
        let sd_skull_outer = sd_brain - skull_width;
        let sd_scalp_outer = sd_skull_outer - scalp_width;
        let d = [
            q[0] - self.lesion_centre[0],
            q[1] - self.lesion_centre[1],
            q[2] - self.lesion_centre[2],
        ];
        let sd_lesion = (d[0] * d[0] + d[1] * d[1] + d[2] * d[2]).sqrt() - LESION_RADIUS
            + 0.015 * self.noise(SALT_LESION, q, 10.0);

        let label = if sd_lesion < 0.0 && sd_brain < 0.0 {
            Tissue::Lesion
        } else if sd_brain < 0.0 {
            Tissue::Brain
        } else if sd_skull_outer < 0.0 {
            Tissue::Skull
        } else if sd_scalp_outer < 0.0 {
            Tissue::Scalp
        } else {
            Tissue::Background
        };

        // Nested layers composite from the outside in; textures are only
        // evaluated where their layer contributes.
        let f_scalp = self.inside(sd_scalp_outer);
        let f_skull = self.inside(sd_skull_outer);
        let f_brain = self.inside(sd_brain);
        let f_lesion = self.inside(sd_lesion).min(f_brain);
        let tex = |f: f32, t: &dyn Fn() -> f32| if f > 0.0 { t() } else { 1.0 };
        // Scalp: fat and muscle below the resolution, i.e. a speckle that is
        // independent from voxel to voxel (σ 20 % of the mean), unlike the
        // brain's smooth texture: same mean, different neighbourhood.
        let t_scalp = tex(f_scalp, &|| {
            1.0 + 0.2 * gaussian(self.seed ^ SALT_SCALP_TEX, index)
        });
        let t_skull = tex(f_skull, &|| {
            1.0 + 0.08 * self.noise(SALT_SKULL_TEX, q, 12.0)
        });
        let t_brain = tex(f_brain, &|| {
            1.0 + 0.18 * self.noise(SALT_BRAIN_TEX, q, 8.0)
                + 0.12 * self.noise(SALT_BRAIN_FINE, q, 20.0)
        });
        let t_lesion = tex(f_lesion, &|| {
            1.0 + 0.08 * self.noise(SALT_LESION_TEX, q, 15.0)
        });

        // Smooth multiplicative bias: a tilt plus a very low-frequency wobble.
        let bias = 1.0
            + 0.07 * (0.8 * q[0] + 0.6 * q[1] - 0.5 * q[2])
            + 0.06 * self.noise(SALT_BIAS, q, 1.2);

        let (means, sigma) = if out.len() == 3 {
            (&RGB_MEANS, RGB_NOISE_SIGMA)
        } else {
            (&SCALAR_MEANS, SCALAR_NOISE_SIGMA)
        };
        for (c, o) in out.iter_mut().enumerate() {
            let m = |t: Tissue| means[t as usize][c];
            let mut v = m(Tissue::Background);
            v += f_scalp * (m(Tissue::Scalp) * t_scalp - v);
            v += f_skull * (m(Tissue::Skull) * t_skull - v);
            v += f_brain * (m(Tissue::Brain) * t_brain - v);
            v += f_lesion * (m(Tissue::Lesion) * t_lesion - v);
            let noise = sigma * gaussian(self.seed ^ SALT_NOISE, index * 3 + c as u64);
            *o = (v * bias + noise).round().clamp(0.0, 255.0) as u8;
        }
        label.label()
    }
}

/// Approximate signed distance to an axis-aligned ellipsoid (negative
/// inside; exact on the axes, a close bound elsewhere).
fn ellipsoid_sd(p: [f32; 3], axes: [f32; 3]) -> f32 {
    let k0 = (0..3).map(|i| (p[i] / axes[i]).powi(2)).sum::<f32>().sqrt();
    let k1 = (0..3)
        .map(|i| (p[i] / (axes[i] * axes[i])).powi(2))
        .sum::<f32>()
        .sqrt();
    if k1 < 1e-9 {
        -axes.iter().copied().fold(f32::INFINITY, f32::min)
    } else {
        k0 * (k0 - 1.0) / k1
    }
}

/// SplitMix64 finaliser: a well-mixed 64-bit hash.
#[inline]
pub(crate) fn mix64(mut z: u64) -> u64 {
    z = z.wrapping_add(0x9E37_79B9_7F4A_7C15);
    z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
    z ^ (z >> 31)
}

#[inline]
fn lattice_hash(seed: u64, i: [i32; 3]) -> f32 {
    let h = mix64(
        seed ^ (i[0] as i64 as u64).wrapping_mul(0x8CB9_2BA7_2F3D_8DD7)
            ^ (i[1] as i64 as u64).wrapping_mul(0xD6E8_FEB8_6659_FD93)
            ^ (i[2] as i64 as u64).wrapping_mul(0xA076_1D64_78BD_642F),
    );
    // 24 high bits → [-1, 1).
    (h >> 40) as f32 * (2.0 / (1u64 << 24) as f32) - 1.0
}

/// Smooth 3-D value noise in [-1, 1] with a lattice spacing of 1 (quintic fade).
fn value_noise(seed: u64, p: [f32; 3]) -> f32 {
    let base = p.map(|c| c.floor());
    let cell = base.map(|c| c as i32);
    let t = [p[0] - base[0], p[1] - base[1], p[2] - base[2]]
        .map(|f| f * f * f * (f * (f * 6.0 - 15.0) + 10.0));
    let corner =
        |dx: i32, dy: i32, dz: i32| lattice_hash(seed, [cell[0] + dx, cell[1] + dy, cell[2] + dz]);
    let lerp = |a: f32, b: f32, t: f32| a + (b - a) * t;
    let x00 = lerp(corner(0, 0, 0), corner(1, 0, 0), t[0]);
    let x10 = lerp(corner(0, 1, 0), corner(1, 1, 0), t[0]);
    let x01 = lerp(corner(0, 0, 1), corner(1, 0, 1), t[0]);
    let x11 = lerp(corner(0, 1, 1), corner(1, 1, 1), t[0]);
    lerp(lerp(x00, x10, t[1]), lerp(x01, x11, t[1]), t[2])
}

/// A standard normal deviate from the hash of `(seed, index)` (Box–Muller).
fn gaussian(seed: u64, index: u64) -> f32 {
    let h = mix64(seed ^ mix64(index));
    let u1 = ((h >> 32) as f64 + 0.5) / (1u64 << 32) as f64;
    let u2 = (h & 0xFFFF_FFFF) as f64 / (1u64 << 32) as f64;
    ((-2.0 * u1.ln()).sqrt() * (std::f64::consts::TAU * u2).cos()) as f32
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn value_noise_is_bounded_and_continuous() {
        let mut prev = value_noise(7, [0.0, 0.3, 0.7]);
        for i in 1..2000 {
            let x = i as f32 * 0.01;
            let n = value_noise(7, [x, 0.3, 0.7]);
            assert!((-1.0..=1.0).contains(&n));
            // The quintic fade's slope is at most 1.875 per unit per corner
            // difference of ≤ 2, so a 0.01 step moves the value by < 0.04.
            assert!((n - prev).abs() < 0.04, "jump at x={x}");
            prev = n;
        }
    }

    #[test]
    fn gaussian_has_unit_moments() {
        let n = 200_000u64;
        let (mut s, mut s2) = (0.0f64, 0.0f64);
        for i in 0..n {
            let g = gaussian(42, i) as f64;
            s += g;
            s2 += g * g;
        }
        let mean = s / n as f64;
        let var = s2 / n as f64 - mean * mean;
        // Standard error of the mean is 1/sqrt(2e5) ≈ 0.0022; of the variance
        // ≈ sqrt(2/2e5) ≈ 0.0032. Bounds are ~5 standard errors.
        assert!(mean.abs() < 0.011, "mean {mean}");
        assert!((var - 1.0).abs() < 0.016, "var {var}");
    }

    #[test]
    fn ellipsoid_sd_is_exact_on_axes() {
        let axes = [0.6, 0.7, 0.5];
        assert!((ellipsoid_sd([0.8, 0.0, 0.0], axes) - 0.2).abs() < 1e-6);
        assert!((ellipsoid_sd([0.0, 0.35, 0.0], axes) + 0.35).abs() < 1e-6);
        assert!((ellipsoid_sd([0.0, 0.0, 0.0], axes) + 0.5).abs() < 1e-6);
    }

    #[test]
    fn rejects_bad_params() {
        let small = PhantomParams {
            size: MIN_SIZE - 1,
            ..PhantomParams::default()
        };
        assert!(generate(&small).is_err());
        let flat = PhantomParams {
            size: 32,
            spacing_mm: [1.0, 1.0, 4.0],
            ..PhantomParams::default()
        };
        assert!(generate(&flat).is_err());
        let bad_spacing = PhantomParams {
            spacing_mm: [1.0, f32::NAN, 1.0],
            ..PhantomParams::default()
        };
        assert!(matches!(
            generate(&bad_spacing),
            Err(VolumeError::BadSpacing { .. })
        ));
        let huge = PhantomParams {
            size: usize::MAX / 2,
            ..PhantomParams::default()
        };
        assert!(generate(&huge).is_err());
    }
}
