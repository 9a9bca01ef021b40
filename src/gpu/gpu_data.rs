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
/// and classify_svm*.comp, in `constant_id` order (0..=10).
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
    /// 10 `SVM_DIRECT` (SVM shaders, shaders/lib/svm.glsl): 1 = direct
    /// distances ‖x' − s'‖² for extreme γ (`SvmModel::direct_distance`).
    pub svm_direct: u32,
}

const _: () = assert!(size_of::<ClassifySpecialization>() == 44);

impl ClassifySpecialization {
    /// The words in `constant_id` order, for
    /// [`crate::gpu::ComputePipeline::new_specialized`].
    pub fn words(&self) -> &[u32; 11] {
        bytemuck::cast_ref(self)
    }
}

/// Specialization constants 11 and 12 of the `classify_bank_*.comp`
/// shaders (shaders/lib/features.glsl, BANK_FEATURES), after
/// [`ClassifySpecialization`]'s 0..=10.
#[repr(C)]
#[derive(Clone, Copy, Debug, PartialEq, Eq, Pod, Zeroable)]
pub struct BankClassifySpecialization {
    pub base: ClassifySpecialization,
    /// 11 `N_BANK_IMAGES`: 1..=[`crate::gpu::bank::MAX_BANK_IMAGES`].
    pub n_bank_images: u32,
    /// 12 `BANK_UNORM`: 1 when the images are RGBA16 UNORM.
    pub bank_unorm: u32,
}

const _: () = assert!(size_of::<BankClassifySpecialization>() == 52);
const _: () = assert!(offset_of!(BankClassifySpecialization, n_bank_images) == 44);

impl BankClassifySpecialization {
    pub fn words(&self) -> &[u32; 13] {
        bytemuck::cast_ref(self)
    }
}

/// `layout(push_constant) uniform BankPrepareParams` in shaders/bank_prepare.comp.
#[repr(C)]
#[derive(Clone, Copy, Debug, PartialEq, Eq, Pod, Zeroable)]
pub struct BankPrepareParams {
    /// `int what`: channel 0..=2, or 3 for the luminance.
    pub what: i32,
}

const _: () = assert!(size_of::<BankPrepareParams>() == 4);

/// `layout(push_constant) uniform BankConvParams` in shaders/bank_conv.comp.
#[repr(C)]
#[derive(Clone, Copy, Debug, PartialEq, Eq, Pod, Zeroable)]
pub struct BankConvParams {
    /// `ivec4 dims`: xyz grid voxels, w the axis (1 = y, 2 = z).
    pub dims: [i32; 4],
    /// `int tap_offset`: the kernel's centre tap in the taps buffer.
    pub tap_offset: i32,
    /// `int radius`.
    pub radius: i32,
    /// `int antisymmetric`: 0 or 1.
    pub antisymmetric: i32,
    /// `int tiled`: 1 = through workgroup shared memory (radius ≤ 56).
    pub tiled: i32,
}

const _: () = assert!(size_of::<BankConvParams>() == 32);
const _: () = assert!(offset_of!(BankConvParams, tap_offset) == 16);
const _: () = assert!(offset_of!(BankConvParams, radius) == 20);
const _: () = assert!(offset_of!(BankConvParams, antisymmetric) == 24);

/// `layout(push_constant) uniform BankProductsParams` in shaders/bank_products.comp.
#[repr(C)]
#[derive(Clone, Copy, Debug, PartialEq, Pod, Zeroable)]
pub struct BankProductsParams {
    /// `ivec4 dims`: xyz grid voxels.
    pub dims: [i32; 4],
    /// `vec4 k`: xyz σ_mm / spacing_mm per axis.
    pub k: [f32; 4],
    /// `int x_order0`, `int x_order1`: tap offsets of the x kernels at σ.
    pub x_order0: i32,
    pub x_order1: i32,
    /// `int radius`.
    pub radius: i32,
    pub pad: i32,
}

const _: () = assert!(size_of::<BankProductsParams>() == 48);
const _: () = assert!(offset_of!(BankProductsParams, k) == 16);
const _: () = assert!(offset_of!(BankProductsParams, x_order0) == 32);
const _: () = assert!(offset_of!(BankProductsParams, radius) == 40);

/// `layout(push_constant) uniform BankCombineParams` in shaders/bank_combine.comp.
#[repr(C)]
#[derive(Clone, Copy, Debug, PartialEq, Pod, Zeroable)]
pub struct BankCombineParams {
    /// `ivec4 dims`: xyz grid voxels.
    pub dims: [i32; 4],
    /// `vec4 k`: xyz σ_mm / spacing_mm per axis.
    pub k: [f32; 4],
    /// `ivec4 x_taps`: tap offsets of the x kernels at σ of orders 0, 1, 2;
    /// w their radius.
    pub x_taps: [i32; 4],
    /// `ivec4 x_extra`: DoG's inner Gaussian (offset, radius), the
    /// structure tensor's outer Gaussian (offset, radius).
    pub x_extra: [i32; 4],
    /// `int norm_base`: this scale's first normalisation.
    pub norm_base: i32,
    pub pad: [i32; 3],
}

