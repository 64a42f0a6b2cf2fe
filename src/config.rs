//! `graspd.toml`: parsed strictly (unknown keys are errors), then validated into
//! typed values. Every error names the file, the key path and the line/column,
//! because an operator editing a deployment file on a robot cell should never have
//! to guess which line broke start-up.
//!
//! Each pipeline stage owns its settings type (`camera::CameraSettings`, ...) and
//! its own `validate()`, which returns `(key path inside the section, message)`
//! pairs; this module turns those into located [`FieldError`]s.

use std::fmt;
use std::ops::Range;
use std::path::{Path, PathBuf};

use serde::Deserialize;

use crate::{arm, camera, command, geometry, model};

mod files;

/// One problem in a configuration file, located as precisely as the parser allows.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct FieldError {
    pub file: PathBuf,
    /// Dotted key path, e.g. `arm.workspace.x_max`; empty for a syntax error.
    pub key: String,
    /// 1-based line and column, when the key could be found in the file.
    pub line_col: Option<(usize, usize)>,
    pub message: String,
}

impl fmt::Display for FieldError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(f, "{}", self.file.display())?;
        if let Some((line, col)) = self.line_col {
            write!(f, ":{line}:{col}")?;
        }
        if !self.key.is_empty() {
            write!(f, ": `{}`", self.key)?;
        }
        write!(f, ": {}", self.message)
    }
}

#[derive(Debug, thiserror::Error)]
pub enum ConfigError {
    #[error("cannot read config file {path}: {source}")]
    Io {
        path: PathBuf,
        #[source]
        source: std::io::Error,
    },
    #[error("{}", display_all(.0))]
    Invalid(Vec<FieldError>),
    /// No usable password source: the text says which setting is missing.
    #[error("credentials: {0}")]
    Credentials(String),
    #[error("credentials: cannot read {path}: {source}")]
    CredentialsFile {
        path: PathBuf,
        #[source]
        source: std::io::Error,
    },
}

fn display_all(errors: &[FieldError]) -> String {
    let lines: Vec<String> = errors.iter().map(|e| e.to_string()).collect();
    lines.join("\n")
}

impl ConfigError {
    /// The located errors, if this is a validation failure.
    pub fn field_errors(&self) -> &[FieldError] {
        match self {
            ConfigError::Invalid(v) => v,
            _ => &[],
        }
    }
}

/// The whole deployment configuration of one robot cell.
#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Config {
    /// Facts of the cell more than one stage reads (the table plane).
    pub cell: CellSettings,
    pub camera: camera::CameraSettings,
    pub model: model::ModelSettings,
    pub geometry: geometry::GeometrySettings,
    pub arm: arm::ArmSettings,
    pub credentials: CredentialSource,
    pub commands: command::CommandSettings,
    #[serde(default)]
    pub calibrate: CalibrateSettings,
    #[serde(default)]
    pub dry_run: DryRunSettings,
    #[serde(default)]
    pub runtime: RuntimeSettings,
    #[serde(default)]
    pub sim: SimSettings,
}

/// `[sim]`: how `graspd sim` draws this cell (trials, datasets, renders). The daemon never reads
/// it: a real cell's camera sees what it sees.
#[derive(Debug, Clone, Default, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SimSettings {
    /// `graspd` (the simulated cell every shipped model was trained on) or `workshop` (a
    /// domain-shifted cell none of them saw; firmware_config/cell-workshop.toml).
    #[serde(default)]
    pub style: crate::sim::scene::CellStyle,
}

/// `[cell]`: facts of the physical cell that more than one stage reads, each set once here
/// and handed to every stage by [`Config::load`] (the stages' copies are not keys of their
/// sections; a file that still sets one is refused with a pointer here).
#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct CellSettings {
    /// Table plane height in the base frame, metres. Geometry intersects camera rays with
    /// the plane `table_z_m + geometry.object_height_m`; the arm's safety envelope refuses
    /// any tool target below `table_z_m + arm.min_height_m`; the simulated cell puts its
    /// table here. Required: no stage guesses where the table is.
    pub table_z_m: f64,
}

