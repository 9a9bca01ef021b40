//! The side panels, the file row, the status bar and the dialogs.

use super::*;

impl ViewerUi {
    pub(super) fn file_row(&mut self, ui: &mut egui::Ui) {
        ui.horizontal(|ui| {
            ui.label("File:");
            ui.add(
                egui::TextEdit::singleline(&mut self.path_field)
                    .hint_text("path (or drop a file onto the window)")
                    .desired_width(320.0),
            );
            let path = PathBuf::from(self.path_field.trim());
            let has_path = !self.path_field.trim().is_empty();
            ui.add_enabled_ui(has_path, |ui| {
                ui.menu_button("Open", |ui| {
                    if ui.button("volume").clicked() {
                        self.start_open(path.clone());
                        ui.close();
                    }
                    if ui.button("labels").clicked() {
                        self.act(Action::LoadLabels { path: path.clone() });
                        ui.close();
                    }
                    if ui.button("model").clicked() {
                        self.act(Action::LoadModel { path: path.clone() });
                        ui.close();
                    }
                    if ui.button("session").clicked() {
                        self.start_load_session(path.clone());
                        ui.close();
                    }
                });
                ui.menu_button("Save", |ui| {
                    if ui.button("labels (NIfTI)").clicked() {
                        self.act(Action::SaveLabels { path: path.clone() });
                        ui.close();
                    }
                    if ui.button("model").clicked() {
                        self.act(Action::SaveModel {
                            path: path.clone(),
                            material: None,
                        });
                        ui.close();
                    }
                    if ui.button("session").clicked() {
                        self.act(Action::SaveSession { path: path.clone() });
                        ui.close();
                    }
                });
            });
            ui.separator();
            ui.label(self.app.source().display_name());
            if let Some((text, is_error)) = &self.message {
                ui.separator();
                let colour = if *is_error {
                    Color32::from_rgb(255, 120, 100)
                } else {
                    ui.visuals().text_color()
                };
                ui.colored_label(colour, text);
            }
        });
    }

    pub(super) fn status_bar(&mut self, ui: &mut egui::Ui, info: &FrameInfo<'_>) {
        let status = self.app.status();
        let t = &status.training;
        ui.horizontal_wrapped(|ui| {
            ui.label(info.adapter);
            ui.separator();
            ui.label(format!(
                "samples {} ({} in / {} out)",
                t.samples, t.samples_in, t.samples_out
            ));
            ui.separator();
            ui.label(match t.error {
                Some(e) => format!("error {e:.4}"),
                None => "error –".into(),
            });
            ui.separator();
            ui.label(format!("{:.0} it/s", t.iterations_per_s));
            if t.converged {
                ui.label("(converged)");
            }
            if let Some(note) = &t.note {
                ui.label(note);
            }
            ui.separator();
            ui.label(match status.last_classify_ms {
                Some(ms) => format!("slices {ms:.1} ms"),
                None => "slices –".into(),
            });
            ui.label(match self.classify3d_ms {
                Some(ms) => format!("volume {ms:.0} ms"),
                None => "volume –".into(),
            });
            ui.separator();
            let ui_fps = info.frame_ms.map_or(0.0, |ms| 1e3 / ms.max(1e-3));
            ui.label(format!("UI {ui_fps:.0} fps"));
            ui.label(match self.render_ms {
                Some(ms) => format!(
                    "3-D {:.1} fps · {}{}",
                    1e3 / ms.max(1e-3),
                    self.level3d.label(),
                    if self.pipelines_building3d > 0 {
                        " · building shaders"
                    } else {
                        ""
                    }
                ),
                None => "3-D –".into(),
            });
            ui.separator();
            ui.label(format!(
                "GPU {:.1} MiB",
                self.gpu_bytes as f64 / (1024.0 * 1024.0)
            ));
            // The CPU feature bank's planes live in host memory (training and
            // the slices use them; the GPU's images are in "GPU" above).
            let bank_bytes = crate::features::BankPlanes::cached_bytes();
            if bank_bytes > 0 {
                ui.label(format!(
                    "feature bank {:.0} MiB (CPU)",
                    bank_bytes as f64 / (1024.0 * 1024.0)
                ));
            }
            if self.view3d.busy() {
                ui.add(egui::Spinner::new());
            }
            if status.unsaved {
                ui.separator();
                ui.label("unsaved");
            }
            if let Some(f) = self.app.following() {
                ui.separator();
                ui.label(format!(
                    "following {} ({} received, read-only)",
                    f.url, f.received
                ));
                if let Some(e) = &f.last_error {
                    ui.colored_label(Color32::from_rgb(255, 120, 100), e);
                }
            }
        });
    }

