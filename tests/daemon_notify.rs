//! Issue 19.4: graspd tells systemd the truth. A test-bound datagram socket plays
//! systemd's NOTIFY_SOCKET. In process (no libtorch): the watchdog pings only while
//! the worker threads respond; a model that blocks, or a worker that dies, stops
//! them. As a process (`graspd run`, the generated tiny model, the fake arm):
//! READY=1 after the arm sessions and the model's warm-up, STATUS= lines through a
//! grasp, WATCHDOG=1 pings, STOPPING=1 on SIGTERM.

use super::common;

#[cfg(feature = "libtorch")]
use std::os::linux::net::SocketAddrExt;
use std::os::unix::net::{SocketAddr, UnixDatagram};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;
use std::time::{Duration, Instant};

use graspd::daemon::notify::Notifier;
use graspd::daemon::service::{Liveness, Pipeline, Unresponsive};
use graspd::model::{GraspModel, Head, ModelError, QueryOutput};
use image::RgbImage;

/// systemd's end: every datagram with the time it arrived. A thread drains the
/// socket at once, as systemd does, so the sender never finds the queue full.
struct FakeSystemd {
    rx: crossbeam_channel::Receiver<(f64, String)>,
}

impl FakeSystemd {
    fn bind(addr: &SocketAddr) -> FakeSystemd {
        let sock = UnixDatagram::bind_addr(addr).unwrap();
        let (tx, rx) = crossbeam_channel::unbounded();
        let t0 = Instant::now();
        std::thread::spawn(move || {
            let mut buf = [0u8; 4096];
            while let Ok(n) = sock.recv(&mut buf) {
                let text = String::from_utf8(buf[..n].to_vec()).unwrap();
                if tx.send((t0.elapsed().as_secs_f64(), text)).is_err() {
                    break;
                }
            }
        });
        FakeSystemd { rx }
    }

    /// Datagrams received during `d`, as (seconds since bind, text).
    fn collect(&self, d: Duration) -> Vec<(f64, String)> {
        let end = Instant::now() + d;
        let mut got = Vec::new();
        while Instant::now() < end {
            if let Some(m) = self.next() {
                got.push(m);
            }
        }
        got
    }

    fn next(&self) -> Option<(f64, String)> {
        self.rx.recv_timeout(Duration::from_millis(50)).ok()
    }

    /// Waits (up to `within`) for a datagram that `pred` accepts; returns everything up to it.
    fn until(&self, within: Duration, pred: impl Fn(&str) -> bool) -> Vec<(f64, String)> {
        let end = Instant::now() + within;
        let mut got = Vec::new();
        while Instant::now() < end {
            if let Some(m) = self.next() {
                let hit = pred(&m.1);
                got.push(m);
                if hit {
                    return got;
                }
            }
        }
        panic!("no matching datagram within {within:?}; got {got:?}");
    }
}

fn pings(msgs: &[(f64, String)]) -> usize {
    msgs.iter().filter(|m| m.1 == "WATCHDOG=1").count()
}

/// A model that answers only when the test lets it: a hung inference on demand.
struct GatedModel {
    gate: crossbeam_channel::Receiver<()>,
    panic_instead: bool,
}

impl GraspModel for GatedModel {
    fn working_size(&self) -> u32 {
        416
    }
    fn head(&self) -> Head {
        Head::Mlp
    }
    fn query(&mut self, _working: &RgbImage, _object: &str) -> Result<QueryOutput, ModelError> {
        assert!(!self.panic_instead, "GatedModel: the inference thread dies here");
        let _ = self.gate.recv();
        common::answer(208.0, 208.0, 40.0)
    }
}

/// A dry-run pipeline around the gated model, reporting to a fresh fake systemd.
fn gated_pipeline(
    panic_instead: bool,
) -> (Pipeline, crossbeam_channel::Sender<()>, FakeSystemd, Arc<Notifier>, tempfile::TempDir) {
    let cfg = common::config();
    let (open, gate) = crossbeam_channel::unbounded();
    let mut perception = common::perception(&cfg, vec![]);
    perception.model = Box::new(GatedModel { gate, panic_instead });
    let p = common::dry_run_pipeline(&cfg, perception);
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("notify");
    let systemd = FakeSystemd::bind(&SocketAddr::from_pathname(&path).unwrap());
    let n = Arc::new(Notifier::to_socket(path.as_os_str()).unwrap().with_watchdog(Duration::from_millis(200)));
    p.report_to(n.clone());
    (p, open, systemd, n, dir)
}

