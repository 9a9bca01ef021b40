//! Rust mirrors of GLSL interface blocks (push constants, uniform and storage
//! blocks). Pattern for every block:
//! - `#[repr(C)]` + `bytemuck::Pod`, fields in GLSL order with explicit
//!   padding fields where std140/std430 would insert it (never rely on
//!   implicit padding: Pod forbids it, which is the point);
//! - compile-time size/offset asserts next to the struct;
//! - a doc comment naming the shader and block;
//! - an entry in the reflection test below, which reads the offsets from the
//!   compiled SPIR-V, so a changed shader cannot silently disagree.
//!
//! GLSL layout reminders: `vec3`/`ivec3` align to 16 bytes but occupy 12, so
//! a scalar may follow in the same 16 bytes (as in [`CopyParams`]); arrays in
//! std140 (uniform blocks) have a 16-byte stride, in std430 (push constants,
//! storage blocks) their natural stride.

use std::mem::{offset_of, size_of};

use bytemuck::{Pod, Zeroable};

/// `layout(push_constant) uniform CopyParams` in shaders/copy_test.comp.
#[repr(C)]
#[derive(Clone, Copy, Debug, PartialEq, Pod, Zeroable)]
pub struct CopyParams {
    /// `ivec3 dims`: volume size in voxels.
    pub dims: [i32; 3],
    /// `float scale`.
    pub scale: f32,
    /// `int channel`: texel component to read, 0..=3.
    pub channel: i32,
}

const _: () = assert!(size_of::<CopyParams>() == 20);
const _: () = assert!(offset_of!(CopyParams, dims) == 0);
const _: () = assert!(offset_of!(CopyParams, scale) == 12);
const _: () = assert!(offset_of!(CopyParams, channel) == 16);

/// `layout(std140) uniform FeatureParams` in shaders/lib/features.glsl
/// (binding 2 of every classify shader): the per-volume numbers of
/// [`crate::features::GridConstants`] plus the spec's normalisation.
#[repr(C)]
#[derive(Clone, Copy, Debug, PartialEq, Pod, Zeroable)]
pub struct FeatureParams {
    /// `ivec4 dims`: xyz = volume size in voxels, w unused.
    pub dims: [i32; 4],
    /// `vec4 half_inv_spacing`: xyz = 0.5 / spacing_mm, w = gradient_scale.
    pub half_inv_spacing: [f32; 4],
    /// `vec4 position_from_voxel[3]`: rows of the position affine.
    pub position_from_voxel: [[f32; 4]; 3],
    /// `vec4 norm_offset`: per channel.
    pub norm_offset: [f32; 4],
    /// `vec4 norm_scale`: per channel.
    pub norm_scale: [f32; 4],
    /// `vec4 decode`: x = raw scale, y = raw offset (texel → stored value).
    pub decode: [f32; 4],
}

const _: () = assert!(size_of::<FeatureParams>() == 128);
const _: () = assert!(offset_of!(FeatureParams, dims) == 0);
const _: () = assert!(offset_of!(FeatureParams, half_inv_spacing) == 16);
const _: () = assert!(offset_of!(FeatureParams, position_from_voxel) == 32);
const _: () = assert!(offset_of!(FeatureParams, norm_offset) == 80);
const _: () = assert!(offset_of!(FeatureParams, norm_scale) == 96);
const _: () = assert!(offset_of!(FeatureParams, decode) == 112);

/// Specialization constants of shaders/lib/features.glsl, classify_mlp_*.comp
/// and classify_svm.comp, in `constant_id` order (0..=9).
#[repr(C)]
#[derive(Clone, Copy, Debug, PartialEq, Eq, Pod, Zeroable)]
pub struct ClassifySpecialization {
    /// 0 `CHANNELS`: 1 or 3.
    pub channels: u32,
    /// 1 `USE_VALUE`, 2 `USE_GRADIENT`, 3 `USE_NEIGHBORS`, 4 `USE_POSITION`: 0 or 1.
    pub use_value: u32,
    pub use_gradient: u32,
    pub use_neighbors: u32,
    pub use_position: u32,
    /// 5 `DECODE_ROUND`: 1 for UNORM textures holding integers.
    pub decode_round: u32,
    /// 6..=8: workgroup size (`local_size_*_id`).
    pub local_size: [u32; 3],
    /// 9 `N_HIDDEN` (MLP shaders; ignored by the SVM shader).
    pub hidden: u32,
}

const _: () = assert!(size_of::<ClassifySpecialization>() == 40);

impl ClassifySpecialization {
    /// The words in `constant_id` order, for
    /// [`crate::gpu::ComputePipeline::new_specialized`].
    pub fn words(&self) -> &[u32; 10] {
        bytemuck::cast_ref(self)
    }
}

/// Floats in `layout(push_constant) uniform MlpPushWeights { float w[32]; }`
/// (shaders/lib/classify_mlp_main.glsl, WEIGHTS_PUSH): 128 bytes, the
/// Vulkan-guaranteed minimum of maxPushConstantsSize.
pub const MLP_PUSH_WEIGHTS: usize = 32;

/// `layout(push_constant) uniform MlpPushWeights` (classify_mlp_push.comp).
#[repr(C)]
#[derive(Clone, Copy, Debug, PartialEq, Pod, Zeroable)]
pub struct MlpPushWeights {
    /// `float w[32]`: `Mlp::parameters()` zero-padded.
    pub w: [f32; MLP_PUSH_WEIGHTS],
}

