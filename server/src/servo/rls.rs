//! Recursive least squares with exponential forgetting for the latent error
//! dynamics `e_{c+1} = A·e_c + B·Δu_c`, with the safeguards a long-running
//! session needs: a bounded covariance (no wind-up when the gripper holds
//! still and the data carry no information), and a reset to the offline
//! model when the online one starts predicting worse than it.
//!
//! The servo refines B alone ([`RlsConfig::refine_a`] off): A = I is a
//! property of the plant, not an estimate (the gripper does not know the
//! goal), and a regressor `[e; Δu]` keeps teaching A while the gripper
//! holds still, from whatever the frames do then (settling, noise), until
//! the gain chases a component no closure can change. With `Δu` as the
//! only regressor, a frame without motion carries no information and
//! changes nothing.
//!
//! [`FirstOrderRls`] is the same estimator for two numbers: how the
//! gripper's fingers follow its command steps.

use nalgebra::{DMatrix, DVector, Matrix2, Vector2};

/// Settings of the estimator.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct RlsConfig {
    /// Forgetting factor λ ∈ (0, 1]: weight of a sample `c` steps old is λᶜ.
    pub forgetting: f64,
    /// Initial covariance scale: P₀ = p0·I (confidence in the offline model).
    pub p0: f64,
    /// Largest trace(P); beyond it P is scaled back (anti-wind-up). A
    /// gripper holding still grows P by 1/λ a frame (×10 in 2.9 s at 40 Hz
    /// and λ = 0.98); left unbounded, the first frame after a long HOLD
    /// would set B from one noisy sample.
    pub max_trace: f64,
    /// Reset when the online model's mean squared prediction error over the
    /// last `window` steps exceeds `divergence_ratio` × the offline model's.
    pub divergence_ratio: f64,
    /// Length of that comparison window.
    pub window: usize,
    /// Estimate A too (regressor `[e; Δu]`); off, A stays A0 and only B is
    /// refined (regressor `Δu`).
    pub refine_a: bool,
}

impl Default for RlsConfig {
    fn default() -> Self {
        Self {
            forgetting: 0.98,
            p0: 1.0,
            max_trace: 10.0,
            divergence_ratio: 4.0,
            window: 10,
            refine_a: false,
        }
    }
}

/// The estimator: Θ = [A B]ᵀ with regressor φ = [e; Δu], or Θ = Bᵀ with
/// φ = Δu when A is held at A0.
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct Rls {
    theta: DMatrix<f64>,
    theta0: DMatrix<f64>,
    /// A0 when A is not estimated.
    fixed_a: Option<DMatrix<f64>>,
    p: DMatrix<f64>,
    config: RlsConfig,
    n: usize,
    /// The last `window` squared prediction errors, online and offline,
    /// held to single precision: they only decide a reset, and every
    /// resume token carries them, in half the bytes.
    #[serde(with = "single_precision")]
    errors_online: Vec<f64>,
    #[serde(with = "single_precision")]
    errors_offline: Vec<f64>,
    /// Resets so far.
    pub resets: usize,
}

impl Rls {
    /// Starts from the offline model (A0 n×n, B0 n×m).
    pub fn new(a0: &DMatrix<f64>, b0: &DMatrix<f64>, config: RlsConfig) -> Self {
        let n = a0.nrows();
        let (theta, fixed_a) = if config.refine_a {
            let mut theta = DMatrix::zeros(n + b0.ncols(), n);
            theta.view_mut((0, 0), (n, n)).copy_from(&a0.transpose());
            theta
                .view_mut((n, 0), (b0.ncols(), n))
                .copy_from(&b0.transpose());
            (theta, None)
        } else {
            (b0.transpose(), Some(a0.clone()))
        };
        let d = theta.nrows();
        Self {
            theta0: theta.clone(),
            theta,
            fixed_a,
            p: DMatrix::identity(d, d) * config.p0,
            config,
            n,
            errors_online: Vec::new(),
            errors_offline: Vec::new(),
            resets: 0,
        }
    }

    /// The current A.
    pub fn a(&self) -> DMatrix<f64> {
        match &self.fixed_a {
            Some(a) => a.clone(),
            None => self.theta.view((0, 0), (self.n, self.n)).transpose(),
        }
    }

    /// The current B.
    pub fn b(&self) -> DMatrix<f64> {
        let first = self.state_regressors();
        let m = self.theta.nrows() - first;
        self.theta.view((first, 0), (m, self.n)).transpose()
    }

    /// Rows of Θ that multiply e: n when A is estimated, else none.
    fn state_regressors(&self) -> usize {
        if self.fixed_a.is_some() {
            0
        } else {
            self.n
        }
    }

