//! Malformed input: every file of the generated corpus must be refused with
//! an error naming the problem — never a panic, never a huge allocation.

mod common;

use std::panic::{catch_unwind, AssertUnwindSafe};
use std::time::{Duration, Instant};

use common::{bad_corpus, Reader, CORPUS_LIMIT_BYTES};
use volpaint::volume::{mgh, nifti, nrrd, raw};

/// Each case must fail this fast: no case should read or allocate more than
/// a few hundred bytes, so even a slow machine finishes in far less.
const MAX_CASE_TIME: Duration = Duration::from_secs(2);

#[test]
fn every_bad_file_is_refused_with_a_clear_message() {
    let dir = tempfile::tempdir().expect("temp dir");
    let cases = bad_corpus(dir.path());
    assert!(
        cases.len() > 80,
        "corpus unexpectedly small: {}",
        cases.len()
    );
    let mut failures = Vec::new();
    for case in &cases {
        let start = Instant::now();
        let result = catch_unwind(AssertUnwindSafe(|| match &case.reader {
            Reader::Nifti => nifti::read_with_limit(&case.path, CORPUS_LIMIT_BYTES).map(|_| ()),
            Reader::Mgh => mgh::read_with_limit(&case.path, CORPUS_LIMIT_BYTES).map(|_| ()),
            Reader::Nrrd => nrrd::read_with_limit(&case.path, CORPUS_LIMIT_BYTES).map(|_| ()),
            Reader::Raw(p) => raw::read_with_limit(&case.path, p, CORPUS_LIMIT_BYTES).map(|_| ()),
        }));
        let elapsed = start.elapsed();
        match result {
            Err(_) => failures.push(format!("{}: panicked", case.name)),
            Ok(Ok(())) => failures.push(format!("{}: was accepted", case.name)),
            Ok(Err(e)) => {
                let msg = e.to_string();
                if !msg.contains(&case.expect) {
                    failures.push(format!(
                        "{}: message {msg:?} does not contain {:?}",
                        case.name, case.expect
                    ));
                }
            }
        }
        if elapsed > MAX_CASE_TIME {
            failures.push(format!("{}: took {elapsed:?}", case.name));
        }
    }
    assert!(
        failures.is_empty(),
        "{} failures:\n{}",
        failures.len(),
        failures.join("\n")
    );
}

/// The default limit (not the corpus's 1 MiB) must also stop a header that
/// claims 2^45 voxels before any allocation.
#[test]
fn huge_header_fails_fast_under_the_default_limit() {
    let dir = tempfile::tempdir().expect("temp dir");
    let mut h = common::NiftiHeader::new([i16::MAX; 3], common::DT_FLOAT32, 32);
    h.vox_offset = 352.0;
    let path = common::put(
        dir.path(),
        "huge.nii.gz",
        &common::gzip(&h.file(&[0; 64], false)),
    );
    let start = Instant::now();
    let err = nifti::read_with_limit(&path, volpaint::volume::DEFAULT_MAX_BYTES)
        .expect_err("a 2^45-voxel header must be refused");
    assert!(err.to_string().contains("more than the limit"), "{err}");
    assert!(start.elapsed() < MAX_CASE_TIME);
}

/// A gzip file that claims a payload just under the limit but holds almost
/// nothing must not allocate the claimed size up front: it fails as truncated.
#[test]
fn small_gzip_claiming_large_payload_is_truncated_not_allocated() {
    let dir = tempfile::tempdir().expect("temp dir");
    // 1024^3 u8 = 1 GiB claimed; limit 2 GiB so the size check passes.
    let h = common::NiftiHeader::new([1024, 1024, 1024], common::DT_UINT8, 8);
    let path = common::put(
        dir.path(),
        "liar.nii.gz",
        &common::gzip(&h.file(&[7; 100], false)),
    );
    let err = nifti::read_with_limit(&path, 2 << 30).expect_err("must be truncated");
    assert!(err.to_string().contains("found 100"), "{err}");
}

/// Random corruption of valid files (bytes flipped in the header region,
/// random truncation, plain and gzip): the readers may accept or refuse,
/// but must never panic. Seeded, so a failure reproduces.
#[test]
fn random_corruption_never_panics() {
    use rand::{Rng, SeedableRng};
    let dir = tempfile::tempdir().expect("temp dir");
    let mut h = common::NiftiHeader::new([4, 3, 2], common::DT_INT16, 16);
    h.qform_code = 1;
    h.sform_code = 1;
    h.quatern = [0.1, 0.2, 0.3];
    h.srow = [
        [1.0, 0.0, 0.0, 5.0],
        [0.0, 1.0, 0.0, 6.0],
        [0.0, 0.0, 1.0, 7.0],
    ];
    let nii = h.file(
        &common::i16_bytes(&(0..24).collect::<Vec<_>>(), false),
        false,
    );
    let nrrd = [
        b"NRRD0004\ntype: short\ndimension: 3\nsizes: 4 3 2\nspace: LPS\n\
          space directions: (1,0,0) (0,1,0) (0,0,1)\nspace origin: (1,2,3)\n\
          endian: little\nencoding: raw\n\n"
            .to_vec(),
        vec![1u8; 48],
    ]
    .concat();
    let nii2 = common::fixture_bytes("n2_i16_oblique_ext.nii");
    let mgh_file = common::fixture_bytes("mgh_u8.mgh");
    // (base, name, bytes of header that mutations hit)
    let bases: [(&Vec<u8>, &str, usize); 4] = [
        (&nii, "m.nii", 360),
        (&nrrd, "m.nrrd", 360),
        (&nii2, "m2.nii", 560),
        (&mgh_file, "m.mgh", 290),
    ];
    let mut rng = rand_pcg::Pcg64::seed_from_u64(0x5eed);
    let mut outcomes = [[0usize; 2]; 4]; // per base: [accepted, refused]
    for i in 0..4000 {
        let (base, name, reach) = bases[i % 4];
        let mut bytes = base.clone();
        for _ in 0..rng.random_range(1..=4) {
            let at = rng.random_range(0..bytes.len().min(reach));
            bytes[at] = rng.random();
        }
        if rng.random_bool(0.2) {
            bytes.truncate(rng.random_range(0..bytes.len()));
        }
        let gz = name != "m.nrrd" && rng.random_bool(0.3);
        if gz {
            bytes = common::gzip(&bytes);
        }
        let path = common::put(dir.path(), name, &bytes);
        let result = catch_unwind(AssertUnwindSafe(|| match name {
            "m.nrrd" => nrrd::read_with_limit(&path, CORPUS_LIMIT_BYTES).is_ok(),
            "m.mgh" => mgh::read_with_limit(&path, CORPUS_LIMIT_BYTES).is_ok(),
            _ => nifti::read_with_limit(&path, CORPUS_LIMIT_BYTES).is_ok(),
        }));
        match result {
            Ok(ok) => outcomes[i % 4][usize::from(!ok)] += 1,
            Err(_) => panic!("case {i} ({name}, gzip {gz}) panicked; bytes: {bytes:?}"),
        }
    }
    // Both outcomes must occur for every format, or the mutations are not
    // exercising that reader.
    assert!(
        outcomes.iter().all(|o| o[0] > 0 && o[1] > 0),
        "{outcomes:?}"
    );
}
