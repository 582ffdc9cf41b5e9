//! Building blocks shared by the VAE and the U-Net: residual blocks,
//! attention with a backward through every op, resampling, time embedding.
//!
//! Every block is built only from ops that record a backward in candle
//! (the fused GELU and softmax of [`crate::act`], the fused attention of
//! [`crate::attention`], the fused group and layer norms of
//! [`crate::norm`], the GEMM convolution of [`crate::conv`]):
//! candle's fused `softmax_last_dim` and fast layer norm silently drop
//! gradients.

use candle_core::{DType, Device, Module, Result, Tensor};
use candle_nn::{Init, VarBuilder};

use crate::conv::{Conv2d, ConvConfig};
use crate::norm::GroupNormAct;

/// Groups of every group norm: 8 divides every channel count used (16–256)
/// and keeps at least two channels per group.
pub const NORM_GROUPS: usize = 8;

/// Group norm `[B, C, …]` with learned scale (init 1) and shift (init 0),
/// fused ([`crate::norm`]).
pub fn group_norm(channels: usize, vb: VarBuilder) -> Result<GroupNormAct> {
    GroupNormAct::new(vb, channels, NORM_GROUPS.min(channels), 1e-6, false)
}

/// Group norm followed by SiLU, in one fused op: the pre-activation of
/// every convolution in the residual blocks.
pub fn group_norm_silu(channels: usize, vb: VarBuilder) -> Result<GroupNormAct> {
    GroupNormAct::new(vb, channels, NORM_GROUPS.min(channels), 1e-6, true)
}

/// A linear layer on the last dimension of an input of any rank, as one
/// 2-D matmul over all leading positions. candle-nn's `Linear` broadcasts
/// its weight over the batch of a 3-D input instead, and the backward of
/// that broadcast is a strided sum: 9× the forward's time for 32 → 128
/// features on 16 × 112 tokens. Variables as candle-nn's (`weight`
/// `[C_out, C_in]`, `bias` `[C_out]`), so weight files are interchangeable.
#[derive(Debug, Clone)]
pub struct Linear {
    weight: Tensor,
    bias: Option<Tensor>,
}

impl Linear {
    /// From a weight `[C_out, C_in]` and an optional bias `[C_out]`.
    pub fn new(weight: Tensor, bias: Option<Tensor>) -> Self {
        Self { weight, bias }
    }

    /// The weight `[C_out, C_in]`.
    pub fn weight(&self) -> &Tensor {
        &self.weight
    }

    /// The bias, when the layer has one.
    pub fn bias(&self) -> Option<&Tensor> {
        self.bias.as_ref()
    }
}

impl Module for Linear {
    fn forward(&self, x: &Tensor) -> Result<Tensor> {
        let dims = x.dims();
        let Some((&c_in, lead)) = dims.split_last() else {
            candle_core::bail!("linear: the input has no dimensions");
        };
        let rows: usize = lead.iter().product();
        let y = x.reshape((rows, c_in))?.matmul(&self.weight.t()?)?;
        // The fused bias: candle's broadcast add sums its gradient over
        // rows by a strided reduction, 60 % of this layer's training time.
        let y = match &self.bias {
            Some(b) => crate::conv::add_channel_bias(&y, b)?,
            None => y,
        };
        let mut out = lead.to_vec();
        out.push(self.weight.dim(0)?);
        y.reshape(out)
    }
}

/// A linear layer initialised as candle-nn's (Kaiming-normal weight,
/// uniform ±1/√fan_in bias).
pub fn linear(c_in: usize, c_out: usize, vb: VarBuilder) -> Result<Linear> {
    let l = candle_nn::linear(c_in, c_out, vb)?;
    Ok(Linear::new(l.weight().clone(), l.bias().cloned()))
}

/// [`linear`] without a bias.
pub fn linear_no_bias(c_in: usize, c_out: usize, vb: VarBuilder) -> Result<Linear> {
    Ok(Linear::new(
        candle_nn::linear_no_bias(c_in, c_out, vb)?.weight().clone(),
        None,
    ))
}

/// Layer norm over the last dimension, fused ([`crate::norm::layer_norm`]).
#[derive(Debug, Clone)]
pub struct LayerNorm {
    weight: Tensor,
    bias: Tensor,
}

impl LayerNorm {
    /// Scale (init 1) and shift (init 0) of `dim` features.
    pub fn new(dim: usize, vb: VarBuilder) -> Result<Self> {
        Ok(Self {
            weight: vb.get_with_hints(dim, "weight", Init::Const(1.0))?,
            bias: vb.get_with_hints(dim, "bias", Init::Const(0.0))?,
        })
    }
}

impl Module for LayerNorm {
    fn forward(&self, x: &Tensor) -> Result<Tensor> {
        crate::norm::layer_norm(x, &self.weight, &self.bias, 1e-5)
    }
}

