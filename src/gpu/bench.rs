//! GPU vs CPU whole-volume classification timings on a synthetic volume, for
//! `volpaint bench` and BENCHMARKS.md. Print-only: nothing here asserts.

use std::sync::Arc;
use std::time::Instant;

use rand::{Rng, SeedableRng};
use rand_pcg::Pcg64;

use super::classify::{GpuClassifier, GpuClassifyError, GpuClassifyOptions, GpuTiming};
use super::{GpuContext, ShaderPath, WeightSource};
use crate::classify::apply::classify_volume;
use crate::classify::mlp::{Mlp, MlpParams};
use crate::classify::model::AnyClassifier;
use crate::classify::svm::{Svm, SvmModel, SvmParams};
use crate::features::{FeatureSpec, Inputs};
use crate::volume::{axis_aligned_affine, Volume, VoxelData};

/// One benchmark case.
#[derive(Debug, Clone)]
pub struct BenchRow {
    /// e.g. `MLP 11-8-1`.
    pub name: String,
    pub voxels: usize,
    pub path: ShaderPath,
    pub gpu: GpuTiming,
    /// Wall time of the GPU classify call (setup + dispatch + readback).
    pub gpu_wall_s: f64,
    /// CPU time of all this process's threads during the GPU classify call:
    /// on a CPU driver (lavapipe) its worker threads, i.e. the work done
    /// whatever else shares the machine.
    pub gpu_thread_s: f64,
    /// CPU `classify_volume` wall time (all rayon threads), if measured.
    pub cpu_s: Option<f64>,
    /// CPU time of all threads during `classify_volume` (includes rayon's
    /// idle spinning, so an upper bound).
    pub cpu_thread_s: Option<f64>,
    /// Largest |GPU − CPU| certainty, if the CPU ran.
    pub max_abs_diff: Option<f32>,
}

impl BenchRow {
    /// Voxels per second of the GPU dispatch alone.
    pub fn dispatch_voxels_per_s(&self) -> Option<f64> {
        self.gpu.dispatch_s.map(|s| self.voxels as f64 / s)
    }
}

/// Which models to time.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum BenchModel {
    /// MLP 11-h-1 with the given weight source.
    Mlp {
        hidden: usize,
        weights: WeightSource,
    },
    /// RBF-SVM with this many support vectors.
    Svm { support_vectors: usize },
}

/// The set: MLP 11-8-1 (automatic and forced storage buffer),
/// 11-32-1, SVM with 100 and 800 support vectors.
pub const STANDARD_MODELS: [BenchModel; 5] = [
    BenchModel::Mlp {
        hidden: 8,
        weights: WeightSource::Auto,
    },
    BenchModel::Mlp {
        hidden: 8,
        weights: WeightSource::Storage,
    },
    BenchModel::Mlp {
        hidden: 32,
        weights: WeightSource::Auto,
    },
    BenchModel::Svm {
        support_vectors: 100,
    },
    BenchModel::Svm {
        support_vectors: 800,
    },
];

/// A deterministic u16 volume: a smooth blob plus hash noise.
pub fn synthetic_volume(dims: [usize; 3]) -> Volume {
    let c = dims.map(|d| (d as f32 - 1.0) / 2.0);
    let mut data = Vec::with_capacity(dims.iter().product());
    for z in 0..dims[2] {
        for y in 0..dims[1] {
            for x in 0..dims[0] {
                let r2 = [x, y, z]
                    .iter()
                    .zip(c)
                    .zip(dims)
                    .map(|((&p, c), d)| ((p as f32 - c) / d as f32).powi(2))
                    .sum::<f32>();
                let h = (x as u32).wrapping_mul(73_856_093)
                    ^ (y as u32).wrapping_mul(19_349_663)
                    ^ (z as u32).wrapping_mul(83_492_791);
                let noise = (h % 600) as f32;
                data.push((3000.0 * (-4.0 * r2).exp() + noise) as u16);
            }
        }
    }
    let spacing = [1.0, 1.0, 1.2];
    Volume::new(
        dims,
        spacing,
        axis_aligned_affine(spacing),
        1,
        VoxelData::U16(data),
    )
    .expect("synthetic volume is valid")
}

fn model(spec: &FeatureSpec, which: BenchModel, seed: u64) -> (String, AnyClassifier) {
    let n = spec.len();
    let mut rng = Pcg64::seed_from_u64(seed);
    match which {
        BenchModel::Mlp { hidden, .. } => {
            let mut draw =
                |k: usize| -> Vec<f32> { (0..k).map(|_| rng.random_range(-2.0f32..2.0)).collect() };
            let (w1, b1, w2, b2) = (draw(hidden * n), draw(hidden), draw(hidden), draw(1));
            let mlp = Mlp::from_weights(n, &w1, &b1, &w2, b2[0], MlpParams::default())
                .expect("finite weights");
            (format!("MLP {n}-{hidden}-1"), AnyClassifier::Mlp(mlp))
        }
        BenchModel::Svm { support_vectors } => {
            let sv: Vec<f32> = (0..support_vectors * n)
                .map(|_| rng.random_range(-0.2f32..1.2))
                .collect();
            // Coefficients ~1/√N keep the decision O(1), so certainties vary
            // instead of saturating at 0 or 1.
            let scale = 3.0 / (support_vectors.max(1) as f64).sqrt();
            let coef: Vec<f64> = (0..support_vectors)
                .map(|_| rng.random_range(-scale..scale))
                .collect();
            let json = serde_json::json!({
                "n_features": n, "gamma": 1.0 / n as f64, "support_vectors": sv,
                "dual_coef": coef, "bias": 0.1, "platt_slope": 2.0,
            });
            let model: SvmModel = serde_json::from_value(json).expect("valid SVM model");
            let svm = Svm::from_model(model, SvmParams::default()).expect("default params");
            (
                format!("SVM {support_vectors} SVs"),
                AnyClassifier::Svm(svm),
            )
        }
    }
}

