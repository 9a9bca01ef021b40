//! Whole-volume preclassification on the GPU: the volume goes up once into a
//! 3-D image, each classify call runs one compute dispatch (features computed
//! in the shader, see shaders/lib/features.glsl) into a certainty image, which
//! is read back or handed to the renderer.
//!
//! Volume texel formats (shared with the ray caster, src/gpu/volume_texture.rs)
//! let the shader reconstruct the stored value exactly
//! (`raw = round(texel × scale) + offset` for UNORM), then apply the same f32
//! normalisation as the CPU.
//!
//! MLP weights come from one of three places ([`WeightSource`]): push
//! constants when the net has at most [`MLP_PUSH_WEIGHTS`] parameters (128
//! bytes, the guaranteed `maxPushConstantsSize`; lavapipe offers exactly
//! 128, so an 11-8-1 net with 105 parameters does not fit), else a uniform
//! block (up to 4096 parameters: the fast path on lavapipe, 1.6–1.8× faster
//! than a storage buffer there), else a storage buffer (any size). Feature
//! layout and hidden size are specialization constants, so the driver can
//! unroll and keep the feature vector in registers.
//!
//! SVM support vectors: by default in 16 KiB uniform blocks
//! of up to 252 (11 inputs) or 145 (24 inputs) records, one dispatch per
//! block, the running decision sums in an R32F image between dispatches
//! (4 bytes per voxel extra when there is more than one block); on lavapipe
//! 2.6× (100 SVs, 128³) to 7.5× (5000 SVs) faster than the alternative, one storage buffer staged through
//! workgroup shared memory in tiles of [`SVM_TILE`] (`WeightSource::Storage`).
//!
//! Certainty: R16_UNORM by default (quantisation error ≤ 0.5 / 65535, i.e.
//! 7.6e-6), R32_SFLOAT on request ([`CertaintyFormat`]).

use std::sync::Arc;
use std::time::Instant;

use ash::vk;
use gpu_allocator::MemoryLocation;

use super::bank::{
    self, BankFormat, BankKey, BankMemory, BankOptions, GpuBankImages, MAX_BANK_IMAGES,
};
use super::gpu_data::{
    svm_record_vec4s, BankClassifySpecialization, ClassifySpecialization, FeatureParams,
    SvmChunkParams, SvmParams, MLP_PUSH_WEIGHTS, MLP_UNIFORM_VEC4S, SVM_BANK_CENTER_VEC4S,
    SVM_CENTER_VEC4S, SVM_TILE, SVM_UNIFORM_RECORD_VEC4S, SVM_UNIFORM_VEC4S,
};
use super::gpu_model::{mlp_weights, storage_block, MlpBlock, ModelBlockError};
use super::volume_texture::{GpuVolumeImage, SharedVolume, VolumeTexels};
use super::{
    shaders, workgroup_count, BindingKind, Buffer, ComputePipeline, Descriptor, GpuContext,
    GpuError, Image3d, ImageState, Spirv, Staging, TexelFormat, Timestamps, TransferTiming,
    DEFAULT_STAGING_BYTES,
};
use crate::classify::model::AnyClassifier;
use crate::classify::svm::SvmModel;
use crate::classify::Classifier;
use crate::features::{BrickPlacement, FeatureError, FeatureSpec};
use crate::volume::Volume;

/// Default workgroup: 256 invocations as 8×8×4. Measured on lavapipe (MLP
/// 11-8-1, 128³, shared 2-core machine): 8×8×4 0.25 s, 64×4×1 0.26 s,
/// 8×8×8 0.27 s, 32×8×1 0.28 s, 256×1×1 0.51 s.
pub const DEFAULT_LOCAL_SIZE: [u32; 3] = [8, 8, 4];
/// Longest feature vector the shaders hold (`MAX_FEATURES`): 24 for RGB.
pub const MAX_GPU_FEATURES: usize = 24;
/// The same with a feature bank: the paper's 24 and 64 bank slots.
pub const MAX_GPU_BANK_FEATURES: usize = MAX_GPU_FEATURES + 4 * MAX_BANK_IMAGES;

#[derive(Debug, thiserror::Error)]
pub enum GpuClassifyError {
    #[error(transparent)]
    Gpu(#[from] GpuError),
    #[error(transparent)]
    Features(#[from] FeatureError),
    #[error("no volume has been uploaded to the GPU classifier")]
    NoVolume,
    #[error("GPU classification: {0}")]
    Unsupported(String),
}

impl From<ModelBlockError> for GpuClassifyError {
    fn from(e: ModelBlockError) -> Self {
        match e {
            ModelBlockError::Unsupported(why) => GpuClassifyError::Unsupported(why),
            ModelBlockError::Gpu(e) => GpuClassifyError::Gpu(e),
        }
    }
}

/// Texel format of the certainty image.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub enum CertaintyFormat {
    /// 16-bit UNORM: quantisation error ≤ 0.5/65535; half the memory.
    #[default]
    R16Unorm,
    R32Float,
}

impl CertaintyFormat {
    fn texel(self) -> TexelFormat {
        match self {
            CertaintyFormat::R16Unorm => TexelFormat::R16Unorm,
            CertaintyFormat::R32Float => TexelFormat::R32Float,
        }
    }
}

/// Where MLP weights / SVM support vectors are read from.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub enum WeightSource {
    /// MLP: push constants if the net fits, else a uniform block, else a
    /// storage buffer. SVM: uniform-block chunks.
    #[default]
    Auto,
    PushConstants,
    Uniform,
    Storage,
}

