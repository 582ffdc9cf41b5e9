//! Load shedding: at most `--max-concurrent-calls` calls being answered at
//! once across all connections; past it a call is refused at once with
//! RESOURCE_EXHAUSTED rather than queued. Health checks are never shed:
//! a kubelet that cannot probe a busy pod would restart it, turning
//! overload into an outage.
//!
//! A call holds its slot until its answer starts (for a stream, until the
//! stream is set up), as tower's concurrency limit does.

use std::future::Future;
use std::pin::Pin;
use std::sync::Arc;
use std::task::{Context, Poll};

use tokio::sync::Semaphore;
use tonic::codegen::http;
use tower::{Layer, Service};

use crate::security::UNGUARDED_PREFIX;

/// Bounds the calls in flight; see the module docs.
#[derive(Clone)]
pub struct AdmissionLayer {
    slots: Arc<Semaphore>,
    limit: usize,
}

impl AdmissionLayer {
    /// At most `limit` calls at once (at least one).
    pub fn new(limit: usize) -> Self {
        let limit = limit.max(1);
        Self {
            slots: Arc::new(Semaphore::new(limit)),
            limit,
        }
    }
}

impl<S> Layer<S> for AdmissionLayer {
    type Service = Admission<S>;

    fn layer(&self, inner: S) -> Self::Service {
        Admission {
            inner,
            slots: self.slots.clone(),
            limit: self.limit,
        }
    }
}

/// The service [`AdmissionLayer`] builds.
#[derive(Clone)]
pub struct Admission<S> {
    inner: S,
    slots: Arc<Semaphore>,
    limit: usize,
}

impl<S, B> Service<http::Request<B>> for Admission<S>
where
    S: Service<http::Request<B>, Response = http::Response<tonic::body::Body>>,
    S::Future: Send + 'static,
{
    type Response = S::Response;
    type Error = S::Error;
    type Future = Pin<Box<dyn Future<Output = Result<Self::Response, Self::Error>> + Send>>;

    fn poll_ready(&mut self, cx: &mut Context<'_>) -> Poll<Result<(), Self::Error>> {
        self.inner.poll_ready(cx)
    }

    fn call(&mut self, req: http::Request<B>) -> Self::Future {
        if req.uri().path().starts_with(UNGUARDED_PREFIX) {
            return Box::pin(self.inner.call(req));
        }
        match self.slots.clone().try_acquire_owned() {
            Ok(slot) => {
                let fut = self.inner.call(req);
                Box::pin(async move {
                    let answer = fut.await;
                    drop(slot);
                    answer
                })
            }
            Err(_) => {
                let limit = self.limit;
                Box::pin(async move {
                    Ok(tonic::Status::resource_exhausted(format!(
                        "server busy: {limit} calls in flight (--max-concurrent-calls); retry with backoff"
                    ))
                    .into_http())
                })
            }
        }
    }
}
