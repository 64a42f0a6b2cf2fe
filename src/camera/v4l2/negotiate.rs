//! Opening a device and negotiating it: capture capability, input, pixel format (the
//! settings' order of preference), size, frame rate, then the controls and the mmap buffers.

use std::os::raw::c_void;

use v4l::buffer::Type as BufType;
use v4l::io::mmap::Stream as MmapStream;
use v4l::video::capture::Parameters;
use v4l::video::Capture;
use v4l::{Device, Format, FourCC};

use super::controls::{apply_controls, ControlReport};
use super::{fourcc_str, ioctl_err, resolve_device};
use crate::camera::{CameraError, CameraSettings, PixelFormat, StreamFormat};

/// An opened, negotiated device ready to stream.
pub(super) struct Opened {
    pub(super) dev: Device,
    pub(super) stream: MmapStream<'static>,
    pub(super) format: StreamFormat,
    pub(super) controls: ControlReport,
}

/// Open `settings.device`, negotiate format/size/rate, apply controls and map the buffers.
pub(super) fn open_and_negotiate(settings: &CameraSettings) -> Result<Opened, CameraError> {
    let device = settings.device.as_str();
    let path = resolve_device(device);
    let dev = Device::with_path(&path).map_err(|source| CameraError::Open { device: device.into(), source })?;
    let caps = dev.query_caps().map_err(ioctl_err(device, "VIDIOC_QUERYCAP"))?;
    use v4l::capability::Flags as Cap;
    if !caps.capabilities.contains(Cap::VIDEO_CAPTURE) || !caps.capabilities.contains(Cap::STREAMING) {
        return Err(CameraError::NotCapture { device: device.into(), driver: caps.driver, card: caps.card });
    }
    if let Some(input) = settings.input {
        let mut i = input as i32;
        // SAFETY: VIDIOC_S_INPUT takes a pointer to one int.
        unsafe {
            v4l::v4l2::ioctl(dev.handle().fd(), v4l::v4l2::vidioc::VIDIOC_S_INPUT, &mut i as *mut _ as *mut c_void)
        }
        .map_err(ioctl_err(device, "VIDIOC_S_INPUT"))?;
    }
    let offered = dev.enum_formats().map_err(ioctl_err(device, "VIDIOC_ENUM_FMT"))?;
    let pick = settings.pixel_formats.iter().copied().find(|pf| {
        pf.fourcc().is_some_and(|c| {
            offered.iter().any(|o| o.fourcc.repr == c || (pf == &PixelFormat::Mjpeg && &o.fourcc.repr == b"JPEG"))
        })
    });
    let Some(pixel_format) = pick else {
        return Err(CameraError::FormatUnavailable {
            device: device.into(),
            asked: settings.pixel_formats.clone(),
            available: offered.iter().map(|o| fourcc_str(o.fourcc)).collect(),
        });
    };
    let code = pixel_format.fourcc().unwrap_or(*b"MJPG");
    let code = if offered.iter().any(|o| o.fourcc.repr == code) { code } else { *b"JPEG" };
    // stride/size 0: a stale bytesperline would otherwise be honoured (vivid does).
    let mut want = Format::new(settings.width, settings.height, FourCC::new(&code));
    want.stride = 0;
    want.size = 0;
    let got = dev.set_format(&want).map_err(ioctl_err(device, "VIDIOC_S_FMT"))?;
    let asked = format!("{}x{} {}", settings.width, settings.height, fourcc_str(want.fourcc));
    let gotstr = format!("{}x{} {}", got.width, got.height, fourcc_str(got.fourcc));
    if got.fourcc != want.fourcc || got.width != settings.width || got.height != settings.height {
        return Err(CameraError::FormatMismatch { device: device.into(), asked, got: gotstr });
    }
    if pixel_format == PixelFormat::Yuyv && got.stride < settings.width * 2 {
        return Err(CameraError::FormatMismatch {
            device: device.into(),
            asked,
            got: format!("{gotstr} with stride {} < 2×width", got.stride),
        });
    }
    let mut fps = 0.0;
    if settings.fps > 0 {
        match dev.set_params(&Parameters::with_fps(settings.fps)) {
            Ok(p) if p.interval.numerator > 0 => {
                fps = p.interval.denominator as f64 / p.interval.numerator as f64;
                // 1% tolerance: NTSC-style 30000/1001 counts as 30
                if (fps - settings.fps as f64).abs() > settings.fps as f64 * 0.01 {
                    return Err(CameraError::FormatMismatch {
                        device: device.into(),
                        asked: format!("{asked} at {} fps", settings.fps),
                        got: format!("{gotstr} at {fps:.2} fps"),
                    });
                }
            }
            Ok(_) => log::warn!("{device}: driver reports no frame interval; frame rate unknown"),
            // Drivers without VIDIOC_S_PARM (e.g. v4l2loopback capture side) run at the producer's rate.
            Err(e) if e.raw_os_error() == Some(libc::ENOTTY) || e.raw_os_error() == Some(libc::EINVAL) => {
                log::warn!("{device}: frame rate cannot be set ({e}); using the device's own rate")
            }
            Err(e) => return Err(ioctl_err(device, "VIDIOC_S_PARM")(e)),
        }
    }
    let controls = apply_controls(&dev, device, settings.controls.iter().map(|(k, v)| (k.as_str(), v.as_i64())))?;
    let mut stream = MmapStream::with_buffers(&dev, BufType::VideoCapture, settings.buffer_count)
        .map_err(ioctl_err(device, "VIDIOC_REQBUFS/mmap"))?;
    stream.set_timeout(settings.read_timeout());
    let format = StreamFormat {
        pixel_format,
        width: got.width,
        height: got.height,
        stride: if pixel_format == PixelFormat::Yuyv { got.stride } else { 0 },
        fps,
    };
    log::info!("{device}: streaming {gotstr} stride {} at {fps:.2} fps", got.stride);
    Ok(Opened { dev, stream, format, controls })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::camera::v4l2::V4l2Source;

    #[test]
    fn a_non_v4l2_file_is_refused_not_a_panic() {
        let s = CameraSettings { device: "/dev/null".into(), ..Default::default() };
        let e = V4l2Source::open(&s).err().expect("must fail");
        assert!(matches!(e, CameraError::Ioctl { what: "VIDIOC_QUERYCAP", .. }), "{e}");
    }
}
