//! Recorded frames for dry-run: `record()` saves what a live source delivers, and
//! `RecordedSource` replays it (or any folder of PNG/JPEG images) through the same
//! `FrameSource` interface and the same JPEG decoder.

use std::fs;
use std::io::{BufReader, Read};
use std::path::{Path, PathBuf};
use std::time::Duration;

use image::ImageDecoder;
use serde::{Deserialize, Serialize};

use super::decode::jpeg_to_rgb;
use super::{CameraError, Frame, FrameSource, FrameStats, PixelFormat, StreamFormat};

/// The index file `record()` writes next to the frames.
pub const RECORDING_FILE: &str = "recording.json";
const RECORDING_VERSION: u32 = 1;
/// Spacing given to plain image folders, which carry no timestamps.
const FOLDER_FRAME_INTERVAL: Duration = Duration::from_micros(33_333);
/// How long `record()` waits for each frame.
const RECORD_FRAME_TIMEOUT: Duration = Duration::from_secs(5);

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RecordedFrame {
    /// File name inside the recording folder.
    pub file: String,
    /// Capture timestamp in microseconds (the kernel's clock for V4L2 sources).
    pub timestamp_us: u64,
    pub sequence: u32,
}

/// Contents of `recording.json`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Recording {
    pub version: u32,
    /// Where the frames came from (`v4l2:/dev/video0`).
    pub source: String,
    /// Format negotiated with the camera at recording time.
    pub format: StreamFormat,
    pub frames: Vec<RecordedFrame>,
    /// Counters of the source when recording ended.
    #[serde(default)]
    pub dropped: u64,
    #[serde(default)]
    pub corrupt: u64,
}

/// Capture `frames` frames from `source` into `out_dir` as PNG plus `recording.json`.
/// Refuses to overwrite an existing recording.
pub fn record(source: &mut dyn FrameSource, frames: usize, out_dir: &Path) -> Result<Recording, CameraError> {
    let io_err = |path: &Path| {
        let path = path.to_path_buf();
        move |source| CameraError::Io { path, source }
    };
    if frames == 0 {
        return Err(CameraError::Recording { path: out_dir.into(), reason: "asked to record 0 frames".into() });
    }
    let index_path = out_dir.join(RECORDING_FILE);
    if index_path.exists() {
        return Err(CameraError::Recording {
            path: index_path,
            reason: "already exists; choose an empty folder".into(),
        });
    }
    fs::create_dir_all(out_dir).map_err(io_err(out_dir))?;
    let mut rec = Recording {
        version: RECORDING_VERSION,
        source: source.describe(),
        format: source.format(),
        frames: Vec::with_capacity(frames),
        dropped: 0,
        corrupt: 0,
    };
    for i in 0..frames {
        let f = source.latest(RECORD_FRAME_TIMEOUT)?;
        let file = format!("frame_{i:06}.png");
        let path = out_dir.join(&file);
        f.rgb
            .save_with_format(&path, image::ImageFormat::Png)
            .map_err(|source| CameraError::Image { path: path.clone(), source })?;
        rec.frames.push(RecordedFrame { file, timestamp_us: f.timestamp.as_micros() as u64, sequence: f.sequence });
    }
    let st = source.stats();
    rec.dropped = st.dropped;
    rec.corrupt = st.corrupt;
    let json = serde_json::to_string_pretty(&rec)
        .map_err(|e| CameraError::Recording { path: index_path.clone(), reason: e.to_string() })?;
    // write-then-rename: a half-written index never looks like a recording
    let tmp = out_dir.join(".recording.json.tmp");
    fs::write(&tmp, json).map_err(io_err(&tmp))?;
    fs::rename(&tmp, &index_path).map_err(io_err(&index_path))?;
    log::info!("recorded {frames} frames from {} into {}", rec.source, out_dir.display());
    Ok(rec)
}

/// Replays a recording in order, optionally looping. Never blocks: each `latest()` returns
/// the next frame. When looping, timestamps keep increasing (each pass is shifted by the
/// recording's length plus one frame interval) so consumers see a monotonic clock.
pub struct RecordedSource {
    dir: PathBuf,
    rec: Recording,
    looping: bool,
    /// Frames listed by `recording.json` (not a plain image folder).
    from_index: bool,
    next: usize,
    pass: u64,
    pass_len: Duration,
    frame: Frame,
    bytes: Vec<u8>,
    stats: FrameStats,
}

