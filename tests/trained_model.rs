//! The trained default model (models/trained/vcot-learn, exported by scripts/setup.sh into
//! target/packages/vcot-learn-*): a shortened eval on freshly rendered held-out scenes must stay
//! above a floor far above chance, so that a regression anywhere in the pipeline (rendering,
//! preprocessing, prompts, decoding, the crop, the metric) fails CI. The full 300-scene eval
//! per split is `scripts/eval-trained.sh`.
#![cfg(feature = "libtorch")]

use std::path::{Path, PathBuf};
use std::process::Command;

fn repo() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
}

fn graspd() -> Command {
    Command::new(env!("CARGO_BIN_EXE_graspd"))
}

fn package(q: &str) -> PathBuf {
    let p = repo().join(format!("target/packages/vcot-learn-{q}"));
    assert!(p.join("manifest.json").exists(), "{} missing: run scripts/setup.sh (models/export_trained.sh)", p.display());
    p
}

fn render(split: &str, scenes: usize, seed: u64, out: &Path) {
    let o = graspd()
        .args(["sim", "dataset", "--split", split, "--scenes", &scenes.to_string(), "--seed", &seed.to_string()])
        .args(["--jobs", "2", "--config"])
        .arg(repo().join("firmware_config/graspd.toml"))
        .arg("--out")
        .arg(out)
        .output()
        .unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
}

fn eval(models: &[PathBuf], dataset: &Path) -> serde_json::Value {
    let mut c = graspd();
    c.arg("eval");
    for m in models {
        c.arg("--model").arg(m);
    }
    let o = c.arg("--dataset").arg(dataset).arg("--json").output().unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    serde_json::from_slice(&o.stdout).unwrap()
}

/// Seeds the training data never used (models/trained/vcot-learn/README.md lists those).
const EVAL_SEED: u64 = 9_000_017;
/// The floor: the measured rates (README, docs/benchmarks.md) less a wide margin; a
/// random-weight model scores 0.
const SEEN_FLOOR: f64 = 0.10;

#[test]
fn the_trained_model_grasps_held_out_scenes_above_a_floor() {
    let dir = tempfile::tempdir().unwrap();
    let ds = dir.path().join("seen");
    render("seen", SHORT_SCENES, EVAL_SEED, &ds);
    let r = eval(&[package("fp32"), package("int8")], &ds);
    for m in r["models"].as_array().unwrap() {
        let rate = m["success_rate"].as_f64().unwrap();
        assert!(rate >= SEEN_FLOOR, "{}: {:.1} % success on {} held-out samples, floor {:.0} %\n{r:#}",
            m["model"], 100.0 * rate, m["samples"], 100.0 * SEEN_FLOOR);
    }
}

/// Scenes rendered for the CI eval (a debug build renders a 640x480 scene in ~1 s).
const SHORT_SCENES: usize = 40;
