//! Parity of the Rust VCoT runtime with the Python reference, which is built on
//! Hugging Face transformers' own SigLIP/Gemma2 modules (models/reference.py).
//! `scripts/setup.sh` generates the random-weight packages and the reference's
//! results (models/make_fixtures.sh) into target/fixtures.
//!
//! Checked per package and case: our Pillow-bicubic + SigLIP preprocessing
//! against the reference's pixel tensors, the prompt token ids of both turns,
//! the 4 greedy `<loc>` ids, the box, the crop, the 22 action values or the 5
//! grasp tokens, the decoded grasp, and refusals where the reference failed.
#![cfg(feature = "libtorch")]

use std::path::{Path, PathBuf};

use graspd::model::{self, preprocess, prompt::Prompter, Manifest, ModelError};
use serde_json::Value;

fn fixtures() -> PathBuf {
    std::env::var_os("GRASPD_FIXTURES")
        .map(PathBuf::from)
        .unwrap_or_else(|| Path::new(env!("CARGO_MANIFEST_DIR")).join("target/fixtures"))
}

fn packages() -> Vec<PathBuf> {
    let dir = fixtures().join("packages");
    let mut v: Vec<PathBuf> = std::fs::read_dir(&dir)
        .unwrap_or_else(|e| panic!("{}: {e} (run scripts/setup.sh)", dir.display()))
        .map(|e| e.unwrap().path())
        .filter(|p| p.join("manifest.json").exists())
        .collect();
    v.sort();
    assert!(v.len() >= 4, "expected fp32 and int8 packages for both heads in {}", dir.display());
    v
}

fn cases() -> Vec<(String, PathBuf, String)> {
    let v: Value = serde_json::from_str(&std::fs::read_to_string(fixtures().join("cases.json")).unwrap()).unwrap();
    v.as_array()
        .unwrap()
        .iter()
        .map(|c| {
            (
                c["case"].as_str().unwrap().to_string(),
                fixtures().join(c["image"].as_str().unwrap()),
                c["object"].as_str().unwrap().to_string(),
            )
        })
        .collect()
}

/// The reference's result for one package and case (`expected/CASE.json`).
fn expected(pkg: &Path, case: &str) -> Value {
    serde_json::from_str(&std::fs::read_to_string(pkg.join("expected").join(format!("{case}.json"))).unwrap()).unwrap()
}

/// A case's image as the query's working image.
fn working(image: &Path, size: u32) -> image::RgbImage {
    preprocess::working_image(&image::open(image).unwrap().to_rgb8(), size)
}

fn ids(v: &Value) -> Vec<i64> {
    v.as_array().unwrap().iter().map(|x| x.as_i64().unwrap()).collect()
}

fn tensor(path: &Path, name: &str) -> Vec<f32> {
    let all = tch::Tensor::read_safetensors(path).unwrap();
    let t = all.into_iter().find(|(n, _)| n == name).unwrap_or_else(|| panic!("{name} not in {}", path.display())).1;
    Vec::<f32>::try_from(&t.to_kind(tch::Kind::Float).flatten(0, -1)).unwrap()
}

fn max_diff(a: &[f32], b: &[f32]) -> f32 {
    assert_eq!(a.len(), b.len());
    a.iter().zip(b).map(|(x, y)| (x - y).abs()).fold(0.0, f32::max)
}

#[test]
fn preprocessing_matches_pillow_and_siglip() {
    let pkg = &packages()[0];
    let m = Manifest::load(pkg).unwrap();
    for (case, image, _) in cases() {
        let exp = pkg.join("expected").join(format!("{case}.safetensors"));
        let img = image::open(&image).unwrap().to_rgb8();
        let w = preprocess::working_image(&img, m.working_size);
        let px = preprocess::siglip_pixels(&w, m.image_size, m.image_mean, m.image_std);
        let d = max_diff(&px, &tensor(&exp, "pixel_values_w"));
        // Bit-exact Pillow resampling: equal up to float rounding of the normalisation.
        assert!(d <= 1e-6, "{case}: working-image pixels differ by {d}");
        // The zoom-in crop goes through the same resampler (upscaling for small crops).
        let json: Value = serde_json::from_str(&std::fs::read_to_string(exp.with_extension("json")).unwrap()).unwrap();
        if let Some(c) = json["crop_px"].as_array() {
            let c: Vec<u32> = c.iter().map(|v| v.as_u64().unwrap() as u32).collect();
            let crop = image::imageops::crop_imm(&w, c[0], c[1], c[2] - c[0], c[3] - c[1]).to_image();
            let px = preprocess::siglip_pixels(&crop, m.image_size, m.image_mean, m.image_std);
            let d = max_diff(&px, &tensor(&exp, "pixel_values_crop"));
            assert!(d <= 1e-6, "{case}: crop pixels differ by {d}");
        }
    }
}

