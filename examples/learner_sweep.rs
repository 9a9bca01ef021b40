//! Dice sweep over learner settings on the acceptance data sets (a tuning
//! aid, not a test). Usage:
//!   learner_sweep <data> <config>...
//! data: `colin27` (strokes from COLIN_IN / COLIN_NEAR / COLIN_ANY / COLIN_SEED
//! env vars, defaults 10/8/4/27 per mid slice), `phantom<size>` or
//! `phantom<size>rgb`. config: `mlp` or `svm`, optionally `:k=v,k=v` with the
//! MlpParams / SvmParams fields (values as JSON).

use std::path::PathBuf;
use std::time::Instant;

use rand::{Rng, SeedableRng};
use rand_pcg::Pcg64;
use volpaint::classify::apply::classify_volume;
use volpaint::classify::metrics::{certainty_to_mask, Confusion};
use volpaint::classify::model::AnyClassifier;
use volpaint::classify::train::{train_material, LearnerChoice};
use volpaint::features::{FeatureSpec, Inputs};
use volpaint::paint::{Axis, PaintSession, Stroke, LABEL_OUT};
use volpaint::volume::phantom::{generate, PhantomParams, Tissue};
use volpaint::volume::{nifti, Volume};

fn env(name: &str, default: usize) -> usize {
    std::env::var(name)
        .ok()
        .and_then(|v| v.parse().ok())
        .unwrap_or(default)
}

fn eroded_points(
    mask: &[bool],
    dims: [usize; 3],
    axis: Axis,
    slice: usize,
    r: i64,
) -> Vec<[f32; 2]> {
    let (nu, nv) = match axis {
        Axis::X => (dims[1], dims[2]),
        Axis::Y => (dims[0], dims[2]),
        Axis::Z => (dims[0], dims[1]),
    };
    let idx = |u: usize, v: usize| -> usize {
        let (x, y, z) = match axis {
            Axis::X => (slice, u, v),
            Axis::Y => (u, slice, v),
            Axis::Z => (u, v, slice),
        };
        (z * dims[1] + y) * dims[0] + x
    };
    let mut pts = Vec::new();
    for v in 0..nv as i64 {
        for u in 0..nu as i64 {
            let inside = (-r..=r).all(|dv| {
                (-r..=r).all(|du| {
                    if du * du + dv * dv > r * r {
                        return true;
                    }
                    let (uu, vv) = (u + du, v + dv);
                    uu >= 0
                        && vv >= 0
                        && (uu as usize) < nu
                        && (vv as usize) < nv
                        && mask[idx(uu as usize, vv as usize)]
                })
            });
            if inside {
                pts.push([u as f32, v as f32]);
            }
        }
    }
    pts
}

fn strokes_in(
    points: &[[f32; 2]],
    axis: Axis,
    slice: usize,
    label: u8,
    count: usize,
    rng: &mut Pcg64,
) -> Vec<Stroke> {
    let set: std::collections::HashSet<(i32, i32)> =
        points.iter().map(|p| (p[0] as i32, p[1] as i32)).collect();
    let spread = env("SPREAD", 1);
    let mut placed: Vec<[f32; 2]> = Vec::new();
    (0..count)
        .map(|_| {
            let near_sq = |p: &[f32; 2], placed: &[[f32; 2]]| {
                placed
                    .iter()
                    .map(|q| (q[0] - p[0]).powi(2) + (q[1] - p[1]).powi(2))
                    .fold(f32::INFINITY, f32::min)
            };
            let mut p = (0..spread)
                .map(|_| points[rng.random_range(0..points.len())])
                .max_by(|a, b| near_sq(a, &placed).total_cmp(&near_sq(b, &placed)))
                .unwrap();
            let mut pts = vec![p];
            let walk = std::env::var("WALK").is_ok();
            if walk {
                let ok = |q: [f32; 2]| set.contains(&(q[0].round() as i32, q[1].round() as i32));
                let mut heading: f32 = rng.random_range(0.0..std::f32::consts::TAU);
                let step = 2.0f32;
                for _ in 0..env("STEPS", 6) {
                    let next = (0..12).find_map(|_| {
                        let h = heading + rng.random_range(-0.6f32..0.6);
                        let q = [p[0] + step * h.cos(), p[1] + step * h.sin()];
                        let mid = [(p[0] + q[0]) / 2.0, (p[1] + q[1]) / 2.0];
                        (ok(q) && ok(mid)).then_some((q, h))
                    });
                    let Some((q, h)) = next else { break };
                    pts.push(q);
                    p = q;
                    heading = h;
                }
            } else {
                let (dx, dy) = (rng.random_range(-3..=3), rng.random_range(-3..=3));
                for _ in 0..6 {
                    let q = [p[0] + dx as f32, p[1] + dy as f32];
                    if !set.contains(&(q[0] as i32, q[1] as i32)) {
                        break;
                    }
                    pts.push(q);
                    p = q;
                }
            }
            placed.extend_from_slice(&pts);
            Stroke {
                axis,
                slice,
                points: pts,
                radius_vox: 2.0,
                label,
            }
        })
        .collect()
}

