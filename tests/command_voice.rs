//! Voice end to end: espeak-ng speech → WAV → PocketSphinx (grammar mode) → parser → Command.
//! Needs tests/command/setup-voice.sh (espeak-ng, sox, libpocketsphinx3, pocketsphinx-en-us, alsa-utils).
#[path = "command/speech.rs"]
mod speech;

use graspd::command::button::{FakeButton, Key};
use graspd::command::ptt::{PttOutcome, PushToTalkLoop};
use graspd::command::utterance::{Command, UtteranceParser, Vocabulary};
use graspd::command::voice::{read_wav, understand, Arecord, AudioRecorder, FakeRecorder, PocketSphinx, SpeechToText};
use graspd::command::{ButtonSettings, CommandHandler, CommandSettings, Request, Response};
use std::path::Path;
use std::sync::atomic::AtomicBool;
use std::sync::Mutex;
use std::time::Duration;

const MODEL: &str = "/usr/share/pocketsphinx/model/en-us";

fn engine() -> PocketSphinx {
    PocketSphinx::new(Path::new(MODEL), &Vocabulary::new(speech::OBJECTS), 16000, false)
        .unwrap_or_else(|e| panic!("{e} — run tests/command/setup-voice.sh"))
}

fn parser() -> UtteranceParser {
    UtteranceParser::new(Vocabulary::new(speech::OBJECTS), true)
}

fn expected(s: &str) -> Command {
    match s.split_once(':') {
        Some((_, o)) => Command::Grasp { object: o.into() },
        None if s == "stop" => Command::Stop,
        None => Command::Status,
    }
}

#[test]
fn synthesized_commands_are_understood() {
    let dir = tempfile::tempdir().unwrap();
    let mut stt = engine();
    let parser = parser();
    let mut failures = Vec::new();
    let mut wrong_object = Vec::new();
    let mut n = 0;
    for speed in [140, 175, 210] {
        for (i, (text, want)) in speech::COMMANDS.iter().enumerate() {
            let wav = speech::synthesize(dir.path(), &format!("{speed}-{i}"), text, "en-us", speed);
            let (pcm, rate) = read_wav(&wav).unwrap();
            assert_eq!(rate, 16000);
            let (t, r) = understand(&mut stt, &pcm, &parser, 0.5);
            let t = t.unwrap();
            n += 1;
            match r {
                Ok(p) if p.command == expected(want) => {}
                other => {
                    let line =
                        format!("{text:?} at {speed}: heard {:?} (conf {:.2}) → {other:?}", t.text, t.confidence);
                    if matches!(other, Ok(ref p) if matches!(p.command, Command::Grasp { .. })) {
                        wrong_object.push(line.clone());
                    }
                    failures.push(line);
                }
            }
        }
    }
    // espeak-ng and `sox -D` are deterministic and the decoder adapts its cepstral
    // mean from one utterance to the next, so for this fixed sequence the result is
    // repeatable: 32/33 right at the time of writing ("grasp the screwdriver" at
    // speed 210 is heard as "status"). A grasp of the wrong object is the dangerous
    // error and must not happen at all.
    assert!(wrong_object.is_empty(), "grasps of the wrong object:\n{}", wrong_object.join("\n"));
    assert!(failures.len() <= 2, "{} of {n} wrong:\n{}", failures.len(), failures.join("\n"));
}

#[test]
fn silence_and_noise_are_refused_with_please_repeat() {
    let dir = tempfile::tempdir().unwrap();
    let mut stt = engine();
    for kind in ["silence", "noise"] {
        let (pcm, _) = read_wav(&speech::synth_other(dir.path(), kind, 2.0)).unwrap();
        let (t, r) = understand(&mut stt, &pcm, &parser(), 0.5);
        assert_eq!(t.unwrap().text, "", "{kind}");
        let e = r.unwrap_err().to_string();
        assert!(e.starts_with("please repeat"), "{kind}: {e}");
    }
}

#[test]
fn engine_refuses_words_it_cannot_pronounce() {
    let e = PocketSphinx::new(Path::new(MODEL), &Vocabulary::new(&["red cup", "zyxqv widget"]), 16000, false)
        .err()
        .unwrap()
        .to_string();
    assert!(e.contains("no pronunciation for zyxqv"), "{e}");
    let s = CommandSettings { objects: vec!["banana".into()], ..Default::default() };
    let mut stt = graspd::command::voice::open_engine(&s).unwrap().unwrap();
    assert_eq!(stt.sample_rate(), 16000);
    assert_eq!(stt.transcribe(&[0; 1600]).unwrap().text, "");
}

/// Engines built, used and dropped on several threads at once (as the tests of
/// this file do). sphinxbase's process-wide log file once made this crash: one
/// engine's `ps_init` closed the log another was writing to. Before the fix this
/// test died (SIGSEGV, SIGABRT) or hung in one run of three at this size, and in
/// two of two with 8 threads.
#[test]
fn engines_on_parallel_threads_do_not_interfere() {
    let dir = tempfile::tempdir().unwrap();
    let (pcm, _) = read_wav(&speech::synthesize(dir.path(), "par", "grasp the red cup", "en-us", 160)).unwrap();
    let heard: Vec<Vec<String>> = std::thread::scope(|s| {
        let threads: Vec<_> = (0..4)
            .map(|_| {
                s.spawn(|| {
                    (0..25)
                        .map(|_| {
                            // A fresh engine each round: its start-up is where the
                            // log file was swapped.
                            let mut stt = engine();
                            stt.transcribe(&pcm).unwrap().text
                        })
                        .collect()
                })
            })
            .collect();
        threads.into_iter().map(|t| t.join().unwrap()).collect()
    });
    for texts in heard {
        for t in texts {
            assert_eq!(t, "grasp the red cup");
        }
    }
}