impl WeightSource {
    /// Resolves [`WeightSource::Auto`] for an MLP of `n_weights` parameters
    /// (push constants, else uniform block, else storage buffer); a forced
    /// source is returned as is.
    pub(crate) fn for_mlp(self, n_weights: usize) -> WeightSource {
        match self {
            WeightSource::Auto if n_weights <= MLP_PUSH_WEIGHTS => WeightSource::PushConstants,
            WeightSource::Auto if n_weights <= 4 * MLP_UNIFORM_VEC4S => WeightSource::Uniform,
            WeightSource::Auto => WeightSource::Storage,
            forced => forced,
        }
    }
}

#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct GpuClassifyOptions {
    pub format: CertaintyFormat,
    pub weights: WeightSource,
    /// Workgroup size; the product must not exceed
    /// maxComputeWorkGroupInvocations.
    pub local_size: [u32; 3],
    /// How the feature bank is filtered and stored (bank models only).
    pub bank: BankOptions,
}

impl Default for GpuClassifyOptions {
    fn default() -> Self {
        GpuClassifyOptions {
            format: CertaintyFormat::default(),
            weights: WeightSource::Auto,
            local_size: DEFAULT_LOCAL_SIZE,
            bank: BankOptions::default(),
        }
    }
}

/// Which shader variant ran.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum ShaderPath {
    MlpPushConstants,
    MlpUniform,
    MlpStorage,
    /// Support vectors in uniform-block chunks, one dispatch per chunk.
    SvmUniform,
    /// Support vectors in one storage buffer, staged via shared memory.
    SvmStorage,
}

/// Seconds spent per stage. `*_gpu_s` come from GPU timestamps (device
/// clock, only the commands themselves) and are `None` where the queue family
/// has no timestamps; `*_wall_s` are host wall time around the whole step,
/// including host-side copies and conversions and waiting on fences.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct GpuTiming {
    /// Volume upload (of the last [`GpuClassifier::upload`]), including
    /// conversion to the texel format.
    pub upload_wall_s: f64,
    /// The upload's copy commands, summed over staging slabs.
    pub upload_gpu_s: Option<f64>,
    /// Model buffers, descriptor set and pipeline creation (host wall time).
    pub setup_s: f64,
    /// The classify submission (barriers and dispatches), waited on.
    pub dispatch_wall_s: f64,
    /// The classify dispatches.
    pub dispatch_gpu_s: Option<f64>,
    /// Certainty image readback and conversion to f32 (0 when the
    /// certainty stays on the GPU).
    pub readback_wall_s: f64,
    /// Feature-bank extraction (host wall time, and its passes from
    /// timestamps); 0 / None without a bank.
    pub bank_wall_s: f64,
    pub bank_gpu_s: Option<f64>,
    /// The readback's copy commands, summed over staging slabs.
    pub readback_gpu_s: Option<f64>,
}

/// A certainty volume read back from the GPU.
#[derive(Debug, Clone)]
pub struct GpuCertainty {
    /// One value in [0, 1] per voxel, x fastest.
    pub values: Vec<f32>,
    pub path: ShaderPath,
    pub timing: GpuTiming,
    /// GPU memory the feature bank took (bank models only).
    pub bank_memory: Option<BankMemory>,
}

/// The certainty still on the GPU (for the renderer).
#[derive(Debug)]
pub struct GpuCertaintyImage {
    pub image: Image3d,
    pub path: ShaderPath,
    pub timing: GpuTiming,
    /// GPU memory the feature bank took (freed after the dispatch).
    pub bank_memory: Option<BankMemory>,
}

/// Uploads a volume once and classifies it with any number of models.
pub struct GpuClassifier {
    ctx: Arc<GpuContext>,
    staging: Staging,
    /// Possibly shared with a [`super::RayCaster`] ([`SharedVolume`]).
    volume: Option<Arc<GpuVolumeImage>>,
    /// Set when the uploaded volume is a brick of a larger one: positions
    /// then come from whole-volume indices.
    placement: Option<BrickPlacement>,
    upload: TransferTiming,
    /// The last bank's feature images on this volume (dropped with it).
    bank_cache: Option<(BankKey, GpuBankImages)>,
}

impl std::fmt::Debug for GpuClassifier {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("GpuClassifier")
            .field("adapter", &self.ctx.adapter().name)
            .field("volume", &self.volume.as_ref().map(|v| v.dims))
            .finish_non_exhaustive()
    }
}

impl GpuClassifier {
    pub fn new(ctx: &Arc<GpuContext>) -> GpuClassifier {
        GpuClassifier {
            ctx: Arc::clone(ctx),
            staging: Staging::new(ctx, DEFAULT_STAGING_BYTES),
            volume: None,
            placement: None,
            upload: TransferTiming::default(),
            bank_cache: None,
        }
    }

