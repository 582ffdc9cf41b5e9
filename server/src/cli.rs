//! The command line of `phytac-server`: every flag has an environment
//! variable, and every default is [`Config::default`]'s.

use std::{net::SocketAddr, path::PathBuf};

use phytac_server::Config;

/// The phytac gRPC service (Phy-Tac grasping). Without a subcommand it
/// serves.
#[derive(Debug, Clone, clap::Parser)]
#[command(name = "phytac-server", version)]
pub struct Args {
    /// Something other than serving.
    #[command(subcommand)]
    pub command: Option<Command>,
    /// Address to listen on.
    #[arg(long, env = "PHYTAC_LISTEN", default_value_t = Config::default().listen)]
    pub listen: SocketAddr,
    /// Directory of the Phy-LDM weights (`phy_ldm.json`, `vae.safetensors`,
    /// `unet.safetensors`). Defaults to the weights shipped in this source
    /// tree. A missing, corrupt or mismatched file stops the start.
    #[arg(long, env = "PHYTAC_WEIGHTS_DIR", default_value_os_t = Config::default().weights_dir)]
    pub weights_dir: PathBuf,
    /// Serve without the goal model (RankGrasps only; PredictTactileGoal
    /// answers FAILED_PRECONDITION).
    #[arg(long, env = "PHYTAC_NO_MODEL")]
    pub no_model: bool,
    /// Most PredictTactileGoal requests run as one batch.
    #[arg(long, env = "PHYTAC_MAX_BATCH", default_value_t = Config::default().max_batch)]
    pub max_batch: usize,
    /// Longest a goal batch waits for more requests after its first, ms.
    #[arg(long, env = "PHYTAC_MAX_BATCH_WAIT_MS", default_value_t = Config::default().max_batch_wait_ms)]
    pub max_batch_wait_ms: f64,
    /// Longest a goal batch waits, from its first request, for requests
    /// still being received and decoded, ms.
    #[arg(long, env = "PHYTAC_MAX_BATCH_GATHER_MS", default_value_t = Config::default().max_batch_gather_ms)]
    pub max_batch_gather_ms: f64,
    /// Goal requests that may wait for a batch; more get RESOURCE_EXHAUSTED.
    #[arg(long, env = "PHYTAC_GOAL_QUEUE", default_value_t = Config::default().goal_queue)]
    pub goal_queue: usize,
    /// Largest DDIM step count a request may ask for (at most 1000).
    #[arg(long, env = "PHYTAC_MAX_DDIM_STEPS", default_value_t = Config::default().max_ddim_steps)]
    pub max_ddim_steps: u32,
    /// DDIM steps of a goal when a request leaves `ddim_steps` unset
    /// (clamped to 1..=--max-ddim-steps).
    #[arg(long, env = "PHYTAC_GOAL_STEPS", default_value_t = Config::default().goal_steps)]
    pub goal_steps: u32,
    /// Draws averaged into a goal when a request leaves `samples` unset.
    #[arg(long, env = "PHYTAC_GOAL_SAMPLES", default_value_t = Config::default().goal_samples)]
    pub goal_samples: u32,
    /// Most draws a request may ask for averaged into its goal.
    #[arg(long, env = "PHYTAC_MAX_GOAL_SAMPLES", default_value_t = Config::default().max_goal_samples)]
    pub max_goal_samples: u32,
    /// Most live servo sessions; more get RESOURCE_EXHAUSTED.
    #[arg(long, env = "PHYTAC_MAX_SESSIONS", default_value_t = Config::default().max_sessions)]
    pub max_sessions: usize,
    /// A session idle (no frame, no call) this long is evicted, seconds.
    #[arg(long, env = "PHYTAC_SESSION_TTL_S", default_value_t = Config::default().session_ttl_s)]
    pub session_ttl_s: f64,
    /// Largest request or response message, bytes. Larger ones are refused
    /// with RESOURCE_EXHAUSTED.
    #[arg(long, env = "PHYTAC_MAX_MESSAGE_BYTES", default_value_t = Config::default().max_message_bytes)]
    pub max_message_bytes: usize,
    /// Calls served at once across all connections; more are shed with
    /// RESOURCE_EXHAUSTED.
    #[arg(long, env = "PHYTAC_MAX_CONCURRENT_CALLS", default_value_t = Config::default().max_concurrent_calls)]
    pub max_concurrent_calls: usize,
    /// Deadline of a unary call, seconds (a client's shorter grpc-timeout wins).
    #[arg(long, env = "PHYTAC_REQUEST_TIMEOUT_S", default_value_t = Config::default().request_timeout_s)]
    pub request_timeout_s: f64,
    /// On SIGTERM or Ctrl-C: how long streams may drain before exit, seconds.
    #[arg(long, env = "PHYTAC_SHUTDOWN_GRACE_S", default_value_t = Config::default().shutdown_grace_s)]
    pub shutdown_grace_s: f64,
    /// HTTP/2 PING on a connection idle this long, seconds (0: never), so
    /// that a client that vanished frees its servo stream and session
    /// within this plus --keepalive-timeout-s.
    #[arg(long, env = "PHYTAC_KEEPALIVE_INTERVAL_S", default_value_t = Config::default().keepalive_interval_s)]
    pub keepalive_interval_s: f64,
    /// How long a PING may go unanswered before the connection is closed,
    /// seconds.
    #[arg(long, env = "PHYTAC_KEEPALIVE_TIMEOUT_S", default_value_t = Config::default().keepalive_timeout_s)]
    pub keepalive_timeout_s: f64,
    /// Serve Prometheus metrics (`GET /metrics`) on this address, e.g.
    /// `0.0.0.0:9090`; off when unset.
    #[arg(long, env = "PHYTAC_METRICS_LISTEN")]
    pub metrics_listen: Option<SocketAddr>,
    /// Serve TLS with this PEM certificate chain (with --tls-key).
    #[arg(long, env = "PHYTAC_TLS_CERT", requires = "tls_key")]
    pub tls_cert: Option<PathBuf>,
    /// The PEM private key of --tls-cert.
    #[arg(long, env = "PHYTAC_TLS_KEY", requires = "tls_cert")]
    pub tls_key: Option<PathBuf>,
    /// Mutual TLS: clients must present a certificate this PEM CA signed.
    #[arg(long, env = "PHYTAC_TLS_CLIENT_CA", requires = "tls_cert")]
    pub tls_client_ca: Option<PathBuf>,
    /// A file holding a bearer token (surrounding whitespace trimmed):
    /// every call but health's must send `authorization: Bearer <token>`.
    #[arg(long, env = "PHYTAC_AUTH_TOKEN_FILE")]
    pub auth_token_file: Option<PathBuf>,
    /// A file of at least 32 bytes, the same on every replica: servo
    /// answers carry a resume token signed with it, and any replica
    /// resumes a session from its token.
    #[arg(long, env = "PHYTAC_RESUME_KEY_FILE")]
    pub resume_key_file: Option<PathBuf>,
    /// Largest image a call may carry, pixels; larger ones are
    /// INVALID_ARGUMENT before they are decoded.
    #[arg(long, env = "PHYTAC_MAX_IMAGE_PIXELS", default_value_t = Config::default().max_image_pixels)]
    pub max_image_pixels: u64,
    /// Pixels being decoded at once across all calls; an image that would
    /// exceed it is RESOURCE_EXHAUSTED (retry).
    #[arg(long, env = "PHYTAC_DECODE_PIXEL_BUDGET", default_value_t = Config::default().decode_pixel_budget)]
    pub decode_pixel_budget: u64,
    /// Threads of the blocking pool (ranking, a stream's goal image, goal
    /// batches' hand-off): fixed, so that overload queues work rather than adding threads.
    #[arg(long, env = "PHYTAC_BLOCKING_THREADS", default_value_t = Config::default().blocking_threads)]
    pub blocking_threads: usize,
    /// Scheduling of the goal model's threads, so that servo frames (at
    /// normal priority) take the CPU first: `idle` (Linux SCHED_IDLE: goal
    /// work runs on the time frames leave), a nice value 1–19 (a smaller
    /// share of a contended core), or `normal` (no priority).
    #[arg(long, env = "PHYTAC_GOAL_PRIORITY", default_value = "idle", value_parser = parse_goal_priority)]
    pub goal_priority: GoalPriority,
    /// Threads servo frames are computed on (default: one per core).
    #[arg(long, env = "PHYTAC_FRAME_THREADS")]
    pub frame_threads: Option<usize>,
    /// Budget of a servo frame that carries none, ms (the sensor's
    /// period): a frame the server cannot answer within it is answered
    /// SKIPPED at once.
    #[arg(long, env = "PHYTAC_FRAME_BUDGET_MS", default_value_t = Config::default().frame_budget_ms)]
    pub frame_budget_ms: f64,
    /// Log filter (tracing env-filter syntax); `RUST_LOG` overrides it.
    /// One line per finished call is written at info under the target
    /// `phytac::call` (refusals sampled); `phytac::call=warn` silences it.
    #[arg(long, env = "PHYTAC_LOG", default_value = "info")]
    pub log: String,
    /// Log line format: `text` for people, `json` (one object a line, the
    /// call's fields as keys) for log collectors.
    #[arg(long, env = "PHYTAC_LOG_FORMAT", value_enum, default_value_t = LogFormat::Text)]
    pub log_format: LogFormat,
}

