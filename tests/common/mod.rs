//! Test helpers: NIfTI headers built byte by byte (independently of the
//! library's writer), gzip, and a corpus of malformed files for bad_input.rs.
#![allow(dead_code)] // each test binary uses a different subset

use std::io::Write;
use std::path::{Path, PathBuf};

use volpaint::volume::{RawDtype, RawParams};

/// An MLP with `hidden` units and weights drawn uniformly from [-2, 2)
/// (a classifier whose certainty varies over any volume, for tests that
/// compare two paths bit for bit).
pub fn random_mlp(
    n_inputs: usize,
    hidden: usize,
    seed: u64,
) -> volpaint::classify::model::AnyClassifier {
    random_mlp_scaled(n_inputs, hidden, 2.0, seed)
}

/// [`random_mlp`] with weights from [-scale, scale).
pub fn random_mlp_scaled(
    n_inputs: usize,
    hidden: usize,
    scale: f32,
    seed: u64,
) -> volpaint::classify::model::AnyClassifier {
    use rand::{Rng, SeedableRng};
    use volpaint::classify::mlp::{Mlp, MlpParams};
    let mut r = rand_pcg::Pcg64::seed_from_u64(seed);
    let mut draw =
        |n: usize| -> Vec<f32> { (0..n).map(|_| r.random_range(-scale..scale)).collect() };
    let (w1, b1, w2) = (draw(hidden * n_inputs), draw(hidden), draw(hidden));
    let b2 = draw(1)[0];
    volpaint::classify::model::AnyClassifier::Mlp(
        Mlp::from_weights(n_inputs, &w1, &b1, &w2, b2, MlpParams::default()).expect("random MLP"),
    )
}

/// An RBF-SVM with `n_sv` random support vectors in the normalised feature
/// box ([-0.3, 1.2) per feature), random dual coefficients and bias, Platt
/// slope 2.5.
pub fn random_svm(
    n_features: usize,
    n_sv: usize,
    gamma: f64,
    seed: u64,
) -> volpaint::classify::model::AnyClassifier {
    use rand::{Rng, SeedableRng};
    use volpaint::classify::svm::{Svm, SvmModel, SvmParams};
    let mut r = rand_pcg::Pcg64::seed_from_u64(seed);
    let support_vectors: Vec<f32> = (0..n_sv * n_features)
        .map(|_| r.random_range(-0.3f32..1.2))
        .collect();
    let dual_coef: Vec<f64> = (0..n_sv).map(|_| r.random_range(-1.0..1.0)).collect();
    let json = serde_json::json!({
        "n_features": n_features,
        "gamma": gamma,
        "support_vectors": support_vectors,
        "dual_coef": dual_coef,
        "bias": r.random_range(-0.3..0.3),
        "platt_slope": 2.5,
    });
    let model: SvmModel = serde_json::from_value(json).expect("random SVM model");
    volpaint::classify::model::AnyClassifier::Svm(
        Svm::from_model(model, SvmParams::default()).expect("random SVM"),
    )
}

/// A NIfTI-1 header with the fields the tests vary; everything else is zero.
#[derive(Debug, Clone)]
pub struct NiftiHeader {
    pub sizeof_hdr: i32,
    pub dim: [i16; 8],
    pub intent_code: i16,
    pub datatype: i16,
    pub bitpix: i16,
    pub pixdim: [f32; 8],
    pub vox_offset: f32,
    pub scl_slope: f32,
    pub scl_inter: f32,
    pub xyzt_units: u8,
    pub qform_code: i16,
    pub sform_code: i16,
    pub quatern: [f32; 3],
    pub qoffset: [f32; 3],
    pub srow: [[f32; 4]; 3],
    pub magic: [u8; 4],
}

pub const DT_UINT8: i16 = 2;
pub const DT_INT16: i16 = 4;
pub const DT_INT32: i16 = 8;
pub const DT_FLOAT32: i16 = 16;
pub const DT_COMPLEX64: i16 = 32;
pub const DT_FLOAT64: i16 = 64;
pub const DT_RGB24: i16 = 128;
pub const DT_UINT16: i16 = 512;
pub const DT_COMPLEX128: i16 = 1792;

