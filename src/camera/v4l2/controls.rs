//! Device controls by name: the driver's list read with raw ioctls, names normalized the
//! way `v4l2-ctl` prints them, and setting or reading one control by that name.

use std::io;
use std::os::raw::c_void;

use v4l::Device;

use super::{ioctl_err, resolve_device};
use crate::camera::CameraError;

/// Control names as `v4l2-ctl` prints them: lowercase, runs of non-alphanumerics → `_`.
/// "White Balance, Automatic" → `white_balance_automatic`.
pub fn normalize_control_name(name: &str) -> String {
    let mut out = String::with_capacity(name.len());
    for c in name.chars() {
        if c.is_ascii_alphanumeric() {
            out.push(c.to_ascii_lowercase());
        } else if !out.is_empty() && !out.ends_with('_') {
            out.push('_');
        }
    }
    while out.ends_with('_') {
        out.pop();
    }
    out
}

/// One control as the driver describes it (read with raw ioctls: the `v4l` crate panics on
/// control types it does not know, and vivid has several).
#[derive(Debug, Clone)]
pub struct ControlInfo {
    pub id: u32,
    pub name: String,
    /// `normalize_control_name(name)`: what settings use.
    pub key: String,
    pub kind: u32,
    pub minimum: i64,
    pub maximum: i64,
    pub step: u64,
    pub default: i64,
    pub flags: u32,
    /// Menu entries (index, label) for menu controls.
    pub menu: Vec<(u32, String)>,
}

pub(super) const CTRL_TYPE_INTEGER: u32 = 1;
pub(super) const CTRL_TYPE_BOOLEAN: u32 = 2;
pub(super) const CTRL_TYPE_MENU: u32 = 3;
pub(super) const CTRL_TYPE_BUTTON: u32 = 4;
pub(super) const CTRL_TYPE_INTEGER64: u32 = 5;
pub(super) const CTRL_TYPE_CTRL_CLASS: u32 = 6;
pub(super) const CTRL_TYPE_INTEGER_MENU: u32 = 9;
pub(super) const CTRL_FLAG_DISABLED: u32 = 0x1;
pub(super) const CTRL_FLAG_READ_ONLY: u32 = 0x4;
pub(super) const CTRL_FLAG_INACTIVE: u32 = 0x10;

pub(super) fn kind_name(kind: u32) -> &'static str {
    match kind {
        CTRL_TYPE_INTEGER => "int",
        CTRL_TYPE_BOOLEAN => "bool",
        CTRL_TYPE_MENU => "menu",
        CTRL_TYPE_BUTTON => "button",
        CTRL_TYPE_INTEGER64 => "int64",
        CTRL_TYPE_INTEGER_MENU => "intmenu",
        7 => "string",
        8 => "bitmask",
        _ => "compound",
    }
}

