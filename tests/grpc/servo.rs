//! ServoStep over real gRPC on loopback with the shipped weights: a closed
//! grasp on the simulator reaching HOLD at a force the simulator judges,
//! reconnecting to a session, and every bad input the issue names —
//! unknown session, bad frames, NaN feedback, out-of-order steps, a second
//! stream, a client that disconnects — each followed by a call that shows
//! the server and the session still serve.

use std::time::Duration;

use phytac_client::episode::{run_episode, EpisodeConfig, GoalSource};
use phytac_client::inproc::InProcessServer;
use phytac_client::sim::objects::library;
use phytac_client::sim::trial::Scene;
use phytac_e2e::{imprint as frame_image, server_and_client};

use super::common::{open, Stream};
use phytac_proto::v1::{self as pb, image::Data, phytac_client::PhytacClient, servo_request::Msg};
use rand::SeedableRng;
use tonic::{transport::Channel, Code};

fn start_with_goal() -> pb::ServoRequest {
    pb::ServoRequest {
        msg: Some(Msg::Start(pb::ServoStart {
            goal: frame_image(25.0),
            ..Default::default()
        })),
    }
}

fn start_session(id: &str) -> pb::ServoRequest {
    pb::ServoRequest {
        msg: Some(Msg::Start(pb::ServoStart {
            session_id: id.into(),
            ..Default::default()
        })),
    }
}

fn frame(step: u64, image: Option<pb::Image>, feedback_mm: f64) -> pb::ServoRequest {
    pb::ServoRequest {
        msg: Some(Msg::Frame(pb::TactileFrame {
            step,
            image,
            feedback_mm,
            ..Default::default()
        })),
    }
}

async fn live_sessions(client: &mut PhytacClient<Channel>) -> anyhow::Result<(u32, u32)> {
    let info = client
        .get_model_info(pb::GetModelInfoRequest {})
        .await?
        .into_inner();
    Ok((info.live_sessions, info.streaming_sessions))
}

/// The library's object `name`, ready to grasp.
fn scene(name: &str) -> anyhow::Result<Scene> {
    let spec = library()
        .into_iter()
        .find(|o| o.name == name)
        .ok_or_else(|| anyhow::anyhow!("{name} not in the library"))?;
    Ok(Scene::new(spec)?)
}

/// Asserts that the grasp `r` reached HOLD within the 80 frames with its
/// force ratio F/F_slip inside `band` before the lift (the servo's
/// precision; the lift's anticipatory tightening adds to it after).
fn assert_held_in_band(
    r: &phytac_client::episode::EpisodeResult,
    name: &str,
    band: std::ops::RangeInclusive<f64>,
) -> anyhow::Result<()> {
    let held = r
        .frames_to_hold
        .ok_or_else(|| anyhow::anyhow!("{name}: never reached HOLD: {:?}", r.reason))?;
    assert!(held <= 80, "{name}: HOLD after {held} frames");
    let ratio = r.hold_force_n / r.slip_force_n;
    assert!(
        band.contains(&ratio),
        "{name}: force at HOLD {:.3} N is {ratio:.2}·F_slip",
        r.hold_force_n,
    );
    Ok(())
}

#[tokio::test]
async fn oracle_goal_grasps_reach_hold_at_a_stable_force() -> anyhow::Result<()> {
    // The simulator judges: the servo must stop inside the band around the
    // true 1.1·F_slip imprint and the lift must hold the object. One object
    // per category, fixed seeds.
    let (server, mut client) = server_and_client().await?;
    let cfg = EpisodeConfig {
        goal: GoalSource::Oracle,
        ..EpisodeConfig::default()
    };
    for name in ["Apple", "Carrot", "Egg", "HammerHandle"] {
        let scene = scene(name)?;
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(3);
        let r = run_episode(&mut client, &scene, &cfg, &mut rng, 3).await?;
        assert_held_in_band(&r, name, 0.95..=1.4)?;
        assert!(r.outcome.success, "{name}: dropped in the lift");
        // The servo closed from first contact (Δu < 0 overall) and never
        // stepped past its bound.
        assert!(r.frames.iter().all(|f| f.delta_u_mm.abs() <= 0.2 + 1e-9));
        assert!(r.frames.iter().map(|f| f.delta_u_mm).sum::<f64>() < 0.0);
        // Every answer carries e itself, one value per control latent, and
        // D is its norm.
        for f in &r.frames {
            assert_eq!(f.error_vector.len(), 3, "{name}: e has the 3 latents");
            let norm = f.error_vector.iter().map(|v| v * v).sum::<f64>().sqrt();
            assert!(
                (norm - f.error).abs() <= 1e-9 * (1.0 + f.error),
                "{name}: D {} ≠ ‖e‖ {norm}",
                f.error
            );
        }
    }
    assert_eq!(live_sessions(&mut client).await?, (0, 0));
    server.shutdown().await
}

#[tokio::test]
async fn the_true_goal_through_the_vae_is_held_on_a_fruit() -> anyhow::Result<()> {
    // A perfect diffusion model would return the true goal as the VAE
    // decodes it; on a fruit's smooth imprint the servo still holds it,
    // inside the force band.
    let (server, mut client) = server_and_client().await?;
    let dir = phytac_server::Config::with_listen(std::net::SocketAddr::from(([127, 0, 0, 1], 0)))
        .weights_dir;
    let model = phytac_models::phy_ldm::PhyLdm::load(&dir, &candle_core::Device::Cpu)?;
    let (w, h) = (
        model.config.image_width as u32,
        model.config.image_height as u32,
    );
    let cfg = EpisodeConfig {
        goal: GoalSource::OracleThroughVae(std::sync::Arc::new(model)),
        ..EpisodeConfig::default()
    };
    let scene = scene("Apple")?;
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(3);
    let r = run_episode(&mut client, &scene, &cfg, &mut rng, 3).await?;
    let goal = &r.images[1];
    assert_eq!(
        (goal.width, goal.height),
        (w, h),
        "the goal at the model's resolution"
    );
    assert_held_in_band(&r, "Apple through the VAE", 1.0..=1.3)?;
    assert!(
        r.outcome.stable,
        "Apple through the VAE: not stable in the lift"
    );
    assert_eq!(live_sessions(&mut client).await?, (0, 0));
    server.shutdown().await
}

