//! RBF-kernel C-SVC: an SMO trainer (libsvm's algorithm), a model with full
//! precision serde, Platt-scaled certainties and a fast batched decision.
//!
//! * Training ([`SvmModel::fit`]): SMO with second-order working-set selection
//!   (Fan, Chen & Lin 2005), an LRU kernel-column cache under a byte budget,
//!   libsvm's stopping rule (maximal violating pair < `eps`, default 1e-3),
//!   libsvm's shrinking heuristic (optional, on by default) and an iteration
//!   guard.
//! * Kernel: K(a, b) = exp(−γ‖a − b‖²); γ = [`Gamma::Scale`] resolves to
//!   1 / (n_features · var(X)) over all feature values, as scikit-learn does,
//!   or 1 / n_features when that variance is 0 (scikit-learn uses 1 there).
//! * Class weights ([`ClassWeight`], default `Balanced`): each sample's α is
//!   bounded by C·n/(2·n_class), scikit-learn's `class_weight='balanced'`
//!   (libsvm's per-class `-w`), so the class with less paint is not
//!   sacrificed to the other's margin violations; `Unweighted` (one C for
//!   all, what the scikit-learn fixtures use) remains available. Paint is
//!   rarely balanced (thin tissues get few voxels). The solver is libsvm's
//!   with per-variable bounds C_i (clipping, shrinking and ρ use each
//!   sample's own bound). Measured (Dice, default C = 1, balanced vs
//!   unweighted): Colin27 with the acceptance test's 78 strokes 0.9405 vs
//!   0.9368 (mean of 4 stroke seeds); scalar phantom 64³ 0.815 vs 0.793,
//!   96³ 0.854 vs 0.844, 128³ 0.951 vs 0.949; support vectors 0–10 % more
//!   (e.g. 233 vs 220 at 96³), so classification cost barely changes.
//! * Labels: `y = 1` ("in") is the positive class; the decision is
//!   f(x) = Σ αᵢyᵢ K(sᵢ, x) + b, positive for "in".
//! * Certainty: P(in | f) = 1 / (1 + exp(−s·f)), Platt scaling with the offset
//!   fixed at 0 so that certainty > 0.5 ⇔ f > 0 (see `platt.rs`).
//! * One-class data (all labels equal) gives a constant model with no support
//!   vectors whose certainty is exactly 1 ("in") or 0 ("out"); so does an empty
//!   training set (constant "out").
//! * [`SvmModel::decision_one`] is the f64 reference (direct ‖x − s‖²);
//!   [`SvmModel::predict_soa`] is the fast f32 path (see `fast.rs`:
//!   expanded-form distances in register blocks of 16 voxels × 8 SVs, a
//!   private vectorisable exp2, AVX-512/AVX2 chosen at run time).
//! * As a [`Classifier`], [`Svm`] retrains globally when the samples change,
//!   warm-started from the previous α and interruptible at the time budget.

mod fast;
mod platt;
mod smo;

use std::time::{Duration, Instant};

use serde::{Deserialize, Serialize};
use thiserror::Error;

use super::{Classifier, TrainReport, TrainingSet};
use fast::{FastDecision, HALF_DOWN, HALF_UP};

/// Platt slope of constant models: certainty saturates to exactly 0 or 1.
const CONSTANT_SLOPE: f64 = 1e3;

