//! `FakeCamera`: an in-memory `FrameSource` for tests of later stages. It hands out raw
//! buffers (YUYV or MJPEG bytes, as a driver would) through the same `FrameDecoder` as the
//! live source, with the same skip-and-count rule for corrupt buffers.

use std::collections::VecDeque;
use std::time::Duration;

use super::decode::FrameDecoder;
use super::{CameraError, Frame, FrameSource, FrameStats, StreamFormat};

pub struct FakeCamera {
    decoder: FrameDecoder,
    buffers: VecDeque<Vec<u8>>,
    frame_interval: Duration,
    sequence: u32,
    frame: Frame,
    stats: FrameStats,
}

impl FakeCamera {
    /// Buffers are delivered in order, one per `latest()` call, 1/fps apart in time
    /// (sequence numbers count every buffer, corrupt ones included, like a driver's).
    pub fn new(format: StreamFormat, buffers: impl IntoIterator<Item = Vec<u8>>) -> FakeCamera {
        let fps = if format.fps > 0.0 { format.fps } else { 30.0 };
        FakeCamera {
            decoder: FrameDecoder::new(format),
            buffers: buffers.into_iter().collect(),
            frame_interval: Duration::from_secs_f64(1.0 / fps),
            sequence: 0,
            frame: Frame::empty(),
            stats: FrameStats::default(),
        }
    }
}

impl FrameSource for FakeCamera {
    fn latest(&mut self, timeout: Duration) -> Result<&Frame, CameraError> {
        loop {
            let Some(raw) = self.buffers.pop_front() else {
                return Err(CameraError::Timeout {
                    device: "fake".into(),
                    waited: timeout,
                    state: "no more fake buffers".into(),
                });
            };
            let seq = self.sequence;
            self.sequence += 1;
            self.stats.captured += 1;
            if let Err(e) = self.decoder.decode(&raw, &mut self.frame) {
                self.stats.corrupt += 1;
                log::warn!("fake camera: skipping buffer {seq}: {e}");
                continue;
            }
            self.stats.delivered += 1;
            self.frame.sequence = seq;
            self.frame.timestamp = self.frame_interval * seq;
            self.frame.index = self.stats.delivered;
            return Ok(&self.frame);
        }
    }

    fn stats(&self) -> FrameStats {
        self.stats
    }

    fn format(&self) -> StreamFormat {
        self.decoder.format().clone()
    }

    fn describe(&self) -> String {
        "fake:camera".into()
    }
}

#[cfg(test)]
mod tests {
    use super::super::decode::tests::{jpeg_of, pattern};
    use super::super::PixelFormat;
    use super::*;

    #[test]
    fn delivers_decoded_frames_and_skips_corrupt_ones() {
        let fmt = StreamFormat { pixel_format: PixelFormat::Mjpeg, width: 32, height: 24, stride: 0, fps: 10.0 };
        let good = jpeg_of(&pattern(32, 24), 90);
        let mut cam = FakeCamera::new(fmt, [good.clone(), b"garbage".to_vec(), good]);
        let f = cam.latest(Duration::ZERO).unwrap();
        assert_eq!((f.sequence, f.width, f.pixel_format), (0, 32, PixelFormat::Mjpeg));
        let f = cam.latest(Duration::ZERO).unwrap();
        assert_eq!((f.sequence, f.timestamp, f.index), (2, Duration::from_millis(200), 2));
        assert!(matches!(cam.latest(Duration::ZERO), Err(CameraError::Timeout { .. })));
        assert_eq!(cam.stats(), FrameStats { captured: 3, corrupt: 1, delivered: 2, ..Default::default() });
    }
}