    /// Uploads a brick of a larger volume (`brick` holds its voxels, halo
    /// included; `placement` says where it lies). Neighbours clamp at the
    /// brick's faces, positions follow the whole volume: the brick's interior
    /// gets the whole-volume features (to f32 rounding of the position
    /// offset, see [`brick_position_from_voxel`]).
    pub fn upload_brick(
        &mut self,
        brick: &Volume,
        placement: &BrickPlacement,
    ) -> Result<f64, GpuClassifyError> {
        if brick.dims() != placement.dims {
            return Err(GpuClassifyError::Unsupported(format!(
                "brick of {:?} voxels placed as {:?}",
                brick.dims(),
                placement.dims
            )));
        }
        let wall_s = self.upload(brick)?;
        self.placement = Some(*placement);
        Ok(wall_s)
    }

    pub fn context(&self) -> &Arc<GpuContext> {
        &self.ctx
    }

    /// Drops the feature-bank images kept for reuse (the next bank model
    /// filters afresh; for timing).
    pub fn forget_bank(&mut self) {
        self.bank_cache = None;
    }

    /// GPU bytes of the feature-bank images kept for reuse (0 without).
    pub fn bank_bytes(&self) -> u64 {
        self.bank_cache
            .as_ref()
            .map_or(0, |(_, b)| b.memory.images_bytes)
    }

    /// Uploads `volume` (replacing any earlier one); returns the wall seconds
    /// taken (GPU seconds are in each result's [`GpuTiming`]).
    /// The uploaded volume as a handle a [`super::RayCaster`] (or another
    /// classifier) of the same context can use without a second upload.
    pub fn shared_volume(&self) -> Option<SharedVolume> {
        self.volume
            .as_ref()
            .map(|v| SharedVolume::new(&self.ctx, v))
    }

    /// Classifies `volume` (uploaded by a ray caster or another classifier
    /// of the same context) instead of an own copy; replaces any earlier one.
    pub fn use_volume(&mut self, volume: &SharedVolume) -> Result<(), GpuClassifyError> {
        volume.check_context(&self.ctx)?;
        self.bank_cache = None;
        self.volume = Some(volume.image());
        self.upload = TransferTiming::default();
        Ok(())
    }

    pub fn upload(&mut self, volume: &Volume) -> Result<f64, GpuClassifyError> {
        let start = Instant::now();
        let texels = VolumeTexels::new(volume).map_err(|e| GpuClassifyError::Unsupported(e.0))?;
        self.volume = None; // free the old image first
        self.placement = None;
        self.bank_cache = None;
        let (image, transfer) = texels.upload(&self.ctx, &mut self.staging, "classify volume")?;
        self.volume = Some(Arc::new(image));
        self.upload = TransferTiming {
            wall_s: start.elapsed().as_secs_f64(),
            gpu_s: transfer.gpu_s,
        };
        Ok(self.upload.wall_s)
    }

    /// The feature bank of `spec` filtered on the GPU from the uploaded
    /// volume, read back in [`crate::features::BankSpec::names`] order (for
    /// tests and format measurements; classification keeps them on the GPU).
    pub fn bank_features(
        &mut self,
        spec: &FeatureSpec,
        options: BankOptions,
    ) -> Result<(Vec<Vec<f32>>, GpuBankImages), GpuClassifyError> {
        let volume = self.volume.as_ref().ok_or(GpuClassifyError::NoVolume)?;
        volume.check_spec(spec)?;
        let placement = self.placement.as_ref();
        let params = placed_feature_params(spec, volume, placement);
        let mut images = extract_bank(
            &self.ctx,
            &mut self.staging,
            volume,
            &params,
            placement,
            spec,
            options,
        )?;
        let features = images.read_back(&mut self.staging)?;
        Ok((features, images))
    }

    /// Classifies the uploaded volume and reads the certainty back as f32.
    pub fn classify(
        &mut self,
        classifier: &AnyClassifier,
        spec: &FeatureSpec,
        options: &GpuClassifyOptions,
    ) -> Result<GpuCertainty, GpuClassifyError> {
        let mut out = self.classify_to_image(classifier, spec, options)?;
        let start = Instant::now();
        let (bytes, transfer) = self.staging.readback_image_3d_timed(&mut out.image)?;
        let values = match options.format {
            CertaintyFormat::R16Unorm => bytes
                .chunks_exact(2)
                .map(|b| f32::from(u16::from_ne_bytes([b[0], b[1]])) / 65535.0)
                .collect(),
            CertaintyFormat::R32Float => bytes
                .chunks_exact(4)
                .map(|b| f32::from_ne_bytes([b[0], b[1], b[2], b[3]]))
                .collect(),
        };
        out.timing.readback_wall_s = start.elapsed().as_secs_f64();
        out.timing.readback_gpu_s = transfer.gpu_s;
        Ok(GpuCertainty {
            values,
            path: out.path,
            timing: out.timing,
            bank_memory: out.bank_memory,
        })
    }

