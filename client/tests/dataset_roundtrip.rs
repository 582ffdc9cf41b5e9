//! A tiny simulated data set, written and read back by the data-set crate's
//! reader — the same reader the real sample goes through.

use phytac_client::sim::{
    dataset::{generate, DatasetConfig, SENSOR_FILE},
    objects::library,
    sensor::SensorParams,
    trial::GripperParams,
};
use phytac_dataset::{Dataset, Truth, LEVER_ARM_FILE, TRUTH_FILE};
use phytac_image::RgbImage;

fn sensor_of_tiny() -> SensorParams {
    SensorParams {
        width: 40,
        height: 70,
        ..SensorParams::default()
    }
}

fn tiny(out: &std::path::Path, seed: u64) -> phytac_client::sim::dataset::DatasetSummary {
    let objects: Vec<_> = library()
        .into_iter()
        .filter(|o| ["Apple", "Screw1", "BreadRoll"].contains(&o.name.as_str()))
        .collect();
    let config = DatasetConfig {
        out: out.to_path_buf(),
        seed,
        sensor: sensor_of_tiny(),
        sensor_model: Default::default(),
        gripper: GripperParams::default(),
        stable_grasps: 6,
        threads: 2,
    };
    generate(&config, &objects, &|_| {}).expect("generates")
}

#[test]
fn tiny_dataset_round_trips_through_the_reader() {
    let dir = std::env::temp_dir().join(format!("phytac-ds-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    let summary = tiny(&dir, 5);
    assert_eq!(summary.trials.values().sum::<usize>(), 6);

    let ds = Dataset::open(&dir).expect("reads");
    assert_eq!(ds.trials.len(), 6);
    let pairs = ds.pairs();
    assert_eq!(pairs.len(), summary.pairs);
    for t in &ds.trials {
        assert_eq!(t.fingers.len(), 2);
        assert!(t.truth.is_some());
        let want_mass = match t.object.as_str() {
            "Apple" => 150.0,
            "Screw1" => 16.7,
            _ => 60.0,
        };
        assert_eq!(t.mass_g, want_mass);
        // The planner's lever arm is written, and it is a horizontal
        // offset inside the object (none here is 60 mm across).
        let lever = t.lever_arm_mm.expect("lever arm");
        assert!(
            (0.0..30.0).contains(&lever),
            "{}: lever arm {lever}",
            t.id()
        );
        for f in &t.fingers {
            // Every frame has one log row; best lies in the release, after
            // the first contact and before the slip.
            assert_eq!(f.frames.len(), t.log.len());
            assert!(f.start < f.best && f.best < f.end);
        }
        // Each finger records the sensor that rendered it.
        for side in ["L", "R"] {
            let path = dir.join(t.id()).join(side).join(SENSOR_FILE);
            let record: serde_json::Value =
                serde_json::from_str(&std::fs::read_to_string(&path).expect("sensor record"))
                    .expect("json");
            assert_eq!(record["model"], "original", "{}", path.display());
            let params: SensorParams =
                serde_json::from_value(record["params"].clone()).expect("sensor params");
            assert_eq!(params, sensor_of_tiny(), "{}", path.display());
        }
        // The truth file agrees with F.txt and its force at `best` is
        // 1.1·F_slip to within one frame's change.
        let truth: serde_json::Value = serde_json::from_str(
            &std::fs::read_to_string(t.truth.as_ref().expect("truth")).expect("read"),
        )
        .expect("json");
        let best = t.fingers[0].best as usize;
        assert_eq!(truth["best"].as_u64(), Some(best as u64));
        // The one truth type every reader uses reads the writer's file.
        let path = t.truth.as_ref().expect("truth");
        assert!(path.ends_with(TRUTH_FILE));
        let typed = Truth::read(path).expect("the shared truth type reads it");
        assert_eq!(typed.best as usize, best);
        assert_eq!(typed.frames.force_n.len(), t.log.len());
        assert_eq!(typed.frames.phase.len(), t.log.len());
        assert!(typed.lever_arm_mm.is_finite() && typed.lever_arm_mm >= 0.0);
        let forces: Vec<f64> = truth["frames"]["force_n"]
            .as_array()
            .expect("forces")
            .iter()
            .filter_map(|v| v.as_f64())
            .collect();
        let f_slip = truth["slip_force_n"].as_f64().expect("slip force");
        let step = (forces[best] - forces[best - 2]).abs();
        assert!(
            (forces[best] - 1.1 * f_slip).abs() <= step + 1e-9,
            "{}: F(best) {} vs 1.1·F_slip {}",
            t.id(),
            forces[best],
            1.1 * f_slip
        );
    }
    let img =
        RgbImage::from_png(&std::fs::read(&pairs[0].x_s).expect("x_s"), 1 << 20).expect("png");
    assert_eq!((img.width, img.height), (40, 70));

    // Deterministic for a seed: a second run writes the same bytes.
    let dir2 = dir.with_extension("again");
    let _ = std::fs::remove_dir_all(&dir2);
    tiny(&dir2, 5);
    for p in pairs.iter().take(20) {
        let rel = p.x_c.strip_prefix(&dir).expect("under root");
        assert_eq!(
            std::fs::read(&p.x_c).expect("a"),
            std::fs::read(dir2.join(rel)).expect("b"),
            "{}",
            rel.display()
        );
    }
    // A lever-arm file that is not a number stops the reader, naming it.
    let bad = dir.join(ds.trials[0].id()).join(LEVER_ARM_FILE);
    std::fs::write(&bad, "eleven").expect("write");
    let err = Dataset::open(&dir).expect_err("a malformed lever arm is an error");
    assert!(err.to_string().contains(LEVER_ARM_FILE), "{err}");
    let _ = std::fs::remove_dir_all(&dir);
    let _ = std::fs::remove_dir_all(&dir2);
}
