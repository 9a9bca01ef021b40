//! Follow mode (`volpaint view --follow URL`): the viewer shows the model
//! another machine trains and publishes with `volpaint serve-model`,
//! updating when it changes; read-only (no paint, no local training). The
//! network is polled on a thread ([`BackgroundFollower`]); a frame only
//! picks up what arrived.

use std::time::Duration;

use super::action::Action;
use super::{AppError, AppState, Result};
use crate::classify::model::{ModelFile, SourceInfo};
use crate::remote::{BackgroundFollower, FollowOptions, ModelFollower};

/// How often the follower asks the server (a conditional GET: a 304 when
/// nothing changed).
pub const FOLLOW_INTERVAL: Duration = Duration::from_millis(250);

/// The remote model being followed.
pub struct Follow {
    pub url: String,
    /// Models received so far (each one replaces the materials' models).
    pub received: u64,
    /// The newest error (the last good model stays shown).
    pub last_error: Option<String>,
    background: BackgroundFollower,
}

impl AppState {
    /// Starts following the model served at `url` (read-only from now on).
    pub fn follow(&mut self, url: &str, interval: Duration) -> Result<()> {
        let follower = ModelFollower::new(url, FollowOptions::for_volume(&self.volume))
            .map_err(|e| AppError::Invalid(e.to_string()))?;
        self.follow = Some(Follow {
            url: url.to_string(),
            received: 0,
            last_error: None,
            background: BackgroundFollower::spawn(follower, interval),
        });
        Ok(())
    }

    pub fn following(&self) -> Option<&Follow> {
        self.follow.as_ref()
    }

    /// Never blocks: installs the newest model that arrived (true when one
    /// did); errors go to [`Follow::last_error`].
    pub fn poll_follow(&mut self) -> bool {
        let Some(follow) = self.follow.as_mut() else {
            return false;
        };
        let (newest, errors) = follow.background.latest();
        if let Some(e) = errors.last() {
            follow.last_error = Some(e.to_string());
        }
        let Some(model) = newest else {
            return false;
        };
        let file = ModelFile::new(
            model.features.clone(),
            model.materials.clone(),
            SourceInfo::of(&self.volume, None),
        );
        if let Err(e) = file.check_volume(&self.volume) {
            if let Some(f) = self.follow.as_mut() {
                f.last_error = Some(format!("the served model does not fit this volume: {e}"));
            }
            return false;
        }
        self.install_models(&file);
        // Each received model is a new version for the slices and the
        // 3-D view (they compare generations).
        for mm in &file.materials {
            if let Ok(m) = self.material_mut(super::MaterialId(mm.label - 1)) {
                if let Some(t) = m.model.as_mut() {
                    t.generation = model.generation;
                }
            }
        }
        self.reclassify_all();
        // Received, not edited here: nothing to save.
        self.dirty.models = false;
        if let Some(f) = self.follow.as_mut() {
            f.received += 1;
            f.last_error = None;
        }
        true
    }

    /// Refuses the edits follow mode does not allow.
    pub(crate) fn check_follow_allows(&self, action: &Action) -> Result<()> {
        use Action as A;
        let edits = matches!(
            action,
            A::Paint { .. }
                | A::Undo
                | A::Redo
                | A::LoadLabels { .. }
                | A::LoadModel { .. }
                | A::Train { .. }
                | A::SetLearner { .. }
                | A::SetInputs { .. }
                | A::ApplySuggestedInputs
        );
        match &self.follow {
            Some(f) if edits => Err(AppError::Invalid(format!(
                "'{}': following {} (read-only: the model is trained where it is served)",
                action.name(),
                f.url
            ))),
            _ => Ok(()),
        }
    }
}
