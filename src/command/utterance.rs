//! Turning what the operator said or typed into a typed [`Command`].
//!
//! The grammar is deliberately small: an optional politeness prefix, a grasp verb
//! ("grasp", "grab", "pick up", "take", "get", "fetch", "hold"), an optional article,
//! and the object name, which is what the model's prompt needs ("red cup"). Anything
//! else is refused with a reason rather than guessed at, because the result moves an arm.
//!
//! Every text first goes through [`super::guard`]: stop words make a stop, a
//! negation, a "wait" or a stop word mixed with other words are refused.
//!
//! With a configured object vocabulary the object is corrected toward the nearest
//! entry (edit distance per word), which fixes typos ("red cpu") and near-misses of a
//! recogniser. In strict mode (the default) an object with no close entry is refused,
//! and with no vocabulary at all every object is: unknown words are not objects. A
//! bare object name without a verb ("red cup") is accepted when it is in the vocabulary.
use super::guard::{self, Verdict};
use super::CommandError;
use serde::Serialize;

/// What the operator asked for.
#[derive(Debug, Clone, PartialEq, Eq, Serialize)]
#[serde(tag = "cmd", rename_all = "lowercase")]
pub enum Command {
    /// Grasp the named object ("red cup"); `object` is the model's prompt text.
    Grasp { object: String },
    /// Stop the arm now.
    Stop,
    /// Report the daemon's state.
    Status,
    /// Report the last command's result.
    Last,
}

impl Command {
    /// Short lowercase name, as on the wire ("grasp", "stop", ...).
    pub fn name(&self) -> &'static str {
        match self {
            Command::Grasp { .. } => "grasp",
            Command::Stop => "stop",
            Command::Status => "status",
            Command::Last => "last",
        }
    }
}

/// A parsed utterance, with a note when the object was corrected.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct ParsedUtterance {
    pub command: Command,
    /// The object as heard/typed, when vocabulary correction changed it.
    pub corrected_from: Option<String>,
}

/// Leading words that carry no meaning ("please", "robot", "could you").
const FILLER_PREFIX: &[&[&str]] = &[
    &["please"],
    &["kindly"],
    &["robot"],
    &["graspd"],
    &["hey"],
    &["ok"],
    &["okay"],
    &["now"],
    &["could", "you"],
    &["can", "you"],
    &["would", "you"],
    &["will", "you"],
    &["i", "want", "you", "to"],
    &["go", "and"],
    &["try", "to"],
];
/// Trailing words that carry no meaning ("for me", "please").
const FILLER_SUFFIX: &[&[&str]] =
    &[&["please"], &["for", "me"], &["now"], &["thanks"], &["thank", "you"], &["from", "the", "table"]];
/// Verbs (as word sequences) that mean "grasp".
const GRASP_VERBS: &[&[&str]] =
    &[&["pick", "up"], &["grasp"], &["grab"], &["pick"], &["take"], &["get"], &["fetch"], &["hold"], &["grip"]];
const ARTICLES: &[&str] = &["the", "a", "an", "that", "this", "my", "some", "one"];
const STOP_PHRASES: &[&[&str]] = &[
    &["stop"],
    &["halt"],
    &["abort"],
    &["freeze"],
    &["cancel"],
    &["emergency", "stop"],
    &["stop", "the", "arm"],
    &["stop", "it"],
    &["stop", "moving"],
    &["stop", "now"],
];
const STATUS_PHRASES: &[&[&str]] =
    &[&["status"], &["what", "is", "your", "status"], &["what", "are", "you", "doing"], &["report"]];
const LAST_PHRASES: &[&[&str]] =
    &[&["last"], &["last", "result"], &["last", "command"], &["what", "happened"], &["result"]];
/// Longest object name accepted, in words: a guard against whole sentences as prompts.
const MAX_OBJECT_WORDS: usize = 6;

