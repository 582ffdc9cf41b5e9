//! Statistics of E_p's latents along trajectories: rank correlation and
//! monotonicity in closure.

use phytac_models::control::ControlModel;

use super::TrackSet;

/// Spearman's rank correlation of two equally long samples (average ranks
/// for ties). `None` for fewer than 3 points or a constant sample.
pub fn spearman(x: &[f64], y: &[f64]) -> Option<f64> {
    if x.len() != y.len() || x.len() < 3 {
        return None;
    }
    let rank = |v: &[f64]| -> Vec<f64> {
        let mut idx: Vec<usize> = (0..v.len()).collect();
        idx.sort_by(|&a, &b| v[a].total_cmp(&v[b]));
        let mut r = vec![0.0; v.len()];
        let mut i = 0;
        while i < idx.len() {
            let mut j = i;
            while j + 1 < idx.len() && v[idx[j + 1]] == v[idx[i]] {
                j += 1;
            }
            let avg = (i + j) as f64 / 2.0 + 1.0;
            for &k in &idx[i..=j] {
                r[k] = avg;
            }
            i = j + 1;
        }
        r
    };
    let (rx, ry) = (rank(x), rank(y));
    let n = x.len() as f64;
    let mean = (n + 1.0) / 2.0;
    let cov: f64 = rx
        .iter()
        .zip(&ry)
        .map(|(a, b)| (a - mean) * (b - mean))
        .sum();
    let vx: f64 = rx.iter().map(|a| (a - mean).powi(2)).sum();
    let vy: f64 = ry.iter().map(|b| (b - mean).powi(2)).sum();
    if vx == 0.0 || vy == 0.0 {
        return None;
    }
    Some(cov / (vx * vy).sqrt())
}

/// Monotonicity of D toward the best frame on one track.
#[derive(Debug, Clone, serde::Serialize)]
pub struct TrackMonotonicity {
    /// The track.
    pub id: String,
    /// Category.
    pub category: String,
    /// Spearman(|frame − best|, D) over the frames from `start` to `end`.
    pub spearman_frames: Option<f64>,
    /// Spearman(|F − F_best|, D) over the same frames (simulated data).
    pub spearman_force: Option<f64>,
    /// D per frame from `start` to `end`.
    pub d: Vec<f64>,
    /// Their frame numbers.
    pub frames: Vec<u32>,
}

/// D_c = ‖diag(1/S)(E_p(x_c) − E_p(x_best))‖ on every in-contact frame of
/// each track, and its rank correlation with the distance to the best frame
/// (in frames, and in force where the truth has it).
pub fn monotonicity(
    model: &ControlModel,
    set: &TrackSet,
    z: &[Vec<f64>],
) -> Vec<TrackMonotonicity> {
    set.tracks
        .iter()
        .filter_map(|t| {
            let best = t.position(t.best)?;
            let goal = &z[t.images[best]];
            let keep: Vec<usize> = (0..t.frames.len())
                .filter(|&c| t.frames[c] >= t.start && t.frames[c] <= t.end)
                .collect();
            let d: Vec<f64> = keep
                .iter()
                .map(|&c| model.error(&z[t.images[c]], goal).norm())
                .collect();
            let dist_frames: Vec<f64> = keep
                .iter()
                .map(|&c| (f64::from(t.frames[c]) - f64::from(t.best)).abs())
                .collect();
            let spearman_force = t.force_n.as_ref().and_then(|f| {
                let fb = f[best];
                let dist: Vec<f64> = keep.iter().map(|&c| (f[c] - fb).abs()).collect();
                spearman(&dist, &d)
            });
            Some(TrackMonotonicity {
                id: t.id.clone(),
                category: t.category.clone(),
                spearman_frames: spearman(&dist_frames, &d),
                spearman_force,
                frames: keep.iter().map(|&c| t.frames[c]).collect(),
                d,
            })
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn spearman_reference_values() {
        // Perfectly monotone (any increasing map) → 1; reversed → −1.
        let x = [1.0, 2.0, 3.0, 4.0, 5.0];
        let y = [1.0, 4.0, 9.0, 16.0, 100.0];
        assert!((spearman(&x, &y).unwrap_or(0.0) - 1.0).abs() < 1e-12);
        let r: Vec<f64> = y.iter().rev().copied().collect();
        assert!((spearman(&x, &r).unwrap_or(0.0) + 1.0).abs() < 1e-12);
        // scipy.stats.spearmanr([1,2,3,4,5],[5,6,7,8,7]) = 0.8207826816681233
        let y = [5.0, 6.0, 7.0, 8.0, 7.0];
        assert!((spearman(&x, &y).unwrap_or(0.0) - 0.820_782_681_668_123_3).abs() < 1e-12);
        assert_eq!(spearman(&x, &[1.0; 5]), None);
    }
}