    /// Classifies the uploaded volume into a certainty image left in
    /// [`ImageState::COMPUTE_WRITE`] (GENERAL layout).
    pub fn classify_to_image(
        &mut self,
        classifier: &AnyClassifier,
        spec: &FeatureSpec,
        options: &GpuClassifyOptions,
    ) -> Result<GpuCertaintyImage, GpuClassifyError> {
        let setup_start = Instant::now();
        let volume = self.volume.as_ref().ok_or(GpuClassifyError::NoVolume)?;
        volume.check_spec(spec)?;
        let n_features = spec.len();
        if classifier.n_inputs() != n_features {
            return Err(FeatureError::InvalidSpec(format!(
                "the classifier takes {} inputs, the feature spec defines {n_features}",
                classifier.n_inputs()
            ))
            .into());
        }
        if spec.bank.is_none() && n_features > MAX_GPU_FEATURES {
            return Err(GpuClassifyError::Unsupported(format!(
                "{n_features} features (the shaders hold at most {MAX_GPU_FEATURES})"
            )));
        }

        // The shaders write the certainty image without a format qualifier
        // (one shader for R16 and R32F); GpuContext enables the feature
        // wherever the device has it.
        if !self.ctx.adapter().storage_image_write_without_format {
            return Err(GpuClassifyError::Unsupported(format!(
                "{} lacks shaderStorageImageWriteWithoutFormat; use --device cpu",
                self.ctx.adapter().name
            )));
        }
        let invocations: u64 = options.local_size.iter().map(|&s| u64::from(s)).product();
        let max_invocations = self.ctx.adapter().max_compute_work_group_invocations;
        if invocations == 0 || invocations > u64::from(max_invocations) {
            return Err(GpuError::LimitExceeded {
                what: format!("workgroup {:?}", options.local_size),
                detail: format!(
                    "1..={max_invocations} invocations (maxComputeWorkGroupInvocations)"
                ),
            }
            .into());
        }

        let params = placed_feature_params(spec, volume, self.placement.as_ref());
        // The bank's images first (the kernels follow the whole volume's
        // dims when this is a brick), and the model's input order for them.
        // Images of the same bank on the same volume are reused (a model
        // retrained on the same inputs keeps its bank and normalisation).
        let bank_key = BankKey::new(spec, options.bank);
        let mut bank_reused = false;
        let bank_images: Option<GpuBankImages> = match &bank_key {
            Some(key) => match self.bank_cache.take() {
                Some((k, images)) if k == *key => {
                    bank_reused = true;
                    Some(images)
                }
                _ => Some(extract_bank(
                    &self.ctx,
                    &mut self.staging,
                    volume,
                    &params,
                    self.placement.as_ref(),
                    spec,
                    options.bank,
                )?),
            },
            None => None,
        };
        let gpu_order = bank_images
            .as_ref()
            .map(|b| bank::gpu_input_order(spec, &b.packing));
        let n_gpu_inputs = gpu_order.as_ref().map_or(n_features, Vec::len);
        if n_gpu_inputs > MAX_GPU_BANK_FEATURES {
            return Err(GpuClassifyError::Unsupported(format!(
                "{n_gpu_inputs} GPU inputs with the bank's padding (the shaders hold at most {MAX_GPU_BANK_FEATURES})"
            )));
        }
        let mut params_buffer = Buffer::new(
            &self.ctx,
            "classify feature params",
            std::mem::size_of::<FeatureParams>() as u64,
            vk::BufferUsageFlags::UNIFORM_BUFFER,
            MemoryLocation::CpuToGpu,
        )?;
        params_buffer.write(0, bytemuck::bytes_of(&params))?;

        let mut spec_consts = ClassifySpecialization {
            channels: spec.channels as u32,
            use_value: spec.inputs.value.into(),
            use_gradient: spec.inputs.gradient.into(),
            use_neighbors: spec.inputs.neighbors.into(),
            use_position: spec.inputs.position.is_some().into(),
            decode_round: volume.decode_round.into(),
            local_size: options.local_size,
            hidden: 0,
            svm_direct: 0,
        };

        let model = match classifier {
            AnyClassifier::Mlp(mlp) => {
                spec_consts.hidden = mlp.hidden() as u32;
                let theta = match &gpu_order {
                    Some(order) => bank::permute_mlp_parameters(
                        mlp.parameters(),
                        mlp.n_inputs(),
                        mlp.hidden(),
                        order,
                    ),
                    None => mlp.parameters().to_vec(),
                };
                let net = NetShape {
                    inputs: mlp.n_inputs(),
                    hidden: mlp.hidden(),
                    bank: bank_images.is_some(),
                };
                mlp_model(&self.ctx, &mut self.staging, &theta, net, options.weights)?
            }
            AnyClassifier::Svm(svm) => {
                spec_consts.svm_direct = svm.model().direct_distance().into();
                let bank_inputs =
                    gpu_order
                        .as_deref()
                        .zip(bank_images.as_ref())
                        .map(|(order, b)| BankInputs {
                            order,
                            pad_value: b.format.pad_value(),
                        });
                svm_model(
                    &self.ctx,
                    &mut self.staging,
                    svm.model(),
                    options.weights,
                    bank_inputs,
                )?
            }
        };

        let dims_u32 = volume.image.dims();
        let mut out = Image3d::new(
            &self.ctx,
            "certainty",
            options.format.texel(),
            dims_u32,
            vk::ImageUsageFlags::STORAGE | vk::ImageUsageFlags::SAMPLED,
        )?;
        // Running sums between SVM chunk dispatches (1 voxel when unused:
        // the binding must still hold an image).
        // The bank shaders declare binding 4 whatever the model.
        let partial_kind = match model.partial {
            PartialSums::Unused if bank_images.is_some() => PartialSums::Dummy,
            kind => kind,
        };
        let mut partial = match partial_kind {
            PartialSums::Unused => None,
            PartialSums::Dummy | PartialSums::Full => Some(Image3d::new(
                &self.ctx,
                "SVM partial sums",
                TexelFormat::R32Float,
                if partial_kind == PartialSums::Full {
                    dims_u32
                } else {
                    [1, 1, 1]
                },
                vk::ImageUsageFlags::STORAGE,
            )?),
        };
        let mut bindings = vec![
            BindingKind::SampledImage,
            BindingKind::StorageImage,
            BindingKind::UniformBuffer,
        ];
        bindings.extend(model.model_binding);
        if partial.is_some() {
            bindings.push(BindingKind::StorageImage);
        }
        // Unused bank bindings sample a 1-voxel image.
        let mut bank_dummy = None;
        let spec_words: Vec<u32> = match &bank_images {
            Some(b) => {
                debug_assert_eq!(bindings.len(), bank::BANK_IMAGE_BINDING_0);
                bindings.extend([BindingKind::SampledImage; MAX_BANK_IMAGES]);
                let mut d = Image3d::new(
                    &self.ctx,
                    "bank unused image",
                    TexelFormat::Rgba16Float,
                    [1, 1, 1],
                    vk::ImageUsageFlags::SAMPLED,
                )?;
                self.ctx
                    .submit_one_shot("bank unused image layout", |cmd| {
                        d.cmd_transition(cmd, ImageState::SHADER_READ)
                    })?;
                bank_dummy = Some(d);
                BankClassifySpecialization {
                    base: spec_consts,
                    n_bank_images: b.images.len() as u32,
                    bank_unorm: u32::from(b.format == BankFormat::R16Unorm),
                }
                .words()
                .to_vec()
            }
            None => spec_consts.words().to_vec(),
        };
        let pipeline = ComputePipeline::new_specialized(
            &self.ctx,
            model.shader.name,
            model.shader,
            &bindings,
            model.passes.first().map_or(0, |p| p.push.len() as u32),
            model.passes.len() as u32,
            &spec_words,
        )?;
        let mut sets = Vec::with_capacity(model.passes.len());
        for pass in &model.passes {
            let mut resources = vec![
                Descriptor::SampledImage(&volume.image),
                Descriptor::StorageImage(&out),
                Descriptor::UniformBuffer(&params_buffer),
            ];
            match (&pass.buffer, model.model_binding) {
                (Some(b), Some(BindingKind::UniformBuffer)) => {
                    resources.push(Descriptor::UniformBuffer(b))
                }
                (Some(b), Some(_)) => resources.push(Descriptor::StorageBuffer(b)),
                _ => {}
            }
            if let Some(image) = &partial {
                resources.push(Descriptor::StorageImage(image));
            }
            if let (Some(b), Some(d)) = (&bank_images, &bank_dummy) {
                for i in 0..MAX_BANK_IMAGES {
                    resources.push(Descriptor::SampledImage(b.images.get(i).unwrap_or(d)));
                }
            }
            sets.push(pipeline.create_set(&resources)?);
        }
        let timestamps = Timestamps::new_if_supported(&self.ctx, "classify timestamps", 2)?;
        let setup_s = setup_start.elapsed().as_secs_f64();

        let dispatch_start = Instant::now();

        let groups = workgroup_count(dims_u32, options.local_size);
        self.ctx.submit_one_shot("classify dispatch", |cmd| {
            if let Some(t) = &timestamps {
                t.cmd_reset(cmd);
            }
            out.cmd_transition(cmd, ImageState::COMPUTE_WRITE);
            if let Some(image) = &mut partial {
                image.cmd_transition(cmd, COMPUTE_READ_WRITE);
            }
            if let Some(t) = &timestamps {
                t.cmd_write(cmd, vk::PipelineStageFlags::TOP_OF_PIPE, 0);
            }
            for (pass, &set) in model.passes.iter().zip(&sets) {
                pipeline.cmd_dispatch(cmd, Some(set), &pass.push, groups)?;
                if let Some(image) = &mut partial {
                    // The next chunk reads what this one wrote.
                    image.cmd_transition(cmd, COMPUTE_READ_WRITE);
                }
            }
            if let Some(t) = &timestamps {
                t.cmd_write(cmd, vk::PipelineStageFlags::COMPUTE_SHADER, 1);
            }
            Ok::<_, GpuError>(())
        })??;
        let dispatch_wall_s = dispatch_start.elapsed().as_secs_f64();
        let dispatch_gpu_s = match &timestamps {
            Some(t) => Some(t.elapsed_s(0, 1)?),
            None => None,
        };
        // Buffers and pipeline are dropped here, after the fenced submission.
        let result = Ok(GpuCertaintyImage {
            image: out,
            path: model.path,
            timing: GpuTiming {
                upload_wall_s: self.upload.wall_s,
                upload_gpu_s: self.upload.gpu_s,
                setup_s,
                dispatch_wall_s,
                dispatch_gpu_s,
                readback_wall_s: 0.0,
                readback_gpu_s: None,
                bank_wall_s: match &bank_images {
                    Some(b) if !bank_reused => b.wall_s,
                    _ => 0.0,
                },
                bank_gpu_s: bank_images
                    .as_ref()
                    .filter(|_| !bank_reused)
                    .and_then(|b| b.gpu_s),
            },
            bank_memory: bank_images.as_ref().map(|b| b.memory),
        });
        if let (Some(key), Some(images)) = (bank_key, bank_images) {
            self.bank_cache = Some((key, images));
        }
        result
    }
}

