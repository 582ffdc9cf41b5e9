//! Phy-LDM as one loadable model: the VAE, the conditioned U-Net, the noise
//! schedule and the config that ties them to an image resolution; weight
//! files on disk; batched goal prediction.
//!
//! A weights folder holds `phy_ldm.json` ([`ModelConfig`]),
//! `vae.safetensors` and `unet.safetensors` (the U-Net's EMA weights with
//! its condition embedder).

use std::collections::HashMap;
use std::path::{Path, PathBuf};

use candle_core::{DType, Device, Tensor};
use candle_nn::var_builder::SimpleBackend;
use candle_nn::VarBuilder;
use rand::SeedableRng;
use serde::{Deserialize, Serialize};
use sha2::{Digest, Sha256};

use crate::ddim::Schedule;
use crate::pixels::{rgb_batch_to_tensor, tensor_to_rgb_batch};
use crate::unet::{Condition, UNet, UNetConfig};
use crate::vae::{Vae, VaeConfig};
use phytac_image::RgbImage;

/// The config file's name in a weights folder.
pub const CONFIG_FILE: &str = "phy_ldm.json";
/// The VAE's weight file.
pub const VAE_FILE: &str = "vae.safetensors";
/// The U-Net's weight file.
pub const UNET_FILE: &str = "unet.safetensors";
/// The training record beside the config (data, settings, losses, measured
/// metrics, times): written by `phytac-train`, never read to serve. Configs
/// of format version 5 and earlier carried it inline as `training`, which
/// [`read_config`] skips.
pub const TRAINING_RECORD_FILE: &str = "phy_ldm.training.json";
/// The version of the folder layout and config this code writes. Version
/// 2 added [`ModelConfig::target`]: a version-1 reader would ignore the
/// field and sample the change from first contact as if it were the goal
/// latent, so such a reader must refuse the file rather than serve wrong
/// goals. Version 3 added [`UNetConfig::extra_blocks`]: a version-2 reader
/// would ignore it and build the shallower U-Net from the file's other
/// tensors. Version 4 added [`VaeConfig::decoder_extra_blocks`], for the
/// same reason on the decoder. Version 5 added [`VaeConfig::refiner`]: a
/// version-4 reader would serve goals without the refiner they were
/// trained through.
pub const FORMAT_VERSION: u32 = 5;

/// The oldest config version this code reads (absent fields take their
/// defaults).
pub const OLDEST_FORMAT_VERSION: u32 = 1;

/// Everything needed to rebuild the networks and use them, saved beside the
/// weights.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ModelConfig {
    /// [`FORMAT_VERSION`] of the writer.
    pub format_version: u32,
    /// Model image width (across the pad), pixels.
    pub image_width: usize,
    /// Model image height (along the pad), pixels.
    pub image_height: usize,
    /// VAE architecture.
    pub vae: VaeConfig,
    /// U-Net architecture and texture vocabulary.
    pub unet: UNetConfig,
    /// Diffusion runs on `latent_scale · E(x)` (unit variance on training
    /// data), as Stable Diffusion's scale factor.
    pub latent_scale: f64,
    /// Training timesteps T of the cosine schedule.
    pub timesteps: usize,
    /// What the U-Net predicts (absent in older configs: ε).
    #[serde(default)]
    pub prediction: crate::ddim::Prediction,
    /// How the sampled latent becomes the goal image (absent in older
    /// configs: direct).
    #[serde(default)]
    pub decode: GoalDecode,
    /// What the diffusion samples (absent in older configs: the goal
    /// latent itself).
    #[serde(default)]
    pub target: DiffusionTarget,
}

/// How a sampled goal latent becomes the goal image.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum GoalDecode {
    /// x̂_s = D(ẑ_s).
    #[default]
    Direct,
    /// x̂_s = x_c + D(ẑ_s) − D(z_in): only the change from first contact
    /// goes through the decoder, so the detail of x_c the VAE cannot
    /// reproduce (texture, markers, the sensor's own pattern) is kept
    /// and the decoder's error largely cancels between the two terms.
    /// Costs a second decode per goal.
    Residual,
}

