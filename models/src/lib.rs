//! Networks, training, metrics, image codecs and dataset reading of phytac.
//!
//! - [`vae`], [`unet`], [`nn`]: the tactile VAE and the physics-conditioned
//!   U-Net of Phy-LDM, in candle-nn style, on the GEMM convolution of
//!   [`conv`];
//! - [`control`]: the control-aware encoder E_p of the servo, its
//!   normalisation and the identified error dynamics (A0, B0);
//! - [`ddim`]: the cosine noise schedule and deterministic DDIM sampling;
//! - [`phy_ldm`]: the loadable model (weights folder, config, batched goal
//!   prediction);
//! - [`train`], [`optim`]: resumable training with AdamW and EMA;
//! - [`goal_decoder`]: the VAE's decoder (and the goal [`refiner`])
//!   fine-tuned on the U-Net's predicted goals;
//! - [`metrics`]: MAE, RMSE, PSNR and scikit-image-compatible SSIM;
//! - [`act`], [`attention`], [`norm`], [`fastmath`]: fused CPU kernels with
//!   their own backward (GELU, softmax, attention, group and layer norm);
//! - [`compute`]: the thread pool every network runs on;
//! - [`dataset`], [`tensors`], [`image`]: the on-disk data set format (real
//!   and simulated), its in-memory form at model resolution, PNG coding and
//!   resizing.

pub mod act;
pub mod attention;
pub mod compute;
pub mod control;
pub mod conv;
pub mod dataset;
pub mod ddim;
pub mod eval;
pub mod fastmath;
pub mod goal_decoder;
pub mod image;
pub mod metrics;
pub mod nn;
pub mod norm;
pub mod optim;
pub mod phy_ldm;
pub mod plot;
pub mod refiner;
mod storage;
pub mod tensors;
pub mod train;
pub mod unet;
pub mod vae;

pub use image::{ImageError, RgbImage};