/// An MLP's shape as the shaders see it (errors name the CPU net).
#[derive(Clone, Copy, Debug)]
struct NetShape {
    inputs: usize,
    hidden: usize,
    /// The `classify_bank_mlp_*` shaders (no push-constant variant: a bank
    /// net never has 32 parameters or fewer).
    bank: bool,
}

fn mlp_model(
    ctx: &Arc<GpuContext>,
    staging: &mut Staging,
    theta: &[f32],
    net: NetShape,
    source: WeightSource,
) -> Result<Model, GpuClassifyError> {
    let name = format!("MLP {}-{}-1", net.inputs, net.hidden);
    let storage_range = ctx.adapter().max_storage_buffer_range_bytes;
    let weights = mlp_weights(storage_range, theta, &name, source, !net.bank)?;
    let (uniform_shader, storage_shader) = if net.bank {
        (
            &shaders::CLASSIFY_BANK_MLP_UNIFORM,
            &shaders::CLASSIFY_BANK_MLP_STORAGE,
        )
    } else {
        (
            &shaders::CLASSIFY_MLP_UNIFORM,
            &shaders::CLASSIFY_MLP_STORAGE,
        )
    };
    Ok(match weights.block {
        MlpBlock::Push(push) => {
            Model::single(&shaders::CLASSIFY_MLP_PUSH, weights.path, push, None)
        }
        MlpBlock::Uniform(bytes) => {
            let buffer = device_buffer(
                ctx,
                staging,
                "MLP uniform weights",
                &bytes,
                vk::BufferUsageFlags::UNIFORM_BUFFER,
            )?;
            Model::single(
                uniform_shader,
                weights.path,
                Vec::new(),
                Some((buffer, BindingKind::UniformBuffer)),
            )
        }
        MlpBlock::Storage(bytes) => {
            let buffer = device_buffer(
                ctx,
                staging,
                "MLP storage weights",
                &bytes,
                vk::BufferUsageFlags::STORAGE_BUFFER,
            )?;
            Model::single(
                storage_shader,
                weights.path,
                Vec::new(),
                Some((buffer, BindingKind::StorageBuffer)),
            )
        }
    })
}