/// What the diffusion samples, in the scaled latent space
/// (`latent_scale · E(x)`).
#[derive(Debug, Clone, Copy, PartialEq, Default, Serialize, Deserialize)]
#[serde(tag = "kind", rename_all = "lowercase")]
pub enum DiffusionTarget {
    /// z_s: the goal latent, conditioned on z_in.
    #[default]
    Goal,
    /// r = scale · (z_s − z_in), the change from first contact, with
    /// `scale` giving r unit RMS on the training pairs. The goal
    /// latent is z_in + r / scale. Most of z_s is z_in itself; diffusing
    /// the change spends the U-Net's capacity (and the noise schedule's
    /// signal-to-noise range) on what the physics condition decides —
    /// how much deeper and wider the imprint grows — and a prediction of
    /// no change returns x_c exactly under [`GoalDecode::Residual`].
    Change {
        /// `1 / RMS(z_s − z_in)` over the training pairs.
        scale: f64,
    },
}

impl DiffusionTarget {
    /// The diffused sample of scaled latents: `z_s`, or `scale·(z_s − z_in)`.
    pub fn to_diffused(&self, z_s: &Tensor, z_in: &Tensor) -> Result<Tensor, ModelError> {
        Ok(match *self {
            Self::Goal => z_s.clone(),
            Self::Change { scale } => ((z_s - z_in)? * scale)?,
        })
    }

    /// The scaled goal latent of a diffused sample: the inverse of
    /// [`Self::to_diffused`].
    pub fn to_goal(&self, sample: &Tensor, z_in: &Tensor) -> Result<Tensor, ModelError> {
        Ok(match *self {
            Self::Goal => sample.clone(),
            Self::Change { scale } => ((sample / scale)? + z_in)?,
        })
    }
}

impl ModelConfig {
    /// Latent shape `[C_z, h, w]`.
    pub fn latent_shape(&self) -> [usize; 3] {
        let f = self.vae.downsampling();
        [
            self.vae.latent_channels,
            self.image_height / f,
            self.image_width / f,
        ]
    }
}

