//! The control-aware encoder E_p of the latent servo (DESIGN §8): a small
//! convolutional network from a tactile frame to an m-dimensional latent
//! whose every component is a physical quantity the gripper controls, so
//! the latent error to a goal shrinks monotonically as the gripper closes
//! toward it; the normalisation S_scale; and the offline error dynamics
//! (A0, B0) identified by least squares on recorded trajectories.
//!
//! The latent's components regress, on simulated frames, the standardised
//!
//! 1. `ln(F_n + F_0)` with `F_0` = [`FORCE_OFFSET_N`], the grip's normal
//!    force (log: stability is a ratio to F_slip, so equal steps in it are
//!    equal force ratios; the offset keeps frames without contact finite),
//! 2. the square root of the pad's contact area, mm,
//! 3. the gel's deepest indentation, mm,
//!
//! all monotone in closure by physics, and all observable in the image: the
//! gel shows its own deformation (pressure), not how much of the closure
//! the object's compliance took (which is why closure itself is not a
//! component). A goal image x̂_s therefore gives a
//! goal latent z_g in the same units, and `e = diag(1/S)(z − z_g)` is zero at
//! the goal and grows with the closure still missing.
//!
//! A weights folder holds `control.json` ([`ControlConfig`]) and
//! `control.safetensors`.

use std::path::{Path, PathBuf};
use std::time::Instant;

use candle_core::{DType, Device, Module, Tensor};
use candle_nn::{VarBuilder, VarMap};

use crate::nn::Linear;
use indicatif::ProgressBar;
use nalgebra::{DMatrix, DVector};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rayon::prelude::*;

use crate::fastmath::exp_approx;
use serde::{Deserialize, Serialize};

use crate::conv::{Conv2d, ConvConfig};
use crate::dataset::Dataset;
use crate::image::RgbImage;
use crate::optim::{learning_rate, AdamW};
use crate::phy_ldm::{file_info, load_tensors, read_file, ModelError, WeightFileInfo};
use crate::tensors::{load_resized, rgb_batch_to_tensor};

/// The config file's name in a weights folder.
pub const CONTROL_CONFIG_FILE: &str = "control.json";
/// E_p's weight file.
pub const CONTROL_WEIGHTS_FILE: &str = "control.safetensors";
/// The version of the control config this code reads.
pub const CONTROL_FORMAT_VERSION: u32 = 1;
/// Names of the latent components, in order.
pub const LATENT_NAMES: [&str; 3] = [
    "ln(F_n + F_0) (F in N)",
    "sqrt(contact area) (mm)",
    "peak gel indentation (mm)",
];
/// F_0 of the force component, N: below a tenth of the lightest grasp's
/// slip force the sensor cannot resolve force anyway.
pub const FORCE_OFFSET_N: f64 = 0.1;

fn default_force_offset() -> f64 {
    1.0
}

/// E_p's architecture, normalisation and offline dynamics, saved beside its
/// weights.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ControlConfig {
    /// [`CONTROL_FORMAT_VERSION`] of the writer.
    pub format_version: u32,
    /// Input width (across the pad), pixels.
    pub image_width: usize,
    /// Input height (along the pad), pixels.
    pub image_height: usize,
    /// Channels of the three stride-2 3×3 convolutions.
    pub channels: [usize; 3],
    /// m, the latent size.
    pub latent_dim: usize,
    /// Mean and standard deviation of each regressed quantity on the
    /// training frames (the network predicts them standardised).
    pub target_mean: Vec<f64>,
    /// Standard deviation of each regressed quantity.
    pub target_std: Vec<f64>,
    /// S_scale: the standard deviation of each latent component over the
    /// in-contact training frames.
    pub s_scale: Vec<f64>,
    /// A0, m × m, row-major, of `e_{c+1} = A·e_c + B·Δu_c`.
    pub a0: Vec<f64>,
    /// B0, m × 1, with Δu the command increment in mm (positive opens).
    pub b0: Vec<f64>,
    /// F_0 of the force component `ln(F_n + F_0)`, N (1 in configs that
    /// predate the field).
    #[serde(default = "default_force_offset")]
    pub force_offset_n: f64,
    /// Training data, settings, losses, fit residuals, measured
    /// monotonicity.
    #[serde(default)]
    pub training: serde_json::Value,
}

