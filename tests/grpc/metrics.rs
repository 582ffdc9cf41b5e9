//! The Prometheus endpoint against what a client did: calls by method and
//! code, servo frames, goal batch rows, live and streaming sessions, and
//! the weight files' hashes as GetModelInfo reports them, each count
//! checked against the test's own tally.

use phytac_client::inproc::InProcessServer;
use phytac_e2e::imprint as image;
use phytac_proto::v1::{self as pb, phytac_client::PhytacClient, servo_request::Msg};
use tokio::io::{AsyncReadExt, AsyncWriteExt};
use tokio::sync::mpsc;
use tokio_stream::wrappers::ReceiverStream;

/// `GET /metrics` over plain HTTP/1.0: the content type and the body.
async fn scrape(addr: std::net::SocketAddr) -> anyhow::Result<(String, String)> {
    let mut conn = tokio::net::TcpStream::connect(addr).await?;
    conn.write_all(b"GET /metrics HTTP/1.0\r\nHost: test\r\n\r\n")
        .await?;
    let mut raw = String::new();
    conn.read_to_string(&mut raw).await?;
    let (head, body) = raw
        .split_once("\r\n\r\n")
        .ok_or_else(|| anyhow::anyhow!("no HTTP header end in {raw:?}"))?;
    anyhow::ensure!(
        head.starts_with("HTTP/1.0 200") || head.starts_with("HTTP/1.1 200"),
        "{head}"
    );
    let content_type = head
        .lines()
        .find_map(|l| l.strip_prefix("content-type: "))
        .unwrap_or_default()
        .to_string();
    Ok((content_type, body.to_string()))
}

/// A default server with its metrics on a loopback port, and that port.
async fn server_with_metrics() -> anyhow::Result<(InProcessServer, std::net::SocketAddr)> {
    let mut config = phytac_server::Config::with_listen(([127, 0, 0, 1], 0).into());
    config.metrics_listen = Some(([127, 0, 0, 1], 0).into());
    let server = InProcessServer::start(config).await?;
    let metrics = server
        .metrics_addr()
        .ok_or_else(|| anyhow::anyhow!("no metrics address"))?;
    Ok((server, metrics))
}

/// The value of the series `name{labels}` (labels as written, in order).
fn sample(text: &str, series: &str) -> Option<f64> {
    text.lines()
        .find_map(|l| l.strip_prefix(series)?.strip_prefix(' '))
        .and_then(|v| v.split_whitespace().next()?.parse().ok())
}

fn calls(text: &str, method: &str, code: &str) -> f64 {
    sample(
        text,
        &format!("phytac_calls_total{{method=\"/phytac.v1.Phytac/{method}\",code=\"{code}\"}}"),
    )
    .unwrap_or(0.0)
}

