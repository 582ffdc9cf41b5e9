//! Grasp geometry of phytac: contact-optimised ranking of grasp candidates
//! (the Phy-Tac paper's Eq. 1–2), shared by the service and the simulator.
//!
//! For the N best-scored candidates, each finger's contact patch is cut
//! from the object's surface in the pad frame ([`patch`]), scored by
//! roughness S_rough, normal consistency C_N and curvature non-uniformity
//! U_C, the terms are min-max normalised across the candidates, and
//! `F = α·S_rough + β·(1 − C_N) + γ·U_C`, `W_p = δ·(1 − S) + (1 − δ)·F`;
//! the least W_p wins ([`rank`]). [`sampler`] proposes antipodal candidates
//! when a caller has none; [`grasp`] holds poses, pad frames and the lever
//! arm of gravity about the closing axis. Everything here is plain Rust
//! over `nalgebra` types; the gRPC service only translates.

pub mod grasp;
pub mod kdtree;
pub mod patch;
pub mod pca;
pub mod sampler;
pub mod surface;
#[cfg(feature = "wire")]
pub mod wire;

use grasp::{Grasp, Pad};
use patch::{FingerPatch, PatchParams};
use surface::SurfaceCloud;

/// Depth band behind the nearest surface point that a patch keeps, mm, when
/// a caller names none: the indentation range of a 3–4 mm GelSight-type gel.
/// The contact-depth image maps [0, band] through viridis.
pub const DEFAULT_DEPTH_BAND_MM: f64 = 3.0;

/// Largest lever arm of the centre of mass about the closing axis that any
/// input (the wire, a data set's `lever_arm.txt`) may carry, mm: a metre,
/// far beyond any object a parallel gripper holds.
pub const MAX_LEVER_ARM_MM: f64 = 1000.0;

/// A ranking input error, naming the offending field (relative to the
/// message being validated; callers prefix their path with [`RankError::within`]).
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum RankError {
    /// A field has a value outside its domain.
    #[error("{field}: {reason}")]
    Invalid {
        /// Dotted field path, e.g. `candidates[2].closing_axis`.
        field: String,
        /// What is wrong with it.
        reason: String,
    },
}

impl RankError {
    /// An invalid-field error.
    pub fn invalid(field: impl Into<String>, reason: impl Into<String>) -> Self {
        Self::Invalid {
            field: field.into(),
            reason: reason.into(),
        }
    }

    /// Prefixes the field path with `prefix` (`prefix.field`).
    pub fn within(self, prefix: &str) -> Self {
        match self {
            Self::Invalid { field, reason } => Self::Invalid {
                field: format!("{prefix}.{field}"),
                reason,
            },
        }
    }
}

/// α, β, γ, δ of the ranking (docs/method.md).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Weights {
    /// Weight of S_rough in F.
    pub alpha: f64,
    /// Weight of (1 − C_N) in F.
    pub beta: f64,
    /// Weight of U_C in F.
    pub gamma: f64,
    /// Planner share of W_p.
    pub delta: f64,
}

impl Default for Weights {
    /// The paper's values: α = 0.2, β = 0.6, γ = 0.2, δ = 0.5.
    fn default() -> Self {
        Self {
            alpha: 0.2,
            beta: 0.6,
            gamma: 0.2,
            delta: 0.5,
        }
    }
}

impl Weights {
    /// Checks every weight is finite and in [0, 1].
    pub fn new(alpha: f64, beta: f64, gamma: f64, delta: f64) -> Result<Self, RankError> {
        for (v, name) in [
            (alpha, "alpha"),
            (beta, "beta"),
            (gamma, "gamma"),
            (delta, "delta"),
        ] {
            if !(v.is_finite() && (0.0..=1.0).contains(&v)) {
                return Err(RankError::invalid(
                    name,
                    format!("must lie in [0, 1], got {v}"),
                ));
            }
        }
        Ok(Self {
            alpha,
            beta,
            gamma,
            delta,
        })
    }
}

