//! What a device offers, for people and tools: the `graspd doctor` listing (identity,
//! inputs, formats with sizes and rates, controls) and the modes of one format.

use std::os::raw::c_void;

use v4l::video::Capture;
use v4l::{Device, FourCC};

use super::controls::{
    get_control, kind_name, list_controls, CTRL_FLAG_INACTIVE, CTRL_FLAG_READ_ONLY, CTRL_TYPE_BOOLEAN,
    CTRL_TYPE_INTEGER, CTRL_TYPE_INTEGER_MENU, CTRL_TYPE_MENU,
};
use super::{fourcc_str, ioctl_err, resolve_device};
use crate::camera::{CameraError, PixelFormat};

/// Human-readable listing of a device for `graspd doctor`: identity, inputs, formats with
/// their sizes and frame rates, and controls with ranges and current values.
pub fn doctor(device: &str) -> Result<String, CameraError> {
    use std::fmt::Write;
    let path = resolve_device(device);
    let dev = Device::with_path(&path).map_err(|source| CameraError::Open { device: device.into(), source })?;
    let caps = dev.query_caps().map_err(ioctl_err(device, "VIDIOC_QUERYCAP"))?;
    let mut s = String::new();
    let real = std::fs::canonicalize(&path).unwrap_or(path.clone());
    let _ = writeln!(s, "device {device} ({})", real.display());
    let _ = writeln!(
        s,
        "  driver {} card {:?} bus {} version {}.{}.{}",
        caps.driver, caps.card, caps.bus, caps.version.0, caps.version.1, caps.version.2
    );
    let _ = writeln!(s, "  capabilities {}", caps.capabilities);
    for (i, name) in list_inputs(&dev).into_iter().enumerate() {
        let _ = writeln!(s, "  input {i}: {name}");
    }
    let formats = dev.enum_formats().map_err(ioctl_err(device, "VIDIOC_ENUM_FMT"))?;
    let _ = writeln!(s, "formats ({}):", formats.len());
    for f in &formats {
        let _ = writeln!(
            s,
            "  {} {:?}{}",
            fourcc_str(f.fourcc),
            f.description,
            if PixelFormat::from_fourcc(f.fourcc.repr).is_some() { "  [graspd can use]" } else { "" }
        );
        for size in dev.enum_framesizes(f.fourcc).unwrap_or_default() {
            match size.size {
                v4l::framesize::FrameSizeEnum::Discrete(d) => {
                    let rates: Vec<String> = dev
                        .enum_frameintervals(f.fourcc, d.width, d.height)
                        .unwrap_or_default()
                        .iter()
                        .map(|iv| match &iv.interval {
                            v4l::frameinterval::FrameIntervalEnum::Discrete(fr) => {
                                fps_str(fr.numerator, fr.denominator)
                            }
                            v4l::frameinterval::FrameIntervalEnum::Stepwise(sw) => {
                                format!(
                                    "{}..{}",
                                    fps_str(sw.max.numerator, sw.max.denominator),
                                    fps_str(sw.min.numerator, sw.min.denominator)
                                )
                            }
                        })
                        .collect();
                    let _ = writeln!(s, "    {}x{} fps {}", d.width, d.height, rates.join(" "));
                }
                v4l::framesize::FrameSizeEnum::Stepwise(sw) => {
                    let _ = writeln!(
                        s,
                        "    {}x{} .. {}x{} step {}x{}",
                        sw.min_width, sw.min_height, sw.max_width, sw.max_height, sw.step_width, sw.step_height
                    );
                }
            }
        }
    }
    let controls = list_controls(&dev).map_err(ioctl_err(device, "VIDIOC_QUERY_EXT_CTRL"))?;
    let _ = writeln!(s, "controls ({}):", controls.len());
    for c in &controls {
        let cur = if matches!(c.kind, CTRL_TYPE_INTEGER | CTRL_TYPE_BOOLEAN | CTRL_TYPE_MENU | CTRL_TYPE_INTEGER_MENU) {
            get_control(&dev, c.id).map(|v| v.to_string()).unwrap_or_else(|e| format!("? ({e})"))
        } else {
            "-".into()
        };
        let _ = write!(
            s,
            "  {} ({}) {} min={} max={} step={} default={} value={}",
            c.key,
            c.name,
            kind_name(c.kind),
            c.minimum,
            c.maximum,
            c.step,
            c.default,
            cur
        );
        if c.flags & CTRL_FLAG_INACTIVE != 0 {
            s.push_str(" inactive");
        }
        if c.flags & CTRL_FLAG_READ_ONLY != 0 {
            s.push_str(" read-only");
        }
        s.push('\n');
        for (i, label) in &c.menu {
            let _ = writeln!(s, "      {i}: {label}");
        }
    }
    Ok(s)
}

fn fps_str(num: u32, den: u32) -> String {
    if num == 0 {
        return "?".into();
    }
    let f = den as f64 / num as f64;
    if (f - f.round()).abs() < 0.005 {
        format!("{}", f.round())
    } else {
        format!("{f:.2}")
    }
}

fn list_inputs(dev: &Device) -> Vec<String> {
    let mut names = Vec::new();
    for index in 0..64u32 {
        // SAFETY: POD kernel struct.
        let mut inp: v4l::v4l_sys::v4l2_input = unsafe { std::mem::zeroed() };
        inp.index = index;
        // SAFETY: VIDIOC_ENUMINPUT fills one v4l2_input.
        if unsafe {
            v4l::v4l2::ioctl(dev.handle().fd(), v4l::v4l2::vidioc::VIDIOC_ENUMINPUT, &mut inp as *mut _ as *mut c_void)
        }
        .is_err()
        {
            break;
        }
        // SAFETY: NUL-terminated by the kernel.
        names.push(unsafe { std::ffi::CStr::from_ptr(inp.name.as_ptr() as *const _) }.to_string_lossy().into_owned());
    }
    names
}

/// Every (width, height, fps) the device lists for a format, for tests and tools that
/// need to pick a mode the driver supports.
pub fn list_modes(device: &str, format: PixelFormat) -> Result<Vec<(u32, u32, Vec<f64>)>, CameraError> {
    let path = resolve_device(device);
    let dev = Device::with_path(&path).map_err(|source| CameraError::Open { device: device.into(), source })?;
    let Some(code) = format.fourcc() else { return Ok(vec![]) };
    let fourcc = FourCC::new(&code);
    let mut out = Vec::new();
    for size in dev.enum_framesizes(fourcc).unwrap_or_default() {
        if let v4l::framesize::FrameSizeEnum::Discrete(d) = size.size {
            let fps = dev
                .enum_frameintervals(fourcc, d.width, d.height)
                .unwrap_or_default()
                .iter()
                .filter_map(|iv| match &iv.interval {
                    v4l::frameinterval::FrameIntervalEnum::Discrete(fr) if fr.numerator > 0 => {
                        Some(fr.denominator as f64 / fr.numerator as f64)
                    }
                    _ => None,
                })
                .collect();
            out.push((d.width, d.height, fps));
        }
    }
    Ok(out)
}
