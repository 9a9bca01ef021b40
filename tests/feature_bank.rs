//! The multi-scale feature bank: filter responses against analytic values
//! and a direct 3-D convolution, bricks against the whole volume (bit for
//! bit), parsing, the model file, and learners trained on the bank.

use rand::{Rng, SeedableRng};
use rand_pcg::Pcg64Mcg;
use volpaint::features::filters::Kernel;
use volpaint::features::{
    BankGroup, BankPlanes, BankSpec, BrickPlacement, FeatureChoice, FeatureError, FeatureSpec,
    Inputs, RowExtractor, DEFAULT_SCALES_MM,
};
use volpaint::paint::phantom_strokes;
use volpaint::volume::{axis_aligned_affine, Volume, VoxelData};

fn f32_volume(dims: [usize; 3], spacing: [f32; 3], f: impl Fn(f32, f32, f32) -> f32) -> Volume {
    let mut data = Vec::with_capacity(dims.iter().product());
    for z in 0..dims[2] {
        for y in 0..dims[1] {
            for x in 0..dims[0] {
                data.push(f(x as f32, y as f32, z as f32));
            }
        }
    }
    Volume::new(
        dims,
        spacing,
        axis_aligned_affine(spacing),
        1,
        VoxelData::F32(data),
    )
    .unwrap()
}

fn random_volume(dims: [usize; 3], spacing: [f32; 3], seed: u64) -> Volume {
    let mut r = Pcg64Mcg::seed_from_u64(seed);
    let n = dims.iter().product();
    let data = VoxelData::U8((0..n).map(|_| r.random()).collect());
    Volume::new(dims, spacing, axis_aligned_affine(spacing), 1, data).unwrap()
}

/// Raw (un-normalised) responses of `groups` at `scales` on `vol` with the
/// identity channel normalisation, so analytic values can be checked.
fn raw_responses(vol: &Volume, groups: &[BankGroup], scales: &[f32]) -> Vec<Vec<f32>> {
    let bank = BankSpec::new(groups, scales).unwrap();
    let VoxelData::F32(v) = vol.data() else {
        panic!("f32 volume")
    };
    bank.compute_raw(&[v], vol.dims(), vol.spacing_mm(), vol.dims())
}

fn at(dims: [usize; 3], [x, y, z]: [usize; 3]) -> usize {
    (z * dims[1] + y) * dims[0] + x
}

#[test]
fn responses_match_analytic_values_with_anisotropic_spacing() {
    // v = 2 x_mm + 0.5 y_mm - z_mm + 0.1 (x_mm² + 2 y_mm² + 3 z_mm²) / 2 on a
    // 0.5 × 1 × 2 mm grid; interior voxels (≥ 4σ from the faces) see no
    // border, so Gaussian derivatives are exact up to the kernels' sampling.
    let spacing = [0.5f32, 1.0, 2.0];
    let dims = [64, 40, 24];
    let c = [32.0f32, 20.0, 12.0];
    let q = [0.1f32, 0.2, 0.3];
    let vol = f32_volume(dims, spacing, |x, y, z| {
        let (x, y, z) = (
            (x - c[0]) * spacing[0],
            (y - c[1]) * spacing[1],
            (z - c[2]) * spacing[2],
        );
        2.0 * x + 0.5 * y - z + 0.5 * (q[0] * x * x + q[1] * y * y + q[2] * z * z)
    });
    let s = 1.6f32;
    let groups = [
        BankGroup::Smooth,
        BankGroup::GradientMagnitude,
        BankGroup::Laplacian,
        BankGroup::Hessian,
    ];
    let r = raw_responses(&vol, &groups, &[s]);
    assert_eq!(r.len(), 6);
    let i = at(dims, [32, 20, 12]);
    // G ∗ v at the centre: v(0) + Σ q_a σ² / 2 (a quadratic's smoothing).
    let smooth = 0.5 * (q[0] + q[1] + q[2]) * s * s;
    assert!(
        (r[0][i] - smooth).abs() < 2e-3,
        "smooth {} vs {smooth}",
        r[0][i]
    );
    // σ‖∇v‖ at the centre: σ‖(2, 0.5, -1)‖.
    let grad = s * (4.0f32 + 0.25 + 1.0).sqrt();
    assert!(
        (r[1][i] - grad).abs() < 1e-3 * grad,
        "gradmag {} vs {grad}",
        r[1][i]
    );
    // σ² Δv = σ² Σ q.
    let lap = s * s * (q[0] + q[1] + q[2]);
    assert!((r[2][i] - lap).abs() < 1e-3, "LoG {} vs {lap}", r[2][i]);
    // Hessian eigenvalues σ² q, descending.
    for (k, want) in [q[2], q[1], q[0]].iter().enumerate() {
        let want = s * s * want;
        assert!(
            (r[3 + k][i] - want).abs() < 1e-3,
            "hess{} {} vs {want}",
            k + 1,
            r[3 + k][i]
        );
    }
}

