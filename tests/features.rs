//! Feature extraction: the SoA path against the scalar reference, the
//! gradient, neighbour order, normalisation, extremes, RGB, input subsets,
//! serde, and the whole-volume timing.

use std::time::Instant;

use glam::{DMat4, DQuat, DVec3};
use rand::{Rng, SeedableRng};
use rand_pcg::Pcg64Mcg;
use volpaint::features::{
    FeatureError, FeatureSpec, Inputs, NormalisedVolume, PositionMode, RowExtractor,
    DEFAULT_CHUNK_ROWS, NORM_MAX, NORM_MIN,
};
use volpaint::volume::{axis_aligned_affine, Volume, VoxelData};

fn rng(seed: u64) -> Pcg64Mcg {
    Pcg64Mcg::seed_from_u64(seed)
}

/// A random scalar volume of the given type (0 = f32, 1 = u8, 2 = i16, 3 = u16).
fn random_volume(dims: [usize; 3], spacing: [f32; 3], kind: u8, seed: u64) -> Volume {
    let mut r = rng(seed);
    let n = dims.iter().product();
    let data = match kind {
        0 => VoxelData::F32((0..n).map(|_| r.random_range(-3.0f32..7.0)).collect()),
        1 => VoxelData::U8((0..n).map(|_| r.random()).collect()),
        2 => VoxelData::I16((0..n).map(|_| r.random_range(-1024..3072)).collect()),
        _ => VoxelData::U16((0..n).map(|_| r.random()).collect()),
    };
    Volume::new(dims, spacing, axis_aligned_affine(spacing), 1, data).unwrap()
}

fn random_rgb(dims: [usize; 3], seed: u64) -> Volume {
    let mut r = rng(seed);
    let n: usize = dims.iter().product();
    let data = VoxelData::U8((0..3 * n).map(|_| r.random()).collect());
    Volume::new(dims, [1.0; 3], axis_aligned_affine([1.0; 3]), 3, data).unwrap()
}

/// Every non-empty combination of inputs for scalar (gradient allowed) or RGB data.
fn input_subsets(channels: usize) -> Vec<Inputs> {
    let mut all = Vec::new();
    for bits in 1u8..32 {
        let position = match bits >> 3 {
            0 => None,
            1 => Some(PositionMode::Grid),
            2 => Some(PositionMode::WorldMm),
            _ => continue,
        };
        let inputs = Inputs {
            value: bits & 1 != 0,
            gradient: bits & 2 != 0,
            neighbors: bits & 4 != 0,
            position,
        };
        if (channels == 3 && inputs.gradient) || inputs.is_empty() {
            continue;
        }
        all.push(inputs);
    }
    all
}

fn voxel(vol: &Volume, i: usize) -> (usize, usize, usize) {
    let [nx, ny, _] = vol.dims();
    (i % nx, (i / nx) % ny, i / (nx * ny))
}

/// SoA rows (in chunks of varying size, from the normalised copy and on the
/// fly) vs the scalar reference, bit for bit; whole-volume `par_apply` too.
fn assert_soa_matches_reference(vol: &Volume, spec: &FeatureSpec) {
    let nv = NormalisedVolume::new(spec, vol).unwrap();
    let mut on_the_fly = RowExtractor::new(spec, vol).unwrap();
    let nf = spec.len();
    let [nx, ny, nz] = vol.dims();
    let mut reference = vec![0.0f32; nf];
    let mut from_nv = vec![0.0f32; nf];
    for chunk_rows in [1, 3, ny * nz] {
        let mut first = 0;
        while first < nv.rows() {
            let rows = chunk_rows.min(nv.rows() - first);
            let n = rows * nx;
            let mut out = vec![f32::NAN; nf * n];
            nv.extract_rows_soa(first, rows, &mut out);
            let mut out2 = vec![f32::NAN; nf * n];
            on_the_fly.extract_rows_soa(first, rows, &mut out2);
            assert_eq!(
                out.iter().map(|v| v.to_bits()).collect::<Vec<_>>(),
                out2.iter().map(|v| v.to_bits()).collect::<Vec<_>>(),
                "on-the-fly rows differ"
            );
            for i in 0..n {
                let (x, y, z) = voxel(vol, first * nx + i);
                spec.extract_voxel(vol, x, y, z, &mut reference);
                nv.extract_voxel(x, y, z, &mut from_nv);
                for f in 0..nf {
                    let soa = out[f * n + i];
                    assert_eq!(
                        soa.to_bits(),
                        reference[f].to_bits(),
                        "feature {} at ({x},{y},{z}) dims {:?}: soa {soa} vs reference {}",
                        spec.names()[f],
                        vol.dims(),
                        reference[f]
                    );
                    assert_eq!(from_nv[f].to_bits(), reference[f].to_bits());
                    assert!(soa.is_finite());
                }
            }
            first += rows;
        }
    }
    // Whole volume, both paths: the sum of a voxel's features per voxel.
    let sum = |x: &[f32], n: usize, o: &mut [f32]| {
        for (i, v) in o.iter_mut().enumerate() {
            *v = (0..nf).map(|f| x[f * n + i]).sum();
        }
    };
    let (mut a, mut b) = (vec![0.0; nx * ny * nz], vec![0.0; nx * ny * nz]);
    nv.par_apply(2, &mut a, sum);
    spec.par_apply(vol, 5, &mut b, sum).unwrap();
    for (i, (&a, &b)) in a.iter().zip(&b).enumerate() {
        let (x, y, z) = voxel(vol, i);
        spec.extract_voxel(vol, x, y, z, &mut reference);
        let want: f32 = reference.iter().sum();
        assert_eq!((a.to_bits(), b.to_bits()), (want.to_bits(), want.to_bits()));
    }
}

