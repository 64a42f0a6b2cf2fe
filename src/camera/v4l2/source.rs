//! [`V4l2Source`]: opens and negotiates up front, runs the capture thread, and hands out
//! the newest frame, decoded on the caller's side, with the capture counters.

use std::sync::atomic::Ordering;
use std::sync::Arc;
use std::thread::JoinHandle;
use std::time::{Duration, Instant};

use super::capture::{capture_thread, RawFrame, Shared};
use super::controls::ControlReport;
use super::negotiate::open_and_negotiate;
use crate::camera::decode::FrameDecoder;
use crate::camera::{CameraError, CameraSettings, Frame, FrameSource, FrameStats, StreamFormat};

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
