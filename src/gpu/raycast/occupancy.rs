//! Empty-space skipping: the PRE occupancy grid and the POST per-brick
//! certainty bounds, and building both.

use crate::classify::mlp::Mlp;
use rayon::prelude::*;

use super::*;

/// Side of an empty-space-skipping brick in voxels. 8: a 256³ volume has
/// 32³ bricks (a 128 KiB grid); each brick's apron (1 voxel) adds 27 % to
/// the voxels the build reads.
pub const BRICK_VOXELS: u32 = 8;

/// Coarse grid for PRE empty-space skipping: per brick of
/// [`BRICK_VOXELS`]³ voxels, each material's largest certainty (over the
/// brick and a one-voxel apron, rounded up to 1/255). A ray skips a brick in
/// which no enabled material's maximum exceeds its ramp start, which leaves
/// the image unchanged. Built by [`RayCaster::build_occupancy`] from the
/// certainty images it is then rendered with; rebuild after reclassifying.
#[derive(Debug)]
pub struct Occupancy {
    pub(super) image: Image3d,
    pub(super) bricks: [u32; 3],
    /// Brick side in voxels ([`BRICK_VOXELS`] for PRE; POST's bounds may
    /// use another).
    pub(super) side: u32,
    pub(super) materials: usize,
    /// The grid on the host (RGBA8 per brick, x fastest), for the
    /// occupied bounding box of each render.
    pub(super) host: Vec<[u8; 4]>,
    /// GPU time of the build, if the queue has timestamps.
    pub build_s: Option<f64>,
}

impl Occupancy {
    pub fn bricks(&self) -> [u32; 3] {
        self.bricks
    }

    /// The grid: per brick (x fastest), each material's bound in 1/255.
    pub fn bounds(&self) -> &[[u8; 4]] {
        &self.host
    }

    /// Bounding box in box millimetres of the bricks in which some enabled
    /// material's bound exceeds its ramp start (a hair below, so the box is
    /// never smaller than what the shader finds occupied); None when none is.
    pub(super) fn occupied_box_mm(
        &self,
        materials: &[Material],
        brick_mm: Vec3,
    ) -> Option<(Vec3, Vec3)> {
        let [nx, ny, nz] = self.bricks.map(|b| b as usize);
        let mut lo = [usize::MAX; 3];
        let mut hi = [0usize; 3];
        for z in 0..nz {
            for y in 0..ny {
                for x in 0..nx {
                    let bound = self.host[(z * ny + y) * nx + x];
                    let occupied = materials.iter().enumerate().any(|(m, mat)| {
                        mat.enabled && f32::from(bound[m]) / 255.0 > mat.ramp_lo - 1e-6
                    });
                    if occupied {
                        for (a, v) in [x, y, z].into_iter().enumerate() {
                            lo[a] = lo[a].min(v);
                            hi[a] = hi[a].max(v + 1);
                        }
                    }
                }
            }
        }
        (lo[0] != usize::MAX).then(|| {
            (
                Vec3::from_array(lo.map(|v| v as f32)) * brick_mm,
                Vec3::from_array(hi.map(|v| v as f32)) * brick_mm,
            )
        })
    }
}

/// What POST does in bricks where every enabled material is certainly
/// invisible or saturated ([`PostOccupancy`]).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum FullBricks {
    /// No lower bounds: such bricks run the MLP like any other.
    Off,
    /// Known opacities, no MLP; shading from the six neighbour fetches at
    /// the sample (the image is unchanged).
    NeighbourShading,
    /// Known opacities, no MLP; shading from PRE's per-voxel normals
    /// texture (one fetch instead of six; RGBA8 normals interpolated, so
    /// the shading differs slightly, see BENCHMARKS.md).
    NormalShading,
}

/// POST empty-space skipping and full bricks: per brick of
/// [`BRICK_VOXELS`]³ voxels, certified bounds `[lo, hi]` of each material's
/// MLP certainty at any ray sample in it ([`crate::gpu::post_bounds`]). Bricks
/// whose `hi` is at most an enabled material's ramp start are skipped (as
/// PRE's empty bricks); bricks where every enabled material is either
/// skipped or saturated (`lo` at or past its ramp end) are "full": their
/// samples take the known opacities without running the MLP. Built by
/// [`RayCaster::build_post_occupancy`] per weight update; rendered with
/// [`RayCaster::render_post_with`].
#[derive(Debug)]
pub struct PostOccupancy {
    /// Upper bounds rounded up to 1/255 (binding 6, and the occupied box).
    pub(super) upper: Occupancy,
    /// Lower bounds rounded down to 1/255 (binding 4); all 0 when full
    /// bricks are off.
    pub(super) lower: Image3d,
    /// The lower bounds on the host (RGBA8 per brick, x fastest).
    pub(super) lower_host: Vec<[u8; 4]>,
    pub(super) full: FullBricks,
    /// Host time of the interval pass and both uploads.
    pub build_s: f64,
}

