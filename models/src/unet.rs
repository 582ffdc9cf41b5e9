//! The Phy-LDM denoiser: a U-Net on `[z_t, z_in, z_cdp]` with a timestep
//! embedding and cross-attention to the physics tokens `C = [e_M, e_T, e_u]`.

use candle_core::{DType, Device, Module, Result, Tensor};
use candle_nn::{Embedding, VarBuilder};
use serde::{Deserialize, Serialize};

use crate::conv::{Conv2d, ConvConfig};
use crate::nn::{
    group_norm_silu, linear, silu, timestep_embedding, Downsample, Linear, ResBlock,
    SpatialTransformer, Upsample,
};
use crate::norm::GroupNormAct;

/// Architecture of the U-Net and its condition embedders, saved beside the
/// weights.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct UNetConfig {
    /// Latent channels C_z (the U-Net sees `3·C_z` in, predicts `C_z`).
    pub latent_channels: usize,
    /// Feature channels per level.
    pub channels: Vec<usize>,
    /// Width of the condition tokens.
    pub context_dim: usize,
    /// Attention heads.
    pub heads: usize,
    /// Width of the sinusoidal timestep features.
    pub time_dim: usize,
    /// Texture vocabulary; index 0 is `<unk>`.
    pub textures: Vec<String>,
    /// Scale of the command token's input: u_c / command_scale_mm.
    pub command_scale_mm: f64,
    /// Whether the condition tokens, flattened, are also added to the
    /// timestep embedding through `cond_proj` (a global path into every
    /// residual block, as SDXL's vector conditioning), besides
    /// cross-attention. Absent in older configs: false.
    #[serde(default)]
    pub global_condition: bool,
    /// When set, the model also takes the lever arm of the object's centre
    /// of mass about the closing axis, as `r / lever_arm_scale_mm` through
    /// an MLP (or a learned "unknown" vector), on the global path only: it
    /// scales how hard the grasp must squeeze (the rotational slip
    /// condition), a whole-image property the global path carries, and
    /// keeping it out of cross-attention lets it be added to trained
    /// weights without changing their function. Absent in older configs
    /// (none). Requires `global_condition`.
    #[serde(default)]
    pub lever_arm_scale_mm: Option<f64>,
    /// Residual + transformer blocks after each level's first, in the down
    /// and in the up path (variables under [`DEPTH_VARS`]). Each adds the
    /// cost of one such block at its level, about 1/7 of a forward pass at
    /// 0. Absent in older configs: 0.
    #[serde(default)]
    pub extra_blocks: usize,
}

/// Variable prefix of the global condition path: the variables a U-Net
/// trained without it lacks.
pub const GLOBAL_CONDITION_VARS: &str = "cond_proj.";

/// Variable prefix of the lever-arm embedder: the variables a U-Net trained
/// without it lacks.
pub const LEVER_ARM_VARS: &str = "embedder.lever.";

/// The global path's weight, whose input widens by one token when the
/// lever arm is added to trained weights.
pub const GLOBAL_CONDITION_WEIGHT: &str = "cond_proj.weight";

/// Variable prefix of the blocks added by [`UNetConfig::extra_blocks`]: the
/// variables a shallower U-Net lacks.
pub const DEPTH_VARS: &str = "deep.";

/// Suffixes of the variables that end each residual and transformer block
/// (the second convolution, the output projection). Both blocks add their
/// output to their input, so a block whose ending variables are zero is the
/// identity: a new block starts there when it deepens trained weights.
pub const BLOCK_OUTPUTS: [&str; 4] = [
    "conv2.weight",
    "conv2.bias",
    "proj_out.weight",
    "proj_out.bias",
];

/// The label every texture outside the vocabulary maps to.
pub const UNKNOWN_TEXTURE: &str = "<unk>";

impl UNetConfig {
    /// A config for a vocabulary of training textures (`<unk>` is added in
    /// front).
    pub fn with_textures(textures: &[String]) -> Self {
        let mut vocab = vec![UNKNOWN_TEXTURE.to_string()];
        for t in textures {
            if !vocab.contains(t) {
                vocab.push(t.clone());
            }
        }
        Self {
            latent_channels: 8,
            channels: vec![32, 64],
            context_dim: 64,
            heads: 4,
            time_dim: 64,
            textures: vocab,
            command_scale_mm: 100.0,
            global_condition: true,
            lever_arm_scale_mm: Some(10.0),
            extra_blocks: 0,
        }
    }

