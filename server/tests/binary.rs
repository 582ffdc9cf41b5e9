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

/// With `--log-format json`, every finished call is one JSON line with its
/// method, code, latency and session; refusals past five a window per
/// method and code are counted, not logged, and the count rides on the
/// next line logged.
#[tokio::test]
async fn json_logs_have_one_line_per_call_and_sample_refusals() -> anyhow::Result<()> {
    use phytac_proto::v1 as pb;
    use std::io::BufRead;
    let mut child = Command::new(env!("CARGO_BIN_EXE_phytac-server"))
        .args([
            "--no-model",
            "--log-format",
            "json",
            "--listen",
            "127.0.0.1:0",
        ])
        .env_remove("RUST_LOG")
        .env("PHYTAC_SHUTDOWN_GRACE_S", "1")
        .stdout(Stdio::piped())
        .stderr(Stdio::null())
        .spawn()?;
    let Some(stdout) = child.stdout.take() else {
        anyhow::bail!("no stdout pipe");
    };
    let (tx, rx) = std::sync::mpsc::channel::<serde_json::Value>();
    let reader = std::thread::spawn(move || {
        for line in std::io::BufReader::new(stdout)
            .lines()
            .map_while(Result::ok)
        {
            if let Ok(v) = serde_json::from_str::<serde_json::Value>(&line) {
                let _ = tx.send(v);
            }
        }
    });
    let addr = loop {
        let v = rx.recv_timeout(Duration::from_secs(20))?;
        if let Some(a) = v.get("addr").and_then(|a| a.as_str()) {
            break a.to_string();
        }
    };
    let mut client = pb::phytac_client::PhytacClient::connect(format!("http://{addr}")).await?;
    client.get_model_info(pb::GetModelInfoRequest {}).await?;
    for _ in 0..7 {
        let refused = client
            .close_session(pb::CloseSessionRequest {
                session_id: String::new(),
            })
            .await;
        assert_eq!(
            refused.map(|_| ()).map_err(|s| s.code()),
            Err(tonic::Code::InvalidArgument)
        );
    }
    let unknown = client
        .close_session(pb::CloseSessionRequest {
            session_id: "no-such-session".into(),
        })
        .await;
    assert_eq!(
        unknown.map(|_| ()).map_err(|s| s.code()),
        Err(tonic::Code::NotFound)
    );
    let kill = Command::new("kill")
        .arg("-TERM")
        .arg(child.id().to_string())
        .status()?;
    assert!(kill.success());
    let status = child.wait()?;
    assert!(status.success(), "exit status {status:?}");
    let _ = reader.join();
    let calls: Vec<serde_json::Value> = rx
        .try_iter()
        .filter(|v| v.get("target").and_then(|t| t.as_str()) == Some("phytac::call"))
        .collect();
    let field =
        |v: &serde_json::Value, k: &str| v.get(k).and_then(|x| x.as_str()).map(str::to_string);
    let of = |method: &str, code: &str| {
        calls
            .iter()
            .filter(|v| {
                field(v, "method").as_deref() == Some(method)
                    && field(v, "code").as_deref() == Some(code)
            })
            .collect::<Vec<_>>()
    };
    let info = of("/phytac.v1.Phytac/GetModelInfo", "Ok");
    assert_eq!(info.len(), 1, "{calls:#?}");
    assert!(info[0]
        .get("ms")
        .and_then(|m| m.as_f64())
        .is_some_and(|m| m >= 0.0));
    let refused = of("/phytac.v1.Phytac/CloseSession", "InvalidArgument");
    assert_eq!(refused.len(), 5, "five of seven logged: {calls:#?}");
    assert!(field(refused[0], "message").is_some_and(|m| m.starts_with("session_id: required")));
    let not_found = of("/phytac.v1.Phytac/CloseSession", "NotFound");
    assert_eq!(not_found.len(), 1, "another code has its own budget");
    Ok(())
}
