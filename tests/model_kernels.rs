//! graspd's own operator kernels (src/model/kernels.cpp) in a real package query: the same
//! query with graspd's tanh-GELU, RMSNorm and rotary step and with ATen's gives the same tokens, box and
//! grasp, and actions that differ only by rounding. Each kernel's call count shows the
//! package's calls reach it. Its own process: the kernel switch is process-wide.
#![cfg(feature = "libtorch")]

use std::path::{Path, PathBuf};

use graspd::model;

fn fixtures() -> PathBuf {
    std::env::var_os("GRASPD_FIXTURES")
        .map(PathBuf::from)
        .unwrap_or_else(|| Path::new(env!("CARGO_MANIFEST_DIR")).join("target/fixtures"))
}

const OPS: [&str; 3] = ["graspd::gelu_tanh", "graspd::rms_norm", "graspd::rope"];

fn calls() -> Vec<u64> {
    OPS.iter().map(|op| model::fast_kernel_calls(op).expect("graspd has a kernel for it")).collect()
}

#[test]
fn graspd_kernels_run_in_the_query_and_change_only_rounding() {
    let pkg = fixtures().join("packages/tiny-mlp-fp32");
    let mut m = model::load(&pkg, "cpu").unwrap_or_else(|e| panic!("{}: {e} (run scripts/setup.sh)", pkg.display()));
    let frame = image::open(fixtures().join("scenes/frame_000.png")).unwrap().to_rgb8();
    let working = model::preprocess::working_image(&frame, m.working_size());
    model::use_fast_kernels(false);
    let before = calls();
    let aten = m.query(&working, "cup").expect("the demo query decodes (make_fixtures picks such a seed)");
    assert_eq!(calls(), before, "ATen's kernels were asked for");
    model::use_fast_kernels(true);
    let ours = m.query(&working, "cup").unwrap();
    // tiny: 2 SigLIP layers x 2 images of GELU; per decoder call, 4 norms per layer + the
    // final one, and the rotary step of the queries and the keys in each of the 2 layers.
    for ((op, b), a) in OPS.iter().zip(before).zip(calls()) {
        assert!(a >= b + 4, "{op}: {} calls of graspd's kernel in a query", a - b);
    }
    assert_eq!(ours.detect_ids, aten.detect_ids);
    assert_eq!((ours.bbox, ours.crop), (aten.bbox, aten.crop));
    assert_eq!(ours.grasp, aten.grasp);
    let diff = ours.actions.iter().zip(&aten.actions).map(|(a, b)| (a - b).abs()).fold(0f32, f32::max);
    assert!(diff < 1e-5, "actions differ by {diff:e}");
    assert!(ours.actions != aten.actions, "bit-identical actions: the package never reached graspd's kernels");
    assert_eq!(model::fast_kernel_calls("graspd::no_such_op"), None);
}