/// The three geometric terms of a candidate.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct Terms {
    /// Roughness (raw: mm).
    pub s_rough: f64,
    /// Normal consistency.
    pub c_n: f64,
    /// Curvature non-uniformity.
    pub u_c: f64,
}

/// A ranked candidate with every term that decided its place.
#[derive(Debug, Clone)]
pub struct RankedCandidate {
    /// Index into the candidate list given to [`rank`].
    pub index: usize,
    /// The pose.
    pub grasp: Grasp,
    /// W_p (least is best); +∞ when not in contact.
    pub w_p: f64,
    /// F from the normalised terms.
    pub f: f64,
    /// Mean of both fingers' raw terms.
    pub raw: Terms,
    /// Min-max normalised terms across the ranked candidates.
    pub normalized: Terms,
    /// Both fingers' patches: `[left, right]`.
    pub fingers: [FingerPatch; 2],
    /// Both fingers touch at least [`patch::MIN_PATCH_POINTS`] points.
    pub in_contact: bool,
    /// Lever arm of the cloud's centroid (the estimate of the centre of
    /// mass a robot without an object model has) about the closing axis,
    /// gravity along −z: [`Grasp::gravity_lever_arm`], mm. The goal model
    /// takes it, because the rotational slip condition makes the force a
    /// grasp needs grow with it.
    pub lever_arm_mm: f64,
}

/// Everything [`rank`] needs besides the geometry.
#[derive(Debug, Clone, Copy, Default)]
pub struct RankParams {
    /// Pad size.
    pub pad: Pad,
    /// α, β, γ, δ.
    pub weights: Weights,
    /// N; `None` means min(4, candidates).
    pub top_n: Option<usize>,
    /// Patch and depth-image parameters.
    pub patch: PatchParams,
}

/// Default N of the paper.
pub const DEFAULT_TOP_N: usize = 4;

/// Ranks the top-N candidates by W_p, least first; candidates whose pads do
/// not both touch the object follow, in planner order.
///
/// Cost: O(N·(n + m·k·log m)) for n cloud points and m patch points; about
/// 1 ms for N = 4 on a 20,000-point cloud (see `benches/rank.rs`).
pub fn rank(
    cloud: &SurfaceCloud,
    candidates: &[Grasp],
    params: &RankParams,
) -> Result<Vec<RankedCandidate>, RankError> {
    if candidates.is_empty() {
        return Err(RankError::invalid("candidates", "no candidates to rank"));
    }
    let n = match params.top_n {
        None => DEFAULT_TOP_N.min(candidates.len()),
        Some(0) => return Err(RankError::invalid("top_n", "must be ≥ 1")),
        Some(n) if n > candidates.len() => {
            return Err(RankError::invalid(
                "top_n",
                format!("{n} exceeds the {} candidates given", candidates.len()),
            ))
        }
        Some(n) => n,
    };
    let centroid = cloud.centroid();
    let mut order: Vec<usize> = (0..candidates.len()).collect();
    // Stable: equal scores keep the caller's order.
    order.sort_by(|&a, &b| candidates[b].score.total_cmp(&candidates[a].score));
    order.truncate(n);

    let score_one = |index: usize| {
        let grasp = candidates[index];
        let fingers = patch::grasp_patches(
            cloud.points(),
            cloud.normals(),
            &grasp,
            &params.pad,
            &params.patch,
        );
        let in_contact = fingers.iter().all(FingerPatch::in_contact);
        let [l, r] = [&fingers[0].terms, &fingers[1].terms];
        let raw = Terms {
            s_rough: 0.5 * (l.s_rough + r.s_rough),
            c_n: 0.5 * (l.c_n + r.c_n),
            u_c: 0.5 * (l.u_c + r.u_c),
        };
        RankedCandidate {
            index,
            grasp,
            w_p: f64::INFINITY,
            f: 0.0,
            raw,
            normalized: Terms::default(),
            fingers,
            in_contact,
            lever_arm_mm: grasp.gravity_lever_arm(&centroid),
        }
    };
    let mut ranked = parallel_map(&order, score_one);

    let contacting: Vec<usize> = (0..ranked.len())
        .filter(|&i| ranked[i].in_contact)
        .collect();
    let raws: Vec<Terms> = contacting.iter().map(|&i| ranked[i].raw).collect();
    let scores: Vec<f64> = contacting.iter().map(|&i| ranked[i].grasp.score).collect();
    for (j, c) in combine(&raws, &scores, &params.weights)
        .into_iter()
        .enumerate()
    {
        let cand = &mut ranked[contacting[j]];
        cand.normalized = c.normalized;
        cand.f = c.f;
        cand.w_p = c.w_p;
    }
    // Contacting candidates first by W_p (ties: higher planner score), the
    // rest after them in planner order (their W_p is +∞).
    ranked.sort_by(|a, b| {
        b.in_contact
            .cmp(&a.in_contact)
            .then(a.w_p.total_cmp(&b.w_p))
            .then(b.grasp.score.total_cmp(&a.grasp.score))
    });
    Ok(ranked)
}