    /// The vocabulary index of a texture label, 0 (`<unk>`) when unknown.
    /// O(vocabulary).
    pub fn texture_index(&self, label: &str) -> u32 {
        self.textures
            .iter()
            .position(|t| t == label)
            .map_or(0, |i| i as u32)
    }
}

/// The physics condition of one batch.
#[derive(Debug, Clone)]
pub struct Condition {
    /// `[B]` f32 object masses in grams.
    pub mass_g: Tensor,
    /// `[B]` u32 texture indices.
    pub texture: Tensor,
    /// `[B]` f32 gripper commands in mm, with `[B]` f32 presence flags
    /// (1 present, 0 absent: the learned "no command" token is used).
    pub command: Option<(Tensor, Tensor)>,
    /// `[B]` f32 lever arms in mm with `[B]` f32 presence flags, as
    /// `command`; ignored by a model without the lever-arm input, and
    /// `None` means absent for every sample.
    pub lever_arm: Option<(Tensor, Tensor)>,
}

impl Condition {
    /// Rows `start..start + len` of every field. Cost: views, no copies.
    pub fn narrow(&self, start: usize, len: usize) -> Result<Self> {
        let rows = |t: &Tensor| t.narrow(0, start, len);
        let pair = |p: &Option<(Tensor, Tensor)>| -> Result<Option<(Tensor, Tensor)>> {
            p.as_ref()
                .map(|(x, present)| Ok((rows(x)?, rows(present)?)))
                .transpose()
        };
        Ok(Self {
            mass_g: rows(&self.mass_g)?,
            texture: rows(&self.texture)?,
            command: pair(&self.command)?,
            lever_arm: pair(&self.lever_arm)?,
        })
    }

    /// `[B]` values and `[B]` presence flags of an optional scalar input
    /// (absent values read as 0 and flag 0). O(B).
    pub fn optional(values: &[Option<f32>], device: &Device) -> Result<(Tensor, Tensor)> {
        let b = values.len();
        let x: Vec<f32> = values.iter().map(|v| v.unwrap_or(0.0)).collect();
        let p: Vec<f32> = values
            .iter()
            .map(|v| f32::from(u8::from(v.is_some())))
            .collect();
        Ok((
            Tensor::from_vec(x, b, device)?,
            Tensor::from_vec(p, b, device)?,
        ))
    }
}

/// Turns (M, T, u_c) into context tokens: mass through log1p and a 2-layer
/// MLP, texture through an embedding table, the command through an MLP or a
/// learned absent token. Cost: negligible next to the U-Net.
#[derive(Debug, Clone)]
pub struct ConditionEmbedder {
    mass1: Linear,
    mass2: Linear,
    texture: Embedding,
    command: ScalarEmbedder,
    lever: Option<ScalarEmbedder>,
}

/// A scalar through `x / scale` and a 2-layer MLP, or a learned vector
/// where the scalar is absent. Its variables are `names` = [first layer,
/// second layer, absent vector] under the builder it is given.
#[derive(Debug, Clone)]
struct ScalarEmbedder {
    l1: Linear,
    l2: Linear,
    absent: Tensor,
    scale: f64,
}

impl ScalarEmbedder {
    fn new(vb: VarBuilder, d: usize, scale: f64, names: [&str; 3]) -> Result<Self> {
        Ok(Self {
            l1: linear(1, d, vb.pp(names[0]))?,
            l2: linear(d, d, vb.pp(names[1]))?,
            absent: vb.get_with_hints(
                (1, d),
                names[2],
                candle_nn::Init::Randn {
                    mean: 0.0,
                    stdev: 1.0,
                },
            )?,
            scale,
        })
    }

    /// `[B, d]`.
    fn forward(&self, b: usize, value: Option<&(Tensor, Tensor)>) -> Result<Tensor> {
        let absent = self.absent.broadcast_as((b, self.absent.dim(1)?))?;
        match value {
            Some((x, present)) => {
                let x = (x.to_dtype(DType::F32)? / self.scale)?.unsqueeze(1)?;
                let e = self.l2.forward(&silu(&self.l1.forward(&x)?)?)?;
                let p = present.to_dtype(DType::F32)?.unsqueeze(1)?;
                e.broadcast_mul(&p)? + absent.broadcast_mul(&(1.0 - p)?)?
            }
            None => absent.contiguous(),
        }
    }
}