impl PostOccupancy {
    pub fn bricks(&self) -> [u32; 3] {
        self.upper.bricks
    }

    /// GPU bytes of both grids.
    pub fn byte_len(&self) -> usize {
        self.upper.image.byte_len() + self.lower.byte_len()
    }

    /// Bricks (of all) that `materials` skip, treat as full and must
    /// evaluate, with the rules of the shader (`post_brick_kind`).
    pub fn brick_counts(&self, materials: &[Material]) -> PostBrickCounts {
        let mut counts = PostBrickCounts::default();
        for (hi, lo) in self.upper.host.iter().zip(&self.lower_host) {
            let mut visible = false;
            let mut decided = true;
            for (m, mat) in materials.iter().enumerate().take(MAX_MATERIALS) {
                if !mat.enabled {
                    continue;
                }
                let (h, l) = (f32::from(hi[m]) / 255.0, f32::from(lo[m]) / 255.0);
                if h > mat.ramp_lo {
                    visible = true;
                    decided &= (l - mat.ramp_lo) * (1.0 / (mat.ramp_hi - mat.ramp_lo)) >= 1.0;
                }
            }
            match (visible, decided) {
                (false, _) => counts.empty += 1,
                (true, true) => counts.full += 1,
                (true, false) => counts.mixed += 1,
            }
        }
        counts
    }
}

/// How the bricks of a [`PostOccupancy`] fall for some materials.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct PostBrickCounts {
    /// No enabled material can be visible: skipped.
    pub empty: usize,
    /// Every visible material saturates: no MLP.
    pub full: usize,
    /// The MLP runs at every sample.
    pub mixed: usize,
}

impl RayCaster {
    /// Builds the empty-space-skipping grid of `certainty` (one image per
    /// material, as later passed to [`RayCaster::render_pre`]).
    pub fn build_occupancy(
        &mut self,
        certainty: &mut [&mut Image3d],
    ) -> Result<Occupancy, RenderError> {
        let volume = self.volume.as_ref().ok_or(RenderError::NoVolume)?;
        check_material_count(certainty.len(), "certainty images")?;
        let dims = volume.texture.image.dims();
        if let Some(image) = certainty.iter().find(|i| i.dims() != dims) {
            return Err(RenderError::Invalid(format!(
                "certainty image {:?} is {:?} voxels, the volume {dims:?}",
                image.name(),
                image.dims()
            )));
        }
        let bricks = dims.map(|d| d.div_ceil(BRICK_VOXELS));
        let mut image = Image3d::new(
            &self.ctx,
            "raycast occupancy",
            TexelFormat::Rgba8Unorm,
            bricks,
            vk::ImageUsageFlags::STORAGE | vk::ImageUsageFlags::SAMPLED,
        )?;
        let mut bindings = vec![BindingKind::SampledImage; MAX_MATERIALS];
        bindings.push(BindingKind::StorageImage);
        let pipeline = ComputePipeline::new(
            &self.ctx,
            "raycast occupancy",
            &shaders::OCCUPANCY,
            &bindings,
            std::mem::size_of::<OccupancyParams>() as u32,
            1,
        )?;
        let push = OccupancyParams {
            // Dims fit i32: Image3d::new checked them against max3DImageDimension.
            dims: [
                dims[0] as i32,
                dims[1] as i32,
                dims[2] as i32,
                certainty.len() as i32,
            ],
            bricks: [
                bricks[0] as i32,
                bricks[1] as i32,
                bricks[2] as i32,
                BRICK_VOXELS as i32,
            ],
        };
        let timestamps = match Timestamps::new(&self.ctx, "occupancy timestamps", 2) {
            Ok(t) => Some(t),
            Err(GpuError::TimestampsUnsupported { .. }) => None,
            Err(e) => return Err(e.into()),
        };
        let ctx = Arc::clone(&self.ctx);
        ctx.submit_one_shot("raycast occupancy", |cmd| {
            if let Some(t) = &timestamps {
                t.cmd_reset(cmd);
            }
            for c in certainty.iter_mut() {
                if c.state() != ImageState::SHADER_READ {
                    c.cmd_transition(cmd, ImageState::SHADER_READ);
                }
            }
            image.cmd_transition(cmd, ImageState::COMPUTE_WRITE);
            let mut resources: Vec<Descriptor<'_>> = (0..MAX_MATERIALS)
                .map(|m| {
                    // Unused slots repeat the first image (never read).
                    let i = if m < certainty.len() { m } else { 0 };
                    Descriptor::SampledImage(&*certainty[i])
                })
                .collect();
            resources.push(Descriptor::StorageImage(&image));
            let set = pipeline.create_set(&resources)?;
            drop(resources);
            if let Some(t) = &timestamps {
                t.cmd_write(cmd, vk::PipelineStageFlags::TOP_OF_PIPE, 0);
            }
            pipeline.cmd_dispatch(
                cmd,
                Some(set),
                bytemuck::bytes_of(&push),
                workgroup_count(bricks, [4, 4, 4]),
            )?;
            if let Some(t) = &timestamps {
                t.cmd_write(cmd, vk::PipelineStageFlags::COMPUTE_SHADER, 1);
            }
            image.cmd_transition(cmd, ImageState::SHADER_READ);
            Ok::<_, GpuError>(())
        })??;
        let build_s = match &timestamps {
            Some(t) => {
                let ns = t.read_ns()?;
                Some((ns[1] - ns[0]) * 1e-9)
            }
            None => None,
        };
        // 4 bytes per brick (128 KiB at 256³): the host copy gives each
        // render its occupied bounding box without a GPU round trip.
        let bytes = self.staging.readback_image_3d(&mut image)?;
        let host = bytes
            .chunks_exact(4)
            .map(|b| [b[0], b[1], b[2], b[3]])
            .collect();
        Ok(Occupancy {
            image,
            bricks,
            side: BRICK_VOXELS,
            materials: certainty.len(),
            host,
            build_s,
        })
    }