const _: () = assert!(size_of::<BankCombineParams>() == 80);
const _: () = assert!(offset_of!(BankCombineParams, k) == 16);
const _: () = assert!(offset_of!(BankCombineParams, x_taps) == 32);
const _: () = assert!(offset_of!(BankCombineParams, x_extra) == 48);
const _: () = assert!(offset_of!(BankCombineParams, norm_base) == 64);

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

/// `layout(push_constant) uniform SvmParams` in shaders/classify_svm_storage.comp.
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

/// `layout(push_constant) uniform SvmChunkParams` in shaders/classify_svm.comp.
#[repr(C)]
#[derive(Clone, Copy, Debug, PartialEq, Pod, Zeroable)]
pub struct SvmChunkParams {
    /// `float neg_gamma_log2e`: −γ log2(e).
    pub neg_gamma_log2e: f32,
    /// `float bias`: b.
    pub bias: f32,
    /// `float slope_log2e`: Platt slope × log2(e).
    pub slope_log2e: f32,
    /// `uint n_records`: support vectors in this chunk.
    pub n_records: u32,
    /// `uint flags`: bit 0 first chunk, bit 1 last chunk.
    pub flags: u32,
}

const _: () = assert!(size_of::<SvmChunkParams>() == 20);
const _: () = assert!(offset_of!(SvmChunkParams, n_records) == 12);
const _: () = assert!(offset_of!(SvmChunkParams, flags) == 16);

/// vec4s in `uniform SvmChunk { vec4 center[6]; vec4 records[1018]; }`
/// (classify_svm.comp): 16 KiB, the guaranteed maxUniformBufferRange.
pub const SVM_UNIFORM_VEC4S: usize = 1024;
/// vec4s of records per chunk (after the centroid).
pub const SVM_UNIFORM_RECORD_VEC4S: usize = SVM_UNIFORM_VEC4S - SVM_CENTER_VEC4S;

/// Support vectors per shared-memory tile (`SVM_TILE` in shaders/lib/svm.glsl).
pub const SVM_TILE: usize = 128;
/// vec4s of the centroid at the start of `buffer SvmModel`
/// (classify_svm_storage.comp; `SvmChunk` in classify_svm.comp starts the
/// same way); the records follow at byte [`SVM_RECORD_OFFSET`].
pub const SVM_CENTER_VEC4S: usize = 6;
pub const SVM_RECORD_OFFSET: usize = SVM_CENTER_VEC4S * 16;
/// The centroid's vec4s in `classify_bank_svm.comp` (88 inputs: the
/// paper's 24 and the bank's 64 slots); its records follow.
pub const SVM_BANK_CENTER_VEC4S: usize = 22;

/// vec4s per support-vector record for `n_features` inputs (`SV_VEC4` in
/// shaders/lib/svm.glsl): s' lanes, then ks, then αᵢyᵢ.
pub const fn svm_record_vec4s(n_features: usize) -> usize {
    (n_features + 2).div_ceil(4)
}

// ------------------------------------------------------------ ray casting --

/// Materials composited in one pass (bindings / uniform slots in the shader).
pub const MAX_MATERIALS: usize = 4;
/// Cutting planes per render.
pub const MAX_PLANES: usize = 3;

/// `layout(std140) uniform RenderParams` in shaders/lib/raycast_main.glsl.
#[repr(C)]
#[derive(Clone, Copy, Debug, PartialEq, bytemuck::Pod, bytemuck::Zeroable)]
pub struct RenderParams {
    /// `mat4 world_from_clip`, column-major.
    pub world_from_clip: [[f32; 4]; 4],
    /// `vec4 eye_mm`: xyz eye, w step in mm.
    pub eye_mm: [f32; 4],
    /// `vec4 box_mm`: xyz box size, w reference step in mm.
    pub box_mm: [f32; 4],
    /// `vec4 texel_size`: xyz 1/dims, w early-termination opacity.
    pub texel_size: [f32; 4],
    /// `vec4 light`: ambient, diffuse, specular, shininess.
    pub light: [f32; 4],
    /// `vec4 luminance`: xyz gradient (and slicer grey) channel weights, w 1 =
    /// shading on (the shader reads [`RaySpecialization::shade`]).
    pub luminance: [f32; 4],
    /// `vec4 planes[3]`.
    pub planes: [[f32; 4]; MAX_PLANES],
    /// `vec4 material_colour[4]`: rgb, a max opacity.
    pub material_colour: [[f32; 4]; MAX_MATERIALS],
    /// `vec4 material_ramp[4]`: lo, 1/(hi − lo), enabled, unused.
    pub material_ramp: [[f32; 4]; MAX_MATERIALS],
    /// `ivec4 counts`: planes, materials, max steps, colour from data (the
    /// shader reads materials and colour source as specialization constants).
    pub counts: [i32; 4],
    /// `ivec4 weight_base`: POST, first weight of each material.
    pub weight_base: [i32; 4],
    /// `vec4 brick`: skipping, xyz brick counts, w brick side (0 = off).
    pub brick: [f32; 4],
    /// `vec4 occupied_lo_mm`: skipping, xyz corner of the bounding box of
    /// the occupied bricks (box mm).
    pub occupied_lo_mm: [f32; 4],
    /// `vec4 occupied_hi_mm`: its opposite corner; lo > hi when no brick is
    /// occupied.
    pub occupied_hi_mm: [f32; 4],
    /// `vec4 slice_mm`: xyz slicer plane positions, w their opacity.
    pub slice_mm: [f32; 4],
    /// `vec4 slice_on`: xyz 1 = drawn.
    pub slice_on: [f32; 4],
    /// `vec4 slice_window`: x texel value shown black, y 1 / (white − black).
    pub slice_window: [f32; 4],
}

