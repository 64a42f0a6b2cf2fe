//! Shared by the voice test and bench: synthetic speech with espeak-ng + sox.
//! Both tools are deterministic (sox with -D: no dither), so results repeat exactly.
#![allow(dead_code)]
use std::path::{Path, PathBuf};
use std::process::Command;

/// The object vocabulary the tests configure.
pub const OBJECTS: &[&str] =
    &["red cup", "blue cup", "banana", "tennis ball", "apple", "green bottle", "sponge", "screwdriver"];

/// (spoken text, expected command as `name[:object]`).
pub const COMMANDS: &[(&str, &str)] = &[
    ("grasp the red cup", "grasp:red cup"),
    ("pick up the banana", "grasp:banana"),
    ("please grab a tennis ball", "grasp:tennis ball"),
    ("grasp the blue cup", "grasp:blue cup"),
    ("take the green bottle", "grasp:green bottle"),
    ("pick up the apple", "grasp:apple"),
    ("grab the sponge", "grasp:sponge"),
    ("grasp the screwdriver", "grasp:screwdriver"),
    ("stop", "stop"),
    ("stop the arm", "stop"),
    ("status", "status"),
];

/// Synthesises `text` into a 16 kHz mono 16-bit WAV with 0.3 s of silence each side.
pub fn synthesize(dir: &Path, name: &str, text: &str, voice: &str, speed: u32) -> PathBuf {
    let raw = dir.join(format!("{name}.22k.wav"));
    let out = dir.join(format!("{name}.wav"));
    let st = Command::new("espeak-ng")
        .args(["-v", voice, "-s", &speed.to_string(), "-w"])
        .arg(&raw)
        .arg(text)
        .status()
        .expect("espeak-ng missing: run tests/command/setup-voice.sh");
    assert!(st.success(), "espeak-ng failed for {text:?}");
    let st = Command::new("sox")
        .arg("-D")
        .arg(&raw)
        .args(["-r", "16000", "-c", "1", "-b", "16"])
        .arg(&out)
        .args(["pad", "0.3", "0.3"])
        .status()
        .expect("sox missing: run tests/command/setup-voice.sh");
    assert!(st.success(), "sox failed for {text:?}");
    out
}

/// Makes a WAV of generated audio: `kind` "silence" or "noise" (white, deterministic).
pub fn synth_other(dir: &Path, kind: &str, seconds: f32) -> PathBuf {
    let out = dir.join(format!("{kind}.wav"));
    let mut cmd = Command::new("sox");
    cmd.args(["-D", "-n", "-r", "16000", "-c", "1", "-b", "16"]).arg(&out);
    match kind {
        "silence" => cmd.args(["trim", "0", &seconds.to_string()]),
        _ => cmd.args(["synth", &seconds.to_string(), "whitenoise", "vol", "0.05"]),
    };
    assert!(cmd.status().expect("sox").success());
    out
}
