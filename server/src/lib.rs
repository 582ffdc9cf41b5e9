//! The phytac gRPC service.
//!
//! `phytac-server` serves the three decisions of the Phy-Tac method, one
//! module per RPC: which grasp pose to take ([`rank`], RankGrasps, on the
//! geometry of `phytac-geometry`), what the tactile image of the
//! force-optimal stable grasp looks like ([`goal`], PredictTactileGoal,
//! with its batcher) and how far to close the gripper frame by frame
//! ([`servo`], ServoStep, with its sessions and numerics). [`images`]
//! decodes frames on the wire; [`service`] holds the thin handlers;
//! [`serve`] runs the service with the standard health and reflection
//! services beside it; [`config`] is plain data the binary fills from its
//! flags.

pub mod admission;
pub mod calls;
pub mod config;
pub mod deadline;
pub mod goal;
pub mod images;
pub mod metrics;
pub mod probe;
pub mod rank;
pub mod security;
pub mod service;
pub mod servo;

use std::{future::Future, time::Duration};

use phytac_proto::v1::phytac_server::PhytacServer;
use tokio::net::TcpListener;
use tonic::codegen::http;
use tonic_health::ServingStatus;
use tower::ServiceBuilder;

pub use config::Config;
pub use service::PhytacService;

/// Errors that stop the server.
#[derive(Debug, thiserror::Error)]
pub enum ServeError {
    /// The reflection service could not read the descriptor sets.
    #[error("building the reflection service: {0}")]
    Reflection(#[from] tonic_reflection::server::Error),
    /// The transport failed (accepting connections, HTTP/2).
    #[error("serving: {0}")]
    Transport(#[from] tonic::transport::Error),
    /// The listening socket could not be set up.
    #[error("binding: {0}")]
    Bind(std::io::Error),
    /// The resume key is unusable.
    #[error("--resume-key-file: {0}")]
    ResumeKey(#[from] servo::resume::ResumeError),
    /// A TLS file could not be read.
    #[error("TLS: {0}")]
    Tls(#[from] security::TlsError),
    /// The goal model's or the control encoder's weights could not be
    /// loaded.
    #[error("loading the models from {dir}: {source} (pass --weights-dir, or --no-model to serve ranking only)")]
    Model {
        /// The weights folder.
        dir: std::path::PathBuf,
        /// What failed, naming the file.
        source: phytac_models::phy_ldm::ModelError,
    },
}

/// Loads the goal model named by the config (none with `--no-model`) and
/// builds the service around it. Reads and hashes the weight files once
/// (a few MB, tens of ms). Must run inside a tokio runtime: it starts the
/// goal batcher and the session sweeper.
pub fn build_service(config: &Config) -> Result<PhytacService, ServeError> {
    let metrics = std::sync::Arc::new(metrics::Metrics::new());
    let (goal, control) = if config.no_model {
        (None, None)
    } else {
        let model =
            phytac_models::phy_ldm::PhyLdm::load(&config.weights_dir, &candle_core::Device::Cpu)
                .map_err(|source| ServeError::Model {
                    dir: config.weights_dir.clone(),
                    source,
                })?;
        tracing::info!(
            dir = %config.weights_dir.display(),
            width = model.config.image_width,
            height = model.config.image_height,
            "goal model loaded"
        );
        let control = phytac_models::control::ControlModel::load(
            &config.weights_dir,
            &candle_core::Device::Cpu,
        )
        .map_err(|source| ServeError::Model {
            dir: config.weights_dir.clone(),
            source,
        })?;
        tracing::info!(latent = control.config.latent_dim, "control encoder loaded");
        metrics.set_weight_files(&model.files);
        metrics.set_weight_files(&control.files);
        (
            Some(goal::GoalBatcher::start(
                model,
                config.batch(),
                metrics.clone(),
            )),
            Some(std::sync::Arc::new(control)),
        )
    };
    let sessions = std::sync::Arc::new(servo::sessions::SessionStore::new(
        config.max_sessions,
        config.session_ttl(),
    ));
    let sweep = std::sync::Arc::downgrade(&sessions);
    let period = (config.session_ttl() / 4).max(Duration::from_millis(10));
    tokio::spawn(async move {
        let mut tick = tokio::time::interval(period);
        loop {
            tick.tick().await;
            let Some(store) = sweep.upgrade() else { return };
            let n = store.evict_idle(std::time::Instant::now());
            if n > 0 {
                tracing::info!(evicted = n, live = store.len(), "idle sessions evicted");
            }
        }
    });
    spawn_memory_release(
        std::sync::Arc::downgrade(&metrics),
        std::sync::Arc::downgrade(&sessions),
    );
    let record = if config.no_model {
        String::new()
    } else {
        read_training_record(&config.weights_dir)
    };
    let resume_key = config
        .resume_key
        .as_deref()
        .map(servo::resume::ResumeKey::new)
        .transpose()?;
    Ok(
        PhytacService::new(goal, control, sessions, config.goal_limits())
            .with_training_record(record)
            .with_metrics(metrics)
            .with_resume_key(resume_key)
            .with_image_limits(images::ImageLimits::new(
                config.max_image_pixels,
                config.decode_pixel_budget,
            ))
            .with_frame_pool(
                servo::frames::FramePool::new(config.frame_threads),
                config.frame_budget(),
            )
            .with_measured_frame_costs(),
    )
}

/// Once the server is quiet (no call finished, no frame answered, no
/// stream attached for a second) after being busy, hands the heap's free
/// memory back to the OS ([`phytac_models::compute::release_free_memory`])
/// on each of the next [`RELEASES_AFTER_LOAD`] quiet seconds (connections
/// closing after their last call free their buffers later): the process
/// keeps freed memory while it works, for speed, and its resident size
/// returns to what it holds once the load has gone. Checks once a second;
/// stops with the service.
const RELEASES_AFTER_LOAD: u32 = 5;

fn spawn_memory_release(
    metrics: std::sync::Weak<metrics::Metrics>,
    sessions: std::sync::Weak<servo::sessions::SessionStore>,
) {
    tokio::spawn(async move {
        let mut tick = tokio::time::interval(Duration::from_secs(1));
        let mut seen = None;
        let mut releases_left = 0;
        loop {
            tick.tick().await;
            let (Some(metrics), Some(sessions)) = (metrics.upgrade(), sessions.upgrade()) else {
                return;
            };
            let now = metrics.activity();
            let quiet = seen == Some(now) && sessions.streaming() == 0;
            seen = Some(now);
            if !quiet {
                releases_left = RELEASES_AFTER_LOAD;
            } else if releases_left > 0 {
                releases_left -= 1;
                let t0 = std::time::Instant::now();
                let _ =
                    tokio::task::spawn_blocking(phytac_models::compute::release_free_memory).await;
                tracing::debug!(
                    ms = t0.elapsed().as_secs_f64() * 1e3,
                    "idle: free memory returned to the OS"
                );
            }
        }
    });
}

/// The goal model's training record as text, for GetModelInfo: read, not
/// parsed (serving needs none of it). Empty, with a warning, when the file
/// is absent or unreadable: the record informs, it never gates serving.
fn read_training_record(dir: &std::path::Path) -> String {
    let path = dir.join(phytac_models::phy_ldm::TRAINING_RECORD_FILE);
    match std::fs::read_to_string(&path) {
        Ok(text) => text,
        Err(e) => {
            tracing::warn!(path = %path.display(), error = %e, "no training record");
            String::new()
        }
    }
}

/// Serves phytac on `listener` until `shutdown` completes, then reports
/// NOT_SERVING on the health service, stops accepting connections, lets
/// in-flight calls and streams drain for up to `config.shutdown_grace()`, and
/// returns.
pub async fn serve(
    config: &Config,
    listener: TcpListener,
    shutdown: impl Future<Output = ()> + Send + 'static,
) -> Result<(), ServeError> {
    let service = build_service(config)?;
    serve_with(service, config, listener, shutdown).await
}

/// [`serve`] with a service already built by [`build_service`] (so a caller
/// can report a weights error before it spawns the server).
pub async fn serve_with(
    service: PhytacService,
    config: &Config,
    listener: TcpListener,
    shutdown: impl Future<Output = ()> + Send + 'static,
) -> Result<(), ServeError> {
    if let Some(priority) = config.goal_priority {
        match phytac_models::compute::set_worker_priority(priority) {
            Ok(()) => tracing::info!(?priority, "goal threads below servo frames"),
            Err(e) => {
                tracing::warn!(?priority, error = %e, "cannot lower the goal threads' priority; goals and frames share the CPU evenly")
            }
        }
    }
    let (health, health_service) = tonic_health::server::health_reporter();
    health.set_serving::<PhytacServer<PhytacService>>().await;
    health.set_service_status("", ServingStatus::Serving).await;

    let reflection_v1 = tonic_reflection::server::Builder::configure()
        .register_encoded_file_descriptor_set(phytac_proto::FILE_DESCRIPTOR_SET)
        .register_encoded_file_descriptor_set(tonic_health::pb::FILE_DESCRIPTOR_SET)
        .build_v1()?;
    let reflection_v1alpha = tonic_reflection::server::Builder::configure()
        .register_encoded_file_descriptor_set(phytac_proto::FILE_DESCRIPTOR_SET)
        .register_encoded_file_descriptor_set(tonic_health::pb::FILE_DESCRIPTOR_SET)
        .build_v1alpha()?;

    let metrics_task = match config.metrics_listen {
        Some(addr) => {
            let (bound, task) =
                metrics::spawn(addr, service.metrics().clone(), service.sessions().clone())
                    .await
                    .map_err(ServeError::Bind)?;
            tracing::info!(addr = %bound, "metrics listening");
            Some(task)
        }
        None => None,
    };
    let call_log = calls::CallLogLayer::new(service.metrics().clone());
    let phytac = PhytacServer::new(service)
        .max_decoding_message_size(config.max_message_bytes)
        .max_encoding_message_size(config.max_message_bytes);

    let (drain_tx, drain_rx) = tokio::sync::watch::channel(false);
    let reporter = health.clone();
    let on_shutdown = async move {
        shutdown.await;
        tracing::info!("shutdown requested: reporting NOT_SERVING and draining");
        reporter
            .set_not_serving::<PhytacServer<PhytacService>>()
            .await;
        reporter
            .set_service_status("", ServingStatus::NotServing)
            .await;
        let _ = drain_tx.send(true);
    };

    // No `.timeout()` here: tonic's timer answers CANCELLED; the deadline
    // layer below keeps the server's timeout and answers DEADLINE_EXCEEDED.
    let (keepalive_interval, keepalive_timeout) = config.keepalive();
    let mut builder = tonic::transport::Server::builder();
    if let Some(files) = &config.tls {
        builder = builder.tls_config(security::server_tls_config(files)?)?;
    }
    let router = builder
        .http2_keepalive_interval(keepalive_interval)
        .http2_keepalive_timeout(Some(keepalive_timeout))
        // Large windows: a 20,000-point cloud is 240 kB, a depth-image answer
        // several hundred; the 64 kB default costs a round trip per window.
        .initial_stream_window_size(4 << 20)
        .initial_connection_window_size(8 << 20)
        .trace_fn(|req| tracing::info_span!("grpc", method = %req.uri().path()))
        .layer(
            ServiceBuilder::new()
                .layer(call_log)
                .layer(security::BearerAuthLayer::new(config.auth_token.as_deref()))
                .map_response(oversize_is_resource_exhausted)
                .layer(deadline::DeadlineLayer::new(Some(config.request_timeout())))
                .layer(admission::AdmissionLayer::new(config.max_concurrent_calls)),
        )
        .add_service(health_service)
        .add_service(reflection_v1)
        .add_service(reflection_v1alpha)
        .add_service(phytac);

    // Nagle's algorithm on the server's writes meets the client's delayed
    // ACK and stalls multi-segment responses by up to 40 ms: measured 26 ms
    // against 4 ms of work for a 4-candidate RankGrasps before this.
    let incoming = tonic::transport::server::TcpIncoming::from(listener)
        .with_nodelay(Some(true))
        .with_keepalive(Some(Duration::from_secs(60)));
    let serving = router.serve_with_incoming_shutdown(incoming, on_shutdown);
    let grace = config.shutdown_grace();
    let deadline = async move {
        let mut rx = drain_rx;
        while !*rx.borrow() {
            if rx.changed().await.is_err() {
                std::future::pending::<()>().await;
            }
        }
        tokio::time::sleep(grace).await;
    };
    let result = tokio::select! {
        result = serving => result.map_err(ServeError::from),
        () = deadline => {
            tracing::warn!(grace_s = grace.as_secs_f64(), "drain time over: closing remaining streams");
            Ok(())
        }
    };
    if let Some(task) = metrics_task {
        task.abort();
    }
    result
}

/// tonic's codec answers a request message over the size limit with
/// OUT_OF_RANGE; the gRPC status-code guide names RESOURCE_EXHAUSTED for it,
/// which is what clients retry-classify as "too big". The status of a
/// refused unary call travels in the headers of a trailers-only response, so
/// it is corrected there, for exactly that message and nothing else.
fn oversize_is_resource_exhausted(
    mut resp: http::Response<tonic::body::Body>,
) -> http::Response<tonic::body::Body> {
    let headers = resp.headers_mut();
    let oversize = headers.get("grpc-status").is_some_and(|v| v == "11")
        && headers
            .get("grpc-message")
            .and_then(|m| m.to_str().ok())
            .is_some_and(|m| m.contains("message%20length%20too%20large"));
    if oversize {
        headers.insert("grpc-status", http::HeaderValue::from_static("8"));
    }
    resp
}

/// Completes on SIGTERM or Ctrl-C (SIGINT).
pub async fn termination_signal() {
    let ctrl_c = async {
        if let Err(e) = tokio::signal::ctrl_c().await {
            tracing::error!("cannot listen for Ctrl-C: {e}");
            std::future::pending::<()>().await;
        }
    };
    #[cfg(unix)]
    let term = async {
        match tokio::signal::unix::signal(tokio::signal::unix::SignalKind::terminate()) {
            Ok(mut s) => {
                s.recv().await;
            }
            Err(e) => {
                tracing::error!("cannot listen for SIGTERM: {e}");
                std::future::pending::<()>().await;
            }
        }
    };
    #[cfg(not(unix))]
    let term = std::future::pending::<()>();
    tokio::select! {
        () = ctrl_c => {},
        () = term => {},
    }
}

/// Binds `config.listen`, with a clear error when the port is taken.
pub async fn bind(config: &Config) -> std::io::Result<TcpListener> {
    TcpListener::bind(config.listen).await
}
