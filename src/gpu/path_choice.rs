//! The "auto" choice between preclassified (PRE) and postclassified (POST)
//! rendering from measured costs, with the reason in words for the viewer.
//!
//! PRE pays one whole-volume classification (plus the empty-space grid)
//! whenever the weights change, then renders cheap frames from the certainty
//! image. POST classifies every ray sample of every frame, so a weight change
//! costs nothing extra but every frame is dearer. Hence: POST while the
//! weights change faster than a PRE pass takes (PRE would always show
//! out-of-date weights) or while its per-update cost is lower; PRE for a
//! still view, where one pass serves every later frame.

use serde::Serialize;

#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum RenderPath {
    Pre,
    Post,
}

/// Measured costs in seconds and how the scene is changing.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct PathCosts {
    /// One PRE classification pass of the whole volume, skipping grid
    /// included.
    pub pre_classify_s: f64,
    /// One PRE frame.
    pub pre_frame_s: f64,
    /// One POST frame; None when POST cannot render the model (an SVM).
    pub post_frame_s: Option<f64>,
    /// Seconds between weight changes while training runs; None when the
    /// weights are still.
    pub weights_change_every_s: Option<f64>,
    /// Seconds between the frames the view asks for (camera moving); None
    /// for a still camera (one frame per weight change).
    pub frame_every_s: Option<f64>,
    /// GPU memory POST needs beyond PRE's (a bank model's feature images,
    /// kept for every frame; PRE frees them after its classify pass).
    pub post_extra_bytes: u64,
    /// What the device can hold (its largest device-local heap); None:
    /// unknown, not weighed.
    pub gpu_budget_bytes: Option<u64>,
}

#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct PathChoice {
    pub path: RenderPath,
    /// Why, with the numbers, for the viewer's status line.
    pub reason: String,
    /// Seconds of work per weight update (or per frame for still weights)
    /// on each path, as compared.
    pub pre_cost_s: f64,
    pub post_cost_s: Option<f64>,
}

fn ms(s: f64) -> String {
    format!("{:.0} ms", s * 1e3)
}

fn valid(s: f64) -> bool {
    s.is_finite() && s >= 0.0
}