impl RecordedSource {
    /// Open `dir`: its `recording.json` if there is one, else every `.png`, `.jpg` and
    /// `.jpeg` file in name order.
    pub fn open(dir: &Path, looping: bool) -> Result<RecordedSource, CameraError> {
        let index = dir.join(RECORDING_FILE);
        let from_index = index.exists();
        let rec = if from_index {
            let text = fs::read_to_string(&index).map_err(|source| CameraError::Io { path: index.clone(), source })?;
            let rec: Recording = serde_json::from_str(&text)
                .map_err(|e| CameraError::Recording { path: index.clone(), reason: e.to_string() })?;
            if rec.version != RECORDING_VERSION {
                return Err(CameraError::Recording {
                    path: index,
                    reason: format!("version {} (this graspd reads {RECORDING_VERSION})", rec.version),
                });
            }
            for f in &rec.frames {
                if f.file.contains('/') || f.file.contains("..") {
                    return Err(CameraError::Recording {
                        path: index,
                        reason: format!("frame file {:?} is not a plain name in the folder", f.file),
                    });
                }
            }
            rec
        } else {
            folder_recording(dir)?
        };
        if rec.frames.is_empty() {
            return Err(CameraError::Recording {
                path: dir.into(),
                reason: "contains no frames (no recording.json entries or .png/.jpg files)".into(),
            });
        }
        let first = rec.frames[0].timestamp_us;
        let last = rec.frames[rec.frames.len() - 1].timestamp_us;
        let n = rec.frames.len() as u64;
        let step =
            if n > 1 { (last.saturating_sub(first)) / (n - 1) } else { FOLDER_FRAME_INTERVAL.as_micros() as u64 };
        let pass_len = Duration::from_micros(last.saturating_sub(first) + step.max(1));
        Ok(RecordedSource {
            dir: dir.into(),
            rec,
            looping,
            from_index,
            next: 0,
            pass: 0,
            pass_len,
            frame: Frame::empty(),
            bytes: Vec::new(),
            stats: FrameStats::default(),
        })
    }

    pub fn recording(&self) -> &Recording {
        &self.rec
    }

    fn load(&mut self, i: usize) -> Result<(), CameraError> {
        let path = self.dir.join(&self.rec.frames[i].file);
        let lower = path.extension().and_then(|e| e.to_str()).unwrap_or("").to_ascii_lowercase();
        if lower == "jpg" || lower == "jpeg" {
            self.bytes.clear();
            fs::File::open(&path)
                .and_then(|mut f| f.read_to_end(&mut self.bytes))
                .map_err(|source| CameraError::Io { path: path.clone(), source })?;
            jpeg_to_rgb(&self.bytes, None, &mut self.frame.rgb)
                .map_err(|e| CameraError::Recording { path: path.clone(), reason: e.to_string() })?;
        } else {
            let img_err = |source| CameraError::Image { path: path.clone(), source };
            let file = fs::File::open(&path).map_err(|source| CameraError::Io { path: path.clone(), source })?;
            let dec = image::codecs::png::PngDecoder::new(BufReader::new(file)).map_err(img_err)?;
            let (w, h) = dec.dimensions();
            if dec.color_type() == image::ColorType::Rgb8 {
                // decode straight into the reused frame buffer
                if self.frame.rgb.dimensions() != (w, h) {
                    self.frame.rgb = image::RgbImage::new(w, h);
                }
                dec.read_image(self.frame.rgb.as_mut()).map_err(img_err)?;
            } else {
                self.frame.rgb = image::DynamicImage::from_decoder(dec).map_err(img_err)?.to_rgb8();
            }
        }
        let (w, h) = self.frame.rgb.dimensions();
        self.frame.width = w;
        self.frame.height = h;
        Ok(())
    }
}

