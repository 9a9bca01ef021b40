//! The speed/accuracy sweep behind `volpaint bench`: every learner, size,
//! input subset, SVM setting and (with a Vulkan device) GPU path on one
//! volume and one set of strokes, side by side in one run, plus the learner
//! comparison over sample counts, the pruning suggestions, the gain of
//! brick-restricted classification and the auto PRE/POST choice.
//!
//! Accuracy is Dice against the truth when it is known (training then uses
//! all paint), else the balanced accuracy on 30 % of the paint held out of
//! training. Times are best of `repeats` on a machine that may be shared:
//! compare rows within one run.

use std::sync::Arc;
use std::time::Instant;

use serde::Serialize;

use super::{best_of, BenchError};
use crate::classify::apply::classify_volume;
use crate::classify::metrics::{certainty_to_mask, dice};
use crate::classify::mlp::MlpParams;
use crate::classify::model::AnyClassifier;
use crate::classify::prune::{
    self, balanced_accuracy, describe_inputs, fit, training_set, PaintSplit, PruneOptions,
};
use crate::classify::region::{classify_bricks, BrickGrid};
use crate::classify::svm::{gamma_scale, Gamma, Svm, SvmParams};
use crate::classify::train::LearnerChoice;
use crate::classify::{Classifier, TrainingSet};
use crate::features::{FeatureSpec, Inputs, PositionMode};
use crate::gpu::path_choice::{choose_path, PathChoice, PathCosts};
use crate::gpu::raycast::{Frame, Material, RayCaster, RenderSettings};
use crate::gpu::{CertaintyFormat, GpuClassifier, GpuClassifyOptions, GpuContext, WeightSource};
use crate::paint::LabelVolume;
use crate::volume::CuttingPlane;
use crate::volume::Volume;

/// What to sweep.
#[derive(Debug, Clone)]
pub struct SweepGrid {
    pub hidden: Vec<usize>,
    pub input_sets: Vec<Inputs>,
    /// Feature-bank configurations (paper inputs plus bank groups and
    /// scales, as `train --features` / `--scales` take them), each for both
    /// learners on the CPU; the filtering time counts in classify_s.
    pub banks: Vec<(String, Option<String>)>,
    /// (C, γ as a multiple of scikit-learn's "scale").
    pub svm: Vec<(f64, f64)>,
    /// Fractions of the trained SVM's support vectors to keep (largest |α|).
    pub sv_fractions: Vec<f64>,
    /// Sample counts of the learner comparison.
    pub curve_samples: Vec<usize>,
    /// MLP hidden sizes rendered on the GPU (PRE and POST).
    pub gpu_hidden: Vec<usize>,
    pub steps_voxels: Vec<f32>,
    pub frame_px: u32,
}

impl SweepGrid {
    /// Input subsets for the data kind: value; +gradient; +neighbours;
    /// +position (RGB: colour; +neighbours; +position).
    pub fn input_sets(channels: usize) -> Vec<Inputs> {
        let none = Inputs {
            value: true,
            gradient: false,
            neighbors: false,
            position: None,
        };
        let mut sets = vec![none];
        if channels == 1 {
            sets.push(Inputs {
                gradient: true,
                ..none
            });
        }
        let with_nb = Inputs {
            neighbors: true,
            gradient: channels == 1,
            ..none
        };
        sets.push(with_nb);
        sets.push(Inputs {
            position: Some(PositionMode::Grid),
            ..with_nb
        });
        sets
    }

    /// Bank sizes from 4 to 37 inputs: three cheap groups at one, two and
    /// five scales, the default bank, and the default bank with 10 mm.
    pub fn banks() -> Vec<(String, Option<String>)> {
        let cheap = "value,smooth,gradient-magnitude,laplacian";
        vec![
            (cheap.into(), Some("1.6".into())),
            (cheap.into(), Some("1,3.5".into())),
            (cheap.into(), None),
            ("bank".into(), None),
            ("bank".into(), Some("0.7,1,1.6,3.5,5,10".into())),
        ]
    }

    pub fn full(channels: usize) -> SweepGrid {
        SweepGrid {
            hidden: vec![2, 4, 8, 16, 32],
            input_sets: SweepGrid::input_sets(channels),
            banks: SweepGrid::banks(),
            svm: vec![(0.1, 1.0), (1.0, 0.3), (1.0, 1.0), (1.0, 3.0), (10.0, 1.0)],
            sv_fractions: vec![0.5, 0.25, 0.1],
            curve_samples: vec![16, 32, 64, 128, 256, 512, 1024, 2048, 4096, 8192],
            gpu_hidden: vec![2, 8],
            steps_voxels: vec![0.5, 1.0],
            frame_px: 256,
        }
    }

    /// A few configurations of each kind, for tests.
    pub fn quick(channels: usize) -> SweepGrid {
        let sets = SweepGrid::input_sets(channels);
        SweepGrid {
            hidden: vec![2, 8],
            input_sets: vec![sets[0], sets[sets.len() - 1]],
            banks: vec![("value,smooth,laplacian".into(), Some("1,3".into()))],
            svm: vec![(1.0, 1.0)],
            sv_fractions: vec![0.5],
            curve_samples: vec![32, 128],
            gpu_hidden: vec![8],
            steps_voxels: vec![1.0],
            frame_px: 64,
        }
    }
}

/// One measured configuration.
#[derive(Debug, Clone, Serialize, Default)]
pub struct SweepRow {
    pub name: String,
    /// "mlp" or "svm".
    pub learner: String,
    pub hidden: Option<usize>,
    pub svm_c: Option<f64>,
    pub svm_gamma: Option<f64>,
    pub support_vectors: Option<usize>,
    pub inputs: String,
    pub features: usize,
    /// "cpu", "gpu-pre" or "gpu-post".
    pub path: String,
    /// "r16_unorm" / "r32_float" (GPU-PRE).
    pub certainty_format: Option<String>,
    pub step_voxels: Option<f32>,
    pub samples: usize,
    pub train_s: Option<f64>,
    /// Whole-volume classification (CPU: features included; GPU-PRE: the
    /// compute pass with readback).
    pub classify_s: Option<f64>,
    pub render_ms: Option<f64>,
    pub gpu_bytes: Option<usize>,
    pub model_bytes: usize,
    pub accuracy: f64,
    /// "dice" (vs truth) or "held_out_balanced_accuracy".
    pub accuracy_kind: String,
    /// Time to a classified result: classify_s (CPU), classify + one frame
    /// (GPU-PRE), one frame (GPU-POST). The Pareto plot's x axis.
    pub cost_s: f64,
    /// GPU-POST rows (and R32F PRE rows): mean / max of the per-pixel
    /// difference to the R16 PRE frame of the same model and step.
    pub pre_post_diff_mean: Option<f64>,
    pub pre_post_diff_max: Option<f64>,
    /// On the accuracy/cost Pareto front of all rows.
    pub pareto: bool,
}