/// Pre-activation residual block (GroupNorm, SiLU, 3×3 conv, twice), with an
/// optional per-sample embedding added between the convolutions (the
/// diffusion timestep) and a 1×1 skip when the channel count changes.
/// Cost: two 3×3 convolutions at the input's resolution.
#[derive(Debug, Clone)]
pub struct ResBlock {
    norm1: GroupNormAct,
    conv1: Conv2d,
    emb: Option<Linear>,
    norm2: GroupNormAct,
    conv2: Conv2d,
    skip: Option<Conv2d>,
}

impl ResBlock {
    /// `c_in → c_out`; `emb_dim` is the width of the embedding added after
    /// the first convolution, if any.
    pub fn new(vb: VarBuilder, c_in: usize, c_out: usize, emb_dim: Option<usize>) -> Result<Self> {
        let same = ConvConfig {
            stride: 1,
            padding: 1,
        };
        Ok(Self {
            norm1: group_norm_silu(c_in, vb.pp("norm1"))?,
            conv1: Conv2d::new(vb.pp("conv1"), c_in, c_out, 3, same, true)?,
            emb: emb_dim
                .map(|d| linear(d, c_out, vb.pp("emb")))
                .transpose()?,
            norm2: group_norm_silu(c_out, vb.pp("norm2"))?,
            conv2: Conv2d::new(vb.pp("conv2"), c_out, c_out, 3, same, true)?,
            skip: (c_in != c_out)
                .then(|| Conv2d::new(vb.pp("skip"), c_in, c_out, 1, ConvConfig::default(), true))
                .transpose()?,
        })
    }

    /// `x`: `[B, C_in, H, W]`; `emb`: `[B, emb_dim]` when the block has one.
    pub fn forward(&self, x: &Tensor, emb: Option<&Tensor>) -> Result<Tensor> {
        self.forward_activated(x, emb.map(silu).transpose()?.as_ref())
    }

    /// [`Self::forward`] given SiLU(emb), which blocks sharing one
    /// embedding (the U-Net's timestep) can compute once.
    pub fn forward_activated(&self, x: &Tensor, silu_emb: Option<&Tensor>) -> Result<Tensor> {
        let h = self.conv1.forward(&self.norm1.forward(x)?)?;
        let h = match (&self.emb, silu_emb) {
            (Some(proj), Some(e)) => crate::conv::add_channel_bias(&h, &proj.forward(e)?)?,
            _ => h,
        };
        let h = self.conv2.forward(&self.norm2.forward(&h)?)?;
        let skip = match &self.skip {
            Some(s) => s.forward(x)?,
            None => x.clone(),
        };
        h + skip
    }
}

/// SiLU, `x·σ(x)`.
pub fn silu(x: &Tensor) -> Result<Tensor> {
    candle_nn::ops::silu(x)
}

/// Stride-2 3×3 convolution: halves H and W (rounding up).
#[derive(Debug, Clone)]
pub struct Downsample(Conv2d);

/// The 3×3, padding-1 convolution of both resamplers, keeping the channel
/// count.
fn resample_conv(vb: VarBuilder, channels: usize, stride: usize) -> Result<Conv2d> {
    let cfg = ConvConfig { stride, padding: 1 };
    Conv2d::new(vb.pp("conv"), channels, channels, 3, cfg, true)
}

impl Downsample {
    /// Keeps the channel count.
    pub fn new(vb: VarBuilder, channels: usize) -> Result<Self> {
        Ok(Self(resample_conv(vb, channels, 2)?))
    }
}

impl Module for Downsample {
    fn forward(&self, x: &Tensor) -> Result<Tensor> {
        self.0.forward(x)
    }
}

/// Nearest ×2 upsampling followed by a 3×3 convolution.
#[derive(Debug, Clone)]
pub struct Upsample(Conv2d);

impl Upsample {
    /// Keeps the channel count.
    pub fn new(vb: VarBuilder, channels: usize) -> Result<Self> {
        Ok(Self(resample_conv(vb, channels, 1)?))
    }

    /// Upsamples to exactly `(h, w)` (twice the size it came from).
    pub fn forward_to(&self, x: &Tensor, h: usize, w: usize) -> Result<Tensor> {
        self.0.forward(&x.upsample_nearest2d(h, w)?)
    }
}

/// Multi-head attention of `x` `[B, N, C]` over a context `[B, M, C_ctx]`
/// (itself when no context is given). Cost O(B·N·M·C).
#[derive(Debug, Clone)]
pub struct Attention {
    q: Linear,
    k: Linear,
    v: Linear,
    out: Linear,
    heads: usize,
}

impl Attention {
    /// `dim` query features split over `heads`; keys and values from
    /// `ctx_dim` features.
    pub fn new(vb: VarBuilder, dim: usize, ctx_dim: usize, heads: usize) -> Result<Self> {
        if !dim.is_multiple_of(heads) {
            candle_core::bail!("attention width {dim} is not divisible by {heads} heads");
        }
        Ok(Self {
            q: linear_no_bias(dim, dim, vb.pp("q"))?,
            k: linear_no_bias(ctx_dim, dim, vb.pp("k"))?,
            v: linear_no_bias(ctx_dim, dim, vb.pp("v"))?,
            out: linear(dim, dim, vb.pp("out"))?,
            heads,
        })
    }

