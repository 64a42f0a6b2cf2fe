//! `[command]` section of graspd.toml: control socket, vocabulary, button, voice.
use serde::{Deserialize, Deserializer};
use std::net::SocketAddr;
use std::path::PathBuf;

/// What to do with a grasp command that arrives while another one runs.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Deserialize, Default)]
#[serde(rename_all = "lowercase")]
pub enum BusyPolicy {
    /// Answer "busy" with the running command's id.
    #[default]
    Reject,
    /// Queue it behind the running one.
    Queue,
}

/// Where push-to-talk presses come from.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Deserialize, Default)]
#[serde(rename_all = "lowercase")]
pub enum ButtonKind {
    /// No button: text commands only.
    #[default]
    None,
    /// A key of a Linux input device (/dev/input/eventN).
    Evdev,
    /// A GPIO line through the character device (/dev/gpiochipN).
    Gpio,
}

/// The speech-to-text engine.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Deserialize, Default)]
#[serde(rename_all = "lowercase")]
pub enum VoiceEngine {
    /// No voice: button presses are ignored.
    None,
    /// PocketSphinx (Debian libpocketsphinx3) in grammar mode.
    #[default]
    Pocketsphinx,
}

/// `[command.button]`
#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct ButtonSettings {
    pub kind: ButtonKind,
    /// /dev/input/eventN (evdev) or /dev/gpiochipN (gpio).
    pub device: PathBuf,
    /// Push-to-talk key: an evdev key code (e.g. 183 = KEY_F13) or a GPIO line offset.
    pub key_code: u32,
    /// Stop key (evdev code or GPIO offset); `None` = no stop button.
    pub stop_key_code: Option<u32>,
    /// Holding push-to-talk this long means stop; 0 = off.
    pub long_press_ms: u64,
    /// A line must stay still this long before a change counts.
    pub debounce_ms: u64,
    /// Presses shorter than this are ignored (a bump, not a command).
    pub min_press_ms: u64,
    /// Recording is cut after this long even if the button is still held.
    pub max_record_ms: u64,
    /// GPIO only: the button pulls the line to ground (pull-up enabled).
    pub active_low: bool,
    /// evdev only: take the device exclusively (EVIOCGRAB) so the key does not also type.
    pub grab: bool,
}

impl Default for ButtonSettings {
    fn default() -> Self {
        ButtonSettings {
            kind: ButtonKind::None,
            device: PathBuf::from("/dev/input/event0"),
            key_code: 183,            // KEY_F13, what many USB push-to-talk pedals send
            stop_key_code: Some(184), // KEY_F14
            long_press_ms: 0,
            debounce_ms: 20,
            min_press_ms: 150,
            max_record_ms: 8000,
            active_low: true,
            grab: true,
        }
    }
}

/// `[command.voice]`
#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct VoiceSettings {
    pub engine: VoiceEngine,
    /// Model directory: holds the acoustic model `en-us/` and `cmudict-en-us.dict`.
    pub model_path: PathBuf,
    /// Capture rate; the acoustic model is trained on 16 kHz.
    pub sample_rate: u32,
    /// Lowest accepted confidence, 0..1 (see `voice::Transcript::confidence`).
    pub min_confidence: f32,
    /// ALSA capture device for `arecord -D`.
    pub arecord_device: String,
    /// Add a loop of common English words to the grammar so that other speech is
    /// refused instead of forced onto a command. Off by default: on synthetic speech
    /// it rejected every out-of-grammar input but also most commands (53/132 right
    /// vs 120/132 without; benches/command_voice.rs).
    pub reject_other_speech: bool,
}

impl Default for VoiceSettings {
    fn default() -> Self {
        VoiceSettings {
            engine: VoiceEngine::Pocketsphinx,
            model_path: PathBuf::from("/usr/share/pocketsphinx/model/en-us"),
            sample_rate: 16000,
            min_confidence: 0.5,
            arecord_device: "default".into(),
            reject_other_speech: false,
        }
    }
}

/// `[command]`
#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct CommandSettings {
    /// Unix control socket.
    pub socket_path: PathBuf,
    /// Group given to the socket (looked up by name); `None` keeps the daemon's group.
    pub socket_group: Option<String>,
    /// Socket file mode: an integer (`0o660`) or an octal string (`"0660"`).
    #[serde(deserialize_with = "de_mode")]
    pub socket_mode: u32,
    /// Optional TCP listener ("127.0.0.1:7010"); every request must carry the token.
    pub tcp_listen: Option<String>,
    /// File holding the TCP token (first line); required with `tcp_listen`.
    pub tcp_token_file: Option<PathBuf>,
    pub busy_policy: BusyPolicy,
    /// Object names to correct toward ("red cup", "banana"); also the voice grammar.
    /// With `strict_objects`, the only objects that can be grasped. Defaults to
    /// [`DEFAULT_OBJECTS`].
    pub objects: Vec<String>,
    /// Refuse objects not close to any vocabulary entry (with no vocabulary: every
    /// object). On by default: unknown words are not objects.
    pub strict_objects: bool,
    pub button: ButtonSettings,
    pub voice: VoiceSettings,
}