/// One point of the learner comparison.
#[derive(Debug, Clone, Serialize)]
pub struct CurvePoint {
    pub learner: String,
    pub samples: usize,
    pub support_vectors: Option<usize>,
    pub train_s: f64,
    pub classify_s: f64,
    pub accuracy: f64,
}

/// NN vs SVM on the same strokes at increasing sample counts.
#[derive(Debug, Clone, Serialize)]
pub struct LearnerComparison {
    pub target: f64,
    pub points: Vec<CurvePoint>,
    /// Per learner: fewest samples reaching the target (None: never).
    pub samples_to_target: Vec<(String, Option<usize>)>,
}

/// Brick-restricted classification against the whole volume.
#[derive(Debug, Clone, Serialize)]
pub struct RegionGain {
    pub brick: usize,
    pub whole_volume_s: f64,
    /// The brick path with every brick active (its own overhead).
    pub all_bricks_s: f64,
    /// One cutting plane through the centre (x ≥ centre).
    pub plane_kept_fraction: f64,
    pub plane_s: f64,
    /// A volume edit of an 8³-voxel box: only the touched bricks.
    pub edit_kept_fraction: f64,
    pub edit_s: f64,
    /// Largest |brick path − whole volume| certainty over active voxels.
    pub max_abs_diff: f32,
}

/// Dice vs truth before and after a pruning suggestion.
#[derive(Debug, Clone, Serialize)]
pub struct TruthCheck {
    pub what: String,
    pub dice_before: f64,
    pub dice_after: f64,
}

#[derive(Debug, Clone, Serialize)]
pub struct SweepReport {
    pub machine: String,
    pub date_utc: String,
    pub adapter: Option<String>,
    pub volume: String,
    pub dims: [usize; 3],
    pub threads: usize,
    pub repeats: usize,
    pub rows: Vec<SweepRow>,
    pub learners: LearnerComparison,
    pub prune_mlp: Option<prune::PruneSuggestion>,
    pub prune_svm: Option<prune::PruneSuggestion>,
    pub smallest_hidden: Option<prune::SizeSuggestion>,
    pub sv_prune: Option<prune::SvPruneResult>,
    pub region: Option<RegionGain>,
    /// With truth: Dice before and after each suggestion.
    pub truth_check: Vec<TruthCheck>,
    /// (scene, choice) for a still view and for training in progress.
    pub auto_path: Vec<(String, PathChoice)>,
    pub total_s: f64,
}

/// The scene being measured.
pub struct SweepInput<'a> {
    pub name: String,
    pub volume: &'a Volume,
    pub labels: &'a LabelVolume,
    pub truth: Option<&'a [bool]>,
    pub material: u8,
}

pub struct SweepOptions {
    pub grid: SweepGrid,
    pub repeats: usize,
    pub gpu: Option<Arc<GpuContext>>,
    /// Prune tolerance (held-out balanced accuracy points).
    pub tolerance: f64,
    /// Target of the learner comparison (None: 98 % of the weaker learner's
    /// best accuracy, so both can reach it).
    pub target: Option<f64>,
    /// Progress lines on stderr.
    pub verbose: bool,
}

/// How accuracy is measured for this scene.
enum Scorer<'a> {
    Truth(&'a [bool]),
    HeldOut(Vec<(usize, bool)>),
}

struct Ctx<'a> {
    input: &'a SweepInput<'a>,
    split: PaintSplit,
    scorer: Scorer<'a>,
    repeats: usize,
    verbose: bool,
}

impl Ctx<'_> {
    fn train_items(&self) -> Vec<(usize, bool)> {
        match self.scorer {
            Scorer::Truth(_) => self.split.all(),
            Scorer::HeldOut(_) => self.split.train.clone(),
        }
    }

    fn kind(&self) -> &'static str {
        match self.scorer {
            Scorer::Truth(_) => "dice",
            Scorer::HeldOut(_) => "held_out_balanced_accuracy",
        }
    }

    /// Accuracy of `classifier`; `certainty` (whole volume) when already
    /// computed.
    fn score(
        &self,
        classifier: &dyn Classifier,
        spec: &FeatureSpec,
        certainty: Option<&[f32]>,
    ) -> Result<f64, BenchError> {
        match &self.scorer {
            Scorer::Truth(t) => {
                let owned;
                let c = match certainty {
                    Some(c) => c,
                    None => {
                        owned = classify_volume(classifier, spec, self.input.volume, false)?;
                        &owned
                    }
                };
                Ok(dice(&certainty_to_mask(c, 0.5), t))
            }
            Scorer::HeldOut(items) => {
                let set = training_set(spec, self.input.volume, items)?;
                Ok(balanced_accuracy(classifier, &set))
            }
        }
    }

    fn log(&self, what: &str) {
        if self.verbose {
            eprintln!("bench: {what}");
        }
    }

    /// Trains, classifies (best of repeats) and scores one CPU configuration.
    fn cpu_row(
        &self,
        learner: &LearnerChoice,
        inputs: Inputs,
        items: &[(usize, bool)],
    ) -> Result<(SweepRow, AnyClassifier, FeatureSpec), BenchError> {
        let spec = FeatureSpec::for_volume(self.input.volume, inputs)?;
        let set = training_set(&spec, self.input.volume, items)?;
        let (classifier, train_s) = fit(learner, &set)?;
        let mut row = self.measure(&classifier, &spec, set.len(), Some(train_s))?;
        if let LearnerChoice::Svm(p) = learner {
            row.svm_c = Some(p.c);
        }
        Ok((row, classifier, spec))
    }

    fn measure(
        &self,
        classifier: &AnyClassifier,
        spec: &FeatureSpec,
        samples: usize,
        train_s: Option<f64>,
    ) -> Result<SweepRow, BenchError> {
        let (classify_s, certainty) = best_of(self.repeats, || {
            classify_volume(classifier.as_classifier(), spec, self.input.volume, false)
        });
        let certainty = certainty?;
        let accuracy = self.score(classifier.as_classifier(), spec, Some(&certainty))?;
        let (learner, hidden, gamma, svs) = match classifier {
            AnyClassifier::Mlp(m) => ("mlp", Some(m.hidden()), None, None),
            AnyClassifier::Svm(s) => (
                "svm",
                None,
                Some(s.model().gamma()),
                Some(s.model().n_support()),
            ),
        };
        let name = match classifier {
            AnyClassifier::Mlp(m) => format!("MLP {}-{}-1", spec.len(), m.hidden()),
            AnyClassifier::Svm(s) => format!("SVM {} SVs", s.model().n_support()),
        };
        Ok(SweepRow {
            name,
            learner: learner.into(),
            hidden,
            svm_gamma: gamma,
            support_vectors: svs,
            inputs: describe_inputs(&spec.inputs),
            features: spec.len(),
            path: "cpu".into(),
            samples,
            train_s,
            classify_s: Some(classify_s),
            model_bytes: serde_json::to_string(classifier).map_or(0, |s| s.len()),
            accuracy,
            accuracy_kind: self.kind().into(),
            cost_s: classify_s,
            ..SweepRow::default()
        })
    }
}