impl ControlConfig {
    /// An untrained config at `width × height` with identity normalisation.
    pub fn new(width: usize, height: usize) -> Self {
        let m = LATENT_NAMES.len();
        Self {
            format_version: CONTROL_FORMAT_VERSION,
            image_width: width,
            image_height: height,
            channels: [16, 32, 32],
            latent_dim: m,
            target_mean: vec![0.0; m],
            target_std: vec![1.0; m],
            s_scale: vec![1.0; m],
            a0: DMatrix::<f64>::identity(m, m).as_slice().to_vec(),
            b0: vec![0.0; m],
            force_offset_n: FORCE_OFFSET_N,
            training: serde_json::Value::Null,
        }
    }

    /// A0 as a matrix.
    pub fn a0(&self) -> DMatrix<f64> {
        let m = self.latent_dim;
        DMatrix::from_row_slice(m, m, &self.a0)
    }

    /// B0 as an m × 1 matrix.
    pub fn b0(&self) -> DMatrix<f64> {
        DMatrix::from_column_slice(self.latent_dim, 1, &self.b0)
    }

    fn check(&self, path: &Path) -> Result<(), ModelError> {
        let m = self.latent_dim;
        let fail = |message: String| {
            Err(ModelError::Mismatch {
                path: path.to_path_buf(),
                message,
            })
        };
        if self.format_version != CONTROL_FORMAT_VERSION {
            return fail(format!(
                "format version {} (this build reads {CONTROL_FORMAT_VERSION})",
                self.format_version
            ));
        }
        if self.image_width < 8 || self.image_height < 8 || m == 0 {
            return fail(format!(
                "input {}×{} or latent size {m} too small",
                self.image_width, self.image_height
            ));
        }
        let lens = [
            ("target_mean", self.target_mean.len(), m),
            ("target_std", self.target_std.len(), m),
            ("s_scale", self.s_scale.len(), m),
            ("a0", self.a0.len(), m * m),
            ("b0", self.b0.len(), m),
        ];
        for (name, got, want) in lens {
            if got != want {
                return fail(format!(
                    "{name} has {got} values, latent size {m} needs {want}"
                ));
            }
        }
        let finite = |v: &[f64]| v.iter().all(|x| x.is_finite());
        if !finite(&self.a0) || !finite(&self.b0) || !finite(&self.target_mean) {
            return fail("non-finite A0, B0 or target mean".into());
        }
        if !(self.force_offset_n.is_finite() && self.force_offset_n > 0.0) {
            return fail(format!(
                "force_offset_n {} must be > 0",
                self.force_offset_n
            ));
        }
        if !self
            .s_scale
            .iter()
            .chain(&self.target_std)
            .all(|s| s.is_finite() && *s > 0.0)
        {
            return fail("s_scale and target_std must be finite and > 0".into());
        }
        Ok(())
    }
}

/// E_p: three stride-2 3×3 convolutions with SiLU, then a linear head.
/// 17k parameters; one frame at 32×56 costs about 1 M multiply-adds.
#[derive(Debug, Clone)]
pub struct ControlEncoder {
    convs: Vec<Conv2d>,
    head: Linear,
}

/// Spatial size after one stride-2, padding-1, 3×3 convolution.
fn halve(n: usize) -> usize {
    n.div_ceil(2)
}

impl ControlEncoder {
    /// Creates the network's variables under `vb`.
    pub fn new(vb: VarBuilder, cfg: &ControlConfig) -> candle_core::Result<Self> {
        let stride2 = ConvConfig {
            stride: 2,
            padding: 1,
        };
        let mut c_in = 3;
        let mut convs = Vec::new();
        for (i, &c) in cfg.channels.iter().enumerate() {
            convs.push(Conv2d::new(
                vb.pp(format!("conv{i}")),
                c_in,
                c,
                3,
                stride2,
                true,
            )?);
            c_in = c;
        }
        let (h, w) = (0..3).fold((cfg.image_height, cfg.image_width), |(h, w), _| {
            (halve(h), halve(w))
        });
        let head = crate::nn::linear(c_in * h * w, cfg.latent_dim, vb.pp("head"))?;
        Ok(Self { convs, head })
    }
}