/// Largest magnitude a model (trained or loaded) may have for γ, the bias,
/// the coefficients and the Platt slope. The fast paths hold them in f32
/// (max 3.4e38) and multiply them by O(1…100) factors (−γ log2 e ‖x − s‖²,
/// s·f·log2 e, Σ αᵢyᵢ over thousands of vectors); 1e30 leaves eight orders
/// of magnitude of headroom, so no product overflows to ±Inf and
/// 0 · Inf = NaN cannot arise. Anything larger is a corrupt file or a typo.
pub const MAX_MAGNITUDE: f64 = 1e30;
/// Largest C and γ accepted as training parameters: trained coefficients
/// reach C·n/2 and the bias about C·n, so 1e20 keeps models of up to 1e9
/// samples within [`MAX_MAGNITUDE`] (and so loadable). `Gamma::Scale` is
/// capped at the same value.
pub const MAX_PARAM: f64 = 1e20;
/// Largest support-vector component accepted in a model file. Support
/// vectors are training features (normalised to [−0.5, 1.5], positions
/// O(1)); beyond 1e6 (the MLP's input clamp) ‖x − c‖² in the expanded form
/// could overflow f32 and give −Inf + Inf = NaN in the exponent.
pub const MAX_SUPPORT_VALUE: f32 = 1e6;

#[derive(Debug, Error, Clone, PartialEq)]
pub enum SvmError {
    #[error("SVM parameter {name} must be finite and > 0, got {value}")]
    InvalidParam { name: &'static str, value: f64 },
    #[error("SVM parameter {name} = {value:e} exceeds the limit {MAX_PARAM:e}")]
    TooLarge { name: &'static str, value: f64 },
    #[error("training set has {got} features per sample, the classifier expects {expected}")]
    FeatureMismatch { expected: usize, got: usize },
    #[error(
        "training set is inconsistent: {x_len} feature values for {n} samples of {n_features}"
    )]
    BadTrainingSet {
        x_len: usize,
        n: usize,
        n_features: usize,
    },
    #[error("an SVM needs at least one feature")]
    NoFeatures,
    #[error("training sample {index} has a non-finite feature")]
    NonFinite { index: usize },
    #[error("invalid SVM model: {0}")]
    InvalidModel(String),
}

/// Kernel width γ.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize, Default)]
#[serde(rename_all = "snake_case")]
pub enum Gamma {
    /// 1 / (n_features · var(X)) (scikit-learn's `gamma='scale'`).
    #[default]
    Scale,
    Value(f64),
}

/// Per-class scaling of the box constraint C.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize, Default)]
#[serde(rename_all = "snake_case")]
pub enum ClassWeight {
    /// Every sample's α ≤ C (libsvm without `-w`, scikit-learn's
    /// `class_weight=None`).
    Unweighted,
    /// α ≤ C·n / (2·n_class) for a sample of that class (scikit-learn's
    /// `class_weight='balanced'`, libsvm's `-w1 … -w-1 …`): each class's
    /// samples can pull on the decision with the same total weight whatever
    /// the paint ratio.
    #[default]
    Balanced,
}

impl ClassWeight {
    /// (C for "in", C for "out") given `n_in` of `n` samples "in".
    pub fn bounds(self, c: f64, n_in: usize, n: usize) -> (f64, f64) {
        let n_out = n.saturating_sub(n_in);
        match self {
            ClassWeight::Balanced if n_in > 0 && n_out > 0 => (
                c * n as f64 / (2.0 * n_in as f64),
                c * n as f64 / (2.0 * n_out as f64),
            ),
            _ => (c, c),
        }
    }
}

/// Training parameters.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default)]
pub struct SvmParams {
    /// Box constraint C (penalty on margin violations), scaled per class by
    /// `class_weight`.
    pub c: f64,
    pub class_weight: ClassWeight,
    pub gamma: Gamma,
    /// SMO stopping tolerance on the maximal violating pair (libsvm's `-e`).
    pub eps: f64,
    /// Kernel-column cache budget in bytes (at least two columns are kept).
    pub cache_bytes: usize,
    /// Iteration guard; `None` = max(100 000, 100·n) capped at 10⁷.
    pub max_iter: Option<usize>,
    /// libsvm's shrinking heuristic (same solution, fewer operations per
    /// iteration once many α sit at a bound).
    pub shrinking: bool,
}

impl Default for SvmParams {
    fn default() -> SvmParams {
        SvmParams {
            c: 1.0,
            class_weight: ClassWeight::Balanced,
            gamma: Gamma::Scale,
            eps: 1e-3,
            cache_bytes: 256 << 20,
            max_iter: None,
            shrinking: true,
        }
    }
}

