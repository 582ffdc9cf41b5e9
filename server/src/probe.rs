//! The health probe a container runs against its own server
//! (`phytac-server health`): one `grpc.health.v1` Check, plaintext or TLS.

use std::time::Duration;

use tonic::transport::{Certificate, Channel, ClientTlsConfig, Identity};
use tonic_health::pb::{health_check_response::ServingStatus, health_client::HealthClient};

/// Where and how to probe.
#[derive(Debug, Clone)]
pub struct Probe {
    /// `host:port` of the server.
    pub addr: String,
    /// The service to ask about; empty: the server as a whole.
    pub service: String,
    /// Longest the probe may take, connection included.
    pub timeout: Duration,
    /// TLS: the CA PEM the server's certificate chains to, the name to
    /// check it against and, for mutual TLS, the probe's own certificate
    /// and key PEMs.
    pub tls: Option<ProbeTls>,
}

/// TLS settings of a probe.
#[derive(Debug, Clone)]
pub struct ProbeTls {
    /// CA certificate, PEM.
    pub ca: Vec<u8>,
    /// Server name to verify.
    pub domain: String,
    /// Client certificate and key, PEM, for a server that requires them.
    pub identity: Option<(Vec<u8>, Vec<u8>)>,
}

/// Why a probe failed.
#[derive(Debug, thiserror::Error)]
pub enum ProbeError {
    /// No connection, TLS failure or timeout.
    #[error("cannot reach {addr}: {source}")]
    Connect {
        /// The address probed.
        addr: String,
        /// What failed.
        source: tonic::transport::Error,
    },
    /// The call failed.
    #[error("health check failed: {0}")]
    Call(#[from] tonic::Status),
    /// It did not answer in time.
    #[error("no answer within {0:?}")]
    Timeout(Duration),
}

/// Asks the server's health service once; its status.
pub async fn check(probe: &Probe) -> Result<ServingStatus, ProbeError> {
    let work = async {
        let scheme = if probe.tls.is_some() { "https" } else { "http" };
        let connect_err = |source| ProbeError::Connect {
            addr: probe.addr.clone(),
            source,
        };
        let mut endpoint = Channel::from_shared(format!("{scheme}://{}", probe.addr))
            .map_err(|e| ProbeError::Call(tonic::Status::invalid_argument(e.to_string())))?
            .connect_timeout(probe.timeout);
        if let Some(tls) = &probe.tls {
            let mut config = ClientTlsConfig::new()
                .ca_certificate(Certificate::from_pem(&tls.ca))
                .domain_name(tls.domain.clone());
            if let Some((cert, key)) = &tls.identity {
                config = config.identity(Identity::from_pem(cert, key));
            }
            endpoint = endpoint.tls_config(config).map_err(connect_err)?;
        }
        let channel = endpoint.connect().await.map_err(connect_err)?;
        let answer = HealthClient::new(channel)
            .check(tonic_health::pb::HealthCheckRequest {
                service: probe.service.clone(),
            })
            .await?;
        Ok(answer.into_inner().status())
    };
    tokio::time::timeout(probe.timeout, work)
        .await
        .map_err(|_| ProbeError::Timeout(probe.timeout))?
}
