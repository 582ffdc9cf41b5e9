//! The tactile VAE (AutoencoderKL style): `z = E(x)`, `x̂ = D(z)`.
//!
//! Each level is one residual block and a stride-2 convolution; the latent is
//! the mean and log-variance of a diagonal Gaussian. With the default config
//! a 3×56×32 image (H×W) becomes an 8×14×8 latent (downsampling 4). The
//! decoder may hold more residual blocks per level
//! ([`VaeConfig::decoder_extra_blocks`]): the encoder, and so every latent,
//! stays as it was when a trained decoder is deepened. An optional goal
//! refiner ([`VaeConfig::refiner`], [`crate::refiner`]) corrects decoded
//! goals given their first-contact frame; it lives in the VAE's file
//! because it is part of how a latent becomes a goal image.

use candle_core::{Module, Result, Tensor};
use candle_nn::VarBuilder;
use serde::{Deserialize, Serialize};

use crate::conv::{Conv2d, ConvConfig};
use crate::nn::{group_norm_silu, Downsample, ResBlock, Upsample};
use crate::norm::GroupNormAct;
use crate::refiner::{GoalRefiner, RefinerConfig};

/// Architecture of the VAE, saved beside its weights.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct VaeConfig {
    /// Image channels (3: RGB).
    pub in_channels: usize,
    /// Latent channels C_z.
    pub latent_channels: usize,
    /// Feature channels per level; the image is downsampled by
    /// `2^(levels − 1)`.
    pub channels: Vec<usize>,
    /// Residual blocks after each decoder level's first, under
    /// [`DECODER_DEPTH_VARS`]. Each costs that level's block again at
    /// inference (two 3×3 convolutions at the level's resolution).
    #[serde(default)]
    pub decoder_extra_blocks: usize,
    /// The goal refiner under [`REFINER_VARS`], when there is one. Costs
    /// its convolutions at image resolution per goal (see
    /// [`GoalRefiner`]); [`Vae::refine`] is the identity without it.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub refiner: Option<RefinerConfig>,
}

/// Variable prefix (from the VAE's root) of the goal refiner: the
/// variables a VAE without one lacks. Its output projection is one of
/// [`crate::unet::BLOCK_OUTPUTS`], so a new refiner starts as the identity
/// the same way a new block does.
pub const REFINER_VARS: &str = "refiner.";

/// Variable prefix (from the VAE's root) of the decoder blocks added by
/// [`VaeConfig::decoder_extra_blocks`]: the variables a shallower decoder
/// lacks. Like the U-Net's ([`crate::unet::BLOCK_OUTPUTS`]), a block whose
/// second convolution is zero is the identity, which is where a new one
/// starts when it deepens a trained decoder.
pub const DECODER_DEPTH_VARS: &str = "decoder.deep.";

impl Default for VaeConfig {
    fn default() -> Self {
        Self {
            in_channels: 3,
            latent_channels: 8,
            channels: vec![32, 64, 64],
            decoder_extra_blocks: 0,
            refiner: None,
        }
    }
}

impl VaeConfig {
    /// The spatial downsampling factor.
    pub fn downsampling(&self) -> usize {
        1 << self.channels.len().saturating_sub(1)
    }
}

const SAME: ConvConfig = ConvConfig {
    stride: 1,
    padding: 1,
};

/// E: image `[B, 3, H, W]` in [-1, 1] → Gaussian moments.
#[derive(Debug, Clone)]
pub struct Encoder {
    conv_in: Conv2d,
    blocks: Vec<ResBlock>,
    downs: Vec<Downsample>,
    mid: ResBlock,
    norm_out: GroupNormAct,
    conv_out: Conv2d,
}

