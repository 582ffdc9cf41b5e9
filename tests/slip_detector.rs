//! The server's slip detector on the simulator's rendered lift frames, at
//! the control encoder's resolution as the service reads them: over every
//! library object, a lift that holds with margin is never flagged, and a
//! lift that slips is flagged within 3 frames of the gross slip's onset.
//! Prints the latency and false-alarm figures it measured.

use std::sync::OnceLock;

use phytac_client::episode::LiftPlan;
use phytac_client::sim::{
    contact::GraspContact,
    grasp_physics::{slip_force, Load},
    lift::{lift_at_closure, lift_profile, LiftGeometry, LiftParams, LiftState},
    objects::library,
    sensor::{SensorNoise, SensorParams},
    trial::{draw_trial, Scene},
};
use phytac_server::servo::slip::{LiftWatch, SlipConfig, SlipVerdict};
use rand::SeedableRng;

/// The control encoder's input size.
const CONTROL: (u32, u32) = (32, 56);

struct Case {
    object: String,
    /// Frame (from 0) of the first gross slide, if any.
    onset: Option<usize>,
    /// Frame (from 0) the object first turned in the grasp, if any.
    turned: Option<usize>,
    /// Frame (from 0) of the first flag, if any.
    flagged: Option<usize>,
}

/// One library object's grasp, as every lift set below starts from it:
/// the scene, its trial draw and the contact are the same for each ratio,
/// so they are built once (building them is most of the cost of a set).
struct Prepared {
    object: String,
    seed: u64,
    contact: GraspContact,
    load: Load,
    geometry: LiftGeometry,
}

/// Every library object's grasp, built once and shared by the tests.
fn prepared() -> anyhow::Result<&'static [Prepared]> {
    static PREPARED: OnceLock<Result<Vec<Prepared>, String>> = OnceLock::new();
    let built = PREPARED.get_or_init(|| {
        let sensor = SensorParams::default();
        let mut all = Vec::new();
        for (i, spec) in library().into_iter().enumerate() {
            let scene = Scene::new(spec).map_err(|e| e.to_string())?;
            let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(i as u64);
            let Some(trial) = draw_trial(&scene, &mut rng) else {
                continue;
            };
            all.push(Prepared {
                object: scene.spec.name.clone(),
                seed: i as u64,
                contact: scene.contact(&trial.actual, &sensor),
                load: scene.load(&trial.actual, trial.friction),
                geometry: LiftGeometry::new(&trial.actual, &scene.spec.center_of_mass),
            });
        }
        Ok(all)
    });
    built.as_deref().map_err(|e| anyhow::anyhow!("{e}"))
}

/// Lifts every library object at `ratio`·F_slip (of the lift's peak) with
/// a fixed grip, through the default lift plan at peak `accel`, and runs
/// the detector over the frames.
fn lifts(ratio: f64, accel: f64) -> anyhow::Result<Vec<Case>> {
    let sensor = SensorParams::default();
    let plan = LiftPlan::default();
    let profile = lift_profile(accel, plan.ramp, plan.hold, plan.coast);
    let config = SlipConfig::default();
    let mut cases = Vec::new();
    for grasp in prepared()? {
        let (contact, load) = (&grasp.contact, &grasp.load);
        let Some((_, f_slip)) = slip_force(contact, load, accel, 15.0) else {
            continue;
        };
        let closure = contact.closure_for_force(ratio * f_slip);
        let physics = LiftState::new(LiftParams::default(), grasp.geometry);
        let mut noise = SensorNoise::new(&sensor, grasp.seed);
        let (rest, frames) = lift_at_closure(
            contact, closure, load, &profile, physics, &sensor, &mut noise,
        );
        let mut watch = LiftWatch::default();
        watch.closing_frame(&rest.resize(CONTROL.0, CONTROL.1)?, 40.0, 1.0, true);
        let mut flagged = None;
        for (k, (_, image)) in frames.iter().enumerate() {
            let (reading, verdict) =
                watch.lift_frame(&image.resize(CONTROL.0, CONTROL.1)?, profile[k], &config);
            if std::env::var_os("PHYTAC_DEBUG_SLIP").is_some() {
                println!(
                    "{} {k} {:?} {reading:?} {verdict:?}",
                    grasp.object, frames[k].0
                );
            }
            if verdict != SlipVerdict::Holds && flagged.is_none() {
                flagged = Some(k);
            }
        }
        cases.push(Case {
            object: grasp.object.clone(),
            onset: frames.iter().position(|(f, _)| f.slipping),
            turned: frames.iter().position(|(f, _)| f.turning),
            flagged,
        });
    }
    Ok(cases)
}

