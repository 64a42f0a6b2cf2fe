//! The service unit parses (systemd-analyze verify) and keeps its hardening:
//! systemd's own exposure score must stay at or below 2.0 ("OK").

use std::process::Command;

fn analyze(args: &[&str]) -> std::process::Output {
    // verify resolves the unit by file name, so give it a copy in a clean folder.
    let dir = tempfile::tempdir().unwrap();
    let unit = dir.path().join("graspd.service");
    std::fs::copy(concat!(env!("CARGO_MANIFEST_DIR"), "/systemd/graspd.service"), &unit).unwrap();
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
    // The binary is installed by the real-robot set-up, not on the test machine.
    let problems: Vec<&str> = err.lines().filter(|l| !l.contains("is not executable")).collect();
    assert!(out.status.success() && problems.is_empty(), "{err}");
}

#[test]
fn unit_exposure_is_low() {
    let out = analyze(&["security", "--offline=true", "--threshold=20"]);
    let text = String::from_utf8_lossy(&out.stdout);
    let overall = text.lines().find(|l| l.contains("Overall exposure level")).unwrap_or("");
    eprintln!("{overall}");
    assert!(out.status.success(), "exposure above 2.0:\n{text}");
}
