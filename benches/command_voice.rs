//! Voice recognition accuracy and latency on synthetic speech.
//!
//! `cargo bench --no-default-features --bench command_voice`
//! 4 espeak-ng voices × 3 speeds × the commands of tests/command/speech.rs, decoded by
//! PocketSphinx in grammar mode, then parsed. Prints word accuracy, command accuracy,
//! decode latency and the real-time factor (decode time / audio length; baseline 1.0
//! = as slow as the speech itself), and the confidence of out-of-grammar inputs.
//! Env: MIN_CONFIDENCE (default 0.5), REJECT_OTHER=1 for the background-word loop.
#[path = "../tests/command/speech.rs"]
mod speech;

use graspd::command::utterance::{normalize, word_distance, Command, UtteranceParser, Vocabulary};
use graspd::command::voice::{read_wav, understand, PocketSphinx, SpeechToText};
use std::path::Path;
use std::time::Instant;

fn expected(s: &str) -> Command {
    match s.split_once(':') {
        Some((_, o)) => Command::Grasp { object: o.into() },
        None if s == "stop" => Command::Stop,
        None => Command::Status,
    }
}

fn main() {
    let min_conf: f32 = std::env::var("MIN_CONFIDENCE").ok().and_then(|v| v.parse().ok()).unwrap_or(0.5);
    let dir = tempfile::tempdir().unwrap();
    let vocab = Vocabulary::new(speech::OBJECTS);
    let t = Instant::now();
    let reject = std::env::var("REJECT_OTHER").map(|v| v == "1").unwrap_or(false);
    println!("background-word loop in the grammar: {reject}");
    let mut stt =
        PocketSphinx::new(Path::new("/usr/share/pocketsphinx/model/en-us"), &vocab, 16000, reject).expect("engine");
    let init = t.elapsed();
    let parser = UtteranceParser::new(vocab, true);

    let (mut words, mut word_errs, mut n, mut exact, mut accepted_right, mut accepted_wrong) = (0, 0, 0, 0, 0, 0);
    let mut lat = Vec::new();
    let mut rtf = Vec::new();
    let mut confs_right = Vec::new();
    let mut confs_wrong = Vec::new();
    for voice in ["en-us", "en+f3", "en+m3", "en-gb"] {
        for speed in [140, 175, 210] {
            for (i, (text, want)) in speech::COMMANDS.iter().enumerate() {
                let wav = speech::synthesize(dir.path(), &format!("{voice}-{speed}-{i}"), text, voice, speed);
                let (pcm, _) = read_wav(&wav).unwrap();
                let tr = stt.transcribe(&pcm).unwrap();
                let reference = normalize(text);
                words += reference.len();
                word_errs += word_distance(&reference, &normalize(&tr.text));
                n += 1;
                lat.push(tr.decode_time.as_secs_f64() * 1000.0);
                rtf.push(tr.decode_time.as_secs_f64() / tr.audio.as_secs_f64());
                let right = parser.parse(&tr.text).map(|p| p.command).ok() == Some(expected(want));
                if right {
                    exact += 1;
                    confs_right.push(tr.confidence);
                    if tr.confidence < min_conf {
                        println!(
                            "  unsure-but-right {voice:6} {speed} {text:?} (conf {:.2}, score/frame {:.1})",
                            tr.confidence, tr.score_per_frame
                        );
                    }
                } else {
                    confs_wrong.push(tr.confidence);
                    println!(
                        "  miss  {voice:6} {speed} {text:?} → {:?} (conf {:.2}, score/frame {:.1})",
                        tr.text, tr.confidence, tr.score_per_frame
                    );
                }
                // What the daemon would do at the configured threshold.
                let (_, r) = understand(&mut stt, &pcm, &parser, min_conf);
                match r {
                    Ok(p) if p.command == expected(want) => accepted_right += 1,
                    Ok(_) => accepted_wrong += 1,
                    Err(_) => {}
                }
            }
        }
    }
    lat.sort_by(f64::total_cmp);
    let mean = lat.iter().sum::<f64>() / lat.len() as f64;
    let mean_rtf = rtf.iter().sum::<f64>() / rtf.len() as f64;
    println!("engine init: {:.0} ms", init.as_secs_f64() * 1000.0);
    println!(
        "utterances: {n}; word accuracy {:.1}% ({} errors / {words} words)",
        100.0 * (1.0 - word_errs as f64 / words as f64),
        word_errs
    );
    println!("command right (parse of transcript): {exact}/{n}");
    println!("at min_confidence {min_conf}: accepted right {accepted_right}/{n}, accepted wrong {accepted_wrong}/{n}, refused {}", n - accepted_right - accepted_wrong);
    println!("decode latency ms: mean {mean:.1}, median {:.1}, max {:.1}", lat[lat.len() / 2], lat[lat.len() - 1]);
    println!(
        "real-time factor (decode/audio, baseline 1.0): mean {mean_rtf:.3} → {:.0}x faster than real time",
        1.0 / mean_rtf
    );
    let stats = |v: &[f32]| {
        if v.is_empty() {
            "-".to_string()
        } else {
            format!("min {:.2} max {:.2}", v.iter().cloned().fold(1.0, f32::min), v.iter().cloned().fold(0.0, f32::max))
        }
    };
    println!("confidence of right results: {}; of wrong results: {}", stats(&confs_right), stats(&confs_wrong));

    println!("out-of-grammar inputs:");
    let mut others = vec![
        ("silence".to_string(), speech::synth_other(dir.path(), "silence", 2.0)),
        ("white noise".to_string(), speech::synth_other(dir.path(), "noise", 2.0)),
    ];
    for (i, t) in ["hello how are you", "grasp the purple elephant", "banana", "what time is it", "throw the cup away"]
        .iter()
        .enumerate()
    {
        others.push((t.to_string(), speech::synthesize(dir.path(), &format!("oog{i}"), t, "en-us", 160)));
    }
    for (name, wav) in others {
        let (pcm, _) = read_wav(&wav).unwrap();
        let tr = stt.transcribe(&pcm).unwrap();
        let (_, r) = understand(&mut stt, &pcm, &parser, min_conf);
        println!(
            "  {name:28} → {:32} conf {:.2} score/frame {:6.1} → {}",
            format!("{:?}", tr.text),
            tr.confidence,
            tr.score_per_frame,
            match r {
                Ok(p) => format!("ACCEPTED {:?}", p.command),
                Err(e) => format!("refused ({e})"),
            }
        );
    }
}
