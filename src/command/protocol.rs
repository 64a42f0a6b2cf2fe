//! The control protocol: one JSON object per line each way.
//!
//! Requests:
//! ```text
//! {"cmd":"grasp","object":"red cup"}            {"cmd":"grasp","utterance":"grasp the red cup","wait":true}
//! {"cmd":"stop"}   {"cmd":"status"}   {"cmd":"last"}          (+ "token":"…" over TCP)
//! ```
//! Responses: `{"ok":true,"id":7,...}` or `{"ok":false,"error":"..."}`, with whatever
//! further fields the daemon adds (state, result record, the running id when busy).
//!
//! The daemon sees only [`Request`]s (already parsed, object corrected) through the
//! [`CommandHandler`] trait, from the socket, the button and voice alike.
use super::utterance::{Command, UtteranceParser};
use super::CommandError;
use crossbeam_channel::{Receiver, Sender};
use serde::{Deserialize, Serialize};
use serde_json::{Map, Value};

/// A request as it travels on the wire.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct WireRequest {
    pub cmd: String,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub object: Option<String>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub utterance: Option<String>,
    /// Answer only when the command has finished (grasp), instead of when accepted.
    #[serde(default, skip_serializing_if = "std::ops::Not::not")]
    pub wait: bool,
    /// Required over TCP, ignored on the Unix socket (file permissions guard that).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub token: Option<String>,
}

impl WireRequest {
    pub fn simple(cmd: &str) -> Self {
        WireRequest { cmd: cmd.into(), ..Default::default() }
    }

    pub fn grasp_object(object: &str, wait: bool) -> Self {
        WireRequest { cmd: "grasp".into(), object: Some(object.into()), wait, ..Default::default() }
    }

    pub fn grasp_utterance(utterance: &str, wait: bool) -> Self {
        WireRequest { cmd: "grasp".into(), utterance: Some(utterance.into()), wait, ..Default::default() }
    }

    /// What `graspd grasp TEXT` sends: always an utterance, so the daemon's parser
    /// (its guard, grammar and vocabulary) decides what the text is. A bare object
    /// name ("red cup") is an utterance the vocabulary accepts.
    pub fn from_cli_text(text: &str, wait: bool) -> Self {
        Self::grasp_utterance(text, wait)
    }

    /// Parses one request line.
    pub fn from_line(line: &str) -> Result<Self, CommandError> {
        serde_json::from_str(line).map_err(|e| CommandError::BadRequest(format!("not a request object: {e}")))
    }
}

/// Where a request came from (for logs and the result record).
#[derive(Debug, Clone, PartialEq, Serialize)]
#[serde(tag = "kind", rename_all = "lowercase")]
pub enum Origin {
    /// The Unix control socket, with the peer's credentials (SO_PEERCRED) for the record.
    Socket { uid: Option<u32>, pid: Option<i32> },
    /// The TCP listener, with the peer address.
    Tcp { peer: String },
    /// Push-to-talk voice, with what was heard.
    Voice { transcript: String, confidence: f32 },
    /// The stop button (or a long press of push-to-talk).
    Button,
}

/// A parsed, checked request for the daemon.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Request {
    pub command: Command,
    /// Reply only when the command has finished.
    pub wait: bool,
    pub origin: Origin,
    /// The text the command was parsed from, when there was one.
    pub utterance: Option<String>,
    /// The object as given, when vocabulary correction changed it.
    pub corrected_from: Option<String>,
}

impl Request {
    /// Turns a wire request into a typed one. `grasp` needs exactly one of `object`
    /// and `utterance`; an utterance decides the command itself (so "stop" spoken or
    /// typed into a grasp request still stops).
    pub fn from_wire(w: &WireRequest, parser: &UtteranceParser, origin: Origin) -> Result<Request, CommandError> {
        let plain = |command, w: &WireRequest| -> Result<Request, CommandError> {
            if w.object.is_some() || w.utterance.is_some() {
                return Err(CommandError::BadRequest(format!("{:?} takes no object or utterance", w.cmd)));
            }
            Ok(Request { command, wait: w.wait, origin: origin.clone(), utterance: None, corrected_from: None })
        };
        // The keyword folded as a text is ("ＳＴＯＰ" is "stop"), so no client's keyboard keeps a stop out.
        match super::utterance::fold(&w.cmd).trim() {
            "stop" => plain(Command::Stop, w),
            "status" => plain(Command::Status, w),
            "last" => plain(Command::Last, w),
            "grasp" => {
                let (parsed, utterance) = match (&w.object, &w.utterance) {
                    (Some(o), None) => (parser.parse_object(o)?, None),
                    (None, Some(u)) => (parser.parse(u)?, Some(u.clone())),
                    (Some(_), Some(_)) => {
                        return Err(CommandError::BadRequest(
                            "grasp takes \"object\" or \"utterance\", not both".into(),
                        ))
                    }
                    (None, None) => {
                        return Err(CommandError::BadRequest("grasp needs \"object\" or \"utterance\"".into()))
                    }
                };
                Ok(Request {
                    command: parsed.command,
                    wait: w.wait,
                    origin: origin.clone(),
                    utterance,
                    corrected_from: parsed.corrected_from,
                })
            }
            other => {
                Err(CommandError::BadRequest(format!("unknown cmd {other:?}; expected grasp, stop, status or last")))
            }
        }
    }
}