#[tokio::test]
async fn a_goal_refreshed_mid_servo_waits_its_latency_and_leaves_no_session() -> anyhow::Result<()>
{
    // D ≤ ∞ at the first servo frame: the goal is predicted again from that
    // frame at once, on a new session, while the gripper holds still.
    let (server, mut client) = server_and_client().await?;
    let cfg = EpisodeConfig {
        refresh_goal_below: Some(f64::INFINITY),
        ..EpisodeConfig::default()
    };
    let scene = scene("Apple")?;
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(3);
    let r = run_episode(&mut client, &scene, &cfg, &mut rng, 3).await?;
    let (at, ms) = r
        .refreshed
        .ok_or_else(|| anyhow::anyhow!("the goal was never refreshed"))?;
    assert_eq!(at, 1, "refreshed at the first frame in SERVO");
    assert!(ms > 0.0);
    // The prediction's latency, in 40 Hz frames, is skipped in the step
    // indices: the frame budget counts the wait.
    let waited = (ms / 25.0).ceil() as u64;
    assert!(r.frames.len() >= 2, "{} frames", r.frames.len());
    assert_eq!(r.frames[1].step, 1 + waited + 1);
    assert!(r.frames.windows(2).all(|w| w[1].step > w[0].step));
    // Only one refresh, and both sessions are closed.
    assert_eq!(live_sessions(&mut client).await?, (0, 0));
    server.shutdown().await
}

#[tokio::test]
async fn sessions_survive_a_dropped_stream_and_refuse_a_second_one() -> anyhow::Result<()> {
    let (server, mut client) = server_and_client().await?;
    let mut s = open(&mut client, start_with_goal()).await?;
    let c1 = s.send(frame(1, frame_image(5.0), 40.0)).await?;
    let id = c1.session_id.clone();
    assert_eq!(id.len(), 32);
    assert_eq!(c1.step, 1);
    // A smaller imprint than the goal's: the servo closes (Δu < 0).
    assert_eq!(c1.mode, pb::ServoMode::Servo as i32);
    assert!(c1.delta_u_mm < 0.0, "{c1:?}");
    let c2 = s.send(frame(2, frame_image(6.0), 39.9)).await?;
    assert_eq!(c2.session_id, id);

    // A second stream on the same session is refused, the first goes on.
    let second = open(&mut client, start_session(&id)).await;
    assert_eq!(
        second.err().map(|e| e.code()),
        Some(Code::FailedPrecondition)
    );
    let c3 = s.send(frame(3, frame_image(7.0), 39.8)).await?;
    assert_eq!(c3.step, 3);

    // The client disconnects mid-stream: the session stays.
    drop(s);
    let mut waited = 0;
    while live_sessions(&mut client).await? != (1, 0) && waited < 100 {
        tokio::time::sleep(Duration::from_millis(20)).await;
        waited += 1;
    }
    assert_eq!(live_sessions(&mut client).await?, (1, 0));

    // Reconnecting continues: step indices must keep increasing.
    let mut s = open(&mut client, start_session(&id)).await?;
    let replay = s.send(frame(3, frame_image(7.0), 39.8)).await;
    let e = replay
        .err()
        .ok_or_else(|| anyhow::anyhow!("a replayed step was accepted"))?;
    assert_eq!(e.code(), Code::InvalidArgument);
    assert!(e.message().contains("frame.step"), "{}", e.message());
    let mut s = open(&mut client, start_session(&id)).await?;
    let c4 = s.send(frame(4, frame_image(8.0), 39.7)).await?;
    assert_eq!((c4.step, c4.session_id.as_str()), (4, id.as_str()));
    drop(s);

    let closed = client
        .close_session(pb::CloseSessionRequest {
            session_id: id.clone(),
        })
        .await?
        .into_inner();
    assert_eq!(closed.frames, 4);
    let gone = open(&mut client, start_session(&id)).await;
    assert_eq!(gone.err().map(|e| e.code()), Some(Code::NotFound));
    assert_eq!(live_sessions(&mut client).await?, (0, 0));
    server.shutdown().await
}

/// A reconnecting controller takes its session over from a stream the
/// server still holds: that stream ends with ABORTED after its frame, and
/// the new one continues from its state (the step order included).
#[tokio::test]
async fn a_new_stream_takes_a_session_over_from_the_old_one() -> anyhow::Result<()> {
    let (server, mut client) = server_and_client().await?;
    let mut old = open(&mut client, start_with_goal()).await?;
    let c1 = old.send(frame(1, frame_image(5.0), 40.0)).await?;
    old.send(frame(2, frame_image(6.0), 39.9)).await?;
    let id = c1.session_id.clone();
    let take_over = pb::ServoRequest {
        msg: Some(Msg::Start(pb::ServoStart {
            session_id: id.clone(),
            take_over: true,
            ..Default::default()
        })),
    };
    let mut new = open(&mut client, take_over).await?;
    let ended = old.next().await;
    let status = ended
        .err()
        .ok_or_else(|| anyhow::anyhow!("the old stream went on"))?;
    assert_eq!(status.code(), Code::Aborted, "{}", status.message());
    assert!(
        status.message().contains("taken over"),
        "{}",
        status.message()
    );
    let replay = new.send(frame(2, frame_image(6.0), 39.9)).await;
    assert_eq!(
        replay.err().map(|e| e.code()),
        Some(Code::InvalidArgument),
        "the step order came along"
    );
    let mut new = open(
        &mut client,
        pb::ServoRequest {
            msg: Some(Msg::Start(pb::ServoStart {
                session_id: id.clone(),
                take_over: true,
                ..Default::default()
            })),
        },
    )
    .await?;
    let c3 = new.send(frame(3, frame_image(7.0), 39.8)).await?;
    assert_eq!((c3.step, c3.session_id.as_str()), (3, id.as_str()));
    assert_eq!(live_sessions(&mut client).await?, (1, 1));
    drop(new);
    server.shutdown().await
}

/// Moves bytes from `from` to `to` until either side closes, holding them
/// (and both sockets) while `frozen` is set.
async fn pump(
    mut from: tokio::net::tcp::OwnedReadHalf,
    mut to: tokio::net::tcp::OwnedWriteHalf,
    frozen: std::sync::Arc<std::sync::atomic::AtomicBool>,
) {
    use tokio::io::{AsyncReadExt, AsyncWriteExt};
    let mut buf = vec![0u8; 64 << 10];
    while let Ok(n) = from.read(&mut buf).await {
        while frozen.load(std::sync::atomic::Ordering::Acquire) {
            tokio::time::sleep(Duration::from_millis(20)).await;
        }
        if n == 0 || to.write_all(&buf[..n]).await.is_err() {
            break;
        }
    }
}

