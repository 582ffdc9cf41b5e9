use candle_core::{DType, Device, Tensor};
use candle_nn::{VarBuilder, VarMap};
use phytac_models::unet::{Condition, UNet, UNetConfig};
fn main() -> candle_core::Result<()> {
    let dev = Device::Cpu;
    let env = |k: &str, d: usize| {
        std::env::var(k)
            .ok()
            .and_then(|s| s.parse().ok())
            .unwrap_or(d)
    };
    let (b, iters) = (env("B", 1), env("N", 200));
    let train = std::env::var("TRAIN").is_ok();
    let textures: Vec<String> = ["PLA", "Peel", "Steel"]
        .iter()
        .map(|s| s.to_string())
        .collect();
    let map = VarMap::new();
    let unet = UNet::new(
        VarBuilder::from_varmap(&map, DType::F32, &dev),
        UNetConfig::with_textures(&textures),
    )?;
    let z = Tensor::randn(0f32, 1.0, (b, 8, 14, 8), &dev)?;
    let t = Tensor::from_vec(vec![500f32; b], b, &dev)?;
    let c = Condition {
        mass_g: Tensor::from_vec(vec![50f32; b], b, &dev)?,
        texture: Tensor::from_vec(vec![1u32; b], b, &dev)?,
        command: None,
    };
    let run = || -> candle_core::Result<Vec<f64>> {
        let mut times = Vec::new();
        for _ in 0..iters {
            let t0 = std::time::Instant::now();
            let ctx = unet.embedder.forward(&c)?;
            let p = unet.forward(&z, &t, &z, &z, &ctx)?;
            if train {
                (p - &z)?.sqr()?.mean_all()?.backward()?;
            }
            times.push(t0.elapsed().as_secs_f64() * 1e3);
        }
        Ok(times)
    };
    phytac_models::compute::init_process();
    let mut times = phytac_models::compute::run(run)?;
    times.sort_by(f64::total_cmp);
    println!(
        "B={b} train={train}: median {:.2} ms, min {:.2} ms",
        times[times.len() / 2],
        times[0]
    );
    Ok(())
}
