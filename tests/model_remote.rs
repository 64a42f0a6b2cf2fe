//! The remote model backend (`[model] backend = "remote"`) against a real Triton Inference
//! Server: `scripts/triton-serve.sh` (the `tritonserver` of PyTriton's wheel, CPU, loopback) on
//! a repository that `models/triton_repo.py` makes from the shipped packages, beside the test
//! fakes of `tests/triton/fault` (Python models that answer wrongly on purpose). A machine
//! without that server fails here with the command that installs it: nothing is skipped.
//!
//! One server serves the whole file's checks, in order (parity, then each fault, then the
//! server killed and started again), because starting it and loading the models takes seconds.
#![cfg(feature = "libtorch")]

use std::path::{Path, PathBuf};
use std::process::Command;
use std::time::{Duration, Instant};

use crate::triton_harness::{make_repo, root, Triton};

use graspd::model::remote::{RemoteSettings, RemoteVcot};
use graspd::model::{self, GraspModel, ModelError, QueryOutput};

fn package_id(pkg: &Path) -> String {
    use sha2::Digest;
    let digest = sha2::Sha256::digest(std::fs::read(pkg.join("manifest.json")).unwrap());
    digest.iter().take(8).map(|b| format!("{b:02x}")).collect()
}

fn settings(url: &str, model: &str, package_id: Option<String>) -> RemoteSettings {
    let mut s = RemoteSettings::parse_spec(&format!("remote:{url}/{model}")).unwrap();
    s.package_id = package_id;
    s
}

fn same(local: &Result<QueryOutput, ModelError>, remote: &Result<QueryOutput, ModelError>, what: &str) {
    match (local, remote) {
        (Ok(l), Ok(r)) => {
            assert_eq!(l.detect_ids, r.detect_ids, "{what}: detect tokens");
            assert_eq!(l.bbox, r.bbox, "{what}: box");
            assert_eq!(l.crop, r.crop, "{what}: crop");
            assert_eq!(l.grasp_ids, r.grasp_ids, "{what}: grasp tokens");
            assert_eq!(l.actions, r.actions, "{what}: actions");
            assert_eq!(l.grasp, r.grasp, "{what}: grasp");
        }
        (Err(l), Err(r)) => assert_eq!(l.to_string(), r.to_string(), "{what}: refusal"),
        (l, r) => panic!("{what}: local {:?}, remote {:?}", l.as_ref().map(|o| o.bbox), r.as_ref().map(|o| o.bbox)),
    }
}

/// Recorded PNG frames, JPEG fixtures and a sim dataset's images: the working images of the parity check.
fn parity_frames() -> Vec<PathBuf> {
    let mut v = vec![
        root().join("firmware_config/recorded-sim/frame_000.png"),
        root().join("firmware_config/recorded/frame_000.png"),
    ];
    let jpeg = root().join("target/fixtures/jpeg");
    let mut jpegs: Vec<PathBuf> = std::fs::read_dir(&jpeg)
        .unwrap()
        .map(|e| e.unwrap().path())
        .filter(|p| p.extension().is_some_and(|e| e == "jpg"))
        .collect();
    jpegs.sort();
    v.extend(jpegs.into_iter().take(3));
    let images = root().join("target/fixtures/dataset/image");
    let mut ds: Vec<PathBuf> = std::fs::read_dir(&images).unwrap().map(|e| e.unwrap().path()).collect();
    ds.sort();
    v.extend(ds.into_iter().take(4));
    v
}

fn remote_error(m: &mut RemoteVcot, object: &str) -> String {
    let working = image::RgbImage::new(416, 416);
    match m.query(&working, object) {
        Ok(o) => panic!("{object}: answered {:?}", o.bbox),
        Err(e) => e.to_string(),
    }
}

fn graspd(args: &[&str]) -> serde_json::Value {
    let out = Command::new(env!("CARGO_BIN_EXE_graspd-model")).args(args).output().unwrap();
    assert!(out.status.success() || !out.stdout.is_empty(), "{args:?}: {}", String::from_utf8_lossy(&out.stderr));
    serde_json::from_slice(&out.stdout)
        .unwrap_or_else(|e| panic!("{args:?}: {e}: {}", String::from_utf8_lossy(&out.stderr)))
}