/// Runs the whole sweep on `input`.
pub fn run_sweep(input: &SweepInput, options: &SweepOptions) -> Result<SweepReport, BenchError> {
    let start = Instant::now();
    let volume = input.volume;
    let channels = volume.channels();
    let full_inputs = Inputs::all(channels);
    let mlp_default = MlpParams::default();
    let split = PaintSplit::new(
        input.labels,
        input.material,
        Some(LearnerChoice::Mlp(mlp_default.clone()).default_max_samples()),
        0.3,
        0x5357_4545, // "SWEE"
    )?;
    let scorer = match input.truth {
        Some(t) if t.len() == volume.voxel_count() => Scorer::Truth(t),
        Some(t) => {
            return Err(BenchError::Other(format!(
                "truth has {} voxels, the volume {}",
                t.len(),
                volume.voxel_count()
            )))
        }
        None => Scorer::HeldOut(split.held_out.clone()),
    };
    let ctx = Ctx {
        input,
        split,
        scorer,
        repeats: options.repeats,
        verbose: options.verbose,
    };
    let grid = &options.grid;
    let all_items = ctx.train_items();
    // SMO is roughly quadratic in the samples: the SVM gets a balanced
    // subsample of the training voxels (as `train` does by default).
    let svm_cap = LearnerChoice::Svm(SvmParams::default()).default_max_samples();
    let svm_items = balanced_subsample(&all_items, svm_cap);
    let mut rows = Vec::new();

    // MLP sizes on all inputs, then every input subset at hidden 8.
    let mut mlps: Vec<(usize, AnyClassifier, FeatureSpec)> = Vec::new();
    for &h in &grid.hidden {
        ctx.log(&format!("MLP hidden {h}"));
        let learner = LearnerChoice::Mlp(MlpParams {
            hidden: h,
            ..mlp_default.clone()
        });
        let (row, c, spec) = ctx.cpu_row(&learner, full_inputs, &all_items)?;
        rows.push(row);
        mlps.push((h, c, spec));
    }
    for &inputs in &grid.input_sets {
        if inputs == full_inputs {
            continue;
        }
        ctx.log(&format!("inputs {}", describe_inputs(&inputs)));
        let (row, ..) =
            ctx.cpu_row(&LearnerChoice::Mlp(mlp_default.clone()), inputs, &all_items)?;
        rows.push(row);
        let (row, ..) = ctx.cpu_row(
            &LearnerChoice::Svm(SvmParams::default()),
            inputs,
            &svm_items,
        )?;
        rows.push(row);
    }

    // The feature bank by size: filtering + classification against Dice,
    // on the CPU and (with a GPU) GPU-PRE, the bank filtered there too, and
    // for the MLP GPU-POST, the bank's images sampled per ray sample.
    let mut bank_gpu = match &options.gpu {
        Some(gpu) => {
            let mut c = GpuClassifier::new(gpu);
            c.upload(volume).map_err(gpu_err)?;
            let mut caster = RayCaster::new(gpu).map_err(gpu_err)?;
            caster.upload_volume(volume).map_err(gpu_err)?;
            Some((c, caster))
        }
        None => None,
    };
    for (features, scales) in &grid.banks {
        let choice = crate::features::FeatureChoice::parse(features, scales.as_deref(), channels)?;
        // Comma-free (CSV): "value+smooth+laplacian @ 1/3 mm".
        let label = format!(
            "{}{}",
            features.replace(',', "+"),
            scales
                .as_deref()
                .map_or(String::new(), |s| format!(" @ {} mm", s.replace(',', "/")))
        );
        ctx.log(&format!("bank {label}"));
        let t = Instant::now();
        let (spec, planes) = FeatureSpec::for_volume_with_bank(volume, choice.inputs, choice.bank)?;
        let filter_s = t.elapsed().as_secs_f64();
        for (learner, items) in [
            (LearnerChoice::Mlp(mlp_default.clone()), &all_items),
            (LearnerChoice::Svm(SvmParams::default()), &svm_items),
        ] {
            let set = training_set(&spec, volume, items)?;
            let (classifier, train_s) = fit(&learner, &set)?;
            let mut row = ctx.measure(&classifier, &spec, set.len(), Some(train_s))?;
            row.inputs = label.clone();
            row.classify_s = row.classify_s.map(|c| c + filter_s);
            row.cost_s += filter_s;
            if let Some((gpu, caster)) = &mut bank_gpu {
                rows.push(gpu_bank_row(&ctx, gpu, &classifier, &spec, &row)?);
                if matches!(classifier, AnyClassifier::Mlp(_)) {
                    rows.push(gpu_bank_post_row(
                        &ctx,
                        grid,
                        (gpu, caster),
                        &classifier,
                        &spec,
                        &row,
                    )?);
                }
            }
            rows.push(row);
        }
        drop(planes);
        crate::features::BankPlanes::clear_cache();
    }

    // SVM C / γ on all inputs; the default one is pruned by |α|.
    let full_spec = FeatureSpec::for_volume(volume, full_inputs)?;
    let svm_set = training_set(&full_spec, volume, &svm_items)?;
    let scale = gamma_scale(&svm_set.x, svm_set.n_features);
    let mut default_svm: Option<Svm> = None;
    for &(c, g) in &grid.svm {
        ctx.log(&format!("SVM C {c} gamma {g} x scale"));
        let params = SvmParams {
            c,
            gamma: Gamma::Value(scale * g),
            ..SvmParams::default()
        };
        let (row, classifier, _) =
            ctx.cpu_row(&LearnerChoice::Svm(params), full_inputs, &svm_items)?;
        rows.push(row);
        if (c, g) == (1.0, 1.0) || default_svm.is_none() {
            if let AnyClassifier::Svm(s) = classifier {
                default_svm = Some(s);
            }
        }
    }
    if let Some(svm) = &default_svm {
        let n = svm.model().n_support();
        for &f in &grid.sv_fractions {
            let keep = ((n as f64 * f).round() as usize).max(1);
            let reduced = prune::reduced_svm(svm.model(), keep, &svm_set)
                .map_err(crate::classify::prune::PruneError::from)?;
            let classifier = AnyClassifier::Svm(
                Svm::from_model(reduced, svm.params().clone())
                    .map_err(crate::classify::prune::PruneError::from)?,
            );
            let mut row = ctx.measure(&classifier, &full_spec, svm_set.len(), None)?;
            row.name = format!("SVM {keep} of {n} SVs (reduced set)");
            rows.push(row);
        }
    }

    // GPU paths.
    let mut auto_costs: Option<PathCosts> = None;
    if let Some(gpu) = &options.gpu {
        ctx.log("GPU paths");
        let (gpu_rows, costs) = gpu_rows(&ctx, gpu, grid, &mlps, default_svm.as_ref(), &full_spec)?;
        rows.extend(gpu_rows);
        auto_costs = costs;
    }
    mark_pareto(&mut rows);

    ctx.log("learner comparison");
    let learners = learner_curve(&ctx, &full_spec, grid, options.target)?;

    ctx.log("pruning");
    let labels = input.labels;
    let prune_opts = PruneOptions {
        tolerance: options.tolerance,
        repeats: options.repeats,
        ..PruneOptions::default()
    };
    let prune_mlp = Some(prune::suggest_inputs(
        volume,
        labels,
        input.material,
        full_inputs,
        &LearnerChoice::Mlp(mlp_default.clone()),
        &prune_opts,
    )?);
    let prune_svm = Some(prune::suggest_inputs(
        volume,
        labels,
        input.material,
        full_inputs,
        &LearnerChoice::Svm(SvmParams::default()),
        &prune_opts,
    )?);
    let smallest_hidden = Some(prune::smallest_hidden(
        volume,
        labels,
        input.material,
        full_inputs,
        &mlp_default,
        &grid.hidden,
        &prune_opts,
    )?);
    // SV pruning: the default SVM, reduced while its classification of the
    // whole scene (a voxel sample) stays within the tolerance of its own.
    let sv_train = training_set(
        &full_spec,
        volume,
        &balanced_subsample(&ctx.split.train, svm_cap),
    )?;
    let (svm, _) = fit(&LearnerChoice::Svm(SvmParams::default()), &sv_train)?;
    let sv_prune = match &svm {
        AnyClassifier::Svm(svm) => Some(prune::prune_support_vectors(
            svm.model(),
            &prune::voxel_sample(&full_spec, volume, 4000, 1)?,
            &prune::voxel_sample(&full_spec, volume, 20_000, 2)?,
            options.tolerance,
        )?),
        AnyClassifier::Mlp(_) => None,
    };
    // With truth: what the suggestions do to Dice (trained on all paint).
    let mut truth_check = Vec::new();
    if let Scorer::Truth(_) = ctx.scorer {
        let mlp = LearnerChoice::Mlp(mlp_default.clone());
        let svm_l = LearnerChoice::Svm(SvmParams::default());
        for (name, learner, s, items) in [
            ("MLP inputs", &mlp, &prune_mlp, &all_items),
            ("SVM inputs", &svm_l, &prune_svm, &svm_items),
        ] {
            if let Some(s) = s {
                let (full, ..) = ctx.cpu_row(learner, s.baseline_inputs, items)?;
                let (sugg, ..) = ctx.cpu_row(learner, s.inputs, items)?;
                truth_check.push(TruthCheck {
                    what: format!("{name}: {} -> {}", full.inputs, sugg.inputs),
                    dice_before: full.accuracy,
                    dice_after: sugg.accuracy,
                });
            }
        }
        if let (Some(p), AnyClassifier::Svm(full)) = (&sv_prune, &svm) {
            let reduced = Svm::from_model(p.model.clone(), SvmParams::default())
                .map_err(crate::classify::prune::PruneError::from)?;
            truth_check.push(TruthCheck {
                what: format!("SVM support vectors: {} -> {}", p.original, p.kept),
                dice_before: ctx.score(full, &full_spec, None)?,
                dice_after: ctx.score(&reduced, &full_spec, None)?,
            });
        }
    }

    ctx.log("brick-restricted classification");
    let region = mlps
        .iter()
        .find(|(h, ..)| *h == 8)
        .or(mlps.first())
        .map(|(_, c, spec)| region_gain(&ctx, c.as_classifier(), spec))
        .transpose()?;

    let auto_path = auto_choices(auto_costs);
    Ok(SweepReport {
        machine: machine_description(),
        date_utc: date_utc(),
        adapter: options.gpu.as_ref().map(|g| {
            let a = g.adapter();
            format!("{} ({} {})", a.name, a.driver_name, a.driver_info)
        }),
        volume: input.name.clone(),
        dims: volume.dims(),
        threads: rayon::current_num_threads(),
        repeats: options.repeats,
        rows,
        learners,
        prune_mlp,
        prune_svm,
        smallest_hidden,
        sv_prune,
        region,
        truth_check,
        auto_path,
        total_s: start.elapsed().as_secs_f64(),
    })
}

