//! The `--report` JSON and the latency/frame bookkeeping behind it.

use super::*;

impl ViewerUi {
    pub fn report(&self) -> serde_json::Value {
        let status = self.app.status();
        serde_json::json!({
            "painted_voxels": self.app.labels().painted_count(),
            "painted_in": status.painted_in,
            "painted_out": status.painted_out,
            "trained": self.app.selected().is_some_and(|m| m.model.is_some()),
            "training_samples": status.training.samples,
            "training_error": status.training.error,
            // Epochs (MLP) or SMO iterations (SVM) and the seconds they took.
            "training_iterations": status.training.iterations_total,
            "training_seconds": status.training.train_seconds,
            "classified_slice_hash_first": self.classified_hashes.first(),
            "classified_slice_hash_last": self.classified_hashes.last(),
            "colour_bar_px": self.colour_bar_px,
            "colour_low_rgb": CERTAINTY_LOW_RGB,
            "colour_high_rgb": CERTAINTY_HIGH_RGB,
            "frames_3d": self.frames_3d,
            "render_ms": self.render_ms,
            "classify3d_ms": self.classify3d_ms,
            "last_classify_ms": status.last_classify_ms,
            "stroke_latencies": self.latencies,
            "followed_models": self.app.following().map(|f| f.received),
            "volume_dims": self.app.volume().dims(),
            "slice_rebuilds": self.slice_rebuilds,
            "slice_rebuild_ms": self.slice_rebuild_ms,
            // Progressive 3-D: the last scripted drag's frames per second
            // delivered, ms from its end to the full-quality frame; frames
            // per level; each drag's figures in `drags`.
            "view3d": {
                "budget_ms": self.progressive.budget_ms,
                "interactive_fps": self.drags.last().map(DragStats::fps),
                "drag_frames": self.drags.last().map(|s| s.frames),
                "complete_fps": self.drags.last().map(DragStats::complete_fps),
                "partial_frames": self.drags.last().map(|s| s.partial_frames),
                "drag_kind": self.drags.last().map(|s| s.kind),
                "drag_slice_fps": self.drags.last().map(DragStats::slice_fps),
                "refine_ms": self.drags.last().and_then(|s| s.refine_ms),
                // The newest frame lacked a mode asked for (POST building).
                "last_partial": self.last_partial_3d,
                "drags": self.drags.iter().map(DragStats::to_json).collect::<Vec<_>>(),
                "levels": self.levels_used,
            },
            "errors": self.errors,
        })
    }

    /// Remembers each new classified Z slice (the report shows whether
    /// scripted strokes changed it).
    pub(super) fn record_classified_hash(&mut self) {
        if let Some(c) = self.app.classified_slice(Axis::Z) {
            let bits: Vec<u32> = c.certainty.iter().map(|v| v.to_bits()).collect();
            let h = hash_of((c.slice, bits));
            if self.classified_hashes.last() != Some(&h) {
                self.classified_hashes.push(h);
            }
        }
    }

    pub(super) fn track_latency(&mut self) {
        let Some(p) = self.pending_latency.as_mut() else {
            return;
        };
        let elapsed = p.released.elapsed().as_secs_f64() * 1e3;
        let trained_gen = self.app.status().training.paint_generation;
        if p.latency.to_trained_slice_ms.is_none()
            && trained_gen >= p.paint_generation
            && self.app.classified_slice(Axis::Z).is_some()
        {
            p.latency.to_trained_slice_ms = Some(elapsed);
            p.trained_at = Some(Instant::now());
        }
        let done = p.latency.to_trained_slice_ms.is_some() && p.latency.to_3d_ms.is_some();
        if done || elapsed > 10_000.0 {
            self.latencies.push(p.latency);
            self.pending_latency = None;
        }
    }

    /// Starts timing a stroke that was just applied.
    pub(super) fn start_latency(&mut self) {
        // A stroke before the previous one showed everywhere: keep what
        // was measured of it.
        if let Some(p) = self.pending_latency.take() {
            self.latencies.push(p.latency);
        }
        self.pending_latency = Some(PendingLatency {
            released: Instant::now(),
            trained_at: None,
            paint_generation: self.app.paint_generation(),
            latency: StrokeLatency {
                to_slice_ms: None,
                to_trained_slice_ms: None,
                to_3d_ms: None,
            },
        });
    }
}
