//! `volpaint train`: train one classifier per painted material.

use std::path::{Path, PathBuf};

use anyhow::{bail, Result};
use clap::{Args, ValueEnum};

use super::RawArgs;
use crate::classify::mlp::MlpParams;
use crate::classify::model::{ModelFile, SourceInfo};
use crate::classify::svm::{Gamma, SvmParams};
use crate::classify::train::{train_material, LearnerChoice};
use crate::features::{FeatureChoice, FeatureSpec};
use crate::paint::LabelVolume;
use crate::volume::Volume;

#[derive(Debug, Clone, Copy, PartialEq, Eq, ValueEnum)]
pub enum ClassifierKind {
    Mlp,
    Svm,
}

#[derive(Debug, Args)]
pub struct LearnerArgs {
    /// Learner: a 3-layer neural network or an RBF support-vector machine.
    #[arg(long, value_enum, default_value_t = ClassifierKind::Mlp)]
    pub classifier: ClassifierKind,
    /// Inputs, comma-separated: the paper's value, gradient, neighbors,
    /// position (grid) or position-mm, or all; and/or the multi-scale bank:
    /// bank (= value plus smooth, gradient-magnitude, laplacian, hessian at
    /// every scale), or its groups smooth, gradient-magnitude, laplacian,
    /// hessian, structure-tensor, dog. E.g. `bank,position`.
    #[arg(long, default_value = "all")]
    pub features: String,
    /// Bank scales σ in mm, comma-separated (default 0.7,1,1.6,3.5,5).
    #[arg(long)]
    pub scales: Option<String>,
    /// MLP hidden-layer size.
    #[arg(long, default_value_t = 8)]
    pub hidden: usize,
    /// SVM penalty C.
    #[arg(long, default_value_t = 1.0)]
    pub c: f64,
    /// SVM RBF gamma (default: 'scale' = 1 / (n_features * variance)).
    #[arg(long)]
    pub gamma: Option<f64>,
    /// Cap on training samples (balanced subsample, at least 2); default depends on the learner.
    #[arg(long, value_parser = clap::value_parser!(u64).range(2..))]
    pub max_samples: Option<u64>,
    /// Seed for the MLP's weight initialisation and mini-batch order (the
    /// default is the one the demo, bench and tests use).
    #[arg(long, default_value_t = MlpParams::default().seed)]
    pub seed: u64,
}

impl LearnerArgs {
    /// `--features` and `--scales`.
    pub fn feature_choice(&self, channels: usize) -> Result<FeatureChoice> {
        Ok(FeatureChoice::parse(
            &self.features,
            self.scales.as_deref(),
            channels,
        )?)
    }

    pub fn learner(&self) -> Result<LearnerChoice> {
        Ok(match self.classifier {
            ClassifierKind::Mlp => {
                if self.hidden == 0 || self.hidden > 4096 {
                    bail!("--hidden must be between 1 and 4096, got {}", self.hidden);
                }
                LearnerChoice::Mlp(MlpParams {
                    hidden: self.hidden,
                    seed: self.seed,
                    ..MlpParams::default()
                })
            }
            ClassifierKind::Svm => {
                if !(self.c.is_finite() && self.c > 0.0) {
                    bail!("--c must be a finite number > 0, got {}", self.c);
                }
                if let Some(g) = self.gamma {
                    if !(g.is_finite() && g > 0.0) {
                        bail!("--gamma must be a finite number > 0, got {g}");
                    }
                }
                LearnerChoice::Svm(SvmParams {
                    c: self.c,
                    gamma: self.gamma.map(Gamma::Value).unwrap_or(Gamma::Scale),
                    ..SvmParams::default()
                })
            }
        })
    }
}

