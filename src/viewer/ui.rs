//! The viewer's egui layout (placeholder until the app core lands).

use std::path::PathBuf;
use std::sync::Arc;

use super::{ViewerError, ViewerOptions};
use crate::gpu::GpuContext;
use crate::volume::phantom::{self, PhantomParams};
use crate::volume::Volume;

/// Per-frame facts from the event loop that the panels show.
pub struct FrameInfo<'a> {
    pub adapter: &'a str,
    pub frame_ms: Option<f64>,
}

pub struct ViewerUi {
    volume: Volume,
    slice: Option<egui::TextureHandle>,
    steps: usize,
}

impl ViewerUi {
    pub fn new(options: &ViewerOptions, _ctx: &Arc<GpuContext>) -> Result<ViewerUi, ViewerError> {
        let ph = phantom::generate(&PhantomParams {
            size: options.phantom_size.max(16),
            ..PhantomParams::default()
        })
        .map_err(|e| ViewerError::App(e.to_string()))?;
        Ok(ViewerUi {
            volume: ph.volume,
            slice: None,
            steps: 0,
        })
    }

    pub fn step_script(&mut self) -> Result<bool, ViewerError> {
        Ok(true)
    }

    pub fn show(&mut self, root: &mut egui::Ui, info: &FrameInfo<'_>) {
        let ctx = root.ctx().clone();
        let [nx, ny, nz] = self.volume.dims();
        let tex = self.slice.get_or_insert_with(|| {
            let z = nz / 2;
            let mut rgba = Vec::with_capacity(nx * ny * 4);
            for y in 0..ny {
                for x in 0..nx {
                    let v = self.volume.data().get_f32(x + nx * (y + ny * z));
                    let g = (v.clamp(0.0, 255.0)) as u8;
                    rgba.extend_from_slice(&[g, g, g, 255]);
                }
            }
            let image = egui::ColorImage::from_rgba_unmultiplied([nx, ny], &rgba);
            ctx.load_texture("slice z", image, egui::TextureOptions::NEAREST)
        });
        egui::Panel::bottom("status").show(root, |ui| {
            ui.label(format!(
                "{} | {:.1} ms",
                info.adapter,
                info.frame_ms.unwrap_or(0.0)
            ));
        });
        egui::CentralPanel::default().show(root, |ui| {
            ui.image((tex.id(), egui::vec2(nx as f32 * 2.0, ny as f32 * 2.0)));
        });
    }

    pub fn quit_confirmed(&self) -> bool {
        false
    }
    pub fn busy(&self) -> bool {
        false
    }
    pub fn needs_redraw(&self) -> bool {
        false
    }
    pub fn request_quit(&mut self) -> bool {
        true
    }
    pub fn file_dropped(&mut self, _path: PathBuf) {}
    pub fn script_steps_done(&self) -> usize {
        self.steps
    }
    pub fn report(&self) -> serde_json::Value {
        serde_json::json!({})
    }
}
