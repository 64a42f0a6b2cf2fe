//! How soon a stop typed at a terminal reaches the wire: from process start to the Stop frame at
//! a fake arm (`graspd arm stop`), and to the stop request at a daemon's stop socket (`graspd
//! grasp stop`, which the daemon turns into its own Stop frame). `graspd` (no libtorch) against
//! `graspd-model`, the same command line built with libtorch (what `graspd` was before it
//! split), interleaved in one process so both share the machine's drift.
//!
//!     cargo bench --bench client_start [-- --iters N]
//!
//! The fake arm and the stop socket's server run in this process; each iteration starts each
//! binary once per command and waits for it to exit.

use std::path::Path;
use std::process::Command;
use std::sync::{Arc, Mutex};
use std::time::Instant;

use graspd::arm::kortex::fake::{FakeArmConfig, FakeKortexServer};
use graspd::arm::kortex::uids;
use graspd::command::socket::{ControlServer, ServerConfig};
use graspd::command::utterance::{Command as Cmd, UtteranceParser, Vocabulary};
use graspd::command::{CommandHandler, Request, Response};

/// The instant each stop request reached the "daemon".
#[derive(Default)]
struct StopLog(Mutex<Vec<Instant>>);

impl CommandHandler for StopLog {
    fn handle(&self, r: Request) -> Response {
        if r.command == Cmd::Stop {
            self.0.lock().unwrap().push(Instant::now());
        }
        Response::ok(None).with("state", "stopped")
    }
}

fn run(binary: &str, args: &[&str], dir: &Path) {
    let out = Command::new(binary).args(args).current_dir(dir).env("RUST_LOG", "error").output().expect("start");
    assert!(out.status.success(), "{binary} {args:?}: {}", String::from_utf8_lossy(&out.stderr));
}

fn median(v: &mut [f64]) -> f64 {
    v.sort_by(f64::total_cmp);
    v[v.len() / 2]
}

fn main() {
    let args: Vec<String> = std::env::args().skip(1).filter(|a| a != "--bench").collect();
    let iters: usize = args.iter().position(|a| a == "--iters").map_or(20, |i| args[i + 1].parse().expect("--iters N"));
    let root = Path::new(env!("CARGO_MANIFEST_DIR"));
    let dir = tempfile::tempdir().unwrap();

    // The fake arm, and a config that points `graspd arm` at it.
    let arm = FakeKortexServer::start_local(FakeArmConfig::default()).expect("fake arm");
    let text = std::fs::read_to_string(root.join("firmware_config/demo-fake-arm.toml")).unwrap();
    let text = text.replace("port = 10000", &format!("port = {}", arm.addr().port()));
    std::fs::write(dir.path().join("cell.toml"), text).unwrap();
    std::fs::copy(root.join("firmware_config/demo-kortex-password"), dir.path().join("demo-kortex-password")).unwrap();

    // The daemon's control and stop sockets.
    let log = Arc::new(StopLog::default());
    let config = ServerConfig::unix_only(dir.path().join("control.sock"));
    let srv = ControlServer::start(config, UtteranceParser::new(Vocabulary::default(), true), log.clone()).unwrap();
    let socket = srv.socket_path().display().to_string();

    let binaries = [("graspd", env!("CARGO_BIN_EXE_graspd")), ("graspd-model", env!("CARGO_BIN_EXE_graspd-model"))];
    // [binary][command] = ms from spawn to the stop on the wire.
    let mut ms = [[Vec::new(), Vec::new()], [Vec::new(), Vec::new()]];
    let since = |t0: Instant, t: Instant| t.duration_since(t0).as_secs_f64() * 1e3;
    for i in 0..iters + 1 {
        for (b, (_, bin)) in binaries.iter().enumerate() {
            arm.clear_frames();
            let t0 = Instant::now();
            run(bin, &["arm", "stop", "--config", "cell.toml"], dir.path());
            let stop = arm.frames().into_iter().find(|f| f.uid() == uids::STOP).expect("a Stop frame").at;
            let t1 = Instant::now();
            run(bin, &["grasp", "stop", "--socket", &socket], dir.path());
            let reached = *log.0.lock().unwrap().last().expect("a stop at the socket");
            assert!(reached > t1);
            if i > 0 {
                // (the first round warms the page cache)
                ms[b][0].push(since(t0, stop));
                ms[b][1].push(since(t1, reached));
            }
        }
    }
    srv.shutdown();
    println!("process start -> stop on the wire, median of {iters} (ms), graspd-model / graspd:");
    for (c, what) in
        ["arm stop   (Stop frame at the fake arm)", "grasp stop (request at the stop socket)"].iter().enumerate()
    {
        let thin = median(&mut ms[0][c]);
        let model = median(&mut ms[1][c]);
        println!("  {what}: graspd {thin:7.1}  graspd-model {model:7.1}  ratio {:5.1}x", model / thin);
    }
}
