//! Bounded-time fuzzing of every parser that reads bytes from outside (issue 15 item 14):
//! the Kortex frame decoder, the control-socket request parser, the model manifest, the
//! graspd.toml config, the torch.save reader, and beside them the hand-eye samples file
//! and the intrinsics YAML. A seeded mutation fuzzer (bit flips, interesting bytes and
//! numbers, insertions, deletions, splices between corpus entries) starts from valid
//! inputs; every input must be answered (Ok or a typed error) without a panic, within a
//! time limit, and without any single allocation above a limit (an allocator hook counts).
//!
//! Each target runs `GRASPD_FUZZ_SECS` seconds (default 0.3: about 2 s for all in
//! `cargo test`); `GRASPD_FUZZ_SECS=60 cargo test --release --test config fuzz:: -- --nocapture`
//! for a longer run, `GRASPD_FUZZ_SEED` to change the seed. A failing input is written
//! to `target/fuzz-failures/<target>-<n>.bin` and its name printed.

use std::alloc::{GlobalAlloc, Layout, System};
use std::panic::AssertUnwindSafe;
use std::path::Path;
use std::sync::atomic::{AtomicUsize, Ordering};
use std::time::{Duration, Instant};

/// The largest single allocation any parser may make for one input. The biggest legitimate
/// one is a 1 MiB-capped read buffer; a parser that trusts a length field asks for far more.
const MAX_ALLOCATION: usize = 64 << 20;
/// One input's time limit: the slowest parser takes microseconds on a valid input.
const MAX_INPUT_TIME: Duration = Duration::from_secs(2);

struct Counting;

static LARGEST: AtomicUsize = AtomicUsize::new(0);

// SAFETY: forwards to the system allocator, only recording the largest request size;
// a refused one returns null, which the caller turns into an allocation error.
unsafe impl GlobalAlloc for Counting {
    unsafe fn alloc(&self, layout: Layout) -> *mut u8 {
        LARGEST.fetch_max(layout.size(), Ordering::Relaxed);
        if layout.size() > 4 * MAX_ALLOCATION {
            return std::ptr::null_mut();
        }
        unsafe { System.alloc(layout) }
    }
    unsafe fn dealloc(&self, ptr: *mut u8, layout: Layout) {
        unsafe { System.dealloc(ptr, layout) }
    }
    unsafe fn realloc(&self, ptr: *mut u8, layout: Layout, new_size: usize) -> *mut u8 {
        LARGEST.fetch_max(new_size, Ordering::Relaxed);
        if new_size > 4 * MAX_ALLOCATION {
            return std::ptr::null_mut();
        }
        unsafe { System.realloc(ptr, layout, new_size) }
    }
}

#[global_allocator]
static ALLOC: Counting = Counting;

/// xorshift64*: reproducible from the seed, no dependency.
struct Rng(u64);

impl Rng {
    fn next(&mut self) -> u64 {
        self.0 ^= self.0 >> 12;
        self.0 ^= self.0 << 25;
        self.0 ^= self.0 >> 27;
        self.0.wrapping_mul(0x2545_f491_4f6c_dd1d)
    }
    fn below(&mut self, n: usize) -> usize {
        (self.next() % n.max(1) as u64) as usize
    }
}

const INTERESTING_BYTES: &[u8] = &[0, 1, 0x7f, 0x80, 0xff, b'\n', b'"', b'{', b'}', b'[', b']', b'.', b'-', b'\\'];
const INTERESTING_TEXT: &[&str] = &[
    "0",
    "-1",
    "4294967295",
    "18446744073709551615",
    "9223372036854775807",
    "1e308",
    "1e309",
    "NaN",
    "-inf",
    "null",
    "\"\"",
    "[]",
    "{}",
    "..",
    "/etc/passwd",
    "../../x",
    "\u{0}",
    "\u{feff}",
    "true",
    "1000000000000",
];