/// The known vocabulary when `objects` is not configured: the shipped cell's objects.
pub const DEFAULT_OBJECTS: &[&str] =
    &["red cup", "cup", "blue box", "green ball", "banana", "tennis ball", "apple", "cutting board"];

impl Default for CommandSettings {
    fn default() -> Self {
        CommandSettings {
            socket_path: PathBuf::from("/run/graspd/control.sock"),
            socket_group: None,
            socket_mode: 0o660,
            tcp_listen: None,
            tcp_token_file: None,
            busy_policy: BusyPolicy::Reject,
            objects: DEFAULT_OBJECTS.iter().map(|o| o.to_string()).collect(),
            strict_objects: true,
            button: ButtonSettings::default(),
            voice: VoiceSettings::default(),
        }
    }
}

fn de_mode<'de, D: Deserializer<'de>>(d: D) -> Result<u32, D::Error> {
    #[derive(Deserialize)]
    #[serde(untagged)]
    enum Mode {
        Int(u32),
        Str(String),
    }
    match Mode::deserialize(d)? {
        Mode::Int(m) => Ok(m),
        Mode::Str(s) => u32::from_str_radix(s.trim_start_matches("0o"), 8)
            .map_err(|_| serde::de::Error::custom(format!("socket_mode {s:?} is not an octal mode like \"0660\""))),
    }
}

