//! RankGrasps, health and reflection over real gRPC on loopback, and every
//! kind of bad input the issue names, each followed by a good call to show
//! the server keeps serving.

use phytac_client::{mesh::Mesh, rank::mesh_request, shapes};
use phytac_e2e::server_and_client;
use phytac_proto::v1::{self as pb, object_geometry::Shape};
use tonic::Code;

fn box_cloud_request() -> pb::RankGraspsRequest {
    mesh_request(
        &Mesh::cuboid(20.0, 15.0, 30.0),
        pb::SamplerOptions::default(),
        None,
    )
}

fn v(x: f64, y: f64, z: f64) -> Option<pb::Vec3> {
    Some(pb::Vec3 { x, y, z })
}

fn candidate(score: f64) -> pb::GraspCandidate {
    pb::GraspCandidate {
        center: v(0.0, 0.0, 0.0),
        closing_axis: v(1.0, 0.0, 0.0),
        approach_axis: v(0.0, 0.0, 1.0),
        width_mm: 50.0,
        score,
    }
}

/// A 9-point cloud plus three good candidates.
fn cloud_request(positions: Vec<f32>) -> pb::RankGraspsRequest {
    pb::RankGraspsRequest {
        object: Some(pb::ObjectGeometry {
            shape: Some(Shape::Cloud(pb::PointCloud {
                positions,
                normals: vec![],
            })),
        }),
        candidates: vec![candidate(0.9), candidate(0.5), candidate(0.4)],
        ..Default::default()
    }
}

#[tokio::test]
async fn rank_grasps_ranks_a_mesh_with_sampled_candidates() -> anyhow::Result<()> {
    let (server, mut client) = server_and_client().await?;
    let resp = client.rank_grasps(box_cloud_request()).await?.into_inner();
    assert_eq!(resp.ranked.len(), 4, "default N = 4");
    assert_eq!(resp.sampled.len(), 16, "default sampler count");
    for w in resp.ranked.windows(2) {
        assert!(w[0].w_p <= w[1].w_p, "ranked by W_p");
    }
    let best = &resp.ranked[0];
    let left = best.left.as_ref().expect("left contact");
    let depth = left.depth.as_ref().expect("depth image");
    assert_eq!((depth.width, depth.height), (80, 140));
    assert_eq!(depth.gap_mm.len(), 80 * 140);
    assert!(depth.png.starts_with(b"\x89PNG"), "a PNG");
    // W_p is δ(1 − S) + (1 − δ)F with the defaults for every candidate.
    for r in &resp.ranked {
        let s = r.candidate.as_ref().expect("candidate").score;
        assert!((r.w_p - (0.5 * (1.0 - s) + 0.5 * r.f)).abs() < 1e-9);
        let f = 0.2 * r.s_rough_norm + 0.6 * (1.0 - r.c_n_norm) + 0.2 * r.u_c_norm;
        assert!((r.f - f).abs() < 1e-9);
    }
    server.shutdown().await
}

#[tokio::test]
async fn health_reports_serving_and_reflection_lists_services() -> anyhow::Result<()> {
    use tokio_stream::StreamExt;
    use tonic_health::pb::{
        health_check_response::ServingStatus, health_client::HealthClient, HealthCheckRequest,
    };
    use tonic_reflection::pb::v1 as r1;
    use tonic_reflection::pb::v1alpha as r0;

    let (server, _client) = server_and_client().await?;
    let channel = tonic::transport::Channel::from_shared(server.url())?
        .connect()
        .await?;
    let mut health = HealthClient::new(channel.clone());
    for service in ["", "phytac.v1.Phytac"] {
        let status = health
            .check(HealthCheckRequest {
                service: service.into(),
            })
            .await?
            .into_inner()
            .status;
        assert_eq!(status, ServingStatus::Serving as i32, "service {service:?}");
    }

    let mut v1 = r1::server_reflection_client::ServerReflectionClient::new(channel.clone());
    let req = r1::ServerReflectionRequest {
        host: String::new(),
        message_request: Some(r1::server_reflection_request::MessageRequest::ListServices(
            String::new(),
        )),
    };
    let mut stream = v1
        .server_reflection_info(tokio_stream::iter([req]))
        .await?
        .into_inner();
    let resp = stream.next().await.expect("one answer")?;
    let names: Vec<String> = match resp.message_response {
        Some(r1::server_reflection_response::MessageResponse::ListServicesResponse(l)) => {
            l.service.into_iter().map(|s| s.name).collect()
        }
        other => anyhow::bail!("unexpected reflection answer {other:?}"),
    };
    for want in ["phytac.v1.Phytac", "grpc.health.v1.Health"] {
        assert!(
            names.iter().any(|n| n == want),
            "{want} missing from {names:?}"
        );
    }

    let mut v0 = r0::server_reflection_client::ServerReflectionClient::new(channel);
    let req = r0::ServerReflectionRequest {
        host: String::new(),
        message_request: Some(r0::server_reflection_request::MessageRequest::ListServices(
            String::new(),
        )),
    };
    let mut stream = v0
        .server_reflection_info(tokio_stream::iter([req]))
        .await?
        .into_inner();
    assert!(
        stream.next().await.expect("one answer").is_ok(),
        "v1alpha answers too"
    );
    server.shutdown().await
}

