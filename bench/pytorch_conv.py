#!/usr/bin/env python3
"""The convolution shapes of `cargo bench -p phytac-models --bench conv`, in
PyTorch on the same machine, so the Rust kernels' ratio to PyTorch can be
stated. Outside the service and its tests; needs `pip install torch numpy`.

Prints, per shape (batch 16): forward ms and GFLOP/s, and forward + both
gradients ("train") ms and GFLOP/s (3x the forward flops), medians.

Run: python3 bench/pytorch_conv.py   (threads: OMP_NUM_THREADS, default all)
"""
import time

import torch

SHAPES = [
    ("unet in 12→32 3×3", 12, 32, 3, 1, 16, 28),
    ("unet 32→32 3×3", 32, 32, 3, 1, 16, 28),
    ("unet down 32→64 3×3 s2", 32, 64, 3, 2, 16, 28),
    ("unet 64→64 3×3", 64, 64, 3, 1, 8, 14),
    ("unet skip 96→32 1×1", 96, 32, 1, 1, 16, 28),
    ("vae in 3→32 3×3", 3, 32, 3, 1, 64, 112),
    ("vae 32→32 3×3", 32, 32, 3, 1, 64, 112),
    ("vae down 32→64 3×3 s2", 32, 64, 3, 2, 64, 112),
    ("vae 64→64 3×3", 64, 64, 3, 1, 32, 56),
]
BATCH = 16


def median_ms(f, reps):
    f()
    t = []
    for _ in range(reps):
        s = time.perf_counter()
        f()
        t.append((time.perf_counter() - s) * 1e3)
    t.sort()
    return t[len(t) // 2]


def main():
    torch.manual_seed(0)
    print(f"torch {torch.__version__}, {torch.get_num_threads()} threads, batch {BATCH}")
    print(f"{'shape':<26} {'fwd':>9} {'train':>9}")
    for name, ci, co, k, s, h, w in SHAPES:
        x = torch.randn(BATCH, ci, h, w, requires_grad=True)
        wt = (torch.randn(co, ci, k, k) * 0.1).requires_grad_()
        ho = (h + 2 * (k // 2) - k) // s + 1
        wo = (w + 2 * (k // 2) - k) // s + 1
        flops = 2.0 * co * ci * k * k * BATCH * ho * wo
        reps = 5 if h * w > 2000 else 15

        def fwd():
            with torch.no_grad():
                torch.nn.functional.conv2d(x, wt, stride=s, padding=k // 2)

        def train():
            y = torch.nn.functional.conv2d(x, wt, stride=s, padding=k // 2)
            y.sum().backward()
            x.grad = None
            wt.grad = None

        f_ms = median_ms(fwd, reps)
        t_ms = median_ms(train, reps)
        print(
            f"{name:<26} {f_ms:6.2f} ms {t_ms:6.1f} ms   fwd {flops / (f_ms * 1e6):.0f} GFLOP/s,"
            f" train {3 * flops / (t_ms * 1e6):.0f} GFLOP/s"
        )


if __name__ == "__main__":
    main()