#[test]
fn soa_rows_match_scalar_reference_on_random_volumes() {
    let shapes = [
        [13, 7, 5],
        [1, 1, 9],
        [1, 1, 1],
        [2, 3, 1],
        [5, 1, 4],
        [1, 6, 1],
    ];
    for (s, &dims) in shapes.iter().enumerate() {
        for kind in 0..4u8 {
            let vol = random_volume(
                dims,
                [0.7, 1.3, 2.9],
                kind,
                100 + s as u64 * 4 + kind as u64,
            );
            for inputs in input_subsets(1) {
                let spec = FeatureSpec::for_volume(&vol, inputs).unwrap();
                assert_soa_matches_reference(&vol, &spec);
            }
        }
        let rgb = random_rgb(dims, 7 + s as u64);
        for inputs in input_subsets(3) {
            let spec = FeatureSpec::for_volume(&rgb, inputs).unwrap();
            assert_soa_matches_reference(&rgb, &spec);
        }
    }
}

#[test]
fn soa_matches_reference_with_rotated_world_position() {
    let dims = [9, 6, 4];
    let spacing = [0.5f32, 2.0, 1.25];
    let affine = DMat4::from_scale_rotation_translation(
        DVec3::new(0.5, 2.0, 1.25),
        DQuat::from_euler(glam::EulerRot::XYZ, 0.3, -0.7, 1.1),
        DVec3::new(-120.0, 35.5, 80.25),
    );
    let mut r = rng(5);
    let n: usize = dims.iter().product();
    let data = VoxelData::F32((0..n).map(|_| r.random_range(0.0..1.0)).collect());
    let vol = Volume::new(dims, spacing, affine, 1, data).unwrap();
    let mut inputs = Inputs::all(1);
    inputs.position = Some(PositionMode::WorldMm);
    let spec = FeatureSpec::for_volume(&vol, inputs).unwrap();
    assert_soa_matches_reference(&vol, &spec);

    // The position feature is (world - centre) / largest field of view.
    let centre = affine.transform_point3(DVec3::new(4.0, 2.5, 1.5));
    let fov = (9.0f64 * 0.5).max(6.0 * 2.0).max(4.0 * 1.25);
    let mut out = vec![0.0; spec.len()];
    for (x, y, z) in [(0, 0, 0), (8, 5, 3), (3, 1, 2)] {
        spec.extract_voxel(&vol, x, y, z, &mut out);
        let p = affine.transform_point3(DVec3::new(x as f64, y as f64, z as f64));
        let want = (p - centre) / fov;
        // f32 rounding of the composed affine (entries ≤ 1e2 before scaling,
        // features ≤ 1): 1e-5 is a few hundred ulps of headroom.
        for (a, w) in [want.x, want.y, want.z].into_iter().enumerate() {
            assert!(
                (out[8 + a] as f64 - w).abs() < 1e-5,
                "{a}: {} vs {w}",
                out[8 + a]
            );
        }
    }
}

