//! Out-of-core classification: bricks with a one-voxel halo give the
//! in-memory result bit for bit; Zarr stores round-trip; `--block i/n` parts
//! run as separate processes merge into the single-process result; pyramids;
//! error messages for bad stores and options.

mod common;

use std::path::Path;
use std::process::Command;

use glam::{DMat4, DVec3};
use rand::{Rng, SeedableRng};
use rand_pcg::Pcg64;
use volpaint::bricks::{self, Block, BrickError, BrickOptions, Engine};
use volpaint::classify::apply::classify_volume;
use volpaint::classify::model::{AnyClassifier, MaterialModel, ModelFile, SourceInfo};
use volpaint::classify::svm::{Svm, SvmModel, SvmParams};
use volpaint::classify::Classifier;
use volpaint::features::{FeatureSpec, Inputs, PositionMode};
use volpaint::volume::chunks::{ChunkGrid, ChunkSource, MemorySink, VolumeChunks};
use volpaint::volume::zarr::{self, Compression, ZarrVolume};
use volpaint::volume::{Volume, VoxelData};

const BIN: &str = env!("CARGO_BIN_EXE_volpaint");

/// A blob with noise (so neighbours and gradients vary) on an oblique grid.
fn volume(dims: [usize; 3], seed: u64) -> Volume {
    let mut r = Pcg64::seed_from_u64(seed);
    let mut v = Vec::with_capacity(dims.iter().product());
    for z in 0..dims[2] {
        for y in 0..dims[1] {
            for x in 0..dims[0] {
                let d2: f64 = [x, y, z]
                    .iter()
                    .zip(dims)
                    .map(|(&p, d)| (p as f64 / d as f64 - 0.45).powi(2))
                    .sum();
                v.push(((-5.0 * d2).exp() * 200.0 + r.random_range(0.0..50.0)) as u8);
            }
        }
    }
    let spacing = [0.8f32, 1.1, 1.6];
    let affine = DMat4::from_translation(DVec3::new(-20.0, 5.0, 3.5))
        * DMat4::from_rotation_z(0.2)
        * DMat4::from_scale(DVec3::new(0.8, 1.1, 1.6));
    Volume::new(dims, spacing, affine, 1, VoxelData::U8(v)).unwrap()
}

fn mlp(n_inputs: usize, seed: u64) -> AnyClassifier {
    common::random_mlp(n_inputs, 8, seed)
}

fn svm(n_features: usize, seed: u64) -> AnyClassifier {
    let mut r = Pcg64::seed_from_u64(seed);
    let n_sv = 23;
    let support_vectors: Vec<f32> = (0..n_sv * n_features)
        .map(|_| r.random_range(-0.3f32..1.2))
        .collect();
    let dual_coef: Vec<f64> = (0..n_sv).map(|_| r.random_range(-1.0..1.0)).collect();
    let model: SvmModel = serde_json::from_value(serde_json::json!({
        "n_features": n_features, "gamma": 0.7, "support_vectors": support_vectors,
        "dual_coef": dual_coef, "bias": 0.1, "platt_slope": 2.5,
    }))
    .unwrap();
    AnyClassifier::Svm(Svm::from_model(model, SvmParams::default()).unwrap())
}

fn bits(v: &[f32]) -> Vec<u32> {
    v.iter().map(|x| x.to_bits()).collect()
}

fn options(limit: u64) -> BrickOptions {
    BrickOptions {
        memory_limit_bytes: limit,
        block: Block::ALL,
        show_progress: false,
    }
}

#[test]
fn bricks_equal_the_in_memory_path_bit_for_bit() {
    // Dims that no chunk edge divides; chunks of unequal edges.
    let vol = volume([37, 29, 23], 1);
    for position in [Some(PositionMode::Grid), Some(PositionMode::WorldMm), None] {
        let inputs = Inputs {
            position,
            ..Inputs::all(1)
        };
        let spec = FeatureSpec::for_volume(&vol, inputs).unwrap();
        let learners = [mlp(spec.len(), 7), svm(spec.len(), 8)];
        let refs: Vec<&dyn Classifier> = learners.iter().map(|l| l.as_classifier()).collect();
        let expected: Vec<Vec<f32>> = refs
            .iter()
            .map(|c| classify_volume(*c, &spec, &vol, false).unwrap())
            .collect();
        for chunk in [[8, 7, 5], [16, 29, 1], [37, 29, 23]] {
            let source = VolumeChunks {
                volume: &vol,
                chunk,
            };
            let sink = MemorySink::new(vol.dims(), chunk, refs.len());
            let report = bricks::classify_chunked(
                &source,
                &spec,
                &refs,
                &sink,
                &options(64 << 20),
                Engine::Cpu,
            )
            .unwrap();
            let grid = ChunkGrid::new(vol.dims(), chunk).unwrap();
            assert_eq!(report.chunks_written, grid.len());
            for (m, (got, want)) in sink.into_inner().iter().zip(&expected).enumerate() {
                assert!(
                    bits(got) == bits(want),
                    "material {m}, chunk {chunk:?}, position {position:?}: bricked != in-memory"
                );
            }
        }
    }
}