impl ConditionEmbedder {
    /// Tokens the U-Net attends to: mass, texture, command.
    pub const ATTENTION_TOKENS: usize = 3;

    /// Tokens per sample: the attention tokens, then the lever arm when the
    /// model takes it.
    pub fn tokens(&self) -> usize {
        Self::ATTENTION_TOKENS + usize::from(self.lever.is_some())
    }

    /// Variables under `vb`.
    pub fn new(vb: VarBuilder, cfg: &UNetConfig) -> Result<Self> {
        let d = cfg.context_dim;
        let texture = vb.pp("texture").get_with_hints(
            (cfg.textures.len(), d),
            "weight",
            candle_nn::Init::Randn {
                mean: 0.0,
                stdev: 1.0,
            },
        )?;
        Ok(Self {
            mass1: linear(1, d, vb.pp("mass1"))?,
            mass2: linear(d, d, vb.pp("mass2"))?,
            texture: Embedding::new(texture, d),
            command: ScalarEmbedder::new(
                vb.clone(),
                d,
                cfg.command_scale_mm,
                ["cmd1", "cmd2", "no_command"],
            )?,
            lever: cfg
                .lever_arm_scale_mm
                .map(|scale| ScalarEmbedder::new(vb.pp("lever"), d, scale, ["l1", "l2", "absent"]))
                .transpose()?,
        })
    }

    /// `[B, tokens(), context_dim]` tokens.
    pub fn forward(&self, c: &Condition) -> Result<Tensor> {
        let b = c.mass_g.dim(0)?;
        let m = (c.mass_g.to_dtype(DType::F32)? + 1.0)?
            .log()?
            .unsqueeze(1)?;
        let e_m = self.mass2.forward(&silu(&self.mass1.forward(&m)?)?)?;
        let e_t = self.texture.forward(&c.texture)?;
        let e_u = self.command.forward(b, c.command.as_ref())?;
        match &self.lever {
            Some(lever) => {
                let e_r = lever.forward(b, c.lever_arm.as_ref())?;
                Tensor::stack(&[e_m, e_t, e_u, e_r], 1)
            }
            None => Tensor::stack(&[e_m, e_t, e_u], 1),
        }
    }
}

const SAME: ConvConfig = ConvConfig {
    stride: 1,
    padding: 1,
};

/// The `config.extra_blocks` blocks that follow a level's first, on
/// `channels` features, under `deep.{level}.{k}`.
fn extra_blocks(
    vb: &VarBuilder,
    level: &str,
    config: &UNetConfig,
    channels: usize,
) -> Result<Vec<(ResBlock, SpatialTransformer)>> {
    let temb = 4 * config.time_dim;
    (0..config.extra_blocks)
        .map(|k| {
            let vbk = vb
                .pp(DEPTH_VARS.trim_end_matches('.'))
                .pp(level)
                .pp(k.to_string());
            Ok((
                ResBlock::new(vbk.pp("res"), channels, channels, Some(temb))?,
                SpatialTransformer::new(
                    vbk.pp("attn"),
                    channels,
                    config.context_dim,
                    config.heads,
                )?,
            ))
        })
        .collect()
}

/// ε_θ(z_t, t, z_in, z_cdp, C) (or v_θ, per the model's prediction).
#[derive(Debug, Clone)]
pub struct UNet {
    time1: Linear,
    time2: Linear,
    conv_in: Conv2d,
    down_blocks: Vec<Vec<(ResBlock, SpatialTransformer)>>,
    downs: Vec<Downsample>,
    cond_proj: Option<Linear>,
    mid1: ResBlock,
    mid_attn: SpatialTransformer,
    mid2: ResBlock,
    up_blocks: Vec<Vec<(ResBlock, SpatialTransformer)>>,
    ups: Vec<Upsample>,
    norm_out: GroupNormAct,
    conv_out: Conv2d,
    /// The condition embedder (trained with the U-Net).
    pub embedder: ConditionEmbedder,
    /// The architecture.
    pub config: UNetConfig,
}

