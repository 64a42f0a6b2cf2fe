//! Raw camera buffers → RGB.
//!
//! Output goes into the caller's `RgbImage`, which is only reallocated when the frame size
//! changes, so steady-state capture does not allocate frame buffers. (libjpeg still allocates
//! its working buffers per decode: MCU rows, or the coefficients of a progressive file.)

use image::RgbImage;

use super::{CameraError, Frame, PixelFormat, StreamFormat};

fn corrupt(msg: impl Into<String>) -> CameraError {
    CameraError::Corrupt(msg.into())
}

/// Make `img` exactly `w`×`h`, reusing its allocation when the size already fits.
fn ensure_size(img: &mut RgbImage, w: u32, h: u32) {
    if img.dimensions() != (w, h) {
        *img = RgbImage::new(w, h);
    }
}

/// The JPEG inside an MJPEG buffer: from SOI up to and including the first real EOI.
///
/// Drivers report `bytesused` larger than the JPEG (UVC cameras pad; v4l2loopback's first
/// buffers report the whole buffer), and the padding can hold stale JPEG data from an
/// earlier frame, so we walk the marker segments instead of searching for the last FFD9.
pub fn jpeg_payload(buf: &[u8]) -> Result<&[u8], CameraError> {
    if buf.len() < 4 || buf[0] != 0xFF || buf[1] != 0xD8 {
        return Err(corrupt(format!("no JPEG start-of-image marker ({} bytes)", buf.len())));
    }
    let n = buf.len();
    let mut i = 2;
    loop {
        if i >= n {
            return Err(corrupt("JPEG ends before its end-of-image marker"));
        }
        if buf[i] != 0xFF {
            return Err(corrupt(format!("JPEG: expected a marker at byte {i}, found {:#04x}", buf[i])));
        }
        while i < n && buf[i] == 0xFF {
            i += 1; // fill bytes
        }
        if i >= n {
            return Err(corrupt("JPEG ends inside a marker"));
        }
        let marker = buf[i];
        i += 1;
        match marker {
            0xD9 => return Ok(&buf[..i]),
            0xD0..=0xD7 | 0x01 => {} // stand-alone markers, no length
            0x00 | 0xD8 => return Err(corrupt(format!("JPEG: unexpected marker {marker:#04x} at byte {}", i - 1))),
            _ => {
                if i + 2 > n {
                    return Err(corrupt("JPEG ends inside a segment length"));
                }
                let len = u16::from_be_bytes([buf[i], buf[i + 1]]) as usize;
                if len < 2 || i + len > n {
                    return Err(corrupt(format!("JPEG segment {marker:#04x} at byte {} has bad length {len}", i - 2)));
                }
                i += len;
                if marker == 0xDA {
                    // Entropy-coded data follows the scan header; it ends at the first FF
                    // that is neither a stuffed 00 nor a restart marker.
                    loop {
                        match buf[i..].iter().position(|&b| b == 0xFF) {
                            None => return Err(corrupt("JPEG scan data runs to the end of the buffer (no EOI)")),
                            Some(p) => i += p,
                        }
                        if i + 1 >= n {
                            return Err(corrupt("JPEG ends inside scan data"));
                        }
                        let next = buf[i + 1];
                        if next == 0x00 || (0xD0..=0xD7).contains(&next) {
                            i += 2;
                        } else {
                            break;
                        }
                    }
                }
            }
        }
    }
}

/// Packed YUYV (4:2:2, BT.601 limited range as UVC and vivid deliver it) → RGB.
/// `stride` is the driver's bytes per line, which may exceed `2 * width`.
pub fn yuyv_to_rgb(src: &[u8], width: u32, height: u32, stride: u32, out: &mut RgbImage) -> Result<(), CameraError> {
    let (w, h) = (width as usize, height as usize);
    let stride = if stride == 0 { w * 2 } else { stride as usize };
    if w % 2 != 0 {
        return Err(corrupt(format!("YUYV width {w} is odd")));
    }
    if stride < w * 2 {
        return Err(corrupt(format!("YUYV stride {stride} is below 2×width {}", w * 2)));
    }
    let needed = if h == 0 { 0 } else { stride * (h - 1) + w * 2 };
    if src.len() < needed {
        return Err(corrupt(format!("YUYV buffer has {} bytes, {w}x{h} stride {stride} needs {needed}", src.len())));
    }
    ensure_size(out, width, height);
    let dst: &mut [u8] = out.as_mut();
    for (y, row_out) in dst.chunks_exact_mut(w * 3).enumerate() {
        let row_in = &src[y * stride..y * stride + w * 2];
        for (px_in, px_out) in row_in.chunks_exact(4).zip(row_out.chunks_exact_mut(6)) {
            let d = i32::from(px_in[1]) - 128;
            let e = i32::from(px_in[3]) - 128;
            let (rv, gv, bv) = (409 * e + 128, -100 * d - 208 * e + 128, 516 * d + 128);
            for (k, &yy) in [px_in[0], px_in[2]].iter().enumerate() {
                let c = 298 * (i32::from(yy) - 16);
                px_out[k * 3] = clamp8((c + rv) >> 8);
                px_out[k * 3 + 1] = clamp8((c + gv) >> 8);
                px_out[k * 3 + 2] = clamp8((c + bv) >> 8);
            }
        }
    }
    Ok(())
}