    /// One material's column of the [`RayCaster::build_occupancy`] grid
    /// from its certainty values on the host (x fastest, the volume's
    /// voxels): per brick (x fastest) the largest value over the brick and
    /// its one-voxel apron, in 1/255 rounded up, bit for bit what
    /// shaders/occupancy.comp stores. One pass over the values instead of a
    /// compute pass, for certainty classified on the CPU (under a CPU Vulkan
    /// driver the compute pass was most of a 3-D update after a stroke:
    /// BENCHMARKS.md, "Stroke to 3-D on Colin27"). A byte per brick, so a
    /// caller keeps these rather than the values.
    pub fn certainty_brick_bounds(&self, certainty: &[f32]) -> Result<Vec<u8>, RenderError> {
        let volume = self.volume.as_ref().ok_or(RenderError::NoVolume)?;
        let dims = volume.texture.image.dims();
        let [nx, ny, nz] = dims.map(|d| d as usize);
        if certainty.len() != nx * ny * nz {
            return Err(RenderError::Invalid(format!(
                "{} certainty values for a volume of {dims:?} voxels",
                certainty.len()
            )));
        }
        let [bx, by, bz] = dims.map(|d| d.div_ceil(BRICK_VOXELS) as usize);
        let side = BRICK_VOXELS as usize;
        let apron =
            |b: usize, n: usize| ((b * side).saturating_sub(1), (b * side + side).min(n - 1));
        let mut bounds = vec![0u8; bx * by * bz];
        bounds
            .par_chunks_mut(bx * by)
            .enumerate()
            .for_each(|(zb, plane)| {
                let (z0, z1) = apron(zb, nz);
                for yb in 0..by {
                    let (y0, y1) = apron(yb, ny);
                    for xb in 0..bx {
                        let (x0, x1) = apron(xb, nx);
                        let mut max = 0.0f32;
                        for z in z0..=z1 {
                            for y in y0..=y1 {
                                let row = (z * ny + y) * nx;
                                for &v in &certainty[row + x0..=row + x1] {
                                    max = max.max(v);
                                }
                            }
                        }
                        // f32 as the shader; RGBA8 UNORM stores
                        // round(v · 255) of ceil(m · 255) / 255, that integer.
                        plane[yb * bx + xb] = (max * 255.0).ceil().min(255.0) as u8;
                    }
                }
            });
        Ok(bounds)
    }

