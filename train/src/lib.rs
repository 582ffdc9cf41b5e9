//! The lab of phytac: training, evaluation and the data set in memory, off
//! the serving path. The service links none of it.
//!
//! - [`tensors`]: a data set's pairs decoded once at model resolution;
//! - [`train`], [`optim`]: resumable VAE and U-Net training with AdamW and
//!   EMA;
//! - [`goal_decoder`]: the VAE's decoder (and the goal refiner) fine-tuned
//!   on the U-Net's predicted goals;
//! - [`control`]: E_p's training data, training, the identification of the
//!   error dynamics (A0, B0) and their statistics;
//! - [`eval`]: goal quality on held-out pairs, the E_p readout of goals and
//!   the friction-blind bound;
//! - [`metrics`]: MAE, RMSE, PSNR and scikit-image-compatible SSIM;
//! - [`record`]: the training record written beside the weights.
//!
//! The `phytac-ldm` binary drives all of it from the command line.

pub mod control;
pub mod eval;
pub mod goal_decoder;
pub mod metrics;
pub mod optim;
pub mod record;
pub mod tensors;
pub mod train;
