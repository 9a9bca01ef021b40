//! `volpaint demo`: the main job on the embedded default. Generates the
//! phantom, paints its built-in strokes, trains both learners, classifies the
//! whole volume, scores against the truth next to the best 1-D transfer
//! function, reports timings and writes the certainty volumes.

use crate::paint::phantom_strokes;
use std::path::PathBuf;
use std::time::Instant;

use anyhow::Result;
use clap::Args;

use crate::classify::apply::classify_volume;
use crate::classify::metrics;
use crate::classify::mlp::MlpParams;
use crate::classify::svm::SvmParams;
use crate::classify::train::{train_material, LearnerChoice};
use crate::features::{FeatureSpec, Inputs};
use crate::paint::PaintSession;
use crate::volume::nifti;
use crate::volume::phantom::{self, PhantomParams, Tissue};

#[derive(Debug, Args)]
pub struct DemoArgs {
    /// Folder for the certainty volumes and the phantom.
    #[arg(long, default_value = "volpaint-demo")]
    pub out: PathBuf,
    /// Phantom edge length in voxels.
    #[arg(long, default_value_t = 128)]
    pub size: usize,
    /// Use the RGB ("colour cryosection") phantom.
    #[arg(long)]
    pub rgb: bool,
    /// Run the headless demo even when a display is available.
    #[arg(long)]
    pub headless: bool,
}

/// One learner's result in the demo table.
pub struct DemoRow {
    pub name: String,
    pub samples: usize,
    pub train_s: f64,
    pub classify_s: f64,
    pub dice: f64,
}

pub fn run(args: DemoArgs) -> Result<()> {
    if !args.headless && !args.rgb {
        if crate::viewer::display_available() {
            return super::view_cmd::run_demo_window(args.size);
        }
        println!("no display (DISPLAY is unset): running the headless demo");
    }
    let t = Instant::now();
    let params = PhantomParams {
        size: args.size,
        rgb: args.rgb,
        ..PhantomParams::default()
    };
    let spin = crate::progress::spinner("generating the phantom", true);
    let ph = phantom::generate(&params)?;
    spin.finish_and_clear();
    let v = &ph.volume;
    println!(
        "phantom {}x{}x{} ({}) generated in {:.2} s",
        v.dims()[0],
        v.dims()[1],
        v.dims()[2],
        if args.rgb { "RGB" } else { "scalar" },
        t.elapsed().as_secs_f64()
    );
    let mut paint = PaintSession::for_volume(v);
    for s in &phantom_strokes(&ph) {
        paint.apply(s)?;
    }
    let spec = FeatureSpec::for_volume(v, Inputs::all(v.channels()))?;
    let truth = ph.truth_mask(Tissue::Brain);
    println!(
        "{} built-in strokes, {} painted voxels, {} inputs: {}",
        phantom_strokes(&ph).len(),
        paint.labels().painted_count(),
        spec.len(),
        spec.names().join(", ")
    );

    let learners = [
        ("mlp", LearnerChoice::Mlp(MlpParams::default())),
        ("svm", LearnerChoice::Svm(SvmParams::default())),
    ];
    let mut rows = Vec::new();
    let mut mlp_result = None;
    for (file_tag, learner) in &learners {
        let spin = crate::progress::spinner("training", true);
        let trained = train_material(v, paint.labels(), &spec, 1, learner, None)?;
        spin.finish_and_clear();
        let tc = Instant::now();
        let certainty =
            classify_volume(trained.material.classifier.as_classifier(), &spec, v, true)?;
        let classify_s = tc.elapsed().as_secs_f64();
        let dice = metrics::dice(&metrics::certainty_to_mask(&certainty, 0.5), &truth);
        let file = args.out.join(format!("certainty_{file_tag}.nii.gz"));
        std::fs::create_dir_all(&args.out)?;
        nifti::write_certainty(
            &file,
            v.dims(),
            v.spacing_mm(),
            v.world_from_voxel(),
            &[&certainty],
            nifti::CertaintyDtype::for_path(&file),
        )?;
        if *file_tag == "mlp" {
            mlp_result = Some((trained.material.clone(), certainty.clone()));
        }
        rows.push(DemoRow {
            name: trained.material.classifier.summary(),
            samples: trained.set.len(),
            train_s: trained.material.training_seconds,
            classify_s,
            dice,
        });
    }
    let values: Vec<f32> = if v.channels() == 1 {
        (0..v.voxel_count()).map(|i| v.data().get_f32(i)).collect()
    } else {
        // Luminance: the best a 1-D transfer function on colour data can see.
        (0..v.voxel_count())
            .map(|i| {
                let d = v.data();
                0.299 * d.get_f32(3 * i)
                    + 0.587 * d.get_f32(3 * i + 1)
                    + 0.114 * d.get_f32(3 * i + 2)
            })
            .collect()
    };
    let (best, lo, hi) = metrics::best_interval_dice(&values, &truth);

    println!();
    println!(
        "{:<48} {:>8} {:>9} {:>11} {:>7}",
        "classifier (brain vs rest)", "samples", "train s", "classify s", "Dice"
    );
    for r in &rows {
        println!(
            "{:<48} {:>8} {:>9.3} {:>11.3} {:>7.4}",
            r.name, r.samples, r.train_s, r.classify_s, r.dice
        );
    }
    println!(
        "{:<48} {:>8} {:>9} {:>11} {:>7.4}",
        format!("best single intensity interval [{lo:.1}, {hi:.1}]"),
        "-",
        "-",
        "-",
        best
    );
    nifti::write(&args.out.join("phantom.nii.gz"), v)?;
    println!(
        "\nwrote certainty volumes and phantom.nii.gz to {}",
        args.out.display()
    );
    if let Some((material, certainty)) = mlp_result {
        match render_pngs(v, &spec, &material, &certainty, &args.out) {
            Ok(lines) => lines.iter().for_each(|l| println!("{l}")),
            Err(e) => println!("renderings skipped (needs Vulkan; run tools/setup.sh): {e:#}"),
        }
    }
    Ok(())
}

/// PRE (the CPU certainty, ray cast) and POST (the MLP per ray sample)
/// renderings of the MLP's brain, 512², written as PNG.
fn render_pngs(
    v: &crate::volume::Volume,
    spec: &FeatureSpec,
    material: &crate::classify::model::MaterialModel,
    certainty: &[f32],
    out: &std::path::Path,
) -> Result<Vec<String>> {
    use crate::gpu::raycast::{Material, RayCaster, RenderSettings};
    let ctx = crate::gpu::GpuContext::new(&crate::gpu::GpuOptions {
        validation: false,
        adapter: None,
        ..Default::default()
    })?;
    let mut caster = RayCaster::new(&ctx)?;
    caster.upload_volume(v)?;
    let materials = [Material {
        colour: material.colour,
        max_opacity: 0.5,
        ramp_lo: 0.4,
        ramp_hi: 0.8,
        enabled: true,
    }];
    let settings = RenderSettings::default();
    let mut image = caster.upload_certainty(certainty)?;
    let pre = caster.render_pre(&mut [&mut image], None, &materials, &settings)?;
    let post = caster.render_post(
        &[&material.classifier],
        spec,
        &materials,
        &settings,
        crate::gpu::WeightSource::Auto,
    )?;
    let mut lines = vec![format!("rendered on {}:", ctx.adapter().name)];
    for (name, frame) in [("pre", &pre), ("post", &post)] {
        let path = out.join(format!("render_{name}.png"));
        frame.save_png(&path)?;
        lines.push(format!("  {} ({:.2} s)", path.display(), frame.wall_s));
    }
    Ok(lines)
}
