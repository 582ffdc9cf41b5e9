//! Prometheus metrics of the service, in the OpenMetrics text format on
//! their own port (`--metrics-listen`), through the Prometheus project's
//! Rust client (`prometheus-client`).
//!
//! What is measured, and where:
//! - `phytac_calls_total{method, code}` and
//!   `phytac_call_duration_seconds{method}`: every finished call, by the
//!   call log ([`crate::calls`]), with the code the client saw;
//! - `phytac_goal_queue_depth`, `phytac_goal_batch_rows`,
//!   `phytac_goal_batch_duration_seconds`: the goal batcher;
//! - `phytac_servo_frame_duration_seconds`: each answered ServoStep frame,
//!   from its message to its answer;
//! - `phytac_sessions_live`, `phytac_sessions_streaming`: read from the
//!   session table at each scrape;
//! - `phytac_compute_busy_seconds_total{work}`: seconds of blocking work
//!   (goal batches, servo frames, rankings) and `phytac_compute_lanes`,
//!   the lanes that work shares: busy seconds over wall seconds over lanes
//!   is the pool's use;
//! - `phytac_build_info{version}` and `phytac_weight_file_info{name,
//!   sha256, bytes}`: what runs.
//!
//! Recording costs an atomic add or a short read lock per event; a scrape
//! encodes every series (a few kB).

use std::net::SocketAddr;
use std::sync::Arc;
use std::time::Duration;

use prometheus_client::encoding::EncodeLabelSet;
use prometheus_client::metrics::counter::Counter;
use prometheus_client::metrics::family::Family;
use prometheus_client::metrics::gauge::Gauge;
use prometheus_client::metrics::histogram::{exponential_buckets, Histogram};
use prometheus_client::metrics::info::Info;
use prometheus_client::registry::Registry;

use crate::servo::sessions::SessionStore;

/// Labels of a finished call.
#[derive(Clone, Debug, Hash, PartialEq, Eq, EncodeLabelSet)]
pub struct CallLabels {
    /// The gRPC path, e.g. `/phytac.v1.Phytac/RankGrasps`.
    pub method: String,
    /// The gRPC code's name, e.g. `Ok`, `InvalidArgument`.
    pub code: String,
}

/// Labels of a call's latency.
#[derive(Clone, Debug, Hash, PartialEq, Eq, EncodeLabelSet)]
pub struct MethodLabels {
    /// The gRPC path.
    pub method: String,
}

/// Labels of blocking work.
#[derive(Clone, Debug, Hash, PartialEq, Eq, EncodeLabelSet)]
pub struct WorkLabels {
    /// `goal`, `servo` or `rank`.
    pub work: String,
}

/// Labels of a weight file.
#[derive(Clone, Debug, Hash, PartialEq, Eq, EncodeLabelSet)]
pub struct WeightLabels {
    /// File name in the weights folder.
    pub name: String,
    /// SHA-256, hex.
    pub sha256: String,
    /// Size in bytes.
    pub bytes: String,
}

/// Kinds of blocking work, for `phytac_compute_busy_seconds_total`.
#[derive(Debug, Clone, Copy)]
pub enum Work {
    /// A goal batch (U-Net, VAE).
    Goal,
    /// A servo frame (decode, E_p, LQR).
    Servo,
    /// A RankGrasps call (geometry).
    Rank,
}

impl Work {
    fn label(self) -> &'static str {
        match self {
            Work::Goal => "goal",
            Work::Servo => "servo",
            Work::Rank => "rank",
        }
    }
}

type HistogramFamily<L> = Family<L, Histogram, fn() -> Histogram>;

fn latency_histogram() -> Histogram {
    // 0.5 ms to about 33 s, doubling.
    Histogram::new(exponential_buckets(0.0005, 2.0, 17))
}