#[test]
fn remote_answers_equal_local_and_each_fault_refuses_with_one_line() {
    let t0 = Instant::now();
    let phase = |what: &str| eprintln!("model_remote: {what} at {:.1} s", t0.elapsed().as_secs_f64());
    let dir = tempfile::tempdir().unwrap();
    let models: Vec<(String, PathBuf, Vec<&str>)> = ["fp32", "int8"]
        .iter()
        .map(|q| (q.to_string(), root().join(format!("target/models/sees-fast-{q}")), vec!["--threads", "1"]))
        .collect();
    let repos = vec![make_repo(&dir.path().join("repo"), &models), root().join("tests/triton/fault")];
    phase("repository made");
    let mut server = Triton::start(&repos, None, &dir.path().join("triton.log"));
    phase("server ready");
    let url = server.url();

    // 1. Parity: the same tokens, box, crop and grasp as the local runtime, fp32 and int8.
    for q in ["fp32", "int8"] {
        let pkg = root().join(format!("target/models/sees-fast-{q}"));
        let mut local = model::load(&pkg, "cpu").unwrap();
        let mut remote = RemoteVcot::new(settings(&url, q, Some(package_id(&pkg)))).unwrap();
        remote.check().unwrap();
        let mut answered = 0;
        for frame in parity_frames() {
            let img = graspd::camera::jpeg::open_rgb(&frame).unwrap();
            let working = model::preprocess::working_image(&img, 416);
            for object in ["cup", "banana"] {
                let (l, r) = (local.query(&working, object), remote.query(&working, object));
                answered += r.is_ok() as usize;
                same(&l, &r, &format!("{q} {} {object}", frame.display()));
            }
        }
        assert!(answered >= 4, "{q}: only {answered} answers with a grasp: the parity check needs some");
    }

    phase("parity of single queries");
    // 2. The same closed-loop outcomes, trial by trial, and the same eval figures.
    let fp32 = root().join("target/models/sees-fast-fp32");
    let fp32 = fp32.to_str().unwrap();
    let remote_spec = format!("remote:{url}/fp32?package_id={}", package_id(Path::new(fp32)));
    // The small cell (160x120 camera) with VCoT's 416 working image: the trials render fast.
    let config = crate::sim_common::small_cell_config(dir.path(), &[("working_size = 104", "working_size = 416")]);
    for setup in ["eye-in-hand", "eye-to-hand"] {
        let run = |m: &str| {
            graspd(&[
                "sim",
                "trial",
                "--config",
                config.to_str().unwrap(),
                "--model",
                m,
                "--setup",
                setup,
                "--trials",
                "6",
                "--seed",
                "7",
                "--json",
            ])
        };
        let (l, r) = (run(fp32), run(&remote_spec));
        let key = |v: &serde_json::Value| -> Vec<String> {
            v["results"]
                .as_array()
                .unwrap()
                .iter()
                .map(|t| format!("{} {} {} {}", t["object"], t["outcome"], t["success"], t["position_error_mm"]))
                .collect()
        };
        assert_eq!(key(&l), key(&r), "{setup}: trial by trial");
        let held = l["results"].as_array().unwrap().iter().filter(|t| t["success"] == true).count();
        assert!(held > 0, "{setup}: no trial succeeded, so the comparison shows little: {l}");
    }
    phase("sim trials");
    let ds = root().join("target/fixtures/dataset");
    let split = ds.join("split/test.csv");
    let e = graspd(&[
        "eval",
        "--model",
        fp32,
        "--model",
        &remote_spec,
        "--dataset",
        ds.to_str().unwrap(),
        "--split",
        split.to_str().unwrap(),
        "--limit",
        "6",
        "--json",
    ]);
    let rates: Vec<&serde_json::Value> = e["models"].as_array().unwrap().iter().map(|m| &m["success_rate"]).collect();
    assert_eq!(rates[0], rates[1], "eval: local and remote success rates: {e}");
    assert_eq!(e["different_predictions"], serde_json::json!([]), "eval: {e}");

    phase("eval");
    // 3. Faults, each one line naming the server and the cause.
    let fp32_id = package_id(Path::new(fp32));
    let mut wrong = RemoteVcot::new(settings(&url, "fp32", Some("0123456789abcdef".into()))).unwrap();
    let e = remote_error(&mut wrong, "cup");
    assert!(e.contains(&url) && e.contains(&fp32_id) && e.contains("0123456789abcdef"), "wrong package id: {e}");
    let e = remote_error(&mut RemoteVcot::new(settings(&url, "graspd_broken", None)).unwrap(), "cup");
    assert!(e.contains(&url) && e.contains("not ready"), "broken model: {e}");
    let e = remote_error(&mut RemoteVcot::new(settings(&url, "no_such_model", None)).unwrap(), "cup");
    assert!(e.contains(&url) && e.contains("no_such_model"), "unknown model: {e}");

    let mut fault = settings(&url, "graspd_fault", None);
    fault.timeout_ms = 800;
    let mut fault = RemoteVcot::new(fault).unwrap();
    for (object, cause) in [
        ("garbage", "not a graspd answer"),
        ("oversized", "max_answer_bytes"),
        ("no_answer", "no ANSWER output"),
        ("error", "asked to fail"),
        ("slow", "no answer within timeout_ms = 800 ms"),
    ] {
        let e = remote_error(&mut fault, object);
        assert!(
            e.starts_with(&format!("model server {url} model graspd_fault: ")) && e.contains(cause),
            "{object}: {e}"
        );
        assert_eq!(e.lines().count(), 1, "{object}: {e}");
    }
    // After each fault the same client serves the next query.
    let working = image::RgbImage::new(416, 416);
    fault.query(&working, "cup").expect("the fault model's good answer after the faults");

    phase("faults");
    // 4. The daemon: stop wins while a remote query is in flight, and nothing moves after it.
    stop_wins_during_a_remote_query(&url);
    phase("stop during a remote query");
    // 5. The server killed mid-query: refused at once, not after the timeout.
    let mut slow = settings(&url, "graspd_fault", None);
    slow.timeout_ms = 20_000;
    let mut slow = RemoteVcot::new(slow).unwrap();
    slow.check().unwrap();
    let query = std::thread::spawn(move || {
        let t = Instant::now();
        let r = slow.query(&image::RgbImage::new(416, 416), "slow");
        (r.map(|o| o.bbox).map_err(|e| e.to_string()), t.elapsed())
    });
    std::thread::sleep(Duration::from_millis(1000));
    server.kill();
    let (r, took) = query.join().unwrap();
    let e = r.expect_err("a query whose server died answered");
    assert!(e.contains(&url) && took < Duration::from_secs(5), "killed mid-query ({took:?}): {e}");

    // 6. Server down: refused naming it; back on the same ports: the same client serves again.
    let pkg = root().join("target/models/sees-fast-fp32");
    let mut cell = RemoteVcot::new(settings(&url, "fp32", Some(fp32_id.clone()))).unwrap();
    let e = remote_error(&mut cell, "cup");
    assert!(e.contains(&url) && e.contains("unreachable"), "server down: {e}");
    // The daemon's watch of the server: STATUS says it is down, retries, and says when it is back.
    let status_dir = tempfile::tempdir().unwrap();
    let systemd = std::os::unix::net::UnixDatagram::bind(status_dir.path().join("notify")).unwrap();
    systemd.set_read_timeout(Some(Duration::from_secs(20))).unwrap();
    let notifier = graspd::daemon::notify::Notifier::to_socket(status_dir.path().join("notify").as_os_str()).unwrap();
    let watch = graspd::daemon::service::remote_watch::watch(settings(&url, "fp32", None), notifier.into(), true);
    let status = || {
        let mut buf = [0u8; 4096];
        let n = systemd.recv(&mut buf).expect("a STATUS line from the watch");
        String::from_utf8_lossy(&buf[..n]).into_owned()
    };
    let down = status();
    assert!(down.contains("STATUS=ready: model server") && down.contains("unreachable"), "{down}");
    let ports = Some((server.grpc, server.http));
    let log = server.log.clone();
    let repos = server.repos.clone();
    drop(server);
    phase("killed mid-query, down");
    let _back = Triton::start(&repos, ports, &log);
    phase("server back");
    let back = status();
    assert!(back.contains("answers again") && back.contains(&url), "{back}");
    drop(watch);
    let img = graspd::camera::jpeg::open_rgb(&root().join("firmware_config/recorded-sim/frame_000.png")).unwrap();
    let working = model::preprocess::working_image(&img, 416);
    let local = model::load(&pkg, "cpu").unwrap().query(&working, "cup");
    same(&local, &cell.query(&working, "cup"), "after the server came back");
}

