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
use super::utterance::{ParsedUtterance, UtteranceParser, Vocabulary};
use super::CommandError;
use serde::Serialize;
use std::ffi::{CStr, CString};
use std::io::Read;
use std::os::raw::{c_char, c_int, c_void};
use std::path::{Path, PathBuf};
use std::process::{Child, Command as Process, Stdio};
use std::sync::{Mutex, MutexGuard, OnceLock};
use std::time::{Duration, Instant};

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

// ---------------------------------------------------------------- grammar

/// The verbs the voice grammar accepts (all understood by the utterance parser).
const VOICE_VERBS: &[&str] = &["grasp", "grab", "pick up", "take"];

/// The JSGF grammar for the given vocabulary: "[please] VERB [the|a] OBJECT [please]",
/// "stop", "stop the arm", "status" — and, when `background` is not empty, a loop
/// of those words as one more alternative. Speech that is not a command then finds
/// its best path through the background words (and is refused by the parser)
/// instead of being forced onto the nearest command.
pub fn jsgf_grammar(vocabulary: &Vocabulary, background: &[String]) -> Result<String, CommandError> {
    let objects: Vec<&str> = vocabulary.entries().collect();
    if objects.is_empty() {
        return Err(CommandError::Engine("the voice grammar needs at least one object in command.objects".into()));
    }
    for o in &objects {
        if o.chars().any(|c| !(c.is_ascii_lowercase() || c == ' ' || c == '\'' || c == '-')) {
            return Err(CommandError::Engine(format!("object {o:?}: the recogniser only takes plain English words")));
        }
    }
    let (other_alt, other_rule) = if background.is_empty() {
        (String::new(), String::new())
    } else {
        (" | <other>".to_string(), format!("<other> = <bg>+;\n<bg> = {};\n", background.join(" | ")))
    };
    Ok(format!(
        "#JSGF V1.0;\ngrammar graspd;\npublic <command> = <grasp> | <stop> | status{other_alt};\n\
         <grasp> = [please] <verb> [the | a] <object> [please];\n\
         <verb> = {};\n<object> = {};\n<stop> = stop [the arm];\n{other_rule}",
        VOICE_VERBS.join(" | "),
        objects.join(" | ")
    ))
}

/// Every word the grammar can produce.
pub fn grammar_words(vocabulary: &Vocabulary) -> Vec<String> {
    let mut w: Vec<String> = ["please", "the", "a", "stop", "arm", "status"].iter().map(|s| s.to_string()).collect();
    w.extend(VOICE_VERBS.iter().flat_map(|v| v.split(' ')).map(String::from));
    w.extend(vocabulary.words());
    w.sort();
    w.dedup();
    w
}

/// Common English words for the grammar's background loop (see [`jsgf_grammar`]).
const BACKGROUND_WORDS: &[&str] = &[
    "hello",
    "hi",
    "how",
    "are",
    "you",
    "what",
    "time",
    "is",
    "it",
    "where",
    "when",
    "why",
    "who",
    "i",
    "we",
    "they",
    "he",
    "she",
    "this",
    "that",
    "there",
    "here",
    "and",
    "or",
    "but",
    "not",
    "no",
    "yes",
    "do",
    "does",
    "did",
    "have",
    "has",
    "had",
    "be",
    "was",
    "were",
    "will",
    "would",
    "can",
    "could",
    "should",
    "go",
    "going",
    "come",
    "see",
    "look",
    "know",
    "think",
    "want",
    "like",
    "make",
    "give",
    "tell",
    "say",
    "said",
    "put",
    "throw",
    "away",
    "over",
    "under",
    "on",
    "in",
    "out",
    "off",
    "to",
    "from",
    "with",
    "for",
    "of",
    "at",
    "by",
    "my",
    "your",
    "our",
    "their",
    "me",
    "him",
    "her",
    "one",
    "two",
    "three",
    "four",
    "five",
    "ten",
    "good",
    "bad",
    "big",
    "small",
    "new",
    "old",
    "now",
    "then",
    "today",
    "tomorrow",
    "day",
    "night",
    "man",
    "woman",
    "people",
    "water",
    "food",
    "house",
    "car",
    "door",
    "window",
    "table",
    "chair",
    "phone",
    "book",
    "music",
    "weather",
    "purple",
    "pink",
    "orange",
    "elephant",
    "dog",
    "cat",
    "bird",
    "fish",
    "money",
    "work",
    "home",
    "school",
    "open",
    "close",
    "turn",
    "move",
    "left",
    "right",
    "up",
    "down",
    "fast",
    "slow",
    "very",
    "much",
    "many",
    "thing",
    "something",
    "nothing",
    "okay",
    "well",
    "just",
    "really",
    "maybe",
    "sorry",
    "thanks",
];

