//! The 3-D view's worker thread: our [`RayCaster`] rendering offscreen.
//!
//! The worker owns its own headless [`GpuContext`] (a second logical device
//! on the same adapter). The finished [`crate::gpu::Frame`] (RGBA8,
//! premultiplied) goes back to the UI thread
//! and is uploaded as an egui texture, i.e. one CPU round trip per rendered
//! frame. Requests are "latest wins": the UI posts the view it wants every
//! frame and the worker renders the newest one when it is free.
//!
//! PRE re-runs [`GpuClassifier`]'s compute pass when a material's model
//! generation changes, at most every [`PRE_RECLASSIFY_INTERVAL`]; POST passes
//! the newest weights to every render.

use std::collections::HashMap;
use std::sync::{Arc, Condvar, Mutex};
use std::thread::JoinHandle;
use std::time::{Duration, Instant};

use crate::app::RenderMode;
use crate::classify::model::AnyClassifier;
use crate::classify::region::ClippedCertainty;
use crate::features::FeatureSpec;
use crate::gpu::progressive::{Level, LEVELS};
use crate::gpu::raycast::BRICK_VOXELS;
use crate::gpu::{
    BrickRanges, FullBricks, GpuClassifier, GpuClassifyOptions, GpuContext, GpuOptions, Image3d,
    Material, Occupancy, PipelineWait, PostOccupancy, RayCaster, RenderError, RenderSettings,
    WeightSource,
};
use crate::volume::Volume;

/// Brick side of the CPU classification restricted to what the cutting
/// planes keep (voxels).
const CLIP_BRICK_VOXELS: usize = 16;

/// Shortest time between two PRE compute passes while the weights change.
pub const PRE_RECLASSIFY_INTERVAL: Duration = Duration::from_millis(300);

/// One material as the 3-D view needs it.
#[derive(Clone)]
pub struct MaterialView {
    /// The app's material number (caches certainty images by it).
    pub key: u8,
    pub material: Material,
    pub classifier: Arc<AnyClassifier>,
    pub spec: Arc<FeatureSpec>,
    pub model_generation: u64,
}

/// What the UI wants rendered.
#[derive(Clone)]
pub struct Request {
    pub settings: RenderSettings,
    pub mode: RenderMode,
    /// Render PRE and POST side by side.
    pub compare: bool,
    pub materials: Vec<MaterialView>,
    /// The progressive level `settings` were reduced to (gpu::progressive);
    /// both halves of a compare use it.
    pub level: Level,
    /// Nothing is shown yet: `materials` holds an untrained stand-in of the
    /// model training will make, and the worker only queues the POST
    /// pipelines that model will need (`Worker::prewarm`), so that the
    /// first PRE|POST compare does not wait seconds for them.
    pub warm_only: bool,
}

impl Request {
    /// Cheap identity of what the request would draw (to skip re-renders).
    pub(crate) fn signature(&self) -> String {
        let mats: Vec<_> = self
            .materials
            .iter()
            .map(|m| (m.key, m.model_generation, format!("{:?}", m.material)))
            .collect();
        format!(
            "{:?}|{:?}|{}|{:?}|{}",
            self.settings, self.mode, self.compare, mats, self.warm_only
        )
    }
}

/// A finished render.
pub struct Rendered {
    /// PRE and/or POST frames, in that order (compare mode: both).
    pub frames: Vec<(RenderMode, crate::gpu::Frame)>,
    /// Wall time of the whole request (classify + renders), ms.
    pub total_ms: f64,
    /// Wall time of the PRE compute pass when one ran, ms.
    pub classify_ms: Option<f64>,
    pub error: Option<String>,
    /// When the request was posted (latency measurements).
    pub requested_at: Instant,
    /// The request's progressive level.
    pub level: Level,
    /// Ray-casting pipelines building in the background after this job:
    /// meanwhile a reduced level draws with the full level's ray step.
    pub pipelines_building: usize,
    /// A mode asked for is missing (a compare's POST while its pipeline
    /// builds); it follows once built.
    pub partial: bool,
}

#[derive(Default)]
struct Shared {
    request: Option<(Request, Instant)>,
    result: Option<Rendered>,
    shutdown: bool,
    busy: bool,
    adapter: String,
    gpu_bytes: usize,
    /// POST's feature-bank images for the last request's first material
    /// (0 without a bank), and the device's largest device-local heap.
    post_bank_bytes: u64,
    gpu_budget_bytes: u64,
    /// The worker context's validation log (tests count its messages too).
    validation: Option<Arc<crate::gpu::ValidationLog>>,
    /// Requests rendered so far.
    rendered: u64,
    /// The last request lacked a mode and is redone once its pipeline is
    /// built: not idle yet.
    awaiting_pipeline: bool,
}

