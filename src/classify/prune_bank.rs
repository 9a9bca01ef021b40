//! Model only what the scene requires, for the feature bank: backward
//! elimination over the bank's groups and scales on held-out paint.
//!
//! The bank's per-feature normalisation makes a smaller bank's features
//! exactly the matching columns of the full bank's, so every candidate is
//! scored by selecting columns of one full feature matrix: the volume is
//! filtered once, each candidate costs one training run. A unit (a group,
//! or a scale across all groups) is removed when the best removal keeps the
//! held-out balanced accuracy within `tolerance` of the full bank's and the
//! scene: its "in" voxels agree with the full bank's on random voxels of the
//! whole volume to a Dice of at least 1 − `agreement_tolerance` (held-out
//! paint alone saturates on easy strokes). The paper's inputs in the spec
//! stay as chosen.

use std::time::Instant;

use serde::Serialize;

use super::prune::{
    balanced_accuracy, fit, training_set, voxel_sample, PaintSplit, PruneError, PruneOptions,
};
use super::train::LearnerChoice;
use super::TrainingSet;
use crate::features::{position_weight_for, BankGroup, BankSpec, FeatureSpec, Inputs};
use crate::paint::LabelVolume;
use crate::volume::Volume;

/// One elimination step.
#[derive(Debug, Clone, Serialize)]
pub struct BankStep {
    /// "group hessian" or "scale 5 mm".
    pub removed: String,
    pub features: usize,
    pub accuracy: f64,
    /// Dice of its "in" voxels against the full bank's on the scene sample.
    pub agreement: f64,
    pub accepted: bool,
}

/// What the elimination kept, and what it costs against the full bank.
#[derive(Debug, Clone, Serialize)]
pub struct BankSuggestion {
    pub inputs: Inputs,
    pub groups: Vec<BankGroup>,
    pub scales_mm: Vec<f32>,
    pub features: usize,
    pub full_features: usize,
    pub accuracy: f64,
    pub full_accuracy: f64,
    /// Filtering the volume with the kept bank and with the full one (s).
    pub filter_s: f64,
    pub full_filter_s: f64,
    pub steps: Vec<BankStep>,
}

impl BankSuggestion {
    pub fn summary(&self) -> String {
        let groups: Vec<&str> = self.groups.iter().map(|g| g.name()).collect();
        format!(
            "suggested bank: {} at {:?} mm ({} of {} inputs): held-out balanced accuracy {:.4} (full bank {:.4}); filtering {:.2} s instead of {:.2} s",
            groups.join(","),
            self.scales_mm,
            self.features,
            self.full_features,
            self.accuracy,
            self.full_accuracy,
            self.filter_s,
            self.full_filter_s
        )
    }
}

/// One removal tried in an elimination round.
struct Candidate {
    accuracy: f64,
    features: usize,
    agreement: f64,
    groups: Vec<BankGroup>,
    scales: Vec<f32>,
    what: String,
}

/// Columns of `full`'s features that a bank of `groups` × `scales` (and
/// `full`'s paper inputs) keeps, in the smaller spec's order.
fn columns(full: &FeatureSpec, groups: &[BankGroup], scales: &[f32]) -> Vec<usize> {
    let bank = full.bank.as_ref().expect("a bank spec");
    let names = full.names();
    let bank_names = bank.names(full.channels);
    let first_bank = names
        .iter()
        .position(|n| Some(n) == bank_names.first())
        .unwrap_or(0);
    let mut keep: Vec<usize> = (0..first_bank).collect();
    let mut k = first_bank;
    for &g in &bank.groups {
        for &s in &bank.scales_mm {
            let n = g.per_scale(full.channels);
            if groups.contains(&g) && scales.contains(&s) {
                keep.extend(k..k + n);
            }
            k += n;
        }
    }
    keep.extend(k..names.len()); // position, after the bank
    keep
}

/// The rows of `set` (features of `full`) restricted to `cols`. With
/// position on, its three columns (last) are rescaled from `full`'s weight to
/// the smaller spec's [`position_weight_for`], so that each candidate is
/// scored as the spec it would become.
fn select(full: &FeatureSpec, set: &TrainingSet, cols: &[usize]) -> TrainingSet {
    let n = cols.len();
    let rescale = if full.inputs.position.is_some() && n >= 3 {
        position_weight_for(n - 3, full.channels) / full.position_weight
    } else {
        1.0
    };
    let mut x = Vec::with_capacity(set.len() * n);
    for i in 0..set.len() {
        let row = set.row(i);
        x.extend(cols.iter().map(|&c| row[c]));
        if rescale != 1.0 {
            let len = x.len();
            x[len - 3..].iter_mut().for_each(|v| *v *= rescale);
        }
    }
    TrainingSet {
        n_features: cols.len(),
        x,
        y: set.y.clone(),
    }
}

