//! The `graspd` binary as a user runs it: the README's main job (a dry-run grasp
//! on the shipped recorded frame), check-config and the documented exit codes.

use std::process::Command;

fn graspd() -> Command {
    let mut c = Command::new(env!("CARGO_BIN_EXE_graspd"));
    c.current_dir(env!("CARGO_MANIFEST_DIR")).env("OMP_NUM_THREADS", "1");
    c
}

#[test]
fn check_config_accepts_the_shipped_file_and_exits_3_on_errors() {
    let out = graspd().args(["check-config", "firmware_config/graspd.toml"]).output().unwrap();
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let dir = tempfile::tempdir().unwrap();
    let bad = dir.path().join("bad.toml");
    let text = std::fs::read_to_string("firmware_config/graspd.toml")
        .unwrap()
        .replace("[arm.workspace]", "[arm.workspace]\nx_mx = 1.0");
    std::fs::write(&bad, text).unwrap();
    let out = graspd().arg("check-config").arg(&bad).output().unwrap();
    assert_eq!(out.status.code(), Some(3));
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(err.contains("bad.toml:") && err.contains("arm.workspace.x_mx"), "{err}");
}

/// Issue 15 item 10: a config whose files are missing fails check-config (exit 3) naming
/// the key and its line, so the unit's ExecStartPre= refuses to start the daemon.
#[test]
fn check_config_exits_3_naming_a_missing_file() {
    let dir = tempfile::tempdir().unwrap();
    let bad = dir.path().join("cell.toml");
    let text = std::fs::read_to_string("firmware_config/graspd.toml")
        .unwrap()
        .replace("intrinsics_path = \"intrinsics.yaml\"", "intrinsics_path = \"/nonexistent/intrinsics.yaml\"");
    std::fs::write(&bad, &text).unwrap();
    let out = graspd().arg("check-config").arg(&bad).output().unwrap();
    assert_eq!(out.status.code(), Some(3));
    let err = String::from_utf8_lossy(&out.stderr);
    let line = text.lines().position(|l| l.starts_with("intrinsics_path")).unwrap() + 1;
    assert!(
        err.contains(&format!("cell.toml:{line}:"))
            && err.contains("geometry.intrinsics_path")
            && err.contains("/nonexistent/intrinsics.yaml"),
        "{err}"
    );
    // The copy's relative paths now point into the temporary folder: each is named too.
    for key in ["model.package", "geometry.extrinsics_path", "dry_run.frames"] {
        assert!(err.contains(&format!("`{key}`")), "{key}: {err}");
    }
}

#[test]
fn usage_errors_exit_2() {
    let out = graspd().arg("no-such-command").output().unwrap();
    assert_eq!(out.status.code(), Some(2));
}

#[cfg(feature = "libtorch")]
#[test]
fn dry_run_on_the_shipped_frame_plans_a_grasp_and_writes_the_annotated_image() {
    let out_dir = tempfile::tempdir().unwrap();
    let out = graspd()
        .args(["dry-run", "--config", "firmware_config/graspd.toml", "--object", "cup", "--json", "--out"])
        .arg(out_dir.path())
        .output()
        .unwrap();
    let stdout = String::from_utf8_lossy(&out.stdout);
    assert!(out.status.success(), "{stdout}\n{}", String::from_utf8_lossy(&out.stderr));
    let rec: serde_json::Value = serde_json::from_str(&stdout).unwrap();
    assert_eq!(rec["outcome"], "succeeded");
    assert_eq!(rec["dry_run"], true);
    assert_eq!(rec["motions"].as_array().unwrap().len(), 6, "{rec}");
    // The shipped frame is firmware_config/scenes/demo.toml seen from the capture pose, and the
    // shipped model is trained: the grasp lands on the cup (its centre is at x 0.489, y -0.045
    // in the scene file, 64 mm across), not merely somewhere inside the workspace.
    let (x, y) = (rec["pose"]["tool_pose"]["x_m"].as_f64().unwrap(), rec["pose"]["tool_pose"]["y_m"].as_f64().unwrap());
    assert!((x - 0.489).hypot(y + 0.045) < 0.02, "the grasp at ({x:.3}, {y:.3}) m misses the cup: {rec}");
    let png = out_dir.path().join("grasp-1.png");
    let img = image::open(&png).unwrap().to_rgb8();
    assert_eq!(img.dimensions(), (416, 416));
    // The annotation differs from the plain working image.
    let frame = image::open(std::path::Path::new("firmware_config/recorded-sim/frame_000.png")).unwrap().to_rgb8();
    let plain = graspd::model::preprocess::working_image(&frame, 416);
    assert!(img.pixels().zip(plain.pixels()).filter(|(a, b)| a != b).count() > 100);
}

