//! The GelSight-style tactile sensor: the object's height field under the
//! pad, the gel's deformation, and the rendered difference image.
//!
//! Optical model (after Taxim, Si & Yuan 2022, and gelsight_simulation,
//! Gomes et al. 2021): the gel surface takes the local indentation where the
//! object presses and relaxes smoothly around it (a pyramid of Gaussian
//! smoothings, each max-ed with the raw indentation so the gel stays on the
//! object where it touches); its surface normals are lit by red, green and
//! blue lights 120° apart at a grazing elevation (Lambert); the image of the
//! flat gel is subtracted and a grey offset, a slowly varying residual and
//! per-pixel noise are added — the difference images of the real data set.

use nalgebra::{Point3, Vector3};
use parry3d_f64::{
    query::{Ray, RayCast},
    shape::TriMesh,
};

use phytac_geometry::grasp::FingerFrame;
use phytac_image::RgbImage;

/// Sensor constants. Every default is stated with its source.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct SensorParams {
    /// Pad width (across the finger), mm. 20 mm: the 4:7 aspect of the
    /// sensor's 400 × 700 image; the size class of GelSight-type pads (TACTO's
    /// gel is 20 × 30 mm).
    pub pad_width: f64,
    /// Pad height (along the finger), mm. 35 mm.
    pub pad_height: f64,
    /// Image width, px. Native 400; the data-set default is 100 (one quarter:
    /// the goal model works well below native resolution, and a 16× smaller
    /// frame keeps a 300-grasp data set within minutes and a few hundred MB).
    pub width: u32,
    /// Image height, px. Native 700; default 175.
    pub height: u32,
    /// Gel thickness t, mm. 3 mm, typical of GelSight elastomers.
    pub gel_thickness: f64,
    /// Gel Young's modulus E, MPa (N/mm²). 0.15 MPa: the soft silicones
    /// (Shore 00-20 to 00-30 class) tactile gels are cast from. A thin
    /// layer on a rigid backing acts as local springs of modulus E/t (see
    /// [`SensorParams::gel_stiffness`]).
    pub gel_modulus: f64,
    /// Lateral relaxation lengths of the gel around an imprint, mm (the
    /// pyramid's Gaussian σ, coarse to fine). Sized to the gel thickness, the
    /// length over which an elastic layer spreads a point load.
    pub spread_sigmas: [f64; 3],
    /// Light elevation above the gel plane, degrees. 30°: grazing light, as
    /// in TACTO (polar 30°/150°/270° around the normal there).
    pub light_elevation_deg: f64,
    /// Gain from the change in Lambert shading to 8-bit levels (the camera's
    /// gain and exposure). 600 puts a 10° slope facing a light at about +90
    /// levels: the real sample's imprint rims saturate (levels 0 to 236)
    /// where a gel edge slopes by a few degrees.
    pub gain: f64,
    /// Grey offset of the difference image, 8-bit RGB: the real sample's
    /// no-contact frame averages (108, 110, 111).
    pub background: [f64; 3],
    /// Low-frequency residual of the background, σ in levels: the real
    /// no-contact frame's spread (4.5–5.7) less its pixel noise.
    pub residual_sigma: f64,
    /// Per-pixel temporal noise, σ in levels: the real sample's
    /// neighbour-difference estimate is 0.44–0.65.
    pub noise_sigma: f64,
    /// The optics. [`Shading::Lambert`] by default (the original sensor);
    /// [`SensorParams::calibrated`] uses the fitted response.
    pub shading: Shading,
}

impl Default for SensorParams {
    fn default() -> Self {
        Self {
            pad_width: 20.0,
            pad_height: 35.0,
            width: 100,
            height: 175,
            gel_thickness: 3.0,
            gel_modulus: 0.15,
            spread_sigmas: [0.8, 0.4, 0.2],
            light_elevation_deg: 30.0,
            gain: 600.0,
            background: [108.0, 110.0, 111.0],
            residual_sigma: 4.0,
            noise_sigma: 0.6,
            shading: Shading::Lambert,
        }
    }
}