/// Maps `f` over `items` on up to `available_parallelism` scoped threads,
/// keeping order. Candidates are independent and each costs about a
/// millisecond, so a request's latency drops with the cores; a thread spawn
/// costs ~20 µs, so one item runs inline.
fn parallel_map<T: Send>(items: &[usize], f: impl Fn(usize) -> T + Sync) -> Vec<T> {
    let threads = std::thread::available_parallelism()
        .map(|n| n.get())
        .unwrap_or(1)
        .min(items.len());
    if threads <= 1 {
        return items.iter().map(|&i| f(i)).collect();
    }
    let chunk = items.len().div_ceil(threads);
    std::thread::scope(|scope| {
        let f = &f;
        let handles: Vec<_> = items
            .chunks(chunk)
            .map(|part| scope.spawn(move || part.iter().map(|&i| f(i)).collect::<Vec<T>>()))
            .collect();
        handles
            .into_iter()
            .flat_map(|h| match h.join() {
                Ok(v) => v,
                // A panic in scoring is a bug; re-raise it on this thread so
                // the blocking task reports it instead of losing candidates.
                Err(p) => std::panic::resume_unwind(p),
            })
            .collect()
    })
}

/// F and W_p of one candidate (docs/method.md).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Combined {
    /// Normalised terms.
    pub normalized: Terms,
    /// F.
    pub f: f64,
    /// W_p.
    pub w_p: f64,
}

/// Min-max normalises each term across candidates and forms F and W_p.
///
/// A term equal on every candidate cannot discriminate between them; it is
/// normalised to its best value (0 for S_rough and U_C, 1 for C_N), so it adds
/// nothing to F. O(candidates).
pub fn combine(raw: &[Terms], scores: &[f64], w: &Weights) -> Vec<Combined> {
    let norm = |get: fn(&Terms) -> f64, best: f64| -> Vec<f64> {
        let lo = raw.iter().map(get).fold(f64::INFINITY, f64::min);
        let hi = raw.iter().map(get).fold(f64::NEG_INFINITY, f64::max);
        raw.iter()
            .map(|t| {
                if hi - lo > 1e-12 * hi.abs().max(1.0) {
                    (get(t) - lo) / (hi - lo)
                } else {
                    best
                }
            })
            .collect()
    };
    let s = norm(|t| t.s_rough, 0.0);
    let c = norm(|t| t.c_n, 1.0);
    let u = norm(|t| t.u_c, 0.0);
    (0..raw.len())
        .map(|i| {
            let f = w.alpha * s[i] + w.beta * (1.0 - c[i]) + w.gamma * u[i];
            Combined {
                normalized: Terms {
                    s_rough: s[i],
                    c_n: c[i],
                    u_c: u[i],
                },
                f,
                w_p: w.delta * (1.0 - scores[i]) + (1.0 - w.delta) * f,
            }
        })
        .collect()
}
