//! graspd.toml parsing: the shipped config is valid, and each invalid variant is
//! refused with a message naming the file, the bad key and its line.

use std::path::{Path, PathBuf};

use graspd::config::{Config, ConfigError};

fn shipped_path() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("firmware_config/graspd.toml")
}

fn shipped() -> String {
    std::fs::read_to_string(shipped_path()).unwrap()
}

/// Line (1-based) of the first line of `text` that starts with `prefix`.
fn line_of(text: &str, prefix: &str) -> usize {
    text.lines().position(|l| l.trim_start().starts_with(prefix)).expect(prefix) + 1
}

fn errors_of(text: &str) -> Vec<graspd::config::FieldError> {
    match Config::from_str_at(text, Path::new("cell.toml")) {
        Ok(_) => panic!("config was accepted:\n{text}"),
        Err(ConfigError::Invalid(v)) => v,
        Err(e) => panic!("unexpected error kind: {e}"),
    }
}

/// Replaces the first line starting with `from` by `to`.
fn edit(text: &str, from: &str, to: &str) -> String {
    let mut done = false;
    text.lines()
        .map(|l| {
            if !done && l.trim_start().starts_with(from) {
                done = true;
                to.to_string()
            } else {
                l.to_string()
            }
        })
        .collect::<Vec<_>>()
        .join("\n")
}

fn insert_after(text: &str, after: &str, line: &str) -> String {
    let mut out = Vec::new();
    let mut done = false;
    for l in text.lines() {
        out.push(l.to_string());
        if !done && l.trim_start().starts_with(after) {
            out.push(line.to_string());
            done = true;
        }
    }
    assert!(done, "no line starts with {after}");
    out.join("\n")
}

#[test]
fn shipped_config_is_valid_and_resolves_paths() {
    let c = Config::load(&shipped_path()).expect("shipped config");
    assert!(c.model.package.is_absolute() || c.model.package.starts_with(env!("CARGO_MANIFEST_DIR")));
    assert_eq!(c.arm.username, "admin");
}

#[test]
fn unknown_key_is_named_with_its_line() {
    let text = insert_after(&shipped(), "device = \"cpu\"", "devise = \"cpu\"");
    let errs = errors_of(&text);
    assert_eq!(errs.len(), 1);
    let e = &errs[0];
    assert_eq!(e.key, "model.devise");
    assert_eq!(e.line_col.unwrap().0, line_of(&text, "devise"));
    let msg = e.to_string();
    assert!(msg.starts_with("cell.toml:"), "{msg}");
    assert!(msg.contains("unknown field `devise`"), "{msg}");
}

#[test]
fn the_removed_arm_yaw_offset_points_to_the_geometry_finger_axis() {
    let text = insert_after(&shipped(), "gripper_max_opening_m", "tool_yaw_offset_deg = 90.0");
    let errs = errors_of(&text);
    assert_eq!(errs.len(), 1, "{errs:?}");
    let e = &errs[0];
    assert_eq!(e.key, "arm.tool_yaw_offset_deg");
    assert_eq!(e.line_col.unwrap().0, line_of(&text, "tool_yaw_offset_deg"));
    let msg = e.to_string();
    assert!(msg.starts_with("cell.toml:"), "{msg}");
    assert!(
        msg.contains("`arm.tool_yaw_offset_deg`: was removed") && msg.contains("`geometry.finger_axis_deg`"),
        "{msg}"
    );
    // The demo config does not set it either.
    let demo = Path::new(env!("CARGO_MANIFEST_DIR")).join("firmware_config/demo-fake-arm.toml");
    assert!(!std::fs::read_to_string(demo).unwrap().lines().any(|l| l.trim_start().starts_with("tool_yaw_offset_deg")));
}