#[test]
fn separable_filtering_equals_a_direct_convolution() {
    let dims = [13, 11, 9];
    let spacing = [0.8f32, 1.0, 1.7];
    let vol = random_volume(dims, spacing, 7);
    let VoxelData::U8(v) = vol.data() else {
        unreachable!()
    };
    let v: Vec<f32> = v.iter().map(|&x| f32::from(x) / 255.0).collect();
    let sigma = 1.3f64;
    for orders in [[0, 0, 0], [1, 0, 0], [0, 2, 0], [1, 0, 1], [0, 0, 2]] {
        let k: Vec<Vec<f32>> = (0..3)
            .map(|a| Kernel::gaussian(orders[a], sigma / f64::from(spacing[a]), dims[a]).taps())
            .collect();
        let sep = volpaint::features::filters::separable(
            &v,
            dims,
            [0, 1, 2]
                .map(|a| Kernel::gaussian(orders[a], sigma / f64::from(spacing[a]), dims[a]))
                .each_ref()
                .map(Some),
        );
        let mut worst = 0.0f64;
        for z in 0..dims[2] {
            for y in 0..dims[1] {
                for x in 0..dims[0] {
                    let mut acc = 0.0f64;
                    let r = [0, 1, 2].map(|a| (k[a].len() / 2) as isize);
                    for (kz, wz) in k[2].iter().enumerate() {
                        let zz = (z as isize + kz as isize - r[2]).clamp(0, dims[2] as isize - 1);
                        for (ky, wy) in k[1].iter().enumerate() {
                            let yy =
                                (y as isize + ky as isize - r[1]).clamp(0, dims[1] as isize - 1);
                            for (kx, wx) in k[0].iter().enumerate() {
                                let xx = (x as isize + kx as isize - r[0])
                                    .clamp(0, dims[0] as isize - 1);
                                let j = at(dims, [xx as usize, yy as usize, zz as usize]);
                                acc += f64::from(*wz)
                                    * f64::from(*wy)
                                    * f64::from(*wx)
                                    * f64::from(v[j]);
                            }
                        }
                    }
                    worst = worst.max((acc - f64::from(sep[at(dims, [x, y, z])])).abs());
                }
            }
        }
        // f32 sums of ≤ 2·10+1 taps per pass on values ≤ 1: a few ulps.
        assert!(
            worst < 1e-5,
            "orders {orders:?}: max |separable - direct| = {worst:e}"
        );
    }
}

