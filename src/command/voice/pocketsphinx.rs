//! [`PocketSphinx`]: a decoder built from the acoustic model, the grasp grammar and its
//! dictionary; one decode per recording, its score mapped to a confidence.

use std::ffi::{CStr, CString};
use std::os::raw::c_char;
use std::path::{Path, PathBuf};
use std::time::{Duration, Instant};

use super::ffi::{library_lock, PsApi, PsDecoder};
use super::grammar::{cut_dictionary, grammar_words, jsgf_grammar, small_dictionary, BACKGROUND_WORDS};
use super::{SpeechToText, Transcript};
use crate::command::utterance::Vocabulary;
use crate::command::CommandError;

/// PocketSphinx in grammar mode. Owns its decoder; use it from one thread at a time.
pub struct PocketSphinx {
    api: &'static PsApi,
    ps: *mut PsDecoder,
    sample_rate: u32,
}

const COMMAND_SEARCH: &str = "graspd";

// SAFETY: the decoder is only touched through &mut self, so never from two threads
// at once, and the library's process-wide state only under LIBRARY; PocketSphinx
// has no thread-affine state.
unsafe impl Send for PocketSphinx {}

impl PocketSphinx {
    /// Loads the acoustic model from `model_dir` (holding `en-us/` and
    /// `cmudict-en-us.dict`) and sets the grasp grammar for `vocabulary`.
    /// With `reject_other_speech`, the grammar carries the background-word loop.
    pub fn new(
        model_dir: &Path,
        vocabulary: &Vocabulary,
        sample_rate: u32,
        reject_other_speech: bool,
    ) -> Result<Self, CommandError> {
        let full = model_dir.join("cmudict-en-us.dict");
        let command_words = grammar_words(vocabulary);
        // Command words must all be pronounceable; background words are best effort
        // and never include a command word (that would make commands ambiguous).
        let mut dict = small_dictionary(&full, &command_words)?;
        let mut background = Vec::new();
        if reject_other_speech {
            let candidates: Vec<String> =
                BACKGROUND_WORDS.iter().map(|w| w.to_string()).filter(|w| !command_words.contains(w)).collect();
            let (bg_dict, missing) = cut_dictionary(&full, &candidates)?;
            dict.push_str(&bg_dict);
            background = candidates.into_iter().filter(|w| !missing.contains(w)).collect();
        }
        let grammar = jsgf_grammar(vocabulary, &background)?;
        Self::with_grammar(&model_dir.join("en-us"), &grammar, &dict, sample_rate)
    }

    fn add_search(&mut self, name: &str, jsgf: &str) -> Result<(), CommandError> {
        let n = CString::new(name).expect("static name");
        let g = CString::new(jsgf).map_err(|_| CommandError::Engine("grammar with a NUL byte".into()))?;
        let _lock = library_lock();
        // SAFETY: valid decoder and C strings.
        if unsafe { (self.api.ps_set_jsgf_string)(self.ps, n.as_ptr(), g.as_ptr()) } != 0 {
            return Err(CommandError::Engine(format!(
                "pocketsphinx rejected grammar {name} (a word missing from the dictionary?)"
            )));
        }
        Ok(())
    }

    fn use_search(&mut self, name: &str) -> Result<(), CommandError> {
        let n = CString::new(name).expect("static name");
        let _lock = library_lock();
        // SAFETY: valid decoder and C string.
        if unsafe { (self.api.ps_set_search)(self.ps, n.as_ptr()) } != 0 {
            return Err(CommandError::Engine(format!("pocketsphinx could not switch to grammar {name}")));
        }
        Ok(())
    }

    /// One decode with the current search: (hypothesis, score, frames).
    fn decode(&mut self, pcm: &[i16]) -> Result<(String, i32, i32), CommandError> {
        let api = &self.api;
        let _lock = library_lock();
        // SAFETY: valid decoder; the pcm slices live across each call.
        unsafe {
            if (api.ps_start_utt)(self.ps) < 0 {
                return Err(CommandError::Engine("ps_start_utt failed".into()));
            }
            for chunk in pcm.chunks(2048) {
                if (api.ps_process_raw)(self.ps, chunk.as_ptr(), chunk.len(), 0, 0) < 0 {
                    (api.ps_end_utt)(self.ps);
                    return Err(CommandError::Engine("ps_process_raw failed".into()));
                }
            }
            if (api.ps_end_utt)(self.ps) < 0 {
                return Err(CommandError::Engine("ps_end_utt failed".into()));
            }
            let mut score = 0i32;
            let hyp = (api.ps_get_hyp)(self.ps, &mut score);
            let text =
                if hyp.is_null() { String::new() } else { CStr::from_ptr(hyp).to_string_lossy().trim().to_string() };
            Ok((text, score, (api.ps_get_n_frames)(self.ps)))
        }
    }