/// Largest plausible |table height| in the base frame, metres.
pub const MAX_TABLE_Z_M: f64 = 2.0;

impl CellSettings {
    fn validate(&self) -> Vec<(String, String)> {
        let mut errs = Vec::new();
        if !self.table_z_m.is_finite() || self.table_z_m.abs() > MAX_TABLE_Z_M {
            errs.push((
                "table_z_m".into(),
                format!(
                    "{} m is not a plausible table height in the base frame (|z| ≤ {MAX_TABLE_Z_M} m)",
                    self.table_z_m
                ),
            ));
        }
        errs
    }

    /// Copies the cell's facts into the stages' settings, which each read their own struct.
    fn hand_to_stages(&self, geometry: &mut geometry::GeometrySettings, arm: &mut arm::ArmSettings) {
        geometry.table_z_m = self.table_z_m;
        arm.table_z_m = self.table_z_m;
    }
}

/// Where the Kortex password comes from. Never inline by default: a file, or a
/// systemd credential (`LoadCredential=` exposes it under `$CREDENTIALS_DIRECTORY`).
#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct CredentialSource {
    /// Path to a file whose first line is the password.
    #[serde(default)]
    pub password_file: Option<PathBuf>,
    /// Name of a systemd credential, read from `$CREDENTIALS_DIRECTORY/<name>`.
    #[serde(default)]
    pub systemd_credential: Option<String>,
    /// Inline password: refused unless `allow_inline_password = true` (bench setups only).
    #[serde(default)]
    pub password: Option<String>,
    #[serde(default)]
    pub allow_inline_password: bool,
}

impl CredentialSource {
    fn validate(&self) -> Vec<(String, String)> {
        let mut errs = Vec::new();
        let sources = [self.password_file.is_some(), self.systemd_credential.is_some(), self.password.is_some()]
            .iter()
            .filter(|b| **b)
            .count();
        if sources != 1 {
            errs.push((
                "password_file".into(),
                format!("exactly one of password_file, systemd_credential, password must be set ({sources} are)"),
            ));
        }
        if self.password.is_some() && !self.allow_inline_password {
            errs.push((
                "password".into(),
                "inline passwords are refused; use password_file or systemd_credential \
                 (or set allow_inline_password = true on a bench setup)"
                    .into(),
            ));
        }
        errs
    }

    /// Reads the password from its source. Done at connect time, not at parse time,
    /// so that `check-config` works on a machine without the secret.
    pub fn resolve(&self) -> Result<String, ConfigError> {
        let read = |p: &Path| {
            std::fs::read_to_string(p)
                .map(|s| s.lines().next().unwrap_or("").to_string())
                .map_err(|source| ConfigError::CredentialsFile { path: p.to_owned(), source })
        };
        let password = if let Some(p) = &self.password_file {
            read(p)?
        } else if let Some(name) = &self.systemd_credential {
            let dir = std::env::var_os("CREDENTIALS_DIRECTORY").ok_or_else(|| {
                ConfigError::Credentials(format!(
                    "systemd credential `{name}` requested but $CREDENTIALS_DIRECTORY is not set \
                     (run under systemd with LoadCredential=)"
                ))
            })?;
            read(&Path::new(&dir).join(name))?
        } else if let Some(p) = &self.password {
            p.clone()
        } else {
            return Err(ConfigError::Credentials("no password source".into()));
        };
        Ok(password)
    }
}

/// `[calibrate]`: how `graspd calibrate collect` takes its samples.
#[derive(Debug, Clone, Default, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct CalibrateSettings {
    #[serde(default)]
    pub collect: crate::calibrate::CollectSettings,
}

