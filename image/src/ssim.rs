//! SSIM as scikit-image's `structural_similarity(data_range=1,
//! gaussian_weights=True, sigma=1.5, use_sample_covariance=False)`
//! computes it per plane: an 11-tap Gaussian window (σ 1.5, truncate 3.5)
//! applied separably with scipy's `reflect` borders, K1 = 0.01, K2 = 0.03.
//! One implementation for every SSIM the workspace reports: the goal
//! model's metrics and the sensor fit's imprint SSIM.

/// SSIM's stabilising constants C1 = (K1·L)², C2 = (K2·L)² for K1 = 0.01,
/// K2 = 0.03 and data range L = 1.
pub const SSIM_C: (f64, f64) = (0.01 * 0.01, 0.03 * 0.03);

/// Pixels the window reaches on each side of its centre.
pub const SSIM_RADIUS: usize = 5;

/// The 11 normalised weights of scipy's `gaussian_filter1d(σ = 1.5,
/// truncate = 3.5)`.
pub fn gaussian_taps() -> [f64; 11] {
    let sigma = 1.5f64;
    let mut k = [0.0; 11];
    for (i, v) in k.iter_mut().enumerate() {
        let x = i as f64 - SSIM_RADIUS as f64;
        *v = (-0.5 * x * x / (sigma * sigma)).exp();
    }
    let s: f64 = k.iter().sum();
    k.iter_mut().for_each(|v| *v /= s);
    k
}

/// scipy's `reflect` border: `d c b a | a b c d | d c b a`.
fn reflect(i: isize, n: usize) -> usize {
    let n = n as isize;
    if n == 1 {
        return 0;
    }
    let period = 2 * n;
    let mut j = i.rem_euclid(period);
    if j >= n {
        j = period - 1 - j;
    }
    j as usize
}

/// Separable Gaussian filter of a `h × w` plane.
fn gaussian_filter(src: &[f64], h: usize, w: usize) -> Vec<f64> {
    let k = gaussian_taps();
    let r = SSIM_RADIUS as isize;
    let mut tmp = vec![0.0; h * w];
    for y in 0..h {
        for x in 0..w {
            let mut s = 0.0;
            for (i, kv) in k.iter().enumerate() {
                s += kv * src[y * w + reflect(x as isize + i as isize - r, w)];
            }
            tmp[y * w + x] = s;
        }
    }
    let mut out = vec![0.0; h * w];
    for y in 0..h {
        for x in 0..w {
            let mut s = 0.0;
            for (i, kv) in k.iter().enumerate() {
                s += kv * tmp[reflect(y as isize + i as isize - r, h) * w + x];
            }
            out[y * w + x] = s;
        }
    }
    out
}

/// The per-pixel SSIM map of two `height × width` planes of data range 1,
/// row-major. O(pixels · 11) for each of five filterings. Planes shorter
/// than `height · width` give an empty map.
pub fn ssim_map(a: &[f64], b: &[f64], height: usize, width: usize) -> Vec<f64> {
    let n = height * width;
    if a.len() < n || b.len() < n || n == 0 {
        return Vec::new();
    }
    let (a, b) = (&a[..n], &b[..n]);
    let (c1, c2) = SSIM_C;
    let prod = |x: &[f64], y: &[f64]| x.iter().zip(y).map(|(p, q)| p * q).collect::<Vec<_>>();
    let ux = gaussian_filter(a, height, width);
    let uy = gaussian_filter(b, height, width);
    let uxx = gaussian_filter(&prod(a, a), height, width);
    let uyy = gaussian_filter(&prod(b, b), height, width);
    let uxy = gaussian_filter(&prod(a, b), height, width);
    (0..n)
        .map(|i| {
            let vx = uxx[i] - ux[i] * ux[i];
            let vy = uyy[i] - uy[i] * uy[i];
            let vxy = uxy[i] - ux[i] * uy[i];
            let num = (2.0 * ux[i] * uy[i] + c1) * (2.0 * vxy + c2);
            let den = (ux[i] * ux[i] + uy[i] * uy[i] + c1) * (vx + vy + c2);
            num / den
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn reflect_matches_scipy_convention() {
        // scipy 'reflect' on [a b c d]: index -1 → a (0), -2 → b (1), 4 → d (3), 5 → c (2).
        assert_eq!(reflect(-1, 4), 0);
        assert_eq!(reflect(-2, 4), 1);
        assert_eq!(reflect(4, 4), 3);
        assert_eq!(reflect(5, 4), 2);
        assert_eq!(reflect(2, 4), 2);
    }

    #[test]
    fn identical_planes_map_to_one_and_a_constant_offset_lowers_it_by_the_luminance_term() {
        let (h, w) = (12, 9);
        let a: Vec<f64> = (0..h * w).map(|i| (i * 7 % 11) as f64 / 11.0).collect();
        assert!(ssim_map(&a, &a, h, w)
            .iter()
            .all(|v| (v - 1.0).abs() < 1e-12));
        // b = a + d: the variances and covariance are unchanged, so SSIM is
        // the luminance term (2·μa·μb + C1) / (μa² + μb² + C1) exactly.
        let d = 0.2;
        let b: Vec<f64> = a.iter().map(|v| v + d).collect();
        let mu = gaussian_filter(&a, h, w);
        for (i, v) in ssim_map(&a, &b, h, w).iter().enumerate() {
            let (ma, mb) = (mu[i], mu[i] + d);
            let want = (2.0 * ma * mb + SSIM_C.0) / (ma * ma + mb * mb + SSIM_C.0);
            assert!((v - want).abs() < 1e-9, "pixel {i}: {v} against {want}");
        }
    }

    #[test]
    fn the_window_sums_to_one_and_is_symmetric() {
        let k = gaussian_taps();
        assert!((k.iter().sum::<f64>() - 1.0).abs() < 1e-12);
        for i in 0..5 {
            assert_eq!(k[i], k[10 - i]);
        }
    }
}