pub struct View3d {
    shared: Arc<(Mutex<Shared>, Condvar)>,
    thread: Option<JoinHandle<()>>,
    last_signature: String,
}

impl View3d {
    /// Starts the worker; it creates its GPU context and uploads `volume`.
    /// Errors (no Vulkan) come back as a [`Rendered::error`].
    pub fn start(volume: Arc<Volume>, validation: bool) -> View3d {
        let shared = Arc::new((Mutex::new(Shared::default()), Condvar::new()));
        let worker_shared = Arc::clone(&shared);
        let thread = match std::thread::Builder::new()
            .name("volpaint 3-D view".into())
            .spawn(move || worker(worker_shared, volume, validation))
        {
            Ok(thread) => Some(thread),
            Err(e) => {
                if let Ok(mut s) = shared.0.lock() {
                    s.result = Some(Rendered {
                        frames: Vec::new(),
                        total_ms: 0.0,
                        classify_ms: None,
                        error: Some(format!("3-D view unavailable: no worker thread ({e})")),
                        requested_at: Instant::now(),
                        level: LEVELS[0],
                        pipelines_building: 0,
                        partial: false,
                    });
                }
                None
            }
        };
        View3d {
            shared,
            thread,
            last_signature: String::new(),
        }
    }

    /// Posts the view wanted now; ignored when identical to the last one.
    pub fn request(&mut self, request: Request) {
        let signature = request.signature();
        if signature == self.last_signature {
            return;
        }
        self.last_signature = signature;
        let (lock, cv) = &*self.shared;
        if let Ok(mut s) = lock.lock() {
            s.request = Some((request, Instant::now()));
            cv.notify_all();
        }
    }

    /// Forces the next identical request to render again.
    pub fn invalidate(&mut self) {
        self.last_signature.clear();
    }

    /// Takes the newest finished render, if one arrived since the last call.
    pub fn take_result(&self) -> Option<Rendered> {
        self.shared.0.lock().ok().and_then(|mut s| s.result.take())
    }

    /// Whether a finished render waits to be taken.
    pub fn has_result(&self) -> bool {
        self.shared
            .0
            .lock()
            .map(|s| s.result.is_some())
            .unwrap_or(false)
    }

    /// Whether a request is pending or rendering.
    pub fn busy(&self) -> bool {
        self.shared
            .0
            .lock()
            .map(|s| s.busy || s.request.is_some())
            .unwrap_or(false)
    }

    /// The worker context's validation log, once it exists.
    pub fn validation_log(&self) -> Option<Arc<crate::gpu::ValidationLog>> {
        self.shared.0.lock().ok().and_then(|s| s.validation.clone())
    }

    /// Whether the worker has started (or failed to) and has nothing left
    /// to do: the last request is rendered.
    pub fn idle(&self) -> bool {
        self.shared
            .0
            .lock()
            .map(|s| {
                !s.busy
                    && !s.awaiting_pipeline
                    && s.request.is_none()
                    && (s.rendered > 0 || s.result.is_some() || !s.adapter.is_empty())
            })
            .unwrap_or(true)
    }

    /// GPU memory POST would add for the shown bank model, and what the
    /// device holds (for the PRE/POST choice).
    pub fn post_memory(&self) -> (u64, u64) {
        self.shared
            .0
            .lock()
            .map(|s| (s.post_bank_bytes, s.gpu_budget_bytes))
            .unwrap_or_default()
    }

    /// The worker's adapter name and GPU bytes of its volume textures.
    pub fn gpu_info(&self) -> (String, usize) {
        self.shared
            .0
            .lock()
            .map(|s| (s.adapter.clone(), s.gpu_bytes))
            .unwrap_or_default()
    }
}

impl Drop for View3d {
    fn drop(&mut self) {
        if let Ok(mut s) = self.shared.0.lock() {
            s.shutdown = true;
            self.shared.1.notify_all();
        }
        if let Some(thread) = self.thread.take() {
            // The worker finishes its current render (bounded) and exits;
            // its GPU objects are destroyed on its own thread, in order.
            let _ = thread.join();
        }
    }
}