/// Issue "One pose, one grasp, one wiring", item 1: the table plane and the dry-run switch
/// are set once (`[cell] table_z_m`, `[dry_run] enabled`). A file that still sets an old key
/// is refused at that key's line, naming the file, the old key and the new one.
#[test]
fn the_removed_table_and_dry_run_keys_point_to_the_one_setting() {
    for (after, line, key, replacement) in [
        ("mode = \"eye_in_hand\"", "table_z_m = 0.0", "geometry.table_z_m", "cell.table_z_m"),
        ("min_height_m", "table_z_m = 0.0", "arm.table_z_m", "cell.table_z_m"),
        ("home_after_grasp", "dry_run = true", "arm.dry_run", "dry_run.enabled"),
    ] {
        let text = insert_after(&shipped(), after, line);
        let errs = errors_of(&text);
        assert_eq!(errs.len(), 1, "{key}: {errs:?}");
        let e = &errs[0];
        assert_eq!(e.key, key);
        // The inserted line, not [cell]'s own table_z_m (line_of finds the first).
        let at = text.lines().position(|l| l.starts_with(after)).unwrap() + 2;
        assert_eq!(e.line_col, Some((at, 1)), "{e}");
        let msg = e.to_string();
        assert!(msg.starts_with(&format!("cell.toml:{at}:1: `{key}`: was removed: ")), "{msg}");
        assert!(msg.contains(&format!("set `{replacement}` instead and delete this line")), "{msg}");
    }
    // Both old table keys at once: both named.
    let text = insert_after(
        &insert_after(&shipped(), "mode = \"eye_in_hand\"", "table_z_m = 0.0"),
        "min_height_m",
        "table_z_m = 0.0",
    );
    let keys: Vec<String> = errors_of(&text).into_iter().map(|e| e.key).collect();
    assert_eq!(keys, ["geometry.table_z_m", "arm.table_z_m"]);
    // No shipped config sets them.
    for f in ["graspd.toml", "demo-fake-arm.toml"] {
        let path = Path::new(env!("CARGO_MANIFEST_DIR")).join("firmware_config").join(f);
        let c = Config::load(&path).unwrap_or_else(|e| panic!("{e}"));
        assert_eq!(c.geometry.table_z_m, c.cell.table_z_m, "{f}");
        assert_eq!(c.arm.table_z_m, c.cell.table_z_m, "{f}");
        assert_eq!(c.arm.dry_run, c.dry_run.enabled, "{f}");
    }
}

/// The table height is required and checked where it is set.
#[test]
fn the_cell_table_is_required_and_plausible() {
    let text = shipped().replace("[cell]\n", "[cell_gone]\n");
    assert!(errors_of(&text)[0].to_string().contains("cell"));
    let text = edit(&shipped(), "table_z_m = 0.0", "table_z_m = 5.0");
    let e = &errors_of(&text)[0];
    assert_eq!(e.key, "cell.table_z_m");
    assert_eq!(e.line_col.unwrap().0, line_of(&text, "table_z_m = 5.0"));
    // The arm's floor is checked against its workspace with the cell's table.
    let text = edit(&shipped(), "table_z_m = 0.0", "table_z_m = 0.75");
    let errs = errors_of(&text);
    assert!(
        errs.iter().any(|e| e.key == "arm.min_height_m" && e.message.contains("cell.table_z_m (0.75)")),
        "{errs:?}"
    );
}

fn cell_with_table(z: f64) -> Config {
    let text = edit(&shipped(), "table_z_m = 0.0", &format!("table_z_m = {z:?}"));
    Config::from_str_at(&text, &shipped_path()).unwrap_or_else(|e| panic!("{e}"))
}

