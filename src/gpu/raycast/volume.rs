//! The volume as the renderer holds it: upload or share, and the derived
//! images built on first use (shading normals, packed certainty, POST
//! neighbourhood, feature bank).

use rayon::prelude::*;

use super::*;

/// The PRE shading texture read and written in place by
/// shaders/pack_certainty.comp (imageLoad + imageStore of the same texel).
pub(super) const COMPUTE_READ_WRITE: ImageState = ImageState {
    layout: vk::ImageLayout::GENERAL,
    stage: vk::PipelineStageFlags::COMPUTE_SHADER,
    access: vk::AccessFlags::from_raw(
        vk::AccessFlags::SHADER_READ.as_raw() | vk::AccessFlags::SHADER_WRITE.as_raw(),
    ),
};

/// Per-channel normalisation (offset, scale) of `volume`'s own statistics,
/// for the shading normals; unused channels 0, 1.
pub(super) fn own_normalisation(volume: &Volume) -> ([f32; 4], [f32; 4]) {
    let (mut offset, mut scale) = ([0.0f32; 4], [1.0f32; 4]);
    for (c, stats) in volume.all_stats().iter().enumerate().take(4) {
        let n = ChannelNorm::from_stats(stats);
        offset[c] = n.offset;
        scale[c] = n.scale;
    }
    (offset, scale)
}

impl RenderVolume {
    /// `texture` as uploaded from `source` (whose statistics normalise the
    /// shading normals); derived images are built on first use.
    pub(super) fn new(texture: Arc<GpuVolumeImage>, source: &Volume) -> RenderVolume {
        let (norm_offset, norm_scale) = own_normalisation(source);
        RenderVolume {
            texture,
            normals: None,
            packed_certainty: None,
            normals_host: None,
            neighbourhood: None,
            norm_offset,
            norm_scale,
            bank: None,
            bank_ranges: None,
        }
    }

    /// Reads the normals back into `normals_host` unless they are there
    /// (the host packing's copy; once per volume).
    fn read_back_normals(&mut self, staging: &mut Staging) -> Result<(), RenderError> {
        if self.normals_host.is_none() {
            let normals = self.normals.as_mut().ok_or_else(|| {
                GpuError::Internal("normals missing before their read-back".into())
            })?;
            self.normals_host = Some(staging.readback_image_3d(normals)?);
        }
        Ok(())
    }

    pub(super) fn box_mm(&self) -> Vec3 {
        Vec3::from_array(
            [0, 1, 2].map(|a| self.texture.dims[a] as f32 * self.texture.spacing_mm[a]),
        )
    }
}

/// An image of `dims` computed from the volume image `source` by one
/// compute pass of `shader` (binding 0 the volume, 1 the image written;
/// `push` its push constants, one invocation per texel in 8×8×4 groups),
/// left readable by the ray-casting shaders.
pub(super) fn derive_volume_image(
    ctx: &Arc<GpuContext>,
    source: &Image3d,
    name: &str,
    format: TexelFormat,
    dims: [u32; 3],
    shader: &Spirv,
    push: &[u8],
) -> Result<Image3d, RenderError> {
    let mut image = Image3d::new(
        ctx,
        name,
        format,
        dims,
        vk::ImageUsageFlags::STORAGE | vk::ImageUsageFlags::SAMPLED,
    )?;
    let pipeline = ComputePipeline::new(
        ctx,
        name,
        shader,
        &[BindingKind::SampledImage, BindingKind::StorageImage],
        push.len() as u32,
        1,
    )?;
    let set = pipeline.create_set(&[
        Descriptor::SampledImage(source),
        Descriptor::StorageImage(&image),
    ])?;
    ctx.submit_one_shot(name, |cmd| {
        image.cmd_transition(cmd, ImageState::COMPUTE_WRITE);
        pipeline.cmd_dispatch(cmd, Some(set), push, workgroup_count(dims, [8, 8, 4]))?;
        image.cmd_transition(cmd, ImageState::SHADER_READ);
        Ok::<_, GpuError>(())
    })??;
    Ok(image)
}

impl RayCaster {
    /// Bytes of GPU memory the uploaded volume texture takes.
    pub fn volume_bytes(&self) -> usize {
        self.volume
            .as_ref()
            .map_or(0, |v| v.texture.image.byte_len())
    }

