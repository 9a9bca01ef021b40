//! RGBA8 slice images for the slicers (data, classification, overlay,
//! uncertainty, paint), the colour bar, and the "paint here next" cue.
//! Pure functions of their inputs, so the viewer and the tests see the same
//! pixels.

use super::slice::{slice_dims, slice_voxel_index};
use super::state::WindowLevel;
use crate::paint::{Axis, LabelVolume, LABEL_OUT};
use crate::volume::Volume;

/// Colour of certainty 0 ("not the material"): blue.
pub const CERTAINTY_LOW_RGB: [u8; 3] = [40, 90, 255];
/// Colour of certainty 1 ("the material"): pink.
pub const CERTAINTY_HIGH_RGB: [u8; 3] = [255, 105, 180];
/// "In" paint of the selected material: yellow (neither blue nor pink, so it
/// stays visible over the classification).
pub const PAINT_IN_RGB: [u8; 3] = [255, 220, 0];
/// "Out" paint: green.
pub const PAINT_OUT_RGB: [u8; 3] = [0, 210, 110];
/// Highlight of uncertain voxels in the uncertainty view: orange.
pub const UNCERTAIN_RGB: [u8; 3] = [255, 140, 0];
/// Opacity of paint over the slice.
pub const PAINT_ALPHA: u8 = 170;
/// Below this mean uncertainty (see [`least_certain_region`]) the classifier
/// is sure everywhere and no cue is shown.
pub const MIN_CUE_UNCERTAINTY: f32 = 0.05;

/// An RGBA8 image, row-major, row 0 first, `rgba.len() == width * height * 4`.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct SliceImage {
    pub width: usize,
    pub height: usize,
    pub rgba: Vec<u8>,
}

impl SliceImage {
    pub fn new(width: usize, height: usize) -> SliceImage {
        SliceImage {
            width,
            height,
            rgba: vec![0; width * height * 4],
        }
    }
    /// Pixel (u, v).
    pub fn pixel(&self, u: usize, v: usize) -> [u8; 4] {
        let i = (v * self.width + u) * 4;
        [
            self.rgba[i],
            self.rgba[i + 1],
            self.rgba[i + 2],
            self.rgba[i + 3],
        ]
    }
}

/// A linear-light component in [0, 1] as an 8-bit sRGB value (the IEC
/// 61966-2-1 transfer curve): how a material's linear colour is shown in
/// 8-bit UI images, the same bytes egui's colour picker shows for it.
pub fn linear_to_srgb8(linear: f32) -> u8 {
    let c = if linear.is_finite() {
        linear.clamp(0.0, 1.0)
    } else {
        0.0
    };
    let s = if c <= 0.003_130_8 {
        12.92 * c
    } else {
        1.055 * c.powf(1.0 / 2.4) - 0.055
    };
    (s * 255.0).round() as u8
}

/// The inverse of [`linear_to_srgb8`]: an 8-bit sRGB value as linear light.
pub fn srgb8_to_linear(srgb: u8) -> f32 {
    let s = f32::from(srgb) / 255.0;
    if s <= 0.040_45 {
        s / 12.92
    } else {
        ((s + 0.055) / 1.055).powf(2.4)
    }
}

/// Colour of `certainty` (clamped to [0, 1]; NaN shows as 0): a straight
/// line in sRGB from blue (0) to pink (1), opaque.
pub fn colour_map(certainty: f32) -> [u8; 4] {
    let t = if certainty.is_nan() {
        0.0
    } else {
        certainty.clamp(0.0, 1.0)
    };
    let mix = |a: u8, b: u8| (f32::from(a) + (f32::from(b) - f32::from(a)) * t).round() as u8;
    [
        mix(CERTAINTY_LOW_RGB[0], CERTAINTY_HIGH_RGB[0]),
        mix(CERTAINTY_LOW_RGB[1], CERTAINTY_HIGH_RGB[1]),
        mix(CERTAINTY_LOW_RGB[2], CERTAINTY_HIGH_RGB[2]),
        255,
    ]
}

fn blend(dst: &mut [u8], src: [u8; 3], alpha: f32) {
    for (d, s) in dst.iter_mut().zip(src) {
        *d = (f32::from(*d) * (1.0 - alpha) + f32::from(s) * alpha).round() as u8;
    }
}

