//! A real Triton Inference Server for tests and benches: `scripts/triton-serve.sh` (PyTriton's
//! `tritonserver`, CPU, loopback) on repositories `models/triton_repo.py` makes. Included with
//! `#[path]` by tests/model_remote.rs and benches/remote.rs (both libtorch-only: they compare with the local runtime).
#![cfg(feature = "libtorch")]

use std::io::{Read, Write};
use std::net::{TcpListener, TcpStream};
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

pub fn root() -> &'static Path {
    Path::new(env!("CARGO_MANIFEST_DIR"))
}

pub fn free_port() -> u16 {
    TcpListener::bind("127.0.0.1:0").unwrap().local_addr().unwrap().port()
}

/// A running `tritonserver`, killed when dropped.
pub struct Triton {
    child: Option<Child>,
    pub repos: Vec<PathBuf>,
    pub grpc: u16,
    pub http: u16,
    pub log: PathBuf,
}

impl Triton {
    pub fn start(repos: &[PathBuf], ports: Option<(u16, u16)>, log: &Path) -> Triton {
        Triton::start_with(repos, ports, log, &[])
    }

    /// As [`Triton::start`], with more `tritonserver` options (TLS).
    pub fn start_with(repos: &[PathBuf], ports: Option<(u16, u16)>, log: &Path, extra: &[String]) -> Triton {
        let serve = root().join("scripts/triton-serve.sh");
        let (grpc, http) = ports.unwrap_or_else(|| (free_port(), free_port()));
        let mut cmd = Command::new("bash");
        cmd.arg(&serve);
        for r in repos {
            cmd.arg("--repo").arg(r);
        }
        let child = cmd
            .args(["--grpc-port", &grpc.to_string(), "--http-port", &http.to_string(), "--log"])
            .arg(log)
            .arg("--")
            .args(extra)
            .stdin(Stdio::null())
            .stdout(Stdio::null())
            .stderr(Stdio::piped())
            .spawn()
            .unwrap_or_else(|e| panic!("{}: {e}", serve.display()));
        let mut t = Triton { child: Some(child), repos: repos.to_vec(), grpc, http, log: log.to_path_buf() };
        t.wait_ready();
        t
    }

    /// `GET /v2/health/ready` until 200 (the server is ready once every model has loaded or failed).
    fn wait_ready(&mut self) {
        let start = Instant::now();
        while start.elapsed() < Duration::from_secs(120) {
            if let Some(status) = self.child.as_mut().unwrap().try_wait().unwrap() {
                let mut err = String::new();
                self.child.as_mut().unwrap().stderr.take().unwrap().read_to_string(&mut err).unwrap();
                let log = std::fs::read_to_string(&self.log).unwrap_or_default();
                panic!(
                    "tritonserver exited ({status}) before it was ready. Is it installed? \
                     (bash scripts/setup-triton.sh)\n{err}\n{}",
                    tail(&log)
                );
            }
            if http_status(self.http, "/v2/health/ready") == Some(200) {
                return;
            }
            std::thread::sleep(Duration::from_millis(200));
        }
        panic!("tritonserver not ready in 120 s\n{}", tail(&std::fs::read_to_string(&self.log).unwrap_or_default()));
    }

    pub fn url(&self) -> String {
        format!("grpc://127.0.0.1:{}", self.grpc)
    }

    pub fn kill(&mut self) {
        if let Some(mut c) = self.child.take() {
            let _ = c.kill();
            let _ = c.wait();
        }
    }
}

impl Drop for Triton {
    fn drop(&mut self) {
        self.kill();
    }
}

fn tail(s: &str) -> String {
    let lines: Vec<&str> = s.lines().collect();
    lines[lines.len().saturating_sub(30)..].join("\n")
}

fn http_status(port: u16, path: &str) -> Option<u16> {
    let mut s = TcpStream::connect(("127.0.0.1", port)).ok()?;
    s.set_read_timeout(Some(Duration::from_secs(2))).ok()?;
    write!(s, "GET {path} HTTP/1.0\r\nHost: 127.0.0.1\r\n\r\n").ok()?;
    let mut buf = String::new();
    let _ = s.read_to_string(&mut buf);
    buf.split_whitespace().nth(1)?.parse().ok()
}

/// A repository at `repo` with one model per `(name, package, triton_repo.py options)`.
pub fn make_repo(repo: &Path, models: &[(String, PathBuf, Vec<&str>)]) -> PathBuf {
    for (name, package, extra) in models {
        let out = Command::new(root().join(".venv/bin/python"))
            .arg(root().join("models/triton_repo.py"))
            .arg("--package")
            .arg(package)
            .arg("--out")
            .arg(repo)
            .args(["--name", name])
            .args(extra)
            .output()
            .expect("running models/triton_repo.py");
        assert!(out.status.success(), "triton_repo.py: {}", String::from_utf8_lossy(&out.stderr));
    }
    repo.to_path_buf()
}
