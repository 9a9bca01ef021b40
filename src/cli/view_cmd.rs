//! `volpaint view`: the desktop viewer (src/viewer).

use std::path::PathBuf;

use anyhow::{bail, Context, Result};
use clap::Args;

use crate::viewer::{self, ViewerOptions};

#[derive(Debug, Args)]
pub struct ViewArgs {
    /// Volume to open (NIfTI, NRRD, Zarr: a pyramid opens at its finest level of at most 256³ voxels); without it the built-in phantom opens.
    pub volume: Option<PathBuf>,
    /// Label volume (NIfTI) painted earlier on this volume.
    #[arg(long)]
    pub labels: Option<PathBuf>,
    /// Model file to apply (its normalisation is checked against the volume).
    #[arg(long)]
    pub model: Option<PathBuf>,
    /// Phantom edge length in voxels (when no volume is given).
    #[arg(long, default_value_t = 128)]
    pub size: usize,
    /// JSON list of actions to replay in the window, one per frame (tests, demos).
    #[arg(long)]
    pub script: Option<PathBuf>,
    /// After the script, write the window's last frame as PNG and exit.
    #[arg(long)]
    pub screenshot: Option<PathBuf>,
    /// Write a JSON report (frames, frame times, validation messages) at exit.
    #[arg(long)]
    pub report: Option<PathBuf>,
    /// Enable the Vulkan validation layer (messages go to the report and the log).
    #[arg(long)]
    pub validation: bool,
    /// Window size in logical pixels.
    #[arg(long, value_parser = super::parse_window_size, default_value = "1280x800")]
    pub window: [u32; 2],
    /// With --script: train in the background as interactively (benchmarks).
    #[arg(long)]
    pub live: bool,
    /// 3-D frame budget while you orbit, paint or retrain, in ms: frames
    /// drop to ½–¼ resolution (and a longer ray step) to meet it, and the
    /// full-quality frame follows once the view is still; 0 = always full.
    #[arg(long, default_value_t = crate::gpu::progressive::DEFAULT_BUDGET_MS)]
    pub budget_ms: f64,
    /// Show the model `volpaint serve-model` publishes at URL (e.g. http://host:7878/model), updated when it changes; read-only.
    #[arg(long, value_name = "URL")]
    pub follow: Option<String>,
}

pub fn run(args: ViewArgs) -> Result<()> {
    let options = ViewerOptions {
        volume: args.volume,
        labels: args.labels,
        model: args.model,
        phantom_size: args.size,
        script: args.script,
        screenshot: args.screenshot,
        report: args.report.clone(),
        validation: args.validation,
        window_size: args.window,
        live_training: args.live,
        budget_ms: Some(args.budget_ms),
        follow: args.follow,
    };
    run_options(options, args.report)
}

/// `volpaint demo` with a display: the viewer on the phantom.
pub fn run_demo_window(size: usize) -> Result<()> {
    run_options(
        ViewerOptions {
            phantom_size: size,
            window_size: [1280, 800],
            ..ViewerOptions::default()
        },
        None,
    )
}

fn run_options(options: ViewerOptions, report: Option<PathBuf>) -> Result<()> {
    let outcome = viewer::run(options)?;
    if let Some(path) = report {
        let json = serde_json::to_string_pretty(&outcome)?;
        std::fs::write(&path, json).with_context(|| format!("writing {}", path.display()))?;
    }
    if outcome.validation_count > 0 {
        bail!(
            "{} Vulkan validation messages (first: {})",
            outcome.validation_count,
            outcome
                .validation_messages
                .first()
                .map_or("", String::as_str)
        );
    }
    Ok(())
}
