//! The 3-D view: what is asked of the worker, and showing what it delivers.

use super::*;
use crate::classify::mlp::{Mlp, MlpParams};
use crate::classify::model::AnyClassifier;
use crate::features::FeatureSpec;

impl ViewerUi {
    pub(super) fn render_request(&self, width: u32, height: u32) -> Request {
        let view = self.app.view();
        let vol = self.app.volume();
        let dims = vol.dims();
        let spacing = vol.spacing_mm();
        let planes = Axis::ALL
            .into_iter()
            .filter_map(|axis| {
                let clip: AxisClip = view.clip[axis.index()];
                clip.enabled.then(|| {
                    let a = axis.index();
                    CuttingPlane::axis(
                        a,
                        clip.position * dims[a] as f32 * spacing[a],
                        clip.keep_above,
                    )
                })
            })
            .collect();
        let materials = self
            .app
            .materials()
            .iter()
            .filter(|m| m.visible)
            .filter_map(|m| {
                let model = m.model.as_ref()?;
                Some(MaterialView {
                    key: m.id.0,
                    material: GpuMaterial::new(m.colour),
                    classifier: Arc::clone(&model.classifier),
                    spec: Arc::clone(&model.spec),
                    model_generation: model.generation,
                })
            })
            .take(crate::gpu::raycast::MAX_MATERIALS)
            .collect();
        Request {
            settings: RenderSettings {
                width,
                height,
                camera: view.camera.into(),
                planes,
                slices: slicer_planes(view, spacing),
                ..RenderSettings::default()
            },
            mode: view.render_mode,
            compare: view.compare,
            materials,
            level: LEVELS[0],
            warm_only: false,
        }
    }

    /// An untrained model of the selected material's learner and inputs,
    /// for [`Request::warm_only`] (MLPs on the paper's inputs: a bank is
    /// fitted, and an SVM's pipeline depends on its support vectors, only
    /// once training ran).
    fn post_stand_in(&mut self) -> Option<MaterialView> {
        let m = self
            .app
            .selected()
            .or_else(|| self.app.materials().first())?;
        let Learner::Mlp { hidden } = m.learner else {
            return None;
        };
        if m.bank.is_some() {
            return None;
        }
        let key = (m.id.0, m.inputs, hidden);
        if let Some((k, view)) = &self.post_stand_in {
            if *k == key {
                return Some(view.clone());
            }
        }
        let colour = m.colour;
        let spec = FeatureSpec::for_volume(self.app.volume(), m.inputs).ok()?;
        let params = MlpParams {
            hidden,
            ..MlpParams::default()
        };
        let mlp = Mlp::new(spec.len(), params).ok()?;
        let view = MaterialView {
            key: key.0,
            material: GpuMaterial::new(colour),
            classifier: Arc::new(AnyClassifier::Mlp(mlp)),
            spec: Arc::new(spec),
            // No trainer or file model has it: the worker's caches keyed by
            // generation (POST's skipping grid) never mistake the two.
            model_generation: u64::MAX,
        };
        self.post_stand_in = Some((key, view.clone()));
        Some(view)
    }

    pub(super) fn receive_3d(&mut self, ctx: &egui::Context) {
        let Some(result) = self.view3d.take_result() else {
            return;
        };
        self.view3d_note = result.error.clone();
        self.gpu_bytes = self.view3d.gpu_info().1;
        if result.frames.is_empty() {
            return;
        }
        self.render_ms = Some(result.total_ms);
        if result.classify_ms.is_some() {
            self.classify3d_ms = result.classify_ms;
        }
        // The frames' time without the PRE pass: what the level changes.
        self.progressive.record(
            result.level,
            result.total_ms - result.classify_ms.unwrap_or(0.0),
        );
        self.level3d = result.level;
        self.pipelines_building3d = result.pipelines_building;
        *self.levels_used.entry(result.level.label()).or_default() += 1;
        if let Some(s) = self.drags.last_mut() {
            if s.refine_ms.is_none() && result.level.index == 0 && result.requested_at >= s.ended {
                s.refine_ms = Some(s.ended.elapsed().as_secs_f64() * 1e3);
            }
        }
        // The cost of the selected material's inputs, shown next to the
        // input checkboxes: whole-volume classify ms and 3-D frame rate.
        let render_ms = result.total_ms - result.classify_ms.unwrap_or(0.0);
        if let (Some(classify_ms), Some(m)) = (self.classify3d_ms, self.app.selected()) {
            if let Some(model) = &m.model {
                let cost = InputCost {
                    inputs: m.inputs,
                    label: inputs_label(m.inputs, &model.spec),
                    classify_ms,
                    render_fps: (render_ms > 0.0).then(|| 1e3 / render_ms),
                };
                self.app.record_input_cost(cost);
            }
        }
        self.frames_3d += 1;
        self.frames_3d_partial += u64::from(result.partial);
        self.last_partial_3d = result.partial;
        let mut textures = Vec::new();
        for (mode, frame) in &result.frames {
            self.frame3d_s[usize::from(*mode == RenderMode::Post)] = Some(frame.wall_s);
        }
        for (i, (mode, mut frame)) in result.frames.into_iter().enumerate() {
            // Premultiplied over the background: c + (1 − a)·bg, opaque.
            let bg = u16::from(VIEW3D_BACKGROUND);
            for p in frame.rgba.chunks_exact_mut(4) {
                let under = (u16::from(255 - p[3]) * bg + 127) / 255;
                for c in &mut p[..3] {
                    *c = (u16::from(*c) + under).min(255) as u8;
                }
                p[3] = 255;
            }
            let image = egui::ColorImage::from_rgba_premultiplied(
                [frame.width as usize, frame.height as usize],
                &frame.rgba,
            );
            let tex = match self.textures3d.get_mut(i) {
                Some((_, t)) if t.size() == [frame.width as usize, frame.height as usize] => {
                    t.set_partial([0, 0], image, egui::TextureOptions::LINEAR);
                    t.clone()
                }
                _ => ctx.load_texture(format!("3-D view {i}"), image, egui::TextureOptions::LINEAR),
            };
            textures.push((mode, tex));
        }
        self.textures3d = textures;
        if let Some(p) = self.pending_latency.as_mut() {
            if p.latency.to_3d_ms.is_none()
                && p.trained_at.is_some_and(|t| result.requested_at >= t)
            {
                p.latency.to_3d_ms = Some(p.released.elapsed().as_secs_f64() * 1e3);
            }
        }
    }

