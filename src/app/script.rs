//! Scripts: lists of [`Action`]s (`volpaint view --script steps.json`, the
//! tests), and the one runner that plays them, headless or in the viewer.
//!
//! Headless, every step goes through [`AppState::apply`]. The viewer plays
//! the same runner in hosted mode: the steps a window plays over several
//! frames (a `wait` during which frames keep coming, a continuous orbit, a
//! background open, a window resize, the final screenshot) come back as
//! [`HostStep`]s, validated by the core first; everything else is applied
//! exactly as headless. So `view --script` and the tests run one code path.

use std::path::{Path, PathBuf};

use serde::{Deserialize, Serialize};
use thiserror::Error;

use super::action::{Action, Outcome};
use super::{AppError, AppState};
use crate::paint::Axis;

/// A list of actions, e.g. the viewer's `--script steps.json`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Script {
    pub steps: Vec<Action>,
}

#[derive(Debug, Error)]
pub enum ScriptError {
    #[error("{path}: {source}")]
    Io {
        path: PathBuf,
        #[source]
        source: std::io::Error,
    },
    #[error("script is not valid JSON (line {line}, column {column}): {reason}")]
    Json {
        line: usize,
        column: usize,
        reason: String,
    },
    #[error("script must be a JSON array of actions or an object {{\"steps\": [...]}}")]
    Shape,
    #[error("script step {step}{}: {reason}", .action.as_ref().map(|a| format!(" ('{a}')")).unwrap_or_default())]
    Step {
        /// 1-based.
        step: usize,
        action: Option<String>,
        reason: String,
    },
    #[error("script step {step} ('{action}') failed: {source}")]
    Failed {
        step: usize,
        action: String,
        #[source]
        source: AppError,
    },
}

impl Script {
    /// Parses a script: a JSON array of actions, or `{"steps": [...]}`.
    /// Errors name the step (1-based) and the field.
    pub fn from_json(text: &str) -> std::result::Result<Script, ScriptError> {
        let value: serde_json::Value =
            serde_json::from_str(text).map_err(|e| ScriptError::Json {
                line: e.line(),
                column: e.column(),
                reason: e.to_string(),
            })?;
        let items = match value {
            serde_json::Value::Array(items) => items,
            serde_json::Value::Object(mut o) => match o.remove("steps") {
                Some(serde_json::Value::Array(items)) if o.is_empty() => items,
                _ => return Err(ScriptError::Shape),
            },
            _ => return Err(ScriptError::Shape),
        };
        let steps = items
            .into_iter()
            .enumerate()
            .map(|(i, item)| {
                let action = item
                    .get("action")
                    .and_then(|a| a.as_str())
                    .map(String::from);
                serde_json::from_value::<Action>(item).map_err(|e| ScriptError::Step {
                    step: i + 1,
                    action,
                    reason: e.to_string(),
                })
            })
            .collect::<std::result::Result<_, _>>()?;
        Ok(Script { steps })
    }

    pub fn load(path: &Path) -> std::result::Result<Script, ScriptError> {
        let text = std::fs::read_to_string(path).map_err(|source| ScriptError::Io {
            path: path.to_path_buf(),
            source,
        })?;
        Script::from_json(&text)
    }

    pub fn to_json(&self) -> String {
        serde_json::to_string_pretty(&self.steps).unwrap_or_else(|_| "[]".into())
    }

    /// Applies every step in order through the core (a `wait` sleeps, an
    /// `open_volume` opens at once); stops at the first failure.
    pub fn run(&self, app: &mut AppState) -> std::result::Result<Vec<Outcome>, ScriptError> {
        let mut runner = ScriptRunner::new(self.clone());
        let mut outcomes = Vec::with_capacity(self.steps.len());
        while let Some(played) = runner.play_next(app, false)? {
            match played {
                Played::Applied { outcome, .. } => outcomes.push(outcome),
                Played::Host(_) => unreachable!("an unhosted runner applies every step"),
            }
        }
        Ok(outcomes)
    }
}

/// What playing one step did.
#[derive(Debug)]
pub enum Played {
    /// Applied through [`AppState::apply`].
    Applied { action: Action, outcome: Outcome },
    /// For the host to play (hosted runners only).
    Host(HostStep),
}

