//! PredictTactileGoal over real gRPC on loopback with the shipped weights:
//! latency of one request at 2, 10, 20 and 50 DDIM steps, and 8 concurrent
//! requests against the same 8 sent one by one (the batcher's gain); then
//! one request averaging 1, 2, 4, 8 and 16 draws at 2, 10 and 20 steps (the
//! cost of a steadier goal), and the batcher's gain for 8 requests at the
//! server's defaults. Prints medians in ms.
//!
//! Run: `cargo bench -p phytac-e2e --bench goal_grpc`.

use std::time::Instant;

use phytac_e2e::server_and_client;
use phytac_models::phy_ldm::{DEFAULT_DDIM_STEPS, DEFAULT_GOAL_SAMPLES};
use phytac_proto::v1::{self as pb, image::Data, phytac_client::PhytacClient};
use tonic::transport::Channel;

fn request(steps: u32, seed: u64) -> pb::PredictTactileGoalRequest {
    request_of_draws(steps, 1, seed)
}

fn request_of_draws(steps: u32, samples: u32, seed: u64) -> pb::PredictTactileGoalRequest {
    let raw = |w: u32, h: u32, v: u8| {
        Some(pb::Image {
            data: Some(Data::Raw(pb::RawImage {
                width: w,
                height: h,
                channels: 3,
                data: vec![v; (w * h * 3) as usize],
            })),
        })
    };
    pb::PredictTactileGoalRequest {
        // The native sensor size: decoding and resizing are part of the cost.
        first_contact: raw(400, 700, 109),
        contact_depth: raw(80, 140, 60),
        mass_g: 50.0,
        texture: "PLA".into(),
        ddim_steps: Some(steps),
        samples: Some(samples),
        seed,
        ..Default::default()
    }
}

fn median(mut v: Vec<f64>) -> f64 {
    v.sort_by(f64::total_cmp);
    v[v.len() / 2]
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
    let (server, client) = server_and_client().await?;
    let reps = 9;
    println!("PredictTactileGoal over loopback gRPC (400×700 RGB input), medians of {reps}");
    for steps in [2u32, 10, 20, 50] {
        let mut c = client.clone();
        c.predict_tactile_goal(request(steps, 0)).await?;
        let mut one = Vec::new();
        for i in 0..reps {
            let t = Instant::now();
            c.predict_tactile_goal(request(steps, i as u64)).await?;
            one.push(t.elapsed().as_secs_f64() * 1e3);
        }
        let (s, p) = one_by_one_and_concurrent(&client, |i| request(steps, i)).await?;
        println!(
            "{steps:>3} steps: one request {:>7.1} ms | 8 one by one {:>7.1} ms | 8 concurrent {:>7.1} ms | throughput ×{:.2}",
            median(one),
            s,
            p,
            s / p
        );
    }
    println!("one request averaging k draws, medians of {reps}");
    for steps in [2u32, 10, 20] {
        let mut c = client.clone();
        let mut line = format!("{steps:>3} steps:");
        for draws in [1u32, 2, 4, 8, 16] {
            c.predict_tactile_goal(request_of_draws(steps, draws, 0))
                .await?;
            let mut t_ms = Vec::new();
            for i in 0..reps {
                let t = Instant::now();
                c.predict_tactile_goal(request_of_draws(steps, draws, i as u64))
                    .await?;
                t_ms.push(t.elapsed().as_secs_f64() * 1e3);
            }
            line += &format!(" | {draws} draws {:>7.1} ms", median(t_ms));
        }
        println!("{line}");
    }
    let (s, p) = one_by_one_and_concurrent(&client, |i| pb::PredictTactileGoalRequest {
        ddim_steps: None,
        samples: None,
        ..request(10, i)
    })
    .await?;
    println!(
        "server defaults ({DEFAULT_DDIM_STEPS} steps, {DEFAULT_GOAL_SAMPLES} draws): 8 one by one {s:>7.1} ms | 8 concurrent {p:>7.1} ms | throughput ×{:.2}",
        s / p
    );
    server.shutdown().await
}

/// Medians over 3 rounds of 8 requests `make(0..8)`: sent one by one, and
/// all at once (the batcher's work), in ms.
async fn one_by_one_and_concurrent(
    client: &PhytacClient<Channel>,
    make: impl Fn(u64) -> pb::PredictTactileGoalRequest,
) -> anyhow::Result<(f64, f64)> {
    let mut c = client.clone();
    let mut serial = Vec::new();
    let mut concurrent = Vec::new();
    for _ in 0..3 {
        let t = Instant::now();
        for i in 0..8u64 {
            c.predict_tactile_goal(make(i)).await?;
        }
        serial.push(t.elapsed().as_secs_f64() * 1e3);
        let t = Instant::now();
        let tasks: Vec<_> = (0..8u64)
            .map(|i| {
                let (mut c, req) = (client.clone(), make(i));
                tokio::spawn(async move { c.predict_tactile_goal(req).await })
            })
            .collect();
        for task in tasks {
            task.await??;
        }
        concurrent.push(t.elapsed().as_secs_f64() * 1e3);
    }
    Ok((median(serial), median(concurrent)))
}