/// Errors of loading weights or predicting.
#[derive(Debug, thiserror::Error)]
pub enum ModelError {
    /// A weight or config file is not there.
    #[error("{}: missing ({source})", path.display())]
    Missing {
        /// The file.
        path: PathBuf,
        /// The I/O error.
        source: std::io::Error,
    },
    /// A file is there but cannot be parsed.
    #[error("{}: corrupt: {message}", path.display())]
    Corrupt {
        /// The file.
        path: PathBuf,
        /// What the parser said.
        message: String,
    },
    /// The file parses but does not fit the config (a tensor missing or of
    /// the wrong shape, an unsupported format version).
    #[error("{}: does not match the config: {message}", path.display())]
    Mismatch {
        /// The file.
        path: PathBuf,
        /// What is wrong.
        message: String,
    },
    /// A caller's input cannot be used.
    #[error("invalid input: {0}")]
    Input(String),
    /// A tensor operation failed.
    #[error("tensor operation failed: {0}")]
    Candle(#[from] candle_core::Error),
}

/// Default DDIM steps of a goal (PredictTactileGoal, `predict`, `eval`;
/// the server's `--goal-steps`). A goal is the mean of many draws, and
/// the mean is settled after two steps (more steps scored the same, one
/// step less: docs/experiments.md): more steps sharpen each draw, which
/// the mean averages out. Cost: one U-Net pass per step.
pub const DEFAULT_DDIM_STEPS: u32 = 2;

/// Default draws averaged into a goal (the server's `--goal-samples`):
/// the mean estimates the goal's expectation, the least-squares goal, and
/// at 2 steps 16 draws cost fewer U-Net rows than 4 draws at 10 (32
/// against 40) and scored higher on held-out grasps
/// (docs/experiments.md). A request of 16 draws holds more rows than the
/// server's default batch of 8 and runs as a batch of its own: past a few
/// rows the U-Net's cost grows nearly with the rows, so there is little
/// for batching to gain.
pub const DEFAULT_GOAL_SAMPLES: u32 = 16;

/// One goal query at model resolution.
#[derive(Debug, Clone)]
pub struct GoalInput {
    /// x_c, model resolution.
    pub first_contact: RgbImage,
    /// The finger's contact-depth image, model resolution.
    pub contact_depth: RgbImage,
    /// Object mass, g (finite, > 0).
    pub mass_g: f32,
    /// Material label (unknown → `<unk>`).
    pub texture: String,
    /// Gripper command at x_c, mm.
    pub command_mm: Option<f32>,
    /// Lever arm of the centre of mass about the closing axis, mm
    /// (RankGrasps' estimate), when known; weights without the lever-arm
    /// input ignore it.
    pub lever_arm_mm: Option<f32>,
    /// Seed of the initial noise: equal seeds give equal goals, alone or in
    /// a batch.
    pub seed: u64,
    /// Draws averaged into the goal (≥ 1; 0 counts as 1). One draw is a
    /// sample of the goal's distribution given the conditions; the mean of
    /// several estimates its expectation, the least-squares goal, which is
    /// what a controller should aim at when the conditions leave the goal
    /// uncertain.
    /// Draw 0 is the single draw of the same seed. Each draw costs one row
    /// of every U-Net pass.
    pub samples: usize,
}

/// Largest mass a goal query may carry, g: far beyond any object a
/// parallel gripper lifts, small enough that `ln(1 + M)` stays well inside
/// the embedder's trained range.
pub const MAX_MASS_G: f32 = 1.0e6;

/// Largest |gripper command| a goal query may carry, mm: no gripper opens
/// a metre, and the command token's input `u_c / 100 mm` stays O(1).
pub const MAX_COMMAND_MM: f32 = 1000.0;

/// Largest lever arm a goal query may carry, mm (as the ranking's bound).
pub const MAX_LEVER_ARM_MM: f32 = 1000.0;

/// Checks a goal query's scalars as the model will use them, in f32: a
/// mass that is positive as an f64 can be 0 as an f32, a command finite as
/// an f64 can be infinite, and either would break the whole batch it rides
/// in. Mass in (0, [`MAX_MASS_G`]], command within ±[`MAX_COMMAND_MM`],
/// lever arm in [0, [`MAX_LEVER_ARM_MM`]]. Errors
/// ([`ModelError::Input`]) start with the wire's field name. O(1).
pub fn check_goal_scalars(
    mass_g: f32,
    command_mm: Option<f32>,
    lever_arm_mm: Option<f32>,
) -> Result<(), ModelError> {
    if !(mass_g.is_finite() && mass_g > 0.0 && mass_g <= MAX_MASS_G) {
        return Err(ModelError::Input(format!(
            "mass_g: {mass_g} g as f32 (must be finite, > 0 and at most {MAX_MASS_G} g)"
        )));
    }
    if let Some(c) = command_mm {
        if !(c.is_finite() && c.abs() <= MAX_COMMAND_MM) {
            return Err(ModelError::Input(format!(
                "command_mm: {c} mm as f32 (must be finite and within ±{MAX_COMMAND_MM} mm)"
            )));
        }
    }
    if let Some(r) = lever_arm_mm {
        if !(r.is_finite() && (0.0..=MAX_LEVER_ARM_MM).contains(&r)) {
            return Err(ModelError::Input(format!(
                "lever_arm_mm: {r} mm as f32 (must be finite and in [0, {MAX_LEVER_ARM_MM}] mm)"
            )));
        }
    }
    Ok(())
}

impl GoalInput {
    /// The draws this query averages: `samples`, at least one. Each is one
    /// U-Net row of every DDIM step.
    pub fn draws(&self) -> usize {
        self.samples.max(1)
    }

    /// Checks the query in the arithmetic the model uses (f32): its
    /// scalars by [`check_goal_scalars`], and its images non-empty. Errors
    /// name the field as the wire does. O(1).
    pub fn check(&self) -> Result<(), ModelError> {
        check_goal_scalars(self.mass_g, self.command_mm, self.lever_arm_mm)?;
        for (img, field) in [
            (&self.first_contact, "first_contact"),
            (&self.contact_depth, "contact_depth"),
        ] {
            if img.width == 0 || img.height == 0 {
                return Err(ModelError::Input(format!(
                    "{field}: empty image ({}×{})",
                    img.width, img.height
                )));
            }
        }
        Ok(())
    }
}

/// One predicted goal.
#[derive(Debug, Clone)]
pub struct GoalOutput {
    /// x̂_s, model resolution.
    pub image: RgbImage,
    /// z_g (unscaled VAE latent), `[C_z, h, w]` row-major.
    pub latent: Vec<f32>,
}

/// A weight file's identity, for model metadata.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct WeightFileInfo {
    /// File name in the folder.
    pub name: String,
    /// SHA-256, hex.
    pub sha256: String,
    /// Size in bytes.
    pub bytes: u64,
}

/// The loaded model. Immutable after loading: share it behind an `Arc` and
/// call [`PhyLdm::predict`] from any thread.
#[derive(Debug)]
pub struct PhyLdm {
    /// The config it was built from.
    pub config: ModelConfig,
    /// The VAE.
    pub vae: Vae,
    /// The U-Net.
    pub unet: UNet,
    /// The noise schedule.
    pub schedule: Schedule,
    /// Identities of the files loaded.
    pub files: Vec<WeightFileInfo>,
    device: Device,
}

