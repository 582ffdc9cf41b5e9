//! E_p off the serving path: its training data, its training, the
//! identification of the error dynamics (A0, B0) and the statistics that
//! judge it. Inference lives in `phytac_models::control`.

mod data;
mod fit;
mod identify;
mod stats;

pub use data::{Track, TrackSet};
pub use fit::{train_control, ControlTrainOptions, TrainedControl};
pub use identify::{encode_all, identify, latent_scale, Identification};
pub use stats::{monotonicity, spearman, TrackMonotonicity};
