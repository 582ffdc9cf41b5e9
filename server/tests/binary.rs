//! The `phytac-server` binary with no arguments but a port: it serves
//! health SERVING, reports NOT_SERVING on SIGTERM and exits 0.

use std::{
    process::{Command, Stdio},
    time::{Duration, Instant},
};

use tonic_health::pb::{
    health_check_response::ServingStatus, health_client::HealthClient, HealthCheckRequest,
};

/// The address the server logs on its "listening" line (it binds port 0,
/// so no other process can hold the port between a pick and the bind).
/// The rest of its stdout is drained on a thread so that logging never
/// blocks it.
fn listening_addr(stdout: std::process::ChildStdout) -> anyhow::Result<String> {
    use std::io::BufRead;
    let (tx, rx) = std::sync::mpsc::channel();
    std::thread::spawn(move || {
        for line in std::io::BufReader::new(stdout)
            .lines()
            .map_while(Result::ok)
        {
            if line.contains("listening") {
                if let Some(addr) = line
                    .split_whitespace()
                    .find_map(|w| w.strip_prefix("addr="))
                {
                    let _ = tx.send(addr.to_string());
                }
            }
        }
    });
    Ok(rx.recv_timeout(Duration::from_secs(20))?)
}

#[tokio::test]
async fn serves_health_and_exits_zero_on_sigterm() -> anyhow::Result<()> {
    let mut child = Command::new(env!("CARGO_BIN_EXE_phytac-server"))
        .env("PHYTAC_LISTEN", "127.0.0.1:0")
        .env("RUST_LOG", "info")
        // An open health watch never ends by itself: it is cut at the grace.
        .env("PHYTAC_SHUTDOWN_GRACE_S", "2")
        .stdout(Stdio::piped())
        .stderr(Stdio::null())
        .spawn()?;
    let Some(stdout) = child.stdout.take() else {
        anyhow::bail!("no stdout pipe");
    };
    let addr = match listening_addr(stdout) {
        Ok(a) => a,
        Err(e) => {
            let _ = child.kill();
            anyhow::bail!("server did not log its address: {e}");
        }
    };
    let url = format!("http://{addr}");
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
            .env("PHYTAC_LISTEN", "127.0.0.1:0")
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