/// A loopback TCP relay to `target` that can freeze: it stops moving bytes
/// both ways but keeps every socket open, as a client that lost power or
/// its network looks to the server.
async fn freezable_relay(
    target: std::net::SocketAddr,
) -> anyhow::Result<(String, std::sync::Arc<std::sync::atomic::AtomicBool>)> {
    let listener = tokio::net::TcpListener::bind("127.0.0.1:0").await?;
    let url = format!("http://{}", listener.local_addr()?);
    let frozen = std::sync::Arc::new(std::sync::atomic::AtomicBool::new(false));
    let flag = frozen.clone();
    tokio::spawn(async move {
        while let Ok((client, _)) = listener.accept().await {
            let Ok(server) = tokio::net::TcpStream::connect(target).await else {
                return;
            };
            let (client_rx, client_tx) = client.into_split();
            let (server_rx, server_tx) = server.into_split();
            tokio::spawn(pump(client_rx, server_tx, flag.clone()));
            tokio::spawn(pump(server_rx, client_tx, flag.clone()));
        }
    });
    Ok((url, frozen))
}

/// A client that vanishes without closing its connection frees its stream
/// within the HTTP/2 keepalive's interval plus timeout, not at the session
/// TTL: the session is detached with its state and a new stream resumes
/// it at the next step.
#[tokio::test]
async fn a_vanished_client_frees_its_stream_within_the_keepalive() -> anyhow::Result<()> {
    let mut config = phytac_server::Config::with_listen(([127, 0, 0, 1], 0).into());
    config.keepalive_interval_s = 0.3;
    config.keepalive_timeout_s = 0.3;
    let server = InProcessServer::start(config).await?;
    let (relay, frozen) = freezable_relay(server.addr()).await?;
    let mut through_relay = PhytacClient::connect(relay).await?;
    let mut direct = PhytacClient::connect(server.url()).await?;
    let mut s = open(&mut through_relay, start_with_goal()).await?;
    let c1 = s.send(frame(1, frame_image(5.0), 40.0)).await?;
    assert_eq!(live_sessions(&mut direct).await?, (1, 1));
    frozen.store(true, std::sync::atomic::Ordering::Release);
    let t0 = std::time::Instant::now();
    while live_sessions(&mut direct).await? != (1, 0) && t0.elapsed() < Duration::from_secs(20) {
        tokio::time::sleep(Duration::from_millis(50)).await;
    }
    let freed_after = t0.elapsed();
    assert_eq!(
        live_sessions(&mut direct).await?,
        (1, 0),
        "stream never freed"
    );
    // PING after 0.3 s idle, closed 0.3 s later; allow for the pings'
    // timer granularity and a busy machine.
    assert!(freed_after < Duration::from_secs(5), "{freed_after:?}");
    let mut resumed = open(&mut direct, start_session(&c1.session_id)).await?;
    let c2 = resumed.send(frame(2, frame_image(6.0), 39.9)).await?;
    assert_eq!((c2.step, c2.session_id), (2, c1.session_id));
    drop((s, resumed));
    server.shutdown().await
}