impl SensorParams {
    /// The native 400 × 700 resolution with every other default.
    pub fn native() -> Self {
        Self {
            width: 400,
            height: 700,
            ..Self::default()
        }
    }

    /// The gel's Winkler modulus E/t, N/mm³: pressure per mm of local
    /// indentation. 0.05 by default, which puts a 20 mm sphere pressed 0.5 mm
    /// at k·π·R·d² = 0.8 N; Taxim's GelSight calibration reads 4.68 N at
    /// 0.50 mm for its (unstated) indenter, so this gel is at the soft end of
    /// the range — where the light objects of the data set (20–60 g, slip
    /// forces of 0.1–1 N) still leave imprints.
    pub fn gel_stiffness(&self) -> f64 {
        self.gel_modulus / self.gel_thickness
    }

    /// mm per pixel across the pad.
    pub fn pixel_width(&self) -> f64 {
        self.pad_width / f64::from(self.width)
    }

    /// mm per pixel along the pad.
    pub fn pixel_height(&self) -> f64 {
        self.pad_height / f64::from(self.height)
    }

    /// Area of one pixel, mm².
    pub fn pixel_area(&self) -> f64 {
        self.pixel_width() * self.pixel_height()
    }

    /// Pad coordinates (x, y) of a pixel centre (row 0 at the fingertip,
    /// +y; column 0 at −x).
    pub fn pixel_center(&self, col: u32, row: u32) -> (f64, f64) {
        (
            -0.5 * self.pad_width + (f64::from(col) + 0.5) * self.pixel_width(),
            0.5 * self.pad_height - (f64::from(row) + 0.5) * self.pixel_height(),
        )
    }
}

/// The object's surface under one pad: distance from the pad plane (at the
/// open pose) along the closing direction, per pixel; +∞ where the pad sees
/// no surface. Computed once per grasp: the object does not move relative to
/// the pad while the gripper closes, so every frame reuses it.
#[derive(Debug, Clone)]
pub struct HeightField {
    /// Image width.
    pub width: u32,
    /// Image height.
    pub height: u32,
    /// Row-major distances, mm.
    pub distance: Vec<f64>,
}

impl HeightField {
    /// Casts one ray per pixel from the pad plane along the closing
    /// direction against the mesh (parry's BVH; about 1 µs a ray), up to
    /// `max_distance`.
    pub fn cast(
        mesh: &TriMesh,
        frame: &FingerFrame,
        sensor: &SensorParams,
        max_distance: f64,
    ) -> Self {
        let mut distance = Vec::with_capacity(sensor.width as usize * sensor.height as usize);
        for row in 0..sensor.height {
            for col in 0..sensor.width {
                let (x, y) = sensor.pixel_center(col, row);
                let origin: Point3<f64> = frame.origin + frame.x * x + frame.y * y;
                let ray = Ray::new(origin, frame.z);
                let d = mesh
                    .cast_local_ray(&ray, max_distance, false)
                    .unwrap_or(f64::INFINITY);
                distance.push(d);
            }
        }
        Self {
            width: sensor.width,
            height: sensor.height,
            distance,
        }
    }

    /// The least distance: where the pad first touches. +∞ when it never does.
    pub fn first_contact(&self) -> f64 {
        self.distance.iter().copied().fold(f64::INFINITY, f64::min)
    }
}

/// Per-trial random state of the sensor: its background residual and the
/// noise generator.
#[derive(Debug, Clone)]
pub struct SensorNoise {
    residual: Vec<[f32; 3]>,
    state: u64,
}

