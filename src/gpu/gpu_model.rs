//! A model's blocks as the shaders take them, built in one place for the
//! compute classifier (`classify.rs`) and the POST ray caster
//! (`raycast.rs`): where the MLP weights live (push constants, a uniform
//! block or a storage buffer), the limits of each, and the check every
//! storage block passes. The SVM header is [`super::classify::svm_header`].
//! Callers map the returned [`ShaderPath`] to their own shader variant and
//! put the bytes where they keep blocks (a device-local buffer, a frame
//! arena).

use super::classify::{ShaderPath, WeightSource};
use super::context::GpuError;
use super::gpu_data::{MlpPushWeights, MLP_PUSH_WEIGHTS, MLP_UNIFORM_VEC4S};

/// The MLP weights' block, by where the shader reads it.
#[derive(Clone, Debug, PartialEq)]
pub(crate) enum MlpBlock {
    /// `MlpPushWeights` (mlp_push.glsl's push-constant block).
    Push(Vec<u8>),
    /// The whole declared uniform block (`MLP_UNIFORM_VEC4S` vec4s), so the
    /// binding covers what the shader declares.
    Uniform(Vec<u8>),
    /// The parameters, tightly packed.
    Storage(Vec<u8>),
}

/// MLP parameters placed for the shaders.
#[derive(Clone, Debug, PartialEq)]
pub(crate) struct MlpWeights {
    pub(crate) path: ShaderPath,
    pub(crate) block: MlpBlock,
}

#[derive(Debug, thiserror::Error)]
pub(crate) enum ModelBlockError {
    /// The chosen place cannot hold the model (callers add their context).
    #[error("{0}")]
    Unsupported(String),
    #[error(transparent)]
    Gpu(#[from] GpuError),
}

/// `theta` (the parameters of `net`, named e.g. "MLP 11-8-1") in the block
/// `source` asks for, `Auto` resolved by size ([`WeightSource::for_mlp`]).
/// Without `push_allowed` (the bank shaders have no push variant) push
/// constants become a uniform block. `storage_range_bytes` is the adapter's
/// maxStorageBufferRange.
pub(crate) fn mlp_weights(
    storage_range_bytes: u32,
    theta: &[f32],
    net: &str,
    source: WeightSource,
    push_allowed: bool,
) -> Result<MlpWeights, ModelBlockError> {
    let n = theta.len();
    let source = match source.for_mlp(n) {
        WeightSource::PushConstants if !push_allowed => WeightSource::Uniform,
        s => s,
    };
    match source {
        WeightSource::PushConstants => {
            if n > MLP_PUSH_WEIGHTS {
                return Err(ModelBlockError::Unsupported(format!(
                    "{net} has {n} parameters; push constants hold {MLP_PUSH_WEIGHTS}"
                )));
            }
            let mut push = MlpPushWeights {
                w: [0.0; MLP_PUSH_WEIGHTS],
            };
            push.w[..n].copy_from_slice(theta);
            Ok(MlpWeights {
                path: ShaderPath::MlpPushConstants,
                block: MlpBlock::Push(bytemuck::bytes_of(&push).to_vec()),
            })
        }
        WeightSource::Uniform => {
            let capacity = 4 * MLP_UNIFORM_VEC4S;
            if n > capacity {
                return Err(ModelBlockError::Unsupported(format!(
                    "{net} has {n} parameters; the uniform block holds {capacity}"
                )));
            }
            let mut padded = vec![0.0f32; capacity];
            padded[..n].copy_from_slice(theta);
            Ok(MlpWeights {
                path: ShaderPath::MlpUniform,
                block: MlpBlock::Uniform(bytemuck::cast_slice(&padded).to_vec()),
            })
        }
        WeightSource::Storage | WeightSource::Auto => Ok(MlpWeights {
            path: ShaderPath::MlpStorage,
            block: MlpBlock::Storage(storage_block(
                storage_range_bytes,
                &format!("{net} weights"),
                theta,
            )?),
        }),
    }
}

/// `floats` as the bytes of a storage block, refused with a clear error
/// beyond the adapter's maxStorageBufferRange (`what` names the data).
pub(crate) fn storage_block(
    storage_range_bytes: u32,
    what: &str,
    floats: &[f32],
) -> Result<Vec<u8>, GpuError> {
    let bytes = std::mem::size_of_val(floats);
    let limit = storage_range_bytes as usize;
    if bytes > limit {
        return Err(GpuError::LimitExceeded {
            what: format!("{what} ({bytes} bytes)"),
            detail: format!("maxStorageBufferRange = {limit}"),
        });
    }
    Ok(bytemuck::cast_slice(floats).to_vec())
}

#[cfg(test)]
mod tests {
    use super::*;

    fn floats(block: &[u8]) -> &[f32] {
        bytemuck::cast_slice(block)
    }

    #[test]
    fn auto_places_weights_by_size_and_pads_the_uniform_block() {
        let a = 1 << 20;
        let small: Vec<f32> = (0..27).map(|i| i as f32).collect();
        let w = mlp_weights(a, &small, "MLP 11-2-1", WeightSource::Auto, true).unwrap();
        assert_eq!(w.path, ShaderPath::MlpPushConstants);
        let MlpBlock::Push(push) = &w.block else {
            panic!("{w:?}")
        };
        assert_eq!(push.len(), std::mem::size_of::<MlpPushWeights>());
        assert_eq!(&floats(push)[..27], &small[..]);
        assert!(floats(push)[27..].iter().all(|&x| x == 0.0));
        // The bank shaders have no push variant.
        let w = mlp_weights(a, &small, "MLP 11-2-1", WeightSource::Auto, false).unwrap();
        let MlpBlock::Uniform(uniform) = &w.block else {
            panic!("{w:?}")
        };
        assert_eq!(
            floats(uniform).len(),
            4 * MLP_UNIFORM_VEC4S,
            "the whole declared block"
        );
        assert_eq!(&floats(uniform)[..27], &small[..]);
        // Past the uniform block: storage, tightly packed.
        let big = vec![0.5f32; 4 * MLP_UNIFORM_VEC4S + 1];
        let w = mlp_weights(a, &big, "MLP", WeightSource::Auto, true).unwrap();
        assert_eq!(
            w.block,
            MlpBlock::Storage(bytemuck::cast_slice(&big).to_vec())
        );
    }

    #[test]
    fn a_block_too_small_for_the_model_is_a_clear_error() {
        let a = 1 << 20;
        let too_many = vec![0.0f32; MLP_PUSH_WEIGHTS + 1];
        let e = mlp_weights(
            a,
            &too_many,
            "MLP 11-3-1",
            WeightSource::PushConstants,
            true,
        )
        .unwrap_err();
        assert!(
            e.to_string().contains("MLP 11-3-1 has 33 parameters"),
            "{e}"
        );
        let e = mlp_weights(
            a,
            &vec![0.0; 4 * MLP_UNIFORM_VEC4S + 1],
            "MLP",
            WeightSource::Uniform,
            true,
        )
        .unwrap_err();
        assert!(e.to_string().contains("the uniform block holds"), "{e}");
        // Storage: the adapter's range (100 floats = 400 bytes > 256).
        let e = mlp_weights(256, &[0.0; 100], "MLP", WeightSource::Storage, true).unwrap_err();
        assert!(
            matches!(e, ModelBlockError::Gpu(GpuError::LimitExceeded { .. })),
            "{e}"
        );
        assert!(
            storage_block(400, "x", &[0.0; 100]).is_ok(),
            "exactly the range fits"
        );
    }
}
