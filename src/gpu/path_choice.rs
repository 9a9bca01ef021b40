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