impl SensorNoise {
    /// A smooth residual field (bilinear over a 6 × 10 lattice of Gaussian
    /// values, σ = `residual_sigma`) and a noise stream, both from `seed`.
    pub fn new(sensor: &SensorParams, seed: u64) -> Self {
        let (gw, gh) = (6usize, 10usize);
        let mut state = seed ^ 0xA076_1D64_78BD_642F;
        let lattice: Vec<[f64; 3]> = (0..gw * gh)
            .map(|_| [0, 1, 2].map(|_| gaussian(&mut state) * sensor.residual_sigma))
            .collect();
        let (w, h) = (sensor.width as usize, sensor.height as usize);
        let mut residual = Vec::with_capacity(w * h);
        for row in 0..h {
            let fy = row as f64 / (h.max(2) - 1) as f64 * (gh - 1) as f64;
            let (y0, ty) = (
                (fy.floor() as usize).min(gh - 2),
                fy - fy.floor().min((gh - 2) as f64),
            );
            for col in 0..w {
                let fx = col as f64 / (w.max(2) - 1) as f64 * (gw - 1) as f64;
                let (x0, tx) = (
                    (fx.floor() as usize).min(gw - 2),
                    fx - fx.floor().min((gw - 2) as f64),
                );
                let at = |x: usize, y: usize, c: usize| lattice[y * gw + x][c];
                residual.push([0, 1, 2].map(|c| {
                    let a = at(x0, y0, c) * (1.0 - tx) + at(x0 + 1, y0, c) * tx;
                    let b = at(x0, y0 + 1, c) * (1.0 - tx) + at(x0 + 1, y0 + 1, c) * tx;
                    (a * (1.0 - ty) + b * ty) as f32
                }));
            }
        }
        Self { residual, state }
    }
}

/// A standard normal draw (sum of four uniforms from one SplitMix64 step,
/// rescaled: the Irwin–Hall approximation, exact in mean and variance and
/// within 1 % in its quantiles to ±2.5σ; a tenth the cost of Box–Muller).
fn gaussian(state: &mut u64) -> f64 {
    *state = state.wrapping_add(0x9E37_79B9_7F4A_7C15);
    let mut z = *state;
    z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
    z ^= z >> 31;
    let sum: f64 = (0..4)
        .map(|i| ((z >> (16 * i)) & 0xFFFF) as f64 / 65535.0)
        .sum();
    (sum - 2.0) * 3f64.sqrt()
}

/// How the gel's surface turns into colour: the sensor's optics.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
pub enum Shading {
    /// Three lights 120° apart at [`SensorParams::light_elevation_deg`],
    /// Lambertian gel, [`SensorParams::gain`] levels per unit of shading:
    /// the simulator's original optics, kept so old data sets and results
    /// can be reproduced (`--sensor legacy`).
    Lambert,
    /// A measured response: each channel's change in levels is linear in
    /// the gel's surface slope, its squared slope and its indentation
    /// ([`OpticalResponse`]). Fitted to the real sensor by
    /// `phytac-client fit-sensor`.
    Response(OpticalResponse),
}

/// A per-channel response to the gel's shape, in 8-bit levels:
/// `ΔI_c = a_c·g_x + b_c·g_y + q_c·|g|² + k_c·h`, with `g` the gel
/// surface's slope (image x right, image y down; the surface height is
/// −indentation) and `h` its indentation in mm.
///
/// This is the first-order expansion of any lookup from surface normal to
/// colour (the real GelSight calibrations' table) about the flat gel: the
/// linear terms carry each light's direction and strength, the squared
/// slope the darkening of steep flanks (Lambert's `−sin(e)·|g|²/2`), and
/// the indentation term the brightening or tinting of a pressed, flat
/// region (the gel nearer the camera and the lights). Being linear in its
/// coefficients, it is fitted to real frames by least squares.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct OpticalResponse {
    /// Per channel (R, G, B): `[a, b, q, k]`.
    pub coefficients: [[f64; 4]; 3],
}

impl OpticalResponse {
    /// The level change of each channel at one pixel's features.
    pub fn apply(&self, f: &ShadingFeatures) -> [f64; 3] {
        let x = f.as_array();
        self.coefficients
            .map(|c| c[0] * x[0] + c[1] * x[1] + c[2] * x[2] + c[3] * x[3])
    }
}