    /// Bytes of the PRE shading-normal texture (0 until the first PRE render).
    pub fn normals_bytes(&self) -> usize {
        self.volume
            .as_ref()
            .and_then(|v| v.normals.as_ref())
            .map_or(0, Image3d::byte_len)
    }

    /// Bytes of the POST neighbourhood image (0 until a packed POST render).
    /// POST of a bank model: filters the feature bank of the uploaded
    /// volume on the GPU unless this bank's images are already there.
    pub(super) fn ensure_post_bank(
        &mut self,
        spec: &FeatureSpec,
        classifiers: &[&AnyClassifier],
    ) -> Result<(), RenderError> {
        if classifiers
            .iter()
            .any(|c| matches!(c, AnyClassifier::Svm(_)))
        {
            return Err(RenderError::Unsupported(
                "POST of an SVM on feature-bank inputs is not built (MLPs only); render with --mode pre".into(),
            ));
        }
        crate::gpu::bank::fits_gpu(spec).map_err(|why| {
            RenderError::Unsupported(format!(
                "POST: {why}; render with --mode pre or train on fewer bank features"
            ))
        })?;
        let options = BankOptions::default();
        let Some(key) = BankKey::new(spec, options) else {
            return Ok(());
        };
        let volume = self.volume.as_mut().ok_or(RenderError::NoVolume)?;
        if volume.bank.as_ref().is_some_and(|(k, _)| *k == key) {
            return Ok(());
        }
        volume.bank = None; // free the old images first
        volume.bank_ranges = None;
        let texture = Arc::clone(&volume.texture);
        // Trilinear sampling of the feature images.
        self.check_linear(match options.format {
            BankFormat::R16Unorm => TexelFormat::Rgba16Unorm,
            BankFormat::R16Float => TexelFormat::Rgba16Float,
            BankFormat::R32Float => TexelFormat::Rgba32Float,
        })?;
        let params = crate::gpu::classify::feature_params_for(
            spec,
            texture.dims,
            texture.spacing_mm,
            &texture.world_from_voxel,
            [texture.decode_scale, texture.decode_offset],
        );
        let images = crate::gpu::bank::extract(
            &self.ctx,
            &mut self.staging,
            &texture,
            &params,
            spec,
            texture.dims,
            options,
        )
        .map_err(|e| RenderError::Unsupported(format!("POST feature bank: {e}")))?;
        if let Some(v) = self.volume.as_mut() {
            v.bank = Some((key, images));
        }
        Ok(())
    }

    /// GPU bytes of the POST feature-bank images (0 without a bank model).
    pub fn bank_bytes(&self) -> usize {
        self.volume
            .as_ref()
            .and_then(|v| v.bank.as_ref())
            .map_or(0, |(_, b)| b.memory.images_bytes as usize)
    }

    /// What POST of `spec` would add in feature-bank images on the
    /// uploaded volume (0 without a bank), before filtering anything: for
    /// the PRE/POST choice and the memory reports.
    pub fn planned_bank_bytes(&self, spec: &FeatureSpec) -> usize {
        match (&spec.bank, &self.volume) {
            (Some(bank), Some(v)) => {
                let plan = BankMemory::plan(
                    bank,
                    spec.channels,
                    v.texture.dims,
                    BankOptions::default().format,
                );
                plan.images_bytes as usize
            }
            _ => 0,
        }
    }

    pub fn neighbourhood_bytes(&self) -> usize {
        self.volume
            .as_ref()
            .and_then(|v| v.neighbourhood.as_ref())
            .map_or(0, Image3d::byte_len)
    }