/// A bank model's GPU input order ([`bank::gpu_input_order`]) and the
/// value the shaders see in padding slots.
#[derive(Clone, Copy, Debug)]
pub(crate) struct BankInputs<'a> {
    pub order: &'a [Option<usize>],
    pub pad_value: f32,
}

/// The header every RBF-SVM shader reads (compute pass push constants, the
/// POST SVM block's first vec4): −γ log2 e, bias, Platt slope × log2 e and
/// `n_records` support-vector records.
pub(crate) fn svm_header(svm: &SvmModel, n_records: usize) -> SvmParams {
    let log2e = std::f64::consts::LOG2_E;
    SvmParams {
        neg_gamma_log2e: (-svm.gamma() * log2e) as f32,
        bias: svm.bias() as f32,
        slope_log2e: (svm.platt_slope() * log2e) as f32,
        n_records: u32::try_from(n_records).unwrap_or(u32::MAX),
    }
}

fn svm_model(
    ctx: &Arc<GpuContext>,
    staging: &mut Staging,
    svm: &SvmModel,
    source: WeightSource,
    bank: Option<BankInputs>,
) -> Result<Model, GpuClassifyError> {
    let (center_vec4s, record_vec4s, shader) = match bank {
        Some(_) => (
            SVM_BANK_CENTER_VEC4S,
            SVM_UNIFORM_VEC4S - SVM_BANK_CENTER_VEC4S,
            &shaders::CLASSIFY_BANK_SVM,
        ),
        None => (
            SVM_CENTER_VEC4S,
            SVM_UNIFORM_RECORD_VEC4S,
            &shaders::CLASSIFY_SVM,
        ),
    };
    let prepared = svm_prepare(svm, center_vec4s, bank);
    let source = match source {
        // The bank shaders have the uniform-chunk variant only (a shared
        // tile of 128 records of 88 inputs would pass 32 KiB).
        WeightSource::Storage if bank.is_some() => WeightSource::Uniform,
        s => s,
    };
    match source {
        WeightSource::PushConstants => Err(GpuClassifyError::Unsupported(
            "SVM support vectors cannot live in push constants; use uniform or storage".into(),
        )),
        WeightSource::Auto | WeightSource::Uniform => {
            let per_chunk = record_vec4s / prepared.record_floats * 4;
            let n_sv = svm.n_support();
            // At least one pass, even for a model without support vectors.
            let n_chunks = n_sv.div_ceil(per_chunk).max(1);
            let mut passes = Vec::with_capacity(n_chunks);
            for chunk in 0..n_chunks {
                let first = chunk * per_chunk;
                let count = per_chunk.min(n_sv - first.min(n_sv));
                let mut block = vec![0.0f32; 4 * SVM_UNIFORM_VEC4S];
                block[..4 * center_vec4s].copy_from_slice(&prepared.center);
                let records = &prepared.records
                    [first * prepared.record_floats..(first + count) * prepared.record_floats];
                block[4 * center_vec4s..][..records.len()].copy_from_slice(records);
                let buffer = device_buffer(
                    ctx,
                    staging,
                    &format!("SVM uniform chunk {}/{n_chunks}", chunk + 1),
                    bytemuck::cast_slice(&block),
                    vk::BufferUsageFlags::UNIFORM_BUFFER,
                )?;
                let header = svm_header(svm, count);
                let push = SvmChunkParams {
                    neg_gamma_log2e: header.neg_gamma_log2e,
                    bias: header.bias,
                    slope_log2e: header.slope_log2e,
                    n_records: header.n_records,
                    flags: u32::from(chunk == 0) | (u32::from(chunk + 1 == n_chunks) << 1),
                };
                passes.push(Pass {
                    push: bytemuck::bytes_of(&push).to_vec(),
                    buffer: Some(buffer),
                });
            }
            Ok(Model {
                shader,
                path: ShaderPath::SvmUniform,
                passes,
                model_binding: Some(BindingKind::UniformBuffer),
                partial: if n_chunks > 1 {
                    PartialSums::Full
                } else {
                    PartialSums::Dummy
                },
            })
        }
        WeightSource::Storage => {
            let n_records = svm.n_support().div_ceil(SVM_TILE) * SVM_TILE;
            let mut floats = prepared.center.clone();
            floats.extend_from_slice(&prepared.records);
            floats.resize(
                4 * SVM_CENTER_VEC4S + n_records * prepared.record_floats,
                0.0,
            );
            let bytes = storage_block(
                ctx.adapter().max_storage_buffer_range_bytes,
                &format!("{} support vectors", svm.n_support()),
                &floats,
            )?;
            let buffer = device_buffer(
                ctx,
                staging,
                "SVM support vectors",
                &bytes,
                vk::BufferUsageFlags::STORAGE_BUFFER,
            )?;
            let push = svm_header(svm, n_records);
            Ok(Model::single(
                &shaders::CLASSIFY_SVM_STORAGE,
                ShaderPath::SvmStorage,
                bytemuck::bytes_of(&push).to_vec(),
                Some((buffer, BindingKind::StorageBuffer)),
            ))
        }
    }
}

