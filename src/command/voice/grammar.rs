//! The recogniser's language: the JSGF grasp grammar for the configured objects (with
//! an optional loop of background words), the words it can produce, and a small
//! pronunciation dictionary cut out of the CMU one.

use std::path::Path;

use crate::command::utterance::Vocabulary;
use crate::command::CommandError;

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
pub(super) const BACKGROUND_WORDS: &[&str] = &[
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
pub(super) fn cut_dictionary(full_dict: &Path, words: &[String]) -> Result<(String, Vec<String>), CommandError> {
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
}