struct Worker {
    caster: RayCaster,
    classifier: GpuClassifier,
    /// PRE certainty image per material key, with its model generation.
    certainty: HashMap<u8, (u64, Image3d)>,
    /// The occupancy grid's bounds of the certainty images classified on
    /// the CPU (a byte per brick), with the image's contents version: the
    /// grid is assembled from them at once instead of by a compute pass.
    host_bounds: HashMap<u8, (u64, Vec<u8>)>,
    /// The certainty classified on the CPU per material key, where the
    /// cutting planes show it.
    host_certainty: HashMap<u8, ClippedCertainty>,
    last_classify: Option<Instant>,
    /// PRE empty-space skipping: the brick grid and the contents versions
    /// of the certainty images it was built from, in request order.
    occupancy: Option<(Vec<u64>, Occupancy)>,
    /// The images the previous PRE frame showed: a compute-pass grid is
    /// built when the same images are shown twice (a still or orbiting
    /// view), not for the first frame after each retraining, whose grid
    /// might never be reused; a grid from host values is built at once.
    last_pre: Vec<u64>,
    /// 1 when the classifier shares the ray caster's volume image, else 2.
    volume_copies: usize,
    /// The shown volume (CPU copy): POST's brick ranges are computed from it.
    volume: Arc<Volume>,
    /// POST empty-space skipping: the volume's per-brick feature ranges
    /// (built on the first POST frame, once per volume) ...
    post_ranges: Option<BrickRanges>,
    /// ... and the certified certainty bounds of the models shown
    /// ((material key, model generation) in request order).
    post_occupancy: Option<(Vec<(u8, u64)>, PostOccupancy)>,
}

