use candle_core::{Device, Tensor};
fn main() -> candle_core::Result<()> {
    let dev = Device::Cpu;
    for n in [256usize, 512, 1024] {
        let a = Tensor::randn(0f32, 1.0, (n, n), &dev)?;
        let b = Tensor::randn(0f32, 1.0, (n, n), &dev)?;
        a.matmul(&b)?;
        let reps = (2_000_000_000 / (2 * n * n * n)).max(3);
        let s = std::time::Instant::now();
        for _ in 0..reps {
            a.matmul(&b)?;
        }
        let dt = s.elapsed().as_secs_f64() / reps as f64;
        println!("{n}: {:.1} GFLOP/s", 2.0 * (n * n * n) as f64 / dt / 1e9);
    }
    Ok(())
}
