//! Kortex codec cost per frame, against a plain prost encode/decode of the
//! same `Frame` message as the baseline. Run: `cargo bench --no-default-features --bench arm_codec`.

use std::hint::black_box;
use std::time::Instant;

use graspd::arm::kortex::client::reach_pose_action;
use graspd::arm::kortex::codec::{read_frame, KortexFrame};
use graspd::arm::kortex::proto::{base, FrameMsg, HeaderMsg};
use graspd::arm::kortex::uids;
use prost::Message;

const N: u32 = 100_000;
const ROUNDS: usize = 9;

/// Best of several rounds: the build machine is shared, and the minimum is
/// the least disturbed estimate.
fn time_ns(mut f: impl FnMut()) -> f64 {
    for _ in 0..N / 10 {
        f(); // warm-up
    }
    (0..ROUNDS)
        .map(|_| {
            let t = Instant::now();
            for _ in 0..N {
                f();
            }
            t.elapsed().as_nanos() as f64 / f64::from(N)
        })
        .fold(f64::INFINITY, f64::min)
}

fn main() {
    let pose = base::Pose { x: 0.5, y: 0.1, z: 0.13, theta_x: 180.0, theta_y: 0.0, theta_z: -60.0 };
    let payload =
        reach_pose_action(&pose, Some(base::CartesianSpeed { translation: 0.1, orientation: 30.0 })).encode_to_vec();
    let frame = KortexFrame::request(7, 3, uids::EXECUTE_ACTION, payload.clone());
    let msg = FrameMsg {
        header: Some(HeaderMsg {
            frame_info: frame.frame_info.to_word(),
            message_info: frame.message_info.to_word(),
            service_info: frame.service_info.to_word(),
            payload_info: payload.len() as u32,
        }),
        payload: payload.clone(),
    };
    let wire = frame.encode().unwrap();
    let body = msg.encode_to_vec();

    let base_enc = time_ns(|| {
        black_box(black_box(&msg).encode_to_vec());
    });
    let ours_enc = time_ns(|| {
        black_box(black_box(&frame).encode().unwrap());
    });
    let base_dec = time_ns(|| {
        black_box(FrameMsg::decode(black_box(&body[..])).unwrap());
    });
    let ours_body = time_ns(|| {
        black_box(KortexFrame::decode_body(black_box(&body[..])).unwrap());
    });
    let ours_dec = time_ns(|| {
        black_box(read_frame(&mut black_box(&wire[..])).unwrap());
    });
    println!(
        "ExecuteAction frame: {} bytes on the wire ({} payload), best of {ROUNDS} x {N} iterations",
        wire.len(),
        payload.len()
    );
    println!("encode: plain prost {base_enc:7.1} ns/frame | Kortex codec (typed header + prefix) {ours_enc:7.1} ns/frame | ratio {:.2}", ours_enc / base_enc);
    println!("decode: plain prost {base_dec:7.1} ns/frame | KortexFrame::decode_body (checks + typed header) {ours_body:7.1} ns/frame | ratio {:.2}", ours_body / base_dec);
    println!("decode: plain prost {base_dec:7.1} ns/frame | read_frame from a byte stream (prefix, body buffer, decode) {ours_dec:7.1} ns/frame | ratio {:.2}", ours_dec / base_dec);
}
