//! `graspd eval` on the synthetic Grasp-Anything-layout dataset that
//! models/make_dataset.py generates (scripts/setup.sh → target/fixtures/dataset).

use std::path::{Path, PathBuf};
#[cfg(feature = "libtorch")]
use std::process::Command;

use graspd::eval::dataset::{read_split, Dataset};

fn fixtures() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("target/fixtures")
}

/// Our torch.save reader against the Python converter's JSON of the same files.
#[test]
fn labels_read_from_pt_match_the_python_conversion() {
    let root = fixtures().join("dataset");
    let ds = Dataset::open(&root).unwrap();
    let samples = read_split(&root.join("split/test.csv")).unwrap();
    assert!(samples.len() >= 10, "only {} samples", samples.len());
    let jsonl = std::fs::read_to_string(root.join("labels.jsonl")).unwrap();
    let mut checked = 0;
    for line in jsonl.lines() {
        let v: serde_json::Value = serde_json::from_str(line).unwrap();
        let id = v["id"].as_str().unwrap();
        let Some(s) = samples.iter().find(|s| s.id == id) else { continue };
        let ours = ds.grasps(s).unwrap();
        let theirs = v["grasps"].as_array().unwrap();
        assert_eq!(ours.len(), theirs.len(), "{id}");
        for (a, b) in ours.iter().zip(theirs) {
            let b: Vec<f64> = b.as_array().unwrap().iter().map(|x| x.as_f64().unwrap()).collect();
            let a = [a.quality, a.rect.x, a.rect.y, a.rect.w, a.rect.h, a.rect.theta_deg];
            for (x, y) in a.iter().zip(&b) {
                assert!((x - y).abs() < 1e-4, "{id}: {a:?} vs {b:?}");
            }
        }
        if let Some(bb) = v["bbox"].as_array() {
            let (x1, y1, x2, y2) = ds.mask_box(s).unwrap().unwrap();
            let bb: Vec<usize> = bb.iter().map(|x| x.as_u64().unwrap() as usize).collect();
            assert_eq!(vec![x1, y1, x2, y2], bb, "{id}: box from mask");
        }
        checked += 1;
    }
    assert_eq!(checked, samples.len());
}

#[cfg(feature = "libtorch")]
#[test]
fn eval_compares_fp32_and_int8_and_resumes() {
    let pk = fixtures().join("packages");
    let ds = fixtures().join("dataset");
    let out = tempfile::tempdir().unwrap();
    let run = |extra: &[&str]| {
        let o = Command::new(env!("CARGO_BIN_EXE_graspd"))
            .env("OMP_NUM_THREADS", "1")
            .arg("eval")
            .arg("--model")
            .arg(pk.join("tiny-mlp-fp32"))
            .arg("--model")
            .arg(pk.join("tiny-mlp-int8"))
            .arg("--dataset")
            .arg(&ds)
            .arg("--split")
            .arg(ds.join("split/test.csv"))
            .arg("--json")
            .arg("--out")
            .arg(out.path())
            .args(extra)
            .output()
            .unwrap();
        assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
        serde_json::from_slice::<serde_json::Value>(&o.stdout).unwrap()
    };
    let first = run(&["--limit", "4"]);
    let models = first["models"].as_array().unwrap();
    assert_eq!(models.len(), 2);
    for m in models {
        assert_eq!(m["samples"], 4);
        let rate = m["success_rate"].as_f64().unwrap();
        assert!((0.0..=1.0).contains(&rate));
        assert!(m["box_decode_failures"].as_u64().unwrap() <= 4);
    }
    let before = std::fs::read_to_string(out.path().join("predictions-tiny-mlp-fp32.jsonl")).unwrap();
    assert_eq!(before.lines().count(), 4);
    // Resume: the 4 done samples are kept, the rest of the split is run.
    let n = read_split(&ds.join("split/test.csv")).unwrap().len();
    let all = run(&["--resume"]);
    assert!(all["different_predictions"].as_array().unwrap().len() <= n);
    assert_eq!(all["models"][0]["samples"], n);
    let lines = std::fs::read_to_string(out.path().join("predictions-tiny-mlp-fp32.jsonl")).unwrap();
    assert_eq!(lines.lines().count(), n);
    assert!(lines.starts_with(&before), "resume rewrote the samples already done");
    // Failures are drawn for inspection.
    let failures = std::fs::read_dir(out.path().join("failures")).unwrap().count();
    let successes: u64 = all["models"].as_array().unwrap().iter().map(|m| m["successes"].as_u64().unwrap()).sum();
    assert_eq!(failures as u64, 2 * n as u64 - successes);
}