impl Module for ControlEncoder {
    /// `[B, 3, H, W]` in [-1, 1] → `[B, m]`.
    fn forward(&self, x: &Tensor) -> candle_core::Result<Tensor> {
        let mut h = x.clone();
        for conv in &self.convs {
            h = crate::nn::silu(&conv.forward(&h)?)?;
        }
        self.head.forward(&h.flatten_from(1)?)
    }
}

/// One stride-2, padding-1 3×3 convolution with SiLU, weights laid out
/// `[ky][kx][c_in][c_out]` for channel-last activations.
#[derive(Debug, Clone)]
struct FastConv {
    w: Vec<f32>,
    b: Vec<f32>,
    c_in: usize,
    c_out: usize,
}

/// E_p's forward for inference, in plain Rust on one thread, channel-last.
///
/// A frame is about 1 M multiply-adds: split into candle ops, each of which
/// wakes the thread pool, it costs ~0.45 ms, much of it in wake-ups; here
/// it runs whole on the calling thread, with register-resident
/// accumulators over the output channels and a vectorised exp in the SiLU.
/// Numerically the same network as
/// [`ControlEncoder`] (a test holds them to 1e-4); training uses that one.
#[derive(Debug, Clone)]
pub struct FastEncoder {
    convs: Vec<FastConv>,
    /// `[m][h·w·c]` in channel-last order of the last feature map.
    head_w: Vec<f32>,
    head_b: Vec<f32>,
    width: usize,
    height: usize,
    m: usize,
}

fn tensor_vec(t: &Tensor) -> candle_core::Result<Vec<f32>> {
    t.to_dtype(DType::F32)?.flatten_all()?.to_vec1::<f32>()
}

impl FastEncoder {
    /// Copies the weights of `net` (built for `cfg`) into the fast layout.
    pub fn new(net: &ControlEncoder, cfg: &ControlConfig) -> candle_core::Result<Self> {
        let mut convs = Vec::new();
        for conv in &net.convs {
            let (c_out, c_in, kh, kw) = conv.weight().dims4()?;
            if (kh, kw) != (3, 3) {
                candle_core::bail!("fast encoder needs 3×3 kernels, got {kh}×{kw}");
            }
            let src = tensor_vec(conv.weight())?;
            let mut w = vec![0f32; src.len()];
            for co in 0..c_out {
                for ci in 0..c_in {
                    for k in 0..9 {
                        w[(k * c_in + ci) * c_out + co] = src[(co * c_in + ci) * 9 + k];
                    }
                }
            }
            let b = match conv.bias() {
                Some(b) => tensor_vec(b)?,
                None => vec![0.0; c_out],
            };
            convs.push(FastConv { w, b, c_in, c_out });
        }
        let (h, w) = (0..convs.len()).fold((cfg.image_height, cfg.image_width), |(h, w), _| {
            (halve(h), halve(w))
        });
        let c = convs.last().map_or(3, |l| l.c_out);
        let src = tensor_vec(net.head.weight())?;
        let m = cfg.latent_dim;
        if src.len() != m * c * h * w {
            candle_core::bail!("head has {} weights, expected {}", src.len(), m * c * h * w);
        }
        // candle flattens [C, H, W]; the fast path's map is [H, W, C].
        let mut head_w = vec![0f32; src.len()];
        for k in 0..m {
            for ci in 0..c {
                for y in 0..h {
                    for x in 0..w {
                        head_w[k * c * h * w + (y * w + x) * c + ci] =
                            src[k * c * h * w + (ci * h + y) * w + x];
                    }
                }
            }
        }
        let head_b = match net.head.bias() {
            Some(b) => tensor_vec(b)?,
            None => vec![0.0; m],
        };
        Ok(Self {
            convs,
            head_w,
            head_b,
            width: cfg.image_width,
            height: cfg.image_height,
            m,
        })
    }

    /// z = E_p(x) of one RGB8 frame at the encoder's resolution (the caller
    /// checks the size). Uses AVX2 and FMA where the CPU has them.
    pub fn encode(&self, rgb: &[u8]) -> Vec<f64> {
        #[cfg(target_arch = "x86_64")]
        {
            if is_x86_feature_detected!("avx2") && is_x86_feature_detected!("fma") {
                // SAFETY: the features the function is compiled for were
                // just detected on this CPU.
                return unsafe { self.encode_avx2(rgb) };
            }
        }
        self.encode_portable(rgb)
    }

