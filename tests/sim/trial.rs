//! `graspd sim trial` with the oracle perception: the geometry and arm loop on its own,
//! eye-to-hand and eye-in-hand, through a lens with distortion.

use graspd::config::Config;
use graspd::geometry::HandEyeSetup;
use graspd::sim::trial::{run_trials, TrialOptions};
use graspd::sim::Split;

use crate::sim::common::small_cell_config;

fn oracle(setup: HandEyeSetup, trials: usize, absent: bool) -> graspd::sim::trial::TrialReport {
    oracle_checking(setup, trials, absent, None)
}

fn oracle_checking(
    setup: HandEyeSetup,
    trials: usize,
    absent: bool,
    lift_check_m: Option<f64>,
) -> graspd::sim::trial::TrialReport {
    let dir = tempfile::tempdir().unwrap();
    let cfg = Config::load(&small_cell_config(dir.path(), &[])).unwrap();
    let out = dir.path().join("out");
    let opts = TrialOptions {
        trials,
        seed: 11,
        setup,
        split: Split::Seen,
        out: Some(out.clone()),
        time_scale: 0.005,
        progress: false,
        absent,
        lift_check_m,
    };
    let r = run_trials(&cfg, &opts, None).unwrap();
    // One annotated image per trial, and the results file.
    assert_eq!(
        std::fs::read_dir(&out)
            .unwrap()
            .filter(|e| e.as_ref().unwrap().path().extension().is_some_and(|x| x == "png"))
            .count(),
        trials
    );
    assert_eq!(std::fs::read_to_string(out.join("trials.jsonl")).unwrap().lines().count(), trials);
    r
}

fn check(r: &graspd::sim::trial::TrialReport) {
    let text = r.text();
    assert!(r.success_rate >= 0.95, "{text}\n{:#?}", r.results);
    assert_eq!(r.wrong_object_rate, 0.0, "{text}");
    assert!(r.position_error_mm_p90.unwrap() <= 2.0, "{text}");
    assert!(r.yaw_error_deg_p90.unwrap() <= 2.0, "{text}");
}

#[test]
fn the_oracle_grasps_the_named_object_eye_to_hand() {
    check(&oracle(HandEyeSetup::EyeToHand, 10, false));
}

#[test]
fn the_oracle_grasps_the_named_object_eye_in_hand() {
    check(&oracle(HandEyeSetup::EyeInHand, 10, false));
}

/// Asked for objects that are not on the table, the oracle (which finds objects by name in
/// the true scene) refuses every command and the arm grasps nothing: the runner counts only a
/// refusal as right, and a held object as a wrong one.
#[test]
fn absent_objects_are_refused_and_nothing_is_grasped() {
    let r = oracle(HandEyeSetup::EyeToHand, 6, true);
    let text = r.text();
    assert!(r.absent && text.contains("absent"), "{text}");
    assert_eq!(r.success_rate, 1.0, "{text}\n{:#?}", r.results);
    assert_eq!(r.wrong_object_rate, 0.0, "{text}");
    for t in &r.results {
        assert_eq!(t.outcome, graspd::daemon::pipeline::Outcome::Refused, "{t:?}");
        assert!(t.position_error_mm.is_none() && t.gripper_opening_mm.is_none(), "{t:?}");
        assert!(t.reason.as_deref().is_some_and(|m| m.contains(&t.object)), "{t:?}");
    }
}

/// The lift check's geometry against the renderer: 5 cm up, the oracle's second look (the
/// true box of the held, lifted object) lands where graspd projects the held object, so no
/// right grasp is put back; an eye-in-hand run turns the check off.
#[test]
fn the_lift_check_confirms_every_oracle_grasp_eye_to_hand() {
    let r = oracle_checking(HandEyeSetup::EyeToHand, 10, false, Some(0.05));
    check(&r);
    let looks: Vec<_> = r.results.iter().filter_map(|t| t.lift_check.as_ref()).collect();
    assert_eq!(looks.len(), r.results.iter().filter(|t| t.success).count(), "{:#?}", r.results);
    for l in &looks {
        assert!(l.held && l.iou >= 0.6, "{l:?}");
    }
    let r = oracle_checking(HandEyeSetup::EyeInHand, 2, false, Some(0.05));
    assert!(r.results.iter().all(|t| t.lift_check.is_none()), "{:#?}", r.results);
}
