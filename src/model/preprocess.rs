//! Image preprocessing, bit-exact with what the reference feeds the model:
//! Pillow's BICUBIC resample (antialiased, fixed-point, horizontal pass then
//! vertical pass through an 8-bit intermediate) and SigLIP normalisation.
//!
//! Why re-implement Pillow: the model was trained and evaluated on Pillow's
//! output; a different bicubic (e.g. a float kernel without Pillow's rounding)
//! moves pixels by one or two LSB and can flip a greedy `<loc>` token.

use image::RgbImage;

/// Pillow: `PRECISION_BITS = 32 - 8 - 2`.
const PRECISION_BITS: u32 = 22;

fn bicubic(x: f64) -> f64 {
    const A: f64 = -0.5;
    let x = x.abs();
    if x < 1.0 {
        ((A + 2.0) * x - (A + 3.0)) * x * x + 1.0
    } else if x < 2.0 {
        (((x - 5.0) * x + 8.0) * x - 4.0) * A
    } else {
        0.0
    }
}

/// Per-output-pixel source window and fixed-point weights (Pillow's `precompute_coeffs`
/// followed by `normalize_coeffs_8bpc`).
struct Coeffs {
    ksize: usize,
    /// (first source index, number of taps) per output pixel.
    bounds: Vec<(usize, usize)>,
    weights: Vec<i32>,
}

fn coeffs(in_size: usize, out_size: usize) -> Coeffs {
    const SUPPORT: f64 = 2.0;
    let scale = in_size as f64 / out_size as f64;
    let filterscale = scale.max(1.0);
    let support = SUPPORT * filterscale;
    let ksize = support.ceil() as usize * 2 + 1;
    let mut bounds = Vec::with_capacity(out_size);
    let mut weights = vec![0i32; out_size * ksize];
    let mut k = vec![0f64; ksize];
    for xx in 0..out_size {
        let center = (xx as f64 + 0.5) * scale;
        let ss = 1.0 / filterscale;
        // C's (int) cast truncates toward zero; the max/min clamp follows.
        let xmin = ((center - support + 0.5) as i64).max(0) as usize;
        let xmax = ((center + support + 0.5) as i64).min(in_size as i64) as usize - xmin;
        let mut ww = 0.0;
        for (x, kx) in k.iter_mut().enumerate().take(xmax) {
            let w = bicubic((x as f64 + xmin as f64 - center + 0.5) * ss);
            *kx = w;
            ww += w;
        }
        for x in 0..ksize {
            let w = if x < xmax && ww != 0.0 {
                k[x] / ww
            } else if x < xmax {
                k[x]
            } else {
                0.0
            };
            let fixed = w * (1u32 << PRECISION_BITS) as f64;
            weights[xx * ksize + x] = if w < 0.0 { (-0.5 + fixed) as i32 } else { (0.5 + fixed) as i32 };
        }
        bounds.push((xmin, xmax));
    }
    Coeffs { ksize, bounds, weights }
}

/// Pillow accumulates in a C `int`: with 22 fractional bits and 8-bit samples the sums fit
/// (255 · 1.3 · 2^22 < 2^31 for the bicubic kernel), so i32 is exact and the same as Pillow.
#[inline]
fn clip8(v: i32) -> u8 {
    (v >> PRECISION_BITS).clamp(0, 255) as u8
}

/// `rows` (w x h RGB) transposed: pixel (x, y) moves to index x * h + y.
fn transpose_rgb(rows: &[u8], w: usize, h: usize) -> Vec<u8> {
    let mut t = vec![0u8; rows.len()];
    for (y, row) in rows.chunks_exact(w * 3).enumerate() {
        for (x, px) in row.chunks_exact(3).enumerate() {
            t[(x * h + y) * 3..][..3].copy_from_slice(px);
        }
    }
    t
}

/// Pillow's horizontal pass (`ImagingResampleHorizontal_8bpc`) over `h` rows of width `in_w`.
/// Per output column the taps run over whole source columns: on the transposed image each
/// column is one contiguous run, so `acc += column * k` vectorises as the vertical pass does
/// (3-4x faster than tap by tap per pixel). Integer sums are exact in any order (see `clip8`),
/// so the bytes are Pillow's.
fn horizontal_pass(rows: &[u8], in_w: usize, h: usize, horiz: &Coeffs, out_w: usize) -> Vec<u8> {
    let cols = transpose_rgb(rows, in_w, h);
    let run = h * 3;
    let mut out_t = vec![0u8; out_w * run];
    for (xx, out_col) in out_t.chunks_exact_mut(run).enumerate() {
        let (xmin, n) = horiz.bounds[xx];
        accumulate(&cols[xmin * run..(xmin + n) * run], &horiz.weights[xx * horiz.ksize..][..n], out_col);
    }
    transpose_rgb(&out_t, h, out_w)
}

