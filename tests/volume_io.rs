//! Volume file I/O: NIfTI round trips, files written by nibabel, headers
//! built byte by byte, NRRD (attached, gzip, detached) and raw.

mod common;

use std::path::Path;

use glam::{DMat4, DVec3, DVec4};
use volpaint::volume::{self, nifti, nrrd, raw, DType, RawDtype, RawParams, Volume, VoxelData};

use common::{gzip, i16_bytes, put, NiftiHeader};

/// NIfTI stores affines and quaternions as f32: each entry is off by at most
/// half an ulp (relative 6e-8); the qform path adds a few more roundings
/// (quaternion, sqrt). 1e-5 relative to the entry's size (+1 mm) is well
/// above that and well below any real geometry error (a wrong axis or sign
/// changes entries by ≥ 0.1).
fn assert_affine_close(a: DMat4, b: DMat4, what: &str) {
    for (x, y) in a.to_cols_array().iter().zip(b.to_cols_array()) {
        assert!(
            (x - y).abs() <= 1e-5 * (1.0 + x.abs().max(y.abs())),
            "{what}: affines differ\n{a}\n{b}"
        );
    }
}

/// A rotated, anisotropic, translated affine (30° about z, then 10° about x).
fn oblique_affine(spacing: [f32; 3], reflect: bool) -> DMat4 {
    let s = DVec3::new(
        spacing[0] as f64,
        spacing[1] as f64,
        if reflect { -1.0 } else { 1.0 } * spacing[2] as f64,
    );
    DMat4::from_translation(DVec3::new(-91.5, 12.25, 30.0))
        * DMat4::from_rotation_z(30f64.to_radians())
        * DMat4::from_rotation_x(10f64.to_radians())
        * DMat4::from_scale(s)
}

fn volume_of(dtype: DType, dims: [usize; 3], channels: usize, affine: DMat4) -> Volume {
    let n = dims.iter().product::<usize>() * channels;
    // Values that use the type's range, including negatives and extremes.
    let data = match dtype {
        DType::U8 => VoxelData::U8((0..n).map(|i| (i * 37 % 256) as u8).collect()),
        DType::I16 => VoxelData::I16(
            (0..n)
                .map(|i| (i as i32 * 2741 % 65536 - 32768) as i16)
                .collect(),
        ),
        DType::U16 => VoxelData::U16((0..n).map(|i| (i * 2741 % 65536) as u16).collect()),
        DType::F32 => VoxelData::F32(
            (0..n)
                .map(|i| (i as f32 - 7.5) * 1.0e-3 + 1.0e6 * (i % 3) as f32)
                .collect(),
        ),
    };
    let spacing = [
        affine.x_axis.truncate().length() as f32,
        affine.y_axis.truncate().length() as f32,
        affine.z_axis.truncate().length() as f32,
    ];
    Volume::new(dims, spacing, affine, channels, data).expect("valid test volume")
}

fn assert_same_volume(a: &Volume, b: &Volume, what: &str) {
    assert_eq!(a.dims(), b.dims(), "{what}: dims");
    assert_eq!(a.channels(), b.channels(), "{what}: channels");
    assert_eq!(a.dtype(), b.dtype(), "{what}: dtype");
    assert_eq!(a.data(), b.data(), "{what}: voxels");
    for (x, y) in a.spacing_mm().iter().zip(b.spacing_mm()) {
        // Both come from the same f32 (pixdim): exact.
        assert_eq!(*x, y, "{what}: spacing");
    }
    assert_affine_close(a.world_from_voxel(), b.world_from_voxel(), what);
}

fn header_i16(bytes: &[u8], off: usize) -> i16 {
    i16::from_le_bytes([bytes[off], bytes[off + 1]])
}

#[test]
fn nifti_round_trip_every_dtype_plain_and_gzip() {
    let dir = tempfile::tempdir().unwrap();
    let affine = oblique_affine([0.7, 1.1, 2.5], false);
    for dtype in [DType::U8, DType::I16, DType::U16, DType::F32] {
        for ext in ["nii", "nii.gz"] {
            let v = volume_of(dtype, [5, 4, 3], 1, affine);
            let path = dir.path().join(format!("{dtype:?}.{ext}"));
            nifti::write(&path, &v).unwrap();
            let bytes = std::fs::read(&path).unwrap();
            assert_eq!(
                bytes.starts_with(&[0x1f, 0x8b]),
                ext.ends_with("gz"),
                "{ext}"
            );
            let back = volume::load(&path).unwrap();
            assert_same_volume(&v, &back, &format!("{dtype:?} .{ext}"));
        }
    }
}

#[test]
fn nifti_rgb_round_trip() {
    let dir = tempfile::tempdir().unwrap();
    let v = volume_of(
        DType::U8,
        [3, 4, 2],
        3,
        oblique_affine([1.0, 1.0, 1.5], true),
    );
    for name in ["rgb.nii", "rgb.nii.gz"] {
        let path = dir.path().join(name);
        nifti::write(&path, &v).unwrap();
        let back = nifti::read(&path).unwrap();
        assert_same_volume(&v, &back, name);
    }
}

/// The writer stores the affine twice (sform and qform, both code 2); the
/// qform alone, decoded from its quaternion, must give the same affine,
/// also for a left-handed grid (qfac = -1).
#[test]
fn nifti_writer_keeps_rotation_in_sform_and_qform() {
    let dir = tempfile::tempdir().unwrap();
    for reflect in [false, true] {
        let affine = oblique_affine([0.8, 1.2, 3.0], reflect);
        let v = volume_of(DType::I16, [4, 3, 2], 1, affine);
        let path = dir.path().join("oblique.nii");
        nifti::write(&path, &v).unwrap();
        let mut bytes = std::fs::read(&path).unwrap();
        assert_eq!(header_i16(&bytes, 252), 2, "qform_code");
        assert_eq!(header_i16(&bytes, 254), 2, "sform_code");
        assert_affine_close(
            nifti::read(&path).unwrap().world_from_voxel(),
            affine,
            "sform",
        );
        // Drop the sform: the reader must fall back to the qform.
        bytes[254..256].copy_from_slice(&0i16.to_le_bytes());
        let qform_only = put(dir.path(), "qform_only.nii", &bytes);
        let back = nifti::read(&qform_only).unwrap();
        assert_affine_close(
            back.world_from_voxel(),
            affine,
            &format!("qform, reflect={reflect}"),
        );
    }
}