impl SvmParams {
    pub fn validate(&self) -> Result<(), SvmError> {
        let check = |name, value: f64| {
            if value.is_finite() && value > 0.0 {
                Ok(())
            } else {
                Err(SvmError::InvalidParam { name, value })
            }
        };
        let bounded = |name, value: f64| {
            check(name, value)?;
            if value <= MAX_PARAM {
                Ok(())
            } else {
                Err(SvmError::TooLarge { name, value })
            }
        };
        bounded("C", self.c)?;
        check("eps", self.eps)?;
        if let Gamma::Value(g) = self.gamma {
            bounded("gamma", g)?;
        }
        check("cache_bytes", self.cache_bytes as f64)?;
        Ok(())
    }

    fn max_iter_for(&self, n: usize) -> usize {
        self.max_iter
            .unwrap_or_else(|| n.saturating_mul(100).clamp(100_000, 10_000_000))
    }
}

/// γ = 1 / (n_features · var(X)) over all values (two-pass, f64), or
/// 1 / n_features when the variance is 0; at most [`MAX_PARAM`].
pub fn gamma_scale(x: &[f32], n_features: usize) -> f64 {
    let nf = n_features.max(1) as f64;
    if x.is_empty() {
        return 1.0 / nf;
    }
    let mean = x.iter().map(|&v| f64::from(v)).sum::<f64>() / x.len() as f64;
    let var = x
        .iter()
        .map(|&v| (f64::from(v) - mean).powi(2))
        .sum::<f64>()
        / x.len() as f64;
    let g = 1.0 / (nf * var);
    if var > 0.0 && g.is_finite() {
        g.min(MAX_PARAM)
    } else {
        1.0 / nf
    }
}

/// What one fit did, besides the model.
#[derive(Debug, Clone)]
pub struct FitInfo {
    pub iterations: usize,
    /// SMO met its stopping rule (false: iteration guard or deadline).
    pub converged: bool,
    /// Fraction of training samples on the wrong side of the decision.
    pub train_error: f64,
    /// α for every training sample (0 ≤ α ≤ its class's C), for warm starts.
    pub alpha: Vec<f64>,
    pub cache_hits: u64,
    pub cache_misses: u64,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
struct SvmModelData {
    n_features: usize,
    gamma: f64,
    /// Row-major, `n_support × n_features`.
    support_vectors: Vec<f32>,
    /// αᵢyᵢ per support vector.
    dual_coef: Vec<f64>,
    /// b = −ρ: f(x) = Σ αᵢyᵢ K(sᵢ, x) + b.
    bias: f64,
    /// s in P(in | f) = 1 / (1 + exp(−s f)).
    platt_slope: f64,
}

/// A trained RBF C-SVC. Serialises its parameters with full precision (f64
/// shortest round-trip; support vectors as f32); the fast-path tables are
/// rebuilt on load, after validation.
#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(try_from = "SvmModelData", into = "SvmModelData")]
pub struct SvmModel {
    data: SvmModelData,
    fast: FastDecision,
}

impl PartialEq for SvmModel {
    fn eq(&self, other: &SvmModel) -> bool {
        self.data == other.data
    }
}

impl From<SvmModel> for SvmModelData {
    fn from(m: SvmModel) -> SvmModelData {
        m.data
    }
}

impl TryFrom<SvmModelData> for SvmModel {
    type Error = SvmError;
    fn try_from(d: SvmModelData) -> Result<SvmModel, SvmError> {
        let bad = |m: String| Err(SvmError::InvalidModel(m));
        if d.n_features == 0 && !d.dual_coef.is_empty() {
            return bad("support vectors with 0 features".into());
        }
        if d.support_vectors.len() != d.dual_coef.len().saturating_mul(d.n_features) {
            return bad(format!(
                "{} support-vector values for {} coefficients of {} features",
                d.support_vectors.len(),
                d.dual_coef.len(),
                d.n_features
            ));
        }
        if !(d.gamma.is_finite() && d.gamma > 0.0) {
            return bad(format!("gamma {} is not finite and > 0", d.gamma));
        }
        if !(d.platt_slope.is_finite() && d.platt_slope > 0.0) {
            return bad(format!(
                "Platt slope {} is not finite and > 0",
                d.platt_slope
            ));
        }
        if !d.bias.is_finite()
            || d.dual_coef.iter().any(|c| !c.is_finite())
            || d.support_vectors.iter().any(|v| !v.is_finite())
        {
            return bad("non-finite bias, coefficient or support vector".into());
        }
        if d.support_vectors
            .iter()
            .any(|v| v.abs() > MAX_SUPPORT_VALUE)
        {
            return bad(format!(
                "a support-vector component exceeds {MAX_SUPPORT_VALUE:e} in magnitude"
            ));
        }
        let too_large = |v: f64| v.abs() > MAX_MAGNITUDE;
        if too_large(d.gamma)
            || too_large(d.platt_slope)
            || too_large(d.bias)
            || d.dual_coef.iter().any(|&c| too_large(c))
        {
            return bad(format!(
                "gamma, Platt slope, bias or a coefficient exceeds {MAX_MAGNITUDE:e} in magnitude"
            ));
        }
        Ok(SvmModel::from_data(d))
    }
}

impl SvmModel {
    fn from_data(data: SvmModelData) -> SvmModel {
        let fast = FastDecision::new(
            data.n_features,
            &data.support_vectors,
            &data.dual_coef,
            data.gamma,
            data.bias,
        );
        SvmModel { data, fast }
    }