/// Sends `req`, expects `code` with a message containing `field`, then
/// checks a good request still succeeds on the same connection.
async fn expect_rejected(
    client: &mut pb::phytac_client::PhytacClient<tonic::transport::Channel>,
    req: pb::RankGraspsRequest,
    code: Code,
    field: &str,
) -> anyhow::Result<()> {
    match client.rank_grasps(req).await {
        Ok(_) => anyhow::bail!("expected {code:?} naming {field}, got OK"),
        Err(s) => {
            assert_eq!(s.code(), code, "{field}: {}", s.message());
            assert!(
                s.message().contains(field),
                "message {:?} should name {field}",
                s.message()
            );
        }
    }
    let ok = client.rank_grasps(box_cloud_request()).await?;
    assert!(!ok.get_ref().ranked.is_empty(), "server keeps serving");
    Ok(())
}

#[tokio::test]
async fn bad_input_is_invalid_argument_naming_the_field() -> anyhow::Result<()> {
    let (server, mut client) = server_and_client().await?;
    let c = &mut client;
    let good_points: Vec<f32> = (0..300).map(|i| (i % 17) as f32).collect();

    expect_rejected(
        c,
        pb::RankGraspsRequest::default(),
        Code::InvalidArgument,
        "object",
    )
    .await?;
    expect_rejected(
        c,
        cloud_request(vec![]),
        Code::InvalidArgument,
        "object.cloud.positions",
    )
    .await?;
    let mut nan = good_points.clone();
    nan[31] = f32::NAN;
    expect_rejected(
        c,
        cloud_request(nan),
        Code::InvalidArgument,
        "object.cloud.positions[10]",
    )
    .await?;
    let mut inf = good_points.clone();
    inf[5] = f32::INFINITY;
    expect_rejected(
        c,
        cloud_request(inf),
        Code::InvalidArgument,
        "object.cloud.positions[1]",
    )
    .await?;
    expect_rejected(
        c,
        cloud_request(vec![1.0; 10]),
        Code::InvalidArgument,
        "object.cloud.positions",
    )
    .await?;

    let mut zero_axis = cloud_request(good_points.clone());
    zero_axis.candidates[1].closing_axis = v(0.0, 0.0, 0.0);
    expect_rejected(
        c,
        zero_axis,
        Code::InvalidArgument,
        "candidates[1].closing_axis",
    )
    .await?;
    let mut skew = cloud_request(good_points.clone());
    skew.candidates[2].approach_axis = v(0.5, 0.0, 1.0);
    expect_rejected(
        c,
        skew,
        Code::InvalidArgument,
        "candidates[2].approach_axis",
    )
    .await?;
    let mut missing = cloud_request(good_points.clone());
    missing.candidates[0].approach_axis = None;
    expect_rejected(
        c,
        missing,
        Code::InvalidArgument,
        "candidates[0].approach_axis",
    )
    .await?;

    let mut n0 = cloud_request(good_points.clone());
    n0.top_n = Some(0);
    expect_rejected(c, n0, Code::InvalidArgument, "top_n").await?;
    let mut n_big = cloud_request(good_points.clone());
    n_big.top_n = Some(4);
    expect_rejected(c, n_big, Code::InvalidArgument, "top_n").await?;

    // 0 means the default side (20 × 35 mm), so a zero beside a bad side
    // leaves the bad one to be named.
    for (w, h, field) in [
        (-5.0, 35.0, "pad.width_mm"),
        (20.0, -1.0, "pad.height_mm"),
        (0.0, f64::NAN, "pad.height_mm"),
    ] {
        let mut pad = cloud_request(good_points.clone());
        pad.pad = Some(pb::PadGeometry {
            width_mm: w,
            height_mm: h,
        });
        expect_rejected(c, pad, Code::InvalidArgument, field).await?;
    }

    let mut weights = cloud_request(good_points.clone());
    weights.weights = Some(pb::RankingWeights {
        delta: Some(1.5),
        ..Default::default()
    });
    expect_rejected(c, weights, Code::InvalidArgument, "weights.delta").await?;

    let mut bad_mesh = box_cloud_request();
    if let Some(pb::ObjectGeometry {
        shape: Some(Shape::Mesh(m)),
    }) = bad_mesh.object.as_mut()
    {
        m.indices[4] = 8; // the cuboid has vertices 0..8
    }
    expect_rejected(c, bad_mesh, Code::InvalidArgument, "object.mesh.indices[4]").await?;

    // 20 MiB of coordinates against the default 64 MiB limit is fine; the
    // over-size case is exercised with a server whose limit is small below.
    server.shutdown().await
}