/// Backward elimination over `bank`'s groups and scales beside `inputs`.
pub fn suggest_bank(
    volume: &Volume,
    labels: &LabelVolume,
    material: u8,
    inputs: Inputs,
    bank: BankSpec,
    learner: &LearnerChoice,
    options: &PruneOptions,
) -> Result<BankSuggestion, PruneError> {
    let t = Instant::now();
    let (full, _planes) = FeatureSpec::for_volume_with_bank(volume, inputs, Some(bank))?;
    let full_filter_s = t.elapsed().as_secs_f64();
    let split = PaintSplit::new(
        labels,
        material,
        Some(
            options
                .max_samples
                .unwrap_or_else(|| learner.default_max_samples()),
        ),
        options.held_out_fraction,
        options.seed,
    )?;
    let train = training_set(&full, volume, &split.train)?;
    let held = training_set(&full, volume, &split.held_out)?;
    let scene = voxel_sample(&full, volume, options.scene_sample, options.seed ^ 0x5ce7e)?;
    let fitted = full.bank.clone().expect("a bank");
    // Held-out accuracy, feature count and "in" decisions on the scene.
    let score =
        |groups: &[BankGroup], scales: &[f32]| -> Result<(f64, usize, Vec<bool>), PruneError> {
            let cols = columns(&full, groups, scales);
            let (c, _) = fit(learner, &select(&full, &train, &cols))?;
            let s = select(&full, &scene, &cols);
            let inside = (0..s.len())
                .map(|i| c.as_classifier().predict_one(s.row(i)) >= 0.5)
                .collect();
            Ok((
                balanced_accuracy(c.as_classifier(), &select(&full, &held, &cols)),
                cols.len(),
                inside,
            ))
        };
    let (mut groups, mut scales) = (fitted.groups.clone(), fitted.scales_mm.clone());
    let (full_accuracy, full_features, full_inside) = score(&groups, &scales)?;
    let (mut accuracy, mut features) = (full_accuracy, full_features);
    let mut steps = Vec::new();
    loop {
        let mut best: Option<Candidate> = None;
        let candidates = groups
            .iter()
            .filter(|_| groups.len() > 1)
            .map(|g| {
                let gs: Vec<BankGroup> = groups.iter().copied().filter(|x| x != g).collect();
                (gs, scales.clone(), format!("group {}", g.name()))
            })
            .chain(scales.iter().filter(|_| scales.len() > 1).map(|s| {
                let ss: Vec<f32> = scales.iter().copied().filter(|x| x != s).collect();
                (groups.clone(), ss, format!("scale {s} mm"))
            }))
            .collect::<Vec<_>>();
        for (gs, ss, what) in candidates {
            let (acc, n, inside) = score(&gs, &ss)?;
            let agreement = crate::classify::metrics::dice(&inside, &full_inside);
            // Among the removals that keep the scene, the most accurate.
            let keeps = agreement >= 1.0 - options.agreement_tolerance;
            let better = best.as_ref().is_none_or(|b| {
                let b_keeps = b.agreement >= 1.0 - options.agreement_tolerance;
                (keeps, acc) > (b_keeps, b.accuracy)
            });
            if better {
                best = Some(Candidate {
                    accuracy: acc,
                    features: n,
                    agreement,
                    groups: gs,
                    scales: ss,
                    what,
                });
            }
        }
        let Some(c) = best else {
            break;
        };
        let accepted = c.accuracy >= full_accuracy - options.tolerance
            && c.agreement >= 1.0 - options.agreement_tolerance;
        steps.push(BankStep {
            removed: c.what,
            features: c.features,
            accuracy: c.accuracy,
            agreement: c.agreement,
            accepted,
        });
        if !accepted {
            break;
        }
        (groups, scales, accuracy, features) = (c.groups, c.scales, c.accuracy, c.features);
    }
    let t = Instant::now();
    FeatureSpec::for_volume_with_bank(volume, inputs, Some(BankSpec::new(&groups, &scales)?))?;
    let filter_s = t.elapsed().as_secs_f64();
    Ok(BankSuggestion {
        inputs,
        groups,
        scales_mm: scales,
        features,
        full_features,
        accuracy,
        full_accuracy,
        filter_s,
        full_filter_s,
        steps,
    })
}
