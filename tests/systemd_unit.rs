//! The service unit parses (systemd-analyze verify) and keeps its hardening:
//! systemd's own exposure score must stay at or below 2.0 ("OK").

use std::process::Command;

fn analyze(args: &[&str]) -> std::process::Output {
    // verify resolves the unit by file name, so give it a copy in a clean folder, with
    // the binary this build made where the real-robot set-up installs it.
    let dir = tempfile::tempdir().unwrap();
    let unit = dir.path().join("graspd.service");
    let text = std::fs::read_to_string(concat!(env!("CARGO_MANIFEST_DIR"), "/systemd/graspd.service")).unwrap();
    assert!(text.contains("/usr/local/bin/graspd"));
    std::fs::write(&unit, text.replace("/usr/local/bin/graspd", env!("CARGO_BIN_EXE_graspd"))).unwrap();
    Command::new("systemd-analyze")
        .args(args)
        .arg(&unit)
        .output()
        .expect("systemd-analyze (Debian's systemd package) is needed for this test")
}

#[test]
fn unit_verifies() {
    let out = analyze(&["verify", "--man=no"]);
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(out.status.success() && err.trim().is_empty(), "{err}");
}

#[test]
fn unit_exposure_is_low() {
    let out = analyze(&["security", "--offline=true", "--threshold=20"]);
    let text = String::from_utf8_lossy(&out.stdout);
    let overall = text.lines().find(|l| l.contains("Overall exposure level")).unwrap_or("");
    eprintln!("{overall}");
    assert!(out.status.success(), "exposure above 2.0:\n{text}");
}