    /// [`FastEncoder::encode_portable`] compiled for AVX2 + FMA.
    #[cfg(target_arch = "x86_64")]
    #[target_feature(enable = "avx2,fma")]
    unsafe fn encode_avx2(&self, rgb: &[u8]) -> Vec<f64> {
        self.encode_portable(rgb)
    }

    #[inline(always)]
    fn encode_portable(&self, rgb: &[u8]) -> Vec<f64> {
        let (mut h, mut w) = (self.height, self.width);
        let mut x: Vec<f32> = rgb.iter().map(|&v| f32::from(v) / 127.5 - 1.0).collect();
        for l in &self.convs {
            let (oh, ow) = (halve(h), halve(w));
            let mut y = vec![0f32; oh * ow * l.c_out];
            match l.c_out {
                16 => conv_s2::<16>(l, &x, h, w, &mut y),
                32 => conv_s2::<32>(l, &x, h, w, &mut y),
                _ => conv_s2_any(l, &x, h, w, &mut y),
            }
            silu_in_place(&mut y);
            x = y;
            (h, w) = (oh, ow);
        }
        (0..self.m)
            .map(|k| {
                let row = &self.head_w[k * x.len()..(k + 1) * x.len()];
                let dot: f32 = row.iter().zip(&x).map(|(a, b)| a * b).sum();
                f64::from(dot + self.head_b[k])
            })
            .collect()
    }
}

/// The input offsets `(channel-last index, tap)` of the 3×3 stride-2 taps
/// of output pixel `(oy, ox)` that fall inside an `h × w` map (zero
/// padding elsewhere).
#[inline(always)]
fn taps(oy: usize, ox: usize, h: usize, w: usize, c_in: usize) -> ([(usize, usize); 9], usize) {
    let mut out = [(0, 0); 9];
    let mut n = 0;
    for ky in 0..3 {
        let iy = (2 * oy + ky).wrapping_sub(1);
        if iy >= h {
            continue;
        }
        for kx in 0..3 {
            let ix = (2 * ox + kx).wrapping_sub(1);
            if ix >= w {
                continue;
            }
            out[n] = ((iy * w + ix) * c_in, ky * 3 + kx);
            n += 1;
        }
    }
    (out, n)
}

/// 3×3 stride-2 convolution with `C` output channels: the accumulators
/// are a `[f32; C]` the compiler keeps in vector registers across the
/// whole reduction, instead of a slice loaded and stored per input channel.
#[inline(always)]
fn conv_s2<const C: usize>(l: &FastConv, x: &[f32], h: usize, w: usize, y: &mut [f32]) {
    let (oh, ow) = (halve(h), halve(w));
    let mut bias = [0f32; C];
    bias.copy_from_slice(&l.b[..C]);
    for oy in 0..oh {
        for ox in 0..ow {
            let mut acc = bias;
            let (taps, n) = taps(oy, ox, h, w, l.c_in);
            for &(src, k) in &taps[..n] {
                let xs = &x[src..src + l.c_in];
                let ws = &l.w[k * l.c_in * C..(k + 1) * l.c_in * C];
                for (v, wrow) in xs.iter().zip(ws.chunks_exact(C)) {
                    for (a, wv) in acc.iter_mut().zip(wrow) {
                        *a += v * wv;
                    }
                }
            }
            y[(oy * ow + ox) * C..(oy * ow + ox + 1) * C].copy_from_slice(&acc);
        }
    }
}

/// [`conv_s2`] for any channel count.
fn conv_s2_any(l: &FastConv, x: &[f32], h: usize, w: usize, y: &mut [f32]) {
    let (oh, ow) = (halve(h), halve(w));
    let c = l.c_out;
    for oy in 0..oh {
        for ox in 0..ow {
            let out = &mut y[(oy * ow + ox) * c..(oy * ow + ox + 1) * c];
            out.copy_from_slice(&l.b);
            let (taps, n) = taps(oy, ox, h, w, l.c_in);
            for &(src, k) in &taps[..n] {
                for ci in 0..l.c_in {
                    let v = x[src + ci];
                    let wrow = &l.w[(k * l.c_in + ci) * c..][..c];
                    for (o, wv) in out.iter_mut().zip(wrow) {
                        *o += v * wv;
                    }
                }
            }
        }
    }
}

