//! `[camera]` settings: which frame source, and how to negotiate with a V4L2 device.

use std::collections::BTreeMap;
use std::path::PathBuf;
use std::time::Duration;

use serde::Deserialize;

use super::PixelFormat;

/// Where frames come from.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum SourceKind {
    /// A live V4L2 device (OV5640 over USB/UVC or MIPI).
    V4l2,
    /// A folder of images or a recording made by `graspd record` (dry-run).
    Recorded,
}

/// A camera control value from the settings file: `exposure_time_absolute = 250`,
/// `focus_automatic_continuous = false`.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Deserialize)]
#[serde(untagged)]
pub enum ControlValue {
    Bool(bool),
    Int(i64),
}

impl ControlValue {
    pub fn as_i64(self) -> i64 {
        match self {
            ControlValue::Bool(b) => i64::from(b),
            ControlValue::Int(v) => v,
        }
    }
}

#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct CameraSettings {
    /// `v4l2` or `recorded`.
    pub source: SourceKind,
    /// Device node (`/dev/video0`), a stable `/dev/v4l/by-id/...` path, or just the by-id
    /// name (looked up under `/dev/v4l/by-id/`).
    pub device: String,
    /// Pixel formats to try, most preferred first (`mjpeg`, `yuyv`).
    pub pixel_formats: Vec<PixelFormat>,
    pub width: u32,
    pub height: u32,
    /// Frames per second asked of the driver; 0 keeps the driver's default interval.
    pub fps: u32,
    /// Video input to select (VIDIOC_S_INPUT) before negotiating; none keeps the current one.
    pub input: Option<u32>,
    /// mmap buffers requested from the driver (it may grant more).
    pub buffer_count: u32,
    /// Longest wait for one buffer from the driver; a dead camera never blocks longer.
    pub read_timeout_ms: u64,
    /// First and largest wait between reconnect attempts after the device went away.
    pub reconnect_backoff_min_ms: u64,
    pub reconnect_backoff_max_ms: u64,
    /// Controls applied by name after negotiation, with names as `v4l2-ctl` spells them
    /// (lowercase, non-alphanumerics as `_`): `exposure_time_absolute`, `gain`,
    /// `white_balance_automatic`, `focus_automatic_continuous`, ...
    pub controls: BTreeMap<String, ControlValue>,
    /// Folder with `recording.json` (from `graspd record`) or plain PNG/JPEG images.
    pub recorded_dir: PathBuf,
    /// Replay the recording again from the start when it ends.
    #[serde(rename = "loop")]
    pub loop_recording: bool,
}

impl Default for CameraSettings {
    fn default() -> Self {
        CameraSettings {
            source: SourceKind::V4l2,
            device: "/dev/video0".into(),
            pixel_formats: vec![PixelFormat::Mjpeg, PixelFormat::Yuyv],
            width: 1280,
            height: 720,
            fps: 30,
            input: None,
            buffer_count: 4,
            read_timeout_ms: 1000,
            reconnect_backoff_min_ms: 200,
            reconnect_backoff_max_ms: 5000,
            controls: BTreeMap::new(),
            recorded_dir: PathBuf::new(),
            loop_recording: false,
        }
    }
}

impl CameraSettings {
    pub fn read_timeout(&self) -> Duration {
        Duration::from_millis(self.read_timeout_ms)
    }

