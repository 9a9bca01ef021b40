//! The three slicers: painting, the slice images, the colour bar.

use super::*;

impl ViewerUi {
    pub(super) fn central(&mut self, ctx: &egui::Context, ui: &mut egui::Ui) {
        let show_bar = self.app.view().modes.iter().any(|m| *m != ViewMode::Data);
        let full = ui.available_rect_before_wrap();
        let bar_h = if show_bar { 34.0 } else { 0.0 };
        let grid = Rect::from_min_max(full.min, Pos2::new(full.max.x, full.max.y - bar_h));
        let gap = 4.0;
        let cw = (grid.width() - gap) / 2.0;
        let ch = (grid.height() - gap) / 2.0;
        let cell = |i: usize| {
            let (cx, cy) = ((i % 2) as f32, (i / 2) as f32);
            Rect::from_min_size(
                Pos2::new(grid.min.x + cx * (cw + gap), grid.min.y + cy * (ch + gap)),
                Vec2::new(cw, ch),
            )
        };
        for (i, axis) in Axis::ALL.into_iter().enumerate() {
            let rect = cell(i);
            ui.scope_builder(egui::UiBuilder::new().max_rect(rect), |ui| {
                self.slicer(ctx, ui, axis)
            });
        }
        let rect = cell(3);
        ui.scope_builder(egui::UiBuilder::new().max_rect(rect), |ui| {
            self.view_3d(ctx, ui)
        });
        if show_bar {
            let bar_rect = Rect::from_min_max(
                Pos2::new(full.min.x + full.width() * 0.25, grid.max.y + 4.0),
                Pos2::new(full.min.x + full.width() * 0.75, grid.max.y + 16.0),
            );
            self.colour_bar(ctx, ui, bar_rect);
        } else {
            self.colour_bar_px = None;
        }
        ui.allocate_rect(full, Sense::hover());
    }

    pub(super) fn colour_bar(&mut self, ctx: &egui::Context, ui: &mut egui::Ui, rect: Rect) {
        let bar = colour_bar(256, 1, false);
        let tex = self.bar.get_or_insert_with(|| {
            let img = egui::ColorImage::from_rgba_unmultiplied(
                [bar.image.width, bar.image.height],
                &bar.image.rgba,
            );
            ctx.load_texture("colour bar", img, egui::TextureOptions::LINEAR)
        });
        let painter = ui.painter();
        painter.image(
            tex.id(),
            rect,
            Rect::from_min_max(Pos2::ZERO, Pos2::new(1.0, 1.0)),
            Color32::WHITE,
        );
        painter.rect_stroke(
            rect,
            0.0,
            UiStroke::new(1.0, Color32::GRAY),
            egui::StrokeKind::Outside,
        );
        let font = egui::FontId::proportional(11.0);
        let length = (bar.image.width - 1) as f32;
        for tick in &bar.ticks {
            let x = rect.min.x + tick.pos_px / length * rect.width();
            painter.line_segment(
                [Pos2::new(x, rect.max.y), Pos2::new(x, rect.max.y + 3.0)],
                UiStroke::new(1.0, Color32::GRAY),
            );
            painter.text(
                Pos2::new(x, rect.max.y + 3.0),
                egui::Align2::CENTER_TOP,
                &tick.label,
                font.clone(),
                ui.visuals().text_color(),
            );
        }
        painter.text(
            Pos2::new(rect.min.x - 8.0, rect.center().y),
            egui::Align2::RIGHT_CENTER,
            "certainty",
            font,
            ui.visuals().text_color(),
        );
        let ppp = self.pixels_per_point;
        self.colour_bar_px = Some([
            rect.min.x * ppp,
            rect.min.y * ppp,
            rect.max.x * ppp,
            rect.max.y * ppp,
        ]);
    }