impl Encoder {
    /// Variables under `vb`.
    pub fn new(vb: VarBuilder, cfg: &VaeConfig) -> Result<Self> {
        let ch = &cfg.channels;
        let Some(&first) = ch.first() else {
            candle_core::bail!("VAE config has no levels");
        };
        let conv_in = Conv2d::new(vb.pp("conv_in"), cfg.in_channels, first, 3, SAME, true)?;
        let mut blocks = Vec::new();
        let mut downs = Vec::new();
        let mut c = first;
        for (i, &co) in ch.iter().enumerate() {
            blocks.push(ResBlock::new(vb.pp(format!("block{i}")), c, co, None)?);
            c = co;
            if i + 1 < ch.len() {
                downs.push(Downsample::new(vb.pp(format!("down{i}")), c)?);
            }
        }
        Ok(Self {
            conv_in,
            blocks,
            downs,
            mid: ResBlock::new(vb.pp("mid"), c, c, None)?,
            norm_out: group_norm_silu(c, vb.pp("norm_out"))?,
            conv_out: Conv2d::new(vb.pp("conv_out"), c, 2 * cfg.latent_channels, 3, SAME, true)?,
        })
    }

    /// `(mean, logvar)`, each `[B, C_z, H/f, W/f]`; logvar clamped to
    /// [-30, 20] as in AutoencoderKL.
    pub fn forward(&self, x: &Tensor) -> Result<(Tensor, Tensor)> {
        let mut h = self.conv_in.forward(x)?;
        for (i, b) in self.blocks.iter().enumerate() {
            h = b.forward(&h, None)?;
            if let Some(d) = self.downs.get(i) {
                h = d.forward(&h)?;
            }
        }
        let h = self.mid.forward(&h, None)?;
        let h = self.conv_out.forward(&self.norm_out.forward(&h)?)?;
        let c = h.dim(1)? / 2;
        let mean = h.narrow(1, 0, c)?;
        let logvar = h.narrow(1, c, c)?.clamp(-30.0, 20.0)?;
        Ok((mean, logvar))
    }
}

/// D: latent `[B, C_z, h, w]` → image `[B, 3, h·f, w·f]` in about [-1, 1].
#[derive(Debug, Clone)]
pub struct Decoder {
    conv_in: Conv2d,
    mid: ResBlock,
    /// Per level: its first block, then the extra ones.
    blocks: Vec<Vec<ResBlock>>,
    ups: Vec<Upsample>,
    norm_out: GroupNormAct,
    conv_out: Conv2d,
}

impl Decoder {
    /// Variables under `vb`.
    pub fn new(vb: VarBuilder, cfg: &VaeConfig) -> Result<Self> {
        let ch: Vec<usize> = cfg.channels.iter().rev().copied().collect();
        let Some(&first) = ch.first() else {
            candle_core::bail!("VAE config has no levels");
        };
        let conv_in = Conv2d::new(vb.pp("conv_in"), cfg.latent_channels, first, 3, SAME, true)?;
        let mid = ResBlock::new(vb.pp("mid"), first, first, None)?;
        let mut blocks = Vec::new();
        let mut ups = Vec::new();
        let mut c = first;
        let deep = vb.pp(DECODER_DEPTH_VARS
            .trim_start_matches("decoder.")
            .trim_end_matches('.'));
        for (i, &co) in ch.iter().enumerate() {
            let mut level = vec![ResBlock::new(vb.pp(format!("block{i}")), c, co, None)?];
            c = co;
            for k in 0..cfg.decoder_extra_blocks {
                level.push(ResBlock::new(
                    deep.pp(i.to_string()).pp(k.to_string()),
                    c,
                    c,
                    None,
                )?);
            }
            blocks.push(level);
            if i + 1 < ch.len() {
                ups.push(Upsample::new(vb.pp(format!("up{i}")), c)?);
            }
        }
        Ok(Self {
            conv_in,
            mid,
            blocks,
            ups,
            norm_out: group_norm_silu(c, vb.pp("norm_out"))?,
            conv_out: Conv2d::new(vb.pp("conv_out"), c, cfg.in_channels, 3, SAME, true)?,
        })
    }

