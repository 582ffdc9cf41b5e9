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
    /// Directory of the model weights (safetensors + JSON config).
    #[arg(long, env = "PHYTAC_WEIGHTS_DIR", default_value = "models/weights")]
    pub weights_dir: PathBuf,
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

    /// A configuration with every default, listening on `listen`.
    pub fn with_listen(listen: SocketAddr) -> Self {
        use clap::Parser;
        let mut c = Self::parse_from(["phytac-server"]);
        c.listen = listen;
        c
    }
}