/// Up to `cap` items, each class keeping up to half (as training does).
fn balanced_subsample(items: &[(usize, bool)], cap: usize) -> Vec<(usize, bool)> {
    if items.len() <= cap {
        return items.to_vec();
    }
    let (ins, outs): (Vec<_>, Vec<_>) = items.iter().partition(|&&(_, c)| c);
    let take_in = ins.len().min((cap / 2).max(cap.saturating_sub(outs.len())));
    let take_out = outs.len().min(cap - take_in);
    // Evenly strided: deterministic and spread over the strokes.
    let pick = |v: &[(usize, bool)], k: usize| -> Vec<(usize, bool)> {
        (0..k).map(|i| v[i * v.len() / k.max(1)]).collect()
    };
    let mut out = pick(&ins, take_in);
    out.extend(pick(&outs, take_out));
    out.sort_unstable();
    out
}

fn learner_curve(
    ctx: &Ctx,
    spec: &FeatureSpec,
    grid: &SweepGrid,
    target: Option<f64>,
) -> Result<LearnerComparison, BenchError> {
    let items = ctx.train_items();
    let mut points = Vec::new();
    for (name, learner) in [
        ("mlp", LearnerChoice::Mlp(MlpParams::default())),
        ("svm", LearnerChoice::Svm(SvmParams::default())),
    ] {
        let cap = learner.default_max_samples().min(items.len());
        let mut counts: Vec<usize> = grid
            .curve_samples
            .iter()
            .copied()
            .filter(|&n| n < cap)
            .collect();
        counts.push(cap);
        for n in counts {
            let sub = balanced_subsample(&items, n);
            let set: TrainingSet = training_set(spec, ctx.input.volume, &sub)?;
            if set.count_in() == 0 || set.count_in() == set.len() {
                continue;
            }
            let (classifier, train_s) = fit(&learner, &set)?;
            let (classify_s, certainty) = best_of(1, || {
                classify_volume(classifier.as_classifier(), spec, ctx.input.volume, false)
            });
            let accuracy = ctx.score(classifier.as_classifier(), spec, Some(&certainty?))?;
            points.push(CurvePoint {
                learner: name.into(),
                samples: set.len(),
                support_vectors: match &classifier {
                    AnyClassifier::Svm(s) => Some(s.model().n_support()),
                    AnyClassifier::Mlp(_) => None,
                },
                train_s,
                classify_s,
                accuracy,
            });
        }
    }
    let best = |l: &str| {
        points
            .iter()
            .filter(|p| p.learner == l)
            .map(|p| p.accuracy)
            .fold(f64::NEG_INFINITY, f64::max)
    };
    let target = target.unwrap_or_else(|| 0.98 * best("mlp").min(best("svm")));
    let samples_to_target = ["mlp", "svm"]
        .iter()
        .map(|&l| {
            let n = points
                .iter()
                .filter(|p| p.learner == l && p.accuracy >= target)
                .map(|p| p.samples)
                .min();
            (l.to_string(), n)
        })
        .collect();
    Ok(LearnerComparison {
        target,
        points,
        samples_to_target,
    })
}