const _: () = assert!(std::mem::size_of::<RenderParams>() == 448);
const _: () = assert!(std::mem::offset_of!(RenderParams, planes) == 144);
const _: () = assert!(std::mem::offset_of!(RenderParams, counts) == 320);

/// Specialization constants 16..=23 of the ray-casting shaders
/// (`RC_*` in shaders/lib/raycast_main.glsl): everything uniform over a
/// frame that would otherwise be a per-sample branch.
#[repr(C)]
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, bytemuck::Pod, bytemuck::Zeroable)]
pub struct RaySpecialization {
    /// 16 `RC_MATERIALS`: 1..=4.
    pub materials: u32,
    /// 17 `RC_SHADE`: 0 or 1.
    pub shade: u32,
    /// 18 `RC_COLOUR_FROM_DATA`: 0 or 1.
    pub colour_from_data: u32,
    /// 19 `RC_SKIP`: 1 when a brick grid is bound.
    pub skip: u32,
    /// 20 `RC_STEP_KIND`: 0 general, 1 step = reference, 2 step = ½ reference.
    pub step_kind: u32,
    /// 21 `RC_SLICES`: 1 when slicer planes are drawn.
    pub slices: u32,
    /// 22 `RC_SPECULAR_SQUARINGS`: k ≥ 1 when the shininess is 2^k
    /// (the power by k squarings), 0 for a general `pow`.
    pub specular_squarings: u32,
    /// 23 `RC_FULL_NORMALS`: POST full bricks shade from the per-volume
    /// normals texture ([`crate::gpu::raycast::FullBricks::NormalShading`]).
    pub full_normals: u32,
    /// 24 `RC_PACKED_BITS`: POST reads the neighbourhood image of 8- or
    /// 16-bit texels ([`crate::gpu::raycast::PostFetch::Packed`]); 0: trilinear lookups.
    pub packed_bits: u32,
}

const _: () = assert!(std::mem::size_of::<RaySpecialization>() == 36);

/// `layout(push_constant) uniform OccupancyParams` in shaders/occupancy.comp.
#[repr(C)]
#[derive(Clone, Copy, Debug, PartialEq, bytemuck::Pod, bytemuck::Zeroable)]
pub struct OccupancyParams {
    /// `ivec4 dims`: xyz volume voxels, w materials.
    pub dims: [i32; 4],
    /// `ivec4 bricks`: xyz brick counts, w brick side in voxels.
    pub bricks: [i32; 4],
}

const _: () = assert!(std::mem::size_of::<OccupancyParams>() == 32);
const _: () = assert!(std::mem::offset_of!(OccupancyParams, bricks) == 16);

/// `layout(push_constant) uniform NormalsParams` in shaders/normals.comp.
#[repr(C)]
#[derive(Clone, Copy, Debug, PartialEq, bytemuck::Pod, bytemuck::Zeroable)]
pub struct NormalsParams {
    /// `ivec4 dims`: xyz volume voxels.
    pub dims: [i32; 4],
    /// `vec4 half_inv_spacing`: xyz 0.5 / spacing_mm.
    pub half_inv_spacing: [f32; 4],
    /// `vec4 luminance`: xyz channel weights.
    pub luminance: [f32; 4],
    /// `vec4 norm_offset`: per channel, [`crate::features::ChannelNorm`] of the volume's own
    /// statistics (the gradient is taken of normalised values).
    pub norm_offset: [f32; 4],
    /// `vec4 norm_scale`: per channel (1 for unused channels).
    pub norm_scale: [f32; 4],
    /// `vec4 decode`: x raw scale, y raw offset, z 1 = round(texel × scale).
    pub decode: [f32; 4],
}

const _: () = assert!(std::mem::size_of::<NormalsParams>() == 96);
const _: () = assert!(std::mem::offset_of!(NormalsParams, norm_offset) == 48);
const _: () = assert!(std::mem::offset_of!(NormalsParams, decode) == 80);