/// The daemon's pipeline on the fault model's "slow" query (3 s on the server): `stop` sends
/// Stop to the fake arm at once, the command ends stopped, and no motion frame is ever sent.
fn stop_wins_during_a_remote_query(url: &str) {
    use graspd::arm::kortex::fake::{FakeArmConfig, FakeKortexServer};
    use graspd::arm::kortex::uids;
    use graspd::command::{BusyPolicy, Command, CommandHandler, Origin, Request};
    use graspd::daemon::pipeline::{CapturePose, Outcome, Perception};
    use graspd::daemon::service::Pipeline;

    let cfg = graspd::config::Config::load(&root().join("firmware_config/graspd.toml")).unwrap();
    let arm = FakeKortexServer::start_local(FakeArmConfig { time_scale: 0.02, ..Default::default() }).unwrap();
    let client = || {
        let mut a = cfg.arm.clone();
        a.address = "127.0.0.1".into();
        a.port = arm.addr().port();
        graspd::arm::connect(&a, &a.credentials("admin".into())).unwrap()
    };
    let mut remote = settings(url, "graspd_fault", None);
    remote.timeout_ms = 20_000;
    let perception = Perception {
        camera: Box::new(graspd::camera::RecordedSource::open(&cfg.dry_run.frames, true).unwrap()),
        model: Box::new(RemoteVcot::new(remote).unwrap()),
        geometry: graspd::geometry::Geometry::load(&cfg.geometry, 640, 480).unwrap(),
        capture: CapturePose::Fixed(cfg.dry_run.capture_pose.unwrap().to_pose().unwrap()),
        frame_timeout: Duration::from_secs(1),
        grasp_box_margin: cfg.model.grasp_box_margin,
        kind_check: None,
    };
    let stop_link = std::sync::Arc::new(client());
    let p = Pipeline::start(perception, Box::new(client()), cfg.arm.clone(), Some(stop_link), BusyPolicy::Reject, None)
        .unwrap();
    let request = |command| {
        p.handle.handle(Request { command, wait: false, origin: Origin::Button, utterance: None, corrected_from: None })
    };
    let id = request(Command::Grasp { object: "slow".into() }).id.expect("the grasp was taken");
    std::thread::sleep(Duration::from_millis(800)); // the query is on the server now
    let t0 = Instant::now();
    request(Command::Stop);
    let rec = p.handle.wait_for(id, Duration::from_secs(10)).expect("the grasp did not end");
    let frames = arm.frames();
    let stop = frames.iter().find(|f| f.uid() == uids::STOP && f.at >= t0).expect("no Stop on the wire");
    let to_wire = stop.at.duration_since(t0);
    eprintln!("stop during a remote query: Stop frame {:.1} ms after stop", to_wire.as_secs_f64() * 1e3);
    assert!(to_wire < Duration::from_millis(500), "Stop reached the wire after {to_wire:?}");
    assert_eq!(rec.outcome, Outcome::Stopped, "{:?}", rec.reason);
    assert_eq!(frames.iter().filter(|f| f.uid() == uids::EXECUTE_ACTION).count(), 0, "a motion after stop");
    p.shutdown();
}