/// Every control the device offers (control-class headers skipped).
pub fn list_controls(dev: &Device) -> io::Result<Vec<ControlInfo>> {
    use v4l::v4l_sys::{v4l2_query_ext_ctrl, v4l2_querymenu, V4L2_CTRL_FLAG_NEXT_COMPOUND, V4L2_CTRL_FLAG_NEXT_CTRL};
    let fd = dev.handle().fd();
    let mut out = Vec::new();
    let mut id = 0u32;
    loop {
        // SAFETY: plain-old-data kernel struct, zero is a valid initial value.
        let mut q: v4l2_query_ext_ctrl = unsafe { std::mem::zeroed() };
        q.id = id | V4L2_CTRL_FLAG_NEXT_CTRL | V4L2_CTRL_FLAG_NEXT_COMPOUND;
        // SAFETY: the ioctl writes at most size_of::<v4l2_query_ext_ctrl>() into `q`.
        let r =
            unsafe { v4l::v4l2::ioctl(fd, v4l::v4l2::vidioc::VIDIOC_QUERY_EXT_CTRL, &mut q as *mut _ as *mut c_void) };
        match r {
            Ok(()) => {}
            Err(e) if e.raw_os_error() == Some(libc::EINVAL) => break, // end of list
            Err(e) => return Err(e),
        }
        id = q.id;
        if q.type_ == CTRL_TYPE_CTRL_CLASS {
            continue;
        }
        // SAFETY: the kernel NUL-terminates `name` within its 32 bytes.
        let name = unsafe { std::ffi::CStr::from_ptr(q.name.as_ptr()) }.to_string_lossy().into_owned();
        let mut menu = Vec::new();
        if (q.type_ == CTRL_TYPE_MENU || q.type_ == CTRL_TYPE_INTEGER_MENU)
            && q.maximum >= q.minimum
            && q.maximum - q.minimum < 256
        {
            for index in q.minimum..=q.maximum {
                // SAFETY: as above.
                let mut m: v4l2_querymenu = unsafe { std::mem::zeroed() };
                m.id = q.id;
                m.index = index as u32;
                // SAFETY: the ioctl fills `m`; drivers return EINVAL for holes in the menu.
                let ok = unsafe {
                    v4l::v4l2::ioctl(fd, v4l::v4l2::vidioc::VIDIOC_QUERYMENU, &mut m as *mut _ as *mut c_void)
                };
                if ok.is_ok() {
                    // SAFETY: union member chosen by the control type.
                    let label = unsafe {
                        if q.type_ == CTRL_TYPE_MENU {
                            std::ffi::CStr::from_ptr(m.__bindgen_anon_1.name.as_ptr() as *const _)
                                .to_string_lossy()
                                .into_owned()
                        } else {
                            {
                                let v = m.__bindgen_anon_1.value;
                                v.to_string()
                            }
                        }
                    };
                    menu.push((index as u32, label));
                }
            }
        }
        out.push(ControlInfo {
            id: q.id,
            key: normalize_control_name(&name),
            name,
            kind: q.type_,
            minimum: q.minimum,
            maximum: q.maximum,
            step: q.step,
            default: q.default_value,
            flags: q.flags,
            menu,
        });
    }
    Ok(out)
}

pub(super) fn get_control(dev: &Device, id: u32) -> io::Result<i32> {
    let mut c = v4l::v4l_sys::v4l2_control { id, value: 0 };
    // SAFETY: VIDIOC_G_CTRL reads/writes one v4l2_control.
    unsafe { v4l::v4l2::ioctl(dev.handle().fd(), v4l::v4l2::vidioc::VIDIOC_G_CTRL, &mut c as *mut _ as *mut c_void)? };
    Ok(c.value)
}

fn set_control_raw(dev: &Device, id: u32, value: i32) -> io::Result<()> {
    let mut c = v4l::v4l_sys::v4l2_control { id, value };
    // SAFETY: VIDIOC_S_CTRL reads/writes one v4l2_control.
    unsafe { v4l::v4l2::ioctl(dev.handle().fd(), v4l::v4l2::vidioc::VIDIOC_S_CTRL, &mut c as *mut _ as *mut c_void) }
}

/// Outcome of applying the settings' controls.
#[derive(Debug, Clone, Default, PartialEq, Eq)]
pub struct ControlReport {
    /// (key, value set)
    pub applied: Vec<(String, i64)>,
    /// Keys the device does not have.
    pub unknown: Vec<String>,
    /// (key, why) for controls that exist but could not be set.
    pub failed: Vec<(String, String)>,
}