impl UNet {
    /// Variables under `vb` (`embedder.*` for the condition embedder).
    pub fn new(vb: VarBuilder, config: UNetConfig) -> Result<Self> {
        let ch = config.channels.clone();
        let Some(&first) = ch.first() else {
            candle_core::bail!("U-Net config has no levels");
        };
        let temb = 4 * config.time_dim;
        let ctx = config.context_dim;
        let heads = config.heads;
        let conv_in = Conv2d::new(
            vb.pp("conv_in"),
            3 * config.latent_channels,
            first,
            3,
            SAME,
            true,
        )?;
        let mut down_blocks = Vec::new();
        let mut downs = Vec::new();
        let mut skips = Vec::new();
        let mut c = first;
        for (i, &co) in ch.iter().enumerate() {
            let vbl = vb.pp(format!("down{i}"));
            let mut blocks = vec![(
                ResBlock::new(vbl.pp("res"), c, co, Some(temb))?,
                SpatialTransformer::new(vbl.pp("attn"), co, ctx, heads)?,
            )];
            c = co;
            blocks.extend(extra_blocks(&vb, &format!("down{i}"), &config, c)?);
            down_blocks.push(blocks);
            skips.push(c);
            if i + 1 < ch.len() {
                downs.push(Downsample::new(vbl.pp("down"), c)?);
            }
        }
        let mid1 = ResBlock::new(vb.pp("mid1"), c, c, Some(temb))?;
        let mid_attn = SpatialTransformer::new(vb.pp("mid_attn"), c, ctx, heads)?;
        let mid2 = ResBlock::new(vb.pp("mid2"), c, c, Some(temb))?;
        let mut up_blocks = Vec::new();
        let mut ups = Vec::new();
        for (i, &co) in ch.iter().rev().enumerate() {
            let vbl = vb.pp(format!("up{i}"));
            let skip = skips.pop().unwrap_or(co);
            let mut blocks = vec![(
                ResBlock::new(vbl.pp("res"), c + skip, co, Some(temb))?,
                SpatialTransformer::new(vbl.pp("attn"), co, ctx, heads)?,
            )];
            c = co;
            blocks.extend(extra_blocks(&vb, &format!("up{i}"), &config, c)?);
            up_blocks.push(blocks);
            if i + 1 < ch.len() {
                ups.push(Upsample::new(vbl.pp("up"), c)?);
            }
        }
        if config.lever_arm_scale_mm.is_some() && !config.global_condition {
            candle_core::bail!("the lever-arm input needs the global condition path");
        }
        for (name, scale) in [
            ("command_scale_mm", Some(config.command_scale_mm)),
            ("lever_arm_scale_mm", config.lever_arm_scale_mm),
        ] {
            if let Some(s) = scale.filter(|s| !(s.is_finite() && *s > 0.0)) {
                candle_core::bail!("{name} must be finite and positive, got {s}");
            }
        }
        let embedder = ConditionEmbedder::new(vb.pp("embedder"), &config)?;
        // Zero-initialised, so adding the path to trained weights starts
        // from the same function.
        let cond_proj = if config.global_condition {
            let vbc = vb.pp(GLOBAL_CONDITION_VARS.trim_end_matches('.'));
            let n_tokens = embedder.tokens();
            Some(Linear::new(
                vbc.get_with_hints(
                    (temb, n_tokens * ctx),
                    "weight",
                    candle_nn::Init::Const(0.0),
                )?,
                Some(vbc.get_with_hints(temb, "bias", candle_nn::Init::Const(0.0))?),
            ))
        } else {
            None
        };
        Ok(Self {
            time1: linear(config.time_dim, temb, vb.pp("time1"))?,
            cond_proj,
            time2: linear(temb, temb, vb.pp("time2"))?,
            conv_in,
            down_blocks,
            downs,
            mid1,
            mid_attn,
            mid2,
            up_blocks,
            ups,
            norm_out: group_norm_silu(c, vb.pp("norm_out"))?,
            conv_out: Conv2d::new(vb.pp("conv_out"), c, config.latent_channels, 3, SAME, true)?,
            embedder,
            config,
        })
    }

    /// Predicts ε. `z_t`, `z_in`, `z_cdp`: `[B, C_z, h, w]`; `t`: `[B]`
    /// timesteps (any float values, one per sample); `ctx`: the tokens from
    /// [`ConditionEmbedder::forward`].
    pub fn forward(
        &self,
        z_t: &Tensor,
        t: &Tensor,
        z_in: &Tensor,
        z_cdp: &Tensor,
        ctx: &Tensor,
    ) -> Result<Tensor> {
        let x = Tensor::cat(&[z_t, z_in, z_cdp], 1)?;
        let h = self.conv_in.forward(&x)?;
        let global = self.global_term(ctx)?;
        let ctx = self.attention_tokens(ctx)?;
        self.body(h, t, global.as_ref(), |attn| attn.context_keys_values(&ctx))
    }

