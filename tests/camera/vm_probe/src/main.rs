//! Drives graspd's camera code against real V4L2 drivers (vivid, v4l2loopback) inside the
//! QEMU guest of tests/camera/vm-capture-test.sh. Every check prints one line
//! `RESULT <name> PASS|FAIL <detail>` on stdout (the serial console), which the host script
//! parses; the exit status is 1 when the check failed.
//!
//! `gen` runs on the host (JPEG encoding is slow under TCG) to make the MJPEG fixtures.

use std::io::Write;
use std::path::Path;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;
use std::time::{Duration, Instant};

use graspd::camera::v4l2::{control_value, list_modes, set_control};
use graspd::camera::{doctor, record, CameraError, CameraSettings, ControlValue, FrameSource, PixelFormat, RecordedSource, V4l2Source};
use image::{Rgb, RgbImage};

type Check = Result<String, String>;

struct StderrLog;
impl log::Log for StderrLog {
    fn enabled(&self, m: &log::Metadata) -> bool {
        m.level() <= log::Level::Info
    }
    fn log(&self, r: &log::Record) {
        if self.enabled(r.metadata()) {
            eprintln!("LOG {} {}", r.level(), r.args());
        }
    }
    fn flush(&self) {}
}

fn main() {
    log::set_logger(&StderrLog).ok();
    log::set_max_level(log::LevelFilter::Info);
    let args: Vec<String> = std::env::args().skip(1).collect();
    let a = |i: usize| args.get(i).cloned().unwrap_or_default();
    let n = |i: usize| a(i).parse::<u32>().unwrap_or(0);
    let (name, result): (String, Check) = match a(0).as_str() {
        "gen" => ("gen".into(), gen(n(1), n(2), Path::new(&a(3)))),
        "yuyv" => (format!("yuyv_{}x{}", n(2), n(3)), yuyv(&a(1), n(2), n(3), n(4))),
        "refuse" => ("refuse".into(), refuse(&a(1))),
        "golden" => ("golden".into(), golden(&a(1), Path::new(&a(2)))),
        "record" => ("record_replay".into(), record_replay(&a(1), Path::new(&a(2)))),
        "controls" => ("controls".into(), controls(&a(1))),
        "doctor" => ("doctor".into(), doctor_check(&a(1))),
        "drops" => ("drops".into(), drops(&a(1))),
        "disconnect" => ("disconnect_reconnect".into(), disconnect(&a(1))),
        "mjpeg" => (format!("mjpeg_{}x{}{}", n(2), n(3), if a(6) == "corrupt" { "_corrupt" } else { "" }), mjpeg(&a(1), n(2), n(3), n(4), Path::new(&a(5)), a(6) == "corrupt")),
        other => (format!("usage_{other}"), Err("subcommands: gen yuyv refuse golden record controls doctor drops disconnect mjpeg".into())),
    };
    let ok = result.is_ok();
    match result {
        Ok(d) => println!("RESULT {name} PASS {d}"),
        Err(d) => println!("RESULT {name} FAIL {}", d.replace('\n', " | ")),
    }
    std::io::stdout().flush().ok();
    std::process::exit(if ok { 0 } else { 1 });
}

/// Smooth gradients plus 32-pixel blocks: JPEG keeps it close, and a swapped channel,
/// transposed axis or wrong stride shows up as a large error.
fn pattern(w: u32, h: u32) -> RgbImage {
    RgbImage::from_fn(w, h, |x, y| {
        let block = if ((x / 32) + (y / 32)) % 2 == 0 { 200 } else { 50 };
        Rgb([(x * 255 / w) as u8, (y * 255 / h) as u8, block])
    })
}

fn mean_abs_err(a: &RgbImage, b: &RgbImage) -> f64 {
    a.as_raw().iter().zip(b.as_raw()).map(|(p, q)| (*p as f64 - *q as f64).abs()).sum::<f64>() / a.as_raw().len().max(1) as f64
}

