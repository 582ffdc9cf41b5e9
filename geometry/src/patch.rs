//! Contact patches (paper Eq. 1), their physical terms and their
//! contact-depth images.
//!
//! A patch is the part of the object's surface a pad would touch: points
//! inside the `w × h` pad window and between the two open pads, in the
//! pad's own frame, no farther than the depth band behind the first point
//! the pad reaches. The band is the most the
//! gel can indent; surface beyond it never touches the pad.

use nalgebra::{Point3, Vector3};
use phytac_image::{viridis, RgbImage};

use super::{
    grasp::{Finger, FingerFrame, Grasp, Pad},
    kdtree::KdTree,
    pca, RankError,
};

/// A patch with fewer points cannot be fitted meaningfully (a plane needs 3,
/// a stable covariance a few more); the finger counts as not in contact.
pub const MIN_PATCH_POINTS: usize = 8;

/// How patches and depth images are built.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PatchParams {
    /// Depth band behind the nearest surface point, mm.
    pub depth_band: f64,
    /// Depth-image width (across the pad), px.
    pub image_width: u32,
    /// Depth-image height (along the pad), px.
    pub image_height: u32,
    /// Neighbours for normal and curvature estimation.
    pub k_neighbors: usize,
}

impl Default for PatchParams {
    /// Band 3 mm (the indentation range of a ~3–4 mm GelSight-type gel),
    /// 80 × 140 px depth images (the sensor's 400 × 700 at 1/5: enough for
    /// the goal model, which works far below native resolution), k = 16
    /// (the usual PCA neighbourhood for normals on scanned clouds).
    fn default() -> Self {
        Self {
            depth_band: crate::DEFAULT_DEPTH_BAND_MM,
            image_width: 80,
            image_height: 140,
            k_neighbors: 16,
        }
    }
}

impl PatchParams {
    /// Checks ranges: band in (0, 50] mm, images 1..=1024 px a side, k in
    /// 3..=64.
    pub fn new(
        depth_band: f64,
        image_width: u32,
        image_height: u32,
        k_neighbors: usize,
    ) -> Result<Self, RankError> {
        if !(depth_band.is_finite() && depth_band > 0.0 && depth_band <= 50.0) {
            return Err(RankError::invalid(
                "depth_band_mm",
                format!("must lie in (0, 50] mm, got {depth_band}"),
            ));
        }
        for (v, name) in [(image_width, "image_width"), (image_height, "image_height")] {
            if v == 0 || v > 1024 {
                return Err(RankError::invalid(
                    name,
                    format!("must lie in 1..=1024 px, got {v}"),
                ));
            }
        }
        if !(3..=64).contains(&k_neighbors) {
            return Err(RankError::invalid(
                "k_neighbors",
                format!("must lie in 3..=64, got {k_neighbors}"),
            ));
        }
        Ok(Self {
            depth_band,
            image_width,
            image_height,
            k_neighbors,
        })
    }
}

/// The raw physical terms of one patch.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct PatchTerms {
    /// Points in the patch.
    pub num_points: usize,
    /// RMS distance of the patch to its total-least-squares plane, mm.
    pub s_rough: f64,
    /// Mean |n · z| over the patch (z: the closing direction), ∈ [0, 1].
    pub c_n: f64,
    /// RMS of the per-point surface variation λ_min/Σλ over k-neighbourhoods:
    /// 0 on a plane; raised both by a uniformly high curvature (its mean) and
    /// by an edge or ridge crossing the patch (its spread), the two ways a
    /// surface concentrates pressure under a flat pad.
    pub u_c: f64,
    /// Patch centroid in pad coordinates, mm.
    pub centroid: Point3<f64>,
}

/// A rendered contact-depth map.
#[derive(Debug, Clone, PartialEq)]
pub struct DepthMap {
    /// Columns (across the pad).
    pub width: u32,
    /// Rows (along the pad, fingertip at the top).
    pub height: u32,
    /// mm per column.
    pub pixel_width: f64,
    /// mm per row.
    pub pixel_height: f64,
    /// The depth band the map was built with, mm.
    pub depth_band: f64,
    /// Row-major gap to the first-contact point, mm; −1 where no surface.
    pub gap: Vec<f32>,
}

impl DepthMap {
    /// The map as the data set encodes it: viridis over [0, band], black
    /// outside the patch. O(pixels).
    pub fn to_rgb(&self) -> RgbImage {
        let mut data = Vec::with_capacity(self.gap.len() * 3);
        for &g in &self.gap {
            if g < 0.0 {
                data.extend_from_slice(&[0, 0, 0]);
            } else {
                data.extend_from_slice(&viridis(f64::from(g) / self.depth_band));
            }
        }
        RgbImage {
            width: self.width,
            height: self.height,
            data,
        }
    }
}

