//! Figures of the sensor fit: real and simulated frames side by side.

use phytac_image::{ImageError, RgbImage};

/// A frame as the sensor would show it: `base` plus a change in levels.
pub fn with_change(base: &RgbImage, change: &[[f64; 3]]) -> RgbImage {
    let data = base
        .data
        .chunks_exact(3)
        .zip(change)
        .flat_map(|(p, d)| {
            [0, 1, 2].map(|c| (f64::from(p[c]) + d[c]).round().clamp(0.0, 255.0) as u8)
        })
        .collect();
    RgbImage {
        width: base.width,
        height: base.height,
        data,
    }
}

/// A grid of equal-sized images, each scaled up `scale` times (nearest
/// pixel), with white gaps of `gap` pixels.
pub fn grid(rows: &[Vec<RgbImage>], scale: u32, gap: u32) -> Result<RgbImage, ImageError> {
    let cols = rows.iter().map(Vec::len).max().unwrap_or(0) as u32;
    let (cw, ch) = rows
        .iter()
        .flatten()
        .next()
        .map_or((1, 1), |i| (i.width * scale, i.height * scale));
    let (w, h) = (
        cols * cw + (cols + 1) * gap,
        rows.len() as u32 * ch + (rows.len() as u32 + 1) * gap,
    );
    let mut data = vec![255u8; (w * h * 3) as usize];
    for (r, row) in rows.iter().enumerate() {
        for (c, img) in row.iter().enumerate() {
            let (x0, y0) = (gap + c as u32 * (cw + gap), gap + r as u32 * (ch + gap));
            for y in 0..(img.height * scale).min(ch) {
                for x in 0..(img.width * scale).min(cw) {
                    let s = (((y / scale) * img.width + x / scale) * 3) as usize;
                    let d = (((y0 + y) * w + x0 + x) * 3) as usize;
                    data[d..d + 3].copy_from_slice(&img.data[s..s + 3]);
                }
            }
        }
    }
    RgbImage::new(w, h, data)
}

/// The fit's figure: rows of images and the (pad, frame) each real one is.
#[derive(Debug, Clone, Default)]
pub struct Figure {
    /// Rows of equal-sized images.
    pub rows: Vec<Vec<RgbImage>>,
    /// The real frames shown, in order.
    pub frames: Vec<(String, u32)>,
}
