//! [`KortexError`], what a Kortex call can fail with, and the names of the arm's error
//! and sub-error codes (a server error is built from an error frame here).

use prost::Message;
use thiserror::Error;

use crate::arm::kortex::codec::{CodecError, KortexFrame};
use crate::arm::kortex::proto::{ErrorCodes, ErrorMsg, SubErrorCodes};

#[derive(Debug, Error)]
pub enum KortexError {
    #[error("cannot resolve arm address {addr}: {reason}")]
    Resolve { addr: String, reason: String },
    #[error("cannot connect to the arm at {addr} within {timeout_ms} ms: {source}")]
    Connect {
        addr: String,
        timeout_ms: u128,
        #[source]
        source: std::io::Error,
    },
    #[error("{call} refused by the arm: {code_name} ({code}) / {sub_name} ({sub_code}): {text}")]
    Server { call: &'static str, code: u32, code_name: String, sub_code: u32, sub_name: String, text: String },
    #[error("{call}: no reply within {timeout_ms} ms")]
    Timeout { call: &'static str, timeout_ms: u128 },
    #[error("{call}: connection to the arm lost ({reason}); the command was not re-sent")]
    ConnectionLost { call: &'static str, reason: String },
    #[error("{call}: could not send the request: {source}")]
    Send {
        call: &'static str,
        #[source]
        source: std::io::Error,
    },
    #[error("{call}: reply is not a valid {expected}: {source}")]
    BadReply {
        call: &'static str,
        expected: &'static str,
        #[source]
        source: prost::DecodeError,
    },
    #[error("frame encoding failed: {0}")]
    Codec(#[from] CodecError),
    #[error("all 65536 message ids are waiting for replies")]
    NoFreeMessageId,
    #[error("the client was closed")]
    Closed,
    #[error("no {kind} action named {name:?} on the arm (found: {available:?})")]
    ActionNotFound { name: String, kind: &'static str, available: Vec<String> },
    #[error("invalid argument: {0}")]
    InvalidArgument(String),
    #[error("notification subscription {handle} was ended by Unsubscribe")]
    SubscriptionEnded { handle: u32 },
    #[error("{call}: interrupted by stop")]
    Interrupted { call: &'static str },
}

impl KortexError {
    /// Builds a typed server error from an error response (§2.5): codes from
    /// the `Error` payload, falling back to the header fields.
    pub(super) fn from_error_frame(call: &'static str, f: &KortexFrame) -> Self {
        let (code, sub_code, text) = match ErrorMsg::decode(&f.payload[..]) {
            Ok(e) if e.error_code != 0 => (e.error_code as u32, e.error_sub_code, e.error_sub_string),
            _ => (
                u32::from(f.frame_info.error_code),
                u32::from(f.frame_info.sub_error_code),
                "error details were not received from the arm".to_owned(),
            ),
        };
        Self::Server {
            call,
            code,
            code_name: error_code_name(code),
            sub_code,
            sub_name: sub_error_name(sub_code),
            text,
        }
    }

    /// True if this is a server error with the given sub-code.
    pub fn is_sub_code(&self, sub: SubErrorCodes) -> bool {
        matches!(self, Self::Server { sub_code, .. } if *sub_code == sub as u32)
    }
}

pub fn error_code_name(code: u32) -> String {
    ErrorCodes::try_from(code as i32).map(|c| c.as_str_name().to_owned()).unwrap_or_else(|_| format!("ERROR_{code}"))
}

pub fn sub_error_name(code: u32) -> String {
    SubErrorCodes::try_from(code as i32)
        .map(|c| c.as_str_name().to_owned())
        .unwrap_or_else(|_| format!("SUB_ERROR_{code}"))
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::arm::kortex::uids;

    #[test]
    fn error_frames_become_typed_server_errors() {
        let req = KortexFrame::request(7, 3, uids::EXECUTE_ACTION, vec![]);
        let f = KortexFrame::error_response_to(&req, 7, 3, 22, "robot in fault");
        match KortexError::from_error_frame("ExecuteAction", &f) {
            KortexError::Server { code, code_name, sub_code, sub_name, text, .. } => {
                assert_eq!((code, sub_code), (3, 22));
                assert_eq!(code_name, "ERROR_DEVICE");
                assert_eq!(sub_name, "ROBOT_IN_FAULT");
                assert_eq!(text, "robot in fault");
            }
            other => panic!("unexpected {other:?}"),
        }
        // Header-only error (no Error payload): fall back to the header fields.
        let mut bare = KortexFrame::response_to(&req, 7, vec![]);
        bare.frame_info.error_code = 1;
        bare.frame_info.sub_error_code = 5;
        assert!(KortexError::from_error_frame("X", &bare).is_sub_code(SubErrorCodes::UnsupportedMethod));
    }
}
