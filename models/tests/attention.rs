//! The fused attention against the same function composed from candle ops
//! (head split, batched matmuls, candle-nn's softmax, head merge): forward
//! and the three gradients, in f64 and f32, and a finite-difference check.

use candle_core::{DType, Device, Result, Tensor, Var, D};
use phytac_models::attention::attention;

/// Attention composed from candle ops.
fn reference(q: &Tensor, k: &Tensor, v: &Tensor, heads: usize) -> Result<Tensor> {
    let split = |x: &Tensor| -> Result<Tensor> {
        let (b, n, c) = x.dims3()?;
        x.reshape((b, n, heads, c / heads))?
            .transpose(1, 2)?
            .contiguous()
    };
    let (b, n, c) = q.dims3()?;
    let scale = 1.0 / ((c / heads) as f64).sqrt();
    let att = (split(q)?.matmul(&split(k)?.t()?)? * scale)?;
    let att = candle_nn::ops::softmax(&att, D::Minus1)?;
    att.matmul(&split(v)?)?.transpose(1, 2)?.reshape((b, n, c))
}

fn max_abs(t: &Tensor) -> Result<f64> {
    t.abs()?
        .flatten_all()?
        .max(0)?
        .to_dtype(DType::F64)?
        .to_scalar::<f64>()
}

#[test]
fn matches_the_composed_attention_forward_and_gradients() -> Result<()> {
    let dev = Device::Cpu;
    // (batch, queries, keys, channels, heads, dtype, tolerance): self- and
    // cross-attention shapes of the U-Net, one head, batch 1, odd sizes.
    let cases = [
        (2usize, 7usize, 7usize, 8usize, 2usize, DType::F64, 1e-10),
        (1, 5, 3, 6, 1, DType::F64, 1e-10),
        (3, 28, 3, 64, 4, DType::F64, 1e-10),
        (2, 112, 112, 32, 4, DType::F32, 2e-5),
        (1, 9, 4, 12, 3, DType::F32, 2e-5),
        // More queries than one tile of the forward's score buffer (128):
        // two full tiles and a partial one.
        (1, 300, 5, 16, 2, DType::F64, 1e-10),
        // The same odd sizes in f32: queries and keys that fill no whole
        // register block (16 queries, 4 keys or channels).
        (2, 7, 7, 8, 2, DType::F32, 2e-5),
        (3, 28, 3, 64, 4, DType::F32, 2e-5),
        (1, 300, 5, 16, 2, DType::F32, 2e-5),
    ];
    for (b, n, m, c, heads, dtype, tol) in cases {
        let var = |rows: usize| -> Result<Var> {
            Var::from_tensor(&Tensor::randn(0f64, 1.5, (b, rows, c), &dev)?.to_dtype(dtype)?)
        };
        let (q, k, v) = (var(n)?, var(m)?, var(m)?);
        let wts = Tensor::randn(0f64, 1.0, (b, n, c), &dev)?.to_dtype(dtype)?;
        let ours = attention(&q, &k, &v, heads)?;
        let theirs = reference(&q, &k, &v, heads)?;
        let what = format!("B {b}, N {n}, M {m}, C {c}, {heads} heads, {dtype:?}");
        let diff = max_abs(&(&ours - &theirs)?)? / max_abs(&theirs)?;
        assert!(diff < tol, "{what}: forward relative difference {diff:e}");
        let go = (ours * &wts)?.sum_all()?.backward()?;
        let gt = (theirs * &wts)?.sum_all()?.backward()?;
        for (var, name) in [(&q, "q"), (&k, "k"), (&v, "v")] {
            let (Some(a), Some(r)) = (go.get(var), gt.get(var)) else {
                panic!("{what}: no gradient for {name}");
            };
            let rel = max_abs(&(a - r)?)? / max_abs(r)?.max(1e-12);
            assert!(rel < tol, "{what}: d{name} relative difference {rel:e}");
        }
    }
    Ok(())
}

#[test]
fn gradients_pass_a_finite_difference_check() -> Result<()> {
    let dev = Device::Cpu;
    let (b, n, m, c, heads) = (2usize, 4usize, 3usize, 4usize, 2usize);
    let q0 = Tensor::randn(0f64, 1.0, (b, n, c), &dev)?;
    let k0 = Tensor::randn(0f64, 1.0, (b, m, c), &dev)?;
    let v0 = Tensor::randn(0f64, 1.0, (b, m, c), &dev)?;
    let wts = Tensor::randn(0f64, 1.0, (b, n, c), &dev)?;
    let (q, k, v) = (
        Var::from_tensor(&q0)?,
        Var::from_tensor(&k0)?,
        Var::from_tensor(&v0)?,
    );
    let grads = (attention(&q, &k, &v, heads)? * &wts)?
        .sum_all()?
        .backward()?;
    let loss = |q: &Tensor, k: &Tensor, v: &Tensor| -> Result<f64> {
        (attention(q, k, v, heads)? * &wts)?
            .sum_all()?
            .to_scalar::<f64>()
    };
    let h = 1e-6;
    for (which, var, base) in [(0, &q, &q0), (1, &k, &k0), (2, &v, &v0)] {
        let Some(g) = grads.get(var) else {
            panic!("no gradient for input {which}");
        };
        let g = g.flatten_all()?.to_vec1::<f64>()?;
        let flat = base.flatten_all()?.to_vec1::<f64>()?;
        for i in (0..flat.len()).step_by(3) {
            let at = |delta: f64| -> Result<f64> {
                let mut p = flat.clone();
                p[i] += delta;
                let t = Tensor::from_vec(p, base.shape(), &dev)?;
                match which {
                    0 => loss(&t, &k0, &v0),
                    1 => loss(&q0, &t, &v0),
                    _ => loss(&q0, &k0, &t),
                }
            };
            let fd = (at(h)? - at(-h)?) / (2.0 * h);
            assert!(
                (fd - g[i]).abs() < 1e-6 * (1.0 + fd.abs()),
                "input {which}, element {i}: fd {fd} vs analytic {}",
                g[i]
            );
        }
    }
    Ok(())
}

#[test]
fn mismatched_shapes_are_errors_not_panics() -> Result<()> {
    let dev = Device::Cpu;
    let q = Tensor::zeros((1, 4, 8), DType::F32, &dev)?;
    let k = Tensor::zeros((1, 3, 6), DType::F32, &dev)?;
    assert!(attention(&q, &k, &k, 2).is_err());
    assert!(attention(&q, &q, &q, 3).is_err(), "8 channels in 3 heads");
    assert!(attention(&q, &q, &q, 0).is_err());
    Ok(())
}