    /// Builds a decoder from an acoustic model directory, a JSGF grammar and a
    /// dictionary text.
    pub fn with_grammar(hmm: &Path, jsgf: &str, dictionary: &str, sample_rate: u32) -> Result<Self, CommandError> {
        if !hmm.join("mdef").exists() {
            return Err(CommandError::Engine(format!(
                "no acoustic model at {} (run tests/command/setup-voice.sh)",
                hmm.display()
            )));
        }
        let api = PsApi::get()?;
        // The decoder reads the dictionary from a file; it is only needed during init.
        let dict_file = TempFile::write("dict", dictionary)?;
        let args: Vec<CString> = [
            "graspd".to_string(),
            "-hmm".into(),
            hmm.display().to_string(),
            "-dict".into(),
            dict_file.0.display().to_string(),
            "-samprate".into(),
            sample_rate.to_string(),
        ]
        .into_iter()
        .map(|a| CString::new(a).map_err(|_| CommandError::Engine("argument with a NUL byte".into())))
        .collect::<Result<_, _>>()?;
        let argv: Vec<*const c_char> = args.iter().map(|a| a.as_ptr()).collect();
        let guard = library_lock();
        // SAFETY: argv points to live C strings; the decoder copies what it keeps.
        let ps = unsafe {
            let cfg = (api.cmd_ln_parse_r)(std::ptr::null_mut(), (api.ps_args)(), argv.len() as i32, argv.as_ptr(), 1);
            if cfg.is_null() {
                return Err(CommandError::Engine("pocketsphinx rejected its arguments".into()));
            }
            let ps = (api.ps_init)(cfg);
            (api.cmd_ln_free_r)(cfg); // the decoder holds its own reference
            ps
        };
        drop(guard);
        drop(dict_file);
        if ps.is_null() {
            return Err(CommandError::Engine(format!("pocketsphinx could not load the model at {}", hmm.display())));
        }
        let mut me = PocketSphinx { api, ps, sample_rate };
        me.add_search(COMMAND_SEARCH, jsgf)?;
        me.use_search(COMMAND_SEARCH)?;
        Ok(me)
    }
}

/// Maps the per-frame acoustic score onto 0..1 (a logistic centred on −45, the
/// region where espeak-ng test speech that was decoded wrongly or forced onto the
/// grammar starts; see benches/command_voice.rs). A weak measure: tune the
/// threshold on recordings of the real microphone.
pub fn score_to_confidence(score_per_frame: f64) -> f32 {
    (1.0 / (1.0 + (-(score_per_frame + 45.0) / 3.0).exp())) as f32
}

impl SpeechToText for PocketSphinx {
    fn transcribe(&mut self, pcm: &[i16]) -> Result<Transcript, CommandError> {
        let start = Instant::now();
        let (text, score, frames) = self.decode(pcm)?;
        let score_per_frame = if frames > 0 { score as f64 / frames as f64 } else { 0.0 };
        Ok(Transcript {
            confidence: if text.is_empty() { 0.0 } else { score_to_confidence(score_per_frame) },
            score_per_frame,
            text,
            audio: Duration::from_secs_f64(pcm.len() as f64 / self.sample_rate as f64),
            decode_time: start.elapsed(),
        })
    }

    fn sample_rate(&self) -> u32 {
        self.sample_rate
    }
}

impl Drop for PocketSphinx {
    fn drop(&mut self) {
        let _lock = library_lock();
        // SAFETY: the decoder was created by ps_init and is freed once.
        unsafe { (self.api.ps_free)(self.ps) };
    }
}

/// A private temporary file removed on drop.
struct TempFile(PathBuf);

impl TempFile {
    fn write(tag: &str, contents: &str) -> Result<TempFile, CommandError> {
        use std::sync::atomic::{AtomicU32, Ordering};
        static N: AtomicU32 = AtomicU32::new(0);
        let path = std::env::temp_dir().join(format!(
            "graspd-{tag}-{}-{}",
            std::process::id(),
            N.fetch_add(1, Ordering::Relaxed)
        ));
        std::fs::write(&path, contents).map_err(|e| CommandError::Engine(format!("write {}: {e}", path.display())))?;
        Ok(TempFile(path))
    }
}

impl Drop for TempFile {
    fn drop(&mut self) {
        let _ = std::fs::remove_file(&self.0);
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn confidence_mapping_is_monotonic() {
        assert!(score_to_confidence(-30.0) > 0.99);
        assert!((score_to_confidence(-45.0) - 0.5).abs() < 1e-6);
        assert!(score_to_confidence(-60.0) < 0.01);
        assert!(score_to_confidence(-40.0) > score_to_confidence(-41.0));
    }

    #[test]
    fn missing_model_is_a_clear_error() {
        let e = PocketSphinx::new(Path::new("/nonexistent/model"), &Vocabulary::new(&["cup"]), 16000, true)
            .err()
            .unwrap()
            .to_string();
        assert!(e.contains("/nonexistent/model"), "{e}");
    }
}