/// `layout(push_constant) uniform PackParams` in shaders/pack_certainty.comp.
#[repr(C)]
#[derive(Clone, Copy, Debug, PartialEq, bytemuck::Pod, bytemuck::Zeroable)]
pub struct PackParams {
    /// `ivec4 dims`: xyz volume voxels.
    pub dims: [i32; 4],
}

const _: () = assert!(std::mem::size_of::<PackParams>() == 16);

/// `layout(push_constant) uniform NeighbourhoodParams` in
/// shaders/neighbourhood.comp.
#[repr(C)]
#[derive(Clone, Copy, Debug, PartialEq, bytemuck::Pod, bytemuck::Zeroable)]
pub struct NeighbourhoodParams {
    /// `ivec4 dims`: xyz volume voxels, w bits per texel (8 or 16).
    pub dims: [i32; 4],
}

const _: () = assert!(std::mem::size_of::<NeighbourhoodParams>() == 16);

#[cfg(test)]
mod tests {
    use super::*;
    use crate::gpu::shaders;
    use rspirv::dr::{Instruction, Module, Operand};
    use rspirv::spirv::{Decoration, Op, StorageClass};

    /// Every ray-casting fragment shader: PRE first, then the POST variants.
    const RAY_FRAGMENT_SHADERS: [&shaders::Spirv; 7] = [
        &shaders::RAYCAST_PRE,
        &shaders::RAYCAST_POST_PUSH,
        &shaders::RAYCAST_POST_UNIFORM,
        &shaders::RAYCAST_POST_STORAGE,
        &shaders::RAYCAST_POST_SVM,
        &shaders::RAYCAST_POST_BANK_UNIFORM,
        &shaders::RAYCAST_POST_BANK_STORAGE,
    ];

    /// Layout facts read from a compiled shader.
    struct Reflection {
        module: Module,
    }

    impl Reflection {
        fn new(words: &[u32]) -> Reflection {
            Reflection {
                module: rspirv::dr::load_words(words).expect("valid SPIR-V"),
            }
        }

        fn def(&self, id: u32) -> &Instruction {
            self.module
                .types_global_values
                .iter()
                .find(|i| i.result_id == Some(id))
                .unwrap_or_else(|| panic!("no definition for %{id}"))
        }

        /// The struct type behind the push-constant variable or the
        /// variable at `binding` of set 0. (Optimised SPIR-V carries no
        /// OpName, so blocks are found by their interface.)
        fn block(&self, block: Block) -> u32 {
            let var = self
                .module
                .types_global_values
                .iter()
                .find(|i| {
                    i.class.opcode == Op::Variable
                        && match block {
                            Block::Push => {
                                i.operands.first()
                                    == Some(&Operand::StorageClass(StorageClass::PushConstant))
                            }
                            Block::Binding(b) => {
                                self.decoration(i.result_id.unwrap_or(0), Decoration::Binding)
                                    == Some(b)
                            }
                        }
                })
                .unwrap_or_else(|| panic!("no variable for {block:?}"));
            let pointer = self.def(var.result_type.expect("variable has a type"));
            pointer.operands[1].unwrap_id_ref()
        }

        fn decoration(&self, id: u32, decoration: Decoration) -> Option<u32> {
            self.module.annotations.iter().find_map(|a| {
                (a.class.opcode == Op::Decorate
                    && a.operands[0].unwrap_id_ref() == id
                    && a.operands[1] == Operand::Decoration(decoration))
                .then(|| a.operands[2].unwrap_literal_bit32())
            })
        }

        /// Member type ids and Offset decorations of the struct `block`.
        fn members(&self, block: Block) -> Vec<(u32, u32)> {
            let id = self.block(block);
            let ty = self.def(id);
            assert_eq!(ty.class.opcode, Op::TypeStruct, "{block:?} is a struct");
            let mut offsets = vec![u32::MAX; ty.operands.len()];
            for a in &self.module.annotations {
                if a.class.opcode == Op::MemberDecorate
                    && a.operands[0].unwrap_id_ref() == id
                    && a.operands[2] == Operand::Decoration(Decoration::Offset)
                {
                    offsets[a.operands[1].unwrap_literal_bit32() as usize] =
                        a.operands[3].unwrap_literal_bit32();
                }
            }
            ty.operands
                .iter()
                .map(|o| o.unwrap_id_ref())
                .zip(offsets)
                .collect()
        }

        fn offsets(&self, block: Block) -> Vec<u32> {
            self.members(block).iter().map(|&(_, o)| o).collect()
        }

        /// End of the last member (std140/std430 add no tail padding a Rust
        /// mirror would need for these blocks).
        fn size(&self, block: Block) -> u32 {
            let members = self.members(block);
            let &(ty, offset) = members.last().expect("non-empty block");
            offset + self.type_size(ty)
        }

