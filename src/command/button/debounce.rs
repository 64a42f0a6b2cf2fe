//! Debouncing: raw, bouncing [`Edge`]s in, clean [`ButtonEvent`]s out, per key.
use super::{ButtonEvent, Edge, Key};
use std::time::Duration;

#[derive(Debug, Clone, Copy, Default)]
struct LineState {
    stable: bool,
    raw: bool,
    last_change: Duration,
}

/// Accepts a change only after the contact has stayed in the new state for the
/// debounce period, so bounces (of either polarity) never reach the state machine.
/// Event times are the time of the change that settled, not of the settling.
#[derive(Debug, Clone)]
pub struct Debouncer {
    period: Duration,
    talk: LineState,
    stop: LineState,
}

impl Debouncer {
    pub fn new(period: Duration) -> Self {
        Debouncer { period, talk: LineState::default(), stop: LineState::default() }
    }

    fn line(&mut self, key: Key) -> &mut LineState {
        match key {
            Key::Talk => &mut self.talk,
            Key::Stop => &mut self.stop,
        }
    }

    /// Feeds a raw edge; returns the events that settled up to its time.
    pub fn feed(&mut self, edge: Edge) -> Vec<ButtonEvent> {
        let mut out = self.settle(edge.at);
        let line = self.line(edge.key);
        if edge.pressed != line.raw {
            line.raw = edge.pressed;
            line.last_change = edge.at;
        }
        out.extend(self.settle(edge.at));
        out
    }

    /// Emits changes that have been stable for the period by `now`.
    pub fn settle(&mut self, now: Duration) -> Vec<ButtonEvent> {
        let mut out = Vec::new();
        for key in [Key::Talk, Key::Stop] {
            let period = self.period;
            let l = self.line(key);
            if l.raw != l.stable && now.saturating_sub(l.last_change) >= period {
                l.stable = l.raw;
                out.push(Edge { at: l.last_change, key, pressed: l.raw });
            }
        }
        out.sort_by_key(|e| e.at);
        out
    }

    /// When a pending change will settle, if one is pending.
    pub fn next_deadline(&self) -> Option<Duration> {
        [self.talk, self.stop].iter().filter(|l| l.raw != l.stable).map(|l| l.last_change + self.period).min()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn ms(m: u64) -> Duration {
        Duration::from_millis(m)
    }

    #[test]
    fn debouncer_swallows_bounces_on_press_and_release() {
        let mut d = Debouncer::new(ms(20));
        let mut out = Vec::new();
        // Press bounces for 6 ms, release bounces for 9 ms.
        for (t, p) in [
            (100, true),
            (102, false),
            (103, true),
            (106, false),
            (106, true),
            (900, false),
            (903, true),
            (905, false),
            (909, true),
            (909, false),
        ] {
            out.extend(d.feed(Edge { at: ms(t), key: Key::Talk, pressed: p }));
        }
        out.extend(d.settle(ms(2000)));
        let got: Vec<(u64, bool)> = out.iter().map(|e| (e.at.as_millis() as u64, e.pressed)).collect();
        assert_eq!(got, vec![(106, true), (909, false)]);
        assert_eq!(d.next_deadline(), None);
    }

    #[test]
    fn debouncer_ignores_glitches_shorter_than_the_period() {
        let mut d = Debouncer::new(ms(20));
        let mut out = d.feed(Edge { at: ms(50), key: Key::Talk, pressed: true });
        out.extend(d.feed(Edge { at: ms(65), key: Key::Talk, pressed: false })); // 15 ms spike
        assert_eq!(d.next_deadline(), None, "back at the stable state: nothing pending");
        out.extend(d.settle(ms(500)));
        assert!(out.is_empty(), "{out:?}");
        // Zero period passes every change straight through.
        let mut d = Debouncer::new(Duration::ZERO);
        assert_eq!(d.feed(Edge { at: ms(1), key: Key::Stop, pressed: true }).len(), 1);
    }
}
