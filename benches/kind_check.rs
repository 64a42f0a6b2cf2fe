//! What the kind check adds to a command: its look at the model's box (one crop through the
//! classifier; two when the grasp is off the box's centre) against the VCoT query it follows,
//! timed in the same process and iteration.
//!
//!     cargo bench --bench kind_check [-- [--kind-check DIR] [--model DIR] [--iters N] [--threads N]]
//!
//! Defaults: the shipped packages, `target/models/kind-check` and `target/models/sees-fast-fp32`
//! (`scripts/setup.sh` exports both), on the recorded simulated frame's cup. Each iteration runs
//! one query, then a look in the query's box with the grasp at its centre (the box window only),
//! then one with the grasp moved off it (both windows), so the three share the machine's drift;
//! the ratios are taken per iteration, and their median and quartiles printed.

#[cfg(feature = "libtorch")]
fn main() {
    use std::path::PathBuf;
    use std::time::Instant;

    let mut args: Vec<String> = std::env::args().skip(1).filter(|a| a != "--bench").collect();
    let mut take = |flag: &str| -> Option<String> {
        let i = args.iter().position(|a| a == flag)?;
        let v = args.get(i + 1).cloned().unwrap_or_else(|| panic!("{flag} needs a value"));
        args.drain(i..=i + 1);
        Some(v)
    };
    let root = PathBuf::from(env!("CARGO_MANIFEST_DIR"));
    let kind_dir = take("--kind-check").map_or_else(|| root.join("target/models/kind-check"), PathBuf::from);
    let model_dir = take("--model").map_or_else(|| root.join("target/models/sees-fast-fp32"), PathBuf::from);
    let iters: usize = take("--iters").map_or(30, |v| v.parse().expect("--iters N"));
    let threads: i32 = take("--threads").map_or(1, |v| v.parse().expect("--threads N"));
    for dir in [&kind_dir, &model_dir] {
        if !dir.join("manifest.json").is_file() {
            eprintln!("{}: no package (run scripts/setup.sh)", dir.display());
            std::process::exit(2);
        }
    }
    tch::set_num_threads(threads);

    let frame = image::open(root.join("firmware_config/recorded-sim/frame_000.png")).expect("recorded frame").to_rgb8();
    let mut model = graspd::model::load(&model_dir, "cpu").expect("load the model package");
    let working = graspd::model::preprocess::working_image(&frame, model.working_size());
    // Threshold 0: every look is complete (a refusal would not shorten it anyway).
    let mut check = graspd::model::kind_check::KindCheck::load(&kind_dir, 0.0).expect("load the kind check");
    let ms = |t: Instant| t.elapsed().as_secs_f64() * 1e3;
    for _ in 0..2 {
        let o = model.query(&working, "cup").expect("query");
        check.look(&working, &o.bbox, (o.grasp.x, o.grasp.y), "cup").expect("look");
    }

    // [iteration] = (query, one window, two windows), ms.
    let mut runs: Vec<[f64; 3]> = Vec::with_capacity(iters);
    for _ in 0..iters {
        let t = Instant::now();
        let o = model.query(&working, "cup").expect("query");
        let query = ms(t);
        let b = o.bbox;
        let centre = b.centre();
        let t = Instant::now();
        let one = check.look(&working, &b, centre, "cup").expect("look").expect("cup is a known kind");
        let one_ms = ms(t);
        assert_eq!(one.window, graspd::model::kind_check::Window::Box);
        let side = (b.x2 - b.x1).max(b.y2 - b.y1) as f64;
        let t = Instant::now();
        check.look(&working, &b, (centre.0 + 0.3 * side, centre.1), "cup").expect("look");
        runs.push([query, one_ms, ms(t)]);
    }

    let quartiles = |mut v: Vec<f64>| {
        v.sort_by(f64::total_cmp);
        let q = |f: f64| v[((v.len() - 1) as f64 * f).round() as usize];
        [q(0.25), q(0.5), q(0.75)]
    };
    println!(
        "threads={threads} iters={iters}; model {}, kind check {}",
        model_dir.file_name().unwrap().to_string_lossy(),
        kind_dir.file_name().unwrap().to_string_lossy()
    );
    println!("{:<36} {:>9} {:>9} {:>9}", "ms", "p25", "median", "p75");
    for (i, name) in ["VCoT query (baseline)", "kind check, box window", "kind check, both windows"].iter().enumerate()
    {
        let [a, m, c] = quartiles(runs.iter().map(|r| r[i]).collect());
        println!("{name:<36} {a:>9.2} {m:>9.2} {c:>9.2}");
    }
    println!("\nshare of the query (paired per iteration: median [quartiles])");
    for (i, name) in [(1, "box window / query"), (2, "both windows / query")] {
        let [a, m, c] = quartiles(runs.iter().map(|r| r[i] / r[0]).collect());
        println!("{name:<36} = {:.2} % [{:.2}-{:.2} %]", 100.0 * m, 100.0 * a, 100.0 * c);
    }
}

#[cfg(not(feature = "libtorch"))]
fn main() {
    eprintln!("kind_check bench needs the libtorch feature");
}