#[tokio::test]
async fn bad_starts_and_frames_are_invalid_argument_and_the_session_goes_on() -> anyhow::Result<()>
{
    let (server, mut client) = server_and_client().await?;
    let expect = |r: Result<pb::ServoCommand, tonic::Status>, code: Code, needle: &str| {
        let e = r.err().unwrap_or_else(|| tonic::Status::ok("accepted"));
        assert_eq!(e.code(), code, "{needle}: {}", e.message());
        assert!(e.message().contains(needle), "{needle}: {}", e.message());
    };
    let expect_open = |r: Result<Stream, tonic::Status>, code: Code, needle: &str| {
        let e = r.err().unwrap_or_else(|| tonic::Status::ok("accepted"));
        assert_eq!(e.code(), code, "{needle}: {}", e.message());
        assert!(e.message().contains(needle), "{needle}: {}", e.message());
    };

    // Bad starts.
    expect_open(
        open(&mut client, start_session("0123")).await,
        Code::NotFound,
        "0123",
    );
    // An id longer than any id could be is refused by its length and not
    // echoed: the status stays far below a client's 16 KiB metadata limit.
    let long = "x".repeat(20_000);
    let refused = open(&mut client, start_session(&long)).await;
    assert!(refused
        .as_ref()
        .err()
        .is_some_and(|e| e.message().len() < 300));
    expect_open(refused, Code::InvalidArgument, "20000 bytes");
    let closed = client
        .close_session(pb::CloseSessionRequest { session_id: long })
        .await
        .map(drop)
        .err();
    assert_eq!(
        closed.as_ref().map(|e| e.code()),
        Some(Code::InvalidArgument)
    );
    assert!(closed.is_some_and(|e| e.message().len() < 300));
    expect_open(
        open(&mut client, frame(1, frame_image(5.0), 40.0)).await,
        Code::InvalidArgument,
        "ServoStart",
    );
    expect_open(
        open(&mut client, pb::ServoRequest { msg: None }).await,
        Code::InvalidArgument,
        "msg",
    );
    expect_open(
        open(
            &mut client,
            pb::ServoRequest {
                msg: Some(Msg::Start(pb::ServoStart::default())),
            },
        )
        .await,
        Code::InvalidArgument,
        "start.goal",
    );
    expect_open(
        open(
            &mut client,
            pb::ServoRequest {
                msg: Some(Msg::Start(pb::ServoStart {
                    goal: frame_image(20.0),
                    options: Some(pb::ServoOptions {
                        max_step_mm: Some(f64::NAN),
                        ..Default::default()
                    }),
                    ..Default::default()
                })),
            },
        )
        .await,
        Code::InvalidArgument,
        "start.options.max_step_mm",
    );
    let lift_options: Vec<(pb::ServoOptions, &str)> = vec![
        (
            pb::ServoOptions {
                lift_policy: 7,
                ..Default::default()
            },
            "start.options.lift_policy",
        ),
        (
            pb::ServoOptions {
                lift_margin: Some(1.5),
                ..Default::default()
            },
            "start.options.lift_margin",
        ),
        (
            pb::ServoOptions {
                lift_margin_kept: Some(f64::NAN),
                ..Default::default()
            },
            "start.options.lift_margin_kept",
        ),
        (
            pb::ServoOptions {
                tighten_ratio: Some(0.0),
                ..Default::default()
            },
            "start.options.tighten_ratio",
        ),
        (
            pb::ServoOptions {
                max_force_ratio: Some(1.5),
                max_lift_force_ratio: Some(1.2),
                ..Default::default()
            },
            "start.options.max_lift_force_ratio",
        ),
        (
            pb::ServoOptions {
                max_force_n: Some(0.0),
                ..Default::default()
            },
            "start.options.max_force_n",
        ),
        (
            pb::ServoOptions {
                max_force_n: Some(f64::INFINITY),
                ..Default::default()
            },
            "start.options.max_force_n",
        ),
        (
            pb::ServoOptions {
                max_tightenings: Some(21),
                ..Default::default()
            },
            "start.options.max_tightenings",
        ),
        (
            pb::ServoOptions {
                pad: Some(pb::PadGeometry {
                    width_mm: 20.0,
                    height_mm: f64::NAN,
                }),
                ..Default::default()
            },
            "start.options.pad.height_mm",
        ),
    ];
    for (options, needle) in lift_options {
        expect_open(
            open(
                &mut client,
                pb::ServoRequest {
                    msg: Some(Msg::Start(pb::ServoStart {
                        goal: frame_image(20.0),
                        options: Some(options),
                        ..Default::default()
                    })),
                },
            )
            .await,
            Code::InvalidArgument,
            needle,
        );
    }

    // Bad frames: each ends its stream; the session then continues.
    let mut s = open(&mut client, start_with_goal()).await?;
    let first = s.send(frame(1, frame_image(5.0), 40.0)).await?;
    let id = first.session_id;
    let raw = |w: u32, h: u32, channels: u32, len: usize| {
        Some(pb::Image {
            data: Some(Data::Raw(pb::RawImage {
                width: w,
                height: h,
                channels,
                data: vec![110; len],
            })),
        })
    };
    let encoded = |bytes: Vec<u8>| {
        Some(pb::Image {
            data: Some(Data::Encoded(bytes)),
        })
    };
    let mut corrupt_png = vec![0x89, b'P', b'N', b'G', 13, 10, 26, 10];
    corrupt_png.extend_from_slice(&[0; 40]);
    let cases: Vec<(pb::ServoRequest, &str)> = vec![
        (frame(2, raw(100, 175, 3, 100), 40.0), "frame.image"),
        (frame(2, raw(100, 175, 4, 100 * 175 * 4), 40.0), "channels"),
        (frame(2, raw(0, 0, 3, 0), 40.0), "frame.image"),
        (frame(2, raw(5000, 5000, 3, 0), 40.0), "exceeds"),
        (frame(2, encoded(corrupt_png), 40.0), "frame.image"),
        (
            frame(2, encoded(b"GIF89a....".to_vec()), 40.0),
            "frame.image",
        ),
        (frame(2, None, 40.0), "frame.image: required"),
        (frame(2, frame_image(5.0), f64::NAN), "frame.feedback_mm"),
        (
            frame(2, frame_image(5.0), f64::INFINITY),
            "frame.feedback_mm",
        ),
        (frame(1, frame_image(5.0), 40.0), "frame.step"),
        (start_session(&id), "one ServoStart"),
    ];
    for (msg, needle) in cases {
        expect(s.send(msg).await, Code::InvalidArgument, needle);
        s = open(&mut client, start_session(&id)).await?;
    }
    // The session kept the state of its last good frame: step 2 is next.
    let ok = s.send(frame(2, frame_image(6.0), 39.9)).await?;
    assert_eq!(ok.step, 2);
    drop(s);
    client
        .close_session(pb::CloseSessionRequest { session_id: id })
        .await?;
    assert_eq!(live_sessions(&mut client).await?, (0, 0));
    server.shutdown().await
}

#[tokio::test]
async fn session_cap_ttl_and_churn_leave_no_session_behind() -> anyhow::Result<()> {
    let mut config =
        phytac_server::Config::with_listen(std::net::SocketAddr::from(([127, 0, 0, 1], 0)));
    config.max_sessions = 4;
    config.session_ttl_s = 1.0;
    let server = InProcessServer::start(config).await?;
    let mut client = PhytacClient::connect(server.url()).await?;

    // Fill the table with sessions whose clients disconnected.
    let mut ids = Vec::new();
    for step in 1..=4 {
        let mut s = open(&mut client, start_with_goal()).await?;
        ids.push(
            s.send(frame(step, frame_image(5.0), 40.0))
                .await?
                .session_id,
        );
    }
    let full = open(&mut client, start_with_goal()).await;
    assert_eq!(full.err().map(|e| e.code()), Some(Code::ResourceExhausted));
    for id in &ids {
        client
            .close_session(pb::CloseSessionRequest {
                session_id: id.clone(),
            })
            .await?;
    }
    assert_eq!(live_sessions(&mut client).await?.0, 0);

    // Heavy churn: 60 sessions opened, served, disconnected and closed.
    for round in 0..60u64 {
        let mut s = open(&mut client, start_with_goal()).await?;
        let c = s.send(frame(round + 1, frame_image(5.0), 40.0)).await?;
        drop(s);
        client
            .close_session(pb::CloseSessionRequest {
                session_id: c.session_id,
            })
            .await?;
    }
    assert_eq!(live_sessions(&mut client).await?.0, 0);

    // Abandoned sessions expire after the TTL; the count returns to zero.
    let mut abandoned = Vec::new();
    for _ in 0..3 {
        let mut s = open(&mut client, start_with_goal()).await?;
        abandoned.push(s.send(frame(1, frame_image(5.0), 40.0)).await?.session_id);
    }
    assert_eq!(live_sessions(&mut client).await?.0, 3);
    let mut waited = 0;
    while live_sessions(&mut client).await? != (0, 0) && waited < 100 {
        tokio::time::sleep(Duration::from_millis(50)).await;
        waited += 1;
    }
    assert_eq!(live_sessions(&mut client).await?, (0, 0));
    for id in abandoned {
        let gone = open(&mut client, start_session(&id)).await;
        assert_eq!(gone.err().map(|e| e.code()), Some(Code::NotFound));
    }
    // And the server still serves.
    let mut s = open(&mut client, start_with_goal()).await?;
    assert_eq!(s.send(frame(1, frame_image(5.0), 40.0)).await?.step, 1);
    drop(s);
    server.shutdown().await
}

