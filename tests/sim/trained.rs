//! The trained default model (`target/models/sees-fast-{fp32,int8}`, exported by set-up from
//! the committed checkpoint `models/trained/sees-fast`) on scenes it never saw: held-out
//! synthetic scenes scored with VCoT's metric, and closed-loop commands in the simulated cell.
//! The floors sit far above what a pipeline that grasps at random scores (0 %), and well below
//! the measured figures (docs/trained-model.md), so a regression anywhere — preprocessing,
//! prompts, decoding, the crop, the metric, the geometry — fails here, not a flaky margin.

use std::path::{Path, PathBuf};

use crate::sim::common::{graspd, repo};

// Measured with the release binary on exactly these scenes (seeds 9001 and 9002): seen 69.6 %
// fp32 and 78.5 % int8 of 79 labels, box IoU >= 0.5 in 83.5 %; unseen colour 58.6 % (int8
// 53.4 %) of 58; the cell 8/10 eye-to-hand (with the lift check, which confirmed all 8; 7/10
// with the gripper drawn in front of what it holds, one right grasp put back) and 9/10
// eye-in-hand, no wrong object; the same with the shipped config's kind check, which refuses
// none of these commands. The random model scores 0.
const SEEN_FLOOR: f64 = 0.55;
const BOX_FLOOR: f64 = 0.65;
const UNSEEN_FLOOR: f64 = 0.40;
const TRIAL_FLOOR: f64 = 0.50;

fn package(q: &str) -> PathBuf {
    let p = repo().join(format!("target/models/sees-fast-{q}"));
    assert!(p.join("manifest.json").exists(), "{}: run scripts/setup.sh (it exports the trained model)", p.display());
    p
}

fn json(out: std::process::Output, what: &str) -> serde_json::Value {
    assert!(out.status.success(), "{what}: {}", String::from_utf8_lossy(&out.stderr));
    serde_json::from_slice(&out.stdout)
        .unwrap_or_else(|e| panic!("{what}: {e}: {}", String::from_utf8_lossy(&out.stdout)))
}

/// Held-out scenes of one split (a seed the training set never used), through the shipped
/// cell's camera: what `graspd eval` scores for fp32 and int8 side by side.
fn eval_split(split: &str, scenes: usize, dir: &Path) -> serde_json::Value {
    let cfg = repo().join("firmware_config/graspd.toml");
    let ds = dir.join(split);
    let out = graspd()
        .args(["sim", "dataset", "--split", split, "--scenes", &scenes.to_string(), "--seed", "9001", "--jobs", "2"])
        .arg("--config")
        .arg(&cfg)
        .arg("--out")
        .arg(&ds)
        .output()
        .unwrap();
    assert!(out.status.success(), "sim dataset: {}", String::from_utf8_lossy(&out.stderr));
    let out = graspd()
        .arg("eval")
        .arg("--model")
        .arg(package("fp32"))
        .arg("--model")
        .arg(package("int8"))
        .arg("--dataset")
        .arg(&ds)
        .arg("--out")
        .arg(dir.join(format!("eval-{split}")))
        .arg("--json")
        .output()
        .unwrap();
    json(out, "eval")
}

fn rate(m: &serde_json::Value) -> f64 {
    m["success_rate"].as_f64().unwrap()
}

#[test]
fn the_trained_model_grasps_held_out_scenes_well_above_chance_in_fp32_and_int8() {
    let dir = tempfile::tempdir().unwrap();
    let r = eval_split("seen", 40, dir.path());
    let (fp32, int8) = (&r["models"][0], &r["models"][1]);
    let box_iou = fp32["box_iou_050"][0].as_f64().unwrap() / fp32["box_iou_050"][1].as_f64().unwrap();
    assert!(fp32["samples"].as_u64().unwrap() >= 40, "{r}");
    assert!(rate(fp32) >= SEEN_FLOOR, "fp32 success {:.3} < {SEEN_FLOOR}: {r}", rate(fp32));
    assert!(rate(int8) >= SEEN_FLOOR, "int8 success {:.3} < {SEEN_FLOOR}: {r}", rate(int8));
    assert!(box_iou >= BOX_FLOOR, "box IoU >= 0.5 in {box_iou:.3} < {BOX_FLOOR}: {r}");
}