pub(crate) fn read_file(path: &Path) -> Result<Vec<u8>, ModelError> {
    std::fs::read(path).map_err(|source| ModelError::Missing {
        path: path.to_path_buf(),
        source,
    })
}

pub(crate) fn file_info(name: &str, bytes: &[u8]) -> WeightFileInfo {
    let digest = Sha256::digest(bytes);
    WeightFileInfo {
        name: name.to_string(),
        sha256: digest.iter().map(|b| format!("{b:02x}")).collect(),
        bytes: bytes.len() as u64,
    }
}

/// Parses a safetensors file's bytes into tensors on `device`.
pub(crate) fn load_tensors(
    path: &Path,
    bytes: &[u8],
    device: &Device,
) -> Result<HashMap<String, Tensor>, ModelError> {
    candle_core::safetensors::load_buffer(bytes, device).map_err(|e| ModelError::Corrupt {
        path: path.to_path_buf(),
        message: e.to_string(),
    })
}

/// The tensors of one weight file, lent to a network's constructor, noting
/// which names it reads: what it leaves unread shows a file written for
/// another architecture (deeper, or with an input the config lacks), from
/// whose shared tensors the config's network would be one nobody trained.
struct ReadTracking {
    tensors: HashMap<String, Tensor>,
    read: std::sync::Arc<std::sync::Mutex<std::collections::HashSet<String>>>,
}

impl SimpleBackend for ReadTracking {
    fn get(
        &self,
        s: candle_core::Shape,
        name: &str,
        h: candle_nn::Init,
        dtype: DType,
        dev: &Device,
    ) -> candle_core::Result<Tensor> {
        if let Ok(mut read) = self.read.lock() {
            read.insert(name.to_string());
        }
        SimpleBackend::get(&self.tensors, s, name, h, dtype, dev)
    }

    fn get_unchecked(&self, name: &str, dtype: DType, dev: &Device) -> candle_core::Result<Tensor> {
        if let Ok(mut read) = self.read.lock() {
            read.insert(name.to_string());
        }
        SimpleBackend::get_unchecked(&self.tensors, name, dtype, dev)
    }

    fn contains_tensor(&self, name: &str) -> bool {
        SimpleBackend::contains_tensor(&self.tensors, name)
    }
}

/// Builds a network from one weight file's tensors (`build` given the
/// builder) and refuses the file, naming it, when a tensor is absent, of
/// the wrong shape, or left unread. One build; O(tensors) bookkeeping.
fn build_exactly<T>(
    path: &Path,
    tensors: HashMap<String, Tensor>,
    device: &Device,
    build: impl FnOnce(VarBuilder) -> candle_core::Result<T>,
) -> Result<T, ModelError> {
    let mismatch = |message: String| ModelError::Mismatch {
        path: path.to_path_buf(),
        message,
    };
    let mut names: Vec<String> = tensors.keys().cloned().collect();
    let read = std::sync::Arc::new(std::sync::Mutex::new(std::collections::HashSet::new()));
    let backend = ReadTracking {
        tensors,
        read: read.clone(),
    };
    let network = build(VarBuilder::from_backend(
        Box::new(backend),
        DType::F32,
        device.clone(),
    ))
    .map_err(|e| mismatch(e.to_string()))?;
    let read = read
        .lock()
        .map_err(|_| mismatch("read set poisoned".into()))?;
    names.retain(|n| !read.contains(n));
    names.sort();
    match names.first() {
        None => Ok(network),
        Some(first) => Err(mismatch(format!(
            "{} tensor(s) the config's network does not use, first {first}: the file was written for another architecture",
            names.len()
        ))),
    }
}

/// Reads and checks a weights folder's config.
pub fn read_config(dir: &Path) -> Result<ModelConfig, ModelError> {
    let path = dir.join(CONFIG_FILE);
    parse_config(&path, &read_file(&path)?)
}

