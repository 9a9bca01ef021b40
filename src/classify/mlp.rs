//! Three-layer perceptron (inputs → one sigmoid hidden layer → one sigmoid
//! output), trained incrementally by back-propagation as in the paper.
//!
//! # Weight layout (read as-is by the GPU shaders)
//! All parameters live in one flat `f32` array, [`Mlp::parameters`]:
//! `w1` (`hidden × n_inputs`, row-major: `w1[h * n_inputs + f]`), then `b1`
//! (`hidden`), then `w2` (`hidden`), then `b2` (1). The forward pass is
//! `a_h = σ(b1[h] + Σ_f w1[h,f]·x_f)`, `y = σ(b2 + Σ_h w2[h]·a_h)`, with the
//! sums taken in increasing `f` / `h` order. Inputs are sanitised first: NaN
//! becomes 0 and values are clamped to ±[`INPUT_LIMIT`].
//!
//! # Inference
//! [`Mlp::predict_one`] and the batched [`Mlp::predict_soa`] use the same
//! operations in the same order and the same [`fastmath`] sigmoid, so they
//! agree bit for bit on any one CPU (the tests check exact equality). On CPUs
//! with FMA both use fused multiply-adds (1.6× faster than separate multiply
//! and add, measured on AVX-512); without FMA both use separate roundings, so
//! results differ between such machines in the last bits only (each variant
//! meets the fastmath bounds). The batched kernel is compiled for AVX-512,
//! AVX2(+FMA), AVX, SSE4.1 and NEON through `multiversion` and picked at run
//! time; no `-C target-cpu` is needed.
//!
//! # Training
//! * Loss: class-weighted binary cross-entropy on the sigmoid output. Its
//!   gradient with respect to the output logit is `y - t`, which does not
//!   vanish when the output saturates on the wrong side (MSE's `(y-t)·y(1-y)`
//!   does), so training recovers from bad saturated states. The reported
//!   `error` is the class-weighted mean squared error of the output (the same
//!   weights; it equals the plain MSE when both classes have equal counts).
//! * Class balancing: each sample of class c weighs `N / (2·N_c)`, so "in"
//!   and "out" paint contribute equally whatever their ratio (a 10:1 paint
//!   imbalance gives weights 0.55 and 5.5). With one class only, weights are 1.
//! * Optimiser: Adam (default step 0.01, β = 0.9/0.999) on shuffled
//!   mini-batches of 32. Adam's per-parameter step normalisation makes one
//!   step size work whatever the feature scales and the sample count, which
//!   plain momentum SGD does not. The optimiser state, the shuffle position
//!   and the mini-batch cursor persist between [`Mlp::train_step`] calls; a
//!   changed training set (detected by a content fingerprint) starts a new
//!   epoch from the current weights, it never re-initialises them.
//! * Regularisation, for generalising from sparse paint: a few dozen strokes
//!   on three slices give a few thousand strongly correlated samples that an
//!   11-8-1 net fits to ~0 error in many ways, most of which extrapolate
//!   badly off the painted slices (on Colin27 brain vs rest the Dice varied
//!   0.80–0.90 with the initial weights alone). Two defaults address it:
//!   - Input jitter (`input_noise` = 0.2): every mini-batch sees each
//!     feature plus N(0, (0.2·σ_f)²) noise, σ_f the feature's standard
//!     deviation over the training set, fresh each epoch (Bishop 1995:
//!     training with noise ≈ Tikhonov regularisation of the input
//!     derivatives). It keeps the decision surface away from the painted
//!     samples and smooth, the margin an SVM gets by construction.
//!   - Decoupled weight decay (`decoupled_weight_decay` = 1e-2, AdamW,
//!     Loshchilov & Hutter 2019): after each step the weights (not biases)
//!     shrink by `step size · 1e-2` (1e-4 at the default step; at most 1e-3
//!     per step). L2 added to the gradient (`weight_decay`, kept at 1e-5) is
//!     not the same under Adam: the per-parameter normalisation makes its
//!     effect depend on each weight's data gradient, and 1e-4…1e-2 of it did
//!     not help. The decoupled decay is suspended once a divergence has
//!     damped the step size (the configured step was wrong for this set).
//!
//!   Measured Dice on Colin27 brain vs rest (the acceptance test's 78
//!   strokes, stroke seeds 1, 2, 3, 27 × net seeds 1, 2): 0.873 (min 0.843)
//!   with neither, 0.910 with jitter only, 0.925 with decay only, 0.925 (min
//!   0.897) with both; with both and the default net seed over stroke seeds
//!   1, 2, 3, 5, 6, 27: 0.936 (min 0.924). With sparser dot-like strokes the
//!   jitter mattered more (+0.02 to +0.07), and it keeps RGB phantoms ahead
//!   (64³: 0.893 vs 0.849 with neither). Not adopted, as they did not help:
//!   a held-out split for early stopping (samples of one stroke are near
//!   duplicates, so a random split measures nothing off the slices), step
//!   size 0.003 or batches of 128–256, step-size drops at plateaus, hidden
//!   biases centred on the data mean, and more hidden units (16 or 32:
//!   within ±0.01 on average, so the paper's 8 stay). Jitter puts a floor
//!   under the training error (the plateau rule below still applies; the
//!   reported error is on the clean samples) and costs about 2× training
//!   time (Box–Muller per value; 0.4 s for Colin27's 4280 samples).
//! * Safety: gradients with a non-finite norm are dropped and norms above
//!   [`GRAD_NORM_LIMIT`] are scaled down. Divergence is detected when a weight
//!   is non-finite or reaches ±[`TRAIN_WEIGHT_LIMIT`], or when the epoch's
//!   error exceeds `1.5·e_ref + 0.05` (e_ref: the error of the last good
//!   epoch). Then the weights roll back to the last good epoch, the Adam
//!   moments reset and the step size halves (it stays halved), and is
//!   capped at the default step 0.01: from an absurd configured step (1e30)
//!   halving alone would take ~100 divergences to reach a workable size.
//! * Stopping ([`Mlp::train`]): after each epoch the error is evaluated on the
//!   whole set; an epoch "improves" when it lowers the best error by more than
//!   `max(min_rel_improvement · best, 1e-7)`. Training stops (converged) after
//!   `patience` epochs without improvement, or unconverged at `max_epochs` or
//!   `max_train_seconds` (defaults 25 epochs, 1e-3, 2000 epochs, 2 s).