#[inline]
fn clamp8(v: i32) -> u8 {
    v.clamp(0, 255) as u8
}

/// Decode one JPEG into `out` with libjpeg-turbo as Pillow runs it (see `jpeg.rs`). With
/// `expected` set, a JPEG of another size is corrupt (a camera must not change size behind our back).
pub fn jpeg_to_rgb(buf: &[u8], expected: Option<(u32, u32)>, out: &mut RgbImage) -> Result<(), CameraError> {
    let jpeg = jpeg_payload(buf)?;
    super::jpeg::decode_into(jpeg, expected, out).map_err(CameraError::CorruptJpeg)
}

/// Decodes raw buffers of one negotiated stream into a reused [`Frame`].
#[derive(Debug, Clone)]
pub struct FrameDecoder {
    format: StreamFormat,
}

impl FrameDecoder {
    pub fn new(format: StreamFormat) -> Self {
        FrameDecoder { format }
    }

    pub fn format(&self) -> &StreamFormat {
        &self.format
    }

    /// Decode `raw` into `out.rgb` and set the size and format fields; the caller fills in
    /// timestamp, sequence and index. On error `out.rgb` may hold a partial picture.
    pub fn decode(&self, raw: &[u8], out: &mut Frame) -> Result<(), CameraError> {
        let f = &self.format;
        match f.pixel_format {
            PixelFormat::Yuyv => yuyv_to_rgb(raw, f.width, f.height, f.stride, &mut out.rgb)?,
            PixelFormat::Mjpeg => jpeg_to_rgb(raw, Some((f.width, f.height)), &mut out.rgb)?,
            PixelFormat::Rgb24 => {
                let n = (f.width * f.height * 3) as usize;
                if raw.len() < n {
                    return Err(corrupt(format!("RGB buffer has {} bytes, needs {n}", raw.len())));
                }
                ensure_size(&mut out.rgb, f.width, f.height);
                out.rgb.as_mut().copy_from_slice(&raw[..n]);
            }
        }
        out.width = f.width;
        out.height = f.height;
        out.pixel_format = f.pixel_format;
        Ok(())
    }
}

#[cfg(test)]
pub(crate) mod tests {
    use super::*;
    use image::codecs::jpeg::JpegEncoder;
    use image::Rgb;

    /// A test picture with structure in both axes, so that scaling or swaps show.
    pub(crate) fn pattern(w: u32, h: u32) -> RgbImage {
        RgbImage::from_fn(w, h, |x, y| {
            Rgb([(x * 255 / w.max(1)) as u8, (y * 255 / h.max(1)) as u8, ((x ^ y) & 0xFF) as u8])
        })
    }

    pub(crate) fn jpeg_of(img: &RgbImage, quality: u8) -> Vec<u8> {
        let mut out = Vec::new();
        JpegEncoder::new_with_quality(&mut out, quality).encode_image(img).unwrap();
        out
    }

    /// BT.601 limited-range RGB → YUV, to build YUYV buffers with known content.
    fn rgb_to_yuv(r: u8, g: u8, b: u8) -> (u8, u8, u8) {
        let (r, g, b) = (r as f64, g as f64, b as f64);
        let y = 16.0 + (65.738 * r + 129.057 * g + 25.064 * b) / 256.0;
        let u = 128.0 + (-37.945 * r - 74.494 * g + 112.439 * b) / 256.0;
        let v = 128.0 + (112.439 * r - 94.154 * g - 18.285 * b) / 256.0;
        (y.round() as u8, u.round() as u8, v.round() as u8)
    }

