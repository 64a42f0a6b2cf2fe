//! The push-to-talk state machine: debounced events and the time in, [`PttAction`]s
//! out (start recording, finish, cancel, stop; long press and the recording limit).
use super::{ButtonEvent, Key};
use crate::command::settings::ButtonSettings;
use std::time::Duration;

/// What the push-to-talk logic asks its driver to do.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum PttAction {
    /// Talk pressed: start capturing audio.
    StartRecording,
    /// Talk released (or held to the recording limit): stop, transcribe, run.
    FinishRecording { held: Duration },
    /// Drop the recording (press too short, or a stop came in).
    CancelRecording,
    /// Stop the arm now.
    Stop,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum PttState {
    Idle,
    Recording {
        since: Duration,
    },
    /// Recording finished or cancelled while the key is still down: wait for release.
    WaitRelease,
}

/// The press/hold/release state machine, fed debounced events and the time.
#[derive(Debug, Clone)]
pub struct PushToTalk {
    state: PttState,
    min_press: Duration,
    long_press: Option<Duration>,
    max_record: Duration,
}

impl PushToTalk {
    pub fn new(settings: &ButtonSettings) -> Self {
        PushToTalk {
            state: PttState::Idle,
            min_press: Duration::from_millis(settings.min_press_ms),
            long_press: (settings.long_press_ms > 0).then(|| Duration::from_millis(settings.long_press_ms)),
            max_record: Duration::from_millis(settings.max_record_ms),
        }
    }

    pub fn is_recording(&self) -> bool {
        matches!(self.state, PttState::Recording { .. })
    }

    /// Handles one debounced event.
    pub fn on_event(&mut self, ev: ButtonEvent) -> Vec<PttAction> {
        use PttAction::*;
        match (ev.key, ev.pressed, self.state) {
            (Key::Stop, true, PttState::Recording { .. }) => {
                self.state = PttState::WaitRelease;
                vec![CancelRecording, Stop]
            }
            (Key::Stop, true, _) => vec![Stop],
            (Key::Stop, false, _) => vec![],
            (Key::Talk, true, PttState::Idle) => {
                self.state = PttState::Recording { since: ev.at };
                vec![StartRecording]
            }
            (Key::Talk, true, _) => vec![],
            (Key::Talk, false, PttState::Recording { since }) => {
                self.state = PttState::Idle;
                let held = ev.at.saturating_sub(since);
                if held < self.min_press {
                    vec![CancelRecording]
                } else {
                    vec![FinishRecording { held }]
                }
            }
            (Key::Talk, false, _) => {
                self.state = PttState::Idle;
                vec![]
            }
        }
    }

    /// Handles time passing: long press (stop) and the recording limit.
    pub fn tick(&mut self, now: Duration) -> Vec<PttAction> {
        let PttState::Recording { since } = self.state else {
            return vec![];
        };
        let held = now.saturating_sub(since);
        if let Some(long) = self.long_press {
            if held >= long && long <= self.max_record {
                self.state = PttState::WaitRelease;
                return vec![PttAction::CancelRecording, PttAction::Stop];
            }
        }
        if held >= self.max_record {
            self.state = PttState::WaitRelease;
            return vec![PttAction::FinishRecording { held }];
        }
        vec![]
    }

    /// When `tick` next has something to do.
    pub fn next_deadline(&self) -> Option<Duration> {
        let PttState::Recording { since } = self.state else {
            return None;
        };
        let limit = self.long_press.map_or(self.max_record, |l| l.min(self.max_record));
        Some(since + limit)
    }
}
