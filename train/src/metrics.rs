//! Image metrics of docs/evaluation.md on [0, 1] images: MAE, RMSE, PSNR (peak 1)
//! and SSIM exactly as scikit-image's
//! `structural_similarity(a, b, channel_axis=2, data_range=1,
//! gaussian_weights=True, sigma=1.5, use_sample_covariance=False)`
//! computes it: an 11-tap Gaussian window (σ 1.5, truncate 3.5) applied
//! separably with `reflect` borders, K1 = 0.01, K2 = 0.03, the SSIM map
//! averaged after cropping 5 pixels from every border, then over channels.
//! LPIPS needs pretrained network weights that are not available here and is
//! not computed.

use phytac_image::ssim::{gaussian_taps, SSIM_C};

/// A planar float image: `channels` planes of `height × width`, row-major.
#[derive(Debug, Clone, PartialEq)]
pub struct PlanarImage {
    /// Channel count.
    pub channels: usize,
    /// Rows.
    pub height: usize,
    /// Columns.
    pub width: usize,
    /// `channels · height · width` values.
    pub data: Vec<f32>,
}

impl PlanarImage {
    /// RGB8 interleaved to planar floats in [0, 1].
    pub fn from_rgb8(width: usize, height: usize, rgb: &[u8]) -> Self {
        let plane = width * height;
        let mut data = vec![0.0; 3 * plane];
        for (i, px) in rgb.chunks_exact(3).enumerate().take(plane) {
            for c in 0..3 {
                data[c * plane + i] = f32::from(px[c]) / 255.0;
            }
        }
        Self {
            channels: 3,
            height,
            width,
            data,
        }
    }

    fn plane(&self, c: usize) -> &[f32] {
        let n = self.height * self.width;
        &self.data[c * n..(c + 1) * n]
    }
}

/// The metrics of one prediction against its truth.
#[derive(Debug, Clone, Copy, Default, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct ImageMetrics {
    /// Mean absolute error.
    pub mae: f64,
    /// Root mean squared error.
    pub rmse: f64,
    /// 10·log10(1/MSE), dB; capped at 100 dB for identical images.
    pub psnr: f64,
    /// Structural similarity.
    pub ssim: f64,
}

/// PSNR of a mean squared error against peak 1, capped at 100 dB.
pub fn psnr_from_mse(mse: f64) -> f64 {
    if mse <= 1e-10 {
        100.0
    } else {
        -10.0 * mse.log10()
    }
}

/// All four metrics. Panics never; images of different shapes compare over
/// nothing and give NaN, so callers must pass equal shapes.
pub fn image_metrics(pred: &PlanarImage, truth: &PlanarImage) -> ImageMetrics {
    if pred.data.len() != truth.data.len() || pred.data.is_empty() {
        return ImageMetrics {
            mae: f64::NAN,
            rmse: f64::NAN,
            psnr: f64::NAN,
            ssim: f64::NAN,
        };
    }
    let n = pred.data.len() as f64;
    let (mut abs, mut sq) = (0.0f64, 0.0f64);
    for (&p, &t) in pred.data.iter().zip(&truth.data) {
        let d = f64::from(p) - f64::from(t);
        abs += d.abs();
        sq += d * d;
    }
    let mse = sq / n;
    ImageMetrics {
        mae: abs / n,
        rmse: mse.sqrt(),
        psnr: psnr_from_mse(mse),
        ssim: ssim(pred, truth),
    }
}

/// Metrics restricted to a mask of pixels (`height × width`, shared by all
/// channels): MAE, RMSE and PSNR over the masked pixels, SSIM as the mean of
/// the SSIM map there. `None` when the mask is empty.
pub fn masked_metrics(
    pred: &PlanarImage,
    truth: &PlanarImage,
    mask: &[bool],
) -> Option<ImageMetrics> {
    let plane = pred.height * pred.width;
    if mask.len() != plane || pred.data.len() != truth.data.len() || !mask.iter().any(|&m| m) {
        return None;
    }
    let (mut abs, mut sq, mut n) = (0.0f64, 0.0f64, 0usize);
    for c in 0..pred.channels {
        for (i, _) in mask.iter().enumerate().filter(|(_, &m)| m) {
            let d = f64::from(pred.data[c * plane + i]) - f64::from(truth.data[c * plane + i]);
            abs += d.abs();
            sq += d * d;
            n += 1;
        }
    }
    let mut ssim_sum = 0.0;
    let mut ssim_n = 0usize;
    for c in 0..pred.channels {
        let map = ssim_map(pred.plane(c), truth.plane(c), pred.height, pred.width);
        for (i, v) in map.iter().enumerate() {
            if mask[i] {
                ssim_sum += v;
                ssim_n += 1;
            }
        }
    }
    let mse = sq / n as f64;
    Some(ImageMetrics {
        mae: abs / n as f64,
        rmse: mse.sqrt(),
        psnr: psnr_from_mse(mse),
        ssim: ssim_sum / ssim_n.max(1) as f64,
    })
}