fn region_gain(
    ctx: &Ctx,
    classifier: &dyn Classifier,
    spec: &FeatureSpec,
) -> Result<RegionGain, BenchError> {
    let volume = ctx.input.volume;
    let dims = volume.dims();
    let grid = BrickGrid::new(dims, 16);
    let repeats = ctx.repeats.max(5);
    let (whole_volume_s, reference) =
        best_of(repeats, || classify_volume(classifier, spec, volume, false));
    let reference = reference?;
    let mut out = vec![0.0f32; volume.voxel_count()];
    let all = vec![true; grid.len()];
    let (all_bricks_s, r) = best_of(repeats, || {
        classify_bricks(classifier, spec, volume, &grid, &all, &mut out)
    });
    r?;
    let max_abs_diff = out
        .iter()
        .zip(&reference)
        .map(|(a, b)| (a - b).abs())
        .fold(0.0f32, f32::max);
    let spacing = volume.spacing_mm();
    let centre_mm = 0.5 * dims[0] as f32 * spacing[0];
    let plane = CuttingPlane::axis(0, centre_mm, true);
    let kept = grid.kept_by_planes(spacing, &[plane]);
    let (plane_s, r) = best_of(repeats, || {
        classify_bricks(classifier, spec, volume, &grid, &kept, &mut out)
    });
    r?;
    // An 8³ edit at the centre.
    let c = dims.map(|d| d / 2);
    let mut changed = Vec::new();
    for z in c[2].saturating_sub(4)..(c[2] + 4).min(dims[2]) {
        for y in c[1].saturating_sub(4)..(c[1] + 4).min(dims[1]) {
            for x in c[0].saturating_sub(4)..(c[0] + 4).min(dims[0]) {
                changed.push((z * dims[1] + y) * dims[0] + x);
            }
        }
    }
    let touched = grid.touched_by(&changed);
    let (edit_s, r) = best_of(repeats, || {
        classify_bricks(classifier, spec, volume, &grid, &touched, &mut out)
    });
    r?;
    let frac = |f: &[bool]| f.iter().filter(|&&k| k).count() as f64 / f.len().max(1) as f64;
    Ok(RegionGain {
        brick: grid.brick,
        whole_volume_s,
        all_bricks_s,
        plane_kept_fraction: frac(&kept),
        plane_s,
        edit_kept_fraction: frac(&touched),
        edit_s,
        max_abs_diff,
    })
}

/// The auto PRE/POST choice for a still view and for training in progress
/// (weights changing every 100 ms, camera still / orbiting at 10 fps).
fn auto_choices(costs: Option<PathCosts>) -> Vec<(String, PathChoice)> {
    let Some(c) = costs else { return Vec::new() };
    vec![
        (
            "still view".into(),
            choose_path(&PathCosts {
                weights_change_every_s: None,
                frame_every_s: None,
                ..c
            }),
        ),
        (
            "training, weights change every 100 ms".into(),
            choose_path(&PathCosts {
                weights_change_every_s: Some(0.1),
                frame_every_s: None,
                ..c
            }),
        ),
        (
            "training every 2 s, camera orbiting at 10 fps".into(),
            choose_path(&PathCosts {
                weights_change_every_s: Some(2.0),
                frame_every_s: Some(0.1),
                ..c
            }),
        ),
    ]
}

/// GPU-PRE of a bank model: the bank filtered on the GPU, then the compute
/// classification and readback (best of `repeats`, each filtering afresh,
/// as the CPU row's time includes its filtering).
fn gpu_bank_row(
    ctx: &Ctx,
    gpu: &mut GpuClassifier,
    classifier: &AnyClassifier,
    spec: &FeatureSpec,
    cpu_row: &SweepRow,
) -> Result<SweepRow, BenchError> {
    if let Err(why) = crate::gpu::bank::fits_gpu(spec) {
        return Err(BenchError::Other(format!("GPU-PRE bank row: {why}")));
    }
    let opts = GpuClassifyOptions::default();
    let (classify_s, out) = best_of(ctx.repeats.clamp(1, 2), || {
        gpu.forget_bank();
        gpu.classify(classifier, spec, &opts)
    });
    let out = out.map_err(gpu_err)?;
    let accuracy = ctx.score(classifier.as_classifier(), spec, Some(&out.values))?;
    let bank = out.bank_memory.unwrap_or_default();
    let voxels = ctx.input.volume.voxel_count();
    Ok(SweepRow {
        path: "gpu-pre".into(),
        certainty_format: Some(format_name(opts.format).into()),
        classify_s: Some(classify_s),
        // Volume texture, the bank's images and pass planes at their peak,
        // the R16 certainty.
        gpu_bytes: Some(
            gpu.shared_volume().map_or(0, |v| v.byte_len())
                + bank.peak_bytes() as usize
                + 2 * voxels,
        ),
        accuracy,
        cost_s: classify_s,
        pareto: false,
        ..cpu_row.clone()
    })
}

