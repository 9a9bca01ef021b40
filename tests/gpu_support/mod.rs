//! Shared set-up for GPU integration tests (`mod gpu_support;`).
//!
//! Tests run on lavapipe (Mesa's CPU Vulkan driver) so they behave the same
//! on every machine: unless `VOLPAINT_REAL_GPU` is set, the loader is pinned
//! to the lavapipe ICD before the first instance is created. Validation is
//! always on and every warning or error fails the test. There is no silent
//! skip: without Vulkan the tests fail with a pointer to tools/setup.sh.
#![allow(dead_code)] // each test binary uses a different subset

use std::io::Write;
use std::sync::{Arc, Mutex, Once, OnceLock};

use volpaint::gpu::{GpuClassifier, GpuContext, GpuOptions, RayCaster, ValidationLog};
use volpaint::volume::Volume;

pub const LAVAPIPE_ICD: &str = "/usr/share/vulkan/icd.d/lvp_icd.x86_64.json";

static ENV: Once = Once::new();
static LOGS: OnceLock<Arc<Mutex<Vec<u8>>>> = OnceLock::new();

/// Pins lavapipe (unless VOLPAINT_REAL_GPU is set) and installs a tracing
/// subscriber whose output is kept for [`logs`] and also printed.
pub fn init() {
    ENV.call_once(|| {
        let pinned = std::env::var_os("VK_DRIVER_FILES").is_some()
            || std::env::var_os("VK_ICD_FILENAMES").is_some();
        if std::env::var_os("VOLPAINT_REAL_GPU").is_none() && !pinned {
            // Runs before any thread of this test binary touches Vulkan
            // (every GPU test goes through this Once first).
            std::env::set_var("VK_DRIVER_FILES", LAVAPIPE_ICD);
        }
        // Commands the tests spawn validate too, and fail on any message.
        std::env::set_var(volpaint::gpu::context::VALIDATION_ENV, "1");
        let buffer = LOGS
            .get_or_init(|| Arc::new(Mutex::new(Vec::new())))
            .clone();
        let _ = tracing_subscriber::fmt()
            .with_env_filter("info")
            .with_ansi(false)
            .with_writer(move || Tee(buffer.clone()))
            .try_init();
    });
}

/// Everything logged through tracing so far (all tests of this binary).
pub fn logs() -> String {
    let buffer = LOGS
        .get()
        .map(|b| b.lock().map(|b| b.clone()).unwrap_or_default());
    String::from_utf8_lossy(&buffer.unwrap_or_default()).into_owned()
}

struct Tee(Arc<Mutex<Vec<u8>>>);

impl Write for Tee {
    fn write(&mut self, bytes: &[u8]) -> std::io::Result<usize> {
        if let Ok(mut buffer) = self.0.lock() {
            buffer.extend_from_slice(bytes);
        }
        // eprint! goes through the test harness's capture.
        eprint!("{}", String::from_utf8_lossy(bytes));
        Ok(bytes.len())
    }

    fn flush(&mut self) -> std::io::Result<()> {
        Ok(())
    }
}

/// A validation-enabled context on lavapipe (or the real GPU, see above).
pub fn context() -> Arc<GpuContext> {
    init();
    let options = GpuOptions {
        validation: true,
        adapter: None,
        ..Default::default()
    };
    let ctx = GpuContext::new(&options).unwrap_or_else(|e| {
        panic!("GPU tests need Vulkan with lavapipe and the validation layer: {e} (run tools/setup.sh)")
    });
    assert!(
        ctx.validation_enabled(),
        "VK_LAYER_KHRONOS_validation is not installed; run tools/setup.sh (vulkan-validationlayers)"
    );
    ctx
}

/// Fails the test if the debug messenger saw any warning or error.
pub fn assert_no_validation_messages(log: &ValidationLog) {
    assert_eq!(
        log.count(),
        0,
        "Vulkan validation messages:\n{}",
        log.messages().join("\n")
    );
}

/// A ray caster with `volume` uploaded and a classifier reading the
/// caster's copy of it (one upload, as the viewer does).
pub fn caster_and_classifier(ctx: &Arc<GpuContext>, volume: &Volume) -> (RayCaster, GpuClassifier) {
    let mut caster = RayCaster::new(ctx).expect("ray caster");
    caster.upload_volume(volume).expect("upload");
    let mut classifier = GpuClassifier::new(ctx);
    classifier
        .use_volume(&caster.shared_volume().expect("a shareable volume texture"))
        .expect("classifier on the caster's volume");
    (caster, classifier)
}
