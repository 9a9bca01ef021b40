//! The classified slice: certainty of one axis slice, computed on the CPU
//! from that slice's voxels only.

use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::{Arc, Condvar, Mutex, MutexGuard};
use std::thread::JoinHandle;
use std::time::Instant;

use super::state::MaterialId;
use crate::classify::model::AnyClassifier;

use crate::classify::Classifier;
use crate::features::{FeatureError, FeatureSpec, RowExtractor};
use crate::paint::Axis;
use crate::volume::Volume;

/// Voxels per batch: the features of a batch (≤ 24 × 1024 floats) stay in
/// L2 while the classifier runs over them.
const BATCH: usize = 1024;

/// Certainty in [0, 1] of every voxel of one slice, `certainty[v * width + u]`
/// in the slice's (u, v) coordinates (see [`crate::paint::Stroke`]).
#[derive(Debug, Clone, PartialEq)]
pub struct ClassifiedSlice {
    pub axis: Axis,
    pub slice: usize,
    pub width: usize,
    pub height: usize,
    pub certainty: Vec<f32>,
    /// Trainer generation of the model that produced it.
    pub generation: u64,
    pub classify_ms: f64,
}

/// (width, height) of a slice on `axis`: the sizes of its (u, v) axes.
pub fn slice_dims(dims: [usize; 3], axis: Axis) -> (usize, usize) {
    let (u, v) = axis.in_plane();
    (dims[u], dims[v])
}

/// Linear voxel index of slice pixel (u, v) of slice `slice` on `axis`.
pub fn slice_voxel_index(dims: [usize; 3], axis: Axis, slice: usize, u: usize, v: usize) -> usize {
    let mut p = [0usize; 3];
    let (ua, va) = axis.in_plane();
    p[axis.index()] = slice;
    p[ua] = u;
    p[va] = v;
    (p[2] * dims[1] + p[1]) * dims[0] + p[0]
}

/// Classifies one slice from that slice's voxels only. Z and Y slices
/// are whole x-rows, so they go through [`RowExtractor`] (feature-major,
/// vectorised normalisation); an X slice takes one voxel of every row, so its
/// features come from [`FeatureSpec::extract_samples`] in batches (the
/// scalar reference path; same numbers) spread over the rayon pool.
pub fn classify_slice(
    classifier: &dyn Classifier,
    spec: &FeatureSpec,
    volume: &Volume,
    axis: Axis,
    slice: usize,
) -> Result<ClassifiedSlice, FeatureError> {
    let start = Instant::now();
    if classifier.n_inputs() != spec.len() {
        return Err(FeatureError::InvalidSpec(format!(
            "the classifier takes {} inputs, the feature spec defines {}",
            classifier.n_inputs(),
            spec.len()
        )));
    }
    let dims = volume.dims();
    if slice >= dims[axis.index()] {
        return Err(FeatureError::InvalidSpec(format!(
            "slice {slice} on axis {axis:?} is outside the volume (size {})",
            dims[axis.index()]
        )));
    }
    let [nx, ny, nz] = dims;
    let (width, height) = slice_dims(dims, axis);
    let nf = spec.len();
    let mut certainty = vec![0.0f32; width * height];
    match axis {
        Axis::Z => {
            // Rows z·ny .. z·ny + ny, in slice pixel order (v = y, u = x).
            let mut rows = RowExtractor::new(spec, volume)?;
            let mut soa = vec![0.0f32; nf * nx * ny];
            rows.extract_rows_soa(slice * ny, ny, &mut soa);
            classifier.predict_soa(&soa, nx * ny, &mut certainty);
        }
        Axis::Y => {
            // One row per z: slice pixel (u = x, v = z).
            let mut rows = RowExtractor::new(spec, volume)?;
            let mut soa = vec![0.0f32; nf * nx];
            for (z, out) in certainty.chunks_exact_mut(nx).enumerate().take(nz) {
                rows.extract_rows_soa(z * ny + slice, 1, &mut soa);
                classifier.predict_soa(&soa, nx, out);
            }
        }
        Axis::X => {
            use rayon::prelude::*;
            spec.check_volume(volume)?;
            certainty
                .par_chunks_mut(BATCH)
                .enumerate()
                .try_for_each_init(
                    || (Vec::with_capacity(BATCH), vec![0.0f32; nf * BATCH]),
                    |(indices, soa), (b, out)| {
                        indices.clear();
                        indices.extend(
                            (b * BATCH..b * BATCH + out.len()).map(|p| {
                                slice_voxel_index(dims, axis, slice, p % width, p / width)
                            }),
                        );
                        let rows = spec.extract_samples(volume, indices)?;
                        let m = out.len();
                        for (i, row) in rows.chunks_exact(nf).enumerate() {
                            for (f, &x) in row.iter().enumerate() {
                                soa[f * m + i] = x;
                            }
                        }
                        classifier.predict_soa(&soa[..nf * m], m, out);
                        Ok::<(), FeatureError>(())
                    },
                )?;
        }
    }
    Ok(ClassifiedSlice {
        axis,
        slice,
        width,
        height,
        certainty,
        generation: 0,
        classify_ms: start.elapsed().as_secs_f64() * 1e3,
    })
}

/// One request to the slice worker: classify these slices with this model.
pub(crate) struct SliceRequest {
    pub material: MaterialId,
    pub classifier: Arc<AnyClassifier>,
    pub spec: Arc<FeatureSpec>,
    pub generation: u64,
    /// Slice index per axis; None: not wanted.
    pub want: [Option<usize>; 3],
}

