//! Stage 1: frames from the camera (V4L2) or from a recording.
//!
//! Everything downstream sees a [`FrameSource`]: the latest RGB [`Frame`] with the kernel's
//! timestamp and sequence number. [`V4l2Source`] captures from a live device (OV5640 over
//! UVC or MIPI), [`RecordedSource`] replays a folder made by [`record`] (or plain images) for
//! dry-run, and both decode through the same [`decode`] code.

pub mod decode;
mod fake;
pub mod jpeg;
mod recorded;
mod settings;
pub mod v4l2;

use std::fmt;
use std::path::PathBuf;
use std::time::Duration;

use serde::{Deserialize, Serialize};

pub use decode::{jpeg_payload, jpeg_to_rgb, yuyv_to_rgb, FrameDecoder};
pub use fake::FakeCamera;
pub use recorded::{record, RecordedFrame, RecordedSource, Recording, RECORDING_FILE};
pub use settings::{CameraSettings, ControlValue, SourceKind};
pub use v4l2::{doctor, ControlReport, V4l2Source};

/// Pixel format delivered by the source, before decoding to RGB.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum PixelFormat {
    /// Motion-JPEG: one JPEG per buffer (V4L2 `MJPG`).
    Mjpeg,
    /// Packed 4:2:2 Y0 U Y1 V (V4L2 `YUYV`).
    Yuyv,
    /// Already RGB (recorded PNG frames); never negotiated with a device.
    Rgb24,
}

impl PixelFormat {
    /// The V4L2 fourcc, for formats a device can be asked for.
    pub fn fourcc(self) -> Option<[u8; 4]> {
        match self {
            PixelFormat::Mjpeg => Some(*b"MJPG"),
            PixelFormat::Yuyv => Some(*b"YUYV"),
            PixelFormat::Rgb24 => None,
        }
    }

    pub fn from_fourcc(code: [u8; 4]) -> Option<Self> {
        match &code {
            b"MJPG" | b"JPEG" => Some(PixelFormat::Mjpeg),
            b"YUYV" => Some(PixelFormat::Yuyv),
            _ => None,
        }
    }

    pub fn negotiable(self) -> bool {
        self.fourcc().is_some()
    }
}

impl fmt::Display for PixelFormat {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(match self {
            PixelFormat::Mjpeg => "MJPG",
            PixelFormat::Yuyv => "YUYV",
            PixelFormat::Rgb24 => "RGB24",
        })
    }
}

/// One decoded frame.
#[derive(Debug, Clone)]
pub struct Frame {
    pub rgb: image::RgbImage,
    pub width: u32,
    pub height: u32,
    /// Capture time from the kernel (CLOCK_MONOTONIC for UVC/vivid), or the recorded one.
    pub timestamp: Duration,
    /// The driver's buffer sequence number (restarts after a reconnect), or the recorded one.
    pub sequence: u32,
    /// Frames delivered by this source so far, counting this one (monotonic, never restarts).
    pub index: u64,
    /// Format the source delivered before decoding.
    pub pixel_format: PixelFormat,
}

impl Frame {
    /// No picture yet: the slot a source fills on its first `latest`.
    pub fn empty() -> Frame {
        Frame {
            rgb: image::RgbImage::new(0, 0),
            width: 0,
            height: 0,
            timestamp: Duration::ZERO,
            sequence: 0,
            index: 0,
            pixel_format: PixelFormat::Rgb24,
        }
    }

    /// A picture a synthetic source (the simulated cell, the tag renderer) made just now:
    /// RGB, stamped on the same monotonic clock as V4L2 frames.
    pub fn rendered(rgb: image::RgbImage, sequence: u32, index: u64) -> Frame {
        let (width, height) = rgb.dimensions();
        Frame {
            rgb,
            width,
            height,
            timestamp: crate::clock::monotonic_now(),
            sequence,
            index,
            pixel_format: PixelFormat::Rgb24,
        }
    }
}

impl StreamFormat {
    /// The format of a synthetic RGB source.
    pub fn rgb(width: u32, height: u32, fps: f64) -> StreamFormat {
        StreamFormat { pixel_format: PixelFormat::Rgb24, width, height, stride: 0, fps }
    }
}

/// Counters since the source was opened.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize)]
pub struct FrameStats {
    /// Buffers received from the driver (or frames read from the recording).
    pub captured: u64,
    /// Frames lost: overwritten before anyone asked for them, plus gaps in the driver's
    /// sequence numbers (frames the kernel dropped because no buffer was queued).
    pub dropped: u64,
    /// Buffers that could not be decoded (bad JPEG, short YUYV, V4L2 ERROR flag): skipped.
    pub corrupt: u64,
    /// Frames handed out by `latest`.
    pub delivered: u64,
    /// Waits for a buffer that ran into the read timeout.
    pub timeouts: u64,
    /// Successful reopen after the device went away.
    pub reconnects: u64,
}