fn gen(w: u32, h: u32, out: &Path) -> Check {
    let mut bytes = Vec::new();
    image::codecs::jpeg::JpegEncoder::new_with_quality(&mut bytes, 90).encode_image(&pattern(w, h)).map_err(|e| e.to_string())?;
    std::fs::write(out, &bytes).map_err(|e| e.to_string())?;
    Ok(format!("{} bytes", bytes.len()))
}

fn base(dev: &str, fmt: PixelFormat, w: u32, h: u32, fps: u32) -> CameraSettings {
    CameraSettings {
        device: dev.into(),
        pixel_formats: vec![fmt],
        width: w,
        height: h,
        fps,
        buffer_count: 4,
        read_timeout_ms: 2000,
        reconnect_backoff_min_ms: 100,
        reconnect_backoff_max_ms: 1000,
        ..Default::default()
    }
}

/// Highest listed rate up to 30 fps for this size (vivid offers fewer rates at big sizes).
fn best_fps(dev: &str, fmt: PixelFormat, w: u32, h: u32) -> Result<u32, String> {
    let modes = list_modes(dev, fmt).map_err(|e| e.to_string())?;
    let rates = modes.iter().find(|m| m.0 == w && m.1 == h).map(|m| m.2.clone()).ok_or(format!("{w}x{h} not listed: {modes:?}"))?;
    rates
        .iter()
        .filter(|r| **r <= 30.0 && (**r - r.round()).abs() < 1e-6)
        .map(|r| *r as u32)
        .max()
        .ok_or(format!("no integer rate <= 30 in {rates:?}"))
}

fn distinct_colours(img: &RgbImage) -> usize {
    let mut seen = std::collections::HashSet::new();
    for p in img.pixels().step_by(97) {
        seen.insert(p.0);
    }
    seen.len()
}

fn yuyv(dev: &str, w: u32, h: u32, frames: u32) -> Check {
    let fps = best_fps(dev, PixelFormat::Yuyv, w, h)?;
    let mut src = V4l2Source::open(&base(dev, PixelFormat::Yuyv, w, h, fps)).map_err(|e| e.to_string())?;
    let f = src.format();
    if (f.pixel_format, f.width, f.height) != (PixelFormat::Yuyv, w, h) || f.stride < 2 * w || (f.fps - fps as f64).abs() > 0.01 {
        return Err(format!("negotiated {f:?}"));
    }
    let t0 = Instant::now();
    let mut last: Option<(u32, Duration)> = None;
    for _ in 0..frames.max(2) {
        let fr = src.latest(Duration::from_secs(10)).map_err(|e| e.to_string())?;
        if (fr.width, fr.height, fr.rgb.dimensions(), fr.pixel_format) != (w, h, (w, h), PixelFormat::Yuyv) {
            return Err(format!("frame {}x{} {:?}", fr.width, fr.height, fr.pixel_format));
        }
        if distinct_colours(&fr.rgb) < 4 {
            return Err("frame is nearly uniform; vivid colour bars expected".into());
        }
        if let Some((seq, ts)) = last {
            if fr.sequence <= seq || fr.timestamp <= ts {
                return Err(format!("sequence/timestamp not increasing: {seq}/{ts:?} then {}/{:?}", fr.sequence, fr.timestamp));
            }
        }
        last = Some((fr.sequence, fr.timestamp));
    }
    let secs = t0.elapsed().as_secs_f64();
    Ok(format!("stride={} fps_asked={fps} frames={} in {secs:.2}s stats={:?}", f.stride, frames.max(2), src.stats()))
}

fn expect_err(what: &str, r: Result<V4l2Source, CameraError>, ok: impl Fn(&CameraError) -> bool) -> Result<String, String> {
    match r {
        Ok(s) => Err(format!("{what}: accepted, format {:?}", s.format())),
        Err(e) if ok(&e) => Ok(format!("{what}: \"{e}\"")),
        Err(e) => Err(format!("{what}: wrong error \"{e}\"")),
    }
}