    pub(super) fn view_3d(&mut self, _ctx: &egui::Context, ui: &mut egui::Ui) {
        let view = self.app.view().clone();
        ui.horizontal(|ui| {
            ui.strong("3-D");
            ui.label(if view.compare {
                "PRE | POST".to_string()
            } else {
                format!("{:?}", view.render_mode).to_uppercase()
            });
            ui.small("drag: orbit · right-drag: pan · wheel: zoom");
        });
        let area = ui.available_rect_before_wrap();
        let response = ui.allocate_rect(area, Sense::click_and_drag());
        let painter = ui.painter_at(area);
        let panes = if view.compare { 2 } else { 1 };
        let pane_w = area.width() / panes as f32;
        let cap = if self.cpu_adapter {
            CPU_RENDER_SIDE
        } else {
            GPU_RENDER_SIDE
        };
        let ppp = self.pixels_per_point;
        let (mut w_px, mut h_px) = ((pane_w * ppp).max(8.0), (area.height() * ppp).max(8.0));
        let shrink = (cap as f32 / w_px.max(h_px)).min(1.0);
        w_px *= shrink;
        h_px *= shrink;
        let mut request = self.render_request(w_px as u32, h_px as u32);
        // Reduced while the view changes (budget 0: never), full when still.
        let level = if self.progressive.budget_ms > 0.0 {
            self.progressive.level(&request.signature(), Instant::now())
        } else {
            LEVELS[0]
        };
        request.settings = level.apply(&request.settings);
        request.level = level;
        if self.progressive.refine_pending() {
            // Come back for the full-quality frame once the view is still.
            _ctx.request_repaint_after(crate::gpu::progressive::STILL_AFTER);
        }
        let nothing = request.materials.is_empty();
        if nothing && (view.compare || view.render_mode == RenderMode::Post) {
            if let Some(stand_in) = self.post_stand_in() {
                request.materials = vec![stand_in];
                request.warm_only = true;
            }
        }
        self.view3d.request(request);
        let shown: Vec<(Rect, Rect)> = (0..panes.min(self.textures3d.len()))
            .map(|i| {
                let pane = Rect::from_min_size(
                    Pos2::new(area.min.x + i as f32 * pane_w, area.min.y),
                    Vec2::new(pane_w, area.height()),
                );
                let size = self.textures3d[i].1.size_vec2();
                let s = (pane.width() / size.x).min(pane.height() / size.y);
                (pane, Rect::from_center_size(pane.center(), size * s))
            })
            .collect();
        // The frames are opaque: the background only around them.
        let bg = Color32::from_gray(VIEW3D_BACKGROUND);
        match shown.as_slice() {
            [(_, r)] => fill_around(&painter, area, *r, bg),
            _ => {
                painter.rect_filled(area, 0.0, bg);
            }
        }
        for (&(pane, r), (mode, tex)) in shown.iter().zip(&self.textures3d) {
            painter.image(
                tex.id(),
                r,
                Rect::from_min_max(Pos2::ZERO, Pos2::new(1.0, 1.0)),
                Color32::WHITE,
            );
            painter.text(
                pane.left_top() + Vec2::new(4.0, 4.0),
                egui::Align2::LEFT_TOP,
                format!("{mode:?}").to_uppercase(),
                egui::FontId::proportional(12.0),
                Color32::LIGHT_GRAY,
            );
        }
        if view.compare && shown.len() == 1 && self.pipelines_building3d > 0 {
            painter.text(
                Pos2::new(area.min.x + 1.5 * pane_w, area.center().y),
                egui::Align2::CENTER_CENTER,
                "POST: building its shaders…",
                egui::FontId::proportional(14.0),
                Color32::GRAY,
            );
        }
        if nothing {
            painter.text(
                area.center(),
                egui::Align2::CENTER_CENTER,
                "paint 'in' and 'out' to train a classifier",
                egui::FontId::proportional(14.0),
                Color32::GRAY,
            );
        }
        if response.dragged_by(egui::PointerButton::Primary) {
            let d = response.drag_delta();
            self.act(Action::Orbit {
                d_azimuth_deg: -d.x * 0.5,
                d_elevation_deg: d.y * 0.5,
                over_ms: 0,
            });
        }
        if response.dragged_by(egui::PointerButton::Secondary)
            || response.dragged_by(egui::PointerButton::Middle)
        {
            let d = response.drag_delta();
            self.act(Action::PanCamera {
                dx: -d.x / area.height() * 2.0,
                dy: d.y / area.height() * 2.0,
            });
        }
        if response.hovered() {
            let scroll = ui.input(wheel_notches);
            if scroll != 0.0 {
                self.act(Action::Zoom {
                    factor: if scroll > 0.0 { 0.9 } else { 1.0 / 0.9 },
                });
            }
        }
    }
}