/// What the optics see at one pixel: the gel surface's slope and its
/// indentation.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct ShadingFeatures {
    /// Surface slope along image x (columns).
    pub gx: f64,
    /// Surface slope along image y (rows).
    pub gy: f64,
    /// Gel indentation, mm.
    pub depth: f64,
}

impl ShadingFeatures {
    /// `[g_x, g_y, |g|², h]`: the regressors of [`OpticalResponse`].
    pub fn as_array(&self) -> [f64; 4] {
        [
            self.gx,
            self.gy,
            self.gx * self.gx + self.gy * self.gy,
            self.depth,
        ]
    }
}

/// The gel's deformed surface over one frame: per pixel, the slope and
/// indentation the optics see (all zero where the gel is flat).
///
/// The gel takes the local indentation where the object presses and
/// relaxes around it through a pyramid of Gaussian smoothings of
/// [`SensorParams::spread_sigmas`], each max-ed with the raw indentation
/// so the gel stays on the object where it touches. Work is confined to
/// the bounding box of the contact plus three of the widest relaxation
/// length, so a small imprint costs little.
pub fn gel_features(sensor: &SensorParams, indentation: &[f64]) -> Vec<ShadingFeatures> {
    let (w, h) = (sensor.width as usize, sensor.height as usize);
    let (px, py) = (sensor.pixel_width(), sensor.pixel_height());
    let mut features = vec![ShadingFeatures::default(); w * h];
    let (mut c0, mut c1, mut r0, mut r1) = (w, 0usize, h, 0usize);
    for row in 0..h {
        for col in 0..w {
            if indentation[row * w + col] > 0.0 {
                c0 = c0.min(col);
                c1 = c1.max(col);
                r0 = r0.min(row);
                r1 = r1.max(row);
            }
        }
    }
    if c0 > c1 {
        return features;
    }
    let margin = 3.0 * sensor.spread_sigmas.iter().copied().fold(0.0, f64::max);
    let (mx, my) = ((margin / px).ceil() as usize, (margin / py).ceil() as usize);
    let (c0, c1) = (c0.saturating_sub(mx), (c1 + mx).min(w - 1));
    let (r0, r1) = (r0.saturating_sub(my), (r1 + my).min(h - 1));
    let (bw, bh) = (c1 - c0 + 1, r1 - r0 + 1);
    let raw: Vec<f64> = (r0..=r1)
        .flat_map(|row| (c0..=c1).map(move |col| (row, col)))
        .map(|(row, col)| indentation[row * w + col])
        .collect();
    let mut gel = raw.clone();
    for &sigma in &sensor.spread_sigmas {
        gaussian_blur(&mut gel, bw, bh, sigma / px, sigma / py);
        for (g, r) in gel.iter_mut().zip(&raw) {
            *g = g.max(*r);
        }
    }
    for by in 0..bh {
        for bx in 0..bw {
            let at = |x: usize, y: usize| gel[y * bw + x];
            let (xl, xr) = (bx.saturating_sub(1), (bx + 1).min(bw - 1));
            let (yu, yd) = (by.saturating_sub(1), (by + 1).min(bh - 1));
            // Indentation pushes the gel surface away from the viewer; the
            // surface height is −indentation. Image x grows with column,
            // image y with row (rows run down the pad, −y).
            features[(r0 + by) * w + c0 + bx] = ShadingFeatures {
                gx: -(at(xr, by) - at(xl, by)) / (px * (xr - xl).max(1) as f64),
                gy: (at(bx, yd) - at(bx, yu)) / (py * (yd - yu).max(1) as f64),
                depth: at(bx, by),
            };
        }
    }
    features
}

