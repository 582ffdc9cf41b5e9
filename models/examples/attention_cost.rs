//! The fused attention's forward at the U-Net's shapes (self-attention
//! over 112 and 28 positions, cross-attention to 3 tokens; 4 heads), on
//! one lane: median µs and GFLOP/s of 4·B·N·M·C flops.
//!
//! `cargo run --release -p phytac-models --example attention_cost`
use candle_core::{Device, Tensor};
use std::time::Instant;

fn median_us(f: impl Fn() -> candle_core::Result<Tensor>, reps: usize) -> candle_core::Result<f64> {
    f()?;
    let mut ts = Vec::new();
    for _ in 0..reps {
        let s = Instant::now();
        f()?;
        ts.push(s.elapsed().as_secs_f64() * 1e6);
    }
    ts.sort_by(f64::total_cmp);
    Ok(ts[ts.len() / 2])
}

fn main() -> anyhow::Result<()> {
    phytac_models::compute::init_process()?;
    let dev = Device::Cpu;
    phytac_models::compute::run_serial(|| -> anyhow::Result<()> {
        for (b, n, m, c) in [
            (1, 112, 112, 32),
            (4, 112, 112, 32),
            (1, 112, 3, 32),
            (1, 28, 28, 64),
            (1, 28, 3, 64),
        ] {
            let q = Tensor::randn(0f32, 1.0, (b, n, c), &dev)?;
            let k = Tensor::randn(0f32, 1.0, (b, m, c), &dev)?;
            let v = Tensor::randn(0f32, 1.0, (b, m, c), &dev)?;
            let us = median_us(|| phytac_models::attention::attention(&q, &k, &v, 4), 2000)?;
            let flops = 4.0 * (b * n * m * c) as f64;
            println!(
                "b{b} n{n} m{m} c{c}: {us:.1} µs, {:.2} GFLOP/s",
                flops / us / 1e3
            );
        }
        Ok(())
    })
}
