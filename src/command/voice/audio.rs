//! Audio in: 16-bit mono WAV files, and the microphone ([`AudioRecorder`]) through an
//! `arecord` subprocess ([`Arecord`]).

use std::io::Read;
use std::path::Path;
use std::process::{Child, Command as Process, Stdio};
use std::time::Duration;

use crate::command::CommandError;

/// Reads a 16-bit mono WAV file; returns samples and sample rate.
pub fn read_wav(path: &Path) -> Result<(Vec<i16>, u32), CommandError> {
    let err = |reason: String| CommandError::Audio { source_name: path.display().to_string(), reason };
    let mut r = hound::WavReader::open(path).map_err(|e| err(e.to_string()))?;
    let spec = r.spec();
    if spec.channels != 1 || spec.bits_per_sample != 16 || spec.sample_format != hound::SampleFormat::Int {
        return Err(err(format!(
            "{} channel(s), {}-bit {:?}: need 16-bit integer mono",
            spec.channels, spec.bits_per_sample, spec.sample_format
        )));
    }
    let samples = r.samples::<i16>().collect::<Result<Vec<_>, _>>().map_err(|e| err(e.to_string()))?;
    Ok((samples, spec.sample_rate))
}

/// A microphone that can be started and stopped.
pub trait AudioRecorder: Send {
    fn start(&mut self) -> Result<(), CommandError>;
    /// Stops and returns what was captured.
    fn stop(&mut self) -> Result<Vec<i16>, CommandError>;
    /// Stops and throws the audio away.
    fn cancel(&mut self) {
        let _ = self.stop();
    }
}

/// Captures through `arecord` (alsa-utils): raw S16_LE mono at the given rate.
/// Capture is cut at `max_samples`, because a virtual device may deliver audio faster
/// than real time.
pub struct Arecord {
    device: String,
    rate: u32,
    max_samples: usize,
    /// Extra environment for arecord (tests point ALSA_CONFIG_PATH at a file device).
    env: Vec<(String, String)>,
    running: Option<(Child, std::thread::JoinHandle<Vec<u8>>)>,
}

impl Arecord {
    pub fn new(device: &str, rate: u32, max: Duration) -> Self {
        Arecord {
            device: device.into(),
            rate,
            max_samples: (max.as_secs_f64() * rate as f64) as usize,
            env: Vec::new(),
            running: None,
        }
    }

    pub fn with_env(mut self, key: &str, value: &str) -> Self {
        self.env.push((key.into(), value.into()));
        self
    }

    fn err(&self, reason: String) -> CommandError {
        CommandError::Audio { source_name: format!("arecord -D {}", self.device), reason }
    }
}

impl AudioRecorder for Arecord {
    fn start(&mut self) -> Result<(), CommandError> {
        if self.running.is_some() {
            self.cancel();
        }
        let mut cmd = Process::new("arecord");
        cmd.args(["-q", "-D", &self.device, "-t", "raw", "-f", "S16_LE", "-c", "1", "-r", &self.rate.to_string()])
            .stdin(Stdio::null())
            .stdout(Stdio::piped())
            .stderr(Stdio::piped());
        for (k, v) in &self.env {
            cmd.env(k, v);
        }
        let mut child = cmd.spawn().map_err(|e| self.err(format!("cannot run arecord: {e} (install alsa-utils)")))?;
        let mut out = child.stdout.take().expect("piped");
        let max_bytes = self.max_samples * 2;
        let reader = std::thread::spawn(move || {
            let mut buf = Vec::with_capacity(max_bytes.min(1 << 20));
            let _ = (&mut out).take(max_bytes as u64).read_to_end(&mut buf);
            buf
        });
        self.running = Some((child, reader));
        Ok(())
    }

    fn stop(&mut self) -> Result<Vec<i16>, CommandError> {
        let Some((mut child, reader)) = self.running.take() else {
            return Err(self.err("stop without start".into()));
        };
        // SIGINT makes arecord flush and exit cleanly; the reader then sees EOF.
        // SAFETY: signalling our own child by pid.
        unsafe { libc::kill(child.id() as libc::pid_t, libc::SIGINT) };
        let status = child.wait().map_err(|e| self.err(format!("wait: {e}")))?;
        let bytes = reader.join().map_err(|_| self.err("reader thread panicked".into()))?;
        if bytes.is_empty() {
            let mut msg = String::new();
            if let Some(mut e) = child.stderr.take() {
                let _ = e.read_to_string(&mut msg);
            }
            return Err(self.err(format!("captured nothing ({status}): {}", msg.trim())));
        }
        Ok(bytes.chunks_exact(2).map(|b| i16::from_le_bytes([b[0], b[1]])).collect())
    }
}

impl Drop for Arecord {
    fn drop(&mut self) {
        if let Some((mut child, _)) = self.running.take() {
            let _ = child.kill();
            let _ = child.wait();
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn wav_reading_checks_the_format() {
        let d = tempfile::tempdir().unwrap();
        let p = d.path().join("a.wav");
        let spec = hound::WavSpec {
            channels: 1,
            sample_rate: 16000,
            bits_per_sample: 16,
            sample_format: hound::SampleFormat::Int,
        };
        let mut w = hound::WavWriter::create(&p, spec).unwrap();
        for s in [1i16, -2, 300] {
            w.write_sample(s).unwrap();
        }
        w.finalize().unwrap();
        assert_eq!(read_wav(&p).unwrap(), (vec![1, -2, 300], 16000));
        let p2 = d.path().join("b.wav");
        let mut w = hound::WavWriter::create(&p2, hound::WavSpec { channels: 2, ..spec }).unwrap();
        w.write_sample(0i16).unwrap();
        w.write_sample(0i16).unwrap();
        w.finalize().unwrap();
        assert!(read_wav(&p2).unwrap_err().to_string().contains("need 16-bit integer mono"));
        std::fs::write(d.path().join("c.wav"), b"not a wav").unwrap();
        assert!(read_wav(&d.path().join("c.wav")).is_err());
    }
}
