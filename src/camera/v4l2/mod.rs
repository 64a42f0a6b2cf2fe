//! Live capture from a V4L2 device with mmap streaming.
//!
//! A capture thread owns the device: it dequeues buffers, trims MJPEG padding, copies the
//! newest raw buffer into a shared slot and requeues at once, so the driver never runs out
//! of buffers because the daemon is busy. `latest()` swaps that raw buffer out and decodes
//! it; frames that were overwritten before anyone asked are counted as dropped, as are
//! gaps in the driver's sequence numbers. When the device goes away (ENODEV: unplugged,
//! or vivid's `disconnect` control) the thread reopens it with exponential back-off and
//! renegotiates the same format.
//!
//! - `controls`: device controls by their `v4l2-ctl` names (list, apply, set, read);
//! - `negotiate`: open a device and negotiate input, format, size and frame rate;
//! - `capture`: the capture thread (streaming loop, reconnect with back-off);
//! - `source`: [`V4l2Source`], the [`FrameSource`](super::FrameSource) the daemon reads;
//! - `doctor`: what a device offers ([`doctor`] for `graspd doctor`, [`list_modes`]).
//!
//! This file: device paths and the error helpers the pieces share.

mod capture;
mod controls;
mod doctor;
mod negotiate;
mod source;

use std::io;
use std::path::{Path, PathBuf};

use v4l::FourCC;

use super::CameraError;

pub use controls::{
    apply_controls, control_value, list_controls, normalize_control_name, set_control, ControlInfo, ControlReport,
};
pub use doctor::{doctor, list_modes};
pub use source::V4l2Source;

/// `/dev/video0` and `/dev/v4l/by-id/usb-...` are used as given; a bare by-id name is
/// looked up under `/dev/v4l/by-id/`. Symlinks are resolved at every (re)open, because the
/// node number can change when a USB camera is replugged.
pub fn resolve_device(device: &str) -> PathBuf {
    let p = Path::new(device);
    if p.is_absolute() || device.starts_with('.') {
        p.to_path_buf()
    } else {
        Path::new("/dev/v4l/by-id").join(device)
    }
}

fn ioctl_err<'a>(device: &'a str, what: &'static str) -> impl FnOnce(io::Error) -> CameraError + 'a {
    move |source| CameraError::Ioctl { device: device.to_string(), what, source }
}

fn fourcc_str(f: FourCC) -> String {
    String::from_utf8_lossy(&f.repr).into_owned()
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::camera::CameraSettings;

    #[test]
    fn by_id_names_resolve_under_dev_v4l() {
        assert_eq!(resolve_device("/dev/video2"), PathBuf::from("/dev/video2"));
        assert_eq!(
            resolve_device("usb-OmniVision_OV5640-video-index0"),
            PathBuf::from("/dev/v4l/by-id/usb-OmniVision_OV5640-video-index0")
        );
    }

    #[test]
    fn missing_device_is_a_clear_open_error() {
        let s = CameraSettings { device: "/nonexistent/video9".into(), ..Default::default() };
        let e = V4l2Source::open(&s).err().expect("must fail");
        assert!(matches!(e, CameraError::Open { .. }), "{e}");
        assert!(e.to_string().contains("/nonexistent/video9"), "{e}");
        assert!(doctor("/nonexistent/video9").is_err());
    }
}
