//! Hand-eye calibration on synthetic poses: exact recovery on noise-free data for both
//! set-ups and every method, and Monte-Carlo error statistics under noise.
//!
//! Run with `--nocapture` to see the error tables.

use super::common;

use common::{iso, noise, Rng};
use graspd::geometry::frames::{rot_x, rot_y, rot_z, KortexPose, Pose};
use graspd::geometry::handeye::{
    pose_error, solve_from_files, solve_hand_eye, HandEyeMethod, HandEyeSample, SampleRecord,
};
use graspd::geometry::{load_extrinsics, Extrinsics, HandEyeSetup};
use nalgebra::{Isometry3, Matrix3, Rotation3, Vector3};

/// A random rotation of angle ≤ max_deg about a random axis.
fn random_tilt(rng: &mut Rng, max_deg: f64) -> Rotation3<f64> {
    let axis = rng.unit_vector();
    Rotation3::from_scaled_axis(axis * rng.range(-max_deg, max_deg).to_radians())
}

/// Camera orientation looking at `target` from `eye` (optical z at the target).
fn look(eye: Vector3<f64>, target: Vector3<f64>, roll: f64) -> Rotation3<f64> {
    let z = (target - eye).normalize();
    let hint = Vector3::new(roll.cos(), roll.sin(), 0.0);
    let x = (hint - z * hint.dot(&z)).normalize();
    Rotation3::from_matrix_unchecked(Matrix3::from_columns(&[x, z.cross(&x), z]))
}

/// Ground truth of one synthetic set-up.
struct Scene {
    setup: HandEyeSetup,
    x: Isometry3<f64>,
    /// (base_T_gripper, cam_T_target) noise-free.
    poses: Vec<(Isometry3<f64>, Isometry3<f64>)>,
}

/// Eye-in-hand: wrist camera, board on the table; the camera views it from ~0.35–0.5 m
/// with ±40° of orientation spread.
fn eye_in_hand_scene(rng: &mut Rng, n: usize) -> Scene {
    let x = iso(rot_z(1.55) * rot_x(0.08), Vector3::new(0.012, 0.065, -0.035)); // gripper_T_camera
    let base_t_target = iso(rot_z(0.3), Vector3::new(0.55, 0.05, 0.0));
    let board_centre = base_t_target.translation.vector + Vector3::new(0.04, 0.03, 0.0);
    let poses = (0..n)
        .map(|_| {
            let eye = board_centre + Vector3::new(rng.range(-0.2, 0.2), rng.range(-0.2, 0.2), rng.range(0.3, 0.45));
            let r = look(eye, board_centre, rng.range(-1.0, 1.0)) * random_tilt(rng, 8.0);
            let base_t_cam = iso(r, eye);
            (base_t_cam * x.inverse(), base_t_cam.inverse() * base_t_target)
        })
        .collect();
    Scene { setup: HandEyeSetup::EyeInHand, x, poses }
}

/// Eye-to-hand: fixed camera above the cell, board held by the gripper and shown to it
/// at ±40° tilts.
fn eye_to_hand_scene(rng: &mut Rng, n: usize) -> Scene {
    let cam_pos = Vector3::new(0.5, -0.6, 0.8);
    let x = iso(look(cam_pos, Vector3::new(0.5, 0.0, 0.1), 0.05), cam_pos); // base_T_camera
    let gripper_t_target = iso(rot_y(0.05), Vector3::new(0.0, 0.02, 0.12));
    let poses = (0..n)
        .map(|_| {
            let p = Vector3::new(rng.range(0.35, 0.65), rng.range(-0.15, 0.15), rng.range(0.15, 0.35));
            // Tool pointing down, tilted toward the camera by up to 40° about a random axis.
            let r = rot_z(rng.range(-1.5, 1.5)) * random_tilt(rng, 40.0) * rot_x(std::f64::consts::PI);
            let base_t_gripper = iso(r, p);
            (base_t_gripper, x.inverse() * base_t_gripper * gripper_t_target)
        })
        .collect();
    Scene { setup: HandEyeSetup::EyeToHand, x, poses }
}