/// `grpcs://`: the server's certificate checked against `ca_file`; without it (the system's roots
/// do not know a test CA), and in plain text to a TLS port, one line naming the server.
#[test]
fn tls_with_the_servers_ca_and_refusals_without_it() {
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path();
    let openssl = |args: &[&str]| {
        let out = Command::new("openssl").args(args).current_dir(d).output().expect("openssl");
        assert!(out.status.success(), "openssl {args:?}: {}", String::from_utf8_lossy(&out.stderr));
    };
    std::fs::write(
        d.join("ext"),
        "subjectAltName=IP:127.0.0.1\nbasicConstraints=CA:FALSE\nextendedKeyUsage=serverAuth\n",
    )
    .unwrap();
    let ca = ["req", "-x509", "-newkey", "rsa:2048", "-nodes", "-keyout", "ca.key", "-out", "ca.pem", "-days", "2"];
    openssl(&[&ca[..], &["-subj", "/CN=graspd test CA"]].concat());
    openssl(&[
        "req",
        "-newkey",
        "rsa:2048",
        "-nodes",
        "-keyout",
        "server.key",
        "-out",
        "server.csr",
        "-subj",
        "/CN=127.0.0.1",
    ]);
    openssl(&[
        "x509",
        "-req",
        "-in",
        "server.csr",
        "-CA",
        "ca.pem",
        "-CAkey",
        "ca.key",
        "-CAcreateserial",
        "-out",
        "server.pem",
        "-days",
        "2",
        "-extfile",
        "ext",
    ]);
    let p = |f: &str| d.join(f).display().to_string();
    let tls = [
        "--grpc-use-ssl=true".to_string(),
        format!("--grpc-server-cert={}", p("server.pem")),
        format!("--grpc-server-key={}", p("server.key")),
        format!("--grpc-root-cert={}", p("ca.pem")),
    ];
    let server = Triton::start_with(&[root().join("tests/triton/fault")], None, &d.join("triton.log"), &tls);
    let url = format!("grpcs://127.0.0.1:{}", server.grpc);
    let mut s = settings(&url, "graspd_fault", None);
    s.ca_file = Some(d.join("ca.pem"));
    let mut m = RemoteVcot::new(s).unwrap();
    m.query(&image::RgbImage::new(416, 416), "cup").expect("a query over TLS with the server's CA");
    let e = remote_error(&mut RemoteVcot::new(settings(&url, "graspd_fault", None)).unwrap(), "cup");
    assert!(e.starts_with(&format!("model server {url} model graspd_fault: ")), "no CA: {e}");
    let plain = server.url();
    let e = remote_error(&mut RemoteVcot::new(settings(&plain, "graspd_fault", None)).unwrap(), "cup");
    assert!(e.starts_with(&format!("model server {plain} model graspd_fault: ")), "plain text to TLS: {e}");
}