/// x·σ(x) over a slice with [`exp_approx`], which vectorises where libm's
/// scalar `exp` does not (one call per activation, ~11k a frame).
#[inline(always)]
fn silu_in_place(v: &mut [f32]) {
    for o in v.iter_mut() {
        *o /= 1.0 + exp_approx(-*o);
    }
}

/// The loaded encoder with its config. Immutable: share behind an `Arc`.
#[derive(Debug)]
pub struct ControlModel {
    /// The config it was built from.
    pub config: ControlConfig,
    /// The network.
    pub encoder: ControlEncoder,
    /// Its inference path.
    fast: FastEncoder,
    /// Identities of the files loaded.
    pub files: Vec<WeightFileInfo>,
    device: Device,
}

impl ControlModel {
    /// Loads `control.json` and `control.safetensors` from `dir`; every
    /// failure names the file.
    pub fn load(dir: &Path, device: &Device) -> Result<Self, ModelError> {
        let config_path = dir.join(CONTROL_CONFIG_FILE);
        let weights_path = dir.join(CONTROL_WEIGHTS_FILE);
        let config_bytes = read_file(&config_path)?;
        let config: ControlConfig =
            serde_json::from_slice(&config_bytes).map_err(|e| ModelError::Corrupt {
                path: config_path.clone(),
                message: e.to_string(),
            })?;
        config.check(&config_path)?;
        let weight_bytes = read_file(&weights_path)?;
        let tensors = load_tensors(&weights_path, &weight_bytes, device)?;
        let encoder = ControlEncoder::new(
            VarBuilder::from_tensors(tensors, DType::F32, device),
            &config,
        )
        .map_err(|e| ModelError::Mismatch {
            path: weights_path.clone(),
            message: e.to_string(),
        })?;
        let fast = FastEncoder::new(&encoder, &config).map_err(|e| ModelError::Mismatch {
            path: weights_path.clone(),
            message: e.to_string(),
        })?;
        Ok(Self {
            files: vec![
                file_info(CONTROL_CONFIG_FILE, &config_bytes),
                file_info(CONTROL_WEIGHTS_FILE, &weight_bytes),
            ],
            config,
            encoder,
            fast,
            device: device.clone(),
        })
    }

    /// Builds from a network in memory (training and tests).
    pub fn from_parts(
        config: ControlConfig,
        encoder: ControlEncoder,
        device: &Device,
    ) -> Result<Self, ModelError> {
        let fast = FastEncoder::new(&encoder, &config)?;
        Ok(Self {
            config,
            encoder,
            fast,
            files: Vec::new(),
            device: device.clone(),
        })
    }

    /// z = E_p(x) by the candle network (the training path), for frames at
    /// the encoder's resolution. [`ControlModel::encode`] gives the same
    /// values faster.
    pub fn encode_reference(&self, frames: &[&RgbImage]) -> Result<Vec<Vec<f64>>, ModelError> {
        self.check_sizes(frames)?;
        if frames.is_empty() {
            return Ok(Vec::new());
        }
        let (w, h) = (self.config.image_width, self.config.image_height);
        let data: Vec<&[u8]> = frames.iter().map(|f| f.data.as_slice()).collect();
        let x = rgb_batch_to_tensor(&data, w, h, &self.device)?;
        let z = self.encoder.forward(&x)?.to_dtype(DType::F64)?;
        Ok(z.to_vec2::<f64>()?)
    }

    fn check_sizes(&self, frames: &[&RgbImage]) -> Result<(), ModelError> {
        let (w, h) = (self.config.image_width, self.config.image_height);
        for (i, f) in frames.iter().enumerate() {
            if f.width as usize != w || f.height as usize != h || f.data.len() != w * h * 3 {
                return Err(ModelError::Input(format!(
                    "frame {i} is {}×{}, the control encoder takes {w}×{h}",
                    f.width, f.height
                )));
            }
        }
        Ok(())
    }

    /// z = E_p(x) for frames at the encoder's resolution, by
    /// [`FastEncoder`] on the calling thread. Its cost per frame, beside
    /// candle's (~0.45 ms on the 2-core machine), is printed by `cargo run
    /// --release -p phytac-server --example servo_frame_cost`.
    pub fn encode(&self, frames: &[&RgbImage]) -> Result<Vec<Vec<f64>>, ModelError> {
        self.check_sizes(frames)?;
        Ok(frames.iter().map(|f| self.fast.encode(&f.data)).collect())
    }