#[test]
fn lifts_at_the_goal_margin_are_rarely_flagged() -> anyhow::Result<()> {
    // The goal's own margin, 1.1·F_slip: the patch's edge slips through
    // the lift's peak, so a flag here is a false alarm of the incipient
    // rule by design, counted.
    let cases = lifts(1.1, 2.0)?;
    let flagged: Vec<&str> = cases
        .iter()
        .filter(|c| c.flagged.is_some() && c.onset.is_none() && c.turned.is_none())
        .map(|c| c.object.as_str())
        .collect();
    println!(
        "held at 1.1·F_slip: {} of {} lifts flagged {flagged:?}",
        flagged.len(),
        cases.len()
    );
    assert!(flagged.len() * 4 <= cases.len(), "{flagged:?}");
    Ok(())
}

#[test]
fn lifts_with_margin_are_never_flagged() -> anyhow::Result<()> {
    for ratio in [1.2, 1.5] {
        let cases = lifts(ratio, 2.0)?;
        assert!(cases.len() >= 30, "{} objects lifted", cases.len());
        for c in &cases {
            assert_eq!(c.onset, None, "{}: slips at {ratio}·F_slip", c.object);
            assert_eq!(c.turned, None, "{}: turns at {ratio}·F_slip", c.object);
        }
        let false_alarms: Vec<&str> = cases
            .iter()
            .filter(|c| c.flagged.is_some())
            .map(|c| c.object.as_str())
            .collect();
        println!(
            "held at {ratio}·F_slip: {} of {} lifts flagged {false_alarms:?}",
            false_alarms.len(),
            cases.len()
        );
        assert!(false_alarms.is_empty(), "false alarms: {false_alarms:?}");
    }
    Ok(())
}

#[test]
fn lifts_that_slip_are_flagged_within_three_frames_of_the_onset() -> anyhow::Result<()> {
    for ratio in [0.8, 0.9, 0.97] {
        let cases = lifts(ratio, 2.0)?;
        let slipping: Vec<&Case> = cases.iter().filter(|c| c.onset.is_some()).collect();
        assert!(
            slipping.len() * 2 >= cases.len(),
            "at {ratio}·F_slip {} of {} lifts slide",
            slipping.len(),
            cases.len()
        );
        let mut latencies = Vec::new();
        for c in &slipping {
            let onset = c.onset.unwrap_or(0);
            let flagged = c
                .flagged
                .unwrap_or_else(|| panic!("{}: a slip from frame {onset} never flagged", c.object));
            latencies.push(flagged as i64 - onset as i64);
        }
        latencies.sort_unstable();
        // A turn alone (the object pivoting about the closing axis) shows
        // in a difference image only as far as the imprint is not round:
        // counted, not required.
        let turns: Vec<&Case> = cases
            .iter()
            .filter(|c| c.onset.is_none() && c.turned.is_some())
            .collect();
        let seen = turns
            .iter()
            .filter(|c| c.flagged.is_some_and(|f| f <= c.turned.unwrap_or(0) + 3))
            .count();
        println!(
            "turning only at {ratio}·F_slip: {} lifts, {seen} flagged within 3 frames",
            turns.len()
        );
        println!(
            "slipping at {ratio}·F_slip: {} lifts, detection latency (frames after onset; negative: before) median {} max {} all {latencies:?}",
            slipping.len(),
            latencies[latencies.len() / 2],
            latencies[latencies.len() - 1],
        );
        assert!(latencies.iter().all(|&l| l <= 3), "{latencies:?}");
    }
    Ok(())
}
