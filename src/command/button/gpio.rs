//! The GPIO button: one or two lines of a GPIO chip through the character device
//! (uAPI v2, via gpiocdev), both-edge detection with CLOCK_MONOTONIC timestamps.
use super::{ButtonSource, Edge, Key};
use crate::clock::monotonic_now;
use crate::command::CommandError;
use std::path::Path;
use std::time::Duration;

/// A button on a GPIO line through the GPIO character device (uAPI v2).
pub struct GpioButton {
    request: gpiocdev::Request,
    name: String,
    talk: u32,
    stop: Option<u32>,
}

impl GpioButton {
    /// Requests the line(s) as inputs with both-edge detection. `active_low`: the
    /// button pulls the line to ground, so the internal pull-up is enabled.
    pub fn open(chip: &Path, talk: u32, stop: Option<u32>, active_low: bool) -> Result<Self, CommandError> {
        let mut lines = vec![talk];
        lines.extend(stop);
        let mut b = gpiocdev::Request::builder();
        b.on_chip(chip)
            .with_consumer("graspd-ptt")
            .with_lines(&lines)
            .as_input()
            .with_edge_detection(gpiocdev::line::EdgeDetection::BothEdges)
            .with_event_clock(gpiocdev::line::EventClock::Monotonic);
        if active_low {
            b.as_active_low().with_bias(gpiocdev::line::Bias::PullUp);
        }
        let request = b.request().map_err(|e| CommandError::Button {
            device: chip.display().to_string(),
            what: format!("request lines {lines:?}"),
            reason: e.to_string(),
        })?;
        Ok(GpioButton { request, name: chip.display().to_string(), talk, stop })
    }
}

impl ButtonSource for GpioButton {
    fn next_edge(&mut self, timeout: Duration) -> Result<Option<Edge>, CommandError> {
        let err = |what: &str, e: gpiocdev::Error| CommandError::Button {
            device: self.name.clone(),
            what: what.into(),
            reason: e.to_string(),
        };
        if !self.request.wait_edge_event(timeout).map_err(|e| err("wait", e))? {
            return Ok(None);
        }
        let ev = self.request.read_edge_event().map_err(|e| err("read", e))?;
        let key = if ev.offset == self.talk {
            Key::Talk
        } else if Some(ev.offset) == self.stop {
            Key::Stop
        } else {
            return Ok(None);
        };
        Ok(Some(Edge {
            at: Duration::from_nanos(ev.timestamp_ns),
            key,
            pressed: ev.kind == gpiocdev::line::EdgeKind::Rising,
        }))
    }

    fn now(&self) -> Duration {
        monotonic_now()
    }

    fn describe(&self) -> String {
        format!("gpio {} (talk line {}, stop line {:?})", self.name, self.talk, self.stop)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn gpio_open_reports_a_missing_chip() {
        let e = GpioButton::open(Path::new("/dev/gpiochip-none"), 4, None, true).err().unwrap().to_string();
        assert!(e.contains("/dev/gpiochip-none"), "{e}");
    }
}