/// The one `[cell] table_z_m` reaches geometry (the grasp plane rays meet), the arm (the
/// safety floor every grasp is planned against) and the simulated cell: each stage is
/// checked by what it computes, so a stage reading any other number fails here.
#[test]
fn the_one_table_height_reaches_geometry_the_arm_safety_check_and_sim() {
    use graspd::arm::motion::{plan_grasp, GraspTarget};
    use graspd::arm::{ArmError, SafetyViolation};
    use graspd::geometry::Geometry;
    use graspd::grasp::GraspRect;

    let low = cell_with_table(0.0);
    let high = cell_with_table(0.05);
    assert_eq!(high.cell.table_z_m, 0.05);
    let grasp = |c: &Config| {
        let geo = Geometry::load(&c.geometry, c.camera.width, c.camera.height).unwrap();
        let capture = c.dry_run.capture_pose.unwrap().to_pose().unwrap();
        geo.grasp_from_working(&GraspRect::new(208.0, 208.0, 60.0, 20.0, 0.0), Some(&capture), None).unwrap()
    };
    let (g_low, g_high) = (grasp(&low), grasp(&high));
    // Geometry: the ray meets the top-surface plane table + object height.
    let surface = |c: &Config| c.cell.table_z_m + c.geometry.object_height_m;
    assert!((g_high.surface_point.p.z - surface(&high)).abs() < 1e-9, "{:?}", g_high.surface_point);
    assert!((g_low.surface_point.p.z - surface(&low)).abs() < 1e-9, "{:?}", g_low.surface_point);
    assert!((g_high.tool_pose.translation().z - g_low.tool_pose.translation().z - 0.05).abs() < 1e-9);

    // Arm: the floor is table + min_height.
    let floor = high.cell.table_z_m + high.arm.min_height_m;
    assert!((graspd::arm::SafetyEnvelope::from_settings(&high.arm).floor_z - floor).abs() < 1e-12);
    let target = |g: &graspd::geometry::GraspPose| GraspTarget { tool_pose: g.tool_pose, opening_m: 0.03 };
    plan_grasp(&target(&g_high), &high.arm).expect("geometry's grasp on the 5 cm table is above its floor");
    plan_grasp(&target(&g_low), &low.arm).expect("geometry's grasp on the 0 cm table is above its floor");
    // The grasp for a table at 0 is 2 cm above it: below the floor of the cell whose table is at 5 cm.
    match plan_grasp(&target(&g_low), &high.arm) {
        Err(ArmError::Safety(SafetyViolation::BelowTable { floor: f, .. })) => {
            assert!((f - floor).abs() < 1e-12, "{f}")
        }
        other => panic!("the arm did not use the cell's table: {other:?}"),
    }

    // Sim: the simulated table is the cell's.
    let views = graspd::sim::cell::CellViews::from_config(&high).unwrap();
    assert_eq!(views.table_z_m, 0.05);
    assert!((views.grasp_plane_z_m - surface(&high)).abs() < 1e-12);
}

#[test]
fn unknown_section_is_refused() {
    let text = format!("{}\n[gripperz]\nx = 1\n", shipped());
    let e = &errors_of(&text)[0];
    assert!(e.to_string().contains("gripperz"), "{e}");
    assert_eq!(e.line_col.unwrap().0, line_of(&text, "[gripperz]"));
}

#[test]
fn wrong_type_names_key_and_line() {
    let text = edit(&shipped(), "device = \"cpu\"", "device = 5");
    let e = &errors_of(&text)[0];
    assert_eq!(e.key, "model.device");
    assert_eq!(e.line_col.unwrap().0, line_of(&text, "device = 5"));
}

#[test]
fn invalid_value_is_caught_by_validation() {
    let text = edit(&shipped(), "device = \"cpu\"", "device = \"tpu\"");
    let e = &errors_of(&text)[0];
    assert_eq!(e.key, "model.device");
    assert!(e.message.contains("tpu"));
    assert_eq!(e.line_col.unwrap().0, line_of(&text, "device = \"tpu\""));
}

#[test]
fn a_memory_budget_that_is_not_positive_is_named_with_its_line() {
    let text = edit(&shipped(), "device = \"cpu\"", "device = \"cpu\"\nmemory_budget_mb = -5");
    let e = &errors_of(&text)[0];
    assert_eq!(e.key, "model.memory_budget_mb");
    assert!(e.message.contains("-5"), "{}", e.message);
    assert_eq!(e.line_col.unwrap().0, line_of(&text, "memory_budget_mb = -5"));
}

#[test]
fn missing_section_is_named() {
    let text = shipped().replace("[model]", "[model_gone]");
    let errs = errors_of(&text);
    assert!(errs[0].to_string().contains("model"), "{}", errs[0]);
}