fn worker(shared: Arc<(Mutex<Shared>, Condvar)>, volume: Arc<Volume>, validation: bool) {
    let (lock, cv) = &*shared;
    // Before the context exists: its rasteriser threads (lavapipe) inherit
    // the lower priority, so a long ray cast or compute pass never takes a
    // core from the UI thread.
    crate::app::priority::lower_current_thread_priority();
    let started = (|| -> Result<Worker, String> {
        let ctx = GpuContext::new(&GpuOptions {
            validation,
            adapter: None,
            ..Default::default()
        })
        .map_err(|e| e.to_string())?;
        let mut caster = RayCaster::new(&ctx).map_err(|e| e.to_string())?;
        caster.upload_volume(&volume).map_err(|e| e.to_string())?;
        // While the user paints the first strokes, not after the first:
        // PRE is the default mode and shades; a CPU driver's PRE packs the
        // certainty on the host (render_pre below).
        caster
            .prepare_shading(ctx.adapter().is_cpu())
            .map_err(|e| e.to_string())?;
        // The classifier reads the ray caster's copy (one upload, one copy
        // in GPU memory) when the caster's texel format serves it.
        let mut classifier = GpuClassifier::new(&ctx);
        let mut volume_copies = 1;
        match caster.shared_volume() {
            Some(shared) => classifier.use_volume(&shared).map_err(|e| e.to_string())?,
            None => {
                classifier.upload(&volume).map_err(|e| e.to_string())?;
                volume_copies = 2;
            }
        }
        Ok(Worker {
            caster,
            classifier,
            volume_copies,
            volume: Arc::clone(&volume),
            certainty: HashMap::new(),
            host_bounds: HashMap::new(),
            host_certainty: HashMap::new(),
            occupancy: None,
            last_pre: Vec::new(),
            post_ranges: None,
            post_occupancy: None,
            last_classify: None,
        })
    })();
    let mut worker = match started {
        Ok(w) => {
            if let Ok(mut s) = lock.lock() {
                s.adapter = w.caster.context().adapter().name.clone();
                s.validation = Some(Arc::clone(w.caster.context().validation_log()));
                s.gpu_bytes = w.volume_copies * w.caster.volume_bytes();
            }
            w
        }
        Err(e) => {
            if let Ok(mut s) = lock.lock() {
                s.result = Some(Rendered {
                    frames: Vec::new(),
                    total_ms: 0.0,
                    classify_ms: None,
                    error: Some(format!("3-D view unavailable: {e}")),
                    requested_at: Instant::now(),
                    level: LEVELS[0],
                    pipelines_building: 0,
                    partial: false,
                });
            }
            return;
        }
    };
    // A PRE render that used stale certainty (rate limit) is redone later;
    // a compare that lacked POST (its pipeline building) once that is built.
    let mut retry: Option<(Request, Instant)> = None;
    // (the job, and how many pipelines were building after it: one
    // finishing may be the one it lacked).
    let mut awaiting: Option<((Request, Instant), usize)> = None;
    loop {
        let job = {
            let Ok(mut s) = lock.lock() else { return };
            loop {
                if s.shutdown {
                    return;
                }
                if let Some(job) = s.request.take() {
                    s.busy = true;
                    awaiting = None;
                    s.awaiting_pipeline = false;
                    break job;
                }
                if let Some(r) = retry.take() {
                    s.busy = true;
                    break r;
                }
                let building = worker.caster.pipelines_building();
                if awaiting.as_ref().is_some_and(|(_, was)| building < *was) {
                    if let Some((r, _)) = awaiting.take() {
                        s.busy = true;
                        s.awaiting_pipeline = false;
                        break r;
                    }
                }
                s = match cv.wait_timeout(s, Duration::from_millis(100)) {
                    Ok((s, _)) => s,
                    Err(_) => return,
                };
            }
        };
        let (request, requested_at) = job;
        if request.warm_only {
            worker.prewarm(&request);
            if let Ok(mut s) = lock.lock() {
                s.busy = false;
            }
            continue;
        }
        let (
            rendered,
            Redo {
                stale,
                lacked_pipeline,
            },
        ) = worker.render(&request, requested_at);
        for (mode, f) in &rendered.frames {
            tracing::debug!(
                "3-D {mode:?} {}x{} {}: waited {:.1} ms, classify {:.1} ms, render call {:.1} ms (draw {:.1} ms GPU), job {:.1} ms",
                f.width,
                f.height,
                rendered.level.index,
                (Instant::now() - requested_at).as_secs_f64() * 1e3 - rendered.total_ms,
                rendered.classify_ms.unwrap_or(0.0),
                f.wall_s * 1e3,
                f.gpu_s.unwrap_or(0.0) * 1e3,
                rendered.total_ms
            );
        }
        let post_bank_bytes = request
            .materials
            .first()
            .map_or(0, |m| worker.caster.planned_bank_bytes(&m.spec) as u64);
        let warm_from = (request.level.index == 0 && !stale).then(|| request.clone());
        if stale {
            retry = Some((request, requested_at));
        } else if lacked_pipeline {
            awaiting = Some(((request, requested_at), rendered.pipelines_building));
        }
        let Ok(mut s) = lock.lock() else { return };
        s.busy = false;
        s.rendered += 1;
        s.awaiting_pipeline = awaiting.is_some();
        s.gpu_bytes = 2 * worker.caster.volume_bytes()
            + worker.caster.normals_bytes()
            + worker.caster.neighbourhood_bytes()
            + worker.classifier.bank_bytes() as usize
            + worker.caster.bank_bytes()
            + worker
                .certainty
                .values()
                .map(|(_, i)| i.byte_len())
                .sum::<usize>();
        s.post_bank_bytes = post_bank_bytes;
        s.gpu_budget_bytes = worker.caster.context().adapter().device_local_heap_bytes;
        s.result = Some(rendered);
        drop(s);
        if let Some(full) = warm_from {
            worker.warm_reduced_levels(&full, lock);
        }
    }
}

/// A side of the tiny frames that build a level's pipelines.
const WARM_FRAME_PX: u32 = 8;

/// `base` as a tiny frame at the first level of each ray step (a
/// specialization per step) that `levels` has, skipping `done` steps.
fn tiny_frame_per_step(base: &Request, levels: &[Level], mut done: Vec<f32>) -> Vec<Request> {
    let mut tiny = Vec::new();
    for level in levels {
        if done.contains(&level.step_factor) {
            continue;
        }
        done.push(level.step_factor);
        let mut settings = level.apply(&base.settings);
        settings.width = WARM_FRAME_PX;
        settings.height = WARM_FRAME_PX;
        tiny.push(Request {
            settings,
            level: *level,
            ..base.clone()
        });
    }
    tiny
}