    /// The occupancy grid from each material's
    /// [`RayCaster::certainty_brick_bounds`], uploaded: the grid
    /// [`RayCaster::build_occupancy`] builds from the same values.
    pub fn occupancy_from_bounds(&mut self, bounds: &[&[u8]]) -> Result<Occupancy, RenderError> {
        let volume = self.volume.as_ref().ok_or(RenderError::NoVolume)?;
        check_material_count(bounds.len(), "materials' brick bounds")?;
        let bricks = volume
            .texture
            .image
            .dims()
            .map(|d| d.div_ceil(BRICK_VOXELS));
        let count = bricks.iter().map(|&b| b as usize).product::<usize>();
        if let Some(b) = bounds.iter().find(|b| b.len() != count) {
            return Err(RenderError::Invalid(format!(
                "{} brick bounds for a grid of {bricks:?} bricks",
                b.len()
            )));
        }
        let host: Vec<[u8; 4]> = (0..count)
            .map(|i| {
                let mut cell = [0u8; 4];
                for (m, b) in bounds.iter().enumerate() {
                    cell[m] = b[i];
                }
                cell
            })
            .collect();
        let mut image = Image3d::new(
            &self.ctx,
            "raycast occupancy (host)",
            TexelFormat::Rgba8Unorm,
            bricks,
            vk::ImageUsageFlags::SAMPLED,
        )?;
        self.staging
            .upload_image_3d(&mut image, bytemuck::cast_slice(&host))?;
        Ok(Occupancy {
            image,
            bricks,
            side: BRICK_VOXELS,
            materials: bounds.len(),
            host,
            build_s: None,
        })
    }

    /// Certified per-brick certainty bounds of `classifiers` (MLPs only) for
    /// POST skipping, from `ranges` of the uploaded volume (built once per
    /// volume with [`BrickRanges::new`]; its brick side is the grid's). `full` says
    /// what bricks with every material decided do ([`FullBricks::Off`]
    /// stores no lower bounds: for measuring the gains apart). Cheap:
    /// bricks × MLP size on the CPU, so rebuild after every weight update.
    /// A feature-bank model's bank is filtered here if POST has not yet,
    /// and its images read back once for their per-brick ranges; its full
    /// bricks are not marked (the normals shortcut is the paper inputs').
    pub fn build_post_occupancy(
        &mut self,
        ranges: &BrickRanges,
        classifiers: &[&AnyClassifier],
        spec: &FeatureSpec,
        full: FullBricks,
    ) -> Result<PostOccupancy, RenderError> {
        let start = Instant::now();
        check_material_count(classifiers.len(), "classifiers")?;
        let bank = match spec.bank {
            Some(_) => Some(self.bank_brick_ranges(spec, classifiers, ranges)?),
            None => None,
        };
        let full = if bank.is_some() {
            FullBricks::Off
        } else {
            full
        };
        let full_bricks = full != FullBricks::Off;
        let volume = self.volume.as_ref().ok_or(RenderError::NoVolume)?;
        if ranges.dims() != volume.texture.dims {
            return Err(RenderError::Invalid(format!(
                "brick ranges of {:?} voxels, the volume has {:?}",
                ranges.dims(),
                volume.texture.dims
            )));
        }
        let params = feature_params(spec, volume);
        // A bank model's weights in the shader's input order.
        let gpu_order = volume
            .bank
            .as_ref()
            .filter(|_| bank.is_some())
            .map(|(_, b)| crate::gpu::bank::gpu_input_order(spec, &b.packing));
        let bricks = ranges.bricks();
        let n_bricks = bricks.iter().product::<usize>();
        let mut upper = vec![[0u8; 4]; n_bricks];
        let mut lower = vec![[0u8; 4]; n_bricks];
        for (m, classifier) in classifiers.iter().enumerate() {
            let AnyClassifier::Mlp(mlp) = classifier else {
                return Err(RenderError::Unsupported(
                    "POST skipping needs MLPs (an RBF-SVM has no per-brick certainty bound here); render without skipping".into(),
                ));
            };
            let shader_mlp;
            let mlp = match &gpu_order {
                Some(order) => {
                    shader_mlp = shader_order_mlp(mlp, order)?;
                    &shader_mlp
                }
                None => mlp,
            };
            let bounds = crate::gpu::post_bounds::mlp_certainty_bounds(
                ranges,
                bank.as_deref(),
                spec,
                &params,
                mlp,
            )
            .map_err(|e| RenderError::Invalid(e.to_string()))?;
            for ((hi, lo), [b_lo, b_hi]) in upper.iter_mut().zip(&mut lower).zip(bounds) {
                // Outward to the 1/255 grid (the bounds already carry margins).
                hi[m] = (f64::from(b_hi) * 255.0).ceil().clamp(0.0, 255.0) as u8;
                if full_bricks {
                    lo[m] = (f64::from(b_lo) * 255.0).floor().clamp(0.0, 255.0) as u8;
                }
            }
        }
        // Bricks fit u32: the volume's dims do.
        let grid_dims = bricks.map(|b| b as u32);
        let mut upload = |name: &str, host: &[[u8; 4]]| -> Result<Image3d, RenderError> {
            let mut image = Image3d::new(
                &self.ctx,
                name,
                TexelFormat::Rgba8Unorm,
                grid_dims,
                vk::ImageUsageFlags::SAMPLED,
            )?;
            self.staging
                .upload_image_3d(&mut image, bytemuck::cast_slice(host))?;
            Ok(image)
        };
        let upper_image = upload("raycast POST upper bounds", &upper)?;
        let lower_image = upload("raycast POST lower bounds", &lower)?;
        Ok(PostOccupancy {
            upper: Occupancy {
                image: upper_image,
                bricks: grid_dims,
                // BrickRanges::new checked 1..=64.
                side: ranges.brick_side() as u32,
                materials: classifiers.len(),
                host: upper,
                build_s: None,
            },
            lower: lower_image,
            lower_host: lower,
            full,
            build_s: start.elapsed().as_secs_f64(),
        })
    }
}