fn near_mask(truth: &[bool], dims: [usize; 3], r: i64) -> Vec<bool> {
    let mut near = vec![false; truth.len()];
    for z in 0..dims[2] {
        for y in 0..dims[1] {
            for x in 0..dims[0] {
                let i = (z * dims[1] + y) * dims[0] + x;
                if truth[i] {
                    continue;
                }
                'search: for dz in [-r, 0, r] {
                    for dy in (-r..=r).step_by(4) {
                        for dx in (-r..=r).step_by(4) {
                            let (xx, yy, zz) = (x as i64 + dx, y as i64 + dy, z as i64 + dz);
                            if xx >= 0
                                && yy >= 0
                                && zz >= 0
                                && (xx as usize) < dims[0]
                                && (yy as usize) < dims[1]
                                && (zz as usize) < dims[2]
                                && truth
                                    [(zz as usize * dims[1] + yy as usize) * dims[0] + xx as usize]
                            {
                                near[i] = true;
                                break 'search;
                            }
                        }
                    }
                }
            }
        }
    }
    near
}

fn colin() -> (Volume, Vec<bool>, Vec<Stroke>, Vec<bool>) {
    let dir = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("data/colin27");
    let volume = nifti::read(&dir.join("ch2.nii.gz")).unwrap();
    let bet = nifti::read(&dir.join("ch2bet.nii.gz")).unwrap();
    let dims = volume.dims();
    let truth: Vec<bool> = (0..bet.voxel_count())
        .map(|i| bet.data().get_f32(i) > 0.0)
        .collect();
    let not_truth: Vec<bool> = truth.iter().map(|t| !t).collect();
    let near = near_mask(&truth, dims, env("COLIN_NEAR_R", 12) as i64);
    let mut rng = Pcg64::seed_from_u64(env("COLIN_SEED", 27) as u64);
    let mut strokes = Vec::new();
    for (axis, slice) in [
        (Axis::X, dims[0] / 2),
        (Axis::Y, dims[1] / 2),
        (Axis::Z, dims[2] / 2),
    ] {
        let inside = eroded_points(&truth, dims, axis, slice, 3);
        let outside_near = eroded_points(&near, dims, axis, slice, 2);
        let outside_any = eroded_points(&not_truth, dims, axis, slice, 3);
        strokes.extend(strokes_in(
            &inside,
            axis,
            slice,
            2,
            env("COLIN_IN", 10),
            &mut rng,
        ));
        let deep: std::collections::HashSet<(i32, i32)> =
            eroded_points(&truth, dims, axis, slice, env("EDGE_DEPTH", 5) as i64)
                .iter()
                .map(|p| (p[0] as i32, p[1] as i32))
                .collect();
        let edge: Vec<[f32; 2]> = eroded_points(&truth, dims, axis, slice, 2)
            .into_iter()
            .filter(|p| !deep.contains(&(p[0] as i32, p[1] as i32)))
            .collect();
        strokes.extend(strokes_in(
            &edge,
            axis,
            slice,
            2,
            env("COLIN_EDGE", 0),
            &mut rng,
        ));
        strokes.extend(strokes_in(
            &outside_near,
            axis,
            slice,
            LABEL_OUT,
            env("COLIN_NEAR", 8),
            &mut rng,
        ));
        strokes.extend(strokes_in(
            &outside_any,
            axis,
            slice,
            LABEL_OUT,
            env("COLIN_ANY", 4),
            &mut rng,
        ));
    }
    (volume, truth, strokes, near)
}