/// arecord through alsa-lib's userspace `file` plugin: the real capture code path
/// with a WAV fixture as the microphone (there is no sound hardware here).
#[test]
fn arecord_captures_through_alsa_and_decodes() {
    let dir = tempfile::tempdir().unwrap();
    let wav = speech::synthesize(dir.path(), "mic", "grasp the red cup", "en-us", 160);
    let (pcm, _) = read_wav(&wav).unwrap();
    let raw = dir.path().join("mic.raw");
    std::fs::write(&raw, pcm.iter().flat_map(|s| s.to_le_bytes()).collect::<Vec<u8>>()).unwrap();
    let conf = dir.path().join("asound.conf");
    std::fs::write(
        &conf,
        format!(
            "</usr/share/alsa/alsa.conf>\npcm.filemic {{\n type file\n slave.pcm \"null\"\n file \"/dev/null\"\n infile \"{}\"\n format \"raw\"\n}}\n",
            raw.display()
        ),
    )
    .unwrap();
    // The file device is not paced in real time, so the cap (4 s) ends the capture.
    let mut mic =
        Arecord::new("filemic", 16000, Duration::from_secs(4)).with_env("ALSA_CONFIG_PATH", conf.to_str().unwrap());
    mic.start().unwrap();
    std::thread::sleep(Duration::from_millis(300));
    let got = mic.stop().unwrap();
    assert!(got.len() >= pcm.len(), "captured {} samples, fixture has {}", got.len(), pcm.len());
    assert_eq!(&got[..pcm.len()], &pcm[..], "capture returns the fixture sample for sample");
    let (t, r) = understand(&mut engine(), &got, &parser(), 0.5);
    assert_eq!(t.unwrap().text, "grasp the red cup");
    assert_eq!(r.unwrap().command, Command::Grasp { object: "red cup".into() });

    let mut bad = Arecord::new("no-such-device", 16000, Duration::from_secs(1))
        .with_env("ALSA_CONFIG_PATH", conf.to_str().unwrap());
    bad.start().unwrap();
    std::thread::sleep(Duration::from_millis(200));
    let e = bad.stop().unwrap_err().to_string();
    assert!(e.contains("captured nothing"), "{e}");
}

#[derive(Default)]
struct Daemon(Mutex<Vec<Request>>);
impl CommandHandler for Daemon {
    fn handle(&self, r: Request) -> Response {
        self.0.lock().unwrap().push(r);
        Response::ok(Some(1))
    }
}

/// Button press → (recorded) speech → recogniser → parser → the daemon's handler.
#[test]
fn push_to_talk_end_to_end() {
    let dir = tempfile::tempdir().unwrap();
    let clip = |name: &str, text: &str| read_wav(&speech::synthesize(dir.path(), name, text, "en-us", 160)).unwrap().0;
    let mut mic = FakeRecorder::new(vec![
        clip("a", "please grab a tennis ball"),
        clip("b", "stop"),
        read_wav(&speech::synth_other(dir.path(), "silence", 1.5)).unwrap().0,
    ]);
    let mut button = FakeButton::new(
        &[
            (500, Key::Talk, true),
            (503, Key::Talk, false),
            (504, Key::Talk, true),
            (2500, Key::Talk, false),
            (4000, Key::Talk, true),
            (5000, Key::Talk, false),
            (6000, Key::Talk, true),
            (7500, Key::Talk, false),
            (9000, Key::Stop, true),
            (9100, Key::Stop, false),
        ],
        Duration::from_secs(1),
    );
    let mut stt = engine();
    let daemon = Daemon::default();
    let parser = parser();
    let mut refusals = Vec::new();
    let settings = ButtonSettings { long_press_ms: 0, ..Default::default() };
    let end =
        PushToTalkLoop { recorder: &mut mic, stt: &mut stt, parser: &parser, handler: &daemon, min_confidence: 0.5 }
            .run(&mut button, &settings, &AtomicBool::new(false), |o| {
                if let PttOutcome::Refused { error, .. } = o {
                    refusals.push(error)
                }
            })
            .unwrap_err();
    assert!(end.to_string().contains("device closed"));
    let seen = daemon.0.lock().unwrap();
    let cmds: Vec<&Command> = seen.iter().map(|r| &r.command).collect();
    assert_eq!(cmds, vec![&Command::Grasp { object: "tennis ball".into() }, &Command::Stop, &Command::Stop]);
    match &seen[0].origin {
        graspd::command::Origin::Voice { transcript, confidence } => {
            assert_eq!(transcript, "please grab a tennis ball");
            assert!(*confidence >= 0.5);
        }
        o => panic!("{o:?}"),
    }
    assert!(
        matches!(&seen[1].origin, graspd::command::Origin::Voice { transcript, .. } if transcript == "stop"),
        "the spoken stop: {:?}",
        seen[1].origin
    );
    assert_eq!(seen[2].origin, graspd::command::Origin::Button, "the stop key");
    assert_eq!(refusals.len(), 1, "{refusals:?}");
    assert!(refusals[0].starts_with("please repeat"), "{refusals:?}");
}
