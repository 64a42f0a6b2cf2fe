//! VCoT query latency on libtorch, per stage, for each model package given
//! (default: the generated tiny fp32 and int8 packages), against Python runs of the
//! same query in the same timeline.
//!
//!     cargo bench --bench vcot [-- PACKAGE[@aten]... [--iters N] [--burst K] [--threads N] [--python LABEL=ARGS]...
//!                                  [--fallback-box] [--warmup N (default 2)]]
//!
//! `PACKAGE@aten` runs that package with ATen's kernels for graspd's own operators
//! (src/model/kernels.cpp), beside the same package with graspd's.
//! `--python LABEL=ARGS` starts `models/reference.py ARGS --serve` once (ARGS is
//! `--checkpoint DIR [--attention eager]` for Hugging Face's forward, or `--package DIR` for a
//! package's TorchScript driven from Python). Every iteration runs one query on each Python
//! child and on each package, in an order shuffled per iteration: a run that follows another's
//! query starts colder, so a fixed order would favour some runs. The shared machine's speed
//! drifts by 10-20 % within minutes, so a ratio is taken per iteration, between runs a second
//! apart, and its median and quartiles over the iterations are printed (beside the ratio of the
//! medians). `--burst K` (default 1) runs K queries back to back per run and iteration and keeps
//! the one with the median total: K = 1 starts every query with caches the other runs have just
//! filled (a command now and then), K = 3 measures a process that is already warm (back-to-back
//! commands). Each side times its own query; the pipe between them is outside both.
//! `--profile Q` then profiles Q more queries of each package with libtorch's profiler and
//! prints where their time goes: the ops with the most inclusive time, and the Linear layers'
//! share of the query (`aten::linear` over the unprofiled query time), which bounds what an int8
//! package can gain (models/int8_ceiling.py takes it as `--linear-share`).
//! `--fallback-box`: where a package's turn 1 decodes no valid box (random weights: its tokens are
//! noise), turn 2 runs on a fixed central box, so that both turns are timed; the same shapes are
//! computed as for a box the model found. The table then says how many queries used it.
//! `scripts/bench-vcot.sh` passes the packages of one preset and its Python runs: HF with SDPA
//! (the reference) and, for `small`, HF eager and TorchScript fp32 and int8.

