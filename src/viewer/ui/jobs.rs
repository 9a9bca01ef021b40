//! Background jobs of the window: opening volumes and sessions, dropped
//! files, and their progress rows.

use super::*;

impl ViewerUi {
    /// A file dropped onto the window: opened by its kind.
    pub fn file_dropped(&mut self, path: PathBuf) {
        let name = path
            .file_name()
            .map(|n| n.to_string_lossy().to_lowercase())
            .unwrap_or_default();
        let action = if name.ends_with(".json") && name.contains("session") {
            self.start_load_session(path);
            return;
        } else if name.ends_with(".json") || name.ends_with(".vpm") {
            Action::LoadModel { path }
        } else if name.contains("label") {
            Action::LoadLabels { path }
        } else {
            self.start_open(path);
            return;
        };
        self.act(action);
        self.reset_textures();
    }

    /// Reads another volume on a worker thread (the current one stays
    /// usable meanwhile); [`ViewerUi::poll_jobs`] switches when it is read.
    pub(super) fn start_open(&mut self, path: PathBuf) {
        self.opening = Some(AppState::start_open_volume(path));
    }

    /// Reads a session file (and its volume) on a worker thread.
    pub(super) fn start_load_session(&mut self, path: PathBuf) {
        let options = self.app.options().clone();
        let what = format!("opening session {}", path.display());
        self.replacing = Some(Job::spawn(what, move |progress| {
            progress.set_stage("reading the session and its volume", 0);
            AppState::load_session(&path, options)
        }));
    }

    /// Picks up finished background jobs (open, apply); never blocks.
    pub(super) fn poll_jobs(&mut self) {
        if let Some(result) = self.replacing.as_mut().and_then(Job::poll) {
            let job = self.replacing.take();
            let what = job.as_ref().map(|j| j.what.clone()).unwrap_or_default();
            // Reading a session has no cancel points: a cancelled one is
            // dropped when it arrives.
            let cancelled = job.is_some_and(|j| j.is_cancelled());
            match result.and_then(|r| {
                if cancelled {
                    Err(AppError::Cancelled)
                } else {
                    Ok(r)
                }
            }) {
                Ok((app, warnings)) => {
                    self.app = app;
                    self.reset_textures();
                    let mut text = format!("{what}: done");
                    for w in &warnings {
                        text.push_str(&format!("; warning: {w}"));
                    }
                    self.message = Some((text, !warnings.is_empty()));
                }
                Err(e) => self.job_finished(&what, Err(e)),
            }
        }
        if let Some(result) = self.opening.as_mut().and_then(Job::poll) {
            let what = self
                .opening
                .take()
                .map(|j| j.what.clone())
                .unwrap_or_default();
            let opened = result.and_then(|(source, volume)| {
                let path = match &source {
                    VolumeSource::File { path } | VolumeSource::Zarr { path, .. } => path.clone(),
                    VolumeSource::Phantom { .. } => PathBuf::new(),
                };
                let warnings = self.app.open_loaded_volume(source, volume)?;
                Ok(Outcome::Loaded { path, warnings })
            });
            self.job_finished(&what, opened);
            self.reset_textures();
        }
        if let Some(result) = self.applying.as_mut().and_then(Job::poll) {
            let what = self
                .applying
                .take()
                .map(|j| j.what.clone())
                .unwrap_or_default();
            self.job_finished(&what, result);
        }
    }

    pub(super) fn job_finished(&mut self, what: &str, result: Result<Outcome, AppError>) {
        match result {
            Ok(Outcome::Loaded { path, warnings }) => {
                let mut text = format!("opened {}", path.display());
                for w in &warnings {
                    text.push_str(&format!("; warning: {w}"));
                }
                self.message = Some((text, !warnings.is_empty()));
            }
            Ok(Outcome::Applied {
                output,
                seconds,
                warnings,
                ..
            }) => {
                let mut text = format!("wrote {} in {seconds:.1} s", output.display());
                for w in &warnings {
                    text.push_str(&format!("; warning: {w}"));
                }
                self.message = Some((text, !warnings.is_empty()));
            }
            Ok(_) => {}
            Err(AppError::Cancelled) => self.message = Some((format!("{what}: cancelled"), false)),
            Err(e) => {
                let text = format!("{what}: {e}");
                self.errors.push(text.clone());
                self.message = Some((text, true));
            }
        }
    }

    /// Progress bars of the running jobs, with Cancel.
    pub(super) fn job_rows(&mut self, ui: &mut egui::Ui) {
        for job in [
            self.opening
                .as_ref()
                .map(|j| (j.what.clone(), j.progress(), j.is_cancelled(), 0)),
            self.applying
                .as_ref()
                .map(|j| (j.what.clone(), j.progress(), j.is_cancelled(), 1)),
            self.replacing
                .as_ref()
                .map(|j| (j.what.clone(), j.progress(), j.is_cancelled(), 2)),
        ]
        .into_iter()
        .flatten()
        {
            let (what, p, cancelled, which) = job;
            if progress_row(ui, &what, &p, cancelled) {
                match which {
                    0 => self.opening.as_ref().map(Job::cancel),
                    1 => self.applying.as_ref().map(Job::cancel),
                    _ => self.replacing.as_ref().map(Job::cancel),
                };
            }
        }
    }
}