impl NiftiHeader {
    /// A valid single-file 3-D header, 1 mm voxels, no transforms.
    pub fn new(dims: [i16; 3], datatype: i16, bitpix: i16) -> Self {
        NiftiHeader {
            sizeof_hdr: 348,
            dim: [3, dims[0], dims[1], dims[2], 1, 1, 1, 1],
            intent_code: 0,
            datatype,
            bitpix,
            pixdim: [1.0; 8],
            vox_offset: 352.0,
            scl_slope: 0.0,
            scl_inter: 0.0,
            xyzt_units: 2,
            qform_code: 0,
            sform_code: 0,
            quatern: [0.0; 3],
            qoffset: [0.0; 3],
            srow: [[0.0; 4]; 3],
            magic: *b"n+1\0",
        }
    }

    /// The 348-byte header plus the 4-byte (empty) extension flag.
    pub fn to_bytes(&self, big_endian: bool) -> Vec<u8> {
        let mut b = vec![0u8; 352];
        let mut put = |off: usize, le: &[u8]| {
            let mut v = le.to_vec();
            if big_endian {
                v.reverse();
            }
            b[off..off + v.len()].copy_from_slice(&v);
        };
        put(0, &self.sizeof_hdr.to_le_bytes());
        for (i, d) in self.dim.iter().enumerate() {
            put(40 + 2 * i, &d.to_le_bytes());
        }
        put(68, &self.intent_code.to_le_bytes());
        put(70, &self.datatype.to_le_bytes());
        put(72, &self.bitpix.to_le_bytes());
        for (i, p) in self.pixdim.iter().enumerate() {
            put(76 + 4 * i, &p.to_le_bytes());
        }
        put(108, &self.vox_offset.to_le_bytes());
        put(112, &self.scl_slope.to_le_bytes());
        put(116, &self.scl_inter.to_le_bytes());
        put(252, &self.qform_code.to_le_bytes());
        put(254, &self.sform_code.to_le_bytes());
        for (i, q) in self.quatern.iter().chain(&self.qoffset).enumerate() {
            put(256 + 4 * i, &q.to_le_bytes());
        }
        for (r, row) in self.srow.iter().enumerate() {
            for (i, v) in row.iter().enumerate() {
                put(280 + 16 * r + 4 * i, &v.to_le_bytes());
            }
        }
        b[123] = self.xyzt_units;
        b[344..348].copy_from_slice(&self.magic);
        b
    }

    /// Header (padded with zeros up to `vox_offset` when it is larger) + payload.
    pub fn file(&self, payload: &[u8], big_endian: bool) -> Vec<u8> {
        let mut b = self.to_bytes(big_endian);
        if self.vox_offset.is_finite() && self.vox_offset as usize > b.len() {
            b.resize(self.vox_offset as usize, 0);
        }
        b.extend_from_slice(payload);
        b
    }
}

/// Little-endian bytes of i16 values.
pub fn i16_bytes(values: &[i16], big_endian: bool) -> Vec<u8> {
    values
        .iter()
        .flat_map(|v| {
            if big_endian {
                v.to_be_bytes()
            } else {
                v.to_le_bytes()
            }
        })
        .collect()
}

pub fn gzip(bytes: &[u8]) -> Vec<u8> {
    let mut enc = flate2::write::GzEncoder::new(Vec::new(), flate2::Compression::default());
    enc.write_all(bytes).expect("gzip to memory");
    enc.finish().expect("gzip to memory")
}

pub fn put(dir: &Path, name: &str, bytes: &[u8]) -> PathBuf {
    let p = dir.join(name);
    std::fs::write(&p, bytes).expect("write test file");
    p
}

/// The payload limit the corpus is read with: 1 MiB, so "too large" cases
/// need only small headers and no test depends on the environment.
pub const CORPUS_LIMIT_BYTES: u64 = 1 << 20;

/// Which reader a corpus file is meant for.
#[derive(Debug, Clone)]
pub enum Reader {
    Nifti,
    Mgh,
    Nrrd,
    Raw(RawParams),
}

/// One malformed file and a substring its error message must contain.
#[derive(Debug, Clone)]
pub struct BadCase {
    pub name: String,
    pub path: PathBuf,
    pub reader: Reader,
    pub expect: String,
}

fn raw_params(dims: [usize; 3], dtype: RawDtype) -> RawParams {
    RawParams {
        dims,
        dtype,
        spacing_mm: [1.0; 3],
        channels: 1,
        big_endian: false,
        header_bytes: 0,
    }
}