#[test]
fn syntax_error_has_a_line() {
    let text = edit(&shipped(), "device = \"cpu\"", "device = \"cpu");
    let e = &errors_of(&text)[0];
    assert_eq!(e.line_col.unwrap().0, line_of(&text, "device = \"cpu"));
}

#[test]
fn inline_password_is_refused_by_default() {
    let text = edit(&shipped(), "systemd_credential", "password = \"admin\"");
    let e = &errors_of(&text)[0];
    assert_eq!(e.key, "credentials.password");
    assert!(e.message.contains("inline passwords are refused"));
    // Allowed only when asked for explicitly.
    let ok = insert_after(&text, "password = ", "allow_inline_password = true");
    Config::from_str_at(&ok, Path::new("cell.toml")).unwrap();
}

#[test]
fn password_source_must_be_unique() {
    let text = insert_after(&shipped(), "systemd_credential", "password_file = \"/etc/graspd/pw\"");
    let e = &errors_of(&text)[0];
    assert!(e.message.contains("exactly one of"), "{e}");
}

#[test]
fn systemd_credential_is_read_from_credentials_directory() {
    let dir = tempfile::tempdir().unwrap();
    std::fs::write(dir.path().join("kortex-password"), "s3cret\n").unwrap();
    let c = Config::from_str_at(&shipped(), &shipped_path()).unwrap();
    // SAFETY: this is the only test in this binary that touches the variable.
    unsafe { std::env::set_var("CREDENTIALS_DIRECTORY", dir.path()) };
    assert_eq!(c.credentials.resolve().unwrap(), "s3cret");
    unsafe { std::env::remove_var("CREDENTIALS_DIRECTORY") };
    assert!(c.credentials.resolve().unwrap_err().to_string().contains("CREDENTIALS_DIRECTORY"));
}

/// Issue 15 item 9: counts and durations have upper bounds, each refused at its key and line
/// (100000 inference threads exhausted the host's PIDs; a 1e300 s move timeout panicked in
/// `Duration::from_secs_f64`).
#[test]
fn counts_and_durations_are_bounded() {
    for (from, to, key) in [
        ("inference_threads", "inference_threads = 100000", "runtime.inference_threads"),
        ("move_timeout_s", "move_timeout_s = 1e300", "arm.move_timeout_s"),
        ("gripper_timeout_s", "gripper_timeout_s = 1e9", "arm.gripper_timeout_s"),
        ("call_timeout_ms", "call_timeout_ms = 9223372036854775807", "arm.call_timeout_ms"),
        ("connect_timeout_ms", "connect_timeout_ms = 99999999", "arm.connect_timeout_ms"),
        ("working_size = 416", "working_size = 1000000000", "geometry.working_size"),
        ("undistort_max_iter", "undistort_max_iter = 4000000000", "geometry.undistort_max_iter"),
        ("long_press_ms", "long_press_ms = 99999999999", "commands.button.long_press_ms"),
        // A threshold of 1 would refuse every box, NaN none.
        ("kind_check_min_probability", "kind_check_min_probability = 1.0", "model.kind_check_min_probability"),
        ("kind_check_min_probability", "kind_check_min_probability = nan", "model.kind_check_min_probability"),
    ] {
        let text = edit(&shipped(), from, to);
        let errs = errors_of(&text);
        let e = errs.iter().find(|e| e.key == key).unwrap_or_else(|| panic!("{key} not refused: {errs:?}"));
        assert_eq!(e.line_col.unwrap().0, line_of(&text, to), "{e}");
        assert!(e.to_string().starts_with("cell.toml:"), "{e}");
    }
    // The bound is not a typo trap for real machines.
    let ok = edit(&shipped(), "inference_threads", "inference_threads = 64");
    Config::from_str_at(&ok, &shipped_path()).expect("64 threads is a valid count");
}