    pub(super) fn slice_signature(&self, axis: Axis) -> u64 {
        let view = self.app.view();
        let a = axis.index();
        let classified = self
            .app
            .classified_slice(axis)
            .map(|c| (c.generation, c.slice));
        let materials: Vec<_> = self
            .app
            .materials()
            .iter()
            .map(|m| (m.id, m.visible, m.colour.map(f32::to_bits)))
            .collect();
        hash_of((
            view.slices[a],
            format!("{:?}", view.modes[a]),
            view.window_level.window.to_bits(),
            view.window_level.level.to_bits(),
            view.overlay_alpha.to_bits(),
            view.show_paint,
            view.selected,
            self.app.paint_generation(),
            classified,
            materials,
        ))
    }

    pub(super) fn slicer(&mut self, ctx: &egui::Context, ui: &mut egui::Ui, axis: Axis) {
        let a = axis.index();
        let dims = self.app.volume().dims();
        let spacing = self.app.volume().spacing_mm();
        let (au, av) = axis.in_plane();
        let (w, h) = (dims[au], dims[av]);
        // Header: name, slice slider, mode.
        let mut slice = self.app.view().slices[a];
        ui.horizontal(|ui| {
            ui.colored_label(
                AXIS_COLOURS[a],
                egui::RichText::new(axis_name(axis)).strong(),
            );
            let r = ui.add(egui::Slider::new(&mut slice, 0..=dims[a] - 1).integer());
            if r.changed() {
                self.act(Action::SetSlice {
                    axis,
                    slice,
                    over_ms: 0,
                });
            }
            let mode = self.app.view().modes[a];
            egui::ComboBox::from_id_salt(("mode", a))
                .selected_text(format!("{mode:?}").to_lowercase())
                .show_ui(ui, |ui| {
                    for m in [
                        ViewMode::Data,
                        ViewMode::Classification,
                        ViewMode::Overlay,
                        ViewMode::Uncertainty,
                    ] {
                        if ui
                            .selectable_label(mode == m, format!("{m:?}").to_lowercase())
                            .clicked()
                        {
                            self.act(Action::SetViewMode {
                                axis: Some(axis),
                                mode: m,
                            });
                        }
                    }
                });
        });
        // Texture, re-uploaded only when what it shows changed.
        let signature = self.slice_signature(axis);
        if self.slices[a].signature != signature || self.slices[a].texture.is_none() {
            let rebuild_start = Instant::now();
            let img = self.app.slice_image(axis);
            let color =
                egui::ColorImage::from_rgba_unmultiplied([img.width, img.height], &img.rgba);
            match &mut self.slices[a].texture {
                // Same size: rewrite in place (no new image or descriptor).
                Some(t) if t.size() == [img.width, img.height] => {
                    t.set_partial([0, 0], color, egui::TextureOptions::NEAREST)
                }
                Some(t) => t.set(color, egui::TextureOptions::NEAREST),
                None => {
                    self.slices[a].texture = Some(ctx.load_texture(
                        format!("slice {}", axis_name(axis)),
                        color,
                        egui::TextureOptions::NEAREST,
                    ))
                }
            }
            self.slices[a].signature = signature;
            self.slice_rebuilds += 1;
            self.slice_rebuild_ms += rebuild_start.elapsed().as_secs_f64() * 1e3;
            if let Some(p) = self.pending_latency.as_mut() {
                if p.latency.to_slice_ms.is_none() {
                    p.latency.to_slice_ms = Some(p.released.elapsed().as_secs_f64() * 1e3);
                }
            }
        }
        let area = ui.available_rect_before_wrap();
        let response = ui.allocate_rect(area, Sense::click_and_drag());
        // Physical aspect: the slice's extent in mm, fitted, then zoom/pan.
        let view = self.app.view().slicers[a];
        let (wmm, hmm) = (w as f32 * spacing[au], h as f32 * spacing[av]);
        let fit = (area.width() / wmm).min(area.height() / hmm);
        let scale_mm = fit * view.zoom; // points per mm
        let size = Vec2::new(wmm * scale_mm, hmm * scale_mm);
        let px = Vec2::new(size.x / w as f32, size.y / h as f32); // points per slice pixel
        let centre = area.center() + Vec2::new(view.pan[0] * px.x, view.pan[1] * px.y);
        let image_rect = Rect::from_center_size(centre, size);
        // X and Y slices have z as their v axis: drawn upwards (head up).
        let flip = axis != Axis::Z;
        let to_screen = |u: f32, v: f32| {
            let y = (v + 0.5) * px.y;
            Pos2::new(
                image_rect.min.x + (u + 0.5) * px.x,
                if flip {
                    image_rect.max.y - y
                } else {
                    image_rect.min.y + y
                },
            )
        };
        let to_slice = |p: Pos2| {
            let y = if flip {
                image_rect.max.y - p.y
            } else {
                p.y - image_rect.min.y
            };
            [(p.x - image_rect.min.x) / px.x - 0.5, y / px.y - 0.5]
        };
        let uv = if flip {
            Rect::from_min_max(Pos2::new(0.0, 1.0), Pos2::new(1.0, 0.0))
        } else {
            Rect::from_min_max(Pos2::ZERO, Pos2::new(1.0, 1.0))
        };
        let painter = ui.painter_at(area);
        // Only around the (opaque) slice: on lavapipe every covered pixel
        // is shaded, so a fill under the image costs frame time for nothing.
        fill_around(&painter, area, image_rect, Color32::from_gray(12));
        if let Some(t) = &self.slices[a].texture {
            painter.image(t.id(), image_rect, uv, Color32::WHITE);
        }
        // Crosshair: where the other two slices cut this one.
        let slices = self.app.view().slices;
        let cu = to_screen(slices[au] as f32, 0.0).x;
        let cv = to_screen(0.0, slices[av] as f32).y;
        painter.line_segment(
            [
                Pos2::new(cu, image_rect.min.y),
                Pos2::new(cu, image_rect.max.y),
            ],
            UiStroke::new(1.0, AXIS_COLOURS[au].gamma_multiply(0.7)),
        );
        painter.line_segment(
            [
                Pos2::new(image_rect.min.x, cv),
                Pos2::new(image_rect.max.x, cv),
            ],
            UiStroke::new(1.0, AXIS_COLOURS[av].gamma_multiply(0.7)),
        );
        // "Paint here next": the least certain region.
        if let Some(cue) = self.app.paint_here_next(axis) {
            let r = Rect::from_two_pos(
                to_screen(cue.u0 as f32 - 0.5, cue.v0 as f32 - 0.5),
                to_screen(
                    (cue.u0 + cue.width) as f32 - 0.5,
                    (cue.v0 + cue.height) as f32 - 0.5,
                ),
            );
            painter.rect_stroke(
                r,
                2.0,
                UiStroke::new(2.0, CUE_COLOUR),
                egui::StrokeKind::Middle,
            );
            painter.text(
                r.left_top() + Vec2::new(2.0, -2.0),
                egui::Align2::LEFT_BOTTOM,
                "paint here next",
                egui::FontId::proportional(11.0),
                CUE_COLOUR,
            );
        }
        // Brush outline and the stroke being dragged.
        let brush = self.app.view().brush;
        let radius_pts = brush.radius_mm * scale_mm;
        let tool_colour = match brush.tool {
            Tool::In => Color32::from_rgb(255, 220, 0),
            Tool::Out => Color32::from_rgb(0, 210, 110),
            Tool::Erase => Color32::WHITE,
        };
        if let Some(stroke) = self.stroke.as_ref().filter(|s| s.axis == axis) {
            let pts: Vec<Pos2> = stroke
                .points
                .iter()
                .map(|p| to_screen(p[0], p[1]))
                .collect();
            painter.add(egui::Shape::line(
                pts.clone(),
                UiStroke::new((2.0 * radius_pts).max(1.0), tool_colour.gamma_multiply(0.5)),
            ));
            if pts.len() == 1 {
                painter.circle_filled(pts[0], radius_pts, tool_colour.gamma_multiply(0.5));
            }
        }
        if let Some(pos) = response.hover_pos() {
            painter.circle_stroke(pos, radius_pts.max(1.0), UiStroke::new(1.0, tool_colour));
        }

        // Input: left drag paints, right/middle drag pans, wheel moves the
        // slice, Ctrl+wheel zooms; arrow keys / Page keys move the slice.
        let slice_now = slices[a];
        if response.drag_started_by(egui::PointerButton::Primary) {
            if let Some(pos) = response.interact_pointer_pos() {
                self.stroke = Some(ActiveStroke {
                    axis,
                    slice: slice_now,
                    points: vec![to_slice(pos)],
                });
            }
        } else if response.dragged_by(egui::PointerButton::Primary) {
            if let (Some(pos), Some(stroke)) =
                (response.interact_pointer_pos(), self.stroke.as_mut())
            {
                let p = to_slice(pos);
                if stroke
                    .points
                    .last()
                    .is_none_or(|q| (q[0] - p[0]).hypot(q[1] - p[1]) >= 0.5)
                {
                    stroke.points.push(p);
                }
            }
        }
        if response.drag_stopped_by(egui::PointerButton::Primary) {
            if let Some(stroke) = self.stroke.take().filter(|s| s.axis == axis) {
                self.act(Action::Paint {
                    axis,
                    slice: Some(stroke.slice),
                    points: stroke.points,
                    coords: Default::default(),
                    tool: None,
                    radius_mm: None,
                });
            }
        }
        if response.clicked() {
            if let Some(pos) = response.interact_pointer_pos() {
                self.act(Action::Paint {
                    axis,
                    slice: Some(slice_now),
                    points: vec![to_slice(pos)],
                    coords: Default::default(),
                    tool: None,
                    radius_mm: None,
                });
            }
        }
        if response.dragged_by(egui::PointerButton::Secondary)
            || response.dragged_by(egui::PointerButton::Middle)
        {
            // Pan is in screen-aligned slice pixels (the display offset).
            let d = response.drag_delta();
            self.act(Action::PanSlicer {
                axis,
                dx: d.x / px.x,
                dy: d.y / px.y,
            });
        }
        if response.hovered() {
            let (scroll, zoom_key, keys) = ui.input(|i| {
                let up = i.key_pressed(egui::Key::ArrowUp) || i.key_pressed(egui::Key::PageUp);
                let down =
                    i.key_pressed(egui::Key::ArrowDown) || i.key_pressed(egui::Key::PageDown);
                (
                    wheel_notches(i),
                    i.modifiers.command,
                    i64::from(up) - i64::from(down),
                )
            });
            if scroll != 0.0 {
                if zoom_key {
                    self.act(Action::ZoomSlicer {
                        axis,
                        factor: if scroll > 0.0 { 1.15 } else { 1.0 / 1.15 },
                    });
                } else {
                    self.act(Action::MoveSlice {
                        axis,
                        delta: if scroll > 0.0 { 1 } else { -1 },
                    });
                }
            }
            if keys != 0 {
                self.act(Action::MoveSlice { axis, delta: keys });
            }
            if let Some(pos) = response.hover_pos() {
                let [u, v] = to_slice(pos);
                let (ui_, vi) = (u.round(), v.round());
                if ui_ >= 0.0 && vi >= 0.0 && (ui_ as usize) < w && (vi as usize) < h {
                    let c = self
                        .app
                        .classified_slice(axis)
                        .and_then(|c| c.certainty.get(vi as usize * w + ui_ as usize).copied());
                    let text = match c {
                        Some(c) => format!("({ui_:.0}, {vi:.0})  certainty {c:.2}"),
                        None => format!("({ui_:.0}, {vi:.0})"),
                    };
                    painter.text(
                        area.left_bottom() + Vec2::new(4.0, -4.0),
                        egui::Align2::LEFT_BOTTOM,
                        text,
                        egui::FontId::monospace(11.0),
                        Color32::LIGHT_GRAY,
                    );
                }
            }
        }
    }
}