/// out = clip8(half + sum over taps t of src[t] * k[t]) element-wise, where `src` holds the
/// taps' runs back to back (`k.len()` runs of `out.len()` bytes): both passes' inner loop.
fn accumulate(src: &[u8], k: &[i32], out: &mut [u8]) {
    #[cfg(target_arch = "x86_64")]
    if std::is_x86_feature_detected!("avx2") {
        // SAFETY: the CPU has AVX2 (checked just above).
        return unsafe { accumulate_avx2(src, k, out) };
    }
    accumulate_any(src, k, out)
}

/// The baseline x86-64 target has no 32-bit vector multiply (SSE4.1): with AVX2 the loop runs
/// 8 lanes at a time, ~4x faster.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2")]
unsafe fn accumulate_avx2(src: &[u8], k: &[i32], out: &mut [u8]) {
    accumulate_any(src, k, out)
}

#[inline(always)]
fn accumulate_any(src: &[u8], k: &[i32], out: &mut [u8]) {
    const CHUNK: usize = 256; // the i32 accumulators stay in L1
    let half = 1i32 << (PRECISION_BITS - 1);
    let run = out.len();
    let mut acc = [0i32; CHUNK];
    for start in (0..run).step_by(CHUNK) {
        let len = CHUNK.min(run - start);
        let acc = &mut acc[..len];
        acc.fill(half);
        for (t, &kt) in k.iter().enumerate() {
            for (a, &v) in acc.iter_mut().zip(&src[t * run + start..][..len]) {
                *a += v as i32 * kt;
            }
        }
        for (o, &a) in out[start..start + len].iter_mut().zip(acc.iter()) {
            *o = clip8(a);
        }
    }
}

/// `PIL.Image.resize((w, h), Image.BICUBIC)` for an RGB image.
pub fn resize_bicubic(src: &RgbImage, out_w: u32, out_h: u32) -> RgbImage {
    let (in_w, in_h) = (src.width() as usize, src.height() as usize);
    let (out_w, out_h) = (out_w as usize, out_h as usize);
    let horiz = coeffs(in_w, out_w);
    let vert = coeffs(in_h, out_h);
    let need_h = out_w != in_w;
    let need_v = out_h != in_h;

    // Horizontal pass over only the rows the vertical pass will read.
    let (row_first, row_last) = if need_v {
        let (f, _) = vert.bounds[0];
        let (l, n) = vert.bounds[out_h - 1];
        (f, l + n)
    } else {
        (0, in_h)
    };
    let src_raw = src.as_raw();
    let tmp_h = row_last - row_first;
    let tmp_w = if need_h { out_w } else { in_w };
    let tmp = if need_h {
        horizontal_pass(&src_raw[row_first * in_w * 3..row_last * in_w * 3], in_w, tmp_h, &horiz, out_w)
    } else {
        src_raw[row_first * in_w * 3..row_last * in_w * 3].to_vec()
    };
    if !need_v {
        return RgbImage::from_raw(tmp_w as u32, tmp_h as u32, tmp).expect("buffer sized above");
    }
    // Vertical pass a whole row at a time: the taps' rows are contiguous in `tmp`, and the sum
    // order per sample (tap by tap) is Pillow's, so the result is the same integer.
    let stride = tmp_w * 3;
    let mut out = vec![0u8; out_w * out_h * 3];
    for (yy, out_row) in out.chunks_exact_mut(stride).enumerate() {
        let (ymin, n) = vert.bounds[yy];
        let ymin = ymin - row_first;
        accumulate(&tmp[ymin * stride..(ymin + n) * stride], &vert.weights[yy * vert.ksize..][..n], out_row);
    }
    RgbImage::from_raw(out_w as u32, out_h as u32, out).expect("buffer sized above")
}

/// The VCoT demo's working image: the top-left square of side min(w, h), resized to
/// `size` (416). A camera-specific region of interest is the geometry stage's job;
/// this is the reference behaviour used on recorded frames and datasets.
pub fn working_image(img: &RgbImage, size: u32) -> RgbImage {
    let m = img.width().min(img.height());
    working_image_from(img, 0, 0, m, size)
}

/// The working image from a square region of interest (left, top, side) of the
/// camera frame (`geometry::WorkingImageMap` describes the same region).
pub fn working_image_from(img: &RgbImage, x0: u32, y0: u32, side: u32, size: u32) -> RgbImage {
    let square = image::imageops::crop_imm(img, x0, y0, side, side).to_image();
    if side == size {
        square
    } else {
        resize_bicubic(&square, size, size)
    }
}