#[test]
fn gradient_of_linear_ramp_with_anisotropic_spacing() {
    let dims = [13, 7, 5];
    let spacing = [0.1f32, 10.0, 1.0];
    // Ramp in world mm with per-axis slopes chosen so that each voxel step
    // changes the value by a similar amount (0.1, 0.2, 0.5).
    let slope_per_mm = [1.0f64, 0.02, 0.5];
    let mut values = Vec::new();
    for z in 0..dims[2] {
        for y in 0..dims[1] {
            for x in 0..dims[0] {
                let p = [x, y, z].map(|i| i as f64);
                let v: f64 = (0..3)
                    .map(|a| p[a] * spacing[a] as f64 * slope_per_mm[a])
                    .sum();
                values.push(v as f32);
            }
        }
    }
    let vol = Volume::from_f32(dims, spacing, values).unwrap();
    let spec = FeatureSpec::for_volume(&vol, Inputs::all(1)).unwrap();
    assert_eq!(spec.gradient_scale, 0.1, "smallest spacing");
    let scale = spec.norm[0].scale as f64;
    let mut out = vec![0.0; spec.len()];
    for z in 0..dims[2] {
        for y in 0..dims[1] {
            for x in 0..dims[0] {
                // Per axis: the full slope inside, half at a border (the
                // clamped central difference spans one voxel over 2 spacings).
                let factor = |i: usize, n: usize| if i == 0 || i == n - 1 { 0.5 } else { 1.0 };
                let f = [factor(x, dims[0]), factor(y, dims[1]), factor(z, dims[2])];
                let g2: f64 = (0..3)
                    .map(|a| (slope_per_mm[a] * scale * f[a]).powi(2))
                    .sum();
                let want = g2.sqrt() * 0.1;
                spec.extract_voxel(&vol, x, y, z, &mut out);
                // Normalised values are ≈1 and differ by ≈0.05 between
                // neighbours, so f32 rounding of n (6e-8) gives a relative
                // error of a few 1e-6 in the difference: tolerance 2e-5.
                let got = out[1] as f64;
                assert!(
                    (got - want).abs() <= 2e-5 * want,
                    "({x},{y},{z}): {got} vs {want}"
                );
            }
        }
    }
    // Unit step between two neighbours along the finest axis gives 0.5.
    let mut step = vec![0.0f32; 4 * 3 * 3];
    for (i, v) in step.iter_mut().enumerate() {
        *v = if i % 4 >= 2 { 1.0 } else { 0.0 };
    }
    let vol = Volume::from_f32([4, 3, 3], [2.0, 3.0, 5.0], step).unwrap();
    let spec = FeatureSpec::for_volume(&vol, Inputs::all(1)).unwrap();
    spec.extract_voxel(&vol, 1, 1, 1, &mut out);
    assert_eq!(out[1], 0.5);
}

#[test]
fn gradient_is_zero_along_axes_of_size_one() {
    let vol = Volume::from_f32([1, 1, 3], [1.0; 3], vec![0.0, 1.0, 2.0]).unwrap();
    let spec = FeatureSpec::for_volume(&vol, Inputs::all(1)).unwrap();
    let mut out = vec![0.0; spec.len()];
    spec.extract_voxel(&vol, 0, 0, 1, &mut out);
    // Only z varies: (n2 - n0) / 2 per mm with n = v / 2 → 0.5.
    assert_eq!(out[1], 0.5);
    let one = Volume::from_f32([1, 1, 1], [1.0; 3], vec![3.0]).unwrap();
    let spec = FeatureSpec::for_volume(&one, Inputs::all(1)).unwrap();
    spec.extract_voxel(&one, 0, 0, 0, &mut out);
    assert_eq!(out, vec![0.0; 11], "1 voxel: value 0, no gradient, pos 0");
}

