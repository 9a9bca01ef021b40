//! Postclassified rendering: the classifier evaluated at every ray sample.

use super::*;

impl RayCaster {
    /// [`RayCaster::render_post_with`] without skipping.
    pub fn render_post(
        &mut self,
        classifiers: &[&AnyClassifier],
        spec: &FeatureSpec,
        materials: &[Material],
        settings: &RenderSettings,
        weights: WeightSource,
    ) -> Result<Frame, RenderError> {
        self.render_post_with(classifiers, spec, materials, settings, weights, None)
    }

    /// Postclassified rendering: every ray sample computes `spec`'s features
    /// from the interpolated volume and runs `classifiers[m]` (MLPs of one
    /// hidden size), then `materials[m]`'s ramp. `weights` as in
    /// classification: push constants (one material, ≤ 32 weights), uniform
    /// block (≤ 4096 weights in all) or storage buffer. With `occupancy`
    /// (built for these classifiers and this spec) empty bricks are skipped
    /// and full bricks composited without the MLP: the same image up to
    /// float rounding.
    pub fn render_post_with(
        &mut self,
        classifiers: &[&AnyClassifier],
        spec: &FeatureSpec,
        materials: &[Material],
        settings: &RenderSettings,
        weights: WeightSource,
        occupancy: Option<&PostOccupancy>,
    ) -> Result<Frame, RenderError> {
        let pending =
            self.submit_post_with(classifiers, spec, materials, settings, weights, occupancy)?;
        self.finish(pending)
    }

