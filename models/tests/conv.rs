//! The GEMM convolution against candle's own conv2d: forward, both
//! gradients, a finite-difference check, and a training run.

use candle_core::{DType, Device, Module, Tensor, Var};
use candle_nn::{Optimizer, VarBuilder, VarMap};
use phytac_models::conv::{conv2d, Conv2d, ConvConfig};

/// (batch, c_in, h, w, c_out, kernel, stride, padding)
type ConvShape = (usize, usize, usize, usize, usize, usize, usize, usize);

/// Odd sizes, 1×1, stride 2, batch 1, and 3×3 and 5×5 at stride 1. Two
/// have more output positions per sample than one block of columns (512),
/// at batch 1 and 2, and one has several blocks of whole output rows (40
/// rows of 30), which the forward builds its columns by.
const SHAPES: [ConvShape; 14] = [
    (1, 3, 7, 9, 4, 3, 1, 1),
    (2, 5, 8, 8, 6, 1, 1, 0),
    (3, 4, 9, 7, 5, 3, 2, 1),
    (2, 3, 10, 11, 2, 3, 2, 0),
    (1, 8, 5, 5, 8, 1, 2, 0),
    (4, 2, 6, 6, 3, 3, 1, 0),
    (2, 16, 16, 28, 32, 3, 1, 1),
    (1, 7, 13, 5, 3, 5, 1, 2),
    (1, 3, 30, 40, 4, 3, 1, 1),
    (2, 3, 24, 45, 5, 3, 1, 1),
    (2, 32, 16, 28, 32, 3, 1, 1),
    (2, 22, 9, 12, 5, 3, 1, 0),
    (1, 16, 13, 11, 4, 5, 1, 2),
    (1, 24, 40, 30, 8, 3, 1, 1),
];

fn rel_err(a: &Tensor, b: &Tensor) -> f32 {
    let diff = (a - b)
        .and_then(|d| d.abs())
        .and_then(|d| d.flatten_all())
        .and_then(|d| d.max(0));
    let scale = b.abs().and_then(|d| d.flatten_all()).and_then(|d| d.max(0));
    let d = diff.and_then(|d| d.to_scalar::<f32>()).expect("diff");
    let s = scale.and_then(|d| d.to_scalar::<f32>()).expect("scale");
    d / s.max(1e-6)
}

#[test]
fn forward_and_both_gradients_match_candle_conv2d() -> candle_core::Result<()> {
    let dev = Device::Cpu;
    for &(b, ci, h, w, co, k, s, p) in &SHAPES {
        let x = Var::randn(0f32, 1.0, (b, ci, h, w), &dev)?;
        let wt = Var::randn(0f32, 1.0, (co, ci, k, k), &dev)?;
        let ours = conv2d(
            x.as_tensor(),
            wt.as_tensor(),
            ConvConfig {
                stride: s,
                padding: p,
            },
        )?;
        let theirs = x.as_tensor().conv2d(wt.as_tensor(), p, s, 1, 1)?;
        assert_eq!(ours.dims(), theirs.dims());
        let e = rel_err(&ours, &theirs);
        assert!(
            e < 1e-4,
            "{:?}: forward rel err {e}",
            (b, ci, h, w, co, k, s, p)
        );

        // A random linear functional of the output, so every output element
        // carries a distinct gradient.
        // candle's own conv2d backward returns a wrongly sized input
        // gradient when the stride does not divide (H + 2p − k) (its
        // transposed convolution lacks the output padding), so those shapes
        // are checked against finite differences below instead.
        if (h + 2 * p - k) % s != 0 || (w + 2 * p - k) % s != 0 {
            continue;
        }
        let r = Tensor::randn(0f32, 1.0, theirs.dims(), &dev)?;
        let g_ours = (ours * &r)?.sum_all()?.backward()?;
        let g_theirs = (theirs * &r)?.sum_all()?.backward()?;
        for (v, name) in [(&x, "input"), (&wt, "kernel")] {
            let a = g_ours.get(v).expect("our gradient");
            let bb = g_theirs.get(v).expect("candle's gradient");
            let e = rel_err(a, bb);
            assert!(
                e < 1e-4,
                "{:?}: {name} gradient rel err {e}",
                (b, ci, h, w, co, k, s, p)
            );
        }
    }
    Ok(())
}

#[test]
fn gradients_pass_a_finite_difference_check() -> candle_core::Result<()> {
    // Strided, and stride 1 with many channels.
    finite_difference_check((2, 3, 5, 6), (4, 3, 3, 3), 2, 1)?;
    finite_difference_check((2, 22, 4, 5), (3, 22, 3, 3), 1, 1)
}