#[test]
fn neighbour_order_and_clamp_to_edge() {
    let dims = [4, 3, 3];
    let values: Vec<f32> = (0..36)
        .map(|i| {
            let (x, y, z) = (i % 4, (i / 4) % 3, i / 12);
            (x + 10 * y + 100 * z) as f32
        })
        .collect();
    let vol = Volume::from_f32(dims, [1.0; 3], values).unwrap();
    let spec = FeatureSpec::for_volume(&vol, Inputs::all(1)).unwrap();
    let names = spec.names();
    assert_eq!(
        names,
        [
            "value", "gradient", "n-x", "n+x", "n-y", "n+y", "n-z", "n+z", "pos-x", "pos-y",
            "pos-z"
        ]
    );
    let mut out = vec![0.0; spec.len()];
    let n = |x: usize, y: usize, z: usize| spec.norm[0].apply(vol.get(x, y, z, 0));
    for (x, y, z) in [(1, 1, 1), (0, 0, 0), (3, 2, 2), (0, 2, 1)] {
        spec.extract_voxel(&vol, x, y, z, &mut out);
        let want = [
            n(x.saturating_sub(1), y, z),
            n((x + 1).min(3), y, z),
            n(x, y.saturating_sub(1), z),
            n(x, (y + 1).min(2), z),
            n(x, y, z.saturating_sub(1)),
            n(x, y, (z + 1).min(2)),
        ];
        assert_eq!(&out[2..8], &want, "at ({x},{y},{z})");
        assert_eq!(out[0], n(x, y, z));
        // Grid position: index / (dim - 1) up to the f32 rounding of the
        // reciprocal (1 ulp of 1.0 = 1.2e-7).
        let want = [x as f32 / 3.0, y as f32 / 2.0, z as f32 / 2.0];
        for a in 0..3 {
            assert!((out[8 + a] - want[a]).abs() <= 1.2e-7, "{:?}", &out[8..]);
        }
    }
}

#[test]
fn normalisation_from_percentiles_for_each_type() {
    for kind in 0..4u8 {
        let vol = random_volume([20, 20, 20], [1.0; 3], kind, 11 + kind as u64);
        let s = vol.stats(0);
        let spec = FeatureSpec::for_volume(&vol, Inputs::all(1)).unwrap();
        let norm = spec.norm[0];
        assert_eq!(norm.offset, s.p01 as f32);
        assert_eq!(norm.scale, (1.0 / (s.p99 - s.p01)) as f32);
        assert_eq!(norm.apply(s.p01 as f32), 0.0);
        // p99 maps to 1 up to the f32 rounding of scale and of the product.
        assert!((norm.apply(s.p99 as f32) - 1.0).abs() < 1e-6);
        assert_eq!(norm.apply(s.max as f32 * 10.0 + 1e6), NORM_MAX);
        assert_eq!(norm.apply(-1e9), NORM_MIN);
    }
}

#[test]
fn constant_and_degenerate_volumes_normalise_without_division_by_zero() {
    for data in [
        VoxelData::F32(vec![7.0; 30]),
        VoxelData::U8(vec![200; 30]),
        VoxelData::I16(vec![-5; 30]),
    ] {
        let vol = Volume::new([5, 3, 2], [1.0; 3], axis_aligned_affine([1.0; 3]), 1, data).unwrap();
        let spec = FeatureSpec::for_volume(&vol, Inputs::all(1)).unwrap();
        assert_eq!(spec.norm[0].scale, 1.0);
        let mut out = vec![0.0; spec.len()];
        spec.extract_voxel(&vol, 2, 1, 1, &mut out);
        assert_eq!(&out[..8], &[0.0; 8], "value, gradient, neighbours all 0");
        assert_soa_matches_reference(&vol, &spec);
    }
    // p01 == p99 but min < max: falls back to min/max.
    let mut values = vec![5.0f32; 1000];
    values[0] = 0.0;
    values[1] = 10.0;
    let vol = Volume::from_f32([10, 10, 10], [1.0; 3], values).unwrap();
    let spec = FeatureSpec::for_volume(&vol, Inputs::all(1)).unwrap();
    assert_eq!((spec.norm[0].offset, spec.norm[0].scale), (0.0, 0.1));
    // All-NaN volume: no finite statistics, still a valid spec.
    let vol = Volume::from_f32([2, 2, 1], [1.0; 3], vec![f32::NAN; 4]).unwrap();
    let spec = FeatureSpec::for_volume(&vol, Inputs::all(1)).unwrap();
    assert_soa_matches_reference(&vol, &spec);
}