use std::time::{Duration, Instant};

use multiversion::multiversion;
use rand::seq::SliceRandom;
use rand::{Rng, SeedableRng};
use rand_pcg::Pcg64;
use serde::{Deserialize, Serialize};
use thiserror::Error;

use super::fastmath::{self, madd, sigmoid, sigmoid_with};
use super::{Classifier, TrainReport, TrainingSet};

/// Inputs are clamped to ±this before use (normalised features lie in
/// [-0.5, 1.5]; the clamp only keeps Inf from producing Inf − Inf = NaN).
pub const INPUT_LIMIT: f32 = 1.0e6;
/// Training treats a weight reaching this magnitude as divergence (inputs are
/// O(1), so a working net never needs weights anywhere near it).
pub const TRAIN_WEIGHT_LIMIT: f32 = 1.0e3;
/// Mini-batch gradients are rescaled to at most this Euclidean norm, keeping
/// Adam's squared-gradient average far from f32 overflow.
pub const GRAD_NORM_LIMIT: f32 = 1.0e3;
/// Largest weight magnitude a net may have (model files are refused beyond
/// it). With inputs clamped to ±[`INPUT_LIMIT`] and at most [`MAX_INPUTS`] + 1
/// terms per sum, no product or sum can then overflow (4097 · 1e6 · 1e20 ≈
/// 4e29 < f32::MAX ≈ 3.4e38), so no Inf − Inf = NaN arises on any path; with
/// weights near f32::MAX single products overflowed and the CPU (fused
/// multiply-add) and the GPU (separate roundings allowed) saturated
/// different hidden units, disagreeing by up to 0.96 in certainty. Trained
/// nets stay below [`TRAIN_WEIGHT_LIMIT`] = 1e3.
pub const MAX_ABS_WEIGHT: f32 = 1.0e20;
/// Limits that keep allocation sizes sane for any (possibly hostile) model file.
pub const MAX_INPUTS: usize = 4096;
pub const MAX_HIDDEN: usize = 4096;

/// Voxels per block in the batched kernel: 64 f32 = four AVX-512 or eight AVX2
/// registers per accumulator row, and 11 inputs × 64 × 4 B fit in L1.
const LANES: usize = 64;
/// Cap on the fraction of each weight that decoupled weight decay removes in
/// one step (10× the default's 1e-4): decay regularises, it must never
/// dominate the data term.
const MAX_DECAY_PER_STEP: f32 = 1.0e-3;
/// After a divergence the step size is at most this (the default step):
/// halving alone from an absurd configured step (1e30) would need ~100
/// divergences, and a floor on the halving made it stop short, so training
/// rolled back for ever and kept the initial weights.
const MAX_RECOVERY_STEP: f64 = 0.01;
/// Floor of the damped step size (keeps it positive).
const MIN_RECOVERY_STEP: f64 = 1.0e-11;

#[derive(Debug, Error, Clone, PartialEq)]
pub enum MlpError {
    #[error("the network needs at least one input")]
    NoInputs,
    #[error("{what} = {value} exceeds the limit {limit}")]
    TooLarge {
        what: &'static str,
        value: usize,
        limit: usize,
    },
    #[error("hidden layer size must be at least 1")]
    NoHidden,
    #[error("invalid training parameter {name} = {value}: {why}")]
    BadParam {
        name: &'static str,
        value: f64,
        why: &'static str,
    },
    #[error("{what} has {found} values, expected {expected}")]
    WrongLength {
        what: &'static str,
        expected: usize,
        found: usize,
    },
    #[error("weight {index} is not finite")]
    NonFiniteWeight { index: usize },
    #[error("weight {index} = {value:e} exceeds the limit ±{MAX_ABS_WEIGHT:e}")]
    WeightTooLarge { index: usize, value: f32 },
    #[error("the training set has {found} features, the network {expected} inputs")]
    FeatureMismatch { expected: usize, found: usize },
    #[error("the training set is inconsistent: {0}")]
    BadSet(String),
}

/// Architecture and training hyper-parameters (serialised with the model).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default)]
pub struct MlpParams {
    /// Hidden units (the paper: 8 for scalar, 20 for colour data).
    pub hidden: usize,
    /// Adam step size.
    pub learning_rate: f32,
    pub beta1: f32,
    pub beta2: f32,
    pub epsilon: f32,
    pub batch_size: usize,
    /// L2 penalty on the weights (not biases), added to the gradient; keeps
    /// weights bounded when the paint is separable and cross-entropy would
    /// grow them forever.
    pub weight_decay: f32,
    /// Decoupled weight decay (AdamW) on the weights, not the biases: each
    /// step multiplies them by `1 − step size · decoupled_weight_decay` (at
    /// most a 1e-3 shrink per step). The main regulariser of the decision
    /// function's smoothness; see the module doc.
    pub decoupled_weight_decay: f32,
    /// Training-input jitter: each mini-batch sees every feature plus
    /// Gaussian noise of this many standard deviations of that feature over
    /// the training set (0 = off). See the module doc.
    pub input_noise: f32,
    /// Seeds the initial weights, every epoch's shuffle and the jitter.
    pub seed: u64,
    /// [`Mlp::train`] limits and plateau rule (see the module doc).
    pub max_epochs: usize,
    pub max_train_seconds: f64,
    pub patience: usize,
    pub min_rel_improvement: f64,
}

impl Default for MlpParams {
    fn default() -> Self {
        MlpParams {
            hidden: 8,
            learning_rate: 0.01,
            beta1: 0.9,
            beta2: 0.999,
            epsilon: 1e-8,
            batch_size: 32,
            weight_decay: 1e-5,
            decoupled_weight_decay: 1e-2,
            input_noise: 0.2,
            seed: 0x5EED_2005,
            max_epochs: 2000,
            max_train_seconds: 2.0,
            patience: 25,
            min_rel_improvement: 1e-3,
        }
    }
}