#[derive(Debug, Args)]
pub struct TrainArgs {
    #[arg(long)]
    pub volume: PathBuf,
    /// Label volume (NIfTI): 0 unpainted, 1 out, k >= 2 material k-1.
    #[arg(long)]
    pub labels: PathBuf,
    #[command(flatten)]
    pub learner: LearnerArgs,
    /// Train only this material (1-based); default: every painted material.
    #[arg(long)]
    pub material: Option<u8>,
    /// Model file to write (JSON).
    #[arg(long)]
    pub out: PathBuf,
    /// Existing model to extend: its materials stay fixed (only the newest
    /// trains, as in the paper) and its feature spec is reused; only painted
    /// materials it does not hold yet are trained and added.
    #[arg(long)]
    pub base: Option<PathBuf>,
    #[command(flatten)]
    pub raw: RawArgs,
}

/// Loads a label volume and checks it lies on `volume`'s grid.
pub fn load_labels(path: &Path, volume: &Volume) -> Result<LabelVolume> {
    Ok(LabelVolume::load_nifti(path, volume)?)
}

pub fn run(args: TrainArgs) -> Result<()> {
    super::check_output_not_input(&args.out, &[&args.volume, &args.labels])?;
    let volume = super::load_volume(&args.volume, &args.raw)?;
    let labels = load_labels(&args.labels, &volume)?;
    let base = args.base.as_deref().map(ModelFile::load).transpose()?;
    // The bank's planes stay cached for training (one filtering).
    let (spec, _bank_planes) = match &base {
        Some(b) => {
            for w in b.check_volume(&volume)? {
                eprintln!("warning: {w}");
            }
            (b.features.clone(), None)
        }
        None => {
            let choice = args.learner.feature_choice(volume.channels())?;
            let spin = crate::progress::spinner("features", choice.bank.is_some());
            let made = FeatureSpec::for_volume_with_bank(&volume, choice.inputs, choice.bank)?;
            spin.finish_and_clear();
            made
        }
    };
    if spec.bank.is_some() {
        println!("inputs: {} ({})", spec.len(), spec.names().join(", "));
    }
    let learner = args.learner.learner()?;
    let fixed: Vec<u8> = base
        .iter()
        .flat_map(|b| b.materials.iter().map(|m| m.label - 1))
        .collect();
    let materials: Vec<u8> = match args.material {
        Some(m) if fixed.contains(&m) => {
            bail!("material {m} is already in the base model; it stays fixed")
        }
        Some(m) if (1..255).contains(&m) => vec![m],
        Some(m) => bail!("--material must be between 1 and 254, got {m}"),
        None => labels
            .materials_present()
            .into_iter()
            .filter(|m| !fixed.contains(m))
            .collect(),
    };
    if materials.is_empty() {
        bail!(
            "{}: no new material paint found (labels >= 2 not in the base model); paint 'in' voxels first",
            args.labels.display()
        );
    }
    let base_source = base.as_ref().map(|b| b.provenance.source.clone());
    let mut trained: Vec<_> = base.map(|b| b.materials).unwrap_or_default();
    for m in &trained {
        println!(
            "material {}: kept fixed from --base ({})",
            m.label - 1,
            m.classifier.summary()
        );
    }
    for &m in &materials {
        let spin = crate::progress::spinner(&format!("training material {m}"), true);
        let t = train_material(
            &volume,
            &labels,
            &spec,
            m,
            &learner,
            args.learner.max_samples.map(|m| m as usize),
        )?;
        spin.finish_and_clear();
        println!(
            "material {m}: {} — {} in / {} out samples, {} iterations, training error {:.4}, {:.2} s",
            t.material.classifier.summary(),
            t.material.samples_in,
            t.material.samples_out,
            t.report.iterations,
            t.report.error,
            t.material.training_seconds
        );
        trained.push(t.material);
    }
    // Channels of the certainty output follow label order.
    trained.sort_by_key(|m| m.label);
    let source = match &base_source {
        // The spec (normalisation, position frame) is the base's: keep the
        // record of the volume it was derived from, so later domain-shift
        // and grid checks compare against the right statistics.
        Some(src) => src.clone(),
        None => SourceInfo::of(&volume, Some(&args.volume)),
    };
    let model = ModelFile::new(spec, trained, source);
    model.save(&args.out)?;
    println!(
        "wrote {} ({} bytes)",
        args.out.display(),
        std::fs::metadata(&args.out)?.len()
    );
    Ok(())
}