/// Every metric of the service, and the registry they are encoded from.
/// Cheap to share behind an `Arc`.
pub struct Metrics {
    registry: Registry,
    calls: Family<CallLabels, Counter>,
    call_seconds: HistogramFamily<MethodLabels>,
    goal_queue: Gauge,
    goal_batch_rows: Histogram,
    goal_batch_seconds: Histogram,
    servo_frame_seconds: Histogram,
    servo_frames_skipped: Counter,
    sessions_live: Gauge,
    sessions_streaming: Gauge,
    busy: Family<WorkLabels, Counter<f64>>,
    weights: Family<WeightLabels, Gauge>,
    /// Calls finished and frames answered, for [`Self::activity`].
    activity: std::sync::atomic::AtomicU64,
}

impl Default for Metrics {
    fn default() -> Self {
        Self::new()
    }
}

impl Metrics {
    /// A registry with every metric at zero.
    pub fn new() -> Self {
        let mut registry = Registry::with_prefix("phytac");
        let calls = Family::<CallLabels, Counter>::default();
        registry.register(
            "calls",
            "Finished calls by method and gRPC code",
            calls.clone(),
        );
        let call_seconds: HistogramFamily<MethodLabels> =
            Family::new_with_constructor(latency_histogram);
        registry.register(
            "call_duration_seconds",
            "Call latency, from its headers to the end of its answer (a stream's whole life)",
            call_seconds.clone(),
        );
        let goal_queue = Gauge::default();
        registry.register(
            "goal_queue_depth",
            "Goal requests accepted and waiting for their batch",
            goal_queue.clone(),
        );
        let goal_batch_rows = Histogram::new([1.0, 2.0, 4.0, 8.0, 16.0, 32.0, 64.0, 128.0]);
        registry.register(
            "goal_batch_rows",
            "U-Net rows (draws) per goal batch",
            goal_batch_rows.clone(),
        );
        let goal_batch_seconds = latency_histogram();
        registry.register(
            "goal_batch_duration_seconds",
            "Time of one goal batch on the compute pool",
            goal_batch_seconds.clone(),
        );
        let servo_frame_seconds = latency_histogram();
        registry.register(
            "servo_frame_duration_seconds",
            "ServoStep frame latency, from its message to its answer",
            servo_frame_seconds.clone(),
        );
        let servo_frames_skipped = Counter::default();
        registry.register(
            "servo_frames_skipped",
            "ServoStep frames answered SKIPPED: over capacity, not computed within their budget",
            servo_frames_skipped.clone(),
        );
        let sessions_live = Gauge::default();
        registry.register(
            "sessions_live",
            "Live servo sessions",
            sessions_live.clone(),
        );
        let sessions_streaming = Gauge::default();
        registry.register(
            "sessions_streaming",
            "Servo sessions with a ServoStep stream attached",
            sessions_streaming.clone(),
        );
        let busy = Family::<WorkLabels, Counter<f64>>::default();
        registry.register(
            "compute_busy_seconds",
            "Seconds of blocking work by kind",
            busy.clone(),
        );
        let lanes: Gauge = Gauge::default();
        lanes.set(phytac_models::compute::lane_count() as i64);
        registry.register("compute_lanes", "Compute lanes the work shares", lanes);
        registry.register(
            "build",
            "The server's build",
            Info::new(vec![("version", env!("CARGO_PKG_VERSION"))]),
        );
        let weights = Family::<WeightLabels, Gauge>::default();
        registry.register(
            "weight_file",
            "Loaded weight files (value 1), with their hashes",
            weights.clone(),
        );
        Self {
            registry,
            calls,
            call_seconds,
            goal_queue,
            goal_batch_rows,
            goal_batch_seconds,
            servo_frame_seconds,
            servo_frames_skipped,
            sessions_live,
            sessions_streaming,
            busy,
            weights,
            activity: std::sync::atomic::AtomicU64::new(0),
        }
    }

    /// A count that moves whenever a call finishes or a frame is
    /// answered: the server was busy between two reads that differ. One
    /// atomic read.
    pub fn activity(&self) -> u64 {
        self.activity.load(std::sync::atomic::Ordering::Relaxed)
    }

