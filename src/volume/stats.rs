//! Intensity statistics of one channel: what feature normalisation and the
//! model file's domain-shift check need.

use serde::{Deserialize, Serialize};

use super::{DType, VoxelData};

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
            VoxelData::U8(v) => {
                stats_of_histogram(&par_histogram(v, channels, c, 256, |&x| x as usize), 0.0)
            }
            VoxelData::U16(v) => {
                stats_of_histogram(&par_histogram(v, channels, c, 65536, |&x| x as usize), 0.0)
            }
            VoxelData::I16(v) => stats_of_histogram(
                &par_histogram(v, channels, c, 65536, |&x| (x as i32 + 32768) as usize),
                -32768.0,
            ),
            VoxelData::F32(v) => from_floats(v.iter().skip(c).step_by(channels).copied()),
        }
    }
}

/// Histogram of channel `c` of interleaved `values`, counted in parallel
/// (exact: the counts do not depend on the split).
fn par_histogram<T: Sync>(
    values: &[T],
    channels: usize,
    c: usize,
    bins: usize,
    bin: impl Fn(&T) -> usize + Sync,
) -> Vec<u64> {
    use rayon::prelude::*;
    // 1 Mi voxels per task: a 65536-bin histogram per task stays cheap.
    const TASK_VOXELS: usize = 1 << 20;
    values
        .par_chunks(TASK_VOXELS * channels)
        .fold(
            || vec![0u64; bins],
            |mut hist, chunk| {
                for x in chunk.iter().skip(c).step_by(channels) {
                    hist[bin(x)] += 1;
                }
                hist
            },
        )
        .reduce(
            || vec![0u64; bins],
            |mut a, b| {
                for (x, y) in a.iter_mut().zip(b) {
                    *x += y;
                }
                a
            },
        )
}

