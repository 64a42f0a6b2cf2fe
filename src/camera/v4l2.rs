//! Live capture from a V4L2 device with mmap streaming.
//!
//! A capture thread owns the device: it dequeues buffers, trims MJPEG padding, copies the
//! newest raw buffer into a shared slot and requeues at once, so the driver never runs out
//! of buffers because the daemon is busy. `latest()` swaps that raw buffer out and decodes
//! it; frames that were overwritten before anyone asked are counted as dropped, as are
//! gaps in the driver's sequence numbers. When the device goes away (ENODEV: unplugged,
//! or vivid's `disconnect` control) the thread reopens it with exponential back-off and
//! renegotiates the same format.

use std::io;
use std::os::raw::c_void;
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::{Arc, Condvar, Mutex, MutexGuard};
use std::thread::JoinHandle;
use std::time::{Duration, Instant};

use v4l::buffer::{Flags as BufFlags, Type as BufType};
use v4l::io::mmap::Stream as MmapStream;
use v4l::io::traits::CaptureStream;
use v4l::video::capture::Parameters;
use v4l::video::Capture;
use v4l::{Device, Format, FourCC};

use super::decode::{jpeg_payload, FrameDecoder};
use super::{CameraError, CameraSettings, Frame, FrameSource, FrameStats, PixelFormat, StreamFormat};

const ENODEV: i32 = 19;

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

const CTRL_TYPE_INTEGER: u32 = 1;
const CTRL_TYPE_BOOLEAN: u32 = 2;
const CTRL_TYPE_MENU: u32 = 3;
const CTRL_TYPE_BUTTON: u32 = 4;
const CTRL_TYPE_INTEGER64: u32 = 5;
const CTRL_TYPE_CTRL_CLASS: u32 = 6;
const CTRL_TYPE_INTEGER_MENU: u32 = 9;
const CTRL_FLAG_DISABLED: u32 = 0x1;
const CTRL_FLAG_READ_ONLY: u32 = 0x4;
const CTRL_FLAG_INACTIVE: u32 = 0x10;

fn kind_name(kind: u32) -> &'static str {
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

