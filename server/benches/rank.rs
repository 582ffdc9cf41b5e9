//! RankGrasps on a 20,000-point cloud with 4 and with 32 candidates: the
//! whole request path (wire translation and checks, patches, terms, ranking,
//! depth images and their PNGs), without the transport.
//!
//! Run: `cargo bench -p phytac-server --bench rank`.

use criterion::{criterion_group, criterion_main, Criterion};
use phytac_proto::v1 as pb;
use rand::{Rng, SeedableRng};

/// A 20,000-point cloud on an ellipsoid of semi-axes 40 × 30 × 50 mm
/// (Fibonacci lattice, about 1 mm spacing), without normals, so the server
/// estimates them as it would for a depth-camera cloud.
fn cloud() -> Vec<f32> {
    let n = 20_000;
    let golden = std::f64::consts::PI * (3.0 - 5f64.sqrt());
    (0..n)
        .flat_map(|i| {
            let y = 1.0 - 2.0 * (i as f64 + 0.5) / n as f64;
            let r = (1.0 - y * y).sqrt();
            let th = golden * i as f64;
            [
                (40.0 * r * th.cos()) as f32,
                (30.0 * y) as f32,
                (50.0 * r * th.sin()) as f32,
            ]
        })
        .collect()
}

fn candidates(count: usize) -> Vec<pb::GraspCandidate> {
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(1);
    (0..count)
        .map(|_| {
            let a = nalgebra::Vector3::new(
                rng.random::<f64>() - 0.5,
                rng.random::<f64>() - 0.5,
                rng.random::<f64>() - 0.5,
            )
            .normalize();
            let helper = if a.x.abs() < 0.9 {
                nalgebra::Vector3::x()
            } else {
                nalgebra::Vector3::y()
            };
            let b = a.cross(&helper).normalize();
            let v = |v: nalgebra::Vector3<f64>| {
                Some(pb::Vec3 {
                    x: v.x,
                    y: v.y,
                    z: v.z,
                })
            };
            pb::GraspCandidate {
                center: v(nalgebra::Vector3::new(
                    rng.random::<f64>() * 6.0 - 3.0,
                    0.0,
                    0.0,
                )),
                closing_axis: v(a),
                approach_axis: v(b),
                width_mm: 110.0,
                score: rng.random(),
            }
        })
        .collect()
}

fn bench(c: &mut Criterion) {
    let positions = cloud();
    let mut grpc = Vec::new();
    let mut group = c.benchmark_group("rank_grasps_20k_points");
    for (count, top_n) in [(4usize, 4u32), (32, 32)] {
        let req = pb::RankGraspsRequest {
            object: Some(pb::ObjectGeometry {
                shape: Some(pb::object_geometry::Shape::Cloud(pb::PointCloud {
                    positions: positions.clone(),
                    normals: vec![],
                })),
            }),
            candidates: candidates(count),
            top_n: Some(top_n),
            ..Default::default()
        };
        group.bench_function(format!("{count}_candidates"), |b| {
            b.iter(|| phytac_server::rank::rank_grasps(&req).map(|r| r.ranked.len()))
        });
        grpc.push((count, req));
    }
    group.finish();

    // The same requests through a loopback gRPC server: adds encoding of the
    // 240 kB cloud, HTTP/2 and the blocking-pool hop.
    let rt = tokio::runtime::Runtime::new().expect("tokio runtime");
    let (url, _stop) = rt.block_on(async {
        let listener = tokio::net::TcpListener::bind("127.0.0.1:0")
            .await
            .expect("bind");
        let url = format!("http://{}", listener.local_addr().expect("addr"));
        let (tx, rx) = tokio::sync::oneshot::channel::<()>();
        let config = phytac_server::Config::with_listen(([127, 0, 0, 1], 0).into());
        tokio::spawn(async move {
            let _ = phytac_server::serve(&config, listener, async {
                let _ = rx.await;
            })
            .await;
        });
        (url, tx)
    });
    let mut client = rt
        .block_on(pb::phytac_client::PhytacClient::connect(url))
        .expect("connect");
    let mut group = c.benchmark_group("rank_grasps_20k_points_grpc_loopback");
    for (count, req) in grpc {
        group.bench_function(format!("{count}_candidates"), |b| {
            b.iter(|| {
                rt.block_on(client.rank_grasps(req.clone()))
                    .map(|r| r.into_inner().ranked.len())
            })
        });
    }
    group.finish();
}

criterion_group!(benches, bench);
criterion_main!(benches);
