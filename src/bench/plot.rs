//! The Pareto plot of a sweep: accuracy against cost (log seconds), one
//! colour per learner and path, the Pareto front as a line. Drawn with
//! plotters into an RGB buffer and encoded with `image` (no system
//! libraries). Text needs a TrueType font: the first of `VOLPAINT_FONT` and
//! a few common system paths that exists is used; without one the plot is
//! drawn without text (and the caller is told).

use std::path::Path;
use std::sync::OnceLock;

use plotters::prelude::*;

use super::sweep::SweepRow;
use super::BenchError;

const FONT_PATHS: [&str; 6] = [
    "/usr/share/fonts/truetype/dejavu/DejaVuSans.ttf",
    "/usr/share/fonts/TTF/DejaVuSans.ttf",
    "/usr/share/fonts/dejavu/DejaVuSans.ttf",
    "/usr/share/fonts/truetype/liberation/LiberationSans-Regular.ttf",
    "/System/Library/Fonts/Supplemental/Arial.ttf",
    "C:\\Windows\\Fonts\\arial.ttf",
];

/// Registers a font for plotters once per process; false when none loads.
fn font_available() -> bool {
    static FONT: OnceLock<bool> = OnceLock::new();
    *FONT.get_or_init(|| {
        let env = std::env::var("VOLPAINT_FONT").ok();
        for path in env.iter().map(String::as_str).chain(FONT_PATHS) {
            if let Ok(bytes) = std::fs::read(path) {
                // plotters keeps fonts for the process's lifetime ('static):
                // one leaked copy, loaded once.
                let bytes: &'static [u8] = Box::leak(bytes.into_boxed_slice());
                if plotters::style::register_font("sans-serif", FontStyle::Normal, bytes).is_ok() {
                    return true;
                }
            }
        }
        false
    })
}

/// Three significant digits without trailing noise (0.25, 1.5, 20).
fn seconds_label(v: f64) -> String {
    if !(v.is_finite() && v > 0.0) {
        return String::new();
    }
    let digits = (2 - v.log10().floor() as i32).max(0) as usize;
    let s = format!("{v:.digits$}");
    if s.contains('.') {
        s.trim_end_matches('0').trim_end_matches('.').to_string()
    } else {
        s
    }
}

fn series_colour(row: &SweepRow) -> RGBColor {
    match (row.learner.as_str(), row.path.as_str()) {
        ("mlp", "cpu") => RGBColor(31, 119, 180),
        ("svm", "cpu") => RGBColor(214, 39, 40),
        ("mlp", "gpu-pre") => RGBColor(44, 160, 44),
        ("svm", "gpu-pre") => RGBColor(255, 127, 14),
        (_, "gpu-post") => RGBColor(148, 103, 189),
        _ => RGBColor(90, 90, 90),
    }
}

fn series_name(key: (&str, &str)) -> String {
    let learner = if key.0 == "mlp" { "MLP" } else { "SVM" };
    format!("{learner} {}", key.1.to_uppercase())
}