    /// A model without support vectors that answers `label_in` everywhere
    /// (certainty exactly 1 or 0).
    pub fn constant(n_features: usize, label_in: bool, gamma: f64) -> SvmModel {
        SvmModel::from_data(SvmModelData {
            n_features,
            gamma: if gamma.is_finite() && gamma > 0.0 {
                gamma
            } else {
                1.0
            },
            support_vectors: Vec::new(),
            dual_coef: Vec::new(),
            bias: if label_in { 1.0 } else { -1.0 },
            platt_slope: CONSTANT_SLOPE,
        })
    }

    /// A model from its parts (αᵢyᵢ per row-major support vector), validated
    /// like a loaded model file: for reduced models built outside SMO.
    pub fn from_parts(
        n_features: usize,
        gamma: f64,
        support_vectors: Vec<f32>,
        dual_coef: Vec<f64>,
        bias: f64,
        platt_slope: f64,
    ) -> Result<SvmModel, SvmError> {
        SvmModel::try_from(SvmModelData {
            n_features,
            gamma,
            support_vectors,
            dual_coef,
            bias,
            platt_slope,
        })
    }

    /// Trains on `set` until SMO's stopping rule.
    pub fn fit(set: &TrainingSet, params: &SvmParams) -> Result<(SvmModel, FitInfo), SvmError> {
        SvmModel::fit_warm(set, params, None, None)
    }

