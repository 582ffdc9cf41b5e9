//! Server configuration: listening address, weights, batching, limits and
//! timeouts. Plain data with defaults; the `phytac-server` binary fills it
//! from flags and environment variables.

use std::{net::SocketAddr, path::PathBuf, time::Duration};

/// Configuration of the service. [`Config::default`] is what the binary runs
/// with when no flag or variable is set.
#[derive(Debug, Clone)]
pub struct Config {
    /// Address to listen on.
    pub listen: SocketAddr,
    /// Directory of the Phy-LDM weights (`phy_ldm.json`, `vae.safetensors`,
    /// `unet.safetensors`). Defaults to the weights shipped in this source
    /// tree. A missing, corrupt or mismatched file stops the start.
    pub weights_dir: PathBuf,
    /// Serve without the goal model (RankGrasps only; PredictTactileGoal
    /// answers FAILED_PRECONDITION).
    pub no_model: bool,
    /// Most PredictTactileGoal requests run as one batch.
    pub max_batch: usize,
    /// Longest a goal batch waits for more requests after its first, ms.
    pub max_batch_wait_ms: f64,
    /// Longest a goal batch waits, from its first request, for requests
    /// still being received and decoded, ms.
    pub max_batch_gather_ms: f64,
    /// Goal requests that may wait for a batch; more get RESOURCE_EXHAUSTED.
    pub goal_queue: usize,
    /// Largest DDIM step count a request may ask for (at most 1000).
    pub max_ddim_steps: u32,
    /// DDIM steps of a goal when a request leaves `ddim_steps` unset
    /// (clamped to 1..=--max-ddim-steps).
    pub goal_steps: u32,
    /// Draws averaged into a goal when a request leaves `samples` unset.
    pub goal_samples: u32,
    /// Most draws a request may ask for averaged into its goal.
    pub max_goal_samples: u32,
    /// Most live servo sessions; more get RESOURCE_EXHAUSTED.
    pub max_sessions: usize,
    /// A session idle (no frame, no call) this long is evicted, seconds.
    pub session_ttl_s: f64,
    /// Largest request or response message, bytes. Larger ones are refused
    /// with RESOURCE_EXHAUSTED.
    pub max_message_bytes: usize,
    /// Calls served at once across all connections; more are shed with
    /// RESOURCE_EXHAUSTED.
    pub max_concurrent_calls: usize,
    /// Deadline of a unary call, seconds (a client's shorter grpc-timeout wins).
    pub request_timeout_s: f64,
    /// On SIGTERM or Ctrl-C: how long streams may drain before exit, seconds.
    pub shutdown_grace_s: f64,
    /// HTTP/2 PING on a connection idle this long, seconds (0: never): a
    /// client that vanished without closing its connection (power cut,
    /// cable, frozen process) frees its servo stream, and so its session,
    /// within this plus `keepalive_timeout_s`, not at the session TTL.
    pub keepalive_interval_s: f64,
    /// How long a PING may go unanswered before the connection is closed,
    /// seconds.
    pub keepalive_timeout_s: f64,
    /// Where to serve Prometheus metrics (`GET /metrics`, OpenMetrics
    /// text), on a port of their own; `None`: not served.
    pub metrics_listen: Option<SocketAddr>,
    /// TLS (and mutual TLS with a client CA); plaintext when `None`.
    pub tls: Option<crate::security::TlsFiles>,
    /// When set, every call but health's must carry `authorization:
    /// Bearer <token>`, or it is UNAUTHENTICATED.
    pub auth_token: Option<String>,
    /// The key (at least 32 bytes) servo resume tokens are signed with,
    /// shared by every replica; `None`: no tokens, and a session lives
    /// only in the replica that serves it.
    pub resume_key: Option<Vec<u8>>,
    /// Largest image a call may carry, pixels.
    pub max_image_pixels: u64,
    /// Pixels being decoded at once across all calls; past it an image is
    /// RESOURCE_EXHAUSTED.
    pub decode_pixel_budget: u64,
    /// Threads of the blocking pool (ranking, a stream's goal image, goal
    /// batches' hand-off): fixed, so that overload queues
    /// work instead of growing threads. The binary's runtime only; an
    /// embedding runtime keeps its own.
    pub blocking_threads: usize,
    /// Scheduling of the threads goal prediction runs on (the compute
    /// pool and its lanes), so that servo frames, served at normal
    /// priority, take the CPU first. `None`: left as started. Set once per
    /// process, at [`crate::serve`].
    pub goal_priority: Option<phytac_models::compute::WorkerPriority>,
    /// Threads servo frames are computed on (fixed; default one per core).
    pub frame_threads: usize,
    /// A servo frame's budget when it carries none (`budget_ms`), ms: a
    /// frame the server cannot answer within it is answered SKIPPED.
    pub frame_budget_ms: f64,
}