/// A finished batch of slices.
pub(crate) struct SliceResult {
    pub material: MaterialId,
    pub slices: Vec<ClassifiedSlice>,
    pub wall_ms: f64,
}

struct SliceShared {
    request: Mutex<Option<SliceRequest>>,
    wake: Condvar,
    done: Mutex<Vec<SliceResult>>,
    /// Requests made / finished (for [`SliceWorker::is_idle`]).
    requested: AtomicU64,
    finished: AtomicU64,
    stop: AtomicBool,
}

/// Classifies slices on its own thread, so a new snapshot or a slice move
/// never costs the UI frame the classification time. Requests merge: a
/// pending request takes the newest model and the union of wanted axes.
pub(crate) struct SliceWorker {
    shared: Arc<SliceShared>,
    thread: Option<JoinHandle<()>>,
}

fn lock<T>(m: &Mutex<T>) -> MutexGuard<'_, T> {
    m.lock().unwrap_or_else(|e| e.into_inner())
}

impl SliceWorker {
    pub(crate) fn new(volume: Arc<Volume>) -> Option<SliceWorker> {
        let shared = Arc::new(SliceShared {
            request: Mutex::new(None),
            wake: Condvar::new(),
            done: Mutex::new(Vec::new()),
            requested: AtomicU64::new(0),
            finished: AtomicU64::new(0),
            stop: AtomicBool::new(false),
        });
        let s = Arc::clone(&shared);
        let thread = std::thread::Builder::new()
            .name("volpaint-slices".into())
            .spawn(move || slice_loop(&s, &volume))
            .map_err(|e| tracing::error!("cannot start the slice thread: {e}"))
            .ok()?;
        Some(SliceWorker {
            shared,
            thread: Some(thread),
        })
    }

    pub(crate) fn request(&self, req: SliceRequest) {
        let mut pending = lock(&self.shared.request);
        let merged = match pending.take() {
            Some(old) if old.material == req.material => {
                let mut want = req.want;
                for (w, o) in want.iter_mut().zip(old.want) {
                    if w.is_none() {
                        *w = o;
                    }
                }
                SliceRequest { want, ..req }
            }
            _ => req,
        };
        *pending = Some(merged);
        self.shared.requested.fetch_add(1, Ordering::SeqCst);
        self.shared.wake.notify_all();
    }

    pub(crate) fn take_results(&self) -> Vec<SliceResult> {
        std::mem::take(&mut *lock(&self.shared.done))
    }

    /// No request pending or in progress.
    pub(crate) fn is_idle(&self) -> bool {
        self.shared.finished.load(Ordering::SeqCst) >= self.shared.requested.load(Ordering::SeqCst)
    }
}

impl Drop for SliceWorker {
    fn drop(&mut self) {
        self.shared.stop.store(true, Ordering::SeqCst);
        {
            let _pending = lock(&self.shared.request);
            self.shared.wake.notify_all();
        }
        if let Some(t) = self.thread.take() {
            if t.join().is_err() {
                tracing::error!("the slice thread panicked");
            }
        }
    }
}

fn slice_loop(shared: &SliceShared, volume: &Volume) {
    super::priority::lower_current_thread_priority();
    loop {
        let (req, count) = {
            let mut pending = lock(&shared.request);
            loop {
                if shared.stop.load(Ordering::SeqCst) {
                    return;
                }
                if pending.is_some() {
                    break;
                }
                pending = shared
                    .wake
                    .wait_timeout(pending, std::time::Duration::from_millis(200))
                    .map(|(g, _)| g)
                    .unwrap_or_else(|e| e.into_inner().0);
            }
            // Every request merged into this one is answered by it.
            (pending.take(), shared.requested.load(Ordering::SeqCst))
        };
        let Some(req) = req else { continue };
        // Cheapest first (Z and Y are whole rows, X one voxel per row), each
        // delivered as soon as it is done, so two slicers update before the
        // third.
        for axis in [Axis::Z, Axis::Y, Axis::X] {
            let Some(slice) = req.want[axis.index()] else {
                continue;
            };
            let start = Instant::now();
            match classify_slice(req.classifier.as_ref(), &req.spec, volume, axis, slice) {
                Ok(mut c) => {
                    c.generation = req.generation;
                    lock(&shared.done).push(SliceResult {
                        material: req.material,
                        slices: vec![c],
                        wall_ms: start.elapsed().as_secs_f64() * 1e3,
                    });
                }
                Err(e) => tracing::warn!("slice classification failed: {e}"),
            }
        }
        shared.finished.fetch_max(count, Ordering::SeqCst);
    }
}

/// The wanted slices of `req`, classified in parallel.
pub(crate) fn classify_wanted(req: &SliceRequest, volume: &Volume) -> Vec<ClassifiedSlice> {
    use rayon::prelude::*;
    Axis::ALL
        .par_iter()
        .filter_map(|&axis| req.want[axis.index()].map(|s| (axis, s)))
        .filter_map(|(axis, s)| {
            classify_slice(req.classifier.as_ref(), &req.spec, volume, axis, s)
                .map_err(|e| tracing::warn!("slice classification failed: {e}"))
                .ok()
                .map(|mut c| {
                    c.generation = req.generation;
                    c
                })
        })
        .collect()
}
