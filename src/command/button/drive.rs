//! The driving loop: a [`ButtonSource`] run through a [`Debouncer`] and a
//! [`PushToTalk`], one [`step`] at a time or to the end with [`drive`].
use super::{ButtonSource, Debouncer, PttAction, PushToTalk};
use crate::command::settings::ButtonSettings;
use crate::command::CommandError;
use std::time::Duration;

/// Runs a source through debouncer and state machine until the source ends,
/// collecting (time, action). The push-to-talk driver does the same with actions
/// executed; this form is for tests and `graspd doctor`-style checks.
pub fn drive(
    source: &mut dyn ButtonSource,
    settings: &ButtonSettings,
    max_wait: Duration,
) -> (Vec<(Duration, PttAction)>, CommandError) {
    let mut deb = Debouncer::new(Duration::from_millis(settings.debounce_ms));
    let mut ptt = PushToTalk::new(settings);
    let mut out = Vec::new();
    loop {
        match step(source, &mut deb, &mut ptt, max_wait) {
            Ok(actions) => out.extend(actions),
            Err(e) => return (out, e),
        }
    }
}

/// One round: wait for an edge or the next deadline, then return due actions with
/// the time they happened.
pub fn step(
    source: &mut dyn ButtonSource,
    deb: &mut Debouncer,
    ptt: &mut PushToTalk,
    max_wait: Duration,
) -> Result<Vec<(Duration, PttAction)>, CommandError> {
    let now = source.now();
    let deadline = [deb.next_deadline(), ptt.next_deadline()].into_iter().flatten().min();
    let timeout = deadline.map_or(max_wait, |d| d.saturating_sub(now).min(max_wait));
    let mut out = Vec::new();
    let mut events = match source.next_edge(timeout)? {
        Some(edge) => deb.feed(edge),
        None => Vec::new(),
    };
    let now = source.now();
    events.extend(deb.settle(now));
    for ev in events {
        // A deadline that passed before this event (e.g. the recording limit) fires first.
        out.extend(ptt.tick(ev.at).into_iter().map(|a| (ev.at, a)));
        out.extend(ptt.on_event(ev).into_iter().map(|a| (ev.at, a)));
    }
    out.extend(ptt.tick(now).into_iter().map(|a| (now, a)));
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::command::button::{FakeButton, Key};
    use PttAction::*;

    fn ms(m: u64) -> Duration {
        Duration::from_millis(m)
    }

    fn settings() -> ButtonSettings {
        ButtonSettings {
            debounce_ms: 20,
            min_press_ms: 150,
            long_press_ms: 0,
            max_record_ms: 5000,
            ..Default::default()
        }
    }

    fn run(edges: &[(u64, Key, bool)], s: &ButtonSettings) -> Vec<(u64, PttAction)> {
        let mut src = FakeButton::new(edges, ms(10_000));
        let (actions, end) = drive(&mut src, s, ms(100));
        assert!(end.to_string().contains("device closed"), "{end}");
        actions.into_iter().map(|(t, a)| (t.as_millis() as u64, a)).collect()
    }

    #[test]
    fn press_talk_release_with_bounces() {
        let edges = [
            (1000, Key::Talk, true),
            (1003, Key::Talk, false),
            (1005, Key::Talk, true),
            (2500, Key::Talk, false),
            (2502, Key::Talk, true),
            (2507, Key::Talk, false),
        ];
        assert_eq!(run(&edges, &settings()), vec![(1005, StartRecording), (2507, FinishRecording { held: ms(1502) })]);
    }

    #[test]
    fn short_press_is_cancelled_and_stop_key_stops() {
        let edges = [
            (100, Key::Talk, true),
            (200, Key::Talk, false), // 100 ms < 150 ms
            (1000, Key::Talk, true),
            (1500, Key::Stop, true),
            (1502, Key::Stop, false),
            (1504, Key::Stop, true),
            (1700, Key::Stop, false),
            (2000, Key::Talk, false),
            (3000, Key::Stop, true),
            (3100, Key::Stop, false),
        ];
        assert_eq!(
            run(&edges, &settings()),
            vec![
                (100, StartRecording),
                (200, CancelRecording),
                (1000, StartRecording),
                (1504, CancelRecording),
                (1504, Stop),
                (3000, Stop)
            ]
        );
    }

    #[test]
    fn long_press_means_stop_and_recording_is_capped() {
        let s = ButtonSettings { long_press_ms: 2000, ..settings() };
        assert_eq!(
            run(&[(0, Key::Talk, true), (3000, Key::Talk, false)], &s),
            vec![(0, StartRecording), (2000, CancelRecording), (2000, Stop)]
        );
        let s = ButtonSettings { max_record_ms: 1000, ..settings() };
        assert_eq!(
            run(
                &[(0, Key::Talk, true), (4000, Key::Talk, false), (5000, Key::Talk, true), (5400, Key::Talk, false)],
                &s
            ),
            vec![
                (0, StartRecording),
                (1000, FinishRecording { held: ms(1000) }),
                (5000, StartRecording),
                (5400, FinishRecording { held: ms(400) })
            ]
        );
    }
}