    /// Decodes to an image.
    pub fn forward(&self, z: &Tensor) -> Result<Tensor> {
        let h = self.conv_in.forward(z)?;
        let mut h = self.mid.forward(&h, None)?;
        for (i, level) in self.blocks.iter().enumerate() {
            for b in level {
                h = b.forward(&h, None)?;
            }
            if let Some(u) = self.ups.get(i) {
                let (_, _, hh, ww) = h.dims4()?;
                h = u.forward_to(&h, 2 * hh, 2 * ww)?;
            }
        }
        self.conv_out.forward(&self.norm_out.forward(&h)?)
    }
}

/// Encoder and decoder together.
#[derive(Debug, Clone)]
pub struct Vae {
    /// E.
    pub encoder: Encoder,
    /// D.
    pub decoder: Decoder,
    /// R, when the config has one.
    pub refiner: Option<GoalRefiner>,
    /// The architecture.
    pub config: VaeConfig,
}

/// One training forward pass: reconstruction and the per-sample KL term.
#[derive(Debug)]
pub struct VaeOutput {
    /// x̂ from a sampled z.
    pub reconstruction: Tensor,
    /// Mean over batch of Σ KL(q(z|x) ‖ N(0, I)) / (number of latent values).
    pub kl: Tensor,
}

impl Vae {
    /// Variables `encoder.*`, `decoder.*` and, with a refiner,
    /// `refiner.*` under `vb`.
    pub fn new(vb: VarBuilder, config: VaeConfig) -> Result<Self> {
        let refiner = config
            .refiner
            .map(|r| {
                GoalRefiner::new(
                    vb.pp(REFINER_VARS.trim_end_matches('.')),
                    config.in_channels,
                    r,
                )
            })
            .transpose()?;
        Ok(Self {
            encoder: Encoder::new(vb.pp("encoder"), &config)?,
            decoder: Decoder::new(vb.pp("decoder"), &config)?,
            refiner,
            config,
        })
    }

    /// A decoded goal refined given its first-contact frame (both
    /// `[B, C, H, W]` in [−1, 1]); the goal itself when there is no
    /// refiner.
    pub fn refine(&self, first_contact: &Tensor, goal: &Tensor) -> Result<Tensor> {
        match &self.refiner {
            Some(r) => r.forward(first_contact, goal),
            None => Ok(goal.clone()),
        }
    }

    /// The latent mean: the deterministic code used for conditions, goals
    /// and servo errors.
    pub fn encode(&self, x: &Tensor) -> Result<Tensor> {
        Ok(self.encoder.forward(x)?.0)
    }

    /// Decodes a latent.
    pub fn decode(&self, z: &Tensor) -> Result<Tensor> {
        self.decoder.forward(z)
    }

    /// Encode, sample z with the reparameterisation trick (noise `eps` of
    /// the latent's shape, from the caller so runs are reproducible), decode.
    pub fn forward_train(&self, x: &Tensor, eps: &Tensor) -> Result<VaeOutput> {
        self.train_pass(x, eps, false)
    }

    /// [`Self::forward_train`] with the encoder's output detached, so only
    /// the decoder receives gradients (its KL term is then a constant).
    pub fn forward_train_decoder(&self, x: &Tensor, eps: &Tensor) -> Result<VaeOutput> {
        self.train_pass(x, eps, true)
    }

    fn train_pass(&self, x: &Tensor, eps: &Tensor, freeze_encoder: bool) -> Result<VaeOutput> {
        let (mut mean, mut logvar) = self.encoder.forward(x)?;
        if freeze_encoder {
            (mean, logvar) = (mean.detach(), logvar.detach());
        }
        let std = (&logvar * 0.5)?.exp()?;
        let z = (&mean + std.mul(eps)?)?;
        let reconstruction = self.decoder.forward(&z)?;
        // KL(N(μ, σ²) ‖ N(0, 1)) = ½(μ² + σ² − 1 − log σ²) per value.
        let kl = (((mean.sqr()? + logvar.exp()?)? - 1.0)? - &logvar)?;
        let kl = (kl.mean_all()? * 0.5)?;
        Ok(VaeOutput { reconstruction, kl })
    }
}
