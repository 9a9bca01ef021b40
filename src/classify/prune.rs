//! Model only what the scene requires: the smallest input set, hidden layer
//! or support-vector set whose accuracy on held-out paint stays within a
//! tolerance of the full model's (the paper's future work on input
//! selection).
//!
//! Accuracy here is the balanced accuracy (mean of the per-class recalls at
//! certainty 0.5) on painted voxels held out of training: the viewer has no
//! truth, only paint, and balancing keeps a lopsided paint ratio from
//! rewarding "everything out". The split is stratified and seeded, so the
//! same paint gives the same suggestion.
//!
//! A removal is accepted only if the scene stays as well: the pruned
//! model's "in" voxels must agree with the full model's on a random sample
//! of the whole volume (Dice ≥ 1 − `agreement_tolerance`). Paint alone can
//! mislead — on strokes, position often identifies the class — while the
//! volume between the strokes changes completely.
//!
//! Inputs are pruned per group (value, gradient, neighbours, position):
//! those are what [`Inputs`] — and the shaders' specialisation constants —
//! can switch off. Each group's contribution is measured twice: permutation
//! importance (held-out accuracy lost when the group's columns are shuffled
//! across held-out rows; no retraining) and backward elimination (retrain
//! without the group; the suggestion comes from this, since correlated
//! groups such as value and neighbours stand in for each other and each
//! looks unimportant when permuted alone).

use std::ops::Range;
use std::time::Instant;

use rand::seq::SliceRandom;
use rand::SeedableRng;
use rand_pcg::Pcg64Mcg;
use serde::Serialize;
use thiserror::Error;

use super::apply::classify_volume;
use super::mlp::{Mlp, MlpError, MlpParams};
use super::model::AnyClassifier;
use super::svm::{Svm, SvmError, SvmModel};
use super::train::LearnerChoice;
use super::{Classifier, TrainingSet};
use crate::features::{FeatureError, FeatureSpec, Inputs};
use crate::paint::{gather_sample_indices, LabelVolume, PaintError};
use crate::volume::Volume;

