//! Old (candle's conv2d) against new (phytac_models::conv) side by side, in
//! one process, for every convolution shape the planned networks use
//! (batch 16; the U-Net on 16 × 28 latents, the VAE on 64 × 112 images):
//! forward, and forward + both gradients. Prints medians in ms and
//! GFLOP/s (forward: 2·MACs; train: 3× the forward flops).
//!
//! Run: `cargo bench -p phytac-models --bench conv`.

use std::time::Instant;

use candle_core::{Device, Tensor, Var};
use phytac_models::conv::{conv2d, conv2d_flops, ConvConfig};

fn median_ms(mut f: impl FnMut(), reps: usize) -> f64 {
    f();
    let mut t: Vec<f64> = (0..reps)
        .map(|_| {
            let s = Instant::now();
            f();
            s.elapsed().as_secs_f64() * 1e3
        })
        .collect();
    t.sort_by(f64::total_cmp);
    t[t.len() / 2]
}

fn main() -> candle_core::Result<()> {
    phytac_models::compute::init_process().map_err(candle_core::Error::wrap)?;
    phytac_models::compute::run(run)
}

/// The benchmark, on a worker of the compute pool (as the library runs).
fn run() -> candle_core::Result<()> {
    let dev = Device::Cpu;
    // (name, c_in, c_out, k, stride, h, w)
    let shapes = [
        ("unet in 12→32 3×3", 12, 32, 3, 1, 16, 28),
        ("unet 32→32 3×3", 32, 32, 3, 1, 16, 28),
        ("unet down 32→64 3×3 s2", 32, 64, 3, 2, 16, 28),
        ("unet 64→64 3×3", 64, 64, 3, 1, 8, 14),
        ("unet skip 96→32 1×1", 96, 32, 1, 1, 16, 28),
        ("vae in 3→32 3×3", 3, 32, 3, 1, 64, 112),
        ("vae 32→32 3×3", 32, 32, 3, 1, 64, 112),
        ("vae down 32→64 3×3 s2", 32, 64, 3, 2, 64, 112),
        ("vae 64→64 3×3", 64, 64, 3, 1, 32, 56),
    ];
    let batch = 16;
    println!(
        "{:<26} {:>9} {:>9} {:>7} {:>9} {:>9} {:>7}   (batch {batch}, {} threads)",
        "shape",
        "fwd old",
        "fwd new",
        "×",
        "train old",
        "train new",
        "×",
        candle_core::utils::get_num_threads()
    );
    for (name, ci, co, k, s, h, w) in shapes {
        let cfg = ConvConfig {
            stride: s,
            padding: k / 2,
        };
        let x = Var::randn(0f32, 1.0, (batch, ci, h, w), &dev)?;
        let wt = Var::randn(0f32, 0.1, (co, ci, k, k), &dev)?;
        let flops = conv2d_flops(x.dims(), wt.dims(), cfg)?;
        let reps = if h * w > 2000 { 5 } else { 15 };
        let old_f = median_ms(
            || drop(x.as_tensor().conv2d(wt.as_tensor(), k / 2, s, 1, 1)),
            reps,
        );
        let new_f = median_ms(|| drop(conv2d(x.as_tensor(), wt.as_tensor(), cfg)), reps);
        let train = |ours: bool| -> candle_core::Result<()> {
            let y: Tensor = if ours {
                conv2d(x.as_tensor(), wt.as_tensor(), cfg)?
            } else {
                x.as_tensor().conv2d(wt.as_tensor(), k / 2, s, 1, 1)?
            };
            let _ = y.sum_all()?.backward()?;
            Ok(())
        };
        // candle's input gradient fails on strides that do not divide the
        // padded extent; report it as not measured there.
        let old_t = if train(false).is_ok() {
            median_ms(|| drop(train(false)), reps)
        } else {
            f64::NAN
        };
        let new_t = median_ms(|| drop(train(true)), reps);
        let gf = |ms: f64, mult: f64| mult * flops / (ms * 1e6);
        println!(
            "{name:<26} {old_f:>6.2} ms {new_f:>6.2} ms {:>6.1}× {old_t:>6.1} ms {new_t:>6.1} ms {:>6.1}×   fwd {:.0} → {:.0} GFLOP/s, train {:.0} → {:.0} GFLOP/s",
            old_f / new_f,
            old_t / new_t,
            gf(old_f, 1.0),
            gf(new_f, 1.0),
            gf(old_t, 3.0),
            gf(new_t, 3.0),
        );
    }
    Ok(())
}