#[test]
fn nifti_scl_slope_is_applied_and_trivial_scaling_ignored() {
    let dir = tempfile::tempdir().unwrap();
    let raw: Vec<i16> = vec![-3, 0, 5, 1000, -32768, 32767];
    let payload = i16_bytes(&raw, false);
    let mut h = NiftiHeader::new([3, 2, 1], common::DT_INT16, 16);
    h.scl_slope = 0.5;
    h.scl_inter = -10.0;
    let v = nifti::read(&put(dir.path(), "scaled.nii", &h.file(&payload, false))).unwrap();
    assert_eq!(v.dtype(), DType::F32);
    for (i, r) in raw.iter().enumerate() {
        // 0.5·r − 10 is exact in f32 for these values.
        assert_eq!(v.data().get_f32(i), *r as f32 * 0.5 - 10.0);
    }
    for (slope, inter) in [(0.0, 5.0), (f32::NAN, 5.0), (1.0, 0.0)] {
        h.scl_slope = slope;
        h.scl_inter = inter;
        let v = nifti::read(&put(dir.path(), "unscaled.nii", &h.file(&payload, false))).unwrap();
        assert_eq!(v.data(), &VoxelData::I16(raw.clone()), "slope {slope}");
    }
}

#[test]
fn nifti_big_endian_header_and_data() {
    let dir = tempfile::tempdir().unwrap();
    let raw: Vec<i16> = (0..24).map(|i| i * 1000 - 12000).collect();
    let mut h = NiftiHeader::new([4, 3, 2], common::DT_INT16, 16);
    h.pixdim[1..4].copy_from_slice(&[0.5, 0.75, 2.0]);
    let path = put(dir.path(), "be.nii", &h.file(&i16_bytes(&raw, true), true));
    let v = nifti::read(&path).unwrap();
    assert_eq!(v.data(), &VoxelData::I16(raw));
    assert_eq!(v.spacing_mm(), [0.5, 0.75, 2.0]);
    assert_affine_close(
        v.world_from_voxel(),
        DMat4::from_scale(DVec3::new(0.5, 0.75, 2.0)),
        "pixdim scaling",
    );
}

/// Gzip is recognised by its magic bytes, not the name; multi-member gzip
/// streams are read to the end; voxels start at vox_offset, not at 352.
#[test]
fn nifti_gzip_by_content_multi_member_and_vox_offset() {
    let dir = tempfile::tempdir().unwrap();
    let raw: Vec<i16> = (0..24).collect();
    let mut h = NiftiHeader::new([4, 3, 2], common::DT_INT16, 16);
    h.vox_offset = 416.0;
    // Garbage between 352 and 416 would be read as voxels by a reader that
    // ignores vox_offset.
    let mut file = h.to_bytes(false);
    file.extend(std::iter::repeat_n(0xAB, 64));
    file.extend(i16_bytes(&raw, false));
    let want = VoxelData::I16(raw);
    let plain_as_gz = put(dir.path(), "plain.nii.gz", &file);
    assert_eq!(nifti::read(&plain_as_gz).unwrap().data(), &want);
    let gz_as_plain = put(dir.path(), "gz.nii", &gzip(&file));
    assert_eq!(nifti::read(&gz_as_plain).unwrap().data(), &want);
    let two_members = [gzip(&file[..300]), gzip(&file[300..])].concat();
    let multi = put(dir.path(), "multi.nii.gz", &two_members);
    assert_eq!(nifti::read(&multi).unwrap().data(), &want);
}

#[test]
fn nifti_hdr_img_pair() {
    let dir = tempfile::tempdir().unwrap();
    let raw: Vec<i16> = (0..24).map(|i| 3 * i - 7).collect();
    let mut h = NiftiHeader::new([4, 3, 2], common::DT_INT16, 16);
    h.magic = *b"ni1\0";
    h.vox_offset = 0.0;
    let hdr = put(dir.path(), "pair.hdr", &h.to_bytes(false)[..348]);
    put(dir.path(), "pair.img", &i16_bytes(&raw, false));
    assert_eq!(volume::load(&hdr).unwrap().data(), &VoxelData::I16(raw));
}

#[test]
fn nifti_i32_f64_become_f32() {
    let dir = tempfile::tempdir().unwrap();
    let ints: Vec<i32> = vec![-100_000, 0, 7, 16_777_216];
    let h = NiftiHeader::new([2, 2, 1], common::DT_INT32, 32);
    let bytes: Vec<u8> = ints.iter().flat_map(|v| v.to_le_bytes()).collect();
    let v = nifti::read(&put(dir.path(), "i32.nii", &h.file(&bytes, false))).unwrap();
    // All four are exactly representable in f32 (|v| ≤ 2^24).
    assert_eq!(
        v.data(),
        &VoxelData::F32(ints.iter().map(|&i| i as f32).collect())
    );

    let doubles = [-1.5e30f64, 0.25, f64::NAN, 3.0e38];
    let h = NiftiHeader::new([2, 2, 1], common::DT_FLOAT64, 64);
    let bytes: Vec<u8> = doubles.iter().flat_map(|v| v.to_le_bytes()).collect();
    let v = nifti::read(&put(dir.path(), "f64.nii", &h.file(&bytes, false))).unwrap();
    let VoxelData::F32(got) = v.data() else {
        panic!("expected f32")
    };
    for (g, d) in got.iter().zip(doubles) {
        assert!(g.is_nan() && d.is_nan() || *g == d as f32, "{g} vs {d}");
    }
}