    /// [`RayCaster::render_post_with`] without waiting (as
    /// [`RayCaster::submit_pre`]).
    pub fn submit_post_with(
        &mut self,
        classifiers: &[&AnyClassifier],
        spec: &FeatureSpec,
        materials: &[Material],
        settings: &RenderSettings,
        weights: WeightSource,
        occupancy: Option<&PostOccupancy>,
    ) -> Result<PendingFrame, RenderError> {
        let started = Instant::now();
        settings.validate()?;
        check_materials(materials)?;
        let full_normals = settings.shading.enabled
            && occupancy.is_some_and(|o| o.full == FullBricks::NormalShading);
        if full_normals {
            self.ensure_normals()?;
        }
        let mut packed_bits = self.packed_bits(settings.post_fetch);
        if let Some(bits) = packed_bits {
            if let Err(e) = self.ensure_neighbourhood(bits) {
                // Auto only chose it for speed: without the memory for it,
                // the trilinear lookups draw the same image.
                if settings.post_fetch != PostFetch::Auto {
                    return Err(e);
                }
                tracing::warn!(
                    "POST neighbourhood image unavailable ({e}); sampling the volume trilinearly"
                );
                packed_bits = None;
            }
        }
        if packed_bits.is_none() {
            self.ensure_unused_uint()?;
        }
        if classifiers.len() != materials.len() {
            return Err(RenderError::Invalid(format!(
                "{} classifiers for {} materials",
                classifiers.len(),
                materials.len()
            )));
        }
        let bank = spec.bank.is_some();
        if bank {
            self.ensure_post_bank(spec, classifiers)?;
        }
        let volume = self.volume.as_ref().ok_or(RenderError::NoVolume)?;
        volume.texture.check_spec(spec)?;
        let n_features = spec.len();
        if !bank && n_features > MAX_GPU_FEATURES {
            return Err(RenderError::Unsupported(format!(
                "{n_features} features (the shaders hold at most {MAX_GPU_FEATURES})"
            )));
        }
        let bank_images = volume.bank.as_ref().map(|(_, b)| b).filter(|_| bank);
        let gpu_order = bank_images.map(|b| crate::gpu::bank::gpu_input_order(spec, &b.packing));
        for (m, classifier) in classifiers.iter().enumerate() {
            if classifier.n_inputs() != n_features {
                return Err(FeatureError::InvalidSpec(format!(
                    "classifier {m} takes {} inputs, the feature spec defines {n_features}",
                    classifier.n_inputs()
                ))
                .into());
            }
        }
        let svms: Vec<&SvmModel> = classifiers
            .iter()
            .filter_map(|c| match c {
                AnyClassifier::Svm(svm) => Some(svm.model()),
                AnyClassifier::Mlp(_) => None,
            })
            .collect();
        // One specialization for all materials: extreme-γ SVMs (direct
        // distances, see svm.glsl) cannot share a pass with ordinary ones.
        let svm_direct = svms.iter().any(|m| m.direct_distance());
        if svm_direct && svms.iter().any(|m| !m.direct_distance()) {
            return Err(RenderError::Unsupported(
                "POST cannot mix SVMs of extreme γ (direct distances) with ordinary ones in one pass; use --mode pre".into(),
            ));
        }
        let mut base = [0i32; 4];
        let mut hidden = None;
        let mut push = Vec::new();
        // The weights' bytes, and whether they are a uniform block.
        let weight_block: Option<(Vec<u8>, bool)>;
        let (shader, path) = if !svms.is_empty() {
            if svms.len() != classifiers.len() {
                return Err(RenderError::Unsupported(
                    "POST mode needs every material's classifier to be of one kind (all MLPs or all SVMs)".into(),
                ));
            }
            let n_sv: usize = svms.iter().map(|m| m.n_support()).sum();
            tracing::warn!(
                "POST with RBF-SVMs: every ray sample loops over all {n_sv} support vectors \
                 (roughly {n_sv}× the exp and dot-product work of an MLP hidden unit per sample); \
                 PRE classifies each voxel once instead"
            );
            let (floats, bases) = svm_blocks(&svms);
            base = bases;
            let storage_range = self.ctx.adapter().max_storage_buffer_range_bytes;
            weight_block = Some((
                storage_block(storage_range, "SVM support vectors", &floats)?,
                false,
            ));
            (&shaders::RAYCAST_POST_SVM, ShaderPath::SvmStorage)
        } else {
            // Concatenated weights; all nets share one hidden size (a
            // specialization constant of the pipeline).
            let mut theta: Vec<f32> = Vec::new();
            for (m, classifier) in classifiers.iter().enumerate() {
                let mlp = match classifier {
                    AnyClassifier::Mlp(mlp) => mlp,
                    AnyClassifier::Svm(_) => {
                        return Err(RenderError::Unsupported(
                            "POST mode needs every material's classifier to be of one kind (all MLPs or all SVMs)".into(),
                        ))
                    }
                };
                if hidden.is_some_and(|h| h != mlp.hidden()) {
                    return Err(RenderError::Unsupported(
                        "POST mode needs every material's MLP to have the same hidden size".into(),
                    ));
                }
                hidden = Some(mlp.hidden());
                base[m] = i32::try_from(theta.len()).unwrap_or(i32::MAX);
                match &gpu_order {
                    Some(order) => theta.extend(crate::gpu::bank::permute_mlp_parameters(
                        mlp.parameters(),
                        mlp.n_inputs(),
                        mlp.hidden(),
                        order,
                    )),
                    None => theta.extend_from_slice(mlp.parameters()),
                }
            }
            let shape = format!("{n_features}-{}-1", hidden.unwrap_or(0));
            let name = match classifiers.len() {
                1 => format!("MLP {shape}"),
                k => format!("{k} MLPs {shape}"),
            };
            let storage_range = self.ctx.adapter().max_storage_buffer_range_bytes;
            // The bank shaders have no push-constant variant.
            let placed = mlp_weights(storage_range, &theta, &name, weights, !bank)?;
            let (uniform_shader, storage_shader) = if bank {
                (
                    &shaders::RAYCAST_POST_BANK_UNIFORM,
                    &shaders::RAYCAST_POST_BANK_STORAGE,
                )
            } else {
                (
                    &shaders::RAYCAST_POST_UNIFORM,
                    &shaders::RAYCAST_POST_STORAGE,
                )
            };
            let shader = match placed.block {
                MlpBlock::Push(bytes) => {
                    push = bytes;
                    weight_block = None;
                    &shaders::RAYCAST_POST_PUSH
                }
                MlpBlock::Uniform(bytes) => {
                    weight_block = Some((bytes, true));
                    uniform_shader
                }
                MlpBlock::Storage(bytes) => {
                    weight_block = Some((bytes, false));
                    storage_shader
                }
            };
            (shader, placed.path)
        };
        if let Some(occ) = occupancy {
            if occ.upper.materials != materials.len() {
                return Err(RenderError::Invalid(format!(
                    "the POST brick bounds were built for {} materials, rendering {}",
                    occ.upper.materials,
                    materials.len()
                )));
            }
        }
        let mut params = render_params(volume, materials, settings, base);
        if let Some(occ) = occupancy {
            set_occupancy_params(&mut params, &occ.upper, materials, volume);
        }
        let features = feature_params(spec, volume);
        let slot = self.frames.acquire()?;
        let mut block_bytes = vec![bytemuck::bytes_of(&params), bytemuck::bytes_of(&features)];
        if let Some((bytes, _)) = &weight_block {
            block_bytes.push(bytes);
        }
        let blocks = self.frames.upload(slot, &block_bytes)?;
        let mut bindings = vec![
            Binding::Sampled(volume.texture.image.view()),
            Binding::Uniform(blocks[0]),
            Binding::Uniform(blocks[1]),
        ];
        match &weight_block {
            Some((_, true)) => bindings.push(Binding::Uniform(blocks[2])),
            Some((_, false)) => bindings.push(Binding::Storage(blocks[2])),
            // Not declared by the push variant: any valid descriptor.
            None => bindings.push(Binding::Sampled(volume.texture.image.view())),
        }
        // The lower and upper bounds (both unread without skipping) and the
        // normals (read only with full_normals).
        let (lower, upper) = occupancy.map_or(
            (volume.texture.image.view(), volume.texture.image.view()),
            |o| (o.lower.view(), o.upper.image.view()),
        );
        let normals = volume
            .normals
            .as_ref()
            .filter(|_| full_normals)
            .map_or(volume.texture.image.view(), Image3d::view);
        at_binding(&bindings, binding_no::RAY_POST_LOWER_BOUNDS)?;
        bindings.push(Binding::Sampled(lower));
        at_binding(&bindings, binding_no::RAY_POST_NORMALS)?;
        bindings.push(Binding::Sampled(normals));
        at_binding(&bindings, binding_no::RAY_OCCUPANCY)?;
        bindings.push(Binding::Sampled(upper));
        // The neighbourhood image (integer texels: fetched, never filtered,
        // so bound with the nearest sampler).
        let neighbourhood = volume
            .neighbourhood
            .as_ref()
            .filter(|_| packed_bits.is_some())
            .or(self.unused_uint.as_ref())
            .ok_or_else(|| GpuError::Internal("POST neighbourhood placeholder missing".into()))?;
        at_binding(&bindings, binding_no::RAY_POST_NEIGHBOURHOOD)?;
        bindings.push(Binding::SampledNearest(neighbourhood.view()));
        // The bank's images (unused ones: the volume).
        if let Some(b) = bank_images {
            at_binding(&bindings, binding_no::RAY_POST_BANK_0)?;
            for i in 0..MAX_BANK_IMAGES {
                let view = b
                    .images
                    .get(i)
                    .map_or(volume.texture.image.view(), Image3d::view);
                bindings.push(Binding::Sampled(view));
            }
        }
        let spec_consts = ClassifySpecialization {
            channels: spec.channels as u32,
            use_value: spec.inputs.value.into(),
            use_gradient: spec.inputs.gradient.into(),
            use_neighbors: spec.inputs.neighbors.into(),
            use_position: spec.inputs.position.is_some().into(),
            // Interpolated values are not integers: never round.
            decode_round: 0,
            local_size: [1; 3],
            hidden: hidden.unwrap_or(1) as u32,
            svm_direct: svm_direct.into(),
        };
        let ray_spec = RaySpecialization {
            full_normals: full_normals.into(),
            packed_bits: packed_bits.unwrap_or(0),
            ..RaySpecialization::new(
                materials.len(),
                settings,
                params.counts[3] != 0,
                occupancy.is_some(),
            )
        };
        let mut specialization = ray_spec.words(Some(&spec_consts));
        if let Some(b) = bank_images {
            let words = BankClassifySpecialization {
                base: spec_consts,
                n_bank_images: b.images.len() as u32,
                bank_unorm: u32::from(b.format == BankFormat::R16Unorm),
            };
            specialization[..13].copy_from_slice(words.words());
        }
        let ticket = self.submit_frame(
            slot,
            shader,
            &bindings,
            &push,
            specialization,
            settings,
            &mut [],
        )?;
        Ok(PendingFrame {
            ticket,
            started,
            weights: Some(path),
            post_fetch: Some(if packed_bits.is_some() {
                PostFetch::Packed
            } else {
                PostFetch::Trilinear
            }),
        })
    }
}