/// How log lines are written.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum LogFormat {
    /// Human-readable lines, coloured on a terminal.
    Text,
    /// One JSON object per line.
    Json,
}

impl Args {
    /// The service's configuration (all but the log settings, which are
    /// the binary's own). Reads the token file.
    pub fn config(&self) -> anyhow::Result<Config> {
        anyhow::ensure!(
            self.frame_budget_ms.is_finite() && self.frame_budget_ms > 0.0,
            "--frame-budget-ms {}: must be a positive number of milliseconds",
            self.frame_budget_ms
        );
        let auth_token = match &self.auth_token_file {
            None => None,
            Some(path) => {
                let text = std::fs::read_to_string(path)
                    .map_err(|e| anyhow::anyhow!("--auth-token-file {}: {e}", path.display()))?;
                let token = text.trim().to_string();
                anyhow::ensure!(
                    !token.is_empty(),
                    "--auth-token-file {}: the file holds no token",
                    path.display()
                );
                Some(token)
            }
        };
        let tls = match (&self.tls_cert, &self.tls_key) {
            (Some(cert), Some(key)) => Some(phytac_server::security::TlsFiles {
                cert: cert.clone(),
                key: key.clone(),
                client_ca: self.tls_client_ca.clone(),
            }),
            _ => None,
        };
        let resume_key = match &self.resume_key_file {
            None => None,
            Some(path) => Some(
                std::fs::read(path)
                    .map_err(|e| anyhow::anyhow!("--resume-key-file {}: {e}", path.display()))?,
            ),
        };
        Ok(Config {
            listen: self.listen,
            weights_dir: self.weights_dir.clone(),
            no_model: self.no_model,
            max_batch: self.max_batch,
            max_batch_wait_ms: self.max_batch_wait_ms,
            max_batch_gather_ms: self.max_batch_gather_ms,
            goal_queue: self.goal_queue,
            max_ddim_steps: self.max_ddim_steps,
            goal_steps: self.goal_steps,
            goal_samples: self.goal_samples,
            max_goal_samples: self.max_goal_samples,
            max_sessions: self.max_sessions,
            session_ttl_s: self.session_ttl_s,
            max_message_bytes: self.max_message_bytes,
            max_concurrent_calls: self.max_concurrent_calls,
            request_timeout_s: self.request_timeout_s,
            shutdown_grace_s: self.shutdown_grace_s,
            keepalive_interval_s: self.keepalive_interval_s,
            keepalive_timeout_s: self.keepalive_timeout_s,
            metrics_listen: self.metrics_listen,
            tls,
            auth_token,
            resume_key,
            max_image_pixels: self.max_image_pixels,
            decode_pixel_budget: self.decode_pixel_budget,
            blocking_threads: self.blocking_threads,
            goal_priority: self.goal_priority.0,
            frame_threads: self
                .frame_threads
                .unwrap_or_else(phytac_server::service::default_frame_threads)
                .max(1),
            frame_budget_ms: self.frame_budget_ms,
        })
    }
}

