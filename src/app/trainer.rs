//! Background training: a worker thread that refines the selected
//! material's classifier in short steps and publishes a snapshot after each.
//!
//! Locks and who takes them:
//! - `inbox` (commands from the UI): held only to push or take commands and
//!   while the idle worker waits on the condition variable (which releases
//!   it), never across a training step;
//! - `published` and `stats`: held only to swap an `Arc` / copy a struct;
//! - `core` (classifiers, training sets): held by the worker across a step
//!   and by [`Trainer::train_for`]; the UI's per-frame calls never take it.
//!
//! So [`Trainer::submit`], [`Trainer::latest`] and [`Trainer::stats`] never
//! wait for a training step.

use std::collections::HashMap;
use std::sync::atomic::{AtomicBool, AtomicUsize, Ordering};
use std::sync::{Arc, Condvar, Mutex, MutexGuard};
use std::thread::JoinHandle;
use std::time::{Duration, Instant};

use super::state::{Learner, MaterialId};
use crate::classify::mlp::Mlp;
use crate::classify::model::AnyClassifier;
use crate::classify::svm::Svm;
use crate::classify::train::LearnerChoice;
use crate::classify::{Classifier, TrainReport, TrainingSet};
use crate::features::FeatureSpec;
use crate::paint::SampleIndices;
use crate::volume::Volume;

/// How the trainer runs.
#[derive(Debug, Clone)]
pub struct TrainerConfig {
    /// Run a worker thread; false: only [`Trainer::train_for`] trains.
    pub background: bool,
    /// Time budget of one step (one snapshot per step).
    pub step_budget: Duration,
    /// Cap on training samples (None: the learner's default).
    pub max_samples: Option<usize>,
}

impl Default for TrainerConfig {
    fn default() -> Self {
        TrainerConfig {
            background: true,
            step_budget: Duration::from_millis(20),
            max_samples: None,
        }
    }
}

/// The paint of one material to train on.
#[derive(Debug, Clone)]
pub struct TrainJob {
    pub material: MaterialId,
    pub learner: LearnerChoice,
    /// The user-level learner (a change restarts the classifier).
    pub learner_key: Learner,
    /// Features for the current volume (a classifier seeded from a model
    /// file with the same inputs keeps the file's normalisation instead).
    pub spec: FeatureSpec,
    /// Painted voxels, ascending linear indices.
    pub inside: Vec<usize>,
    pub outside: Vec<usize>,
    pub paint_generation: u64,
}

/// What the trainer is doing, for the status bar.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct TrainStats {
    /// The material being trained.
    pub material: Option<MaterialId>,
    /// Samples in the training set (after subsampling).
    pub samples: usize,
    pub samples_in: usize,
    pub samples_out: usize,
    /// Training error after the last step: class-weighted MSE (MLP) or the
    /// misclassified fraction (SVM).
    pub error: Option<f64>,
    /// Epochs (MLP) or SMO iterations (SVM) of this material's classifier
    /// since it was created: keeps growing across paint changes, because new
    /// paint refines the classifier instead of restarting it.
    pub iterations_total: u64,
    /// Training steps of this classifier since it was created.
    pub steps_total: u64,
    /// Recent epochs (MLP) or SMO iterations (SVM) per second of training.
    pub iterations_per_s: f64,
    /// Seconds spent training this classifier.
    pub train_seconds: f64,
    /// The learner's stopping rule is met for the current paint (the
    /// trainer idles until the paint changes).
    pub converged: bool,
    /// Paint generation the newest snapshot was trained on.
    pub paint_generation: u64,
    /// Why nothing trains (e.g. "paint some 'out' voxels"), if so.
    pub note: Option<String>,
    /// The trainer has work (a job with paint that has not converged): the
    /// UI should keep drawing frames to show its snapshots.
    pub active: bool,
}