/// Characters that render as nothing (Unicode format characters: zero-width spaces and
/// joiners, the byte-order mark, the soft hyphen, bidirectional controls). Removed before
/// anything else, so that "st\u{200B}op" is "stop", not "st op".
fn is_invisible(c: char) -> bool {
    matches!(c,
        '\u{00AD}' | '\u{061C}' | '\u{180E}' | '\u{200B}'..='\u{200F}' | '\u{202A}'..='\u{202E}'
        | '\u{2060}'..='\u{2064}' | '\u{2066}'..='\u{206F}' | '\u{FEFF}' | '\u{FE00}'..='\u{FE0F}')
}

/// The text in one canonical form, whatever keyboard or recogniser wrote it: invisible
/// characters removed, Unicode compatibility forms folded (NFKC: fullwidth "ｓｔｏｐ" is "stop",
/// "ﬁ" is "fi"), lowercased, typographic apostrophes and hyphens made ASCII ("don’t" is
/// "don't", so the guard sees the negation). Every command path goes through [`normalize`],
/// which starts here.
pub fn fold(text: &str) -> String {
    use unicode_normalization::UnicodeNormalization;
    let visible: String = text.chars().filter(|c| !is_invisible(*c)).collect();
    // NFKC, lowercase, NFKC again: lowercasing can leave a sequence that NFKC composes.
    let lower: String = visible.nfkc().flat_map(char::to_lowercase).collect();
    lower
        .nfkc()
        .map(|c| match c {
            '\u{2018}' | '\u{2019}' | '\u{201B}' | '\u{2032}' | '\u{02BC}' | '\u{0060}' => '\'',
            '\u{2010}' | '\u{2011}' | '\u{2012}' | '\u{2013}' | '\u{2212}' => '-',
            c => c,
        })
        .collect()
}

/// Folds the text ([`fold`]), turns punctuation into spaces and splits into words.
/// Hyphens and apostrophes inside words are kept ("t-shirt", "kid's").
pub fn normalize(text: &str) -> Vec<String> {
    let cleaned: String =
        fold(text).chars().map(|c| if c.is_alphanumeric() || c == '-' || c == '\'' { c } else { ' ' }).collect();
    cleaned
        .split_whitespace()
        .map(|w| w.trim_matches(|c| c == '-' || c == '\'').to_string())
        .filter(|w| !w.is_empty())
        .collect()
}

fn starts_with(words: &[String], phrase: &[&str]) -> bool {
    words.len() >= phrase.len() && words.iter().zip(phrase).all(|(w, p)| w == p)
}

fn ends_with(words: &[String], phrase: &[&str]) -> bool {
    words.len() >= phrase.len() && words[words.len() - phrase.len()..].iter().zip(phrase).all(|(w, p)| w == p)
}

fn is_phrase(words: &[String], phrases: &[&[&str]]) -> bool {
    phrases.iter().any(|p| p.len() == words.len() && starts_with(words, p))
}

/// Drops one leading article ("the red cup" → "red cup").
fn strip_article(words: &[String]) -> &[String] {
    match words.first() {
        Some(first) if ARTICLES.contains(&first.as_str()) => &words[1..],
        _ => words,
    }
}

/// Strips filler words from both ends until none is left.
fn strip_fillers(mut words: &[String]) -> &[String] {
    loop {
        let before = words.len();
        if let Some(p) = FILLER_PREFIX.iter().find(|p| starts_with(words, p)) {
            words = &words[p.len()..];
        }
        if let Some(p) = FILLER_SUFFIX.iter().find(|p| ends_with(words, p)) {
            words = &words[..words.len() - p.len()];
        }
        if words.len() == before {
            return words;
        }
    }
}

/// Object names the operator is expected to ask for, used to correct near misses.
#[derive(Debug, Clone, Default)]
pub struct Vocabulary {
    /// Each entry as normalised words, with the original spelling for output.
    entries: Vec<(Vec<String>, String)>,
}

impl Vocabulary {
    /// Builds a vocabulary; entries are normalised ("Red Cup" → "red cup"), empty
    /// entries are skipped.
    pub fn new<S: AsRef<str>>(entries: &[S]) -> Self {
        let entries = entries
            .iter()
            .map(|e| normalize(e.as_ref()))
            .filter(|w| !w.is_empty())
            .map(|w| {
                let joined = w.join(" ");
                (w, joined)
            })
            .collect();
        Vocabulary { entries }
    }