    /// The neighbourhood image's bits per texel if `fetch` packs the
    /// uploaded volume (8- or 16-bit scalar data; [`PostFetch::Auto`] only
    /// on CPU devices, where a texel fetch is cheap and a filtered lookup
    /// is not), else None.
    pub(super) fn packed_bits(&self, fetch: PostFetch) -> Option<u32> {
        let volume = self.volume.as_ref()?;
        let wanted = match fetch {
            PostFetch::Trilinear => false,
            PostFetch::Packed => true,
            PostFetch::Auto => self.ctx.adapter().is_cpu(),
        };
        if !wanted || volume.texture.channels != 1 {
            return None;
        }
        // The image has a one-voxel apron, and its builder writes without a
        // format qualifier.
        let max = self.ctx.adapter().max_image_dimension_3d;
        if volume.texture.image.dims().iter().any(|&d| d > max - 2) {
            return None;
        }
        if !self.ctx.adapter().storage_image_write_without_format {
            return None;
        }
        match volume.texture.image.format() {
            TexelFormat::R8Unorm => Some(8),
            TexelFormat::R16Unorm => Some(16),
            _ => None,
        }
    }

    /// Builds the POST neighbourhood image once per uploaded volume
    /// (shaders/neighbourhood.comp): dims + 2 per axis (the apron), RG32UI
    /// for 8-bit texels, RGBA32UI for 16-bit.
    pub(super) fn ensure_neighbourhood(&mut self, bits: u32) -> Result<(), RenderError> {
        let volume = self.volume.as_mut().ok_or(RenderError::NoVolume)?;
        if volume.neighbourhood.is_some() {
            return Ok(());
        }
        let dims = volume.texture.image.dims();
        let format = if bits == 8 {
            TexelFormat::Rg32Uint
        } else {
            TexelFormat::Rgba32Uint
        };
        let push = NeighbourhoodParams {
            // Dims fit i32: Image3d::new checked them against max3DImageDimension.
            dims: [dims[0] as i32, dims[1] as i32, dims[2] as i32, bits as i32],
        };
        volume.neighbourhood = Some(derive_volume_image(
            &self.ctx,
            &volume.texture.image,
            "raycast POST neighbourhood",
            format,
            dims.map(|d| d + 2),
            &shaders::NEIGHBOURHOOD,
            bytemuck::bytes_of(&push),
        )?);
        Ok(())
    }

    /// The placeholder for the neighbourhood binding (see `unused_uint`).
    pub(super) fn ensure_unused_uint(&mut self) -> Result<(), RenderError> {
        if self.unused_uint.is_none() {
            let mut image = Image3d::new(
                &self.ctx,
                "raycast unused neighbourhood",
                TexelFormat::Rg32Uint,
                [1, 1, 1],
                vk::ImageUsageFlags::SAMPLED,
            )?;
            self.ctx
                .submit_one_shot("raycast unused neighbourhood", |cmd| {
                    image.cmd_transition(cmd, ImageState::SHADER_READ);
                    Ok::<_, GpuError>(())
                })??;
            self.unused_uint = Some(image);
        }
        Ok(())
    }

    /// Builds the PRE shading normals once per uploaded volume: one
    /// trilinear fetch per shaded sample instead of six.
    pub(super) fn ensure_normals(&mut self) -> Result<(), RenderError> {
        let volume = self.volume.as_mut().ok_or(RenderError::NoVolume)?;
        if volume.normals.is_some() {
            return Ok(());
        }
        let dims = volume.texture.image.dims();
        let luminance = if volume.texture.channels == 3 {
            LUMINANCE
        } else {
            [1.0, 0.0, 0.0]
        };
        let [sx, sy, sz] = volume.texture.spacing_mm.map(|s| 0.5 / s);
        let push = NormalsParams {
            // Dims fit i32: Image3d::new checked them against max3DImageDimension.
            dims: [dims[0] as i32, dims[1] as i32, dims[2] as i32, 0],
            half_inv_spacing: [sx, sy, sz, 0.0],
            luminance: [luminance[0], luminance[1], luminance[2], 0.0],
            norm_offset: volume.norm_offset,
            norm_scale: volume.norm_scale,
            decode: [
                volume.texture.decode_scale,
                volume.texture.decode_offset,
                f32::from(u8::from(volume.texture.decode_round)),
                0.0,
            ],
        };
        volume.normals = Some(derive_volume_image(
            &self.ctx,
            &volume.texture.image,
            "raycast normals",
            TexelFormat::Rgba8Unorm,
            dims,
            &shaders::NORMALS,
            bytemuck::bytes_of(&push),
        )?);
        volume.packed_certainty = None;
        volume.normals_host = None;
        Ok(())
    }

