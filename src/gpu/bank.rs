//! The multi-scale feature bank on the GPU (definitions in
//! [`crate::features::bank`]): the volume already on the device is
//! filtered there into feature images that preclassification reads.
//!
//! Passes, per scale, mirroring `BankSpec::compute_raw` step for step:
//! 1. `bank_prepare.comp`: the normalised value (or the luminance, and for
//!    RGB smoothing each channel) into an R32F plane, once;
//! 2. `bank_conv.comp`: the z and then the y passes of every Gaussian
//!    derivative the groups need, through workgroup shared memory (the DoG's
//!    inner Gaussian and the structure tensor's outer one too);
//! 3. `bank_products.comp` (structure tensor only): the gradient's six
//!    products, then smoothed by z and y passes;
//! 4. `bank_combine.comp`: the x passes fused with the groups' pointwise
//!    formulas, the per-feature normalisation and the packing of the
//!    scale's features four to an RGBA image ([`BankPacking`]).
//!
//! Filtering uses the CPU's kernels, taps, tap order and separate roundings
//! (`precise`), so smoothed values, gradient magnitudes, Laplacians and DoG
//! equal the CPU's up to the driver's `sqrt`; eigenvalues are f32 on the
//! GPU where the CPU uses f64. The classify shaders take the bank's
//! features in packing order; the model's inputs are permuted to match
//! ([`gpu_input_order`]), so nothing is reordered per voxel.
//!
//! Memory: the feature images (`n_images × voxels × 8` bytes as RGBA16,
//! 16 as RGBA32F) stay while the classifier or renderer uses them; the
//! R32F planes of the passes (up to 11 for the default bank, 21 with
//! structure tensor, DoG and RGB) exist only during extraction
//! ([`BankMemory`]).

use std::sync::Arc;
use std::time::Instant;

use ash::vk;
use gpu_allocator::MemoryLocation;

use super::classify::GpuClassifyError;
use super::gpu_data::{
    BankCombineParams, BankConvParams, BankPrepareParams, BankProductsParams, FeatureParams,
};
use super::volume_texture::GpuVolumeImage;
use super::{
    shaders, workgroup_count, BindingKind, Buffer, ComputePipeline, Descriptor, GpuContext,
    GpuError, Image3d, ImageState, Staging, TexelFormat, Timestamps,
};
use crate::features::bank::{BankGroup, BankSpec, DOG_INNER, ST_OUTER};
use crate::features::filters::Kernel;
use crate::features::FeatureSpec;

/// Feature images one classify pipeline binds (`N_BANK_IMAGES`, 64 slots).
pub const MAX_BANK_IMAGES: usize = 16;
/// Binding of the first feature image in the `classify_bank_*` shaders.
pub const BANK_IMAGE_BINDING_0: usize = super::bindings::CLASSIFY_BANK_0 as usize;
/// Storage images `bank_combine.comp` binds (16 planes, 3 outputs).
const COMBINE_STORAGE_IMAGES: u32 = 19;

/// How the feature images store a normalised feature v ∈ [−0.5, 1.5].
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub enum BankFormat {
    /// RGBA16 UNORM holding (v + 0.5) / 2: error ≤ 1/65535 (1.5e-5), 8
    /// bytes per four features, filterable everywhere.
    #[default]
    R16Unorm,
    /// RGBA16F: error ≤ 2⁻¹¹ relative (≤ 7.3e-4 near 1.5), 8 bytes.
    R16Float,
    /// RGBA32F: exact, 16 bytes.
    R32Float,
}

impl BankFormat {
    pub const ALL: [BankFormat; 3] = [
        BankFormat::R16Unorm,
        BankFormat::R16Float,
        BankFormat::R32Float,
    ];

    fn texel(self) -> TexelFormat {
        match self {
            BankFormat::R16Unorm => TexelFormat::Rgba16Unorm,
            BankFormat::R16Float => TexelFormat::Rgba16Float,
            BankFormat::R32Float => TexelFormat::Rgba32Float,
        }
    }