fn samples(scene: &Scene, rng: &mut Rng, sigma_rot: f64, sigma_t: f64) -> Vec<HandEyeSample> {
    scene
        .poses
        .iter()
        .map(|(g, c)| HandEyeSample {
            base_t_gripper: Pose::from_isometry(g * noise(rng, sigma_rot, sigma_t)),
            cam_t_target: Pose::from_isometry(c * noise(rng, sigma_rot, sigma_t)),
        })
        .collect()
}

fn solved_x(s: &[HandEyeSample], setup: HandEyeSetup, m: HandEyeMethod) -> Isometry3<f64> {
    match solve_hand_eye(s, setup, m).unwrap_or_else(|e| panic!("{m}: {e}")).extrinsics {
        Extrinsics::EyeInHand { tool_t_camera } => *tool_t_camera.isometry(),
        Extrinsics::EyeToHand { base_t_camera } => *base_t_camera.isometry(),
    }
}

#[test]
fn noise_free_recovery_is_exact_for_both_setups() {
    let mut rng = Rng::new(11);
    for scene in [eye_in_hand_scene(&mut rng, 10), eye_to_hand_scene(&mut rng, 10)] {
        let s = samples(&scene, &mut rng, 0.0, 0.0);
        for m in HandEyeMethod::ALL {
            let (dr, dt) = pose_error(&solved_x(&s, scene.setup, m), &scene.x);
            assert!(dr.to_radians() < 1e-9 && dt * 1e-3 < 1e-9, "{:?} {m}: {dr:e}° {dt:e} mm", scene.setup);
        }
    }
}

#[test]
fn swapped_inputs_show_up_in_the_residuals() {
    // Passing target_T_cam instead of cam_T_target gives a "solution" whose implied fixed
    // transform scatters by centimetres (the residual in physical units).
    let mut rng = Rng::new(12);
    let scene = eye_in_hand_scene(&mut rng, 12);
    let mut s = samples(&scene, &mut rng, 0.0, 0.0);
    let good = solve_hand_eye(&s, scene.setup, HandEyeMethod::Park).unwrap();
    for smp in &mut s {
        smp.cam_t_target = Pose::from_isometry(smp.cam_t_target.isometry().inverse());
    }
    let bad = solve_hand_eye(&s, scene.setup, HandEyeMethod::Park).unwrap();
    assert!(good.rms_mm < 1e-6 && bad.rms_mm > 5.0, "good {} mm, bad {} mm", good.rms_mm, bad.rms_mm);
}

struct Stats {
    rot_deg: Vec<f64>,
    t_mm: Vec<f64>,
}

impl Stats {
    fn mean(v: &[f64]) -> f64 {
        v.iter().sum::<f64>() / v.len() as f64
    }
    fn max(v: &[f64]) -> f64 {
        v.iter().cloned().fold(0.0, f64::max)
    }
    fn p95(v: &[f64]) -> f64 {
        let mut s = v.to_vec();
        s.sort_by(f64::total_cmp);
        s[((s.len() as f64) * 0.95) as usize - 1]
    }
}

/// Monte-Carlo: `trials` noisy sets of `n` samples with σ = 0.5 mm and 0.05° per axis on
/// both the robot pose and the target pose. Returns per-method statistics.
fn monte_carlo(setup: HandEyeSetup, n: usize, trials: usize, seed: u64) -> Vec<(HandEyeMethod, Stats)> {
    let mut rng = Rng::new(seed);
    let mut out: Vec<(HandEyeMethod, Stats)> =
        HandEyeMethod::ALL.iter().map(|m| (*m, Stats { rot_deg: vec![], t_mm: vec![] })).collect();
    for _ in 0..trials {
        let scene = match setup {
            HandEyeSetup::EyeInHand => eye_in_hand_scene(&mut rng, n),
            HandEyeSetup::EyeToHand => eye_to_hand_scene(&mut rng, n),
        };
        let s = samples(&scene, &mut rng, 0.05f64.to_radians(), 0.0005);
        for (m, st) in &mut out {
            let (dr, dt) = pose_error(&solved_x(&s, setup, *m), &scene.x);
            st.rot_deg.push(dr);
            st.t_mm.push(dt);
        }
    }
    out
}

