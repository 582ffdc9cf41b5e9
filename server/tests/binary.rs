//! The `phytac-server` binary with no arguments but a port: it serves
//! health SERVING, reports NOT_SERVING on SIGTERM and exits 0.

use std::{
    process::{Command, Stdio},
    time::{Duration, Instant},
};

use tonic_health::pb::{
    health_check_response::ServingStatus, health_client::HealthClient, HealthCheckRequest,
};

fn free_port() -> u16 {
    std::net::TcpListener::bind("127.0.0.1:0")
        .and_then(|l| l.local_addr())
        .map(|a| a.port())
        .expect("a free loopback port")
}

#[tokio::test]
async fn serves_health_and_exits_zero_on_sigterm() -> anyhow::Result<()> {
    let port = free_port();
    let mut child = Command::new(env!("CARGO_BIN_EXE_phytac-server"))
        .env("PHYTAC_LISTEN", format!("127.0.0.1:{port}"))
        // An open health watch never ends by itself: it is cut at the grace.
        .env("PHYTAC_SHUTDOWN_GRACE_S", "2")
        .stdout(Stdio::null())
        .stderr(Stdio::null())
        .spawn()?;
    let url = format!("http://127.0.0.1:{port}");
    let start = Instant::now();
    let channel = loop {
        match tonic::transport::Channel::from_shared(url.clone())?
            .connect()
            .await
        {
            Ok(c) => break c,
            Err(e) if start.elapsed() > Duration::from_secs(20) => {
                let _ = child.kill();
                anyhow::bail!("server did not start: {e}");
            }
            Err(_) => tokio::time::sleep(Duration::from_millis(50)).await,
        }
    };
    let mut health = HealthClient::new(channel);
    let status = health
        .check(HealthCheckRequest {
            service: String::new(),
        })
        .await?
        .into_inner()
        .status;
    assert_eq!(status, ServingStatus::Serving as i32);

    // Watch the phytac service's health, then ask the server to stop: the
    // watch must see NOT_SERVING before the process exits.
    let mut watch = health
        .watch(HealthCheckRequest {
            service: "phytac.v1.Phytac".into(),
        })
        .await?
        .into_inner();
    let first = watch.message().await?.map(|m| m.status);
    assert_eq!(first, Some(ServingStatus::Serving as i32));
    let kill = Command::new("kill")
        .arg("-TERM")
        .arg(child.id().to_string())
        .status()?;
    assert!(kill.success());
    let next = tokio::time::timeout(Duration::from_secs(10), watch.message()).await??;
    assert_eq!(
        next.map(|m| m.status),
        Some(ServingStatus::NotServing as i32)
    );
    // The open watch stream is drained within the grace time; then exit 0.
    let deadline = Instant::now() + Duration::from_secs(30);
    let code = loop {
        if let Some(status) = child.try_wait()? {
            break status;
        }
        if Instant::now() > deadline {
            let _ = child.kill();
            anyhow::bail!("server did not exit after SIGTERM");
        }
        tokio::time::sleep(Duration::from_millis(50)).await;
    };
    assert!(code.success(), "exit status {code:?}");
    Ok(())
}

#[test]
fn a_missing_or_corrupt_weights_file_stops_the_start_naming_it() -> anyhow::Result<()> {
    let dir = std::env::temp_dir().join(format!("phytac-bad-weights-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir)?;
    let run = |dir: &std::path::Path| -> anyhow::Result<(bool, String)> {
        let out = Command::new(env!("CARGO_BIN_EXE_phytac-server"))
            .env("PHYTAC_LISTEN", format!("127.0.0.1:{}", free_port()))
            .env("PHYTAC_WEIGHTS_DIR", dir)
            .output()?;
        Ok((
            out.status.success(),
            String::from_utf8_lossy(&out.stderr).into_owned(),
        ))
    };
    // Empty folder: the config file is missing.
    let (ok, err) = run(&dir)?;
    assert!(!ok, "started without weights");
    assert!(
        err.contains("phy_ldm.json") && err.contains("missing"),
        "{err}"
    );
    // A config that is not JSON.
    std::fs::write(dir.join("phy_ldm.json"), b"{ not json")?;
    let (ok, err) = run(&dir)?;
    assert!(!ok);
    assert!(
        err.contains("phy_ldm.json") && err.contains("corrupt"),
        "{err}"
    );
    let _ = std::fs::remove_dir_all(&dir);
    Ok(())
}
