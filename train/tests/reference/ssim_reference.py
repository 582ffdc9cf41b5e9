"""Reference SSIM and PSNR for models/tests/metrics_reference.rs.

Run: python3 models/tests/reference/ssim_reference.py
(scikit-image 0.26.0, numpy 2.4.6; printed values are pasted into the test.)
The images are closed-form so the Rust test rebuilds them exactly.
"""
import numpy as np
from skimage.metrics import structural_similarity, peak_signal_noise_ratio


def images(h, w):
    y, x = np.mgrid[0:h, 0:w].astype(np.float64)
    a = np.stack([0.5 + 0.4 * np.sin(0.3 * x + 0.2 * y + c) for c in range(3)], axis=2)
    b = np.stack(
        [np.clip(a[..., c] + 0.1 * np.cos(0.7 * x - 0.5 * y + 2 * c) + 0.05 * ((x * 7 + y * 3 + c) % 5 - 2) / 2, 0, 1)
         for c in range(3)], axis=2)
    return a.astype(np.float32), b.astype(np.float32)


for (h, w) in [(56, 32), (23, 17)]:
    a, b = images(h, w)
    s = structural_similarity(a, b, channel_axis=2, data_range=1.0, gaussian_weights=True,
                              sigma=1.5, use_sample_covariance=False)
    p = peak_signal_noise_ratio(a, b, data_range=1.0)
    print(f"{h}x{w}: ssim={s:.10f} psnr={p:.10f}")