impl Worker {
    /// After a full frame, while nothing else is asked for: one tiny frame
    /// at each other ray step of the progressive levels, which queues
    /// their pipelines on the caster's builder thread before the first
    /// drag needs them (a POST pipeline takes seconds to build on
    /// lavapipe). Cheap: nothing waits for the builds.
    fn warm_reduced_levels(&mut self, full: &Request, lock: &Mutex<Shared>) {
        for warm in tiny_frame_per_step(full, &LEVELS[1..], vec![LEVELS[0].step_factor]) {
            if lock
                .lock()
                .map_or(true, |s| s.request.is_some() || s.shutdown)
            {
                return;
            }
            let started = Instant::now();
            let (rendered, _) = self.render(&warm, started);
            tracing::debug!(
                "3-D: warmed the {} pipelines in {:.0} ms ({} building){}",
                warm.level.label(),
                rendered.total_ms,
                rendered.pipelines_building,
                rendered
                    .error
                    .map(|e| format!(" ({e})"))
                    .unwrap_or_default()
            );
        }
    }

    /// Queues the POST pipelines of `request`'s stand-in model at every ray
    /// step of the progressive levels (tiny frames; nothing waits, nothing
    /// is shown). Already built, each costs a tiny frame.
    fn prewarm(&mut self, request: &Request) {
        self.caster.set_pipeline_wait(PipelineWait::Background);
        for warm in tiny_frame_per_step(request, &LEVELS, Vec::new()) {
            match self.render_post(&warm) {
                Ok(_) | Err(ViewError::Building) => {}
                Err(e) => tracing::debug!("3-D: no POST pipeline to prewarm ({e})"),
            }
        }
        self.caster.set_pipeline_wait(PipelineWait::Build);
        tracing::debug!(
            "3-D: POST pipelines prewarmed ({} building)",
            self.caster.pipelines_building()
        );
    }

    /// Renders `request`, and says whether and when to render it again.
    fn render(&mut self, request: &Request, requested_at: Instant) -> (Rendered, Redo) {
        let start = Instant::now();
        let mut frames = Vec::new();
        let mut error = None;
        let mut classify_ms = None;
        let mut stale = false;
        let mut lacked_pipeline = false;
        let modes: &[RenderMode] = if request.compare {
            &[RenderMode::Pre, RenderMode::Post]
        } else if request.mode == RenderMode::Pre {
            &[RenderMode::Pre]
        } else {
            &[RenderMode::Post]
        };
        // A reduced level never waits seconds for its pipeline (a ray step
        // of its own is a specialization): it is queued on the caster's
        // builder thread and the frame takes the full level's step, whose
        // pipeline the full frames before built. A compare draws PRE while
        // POST's pipeline builds, and POST once it is built (BENCHMARKS.md
        // "Compare while orbiting").
        let reduced = request.level.index > 0;
        for &mode in modes {
            let may_lack = request.compare && mode == RenderMode::Post;
            let wait = |background: bool| {
                if background {
                    PipelineWait::Background
                } else {
                    PipelineWait::Build
                }
            };
            self.caster.set_pipeline_wait(wait(reduced || may_lack));
            let mut result = self.render_mode(mode, request, &mut classify_ms, &mut stale);
            if reduced && matches!(result, Err(ViewError::Building)) {
                let full_step = Request {
                    settings: RenderSettings {
                        step_voxels: request.settings.step_voxels / request.level.step_factor,
                        ..request.settings.clone()
                    },
                    ..request.clone()
                };
                self.caster.set_pipeline_wait(wait(may_lack));
                result = self.render_mode(mode, &full_step, &mut classify_ms, &mut stale);
            }
            self.caster.set_pipeline_wait(PipelineWait::Build);
            match result {
                Ok(Some(frame)) => frames.push((mode, frame)),
                Ok(None) => {}
                Err(ViewError::Building) => lacked_pipeline = true,
                Err(e) => error = Some(e.to_string()),
            }
        }
        (
            Rendered {
                frames,
                total_ms: start.elapsed().as_secs_f64() * 1e3,
                classify_ms,
                error,
                requested_at,
                level: request.level,
                pipelines_building: self.caster.pipelines_building(),
                partial: lacked_pipeline,
            },
            Redo {
                stale,
                lacked_pipeline,
            },
        )
    }

    fn render_mode(
        &mut self,
        mode: RenderMode,
        request: &Request,
        classify_ms: &mut Option<f64>,
        stale: &mut bool,
    ) -> Result<Option<crate::gpu::Frame>, ViewError> {
        match mode {
            RenderMode::Pre => self.render_pre(request, classify_ms, stale),
            RenderMode::Post => self.render_post(request),
        }
    }

