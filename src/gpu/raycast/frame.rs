//! A rendered frame read back to the host, and comparing two (difference,
//! SSIM).

use super::*;

/// A rendered frame: RGBA8, sRGB-encoded colour with premultiplied alpha
/// (the straight colour encoded, then multiplied by α: what egui textures
/// take), rows top to bottom. Compositing and shading ran on linear colour.
#[derive(Clone, Debug, PartialEq)]
pub struct Frame {
    pub width: u32,
    pub height: u32,
    pub rgba: Vec<u8>,
    /// GPU time of the draw (timestamps), if the queue has them.
    pub gpu_s: Option<f64>,
    /// Host wall time of the whole render call (setup, draw, readback).
    pub wall_s: f64,
    /// POST: where the MLP weights came from.
    pub weights: Option<ShaderPath>,
    /// POST: how samples read the volume ([`PostFetch::Trilinear`] or
    /// [`PostFetch::Packed`], `Auto` resolved).
    pub post_fetch: Option<PostFetch>,
}

/// Per-pixel difference of two frames: the largest channel difference of a
/// pixel, in [0, 1].
#[derive(Clone, Debug, PartialEq)]
pub struct FrameDiff {
    pub mean: f64,
    pub max: f64,
    /// Pixels whose difference exceeds `threshold` of [`Frame::diff`].
    pub pixels_over: usize,
    /// Structural similarity (Wang et al. 2004) of the luminance of both
    /// frames composited over black: 8×8 windows every 4 pixels, C1 =
    /// (0.01)², C2 = (0.03)²; 1 = identical structure.
    pub ssim: f64,
    /// Opaque RGBA visualisation: |a − b| per channel, scaled ×4.
    pub image: Frame,
}

/// SSIM window side and stride in pixels.
pub(super) const SSIM_WINDOW: usize = 8;

pub(super) const SSIM_STRIDE: usize = 4;

/// Mean SSIM of two luminance images (values in [0, 1], row-major).
pub(super) fn ssim(a: &[f64], b: &[f64], width: usize, height: usize) -> f64 {
    const C1: f64 = 0.01 * 0.01;
    const C2: f64 = 0.03 * 0.03;
    let w = SSIM_WINDOW.min(width).min(height).max(1);
    let n = (w * w) as f64;
    let mut total = 0.0;
    let mut windows = 0usize;
    let mut y = 0;
    while y + w <= height {
        let mut x = 0;
        while x + w <= width {
            let (mut sa, mut sb, mut saa, mut sbb, mut sab) = (0.0, 0.0, 0.0, 0.0, 0.0);
            for row in y..y + w {
                for i in row * width + x..row * width + x + w {
                    let (p, q) = (a[i], b[i]);
                    sa += p;
                    sb += q;
                    saa += p * p;
                    sbb += q * q;
                    sab += p * q;
                }
            }
            let (ma, mb) = (sa / n, sb / n);
            let va = (saa / n - ma * ma).max(0.0);
            let vb = (sbb / n - mb * mb).max(0.0);
            let cov = sab / n - ma * mb;
            total += ((2.0 * ma * mb + C1) * (2.0 * cov + C2))
                / ((ma * ma + mb * mb + C1) * (va + vb + C2));
            windows += 1;
            x += SSIM_STRIDE;
        }
        y += SSIM_STRIDE;
    }
    if windows == 0 {
        1.0
    } else {
        total / windows as f64
    }
}

impl Frame {
    /// Pixels with non-zero alpha.
    pub fn coverage(&self) -> usize {
        self.rgba.chunks_exact(4).filter(|p| p[3] > 0).count()
    }

    /// Straight-alpha RGBA8 (what PNG stores).
    pub fn straight_rgba(&self) -> Vec<u8> {
        let mut out = self.rgba.clone();
        for p in out.chunks_exact_mut(4) {
            let a = u32::from(p[3]);
            for c in &mut p[..3] {
                // Fully transparent pixels (a = 0) have no colour.
                *c = (u32::from(*c) * 255 + a / 2)
                    .checked_div(a)
                    .map_or(0, |v| v.min(255) as u8);
            }
        }
        out
    }

    /// A frame from straight-alpha RGBA8 (e.g. a PNG), premultiplied.
    pub fn from_straight_rgba(width: u32, height: u32, straight: &[u8]) -> Frame {
        let mut rgba = straight.to_vec();
        for p in rgba.chunks_exact_mut(4) {
            let a = u32::from(p[3]);
            for c in &mut p[..3] {
                *c = ((u32::from(*c) * a + 127) / 255) as u8;
            }
        }
        Frame {
            width,
            height,
            rgba,
            gpu_s: None,
            wall_s: 0.0,
            weights: None,
            post_fetch: None,
        }
    }

    /// Writes a straight-alpha RGBA PNG.
    pub fn save_png(&self, path: &Path) -> Result<(), RenderError> {
        image::save_buffer_with_format(
            path,
            &self.straight_rgba(),
            self.width,
            self.height,
            image::ExtendedColorType::Rgba8,
            image::ImageFormat::Png,
        )
        .map_err(|source| RenderError::Image {
            path: path.display().to_string(),
            source,
        })
    }

    /// Compares premultiplied pixels; `threshold` (in [0, 1]) counts pixels
    /// that differ by more. Frames of different sizes are an error.
    pub fn diff(&self, other: &Frame, threshold: f64) -> Result<FrameDiff, RenderError> {
        if (self.width, self.height) != (other.width, other.height) {
            return Err(RenderError::Invalid(format!(
                "frames of {}x{} and {}x{} cannot be compared",
                self.width, self.height, other.width, other.height
            )));
        }
        let mut sum = 0.0;
        let mut max = 0.0f64;
        let mut over = 0;
        let mut vis = Vec::with_capacity(self.rgba.len());
        for (a, b) in self.rgba.chunks_exact(4).zip(other.rgba.chunks_exact(4)) {
            let d = a
                .iter()
                .zip(b)
                .map(|(&x, &y)| x.abs_diff(y))
                .max()
                .unwrap_or(0);
            let d = f64::from(d) / 255.0;
            sum += d;
            max = max.max(d);
            if d > threshold {
                over += 1;
            }
            for (&x, &y) in a.iter().zip(b).take(3) {
                vis.push(x.abs_diff(y).saturating_mul(4));
            }
            vis.push(255);
        }
        let n = (self.width as usize * self.height as usize).max(1);
        let luminance = |f: &Frame| -> Vec<f64> {
            f.rgba
                .chunks_exact(4)
                .map(|p| {
                    (0..3)
                        .map(|c| f64::from(LUMINANCE[c]) * f64::from(p[c]) / 255.0)
                        .sum()
                })
                .collect()
        };
        Ok(FrameDiff {
            mean: sum / n as f64,
            max,
            pixels_over: over,
            ssim: ssim(
                &luminance(self),
                &luminance(other),
                self.width as usize,
                self.height as usize,
            ),
            image: Frame {
                width: self.width,
                height: self.height,
                rgba: vis,
                gpu_s: None,
                wall_s: 0.0,
                weights: None,
                post_fetch: None,
            },
        })
    }
}