/// GPU-POST of a bank MLP at the grid's first step: the bank filtered on
/// the GPU into sampled images once (the first frame, logged), then the
/// best of `repeats` frames. The difference is against a PRE frame of the
/// same model (GPU-PRE certainty, no skipping on either side).
fn gpu_bank_post_row(
    ctx: &Ctx,
    grid: &SweepGrid,
    (gpu, caster): (&mut GpuClassifier, &mut RayCaster),
    classifier: &AnyClassifier,
    spec: &FeatureSpec,
    cpu_row: &SweepRow,
) -> Result<SweepRow, BenchError> {
    let material = bench_material();
    let step = grid.steps_voxels.first().copied().unwrap_or(1.0);
    let settings = RenderSettings {
        width: grid.frame_px,
        height: grid.frame_px,
        step_voxels: step,
        ..RenderSettings::default()
    };
    let mut post = || {
        caster.render_post(
            &[classifier],
            spec,
            &[material],
            &settings,
            WeightSource::Auto,
        )
    };
    let t = Instant::now();
    post().map_err(gpu_err)?;
    ctx.log(&format!(
        "GPU-POST bank: first frame (filtering the bank, building the pipeline) {:.2} s",
        t.elapsed().as_secs_f64()
    ));
    let mut frame_s = f64::INFINITY;
    let mut frame = None;
    for _ in 0..ctx.repeats.clamp(1, 2) {
        let f = post().map_err(gpu_err)?;
        frame_s = frame_s.min(f.wall_s);
        frame = Some(f);
    }
    let frame = frame.ok_or_else(|| BenchError::Other("no frame".into()))?;
    let mut image = gpu
        .classify_to_image(classifier, spec, &GpuClassifyOptions::default())
        .map_err(gpu_err)?
        .image;
    let pre = caster
        .render_pre(&mut [&mut image], None, &[material], &settings)
        .map_err(gpu_err)?;
    let diff = frame.diff(&pre, 8.0 / 255.0).map_err(gpu_err)?;
    Ok(SweepRow {
        path: "gpu-post".into(),
        certainty_format: None,
        step_voxels: Some(step),
        classify_s: None,
        render_ms: Some(frame_s * 1e3),
        gpu_bytes: Some(post_gpu_bytes(caster, classifier)),
        // The same network per ray sample: the CPU row's Dice (as for the
        // paper's inputs' POST rows).
        accuracy: cpu_row.accuracy,
        cost_s: frame_s,
        pre_post_diff_mean: Some(diff.mean),
        pre_post_diff_max: Some(diff.max),
        pareto: false,
        ..cpu_row.clone()
    })
}

/// GPU memory of a POST frame: the volume, the images derived from it
/// (normals, neighbourhood, a bank's images) and the weights.
fn post_gpu_bytes(caster: &RayCaster, classifier: &AnyClassifier) -> usize {
    let weights = match classifier {
        AnyClassifier::Mlp(m) => 4 * m.parameters().len(),
        AnyClassifier::Svm(_) => 0,
    };
    caster.volume_bytes()
        + caster.normals_bytes()
        + caster.neighbourhood_bytes()
        + caster.bank_bytes()
        + weights
}

/// The material every GPU row renders with.
fn bench_material() -> Material {
    Material {
        max_opacity: 0.3,
        ..Material::new([1.0, 0.6, 0.4])
    }
}

fn format_name(f: CertaintyFormat) -> &'static str {
    match f {
        CertaintyFormat::R16Unorm => "r16_unorm",
        CertaintyFormat::R32Float => "r32_float",
    }
}

/// GPU-PRE (R16 and R32F certainty) and GPU-POST rows for the MLPs of
/// `grid.gpu_hidden` (and GPU-PRE for the SVM), at each step size.
fn gpu_rows(
    ctx: &Ctx,
    gpu: &Arc<GpuContext>,
    grid: &SweepGrid,
    mlps: &[(usize, AnyClassifier, FeatureSpec)],
    svm: Option<&Svm>,
    full_spec: &FeatureSpec,
) -> Result<(Vec<SweepRow>, Option<PathCosts>), BenchError> {
    let volume = ctx.input.volume;
    let mut classifier_gpu = GpuClassifier::new(gpu);
    classifier_gpu.upload(volume).map_err(gpu_err)?;
    let mut caster = RayCaster::new(gpu).map_err(gpu_err)?;
    caster.upload_volume(volume).map_err(gpu_err)?;
    let material = bench_material();
    let mut rows = Vec::new();
    let mut costs = None;
    let svm_classifier = svm.map(|s| AnyClassifier::Svm(s.clone()));
    let mut models: Vec<(&AnyClassifier, &FeatureSpec)> = mlps
        .iter()
        .filter(|(h, ..)| grid.gpu_hidden.contains(h))
        .map(|(_, c, s)| (c, s))
        .collect();
    if let Some(c) = &svm_classifier {
        models.push((c, full_spec));
    }
    // lavapipe's first dispatch and pipeline builds are slow: one warm-up.
    if let Some((c, s)) = models.first() {
        classifier_gpu
            .classify(c, s, &GpuClassifyOptions::default())
            .map_err(gpu_err)?;
    }
    // lavapipe frames and dispatches are slow: at most two repeats on the GPU.
    let repeats = ctx.repeats.clamp(1, 2);
    for (classifier, spec) in models {
        let base = ctx.measure(classifier, spec, 0, None)?;
        let is_mlp = matches!(classifier, AnyClassifier::Mlp(_));
        let settings_at = |step: f32| RenderSettings {
            width: grid.frame_px,
            height: grid.frame_px,
            step_voxels: step,
            ..RenderSettings::default()
        };
        // The R16 PRE frame per step, for the R32F and POST differences.
        let mut pre_r16: Vec<Option<Frame>> = vec![None; grid.steps_voxels.len()];
        let mut pre_pass_r16_s = 0.0;
        let mut pre_frame_first_step_s = 0.0;
        // Certainty storage changes the classification pass, not the rays:
        // classify once per format, render at every step.
        // The SVM's GPU pass is the slow one on lavapipe: R16 only.
        let formats: &[CertaintyFormat] = if is_mlp {
            &[CertaintyFormat::R16Unorm, CertaintyFormat::R32Float]
        } else {
            &[CertaintyFormat::R16Unorm]
        };
        for &format in formats {
            let opts = GpuClassifyOptions {
                format,
                ..GpuClassifyOptions::default()
            };
            let (classify_s, out) =
                best_of(repeats, || classifier_gpu.classify(classifier, spec, &opts));
            let out = out.map_err(gpu_err)?;
            let accuracy = ctx.score(classifier.as_classifier(), spec, Some(&out.values))?;
            let start = Instant::now();
            let mut image = classifier_gpu
                .classify_to_image(classifier, spec, &opts)
                .map_err(gpu_err)?
                .image;
            let mut images = [&mut image];
            let occupancy = caster.build_occupancy(&mut images).map_err(gpu_err)?;
            let pre_pass_s = start.elapsed().as_secs_f64();
            let bricks: usize = occupancy.bricks().iter().map(|&b| b as usize).product();
            for (k, &step) in grid.steps_voxels.iter().enumerate() {
                // R32F at the first step only: storage, not step, is its point.
                if format == CertaintyFormat::R32Float && k > 0 {
                    continue;
                }
                let settings = settings_at(step);
                let mut frame_s = f64::INFINITY;
                let mut frame = None;
                for _ in 0..repeats {
                    let f = caster
                        .render_pre(&mut images, Some(&occupancy), &[material], &settings)
                        .map_err(gpu_err)?;
                    frame_s = frame_s.min(f.wall_s);
                    frame = Some(f);
                }
                let frame = frame.ok_or_else(|| BenchError::Other("no frame".into()))?;
                let gpu_bytes = caster.volume_bytes()
                    + caster.normals_bytes()
                    + images[0].byte_len()
                    + 4 * bricks;
                let diff = match &pre_r16[k] {
                    Some(r16) => Some(frame.diff(r16, 8.0 / 255.0).map_err(gpu_err)?),
                    None => None,
                };
                rows.push(SweepRow {
                    path: "gpu-pre".into(),
                    certainty_format: Some(format_name(format).into()),
                    step_voxels: Some(step),
                    samples: 0,
                    train_s: None,
                    classify_s: Some(classify_s),
                    render_ms: Some(frame_s * 1e3),
                    gpu_bytes: Some(gpu_bytes),
                    accuracy,
                    cost_s: classify_s + frame_s,
                    pre_post_diff_mean: diff.as_ref().map(|d| d.mean),
                    pre_post_diff_max: diff.as_ref().map(|d| d.max),
                    ..base.clone()
                });
                if format == CertaintyFormat::R16Unorm {
                    if k == 0 {
                        pre_pass_r16_s = pre_pass_s;
                        pre_frame_first_step_s = frame_s;
                    }
                    pre_r16[k] = Some(frame);
                }
            }
        }
        if !is_mlp {
            continue;
        }
        for (k, &step) in grid.steps_voxels.iter().enumerate() {
            let settings = settings_at(step);
            let mut frame_s = f64::INFINITY;
            let mut frame = None;
            for _ in 0..repeats {
                let f = caster
                    .render_post(
                        &[classifier],
                        spec,
                        &[material],
                        &settings,
                        WeightSource::Auto,
                    )
                    .map_err(gpu_err)?;
                frame_s = frame_s.min(f.wall_s);
                frame = Some(f);
            }
            let frame = frame.ok_or_else(|| BenchError::Other("no frame".into()))?;
            let diff = match &pre_r16[k] {
                Some(pre) => Some(frame.diff(pre, 8.0 / 255.0).map_err(gpu_err)?),
                None => None,
            };
            rows.push(SweepRow {
                path: "gpu-post".into(),
                step_voxels: Some(step),
                samples: 0,
                train_s: None,
                classify_s: None,
                render_ms: Some(frame_s * 1e3),
                gpu_bytes: Some(post_gpu_bytes(&caster, classifier)),
                // POST evaluates the same network per ray sample: its Dice is
                // the CPU row's (the per-sample certainty is not read back).
                accuracy: base.accuracy,
                cost_s: frame_s,
                pre_post_diff_mean: diff.as_ref().map(|d| d.mean),
                pre_post_diff_max: diff.as_ref().map(|d| d.max),
                ..base.clone()
            });
            // Auto PRE/POST costs from the paper's net (hidden 8), first step.
            if k == 0
                && (costs.is_none()
                    || matches!(classifier, AnyClassifier::Mlp(m) if m.hidden() == 8))
            {
                costs = Some(PathCosts {
                    pre_classify_s: pre_pass_r16_s,
                    pre_frame_s: pre_frame_first_step_s,
                    post_frame_s: Some(frame_s),
                    weights_change_every_s: None,
                    frame_every_s: None,
                    post_extra_bytes: caster.planned_bank_bytes(spec) as u64,
                    gpu_budget_bytes: Some(caster.context().adapter().device_local_heap_bytes),
                });
            }
        }
    }
    Ok((rows, costs))
}