    /// Trains on `set`, starting from `init_alpha` (one α per sample, feasible:
    /// 0 ≤ αᵢ ≤ Cᵢ (the class's bound, see [`ClassWeight`]) and Σ αᵢyᵢ = 0,
    /// e.g. a previous solution padded with zeros;
    /// an infeasible or mis-sized one is ignored) and stopping early at `deadline` (the model is then built from the
    /// current, feasible but unconverged α).
    pub fn fit_warm(
        set: &TrainingSet,
        params: &SvmParams,
        init_alpha: Option<&[f64]>,
        deadline: Option<Instant>,
    ) -> Result<(SvmModel, FitInfo), SvmError> {
        params.validate()?;
        let nf = set.n_features;
        if nf == 0 {
            return Err(SvmError::NoFeatures);
        }
        let n = set.y.len();
        if set.x.len() != n.saturating_mul(nf) {
            return Err(SvmError::BadTrainingSet {
                x_len: set.x.len(),
                n,
                n_features: nf,
            });
        }
        if let Some(index) = (0..n).find(|&i| set.row(i).iter().any(|v| !v.is_finite())) {
            return Err(SvmError::NonFinite { index });
        }
        let gamma = match params.gamma {
            Gamma::Scale => gamma_scale(&set.x, nf),
            Gamma::Value(g) => g,
        };
        let n_in = set.count_in();
        if n_in == 0 || n_in == n {
            let info = FitInfo {
                iterations: 0,
                converged: true,
                train_error: 0.0,
                alpha: vec![0.0; n],
                cache_hits: 0,
                cache_misses: 0,
            };
            return Ok((SvmModel::constant(nf, n_in > 0, gamma), info));
        }

        let y: Vec<f64> = set
            .y
            .iter()
            .map(|&v| if v == 1 { 1.0 } else { -1.0 })
            .collect();
        let (c_pos, c_neg) = params.class_weight.bounds(params.c, n_in, n);
        let bound = |yi: f64| if yi > 0.0 { c_pos } else { c_neg };
        // A warm start must be feasible (the pairwise SMO updates keep it so);
        // anything else starts cold. With balanced weights added samples
        // change the bounds, so a previous solution is scaled down by one
        // common factor until it fits (that keeps Σ αᵢyᵢ = 0).
        let init_alpha: Option<Vec<f64>> = init_alpha
            .filter(|a| {
                a.len() == n
                    && a.iter().all(|&v| v.is_finite() && v >= 0.0)
                    && a.iter().zip(&y).map(|(a, y)| a * y).sum::<f64>().abs()
                        <= 1e-9 * c_pos.max(c_neg) * n as f64
            })
            .map(|a| {
                let s = a
                    .iter()
                    .zip(&y)
                    .filter(|&(&v, _)| v > 0.0)
                    .map(|(&v, &yi)| bound(yi) / v)
                    .fold(1.0f64, f64::min);
                a.iter()
                    .zip(&y)
                    .map(|(&v, &yi)| (v * s).min(bound(yi)))
                    .collect()
            });
        let kernel = smo::RbfKernel::new(&set.x, nf, gamma);
        let cfg = smo::SmoConfig {
            c_pos,
            c_neg,
            eps: params.eps,
            max_iter: params.max_iter_for(n),
            cache_bytes: params.cache_bytes,
            deadline,
            shrinking: params.shrinking,
        };
        let sol = smo::solve(&kernel, &y, init_alpha.as_deref(), &cfg);

        let mut support_vectors = Vec::new();
        let mut dual_coef = Vec::new();
        for (i, (&a, &yi)) in sol.alpha.iter().zip(&y).enumerate() {
            if a > 0.0 {
                support_vectors.extend_from_slice(set.row(i));
                dual_coef.push(a * yi);
            }
        }
        let positive: Vec<bool> = y.iter().map(|&v| v > 0.0).collect();
        let wrong = sol
            .train_decision
            .iter()
            .zip(&positive)
            .filter(|&(&f, &p)| (f > 0.0) != p)
            .count();
        let platt_slope = platt::fit_slope(&sol.train_decision, &positive);
        let model = SvmModel::from_data(SvmModelData {
            n_features: nf,
            gamma,
            support_vectors,
            dual_coef,
            bias: -sol.rho,
            platt_slope,
        });
        let info = FitInfo {
            iterations: sol.iterations,
            converged: sol.stop == smo::Stop::Converged,
            train_error: wrong as f64 / n as f64,
            alpha: sol.alpha,
            cache_hits: sol.cache_hits,
            cache_misses: sol.cache_misses,
        };
        Ok((model, info))
    }

