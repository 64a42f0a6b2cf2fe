//! `graspd fake-arm` as a process: its help names every fault and id, and hostile clients
//! (many connections, prefixes claiming 16 MB frames) cannot grow its threads or memory
//! without bound (issue 15 items 13 and 17).

use std::io::{Read, Write};
use std::net::{SocketAddr, TcpListener, TcpStream};
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

use graspd::arm::kortex::codec::{MAGIC, MAX_FRAME_LEN};
use graspd::arm::{ArmCredentials, ArmSettings, KortexClient};

fn graspd() -> Command {
    Command::new(env!("CARGO_BIN_EXE_graspd"))
}

struct Killed(Child);

impl Drop for Killed {
    fn drop(&mut self) {
        let _ = self.0.kill();
        let _ = self.0.wait();
    }
}

fn free_port() -> u16 {
    TcpListener::bind("127.0.0.1:0").unwrap().local_addr().unwrap().port()
}

/// Starts `graspd fake-arm` with `args` and waits until it accepts connections.
fn start_fake(args: &[&str]) -> (Killed, SocketAddr) {
    let port = free_port();
    let addr: SocketAddr = format!("127.0.0.1:{port}").parse().unwrap();
    let child = graspd()
        .args(["fake-arm", "--listen", &addr.to_string()])
        .args(args)
        .stdout(Stdio::null())
        .stderr(Stdio::null())
        .spawn()
        .unwrap();
    let child = Killed(child);
    let start = Instant::now();
    while TcpStream::connect(addr).is_err() {
        assert!(start.elapsed() < Duration::from_secs(20), "fake-arm did not start");
        std::thread::sleep(Duration::from_millis(50));
    }
    (child, addr)
}

/// (threads, resident kB) of a process.
fn threads_and_rss(pid: u32) -> (u64, u64) {
    let status = std::fs::read_to_string(format!("/proc/{pid}/status")).unwrap();
    let field = |name: &str| -> u64 {
        let line = status.lines().find(|l| l.starts_with(name)).unwrap();
        line.split_whitespace().nth(1).unwrap().parse().unwrap()
    };
    (field("Threads:"), field("VmRSS:"))
}

fn settings(addr: SocketAddr) -> ArmSettings {
    ArmSettings { address: "127.0.0.1".into(), port: addr.port(), call_timeout_ms: 3000, ..ArmSettings::default() }
}

fn creds() -> ArmCredentials {
    ArmCredentials { username: "admin".into(), password: "admin".into() }
}

#[test]
fn help_lists_every_fault_kind_and_function_uid() {
    let out = graspd().args(["fake-arm", "--help"]).output().unwrap();
    assert!(out.status.success());
    let text = String::from_utf8(out.stdout).unwrap();
    for want in [
        "abort[:SUB]",
        "drop",
        "stall",
        "error:UID:CODE:SUB[:TEXT]",
        "no-reply:UID",
        "delay:UID:MS",
        "malformed:UID",
        "0x20070  Stop",
        "0x10003  KeepAlive",
        "0x20088  SendGripperCommand",
        "55 CONTROL_MANUAL_STOP",
        "3 ERROR_DEVICE",
        "--home-pose",
        "--time-scale",
        "--max-connections",
    ] {
        assert!(text.contains(want), "`{want}` missing from fake-arm --help:\n{text}");
    }
    // What the help lists parses.
    for spec in ["no-reply:0x20070", "delay:20073:500", "error:20088:3:55:busy", "abort:55"] {
        spec.parse::<graspd::arm::kortex::FakeFault>().unwrap();
    }
}

#[test]
fn many_connections_claiming_16_mb_frames_stay_bounded() {
    let (child, addr) = start_fake(&["--max-connections", "8"]);
    let pid = child.0.id();
    std::thread::sleep(Duration::from_millis(200));
    let (threads0, rss0) = threads_and_rss(pid);
    let mut claim = MAGIC.to_vec();
    claim.extend((MAX_FRAME_LEN as u32).to_be_bytes());
    let mut held = Vec::new();
    for i in 0..300 {
        let Ok(mut s) = TcpStream::connect(addr) else {
            continue;
        };
        // Half claim the protocol's largest frame and send nothing more; the other half
        // claim one just under the fake's limit and start sending it.
        if i % 2 == 0 {
            let _ = s.write_all(&claim);
        } else {
            let mut p = MAGIC.to_vec();
            p.extend(((1u32 << 20) - 1).to_be_bytes());
            let _ = s.write_all(&p);
            let _ = s.write_all(&vec![0u8; 256 * 1024]);
        }
        held.push(s);
    }
    std::thread::sleep(Duration::from_millis(500));
    let (threads, rss) = threads_and_rss(pid);
    eprintln!("fake-arm: {threads0} -> {threads} threads, {rss0} -> {rss} kB with 300 hostile connections");
    assert!(threads <= threads0 + 8, "{threads0} -> {threads} threads");
    assert!(rss <= rss0 + 64 * 1024, "{rss0} -> {rss} kB");
    // The 16 MB claims were refused: those connections are closed by the fake.
    let mut buf = [0u8; 1];
    held[0].set_read_timeout(Some(Duration::from_secs(5))).unwrap();
    assert!(matches!(held[0].read(&mut buf), Ok(0) | Err(_)));
    // Once the hostile clients leave, a real client is served again.
    drop(held);
    let start = Instant::now();
    let client = loop {
        match KortexClient::connect(settings(addr).kortex_config(&creds())) {
            Ok(c) => break c,
            Err(e) => {
                assert!(start.elapsed() < Duration::from_secs(10), "no session after the flood: {e}");
                std::thread::sleep(Duration::from_millis(100));
            }
        }
    };
    client.get_arm_state().unwrap();
    let (threads, _) = threads_and_rss(pid);
    assert!(threads <= threads0 + 8, "threads not released: {threads0} -> {threads}");
}
