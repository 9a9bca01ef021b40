//! Throughput of the MLP classifier: batched inference over a 256³ volume
//! with 11 precomputed features, and training epochs over 8000 samples.
//! Run: `cargo run --release --example mlp_bench` (RAYON_NUM_THREADS=2 for
//! the 2-core target). Prints timings; asserts nothing.

use std::time::{Duration, Instant};

use rand::{Rng, SeedableRng};
use rand_pcg::Pcg64;
use rayon::prelude::*;
use volpaint::classify::mlp::{Mlp, MlpParams};
use volpaint::classify::{Classifier, TrainingSet};

const N_FEATURES: usize = 11;
const VOXELS: usize = 256 * 256 * 256;
/// Voxels per chunk in the chunked run (features of one chunk stay in L2,
/// as when the volume classifier computes them chunk by chunk).
const CHUNK: usize = 4096;

/// CPU time (Linux schedstat, ns) of all threads of this process, or of the
/// calling thread only. The build machine is shared, so wall time overstates
/// the cost; the all-threads figure includes rayon's idle spinning, so it is
/// an upper bound.
fn cpu_time(all_threads: bool) -> Duration {
    let read = |p: std::path::PathBuf| -> Option<u64> {
        std::fs::read_to_string(p)
            .ok()?
            .split_whitespace()
            .next()?
            .parse()
            .ok()
    };
    // sched_yield makes the kernel account the running thread's time so far.
    std::thread::yield_now();
    let ns = if all_threads {
        std::fs::read_dir("/proc/self/task")
            .map(|dir| {
                dir.flatten()
                    .filter_map(|t| read(t.path().join("schedstat")))
                    .sum()
            })
            .unwrap_or(0)
    } else {
        read("/proc/thread-self/schedstat".into()).unwrap_or(0)
    };
    Duration::from_nanos(ns)
}

/// Best of `runs` after a warm-up (page faults, rayon pool start, dispatch
/// resolution): (wall, CPU time of all threads) of the run with least wall.
fn best_of<F: FnMut()>(runs: usize, all_threads: bool, mut f: F) -> (Duration, Duration) {
    f();
    (0..runs)
        .map(|_| {
            let (t, c) = (Instant::now(), cpu_time(all_threads));
            f();
            (t.elapsed(), cpu_time(all_threads).saturating_sub(c))
        })
        .min()
        .unwrap_or_default()
}

fn ms(d: Duration) -> f64 {
    d.as_secs_f64() * 1e3
}

fn main() -> anyhow::Result<()> {
    let mlp = Mlp::new(N_FEATURES, MlpParams::default())?;
    let mut rng = Pcg64::seed_from_u64(1);
    let chunk_x: Vec<f32> = (0..N_FEATURES * CHUNK)
        .map(|_| rng.random_range(-0.5f32..1.5))
        .collect();
    if std::env::args().nth(1).as_deref() == Some("kernel") {
        // Only the single-threaded kernel over 256³ voxels, for
        // `perf stat -e cycles` on a shared machine.
        let mut out = vec![0.0f32; CHUNK];
        for _ in 0..VOXELS / CHUNK {
            mlp.predict_soa(&chunk_x, CHUNK, &mut out);
        }
        std::hint::black_box(&out);
        return Ok(());
    }
    println!("rayon threads: {}", rayon::current_num_threads());

    // Cache-resident chunks, one per rayon task.
    let (wall, cpu) = best_of(3, true, || {
        (0..VOXELS / CHUNK).into_par_iter().for_each_init(
            || vec![0.0f32; CHUNK],
            |out, _| mlp.predict_soa(&chunk_x, CHUNK, out),
        )
    });
    println!(
        "predict_soa, 256³ voxels in {CHUNK}-voxel chunks, parallel: wall {:.1} ms, CPU {:.1} ms \
         (CPU / threads = {:.1} ms)",
        ms(wall),
        ms(cpu),
        ms(cpu) / rayon::current_num_threads() as f64
    );
    let (wall, cpu) = best_of(3, false, || {
        let mut out = vec![0.0f32; CHUNK];
        for _ in 0..VOXELS / CHUNK / 4 {
            mlp.predict_soa(&chunk_x, CHUNK, &mut out);
        }
    });
    println!(
        "predict_soa, one thread: wall {:.2} ns/voxel, CPU {:.2} ns/voxel",
        ms(wall) * 1e6 / (VOXELS / 4) as f64,
        ms(cpu) * 1e6 / (VOXELS / 4) as f64
    );

    // The whole volume as one feature-major array (737 MB: memory-bound).
    let full_x: Vec<f32> = (0..N_FEATURES * VOXELS)
        .map(|i| chunk_x[i % chunk_x.len()])
        .collect();
    let mut out = vec![0.0f32; VOXELS];
    let (wall, cpu) = best_of(3, true, || mlp.predict_soa_par(&full_x, VOXELS, &mut out));
    println!(
        "predict_soa_par over one 256³ × 11 array ({} MB): wall {:.1} ms, CPU {:.1} ms",
        (full_x.len() * 4) >> 20,
        ms(wall),
        ms(cpu)
    );
    drop(full_x);

    // Scalar reference, one thread.
    let n_scalar = 1 << 20;
    let row: Vec<f32> = chunk_x[..N_FEATURES].to_vec();
    let (_, cpu) = best_of(3, false, || {
        let mut acc = 0.0f32;
        let mut r = row.clone();
        for i in 0..n_scalar {
            r[0] = (i & 1023) as f32 * 1e-3;
            acc += mlp.predict_one(&r);
        }
        std::hint::black_box(acc);
    });
    println!(
        "predict_one, one thread: CPU {:.2} ns/voxel",
        ms(cpu) * 1e6 / n_scalar as f64
    );

    // Training: 8000 samples, 11 features, 1:9 in/out.
    let mut set = TrainingSet::new(N_FEATURES);
    for i in 0..8000 {
        let label_in = i % 10 == 0;
        let mean = if label_in { 0.8 } else { 0.2 };
        let x: Vec<f32> = (0..N_FEATURES)
            .map(|_| mean + rng.random_range(-0.4f32..0.4))
            .collect();
        set.push(&x, label_in);
    }
    let params = MlpParams {
        max_epochs: 50,
        patience: usize::MAX,
        max_train_seconds: 60.0,
        ..MlpParams::default()
    };
    let mut net = Mlp::new(N_FEATURES, params)?;
    let c = cpu_time(false);
    let r = net.train(&set);
    let cpu = cpu_time(false).saturating_sub(c);
    println!(
        "training 8000 samples (11-8-1): {} epochs, wall {:.2} ms/epoch, CPU {:.2} ms/epoch, \
         error {:.2e}",
        r.iterations,
        ms(r.elapsed) / r.iterations as f64,
        ms(cpu) / r.iterations as f64,
        r.error
    );
    let r = net.train_step(&set, Duration::from_millis(20));
    println!(
        "train_step(20 ms): {} epochs in {:.1} ms",
        r.iterations,
        r.elapsed.as_secs_f64() * 1e3
    );
    Ok(())
}