impl RayCaster {
    /// The per-brick ranges of `spec`'s bank images (filtered for POST
    /// first if need be), read back once per bank and brick side.
    fn bank_brick_ranges(
        &mut self,
        spec: &FeatureSpec,
        classifiers: &[&AnyClassifier],
        ranges: &BrickRanges,
    ) -> Result<Arc<BankBrickRanges>, RenderError> {
        self.ensure_post_bank(spec, classifiers)?;
        let side = ranges.brick_side();
        let volume = self.volume.as_mut().ok_or(RenderError::NoVolume)?;
        let Some((key, images)) = volume.bank.as_mut() else {
            return Err(
                GpuError::Internal("POST bank images missing after filtering".into()).into(),
            );
        };
        if let Some((k, s, cached)) = &volume.bank_ranges {
            if k == key && *s == side {
                return Ok(Arc::clone(cached));
            }
        }
        let mut bank = BankBrickRanges::new(ranges.dims(), side as u32)
            .map_err(|e| RenderError::Invalid(e.to_string()))?;
        // One image at a time: the read-back copy of a whole bank would be
        // 8 bytes per slot and voxel.
        for image in &mut images.images {
            let texels = self.staging.readback_image_3d(image)?;
            bank.add_image(&texels, images.format)
                .map_err(|e| RenderError::Invalid(e.to_string()))?;
        }
        let bank = Arc::new(bank);
        volume.bank_ranges = Some((key.clone(), side, Arc::clone(&bank)));
        Ok(bank)
    }
}

/// `mlp` with its inputs in the POST bank shader's order (`order` from
/// `gpu::bank::gpu_input_order`; padding inputs weigh 0).
fn shader_order_mlp(mlp: &Mlp, order: &[Option<usize>]) -> Result<Mlp, RenderError> {
    let (n, h) = (order.len(), mlp.hidden());
    let theta =
        crate::gpu::bank::permute_mlp_parameters(mlp.parameters(), mlp.n_inputs(), h, order);
    let (w1, rest) = theta.split_at(h * n);
    let (b1, rest) = rest.split_at(h);
    let (w2, b2) = rest.split_at(h);
    Mlp::from_weights(n, w1, b1, w2, b2[0], mlp.params().clone())
        .map_err(|e| GpuError::Internal(format!("bank MLP in shader order: {e}")).into())
}

/// 1..=[`MAX_MATERIALS`] per-material inputs to a grid or bounds build.
fn check_material_count(n: usize, what: &str) -> Result<(), RenderError> {
    if n == 0 || n > MAX_MATERIALS {
        return Err(RenderError::Invalid(format!(
            "{n} {what} (1..={MAX_MATERIALS})"
        )));
    }
    Ok(())
}