fn refuse(dev: &str) -> Check {
    let mut out = Vec::new();
    // vivid has no MJPEG at all
    out.push(expect_err("mjpeg-on-vivid", V4l2Source::open(&base(dev, PixelFormat::Mjpeg, 640, 480, 0)), |e| matches!(e, CameraError::FormatUnavailable { .. }))?);
    // the webcam input snaps 2592x1944 to another size: must be refused, not accepted silently
    out.push(expect_err("2592x1944-on-webcam-input", V4l2Source::open(&base(dev, PixelFormat::Yuyv, 2592, 1944, 0)), |e| {
        matches!(e, CameraError::FormatMismatch { .. }) && e.to_string().contains("2592x1944 YUYV")
    })?);
    // a frame rate the size does not offer
    let modes = list_modes(dev, PixelFormat::Yuyv).map_err(|e| e.to_string())?;
    let (w, h, rates) = modes.iter().find(|m| !m.2.iter().any(|r| (r - 60.0).abs() < 0.5)).cloned().ok_or("every size offers 60 fps")?;
    out.push(expect_err(&format!("{w}x{h}@60fps"), V4l2Source::open(&base(dev, PixelFormat::Yuyv, w, h, 60)), |e| {
        matches!(e, CameraError::FormatMismatch { .. }) && e.to_string().contains("60 fps")
    })?);
    let _ = rates;
    out.push(expect_err("missing-node", V4l2Source::open(&base("/dev/video77", PixelFormat::Yuyv, 640, 480, 0)), |e| matches!(e, CameraError::Open { .. }))?);
    Ok(out.join("; "))
}

/// vivid with OSD text off draws the same colour bars every frame: the RGB output of
/// graspd's YUYV path must be identical frame to frame; the host compares its hash with the
/// committed golden value.
fn golden(dev: &str, out: &Path) -> Check {
    set_control(dev, "osd_text_mode", 2).map_err(|e| e.to_string())?;
    let fps = best_fps(dev, PixelFormat::Yuyv, 640, 480)?;
    let mut src = V4l2Source::open(&base(dev, PixelFormat::Yuyv, 640, 480, fps)).map_err(|e| e.to_string())?;
    let first = src.latest(Duration::from_secs(10)).map_err(|e| e.to_string())?.rgb.clone();
    for i in 1..4 {
        let f = src.latest(Duration::from_secs(10)).map_err(|e| e.to_string())?;
        if f.rgb != first {
            return Err(format!("frame {i} (seq {}) differs from the first: vivid output is not deterministic", f.sequence));
        }
    }
    std::fs::write(out, first.as_raw()).map_err(|e| e.to_string())?;
    Ok(format!("4 identical frames, {} distinct colours", distinct_colours(&first)))
}

/// graspd record → RecordedSource replay with the same deterministic frames.
fn record_replay(dev: &str, dir: &Path) -> Check {
    let fps = best_fps(dev, PixelFormat::Yuyv, 640, 480)?;
    let mut src = V4l2Source::open(&base(dev, PixelFormat::Yuyv, 640, 480, fps)).map_err(|e| e.to_string())?;
    let rec = record(&mut src, 3, dir).map_err(|e| e.to_string())?;
    let live = src.latest(Duration::from_secs(10)).map_err(|e| e.to_string())?.clone();
    drop(src);
    let mut rep = RecordedSource::open(dir, false).map_err(|e| e.to_string())?;
    if rep.format().pixel_format != PixelFormat::Yuyv || rep.format().width != 640 {
        return Err(format!("replayed format {:?}", rep.format()));
    }
    for (i, r) in rec.frames.iter().enumerate() {
        let f = rep.latest(Duration::ZERO).map_err(|e| e.to_string())?;
        if f.rgb != live.rgb {
            return Err(format!("replayed frame {i} differs from the live frame"));
        }
        if f.sequence != r.sequence || f.timestamp.as_micros() as u64 != r.timestamp_us {
            return Err(format!("frame {i}: seq/ts {}/{:?} vs recorded {}/{}", f.sequence, f.timestamp, r.sequence, r.timestamp_us));
        }
    }
    let seqs: Vec<u32> = rec.frames.iter().map(|f| f.sequence).collect();
    if !seqs.windows(2).all(|w| w[1] > w[0]) {
        return Err(format!("recorded sequences not increasing: {seqs:?}"));
    }
    Ok(format!("3 frames, sequences {seqs:?}"))
}