#[tokio::test]
async fn the_demo_writes_its_frames_goal_and_plot() -> anyhow::Result<()> {
    let (server, mut client) = server_and_client().await?;
    let out = std::env::temp_dir().join(format!("phytac-demo-{}", std::process::id()));
    let r =
        phytac_client::demo::demo(&mut client, "Carrot", 2, EpisodeConfig::default(), &out).await?;
    assert!(!r.frames.is_empty());
    assert_eq!(r.frame_images.len(), r.frames.len());
    for f in [
        "first_contact.png",
        "goal.png",
        "final.png",
        "servo.csv",
        "d_curve.svg",
    ] {
        assert!(out.join(f).is_file(), "{f} missing");
    }
    assert!(out.join("frames").join("1.png").is_file());
    let csv = std::fs::read_to_string(out.join("servo.csv"))?;
    assert_eq!(csv.lines().count(), r.frames.len() + 1);
    // The goal is the model's 32 × 56 image; frames are the sensor's.
    assert_eq!((r.images[1].width, r.images[1].height), (32, 56));
    assert_eq!((r.images[0].width, r.images[0].height), (100, 175));
    let _ = std::fs::remove_dir_all(&out);
    assert_eq!(live_sessions(&mut client).await?, (0, 0));
    server.shutdown().await
}

/// A 100 × 175 frame with a disc imprint of radius 25 px moved `up_px`
/// toward the fingertip (up the image): the lift's shear, as the pad sees
/// it.
fn moved_imprint(up_px: f64) -> Option<pb::Image> {
    let (w, h) = (100usize, 175usize);
    let mut d = vec![110u8; w * h * 3];
    for y in 0..h {
        for x in 0..w {
            let r = (x as f64 - 50.0).hypot(y as f64 - (88.0 - up_px));
            // A soft rim, so that a sub-pixel move shows.
            let v = (25.0 - r).clamp(0.0, 2.0) / 2.0;
            d[(y * w + x) * 3] = (110.0 + 60.0 * v) as u8;
            d[(y * w + x) * 3 + 2] = (110.0 - 40.0 * v) as u8;
        }
    }
    Some(pb::Image {
        data: Some(Data::Raw(pb::RawImage {
            width: w as u32,
            height: h as u32,
            channels: 3,
            data: d,
        })),
    })
}

fn lift_frame(step: u64, up_px: f64, accel: f64, phase: pb::GraspPhase) -> pb::ServoRequest {
    pb::ServoRequest {
        msg: Some(Msg::Frame(pb::TactileFrame {
            step,
            image: moved_imprint(up_px),
            feedback_mm: 40.0,
            phase: phase as i32,
            accel_mps2: accel,
            ..Default::default()
        })),
    }
}

fn start_lift_session(policy: pb::LiftPolicy, lift_margin: Option<f64>) -> pb::ServoRequest {
    pb::ServoRequest {
        msg: Some(Msg::Start(pb::ServoStart {
            goal: moved_imprint(0.0),
            options: Some(pb::ServoOptions {
                lift_policy: policy as i32,
                lift_margin,
                ..Default::default()
            }),
            ..Default::default()
        })),
    }
}

/// Streams the goal's own frame after step `last` until HOLD; returns the
/// last step sent.
async fn hold(s: &mut Stream, last: u64) -> anyhow::Result<u64> {
    let mut step = last;
    loop {
        step += 1;
        anyhow::ensure!(step < last + 20, "no HOLD");
        let c = s
            .send(lift_frame(step, 0.0, 0.0, pb::GraspPhase::Closing))
            .await?;
        if c.mode() == pb::ServoMode::Hold {
            return Ok(step);
        }
    }
}

/// Asserts that `r` is INVALID_ARGUMENT with `needle` in its message.
fn expect(r: Result<pb::ServoCommand, tonic::Status>, needle: &str) {
    let e = r.err().unwrap_or_else(|| tonic::Status::ok("accepted"));
    assert_eq!(e.code(), Code::InvalidArgument, "{needle}: {}", e.message());
    assert!(e.message().contains(needle), "{needle}: {}", e.message());
}