    pub fn name(self) -> &'static str {
        match self {
            BankFormat::R16Unorm => "r16-unorm",
            BankFormat::R16Float => "r16f",
            BankFormat::R32Float => "r32f",
        }
    }

    /// What the classify shaders read in a padding slot (stored as 0).
    pub fn pad_value(self) -> f32 {
        match self {
            BankFormat::R16Unorm => -0.5,
            BankFormat::R16Float | BankFormat::R32Float => 0.0,
        }
    }

    /// Bytes per feature slot.
    pub fn bytes_per_slot(self) -> u64 {
        self.texel().bytes_per_texel() as u64 / 4
    }

    /// Decodes one stored component (little-endian bytes of the texel
    /// format) to the normalised feature value.
    pub(crate) fn decode(self, bytes: &[u8]) -> f32 {
        match self {
            BankFormat::R16Unorm => {
                let t = f32::from(u16::from_le_bytes([bytes[0], bytes[1]])) / 65535.0;
                t * 2.0 - 0.5
            }
            BankFormat::R16Float => half::f16::from_le_bytes([bytes[0], bytes[1]]).to_f32(),
            BankFormat::R32Float => f32::from_le_bytes([bytes[0], bytes[1], bytes[2], bytes[3]]),
        }
    }
}

/// How the bank is filtered on the GPU.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct BankOptions {
    pub format: BankFormat,
    /// The z/y passes through workgroup shared memory (`Some(true)`) or
    /// straight image loads (`Some(false)`); `None`: shared memory on
    /// GPUs, loads on CPU drivers, where lavapipe's emulated barriers made
    /// the tiled passes 1.4× slower (Colin27, default bank: 16.0 s against
    /// 11.5 s; BENCHMARKS.md).
    pub tiled: Option<bool>,
}

impl BankOptions {
    fn tiled_on(&self, ctx: &GpuContext) -> bool {
        self.tiled.unwrap_or(!ctx.adapter().is_cpu())
    }
}

/// Where each bank feature lives on the GPU: the features of one scale in
/// slot order (groups in [`BankGroup`] order, components within a group),
/// four slots per RGBA image, `images_per_scale` images per scale, scales
/// in order. Padding slots (the last image of a scale) hold 0.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct BankPacking {
    pub slots_per_scale: usize,
    pub images_per_scale: usize,
    pub n_scales: usize,
    /// Per slot (image-major), the bank feature it holds as an index into
    /// [`BankSpec::names`] order; `None` for padding.
    pub slot_feature: Vec<Option<usize>>,
}

impl BankPacking {
    pub fn new(bank: &BankSpec, channels: usize) -> BankPacking {
        let slots_per_scale: usize = bank.groups.iter().map(|g| g.per_scale(channels)).sum();
        let images_per_scale = slots_per_scale.div_ceil(4);
        let n_scales = bank.scales_mm.len();
        let stride = 4 * images_per_scale;
        let mut slot_feature = vec![None; n_scales * stride];
        // BankSpec::names order: group, then scale, then component.
        let mut feature = 0;
        let mut group_slot = 0;
        for &g in &bank.groups {
            let n = g.per_scale(channels);
            for s in 0..n_scales {
                for c in 0..n {
                    slot_feature[s * stride + group_slot + c] = Some(feature);
                    feature += 1;
                }
            }
            group_slot += n;
        }
        BankPacking {
            slots_per_scale,
            images_per_scale,
            n_scales,
            slot_feature,
        }
    }

    pub fn n_images(&self) -> usize {
        self.images_per_scale * self.n_scales
    }
}

/// The classify shaders' input order for `spec` (value, gradient,
/// neighbours, position, then the bank's slots): for each GPU input, the
/// index of the CPU feature it carries ([`FeatureSpec::names`] order), or
/// `None` for a padding slot (weight 0).
pub fn gpu_input_order(spec: &FeatureSpec, packing: &BankPacking) -> Vec<Option<usize>> {
    let layout = spec.layout();
    let mut order = Vec::new();
    let mut run = |start: Option<usize>, n: usize| {
        if let Some(s) = start {
            order.extend((s..s + n).map(Some));
        }
    };
    run(layout.value, spec.channels);
    run(layout.gradient, 1);
    run(layout.neighbors, 6 * spec.channels);
    run(layout.position, 3);
    let bank_start = layout.bank.unwrap_or(0);
    order.extend(
        packing
            .slot_feature
            .iter()
            .map(|f| f.map(|f| bank_start + f)),
    );
    order
}

/// An MLP's parameters (`Mlp::parameters` layout: w1 row-major
/// `[h * n_inputs + f]`, b1, w2, b2) for inputs in `order` (as
/// [`gpu_input_order`] gives it): padding inputs get weight 0.
pub fn permute_mlp_parameters(
    theta: &[f32],
    n_inputs: usize,
    hidden: usize,
    order: &[Option<usize>],
) -> Vec<f32> {
    let n = order.len();
    let mut out = Vec::with_capacity(hidden * n + theta.len() - hidden * n_inputs);
    for h in 0..hidden {
        let row = &theta[h * n_inputs..(h + 1) * n_inputs];
        out.extend(order.iter().map(|f| f.map_or(0.0, |f| row[f])));
    }
    out.extend_from_slice(&theta[hidden * n_inputs..]);
    out
}