    pub fn n_features(&self) -> usize {
        self.data.n_features
    }
    pub fn n_support(&self) -> usize {
        self.data.dual_coef.len()
    }
    /// Row-major `n_support × n_features`.
    pub fn support_vectors(&self) -> &[f32] {
        &self.data.support_vectors
    }
    /// αᵢyᵢ per support vector (positive for "in" samples).
    pub fn dual_coef(&self) -> &[f64] {
        &self.data.dual_coef
    }
    pub fn gamma(&self) -> f64 {
        self.data.gamma
    }
    /// b in f(x) = Σ αᵢyᵢ K(sᵢ, x) + b (libsvm's −ρ, scikit-learn's `intercept_`).
    pub fn bias(&self) -> f64 {
        self.data.bias
    }
    /// s in certainty = 1 / (1 + exp(−s·f)).
    pub fn platt_slope(&self) -> f64 {
        self.data.platt_slope
    }

    /// Reference decision value in f64 with the direct form ‖x − s‖².
    ///
    /// # Panics
    /// If `x.len() != n_features()`.
    pub fn decision_one(&self, x: &[f32]) -> f64 {
        let nf = self.data.n_features;
        assert_eq!(x.len(), nf, "feature vector length");
        let g = self.data.gamma;
        let mut f = self.data.bias;
        for (s, &c) in self
            .data
            .support_vectors
            .chunks_exact(nf.max(1))
            .zip(&self.data.dual_coef)
        {
            let d2: f64 = s
                .iter()
                .zip(x)
                .map(|(&a, &b)| (f64::from(a) - f64::from(b)).powi(2))
                .sum();
            f += c * (-g * d2).exp();
        }
        f
    }

    /// Whether the fast paths (CPU batch and GPU) use the direct distance
    /// form because γ is too large for the expanded one (see `fast.rs`).
    pub fn direct_distance(&self) -> bool {
        self.fast.direct()
    }

    /// Certainty for a decision value: 1/(1 + exp(−s·f)) with
    /// certainty > 0.5 ⇔ f > 0, exactly 0.5 at f = 0, and 0 for NaN.
    pub fn certainty(&self, f: f64) -> f32 {
        let p = (1.0 / (1.0 + (-self.data.platt_slope * f).exp())) as f32;
        if f > 0.0 {
            p.max(HALF_UP)
        } else if f < 0.0 {
            p.min(HALF_DOWN)
        } else if f == 0.0 {
            0.5
        } else {
            0.0
        }
    }

    fn check_soa(&self, x: &[f32], n: usize, out: &[f32]) {
        assert!(
            x.len() >= n.saturating_mul(self.data.n_features) && out.len() >= n,
            "SoA buffers too short: {} values and {} outputs for {n} voxels of {} features",
            x.len(),
            out.len(),
            self.data.n_features
        );
    }

    /// Fast f32 decision values for `n` feature-major voxels
    /// (`x[f * n + i]`); see `fast.rs` for the accuracy.
    ///
    /// # Panics
    /// If `x.len() < n_features · n` or `out.len() < n`.
    pub fn decision_soa(&self, x: &[f32], n: usize, out: &mut [f32]) {
        self.check_soa(x, n, out);
        self.fast.run(x, n, out, None);
    }

    /// Fast certainties for `n` feature-major voxels.
    ///
    /// # Panics
    /// If `x.len() < n_features · n` or `out.len() < n`.
    pub fn predict_soa(&self, x: &[f32], n: usize, out: &mut [f32]) {
        self.check_soa(x, n, out);
        self.fast.run(x, n, out, Some(self.data.platt_slope));
    }
}

/// Where the last training left off, for resuming and warm starts.
#[derive(Debug, Clone)]
struct TrainState {
    len: usize,
    fingerprint: u64,
    alpha: Vec<f64>,
    converged: bool,
    train_error: f64,
}

/// The SVM as a [`Classifier`]. SVM training is global: `train_step` retrains
/// on the whole set whenever it changed, warm-started from the previous α
/// when the new set extends the old one (appended samples start at α = 0),
/// and stops at the time budget; a later call on the same set resumes from
/// where it stopped. Samples with non-finite features are skipped.
/// Serialises its parameters and model; the solver state is not saved (a
/// loaded SVM's next training starts cold).
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct Svm {
    params: SvmParams,
    model: SvmModel,
    #[serde(skip)]
    state: Option<TrainState>,
}

impl Svm {
    /// An untrained SVM (certainty 0 everywhere) for `n_inputs` features.
    pub fn new(n_inputs: usize, params: SvmParams) -> Result<Svm, SvmError> {
        params.validate()?;
        if n_inputs == 0 {
            return Err(SvmError::NoFeatures);
        }
        Ok(Svm {
            params,
            model: SvmModel::constant(n_inputs, false, 1.0),
            state: None,
        })
    }