#[test]
fn non_finite_and_extreme_voxels_give_finite_features() {
    let mut r = rng(3);
    // 600 voxels, so the 1st/99th percentiles (ranks 6 and 594) stay among
    // the ordinary values whatever the 7 specials do.
    let mut values: Vec<f32> = (0..600).map(|_| r.random_range(0.0..100.0)).collect();
    let specials = [
        f32::NAN,
        f32::INFINITY,
        f32::NEG_INFINITY,
        1e30,
        -1e30,
        1e-30,
        f32::MAX,
    ];
    for (k, &v) in specials.iter().enumerate() {
        values[k * 17] = v;
    }
    let vol = Volume::from_f32([10, 10, 6], [1.0, 0.5, 3.0], values).unwrap();
    for inputs in input_subsets(1) {
        let spec = FeatureSpec::for_volume(&vol, inputs).unwrap();
        assert_soa_matches_reference(&vol, &spec); // also asserts finiteness
    }
    let spec = FeatureSpec::for_volume(&vol, Inputs::all(1)).unwrap();
    let mut out = vec![0.0; spec.len()];
    let expect = [0.0, NORM_MAX, NORM_MIN, NORM_MAX, NORM_MIN];
    for (k, want) in expect.into_iter().enumerate() {
        let (x, y, z) = voxel(&vol, k * 17);
        spec.extract_voxel(&vol, x, y, z, &mut out);
        assert_eq!(out[0], want, "special value {}", specials[k]);
        assert!(out.iter().all(|v| v.is_finite()));
    }
    // Huge-range volume: (v - offset) overflows f32 yet stays finite.
    let vol = Volume::from_f32([3, 1, 1], [1.0; 3], vec![-f32::MAX, 0.0, f32::MAX]).unwrap();
    let spec = FeatureSpec::for_volume(&vol, Inputs::all(1)).unwrap();
    assert_soa_matches_reference(&vol, &spec);
}

#[test]
fn rgb_has_24_features_and_refuses_gradient() {
    let vol = random_rgb([5, 4, 3], 9);
    let spec = FeatureSpec::for_volume(&vol, Inputs::all(3)).unwrap();
    assert_eq!(spec.len(), 24);
    let names = spec.names();
    assert_eq!(&names[..6], &["r", "g", "b", "n-x.r", "n-x.g", "n-x.b"]);
    assert_eq!(
        &names[18..],
        &["n+z.r", "n+z.g", "n+z.b", "pos-x", "pos-y", "pos-z"]
    );
    let mut with_gradient = Inputs::all(3);
    with_gradient.gradient = true;
    assert!(matches!(
        FeatureSpec::for_volume(&vol, with_gradient),
        Err(FeatureError::GradientOnRgb)
    ));
    let scalar = random_volume([5, 4, 3], [1.0; 3], 1, 4);
    assert!(matches!(
        spec.check_volume(&scalar),
        Err(FeatureError::ChannelMismatch {
            expected: 3,
            found: 1
        })
    ));
    // Channel c of neighbour j is the neighbour's channel c.
    let mut out = vec![0.0; 24];
    spec.extract_voxel(&vol, 2, 1, 1, &mut out);
    for c in 0..3 {
        assert_eq!(
            out[3 + 3 + c],
            spec.norm[c].apply(vol.get(3, 1, 1, c)),
            "n+x"
        );
        assert_eq!(
            out[3 + 12 + c],
            spec.norm[c].apply(vol.get(2, 1, 0, c)),
            "n-z"
        );
    }
}

#[test]
fn rgb_shading_gradient_follows_luminance() {
    // Green ramp along x only: the luminance gradient points along +x.
    let dims = [6, 3, 3];
    let n: usize = dims.iter().product();
    let mut data = vec![0u8; 3 * n];
    for i in 0..n {
        data[3 * i + 1] = (40 * (i % 6)) as u8;
        data[3 * i] = 17; // constant red
    }
    let vol = Volume::new(
        dims,
        [2.0; 3],
        axis_aligned_affine([2.0; 3]),
        3,
        VoxelData::U8(data),
    )
    .unwrap();
    let spec = FeatureSpec::for_volume(&vol, Inputs::all(3)).unwrap();
    let g = spec.shading_gradient(&vol, 2, 1, 1);
    let want = 0.587 * 40.0 * spec.norm[1].scale; // per voxel step of n_g → per 2 mm, × 2 mm
    assert!((g[0] - want).abs() < 1e-5 * want, "{g:?} vs {want}");
    assert_eq!((g[1], g[2]), (0.0, 0.0));
}