#[test]
fn f32_channels_and_labels_round_trip() {
    let dir = tempfile::tempdir().unwrap();
    let dims = [4, 3, 2];
    let affine = oblique_affine([1.0, 2.0, 3.0], false);
    let spacing = [1.0, 2.0, 3.0];
    let a: Vec<f32> = (0..24).map(|i| i as f32 / 23.0).collect();
    let b: Vec<f32> = a.iter().map(|x| 1.0 - x).collect();
    let c: Vec<f32> = a.iter().map(|x| x * x).collect();

    let path = dir.path().join("certainty.nii.gz");
    nifti::write_f32_channels(&path, dims, spacing, affine, &[&a, &b, &c]).unwrap();
    let (geom, channels) = nifti::read_f32_channels(&path).unwrap();
    assert_eq!(geom.dims, dims);
    assert_eq!(geom.spacing_mm, spacing);
    assert_affine_close(geom.world_from_voxel, affine, "4-D");
    assert_eq!(channels, vec![a.clone(), b.clone(), c]);
    // A 4-D file is not a 3-D volume.
    let err = nifti::read(&path).unwrap_err().to_string();
    assert!(err.contains("dim[4] = 3"), "{err}");

    let one = dir.path().join("one.nii");
    nifti::write_f32_channels(&one, dims, spacing, affine, &[&a]).unwrap();
    assert_eq!(header_i16(&std::fs::read(&one).unwrap(), 40), 3, "dim[0]");
    let v = nifti::read(&one).unwrap();
    assert_eq!(v.data(), &VoxelData::F32(a.clone()));

    let err = nifti::write_f32_channels(&one, dims, spacing, affine, &[&a, &b[..5]]);
    assert!(err
        .unwrap_err()
        .to_string()
        .contains("channel 1 has 5 values"));

    let labels: Vec<u8> = (0..24).map(|i| (i % 4) as u8).collect();
    let lpath = dir.path().join("labels.nii.gz");
    nifti::write_u8_labels(&lpath, dims, spacing, affine, &labels).unwrap();
    let v = nifti::read(&lpath).unwrap();
    assert_eq!(v.data(), &VoxelData::U8(labels));
    assert_affine_close(v.world_from_voxel(), affine, "labels");
}

// --------------------------------------------------------- nibabel fixtures

fn fixture(name: &str) -> std::path::PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("tests/fixtures/nifti")
        .join(name)
}

fn expected() -> serde_json::Value {
    let text = std::fs::read_to_string(fixture("expected.json")).unwrap();
    serde_json::from_str(&text).unwrap()
}

fn json_affine(v: &serde_json::Value) -> DMat4 {
    let rows: Vec<Vec<f64>> = serde_json::from_value(v.clone()).unwrap();
    DMat4::from_cols(
        DVec4::new(rows[0][0], rows[1][0], rows[2][0], rows[3][0]),
        DVec4::new(rows[0][1], rows[1][1], rows[2][1], rows[3][1]),
        DVec4::new(rows[0][2], rows[1][2], rows[2][2], rows[3][2]),
        DVec4::new(rows[0][3], rows[1][3], rows[2][3], rows[3][3]),
    )
}

/// Files written by nibabel (tools/make_nifti_fixtures.py) read as nibabel
/// reads them: same affine, spacing, and scaled values.
#[test]
fn nibabel_fixtures_match_nibabel() {
    let exp = expected();
    let map = exp.as_object().unwrap();
    assert!(map.len() >= 20);
    // Both header versions, both NIfTI containers and MGH/MGZ are covered.
    for part in ["n2_", "_pair.hdr", ".mgz", ".mgh"] {
        assert!(
            map.keys().any(|k| k.contains(part)),
            "no fixture with {part}"
        );
    }
    for (name, e) in map {
        let path = fixture(name);
        let want_affine = json_affine(&e["affine"]);
        let zooms: Vec<f32> = serde_json::from_value(e["zooms"].clone()).unwrap();
        let want: Vec<f64> = serde_json::from_value(e["values"].clone()).unwrap();
        let shape: Vec<usize> = serde_json::from_value(e["shape"].clone()).unwrap();
        let is_mgh = volume::mgh::is_mgh_path(&path);
        let (affine, spacing, got): (DMat4, [f32; 3], Vec<f64>) = if shape.len() == 4 {
            let (g, ch) = if is_mgh {
                volume::mgh::read_f32_channels(&path)
            } else {
                nifti::read_f32_channels(&path)
            }
            .unwrap_or_else(|e| panic!("{name}: {e}"));
            assert_eq!(ch.len(), shape[3], "{name}");
            (
                g.world_from_voxel,
                g.spacing_mm,
                ch.concat().iter().map(|&v| v as f64).collect(),
            )
        } else {
            // volume::load picks the reader from the name, as the CLI does.
            let v = volume::load(&path).unwrap_or_else(|e| panic!("{name}: {e}"));
            assert_eq!(v.dims().to_vec(), shape, "{name}");
            let n = v.voxel_count() * v.channels();
            (
                v.world_from_voxel(),
                v.spacing_mm(),
                (0..n).map(|i| v.data().get_f32(i) as f64).collect(),
            )
        };
        assert_affine_close(affine, want_affine, name);
        assert_eq!(spacing.to_vec(), zooms, "{name}: spacing");
        assert_eq!(got.len(), want.len(), "{name}: value count");
        for (i, (g, w)) in got.iter().zip(&want).enumerate() {
            // Stored values are small integers or f32/f64 ramps: converting
            // to f32 costs at most half an ulp (relative 6e-8).
            assert!(
                (g - w).abs() <= 1e-7 * (1.0 + w.abs()),
                "{name}[{i}]: {g} vs {w}"
            );
        }
    }
    // Type mapping: the fixtures cover u8 (scaled → f32), i16, u16, i32, f64 BE, RGB.
    assert_eq!(
        nifti::read(&fixture("u8_scaled.nii")).unwrap().dtype(),
        DType::F32
    );
    assert_eq!(
        nifti::read(&fixture("u16.nii.gz")).unwrap().dtype(),
        DType::U16
    );
    assert_eq!(nifti::read(&fixture("rgb24.nii")).unwrap().channels(), 3);
}

