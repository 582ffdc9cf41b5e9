//! One log line per finished call: method, gRPC code, latency, peer and
//! session, written when the call's response ends (a stream's when the
//! stream ends), whatever ended it.
//!
//! [`CallLogLayer`] wraps every service. It reads the code where gRPC puts
//! it: the headers of a trailers-only answer (a refusal), else the
//! trailers after the last message. A call whose response never finished
//! (the client reset the stream, the server drained it at shutdown) is
//! logged as CANCELLED. Handlers name the session a call served through
//! [`CallSession`], an extension of the request.
//!
//! OK calls are logged at info. Refusals are sampled: per method and code,
//! the first [`REFUSALS_LOGGED_PER_WINDOW`] of each
//! [`REFUSAL_WINDOW`] are logged at info, the rest only counted, and the
//! count is written with the next one logged, so that a client hammering
//! the server with bad calls cannot flood the log.

use std::collections::HashMap;
use std::future::Future;
use std::pin::Pin;
use std::sync::{Arc, Mutex, OnceLock};
use std::task::{Context, Poll};
use std::time::{Duration, Instant};

use tonic::codegen::http;
use tower::{Layer, Service};

use crate::metrics::Metrics;

/// Refusals of one method and code logged per window.
pub const REFUSALS_LOGGED_PER_WINDOW: u32 = 5;

/// The window of refusal sampling.
pub const REFUSAL_WINDOW: Duration = Duration::from_secs(10);

/// The session a call served, set by its handler (an extension of the
/// request, cheap to clone).
#[derive(Debug, Clone, Default)]
pub struct CallSession(Arc<OnceLock<String>>);

impl CallSession {
    /// Records the call's session (its first 128 bytes: the longest id
    /// the server accepts); the first one set wins.
    pub fn set(&self, id: &str) {
        let mut end = id.len().min(crate::servo::sessions::MAX_SESSION_ID_BYTES);
        while !id.is_char_boundary(end) {
            end -= 1;
        }
        let _ = self.0.set(id[..end].to_string());
    }

    /// The session of the request's call, if the call log runs (it is
    /// absent in handlers called without the layer, as in unit tests).
    pub fn of<T>(request: &tonic::Request<T>) -> Option<&CallSession> {
        request.extensions().get::<CallSession>()
    }
}

/// Refusal counts by (method, code) within the current window.
#[derive(Debug, Default)]
struct Sampler {
    windows: HashMap<(String, i32), (Instant, u32, u64)>,
}

impl Sampler {
    /// Whether to log this refusal, and how many were left unlogged since
    /// the last one logged.
    fn admit(&mut self, method: &str, code: i32, now: Instant) -> (bool, u64) {
        let entry = self
            .windows
            .entry((method.to_string(), code))
            .or_insert((now, 0, 0));
        if now.duration_since(entry.0) >= REFUSAL_WINDOW {
            entry.0 = now;
            entry.1 = 0;
        }
        if entry.1 < REFUSALS_LOGGED_PER_WINDOW {
            entry.1 += 1;
            let skipped = std::mem::take(&mut entry.2);
            (true, skipped)
        } else {
            entry.2 += 1;
            (false, 0)
        }
    }
}

/// Adds the call log and the per-call metrics to a service; see the
/// module docs.
#[derive(Clone)]
pub struct CallLogLayer {
    sampler: Arc<Mutex<Sampler>>,
    metrics: Arc<Metrics>,
}

impl CallLogLayer {
    /// A call log with its own refusal sampler, counting into `metrics`.
    pub fn new(metrics: Arc<Metrics>) -> Self {
        Self {
            sampler: Arc::default(),
            metrics,
        }
    }
}

impl<S> Layer<S> for CallLogLayer {
    type Service = CallLog<S>;

    fn layer(&self, inner: S) -> Self::Service {
        CallLog {
            inner,
            sampler: self.sampler.clone(),
            metrics: self.metrics.clone(),
        }
    }
}

/// The service [`CallLogLayer`] builds.
#[derive(Clone)]
pub struct CallLog<S> {
    inner: S,
    sampler: Arc<Mutex<Sampler>>,
    metrics: Arc<Metrics>,
}

/// What is known of a call until it ends; logs it when dropped.
struct Record {
    method: String,
    peer: Option<std::net::SocketAddr>,
    start: Instant,
    session: CallSession,
    code: Option<i32>,
    message: String,
    sampler: Arc<Mutex<Sampler>>,
    metrics: Arc<Metrics>,
}

impl Record {
    fn read_status(&mut self, headers: &http::HeaderMap) {
        if let Some(code) = headers
            .get("grpc-status")
            .and_then(|v| v.to_str().ok())
            .and_then(|v| v.parse::<i32>().ok())
        {
            self.code = Some(code);
            self.message = headers
                .get("grpc-message")
                .and_then(|v| v.to_str().ok())
                .map(percent_decode)
                .unwrap_or_default();
        }
    }
}

