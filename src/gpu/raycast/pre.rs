//! Preclassified rendering: certainty images through the materials' ramps.

use super::*;

impl RayCaster {
    /// Preclassified rendering: `certainty[m]` (one image per material, the
    /// volume's dims) through `materials[m]`, skipping empty bricks when an
    /// `occupancy` grid built from the same images is given. Images are
    /// transitioned to shader-read as needed.
    pub fn render_pre(
        &mut self,
        certainty: &mut [&mut Image3d],
        occupancy: Option<&Occupancy>,
        materials: &[Material],
        settings: &RenderSettings,
    ) -> Result<Frame, RenderError> {
        let pending = self.submit_pre(certainty, occupancy, materials, settings)?;
        self.finish(pending)
    }

    /// [`RayCaster::render_pre`] without waiting: the frame is read back by
    /// [`RayCaster::finish`], and up to
    /// [`MAX_FRAMES_IN_FLIGHT`](crate::gpu::frames::MAX_FRAMES_IN_FLIGHT) may be
    /// pending at once. The images may change or drop meanwhile (later
    /// submissions are ordered after this one; drops are deferred).
    pub fn submit_pre(
        &mut self,
        certainty: &mut [&mut Image3d],
        occupancy: Option<&Occupancy>,
        materials: &[Material],
        settings: &RenderSettings,
    ) -> Result<PendingFrame, RenderError> {
        let started = Instant::now();
        settings.validate()?;
        check_materials(materials)?;
        if certainty.len() != materials.len() {
            return Err(RenderError::Invalid(format!(
                "{} certainty images for {} materials",
                certainty.len(),
                materials.len()
            )));
        }
        let volume = self.volume.as_ref().ok_or(RenderError::NoVolume)?;
        for image in certainty.iter() {
            if image.dims() != volume.texture.image.dims() {
                return Err(RenderError::Invalid(format!(
                    "certainty image {:?} is {:?} voxels, the volume {:?}",
                    image.name(),
                    image.dims(),
                    volume.texture.image.dims()
                )));
            }
            self.check_linear(image.format())?;
        }
        if settings.shading.enabled {
            self.ensure_normals()?;
            if let Some(first) = certainty.first_mut() {
                self.ensure_packed(first)?;
            }
        }
        let volume = self.volume.as_ref().ok_or(RenderError::NoVolume)?;
        if let Some(occ) = occupancy {
            if occ.materials != materials.len() {
                return Err(RenderError::Invalid(format!(
                    "the occupancy grid was built for {} materials, rendering {}",
                    occ.materials,
                    materials.len()
                )));
            }
        }
        let mut params = render_params(volume, materials, settings, [0; 4]);
        if let Some(occ) = occupancy {
            set_occupancy_params(&mut params, occ, materials, volume);
        }
        let spec = RaySpecialization::new(
            materials.len(),
            settings,
            params.counts[3] != 0,
            occupancy.is_some(),
        );
        let slot = self.frames.acquire()?;
        let blocks = self.frames.upload(slot, &[bytemuck::bytes_of(&params)])?;
        let mut bindings = vec![
            Binding::Sampled(volume.texture.image.view()),
            Binding::Uniform(blocks[0]),
        ];
        at_binding(&bindings, binding_no::RAY_PRE_CERTAINTY_0)?;
        for m in 0..MAX_MATERIALS {
            let image = certainty.get(m).unwrap_or(&certainty[0]);
            bindings.push(Binding::Sampled(image.view()));
        }
        // Without a grid the binding still needs a valid image (unused: brick.w = 0).
        at_binding(&bindings, binding_no::RAY_OCCUPANCY)?;
        bindings.push(Binding::Sampled(
            occupancy.map_or(certainty[0].view(), |o| o.image.view()),
        ));
        // Without shading the normals are not read (nor built): any image will do.
        at_binding(&bindings, binding_no::RAY_PRE_NORMALS)?;
        bindings.push(Binding::Sampled(
            volume
                .normals
                .as_ref()
                .map_or(certainty[0].view(), Image3d::view),
        ));
        let ticket = self.submit_frame(
            slot,
            &shaders::RAYCAST_PRE,
            &bindings,
            &[],
            spec.words(None),
            settings,
            certainty,
        )?;
        Ok(PendingFrame {
            ticket,
            started,
            weights: None,
            post_fetch: None,
        })
    }
}