/// nibabel's own test images (tools/fetch_nibabel_data.sh) read as nibabel
/// reads them (tests/fixtures/nibabel_data.json, tools/make_nibabel_expectations.py):
/// NIfTI-1, NIfTI-2 and MGZ, 3-D and 4-D. Skipped, loudly, when PyPI cannot
/// be reached.
#[test]
fn nibabel_test_data_reads_as_nibabel_reads_it() {
    let root = Path::new(env!("CARGO_MANIFEST_DIR"));
    let out = std::process::Command::new("bash")
        .arg(root.join("tools/fetch_nibabel_data.sh"))
        .output();
    let dir = match out {
        Ok(o) if o.status.success() => {
            std::path::PathBuf::from(String::from_utf8_lossy(&o.stdout).trim().to_string())
        }
        other => {
            eprintln!("\n\n**** SKIPPING nibabel test data: tools/fetch_nibabel_data.sh failed: {other:?} ****\n\n");
            return;
        }
    };
    let text = std::fs::read_to_string(root.join("tests/fixtures/nibabel_data.json")).unwrap();
    let exp: serde_json::Value = serde_json::from_str(&text).unwrap();
    let files = exp["files"].as_object().unwrap();
    for must in ["example_nifti2.nii.gz", "test.mgz", "anatomical.nii"] {
        assert!(
            files.contains_key(must),
            "{must} missing from the expectations"
        );
    }
    for (name, e) in files {
        let path = dir.join(name);
        let shape: Vec<usize> = serde_json::from_value(e["shape"].clone()).unwrap();
        if e.get("unreadable").is_some() {
            // A lone .hdr: its .img is not in nibabel's data either.
            let err = volume::load(&path).unwrap_err().to_string();
            assert!(err.contains(".img"), "{name}: {err}");
            continue;
        }
        let is_mgh = volume::mgh::is_mgh_path(&path);
        let (affine, spacing, got) = if shape.len() == 4 {
            let (g, ch) = if is_mgh {
                volume::mgh::read_f32_channels(&path)
            } else {
                nifti::read_f32_channels(&path)
            }
            .unwrap_or_else(|err| panic!("{name}: {err}"));
            assert_eq!(ch.len(), shape[3], "{name}: channels");
            (g.world_from_voxel, g.spacing_mm, ch.concat())
        } else {
            let v = volume::load(&path).unwrap_or_else(|err| panic!("{name}: {err}"));
            assert_eq!(v.dims().to_vec(), shape, "{name}");
            let n = v.voxel_count();
            (
                v.world_from_voxel(),
                v.spacing_mm(),
                (0..n).map(|i| v.data().get_f32(i)).collect::<Vec<f32>>(),
            )
        };
        assert_affine_close(affine, json_affine(&e["affine"]), name);
        let zooms: Vec<f64> = serde_json::from_value(e["zooms"].clone()).unwrap();
        for (a, z) in spacing.iter().zip(&zooms) {
            assert!(
                (*a as f64 - z).abs() <= 1e-6 * z,
                "{name}: spacing {spacing:?} vs {zooms:?}"
            );
        }
        let count = e["count"].as_u64().unwrap() as usize;
        assert_eq!(got.len(), count, "{name}: value count");
        let got64: Vec<f64> = got.iter().map(|&v| v as f64).collect();
        // Values are stored integers (exact in f32) or f32; the sums are
        // over ≤ 600k values, so f64 accumulation agrees to ~1e-12.
        let close = |a: f64, b: f64, what: &str| {
            assert!(
                (a - b).abs() <= 1e-6 * (1.0 + b.abs()),
                "{name}: {what} {a} vs nibabel {b}"
            )
        };
        close(got64.iter().sum(), e["sum"].as_f64().unwrap(), "sum");
        close(
            got64.iter().map(|v| v * v).sum(),
            e["sumsq"].as_f64().unwrap(),
            "sum of squares",
        );
        close(
            got64.iter().cloned().fold(f64::INFINITY, f64::min),
            e["min"].as_f64().unwrap(),
            "min",
        );
        close(
            got64.iter().cloned().fold(f64::NEG_INFINITY, f64::max),
            e["max"].as_f64().unwrap(),
            "max",
        );
        let idx: Vec<usize> = serde_json::from_value(e["sample_index"].clone()).unwrap();
        let sample: Vec<f64> = serde_json::from_value(e["sample"].clone()).unwrap();
        for (i, want) in idx.iter().zip(&sample) {
            close(got64[*i], *want, &format!("value [{i}]"));
        }
    }
}

/// A dimension past NIfTI-1's i16 limit is written as NIfTI-2 (which the
/// reader takes back), in every container: .nii, .nii.gz and .hdr/.img.
#[test]
fn nifti2_is_written_when_a_dimension_needs_it() {
    let dir = tempfile::tempdir().unwrap();
    let dims = [40_000, 2, 1];
    assert_eq!(nifti::version_for(dims, 1), nifti::Version::Two);
    assert_eq!(nifti::version_for([32_767, 2, 1], 1), nifti::Version::One);
    assert_eq!(nifti::version_for([4, 4, 4], 40_000), nifti::Version::Two);
    let n = dims.iter().product::<usize>();
    let values: Vec<f32> = (0..n).map(|i| (i % 1000) as f32 / 999.0).collect();
    let affine = oblique_affine([0.5, 0.75, 2.0], true);
    for name in ["wide.nii", "wide.nii.gz", "wide.hdr"] {
        let path = dir.path().join(name);
        nifti::write_f32_channels(&path, dims, [0.5, 0.75, 2.0], affine, &[&values]).unwrap();
        let head = if name.ends_with(".gz") {
            let mut d = flate2::read::MultiGzDecoder::new(std::fs::File::open(&path).unwrap());
            let mut b = vec![0u8; 4];
            std::io::Read::read_exact(&mut d, &mut b).unwrap();
            b
        } else {
            std::fs::read(&path).unwrap()[..4].to_vec()
        };
        assert_eq!(
            i32::from_le_bytes(head.try_into().unwrap()),
            540,
            "{name}: sizeof_hdr"
        );
        let v = nifti::read(&path).unwrap_or_else(|e| panic!("{name}: {e}"));
        assert_eq!(v.dims(), dims, "{name}");
        assert_eq!(v.data(), &VoxelData::F32(values.clone()), "{name}");
        assert_affine_close(v.world_from_voxel(), affine, name);
        assert_eq!(v.spacing_mm(), [0.5, 0.75, 2.0], "{name}");
    }
    assert!(dir.path().join("wide.img").exists());
}