/// One finger's patch, terms and depth map.
#[derive(Debug, Clone)]
pub struct FingerPatch {
    /// Which finger.
    pub finger: Finger,
    /// Its raw terms.
    pub terms: PatchTerms,
    /// Its contact-depth map.
    pub depth: DepthMap,
}

impl FingerPatch {
    /// Whether the pad touches enough surface to be scored.
    pub fn in_contact(&self) -> bool {
        self.terms.num_points >= MIN_PATCH_POINTS
    }
}

/// Extracts and scores both fingers' patches of one grasp.
///
/// Cost: one pass over the cloud (three dot products a point), then PCA over
/// k-neighbourhoods of the patch points only (a k-d tree of the patch), then
/// a splat of the patch into the depth map. For a 20,000-point cloud and a
/// few hundred patch points, well under a millisecond per finger.
pub fn grasp_patches(
    points: &[Point3<f64>],
    normals: Option<&[Vector3<f64>]>,
    grasp: &Grasp,
    pad: &Pad,
    params: &PatchParams,
) -> [FingerPatch; 2] {
    let frames = [
        grasp.finger_frame(Finger::Left),
        grasp.finger_frame(Finger::Right),
    ];
    let (hw, hh) = (0.5 * pad.width, 0.5 * pad.height);
    // Window test in the left frame; the right frame mirrors x and z. Only
    // the surface between the open pads can be reached as they close:
    // behind a pad (z < 0 in its frame) lies what the finger would have to
    // pass through, not touch.
    let mut window: Vec<(u32, Point3<f64>)> = Vec::new();
    let left = &frames[0];
    for (i, p) in points.iter().enumerate() {
        let q = left.to_pad(p);
        if q.x.abs() <= hw && q.y.abs() <= hh && (0.0..=grasp.width).contains(&q.z) {
            window.push((i as u32, q));
        }
    }
    [Finger::Left, Finger::Right].map(|finger| {
        let frame = &frames[finger as usize];
        let local: Vec<(u32, Point3<f64>)> = window
            .iter()
            .map(|&(i, q)| match finger {
                Finger::Left => (i, q),
                Finger::Right => (i, Point3::new(-q.x, q.y, grasp.width - q.z)),
            })
            .filter(|&(i, _)| faces_pad(normals, i, frame))
            .collect();
        finger_patch(finger, frame, &local, normals, pad, params)
    })
}

/// With known normals, a point whose outward normal points along the
/// closing direction lies on the far side of the object and cannot touch
/// this pad; side walls (normal ⟂ closing) are kept.
fn faces_pad(normals: Option<&[Vector3<f64>]>, i: u32, frame: &FingerFrame) -> bool {
    normals.is_none_or(|ns| ns[i as usize].dot(&frame.z) < 0.2)
}

fn finger_patch(
    finger: Finger,
    frame: &FingerFrame,
    window: &[(u32, Point3<f64>)],
    normals: Option<&[Vector3<f64>]>,
    pad: &Pad,
    params: &PatchParams,
) -> FingerPatch {
    let z_min = window
        .iter()
        .map(|(_, q)| q.z)
        .fold(f64::INFINITY, f64::min);
    let patch: Vec<(u32, Point3<f64>)> = window
        .iter()
        .filter(|(_, q)| q.z - z_min <= params.depth_band)
        .copied()
        .collect();
    let pts: Vec<Point3<f64>> = patch.iter().map(|&(_, q)| q).collect();
    let empty_depth = || DepthMap {
        width: params.image_width,
        height: params.image_height,
        pixel_width: pad.width / f64::from(params.image_width),
        pixel_height: pad.height / f64::from(params.image_height),
        depth_band: params.depth_band,
        gap: vec![-1.0; params.image_width as usize * params.image_height as usize],
    };
    if pts.len() < MIN_PATCH_POINTS {
        return FingerPatch {
            finger,
            terms: PatchTerms {
                num_points: pts.len(),
                ..PatchTerms::default()
            },
            depth: empty_depth(),
        };
    }
    let whole = pca::frame_of(pts.iter().copied());
    let tree = KdTree::build(&pts);
    let k = params.k_neighbors.min(pts.len());
    let mut scratch = Vec::with_capacity(k);
    let (mut sum_cn, mut sum_var2) = (0.0, 0.0);
    let mut spacing = Vec::with_capacity(pts.len());
    for (j, q) in pts.iter().enumerate() {
        tree.knn_into(q, k, &mut scratch);
        let local = pca::local_frame(&pts, &scratch);
        let n_z = match normals {
            Some(ns) => frame.dir_to_pad(&ns[patch[j].0 as usize]).z,
            None => local.normal.z,
        };
        sum_cn += n_z.abs();
        sum_var2 += local.surface_variation * local.surface_variation;
        // The distance to the 6th neighbour: a disc that holds a few points
        // however irregular the sampling (nearest-neighbour distances of
        // random samples are half their mean spacing, which leaves holes).
        if let Some(&(d2, _)) = scratch.get(6.min(scratch.len() - 1)) {
            spacing.push(d2.sqrt());
        }
    }
    let n = pts.len() as f64;
    // The residual from the fitted plane directly, not √λ_min: the square
    // root of a rounding-level eigenvalue would read as 1e-7 mm of roughness.
    let residual2 = pts
        .iter()
        .map(|q| (q - whole.centroid).dot(&whole.normal).powi(2))
        .sum::<f64>();
    let terms = PatchTerms {
        num_points: pts.len(),
        s_rough: (residual2 / n).sqrt(),
        c_n: (sum_cn / n).min(1.0),
        u_c: (sum_var2 / n).sqrt(),
        centroid: whole.centroid,
    };
    let mut depth = empty_depth();
    splat_depth(&mut depth, &pts, z_min, median(&mut spacing), pad);
    FingerPatch {
        finger,
        terms,
        depth,
    }
}

