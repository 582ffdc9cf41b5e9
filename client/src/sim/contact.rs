//! Contact mechanics of one grasp: indentation, pressure, normal force,
//! centre of pressure and the friction moment each pad can resist.
//!
//! Assumptions, each the simplest that keeps the physics honest:
//! - **Quasi-static.** Forces balance at every frame; inertia enters only as
//!   the lift acceleration in the stability test.
//! - **Local springs (Winkler foundation).** Pressure is proportional to the
//!   local indentation, `p = k·d`; a thin elastic layer bonded to a rigid
//!   backing behaves so to first order, and it is the model behind
//!   Taxim-style simulators. Neighbouring points do not load each other
//!   (that coupling is the optical spreading in `sensor`).
//! - **Rigid-body closure.** For pad advance δ past first contact, the
//!   geometric indentation is `d = max(0, δ − (s − s_min))` with s the
//!   surface distance under the pad.
//! - **Springs in series.** A compliant object (Winkler modulus k_o) shares
//!   the indentation with the gel (k_g): `p = d·k_g·k_o/(k_g + k_o)`, and the
//!   gel takes `p/k_g` of it. A soft object therefore needs more closure —
//!   a wider contact — for the same force.
//! - **Free-floating object between the pads.** It shifts along the closing
//!   axis until both pads push equally (`F_L = F_R`), as an object held off
//!   the table does.

use super::sensor::{HeightField, SensorParams};

/// One pad's contact model, precomputed from its height field so a force
/// evaluation costs O(log n).
#[derive(Debug, Clone)]
pub struct PadContact {
    /// Gap of each pixel above the first-contact point, mm (+∞: no surface).
    gap: Vec<f64>,
    /// Finite gaps, sorted.
    sorted: Vec<f64>,
    /// prefix[i] = sum of sorted[..i].
    prefix: Vec<f64>,
    /// Effective Winkler modulus (series of gel and object), N/mm³.
    k_eff: f64,
    /// Gel modulus, N/mm³.
    k_gel: f64,
    /// Pixel area, mm².
    pixel_area: f64,
    /// Distance from the pad plane to first contact at the open pose, mm.
    first_contact: f64,
    width: usize,
    pixel_w: f64,
    pixel_h: f64,
    pad_w: f64,
    pad_h: f64,
}

impl PadContact {
    /// Builds the model. O(n log n) for n pixels.
    pub fn new(field: &HeightField, sensor: &SensorParams, object_stiffness: f64) -> Self {
        let first = field.first_contact();
        let gap: Vec<f64> = field.distance.iter().map(|&s| s - first).collect();
        let mut sorted: Vec<f64> = gap.iter().copied().filter(|g| g.is_finite()).collect();
        sorted.sort_by(f64::total_cmp);
        let mut prefix = Vec::with_capacity(sorted.len() + 1);
        prefix.push(0.0);
        for g in &sorted {
            prefix.push(prefix[prefix.len() - 1] + g);
        }
        let k_gel = sensor.gel_stiffness();
        Self {
            gap,
            sorted,
            prefix,
            k_eff: k_gel * object_stiffness / (k_gel + object_stiffness),
            k_gel,
            pixel_area: sensor.pixel_area(),
            first_contact: first,
            width: field.width as usize,
            pixel_w: sensor.pixel_width(),
            pixel_h: sensor.pixel_height(),
            pad_w: sensor.pad_width,
            pad_h: sensor.pad_height,
        }
    }

    /// Whether the pad sees the object at all.
    pub fn touches(&self) -> bool {
        self.first_contact.is_finite()
    }

    /// Distance from the pad plane to first contact at the open pose, mm.
    pub fn first_contact(&self) -> f64 {
        self.first_contact
    }

    /// Normal force at pad advance δ (mm past first contact), N:
    /// `k·A_px·Σ_{gap<δ}(δ − gap)`. O(log n).
    pub fn force(&self, delta: f64) -> f64 {
        if delta <= 0.0 {
            return 0.0;
        }
        let n = self.sorted.partition_point(|&g| g < delta);
        self.k_eff * self.pixel_area * (n as f64 * delta - self.prefix[n])
    }

    /// Area in contact at advance δ, mm².
    pub fn contact_area(&self, delta: f64) -> f64 {
        self.sorted.partition_point(|&g| g < delta) as f64 * self.pixel_area
    }

    /// The advance giving force `f` (bisection; +∞ if the pad never touches).
    pub fn advance_for_force(&self, f: f64) -> f64 {
        if !self.touches() {
            return f64::INFINITY;
        }
        let mut hi = 1.0;
        while self.force(hi) < f && hi < 1e4 {
            hi *= 2.0;
        }
        let mut lo = 0.0;
        for _ in 0..60 {
            let mid = 0.5 * (lo + hi);
            if self.force(mid) < f {
                lo = mid;
            } else {
                hi = mid;
            }
        }
        hi
    }

    /// The friction-moment integral `∫ p·|r − r_cop| dA` at advance δ, N·mm
    /// (multiply by μ for the torque the pad resists), and the centre of
    /// pressure in pad coordinates. O(contact pixels).
    pub fn torsion_integral(&self, delta: f64) -> (f64, (f64, f64)) {
        let (mut f, mut fx, mut fy) = (0.0, 0.0, 0.0);
        let mut contact = Vec::new();
        for (i, &g) in self.gap.iter().enumerate() {
            if g < delta {
                let p = self.k_eff * (delta - g);
                let (x, y) = self.pixel_xy(i);
                f += p;
                fx += p * x;
                fy += p * y;
                contact.push((p, x, y));
            }
        }
        if f <= 0.0 {
            return (0.0, (0.0, 0.0));
        }
        let (cx, cy) = (fx / f, fy / f);
        let moment: f64 = contact
            .iter()
            .map(|&(p, x, y)| p * ((x - cx).powi(2) + (y - cy).powi(2)).sqrt())
            .sum();
        (moment * self.pixel_area, (cx, cy))
    }