/// .hdr/.img pairs are written for NIfTI-1 too, for every volume type.
#[test]
fn nifti1_pairs_round_trip() {
    let dir = tempfile::tempdir().unwrap();
    for dtype in [DType::U8, DType::I16, DType::U16, DType::F32] {
        let affine = oblique_affine([0.9, 1.1, 1.3], dtype == DType::I16);
        let v = volume_of(dtype, [5, 4, 3], 1, affine);
        let path = dir.path().join(format!("{dtype:?}.hdr"));
        nifti::write(&path, &v).unwrap();
        assert_eq!(std::fs::metadata(&path).unwrap().len(), 352);
        let img = dir.path().join(format!("{dtype:?}.img"));
        assert_eq!(
            std::fs::metadata(&img).unwrap().len() as usize,
            60 * dtype.size_bytes()
        );
        let back = nifti::read(&path).unwrap();
        assert_eq!(back.data(), v.data(), "{dtype:?}");
        assert_affine_close(back.world_from_voxel(), affine, "pair");
    }
}

/// Certainty stored as u16/u8 with scl_slope reads back as floats in [0, 1]
/// within the stated quantisation error: rounding to the nearest of 65535
/// or 255 levels is off by at most half a level, plus the f32 rounding of
/// the slope (relative 6e-8).
#[test]
fn quantised_certainty_reads_back_within_half_a_level() {
    let dir = tempfile::tempdir().unwrap();
    let dims = [17, 9, 5];
    let n = dims.iter().product::<usize>();
    // Every level boundary region, 0, 1, and values outside [0, 1] (clamped).
    let a: Vec<f32> = (0..n)
        .map(|i| match i {
            0 => -0.25,
            1 => 1.5,
            2 => 0.0,
            3 => 1.0,
            _ => (i as f32 * 0.618_034) % 1.0,
        })
        .collect();
    let b: Vec<f32> = a.iter().map(|x| 1.0 - x.clamp(0.0, 1.0)).collect();
    let affine = oblique_affine([1.0, 1.0, 1.0], false);
    for (dtype, levels, bytes) in [
        (nifti::CertaintyDtype::U16, 65535.0f64, 2),
        (nifti::CertaintyDtype::U8, 255.0, 1),
        (nifti::CertaintyDtype::F32, f64::INFINITY, 4),
    ] {
        for name in ["c.nii", "c.nii.gz"] {
            let path = dir.path().join(name);
            nifti::write_certainty(&path, dims, [1.0; 3], affine, &[&a, &b], dtype).unwrap();
            if name == "c.nii" {
                let len = std::fs::metadata(&path).unwrap().len() as usize;
                assert_eq!(len, 352 + 2 * n * bytes, "{dtype:?}");
            }
            let (g, ch) = nifti::read_f32_channels(&path).unwrap();
            assert_eq!(g.dims, dims);
            let bound = 0.5 / levels + 1e-7;
            for (c, (got, want)) in ch.iter().zip([&a, &b]).enumerate() {
                for (i, (g, w)) in got.iter().zip(want.iter()).enumerate() {
                    // f32 is stored as is; quantising clamps to [0, 1].
                    let quantised = levels.is_finite();
                    let w = if quantised { w.clamp(0.0, 1.0) } else { *w } as f64;
                    let err = (*g as f64 - w).abs();
                    assert!(
                        err <= bound,
                        "{dtype:?} {name} channel {c} [{i}]: {g} vs {w} (error {err}, bound {bound})"
                    );
                    assert!(
                        !quantised || (0.0..=1.0).contains(g),
                        "{dtype:?}: {g} outside [0, 1]"
                    );
                }
            }
        }
    }
}

/// A .nii.gz written by the parallel compressor has several gzip members
/// (a 9 MiB payload: the header and at least three blocks); it reads back,
/// and so does a single-member file from another compressor.
#[test]
fn parallel_gzip_output_is_multi_member_and_reads_back() {
    let dir = tempfile::tempdir().unwrap();
    let dims = [160, 120, 120];
    let n = dims.iter().product::<usize>();
    let values: Vec<f32> = (0..n)
        .map(|i| ((i * 7919) % 10007) as f32 / 10007.0)
        .collect();
    let path = dir.path().join("big.nii.gz");
    let affine = volume::axis_aligned_affine([1.0; 3]);
    nifti::write_f32_channels(&path, dims, [1.0; 3], affine, &[&values]).unwrap();
    let bytes = std::fs::read(&path).unwrap();
    let members = bytes
        .windows(3)
        .filter(|w| w == &[0x1f, 0x8b, 0x08])
        .count();
    assert!(members >= 4, "{members} gzip members");
    let v = nifti::read(&path).unwrap();
    assert_eq!(v.data(), &VoxelData::F32(values.clone()));
    // Re-compressed as one member (as gzip(1) would), it reads the same.
    let mut raw = Vec::new();
    std::io::Read::read_to_end(&mut flate2::read::MultiGzDecoder::new(&bytes[..]), &mut raw)
        .unwrap();
    let single = put(dir.path(), "single.nii.gz", &gzip(&raw));
    assert_eq!(nifti::read(&single).unwrap().data(), v.data());
}

// ---------------------------------------------------------------------- NRRD

fn nrrd_header(lines: &[&str]) -> Vec<u8> {
    let mut s = String::from("NRRD0004\n# written by volume_io.rs\n");
    for l in lines {
        s.push_str(l);
        s.push('\n');
    }
    s.push('\n');
    s.into_bytes()
}

