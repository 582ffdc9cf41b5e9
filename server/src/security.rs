//! Who may call: TLS through rustls (tonic's `tls-ring`), optionally mutual
//! (clients must present a certificate signed by the configured CA), and a
//! bearer token for sites that want a shared secret without a PKI.
//!
//! The token guards every service but `grpc.health.v1.Health`, which a
//! load balancer's or kubelet's probe must reach without it. It is
//! compared in time independent of where it differs, and never logged or
//! echoed.

use std::future::Future;
use std::path::{Path, PathBuf};
use std::pin::Pin;
use std::sync::Arc;
use std::task::{Context, Poll};

use tonic::codegen::http;
use tonic::transport::{Certificate, Identity, ServerTlsConfig};
use tower::{Layer, Service};

/// PEM files of the server's TLS.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct TlsFiles {
    /// The server's certificate chain.
    pub cert: PathBuf,
    /// Its private key.
    pub key: PathBuf,
    /// When set, mutual TLS: clients must present a certificate this CA
    /// signed, or the handshake fails.
    pub client_ca: Option<PathBuf>,
}

/// Why the TLS configuration could not be built.
#[derive(Debug, thiserror::Error)]
pub enum TlsError {
    /// A PEM file could not be read.
    #[error("{}: {source}", path.display())]
    Read {
        /// The file.
        path: PathBuf,
        /// The I/O error.
        source: std::io::Error,
    },
}

fn read(path: &Path) -> Result<Vec<u8>, TlsError> {
    std::fs::read(path).map_err(|source| TlsError::Read {
        path: path.to_path_buf(),
        source,
    })
}

/// tonic's TLS configuration from the PEM files. Reads them once; a bad
/// PEM is reported when the server starts (tonic parses it then).
pub fn server_tls_config(files: &TlsFiles) -> Result<ServerTlsConfig, TlsError> {
    let identity = Identity::from_pem(read(&files.cert)?, read(&files.key)?);
    let mut config = ServerTlsConfig::new().identity(identity);
    if let Some(ca) = &files.client_ca {
        config = config.client_ca_root(Certificate::from_pem(read(ca)?));
    }
    Ok(config)
}

/// The gRPC path prefix the token never guards.
pub const UNGUARDED_PREFIX: &str = "/grpc.health.v1.Health/";

/// Requires `authorization: Bearer <token>` on every call but health's.
#[derive(Clone)]
pub struct BearerAuthLayer {
    token: Option<Arc<[u8]>>,
}

impl BearerAuthLayer {
    /// `None`: every call passes.
    pub fn new(token: Option<&str>) -> Self {
        Self {
            token: token.map(|t| Arc::from(t.as_bytes())),
        }
    }
}

impl<S> Layer<S> for BearerAuthLayer {
    type Service = BearerAuth<S>;

    fn layer(&self, inner: S) -> Self::Service {
        BearerAuth {
            inner,
            token: self.token.clone(),
        }
    }
}

/// The service [`BearerAuthLayer`] builds.
#[derive(Clone)]
pub struct BearerAuth<S> {
    inner: S,
    token: Option<Arc<[u8]>>,
}

/// Equality of two byte strings in time that depends only on their
/// lengths, not on where they first differ.
fn same_secret(a: &[u8], b: &[u8]) -> bool {
    if a.len() != b.len() {
        return false;
    }
    a.iter().zip(b).fold(0u8, |acc, (x, y)| acc | (x ^ y)) == 0
}

/// Whether `headers` carry `authorization: Bearer <token>`.
fn authorized(headers: &http::HeaderMap, token: &[u8]) -> bool {
    headers
        .get(http::header::AUTHORIZATION)
        .map(|v| v.as_bytes())
        .and_then(|v| v.strip_prefix(b"Bearer "))
        .is_some_and(|sent| same_secret(sent, token))
}

impl<S, B> Service<http::Request<B>> for BearerAuth<S>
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
        let allowed = match &self.token {
            None => true,
            Some(token) => {
                req.uri().path().starts_with(UNGUARDED_PREFIX) || authorized(req.headers(), token)
            }
        };
        if allowed {
            Box::pin(self.inner.call(req))
        } else {
            Box::pin(async {
                Ok(tonic::Status::unauthenticated(
                    "missing or wrong bearer token: send the metadata `authorization: Bearer <token>`",
                )
                .into_http())
            })
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn only_the_exact_bearer_token_passes() {
        let mut h = http::HeaderMap::new();
        assert!(!authorized(&h, b"s3cret"), "no header");
        for (value, ok) in [
            ("Bearer s3cret", true),
            ("Bearer s3cre", false),
            ("Bearer s3cret2", false),
            ("Bearer S3cret", false),
            ("bearer s3cret", false),
            ("s3cret", false),
            ("Basic s3cret", false),
        ] {
            h.insert(
                http::header::AUTHORIZATION,
                http::HeaderValue::from_static(value),
            );
            assert_eq!(authorized(&h, b"s3cret"), ok, "{value}");
        }
    }
}