        /// (length, stride) of an array member (length 0: runtime array).
        fn array(&self, block: Block, member: usize) -> (u32, u32) {
            let ty = self.members(block)[member].0;
            let def = self.def(ty);
            let stride = self
                .decoration(ty, Decoration::ArrayStride)
                .expect("arrays in blocks have an ArrayStride");
            match def.class.opcode {
                Op::TypeArray => (self.constant(def.operands[1].unwrap_id_ref()), stride),
                Op::TypeRuntimeArray => (0, stride),
                other => panic!("member {member} of {block:?} is {other:?}, not an array"),
            }
        }

        fn constant(&self, id: u32) -> u32 {
            let c = self.def(id);
            assert_eq!(c.class.opcode, Op::Constant);
            c.operands[0].unwrap_literal_bit32()
        }

        fn type_size(&self, id: u32) -> u32 {
            let ty = self.def(id);
            match ty.class.opcode {
                Op::TypeInt | Op::TypeFloat => ty.operands[0].unwrap_literal_bit32() / 8,
                Op::TypeVector => {
                    self.type_size(ty.operands[0].unwrap_id_ref())
                        * ty.operands[1].unwrap_literal_bit32()
                }
                Op::TypeArray => {
                    let stride = self
                        .decoration(id, Decoration::ArrayStride)
                        .expect("array stride");
                    stride * self.constant(ty.operands[1].unwrap_id_ref())
                }
                Op::TypeRuntimeArray => 0,
                other => panic!("type_size: extend for {other:?}"),
            }
        }

        /// SpecId → default value of every scalar specialization constant.
        fn spec_constants(&self) -> Vec<(u32, u32)> {
            let mut out: Vec<(u32, u32)> = self
                .module
                .types_global_values
                .iter()
                .filter(|i| i.class.opcode == Op::SpecConstant)
                .filter_map(|i| {
                    let id = self.decoration(i.result_id?, Decoration::SpecId)?;
                    Some((id, i.operands[0].unwrap_literal_bit32()))
                })
                .collect();
            out.sort();
            out
        }
    }

    #[derive(Clone, Copy, Debug)]
    enum Block {
        Push,
        Binding(u32),
    }

    #[test]
    fn copy_params_matches_spirv() {
        let r = Reflection::new(shaders::COPY_TEST.words());
        assert_eq!(
            r.offsets(Block::Push),
            vec![
                offset_of!(CopyParams, dims) as u32,
                offset_of!(CopyParams, scale) as u32,
                offset_of!(CopyParams, channel) as u32,
            ]
        );
        assert_eq!(r.size(Block::Push) as usize, size_of::<CopyParams>());
    }

    /// Binding of `uniform FeatureParams` in every classify shader.
    const FEATURES: Block = Block::Binding(2);

    const CLASSIFY_SHADERS: [&shaders::Spirv; 8] = [
        &shaders::CLASSIFY_BANK_SVM,
        &shaders::CLASSIFY_BANK_MLP_UNIFORM,
        &shaders::CLASSIFY_BANK_MLP_STORAGE,
        &shaders::CLASSIFY_MLP_PUSH,
        &shaders::CLASSIFY_MLP_UNIFORM,
        &shaders::CLASSIFY_MLP_STORAGE,
        &shaders::CLASSIFY_SVM,
        &shaders::CLASSIFY_SVM_STORAGE,
    ];

    #[test]
    fn feature_params_and_specialization_match_spirv() {
        for shader in CLASSIFY_SHADERS {
            let r = Reflection::new(shader.words());
            assert_eq!(
                r.offsets(FEATURES),
                vec![
                    offset_of!(FeatureParams, dims) as u32,
                    offset_of!(FeatureParams, half_inv_spacing) as u32,
                    offset_of!(FeatureParams, position_from_voxel) as u32,
                    offset_of!(FeatureParams, norm_offset) as u32,
                    offset_of!(FeatureParams, norm_scale) as u32,
                    offset_of!(FeatureParams, decode) as u32,
                ],
                "{}",
                shader.name
            );
            assert_eq!(r.array(FEATURES, 2), (3, 16), "{}", shader.name);
            assert_eq!(
                r.size(FEATURES) as usize,
                size_of::<FeatureParams>(),
                "{}",
                shader.name
            );
            // ClassifySpecialization's field order is the constant_id order:
            // ids 0..=8 everywhere (5 = DECODE_ROUND defaults to 0, the others
            // of 0..=4 to 1), 9 = N_HIDDEN (default 8) in the MLP shaders,
            // 10 = SVM_DIRECT (default 0) in the SVM shaders.
            let spec = r.spec_constants();
            let mut expected = vec![(0, 1), (1, 1), (2, 1), (3, 1), (4, 1), (5, 0)];
            expected.extend([(6, 1), (7, 1), (8, 1)]);
            if shader.name.contains("mlp") {
                expected.push((9, 8));
            } else {
                expected.push((10, 0));
            }
            if shader.name.contains("bank") {
                expected.extend([(11, 1), (12, 0)]);
            }
            assert_eq!(spec, expected, "{}", shader.name);
        }
        assert_eq!(offset_of!(ClassifySpecialization, decode_round), 5 * 4);
        assert_eq!(offset_of!(ClassifySpecialization, local_size), 6 * 4);
        assert_eq!(offset_of!(ClassifySpecialization, hidden), 9 * 4);
        assert_eq!(offset_of!(ClassifySpecialization, svm_direct), 10 * 4);
    }