#[cfg(feature = "libtorch")]
#[test]
fn dry_run_refusal_is_reported_with_its_stage() {
    let out_dir = tempfile::tempdir().unwrap();
    // A package whose output is not finite (NaN in the final norm): the model stage refuses it.
    let out = graspd()
        .args([
            "dry-run",
            "--object",
            "cup",
            "--json",
            "--model",
            "target/fixtures/packages-broken/tiny-mlp-nan-fp32",
            "--out",
        ])
        .arg(out_dir.path())
        .output()
        .unwrap();
    assert_eq!(out.status.code(), Some(1));
    let rec: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    assert_eq!(rec["outcome"], "refused");
    assert_eq!(rec["stage"], "model");
    assert!(rec["motions"].as_array().unwrap().is_empty());
}

#[cfg(not(feature = "libtorch"))]
#[test]
fn dry_run_without_libtorch_says_so() {
    let out = graspd().args(["dry-run", "--object", "cup"]).output().unwrap();
    assert_eq!(out.status.code(), Some(1));
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(err.contains("built without libtorch"), "{err}");
}

#[cfg(feature = "libtorch")]
#[test]
fn infer_json_has_exactly_the_documented_keys() {
    let dir = tempfile::tempdir().unwrap();
    let png = dir.path().join("a.png");
    // The demo prompt: make_fixtures chose each random-weight package's seed so that it decodes
    // a box and a grasp there.
    for (head, extra, object) in [("mlp", "actions", "cup"), ("lm", "grasp_token_ids", "cup")] {
        let out = graspd()
            .args([
                "infer",
                "--json",
                "--object",
                object,
                "--image",
                "firmware_config/recorded/frame_000.png",
                "--model",
            ])
            .arg(format!("target/fixtures/packages/tiny-{head}-fp32"))
            .arg("--annotate")
            .arg(&png)
            .output()
            .unwrap();
        let v: serde_json::Value = serde_json::from_slice(&out.stdout)
            .unwrap_or_else(|e| panic!("{head}: {e}: {}", String::from_utf8_lossy(&out.stderr)));
        let mut keys: Vec<&str> = v.as_object().unwrap().keys().map(|k| k.as_str()).collect();
        keys.sort();
        let mut want = vec!["bbox_px", "crop_px", "detect_token_ids", "grasp", "head", "timings_ms", extra];
        want.sort();
        assert_eq!(keys, want, "{head}");
        assert_eq!(v["head"], head);
        assert!(v["grasp"]["x"].is_i64() && v["grasp"]["theta_deg"].is_number());
        assert_eq!(image::open(&png).unwrap().to_rgb8().dimensions(), (416, 416));
    }
}

#[test]
fn pixel_to_pose_prints_the_documented_json() {
    // A camera 1 m above (0.5, 0) looking straight down: its principal point sees (0.5, 0).
    let out = graspd()
        .args([
            "pixel-to-pose",
            "--intrinsics",
            "tests/geometry/ros_camera_info_1280x720.yaml",
            "--extrinsics",
            "tests/geometry/extrinsics_eye_to_hand_topdown.yaml",
            "--table-z",
            "0.0",
            "--grasp",
            "641.82,363.44,60,20,0",
            "--json",
        ])
        .output()
        .unwrap();
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let v: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    let mut keys: Vec<&str> = v.as_object().unwrap().keys().map(|k| k.as_str()).collect();
    keys.sort();
    assert_eq!(keys, ["kortex_pose", "position_base_m", "width_m", "yaw_deg"]);
    let p: Vec<f64> = v["position_base_m"].as_array().unwrap().iter().map(|x| x.as_f64().unwrap()).collect();
    assert!((p[0] - 0.5).abs() < 1e-6 && p[1].abs() < 1e-6 && p[2].abs() < 1e-6, "{p:?}");
    // 60 px at 1 m with f ≈ 912 px: ≈ 65.8 mm.
    assert!((v["width_m"].as_f64().unwrap() - 60.0 / 912.35).abs() < 1e-3, "{v}");
}

