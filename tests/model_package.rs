//! Corrupt and hostile model packages (issue 15 items 7 and 8): every manifest value is
//! bounded and checked against the package's own modules, the `files` map is used and
//! confined to the package folder, and a broken TorchScript file gives one clear line.
// Loading a package needs the model backend.
#![cfg(feature = "libtorch")]

use std::path::{Path, PathBuf};
use std::process::Command;

use graspd::model;
use serde_json::Value;

fn tiny() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("target/fixtures/packages/tiny-mlp-fp32")
}

/// A copy of the tiny package in a temporary folder, its manifest edited by `edit`.
fn package_with(edit: impl FnOnce(&mut Value, &Path)) -> tempfile::TempDir {
    let dir = tempfile::tempdir().unwrap();
    for f in ["encode_images.pt", "embed_tokens.pt", "decoder.pt", "tokenizer.json", "manifest.json"] {
        std::fs::copy(tiny().join(f), dir.path().join(f)).unwrap();
    }
    let mut m: Value =
        serde_json::from_str(&std::fs::read_to_string(dir.path().join("manifest.json")).unwrap()).unwrap();
    edit(&mut m, dir.path());
    std::fs::write(dir.path().join("manifest.json"), m.to_string()).unwrap();
    dir
}

fn load_error(dir: &Path) -> String {
    match model::load(dir, "cpu") {
        Ok(_) => panic!("package {} was accepted", dir.display()),
        Err(e) => e.to_string(),
    }
}

#[test]
fn the_unedited_copy_loads() {
    let dir = package_with(|_, _| {});
    model::load(dir.path(), "cpu").unwrap();
}

#[test]
fn absurd_sizes_are_refused_naming_the_field() {
    for (field, value) in [
        ("image_tokens", serde_json::json!(1_000_000_000_000u64)),
        ("working_size", serde_json::json!(1_000_000_000u64)),
        ("num_layers", serde_json::json!(0)),
        ("num_layers", serde_json::json!(100_000)),
        ("head_dim", serde_json::json!(0)),
        ("num_kv_heads", serde_json::json!(1_000_000)),
        ("hidden_size", serde_json::json!(10_000_000)),
        ("vocab_size", serde_json::json!(1u64 << 40)),
        ("image_size", serde_json::json!(0)),
        ("angle_bins", serde_json::json!(0)),
    ] {
        let dir = package_with(|m, _| m[field] = value.clone());
        let e = load_error(dir.path());
        assert!(e.contains(field) && e.contains("manifest.json"), "{field} = {value}: {e}");
    }
    // What the machine can hold: layers × heads × head_dim within their own bounds, but a
    // KV cache larger than this machine's memory.
    let dir = package_with(|m, _| {
        m["num_layers"] = 1024.into();
        m["num_kv_heads"] = 1024.into();
        m["head_dim"] = 4096.into();
        m["image_tokens"] = 16384.into();
    });
    let e = load_error(dir.path());
    assert!(e.contains("MiB per query"), "{e}");
    for (key, value) in [("loc_count", serde_json::json!(i64::MAX)), ("loc0", serde_json::json!(i64::MAX))] {
        let dir = package_with(|m, _| m["token_ids"][key] = value.clone());
        let e = load_error(dir.path());
        assert!(e.contains(&format!("token_ids.{key}")) || e.contains("token_ids.loc0"), "{key}: {e}");
    }
    // LM_new's grasp0: not on an MLP package.
    let dir = package_with(|m, _| m["token_ids"]["grasp0"] = 5.into());
    assert!(load_error(dir.path()).contains("head is mlp"));
    for (field, value) in [
        ("image_std", serde_json::json!([0.5, 0.0, 0.5])),
        ("final_softcap", serde_json::json!(-1.0)),
        ("dtype", serde_json::json!("int4")),
    ] {
        let dir = package_with(|m, _| m[field] = value.clone());
        let e = load_error(dir.path());
        assert!(e.contains(field), "{field}: {e}");
    }
}

#[test]
fn dims_that_disagree_with_the_modules_are_refused_at_load() {
    for (field, value) in [
        ("num_layers", 3),
        ("num_kv_heads", 1),
        ("head_dim", 8),
        ("hidden_size", 32),
        ("vocab_size", 100_000),
        ("image_tokens", 128),
        ("image_size", 112),
    ] {
        let dir = package_with(|m, _| m[field] = value.into());
        let e = load_error(dir.path());
        assert!(e.contains("disagrees with the package's modules") && e.contains(field), "{field} = {value}: {e}");
        assert!(!e.contains('\n') && !e.contains("Traceback") && !e.contains("frame #"), "{field}: not one line: {e}");
    }
}

#[test]
fn the_files_map_is_used_and_confined_to_the_package() {
    // Used: a renamed decoder loads through the map, and a wrong name is a clear error.
    let dir = package_with(|m, p| {
        std::fs::rename(p.join("decoder.pt"), p.join("dec-v2.pt")).unwrap();
        m["files"]["decoder"] = "dec-v2.pt".into();
    });
    model::load(dir.path(), "cpu").unwrap();
    let dir = package_with(|m, _| m["files"]["decoder"] = "missing.pt".into());
    let e = load_error(dir.path());
    assert!(e.contains("files.decoder") && e.contains("missing.pt"), "{e}");
    // Confined: no `..`, no absolute path, no symlink out of the folder.
    for bad in ["../../../etc/passwd", "/etc/passwd", "sub/../../decoder.pt", ""] {
        let dir = package_with(|m, _| m["files"]["decoder"] = bad.into());
        let e = load_error(dir.path());
        assert!(e.contains("files.decoder"), "{bad:?}: {e}");
    }
    let outside = tempfile::tempdir().unwrap();
    std::fs::copy(tiny().join("tokenizer.json"), outside.path().join("tokenizer.json")).unwrap();
    let dir = package_with(|m, p| {
        std::os::unix::fs::symlink(outside.path().join("tokenizer.json"), p.join("tok-link.json")).unwrap();
        m["files"]["tokenizer"] = "tok-link.json".into();
    });
    let e = load_error(dir.path());
    assert!(e.contains("files.tokenizer") && e.contains("outside the package folder"), "{e}");
    let dir = package_with(|m, _| {
        m["files"].as_object_mut().unwrap().remove("embed_tokens");
    });
    assert!(load_error(dir.path()).contains("files.embed_tokens is missing"));
}