    pub(super) fn side_panels(&mut self, ui: &mut egui::Ui) {
        ui.heading("Brush");
        let brush = self.app.view().brush;
        ui.horizontal(|ui| {
            for (tool, label) in [
                (Tool::In, "in (I)"),
                (Tool::Out, "out (O)"),
                (Tool::Erase, "erase (E)"),
            ] {
                if ui.selectable_label(brush.tool == tool, label).clicked() {
                    self.act(Action::SetTool { tool });
                }
            }
        });
        let mut radius = brush.radius_mm;
        if ui
            .add(egui::Slider::new(&mut radius, 0.5..=30.0).text("radius mm ([ ])"))
            .changed()
        {
            self.act(Action::SetBrushRadius { radius_mm: radius });
        }
        ui.horizontal(|ui| {
            let s = self.app.status();
            if ui
                .add_enabled(s.undo_len > 0, egui::Button::new("Undo"))
                .clicked()
            {
                self.act(Action::Undo);
            }
            if ui
                .add_enabled(s.redo_len > 0, egui::Button::new("Redo"))
                .clicked()
            {
                self.act(Action::Redo);
            }
        });
        ui.separator();
        self.materials_panel(ui);
        ui.separator();
        self.classifier_panel(ui);
        ui.separator();
        self.view_panel(ui);
        ui.separator();
        self.render_panel(ui);
        ui.separator();
        self.apply_panel(ui);
    }

    /// Apply a saved classifier to a whole volume (another scan) and write
    /// the certainty as NIfTI, on a worker thread with progress.
    pub(super) fn apply_panel(&mut self, ui: &mut egui::Ui) {
        ui.heading("Apply a saved classifier");
        for (field, hint) in
            self.apply_paths
                .iter_mut()
                .zip(["model file", "volume", "output .nii.gz"])
        {
            ui.add(egui::TextEdit::singleline(field).hint_text(hint));
        }
        let [model, volume, output] = self.apply_paths.clone().map(|p| PathBuf::from(p.trim()));
        let ready =
            self.applying.is_none() && self.apply_paths.iter().all(|p| !p.trim().is_empty());
        if ui.add_enabled(ready, egui::Button::new("Apply")).clicked() {
            self.applying = Some(start_apply_model(model, volume, output));
        }
        ui.small("the model's normalisation is checked against the volume (domain-shift warning)");
        // A pyramid opened at a coarse level: the trained classifier on the
        // full-resolution level, chunk by chunk (as `classify --memory-limit`).
        if let VolumeSource::Zarr { path, level } = self.app.source().clone() {
            if level > 0 {
                ui.add(
                    egui::TextEdit::singleline(&mut self.full_res_output)
                        .hint_text("full-resolution output .zarr"),
                );
                let output = PathBuf::from(self.full_res_output.trim());
                let ready = self.applying.is_none() && !self.full_res_output.trim().is_empty();
                if ui
                    .add_enabled(ready, egui::Button::new("Apply at full resolution"))
                    .on_hover_text(format!(
                        "level 0 of {} (painting on level {level})",
                        path.display()
                    ))
                    .clicked()
                {
                    match self.app.model_file(None) {
                        Ok(model) => {
                            self.applying = Some(crate::app::start_apply_full_resolution(
                                model,
                                path,
                                output,
                                FULL_RES_MEMORY_LIMIT,
                            ))
                        }
                        Err(e) => self.message = Some((format!("apply: {e}"), true)),
                    }
                }
            }
        }
    }

