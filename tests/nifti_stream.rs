//! Streamed NIfTI: `classify --memory-limit` on a NIfTI image reads it a
//! slab of z-planes at a time and writes the certainty by offset, and the
//! result is the in-memory one (voxel for voxel, header for header) for
//! plain, gzip and .hdr/.img inputs and outputs, RGB, several materials,
//! every certainty type and `--truth`; truncated or corrupt streams fail
//! with a clear error; the certainty type follows the output's extension.

mod common;

use std::io::Read;
use std::path::{Path, PathBuf};
use std::process::Command;

use common::{put, NiftiHeader, DT_UINT8};
use glam::{DMat4, DVec3};
use rand::{Rng, SeedableRng};
use rand_pcg::Pcg64;
use volpaint::classify::model::{MaterialModel, ModelFile, SourceInfo};
use volpaint::features::{FeatureSpec, Inputs};
use volpaint::volume::chunks::ChunkSource;
use volpaint::volume::nifti::{self, NiftiSlabs, KEPT_SLABS};
use volpaint::volume::{DType, Volume, VoxelData};

const BIN: &str = env!("CARGO_BIN_EXE_volpaint");

/// A noisy blob on an oblique grid, as u8 (1 channel), i16 or RGB.
fn volume(dims: [usize; 3], dtype: DType, channels: usize, seed: u64) -> Volume {
    let mut r = Pcg64::seed_from_u64(seed);
    let n: usize = dims.iter().product();
    let mut v = Vec::with_capacity(n * channels);
    for z in 0..dims[2] {
        for y in 0..dims[1] {
            for x in 0..dims[0] {
                let d2: f64 = [x, y, z]
                    .iter()
                    .zip(dims)
                    .map(|(&p, d)| (p as f64 / d as f64 - 0.45).powi(2))
                    .sum();
                for c in 0..channels {
                    let blob = (-5.0 * d2).exp() * (200.0 - 40.0 * c as f64);
                    v.push(blob + r.random_range(0.0..50.0));
                }
            }
        }
    }
    let data = match dtype {
        DType::U8 => VoxelData::U8(v.iter().map(|&x| x as u8).collect()),
        DType::I16 => VoxelData::I16(v.iter().map(|&x| (x * 7.0 - 300.0) as i16).collect()),
        other => panic!("test volumes are u8 or i16, not {other:?}"),
    };
    let spacing = [0.8f32, 1.1, 1.6];
    let affine = DMat4::from_translation(DVec3::new(-20.0, 5.0, 3.5))
        * DMat4::from_rotation_z(0.2)
        * DMat4::from_scale(DVec3::new(0.8, 1.1, 1.6));
    Volume::new(dims, spacing, affine, channels, data).unwrap()
}

/// Checks every slab of `path` read in `order` against the in-memory reader.
fn check_slabs(path: &Path, planes: usize, order: &[usize]) -> NiftiSlabs {
    let vol = nifti::read(path).unwrap();
    let slabs = NiftiSlabs::open(path, planes).unwrap();
    let info = slabs.info();
    assert_eq!(info.dims, vol.dims(), "{}", path.display());
    assert_eq!(info.channels, vol.channels());
    assert_eq!(info.dtype, vol.dtype());
    assert_eq!(info.spacing_mm, vol.spacing_mm());
    assert_eq!(info.world_from_voxel, vol.world_from_voxel());
    let [nx, ny, nz] = vol.dims();
    let per_plane = nx * ny * vol.channels();
    for &s in order {
        let chunk = slabs.read_chunk([0, 0, s]).unwrap();
        let z0 = s * planes;
        let z1 = (z0 + planes).min(nz);
        assert_eq!(chunk.dims, [nx, ny, z1 - z0]);
        assert_eq!(chunk.data.dtype(), vol.dtype());
        assert_eq!(chunk.data.len(), (z1 - z0) * per_plane);
        let want = z0 * per_plane;
        let same = (0..chunk.data.len())
            .all(|i| chunk.data.get_f32(i).to_bits() == vol.data().get_f32(want + i).to_bits());
        assert!(
            same,
            "{}: slab {s} of {planes} planes differs",
            path.display()
        );
    }
    slabs
}

/// A planar RGB image (one colour plane after another, RGB-vector intent)
/// of `vol`'s voxels, built byte by byte.
fn planar_rgb_file(vol: &Volume) -> Vec<u8> {
    let [nx, ny, nz] = vol.dims();
    let VoxelData::U8(rgb) = vol.data() else {
        panic!("RGB is u8")
    };
    let mut h = NiftiHeader::new([nx as i16, ny as i16, nz as i16], DT_UINT8, 8);
    h.dim[0] = 5;
    h.dim[5] = 3;
    h.intent_code = 2003;
    let planar: Vec<u8> = (0..3)
        .flat_map(|c| rgb.iter().skip(c).step_by(3).copied())
        .collect();
    h.file(&planar, false)
}