/// Parses and checks a config file's bytes (`path` names it in errors).
fn parse_config(path: &Path, bytes: &[u8]) -> Result<ModelConfig, ModelError> {
    let path = path.to_path_buf();
    let config: ModelConfig = serde_json::from_slice(bytes).map_err(|e| ModelError::Corrupt {
        path: path.clone(),
        message: e.to_string(),
    })?;
    if !(OLDEST_FORMAT_VERSION..=FORMAT_VERSION).contains(&config.format_version) {
        return Err(ModelError::Mismatch {
            path,
            message: format!(
                "format version {} (this build reads {OLDEST_FORMAT_VERSION} to {FORMAT_VERSION})",
                config.format_version
            ),
        });
    }
    let f = config.vae.downsampling();
    if config.image_width == 0
        || config.image_height == 0
        || !config.image_width.is_multiple_of(2 * f)
        || !config.image_height.is_multiple_of(2 * f)
    {
        return Err(ModelError::Mismatch {
            path,
            message: format!(
                "image {}×{} is not a positive multiple of {} (twice the VAE's downsampling)",
                config.image_width,
                config.image_height,
                2 * f
            ),
        });
    }
    Ok(config)
}

/// Box–Muller normals from a seeded ChaCha stream.
pub fn normal_vec(rng: &mut rand_chacha::ChaCha8Rng, n: usize) -> Vec<f32> {
    use rand::Rng;
    let mut out = Vec::with_capacity(n + 1);
    while out.len() < n {
        let u1: f64 = rng.random::<f64>().max(1e-12);
        let u2: f64 = rng.random();
        let r = (-2.0 * u1.ln()).sqrt();
        let th = 2.0 * std::f64::consts::PI * u2;
        out.push((r * th.cos()) as f32);
        out.push((r * th.sin()) as f32);
    }
    out.truncate(n);
    out
}

impl PhyLdm {
    /// Loads a weights folder onto `device`. Every failure names the file:
    /// missing, corrupt (not JSON / not safetensors) or mismatched (a tensor
    /// absent or of the wrong shape for the config). Reads and hashes each
    /// file once (a few MB).
    pub fn load(dir: &Path, device: &Device) -> Result<Self, ModelError> {
        let config_path = dir.join(CONFIG_FILE);
        let config_bytes = read_file(&config_path)?;
        let config = parse_config(&config_path, &config_bytes)?;
        let vae_path = dir.join(VAE_FILE);
        let unet_path = dir.join(UNET_FILE);
        let vae_bytes = read_file(&vae_path)?;
        let unet_bytes = read_file(&unet_path)?;
        let vae_tensors = load_tensors(&vae_path, &vae_bytes, device)?;
        let unet_tensors = load_tensors(&unet_path, &unet_bytes, device)?;
        let vae = build_exactly(&vae_path, vae_tensors, device, |vb| {
            Vae::new(vb, config.vae.clone())
        })?;
        let unet = build_exactly(&unet_path, unet_tensors, device, |vb| {
            UNet::new(vb, config.unet.clone())
        })?;
        if config.unet.latent_channels != config.vae.latent_channels {
            return Err(ModelError::Mismatch {
                path: dir.join(CONFIG_FILE),
                message: "U-Net and VAE latent channels differ".into(),
            });
        }
        let files = vec![
            file_info(CONFIG_FILE, &config_bytes),
            file_info(VAE_FILE, &vae_bytes),
            file_info(UNET_FILE, &unet_bytes),
        ];
        Ok(Self {
            schedule: Schedule::cosine(config.timesteps),
            config,
            vae,
            unet,
            files,
            device: device.clone(),
        })
    }

    /// Builds from networks in memory (training and tests).
    pub fn from_parts(config: ModelConfig, vae: Vae, unet: UNet, device: &Device) -> Self {
        Self {
            schedule: Schedule::cosine(config.timesteps),
            config,
            vae,
            unet,
            files: Vec::new(),
            device: device.clone(),
        }
    }

    /// The device the weights live on.
    pub fn device(&self) -> &Device {
        &self.device
    }

    /// Scaled latents `latent_scale · E(x)` of model-resolution images.
    pub fn encode_scaled(&self, images: &[&RgbImage]) -> Result<Tensor, ModelError> {
        let (w, h) = (self.config.image_width, self.config.image_height);
        for (i, img) in images.iter().enumerate() {
            if img.width as usize != w || img.height as usize != h {
                return Err(ModelError::Input(format!(
                    "image {i} is {}×{}, the model takes {w}×{h}",
                    img.width, img.height
                )));
            }
        }
        let data: Vec<&[u8]> = images.iter().map(|i| i.data.as_slice()).collect();
        let x = rgb_batch_to_tensor(&data, w, h, &self.device)?;
        Ok((self.vae.encode(&x)? * self.config.latent_scale)?)
    }