impl MlpParams {
    pub fn validate(&self) -> Result<(), MlpError> {
        fn bad(name: &'static str, value: f64, why: &'static str) -> Result<(), MlpError> {
            Err(MlpError::BadParam { name, value, why })
        }
        if self.hidden == 0 {
            return Err(MlpError::NoHidden);
        }
        if self.hidden > MAX_HIDDEN {
            return Err(MlpError::TooLarge {
                what: "hidden",
                value: self.hidden,
                limit: MAX_HIDDEN,
            });
        }
        let lr = f64::from(self.learning_rate);
        if !(lr.is_finite() && lr > 0.0) {
            return bad("learning_rate", lr, "must be finite and positive");
        }
        for (name, b) in [("beta1", self.beta1), ("beta2", self.beta2)] {
            if !(0.0..1.0).contains(&b) {
                return bad(name, f64::from(b), "must be in [0, 1)");
            }
        }
        let eps = f64::from(self.epsilon);
        if !(eps.is_finite() && eps > 0.0) {
            return bad("epsilon", eps, "must be finite and positive");
        }
        if self.batch_size == 0 {
            return bad("batch_size", 0.0, "must be at least 1");
        }
        for (name, wd) in [
            ("weight_decay", self.weight_decay),
            ("decoupled_weight_decay", self.decoupled_weight_decay),
        ] {
            let wd = f64::from(wd);
            if !(wd.is_finite() && wd >= 0.0) {
                return bad(name, wd, "must be finite and non-negative");
            }
        }

        let noise = f64::from(self.input_noise);
        if !(noise.is_finite() && (0.0..=10.0).contains(&noise)) {
            return bad("input_noise", noise, "must be in [0, 10]");
        }
        if !(self.max_train_seconds.is_finite() && self.max_train_seconds >= 0.0) {
            return bad(
                "max_train_seconds",
                self.max_train_seconds,
                "must be finite and non-negative",
            );
        }
        if !(self.min_rel_improvement.is_finite() && self.min_rel_improvement >= 0.0) {
            return bad(
                "min_rel_improvement",
                self.min_rel_improvement,
                "must be finite and non-negative",
            );
        }
        Ok(())
    }
}

/// The network. Serialises as `{n_inputs, hidden, w1, b1, w2, b2, params}`;
/// optimiser state is not saved (a loaded model trains on with fresh Adam
/// moments).
#[derive(Debug, Clone)]
pub struct Mlp {
    n_inputs: usize,
    hidden: usize,
    params: MlpParams,
    /// `w1 | b1 | w2 | b2`, see the module doc.
    theta: Vec<f32>,
    train: TrainState,
}

/// Everything training needs between calls; never serialised.
#[derive(Debug, Clone, Default)]
struct TrainState {
    adam_m: Vec<f32>,
    adam_v: Vec<f32>,
    /// β1^t and β2^t for Adam's bias correction.
    beta1_pow: f64,
    beta2_pow: f64,
    /// Multiplier of the configured step size (f64: for a configured step
    /// near f32::MAX the damped scale is below f32's normal range).
    lr_scale: f64,
    divergence_resets: u64,
    /// Epochs started since creation: seeds the shuffle of the next epoch.
    epoch: u64,
    perm: Vec<u32>,
    /// Next position in `perm`; `perm.len()` means "start a new epoch".
    cursor: usize,
    data: Prepared,
    /// Last good weights and their error (rollback target).
    snapshot: Vec<f32>,
    ref_error: f64,
    best_error: f64,
    epochs_since_improvement: usize,
    /// Error of the current weights on `data`, if known.
    current_error: Option<f64>,
}

/// The training set, sanitised and transposed to feature-major order.
#[derive(Debug, Clone, Default)]
struct Prepared {
    fingerprint: Option<u64>,
    n: usize,
    /// Feature `f` of sample `i` at `x[f * n + i]`.
    x: Vec<f32>,
    target: Vec<f32>,
    weight: Vec<f32>,
    /// Jitter standard deviation per feature (`input_noise` · its spread).
    noise_sd: Vec<f32>,
}

impl Mlp {
    /// A new net with Glorot/Xavier-uniform weights drawn from `params.seed`
    /// (U(±√(6/(fan_in+fan_out))) per layer) and zero biases.
    pub fn new(n_inputs: usize, params: MlpParams) -> Result<Mlp, MlpError> {
        params.validate()?;
        check_inputs(n_inputs)?;
        let hidden = params.hidden;
        let mut rng = Pcg64::seed_from_u64(params.seed);
        let mut theta = vec![0.0f32; n_params(n_inputs, hidden)];
        let a1 = (6.0 / (n_inputs + hidden) as f32).sqrt();
        for w in &mut theta[..hidden * n_inputs] {
            *w = rng.random_range(-a1..=a1);
        }
        let a2 = (6.0 / (hidden + 1) as f32).sqrt();
        let w2_start = hidden * n_inputs + hidden;
        for w in &mut theta[w2_start..w2_start + hidden] {
            *w = rng.random_range(-a2..=a2);
        }
        Ok(Mlp::assemble(n_inputs, hidden, params, theta))
    }

    /// A net with the given weights (layout as in the module doc); the hidden
    /// size is `b1.len()` and overrides `params.hidden`.
    pub fn from_weights(
        n_inputs: usize,
        w1: &[f32],
        b1: &[f32],
        w2: &[f32],
        b2: f32,
        mut params: MlpParams,
    ) -> Result<Mlp, MlpError> {
        check_inputs(n_inputs)?;
        let hidden = b1.len();
        params.hidden = hidden;
        params.validate()?;
        let expect = |what, expected: usize, found: usize| {
            if expected == found {
                Ok(())
            } else {
                Err(MlpError::WrongLength {
                    what,
                    expected,
                    found,
                })
            }
        };
        expect("w1", hidden * n_inputs, w1.len())?;
        expect("w2", hidden, w2.len())?;
        let mut theta = Vec::with_capacity(n_params(n_inputs, hidden));
        theta.extend_from_slice(w1);
        theta.extend_from_slice(b1);
        theta.extend_from_slice(w2);
        theta.push(b2);
        if let Some(index) = theta.iter().position(|w| !w.is_finite()) {
            return Err(MlpError::NonFiniteWeight { index });
        }
        if let Some(index) = theta.iter().position(|w| w.abs() > MAX_ABS_WEIGHT) {
            return Err(MlpError::WeightTooLarge {
                index,
                value: theta[index],
            });
        }
        Ok(Mlp::assemble(n_inputs, hidden, params, theta))
    }