#[test]
fn slabs_equal_the_in_memory_volume_in_every_layout() {
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path();
    // Plane counts that do and do not divide nz (17).
    let grey = volume([13, 11, 17], DType::U8, 1, 1);
    let wide = volume([9, 12, 17], DType::I16, 1, 2);
    let rgb = volume([7, 6, 17], DType::U8, 3, 3);
    let mut cases: Vec<PathBuf> = Vec::new();
    for (name, vol) in [
        ("grey.nii", &grey),
        ("grey.nii.gz", &grey),
        ("grey.hdr", &grey),
        ("grey_gz.hdr.gz", &grey),
        ("wide.nii.gz", &wide),
        ("wide.nii", &wide),
        ("rgb.nii", &rgb),
        ("rgb.nii.gz", &rgb),
    ] {
        let p = d.join(name);
        nifti::write(&p, vol).unwrap();
        assert_eq!(nifti::read(&p).unwrap().data(), vol.data(), "{name}");
        cases.push(p);
    }
    let planar = put(d, "planar.nii", &planar_rgb_file(&rgb));
    assert_eq!(nifti::read(&planar).unwrap().data(), rgb.data());
    cases.push(planar);
    for path in &cases {
        for planes in [1, 4, 5, 17, 40] {
            let slabs = 17usize.div_ceil(planes.min(17));
            let order: Vec<usize> = (0..slabs).collect();
            let s = check_slabs(path, planes, &order);
            assert_eq!(s.planes(), planes.min(17));
            assert_eq!(s.restarts(), 0);
            let gz = path.to_string_lossy().ends_with(".gz");
            assert_eq!(s.is_sequential(), gz, "{}", path.display());
        }
    }

    // Plain files in any order; a gzip stream keeps the last KEPT_SLABS
    // slabs, a second pass from slab 0 is free, and going back further
    // than kept decodes again from the top (still correct, counted).
    let order = [4, 0, 3, 1, 2];
    check_slabs(&d.join("grey.nii"), 4, &order);
    let s = check_slabs(&d.join("grey.nii.gz"), 2, &[0, 1, 2, 1, 0, 3, 4, 8, 0, 1]);
    assert_eq!(s.restarts(), 0);
    const { assert!(KEPT_SLABS <= 3, "the sequence below assumes at most 3 kept") };
    let s = check_slabs(&d.join("grey.nii.gz"), 2, &[0, 1, 2, 3, 4, 5, 1, 8]);
    assert_eq!(s.restarts(), 1);
    // Outside the grid.
    let s = NiftiSlabs::open(&d.join("grey.nii"), 4).unwrap();
    let e = s.read_chunk([0, 0, 5]).unwrap_err().to_string();
    assert!(e.contains("outside the 5 slabs"), "{e}");
    assert!(s.read_chunk([1, 0, 0]).is_err());
}

#[test]
fn truncated_and_corrupt_streams_fail_clearly() {
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path();
    let vol = volume([16, 16, 20], DType::U8, 1, 4);
    let plain = d.join("v.nii");
    nifti::write(&plain, &vol).unwrap();
    let bytes = std::fs::read(&plain).unwrap();

    // A plain file is checked before anything is read.
    let cut = put(d, "cut.nii", &bytes[..bytes.len() - 300]);
    let e = NiftiSlabs::open(&cut, 4).err().unwrap().to_string();
    assert!(e.contains("truncated") && e.contains("found 4820"), "{e}");
    // The .img of a pair too.
    nifti::write(&d.join("p.hdr"), &vol).unwrap();
    let img = std::fs::read(d.join("p.img")).unwrap();
    std::fs::write(d.join("p.img"), &img[..img.len() / 2]).unwrap();
    let e = NiftiSlabs::open(&d.join("p.hdr"), 4)
        .err()
        .unwrap()
        .to_string();
    assert!(e.contains("truncated"), "{e}");
    std::fs::remove_file(d.join("p.img")).unwrap();
    let e = NiftiSlabs::open(&d.join("p.hdr"), 4)
        .err()
        .unwrap()
        .to_string();
    assert!(e.contains("p.img"), "{e}");

    // A gzip stream cut short fails on the slab it runs out in, naming
    // the file; the slabs before it are good.
    let gz = common::gzip(&bytes);
    let cut = put(d, "cut.nii.gz", &gz[..gz.len() * 2 / 3]);
    let s = NiftiSlabs::open(&cut, 4).unwrap();
    let mut first_err = None;
    for k in 0..5 {
        match s.read_chunk([0, 0, k]) {
            Ok(_) => assert!(first_err.is_none(), "slab {k} after an error"),
            Err(e) => {
                first_err.get_or_insert((k, e.to_string()));
            }
        }
    }
    let (k, e) = first_err.expect("a truncated gzip stream must fail");
    assert!(k > 0, "the first slab is whole");
    assert!(e.contains("cut.nii.gz"), "{e}");
    // A flipped CRC is caught when the last slab is decoded.
    let mut bad = gz.clone();
    let at = bad.len() - 6;
    bad[at] ^= 0x55;
    let bad = put(d, "crc.nii.gz", &bad);
    let s = NiftiSlabs::open(&bad, 4).unwrap();
    for k in 0..4 {
        s.read_chunk([0, 0, k]).unwrap();
    }
    let e = s.read_chunk([0, 0, 4]).unwrap_err().to_string();
    assert!(e.contains("crc.nii.gz"), "{e}");

    // Planar RGB cannot come out of a gzip stream in z order.
    let rgb = volume([5, 4, 6], DType::U8, 3, 5);
    let planar = put(d, "planar.nii.gz", &common::gzip(&planar_rgb_file(&rgb)));
    let e = NiftiSlabs::open(&planar, 2).err().unwrap().to_string();
    assert!(e.contains("gunzip"), "{e}");
}