/// Offline mode: recorded frames in, motion plan recorded, no motion frame out.
#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct DryRunSettings {
    /// The one dry-run switch. When true, `graspd run` plans and checks every motion but
    /// sends none, and `graspd arm` only reads status or stops. [`Config::load`] hands it
    /// to the arm stage (`ArmSettings::dry_run`, not a key of `[arm]`).
    #[serde(default)]
    pub enabled: bool,
    /// Recorded frames `graspd dry-run` replays (a folder of images or a graspd recording).
    #[serde(default = "default_frames")]
    pub frames: PathBuf,
    /// Tool pose (Kortex units: metres, degrees) at which the recorded frames were
    /// taken; needed for an eye-in-hand camera, since no arm is asked.
    #[serde(default)]
    pub capture_pose: Option<crate::geometry::KortexPose>,
    /// Where dry-run writes annotated images and result records.
    #[serde(default = "default_out_dir")]
    pub out_dir: PathBuf,
}

fn default_frames() -> PathBuf {
    PathBuf::from("recorded")
}

fn default_out_dir() -> PathBuf {
    PathBuf::from("out")
}

impl Default for DryRunSettings {
    fn default() -> Self {
        DryRunSettings { enabled: false, frames: default_frames(), capture_pose: None, out_dir: default_out_dir() }
    }
}

/// Process-level knobs.
#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RuntimeSettings {
    /// libtorch intra-op threads; 0 = one per core.
    #[serde(default = "default_threads")]
    pub inference_threads: usize,
}

fn default_threads() -> usize {
    0
}

impl Default for RuntimeSettings {
    fn default() -> Self {
        RuntimeSettings { inference_threads: default_threads() }
    }
}

/// More libtorch threads than this is a typo, not a machine: each is an OS thread of the
/// daemon's unit (a huge count exhausted the host's PIDs).
pub const MAX_INFERENCE_THREADS: usize = 256;

impl RuntimeSettings {
    fn validate(&self) -> Vec<(String, String)> {
        let mut errs = Vec::new();
        if self.inference_threads > MAX_INFERENCE_THREADS {
            errs.push((
                "inference_threads".into(),
                format!(
                    "{} threads is more than any CPU this daemon runs on (0 = one per core, at most {MAX_INFERENCE_THREADS})",
                    self.inference_threads
                ),
            ));
        }
        errs
    }
}

impl Config {
    /// Reads, parses and validates a config file. Relative paths inside it are
    /// resolved against the file's directory, so a config can be moved with its
    /// calibration files.
    pub fn load(path: &Path) -> Result<Config, ConfigError> {
        let text =
            std::fs::read_to_string(path).map_err(|source| ConfigError::Io { path: path.to_path_buf(), source })?;
        Self::from_str_at(&text, path)
    }

    /// Parses `text` as if it were the file at `path` (used for messages and for
    /// resolving relative paths).
    pub fn from_str_at(text: &str, path: &Path) -> Result<Config, ConfigError> {
        let locate = |key: &str, span: Option<Range<usize>>| FieldError {
            file: path.to_path_buf(),
            key: key.to_string(),
            line_col: span.or_else(|| key_span(text, key)).map(|s| line_col(text, s.start)),
            message: String::new(),
        };
        let de = toml::de::Deserializer::parse(text).map_err(|e| {
            let mut fe = locate("", e.span());
            fe.message = e.message().to_string();
            ConfigError::Invalid(vec![fe])
        })?;
        // Before the typed parse, whose "unknown field" would not say where the setting went.
        let removed: Vec<FieldError> = REMOVED_KEYS
            .iter()
            .filter_map(|r| {
                let span = exact_key_span(text, r.key)?;
                let mut fe = locate(r.key, Some(span));
                fe.message = format!("was removed: {}; set `{}` instead and delete this line", r.why, r.replacement);
                Some(fe)
            })
            .collect();
        if !removed.is_empty() {
            return Err(ConfigError::Invalid(removed));
        }
        let mut config: Config = serde_path_to_error::deserialize(de).map_err(|e| {
            let key = clean_path(&e.path().to_string());
            let inner = e.into_inner();
            let mut fe = locate(&key, inner.span());
            fe.message = inner.message().to_string();
            ConfigError::Invalid(vec![fe])
        })?;

        // Each fact set once, read by every stage that needs it: before validation, which
        // checks e.g. the arm's floor (table + min_height) against its workspace.
        config.cell.hand_to_stages(&mut config.geometry, &mut config.arm);
        config.arm.dry_run = config.dry_run.enabled;

        let mut errors = Vec::new();
        let mut section = |name: &str, errs: Vec<(String, String)>| {
            for (k, msg) in errs {
                let key = if k.is_empty() { name.to_string() } else { format!("{name}.{k}") };
                let mut fe = locate(&key, None);
                fe.message = msg;
                errors.push(fe);
            }
        };
        section("cell", config.cell.validate());
        section("camera", config.camera.validate());
        section("model", config.model.validate());
        section("geometry", config.geometry.validate());
        section("arm", config.arm.validate());
        section("credentials", config.credentials.validate());
        section("commands", config.commands.validate());
        section("calibrate.collect", config.calibrate.collect.validate());
        section("runtime", config.runtime.validate());
        if config.arm.lift_check_m > 0.0 && config.geometry.mode == crate::geometry::HandEyeSetup::EyeInHand {
            // The check compares where the held object should appear with where the model
            // sees the named object; a wrist camera moves with what it holds.
            let msg = "needs geometry.mode = \"eye_to_hand\": an eye-in-hand camera moves with what it holds; set 0";
            section("arm", vec![("lift_check_m".into(), msg.into())]);
        }
        if !errors.is_empty() {
            return Err(ConfigError::Invalid(errors));
        }
        let base = path.parent().unwrap_or(Path::new("."));
        config.resolve_paths(base);
        Ok(config)
    }