/// GPU memory of a bank extraction.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct BankMemory {
    /// The feature images (kept).
    pub images_bytes: u64,
    /// The R32F planes of the passes at their peak (freed after extraction).
    pub planes_bytes: u64,
}

impl BankMemory {
    /// What extracting `bank` on a `dims` grid takes, before allocating.
    pub fn plan(bank: &BankSpec, channels: usize, dims: [usize; 3], format: BankFormat) -> Self {
        let voxels: u64 = dims.iter().map(|&d| d as u64).product();
        let packing = BankPacking::new(bank, channels);
        let planes = Roles::new(bank, channels).plane_count() as u64;
        BankMemory {
            images_bytes: packing.n_images() as u64 * 4 * format.bytes_per_slot() * voxels,
            planes_bytes: planes * 4 * voxels,
        }
    }

    pub fn peak_bytes(&self) -> u64 {
        self.images_bytes + self.planes_bytes
    }
}

/// What a bank's feature images depend on besides the volume they were
/// filtered from (a cache of them is dropped with its volume).
#[derive(Debug, Clone, PartialEq)]
pub(crate) struct BankKey {
    bank: BankSpec,
    norm: Vec<crate::features::ChannelNorm>,
    options: BankOptions,
}

impl BankKey {
    /// None when `spec` has no bank.
    pub(crate) fn new(spec: &FeatureSpec, options: BankOptions) -> Option<BankKey> {
        spec.bank.as_ref().map(|bank| BankKey {
            bank: bank.clone(),
            norm: spec.norm.clone(),
            options,
        })
    }
}

/// The bank's feature images, sampled by the classify and POST shaders.
pub struct GpuBankImages {
    /// In [`ImageState::SHADER_READ`], `packing.n_images()` of them.
    pub images: Vec<Image3d>,
    pub packing: BankPacking,
    pub format: BankFormat,
    pub memory: BankMemory,
    /// Host wall time of the whole extraction (setup and submission).
    pub wall_s: f64,
    /// The passes themselves, from timestamps (None without them).
    pub gpu_s: Option<f64>,
}

impl std::fmt::Debug for GpuBankImages {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("GpuBankImages")
            .field("images", &self.images.len())
            .field("format", &self.format)
            .field("memory", &self.memory)
            .finish_non_exhaustive()
    }
}

impl GpuBankImages {
    /// Reads the features back in [`BankSpec::names`] order (tests and
    /// format measurements).
    pub fn read_back(&mut self, staging: &mut Staging) -> Result<Vec<Vec<f32>>, GpuError> {
        let n_features = self.packing.slot_feature.iter().flatten().count();
        let mut out = vec![Vec::new(); n_features];
        let slot_bytes = self.format.bytes_per_slot() as usize;
        for (i, image) in self.images.iter_mut().enumerate() {
            let bytes = staging.readback_image_3d(image)?;
            for c in 0..4 {
                if let Some(f) = self.packing.slot_feature[4 * i + c] {
                    out[f] = bytes
                        .chunks_exact(4 * slot_bytes)
                        .map(|t| self.format.decode(&t[c * slot_bytes..]))
                        .collect();
                }
            }
        }
        Ok(out)
    }
}

/// The z/y-filtered planes a scale needs, by role (the combine shader's
/// bindings 0..=15).
#[derive(Clone, Copy, Debug)]
struct Roles {
    /// (z order, y order) of bindings 0..=5.
    zy: [bool; 6],
    dog: bool,
    st: bool,
    rgb: bool,
    /// z orders the zy planes start from.
    z: [bool; 3],
}

/// (z order, y order) of the combine shader's bindings 0..=5.
const ZY_ORDERS: [(usize, usize); 6] = [(0, 0), (0, 1), (1, 0), (0, 2), (2, 0), (1, 1)];

impl Roles {
    fn new(bank: &BankSpec, channels: usize) -> Roles {
        let has = |g| bank.groups.contains(&g);
        let smooth_scalar = has(BankGroup::Smooth) && channels == 1;
        let d0 = has(BankGroup::Dog) || smooth_scalar;
        let grad = has(BankGroup::GradientMagnitude) || has(BankGroup::StructureTensor);
        let second = has(BankGroup::Laplacian) || has(BankGroup::Hessian);
        let hess = has(BankGroup::Hessian);
        let zy = [
            d0 || grad || second,
            grad || hess,
            grad || hess,
            second,
            second,
            hess,
        ];
        let mut z = [false; 3];
        for (k, &(zo, _)) in ZY_ORDERS.iter().enumerate() {
            z[zo] |= zy[k];
        }
        Roles {
            zy,
            dog: has(BankGroup::Dog),
            st: has(BankGroup::StructureTensor),
            rgb: has(BankGroup::Smooth) && channels == 3,
            z,
        }
    }

