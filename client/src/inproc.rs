//! An in-process phytac server on a loopback port, for commands run without
//! `--server` and for end-to-end tests.

use std::net::SocketAddr;

use phytac_server::Config;
use tokio::{sync::oneshot, task::JoinHandle};

/// A server running on this process's runtime. Dropping it without
/// [`InProcessServer::shutdown`] aborts it.
pub struct InProcessServer {
    addr: SocketAddr,
    metrics_addr: Option<SocketAddr>,
    stop: Option<oneshot::Sender<()>>,
    task: Option<JoinHandle<Result<(), phytac_server::ServeError>>>,
}

impl InProcessServer {
    /// Binds 127.0.0.1 on a free port and serves with `config` (its `listen`
    /// is ignored; a set `metrics_listen` serves the metrics on another
    /// free loopback port, [`Self::metrics_addr`]).
    /// Fails when the goal model's weights cannot be loaded.
    pub async fn start(mut config: Config) -> Result<Self, phytac_server::ServeError> {
        let service = phytac_server::build_service(&config)?;
        let metrics_addr = match config.metrics_listen.take() {
            Some(_) => Some(
                phytac_server::metrics::spawn(
                    SocketAddr::from(([127, 0, 0, 1], 0)),
                    service.metrics().clone(),
                    service.sessions().clone(),
                )
                .await
                .map_err(phytac_server::ServeError::Bind)?
                .0,
            ),
            None => None,
        };
        let listener = tokio::net::TcpListener::bind("127.0.0.1:0")
            .await
            .map_err(phytac_server::ServeError::Bind)?;
        let addr = listener
            .local_addr()
            .map_err(phytac_server::ServeError::Bind)?;
        let (tx, rx) = oneshot::channel::<()>();
        let task = tokio::spawn(async move {
            phytac_server::serve_with(service, &config, listener, async {
                let _ = rx.await;
            })
            .await
        });
        Ok(Self {
            addr,
            metrics_addr,
            stop: Some(tx),
            task: Some(task),
        })
    }

    /// Starts with the default configuration.
    pub async fn start_default() -> Result<Self, phytac_server::ServeError> {
        Self::start(Config::with_listen(SocketAddr::from(([127, 0, 0, 1], 0)))).await
    }

    /// The bound address.
    pub fn addr(&self) -> SocketAddr {
        self.addr
    }

    /// Where the metrics are served, when the config asked for them.
    pub fn metrics_addr(&self) -> Option<SocketAddr> {
        self.metrics_addr
    }

    /// `http://addr`, for a tonic client.
    pub fn url(&self) -> String {
        format!("http://{}", self.addr)
    }

    /// Requests shutdown and waits for the server to drain and stop.
    pub async fn shutdown(mut self) -> anyhow::Result<()> {
        if let Some(tx) = self.stop.take() {
            let _ = tx.send(());
        }
        if let Some(task) = self.task.take() {
            task.await??;
        }
        Ok(())
    }
}

impl Drop for InProcessServer {
    fn drop(&mut self) {
        if let Some(task) = self.task.take() {
            task.abort();
        }
    }
}
