//! The contract as a third-party client meets it, over real gRPC on
//! loopback, one test per class of fault a client generated from the proto
//! found: a value that is valid as a double and not as the model's float,
//! an over-size servo frame, deadlines, contact where the pads cannot
//! reach, and images the proto does not take. Each ends with a good call.

use phytac_client::inproc::InProcessServer;
use phytac_e2e::{imprint_pixels as imprint, server_and_client};
use phytac_proto::v1::{self as pb, image::Data, phytac_client::PhytacClient, servo_request::Msg};
use tonic::{transport::Channel, Code};

use super::common::{assert_serving, open};

fn raw_image(width: u32, height: u32, data: Vec<u8>) -> Option<pb::Image> {
    Some(pb::Image {
        data: Some(Data::Raw(pb::RawImage {
            width,
            height,
            channels: 3,
            data,
        })),
    })
}

fn encoded(bytes: Vec<u8>) -> Option<pb::Image> {
    Some(pb::Image {
        data: Some(Data::Encoded(bytes)),
    })
}

/// A cheap goal request: two DDIM steps of `samples` draws.
fn goal_request(samples: u32) -> pb::PredictTactileGoalRequest {
    pb::PredictTactileGoalRequest {
        first_contact: raw_image(100, 175, imprint(15.0)),
        contact_depth: raw_image(100, 175, imprint(20.0)),
        mass_g: 40.0,
        texture: "PLA".into(),
        ddim_steps: Some(2),
        samples: Some(samples),
        seed: 7,
        ..Default::default()
    }
}

fn png_of(colour: png::ColorType, width: u32, height: u32, data: &[u8]) -> anyhow::Result<Vec<u8>> {
    let mut out = Vec::new();
    let mut enc = png::Encoder::new(&mut out, width, height);
    enc.set_color(colour);
    enc.set_depth(png::BitDepth::Eight);
    let mut w = enc.write_header()?;
    w.write_image_data(data)?;
    w.finish()?;
    Ok(out)
}

fn assert_refused(result: Result<impl std::fmt::Debug, tonic::Status>, code: Code, starts: &str) {
    match result {
        Ok(r) => panic!("expected {code:?} starting {starts:?}, got an answer: {r:?}"),
        Err(s) => {
            assert_eq!(s.code(), code, "{}", s.message());
            assert!(
                s.message().starts_with(starts),
                "{starts:?}: {}",
                s.message()
            );
        }
    }
}

/// Class 1: a mass positive as a double but 0 as the model's f32, and a
/// command finite as a double but infinite as an f32, sent at the same
/// moment as good requests, fail alone, named, and every good request is
/// answered.
#[tokio::test]
async fn values_that_break_the_models_floats_fail_only_their_own_request() -> anyhow::Result<()> {
    let (server, client) = server_and_client().await?;
    let mut calls = Vec::new();
    for i in 0..8u64 {
        let mut c = client.clone();
        let mut req = goal_request(1);
        req.seed = i;
        calls.push(tokio::spawn(
            async move { c.predict_tactile_goal(req).await },
        ));
    }
    let mut tiny_mass = goal_request(1);
    tiny_mass.mass_g = 1e-50;
    let mut huge_command = goal_request(1);
    huge_command.command_mm = Some(1e39);
    let bad = [(tiny_mass, "mass_g"), (huge_command, "command_mm")].map(|(req, field)| {
        let mut c = client.clone();
        (
            field,
            tokio::spawn(async move { c.predict_tactile_goal(req).await }),
        )
    });
    for call in calls {
        let goal = call.await??.into_inner();
        assert!(goal.goal.is_some_and(|g| !g.data.is_empty()));
    }
    for (field, call) in bad {
        assert_refused(call.await?, Code::InvalidArgument, field);
    }
    server.shutdown().await
}

/// A servo frame of `step` with `image`, at 40 mm of feedback.
fn frame(step: u64, image: Option<pb::Image>) -> pb::ServoRequest {
    pb::ServoRequest {
        msg: Some(Msg::Frame(pb::TactileFrame {
            step,
            image,
            feedback_mm: 40.0,
            ..Default::default()
        })),
    }
}

/// The first message of a stream that starts with `start`.
fn start_message(start: pb::ServoStart) -> pb::ServoRequest {
    pb::ServoRequest {
        msg: Some(Msg::Start(start)),
    }
}

