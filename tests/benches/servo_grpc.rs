//! ServoStep over real gRPC on loopback with the shipped weights: per-frame
//! latency (frame sent → command received: image decode and resize, E_p,
//! controller, transport) with 1 and with 64 sessions each streaming at
//! 40 Hz, for 100×175 frames and native 400×700 frames, and with half the
//! sessions lifting (their frames registered by the slip watch). Prints the
//! median, p90, p99 and max in ms, and the frames answered per second.
//!
//! Run: `cargo bench -p phytac-e2e --bench servo_grpc` (`-- quick` for 1 s
//! per case instead of 4 s).

use std::time::{Duration, Instant};

use phytac_e2e::server_and_client;
use phytac_proto::v1::{self as pb, image::Data, phytac_client::PhytacClient, servo_request::Msg};
use tokio::sync::mpsc;
use tokio_stream::wrappers::ReceiverStream;
use tonic::transport::Channel;

/// A difference image of `w × h` with an imprint whose size grows with `k`.
fn image(w: u32, h: u32, k: u32) -> pb::Image {
    let (wu, hu) = (w as usize, h as usize);
    let r = (0.05 + 0.002 * f64::from(k % 50)) * w as f64;
    let mut d = vec![110u8; wu * hu * 3];
    for y in 0..hu {
        for x in 0..wu {
            let dx = x as f64 - w as f64 / 2.0;
            let dy = y as f64 - h as f64 / 2.0;
            if dx * dx + dy * dy < r * r {
                d[(y * wu + x) * 3] = 170;
            }
        }
    }
    pb::Image {
        data: Some(Data::Raw(pb::RawImage {
            width: w,
            height: h,
            channels: 3,
            data: d,
        })),
    }
}

/// A `w × h` frame with a soft round imprint moved `up` px up the image:
/// the lift's shear.
fn lifted(w: u32, h: u32, up: f64) -> pb::Image {
    let (wu, hu) = (w as usize, h as usize);
    let r = 0.2 * w as f64;
    let mut d = vec![110u8; wu * hu * 3];
    for y in 0..hu {
        for x in 0..wu {
            let dist = (x as f64 - w as f64 / 2.0).hypot(y as f64 - (h as f64 / 2.0 - up));
            let v = ((r - dist) / 3.0).clamp(0.0, 1.0);
            d[(y * wu + x) * 3] = (110.0 + 60.0 * v) as u8;
            d[(y * wu + x) * 3 + 2] = (110.0 - 40.0 * v) as u8;
        }
    }
    pb::Image {
        data: Some(Data::Raw(pb::RawImage {
            width: w,
            height: h,
            channels: 3,
            data: d,
        })),
    }
}

/// One session streaming `frames` at 40 Hz; returns each frame's latency.
/// A lifting session's goal is its first frame: it holds after τ frames
/// and streams the rest as LIFTING frames.
async fn session(
    mut client: PhytacClient<Channel>,
    frames: Vec<pb::Image>,
    duration: Duration,
    lifting: bool,
) -> anyhow::Result<Vec<f64>> {
    let (tx, rx) = mpsc::channel(4);
    let start = if lifting {
        pb::ServoStart {
            goal: frames.first().cloned(),
            ..Default::default()
        }
    } else {
        pb::ServoStart {
            goal: frames.last().cloned(),
            // Never abort or hold: every frame exercises the full law.
            options: Some(pb::ServoOptions {
                max_closure_mm: Some(1e6),
                ..Default::default()
            }),
            ..Default::default()
        }
    };
    tx.send(pb::ServoRequest {
        msg: Some(Msg::Start(start)),
    })
    .await?;
    let mut answers = client
        .servo_step(ReceiverStream::new(rx))
        .await?
        .into_inner();
    let mut tick = tokio::time::interval(Duration::from_millis(25));
    tick.set_missed_tick_behavior(tokio::time::MissedTickBehavior::Delay);
    let mut lat = Vec::new();
    let t0 = Instant::now();
    let mut step = 0u64;
    let mut session_id = String::new();
    while t0.elapsed() < duration {
        tick.tick().await;
        step += 1;
        // Closing frames until HOLD (τ = 5), then the lift.
        let lift_now = lifting && step > 8;
        let img = if lifting && !lift_now {
            frames[0].clone()
        } else {
            frames[(step as usize) % frames.len()].clone()
        };
        let t = Instant::now();
        tx.send(pb::ServoRequest {
            msg: Some(Msg::Frame(pb::TactileFrame {
                step,
                image: Some(img),
                feedback_mm: 40.0,
                phase: if lift_now {
                    pb::GraspPhase::Lifting as i32
                } else {
                    pb::GraspPhase::Closing as i32
                },
                accel_mps2: if lift_now { 2.0 } else { 0.0 },
                ..Default::default()
            })),
        })
        .await?;
        let cmd = answers
            .message()
            .await?
            .ok_or_else(|| anyhow::anyhow!("stream ended"))?;
        if cmd.mode == pb::ServoMode::Skipped as i32 {
            SKIPPED.fetch_add(1, std::sync::atomic::Ordering::Relaxed);
        } else {
            lat.push(t.elapsed().as_secs_f64() * 1e3);
        }
        session_id = cmd.session_id;
    }
    drop(tx);
    client
        .close_session(pb::CloseSessionRequest { session_id })
        .await?;
    Ok(lat)
}