    /// R32F planes alive at once: the source (and RGB channels), z planes,
    /// zy planes, one transient, DoG, six structure-tensor planes, three
    /// smoothed channels.
    fn plane_count(&self) -> usize {
        let count = |v: &[bool]| v.iter().filter(|&&b| b).count();
        1 + if self.rgb { 6 } else { 0 }
            + count(&self.z)
            + count(&self.zy)
            + 1
            + usize::from(self.dog)
            + if self.st { 6 } else { 0 }
    }
}

/// Every kernel of the bank in one buffer: centre tap, then the side.
#[derive(Default)]
struct Taps(Vec<f32>);

/// A kernel's place in [`Taps`].
#[derive(Clone, Copy, Debug)]
struct TapRef {
    offset: i32,
    radius: i32,
    antisymmetric: bool,
}

impl Taps {
    fn push(&mut self, k: &Kernel) -> TapRef {
        let offset = self.0.len() as i32;
        self.0.push(k.centre);
        self.0.extend_from_slice(&k.side);
        TapRef {
            offset,
            radius: k.radius() as i32,
            antisymmetric: k.antisymmetric,
        }
    }
}

/// One scale's kernels, as features::bank's Filters makes them.
struct ScaleKernels {
    /// [axis][order] at σ.
    main: [[TapRef; 3]; 3],
    /// Order 0 per axis at DOG_INNER·σ and ST_OUTER·σ.
    dog: [TapRef; 3],
    st: [TapRef; 3],
    /// σ_mm / spacing per axis (the per-mm, scale-normalising factor).
    k: [f32; 3],
}

impl ScaleKernels {
    fn new(taps: &mut Taps, sigma_mm: f32, spacing_mm: [f32; 3], volume_dims: [usize; 3]) -> Self {
        let s = f64::from(sigma_mm);
        let kernel = |taps: &mut Taps, sigma: f64, a: usize, order: u8| {
            let sv = sigma / f64::from(spacing_mm[a]);
            taps.push(&Kernel::gaussian(order, sv, volume_dims[a]))
        };
        let main = [0, 1, 2].map(|a| [0, 1, 2].map(|o| kernel(taps, s, a, o)));
        let dog = [0, 1, 2].map(|a| kernel(taps, s * DOG_INNER, a, 0));
        let st = [0, 1, 2].map(|a| kernel(taps, s * ST_OUTER, a, 0));
        ScaleKernels {
            main,
            dog,
            st,
            k: spacing_mm.map(|sp| (s / f64::from(sp)) as f32),
        }
    }
}

/// Read as a storage image by compute shaders (GENERAL layout).
const COMPUTE_READ: ImageState = ImageState {
    layout: vk::ImageLayout::GENERAL,
    stage: vk::PipelineStageFlags::COMPUTE_SHADER,
    access: vk::AccessFlags::SHADER_READ,
};

/// Whether `spec`'s bank fits the GPU path's bindings (Ok without a bank);
/// the reason otherwise.
pub fn fits_gpu(spec: &FeatureSpec) -> Result<(), String> {
    let Some(bank) = &spec.bank else {
        return Ok(());
    };
    let packing = BankPacking::new(bank, spec.channels);
    if packing.n_images() > MAX_BANK_IMAGES {
        return Err(format!(
            "the bank needs {} feature images ({} features at {} scales); the GPU path binds at most {MAX_BANK_IMAGES}: use fewer scales or groups",
            packing.n_images(),
            packing.slots_per_scale,
            packing.n_scales
        ));
    }
    Ok(())
}

/// Checks what the bank's shaders need of the device.
pub fn check_device(ctx: &GpuContext) -> Result<(), GpuClassifyError> {
    let a = ctx.adapter();
    if !a.storage_image_write_without_format {
        return Err(GpuClassifyError::Unsupported(format!(
            "{} lacks shaderStorageImageWriteWithoutFormat, which the feature bank's passes need; use --device cpu",
            a.name
        )));
    }
    let sampled_needed = (MAX_BANK_IMAGES + 1) as u32;
    if a.max_per_stage_storage_images < COMBINE_STORAGE_IMAGES
        || a.max_per_stage_sampled_images < sampled_needed
    {
        return Err(GpuClassifyError::Unsupported(format!(
            "{} binds {} storage and {} sampled images per stage; the feature bank's passes need {COMBINE_STORAGE_IMAGES} and {sampled_needed}; use --device cpu",
            a.name, a.max_per_stage_storage_images, a.max_per_stage_sampled_images
        )));
    }
    Ok(())
}