/// One published classifier: immutable, shared with the UI and renderer.
#[derive(Debug)]
pub struct Snapshot {
    pub material: MaterialId,
    /// The weights only (no optimiser state).
    pub classifier: Arc<AnyClassifier>,
    pub spec: Arc<FeatureSpec>,
    /// Increases by one with every snapshot this trainer publishes.
    pub generation: u64,
    pub stats: TrainStats,
}

enum Command {
    Job(Box<TrainJob>),
    /// Continue from this classifier (e.g. loaded from a model file).
    Seed {
        material: MaterialId,
        classifier: Box<AnyClassifier>,
        spec: FeatureSpec,
        learner_key: Learner,
    },
    Forget(MaterialId),
}

/// A material's classifier while it trains, with its optimiser state.
struct Live {
    classifier: AnyClassifier,
    learner_key: Learner,
    spec: FeatureSpec,
    set: TrainingSet,
    samples_in: usize,
    /// Paint generation `set` was built from (None: not built yet).
    set_generation: Option<u64>,
    iterations_total: u64,
    steps_total: u64,
    train_seconds: f64,
    converged: bool,
}

impl Live {
    /// A classifier about to train: no samples gathered, no totals yet.
    fn new(classifier: AnyClassifier, learner_key: Learner, spec: FeatureSpec) -> Live {
        Live {
            classifier,
            learner_key,
            spec,
            set: TrainingSet::default(),
            samples_in: 0,
            set_generation: None,
            iterations_total: 0,
            steps_total: 0,
            train_seconds: 0.0,
            converged: false,
        }
    }
}

/// Iterations per second over windows of at least [`RATE_WINDOW_S`] of
/// training time (a single step is too short to be meaningful).
const RATE_WINDOW_S: f64 = 0.25;

#[derive(Default)]
struct RateMeter {
    iterations: u64,
    seconds: f64,
    rate: f64,
}

impl RateMeter {
    fn add(&mut self, iterations: usize, seconds: f64) {
        self.iterations += iterations as u64;
        self.seconds += seconds;
        if self.seconds >= RATE_WINDOW_S || self.rate == 0.0 {
            self.rate = self.iterations as f64 / self.seconds.max(1e-9);
        }
        if self.seconds >= RATE_WINDOW_S {
            self.iterations = 0;
            self.seconds = 0.0;
        }
    }
}

struct Core {
    volume: Arc<Volume>,
    config: TrainerConfig,
    live: HashMap<MaterialId, Live>,
    job: Option<TrainJob>,
    generation: u64,
    rate: RateMeter,
    note: Option<String>,
}

struct Shared {
    inbox: Mutex<Vec<Command>>,
    wake: Condvar,
    core: Mutex<Core>,
    published: Mutex<Option<Arc<Snapshot>>>,
    stats: Mutex<TrainStats>,
    /// The worker has a job that is not converged.
    has_work: AtomicBool,
    /// Synchronous trainers in progress: the worker stays out meanwhile.
    paused: AtomicUsize,
    stop: AtomicBool,
}

/// A poisoned lock only means another thread panicked mid-update of plain
/// data; the data is still usable, and the UI must not die with it.
fn lock<T>(m: &Mutex<T>) -> MutexGuard<'_, T> {
    m.lock().unwrap_or_else(|e| e.into_inner())
}

/// Trains the selected material's classifier; see the module doc.
pub struct Trainer {
    shared: Arc<Shared>,
    worker: Option<JoinHandle<()>>,
}

impl std::fmt::Debug for Trainer {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Trainer")
            .field("background", &self.worker.is_some())
            .finish_non_exhaustive()
    }
}

