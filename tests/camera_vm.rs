//! Real V4L2 capture through graspd's camera code, in a QEMU VM with vivid and v4l2loopback.
//!
//! Runs tests/camera/vm-capture-test.sh (which installs what it needs with apt, builds the
//! static probe, boots the VM and checks every RESULT line). The test is skipped, with the
//! reason printed, only when qemu cannot run on this machine at all (script exit 77).
//! Time-boxed: the whole script is killed after CAMERA_VM_TEST_TIMEOUT seconds (default
//! 1500, which covers a first build of the probe on a slow machine).
//!
//! The probe always builds graspd without libtorch, so this runs once, in the test
//! command's `--no-default-features` pass, not twice.
#![cfg(not(feature = "libtorch"))]

use std::io::Read;
use std::os::unix::process::CommandExt;
use std::path::Path;
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

#[test]
fn camera_capture_in_vm_with_vivid_and_v4l2loopback() {
    let repo = Path::new(env!("CARGO_MANIFEST_DIR"));
    let script = repo.join("tests/camera/vm-capture-test.sh");
    let limit =
        Duration::from_secs(std::env::var("CAMERA_VM_TEST_TIMEOUT").ok().and_then(|s| s.parse().ok()).unwrap_or(1500));
    let t0 = Instant::now();
    let mut child = Command::new("bash")
        .arg(&script)
        .stdout(Stdio::piped())
        .stderr(Stdio::inherit())
        .process_group(0) // so a timeout can kill qemu and cargo under the script too
        .spawn()
        .expect("bash must exist to run the VM test script");
    let mut stdout = child.stdout.take().expect("piped stdout");
    let reader = std::thread::spawn(move || {
        let mut s = String::new();
        let _ = stdout.read_to_string(&mut s);
        s
    });
    let status = loop {
        if let Some(st) = child.try_wait().expect("wait for the VM test script") {
            break Some(st);
        }
        if t0.elapsed() > limit {
            // SAFETY: signals the process group we created above; no memory is touched.
            unsafe { libc::kill(-(child.id() as i32), libc::SIGKILL) };
            let _ = child.wait();
            break None;
        }
        std::thread::sleep(Duration::from_millis(200));
    };
    let out = reader.join().unwrap_or_default();
    print!("{out}");
    eprintln!("camera VM test wall time: {:.1} s", t0.elapsed().as_secs_f64());
    let Some(status) = status else {
        panic!("VM capture test did not finish within {limit:?}");
    };
    if status.code() == Some(77) {
        println!(
            "SKIPPED camera VM test: {}",
            out.lines().find(|l| l.starts_with("SKIP")).unwrap_or("qemu cannot run here")
        );
        return;
    }
    assert!(status.success(), "VM capture test failed ({status}):\n{out}");
    // the script's verdict lines, so a silently empty run cannot pass
    assert!(
        out.contains("ok   yuyv_1920x1080") && out.contains("ok   disconnect_reconnect"),
        "unexpected script output:\n{out}"
    );
}