    fn assemble(n_inputs: usize, hidden: usize, params: MlpParams, theta: Vec<f32>) -> Mlp {
        let mut mlp = Mlp {
            n_inputs,
            hidden,
            params,
            theta,
            train: TrainState::default(),
        };
        mlp.reset_optimiser();
        mlp.train.lr_scale = 1.0;
        mlp
    }

    pub fn n_inputs(&self) -> usize {
        self.n_inputs
    }
    pub fn hidden(&self) -> usize {
        self.hidden
    }
    pub fn params(&self) -> &MlpParams {
        &self.params
    }
    /// All parameters, `w1 | b1 | w2 | b2` (what the GPU uploads).
    pub fn parameters(&self) -> &[f32] {
        &self.theta
    }
    /// Hidden weights, row-major `hidden × n_inputs`.
    pub fn w1(&self) -> &[f32] {
        &self.theta[..self.hidden * self.n_inputs]
    }
    pub fn b1(&self) -> &[f32] {
        let s = self.hidden * self.n_inputs;
        &self.theta[s..s + self.hidden]
    }
    pub fn w2(&self) -> &[f32] {
        let s = self.hidden * self.n_inputs + self.hidden;
        &self.theta[s..s + self.hidden]
    }
    pub fn b2(&self) -> f32 {
        self.theta[self.theta.len() - 1]
    }
    /// How often training detected divergence and rolled back.
    pub fn divergence_resets(&self) -> u64 {
        self.train.divergence_resets
    }
    /// Current multiplier of the learning rate (halved at each divergence,
    /// and capped so the damped step is at most 0.01).
    pub fn learning_rate_scale(&self) -> f32 {
        self.train.lr_scale as f32
    }