/// Ends `supervise` when the test body ends, also when it panics (else the scope hangs).
struct Done<'a>(&'a AtomicBool);

impl Drop for Done<'_> {
    fn drop(&mut self) {
        self.0.store(true, Ordering::SeqCst);
    }
}

/// A perception is hung after 1 s here (a debug build's preprocessing on a busy
/// machine takes a few hundred ms of it).
const LIMITS: Liveness =
    Liveness { idle: Duration::from_secs(2), perception: Duration::from_secs(1), arm: Duration::from_secs(5) };

#[test]
fn a_hung_inference_stops_the_watchdog_pings() {
    let (p, open, systemd, n, _dir) = gated_pipeline(false);
    let done = AtomicBool::new(false);
    std::thread::scope(|sc| {
        sc.spawn(|| p.supervise(&n, &LIMITS, &done));
        let _done = Done(&done);
        // Idle: both threads beat, a ping every 100 ms (half the 200 ms timeout).
        let idle = systemd.collect(Duration::from_millis(600));
        assert!(pings(&idle) >= 4, "idle: {idle:?}");
        assert_eq!(p.check_alive(&LIMITS), Ok(()));

        let id = common::grasp(&p.handle, "cup", false).id.unwrap();
        let got = systemd.until(Duration::from_secs(10), |m| m.starts_with("STATUS=unresponsive"));
        assert!(got.iter().any(|m| m.1 == format!("STATUS=grasping \"cup\" (#{id}): perception")), "{got:?}");
        let why = &got.last().unwrap().1;
        assert!(why.contains("the inference thread has been in perception"), "{why}");
        assert!(matches!(p.check_alive(&LIMITS), Err(Unresponsive::Stuck { thread: "inference", .. })));
        // While the query hangs, no ping: systemd's 200 ms pass several times over.
        let hung = systemd.collect(Duration::from_millis(700));
        assert_eq!(pings(&hung), 0, "pinged while the inference hung: {hung:?}");

        // The query returns: the grasp finishes (dry-run) and the pings come back.
        open.send(()).unwrap();
        let rec = p.handle.wait_for(id, Duration::from_secs(10)).unwrap();
        assert_eq!(rec.outcome, graspd::daemon::pipeline::Outcome::Succeeded, "{:?}", rec.reason);
        let after = systemd.collect(Duration::from_millis(500));
        assert!(pings(&after) >= 2, "after: {after:?}");
        assert!(after.iter().any(|m| m.1 == format!("STATUS=ready: #{id} \"cup\" succeeded, 0 queued")), "{after:?}");
    });
    p.shutdown();
}

#[test]
fn a_dead_inference_thread_stops_the_watchdog_pings() {
    let (p, _open, systemd, n, _dir) = gated_pipeline(true);
    // Only the exit can fail the check here, however slow the preprocessing.
    let limits = Liveness { perception: Duration::from_secs(60), ..LIMITS };
    let done = AtomicBool::new(false);
    std::thread::scope(|sc| {
        sc.spawn(|| p.supervise(&n, &limits, &done));
        let _done = Done(&done);
        assert!(pings(&systemd.collect(Duration::from_millis(400))) >= 2);
        common::grasp(&p.handle, "cup", false);
        let got = systemd.until(Duration::from_secs(10), |m| m.starts_with("STATUS=unresponsive"));
        assert!(got.last().unwrap().1.contains("the inference thread has exited"), "{got:?}");
        assert_eq!(p.check_alive(&limits), Err(Unresponsive::Exited { thread: "inference" }));
        let dead = systemd.collect(Duration::from_millis(500));
        assert_eq!(pings(&dead), 0, "{dead:?}");
    });
    p.shutdown();
}