    pub(super) fn materials_panel(&mut self, ui: &mut egui::Ui) {
        ui.heading("Materials");
        let selected = self.app.view().selected;
        let materials: Vec<_> = self
            .app
            .materials()
            .iter()
            .map(|m| (m.id, m.name.clone(), m.colour, m.visible, m.model.is_some()))
            .collect();
        for (id, name, colour, visible, trained) in materials {
            ui.horizontal(|ui| {
                // Material colours are linear; egui's `_rgb` picker takes
                // linear RGB and shows it sRGB-encoded (as the paint overlay,
                // app::linear_to_srgb8).
                let mut c = colour;
                if picker_changed_colour(ui.color_edit_button_rgb(&mut c).changed(), colour, c) {
                    self.act(Action::RecolourMaterial {
                        material: id,
                        colour: c,
                    });
                }
                let mut v = visible;
                if ui.checkbox(&mut v, "").on_hover_text("visible").changed() {
                    self.act(Action::SetMaterialVisible {
                        material: id,
                        visible: v,
                    });
                }
                match &mut self.rename {
                    Some((rid, text)) if *rid == id => {
                        let r = ui.text_edit_singleline(text);
                        if r.lost_focus() {
                            let name = text.clone();
                            self.rename = None;
                            self.act(Action::RenameMaterial { material: id, name });
                        }
                    }
                    _ => {
                        let label = if trained {
                            format!("{name} (trained)")
                        } else {
                            name.clone()
                        };
                        let r = ui.selectable_label(selected == Some(id), label);
                        if r.clicked() {
                            self.act(Action::SelectMaterial { material: id });
                        }
                        if r.double_clicked() {
                            self.rename = Some((id, name.clone()));
                        }
                    }
                }
                if ui.small_button("🗑").on_hover_text("delete").clicked() {
                    self.act(Action::DeleteMaterial { material: id });
                }
            });
        }
        if ui.button("Add material").clicked() {
            self.act(Action::AddMaterial { name: None });
        }
        ui.small("double-click a name to rename; only the selected material trains");
    }