    fn net(&self) -> Net<'_> {
        Net {
            n_inputs: self.n_inputs,
            hidden: self.hidden,
            w1: self.w1(),
            b1: self.b1(),
            w2: self.w2(),
            b2: self.b2(),
        }
    }

    /// Certainty for one feature vector. Missing trailing features (a short
    /// slice) count as 0 and extra ones are ignored, so this never panics.
    pub fn predict_one(&self, x: &[f32]) -> f32 {
        if x.len() >= self.n_inputs {
            self.net().forward_one_dispatch(&x[..self.n_inputs])
        } else {
            let mut padded = vec![0.0; self.n_inputs];
            padded[..x.len()].copy_from_slice(x);
            self.net().forward_one_dispatch(&padded)
        }
    }

    /// Batched certainty over a feature-major chunk: feature `f` of voxel `i`
    /// at `x[f * n + i]`, result in `out[i]`. Single-threaded (callers split
    /// volumes into chunks across threads); see [`Mlp::predict_soa_par`].
    ///
    /// # Panics
    /// If `x.len() < n_inputs * n` or `out.len() < n` (a caller bug).
    pub fn predict_soa(&self, x: &[f32], n: usize, out: &mut [f32]) {
        check_soa(self.n_inputs, x, n, out);
        let mut scratch = vec![0.0; self.n_inputs * LANES];
        forward_soa(&self.net(), x, n, 0, &mut out[..n], &mut scratch);
    }

    /// As [`Mlp::predict_soa`], split over the rayon pool in runs of voxels.
    ///
    /// # Panics
    /// As [`Mlp::predict_soa`].
    pub fn predict_soa_par(&self, x: &[f32], n: usize, out: &mut [f32]) {
        use rayon::prelude::*;
        // 16 Ki voxels per task: ~0.1 ms of work, amortises the task overhead.
        const TASK: usize = 16 * 1024;
        check_soa(self.n_inputs, x, n, out);
        let net = self.net();
        out[..n].par_chunks_mut(TASK).enumerate().for_each_init(
            || vec![0.0; self.n_inputs * LANES],
            |scratch, (t, chunk)| forward_soa(&net, x, n, t * TASK, chunk, scratch),
        );
    }

    /// Trains for about `budget` (at least one mini-batch, checked after
    /// each mini-batch), resuming the current weights, optimiser state and
    /// epoch position. `iterations` counts completed epochs (an epoch may
    /// span calls when the set is large), `error` is the class-weighted MSE
    /// of the weights after the call (0 for an empty set), `converged` says
    /// the plateau rule of [`Mlp::train`] has been met for this set.
    pub fn try_train_step(
        &mut self,
        set: &TrainingSet,
        budget: Duration,
    ) -> Result<TrainReport, MlpError> {
        let start = Instant::now();
        self.run(set, start + budget, usize::MAX, start)
    }

    /// Trains until the plateau rule, `max_epochs` or `max_train_seconds`
    /// (see the module doc), resuming from the current weights.
    pub fn try_train(&mut self, set: &TrainingSet) -> Result<TrainReport, MlpError> {
        let start = Instant::now();
        let limit =
            Duration::try_from_secs_f64(self.params.max_train_seconds).unwrap_or(Duration::MAX);
        let deadline = start
            .checked_add(limit)
            .unwrap_or(start + Duration::from_secs(86_400));
        self.run(set, deadline, self.params.max_epochs, start)
    }

    fn run(
        &mut self,
        set: &TrainingSet,
        deadline: Instant,
        max_epochs: usize,
        start: Instant,
    ) -> Result<TrainReport, MlpError> {
        self.prepare(set)?;
        let mut report = TrainReport {
            samples: set.len(),
            ..TrainReport::default()
        };
        if set.is_empty() {
            report.elapsed = start.elapsed();
            return Ok(report);
        }
        let mut batches = 0usize;
        while report.iterations < max_epochs {
            if self.train.cursor >= self.train.perm.len() {
                self.begin_epoch();
            }
            let rolled_back = self.train_batch();
            batches += 1;
            if rolled_back {
                // The epoch restarts from the last good weights; it does not
                // count towards the plateau rule.
                report.iterations += 1;
            } else if self.train.cursor >= self.train.perm.len() {
                report.iterations += 1;
                self.end_epoch();
                if self.train.epochs_since_improvement >= self.params.patience {
                    report.converged = true;
                    break;
                }
            }
            if Instant::now() >= deadline {
                break;
            }
        }
        tracing::trace!(batches, epochs = report.iterations, "mlp training call");
        report.error = self.current_error();
        report.elapsed = start.elapsed();
        Ok(report)
    }

    /// Sanitises and transposes `set` unless it is the one already prepared;
    /// a new set starts a new epoch and resets the plateau and rollback state.
    fn prepare(&mut self, set: &TrainingSet) -> Result<(), MlpError> {
        if set.n_features != self.n_inputs {
            return Err(MlpError::FeatureMismatch {
                expected: self.n_inputs,
                found: set.n_features,
            });
        }
        let n = set.len();
        if set.x.len() != n * self.n_inputs {
            return Err(MlpError::BadSet(format!(
                "{} feature values for {} samples of {} features",
                set.x.len(),
                n,
                self.n_inputs
            )));
        }
        if u32::try_from(n).is_err() {
            return Err(MlpError::BadSet(format!("{n} samples exceed 2^32")));
        }
        let fp = set.fingerprint(set.len());
        if self.train.data.fingerprint == Some(fp) {
            return Ok(());
        }
        let f_n = self.n_inputs;
        let d = &mut self.train.data;
        d.fingerprint = Some(fp);
        d.n = n;
        d.x.clear();
        d.x.resize(f_n * n, 0.0);
        for (i, row) in set.x.chunks_exact(f_n).enumerate() {
            for (f, &v) in row.iter().enumerate() {
                d.x[f * n + i] = sanitize(v);
            }
        }
        let n_in = set.count_in();
        let n_out = n - n_in;
        let (w_in, w_out) = if n_in == 0 || n_out == 0 {
            (1.0, 1.0)
        } else {
            (
                n as f32 / (2.0 * n_in as f32),
                n as f32 / (2.0 * n_out as f32),
            )
        };
        let k = f64::from(self.params.input_noise);
        d.noise_sd = (0..f_n)
            .map(|f| {
                let col = &d.x[f * n..(f + 1) * n];
                let mean = col.iter().map(|&v| f64::from(v)).sum::<f64>() / n.max(1) as f64;
                let var = col
                    .iter()
                    .map(|&v| (f64::from(v) - mean).powi(2))
                    .sum::<f64>()
                    / n.max(1) as f64;
                (k * var.sqrt()) as f32
            })
            .collect();
        d.target = set.y.iter().map(|&y| f32::from(y != 0)).collect();
        d.weight = set
            .y
            .iter()
            .map(|&y| if y != 0 { w_in } else { w_out })
            .collect();
        self.train.perm.clear();
        self.train.cursor = 0;
        self.train.current_error = None;
        if n > 0 {
            let e = self.current_error();
            self.train.snapshot.clone_from(&self.theta);
            self.train.ref_error = e;
            self.train.best_error = e;
            self.train.epochs_since_improvement = 0;
        }
        Ok(())
    }

    fn begin_epoch(&mut self) {
        let t = &mut self.train;
        let seed = self.params.seed ^ t.epoch.wrapping_mul(0x9E37_79B9_7F4A_7C15);
        t.epoch += 1;
        let mut rng = Pcg64::seed_from_u64(seed);
        t.perm.clear();
        t.perm.extend(0..t.data.n as u32);
        t.perm.shuffle(&mut rng);
        t.cursor = 0;
    }

    /// One Adam step on the next mini-batch of the current epoch; true when
    /// it diverged and rolled back.
    fn train_batch(&mut self) -> bool {
        let (f_n, h_n) = (self.n_inputs, self.hidden);
        let t = &mut self.train;
        let end = (t.cursor + self.params.batch_size).min(t.perm.len());
        let idx = &t.perm[t.cursor..end];
        t.cursor = end;
        let b = idx.len();
        let data = &t.data;

        // Gather the batch feature-major so every loop below runs over lanes.
        let mut xb = vec![0.0f32; f_n * b];
        for f in 0..f_n {
            let src = &data.x[f * data.n..(f + 1) * data.n];
            for (dst, &i) in xb[f * b..(f + 1) * b].iter_mut().zip(idx) {
                *dst = src[i as usize];
            }
        }
        if self.params.input_noise > 0.0 {
            // One stream per (epoch, batch position): reproducible, and a
            // sample sees new noise every epoch.
            let mut rng = Pcg64::seed_from_u64(
                self.params.seed
                    ^ t.epoch.wrapping_mul(0xD1B5_4A32_D192_ED03)
                    ^ (end as u64).wrapping_mul(0x9E37_79B9_7F4A_7C15),
            );
            for f in 0..f_n {
                let sd = data.noise_sd[f];
                if sd > 0.0 {
                    for v in &mut xb[f * b..(f + 1) * b] {
                        *v += sd * standard_normal(&mut rng);
                    }
                }
            }
        }
        let tb: Vec<f32> = idx.iter().map(|&i| data.target[i as usize]).collect();
        let wb: Vec<f32> = idx.iter().map(|&i| data.weight[i as usize]).collect();

        let net = Net::from_theta(f_n, h_n, &self.theta);
        // Forward: hidden activations a[h*b + j] and the output y[j].
        let mut a = vec![0.0f32; h_n * b];
        let mut z2 = vec![net.b2; b];
        for h in 0..h_n {
            let ah = &mut a[h * b..(h + 1) * b];
            ah.fill(net.b1[h]);
            for f in 0..f_n {
                let w = net.w1[h * f_n + f];
                for (acc, &x) in ah.iter_mut().zip(&xb[f * b..(f + 1) * b]) {
                    *acc += w * x;
                }
            }
            for v in ah.iter_mut() {
                *v = sigmoid(*v);
            }
            let w2 = net.w2[h];
            for (z, &v) in z2.iter_mut().zip(ah.iter()) {
                *z += w2 * v;
            }
        }
        // Backward. dL/dz2 = weight·(y − t) for cross-entropy on a sigmoid,
        // averaged over the batch.
        let inv_b = 1.0 / b as f32;
        let d2: Vec<f32> = z2
            .iter()
            .zip(&tb)
            .zip(&wb)
            .map(|((&z, &t), &w)| w * (sigmoid(z) - t) * inv_b)
            .collect();
        let mut grad = vec![0.0f32; self.theta.len()];
        let (g_w1, rest) = grad.split_at_mut(h_n * f_n);
        let (g_b1, rest) = rest.split_at_mut(h_n);
        let (g_w2, g_b2) = rest.split_at_mut(h_n);
        g_b2[0] = sum(&d2);
        let mut d1 = vec![0.0f32; b];
        for h in 0..h_n {
            let ah = &a[h * b..(h + 1) * b];
            g_w2[h] = dot(&d2, ah);
            let w2 = net.w2[h];
            for ((d, &dz), &v) in d1.iter_mut().zip(&d2).zip(ah) {
                *d = dz * w2 * v * (1.0 - v);
            }
            g_b1[h] = sum(&d1);
            for f in 0..f_n {
                g_w1[h * f_n + f] = dot(&d1, &xb[f * b..(f + 1) * b]);
            }
        }
        self.apply_gradient(&mut grad)
    }

    fn apply_gradient(&mut self, grad: &mut [f32]) -> bool {
        let (f_n, h_n) = (self.n_inputs, self.hidden);
        let wd = self.params.weight_decay;
        if wd > 0.0 {
            let w2_start = h_n * f_n + h_n;
            for i in (0..h_n * f_n).chain(w2_start..w2_start + h_n) {
                grad[i] += wd * self.theta[i];
            }
        }
        let dwd = self.params.decoupled_weight_decay;
        let norm = grad
            .iter()
            .map(|&g| f64::from(g) * f64::from(g))
            .sum::<f64>()
            .sqrt();
        if !norm.is_finite() {
            tracing::debug!("dropping a mini-batch with a non-finite gradient");
            return false;
        }
        if norm > f64::from(GRAD_NORM_LIMIT) {
            let s = (f64::from(GRAD_NORM_LIMIT) / norm) as f32;
            grad.iter_mut().for_each(|g| *g *= s);
        }
        let p = &self.params;
        let t = &mut self.train;
        t.beta1_pow *= f64::from(p.beta1);
        t.beta2_pow *= f64::from(p.beta2);
        let step = f64::from(p.learning_rate) * t.lr_scale * (1.0 - t.beta2_pow).sqrt()
            / (1.0 - t.beta1_pow);
        let step = step as f32;
        let (b1, b2, eps) = (p.beta1, p.beta2, p.epsilon);
        let mut blown = false;
        for (((w, &g), m), v) in self
            .theta
            .iter_mut()
            .zip(grad.iter())
            .zip(t.adam_m.iter_mut())
            .zip(t.adam_v.iter_mut())
        {
            *m = b1 * *m + (1.0 - b1) * g;
            *v = b2 * *v + (1.0 - b2) * g * g;
            *w -= step * *m / (v.sqrt() + eps);
            blown |= w.is_nan() || w.abs() >= TRAIN_WEIGHT_LIMIT;
        }
        // Suspended once a divergence has damped the step size: the
        // configured step was too large for this set, so a decay tied to it
        // means nothing, and it would keep a saturated net from diverging
        // visibly (and so from being damped further).
        if dwd > 0.0 && t.lr_scale >= 1.0 {
            // Decoupled from the gradient (AdamW): Adam's per-parameter
            // normalisation would otherwise turn an L2 gradient term into a
            // decay whose strength depends on each weight's data gradient.
            // Proportional to the step size (PyTorch's AdamW), at most
            // MAX_DECAY_PER_STEP.
            let keep = 1.0 - (p.learning_rate * dwd).min(MAX_DECAY_PER_STEP);
            let w2_start = h_n * f_n + h_n;
            for i in (0..h_n * f_n).chain(w2_start..w2_start + h_n) {
                self.theta[i] *= keep;
            }
        }
        t.current_error = None;
        if blown {
            self.roll_back("a weight left the trusted range");
        }
        blown
    }

    fn end_epoch(&mut self) {
        let e = self.current_error();
        let t = &self.train;
        if !e.is_finite() || e > 1.5 * t.ref_error + 0.05 {
            self.roll_back("the training error jumped");
            return;
        }
        let t = &mut self.train;
        t.snapshot.clone_from(&self.theta);
        t.ref_error = e;
        let min_gain = (self.params.min_rel_improvement * t.best_error).max(1e-7);
        if e < t.best_error - min_gain {
            t.best_error = e;
            t.epochs_since_improvement = 0;
        } else {
            t.epochs_since_improvement += 1;
        }
    }

    /// Restores the last good weights, resets Adam and halves the step size
    /// (at most [`MAX_RECOVERY_STEP`]).
    fn roll_back(&mut self, why: &str) {
        let t = &mut self.train;
        let lr = f64::from(self.params.learning_rate);
        let step = (lr * t.lr_scale * 0.5)
            .min(MAX_RECOVERY_STEP)
            .max(MIN_RECOVERY_STEP.min(lr));
        t.lr_scale = step / lr;
        t.divergence_resets += 1;
        tracing::warn!(
            why,
            lr_scale = t.lr_scale,
            "MLP training diverged; restoring the last good weights"
        );
        if t.snapshot.len() == self.theta.len() {
            self.theta.clone_from(&t.snapshot);
        }
        t.current_error = Some(t.ref_error);
        // Start a fresh epoch so the rollback point and the epoch boundary agree.
        t.cursor = t.perm.len();
        self.reset_optimiser();
    }

    fn reset_optimiser(&mut self) {
        let t = &mut self.train;
        t.adam_m = vec![0.0; self.theta.len()];
        t.adam_v = vec![0.0; self.theta.len()];
        t.beta1_pow = 1.0;
        t.beta2_pow = 1.0;
    }

    /// Class-weighted MSE of the current weights on the prepared set.
    fn current_error(&mut self) -> f64 {
        if let Some(e) = self.train.current_error {
            return e;
        }
        let d = &self.train.data;
        if d.n == 0 {
            return 0.0;
        }
        let mut y = vec![0.0f32; d.n];
        let mut scratch = vec![0.0; self.n_inputs * LANES];
        let net = Net::from_theta(self.n_inputs, self.hidden, &self.theta);
        forward_soa(&net, &d.x, d.n, 0, &mut y, &mut scratch);
        let (mut se, mut ws) = (0.0f64, 0.0f64);
        for ((&y, &t), &w) in y.iter().zip(&d.target).zip(&d.weight) {
            let r = f64::from(y - t);
            se += f64::from(w) * r * r;
            ws += f64::from(w);
        }
        let e = se / ws;
        self.train.current_error = Some(e);
        e
    }
}