#[tokio::test]
async fn over_size_message_is_resource_exhausted() -> anyhow::Result<()> {
    let mut config = phytac_server::Config::with_listen(([127, 0, 0, 1], 0).into());
    config.max_message_bytes = 1 << 20;
    let server = phytac_client::inproc::InProcessServer::start(config).await?;
    let mut client = pb::phytac_client::PhytacClient::connect(server.url())
        .await?
        .max_encoding_message_size(64 << 20);
    // 400,000 floats ≈ 1.6 MB on the wire.
    let big = cloud_request(vec![1.0; 400_000]);
    let err = client.rank_grasps(big).await.expect_err("must be refused");
    assert_eq!(err.code(), Code::ResourceExhausted, "{}", err.message());
    assert!(err.message().contains("limit"), "{}", err.message());
    let ok = client.rank_grasps(box_cloud_request()).await?;
    assert!(!ok.get_ref().ranked.is_empty(), "server keeps serving");
    server.shutdown().await
}

#[tokio::test]
async fn without_a_model_goals_are_refused_and_ranking_serves() -> anyhow::Result<()> {
    let mut config = phytac_server::Config::with_listen(([127, 0, 0, 1], 0).into());
    config.no_model = true;
    let server = phytac_client::inproc::InProcessServer::start(config).await?;
    let mut client = pb::phytac_client::PhytacClient::connect(server.url()).await?;
    let err = client
        .predict_tactile_goal(pb::PredictTactileGoalRequest::default())
        .await
        .expect_err("no model");
    assert_eq!(err.code(), Code::FailedPrecondition);
    assert!(err.message().contains("--no-model"), "{}", err.message());
    let info = client
        .get_model_info(pb::GetModelInfoRequest {})
        .await?
        .into_inner();
    assert!(!info.loaded);
    let err = client
        .servo_step(tokio_stream::iter(Vec::<pb::ServoRequest>::new()))
        .await
        .expect_err("no control encoder");
    assert_eq!(err.code(), Code::FailedPrecondition);
    assert!(err.message().contains("--no-model"), "{}", err.message());
    assert!(!client
        .rank_grasps(box_cloud_request())
        .await?
        .get_ref()
        .ranked
        .is_empty());
    server.shutdown().await
}

#[tokio::test]
async fn every_built_in_shape_ranks() -> anyhow::Result<()> {
    let (server, mut client) = server_and_client().await?;
    for name in shapes::NAMES {
        let mesh = shapes::built_in(name).expect("built-in");
        let resp = client
            .rank_grasps(mesh_request(&mesh, pb::SamplerOptions::default(), None))
            .await?
            .into_inner();
        assert!(!resp.ranked.is_empty(), "{name}");
        assert!(resp.ranked[0].in_contact, "{name}: best grasp touches");
    }
    server.shutdown().await
}