/// `--decode official` reads every digit run of the decoded text (the official
/// `parse_token_str`) and reports how many answers graspd's strict rule also accepts: exactly
/// the answers of a `--decode strict` run, since both rules agree wherever every token is a
/// `<loc>` token.
#[cfg(feature = "libtorch")]
#[test]
fn eval_decode_official_counts_answers_under_both_rules() {
    let pk = fixtures().join("packages");
    let ds = fixtures().join("dataset");
    let run = |pkg: &str, decode: &str| {
        Command::new(env!("CARGO_BIN_EXE_graspd"))
            .env("OMP_NUM_THREADS", "1")
            .args(["eval", "--json", "--limit", "6", "--decode", decode, "--model"])
            .arg(pk.join(pkg))
            .arg("--dataset")
            .arg(&ds)
            .arg("--split")
            .arg(ds.join("split/test.csv"))
            .output()
            .unwrap()
    };
    for pkg in ["tiny-lm-fp32", "tiny-mlp-fp32"] {
        let json = |o: std::process::Output| {
            assert!(o.status.success(), "{pkg}: {}", String::from_utf8_lossy(&o.stderr));
            serde_json::from_slice::<serde_json::Value>(&o.stdout).unwrap()
        };
        let strict = json(run(pkg, "strict"));
        let official = json(run(pkg, "official"));
        assert_eq!((strict["decode"].as_str(), official["decode"].as_str()), (Some("strict"), Some("official")));
        let (s, o) = (&strict["models"][0], &official["models"][0]);
        assert!(s.get("answers_strict").is_none(), "{pkg}: {s}");
        let (answers, answers_strict) = (o["answers"].as_u64().unwrap(), o["answers_strict"].as_u64().unwrap());
        assert_eq!(answers_strict, s["answers"].as_u64().unwrap(), "{pkg}: strict answers differ between runs");
        assert!(answers >= answers_strict && answers <= 6, "{pkg}: {o}");
        assert!(o["successes"].as_u64() >= s["successes"].as_u64(), "{pkg}");
    }
    let bad = run("tiny-mlp-fp32", "loose");
    assert!(!bad.status.success() && String::from_utf8_lossy(&bad.stderr).contains("expected strict or official"));
}

/// Issue 35 item 2: `graspd prelabel` writes CVAT 1.1 XML that `models/train.py`'s CVAT reader
/// reads back as the model's own answers: each found object's box and grasp, mapped into the
/// working image exactly as `graspd infer` gave them (the shipped model on the recorded frame).
#[cfg(feature = "libtorch")]
#[test]
fn prelabels_are_cvat_xml_that_train_py_reads_back_as_the_models_answers() {
    let root = Path::new(env!("CARGO_MANIFEST_DIR"));
    let dir = tempfile::tempdir().unwrap();
    let xml = dir.path().join("prelabels.xml");
    let model = "target/models/sees-fast-fp32";
    let out = Command::new(env!("CARGO_BIN_EXE_graspd"))
        .current_dir(root)
        .env("OMP_NUM_THREADS", "1")
        .args(["prelabel", "--model", model, "--frames", "firmware_config/recorded-sim", "--objects", "cup,ball"])
        .arg("--out")
        .arg(&xml)
        .output()
        .unwrap();
    let text = String::from_utf8_lossy(&out.stdout);
    assert!(out.status.success(), "{text}{}", String::from_utf8_lossy(&out.stderr));
    assert!(text.contains("cup: found in 1 of 1 frames"), "{text}");
    // What train.py reads: one target per object with a box and a grasp, in working pixels.
    let py = root.join(".venv/bin/python");
    let read = Command::new(&py)
        .arg("-c")
        .arg(
            "import json, sys; from vcot.train_data import read_cvat\n\
             for t in read_cvat(sys.argv[1], sys.argv[2]): print(json.dumps([t.object, list(t.box), list(t.grasps[0])]))",
        )
        .arg(&xml)
        .arg(root.join("firmware_config/recorded-sim"))
        .output()
        .unwrap();
    assert!(read.status.success(), "{}", String::from_utf8_lossy(&read.stderr));
    let targets: Vec<serde_json::Value> =
        String::from_utf8_lossy(&read.stdout).lines().map(|l| serde_json::from_str(l).unwrap()).collect();
    for object in ["cup", "ball"] {
        let infer = Command::new(env!("CARGO_BIN_EXE_graspd"))
            .current_dir(root)
            .env("OMP_NUM_THREADS", "1")
            .args(["infer", "--model", model, "--image", "firmware_config/recorded-sim/frame_000.png", "--json"])
            .args(["--object", object])
            .output()
            .unwrap();
        assert!(infer.status.success(), "{}", String::from_utf8_lossy(&infer.stderr));
        let v: serde_json::Value = serde_json::from_slice(&infer.stdout).unwrap();
        let t = targets.iter().find(|t| t[0] == object).unwrap_or_else(|| panic!("no {object} in {targets:?}"));
        // (the XML keeps 2 decimals of frame pixels; infer's JSON truncates the grasp to whole pixels)
        let close = |a: &serde_json::Value, b: f64, tol: f64, what: &str| {
            assert!((a.as_f64().unwrap() - b).abs() < tol, "{object} {what}: {a} vs {b} (infer {v})");
        };
        for (k, b) in v["bbox_px"].as_array().unwrap().iter().enumerate() {
            close(&t[1][k], b.as_f64().unwrap(), 0.02, "box");
        }
        let g = &v["grasp"];
        for (k, key) in ["x", "y", "w", "h"].iter().enumerate() {
            close(&t[2][k], g[key].as_f64().unwrap() + 0.5, 0.52, key);
        }
        close(&t[2][4], g["theta_deg"].as_f64().unwrap().rem_euclid(180.0), 0.02, "theta");
    }
}