    fn resolve_paths(&mut self, base: &Path) {
        let fix = |p: &mut PathBuf| {
            if p.is_relative() && !p.as_os_str().is_empty() {
                *p = lexical_join(base, p);
            }
        };
        fix(&mut self.model.package);
        if let Some(p) = self.model.kind_check.as_mut() {
            fix(p);
        }
        fix(&mut self.geometry.intrinsics_path);
        fix(&mut self.geometry.extrinsics_path);
        fix(&mut self.camera.recorded_dir);
        fix(&mut self.dry_run.frames);
        fix(&mut self.dry_run.out_dir);
        if let Some(p) = self.credentials.password_file.as_mut() {
            fix(p);
        }
        if let Some(p) = self.commands.tcp_token_file.as_mut() {
            fix(p);
        }
        fix(&mut self.commands.voice.model_path);
    }

    /// The facts set once and read by several stages, as `graspd check-config` prints them.
    pub fn shared_facts(&self) -> String {
        format!(
            "cell.table_z_m = {} m: geometry's grasp plane at {} m, the arm's floor at {} m; dry_run.enabled = {}",
            self.cell.table_z_m,
            self.geometry.options().table_z_m + self.geometry.object_height_m,
            crate::arm::SafetyEnvelope::from_settings(&self.arm).floor_z,
            self.dry_run.enabled,
        )
    }

    /// [`Config::load`], then [`Config::check_files`]: what `graspd check-config` runs.
    pub fn load_and_check_files(path: &Path) -> Result<Config, ConfigError> {
        let text =
            std::fs::read_to_string(path).map_err(|source| ConfigError::Io { path: path.to_path_buf(), source })?;
        let config = Self::from_str_at(&text, path)?;
        let errors = config.check_files(&text, path);
        if errors.is_empty() {
            Ok(config)
        } else {
            Err(ConfigError::Invalid(errors))
        }
    }
}

/// `base/rel` with `..` folded into the base where it can be (`firmware_config/../out`
/// → `out`), so logs and messages show the path an operator would type.
fn lexical_join(base: &Path, rel: &Path) -> PathBuf {
    use std::path::Component;
    let mut out = base.to_path_buf();
    for c in rel.components() {
        match c {
            Component::ParentDir if matches!(out.components().next_back(), Some(Component::Normal(_))) => {
                out.pop();
            }
            Component::CurDir => {}
            other => out.push(other.as_os_str()),
        }
    }
    if out.as_os_str().is_empty() {
        out.push(".");
    }
    out
}