impl Classifier for Mlp {
    fn n_inputs(&self) -> usize {
        self.n_inputs
    }
    fn predict_one(&self, x: &[f32]) -> f32 {
        Mlp::predict_one(self, x)
    }
    fn predict_soa(&self, x: &[f32], n: usize, out: &mut [f32]) {
        Mlp::predict_soa(self, x, n, out)
    }
    /// A set that does not fit the network is logged and skipped (empty report).
    fn train_step(&mut self, set: &TrainingSet, budget: Duration) -> TrainReport {
        self.try_train_step(set, budget).unwrap_or_else(|e| {
            tracing::error!("MLP training skipped: {e}");
            TrainReport::default()
        })
    }
    fn train(&mut self, set: &TrainingSet) -> TrainReport {
        self.try_train(set).unwrap_or_else(|e| {
            tracing::error!("MLP training skipped: {e}");
            TrainReport::default()
        })
    }
}

/// The serialised form.
#[derive(Serialize, Deserialize)]
struct MlpFile {
    n_inputs: usize,
    hidden: usize,
    w1: Vec<f32>,
    b1: Vec<f32>,
    w2: Vec<f32>,
    b2: f32,
    #[serde(default)]
    params: MlpParams,
}

impl Serialize for Mlp {
    fn serialize<S: serde::Serializer>(&self, s: S) -> Result<S::Ok, S::Error> {
        MlpFile {
            n_inputs: self.n_inputs,
            hidden: self.hidden,
            w1: self.w1().to_vec(),
            b1: self.b1().to_vec(),
            w2: self.w2().to_vec(),
            b2: self.b2(),
            params: self.params.clone(),
        }
        .serialize(s)
    }
}