#[test]
fn nrrd_raw_attached_with_lps_directions() {
    let dir = tempfile::tempdir().unwrap();
    let raw: Vec<i16> = (0..24).map(|i| i * 100 - 1000).collect();
    let file = [
        nrrd_header(&[
            "type: short",
            "dimension: 3",
            "space: left-posterior-superior",
            "sizes: 4 3 2",
            "space directions: (0.5,0,0) (0,0.6,0.1) (0,0,2.5)",
            "space origin: (10,-20,30)",
            "kinds: domain domain domain",
            "endian: big",
            "encoding: raw",
            "meta:=anything: goes",
        ]),
        i16_bytes(&raw, true),
    ]
    .concat();
    let v = nrrd::read(&put(dir.path(), "lps.nrrd", &file)).unwrap();
    assert_eq!(v.data(), &VoxelData::I16(raw));
    // LPS → RAS: x and y negated, z kept.
    let want = DMat4::from_cols(
        DVec4::new(-0.5, 0.0, 0.0, 0.0),
        DVec4::new(0.0, -0.6, 0.1, 0.0),
        DVec4::new(0.0, 0.0, 2.5, 0.0),
        DVec4::new(-10.0, 20.0, 30.0, 1.0),
    );
    assert_affine_close(v.world_from_voxel(), want, "LPS directions");
    let sy = (0.6f64 * 0.6 + 0.1 * 0.1).sqrt() as f32;
    assert_eq!(v.spacing_mm(), [0.5, sy, 2.5]);
}

#[test]
fn nrrd_gzip_float_and_spacings() {
    let dir = tempfile::tempdir().unwrap();
    let values: Vec<f32> = (0..24).map(|i| i as f32 * 0.125 - 1.0).collect();
    let le: Vec<u8> = values.iter().flat_map(|v| v.to_le_bytes()).collect();
    let file = [
        nrrd_header(&[
            "type: float",
            "dimension: 3",
            "sizes: 4 3 2",
            "spacings: 0.9 0.9 1.8",
            "endian: little",
            "encoding: gzip",
        ]),
        gzip(&le),
    ]
    .concat();
    let v = volume::load(&put(dir.path(), "f.nrrd", &file)).unwrap();
    assert_eq!(v.data(), &VoxelData::F32(values));
    assert_eq!(v.spacing_mm(), [0.9, 0.9, 1.8]);
    assert_affine_close(
        v.world_from_voxel(),
        DMat4::from_scale(DVec3::new(0.9, 0.9, 1.8)),
        "spacings",
    );
}

#[test]
fn nrrd_detached_header_with_skips() {
    let dir = tempfile::tempdir().unwrap();
    let raw: Vec<u16> = (0..24).map(|i| i * 2000).collect();
    let le: Vec<u8> = raw.iter().flat_map(|v| v.to_le_bytes()).collect();
    // Two text lines then 5 junk bytes before the voxels.
    let data = [b"line one\nline two\n".to_vec(), vec![9u8; 5], le.clone()].concat();
    put(dir.path(), "vol.raw", &data);
    let nhdr = nrrd_header(&[
        "type: unsigned short",
        "dimension: 3",
        "sizes: 4 3 2",
        "endian: little",
        "encoding: raw",
        "data file: vol.raw",
        "line skip: 2",
        "byte skip: 5",
    ]);
    let v = nrrd::read(&put(dir.path(), "vol.nhdr", &nhdr)).unwrap();
    assert_eq!(v.data(), &VoxelData::U16(raw.clone()));

    // byte skip -1: the voxels are the last bytes of the file.
    put(dir.path(), "tail.raw", &[vec![1u8; 77], le].concat());
    let nhdr = nrrd_header(&[
        "type: ushort",
        "dimension: 3",
        "sizes: 4 3 2",
        "endian: little",
        "encoding: raw",
        "datafile: tail.raw",
        "byteskip: -1",
    ]);
    let v = nrrd::read(&put(dir.path(), "tail.nhdr", &nhdr)).unwrap();
    assert_eq!(v.data(), &VoxelData::U16(raw));

    // A detached gzip payload.
    let values: Vec<u8> = (0..24).collect();
    put(dir.path(), "vol.raw.gz", &gzip(&values));
    let nhdr = nrrd_header(&[
        "type: uchar",
        "dimension: 3",
        "sizes: 4 3 2",
        "encoding: gz",
        "data file: vol.raw.gz",
    ]);
    let v = nrrd::read(&put(dir.path(), "gz.nhdr", &nhdr)).unwrap();
    assert_eq!(v.data(), &VoxelData::U8(values));
}

#[test]
fn nrrd_rgb_leading_axis() {
    let dir = tempfile::tempdir().unwrap();
    let rgb: Vec<u8> = (0..72).map(|i| (i * 7 % 256) as u8).collect();
    let file = [
        nrrd_header(&[
            "type: uchar",
            "dimension: 4",
            "sizes: 3 4 3 2",
            "space: RAS",
            "space directions: none (1,0,0) (0,1,0) (0,0,1)",
            "kinds: RGB-color domain domain domain",
            "encoding: raw",
        ]),
        rgb.clone(),
    ]
    .concat();
    let v = nrrd::read(&put(dir.path(), "rgb.nrrd", &file)).unwrap();
    assert_eq!((v.dims(), v.channels()), ([4, 3, 2], 3));
    assert_eq!(v.data(), &VoxelData::U8(rgb));
}

/// The same voxels through NIfTI and NRRD give the same volume.
#[test]
fn nrrd_and_nifti_agree() {
    let dir = tempfile::tempdir().unwrap();
    let v = volume_of(
        DType::I16,
        [4, 3, 2],
        1,
        DMat4::from_scale(DVec3::new(0.5, 1.0, 2.0)),
    );
    let npath = dir.path().join("a.nii");
    nifti::write(&npath, &v).unwrap();
    let VoxelData::I16(vals) = v.data() else {
        unreachable!()
    };
    let file = [
        nrrd_header(&[
            "type: int16",
            "dimension: 3",
            "sizes: 4 3 2",
            "space: RAS",
            "space directions: (0.5,0,0) (0,1,0) (0,0,2)",
            "endian: little",
            "encoding: raw",
        ]),
        i16_bytes(vals, false),
    ]
    .concat();
    let from_nrrd = nrrd::read(&put(dir.path(), "a.nrrd", &file)).unwrap();
    assert_same_volume(&nifti::read(&npath).unwrap(), &from_nrrd, "nrrd vs nifti");
}

