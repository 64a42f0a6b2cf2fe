//! `graspd sim dataset`: the layout contract, determinism, and `graspd eval` on it.

use std::collections::BTreeMap;
use std::path::Path;

use graspd::eval::dataset::Dataset;
use graspd::grasp::GraspRect;
use graspd::sim::Kind;

use crate::sim::common::{graspd, small_cell_config};

fn write(cfg: &Path, split: &str, scenes: usize, seed: u64, jobs: usize, out: &Path) {
    let o = graspd()
        .args(["sim", "dataset", "--split", split, "--scenes", &scenes.to_string(), "--seed", &seed.to_string()])
        .args(["--jobs", &jobs.to_string(), "--json", "--config"])
        .arg(cfg)
        .arg("--out")
        .arg(out)
        .output()
        .unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
}

fn files(dir: &Path) -> BTreeMap<String, Vec<u8>> {
    let mut m = BTreeMap::new();
    for sub in [dir.to_path_buf(), dir.join("images")] {
        for e in std::fs::read_dir(&sub).unwrap() {
            let p = e.unwrap().path();
            if p.is_file() {
                m.insert(p.strip_prefix(dir).unwrap().display().to_string(), std::fs::read(&p).unwrap());
            }
        }
    }
    m
}

/// A `box` field: (x1, y1, x2, y2), inclusive, ordered and inside the working image of `side`.
fn box_in_working_image(v: &serde_json::Value, side: u64) -> Vec<u64> {
    let b: Vec<u64> = v.as_array().unwrap().iter().map(|v| v.as_u64().unwrap()).collect();
    assert!(b.len() == 4 && b[0] <= b[2] && b[1] <= b[3] && b[2] < side && b[3] < side, "{b:?}");
    b
}

#[test]
fn a_seed_gives_bit_identical_files_whatever_the_jobs_and_scene_count() {
    let dir = tempfile::tempdir().unwrap();
    let cfg = small_cell_config(dir.path(), &[]);
    let (a, b, c) = (dir.path().join("a"), dir.path().join("b"), dir.path().join("c"));
    write(&cfg, "seen", 4, 3, 1, &a);
    write(&cfg, "seen", 4, 3, 2, &b);
    write(&cfg, "seen", 2, 3, 1, &c);
    let (fa, fb, fc) = (files(&a), files(&b), files(&c));
    assert_eq!(fa.len(), 4 + 3, "{:?}", fa.keys().collect::<Vec<_>>());
    assert!(fa == fb, "--jobs changed the output");
    for (name, bytes) in &fc {
        if name.starts_with("images/") {
            assert_eq!(fa.get(name), Some(bytes), "{name} differs between --scenes 2 and 4");
        }
    }
    // Another seed draws other scenes.
    let d = dir.path().join("d");
    write(&cfg, "seen", 1, 4, 1, &d);
    assert_ne!(files(&d)["images/seen-s4-000000.png"], fc["images/seen-s3-000000.png"]);
}

#[test]
fn labels_follow_the_contract_and_unseen_colours_are_named_by_kind() {
    let dir = tempfile::tempdir().unwrap();
    let cfg = small_cell_config(dir.path(), &[]);
    for split in ["unseen-colour", "unseen-clutter"] {
        let out = dir.path().join(split);
        write(&cfg, split, 5, 1, 1, &out);
        let text = std::fs::read_to_string(out.join("labels.jsonl")).unwrap();
        let lines: Vec<serde_json::Value> = text.lines().map(|l| serde_json::from_str(l).unwrap()).collect();
        assert!(lines.len() >= 5, "{split}: {} labels for 5 scenes", lines.len());
        for l in &lines {
            for key in ["id", "image", "object", "kind", "colour", "split", "box", "grasps", "frame_size"] {
                assert!(l.get(key).is_some(), "{split}: no {key} in {l}");
            }
            assert_eq!(l["split"], split);
            assert_eq!(l["frame_size"], serde_json::json!([160, 120]));
            let img = image::open(out.join(l["image"].as_str().unwrap())).unwrap();
            assert_eq!((img.width(), img.height()), (104, 104));
            let b = box_in_working_image(&l["box"], 104);
            for g in l["grasps"].as_array().unwrap() {
                let g: Vec<f64> = g.as_array().unwrap().iter().map(|v| v.as_f64().unwrap()).collect();
                assert!((0.0..180.0).contains(&g[4]) && g[2] > 0.0 && g[3] > 0.0, "{g:?}");
                // The grasp centre lies on (or within a few pixels of) the visible box.
                assert!(
                    g[0] > b[0] as f64 - 4.0
                        && g[0] < b[2] as f64 + 4.0
                        && g[1] > b[1] as f64 - 4.0
                        && g[1] < b[3] as f64 + 4.0,
                    "{g:?} {b:?}"
                );
            }
            if split == "unseen-colour" {
                assert_eq!(l["object"], l["kind"], "an unseen colour is never named");
            }
        }
    }
}

