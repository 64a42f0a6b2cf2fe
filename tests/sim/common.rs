//! A small cell for tests: the firmware configuration with a 160×120 camera (the
//! firmware lens distortion, focal length scaled) and a 104-px working image, so that
//! debug builds render fast.

use std::path::{Path, PathBuf};

pub fn repo() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
}

pub const SMALL_INTRINSICS: &str = "image_width: 160\nimage_height: 120\ncamera_name: test_small\n\
camera_matrix:\n  rows: 3\n  cols: 3\n  data: [138.575, 0.0, 79.9, 0.0, 138.45, 60.3, 0.0, 0.0, 1.0]\n\
distortion_model: plumb_bob\ndistortion_coefficients:\n  rows: 1\n  cols: 5\n  data: [-0.0412, 0.0871, 0.00031, -0.00027, -0.0395]\n";

/// Writes the small cell's config (and its intrinsics) into `dir`; returns the config path.
pub fn small_cell_config(dir: &Path, extra: &[(&str, &str)]) -> PathBuf {
    let fw = repo().join("firmware_config");
    std::fs::write(dir.join("intrinsics.yaml"), SMALL_INTRINSICS).unwrap();
    let mut text = std::fs::read_to_string(fw.join("graspd.toml")).unwrap();
    text = text
        .replace(
            "intrinsics_path = \"intrinsics.yaml\"",
            &format!("intrinsics_path = {:?}", dir.join("intrinsics.yaml")),
        )
        .replace(
            "extrinsics_path = \"extrinsics.yaml\"",
            &format!("extrinsics_path = {:?}", fw.join("extrinsics.yaml")),
        )
        .replace("working_size = 416", "working_size = 104")
        .replace("width = 640\nheight = 480", "width = 160\nheight = 120")
        .replace("package = \"../target", &format!("package = \"{}/target", repo().display()))
        .replace("kind_check = \"../target", &format!("kind_check = \"{}/target", repo().display()));
    for (from, to) in extra {
        assert!(text.contains(from), "{from}");
        text = text.replace(from, to);
    }
    let p = dir.join("graspd.toml");
    std::fs::write(&p, text).unwrap();
    p
}

/// The workshop cell (firmware_config/cell-workshop.toml) at the small cell's size: its wider
/// lens scaled to 160×120, the wrist camera at 27 cm, its 14 cm approach, `[sim] style = "workshop"`.
pub fn small_workshop_config(dir: &Path) -> PathBuf {
    let p = small_cell_config(
        dir,
        &[
            ("capture_pose = { x = 0.45, y = 0.0, z = 0.22,", "capture_pose = { x = 0.45, y = 0.0, z = 0.27,"),
            ("approach_clearance_m = 0.10", "approach_clearance_m = 0.14"),
        ],
    );
    let wide = SMALL_INTRINSICS
        .replace(
            "[138.575, 0.0, 79.9, 0.0, 138.45, 60.3, 0.0, 0.0, 1.0]",
            "[117.05, 0.0, 82.1, 0.0, 116.875, 59.225, 0.0, 0.0, 1.0]",
        )
        .replace("[-0.0412, 0.0871, 0.00031, -0.00027, -0.0395]", "[-0.1183, 0.0942, 0.00052, -0.00041, -0.0218]");
    std::fs::write(dir.join("intrinsics.yaml"), wide).unwrap();
    let text = std::fs::read_to_string(&p).unwrap() + "\n[sim]\nstyle = \"workshop\"\n";
    std::fs::write(&p, text).unwrap();
    p
}

pub fn graspd() -> std::process::Command {
    std::process::Command::new(env!("CARGO_BIN_EXE_graspd"))
}