fn gpu_err(e: impl std::fmt::Display) -> BenchError {
    BenchError::Other(format!("GPU: {e}"))
}

/// Marks the rows no other row beats on both accuracy and cost.
pub fn mark_pareto(rows: &mut [SweepRow]) {
    let snapshot: Vec<(f64, f64)> = rows.iter().map(|r| (r.accuracy, r.cost_s)).collect();
    for (i, r) in rows.iter_mut().enumerate() {
        let (a, c) = snapshot[i];
        r.pareto = !snapshot
            .iter()
            .enumerate()
            .any(|(j, &(a2, c2))| j != i && a2 >= a && c2 <= c && (a2 > a || c2 < c));
    }
}

/// CPU model and core count (Linux /proc/cpuinfo; "unknown CPU" elsewhere).
pub fn machine_description() -> String {
    let model = std::fs::read_to_string("/proc/cpuinfo")
        .ok()
        .and_then(|s| {
            s.lines()
                .find(|l| l.starts_with("model name"))
                .and_then(|l| l.split(':').nth(1))
                .map(|m| m.trim().to_string())
        })
        .unwrap_or_else(|| "unknown CPU".into());
    let cores = std::thread::available_parallelism().map_or(1, |n| n.get());
    format!("{model}, {cores} cores")
}

/// Today's date and time in UTC (`YYYY-MM-DD HH:MM`), from the system clock.
pub fn date_utc() -> String {
    let secs = std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map_or(0, |d| d.as_secs()) as i64;
    let (days, rem) = (secs.div_euclid(86_400), secs.rem_euclid(86_400));
    // Howard Hinnant's civil_from_days.
    let z = days + 719_468;
    let era = z.div_euclid(146_097);
    let doe = z - era * 146_097;
    let yoe = (doe - doe / 1460 + doe / 36_524 - doe / 146_096) / 365;
    let doy = doe - (365 * yoe + yoe / 4 - yoe / 100);
    let mp = (5 * doy + 2) / 153;
    let day = doy - (153 * mp + 2) / 5 + 1;
    let month = if mp < 10 { mp + 3 } else { mp - 9 };
    let year = yoe + era * 400 + i64::from(month <= 2);
    format!(
        "{year:04}-{month:02}-{day:02} {:02}:{:02}",
        rem / 3600,
        (rem % 3600) / 60
    )
}

/// The rows as CSV (header + one line per row; strings quoted).
pub fn to_csv(rows: &[SweepRow]) -> String {
    let q = |s: &str| format!("\"{}\"", s.replace('"', "\"\""));
    let o = |v: Option<f64>| v.map_or(String::new(), |v| format!("{v}"));
    let mut s = String::from(
        "name,learner,hidden,svm_c,svm_gamma,support_vectors,inputs,features,path,certainty_format,step_voxels,samples,train_s,classify_s,render_ms,gpu_bytes,model_bytes,accuracy,accuracy_kind,cost_s,pre_post_diff_mean,pre_post_diff_max,pareto\n",
    );
    for r in rows {
        let fields = [
            q(&r.name),
            q(&r.learner),
            r.hidden.map_or(String::new(), |v| v.to_string()),
            o(r.svm_c),
            o(r.svm_gamma),
            r.support_vectors.map_or(String::new(), |v| v.to_string()),
            q(&r.inputs),
            r.features.to_string(),
            q(&r.path),
            r.certainty_format.as_deref().map_or(String::new(), q),
            r.step_voxels.map_or(String::new(), |v| v.to_string()),
            r.samples.to_string(),
            o(r.train_s),
            o(r.classify_s),
            o(r.render_ms),
            r.gpu_bytes.map_or(String::new(), |v| v.to_string()),
            r.model_bytes.to_string(),
            r.accuracy.to_string(),
            q(&r.accuracy_kind),
            r.cost_s.to_string(),
            o(r.pre_post_diff_mean),
            o(r.pre_post_diff_max),
            r.pareto.to_string(),
        ];
        s.push_str(&fields.join(","));
        s.push('\n');
    }
    s
}