    /// `D(E(x))` of model-resolution images: what the VAE alone keeps.
    pub fn reconstruct(&self, images: &[&RgbImage]) -> Result<Vec<RgbImage>, ModelError> {
        let z = self.encode_scaled(images)?;
        let x = self.vae.decode(&(z / self.config.latent_scale)?)?;
        Ok(tensor_to_rgb_batch(&x)?)
    }

    /// The true goals x_s put through the goal decoding of this config,
    /// from their encodings: `D(E(x_s))`, or `x_c + D(E(x_s)) − D(E(x_c))`
    /// for [`GoalDecode::Residual`], refined when the VAE has a refiner.
    /// The ceiling of any prediction this model decodes. Cost: one encode
    /// and one decode per target, two of each with the residual decoding.
    pub fn round_trip(
        &self,
        targets: &[&RgbImage],
        first_contact: &[&RgbImage],
    ) -> Result<Vec<RgbImage>, ModelError> {
        if targets.len() != first_contact.len() {
            return Err(ModelError::Input(format!(
                "{} targets for {} first-contact images",
                targets.len(),
                first_contact.len()
            )));
        }
        let b = targets.len();
        let both: Vec<&RgbImage> = targets.iter().chain(first_contact).copied().collect();
        let z = (self.encode_scaled(&both)? / self.config.latent_scale)?;
        self.decode_goal(&z.narrow(0, 0, b)?, &z.narrow(0, b, b)?, first_contact)
    }

    /// The goal images of unscaled goal latents `z` (`[B, C_z, h, w]`)
    /// under this config's decoding: `D(z)` ([`GoalDecode::Direct`]) or
    /// `x_c + D(z) − D(z_in)` ([`GoalDecode::Residual`], `z_in` the first
    /// contacts' latents), then through the VAE's refiner, if any, given
    /// the B first-contact images. Cost: one decode at batch B (2B for the
    /// residual decoding) and one refiner pass at batch B.
    pub fn decode_goal(
        &self,
        z: &Tensor,
        z_in: &Tensor,
        first_contact: &[&RgbImage],
    ) -> Result<Vec<RgbImage>, ModelError> {
        let b = first_contact.len();
        let decoded = match self.config.decode {
            GoalDecode::Direct => DecodedGoal {
                goal: self.vae.decode(z)?,
                input: None,
            },
            GoalDecode::Residual => {
                let both = self.vae.decode(&Tensor::cat(&[z, z_in], 0)?)?;
                DecodedGoal {
                    goal: both.narrow(0, 0, b)?,
                    input: Some(both.narrow(0, b, b)?),
                }
            }
        };
        self.finish_goal(decoded, first_contact)
    }

    /// `D(z_in)`, what the residual decoding subtracts, or `None` under
    /// the direct decoding. Cost: one decode at batch B, or nothing.
    fn decode_inputs(&self, z_in: &Tensor) -> Result<Option<Tensor>, ModelError> {
        Ok(match self.config.decode {
            GoalDecode::Direct => None,
            GoalDecode::Residual => Some(self.vae.decode(z_in)?),
        })
    }

    /// The goal images from decoded latents: `x_c + D(z) − D(z_in)` (or
    /// `D(z)`), refined. Cost: one refiner pass at batch B.
    fn finish_goal(
        &self,
        decoded: DecodedGoal,
        first_contact: &[&RgbImage],
    ) -> Result<Vec<RgbImage>, ModelError> {
        let (w, h) = (self.config.image_width, self.config.image_height);
        let data: Vec<&[u8]> = first_contact.iter().map(|i| i.data.as_slice()).collect();
        let x_c = rgb_batch_to_tensor(&data, w, h, &self.device)?;
        let goal = match decoded.input {
            None => decoded.goal,
            Some(input) => (&x_c + (decoded.goal - input)?)?,
        };
        Ok(tensor_to_rgb_batch(&self.vae.refine(&x_c, &goal)?)?)
    }