/// The bank's x pass is fused with the products (gradient magnitude,
/// Laplacian, Hessian eigenvalues, row by row): the same bits as filtering
/// each derivative as a whole plane with `filters::separable` and combining
/// the planes with the module's formulas.
#[test]
fn fused_products_equal_plane_by_plane_filtering_bit_for_bit() {
    use volpaint::features::eigen::eigenvalues_sym3_f32;
    let dims = [29, 13, 7];
    let spacing = [0.7f32, 1.0, 1.9];
    let vol = random_volume(dims, spacing, 11);
    let VoxelData::U8(v) = vol.data() else {
        unreachable!()
    };
    let v: Vec<f32> = v.iter().map(|&x| f32::from(x) / 255.0).collect();
    let n = v.len();
    let scales = [0.8f32, 2.5];
    let groups = [
        BankGroup::Smooth,
        BankGroup::GradientMagnitude,
        BankGroup::Laplacian,
        BankGroup::Hessian,
    ];
    let fused = BankSpec::new(&groups, &scales)
        .unwrap()
        .compute_raw(&[&v], dims, spacing, dims);
    let mut expected: Vec<Vec<Vec<f32>>> = vec![Vec::new(); groups.len()];
    for &s in &scales {
        let sv = |a: usize| f64::from(s) / f64::from(spacing[a]);
        let d = |o: [u8; 3]| {
            let k = [0, 1, 2].map(|a| Kernel::gaussian(o[a], sv(a), dims[a]));
            volpaint::features::filters::separable(&v, dims, k.each_ref().map(Some))
        };
        let k = [0, 1, 2].map(|a| sv(a) as f32);
        expected[0].push(d([0, 0, 0]));
        let g = [d([1, 0, 0]), d([0, 1, 0]), d([0, 0, 1])];
        expected[1].push(
            (0..n)
                .map(|j| {
                    let (x, y, z) = (k[0] * g[0][j], k[1] * g[1][j], k[2] * g[2][j]);
                    ((x * x + y * y) + z * z).sqrt()
                })
                .collect(),
        );
        let h = [
            d([2, 0, 0]),
            d([0, 2, 0]),
            d([0, 0, 2]),
            d([1, 1, 0]),
            d([1, 0, 1]),
            d([0, 1, 1]),
        ];
        let kk = k.map(|x| x * x);
        expected[2].push(
            (0..n)
                .map(|j| (kk[0] * h[0][j] + kk[1] * h[1][j]) + kk[2] * h[2][j])
                .collect(),
        );
        let fac = [kk[0], kk[1], kk[2], k[0] * k[1], k[0] * k[2], k[1] * k[2]];
        let mut e = vec![vec![0.0f32; n]; 3];
        let [e0, e1, e2] = &mut e[..] else {
            unreachable!()
        };
        eigenvalues_sym3_f32(std::array::from_fn(|c| h[c].as_slice()), fac, [e0, e1, e2]);
        expected[3].extend(e);
    }
    let expected: Vec<Vec<f32>> = expected.into_iter().flatten().collect();
    assert_eq!(fused.len(), expected.len());
    for (f, (a, b)) in fused.iter().zip(&expected).enumerate() {
        let differ = a
            .iter()
            .zip(b)
            .filter(|(x, y)| x.to_bits() != y.to_bits())
            .count();
        assert_eq!(differ, 0, "feature {f}: {differ} voxels differ");
    }
}

fn bank_spec(vol: &Volume, groups: &[BankGroup], scales: &[f32], inputs: Inputs) -> FeatureSpec {
    let bank = BankSpec::new(groups, scales).unwrap();
    FeatureSpec::for_volume_with_bank(vol, inputs, Some(bank))
        .unwrap()
        .0
}

fn all_rows(ex: &mut RowExtractor, nf: usize, nx: usize) -> Vec<f32> {
    let rows = ex.rows();
    let mut out = vec![0.0f32; nf * nx * rows];
    ex.extract_rows_soa(0, rows, &mut out);
    out
}