fn median(v: &mut [f64]) -> f64 {
    if v.is_empty() {
        return 0.0;
    }
    let mid = v.len() / 2;
    let (_, m, _) = v.select_nth_unstable_by(mid, f64::total_cmp);
    *m
}

/// Shepard (inverse-square-distance) interpolation of the patch's gaps onto
/// the pixel grid, each point reaching its typical 6th-neighbour distance (at
/// least one pixel): holes between scan points are filled, the patch's
/// outline kept.
fn splat_depth(depth: &mut DepthMap, pts: &[Point3<f64>], z_min: f64, spacing: f64, pad: &Pad) {
    let (w, h) = (depth.width as usize, depth.height as usize);
    let (px, py) = (depth.pixel_width, depth.pixel_height);
    let radius = spacing.max(px.max(py));
    let (rx, ry) = ((radius / px).ceil() as isize, (radius / py).ceil() as isize);
    let mut acc = vec![0.0f64; w * h];
    let mut wsum = vec![0.0f64; w * h];
    let r2 = radius * radius;
    for q in pts {
        let gap = q.z - z_min;
        let cx = (q.x + 0.5 * pad.width) / px - 0.5;
        let cy = (0.5 * pad.height - q.y) / py - 0.5;
        let (ix, iy) = (cx.round() as isize, cy.round() as isize);
        for row in (iy - ry).max(0)..=(iy + ry).min(h as isize - 1) {
            let dy = (row as f64 - cy) * py;
            for col in (ix - rx).max(0)..=(ix + rx).min(w as isize - 1) {
                let dx = (col as f64 - cx) * px;
                let d2 = dx * dx + dy * dy;
                if d2 <= r2 {
                    let wgt = 1.0 / (d2 + 1e-4 * r2);
                    let cell = row as usize * w + col as usize;
                    acc[cell] += wgt * gap;
                    wsum[cell] += wgt;
                }
            }
        }
    }
    for ((g, a), s) in depth.gap.iter_mut().zip(&acc).zip(&wsum) {
        if *s > 0.0 {
            *g = (a / s) as f32;
        }
    }
    close_pinholes(&mut depth.gap, w, h);
}

/// Fills empty pixels that are surrounded (at least 6 of 8 neighbours set)
/// with their neighbours' mean: random surface samples leave rare Poisson
/// gaps wider than any fixed splat radius, which would read as pinholes in
/// the contact. The patch's outline has at most 5 set neighbours and stays.
fn close_pinholes(gap: &mut [f32], w: usize, h: usize) {
    let src = gap.to_vec();
    for row in 1..h.saturating_sub(1) {
        for col in 1..w.saturating_sub(1) {
            if src[row * w + col] >= 0.0 {
                continue;
            }
            let (mut n, mut sum) = (0, 0.0f32);
            for (dr, dc) in [
                (-1, -1),
                (-1, 0),
                (-1, 1),
                (0, -1),
                (0, 1),
                (1, -1),
                (1, 0),
                (1, 1),
            ] {
                let v = src[(row as isize + dr) as usize * w + (col as isize + dc) as usize];
                if v >= 0.0 {
                    n += 1;
                    sum += v;
                }
            }
            if n >= 6 {
                gap[row * w + col] = sum / n as f32;
            }
        }
    }
}