#[test]
fn scenes_list_each_visible_distractor_with_its_box_and_no_target_among_them() {
    let dir = tempfile::tempdir().unwrap();
    let cfg = small_cell_config(dir.path(), &[]);
    let out = dir.path().join("clutter");
    // unseen-clutter always draws a distractor second.
    write(&cfg, "unseen-clutter", 6, 2, 1, &out);
    let text = std::fs::read_to_string(out.join("scenes.jsonl")).unwrap();
    let mut listed = 0;
    for line in text.lines() {
        let s: serde_json::Value = serde_json::from_str(line).unwrap();
        let objects = s["objects"]["objects"].as_array().unwrap();
        for c in s["clutter"].as_array().unwrap() {
            let k = c["index"].as_u64().unwrap() as usize;
            assert_eq!(c["kind"], objects[k]["kind"], "{c}");
            let kind: Kind = serde_json::from_value(c["kind"].clone()).unwrap();
            assert!(!kind.is_target(), "{c}");
            assert!(c["visible_fraction"].as_f64().unwrap() >= 0.5, "{c}");
            box_in_working_image(&c["box"], 104);
            listed += 1;
        }
    }
    assert!(listed >= 3, "{listed} distractors listed in 6 cluttered scenes");
}

#[test]
fn eval_reads_the_layout_and_scores_a_ground_truth_grasp_as_a_success() {
    let dir = tempfile::tempdir().unwrap();
    let cfg = small_cell_config(dir.path(), &[]);
    let out = dir.path().join("ds");
    write(&cfg, "seen", 2, 9, 1, &out);
    let ds = Dataset::open(&out).unwrap();
    assert!(ds.has_labels_jsonl());
    let samples = ds.jsonl_samples(Some("seen"));
    assert!(!samples.is_empty());
    assert!(ds.jsonl_samples(Some("unseen-colour")).is_empty());
    for s in &samples {
        assert!(ds.image_path(s).is_file());
        let gts = ds.grasps(s).unwrap();
        let hit = gts[0].rect;
        assert!(graspd::eval::run::score(&hit, &gts, graspd::eval::metric::SuccessRule::Vcot).0);
        let miss = GraspRect { x: hit.x + 60.0, ..hit };
        assert!(!graspd::eval::run::score(&miss, &gts, graspd::eval::metric::SuccessRule::Vcot).0);
        assert!(ds.mask_box(s).unwrap().is_some());
    }
}

// `graspd eval` runs the tiny model package: it needs the model backend.
#[cfg(feature = "libtorch")]
#[test]
fn graspd_eval_runs_on_the_layout_without_a_split_file() {
    let dir = tempfile::tempdir().unwrap();
    let cfg = small_cell_config(dir.path(), &[]);
    let out = dir.path().join("ds");
    write(&cfg, "seen", 2, 5, 1, &out);
    let n = std::fs::read_to_string(out.join("labels.jsonl")).unwrap().lines().count();
    let pkg = crate::sim::common::repo().join("target/fixtures/packages/tiny-mlp-fp32");
    let o = graspd().args(["eval", "--json", "--model"]).arg(&pkg).arg("--dataset").arg(&out).output().unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let r: serde_json::Value = serde_json::from_slice(&o.stdout).unwrap();
    assert_eq!(r["models"][0]["samples"].as_u64().unwrap() as usize, n);
    // A split that is not in the file is an error, not an empty report.
    let o = graspd()
        .args(["eval", "--model"])
        .arg(&pkg)
        .arg("--dataset")
        .arg(&out)
        .args(["--split", "unseen-colour"])
        .output()
        .unwrap();
    assert!(!o.status.success() && String::from_utf8_lossy(&o.stderr).contains("no samples of split `unseen-colour`"));
}
