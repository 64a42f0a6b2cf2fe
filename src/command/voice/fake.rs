//! Fakes for tests of what sits around the recogniser: scripted transcripts
//! ([`FakeSpeech`]) and recorded clips played back as a microphone ([`FakeRecorder`]).

use std::time::Duration;

use super::audio::AudioRecorder;
use super::{SpeechToText, Transcript};
use crate::command::CommandError;

/// Transcripts from a script, for tests of what sits around the recogniser.
pub struct FakeSpeech {
    pub replies: std::collections::VecDeque<Transcript>,
    /// Sample counts of the audio it was given.
    pub heard: Vec<usize>,
}

impl FakeSpeech {
    /// (text, confidence) replies in order.
    pub fn new(replies: &[(&str, f32)]) -> Self {
        let replies = replies
            .iter()
            .map(|&(t, c)| Transcript {
                text: t.into(),
                confidence: c,
                score_per_frame: 0.0,
                audio: Duration::ZERO,
                decode_time: Duration::ZERO,
            })
            .collect();
        FakeSpeech { replies, heard: Vec::new() }
    }
}

impl SpeechToText for FakeSpeech {
    fn transcribe(&mut self, pcm: &[i16]) -> Result<Transcript, CommandError> {
        self.heard.push(pcm.len());
        self.replies.pop_front().ok_or_else(|| CommandError::Engine("fake speech: no more replies".into()))
    }
    fn sample_rate(&self) -> u32 {
        16000
    }
}

/// Plays back fixed clips as if recorded, one per start/stop.
pub struct FakeRecorder {
    clips: std::collections::VecDeque<Vec<i16>>,
    recording: bool,
    pub starts: usize,
    pub cancels: usize,
}

impl FakeRecorder {
    pub fn new(clips: Vec<Vec<i16>>) -> Self {
        FakeRecorder { clips: clips.into(), recording: false, starts: 0, cancels: 0 }
    }
}

impl AudioRecorder for FakeRecorder {
    fn start(&mut self) -> Result<(), CommandError> {
        self.recording = true;
        self.starts += 1;
        Ok(())
    }
    fn stop(&mut self) -> Result<Vec<i16>, CommandError> {
        if !std::mem::replace(&mut self.recording, false) {
            return Err(CommandError::Audio { source_name: "fake".into(), reason: "stop without start".into() });
        }
        self.clips
            .pop_front()
            .ok_or_else(|| CommandError::Audio { source_name: "fake".into(), reason: "no more clips".into() })
    }
    fn cancel(&mut self) {
        self.cancels += 1;
        self.recording = false;
    }
}