    /// The contact patch at advance δ: pressure (N/mm²) and pad
    /// coordinates (mm) of every pixel in contact. O(pixels).
    pub fn patch(&self, delta: f64) -> Vec<PatchPoint> {
        self.gap
            .iter()
            .enumerate()
            .filter(|(_, &g)| g < delta)
            .map(|(i, &g)| {
                let (x, y) = self.pixel_xy(i);
                PatchPoint {
                    pressure: self.k_eff * (delta - g),
                    x,
                    y,
                }
            })
            .collect()
    }

    /// The contact's effective normal Winkler modulus (gel and object in
    /// series), N/mm³.
    pub fn stiffness(&self) -> f64 {
        self.k_eff
    }

    /// Area of one pixel, mm².
    pub fn pixel_area(&self) -> f64 {
        self.pixel_area
    }

    /// The share of a closure (normal or tangential) the gel takes, the
    /// rest going into the object's own compliance: `k_eff / k_gel`, 1 for
    /// a rigid object.
    pub fn gel_share(&self) -> f64 {
        self.k_eff / self.k_gel
    }

    /// The gel's deepest indentation at advance δ, mm (0 out of contact):
    /// what the imprint's brightest point shows, whatever the object's own
    /// compliance took.
    pub fn peak_gel_indentation(&self, delta: f64) -> f64 {
        let share = self.k_eff / self.k_gel;
        self.sorted
            .first()
            .map_or(0.0, |&g_min| share * (delta - g_min).max(0.0))
    }

    /// The gel's indentation per pixel at advance δ, mm: the share of the
    /// closure the gel takes, `p / k_gel`.
    pub fn gel_indentation(&self, delta: f64) -> Vec<f64> {
        let share = self.k_eff / self.k_gel;
        self.gap
            .iter()
            .map(|&g| if g < delta { share * (delta - g) } else { 0.0 })
            .collect()
    }

    /// The geometric indentation per pixel (gel plus object), mm.
    pub fn indentation(&self, delta: f64) -> Vec<f64> {
        self.gap
            .iter()
            .map(|&g| if g < delta { delta - g } else { 0.0 })
            .collect()
    }

    fn pixel_xy(&self, i: usize) -> (f64, f64) {
        let (col, row) = ((i % self.width) as f64, (i / self.width) as f64);
        (
            -0.5 * self.pad_w + (col + 0.5) * self.pixel_w,
            0.5 * self.pad_h - (row + 0.5) * self.pixel_h,
        )
    }
}

/// One pixel of a contact patch.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PatchPoint {
    /// Normal pressure, N/mm².
    pub pressure: f64,
    /// Pad x, mm.
    pub x: f64,
    /// Pad y, mm.
    pub y: f64,
}

/// Both pads of a grasp.
#[derive(Debug, Clone)]
pub struct GraspContact {
    /// Left pad.
    pub left: PadContact,
    /// Right pad.
    pub right: PadContact,
    /// Opening at which both pads first touch, mm: the object's extent along
    /// the closing axis.
    pub object_width: f64,
}

/// The balanced state of a grasp at one closure.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Balance {
    /// Closure past the object width, mm.
    pub closure: f64,
    /// Left pad advance, mm.
    pub delta_left: f64,
    /// Right pad advance, mm.
    pub delta_right: f64,
    /// Normal force on each pad, N.
    pub force: f64,
}

impl GraspContact {
    /// Builds both pads' models for a grasp opened to `opening` mm.
    pub fn new(left: PadContact, right: PadContact, opening: f64) -> Self {
        let object_width = opening - left.first_contact() - right.first_contact();
        Self {
            left,
            right,
            object_width,
        }
    }

    /// Whether both pads see the object.
    pub fn touches(&self) -> bool {
        self.left.touches() && self.right.touches()
    }

    /// Splits a total closure c between the pads so both push equally
    /// (bisection on the left advance). O(60 log n).
    pub fn balance(&self, closure: f64) -> Balance {
        if closure <= 0.0 || !self.touches() {
            return Balance {
                closure: closure.max(0.0),
                delta_left: 0.0,
                delta_right: 0.0,
                force: 0.0,
            };
        }
        let (mut lo, mut hi) = (0.0, closure);
        for _ in 0..60 {
            let mid = 0.5 * (lo + hi);
            if self.left.force(mid) < self.right.force(closure - mid) {
                lo = mid;
            } else {
                hi = mid;
            }
        }
        let dl = 0.5 * (lo + hi);
        Balance {
            closure,
            delta_left: dl,
            delta_right: closure - dl,
            force: 0.5 * (self.left.force(dl) + self.right.force(closure - dl)),
        }
    }

    /// The least closure giving each pad force `f` (bisection over
    /// [`GraspContact::balance`]).
    pub fn closure_for_force(&self, f: f64) -> f64 {
        let mut hi = 0.5;
        while self.balance(hi).force < f && hi < 1e3 {
            hi *= 2.0;
        }
        let mut lo = 0.0;
        for _ in 0..50 {
            let mid = 0.5 * (lo + hi);
            if self.balance(mid).force < f {
                lo = mid;
            } else {
                hi = mid;
            }
        }
        hi
    }
}