#[derive(Debug, Error)]
pub enum PruneError {
    #[error(transparent)]
    Paint(#[from] PaintError),
    #[error(transparent)]
    Features(#[from] FeatureError),
    #[error(transparent)]
    Mlp(#[from] MlpError),
    #[error(transparent)]
    Svm(#[from] SvmError),
    #[error("material {material}: need at least {need} painted voxels of each class (in and out) to hold some out; found {n_in} in, {n_out} out")]
    TooFewSamples {
        material: u8,
        need: usize,
        n_in: usize,
        n_out: usize,
    },
    #[error("invalid pruning options: {0}")]
    Options(String),
}

/// An input group that can be switched off as a whole.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum InputGroup {
    Value,
    Gradient,
    Neighbours,
    Position,
}

impl InputGroup {
    pub const ALL: [InputGroup; 4] = [
        InputGroup::Value,
        InputGroup::Gradient,
        InputGroup::Neighbours,
        InputGroup::Position,
    ];

    pub fn name(self) -> &'static str {
        match self {
            InputGroup::Value => "value",
            InputGroup::Gradient => "gradient",
            InputGroup::Neighbours => "neighbours",
            InputGroup::Position => "position",
        }
    }

    pub fn is_on(self, inputs: &Inputs) -> bool {
        match self {
            InputGroup::Value => inputs.value,
            InputGroup::Gradient => inputs.gradient,
            InputGroup::Neighbours => inputs.neighbors,
            InputGroup::Position => inputs.position.is_some(),
        }
    }

    /// `inputs` with this group switched off.
    pub fn without(self, mut inputs: Inputs) -> Inputs {
        match self {
            InputGroup::Value => inputs.value = false,
            InputGroup::Gradient => inputs.gradient = false,
            InputGroup::Neighbours => inputs.neighbors = false,
            InputGroup::Position => inputs.position = None,
        }
        inputs
    }

    /// This group's columns in `spec`'s feature vector (None when off).
    pub fn columns(self, spec: &FeatureSpec) -> Option<Range<usize>> {
        let l = spec.layout();
        let (start, n) = match self {
            InputGroup::Value => (l.value, spec.channels),
            InputGroup::Gradient => (l.gradient, 1),
            InputGroup::Neighbours => (l.neighbors, 6 * spec.channels),
            InputGroup::Position => (l.position, 3),
        };
        start.map(|s| s..s + n)
    }
}

/// The groups switched on in `inputs`, in feature order.
pub fn groups_on(inputs: &Inputs) -> Vec<InputGroup> {
    InputGroup::ALL
        .into_iter()
        .filter(|g| g.is_on(inputs))
        .collect()
}

/// `value+gradient+neighbours+position` style name of an input set.
pub fn describe_inputs(inputs: &Inputs) -> String {
    let names: Vec<&str> = groups_on(inputs).iter().map(|g| g.name()).collect();
    if names.is_empty() {
        "none".into()
    } else {
        names.join("+")
    }
}

/// Edge in voxels of the blocks [`PaintSplit`] assigns to one side.
pub const SPLIT_BLOCK: usize = 8;

/// Painted voxels (index, is "in") split into a training and a held-out
/// part by seeded 8³-voxel blocks (per voxel when the paint covers too few
/// blocks to give both classes on both sides).
#[derive(Debug, Clone, Default)]
pub struct PaintSplit {
    pub train: Vec<(usize, bool)>,
    pub held_out: Vec<(usize, bool)>,
}

impl PaintSplit {
    /// At most `max_samples` of `material`'s paint (balanced subsample as in
    /// training), about `held_out_fraction` of the painted blocks held out.
    pub fn new(
        labels: &LabelVolume,
        material: u8,
        max_samples: Option<usize>,
        held_out_fraction: f64,
        seed: u64,
    ) -> Result<PaintSplit, PruneError> {
        if !(held_out_fraction > 0.0 && held_out_fraction < 1.0) {
            return Err(PruneError::Options(format!(
                "held-out fraction {held_out_fraction} (must be in (0, 1))"
            )));
        }
        let idx = gather_sample_indices(labels, material, max_samples)?;
        const NEED: usize = 4;
        if idx.inside.len() < NEED || idx.outside.len() < NEED {
            return Err(PruneError::TooFewSamples {
                material,
                need: NEED,
                n_in: idx.inside.len(),
                n_out: idx.outside.len(),
            });
        }
        // Whole 8³-voxel blocks go to one side: neighbouring voxels of one
        // stroke are nearly identical, and splitting them voxel by voxel
        // would score interpolation along the strokes, not generalisation.
        let [nx, ny, _] = labels.dims();
        let block_of = |i: usize| {
            let (x, y, z) = (i % nx, (i / nx) % ny, i / (nx * ny));
            let key = ((z / SPLIT_BLOCK) as u64) << 42
                ^ ((y / SPLIT_BLOCK) as u64) << 21
                ^ (x / SPLIT_BLOCK) as u64;
            // SplitMix64 of the block key: uniform in [0, 1).
            let mut h = key ^ seed;
            h = (h ^ (h >> 30)).wrapping_mul(0xbf58_476d_1ce4_e5b9);
            h = (h ^ (h >> 27)).wrapping_mul(0x94d0_49bb_1331_11eb);
            h ^= h >> 31;
            (h >> 11) as f64 / (1u64 << 53) as f64
        };
        let mut split = PaintSplit::default();
        for (class, items) in [(true, &idx.inside), (false, &idx.outside)] {
            for &i in items {
                if block_of(i) < held_out_fraction {
                    split.held_out.push((i, class));
                } else {
                    split.train.push((i, class));
                }
            }
        }
        let both = |v: &[(usize, bool)]| v.iter().any(|p| p.1) && v.iter().any(|p| !p.1);
        if !(both(&split.train) && both(&split.held_out)) {
            // Paint in too few blocks: fall back to a per-voxel split.
            split = PaintSplit::default();
            let mut rng = Pcg64Mcg::seed_from_u64(seed);
            for (class, mut items) in [(true, idx.inside), (false, idx.outside)] {
                items.shuffle(&mut rng);
                // At least one voxel of each class on each side.
                let k = ((items.len() as f64 * held_out_fraction).round() as usize)
                    .clamp(1, items.len() - 1);
                split
                    .held_out
                    .extend(items[..k].iter().map(|&i| (i, class)));
                split.train.extend(items[k..].iter().map(|&i| (i, class)));
            }
        }
        split.train.sort_unstable();
        split.held_out.sort_unstable();
        Ok(split)
    }

    /// Every voxel of both parts.
    pub fn all(&self) -> Vec<(usize, bool)> {
        let mut all = [self.train.as_slice(), self.held_out.as_slice()].concat();
        all.sort_unstable();
        all
    }
}

/// The training set of `items` (voxel index, is "in") with `spec`'s features.
pub fn training_set(
    spec: &FeatureSpec,
    volume: &Volume,
    items: &[(usize, bool)],
) -> Result<TrainingSet, FeatureError> {
    let indices: Vec<usize> = items.iter().map(|&(i, _)| i).collect();
    Ok(TrainingSet {
        n_features: spec.len(),
        x: spec.extract_samples(volume, &indices)?,
        y: items.iter().map(|&(_, is_in)| u8::from(is_in)).collect(),
    })
}

/// Mean of the per-class recalls at certainty 0.5 (1 when a class is absent
/// from `set`, so an empty class neither helps nor hurts).
pub fn balanced_accuracy(classifier: &dyn Classifier, set: &TrainingSet) -> f64 {
    let (mut hit, mut count) = ([0usize; 2], [0usize; 2]);
    for i in 0..set.len() {
        let class = usize::from(set.y[i] == 1);
        count[class] += 1;
        if (classifier.predict_one(set.row(i)) >= 0.5) == (class == 1) {
            hit[class] += 1;
        }
    }
    let recall = |c: usize| {
        if count[c] == 0 {
            1.0
        } else {
            hit[c] as f64 / count[c] as f64
        }
    };
    0.5 * (recall(0) + recall(1))
}

/// A fresh learner of `learner`'s kind trained on `set` to its stopping
/// rule; returns it and the training seconds.
pub fn fit(learner: &LearnerChoice, set: &TrainingSet) -> Result<(AnyClassifier, f64), PruneError> {
    let start = Instant::now();
    let mut classifier = match learner {
        LearnerChoice::Mlp(p) => AnyClassifier::Mlp(Mlp::new(set.n_features, p.clone())?),
        LearnerChoice::Svm(p) => AnyClassifier::Svm(Svm::new(set.n_features, p.clone())?),
    };
    classifier.as_classifier_mut().train(set);
    Ok((classifier, start.elapsed().as_secs_f64()))
}

/// Best wall time in milliseconds of `repeats` whole-volume classifications.
pub fn classify_ms(
    classifier: &dyn Classifier,
    spec: &FeatureSpec,
    volume: &Volume,
    repeats: usize,
) -> Result<f64, FeatureError> {
    let mut best = f64::INFINITY;
    for _ in 0..repeats.max(1) {
        let start = Instant::now();
        classify_volume(classifier, spec, volume, false)?;
        best = best.min(start.elapsed().as_secs_f64() * 1e3);
    }
    Ok(best)
}

#[derive(Debug, Clone)]
pub struct PruneOptions {
    /// Largest accepted loss of held-out balanced accuracy against the full
    /// model (absolute, e.g. 0.01 = one percentage point).
    pub tolerance: f64,
    pub held_out_fraction: f64,
    /// Cap on painted voxels used (None: the learner's training default).
    pub max_samples: Option<usize>,
    pub seed: u64,
    /// Time whole-volume classification before and after (best of
    /// `repeats`); off for quick checks.
    pub time_classify: bool,
    pub repeats: usize,
    /// Shuffles averaged per group for the permutation importance.
    pub permutations: usize,
    /// A removal must also keep the scene: the candidate's "in" voxels must
    /// agree with the full model's to a Dice of at least 1 − this on
    /// `scene_sample` random voxels. Held-out paint lies on the strokes and
    /// can be classified from where it is (position alone) while the rest of
    /// the volume changes completely; agreement with what the user sees
    /// guards against that. Retraining with other inputs moves the boundary
    /// a little even when nothing is lost, hence a looser bound than
    /// `tolerance`.
    pub agreement_tolerance: f64,
    pub scene_sample: usize,
}

impl Default for PruneOptions {
    fn default() -> Self {
        PruneOptions {
            tolerance: 0.01,
            held_out_fraction: 0.3,
            max_samples: None,
            seed: 0x5052_554e, // "PRUN"
            time_classify: true,
            repeats: 2,
            permutations: 3,
            agreement_tolerance: 0.05,
            scene_sample: 20_000,
        }
    }
}

impl PruneOptions {
    fn validate(&self) -> Result<(), PruneError> {
        if !(self.tolerance.is_finite() && self.tolerance >= 0.0) {
            return Err(PruneError::Options(format!(
                "tolerance {} (must be finite and ≥ 0)",
                self.tolerance
            )));
        }
        if !(0.0..=1.0).contains(&self.agreement_tolerance) || self.scene_sample == 0 {
            return Err(PruneError::Options(format!(
                "agreement tolerance {} (must be in [0, 1]) / scene sample {} (must be > 0)",
                self.agreement_tolerance, self.scene_sample
            )));
        }
        Ok(())
    }
}

/// Permutation importance of one input group.
#[derive(Debug, Clone, Serialize)]
pub struct GroupImportance {
    pub group: InputGroup,
    pub features: usize,
    /// Held-out balanced accuracy lost when the group's columns are shuffled
    /// across held-out rows (mean over the shuffles; ≤ 0: no contribution).
    pub accuracy_drop: f64,
}

/// One round of backward elimination: the best set with one group fewer.
#[derive(Debug, Clone, Serialize)]
pub struct EliminationStep {
    pub removed: InputGroup,
    pub inputs: String,
    pub features: usize,
    pub accuracy: f64,
    /// Dice between this set's and the full set's "in" voxels on the scene
    /// sample.
    pub agreement: f64,
    /// Within both tolerances of the full model: the removal was kept.
    pub accepted: bool,
}

/// The smallest input set within the tolerance, and what it gains.
#[derive(Debug, Clone, Serialize)]
pub struct PruneSuggestion {
    pub learner: String,
    pub baseline_inputs: Inputs,
    pub inputs: Inputs,
    pub baseline_features: usize,
    pub features: usize,
    pub baseline_accuracy: f64,
    pub accuracy: f64,
    pub tolerance: f64,
    /// Scene agreement of the suggestion with the full set (1 if unchanged).
    pub agreement: f64,
    pub agreement_tolerance: f64,
    pub importance: Vec<GroupImportance>,
    pub steps: Vec<EliminationStep>,
    pub train_samples: usize,
    pub held_out_samples: usize,
    pub classify_ms_before: Option<f64>,
    pub classify_ms_after: Option<f64>,
}

impl PruneSuggestion {
    /// Groups the suggestion drops.
    pub fn removed(&self) -> Vec<InputGroup> {
        groups_on(&self.baseline_inputs)
            .into_iter()
            .filter(|g| !g.is_on(&self.inputs))
            .collect()
    }

    /// Whole-volume classification speed-up of the suggestion (before / after).
    pub fn speedup(&self) -> Option<f64> {
        Some(self.classify_ms_before? / self.classify_ms_after?)
    }

    /// One line for the CLI and the viewer's status bar.
    pub fn summary(&self) -> String {
        let removed = self.removed();
        let what = if removed.is_empty() {
            format!(
                "keep all inputs ({}): removing any group costs more than {:.1} points",
                describe_inputs(&self.inputs),
                100.0 * self.tolerance
            )
        } else {
            format!(
                "use {} ({} of {} features; drop {})",
                describe_inputs(&self.inputs),
                self.features,
                self.baseline_features,
                removed
                    .iter()
                    .map(|g| g.name())
                    .collect::<Vec<_>>()
                    .join(", ")
            )
        };
        let speed = match (self.classify_ms_before, self.classify_ms_after) {
            (Some(b), Some(a)) if !removed.is_empty() => {
                format!("; classify {b:.0} ms -> {a:.0} ms ({:.2}x)", b / a)
            }
            _ => String::new(),
        };
        format!(
            "{}: {what}; held-out balanced accuracy {:.4} vs {:.4} with all (tolerance {:.4}), scene agreement {:.4}{speed}",
            self.learner, self.accuracy, self.baseline_accuracy, self.tolerance, self.agreement
        )
    }
}

fn learner_name(learner: &LearnerChoice) -> String {
    match learner {
        LearnerChoice::Mlp(p) => format!("MLP (hidden {})", p.hidden),
        LearnerChoice::Svm(_) => "RBF-SVM".into(),
    }
}

struct Evaluated {
    spec: FeatureSpec,
    classifier: AnyClassifier,
    accuracy: f64,
    held_out: TrainingSet,
}

fn evaluate(
    volume: &Volume,
    split: &PaintSplit,
    inputs: Inputs,
    learner: &LearnerChoice,
) -> Result<Evaluated, PruneError> {
    let spec = FeatureSpec::for_volume(volume, inputs)?;
    let train = training_set(&spec, volume, &split.train)?;
    let held_out = training_set(&spec, volume, &split.held_out)?;
    let (classifier, _) = fit(learner, &train)?;
    let accuracy = balanced_accuracy(classifier.as_classifier(), &held_out);
    Ok(Evaluated {
        spec,
        classifier,
        accuracy,
        held_out,
    })
}

/// Held-out accuracy lost when `columns` are shuffled across rows.
fn permutation_drop(
    classifier: &dyn Classifier,
    set: &TrainingSet,
    columns: Range<usize>,
    baseline: f64,
    permutations: usize,
    rng: &mut Pcg64Mcg,
) -> f64 {
    let nf = set.n_features;
    let mut order: Vec<usize> = (0..set.len()).collect();
    let mut total = 0.0;
    for _ in 0..permutations.max(1) {
        order.shuffle(rng);
        let mut shuffled = set.clone();
        for (i, &j) in order.iter().enumerate() {
            for c in columns.clone() {
                shuffled.x[i * nf + c] = set.x[j * nf + c];
            }
        }
        total += baseline - balanced_accuracy(classifier, &shuffled);
    }
    total / permutations.max(1) as f64
}

/// The smallest set of input groups of `inputs` whose `learner` stays within
/// `options.tolerance` of the full set's held-out balanced accuracy for
/// `material` (backward elimination: each round retrains without each
/// remaining group and removes the least useful one while the loss against
/// the full set stays within the tolerance), with every group's
/// permutation importance and the classification time it saves.
pub fn suggest_inputs(
    volume: &Volume,
    labels: &LabelVolume,
    material: u8,
    inputs: Inputs,
    learner: &LearnerChoice,
    options: &PruneOptions,
) -> Result<PruneSuggestion, PruneError> {
    options.validate()?;
    labels.check_grid(volume)?;
    let max = options.max_samples.or(Some(learner.default_max_samples()));
    let split = PaintSplit::new(
        labels,
        material,
        max,
        options.held_out_fraction,
        options.seed,
    )?;
    let base = evaluate(volume, &split, inputs, learner)?;
    let mut rng = Pcg64Mcg::seed_from_u64(options.seed ^ 0x9e37_79b9);
    let importance = groups_on(&inputs)
        .into_iter()
        .filter_map(|g| g.columns(&base.spec).map(|cols| (g, cols)))
        .map(|(group, cols)| GroupImportance {
            group,
            features: cols.len(),
            accuracy_drop: permutation_drop(
                base.classifier.as_classifier(),
                &base.held_out,
                cols,
                base.accuracy,
                options.permutations,
                &mut rng,
            ),
        })
        .collect();

    let floor = base.accuracy - options.tolerance;
    // The same voxels for every input set (same seed), classified by the
    // full model once.
    const SCENE_SEED: u64 = 0x5343_454e; // "SCEN"
    let in_mask = |e: &Evaluated| -> Result<Vec<bool>, PruneError> {
        let sample = voxel_sample(&e.spec, volume, options.scene_sample, SCENE_SEED)?;
        Ok((0..sample.len())
            .map(|i| e.classifier.as_classifier().predict_one(sample.row(i)) >= 0.5)
            .collect())
    };
    let base_in = in_mask(&base)?;
    let agreement_with_base = |e: &Evaluated| -> Result<f64, PruneError> {
        let m = in_mask(e)?;
        let both = m.iter().zip(&base_in).filter(|(a, b)| **a && **b).count();
        let n = m.iter().filter(|&&a| a).count() + base_in.iter().filter(|&&b| b).count();
        Ok(if n == 0 {
            1.0
        } else {
            2.0 * both as f64 / n as f64
        })
    };
    let mut current_agreement = 1.0;
    let mut current = inputs;
    let mut current_eval: Option<Evaluated> = None;
    let mut steps = Vec::new();
    loop {
        let candidates = groups_on(&current);
        if candidates.len() <= 1 {
            break;
        }
        let mut best: Option<(InputGroup, Evaluated)> = None;
        for g in candidates {
            let e = evaluate(volume, &split, g.without(current), learner)?;
            // Ties go to the removal that saves more features.
            let better = best.as_ref().is_none_or(|(_, b)| {
                e.accuracy > b.accuracy || (e.accuracy == b.accuracy && e.spec.len() < b.spec.len())
            });
            if better {
                best = Some((g, e));
            }
        }
        let Some((group, e)) = best else { break };
        let agreement = agreement_with_base(&e)?;
        let accepted = e.accuracy >= floor && agreement >= 1.0 - options.agreement_tolerance;
        steps.push(EliminationStep {
            removed: group,
            inputs: describe_inputs(&e.spec.inputs),
            features: e.spec.len(),
            accuracy: e.accuracy,
            agreement,
            accepted,
        });
        if !accepted {
            break;
        }
        current = e.spec.inputs;
        current_agreement = agreement;
        current_eval = Some(e);
    }
    let chosen = current_eval.as_ref().unwrap_or(&base);
    let (before, after) = if options.time_classify {
        let before = classify_ms(
            base.classifier.as_classifier(),
            &base.spec,
            volume,
            options.repeats,
        )?;
        let after = match &current_eval {
            Some(e) => classify_ms(
                e.classifier.as_classifier(),
                &e.spec,
                volume,
                options.repeats,
            )?,
            None => before,
        };
        (Some(before), Some(after))
    } else {
        (None, None)
    };
    Ok(PruneSuggestion {
        learner: learner_name(learner),
        baseline_inputs: inputs,
        inputs: current,
        baseline_features: base.spec.len(),
        features: chosen.spec.len(),
        baseline_accuracy: base.accuracy,
        accuracy: chosen.accuracy,
        tolerance: options.tolerance,
        agreement: current_agreement,
        agreement_tolerance: options.agreement_tolerance,
        importance,
        steps,
        train_samples: split.train.len(),
        held_out_samples: split.held_out.len(),
        classify_ms_before: before,
        classify_ms_after: after,
    })
}

/// One hidden-layer size tried by [`smallest_hidden`].
#[derive(Debug, Clone, Serialize)]
pub struct SizeCandidate {
    pub hidden: usize,
    pub accuracy: f64,
    pub train_s: f64,
    pub classify_ms: Option<f64>,
}

/// The smallest MLP hidden layer within the tolerance of the best size.
#[derive(Debug, Clone, Serialize)]
pub struct SizeSuggestion {
    pub hidden: usize,
    pub accuracy: f64,
    pub best_accuracy: f64,
    pub tolerance: f64,
    pub candidates: Vec<SizeCandidate>,
}

/// Trains an MLP of each size in `sizes` (other parameters from `base`) on
/// the same split and returns the smallest whose held-out balanced accuracy
/// is within `options.tolerance` of the best size's.
pub fn smallest_hidden(
    volume: &Volume,
    labels: &LabelVolume,
    material: u8,
    inputs: Inputs,
    base: &MlpParams,
    sizes: &[usize],
    options: &PruneOptions,
) -> Result<SizeSuggestion, PruneError> {
    options.validate()?;
    if sizes.is_empty() {
        return Err(PruneError::Options("no hidden sizes to try".into()));
    }
    let learner = LearnerChoice::Mlp(base.clone());
    let split = PaintSplit::new(
        labels,
        material,
        options.max_samples.or(Some(learner.default_max_samples())),
        options.held_out_fraction,
        options.seed,
    )?;
    let spec = FeatureSpec::for_volume(volume, inputs)?;
    let train = training_set(&spec, volume, &split.train)?;
    let held_out = training_set(&spec, volume, &split.held_out)?;
    let mut sorted = sizes.to_vec();
    sorted.sort_unstable();
    sorted.dedup();
    let mut candidates = Vec::new();
    for hidden in sorted {
        let learner = LearnerChoice::Mlp(MlpParams {
            hidden,
            ..base.clone()
        });
        let (classifier, train_s) = fit(&learner, &train)?;
        let classify_ms = if options.time_classify {
            Some(classify_ms(
                classifier.as_classifier(),
                &spec,
                volume,
                options.repeats,
            )?)
        } else {
            None
        };
        candidates.push(SizeCandidate {
            hidden,
            accuracy: balanced_accuracy(classifier.as_classifier(), &held_out),
            train_s,
            classify_ms,
        });
    }
    let best_accuracy = candidates
        .iter()
        .map(|c| c.accuracy)
        .fold(f64::NEG_INFINITY, f64::max);
    let chosen = candidates
        .iter()
        .find(|c| c.accuracy >= best_accuracy - options.tolerance)
        .unwrap_or(&candidates[candidates.len() - 1]);
    Ok(SizeSuggestion {
        hidden: chosen.hidden,
        accuracy: chosen.accuracy,
        best_accuracy,
        tolerance: options.tolerance,
        candidates: candidates.clone(),
    })
}

/// A reduced-set SVM: the `keep` support vectors of `model` with the
/// largest |αᵢyᵢ|, with coefficients and bias refitted by least squares so
/// that its decision matches the full model's on the rows of `fit_on`
/// (Schölkopf's reduced-set method with the expansion vectors fixed to a
/// subset of the SVs). Simply dropping SVs moves the decision by the dropped
/// terms, which is large when many αᵢ sit at the bound C; the refit puts
/// their weight on the kept ones. Targets are clipped to ±2 (well past
/// certainty 0.5 for the Platt slopes SMO gives), so rows far from the
/// boundary do not dominate the fit. With an empty `fit_on` the kept
/// coefficients and bias are used unchanged.
pub fn reduced_svm(
    model: &SvmModel,
    keep: usize,
    fit_on: &TrainingSet,
) -> Result<SvmModel, SvmError> {
    let nf = model.n_features();
    let coef = model.dual_coef();
    let mut order: Vec<usize> = (0..coef.len()).collect();
    order.sort_by(|&a, &b| coef[b].abs().total_cmp(&coef[a].abs()));
    order.truncate(keep.min(coef.len()));
    order.sort_unstable();
    let sv = model.support_vectors();
    let support_vectors: Vec<f32> = order
        .iter()
        .flat_map(|&i| sv[i * nf..(i + 1) * nf].iter().copied())
        .collect();
    let mut dual_coef: Vec<f64> = order.iter().map(|&i| coef[i]).collect();
    let mut bias = model.bias();
    if !fit_on.is_empty() && fit_on.n_features == nf && !order.is_empty() {
        if let Some((c, b)) = refit(model, &support_vectors, fit_on) {
            dual_coef = c;
            bias = b;
        }
    }
    SvmModel::from_parts(
        nf,
        model.gamma(),
        support_vectors,
        dual_coef,
        bias,
        model.platt_slope(),
    )
}

/// Least-squares coefficients (and bias, the last unknown) of the kernel
/// expansion on `sv` matching `model`'s clipped decision on `rows`, with a
/// small ridge for conditioning; None if the normal equations are singular.
fn refit(model: &SvmModel, sv: &[f32], rows: &TrainingSet) -> Option<(Vec<f64>, f64)> {
    let nf = model.n_features();
    let k = sv.len() / nf;
    let m = k + 1;
    let g = model.gamma();
    // Normal equations AᵀA x = Aᵀt, A = [K | 1].
    let mut ata = vec![0.0f64; m * m];
    let mut atb = vec![0.0f64; m];
    let mut a = vec![0.0f64; m];
    for i in 0..rows.len() {
        let x = rows.row(i);
        for (j, s) in sv.chunks_exact(nf).enumerate() {
            let d2: f64 = x
                .iter()
                .zip(s)
                .map(|(&p, &q)| (f64::from(p) - f64::from(q)).powi(2))
                .sum();
            a[j] = (-g * d2).exp();
        }
        a[k] = 1.0;
        let t = model.decision_one(x).clamp(-2.0, 2.0);
        for r in 0..m {
            atb[r] += a[r] * t;
            let ar = a[r];
            for (c, v) in ata[r * m..(r + 1) * m].iter_mut().enumerate() {
                *v += ar * a[c];
            }
        }
    }
    let trace: f64 = (0..m).map(|i| ata[i * m + i]).sum();
    let ridge = 1e-6 * trace / m as f64;
    for i in 0..k {
        ata[i * m + i] += ridge;
    }
    let x = cholesky_solve(&mut ata, &atb, m)?;
    x.iter()
        .all(|v| v.is_finite())
        .then(|| (x[..k].to_vec(), x[k]))
}

/// Solves `a x = b` for a symmetric positive definite `n`×`n` `a`
/// (overwritten by its Cholesky factor); None if it is not positive definite.
fn cholesky_solve(a: &mut [f64], b: &[f64], n: usize) -> Option<Vec<f64>> {
    for j in 0..n {
        let mut d = a[j * n + j];
        for p in 0..j {
            d -= a[j * n + p] * a[j * n + p];
        }
        if !(d > 0.0 && d.is_finite()) {
            return None;
        }
        let d = d.sqrt();
        a[j * n + j] = d;
        for i in j + 1..n {
            let mut v = a[i * n + j];
            for p in 0..j {
                v -= a[i * n + p] * a[j * n + p];
            }
            a[i * n + j] = v / d;
        }
    }
    let mut y = b.to_vec();
    for i in 0..n {
        for p in 0..i {
            y[i] -= a[i * n + p] * y[p];
        }
        y[i] /= a[i * n + i];
    }
    for i in (0..n).rev() {
        for p in i + 1..n {
            y[i] -= a[p * n + i] * y[p];
        }
        y[i] /= a[i * n + i];
    }
    Some(y)
}

/// Features of `n` voxels of `volume` drawn uniformly (seeded, with
/// replacement; labels all 0): an unlabelled sample of the whole scene.
pub fn voxel_sample(
    spec: &FeatureSpec,
    volume: &Volume,
    n: usize,
    seed: u64,
) -> Result<TrainingSet, FeatureError> {
    use rand::Rng;
    let mut rng = Pcg64Mcg::seed_from_u64(seed);
    let count = volume.voxel_count().max(1);
    let mut indices: Vec<usize> = (0..n).map(|_| rng.random_range(0..count)).collect();
    indices.sort_unstable();
    Ok(TrainingSet {
        n_features: spec.len(),
        x: spec.extract_samples(volume, &indices)?,
        y: vec![0; indices.len()],
    })
}

/// Dice between the "in" decisions (certainty ≥ 0.5) of two models on the
/// rows of `set` (1 when neither says "in" anywhere).
pub fn agreement_dice(a: &dyn Classifier, b: &dyn Classifier, set: &TrainingSet) -> f64 {
    let (mut both, mut na, mut nb) = (0usize, 0usize, 0usize);
    for i in 0..set.len() {
        let (pa, pb) = (
            a.predict_one(set.row(i)) >= 0.5,
            b.predict_one(set.row(i)) >= 0.5,
        );
        both += usize::from(pa && pb);
        na += usize::from(pa);
        nb += usize::from(pb);
    }
    if na + nb == 0 {
        1.0
    } else {
        2.0 * both as f64 / (na + nb) as f64
    }
}

/// One support-vector count tried by [`prune_support_vectors`].
#[derive(Debug, Clone, Serialize)]
pub struct SvCandidate {
    pub kept: usize,
    /// Dice between the reduced and the full model's "in" voxels.
    pub agreement: f64,
}

/// The fewest support vectors whose classification stays within the
/// tolerance of the full model's.
#[derive(Debug, Clone, Serialize)]
pub struct SvPruneResult {
    #[serde(skip)]
    pub model: SvmModel,
    pub original: usize,
    pub kept: usize,
    pub agreement: f64,
    pub tolerance: f64,
    pub candidates: Vec<SvCandidate>,
}

/// The fewest support vectors (a [`reduced_svm`] refitted on `fit_on`)
/// whose "in" voxels agree with the full model's on `reference` to a Dice of
/// at least 1 − `tolerance`: tries ×0.7 per step from all SVs down to one and
/// keeps the smallest count that passes. The full model is the reference,
/// not paint: held-out paint lies on the strokes and saturates (a handful
/// of SVs classify it perfectly while the rest of the volume changes), so
/// both sets should be voxel samples of the whole scene ([`voxel_sample`]).
pub fn prune_support_vectors(
    model: &SvmModel,
    fit_on: &TrainingSet,
    reference: &TrainingSet,
    tolerance: f64,
) -> Result<SvPruneResult, PruneError> {
    if !(tolerance.is_finite() && (0.0..1.0).contains(&tolerance)) {
        return Err(PruneError::Options(format!(
            "tolerance {tolerance} (must be in [0, 1))"
        )));
    }
    if reference.n_features != model.n_features() || reference.is_empty() {
        return Err(PruneError::Options(format!(
            "reference set of {} samples × {} features for a {}-feature SVM",
            reference.len(),
            reference.n_features,
            model.n_features()
        )));
    }
    let n = model.n_support();
    let full = Svm::from_model(model.clone(), Default::default())?;
    let mut best = (model.clone(), n, 1.0);
    let mut candidates = vec![SvCandidate {
        kept: n,
        agreement: 1.0,
    }];
    let mut keep = n;
    while keep > 1 {
        keep = ((keep as f64 * 0.7) as usize).min(keep - 1).max(1);
        let reduced = reduced_svm(model, keep, fit_on)?;
        let svm = Svm::from_model(reduced.clone(), Default::default())?;
        let agreement = agreement_dice(&full, &svm, reference);
        candidates.push(SvCandidate {
            kept: keep,
            agreement,
        });
        if agreement >= 1.0 - tolerance {
            best = (reduced, keep, agreement);
        }
    }
    Ok(SvPruneResult {
        model: best.0,
        original: n,
        kept: best.1,
        agreement: best.2,
        tolerance,
        candidates,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn group_columns_follow_the_layout() {
        let vol = crate::volume::phantom::generate(&crate::volume::phantom::PhantomParams {
            size: 16,
            ..Default::default()
        })
        .expect("phantom")
        .volume;
        let spec = FeatureSpec::for_volume(&vol, Inputs::all(1)).expect("spec");
        let names = spec.names();
        assert_eq!(InputGroup::Value.columns(&spec), Some(0..1));
        assert_eq!(InputGroup::Gradient.columns(&spec), Some(1..2));
        assert_eq!(InputGroup::Neighbours.columns(&spec), Some(2..8));
        assert_eq!(InputGroup::Position.columns(&spec), Some(8..11));
        assert_eq!(names[8], "pos-x");
        let no_grad = InputGroup::Gradient.without(Inputs::all(1));
        assert_eq!(describe_inputs(&no_grad), "value+neighbours+position");
        let spec = FeatureSpec::for_volume(&vol, no_grad).expect("spec");
        assert_eq!(InputGroup::Gradient.columns(&spec), None);
        assert_eq!(InputGroup::Neighbours.columns(&spec), Some(1..7));
    }
}