impl Trainer {
    pub fn new(volume: Arc<Volume>, config: TrainerConfig) -> Trainer {
        let background = config.background;
        let shared = Arc::new(Shared {
            inbox: Mutex::new(Vec::new()),
            wake: Condvar::new(),
            core: Mutex::new(Core {
                volume,
                config,
                live: HashMap::new(),
                job: None,
                generation: 0,
                rate: RateMeter::default(),
                note: None,
            }),
            published: Mutex::new(None),
            stats: Mutex::new(TrainStats::default()),
            has_work: AtomicBool::new(false),
            paused: AtomicUsize::new(0),
            stop: AtomicBool::new(false),
        });
        let worker = background.then(|| {
            let shared = Arc::clone(&shared);
            std::thread::Builder::new()
                .name("volpaint-trainer".into())
                .spawn(move || worker_loop(&shared))
                .map_err(|e| tracing::error!("cannot start the training thread: {e}"))
                .ok()
        });
        Trainer {
            shared,
            worker: worker.flatten(),
        }
    }

    /// True when a worker thread trains in the background.
    pub fn is_background(&self) -> bool {
        self.worker.is_some()
    }

    /// Replaces the job (the newest paint wins). Never waits for training.
    pub fn submit(&self, job: TrainJob) {
        self.push(Command::Job(Box::new(job)), true);
    }

    /// Makes `classifier` the starting point of `material`'s training.
    pub fn seed(
        &self,
        material: MaterialId,
        classifier: AnyClassifier,
        spec: FeatureSpec,
        learner_key: Learner,
    ) {
        self.push(
            Command::Seed {
                material,
                classifier: Box::new(classifier),
                spec,
                learner_key,
            },
            false,
        );
    }

    /// Drops `material`'s classifier (learner or inputs changed, deleted).
    pub fn forget(&self, material: MaterialId) {
        self.push(Command::Forget(material), false);
    }

    fn push(&self, cmd: Command, replace_job: bool) {
        let mut inbox = lock(&self.shared.inbox);
        if replace_job {
            inbox.retain(|c| !matches!(c, Command::Job(_)));
        }
        inbox.push(cmd);
        self.shared.wake.notify_all();
    }

    /// The newest snapshot (an `Arc` clone under a lock held for nanoseconds).
    pub fn latest(&self) -> Option<Arc<Snapshot>> {
        lock(&self.shared.published).clone()
    }

    pub fn stats(&self) -> TrainStats {
        lock(&self.shared.stats).clone()
    }

    /// Trains on the calling thread for about `budget` in steps of the
    /// configured step budget (the worker stands aside meanwhile, waiting
    /// for at most its current step). Returns early when the learner has
    /// converged or there is nothing to train.
    pub fn train_for(&self, budget: Duration) -> TrainStats {
        self.shared.paused.fetch_add(1, Ordering::SeqCst);
        {
            let mut core = lock(&self.shared.core);
            let commands = std::mem::take(&mut *lock(&self.shared.inbox));
            core.apply(commands);
            let start = Instant::now();
            let step = core.config.step_budget.max(Duration::from_millis(1));
            loop {
                let left = budget.saturating_sub(start.elapsed());
                if left.is_zero() {
                    break;
                }
                match core.step(step.min(left)) {
                    Some(snap) => self.shared.publish(snap),
                    None => break,
                }
            }
            self.shared.finish(&core);
        }
        self.shared.paused.fetch_sub(1, Ordering::SeqCst);
        self.shared.wake.notify_all();
        self.stats()
    }
}

impl Drop for Trainer {
    fn drop(&mut self) {
        self.shared.stop.store(true, Ordering::SeqCst);
        {
            let _inbox = lock(&self.shared.inbox);
            self.shared.wake.notify_all();
        }
        if let Some(w) = self.worker.take() {
            if w.join().is_err() {
                tracing::error!("the training thread panicked");
            }
        }
    }
}

impl Shared {
    fn publish(&self, snap: Snapshot) {
        *lock(&self.stats) = snap.stats.clone();
        *lock(&self.published) = Some(Arc::new(snap));
    }