    /// e = diag(1/S_scale)(z − z_g).
    pub fn error(&self, z: &[f64], z_goal: &[f64]) -> DVector<f64> {
        DVector::from_iterator(
            self.config.latent_dim,
            z.iter()
                .zip(z_goal)
                .zip(&self.config.s_scale)
                .map(|((z, g), s)| (z - g) / s),
        )
    }

    /// The normal force a latent encodes, N (≥ 0).
    pub fn force_n(&self, z: &[f64]) -> f64 {
        self.physical(z)
            .first()
            .map_or(0.0, |l| (l.exp() - self.config.force_offset_n).max(0.0))
    }

    /// The latent in physical units (see [`LATENT_NAMES`]).
    pub fn physical(&self, z: &[f64]) -> Vec<f64> {
        z.iter()
            .zip(self.config.target_mean.iter().zip(&self.config.target_std))
            .map(|(z, (m, s))| m + s * z)
            .collect()
    }
}

/// Writes `control.json` and `control.safetensors` into `dir`.
pub fn save_control(dir: &Path, config: &ControlConfig, varmap: &VarMap) -> Result<(), ModelError> {
    std::fs::create_dir_all(dir).map_err(|source| ModelError::Missing {
        path: dir.to_path_buf(),
        source,
    })?;
    varmap.save(dir.join(CONTROL_WEIGHTS_FILE))?;
    save_control_config(dir, config)
}

/// Writes `control.json` alone into `dir` (the weights beside it kept).
pub fn save_control_config(dir: &Path, config: &ControlConfig) -> Result<(), ModelError> {
    let path = dir.join(CONTROL_CONFIG_FILE);
    let json = serde_json::to_vec_pretty(config).map_err(|e| ModelError::Corrupt {
        path: path.clone(),
        message: e.to_string(),
    })?;
    std::fs::write(&path, json).map_err(|source| ModelError::Missing { path, source })
}

/// One finger's frames of one trial, in order.
#[derive(Debug, Clone)]
pub struct Track {
    /// Index of the trial in the data set.
    pub trial: usize,
    /// `Category/Object/trial/L|R`.
    pub id: String,
    /// Category.
    pub category: String,
    /// Frame numbers (1-based), ascending.
    pub frames: Vec<u32>,
    /// Indices into [`TrackSet::images`], one per frame.
    pub images: Vec<usize>,
    /// Gripper command per frame, mm.
    pub command_mm: Vec<f64>,
    /// Gripper feedback per frame, mm.
    pub feedback_mm: Vec<f64>,
    /// Physical targets per frame (simulated data only).
    pub targets: Option<Vec<[f64; 3]>>,
    /// Normal force per frame, N (simulated data only).
    pub force_n: Option<Vec<f64>>,
    /// First frame in contact.
    pub start: u32,
    /// The force-optimal frame.
    pub best: u32,
    /// The slip frame.
    pub end: u32,
}

impl Track {
    /// Position of frame number `n` in the track.
    pub fn position(&self, n: u32) -> Option<usize> {
        self.frames.iter().position(|&f| f == n)
    }
}

/// Every frame of some trials at the encoder's resolution.
#[derive(Debug, Clone)]
pub struct TrackSet {
    /// Width.
    pub width: usize,
    /// Height.
    pub height: usize,
    /// RGB8 images.
    pub images: Vec<RgbImage>,
    /// The tracks.
    pub tracks: Vec<Track>,
}

/// Per-frame ground truth of a simulated trial.
#[derive(Debug, Deserialize)]
struct TruthFrames {
    force_n: Vec<f64>,
    contact_area_left_mm2: Vec<f64>,
    contact_area_right_mm2: Vec<f64>,
    peak_gel_indentation_left_mm: Vec<f64>,
    peak_gel_indentation_right_mm: Vec<f64>,
}

#[derive(Debug, Deserialize)]
struct Truth {
    frames: TruthFrames,
}

fn read_truth(path: &Path) -> Result<Truth, ModelError> {
    let bytes = read_file(path)?;
    serde_json::from_slice(&bytes).map_err(|e| ModelError::Corrupt {
        path: path.to_path_buf(),
        message: e.to_string(),
    })
}