/// Filters `volume` (on the device) into the bank's feature images for
/// `spec` (which must hold a fitted bank). `volume_dims` are the whole
/// volume's dims when `volume` is a brick of it (they fix the kernel radii,
/// as on the CPU), else its own.
pub(crate) fn extract(
    ctx: &Arc<GpuContext>,
    staging: &mut Staging,
    volume: &GpuVolumeImage,
    params: &FeatureParams,
    spec: &FeatureSpec,
    volume_dims: [usize; 3],
    options: BankOptions,
) -> Result<GpuBankImages, GpuClassifyError> {
    let start = Instant::now();
    let format = options.format;
    let tiled = i32::from(options.tiled_on(ctx));
    let bank = spec
        .bank
        .as_ref()
        .ok_or_else(|| GpuClassifyError::Unsupported("the spec has no feature bank".into()))?;
    check_device(ctx)?;
    let channels = spec.channels;
    fits_gpu(spec)
        .map_err(|why| GpuClassifyError::Unsupported(format!("{why}, or --device cpu")))?;
    let packing = BankPacking::new(bank, channels);
    let dims = volume.image.dims();
    let grid = volume.dims;
    let roles = Roles::new(bank, channels);
    let memory = BankMemory::plan(bank, channels, grid, format);

    // Kernels and per-slot normalisations of every scale.
    let mut taps = Taps::default();
    let kernels: Vec<ScaleKernels> = bank
        .scales_mm
        .iter()
        .map(|&s| ScaleKernels::new(&mut taps, s, volume.spacing_mm, volume_dims))
        .collect();
    let stride = 4 * packing.images_per_scale;
    let norms: Vec<[f32; 2]> = packing
        .slot_feature
        .iter()
        .map(|f| f.map_or([0.0, 1.0], |f| [bank.norm[f].offset, bank.norm[f].scale]))
        .collect();
    let taps_buffer = device_storage(ctx, staging, "bank taps", bytemuck::cast_slice(&taps.0))?;
    let norms_buffer = device_storage(ctx, staging, "bank norms", bytemuck::cast_slice(&norms))?;
    let mut params_buffer = Buffer::new(
        ctx,
        "bank feature params",
        std::mem::size_of::<FeatureParams>() as u64,
        vk::BufferUsageFlags::UNIFORM_BUFFER,
        MemoryLocation::CpuToGpu,
    )?;
    params_buffer.write(0, bytemuck::bytes_of(params))?;

    // Planes.
    let plane = |name: &str| {
        Image3d::new(
            ctx,
            name,
            TexelFormat::R32Float,
            dims,
            vk::ImageUsageFlags::STORAGE,
        )
    };
    let mut source = plane("bank source")?;
    let mut channel_planes = Vec::new();
    if roles.rgb {
        for c in ["red", "green", "blue"] {
            channel_planes.push(plane(&format!("bank {c}"))?);
        }
    }
    let mut z_planes: Vec<Option<Image3d>> = Vec::new();
    for (o, &on) in roles.z.iter().enumerate() {
        z_planes.push(if on {
            Some(plane(&format!("bank z order {o}"))?)
        } else {
            None
        });
    }
    let mut zy_planes: Vec<Option<Image3d>> = Vec::new();
    for (k, &on) in roles.zy.iter().enumerate() {
        let (zo, yo) = ZY_ORDERS[k];
        zy_planes.push(if on {
            Some(plane(&format!("bank zy {zo}{yo}"))?)
        } else {
            None
        });
    }
    let mut transient = plane("bank transient")?;
    let mut dog_plane = if roles.dog {
        Some(plane("bank dog")?)
    } else {
        None
    };
    let mut st_planes = Vec::new();
    if roles.st {
        for n in ["xx", "yy", "zz", "xy", "xz", "yz"] {
            st_planes.push(plane(&format!("bank st {n}"))?);
        }
    }
    let mut rgb_zy = Vec::new();
    if roles.rgb {
        for c in ["red", "green", "blue"] {
            rgb_zy.push(plane(&format!("bank {c} zy"))?);
        }
    }
    let tiny = |name: &str| {
        Image3d::new(
            ctx,
            name,
            TexelFormat::R32Float,
            [1, 1, 1],
            vk::ImageUsageFlags::STORAGE,
        )
    };
    // Unused input planes, and unused outputs (declared by the combine
    // shader, never written: its stores are behind specialization constants).
    let mut dummy = tiny("bank unused plane")?;
    let mut dummy_out = tiny("bank unused output")?;
    let mut images = Vec::with_capacity(packing.n_images());
    for i in 0..packing.n_images() {
        images.push(Image3d::new(
            ctx,
            &format!("bank features {i}"),
            format.texel(),
            dims,
            vk::ImageUsageFlags::STORAGE | vk::ImageUsageFlags::SAMPLED,
        )?);
    }

    // Pipelines; one descriptor set per dispatch.
    let n_scales = bank.scales_mm.len() as u32;
    let storage = BindingKind::StorageImage;
    let prepare = ComputePipeline::new_specialized(
        ctx,
        "bank prepare",
        &shaders::BANK_PREPARE,
        &[
            BindingKind::SampledImage,
            storage,
            BindingKind::UniformBuffer,
        ],
        std::mem::size_of::<BankPrepareParams>() as u32,
        4,
        &[channels as u32, 1, 1, 1, 1, volume.decode_round.into()],
    )?;
    let conv = ComputePipeline::new(
        ctx,
        "bank conv",
        &shaders::BANK_CONV,
        &[storage, storage, BindingKind::StorageBuffer],
        std::mem::size_of::<BankConvParams>() as u32,
        32 * n_scales,
    )?;
    let products = ComputePipeline::new(
        ctx,
        "bank products",
        &shaders::BANK_PRODUCTS,
        &[[storage; 9].as_slice(), &[BindingKind::StorageBuffer]].concat(),
        std::mem::size_of::<BankProductsParams>() as u32,
        n_scales,
    )?;
    let groups_mask = bank.groups.iter().fold(0u32, |m, &g| {
        m | 1 << BankGroup::ALL.iter().position(|&x| x == g).unwrap_or(0)
    });
    let combine = ComputePipeline::new_specialized(
        ctx,
        "bank combine",
        &shaders::BANK_COMBINE,
        &[
            [storage; COMBINE_STORAGE_IMAGES as usize].as_slice(),
            &[BindingKind::StorageBuffer, BindingKind::StorageBuffer],
        ]
        .concat(),
        std::mem::size_of::<BankCombineParams>() as u32,
        n_scales,
        &[
            groups_mask,
            channels as u32,
            u32::from(format == BankFormat::R16Unorm),
        ],
    )?;
    let timestamps = Timestamps::new_if_supported(ctx, "bank timestamps", 2)?;

    let grid_i = [grid[0] as i32, grid[1] as i32, grid[2] as i32];
    let point_groups = workgroup_count(dims, [8, 8, 4]);
    let row_groups = workgroup_count(dims, [64, 4, 1]);
    ctx.submit_one_shot("bank extraction", |cmd| -> Result<(), GpuError> {
        if let Some(t) = &timestamps {
            t.cmd_reset(cmd);
            t.cmd_write(cmd, vk::PipelineStageFlags::TOP_OF_PIPE, 0);
        }
        dummy.cmd_transition(cmd, ImageState::COMPUTE_WRITE);
        dummy.cmd_transition(cmd, COMPUTE_READ);
        // 1. Source planes.
        let prepare_into = |cmd, out: &mut Image3d, what: i32| -> Result<(), GpuError> {
            out.cmd_transition(cmd, ImageState::COMPUTE_WRITE);
            let set = prepare.create_set(&[
                Descriptor::SampledImage(&volume.image),
                Descriptor::StorageImage(out),
                Descriptor::UniformBuffer(&params_buffer),
            ])?;
            let push = BankPrepareParams { what };
            prepare.cmd_dispatch(cmd, Some(set), bytemuck::bytes_of(&push), point_groups)?;
            out.cmd_transition(cmd, COMPUTE_READ);
            Ok(())
        };
        prepare_into(cmd, &mut source, if channels == 1 { 0 } else { 3 })?;
        for (c, p) in channel_planes.iter_mut().enumerate() {
            prepare_into(cmd, p, c as i32)?;
        }
        // One z or y pass: src → dst.
        let conv_pass = |cmd, src: &mut Image3d, dst: &mut Image3d, axis: usize, k: TapRef| {
            src.cmd_transition(cmd, COMPUTE_READ);
            dst.cmd_transition(cmd, ImageState::COMPUTE_WRITE);
            let set = conv.create_set(&[
                Descriptor::StorageImage(src),
                Descriptor::StorageImage(dst),
                Descriptor::StorageBuffer(&taps_buffer),
            ])?;
            let push = BankConvParams {
                dims: [grid_i[0], grid_i[1], grid_i[2], axis as i32],
                tap_offset: k.offset,
                radius: k.radius,
                antisymmetric: k.antisymmetric.into(),
                tiled,
            };
            // x columns in 32s, the axis in tiles of 8, the other axis whole.
            let along = dims[axis];
            let other = if axis == 1 { dims[2] } else { dims[1] };
            let groups = [dims[0].div_ceil(32), along.div_ceil(8), other];
            conv.cmd_dispatch(cmd, Some(set), bytemuck::bytes_of(&push), groups)?;
            dst.cmd_transition(cmd, COMPUTE_READ);
            Ok::<(), GpuError>(())
        };
        for (s, kern) in kernels.iter().enumerate() {
            // 2. z passes, then y passes, of the derivatives.
            for (o, zp) in z_planes.iter_mut().enumerate() {
                if let Some(zp) = zp {
                    conv_pass(cmd, &mut source, zp, 2, kern.main[2][o])?;
                }
            }
            for (k, zy) in zy_planes.iter_mut().enumerate() {
                if let Some(zy) = zy {
                    let (zo, yo) = ZY_ORDERS[k];
                    let zp = z_planes[zo].as_mut().expect("z plane of a used role");
                    conv_pass(cmd, zp, zy, 1, kern.main[1][yo])?;
                }
            }
            if let Some(dp) = &mut dog_plane {
                conv_pass(cmd, &mut source, &mut transient, 2, kern.dog[2])?;
                conv_pass(cmd, &mut transient, dp, 1, kern.dog[1])?;
            }
            for (c, p) in channel_planes.iter_mut().enumerate() {
                conv_pass(cmd, p, &mut transient, 2, kern.main[2][0])?;
                conv_pass(cmd, &mut transient, &mut rgb_zy[c], 1, kern.main[1][0])?;
            }
            // 3. Structure tensor: products, then their outer z and y passes
            //    (the y pass writes back over the product).
            if roles.st {
                for p in &mut st_planes {
                    p.cmd_transition(cmd, ImageState::COMPUTE_WRITE);
                }
                let [zy00, zy01, zy10] = [0, 1, 2].map(|k| zy_planes[k].as_ref());
                let (Some(zy00), Some(zy01), Some(zy10)) = (zy00, zy01, zy10) else {
                    unreachable!("the structure tensor's gradient planes exist")
                };
                let mut res = vec![
                    Descriptor::StorageImage(zy00),
                    Descriptor::StorageImage(zy01),
                    Descriptor::StorageImage(zy10),
                ];
                res.extend(st_planes.iter().map(Descriptor::StorageImage));
                res.push(Descriptor::StorageBuffer(&taps_buffer));
                let set = products.create_set(&res)?;
                let push = BankProductsParams {
                    dims: [grid_i[0], grid_i[1], grid_i[2], 0],
                    k: [kern.k[0], kern.k[1], kern.k[2], 0.0],
                    x_order0: kern.main[0][0].offset,
                    x_order1: kern.main[0][1].offset,
                    radius: kern.main[0][0].radius,
                    pad: 0,
                };
                products.cmd_dispatch(cmd, Some(set), bytemuck::bytes_of(&push), row_groups)?;
                for p in &mut st_planes {
                    conv_pass(cmd, p, &mut transient, 2, kern.st[2])?;
                    conv_pass(cmd, &mut transient, p, 1, kern.st[1])?;
                }
            }
            // 4. x passes, formulas, normalisation, packing.
            let outs =
                &mut images[s * packing.images_per_scale..(s + 1) * packing.images_per_scale];
            for o in outs.iter_mut() {
                o.cmd_transition(cmd, ImageState::COMPUTE_WRITE);
            }
            let mut res: Vec<Descriptor> = Vec::with_capacity(21);
            res.extend(
                zy_planes
                    .iter()
                    .map(|p| Descriptor::StorageImage(p.as_ref().unwrap_or(&dummy))),
            );
            res.push(Descriptor::StorageImage(
                dog_plane.as_ref().unwrap_or(&dummy),
            ));
            for k in 0..6 {
                res.push(Descriptor::StorageImage(st_planes.get(k).unwrap_or(&dummy)));
            }
            for c in 0..3 {
                res.push(Descriptor::StorageImage(rgb_zy.get(c).unwrap_or(&dummy)));
            }
            // Declared outputs count as writes to validation: order them.
            dummy_out.cmd_transition(cmd, ImageState::COMPUTE_WRITE);
            for k in 0..3 {
                res.push(Descriptor::StorageImage(outs.get(k).unwrap_or(&dummy_out)));
            }
            res.push(Descriptor::StorageBuffer(&taps_buffer));
            res.push(Descriptor::StorageBuffer(&norms_buffer));
            let set = combine.create_set(&res)?;
            let m = &kern.main[0];
            let push = BankCombineParams {
                dims: [grid_i[0], grid_i[1], grid_i[2], 0],
                k: [kern.k[0], kern.k[1], kern.k[2], 0.0],
                x_taps: [m[0].offset, m[1].offset, m[2].offset, m[0].radius],
                x_extra: [
                    kern.dog[0].offset,
                    kern.dog[0].radius,
                    kern.st[0].offset,
                    kern.st[0].radius,
                ],
                norm_base: (s * stride) as i32,
                pad: [0; 3],
            };
            combine.cmd_dispatch(cmd, Some(set), bytemuck::bytes_of(&push), row_groups)?;
            // Sampled next by the classify (compute) or POST (fragment) shaders.
            for o in outs.iter_mut() {
                o.cmd_transition(cmd, ImageState::SHADER_READ);
            }
        }
        if let Some(t) = &timestamps {
            t.cmd_write(cmd, vk::PipelineStageFlags::COMPUTE_SHADER, 1);
        }
        Ok(())
    })??;
    let gpu_s = match &timestamps {
        Some(t) => Some(t.elapsed_s(0, 1)?),
        None => None,
    };
    // Planes and pipelines drop here, after the fenced submission.
    Ok(GpuBankImages {
        images,
        packing,
        format,
        memory,
        wall_s: start.elapsed().as_secs_f64(),
        gpu_s,
    })
}