/// Extra pronunciations: espeak-ng and many speakers say "grasp" with /ɑː/.
const EXTRA_PRONUNCIATIONS: &[(&str, &str)] = &[("grasp", "G R AA S P")];

/// A small pronunciation dictionary for `words`, cut out of a CMU-format dictionary
/// (all variants "word", "word(2)", ...). Fails naming every word it lacks.
pub fn small_dictionary(full_dict: &Path, words: &[String]) -> Result<String, CommandError> {
    let (dict, missing) = cut_dictionary(full_dict, words)?;
    if !missing.is_empty() {
        return Err(CommandError::Engine(format!(
            "no pronunciation for {} in {}; use other object names",
            missing.join(", "),
            full_dict.display()
        )));
    }
    Ok(dict)
}

/// The dictionary lines for `words` and the words it has no line for.
fn cut_dictionary(full_dict: &Path, words: &[String]) -> Result<(String, Vec<String>), CommandError> {
    let text = std::fs::read_to_string(full_dict).map_err(|e| {
        CommandError::Engine(format!("dictionary {}: {e} (run tests/command/setup-voice.sh)", full_dict.display()))
    })?;
    let wanted: std::collections::HashSet<&str> = words.iter().map(String::as_str).collect();
    let mut found: std::collections::HashMap<&str, usize> = Default::default();
    let mut out = String::new();
    for line in text.lines() {
        let Some((head, phones)) = line.split_once(' ') else {
            continue;
        };
        let word = head.split('(').next().unwrap_or(head);
        if wanted.contains(word) {
            *found.entry(word).or_default() += 1;
            out.push_str(&format!("{head} {}\n", phones.trim()));
        }
    }
    let missing: Vec<String> = words.iter().filter(|w| !found.contains_key(w.as_str())).cloned().collect();
    for (word, phones) in EXTRA_PRONUNCIATIONS {
        if let Some(n) = found.get(word) {
            out.push_str(&format!("{word}({}) {phones}\n", n + 1));
        }
    }
    Ok((out, missing))
}

// ---------------------------------------------------------------- PocketSphinx FFI

#[repr(C)]
struct PsDecoder {
    _p: [u8; 0],
}
#[repr(C)]
struct CmdLn {
    _p: [u8; 0],
}

/// The few functions of libpocketsphinx 5prealpha (Debian's) that are used, with
/// the signatures of its pocketsphinx.h (not the older API the `pocketsphinx` crate binds).
struct PsApi {
    _lib: libloading::Library,
    ps_args: unsafe extern "C" fn() -> *const c_void,
    cmd_ln_parse_r: unsafe extern "C" fn(*mut CmdLn, *const c_void, i32, *const *const c_char, i32) -> *mut CmdLn,
    cmd_ln_free_r: unsafe extern "C" fn(*mut CmdLn) -> c_int,
    ps_init: unsafe extern "C" fn(*mut CmdLn) -> *mut PsDecoder,
    ps_free: unsafe extern "C" fn(*mut PsDecoder) -> c_int,
    ps_set_jsgf_string: unsafe extern "C" fn(*mut PsDecoder, *const c_char, *const c_char) -> c_int,
    ps_set_search: unsafe extern "C" fn(*mut PsDecoder, *const c_char) -> c_int,
    ps_start_utt: unsafe extern "C" fn(*mut PsDecoder) -> c_int,
    ps_process_raw: unsafe extern "C" fn(*mut PsDecoder, *const i16, usize, c_int, c_int) -> c_int,
    ps_end_utt: unsafe extern "C" fn(*mut PsDecoder) -> c_int,
    ps_get_hyp: unsafe extern "C" fn(*mut PsDecoder, *mut i32) -> *const c_char,
    ps_get_n_frames: unsafe extern "C" fn(*mut PsDecoder) -> c_int,
    /// sphinxbase's; found through libpocketsphinx's dependency on libsphinxbase.so.3.
    err_set_logfp: unsafe extern "C" fn(*mut c_void),
}

/// sphinxbase keeps process-wide state that is not thread-safe. The worst of it is
/// the log `FILE*`: `ps_init` with `-logfn` fcloses the previous log file while
/// another decoder may be writing to it (a SIGSEGV when two engines were built and
/// used at once). So the library is loaded once per process and never unloaded
/// (unloading would also reset that state), logging is switched off right after
/// loading with `err_set_logfp(NULL)`, which only sets a flag, and every call into
/// the library holds this lock. One engine per daemon: never contended there.
static LIBRARY: Mutex<()> = Mutex::new(());

/// Holds [`LIBRARY`]; a panic while it was held leaves no broken state behind
/// (the library calls themselves do not unwind), so poisoning is ignored.
fn library_lock() -> MutexGuard<'static, ()> {
    LIBRARY.lock().unwrap_or_else(|p| p.into_inner())
}

/// The library's soname in Debian 12.
pub const LIBPOCKETSPHINX: &str = "libpocketsphinx.so.3";

