//! `graspd sim trial` with the oracle perception: the geometry and arm loop on its own,
//! eye-to-hand and eye-in-hand, through a lens with distortion.

use std::path::{Path, PathBuf};

use graspd::config::Config;
use graspd::geometry::HandEyeSetup;
use graspd::sim::trial::{run_trials, TrialOptions};
use graspd::sim::Split;

use crate::sim::common::{small_cell_config, small_workshop_config};

fn oracle(setup: HandEyeSetup, trials: usize, absent: bool) -> graspd::sim::trial::TrialReport {
    oracle_checking(small_cell, setup, trials, absent, None, false)
}

/// The small cell as the firmware configures it.
fn small_cell(dir: &Path) -> PathBuf {
    small_cell_config(dir, &[])
}

/// Oracle trials in the cell whose config `cell` writes into a temporary folder.
fn oracle_checking(
    cell: fn(&Path) -> PathBuf,
    setup: HandEyeSetup,
    trials: usize,
    absent: bool,
    lift_check_m: Option<f64>,
    draw_gripper: bool,
) -> graspd::sim::trial::TrialReport {
    let dir = tempfile::tempdir().unwrap();
    let cfg = Config::load(&cell(dir.path())).unwrap();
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
        draw_gripper,
        kind_check: None,
        kind_check_min_probability: 0.1,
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

/// The workshop cell (wider lens, higher wrist camera, its own look and object proportions):
/// the geometry and the arm loop hold there too, so what a model scores in it is perception.
#[test]
fn the_oracle_grasps_the_named_object_in_the_workshop_cell() {
    for setup in [HandEyeSetup::EyeInHand, HandEyeSetup::EyeToHand] {
        let dir = tempfile::tempdir().unwrap();
        let cfg = Config::load(&small_workshop_config(dir.path())).unwrap();
        assert_eq!(cfg.sim.style, graspd::sim::scene::CellStyle::Workshop);
        let r = oracle_checking(small_workshop_config, setup, 10, false, None, false);
        check(&r);
    }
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
/// true box of the held, lifted object, with the fingers and the gripper drawn in front of
/// it) lands where graspd projects the held object, so no right grasp is put back; an
/// eye-in-hand run turns the check off.
#[test]
fn the_lift_check_confirms_every_oracle_grasp_eye_to_hand() {
    let r = oracle_checking(small_cell, HandEyeSetup::EyeToHand, 10, false, Some(0.05), true);
    check(&r);
    let looks: Vec<_> = r.results.iter().filter_map(|t| t.lift_check.as_ref()).collect();
    assert_eq!(looks.len(), r.results.iter().filter(|t| t.success).count(), "{:#?}", r.results);
    for l in &looks {
        assert!(l.held && l.iou >= 0.6, "{l:?}");
    }
    let r = oracle_checking(small_cell, HandEyeSetup::EyeInHand, 2, false, Some(0.05), false);
    assert!(r.results.iter().all(|t| t.lift_check.is_none()), "{:#?}", r.results);
}

/// The fixed camera sees the gripper where it is: parked at Home it is out of the view (the
/// frame a command perceives shows the table alone), and holding an object 5 cm up, at the
/// lift check's look, its fingers and body hide part of that object.
#[test]
fn the_fixed_camera_sees_the_gripper_only_over_the_table() {
    use graspd::geometry::{KortexPose, Pose};
    use graspd::sim::cell::{CellViews, DEFAULT_OBSERVE, EYE_TO_HAND_PARK};
    use graspd::sim::world::GripperModel;
    use graspd::sim::{Kind, Scene, SceneObject, View};

    let dir = tempfile::tempdir().unwrap();
    let cfg = Config::load(&small_cell_config(dir.path(), &[])).unwrap();
    let cell = CellViews::from_config(&cfg).unwrap();
    let view = View { base_t_camera: cell.base_t_camera };
    let o = DEFAULT_OBSERVE;
    let cup = SceneObject {
        kind: Kind::Cup,
        colour: "red".into(),
        rgb: None,
        x: o.x,
        y: o.y,
        yaw_deg: 0.0,
        size_m: [0.07, 0.07, 0.09],
        lift_m: 0.05,
    };
    let scene = Scene { objects: vec![cup], ..Scene::empty(0.0) };
    let g = GripperModel::default();
    let bare = cell.renderer.render(&scene, &view, None);
    let park = g.solids(&EYE_TO_HAND_PARK.to_pose().unwrap(), 0.0);
    assert_eq!(cell.renderer.render_with(&scene, &park, &view, None).rgb.as_raw(), bare.rgb.as_raw());
    // Holding the cup by its middle, 5 cm up: fingers closed on its 70 mm.
    let at: Pose<_, _> = KortexPose { z: 0.05 + 0.045, ..o }.to_pose().unwrap();
    let held = cell.renderer.render_with(&scene, &g.solids(&at, g.position_for(0.07)), &view, None);
    if let Ok(p) = std::env::var("GRASPD_GRIPPER_PNG") {
        held.rgb.save(p).unwrap();
    }
    let (before, after) = (bare.visible_px[0], held.visible_px[0]);
    assert!(after < before && after > before / 4, "visible pixels of the held cup: {before} -> {after}");
}