/// A copy of the shipped config in `dir` whose path keys all point at `dir` (relative where
/// `relative`), with a password file there.
fn config_in(dir: &Path) -> String {
    let fc = Path::new(env!("CARGO_MANIFEST_DIR")).join("firmware_config");
    for f in ["intrinsics.yaml", "extrinsics.yaml"] {
        std::fs::copy(fc.join(f), dir.join(f)).unwrap();
    }
    std::fs::create_dir_all(dir.join("frames")).unwrap();
    std::fs::copy(fc.join("recorded/frame_000.png"), dir.join("frames/frame_000.png")).unwrap();
    std::fs::write(dir.join("pw"), "admin\n").unwrap();
    let pkg = Path::new(env!("CARGO_MANIFEST_DIR")).join("target/fixtures/packages/tiny-mlp-fp32");
    let text = edit(&shipped(), "package =", &format!("package = {:?}", pkg.display().to_string()));
    let kind = Path::new(env!("CARGO_MANIFEST_DIR")).join("target/models/kind-check");
    let text = edit(&text, "kind_check =", &format!("kind_check = {:?}", kind.display().to_string()));
    let text = edit(&text, "systemd_credential", "password_file = \"pw\"");
    let text = edit(&text, "recorded_dir", "recorded_dir = \"frames\"");
    edit(&text, "frames = \"recorded-sim\"", "frames = \"frames\"")
}

/// Issue 15 item 10: check-config (`Config::load_and_check_files`) checks every file the
/// config names, and refuses a missing or unparsable one at its key and line.
#[test]
fn every_named_file_is_checked_at_its_key() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("cell.toml");
    let good = config_in(dir.path());
    std::fs::write(&path, &good).unwrap();
    Config::load_and_check_files(&path).expect("every file is there");
    let cases = [
        ("package =", "package = \"no-such-package\"", "model.package"),
        ("kind_check =", "kind_check = \"no-such-kind-check\"", "model.kind_check"),
        ("intrinsics_path", "intrinsics_path = \"missing.yaml\"", "geometry.intrinsics_path"),
        ("extrinsics_path", "extrinsics_path = \"intrinsics.yaml\"", "geometry.extrinsics_path"),
        ("frames = \"frames\"", "frames = \"nothing-here\"", "dry_run.frames"),
        ("password_file", "password_file = \"no-pw\"", "credentials.password_file"),
        ("model_path", "model_path = \"/nonexistent/pocketsphinx\"", "commands.voice.model_path"),
    ];
    for (from, to, key) in cases {
        let text = edit(&good, from, to);
        std::fs::write(&path, &text).unwrap();
        let errs = match Config::load_and_check_files(&path) {
            Err(ConfigError::Invalid(v)) => v,
            other => panic!("{key}: {other:?}"),
        };
        let e = errs.iter().find(|e| e.key == key).unwrap_or_else(|| panic!("{key} not named: {errs:?}"));
        assert_eq!(e.line_col.unwrap().0, line_of(&text, to), "{e}");
        assert!(e.to_string().starts_with(&path.display().to_string()), "{e}");
    }
    // A recorded camera source checks its folder; a v4l2 one does not.
    let text =
        edit(&edit(&good, "source = \"v4l2\"", "source = \"recorded\""), "recorded_dir", "recorded_dir = \"empty\"");
    std::fs::create_dir_all(dir.path().join("empty")).unwrap();
    std::fs::write(&path, &text).unwrap();
    let errs = Config::load_and_check_files(&path).unwrap_err();
    assert!(errs.field_errors().iter().any(|e| e.key == "camera.recorded_dir"), "{errs}");
    // An unreadable manifest inside an existing package folder.
    let pkg = dir.path().join("pkg");
    std::fs::create_dir_all(&pkg).unwrap();
    std::fs::write(pkg.join("manifest.json"), "{\"format_version\": 3").unwrap();
    std::fs::write(&path, edit(&good, "package =", "package = \"pkg\"")).unwrap();
    let errs = Config::load_and_check_files(&path).unwrap_err();
    let e = errs.field_errors().iter().find(|e| e.key == "model.package").expect("model.package");
    assert!(e.message.contains("manifest.json"), "{e}");
}

