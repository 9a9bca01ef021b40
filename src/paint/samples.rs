//! Training samples from paint: "in" for the material's own label, "out" for
//! the out label and for every other material's paint.

use rand::SeedableRng;
use rand_pcg::Pcg64Mcg;

use super::{material_label, LabelVolume, PaintError, LABEL_OUT};
use crate::classify::TrainingSet;
use crate::features::FeatureSpec;
use crate::volume::Volume;

/// Fixed seed of the subsampling, so the same paint gives the same set.
const SUBSAMPLE_SEED: u64 = 0x766f_6c70_6169_6e74; // "volpaint"

/// Painted voxels of one material's training set, each list ascending.
#[derive(Debug, Clone, Default, PartialEq, Eq)]
pub struct SampleIndices {
    pub inside: Vec<usize>,
    pub outside: Vec<usize>,
}

impl SampleIndices {
    pub fn len(&self) -> usize {
        self.inside.len() + self.outside.len()
    }
    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }
}

/// The painted voxels for `material` (1 to 254): label `material + 1` is
/// "in"; [`LABEL_OUT`] and every other material's label are "out". With
/// `max_samples`, a larger set is subsampled deterministically and balanced:
/// each class keeps up to half of the budget, a class with fewer samples
/// leaves the rest to the other.
pub fn gather_sample_indices(
    labels: &LabelVolume,
    material: u8,
    max_samples: Option<usize>,
) -> Result<SampleIndices, PaintError> {
    if material == 0 || material == u8::MAX {
        return Err(PaintError::BadMaterial(material));
    }
    let label_in = material_label(material);
    let mut set = SampleIndices::default();
    for (i, &l) in labels.data().iter().enumerate() {
        if l == label_in {
            set.inside.push(i);
        } else if l >= LABEL_OUT {
            // "out" paint, or another material's paint.
            set.outside.push(i);
        }
    }
    if let Some(max) = max_samples {
        set.balanced_subsample(max);
    }
    Ok(set)
}

impl SampleIndices {
    /// Keeps at most `max` samples, deterministically and balanced: each
    /// class keeps up to half of the budget, a class with fewer samples
    /// leaves the rest to the other. A set within the budget is unchanged.
    pub fn balanced_subsample(&mut self, max: usize) {
        if self.len() <= max {
            return;
        }
        let (n_in, n_out) = (self.inside.len(), self.outside.len());
        let take_in = n_in.min((max / 2).max(max.saturating_sub(n_out)));
        let take_out = n_out.min(max - take_in);
        let mut rng = Pcg64Mcg::seed_from_u64(SUBSAMPLE_SEED);
        self.inside = subsample(&self.inside, take_in, &mut rng);
        self.outside = subsample(&self.outside, take_out, &mut rng);
    }
}

/// `k` of `items` chosen uniformly without replacement, in ascending order.
fn subsample(items: &[usize], k: usize, rng: &mut Pcg64Mcg) -> Vec<usize> {
    if k >= items.len() {
        return items.to_vec();
    }
    let mut picked: Vec<usize> = rand::seq::index::sample(rng, items.len(), k)
        .into_iter()
        .map(|j| items[j])
        .collect();
    picked.sort_unstable();
    picked
}

/// The training set for `material` from the paint: features of every "in"
/// and "out" voxel (see [`gather_sample_indices`]) in ascending voxel order.
pub fn gather_samples(
    labels: &LabelVolume,
    vol: &Volume,
    spec: &FeatureSpec,
    material: u8,
    max_samples: Option<usize>,
) -> Result<TrainingSet, PaintError> {
    labels.check_grid(vol)?;
    spec.check_volume(vol)?;
    let set = gather_sample_indices(labels, material, max_samples)?;
    // One list in voxel order (the two classes never share a voxel).
    let mut order: Vec<(usize, bool)> = set
        .inside
        .iter()
        .map(|&i| (i, true))
        .chain(set.outside.iter().map(|&i| (i, false)))
        .collect();
    order.sort_unstable_by_key(|&(i, _)| i);
    let indices: Vec<usize> = order.iter().map(|&(i, _)| i).collect();
    let x = spec.extract_samples(vol, &indices)?;
    Ok(TrainingSet {
        n_features: spec.len(),
        x,
        y: order.iter().map(|&(_, is_in)| is_in as u8).collect(),
    })
}
