//! Preprocessing cost per query: graspd's Pillow-exact bicubic (`resize_bicubic`, both passes
//! as whole-run integer accumulations) against the `image` crate's own bicubic
//! (`imageops::resize` with CatmullRom, the same kernel and support in floating point), on the
//! three resizes of a query from a 640x480 camera frame.
//!
//! `cargo bench --no-default-features --bench preprocess`

use std::hint::black_box;
use std::time::Instant;

use graspd::model::preprocess::resize_bicubic;
use image::imageops::{self, FilterType};
use image::{Rgb, RgbImage};

fn scene(w: u32, h: u32) -> RgbImage {
    RgbImage::from_fn(w, h, |x, y| {
        let edge = if ((x / 40) + (y / 30)) % 3 == 0 { 90 } else { 0 };
        Rgb([((x * 255 / w) as u8).wrapping_add(edge), (y * 255 / h) as u8, (((x + y) / 4) % 256) as u8])
    })
}

/// Median of 9 rounds of `iters` calls, in ms per call (the shared VM's speed drifts).
fn time_ms(iters: u32, mut f: impl FnMut()) -> f64 {
    f();
    let mut rounds: Vec<f64> = (0..9)
        .map(|_| {
            let t = Instant::now();
            for _ in 0..iters {
                f();
            }
            t.elapsed().as_secs_f64() * 1000.0 / iters as f64
        })
        .collect();
    rounds.sort_by(f64::total_cmp);
    rounds[4]
}

fn main() {
    let frame = scene(640, 480);
    let square = imageops::crop_imm(&frame, 0, 0, 480, 480).to_image();
    let working = resize_bicubic(&square, 416, 416);
    let crop = imageops::crop_imm(&working, 100, 80, 190, 190).to_image();
    let cases: [(&str, &RgbImage, u32); 3] = [
        ("frame 480² -> working 416²", &square, 416),
        ("working 416² -> 224²", &working, 224),
        ("crop 190² -> 224²", &crop, 224),
    ];
    println!("{:<28} {:>12} {:>14} {:>9}", "resize", "graspd ms", "image crate ms", "speed-up");
    let (mut ours_total, mut base_total) = (0.0, 0.0);
    for (name, img, size) in cases {
        let ours = time_ms(20, || {
            black_box(resize_bicubic(black_box(img), size, size));
        });
        let base = time_ms(20, || {
            black_box(imageops::resize(black_box(img), size, size, FilterType::CatmullRom));
        });
        println!("{name:<28} {ours:>12.3} {base:>14.3} {:>8.2}x", base / ours);
        ours_total += ours;
        base_total += base;
    }
    println!("{:<28} {ours_total:>12.3} {base_total:>14.3} {:>8.2}x", "per query", base_total / ours_total);
}
