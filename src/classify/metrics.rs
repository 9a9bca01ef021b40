//! Accuracy of a classification against ground truth: Dice, the confusion
//! matrix, and the best Dice any single intensity interval reaches (the
//! "best 1-D transfer function" baseline a painted classifier must beat).
//!
//! Masks are voxel-aligned `bool` slices; functions taking two masks panic
//! when their lengths differ, which is a caller bug (masks of different grids).

/// Confusion matrix of a binary prediction.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct Confusion {
    pub tp: u64,
    pub fp: u64,
    pub tn: u64,
    pub fn_: u64,
}

impl Confusion {
    /// # Panics
    /// When `pred` and `truth` differ in length.
    pub fn from_masks(pred: &[bool], truth: &[bool]) -> Confusion {
        assert_eq!(pred.len(), truth.len(), "masks differ in length");
        let mut c = Confusion::default();
        for (&p, &t) in pred.iter().zip(truth) {
            c.add(p, t);
        }
        c
    }

    /// Counts one voxel predicted `p` whose truth is `t`.
    #[inline]
    pub fn add(&mut self, p: bool, t: bool) {
        match (p, t) {
            (true, true) => self.tp += 1,
            (true, false) => self.fp += 1,
            (false, false) => self.tn += 1,
            (false, true) => self.fn_ += 1,
        }
    }

    /// Adds the counts of `other` (e.g. of another chunk).
    pub fn merge(&mut self, other: &Confusion) {
        self.tp += other.tp;
        self.fp += other.fp;
        self.tn += other.tn;
        self.fn_ += other.fn_;
    }

    pub fn total(&self) -> u64 {
        self.tp + self.fp + self.tn + self.fn_
    }

    /// tp / (tp + fp); 1.0 when nothing is predicted positive (no false claims).
    pub fn precision(&self) -> f64 {
        ratio_or_one(self.tp, self.tp + self.fp)
    }

    /// tp / (tp + fn); 1.0 when the truth has no positives (nothing missed).
    pub fn recall(&self) -> f64 {
        ratio_or_one(self.tp, self.tp + self.fn_)
    }

    /// (tp + tn) / total; 1.0 for empty masks.
    pub fn accuracy(&self) -> f64 {
        ratio_or_one(self.tp + self.tn, self.total())
    }

    /// 2 tp / (2 tp + fp + fn); 1.0 when prediction and truth are both empty.
    pub fn dice(&self) -> f64 {
        ratio_or_one(2 * self.tp, 2 * self.tp + self.fp + self.fn_)
    }

    /// tp / (tp + fp + fn) (intersection over union); 1.0 when both are empty.
    pub fn jaccard(&self) -> f64 {
        ratio_or_one(self.tp, self.tp + self.fp + self.fn_)
    }
}

fn ratio_or_one(num: u64, den: u64) -> f64 {
    if den == 0 {
        1.0
    } else {
        num as f64 / den as f64
    }
}

/// Dice coefficient 2|P∩T| / (|P| + |T|); 1.0 when both masks are empty.
///
/// # Panics
/// When `pred` and `truth` differ in length.
pub fn dice(pred: &[bool], truth: &[bool]) -> f64 {
    Confusion::from_masks(pred, truth).dice()
}

/// Voxels whose certainty is ≥ `threshold` (NaN is never in the mask).
pub fn certainty_to_mask(certainty: &[f32], threshold: f32) -> Vec<bool> {
    certainty.iter().map(|&c| c >= threshold).collect()
}

/// Bins of the histogram [`best_interval_dice`] searches when the values are
/// not small integers.
pub const INTERVAL_BINS: usize = 1024;