    fn touch(&self) {
        self.activity
            .fetch_add(1, std::sync::atomic::Ordering::Relaxed);
    }

    /// Counts a finished call. A read lock and two atomic adds.
    pub fn record_call(&self, method: &str, code: &str, elapsed: Duration) {
        self.touch();
        self.calls
            .get_or_create(&CallLabels {
                method: method.to_string(),
                code: code.to_string(),
            })
            .inc();
        self.call_seconds
            .get_or_create(&MethodLabels {
                method: method.to_string(),
            })
            .observe(elapsed.as_secs_f64());
    }

    /// Goal requests waiting for a batch: `delta` more (or fewer).
    pub fn goal_queue_add(&self, delta: i64) {
        self.goal_queue.inc_by(delta);
    }

    /// A goal batch of `rows` U-Net rows that took `elapsed`.
    pub fn record_goal_batch(&self, rows: usize, elapsed: Duration) {
        self.goal_batch_rows.observe(rows as f64);
        self.goal_batch_seconds.observe(elapsed.as_secs_f64());
        self.record_busy(Work::Goal, elapsed);
    }

    /// A servo frame answered after `elapsed`.
    pub fn record_servo_frame(&self, elapsed: Duration) {
        self.touch();
        self.servo_frame_seconds.observe(elapsed.as_secs_f64());
    }

    /// Counts a frame answered SKIPPED. One atomic add.
    pub fn record_servo_skipped(&self) {
        self.servo_frames_skipped.inc();
    }

    /// `elapsed` of blocking work of kind `work`.
    pub fn record_busy(&self, work: Work, elapsed: Duration) {
        self.busy
            .get_or_create(&WorkLabels {
                work: work.label().to_string(),
            })
            .inc_by(elapsed.as_secs_f64());
    }

    /// Records the loaded weight files.
    pub fn set_weight_files(&self, files: &[phytac_models::phy_ldm::WeightFileInfo]) {
        for f in files {
            self.weights
                .get_or_create(&WeightLabels {
                    name: f.name.clone(),
                    sha256: f.sha256.clone(),
                    bytes: f.bytes.to_string(),
                })
                .set(1);
        }
    }

    /// Every metric in the OpenMetrics text format, the session gauges read
    /// from `sessions` now. O(series).
    pub fn render(&self, sessions: &SessionStore) -> String {
        self.sessions_live.set(sessions.len() as i64);
        self.sessions_streaming.set(sessions.streaming() as i64);
        let mut out = String::new();
        // Writing into a String cannot fail.
        let _ = prometheus_client::encoding::text::encode(&mut out, &self.registry);
        out
    }
}

/// The OpenMetrics text format's content type.
pub const CONTENT_TYPE: &str = "application/openmetrics-text; version=1.0.0; charset=utf-8";

/// Serves `GET /metrics` on `listener` until the task is dropped.
pub async fn serve(
    listener: tokio::net::TcpListener,
    metrics: Arc<Metrics>,
    sessions: Arc<SessionStore>,
) -> std::io::Result<()> {
    use axum::{http::header, routing::get, Router};
    let app = Router::new().route(
        "/metrics",
        get(move || {
            let body = metrics.render(&sessions);
            async move { ([(header::CONTENT_TYPE, CONTENT_TYPE)], body) }
        }),
    );
    axum::serve(listener, app).await
}

/// Binds `addr` and serves the metrics on it in a task; returns the bound
/// address and the task (abort it to stop).
pub async fn spawn(
    addr: SocketAddr,
    metrics: Arc<Metrics>,
    sessions: Arc<SessionStore>,
) -> std::io::Result<(SocketAddr, tokio::task::JoinHandle<()>)> {
    let listener = tokio::net::TcpListener::bind(addr).await?;
    let bound = listener.local_addr()?;
    let task = tokio::spawn(async move {
        if let Err(e) = serve(listener, metrics, sessions).await {
            tracing::error!(error = %e, "metrics endpoint failed");
        }
    });
    Ok((bound, task))
}