    /// Attends `x` to `ctx` (or to itself), through the fused kernel of
    /// [`crate::attention`].
    pub fn forward(&self, x: &Tensor, ctx: Option<&Tensor>) -> Result<Tensor> {
        let (k, v) = self.keys_values(ctx.unwrap_or(x))?;
        self.forward_kv(x, &k, &v)
    }

    /// The keys and values of a context `[B, M, C_ctx]`: `[B, M, dim]`
    /// each. Two matmuls over the context's tokens.
    pub fn keys_values(&self, ctx: &Tensor) -> Result<(Tensor, Tensor)> {
        Ok((self.k.forward(ctx)?, self.v.forward(ctx)?))
    }

    /// Attends `x` to keys and values from [`Self::keys_values`], so a
    /// context that stays the same over many calls is projected once.
    pub fn forward_kv(&self, x: &Tensor, k: &Tensor, v: &Tensor) -> Result<Tensor> {
        let y = crate::attention::attention(&self.q.forward(x)?, k, v, self.heads)?;
        self.out.forward(&y)
    }
}

/// A transformer block on a feature map (Stable Diffusion's spatial
/// transformer, one layer): self-attention over positions, cross-attention
/// to the condition tokens, a GELU feed-forward, each pre-normed and
/// residual, between 1×1 projections.
#[derive(Debug, Clone)]
pub struct SpatialTransformer {
    norm: GroupNormAct,
    proj_in: Linear,
    ln1: LayerNorm,
    self_attn: Attention,
    ln2: LayerNorm,
    cross_attn: Attention,
    ln3: LayerNorm,
    ff1: Linear,
    ff2: Linear,
    proj_out: Linear,
}

impl SpatialTransformer {
    /// On `channels` features, attending to tokens of `ctx_dim`.
    pub fn new(vb: VarBuilder, channels: usize, ctx_dim: usize, heads: usize) -> Result<Self> {
        Ok(Self {
            norm: group_norm(channels, vb.pp("norm"))?,
            proj_in: linear(channels, channels, vb.pp("proj_in"))?,
            ln1: LayerNorm::new(channels, vb.pp("ln1"))?,
            self_attn: Attention::new(vb.pp("self_attn"), channels, channels, heads)?,
            ln2: LayerNorm::new(channels, vb.pp("ln2"))?,
            cross_attn: Attention::new(vb.pp("cross_attn"), channels, ctx_dim, heads)?,
            ln3: LayerNorm::new(channels, vb.pp("ln3"))?,
            ff1: linear(channels, 4 * channels, vb.pp("ff1"))?,
            ff2: linear(4 * channels, channels, vb.pp("ff2"))?,
            proj_out: linear(channels, channels, vb.pp("proj_out"))?,
        })
    }

    /// `x`: `[B, C, H, W]`; `ctx`: `[B, M, ctx_dim]`.
    pub fn forward(&self, x: &Tensor, ctx: &Tensor) -> Result<Tensor> {
        let (k, v) = self.context_keys_values(ctx)?;
        self.forward_kv(x, &k, &v)
    }

    /// The cross-attention's keys and values of `ctx` (see
    /// [`Attention::keys_values`]).
    pub fn context_keys_values(&self, ctx: &Tensor) -> Result<(Tensor, Tensor)> {
        self.cross_attn.keys_values(ctx)
    }

    /// [`Self::forward`] with the context already projected by
    /// [`Self::context_keys_values`].
    pub fn forward_kv(&self, x: &Tensor, ctx_k: &Tensor, ctx_v: &Tensor) -> Result<Tensor> {
        let (b, c, h, w) = x.dims4()?;
        let t = self
            .norm
            .forward(x)?
            .reshape((b, c, h * w))?
            .transpose(1, 2)?
            .contiguous()?;
        let t = self.proj_in.forward(&t)?;
        let t = (&t + self.self_attn.forward(&self.ln1.forward(&t)?, None)?)?;
        let t = (&t
            + self
                .cross_attn
                .forward_kv(&self.ln2.forward(&t)?, ctx_k, ctx_v)?)?;
        let ff = self.ff2.forward(&crate::act::gelu(
            &self.ff1.forward(&self.ln3.forward(&t)?)?,
        )?)?;
        let t = self.proj_out.forward(&(t + ff)?)?;
        let t = t.transpose(1, 2)?.reshape((b, c, h, w))?;
        x + t
    }
}

/// Sinusoidal embedding of per-sample timesteps `t` `[B]` into `dim`
/// features (`dim` even): `[sin(t·f_i), cos(t·f_i)]`, `f_i = 10000^(−i/(dim/2))`.
pub fn timestep_embedding(t: &Tensor, dim: usize, device: &Device) -> Result<Tensor> {
    let half = dim / 2;
    let freqs: Vec<f32> = (0..half)
        .map(|i| (-(10000f64.ln()) * i as f64 / half as f64).exp() as f32)
        .collect();
    let freqs = Tensor::from_vec(freqs, (1, half), device)?;
    let args = t
        .to_dtype(DType::F32)?
        .unsqueeze(1)?
        .broadcast_mul(&freqs)?;
    Tensor::cat(&[args.sin()?, args.cos()?], 1)
}