impl Drop for Record {
    fn drop(&mut self) {
        let code = self.code.unwrap_or(tonic::Code::Cancelled as i32);
        let name = format!("{:?}", tonic::Code::from_i32(code));
        let elapsed = self.start.elapsed();
        self.metrics.record_call(&self.method, &name, elapsed);
        let ms = elapsed.as_secs_f64() * 1e3;
        let session = self.session.0.get().map(String::as_str).unwrap_or("");
        let peer = self.peer.map(|p| p.to_string()).unwrap_or_default();
        if code == 0 {
            tracing::info!(target: "phytac::call", method = %self.method, code = %name, ms, session, peer, "call");
            return;
        }
        let (log, skipped) = match self.sampler.lock() {
            Ok(mut s) => s.admit(&self.method, code, Instant::now()),
            Err(_) => (true, 0),
        };
        if log {
            let message: String = self.message.chars().take(256).collect();
            tracing::info!(target: "phytac::call", method = %self.method, code = %name, ms, session, peer, message, unlogged_since_last = skipped, "call refused");
        }
    }
}

/// Decodes the `%XX` escapes of a `grpc-message` header.
fn percent_decode(s: &str) -> String {
    let bytes = s.as_bytes();
    let mut out = Vec::with_capacity(bytes.len());
    let mut i = 0;
    while i < bytes.len() {
        if bytes[i] == b'%' && i + 2 < bytes.len() {
            let hex = std::str::from_utf8(&bytes[i + 1..i + 3]).ok();
            if let Some(b) = hex.and_then(|h| u8::from_str_radix(h, 16).ok()) {
                out.push(b);
                i += 3;
                continue;
            }
        }
        out.push(bytes[i]);
        i += 1;
    }
    String::from_utf8_lossy(&out).into_owned()
}

impl<S, B> Service<http::Request<B>> for CallLog<S>
where
    S: Service<http::Request<B>, Response = http::Response<tonic::body::Body>>,
    S::Error: Into<tower::BoxError>,
    S::Future: Send + 'static,
{
    type Response = S::Response;
    type Error = S::Error;
    type Future = Pin<Box<dyn Future<Output = Result<Self::Response, Self::Error>> + Send>>;

    fn poll_ready(&mut self, cx: &mut Context<'_>) -> Poll<Result<(), Self::Error>> {
        self.inner.poll_ready(cx)
    }

    fn call(&mut self, mut req: http::Request<B>) -> Self::Future {
        let session = CallSession::default();
        req.extensions_mut().insert(session.clone());
        let ext = req.extensions();
        let peer = ext
            .get::<tonic::transport::server::TcpConnectInfo>()
            .or_else(|| {
                ext.get::<tonic::transport::server::TlsConnectInfo<
                    tonic::transport::server::TcpConnectInfo,
                >>()
                .map(|t| t.get_ref())
            })
            .and_then(|c| c.remote_addr());
        let mut record = Record {
            method: req.uri().path().to_string(),
            peer,
            start: Instant::now(),
            session,
            code: None,
            message: String::new(),
            sampler: self.sampler.clone(),
            metrics: self.metrics.clone(),
        };
        let fut = self.inner.call(req);
        Box::pin(async move {
            // An inner layer's error (the load shedder's "overloaded") is
            // answered here with its status, so that it is logged as what
            // the client sees.
            let resp = match fut.await {
                Ok(resp) => resp,
                Err(e) => tonic::Status::from_error(e.into()).into_http(),
            };
            record.read_status(resp.headers());
            if record.code.is_some() {
                // Trailers-only: the call ends with these headers.
                return Ok(resp);
            }
            let (parts, body) = resp.into_parts();
            let body = tonic::body::Body::new(LoggedBody {
                inner: body,
                record,
            });
            Ok(http::Response::from_parts(parts, body))
        })
    }
}

/// A response body that reads the call's status from its trailers; its
/// record logs the call when the body is dropped.
struct LoggedBody {
    inner: tonic::body::Body,
    record: Record,
}

impl http_body::Body for LoggedBody {
    type Data = bytes::Bytes;
    type Error = tonic::Status;

    fn poll_frame(
        mut self: Pin<&mut Self>,
        cx: &mut Context<'_>,
    ) -> Poll<Option<Result<http_body::Frame<Self::Data>, Self::Error>>> {
        let polled = Pin::new(&mut self.inner).poll_frame(cx);
        if let Poll::Ready(Some(Ok(frame))) = &polled {
            if let Some(trailers) = frame.trailers_ref() {
                self.record.read_status(trailers);
            }
        }
        polled
    }

    fn is_end_stream(&self) -> bool {
        self.inner.is_end_stream()
    }

    fn size_hint(&self) -> http_body::SizeHint {
        self.inner.size_hint()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Per method and code, five refusals a window are logged; the sixth
    /// onwards only counted, and the count rides on the next one logged.
    #[test]
    fn refusals_are_sampled_per_method_and_code() {
        let mut s = Sampler::default();
        let t0 = Instant::now();
        let admitted: Vec<bool> = (0..8).map(|_| s.admit("/a", 3, t0).0).collect();
        assert_eq!(
            admitted,
            [true, true, true, true, true, false, false, false]
        );
        assert_eq!(
            s.admit("/a", 5, t0),
            (true, 0),
            "another code has its own budget"
        );
        assert_eq!(s.admit("/b", 3, t0), (true, 0), "another method too");
        assert_eq!(
            s.admit("/a", 3, t0 + REFUSAL_WINDOW),
            (true, 3),
            "a new window"
        );
    }

    #[test]
    fn grpc_messages_are_percent_decoded() {
        assert_eq!(percent_decode("mass_g%3A%200%20g"), "mass_g: 0 g");
        assert_eq!(percent_decode("100%"), "100%");
        assert_eq!(percent_decode("%zz"), "%zz");
    }
}