/// serde_path_to_error writes `?` for positions it could not name; drop them.
fn clean_path(p: &str) -> String {
    if p == "." {
        return String::new();
    }
    p.replace(".?", "").trim_start_matches('?').to_string()
}

/// 1-based (line, column) of a byte offset.
fn line_col(text: &str, offset: usize) -> (usize, usize) {
    let before = &text[..offset.min(text.len())];
    let line = before.matches('\n').count() + 1;
    let col = before.rsplit('\n').next().map_or(0, |l| l.chars().count()) + 1;
    (line, col)
}

/// A key graspd no longer reads, and the one that took its place.
struct RemovedKey {
    key: &'static str,
    replacement: &'static str,
    why: &'static str,
}

/// Refused with a pointer to the replacement, rather than as a bare unknown field.
const REMOVED_KEYS: &[RemovedKey] = &[
    RemovedKey {
        key: "arm.tool_yaw_offset_deg",
        replacement: "geometry.finger_axis_deg",
        why: "the fingers' opening direction in the tool x–y plane (degrees, 0 = tool x) is set once, \
              by geometry, which computes the whole tool pose the arm is sent",
    },
    RemovedKey {
        key: "geometry.table_z_m",
        replacement: "cell.table_z_m",
        why: "the table plane is set once, in [cell], and read by geometry (the grasp plane), the arm's \
              safety envelope (the floor) and the simulated cell",
    },
    RemovedKey {
        key: "arm.table_z_m",
        replacement: "cell.table_z_m",
        why: "the table plane is set once, in [cell], and read by geometry (the grasp plane), the arm's \
              safety envelope (the floor) and the simulated cell",
    },
    RemovedKey {
        key: "arm.dry_run",
        replacement: "dry_run.enabled",
        why: "dry-run has one switch, [dry_run] enabled, which the daemon, the arm stage and `graspd arm` obey",
    },
];

/// Span of `path` when that exact key is in the document.
fn exact_key_span(text: &str, path: &str) -> Option<Range<usize>> {
    use toml::de::{DeTable, DeValue};
    let doc = DeTable::parse(text).ok()?;
    let mut table = doc.get_ref();
    let mut parts = path.split('.').peekable();
    while let Some(part) = parts.next() {
        let (key, value) = table.iter().find(|(k, _)| k.get_ref().as_ref() == part)?;
        if parts.peek().is_none() {
            return Some(key.span());
        }
        match value.get_ref() {
            DeValue::Table(t) => table = t,
            _ => return None,
        }
    }
    None
}

