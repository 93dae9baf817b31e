//! Pictures on their way into the page: 8-bit sRGB, shrunk to the column's width and
//! encoded as PNG `data:` URIs.

use bssrdf_api::{Grid, Image, Mask, NodeError};

use super::html::png_uri;
use crate::imageio;
use crate::io::save_image::display_scale;

/// An 8-bit sRGB picture on its way into the page.
#[derive(Clone)]
pub(super) struct Picture {
    pub(super) width: usize,
    pub(super) height: usize,
    pub(super) rgb: Vec<u8>,
}

/// Pictures larger than this on their longest side are box-filtered down by an integer
/// factor: the column is 1000 px wide, and a full-size photo would only bloat the file.
pub(in crate::io) const MAX_DISPLAY_SIDE: usize = 768;

impl Picture {
    pub(super) fn gray(width: usize, height: usize, gray: &[u8]) -> Self {
        Picture { width, height, rgb: gray.iter().flat_map(|g| [*g; 3]).collect() }
    }
    pub(super) fn tone_mapped(image: &Image, scale: f64) -> Self {
        let rgb =
            image.data.iter().flat_map(|p| p.map(|c| imageio::linear_to_srgb8((c as f64 * scale) as f32))).collect();
        Picture { width: image.width, height: image.height, rgb }
    }
    pub(super) fn mask(mask: &Mask) -> Self {
        Picture::gray(mask.width, mask.height, &mask.data.iter().map(|&m| if m { 255 } else { 0 }).collect::<Vec<_>>())
    }
    /// Box-filtered by `k` (1 is the identity), the last partial blocks averaged as well.
    pub(super) fn shrunk(self, k: usize) -> Self {
        if k <= 1 {
            return self;
        }
        let (w, h) = (self.width.div_ceil(k), self.height.div_ceil(k));
        let mut rgb = vec![0u8; w * h * 3];
        for r in 0..h {
            for c in 0..w {
                let mut sum = [0u32; 3];
                let mut n = 0;
                for y in r * k..((r + 1) * k).min(self.height) {
                    for x in c * k..((c + 1) * k).min(self.width) {
                        let p = (y * self.width + x) * 3;
                        for (s, v) in sum.iter_mut().zip(&self.rgb[p..p + 3]) {
                            *s += *v as u32;
                        }
                        n += 1;
                    }
                }
                for ch in 0..3 {
                    rgb[(r * w + c) * 3 + ch] = ((sum[ch] + n / 2) / n) as u8;
                }
            }
        }
        Picture { width: w, height: h, rgb }
    }
    pub(super) fn uri(&self) -> Result<String, NodeError> {
        Ok(png_uri(&imageio::encode_png_rgb8(self.width, self.height, &self.rgb)?))
    }
}

/// The one display scale of several linear images, so they are exposed alike.
pub(super) fn shared_scale(images: &[&Image]) -> f64 {
    let data: Vec<[f32; 3]> = images.iter().flat_map(|i| i.data.iter().copied()).collect();
    display_scale(&Grid::from_vec(data.len(), 1, data), 0.0, true)
}

/// Colour of highlight pixels removed from the usable set.
const REMOVED_TINT: [u8; 3] = [255, 0, 200];

pub(super) fn tinted(base: &Picture, removed: &[bool]) -> Picture {
    let mut out = base.clone();
    for (pixel, _) in out.rgb.chunks_exact_mut(3).zip(removed).filter(|(_, r)| **r) {
        for (v, t) in pixel.iter_mut().zip(REMOVED_TINT) {
            *v = ((*v as u32 + t as u32 * 4) / 5) as u8;
        }
    }
    out
}