/// Issue 15 item 15: every path key, written relative, resolves against the config file's
/// folder (wherever the process runs).
#[test]
fn every_relative_path_resolves_against_the_config_folder() {
    let base = Path::new("/etc/graspd-test");
    let text = edit(&shipped(), "package =", "package = \"models/pkg\"");
    let text = edit(&text, "kind_check =", "kind_check = \"models/kind\"");
    let text = edit(&text, "systemd_credential", "password_file = \"secrets/pw\"");
    let text = edit(&text, "model_path", "model_path = \"voice/en-us\"");
    let text =
        insert_after(&text, "busy_policy", "tcp_listen = \"127.0.0.1:7010\"\ntcp_token_file = \"secrets/token\"");
    let c = Config::from_str_at(&text, &base.join("graspd.toml")).unwrap();
    assert_eq!(c.model.package, base.join("models/pkg"));
    assert_eq!(c.model.kind_check.as_deref(), Some(base.join("models/kind").as_path()));
    assert_eq!(c.geometry.intrinsics_path, base.join("intrinsics.yaml"));
    assert_eq!(c.geometry.extrinsics_path, base.join("extrinsics.yaml"));
    assert_eq!(c.camera.recorded_dir, base.join("recorded-sim"));
    assert_eq!(c.dry_run.frames, base.join("recorded-sim"));
    assert_eq!(c.dry_run.out_dir, PathBuf::from("/etc/out"));
    assert_eq!(c.credentials.password_file.as_deref(), Some(base.join("secrets/pw").as_path()));
    assert_eq!(c.commands.tcp_token_file.as_deref(), Some(base.join("secrets/token").as_path()));
    assert_eq!(c.commands.voice.model_path, base.join("voice/en-us"));
}

/// The shipped demo configuration is valid and names only files that ship or that set-up
/// generates, and nothing a fresh machine lacks (no credential directory, group or device).
#[test]
fn demo_config_needs_nothing_a_fresh_machine_lacks() {
    let path = Path::new(env!("CARGO_MANIFEST_DIR")).join("firmware_config/demo-fake-arm.toml");
    let c = Config::load_and_check_files(&path).unwrap_or_else(|e| panic!("{e}"));
    assert!(c.credentials.systemd_credential.is_none() && c.credentials.password_file.is_some());
    assert!(c.commands.socket_group.is_none());
    assert_eq!(c.commands.button.kind, graspd::command::ButtonKind::None);
    assert_eq!(c.camera.source, graspd::camera::SourceKind::Recorded);
    assert_eq!(c.arm.address, "127.0.0.1");
    assert!(!c.dry_run.enabled);
}

/// The lift check compares where a fixed camera must now see the held object with where the
/// model sees the named one: an eye-in-hand cell that turns it on is refused at its line.
#[test]
fn the_lift_check_is_refused_for_an_eye_in_hand_camera() {
    let text = insert_after(&shipped(), "lift_height_m", "lift_check_m = 0.05");
    let errs = errors_of(&text);
    assert_eq!(errs.len(), 1, "{errs:?}");
    let e = &errs[0];
    assert_eq!(e.key, "arm.lift_check_m");
    assert_eq!(e.line_col.unwrap().0, line_of(&text, "lift_check_m"));
    assert!(e.to_string().contains("eye_to_hand"), "{e}");
    // With the fixed camera it loads; at the lift's own height it is refused.
    let e2h = edit(&text, "mode = \"eye_in_hand\"", "mode = \"eye_to_hand\"");
    let c = Config::from_str_at(&e2h, Path::new("cell.toml")).expect("an eye-to-hand cell may check its lifts");
    assert_eq!(c.arm.lift_check_m, 0.05);
    let high = edit(&e2h, "lift_check_m", "lift_check_m = 0.15");
    let errs = errors_of(&high);
    assert_eq!((errs.len(), errs[0].key.as_str()), (1, "arm.lift_check_m"), "{errs:?}");
}