#[test]
fn bricks_with_their_halo_equal_the_whole_volume_bit_for_bit() {
    let dims = [30, 26, 22];
    let spacing = [0.9f32, 1.1, 2.0];
    let vol = random_volume(dims, spacing, 3);
    let spec = bank_spec(
        &vol,
        &BankGroup::ALL,
        &[0.7, 2.5],
        Inputs {
            value: true,
            gradient: true,
            neighbors: true,
            position: Some(volpaint::features::PositionMode::Grid),
        },
    );
    let nf = spec.len();
    let whole_planes = BankPlanes::for_volume(&spec, &vol).unwrap();
    let mut whole = RowExtractor::with_bank(&spec, &vol, Some(whole_planes)).unwrap();
    let whole_rows = all_rows(&mut whole, nf, dims[0]);
    let halo = spec
        .bank
        .as_ref()
        .unwrap()
        .halo_voxels(spacing, dims)
        .map(|h| h.max(1));
    let VoxelData::U8(src) = vol.data() else {
        unreachable!()
    };
    // An interior window and one touching the volume's corner.
    for (w0, wdims) in [([9, 8, 10], [7, 5, 4]), ([0, 0, 0], [5, 6, 3])] {
        let b0 = [0, 1, 2].map(|a| w0[a] - halo[a].min(w0[a]));
        let b1 = [0, 1, 2].map(|a| (w0[a] + wdims[a] + halo[a]).min(dims[a]));
        let bdims = [0, 1, 2].map(|a| b1[a] - b0[a]);
        let mut brick = Vec::new();
        for z in b0[2]..b1[2] {
            for y in b0[1]..b1[1] {
                for x in b0[0]..b1[0] {
                    brick.push(src[at(dims, [x, y, z])]);
                }
            }
        }
        let data = VoxelData::U8(brick);
        let placement = BrickPlacement {
            volume_dims: dims,
            spacing_mm: spacing,
            world_from_voxel: vol.world_from_voxel(),
            origin: b0,
            dims: bdims,
        };
        let mut ex = RowExtractor::for_brick(&spec, &data, &placement).unwrap();
        let rows = all_rows(&mut ex, nf, bdims[0]);
        let n_brick: usize = bdims.iter().product();
        let n_whole: usize = dims.iter().product();
        for z in 0..wdims[2] {
            for y in 0..wdims[1] {
                for x in 0..wdims[0] {
                    let g = [w0[0] + x, w0[1] + y, w0[2] + z];
                    let l = [0, 1, 2].map(|a| g[a] - b0[a]);
                    for f in 0..nf {
                        let a = rows[f * n_brick + at(bdims, l)];
                        let b = whole_rows[f * n_whole + at(dims, g)];
                        assert_eq!(
                            a.to_bits(),
                            b.to_bits(),
                            "feature {} at {g:?}: brick {a} whole {b}",
                            spec.names()[f]
                        );
                    }
                }
            }
        }
    }
}

#[test]
fn extraction_paths_agree_and_the_layout_is_named() {
    let vol = random_volume([12, 10, 8], [1.0; 3], 11);
    let spec = bank_spec(
        &vol,
        &[BankGroup::Smooth, BankGroup::Dog],
        &[1.0, 2.0],
        Inputs::parse("value,position", 1).unwrap(),
    );
    let names = spec.names();
    assert_eq!(
        names,
        ["value", "smooth@1", "smooth@2", "dog@1", "dog@2", "pos-x", "pos-y", "pos-z"]
    );
    let mut ex = RowExtractor::new(&spec, &vol).unwrap();
    let rows = all_rows(&mut ex, spec.len(), 12);
    let n = vol.voxel_count();
    let idx = [0usize, 5, 123, n - 1];
    let samples = spec.extract_samples(&vol, &idx).unwrap();
    let mut one = vec![0.0; spec.len()];
    for (k, &i) in idx.iter().enumerate() {
        let (x, y, z) = (i % 12, (i / 12) % 10, i / 120);
        spec.extract_voxel(&vol, x, y, z, &mut one);
        for f in 0..spec.len() {
            assert_eq!(
                rows[f * n + i].to_bits(),
                samples[k * spec.len() + f].to_bits()
            );
            assert_eq!(one[f].to_bits(), samples[k * spec.len() + f].to_bits());
        }
    }
    // Normalised bank features lie in the clamp range.
    assert!(rows
        .iter()
        .all(|v| v.is_finite() && (-0.5..=1.5).contains(v)));
}

#[test]
fn feature_choices_parse_and_bad_ones_name_the_valid_ones() {
    let c = FeatureChoice::parse("bank", None, 1).unwrap();
    assert!(c.inputs.value && !c.inputs.gradient && c.inputs.position.is_none());
    let bank = c.bank.unwrap();
    assert_eq!(bank.scales_mm, DEFAULT_SCALES_MM.to_vec());
    assert_eq!(bank.len(1), 30);
    let c = FeatureChoice::parse("bank,position", Some("2,0.5"), 1).unwrap();
    assert!(c.inputs.position.is_some());
    assert_eq!(c.bank.unwrap().scales_mm, vec![0.5, 2.0]);
    let c = FeatureChoice::parse("hessian,st,value", None, 3).unwrap();
    assert_eq!(
        c.bank.unwrap().groups,
        vec![BankGroup::Hessian, BankGroup::StructureTensor]
    );
    let c = FeatureChoice::parse("all", None, 1).unwrap();
    assert!(c.bank.is_none());

    let e = FeatureChoice::parse("bank,sobel", None, 1).unwrap_err();
    assert!(matches!(e, FeatureError::UnknownFeature(ref s) if s == "sobel"));
    let text = e.to_string();
    for name in ["value", "structure-tensor", "dog", "bank"] {
        assert!(text.contains(name), "{text}");
    }
    for bad in ["0", "-1", "nan", "1,x", "", "1e9"] {
        let e = FeatureChoice::parse("bank", Some(bad), 1).unwrap_err();
        assert!(e.to_string().contains("--scales"), "{bad}: {e}");
    }
    assert!(FeatureChoice::parse("value", Some("1"), 1).is_err());
}