/// Times GPU (and, with `with_cpu`, CPU) classification of a synthetic
/// `dims` volume with `inputs` (the paper's 11: `Inputs::all(1)`) for each
/// of `models`, after one small warm-up dispatch per model (lavapipe's first
/// dispatch is slow).
pub fn bench_gpu(
    ctx: &Arc<GpuContext>,
    dims: [usize; 3],
    inputs: Inputs,
    models: &[BenchModel],
    options: &GpuClassifyOptions,
    with_cpu: bool,
) -> Result<Vec<BenchRow>, GpuClassifyError> {
    let volume = synthetic_volume(dims);
    let spec = FeatureSpec::for_volume(&volume, inputs)?;
    let warm_volume = synthetic_volume([16, 16, 16]);
    let mut gpu = GpuClassifier::new(ctx);
    let mut rows = Vec::new();
    for (i, &which) in models.iter().enumerate() {
        let (name, classifier) = model(&spec, which, 1000 + i as u64);
        let mut opts = *options;
        if let BenchModel::Mlp { weights, .. } = which {
            opts.weights = weights;
        }
        gpu.upload(&warm_volume)?;
        gpu.classify(&classifier, &spec, &opts)?;
        gpu.upload(&volume)?;
        let (start, threads) = (Instant::now(), thread_time_s());
        let out = gpu.classify(&classifier, &spec, &opts)?;
        let gpu_wall_s = start.elapsed().as_secs_f64();
        let gpu_thread_s = thread_time_s() - threads;
        let (cpu_s, cpu_thread_s, max_abs_diff) = if with_cpu {
            let (start, threads) = (Instant::now(), thread_time_s());
            let cpu = classify_volume(classifier.as_classifier(), &spec, &volume, false)?;
            let cpu_s = start.elapsed().as_secs_f64();
            let cpu_thread_s = thread_time_s() - threads;
            let diff = cpu
                .iter()
                .zip(&out.values)
                .map(|(a, b)| (a - b).abs())
                .fold(0.0f32, f32::max);
            (Some(cpu_s), Some(cpu_thread_s), Some(diff))
        } else {
            (None, None, None)
        };
        rows.push(BenchRow {
            name,
            voxels: volume.voxel_count(),
            path: out.path,
            gpu: out.timing,
            gpu_wall_s,
            gpu_thread_s,
            cpu_s,
            cpu_thread_s,
            max_abs_diff,
        });
    }
    Ok(rows)
}

/// CPU seconds used so far by all threads of this process (Linux
/// schedstat; 0 elsewhere). The build machine is shared, so wall time
/// overstates cost; this is what the work itself took.
pub fn thread_time_s() -> f64 {
    let read = |p: std::path::PathBuf| -> Option<u64> {
        std::fs::read_to_string(p)
            .ok()?
            .split_whitespace()
            .next()?
            .parse()
            .ok()
    };
    // Yielding makes the kernel account the running thread's time so far.
    std::thread::yield_now();
    let ns: u64 = std::fs::read_dir("/proc/self/task")
        .map(|dir| {
            dir.flatten()
                .filter_map(|t| read(t.path().join("schedstat")))
                .sum()
        })
        .unwrap_or(0);
    ns as f64 * 1e-9
}

/// A plain-text table of `rows` (one line per case; times in seconds,
/// "thr" = CPU time of all threads).
pub fn format_rows(adapter: &str, rows: &[BenchRow]) -> String {
    let mut s = format!(
        "{adapter}\n{:<30} {:>9} {:>8} {:>8} {:>8} {:>8} {:>8} {:>8} {:>8} {:>8} {:>8}\n",
        "model (GPU path)",
        "voxels",
        "upload",
        "setup",
        "dispatch",
        "readback",
        "Mvox/s",
        "GPU thr",
        "CPU s",
        "CPU thr",
        "max diff"
    );
    for r in rows {
        let opt = |v: Option<f64>| v.map_or("-".to_string(), |v| format!("{v:.3}"));
        s.push_str(&format!(
            "{:<30} {:>9} {:>8.3} {:>8.3} {:>8} {:>8.3} {:>8} {:>8.3} {:>8} {:>8} {:>8}\n",
            format!("{} ({:?})", r.name, r.path),
            r.voxels,
            r.gpu.upload_s,
            r.gpu.setup_s,
            opt(r.gpu.dispatch_s),
            r.gpu.readback_s,
            r.dispatch_voxels_per_s()
                .map_or("-".to_string(), |v| format!("{:.1}", v * 1e-6)),
            r.gpu_thread_s,
            opt(r.cpu_s),
            opt(r.cpu_thread_s),
            r.max_abs_diff
                .map_or("-".to_string(), |d| format!("{d:.1e}")),
        ));
    }
    s
}