#[tokio::test]
async fn the_lift_is_checked_frame_by_frame_and_a_slip_is_tightened() -> anyhow::Result<()> {
    use pb::GraspPhase::{Closing, Lifting};
    let (server, mut client) = server_and_client().await?;
    // No anticipatory margin: the detector alone.
    let mut s = open(
        &mut client,
        start_lift_session(pb::LiftPolicy::SlipAware, Some(0.0)),
    )
    .await?;
    let first = s.send(lift_frame(1, 0.0, 0.0, Closing)).await?;
    let id = first.session_id.clone();
    // Bad lift input before HOLD: each ends the stream, the session goes on.
    let bad: Vec<(pb::ServoRequest, &str)> = vec![
        (
            lift_frame(2, 0.0, 0.0, Lifting),
            "frame.phase: LIFTING before",
        ),
        (lift_frame(2, 0.0, f64::NAN, Closing), "frame.accel_mps2"),
        (lift_frame(2, 0.0, 1e9, Closing), "frame.accel_mps2"),
        (
            pb::ServoRequest {
                msg: Some(Msg::Frame(pb::TactileFrame {
                    step: 2,
                    image: moved_imprint(0.0),
                    feedback_mm: 40.0,
                    phase: 9,
                    accel_mps2: 0.0,
                    ..Default::default()
                })),
            },
            "frame.phase: unknown value 9",
        ),
        (
            pb::ServoRequest {
                msg: Some(Msg::Frame(pb::TactileFrame {
                    step: 2,
                    image: moved_imprint(0.0),
                    feedback_mm: 40.0,
                    phase: Closing as i32,
                    command_mm: Some(f64::INFINITY),
                    ..Default::default()
                })),
            },
            "frame.command_mm",
        ),
    ];
    for (msg, needle) in bad {
        expect(s.send(msg).await, needle);
        s = open(&mut client, start_session(&id)).await?;
    }
    // The frame is the goal: D ≈ 0, HOLD after τ = 5 frames.
    let mut step = hold(&mut s, 1).await?;
    // The lift: the imprint moves with the load, elastically (0.2 px per
    // m/s² of g + a), then slides 3 px a frame at a constant load.
    let accels = [0.5, 1.0, 1.5, 2.0, 2.0, 2.0, 2.0];
    let mut up = 0.0;
    let mut answers = Vec::new();
    for (k, &a) in accels.iter().enumerate() {
        up = 0.2 * (9.81 + a) + if k >= 4 { 3.0 * (k - 3) as f64 } else { 0.0 };
        step += 1;
        answers.push(s.send(lift_frame(step, up, a, Lifting)).await?);
    }
    for c in &answers[..4] {
        assert_eq!(c.mode(), pb::ServoMode::Hold, "elastic: {c:?}");
        assert_eq!(c.delta_u_mm, 0.0);
    }
    let slip = answers[2].slip.as_ref().expect("a slip estimate");
    // 100 px across 20 mm: 0.2 mm a pixel, up the image is the pad's +y.
    let want = 0.2 * 0.2 * (9.81 + 1.5);
    assert!(
        (slip.shift_y_mm - want).abs() < 0.1 && slip.shift_x_mm.abs() < 0.1,
        "shift ({:.3}, {:.3}) mm, moved (0, {want:.3})",
        slip.shift_x_mm,
        slip.shift_y_mm
    );
    let tightened = answers[4..]
        .iter()
        .find(|c| c.mode() == pb::ServoMode::Tighten)
        .expect("the slide is tightened");
    // Within four of the default max_step_mm (0.2).
    assert!(tightened.delta_u_mm < 0.0 && tightened.delta_u_mm >= -0.8 - 1e-9);
    assert!(tightened.reason.contains("slip"), "{}", tightened.reason);
    assert!(
        answers[4].mode() == pb::ServoMode::Tighten,
        "seen at the first sliding frame"
    );
    // Back to CLOSING is refused; the session keeps its lift.
    step += 1;
    expect(
        s.send(lift_frame(step, up, 0.0, Closing)).await,
        "frame.phase: CLOSING after LIFTING",
    );
    s = open(&mut client, start_session(&id)).await?;
    let go_on = s.send(lift_frame(step, up, 0.0, Lifting)).await?;
    assert_eq!(go_on.step, step);
    drop(s);
    client
        .close_session(pb::CloseSessionRequest { session_id: id })
        .await?;

    // The paper's blind lift: the same slide is answered HOLD, Δu = 0.
    // The default margin: the lift's first frame tightens before any slip.
    let mut s = open(
        &mut client,
        start_lift_session(pb::LiftPolicy::SlipAware, None),
    )
    .await?;
    let step = hold(&mut s, 0).await?;
    let c = s.send(lift_frame(step + 1, 2.0, 0.5, Lifting)).await?;
    assert_eq!(c.mode(), pb::ServoMode::Tighten);
    assert!(c.reason.starts_with("anticipatory"), "{}", c.reason);
    assert!(c.delta_u_mm < 0.0);
    let id = c.session_id;
    drop(s);
    client
        .close_session(pb::CloseSessionRequest { session_id: id })
        .await?;

    let mut s = open(&mut client, start_lift_session(pb::LiftPolicy::Blind, None)).await?;
    let mut step = hold(&mut s, 0).await?;
    for k in 0..6 {
        step += 1;
        let c = s
            .send(lift_frame(step, 2.0 + 3.0 * k as f64, 2.0, Lifting))
            .await?;
        assert_eq!(c.mode(), pb::ServoMode::Hold);
        assert_eq!(c.delta_u_mm, 0.0);
        assert!(c.slip.is_none());
    }
    let id = s
        .send(lift_frame(step + 1, 20.0, 2.0, Lifting))
        .await?
        .session_id;
    drop(s);
    client
        .close_session(pb::CloseSessionRequest { session_id: id })
        .await?;
    assert_eq!(live_sessions(&mut client).await?, (0, 0));
    server.shutdown().await
}

/// Closes session `id`.
async fn close(client: &mut PhytacClient<Channel>, id: String) -> anyhow::Result<()> {
    client
        .close_session(pb::CloseSessionRequest { session_id: id })
        .await?;
    Ok(())
}

/// PRELOAD, the phase between HOLD and the lift: its first frame raises
/// the grip by the lift margin (TIGHTEN, "anticipatory"), the next hold
/// while the fingers follow, and the lift after it is watched from its
/// first frame, with no second raise. Phases only go forward; each refusal
/// names `frame.phase` and the session keeps its state. The blind lift's
/// preload keeps the opening.
#[tokio::test]
async fn a_preload_raises_the_grip_before_the_lift_and_phases_only_go_forward() -> anyhow::Result<()>
{
    use pb::GraspPhase::{Closing, Lifting, Preload};
    let (server, mut client) = server_and_client().await?;
    let mut s = open(
        &mut client,
        start_lift_session(pb::LiftPolicy::SlipAware, None),
    )
    .await?;
    let first = s.send(lift_frame(1, 0.0, 0.0, Closing)).await?;
    let id = first.session_id.clone();
    expect(
        s.send(lift_frame(2, 0.0, 0.0, Preload)).await,
        "frame.phase: PRELOAD before the servo reached HOLD",
    );
    s = open(&mut client, start_session(&id)).await?;
    let mut step = hold(&mut s, 1).await?;
    let mut preload = Vec::new();
    for _ in 0..4 {
        step += 1;
        preload.push(s.send(lift_frame(step, 0.0, 0.0, Preload)).await?);
    }
    assert_eq!(preload[0].mode(), pb::ServoMode::Tighten);
    assert!(
        preload[0].reason.starts_with("anticipatory")
            && preload[0].reason.contains("before the lift"),
        "{}",
        preload[0].reason
    );
    assert!(preload[0].delta_u_mm < 0.0, "a closing step");
    for c in &preload[1..] {
        assert_eq!(c.mode(), pb::ServoMode::Hold, "{c:?}");
        assert_eq!(c.delta_u_mm, 0.0);
    }
    step += 1;
    expect(
        s.send(lift_frame(step, 0.0, 0.0, Closing)).await,
        "frame.phase: CLOSING after PRELOAD",
    );
    s = open(&mut client, start_session(&id)).await?;
    // The lift: elastic (0.2 px per m/s² of g + a), then a slide of 3 px a
    // frame; the raise is not asked again, and the slide is seen at once.
    let accels = [0.5, 1.0, 1.5, 2.0, 2.0];
    let mut answers = Vec::new();
    let mut up = 0.0;
    for (k, &a) in accels.iter().enumerate() {
        up = 0.2 * (9.81 + a) + if k >= 4 { 3.0 } else { 0.0 };
        step += 1;
        answers.push(s.send(lift_frame(step, up, a, Lifting)).await?);
    }
    for c in &answers[..4] {
        assert_eq!(
            c.mode(),
            pb::ServoMode::Hold,
            "elastic, raised already: {c:?}"
        );
        assert!(c.slip.is_some(), "watched from the lift's first frame");
    }
    assert_eq!(
        answers[4].mode(),
        pb::ServoMode::Tighten,
        "{:?}",
        answers[4]
    );
    assert!(answers[4].reason.contains("slip"), "{}", answers[4].reason);
    step += 1;
    expect(
        s.send(lift_frame(step, up, 2.0, Preload)).await,
        "frame.phase: PRELOAD after LIFTING",
    );
    s = open(&mut client, start_session(&id)).await?;
    assert_eq!(s.send(lift_frame(step, up, 2.0, Lifting)).await?.step, step);
    drop(s);
    close(&mut client, id).await?;

    let mut s = open(&mut client, start_lift_session(pb::LiftPolicy::Blind, None)).await?;
    let step = hold(&mut s, 0).await?;
    let c = s.send(lift_frame(step + 1, 0.0, 0.0, Preload)).await?;
    assert_eq!(
        c.mode(),
        pb::ServoMode::Hold,
        "the blind lift raises nothing"
    );
    assert_eq!(c.delta_u_mm, 0.0);
    let id = c.session_id;
    drop(s);
    close(&mut client, id).await?;
    assert_eq!(live_sessions(&mut client).await?, (0, 0));
    server.shutdown().await
}

