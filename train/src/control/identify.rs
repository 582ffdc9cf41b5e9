//! The offline error dynamics (A0, B0), identified by least squares on
//! recorded trajectories, and the latents they are identified on.

use nalgebra::DMatrix;
use phytac_image::RgbImage;
use phytac_models::control::ControlModel;
use phytac_models::phy_ldm::ModelError;

use super::TrackSet;

/// Encodes every frame of the set, in batches of 256.
pub fn encode_all(model: &ControlModel, set: &TrackSet) -> Result<Vec<Vec<f64>>, ModelError> {
    let mut out = Vec::with_capacity(set.images.len());
    for chunk in set.images.chunks(256) {
        let refs: Vec<&RgbImage> = chunk.iter().collect();
        out.extend(model.encode(&refs)?);
    }
    Ok(out)
}

/// S_scale: per-component standard deviation of the latents of every
/// in-contact frame (frames from `start` to `end`).
pub fn latent_scale(model: &ControlModel, set: &TrackSet) -> Result<Vec<f64>, ModelError> {
    let z = encode_all(model, set)?;
    let m = model.config.latent_dim;
    let in_contact: Vec<&Vec<f64>> = set
        .tracks
        .iter()
        .flat_map(|t| {
            t.frames
                .iter()
                .zip(&t.images)
                .filter(|(&n, _)| n >= t.start && n <= t.end)
                .map(|(_, &i)| &z[i])
        })
        .collect();
    let n = in_contact.len().max(1) as f64;
    Ok((0..m)
        .map(|k| {
            let mean = in_contact.iter().map(|z| z[k]).sum::<f64>() / n;
            let var = in_contact
                .iter()
                .map(|z| (z[k] - mean).powi(2))
                .sum::<f64>()
                / n;
            var.sqrt().max(1e-6)
        })
        .collect())
}

/// The least-squares fits of `e_{c+1} = A·e_c + B·Δu_c`.
///
/// The servo uses the goal-invariant one, `A = I`: the gripper does not
/// know the goal, so `z_{c+1} − z_c` cannot depend on `z_g`, and with
/// `e = diag(1/S)(z − z_g)` that forces `A = I` (a held gripper's frame
/// does not drift toward whatever goal was asked). The free fit is kept
/// for comparison: it predicts one step better (the shipped E_p: residual
/// 0.144 against 0.196), because on these trajectories e also stands for
/// where along the closure the gripper is, and the gain changes along it;
/// but its diagonal (0.82, 0.76, 1.01) says the force and area errors
/// decay with the gripper still, so an LQR designed on it neglects them
/// and chases the indentation where a goal asks for a mix no closure
/// makes.
#[derive(Debug, Clone)]
pub struct Identification {
    /// A0 of the goal-invariant model: the identity.
    pub a: DMatrix<f64>,
    /// B0 of the goal-invariant model: least squares of `e_{c+1} − e_c`
    /// on `Δu_c` through the origin.
    pub b: DMatrix<f64>,
    /// Transitions used.
    pub samples: usize,
    /// RMS of the goal-invariant model's one-step residual, in units of e.
    pub residual_rms: f64,
    /// RMS of ‖e_{c+1} − e_c‖ (the residual of the model A = I, B = 0).
    pub baseline_rms: f64,
    /// A of the unconstrained fit.
    pub free_a: DMatrix<f64>,
    /// B of the unconstrained fit.
    pub free_b: DMatrix<f64>,
    /// RMS of the unconstrained fit's one-step residual.
    pub free_residual_rms: f64,
}

/// Fits A0, B0 on every transition between consecutive in-contact frames
/// (`start` ≤ c < `end`) of the tracks, with each track's goal the latent of
/// its `best` frame and Δu_c = cmd_{c+1} − cmd_c: the goal-invariant model
/// (A = I, the one the servo uses) and, for comparison, the unconstrained
/// one. Ridge 1e-6 keeps the normal equations regular.
pub fn identify(
    model: &ControlModel,
    set: &TrackSet,
    z: &[Vec<f64>],
) -> Result<Identification, ModelError> {
    let m = model.config.latent_dim;
    let mut xs: Vec<f64> = Vec::new();
    let mut ys: Vec<f64> = Vec::new();
    for t in &set.tracks {
        let Some(best) = t.position(t.best) else {
            continue;
        };
        let goal = &z[t.images[best]];
        for c in 0..t.frames.len().saturating_sub(1) {
            let (n0, n1) = (t.frames[c], t.frames[c + 1]);
            if n1 != n0 + 1 || n0 < t.start || n1 > t.end {
                continue;
            }
            let e0 = model.error(&z[t.images[c]], goal);
            let e1 = model.error(&z[t.images[c + 1]], goal);
            xs.extend(e0.iter());
            xs.push(t.command_mm[c + 1] - t.command_mm[c]);
            ys.extend(e1.iter());
        }
    }
    let samples = xs.len() / (m + 1);
    if samples < 4 * (m + 1) {
        return Err(ModelError::Input(format!(
            "{samples} in-contact transitions are too few to identify A0 and B0"
        )));
    }
    let x = DMatrix::from_row_slice(samples, m + 1, &xs);
    let y = DMatrix::from_row_slice(samples, m, &ys);
    let gram = x.transpose() * &x + DMatrix::identity(m + 1, m + 1) * 1e-6;
    let theta = gram
        .cholesky()
        .ok_or_else(|| ModelError::Input("singular regression for A0, B0".into()))?
        .solve(&(x.transpose() * &y));
    // theta is (m+1) × m: rows are regressors, so [A B] = thetaᵀ.
    let ab = theta.transpose();
    let free_a = ab.columns(0, m).into_owned();
    let free_b = ab.columns(m, 1).into_owned();
    let rms = |r: &DMatrix<f64>| (r.norm_squared() / samples as f64).sqrt();
    let resid = &y - &x * &theta;
    let diff = &y - x.columns(0, m);
    // A = I: Δe = B·Δu, one regressor.
    let du = x.column(m);
    let du2 = du.norm_squared();
    if du2 <= 1e-12 {
        return Err(ModelError::Input(
            "the gripper never moved in the training transitions: B0 is not identifiable".into(),
        ));
    }
    let b = (diff.transpose() * du) / du2;
    let static_resid = &diff - du * b.transpose();
    Ok(Identification {
        a: DMatrix::identity(m, m),
        b: DMatrix::from_column_slice(m, 1, b.as_slice()),
        samples,
        residual_rms: rms(&static_resid),
        baseline_rms: rms(&diff),
        free_a,
        free_b,
        free_residual_rms: rms(&resid),
    })
}
