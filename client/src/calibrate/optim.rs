//! Derivative-free minimisation for the sensor fit: Nelder–Mead on a box.

/// A minimum found by [`nelder_mead`].
#[derive(Debug, Clone, PartialEq)]
pub struct Minimum {
    /// The argument.
    pub x: Vec<f64>,
    /// The cost there.
    pub cost: f64,
    /// Cost evaluations spent.
    pub evaluations: usize,
}

/// Minimises `cost` from `start` inside `[lower, upper]` with the adaptive
/// Nelder–Mead of Gao and Han (2012), whose coefficients keep the simplex
/// from collapsing in a few tens of dimensions. A point outside the box
/// costs what its clamp into the box costs plus a penalty growing with the
/// square of its distance outside (vertices are not clamped, so the
/// simplex never flattens onto a face). The first simplex steps
/// `step[i]` along each axis. Stops after `max_evaluations`, or when the
/// simplex's costs agree to `tolerance`. Costs `max_evaluations` calls at
/// most.
pub fn nelder_mead(
    cost: &mut dyn FnMut(&[f64]) -> f64,
    start: &[f64],
    step: &[f64],
    lower: &[f64],
    upper: &[f64],
    max_evaluations: usize,
    tolerance: f64,
) -> Minimum {
    let n = start.len();
    let nf = n as f64;
    let (alpha, gamma) = (1.0, 1.0 + 2.0 / nf);
    let (rho, sigma) = (0.75 - 1.0 / (2.0 * nf), 1.0 - 1.0 / nf);
    let clamped =
        |x: &[f64]| -> Vec<f64> { (0..n).map(|i| x[i].clamp(lower[i], upper[i])).collect() };
    let mut evaluations = 0usize;
    let mut eval = |x: &[f64], evaluations: &mut usize| {
        *evaluations += 1;
        let inside = clamped(x);
        let outside: f64 = (0..n)
            .map(|i| ((x[i] - inside[i]) / (upper[i] - lower[i]).max(1e-12)).powi(2))
            .sum();
        let c = cost(&inside);
        if c.is_finite() {
            c + (1.0 + c.abs()) * 1e3 * outside
        } else {
            f64::MAX
        }
    };
    let mut simplex: Vec<(Vec<f64>, f64)> = Vec::with_capacity(n + 1);
    let x0 = clamped(start);
    let c0 = eval(&x0, &mut evaluations);
    simplex.push((x0.clone(), c0));
    for i in 0..n {
        let mut x = x0.clone();
        x[i] += step[i];
        if x[i] > upper[i] {
            x[i] = x0[i] - step[i];
        }
        let c = eval(&x, &mut evaluations);
        simplex.push((x, c));
    }
    while evaluations < max_evaluations {
        simplex.sort_by(|a, b| a.1.total_cmp(&b.1));
        let (best, worst) = (simplex[0].1, simplex[n].1);
        if (worst - best).abs() <= tolerance * best.abs().max(1e-12) {
            break;
        }
        let centroid: Vec<f64> = (0..n)
            .map(|i| simplex[..n].iter().map(|(x, _)| x[i]).sum::<f64>() / nf)
            .collect();
        let toward = |t: f64| -> Vec<f64> {
            let x: Vec<f64> = (0..n)
                .map(|i| centroid[i] + t * (simplex[n].0[i] - centroid[i]))
                .collect();
            x
        };
        let xr = toward(-alpha);
        let cr = eval(&xr, &mut evaluations);
        if cr < simplex[0].1 {
            let xe = toward(-alpha * gamma);
            let ce = eval(&xe, &mut evaluations);
            simplex[n] = if ce < cr { (xe, ce) } else { (xr, cr) };
            continue;
        }
        if cr < simplex[n - 1].1 {
            simplex[n] = (xr, cr);
            continue;
        }
        let (xc, cc) = if cr < simplex[n].1 {
            let x = toward(-alpha * rho);
            let c = eval(&x, &mut evaluations);
            (x, c)
        } else {
            let x = toward(rho);
            let c = eval(&x, &mut evaluations);
            (x, c)
        };
        if cc < simplex[n].1.min(cr) {
            simplex[n] = (xc, cc);
            continue;
        }
        let x_best = simplex[0].0.clone();
        for vertex in simplex.iter_mut().skip(1) {
            let x: Vec<f64> = (0..n)
                .map(|i| x_best[i] + sigma * (vertex.0[i] - x_best[i]))
                .collect();
            let c = eval(&x, &mut evaluations);
            *vertex = (x, c);
        }
    }
    simplex.sort_by(|a, b| a.1.total_cmp(&b.1));
    let (x, _) = simplex.swap_remove(0);
    let x = clamped(&x);
    let cost = cost(&x);
    Minimum {
        x,
        cost,
        evaluations: evaluations + 1,
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn finds_the_rosenbrock_minimum_and_respects_the_box() {
        let mut rosen = |x: &[f64]| (1.0 - x[0]).powi(2) + 100.0 * (x[1] - x[0] * x[0]).powi(2);
        let m = nelder_mead(
            &mut rosen,
            &[-1.2, 1.0],
            &[0.5, 0.5],
            &[-5.0, -5.0],
            &[5.0, 5.0],
            5000,
            1e-14,
        );
        assert!(
            (m.x[0] - 1.0).abs() < 1e-3 && (m.x[1] - 1.0).abs() < 1e-3,
            "{m:?}"
        );
        // A minimum outside the box lands on its face.
        let mut shifted = |x: &[f64]| (x[0] - 3.0).powi(2) + x[1].powi(2);
        let m = nelder_mead(
            &mut shifted,
            &[0.0, 0.5],
            &[0.5, 0.5],
            &[-1.0, -1.0],
            &[2.0, 1.0],
            2000,
            1e-14,
        );
        assert!((m.x[0] - 2.0).abs() < 1e-6 && m.x[1].abs() < 1e-3, "{m:?}");
    }
}