/// Statistics of integer values whose histogram is `hist` (bin b holds
/// the value b + offset).
fn stats_of_histogram(hist: &[u64], offset: f64) -> IntensityStats {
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

/// Bins of the float histogram of [`StatsAccumulator`]'s second pass.
const FLOAT_BINS: usize = 1 << 20;

/// [`IntensityStats`] accumulated over pieces of a channel (chunks of a
/// store), for volumes that do not fit in memory. Integer types: one pass,
/// the same numbers as [`IntensityStats::compute`]. f32: two passes over the
/// same pieces (call [`StatsAccumulator::start_second_pass`] between them):
/// min, max and mean first, then the variance and a histogram of
/// `FLOAT_BINS` bins over [min, max]; p01/p99 are the lower edges of their
/// bins (within (max - min) / 2^20 of the exact nearest rank).
#[derive(Debug, Clone)]
pub struct StatsAccumulator {
    dtype: DType,
    hist: Vec<u64>,
    // f32 only
    second_pass: bool,
    n: u64,
    non_finite: u64,
    min: f64,
    max: f64,
    sum: f64,
    sum_sq_dev: f64,
}

impl StatsAccumulator {
    pub fn new(dtype: DType) -> StatsAccumulator {
        let bins = match dtype {
            DType::U8 => 256,
            DType::U16 | DType::I16 => 65536,
            DType::F32 => 0,
        };
        StatsAccumulator {
            dtype,
            hist: vec![0; bins],
            second_pass: false,
            n: 0,
            non_finite: 0,
            min: f64::INFINITY,
            max: f64::NEG_INFINITY,
            sum: 0.0,
            sum_sq_dev: 0.0,
        }
    }

    /// True when [`StatsAccumulator::start_second_pass`] and a second pass
    /// over the same data are needed (f32).
    pub fn needs_second_pass(&self) -> bool {
        self.dtype == DType::F32
    }

    pub fn start_second_pass(&mut self) {
        if self.dtype == DType::F32 {
            self.second_pass = true;
            self.hist = vec![0; FLOAT_BINS];
        }
    }

    /// Adds channel `c` of the `size` box at the start of `data` (dims
    /// `dims`, `channels` interleaved), e.g. a chunk's part inside the volume.
    pub fn add_box(
        &mut self,
        data: &VoxelData,
        dims: [usize; 3],
        size: [usize; 3],
        channels: usize,
        c: usize,
    ) {
        let rows =
            (0..size[2]).flat_map(|z| (0..size[1]).map(move |y| (z * dims[1] + y) * dims[0]));
        match data {
            VoxelData::U8(v) => {
                for r in rows {
                    for x in 0..size[0] {
                        self.hist[v[(r + x) * channels + c] as usize] += 1;
                    }
                }
            }
            VoxelData::U16(v) => {
                for r in rows {
                    for x in 0..size[0] {
                        self.hist[v[(r + x) * channels + c] as usize] += 1;
                    }
                }
            }
            VoxelData::I16(v) => {
                for r in rows {
                    for x in 0..size[0] {
                        self.hist[(v[(r + x) * channels + c] as i32 + 32768) as usize] += 1;
                    }
                }
            }
            VoxelData::F32(v) => {
                for r in rows {
                    for x in 0..size[0] {
                        self.add_float(v[(r + x) * channels + c]);
                    }
                }
            }
        }
    }

    #[inline]
    fn add_float(&mut self, v: f32) {
        if !v.is_finite() {
            if !self.second_pass {
                self.non_finite += 1;
            }
            return;
        }
        let v = v as f64;
        if !self.second_pass {
            self.n += 1;
            self.sum += v;
            self.min = self.min.min(v);
            self.max = self.max.max(v);
        } else {
            let mean = self.sum / self.n as f64;
            self.sum_sq_dev += (v - mean) * (v - mean);
            let width = (self.max - self.min) / FLOAT_BINS as f64;
            let b = if width > 0.0 {
                (((v - self.min) / width) as usize).min(FLOAT_BINS - 1)
            } else {
                0
            };
            self.hist[b] += 1;
        }
    }

    pub fn finish(self) -> IntensityStats {
        match self.dtype {
            DType::U8 | DType::U16 => stats_of_histogram(&self.hist, 0.0),
            DType::I16 => stats_of_histogram(&self.hist, -32768.0),
            DType::F32 => {
                if self.n == 0 {
                    return IntensityStats {
                        min: 0.0,
                        max: 0.0,
                        p01: 0.0,
                        p99: 0.0,
                        mean: 0.0,
                        std: 0.0,
                        non_finite: self.non_finite,
                    };
                }
                let n = self.n;
                let width = (self.max - self.min) / FLOAT_BINS as f64;
                let rank = |q: f64| -> f64 {
                    let target = ((q * n as f64).ceil() as u64).clamp(1, n);
                    let mut acc = 0u64;
                    for (b, &count) in self.hist.iter().enumerate() {
                        acc += count;
                        if acc >= target {
                            // f32 values: the edge rounded like the data.
                            return ((self.min + b as f64 * width) as f32) as f64;
                        }
                    }
                    self.max
                };
                IntensityStats {
                    min: self.min,
                    max: self.max,
                    p01: rank(0.01),
                    p99: rank(0.99),
                    mean: self.sum / n as f64,
                    std: (self.sum_sq_dev / n as f64).sqrt(),
                    non_finite: self.non_finite,
                }
            }
        }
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
    fn accumulator_matches_whole_volume_statistics() {
        let dims = [7, 5, 3];
        let ints: Vec<i16> = (0..105).map(|i| (i * 37 % 101) as i16 - 40).collect();
        let whole = IntensityStats::compute(&VoxelData::I16(ints.clone()), 1, 0);
        let mut acc = StatsAccumulator::new(DType::I16);
        acc.add_box(&VoxelData::I16(ints), dims, dims, 1, 0);
        assert_eq!(acc.finish(), whole);
        let floats: Vec<f32> = (0..1000).map(|i| (i as f32 * 0.37).sin() * 100.0).collect();
        let whole = IntensityStats::compute(&VoxelData::F32(floats.clone()), 1, 0);
        let mut acc = StatsAccumulator::new(DType::F32);
        let data = VoxelData::F32(floats);
        for pass in 0..2 {
            if pass == 1 {
                acc.start_second_pass();
            }
            acc.add_box(&data, [10, 10, 10], [10, 10, 10], 1, 0);
        }
        let s = acc.finish();
        let tol = (whole.max - whole.min) / FLOAT_BINS as f64;
        assert_eq!((s.min, s.max), (whole.min, whole.max));
        assert!((s.p01 - whole.p01).abs() <= tol && (s.p99 - whole.p99).abs() <= tol);
        assert!((s.mean - whole.mean).abs() < 1e-9 && (s.std - whole.std).abs() < 1e-9);
    }

    #[test]
    fn i16_offsets_and_extreme_float_ranges() {
        let s = IntensityStats::compute(&VoxelData::I16(vec![-1024, 0, 3071]), 1, 0);
        assert_eq!((s.min, s.max), (-1024.0, 3071.0));
        let f = IntensityStats::compute(&VoxelData::F32(vec![-1e30, 0.0, 1e30]), 1, 0);
        assert!(f.std.is_finite() && f.max == 1e30f32 as f64);
    }
}