#[test]
fn memory_limit_bounds_the_window_and_the_cache_reuses_halos() {
    let vol = volume([64, 32, 32], 2);
    let spec = FeatureSpec::for_volume(&vol, Inputs::all(1)).unwrap();
    let net = mlp(spec.len(), 3);
    let refs: Vec<&dyn Classifier> = vec![net.as_classifier()];
    let source = VolumeChunks {
        volume: &vol,
        chunk: [8, 8, 8],
    };
    let grid = ChunkGrid::new(vol.dims(), [8, 8, 8]).unwrap();
    let want = classify_volume(refs[0], &spec, &vol, false).unwrap();
    let mut windows = Vec::new();
    for limit in [41 << 20, 48 << 20, 256 << 20] {
        let sink = MemorySink::new(vol.dims(), [8, 8, 8], 1);
        let r =
            bricks::classify_chunked(&source, &spec, &refs, &sink, &options(limit), Engine::Cpu)
                .unwrap();
        assert!(r.planned_bytes <= limit, "{} > {limit}", r.planned_bytes);
        assert!(bits(&sink.into_inner()[0]) == bits(&want), "limit {limit}");
        windows.push(r.window_chunks);
        if limit == 256 << 20 {
            // Everything fits in the cache: each chunk decoded once.
            assert_eq!(r.chunks_decoded, grid.len());
        }
    }
    assert!(
        windows[0] <= windows[2] && windows[2] > 1,
        "windows {windows:?}"
    );
    // Below one brick: a clear error naming the minimum.
    let sink = MemorySink::new(vol.dims(), [8, 8, 8], 1);
    let err =
        bricks::classify_chunked(&source, &spec, &refs, &sink, &options(1 << 20), Engine::Cpu)
            .unwrap_err();
    assert!(matches!(err, BrickError::MemoryTooSmall { .. }), "{err}");
    assert!(err.to_string().contains("too small for one brick"), "{err}");
}

#[test]
fn blocks_partition_the_chunks() {
    for chunks in [1usize, 7, 64, 1000] {
        for n in [1usize, 2, 3, 8, 13] {
            let mut next = 0;
            for i in 0..n {
                let r = Block { index: i, count: n }.range(chunks).unwrap();
                assert_eq!(r.start, next);
                next = r.end;
            }
            assert_eq!(next, chunks);
        }
    }
    assert!("3/3"
        .parse::<Block>()
        .unwrap_err()
        .to_string()
        .contains("out of range"));
    assert!("1/0".parse::<Block>().is_err());
    assert!("x"
        .parse::<Block>()
        .unwrap_err()
        .to_string()
        .contains("i/n"));
    assert_eq!(
        "2/5".parse::<Block>().unwrap(),
        Block { index: 2, count: 5 }
    );
    assert_eq!(bricks::parse_memory_size("512M").unwrap(), 512 << 20);
    assert_eq!(bricks::parse_memory_size("1.5GiB").unwrap(), 3 << 29);
    assert!(bricks::parse_memory_size("lots").is_err());
}

#[test]
fn zarr_round_trip_keeps_voxels_and_oblique_geometry() {
    let dir = tempfile::tempdir().unwrap();
    let vol = volume([21, 17, 9], 4);
    for compression in [
        Compression::Zstd(3),
        Compression::Gzip(5),
        Compression::None,
    ] {
        let path = dir.path().join(format!("v{compression:?}.zarr"));
        zarr::write_volume(&path, &vol, [8, 8, 4], compression).unwrap();
        let z = ZarrVolume::open(&path).unwrap();
        assert_eq!(z.chunk_shape(), [8, 8, 4]);
        let back = z.load().unwrap();
        assert_eq!(back.data(), vol.data());
        assert!(back.same_grid(vol.dims(), vol.world_from_voxel()));
        assert_eq!(back.spacing_mm(), vol.spacing_mm());
    }
}