fn controls(dev: &str) -> Check {
    let mut s = base(dev, PixelFormat::Yuyv, 640, 480, 0);
    s.controls.insert("brightness".into(), ControlValue::Int(200));
    s.controls.insert("contrast".into(), ControlValue::Int(100));
    s.controls.insert("saturation".into(), ControlValue::Int(1000)); // out of range
    s.controls.insert("focus_automatic_continuous".into(), ControlValue::Bool(true)); // vivid has none
    let src = V4l2Source::open(&s).map_err(|e| e.to_string())?;
    let r = src.control_report().clone();
    drop(src);
    let applied: Vec<&str> = r.applied.iter().map(|a| a.0.as_str()).collect();
    if applied != ["brightness", "contrast"] || r.unknown != ["focus_automatic_continuous"] || r.failed.len() != 1 || r.failed[0].0 != "saturation" {
        return Err(format!("report {r:?}"));
    }
    let b = control_value(dev, "brightness").map_err(|e| e.to_string())?;
    if b != 200 {
        return Err(format!("brightness reads back {b}"));
    }
    set_control(dev, "brightness", 128).map_err(|e| e.to_string())?;
    if set_control(dev, "no_such_thing", 1).is_ok() {
        return Err("setting an unknown control succeeded".into());
    }
    Ok(format!("applied {applied:?}, unknown {:?}, failed {:?}", r.unknown, r.failed))
}

fn doctor_check(dev: &str) -> Check {
    let text = doctor(dev).map_err(|e| e.to_string())?;
    for needle in ["driver vivid", "YUYV", "640x480", "1920x1080", "brightness", "disconnect", "osd_text_mode"] {
        if !text.contains(needle) {
            return Err(format!("doctor output lacks {needle:?}:\n{text}"));
        }
    }
    eprintln!("{}", text.lines().take(12).collect::<Vec<_>>().join("\n"));
    Ok(format!("{} lines", text.lines().count()))
}

fn drops(dev: &str) -> Check {
    let fps = best_fps(dev, PixelFormat::Yuyv, 640, 480)?;
    let mut src = V4l2Source::open(&base(dev, PixelFormat::Yuyv, 640, 480, fps)).map_err(|e| e.to_string())?;
    // 1. A consumer that is away for a while: only the newest frame is kept, the rest are
    //    counted as dropped (or corrupt). The counters are read BEFORE the first frame is
    //    taken: all they hold then is older than s1, while by the time latest() has returned
    //    s1 the emulated VM may already have dropped s1 + 1 (seen in CI: seq 0 -> 39 with
    //    the count read after s1 one short).
    let lost = |s: &V4l2Source| {
        let st = s.stats();
        st.dropped + st.corrupt
    };
    let d1 = lost(&src);
    let s1 = src.latest(Duration::from_secs(10)).map_err(|e| e.to_string())?.sequence;
    std::thread::sleep(Duration::from_millis(1500));
    let s2 = src.latest(Duration::from_secs(10)).map_err(|e| e.to_string())?.sequence;
    let d2 = lost(&src);
    let missed = s2.saturating_sub(s1 + 1) as u64;
    if missed == 0 || d2 - d1 < missed {
        return Err(format!("idle consumer: seq {s1} -> {s2} but dropped + corrupt only rose {d1} -> {d2}"));
    }
    // 2. Driver-side drops (vivid skips buffers): the sequence gaps are counted.
    set_control(dev, "percentage_of_dropped_buffers", 50).map_err(|e| e.to_string())?;
    let _ = src.latest(Duration::from_secs(10)).map_err(|e| e.to_string())?;
    let d3 = src.stats().dropped;
    let mut seqs = Vec::new();
    for _ in 0..12 {
        seqs.push(src.latest(Duration::from_secs(10)).map_err(|e| e.to_string())?.sequence);
    }
    let d4 = src.stats().dropped;
    set_control(dev, "percentage_of_dropped_buffers", 0).map_err(|e| e.to_string())?;
    let gaps: u64 = seqs.windows(2).map(|w| (w[1] - w[0] - 1) as u64).sum();
    if gaps == 0 || d4 - d3 < gaps {
        return Err(format!("50% driver drops: sequences {seqs:?} (gaps {gaps}) but dropped rose {d3} -> {d4}"));
    }
    Ok(format!("idle: {missed} missed, counted {}; driver drops: gaps {gaps}, counted {}; stats {:?}", d2 - d1, d4 - d3, src.stats()))
}

