//! Long file operations off the UI thread, with progress and cancel:
//! opening a volume (read, statistics) and applying a saved classifier to a
//! whole volume. The worker reports a stage and a count through
//! [`JobProgress`]; the UI reads it every frame (atomics and one short lock)
//! and collects the result with [`Job::poll`], which never blocks.

use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::{Arc, Mutex};
use std::thread::JoinHandle;
use std::time::Instant;

use super::{AppError, Result};

/// What a worker reports while it runs; shared with the UI.
#[derive(Debug, Default)]
pub struct JobProgress {
    stage: Mutex<String>,
    done: AtomicU64,
    /// 0: the stage has no count (an indeterminate bar).
    total: AtomicU64,
    cancel: AtomicBool,
}

/// One reading of a [`JobProgress`].
#[derive(Debug, Clone, PartialEq, Default)]
pub struct ProgressSnapshot {
    pub stage: String,
    pub done: u64,
    pub total: u64,
}

impl ProgressSnapshot {
    /// Fraction done in [0, 1]; None for a stage without a count.
    pub fn fraction(&self) -> Option<f32> {
        (self.total > 0).then(|| (self.done as f64 / self.total as f64).min(1.0) as f32)
    }
}

impl JobProgress {
    /// Starts a stage of `total` steps (0: no count); resets the count.
    pub fn set_stage(&self, stage: impl Into<String>, total: u64) {
        if let Ok(mut s) = self.stage.lock() {
            *s = stage.into();
        }
        self.done.store(0, Ordering::Relaxed);
        self.total.store(total, Ordering::Relaxed);
    }

    /// `n` more steps of the current stage are done.
    pub fn advance(&self, n: u64) {
        self.done.fetch_add(n, Ordering::Relaxed);
    }

    pub fn request_cancel(&self) {
        self.cancel.store(true, Ordering::Relaxed);
    }

    pub fn cancelled(&self) -> bool {
        self.cancel.load(Ordering::Relaxed)
    }

    /// `Err(Cancelled)` once the UI asked to cancel (workers call it between steps).
    pub fn check(&self) -> Result<()> {
        if self.cancelled() {
            Err(AppError::Cancelled)
        } else {
            Ok(())
        }
    }

    pub fn snapshot(&self) -> ProgressSnapshot {
        ProgressSnapshot {
            stage: self.stage.lock().map(|s| s.clone()).unwrap_or_default(),
            done: self.done.load(Ordering::Relaxed),
            total: self.total.load(Ordering::Relaxed),
        }
    }
}

/// A worker thread computing a `T`, with its progress.
pub struct Job<T> {
    /// What it does, for the UI ("opening brain.nii.gz").
    pub what: String,
    pub started: Instant,
    progress: Arc<JobProgress>,
    handle: Option<JoinHandle<Result<T>>>,
}

impl<T: Send + 'static> Job<T> {
    /// Runs `work` on its own thread.
    pub fn spawn(
        what: impl Into<String>,
        work: impl FnOnce(&JobProgress) -> Result<T> + Send + 'static,
    ) -> Job<T> {
        let progress = Arc::new(JobProgress::default());
        let shared = Arc::clone(&progress);
        let what = what.into();
        let handle = std::thread::Builder::new()
            .name("volpaint-job".into())
            .spawn(move || {
                // Reading and classifying yield to the UI thread.
                super::priority::lower_current_thread_priority();
                work(&shared)
            })
            .map_err(|e| tracing::error!("cannot start a worker thread: {e}"))
            .ok();
        Job {
            what,
            started: Instant::now(),
            progress,
            handle,
        }
    }

    pub fn progress(&self) -> ProgressSnapshot {
        self.progress.snapshot()
    }

    /// Asks the worker to stop; [`Job::poll`] then returns `Err(Cancelled)`
    /// (or the result, if it finished first).
    pub fn cancel(&self) {
        self.progress.request_cancel();
    }

    pub fn is_cancelled(&self) -> bool {
        self.progress.cancelled()
    }

    /// The result once the worker finished (exactly once); never blocks.
    pub fn poll(&mut self) -> Option<Result<T>> {
        if self.handle.as_ref().is_some_and(|h| !h.is_finished()) {
            return None;
        }
        Some(self.join())
    }

    /// Waits for the result.
    pub fn wait(mut self) -> Result<T> {
        self.join()
    }

    fn join(&mut self) -> Result<T> {
        match self.handle.take() {
            Some(h) => h.join().unwrap_or_else(|_| {
                Err(AppError::Job(format!("{} failed unexpectedly", self.what)))
            }),
            None => Err(AppError::Job(format!(
                "{}: the worker thread could not start or was already collected",
                self.what
            ))),
        }
    }
}

