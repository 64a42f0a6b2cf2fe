//! The fake button: a scripted source of edges in virtual time, for tests and
//! hardware-free runs.
use super::{ButtonSource, Edge, Key};
use crate::command::CommandError;
use std::time::Duration;

/// Replays a script of edges in virtual time: `next_edge` jumps the clock to the
/// next edge if it falls within the timeout, else by the timeout. After the script
/// (plus `tail`), it reports the device closed.
pub struct FakeButton {
    script: std::collections::VecDeque<Edge>,
    now: Duration,
    end: Duration,
}

impl FakeButton {
    /// `edges` as (milliseconds, key, pressed); they must be in time order.
    pub fn new(edges: &[(u64, Key, bool)], tail: Duration) -> Self {
        let script: std::collections::VecDeque<Edge> =
            edges.iter().map(|&(ms, key, pressed)| Edge { at: Duration::from_millis(ms), key, pressed }).collect();
        let end = script.back().map(|e| e.at).unwrap_or_default() + tail;
        FakeButton { script, now: Duration::ZERO, end }
    }
}

impl ButtonSource for FakeButton {
    fn next_edge(&mut self, timeout: Duration) -> Result<Option<Edge>, CommandError> {
        if let Some(e) = self.script.front() {
            if e.at <= self.now + timeout {
                self.now = self.now.max(e.at);
                return Ok(self.script.pop_front());
            }
        }
        if self.script.is_empty() && self.now >= self.end {
            return Err(CommandError::Button {
                device: "fake".into(),
                what: "read".into(),
                reason: "device closed".into(),
            });
        }
        self.now += timeout;
        Ok(None)
    }

    fn now(&self) -> Duration {
        self.now
    }

    fn describe(&self) -> String {
        "fake button".into()
    }
}