    /// Records the core's state after a run of steps.
    fn finish(&self, core: &Core) {
        let work = core.has_work();
        self.has_work.store(work, Ordering::SeqCst);
        let mut stats = lock(&self.stats);
        stats.note = core.note.clone();
        stats.active = work;
        if let Some(job) = &core.job {
            if let Some(live) = core.live.get(&job.material) {
                stats.material = Some(job.material);
                stats.converged = live.converged;
            } else {
                *stats = TrainStats {
                    material: Some(job.material),
                    note: core.note.clone(),
                    active: work,
                    ..TrainStats::default()
                };
            }
        }
    }
}

fn worker_loop(shared: &Shared) {
    // Training yields to the UI thread whenever both want a core.
    super::priority::lower_current_thread_priority();
    loop {
        let commands = {
            let mut inbox = lock(&shared.inbox);
            loop {
                if shared.stop.load(Ordering::SeqCst) {
                    return;
                }
                let paused = shared.paused.load(Ordering::SeqCst) > 0;
                if !paused && (!inbox.is_empty() || shared.has_work.load(Ordering::SeqCst)) {
                    break;
                }
                // The timeout is only a safety net against a missed wake-up.
                inbox = shared
                    .wake
                    .wait_timeout(inbox, Duration::from_millis(200))
                    .map(|(g, _)| g)
                    .unwrap_or_else(|e| e.into_inner().0);
            }
            std::mem::take(&mut *inbox)
        };
        let mut core = lock(&shared.core);
        core.apply(commands);
        let budget = core.config.step_budget;
        if let Some(snap) = core.step(budget) {
            shared.publish(snap);
        }
        shared.finish(&core);
    }
}

impl Core {
    fn apply(&mut self, commands: Vec<Command>) {
        for c in commands {
            match c {
                Command::Job(job) => {
                    if let Some(live) = self.live.get_mut(&job.material) {
                        if live.set_generation != Some(job.paint_generation) {
                            live.converged = false;
                        }
                    }
                    self.job = Some(*job);
                }
                Command::Seed {
                    material,
                    classifier,
                    spec,
                    learner_key,
                } => {
                    self.live
                        .insert(material, Live::new(*classifier, learner_key, spec));
                }
                Command::Forget(material) => {
                    self.live.remove(&material);
                    // A deleted material's job must not bring it back.
                    if self.job.as_ref().is_some_and(|j| j.material == material) {
                        self.job = None;
                    }
                }
            }
        }
    }

    fn has_work(&self) -> bool {
        let Some(job) = &self.job else {
            return false;
        };
        if job.inside.is_empty() || job.outside.is_empty() {
            return false;
        }
        self.live.get(&job.material).is_none_or(|l| !l.converged)
    }