/// Class 2: a frame over the message limit is answered RESOURCE_EXHAUSTED
/// (not an OK end without an answer), and the session goes on from its
/// last good frame on a new stream.
#[tokio::test]
async fn an_over_size_servo_frame_is_resource_exhausted_and_the_session_goes_on(
) -> anyhow::Result<()> {
    let mut config = phytac_server::Config::with_listen(([127, 0, 0, 1], 0).into());
    config.max_message_bytes = 256 << 10;
    let server = InProcessServer::start(config).await?;
    let mut client = PhytacClient::connect(server.url())
        .await?
        .max_encoding_message_size(64 << 20);
    let mut stream = open(
        &mut client,
        start_message(pb::ServoStart {
            goal: raw_image(100, 175, imprint(25.0)),
            ..Default::default()
        }),
    )
    .await?;
    let first = stream
        .send(frame(1, raw_image(100, 175, imprint(5.0))))
        .await?;
    let id = first.session_id.clone();
    // 400 × 700 raw RGB: 840 kB, over the 256 kB limit.
    let big = stream
        .send(frame(2, raw_image(400, 700, vec![110; 400 * 700 * 3])))
        .await;
    assert_refused(
        big,
        Code::ResourceExhausted,
        "message over the server's size limit",
    );
    let mut again = open(
        &mut client,
        start_message(pb::ServoStart {
            session_id: id.clone(),
            ..Default::default()
        }),
    )
    .await?;
    let next = again
        .send(frame(2, raw_image(100, 175, imprint(6.0))))
        .await?;
    assert_eq!((next.session_id.as_str(), next.step), (id.as_str(), 2));
    drop((stream, again));
    server.shutdown().await
}

/// One gRPC call over plain HTTP/2 with a `grpc-timeout` header and no
/// timer of the client's own (tonic's client keeps one, which under load
/// can fire before the server's answer arrives and report CANCELLED on the
/// client's side): the gRPC status and message the server sent. With
/// `message` (encoded) the request body is that one message; without, the request
/// stream stays open and sends nothing.
async fn call_with_deadline(
    addr: std::net::SocketAddr,
    path: &str,
    message: Option<Vec<u8>>,
    grpc_timeout: &str,
) -> anyhow::Result<(i32, String)> {
    use http_body_util::{combinators::BoxBody, BodyExt};
    type Body = BoxBody<bytes::Bytes, std::convert::Infallible>;
    let body: Body = match message {
        Some(encoded) => {
            let mut frame = Vec::with_capacity(5 + encoded.len());
            frame.push(0);
            frame.extend_from_slice(&u32::try_from(encoded.len())?.to_be_bytes());
            frame.extend_from_slice(&encoded);
            http_body_util::Full::new(bytes::Bytes::from(frame)).boxed()
        }
        None => http_body_util::StreamBody::new(tokio_stream::pending::<
            Result<http_body::Frame<bytes::Bytes>, std::convert::Infallible>,
        >())
        .boxed(),
    };
    let client = hyper_util::client::legacy::Client::builder(hyper_util::rt::TokioExecutor::new())
        .http2_only(true)
        .build_http::<Body>();
    let request = tonic::codegen::http::Request::post(format!("http://{addr}{path}"))
        .header("content-type", "application/grpc")
        .header("te", "trailers")
        .header("grpc-timeout", grpc_timeout)
        .body(body)?;
    let response = client.request(request).await?;
    let status_of = |h: &tonic::codegen::http::HeaderMap| {
        tonic::Status::from_header_map(h).map(|s| (s.code() as i32, s.message().to_string()))
    };
    if let Some(status) = status_of(response.headers()) {
        return Ok(status);
    }
    let collected = response.into_body().collect().await?;
    let trailers = collected
        .trailers()
        .ok_or_else(|| anyhow::anyhow!("no trailers and no status"))?;
    status_of(trailers).ok_or_else(|| anyhow::anyhow!("trailers without grpc-status"))
}

/// Class 4: a call whose deadline passes is DEADLINE_EXCEEDED, every
/// time, whether the caller's deadline or the server's own timeout runs
/// out first (never CANCELLED, which means the caller gave up). A goal the
/// server foresees missing its deadline may be refused before it instead
/// (RESOURCE_EXHAUSTED), never CANCELLED either.
#[tokio::test]
async fn expired_calls_are_deadline_exceeded_whoever_set_the_deadline() -> anyhow::Result<()> {
    let (server, mut client) = server_and_client().await?;
    for _ in 0..10 {
        // A ServoStep stream that never sends its ServoStart: nothing
        // foresees its end, the deadline ends it.
        let (code, message) =
            call_with_deadline(server.addr(), "/phytac.v1.Phytac/ServoStep", None, "50m").await?;
        assert_eq!(Code::from_i32(code), Code::DeadlineExceeded, "{message}");
        assert!(
            message.starts_with("/phytac.v1.Phytac/ServoStep: the call's deadline of 45 ms"),
            "{message}"
        );
    }
    for _ in 0..10 {
        // Sixteen draws take far longer than 50 ms (docs/benchmarks.md).
        let (code, message) = call_with_deadline(
            server.addr(),
            "/phytac.v1.Phytac/PredictTactileGoal",
            Some(prost::Message::encode_to_vec(&goal_request(16))),
            "50m",
        )
        .await?;
        assert!(
            matches!(
                Code::from_i32(code),
                Code::DeadlineExceeded | Code::ResourceExhausted
            ),
            "{code}: {message}"
        );
    }
    let answered = client.predict_tactile_goal(goal_request(1)).await?;
    assert!(answered.get_ref().goal.is_some());
    server.shutdown().await?;

    let mut config = phytac_server::Config::with_listen(([127, 0, 0, 1], 0).into());
    config.request_timeout_s = 0.015;
    let server = InProcessServer::start(config).await?;
    let mut client = PhytacClient::connect(server.url()).await?;
    for _ in 0..10 {
        assert_refused(
            client.predict_tactile_goal(goal_request(16)).await,
            Code::DeadlineExceeded,
            "/phytac.v1.Phytac/PredictTactileGoal: the server's deadline of 15 ms",
        );
    }
    let info = client.get_model_info(pb::GetModelInfoRequest {}).await?;
    assert!(info.get_ref().loaded, "the server keeps serving");
    server.shutdown().await
}

