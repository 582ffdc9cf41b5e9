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
    // The probe the image's HEALTHCHECK runs says the same, by exit code.
    let probe = |addr: &str| {
        Command::new(env!("CARGO_BIN_EXE_phytac-server"))
            .args(["health", "--addr", addr, "--timeout-s", "2"])
            .stdout(Stdio::null())
            .stderr(Stdio::null())
            .status()
    };
    assert!(probe(&addr)?.success(), "health probe of a serving server");
    assert!(!probe("127.0.0.1:1")?.success(), "health probe of nothing");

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

/// Starts `phytac-server` with `args` on a free loopback port; returns the
/// child and its address.
fn spawn_server(args: &[&str]) -> anyhow::Result<(std::process::Child, String)> {
    let mut child = Command::new(env!("CARGO_BIN_EXE_phytac-server"))
        .args(["--listen", "127.0.0.1:0"])
        .args(args)
        .env_remove("RUST_LOG")
        .env("PHYTAC_LOG_FORMAT", "text")
        .stdout(Stdio::piped())
        .stderr(Stdio::null())
        .spawn()?;
    let Some(stdout) = child.stdout.take() else {
        anyhow::bail!("no stdout pipe");
    };
    match listening_addr(stdout) {
        Ok(addr) => Ok((child, addr)),
        Err(e) => {
            let _ = child.kill();
            anyhow::bail!("server did not log its address: {e}")
        }
    }
}

/// A 100 × 175 difference image: grey with a bright disc of `radius` px.
fn imprint(radius: f64) -> Option<phytac_proto::v1::Image> {
    use phytac_proto::v1 as pb;
    let (w, h) = (100usize, 175usize);
    let mut d = vec![110u8; w * h * 3];
    for y in 0..h {
        for x in 0..w {
            if (x as f64 - 50.0).powi(2) + (y as f64 - 88.0).powi(2) < radius * radius {
                d[(y * w + x) * 3] = 170;
                d[(y * w + x) * 3 + 2] = 70;
            }
        }
    }
    Some(pb::Image {
        data: Some(pb::image::Data::Raw(pb::RawImage {
            width: w as u32,
            height: h as u32,
            channels: 3,
            data: d,
        })),
    })
}

/// The imprint's radius before the first frame, px: frames grow it by one
/// px a step toward the goal's 25, close enough that the servo's steps are
/// set by its gain and estimate, not by the step bound.
const IMPRINT_START_PX: f64 = 18.0;

/// Frames `steps` of a grasp closing on an imprint that grows with the
/// step, on one stream opened with `start`; the answers, then the stream
/// is dropped.
async fn servo_frames(
    addr: &str,
    start: phytac_proto::v1::ServoStart,
    steps: std::ops::RangeInclusive<u64>,
) -> anyhow::Result<Vec<phytac_proto::v1::ServoCommand>> {
    use phytac_proto::v1::{self as pb, servo_request::Msg};
    let mut client = pb::phytac_client::PhytacClient::connect(format!("http://{addr}")).await?;
    let (tx, rx) = tokio::sync::mpsc::channel(4);
    tx.send(pb::ServoRequest {
        msg: Some(Msg::Start(start)),
    })
    .await?;
    let mut answers = client
        .servo_step(tokio_stream::wrappers::ReceiverStream::new(rx))
        .await?
        .into_inner();
    let mut out = Vec::new();
    for step in steps {
        tx.send(pb::ServoRequest {
            msg: Some(Msg::Frame(pb::TactileFrame {
                step,
                image: imprint(IMPRINT_START_PX + step as f64),
                feedback_mm: 40.0 - 0.2 * step as f64,
                ..Default::default()
            })),
        })
        .await?;
        out.push(
            answers
                .message()
                .await?
                .ok_or_else(|| anyhow::anyhow!("stream ended at step {step}"))?,
        );
    }
    Ok(out)
}

/// Two replicas sharing a resume key: a session served by A continues on
/// B after A is killed with SIGKILL, from the token of A's last answer,
/// and B's next Δu is bit for bit what one uninterrupted session answers
/// (run on B beside it). Without the token B cannot know the session, and
/// says where to look.
#[tokio::test]
async fn a_session_resumes_on_another_replica_after_a_kill_9() -> anyhow::Result<()> {
    use phytac_proto::v1 as pb;
    let dir = std::env::temp_dir().join(format!("phytac-resume-{}", std::process::id()));
    std::fs::create_dir_all(&dir)?;
    let key = dir.join("resume.key");
    std::fs::write(
        &key,
        (0..48u8).map(|i| i.wrapping_mul(37)).collect::<Vec<_>>(),
    )?;
    let key_arg = key.to_string_lossy().to_string();
    let (mut a, addr_a) = spawn_server(&["--resume-key-file", &key_arg])?;
    let (mut b, addr_b) = spawn_server(&["--resume-key-file", &key_arg])?;
    let with_goal = || pb::ServoStart {
        goal: imprint(25.0),
        ..Default::default()
    };
    let on_a = servo_frames(&addr_a, with_goal(), 1..=5).await?;
    let last = on_a
        .last()
        .ok_or_else(|| anyhow::anyhow!("no answers"))?
        .clone();
    // About a kilobyte, as the proto says: small enough for every answer.
    assert!(!last.resume_token.is_empty() && last.resume_token.len() < 1280);
    a.kill()?;
    a.wait()?;

    let reference = servo_frames(&addr_b, with_goal(), 1..=6).await?;
    for (x, y) in on_a.iter().zip(&reference) {
        assert_eq!(
            x.delta_u_mm.to_bits(),
            y.delta_u_mm.to_bits(),
            "replicas agree frame by frame"
        );
    }
    let unknown = servo_frames(
        &addr_b,
        pb::ServoStart {
            session_id: last.session_id.clone(),
            ..Default::default()
        },
        6..=6,
    )
    .await;
    let status = unknown
        .err()
        .and_then(|e| e.downcast::<tonic::Status>().ok())
        .ok_or_else(|| anyhow::anyhow!("B knew a session it never served"))?;
    assert_eq!(status.code(), tonic::Code::NotFound);
    assert!(
        status.message().contains("resume_token"),
        "{}",
        status.message()
    );

    let resumed = servo_frames(
        &addr_b,
        pb::ServoStart {
            session_id: last.session_id.clone(),
            resume_token: last.resume_token.clone(),
            ..Default::default()
        },
        6..=6,
    )
    .await?;
    let (got, want) = (&resumed[0], &reference[5]);
    assert_eq!(got.session_id, last.session_id);
    assert_eq!(got.step, 6);
    assert_eq!(
        got.delta_u_mm.to_bits(),
        want.delta_u_mm.to_bits(),
        "{got:?} vs {want:?}"
    );
    assert_eq!(
        (got.mode, got.error.to_bits()),
        (want.mode, want.error.to_bits())
    );

    let mut tampered = last.resume_token.clone();
    let mid = tampered.len() / 2;
    tampered[mid] ^= 1;
    let refused = servo_frames(
        &addr_b,
        pb::ServoStart {
            session_id: last.session_id.clone(),
            resume_token: tampered,
            ..Default::default()
        },
        7..=7,
    )
    .await;
    let status = refused
        .err()
        .and_then(|e| e.downcast::<tonic::Status>().ok())
        .ok_or_else(|| anyhow::anyhow!("a tampered token was accepted"))?;
    assert_eq!(
        status.code(),
        tonic::Code::InvalidArgument,
        "{}",
        status.message()
    );
    let _ = b.kill();
    let _ = b.wait();
    let _ = std::fs::remove_dir_all(&dir);
    Ok(())
}