    pub(super) fn classifier_panel(&mut self, ui: &mut egui::Ui) {
        ui.heading("Classifier");
        let Some(m) = self.app.selected() else {
            ui.label("no material selected");
            return;
        };
        let (learner, inputs, bank) = (m.learner.clone(), m.inputs, m.bank.clone());
        let mut is_mlp = matches!(learner, Learner::Mlp { .. });
        ui.horizontal(|ui| {
            let was = is_mlp;
            ui.radio_value(&mut is_mlp, true, "MLP");
            ui.radio_value(&mut is_mlp, false, "SVM");
            if was != is_mlp {
                let l = if is_mlp {
                    Learner::Mlp { hidden: 8 }
                } else {
                    Learner::Svm {
                        c: 10.0,
                        gamma: None,
                    }
                };
                self.act(Action::SetLearner {
                    material: None,
                    learner: l,
                });
            }
        });
        match learner {
            Learner::Mlp { hidden } => {
                let mut h = hidden;
                if ui
                    .add(egui::Slider::new(&mut h, 1..=64).text("hidden units"))
                    .changed()
                {
                    self.act(Action::SetLearner {
                        material: None,
                        learner: Learner::Mlp { hidden: h },
                    });
                }
            }
            Learner::Svm { c, gamma } => {
                let mut c2 = c;
                let mut auto = gamma.is_none();
                let mut g = gamma.unwrap_or(0.1);
                let mut changed = ui
                    .add(
                        egui::Slider::new(&mut c2, 0.01..=1000.0)
                            .logarithmic(true)
                            .text("C"),
                    )
                    .changed();
                changed |= ui.checkbox(&mut auto, "γ = scale").changed();
                if !auto {
                    changed |= ui
                        .add(
                            egui::Slider::new(&mut g, 1e-4..=100.0)
                                .logarithmic(true)
                                .text("γ"),
                        )
                        .changed();
                }
                if changed {
                    self.act(Action::SetLearner {
                        material: None,
                        learner: Learner::Svm {
                            c: c2,
                            gamma: (!auto).then_some(g),
                        },
                    });
                }
            }
        }
        ui.label("Inputs:");
        let mut next = inputs;
        let costs = self.app.status().input_costs;
        ui.horizontal_wrapped(|ui| {
            ui.checkbox(&mut next.value, "value");
            ui.checkbox(&mut next.gradient, "gradient");
            ui.checkbox(&mut next.neighbors, "neighbours");
            let mut position = next.position.is_some();
            if ui.checkbox(&mut position, "position").changed() {
                next.position = position.then_some(PositionMode::Grid);
            }
        });
        if next != inputs {
            self.act(Action::SetInputs {
                material: None,
                inputs: InputsArg::Flags(next),
                scales: None,
            });
        }
        // The multi-scale feature bank: groups and scales (mm). Choosing it
        // filters the volume once (seconds for a large volume).
        ui.label("Feature bank (scales in mm):");
        let groups = bank.as_ref().map(|b| b.groups.clone()).unwrap_or_default();
        let mut next_groups = groups.clone();
        ui.horizontal_wrapped(|ui| {
            for g in crate::features::BankGroup::ALL {
                let mut on = next_groups.contains(&g);
                if ui.checkbox(&mut on, g.name()).changed() {
                    if on {
                        next_groups.push(g);
                    } else {
                        next_groups.retain(|x| *x != g);
                    }
                }
            }
        });
        let scales_now = bank
            .as_ref()
            .map_or(crate::features::DEFAULT_SCALES_MM.to_vec(), |b| {
                b.scales_mm.clone()
            })
            .iter()
            .map(|s| s.to_string())
            .collect::<Vec<_>>()
            .join(",");
        let text = self
            .bank_scales_edit
            .get_or_insert_with(|| scales_now.clone());
        let edit = ui.add(egui::TextEdit::singleline(text).desired_width(160.0));
        let scales_done = edit.lost_focus() && *text != scales_now && !next_groups.is_empty();
        let scales_text = text.clone();
        if !edit.has_focus() {
            self.bank_scales_edit = None;
        }
        if next_groups != groups || scales_done {
            let mut list = paper_list(inputs);
            list.extend(next_groups.iter().map(|g| g.name()));
            self.act(Action::SetInputs {
                material: None,
                inputs: InputsArg::List(list.join(",")),
                scales: (!next_groups.is_empty()).then_some(scales_text),
            });
        }
        for c in costs.iter().rev().take(4) {
            ui.small(format!(
                "{}: classify {:.1} ms{}",
                c.label,
                c.classify_ms,
                c.render_fps
                    .map_or(String::new(), |f| format!(", render {f:.1} fps"))
            ));
        }
        // Model only what the scene requires: the smallest input set within
        // one accuracy point, found off the UI thread (classify::prune).
        self.app.poll_input_suggestion();
        let (running, ready) = match self.app.input_suggestion() {
            Some(s) => (
                s.is_running(),
                matches!(
                    s.state(),
                    crate::app::SuggestionState::Ready(_)
                        | crate::app::SuggestionState::ReadyBank(_)
                ),
            ),
            None => (false, false),
        };
        ui.horizontal_wrapped(|ui| {
            if ui
                .add_enabled(!running, egui::Button::new("Suggest inputs"))
                .on_hover_text("smallest input set within 1 point of held-out accuracy")
                .clicked()
            {
                self.act(Action::SuggestInputs {
                    tolerance: Some(0.01),
                    wait: false,
                });
            }
            if ready && ui.button("Use suggestion").clicked() {
                self.act(Action::ApplySuggestedInputs);
            }
        });
        if let Some(s) = self.app.input_suggestion() {
            ui.small(s.describe());
        }
    }