    /// Trace of the covariance.
    pub fn trace(&self) -> f64 {
        self.p.trace()
    }

    /// One observation (e_c, Δu_c) → e_{c+1}. Non-finite data are ignored
    /// (returns false). O(d²·n) with d the regressor's length (n + m, or
    /// m when A is fixed).
    pub fn update(&mut self, e: &DVector<f64>, du: &DVector<f64>, e_next: &DVector<f64>) -> bool {
        let first = self.state_regressors();
        if e.len() != self.n || e_next.len() != self.n || du.len() != self.theta.nrows() - first {
            return false;
        }
        if e.iter()
            .chain(du.iter())
            .chain(e_next.iter())
            .any(|v| !v.is_finite())
        {
            return false;
        }
        let mut phi = DVector::zeros(self.theta.nrows());
        phi.rows_mut(0, first).copy_from(&e.rows(0, first));
        phi.rows_mut(first, du.len()).copy_from(du);
        // The part of e_{c+1} the estimate explains: all of it, or what
        // the fixed A leaves.
        let target = match &self.fixed_a {
            Some(a) => e_next - a * e,
            None => e_next.clone(),
        };
        let pred = self.theta.transpose() * &phi;
        let pred0 = self.theta0.transpose() * &phi;
        self.push_errors(
            (&target - &pred).norm_squared(),
            (&target - pred0).norm_squared(),
        );
        let lambda = self.config.forgetting;
        let p_phi = &self.p * &phi;
        let denom = lambda + phi.dot(&p_phi);
        let gain = &p_phi / denom;
        let innovation = target - pred;
        self.theta += &gain * innovation.transpose();
        self.p = (&self.p - &gain * p_phi.transpose()) / lambda;
        self.p = (&self.p + self.p.transpose()) * 0.5;
        let tr = self.p.trace();
        if !tr.is_finite() || tr > self.config.max_trace {
            let s = if tr.is_finite() {
                self.config.max_trace / tr
            } else {
                0.0
            };
            self.p = if s > 0.0 {
                &self.p * s
            } else {
                DMatrix::identity(self.p.nrows(), self.p.ncols()) * self.config.p0
            };
        }
        if self.diverging() {
            self.reset();
        }
        true
    }

    fn push_errors(&mut self, online: f64, offline: f64) {
        let w = self.config.window;
        self.errors_online.push(f64::from(online as f32));
        self.errors_offline.push(f64::from(offline as f32));
        if self.errors_online.len() > w {
            self.errors_online.remove(0);
            self.errors_offline.remove(0);
        }
    }

    fn diverging(&self) -> bool {
        if self.errors_online.len() < self.config.window {
            return false;
        }
        let on: f64 = self.errors_online.iter().sum();
        let off: f64 = self.errors_offline.iter().sum();
        !self.theta.iter().all(|v| v.is_finite())
            || on > self.config.divergence_ratio * off.max(1e-12)
    }

    /// Back to the offline model and the initial covariance.
    pub fn reset(&mut self) {
        self.theta = self.theta0.clone();
        self.p = DMatrix::identity(self.p.nrows(), self.p.ncols()) * self.config.p0;
        self.errors_online.clear();
        self.errors_offline.clear();
        self.resets += 1;
    }
}

/// Serde for values held to single precision: written as `f32`, read
/// back exactly.
mod single_precision {
    use serde::{Deserialize, Deserializer, Serialize, Serializer};

    pub fn serialize<S: Serializer>(values: &[f64], s: S) -> Result<S::Ok, S::Error> {
        values
            .iter()
            .map(|&v| v as f32)
            .collect::<Vec<f32>>()
            .serialize(s)
    }

    pub fn deserialize<'de, D: Deserializer<'de>>(d: D) -> Result<Vec<f64>, D::Error> {
        Ok(Vec::<f32>::deserialize(d)?
            .into_iter()
            .map(f64::from)
            .collect())
    }
}

/// Recursive least squares for a first-order response `y_{c+1} = α·y_c +
/// β·u_c`: the gripper's fingers (their motion per frame `y`) following
/// its command steps `u`. Forgetting, a bounded covariance, and a return
/// to the prior when an estimate is not finite. Eight numbers, so that it
/// rides in every resume token at little cost. O(1) per update.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct FirstOrderRls {
    theta: [f64; 2],
    prior: [f64; 2],
    p: [[f64; 2]; 2],
    forgetting: f64,
}

