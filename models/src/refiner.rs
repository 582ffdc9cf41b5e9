//! The goal refiner: a small residual network at image resolution that
//! corrects a decoded goal given the first-contact frame it grew from.
//!
//! The decoder sees only the latent (8 × 14 × 8 values for a 3 × 56 × 32
//! image), and the residual decoding `x_c + D(ẑ_s) − D(z_in)` carries x_c's
//! own detail over unchanged. Where the imprint grows, the rims it should
//! sharpen lie where x_c's rims were; the decoder cannot see them, the
//! refiner can: it takes `[x_c, x̂_s]` and adds a correction,
//! `x̂_s + R([x_c, x̂_s])`. Its output projection starts at zero
//! ([`crate::unet::BLOCK_OUTPUTS`] holds its name), so a refiner added to
//! trained weights starts as the identity.

use candle_core::{Module, Result, Tensor};
use candle_nn::VarBuilder;
use serde::{Deserialize, Serialize};

use crate::conv::{Conv2d, ConvConfig};
use crate::nn::{group_norm_silu, ResBlock};
use crate::norm::GroupNormAct;

/// Architecture of the refiner, saved in the VAE's config.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub struct RefinerConfig {
    /// Feature channels (one width throughout).
    pub channels: usize,
    /// Residual blocks at image resolution. The receptive field is
    /// `2·(2·blocks + 2) + 1` pixels across.
    pub blocks: usize,
}

const SAME: ConvConfig = ConvConfig {
    stride: 1,
    padding: 1,
};

/// R: `[x_c, x̂_s]` (each `[B, C, H, W]` in [−1, 1]) → `x̂_s + correction`.
/// Cost per image: `2·blocks + 2` 3×3 convolutions at image resolution,
/// `channels` wide.
#[derive(Debug, Clone)]
pub struct GoalRefiner {
    conv_in: Conv2d,
    blocks: Vec<ResBlock>,
    norm_out: GroupNormAct,
    proj_out: Conv2d,
}

impl GoalRefiner {
    /// Variables under `vb` for images of `image_channels` channels.
    pub fn new(vb: VarBuilder, image_channels: usize, cfg: RefinerConfig) -> Result<Self> {
        if cfg.channels == 0 {
            candle_core::bail!("refiner config has no channels");
        }
        let c = cfg.channels;
        Ok(Self {
            conv_in: Conv2d::new(vb.pp("conv_in"), 2 * image_channels, c, 3, SAME, true)?,
            blocks: (0..cfg.blocks)
                .map(|k| ResBlock::new(vb.pp(format!("block{k}")), c, c, None))
                .collect::<Result<_>>()?,
            norm_out: group_norm_silu(c, vb.pp("norm_out"))?,
            proj_out: Conv2d::new(vb.pp("proj_out"), c, image_channels, 3, SAME, true)?,
        })
    }

    /// The refined goal `goal + R([first_contact, goal])`.
    pub fn forward(&self, first_contact: &Tensor, goal: &Tensor) -> Result<Tensor> {
        let mut h = self
            .conv_in
            .forward(&Tensor::cat(&[first_contact, goal], 1)?)?;
        for b in &self.blocks {
            h = b.forward(&h, None)?;
        }
        goal + self.proj_out.forward(&self.norm_out.forward(&h)?)?
    }
}