#[test]
fn the_trained_model_still_sees_an_unseen_colour() {
    let dir = tempfile::tempdir().unwrap();
    let r = eval_split("unseen-colour", 30, dir.path());
    assert!(rate(&r["models"][0]) >= UNSEEN_FLOOR, "{r}");
}

/// The whole loop: the simulated camera renders the scene, the trained model finds the named
/// object, geometry turns its grasp into a pose, the fake arm closes on what is there.
/// Eye-to-hand runs with the lift check, as an eye-to-hand cell would, and the fixed camera
/// draws the gripper (its fingers hide part of what they hold at the second look).
fn trial(setup: &str, trials: usize) -> serde_json::Value {
    let dir = tempfile::tempdir().unwrap();
    let e2h = setup == "eye-to-hand";
    let out = graspd()
        .args(["sim", "trial", "--setup", setup, "--trials", &trials.to_string(), "--seed", "9002", "--json"])
        .args(["--lift-check", if e2h { "0.05" } else { "0" }])
        .args(e2h.then_some("--draw-gripper"))
        .arg("--model")
        .arg(package("fp32"))
        .arg("--config")
        .arg(repo().join("firmware_config/graspd.toml"))
        .arg("--out")
        .arg(dir.path())
        .output()
        .unwrap();
    json(out, "sim trial")
}

#[test]
fn the_trained_model_picks_up_the_named_object_in_the_simulated_cell() {
    for setup in ["eye-to-hand", "eye-in-hand"] {
        let t = trial(setup, 10);
        assert!(t["success_rate"].as_f64().unwrap() >= TRIAL_FLOOR, "{setup}: {t}");
        assert!(t["wrong_object_rate"].as_f64().unwrap() <= 0.1, "{setup}: {t}");
        // Every object held eye-to-hand was confirmed by the second look at 5 cm.
        for r in t["results"].as_array().unwrap().iter().filter(|r| r["success"] == true) {
            assert_eq!(r["lift_check"]["held"] == true, setup == "eye-to-hand", "{setup}: {r}");
        }
    }
}

fn kind_check_package() -> PathBuf {
    let p = repo().join("target/models/kind-check");
    assert!(p.join("manifest.json").exists(), "{}: run scripts/setup.sh (it exports the kind check)", p.display());
    p
}

/// A label's inclusive extent as the model's box type (the kind check reads either).
fn pixel_box([x1, y1, x2, y2]: [u32; 4]) -> graspd::model::PixelBox {
    graspd::model::PixelBox { x1: x1 as i64, y1: y1 as i64, x2: x2 as i64, y2: y2 as i64 }
}

/// The trained kind check (`target/models/kind-check`) loads (graspd's crops of its verify
/// cases give the exporter's probabilities), names each object of the demo scene by its true
/// box, and refuses each box named as another kind, or as its kind in another colour.
#[test]
fn the_kind_check_names_the_demo_scenes_objects_and_refuses_another_kind_or_colour() {
    use graspd::geometry::HandEyeSetup;
    use graspd::model::kind_check::KindCheck;
    use graspd::model::preprocess::working_image_from;
    use graspd::sim::{cell::CellViews, labels::working_boxes, Scene};

    let cfg = graspd::config::Config::load(&repo().join("firmware_config/graspd.toml")).unwrap();
    let cell = CellViews::from_config(&cfg).unwrap();
    let scene = Scene::load(&repo().join("firmware_config/scenes/demo.toml")).unwrap();
    let view = cell.nominal_view(HandEyeSetup::EyeInHand).view;
    let frame = cell.renderer.render(&scene, &view, None);
    let m = cell.map;
    let working = working_image_from(&frame.rgb, m.x0, m.y0, m.side, m.working);
    let mut check = KindCheck::load(&kind_check_package(), 0.1).unwrap();
    let boxes = working_boxes(&frame, &m, scene.objects.len());
    for (o, b) in scene.objects.iter().zip(&boxes) {
        let bbox = pixel_box(b.expect("every demo object is in view").0);
        let kind = o.kind.name();
        let centre = bbox.centre();
        let look = check.look(&working, &bbox, centre, kind).unwrap().unwrap();
        assert!(look.passed && look.seen == kind, "{kind}: {look:?}");
        let other = if kind == "ball" { "cup" } else { "ball" };
        let look = check.look(&working, &bbox, centre, &format!("{} {other}", o.colour)).unwrap().unwrap();
        assert!(!look.passed, "the {kind} named {other}: {look:?}");
        // The right kind in another colour.
        let wrong = if o.colour == "blue" { "red" } else { "blue" };
        let look = check.look(&working, &bbox, centre, &format!("{wrong} {kind}")).unwrap().unwrap();
        assert!(
            !look.passed && look.colour.as_ref().is_some_and(|c| c.seen == o.colour),
            "the {} {kind} named {wrong}: {look:?}",
            o.colour
        );
    }
}