/// Mean SSIM over channels (scikit-image's Gaussian-window SSIM).
pub fn ssim(a: &PlanarImage, b: &PlanarImage) -> f64 {
    const PAD: usize = 5;
    let (h, w) = (a.height, a.width);
    let mut total = 0.0;
    for c in 0..a.channels {
        let map = ssim_map(a.plane(c), b.plane(c), h, w);
        let (mut s, mut n) = (0.0, 0usize);
        for y in PAD..h.saturating_sub(PAD) {
            for x in PAD..w.saturating_sub(PAD) {
                s += map[y * w + x];
                n += 1;
            }
        }
        total += if n > 0 { s / n as f64 } else { f64::NAN };
    }
    total / a.channels as f64
}

/// [`ssim`] on candle tensors, differentiable, for training losses:
/// `pred` and `truth` are `[B, C, H, W]` in [0, 1]; the result is the mean
/// over images of each image's [`ssim`]. The Gaussian window is applied
/// as two matrix products over the cropped region only: a pixel 5 or more
/// from every border sees no reflected neighbour, so the crop equals
/// [`ssim`]'s. Needs H and W above 10. Cost: five separable filterings,
/// each two small matrix products per plane.
pub fn ssim_tensor(
    pred: &candle_core::Tensor,
    truth: &candle_core::Tensor,
) -> candle_core::Result<candle_core::Tensor> {
    use candle_core::{bail, Tensor};
    const PAD: usize = 5;
    let (_, _, h, w) = pred.dims4()?;
    if h <= 2 * PAD || w <= 2 * PAD || truth.dims() != pred.dims() {
        bail!(
            "ssim_tensor needs equal shapes above 10 × 10, got {:?} and {:?}",
            pred.dims(),
            truth.dims()
        );
    }
    let taps = gaussian_taps();
    // along_w[x + i, x] = k[i]: columns PAD..w − PAD of a row, filtered.
    let mut along_w = vec![0f32; w * (w - 2 * PAD)];
    for x in 0..w - 2 * PAD {
        for (i, k) in taps.iter().enumerate() {
            along_w[(x + i) * (w - 2 * PAD) + x] = *k as f32;
        }
    }
    let mut along_h = vec![0f32; (h - 2 * PAD) * h];
    for y in 0..h - 2 * PAD {
        for (i, k) in taps.iter().enumerate() {
            along_h[y * h + y + i] = *k as f32;
        }
    }
    let device = pred.device();
    let along_w = Tensor::from_vec(along_w, (w, w - 2 * PAD), device)?;
    let along_h = Tensor::from_vec(along_h, (h - 2 * PAD, h), device)?;
    let filter = |t: &Tensor| -> candle_core::Result<Tensor> {
        along_h.broadcast_matmul(&t.broadcast_matmul(&along_w)?)
    };
    let (c1, c2) = SSIM_C;
    let ux = filter(pred)?;
    let uy = filter(truth)?;
    let uxx = filter(&pred.sqr()?)?;
    let uyy = filter(&truth.sqr()?)?;
    let uxy = filter(&(pred * truth)?)?;
    let ux_uy = (&ux * &uy)?;
    let (ux2, uy2) = (ux.sqr()?, uy.sqr()?);
    let var_x = (uxx - &ux2)?;
    let var_y = (uyy - &uy2)?;
    let cov = (uxy - &ux_uy)?;
    let num = ((ux_uy * 2.0)? + c1)?.mul(&((cov * 2.0)? + c2)?)?;
    let den = ((ux2 + uy2)? + c1)?.mul(&((var_x + var_y)? + c2)?)?;
    (num / den)?.mean_all()
}

