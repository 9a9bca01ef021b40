//! Playing a script in the window: the runner's host steps (waits, drags,
//! slice sweeps, background opens, resizes) over frames.

use super::*;

impl ViewerUi {
    /// Advances a scripted drag by the time elapsed; true while it runs.
    pub(super) fn step_drag(&mut self) -> Result<bool, ViewerError> {
        let Some(d) = &mut self.drag else {
            return Ok(false);
        };
        let t = (d.start.elapsed().as_secs_f64() / d.over.as_secs_f64().max(1e-9)).min(1.0);
        let step = match &mut d.motion {
            Motion::Orbit {
                d_azimuth_deg,
                d_elevation_deg,
                applied,
            } => {
                let (az, el) = (*d_azimuth_deg * t as f32, *d_elevation_deg * t as f32);
                let step = Action::Orbit {
                    d_azimuth_deg: az - applied[0],
                    d_elevation_deg: el - applied[1],
                    over_ms: 0,
                };
                *applied = [az, el];
                Some(step)
            }
            Motion::Slice { axis, from, to } => {
                let at = *from as f64 + (*to as f64 - *from as f64) * t;
                let slice = at.round() as usize;
                (slice != self.app.view().slices[axis.index()]).then_some(Action::SetSlice {
                    axis: *axis,
                    slice,
                    over_ms: 0,
                })
            }
        };
        let done = t >= 1.0;
        let kind = d.motion.kind();
        let stats = done.then(|| DragStats {
            kind,
            frames: self.frames_3d - d.frames_at_start,
            partial_frames: self.frames_3d_partial - d.partial_at_start,
            slice_updates: self.slice_rebuilds - d.slice_updates_at_start,
            seconds: d.start.elapsed().as_secs_f64(),
            ended: Instant::now(),
            refine_ms: None,
        });
        if let Some(step) = step {
            self.app
                .apply(step)
                .map_err(|e| ViewerError::App(format!("script {kind}: {e}")))?;
        }
        if let Some(s) = stats {
            self.drag = None;
            self.drags.push(s);
        }
        Ok(!done)
    }

    /// Runs due script steps; true once the script is done (or absent).
    pub fn step_script(&mut self) -> Result<bool, ViewerError> {
        if self.step_drag()? {
            return Ok(false);
        }
        if let Some((size, deadline)) = self.resize_wait {
            if size != self.window_logical && Instant::now() < deadline {
                return Ok(false);
            }
            if size != self.window_logical {
                tracing::warn!(
                    "the window did not take the size {size:?} (it is {:?})",
                    self.window_logical
                );
            }
            self.resize_wait = None;
        }
        if let Some(until) = self.script_wait_until {
            if Instant::now() < until {
                return Ok(false);
            }
            self.script_wait_until = None;
        }
        // A script's open/session step runs as the UI's does: in the
        // background, the script waiting for it.
        if self.opening.is_some() || self.replacing.is_some() {
            return Ok(false);
        }
        let Some(runner) = &mut self.script else {
            return Ok(true);
        };
        // One step per frame, so every step is drawn; the steps a window
        // plays over frames come back to it (app::script).
        let played = runner
            .play_next(&mut self.app, true)
            .map_err(|e| ViewerError::App(e.to_string()))?;
        match played {
            None => return Ok(true),
            Some(Played::Applied { action, .. }) => {
                if matches!(action, Action::Paint { .. }) {
                    self.start_latency();
                }
            }
            // The viewer takes the final screenshot (--screenshot).
            Some(Played::Host(HostStep::Screenshot)) => {}
            Some(Played::Host(HostStep::Wait { ms })) => {
                self.script_wait_until = Some(Instant::now() + Duration::from_millis(ms));
            }
            Some(Played::Host(HostStep::Drag {
                d_azimuth_deg,
                d_elevation_deg,
                over_ms,
            })) => {
                self.drag = Some(ScriptedDrag {
                    start: Instant::now(),
                    over: Duration::from_millis(over_ms),
                    motion: Motion::Orbit {
                        d_azimuth_deg,
                        d_elevation_deg,
                        applied: [0.0, 0.0],
                    },
                    frames_at_start: self.frames_3d,
                    partial_at_start: self.frames_3d_partial,
                    slice_updates_at_start: self.slice_rebuilds,
                });
            }
            Some(Played::Host(HostStep::SliceSweep { axis, to, over_ms })) => {
                self.drag = Some(ScriptedDrag {
                    start: Instant::now(),
                    over: Duration::from_millis(over_ms),
                    motion: Motion::Slice {
                        axis,
                        from: self.app.view().slices[axis.index()],
                        to,
                    },
                    frames_at_start: self.frames_3d,
                    partial_at_start: self.frames_3d_partial,
                    slice_updates_at_start: self.slice_rebuilds,
                });
            }
            Some(Played::Host(HostStep::OpenVolume { path })) => self.start_open(path),
            Some(Played::Host(HostStep::LoadSession { path })) => self.start_load_session(path),
            Some(Played::Host(HostStep::Resize { width, height })) => {
                self.resize_request = Some([width, height]);
                self.resize_wait = Some(([width, height], Instant::now() + RESIZE_TIMEOUT));
            }
        }
        Ok(false)
    }

    /// A window size (logical pixels) a script asked for, once.
    pub fn take_resize_request(&mut self) -> Option<[u32; 2]> {
        self.resize_request.take()
    }

    pub fn script_steps_done(&self) -> usize {
        self.script.as_ref().map_or(0, ScriptRunner::steps_done)
    }
}