/// One mutation of `input`, sometimes with a piece of `other` spliced in.
fn mutate(rng: &mut Rng, input: &[u8], other: &[u8]) -> Vec<u8> {
    let mut v = input.to_vec();
    for _ in 0..1 + rng.below(4) {
        let at = rng.below(v.len() + 1);
        match rng.below(9) {
            0 if !v.is_empty() => {
                let i = rng.below(v.len());
                v[i] ^= 1 << rng.below(8);
            }
            1 if !v.is_empty() => {
                let i = rng.below(v.len());
                v[i] = INTERESTING_BYTES[rng.below(INTERESTING_BYTES.len())];
            }
            2 => {
                let t = INTERESTING_TEXT[rng.below(INTERESTING_TEXT.len())].as_bytes();
                v.splice(at..at, t.iter().copied());
            }
            3 if !v.is_empty() => {
                // Replace a run of digits (a number in text) with an interesting one.
                let t = INTERESTING_TEXT[rng.below(6)].as_bytes();
                let start = (at..v.len()).find(|&i| v[i].is_ascii_digit()).unwrap_or(at.min(v.len()));
                let end = (start..v.len()).find(|&i| !v[i].is_ascii_digit()).unwrap_or(v.len());
                v.splice(start..end, t.iter().copied());
            }
            4 if !v.is_empty() => {
                let end = (at + 1 + rng.below(16)).min(v.len());
                v.drain(at.min(end)..end);
            }
            5 if !v.is_empty() => {
                // Duplicate a chunk (repeated fields, nested structures).
                let start = rng.below(v.len());
                let end = (start + 1 + rng.below(64)).min(v.len());
                let chunk = v[start..end].to_vec();
                v.splice(at..at, chunk);
            }
            6 if !other.is_empty() => {
                let start = rng.below(other.len());
                let end = (start + 1 + rng.below(128)).min(other.len());
                v.splice(at..at, other[start..end].iter().copied());
            }
            7 => v.truncate(at),
            _ => {
                let n = 1 + rng.below(8);
                let bytes: Vec<u8> = (0..n).map(|_| rng.next() as u8).collect();
                v.splice(at..at, bytes);
            }
        }
    }
    v
}

fn budget() -> Duration {
    let secs = std::env::var("GRASPD_FUZZ_SECS").ok().and_then(|s| s.parse::<f64>().ok()).unwrap_or(0.3);
    Duration::from_secs_f64(secs.max(0.0))
}

fn seed() -> u64 {
    std::env::var("GRASPD_FUZZ_SEED").ok().and_then(|s| s.parse().ok()).unwrap_or(0x9e37_79b9_7f4a_7c15)
}

/// Runs `target` on the corpus and on mutations of it for the time budget. `target` returns
/// whether the input was accepted (for the statistics only).
fn fuzz(name: &str, corpus: Vec<Vec<u8>>, target: impl Fn(&[u8]) -> bool) {
    assert!(!corpus.is_empty());
    let mut rng =
        Rng(seed() ^ name.bytes().fold(0xcbf2_9ce4_8422_2325u64, |h, b| (h ^ b as u64).wrapping_mul(0x100_0000_01b3)));
    let deadline = Instant::now() + budget();
    let (mut runs, mut accepted) = (0usize, 0usize);
    let mut pool = corpus.clone();
    loop {
        let input = if runs < corpus.len() {
            corpus[runs].clone()
        } else {
            let a = &pool[rng.below(pool.len())];
            let b = &pool[rng.below(pool.len())];
            mutate(&mut rng, a, b)
        };
        LARGEST.store(0, Ordering::Relaxed);
        let t = Instant::now();
        let result = std::panic::catch_unwind(AssertUnwindSafe(|| target(&input)));
        let took = t.elapsed();
        let largest = LARGEST.load(Ordering::Relaxed);
        let failure = match &result {
            Err(p) => Some(format!(
                "panicked: {}",
                p.downcast_ref::<String>()
                    .cloned()
                    .or_else(|| p.downcast_ref::<&str>().map(|s| s.to_string()))
                    .unwrap_or_default()
            )),
            Ok(_) if took > MAX_INPUT_TIME => Some(format!("took {took:?}")),
            Ok(_) if largest > MAX_ALLOCATION => Some(format!("allocated {largest} bytes at once")),
            Ok(_) => None,
        };
        if let Some(why) = failure {
            let dir = Path::new(env!("CARGO_MANIFEST_DIR")).join("target/fuzz-failures");
            std::fs::create_dir_all(&dir).unwrap();
            let file = dir.join(format!("{name}-{runs}.bin"));
            std::fs::write(&file, &input).unwrap();
            panic!("fuzz target {name}: input {} {why}", file.display());
        }
        if result.unwrap_or(false) {
            accepted += 1;
            // Accepted mutants are valid inputs of their own: mutate from them too.
            if pool.len() < 256 && runs >= corpus.len() {
                pool.push(input);
            }
        }
        runs += 1;
        if runs >= corpus.len() && Instant::now() >= deadline {
            break;
        }
    }
    eprintln!("fuzz {name}: {runs} inputs, {accepted} accepted, in {:.1?}", budget());
}