/// A device-local storage buffer holding `data` (at least 4 bytes).
fn device_storage(
    ctx: &Arc<GpuContext>,
    staging: &mut Staging,
    name: &str,
    data: &[u8],
) -> Result<Buffer, GpuError> {
    let mut bytes = data.to_vec();
    if bytes.is_empty() {
        bytes.resize(4, 0);
    }
    let buffer = Buffer::new(
        ctx,
        name,
        bytes.len() as u64,
        vk::BufferUsageFlags::STORAGE_BUFFER | vk::BufferUsageFlags::TRANSFER_DST,
        MemoryLocation::GpuOnly,
    )?;
    staging.upload_buffer(&buffer, 0, &bytes)?;
    Ok(buffer)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn packing_pads_each_scale_to_whole_images() {
        let bank = BankSpec::new(&crate::features::DEFAULT_GROUPS, &[1.0, 2.0]).unwrap();
        // smooth, gradmag, log, hess×3 = 6 per scale → 2 images per scale.
        let p = BankPacking::new(&bank, 1);
        assert_eq!(
            (p.slots_per_scale, p.images_per_scale, p.n_images()),
            (6, 2, 4)
        );
        // names order: smooth@1, smooth@2, gradmag@1, gradmag@2, log@1, log@2,
        // hess1@1, hess2@1, hess3@1, hess1@2, ...
        let expect = [
            Some(0),
            Some(2),
            Some(4),
            Some(6),
            Some(7),
            Some(8),
            None,
            None,
            Some(1),
            Some(3),
            Some(5),
            Some(9),
            Some(10),
            Some(11),
            None,
            None,
        ];
        assert_eq!(p.slot_feature, expect);
        let names = bank.names(1);
        assert_eq!(names[p.slot_feature[5].unwrap()], "hess3@1");
        assert_eq!(names[p.slot_feature[8].unwrap()], "smooth@2");
    }

    #[test]
    fn permuted_mlp_keeps_hidden_sums() {
        // 3 inputs, 2 hidden; GPU order (2, pad, 0, 1).
        let theta: Vec<f32> = (0..(2 * 3 + 2 + 2 + 1)).map(|v| v as f32 + 1.0).collect();
        let order = [Some(2), None, Some(0), Some(1)];
        let p = permute_mlp_parameters(&theta, 3, 2, &order);
        assert_eq!(&p[..8], &[3.0, 0.0, 1.0, 2.0, 6.0, 0.0, 4.0, 5.0]);
        assert_eq!(&p[8..], &theta[6..]);
        let x = [0.5f32, -1.0, 2.0];
        let xg = [x[2], 7.0, x[0], x[1]];
        for h in 0..2 {
            let cpu: f32 = (0..3).map(|f| theta[h * 3 + f] * x[f]).sum();
            let gpu: f32 = (0..4).map(|f| p[h * 4 + f] * xg[f]).sum();
            assert_eq!(cpu, gpu);
        }
    }
}