/// SigLIP input: resize to `size`² (Pillow bicubic), ×1/255 (in f64, then f32, as
/// numpy does), (x − mean)/std, channels first. Returns `3·size·size` floats.
pub fn siglip_pixels(img: &RgbImage, size: u32, mean: [f32; 3], std: [f32; 3]) -> Vec<f32> {
    let resized;
    let img = if img.width() == size && img.height() == size {
        img
    } else {
        resized = resize_bicubic(img, size, size);
        &resized
    };
    // 256 possible values per channel: a table, computed exactly as per pixel before.
    let lut: [[f32; 256]; 3] =
        std::array::from_fn(|c| std::array::from_fn(|v| ((v as f64 * (1.0 / 255.0)) as f32 - mean[c]) / std[c]));
    let plane = (size * size) as usize;
    let mut out = vec![0f32; 3 * plane];
    let (r, rest) = out.split_at_mut(plane);
    let (g, b) = rest.split_at_mut(plane);
    for (i, px) in img.as_raw().chunks_exact(3).enumerate() {
        r[i] = lut[0][px[0] as usize];
        g[i] = lut[1][px[1] as usize];
        b[i] = lut[2][px[2] as usize];
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    fn gradient(w: u32, h: u32) -> RgbImage {
        RgbImage::from_fn(w, h, |x, y| image::Rgb([(x * 7 % 256) as u8, (y * 5 % 256) as u8, ((x + y) % 256) as u8]))
    }

    /// Pillow's horizontal pass as Pillow writes it, pixel by pixel and tap by tap.
    fn horizontal_direct(rows: &[u8], in_w: usize, h: usize, horiz: &Coeffs, out_w: usize) -> Vec<u8> {
        let half = 1i32 << (PRECISION_BITS - 1);
        let mut out = vec![0u8; out_w * h * 3];
        for (y, out_row) in out.chunks_exact_mut(out_w * 3).enumerate() {
            let row = &rows[y * in_w * 3..][..in_w * 3];
            for (xx, px) in out_row.chunks_exact_mut(3).enumerate() {
                let (xmin, n) = horiz.bounds[xx];
                let mut s = [half; 3];
                for (t, &kx) in horiz.weights[xx * horiz.ksize..][..n].iter().enumerate() {
                    for c in 0..3 {
                        s[c] += row[(xmin + t) * 3 + c] as i32 * kx;
                    }
                }
                for c in 0..3 {
                    px[c] = clip8(s[c]);
                }
            }
        }
        out
    }

    #[test]
    fn horizontal_pass_equals_the_direct_form() {
        let mut seed = 0x2545_F491_4F6C_DD1D_u64;
        for (in_w, h, out_w) in [(416, 9, 224), (190, 7, 224), (640, 3, 416), (7, 5, 3), (3, 4, 11), (224, 2, 224)] {
            let rows: Vec<u8> = (0..in_w * h * 3)
                .map(|_| {
                    seed ^= seed << 13;
                    seed ^= seed >> 7;
                    seed ^= seed << 17;
                    (seed >> 24) as u8
                })
                .collect();
            let c = coeffs(in_w, out_w);
            assert_eq!(
                horizontal_pass(&rows, in_w, h, &c, out_w),
                horizontal_direct(&rows, in_w, h, &c, out_w),
                "{in_w}->{out_w}"
            );
        }
    }

    #[test]
    fn weights_sum_to_one_in_fixed_point() {
        for (i, o) in [(416, 224), (100, 224), (640, 416), (7, 3)] {
            let c = coeffs(i, o);
            for xx in 0..o {
                let s: i64 = c.weights[xx * c.ksize..][..c.ksize].iter().map(|&w| w as i64).sum();
                assert!((s - (1 << PRECISION_BITS)).abs() <= c.ksize as i64, "{i}->{o} at {xx}: {s}");
            }
        }
    }

    #[test]
    fn constant_image_stays_constant() {
        let img = RgbImage::from_pixel(416, 416, image::Rgb([10, 128, 250]));
        for (w, h) in [(224, 224), (600, 300)] {
            let out = resize_bicubic(&img, w, h);
            assert!(out.pixels().all(|p| p.0 == [10, 128, 250]));
        }
    }

    #[test]
    fn same_size_is_identity() {
        let img = gradient(50, 40);
        assert_eq!(resize_bicubic(&img, 50, 40), img);
    }

    #[test]
    fn working_image_is_top_left_square() {
        let img = gradient(640, 480);
        let w = working_image(&img, 480);
        assert_eq!(w.dimensions(), (480, 480));
        assert_eq!(w.get_pixel(479, 0), img.get_pixel(479, 0));
    }

    #[test]
    fn siglip_range_and_layout() {
        let img = RgbImage::from_fn(224, 224, |x, _| image::Rgb([if x < 112 { 0 } else { 255 }, 255, 0]));
        let px = siglip_pixels(&img, 224, [0.5; 3], [0.5; 3]);
        assert_eq!(px.len(), 3 * 224 * 224);
        assert_eq!(px[0], -1.0); // R plane, x = 0
        assert_eq!(px[200], 1.0); // R plane, x = 200
        assert_eq!(px[224 * 224], 1.0); // G plane
        assert_eq!(px[2 * 224 * 224], -1.0); // B plane
    }
}