/// `--goal-priority`: `None` for `normal`.
#[derive(Debug, Clone, Copy)]
pub struct GoalPriority(pub Option<phytac_models::compute::WorkerPriority>);

fn parse_goal_priority(text: &str) -> Result<GoalPriority, String> {
    use phytac_models::compute::WorkerPriority;
    match text {
        "idle" => Ok(GoalPriority(Some(WorkerPriority::Idle))),
        "normal" => Ok(GoalPriority(None)),
        n => match n.parse::<i32>() {
            Ok(nice) if (1..=19).contains(&nice) => {
                Ok(GoalPriority(Some(WorkerPriority::Nice(nice))))
            }
            _ => Err(format!("{n:?}: `idle`, `normal` or a nice value 1..=19")),
        },
    }
}

/// Subcommands.
#[derive(Debug, Clone, clap::Subcommand)]
pub enum Command {
    /// Probe a running server's gRPC health (for HEALTHCHECK and exec
    /// probes): exit 0 when it reports SERVING, 1 otherwise.
    Health(HealthArgs),
}

/// `phytac-server health`.
#[derive(Debug, Clone, clap::Args)]
pub struct HealthArgs {
    /// The server to probe; defaults to this container's own
    /// `--listen` (`PHYTAC_LISTEN`) on loopback.
    #[arg(long)]
    pub addr: Option<String>,
    /// The service to ask about (empty: the server as a whole).
    #[arg(long, default_value = "")]
    pub service: String,
    /// Longest the probe may take, seconds.
    #[arg(long, default_value_t = 3.0)]
    pub timeout_s: f64,
    /// Probe over TLS, trusting this CA PEM.
    #[arg(long, env = "PHYTAC_PROBE_TLS_CA")]
    pub tls_ca: Option<PathBuf>,
    /// The server name its certificate must carry.
    #[arg(long, env = "PHYTAC_PROBE_TLS_DOMAIN", default_value = "localhost")]
    pub tls_domain: String,
    /// For a server with --tls-client-ca: the probe's certificate PEM.
    #[arg(long, env = "PHYTAC_PROBE_TLS_CERT", requires = "tls_key")]
    pub tls_cert: Option<PathBuf>,
    /// The probe's key PEM.
    #[arg(long, env = "PHYTAC_PROBE_TLS_KEY", requires = "tls_cert")]
    pub tls_key: Option<PathBuf>,
}