#[test]
fn input_subsets_select_consistent_columns() {
    let vol = random_volume([7, 5, 3], [1.0, 2.0, 0.5], 0, 21);
    let rgb = random_rgb([7, 5, 3], 22);
    for (vol, channels) in [(&vol, 1), (&rgb, 3)] {
        for mode in [PositionMode::Grid, PositionMode::WorldMm] {
            let mut all = Inputs::all(channels);
            all.position = Some(mode);
            let full = FeatureSpec::for_volume(vol, all).unwrap();
            let full_names = full.names();
            let mut full_out = vec![0.0; full.len()];
            full.extract_voxel(vol, 3, 2, 1, &mut full_out);
            for inputs in input_subsets(channels) {
                if inputs.position.is_some_and(|m| m != mode) {
                    continue;
                }
                let spec = FeatureSpec::for_volume(vol, inputs).unwrap();
                let names = spec.names();
                assert_eq!(names.len(), spec.len());
                let mut out = vec![0.0; spec.len()];
                spec.extract_voxel(vol, 3, 2, 1, &mut out);
                // Same relative order as the full list, same values.
                let cols: Vec<usize> = names
                    .iter()
                    .map(|n| full_names.iter().position(|f| f == n).unwrap())
                    .collect();
                assert!(cols.windows(2).all(|w| w[0] < w[1]), "{names:?}");
                for (k, &c) in cols.iter().enumerate() {
                    assert_eq!(out[k].to_bits(), full_out[c].to_bits(), "{}", names[k]);
                }
            }
        }
    }
    let none = Inputs::parse("", 1).unwrap();
    assert!(matches!(
        FeatureSpec::for_volume(&vol, none),
        Err(FeatureError::Empty)
    ));
    let value_only = FeatureSpec::for_volume(&vol, Inputs::parse("value", 1).unwrap()).unwrap();
    assert_eq!(value_only.len(), 1);
}

#[test]
fn set_inputs_matches_a_fresh_normalised_volume() {
    let vol = random_volume([6, 5, 4], [0.5, 1.0, 2.0], 2, 51);
    let spec = FeatureSpec::for_volume(&vol, Inputs::all(1)).unwrap();
    let mut nv = NormalisedVolume::new(&spec, &vol).unwrap();
    for inputs in input_subsets(1) {
        nv.set_inputs(inputs).unwrap();
        let fresh_spec = FeatureSpec::for_volume(&vol, inputs).unwrap();
        let fresh = NormalisedVolume::new(&fresh_spec, &vol).unwrap();
        assert_eq!(nv.spec(), &fresh_spec);
        let n = fresh_spec.len() * 6;
        let (mut a, mut b) = (vec![0.0; n], vec![0.0; n]);
        nv.extract_row_soa(4, 3, &mut a);
        fresh.extract_row_soa(4, 3, &mut b);
        assert_eq!(a, b, "{inputs:?}");
        let mut c = vec![0.0; n];
        fresh_spec.extract_row_soa(&vol, 4, 3, &mut c);
        assert_eq!(b, c, "{inputs:?}");
    }
    let empty = Inputs {
        value: false,
        gradient: false,
        neighbors: false,
        position: None,
    };
    assert!(matches!(nv.set_inputs(empty), Err(FeatureError::Empty)));
}

#[test]
fn extract_samples_matches_voxels_and_checks_indices() {
    let vol = random_volume([6, 4, 3], [1.0; 3], 2, 31);
    let spec = FeatureSpec::for_volume(&vol, Inputs::all(1)).unwrap();
    let idx = [0usize, 5, 71, 33, 5];
    let x = spec.extract_samples(&vol, &idx).unwrap();
    assert_eq!(x.len(), idx.len() * 11);
    let mut out = vec![0.0; 11];
    for (k, &i) in idx.iter().enumerate() {
        let (a, b, c) = voxel(&vol, i);
        spec.extract_voxel(&vol, a, b, c, &mut out);
        assert_eq!(&x[k * 11..(k + 1) * 11], &out[..]);
    }
    assert!(matches!(
        spec.extract_samples(&vol, &[72]),
        Err(FeatureError::VoxelOutOfRange {
            index: 72,
            count: 72
        })
    ));
}