#[test]
fn prompts_match_reference_tokenization() {
    for pkg in packages() {
        let m = Manifest::load(&pkg).unwrap();
        let p = Prompter::load(&m.file(&pkg, "tokenizer").unwrap(), &m).unwrap();
        for (case, _, object) in cases() {
            let exp = expected(&pkg, &case);
            assert_eq!(p.detect(&object).unwrap(), ids(&exp["turn1_prompt_ids"]), "{} {case}", pkg.display());
            if !exp["turn2_prompt_ids"].is_null() {
                assert_eq!(p.grasp(&object).unwrap(), ids(&exp["turn2_prompt_ids"]), "{} {case}", pkg.display());
            }
        }
    }
}

#[test]
fn queries_match_reference() {
    tch::set_num_threads(1);
    let mut checked_ok = 0;
    let mut checked_fail = 0;
    for pkg in packages() {
        let mut vcot = model::load(&pkg, "cpu").unwrap();
        let int8 = pkg.to_string_lossy().contains("int8");
        for (case, image, object) in cases() {
            let exp = expected(&pkg, &case);
            let w = working(&image, vcot.working_size());
            let got = vcot.query(&w, &object);
            let tag = format!("{} {case}", pkg.file_name().unwrap().to_string_lossy());
            if exp["ok"] == Value::Bool(false) {
                let err =
                    got.expect_err(&format!("{tag}: reference failed ({}) but the runtime did not", exp["error"]));
                assert!(matches!(err, ModelError::BoxDecode(_) | ModelError::BadOutput(_)), "{tag}: {err}");
                checked_fail += 1;
                continue;
            }
            let got = got.unwrap_or_else(|e| panic!("{tag}: {e}"));
            assert_eq!(got.detect_ids, ids(&exp["detect_token_ids"]), "{tag}: turn-1 tokens");
            let b = ids(&exp["bbox_px"]);
            assert_eq!([got.bbox.x1, got.bbox.y1, got.bbox.x2, got.bbox.y2].to_vec(), b, "{tag}: box");
            let c = ids(&exp["crop_px"]);
            assert_eq!([got.crop.left, got.crop.top, got.crop.right, got.crop.bottom].to_vec(), c, "{tag}: crop");
            if let Some(a) = exp["actions"].as_array() {
                let a: Vec<f32> = a.iter().map(|x| x.as_f64().unwrap() as f32).collect();
                let d = max_diff(&got.actions, &a);
                // Same TorchScript, same inputs: only float summation order may differ.
                let tol = if int8 { 1e-4 } else { 1e-5 };
                assert!(d <= tol, "{tag}: actions differ by {d}");
            } else {
                assert_eq!(got.grasp_ids, ids(&exp["grasp_token_ids"]), "{tag}: grasp tokens");
            }
            let g = &exp["grasp"];
            let want = [
                g["x"].as_f64().unwrap(),
                g["y"].as_f64().unwrap(),
                g["w"].as_f64().unwrap(),
                g["h"].as_f64().unwrap(),
            ];
            assert_eq!([got.grasp.x, got.grasp.y, got.grasp.w, got.grasp.h], want, "{tag}: grasp");
            assert!((got.grasp.theta_deg - g["theta_deg"].as_f64().unwrap()).abs() < 1e-9, "{tag}: angle");
            checked_ok += 1;
        }
    }
    eprintln!("parity: {checked_ok} successful and {checked_fail} refused queries match the reference exactly");
    // The fixtures must exercise both outcomes, or this test proves less than it says.
    assert!(checked_ok >= 8, "only {checked_ok} successful cases compared");
    assert!(checked_fail >= 1, "no reference failure case compared");
}

