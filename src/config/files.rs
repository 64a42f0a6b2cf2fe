//! `graspd check-config`: beyond the values, every file the configuration names must exist,
//! be readable and parse, so that the unit's `ExecStartPre=` refuses a cell that would only
//! fail (and restart-loop) once the daemon starts. Each problem names the key and its line.

use std::path::Path;

use super::{key_span, line_col, Config, FieldError};
use crate::camera::SourceKind;
use crate::command::{ButtonKind, VoiceEngine};

/// Files larger than this are not configuration or calibration files.
const MAX_TEXT_FILE: u64 = 16 << 20;

impl Config {
    /// Checks the files this (validated, path-resolved) config names; `text` is the config
    /// file's text and `path` its name, for locating keys. Empty when all are usable.
    pub fn check_files(&self, text: &str, path: &Path) -> Vec<FieldError> {
        let mut errors = Vec::new();
        let mut fail = |key: &str, message: String| {
            errors.push(FieldError {
                file: path.to_path_buf(),
                key: key.to_string(),
                line_col: key_span(text, key).map(|s| line_col(text, s.start)),
                message,
            })
        };

        // The model package: its manifest parses and passes its checks, and every file it
        // lists is inside the package and readable. (Loading the modules needs libtorch and
        // seconds; `graspd doctor` does that.)
        let local = self.model.backend == crate::model::Backend::Local;
        match crate::model::Manifest::load(&self.model.package) {
            _ if !local => {} // the remote backend's package is on its server
            Err(e) => fail("model.package", e.to_string()),
            Ok(m) => {
                for role in crate::model::manifest::FILE_ROLES {
                    match m.file(&self.model.package, role) {
                        Err(e) => fail("model.package", e.to_string()),
                        Ok(f) => {
                            if let Err(why) = readable(&f, None) {
                                fail("model.package", why);
                            }
                        }
                    }
                }
            }
        }
        if let Some(package) = &self.model.kind_check {
            match crate::model::kind_check::KindManifest::load(package) {
                Err(e) => fail("model.kind_check", e.to_string()),
                Ok(m) => {
                    if let Err(why) = readable(&m.module_path(package), None) {
                        fail("model.kind_check", why);
                    }
                }
            }
        }
        if let Err(e) = crate::geometry::intrinsics::Intrinsics::load(&self.geometry.intrinsics_path) {
            fail("geometry.intrinsics_path", e.to_string());
        } else if let Err(why) = readable(&self.geometry.intrinsics_path, Some(MAX_TEXT_FILE)) {
            fail("geometry.intrinsics_path", why);
        }
        if let Err(e) = crate::geometry::load_extrinsics(&self.geometry.extrinsics_path) {
            fail("geometry.extrinsics_path", e.to_string());
        }
        if self.camera.source == SourceKind::Recorded {
            if let Err(e) = crate::camera::RecordedSource::open(&self.camera.recorded_dir, false) {
                fail("camera.recorded_dir", e.to_string());
            }
        }
        if let Err(e) = crate::camera::RecordedSource::open(&self.dry_run.frames, false) {
            fail("dry_run.frames", e.to_string());
        }
        if let Some(p) = &self.credentials.password_file {
            if let Err(why) = readable(p, Some(MAX_TEXT_FILE)) {
                fail("credentials.password_file", why);
            }
        }
        // Under systemd (ExecStartPre= gets the unit's credentials) the credential is checked;
        // elsewhere it cannot be, and `graspd run` will say so.
        if let (Some(name), Some(dir)) =
            (&self.credentials.systemd_credential, std::env::var_os("CREDENTIALS_DIRECTORY"))
        {
            if let Err(why) = readable(&Path::new(&dir).join(name), Some(MAX_TEXT_FILE)) {
                fail("credentials.systemd_credential", why);
            }
        }
        if let Some(p) = &self.commands.tcp_token_file {
            if let Err(why) = readable(p, Some(MAX_TEXT_FILE)) {
                fail("commands.tcp_token_file", why);
            }
        }
        // The voice model is only opened when a button records speech.
        let voice = &self.commands.voice;
        if voice.engine == VoiceEngine::Pocketsphinx && self.commands.button.kind != ButtonKind::None {
            for f in [voice.model_path.join("en-us").join("mdef"), voice.model_path.join("cmudict-en-us.dict")] {
                if let Err(why) = readable(&f, None) {
                    fail(
                        "commands.voice.model_path",
                        format!("{why} (the PocketSphinx en-us model: tests/command/setup-voice.sh installs it)"),
                    );
                }
            }
        }
        errors
    }
}

/// The file exists, is a regular file, can be opened for reading and is at most `max` bytes.
fn readable(path: &Path, max: Option<u64>) -> Result<(), String> {
    let meta = std::fs::metadata(path).map_err(|e| format!("{}: {e}", path.display()))?;
    if !meta.is_file() {
        return Err(format!("{} is not a regular file", path.display()));
    }
    if let Some(max) = max {
        if meta.len() > max {
            return Err(format!(
                "{} is {} bytes, more than a file of this kind can be ({max})",
                path.display(),
                meta.len()
            ));
        }
    }
    std::fs::File::open(path).map(|_| ()).map_err(|e| format!("{}: {e}", path.display()))
}
