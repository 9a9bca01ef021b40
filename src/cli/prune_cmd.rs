//! `volpaint prune`: the smallest input set (and hidden layer / support
//! vectors) within an accuracy tolerance on held-out paint, and the
//! classification time it saves.

use crate::paint::phantom_strokes;
use std::path::PathBuf;

use anyhow::{bail, Result};
use clap::Args;

use super::train_cmd::LearnerArgs;
use super::RawArgs;
use crate::classify::prune::{self, PaintSplit, PruneOptions};
use crate::classify::train::LearnerChoice;
use crate::features::FeatureSpec;
use crate::paint::PaintSession;
use crate::volume::phantom::{self, PhantomParams};

#[derive(Debug, Args)]
pub struct PruneArgs {
    /// Volume (default: the phantom at --size with its built-in strokes).
    #[arg(long)]
    pub volume: Option<PathBuf>,
    /// Labels for --volume.
    #[arg(long, requires = "volume")]
    pub labels: Option<PathBuf>,
    #[arg(long, default_value_t = 64)]
    pub size: usize,
    /// Material (1-based).
    #[arg(long, default_value_t = 1)]
    pub material: u8,
    #[command(flatten)]
    pub learner: LearnerArgs,
    /// Largest accepted loss of held-out balanced accuracy (0.01 = 1 point).
    #[arg(long, default_value_t = 0.01)]
    pub tolerance: f64,
    /// Smallest accepted scene agreement is 1 - this: Dice between the pruned
    /// and the full model's "in" voxels on 20 000 random voxels.
    #[arg(long, default_value_t = 0.05)]
    pub agreement_tolerance: f64,
    /// Fraction of the paint held out for scoring.
    #[arg(long, default_value_t = 0.3)]
    pub held_out: f64,
    /// MLP: also find the smallest of these hidden sizes within the tolerance.
    #[arg(long, value_delimiter = ',', default_value = "2,4,8,16,32")]
    pub hidden_sizes: Vec<usize>,
    /// Write the suggestion(s) as JSON here.
    #[arg(long)]
    pub json: Option<PathBuf>,
    #[command(flatten)]
    pub raw: RawArgs,
}

pub fn run(args: PruneArgs) -> Result<()> {
    if !(args.tolerance.is_finite() && args.tolerance >= 0.0) {
        bail!(
            "--tolerance must be a finite number >= 0, got {}",
            args.tolerance
        );
    }
    let (volume, labels) = match (&args.volume, &args.labels) {
        (Some(v), Some(l)) => {
            let volume = super::load_volume(v, &args.raw)?;
            let labels = super::train_cmd::load_labels(l, &volume)?;
            (volume, labels)
        }
        (Some(_), None) => bail!("--volume needs --labels (the paint to prune from)"),
        _ => {
            let ph = phantom::generate(&PhantomParams {
                size: args.size,
                ..PhantomParams::default()
            })?;
            let mut paint = PaintSession::for_volume(&ph.volume);
            for s in &phantom_strokes(&ph) {
                paint.apply(s)?;
            }
            (ph.volume, paint.into_labels())
        }
    };
    let choice = args.learner.feature_choice(volume.channels())?;
    let inputs = choice.inputs;
    let learner = args.learner.learner()?;
    let options = PruneOptions {
        tolerance: args.tolerance,
        held_out_fraction: args.held_out,
        max_samples: args.learner.max_samples.map(|m| m as usize),
        agreement_tolerance: args.agreement_tolerance,
        ..PruneOptions::default()
    };
    if let Some(bank) = choice.bank {
        // The bank: eliminate groups and scales (the paper's inputs stay).
        let s = crate::classify::prune_bank::suggest_bank(
            &volume,
            &labels,
            args.material,
            inputs,
            bank,
            &learner,
            &options,
        )?;
        println!("{}", s.summary());
        for step in &s.steps {
            println!(
                "  without {:<22} -> {} inputs: held-out {:.4}, scene agreement {:.4} ({})",
                step.removed,
                step.features,
                step.accuracy,
                step.agreement,
                if step.accepted {
                    "accepted"
                } else {
                    "rejected"
                }
            );
        }
        if let Some(path) = &args.json {
            crate::volume::write_atomic(path, serde_json::to_string_pretty(&s)?.as_bytes())?;
            println!("wrote {}", path.display());
        }
        return Ok(());
    }
    let suggestion =
        prune::suggest_inputs(&volume, &labels, args.material, inputs, &learner, &options)?;
    println!("{}", suggestion.summary());
    for g in &suggestion.importance {
        println!(
            "  permutation importance of {:<10} ({} features): {:+.4}",
            g.group.name(),
            g.features,
            g.accuracy_drop
        );
    }
    for s in &suggestion.steps {
        println!(
            "  without {:<10} -> {} ({} features): held-out {:.4}, scene agreement {:.4} ({})",
            s.removed.name(),
            s.inputs,
            s.features,
            s.accuracy,
            s.agreement,
            if s.accepted { "accepted" } else { "rejected" }
        );
    }
    let mut extra = serde_json::Map::new();
    match &learner {
        LearnerChoice::Mlp(p) => {
            let h = prune::smallest_hidden(
                &volume,
                &labels,
                args.material,
                suggestion.inputs,
                p,
                &args.hidden_sizes,
                &options,
            )?;
            println!(
                "smallest hidden layer with the suggested inputs: {} (held-out {:.4}, best {:.4})",
                h.hidden, h.accuracy, h.best_accuracy
            );
            extra.insert("smallest_hidden".into(), serde_json::to_value(&h)?);
        }
        LearnerChoice::Svm(p) => {
            let split = PaintSplit::new(
                &labels,
                args.material,
                Some(learner.default_max_samples()),
                args.held_out,
                options.seed,
            )?;
            let spec = FeatureSpec::for_volume(&volume, suggestion.inputs)?;
            let train = prune::training_set(&spec, &volume, &split.train)?;
            let held = prune::training_set(&spec, &volume, &split.held_out)?;
            let (svm, _) = prune::fit(&LearnerChoice::Svm(p.clone()), &train)?;
            if let crate::classify::model::AnyClassifier::Svm(svm) = svm {
                let _ = held;
                let r = prune::prune_support_vectors(
                    svm.model(),
                    &prune::voxel_sample(&spec, &volume, 4000, 1)?,
                    &prune::voxel_sample(&spec, &volume, 20_000, 2)?,
                    args.tolerance,
                )?;
                println!(
                    "fewest support vectors (reduced set) agreeing with the full SVM to Dice >= {:.4}: {} of {} ({:.4})",
                    1.0 - r.tolerance,
                    r.kept,
                    r.original,
                    r.agreement
                );
                extra.insert("support_vectors".into(), serde_json::to_value(&r)?);
            }
        }
    }
    if let Some(path) = &args.json {
        extra.insert("inputs".into(), serde_json::to_value(&suggestion)?);
        crate::volume::write_atomic(
            path,
            serde_json::to_string_pretty(&serde_json::Value::Object(extra))?.as_bytes(),
        )?;
        println!("wrote {}", path.display());
    }
    Ok(())
}