    pub fn is_empty(&self) -> bool {
        self.entries.is_empty()
    }

    /// The entries as normalised strings.
    pub fn entries(&self) -> impl Iterator<Item = &str> {
        self.entries.iter().map(|(_, s)| s.as_str())
    }

    /// Every distinct word of every entry (for a recogniser's dictionary).
    pub fn words(&self) -> Vec<String> {
        let mut words: Vec<String> = self.entries.iter().flat_map(|(w, _)| w.iter().cloned()).collect();
        words.sort();
        words.dedup();
        words
    }

    /// The nearest entry to `object` (normalised words), if one is close enough.
    ///
    /// Same number of words required; each word may differ by a few characters
    /// depending on its length. Returns `Err` with a reason when two entries are
    /// equally close (no guessing between them) and `Ok(None)` when none is close.
    pub fn nearest(&self, object: &[String]) -> Result<Option<&str>, String> {
        let mut best: Option<(usize, &str)> = None;
        let mut tie: Option<&str> = None;
        for (words, name) in &self.entries {
            if words.len() != object.len() {
                continue;
            }
            let mut total = 0;
            let mut close = true;
            for (a, b) in words.iter().zip(object) {
                let d = levenshtein(a, b);
                if d > allowed_distance(a.chars().count().max(b.chars().count())) {
                    close = false;
                    break;
                }
                total += d;
            }
            if !close {
                continue;
            }
            match best {
                Some((d, _)) if d < total => {}
                Some((d, _)) if d == total => tie = Some(name),
                _ => {
                    best = Some((total, name));
                    tie = None;
                }
            }
        }
        match (best, tie) {
            (Some((0, name)), _) => Ok(Some(name)),
            (Some((_, a)), Some(b)) => Err(format!("as close to {a:?} as to {b:?}; say which")),
            (Some((_, name)), None) => Ok(Some(name)),
            (None, _) => Ok(None),
        }
    }
}

/// Character edits tolerated in a word of `len` characters: none for very short
/// words (cup/cap would otherwise swap objects), growing with length.
fn allowed_distance(len: usize) -> usize {
    match len {
        0..=2 => 0,
        3..=5 => 1,
        6..=9 => 2,
        _ => 3,
    }
}

/// Edit distance over characters, counting a swap of two neighbours as one edit
/// (optimal string alignment), since "cpu" for "cup" is one typo, not two.
pub fn levenshtein(a: &str, b: &str) -> usize {
    let a: Vec<char> = a.chars().collect();
    let b: Vec<char> = b.chars().collect();
    let mut d = vec![vec![0usize; b.len() + 1]; a.len() + 1];
    for (i, row) in d.iter_mut().enumerate() {
        row[0] = i;
    }
    for (j, cell) in d[0].iter_mut().enumerate() {
        *cell = j;
    }
    for i in 1..=a.len() {
        for j in 1..=b.len() {
            let cost = usize::from(a[i - 1] != b[j - 1]);
            let mut v = (d[i - 1][j - 1] + cost).min(d[i - 1][j] + 1).min(d[i][j - 1] + 1);
            if i > 1 && j > 1 && a[i - 1] == b[j - 2] && a[i - 2] == b[j - 1] {
                v = v.min(d[i - 2][j - 2] + 1);
            }
            d[i][j] = v;
        }
    }
    d[a.len()][b.len()]
}

/// Word-level edit distance (insertions, deletions, substitutions of whole words);
/// used to score recognisers.
pub fn word_distance(reference: &[String], hypothesis: &[String]) -> usize {
    let mut prev: Vec<usize> = (0..=hypothesis.len()).collect();
    let mut cur = vec![0; hypothesis.len() + 1];
    for i in 1..=reference.len() {
        cur[0] = i;
        for j in 1..=hypothesis.len() {
            let sub = prev[j - 1] + usize::from(reference[i - 1] != hypothesis[j - 1]);
            cur[j] = sub.min(prev[j] + 1).min(cur[j - 1] + 1);
        }
        std::mem::swap(&mut prev, &mut cur);
    }
    prev[hypothesis.len()]
}

