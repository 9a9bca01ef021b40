//! Intensity statistics of one channel: what feature normalisation and the
//! model file's domain-shift check need.

use serde::{Deserialize, Serialize};

use super::VoxelData;

/// Statistics over the finite values of one channel.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct IntensityStats {
    pub min: f64,
    pub max: f64,
    /// 1st and 99th percentiles (nearest rank).
    pub p01: f64,
    pub p99: f64,
    pub mean: f64,
    pub std: f64,
    /// Values that were NaN or ±Inf (excluded from the numbers above).
    pub non_finite: u64,
}

impl IntensityStats {
    /// Statistics of channel `c` of interleaved `data` with `channels` channels.
    pub fn compute(data: &VoxelData, channels: usize, c: usize) -> IntensityStats {
        match data {
            VoxelData::U8(v) => from_histogram(
                v.iter().skip(c).step_by(channels).map(|&x| x as usize),
                256,
                0.0,
            ),
            VoxelData::U16(v) => from_histogram(
                v.iter().skip(c).step_by(channels).map(|&x| x as usize),
                65536,
                0.0,
            ),
            VoxelData::I16(v) => from_histogram(
                v.iter()
                    .skip(c)
                    .step_by(channels)
                    .map(|&x| (x as i32 + 32768) as usize),
                65536,
                -32768.0,
            ),
            VoxelData::F32(v) => from_floats(v.iter().skip(c).step_by(channels).copied()),
        }
    }
}

fn from_histogram(values: impl Iterator<Item = usize>, bins: usize, offset: f64) -> IntensityStats {
    let mut hist = vec![0u64; bins];
    for b in values {
        hist[b] += 1;
    }
    let n: u64 = hist.iter().sum();
    let (mut sum, mut sum2) = (0.0f64, 0.0f64);
    for (b, &count) in hist.iter().enumerate() {
        let v = b as f64 + offset;
        sum += v * count as f64;
        sum2 += v * v * count as f64;
    }
    let first = hist.iter().position(|&h| h > 0).unwrap_or(0);
    let last = hist.iter().rposition(|&h| h > 0).unwrap_or(0);
    let rank = |q: f64| -> f64 {
        let target = ((q * n as f64).ceil() as u64).clamp(1, n.max(1));
        let mut acc = 0u64;
        for (b, &count) in hist.iter().enumerate() {
            acc += count;
            if acc >= target {
                return b as f64 + offset;
            }
        }
        last as f64 + offset
    };
    let mean = if n > 0 { sum / n as f64 } else { 0.0 };
    let var = if n > 0 {
        (sum2 / n as f64 - mean * mean).max(0.0)
    } else {
        0.0
    };
    IntensityStats {
        min: first as f64 + offset,
        max: last as f64 + offset,
        p01: rank(0.01),
        p99: rank(0.99),
        mean,
        std: var.sqrt(),
        non_finite: 0,
    }
}

fn from_floats(values: impl Iterator<Item = f32>) -> IntensityStats {
    let mut finite: Vec<f32> = Vec::new();
    let mut non_finite = 0u64;
    for v in values {
        if v.is_finite() {
            finite.push(v);
        } else {
            non_finite += 1;
        }
    }
    if finite.is_empty() {
        return IntensityStats {
            min: 0.0,
            max: 0.0,
            p01: 0.0,
            p99: 0.0,
            mean: 0.0,
            std: 0.0,
            non_finite,
        };
    }
    let n = finite.len();
    // Two-pass mean/variance in f64: ranges of 1e30 must not overflow.
    let mean = finite.iter().map(|&v| v as f64).sum::<f64>() / n as f64;
    let var = finite
        .iter()
        .map(|&v| (v as f64 - mean).powi(2))
        .sum::<f64>()
        / n as f64;
    let (mut min, mut max) = (f32::INFINITY, f32::NEG_INFINITY);
    for &v in &finite {
        min = min.min(v);
        max = max.max(v);
    }
    let rank = |q: f64| ((q * n as f64).ceil() as usize).clamp(1, n) - 1;
    let (i01, i99) = (rank(0.01), rank(0.99));
    let p01 = *finite.select_nth_unstable_by(i01, f32::total_cmp).1;
    let p99 = *finite.select_nth_unstable_by(i99, f32::total_cmp).1;
    IntensityStats {
        min: min as f64,
        max: max as f64,
        p01: p01 as f64,
        p99: p99 as f64,
        mean,
        std: var.sqrt(),
        non_finite,
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn histogram_and_float_paths_agree() {
        let ints: Vec<u16> = (0..1000u16).collect();
        let floats: Vec<f32> = ints.iter().map(|&v| v as f32).collect();
        let a = IntensityStats::compute(&VoxelData::U16(ints), 1, 0);
        let b = IntensityStats::compute(&VoxelData::F32(floats), 1, 0);
        assert_eq!((a.min, a.max, a.p01, a.p99), (b.min, b.max, b.p01, b.p99));
        assert_eq!((a.p01, a.p99), (9.0, 989.0));
        assert!((a.mean - b.mean).abs() < 1e-9 && (a.std - b.std).abs() < 1e-6);
    }

    #[test]
    fn non_finite_values_are_counted_not_used() {
        let s = IntensityStats::compute(
            &VoxelData::F32(vec![f32::NAN, 1.0, f32::INFINITY, 3.0]),
            1,
            0,
        );
        assert_eq!((s.min, s.max, s.non_finite), (1.0, 3.0, 2));
        let e = IntensityStats::compute(&VoxelData::F32(vec![f32::NAN]), 1, 0);
        assert!(e.mean == 0.0 && e.non_finite == 1);
    }

    #[test]
    fn i16_offsets_and_extreme_float_ranges() {
        let s = IntensityStats::compute(&VoxelData::I16(vec![-1024, 0, 3071]), 1, 0);
        assert_eq!((s.min, s.max), (-1024.0, 3071.0));
        let f = IntensityStats::compute(&VoxelData::F32(vec![-1e30, 0.0, 1e30]), 1, 0);
        assert!(f.std.is_finite() && f.max == 1e30f32 as f64);
    }
}