/// Set controls by their normalized name. Buttons are pressed for any value. Unknown names
/// and refused values are reported (and logged), not fatal: a camera without auto-focus
/// still captures.
pub fn apply_controls<'a>(
    dev: &Device,
    device: &str,
    wanted: impl IntoIterator<Item = (&'a str, i64)>,
) -> Result<ControlReport, CameraError> {
    let controls = list_controls(dev).map_err(ioctl_err(device, "VIDIOC_QUERY_EXT_CTRL"))?;
    let mut report = ControlReport::default();
    for (key, value) in wanted {
        let Some(c) = controls.iter().find(|c| c.key == key) else {
            log::warn!(
                "{device}: no control named {key:?}; it has: {}",
                controls.iter().map(|c| c.key.as_str()).collect::<Vec<_>>().join(", ")
            );
            report.unknown.push(key.to_string());
            continue;
        };
        let why = if c.flags & (CTRL_FLAG_READ_ONLY | CTRL_FLAG_DISABLED) != 0 {
            Some("is read-only or disabled".to_string())
        } else if !matches!(
            c.kind,
            CTRL_TYPE_INTEGER | CTRL_TYPE_BOOLEAN | CTRL_TYPE_MENU | CTRL_TYPE_BUTTON | CTRL_TYPE_INTEGER_MENU
        ) {
            Some(format!("has type {} which settings cannot set", kind_name(c.kind)))
        } else if c.kind != CTRL_TYPE_BUTTON && (value < c.minimum || value > c.maximum) {
            Some(format!("value {value} is outside {}..={}", c.minimum, c.maximum))
        } else {
            match set_control_raw(dev, c.id, value as i32) {
                Ok(()) => None,
                Err(e) => Some(format!("VIDIOC_S_CTRL({value}) failed: {e}")),
            }
        };
        match why {
            None => {
                if c.flags & CTRL_FLAG_INACTIVE != 0 {
                    // e.g. manual exposure while auto exposure is on: stored, not in effect
                    log::warn!("{device}: control {key} is inactive; the value is stored but has no effect yet");
                }
                log::info!("{device}: set {key} = {value}");
                report.applied.push((key.to_string(), value));
            }
            Some(w) => {
                log::warn!("{device}: control {key} {w}");
                report.failed.push((key.to_string(), w));
            }
        }
    }
    Ok(report)
}

/// Set one control by name on an open device node, failing if it is unknown or refused.
/// (Used by tools and tests, e.g. to press vivid's `disconnect` button.)
pub fn set_control(device: &str, key: &str, value: i64) -> Result<(), CameraError> {
    let path = resolve_device(device);
    let dev = Device::with_path(&path).map_err(|source| CameraError::Open { device: device.into(), source })?;
    let r = apply_controls(&dev, device, [(key, value)])?;
    if let Some(k) = r.unknown.first() {
        return Err(CameraError::Control { device: device.into(), name: k.clone(), reason: "no such control".into() });
    }
    if let Some((k, why)) = r.failed.first() {
        return Err(CameraError::Control { device: device.into(), name: k.clone(), reason: why.clone() });
    }
    Ok(())
}

/// Current value of the control named `key` (normalized name) on `device`.
pub fn control_value(device: &str, key: &str) -> Result<i64, CameraError> {
    let path = resolve_device(device);
    let dev = Device::with_path(&path).map_err(|source| CameraError::Open { device: device.into(), source })?;
    let controls = list_controls(&dev).map_err(ioctl_err(device, "VIDIOC_QUERY_EXT_CTRL"))?;
    let c = controls.iter().find(|c| c.key == key).ok_or_else(|| CameraError::Control {
        device: device.into(),
        name: key.into(),
        reason: "no such control".into(),
    })?;
    get_control(&dev, c.id).map(i64::from).map_err(ioctl_err(device, "VIDIOC_G_CTRL"))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn control_names_match_v4l2_ctl() {
        assert_eq!(normalize_control_name("White Balance, Automatic"), "white_balance_automatic");
        assert_eq!(normalize_control_name("Exposure Time, Absolute"), "exposure_time_absolute");
        assert_eq!(normalize_control_name("Focus, Automatic Continuous"), "focus_automatic_continuous");
        assert_eq!(normalize_control_name("Gain"), "gain");
        assert_eq!(normalize_control_name("  Power Line Frequency  "), "power_line_frequency");
    }
}
