//! Progressive rendering: while the view changes (camera, slicers, cutting
//! planes, materials, weights), frames are drawn at a reduced level — fewer
//! pixels (image sample distance 2–4, upscaled when shown) and a longer ray
//! step (the ray caster corrects opacity for the step) — chosen from
//! measured frame times so that a frame budget is met; once the view is
//! still, one full-quality frame follows. VTK, ParaView and Slicer do the
//! same ("interactive" vs "still" update rates).
//!
//! [`LevelChooser`] holds the policy and the measurements and is pure (no
//! GPU): the viewer feeds it the view's identity and each frame's time,
//! `volpaint render --budget-ms` asks it once for a level from a measured
//! full frame. [`upscale`] turns a reduced frame back into the full size.

use std::time::{Duration, Instant};

use super::raycast::{Frame, RenderSettings};

/// One quality level: 0 is full quality.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Level {
    pub index: usize,
    /// Image sample distance: one ray per `sample_distance`² pixels.
    pub sample_distance: u32,
    /// Ray step multiplier.
    pub step_factor: f32,
}

/// The levels, cheapest last: full; ½ resolution; ⅓ and ¼ resolution with
/// twice the step. Both reduced steps are the same factor so that they
/// share one ray-casting pipeline (the step's opacity correction is a
/// specialization constant; a POST pipeline takes seconds to build on
/// lavapipe, on the caster's builder thread while the viewer drags).
pub const LEVELS: [Level; 4] = [
    Level {
        index: 0,
        sample_distance: 1,
        step_factor: 1.0,
    },
    Level {
        index: 1,
        sample_distance: 2,
        step_factor: 1.0,
    },
    Level {
        index: 2,
        sample_distance: 3,
        step_factor: 2.0,
    },
    Level {
        index: 3,
        sample_distance: 4,
        step_factor: 2.0,
    },
];

/// Default frame budget while interacting (15 fps).
pub const DEFAULT_BUDGET_MS: f64 = 66.0;

/// How long the view must stay unchanged before the full-quality frame.
pub const STILL_AFTER: Duration = Duration::from_millis(150);

impl Level {
    /// Relative cost against full quality: rays × samples per ray.
    pub fn relative_cost(&self) -> f64 {
        let d = f64::from(self.sample_distance);
        1.0 / (d * d * f64::from(self.step_factor))
    }

    /// `full` at this level: the frame size divided by the sample distance
    /// (at least 8 pixels a side), the step lengthened.
    pub fn apply(&self, full: &RenderSettings) -> RenderSettings {
        let shrink = |px: u32| (px / self.sample_distance).max(8.min(px));
        RenderSettings {
            width: shrink(full.width),
            height: shrink(full.height),
            step_voxels: full.step_voxels * self.step_factor,
            ..full.clone()
        }
    }

    /// For the status bar: "full", "½ res", "⅓ res · 2× step", ...
    pub fn label(&self) -> String {
        let res = match self.sample_distance {
            1 => return "full".into(),
            2 => "½ res".to_string(),
            3 => "⅓ res".to_string(),
            4 => "¼ res".to_string(),
            d => format!("1/{d} res"),
        };
        if self.step_factor == 1.0 {
            res
        } else {
            format!("{res} · {}× step", self.step_factor)
        }
    }
}

/// Frame times per level, and a prediction for levels not yet measured:
/// `t = fixed + per_cost · relative_cost` through the two most recently
/// measured levels (set-up and read-back do not shrink with the level), or
/// proportional to the cost from one.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct CostModel {
    /// Latest frame ms per level, and which levels were measured last.
    ms: [Option<f64>; LEVELS.len()],
    recent: Vec<usize>,
}

impl CostModel {
    pub fn record(&mut self, level: Level, frame_ms: f64) {
        if !(frame_ms.is_finite() && frame_ms > 0.0) {
            return;
        }
        self.ms[level.index] = Some(frame_ms);
        self.recent.retain(|&i| i != level.index);
        self.recent.push(level.index);
    }

