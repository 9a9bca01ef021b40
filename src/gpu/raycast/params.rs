//! The per-frame uniform blocks (render and feature parameters, SVM blocks)
//! computed from the settings and the volume.

use super::*;

/// Every SVM as one block of vec4s for the POST SVM shader (layout in
/// shaders/lib/raycast_main.glsl, CLASSIFIER_SVM): header, centroid, then
/// the records of `classify::svm_prepare` (the compute pass's numbers).
/// Returns the floats and each material's first vec4.
pub(super) fn svm_blocks(svms: &[&SvmModel]) -> (Vec<f32>, [i32; 4]) {
    let mut floats = Vec::new();
    let mut bases = [0i32; 4];
    for (m, svm) in svms.iter().enumerate().take(MAX_MATERIALS) {
        bases[m] = i32::try_from(floats.len() / 4).unwrap_or(i32::MAX);
        let prepared =
            crate::gpu::classify::svm_prepare(svm, crate::gpu::gpu_data::SVM_CENTER_VEC4S, None);
        // The compute pass's header, as one vec4 (w: the count's bits).
        let header = crate::gpu::classify::svm_header(svm, svm.n_support());
        floats.extend_from_slice(&bytemuck::cast::<_, [f32; 4]>(header));
        floats.extend_from_slice(&prepared.center);
        floats.extend_from_slice(&prepared.records);
    }
    (floats, bases)
}

/// Fills the skipping fields of `params` from `occ` for `materials`.
pub(super) fn set_occupancy_params(
    params: &mut RenderParams,
    occ: &Occupancy,
    materials: &[Material],
    volume: &RenderVolume,
) {
    let [bx, by, bz] = occ.bricks.map(|b| b as f32);
    params.brick = [bx, by, bz, occ.side as f32];
    let brick_mm = Vec3::from_array(volume.texture.spacing_mm) * occ.side as f32;
    match occ.occupied_box_mm(materials, brick_mm) {
        Some((lo, hi)) => {
            params.occupied_lo_mm = [lo.x, lo.y, lo.z, 0.0];
            params.occupied_hi_mm = [hi.x, hi.y, hi.z, 0.0];
        }
        None => {
            params.occupied_lo_mm = [1.0, 0.0, 0.0, 0.0];
            params.occupied_hi_mm = [0.0; 4];
        }
    }
}

pub(super) fn check_materials(materials: &[Material]) -> Result<(), RenderError> {
    if materials.is_empty() || materials.len() > MAX_MATERIALS {
        return Err(RenderError::Invalid(format!(
            "{} materials (1..={MAX_MATERIALS} per render)",
            materials.len()
        )));
    }
    materials.iter().try_for_each(Material::validate)
}

pub(super) fn render_params(
    volume: &RenderVolume,
    materials: &[Material],
    settings: &RenderSettings,
    weight_base: [i32; 4],
) -> RenderParams {
    let box_mm = volume.box_mm();
    let aspect = settings.width as f32 / settings.height as f32;
    let world_from_clip = settings.camera.clip_from_world(box_mm, aspect).inverse();
    let (eye, _) = settings.camera.eye_and_target_mm(box_mm);
    let ref_step_mm = volume
        .texture
        .spacing_mm
        .iter()
        .copied()
        .fold(f32::INFINITY, f32::min);
    let step_mm = settings.step_voxels * ref_step_mm;
    // A ray crosses the box in at most its diagonal; +2 for the partial ends.
    let max_steps = (box_mm.length() / step_mm).ceil() + 2.0;
    let mut planes = [[0.0; 4]; MAX_PLANES];
    for (slot, p) in planes.iter_mut().zip(&settings.planes) {
        *slot = [p.normal.x, p.normal.y, p.normal.z, p.offset_mm];
    }
    let mut material_colour = [[0.0; 4]; MAX_MATERIALS];
    let mut material_ramp = [[0.0; 4]; MAX_MATERIALS];
    for (m, mat) in materials.iter().enumerate().take(MAX_MATERIALS) {
        material_colour[m] = [mat.colour[0], mat.colour[1], mat.colour[2], mat.max_opacity];
        material_ramp[m] = [
            mat.ramp_lo,
            1.0 / (mat.ramp_hi - mat.ramp_lo),
            f32::from(u8::from(mat.enabled)),
            0.0,
        ];
    }
    let luminance = if volume.texture.channels == 3 {
        LUMINANCE
    } else {
        [1.0, 0.0, 0.0]
    };
    let s = settings.shading;
    RenderParams {
        world_from_clip: world_from_clip.to_cols_array_2d(),
        eye_mm: [eye.x, eye.y, eye.z, step_mm],
        box_mm: [box_mm.x, box_mm.y, box_mm.z, ref_step_mm],
        texel_size: [
            1.0 / volume.texture.dims[0] as f32,
            1.0 / volume.texture.dims[1] as f32,
            1.0 / volume.texture.dims[2] as f32,
            settings.early_termination_alpha,
        ],
        light: [s.ambient, s.diffuse, s.specular, s.shininess],
        luminance: [
            luminance[0],
            luminance[1],
            luminance[2],
            f32::from(u8::from(s.enabled)),
        ],
        planes,
        material_colour,
        material_ramp,
        counts: [
            settings.planes.len().min(MAX_PLANES) as i32,
            materials.len().min(MAX_MATERIALS) as i32,
            max_steps.min(i32::MAX as f32) as i32,
            i32::from(settings.colour_from_data && volume.texture.channels == 3),
        ],
        weight_base,
        brick: [0.0; 4],
        occupied_lo_mm: [0.0; 4],
        occupied_hi_mm: [0.0; 4],
        slice_mm: [
            settings.slices.position_mm[0],
            settings.slices.position_mm[1],
            settings.slices.position_mm[2],
            settings.slices.opacity,
        ],
        slice_on: [
            f32::from(u8::from(settings.slices.enabled[0])),
            f32::from(u8::from(settings.slices.enabled[1])),
            f32::from(u8::from(settings.slices.enabled[2])),
            0.0,
        ],
        slice_window: slice_window(volume, &settings.slices),
    }
}

/// The slicer-plane window in texel units (raw = texel × scale + offset).
pub(super) fn slice_window(volume: &RenderVolume, slices: &SlicerPlanes) -> [f32; 4] {
    let (black, white) = match slices.window {
        Some((lo, hi)) => {
            let t = |raw: f32| (raw - volume.texture.decode_offset) / volume.texture.decode_scale;
            (t(lo), t(hi))
        }
        None => (0.0, 1.0),
    };
    let span = (white - black).abs().max(f32::MIN_POSITIVE);
    [black, 1.0 / span, 0.0, 0.0]
}

/// The same numbers the classify shaders get (one definition, in `gpu::classify`).
pub(super) fn feature_params(spec: &FeatureSpec, volume: &RenderVolume) -> FeatureParams {
    crate::gpu::classify::feature_params_for(
        spec,
        volume.texture.dims,
        volume.texture.spacing_mm,
        &volume.texture.world_from_voxel,
        [volume.texture.decode_scale, volume.texture.decode_offset],
    )
}