/// Writes the corpus of malformed files into `dir`.
pub fn bad_corpus(dir: &Path) -> Vec<BadCase> {
    let mut cases = Vec::new();
    let mut add = |name: &str, bytes: Vec<u8>, reader: Reader, expect: &str| {
        let path = put(dir, name, &bytes);
        cases.push(BadCase {
            name: name.to_string(),
            path,
            reader,
            expect: expect.to_string(),
        });
    };

    // ---- NIfTI: a valid 4x3x2 int16 image to break in one way each.
    let good = NiftiHeader::new([4, 3, 2], DT_INT16, 16);
    let payload = i16_bytes(&(0..24).collect::<Vec<i16>>(), false);
    let good_file = good.file(&payload, false);
    let nifti = |name: &str, h: &NiftiHeader, expect: &str| {
        (
            name.to_string(),
            h.file(&payload, false),
            expect.to_string(),
        )
    };
    let mut nii: Vec<(String, Vec<u8>, String)> = vec![
        (
            "empty.nii".into(),
            vec![],
            "header truncated: 0 of 348".into(),
        ),
        (
            "truncated_header.nii".into(),
            good_file[..200].to_vec(),
            "header truncated: 200 of 348".into(),
        ),
        (
            "truncated_data.nii".into(),
            good_file[..352 + 20].to_vec(),
            "expected 48 bytes of voxel data, found 20".into(),
        ),
        (
            "truncated_data.nii.gz".into(),
            gzip(&good_file[..352 + 20]),
            "expected 48 bytes of voxel data, found 20".into(),
        ),
    ];
    let whole_gz = gzip(&good_file);
    nii.push((
        "truncated_gzip_stream.nii.gz".into(),
        whole_gz[..whole_gz.len() / 2].to_vec(),
        "truncated".into(),
    ));
    let mut corrupt = whole_gz.clone();
    let n = corrupt.len();
    // Flip bytes in the deflate body and the CRC: the stream cannot verify.
    for b in &mut corrupt[n / 2..n - 4] {
        *b ^= 0x5a;
    }
    nii.push(("corrupt.nii.gz".into(), corrupt, "corrupt".into()));
    let mut bad_crc = whole_gz.clone();
    let n = bad_crc.len();
    bad_crc[n - 8] ^= 0xff; // CRC32 of the trailer only
    nii.push(("bad_crc.nii.gz".into(), bad_crc, "corrupt".into()));

    let mut h = good.clone();
    h.magic = *b"abc\0";
    nii.push(nifti("bad_magic.nii", &h, "bad magic"));
    let mut h = good.clone();
    h.sizeof_hdr = 300;
    nii.push(nifti("bad_sizeof_hdr.nii", &h, "sizeof_hdr is 300"));
    let mut h = good.clone();
    h.sizeof_hdr = 540;
    nii.push(nifti("nifti2_sizeof.nii", &h, "NIfTI-2"));
    let mut h = good.clone();
    h.dim[0] = 0;
    nii.push(nifti("dim0_zero.nii", &h, "dim[0] = 0"));
    let mut h = good.clone();
    h.dim[0] = 8;
    nii.push(nifti("dim0_eight.nii", &h, "dim[0] = 8"));
    let mut h = good.clone();
    h.dim[2] = -3;
    nii.push(nifti(
        "negative_dim.nii",
        &h,
        "dim[2] = -3 must be at least 1",
    ));
    let mut h = good.clone();
    h.dim[3] = 0;
    nii.push(nifti("zero_dim.nii", &h, "dim[3] = 0 must be at least 1"));
    let mut h = good.clone();
    h.dim[1..4].copy_from_slice(&[i16::MAX; 3]); // 2^45 voxels
    nii.push(nifti("huge_dims.nii", &h, "more than the limit"));
    let mut h = NiftiHeader::new([200, 200, 200], DT_FLOAT32, 32); // 32 MB > 1 MiB
    h.vox_offset = 352.0;
    nii.push(nifti("over_limit.nii", &h, "more than the limit"));
    let mut h = good.clone();
    h.dim[0] = 4;
    h.dim[4] = 5;
    nii.push(nifti("four_d.nii", &h, "dim[4] = 5: only 3-D images"));
    let mut h = good.clone();
    h.dim[0] = 6;
    h.dim[6] = 2;
    nii.push(nifti("six_d.nii", &h, "dim[6] = 2"));
    for (name, i, v, expect) in [
        ("nan_pixdim.nii", 1, f32::NAN, "pixdim[1] = NaN"),
        ("inf_pixdim.nii", 1, f32::INFINITY, "pixdim[1] = inf"),
        ("zero_pixdim.nii", 2, 0.0, "pixdim[2] = 0"),
        ("negative_pixdim.nii", 3, -1.0, "pixdim[3] = -1"),
    ] {
        let mut h = good.clone();
        h.pixdim[i] = v;
        nii.push(nifti(name, &h, expect));
    }
    for (name, dt, bitpix, expect) in [
        ("complex64.nii", DT_COMPLEX64, 64, "complex64"),
        ("complex128.nii", DT_COMPLEX128, 128, "complex128"),
        ("datatype_unknown.nii", 9999, 16, "not a NIfTI-1 datatype"),
        (
            "bitpix_mismatch.nii",
            DT_INT16,
            32,
            "bitpix 32 does not match datatype 4",
        ),
        (
            "rgb_bitpix_mismatch.nii",
            DT_RGB24,
            8,
            "bitpix 8 does not match datatype 128",
        ),
    ] {
        let mut h = good.clone();
        h.datatype = dt;
        h.bitpix = bitpix;
        nii.push(nifti(name, &h, expect));
    }
    for (name, off, expect) in [
        ("vox_offset_small.nii", 100.0, "vox_offset 100 is invalid"),
        ("vox_offset_zero.nii", 0.0, "vox_offset 0 is invalid"),
        ("vox_offset_nan.nii", f32::NAN, "vox_offset NaN is invalid"),
        (
            "vox_offset_fraction.nii",
            352.5,
            "vox_offset 352.5 is invalid",
        ),
    ] {
        let mut h = good.clone();
        h.vox_offset = off;
        nii.push(nifti(name, &h, expect));
    }
    let mut h = good.clone();
    h.vox_offset = 1.0e6;
    nii.push((
        "vox_offset_past_eof.nii".into(),
        [h.to_bytes(false), payload.clone()].concat(),
        "vox_offset 1000000 is past the end of the file".into(),
    ));
    nii.push((
        "vox_offset_past_eof.nii.gz".into(),
        gzip(&[h.to_bytes(false), payload.clone()].concat()),
        "vox_offset 1000000 is past the end of the data".into(),
    ));
    let mut h = good.clone();
    h.magic = *b"ni1\0";
    nii.push(nifti("pair_magic_in_nii.nii", &h, "not a .hdr file"));
    let mut h = good.clone();
    h.qform_code = 1;
    h.quatern = [0.8, 0.8, 0.0];
    nii.push(nifti("bad_quaternion.nii", &h, "b²+c²+d²"));
    let mut h = good.clone();
    h.qform_code = 1;
    h.pixdim[0] = 0.5;
    nii.push(nifti("bad_qfac.nii", &h, "qfac"));
    let mut h = good.clone();
    h.qform_code = 1;
    h.qoffset[1] = f32::NAN;
    nii.push(nifti("nan_qoffset.nii", &h, "non-finite"));
    let mut h = good.clone();
    h.sform_code = 1;
    h.srow[1][1] = f32::INFINITY;
    nii.push(nifti("inf_sform.nii", &h, "non-finite"));
    let mut h = good.clone();
    h.sform_code = 1; // all-zero srows
    nii.push(nifti("singular_sform.nii", &h, "singular"));
    let mut h = good.clone();
    h.sform_code = 9;
    nii.push(nifti("bad_sform_code.nii", &h, "sform_code 9"));
    let f64_header = NiftiHeader::new([2, 1, 1], DT_FLOAT64, 64);
    nii.push((
        "f64_out_of_f32_range.nii".into(),
        f64_header.file(
            &[1.0e300f64.to_le_bytes(), 2.0f64.to_le_bytes()].concat(),
            false,
        ),
        "outside the float32 range".into(),
    ));
    let mut h = NiftiHeader::new([2, 1, 1], DT_INT16, 16);
    h.scl_slope = 1.0e38;
    nii.push((
        "scaled_out_of_f32_range.nii".into(),
        h.file(&i16_bytes(&[1000, 1], false), false),
        "outside the float32 range".into(),
    ));
    for (name, bytes, expect) in nii {
        add(&name, bytes, Reader::Nifti, &expect);
    }

    // ---- NIfTI-2: nibabel's 5x4x3 int16 file (with an extension) to break.
    for (name, bytes, expect) in nifti2_cases() {
        add(&name, bytes, Reader::Nifti, &expect);
    }
    // ---- MGH / MGZ: nibabel's 4x3x2 uint8 file to break.
    for (name, bytes, expect) in mgh_cases() {
        add(&name, bytes, Reader::Mgh, &expect);
    }

    // ---- NRRD: a valid header to break; data are 4x3x2 shorts.
    let header = |lines: &[&str]| {
        let mut s = String::from("NRRD0004\n");
        for l in lines {
            s.push_str(l);
            s.push('\n');
        }
        s.push('\n');
        s.into_bytes()
    };
    let base = [
        "type: short",
        "dimension: 3",
        "sizes: 4 3 2",
        "encoding: raw",
        "endian: little",
        "spacings: 1 1 1",
    ];
    let with = |replace: &str, by: Option<&str>| -> Vec<u8> {
        let lines: Vec<&str> = base
            .iter()
            .filter_map(|l| if l.starts_with(replace) { by } else { Some(*l) })
            .collect();
        [header(&lines), payload.clone()].concat()
    };
    let extra = |line: &str| -> Vec<u8> {
        let mut lines = base.to_vec();
        lines.push(line);
        [header(&lines), payload.clone()].concat()
    };
    let mut nrrd: Vec<(&str, Vec<u8>, &str)> = vec![
        (
            "missing_type.nrrd",
            with("type", None),
            "missing required field 'type'",
        ),
        (
            "missing_sizes.nrrd",
            with("sizes", None),
            "missing required field 'sizes'",
        ),
        (
            "missing_dimension.nrrd",
            with("dimension", None),
            "missing required field 'dimension'",
        ),
        (
            "missing_encoding.nrrd",
            with("encoding", None),
            "missing required field 'encoding'",
        ),
        (
            "missing_endian.nrrd",
            with("endian", None),
            "missing required field 'endian'",
        ),
        (
            "unknown_encoding.nrrd",
            with("encoding", Some("encoding: zip9")),
            "unknown encoding",
        ),
        (
            "bzip2_encoding.nrrd",
            with("encoding", Some("encoding: bzip2")),
            "\"bzip2\" is not supported",
        ),
        (
            "bad_endian.nrrd",
            with("endian", Some("endian: middle")),
            "endian \"middle\"",
        ),
        (
            "unknown_type.nrrd",
            with("type", Some("type: block")),
            "NRRD type \"block\"",
        ),
        (
            "int64_type.nrrd",
            with("type", Some("type: int64")),
            "NRRD type \"int64\"",
        ),
        (
            "sizes_count.nrrd",
            with("sizes", Some("sizes: 4 3")),
            "sizes has 2 entries",
        ),
        (
            "sizes_negative.nrrd",
            with("sizes", Some("sizes: 4 -3 2")),
            "\"-3\" is not a positive integer",
        ),
        (
            "sizes_zero.nrrd",
            with("sizes", Some("sizes: 4 0 2")),
            "\"0\" is not a positive integer",
        ),
        (
            "sizes_text.nrrd",
            with("sizes", Some("sizes: 4 x 2")),
            "\"x\" is not a positive integer",
        ),
        (
            "sizes_overflow.nrrd",
            with("sizes", Some("sizes: 4294967296 4294967296 4294967296")),
            "overflows",
        ),
        (
            "sizes_over_limit.nrrd",
            with("sizes", Some("sizes: 1000 1000 1000")),
            "more than the limit",
        ),
        (
            "dimension_zero.nrrd",
            with("dimension", Some("dimension: 0")),
            "dimension \"0\"",
        ),
        (
            "spacing_zero.nrrd",
            with("spacings", Some("spacings: 0 1 1")),
            "spacings: axis 0 has spacing \"0\"",
        ),
        (
            "spacing_nan.nrrd",
            with("spacings", Some("spacings: 1 nan 1")),
            "spacings: axis 1 has spacing \"nan\"",
        ),
        (
            "spacing_negative.nrrd",
            with("spacings", Some("spacings: 1 1 -2")),
            "spacings: axis 2 has spacing \"-2\"",
        ),
        (
            "unknown_field.nrrd",
            extra("colour: blue"),
            "unknown field \"colour\"",
        ),
        (
            "duplicate_field.nrrd",
            extra("type: short"),
            "field \"type\" appears twice",
        ),
        (
            "malformed_line.nrrd",
            extra("just some words"),
            "malformed header line",
        ),
        (
            "directions_without_space.nrrd",
            with(
                "spacings",
                Some("space directions: (1,0,0) (0,1,0) (0,0,1)"),
            ),
            "'space directions' given without 'space'",
        ),
        (
            "truncated.nrrd",
            [header(&base), payload[..30].to_vec()].concat(),
            "expected 48 bytes of voxel data, found 30",
        ),
        (
            "bad_magic.nrrd",
            [
                b"NRRX0004\n".to_vec(),
                with("type", Some("type: short"))[9..].to_vec(),
            ]
            .concat(),
            "bad magic",
        ),
        (
            "no_blank_line.nrrd",
            b"NRRD0004\ntype: short\ndimension: 3\nsizes: 4 3 2\nencoding: raw\nendian: little\n"
                .to_vec(),
            "no blank line",
        ),
        (
            "gzip_not_gzip.nrrd",
            with("encoding", Some("encoding: gzip")),
            "do not start with the gzip magic",
        ),
        (
            "five_d.nrrd",
            with("sizes", Some("sizes: 1 1 4 3 2")),
            "sizes has 5 entries",
        ),
    ];
    let d5 = {
        let mut lines = base.to_vec();
        lines[1] = "dimension: 5";
        lines[2] = "sizes: 2 1 4 3 1";
        lines[5] = "spacings: 1 1 1 1 1";
        [header(&lines), payload.clone()].concat()
    };
    nrrd.push(("dimension5.nrrd", d5, "5-D data is not supported"));
    let leading5 = {
        let mut lines = base.to_vec();
        lines[0] = "type: uchar";
        lines[1] = "dimension: 4";
        lines[2] = "sizes: 5 4 3 2";
        lines[5] = "spacings: nan 1 1 1";
        [header(&lines), vec![0u8; 120]].concat()
    };
    nrrd.push(("leading_axis5.nrrd", leading5, "leading axis of 5"));
    let rgb_short = {
        let mut lines = base.to_vec();
        lines[1] = "dimension: 4";
        lines[2] = "sizes: 3 4 3 2";
        lines[5] = "spacings: nan 1 1 1";
        [header(&lines), vec![0u8; 144]].concat()
    };
    nrrd.push(("rgb_short.nrrd", rgb_short, "needs type uchar"));
    let space = |dirs: &str| {
        let mut lines = base.to_vec();
        lines[5] = dirs;
        lines.push("space: left-posterior-superior");
        [header(&lines), payload.clone()].concat()
    };
    nrrd.push((
        "directions_short_vector.nrrd",
        space("space directions: (1,0) (0,1,0) (0,0,1)"),
        "malformed vector",
    ));
    nrrd.push((
        "directions_nan.nrrd",
        space("space directions: (1,0,0) (0,nan,0) (0,0,1)"),
        "malformed vector",
    ));
    nrrd.push((
        "directions_degenerate.nrrd",
        space("space directions: (1,0,0) (2,0,0) (0,0,1)"),
        "degenerate",
    ));
    nrrd.push((
        "directions_none_spatial.nrrd",
        space("space directions: (1,0,0) none (0,0,1)"),
        "spatial axis 1 has no direction",
    ));
    nrrd.push((
        "byte_skip_gzip.nrrd",
        {
            let mut lines = base.to_vec();
            lines[3] = "encoding: gzip";
            lines.push("byte skip: -1");
            [header(&lines), gzip(&payload)].concat()
        },
        "byte skip -1 needs raw encoding",
    ));
    let mut corrupt = gzip(&payload);
    let n = corrupt.len();
    for b in &mut corrupt[10..n - 4] {
        *b ^= 0x33;
    }
    nrrd.push((
        "corrupt_gzip.nrrd",
        [header(&with_lines(&base, 3, "encoding: gzip")), corrupt].concat(),
        "corrupt",
    ));
    let gz = gzip(&payload);
    nrrd.push((
        "truncated_gzip.nrrd",
        [
            header(&with_lines(&base, 3, "encoding: gzip")),
            gz[..gz.len() / 2].to_vec(),
        ]
        .concat(),
        "truncated",
    ));
    let detached = {
        let mut lines = base.to_vec();
        lines.push("data file: missing_payload.raw");
        header(&lines)
    };
    nrrd.push(("detached_missing.nhdr", detached, "missing_payload.raw"));
    let list = {
        let mut lines = base.to_vec();
        lines.push("data file: LIST");
        header(&lines)
    };
    nrrd.push(("detached_list.nhdr", list, "only a single data file"));
    nrrd.push(("empty.nrrd", vec![], "empty file"));
    for (name, bytes, expect) in nrrd {
        add(name, bytes, Reader::Nrrd, expect);
    }

    // ---- Raw.
    let raw = |dims, dtype| raw_params(dims, dtype);
    add(
        "short.raw",
        vec![0u8; 60],
        Reader::Raw(raw([4, 4, 4], RawDtype::U8)),
        "expected 64 bytes of voxel data",
    );
    add(
        "short_found.raw",
        vec![0u8; 60],
        Reader::Raw(raw([4, 4, 4], RawDtype::U8)),
        "the file holds 60",
    );
    add(
        "long.raw",
        vec![0u8; 70],
        Reader::Raw(raw([4, 4, 4], RawDtype::U8)),
        "expected 64 bytes of voxel data ([4, 4, 4] x 1 channel(s) of U8) after 0 header bytes, but the file holds 70",
    );
    add(
        "wrong_type.raw",
        vec![0u8; 64],
        Reader::Raw(raw([4, 4, 4], RawDtype::F32)),
        "expected 256 bytes",
    );
    let mut p = raw([4, 4, 4], RawDtype::U8);
    p.header_bytes = 100;
    add(
        "header_past_end.raw",
        vec![0u8; 64],
        Reader::Raw(p),
        "fewer than the 100 header bytes",
    );
    add(
        "overflow.raw",
        vec![0u8; 8],
        Reader::Raw(raw([usize::MAX / 2, 4, 1], RawDtype::U8)),
        "overflows",
    );
    add(
        "over_limit.raw",
        vec![0u8; 8],
        Reader::Raw(raw([1024, 1024, 2], RawDtype::U8)),
        "more than the limit",
    );
    add(
        "zero_dim.raw",
        vec![0u8; 8],
        Reader::Raw(raw([4, 0, 2], RawDtype::U8)),
        "every dimension must be at least 1",
    );
    let mut p = raw([2, 2, 2], RawDtype::U8);
    p.spacing_mm = [1.0, f32::NAN, 1.0];
    add(
        "nan_spacing.raw",
        vec![0u8; 8],
        Reader::Raw(p),
        "invalid voxel spacing",
    );
    let mut p = raw([2, 2, 2], RawDtype::I16);
    p.channels = 3;
    add(
        "rgb_i16.raw",
        vec![0u8; 48],
        Reader::Raw(p),
        "RGB raw data must be u8",
    );
    let mut p = raw([2, 2, 2], RawDtype::U8);
    p.channels = 2;
    add("two_channels.raw", vec![0u8; 16], Reader::Raw(p), "not 2");
    add(
        "empty.raw",
        vec![],
        Reader::Raw(raw([1, 1, 1], RawDtype::U8)),
        "expected 1 bytes",
    );
    cases
}