/// ServoOptions.max_force_n, a force limit the robot knows: the preload's
/// raise is cut so as not to pass it, none is made at it, and a slip with
/// the grip at it is ABORT naming the limit.
#[tokio::test]
async fn a_known_force_limit_cuts_the_raise_and_a_slip_at_it_is_abort() -> anyhow::Result<()> {
    use pb::GraspPhase::{Lifting, Preload};
    let (server, mut client) = server_and_client().await?;
    let start = |max_force_n: Option<f64>| pb::ServoRequest {
        msg: Some(Msg::Start(pb::ServoStart {
            goal: moved_imprint(0.0),
            options: Some(pb::ServoOptions {
                max_force_n,
                ..Default::default()
            }),
            ..Default::default()
        })),
    };
    // No limit: the default 25 % raise, at the goal's own force (the
    // frames are the goal).
    let mut s = open(&mut client, start(None)).await?;
    let step = hold(&mut s, 0).await?;
    let raised = s.send(lift_frame(step + 1, 0.0, 0.0, Preload)).await?;
    let force = raised.estimated_force_n;
    assert!(force > 0.0, "{raised:?}");
    assert!(raised.reason.contains("raised 25 %"), "{}", raised.reason);
    assert!(!raised.reason.contains("cut"), "{}", raised.reason);
    close(&mut client, raised.session_id.clone()).await?;

    // A limit 10 % above that force: the raise adds 10 %.
    let mut s = open(&mut client, start(Some(1.1 * force))).await?;
    let step = hold(&mut s, 0).await?;
    let cut = s.send(lift_frame(step + 1, 0.0, 0.0, Preload)).await?;
    assert_eq!(cut.mode(), pb::ServoMode::Tighten, "{cut:?}");
    assert!(
        cut.reason.contains("raised 10 %") && cut.reason.contains("cut from 25 %"),
        "{}",
        cut.reason
    );
    // The same frames and gripper as the first session's, so the step is
    // its raise scaled by 10 / 25.
    let share = cut.delta_u_mm / raised.delta_u_mm;
    assert!(
        (share - 0.4).abs() < 1e-6,
        "{share}: {cut:?} against {raised:?}"
    );
    close(&mut client, cut.session_id).await?;

    // A limit under it: no raise; the lift's slide cannot be tightened.
    let mut s = open(&mut client, start(Some(0.9 * force))).await?;
    let mut step = hold(&mut s, 0).await?;
    step += 1;
    let none = s.send(lift_frame(step, 0.0, 0.0, Preload)).await?;
    assert_eq!(none.mode(), pb::ServoMode::Hold, "{none:?}");
    assert_eq!(none.delta_u_mm, 0.0);
    let mut answers = Vec::new();
    for (k, a) in [0.5, 1.0, 1.5, 2.0, 2.0, 2.0].into_iter().enumerate() {
        let up = 0.2 * (9.81 + a) + if k >= 3 { 3.0 * (k - 2) as f64 } else { 0.0 };
        step += 1;
        answers.push(s.send(lift_frame(step, up, a, Lifting)).await?);
    }
    let aborted = answers
        .iter()
        .find(|c| c.mode() != pb::ServoMode::Hold)
        .expect("the slide is answered");
    assert_eq!(aborted.mode(), pb::ServoMode::Abort, "{aborted:?}");
    assert!(
        aborted.reason.contains("slip") && aborted.reason.contains("cannot tighten"),
        "{}",
        aborted.reason
    );
    assert_eq!(aborted.delta_u_mm, 0.0);
    close(&mut client, aborted.session_id.clone()).await?;
    assert_eq!(live_sessions(&mut client).await?, (0, 0));
    server.shutdown().await
}