/// vivid's `disconnect` button unregisters the node (streaming ioctls fail with ENODEV) and
/// re-registers it when the last file handle closes, like a replugged USB camera. Holding a
/// second handle keeps the camera "unplugged" so the reconnect back-off can be observed.
fn disconnect(dev: &str) -> Check {
    let fps = best_fps(dev, PixelFormat::Yuyv, 640, 480)?;
    let mut src = V4l2Source::open(&base(dev, PixelFormat::Yuyv, 640, 480, fps)).map_err(|e| e.to_string())?;
    for _ in 0..3 {
        src.latest(Duration::from_secs(10)).map_err(|e| e.to_string())?;
    }
    let seq_before = src.latest(Duration::from_secs(10)).map_err(|e| e.to_string())?.sequence;
    let holder = v4l::Device::with_path(dev).map_err(|e| format!("second handle: {e}"))?;
    set_control(dev, "disconnect", 1).map_err(|e| e.to_string())?;
    // The capture thread sees ENODEV, cannot reopen while unplugged, and says so.
    let t0 = Instant::now();
    let state = loop {
        match src.latest(Duration::from_millis(500)) {
            Ok(_) => {} // buffers that were already done before the unplug
            Err(CameraError::Timeout { state, .. }) if state.starts_with("reconnecting") => break state,
            Err(CameraError::Timeout { .. }) => {}
            Err(e) => return Err(format!("after disconnect: {e}")),
        }
        if t0.elapsed() > Duration::from_secs(15) {
            return Err("capture thread never reported a failed reconnect".into());
        }
    };
    // Let a couple of back-off rounds pass while unplugged: no frames, no crash.
    std::thread::sleep(Duration::from_millis(1500));
    if src.stats().reconnects != 0 {
        return Err(format!("reconnected while the device was unplugged: {:?}", src.stats()));
    }
    drop(holder); // last handle closed: vivid re-registers /dev/video0 ("replug")
    let t1 = Instant::now();
    let f = src.latest(Duration::from_secs(20)).map_err(|e| format!("no frame after replug: {e}"))?;
    let (w, h, seq_after) = (f.width, f.height, f.sequence);
    let stats = src.stats();
    if stats.reconnects != 1 || (w, h) != (640, 480) || seq_after >= seq_before {
        return Err(format!("after replug: {w}x{h} seq {seq_after} (before {seq_before}), stats {stats:?}"));
    }
    Ok(format!("unplugged state \"{state}\"; frame again {:.2}s after replug, seq {seq_before} -> {seq_after} (new session); stats {stats:?}", t1.elapsed().as_secs_f64()))
}