/// `lines` with line `i` replaced.
fn with_lines<'a>(lines: &[&'a str], i: usize, by: &'a str) -> Vec<&'a str> {
    let mut v = lines.to_vec();
    v[i] = by;
    v
}

/// A committed fixture written by nibabel (tests/fixtures/nifti).
pub fn fixture_bytes(name: &str) -> Vec<u8> {
    let path = Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("tests/fixtures/nifti")
        .join(name);
    std::fs::read(&path).unwrap_or_else(|e| panic!("{}: {e}", path.display()))
}

fn patched(base: &[u8], at: usize, bytes: &[u8]) -> Vec<u8> {
    let mut b = base.to_vec();
    b[at..at + bytes.len()].copy_from_slice(bytes);
    b
}

/// Broken NIfTI-2 files (little-endian; offsets of the 540-byte header).
fn nifti2_cases() -> Vec<(String, Vec<u8>, String)> {
    let good = fixture_bytes("n2_i16_oblique_ext.nii");
    let vox_offset = i64::from_le_bytes(good[168..176].try_into().unwrap()) as usize;
    let dims = |d: [i64; 3]| -> Vec<u8> { d.iter().flat_map(|v| v.to_le_bytes()).collect() };
    let c =
        |name: &str, bytes: Vec<u8>, expect: &str| (name.to_string(), bytes, expect.to_string());
    vec![
        c(
            "n2_truncated_header.nii",
            good[..300].to_vec(),
            "NIfTI-2 header truncated: 300 of 540",
        ),
        c(
            "n2_eol_check.nii",
            patched(&good, 8, &[0x0d, 0x0a, 0x0a, 0x0a]),
            "text-mode transfer",
        ),
        c("n2_bad_magic.nii", patched(&good, 4, b"n+3\0"), "bad magic"),
        c(
            "n2_zero_dim.nii",
            patched(&good, 24, &dims([0, 4, 3])),
            "must be at least 1",
        ),
        c(
            "n2_negative_dim.nii",
            patched(&good, 24, &dims([5, -4, 3])),
            "must be at least 1",
        ),
        c(
            "n2_ndim_9.nii",
            patched(&good, 16, &9i64.to_le_bytes()),
            "dim[0] = 9",
        ),
        c(
            "n2_overflowing_dims.nii",
            patched(&good, 24, &dims([1 << 40, 1 << 40, 1 << 40])),
            "overflows",
        ),
        c(
            "n2_huge_dims.nii",
            patched(&good, 24, &dims([1 << 20, 1 << 20, 4])),
            "more than the limit",
        ),
        c(
            "n2_nan_spacing.nii",
            patched(&good, 112, &f64::NAN.to_le_bytes()),
            "must be finite",
        ),
        c(
            "n2_zero_spacing.nii",
            patched(&good, 120, &0f64.to_le_bytes()),
            "must be finite",
        ),
        c(
            "n2_vox_offset_small.nii",
            patched(&good, 168, &100i64.to_le_bytes()),
            "vox_offset 100",
        ),
        c(
            "n2_vox_offset_negative.nii",
            patched(&good, 168, &(-8i64).to_le_bytes()),
            "vox_offset -8",
        ),
        c(
            "n2_vox_offset_past_end.nii",
            patched(&good, 168, &(1i64 << 40).to_le_bytes()),
            "past the end",
        ),
        c(
            "n2_bitpix.nii",
            patched(&good, 14, &8i16.to_le_bytes()),
            "bitpix 8 does not match",
        ),
        c(
            "n2_complex.nii",
            patched(&good, 12, &1792i16.to_le_bytes()),
            "complex128",
        ),
        c(
            "n2_sform_nan.nii",
            patched(&good, 400, &f64::NAN.to_le_bytes()),
            "non-finite",
        ),
        c(
            "n2_truncated_data.nii",
            good[..vox_offset + 20].to_vec(),
            "expected 120 bytes of voxel data, found 20",
        ),
        c(
            "n2_truncated_data.nii.gz",
            gzip(&good[..vox_offset + 20]),
            "expected 120 bytes of voxel data, found 20",
        ),
    ]
}