/// The data on a slice with window/level: grey for scalar data, each
/// channel windowed for RGB data.
pub fn data_image(volume: &Volume, axis: Axis, slice: usize, wl: WindowLevel) -> SliceImage {
    let dims = volume.dims();
    let (w, h) = slice_dims(dims, axis);
    let mut img = SliceImage::new(w, h);
    if slice >= dims[axis.index()] {
        return img;
    }
    let lo = wl.level - wl.window / 2.0;
    let inv = 1.0 / wl.window.max(f32::MIN_POSITIVE);
    let map = |v: f32| {
        let t = (v - lo) * inv;
        if t.is_nan() {
            0
        } else {
            (t.clamp(0.0, 1.0) * 255.0).round() as u8
        }
    };
    let (ua, va) = axis.in_plane();
    let channels = volume.channels();
    for (p, px) in img.rgba.chunks_exact_mut(4).enumerate() {
        let mut q = [0usize; 3];
        q[axis.index()] = slice;
        q[ua] = p % w;
        q[va] = p / w;
        if channels >= 3 {
            for (c, o) in px.iter_mut().take(3).enumerate() {
                *o = map(volume.get(q[0], q[1], q[2], c));
            }
        } else {
            let g = map(volume.get(q[0], q[1], q[2], 0));
            px[..3].fill(g);
        }
        px[3] = 255;
    }
    img
}

/// The classification on its own, coloured with [`colour_map`].
pub fn classification_image(certainty: &[f32], width: usize, height: usize) -> SliceImage {
    let mut img = SliceImage::new(width, height);
    for (px, &c) in img.rgba.chunks_exact_mut(4).zip(certainty) {
        px.copy_from_slice(&colour_map(c));
    }
    img
}

/// The classification's colours over the data with opacity `alpha`.
pub fn overlay_image(data: &SliceImage, certainty: &[f32], alpha: f32) -> SliceImage {
    let a = if alpha.is_nan() {
        0.0
    } else {
        alpha.clamp(0.0, 1.0)
    };
    let mut img = data.clone();
    for (px, &c) in img.rgba.chunks_exact_mut(4).zip(certainty) {
        let [r, g, b, _] = colour_map(c);
        blend(&mut px[..3], [r, g, b], a);
    }
    img
}

/// Uncertainty 1 − |2c − 1| (1 at c = 0.5, 0 at 0 or 1; NaN counts as sure).
fn uncertainty(c: f32) -> f32 {
    if c.is_nan() {
        0.0
    } else {
        1.0 - (2.0 * c.clamp(0.0, 1.0) - 1.0).abs()
    }
}

/// The data with voxels near certainty 0.5 highlighted: full highlight at
/// 0.5, fading to none at 0.25 and 0.75, so the band where the classifier
/// hesitates stands out and confident regions show plain data.
pub fn uncertainty_image(data: &SliceImage, certainty: &[f32]) -> SliceImage {
    let mut img = data.clone();
    for (px, &c) in img.rgba.chunks_exact_mut(4).zip(certainty) {
        let w = ((uncertainty(c) - 0.5) * 2.0).clamp(0.0, 1.0);
        if w > 0.0 {
            blend(&mut px[..3], UNCERTAIN_RGB, 0.85 * w);
        }
    }
    img
}

/// RGBA colour per paint label (None: not drawn), alpha = paint opacity.
#[derive(Debug, Clone, PartialEq)]
pub struct PaintPalette {
    pub colours: Box<[Option<[u8; 4]>; 256]>,
}

impl Default for PaintPalette {
    /// "Out" paint in green; materials are filled in by
    /// [`super::AppState::paint_palette`].
    fn default() -> Self {
        let mut colours = Box::new([None; 256]);
        let [r, g, b] = PAINT_OUT_RGB;
        colours[LABEL_OUT as usize] = Some([r, g, b, PAINT_ALPHA]);
        PaintPalette { colours }
    }
}

/// Draws the paint of slice `slice` on `axis` over `img` (which must have
/// the slice's size; otherwise nothing is drawn).
pub fn paint_overlay(
    img: &mut SliceImage,
    labels: &LabelVolume,
    axis: Axis,
    slice: usize,
    palette: &PaintPalette,
) {
    let dims = labels.dims();
    let (w, h) = slice_dims(dims, axis);
    if img.width != w || img.height != h || slice >= dims[axis.index()] {
        return;
    }
    let data = labels.data();
    for (p, px) in img.rgba.chunks_exact_mut(4).enumerate() {
        let l = data[slice_voxel_index(dims, axis, slice, p % w, p / w)];
        if l == 0 {
            continue;
        }
        if let Some([r, g, b, a]) = palette.colours[l as usize] {
            blend(&mut px[..3], [r, g, b], f32::from(a) / 255.0);
        }
    }
}