/// A reply: `ok`, an `id` when a command was accepted, an `error` when not, plus
/// any fields the daemon adds.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Response {
    pub ok: bool,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub id: Option<u64>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub error: Option<String>,
    #[serde(flatten)]
    pub fields: Map<String, Value>,
}

impl Response {
    pub fn ok(id: Option<u64>) -> Self {
        Response { ok: true, id, error: None, fields: Map::new() }
    }

    pub fn error(message: impl Into<String>) -> Self {
        Response { ok: false, id: None, error: Some(message.into()), fields: Map::new() }
    }

    /// Adds a field (`"state"`, `"result"`, `"running_id"`, ...).
    pub fn with(mut self, key: &str, value: impl Serialize) -> Self {
        let v = serde_json::to_value(value).unwrap_or_else(|e| Value::String(format!("unserialisable: {e}")));
        self.fields.insert(key.to_string(), v);
        self
    }

    /// One line of JSON, newline-terminated.
    pub fn to_line(&self) -> String {
        let mut s = serde_json::to_string(self).unwrap_or_else(|e| {
            format!("{{\"ok\":false,\"error\":{}}}", Value::String(format!("response not serialisable: {e}")))
        });
        s.push('\n');
        s
    }

    /// Human-readable one-liner for the CLI.
    pub fn to_human(&self) -> String {
        let mut out = if self.ok { "ok".to_string() } else { "refused".to_string() };
        if let Some(id) = self.id {
            out.push_str(&format!(" #{id}"));
        }
        if let Some(e) = &self.error {
            out.push_str(&format!(": {e}"));
        }
        for (k, v) in &self.fields {
            match v {
                Value::String(s) => out.push_str(&format!("\n  {k}: {s}")),
                other => out.push_str(&format!("\n  {k}: {other}")),
            }
        }
        out
    }
}

/// The daemon's side: answers one request. Called from one thread per client
/// connection, so a blocking `wait` reply does not hold up a `stop` from another.
pub trait CommandHandler: Send + Sync {
    fn handle(&self, request: Request) -> Response;
}

/// A request with the channel its reply goes back on.
#[derive(Debug)]
pub struct Envelope {
    pub request: Request,
    pub reply: Sender<Response>,
}

/// A [`CommandHandler`] that forwards requests over a crossbeam channel, for a
/// daemon that wants commands as messages in its own loop.
#[derive(Debug, Clone)]
pub struct ChannelHandler {
    tx: Sender<Envelope>,
}

impl ChannelHandler {
    /// A handler and the receiving end; `capacity` bounds requests in flight.
    pub fn new(capacity: usize) -> (ChannelHandler, Receiver<Envelope>) {
        let (tx, rx) = crossbeam_channel::bounded(capacity);
        (ChannelHandler { tx }, rx)
    }
}