    fn render_pre(
        &mut self,
        request: &Request,
        classify_ms: &mut Option<f64>,
        stale: &mut bool,
    ) -> Result<Option<crate::gpu::Frame>, ViewError> {
        if request.materials.is_empty() {
            return Ok(None);
        }
        self.certainty
            .retain(|key, _| request.materials.iter().any(|m| m.key == *key));
        self.host_bounds
            .retain(|key, _| request.materials.iter().any(|m| m.key == *key));
        self.host_certainty
            .retain(|key, _| request.materials.iter().any(|m| m.key == *key));
        let may_classify = self
            .last_classify
            .is_none_or(|t| t.elapsed() >= PRE_RECLASSIFY_INTERVAL);
        let mut ran = false;
        let planes = &request.settings.planes;
        let spacing_mm = self.volume.spacing_mm();
        for (index, m) in request.materials.iter().enumerate() {
            // On a CPU Vulkan driver (lavapipe) every model classifies on
            // the CPU and the certainty is uploaded, as `classify --device
            // auto` does: the driver runs the same shaders on the same cores
            // several times slower (BENCHMARKS.md, "Stroke to 3-D on
            // Colin27"), and a bank model's planes are in the process-wide
            // cache already (training filtered them). So does a bank the
            // GPU path cannot bind. On a GPU the bank is filtered there once
            // per spec (GpuClassifier keeps its images) and reclassifying
            // after training is one dispatch.
            let on_cpu = self.classifier.context().adapter().is_cpu()
                || (m.spec.bank.is_some() && crate::gpu::bank::fits_gpu(&m.spec).is_err());
            let current = self
                .certainty
                .get(&m.key)
                .is_some_and(|(g, _)| *g == m.model_generation);
            let missing = !self.certainty.contains_key(&m.key);
            // On the CPU only the bricks the cutting planes keep are
            // classified: a plane that moves may uncover others.
            let uncovered = on_cpu
                && current
                && self
                    .host_certainty
                    .get(&m.key)
                    .is_some_and(|c| c.needs_update(m.model_generation, spacing_mm, planes));
            if current && !uncovered {
                continue;
            }
            if !current && !may_classify && !missing {
                *stale = true;
                continue;
            }
            let t = Instant::now();
            let image = if on_cpu {
                let dims = self.volume.dims();
                let clipped = self
                    .host_certainty
                    .entry(m.key)
                    .or_insert_with(|| ClippedCertainty::new(dims, CLIP_BRICK_VOXELS));
                clipped
                    .update(
                        m.classifier.as_classifier(),
                        &m.spec,
                        &self.volume,
                        m.model_generation,
                        planes,
                    )
                    .map_err(|e| e.to_string())?;
                let values = clipped.values();
                let image = self
                    .caster
                    .upload_certainty(values)
                    .map_err(|e| e.to_string())?;
                let bounds = self
                    .caster
                    .certainty_brick_bounds(values)
                    .map_err(|e| e.to_string())?;
                // The shaded path fetches the first material's certainty
                // from the shading texture: packed here on the host rather
                // than by a compute pass at the draw.
                if index == 0 && request.settings.shading.enabled {
                    self.caster
                        .pack_certainty_from_host(&image, values)
                        .map_err(|e| e.to_string())?;
                }
                self.host_bounds
                    .insert(m.key, (image.contents_version(), bounds));
                image
            } else {
                self.host_bounds.remove(&m.key);
                self.classifier
                    .classify_to_image(&m.classifier, &m.spec, &GpuClassifyOptions::default())
                    .map_err(|e| e.to_string())?
                    .image
            };
            *classify_ms = Some(classify_ms.unwrap_or(0.0) + t.elapsed().as_secs_f64() * 1e3);
            self.certainty.insert(m.key, (m.model_generation, image));
            ran = true;
        }
        if ran {
            self.last_classify = Some(Instant::now());
        }
        let keys: Vec<u8> = request.materials.iter().map(|m| m.key).collect();
        let materials: Vec<Material> = request.materials.iter().map(|m| m.material).collect();
        // Disjoint &mut borrows of the cached images, in request order.
        let mut images: Vec<&mut Image3d> = Vec::new();
        let mut cache: Vec<(&u8, &mut (u64, Image3d))> = self.certainty.iter_mut().collect();
        for key in &keys {
            let at = cache
                .iter()
                .position(|(k, _)| *k == key)
                .ok_or_else(|| "internal: certainty image missing".to_string())?;
            images.push(&mut cache.swap_remove(at).1 .1);
        }
        let shown: Vec<u64> = images.iter().map(|i| i.contents_version()).collect();
        if self.occupancy.as_ref().is_some_and(|(of, _)| *of != shown) {
            self.occupancy = None;
        }
        let host: Option<Vec<&[u8]>> = keys
            .iter()
            .zip(&shown)
            .map(|(key, version)| {
                self.host_bounds
                    .get(key)
                    .filter(|(v, _)| v == version)
                    .map(|(_, bounds)| bounds.as_slice())
            })
            .collect();
        if self.occupancy.is_none() {
            let grid = match host {
                Some(bounds) => Some(self.caster.occupancy_from_bounds(&bounds)),
                None if shown == self.last_pre => Some(self.caster.build_occupancy(&mut images)),
                None => None,
            };
            if let Some(grid) = grid {
                self.occupancy = Some((shown.clone(), grid.map_err(|e| e.to_string())?));
            }
        }
        self.last_pre = shown;
        let occupancy = self.occupancy.as_ref().map(|(_, grid)| grid);
        self.caster
            .render_pre(&mut images, occupancy, &materials, &request.settings)
            .map(Some)
            .map_err(ViewError::from)
    }