fn folder_recording(dir: &Path) -> Result<Recording, CameraError> {
    let entries = fs::read_dir(dir).map_err(|source| CameraError::Io { path: dir.into(), source })?;
    let mut files: Vec<String> = entries
        .filter_map(|e| e.ok())
        .filter(|e| e.file_type().is_ok_and(|t| t.is_file()))
        .filter_map(|e| e.file_name().into_string().ok())
        .filter(|n| {
            let l = n.to_ascii_lowercase();
            l.ends_with(".png") || l.ends_with(".jpg") || l.ends_with(".jpeg")
        })
        .collect();
    files.sort();
    let mjpeg = files.first().is_some_and(|f| !f.to_ascii_lowercase().ends_with(".png"));
    // The first frame's size (read from its header): what calibration is checked against.
    // A folder that mixes sizes still reports each frame's own.
    let (width, height) = files.first().and_then(|f| image::image_dimensions(dir.join(f)).ok()).unwrap_or((0, 0));
    let frames = files
        .into_iter()
        .enumerate()
        .map(|(i, file)| RecordedFrame {
            file,
            timestamp_us: i as u64 * FOLDER_FRAME_INTERVAL.as_micros() as u64,
            sequence: i as u32,
        })
        .collect();
    let format = StreamFormat {
        pixel_format: if mjpeg { PixelFormat::Mjpeg } else { PixelFormat::Rgb24 },
        width,
        height,
        stride: 0,
        fps: 1e6 / FOLDER_FRAME_INTERVAL.as_micros() as f64,
    };
    Ok(Recording {
        version: RECORDING_VERSION,
        source: format!("folder:{}", dir.display()),
        format,
        frames,
        dropped: 0,
        corrupt: 0,
    })
}

impl FrameSource for RecordedSource {
    fn latest(&mut self, _timeout: Duration) -> Result<&Frame, CameraError> {
        let n = self.rec.frames.len();
        let mut skipped = 0;
        loop {
            if self.next >= n {
                if !self.looping {
                    return Err(CameraError::EndOfRecording { dir: self.dir.clone() });
                }
                self.next = 0;
                self.pass += 1;
            }
            let i = self.next;
            self.next += 1;
            self.stats.captured += 1;
            match self.load(i) {
                Ok(()) => break,
                Err(e) => {
                    // a damaged file is a corrupt frame: skip it, like a bad camera buffer
                    self.stats.corrupt += 1;
                    skipped += 1;
                    log::warn!("skipping recorded frame: {e}");
                    if skipped >= n {
                        return Err(CameraError::Recording {
                            path: self.dir.clone(),
                            reason: format!("none of its {n} frames can be read (last: {e})"),
                        });
                    }
                }
            }
        }
        let f = &self.rec.frames[self.next - 1];
        self.stats.delivered += 1;
        self.frame.timestamp = Duration::from_micros(f.timestamp_us) + self.pass_len * self.pass as u32;
        self.frame.sequence = f.sequence;
        self.frame.index = self.stats.delivered;
        self.frame.pixel_format = if self.from_index {
            self.rec.format.pixel_format // the camera's format at recording time
        } else if f.file.to_ascii_lowercase().ends_with(".png") {
            PixelFormat::Rgb24
        } else {
            PixelFormat::Mjpeg
        };
        Ok(&self.frame)
    }

    fn stats(&self) -> FrameStats {
        self.stats
    }

    fn format(&self) -> StreamFormat {
        self.rec.format.clone()
    }

    fn describe(&self) -> String {
        format!("recorded:{}", self.dir.display())
    }
}

#[cfg(test)]
mod tests {
    use super::super::decode::tests::{jpeg_of, pattern};
    use super::*;

    /// A source that hands out known frames with gaps in the sequence, for the recorder.
    struct FakeSource {
        frames: Vec<image::RgbImage>,
        i: usize,
        frame: Frame,
    }

    impl FrameSource for FakeSource {
        fn latest(&mut self, timeout: Duration) -> Result<&Frame, CameraError> {
            let img = self.frames.get(self.i).ok_or(CameraError::Timeout {
                device: "fake".into(),
                waited: timeout,
                state: "exhausted".into(),
            })?;
            self.frame.rgb = img.clone();
            (self.frame.width, self.frame.height) = img.dimensions();
            self.frame.timestamp = Duration::from_millis(1000 + 40 * self.i as u64);
            self.frame.sequence = 10 + 2 * self.i as u32;
            self.frame.pixel_format = PixelFormat::Yuyv;
            self.i += 1;
            self.frame.index = self.i as u64;
            Ok(&self.frame)
        }
        fn stats(&self) -> FrameStats {
            FrameStats { captured: self.i as u64, dropped: self.i as u64, ..Default::default() }
        }
        fn format(&self) -> StreamFormat {
            StreamFormat { pixel_format: PixelFormat::Yuyv, width: 40, height: 30, stride: 80, fps: 25.0 }
        }
        fn describe(&self) -> String {
            "fake:cam".into()
        }
    }