    /// Wraps a trained (e.g. loaded) model; the next training starts cold.
    pub fn from_model(model: SvmModel, params: SvmParams) -> Result<Svm, SvmError> {
        params.validate()?;
        Ok(Svm {
            params,
            model,
            state: None,
        })
    }

    pub fn model(&self) -> &SvmModel {
        &self.model
    }
    pub fn params(&self) -> &SvmParams {
        &self.params
    }

    fn run(&mut self, set: &TrainingSet, deadline: Option<Instant>) -> TrainReport {
        let start = Instant::now();
        let nf = self.model.n_features();
        let failed = |samples| TrainReport {
            iterations: 0,
            error: 1.0,
            elapsed: start.elapsed(),
            converged: false,
            samples,
        };
        if set.n_features != nf {
            tracing::error!(
                "{}",
                SvmError::FeatureMismatch {
                    expected: nf,
                    got: set.n_features
                }
            );
            return failed(set.len());
        }
        let n_rows = set.y.len().min(set.x.len() / nf.max(1));
        let mut clean = TrainingSet::new(nf);
        for i in 0..n_rows {
            let row = set.row(i);
            if row.iter().all(|v| v.is_finite()) {
                clean.push(row, set.y[i] == 1);
            }
        }
        let n = clean.len();
        let fp = clean.fingerprint(n);
        let init: Option<Vec<f64>> = match &self.state {
            Some(s) if s.len == n && s.fingerprint == fp && s.converged => {
                return TrainReport {
                    iterations: 0,
                    error: s.train_error,
                    elapsed: start.elapsed(),
                    converged: true,
                    samples: n,
                };
            }
            Some(s) if s.len <= n && clean.fingerprint(s.len) == s.fingerprint => {
                let mut a = s.alpha.clone();
                a.resize(n, 0.0);
                Some(a)
            }
            _ => None,
        };
        match SvmModel::fit_warm(&clean, &self.params, init.as_deref(), deadline) {
            Ok((model, info)) => {
                self.model = model;
                self.state = Some(TrainState {
                    len: n,
                    fingerprint: fp,
                    alpha: info.alpha,
                    converged: info.converged,
                    train_error: info.train_error,
                });
                TrainReport {
                    iterations: info.iterations,
                    error: info.train_error,
                    elapsed: start.elapsed(),
                    converged: info.converged,
                    samples: n,
                }
            }
            Err(e) => {
                tracing::error!("SVM training failed: {e}");
                failed(n)
            }
        }
    }
}

impl Classifier for Svm {
    fn n_inputs(&self) -> usize {
        self.model.n_features()
    }

    /// # Panics
    /// If `x.len() != n_inputs()`.
    fn predict_one(&self, x: &[f32]) -> f32 {
        self.model.certainty(self.model.decision_one(x))
    }

    fn predict_soa(&self, x: &[f32], n: usize, out: &mut [f32]) {
        self.model.predict_soa(x, n, out);
    }

    fn train_step(&mut self, set: &TrainingSet, budget: Duration) -> TrainReport {
        let deadline = Instant::now().checked_add(budget);
        self.run(set, deadline)
    }

    fn train(&mut self, set: &TrainingSet) -> TrainReport {
        self.run(set, None)
    }
}