/// A box on a distractor (plate, book, pillar: never named) is no kind a command names. The
/// model sometimes draws one (seed 4001's eye-in-hand trial 166: "marker" on a dark pillar), and
/// a package whose `none` had seen only the bare table passed it for a marker (p 0.38). Here every
/// distractor `graspd sim dataset` lists in held-out seen scenes (a seed no training set uses), in
/// both set-ups' views, named as each of the eight kinds, must be refused.
#[test]
fn the_kind_check_refuses_a_box_on_a_distractor_whatever_kind_is_named() {
    use graspd::model::kind_check::KindCheck;
    use graspd::sim::dataset::{make_sample, Emphasis};
    use graspd::sim::{cell::CellViews, Split};

    let cfg = graspd::config::Config::load(&repo().join("firmware_config/graspd.toml")).unwrap();
    let cell = CellViews::from_config(&cfg).unwrap();
    let mut check = KindCheck::load(&kind_check_package(), 0.1).unwrap();
    let kinds: Vec<String> = check.kinds().iter().filter(|k| *k != "none").cloned().collect();
    let (mut boxes, mut passed) = (0, Vec::new());
    for index in 0..24 {
        let sample = make_sample(&cell, Split::Seen, 7007, index, &Emphasis::default());
        for c in &sample.clutter {
            let bbox = pixel_box(c.bbox);
            let centre = bbox.centre();
            boxes += 1;
            for kind in &kinds {
                let look = check.look(&sample.working, &bbox, centre, kind).unwrap().unwrap();
                if look.passed {
                    passed.push(format!("{} {} {:?} as {kind} (p {:.2})", sample.id, c.kind, c.bbox, look.p_named));
                }
            }
        }
    }
    assert!(boxes >= 12, "only {boxes} distractors in 24 scenes");
    assert!(
        passed.is_empty(),
        "{} of {boxes} distractor boxes x {} kinds passed: {passed:#?}",
        passed.len(),
        kinds.len()
    );
}

/// The oracle's boxes are the true ones: the kind check, in the loop, must pass every one, in
/// oblique (eye-to-hand) and top-down (eye-in-hand) views, so it costs the cell no right grasp
/// there.
#[test]
fn the_kind_check_passes_every_true_box_in_the_simulated_cell() {
    for setup in ["eye-to-hand", "eye-in-hand"] {
        let out = graspd()
            .args(["sim", "trial", "--setup", setup, "--trials", "6", "--seed", "9002", "--json"])
            .arg("--kind-check")
            .arg(kind_check_package())
            .arg("--config")
            .arg(repo().join("firmware_config/graspd.toml"))
            .output()
            .unwrap();
        let t = json(out, "sim trial --kind-check");
        assert_eq!(t["success_rate"].as_f64().unwrap(), 1.0, "{setup}: {t}");
        for r in t["results"].as_array().unwrap() {
            assert_eq!(r["kind_check"]["passed"], true, "{setup}: {r}");
        }
    }
}
