//! PredictTactileGoal, GetModelInfo and CloseSession over real gRPC on
//! loopback with the shipped weights: shapes, determinism, batching of
//! concurrent calls, weight hashes, and every bad input the issue names,
//! each followed by a good call to show the server keeps serving.

use phytac_e2e::server_and_client;
use phytac_proto::v1::{self as pb, image::Data};
use sha2::{Digest, Sha256};
use tonic::Code;

fn raw(width: u32, height: u32, channels: u32, data: Vec<u8>) -> Option<pb::Image> {
    Some(pb::Image {
        data: Some(Data::Raw(pb::RawImage {
            width,
            height,
            channels,
            data,
        })),
    })
}

/// A 100×175 difference image: mid-grey with a bright disc (an imprint).
fn frame() -> Vec<u8> {
    let (w, h) = (100usize, 175usize);
    let mut d = vec![109u8; w * h * 3];
    for y in 0..h {
        for x in 0..w {
            let r2 = (x as f64 - 50.0).powi(2) + (y as f64 - 90.0).powi(2);
            if r2 < 400.0 {
                d[(y * w + x) * 3] = 150;
                d[(y * w + x) * 3 + 1] = 120;
            }
        }
    }
    d
}

fn good_request() -> pb::PredictTactileGoalRequest {
    let depth: Vec<u8> = (0..80 * 140)
        .flat_map(|i| {
            if i % 80 > 20 && i % 80 < 60 {
                [68u8, 1, 84]
            } else {
                [0, 0, 0]
            }
        })
        .collect();
    pb::PredictTactileGoalRequest {
        first_contact: raw(100, 175, 3, frame()),
        contact_depth: raw(80, 140, 3, depth),
        mass_g: 16.7,
        texture: "PLA".into(),
        ddim_steps: Some(10),
        seed: 42,
        ..Default::default()
    }
}

#[tokio::test]
async fn goal_has_model_shape_is_deterministic_and_opens_a_session() -> anyhow::Result<()> {
    let (server, mut client) = server_and_client().await?;
    let info = client
        .get_model_info(pb::GetModelInfoRequest {})
        .await?
        .into_inner();
    assert!(info.loaded, "shipped weights are loaded");
    let a = client
        .predict_tactile_goal(good_request())
        .await?
        .into_inner();
    let b = client
        .predict_tactile_goal(good_request())
        .await?
        .into_inner();
    let goal = a.goal.as_ref().expect("goal image");
    assert_eq!(
        (goal.width, goal.height, goal.channels),
        (info.image_width, info.image_height, 3)
    );
    assert_eq!(
        goal.data.len() as u32,
        info.image_width * info.image_height * 3
    );
    let lat = a.goal_latent.as_ref().expect("latent");
    assert_eq!(lat.shape, info.latent_shape);
    assert_eq!(lat.values.len() as u32, lat.shape.iter().product::<u32>());
    assert!(lat.values.iter().all(|v| v.is_finite()));
    assert_eq!(a.goal, b.goal, "same inputs and seed, same goal");
    assert!(a.session_id.is_empty(), "no session unless asked");

    // A session is opened on request and closed once.
    let mut req = good_request();
    req.open_session = true;
    let s = client.predict_tactile_goal(req).await?.into_inner();
    assert_eq!(s.session_id.len(), 32);
    let closed = client
        .close_session(pb::CloseSessionRequest {
            session_id: s.session_id.clone(),
        })
        .await?;
    assert_eq!(closed.into_inner().frames, 0);
    let again = client
        .close_session(pb::CloseSessionRequest {
            session_id: s.session_id,
        })
        .await;
    assert_eq!(again.map(drop).unwrap_err().code(), Code::NotFound);
    server.shutdown().await
}

#[tokio::test]
async fn concurrent_goals_are_all_answered() -> anyhow::Result<()> {
    let (server, client) = server_and_client().await?;
    let mut tasks = Vec::new();
    for seed in 0..8u64 {
        let mut c = client.clone();
        tasks.push(tokio::spawn(async move {
            let mut req = good_request();
            req.seed = seed;
            // Two draws, not the default sixteen: this test is about every
            // concurrent call being answered, and eight calls of sixteen
            // draws in the debug build can outlast the server's 30 s unary
            // deadline on a loaded two-core CI machine.
            req.samples = Some(2);
            c.predict_tactile_goal(req).await.map(|r| r.into_inner())
        }));
    }
    let mut latents = Vec::new();
    for t in tasks {
        latents.push(t.await??.goal_latent.expect("latent").values);
    }
    // Different seeds start from different noise.
    assert!(latents.windows(2).any(|w| w[0] != w[1]));
    server.shutdown().await
}

#[tokio::test]
async fn model_info_hashes_the_shipped_files() -> anyhow::Result<()> {
    let (server, mut client) = server_and_client().await?;
    let info = client
        .get_model_info(pb::GetModelInfoRequest {})
        .await?
        .into_inner();
    let dir = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../models/weights");
    // Phy-LDM's config and two networks, and the control encoder's two files.
    let mut names: Vec<&str> = info.weights.iter().map(|w| w.name.as_str()).collect();
    names.sort();
    assert_eq!(
        names,
        [
            "control.json",
            "control.safetensors",
            "phy_ldm.json",
            "unet.safetensors",
            "vae.safetensors"
        ]
    );
    assert_eq!(info.control_latent.len(), 3);
    for w in &info.weights {
        let bytes = std::fs::read(dir.join(&w.name))?;
        let hex: String = Sha256::digest(&bytes)
            .iter()
            .map(|b| format!("{b:02x}"))
            .collect();
        assert_eq!(w.sha256, hex, "{}", w.name);
        assert_eq!(w.bytes, bytes.len() as u64);
    }
    let meta: serde_json::Value = serde_json::from_str(&info.training_metadata_json)?;
    assert!(
        meta.get("train_pairs").is_some(),
        "training metadata travels"
    );
    // Whether the goal model takes a lever arm is its config's word.
    let config: serde_json::Value =
        serde_json::from_slice(&std::fs::read(dir.join("phy_ldm.json"))?)?;
    assert_eq!(
        info.takes_lever_arm,
        config["unet"]["lever_arm_scale_mm"].is_number()
    );
    server.shutdown().await
}