/// Grip–load coupling: the preload's raise is held through the lift's
/// acceleration and returned (RELAX, an opening step) at its first frame
/// of constant speed, once; a lift with a slip tightening keeps it. With a
/// peak of 2.5 m/s² the load falls to g / (g + 2.5) = 0.797 of its peak,
/// below 1 / 1.25, so the whole 25 % raise comes back: RELAX opens by as
/// much as the raise closed.
#[tokio::test]
async fn the_raise_is_returned_when_the_acceleration_ends_unless_it_slipped() -> anyhow::Result<()>
{
    use pb::GraspPhase::{Lifting, Preload};
    let (server, mut client) = server_and_client().await?;
    let accels = [0.5, 1.5, 2.5, 2.5, 1.5, 0.5, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0];
    for slides in [false, true] {
        let mut s = open(
            &mut client,
            start_lift_session(pb::LiftPolicy::SlipAware, None),
        )
        .await?;
        let mut step = hold(&mut s, 0).await?;
        let mut raise = 0.0;
        for k in 0..4 {
            step += 1;
            let c = s.send(lift_frame(step, 0.0, 0.0, Preload)).await?;
            if k == 0 {
                assert_eq!(c.mode(), pb::ServoMode::Tighten, "{c:?}");
                raise = c.delta_u_mm;
            }
        }
        assert!(raise < 0.0, "a closing raise: {raise}");
        let mut answers = Vec::new();
        for (k, &a) in accels.iter().enumerate() {
            // Elastic (0.2 px per m/s² of g + a); sliding 3 px at frame 3.
            let up = 0.2 * (9.81 + a) + if slides && k >= 3 { 3.0 } else { 0.0 };
            step += 1;
            answers.push(s.send(lift_frame(step, up, a, Lifting)).await?);
        }
        let relaxed: Vec<(usize, &pb::ServoCommand)> = answers
            .iter()
            .enumerate()
            .filter(|(_, c)| c.mode() == pb::ServoMode::Relax)
            .collect();
        if slides {
            assert!(
                answers.iter().any(|c| c.mode() == pb::ServoMode::Tighten),
                "{answers:?}"
            );
            assert!(
                relaxed.is_empty(),
                "a slipped lift keeps its grip: {answers:?}"
            );
        } else {
            assert_eq!(relaxed.len(), 1, "{answers:?}");
            let (k, c) = relaxed[0];
            assert_eq!(k, 6, "the first frame of constant speed: {answers:?}");
            assert!(
                (c.delta_u_mm + raise).abs() < 1e-9,
                "{} vs {raise}",
                c.delta_u_mm
            );
            assert!(c.reason.starts_with("grip-load coupling"), "{}", c.reason);
            assert!(
                answers.iter().all(|c| c.mode() != pb::ServoMode::Tighten),
                "{answers:?}"
            );
        }
        let id = answers[0].session_id.clone();
        drop(s);
        close(&mut client, id).await?;
    }
    assert_eq!(live_sessions(&mut client).await?, (0, 0));
    server.shutdown().await
}

/// A frame of `step` with a budget, ms.
fn frame_with_budget(step: u64, image: Option<pb::Image>, budget_ms: f64) -> pb::ServoRequest {
    pb::ServoRequest {
        msg: Some(Msg::Frame(pb::TactileFrame {
            step,
            image,
            feedback_mm: 40.0,
            budget_ms: Some(budget_ms),
            ..Default::default()
        })),
    }
}

/// Over capacity, a frame the server cannot answer within its budget is
/// answered SKIPPED at once: nothing computed (Δu 0, the state as before:
/// the same step is then accepted and served), the reason names
/// RESOURCE_EXHAUSTED, and the stream goes on. One frame thread, held by
/// another session's maximum-size frame, and a budget of 0.01 ms.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_frame_past_its_budget_is_skipped_and_the_stream_goes_on() -> anyhow::Result<()> {
    let mut config = phytac_server::Config::with_listen(([127, 0, 0, 1], 0).into());
    config.frame_threads = 1;
    let server = InProcessServer::start(config).await?;
    let mut client = PhytacClient::connect(server.url()).await?;
    let mut other = PhytacClient::connect(server.url()).await?;
    let (w, h) = (1024u32, 1024u32);
    let mut noise = 0x2545_f491_u32;
    let pixels: Vec<u8> = (0..w * h * 3)
        .map(|_| {
            noise ^= noise << 13;
            noise ^= noise >> 17;
            noise ^= noise << 5;
            (noise >> 24) as u8
        })
        .collect();
    let heavy = Some(pb::Image {
        data: Some(Data::Encoded(
            phytac_image::RgbImage::new(w, h, pixels)?.to_png()?,
        )),
    });
    let mut a = open(&mut other, start_with_goal()).await?;
    let mut b = open(&mut client, start_with_goal()).await?;
    // The pool learns what a frame costs.
    let t0 = std::time::Instant::now();
    a.send(frame(1, heavy.clone(), 40.0)).await?;
    let mut held_for = t0.elapsed();
    let mut skipped = None;
    for k in 0..30u64 {
        let step_b = 1 + k;
        // B's frame arrives while A's is on the one thread.
        let wait = (held_for / 3).max(Duration::from_millis(2));
        let t0 = std::time::Instant::now();
        let (held, answer) = tokio::join!(a.send(frame(2 + k, heavy.clone(), 40.0)), async {
            tokio::time::sleep(wait).await;
            b.send(frame_with_budget(step_b, frame_image(10.0), 0.01))
                .await
        });
        held?;
        held_for = t0.elapsed();
        let answer = answer?;
        if answer.mode == pb::ServoMode::Skipped as i32 {
            skipped = Some(answer);
            break;
        }
    }
    let skipped = skipped.ok_or_else(|| anyhow::anyhow!("no frame was skipped in 30 tries"))?;
    assert_eq!(skipped.delta_u_mm, 0.0);
    assert!(
        skipped
            .reason
            .starts_with("RESOURCE_EXHAUSTED: server over capacity"),
        "{}",
        skipped.reason
    );
    // The skipped step did not count: the same step is served now.
    let served = b
        .send(frame_with_budget(skipped.step, frame_image(10.0), 60_000.0))
        .await?;
    assert_eq!(served.step, skipped.step);
    assert_ne!(served.mode, pb::ServoMode::Skipped as i32);
    assert!(served.error > 0.0, "computed: {served:?}");
    drop((a, b));
    server.shutdown().await
}

/// A budget that is not a finite, non-negative number of milliseconds is
/// INVALID_ARGUMENT naming `frame.budget_ms`; an enormous one is served
/// (taken as a day), and 0 means the server's default.
#[tokio::test]
async fn frame_budgets_are_checked() -> anyhow::Result<()> {
    let (server, mut client) = server_and_client().await?;
    for bad in [f64::NAN, -1.0, f64::INFINITY] {
        let mut s = open(&mut client, start_with_goal()).await?;
        let e = s
            .send(frame_with_budget(1, frame_image(10.0), bad))
            .await
            .err()
            .ok_or_else(|| anyhow::anyhow!("budget {bad} accepted"))?;
        assert_eq!(e.code(), Code::InvalidArgument, "{bad}: {}", e.message());
        assert!(
            e.message().starts_with("frame.budget_ms"),
            "{}",
            e.message()
        );
    }
    let mut s = open(&mut client, start_with_goal()).await?;
    for (step, budget) in [(1, 1e300), (2, 0.0)] {
        let c = s
            .send(frame_with_budget(step, frame_image(10.0), budget))
            .await?;
        assert_eq!(c.step, step);
        assert_ne!(c.mode, pb::ServoMode::Skipped as i32, "budget {budget}");
    }
    drop(s);
    server.shutdown().await
}
