//! The push-to-talk loop: button → microphone → recogniser → parser → daemon.
//!
//! Runs on its own thread and owns the recogniser (PocketSphinx is not thread-safe).
//! A stop (stop key or long press) goes to the daemon at once, even mid-recording.
use super::button::{step, ButtonSource, Debouncer, PttAction, PushToTalk};
use super::protocol::{CommandHandler, Origin, Request, Response};
use super::settings::ButtonSettings;
use super::utterance::{Command, UtteranceParser};
use super::voice::{understand, AudioRecorder, SpeechToText, Transcript};
use super::CommandError;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::Duration;

/// What one press led to, reported to the caller (for logs, a beep, the record).
#[derive(Debug)]
pub enum PttOutcome {
    /// A command went to the daemon.
    Sent { request: Request, response: Response },
    /// The recording was not acted on; `error` says why ("please repeat: ...").
    Refused { transcript: Option<Transcript>, error: String },
    /// The press was too short or was overtaken by a stop.
    Cancelled,
}

/// The parts the loop drives.
pub struct PushToTalkLoop<'a> {
    pub recorder: &'a mut dyn AudioRecorder,
    pub stt: &'a mut dyn SpeechToText,
    pub parser: &'a UtteranceParser,
    pub handler: &'a dyn CommandHandler,
    pub min_confidence: f32,
}

impl PushToTalkLoop<'_> {
    /// Runs until `shutdown` is set (returns Ok) or the button fails (returns its error).
    pub fn run(
        &mut self,
        source: &mut dyn ButtonSource,
        settings: &ButtonSettings,
        shutdown: &AtomicBool,
        mut report: impl FnMut(PttOutcome),
    ) -> Result<(), CommandError> {
        log::info!("push-to-talk: listening on {}", source.describe());
        let mut deb = Debouncer::new(Duration::from_millis(settings.debounce_ms));
        let mut ptt = PushToTalk::new(settings);
        while !shutdown.load(Ordering::SeqCst) {
            let actions = match step(source, &mut deb, &mut ptt, Duration::from_millis(200)) {
                Ok(a) => a,
                Err(e) => {
                    if ptt.is_recording() {
                        self.recorder.cancel();
                    }
                    return Err(e);
                }
            };
            for (_, action) in actions {
                if let Some(outcome) = self.act(action) {
                    report(outcome);
                }
            }
        }
        if ptt.is_recording() {
            self.recorder.cancel();
        }
        Ok(())
    }

    fn act(&mut self, action: PttAction) -> Option<PttOutcome> {
        match action {
            PttAction::StartRecording => {
                if let Err(e) = self.recorder.start() {
                    log::error!("push-to-talk: {e}");
                    return Some(PttOutcome::Refused { transcript: None, error: e.to_string() });
                }
                None
            }
            PttAction::CancelRecording => {
                self.recorder.cancel();
                Some(PttOutcome::Cancelled)
            }
            PttAction::Stop => {
                let request = Request {
                    command: Command::Stop,
                    wait: false,
                    origin: Origin::Button,
                    utterance: None,
                    corrected_from: None,
                };
                let response = self.handler.handle(request.clone());
                Some(PttOutcome::Sent { request, response })
            }
            PttAction::FinishRecording { held } => {
                let pcm = match self.recorder.stop() {
                    Ok(p) => p,
                    Err(e) => return Some(PttOutcome::Refused { transcript: None, error: e.to_string() }),
                };
                log::debug!("push-to-talk: held {} ms, {} samples", held.as_millis(), pcm.len());
                let (transcript, parsed) = understand(self.stt, &pcm, self.parser, self.min_confidence);
                match parsed {
                    Ok(p) => {
                        let t = transcript.expect("a parse implies a transcript");
                        let request = Request {
                            command: p.command,
                            wait: false,
                            origin: Origin::Voice { transcript: t.text.clone(), confidence: t.confidence },
                            utterance: Some(t.text),
                            corrected_from: p.corrected_from,
                        };
                        let response = self.handler.handle(request.clone());
                        Some(PttOutcome::Sent { request, response })
                    }
                    Err(e) => {
                        log::warn!("push-to-talk: {e}");
                        Some(PttOutcome::Refused { transcript, error: e.to_string() })
                    }
                }
            }
        }
    }
}