    pub(super) fn view_panel(&mut self, ui: &mut egui::Ui) {
        ui.heading("Slices");
        let view = self.app.view().clone();
        let mode = view.modes[2];
        ui.horizontal_wrapped(|ui| {
            for (m, label) in [
                (ViewMode::Data, "data"),
                (ViewMode::Classification, "classification"),
                (ViewMode::Overlay, "overlay"),
                (ViewMode::Uncertainty, "uncertainty"),
            ] {
                if ui.selectable_label(mode == m, label).clicked() {
                    self.act(Action::SetViewMode {
                        axis: None,
                        mode: m,
                    });
                }
            }
        });
        let wl = view.window_level;
        let (mut w, mut l) = (wl.window, wl.level);
        let stats = self.app.volume().stats(0);
        let (lo, hi) = (stats.min as f32, stats.max as f32);
        let span = (hi - lo).max(f32::MIN_POSITIVE);
        let mut changed = ui
            .add(egui::Slider::new(&mut w, span * 0.01..=span * 2.0).text("window"))
            .changed();
        changed |= ui
            .add(egui::Slider::new(&mut l, lo..=hi).text("level"))
            .changed();
        if changed {
            self.act(Action::SetWindowLevel {
                window: w,
                level: l,
            });
        }
        let mut alpha = view.overlay_alpha;
        if ui
            .add(egui::Slider::new(&mut alpha, 0.0..=1.0).text("overlay opacity"))
            .changed()
        {
            self.act(Action::SetOverlayAlpha { alpha });
        }
        let mut show = view.show_paint;
        if ui.checkbox(&mut show, "show paint").changed() {
            self.act(Action::ShowPaint { show });
        }
    }

    /// PRE or POST from the measured costs (gpu::path_choice), with the
    /// reason, and a button to switch when the view uses the other one.
    pub(super) fn auto_path_hint(&mut self, ui: &mut egui::Ui) {
        use crate::gpu::path_choice::{choose_path, PathCosts, RenderPath};
        let generation = self
            .app
            .selected()
            .and_then(|m| m.model.as_ref())
            .map(|t| t.generation);
        if let Some(g) = generation {
            let now = Instant::now();
            match self.model_seen {
                Some((seen, at)) if seen != g => {
                    let dt = now.duration_since(at).as_secs_f64();
                    // Smoothed: single intervals jitter with the frame loop.
                    self.model_every_s =
                        Some(self.model_every_s.map_or(dt, |e| 0.7 * e + 0.3 * dt));
                    self.model_seen = Some((g, now));
                }
                None => self.model_seen = Some((g, now)),
                _ => {}
            }
        }
        let training = self.app.status().training.active;
        let (Some(classify_ms), Some(pre_frame_s)) = (self.classify3d_ms, self.frame3d_s[0]) else {
            ui.small("auto PRE/POST: measuring (a PRE frame is needed first)");
            return;
        };
        let (post_bank_bytes, gpu_budget_bytes) = self.view3d.post_memory();
        let choice = choose_path(&PathCosts {
            pre_classify_s: classify_ms / 1e3,
            pre_frame_s,
            post_frame_s: self.frame3d_s[1],
            weights_change_every_s: if training { self.model_every_s } else { None },
            frame_every_s: None,
            post_extra_bytes: post_bank_bytes,
            gpu_budget_bytes: (gpu_budget_bytes > 0).then_some(gpu_budget_bytes),
        });
        let mode = match choice.path {
            RenderPath::Pre => RenderMode::Pre,
            RenderPath::Post => RenderMode::Post,
        };
        ui.horizontal_wrapped(|ui| {
            ui.small(format!("auto: {mode:?} — {}", choice.reason));
            if self.app.view().render_mode != mode && ui.small_button("use").clicked() {
                self.act(Action::SetRenderMode { mode });
            }
        });
    }