fn v(x: f64, y: f64, z: f64) -> Option<pb::Vec3> {
    Some(pb::Vec3 { x, y, z })
}

/// A 40 × 30 × 60 mm box centred at the origin as a mesh.
fn box_request(candidates: Vec<pb::GraspCandidate>) -> pb::RankGraspsRequest {
    let mut req = phytac_client::rank::mesh_request(
        &phytac_client::mesh::Mesh::cuboid(20.0, 15.0, 30.0),
        pb::SamplerOptions::default(),
        None,
    );
    req.candidates = candidates;
    req
}

fn closing_along_x(x: f64, score: f64) -> pb::GraspCandidate {
    pb::GraspCandidate {
        center: v(x, 0.0, 0.0),
        closing_axis: v(1.0, 0.0, 0.0),
        approach_axis: v(0.0, 0.0, 1.0),
        width_mm: 50.0,
        score,
    }
}

/// Class 6: a candidate centred 200 mm off the box along its closing axis
/// has both open pads beyond the box (at x = 175 and 225 mm, the box
/// spans ±20 mm): nothing between them to touch. It is answered as out
/// of contact, after the centred grasp, with no patch points.
#[tokio::test]
async fn a_grasp_whose_pads_cannot_reach_the_object_is_not_in_contact() -> anyhow::Result<()> {
    let (server, mut client) = server_and_client().await?;
    let req = box_request(vec![
        closing_along_x(200.0, 0.99),
        closing_along_x(0.0, 0.5),
    ]);
    let ranked = client.rank_grasps(req).await?.into_inner().ranked;
    assert_eq!(ranked.len(), 2);
    assert_eq!((ranked[0].candidate_index, ranked[0].in_contact), (1, true));
    assert_eq!(
        (ranked[1].candidate_index, ranked[1].in_contact),
        (0, false)
    );
    let points = |f: &Option<pb::FingerContact>| f.as_ref().map_or(0, |f| f.num_points);
    assert_eq!(points(&ranked[1].left) + points(&ranked[1].right), 0);

    // With no candidates, an object wider than any opening the sampler may
    // use has no grasp: FAILED_PRECONDITION, as the proto lists it.
    let mut too_wide = box_request(vec![]);
    too_wide.sampler = Some(pb::SamplerOptions {
        max_width_mm: 10.0,
        ..Default::default()
    });
    assert_refused(
        client.rank_grasps(too_wide).await,
        Code::FailedPrecondition,
        "object: no force-closed antipodal grasp",
    );
    server.shutdown().await
}

