//! The servo's finger model on the real sample's gripper logs: a
//! controller fed each logged frame's command and feedback, as a robot's
//! frames would carry them, identifies how the real fingers follow their
//! command, and that must agree with what the log itself shows at the end
//! of the closing: the share of the command the fingers took up in
//! contact (a gripper's compliance in series with the contact's), over
//! the frames the estimator remembers (its forgetting of 0.9 weighs about
//! the last ten). Skips, saying so, when the sample is absent.

use std::path::Path;

use nalgebra::{DMatrix, DVector};
use phytac_dataset::{sample_dir, Dataset};
use phytac_server::servo::controller::{Controller, ControllerConfig};
use phytac_server::servo::rls::RlsConfig;

#[test]
fn the_real_fingers_take_up_the_share_of_the_command_their_log_shows() {
    let root = Path::new(env!("CARGO_MANIFEST_DIR")).join("..");
    let Some(dir) = sample_dir(&root) else {
        eprintln!("SKIPPED: real sample not found (set PHYTAC_SAMPLE_DIR)");
        return;
    };
    let ds = Dataset::open(&dir).expect("the real sample reads");
    assert!(!ds.trials.is_empty());
    for trial in &ds.trials {
        let log = &trial.log;
        // The closing: from the log's first row to its narrowest command.
        let narrowest = log
            .iter()
            .enumerate()
            .min_by(|a, b| a.1.command_mm.total_cmp(&b.1.command_mm))
            .map(|(i, _)| i)
            .expect("a log");
        let share = |from: usize| {
            let (a, b) = (&log[from], &log[narrowest]);
            (b.feedback_mm - a.feedback_mm) / (b.command_mm - a.command_mm)
        };
        let logged_share = share(narrowest.saturating_sub(10));
        let whole_closing = share(0);
        // The error does not matter here: what is identified is the
        // fingers' answer to the commands the log says were sent.
        let b = DMatrix::from_column_slice(3, 1, &[-0.6, -0.5, -0.3]);
        let mut ctrl = Controller::new(
            &DMatrix::identity(3, 3),
            &b,
            ControllerConfig::default(),
            RlsConfig::default(),
        )
        .expect("gain");
        let e = DVector::from_element(3, 1.0);
        for row in &log[..=narrowest] {
            ctrl.commanded(row.command_mm);
            ctrl.step(&e, row.feedback_mm, 1.0);
        }
        let (alpha, beta) = ctrl.finger_response().expect("modelled");
        let identified_share = beta / (1.0 - alpha);
        eprintln!(
            "{}: α {alpha:.3}, β {beta:.3}, steady share {identified_share:.3}; the log's last ten frames of closing {logged_share:.3}, all of it {whole_closing:.3}",
            trial.id()
        );
        assert!(
            (identified_share - logged_share).abs() < 0.1,
            "{}: identified share {identified_share:.3}, the log's {logged_share:.3}",
            trial.id()
        );
        // Far from the prior's free fingers (a share of 1).
        assert!(identified_share < 0.5, "{}", trial.id());
        // The log's frames are 0.3 s apart, several times any electric
        // gripper's lag: little of a step is left for the next frame.
        assert!(alpha < 0.5, "{}: α {alpha:.3}", trial.id());
    }
}