    #[test]
    fn bank_blocks_match_spirv() {
        let r = Reflection::new(shaders::BANK_CONV.words());
        assert_eq!(
            r.offsets(Block::Push),
            vec![
                offset_of!(BankConvParams, dims) as u32,
                offset_of!(BankConvParams, tap_offset) as u32,
                offset_of!(BankConvParams, radius) as u32,
                offset_of!(BankConvParams, antisymmetric) as u32,
                offset_of!(BankConvParams, tiled) as u32,
            ]
        );
        assert_eq!(r.size(Block::Push) as usize, size_of::<BankConvParams>());
        let r = Reflection::new(shaders::BANK_PREPARE.words());
        assert_eq!(r.size(Block::Push) as usize, size_of::<BankPrepareParams>());
        let r = Reflection::new(shaders::BANK_PRODUCTS.words());
        assert_eq!(
            r.offsets(Block::Push),
            vec![
                offset_of!(BankProductsParams, dims) as u32,
                offset_of!(BankProductsParams, k) as u32,
                offset_of!(BankProductsParams, x_order0) as u32,
                offset_of!(BankProductsParams, x_order1) as u32,
                offset_of!(BankProductsParams, radius) as u32,
                offset_of!(BankProductsParams, pad) as u32,
            ]
        );
        assert_eq!(
            r.size(Block::Push) as usize,
            size_of::<BankProductsParams>()
        );
        let r = Reflection::new(shaders::BANK_COMBINE.words());
        let pads = offset_of!(BankCombineParams, pad) as u32;
        assert_eq!(
            r.offsets(Block::Push),
            vec![
                offset_of!(BankCombineParams, dims) as u32,
                offset_of!(BankCombineParams, k) as u32,
                offset_of!(BankCombineParams, x_taps) as u32,
                offset_of!(BankCombineParams, x_extra) as u32,
                offset_of!(BankCombineParams, norm_base) as u32,
                pads,
                pads + 4,
                pads + 8,
            ]
        );
        assert_eq!(r.size(Block::Push) as usize, size_of::<BankCombineParams>());
        assert_eq!(
            offset_of!(BankClassifySpecialization, n_bank_images),
            11 * 4
        );
        assert_eq!(offset_of!(BankClassifySpecialization, bank_unorm), 12 * 4);
    }

    #[test]
    fn mlp_weight_blocks_match_spirv() {
        let r = Reflection::new(shaders::CLASSIFY_MLP_PUSH.words());
        assert_eq!(r.array(Block::Push, 0), (MLP_PUSH_WEIGHTS as u32, 4));
        assert_eq!(r.size(Block::Push) as usize, size_of::<MlpPushWeights>());
        let r = Reflection::new(shaders::CLASSIFY_MLP_UNIFORM.words());
        assert_eq!(
            r.array(Block::Binding(3), 0),
            (MLP_UNIFORM_VEC4S as u32, 16)
        );
        let r = Reflection::new(shaders::CLASSIFY_MLP_STORAGE.words());
        assert_eq!(r.array(Block::Binding(3), 0), (0, 4));
    }

    #[test]
    fn svm_uniform_blocks_match_spirv() {
        let r = Reflection::new(shaders::CLASSIFY_SVM.words());
        assert_eq!(
            r.offsets(Block::Push),
            vec![
                offset_of!(SvmChunkParams, neg_gamma_log2e) as u32,
                offset_of!(SvmChunkParams, bias) as u32,
                offset_of!(SvmChunkParams, slope_log2e) as u32,
                offset_of!(SvmChunkParams, n_records) as u32,
                offset_of!(SvmChunkParams, flags) as u32,
            ]
        );
        assert_eq!(r.size(Block::Push) as usize, size_of::<SvmChunkParams>());
        assert_eq!(
            r.offsets(Block::Binding(3)),
            vec![0, SVM_RECORD_OFFSET as u32]
        );
        assert_eq!(r.array(Block::Binding(3), 0), (SVM_CENTER_VEC4S as u32, 16));
        assert_eq!(
            r.array(Block::Binding(3), 1),
            (SVM_UNIFORM_RECORD_VEC4S as u32, 16)
        );
        assert_eq!(r.size(Block::Binding(3)) as usize, 16 * SVM_UNIFORM_VEC4S);
    }

    #[test]
    fn bank_svm_uniform_block_matches_spirv() {
        let r = Reflection::new(shaders::CLASSIFY_BANK_SVM.words());
        assert_eq!(
            r.offsets(Block::Binding(3)),
            vec![0, 16 * SVM_BANK_CENTER_VEC4S as u32]
        );
        assert_eq!(
            r.array(Block::Binding(3), 0),
            (SVM_BANK_CENTER_VEC4S as u32, 16)
        );
        assert_eq!(r.size(Block::Binding(3)) as usize, 16 * SVM_UNIFORM_VEC4S);
        assert_eq!(
            4 * SVM_BANK_CENTER_VEC4S,
            crate::gpu::classify::MAX_GPU_BANK_FEATURES
        );
    }