/// Draws `rows` as a `width`×`height` PNG at `path`; returns whether text
/// was drawn (a font was found).
pub fn pareto_png(
    rows: &[SweepRow],
    title: &str,
    path: &Path,
    width: u32,
    height: u32,
) -> Result<bool, BenchError> {
    let err = |e: String| BenchError::Other(format!("plot: {e}"));
    let pts: Vec<&SweepRow> = rows
        .iter()
        .filter(|r| r.cost_s.is_finite() && r.cost_s > 0.0 && r.accuracy.is_finite())
        .collect();
    if pts.is_empty() {
        return Err(err("no rows with a finite cost and accuracy".into()));
    }
    let text = font_available();
    let (mut c_lo, mut c_hi) = (f64::INFINITY, 0.0f64);
    let (mut a_lo, mut a_hi) = (f64::INFINITY, f64::NEG_INFINITY);
    for r in &pts {
        c_lo = c_lo.min(r.cost_s);
        c_hi = c_hi.max(r.cost_s);
        a_lo = a_lo.min(r.accuracy);
        a_hi = a_hi.max(r.accuracy);
    }
    let (c_lo, c_hi) = (c_lo / 1.5, c_hi * 1.5);
    let pad = ((a_hi - a_lo) * 0.08).max(0.005);
    let (a_lo, a_hi) = ((a_lo - pad).max(0.0), (a_hi + pad).min(1.0));
    let kind = if pts[0].accuracy_kind == "dice" {
        "Dice vs truth"
    } else {
        "held-out balanced accuracy"
    };

    let mut buffer = vec![0u8; width as usize * height as usize * 3];
    {
        let root = BitMapBackend::with_buffer(&mut buffer, (width, height)).into_drawing_area();
        root.fill(&WHITE).map_err(|e| err(e.to_string()))?;
        let mut builder = ChartBuilder::on(&root);
        builder.margin(16);
        if text {
            builder
                .caption(title, ("sans-serif", 20))
                .x_label_area_size(44)
                .y_label_area_size(64);
        } else {
            builder.x_label_area_size(8).y_label_area_size(8);
        }
        let mut chart = builder
            .build_cartesian_2d((c_lo..c_hi).log_scale(), a_lo..a_hi)
            .map_err(|e| err(e.to_string()))?;
        let mut mesh = chart.configure_mesh();
        if text {
            mesh.x_desc("time to a classified result, s (log)")
                .y_desc(kind)
                .x_labels(10)
                .x_label_formatter(&|v| seconds_label(*v))
                .label_style(("sans-serif", 14));
        } else {
            mesh.x_labels(0).y_labels(0);
        }
        mesh.draw().map_err(|e| err(e.to_string()))?;

        let mut front: Vec<(f64, f64)> = pts
            .iter()
            .filter(|r| r.pareto)
            .map(|r| (r.cost_s, r.accuracy))
            .collect();
        front.sort_by(|a, b| a.0.total_cmp(&b.0));
        chart
            .draw_series(LineSeries::new(front, BLACK.stroke_width(1)))
            .map_err(|e| err(e.to_string()))?;

        let mut keys: Vec<(&str, &str)> = Vec::new();
        for r in &pts {
            let k = (r.learner.as_str(), r.path.as_str());
            if !keys.contains(&k) {
                keys.push(k);
            }
        }
        for key in keys {
            let colour = series_colour(
                pts.iter()
                    .find(|r| (r.learner.as_str(), r.path.as_str()) == key)
                    .copied()
                    .unwrap_or(pts[0]),
            );
            let series: Vec<(f64, f64)> = pts
                .iter()
                .filter(|r| (r.learner.as_str(), r.path.as_str()) == key)
                .map(|r| (r.cost_s, r.accuracy))
                .collect();
            let drawn = chart
                .draw_series(
                    series
                        .into_iter()
                        .map(|p| Circle::new(p, 5, colour.filled())),
                )
                .map_err(|e| err(e.to_string()))?;
            if text {
                drawn
                    .label(series_name(key))
                    .legend(move |(x, y)| Circle::new((x + 8, y), 5, colour.filled()));
            }
        }
        if text {
            chart
                .configure_series_labels()
                .background_style(WHITE.mix(0.85))
                .border_style(BLACK)
                .label_font(("sans-serif", 14))
                .position(SeriesLabelPosition::UpperLeft)
                .draw()
                .map_err(|e| err(e.to_string()))?;
        }
        root.present().map_err(|e| err(e.to_string()))?;
    }
    let image = image::RgbImage::from_raw(width, height, buffer)
        .ok_or_else(|| err("buffer size".into()))?;
    let mut png = std::io::Cursor::new(Vec::new());
    image
        .write_to(&mut png, image::ImageFormat::Png)
        .map_err(|e| err(e.to_string()))?;
    crate::volume::write_atomic(path, png.get_ref())
        .map_err(|e| err(format!("{}: {e}", path.display())))?;
    Ok(text)
}
