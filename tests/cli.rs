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
    let text = std::fs::read_to_string("firmware_config/graspd.toml").unwrap().replace("[arm.workspace]", "[arm.workspace]\nx_mx = 1.0");
    std::fs::write(&bad, text).unwrap();
    let out = graspd().arg("check-config").arg(&bad).output().unwrap();
    assert_eq!(out.status.code(), Some(3));
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(err.contains("bad.toml:") && err.contains("arm.workspace.x_mx"), "{err}");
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
    let png = out_dir.path().join("grasp-1.png");
    let img = image::open(&png).unwrap().to_rgb8();
    assert_eq!(img.dimensions(), (416, 416));
    // The annotation differs from the plain working image.
    let frame = image::open(std::path::Path::new("firmware_config/recorded/frame_000.png")).unwrap().to_rgb8();
    let plain = graspd::model::preprocess::working_image(&frame, 416);
    assert!(img.pixels().zip(plain.pixels()).filter(|(a, b)| a != b).count() > 100);
}

#[cfg(feature = "libtorch")]
#[test]
fn dry_run_refusal_is_reported_with_its_stage() {
    let out_dir = tempfile::tempdir().unwrap();
    // The random-weight tiny model decodes no valid box for this prompt.
    let out = graspd()
        .args(["dry-run", "--object", "green ball", "--json", "--out"])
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
    // Prompts for which the random-weight packages decode a box (see tests/model_parity.rs).
    for (head, extra, object) in [("mlp", "actions", "cup"), ("lm", "grasp_token_ids", "blue box")] {
        let out = graspd()
            .args(["infer", "--json", "--object", object, "--image", "firmware_config/recorded/frame_000.png", "--model"])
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