    #[test]
    fn yuyv_primaries_and_grey_convert_back() {
        // pairs of equal pixels so 4:2:2 subsampling loses nothing
        let colours = [(255u8, 0u8, 0u8), (0, 255, 0), (0, 0, 255), (128, 128, 128), (0, 0, 0), (255, 255, 255)];
        let (w, h, stride) = (colours.len() as u32 * 2, 2u32, 40u32); // padded stride
        let mut buf = vec![0xAAu8; (stride * h) as usize];
        for y in 0..h as usize {
            for (i, &(r, g, b)) in colours.iter().enumerate() {
                let (yy, u, v) = rgb_to_yuv(r, g, b);
                buf[y * stride as usize + i * 4..][..4].copy_from_slice(&[yy, u, yy, v]);
            }
        }
        let mut out = RgbImage::new(0, 0);
        yuyv_to_rgb(&buf, w, h, stride, &mut out).unwrap();
        for (i, &(r, g, b)) in colours.iter().enumerate() {
            for x in [2 * i as u32, 2 * i as u32 + 1] {
                let p = out.get_pixel(x, 1).0;
                for (got, want) in p.iter().zip([r, g, b]) {
                    assert!(
                        (*got as i32 - want as i32).abs() <= 2,
                        "colour {i} x {x}: got {p:?}, want {:?}",
                        (r, g, b)
                    );
                }
            }
        }
    }

    #[test]
    fn yuyv_reuses_the_output_buffer() {
        let buf = vec![128u8; 64 * 8 * 2];
        let mut out = RgbImage::new(0, 0);
        yuyv_to_rgb(&buf, 64, 8, 0, &mut out).unwrap();
        let ptr = out.as_raw().as_ptr();
        yuyv_to_rgb(&buf, 64, 8, 0, &mut out).unwrap();
        assert_eq!(out.as_raw().as_ptr(), ptr, "second frame of the same size must not reallocate");
    }

    #[test]
    fn short_or_malformed_yuyv_is_corrupt_not_a_panic() {
        let mut out = RgbImage::new(0, 0);
        assert!(yuyv_to_rgb(&[0u8; 100], 64, 8, 0, &mut out).unwrap_err().is_corrupt());
        assert!(yuyv_to_rgb(&[0u8; 2000], 63, 8, 0, &mut out).unwrap_err().is_corrupt());
        assert!(yuyv_to_rgb(&[0u8; 2000], 64, 8, 100, &mut out).unwrap_err().is_corrupt());
    }

    #[test]
    fn jpeg_decodes_close_to_the_source_and_ignores_trailing_garbage() {
        let img = pattern(96, 64);
        let mut buf = jpeg_of(&img, 95);
        let jpeg_len = buf.len();
        // padding as v4l2loopback/UVC deliver it: zeros, random bytes and a stale EOI
        buf.extend(std::iter::repeat_n(0u8, 1000));
        buf.extend([0xFF, 0xD8, 0x12, 0xFF, 0xD9, 0x77]);
        assert_eq!(jpeg_payload(&buf).unwrap().len(), jpeg_len);
        let mut out = RgbImage::new(0, 0);
        jpeg_to_rgb(&buf, Some((96, 64)), &mut out).unwrap();
        let mean_err: f64 =
            img.as_raw().iter().zip(out.as_raw()).map(|(a, b)| (*a as f64 - *b as f64).abs()).sum::<f64>()
                / img.as_raw().len() as f64;
        assert!(mean_err < 6.0, "mean abs error {mean_err}");
    }

    #[test]
    fn corrupt_jpegs_are_reported_as_corrupt() {
        let good = jpeg_of(&pattern(32, 32), 80);
        let mut out = RgbImage::new(0, 0);
        let truncated = &good[..good.len() / 2];
        let mut no_soi = good.clone();
        no_soi[1] = 0x00;
        let mut bad_len = good.clone();
        bad_len[4] = 0xFF; // first segment length → far beyond the buffer
        bad_len[5] = 0xFF;
        for (name, b) in
            [("truncated", truncated), ("no SOI", &no_soi[..]), ("bad length", &bad_len[..]), ("empty", &[][..])]
        {
            let e = jpeg_to_rgb(b, None, &mut out).unwrap_err();
            assert!(e.is_corrupt(), "{name}: {e}");
        }
        // right JPEG, wrong size for the negotiated stream
        assert!(jpeg_to_rgb(&good, Some((64, 32)), &mut out).unwrap_err().to_string().contains("negotiated at 64x32"));
    }