    #[test]
    fn svm_storage_blocks_match_spirv() {
        let r = Reflection::new(shaders::CLASSIFY_SVM_STORAGE.words());
        assert_eq!(
            r.offsets(Block::Push),
            vec![
                offset_of!(SvmParams, neg_gamma_log2e) as u32,
                offset_of!(SvmParams, bias) as u32,
                offset_of!(SvmParams, slope_log2e) as u32,
                offset_of!(SvmParams, n_records) as u32,
            ]
        );
        assert_eq!(r.size(Block::Push) as usize, size_of::<SvmParams>());
        assert_eq!(
            r.offsets(Block::Binding(3)),
            vec![0, SVM_RECORD_OFFSET as u32]
        );
        assert_eq!(r.array(Block::Binding(3), 0), (SVM_CENTER_VEC4S as u32, 16));
        assert_eq!(r.array(Block::Binding(3), 1), (0, 16));
        // The shared tile holds SVM_TILE records of the widest layout.
        assert_eq!(svm_record_vec4s(24), 7);
        assert_eq!(svm_record_vec4s(11), 4);
        assert_eq!(svm_record_vec4s(2), 1);
    }

    #[test]
    fn every_shader_is_valid_spirv() {
        for shader in shaders::ALL {
            let words = shader.words();
            assert_eq!(words.first(), Some(&0x0723_0203), "{} magic", shader.name);
            rspirv::dr::load_words(words).unwrap_or_else(|e| panic!("{}: {e}", shader.name));
        }
    }

    /// Offsets of `T`'s fields, in GLSL member order.
    macro_rules! offsets {
        ($t:ty; $($f:ident),+) => { vec![$(offset_of!($t, $f) as u32),+] };
    }

    /// `uniform RenderParams` (binding 1) of every ray-casting fragment
    /// shader, PRE and POST, paper inputs and bank.
    #[test]
    fn render_params_match_every_ray_casting_shader() {
        let expected = offsets!(RenderParams; world_from_clip, eye_mm, box_mm, texel_size,
            light, luminance, planes, material_colour, material_ramp, counts, weight_base,
            brick, occupied_lo_mm, occupied_hi_mm, slice_mm, slice_on, slice_window);
        for shader in RAY_FRAGMENT_SHADERS {
            let r = Reflection::new(shader.words());
            let block = Block::Binding(1);
            assert_eq!(r.offsets(block), expected, "{}", shader.name);
            assert_eq!(
                r.size(block) as usize,
                size_of::<RenderParams>(),
                "{}",
                shader.name
            );
            // planes, material_colour, material_ramp: std140 vec4 arrays.
            assert_eq!(
                r.array(block, 6),
                (MAX_PLANES as u32, 16),
                "{}",
                shader.name
            );
            assert_eq!(
                r.array(block, 7),
                (MAX_MATERIALS as u32, 16),
                "{}",
                shader.name
            );
            assert_eq!(
                r.array(block, 8),
                (MAX_MATERIALS as u32, 16),
                "{}",
                shader.name
            );
            // RaySpecialization's words go to constant ids 16.. in field
            // order; every id a shader declares there must have a field.
            let words = size_of::<RaySpecialization>() as u32 / 4;
            for (id, _) in r.spec_constants() {
                assert!(
                    id < 16 + words,
                    "{}: constant_id {id} past RaySpecialization",
                    shader.name
                );
            }
        }
    }

    /// Members of the block at `binding` that the shader's code indexes
    /// (OpAccessChain with a constant first index).
    fn members_read(shader: &shaders::Spirv, binding: u32) -> Vec<u32> {
        let r = Reflection::new(shader.words());
        let var = r
            .module
            .types_global_values
            .iter()
            .find(|i| {
                i.class.opcode == Op::Variable
                    && r.decoration(i.result_id.unwrap_or(0), Decoration::Binding) == Some(binding)
            })
            .and_then(|i| i.result_id)
            .expect("the block's variable");
        let mut read: Vec<u32> = r
            .module
            .functions
            .iter()
            .flat_map(|f| &f.blocks)
            .flat_map(|b| &b.instructions)
            .filter(|i| {
                matches!(i.class.opcode, Op::AccessChain | Op::InBoundsAccessChain)
                    && i.operands[0].unwrap_id_ref() == var
            })
            .map(|i| r.constant(i.operands[1].unwrap_id_ref()))
            .collect();
        read.sort();
        read.dedup();
        read
    }