/// A tick of the colour bar: the UI writes `label` at `pos_px` along it.
#[derive(Debug, Clone, PartialEq)]
pub struct Tick {
    pub value: f32,
    /// Pixel centre along the bar's length (from the left, or from the top
    /// of a vertical bar).
    pub pos_px: f32,
    pub label: String,
}

/// The colour bar image and where its labels go.
#[derive(Debug, Clone, PartialEq)]
pub struct ColourBar {
    pub image: SliceImage,
    pub ticks: Vec<Tick>,
    pub vertical: bool,
}

/// The certainty colour bar, `length_px` long and `thickness_px` thick:
/// horizontal with 0 on the left, or vertical with 1 at the top. Ticks at
/// 0, 0.25, 0.5, 0.75 and 1.
pub fn colour_bar(length_px: usize, thickness_px: usize, vertical: bool) -> ColourBar {
    let length = length_px.max(2);
    let thick = thickness_px.max(1);
    let value_at = |i: usize| {
        let t = i as f32 / (length - 1) as f32;
        if vertical {
            1.0 - t
        } else {
            t
        }
    };
    let (w, h) = if vertical {
        (thick, length)
    } else {
        (length, thick)
    };
    let mut image = SliceImage::new(w, h);
    for v in 0..h {
        for u in 0..w {
            let i = if vertical { v } else { u };
            let at = (v * w + u) * 4;
            image.rgba[at..at + 4].copy_from_slice(&colour_map(value_at(i)));
        }
    }
    let ticks = [0.0f32, 0.25, 0.5, 0.75, 1.0]
        .into_iter()
        .map(|value| {
            let t = if vertical { 1.0 - value } else { value };
            Tick {
                value,
                pos_px: t * (length - 1) as f32,
                label: format!("{value:.2}"),
            }
        })
        .collect();
    ColourBar {
        image,
        ticks,
        vertical,
    }
}

/// A rectangle in slice pixels: columns `u0..u0 + width`, rows `v0..v0 + height`.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SliceRect {
    pub u0: usize,
    pub v0: usize,
    pub width: usize,
    pub height: usize,
    /// Mean of 1 − |2c − 1| over the rectangle (1: all at 0.5).
    pub mean_uncertainty: f32,
}

/// The `window`-sized (clamped to the slice) rectangle of the slice with
/// the highest mean uncertainty, searched on a grid of a quarter window
/// with a summed-area table; None when the classifier is sure everywhere
/// (best mean below [`MIN_CUE_UNCERTAINTY`]) or the slice is empty.
pub fn least_certain_region(
    certainty: &[f32],
    width: usize,
    height: usize,
    window: [usize; 2],
) -> Option<SliceRect> {
    if width == 0 || height == 0 || certainty.len() != width * height {
        return None;
    }
    let (ww, wh) = (window[0].clamp(1, width), window[1].clamp(1, height));
    // sat[(v) * (width + 1) + u] = sum over rows < v, columns < u.
    let stride = width + 1;
    let mut sat = vec![0.0f64; stride * (height + 1)];
    for v in 0..height {
        let mut row = 0.0f64;
        for u in 0..width {
            row += f64::from(uncertainty(certainty[v * width + u]));
            sat[(v + 1) * stride + u + 1] = sat[v * stride + u + 1] + row;
        }
    }
    let (su, sv) = ((ww / 4).max(1), (wh / 4).max(1));
    let mut best: Option<(f64, usize, usize)> = None;
    let mut v0 = 0;
    loop {
        let mut u0 = 0;
        loop {
            let (u1, v1) = (u0 + ww, v0 + wh);
            let sum = sat[v1 * stride + u1] - sat[v0 * stride + u1] - sat[v1 * stride + u0]
                + sat[v0 * stride + u0];
            if best.is_none_or(|(b, _, _)| sum > b) {
                best = Some((sum, u0, v0));
            }
            if u1 == width {
                break;
            }
            u0 = (u0 + su).min(width - ww);
        }
        if v0 + wh == height {
            break;
        }
        v0 = (v0 + sv).min(height - wh);
    }
    let (sum, u0, v0) = best?;
    let mean = (sum / (ww * wh) as f64) as f32;
    (mean >= MIN_CUE_UNCERTAINTY).then_some(SliceRect {
        u0,
        v0,
        width: ww,
        height: wh,
        mean_uncertainty: mean,
    })
}