/// A device-local buffer holding `data`, uploaded through staging.
fn device_buffer(
    ctx: &Arc<GpuContext>,
    staging: &mut Staging,
    name: &str,
    data: &[u8],
    usage: vk::BufferUsageFlags,
) -> Result<Buffer, GpuError> {
    let buffer = Buffer::new(
        ctx,
        name,
        data.len() as u64,
        usage | vk::BufferUsageFlags::TRANSFER_DST,
        MemoryLocation::GpuOnly,
    )?;
    staging.upload_buffer(&buffer, 0, data)?;
    Ok(buffer)
}

/// One classifier, ready for the dispatch(es).
struct Model {
    shader: &'static Spirv,
    path: ShaderPath,
    /// One dispatch each, in order.
    passes: Vec<Pass>,
    /// What binding 3 holds (none for push-constant weights).
    model_binding: Option<BindingKind>,
    /// Binding 4 (SVM uniform chunks only).
    partial: PartialSums,
}

struct Pass {
    push: Vec<u8>,
    buffer: Option<Buffer>,
}

#[derive(Clone, Copy, Debug, PartialEq, Eq)]
enum PartialSums {
    Unused,
    /// A 1-voxel image: declared by the shader, never touched (one chunk).
    Dummy,
    Full,
}

impl Model {
    fn single(
        shader: &'static Spirv,
        path: ShaderPath,
        push: Vec<u8>,
        buffer: Option<(Buffer, BindingKind)>,
    ) -> Model {
        let model_binding = buffer.as_ref().map(|(_, kind)| *kind);
        Model {
            shader,
            path,
            passes: vec![Pass {
                push,
                buffer: buffer.map(|(b, _)| b),
            }],
            model_binding,
            partial: PartialSums::Unused,
        }
    }
}

/// Read and written by successive compute dispatches (GENERAL layout).
const COMPUTE_READ_WRITE: ImageState = ImageState {
    layout: vk::ImageLayout::GENERAL,
    stage: vk::PipelineStageFlags::COMPUTE_SHADER,
    access: vk::AccessFlags::from_raw(
        vk::AccessFlags::SHADER_READ.as_raw() | vk::AccessFlags::SHADER_WRITE.as_raw(),
    ),
};

/// The position matrix for brick-local voxel indices: the whole volume's
/// matrix with its translation column moved by the brick origin (composed in
/// f64, rounded once to f32; the CPU path instead converts whole-volume
/// indices, so positions may differ in the last bit).
pub fn brick_position_from_voxel(spec: &FeatureSpec, p: &BrickPlacement) -> [[f32; 4]; 3] {
    let whole = spec.grid_constants_for(p.volume_dims, p.spacing_mm, &p.world_from_voxel);
    let o = p.origin.map(|v| v as f64);
    whole.position_from_voxel.map(|row| {
        let t = f64::from(row[3])
            + f64::from(row[0]) * o[0]
            + f64::from(row[1]) * o[1]
            + f64::from(row[2]) * o[2];
        [row[0], row[1], row[2], t as f32]
    })
}

/// [`feature_params`] of an uploaded volume that may be a brick of a larger
/// one (`placement`): positions then follow whole-volume indices.
fn placed_feature_params(
    spec: &FeatureSpec,
    volume: &GpuVolumeImage,
    placement: Option<&BrickPlacement>,
) -> FeatureParams {
    let mut params = feature_params(spec, volume);
    if let Some(p) = placement {
        params.position_from_voxel = brick_position_from_voxel(spec, p);
    }
    params
}

