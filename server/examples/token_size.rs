//! How large a resume token grows through one synthetic grasp: 60
//! closing frames of a growing imprint, 6 preload frames, 54 lift frames
//! of an imprint that slides, every answer's token issued as the server
//! issues it (the session's options, its servo and lift state). Prints
//! sizes in bytes.
//!
//! `cargo run --release -p phytac-server --example token_size`

use candle_core::Device;
use phytac_models::control::ControlModel;
use phytac_proto::v1 as pb;
use phytac_server::servo::resume::{issue, Payload, ResumeKey};
use phytac_server::servo::state::{FrameInput, GraspPhase, ServoState};
use phytac_server::servo::SessionOptions;

fn blob(fw: u32, fh: u32, amp: f64, dx: f64) -> pb::Image {
    let mut data = vec![110u8; (fw * fh * 3) as usize];
    for y in 0..fh {
        for x in 0..fw {
            let r =
                (f64::from(x) - f64::from(fw) / 2.0 - dx).hypot(f64::from(y) - f64::from(fh) / 2.0);
            let v = 110.0 + amp * (-(r / (0.15 * f64::from(fw))).powi(2)).exp();
            data[((y * fw + x) * 3) as usize] = v as u8;
        }
    }
    pb::Image {
        data: Some(pb::image::Data::Raw(pb::RawImage {
            width: fw,
            height: fh,
            channels: 3,
            data,
        })),
    }
}

fn main() -> anyhow::Result<()> {
    let dir = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../models/weights");
    let model = ControlModel::load(&dir, &Device::Cpu)?;
    let (w, h) = (
        model.config.image_width as u32,
        model.config.image_height as u32,
    );
    let images = phytac_server::images::ImageLimits::default();
    let goal = images.decode(Some(&blob(100, 175, 80.0, 0.0)), "g", w, h)?;
    let z_goal = model.encode(&[&goal])?.remove(0);
    let options = SessionOptions::default();
    let mut state = ServoState::new(&model, z_goal, &options)?;
    let key = ResumeKey::new(&[7u8; 32])?;
    let mut most = 0;
    // The opening the robot would feed back: the start plus every answer.
    let mut fb = 40.0;
    for step in 1..=120u64 {
        let (phase, amp, dx, accel) = if step <= 60 {
            (GraspPhase::Closing, 20.0 + step as f64, 0.0, 0.0)
        } else if step <= 66 {
            (GraspPhase::Preload, 80.0, 0.0, 0.0)
        } else {
            (GraspPhase::Lifting, 80.0, (step - 66) as f64 * 0.3, 2.0)
        };
        let x = images.decode(Some(&blob(100, 175, amp, dx)), "f", w, h)?;
        let z = model.encode(&[&x])?.remove(0);
        let r = state.frame(
            &model,
            FrameInput {
                latent: &z,
                image: &x,
                feedback_mm: fb,
                step,
                phase,
                accel_mps2: accel,
                command_mm: None,
            },
        );
        if let Ok(a) = &r {
            fb += a.command.delta_u_mm;
        }
        let t = issue(
            &key,
            Payload {
                session_id: "0123456789abcdef0123456789abcdef".into(),
                weights: "w".repeat(64),
                issued_ms: 0,
                options,
                frames: step,
                servo: state.clone(),
            },
        );
        most = most.max(t.len());
        if step % 20 == 0 || step == 61 || step == 67 {
            println!("step {step} {:?} token {} bytes", phase, t.len());
        }
        if r.is_err() {
            println!("refused at {step}");
            break;
        }
    }
    println!("largest {most}");
    Ok(())
}