    fn render_post(&mut self, request: &Request) -> Result<Option<crate::gpu::Frame>, ViewError> {
        let Some(first) = request.materials.first() else {
            return Ok(None);
        };
        if request
            .materials
            .iter()
            .any(|m| m.spec.names() != first.spec.names())
        {
            return Err(ViewError::Failed(
                "POST needs every shown material to use the same inputs; use PRE".to_string(),
            ));
        }
        let classifiers: Vec<&AnyClassifier> =
            request.materials.iter().map(|m| &*m.classifier).collect();
        let materials: Vec<Material> = request.materials.iter().map(|m| m.material).collect();
        // Certified bounds per weight update (milliseconds); SVMs have none
        // and render without skipping.
        let shown: Vec<(u8, u64)> = request
            .materials
            .iter()
            .map(|m| (m.key, m.model_generation))
            .collect();
        // Certified bounds need MLPs (on the paper's inputs or a bank).
        let all_mlp = classifiers
            .iter()
            .all(|c| matches!(c, AnyClassifier::Mlp(_)));
        if self
            .post_occupancy
            .as_ref()
            .is_some_and(|(of, _)| *of != shown)
            || !all_mlp
        {
            self.post_occupancy = None;
        }
        if all_mlp && self.post_occupancy.is_none() {
            if self.post_ranges.is_none() {
                self.post_ranges =
                    Some(BrickRanges::new(&self.volume, BRICK_VOXELS).map_err(|e| e.to_string())?);
            }
            if let Some(ranges) = &self.post_ranges {
                let grid = self
                    .caster
                    .build_post_occupancy(
                        ranges,
                        &classifiers,
                        &first.spec,
                        FullBricks::NeighbourShading,
                    )
                    .map_err(|e| e.to_string())?;
                self.post_occupancy = Some((shown, grid));
            }
        }
        self.caster
            .render_post_with(
                &classifiers,
                &first.spec,
                &materials,
                &request.settings,
                WeightSource::Auto,
                self.post_occupancy.as_ref().map(|(_, grid)| grid),
            )
            .map(Some)
            .map_err(ViewError::from)
    }
}

/// Why a job is rendered again.
struct Redo {
    /// PRE used a certainty image older than its model (rate-limited): at
    /// once.
    stale: bool,
    /// A mode was left out while its pipeline builds: once nothing builds.
    lacked_pipeline: bool,
}

/// Why a mode drew no frame.
#[derive(Debug)]
enum ViewError {
    /// Its pipeline is building in the background ([`PipelineWait`]).
    Building,
    Failed(String),
}

impl std::fmt::Display for ViewError {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            ViewError::Building => f.write_str("building the ray-casting pipeline"),
            ViewError::Failed(why) => f.write_str(why),
        }
    }
}

impl From<RenderError> for ViewError {
    fn from(e: RenderError) -> Self {
        match e {
            RenderError::PipelineBuilding { .. } => ViewError::Building,
            e => ViewError::Failed(e.to_string()),
        }
    }
}

impl From<String> for ViewError {
    fn from(why: String) -> Self {
        ViewError::Failed(why)
    }
}