fn root() -> &'static Path {
    Path::new(env!("CARGO_MANIFEST_DIR"))
}

fn read(rel: &str) -> Vec<u8> {
    std::fs::read(root().join(rel)).unwrap_or_else(|e| panic!("{rel}: {e}"))
}

#[test]
fn kortex_frame_decoder() {
    use graspd::arm::kortex::codec::{read_frame, read_frame_limited, KortexFrame, StreamDecoder};
    use graspd::arm::kortex::proto::{base, session};
    use graspd::arm::kortex::uids;
    use prost::Message;
    let session = session::CreateSessionInfo {
        username: "admin".into(),
        password: "admin".into(),
        session_inactivity_timeout: 60000,
        connection_inactivity_timeout: 2000,
    };
    let pose = base::Pose { x: 0.45, y: 0.0, z: 0.22, theta_x: 180.0, theta_y: 0.0, theta_z: 90.0 };
    let corpus: Vec<Vec<u8>> = [
        KortexFrame::request(0, 1, uids::CREATE_SESSION, session.encode_to_vec()),
        KortexFrame::request(7, 2, uids::KEEP_ALIVE, vec![]),
        KortexFrame::request(7, 3, uids::GET_MEASURED_CARTESIAN_POSE, pose.encode_to_vec()),
        KortexFrame::request(7, 4, uids::STOP, vec![]),
    ]
    .iter()
    .map(|f| f.encode().unwrap())
    .collect();
    fuzz("kortex_frame", corpus, |bytes| {
        let ok = read_frame(&mut &bytes[..]).is_ok();
        let _ = read_frame_limited(&mut &bytes[..], 1 << 20);
        if bytes.len() > 12 {
            let _ = KortexFrame::decode_body(&bytes[12..]);
        }
        // The same bytes in small chunks through the incremental decoder.
        let mut d = StreamDecoder::new();
        for chunk in bytes.chunks(5) {
            d.push(chunk);
            while let Ok(Some(f)) = d.next_frame() {
                let _ = f.encode();
                let _ = base::Pose::decode(&f.payload[..]);
            }
        }
        ok
    });
}