#[test]
fn rgb_bank_uses_luminance_and_per_channel_smoothing() {
    let mut r = Pcg64Mcg::seed_from_u64(5);
    let dims = [10, 9, 8];
    let n: usize = dims.iter().product();
    let data = VoxelData::U8((0..3 * n).map(|_| r.random()).collect());
    let vol = Volume::new(dims, [1.0; 3], axis_aligned_affine([1.0; 3]), 3, data).unwrap();
    let spec = bank_spec(
        &vol,
        &[BankGroup::Smooth, BankGroup::Laplacian],
        &[1.0],
        Inputs::parse("value", 3).unwrap(),
    );
    assert_eq!(
        spec.names(),
        [
            "r",
            "g",
            "b",
            "smooth.r@1",
            "smooth.g@1",
            "smooth.b@1",
            "log@1"
        ]
    );
    let mut ex = RowExtractor::new(&spec, &vol).unwrap();
    let rows = all_rows(&mut ex, spec.len(), dims[0]);
    assert!(rows.iter().all(|v| v.is_finite()));
}

#[test]
fn model_files_record_the_bank_and_version_one_files_still_load() {
    use volpaint::classify::apply::classify_volume;
    use volpaint::classify::model::{ModelFile, VERSION};
    let vol = random_volume([16, 16, 16], [1.0; 3], 2);
    let spec = bank_spec(
        &vol,
        &[BankGroup::Smooth, BankGroup::Hessian],
        &[1.0, 3.0],
        Inputs::parse("value", 1).unwrap(),
    );
    let json = serde_json::to_string(&spec).unwrap();
    let back: FeatureSpec = serde_json::from_str(&json).unwrap();
    assert_eq!(back, spec);
    // A spec without a bank writes no bank field (version-1 readers'
    // layout).
    let v1 = FeatureSpec::for_volume(&vol, Inputs::all(1)).unwrap();
    assert!(serde_json::to_value(&v1).unwrap().get("bank").is_none());

    // A model file of format version 1 (written by the previous release,
    // on the 24³ phantom) loads, and classifies exactly as the same model
    // saved again in the current version.
    let fixture =
        std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures/model_v1.json");
    let old = ModelFile::load(&fixture).unwrap();
    assert_eq!(old.version, 1);
    assert!(old.features.bank.is_none());
    let dir = tempfile::tempdir().unwrap();
    let resaved = dir.path().join("m.json");
    let mut again = old.clone();
    again.version = VERSION;
    again.save(&resaved).unwrap();
    let new = ModelFile::load(&resaved).unwrap();
    assert_eq!(new.version, VERSION);
    let ph = volpaint::volume::phantom::generate(&volpaint::volume::phantom::PhantomParams {
        size: 24,
        ..Default::default()
    })
    .unwrap();
    let a = classify_volume(
        old.materials[0].classifier.as_classifier(),
        &old.features,
        &ph.volume,
        false,
    )
    .unwrap();
    let b = classify_volume(
        new.materials[0].classifier.as_classifier(),
        &new.features,
        &ph.volume,
        false,
    )
    .unwrap();
    assert!(a.iter().zip(&b).all(|(x, y)| x.to_bits() == y.to_bits()));
    assert!(a.iter().any(|&c| c > 0.5) && a.iter().any(|&c| c < 0.5));
}

