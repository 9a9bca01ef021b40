//! SPIR-V compiled by build.rs from shaders/, embedded in the binary.

/// One compiled shader. The bytes are 4-byte aligned so they can be handed
/// to Vulkan as `u32` words without a copy.
#[derive(Clone, Copy, Debug)]
pub struct Spirv {
    /// Source file name under shaders/, e.g. `copy_test.comp`.
    pub name: &'static str,
    bytes: &'static [u8],
}

impl Spirv {
    /// The SPIR-V words.
    pub fn words(&self) -> &'static [u32] {
        // Cannot fail: the bytes are 4-aligned (Aligned below) and SPIR-V is
        // a whole number of words (build.rs writes shaderc's word output).
        bytemuck::cast_slice(self.bytes)
    }
}

#[repr(C, align(4))]
struct Aligned<T: ?Sized>(T);

macro_rules! embed_spirv {
    ($(#[$doc:meta])* $ident:ident, $file:literal) => {
        $(#[$doc])*
        pub static $ident: Spirv = {
            static ALIGNED: &Aligned<[u8]> =
                &Aligned(*include_bytes!(concat!(env!("OUT_DIR"), "/", $file, ".spv")));
            Spirv { name: $file, bytes: &ALIGNED.0 }
        };
    };
}

embed_spirv!(
    /// Infrastructure test: `out = volume[channel] * scale` (see
    /// [`super::gpu_data::CopyParams`]).
    COPY_TEST,
    "copy_test.comp"
);

embed_spirv!(
    /// MLP preclassification with the weights in push constants
    /// ([`super::gpu_data::MlpPushWeights`]).
    CLASSIFY_MLP_PUSH,
    "classify_mlp_push.comp"
);

embed_spirv!(
    /// MLP preclassification with the weights in a uniform block
    /// ([`super::gpu_data::MLP_UNIFORM_VEC4S`]).
    CLASSIFY_MLP_UNIFORM,
    "classify_mlp_uniform.comp"
);

embed_spirv!(
    /// MLP preclassification with the weights in a storage buffer (any size).
    CLASSIFY_MLP_STORAGE,
    "classify_mlp_storage.comp"
);

embed_spirv!(
    /// RBF-SVM preclassification, support vectors in uniform-block chunks
    /// ([`super::gpu_data::SvmChunkParams`]).
    CLASSIFY_SVM,
    "classify_svm.comp"
);

embed_spirv!(
    /// RBF-SVM preclassification, support vectors in one storage buffer
    /// staged through shared memory ([`super::gpu_data::SvmParams`]).
    CLASSIFY_SVM_STORAGE,
    "classify_svm_storage.comp"
);

/// Every embedded shader, for tests that check them all.
pub static ALL: &[&Spirv] = &[
    &COPY_TEST,
    &CLASSIFY_MLP_PUSH,
    &CLASSIFY_MLP_UNIFORM,
    &CLASSIFY_MLP_STORAGE,
    &CLASSIFY_SVM,
    &CLASSIFY_SVM_STORAGE,
    &CLASSIFY_BANK_MLP_UNIFORM,
    &CLASSIFY_BANK_MLP_STORAGE,
    &CLASSIFY_BANK_SVM,
    &BANK_PREPARE,
    &BANK_CONV,
    &BANK_PRODUCTS,
    &BANK_COMBINE,
];

embed_spirv!(
    /// MLP preclassification of a feature-bank model, weights in a uniform
    /// block (see [`super::bank`]).
    CLASSIFY_BANK_MLP_UNIFORM,
    "classify_bank_mlp_uniform.comp"
);

embed_spirv!(
    /// MLP preclassification of a feature-bank model, weights in a storage
    /// buffer.
    CLASSIFY_BANK_MLP_STORAGE,
    "classify_bank_mlp_storage.comp"
);

embed_spirv!(
    /// Ray caster, postclassified, of a feature-bank MLP; weights in a
    /// uniform block (the bank's images at bindings 8..=23).
    RAYCAST_POST_BANK_UNIFORM,
    "raycast_post_bank_uniform.frag"
);

embed_spirv!(
    /// Ray caster, postclassified, of a feature-bank MLP; weights in a
    /// storage buffer.
    RAYCAST_POST_BANK_STORAGE,
    "raycast_post_bank_storage.frag"
);

embed_spirv!(
    /// RBF-SVM preclassification of a feature-bank model, support vectors
    /// in uniform-block chunks.
    CLASSIFY_BANK_SVM,
    "classify_bank_svm.comp"
);

embed_spirv!(
    /// Feature bank: a normalised channel or the luminance into an R32F
    /// plane ([`super::gpu_data::BankPrepareParams`]).
    BANK_PREPARE,
    "bank_prepare.comp"
);

embed_spirv!(
    /// Feature bank: one separable pass along y or z through shared memory
    /// ([`super::gpu_data::BankConvParams`]).
    BANK_CONV,
    "bank_conv.comp"
);

embed_spirv!(
    /// Feature bank: the structure tensor's gradient products
    /// ([`super::gpu_data::BankProductsParams`]).
    BANK_PRODUCTS,
    "bank_products.comp"
);

embed_spirv!(
    /// Feature bank: x passes, group formulas, normalisation and packing
    /// of one scale ([`super::gpu_data::BankCombineParams`]).
    BANK_COMBINE,
    "bank_combine.comp"
);

embed_spirv!(
    /// Ray caster: full-screen triangle (see [`super::raycast`]).
    RAYCAST_VERT,
    "raycast.vert"
);

embed_spirv!(
    /// Ray caster, preclassified: samples certainty images.
    RAYCAST_PRE,
    "raycast_pre.frag"
);

embed_spirv!(
    /// Ray caster, postclassified; MLP weights in push constants.
    RAYCAST_POST_PUSH,
    "raycast_post_push.frag"
);

embed_spirv!(
    /// Ray caster, postclassified; MLP weights in a uniform block.
    RAYCAST_POST_UNIFORM,
    "raycast_post_uniform.frag"
);

embed_spirv!(
    /// Ray caster, postclassified; MLP weights in a storage buffer.
    RAYCAST_POST_STORAGE,
    "raycast_post_storage.frag"
);

embed_spirv!(
    /// Ray caster, postclassified with RBF-SVMs (support vectors in a
    /// storage buffer).
    RAYCAST_POST_SVM,
    "raycast_post_svm.frag"
);

embed_spirv!(
    /// Per-brick maximum certainty for the ray caster's empty-space skipping.
    OCCUPANCY,
    "occupancy.comp"
);

embed_spirv!(
    /// Per-voxel shading normals for the PRE ray caster.
    NORMALS,
    "normals.comp"
);

embed_spirv!(
    /// Material 0's certainty into the alpha of the PRE shading texture.
    PACK_CERTAINTY,
    "pack_certainty.comp"
);

embed_spirv!(
    /// Each voxel's texel and its six face neighbours' in one texel, for
    /// the POST ray caster's packed fetch.
    NEIGHBOURHOOD,
    "neighbourhood.comp"
);