    /// Problems as (key relative to `[camera]`, message); empty when the settings are usable.
    pub fn validate(&self) -> Vec<(String, String)> {
        let mut errs = Vec::new();
        let mut err = |k: &str, m: String| errs.push((k.to_string(), m));
        match self.source {
            SourceKind::V4l2 => {
                if self.device.trim().is_empty() {
                    err("device", "must name a V4L2 device, e.g. /dev/video0".into());
                }
                if self.pixel_formats.is_empty() {
                    err("pixel_formats", "must list at least one of \"mjpeg\", \"yuyv\"".into());
                }
                for (i, f) in self.pixel_formats.iter().enumerate() {
                    if !f.negotiable() {
                        err(
                            &format!("pixel_formats[{i}]"),
                            format!("{f} cannot be captured; use \"mjpeg\" or \"yuyv\""),
                        );
                    } else if self.pixel_formats[..i].contains(f) {
                        err(&format!("pixel_formats[{i}]"), format!("{f} is listed twice"));
                    }
                }
            }
            SourceKind::Recorded => {
                if self.recorded_dir.as_os_str().is_empty() {
                    err("recorded_dir", "source = \"recorded\" needs a folder of frames".into());
                }
            }
        }
        // OV5640's largest mode is 2592x1944; allow headroom but refuse nonsense.
        if !(16..=8192).contains(&self.width) || !self.width.is_multiple_of(2) {
            err("width", format!("{} is not an even width in 16..=8192", self.width));
        }
        if !(16..=8192).contains(&self.height) {
            err("height", format!("{} is not a height in 16..=8192", self.height));
        }
        if self.fps > 240 {
            err("fps", format!("{} fps is beyond any camera this daemon drives (max 240)", self.fps));
        }
        if !(2..=32).contains(&self.buffer_count) {
            err("buffer_count", format!("{} is outside 2..=32 (2 is the minimum for streaming)", self.buffer_count));
        }
        if !(10..=60_000).contains(&self.read_timeout_ms) {
            err("read_timeout_ms", format!("{} ms is outside 10..=60000", self.read_timeout_ms));
        }
        if self.reconnect_backoff_min_ms == 0 {
            err("reconnect_backoff_min_ms", "must be > 0 so a missing camera is not polled in a busy loop".into());
        }
        if self.reconnect_backoff_max_ms < self.reconnect_backoff_min_ms {
            err(
                "reconnect_backoff_max_ms",
                format!(
                    "{} is below reconnect_backoff_min_ms = {}",
                    self.reconnect_backoff_max_ms, self.reconnect_backoff_min_ms
                ),
            );
        }
        for name in self.controls.keys() {
            if super::v4l2::normalize_control_name(name) != *name || name.is_empty() {
                err(
                    &format!("controls.{name}"),
                    format!(
                        "control names are lowercase with '_' (as v4l2-ctl prints them), e.g. \"{}\"",
                        super::v4l2::normalize_control_name(name)
                    ),
                );
            }
        }
        errs
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn defaults_are_valid() {
        assert_eq!(CameraSettings::default().validate(), vec![]);
    }

    #[test]
    fn parses_toml_with_controls_and_loop() {
        let s: CameraSettings = toml::from_str(
            r#"
            source = "recorded"
            recorded_dir = "/tmp/rec"
            loop = true
            pixel_formats = ["yuyv"]
            [controls]
            gain = 10
            focus_automatic_continuous = false
            "#,
        )
        .unwrap();
        assert_eq!(s.source, SourceKind::Recorded);
        assert!(s.loop_recording);
        assert_eq!(s.pixel_formats, vec![PixelFormat::Yuyv]);
        assert_eq!(s.controls["gain"], ControlValue::Int(10));
        assert_eq!(s.controls["focus_automatic_continuous"].as_i64(), 0);
        assert!(s.validate().is_empty());
    }

    #[test]
    fn unknown_keys_are_refused() {
        let r: Result<CameraSettings, _> = toml::from_str("widht = 640");
        assert!(r.is_err());
    }

    #[test]
    fn validate_names_each_bad_field() {
        let s = CameraSettings {
            pixel_formats: vec![PixelFormat::Yuyv, PixelFormat::Yuyv, PixelFormat::Rgb24],
            width: 641,
            buffer_count: 1,
            reconnect_backoff_min_ms: 500,
            reconnect_backoff_max_ms: 100,
            controls: [("Exposure Time".to_string(), ControlValue::Int(3))].into(),
            ..Default::default()
        };
        let keys: Vec<String> = s.validate().into_iter().map(|(k, _)| k).collect();
        assert_eq!(
            keys,
            [
                "pixel_formats[1]",
                "pixel_formats[2]",
                "width",
                "buffer_count",
                "reconnect_backoff_max_ms",
                "controls.Exposure Time"
            ]
        );
        let rec = CameraSettings { source: SourceKind::Recorded, ..Default::default() };
        assert_eq!(rec.validate()[0].0, "recorded_dir");
    }
}