    /// Predicts the goals of a batch with `steps` DDIM steps. Cost: one VAE
    /// encode of 2B images, `steps` U-Net passes at batch Σ draws
    /// ([`GoalInput::samples`]), one decode at batch B (2B for the residual
    /// decoding) and the refiner's pass, if any ([`Self::decode_goal`]).
    /// Encoding and decoding use the compute pool. The U-Net's rows run
    /// on the lanes ([`crate::compute::join_in_lanes`], [`crate::compute::run_in_lanes`]): a batch of at most
    /// [`SERIAL_MAX_ROWS`] on one lane, while another decodes the first
    /// contacts for the residual decoding (the one part of the decode that
    /// does not wait for the sampler); a larger one split into one share
    /// per lane, each sampled on its own thread. Medians of the `networks`
    /// and `goal_grpc` benches are in docs/benchmarks.md.
    pub fn predict(
        &self,
        inputs: &[GoalInput],
        steps: usize,
    ) -> Result<Vec<GoalOutput>, ModelError> {
        crate::compute::run(|| self.predict_on_this_thread(inputs, steps))
    }

    /// [`Self::predict`] on the calling thread.
    fn predict_on_this_thread(
        &self,
        inputs: &[GoalInput],
        steps: usize,
    ) -> Result<Vec<GoalOutput>, ModelError> {
        if inputs.is_empty() {
            return Ok(Vec::new());
        }
        let b = inputs.len();
        for (i, g) in inputs.iter().enumerate() {
            g.check()
                .map_err(|e| ModelError::Input(format!("input {i}: {e}")))?;
        }
        let mut imgs: Vec<&RgbImage> = inputs.iter().map(|g| &g.first_contact).collect();
        imgs.extend(inputs.iter().map(|g| &g.contact_depth));
        let z = self.encode_scaled(&imgs)?;
        let z_in = z.narrow(0, 0, b)?;
        let z_cdp = z.narrow(0, b, b)?;
        let cond = self.condition(inputs)?;
        let ctx = self.unet.embedder.forward(&cond)?;
        let draws: Vec<usize> = inputs.iter().map(GoalInput::draws).collect();
        let n: usize = draws.iter().sum();
        let (z_in_rows, z_cdp_rows, ctx_rows) = if n == b {
            (z_in.clone(), z_cdp.clone(), ctx)
        } else {
            // Each input's conditions, repeated once per draw.
            let rows: Vec<u32> = draws
                .iter()
                .enumerate()
                .flat_map(|(i, &k)| std::iter::repeat_n(i as u32, k))
                .collect();
            let rows = Tensor::from_vec(rows, n, &self.device)?;
            (
                z_in.index_select(&rows, 0)?,
                z_cdp.index_select(&rows, 0)?,
                ctx.index_select(&rows, 0)?,
            )
        };
        let [c, h, w] = self.config.latent_shape();
        let mut noise = Vec::with_capacity(n * c * h * w);
        for (g, &k) in inputs.iter().zip(&draws) {
            let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(g.seed);
            for _ in 0..k {
                noise.extend(normal_vec(&mut rng, c * h * w));
            }
        }
        let z_t = Tensor::from_vec(noise, (n, c, h, w), &self.device)?;
        let rows = [z_t, z_in_rows, z_cdp_rows, ctx_rows];
        let lanes = crate::compute::lane_count().min(n);
        let z_in_unscaled = (&z_in / self.config.latent_scale)?;
        // `Some` when the first contacts are decoded already (the inner
        // `None` under the direct decoding, which needs no such decode).
        let (z0, decoded_inputs) = if n <= SERIAL_MAX_ROWS {
            // One lane samples; another, idle otherwise, decodes the first
            // contacts meanwhile.
            let (z0, inputs) = crate::compute::join_in_lanes(
                || self.sample(&rows, steps),
                || self.decode_inputs(&z_in_unscaled),
            );
            (z0?, Some(inputs?))
        } else if lanes < 2 {
            (self.sample(&rows, steps)?, None)
        } else {
            // Each lane samples its share of the rows on one thread.
            let shares = crate::compute::shares(n, lanes);
            let parts = crate::compute::run_in_lanes(shares, |(start, len)| {
                let [z_t, z_in, z_cdp, ctx] = rows.each_ref().map(|t| t.narrow(0, start, len));
                self.sample(&[z_t?, z_in?, z_cdp?, ctx?], steps)
            });
            let z0 = Tensor::cat(&parts.into_iter().collect::<Result<Vec<_>, _>>()?, 0)?;
            (z0, None)
        };
        let z0 = mean_of_draws(&z0, &draws)?;
        let z_s = self.config.target.to_goal(&z0, &z_in)?;
        let latent = (z_s / self.config.latent_scale)?;
        let images = match decoded_inputs {
            Some(input) => self.finish_goal(
                DecodedGoal {
                    goal: self.vae.decode(&latent)?,
                    input,
                },
                &imgs[..b],
            )?,
            None => self.decode_goal(&latent, &z_in_unscaled, &imgs[..b])?,
        };
        let flat = latent.flatten_from(1)?.to_vec2::<f32>()?;
        Ok(images
            .into_iter()
            .zip(flat)
            .map(|(image, latent)| GoalOutput { image, latent })
            .collect())
    }

