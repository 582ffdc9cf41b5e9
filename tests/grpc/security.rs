//! TLS, mutual TLS and the bearer token over real gRPC, with certificates
//! made at test time: a client with the right CA, certificate or token is
//! served; one without them, or with a certificate from another CA, or
//! with a wrong token, is refused; health stays reachable without the
//! token, for probes.

use phytac_client::inproc::InProcessServer;
use phytac_proto::v1::{self as pb, phytac_client::PhytacClient};
use rcgen::{BasicConstraints, CertificateParams, IsCa, KeyPair};
use tonic::transport::{Certificate, Channel, ClientTlsConfig, Identity};

use super::common::assert_serving;

/// A certificate and its key, PEM.
struct Pem {
    cert: String,
    key: String,
}

/// A CA, a server certificate for `localhost` and 127.0.0.1 and a client
/// certificate, both signed by the CA; and a client certificate from
/// another CA.
struct Pki {
    ca_cert: String,
    server: Pem,
    client: Pem,
    rogue_client: Pem,
}

fn ca() -> anyhow::Result<(rcgen::Certificate, KeyPair)> {
    let key = KeyPair::generate()?;
    let mut params = CertificateParams::new(Vec::<String>::new())?;
    params.is_ca = IsCa::Ca(BasicConstraints::Unconstrained);
    Ok((params.self_signed(&key)?, key))
}

fn leaf(names: &[&str], ca: &rcgen::Certificate, ca_key: &KeyPair) -> anyhow::Result<Pem> {
    let key = KeyPair::generate()?;
    let params = CertificateParams::new(names.iter().map(|n| n.to_string()).collect::<Vec<_>>())?;
    let cert = params.signed_by(&key, ca, ca_key)?;
    Ok(Pem {
        cert: cert.pem(),
        key: key.serialize_pem(),
    })
}

fn pki() -> anyhow::Result<Pki> {
    let (ca_cert, ca_key) = ca()?;
    let (other, other_key) = ca()?;
    Ok(Pki {
        server: leaf(&["localhost", "127.0.0.1"], &ca_cert, &ca_key)?,
        client: leaf(&["robot-7"], &ca_cert, &ca_key)?,
        rogue_client: leaf(&["robot-7"], &other, &other_key)?,
        ca_cert: ca_cert.pem(),
    })
}

/// Writes the server's PEM files into a fresh folder.
fn write_server_files(
    pki: &Pki,
    mutual: bool,
) -> anyhow::Result<phytac_server::security::TlsFiles> {
    let dir = std::env::temp_dir().join(format!(
        "phytac-tls-{}-{}",
        std::process::id(),
        rand::random::<u64>()
    ));
    std::fs::create_dir_all(&dir)?;
    let write = |name: &str, text: &str| -> anyhow::Result<std::path::PathBuf> {
        let path = dir.join(name);
        std::fs::write(&path, text)?;
        Ok(path)
    };
    Ok(phytac_server::security::TlsFiles {
        cert: write("server.pem", &pki.server.cert)?,
        key: write("server.key", &pki.server.key)?,
        client_ca: if mutual {
            Some(write("ca.pem", &pki.ca_cert)?)
        } else {
            None
        },
    })
}

async fn start(
    tls: Option<phytac_server::security::TlsFiles>,
    token: Option<&str>,
) -> anyhow::Result<InProcessServer> {
    let mut config = phytac_server::Config::with_listen(([127, 0, 0, 1], 0).into());
    config.no_model = true;
    config.tls = tls;
    config.auth_token = token.map(str::to_string);
    Ok(InProcessServer::start(config).await?)
}