/// Default of [`Config::goal_priority`]: Linux's `SCHED_IDLE`, under
/// which goal work runs on the CPU time servo frames leave, and a frame
/// that arrives takes its core at once (docs/benchmarks.md measures it
/// against nice 10 and against no priority).
pub const GOAL_PRIORITY: phytac_models::compute::WorkerPriority =
    phytac_models::compute::WorkerPriority::Idle;

/// The weights shipped in this source tree.
pub const DEFAULT_WEIGHTS_DIR: &str = concat!(env!("CARGO_MANIFEST_DIR"), "/../models/weights");

impl Default for Config {
    fn default() -> Self {
        Self {
            listen: SocketAddr::from(([0, 0, 0, 0], 50051)),
            weights_dir: PathBuf::from(DEFAULT_WEIGHTS_DIR),
            no_model: false,
            max_batch: 8,
            max_batch_wait_ms: 4.0,
            max_batch_gather_ms: 50.0,
            goal_queue: 64,
            max_ddim_steps: 1000,
            goal_steps: crate::goal::DEFAULT_DDIM_STEPS,
            goal_samples: crate::goal::DEFAULT_GOAL_SAMPLES,
            max_goal_samples: crate::goal::MAX_GOAL_SAMPLES,
            max_sessions: 1024,
            session_ttl_s: 300.0,
            max_message_bytes: 64 * 1024 * 1024,
            max_concurrent_calls: 256,
            request_timeout_s: 30.0,
            shutdown_grace_s: 10.0,
            keepalive_interval_s: 10.0,
            keepalive_timeout_s: 5.0,
            metrics_listen: None,
            tls: None,
            auth_token: None,
            resume_key: None,
            max_image_pixels: crate::images::MAX_IMAGE_PIXELS,
            decode_pixel_budget: crate::images::DECODE_PIXEL_BUDGET,
            blocking_threads: 8,
            goal_priority: Some(GOAL_PRIORITY),
            frame_threads: crate::service::default_frame_threads(),
            frame_budget_ms: crate::servo::frames::FRAME_BUDGET.as_secs_f64() * 1e3,
        }
    }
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

    /// HTTP/2 keepalive: the PING interval (`None`: off) and its timeout.
    pub fn keepalive(&self) -> (Option<Duration>, Duration) {
        let interval = (self.keepalive_interval_s > 0.0)
            .then(|| Duration::from_secs_f64(self.keepalive_interval_s.max(0.001)));
        (
            interval,
            Duration::from_secs_f64(self.keepalive_timeout_s.max(0.001)),
        )
    }

    /// What a goal request may ask for.
    pub fn goal_limits(&self) -> crate::goal::GoalLimits {
        crate::goal::GoalLimits {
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

    /// A frame's default budget.
    pub fn frame_budget(&self) -> Duration {
        let ms = if self.frame_budget_ms.is_finite() {
            self.frame_budget_ms
                .clamp(0.0, crate::servo::stream::MAX_BUDGET_MS)
        } else {
            crate::servo::stream::MAX_BUDGET_MS
        };
        Duration::from_secs_f64(ms / 1e3)
    }

    /// Idle TTL of sessions.
    pub fn session_ttl(&self) -> Duration {
        Duration::from_secs_f64(self.session_ttl_s.max(0.001))
    }

    /// A configuration with every default, listening on `listen`.
    pub fn with_listen(listen: SocketAddr) -> Self {
        Self {
            listen,
            ..Self::default()
        }
    }
}