fn finite_difference_check(
    x_dims: (usize, usize, usize, usize),
    w_dims: (usize, usize, usize, usize),
    stride: usize,
    padding: usize,
) -> candle_core::Result<()> {
    // f64, so central differences with h = 1e-5 are accurate to ~1e-9.
    let dev = Device::Cpu;
    let cfg = ConvConfig { stride, padding };
    let x0 = Tensor::randn(0f64, 1.0, x_dims, &dev)?;
    let w0 = Tensor::randn(0f64, 1.0, w_dims, &dev)?;
    let y_dims = conv2d(&x0, &w0, cfg)?.dims().to_vec();
    let r = Tensor::randn(0f64, 1.0, y_dims, &dev)?;
    let loss = |x: &Tensor, w: &Tensor| -> candle_core::Result<f64> {
        (conv2d(x, w, cfg)? * &r)?.sum_all()?.to_scalar::<f64>()
    };
    let x = Var::from_tensor(&x0)?;
    let w = Var::from_tensor(&w0)?;
    let grads = (conv2d(x.as_tensor(), w.as_tensor(), cfg)? * &r)?
        .sum_all()?
        .backward()?;
    let h = 1e-5;
    for (t0, var, other, is_x) in [(&x0, &x, &w0, true), (&w0, &w, &x0, false)] {
        let analytic: Vec<f64> = grads.get(var).expect("gradient").flatten_all()?.to_vec1()?;
        let base: Vec<f64> = t0.flatten_all()?.to_vec1()?;
        for i in (0..base.len()).step_by(7) {
            let bump = |d: f64| -> candle_core::Result<f64> {
                let mut v = base.clone();
                v[i] += d;
                let t = Tensor::from_vec(v, t0.dims(), &dev)?;
                if is_x {
                    loss(&t, other)
                } else {
                    loss(other, &t)
                }
            };
            let numeric = (bump(h)? - bump(-h)?) / (2.0 * h);
            assert!(
                (numeric - analytic[i]).abs() <= 1e-6 * (1.0 + numeric.abs()),
                "{} [{i}]: numeric {numeric} vs analytic {}",
                if is_x { "input" } else { "kernel" },
                analytic[i]
            );
        }
    }
    Ok(())
}

/// Trains conv(3→8, 3×3) → ReLU → conv(8→1, 3×3) to regress a fixed target,
/// from the given initial weights, with either convolution.
fn train(init: &[Tensor], x: &Tensor, ours: bool, steps: usize) -> candle_core::Result<Vec<f32>> {
    let vars: Vec<Var> = init
        .iter()
        .map(Var::from_tensor)
        .collect::<candle_core::Result<_>>()?;
    let target = (x.sum_keepdim(1)?.tanh()? * 0.5)?;
    let mut opt = candle_nn::SGD::new(vars.clone(), 0.05)?;
    let pad1 = ConvConfig {
        stride: 1,
        padding: 1,
    };
    let bias = |v: &Var| v.as_tensor().reshape((1, v.dim(0)?, 1, 1));
    let mut losses = Vec::new();
    for _ in 0..steps {
        let conv = |x: &Tensor, w: &Var| -> candle_core::Result<Tensor> {
            if ours {
                conv2d(x, w.as_tensor(), pad1)
            } else {
                x.conv2d(w.as_tensor(), 1, 1, 1, 1)
            }
        };
        let h = conv(x, &vars[0])?.broadcast_add(&bias(&vars[1])?)?.relu()?;
        let y = conv(&h, &vars[2])?.broadcast_add(&bias(&vars[3])?)?;
        let loss = (y - &target)?.sqr()?.mean_all()?;
        losses.push(loss.to_scalar::<f32>()?);
        opt.backward_step(&loss)?;
    }
    Ok(losses)
}

#[test]
fn training_with_the_new_ops_follows_candles_loss_curve() -> candle_core::Result<()> {
    let dev = Device::Cpu;
    let init = vec![
        (Tensor::randn(0f32, 1.0, (8, 3, 3, 3), &dev)? * 0.3)?,
        Tensor::zeros(8, DType::F32, &dev)?,
        (Tensor::randn(0f32, 1.0, (1, 8, 3, 3), &dev)? * 0.2)?,
        Tensor::zeros(1, DType::F32, &dev)?,
    ];
    let x = Tensor::randn(0f32, 1.0, (8, 3, 12, 12), &dev)?;
    let a = train(&init, &x, true, 60)?;
    let b = train(&init, &x, false, 60)?;
    assert!(a[59] < 0.5 * a[0], "loss must fall: {} → {}", a[0], a[59]);
    for (i, (la, lb)) in a.iter().zip(&b).enumerate() {
        assert!(
            (la - lb).abs() <= 1e-3 * lb.abs().max(1e-6),
            "step {i}: {la} vs {lb}"
        );
    }
    Ok(())
}