fn write_model(path: &Path, vol: &Volume, materials: usize) {
    let spec = FeatureSpec::for_volume(vol, Inputs::all(vol.channels())).unwrap();
    let materials = (0..materials)
        .map(|i| MaterialModel {
            name: format!("m{i}"),
            label: 2 + i as u8,
            colour: [1.0, 0.5, 0.2],
            classifier: common::random_mlp(spec.len(), 6, 40 + i as u64),
            samples_in: 1,
            samples_out: 1,
            training_seconds: 0.0,
        })
        .collect();
    ModelFile::new(spec, materials, SourceInfo::of(vol, None))
        .save(path)
        .unwrap();
}

/// Runs `volpaint classify`, returning stdout; panics with stderr on failure.
fn classify(model: &Path, volume: &Path, out: &Path, extra: &[&str]) -> String {
    let o = Command::new(BIN)
        .arg("classify")
        .arg("--model")
        .arg(model)
        .arg("--volume")
        .arg(volume)
        .arg("--out")
        .arg(out)
        .args(["--device", "cpu"])
        .args(extra)
        .env("RAYON_NUM_THREADS", "2")
        .output()
        .unwrap();
    assert!(
        o.status.success(),
        "classify {} -> {} {extra:?}: {}",
        volume.display(),
        out.display(),
        String::from_utf8_lossy(&o.stderr)
    );
    String::from_utf8_lossy(&o.stdout).into_owned()
}

/// A file's bytes, decompressed when it is gzip.
fn plain_bytes(path: &Path) -> Vec<u8> {
    let raw = std::fs::read(path).unwrap();
    if raw.starts_with(&[0x1f, 0x8b]) {
        let mut out = Vec::new();
        flate2::read::MultiGzDecoder::new(raw.as_slice())
            .read_to_end(&mut out)
            .unwrap();
        out
    } else {
        raw
    }
}

/// The bytes of an output: one file, or the header then the image of a pair.
fn output_bytes(path: &Path) -> Vec<u8> {
    let name = path.to_string_lossy().into_owned();
    if let Some(stem) = name.strip_suffix(".hdr.gz") {
        [
            plain_bytes(path),
            plain_bytes(&PathBuf::from(format!("{stem}.img.gz"))),
        ]
        .concat()
    } else if let Some(stem) = name.strip_suffix(".hdr") {
        [
            plain_bytes(path),
            plain_bytes(&PathBuf::from(format!("{stem}.img"))),
        ]
        .concat()
    } else {
        plain_bytes(path)
    }
}

/// NIfTI-1 `datatype` of a single-file output.
fn datatype(path: &Path) -> i16 {
    let b = plain_bytes(path);
    i16::from_le_bytes([b[70], b[71]])
}

