//! Offline speech-to-text for push-to-talk commands.
//!
//! The engine is PocketSphinx from Debian (`libpocketsphinx3` + `pocketsphinx-en-us`),
//! run in JSGF grammar mode: the recogniser can only hear sentences of the grasp
//! grammar built from the configured object vocabulary, which is what makes it
//! usable at all (measured on 96 synthetic espeak-ng commands: 1/96 right with the
//! general language model, 83/96 with a grammar and a small dictionary). The library is loaded at run
//! time with dlopen, so graspd builds and runs without it when voice is off.
//!
//! Audio comes from ALSA through an `arecord` subprocess ([`Arecord`]) or, in tests,
//! from WAV files ([`read_wav`], [`FakeRecorder`]).
//!
//! - `grammar`: the JSGF grammar and the small pronunciation dictionary built from the
//!   object vocabulary;
//! - `ffi`: libpocketsphinx loaded with dlopen: its functions, and the process-wide lock
//!   every call into it holds;
//! - `pocketsphinx`: [`PocketSphinx`], the recogniser: a decoder with the grasp grammar,
//!   one decode per recording, the confidence;
//! - `audio`: the microphone ([`AudioRecorder`], [`Arecord`]) and WAV files;
//! - `fake`: scripted transcripts and clips for tests ([`FakeSpeech`], [`FakeRecorder`]).
//!
//! This file: what the recogniser returns, and from a recording to a parsed command.

mod audio;
mod fake;
mod ffi;
mod grammar;
mod pocketsphinx;

use super::utterance::{ParsedUtterance, UtteranceParser, Vocabulary};
use super::CommandError;
use serde::Serialize;
use std::time::Duration;

pub use audio::{read_wav, Arecord, AudioRecorder};
pub use fake::{FakeRecorder, FakeSpeech};
pub use ffi::LIBPOCKETSPHINX;
pub use grammar::{grammar_words, jsgf_grammar, small_dictionary};
pub use pocketsphinx::{score_to_confidence, PocketSphinx};

/// What the recogniser heard.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Transcript {
    /// The recognised words ("" when nothing matched the grammar).
    pub text: String,
    /// 0..1, from the acoustic score per frame ([`score_to_confidence`]); 0 for an
    /// empty transcript. (PocketSphinx's lattice posterior, `ps_get_prob`, is 1.0
    /// for every grammar result, so it is no use here.)
    pub confidence: f32,
    /// Acoustic score of the best path per 10 ms frame (log domain, ≤ 0): a second,
    /// weaker quality measure, logged for tuning.
    pub score_per_frame: f64,
    /// Audio length.
    pub audio: Duration,
    /// Time the recogniser took.
    pub decode_time: Duration,
}

/// A speech recogniser for 16-bit mono PCM.
pub trait SpeechToText: Send {
    fn transcribe(&mut self, pcm: &[i16]) -> Result<Transcript, CommandError>;
    /// The sample rate `transcribe` expects.
    fn sample_rate(&self) -> u32;
}

/// Transcribes, checks confidence and parses. Empty or unsure results are refused
/// with "please repeat" and the reason; the transcript is returned either way for logs.
pub fn understand(
    stt: &mut dyn SpeechToText,
    pcm: &[i16],
    parser: &UtteranceParser,
    min_confidence: f32,
) -> (Option<Transcript>, Result<ParsedUtterance, CommandError>) {
    let t = match stt.transcribe(pcm) {
        Ok(t) => t,
        Err(e) => return (None, Err(e)),
    };
    log::info!(
        "voice: heard {:?} confidence {:.2} score/frame {:.1} ({} ms audio, decoded in {} ms)",
        t.text,
        t.confidence,
        t.score_per_frame,
        t.audio.as_millis(),
        t.decode_time.as_millis()
    );
    let result = if t.text.trim().is_empty() {
        Err(CommandError::PleaseRepeat { reason: "nothing in the recording matched a command".into() })
    } else if t.confidence < min_confidence {
        Err(CommandError::PleaseRepeat {
            reason: format!(
                "heard {:?} but only with confidence {:.2} (need {:.2})",
                t.text, t.confidence, min_confidence
            ),
        })
    } else {
        parser.parse(&t.text).map_err(|e| match e {
            CommandError::Unrecognized { .. } => {
                CommandError::PleaseRepeat { reason: format!("heard {:?}, which is not a command", t.text) }
            }
            other => other,
        })
    };
    (Some(t), result)
}

/// The configured recogniser, or `None` for `engine = "none"`.
pub fn open_engine(settings: &super::CommandSettings) -> Result<Option<Box<dyn SpeechToText>>, CommandError> {
    let v = &settings.voice;
    match v.engine {
        super::VoiceEngine::None => Ok(None),
        super::VoiceEngine::Pocketsphinx => {
            let vocabulary = Vocabulary::new(&settings.objects);
            let ps = PocketSphinx::new(&v.model_path, &vocabulary, v.sample_rate, v.reject_other_speech)?;
            Ok(Some(Box::new(ps)))
        }
    }
}

/// The configured microphone: `arecord` on the configured device.
pub fn open_recorder(settings: &super::CommandSettings) -> Arecord {
    Arecord::new(
        &settings.voice.arecord_device,
        settings.voice.sample_rate,
        Duration::from_millis(settings.button.max_record_ms),
    )
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn understand_refuses_empty_unsure_and_background_speech() {
        let p = UtteranceParser::new(Vocabulary::new(&["red cup"]), false);
        let mut s = FakeSpeech::new(&[("hello how are you", 0.9)]);
        let e = understand(&mut s, &[0; 10], &p, 0.5).1.unwrap_err().to_string();
        assert!(e.starts_with("please repeat") && e.contains("not a command"), "{e}");
        let mut s = FakeSpeech::new(&[("grasp the red cup", 0.9), ("", 0.0), ("grasp the red cup", 0.1)]);
        let (t, r) = understand(&mut s, &[0; 10], &p, 0.5);
        assert_eq!(t.unwrap().text, "grasp the red cup");
        assert_eq!(r.unwrap().command, crate::command::Command::Grasp { object: "red cup".into() });
        let e = understand(&mut s, &[0; 10], &p, 0.5).1.unwrap_err().to_string();
        assert!(e.starts_with("please repeat") && e.contains("nothing"), "{e}");
        let e = understand(&mut s, &[0; 10], &p, 0.5).1.unwrap_err().to_string();
        assert!(e.starts_with("please repeat") && e.contains("0.10"), "{e}");
    }
}