// ----------------------------------------------------------------------- raw

#[test]
fn raw_big_and_little_endian_every_type() {
    let dir = tempfile::tempdir().unwrap();
    let dims = [3, 2, 2];
    let params = |dtype, big_endian, header_bytes| RawParams {
        dims,
        dtype,
        spacing_mm: [0.5, 0.5, 1.0],
        channels: 1,
        big_endian,
        header_bytes,
    };
    for be in [false, true] {
        let vals: Vec<i16> = (0..12).map(|i| (i * 3000 - 18000) as i16).collect();
        let path = put(
            dir.path(),
            "i16.raw",
            &[vec![0xEE; 16], i16_bytes(&vals, be)].concat(),
        );
        let v = raw::read(&path, &params(RawDtype::I16, be, 16)).unwrap();
        assert_eq!(v.data(), &VoxelData::I16(vals));
        assert_affine_close(
            v.world_from_voxel(),
            DMat4::from_scale(DVec3::new(0.5, 0.5, 1.0)),
            "raw affine",
        );

        let u: Vec<u16> = (0..12).map(|i| i * 5000).collect();
        let b: Vec<u8> = u
            .iter()
            .flat_map(|x| if be { x.to_be_bytes() } else { x.to_le_bytes() })
            .collect();
        let v = raw::read(
            &put(dir.path(), "u16.raw", &b),
            &params(RawDtype::U16, be, 0),
        )
        .unwrap();
        assert_eq!(v.data(), &VoxelData::U16(u));

        let f: Vec<f32> = (0..12).map(|i| i as f32 * -0.5).collect();
        let b: Vec<u8> = f
            .iter()
            .flat_map(|x| if be { x.to_be_bytes() } else { x.to_le_bytes() })
            .collect();
        let v = raw::read(
            &put(dir.path(), "f32.raw", &b),
            &params(RawDtype::F32, be, 0),
        )
        .unwrap();
        assert_eq!(v.data(), &VoxelData::F32(f.clone()));

        let b: Vec<u8> = f
            .iter()
            .flat_map(|&x| {
                if be {
                    (x as f64).to_be_bytes()
                } else {
                    (x as f64).to_le_bytes()
                }
            })
            .collect();
        let v = raw::read(
            &put(dir.path(), "f64.raw", &b),
            &params(RawDtype::F64, be, 0),
        )
        .unwrap();
        assert_eq!(v.data(), &VoxelData::F32(f.clone()));

        let i: Vec<i32> = (0..12).map(|k| k * 100_000 - 500_000).collect();
        let b: Vec<u8> = i
            .iter()
            .flat_map(|x| if be { x.to_be_bytes() } else { x.to_le_bytes() })
            .collect();
        let v = raw::read(
            &put(dir.path(), "i32.raw", &b),
            &params(RawDtype::I32, be, 0),
        )
        .unwrap();
        assert_eq!(
            v.data(),
            &VoxelData::F32(i.iter().map(|&k| k as f32).collect())
        );
    }
    let mut p = params(RawDtype::U8, false, 0);
    p.channels = 3;
    let rgb: Vec<u8> = (0..36).collect();
    let v = raw::read(&put(dir.path(), "rgb.raw", &rgb), &p).unwrap();
    assert_eq!((v.channels(), v.data()), (3, &VoxelData::U8(rgb)));
}

#[test]
fn unknown_extension_is_refused() {
    let err = volume::load(Path::new("volume.tiff"))
        .unwrap_err()
        .to_string();
    assert!(err.contains("unknown file type"), "{err}");
}

/// True when python3 can import nibabel (the cross-checks below need it).
fn have_nibabel() -> bool {
    let ok = std::process::Command::new("python3")
        .args(["-c", "import nibabel"])
        .output()
        .is_ok_and(|o| o.status.success());
    if !ok {
        eprintln!("\n\n**** SKIPPING: python3 with nibabel is not installed (pip install nibabel) ****\n\n");
    }
    ok
}