/// Opens the configured button, microphone and recogniser here (so a bad device
/// or model fails start-up with its reason) and runs the loop on its own thread.
/// `None` when no button is configured. The thread ends when `shutdown` is set
/// (Ok) or the button fails (its error); outcomes are logged.
pub fn spawn_push_to_talk(
    settings: &super::CommandSettings,
    handler: std::sync::Arc<dyn CommandHandler>,
    shutdown: std::sync::Arc<AtomicBool>,
) -> Result<Option<std::thread::JoinHandle<Result<(), CommandError>>>, CommandError> {
    let Some(mut source) = super::button::open(&settings.button)? else {
        return Ok(None);
    };
    let Some(mut stt) = super::voice::open_engine(settings)? else {
        return Err(CommandError::Engine("a button is configured but voice.engine is \"none\"".into()));
    };
    let mut recorder = super::voice::open_recorder(settings);
    let parser = UtteranceParser::from_settings(settings);
    let button = settings.button.clone();
    let min_confidence = settings.voice.min_confidence;
    let t = std::thread::Builder::new()
        .name("graspd-ptt".into())
        .spawn(move || {
            PushToTalkLoop {
                recorder: &mut recorder,
                stt: stt.as_mut(),
                parser: &parser,
                handler: handler.as_ref(),
                min_confidence,
            }
            .run(source.as_mut(), &button, &shutdown, |o| match o {
                PttOutcome::Sent { request, response } => {
                    log::info!("push-to-talk: {:?} → {}", request.command, response.to_line().trim_end())
                }
                PttOutcome::Refused { error, .. } => log::warn!("push-to-talk: {error}"),
                PttOutcome::Cancelled => log::debug!("push-to-talk: cancelled"),
            })
        })
        .map_err(|e| CommandError::Engine(format!("cannot start the push-to-talk thread: {e}")))?;
    Ok(Some(t))
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::command::button::{FakeButton, Key};
    use crate::command::utterance::Vocabulary;
    use crate::command::voice::{FakeRecorder, FakeSpeech};
    use std::sync::Mutex;

    #[derive(Default)]
    struct Recorder(Mutex<Vec<Command>>);
    impl CommandHandler for Recorder {
        fn handle(&self, r: Request) -> Response {
            self.0.lock().unwrap().push(r.command);
            Response::ok(Some(self.0.lock().unwrap().len() as u64))
        }
    }

    #[test]
    fn no_button_means_no_thread_and_a_bad_device_fails_start_up() {
        let h: std::sync::Arc<dyn CommandHandler> = std::sync::Arc::new(Recorder::default());
        let stop = std::sync::Arc::new(AtomicBool::new(false));
        let s = crate::command::CommandSettings::default();
        assert!(spawn_push_to_talk(&s, h.clone(), stop.clone()).unwrap().is_none());
        let mut s = crate::command::CommandSettings { objects: vec!["cup".into()], ..Default::default() };
        s.button.kind = crate::command::ButtonKind::Evdev;
        s.button.device = "/dev/input/graspd-missing".into();
        let e = spawn_push_to_talk(&s, h, stop).err().unwrap().to_string();
        assert!(e.contains("/dev/input/graspd-missing"), "{e}");
    }

    #[test]
    fn presses_become_commands_and_refusals() {
        let settings = ButtonSettings { long_press_ms: 0, ..Default::default() };
        let mut button = FakeButton::new(
            &[
                (1000, Key::Talk, true),
                (2500, Key::Talk, false), // → grasp
                (4000, Key::Talk, true),
                (4050, Key::Talk, false), // too short
                (5000, Key::Talk, true),
                (6000, Key::Talk, false), // unsure → refused
                (7000, Key::Talk, true),
                (7500, Key::Stop, true),
                (7600, Key::Stop, false),
                (8000, Key::Talk, false),
            ],
            Duration::from_secs(1),
        );
        let mut rec = FakeRecorder::new(vec![vec![1; 24000], vec![2; 16000]]);
        let mut stt = FakeSpeech::new(&[("please grab a tennis ball", 0.9), ("grasp the red cup", 0.05)]);
        let parser = UtteranceParser::new(Vocabulary::new(&["tennis ball", "red cup"]), true);
        let handler = Recorder::default();
        let mut outcomes = Vec::new();
        let err = PushToTalkLoop {
            recorder: &mut rec,
            stt: &mut stt,
            parser: &parser,
            handler: &handler,
            min_confidence: 0.3,
        }
        .run(&mut button, &settings, &AtomicBool::new(false), |o| outcomes.push(o))
        .unwrap_err();
        assert!(err.to_string().contains("device closed"));
        assert_eq!(*handler.0.lock().unwrap(), vec![Command::Grasp { object: "tennis ball".into() }, Command::Stop]);
        assert_eq!(stt.heard, vec![24000, 16000]);
        assert_eq!((rec.starts, rec.cancels), (4, 2));
        let kinds: Vec<String> = outcomes
            .iter()
            .map(|o| match o {
                PttOutcome::Sent { request, .. } => format!("sent {}", request.command.name()),
                PttOutcome::Refused { error, .. } => format!("refused {}", &error[..13]),
                PttOutcome::Cancelled => "cancelled".into(),
            })
            .collect();
        assert_eq!(kinds, ["sent grasp", "cancelled", "refused please repeat", "cancelled", "sent stop"]);
    }
}
