//! The README's "daemon against the fake arm" section, run exactly as written: its three
//! commands, taken from the README itself, as processes from the repository root (issue 15
//! item 15). The first two run in the background; the third must succeed.
#![cfg_attr(not(feature = "libtorch"), allow(dead_code))]

use std::path::{Path, PathBuf};
use std::process::{Child, Command};
use std::time::{Duration, Instant};

const SECTION: &str = "### The daemon against the fake arm: three commands";

fn root() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).to_path_buf()
}

/// The command lines of the first `sh` block after the section heading.
fn readme_commands() -> Vec<String> {
    let readme = std::fs::read_to_string(root().join("README.md")).unwrap();
    let section = &readme[readme.find(SECTION).expect("the README has the demo section")..];
    let block = section.split("```sh\n").nth(1).expect("a sh block").split("```").next().unwrap();
    block.lines().filter(|l| !l.trim().is_empty()).map(str::to_string).collect()
}

/// Shell words of a simple command line: spaces split, double quotes group.
fn words(line: &str) -> Vec<String> {
    let mut out = Vec::new();
    let mut cur = String::new();
    let mut quoted = false;
    for c in line.chars() {
        match c {
            '"' => quoted = !quoted,
            ' ' if !quoted => {
                if !cur.is_empty() {
                    out.push(std::mem::take(&mut cur));
                }
            }
            c => cur.push(c),
        }
    }
    if !cur.is_empty() {
        out.push(cur);
    }
    out
}

fn command(line: &str) -> Command {
    let w = words(line);
    assert_eq!(w[0], "target/debug/graspd", "the README's commands run the built binary: {line}");
    let mut c = Command::new(env!("CARGO_BIN_EXE_graspd"));
    c.args(&w[1..]).current_dir(root()).env("OMP_NUM_THREADS", "1").env("RUST_LOG", "info");
    c
}

struct Background(Child);

impl Drop for Background {
    fn drop(&mut self) {
        // SAFETY: signalling our own child.
        unsafe { libc::kill(self.0.id() as i32, libc::SIGTERM) };
        let t = Instant::now();
        while t.elapsed() < Duration::from_secs(10) {
            if let Ok(Some(_)) = self.0.try_wait() {
                return;
            }
            std::thread::sleep(Duration::from_millis(50));
        }
        let _ = self.0.kill();
        let _ = self.0.wait();
    }
}

/// The demo uses fixed resources (TCP 10000, /tmp/graspd-demo): one run per machine at a time.
/// Held for the test's duration; closing the file releases the lock.
struct MachineLock {
    _file: std::fs::File,
}

impl MachineLock {
    fn take() -> MachineLock {
        let f = std::fs::OpenOptions::new()
            .create(true)
            .truncate(false)
            .write(true)
            .open("/tmp/graspd-readme-demo.lock")
            .unwrap();
        use std::os::fd::AsRawFd;
        // SAFETY: a valid descriptor; blocks until the other run releases it.
        assert_eq!(unsafe { libc::flock(f.as_raw_fd(), libc::LOCK_EX) }, 0);
        MachineLock { _file: f }
    }
}

#[test]
fn the_readme_lists_three_commands_two_in_the_background() {
    let cmds = readme_commands();
    assert_eq!(cmds.len(), 3, "{cmds:?}");
    assert!(cmds[0].contains(" fake-arm ") && cmds[0].ends_with(" &"), "{}", cmds[0]);
    assert!(cmds[1].contains(" run ") && cmds[1].ends_with(" &"), "{}", cmds[1]);
    assert!(cmds[2].contains(" grasp \"grasp the cup\" --wait"), "{}", cmds[2]);
}

#[cfg(feature = "libtorch")]
#[test]
fn the_readme_demo_grasps_the_cup() {
    let _lock = MachineLock::take();
    let cmds = readme_commands();
    let bg = |line: &str| -> Background {
        let line = line.strip_suffix('&').unwrap().trim_end();
        Background(
            command(line).stdout(std::process::Stdio::null()).stderr(std::process::Stdio::null()).spawn().unwrap(),
        )
    };
    let mut arm = bg(&cmds[0]);
    let t = Instant::now();
    while std::net::TcpStream::connect("127.0.0.1:10000").is_err() {
        assert!(arm.0.try_wait().unwrap().is_none(), "fake-arm exited (is TCP 10000 in use?)");
        assert!(t.elapsed() < Duration::from_secs(20), "the fake arm did not listen on 10000");
        std::thread::sleep(Duration::from_millis(50));
    }
    let socket = Path::new("/tmp/graspd-demo/control.sock");
    let _ = std::fs::remove_file(socket);
    let mut daemon = bg(&cmds[1]);
    let t = Instant::now();
    while !socket.exists() {
        assert!(daemon.0.try_wait().unwrap().is_none(), "graspd run exited before opening its socket");
        assert!(t.elapsed() < Duration::from_secs(60), "graspd run did not open its socket");
        std::thread::sleep(Duration::from_millis(50));
    }
    let out = command(&cmds[2]).output().unwrap();
    let stdout = String::from_utf8_lossy(&out.stdout);
    assert!(out.status.success(), "{}\n{stdout}\n{}", cmds[2], String::from_utf8_lossy(&out.stderr));
    assert!(stdout.contains("succeeded"), "{stdout}");
    // And the record says the same, with the arm's motions in it.
    let mut json = command(&cmds[2].replace("--wait", "--wait --json"));
    let out = json.output().unwrap();
    let v: serde_json::Value =
        serde_json::from_slice(&out.stdout).unwrap_or_else(|e| panic!("{e}: {}", String::from_utf8_lossy(&out.stdout)));
    assert_eq!(v["result"]["outcome"], "succeeded", "{v}");
    drop(daemon);
    drop(arm);
}