    fn fake(n: usize) -> FakeSource {
        let frames = (0..n)
            .map(|k| image::RgbImage::from_fn(40, 30, |x, y| image::Rgb([k as u8 * 40, x as u8, y as u8])))
            .collect();
        FakeSource { frames, i: 0, frame: Frame::empty() }
    }

    #[test]
    fn record_then_replay_gives_identical_frames_and_timestamps() {
        let dir = tempfile::tempdir().unwrap();
        let mut src = fake(3);
        let rec = record(&mut src, 3, dir.path()).unwrap();
        assert_eq!(rec.frames.len(), 3);
        assert_eq!(rec.format.stride, 80);
        assert_eq!(rec.dropped, 3);
        let mut rep = RecordedSource::open(dir.path(), false).unwrap();
        assert_eq!(rep.format().pixel_format, PixelFormat::Yuyv);
        for k in 0..3 {
            let f = rep.latest(Duration::ZERO).unwrap();
            assert_eq!(f.rgb, src.frames[k], "frame {k} pixels");
            assert_eq!(f.timestamp, Duration::from_millis(1000 + 40 * k as u64));
            assert_eq!(f.sequence, 10 + 2 * k as u32);
            assert_eq!(f.pixel_format, PixelFormat::Yuyv);
        }
        assert!(matches!(rep.latest(Duration::ZERO), Err(CameraError::EndOfRecording { .. })));
        // recording twice into the same folder is refused
        assert!(record(&mut fake(1), 1, dir.path()).is_err());
    }

    #[test]
    fn looping_replay_keeps_time_monotonic() {
        let dir = tempfile::tempdir().unwrap();
        record(&mut fake(2), 2, dir.path()).unwrap();
        let mut rep = RecordedSource::open(dir.path(), true).unwrap();
        let ts: Vec<(Duration, u32)> =
            (0..5).map(|_| rep.latest(Duration::ZERO).map(|f| (f.timestamp, f.sequence)).unwrap()).collect();
        assert_eq!(ts.iter().map(|t| t.1).collect::<Vec<_>>(), [10, 12, 10, 12, 10]);
        assert!(ts.windows(2).all(|w| w[1].0 > w[0].0), "{ts:?}");
        assert_eq!(ts[2].0 - ts[0].0, Duration::from_millis(80)); // 40 ms span + one 40 ms interval
    }

    #[test]
    fn plain_folder_of_jpeg_and_png_in_name_order_with_corrupt_file_skipped() {
        let dir = tempfile::tempdir().unwrap();
        let a = pattern(64, 48);
        fs::write(dir.path().join("a.jpg"), jpeg_of(&a, 95)).unwrap();
        fs::write(dir.path().join("b.jpg"), b"not a jpeg").unwrap();
        let c = pattern(20, 10);
        c.save(dir.path().join("c.png")).unwrap();
        fs::write(dir.path().join("notes.txt"), "ignored").unwrap();
        let mut rep = RecordedSource::open(dir.path(), false).unwrap();
        let f = rep.latest(Duration::ZERO).unwrap();
        assert_eq!((f.width, f.height, f.pixel_format, f.sequence), (64, 48, PixelFormat::Mjpeg, 0));
        let f = rep.latest(Duration::ZERO).unwrap();
        assert_eq!(f.rgb, c); // PNG is lossless
        assert_eq!((f.pixel_format, f.sequence, f.index), (PixelFormat::Rgb24, 2, 2));
        assert_eq!(rep.stats().corrupt, 1);
        assert_eq!(rep.stats().captured, 3);
    }

    #[test]
    fn empty_or_missing_folders_and_bad_index_are_clear_errors() {
        let dir = tempfile::tempdir().unwrap();
        assert!(RecordedSource::open(dir.path(), false).err().unwrap().to_string().contains("no frames"));
        assert!(RecordedSource::open(&dir.path().join("nope"), false).is_err());
        fs::write(dir.path().join(RECORDING_FILE), "{\"version\": 1}").unwrap();
        assert!(matches!(RecordedSource::open(dir.path(), false), Err(CameraError::Recording { .. })));
    }
}
