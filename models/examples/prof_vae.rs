use candle_core::{DType, Device, Tensor};
use candle_nn::{VarBuilder, VarMap};
use phytac_models::vae::{Vae, VaeConfig};
fn main() -> candle_core::Result<()> {
    phytac_models::compute::init_process();
    phytac_models::compute::run(|| -> candle_core::Result<()> {
        let dev = Device::Cpu;
        let map = VarMap::new();
        let cfg = VaeConfig {
            latent_channels: 8,
            ..VaeConfig::default()
        };
        let vae = Vae::new(VarBuilder::from_varmap(&map, DType::F32, &dev), cfg)?;
        let x = Tensor::randn(0f32, 0.5, (16, 3, 56, 32), &dev)?;
        let eps = Tensor::randn(0f32, 1.0, (16, 8, 14, 8), &dev)?;
        let mut t = Vec::new();
        for _ in 0..8 {
            let s = std::time::Instant::now();
            let o = vae.forward_train(&x, &eps)?;
            let l = ((o.reconstruction - &x)?.abs()?.mean_all()? + o.kl)?;
            l.backward()?;
            t.push(s.elapsed().as_secs_f64() * 1e3);
        }
        t.sort_by(f64::total_cmp);
        println!("VAE train b16 median {:.1} ms", t[t.len() / 2]);
        Ok(())
    })
}