    /// Computes once what [`Self::forward`] computes from the conditions
    /// alone, for [`Self::forward_prepared`] to reuse at every DDIM step of
    /// a batch: the share of `[z_in, z_cdp]` in the input convolution, the
    /// global path's term and every cross-attention's keys and values.
    /// Cost: about the input convolution plus two small matmuls per
    /// transformer; it saves those at each later step.
    pub fn prepare(
        &self,
        z_in: &Tensor,
        z_cdp: &Tensor,
        ctx: &Tensor,
    ) -> Result<PreparedCondition> {
        let c_z = self.config.latent_channels;
        let weight = self.conv_in.weight();
        let cond_weight = weight.narrow(1, c_z, 2 * c_z)?.contiguous()?;
        let mut conv_in_cond =
            crate::conv::conv2d(&Tensor::cat(&[z_in, z_cdp], 1)?, &cond_weight, SAME)?;
        if let Some(b) = self.conv_in.bias() {
            conv_in_cond = crate::conv::add_channel_bias(&conv_in_cond, b)?;
        }
        let attention_ctx = self.attention_tokens(ctx)?;
        Ok(PreparedCondition {
            z_t_weight: weight.narrow(1, 0, c_z)?.contiguous()?,
            conv_in_cond,
            global: self.global_term(ctx)?,
            cross_kv: self
                .transformers()
                .map(|attn| attn.context_keys_values(&attention_ctx))
                .collect::<Result<_>>()?,
        })
    }

    /// [`Self::forward`] on conditions from [`Self::prepare`]: the same
    /// prediction (to rounding), at the cost of what depends on `z_t` and
    /// `t` only.
    pub fn forward_prepared(
        &self,
        z_t: &Tensor,
        t: &Tensor,
        prepared: &PreparedCondition,
    ) -> Result<Tensor> {
        let h = (crate::conv::conv2d(z_t, &prepared.z_t_weight, SAME)? + &prepared.conv_in_cond)?;
        let mut kv = prepared.cross_kv.iter();
        self.body(h, t, prepared.global.as_ref(), |_| {
            kv.next().cloned().ok_or_else(|| {
                candle_core::Error::Msg("prepared condition has too few transformers".into())
            })
        })
    }

    /// The global path's addition to the timestep embedding, `[B, 4·time_dim]`.
    fn global_term(&self, ctx: &Tensor) -> Result<Option<Tensor>> {
        self.cond_proj
            .as_ref()
            .map(|proj| proj.forward(&ctx.flatten_from(1)?))
            .transpose()
    }

    /// The tokens cross-attention sees (the lever arm rides the global
    /// path only).
    fn attention_tokens(&self, ctx: &Tensor) -> Result<Tensor> {
        if ctx.dim(1)? > ConditionEmbedder::ATTENTION_TOKENS {
            ctx.narrow(1, 0, ConditionEmbedder::ATTENTION_TOKENS)?
                .contiguous()
        } else {
            Ok(ctx.clone())
        }
    }

    /// Every spatial transformer, in the order [`Self::body`] runs them.
    fn transformers(&self) -> impl Iterator<Item = &SpatialTransformer> {
        let down = self.down_blocks.iter().flatten().map(|(_, a)| a);
        let up = self.up_blocks.iter().flatten().map(|(_, a)| a);
        down.chain(std::iter::once(&self.mid_attn)).chain(up)
    }