/// Parses utterances and object names, correcting toward a vocabulary.
#[derive(Debug, Clone)]
pub struct UtteranceParser {
    vocabulary: Vocabulary,
    /// Refuse objects with no close vocabulary entry (all objects when there is none).
    strict: bool,
}

impl Default for UtteranceParser {
    /// No vocabulary, strict: refuses every object (only stop, status and last pass).
    fn default() -> Self {
        Self::new(Vocabulary::default(), true)
    }
}

/// Applies the guard: `Some` when it decided (a stop or a refusal).
fn guarded(text: &str, words: &[String]) -> Option<Result<ParsedUtterance, CommandError>> {
    match guard::judge(words) {
        Verdict::Stop => Some(Ok(ParsedUtterance { command: Command::Stop, corrected_from: None })),
        Verdict::Refuse(reason) => Some(Err(CommandError::Unrecognized { text: text.to_string(), reason })),
        Verdict::Pass => None,
    }
}

impl UtteranceParser {
    pub fn new(vocabulary: Vocabulary, strict: bool) -> Self {
        UtteranceParser { vocabulary, strict }
    }

    /// From `command.objects` and `command.strict_objects`.
    pub fn from_settings(settings: &super::CommandSettings) -> Self {
        Self::new(Vocabulary::new(&settings.objects), settings.strict_objects)
    }

    pub fn vocabulary(&self) -> &Vocabulary {
        &self.vocabulary
    }

    /// Parses a whole utterance: "grasp the red cup", "stop", "please grab a tennis ball".
    pub fn parse(&self, text: &str) -> Result<ParsedUtterance, CommandError> {
        let refuse = |reason: &str| CommandError::Unrecognized { text: text.to_string(), reason: reason.to_string() };
        let all = normalize(text);
        if all.is_empty() {
            return Err(refuse("it is empty"));
        }
        if let Some(decided) = guarded(text, &all) {
            return decided;
        }
        let words = strip_fillers(&all);
        let simple = |command| Ok(ParsedUtterance { command, corrected_from: None });
        if words.is_empty() {
            return Err(refuse("it has no command, only filler words"));
        }
        if is_phrase(words, STOP_PHRASES) {
            return simple(Command::Stop);
        }
        if is_phrase(words, STATUS_PHRASES) {
            return simple(Command::Status);
        }
        if is_phrase(words, LAST_PHRASES) {
            return simple(Command::Last);
        }
        let Some(verb) = GRASP_VERBS.iter().find(|v| starts_with(words, v)) else {
            // A bare object name ("red cup") only when the vocabulary knows it.
            let bare = strip_article(words);
            if !bare.is_empty() && matches!(self.vocabulary.nearest(bare), Ok(Some(_))) {
                return self.resolve(text, bare);
            }
            return Err(refuse(
                "expected a grasp verb (grasp, grab, pick up, take, get, fetch, hold) and an object, or stop, status, last",
            ));
        };
        let mut object = &words[verb.len()..];
        // "pick the banana up"
        if verb == &["pick"] && object.last().map(String::as_str) == Some("up") {
            object = &object[..object.len() - 1];
        }
        object = strip_article(strip_fillers(object));
        if object.is_empty() {
            return Err(refuse("it names no object after the verb"));
        }
        self.resolve(text, object)
    }

    /// Checks and corrects a bare object name ("red cup"), as sent by `graspd grasp "red cup"`.
    pub fn parse_object(&self, object: &str) -> Result<ParsedUtterance, CommandError> {
        let words = normalize(object);
        if let Some(decided) = guarded(object, &words) {
            return decided;
        }
        let w = strip_article(&words);
        if w.is_empty() {
            return Err(CommandError::Unrecognized {
                text: object.to_string(),
                reason: "the object name is empty".into(),
            });
        }
        self.resolve(object, w)
    }