#[test]
fn spec_serde_round_trip_is_exact_and_validated() {
    let mut r = rng(41);
    let values: Vec<f32> = (0..300).map(|_| r.random_range(-1e-3f32..3.3e-3)).collect();
    let affine = DMat4::from_scale_rotation_translation(
        DVec3::new(0.3, 0.7, 1.1),
        DQuat::from_rotation_z(0.123),
        DVec3::new(1.0 / 3.0, -7.77, 1e5),
    );
    let vol = Volume::new(
        [10, 6, 5],
        [0.3, 0.7, 1.1],
        affine,
        1,
        VoxelData::F32(values),
    )
    .unwrap();
    let mut inputs = Inputs::all(1);
    inputs.position = Some(PositionMode::WorldMm);
    let spec = FeatureSpec::for_volume(&vol, inputs).unwrap();
    let json = serde_json::to_string(&spec).unwrap();
    let back: FeatureSpec = serde_json::from_str(&json).unwrap();
    assert_eq!(back, spec);
    assert_eq!(back.norm[0].scale.to_bits(), spec.norm[0].scale.to_bits());
    assert_eq!(
        back.world_scale_per_mm.to_bits(),
        spec.world_scale_per_mm.to_bits()
    );
    // A corrupted spec is refused before extraction.
    let mut bad = spec.clone();
    bad.norm[0].scale = 0.0;
    assert!(matches!(
        bad.check_volume(&vol),
        Err(FeatureError::InvalidSpec(_))
    ));
    bad = spec.clone();
    bad.norm.push(bad.norm[0]);
    assert!(matches!(bad.validate(), Err(FeatureError::InvalidSpec(_))));
}

/// Whole-volume timing (printed, not asserted: the machine is shared).
#[test]
fn whole_volume_features_256_cubed_timing() {
    let d = 256;
    let mut data = vec![0u8; d * d * d];
    for (i, v) in data.iter_mut().enumerate() {
        let (x, y, z) = (i % d, (i / d) % d, i / (d * d));
        *v = ((x * 7 + y * 3 + z * 5) ^ (x * y)) as u8;
    }
    let vol = Volume::new(
        [d; 3],
        [1.0; 3],
        axis_aligned_affine([1.0; 3]),
        1,
        VoxelData::U8(data),
    )
    .unwrap();
    let spec = FeatureSpec::for_volume(&vol, Inputs::all(1)).unwrap();
    // Output already touched, as a caller's certainty buffer would be.
    let mut out = vec![1.0f32; d * d * d];
    let threads = rayon::current_num_threads();
    // Best of 3 runs: the build machine is shared, the minimum is the least
    // disturbed measurement.
    let best_ms = |f: &mut dyn FnMut()| {
        (0..3)
            .map(|_| {
                let t = Instant::now();
                f();
                t.elapsed().as_secs_f64() * 1e3
            })
            .fold(f64::INFINITY, f64::min)
    };
    let mut nv = None;
    let ms = best_ms(&mut || nv = Some(NormalisedVolume::new(&spec, &vol).unwrap()));
    let nv = nv.unwrap();
    println!("256³ u8, {threads} threads: normalised copy {ms:.1} ms (fresh 64 MiB)");
    for rows in [1, 4, 16, 64, 256] {
        // A consumer that reads every feature (like predict_soa would),
        // feature-major so it vectorises.
        let ms = best_ms(&mut || {
            nv.par_apply(rows, &mut out, |x, n, o| {
                o.copy_from_slice(&x[..n]);
                for f in 1..11 {
                    for (v, &a) in o.iter_mut().zip(&x[f * n..(f + 1) * n]) {
                        *v += a;
                    }
                }
            })
        });
        println!("256³, 11 features, {rows:>3} rows/chunk: extract + sum {ms:.1} ms");
    }
    let ms = best_ms(&mut || {
        nv.par_apply(DEFAULT_CHUNK_ROWS, &mut out, |x, n, o| {
            o.copy_from_slice(&x[..n])
        })
    });
    println!("256³, 11 features, {DEFAULT_CHUNK_ROWS} rows/chunk: extract only {ms:.1} ms");
    for rows in [4, 16, 64] {
        let ms = best_ms(&mut || {
            spec.par_apply(&vol, rows, &mut out, |x, n, o| o.copy_from_slice(&x[..n]))
                .unwrap()
        });
        println!(
            "256³, 11 features, {rows:>3} rows/chunk, on the fly (no copy): extract only {ms:.1} ms"
        );
    }
    assert!(out.iter().all(|v| v.is_finite()));
}