impl<'de> Deserialize<'de> for Mlp {
    fn deserialize<D: serde::Deserializer<'de>>(d: D) -> Result<Mlp, D::Error> {
        let f = MlpFile::deserialize(d)?;
        if f.b1.len() != f.hidden {
            return Err(serde::de::Error::custom(MlpError::WrongLength {
                what: "b1",
                expected: f.hidden,
                found: f.b1.len(),
            }));
        }
        Mlp::from_weights(f.n_inputs, &f.w1, &f.b1, &f.w2, f.b2, f.params)
            .map_err(serde::de::Error::custom)
    }
}

fn check_inputs(n_inputs: usize) -> Result<(), MlpError> {
    if n_inputs == 0 {
        return Err(MlpError::NoInputs);
    }
    if n_inputs > MAX_INPUTS {
        return Err(MlpError::TooLarge {
            what: "n_inputs",
            value: n_inputs,
            limit: MAX_INPUTS,
        });
    }
    Ok(())
}

fn n_params(n_inputs: usize, hidden: usize) -> usize {
    hidden * n_inputs + 2 * hidden + 1
}

fn check_soa(n_inputs: usize, x: &[f32], n: usize, out: &[f32]) {
    let need = n_inputs.checked_mul(n);
    assert!(
        need.is_some_and(|need| x.len() >= need) && out.len() >= n,
        "predict_soa: {n_inputs} inputs × {n} voxels need {need:?} values and {n} outputs, \
         got {} and {}",
        x.len(),
        out.len()
    );
}

/// NaN → 0, otherwise clamped to ±INPUT_LIMIT (so ±Inf become finite).
#[allow(clippy::manual_clamp)] // `clamp` would keep NaN; it is replaced below
#[inline(always)]
fn sanitize(v: f32) -> f32 {
    let c = v.max(-INPUT_LIMIT).min(INPUT_LIMIT);
    if v.is_nan() {
        0.0
    } else {
        c
    }
}

/// One N(0, 1) draw (Box–Muller; the second value is discarded for
/// simplicity, the cost is negligible next to the forward pass).
fn standard_normal(rng: &mut Pcg64) -> f32 {
    let u1: f32 = 1.0 - rng.random::<f32>(); // (0, 1]: ln is finite
    let u2: f32 = rng.random();
    (-2.0 * u1.ln()).sqrt() * (std::f32::consts::TAU * u2).cos()
}

/// Sum with 8 independent partial sums: vectorises, where a sequential f32
/// sum cannot be reordered by the compiler.
fn sum(a: &[f32]) -> f32 {
    let mut acc = [0.0f32; 8];
    let mut chunks = a.chunks_exact(8);
    for c in &mut chunks {
        for (s, &v) in acc.iter_mut().zip(c) {
            *s += v;
        }
    }
    chunks.remainder().iter().sum::<f32>() + acc.iter().sum::<f32>()
}

fn dot(a: &[f32], b: &[f32]) -> f32 {
    let mut acc = [0.0f32; 8];
    let mut ca = a.chunks_exact(8);
    let mut cb = b.chunks_exact(8);
    for (x, y) in (&mut ca).zip(&mut cb) {
        for ((s, &u), &v) in acc.iter_mut().zip(x).zip(y) {
            *s += u * v;
        }
    }
    let tail: f32 = ca
        .remainder()
        .iter()
        .zip(cb.remainder())
        .map(|(u, v)| u * v)
        .sum();
    tail + acc.iter().sum::<f32>()
}

/// Borrowed view of the weights for the kernels.
#[derive(Clone, Copy)]
struct Net<'a> {
    n_inputs: usize,
    hidden: usize,
    w1: &'a [f32],
    b1: &'a [f32],
    w2: &'a [f32],
    b2: f32,
}

impl<'a> Net<'a> {
    fn from_theta(n_inputs: usize, hidden: usize, theta: &'a [f32]) -> Net<'a> {
        let (w1, rest) = theta.split_at(hidden * n_inputs);
        let (b1, rest) = rest.split_at(hidden);
        let (w2, b2) = rest.split_at(hidden);
        Net {
            n_inputs,
            hidden,
            w1,
            b1,
            w2,
            b2: b2[0],
        }
    }

    /// The scalar reference; `x.len() == n_inputs`. Same operation order as
    /// the lane loops in `soa_body`, hence bit-identical results.
    #[inline(always)]
    fn forward_one<const FUSED: bool>(&self, x: &[f32]) -> f32 {
        let mut o = self.b2;
        for h in 0..self.hidden {
            let row = &self.w1[h * self.n_inputs..(h + 1) * self.n_inputs];
            let mut acc = self.b1[h];
            for (&w, &v) in row.iter().zip(x) {
                acc = madd::<FUSED>(w, sanitize(v), acc);
            }
            o = madd::<FUSED>(self.w2[h], sigmoid_with::<FUSED>(acc), o);
        }
        sigmoid_with::<FUSED>(o)
    }

    /// Scalar forward pass with the arithmetic variant this CPU's batched
    /// kernel uses (fused where the hardware has FMA).
    fn forward_one_dispatch(&self, x: &[f32]) -> f32 {
        if fastmath::fma_available() {
            forward_one_fused(self, x)
        } else {
            self.forward_one::<false>(x)
        }
    }
}

#[multiversion(targets("x86_64+fma", "aarch64+neon"))]
fn forward_one_fused<'a>(net: &Net<'a>, x: &[f32]) -> f32 {
    net.forward_one::<true>(x)
}

