//! Operator commands: text, push-to-talk button, voice.
//!
//! Everything the operator says or types ends up as a [`Request`] carrying a
//! typed [`Command`], handed to the daemon through the [`CommandHandler`] trait:
//!
//! * [`socket`]: the control socket (Unix, optionally token-guarded TCP) speaking the
//!   line-delimited JSON of [`protocol`]; [`client::send`] is the `graspd grasp` client.
//! * [`button`]: push-to-talk from an evdev key or a GPIO line, debounced.
//! * [`voice`]: ALSA capture and offline speech-to-text (PocketSphinx, grammar mode).
//! * [`ptt`]: the push-to-talk loop joining button, microphone, recogniser and parser.
//! * [`utterance`]: "please grab a tennis ball" → `Command::Grasp { object: "tennis ball" }`.
//! * [`guard`]: stop words, negations and "wait", judged before any grammar: a stop or a refusal.
//! * [`stop_socket`]: the datagram socket that serves only stop; [`client`]: `graspd grasp`'s side.
pub mod button;
pub mod client;
pub mod guard;
pub mod protocol;
pub mod ptt;
pub mod settings;
pub mod socket;
pub mod stop_socket;
pub mod utterance;
pub mod voice;

pub use protocol::{ChannelHandler, CommandHandler, Envelope, Origin, Request, Response, WireRequest};
pub use settings::{BusyPolicy, ButtonKind, ButtonSettings, CommandSettings, VoiceEngine, VoiceSettings};
pub use utterance::{Command, ParsedUtterance, UtteranceParser, Vocabulary};

use std::path::PathBuf;

/// Everything that can go wrong in the command module.
#[derive(Debug, thiserror::Error)]
pub enum CommandError {
    /// The text could not be understood as a command.
    #[error("cannot understand {text:?}: {reason}")]
    Unrecognized { text: String, reason: String },

    /// The object is outside the configured vocabulary (strict mode) or ambiguous.
    #[error("unknown object {object:?}: {reason}")]
    UnknownObject { object: String, reason: String },

    /// Speech was recognised too poorly to act on it.
    #[error("please repeat: {reason}")]
    PleaseRepeat { reason: String },

    /// A request line that is not valid protocol JSON.
    #[error("bad request: {0}")]
    BadRequest(String),

    /// The control socket could not be set up.
    #[error("control socket {path}: {what}: {source}")]
    Socket {
        path: String,
        what: String,
        #[source]
        source: std::io::Error,
    },

    /// A client-side failure talking to the daemon.
    #[error("talking to graspd at {target}: {what}: {source}")]
    Client {
        target: String,
        what: String,
        #[source]
        source: std::io::Error,
    },

    /// The daemon answered something that is not a protocol response.
    #[error("graspd at {target} answered garbage: {reason}")]
    BadResponse { target: String, reason: String },

    /// A configured group name does not exist.
    #[error("group {0:?} does not exist (create it, or fix command.socket_group)")]
    NoSuchGroup(String),

    /// The TCP token file is unreadable or empty.
    #[error("token file {path}: {reason}")]
    Token { path: PathBuf, reason: String },

    /// A button device failed.
    #[error("button device {device}: {what}: {reason}")]
    Button { device: String, what: String, reason: String },

    /// Audio capture or WAV reading failed.
    #[error("audio {source_name}: {reason}")]
    Audio { source_name: String, reason: String },

    /// The speech engine could not be loaded or failed.
    #[error("speech engine: {0}")]
    Engine(String),

    /// The daemon's end of a channel handler went away.
    #[error("the daemon is not answering commands (its channel closed)")]
    HandlerGone,
}