/// The per-pixel SSIM map of two planes (data range 1).
fn ssim_map(a: &[f32], b: &[f32], h: usize, w: usize) -> Vec<f64> {
    let widen = |p: &[f32]| p.iter().map(|&v| f64::from(v)).collect::<Vec<_>>();
    phytac_image::ssim::ssim_map(&widen(a), &widen(b), h, w)
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The tensor SSIM a training loss uses must be the metric's SSIM.
    #[test]
    fn tensor_ssim_equals_the_metric_on_random_images() -> candle_core::Result<()> {
        use candle_core::{Device, Tensor};
        let (b, c, h, w) = (3usize, 3usize, 23usize, 17usize);
        let mut state = 12345u64;
        let mut next = || {
            state = state
                .wrapping_mul(6364136223846793005)
                .wrapping_add(1442695040888963407);
            (state >> 40) as f32 / (1u64 << 24) as f32
        };
        let a: Vec<f32> = (0..b * c * h * w).map(|_| next()).collect();
        // A noisy copy: SSIM well inside (0, 1).
        let t: Vec<f32> = a.iter().map(|v| 0.7 * v + 0.3 * next()).collect();
        let plane = c * h * w;
        let expected: f64 = (0..b)
            .map(|i| {
                let img = |d: &[f32]| PlanarImage {
                    channels: c,
                    height: h,
                    width: w,
                    data: d[i * plane..(i + 1) * plane].to_vec(),
                };
                ssim(&img(&a), &img(&t))
            })
            .sum::<f64>()
            / b as f64;
        let got = ssim_tensor(
            &Tensor::from_vec(a, (b, c, h, w), &Device::Cpu)?,
            &Tensor::from_vec(t, (b, c, h, w), &Device::Cpu)?,
        )?
        .to_scalar::<f32>()?;
        assert!(expected > 0.2 && expected < 0.95, "SSIM {expected}");
        assert!(
            (f64::from(got) - expected).abs() < 1e-5,
            "{got} vs {expected}"
        );
        Ok(())
    }

    /// Its gradient, by candle's backward, matches central differences of
    /// the metric itself.
    #[test]
    fn tensor_ssim_gradient_matches_finite_differences() -> candle_core::Result<()> {
        use candle_core::{Device, Tensor, Var};
        let (h, w) = (13usize, 12usize);
        let a: Vec<f32> = (0..h * w)
            .map(|i| ((i * 37 % 101) as f32) / 101.0)
            .collect();
        let t: Vec<f32> = (0..h * w).map(|i| ((i * 53 % 97) as f32) / 97.0).collect();
        let var = Var::from_tensor(&Tensor::from_vec(a.clone(), (1, 1, h, w), &Device::Cpu)?)?;
        let truth = Tensor::from_vec(t.clone(), (1, 1, h, w), &Device::Cpu)?;
        let grads = ssim_tensor(var.as_tensor(), &truth)?.backward()?;
        let g: Vec<f32> = grads
            .get(var.as_tensor())
            .map(|g| g.flatten_all()?.to_vec1())
            .transpose()?
            .unwrap_or_default();
        let metric = |d: &[f32]| {
            let img = |v: &[f32]| PlanarImage {
                channels: 1,
                height: h,
                width: w,
                data: v.to_vec(),
            };
            ssim(&img(d), &img(&t))
        };
        let eps = 1e-3f32;
        // A corner pixel reaches only the corner window's edge; the others more.
        for i in [0usize, 5 * w + 5, 6 * w + 7, 7 * w + 4] {
            let (mut up, mut down) = (a.clone(), a.clone());
            up[i] += eps;
            down[i] -= eps;
            let fd = (metric(&up) - metric(&down)) / (2.0 * f64::from(eps));
            assert!(
                (f64::from(g[i]) - fd).abs() < 1e-3 * fd.abs().max(1.0),
                "pixel {i}: backward {} against {fd}",
                g[i]
            );
        }
        assert!(g[0] != 0.0);
        Ok(())
    }

    #[test]
    fn identical_images_have_ssim_one_and_capped_psnr() {
        let img = PlanarImage {
            channels: 1,
            height: 16,
            width: 16,
            data: (0..256).map(|i| (i % 7) as f32 / 7.0).collect(),
        };
        let m = image_metrics(&img, &img);
        assert!((m.ssim - 1.0).abs() < 1e-12);
        assert_eq!(m.mae, 0.0);
        assert_eq!(m.psnr, 100.0);
    }
}