#[test]
fn streamed_classification_equals_the_in_memory_one() {
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path();
    // 70 planes: more than the deepest slab, so every run has several.
    let grey = volume([24, 20, 70], DType::U8, 1, 6);
    let rgb = volume([16, 14, 70], DType::U8, 3, 7);
    let truth_mask: Vec<u8> = match grey.data() {
        VoxelData::U8(v) => v.iter().map(|&x| u8::from(x > 120)).collect(),
        _ => unreachable!(),
    };
    let truth = d.join("truth.nii.gz");
    let truth_vol = Volume::new(
        grey.dims(),
        grey.spacing_mm(),
        grey.world_from_voxel(),
        1,
        VoxelData::U8(truth_mask),
    )
    .unwrap();
    nifti::write(&truth, &truth_vol).unwrap();
    let grey_model = d.join("grey.json");
    write_model(&grey_model, &grey, 2);
    let rgb_model = d.join("rgb.json");
    write_model(&rgb_model, &rgb, 1);

    let inputs = [
        ("grey.nii", &grey, &grey_model),
        ("grey.nii.gz", &grey, &grey_model),
        ("grey.hdr", &grey, &grey_model),
        ("rgb.nii.gz", &rgb, &rgb_model),
    ];
    let outputs: [(&str, &[&str]); 5] = [
        ("f32.nii", &[]),
        ("u16.nii.gz", &[]),
        ("u8.nii", &["--out-dtype", "u8"]),
        ("pair.hdr.gz", &["--out-dtype", "f32"]),
        ("nosync.nii", &["--no-sync", "--out-dtype", "u16"]),
    ];
    for (input, vol, model) in inputs {
        let input = d.join(input);
        nifti::write(&input, vol).unwrap();
        for (out, extra) in outputs {
            let mem = d.join(format!("mem_{out}"));
            let streamed = d.join(format!("stream_{out}"));
            let mut with_truth: Vec<&str> = extra.to_vec();
            let truth_arg = truth.to_string_lossy().into_owned();
            if vol.channels() == 1 {
                with_truth.extend(["--truth", &truth_arg, "--truth-label", "1"]);
            }
            let a = classify(model, &input, &mem, &with_truth);
            let mut limited = with_truth.clone();
            limited.extend(["--memory-limit", "128M"]);
            let b = classify(model, &input, &streamed, &limited);
            assert!(
                output_bytes(&mem) == output_bytes(&streamed),
                "{} -> {out}: streamed output differs from the in-memory one",
                input.display()
            );
            if vol.channels() == 1 {
                let dice = |s: &str| {
                    s.lines()
                        .find(|l| l.starts_with("dice vs truth"))
                        .map(str::to_owned)
                        .unwrap_or_else(|| panic!("no dice line in {s}"))
                };
                assert_eq!(dice(&a), dice(&b), "{out}");
            }
        }
    }
    // The certainty type follows the extension unless told: float32 for
    // .nii, uint16 with scl_slope 1/65535 for .nii.gz; u8 on request.
    assert_eq!(datatype(&d.join("mem_f32.nii")), 16);
    assert_eq!(datatype(&d.join("stream_u16.nii.gz")), 512);
    assert_eq!(datatype(&d.join("stream_u8.nii")), 2);
    let b = plain_bytes(&d.join("stream_u16.nii.gz"));
    let slope = f32::from_le_bytes([b[112], b[113], b[114], b[115]]);
    assert!((slope - 1.0 / 65535.0).abs() < 1e-12, "scl_slope {slope}");
    // And what a reader decodes is the certainty to within half a step.
    let (_, f) = nifti::read_f32_channels(&d.join("mem_f32.nii")).unwrap();
    let (_, q) = nifti::read_f32_channels(&d.join("stream_u16.nii.gz")).unwrap();
    assert_eq!(f.len(), 1, "the rgb model wrote last: one material");
    let worst = f[0]
        .iter()
        .zip(&q[0])
        .map(|(a, b)| (a - b).abs())
        .fold(0.0f32, f32::max);
    assert!(worst <= 0.5 / 65535.0 + 1e-7, "u16 error {worst}");
}

#[test]
fn streamed_nifti_errors_name_the_problem() {
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path();
    let vol = volume([20, 20, 40], DType::U8, 1, 8);
    let model = d.join("m.json");
    write_model(&model, &vol, 1);
    let input = d.join("v.nii.gz");
    nifti::write(&input, &vol).unwrap();
    let gz = std::fs::read(&input).unwrap();
    let cut = put(d, "cut.nii.gz", &gz[..gz.len() / 2]);
    let out = d.join("o.nii");
    let o = Command::new(BIN)
        .arg("classify")
        .arg("--model")
        .arg(&model)
        .arg("--volume")
        .arg(&cut)
        .arg("--out")
        .arg(&out)
        .args(["--device", "cpu", "--memory-limit", "128M"])
        .output()
        .unwrap();
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(!o.status.success(), "a truncated input must fail");
    assert!(err.contains("cut.nii.gz"), "{err}");
    assert!(!err.contains("panicked"), "{err}");
    // Nothing is left behind: no output, no temporary file.
    let left: Vec<_> = std::fs::read_dir(d)
        .unwrap()
        .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
        .filter(|n| n.starts_with('o') || n.starts_with(".o") || n.contains("tmp"))
        .collect();
    assert!(left.is_empty(), "left behind: {left:?}");
}