/// The best Dice against `truth` of any mask "lo ≤ value ≤ hi", with its
/// interval: `(dice, lo, hi)`.
///
/// When every finite value is an integer and they span at most
/// [`INTERVAL_BINS`] distinct steps (u8, most u16/i16 data) the search is
/// exact over every integer interval and `lo`, `hi` are values. Otherwise it
/// runs over [`INTERVAL_BINS`] equal bins between the smallest and largest
/// finite value and `lo`, `hi` are bin edges (a value exactly on an inner
/// edge belongs to the bin above). Non-finite values are never inside the
/// interval. An empty interval is reported as `lo > hi`: that is the answer
/// (Dice 1.0) when the truth is empty, and (Dice 0.0) when no value is finite
/// but the truth is not empty. Cost O(n + bins²).
///
/// # Panics
/// When `values` and `truth` differ in length.
pub fn best_interval_dice(values: &[f32], truth: &[bool]) -> (f64, f32, f32) {
    assert_eq!(
        values.len(),
        truth.len(),
        "values and mask differ in length"
    );
    let truth_total = truth.iter().filter(|&&t| t).count() as u64;
    if truth_total == 0 {
        return (1.0, 1.0, 0.0);
    }
    let (min, max) = values
        .iter()
        .filter(|v| v.is_finite())
        .fold((f32::INFINITY, f32::NEG_INFINITY), |(lo, hi), &v| {
            (lo.min(v), hi.max(v))
        });
    if min > max {
        return (0.0, 1.0, 0.0);
    }
    let all_integer = values
        .iter()
        .filter(|v| v.is_finite())
        .all(|v| v.fract() == 0.0);
    let span = max as f64 - min as f64;
    let integer_bins = all_integer && span < INTERVAL_BINS as f64;
    let (bins, width) = if integer_bins {
        (span as usize + 1, 1.0f64)
    } else if span == 0.0 {
        (1, 1.0)
    } else {
        (INTERVAL_BINS, span / INTERVAL_BINS as f64)
    };
    let bin_of = |v: f32| (((v as f64 - min as f64) / width) as usize).min(bins - 1);

    let mut all = vec![0u64; bins];
    let mut hit = vec![0u64; bins];
    for (&v, &t) in values.iter().zip(truth) {
        if v.is_finite() {
            let b = bin_of(v);
            all[b] += 1;
            hit[b] += t as u64;
        }
    }
    // Prefix sums: counts in bins [i, j] are P[j + 1] - P[i].
    let prefix = |h: &[u64]| {
        std::iter::once(0)
            .chain(h.iter().scan(0u64, |acc, &x| {
                *acc += x;
                Some(*acc)
            }))
            .collect::<Vec<u64>>()
    };
    let (p_all, p_hit) = (prefix(&all), prefix(&hit));

    let mut best = (0.0f64, 0usize, 0usize);
    for i in 0..bins {
        for j in i..bins {
            let tp = p_hit[j + 1] - p_hit[i];
            let predicted = p_all[j + 1] - p_all[i];
            let d = 2.0 * tp as f64 / (predicted + truth_total) as f64;
            if d > best.0 {
                best = (d, i, j);
            }
        }
    }
    let (d, i, j) = best;
    if d == 0.0 {
        // No finite value of the truth: every interval scores 0.
        return (0.0, 1.0, 0.0);
    }
    if integer_bins {
        (d, min + i as f32, min + j as f32)
    } else {
        let edge = |k: usize| (min as f64 + k as f64 * width) as f32;
        let hi = if j + 1 == bins { max } else { edge(j + 1) };
        (d, edge(i), hi)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn mask(s: &str) -> Vec<bool> {
        s.chars().map(|c| c == '1').collect()
    }

    #[test]
    fn confusion_counts_by_hand() {
        let c = Confusion::from_masks(&mask("110010"), &mask("100110"));
        assert_eq!(
            c,
            Confusion {
                tp: 2,
                fp: 1,
                tn: 2,
                fn_: 1
            }
        );
        assert_eq!(c.precision(), 2.0 / 3.0);
        assert_eq!(c.recall(), 2.0 / 3.0);
        assert_eq!(c.accuracy(), 4.0 / 6.0);
        assert_eq!(c.dice(), 4.0 / 6.0);
        assert_eq!(c.jaccard(), 0.5);
        assert_eq!(dice(&mask("110010"), &mask("100110")), 4.0 / 6.0);
    }

    #[test]
    fn empty_masks_follow_the_conventions() {
        assert_eq!(dice(&[], &[]), 1.0);
        assert_eq!(dice(&mask("000"), &mask("000")), 1.0);
        assert_eq!(dice(&mask("010"), &mask("000")), 0.0);
        assert_eq!(dice(&mask("000"), &mask("001")), 0.0);
        let c = Confusion::from_masks(&mask("000"), &mask("001"));
        assert_eq!(c.precision(), 1.0);
        assert_eq!(c.recall(), 0.0);
        assert_eq!(Confusion::default().accuracy(), 1.0);
    }

    #[test]
    fn dice_of_identical_and_disjoint_masks() {
        assert_eq!(dice(&mask("10110"), &mask("10110")), 1.0);
        assert_eq!(dice(&mask("10100"), &mask("01011")), 0.0);
    }

    #[test]
    #[should_panic(expected = "differ in length")]
    fn length_mismatch_panics() {
        dice(&mask("10"), &mask("101"));
    }

    #[test]
    fn certainty_threshold_is_inclusive_and_drops_nan() {
        let m = certainty_to_mask(&[0.2, 0.5, 0.9, f32::NAN], 0.5);
        assert_eq!(m, vec![false, true, true, false]);
    }

    #[test]
    fn best_interval_finds_the_known_optimum() {
        // Truth is exactly the values 3..=5 except one 4 that is not; the
        // interval [3, 5] has tp 5, fp 1, fn 0 → Dice 10/11, and no other
        // interval does better (dropping a value loses ≥ 1 tp per fp removed).
        let values = [1.0, 2.0, 3.0, 3.0, 4.0, 4.0, 5.0, 6.0, 7.0, 4.0];
        let truth = mask("0011111000");
        let (d, lo, hi) = best_interval_dice(&values, &truth);
        assert_eq!((lo, hi), (3.0, 5.0));
        assert!((d - 10.0 / 11.0).abs() < 1e-12, "dice {d}");
        // The reported interval reproduces the reported Dice.
        let pred: Vec<bool> = values.iter().map(|&v| lo <= v && v <= hi).collect();
        assert_eq!(dice(&pred, &truth), d);
    }

    #[test]
    fn best_interval_on_separable_floats_is_perfect() {
        // Truth is values in [0.4, 0.6); neighbouring values are 0.01 apart,
        // about ten of the 1024 bins over the range of 1.0, so a run of whole
        // bins separates them perfectly.
        let values: Vec<f32> = (0..=100).map(|i| i as f32 / 100.0 + 0.001).collect();
        let truth: Vec<bool> = values.iter().map(|&v| (0.4..0.6).contains(&v)).collect();
        let (d, lo, hi) = best_interval_dice(&values, &truth);
        assert_eq!(d, 1.0);
        let pred: Vec<bool> = values.iter().map(|&v| lo <= v && v < hi).collect();
        assert_eq!(pred, truth, "interval [{lo}, {hi})");
    }

    #[test]
    fn best_interval_cannot_split_identical_values() {
        // Two classes with identical values: the best is taking everything,
        // Dice 2·2/(4 + 2) = 2/3.
        let (d, _, _) = best_interval_dice(&[5.0; 4], &mask("1100"));
        assert!((d - 2.0 / 3.0).abs() < 1e-12);
    }

    #[test]
    fn best_interval_edge_cases() {
        let (d, lo, hi) = best_interval_dice(&[1.0, 2.0], &mask("00"));
        assert_eq!(d, 1.0);
        assert!(lo > hi);
        let (d, lo, hi) = best_interval_dice(&[f32::NAN, f32::INFINITY], &mask("10"));
        assert_eq!(d, 0.0);
        assert!(lo > hi);
        // The truth voxel is NaN: no interval can reach it.
        let (d, _, _) = best_interval_dice(&[f32::NAN, 1.0], &mask("10"));
        assert_eq!(d, 0.0);
        // Non-finite values never enter the interval.
        let (d, _, _) = best_interval_dice(&[1.0, f32::NAN, 3.0], &mask("101"));
        assert_eq!(d, 1.0);
        assert_eq!(best_interval_dice(&[], &[]).0, 1.0);
    }
}