    pub(super) fn render_panel(&mut self, ui: &mut egui::Ui) {
        ui.heading("3-D view");
        let view = self.app.view().clone();
        ui.horizontal(|ui| {
            for (m, label) in [(RenderMode::Pre, "PRE"), (RenderMode::Post, "POST")] {
                if ui
                    .selectable_label(view.render_mode == m, label)
                    .on_hover_text(match m {
                        RenderMode::Pre => {
                            "classify the volume once (compute pass), ray cast the certainty"
                        }
                        RenderMode::Post => "classify at every ray sample",
                    })
                    .clicked()
                {
                    self.act(Action::SetRenderMode { mode: m });
                }
            }
            let mut compare = view.compare;
            if ui.checkbox(&mut compare, "compare").changed() {
                self.act(Action::SetCompare { compare });
            }
        });
        let mut show = view.slices_in_3d;
        if ui
            .checkbox(&mut show, "slicer planes in 3-D")
            .on_hover_text(
                "the three slices, windowed like the slicers, drawn where they cut the volume",
            )
            .changed()
        {
            self.act(Action::SetSlicesIn3d { show });
        }
        self.auto_path_hint(ui);
        ui.label("Cutting planes:");
        for axis in Axis::ALL {
            let clip = view.clip[axis.index()];
            let mut next = clip;
            ui.horizontal(|ui| {
                ui.checkbox(&mut next.enabled, axis_name(axis));
                ui.add_enabled(
                    next.enabled,
                    egui::Slider::new(&mut next.position, 0.0..=1.0).show_value(false),
                );
                ui.add_enabled(
                    next.enabled,
                    egui::Checkbox::new(&mut next.keep_above, "above"),
                );
            });
            if next != clip {
                self.act(Action::SetClip { axis, clip: next });
            }
        }
        if let Some(note) = &self.view3d_note {
            ui.colored_label(Color32::from_rgb(255, 170, 90), note);
        }
    }

    pub(super) fn dialogs(&mut self, ctx: &egui::Context) {
        if self.quit_prompt {
            egui::Window::new("Unsaved changes")
                .collapsible(false)
                .resizable(false)
                .anchor(egui::Align2::CENTER_CENTER, Vec2::ZERO)
                .show(ctx, |ui| {
                    let d = self.app.dirty();
                    ui.label(format!(
                        "Unsaved {}{}{}. Quit anyway? (An autosave stays until you quit.)",
                        if d.labels { "paint" } else { "" },
                        if d.labels && d.models { " and " } else { "" },
                        if d.models { "classifiers" } else { "" },
                    ));
                    ui.horizontal(|ui| {
                        if ui.button("Quit without saving").clicked() {
                            if let Err(e) = self.app.finish_autosave() {
                                tracing::warn!("autosave at quit: {e}");
                            }
                            self.app.discard_recovery();
                            self.quit_confirmed = true;
                        }
                        if ui.button("Cancel").clicked() {
                            self.quit_prompt = false;
                        }
                    });
                });
        }
        if !self.recovery.is_empty() {
            let mut restore = None;
            let mut dismiss = false;
            egui::Window::new("Recover unsaved work?")
                .collapsible(false)
                .anchor(egui::Align2::CENTER_CENTER, Vec2::ZERO)
                .show(ctx, |ui| {
                    ui.label("A previous session ended without saving:");
                    for (i, entry) in self.recovery.iter().enumerate() {
                        ui.horizontal(|ui| {
                            ui.label(format!(
                                "{} ({} material{})",
                                entry.volume.display_name(),
                                entry.materials.len(),
                                if entry.materials.len() == 1 { "" } else { "s" }
                            ));
                            if ui.button("Restore").clicked() {
                                restore = Some(i);
                            }
                        });
                    }
                    if ui.button("Discard").clicked() {
                        dismiss = true;
                    }
                });
            if let Some(i) = restore {
                let entry = self.recovery.remove(i);
                let options = self.app.options().clone();
                self.replacing = Some(Job::spawn("restoring the autosave", move |progress| {
                    progress.set_stage("reading the autosave and its volume", 0);
                    entry.restore(options)
                }));
                self.recovery.clear();
            }
            if dismiss {
                for entry in self.recovery.drain(..) {
                    entry.discard();
                }
            }
        }
    }
}