fn print_table(setup: HandEyeSetup, n: usize, trials: usize, res: &[(HandEyeMethod, Stats)]) {
    eprintln!("\n{setup:?}, {n} samples, {trials} trials, noise 0.5 mm + 0.05° per axis on robot and target poses");
    eprintln!(
        "{:<11} {:>11} {:>10} {:>10} {:>10} {:>10} {:>10}",
        "method", "rot mean °", "rot p95 °", "rot max °", "t mean mm", "t p95 mm", "t max mm"
    );
    for (m, st) in res {
        eprintln!(
            "{:<11} {:>11.4} {:>10.4} {:>10.4} {:>10.3} {:>10.3} {:>10.3}",
            m.name(),
            Stats::mean(&st.rot_deg),
            Stats::p95(&st.rot_deg),
            Stats::max(&st.rot_deg),
            Stats::mean(&st.t_mm),
            Stats::p95(&st.t_mm),
            Stats::max(&st.t_mm)
        );
    }
}

/// Runs the Monte-Carlo comparison and checks it; `slack` is the Monte-Carlo allowance
/// on "the refinement is no worse than the best classical method".
fn check_monte_carlo(trials: usize, slack: f64) {
    for setup in [HandEyeSetup::EyeInHand, HandEyeSetup::EyeToHand] {
        for n in [10, 20] {
            let res = monte_carlo(setup, n, trials, 100 + n as u64);
            print_table(setup, n, trials, &res);
            for (m, st) in &res {
                // OpenCV's pass bars for noisy data (test_calibration_hand_eye.cpp): ‖Δr‖ < 2e-2 rad, ‖Δt‖ < 50 mm,
                // set for 2.5–5× the noise used here; every method must clear them in every trial.
                let worst_r = st.rot_deg.iter().cloned().fold(0.0, f64::max);
                let worst_t = st.t_mm.iter().cloned().fold(0.0, f64::max);
                assert!(worst_r.to_radians() < 2e-2 && worst_t < 50.0, "{m}: worst {worst_r}° {worst_t} mm");
                // With σ = 0.05°/0.5 mm every method stays well inside those bars; an
                // outlier trial (e.g. a sign slip on a near-180° motion) would not.
                assert!(Stats::mean(&st.rot_deg) < 0.2 && Stats::mean(&st.t_mm) < 3.0, "{m}: mean error too large");
                assert!(worst_r < 0.6 && worst_t < 10.0, "{m}: outlier trial {worst_r}° {worst_t} mm");
            }
            let best = |f: &dyn Fn(&Stats) -> f64| {
                res.iter()
                    .filter(|(m, _)| *m != HandEyeMethod::Refined)
                    .map(|(_, s)| f(s))
                    .fold(f64::INFINITY, f64::min)
            };
            let refined = &res.iter().find(|(m, _)| *m == HandEyeMethod::Refined).unwrap().1;
            let (br, bt) = (best(&|s| Stats::mean(&s.rot_deg)), best(&|s| Stats::mean(&s.t_mm)));
            let (rr, rt) = (Stats::mean(&refined.rot_deg), Stats::mean(&refined.t_mm));
            eprintln!(
                "refined vs best classical: rotation {:+.1} %, translation {:+.1} %",
                (rr / br - 1.0) * 100.0,
                (rt / bt - 1.0) * 100.0
            );
            assert!(rr <= br * (1.0 + slack), "refined rotation {rr} vs best {br}");
            assert!(rt <= bt * (1.0 + slack), "refined translation {rt} vs best {bt}");
        }
    }
}

/// Quick version for every `cargo test` (debug builds are slow): 20 trials per case.
#[test]
fn noisy_monte_carlo_error_statistics() {
    check_monte_carlo(20, 0.10);
}

/// The full comparison: `cargo test --release --no-default-features --test geometry geometry_handeye:: -- --ignored --nocapture`.
#[test]
#[ignore]
fn noisy_monte_carlo_full() {
    check_monte_carlo(300, 0.0);
}