    /// Predicted ms of a frame at `level` (None before any measurement).
    pub fn predict(&self, level: Level) -> Option<f64> {
        if let Some(ms) = self.ms[level.index] {
            return Some(ms);
        }
        let point = |i: usize| (LEVELS[i].relative_cost(), self.ms[i].unwrap_or(0.0));
        let c = level.relative_cost();
        match self.recent.as_slice() {
            [] => None,
            [.., i] if self.recent.len() == 1 => {
                let (ci, ti) = point(*i);
                Some(ti * c / ci)
            }
            [.., i, j] => {
                let ((ci, ti), (cj, tj)) = (point(*i), point(*j));
                let per_cost = ((tj - ti) / (cj - ci)).max(0.0);
                let fixed = (ti - per_cost * ci).max(0.0);
                Some(fixed + per_cost * c)
            }
            _ => None,
        }
    }

    /// The best level whose predicted time meets `budget_ms`; the cheapest
    /// when none does, full quality before any measurement.
    pub fn best_within(&self, budget_ms: f64) -> Level {
        if self.recent.is_empty() {
            return LEVELS[0];
        }
        LEVELS
            .iter()
            .copied()
            .find(|&l| self.predict(l).is_some_and(|t| t <= budget_ms))
            .unwrap_or(LEVELS[LEVELS.len() - 1])
    }
}

/// Picks each frame's level from the view's changes and measured times.
#[derive(Debug, Clone)]
pub struct LevelChooser {
    pub budget_ms: f64,
    /// Identity of the view as last seen (not including the level).
    view: Option<String>,
    changed_at: Option<Instant>,
    costs: CostModel,
    /// The last frame delivered was reduced: a full-quality one is owed.
    owed: bool,
}

impl LevelChooser {
    pub fn new(budget_ms: f64) -> LevelChooser {
        LevelChooser {
            budget_ms,
            view: None,
            changed_at: None,
            costs: CostModel::default(),
            owed: false,
        }
    }

    /// The level of the next frame of `view` at `now`: reduced while the
    /// view changed within [`STILL_AFTER`] (and a full frame would miss the
    /// budget), full once it is still.
    pub fn level(&mut self, view: &str, now: Instant) -> Level {
        if self.view.as_deref() != Some(view) {
            // The first view shown is not an interaction.
            if self.view.is_some() {
                self.changed_at = Some(now);
            }
            self.view = Some(view.to_owned());
        }
        let interacting = self
            .changed_at
            .is_some_and(|t| now.duration_since(t) < STILL_AFTER);
        if interacting {
            self.costs.best_within(self.budget_ms)
        } else {
            LEVELS[0]
        }
    }

    /// Whether the last frame delivered was reduced, so a full-quality
    /// one is owed (the viewer keeps repainting until it is delivered).
    pub fn refine_pending(&self) -> bool {
        self.owed
    }

    /// Records a delivered frame: its level and its render time.
    pub fn record(&mut self, level: Level, frame_ms: f64) {
        self.costs.record(level, frame_ms);
        self.owed = level.index != 0;
    }
}

