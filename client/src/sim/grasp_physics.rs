//! Stability of a lifted grasp (docs/simulator.md), the true slip force by
//! bisection, and the grasp outcomes.
//!
//! Gravity is −z of the object frame. With each pad pressing with normal
//! force F_n and friction μ:
//! - **translational**: `2·μ·F_n ≥ M·(g + a)` — both pads' Coulomb friction
//!   carries the weight plus the lift's inertial load;
//! - **rotational** (soft-finger torsion): `M·(g + a)·r_⊥ ≤ μ·Σ_pads ∫ p·|r − r_cop| dA`
//!   — the friction moment of the two patches resists gravity's torque about
//!   the closing axis, r_⊥ being the horizontal lever arm of the centre of
//!   mass about that axis. (the condition is often written with M·g, the object at rest; under
//!   lift the same torque scales with g + a, as the translational load does.)
//!   The two conditions are checked separately, as the Phy-Tac paper states them; the coupled
//!   limit surface of a soft finger (force and moment sharing one friction
//!   budget) would demand somewhat more force off-centre.
//! - **damage**: `F_n ≥ F_damage`.

use super::contact::GraspContact;

/// Standard gravity, m/s².
pub const G: f64 = 9.81;

/// What holds the object and what loads it.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Load {
    /// Mass, kg.
    pub mass_kg: f64,
    /// Friction coefficient of this trial.
    pub friction: f64,
    /// Horizontal lever arm of the centre of mass about the closing axis, mm.
    pub lever_arm: f64,
    /// Normal force that damages the object, N.
    pub damage_force: f64,
}

/// The stability verdict at one closure.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Verdict {
    /// Normal force per pad, N.
    pub force: f64,
    /// Friction carries the weight.
    pub translational: bool,
    /// Friction moment resists gravity's torque.
    pub rotational: bool,
    /// The object is damaged.
    pub damaged: bool,
}

impl Verdict {
    /// Both stability conditions hold.
    pub fn stable(&self) -> bool {
        self.translational && self.rotational
    }
}

/// Checks the grasp at `closure` mm under lift acceleration `accel` m/s².
/// O(contact pixels) (the torsion integrals).
pub fn verdict(contact: &GraspContact, load: &Load, closure: f64, accel: f64) -> Verdict {
    let b = contact.balance(closure);
    let weight = load.mass_kg * (G + accel);
    let translational = 2.0 * load.friction * b.force >= weight;
    let rotational = if load.lever_arm <= 0.0 {
        b.force > 0.0
    } else {
        let (tl, _) = contact.left.torsion_integral(b.delta_left);
        let (tr, _) = contact.right.torsion_integral(b.delta_right);
        load.friction * (tl + tr) >= weight * load.lever_arm
    };
    Verdict {
        force: b.force,
        translational,
        rotational,
        damaged: b.force >= load.damage_force,
    }
}

/// The true slip force: the least normal force (per pad) for which both
/// stability conditions hold under `accel`, found by bisection of the closure
/// over the simulated contact (never from a formula). Returns the closure
/// and the force, or `None` when no closure up to `max_closure` mm holds.
pub fn slip_force(
    contact: &GraspContact,
    load: &Load,
    accel: f64,
    max_closure: f64,
) -> Option<(f64, f64)> {
    if !contact.touches() || !verdict(contact, load, max_closure, accel).stable() {
        return None;
    }
    let (mut lo, mut hi) = (0.0, max_closure);
    for _ in 0..50 {
        let mid = 0.5 * (lo + hi);
        if verdict(contact, load, mid, accel).stable() {
            hi = mid;
        } else {
            lo = mid;
        }
    }
    Some((hi, contact.balance(hi).force))
}

/// Outcome classes: SuG, StG, FOSG (docs/simulator.md).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Outcome {
    /// Lifted without falling.
    pub success: bool,
    /// Lifted with no slip and no rotation.
    pub stable: bool,
    /// Stable, undamaged, and `F_n ≤ 1.3·F_slip`.
    pub force_optimal: bool,
}

impl Outcome {
    /// Classifies a grasp held at `force` through a lift whose verdicts at
    /// every frame were `lift` (slip means translational failure; a rotation
    /// alone still lifts the object, tilted).
    pub fn classify(lift: &[Verdict], force: f64, slip_force: f64) -> Self {
        let success = lift.iter().all(|v| v.translational);
        let stable = success && lift.iter().all(|v| v.rotational);
        let damaged = lift.iter().any(|v| v.damaged);
        Self {
            success,
            stable,
            force_optimal: stable && !damaged && force <= 1.3 * slip_force,
        }
    }
}
