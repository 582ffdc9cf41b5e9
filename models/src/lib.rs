//! The networks of phytac as the service runs them: the tactile VAE, the
//! physics-conditioned U-Net of Phy-LDM and its DDIM sampling, the goal
//! refiner, and the control-aware encoder E_p of the servo, on fused CPU
//! kernels with their own backward. Training, evaluation and data-set
//! tensors live in `phytac-train`; nothing here parses a training record.
//!
//! - [`phy_ldm`]: the loadable goal model (weights folder, config, batched
//!   goal prediction);
//! - [`control`]: E_p, its normalisation and the identified error dynamics
//!   (A0, B0);
//! - [`vae`], [`unet`], [`refiner`], [`nn`]: the networks, in candle-nn
//!   style, on the GEMM convolution of [`conv`];
//! - [`ddim`]: the cosine noise schedule and deterministic DDIM sampling;
//! - [`act`], [`attention`], [`norm`], [`fastmath`]: fused CPU kernels with
//!   their own backward (GELU, softmax, attention, group and layer norm);
//! - [`compute`]: the thread pool every network runs on;
//! - [`pixels`]: RGB8 images to and from network tensors.

pub mod act;
pub mod attention;
pub mod compute;
pub mod control;
pub mod conv;
pub mod ddim;
pub mod fastmath;
pub mod nn;
pub mod norm;
pub mod phy_ldm;
pub mod pixels;
pub mod refiner;
mod storage;
pub mod unet;
pub mod vae;
