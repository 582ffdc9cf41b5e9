//! Where one ServoStep frame's CPU time goes, in process: image check and
//! resize, E_p (candle's network and the fast inference path), and the
//! controller (RLS + Riccati) while closing, and the slip watch (image
//! registration) while lifting; and the closing law alone with the
//! fingers' lag modelled and without, on one synthetic approach. Prints
//! medians in µs.
//!
//! `cargo run --release -p phytac-server --example servo_frame_cost`

use std::time::Instant;

use candle_core::Device;
use nalgebra::DVector;
use phytac_models::control::ControlModel;
use phytac_proto::v1 as pb;
use phytac_server::servo::controller::{Controller, ControllerConfig};
use phytac_server::servo::rls::RlsConfig;
use phytac_server::servo::state::{FrameInput, GraspPhase, ServoState};
use phytac_server::servo::SessionOptions;

fn median(mut v: Vec<f64>) -> f64 {
    v.sort_by(f64::total_cmp);
    v[v.len() / 2]
}

fn main() -> anyhow::Result<()> {
    let dir = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../models/weights");
    let model = ControlModel::load(&dir, &Device::Cpu)?;
    let (w, h) = (
        model.config.image_width as u32,
        model.config.image_height as u32,
    );
    for (fw, fh, reference) in [(100u32, 175u32, true), (100, 175, false), (400, 700, false)] {
        // A round imprint on the grey: the slip watch registers it.
        let mut data = vec![110u8; (fw * fh * 3) as usize];
        for y in 0..fh {
            for x in 0..fw {
                let r =
                    (f64::from(x) - f64::from(fw) / 2.0).hypot(f64::from(y) - f64::from(fh) / 2.0);
                let v = 110.0 + 80.0 * (-(r / (0.15 * f64::from(fw))).powi(2)).exp();
                data[((y * fw + x) * 3) as usize] = v as u8;
            }
        }
        let img = pb::Image {
            data: Some(pb::image::Data::Raw(pb::RawImage {
                width: fw,
                height: fh,
                channels: 3,
                data,
            })),
        };
        let images = phytac_server::images::ImageLimits::default();
        let goal = images.decode(Some(&img), "g", w, h)?;
        let z_goal = model.encode(&[&goal])?.remove(0);
        let mut state = ServoState::new(&model, z_goal, &SessionOptions::default())?;
        let (mut t_img, mut t_enc, mut t_ctl, mut t_lift) =
            (Vec::new(), Vec::new(), Vec::new(), Vec::new());
        for step in 1..=2000u64 {
            let t0 = Instant::now();
            let x = images.decode(Some(&img), "f", w, h)?;
            let t1 = Instant::now();
            let z = if reference {
                model.encode_reference(&[&x])?.remove(0)
            } else {
                model.encode(&[&x])?.remove(0)
            };
            let t2 = Instant::now();
            // The first half closes (the goal is this frame: HOLD after
            // τ frames), the second lifts.
            let lifting = step > 1000;
            let input = FrameInput {
                latent: &z,
                image: &x,
                feedback_mm: 40.0 - step as f64 * 1e-4,
                step,
                phase: if lifting {
                    GraspPhase::Lifting
                } else {
                    GraspPhase::Closing
                },
                accel_mps2: if lifting { 2.0 } else { 0.0 },
                command_mm: None,
            };
            state.frame(&model, input)?;
            let t3 = Instant::now();
            t_img.push((t1 - t0).as_secs_f64() * 1e6);
            t_enc.push((t2 - t1).as_secs_f64() * 1e6);
            if lifting {
                t_lift.push((t3 - t2).as_secs_f64() * 1e6);
            } else {
                t_ctl.push((t3 - t2).as_secs_f64() * 1e6);
            }
        }
        println!(
            "{fw}×{fh} ({}): image check + resize {:.0} µs, E_p {:.0} µs, controller {:.0} µs closing, {:.0} µs lifting (medians of 2000 / 1000 / 1000)",
            if reference { "E_p by candle" } else { "E_p by the fast path" },
            median(t_img),
            median(t_enc),
            median(t_ctl),
            median(t_lift)
        );
    }
    // The law alone, one step per frame of a lagging approach to a goal
    // 1.5 mm away (e along B0, so that it can be zeroed), repeated: its
    // identification and Riccati solve are what the lag model enlarges.
    let (a0, b0) = (model.config.a0(), model.config.b0());
    for lag in [2.4, 0.0] {
        let config = ControllerConfig {
            finger_lag_frames: lag,
            ..ControllerConfig::default()
        };
        let mut times = Vec::new();
        for _ in 0..50 {
            let mut ctrl = Controller::new(&a0, &b0, config, RlsConfig::default())?;
            let (mut e, mut u, mut v): (DVector<f64>, f64, f64) = (b0.column(0) * 1.5, 40.0, 0.0);
            for _ in 0..40 {
                let t0 = Instant::now();
                let cmd = ctrl.step(&e, u, 1.0);
                times.push(t0.elapsed().as_secs_f64() * 1e6);
                v = 0.66 * v + 0.34 * cmd.delta_u_mm;
                u += v;
                e += b0.column(0) * v;
            }
        }
        println!(
            "closing law, finger lag {lag} frames: {:.1} µs a frame (median of {})",
            median(times.clone()),
            times.len()
        );
    }
    Ok(())
}