/// `graspd run` under a fake systemd: what it says, in which order, and when.
#[cfg(feature = "libtorch")]
#[test]
fn run_notifies_ready_after_warm_up_then_status_watchdog_and_stopping() {
    use graspd::arm::kortex::fake::{FakeArmConfig, FakeKortexServer};
    use std::process::{Command, Stdio};

    // Resting at the cell's observe pose, where the recorded frames were taken (as in daemon_e2e).
    let home_pose = common::observe_pose();
    let server = FakeKortexServer::start_local(FakeArmConfig {
        time_scale: 0.02,
        home_pose,
        gripper_object_at: Some(common::OBJECT_AT),
        ..Default::default()
    })
    .unwrap();
    let dir = tempfile::tempdir().unwrap();
    let cfg = common::cell_config(dir.path(), server.addr().port(), false);
    // The abstract-namespace form, as systemd itself passes it.
    let name = format!("graspd-test-notify-{}", std::process::id());
    let systemd = FakeSystemd::bind(&SocketAddr::from_abstract_name(name.as_bytes()).unwrap());
    let mut child = Command::new(env!("CARGO_BIN_EXE_graspd"))
        .args(["run", "--config"])
        .arg(&cfg)
        .env("OMP_NUM_THREADS", "1")
        .env("RUST_LOG", "info")
        .env("NOTIFY_SOCKET", format!("@{name}"))
        .env("WATCHDOG_USEC", "400000")
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    let stderr = child.stderr.take().unwrap();
    let log = Arc::new(std::sync::Mutex::new(String::new()));
    let l = log.clone();
    let reader = std::thread::spawn(move || {
        use std::io::BufRead;
        for line in std::io::BufReader::new(stderr).lines().map_while(Result::ok) {
            let mut l = l.lock().unwrap();
            l.push_str(&line);
            l.push('\n');
        }
    });
    let kill = scopeguard(child.id());

    let start = systemd.until(Duration::from_secs(60), |m| m.starts_with("READY=1"));
    // What systemd knew when it heard READY: both Kortex sessions were open, the socket listened.
    let sessions_at_ready = server.sessions_created();
    let socket = dir.path().join("control.sock");
    assert!(socket.exists(), "READY before the control socket");
    assert_eq!(sessions_at_ready, 2, "READY before the stop and motion sessions were open");
    let statuses: Vec<&str> = start.iter().filter_map(|m| m.1.strip_prefix("STATUS=")).collect();
    let order = [
        "starting: connecting to the arm",
        "starting: opening the camera",
        "starting: loading model",
        "starting: model warm-up query",
    ];
    let mut at = 0;
    for want in order {
        at += statuses[at..]
            .iter()
            .position(|s| s.starts_with(want))
            .unwrap_or_else(|| panic!("no \"{want}\" (in order) in {statuses:?}"));
    }
    let ready = &start.last().unwrap().1;
    assert!(ready.starts_with("READY=1\nSTATUS=ready: model warm-up query took "), "{ready}");
    assert!(log.lock().unwrap().contains("model warm-up query in"), "the warm-up query did not run before READY");
    // Pings went on through start-up too (systemd's watchdog runs from the start).
    assert!(pings(&start) >= 1, "{start:?}");

    // Ready: a ping every 200 ms.
    let idle = systemd.collect(Duration::from_millis(700));
    assert!(pings(&idle) >= 2, "{idle:?}");

    // A grasp: its state lines, from perception to the result.
    let (text, ok) = graspd::command::socket::grasp_cli(&socket, "pick up the cup", true, true).unwrap();
    let id = serde_json::from_str::<serde_json::Value>(&text).unwrap()["id"].as_u64().unwrap();
    let during = systemd.until(Duration::from_secs(5), |m| m.starts_with(&format!("STATUS=ready: #{id} \"cup\"")));
    let lines: Vec<&str> = during.iter().map(|m| m.1.as_str()).collect();
    assert!(lines.contains(&format!("STATUS=grasping \"cup\" (#{id}): perception").as_str()), "{lines:?}");
    if ok {
        assert!(lines.contains(&format!("STATUS=grasping \"cup\" (#{id}): moving the arm").as_str()), "{lines:?}");
    }

    // SIGTERM: STOPPING=1 before the process ends, and a clean exit.
    unsafe { libc::kill(child.id() as i32, libc::SIGTERM) };
    let stop = systemd.until(Duration::from_secs(10), |m| m.starts_with("STOPPING=1"));
    assert!(stop.last().unwrap().1.contains("STATUS=stopping"), "{stop:?}");
    let t = Instant::now();
    let status = loop {
        if let Some(st) = child.try_wait().unwrap() {
            break st;
        }
        assert!(t.elapsed() < Duration::from_secs(10), "graspd run still up 10 s after SIGTERM");
        std::thread::sleep(Duration::from_millis(20));
    };
    drop(kill);
    reader.join().unwrap();
    assert!(status.success(), "{status}\n{}", log.lock().unwrap());
    eprintln!("READY at {:.2} s, {} pings before it", start.last().unwrap().0, pings(&start));
}

/// Kills the daemon if the test fails before it exits.
#[cfg(feature = "libtorch")]
fn scopeguard(pid: u32) -> impl Drop {
    struct Kill(u32);
    impl Drop for Kill {
        fn drop(&mut self) {
            if std::thread::panicking() {
                unsafe { libc::kill(self.0 as i32, libc::SIGKILL) };
            }
        }
    }
    Kill(pid)
}
