//! What serving the model from Triton costs a cell, and what one server gives several cells:
//!
//!     cargo bench --bench remote [-- [--model DIR] [--iters N] [--threads N] [--clients 1,2,4,8]]
//!
//! In one process: the package loaded by graspd's own runtime (the baseline), then the same
//! package served by a real Triton on loopback (tests/triton/harness.rs starts it), queried by
//! graspd's remote backend on the recorded simulated frame's cup: the added latency per query,
//! paired by iteration (local, then remote). Then 1, 2, 4, 8 concurrent cells (threads, each its
//! own client and connection) against three server set-ups made from the same package: one
//! instance with dynamic batching off, the same with it on, and two instances of half the threads each.
//! Throughput, p50 and p90 per query, and the ratio to one cell are printed. The server and the
//! bench share the machine's cores: on a 2-core machine the cells' own work is small (the server
//! does the model), so what is measured is the server's.

#[cfg(feature = "libtorch")]
#[allow(dead_code)] // the test's restart helpers
#[path = "../tests/triton/harness.rs"]
mod harness;

#[cfg(feature = "libtorch")]
fn main() {
    use std::path::PathBuf;
    use std::time::{Duration, Instant};

    use graspd::model::remote::{RemoteSettings, RemoteVcot};
    use graspd::model::GraspModel;
    use harness::{make_repo, root, Triton};

    let mut args: Vec<String> = std::env::args().skip(1).filter(|a| a != "--bench").collect();
    let mut take = |flag: &str| -> Option<String> {
        let i = args.iter().position(|a| a == flag)?;
        let v = args.get(i + 1).cloned().unwrap_or_else(|| panic!("{flag} needs a value"));
        args.drain(i..=i + 1);
        Some(v)
    };
    let package = take("--model").map_or_else(|| root().join("target/models/sees-fast-fp32"), PathBuf::from);
    let iters: usize = take("--iters").map_or(40, |v| v.parse().expect("--iters N"));
    let threads: usize = take("--threads").map_or(2, |v| v.parse().expect("--threads N"));
    let clients: Vec<usize> = take("--clients")
        .unwrap_or_else(|| "1,2,4,8".into())
        .split(',')
        .map(|c| c.parse().expect("--clients 1,2,4"))
        .collect();
    tch::set_num_threads(threads as i32);

    let frame =
        image::open(root().join("firmware_config/recorded-sim/frame_000.png")).expect("recorded frame").to_rgb8();
    let working = graspd::model::preprocess::working_image(&frame, 416);
    let dir = tempfile::tempdir().unwrap();
    let t = threads.to_string();
    let half = (threads / 2).max(1).to_string();
    let setups: Vec<(String, PathBuf, Vec<&str>)> = vec![
        ("batching_off".into(), package.clone(), vec!["--threads", &t, "--batching", "off"]),
        ("batching_on".into(), package.clone(), vec!["--threads", &t, "--batching", "on"]),
        // Batching off: with it on, Triton hands a whole batch to one instance, which runs its
        // queries one after another while the other instance waits.
        ("two_instances".into(), package.clone(), vec!["--threads", &half, "--count", "2", "--batching", "off"]),
    ];
    let repo = make_repo(&dir.path().join("repo"), &setups);
    let server = Triton::start(&[repo], None, &dir.path().join("triton.log"));
    let remote = |name: &str| {
        let mut s = RemoteSettings::parse_spec(&format!("remote:{}/{name}", server.url())).unwrap();
        s.timeout_ms = 60_000;
        let mut m = RemoteVcot::new(s).unwrap();
        m.check().expect("the served model");
        m
    };
    let pct = |v: &mut Vec<f64>, p: f64| {
        v.sort_by(f64::total_cmp);
        v[((v.len() - 1) as f64 * p).round() as usize]
    };
    let ms = |d: Duration| d.as_secs_f64() * 1e3;

    // Added latency, paired: the same query locally, then remotely, each iteration.
    let mut local = graspd::model::load(&package, "cpu").expect("load the package");
    let mut cell = remote("batching_off");
    for _ in 0..3 {
        local.query(&working, "cup").unwrap();
        cell.query(&working, "cup").unwrap();
    }
    let (mut l, mut r, mut added) = (Vec::new(), Vec::new(), Vec::new());
    for _ in 0..iters {
        let t0 = Instant::now();
        let a = local.query(&working, "cup").unwrap();
        let t1 = Instant::now();
        let b = cell.query(&working, "cup").unwrap();
        let t2 = Instant::now();
        assert_eq!((a.bbox, a.grasp_ids), (b.bbox, b.grasp_ids), "remote and local disagree");
        l.push(ms(t1 - t0));
        r.push(ms(t2 - t1));
        added.push(ms(t2 - t1) - ms(t1 - t0));
    }
    drop(local);
    println!("{} on loopback, {iters} paired queries, {threads} threads each side:", package.display());
    println!("| ms | p50 | p90 |\n|---|---|---|");
    for (name, v) in
        [("local (graspd's runtime)", &mut l), ("remote (Triton, gRPC)", &mut r), ("added by remote", &mut added)]
    {
        println!("| {name} | {:.2} | {:.2} |", pct(v, 0.5), pct(v, 0.9));
    }

    // Concurrent cells.
    println!("\nconcurrent cells, {iters} queries each:");
    println!("| set-up | cells | queries/s | x one cell | p50 ms | p90 ms |\n|---|---|---|---|---|---|");
    for (name, _, _) in &setups {
        let mut one = None;
        for &k in &clients {
            let cells: Vec<RemoteVcot> = (0..k).map(|_| remote(name)).collect();
            let start = Instant::now();
            let handles: Vec<_> = cells
                .into_iter()
                .map(|mut c| {
                    let w = working.clone();
                    std::thread::spawn(move || {
                        (0..iters)
                            .map(|_| {
                                let t = Instant::now();
                                c.query(&w, "cup").expect("remote query");
                                t.elapsed().as_secs_f64() * 1e3
                            })
                            .collect::<Vec<f64>>()
                    })
                })
                .collect();
            let mut lat: Vec<f64> = handles.into_iter().flat_map(|h| h.join().unwrap()).collect();
            let qps = lat.len() as f64 / start.elapsed().as_secs_f64();
            let base = *one.get_or_insert(qps);
            println!(
                "| {name} | {k} | {qps:.1} | {:.2} | {:.1} | {:.1} |",
                qps / base,
                pct(&mut lat, 0.5),
                pct(&mut lat, 0.9)
            );
        }
    }
}

#[cfg(not(feature = "libtorch"))]
fn main() {
    eprintln!("the remote bench compares against the local runtime: build with the libtorch feature");
}
