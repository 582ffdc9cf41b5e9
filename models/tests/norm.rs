//! The fused group norm (+ SiLU) against candle-nn's GroupNorm followed by
//! candle's SiLU, and the fused layer norm against candle-nn's
//! `layer_norm_slow`: forward and every gradient, and finite-difference checks.

use candle_core::{DType, Device, Module, Tensor, Var};
use candle_nn::GroupNorm;
use phytac_models::norm::{group_norm_act, layer_norm};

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

/// The fused layer norm against `candle_nn::ops::layer_norm_slow`: forward
/// and the three gradients, in f64 (to 1e-9) and f32 (to 1e-5), on row
/// lengths of the networks (32, 64) and odd ones, with enough rows to take
/// the parallel path.
#[test]
fn layer_norm_matches_candle_forward_and_gradients() -> candle_core::Result<()> {
    let dev = Device::Cpu;
    for (shape, dtype, tol) in [
        ((2usize, 7usize, 5usize), DType::F64, 1e-9),
        ((3, 112, 32), DType::F64, 1e-9),
        ((16, 112, 64), DType::F32, 1e-5),
        ((4, 9, 1), DType::F32, 1e-5),
    ] {
        let len = shape.2;
        let x = Var::from_tensor(&Tensor::randn(0.5f64, 3.0, shape, &dev)?.to_dtype(dtype)?)?;
        let g = Var::from_tensor(&Tensor::randn(1f64, 0.3, len, &dev)?.to_dtype(dtype)?)?;
        let b = Var::from_tensor(&Tensor::randn(0f64, 0.3, len, &dev)?.to_dtype(dtype)?)?;
        let wts = Tensor::randn(0f64, 1.0, shape, &dev)?.to_dtype(dtype)?;
        let ours = layer_norm(&x, &g, &b, 1e-5)?;
        let theirs = candle_nn::ops::layer_norm_slow(&x, &g, &b, 1e-5)?;
        let max = |t: &Tensor| -> candle_core::Result<f64> {
            t.abs()?
                .flatten_all()?
                .max(0)?
                .to_dtype(DType::F64)?
                .to_scalar::<f64>()
        };
        let diff = max(&(&ours - &theirs)?)?;
        assert!(
            diff < tol * 10.0,
            "{shape:?} {dtype:?}: forward differs by {diff}"
        );
        let go = (ours * &wts)?.sum_all()?.backward()?;
        let gt = (theirs * &wts)?.sum_all()?.backward()?;
        for (name, v) in [("x", &x), ("gamma", &g), ("beta", &b)] {
            let (Some(a), Some(r)) = (go.get(v), gt.get(v)) else {
                panic!("{shape:?}: no gradient for {name}");
            };
            let rel = max(&(a - r)?)? / max(r)?.max(1e-12);
            assert!(rel < tol, "{shape:?} {dtype:?} d{name}: relative {rel}");
        }
    }
    Ok(())
}

#[test]
fn layer_norm_gradient_passes_a_finite_difference_check() -> candle_core::Result<()> {
    let dev = Device::Cpu;
    let shape = (3usize, 5usize);
    let x0 = Tensor::randn(0f64, 1.0, shape, &dev)?;
    let g = Tensor::randn(1f64, 0.2, 5, &dev)?;
    let b = Tensor::randn(0f64, 0.2, 5, &dev)?;
    let wts = Tensor::randn(0f64, 1.0, shape, &dev)?;
    let loss = |x: &Tensor| -> candle_core::Result<f64> {
        (layer_norm(x, &g, &b, 1e-5)? * &wts)?
            .sum_all()?
            .to_scalar::<f64>()
    };
    let xv = Var::from_tensor(&x0)?;
    let grads = (layer_norm(&xv, &g, &b, 1e-5)? * &wts)?
        .sum_all()?
        .backward()?;
    let Some(analytic) = grads.get(&xv) else {
        panic!("no gradient reached x");
    };
    let analytic = analytic.flatten_all()?.to_vec1::<f64>()?;
    let base = x0.flatten_all()?.to_vec1::<f64>()?;
    let h = 1e-6;
    for i in 0..base.len() {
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
    Ok(())
}

/// The f32 path (branch-free sigmoid) against the f64 one, forward and
/// input gradient, to f32 precision.
#[test]
fn group_norm_silu_in_f32_matches_f64() -> candle_core::Result<()> {
    let dev = Device::Cpu;
    let shape = (16usize, 32usize, 14usize, 8usize);
    let x64 = Var::from_tensor(&Tensor::randn(0.5f64, 3.0, shape, &dev)?)?;
    let g64 = Tensor::randn(1f64, 0.3, shape.1, &dev)?;
    let b64 = Tensor::randn(0f64, 0.3, shape.1, &dev)?;
    let wts64 = Tensor::randn(0f64, 1.0, shape, &dev)?;
    let x32 = Var::from_tensor(&x64.to_dtype(DType::F32)?)?;
    let f32_of = |t: &Tensor| t.to_dtype(DType::F32);
    let y64 = group_norm_act(&x64, &g64, &b64, 8, 1e-6, true)?;
    let y32 = group_norm_act(&x32, &f32_of(&g64)?, &f32_of(&b64)?, 8, 1e-6, true)?;
    let max = |t: &Tensor| -> candle_core::Result<f64> {
        t.abs()?
            .flatten_all()?
            .max(0)?
            .to_dtype(DType::F64)?
            .to_scalar::<f64>()
    };
    let diff = max(&(&y32.to_dtype(DType::F64)? - &y64)?)?;
    assert!(diff < 1e-5, "forward differs by {diff}");
    let d64 = (y64 * &wts64)?.sum_all()?.backward()?;
    let d32 = (y32 * f32_of(&wts64)?)?.sum_all()?.backward()?;
    let (Some(a), Some(r)) = (d32.get(&x32), d64.get(&x64)) else {
        panic!("no gradient reached x");
    };
    let rel = max(&(a.to_dtype(DType::F64)? - r)?)? / max(r)?;
    assert!(rel < 1e-5, "dx relative difference {rel}");
    Ok(())
}
