//! The data-set reader on the real Phy-Tac sample (two trials of Screw1).
//! Skips, saying so, when the sample is absent.

use std::path::Path;

use phytac_dataset::{sample_dir, Dataset};

fn sample() -> Option<Dataset> {
    let root = Path::new(env!("CARGO_MANIFEST_DIR")).join("..");
    match sample_dir(&root) {
        Some(dir) => Some(Dataset::open(&dir).expect("the real sample reads")),
        None => {
            eprintln!("SKIPPED: real sample not found (set PHYTAC_SAMPLE_DIR)");
            None
        }
    }
}

#[test]
fn reads_both_trials_with_their_frames_and_labels() {
    let Some(ds) = sample() else { return };
    assert_eq!(ds.trials.len(), 2);
    let t1 = &ds.trials[0];
    assert_eq!(
        (t1.category.as_str(), t1.object.as_str(), t1.trial.as_str()),
        ("Tool", "Screw1", "1")
    );
    assert!((t1.mass_g - 16.7).abs() < 1e-12);
    assert_eq!(t1.texture, "PLA");
    // The real sample records no grasp pose, so no lever arm.
    assert!(ds.trials.iter().all(|t| t.lever_arm_mm.is_none()));
    // Frame counts as listed in the sample: 156 and 170, one log row each.
    assert_eq!(t1.fingers.len(), 2);
    assert_eq!(t1.fingers[0].frames.len(), 156);
    assert_eq!(t1.log.len(), 156);
    assert_eq!(ds.trials[1].fingers[0].frames.len(), 170);
    assert_eq!(ds.trials[1].log.len(), 170);
    // F.txt of trial 1: L = 1 129 65, R = 10 130 70.
    let l = &t1.fingers[0];
    assert_eq!((l.side.as_str(), l.start, l.end, l.best), ("L", 1, 129, 65));
    let r = &t1.fingers[1];
    assert_eq!(
        (r.side.as_str(), r.start, r.end, r.best),
        ("R", 10, 130, 70)
    );
}

#[test]
fn pairs_follow_f_txt() {
    let Some(ds) = sample() else { return };
    let pairs = ds.pairs();
    // Every frame n in [start, end] pairs with best.
    let want: usize = ds
        .trials
        .iter()
        .flat_map(|t| &t.fingers)
        .map(|f| (f.start..=f.end).filter(|n| f.frames.contains(n)).count())
        .sum();
    assert_eq!(pairs.len(), want);
    let first = &pairs[0];
    assert_eq!(first.frame, 1);
    assert!(first.x_s.ends_with("L/difference/65.png"));
    assert!(first.x_c.exists() && first.x_s.exists() && first.contact_depth.exists());
    assert_eq!(first.texture, "PLA");
    assert_eq!(first.command_mm, Some(29.0));
}

#[test]
fn splits_keep_grasps_and_objects_whole() {
    let Some(ds) = sample() else { return };
    let (train, test) = ds.split_by_grasp(0.5, 1);
    assert_eq!((train.len(), test.len()), (1, 1));
    // One object only: holding out whole objects leaves it in training.
    let (train, test, held) = ds.split_by_object(1, 1);
    assert_eq!(train.len(), 2);
    assert!(test.is_empty() && held.is_empty());
}