/// A `bank,position` model saved by the release before the position weight
/// (format version 2, trained by `volpaint train --features bank,position
/// --scales 1,2` on the 24³ phantom) loads with weight 1 and classifies the
/// phantom exactly as that release did (its certainty, f32, is the fixture
/// beside it). A spec fitted now weighs position by `position_weight_for`.
#[test]
fn version_two_bank_models_classify_as_before_and_new_ones_weigh_position() {
    use volpaint::classify::apply::classify_volume;
    use volpaint::classify::model::ModelFile;
    use volpaint::features::position_weight_for;
    let fixtures = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures");
    let old = ModelFile::load(&fixtures.join("model_v2_bank_position.json")).unwrap();
    assert_eq!(old.version, 2);
    assert_eq!(old.features.position_weight, 1.0);
    assert!(old.features.bank.is_some() && old.features.inputs.position.is_some());
    let ph = volpaint::volume::phantom::generate(&volpaint::volume::phantom::PhantomParams {
        size: 24,
        ..Default::default()
    })
    .unwrap();
    let now = classify_volume(
        old.materials[0].classifier.as_classifier(),
        &old.features,
        &ph.volume,
        false,
    )
    .unwrap();
    let then: Volume =
        volpaint::volume::nifti::read(&fixtures.join("certainty_v2_bank_position.nii.gz")).unwrap();
    assert_eq!(then.voxel_count(), now.len());
    let differ = (0..now.len())
        .filter(|&i| then.data().get_f32(i).to_bits() != now[i].to_bits())
        .count();
    assert_eq!(
        differ, 0,
        "{differ} voxels differ from the version-2 release"
    );

    // Refitted now: the same inputs get the weight, and it reaches the
    // position features (and nothing else).
    let fitted = FeatureSpec::for_volume_with_fitted_bank(
        &ph.volume,
        old.features.inputs,
        old.features.bank.clone().unwrap(),
    )
    .unwrap();
    let w = position_weight_for(fitted.len() - 3, 1);
    assert_eq!(fitted.position_weight, w);
    assert!(w > 1.2, "13 other inputs: sqrt(13 / 8) = {w}");
    let (mut a, mut b) = (vec![0.0; fitted.len()], vec![0.0; fitted.len()]);
    old.features.extract_voxel(&ph.volume, 20, 3, 17, &mut a);
    fitted.extract_voxel(&ph.volume, 20, 3, 17, &mut b);
    let n = fitted.len();
    assert_eq!(a[..n - 3], b[..n - 3]);
    for k in n - 3..n {
        assert!(
            (b[k] - w * a[k]).abs() <= 1e-6 * w,
            "pos {k}: {} vs {w} × {}",
            b[k],
            a[k]
        );
    }
    // Written as version 3 with the weight; read back the same.
    let mut again = old.clone();
    again.features = fitted.clone();
    let back = ModelFile::from_json(&again.to_json(), "m.json").unwrap();
    assert_eq!(back.features.position_weight, w);
    // The paper's inputs keep weight 1, and write no weight field.
    let paper = FeatureSpec::for_volume(&ph.volume, Inputs::all(1)).unwrap();
    assert_eq!(paper.position_weight, 1.0);
    assert!(serde_json::to_value(&paper)
        .unwrap()
        .get("position_weight")
        .is_none());
    // An edited file with a bad weight is refused with the reason.
    let mut bad = serde_json::to_value(&again).unwrap();
    bad["features"]["position_weight"] = serde_json::json!(-2.0);
    let e = ModelFile::from_json(&bad.to_string(), "m.json")
        .unwrap_err()
        .to_string();
    assert!(e.contains("position weight"), "{e}");
}

