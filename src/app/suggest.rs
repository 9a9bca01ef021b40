//! "Model only what the scene requires" in the app: the input-pruning
//! suggestion ([`crate::classify::prune::suggest_inputs`]) for the selected
//! material, computed on its own thread (it retrains the learner once per
//! candidate input set, seconds of work) so painting and the frame loop
//! never wait for it. The UI starts it, polls it each frame, shows
//! [`PruneSuggestion::summary`] and can apply the proposed inputs.

use std::sync::mpsc::{self, Receiver, TryRecvError};
use std::sync::Arc;
use std::thread::JoinHandle;
use std::time::Instant;

use crate::classify::prune::{suggest_inputs, PruneOptions, PruneSuggestion};
use crate::classify::prune_bank::{suggest_bank, BankSuggestion};
use crate::classify::train::LearnerChoice;
use crate::features::{BankSpec, Inputs};
use crate::paint::LabelVolume;
use crate::volume::Volume;

use super::state::MaterialId;

/// Where the suggestion for one material stands.
#[derive(Debug, Clone)]
pub enum SuggestionState {
    /// Running since `started` for the paint generation it was asked on.
    Running {
        started: Instant,
    },
    Ready(Arc<PruneSuggestion>),
    /// For a material with a feature bank: the bank's groups and scales
    /// ([`crate::classify::prune_bank`]); its paper inputs stay.
    ReadyBank(Arc<BankSuggestion>),
    /// Why no suggestion could be made (e.g. too little paint to hold some
    /// out), in words for the status line.
    Failed(String),
}

/// What a finished job found.
enum Found {
    Inputs(PruneSuggestion),
    Bank(BankSuggestion),
}

impl Found {
    fn into_state(self) -> SuggestionState {
        match self {
            Found::Inputs(s) => SuggestionState::Ready(Arc::new(s)),
            Found::Bank(s) => SuggestionState::ReadyBank(Arc::new(s)),
        }
    }
}

/// The running job: its result channel and thread.
type Job = (Receiver<Result<Found, String>>, JoinHandle<()>);

/// One suggestion job and its result.
pub struct InputSuggestion {
    pub material: MaterialId,
    /// The inputs the suggestion started from (applying it is only offered
    /// while the material still uses them).
    pub from_inputs: Inputs,
    /// ... and the bank choice it started from.
    pub from_bank: Option<BankSpec>,
    /// Paint generation the suggestion was computed on (stale after edits).
    pub paint_generation: u64,
    pub tolerance: f64,
    state: SuggestionState,
    job: Option<Job>,
}

impl std::fmt::Debug for InputSuggestion {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("InputSuggestion")
            .field("material", &self.material)
            .field("paint_generation", &self.paint_generation)
            .field("state", &self.state)
            .finish()
    }
}

/// What the job needs, owned (the labels are a snapshot: painting goes on).
pub(crate) struct SuggestionRequest {
    pub volume: Arc<Volume>,
    pub labels: LabelVolume,
    pub material: MaterialId,
    pub inputs: Inputs,
    /// The material's bank choice: the suggestion then prunes its groups
    /// and scales.
    pub bank: Option<BankSpec>,
    pub learner: LearnerChoice,
    pub paint_generation: u64,
    pub tolerance: f64,
}

impl InputSuggestion {
    pub(crate) fn start(req: SuggestionRequest) -> InputSuggestion {
        let (tx, rx) = mpsc::channel();
        let SuggestionRequest {
            volume,
            labels,
            material,
            inputs,
            bank,
            learner,
            paint_generation,
            tolerance,
        } = req;
        let from_bank = bank.clone();
        let options = PruneOptions {
            tolerance,
            // Whole-volume timing would take longer than the search on big
            // volumes; the per-slice input costs cover speed in the viewer.
            time_classify: false,
            ..PruneOptions::default()
        };
        let handle = std::thread::Builder::new()
            .name("volpaint-suggest".into())
            .spawn(move || {
                super::priority::lower_current_thread_priority();
                let result = match bank {
                    Some(bank) => suggest_bank(
                        &volume, &labels, material.0, inputs, bank, &learner, &options,
                    )
                    .map(Found::Bank),
                    None => {
                        suggest_inputs(&volume, &labels, material.0, inputs, &learner, &options)
                            .map(Found::Inputs)
                    }
                }
                .map_err(|e| e.to_string());
                // The receiver is gone when the UI dropped the job; nothing to do.
                let _ = tx.send(result);
            });
        let (state, job) = match handle {
            Ok(h) => (
                SuggestionState::Running {
                    started: Instant::now(),
                },
                Some((rx, h)),
            ),
            Err(e) => (
                SuggestionState::Failed(format!("cannot start the suggestion thread: {e}")),
                None,
            ),
        };
        InputSuggestion {
            material,
            from_inputs: inputs,
            from_bank,
            paint_generation,
            tolerance,
            state,
            job,
        }
    }

    /// Picks up a finished result; never blocks. True when the state changed.
    pub fn poll(&mut self) -> bool {
        let Some((rx, _)) = &self.job else {
            return false;
        };
        let next = match rx.try_recv() {
            Ok(Ok(s)) => s.into_state(),
            Ok(Err(e)) => SuggestionState::Failed(e),
            Err(TryRecvError::Empty) => return false,
            Err(TryRecvError::Disconnected) => {
                SuggestionState::Failed("the suggestion thread stopped without a result".into())
            }
        };
        if let Some((_, handle)) = self.job.take() {
            let _ = handle.join();
        }
        self.state = next;
        true
    }

    /// Waits for the result (scripts and tests).
    pub fn wait(&mut self) {
        if let Some((rx, handle)) = self.job.take() {
            self.state = match rx.recv() {
                Ok(Ok(s)) => s.into_state(),
                Ok(Err(e)) => SuggestionState::Failed(e),
                Err(_) => {
                    SuggestionState::Failed("the suggestion thread stopped without a result".into())
                }
            };
            let _ = handle.join();
        }
    }

    pub fn state(&self) -> &SuggestionState {
        &self.state
    }

    pub fn is_running(&self) -> bool {
        matches!(self.state, SuggestionState::Running { .. })
    }

    /// One line for the UI.
    pub fn describe(&self) -> String {
        match &self.state {
            SuggestionState::Running { started } => format!(
                "finding the smallest input set within {:.1} points of accuracy… {:.0} s",
                self.tolerance * 100.0,
                started.elapsed().as_secs_f64()
            ),
            SuggestionState::Ready(s) => s.summary(),
            SuggestionState::ReadyBank(s) => s.summary(),
            SuggestionState::Failed(e) => format!("no suggestion: {e}"),
        }
    }
}