/// Broken MGH files (big-endian; offsets of the 284-byte header).
fn mgh_cases() -> Vec<(String, Vec<u8>, String)> {
    let good = fixture_bytes("mgh_u8.mgh");
    let be = |v: i32| v.to_be_bytes();
    let c =
        |name: &str, bytes: Vec<u8>, expect: &str| (name.to_string(), bytes, expect.to_string());
    let dims = |d: [i32; 4]| -> Vec<u8> { d.iter().flat_map(|v| v.to_be_bytes()).collect() };
    vec![
        c("mgh_empty.mgh", vec![], "header truncated: 0 of 284"),
        c(
            "mgh_truncated_header.mgh",
            good[..50].to_vec(),
            "header truncated: 50 of 284",
        ),
        c("mgh_version.mgh", patched(&good, 0, &be(2)), "version 2"),
        c(
            "mgh_little_endian.mgh",
            patched(&good, 0, &1i32.to_le_bytes()),
            "version 16777216",
        ),
        c("mgh_zero_width.mgh", patched(&good, 4, &be(0)), "width = 0"),
        c(
            "mgh_negative_depth.mgh",
            patched(&good, 12, &be(-2)),
            "depth = -2",
        ),
        c("mgh_two_frames.mgh", patched(&good, 16, &be(2)), "2 frames"),
        c(
            "mgh_overflowing_dims.mgh",
            patched(&good, 4, &dims([i32::MAX, i32::MAX, i32::MAX, 1])),
            "overflows",
        ),
        c(
            "mgh_huge.mgh",
            patched(&good, 4, &dims([1024, 1024, 1024, 1])),
            "more than the limit",
        ),
        c("mgh_type.mgh", patched(&good, 20, &be(2)), "MGH type 2"),
        c(
            "mgh_nan_delta.mgh",
            patched(&good, 30, &f32::NAN.to_be_bytes()),
            "must be finite",
        ),
        c(
            "mgh_zero_delta.mgh",
            patched(&good, 38, &0f32.to_be_bytes()),
            "must be finite",
        ),
        c(
            "mgh_singular_mdc.mgh",
            patched(&good, 42, &[0u8; 36]),
            "singular",
        ),
        c(
            "mgh_inf_centre.mgh",
            patched(&good, 78, &f32::INFINITY.to_be_bytes()),
            "non-finite",
        ),
        c(
            "mgh_truncated_data.mgh",
            good[..284 + 10].to_vec(),
            "expected 24 bytes of voxel data, found 10",
        ),
        c(
            "mgh_truncated_data.mgz",
            gzip(&good[..284 + 10]),
            "expected 24 bytes of voxel data, found 10",
        ),
        c(
            "mgh_truncated_gzip.mgz",
            gzip(&good)[..40].to_vec(),
            "truncated",
        ),
    ]
}
