//! Push-to-talk buttons: raw edges from a device, a debouncer, and the
//! press/hold/release state machine.
//!
//! The layers are separate so the logic can be tested without hardware:
//! [`ButtonSource`] (evdev key, GPIO line, or [`FakeButton`]) yields raw [`Edge`]s
//! stamped on CLOCK_MONOTONIC; [`Debouncer`] turns a bouncing contact into clean
//! [`ButtonEvent`]s; [`PushToTalk`] turns those into [`PttAction`]s (start recording,
//! finish, cancel, stop).
//!
//! Files: `evdev.rs` ([`EvdevButton`]), `gpio.rs` ([`GpioButton`]), `fake.rs`
//! ([`FakeButton`]), `debounce.rs` ([`Debouncer`]), `push_to_talk.rs` ([`PushToTalk`],
//! [`PttAction`]), `drive.rs` ([`step`], [`drive()`]: source → debouncer → state machine).
mod debounce;
mod drive;
mod evdev;
mod fake;
mod gpio;
mod push_to_talk;

pub use debounce::Debouncer;
pub use drive::{drive, step};
pub use evdev::{encode_input_event, EvdevButton, EV_KEY, INPUT_EVENT_SIZE};
pub use fake::FakeButton;
pub use gpio::GpioButton;
pub use push_to_talk::{PttAction, PushToTalk};

use super::settings::{ButtonKind, ButtonSettings};
use super::CommandError;
use std::time::Duration;

/// Which button.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum Key {
    /// Push-to-talk.
    Talk,
    /// Stop the arm.
    Stop,
}

/// A raw contact change, as the device reported it (may bounce).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Edge {
    /// CLOCK_MONOTONIC time of the change.
    pub at: Duration,
    pub key: Key,
    pub pressed: bool,
}

/// A debounced press or release.
pub type ButtonEvent = Edge;

/// A source of raw button edges.
pub trait ButtonSource: Send {
    /// The next edge, or `None` if none came within `timeout`.
    fn next_edge(&mut self, timeout: Duration) -> Result<Option<Edge>, CommandError>;
    /// The current time on the clock the edges are stamped with.
    fn now(&self) -> Duration;
    /// Human-readable name for logs.
    fn describe(&self) -> String;
}

/// Opens the configured button, or `None` for `kind = "none"`.
pub fn open(settings: &ButtonSettings) -> Result<Option<Box<dyn ButtonSource>>, CommandError> {
    Ok(match settings.kind {
        ButtonKind::None => None,
        ButtonKind::Evdev => Some(Box::new(EvdevButton::open(
            &settings.device,
            settings.key_code,
            settings.stop_key_code,
            settings.grab,
        )?)),
        ButtonKind::Gpio => Some(Box::new(GpioButton::open(
            &settings.device,
            settings.key_code,
            settings.stop_key_code,
            settings.active_low,
        )?)),
    })
}