/// Feed JPEGs into a v4l2loopback output node from a thread, capture them through graspd.
/// With `inject_corrupt`, every other frame written is a JPEG cut off in its scan data: those
/// must be counted as corrupt and never delivered.
fn mjpeg(dev: &str, w: u32, h: u32, frames: u32, jpg: &Path, inject_corrupt: bool) -> Check {
    use v4l::video::Output;
    let jpeg = std::fs::read(jpg).map_err(|e| format!("{}: {e}", jpg.display()))?;
    let out = v4l::Device::with_path(dev).map_err(|e| format!("open output {dev}: {e}"))?;
    let got = Output::set_format(&out, &v4l::Format::new(w, h, v4l::FourCC::new(b"MJPG"))).map_err(|e| format!("producer S_FMT: {e}"))?;
    if (got.width, got.height, &got.fourcc.repr) != (w, h, b"MJPG") {
        return Err(format!("producer format {got}"));
    }
    let stop = Arc::new(AtomicBool::new(false));
    let stop2 = stop.clone();
    let writer = std::thread::spawn(move || {
        let mut out = out;
        let mut n = 0u32;
        while !stop2.load(Ordering::SeqCst) {
            let frame = if inject_corrupt && n % 2 == 1 { &jpeg[..jpeg.len() / 2] } else { &jpeg[..] };
            match out.write(frame) {
                Ok(k) if k == frame.len() => n += 1,
                Ok(k) => return Err(format!("short write {k}/{}", frame.len())),
                Err(e) => return Err(format!("write: {e}")),
            }
            std::thread::sleep(Duration::from_millis(66));
        }
        Ok(n)
    });
    // With exclusive_caps=1 the node turns into a capture device once the producer runs.
    let t0 = Instant::now();
    let mut src = loop {
        match V4l2Source::open(&base(dev, PixelFormat::Mjpeg, w, h, 0)) {
            Ok(s) => break s,
            Err(e) if t0.elapsed() > Duration::from_secs(20) => return Err(format!("capture side never came up: {e}")),
            Err(_) => std::thread::sleep(Duration::from_millis(100)),
        }
    };
    let reference = pattern(w, h);
    let mut errs = Vec::new();
    for _ in 0..frames.max(1) {
        let f = src.latest(Duration::from_secs(60)).map_err(|e| e.to_string())?;
        if (f.width, f.height, f.pixel_format) != (w, h, PixelFormat::Mjpeg) {
            return Err(format!("frame {}x{} {:?}", f.width, f.height, f.pixel_format));
        }
        let e = mean_abs_err(&f.rgb, &reference);
        if e > 6.0 {
            return Err(format!("decoded frame differs from the fed picture: mean abs error {e:.2}"));
        }
        errs.push(format!("{e:.2}"));
    }
    let stats = src.stats();
    if !inject_corrupt && stats.corrupt != 0 {
        return Err(format!("padded loopback buffers counted as corrupt: {stats:?}"));
    }
    if inject_corrupt && (stats.corrupt == 0 || stats.corrupt > stats.captured / 2 + 1) {
        return Err(format!("half the frames written were truncated, but corrupt = {} of {} captured", stats.corrupt, stats.captured));
    }
    // Producer gone: a dead camera must give a timeout, not block.
    stop.store(true, Ordering::SeqCst);
    let written = writer.join().map_err(|_| "writer panicked".to_string())??;
    let mut timed_out = false;
    for _ in 0..4 {
        match src.latest(Duration::from_millis(1500)) {
            Err(CameraError::Timeout { .. }) => {
                timed_out = true;
                break;
            }
            Err(e) => return Err(format!("after producer stopped: {e}")),
            Ok(_) => {}
        }
    }
    if !timed_out {
        return Err("frames kept coming after the producer stopped".into());
    }
    Ok(format!("{} frames, mean abs err {errs:?}, producer wrote {written}, stats {stats:?}", frames.max(1)))
}