#[cfg(feature = "libtorch")]
fn main() {
    use std::io::{BufRead, BufReader, Write};
    use std::path::PathBuf;
    use std::process::{Child, ChildStdin, ChildStdout, Command, Stdio};
    use std::time::Duration;

    /// One `reference.py --serve` process: a line in, one query's timings (JSON) out.
    struct PythonRun {
        label: String,
        child: Child,
        stdin: ChildStdin,
        stdout: BufReader<ChildStdout>,
    }
    impl PythonRun {
        fn reply(&mut self) -> serde_json::Value {
            let mut line = String::new();
            self.stdout.read_line(&mut line).expect("read from reference.py");
            serde_json::from_str(&line).unwrap_or_else(|e| panic!("{}: bad reply {line:?}: {e}", self.label))
        }
        /// Stage times in ms, in the Rust table's order: encode, detect, crop+encode, grasp, total.
        fn query(&mut self) -> [f64; 5] {
            writeln!(self.stdin, "go").and_then(|_| self.stdin.flush()).expect("write to reference.py");
            let r = self.reply();
            assert!(r["ok"].as_bool() == Some(true), "{}: the query failed: {r}", self.label);
            ["encode_w", "turn1", "encode_crop", "turn2", "total"].map(|k| r["timings_ms"][k].as_f64().unwrap_or(0.0))
        }
    }

    let mut args: Vec<String> = std::env::args().skip(1).filter(|a| a != "--bench").collect();
    let mut python_specs = Vec::new();
    while let Some(i) = args.iter().position(|a| a == "--python") {
        python_specs.push(args[i + 1].clone());
        args.drain(i..=i + 1);
    }
    let mut take = |flag: &str, default: usize| -> usize {
        match args.iter().position(|a| a == flag) {
            Some(i) => {
                let v = args[i + 1].parse().expect("number");
                args.drain(i..=i + 1);
                v
            }
            None => default,
        }
    };
    let iters = take("--iters", 20);
    let profile_queries = take("--profile", 0);
    let burst = take("--burst", 1).max(1);
    let threads = take("--threads", 1);
    // Queries before the timed ones (first calls pay one-time allocation costs); fewer for a
    // model whose query takes minutes on this machine (the 3B bf16 package without AVX-512 BF16).
    let warmup = take("--warmup", 2);
    let fallback_box = args.iter().position(|a| a == "--fallback-box").map(|i| args.remove(i)).is_some();
    let fallback = graspd::model::decode::PixelBox { x1: 104, y1: 104, x2: 312, y2: 312 };
    tch::set_num_threads(threads as i32);
    let root = PathBuf::from(env!("CARGO_MANIFEST_DIR"));
    // PACKAGE@aten: that package again with ATen's kernels for graspd's operators
    // (graspd::gelu_tanh, rms_norm, rope), to measure what graspd's own kernels gain in the same timeline.
    let aten: Vec<bool> = args.iter().map(|a| a.ends_with("@aten")).collect();
    let args: Vec<String> = args.iter().map(|a| a.trim_end_matches("@aten").to_string()).collect();
    let packages: Vec<PathBuf> = if args.is_empty() {
        ["tiny-mlp-fp32", "tiny-mlp-int8", "tiny-lm-fp32", "tiny-lm-int8"]
            .iter()
            .map(|p| root.join("target/fixtures/packages").join(p))
            .filter(|p| p.exists())
            .collect()
    } else {
        args.iter().map(PathBuf::from).collect()
    };
    let frame_path = root.join("firmware_config/recorded/frame_000.png");
    let frame = image::open(&frame_path).expect("recorded frame").to_rgb8();

    let mut pythons: Vec<PythonRun> = python_specs
        .iter()
        .map(|spec| {
            let (label, rest) = spec.split_once('=').expect("--python LABEL=ARGS");
            let mut child = Command::new(root.join(".venv/bin/python"))
                .arg(root.join("models/reference.py"))
                .args(rest.split_whitespace())
                .args(["--image", frame_path.to_str().unwrap(), "--object", "cup", "--serve"])
                .args(["--threads", &threads.to_string()])
                .env("OMP_NUM_THREADS", threads.to_string())
                .stdin(Stdio::piped())
                .stdout(Stdio::piped())
                .stderr(Stdio::null())
                .spawn()
                .expect("start models/reference.py");
            let (stdin, stdout) = (child.stdin.take().unwrap(), BufReader::new(child.stdout.take().unwrap()));
            let mut run = PythonRun { label: label.to_string(), child, stdin, stdout };
            assert!(run.reply()["ready"].as_bool() == Some(true), "{label}: reference.py did not start");
            for _ in 0..2 {
                run.query(); // warm-up, as for the packages
            }
            run
        })
        .collect();
    let aten = |i: usize| aten.get(i).copied().unwrap_or(false);
    let mut models: Vec<_> = packages
        .iter()
        .enumerate()
        .map(|(i, p)| {
            graspd::model::use_fast_kernels(!aten(i));
            let mut m = graspd::model::load(p, "cpu").expect("load package");
            m.set_bench_fallback_box(fallback_box.then_some(fallback));
            let working = graspd::model::preprocess::working_image(&frame, m.working_size());
            for _ in 0..warmup {
                let _ = m.query(&working, "cup");
            }
            (m, working)
        })
        .collect();

    // ms per stage, per iteration: [run][iteration][stage].
    let mut py_ms: Vec<Vec<[f64; 5]>> = vec![Vec::new(); pythons.len()];
    let mut rust_ms: Vec<Vec<[f64; 5]>> = vec![Vec::new(); packages.len()];
    let mut failed: Vec<Option<String>> = vec![None; packages.len()];
    // Queries whose box was the fallback (turn 1 decoded none), per package.
    let mut fell_back = vec![0usize; packages.len()];
    let ms = |d: Duration| d.as_secs_f64() * 1e3;
    // The run of a burst with the median total (its stages stay one query's).
    let median_run = |mut runs: Vec<[f64; 5]>| {
        runs.sort_by(|a, b| a[4].total_cmp(&b[4]));
        runs[runs.len() / 2]
    };
    // Each iteration runs every Python child and every package once, in a shuffled order: a run
    // that follows another's query starts colder (of two packages run one after the other, the
    // second measured 11-19 % faster, whichever it was), so any fixed order (or a rotation of one,
    // which keeps each run's predecessor) favours some runs. Fisher-Yates on a fixed xorshift.
    let slots = pythons.len() + models.len();
    let mut order: Vec<usize> = (0..slots).collect();
    let mut rng = 0x9E37_79B9_7F4A_7C15_u64;
    for _ in 0..iters {
        for i in (1..slots).rev() {
            rng ^= rng << 13;
            rng ^= rng >> 7;
            rng ^= rng << 17;
            order.swap(i, (rng % (i as u64 + 1)) as usize);
        }
        for &slot in &order {
            if slot < pythons.len() {
                py_ms[slot].push(median_run((0..burst).map(|_| pythons[slot].query()).collect()));
                continue;
            }
            let i = slot - pythons.len();
            let (m, working) = &mut models[i];
            if failed[i].is_some() {
                continue;
            }
            graspd::model::use_fast_kernels(!aten(i));
            let runs: Result<Vec<[f64; 5]>, _> = (0..burst)
                .map(|_| {
                    m.query(working, "cup").map(|o| {
                        // A model's own box equal to the fallback would count too: harmless, as it times the same.
                        fell_back[i] += usize::from(fallback_box && o.bbox == fallback);
                        let t = &o.timings;
                        [t.encode_image, t.detect, t.encode_crop, t.grasp, t.total].map(ms)
                    })
                })
                .collect();
            match runs {
                Ok(runs) => rust_ms[i].push(median_run(runs)),
                Err(e) => failed[i] = Some(e.to_string()),
            }
        }
    }
    for p in &mut pythons {
        let _ = p.child.kill();
    }

    let median = |mut v: Vec<f64>| {
        v.sort_by(f64::total_cmp);
        v[v.len() / 2]
    };
    let stage_medians =
        |runs: &[[f64; 5]]| -> [f64; 5] { std::array::from_fn(|s| median(runs.iter().map(|r| r[s]).collect())) };
    let names: Vec<String> = packages
        .iter()
        .enumerate()
        .map(|(i, p)| format!("{}{}", p.file_name().unwrap().to_string_lossy(), if aten(i) { "@aten" } else { "" }))
        .collect();
    println!("threads={threads} iters={iters} burst={burst} (each iteration: a burst per Python run and per package, order shuffled)");
    println!("{:<32} {:>9} {:>9} {:>9} {:>9} {:>9}", "median ms", "encode", "detect", "crop+enc", "grasp", "total");
    let row = |name: &str, m: [f64; 5]| {
        println!("{name:<32} {:>9.1} {:>9.1} {:>9.1} {:>9.1} {:>9.1}", m[0], m[1], m[2], m[3], m[4]);
    };
    for (p, runs) in pythons.iter().zip(&py_ms) {
        row(&format!("python {}", p.label), stage_medians(runs));
    }
    for ((name, runs), fail) in names.iter().zip(&rust_ms).zip(&failed) {
        match fail {
            Some(e) => println!("rust {name:<27} query failed: {e}"),
            None => row(&format!("rust {name}"), stage_medians(runs)),
        }
    }
    for (name, &n) in names.iter().zip(&fell_back).filter(|(_, &n)| n > 0) {
        println!("rust {name}: {n} of {} queries ran turn 2 on the fallback box (turn 1 decoded none)", iters * burst);
    }
    // Paired ratio: a/b within each iteration; its median and quartiles over the iterations.
    let paired = |a: &[[f64; 5]], b: &[[f64; 5]]| {
        let mut r: Vec<f64> = a.iter().zip(b).map(|(x, y)| x[4] / y[4]).collect();
        r.sort_by(f64::total_cmp);
        let q = |f: f64| r[((r.len() - 1) as f64 * f).round() as usize];
        [q(0.25), q(0.5), q(0.75)]
    };
    let of_medians = |a: &[[f64; 5]], b: &[[f64; 5]]| stage_medians(a)[4] / stage_medians(b)[4];
    println!("\nratios of total time (paired: median over iterations [quartiles]; then the ratio of the medians)");
    for (name, runs) in names.iter().zip(&rust_ms).filter(|(_, r)| r.len() == iters) {
        for (p, py) in pythons.iter().zip(&py_ms) {
            let label = format!("rust {name} / python {}", p.label);
            let [lo, mid, hi] = paired(runs, py);
            println!("{label:<52} = {mid:.3} [{lo:.3}-{hi:.3}]  ({:.3})", of_medians(runs, py));
        }
    }
    let ok: Vec<usize> = (0..packages.len()).filter(|&i| rust_ms[i].len() == iters).collect();
    if let Some((&base, rest)) = ok.split_first() {
        for &i in rest {
            let label = format!("speed-up of rust {} over rust {}", names[i], names[base]);
            let [lo, mid, hi] = paired(&rust_ms[i], &rust_ms[base]).map(|r| 1.0 / r);
            println!(
                "{label:<52} = {mid:.2}x [{hi:.2}-{lo:.2}] ({:.2}x)",
                1.0 / of_medians(&rust_ms[i], &rust_ms[base])
            );
        }
    }

    if profile_queries == 0 {
        return;
    }
    for &i in &ok {
        let (m, working) = &mut models[i];
        graspd::model::use_fast_kernels(!aten(i));
        // Unprofiled first: the profiler's own cost per op falls mostly outside the Linear layers
        // (fewer, larger ops), so Linear time over the unprofiled query over-estimates the share.
        let query_ms =
            median((0..profile_queries).map(|_| ms(m.query(working, "cup").unwrap().timings.total)).collect());
        let (_, ops) = graspd::model::profile(|| {
            for _ in 0..profile_queries {
                m.query(working, "cup").unwrap();
            }
        })
        .expect("libtorch profile");
        let per_query = |o: &graspd::model::OpTime| ms(o.total) / profile_queries as f64;
        let mut top: Vec<_> = ops.iter().filter(|o| o.name.contains("::")).collect();
        top.sort_by_key(|o| std::cmp::Reverse(o.total));
        println!(
            "\nprofile of rust {} ({profile_queries} queries; ms per query, inclusive of the ops each calls)",
            names[i]
        );
        for o in top.iter().take(12) {
            println!("  {:<50} {:>6} calls {:>8.2} ms", o.name, o.calls / profile_queries as u64, per_query(o));
        }
        let linear = ops.iter().find(|o| o.name == "aten::linear").map_or(0.0, per_query);
        println!(
            "linear_share rust {} = {:.3} ({linear:.1} ms of aten::linear in a {query_ms:.1} ms query)",
            names[i],
            linear / query_ms
        );
    }
}

#[cfg(not(feature = "libtorch"))]
fn main() {
    eprintln!("vcot bench needs the libtorch feature");
}