/// The bank of `spec` on `volume`; a brick (`placement`) filters with the
/// whole volume's kernel radii, so its interior gets the whole volume's
/// features.
fn extract_bank(
    ctx: &Arc<GpuContext>,
    staging: &mut Staging,
    volume: &GpuVolumeImage,
    params: &FeatureParams,
    placement: Option<&BrickPlacement>,
    spec: &FeatureSpec,
    options: BankOptions,
) -> Result<GpuBankImages, GpuClassifyError> {
    let volume_dims = placement.map_or(volume.dims, |p| p.volume_dims);
    bank::extract(ctx, staging, volume, params, spec, volume_dims, options)
}

fn feature_params(spec: &FeatureSpec, volume: &GpuVolumeImage) -> FeatureParams {
    feature_params_for(
        spec,
        volume.dims,
        volume.spacing_mm,
        &volume.world_from_voxel,
        [volume.decode_scale, volume.decode_offset],
    )
}

/// The `FeatureParams` block (shaders/lib/features.glsl) for a volume on the
/// GPU: shared by the classify and the ray-cast shaders, so PRE and POST see
/// the same features. `decode` = [scale, offset] turning the texel back into
/// the stored value.
pub(crate) fn feature_params_for(
    spec: &FeatureSpec,
    dims: [usize; 3],
    spacing_mm: [f32; 3],
    world_from_voxel: &glam::DMat4,
    decode: [f32; 2],
) -> FeatureParams {
    let consts = spec.grid_constants_for(dims, spacing_mm, world_from_voxel);
    let mut norm_offset = [0.0; 4];
    let mut norm_scale = [0.0; 4];
    for (c, norm) in spec.norm.iter().enumerate().take(4) {
        norm_offset[c] = norm.offset;
        norm_scale[c] = norm.scale;
    }
    let [hx, hy, hz] = consts.half_inv_spacing;
    FeatureParams {
        // Dims fit i32: Image3d::new checked them against max3DImageDimension.
        dims: [
            consts.dims[0] as i32,
            consts.dims[1] as i32,
            consts.dims[2] as i32,
            0,
        ],
        half_inv_spacing: [hx, hy, hz, spec.gradient_scale],
        position_from_voxel: consts.position_from_voxel,
        norm_offset,
        norm_scale,
        decode: [decode[0], decode[1], 0.0, 0.0],
    }
}

/// Support vectors prepared for the shaders (see shaders/lib/svm.glsl).
pub(crate) struct SvmPrepared {
    /// `4 * center_vec4s` floats: the centroid, zero-padded.
    pub center: Vec<f32>,
    /// `n_support * record_floats`: s', ks, αᵢyᵢ, zero padding per record.
    pub records: Vec<f32>,
    pub record_floats: usize,
}

/// Same f64 → f32 preparation as the CPU fast path (`classify::svm`
/// fast.rs: centroid in f64, s' = 2γ log2(e) (s − c), ks = −γ log2(e) |s − c|²;
/// direct form for extreme γ: s' = s − c in f32 from the f32 centroid,
/// ks = −γ log2(e)), so both sides sum the same numbers.
///
/// With `bank`, the support vectors are first permuted into the shaders'
/// input order, padding slots set to the value the voxel vectors have
/// there: the centroid then equals it too, so padding adds nothing.
pub(crate) fn svm_prepare(
    svm: &SvmModel,
    center_vec4s: usize,
    bank: Option<BankInputs>,
) -> SvmPrepared {
    let cpu_nf = svm.n_features();
    let permuted: Option<Vec<f32>> = bank.map(|b| {
        svm.support_vectors()
            .chunks_exact(cpu_nf.max(1))
            .flat_map(|row| b.order.iter().map(|f| f.map_or(b.pad_value, |f| row[f])))
            .collect()
    });
    let nf = bank.map_or(cpu_nf, |b| b.order.len());
    let support_vectors = permuted.as_deref().unwrap_or(svm.support_vectors());
    let n_sv = svm.n_support();
    let rec = 4 * svm_record_vec4s(nf);
    let mut center = vec![0.0f64; nf];
    for row in support_vectors.chunks_exact(nf.max(1)) {
        for (c, &v) in center.iter_mut().zip(row) {
            *c += f64::from(v);
        }
    }
    for c in &mut center {
        *c /= n_sv.max(1) as f64;
    }
    let gamma = svm.gamma();
    let log2e = std::f64::consts::LOG2_E;
    let mut center_f32 = vec![0.0f32; 4 * center_vec4s];
    for (dst, &c) in center_f32.iter_mut().zip(&center) {
        *dst = c as f32;
    }
    let direct = svm.direct_distance();
    let mut records = vec![0.0f32; n_sv * rec];
    for ((row, &coef), r) in support_vectors
        .chunks_exact(nf.max(1))
        .zip(svm.dual_coef())
        .zip(records.chunks_exact_mut(rec))
    {
        let mut sq = 0.0f64;
        for (f, (&v, &c)) in row.iter().zip(&center).enumerate() {
            let d = f64::from(v) - c;
            sq += d * d;
            r[f] = if direct {
                v - center_f32[f]
            } else {
                (2.0 * gamma * log2e * d) as f32
            };
        }
        r[nf] = if direct {
            (-gamma * log2e) as f32
        } else {
            (-gamma * log2e * sq) as f32
        };
        r[nf + 1] = coef as f32;
    }
    SvmPrepared {
        center: center_f32,
        records,
        record_floats: rec,
    }
}