/// Item 8: a truncated or random TorchScript file is one line naming the file, without
/// libtorch's C++ backtrace, whatever RUST_BACKTRACE says; through the CLI too.
#[test]
fn a_corrupt_module_file_is_one_line_naming_it() {
    let full = std::fs::read(tiny().join("decoder.pt")).unwrap();
    let mut random = vec![0u8; 4096];
    let mut x: u32 = 12345;
    for b in &mut random {
        x = x.wrapping_mul(1_103_515_245).wrapping_add(12345);
        *b = (x >> 16) as u8;
    }
    for (what, bytes) in [("truncated", full[..full.len() / 3].to_vec()), ("random", random), ("empty", Vec::new())] {
        let dir = package_with(|_, p| std::fs::write(p.join("decoder.pt"), &bytes).unwrap());
        let e = load_error(dir.path());
        assert!(e.contains("decoder.pt"), "{what}: {e}");
        assert!(!e.contains('\n') && !e.contains("frame #") && !e.contains("Exception raised from"), "{what}: {e}");
        let out = Command::new(env!("CARGO_BIN_EXE_graspd"))
            .args(["infer", "--model"])
            .arg(dir.path())
            .args([
                "--image",
                concat!(env!("CARGO_MANIFEST_DIR"), "/firmware_config/recorded/frame_000.png"),
                "--object",
                "cup",
            ])
            .env("RUST_BACKTRACE", "full")
            .output()
            .unwrap();
        assert_eq!(out.status.code(), Some(1), "{what}");
        let stderr = String::from_utf8_lossy(&out.stderr);
        let lines: Vec<&str> = stderr.lines().filter(|l| !l.trim().is_empty() && !l.contains(" INFO ")).collect();
        assert_eq!(lines.len(), 1, "{what}: expected one line:\n{stderr}");
        assert!(lines[0].contains("decoder.pt"), "{what}: {stderr}");
    }
}

/// An LM package's `token_ids.grasp0` (LM_new's `<pos>` tokens) is bounded like `loc0`, and
/// its range may not overlap `<loc>`, `<image>` or `<action>`.
#[test]
fn lm_new_grasp_token_range_is_checked() {
    let lm = Path::new(env!("CARGO_MANIFEST_DIR")).join("target/fixtures/packages/tiny-lm-fp32");
    for (value, want) in
        [(i64::MAX, "outside the vocabulary"), (-3, "outside the vocabulary"), (1024 + 5, "must not overlap")]
    {
        let dir = tempfile::tempdir().unwrap();
        for f in ["encode_images.pt", "embed_tokens.pt", "decoder.pt", "tokenizer.json", "manifest.json"] {
            std::fs::copy(lm.join(f), dir.path().join(f)).unwrap();
        }
        let mut m: Value =
            serde_json::from_str(&std::fs::read_to_string(dir.path().join("manifest.json")).unwrap()).unwrap();
        assert_eq!(m["token_ids"]["loc0"], 1024, "the tiny tokenizer's <loc0000>");
        m["token_ids"]["grasp0"] = value.into();
        std::fs::write(dir.path().join("manifest.json"), m.to_string()).unwrap();
        let e = load_error(dir.path());
        assert!(e.contains("token_ids.grasp0") && e.contains(want), "grasp0 = {value}: {e}");
    }
}

/// A copy of the tiny int8 package (embedding rows in their own file) in a temporary folder.
fn int8_copy() -> tempfile::TempDir {
    let src = Path::new(env!("CARGO_MANIFEST_DIR")).join("target/fixtures/packages/tiny-mlp-int8");
    let dir = tempfile::tempdir().unwrap();
    for e in std::fs::read_dir(&src).unwrap() {
        let e = e.unwrap();
        if e.file_type().unwrap().is_file() {
            std::fs::copy(e.path(), dir.path().join(e.file_name())).unwrap();
        }
    }
    dir
}

#[test]
fn int8_embedding_rows_of_the_wrong_size_or_outside_the_package_are_refused() {
    let dir = int8_copy();
    model::load(dir.path(), "cpu").unwrap();
    let rows = dir.path().join("embed_rows.i8");
    let len = std::fs::metadata(&rows).unwrap().len();
    std::fs::OpenOptions::new().write(true).open(&rows).unwrap().set_len(len - 1).unwrap();
    let e = load_error(dir.path());
    assert!(e.contains("embed_rows.i8") && e.contains("vocab_size x hidden_size"), "{e}");

    let dir = int8_copy();
    let path = dir.path().join("manifest.json");
    let mut m: Value = serde_json::from_str(&std::fs::read_to_string(&path).unwrap()).unwrap();
    m["files"]["embed_rows"] = "../embed_rows.i8".into();
    std::fs::write(&path, m.to_string()).unwrap();
    let e = load_error(dir.path());
    assert!(e.contains("files.embed_rows"), "{e}");
}