impl TrackSet {
    /// Reads every frame of `trials` (indices into `ds.trials`), both
    /// fingers, at `width × height`, in parallel, with the simulator's
    /// per-frame truth where the trial has it.
    pub fn load(
        ds: &Dataset,
        trials: &[usize],
        width: usize,
        height: usize,
    ) -> Result<Self, ModelError> {
        let force_offset = FORCE_OFFSET_N;
        let mut tracks = Vec::new();
        let mut paths: Vec<PathBuf> = Vec::new();
        for &ti in trials {
            let t = &ds.trials[ti];
            let truth = t.truth.as_deref().map(read_truth).transpose()?;
            for f in &t.fingers {
                let mut track = Track {
                    trial: ti,
                    id: format!("{}/{}", t.id(), f.side),
                    category: t.category.clone(),
                    frames: Vec::new(),
                    images: Vec::new(),
                    command_mm: Vec::new(),
                    feedback_mm: Vec::new(),
                    targets: truth.as_ref().map(|_| Vec::new()),
                    force_n: truth.as_ref().map(|_| Vec::new()),
                    start: f.start,
                    best: f.best,
                    end: f.end,
                };
                for &n in &f.frames {
                    let Some(row) = t.log.get((n as usize).wrapping_sub(1)) else {
                        continue;
                    };
                    if let Some(tr) = &truth {
                        let i = n as usize - 1;
                        let fr = &tr.frames;
                        let (area, peak) = if f.side == "R" {
                            (
                                &fr.contact_area_right_mm2,
                                &fr.peak_gel_indentation_right_mm,
                            )
                        } else {
                            (&fr.contact_area_left_mm2, &fr.peak_gel_indentation_left_mm)
                        };
                        let (Some(&force), Some(&area), Some(&peak)) =
                            (fr.force_n.get(i), area.get(i), peak.get(i))
                        else {
                            continue;
                        };
                        if let Some(v) = track.targets.as_mut() {
                            v.push([
                                (force.max(0.0) + force_offset).ln(),
                                area.max(0.0).sqrt(),
                                peak.max(0.0),
                            ]);
                        }
                        if let Some(v) = track.force_n.as_mut() {
                            v.push(force);
                        }
                    }
                    track.frames.push(n);
                    track.images.push(paths.len());
                    track.command_mm.push(row.command_mm);
                    track.feedback_mm.push(row.feedback_mm);
                    paths.push(f.frame_path(n));
                }
                if !track.frames.is_empty() {
                    tracks.push(track);
                }
            }
        }
        let images = paths
            .par_iter()
            .map(|p| {
                load_resized(p, width as u32, height as u32).map_err(|e| ModelError::Corrupt {
                    path: p.clone(),
                    message: e.to_string(),
                })
            })
            .collect::<Result<Vec<_>, _>>()?;
        Ok(Self {
            width,
            height,
            images,
            tracks,
        })
    }

    /// `(image index, targets)` of every frame with targets.
    fn labelled(&self) -> Vec<(usize, [f64; 3])> {
        self.tracks
            .iter()
            .filter_map(|t| t.targets.as_ref().map(|v| (t, v)))
            .flat_map(|(t, v)| t.images.iter().copied().zip(v.iter().copied()))
            .collect()
    }
}

/// Settings of E_p training.
#[derive(Debug, Clone, Copy)]
pub struct ControlTrainOptions {
    /// Optimiser steps.
    pub steps: usize,
    /// Frames per step.
    pub batch: usize,
    /// Peak learning rate.
    pub lr: f64,
    /// Seed of the initialisation and the batches.
    pub seed: u64,
    /// Share of the training frames shown through the goal model's VAE
    /// (D(E(x)), when those images are given), with the same targets.
    pub decoded_fraction: f64,
}

impl Default for ControlTrainOptions {
    fn default() -> Self {
        Self {
            steps: 3000,
            batch: 64,
            lr: 2e-3,
            seed: 7,
            decoded_fraction: 0.5,
        }
    }
}