    /// Builds what the first shaded PRE frame would: the normals, and with
    /// `host_packing` (for [`RayCaster::pack_certainty_from_host`]) their
    /// host copy. The viewer calls it when a volume opens, so that the
    /// first stroke's 3-D update does not pay for them (BENCHMARKS.md,
    /// "Stroke to 3-D on Colin27").
    pub fn prepare_shading(&mut self, host_packing: bool) -> Result<(), RenderError> {
        self.ensure_normals()?;
        if host_packing {
            let volume = self.volume.as_mut().ok_or(RenderError::NoVolume)?;
            volume.read_back_normals(&mut self.staging)?;
        }
        Ok(())
    }

    /// What `RayCaster::ensure_packed` does, for `certainty` (as uploaded by
    /// [`RayCaster::upload_certainty`]) from its `values` on the host: the
    /// normals are read back once per volume, and each packing writes the
    /// alphas of that copy on the CPU and uploads it instead of running the
    /// compute pass (which under a CPU Vulkan driver was a large part of a
    /// 3-D update after a stroke: BENCHMARKS.md, "Stroke to 3-D on
    /// Colin27"). Alpha = round(clamp(c, 0, 1) · 255), the UNORM
    /// conversion the pass's store makes (ties may round the other way on
    /// some drivers: one step of 1/255).
    pub fn pack_certainty_from_host(
        &mut self,
        certainty: &Image3d,
        values: &[f32],
    ) -> Result<(), RenderError> {
        self.ensure_normals()?;
        let volume = self.volume.as_mut().ok_or(RenderError::NoVolume)?;
        if volume.packed_certainty == Some(certainty.contents_version()) {
            return Ok(());
        }
        let dims = volume.texture.image.dims();
        if certainty.dims() != dims
            || values.len() != dims.iter().map(|&d| d as usize).product::<usize>()
        {
            return Err(RenderError::Invalid(format!(
                "certainty {:?} with {} values for a volume of {dims:?} voxels",
                certainty.dims(),
                values.len()
            )));
        }
        volume.read_back_normals(&mut self.staging)?;
        let normals = volume
            .normals
            .as_mut()
            .ok_or_else(|| GpuError::Internal("normals missing before packing".into()))?;
        // Every alpha is overwritten, so the host copy is packed in place.
        let packed = volume
            .normals_host
            .as_mut()
            .ok_or_else(|| GpuError::Internal("normals not read back".into()))?;
        const CHUNK: usize = 1 << 14;
        packed
            .par_chunks_mut(4 * CHUNK)
            .zip(values.par_chunks(CHUNK))
            .for_each(|(texels, c)| {
                for (t, &c) in texels.chunks_exact_mut(4).zip(c) {
                    t[3] = (c.clamp(0.0, 1.0) * 255.0).round() as u8;
                }
            });
        self.staging.upload_image_3d(normals, packed)?;
        volume.packed_certainty = Some(certainty.contents_version());
        Ok(())
    }

    /// Puts `certainty`'s values into the alpha of the shading texture
    /// (built by [`RayCaster::ensure_normals`]) unless they are there
    /// already: once per classification, not per frame. RGBA8 rounds them
    /// to 1/255 (error ≤ 0.002; ≤ 0.5 % of the maximum opacity for a ramp
    /// 0.4 wide), where the R16 certainty image keeps 1/65535.
    pub(super) fn ensure_packed(&mut self, certainty: &mut Image3d) -> Result<(), RenderError> {
        let volume = self.volume.as_mut().ok_or(RenderError::NoVolume)?;
        let version = certainty.contents_version();
        if volume.packed_certainty == Some(version) {
            return Ok(());
        }
        let normals = volume
            .normals
            .as_mut()
            .ok_or_else(|| GpuError::Internal("normals missing before packing".into()))?;
        let dims = normals.dims();
        let pipeline = ComputePipeline::new(
            &self.ctx,
            "raycast pack certainty",
            &shaders::PACK_CERTAINTY,
            &[BindingKind::SampledImage, BindingKind::StorageImage],
            std::mem::size_of::<PackParams>() as u32,
            1,
        )?;
        let push = PackParams {
            // Dims fit i32: Image3d::new checked them against max3DImageDimension.
            dims: [dims[0] as i32, dims[1] as i32, dims[2] as i32, 0],
        };
        self.ctx.submit_one_shot("raycast pack certainty", |cmd| {
            if certainty.state() != ImageState::SHADER_READ {
                certainty.cmd_transition(cmd, ImageState::SHADER_READ);
            }
            normals.cmd_transition(cmd, COMPUTE_READ_WRITE);
            let set = pipeline.create_set(&[
                Descriptor::SampledImage(&*certainty),
                Descriptor::StorageImage(&*normals),
            ])?;
            pipeline.cmd_dispatch(
                cmd,
                Some(set),
                bytemuck::bytes_of(&push),
                workgroup_count(dims, [8, 8, 4]),
            )?;
            normals.cmd_transition(cmd, ImageState::SHADER_READ);
            Ok::<_, GpuError>(())
        })??;
        // Read after the transitions: the certainty's own only read it.
        volume.packed_certainty = Some(certainty.contents_version());
        Ok(())
    }