/// The bench's fallback box: where turn 1 decodes no valid box (random weights), turn 2 runs on
/// the given box instead, turn 1's tokens stay the reference's, and a valid box is never replaced.
#[test]
fn bench_fallback_box_only_replaces_a_box_that_decodes_to_nothing() {
    tch::set_num_threads(1);
    let fallback = model::decode::PixelBox { x1: 100, y1: 120, x2: 260, y2: 300 };
    let (mut replaced, mut kept) = (0, 0);
    for pkg in packages() {
        let mut vcot = model::load(&pkg, "cpu").unwrap();
        vcot.set_bench_fallback_box(Some(fallback));
        for (case, image, object) in cases() {
            let exp = expected(&pkg, &case);
            let w = working(&image, vcot.working_size());
            let tag = format!("{} {case}", pkg.file_name().unwrap().to_string_lossy());
            let degenerate = exp["error"].as_str().is_some_and(|e| e.starts_with("degenerate box"));
            match vcot.query(&w, &object) {
                Ok(got) if degenerate => {
                    assert_eq!(got.detect_ids, ids(&exp["detect_token_ids"]), "{tag}: turn-1 tokens");
                    assert_eq!(got.bbox, fallback, "{tag}");
                    replaced += 1;
                }
                Ok(got) if exp["ok"] == Value::Bool(true) => {
                    let b = ids(&exp["bbox_px"]);
                    assert_eq!([got.bbox.x1, got.bbox.y1, got.bbox.x2, got.bbox.y2].to_vec(), b, "{tag}: box");
                    kept += 1;
                }
                Ok(_) => panic!("{tag}: the reference failed ({}) and the query did not", exp["error"]),
                // Turn 2's own answer may still be noise; turn 1 must have passed.
                Err(e) if degenerate => assert!(!matches!(e, ModelError::BoxDecode(_)), "{tag}: fallback unused: {e}"),
                Err(e) => assert!(exp["ok"] == Value::Bool(false), "{tag}: {e}"),
            }
        }
    }
    assert!(replaced >= 1 && kept >= 8, "replaced {replaced}, kept {kept}");
}

#[test]
fn package_errors_are_clear() {
    let dir = tempfile::tempdir().unwrap();
    let e = model::load(dir.path(), "cpu").err().unwrap().to_string();
    assert!(e.contains("manifest.json"), "{e}");
    // A manifest from a future exporter is refused, not misread.
    let pkg = &packages()[0];
    let mut manifest: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(pkg.join("manifest.json")).unwrap()).unwrap();
    manifest["format_version"] = 99.into();
    std::fs::write(dir.path().join("manifest.json"), manifest.to_string()).unwrap();
    let e = model::load(dir.path(), "cpu").err().unwrap().to_string();
    assert!(e.contains("format_version 99"), "{e}");
}

/// A model whose hidden states are NaN (generated with a NaN final norm) is refused with a
/// typed error naming the cause; nothing is decoded from it.
#[test]
fn non_finite_model_output_is_a_typed_refusal() {
    let pkg = fixtures().join("packages-broken/tiny-mlp-nan-fp32");
    let mut m = model::load(&pkg, "cpu").unwrap_or_else(|e| panic!("{}: {e}", pkg.display()));
    let (_, image, object) = cases().into_iter().next().unwrap();
    let frame = image::open(&image).unwrap().to_rgb8();
    let working = model::preprocess::working_image(&frame, m.working_size());
    match m.query(&working, &object) {
        Err(e @ model::ModelError::BadOutput(_)) => assert!(e.to_string().contains("non-finite"), "{e}"),
        other => panic!("expected a BadOutput refusal, got {other:?}"),
    }
}

/// What int8 dynamic quantization does to the answers: reported per case (run
/// with `--nocapture` to see the table), and checked to be a real change of
/// the computation that keeps the output finite.
#[test]
fn int8_against_fp32_is_reported() {
    tch::set_num_threads(1);
    for head in ["mlp", "lm"] {
        let dir = fixtures().join("packages");
        let mut fp32 = model::load(&dir.join(format!("tiny-{head}-fp32")), "cpu").unwrap();
        let mut int8 = model::load(&dir.join(format!("tiny-{head}-int8")), "cpu").unwrap();
        let mut max_action_diff = 0f32;
        let mut same_box = 0;
        let mut n = 0;
        for (case, image, object) in cases() {
            let img = image::open(&image).unwrap().to_rgb8();
            let w = preprocess::working_image(&img, 416);
            let (a, b) = (fp32.query(&w, &object), int8.query(&w, &object));
            n += 1;
            match (&a, &b) {
                (Ok(a), Ok(b)) => {
                    same_box += (a.bbox == b.bbox) as usize;
                    if !a.actions.is_empty() {
                        let d = max_diff(&a.actions, &b.actions);
                        assert!(d.is_finite());
                        max_action_diff = max_action_diff.max(d);
                    }
                    eprintln!("{head} {case}: fp32 {:?} int8 {:?}", a.grasp, b.grasp);
                }
                _ => eprintln!(
                    "{head} {case}: fp32 {} / int8 {}",
                    a.as_ref().map(|_| "ok".to_string()).unwrap_or_else(|e| e.to_string()),
                    b.as_ref().map(|_| "ok".to_string()).unwrap_or_else(|e| e.to_string())
                ),
            }
        }
        eprintln!("{head}: int8 kept the fp32 box in {same_box}/{n} cases; max action difference {max_action_diff:.4}");
        if head == "mlp" && same_box > 0 {
            assert!(max_action_diff > 0.0, "int8 changed nothing: was the package quantized?");
        }
    }
}
