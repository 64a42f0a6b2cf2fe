//! The faults the fake arm can inject ([`FakeFault`]): their `--fault` flag syntax, the
//! help text that lists them, and taking the next one that applies from the queue.

use std::time::Duration;

use super::server::Shared;
use super::{lock, FakeError};
use crate::arm::kortex::proto::{ErrorCodes, SubErrorCodes};
use crate::arm::kortex::uids;

/// Faults to inject; each is used once, by the first call it applies to.
#[derive(Debug, Clone, PartialEq)]
pub enum FakeFault {
    /// The next move sends START, then ACTION_ABORT with this sub-code.
    AbortNextMove { sub_code: SubErrorCodes },
    /// The next move is accepted, sends START, then the connection is dropped.
    DropConnectionOnNextMove,
    /// The next move sends START and never ends (for client timeouts).
    StallNextMove,
    /// The next move is accepted and sends START; then the whole arm goes silent:
    /// every later request on every connection is recorded and never answered, and
    /// no notification comes (a hung controller or a half-dead link).
    StallLinkOnNextMove,
    /// The next call of `uid` gets this error reply.
    ErrorReply { uid: u32, code: ErrorCodes, sub_code: SubErrorCodes, text: String },
    /// The next call of `uid` is recorded and never answered.
    NoReply { uid: u32 },
    /// The next call of `uid` is answered after `delay`.
    DelayReply { uid: u32, delay: Duration },
    /// The next reply to `uid` is garbage bytes (bad magic).
    MalformedReply { uid: u32 },
}

impl std::str::FromStr for FakeFault {
    type Err = FakeError;

    /// Flag syntax for `graspd fake-arm --fault …` (uids in hex, 0x optional):
    /// `abort[:SUB]`, `drop`, `stall`, `stall-link`, `error:UID:CODE:SUB[:TEXT]`,
    /// `no-reply:UID`, `delay:UID:MS`, `malformed:UID`.
    fn from_str(s: &str) -> Result<Self, Self::Err> {
        let bad = |reason: &str| FakeError::BadFault { spec: s.to_owned(), reason: reason.to_owned() };
        let parts: Vec<&str> = s.split(':').collect();
        let uid = |i: usize| -> Result<u32, FakeError> {
            let t = parts.get(i).ok_or_else(|| bad("missing function uid"))?;
            u32::from_str_radix(t.trim_start_matches("0x"), 16).map_err(|_| bad("function uid is not hex"))
        };
        let num = |i: usize, what: &str| -> Result<u32, FakeError> {
            parts.get(i).ok_or_else(|| bad(what))?.parse::<u32>().map_err(|_| bad(what))
        };
        let sub = |v: u32| SubErrorCodes::try_from(v as i32).map_err(|_| bad("unknown sub-error code"));
        Ok(match parts[0] {
            "abort" => FakeFault::AbortNextMove {
                sub_code: if parts.len() > 1 { sub(num(1, "sub-code")?)? } else { SubErrorCodes::ControlManualStop },
            },
            "drop" => FakeFault::DropConnectionOnNextMove,
            "stall" => FakeFault::StallNextMove,
            "stall-link" => FakeFault::StallLinkOnNextMove,
            "error" => FakeFault::ErrorReply {
                uid: uid(1)?,
                code: ErrorCodes::try_from(num(2, "error code")? as i32).map_err(|_| bad("unknown error code"))?,
                sub_code: sub(num(3, "sub-code")?)?,
                text: parts.get(4..).map(|t| t.join(":")).unwrap_or_default(),
            },
            "no-reply" => FakeFault::NoReply { uid: uid(1)? },
            "delay" => {
                FakeFault::DelayReply { uid: uid(1)?, delay: Duration::from_millis(u64::from(num(2, "delay in ms")?)) }
            }
            "malformed" => FakeFault::MalformedReply { uid: uid(1)? },
            _ => {
                return Err(bad(
                    "unknown fault kind (abort, drop, stall, stall-link, error, no-reply, delay, malformed)",
                ))
            }
        })
    }
}

/// The `--fault` kinds and the ids they take, for `graspd fake-arm --help`.
pub fn fault_help() -> String {
    let mut out = String::from(
        "Faults (--fault, repeatable; each is used once, by the first call it applies to):\n\
         \x20 abort[:SUB]               the next move sends START, then ABORT with sub-error SUB (default 55, CONTROL_MANUAL_STOP)\n\
         \x20 drop                      the next move sends START, then the connection is dropped\n\
         \x20 stall                     the next move sends START and never ends\n\
         \x20 error:UID:CODE:SUB[:TEXT] the next call of UID gets an error reply\n\
         \x20 no-reply:UID              the next call of UID is never answered\n\
         \x20 delay:UID:MS              the next call of UID is answered MS milliseconds late\n\
         \x20 malformed:UID             the next reply to UID is garbage (bad magic)\n\
         \nFunction uids (hex, 0x optional):\n",
    );
    for uid in uids::ALL {
        out.push_str(&format!("  {uid:#07x}  {}\n", uids::uid_name(*uid)));
    }
    let codes: Vec<String> =
        (0..=4).filter_map(|v| ErrorCodes::try_from(v).ok().map(|c| format!("{v} {}", c.as_str_name()))).collect();
    out.push_str(&format!("\nError codes (CODE): {}", codes.join(", ")));
    out.push_str("\nSub-error codes (SUB):\n");
    let subs: Vec<String> =
        (0..200).filter_map(|v| SubErrorCodes::try_from(v).ok().map(|c| format!("{v} {}", c.as_str_name()))).collect();
    for row in subs.chunks(4) {
        out.push_str(&format!("  {}\n", row.join(", ")));
    }
    out
}

pub(super) fn take_fault(shared: &Shared, pred: impl Fn(&FakeFault) -> bool) -> Option<FakeFault> {
    let mut q = lock(&shared.faults);
    let i = q.iter().position(pred)?;
    q.remove(i)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn fault_flags_parse() {
        assert_eq!("drop".parse::<FakeFault>().unwrap(), FakeFault::DropConnectionOnNextMove);
        assert_eq!(
            "abort:56".parse::<FakeFault>().unwrap(),
            FakeFault::AbortNextMove { sub_code: SubErrorCodes::ControlOutsideWorkspace }
        );
        assert_eq!(
            "error:0x20030:3:22:robot in fault".parse::<FakeFault>().unwrap(),
            FakeFault::ErrorReply {
                uid: 0x20030,
                code: ErrorCodes::ErrorDevice,
                sub_code: SubErrorCodes::RobotInFault,
                text: "robot in fault".into()
            }
        );
        assert_eq!(
            "delay:200af:150".parse::<FakeFault>().unwrap(),
            FakeFault::DelayReply { uid: 0x200af, delay: Duration::from_millis(150) }
        );
        for bad in ["", "explode", "error:zz:3:22", "abort:9999", "delay:200af"] {
            assert!(bad.parse::<FakeFault>().is_err(), "{bad:?}");
        }
    }
}
