//! Server configuration from flags and environment variables.

use std::{net::SocketAddr, path::PathBuf, time::Duration};

/// Configuration of `phytac-server`. Every flag has an environment variable.
#[derive(Debug, Clone, clap::Parser)]
#[command(
    name = "phytac-server",
    version,
    about = "The phytac gRPC service (Phy-Tac grasping)."
)]
pub struct Config {
    /// Address to listen on.
    #[arg(long, env = "PHYTAC_LISTEN", default_value = "0.0.0.0:50051")]
    pub listen: SocketAddr,
    /// Directory of the Phy-LDM weights (`phy_ldm.json`, `vae.safetensors`,
    /// `unet.safetensors`). Defaults to the weights shipped in this source
    /// tree. A missing, corrupt or mismatched file stops the start.
    #[arg(long, env = "PHYTAC_WEIGHTS_DIR", default_value = concat!(env!("CARGO_MANIFEST_DIR"), "/../models/weights"))]
    pub weights_dir: PathBuf,
    /// Serve without the goal model (RankGrasps only; PredictTactileGoal
    /// answers FAILED_PRECONDITION).
    #[arg(long, env = "PHYTAC_NO_MODEL")]
    pub no_model: bool,
    /// Most PredictTactileGoal requests run as one batch.
    #[arg(long, env = "PHYTAC_MAX_BATCH", default_value_t = 8)]
    pub max_batch: usize,
    /// Longest a goal batch waits for more requests after its first, ms.
    #[arg(long, env = "PHYTAC_MAX_BATCH_WAIT_MS", default_value_t = 4.0)]
    pub max_batch_wait_ms: f64,
    /// Longest a goal batch waits, from its first request, for requests
    /// still being received and decoded, ms.
    #[arg(long, env = "PHYTAC_MAX_BATCH_GATHER_MS", default_value_t = 50.0)]
    pub max_batch_gather_ms: f64,
    /// Goal requests that may wait for a batch; more get RESOURCE_EXHAUSTED.
    #[arg(long, env = "PHYTAC_GOAL_QUEUE", default_value_t = 64)]
    pub goal_queue: usize,
    /// Largest DDIM step count a request may ask for (at most 1000).
    #[arg(long, env = "PHYTAC_MAX_DDIM_STEPS", default_value_t = 1000)]
    pub max_ddim_steps: u32,
    /// DDIM steps of a goal when a request leaves `ddim_steps` unset
    /// (clamped to 1..=--max-ddim-steps).
    #[arg(long, env = "PHYTAC_GOAL_STEPS", default_value_t = crate::wire::DEFAULT_DDIM_STEPS)]
    pub goal_steps: u32,
    /// Draws averaged into a goal when a request leaves `samples` unset.
    #[arg(long, env = "PHYTAC_GOAL_SAMPLES", default_value_t = crate::wire::DEFAULT_GOAL_SAMPLES)]
    pub goal_samples: u32,
    /// Most draws a request may ask for averaged into its goal.
    #[arg(long, env = "PHYTAC_MAX_GOAL_SAMPLES", default_value_t = crate::wire::MAX_GOAL_SAMPLES)]
    pub max_goal_samples: u32,
    /// Most live servo sessions; more get RESOURCE_EXHAUSTED.
    #[arg(long, env = "PHYTAC_MAX_SESSIONS", default_value_t = 1024)]
    pub max_sessions: usize,
    /// A session idle (no frame, no call) this long is evicted, seconds.
    #[arg(long, env = "PHYTAC_SESSION_TTL_S", default_value_t = 300.0)]
    pub session_ttl_s: f64,
    /// Largest request or response message, bytes. Larger ones are refused
    /// with RESOURCE_EXHAUSTED.
    #[arg(long, env = "PHYTAC_MAX_MESSAGE_BYTES", default_value_t = 64 * 1024 * 1024)]
    pub max_message_bytes: usize,
    /// Calls served at once across all connections; more are shed with
    /// RESOURCE_EXHAUSTED.
    #[arg(long, env = "PHYTAC_MAX_CONCURRENT_CALLS", default_value_t = 256)]
    pub max_concurrent_calls: usize,
    /// Deadline of a unary call, seconds (a client's shorter grpc-timeout wins).
    #[arg(long, env = "PHYTAC_REQUEST_TIMEOUT_S", default_value_t = 30.0)]
    pub request_timeout_s: f64,
    /// On SIGTERM or Ctrl-C: how long streams may drain before exit, seconds.
    #[arg(long, env = "PHYTAC_SHUTDOWN_GRACE_S", default_value_t = 10.0)]
    pub shutdown_grace_s: f64,
    /// Log filter (tracing env-filter syntax); `RUST_LOG` overrides it.
    #[arg(long, env = "PHYTAC_LOG", default_value = "info")]
    pub log: String,
}

impl Config {
    /// Unary deadline.
    pub fn request_timeout(&self) -> Duration {
        Duration::from_secs_f64(self.request_timeout_s.max(0.001))
    }

    /// Drain time at shutdown.
    pub fn shutdown_grace(&self) -> Duration {
        Duration::from_secs_f64(self.shutdown_grace_s.max(0.0))
    }

    /// What a goal request may ask for.
    pub fn goal_limits(&self) -> crate::wire::GoalLimits {
        crate::wire::GoalLimits {
            max_steps: self.max_ddim_steps,
            default_steps: self.goal_steps,
            default_samples: self.goal_samples,
            max_samples: self.max_goal_samples,
        }
    }

    /// Goal batching limits.
    pub fn batch(&self) -> crate::goal::BatchConfig {
        crate::goal::BatchConfig {
            max_batch: self.max_batch.max(1),
            max_wait: Duration::from_secs_f64(self.max_batch_wait_ms.max(0.0) / 1e3),
            max_gather: Duration::from_secs_f64(
                self.max_batch_gather_ms
                    .max(self.max_batch_wait_ms)
                    .max(0.0)
                    / 1e3,
            ),
            queue: self.goal_queue.max(1),
        }
    }

    /// Idle TTL of sessions.
    pub fn session_ttl(&self) -> Duration {
        Duration::from_secs_f64(self.session_ttl_s.max(0.001))
    }

    /// A configuration with every default, listening on `listen`.
    pub fn with_listen(listen: SocketAddr) -> Self {
        use clap::Parser;
        let mut c = Self::parse_from(["phytac-server"]);
        c.listen = listen;
        c
    }
}