/// Trains E_p on the labelled frames of `set` (MSE on the standardised
/// targets), then sets S_scale from the in-contact training latents.
///
/// `decoded`, when given, holds every frame of `set` through the goal
/// model's VAE (`decoded[i]` of `set.images[i]`); a share
/// `opts.decoded_fraction` of each batch is drawn from it with the frame's
/// own targets. Goals always reach the servo as VAE decodes while live
/// frames never do: this teaches E_p to read both as the state they show,
/// rather than the decoder's blur as a lighter touch.
///
/// Returns the model, its variables and the loss per step.
pub fn train_control(
    set: &TrackSet,
    decoded: Option<&[RgbImage]>,
    opts: &ControlTrainOptions,
    progress: &ProgressBar,
) -> Result<(ControlModel, VarMap, Vec<f64>), ModelError> {
    let device = Device::Cpu;
    if let Some(d) = decoded {
        if d.len() != set.images.len() {
            return Err(ModelError::Input(format!(
                "{} decoded frames for {} frames",
                d.len(),
                set.images.len()
            )));
        }
    }
    let labelled = set.labelled();
    if labelled.is_empty() {
        return Err(ModelError::Input(
            "no frame with simulator truth to train the control encoder on".into(),
        ));
    }
    let mut config = ControlConfig::new(set.width, set.height);
    let n = labelled.len() as f64;
    for k in 0..3 {
        let mean = labelled.iter().map(|(_, t)| t[k]).sum::<f64>() / n;
        let var = labelled
            .iter()
            .map(|(_, t)| (t[k] - mean).powi(2))
            .sum::<f64>()
            / n;
        config.target_mean[k] = mean;
        config.target_std[k] = var.sqrt().max(1e-6);
    }
    let varmap = VarMap::new();
    // Candle's CPU initialisation draws from its own unseeded RNG; the
    // batches are a function of (seed, step).
    let encoder = ControlEncoder::new(
        VarBuilder::from_varmap(&varmap, DType::F32, &device),
        &config,
    )?;
    let mut adam = AdamW::new(&varmap, 1e-4)?;
    progress.set_length(opts.steps as u64);
    let mut losses = Vec::with_capacity(opts.steps);
    let t0 = Instant::now();
    for step in 0..opts.steps {
        let mut rng = ChaCha8Rng::seed_from_u64(opts.seed ^ (step as u64) << 8);
        let pick: Vec<&(usize, [f64; 3])> = (0..opts.batch)
            .map(|_| &labelled[rng.random_range(0..labelled.len())])
            .collect();
        let imgs: Vec<&[u8]> = pick
            .iter()
            .map(|(i, _)| match decoded {
                Some(d) if rng.random::<f64>() < opts.decoded_fraction => d[*i].data.as_slice(),
                _ => set.images[*i].data.as_slice(),
            })
            .collect();
        let x = rgb_batch_to_tensor(&imgs, set.width, set.height, &device)?;
        let y: Vec<f32> = pick
            .iter()
            .flat_map(|(_, t)| {
                (0..3).map(|k| ((t[k] - config.target_mean[k]) / config.target_std[k]) as f32)
            })
            .collect();
        let y = Tensor::from_vec(y, (opts.batch, 3), &device)?;
        let loss = (encoder.forward(&x)? - y)?.sqr()?.mean_all()?;
        adam.backward_step(
            &loss,
            learning_rate(step, opts.steps, opts.steps / 20, opts.lr, 0.02),
        )?;
        let l = f64::from(loss.to_scalar::<f32>()?);
        losses.push(l);
        progress.set_message(format!("MSE {l:.4}"));
        progress.inc(1);
    }
    let mut model = ControlModel::from_parts(config, encoder, &device)?;
    model.config.training = serde_json::json!({
        "frames": labelled.len(),
        "steps": opts.steps,
        "batch": opts.batch,
        "lr": opts.lr,
        "seed": opts.seed,
        "decoded_fraction": decoded.map_or(0.0, |_| opts.decoded_fraction),
        "seconds": t0.elapsed().as_secs_f64(),
        "final_mse_standardised": mean_tail(&losses, 100),
    });
    let scale = latent_scale(&model, set)?;
    model.config.s_scale = scale;
    Ok((model, varmap, losses))
}

fn mean_tail(v: &[f64], k: usize) -> f64 {
    let k = k.min(v.len()).max(1);
    v[v.len().saturating_sub(k)..].iter().sum::<f64>() / k as f64
}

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

    #[test]
    fn config_checks_lengths() {
        let mut c = ControlConfig::new(32, 56);
        assert!(c.check(Path::new("control.json")).is_ok());
        c.b0.pop();
        let err = c
            .check(Path::new("control.json"))
            .map_err(|e| e.to_string());
        assert!(err.is_err_and(|e| e.contains("b0 has 2 values")));
    }
}