#[tokio::test]
async fn metrics_count_what_the_clients_did() -> anyhow::Result<()> {
    let (server, metrics) = server_with_metrics().await?;
    let mut client = PhytacClient::connect(server.url()).await?;

    let good_rank = phytac_client::rank::mesh_request(
        &phytac_client::mesh::Mesh::cuboid(20.0, 15.0, 30.0),
        pb::SamplerOptions::default(),
        None,
    );
    for _ in 0..3 {
        client.rank_grasps(good_rank.clone()).await?;
    }
    for _ in 0..2 {
        let refused = client.rank_grasps(pb::RankGraspsRequest::default()).await;
        assert_eq!(
            refused.err().map(|s| s.code()),
            Some(tonic::Code::InvalidArgument)
        );
    }
    let goal = pb::PredictTactileGoalRequest {
        first_contact: image(15.0),
        contact_depth: image(20.0),
        mass_g: 40.0,
        ddim_steps: Some(2),
        samples: Some(1),
        ..Default::default()
    };
    for _ in 0..2 {
        client.predict_tactile_goal(goal.clone()).await?;
    }
    let refused = client
        .predict_tactile_goal(pb::PredictTactileGoalRequest {
            mass_g: -1.0,
            ..goal.clone()
        })
        .await;
    assert_eq!(
        refused.err().map(|s| s.code()),
        Some(tonic::Code::InvalidArgument)
    );

    let (tx, rx) = mpsc::channel(4);
    tx.send(pb::ServoRequest {
        msg: Some(Msg::Start(pb::ServoStart {
            goal: image(25.0),
            ..Default::default()
        })),
    })
    .await?;
    let mut answers = client
        .servo_step(ReceiverStream::new(rx))
        .await?
        .into_inner();
    for step in 1..=5u64 {
        tx.send(pb::ServoRequest {
            msg: Some(Msg::Frame(pb::TactileFrame {
                step,
                image: image(5.0 + step as f64),
                feedback_mm: 40.0,
                ..Default::default()
            })),
        })
        .await?;
        answers
            .message()
            .await?
            .ok_or_else(|| anyhow::anyhow!("no answer"))?;
    }
    let (content_type, during) = scrape(metrics).await?;
    assert!(
        content_type.starts_with("application/openmetrics-text"),
        "{content_type}"
    );
    assert_eq!(sample(&during, "phytac_sessions_live"), Some(1.0));
    assert_eq!(sample(&during, "phytac_sessions_streaming"), Some(1.0));
    drop((tx, answers));
    let info = client
        .get_model_info(pb::GetModelInfoRequest {})
        .await?
        .into_inner();

    // The stream's own line is written when it ends.
    let mut after = String::new();
    for _ in 0..100 {
        after = scrape(metrics).await?.1;
        if calls(&after, "ServoStep", "Ok") + calls(&after, "ServoStep", "Cancelled") >= 1.0 {
            break;
        }
        tokio::time::sleep(std::time::Duration::from_millis(20)).await;
    }
    assert_eq!(calls(&after, "RankGrasps", "Ok"), 3.0, "{after}");
    assert_eq!(calls(&after, "RankGrasps", "InvalidArgument"), 2.0);
    assert_eq!(calls(&after, "PredictTactileGoal", "Ok"), 2.0);
    assert_eq!(calls(&after, "PredictTactileGoal", "InvalidArgument"), 1.0);
    assert_eq!(calls(&after, "GetModelInfo", "Ok"), 1.0);
    assert_eq!(
        calls(&after, "ServoStep", "Ok") + calls(&after, "ServoStep", "Cancelled"),
        1.0
    );
    assert_eq!(
        sample(
            &after,
            "phytac_call_duration_seconds_count{method=\"/phytac.v1.Phytac/RankGrasps\"}"
        ),
        Some(5.0)
    );
    assert_eq!(
        sample(&after, "phytac_servo_frame_duration_seconds_count"),
        Some(5.0)
    );
    assert_eq!(
        sample(&after, "phytac_goal_batch_rows_sum"),
        Some(2.0),
        "one row each"
    );
    assert_eq!(sample(&after, "phytac_goal_queue_depth"), Some(0.0));
    assert_eq!(sample(&after, "phytac_sessions_streaming"), Some(0.0));
    assert!(
        sample(&after, "phytac_compute_busy_seconds_total{work=\"servo\"}")
            .is_some_and(|s| s > 0.0)
    );
    assert!(after.contains(&format!(
        "phytac_build_info{{version=\"{}\"}} 1",
        info.server_version
    )));
    assert!(!info.weights.is_empty());
    for f in &info.weights {
        let series = format!(
            "phytac_weight_file{{name=\"{}\",sha256=\"{}\",bytes=\"{}\"}}",
            f.name, f.sha256, f.bytes
        );
        assert_eq!(sample(&after, &series), Some(1.0), "{series}");
    }
    server.shutdown().await
}

/// `phytac-client load` and the metrics agree: scraped during the run the
/// server shows the load's streams; after it, the frames and calls it
/// counted are the ones the load command reports, code by code.
#[tokio::test]
async fn metrics_scraped_during_a_load_run_agree_with_its_report() -> anyhow::Result<()> {
    use phytac_client::load::{self, Encoding, FrameSource, LoadConfig};
    let (server, metrics) = server_with_metrics().await?;
    let channel = tonic::transport::Channel::from_shared(server.url())?
        .connect()
        .await?;
    let cfg = LoadConfig {
        servo_sessions: 3,
        rate_hz: 40.0,
        encoding: Encoding::Png,
        size: Some((100, 175)),
        frames: FrameSource::Synthetic,
        goal_clients: 0,
        goal_samples: None,
        rank_clients: 1,
        duration: std::time::Duration::from_millis(1500),
        warmup: std::time::Duration::ZERO,
        server_pid: Some(std::process::id()),
    };
    let run = tokio::spawn(load::run(vec![channel], cfg));
    tokio::time::sleep(std::time::Duration::from_millis(800)).await;
    let during = scrape(metrics).await?.1;
    assert_eq!(
        sample(&during, "phytac_sessions_streaming"),
        Some(3.0),
        "{during}"
    );
    let report = run.await??;
    let servo = &report.rpcs["ServoStep"];
    let rank = &report.rpcs["RankGrasps"];
    assert!(
        servo.errors.is_empty() && rank.errors.is_empty(),
        "{report:?}"
    );
    // 3 sessions × 40 Hz × 1.5 s, less the start-up.
    assert!(servo.ok > 120, "{servo:?}");
    let mut after = String::new();
    for _ in 0..100 {
        after = scrape(metrics).await?.1;
        if sample(&after, "phytac_sessions_streaming") == Some(0.0) {
            break;
        }
        tokio::time::sleep(std::time::Duration::from_millis(20)).await;
    }
    assert_eq!(
        sample(&after, "phytac_servo_frame_duration_seconds_count"),
        Some(servo.ok as f64),
        "frames answered"
    );
    assert_eq!(calls(&after, "RankGrasps", "Ok"), rank.ok as f64);
    assert_eq!(
        calls(&after, "ServoStep", "Ok") + calls(&after, "ServoStep", "Cancelled"),
        3.0,
        "one stream per session"
    );
    let print = load::format_report(&report);
    assert!(
        print.contains("ServoStep") && print.contains("p99 ms"),
        "{print}"
    );
    server.shutdown().await
}
