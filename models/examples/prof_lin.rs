use candle_core::{DType, Device, Module, Var};
use candle_nn::{VarBuilder, VarMap};
fn main() -> candle_core::Result<()> {
    phytac_models::compute::init_process();
    phytac_models::compute::run(|| -> candle_core::Result<()> {
        let map = VarMap::new();
        let vb = VarBuilder::from_varmap(&map, DType::F32, &Device::Cpu);
        let nobias = std::env::var("NOBIAS").is_ok();
        let lin = if nobias {
            phytac_models::nn::linear_no_bias(32, 128, vb.pp("l"))?
        } else {
            phytac_models::nn::linear(32, 128, vb.pp("l"))?
        };
        let x = Var::randn(0f32, 1.0, (16, 112, 32), &Device::Cpu)?;
        let s = std::time::Instant::now();
        for _ in 0..500 {
            let y = lin.forward(x.as_tensor())?;
            y.sum_all()?.backward()?;
        }
        println!("{:.3} ms", s.elapsed().as_secs_f64() * 1e3 / 500.0);
        Ok(())
    })
}
