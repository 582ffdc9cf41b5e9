//! Call deadlines that end in DEADLINE_EXCEEDED.
//!
//! tonic's own timer (the server's timeout and the caller's `grpc-timeout`)
//! reports an expired call as CANCELLED "Timeout expired", which a client
//! cannot tell from a call it cancelled itself; gRPC names
//! DEADLINE_EXCEEDED for it. [`DeadlineLayer`] keeps the deadline itself:
//! the shorter of the server's timeout and the caller's `grpc-timeout`,
//! the latter less [`CLIENT_DEADLINE_MARGIN`] so that this layer answers
//! before tonic's timer for the same header can. The call's future is
//! dropped when the deadline passes (a goal waiting in the batcher's queue
//! is then skipped). As with tonic's timer, the deadline covers a call
//! until its response starts: a stream's messages are not timed.

use std::future::Future;
use std::pin::Pin;
use std::task::{Context, Poll};
use std::time::Duration;

use tonic::codegen::http;
use tower::{Layer, Service};

/// How much earlier than the caller's `grpc-timeout` the server answers
/// DEADLINE_EXCEEDED: tonic's transport starts its own timer for the same
/// header (CANCELLED) a moment before this layer's, tokio's timer rounds
/// both up to the next millisecond, and the answer still has to reach a
/// caller whose own timer started before the request left it (2 ms was
/// measured too little on a busy machine: docs/experiments.md, stop 36).
pub const CLIENT_DEADLINE_MARGIN: Duration = Duration::from_millis(5);

/// Wraps a service with call deadlines; see the module docs.
#[derive(Debug, Clone, Copy)]
pub struct DeadlineLayer {
    server_timeout: Option<Duration>,
}

impl DeadlineLayer {
    /// `server_timeout`: the longest any call may take (`None`: only the
    /// caller's deadline applies).
    pub fn new(server_timeout: Option<Duration>) -> Self {
        Self { server_timeout }
    }
}

impl<S> Layer<S> for DeadlineLayer {
    type Service = Deadline<S>;

    fn layer(&self, inner: S) -> Self::Service {
        Deadline {
            inner,
            server_timeout: self.server_timeout,
        }
    }
}

/// The service [`DeadlineLayer`] builds.
#[derive(Debug, Clone)]
pub struct Deadline<S> {
    inner: S,
    server_timeout: Option<Duration>,
}

impl<S, B> Service<http::Request<B>> for Deadline<S>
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
        let client = parse_grpc_timeout(req.headers().get("grpc-timeout"))
            .map(|d| d.saturating_sub(CLIENT_DEADLINE_MARGIN));
        let (limit, whose) = match (client, self.server_timeout) {
            (Some(c), Some(s)) if s < c => (Some(s), "server's"),
            (Some(c), _) => (Some(c), "call's"),
            (None, Some(s)) => (Some(s), "server's"),
            (None, None) => (None, ""),
        };
        let path = req.uri().path().to_string();
        let fut = self.inner.call(req);
        Box::pin(async move {
            let Some(limit) = limit else {
                return fut.await;
            };
            match tokio::time::timeout(limit, fut).await {
                Ok(result) => result,
                Err(_) => {
                    tracing::info!(method = %path, limit_ms = limit.as_secs_f64() * 1e3, "deadline exceeded");
                    Ok(tonic::Status::deadline_exceeded(format!(
                        "{path}: the {whose} deadline of {:.0} ms passed before the answer",
                        limit.as_secs_f64() * 1e3
                    ))
                    .into_http())
                }
            }
        })
    }
}

/// The `grpc-timeout` header's duration (gRPC over HTTP/2: at most 8
/// digits and a unit, H M S m u n); `None` when absent or malformed, as
/// tonic treats it.
pub fn parse_grpc_timeout(value: Option<&http::HeaderValue>) -> Option<Duration> {
    parse_grpc_timeout_str(value?.to_str().ok()?)
}

/// [`parse_grpc_timeout`] of the header's text.
pub fn parse_grpc_timeout_str(text: &str) -> Option<Duration> {
    if text.len() < 2 || text.len() > 9 {
        return None;
    }
    let (digits, unit) = text.split_at(text.len() - 1);
    if !digits.bytes().all(|b| b.is_ascii_digit()) {
        return None;
    }
    let n: u64 = digits.parse().ok()?;
    Some(match unit {
        "H" => Duration::from_secs(n.checked_mul(3600)?),
        "M" => Duration::from_secs(n.checked_mul(60)?),
        "S" => Duration::from_secs(n),
        "m" => Duration::from_millis(n),
        "u" => Duration::from_micros(n),
        "n" => Duration::from_nanos(n),
        _ => return None,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    fn parse(s: &str) -> Option<Duration> {
        parse_grpc_timeout(Some(&http::HeaderValue::from_str(s).expect("header")))
    }

    /// The units of the gRPC over HTTP/2 spec; more than 8 digits, no
    /// unit, a sign or an unknown unit are malformed.
    #[test]
    fn grpc_timeout_headers_parse_as_the_spec_writes_them() {
        assert_eq!(parse("1H"), Some(Duration::from_secs(3600)));
        assert_eq!(parse("2M"), Some(Duration::from_secs(120)));
        assert_eq!(parse("3S"), Some(Duration::from_secs(3)));
        assert_eq!(parse("250m"), Some(Duration::from_millis(250)));
        assert_eq!(parse("99999999u"), Some(Duration::from_micros(99_999_999)));
        assert_eq!(parse("7n"), Some(Duration::from_nanos(7)));
        for bad in ["", "m", "123456789m", "-5m", "5x", "5", "1.5S"] {
            assert_eq!(parse(bad), None, "{bad:?}");
        }
        assert_eq!(parse_grpc_timeout(None), None);
    }
}
