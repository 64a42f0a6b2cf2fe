//! VCoT query latency on libtorch, per stage, for each model package given
//! (default: the generated tiny fp32 and int8 packages). The first package is
//! the baseline; every other one is printed as a ratio against it, measured in
//! the same process on the same image.
//!
//!     cargo bench --bench vcot [-- PACKAGE... [--iters N] [--threads N]]
//!
//! `scripts/bench-vcot.sh` runs it on the "small" fp32 and int8 packages with
//! `--python-ms TS_FP32,TS_INT8`: the medians of the same packages driven from Python in
//! the same run, which the Rust figures are then divided by. The script itself divides by
//! the HF reference, which it times before and after this binary runs.

#[cfg(feature = "libtorch")]
fn main() {
    use std::path::PathBuf;
    use std::time::Duration;

    let mut args: Vec<String> = std::env::args().skip(1).filter(|a| a != "--bench").collect();
    let python: Option<Vec<f64>> = args.iter().position(|a| a == "--python-ms").map(|i| {
        let v = args[i + 1].split(',').map(|x| x.parse().expect("--python-ms TS_FP32,TS_INT8")).collect();
        args.drain(i..=i + 1);
        v
    });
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
    let threads = take("--threads", 1);
    tch::set_num_threads(threads as i32);
    let root = PathBuf::from(env!("CARGO_MANIFEST_DIR"));
    let packages: Vec<PathBuf> = if args.is_empty() {
        ["tiny-mlp-fp32", "tiny-mlp-int8", "tiny-lm-fp32", "tiny-lm-int8"]
            .iter()
            .map(|p| root.join("target/fixtures/packages").join(p))
            .filter(|p| p.exists())
            .collect()
    } else {
        args.iter().map(PathBuf::from).collect()
    };
    let frame = image::open(root.join("firmware_config/recorded/frame_000.png")).expect("recorded frame").to_rgb8();

    let median = |mut v: Vec<Duration>| {
        v.sort();
        v[v.len() / 2]
    };
    let mut baseline: Option<f64> = None;
    let mut totals_ms = Vec::new();
    println!("threads={threads} iters={iters} (packages interleaved: each iteration queries every package once)");
    println!("{:<40} {:>10} {:>10} {:>10} {:>10} {:>10} {:>8}", "package", "encode", "detect", "crop+enc", "grasp", "total", "ratio");
    let mut models: Vec<_> = packages
        .iter()
        .map(|p| {
            let mut m = graspd::model::load(p, "cpu").expect("load package");
            let working = graspd::model::preprocess::working_image(&frame, m.working_size());
            // Warm-up: first calls pay one-time allocation costs.
            for _ in 0..2 {
                let _ = m.query(&working, "cup");
            }
            (m, working)
        })
        .collect();
    // Interleaving spreads the shared machine's slow spells over all packages alike, so the
    // ratios between them are fairer than from back-to-back blocks.
    let mut stages: Vec<[Vec<Duration>; 5]> = packages.iter().map(|_| Default::default()).collect();
    let mut failed: Vec<Option<String>> = vec![None; packages.len()];
    for _ in 0..iters {
        for (i, (m, working)) in models.iter_mut().enumerate() {
            if failed[i].is_some() {
                continue;
            }
            match m.query(working, "cup") {
                Ok(o) => {
                    let t = &o.timings;
                    for (s, d) in stages[i].iter_mut().zip([t.encode_image, t.detect, t.encode_crop, t.grasp, t.total]) {
                        s.push(d);
                    }
                }
                Err(e) => failed[i] = Some(e.to_string()),
            }
        }
    }
    for ((p, st), fail) in packages.iter().zip(stages).zip(failed) {
        if let Some(e) = fail {
            println!("{:<40} query failed: {e}", p.display());
            continue;
        }
        let med: Vec<Duration> = st.into_iter().map(median).collect();
        let total = med[4].as_secs_f64();
        let ratio = total / *baseline.get_or_insert(total);
        totals_ms.push(total * 1e3);
        let name = p.file_name().unwrap().to_string_lossy().to_string();
        println!(
            "{:<40} {:>10.2?} {:>10.2?} {:>10.2?} {:>10.2?} {:>10.2?} {:>8.3}",
            name, med[0], med[1], med[2], med[3], med[4], ratio
        );
    }
    if let (Some(py), [rust32, rust8, ..]) = (python, totals_ms.as_slice()) {
        let (ts32, ts8) = (py[0], py[1]);
        println!("\nmedian total per query, ms: python TorchScript fp32 {ts32:.1} / int8 {ts8:.1}, rust fp32 {rust32:.1} / int8 {rust8:.1}");
        println!("rust fp32 / python TorchScript fp32  = {:.3}", rust32 / ts32);
        println!("rust int8 / python TorchScript int8  = {:.3}", rust8 / ts8);
        println!("rust int8 speed-up over rust fp32    = {:.2}x", rust32 / rust8);
    }
}

#[cfg(not(feature = "libtorch"))]
fn main() {
    eprintln!("vcot bench needs the libtorch feature");
}