    /// Deterministic DDIM from `[z_t, z_in, z_cdp, ctx]` (one row per draw)
    /// to ẑ0, in `steps` U-Net passes at the rows' batch.
    fn sample(&self, rows: &[Tensor; 4], steps: usize) -> Result<Tensor, ModelError> {
        let [z_t, z_in, z_cdp, ctx] = rows;
        let prepared = self.unet.prepare(z_in, z_cdp, ctx)?;
        Ok(self.schedule.sample(z_t, steps, |z, t| {
            let out = self.unet.forward_prepared(z, t, &prepared)?;
            match self.config.prediction {
                crate::ddim::Prediction::Epsilon => Ok(out),
                crate::ddim::Prediction::V => {
                    let ts: Vec<usize> = t.to_vec1::<f32>()?.iter().map(|&t| t as usize).collect();
                    self.schedule.eps_from_velocity(z, &out, &ts)
                }
            }
        })?)
    }

    /// The condition tensors of a batch.
    fn condition(&self, inputs: &[GoalInput]) -> Result<Condition, ModelError> {
        let b = inputs.len();
        let mass: Vec<f32> = inputs.iter().map(|g| g.mass_g).collect();
        let tex: Vec<u32> = inputs
            .iter()
            .map(|g| self.config.unet.texture_index(&g.texture))
            .collect();
        let cmd: Vec<Option<f32>> = inputs.iter().map(|g| g.command_mm).collect();
        let lever: Vec<Option<f32>> = inputs.iter().map(|g| g.lever_arm_mm).collect();
        Ok(Condition {
            mass_g: Tensor::from_vec(mass, b, &self.device)?,
            texture: Tensor::from_vec(tex, b, &self.device)?,
            command: Some(Condition::optional(&cmd, &self.device)?),
            lever_arm: Some(Condition::optional(&lever, &self.device)?),
        })
    }
}

/// Decoded goal latents, with the first contacts' decodings when the
/// goal is decoded as a residual.
struct DecodedGoal {
    goal: Tensor,
    input: Option<Tensor>,
}

/// The mean over each input's consecutive rows of `rows` (`draws[i]` rows
/// for input i). Cost: one pass over the rows when any input has several.
fn mean_of_draws(rows: &Tensor, draws: &[usize]) -> Result<Tensor, ModelError> {
    if draws.iter().all(|&k| k == 1) {
        return Ok(rows.clone());
    }
    let mut means = Vec::with_capacity(draws.len());
    let mut start = 0;
    for &k in draws {
        means.push(rows.narrow(0, start, k)?.mean_keepdim(0)?);
        start += k;
    }
    Ok(Tensor::cat(&means, 0)?)
}

/// The largest U-Net batch [`PhyLdm::predict`] samples on one lane, with
/// the first contacts decoded on another meanwhile; larger ones are split
/// over the lanes. A U-Net step at batch 1 / 2 / 4 took 4.6 / 8.9 / 16.7
/// ms on one thread and 5.8 / 10.1 / 16.7 ms with each op split over two
/// (2-core machine), and two lanes run side by side at the speed of one,
/// so from two rows on, lanes win.
pub const SERIAL_MAX_ROWS: usize = 1;

/// Writes a weights folder: the config and two safetensors files.
pub fn save_weights(
    dir: &Path,
    config: &ModelConfig,
    vae: &HashMap<String, Tensor>,
    unet: &HashMap<String, Tensor>,
) -> Result<(), ModelError> {
    std::fs::create_dir_all(dir).map_err(|source| ModelError::Missing {
        path: dir.to_path_buf(),
        source,
    })?;
    candle_core::safetensors::save(vae, dir.join(VAE_FILE))?;
    candle_core::safetensors::save(unet, dir.join(UNET_FILE))?;
    let json = serde_json::to_vec_pretty(config).map_err(|e| ModelError::Corrupt {
        path: dir.join(CONFIG_FILE),
        message: e.to_string(),
    })?;
    std::fs::write(dir.join(CONFIG_FILE), json).map_err(|source| ModelError::Missing {
        path: dir.join(CONFIG_FILE),
        source,
    })?;
    Ok(())
}
