//! `volpaint info`: a volume's header and statistics, or a model's summary.

use std::path::PathBuf;

use anyhow::Result;
use clap::Args;

use super::RawArgs;
use crate::classify::model::ModelFile;

#[derive(Debug, Args)]
pub struct InfoArgs {
    /// A volume (.nii, .nii.gz, .hdr/.img, .mgh, .mgz, .nrrd, .nhdr, .raw,
    /// .zarr) or a model file (.json).
    pub path: PathBuf,
    #[command(flatten)]
    pub raw: RawArgs,
}

pub fn run(args: InfoArgs) -> Result<()> {
    let is_model = args
        .path
        .extension()
        .is_some_and(|e| e.eq_ignore_ascii_case("json"));
    if is_model {
        let model = ModelFile::load(&args.path)?;
        print_model(&model, std::fs::metadata(&args.path)?.len());
        return Ok(());
    }
    let v = match super::load_volume(&args.path, &args.raw) {
        Ok(v) => v,
        // volpaint's own certainty output is 4-D (one channel per material);
        // an MGH file with several frames is read the same way.
        Err(e) => match if crate::volume::mgh::is_mgh_path(&args.path) {
            crate::volume::mgh::read_f32_channels(&args.path)
        } else {
            crate::volume::nifti::read_f32_channels(&args.path)
        } {
            Ok((geometry, channels)) if channels.len() > 1 => {
                return print_channels(&args.path, &geometry, &channels)
            }
            _ => return Err(e),
        },
    };
    let [nx, ny, nz] = v.dims();
    let s = v.spacing_mm();
    println!("volume     {}", args.path.display());
    println!("dims       {nx} x {ny} x {nz} ({} voxels)", v.voxel_count());
    println!("spacing    {} x {} x {} mm", s[0], s[1], s[2]);
    println!("dtype      {:?}, {} channel(s)", v.dtype(), v.channels());
    let m = v.world_from_voxel();
    println!("world_from_voxel:");
    for r in 0..3 {
        let row = m.row(r);
        println!(
            "           [{:10.4} {:10.4} {:10.4} {:10.4}]",
            row.x, row.y, row.z, row.w
        );
    }
    for (c, st) in v.all_stats().iter().enumerate() {
        println!(
            "channel {c}  min {:.6} max {:.6} p01 {:.6} p99 {:.6} mean {:.6} std {:.6}{}",
            st.min,
            st.max,
            st.p01,
            st.p99,
            st.mean,
            st.std,
            if st.non_finite > 0 {
                format!(" ({} non-finite values)", st.non_finite)
            } else {
                String::new()
            }
        );
    }
    Ok(())
}

fn print_model(model: &ModelFile, bytes: u64) {
    println!(
        "model      {} v{} ({bytes} bytes)",
        model.format, model.version
    );
    println!(
        "inputs     {} : {}",
        model.features.len(),
        model.features.names().join(", ")
    );
    if model.features.position_weight != 1.0 {
        println!(
            "position   weighted ×{:.3} beside the bank",
            model.features.position_weight
        );
    }
    let src = &model.provenance.source;
    println!(
        "trained on {:?} voxels, spacing {:?} mm{}",
        src.dims,
        src.spacing_mm,
        src.path
            .as_deref()
            .map(|p| format!(" ({p})"))
            .unwrap_or_default()
    );
    for m in &model.materials {
        println!(
            "material   '{}' label {}: {} ({} in / {} out samples, {:.2} s training)",
            m.name,
            m.label,
            m.classifier.summary(),
            m.samples_in,
            m.samples_out,
            m.training_seconds
        );
    }
}

fn print_channels(
    path: &std::path::Path,
    g: &crate::volume::nifti::NiftiGeometry,
    channels: &[Vec<f32>],
) -> Result<()> {
    let [nx, ny, nz] = g.dims;
    println!(
        "volume     {} (4-D, {} channels)",
        path.display(),
        channels.len()
    );
    println!("dims       {nx} x {ny} x {nz}");
    let s = g.spacing_mm;
    println!("spacing    {} x {} x {} mm", s[0], s[1], s[2]);
    for (c, data) in channels.iter().enumerate() {
        let st = crate::volume::IntensityStats::compute(
            &crate::volume::VoxelData::F32(data.clone()),
            1,
            0,
        );
        println!(
            "channel {c}  min {:.6} max {:.6} p01 {:.6} p99 {:.6} mean {:.6}",
            st.min, st.max, st.p01, st.p99, st.mean
        );
    }
    Ok(())
}