/// Writes one file per writer entry point (NIfTI-1 and -2, .nii, .nii.gz
/// and .hdr/.img, f32 and quantised certainty) and has nibabel check them
/// (tools/check_with_nibabel.py). Skipped when nibabel is not installed.
#[test]
fn written_files_open_in_nibabel() {
    if !have_nibabel() {
        return;
    }
    let dir = tempfile::tempdir().unwrap();
    let mut spec = serde_json::Map::new();
    let mut record_tol =
        |path: &Path, affine: DMat4, shape: Vec<usize>, values: Vec<f64>, atol: f64| {
            let rows: Vec<Vec<f64>> = (0..4).map(|r| affine.row(r).to_array().to_vec()).collect();
            let version = if shape.iter().any(|&d| d > 32_767) {
                2
            } else {
                1
            };
            spec.insert(
                path.display().to_string(),
                serde_json::json!({ "affine": rows, "shape": shape, "values": values,
                                    "atol": atol, "version": version }),
            );
        };
    let mut record = |path: &Path, affine: DMat4, shape: Vec<usize>, values: Vec<f64>| {
        record_tol(path, affine, shape, values, 0.0)
    };
    for (i, dtype) in [DType::U8, DType::I16, DType::U16, DType::F32]
        .into_iter()
        .enumerate()
    {
        let affine = oblique_affine([0.7, 1.1, 2.5], i % 2 == 1);
        let v = volume_of(dtype, [5, 4, 3], 1, affine);
        let path = dir.path().join(format!("{dtype:?}.nii.gz"));
        nifti::write(&path, &v).unwrap();
        let vals = (0..60).map(|k| v.data().get_f32(k) as f64).collect();
        record(&path, affine, vec![5, 4, 3], vals);
    }
    let affine = oblique_affine([1.0, 1.0, 1.5], true);
    let v = volume_of(DType::U8, [3, 4, 2], 3, affine);
    let path = dir.path().join("rgb.nii");
    nifti::write(&path, &v).unwrap();
    record(
        &path,
        affine,
        vec![3, 4, 2],
        (0..72).map(|k| v.data().get_f32(k) as f64).collect(),
    );
    let a: Vec<f32> = (0..24).map(|i| i as f32 / 23.0).collect();
    let b: Vec<f32> = a.iter().map(|x| 1.0 - x).collect();
    let affine = oblique_affine([1.0, 2.0, 3.0], false);
    let path = dir.path().join("certainty.nii.gz");
    nifti::write_f32_channels(&path, [4, 3, 2], [1.0, 2.0, 3.0], affine, &[&a, &b]).unwrap();
    record(
        &path,
        affine,
        vec![4, 3, 2, 2],
        a.iter().chain(&b).map(|&x| x as f64).collect(),
    );
    let labels: Vec<u8> = (0..24).map(|i| (i % 4) as u8).collect();
    let path = dir.path().join("labels.nii");
    nifti::write_u8_labels(&path, [4, 3, 2], [1.0, 2.0, 3.0], affine, &labels).unwrap();
    record(
        &path,
        affine,
        vec![4, 3, 2],
        labels.iter().map(|&x| x as f64).collect(),
    );

    // Pairs, NIfTI-2 and quantised certainty: nibabel applies scl_slope.
    let affine = oblique_affine([0.8, 0.9, 2.0], true);
    let v = volume_of(DType::I16, [5, 4, 3], 1, affine);
    let path = dir.path().join("pair.hdr");
    nifti::write(&path, &v).unwrap();
    let vals = (0..60).map(|k| v.data().get_f32(k) as f64).collect();
    record(&path, affine, vec![5, 4, 3], vals);
    let wide: Vec<f32> = (0..40_000).map(|i| (i % 97) as f32 / 96.0).collect();
    for name in ["wide.nii.gz", "wide2.hdr"] {
        let path = dir.path().join(name);
        nifti::write_f32_channels(&path, [40_000, 1, 1], [0.8, 0.9, 2.0], affine, &[&wide])
            .unwrap();
        record(
            &path,
            affine,
            vec![40_000, 1, 1],
            wide.iter().map(|&x| x as f64).collect(),
        );
    }
    for (dtype, levels) in [
        (nifti::CertaintyDtype::U16, 65535.0),
        (nifti::CertaintyDtype::U8, 255.0),
    ] {
        let path = dir.path().join(format!("certainty_{dtype:?}.nii.gz"));
        let affine = oblique_affine([1.0, 2.0, 3.0], false);
        nifti::write_certainty(&path, [4, 3, 2], [1.0, 2.0, 3.0], affine, &[&a, &b], dtype)
            .unwrap();
        record_tol(
            &path,
            affine,
            vec![4, 3, 2, 2],
            a.iter().chain(&b).map(|&x| x as f64).collect(),
            0.5 / levels + 1e-7,
        );
    }

    let spec_path = dir.path().join("expected.json");
    std::fs::write(&spec_path, serde_json::to_string(&spec).unwrap()).unwrap();
    let script = Path::new(env!("CARGO_MANIFEST_DIR")).join("tools/check_with_nibabel.py");
    let out = std::process::Command::new("python3")
        .arg(script)
        .arg(&spec_path)
        .output()
        .expect("run python3");
    let text = String::from_utf8_lossy(&out.stdout);
    println!("{text}{}", String::from_utf8_lossy(&out.stderr));
    assert!(out.status.success(), "nibabel disagrees:\n{text}");
}

/// Less common layouts: u8 RGB stored as planes along dim[4] (intent
/// RGB_VECTOR), int8 and uint32 voxels, and 2-D images (one slice).
#[test]
fn nifti_planar_rgb_int8_uint32_and_2d() {
    let dir = tempfile::tempdir().unwrap();
    let mut h = NiftiHeader::new([2, 2, 1], common::DT_UINT8, 8);
    h.dim[0] = 4;
    h.dim[4] = 3;
    h.intent_code = 2003;
    let planes: Vec<u8> = vec![1, 2, 3, 4, 11, 12, 13, 14, 21, 22, 23, 24];
    let v = nifti::read(&put(dir.path(), "planar.nii", &h.file(&planes, false))).unwrap();
    assert_eq!(v.channels(), 3);
    assert_eq!(
        v.data(),
        &VoxelData::U8(vec![1, 11, 21, 2, 12, 22, 3, 13, 23, 4, 14, 24])
    );

    let h = NiftiHeader::new([4, 1, 1], 256, 8);
    let v = nifti::read(&put(
        dir.path(),
        "i8.nii",
        &h.file(&[0x80, 0xFF, 0, 0x7F], false),
    ))
    .unwrap();
    assert_eq!(v.data(), &VoxelData::I16(vec![-128, -1, 0, 127]));

    let h = NiftiHeader::new([2, 1, 1], 768, 32);
    let bytes = [u32::MAX.to_le_bytes(), 5u32.to_le_bytes()].concat();
    let v = nifti::read(&put(dir.path(), "u32.nii", &h.file(&bytes, false))).unwrap();
    assert_eq!(v.data(), &VoxelData::F32(vec![u32::MAX as f32, 5.0]));

    let mut h = NiftiHeader::new([3, 2, 1], common::DT_INT16, 16);
    h.dim[0] = 2;
    h.pixdim[3] = 0.0; // unused axis: its spacing is not checked
    let v = nifti::read(&put(
        dir.path(),
        "slice.nii",
        &h.file(&i16_bytes(&[1, 2, 3, 4, 5, 6], false), false),
    ))
    .unwrap();
    assert_eq!((v.dims(), v.spacing_mm()), ([3, 2, 1], [1.0, 1.0, 1.0]));

    let file = [
        nrrd_header(&[
            "type: uchar",
            "dimension: 2",
            "sizes: 3 2",
            "spacings: 0.5 0.25",
            "encoding: raw",
        ]),
        vec![9u8; 6],
    ]
    .concat();
    let v = nrrd::read(&put(dir.path(), "slice.nrrd", &file)).unwrap();
    assert_eq!((v.dims(), v.spacing_mm()), ([3, 2, 1], [0.5, 0.25, 1.0]));
}