/// A bank model through the command line: in memory, and out-of-core in
/// bricks whose halo is the bank's reach (chunks of 64³ on a 96³ volume, so
/// every brick's halo crosses chunk borders): the same certainty, bit for bit.
#[test]
fn bricked_classification_with_a_bank_equals_the_whole_volume() {
    let bin = env!("CARGO_BIN_EXE_volpaint");
    let dir = tempfile::tempdir().unwrap();
    let run = |args: &[&str]| -> String {
        let out = std::process::Command::new(bin).args(args).output().unwrap();
        let text = format!(
            "{}{}",
            String::from_utf8_lossy(&out.stdout),
            String::from_utf8_lossy(&out.stderr)
        );
        assert!(out.status.success(), "volpaint {args:?}: {text}");
        text
    };
    let p = |name: &str| dir.path().join(name).to_str().unwrap().to_string();
    run(&["phantom", "--size", "96", "--out", &p("")]);
    let text = run(&[
        "train",
        "--volume",
        &p("phantom.nii.gz"),
        "--labels",
        &p("labels.nii.gz"),
        "--features",
        "value,smooth,hessian",
        "--scales",
        "1,3",
        "--out",
        &p("m.json"),
    ]);
    assert!(text.contains("inputs: 9 (value, smooth@1"), "{text}");
    run(&[
        "classify",
        "--model",
        &p("m.json"),
        "--volume",
        &p("phantom.nii.gz"),
        "--out",
        &p("whole.nii"),
        "--device",
        "auto",
    ]);
    let text = run(&[
        "classify",
        "--model",
        &p("m.json"),
        "--volume",
        &p("phantom.nii.gz"),
        "--out",
        &p("bricked.nii"),
        "--memory-limit",
        "256M",
    ]);
    assert!(text.contains("brick(s)"), "{text}");
    let read = |name: &str| {
        volpaint::volume::nifti::read_f32_channels(std::path::Path::new(&p(name)))
            .unwrap()
            .1
    };
    let (a, b) = (read("whole.nii"), read("bricked.nii"));
    assert_eq!(a.len(), 2, "brain and lesion");
    for (a, b) in a.iter().zip(&b) {
        assert_eq!(a.len(), 96 * 96 * 96);
        let differ = a
            .iter()
            .zip(b)
            .filter(|(x, y)| x.to_bits() != y.to_bits())
            .count();
        assert_eq!(
            differ, 0,
            "{differ} voxels differ between bricked and whole"
        );
    }
    // --device gpu filters the bank on the GPU (lavapipe) and agrees with
    // the CPU within the GPU tolerance: R16 certainty (1/65535) and RGBA16
    // UNORM features (≤ 1.5e-5, tests/gpu_bank.rs) through the learners.
    let out = std::process::Command::new(bin)
        .args([
            "classify",
            "--model",
            &p("m.json"),
            "--volume",
            &p("phantom.nii.gz"),
        ])
        .args(["--out", &p("gpu.nii"), "--device", "gpu"])
        .output()
        .unwrap();
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(out.status.success() && err.contains("device: gpu"), "{err}");
    for (g, c) in read("gpu.nii").iter().zip(&a) {
        let diff = g
            .iter()
            .zip(c)
            .map(|(x, y)| (x - y).abs())
            .fold(0.0f32, f32::max);
        assert!(diff <= 1e-3, "GPU vs CPU certainty {diff}");
    }
}

/// `prune` over the bank's groups and scales: the suggestion stays within
/// the tolerance on held-out paint and keeps the scene; every step says why.
#[test]
fn bank_pruning_keeps_accuracy_and_the_scene() {
    use volpaint::classify::prune::PruneOptions;
    use volpaint::classify::prune_bank::suggest_bank;
    use volpaint::classify::svm::SvmParams;
    use volpaint::classify::train::LearnerChoice;
    use volpaint::paint::PaintSession;
    let ph = volpaint::volume::phantom::generate(&volpaint::volume::phantom::PhantomParams {
        size: 48,
        ..Default::default()
    })
    .unwrap();
    let mut paint = PaintSession::for_volume(&ph.volume);
    for s in &phantom_strokes(&ph) {
        paint.apply(s).unwrap();
    }
    let choice = FeatureChoice::parse("value,smooth,laplacian,hessian", Some("1,2,4"), 1).unwrap();
    let options = PruneOptions::default();
    let s = suggest_bank(
        &ph.volume,
        &paint.into_labels(),
        1,
        choice.inputs,
        choice.bank.unwrap(),
        &LearnerChoice::Svm(SvmParams::default()),
        &options,
    )
    .unwrap();
    println!("{}", s.summary());
    assert_eq!(s.full_features, 1 + 3 * 5);
    assert!(s.features <= s.full_features && !s.groups.is_empty() && !s.scales_mm.is_empty());
    assert!(s.accuracy >= s.full_accuracy - options.tolerance);
    assert!(!s.steps.is_empty());
    for step in &s.steps {
        let keeps = step.accuracy >= s.full_accuracy - options.tolerance
            && step.agreement >= 1.0 - options.agreement_tolerance;
        assert_eq!(step.accepted, keeps, "{step:?}");
    }
    // The last accepted step is the suggestion.
    if let Some(last) = s.steps.iter().rev().find(|st| st.accepted) {
        assert_eq!(last.features, s.features);
    }
}