#[test]
fn calibrate_solve_recovers_a_known_mount() {
    use nalgebra::{Isometry3, Translation3, UnitQuaternion, Vector3};
    let rows = |m: &Isometry3<f64>| -> Vec<Vec<f64>> {
        let h = m.to_homogeneous();
        (0..4).map(|r| (0..4).map(|c| h[(r, c)]).collect()).collect()
    };
    // Ground truth: camera 6 cm along tool y, 3 cm back, tilted 5° about x.
    let x =
        Isometry3::from_parts(Translation3::new(0.0, 0.06, -0.03), UnitQuaternion::from_euler_angles(0.087, 0.0, 0.0));
    let base_t_target = Isometry3::from_parts(Translation3::new(0.5, 0.05, 0.0), UnitQuaternion::identity());
    let mut samples = Vec::new();
    for i in 0..8 {
        let a = i as f64;
        let rot = UnitQuaternion::from_scaled_axis(Vector3::new(
            0.3 * (a * 1.3).sin(),
            0.3 * (a * 0.7).cos(),
            0.5 * (a * 0.9).sin(),
        )) * UnitQuaternion::from_euler_angles(std::f64::consts::PI, 0.0, 0.0);
        let g = Isometry3::from_parts(Translation3::new(0.45 + 0.05 * a.cos(), 0.05 * a.sin(), 0.35 + 0.02 * a), rot);
        let c = (g * x).inverse() * base_t_target;
        samples.push(serde_json::json!({"base_T_gripper": rows(&g), "cam_T_target": rows(&c)}));
    }
    let dir = tempfile::tempdir().unwrap();
    let f = dir.path().join("samples.json");
    std::fs::write(&f, serde_json::json!({ "samples": samples }).to_string()).unwrap();
    let out_file = dir.path().join("extrinsics.yaml");
    let out = graspd()
        .args(["calibrate", "solve", "--setup", "eye-in-hand", "--json", "--samples"])
        .arg(&f)
        .arg("--out")
        .arg(&out_file)
        .output()
        .unwrap();
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let v: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    let want = rows(&x);
    for r in 0..4 {
        for c in 0..4 {
            let got = v["transform"][r][c].as_f64().unwrap();
            assert!((got - want[r][c]).abs() < 1e-6, "transform[{r}][{c}] = {got}, want {}", want[r][c]);
        }
    }
    // The written file is what the daemon reads.
    graspd::geometry::load_extrinsics(&out_file).unwrap();
}

/// The shared libraries a binary loads before `main` (`ldd`, from Debian's libc-bin).
fn needed_libraries(binary: &str) -> String {
    let out = Command::new("ldd").arg(binary).output().expect("ldd (libc-bin) is needed for this test");
    assert!(out.status.success(), "ldd {binary}: {}", String::from_utf8_lossy(&out.stderr));
    String::from_utf8_lossy(&out.stdout).into_owned()
}

/// Issue 38 item 1: `graspd` links no libtorch (a libtorch binary spends ~0.3 s loading it
/// before `graspd grasp stop` can send anything); `graspd-model`, which runs the model's
/// commands, does.
#[test]
fn graspd_loads_no_libtorch_and_graspd_model_does() {
    let thin = needed_libraries(env!("CARGO_BIN_EXE_graspd"));
    for lib in ["libtorch", "libc10", "libgomp", "libcudart"] {
        assert!(!thin.contains(lib), "graspd loads {lib}:\n{thin}");
    }
    let model = needed_libraries(env!("CARGO_BIN_EXE_graspd-model"));
    assert_eq!(model.contains("libtorch_cpu"), cfg!(feature = "libtorch"), "graspd-model:\n{model}");
}

/// `graspd` copied alone (no `graspd-model` beside it) still serves an operator's stop; a
/// command that loads a model says what is missing and exits 2, instead of failing obscurely.
#[test]
fn graspd_alone_stops_and_names_graspd_model_for_a_model_command() {
    use graspd::command::socket::{ControlServer, ServerConfig};
    use graspd::command::utterance::{Command as Cmd, UtteranceParser, Vocabulary};
    use graspd::command::{CommandHandler, Request, Response};
    use std::sync::{Arc, Mutex};

    #[derive(Default)]
    struct Seen(Mutex<Vec<Cmd>>);
    impl CommandHandler for Seen {
        fn handle(&self, r: Request) -> Response {
            self.0.lock().unwrap().push(r.command);
            Response::ok(None).with("state", "stopped")
        }
    }
    let dir = tempfile::tempdir().unwrap();
    let alone = dir.path().join("graspd");
    std::fs::copy(env!("CARGO_BIN_EXE_graspd"), &alone).unwrap();
    let seen = Arc::new(Seen::default());
    let config = ServerConfig::unix_only(dir.path().join("control.sock"));
    let srv = ControlServer::start(config, UtteranceParser::new(Vocabulary::default(), true), seen.clone()).unwrap();
    let out = Command::new(&alone).args(["grasp", "ｓｔｏｐ", "--socket"]).arg(srv.socket_path()).output().unwrap();
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    assert_eq!(*seen.0.lock().unwrap(), [Cmd::Stop]);
    srv.shutdown();

    let out = Command::new(&alone)
        .current_dir(env!("CARGO_MANIFEST_DIR"))
        .args(["dry-run", "--config", "firmware_config/graspd.toml"])
        .output()
        .unwrap();
    assert_eq!(out.status.code(), Some(2));
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(
        err.contains("graspd-model") && err.contains(&dir.path().join("graspd-model").display().to_string()),
        "{err}"
    );
}