    /// Lavapipe inlines uniform values that decide branches into a shader
    /// and recompiles it when they change; a camera read by the fragment
    /// shader made every orbit frame a 0.3 s compile. So the camera
    /// (RenderParams members 0 and 1: world_from_clip, eye_mm) is read by
    /// raycast.vert only and reaches the fragment shaders as varyings.
    /// Every binding a ray-casting shader declares is one its mode names
    /// in gpu::bindings (the Rust side builds its lists by those names, with
    /// debug assertions at each), and the types fit: the neighbourhood image
    /// is the only unsigned-integer sampler.
    #[test]
    fn ray_shaders_declare_only_their_modes_named_bindings() {
        use crate::gpu::bindings as b;
        let shared = [b::VOLUME, b::RAY_PARAMS, b::RAY_OCCUPANCY];
        let pre: Vec<u32> = shared
            .into_iter()
            .chain((0..MAX_MATERIALS as u32).map(|m| b::RAY_PRE_CERTAINTY_0 + m))
            .chain([b::RAY_PRE_NORMALS])
            .collect();
        let post: Vec<u32> = shared
            .into_iter()
            .chain([
                b::FEATURE_PARAMS,
                b::MODEL,
                b::RAY_POST_LOWER_BOUNDS,
                b::RAY_POST_NORMALS,
                b::RAY_POST_NEIGHBOURHOOD,
            ])
            .chain((0..crate::gpu::bank::MAX_BANK_IMAGES as u32).map(|i| b::RAY_POST_BANK_0 + i))
            .collect();
        for shader in RAY_FRAGMENT_SHADERS {
            let named = if shader.name == shaders::RAYCAST_PRE.name {
                &pre
            } else {
                &post
            };
            let r = Reflection::new(shader.words());
            let declared: Vec<(u32, u32)> = r
                .module
                .annotations
                .iter()
                .filter(|a| {
                    a.class.opcode == Op::Decorate
                        && a.operands[1] == Operand::Decoration(Decoration::Binding)
                })
                .map(|a| {
                    (
                        a.operands[0].unwrap_id_ref(),
                        a.operands[2].unwrap_literal_bit32(),
                    )
                })
                .collect();
            assert!(declared.len() >= 3, "{}: {declared:?}", shader.name);
            for &(var, binding) in &declared {
                assert!(
                    named.contains(&binding),
                    "{}: binding {binding} is not one of its mode's named bindings",
                    shader.name
                );
                // Variable → pointer → (sampled image →) image type; an
                // image's sampled type is operand 0.
                let var = r.def(var);
                let pointee =
                    r.def(r.def(var.result_type.expect("typed")).operands[1].unwrap_id_ref());
                let image = match pointee.class.opcode {
                    Op::TypeSampledImage => Some(r.def(pointee.operands[0].unwrap_id_ref())),
                    _ => None,
                };
                let unsigned = image.is_some_and(|i| {
                    let sampled = r.def(i.operands[0].unwrap_id_ref());
                    sampled.class.opcode == Op::TypeInt
                });
                assert_eq!(
                    unsigned,
                    binding == b::RAY_POST_NEIGHBOURHOOD && named == &post,
                    "{}: binding {binding}",
                    shader.name
                );
            }
        }
    }

    #[test]
    fn only_the_vertex_shader_reads_the_camera() {
        let camera = [
            offset_of!(RenderParams, world_from_clip),
            offset_of!(RenderParams, eye_mm),
        ];
        assert_eq!(
            camera,
            [0, 64],
            "camera members first, as raycast.vert declares them"
        );
        assert_eq!(members_read(&shaders::RAYCAST_VERT, 1), vec![0, 1]);
        for shader in RAY_FRAGMENT_SHADERS {
            let read = members_read(shader, 1);
            assert!(!read.is_empty(), "{}", shader.name);
            // eye_mm.w (the step) is the one camera-block value a fragment
            // shader may read: it decides no branch by itself.
            assert!(!read.contains(&0), "{} reads world_from_clip", shader.name);
        }
    }

    /// The push-constant blocks of the ray caster's compute passes.
    #[test]
    fn ray_caster_compute_blocks_match_spirv() {
        let cases: [(&shaders::Spirv, Vec<u32>, usize); 4] = [
            (
                &shaders::OCCUPANCY,
                offsets!(OccupancyParams; dims, bricks),
                size_of::<OccupancyParams>(),
            ),
            (
                &shaders::NORMALS,
                offsets!(NormalsParams; dims, half_inv_spacing, luminance, norm_offset, norm_scale, decode),
                size_of::<NormalsParams>(),
            ),
            (
                &shaders::PACK_CERTAINTY,
                offsets!(PackParams; dims),
                size_of::<PackParams>(),
            ),
            (
                &shaders::NEIGHBOURHOOD,
                offsets!(NeighbourhoodParams; dims),
                size_of::<NeighbourhoodParams>(),
            ),
        ];
        for (shader, expected, size) in cases {
            let r = Reflection::new(shader.words());
            assert_eq!(r.offsets(Block::Push), expected, "{}", shader.name);
            assert_eq!(r.size(Block::Push) as usize, size, "{}", shader.name);
        }
    }
}