#[test]
fn conv2d_layer_adds_its_bias_and_every_variable_gets_a_gradient() -> candle_core::Result<()> {
    let varmap = VarMap::new();
    let vb = VarBuilder::from_varmap(&varmap, DType::F32, &Device::Cpu);
    let layer = Conv2d::new(
        vb.pp("c"),
        4,
        6,
        3,
        ConvConfig {
            stride: 2,
            padding: 1,
        },
        true,
    )?;
    let x = Tensor::randn(0f32, 1.0, (2, 4, 9, 9), &Device::Cpu)?;
    let y = layer.forward(&x)?;
    assert_eq!(y.dims(), &[2, 6, 5, 5]);
    let grads = y.sqr()?.sum_all()?.backward()?;
    for var in varmap.all_vars() {
        let g = grads.get(&var).expect("gradient");
        let norm = g.sqr()?.sum_all()?.to_scalar::<f32>()?;
        assert!(norm > 0.0, "a variable got a zero gradient");
    }
    let mut opt = candle_nn::AdamW::new_lr(varmap.all_vars(), 1e-3)?;
    opt.backward_step(&y.sqr()?.mean_all()?)?;
    Ok(())
}

/// The fused channel bias against candle's broadcast add, per channel and
/// per (sample, channel), forward and both gradients.
#[test]
fn channel_bias_matches_broadcast_add() -> candle_core::Result<()> {
    use phytac_models::conv::add_channel_bias;
    let dev = Device::Cpu;
    // A linear layer's bias: [rows, C] with the bias on the last axis.
    let y2 = Var::randn(0f64, 1.0, (6, 5), &dev)?;
    let b2 = Var::randn(0f64, 1.0, 5, &dev)?;
    let w2 = Tensor::randn(0f64, 1.0, (6, 5), &dev)?;
    let ours = add_channel_bias(&y2, &b2)?;
    let theirs = y2.broadcast_add(&b2)?;
    assert!((&ours - &theirs)?.abs()?.max_all()?.to_scalar::<f64>()? < 1e-12);
    let go = (ours * &w2)?.sum_all()?.backward()?;
    let gt = (theirs * &w2)?.sum_all()?.backward()?;
    let (Some(a), Some(r)) = (go.get(&b2), gt.get(&b2)) else {
        panic!("no bias gradient on [rows, C]");
    };
    assert!((a - r)?.abs()?.max_all()?.to_scalar::<f64>()? < 1e-12);
    let shape = (3usize, 5usize, 4usize, 7usize);
    for per_sample in [false, true] {
        let y = Var::randn(0f64, 1.0, shape, &dev)?;
        let b = if per_sample {
            Var::randn(0f64, 1.0, (3, 5), &dev)?
        } else {
            Var::randn(0f64, 1.0, 5, &dev)?
        };
        let wts = Tensor::randn(0f64, 1.0, shape, &dev)?;
        let b4 = if per_sample {
            b.as_tensor().reshape((3, 5, 1, 1))?
        } else {
            b.as_tensor().reshape((1, 5, 1, 1))?
        };
        let ours = add_channel_bias(&y, &b)?;
        let theirs = y.broadcast_add(&b4)?;
        let err = (&ours - &theirs)?.abs()?.max_all()?.to_scalar::<f64>()?;
        assert!(
            err < 1e-12,
            "per_sample {per_sample}: forward differs by {err}"
        );
        let go = (ours * &wts)?.sum_all()?.backward()?;
        let gt = (theirs * &wts)?.sum_all()?.backward()?;
        for (v, name) in [(&y, "input"), (&b, "bias")] {
            let (Some(a), Some(r)) = (go.get(v), gt.get(v)) else {
                panic!("per_sample {per_sample}: no {name} gradient");
            };
            let err = (a - r)?.abs()?.max_all()?.to_scalar::<f64>()?;
            assert!(
                err < 1e-12,
                "per_sample {per_sample}: d{name} differs by {err}"
            );
        }
    }
    Ok(())
}
