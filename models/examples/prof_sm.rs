use candle_core::{Device, Var};
fn main() -> candle_core::Result<()> {
    phytac_models::compute::init_process();
    phytac_models::compute::run(|| -> candle_core::Result<()> {
        let x = Var::randn(0f32, 1.0, (64, 112, 112), &Device::Cpu)?;
        let op = std::env::var("OP").unwrap_or_default();
        let s = std::time::Instant::now();
        for _ in 0..200 {
            let y = if op == "lin" {
                x.as_tensor().clone()
            } else {
                phytac_models::act::softmax_last_dim(x.as_tensor())?
            };
            y.sum_all()?.backward()?;
        }
        println!("{:.3} ms", s.elapsed().as_secs_f64() * 1e3 / 200.0);
        Ok(())
    })
}