impl CommandHandler for ChannelHandler {
    fn handle(&self, request: Request) -> Response {
        let (reply, answer) = crossbeam_channel::bounded(1);
        if self.tx.send(Envelope { request, reply }).is_err() {
            return Response::error(CommandError::HandlerGone.to_string());
        }
        answer.recv().unwrap_or_else(|_| Response::error("the daemon dropped the request without answering"))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::command::utterance::Vocabulary;

    fn req(line: &str) -> Result<Request, CommandError> {
        let p = UtteranceParser::new(Vocabulary::new(&["red cup", "banana"]), false);
        Request::from_wire(&WireRequest::from_line(line)?, &p, Origin::Socket { uid: None, pid: None })
    }

    #[test]
    fn requests_parse() {
        let r = req(r#"{"cmd":"grasp","object":"red cpu","wait":true}"#).unwrap();
        assert_eq!(r.command, Command::Grasp { object: "red cup".into() });
        assert!(r.wait);
        assert_eq!(r.corrected_from.as_deref(), Some("red cpu"));
        let r = req(r#"{"cmd":"grasp","utterance":"please pick up the banana"}"#).unwrap();
        assert_eq!(r.command, Command::Grasp { object: "banana".into() });
        assert_eq!(r.utterance.as_deref(), Some("please pick up the banana"));
        assert_eq!(req(r#"{"cmd":"grasp","utterance":"stop"}"#).unwrap().command, Command::Stop);
        assert_eq!(req(r#"{"cmd":"stop"}"#).unwrap().command, Command::Stop);
        assert_eq!(req(r#"{"cmd":"ＳＴＯＰ"}"#).unwrap().command, Command::Stop);
        assert_eq!(req(r#"{"cmd":"grasp","utterance":"ｓｔｏｐ"}"#).unwrap().command, Command::Stop);
        assert_eq!(req(r#"{"cmd":"status"}"#).unwrap().command, Command::Status);
        assert_eq!(req(r#"{"cmd":"last","token":"x"}"#).unwrap().command, Command::Last);
    }

    #[test]
    fn bad_requests_say_why() {
        for (line, why) in [
            ("not json", "not a request object"),
            (r#"{"cmd":"grasp"}"#, "needs \"object\" or \"utterance\""),
            (r#"{"cmd":"grasp","object":"a","utterance":"b"}"#, "not both"),
            (r#"{"cmd":"dance"}"#, "unknown cmd"),
            (r#"{"cmd":"stop","object":"cup"}"#, "takes no object"),
            (r#"{"cmd":"grasp","object":"cup","speed":3}"#, "unknown field"),
            (r#"{"cmd":"grasp","utterance":"hello there"}"#, "expected a grasp verb"),
            (r#"[1,2]"#, "not a request object"),
        ] {
            let e = req(line).unwrap_err().to_string();
            assert!(e.contains(why), "{line}: {e}");
        }
    }

    /// The CLI used to send text it could not parse as `object`, past the utterance
    /// checks ("STOP STOP" became a grasp of "stop stop"). Now the daemon parses it
    /// (this assertion replaces one that encoded the bug: "red cup" sent as `object`).
    #[test]
    fn cli_text_goes_through_the_daemons_utterance_checks() {
        let through = |text: &str| {
            let line = serde_json::to_string(&WireRequest::from_cli_text(text, false)).unwrap();
            req(&line).map(|r| r.command)
        };
        let w = WireRequest::from_cli_text("red cup", false);
        assert_eq!((w.object, w.utterance.as_deref()), (None, Some("red cup")));
        assert_eq!(through("red cup").unwrap(), Command::Grasp { object: "red cup".into() });
        assert_eq!(through("pick up the banana").unwrap(), Command::Grasp { object: "banana".into() });
        assert_eq!(through("STOP STOP").unwrap(), Command::Stop);
        for text in ["do not stop", "grasp stop", "no", "wait", "purple elephant"] {
            assert!(through(text).is_err(), "{text:?}");
        }
        // The `object` field is guarded too.
        assert_eq!(req(r#"{"cmd":"grasp","object":"STOP STOP"}"#).unwrap().command, Command::Stop);
        assert!(req(r#"{"cmd":"grasp","object":"don't stop"}"#).is_err());
    }

    #[test]
    fn responses_round_trip() {
        let r = Response::ok(Some(7)).with("state", "running");
        let line = r.to_line();
        assert_eq!(line, "{\"ok\":true,\"id\":7,\"state\":\"running\"}\n");
        let back: Response = serde_json::from_str(&line).unwrap();
        assert_eq!(back, r);
        assert_eq!(
            Response::error("busy").with("running_id", 3).to_line(),
            "{\"ok\":false,\"error\":\"busy\",\"running_id\":3}\n"
        );
        assert!(Response::error("busy").to_human().starts_with("refused: busy"));
    }

    #[test]
    fn channel_handler_forwards_and_reports_a_gone_daemon() {
        let (h, rx) = ChannelHandler::new(4);
        let t = std::thread::spawn(move || {
            let env = rx.recv().unwrap();
            assert_eq!(env.request.command, Command::Stop);
            env.reply.send(Response::ok(Some(1))).unwrap();
            // rx dropped here
        });
        let stop = Request {
            command: Command::Stop,
            wait: false,
            origin: Origin::Socket { uid: None, pid: None },
            utterance: None,
            corrected_from: None,
        };
        assert_eq!(h.handle(stop.clone()), Response::ok(Some(1)));
        t.join().unwrap();
        let r = h.handle(stop);
        assert!(!r.ok && r.error.unwrap().contains("not answering"));
    }
}