impl PsApi {
    /// The process's one loaded library. A failure is kept too: installing the
    /// library later needs a restart, which the error text implies.
    fn get() -> Result<&'static PsApi, CommandError> {
        static API: OnceLock<Result<PsApi, String>> = OnceLock::new();
        API.get_or_init(|| {
            let api = PsApi::load().map_err(|e| e.to_string())?;
            // SAFETY: a NULL stream is err_set_logfp's "disable logging"; nothing
            // else runs in the library yet.
            unsafe { (api.err_set_logfp)(std::ptr::null_mut()) };
            Ok(api)
        })
        .as_ref()
        .map_err(|e| CommandError::Engine(e.clone()))
    }

    fn load() -> Result<PsApi, CommandError> {
        // SAFETY: loading a C library whose initialisers have no preconditions.
        let lib = unsafe { libloading::Library::new(LIBPOCKETSPHINX) }.map_err(|e| {
            CommandError::Engine(format!("{e} (install it with tests/command/setup-voice.sh, then restart graspd)"))
        })?;
        macro_rules! sym {
            ($name:ident) => {
                // SAFETY: the symbol has the declared signature in libpocketsphinx 5prealpha.
                *unsafe { lib.get(concat!(stringify!($name), "\0").as_bytes()) }
                    .map_err(|e| CommandError::Engine(format!("{LIBPOCKETSPHINX} lacks {}: {e}", stringify!($name))))?
            };
        }
        Ok(PsApi {
            ps_args: sym!(ps_args),
            cmd_ln_parse_r: sym!(cmd_ln_parse_r),
            cmd_ln_free_r: sym!(cmd_ln_free_r),
            ps_init: sym!(ps_init),
            ps_free: sym!(ps_free),
            ps_set_jsgf_string: sym!(ps_set_jsgf_string),
            ps_set_search: sym!(ps_set_search),
            ps_start_utt: sym!(ps_start_utt),
            ps_process_raw: sym!(ps_process_raw),
            ps_end_utt: sym!(ps_end_utt),
            ps_get_hyp: sym!(ps_get_hyp),
            ps_get_n_frames: sym!(ps_get_n_frames),
            err_set_logfp: sym!(err_set_logfp),
            _lib: lib,
        })
    }
}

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

// ---------------------------------------------------------------- audio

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

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn grammar_lists_the_vocabulary() {
        let v = Vocabulary::new(&["red cup", "Tennis Ball"]);
        let g = jsgf_grammar(&v, &[]).unwrap();
        assert!(g.starts_with("#JSGF V1.0;"));
        assert!(g.contains("<object> = red cup | tennis ball;"), "{g}");
        assert!(!g.contains("<other>"));
        let g = jsgf_grammar(&v, &["hello".into(), "time".into()]).unwrap();
        assert!(g.contains("| status | <other>;") && g.contains("<bg> = hello | time;"), "{g}");
        assert!(jsgf_grammar(&Vocabulary::default(), &[]).is_err());
        assert!(jsgf_grammar(&Vocabulary::new(&["cup2"]), &[]).is_err());
        let w = grammar_words(&v);
        for word in ["grasp", "pick", "up", "red", "cup", "tennis", "ball", "stop", "arm", "status"] {
            assert!(w.iter().any(|x| x == word), "{word} missing");
        }
    }

    #[test]
    fn small_dictionary_cuts_and_reports_missing_words() {
        let d = tempfile::tempdir().unwrap();
        let full = d.path().join("full.dict");
        std::fs::write(&full, "a AH\na(2) EY\ncup K AH P\ngrasp G R AE S P\nzebra Z IY B R AH\n").unwrap();
        let words: Vec<String> = ["a", "cup", "grasp"].iter().map(|s| s.to_string()).collect();
        let small = small_dictionary(&full, &words).unwrap();
        assert_eq!(small, "a AH\na(2) EY\ncup K AH P\ngrasp G R AE S P\ngrasp(2) G R AA S P\n");
        let e = small_dictionary(&full, &["cup".into(), "xyzzy".into(), "qux".into()]).unwrap_err().to_string();
        assert!(e.contains("xyzzy, qux"), "{e}");
    }

    #[test]
    fn confidence_mapping_is_monotonic() {
        assert!(score_to_confidence(-30.0) > 0.99);
        assert!((score_to_confidence(-45.0) - 0.5).abs() < 1e-6);
        assert!(score_to_confidence(-60.0) < 0.01);
        assert!(score_to_confidence(-40.0) > score_to_confidence(-41.0));
    }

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

    #[test]
    fn missing_model_is_a_clear_error() {
        let e = PocketSphinx::new(Path::new("/nonexistent/model"), &Vocabulary::new(&["cup"]), 16000, true)
            .err()
            .unwrap()
            .to_string();
        assert!(e.contains("/nonexistent/model"), "{e}");
    }
}