impl HealthArgs {
    /// The probe, reading its PEM files. `listen` is the server's own
    /// address: an unspecified host (0.0.0.0, ::) is probed on loopback.
    pub fn probe(&self, listen: SocketAddr) -> anyhow::Result<phytac_server::probe::Probe> {
        let read =
            |p: &PathBuf| std::fs::read(p).map_err(|e| anyhow::anyhow!("{}: {e}", p.display()));
        let addr = match &self.addr {
            Some(a) => a.clone(),
            None => {
                let mut own = listen;
                if own.ip().is_unspecified() {
                    own.set_ip(if own.is_ipv4() {
                        std::net::Ipv4Addr::LOCALHOST.into()
                    } else {
                        std::net::Ipv6Addr::LOCALHOST.into()
                    });
                }
                own.to_string()
            }
        };
        let tls = match &self.tls_ca {
            None => None,
            Some(ca) => Some(phytac_server::probe::ProbeTls {
                ca: read(ca)?,
                domain: self.tls_domain.clone(),
                identity: match (&self.tls_cert, &self.tls_key) {
                    (Some(c), Some(k)) => Some((read(c)?, read(k)?)),
                    _ => None,
                },
            }),
        };
        Ok(phytac_server::probe::Probe {
            addr,
            service: self.service.clone(),
            timeout: std::time::Duration::from_secs_f64(self.timeout_s.clamp(0.01, 3600.0)),
            tls,
        })
    }
}
