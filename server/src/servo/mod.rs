//! ServoStep: the latent-space LQR servo and the sessions it runs in.
//!
//! - [`stream`]: the bidirectional stream, frame by frame (decode, E_p,
//!   control, answer), attached to a session;
//! - [`frames`]: the fixed pool frames are computed on, and each frame's
//!   admission against its budget;
//! - [`sessions`]: the session table (goal, options, servo state) with a cap
//!   and an idle TTL;
//! - [`state`]: one session's servo state between frames;
//! - [`controller`], [`lqr`], [`rls`]: the numerics: the per-session law,
//!   the Riccati solver and gain, and online identification of the error
//!   dynamics by recursive least squares;
//! - [`slip`]: incipient-slip detection through the lift (image
//!   registration against the frame before it);
//! - [`resume`]: signed resume tokens, so that any replica continues a
//!   session;
//! - [`wire`]: servo options from the wire.

pub mod controller;
pub mod frames;
pub mod lqr;
mod options;
pub mod resume;
pub mod rls;
pub mod sessions;
pub mod slip;
pub mod state;
pub mod stream;
pub mod wire;

pub use options::SessionOptions;
