//! How alike a simulated and a real imprint are: the fit's RMS error, the
//! SSIM of the imprint region, and the imprint's area and strength.

use super::RealPad;

/// Level change (any channel, from the first frame) past which a real
/// pixel belongs to the imprint: 10 levels, far above the real frames'
/// frame-to-frame noise at the fit's resolution (docs/sensor_fit.md has
/// the measured σ), so that noise never counts as imprint.
pub const IMPRINT_LEVELS: f32 = 10.0;

/// The pixels of a real frame's imprint: a change past [`IMPRINT_LEVELS`]
/// in any channel, grown by one pixel so the SSIM window sees the rims.
pub fn imprint_mask(change: &[[f32; 3]], width: usize) -> Vec<bool> {
    let height = change.len() / width.max(1);
    let core: Vec<bool> = change
        .iter()
        .map(|p| p.iter().any(|v| v.abs() > IMPRINT_LEVELS))
        .collect();
    let mut mask = core.clone();
    for row in 0..height {
        for col in 0..width {
            if core[row * width + col] {
                for (dr, dc) in [(-1i64, 0i64), (1, 0), (0, -1), (0, 1)] {
                    let (r, c) = (row as i64 + dr, col as i64 + dc);
                    if r >= 0 && c >= 0 && (r as usize) < height && (c as usize) < width {
                        mask[r as usize * width + c as usize] = true;
                    }
                }
            }
        }
    }
    mask
}

/// Mean SSIM over the masked pixels of two change images (levels, offset
/// by 128, clipped to 8 bits and scaled to [0, 1]), per channel then
/// averaged: the map of [`phytac_image::ssim`], the Gaussian window of
/// scikit-image that the goal model's metrics use. 1 for identical
/// imprints, near 0 for unrelated ones. `None` when the mask is empty or
/// does not match the images.
pub fn masked_ssim(a: &[[f64; 3]], b: &[[f64; 3]], mask: &[bool], width: usize) -> Option<f64> {
    let height = a.len() / width.max(1);
    let n = height * width;
    if n == 0 || b.len() != a.len() || mask.len() != a.len() {
        return None;
    }
    let plane = |img: &[[f64; 3]], c: usize| -> Vec<f64> {
        img.iter()
            .map(|p| (p[c] + 128.0).clamp(0.0, 255.0) / 255.0)
            .collect()
    };
    let mut total = 0.0;
    let mut count = 0usize;
    for c in 0..3 {
        let map = phytac_image::ssim::ssim_map(&plane(a, c), &plane(b, c), height, width);
        for (v, _) in map.iter().zip(mask).filter(|(_, m)| **m) {
            total += v;
            count += 1;
        }
    }
    (count > 0).then(|| total / count as f64)
}

/// Area (pixels past [`IMPRINT_LEVELS`]) and mean strength (summed
/// absolute change of the three channels over those pixels) of an
/// imprint.
pub fn imprint_stats(change: &[[f64; 3]]) -> (usize, f64) {
    let strong: Vec<f64> = change
        .iter()
        .filter(|p| p.iter().any(|v| v.abs() > f64::from(IMPRINT_LEVELS)))
        .map(|p| p.iter().map(|v| v.abs()).sum())
        .collect();
    let mean = if strong.is_empty() {
        0.0
    } else {
        strong.iter().sum::<f64>() / strong.len() as f64
    };
    (strong.len(), mean)
}

/// The real pad's change at used frame `k`, as f64.
pub fn real_change(pad: &RealPad, k: usize) -> Vec<[f64; 3]> {
    pad.change[k].iter().map(|p| p.map(f64::from)).collect()
}
