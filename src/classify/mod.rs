//! Classifiers: the shared trait, the CPU reference implementations (MLP and
//! RBF-SVM), the model file, metrics, and whole-volume application.

use std::time::Duration;

use serde::{Deserialize, Serialize};

pub mod apply;
pub mod fastmath;
pub mod metrics;
pub mod mlp;
pub mod model;
pub mod prune;
pub mod prune_bank;
pub mod region;
pub mod svm;
pub mod train;

/// Training samples: `x` row-major (`n × n_features`), `y` 1 for "in", 0 for "out".
#[derive(Debug, Clone, Default, PartialEq)]
pub struct TrainingSet {
    pub n_features: usize,
    pub x: Vec<f32>,
    pub y: Vec<u8>,
}

impl TrainingSet {
    pub fn new(n_features: usize) -> TrainingSet {
        TrainingSet {
            n_features,
            x: Vec::new(),
            y: Vec::new(),
        }
    }
    pub fn len(&self) -> usize {
        self.y.len()
    }
    pub fn is_empty(&self) -> bool {
        self.y.is_empty()
    }
    pub fn push(&mut self, features: &[f32], label_in: bool) {
        debug_assert_eq!(features.len(), self.n_features);
        self.x.extend_from_slice(features);
        self.y.push(label_in as u8);
    }
    pub fn row(&self, i: usize) -> &[f32] {
        &self.x[i * self.n_features..(i + 1) * self.n_features]
    }
    /// Content hash of the first `n` samples (features, labels, width), so
    /// a learner can tell a changed set from an extended one without keeping
    /// a copy. Four independent lanes keep it near memory speed.
    pub fn fingerprint(&self, n: usize) -> u64 {
        const K: u64 = 0x9E37_79B9_7F4A_7C15;
        let mut h = [K, K ^ 1, K ^ 2, K ^ 3];
        let mut mix = |lane: usize, v: u64| h[lane] = (h[lane].rotate_left(23) ^ v).wrapping_mul(K);
        let n = n.min(self.len());
        let x = &self.x[..(n * self.n_features).min(self.x.len())];
        let mut chunks = x.chunks_exact(4);
        for c in &mut chunks {
            for (lane, v) in c.iter().enumerate() {
                mix(lane, u64::from(v.to_bits()));
            }
        }
        for v in chunks.remainder() {
            mix(0, u64::from(v.to_bits()));
        }
        for (i, &y) in self.y[..n].iter().enumerate() {
            mix(i & 3, u64::from(y) | 0x100);
        }
        mix(1, self.n_features as u64);
        mix(2, n as u64);
        h.iter()
            .fold(0, |acc, &v| (acc ^ v).wrapping_mul(K).rotate_left(31))
    }

    pub fn count_in(&self) -> usize {
        self.y.iter().filter(|&&y| y == 1).count()
    }
}

/// What one training call did.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct TrainReport {
    /// Epochs (MLP) or SMO iterations (SVM) done in this call.
    pub iterations: usize,
    /// Training error after the call: mean squared error (MLP) or the
    /// fraction of misclassified training samples (SVM).
    pub error: f64,
    pub elapsed: Duration,
    /// True when the learner reached its stopping criterion.
    pub converged: bool,
    pub samples: usize,
}

/// A supervised learner mapping a feature vector to a certainty in [0, 1].
/// Implementations must never return NaN, whatever the input.
pub trait Classifier: Send + Sync {
    fn n_inputs(&self) -> usize;
    /// Certainty for one feature vector (`x.len() == n_inputs()`).
    fn predict_one(&self, x: &[f32]) -> f32;
    /// Batched, feature-major (structure of arrays): feature `f` of voxel `i`
    /// is `x[f * n + i]`; writes `out[i]` for `i < n`.
    fn predict_soa(&self, x: &[f32], n: usize, out: &mut [f32]);
    /// Trains for at most about `budget`, resuming from the current state
    /// (new samples refine, they do not restart).
    fn train_step(&mut self, set: &TrainingSet, budget: Duration) -> TrainReport;
    /// Trains until the learner's own stopping rule.
    fn train(&mut self, set: &TrainingSet) -> TrainReport;
}