impl CommandSettings {
    /// Checks the values; returns (key relative to `[command]`, message) per problem.
    pub fn validate(&self) -> Vec<(String, String)> {
        let mut errs = Vec::new();
        let mut err = |k: &str, m: String| errs.push((k.to_string(), m));
        if !self.socket_path.is_absolute() {
            err("socket_path", format!("{} must be an absolute path", self.socket_path.display()));
        }
        // sun_path is 108 bytes including the NUL; the stop socket adds ".stop".
        if self.socket_path.as_os_str().len() > 102 {
            err(
                "socket_path",
                "longer than 102 bytes: with \".stop\" (the stop socket beside it) it would pass the 107 a Unix socket path may have".into(),
            );
        }
        if self.socket_mode > 0o777 {
            err("socket_mode", format!("{:o} is not a permission mode (at most 0777)", self.socket_mode));
        } else if self.socket_mode & 0o007 != 0 {
            err(
                "socket_mode",
                format!("{:04o} lets every local user command the arm; use 0660 or stricter", self.socket_mode),
            );
        } else if self.socket_mode & 0o600 != 0o600 {
            err(
                "socket_mode",
                format!("{:04o} does not let the daemon's own user read and write it", self.socket_mode),
            );
        }
        if let Some(g) = &self.socket_group {
            if g.is_empty() || g.contains(char::is_whitespace) {
                err("socket_group", format!("{g:?} is not a group name"));
            }
        }
        match (&self.tcp_listen, &self.tcp_token_file) {
            (Some(addr), tok) => {
                if addr.parse::<SocketAddr>().is_err() {
                    err("tcp_listen", format!("{addr:?} is not an address:port like \"127.0.0.1:7010\""));
                }
                if tok.is_none() {
                    err(
                        "tcp_token_file",
                        "required when tcp_listen is set: the TCP listener only accepts requests carrying the token"
                            .into(),
                    );
                }
            }
            (None, Some(_)) => {
                err("tcp_token_file", "set, but tcp_listen is not: the token would never be used".into())
            }
            (None, None) => {}
        }
        for (i, o) in self.objects.iter().enumerate() {
            let words = super::utterance::normalize(o);
            if words.is_empty() {
                err(&format!("objects[{i}]"), format!("{o:?} has no words"));
            } else if super::guard::judge(&words) != super::guard::Verdict::Pass {
                err(
                    &format!("objects[{i}]"),
                    format!("{o:?} holds a stop word, a negation or \"wait\": it can never be grasped"),
                );
            }
        }
        if self.strict_objects && self.objects.is_empty() {
            err("strict_objects", "true, but objects is empty: every grasp would be refused".into());
        }
        let b = &self.button;
        if b.kind != ButtonKind::None {
            if !b.device.is_absolute() {
                err("button.device", format!("{} must be an absolute path", b.device.display()));
            }
            if b.kind == ButtonKind::Evdev && b.key_code > 0x2ff {
                err("button.key_code", format!("{} is above KEY_MAX (767)", b.key_code));
            }
            if b.stop_key_code == Some(b.key_code) {
                err(
                    "button.stop_key_code",
                    "same as key_code: one button cannot be both talk and stop (use long_press_ms)".into(),
                );
            }
            if b.stop_key_code.is_none() && b.long_press_ms == 0 {
                err(
                    "button.stop_key_code",
                    "no stop button and long_press_ms = 0: the button could never stop the arm".into(),
                );
            }
            if b.debounce_ms > 200 {
                err("button.debounce_ms", format!("{} ms would swallow real presses; 5..50 is usual", b.debounce_ms));
            }
            if b.long_press_ms != 0 && b.long_press_ms <= b.min_press_ms {
                err(
                    "button.long_press_ms",
                    format!("{} must be longer than min_press_ms ({})", b.long_press_ms, b.min_press_ms),
                );
            }
            if b.max_record_ms < 500 || b.max_record_ms > 30_000 {
                err("button.max_record_ms", format!("{} is outside 500..30000", b.max_record_ms));
            }
            if self.voice.engine == VoiceEngine::None {
                err(
                    "voice.engine",
                    "none, but a button is configured: presses would record speech nobody decodes".into(),
                );
            }
        }
        let v = &self.voice;
        if v.engine == VoiceEngine::Pocketsphinx {
            if v.sample_rate != 16000 {
                err("voice.sample_rate", format!("{} Hz: the PocketSphinx en-us model needs 16000", v.sample_rate));
            }
            if b.kind != ButtonKind::None && self.objects.is_empty() {
                err("objects", "empty: the voice grammar needs the object names to listen for".into());
            }
        }
        if !(0.0..=1.0).contains(&v.min_confidence) {
            err("voice.min_confidence", format!("{} is outside 0..1", v.min_confidence));
        }
        // Counts and durations: each is a sleep, a timer or a buffer size at run time.
        for (k, val, max) in
            [("button.long_press_ms", b.long_press_ms, 10_000), ("button.min_press_ms", b.min_press_ms, 5_000)]
        {
            if val > max {
                err(k, format!("{val} ms is above the {max} ms this setting allows"));
            }
        }
        if v.arecord_device.is_empty() {
            err("voice.arecord_device", "empty; use \"default\" or an ALSA name like \"plughw:1,0\"".into());
        }
        errs
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn keys(s: &CommandSettings) -> Vec<String> {
        s.validate().into_iter().map(|(k, _)| k).collect()
    }

    #[test]
    fn defaults_are_valid_and_parse_from_empty() {
        let s: CommandSettings = toml::from_str("").unwrap();
        assert_eq!(s.socket_path, PathBuf::from("/run/graspd/control.sock"));
        assert_eq!(s.socket_mode, 0o660);
        assert!(s.validate().is_empty(), "{:?}", s.validate());
    }

    #[test]
    fn full_section_parses() {
        let s: CommandSettings = toml::from_str(
            r#"
            socket_path = "/run/graspd/c.sock"
            socket_group = "graspd"
            socket_mode = "0640"
            tcp_listen = "127.0.0.1:7010"
            tcp_token_file = "/etc/graspd/token"
            busy_policy = "queue"
            objects = ["red cup", "banana"]
            [button]
            kind = "evdev"
            device = "/dev/input/event3"
            key_code = 30
            [voice]
            min_confidence = 0.5
            "#,
        )
        .unwrap();
        assert_eq!(s.socket_mode, 0o640);
        assert_eq!(s.busy_policy, BusyPolicy::Queue);
        assert_eq!(s.button.kind, ButtonKind::Evdev);
        assert!(s.validate().is_empty(), "{:?}", s.validate());
        let s: CommandSettings = toml::from_str("socket_mode = 0o600").unwrap();
        assert_eq!(s.socket_mode, 0o600);
    }

    #[test]
    fn unknown_keys_and_bad_modes_fail_to_parse() {
        assert!(toml::from_str::<CommandSettings>("sokcet_path = \"/x\"").is_err());
        assert!(toml::from_str::<CommandSettings>("socket_mode = \"rw\"").is_err());
        assert!(toml::from_str::<CommandSettings>("[button]\nkind = \"usb\"").is_err());
    }

    #[test]
    fn validate_names_each_bad_key() {
        let mut s = CommandSettings {
            socket_mode: 0o666,
            tcp_listen: Some("localhost".into()),
            objects: vec![],
            ..Default::default()
        };
        s.button.kind = ButtonKind::Gpio;
        s.button.stop_key_code = Some(s.button.key_code);
        s.voice.sample_rate = 44100;
        s.voice.min_confidence = 2.0;
        let k = keys(&s);
        for want in [
            "socket_mode",
            "tcp_listen",
            "tcp_token_file",
            "button.stop_key_code",
            "voice.sample_rate",
            "voice.min_confidence",
            "objects",
        ] {
            assert!(k.iter().any(|x| x == want), "{want} missing from {k:?}");
        }
        let s = CommandSettings {
            socket_path: "rel.sock".into(),
            strict_objects: true,
            objects: vec![],
            ..Default::default()
        };
        assert_eq!(keys(&s), vec!["socket_path", "strict_objects"]);
        let s = CommandSettings { objects: vec!["cup".into(), "no-stop cup".into()], ..Default::default() };
        assert_eq!(keys(&s), vec!["objects[1]"]);
    }
}