    /// One training step of the current job; None when there is nothing
    /// to do (no job, missing paint, converged, or a learner error).
    fn step(&mut self, budget: Duration) -> Option<Snapshot> {
        let job = self.job.as_ref()?;
        if job.inside.is_empty() || job.outside.is_empty() {
            self.note = Some(if job.inside.is_empty() {
                "paint some 'in' voxels of the material to train it".into()
            } else {
                "paint some 'out' voxels (background or another material) to train".into()
            });
            return None;
        }
        self.note = None;
        let id = job.material;
        // Keep a live classifier when the learner and the inputs still match
        // (new paint refines it); otherwise start a new one.
        let fits = |l: &Live| {
            l.learner_key == job.learner_key
                && l.spec.inputs == job.spec.inputs
                && l.spec.bank == job.spec.bank
                && l.spec.channels == job.spec.channels
                && l.classifier.n_inputs() == job.spec.len()
        };
        if !self.live.get(&id).is_some_and(fits) {
            let classifier = match new_classifier(&job.learner, job.spec.len()) {
                Ok(c) => c,
                Err(e) => {
                    self.note = Some(e);
                    return None;
                }
            };
            self.live.insert(
                id,
                Live::new(classifier, job.learner_key.clone(), job.spec.clone()),
            );
        }
        let max = self
            .config
            .max_samples
            .unwrap_or_else(|| job.learner.default_max_samples());
        let live = self.live.get_mut(&id)?;
        if live.set_generation != Some(job.paint_generation) {
            let mut ix = SampleIndices {
                inside: job.inside.clone(),
                outside: job.outside.clone(),
            };
            ix.balanced_subsample(max);
            match build_set(&live.spec, &self.volume, &ix) {
                Ok(set) => {
                    live.set = set;
                    live.samples_in = ix.inside.len();
                    live.set_generation = Some(job.paint_generation);
                    live.converged = false;
                }
                Err(e) => {
                    self.note = Some(e);
                    return None;
                }
            }
        }
        if live.converged {
            return None;
        }
        let report: TrainReport = live.classifier.train_step(&live.set, budget);
        live.iterations_total += report.iterations as u64;
        live.steps_total += 1;
        live.train_seconds += report.elapsed.as_secs_f64();
        live.converged = report.converged;
        self.rate
            .add(report.iterations, report.elapsed.as_secs_f64());
        self.generation += 1;
        let stats = TrainStats {
            material: Some(id),
            samples: live.set.len(),
            samples_in: live.samples_in,
            samples_out: live.set.len() - live.samples_in,
            error: Some(report.error),
            iterations_total: live.iterations_total,
            steps_total: live.steps_total,
            iterations_per_s: self.rate.rate,
            train_seconds: live.train_seconds,
            converged: report.converged,
            paint_generation: job.paint_generation,
            note: None,
            active: !report.converged,
        };
        Some(Snapshot {
            material: id,
            classifier: Arc::new(weights_only(&live.classifier)),
            spec: Arc::new(live.spec.clone()),
            generation: self.generation,
            stats,
        })
    }
}

fn new_classifier(learner: &LearnerChoice, n_inputs: usize) -> Result<AnyClassifier, String> {
    match learner {
        LearnerChoice::Mlp(p) => Mlp::new(n_inputs, p.clone())
            .map(AnyClassifier::Mlp)
            .map_err(|e| e.to_string()),
        LearnerChoice::Svm(p) => Svm::new(n_inputs, p.clone())
            .map(AnyClassifier::Svm)
            .map_err(|e| e.to_string()),
    }
}

/// Features of the chosen voxels in ascending voxel order.
fn build_set(spec: &FeatureSpec, vol: &Volume, ix: &SampleIndices) -> Result<TrainingSet, String> {
    let mut order: Vec<(usize, bool)> = ix
        .inside
        .iter()
        .map(|&i| (i, true))
        .chain(ix.outside.iter().map(|&i| (i, false)))
        .collect();
    order.sort_unstable_by_key(|&(i, _)| i);
    let indices: Vec<usize> = order.iter().map(|&(i, _)| i).collect();
    let x = spec
        .extract_samples(vol, &indices)
        .map_err(|e| e.to_string())?;
    Ok(TrainingSet {
        n_features: spec.len(),
        x,
        y: order.iter().map(|&(_, is_in)| u8::from(is_in)).collect(),
    })
}

/// A copy of the classifier without its training state (the MLP's Adam
/// moments and prepared set would otherwise be copied with every snapshot).
pub(crate) fn weights_only(c: &AnyClassifier) -> AnyClassifier {
    match c {
        AnyClassifier::Mlp(m) => {
            Mlp::from_weights(
                m.n_inputs(),
                m.w1(),
                m.b1(),
                m.w2(),
                m.b2(),
                m.params().clone(),
            )
            .map(AnyClassifier::Mlp)
            // Weights of a live network are finite (training rolls back
            // non-finite steps), so this fallback is never expected.
            .unwrap_or_else(|_| c.clone())
        }
        AnyClassifier::Svm(s) => Svm::from_model(s.model().clone(), s.params().clone())
            .map(AnyClassifier::Svm)
            .unwrap_or_else(|_| c.clone()),
    }
}