/// Span of the deepest key of `path` that exists in the document: a missing
/// key is reported at its parent table, which is where it has to be added.
fn key_span(text: &str, path: &str) -> Option<Range<usize>> {
    use toml::de::{DeTable, DeValue};
    let doc = DeTable::parse(text).ok()?;
    let mut table = doc.get_ref();
    let mut best: Option<Range<usize>> = None;
    for part in path.split('.').filter(|p| !p.is_empty()) {
        let Some((key, value)) = table.iter().find(|(k, _)| k.get_ref().as_ref() == part) else {
            break;
        };
        best = Some(key.span());
        match value.get_ref() {
            DeValue::Table(t) => table = t,
            _ => break,
        }
    }
    best
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn line_col_counts_from_one() {
        let t = "a = 1\nbb = 2\n";
        assert_eq!(line_col(t, 0), (1, 1));
        assert_eq!(line_col(t, 6), (2, 1));
        assert_eq!(line_col(t, 9), (2, 4));
    }

    #[test]
    fn key_span_finds_nested_keys() {
        let t = "[arm]\naddress = \"x\"\n[arm.workspace]\nx_max = 0.5\n";
        let s = key_span(t, "arm.workspace.x_max").unwrap();
        assert_eq!(line_col(t, s.start), (4, 1));
        // Missing leaf: the parent's position.
        let s = key_span(t, "arm.workspace.y_max").unwrap();
        assert_eq!(line_col(t, s.start).0, 3);
    }

    #[test]
    fn relative_paths_fold_parent_dirs() {
        assert_eq!(lexical_join(Path::new("firmware_config"), Path::new("../out")), PathBuf::from("out"));
        assert_eq!(
            lexical_join(Path::new("/etc/graspd"), Path::new("intrinsics.yaml")),
            PathBuf::from("/etc/graspd/intrinsics.yaml")
        );
        assert_eq!(lexical_join(Path::new("a"), Path::new("../../b")), PathBuf::from("../b"));
        assert_eq!(lexical_join(Path::new("a"), Path::new("..")), PathBuf::from("."));
    }

    #[test]
    fn a_removed_key_names_the_file_the_key_its_line_and_the_replacement() {
        let text =
            std::fs::read_to_string(concat!(env!("CARGO_MANIFEST_DIR"), "/firmware_config/graspd.toml")).unwrap();
        let at = text.find("\n[arm]\n").expect("an [arm] section") + "\n[arm]\n".len();
        let text = format!("{}tool_yaw_offset_deg = 90.0\n{}", &text[..at], &text[at..]);
        let line = text[..at].matches('\n').count() + 1;
        let err = Config::from_str_at(&text, Path::new("cell.toml")).unwrap_err();
        let errs = err.field_errors();
        assert_eq!(errs.len(), 1, "{err}");
        assert_eq!((errs[0].key.as_str(), errs[0].line_col), ("arm.tool_yaw_offset_deg", Some((line, 1))));
        let msg = err.to_string();
        assert!(msg.starts_with(&format!("cell.toml:{line}:1: `arm.tool_yaw_offset_deg`: was removed: ")), "{msg}");
        assert!(msg.contains("set `geometry.finger_axis_deg` instead"), "{msg}");
        // Dotted keys and inline tables are found too; the same name in another section is not this key.
        assert!(exact_key_span("arm.tool_yaw_offset_deg = 1\n", "arm.tool_yaw_offset_deg").is_some());
        assert_eq!(exact_key_span("[geometry]\ntool_yaw_offset_deg = 1\n", "arm.tool_yaw_offset_deg"), None);
        assert!(exact_key_span("arm = { tool_yaw_offset_deg = 1 }\n", "arm.tool_yaw_offset_deg").is_some());
    }

    #[test]
    fn each_moved_cell_key_names_its_line_and_replacement() {
        let shipped =
            std::fs::read_to_string(concat!(env!("CARGO_MANIFEST_DIR"), "/firmware_config/graspd.toml")).unwrap();
        for (section, line_text, key, replacement) in [
            ("geometry", "table_z_m = 0.0", "geometry.table_z_m", "cell.table_z_m"),
            ("arm", "table_z_m = 0.0", "arm.table_z_m", "cell.table_z_m"),
            ("arm", "dry_run = true", "arm.dry_run", "dry_run.enabled"),
        ] {
            let header = format!("\n[{section}]\n");
            let at = shipped.find(&header).expect("the section") + header.len();
            let text = format!("{}{line_text}\n{}", &shipped[..at], &shipped[at..]);
            let line = text[..at].matches('\n').count() + 1;
            let err = Config::from_str_at(&text, Path::new("cell.toml")).unwrap_err();
            let errs = err.field_errors();
            assert_eq!(errs.len(), 1, "{err}");
            assert_eq!((errs[0].key.as_str(), errs[0].line_col), (key, Some((line, 1))));
            let msg = err.to_string();
            assert!(msg.starts_with(&format!("cell.toml:{line}:1: `{key}`: was removed: ")), "{msg}");
            assert!(msg.contains(&format!("set `{replacement}` instead")), "{msg}");
        }
        // [cell] table_z_m itself is not a removed key.
        assert_eq!(exact_key_span("[cell]\ntable_z_m = 0\n", "arm.table_z_m"), None);
    }

    #[test]
    fn clean_path_drops_unknown_segments() {
        assert_eq!(clean_path("."), "");
        assert_eq!(clean_path("arm.workspace.x_max"), "arm.workspace.x_max");
        assert_eq!(clean_path("camera.controls.?"), "camera.controls");
    }
}