    /// Everything after the input convolution `h`; `kv_of` gives each
    /// transformer's context keys and values, in [`Self::transformers`]'
    /// order.
    fn body(
        &self,
        mut h: Tensor,
        t: &Tensor,
        global: Option<&Tensor>,
        mut kv_of: impl FnMut(&SpatialTransformer) -> Result<(Tensor, Tensor)>,
    ) -> Result<Tensor> {
        let temb = timestep_embedding(t, self.config.time_dim, h.device())?;
        let mut temb = self.time2.forward(&silu(&self.time1.forward(&temb)?)?)?;
        if let Some(g) = global {
            temb = (temb + g)?;
        }
        // Every residual block applies SiLU to the same embedding.
        let temb = &silu(&temb)?;
        let mut block = |h: &Tensor, res: &ResBlock, attn: &SpatialTransformer| -> Result<Tensor> {
            let h = res.forward_activated(h, Some(temb))?;
            let (k, v) = kv_of(attn)?;
            attn.forward_kv(&h, &k, &v)
        };
        let mut skips = Vec::new();
        for (i, blocks) in self.down_blocks.iter().enumerate() {
            for (res, attn) in blocks {
                h = block(&h, res, attn)?;
            }
            skips.push(h.clone());
            if let Some(d) = self.downs.get(i) {
                h = d.forward(&h)?;
            }
        }
        h = block(&h, &self.mid1, &self.mid_attn)?;
        h = self.mid2.forward_activated(&h, Some(temb))?;
        for (i, blocks) in self.up_blocks.iter().enumerate() {
            let Some(skip) = skips.pop() else {
                candle_core::bail!("U-Net skip stack underflow");
            };
            h = Tensor::cat(&[&h, &skip], 1)?;
            for (res, attn) in blocks {
                h = block(&h, res, attn)?;
            }
            if let (Some(u), Some(next)) = (self.ups.get(i), skips.last()) {
                let (_, _, hh, ww) = next.dims4()?;
                h = u.forward_to(&h, hh, ww)?;
            }
        }
        self.conv_out.forward(&self.norm_out.forward(&h)?)
    }
}

/// A batch's conditions as the U-Net uses them at every DDIM step, from
/// [`UNet::prepare`]. Holds about one feature map of the input
/// convolution's width and two `[B, tokens, C]` tensors per transformer.
#[derive(Debug, Clone)]
pub struct PreparedCondition {
    z_t_weight: Tensor,
    conv_in_cond: Tensor,
    global: Option<Tensor>,
    cross_kv: Vec<(Tensor, Tensor)>,
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_nn::VarMap;

    /// The prepared path must predict what the plain forward does: it only
    /// reorders linear work (the input convolution split by channels, the
    /// context projected once), so the two agree to float rounding. Every
    /// variable is redrawn at random first, so the zero-initialised global
    /// path and block endings take part too.
    #[test]
    fn prepared_conditions_predict_what_forward_does() -> Result<()> {
        let dev = Device::Cpu;
        let map = VarMap::new();
        let cfg = UNetConfig {
            latent_channels: 4,
            channels: vec![16, 32],
            context_dim: 16,
            heads: 2,
            time_dim: 16,
            extra_blocks: 1,
            ..UNetConfig::with_textures(&["PLA".to_string()])
        };
        let unet = UNet::new(VarBuilder::from_varmap(&map, DType::F32, &dev), cfg)?;
        for var in map.all_vars() {
            var.set(&Tensor::randn(0f32, 0.3, var.shape(), &dev)?)?;
        }
        let b = 3;
        let z = || Tensor::randn(0f32, 1.0, (b, 4, 8, 14), &dev);
        let (z_in, z_cdp) = (z()?, z()?);
        let cond = Condition {
            mass_g: Tensor::new(&[20f32, 150.0, 400.0], &dev)?,
            texture: Tensor::new(&[0u32, 1, 1], &dev)?,
            command: Some(Condition::optional(&[None, Some(40.0), Some(12.0)], &dev)?),
            lever_arm: Some(Condition::optional(&[Some(3.0), None, Some(9.0)], &dev)?),
        };
        let ctx = unet.embedder.forward(&cond)?;
        let prepared = unet.prepare(&z_in, &z_cdp, &ctx)?;
        for t in [[5f32, 400.0, 990.0], [999.0, 999.0, 999.0]] {
            let z_t = z()?;
            let t = Tensor::new(&t, &dev)?;
            let plain = unet.forward(&z_t, &t, &z_in, &z_cdp, &ctx)?;
            let fast = unet.forward_prepared(&z_t, &t, &prepared)?;
            let scale = plain.abs()?.max_all()?.to_scalar::<f32>()?;
            let diff = (&fast - &plain)?.abs()?.max_all()?.to_scalar::<f32>()?;
            assert!(scale > 0.1, "the prediction is degenerate: max |ε| {scale}");
            assert!(
                diff <= 1e-5 * scale,
                "prepared and plain forward differ by {diff} (max |ε| {scale})"
            );
        }
        Ok(())
    }
}
