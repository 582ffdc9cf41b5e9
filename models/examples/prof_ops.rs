use candle_core::{DType, Device, Module, Tensor, Var};
use candle_nn::{VarBuilder, VarMap};
use phytac_models::conv::{Conv2d, ConvConfig};
fn med(mut f: impl FnMut() -> candle_core::Result<()>, n: usize) -> candle_core::Result<f64> {
    f()?;
    let mut t = Vec::new();
    for _ in 0..n {
        let s = std::time::Instant::now();
        f()?;
        t.push(s.elapsed().as_secs_f64() * 1e3);
    }
    t.sort_by(f64::total_cmp);
    Ok(t[t.len() / 2])
}
fn main() -> candle_core::Result<()> {
    phytac_models::compute::init_process();
    phytac_models::compute::run(|| -> candle_core::Result<()> {
        let dev = Device::Cpu;
        let map = VarMap::new();
        let vb = VarBuilder::from_varmap(&map, DType::F32, &dev);
        let same = ConvConfig {
            stride: 1,
            padding: 1,
        };
        let b = 16;
        let report = |name: &str,
                      x: &Var,
                      f: &dyn Fn(&Tensor) -> candle_core::Result<Tensor>|
         -> candle_core::Result<()> {
            let fwd = med(|| f(x.as_tensor()).map(drop), 30)?;
            let tr = med(
                || {
                    let y = f(x.as_tensor())?;
                    y.sum_all()?.backward().map(drop)
                },
                30,
            )?;
            println!("{name:<40} fwd {fwd:7.3} ms  fwd+bwd {tr:7.3} ms");
            Ok(())
        };
        let c1 = Conv2d::new(vb.pp("c1"), 32, 32, 3, same, true)?;
        report(
            "conv 32→32 14×8",
            &Var::randn(0f32, 1.0, (b, 32, 14, 8), &dev)?,
            &|x| c1.forward(x),
        )?;
        let c2 = Conv2d::new(vb.pp("c2"), 64, 64, 3, same, true)?;
        report(
            "conv 64→64 7×4",
            &Var::randn(0f32, 1.0, (b, 64, 7, 4), &dev)?,
            &|x| c2.forward(x),
        )?;
        let c3 = Conv2d::new(vb.pp("c3"), 128, 64, 3, same, true)?;
        report(
            "conv 128→64 7×4",
            &Var::randn(0f32, 1.0, (b, 128, 7, 4), &dev)?,
            &|x| c3.forward(x),
        )?;
        let c4 = Conv2d::new(vb.pp("c4"), 96, 32, 3, same, true)?;
        report(
            "conv 96→32 14×8",
            &Var::randn(0f32, 1.0, (b, 96, 14, 8), &dev)?,
            &|x| c4.forward(x),
        )?;
        let gn = phytac_models::nn::group_norm_silu(32, vb.pp("gn"))?;
        report(
            "gn+silu 32 14×8",
            &Var::randn(0f32, 1.0, (b, 32, 14, 8), &dev)?,
            &|x| gn.forward(x),
        )?;
        let ln = phytac_models::nn::LayerNorm::new(32, vb.pp("ln"))?;
        report(
            "layernorm 112×32",
            &Var::randn(0f32, 1.0, (b, 112, 32), &dev)?,
            &|x| ln.forward(x),
        )?;
        let lin = phytac_models::nn::linear(32, 128, vb.pp("lin"))?;
        report(
            "linear 32→128 on 112",
            &Var::randn(0f32, 1.0, (b, 112, 32), &dev)?,
            &|x| lin.forward(x),
        )?;
        report(
            "gelu 112×128",
            &Var::randn(0f32, 1.0, (b, 112, 128), &dev)?,
            &|x| phytac_models::act::gelu(x),
        )?;
        report(
            "softmax 4·16×112×112",
            &Var::randn(0f32, 1.0, (4 * b, 112, 112), &dev)?,
            &|x| phytac_models::act::softmax_last_dim(x),
        )?;
        let att = phytac_models::nn::Attention::new(vb.pp("att"), 32, 32, 4)?;
        report(
            "self-attention 112×32",
            &Var::randn(0f32, 1.0, (b, 112, 32), &dev)?,
            &|x| att.forward(x, None),
        )?;
        let st = phytac_models::nn::SpatialTransformer::new(vb.pp("st"), 32, 64, 4)?;
        let ctx = Tensor::randn(0f32, 1.0, (b, 3, 64), &dev)?;
        report(
            "spatial transformer 32 14×8",
            &Var::randn(0f32, 1.0, (b, 32, 14, 8), &dev)?,
            &|x| st.forward(x, &ctx),
        )?;
        let rb = phytac_models::nn::ResBlock::new(vb.pp("rb"), 32, 32, Some(256))?;
        let emb = Tensor::randn(0f32, 1.0, (b, 256), &dev)?;
        report(
            "resblock 32 14×8",
            &Var::randn(0f32, 1.0, (b, 32, 14, 8), &dev)?,
            &|x| rb.forward(x, Some(&emb)),
        )?;
        let st2 = phytac_models::nn::SpatialTransformer::new(vb.pp("st2"), 64, 64, 4)?;
        report(
            "spatial transformer 64 7×4",
            &Var::randn(0f32, 1.0, (b, 64, 7, 4), &dev)?,
            &|x| st2.forward(x, &ctx),
        )?;
        let rb2 = phytac_models::nn::ResBlock::new(vb.pp("rb2"), 64, 64, Some(256))?;
        report(
            "resblock 64 7×4",
            &Var::randn(0f32, 1.0, (b, 64, 7, 4), &dev)?,
            &|x| rb2.forward(x, Some(&emb)),
        )?;
        Ok(())
    })
}
