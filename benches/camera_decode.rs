//! Decode + conversion cost per frame: graspd's YUYV→RGB and MJPEG→RGB (reused output
//! buffer) against a baseline that allocates per frame (image::load_from_memory for JPEG,
//! a floating-point per-pixel YUYV conversion into a fresh image).
//!
//! `cargo bench --no-default-features --bench camera_decode`

use std::hint::black_box;
use std::time::Instant;

use graspd::camera::decode::{jpeg_to_rgb, yuyv_to_rgb};
use image::{Rgb, RgbImage};

fn scene(w: u32, h: u32) -> RgbImage {
    // gradients + edges, roughly as compressible as a real workcell picture
    RgbImage::from_fn(w, h, |x, y| {
        let edge = if ((x / 40) + (y / 30)) % 3 == 0 { 90 } else { 0 };
        Rgb([((x * 255 / w) as u8).wrapping_add(edge), (y * 255 / h) as u8, (((x + y) / 4) % 256) as u8])
    })
}

fn yuyv_of(img: &RgbImage) -> Vec<u8> {
    let mut out = Vec::with_capacity((img.width() * img.height() * 2) as usize);
    for row in img.rows() {
        let px: Vec<_> = row.collect();
        for pair in px.chunks(2) {
            let yuv = |p: &Rgb<u8>| {
                let (r, g, b) = (p[0] as f64, p[1] as f64, p[2] as f64);
                (
                    16.0 + (65.738 * r + 129.057 * g + 25.064 * b) / 256.0,
                    128.0 + (-37.945 * r - 74.494 * g + 112.439 * b) / 256.0,
                    128.0 + (112.439 * r - 94.154 * g - 18.285 * b) / 256.0,
                )
            };
            let (y0, u, v) = yuv(pair[0]);
            let (y1, _, _) = yuv(pair[1]);
            out.extend([y0 as u8, u as u8, y1 as u8, v as u8]);
        }
    }
    out
}

fn baseline_yuyv(src: &[u8], w: u32, h: u32) -> RgbImage {
    let mut img = RgbImage::new(w, h);
    for (i, px) in src.chunks_exact(4).enumerate() {
        let (u, v) = (px[1] as f32 - 128.0, px[3] as f32 - 128.0);
        for k in 0..2 {
            let c = 1.164 * (px[k * 2] as f32 - 16.0);
            let p = Rgb([
                (c + 1.596 * v).clamp(0.0, 255.0) as u8,
                (c - 0.392 * u - 0.813 * v).clamp(0.0, 255.0) as u8,
                (c + 2.017 * u).clamp(0.0, 255.0) as u8,
            ]);
            let n = (i * 2 + k) as u32;
            img.put_pixel(n % w, n / w, p);
        }
    }
    img
}

fn time_ms(iters: u32, mut f: impl FnMut()) -> f64 {
    f(); // warm: first call sizes the output buffers
    let t = Instant::now();
    for _ in 0..iters {
        f();
    }
    t.elapsed().as_secs_f64() * 1000.0 / iters as f64
}

fn main() {
    println!("{:<22} {:>10} {:>9} {:>14} {:>8}", "case", "ms/frame", "frames/s", "baseline ms", "speedup");
    for (w, h) in [(1280u32, 720u32), (1920, 1080)] {
        let img = scene(w, h);
        let iters = if w > 1280 { 20 } else { 40 };
        let yuyv = yuyv_of(&img);
        let mut out = RgbImage::new(0, 0);
        let ours = time_ms(iters, || yuyv_to_rgb(black_box(&yuyv), w, h, w * 2, &mut out).unwrap());
        let base = time_ms(iters, || drop(black_box(baseline_yuyv(black_box(&yuyv), w, h))));
        println!(
            "{:<22} {:>10.2} {:>9.1} {:>14.2} {:>7.2}x",
            format!("YUYV {w}x{h}"),
            ours,
            1000.0 / ours,
            base,
            base / ours
        );
        let mut jpeg = Vec::new();
        image::codecs::jpeg::JpegEncoder::new_with_quality(&mut jpeg, 85).encode_image(&img).unwrap();
        let ours = time_ms(iters, || jpeg_to_rgb(black_box(&jpeg), Some((w, h)), &mut out).unwrap());
        let base = time_ms(iters, || {
            drop(black_box(image::load_from_memory_with_format(&jpeg, image::ImageFormat::Jpeg).unwrap().to_rgb8()))
        });
        println!(
            "{:<22} {:>10.2} {:>9.1} {:>14.2} {:>7.2}x",
            format!("MJPEG {w}x{h} ({} KB)", jpeg.len() / 1024),
            ours,
            1000.0 / ours,
            base,
            base / ours
        );
    }
}