/// Frames answered SKIPPED (over capacity within their budget), counted
/// apart from the latencies.
static SKIPPED: std::sync::atomic::AtomicU64 = std::sync::atomic::AtomicU64::new(0);

fn quantile(v: &[f64], q: f64) -> f64 {
    v[((v.len() as f64 - 1.0) * q).round() as usize]
}

fn main() -> anyhow::Result<()> {
    // As the server binary does, before the runtime starts its threads.
    phytac_models::compute::init_process()?;
    tokio::runtime::Builder::new_multi_thread()
        .enable_all()
        .build()?
        .block_on(run())
}

async fn run() -> anyhow::Result<()> {
    let quick = std::env::args().any(|a| a == "quick");
    let duration = Duration::from_secs(if quick { 1 } else { 4 });
    let (server, client) = server_and_client().await?;
    println!(
        "ServoStep over loopback gRPC, each session at 40 Hz for {} s; latency frame sent → command received, ms",
        duration.as_secs()
    );
    println!(
        "{:>10} {:>9} {:>8} {:>8} {:>8} {:>8} {:>10} {:>8}",
        "frame", "sessions", "median", "p90", "p99", "max", "frames/s", "skipped"
    );
    for (w, h, lifting) in [(100u32, 175u32, false), (400, 700, false), (100, 175, true)] {
        let frames: Vec<pb::Image> = (0..50).map(|k| image(w, h, k)).collect();
        // The lift's imprint sways with the load, a pixel and a half.
        let lift_frames: Vec<pb::Image> = (0..50)
            .map(|k| lifted(w, h, 1.5 * (f64::from(k) * 0.25).sin().abs()))
            .collect();
        for n in [1usize, 64] {
            let t = Instant::now();
            SKIPPED.store(0, std::sync::atomic::Ordering::Relaxed);
            // With `lifting`, every other session lifts (one of one).
            let tasks: Vec<_> = (0..n)
                .map(|i| {
                    let lifts = lifting && i % 2 == 0;
                    let f = if lifts {
                        lift_frames.clone()
                    } else {
                        frames.clone()
                    };
                    tokio::spawn(session(client.clone(), f, duration, lifts))
                })
                .collect();
            let mut all = Vec::new();
            for task in tasks {
                all.extend(task.await??);
            }
            let secs = t.elapsed().as_secs_f64();
            all.sort_by(f64::total_cmp);
            println!(
                "{:>10} {:>9} {:>8.2} {:>8.2} {:>8.2} {:>8.2} {:>10.0} {:>8}",
                format!("{w}×{h}{}", if lifting { " lift" } else { "" }),
                n,
                quantile(&all, 0.5),
                quantile(&all, 0.9),
                quantile(&all, 0.99),
                quantile(&all, 1.0),
                all.len() as f64 / secs,
                SKIPPED.load(std::sync::atomic::Ordering::Relaxed)
            );
        }
    }
    server.shutdown().await
}