/// What a source was negotiated to deliver.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct StreamFormat {
    pub pixel_format: PixelFormat,
    pub width: u32,
    pub height: u32,
    /// Bytes per line of the raw buffer (YUYV; 0 for compressed formats).
    pub stride: u32,
    /// Frames per second the driver agreed to (0 when unknown).
    pub fps: f64,
}

/// A camera, live or recorded.
pub trait FrameSource: Send {
    /// The newest frame not handed out before, waiting up to `timeout` for one.
    /// Corrupt buffers are skipped (and counted), never returned. The reference is valid
    /// until the next call; clone the frame to keep it.
    fn latest(&mut self, timeout: Duration) -> Result<&Frame, CameraError>;
    fn stats(&self) -> FrameStats;
    fn format(&self) -> StreamFormat;
    /// Human-readable origin (device path or folder) for logs and recordings.
    fn describe(&self) -> String;
}

/// Open the source the settings ask for. Settings are validated first.
pub fn open_source(settings: &CameraSettings) -> Result<Box<dyn FrameSource>, CameraError> {
    let problems = settings.validate();
    if !problems.is_empty() {
        return Err(CameraError::Settings(problems));
    }
    Ok(match settings.source {
        SourceKind::V4l2 => Box::new(V4l2Source::open(settings)?),
        SourceKind::Recorded => Box::new(RecordedSource::open(&settings.recorded_dir, settings.loop_recording)?),
    })
}

#[derive(Debug, thiserror::Error)]
pub enum CameraError {
    #[error("invalid camera settings: {}", .0.iter().map(|(k, m)| format!("camera.{k}: {m}")).collect::<Vec<_>>().join("; "))]
    Settings(Vec<(String, String)>),
    #[error("cannot open camera {device}: {source}")]
    Open { device: String, source: std::io::Error },
    #[error("{device} is not a streaming video capture device (driver {driver}, card {card})")]
    NotCapture { device: String, driver: String, card: String },
    #[error("{device} offers none of the configured pixel formats {asked:?}; it offers {available:?}")]
    FormatUnavailable { device: String, asked: Vec<PixelFormat>, available: Vec<String> },
    #[error("{device}: asked for {asked}, the driver negotiated {got}")]
    FormatMismatch { device: String, asked: String, got: String },
    #[error("{device}: {what} failed: {source}")]
    Ioctl { device: String, what: &'static str, source: std::io::Error },
    #[error("{device}: control {name}: {reason}")]
    Control { device: String, name: String, reason: String },
    #[error("no frame from {device} within {waited:?} ({state})")]
    Timeout { device: String, waited: Duration, state: String },
    /// A frame the driver or its size says is bad (the text says how).
    #[error("corrupt frame: {0}")]
    Corrupt(String),
    /// A frame libjpeg-turbo could not decode.
    #[error("corrupt frame: {0}")]
    CorruptJpeg(#[source] jpeg::JpegError),
    #[error("recording {}: {reason}", path.display())]
    Recording { path: PathBuf, reason: String },
    #[error("recording in {} has no more frames (loop = false)", dir.display())]
    EndOfRecording { dir: PathBuf },
    #[error("{}: {source}", path.display())]
    Io { path: PathBuf, source: std::io::Error },
    #[error("{}: {source}", path.display())]
    Image { path: PathBuf, source: image::ImageError },
    #[error("capture thread for {device} stopped: {reason}")]
    Stopped { device: String, reason: String },
}

impl CameraError {
    /// Corruption counts as a skipped frame rather than a failure of the source.
    pub fn is_corrupt(&self) -> bool {
        matches!(self, CameraError::Corrupt(_) | CameraError::CorruptJpeg(_))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn open_source_validates_and_picks_the_recorded_source() {
        let bad = CameraSettings { width: 7, ..Default::default() };
        let e = open_source(&bad).err().expect("invalid settings must be refused");
        assert!(e.to_string().contains("camera.width"), "{e}");

        let dir = tempfile::tempdir().unwrap();
        let img = image::RgbImage::from_pixel(8, 6, image::Rgb([1, 2, 3]));
        img.save(dir.path().join("0001.png")).unwrap();
        let s = CameraSettings {
            source: SourceKind::Recorded,
            recorded_dir: dir.path().into(),
            loop_recording: true,
            ..Default::default()
        };
        let mut src = open_source(&s).unwrap();
        for _ in 0..3 {
            assert_eq!(src.latest(Duration::ZERO).unwrap().rgb, img); // loops over the one frame
        }
        assert!(src.describe().starts_with("recorded:"));
    }

    #[test]
    fn fourcc_mapping_round_trips() {
        for f in [PixelFormat::Mjpeg, PixelFormat::Yuyv] {
            assert_eq!(PixelFormat::from_fourcc(f.fourcc().unwrap()), Some(f));
        }
        assert_eq!(PixelFormat::Rgb24.fourcc(), None);
        assert_eq!(PixelFormat::from_fourcc(*b"NV12"), None);
    }
}
