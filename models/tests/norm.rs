//! The fused group norm (+ SiLU) against candle-nn's GroupNorm followed by
//! candle's SiLU, forward and every gradient, and a finite-difference check.

use candle_core::{DType, Device, Module, Tensor, Var};
use candle_nn::GroupNorm;
use phytac_models::norm::group_norm_act;

fn reference(
    x: &Tensor,
    g: &Tensor,
    b: &Tensor,
    groups: usize,
    silu: bool,
) -> candle_core::Result<Tensor> {
    let c = g.dim(0)?;
    let y = GroupNorm::new(g.clone(), b.clone(), c, groups, 1e-6)?.forward(x)?;
    if silu {
        candle_nn::ops::silu(&y)
    } else {
        Ok(y)
    }
}

#[test]
fn matches_candle_forward_and_gradients() -> candle_core::Result<()> {
    let dev = Device::Cpu;
    for (shape, groups, silu) in [
        ((2usize, 8usize, 5usize, 7usize), 4usize, true),
        ((3, 16, 4, 4), 8, false),
        ((1, 6, 9, 3), 3, true),
    ] {
        let x = Var::from_tensor(&Tensor::randn(0.5f64, 3.0, shape, &dev)?)?;
        let g = Var::from_tensor(&Tensor::randn(1f64, 0.3, shape.1, &dev)?)?;
        let b = Var::from_tensor(&Tensor::randn(0f64, 0.3, shape.1, &dev)?)?;
        // A loss with position-dependent weights, so no gradient is trivially zero.
        let wts = Tensor::randn(0f64, 1.0, shape, &dev)?;
        let ours = group_norm_act(&x, &g, &b, groups, 1e-6, silu)?;
        let theirs = reference(&x, &g, &b, groups, silu)?;
        let diff = (&ours - &theirs)?.abs()?.max_all()?.to_scalar::<f64>()?;
        assert!(diff < 1e-9, "{shape:?}: forward differs by {diff}");
        let go = (ours * &wts)?.sum_all()?.backward()?;
        let gt = (theirs * &wts)?.sum_all()?.backward()?;
        for (name, v) in [("x", &x), ("gamma", &g), ("beta", &b)] {
            let a = go.get(v).expect("our gradient");
            let r = gt.get(v).expect("candle gradient");
            let scale = r.abs()?.max_all()?.to_scalar::<f64>()?.max(1e-12);
            let d = (a - r)?.abs()?.max_all()?.to_scalar::<f64>()?;
            assert!(
                d / scale < 1e-8,
                "{shape:?} d{name}: relative {}",
                d / scale
            );
        }
    }
    Ok(())
}

#[test]
fn finite_differences_agree() -> candle_core::Result<()> {
    let dev = Device::Cpu;
    let shape = (2usize, 4usize, 3usize, 3usize);
    let x0 = Tensor::randn(0f64, 1.0, shape, &dev)?;
    let g = Tensor::randn(1f64, 0.2, 4, &dev)?;
    let b = Tensor::randn(0f64, 0.2, 4, &dev)?;
    let wts = Tensor::randn(0f64, 1.0, shape, &dev)?;
    let loss = |x: &Tensor| -> candle_core::Result<f64> {
        (group_norm_act(x, &g, &b, 2, 1e-6, true)? * &wts)?
            .sum_all()?
            .to_scalar::<f64>()
    };
    let xv = Var::from_tensor(&x0)?;
    let grads = (group_norm_act(&xv, &g, &b, 2, 1e-6, true)? * &wts)?
        .sum_all()?
        .backward()?;
    let analytic = grads
        .get(&xv)
        .expect("gradient")
        .flatten_all()?
        .to_vec1::<f64>()?;
    let base = x0.flatten_all()?.to_vec1::<f64>()?;
    let h = 1e-6;
    for i in (0..base.len()).step_by(5) {
        let mut p = base.clone();
        p[i] += h;
        let mut m = base.clone();
        m[i] -= h;
        let fd = (loss(&Tensor::from_vec(p, shape, &dev)?)?
            - loss(&Tensor::from_vec(m, shape, &dev)?)?)
            / (2.0 * h);
        assert!(
            (fd - analytic[i]).abs() < 1e-6 * (1.0 + fd.abs()),
            "element {i}: fd {fd} vs {}",
            analytic[i]
        );
    }
    let _ = DType::F64;
    Ok(())
}