#[test]
fn pyramid_levels_are_2x_means_with_shifted_centres() {
    let dir = tempfile::tempdir().unwrap();
    let vol = volume([33, 20, 12], 5);
    let path = dir.path().join("pyr.zarr");
    let source = VolumeChunks {
        volume: &vol,
        chunk: [16, 16, 16],
    };
    let opts = zarr::PyramidOptions {
        chunk: [8, 8, 8],
        compression: Compression::default(),
        max_levels: 8,
        show_progress: false,
    };
    let levels = zarr::write_pyramid(&source, &path, "test", &opts).unwrap();
    assert_eq!(ZarrVolume::level_count(&path).unwrap(), levels);
    assert_eq!(levels, 4); // 33 -> 17 -> 9 -> 5 (fits one 8³ chunk in y, z; x 5)
    let l1 = zarr::open_level(&path, 1).unwrap();
    assert_eq!(l1.dims(), [17, 10, 6]);
    let v0 = |x: usize, y: usize, z: usize| vol.get(x, y, z, 0) as f64;
    for &(x, y, z) in &[(0, 0, 0), (5, 3, 2), (16, 9, 5)] {
        let (mut s, mut n) = (0.0, 0.0);
        for dz in 0..2 {
            for dy in 0..2 {
                for dx in 0..2 {
                    let (a, b, c) = (2 * x + dx, 2 * y + dy, 2 * z + dz);
                    if a < 33 && b < 20 && c < 12 {
                        s += v0(a, b, c);
                        n += 1.0;
                    }
                }
            }
        }
        assert_eq!(
            l1.get(x, y, z, 0) as f64,
            (s / n + 0.5).floor(),
            "({x},{y},{z})"
        );
    }
    // Level-1 voxel 0 is centred between level-0 voxels 0 and 1.
    let w = l1.world_from_voxel().transform_point3(DVec3::ZERO);
    let want = vol.world_from_voxel().transform_point3(DVec3::splat(0.5));
    assert!((w - want).length() < 1e-9);
    let err = ZarrVolume::open_level(&path, 9).unwrap_err().to_string();
    assert!(err.contains("4 level(s)"), "{err}");
}

fn write_model(path: &Path, vol: &Volume, spec: &FeatureSpec, learners: Vec<AnyClassifier>) {
    let materials = learners
        .into_iter()
        .enumerate()
        .map(|(i, classifier)| MaterialModel {
            name: format!("m{i}"),
            label: 2 + i as u8,
            colour: [1.0, 0.5, 0.2],
            classifier,
            samples_in: 1,
            samples_out: 1,
            training_seconds: 0.0,
        })
        .collect();
    ModelFile::new(spec.clone(), materials, SourceInfo::of(vol, None))
        .save(path)
        .unwrap();
}

fn classify_cmd(model: &Path, volume: &Path, out: &Path, extra: &[&str]) -> Command {
    let mut c = Command::new(BIN);
    c.arg("classify")
        .arg("--model")
        .arg(model)
        .arg("--volume")
        .arg(volume)
        .arg("--out")
        .arg(out)
        .args(["--device", "cpu"])
        .args(extra)
        .env("RAYON_NUM_THREADS", "1");
    c
}

fn certainty(path: &Path) -> Vec<f32> {
    certainty_as::<f32>(path)
}

/// A certainty array (4-D [c, z, y, x] for several materials) through zarrs.
fn certainty_as<T: zarrs::array::ElementOwned>(path: &Path) -> Vec<T> {
    use zarrs::array::Array;
    use zarrs::filesystem::FilesystemStore;
    let store = std::sync::Arc::new(FilesystemStore::new(path).unwrap());
    let array = Array::open(store, "/0").unwrap();
    let all = array.subset_all();
    array.retrieve_array_subset::<Vec<T>>(&all).unwrap()
}

#[test]
fn three_block_processes_merge_into_the_single_process_result() {
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path();
    let vol = volume([40, 24, 20], 6);
    let input = d.join("in.zarr");
    zarr::write_volume(&input, &vol, [16, 8, 8], Compression::default()).unwrap();
    let spec = FeatureSpec::for_volume(&vol, Inputs::all(1)).unwrap();
    let model = d.join("model.json");
    write_model(
        &model,
        &vol,
        &spec,
        vec![mlp(spec.len(), 9), svm(spec.len(), 10)],
    );

    let single = d.join("single.zarr");
    let st = classify_cmd(&model, &input, &single, &[]).output().unwrap();
    assert!(
        st.status.success(),
        "{}",
        String::from_utf8_lossy(&st.stderr)
    );

    let parts = d.join("parts.zarr");
    let children: Vec<_> = (0..3)
        .map(|i| {
            classify_cmd(
                &model,
                &input,
                &parts,
                &["--block", &format!("{i}/3"), "--memory-limit", "64M"],
            )
            .stdout(std::process::Stdio::piped())
            .stderr(std::process::Stdio::piped())
            .spawn()
            .unwrap()
        })
        .collect();
    for c in children {
        let out = c.wait_with_output().unwrap();
        assert!(
            out.status.success(),
            "{}",
            String::from_utf8_lossy(&out.stderr)
        );
    }
    let (a, b) = (certainty(&single), certainty(&parts));
    assert_eq!(a.len(), 2 * vol.voxel_count());
    assert!(bits(&a) == bits(&b), "3 parts != 1 process");
    // And both equal the in-memory classification.
    let mem: Vec<f32> = [mlp(spec.len(), 9), svm(spec.len(), 10)]
        .iter()
        .flat_map(|c| classify_volume(c.as_classifier(), &spec, &vol, false).unwrap())
        .collect();
    assert!(bits(&a) == bits(&mem), "chunked != in-memory");

    // Quantised output: u16 within half a step of the f32 certainty.
    let q = d.join("q.zarr");
    let st = classify_cmd(&model, &input, &q, &["--certainty-type", "u16"])
        .output()
        .unwrap();
    assert!(
        st.status.success(),
        "{}",
        String::from_utf8_lossy(&st.stderr)
    );
    let q = certainty_as::<u16>(&q);
    let worst = q
        .iter()
        .zip(&a)
        .map(|(&q, &c)| (q as f32 / 65535.0 - c).abs())
        .fold(0.0f32, f32::max);
    assert!(worst <= 0.5 / 65535.0 + 1e-7, "u16 error {worst}");

    // A part against an output created with other chunks: refused.
    let other = d.join("other.zarr");
    zarr::write_volume(&other, &vol, [8, 8, 8], Compression::default()).unwrap();
    let out = classify_cmd(&model, &other, &parts, &["--block", "0/3"])
        .output()
        .unwrap();
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(
        !out.status.success() && err.contains("exists with other metadata"),
        "{err}"
    );
}