impl<T> Drop for Job<T> {
    fn drop(&mut self) {
        // A dropped job is not waited for; it stops at its next check.
        self.progress.request_cancel();
    }
}

/// Applies `model` (trained on a coarse pyramid level) to level 0 of the
/// Zarr store at `store`, chunk by chunk within `memory_limit_bytes`
/// (the path of `volpaint classify --memory-limit`, [`crate::bricks`]),
/// writing the certainty as the Zarr store `output`; progress counts
/// output chunks and Cancel stops after the brick in flight.
pub fn start_apply_full_resolution(
    model: crate::classify::model::ModelFile,
    store: std::path::PathBuf,
    output: std::path::PathBuf,
    memory_limit_bytes: u64,
) -> Job<super::Outcome> {
    use crate::bricks::{self, BrickError, BrickOptions, Engine};
    use crate::classify::Classifier;
    use crate::volume::chunks::{ChunkGrid, ChunkSink, ChunkSource};
    use crate::volume::zarr::{self, Compression, ZarrCertaintySink, ZarrVolume};
    use crate::volume::VolumeError;

    /// Counts finished chunks for the bar; refuses more once cancelled.
    struct Counting<'a> {
        inner: &'a dyn ChunkSink,
        progress: &'a JobProgress,
    }
    impl ChunkSink for Counting<'_> {
        fn write_chunk(&self, c: [usize; 3], materials: &[&[f32]]) -> crate::volume::Result<()> {
            if self.progress.cancelled() {
                return Err(VolumeError::Invalid("cancelled".into()));
            }
            self.inner.write_chunk(c, materials)?;
            self.progress.advance(1);
            Ok(())
        }
    }

    let what = format!("applying at full resolution to {}", store.display());
    Job::spawn(what, move |progress| {
        let start = Instant::now();
        if !zarr::is_zarr_path(&output) {
            return Err(AppError::Invalid(format!(
                "{}: a full-resolution certainty is written as a Zarr store (name it *.zarr)",
                output.display()
            )));
        }
        let brick_error = |e: BrickError| AppError::Job(e.to_string());
        let source = ZarrVolume::open_level(&store, 0)?;
        let info = source.info();
        let mut warnings = Vec::new();
        if model.features.inputs.position == Some(crate::features::PositionMode::Grid)
            && model.provenance.source.dims != info.dims
        {
            warnings.push(
                crate::classify::model::ApplyWarning::PositionOnOtherGrid {
                    trained: model.provenance.source.dims,
                    found: info.dims,
                }
                .to_string(),
            );
        }
        let names: Vec<String> = model.materials.iter().map(|m| m.name.clone()).collect();
        let sink = ZarrCertaintySink::create(
            &output,
            &info,
            source.chunk_shape(),
            &names,
            Compression::default(),
            crate::volume::DType::F32,
        )?;
        let chunks = ChunkGrid::new(info.dims, source.chunk_shape())?.len();
        progress.set_stage(
            format!("classifying {} chunks of level 0", chunks),
            chunks as u64,
        );
        let classifiers: Vec<&dyn Classifier> = model
            .materials
            .iter()
            .map(|m| m.classifier.as_classifier())
            .collect();
        let counting = Counting {
            inner: &sink,
            progress,
        };
        let result = bricks::classify_chunked(
            &source,
            &model.features,
            &classifiers,
            &counting,
            &BrickOptions {
                memory_limit_bytes,
                block: bricks::Block::ALL,
                show_progress: false,
            },
            Engine::Cpu,
        );
        progress.check()?;
        result.map_err(brick_error)?;
        Ok(super::Outcome::Applied {
            output,
            voxels: info.dims.iter().product(),
            seconds: start.elapsed().as_secs_f64(),
            warnings,
        })
    })
}