/// A TLS channel trusting `ca`, presenting `identity` when given.
async fn tls_channel(
    server: &InProcessServer,
    ca: &str,
    identity: Option<&Pem>,
) -> anyhow::Result<Channel> {
    let mut tls = ClientTlsConfig::new()
        .ca_certificate(Certificate::from_pem(ca))
        .domain_name("localhost");
    if let Some(id) = identity {
        tls = tls.identity(Identity::from_pem(&id.cert, &id.key));
    }
    Ok(Channel::from_shared(format!("https://{}", server.addr()))?
        .tls_config(tls)?
        .connect_lazy())
}

async fn model_info(channel: Channel) -> Result<pb::ModelInfo, tonic::Status> {
    PhytacClient::new(channel)
        .get_model_info(pb::GetModelInfoRequest {})
        .await
        .map(tonic::Response::into_inner)
}

#[tokio::test]
async fn mutual_tls_serves_the_ca_s_clients_and_refuses_the_rest() -> anyhow::Result<()> {
    let pki = pki()?;
    let server = start(Some(write_server_files(&pki, true)?), None).await?;

    let served = model_info(tls_channel(&server, &pki.ca_cert, Some(&pki.client)).await?).await;
    assert!(served.is_ok(), "the CA's client: {served:?}");

    for (who, identity) in [
        ("no certificate", None),
        ("another CA's", Some(&pki.rogue_client)),
    ] {
        let refused = model_info(tls_channel(&server, &pki.ca_cert, identity).await?).await;
        assert!(refused.is_err(), "{who}: served {refused:?}");
    }
    let plaintext = Channel::from_shared(server.url())?.connect_lazy();
    assert!(
        model_info(plaintext).await.is_err(),
        "plaintext to a TLS port"
    );

    // A client that does not trust the server's CA refuses the server.
    let (other_ca, _) = ca()?;
    let untrusted =
        model_info(tls_channel(&server, &other_ca.pem(), Some(&pki.client)).await?).await;
    assert!(
        untrusted.is_err(),
        "a server outside the client's trust: {untrusted:?}"
    );

    let again = model_info(tls_channel(&server, &pki.ca_cert, Some(&pki.client)).await?).await;
    assert!(again.is_ok(), "the server keeps serving: {again:?}");
    server.shutdown().await
}

#[tokio::test]
async fn tls_without_client_certificates_serves_any_client_that_trusts_it() -> anyhow::Result<()> {
    let pki = pki()?;
    let server = start(Some(write_server_files(&pki, false)?), None).await?;
    let served = model_info(tls_channel(&server, &pki.ca_cert, None).await?).await;
    assert!(served.is_ok(), "{served:?}");
    server.shutdown().await
}

#[tokio::test]
async fn the_bearer_token_guards_every_service_but_health() -> anyhow::Result<()> {
    let server = start(None, Some("s3cret-token")).await?;
    let channel = Channel::from_shared(server.url())?.connect().await?;
    let with_token = |token: Option<&'static str>| {
        PhytacClient::with_interceptor(channel.clone(), move |mut req: tonic::Request<()>| {
            if let Some(t) = token {
                let value = format!("Bearer {t}")
                    .parse()
                    .map_err(|_| tonic::Status::internal("bad header"))?;
                req.metadata_mut().insert("authorization", value);
            }
            Ok(req)
        })
    };
    for token in [
        None,
        Some("wrong"),
        Some("s3cret-toke"),
        Some("s3cret-token "),
    ] {
        let refused = with_token(token)
            .get_model_info(pb::GetModelInfoRequest {})
            .await;
        let status = refused
            .err()
            .ok_or_else(|| anyhow::anyhow!("{token:?} served"))?;
        assert_eq!(status.code(), tonic::Code::Unauthenticated, "{token:?}");
        assert!(
            !status.message().contains("s3cret"),
            "never echoes: {}",
            status.message()
        );
    }
    let served = with_token(Some("s3cret-token"))
        .get_model_info(pb::GetModelInfoRequest {})
        .await?;
    assert!(!served.get_ref().loaded);
    assert_serving(channel.clone()).await?;
    server.shutdown().await
}