#[test]
fn clear_errors_for_bad_stores_and_options() {
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path();
    let vol = volume([16, 16, 16], 11);
    let input = d.join("in.zarr");
    zarr::write_volume(&input, &vol, [8, 8, 8], Compression::default()).unwrap();
    let spec = FeatureSpec::for_volume(&vol, Inputs::all(1)).unwrap();
    let model = d.join("model.json");
    write_model(&model, &vol, &spec, vec![mlp(spec.len(), 1)]);
    let run = |volume: &Path, out: &Path, extra: &[&str]| -> String {
        let o = classify_cmd(&model, volume, out, extra).output().unwrap();
        assert!(!o.status.success(), "expected failure for {extra:?}");
        String::from_utf8_lossy(&o.stderr).into_owned()
    };
    // Not a store.
    let empty = d.join("empty.zarr");
    std::fs::create_dir(&empty).unwrap();
    let e = run(&empty, &d.join("o1.zarr"), &[]);
    assert!(e.contains("not a Zarr store"), "{e}");
    assert!(run(&d.join("missing.zarr"), &d.join("o1.zarr"), &[]).contains("no such folder"));
    // --block out of range / malformed / without Zarr output.
    let e = run(&input, &d.join("o2.zarr"), &["--block", "3/3"]);
    assert!(e.contains("out of range"), "{e}");
    let e = run(&input, &d.join("o2.nii.gz"), &["--block", "0/3"]);
    assert!(
        e.contains("--block needs a Zarr volume and a Zarr output"),
        "{e}"
    );
    // Memory below one brick.
    let e = run(&input, &d.join("o3.zarr"), &["--memory-limit", "2M"]);
    assert!(e.contains("too small for one brick"), "{e}");
    let e = run(&input, &d.join("o3.zarr"), &["--memory-limit", "much"]);
    assert!(e.contains("invalid memory size"), "{e}");
    // Wrong dims: a 2-D array.
    let flat = d.join("flat.zarr");
    {
        use zarrs::array::{data_type, ArrayBuilder};
        let store = std::sync::Arc::new(zarrs::filesystem::FilesystemStore::new(&flat).unwrap());
        let a = ArrayBuilder::new(vec![4u64, 4], vec![2u64, 2], data_type::uint8(), 0u8)
            .build(store, "/")
            .unwrap();
        a.store_metadata().unwrap();
    }
    let e = run(&flat, &d.join("o4.zarr"), &[]);
    assert!(e.contains("3-D scalar arrays"), "{e}");
    // Unsupported type.
    let f64s = d.join("f64.zarr");
    {
        use zarrs::array::{data_type, ArrayBuilder};
        let store = std::sync::Arc::new(zarrs::filesystem::FilesystemStore::new(&f64s).unwrap());
        let a = ArrayBuilder::new(
            vec![4u64, 4, 4],
            vec![2u64, 2, 2],
            data_type::float64(),
            0f64,
        )
        .build(store, "/")
        .unwrap();
        a.store_metadata().unwrap();
    }
    let e = run(&f64s, &d.join("o5.zarr"), &[]);
    assert!(e.contains("float64"), "{e}");
}

#[test]
fn streaming_statistics_match_the_in_memory_ones() {
    let vol = volume([30, 20, 10], 12);
    let source = VolumeChunks {
        volume: &vol,
        chunk: [7, 7, 7],
    };
    let s = bricks::stream_stats(&source).unwrap();
    assert_eq!(s[0], *vol.stats(0));
}