#[tokio::test]
async fn bad_goal_inputs_are_invalid_argument_and_the_server_keeps_serving() -> anyhow::Result<()> {
    let (server, mut client) = server_and_client().await?;
    let mut png_garbage = b"\x89PNG\r\n\x1a\n".to_vec();
    png_garbage.extend_from_slice(b"garbage that is not a PNG stream");
    type Mutation = Box<dyn Fn(&mut pb::PredictTactileGoalRequest)>;
    let cases: Vec<(&str, Mutation)> = vec![
        ("first_contact", Box::new(|r| r.first_contact = None)),
        (
            "first_contact",
            Box::new(|r| r.first_contact = raw(100, 175, 4, vec![0; 100 * 175 * 4])),
        ),
        (
            "first_contact",
            Box::new(|r| r.first_contact = raw(0, 0, 3, vec![])),
        ),
        (
            "first_contact",
            Box::new(|r| r.first_contact = raw(5000, 5000, 3, vec![0; 30])),
        ),
        (
            "first_contact",
            Box::new(|r| r.first_contact = raw(100, 175, 3, vec![0; 17])),
        ),
        (
            "first_contact",
            Box::new(move |r| {
                r.first_contact = Some(pb::Image {
                    data: Some(Data::Encoded(png_garbage.clone())),
                })
            }),
        ),
        (
            "contact_depth",
            Box::new(|r| {
                r.contact_depth = Some(pb::Image {
                    data: Some(Data::Encoded(b"GIF89a".to_vec())),
                })
            }),
        ),
        ("mass_g", Box::new(|r| r.mass_g = f64::NAN)),
        ("mass_g", Box::new(|r| r.mass_g = -3.0)),
        ("mass_g", Box::new(|r| r.mass_g = 0.0)),
        ("ddim_steps", Box::new(|r| r.ddim_steps = Some(0))),
        ("ddim_steps", Box::new(|r| r.ddim_steps = Some(1001))),
        ("samples", Box::new(|r| r.samples = Some(0))),
        ("samples", Box::new(|r| r.samples = Some(17))),
        (
            "command_mm",
            Box::new(|r| r.command_mm = Some(f64::INFINITY)),
        ),
        (
            "lever_arm_mm",
            Box::new(|r| r.lever_arm_mm = Some(f64::NAN)),
        ),
        ("lever_arm_mm", Box::new(|r| r.lever_arm_mm = Some(-0.5))),
        ("lever_arm_mm", Box::new(|r| r.lever_arm_mm = Some(1.0e4))),
        (
            "session_options.max_step_mm",
            Box::new(|r| {
                r.open_session = true;
                r.session_options = Some(pb::ServoOptions {
                    max_step_mm: Some(-1.0),
                    ..Default::default()
                });
            }),
        ),
        (
            "session_options.max_force_ratio",
            Box::new(|r| {
                r.open_session = true;
                r.session_options = Some(pb::ServoOptions {
                    max_force_ratio: Some(0.5),
                    ..Default::default()
                });
            }),
        ),
    ];
    for (field, mutate) in cases {
        let mut req = good_request();
        mutate(&mut req);
        let err = client
            .predict_tactile_goal(req)
            .await
            .map(drop)
            .unwrap_err();
        assert_eq!(err.code(), Code::InvalidArgument, "{field}: {err:?}");
        assert!(
            err.message().contains(field),
            "message names {field}: {}",
            err.message()
        );
        let ok = client.predict_tactile_goal(good_request()).await?;
        assert!(
            ok.into_inner().goal.is_some(),
            "serving after the bad {field}"
        );
    }
    server.shutdown().await
}

/// GetModelInfo names the servo's input and what each kind of frame costs
/// this server: every encoding at the input size and the native size,
/// JPEG at eight times the input, cheapest first, each with its bytes
/// (raw: three a pixel).
#[tokio::test]
async fn model_info_lists_frame_costs_cheapest_first() -> anyhow::Result<()> {
    let (server, mut client) = server_and_client().await?;
    let info = client
        .get_model_info(pb::GetModelInfoRequest {})
        .await?
        .into_inner();
    let (w, h) = (info.control_image_width, info.control_image_height);
    assert!(w > 0 && h > 0, "the servo's input is named");
    let costs = &info.frame_costs;
    let has = |encoding: &str, width: u32, height: u32| {
        costs
            .iter()
            .any(|c| c.encoding == encoding && (c.width, c.height) == (width, height))
    };
    for encoding in ["raw", "png", "jpeg"] {
        assert!(has(encoding, 400, 700), "{encoding} at the sensor's size");
    }
    assert!(
        has("raw", w, h) && has("png", w, h),
        "the input size itself"
    );
    assert!(
        has("jpeg", 8 * w, 8 * h),
        "JPEG at 1/8 straight to the input"
    );
    assert!(
        costs.windows(2).all(|p| p[0].micros <= p[1].micros),
        "cheapest first: {costs:?}"
    );
    for c in costs {
        assert!(c.micros > 0.0 && c.micros.is_finite(), "{c:?}");
        if c.encoding == "raw" {
            assert_eq!(c.bytes, u64::from(c.width * c.height * 3), "{c:?}");
        } else {
            assert!(c.bytes > 0, "{c:?}");
        }
    }
    server.shutdown().await
}