/// Covariance the first-order estimator starts from and returns to (P₀ =
/// this·I); its trace is kept within ten times that. Its data are steps
/// of about 0.1 mm, whose squares carry about 0.01 of information a frame:
/// 25 lets a handful of frames move the prior.
const FIRST_ORDER_P0: f64 = 25.0;

impl FirstOrderRls {
    /// Starts from the prior (α, β) with forgetting λ ∈ (0, 1].
    pub fn new(alpha: f64, beta: f64, forgetting: f64) -> Self {
        Self {
            theta: [alpha, beta],
            prior: [alpha, beta],
            p: [[FIRST_ORDER_P0, 0.0], [0.0, FIRST_ORDER_P0]],
            forgetting: forgetting.clamp(1e-3, 1.0),
        }
    }

    /// The current α.
    pub fn alpha(&self) -> f64 {
        self.theta[0]
    }

    /// The current β.
    pub fn beta(&self) -> f64 {
        self.theta[1]
    }

    /// One observation (y_c, u_c) → y_{c+1}; non-finite data are ignored
    /// (returns false).
    pub fn update(&mut self, y: f64, u: f64, y_next: f64) -> bool {
        if !(y.is_finite() && u.is_finite() && y_next.is_finite()) {
            return false;
        }
        let phi = Vector2::new(y, u);
        let p = Matrix2::new(self.p[0][0], self.p[0][1], self.p[1][0], self.p[1][1]);
        let theta = Vector2::new(self.theta[0], self.theta[1]);
        let lambda = self.forgetting;
        let p_phi = p * phi;
        let gain = p_phi / (lambda + phi.dot(&p_phi));
        let theta = theta + gain * (y_next - theta.dot(&phi));
        let p = (p - gain * p_phi.transpose()) / lambda;
        let p = (p + p.transpose()) * 0.5;
        self.theta = [theta[0], theta[1]];
        self.p = [[p[(0, 0)], p[(0, 1)]], [p[(1, 0)], p[(1, 1)]]];
        let trace = self.p[0][0] + self.p[1][1];
        let bound = 10.0 * FIRST_ORDER_P0;
        if !self.theta.iter().all(|t| t.is_finite()) || !trace.is_finite() {
            *self = Self::new(self.prior[0], self.prior[1], lambda);
        } else if trace > bound {
            let s = bound / trace;
            self.p.iter_mut().flatten().for_each(|v| *v *= s);
        }
        true
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::{Rng, SeedableRng};

    #[test]
    fn recovers_a_known_system_under_noise() {
        let a_true = DMatrix::from_row_slice(2, 2, &[0.9, 0.1, -0.05, 0.8]);
        let b_true = DMatrix::from_row_slice(2, 1, &[0.5, -0.3]);
        // Start from a wrong offline model.
        let mut rls = Rls::new(
            &DMatrix::identity(2, 2),
            &DMatrix::zeros(2, 1),
            RlsConfig {
                forgetting: 0.995,
                p0: 100.0,
                refine_a: true,
                ..RlsConfig::default()
            },
        );
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(3);
        let mut e = DVector::from_vec(vec![1.0, -0.5]);
        for _ in 0..2000 {
            let du = DVector::from_vec(vec![rng.random_range(-1.0..1.0)]);
            let noise = DVector::from_fn(2, |_, _| 0.01 * (rng.random::<f64>() - 0.5));
            let e_next = &a_true * &e + &b_true * &du + noise;
            assert!(rls.update(&e, &du, &e_next));
            e = e_next;
        }
        assert!((rls.a() - &a_true).abs().max() < 0.01, "A = {}", rls.a());
        assert!((rls.b() - &b_true).abs().max() < 0.01, "B = {}", rls.b());
    }

    #[test]
    fn recovers_b_of_a_goal_invariant_plant_under_noise() {
        let b_true = DMatrix::from_row_slice(3, 1, &[-0.6, -0.5, -0.3]);
        let a = DMatrix::identity(3, 3);
        let mut rls = Rls::new(
            &a,
            &DMatrix::from_row_slice(3, 1, &[-0.2, -0.2, -0.2]),
            RlsConfig::default(),
        );
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(5);
        let mut e = DVector::from_vec(vec![-2.0, -1.5, 0.4]);
        for _ in 0..500 {
            let du = DVector::from_vec(vec![rng.random_range(-0.2..0.2)]);
            let noise = DVector::from_fn(3, |_, _| 0.002 * (rng.random::<f64>() - 0.5));
            let e_next = &e + &b_true * &du + noise;
            assert!(rls.update(&e, &du, &e_next));
            e = e_next;
        }
        assert_eq!(rls.a(), a, "A is not estimated");
        assert!((rls.b() - &b_true).abs().max() < 0.01, "B = {}", rls.b());
    }

    #[test]
    fn a_still_gripper_teaches_nothing() {
        // The servo parked short of a goal it cannot reach: e constant,
        // Δu = 0, the frames jittering. B must stay what it was; the
        // estimator of [A B] drifts on the same data.
        let a0 = DMatrix::from_row_slice(2, 2, &[0.8, 0.1, 0.0, 1.0]);
        let b0 = DMatrix::from_row_slice(2, 1, &[-0.5, -0.4]);
        let mut b_only = Rls::new(&a0, &b0, RlsConfig::default());
        let mut full = Rls::new(
            &a0,
            &b0,
            RlsConfig {
                refine_a: true,
                ..RlsConfig::default()
            },
        );
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(9);
        let e = DVector::from_vec(vec![0.5, -0.2]);
        let still = DVector::zeros(1);
        for _ in 0..60 {
            let jitter = DVector::from_fn(2, |_, _| 0.01 * (rng.random::<f64>() - 0.5));
            let e_next = &e + jitter;
            b_only.update(&e, &still, &e_next);
            full.update(&e, &still, &e_next);
        }
        assert_eq!(b_only.b(), b0);
        assert_eq!(b_only.a(), a0);
        assert!((full.a() * &e - &e).norm() < 0.05, "learns A·e = e");
        assert!((full.a() - &a0).abs().max() > 0.05, "and so moves A");
    }

    #[test]
    fn a_long_hold_does_not_let_one_frame_flip_b() {
        // Five minutes of HOLD at 40 Hz, then the gripper moves once with
        // a frame whose change is all noise, against the motion.
        let b0 = DMatrix::from_row_slice(3, 1, &[-0.6, -0.5, -0.3]);
        let mut rls = Rls::new(&DMatrix::identity(3, 3), &b0, RlsConfig::default());
        let e = DVector::from_vec(vec![0.05, -0.03, 0.02]);
        for _ in 0..12_000 {
            rls.update(&e, &DVector::zeros(1), &e);
        }
        let du = DVector::from_element(1, -0.2);
        let e_next = &e - DVector::from_vec(vec![0.03, 0.03, 0.03]);
        rls.update(&e, &du, &e_next);
        let b = rls.b();
        assert!(
            b.iter().zip(b0.iter()).all(|(x, x0)| x * x0 > 0.0),
            "B = {b}: closing must still raise every component"
        );
    }

    #[test]
    fn covariance_stays_bounded_without_excitation() {
        let mut rls = Rls::new(
            &DMatrix::identity(2, 2),
            &DMatrix::zeros(2, 1),
            RlsConfig::default(),
        );
        let zero = DVector::zeros(2);
        let du = DVector::zeros(1);
        for _ in 0..5000 {
            rls.update(&zero, &du, &zero);
        }
        assert!(rls.trace() <= RlsConfig::default().max_trace * 1.0001);
    }

    #[test]
    fn non_finite_data_are_refused() {
        let mut rls = Rls::new(
            &DMatrix::identity(1, 1),
            &DMatrix::zeros(1, 1),
            RlsConfig::default(),
        );
        let nan = DVector::from_vec(vec![f64::NAN]);
        let one = DVector::from_vec(vec![1.0]);
        assert!(!rls.update(&nan, &one, &one));
        assert_eq!(rls.a()[(0, 0)], 1.0);
    }

    #[test]
    fn a_first_order_response_is_recovered() {
        // The simulated gripper: a 60 ms lag at 40 Hz, half its command
        // taken up by the contact's compliance.
        let (alpha, beta) = (
            (-0.025f64 / 0.06).exp(),
            0.5 * (1.0 - (-0.025f64 / 0.06).exp()),
        );
        let mut est = FirstOrderRls::new(0.2, 0.8, 0.9);
        let mut y = 0.0;
        for c in 0..60 {
            // A closing staircase with reversals: exciting enough.
            let u = if (c / 7) % 2 == 0 { -0.2 } else { 0.1 };
            let next = alpha * y + beta * u;
            assert!(est.update(y, u, next));
            y = next;
        }
        assert!(
            (est.alpha() - alpha).abs() < 0.01 && (est.beta() - beta).abs() < 0.01,
            "({:.4}, {:.4}) against ({alpha:.4}, {beta:.4})",
            est.alpha(),
            est.beta()
        );
        let before = est;
        assert!(!est.update(f64::NAN, 0.1, 0.0));
        assert_eq!(est, before, "a NaN changes nothing");
    }
}
