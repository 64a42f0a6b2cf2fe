//! The words that must never become a grasp: stop, halt, e-stop, wait, and negations.
//!
//! Applied to every text before the grammar looks at it, on every path (CLI, socket,
//! voice, `grasp {"object": …}`): a text made only of stop words is a stop; a text
//! that mentions stop with anything else, a negation or a "wait" is refused with the
//! reason. An operator who says "do not stop" or "stop grasping" gets a refusal
//! rather than a guess, because a guess can move the arm.
use super::utterance::levenshtein;

/// What the guard made of a text.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum Verdict {
    /// Only stop words (and harmless company: "the robot", "now", "please").
    Stop,
    /// Must not run: the reason, for the operator.
    Refuse(String),
    /// None of the guarded words: the grammar decides.
    Pass,
}

/// Exact stop words ("e-stop" is normalised to "estop" before the lookup).
const STOP_WORDS: &[&str] = &["stop", "halt", "estop", "abort", "freeze", "cancel", "emergency"];
/// Words that may stand beside a stop word without changing what it means.
const STOP_COMPANY: &[&str] = &[
    "the",
    "a",
    "robot",
    "arm",
    "it",
    "now",
    "moving",
    "motion",
    "movement",
    "everything",
    "all",
    "right",
    "immediately",
    "please",
    "graspd",
    "hey",
    "ok",
    "okay",
];
/// Negations: a command containing one is refused, whatever else it says.
const NEGATIONS: &[&str] =
    &["no", "not", "never", "dont", "don't", "nothing", "none", "nope", "cannot", "nor", "neither", "without"];
/// "Wait" is not a command graspd can carry out safely (it is not a stop).
const WAIT_PHRASES: &[&[&str]] = &[
    &["wait"],
    &["pause"],
    &["hold", "on"],
    &["hang", "on"],
    &["one", "moment"],
    &["just", "a", "moment"],
    &["later"],
];

/// The word with hyphens and apostrophes removed ("e-stop" → "estop").
fn bare(w: &str) -> String {
    w.chars().filter(|c| *c != '-' && *c != '\'').collect()
}

/// A stop word, one typo away from one ("stopp", "sotp"), or a form of one ("stopping").
pub fn is_stop_like(word: &str) -> bool {
    let w = bare(word);
    if STOP_WORDS.contains(&w.as_str()) {
        return true;
    }
    if ["stop", "halt", "estop", "abort"].iter().any(|s| w.starts_with(s)) {
        return true;
    }
    // One typo of "stop" ("stopp", "sotp", also "shop": refused rather than risked),
    // from 4 letters on so that "top" stays a word. "halt" only exactly: its
    // neighbours ("salt", "half") are objects.
    w.chars().count() >= 4 && (levenshtein(&w, "stop") <= 1 || levenshtein(&w, "estop") <= 1)
}

fn is_negation(word: &str) -> bool {
    NEGATIONS.contains(&word) || NEGATIONS.contains(&bare(word).as_str()) || word.ends_with("n't")
}

fn contains_phrase(words: &[String], phrase: &[&str]) -> bool {
    words.windows(phrase.len()).any(|w| w.iter().zip(phrase).all(|(a, b)| a == b))
}

/// Judges normalised words (see [`super::utterance::normalize`]). Hyphenated words
/// are judged by their parts ("no-stop" is "no stop"), except a stop word spelled
/// with a hyphen ("e-stop").
pub fn judge(words: &[String]) -> Verdict {
    let expanded: Vec<String> = words
        .iter()
        .flat_map(|w| {
            if is_stop_like(w) || !w.contains('-') {
                vec![w.clone()]
            } else {
                w.split('-').filter(|p| !p.is_empty()).map(str::to_string).collect()
            }
        })
        .collect();
    judge_words(&expanded)
}

fn judge_words(words: &[String]) -> Verdict {
    if let Some(n) = words.iter().find(|w| is_negation(w)) {
        return Verdict::Refuse(format!(
            "it contains the negation {n:?}; graspd does not guess what a negated command means \
             (say \"stop\" to stop the arm)"
        ));
    }
    if let Some(s) = words.iter().find(|w| is_stop_like(w)) {
        let only_stop = words.iter().all(|w| is_stop_like(w) || STOP_COMPANY.contains(&w.as_str()));
        return if only_stop {
            Verdict::Stop
        } else {
            Verdict::Refuse(format!(
                "it mentions {s:?} together with other words; say \"stop\" alone to stop the arm, \
                 or a grasp without it"
            ))
        };
    }
    if let Some(p) = WAIT_PHRASES.iter().find(|p| contains_phrase(words, p)) {
        return Verdict::Refuse(format!(
            "{:?} is not a command graspd can carry out; say \"stop\" to stop the arm",
            p.join(" ")
        ));
    }
    Verdict::Pass
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::command::utterance::normalize;

    fn v(text: &str) -> Verdict {
        judge(&normalize(text))
    }

    #[test]
    fn stop_words_alone_are_a_stop() {
        for t in [
            "stop",
            "STOP STOP",
            "stopp",
            "Stop the robot",
            "ESTOP",
            "e-stop",
            "E-Stop!",
            "halt",
            "emergency stop",
            "stop it now",
            "please stop the arm",
            "freeze",
            "stopping",
        ] {
            assert_eq!(v(t), Verdict::Stop, "{t:?}");
        }
    }

    #[test]
    fn mixed_negated_and_waiting_texts_are_refused() {
        for (t, why) in [
            ("do not stop", "negation"),
            ("don't stop", "negation"),
            ("dont stop", "negation"),
            ("never grasp the cup", "negation"),
            ("no", "negation"),
            ("grab nothing", "negation"),
            ("grasp the no-stop cup", "negation"),
            ("grasp stop", "together with other words"),
            ("stop grasping", "together with other words"),
            ("halt and grab the cup", "together with other words"),
            ("grasp the stopp", "together with other words"),
            ("wait", "not a command"),
            ("hold on", "not a command"),
            ("grasp the cup later", "not a command"),
        ] {
            match v(t) {
                Verdict::Refuse(r) => assert!(r.contains(why), "{t:?}: {r}"),
                other => panic!("{t:?} gave {other:?}"),
            }
        }
    }

    #[test]
    fn ordinary_grasps_pass() {
        for t in [
            "grasp the red cup",
            "pick up the banana",
            "hold the tennis ball",
            "grab the top box",
            "grab half the apple",
            "pick up the salt",
        ] {
            assert_eq!(v(t), Verdict::Pass, "{t:?}");
        }
    }
}