/// Voxel `i` (0..out.len()) has feature `f` at `x[f * stride + start + i]`.
/// `scratch` holds `n_inputs * LANES` values.
fn forward_soa(
    net: &Net<'_>,
    x: &[f32],
    stride: usize,
    start: usize,
    out: &mut [f32],
    scratch: &mut [f32],
) {
    if fastmath::fma_available() {
        soa_fused(net, x, stride, start, out, scratch);
    } else {
        soa_plain(net, x, stride, start, out, scratch);
    }
}

// `multiversion` compiles each of these once per target and picks one at run
// time; the `#[inline(always)]` body and math inherit the target's features.
// The fused kernel is only called where the CPU has FMA; its targets all have
// it (the default build of it exists but is never selected).
#[multiversion(targets(
    "x86_64+avx512f+avx512vl+avx2+fma+avx",
    "x86_64+avx2+fma+avx",
    "aarch64+neon"
))]
fn soa_fused<'a>(
    net: &Net<'a>,
    x: &[f32],
    stride: usize,
    start: usize,
    out: &mut [f32],
    scratch: &mut [f32],
) {
    soa_body::<true>(net, x, stride, start, out, scratch);
}

// CPUs without FMA: AVX (Sandy/Ivy Bridge) or the SSE2 baseline.
#[multiversion(targets("x86_64+avx", "x86_64+sse4.1"))]
fn soa_plain<'a>(
    net: &Net<'a>,
    x: &[f32],
    stride: usize,
    start: usize,
    out: &mut [f32],
    scratch: &mut [f32],
) {
    soa_body::<false>(net, x, stride, start, out, scratch);
}

#[inline(always)]
fn soa_body<const FUSED: bool>(
    net: &Net<'_>,
    x: &[f32],
    stride: usize,
    start: usize,
    out: &mut [f32],
    scratch: &mut [f32],
) {
    let (n_inputs, w1, b1, w2) = (net.n_inputs, net.w1, net.b1, net.w2);
    let scratch = &mut scratch[..n_inputs * LANES];
    let mut blocks = out.chunks_exact_mut(LANES);
    let mut base = start;
    for ob in &mut blocks {
        // Sanitise the block's inputs once instead of once per hidden unit.
        for (f, dst) in scratch.chunks_exact_mut(LANES).enumerate() {
            let src = &x[f * stride + base..f * stride + base + LANES];
            for (d, &s) in dst.iter_mut().zip(src) {
                *d = sanitize(s);
            }
        }
        let mut o = [net.b2; LANES];
        for h in 0..net.hidden {
            let mut acc = [b1[h]; LANES];
            let row = &w1[h * n_inputs..(h + 1) * n_inputs];
            for (&w, xs) in row.iter().zip(scratch.chunks_exact(LANES)) {
                for (a, &v) in acc.iter_mut().zip(xs) {
                    *a = madd::<FUSED>(w, v, *a);
                }
            }
            let wo = w2[h];
            for (o, &a) in o.iter_mut().zip(acc.iter()) {
                *o = madd::<FUSED>(wo, sigmoid_with::<FUSED>(a), *o);
            }
        }
        for (d, &o) in ob.iter_mut().zip(o.iter()) {
            *d = sigmoid_with::<FUSED>(o);
        }
        base += LANES;
    }
    // Tail: the scalar path (same arithmetic, so the same results).
    let tail = blocks.into_remainder();
    let row = &mut scratch[..n_inputs];
    for (i, d) in tail.iter_mut().enumerate() {
        for (f, r) in row.iter_mut().enumerate() {
            *r = x[f * stride + base + i];
        }
        *d = net.forward_one::<FUSED>(row);
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn layout_accessors_partition_the_parameters() {
        let m = Mlp::new(3, MlpParams::default()).unwrap();
        let total = m.w1().len() + m.b1().len() + m.w2().len() + 1;
        assert_eq!(total, m.parameters().len());
        assert_eq!(m.w1().len(), 8 * 3);
        assert_eq!(m.b2(), *m.parameters().last().unwrap());
    }

    /// The public tests see only this CPU's variant; check the other one here.
    /// Tolerance 0: same operations in the same order (module doc).
    #[test]
    fn both_arithmetic_variants_agree_between_batched_and_scalar() {
        let m = Mlp::new(5, MlpParams::default()).unwrap();
        let net = m.net();
        let n = LANES * 3 + 7;
        let x: Vec<f32> = (0..5 * n)
            .map(|i| ((i * 37) % 101) as f32 / 50.0 - 0.5)
            .collect();
        let mut scratch = vec![0.0; 5 * LANES];
        for fused in [false, true] {
            let mut out = vec![0.0; n];
            if fused {
                soa_body::<true>(&net, &x, n, 0, &mut out, &mut scratch);
            } else {
                soa_body::<false>(&net, &x, n, 0, &mut out, &mut scratch);
            }
            for (i, &o) in out.iter().enumerate() {
                let v: Vec<f32> = (0..5).map(|f| x[f * n + i]).collect();
                let one = if fused {
                    net.forward_one::<true>(&v)
                } else {
                    net.forward_one::<false>(&v)
                };
                assert_eq!(o.to_bits(), one.to_bits(), "fused {fused}, voxel {i}");
            }
        }
    }

    #[test]
    fn fingerprint_sees_label_changes() {
        let mut s = TrainingSet::new(2);
        s.push(&[0.1, 0.2], true);
        s.push(&[0.3, 0.4], false);
        let a = s.fingerprint(s.len());
        s.y[0] = 0;
        assert_ne!(a, s.fingerprint(s.len()));
    }
}