#[test]
fn solve_from_files_writes_a_loadable_extrinsics_file() {
    let mut rng = Rng::new(21);
    let scene = eye_to_hand_scene(&mut rng, 12);
    let s = samples(&scene, &mut rng, 0.0, 0.0);
    // JSONL with the robot pose in Kortex units (what `calibrate collect` records).
    let mut text = String::new();
    for smp in &s {
        let rec = SampleRecord {
            base_t_gripper: None,
            robot_pose: Some(KortexPose::from_pose(&smp.base_t_gripper)),
            cam_t_target: Some(smp.cam_t_target.to_rows()),
            target_rvec: None,
            target_tvec_m: None,
            note: None,
        };
        text.push_str(&serde_json::to_string(&rec).unwrap());
        text.push('\n');
    }
    let dir = tempfile::tempdir().unwrap();
    let samples_path = dir.path().join("samples.jsonl");
    let out = dir.path().join("extrinsics.yaml");
    std::fs::write(&samples_path, text).unwrap();
    let report = solve_from_files(&samples_path, HandEyeSetup::EyeToHand, HandEyeMethod::Refined, &out).unwrap();
    assert_eq!(report.samples, 12);
    assert!(report.residual_rms_mm < 1e-6, "{}", report.residual_rms_mm);
    let Extrinsics::EyeToHand { base_t_camera } = load_extrinsics(&out).unwrap() else { panic!("wrong setup") };
    let (dr, dt) = pose_error(base_t_camera.isometry(), &scene.x);
    assert!(dr < 1e-7 && dt < 1e-6, "{dr}° {dt} mm");
    let yaml = std::fs::read_to_string(&out).unwrap();
    assert!(
        yaml.contains("setup: eye_to_hand") && yaml.contains("base_T_camera") && yaml.contains("method: refined"),
        "{yaml}"
    );
    let json = serde_json::to_value(&report).unwrap();
    assert_eq!(json["transform"].as_array().unwrap().len(), 4);

    // The JSON form with 4×4 matrices works too, and a broken file names the problem.
    let doc = serde_json::json!({"samples": s.iter().map(|x| serde_json::json!({
        "base_T_gripper": x.base_t_gripper.to_rows(), "cam_T_target": x.cam_t_target.to_rows()})).collect::<Vec<_>>()});
    std::fs::write(&samples_path, doc.to_string()).unwrap();
    let r2 = solve_from_files(&samples_path, HandEyeSetup::EyeToHand, HandEyeMethod::Daniilidis, &out).unwrap();
    assert!(r2.residual_rms_mm < 1e-6);
    std::fs::write(&samples_path, "{\"robot_pose\": {\"x\": 1}}\n").unwrap();
    let e = solve_from_files(&samples_path, HandEyeSetup::EyeToHand, HandEyeMethod::Tsai, &out).unwrap_err();
    assert!(e.to_string().contains("samples.jsonl") && e.to_string().contains("line 1"), "{e}");
}

/// Solve time against the sample count (issue 15 item 11): `GRASPD_HANDEYE_SCALING=100,300,1000
/// cargo test --release --no-default-features --test geometry geometry_handeye:: -- --ignored --nocapture scaling`.
/// Timings are printed, never asserted.
#[test]
#[ignore]
fn solve_time_scaling() {
    let counts = std::env::var("GRASPD_HANDEYE_SCALING").unwrap_or_else(|_| "100,300,1000".into());
    for n in counts.split(',').map(|c| c.trim().parse::<usize>().expect("a sample count")) {
        let mut rng = Rng::new(40 + n as u64);
        let scene = eye_in_hand_scene(&mut rng, n);
        let s = samples(&scene, &mut rng, 0.002, 0.0005);
        for m in [HandEyeMethod::Tsai, HandEyeMethod::Refined] {
            let t = std::time::Instant::now();
            let sol = solve_hand_eye(&s, scene.setup, m).unwrap();
            let (dr, dt) = pose_error(&solved_x(&s, scene.setup, m), &scene.x);
            eprintln!(
                "hand-eye scaling: {n} samples, {m}: {:.2} s (error {dr:.3}° {dt:.2} mm, rms {:.2} mm)",
                t.elapsed().as_secs_f64(),
                sol.rms_mm
            );
        }
    }
}