#[test]
fn control_socket_requests() {
    use graspd::command::{Origin, Request, UtteranceParser, Vocabulary, WireRequest};
    let corpus: Vec<Vec<u8>> = [
        r#"{"cmd":"grasp","object":"red cup"}"#,
        r#"{"cmd":"grasp","utterance":"grasp the red cup","wait":true}"#,
        r#"{"cmd":"stop"}"#,
        r#"{"cmd":"status"}"#,
        r#"{"cmd":"last","token":"abc"}"#,
        r#"{"cmd":"grasp","utterance":"please pick up the banana"}"#,
    ]
    .iter()
    .map(|s| s.as_bytes().to_vec())
    .collect();
    let objects: Vec<String> = ["red cup", "cup", "banana", "tennis ball"].iter().map(|s| s.to_string()).collect();
    let parser = UtteranceParser::new(Vocabulary::new(&objects), false);
    fuzz("control_request", corpus, |bytes| {
        let Ok(line) = std::str::from_utf8(bytes) else {
            return false;
        };
        match WireRequest::from_line(line) {
            Ok(w) => Request::from_wire(&w, &parser, Origin::Socket { uid: None, pid: None }).is_ok(),
            Err(_) => false,
        }
    });
}

#[test]
fn model_manifest() {
    let corpus = vec![
        read("target/fixtures/packages/tiny-mlp-fp32/manifest.json"),
        read("target/fixtures/packages/tiny-lm-int8/manifest.json"),
    ];
    let pkg = root().join("target/fixtures/packages/tiny-mlp-fp32");
    fuzz("manifest", corpus, |bytes| {
        let Ok(text) = std::str::from_utf8(bytes) else {
            return false;
        };
        match graspd::model::Manifest::parse(text, Path::new("manifest.json")) {
            Ok(m) => {
                let _ = m.working_memory_bytes();
                for role in graspd::model::manifest::FILE_ROLES {
                    let _ = m.file(&pkg, role);
                }
                true
            }
            Err(_) => false,
        }
    });
}

#[test]
fn config_file() {
    let corpus = vec![read("firmware_config/graspd.toml"), read("firmware_config/demo-fake-arm.toml")];
    let path = root().join("firmware_config/fuzzed.toml");
    fuzz("config", corpus, |bytes| {
        let Ok(text) = std::str::from_utf8(bytes) else {
            return false;
        };
        match graspd::config::Config::from_str_at(text, &path) {
            Ok(c) => {
                let _ = c.arm.kortex_config(&c.arm.credentials("x".into()));
                let _ = c.arm.move_timeout();
                true
            }
            Err(e) => {
                let _ = e.to_string();
                false
            }
        }
    });
}

#[test]
fn torch_file_reader() {
    let corpus: Vec<Vec<u8>> = ["labels_f32.pt", "labels_f64.pt", "labels_i64.pt", "labels_transposed.pt"]
        .iter()
        .map(|f| read(&format!("tests/eval/{f}")))
        .collect();
    fuzz("torchfile", corpus, |bytes| graspd::eval::torchfile::parse(bytes, "fuzzed.pt").is_ok());
}

#[test]
fn hand_eye_samples_file() {
    let doc = r#"{"samples":[{"base_T_gripper":[[1,0,0,0],[0,1,0,0],[0,0,1,0],[0,0,0,1]],"cam_T_target":[[1,0,0,0],[0,1,0,0],[0,0,1,0.5],[0,0,0,1]]}]}"#;
    let jsonl = "{\"robot_pose\":{\"x\":0.4,\"y\":0.0,\"z\":0.3,\"theta_x\":180,\"theta_y\":0,\"theta_z\":90},\"target_rvec\":[0,0,0.1],\"target_tvec_m\":[0,0,0.4]}\n";
    fuzz("handeye_samples", vec![doc.into(), jsonl.into()], |bytes| {
        let Ok(text) = std::str::from_utf8(bytes) else {
            return false;
        };
        graspd::geometry::handeye::parse_samples(text).is_ok()
    });
}

#[test]
fn intrinsics_yaml() {
    let corpus = vec![read("firmware_config/intrinsics.yaml"), read("tests/geometry/opencv_calib_1280x720.yaml")];
    fuzz("intrinsics", corpus, |bytes| {
        let Ok(text) = std::str::from_utf8(bytes) else {
            return false;
        };
        graspd::geometry::Intrinsics::parse(text).is_ok()
    });
}