/// `frame` scaled to `width` × `height` (bilinear, premultiplied RGBA8):
/// a reduced level's frame at the full frame's size, e.g. to compare them.
pub fn upscale(frame: &Frame, width: u32, height: u32) -> Frame {
    let (sw, sh) = (frame.width.max(1) as usize, frame.height.max(1) as usize);
    let (dw, dh) = (width as usize, height as usize);
    let mut rgba = vec![0u8; dw * dh * 4];
    let texel = |x: usize, y: usize, c: usize| f32::from(frame.rgba[(y * sw + x) * 4 + c]);
    for y in 0..dh {
        // Pixel centres: dst (y + ½) maps to src (y + ½)·sh/dh − ½.
        let fy = ((y as f32 + 0.5) * sh as f32 / dh as f32 - 0.5).clamp(0.0, (sh - 1) as f32);
        let (y0, ty) = (fy.floor() as usize, fy.fract());
        let y1 = (y0 + 1).min(sh - 1);
        for x in 0..dw {
            let fx = ((x as f32 + 0.5) * sw as f32 / dw as f32 - 0.5).clamp(0.0, (sw - 1) as f32);
            let (x0, tx) = (fx.floor() as usize, fx.fract());
            let x1 = (x0 + 1).min(sw - 1);
            for c in 0..4 {
                let top = texel(x0, y0, c) * (1.0 - tx) + texel(x1, y0, c) * tx;
                let bottom = texel(x0, y1, c) * (1.0 - tx) + texel(x1, y1, c) * tx;
                rgba[(y * dw + x) * 4 + c] = (top * (1.0 - ty) + bottom * ty).round() as u8;
            }
        }
    }
    Frame {
        width,
        height,
        rgba,
        ..frame.clone()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_budget_picks_the_best_level_that_fits() {
        let mut m = CostModel::default();
        assert_eq!(m.best_within(66.0).index, 0, "nothing measured");
        // One full frame of 400 ms: proportional, ½ res 100, ⅓·2× 22 ms.
        m.record(LEVELS[0], 400.0);
        assert_eq!(m.best_within(66.0).index, 2);
        assert_eq!(m.best_within(1000.0).index, 0);
        assert_eq!(m.best_within(1.0).index, 3, "nothing fits: the cheapest");
        // A ¼-res 2×-step frame (cost 1/32) of 40 ms: the line through
        // both, 28.4 ms fixed + 371.6 ms per full cost, so ½ res is
        // predicted 121 ms and ⅓·2× (cost 1/18) 49 ms.
        m.record(LEVELS[3], 40.0);
        let per = 360.0 / (1.0 - 1.0 / 32.0);
        let fixed = 400.0 - per;
        assert!((m.predict(LEVELS[1]).unwrap() - (fixed + per / 4.0)).abs() < 1e-9);
        assert_eq!(m.best_within(66.0).index, 2);
        assert_eq!(m.best_within(45.0).index, 3);
    }

    #[test]
    fn interaction_reduces_and_stillness_refines() {
        let mut c = LevelChooser::new(66.0);
        let t0 = Instant::now();
        // The first view: full quality (nothing measured, no interaction).
        assert_eq!(c.level("a", t0).index, 0);
        c.record(LEVELS[0], 400.0);
        assert!(!c.refine_pending());
        // The view changes: reduced to meet the budget (400 ms full → ⅓).
        let t1 = t0 + Duration::from_millis(500);
        let l = c.level("b", t1);
        assert_eq!(l.index, 2);
        c.record(l, 30.0);
        assert!(c.refine_pending());
        // Still the same view, soon after: still reduced ...
        assert_eq!(c.level("b", t1 + Duration::from_millis(50)).index, 2);
        // ... and once still, full quality, then nothing owed.
        let t2 = t1 + STILL_AFTER + Duration::from_millis(1);
        assert_eq!(c.level("b", t2).index, 0);
        c.record(LEVELS[0], 400.0);
        assert!(!c.refine_pending());
        // A cheap view never reduces.
        let mut cheap = LevelChooser::new(66.0);
        cheap.level("a", t0);
        cheap.record(LEVELS[0], 10.0);
        assert_eq!(cheap.level("b", t1).index, 0);
    }

    #[test]
    fn levels_shrink_the_frame_and_lengthen_the_step() {
        let full = RenderSettings {
            width: 640,
            height: 401,
            ..RenderSettings::default()
        };
        let s = LEVELS[3].apply(&full);
        assert_eq!((s.width, s.height), (160, 100));
        assert_eq!(s.step_voxels, full.step_voxels * 2.0);
        assert_eq!(LEVELS[0].apply(&full), full);
        assert_eq!(LEVELS[1].label(), "½ res");
        assert_eq!(LEVELS[3].label(), "¼ res · 2× step");
    }

    #[test]
    fn upscaling_keeps_flat_images_flat_and_sizes_right() {
        let frame = Frame {
            width: 3,
            height: 2,
            rgba: [10u8, 20, 30, 255].repeat(6),
            gpu_s: None,
            wall_s: 0.0,
            weights: None,
            post_fetch: None,
        };
        let up = upscale(&frame, 7, 5);
        assert_eq!((up.width, up.height, up.rgba.len()), (7, 5, 7 * 5 * 4));
        assert!(up.rgba.chunks_exact(4).all(|p| p == [10, 20, 30, 255]));
    }
}