/// The steps a window host plays itself, over frames.
#[derive(Debug, Clone, PartialEq)]
pub enum HostStep {
    /// The viewer takes its screenshot when the script ends (`--screenshot`).
    Screenshot,
    /// Keep drawing for `ms` (the trainer and the 3-D worker run on).
    Wait {
        ms: u64,
    },
    /// A continuous orbit spread over `over_ms`.
    Drag {
        d_azimuth_deg: f32,
        d_elevation_deg: f32,
        over_ms: u64,
    },
    /// A slice sweep from the current slice to `to`, spread over `over_ms`.
    SliceSweep {
        axis: Axis,
        to: usize,
        over_ms: u64,
    },
    /// Open in the background, the script waiting for it.
    OpenVolume {
        path: PathBuf,
    },
    LoadSession {
        path: PathBuf,
    },
    /// Request this window size (logical pixels; checked by the core).
    Resize {
        width: u32,
        height: u32,
    },
}

impl HostStep {
    /// The host's version of `action`, if it has one.
    fn of(action: &Action) -> Option<HostStep> {
        Some(match action {
            Action::Screenshot { .. } => HostStep::Screenshot,
            Action::Wait { ms } => HostStep::Wait { ms: *ms },
            Action::Orbit {
                d_azimuth_deg,
                d_elevation_deg,
                over_ms,
            } if *over_ms > 0 => HostStep::Drag {
                d_azimuth_deg: *d_azimuth_deg,
                d_elevation_deg: *d_elevation_deg,
                over_ms: *over_ms,
            },
            Action::SetSlice {
                axis,
                slice,
                over_ms,
            } if *over_ms > 0 => HostStep::SliceSweep {
                axis: *axis,
                to: *slice,
                over_ms: *over_ms,
            },
            Action::OpenVolume { path } => HostStep::OpenVolume { path: path.clone() },
            Action::LoadSession { path } => HostStep::LoadSession { path: path.clone() },
            Action::Resize { width, height } => HostStep::Resize {
                width: *width,
                height: *height,
            },
            _ => return None,
        })
    }

    /// Whether the core must check the step before the host plays it (its
    /// apply has no effect beyond the check).
    fn checked_by_core(&self) -> bool {
        matches!(self, HostStep::Resize { .. })
    }
}

/// Plays a [`Script`] one step at a time.
#[derive(Debug, Clone)]
pub struct ScriptRunner {
    steps: Vec<Action>,
    next: usize,
}

impl ScriptRunner {
    pub fn new(script: Script) -> Self {
        ScriptRunner {
            steps: script.steps,
            next: 0,
        }
    }

    /// Steps started so far (the 1-based number of the last one).
    pub fn steps_done(&self) -> usize {
        self.next
    }

    pub fn is_done(&self) -> bool {
        self.next >= self.steps.len()
    }

    /// Plays the next step, `None` once all are played. `hosted`: return
    /// the host's steps ([`HostStep`]) instead of applying them. Errors name
    /// the step (1-based) and its action.
    pub fn play_next(
        &mut self,
        app: &mut AppState,
        hosted: bool,
    ) -> std::result::Result<Option<Played>, ScriptError> {
        let Some(action) = self.steps.get(self.next).cloned() else {
            return Ok(None);
        };
        self.next += 1;
        let failed = |source| ScriptError::Failed {
            step: self.next,
            action: action.name(),
            source,
        };
        if hosted {
            if let Some(host) = HostStep::of(&action) {
                if host.checked_by_core() {
                    app.apply(action.clone()).map_err(failed)?;
                }
                // The sweep's end must exist; the host moves there itself.
                if let HostStep::SliceSweep { axis, to, .. } = host {
                    let size = app.volume().dims()[axis.index()];
                    if to >= size {
                        let e = crate::paint::PaintError::SliceOutOfRange {
                            axis,
                            slice: to,
                            size,
                        };
                        return Err(failed(e.into()));
                    }
                }
                return Ok(Some(Played::Host(host)));
            }
        }
        let outcome = app.apply(action.clone()).map_err(failed)?;
        Ok(Some(Played::Applied { action, outcome }))
    }
}