/// A plain-text (Markdown) table of the report: rows, learner comparison,
/// pruning, brick gain, auto choice.
pub fn format_report(r: &SweepReport) -> String {
    let mut s = format!(
        "volpaint bench sweep: {} {:?}, {}, {} threads, best of {}, {}{}\n\n",
        r.volume,
        r.dims,
        r.machine,
        r.threads,
        r.repeats,
        r.date_utc,
        r.adapter
            .as_ref()
            .map_or(String::new(), |a| format!(", Vulkan: {a}"))
    );
    let kind = r
        .rows
        .first()
        .map_or("accuracy", |r| r.accuracy_kind.as_str());
    s.push_str(&format!(
        "| configuration | inputs | path | storage | step | samples | train s | classify s | ms/frame | GPU MiB | model B | {kind} | PRE diff mean/max | Pareto |\n|---|---|---|---|---|---|---|---|---|---|---|---|---|---|\n"
    ));
    let o = |v: Option<f64>, p: usize| v.map_or("–".to_string(), |v| format!("{v:.p$}"));
    for row in &r.rows {
        s.push_str(&format!(
            "| {}{} | {} | {} | {} | {} | {} | {} | {} | {} | {} | {} | {:.4} | {} | {} |\n",
            row.name,
            match (row.svm_c, row.learner.as_str(), row.path.as_str()) {
                (Some(c), "svm", "cpu") =>
                    format!(" (C {c}, γ {:.3})", row.svm_gamma.unwrap_or(0.0)),
                _ => String::new(),
            },
            row.inputs,
            row.path,
            row.certainty_format.as_deref().unwrap_or("–"),
            row.step_voxels.map_or("–".into(), |v| v.to_string()),
            if row.samples == 0 {
                "–".into()
            } else {
                row.samples.to_string()
            },
            o(row.train_s, 3),
            o(row.classify_s, 3),
            o(row.render_ms, 1),
            o(row.gpu_bytes.map(|b| b as f64 / (1u64 << 20) as f64), 1),
            row.model_bytes,
            row.accuracy,
            match (row.pre_post_diff_mean, row.pre_post_diff_max) {
                (Some(a), Some(b)) => format!("{a:.4} / {b:.3}"),
                _ => "–".into(),
            },
            if row.pareto { "●" } else { "" }
        ));
    }
    let l = &r.learners;
    s.push_str(&format!(
        "\nLearner comparison (same strokes, balanced subsamples; target {kind} {:.4}):\n\n| learner | samples | SVs | train s | classify s | {kind} |\n|---|---|---|---|---|---|\n",
        l.target
    ));
    for p in &l.points {
        s.push_str(&format!(
            "| {} | {} | {} | {:.3} | {:.3} | {:.4} |\n",
            p.learner,
            p.samples,
            p.support_vectors.map_or("–".into(), |v| v.to_string()),
            p.train_s,
            p.classify_s,
            p.accuracy
        ));
    }
    for (learner, n) in &l.samples_to_target {
        s.push_str(&format!(
            "\nsamples to reach the target, {learner}: {}",
            n.map_or("not reached".into(), |n| n.to_string())
        ));
    }
    s.push('\n');
    for p in [&r.prune_mlp, &r.prune_svm].into_iter().flatten() {
        s.push_str(&format!("\ninput pruning: {}\n", p.summary()));
        for g in &p.importance {
            s.push_str(&format!(
                "  permutation importance {:<10} ({} features): {:+.4}\n",
                g.group.name(),
                g.features,
                g.accuracy_drop
            ));
        }
        for st in &p.steps {
            s.push_str(&format!(
                "  without {:<10} -> {} ({} features): held-out {:.4}, scene agreement {:.4}{}\n",
                st.removed.name(),
                st.inputs,
                st.features,
                st.accuracy,
                st.agreement,
                if st.accepted {
                    " accepted"
                } else {
                    " rejected"
                }
            ));
        }
    }
    if let Some(h) = &r.smallest_hidden {
        s.push_str(&format!(
            "\nsmallest MLP hidden layer within {:.4} of the best ({:.4}): {} ({:.4}); tried {}\n",
            h.tolerance,
            h.best_accuracy,
            h.hidden,
            h.accuracy,
            h.candidates
                .iter()
                .map(|c| format!(
                    "{}: {:.4} ({} ms)",
                    c.hidden,
                    c.accuracy,
                    c.classify_ms.map_or("–".into(), |m| format!("{m:.0}"))
                ))
                .collect::<Vec<_>>()
                .join(", ")
        ));
    }
    if let Some(p) = &r.sv_prune {
        s.push_str(&format!(
            "fewest SVs (reduced set) agreeing with the full SVM to Dice ≥ {:.4} on 20 000 random voxels: {} of {} ({:.4}); tried {}\n",
            1.0 - p.tolerance,
            p.kept,
            p.original,
            p.agreement,
            p.candidates
                .iter()
                .map(|c| format!("{}: {:.4}", c.kept, c.agreement))
                .collect::<Vec<_>>()
                .join(", ")
        ));
    }
    if let Some(g) = &r.region {
        s.push_str(&format!(
            "\nbrick-restricted classification ({}³ bricks): whole volume {:.3} s, all bricks {:.3} s; cutting plane at the centre keeps {:.0} % -> {:.3} s ({:.2}x); 8³ volume edit touches {:.1} % -> {:.4} s ({:.0}x); max |diff| {:.1e}\n",
            g.brick,
            g.whole_volume_s,
            g.all_bricks_s,
            100.0 * g.plane_kept_fraction,
            g.plane_s,
            g.whole_volume_s / g.plane_s,
            100.0 * g.edit_kept_fraction,
            g.edit_s,
            g.whole_volume_s / g.edit_s,
            g.max_abs_diff
        ));
    }
    for t in &r.truth_check {
        s.push_str(&format!(
            "Dice vs truth, {}: {:.4} -> {:.4}\n",
            t.what, t.dice_before, t.dice_after
        ));
    }
    for (scene, c) in &r.auto_path {
        s.push_str(&format!("auto path, {scene}: {}\n", c.reason));
    }
    s.push_str(&format!("\nsweep took {:.1} s\n", r.total_s));
    s
}