    /// target/fixtures/jpeg (models/make_jpeg_cases.py, run by make_fixtures.sh): JPEGs that
    /// Pillow encoded at 4:4:4, 4:2:2, 4:2:0 and grayscale, several qualities, odd sizes and
    /// progressive, each with Pillow's own decode as PNG.
    fn pillow_cases() -> (std::path::PathBuf, Vec<serde_json::Value>) {
        let dir = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("target/fixtures/jpeg");
        let text = std::fs::read_to_string(dir.join("cases.json"))
            .unwrap_or_else(|e| panic!("{}/cases.json: {e} (run models/make_fixtures.sh)", dir.display()));
        (dir, serde_json::from_str(&text).unwrap())
    }

    #[test]
    fn jpeg_decode_is_pillows_pixel_for_pixel() {
        let (dir, cases) = pillow_cases();
        let subs: std::collections::BTreeSet<&str> = cases.iter().map(|c| c["subsampling"].as_str().unwrap()).collect();
        assert_eq!(subs.into_iter().collect::<Vec<_>>(), ["420", "422", "444", "gray"]);
        let mut out = RgbImage::new(0, 0);
        let mut image_crate_differs = 0;
        for c in &cases {
            let name = c["case"].as_str().unwrap();
            let jpg = std::fs::read(dir.join(c["jpg"].as_str().unwrap())).unwrap();
            let want = image::open(dir.join(c["png"].as_str().unwrap())).unwrap().to_rgb8();
            jpeg_to_rgb(&jpg, None, &mut out).unwrap();
            assert_eq!(out.dimensions(), want.dimensions(), "{name}");
            let diff = out.as_raw().iter().zip(want.as_raw()).filter(|(a, b)| a != b).count();
            assert_eq!(diff, 0, "{name}: {diff} of {} values differ from Pillow's decode", want.as_raw().len());
            // The path files take (infer, eval) is the same decoder.
            let tmp = tempfile::NamedTempFile::new().unwrap();
            std::fs::write(tmp.path(), &jpg).unwrap();
            assert!(super::super::jpeg::open_rgb(tmp.path()).unwrap() == want, "{name}: open_rgb");
            let other = image::load_from_memory(&jpg).unwrap().to_rgb8();
            image_crate_differs += usize::from(other != want);
        }
        // The test can fail: the `image` crate's decoder (zune-jpeg, graspd's decoder before)
        // does not give Pillow's pixels on these files.
        assert!(
            image_crate_differs > cases.len() / 2,
            "{image_crate_differs} of {} differ with zune-jpeg",
            cases.len()
        );
    }

    #[test]
    fn cmyk_and_truncated_jpegs_are_refused_with_a_reason() {
        let good = jpeg_of(&pattern(64, 48), 90);
        let mut out = RgbImage::new(0, 0);
        // Cut inside the entropy-coded data and close with an EOI: libjpeg would pad with grey.
        let mut cut = good[..good.len() * 2 / 3].to_vec();
        cut.extend([0xFF, 0xD9]);
        let e = jpeg_to_rgb(&cut, None, &mut out).unwrap_err().to_string();
        assert!(e.contains("truncated") || e.contains("JPEG"), "{e}");
        assert!(jpeg_to_rgb(&cut, None, &mut out).unwrap_err().is_corrupt());
        let (dir, _) = pillow_cases();
        let cmyk = std::fs::read(dir.join("cmyk.jpg")).unwrap();
        let e = jpeg_to_rgb(&cmyk, None, &mut out).unwrap_err().to_string();
        assert!(e.contains("CMYK"), "{e}");
    }

    #[test]
    fn frame_decoder_fills_frame_fields() {
        let fmt = StreamFormat { pixel_format: PixelFormat::Mjpeg, width: 32, height: 16, stride: 0, fps: 30.0 };
        let dec = FrameDecoder::new(fmt);
        let mut f = Frame::empty();
        dec.decode(&jpeg_of(&pattern(32, 16), 90), &mut f).unwrap();
        assert_eq!((f.width, f.height, f.pixel_format), (32, 16, PixelFormat::Mjpeg));
        assert_eq!(f.rgb.dimensions(), (32, 16));
    }
}