thread_local! {
    static TISSUE: std::cell::RefCell<Vec<u8>> = const { std::cell::RefCell::new(Vec::new()) };
}

fn main() {
    let args: Vec<String> = std::env::args().skip(1).collect();
    let data = &args[0];
    let (volume, truth, strokes, near) = if data == "colin27" {
        colin()
    } else {
        let rgb = data.ends_with("rgb");
        let size: usize = data
            .trim_start_matches("phantom")
            .trim_end_matches("rgb")
            .parse()
            .unwrap();
        let ph = generate(&PhantomParams {
            size,
            rgb,
            ..PhantomParams::default()
        })
        .unwrap();
        let truth = ph.truth_mask(Tissue::Brain);
        let n = truth.len();
        TISSUE.with(|t| *t.borrow_mut() = ph.truth.clone());
        (ph.volume, truth, ph.strokes, vec![false; n])
    };
    let mut paint = PaintSession::for_volume(&volume);
    for s in &strokes {
        paint.apply(s).unwrap();
    }
    let mut inputs = Inputs::all(volume.channels());
    if std::env::var("NOPOS").is_ok() {
        inputs.position = None;
    }
    let spec = FeatureSpec::for_volume(&volume, inputs).unwrap();
    println!(
        "{data}: {} strokes, {} painted voxels",
        strokes.len(),
        paint.labels().painted_count()
    );
    for cfg in &args[1..] {
        let (kind, kv) = cfg.split_once(':').unwrap_or((cfg.as_str(), ""));
        let mut obj = serde_json::Map::new();
        for pair in kv.split(',').filter(|p| !p.is_empty()) {
            let (k, v) = pair.split_once('=').unwrap();
            let val = serde_json::from_str(v).unwrap_or(serde_json::Value::String(v.into()));
            obj.insert(k.into(), val);
        }
        let obj = serde_json::Value::Object(obj);
        let learner = match kind {
            "mlp" => LearnerChoice::Mlp(serde_json::from_value(obj).unwrap()),
            _ => LearnerChoice::Svm(serde_json::from_value(obj).unwrap()),
        };
        let t = Instant::now();
        let trained = train_material(&volume, paint.labels(), &spec, 1, &learner, None).unwrap();
        let train_s = t.elapsed().as_secs_f64();
        let t = Instant::now();
        let c = classify_volume(
            trained.material.classifier.as_classifier(),
            &spec,
            &volume,
            false,
        )
        .unwrap();
        let classify_s = t.elapsed().as_secs_f64();
        let mask = certainty_to_mask(&c, 0.5);
        TISSUE.with(|t| {
            let t = t.borrow();
            if !t.is_empty() {
                let mut fp = [0usize; 5];
                for i in 0..mask.len() {
                    if mask[i] && !truth[i] {
                        fp[t[i] as usize] += 1;
                    }
                }
                println!("  FP by tissue (bg, brain, lesion, skull, scalp): {fp:?}");
                let dims = volume.dims();
                let mut on = 0usize;
                for z in 0..dims[2] {
                    for y in 0..dims[1] {
                        for x in 0..dims[0] {
                            let i = (z * dims[1] + y) * dims[0] + x;
                            if mask[i]
                                && !truth[i]
                                && (x == dims[0] / 2 || y == dims[1] / 2 || z == dims[2] / 2)
                            {
                                on += 1;
                            }
                        }
                    }
                }
                let scalp_total = t.iter().filter(|&&v| v == 4).count();
                println!("  FP on the mid planes: {on}; scalp voxels {scalp_total}");
            }
        });
        let conf = Confusion::from_masks(&mask, &truth);
        if std::env::var("BREAKDOWN").is_ok() {
            let fp_near = (0..mask.len())
                .filter(|&i| mask[i] && !truth[i] && near[i])
                .count();
            let fp_all = (0..mask.len()).filter(|&i| mask[i] && !truth[i]).count();
            let fn_all = (0..mask.len()).filter(|&i| !mask[i] && truth[i]).count();
            println!("  FP {fp_all} (near {fp_near}), FN {fn_all}");
            let dims = volume.dims();
            let idx = |x: usize, y: usize, z: usize| (z * dims[1] + y) * dims[0] + x;
            let mut fn_shell = [0usize; 4];
            for z in 0..dims[2] {
                for y in 0..dims[1] {
                    for x in 0..dims[0] {
                        let i = idx(x, y, z);
                        if !truth[i] || mask[i] {
                            continue;
                        }
                        // Chebyshev distance to the nearest non-brain voxel, capped at 4.
                        let mut d = 4;
                        'r: for r in 1..4usize {
                            for dz in -(r as i64)..=r as i64 {
                                for dy in -(r as i64)..=r as i64 {
                                    for dx in -(r as i64)..=r as i64 {
                                        let (xx, yy, zz) =
                                            (x as i64 + dx, y as i64 + dy, z as i64 + dz);
                                        if xx < 0
                                            || yy < 0
                                            || zz < 0
                                            || xx >= dims[0] as i64
                                            || yy >= dims[1] as i64
                                            || zz >= dims[2] as i64
                                        {
                                            continue;
                                        }
                                        if !truth[idx(xx as usize, yy as usize, zz as usize)] {
                                            d = r;
                                            break 'r;
                                        }
                                    }
                                }
                            }
                        }
                        fn_shell[d - 1] += 1;
                    }
                }
            }
            println!("  FN by distance to non-brain 1,2,3,>=4: {fn_shell:?}");
            let dims = volume.dims();
            let mut fn_z = [0usize; 6];
            let mut fp_z = [0usize; 6];
            let mut fn_v = [0usize; 6];
            let mut fp_v = [0usize; 6];
            let vals: Vec<f32> = (0..volume.voxel_count())
                .map(|i| volume.data().get_f32(i))
                .collect();
            let vmax = vals.iter().cloned().fold(0.0f32, f32::max);
            for i in 0..mask.len() {
                let z = i / (dims[0] * dims[1]);
                let zb = z * 6 / dims[2];
                let vb = ((vals[i] / vmax * 6.0) as usize).min(5);
                if truth[i] && !mask[i] {
                    fn_z[zb] += 1;
                    fn_v[vb] += 1;
                }
                if !truth[i] && mask[i] {
                    fp_z[zb] += 1;
                    fp_v[vb] += 1;
                }
            }
            println!(
                "  FN by z-sextile {fn_z:?} FP {fp_z:?}; FN by value-sextile {fn_v:?} FP {fp_v:?}"
            );
        }
        let extra = match &trained.material.classifier {
            AnyClassifier::Svm(s) => format!("nSV {}", s.model().n_support()),
            AnyClassifier::Mlp(_) => format!(
                "epochs {} err {:.4}",
                trained.report.iterations, trained.report.error
            ),
        };
        println!(
            "{cfg:60} n={} (in {}) dice {:.4} prec {:.3} rec {:.3} train {train_s:.2}s classify {classify_s:.2}s {extra}",
            trained.set.len(),
            trained.set.count_in(),
            conf.dice(),
            conf.precision(),
            conf.recall()
        );
    }
}
