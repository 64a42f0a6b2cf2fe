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

/// Issue 19.4: systemd hears from graspd when it is ready and while it works, so the
/// unit must listen (notify, main process only) and arm a watchdog.
#[test]
fn unit_is_notify_with_a_watchdog() {
    let text = std::fs::read_to_string(concat!(env!("CARGO_MANIFEST_DIR"), "/systemd/graspd.service")).unwrap();
    let value = |key: &str| {
        let found: Vec<&str> = text.lines().filter_map(|l| l.trim().strip_prefix(key)?.strip_prefix('=')).collect();
        assert_eq!(found.len(), 1, "{key}= set {} times", found.len());
        found[0].trim().to_string()
    };
    assert_eq!(value("Type"), "notify");
    assert_eq!(value("NotifyAccess"), "main");
    // graspd pings at half the timeout from its main thread; under 10 s a busy machine
    // could miss one, over a minute a hang goes unnoticed too long.
    let secs: u64 = value("WatchdogSec").trim_end_matches('s').parse().expect("WatchdogSec in seconds");
    assert!((10..=60).contains(&secs), "WatchdogSec={secs}");
    assert_eq!(value("Restart"), "on-failure", "a watchdog kill must restart the service");
}