    fn resolve(&self, text: &str, object: &[String]) -> Result<ParsedUtterance, CommandError> {
        let heard = object.join(" ");
        if object.len() > MAX_OBJECT_WORDS {
            return Err(CommandError::Unrecognized {
                text: text.to_string(),
                reason: format!("the object {heard:?} is longer than {MAX_OBJECT_WORDS} words"),
            });
        }
        if object.iter().any(|w| w.chars().any(|c| c.is_ascii_digit()))
            && object.iter().all(|w| w.chars().all(|c| c.is_ascii_digit()))
        {
            return Err(CommandError::Unrecognized {
                text: text.to_string(),
                reason: "the object is only a number".into(),
            });
        }
        if self.vocabulary.is_empty() && self.strict {
            return Err(CommandError::UnknownObject {
                object: heard,
                reason: "no object vocabulary is configured (commands.objects), and unknown words \
                         are not objects (commands.strict_objects = false allows any name)"
                    .into(),
            });
        }
        if self.vocabulary.is_empty() {
            return Ok(ParsedUtterance { command: Command::Grasp { object: heard }, corrected_from: None });
        }
        match self.vocabulary.nearest(object) {
            Ok(Some(name)) if name == heard => {
                Ok(ParsedUtterance { command: Command::Grasp { object: heard }, corrected_from: None })
            }
            Ok(Some(name)) => {
                log::info!("object {heard:?} corrected to vocabulary entry {name:?}");
                Ok(ParsedUtterance {
                    command: Command::Grasp { object: name.to_string() },
                    corrected_from: Some(heard),
                })
            }
            Ok(None) if self.strict => Err(CommandError::UnknownObject {
                object: heard,
                reason: format!(
                    "not in the configured vocabulary ({})",
                    self.vocabulary.entries().collect::<Vec<_>>().join(", ")
                ),
            }),
            Ok(None) => Ok(ParsedUtterance { command: Command::Grasp { object: heard }, corrected_from: None }),
            Err(reason) => Err(CommandError::UnknownObject { object: heard, reason }),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn grasp(o: &str) -> Command {
        Command::Grasp { object: o.to_string() }
    }

    /// Free object names (`strict_objects = false`, no vocabulary): the grammar alone.
    fn parse(text: &str) -> Result<Command, CommandError> {
        UtteranceParser::new(Vocabulary::default(), false).parse(text).map(|p| p.command)
    }

    #[test]
    fn grasp_phrasings() {
        assert_eq!(parse("grasp the red cup").unwrap(), grasp("red cup"));
        assert_eq!(parse("pick up the banana").unwrap(), grasp("banana"));
        assert_eq!(parse("please grab a tennis ball").unwrap(), grasp("tennis ball"));
        assert_eq!(parse("Pick the banana up, please!").unwrap(), grasp("banana"));
        assert_eq!(parse("Could you take the blue bottle for me?").unwrap(), grasp("blue bottle"));
        assert_eq!(parse("robot, fetch an apple").unwrap(), grasp("apple"));
        assert_eq!(parse("  GRASP   the Red-Cup ").unwrap(), grasp("red-cup"));
    }

    #[test]
    fn compatibility_forms_and_invisible_characters_mean_their_plain_spelling() {
        assert_eq!(normalize("ｓｔｏｐ"), ["stop"]);
        assert_eq!(normalize("ＧＲＡＳＰ the Ｒｅｄ ｃｕｐ"), ["grasp", "the", "red", "cup"]);
        assert_eq!(normalize("st\u{200B}op\u{FEFF}"), ["stop"]);
        assert_eq!(normalize("re\u{00AD}d cup"), ["red", "cup"]);
        assert_eq!(normalize("don\u{2019}t"), ["don't"]);
        assert_eq!(normalize("e\u{2011}stop"), ["e-stop"]);
        assert_eq!(normalize("\u{FB01}sh"), ["fish"]); // the ligature ﬁ
        assert_eq!(normalize("ÉCLAIR"), ["éclair"]); // lowercased beyond ASCII, kept composed
        assert_eq!(parse("ｓｔｏｐ").unwrap(), Command::Stop);
        assert_eq!(parse("ｐｉｃｋ ｕｐ ｔｈｅ ｂａｎａｎａ").unwrap(), grasp("banana"));
        assert!(parse("don\u{2019}t grasp the cup").unwrap_err().to_string().contains("negation"));
    }

    #[test]
    fn other_commands() {
        assert_eq!(parse("stop").unwrap(), Command::Stop);
        assert_eq!(parse("STOP!").unwrap(), Command::Stop);
        assert_eq!(parse("please stop the arm").unwrap(), Command::Stop);
        assert_eq!(parse("emergency stop").unwrap(), Command::Stop);
        assert_eq!(parse("status").unwrap(), Command::Status);
        assert_eq!(parse("what are you doing?").unwrap(), Command::Status);
        assert_eq!(parse("last result").unwrap(), Command::Last);
    }

    #[test]
    fn refusals_say_why() {
        for (text, why) in [
            ("", "empty"),
            ("please", "only filler"),
            ("hello how are you", "expected a grasp verb"),
            ("throw the cup", "expected a grasp verb"),
            ("grasp", "no object"),
            ("pick up the", "no object"),
            ("grab the one two three four five six seven", "longer than"),
            ("grasp 42", "only a number"),
        ] {
            let e = parse(text).unwrap_err().to_string();
            assert!(e.contains(why), "{text:?} gave {e:?}, expected it to mention {why:?}");
        }
    }

    #[test]
    fn vocabulary_correction() {
        let v = Vocabulary::new(&["red cup", "blue cup", "banana", "tennis ball", "Screwdriver"]);
        let p = UtteranceParser::new(v.clone(), false);
        let r = p.parse("grasp the red cpu").unwrap();
        assert_eq!(r.command, grasp("red cup"));
        assert_eq!(r.corrected_from.as_deref(), Some("red cpu"));
        assert_eq!(p.parse("grab a tenis bal").unwrap().command, grasp("tennis ball"));
        assert_eq!(
            p.parse("take the screw driver").unwrap().command,
            grasp("screw driver"),
            "2 words ≠ 1 word: passes through"
        );
        assert_eq!(p.parse("take the scrwdrivr").unwrap().command, grasp("screwdriver"));
        let exact = p.parse_object("Banana").unwrap();
        assert_eq!((exact.command, exact.corrected_from), (grasp("banana"), None));
        // Not close to anything: passes through (non-strict), refused (strict).
        assert_eq!(p.parse("grasp the purple elephant").unwrap().command, grasp("purple elephant"));
        let strict = UtteranceParser::new(v, true);
        let e = strict.parse("grasp the purple elephant").unwrap_err().to_string();
        assert!(e.contains("not in the configured vocabulary") && e.contains("tennis ball"), "{e}");
        // One edit in a 3-letter word is tolerated; in a 2-letter word it is not.
        assert_eq!(strict.parse("grasp the red cap").unwrap().command, grasp("red cup"));
        assert!(strict.parse("grasp the rd cup").is_ok(), "rd→red: 3 letters, one edit");
        let two = UtteranceParser::new(Vocabulary::new(&["tv remote"]), true);
        assert!(two.parse("grasp the tx remote").is_err(), "2-letter words must match exactly");
    }

    #[test]
    fn ambiguous_correction_is_refused() {
        let p = UtteranceParser::new(Vocabulary::new(&["red cup", "red cap"]), false);
        let e = p.parse("grasp the red cip").unwrap_err().to_string();
        assert!(e.contains("as close to"), "{e}");
        assert_eq!(p.parse("grasp the red cap").unwrap().command, grasp("red cap"));
    }

    #[test]
    fn distances() {
        assert_eq!(levenshtein("kitten", "sitting"), 3);
        assert_eq!(levenshtein("", "abc"), 3);
        assert_eq!(levenshtein("cup", "cpu"), 1);
        let w = |s: &str| normalize(s);
        assert_eq!(word_distance(&w("grasp the red cup"), &w("grasp the red cup")), 0);
        assert_eq!(word_distance(&w("grasp the red cup"), &w("grasp red cap")), 2);
        assert_eq!(word_distance(&w("stop"), &w("")), 1);
    }
}