const _: () = assert!(size_of::<MlpPushWeights>() == 128);

/// vec4s in `uniform MlpUniformWeights { vec4 w[1024]; }`
/// (classify_mlp_uniform.comp): 16 KiB, the guaranteed maxUniformBufferRange,
/// so up to 4096 parameters (11-64-1 has 833, 24-20-1 has 521).
pub const MLP_UNIFORM_VEC4S: usize = 1024;

/// `layout(push_constant) uniform SvmParams` in shaders/classify_svm.comp.
#[repr(C)]
#[derive(Clone, Copy, Debug, PartialEq, Pod, Zeroable)]
pub struct SvmParams {
    /// `float neg_gamma_log2e`: −γ log2(e).
    pub neg_gamma_log2e: f32,
    /// `float bias`: b.
    pub bias: f32,
    /// `float slope_log2e`: Platt slope × log2(e).
    pub slope_log2e: f32,
    /// `uint n_records`: support vectors incl. zero padding, a multiple of
    /// [`SVM_TILE`].
    pub n_records: u32,
}

const _: () = assert!(size_of::<SvmParams>() == 16);
const _: () = assert!(offset_of!(SvmParams, neg_gamma_log2e) == 0);
const _: () = assert!(offset_of!(SvmParams, bias) == 4);
const _: () = assert!(offset_of!(SvmParams, slope_log2e) == 8);
const _: () = assert!(offset_of!(SvmParams, n_records) == 12);

/// Support vectors per shared-memory tile (`SVM_TILE` in shaders/lib/svm.glsl).
pub const SVM_TILE: usize = 128;
/// vec4s of the centroid at the start of `buffer SvmModel`
/// (classify_svm.comp); the records follow at byte [`SVM_RECORD_OFFSET`].
pub const SVM_CENTER_VEC4S: usize = 6;
pub const SVM_RECORD_OFFSET: usize = SVM_CENTER_VEC4S * 16;

/// vec4s per support-vector record for `n_features` inputs (`SV_VEC4` in
/// shaders/lib/svm.glsl): s' lanes, then ks, then αᵢyᵢ.
pub const fn svm_record_vec4s(n_features: usize) -> usize {
    (n_features + 2).div_ceil(4)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::gpu::shaders;
    use rspirv::dr::{Instruction, Module, Operand};
    use rspirv::spirv::{Decoration, Op, StorageClass};

    /// Offsets and byte size of the struct behind the module's push-constant
    /// variable, from its OpMemberDecorate Offset decorations and member types.
    fn push_constant_layout(words: &[u32]) -> (Vec<u32>, u32) {
        let module: Module = rspirv::dr::load_words(words).expect("valid SPIR-V");
        let find = |id: u32| -> &Instruction {
            module
                .types_global_values
                .iter()
                .find(|i| i.result_id == Some(id))
                .unwrap_or_else(|| panic!("no definition for %{id}"))
        };
        let var = module
            .types_global_values
            .iter()
            .find(|i| {
                i.class.opcode == Op::Variable
                    && i.operands.first()
                        == Some(&Operand::StorageClass(StorageClass::PushConstant))
            })
            .expect("shader has a push-constant block");
        let pointer = find(var.result_type.expect("variable has a type"));
        let struct_id = pointer.operands[1].unwrap_id_ref();
        let members = find(struct_id).operands.len();
        let mut offsets = vec![u32::MAX; members];
        for a in &module.annotations {
            if a.class.opcode == Op::MemberDecorate
                && a.operands[0].unwrap_id_ref() == struct_id
                && a.operands[2] == Operand::Decoration(Decoration::Offset)
            {
                offsets[a.operands[1].unwrap_literal_bit32() as usize] =
                    a.operands[3].unwrap_literal_bit32();
            }
        }
        // Size = end of the last member (std430 push constants: no tail padding
        // that a Rust mirror would need).
        let last_type = find(struct_id).operands[members - 1].unwrap_id_ref();
        let size = offsets[members - 1] + type_size(&find, last_type);
        (offsets, size)
    }

    fn type_size<'m>(find: &impl Fn(u32) -> &'m Instruction, id: u32) -> u32 {
        let ty = find(id);
        match ty.class.opcode {
            Op::TypeInt | Op::TypeFloat => ty.operands[0].unwrap_literal_bit32() / 8,
            Op::TypeVector => {
                type_size(find, ty.operands[0].unwrap_id_ref())
                    * ty.operands[1].unwrap_literal_bit32()
            }
            other => panic!("type_size: extend for {other:?}"),
        }
    }

    #[test]
    fn copy_params_matches_spirv() {
        let (offsets, size) = push_constant_layout(shaders::COPY_TEST.words());
        assert_eq!(
            offsets,
            vec![
                offset_of!(CopyParams, dims) as u32,
                offset_of!(CopyParams, scale) as u32,
                offset_of!(CopyParams, channel) as u32,
            ]
        );
        assert_eq!(size as usize, size_of::<CopyParams>());
    }

    #[test]
    fn every_shader_is_valid_spirv() {
        for shader in shaders::ALL {
            let words = shader.words();
            assert_eq!(words.first(), Some(&0x0723_0203), "{} magic", shader.name);
            rspirv::dr::load_words(words).unwrap_or_else(|e| panic!("{}: {e}", shader.name));
        }
    }
}