/// Chooses PRE or POST from `costs` (see the module doc).
pub fn choose_path(costs: &PathCosts) -> PathChoice {
    let pre = |reason: String, pre_cost_s: f64, post_cost_s: Option<f64>| PathChoice {
        path: RenderPath::Pre,
        reason,
        pre_cost_s,
        post_cost_s,
    };
    if !(valid(costs.pre_classify_s) && valid(costs.pre_frame_s)) {
        return pre(
            "PRE: costs not measured yet (PRE is the default)".into(),
            f64::NAN,
            None,
        );
    }
    if let Some(budget) = costs.gpu_budget_bytes {
        if costs.post_extra_bytes > budget {
            let mib = |b: u64| b as f64 / (1024.0 * 1024.0);
            return pre(
                format!(
                    "PRE: POST would keep {:.0} MiB of feature-bank images, more than the device's {:.0} MiB",
                    mib(costs.post_extra_bytes),
                    mib(budget)
                ),
                costs.pre_frame_s,
                None,
            );
        }
    }
    let Some(post_frame) = costs.post_frame_s.filter(|&s| valid(s)) else {
        return pre(
            "PRE: POST cannot evaluate this model per ray sample (only MLPs)".into(),
            costs.pre_frame_s,
            None,
        );
    };
    let update = costs
        .weights_change_every_s
        .filter(|&s| valid(s) && s > 0.0);
    let Some(update_s) = update else {
        // Still weights: the classification is paid once and amortised.
        return if costs.pre_frame_s <= post_frame {
            pre(
                format!(
                    "PRE: still view — one classify pass ({}) serves every frame, PRE frame {} vs POST {}",
                    ms(costs.pre_classify_s),
                    ms(costs.pre_frame_s),
                    ms(post_frame)
                ),
                costs.pre_frame_s,
                Some(post_frame),
            )
        } else {
            PathChoice {
                path: RenderPath::Post,
                reason: format!(
                    "POST: its frames are cheaper ({} vs PRE {}) even with the classification paid",
                    ms(post_frame),
                    ms(costs.pre_frame_s)
                ),
                pre_cost_s: costs.pre_frame_s,
                post_cost_s: Some(post_frame),
            }
        };
    };
    // Frames shown per weight update: a moving camera asks for several.
    let frames = costs
        .frame_every_s
        .filter(|&s| valid(s) && s > 0.0)
        .map_or(1.0, |f| (update_s / f).max(1.0));
    let pre_cost = costs.pre_classify_s + frames * costs.pre_frame_s;
    let post_cost = frames * post_frame;
    if costs.pre_classify_s >= update_s {
        return PathChoice {
            path: RenderPath::Post,
            reason: format!(
                "POST: weights change every {}, faster than a PRE classify pass takes ({}); PRE would always show old weights",
                ms(update_s),
                ms(costs.pre_classify_s)
            ),
            pre_cost_s: pre_cost,
            post_cost_s: Some(post_cost),
        };
    }
    if post_cost < pre_cost {
        PathChoice {
            path: RenderPath::Post,
            reason: format!(
                "POST: per weight update {} ({frames:.0} frame(s)) vs PRE {} (classify {} + frames)",
                ms(post_cost),
                ms(pre_cost),
                ms(costs.pre_classify_s)
            ),
            pre_cost_s: pre_cost,
            post_cost_s: Some(post_cost),
        }
    } else {
        pre(
            format!(
                "PRE: per weight update {} (classify {} + {frames:.0} frame(s)) vs POST {}",
                ms(pre_cost),
                ms(costs.pre_classify_s),
                ms(post_cost)
            ),
            pre_cost,
            Some(post_cost),
        )
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn costs() -> PathCosts {
        PathCosts {
            pre_classify_s: 0.5,
            pre_frame_s: 0.05,
            post_frame_s: Some(0.2),
            weights_change_every_s: None,
            frame_every_s: None,
            post_extra_bytes: 0,
            gpu_budget_bytes: Some(2 << 30),
        }
    }

    #[test]
    fn post_past_the_device_memory_chooses_pre_and_says_so() {
        // POST would be chosen on time (weights change every 100 ms) ...
        let fast = PathCosts {
            weights_change_every_s: Some(0.1),
            post_extra_bytes: 1 << 30,
            ..costs()
        };
        assert_eq!(choose_path(&fast).path, RenderPath::Post);
        // ... but its bank images do not fit.
        let c = choose_path(&PathCosts {
            post_extra_bytes: 3 << 30,
            ..fast
        });
        assert_eq!(c.path, RenderPath::Pre);
        assert!(
            c.reason.contains("3072 MiB") && c.reason.contains("2048 MiB"),
            "{}",
            c.reason
        );
    }

    #[test]
    fn still_view_prefers_pre_when_its_frames_are_cheaper() {
        let c = choose_path(&costs());
        assert_eq!(c.path, RenderPath::Pre);
        assert!(c.reason.contains("still view"), "{}", c.reason);
        // POST frames cheaper than PRE frames (e.g. a tiny volume): POST.
        let c = choose_path(&PathCosts {
            post_frame_s: Some(0.01),
            ..costs()
        });
        assert_eq!(c.path, RenderPath::Post);
    }

    #[test]
    fn weights_changing_faster_than_a_pre_pass_choose_post() {
        let c = choose_path(&PathCosts {
            weights_change_every_s: Some(0.1),
            ..costs()
        });
        assert_eq!(c.path, RenderPath::Post);
        assert!(
            c.reason.contains("faster than a PRE classify pass"),
            "{}",
            c.reason
        );
        assert!(c.reason.contains("100 ms") && c.reason.contains("500 ms"));
    }

    #[test]
    fn slow_training_compares_the_cost_per_update() {
        // Update every 2 s, still camera: PRE 0.5 + 0.05 vs POST 0.2 → POST.
        let c = choose_path(&PathCosts {
            weights_change_every_s: Some(2.0),
            ..costs()
        });
        assert_eq!(c.path, RenderPath::Post);
        assert!((c.pre_cost_s - 0.55).abs() < 1e-12);
        assert_eq!(c.post_cost_s, Some(0.2));
        // Orbiting at 10 fps: 20 frames per update; PRE 0.5 + 20·0.05 = 1.5
        // vs POST 20·0.2 = 4 → PRE.
        let c = choose_path(&PathCosts {
            weights_change_every_s: Some(2.0),
            frame_every_s: Some(0.1),
            ..costs()
        });
        assert_eq!(c.path, RenderPath::Pre);
        assert!((c.pre_cost_s - 1.5).abs() < 1e-9);
        assert!((c.post_cost_s.expect("post") - 4.0).abs() < 1e-9);
    }

    #[test]
    fn svm_models_and_unmeasured_costs_fall_back_to_pre() {
        let c = choose_path(&PathCosts {
            post_frame_s: None,
            weights_change_every_s: Some(0.01),
            ..costs()
        });
        assert_eq!(c.path, RenderPath::Pre);
        assert!(c.reason.contains("only MLPs"));
        for bad in [f64::NAN, -1.0, f64::INFINITY] {
            let c = choose_path(&PathCosts {
                pre_classify_s: bad,
                ..costs()
            });
            assert_eq!(c.path, RenderPath::Pre);
            assert!(c.reason.contains("not measured"));
        }
        // A non-finite POST cost counts as unavailable, a zero update
        // interval as still weights.
        let c = choose_path(&PathCosts {
            post_frame_s: Some(f64::NAN),
            ..costs()
        });
        assert_eq!(c.path, RenderPath::Pre);
        let c = choose_path(&PathCosts {
            weights_change_every_s: Some(0.0),
            ..costs()
        });
        assert!(c.reason.contains("still view"));
    }
}