fn get_control(dev: &Device, id: u32) -> io::Result<i32> {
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

/// An opened, negotiated device ready to stream.
struct Opened {
    dev: Device,
    stream: MmapStream<'static>,
    format: StreamFormat,
    controls: ControlReport,
}

/// Open `settings.device`, negotiate format/size/rate, apply controls and map the buffers.
fn open_and_negotiate(settings: &CameraSettings) -> Result<Opened, CameraError> {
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

/// The newest raw buffer and its metadata.
#[derive(Default)]
struct RawFrame {
    data: Vec<u8>,
    timestamp: Duration,
    sequence: u32,
}

#[derive(Default)]
struct Slot {
    raw: RawFrame,
    fresh: bool,
    /// Why frames are not coming right now (reconnecting, ...), for timeout errors.
    state: String,
    /// Set when the thread has ended for good.
    stopped: Option<String>,
}

#[derive(Default)]
struct Shared {
    slot: Mutex<Slot>,
    cond: Condvar,
    stop: AtomicBool,
    captured: AtomicU64,
    dropped: AtomicU64,
    corrupt: AtomicU64,
    timeouts: AtomicU64,
    reconnects: AtomicU64,
}

impl Shared {
    fn lock(&self) -> MutexGuard<'_, Slot> {
        // A panicking holder leaves the slot's plain data usable.
        self.slot.lock().unwrap_or_else(|p| p.into_inner())
    }
    fn set_state(&self, s: String) {
        self.lock().state = s;
    }
}

/// A live V4L2 camera.
pub struct V4l2Source {
    device: String,
    shared: Arc<Shared>,
    thread: Option<JoinHandle<()>>,
    decoder: FrameDecoder,
    controls: ControlReport,
    raw: RawFrame,
    frame: Frame,
    delivered: u64,
}

impl V4l2Source {
    /// Open and negotiate now (errors such as a refused format come back here), then
    /// stream on a background thread.
    pub fn open(settings: &CameraSettings) -> Result<V4l2Source, CameraError> {
        let problems = settings.validate();
        if !problems.is_empty() {
            return Err(CameraError::Settings(problems));
        }
        let opened = open_and_negotiate(settings)?;
        let shared = Arc::new(Shared::default());
        let format = opened.format.clone();
        let controls = opened.controls.clone();
        let thread_shared = shared.clone();
        let thread_settings = settings.clone();
        let thread = std::thread::Builder::new()
            .name("camera-capture".into())
            .spawn(move || capture_thread(thread_settings, opened, thread_shared))
            .map_err(|source| CameraError::Io { path: "camera-capture thread".into(), source })?;
        Ok(V4l2Source {
            device: settings.device.clone(),
            shared,
            thread: Some(thread),
            decoder: FrameDecoder::new(format),
            controls,
            raw: RawFrame::default(),
            frame: Frame::empty(),
            delivered: 0,
        })
    }

    /// Controls applied at open, and the ones that were unknown or refused.
    pub fn control_report(&self) -> &ControlReport {
        &self.controls
    }
}

impl Drop for V4l2Source {
    fn drop(&mut self) {
        self.shared.stop.store(true, Ordering::SeqCst);
        self.shared.cond.notify_all();
        if let Some(t) = self.thread.take() {
            let _ = t.join();
        }
    }
}

impl FrameSource for V4l2Source {
    fn latest(&mut self, timeout: Duration) -> Result<&Frame, CameraError> {
        let deadline = Instant::now() + timeout;
        loop {
            {
                let mut slot = self.shared.lock();
                while !slot.fresh {
                    if let Some(reason) = &slot.stopped {
                        return Err(CameraError::Stopped { device: self.device.clone(), reason: reason.clone() });
                    }
                    let now = Instant::now();
                    if now >= deadline {
                        return Err(CameraError::Timeout {
                            device: self.device.clone(),
                            waited: timeout,
                            state: slot.state.clone(),
                        });
                    }
                    slot = self.shared.cond.wait_timeout(slot, deadline - now).unwrap_or_else(|p| p.into_inner()).0;
                }
                // Swap, not copy: the thread gets our old buffer back to fill next.
                std::mem::swap(&mut slot.raw, &mut self.raw);
                slot.fresh = false;
            }
            match self.decoder.decode(&self.raw.data, &mut self.frame) {
                Ok(()) => break,
                Err(e) => {
                    self.shared.corrupt.fetch_add(1, Ordering::Relaxed);
                    log::warn!("{}: skipping frame seq {}: {e}", self.device, self.raw.sequence);
                }
            }
        }
        self.delivered += 1;
        self.frame.timestamp = self.raw.timestamp;
        self.frame.sequence = self.raw.sequence;
        self.frame.index = self.delivered;
        Ok(&self.frame)
    }

    fn stats(&self) -> FrameStats {
        let s = &self.shared;
        FrameStats {
            captured: s.captured.load(Ordering::Relaxed),
            dropped: s.dropped.load(Ordering::Relaxed),
            corrupt: s.corrupt.load(Ordering::Relaxed),
            delivered: self.delivered,
            timeouts: s.timeouts.load(Ordering::Relaxed),
            reconnects: s.reconnects.load(Ordering::Relaxed),
        }
    }

    fn format(&self) -> StreamFormat {
        self.decoder.format().clone()
    }

    fn describe(&self) -> String {
        format!("v4l2:{}", self.device)
    }
}

/// Why a streaming session ended.
enum StreamEnd {
    Stop,
    Lost(String),
}

fn capture_thread(settings: CameraSettings, first: Opened, shared: Arc<Shared>) {
    let device = settings.device.clone();
    let format = first.format.clone();
    let mut opened = Some(first);
    let mut backoff = Duration::from_millis(settings.reconnect_backoff_min_ms);
    let max_backoff = Duration::from_millis(settings.reconnect_backoff_max_ms);
    let mut spare = RawFrame::default();
    loop {
        if shared.stop.load(Ordering::SeqCst) {
            break;
        }
        let o = match opened.take() {
            Some(o) => o,
            None => match open_and_negotiate(&settings) {
                Ok(o)
                    if o.format.pixel_format == format.pixel_format
                        && o.format.width == format.width
                        && o.format.height == format.height =>
                {
                    shared.reconnects.fetch_add(1, Ordering::Relaxed);
                    log::info!("{device}: reconnected");
                    backoff = Duration::from_millis(settings.reconnect_backoff_min_ms);
                    o
                }
                Ok(o) => {
                    let why = format!("reopened with {:?}, expected {:?}", o.format, format);
                    log::error!("{device}: {why}");
                    wait_backoff(&shared, &mut backoff, max_backoff, why);
                    continue;
                }
                Err(e) => {
                    log::warn!("{device}: reconnect failed: {e}; next try in {backoff:?}");
                    wait_backoff(&shared, &mut backoff, max_backoff, format!("reconnecting: {e}"));
                    continue;
                }
            },
        };
        shared.set_state("streaming".into());
        let Opened { dev, stream, .. } = o;
        let (end, stream) = stream_loop(&device, stream, &format, &shared, &mut spare);
        release_stream(&device, stream);
        drop(dev);
        match end {
            StreamEnd::Stop => break,
            StreamEnd::Lost(why) => {
                log::warn!("{device}: {why}; reconnecting");
                shared.set_state(format!("device lost ({why}), reconnecting"));
                wait_backoff(&shared, &mut backoff, max_backoff, format!("device lost ({why}), reconnecting"));
            }
        }
    }
    let mut slot = shared.lock();
    slot.stopped = Some("source closed".into());
    drop(slot);
    shared.cond.notify_all();
}

/// Stop and unmap. The v4l crate's Drop impls panic when STREAMOFF or REQBUFS(0) fail with
/// anything but ENODEV (and a second panic while unwinding would abort), so stop first and
/// leak the mappings of a stream that cannot be stopped rather than crash the daemon.
fn release_stream(device: &str, mut stream: MmapStream<'static>) {
    use v4l::io::traits::Stream as _;
    match stream.stop() {
        Err(e) if e.raw_os_error() != Some(ENODEV) => {
            log::error!("{device}: STREAMOFF failed ({e}); leaking its buffers");
            std::mem::forget(stream);
        }
        _ => {
            if std::panic::catch_unwind(std::panic::AssertUnwindSafe(move || drop(stream))).is_err() {
                log::error!("{device}: releasing the capture buffers failed");
            }
        }
    }
}

/// Sleep for the back-off (waking early on stop), then double it up to the maximum.
fn wait_backoff(shared: &Shared, backoff: &mut Duration, max: Duration, state: String) {
    let mut slot = shared.lock();
    slot.state = state;
    let deadline = Instant::now() + *backoff;
    while !shared.stop.load(Ordering::SeqCst) {
        let now = Instant::now();
        if now >= deadline {
            break;
        }
        slot = shared.cond.wait_timeout(slot, deadline - now).unwrap_or_else(|p| p.into_inner()).0;
    }
    *backoff = (*backoff * 2).min(max);
}

/// Consecutive read timeouts after which the device is closed and reopened: a UVC camera
/// that stalls usually recovers with a fresh STREAMON.
const TIMEOUTS_BEFORE_REOPEN: u32 = 5;

fn stream_loop(
    device: &str,
    mut stream: MmapStream<'static>,
    format: &StreamFormat,
    shared: &Shared,
    spare: &mut RawFrame,
) -> (StreamEnd, MmapStream<'static>) {
    let mut last_seq: Option<u32> = None;
    let mut timeouts_in_row = 0;
    let yuyv_min = if format.pixel_format == PixelFormat::Yuyv {
        (format.stride * (format.height - 1) + format.width * 2) as usize
    } else {
        0
    };
    loop {
        if shared.stop.load(Ordering::SeqCst) {
            return (StreamEnd::Stop, stream);
        }
        let (buf, meta) = match CaptureStream::next(&mut stream) {
            Ok(x) => x,
            Err(e) if e.kind() == io::ErrorKind::TimedOut => {
                shared.timeouts.fetch_add(1, Ordering::Relaxed);
                timeouts_in_row += 1;
                shared.set_state(format!("no buffer for {timeouts_in_row} read timeouts in a row"));
                if timeouts_in_row >= TIMEOUTS_BEFORE_REOPEN {
                    return (StreamEnd::Lost(format!("{timeouts_in_row} read timeouts in a row")), stream);
                }
                continue;
            }
            Err(e) if e.raw_os_error() == Some(ENODEV) => {
                return (StreamEnd::Lost("device disconnected (ENODEV)".into()), stream)
            }
            Err(e) => return (StreamEnd::Lost(format!("capture failed: {e}")), stream),
        };
        if timeouts_in_row > 0 {
            timeouts_in_row = 0;
            shared.set_state("streaming".into());
        }
        shared.captured.fetch_add(1, Ordering::Relaxed);
        // Sequence gaps are frames the driver dropped for lack of a queued buffer. A
        // sequence going backwards means the stream restarted (or wrapped): no gap.
        if let Some(prev) = last_seq {
            if meta.sequence > prev {
                shared.dropped.fetch_add(u64::from(meta.sequence - prev - 1), Ordering::Relaxed);
            }
        }
        last_seq = Some(meta.sequence);
        let used = (meta.bytesused as usize).min(buf.len());
        let data = &buf[..used];
        let payload = if meta.flags.contains(BufFlags::ERROR) {
            Err(CameraError::Corrupt("driver flagged the buffer V4L2_BUF_FLAG_ERROR".into()))
        } else {
            match format.pixel_format {
                PixelFormat::Mjpeg => jpeg_payload(data),
                _ if used < yuyv_min => Err(CameraError::Corrupt(format!(
                    "{used} bytes, a {}x{} frame needs {yuyv_min}",
                    format.width, format.height
                ))),
                _ => Ok(data),
            }
        };
        let payload = match payload {
            Ok(p) => p,
            Err(e) => {
                shared.corrupt.fetch_add(1, Ordering::Relaxed);
                log::warn!("{device}: skipping buffer seq {}: {e}", meta.sequence);
                continue;
            }
        };
        spare.data.clear();
        spare.data.extend_from_slice(payload); // keeps its capacity: no allocation once warm
        spare.timestamp =
            Duration::new(meta.timestamp.sec.max(0) as u64, (meta.timestamp.usec.clamp(0, 999_999) as u32) * 1000);
        spare.sequence = meta.sequence;
        {
            let mut slot = shared.lock();
            if slot.fresh {
                shared.dropped.fetch_add(1, Ordering::Relaxed); // nobody took the previous one
            }
            std::mem::swap(&mut slot.raw, spare);
            slot.fresh = true;
        }
        shared.cond.notify_all();
    }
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

    #[test]
    fn a_non_v4l2_file_is_refused_not_a_panic() {
        let s = CameraSettings { device: "/dev/null".into(), ..Default::default() };
        let e = V4l2Source::open(&s).err().expect("must fail");
        assert!(matches!(e, CameraError::Ioctl { what: "VIDIOC_QUERYCAP", .. }), "{e}");
    }
}
