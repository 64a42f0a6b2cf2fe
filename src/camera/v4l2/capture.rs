//! The capture thread: stream buffers into the shared slot (trimming MJPEG padding,
//! counting drops, corrupt buffers and timeouts), and on a lost device release the stream
//! and reopen with exponential back-off, accepting only the same format again.

use std::io;
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::{Arc, Condvar, Mutex, MutexGuard};
use std::time::{Duration, Instant};

use v4l::buffer::Flags as BufFlags;
use v4l::io::mmap::Stream as MmapStream;
use v4l::io::traits::CaptureStream;

use super::negotiate::{open_and_negotiate, Opened};
use crate::camera::decode::jpeg_payload;
use crate::camera::{CameraError, CameraSettings, PixelFormat, StreamFormat};

const ENODEV: i32 = 19;

/// The newest raw buffer and its metadata.
#[derive(Default)]
pub(super) struct RawFrame {
    pub(super) data: Vec<u8>,
    pub(super) timestamp: Duration,
    pub(super) sequence: u32,
}

#[derive(Default)]
pub(super) struct Slot {
    pub(super) raw: RawFrame,
    pub(super) fresh: bool,
    /// Why frames are not coming right now (reconnecting, ...), for timeout errors.
    pub(super) state: String,
    /// Set when the thread has ended for good.
    pub(super) stopped: Option<String>,
}

#[derive(Default)]
pub(super) struct Shared {
    pub(super) slot: Mutex<Slot>,
    pub(super) cond: Condvar,
    pub(super) stop: AtomicBool,
    pub(super) captured: AtomicU64,
    pub(super) dropped: AtomicU64,
    pub(super) corrupt: AtomicU64,
    pub(super) timeouts: AtomicU64,
    pub(super) reconnects: AtomicU64,
}

impl Shared {
    pub(super) fn lock(&self) -> MutexGuard<'_, Slot> {
        // A panicking holder leaves the slot's plain data usable.
        self.slot.lock().unwrap_or_else(|p| p.into_inner())
    }
    fn set_state(&self, s: String) {
        self.lock().state = s;
    }
}

/// Why a streaming session ended.
enum StreamEnd {
    Stop,
    Lost(String),
}

pub(super) fn capture_thread(settings: CameraSettings, first: Opened, shared: Arc<Shared>) {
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