/// Class 7: images as the proto states them. RGBA PNGs are taken (alpha
/// ignored), grey PNGs and JPEGs refused as not colour, a corrupt JPEG is
/// named a JPEG, each naming its field.
#[tokio::test]
async fn images_are_taken_and_refused_as_the_proto_states() -> anyhow::Result<()> {
    let (server, mut client) = server_and_client().await?;
    let rgb = imprint(15.0);
    let rgba: Vec<u8> = rgb
        .chunks_exact(3)
        .flat_map(|p| [p[0], p[1], p[2], 255])
        .collect();
    let mut with_rgba = goal_request(1);
    with_rgba.first_contact = encoded(png_of(png::ColorType::Rgba, 100, 175, &rgba)?);
    let from_rgba = client.predict_tactile_goal(with_rgba).await?.into_inner();
    let from_raw = client
        .predict_tactile_goal(goal_request(1))
        .await?
        .into_inner();
    assert_eq!(from_rgba.goal, from_raw.goal, "alpha is ignored");

    let grey: Vec<u8> = rgb.chunks_exact(3).map(|p| p[0]).collect();
    let mut with_grey = goal_request(1);
    with_grey.first_contact = encoded(png_of(png::ColorType::Grayscale, 100, 175, &grey)?);
    assert_refused(
        client.predict_tactile_goal(with_grey).await,
        Code::InvalidArgument,
        "first_contact: PNG of colour type Grayscale",
    );
    let mut grey_jpeg = Vec::new();
    jpeg_encoder::Encoder::new(&mut grey_jpeg, 90).encode(
        &grey,
        100,
        175,
        jpeg_encoder::ColorType::Luma,
    )?;
    let mut with_grey_jpeg = goal_request(1);
    with_grey_jpeg.contact_depth = encoded(grey_jpeg.clone());
    assert_refused(
        client.predict_tactile_goal(with_grey_jpeg).await,
        Code::InvalidArgument,
        "contact_depth: JPEG of colour type L8",
    );
    let mut colour_jpeg = Vec::new();
    jpeg_encoder::Encoder::new(&mut colour_jpeg, 90).encode(
        &rgb,
        100,
        175,
        jpeg_encoder::ColorType::Rgb,
    )?;
    let mut corrupt = colour_jpeg[..colour_jpeg.len() / 2].to_vec();
    corrupt.extend_from_slice(&[0x5a; 64]);
    let mut with_corrupt = goal_request(1);
    with_corrupt.first_contact = encoded(corrupt);
    assert_refused(
        client.predict_tactile_goal(with_corrupt).await,
        Code::InvalidArgument,
        "first_contact: JPEG decode failed",
    );
    server.shutdown().await
}

/// Past `--max-concurrent-calls` a call is refused at once with
/// RESOURCE_EXHAUSTED, saying why; health checks are never shed, so a
/// busy pod is not restarted by its probes.
#[tokio::test]
async fn past_the_call_limit_calls_are_shed_and_health_still_answers() -> anyhow::Result<()> {
    let mut config = phytac_server::Config::with_listen(([127, 0, 0, 1], 0).into());
    config.max_concurrent_calls = 1;
    let server = InProcessServer::start(config).await?;
    let client = PhytacClient::connect(server.url()).await?;
    let mut busy = client.clone();
    let slow = tokio::spawn(async move { busy.predict_tactile_goal(goal_request(16)).await });
    let mut shed = None;
    for _ in 0..50 {
        tokio::time::sleep(std::time::Duration::from_millis(10)).await;
        match client
            .clone()
            .get_model_info(pb::GetModelInfoRequest {})
            .await
        {
            Err(s) => {
                shed = Some(s);
                break;
            }
            Ok(_) => continue,
        }
    }
    let shed = shed.ok_or_else(|| anyhow::anyhow!("nothing was shed while a goal ran"))?;
    assert_eq!(shed.code(), Code::ResourceExhausted, "{}", shed.message());
    assert!(
        shed.message().starts_with("server busy: 1 calls in flight"),
        "{}",
        shed.message()
    );
    assert_serving(Channel::from_shared(server.url())?.connect().await?).await?;
    assert!(slow.await?.is_ok(), "the call in flight is answered");
    assert!(client
        .clone()
        .get_model_info(pb::GetModelInfoRequest {})
        .await
        .is_ok());
    server.shutdown().await
}

/// A goal whose expected answer, behind the work queued ahead of it, comes
/// after the call's deadline is refused at once with RESOURCE_EXHAUSTED,
/// not failed at the deadline; one with time enough is served.
#[tokio::test]
async fn goals_that_would_miss_their_deadline_are_shed_at_once() -> anyhow::Result<()> {
    let (server, mut client) = server_and_client().await?;
    // Times the batcher's row-steps.
    client.predict_tactile_goal(goal_request(16)).await?;
    let mut ahead = Vec::new();
    for _ in 0..4 {
        let mut c = client.clone();
        ahead.push(tokio::spawn(async move {
            c.predict_tactile_goal(goal_request(16)).await
        }));
    }
    tokio::time::sleep(std::time::Duration::from_millis(50)).await;
    let mut hurried = tonic::Request::new(goal_request(16));
    hurried.set_timeout(std::time::Duration::from_millis(300));
    let t0 = std::time::Instant::now();
    let refused = client.predict_tactile_goal(hurried).await;
    let took = t0.elapsed();
    assert_refused(
        refused,
        Code::ResourceExhausted,
        "goal queue: this goal would be ready in about",
    );
    assert!(
        took < std::time::Duration::from_millis(250),
        "refused after {took:?}, not at once"
    );
    let mut patient = tonic::Request::new(goal_request(1));
    patient.set_timeout(std::time::Duration::from_secs(30));
    assert!(client.predict_tactile_goal(patient).await.is_ok());
    for call in ahead {
        assert!(call.await?.is_ok(), "the queued goals are answered");
    }
    server.shutdown().await
}
