//! The control-aware encoder E_p of the latent servo (docs/method.md): a small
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

use std::path::Path;

use candle_core::{DType, Device, Module, Tensor};
use candle_nn::{VarBuilder, VarMap};
use nalgebra::{DMatrix, DVector};
use phytac_image::RgbImage;
use serde::{Deserialize, Serialize};

use crate::conv::{Conv2d, ConvConfig};
use crate::fastmath::exp_approx;
use crate::nn::Linear;
use crate::phy_ldm::{file_info, load_tensors, read_file, ModelError, WeightFileInfo};
use crate::pixels::rgb_batch_to_tensor;

/// The config file's name in a weights folder.
pub const CONTROL_CONFIG_FILE: &str = "control.json";
/// E_p's weight file.
pub const CONTROL_WEIGHTS_FILE: &str = "control.safetensors";
/// E_p's training record beside its config (data, settings, losses, fit
/// residuals, measured monotonicity), never read to serve; older configs
/// carried it inline as `training`, which loading skips.
pub const CONTROL_TRAINING_RECORD_FILE: &str = "control.training.json";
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

#[cfg(test)]
mod tests {
    use super::*;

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