/// The level change of each channel over a frame's gel features, before
/// the background and noise: the sensor's optics ([`Shading`]).
pub fn shade(sensor: &SensorParams, features: &[ShadingFeatures]) -> Vec<[f64; 3]> {
    match &sensor.shading {
        Shading::Lambert => {
            let e = sensor.light_elevation_deg.to_radians();
            let lights: [Vector3<f64>; 3] = [90.0f64, 210.0, 330.0].map(|az: f64| {
                let a = az.to_radians();
                Vector3::new(a.cos() * e.cos(), a.sin() * e.cos(), e.sin())
            });
            let flat = e.sin();
            features
                .iter()
                .map(|f| {
                    if f.gx == 0.0 && f.gy == 0.0 {
                        return [0.0; 3];
                    }
                    let n = Vector3::new(-f.gx, -f.gy, 1.0).normalize();
                    // Through f32, as the original renderer stored it, so
                    // old data sets regenerate bit for bit.
                    lights.map(|l| f64::from((sensor.gain * (n.dot(&l).max(0.0) - flat)) as f32))
                })
                .collect()
        }
        Shading::Response(response) => features.iter().map(|f| response.apply(f)).collect(),
    }
}

/// Renders the difference image of one frame.
///
/// `indentation` is the gel's local indentation per pixel, mm (0 where the
/// gel is free): [`gel_features`], then the optics ([`shade`]), then the
/// grey offset, the sensor's residual and per-pixel noise, rounded and
/// clamped to 8 bits. The full frame pays for the noise; the gel for its
/// imprint's bounding box only.
pub fn render(sensor: &SensorParams, indentation: &[f64], noise: &mut SensorNoise) -> RgbImage {
    let shading = shade(sensor, &gel_features(sensor, indentation));
    let mut data = Vec::with_capacity(shading.len() * 3);
    for (i, s) in shading.iter().enumerate() {
        let res = noise.residual[i];
        for c in 0..3 {
            let v = sensor.background[c]
                + s[c]
                + f64::from(res[c])
                + sensor.noise_sigma * gaussian(&mut noise.state);
            data.push(v.round().clamp(0.0, 255.0) as u8);
        }
    }
    RgbImage {
        width: sensor.width,
        height: sensor.height,
        data,
    }
}

/// In-place Gaussian blur of a `w × h` field with σ (in pixels) per axis,
/// as three passes of box filters per axis (Wells 1986): O(pixels) whatever
/// the σ, within a few percent of the true Gaussian.
pub fn gaussian_blur(field: &mut [f64], w: usize, h: usize, sigma_x: f64, sigma_y: f64) {
    let mut line = Vec::new();
    let mut out = Vec::new();
    let rx = box_radius(sigma_x);
    let ry = box_radius(sigma_y);
    for _ in 0..3 {
        if rx > 0 {
            for row in 0..h {
                line.clear();
                line.extend_from_slice(&field[row * w..(row + 1) * w]);
                box_pass(&line, rx, &mut out);
                field[row * w..(row + 1) * w].copy_from_slice(&out);
            }
        }
        if ry > 0 {
            for col in 0..w {
                line.clear();
                line.extend((0..h).map(|row| field[row * w + col]));
                box_pass(&line, ry, &mut out);
                for (row, v) in out.iter().enumerate() {
                    field[row * w + col] = *v;
                }
            }
        }
    }
}

/// Half-width of a box whose three-fold convolution has variance σ²:
/// a box of width 2r+1 has variance ((2r+1)² − 1)/12 per pass.
fn box_radius(sigma: f64) -> usize {
    let r = ((4.0 * sigma * sigma + 1.0).sqrt() - 1.0) / 2.0;
    r.round().max(0.0) as usize
}

/// Running-sum box filter of half-width r, edges clamped.
fn box_pass(src: &[f64], r: usize, out: &mut Vec<f64>) {
    let n = src.len();
    out.clear();
    out.resize(n, 0.0);
    if n == 0 {
        return;
    }
    let at = |i: isize| src[i.clamp(0, n as isize - 1) as usize];
    let r = r as isize;
    let mut sum: f64 = (-r..=r).map(at).sum();
    let width = (2 * r + 1) as f64;
    for (i, o) in out.iter_mut().enumerate() {
        *o = sum / width;
        let i = i as isize;
        sum += at(i + r + 1) - at(i - r);
    }
}