    /// Uploads `volume` (replacing any earlier one); returns the seconds taken.
    /// Texel formats as in [`crate::gpu::GpuClassifier::upload`].
    pub fn upload_volume(&mut self, volume: &Volume) -> Result<f64, RenderError> {
        let start = Instant::now();
        let texels = VolumeTexels::new(volume).map_err(|e| RenderError::Unsupported(e.0))?;
        self.check_linear(texels.format)?;
        self.volume = None;
        let (texture, _) = texels.upload(&self.ctx, &mut self.staging, "raycast volume")?;
        self.volume = Some(RenderVolume::new(Arc::new(texture), volume));
        Ok(start.elapsed().as_secs_f64())
    }

    /// The uploaded volume as a handle another [`crate::gpu::GpuClassifier`] or
    /// [`RayCaster`] of the same context can use without a second upload.
    pub fn shared_volume(&self) -> Option<SharedVolume> {
        self.volume
            .as_ref()
            .map(|v| SharedVolume::new(&self.ctx, &v.texture))
    }

    /// Renders `volume` (uploaded by a classifier or another ray caster of
    /// the same context) instead of an own copy; replaces any earlier one.
    /// Memory: [`RayCaster::volume_bytes`] then counts the shared image.
    /// `source` is the CPU volume it was uploaded from: the shading normals
    /// need its own normalisation statistics (dims must match).
    pub fn use_volume(
        &mut self,
        volume: &SharedVolume,
        source: &Volume,
    ) -> Result<(), RenderError> {
        volume.check_context(&self.ctx)?;
        self.check_linear(volume.image().image.format())?;
        if volume.dims() != source.dims() {
            return Err(RenderError::Unsupported(format!(
                "shared volume of {:?} voxels with statistics of a {:?} volume",
                volume.dims(),
                source.dims()
            )));
        }
        self.volume = Some(RenderVolume::new(volume.image(), source));
        Ok(())
    }

    /// Uploads a CPU certainty volume (one value per voxel of the uploaded
    /// volume, x fastest) as an R32F image for [`RayCaster::render_pre`].
    pub fn upload_certainty(&mut self, values: &[f32]) -> Result<Image3d, RenderError> {
        let volume = self.volume.as_ref().ok_or(RenderError::NoVolume)?;
        let mut image = Image3d::new(
            &self.ctx,
            "uploaded certainty",
            TexelFormat::R32Float,
            volume.texture.image.dims(),
            vk::ImageUsageFlags::SAMPLED,
        )?;
        self.staging
            .upload_image_3d(&mut image, bytemuck::cast_slice(values))?;
        Ok(image)
    }

    pub(super) fn check_linear(&self, format: TexelFormat) -> Result<(), GpuError> {
        // SAFETY: plain query on this instance's physical device.
        let props = unsafe {
            self.ctx
                .instance()
                .get_physical_device_format_properties(self.ctx.physical_device(), format.vk())
        };
        if props
            .optimal_tiling_features
            .contains(vk::FormatFeatureFlags::SAMPLED_IMAGE_FILTER_LINEAR)
        {
            Ok(())
        } else {
            Err(GpuError::FormatUnsupported {
                format: format.vk(),
                usage: "linearly filtered sampled image".into(),
                adapter: self.ctx.adapter().name.clone(),
            })
        }
    }
}
