//! JPEG → RGB, pixel for pixel as Pillow decodes it.
//!
//! The official VCoT-Grasp code opens images with PIL, whose JPEG decoder is libjpeg-turbo with
//! the islow integer IDCT and fancy (triangle-filter) chroma upsampling. Another decoder (the
//! `image` crate, zune-jpeg) differs by 1–4 levels on a large share of pixels, enough to change
//! detect tokens. So every JPEG graspd reads (files, recorded frames, MJPEG camera frames) goes
//! through libjpeg-turbo with those settings (jpeg_turbo.c, linked against Debian's
//! libjpeg62-turbo; tested against the venv's Pillow on every subsampling in `decode.rs`).

use std::ffi::{c_char, c_int, c_uint, c_ulong};

use image::RgbImage;

#[derive(Debug, thiserror::Error)]
pub enum JpegError {
    #[error("JPEG: {0}")]
    Corrupt(String),
    #[error("JPEG: {0}")]
    Unsupported(String),
}

/// Why [`open_rgb`] could not read an image file.
#[derive(Debug, thiserror::Error)]
pub enum OpenImageError {
    #[error("{}: {source}", path.display())]
    Io {
        path: std::path::PathBuf,
        #[source]
        source: std::io::Error,
    },
    #[error("{}: {source}", path.display())]
    Jpeg {
        path: std::path::PathBuf,
        #[source]
        source: JpegError,
    },
    #[error("{}: {source}", path.display())]
    Image {
        path: std::path::PathBuf,
        #[source]
        source: image::ImageError,
    },
}

extern "C" {
    fn graspd_jpeg_decode(
        data: *const u8,
        len: c_ulong,
        out: *mut u8,
        out_cap: usize,
        width: *mut c_uint,
        height: *mut c_uint,
        components: *mut c_int,
        msg: *mut c_char,
        msg_cap: usize,
    ) -> c_int;
}

/// Width and height from the JPEG's header.
pub fn dimensions(jpeg: &[u8]) -> Result<(u32, u32), JpegError> {
    call(jpeg, None)
}

/// Decode `jpeg` into `out` (resized only when the size changes). With `expected` set, a JPEG of
/// another size is refused before any pixel is written.
pub fn decode_into(jpeg: &[u8], expected: Option<(u32, u32)>, out: &mut RgbImage) -> Result<(), JpegError> {
    let (w, h) = call(jpeg, None)?;
    if let Some((ew, eh)) = expected {
        if (w, h) != (ew, eh) {
            return Err(JpegError::Corrupt(format!("JPEG is {w}x{h}, the stream was negotiated at {ew}x{eh}")));
        }
    }
    if out.dimensions() != (w, h) {
        *out = RgbImage::new(w, h);
    }
    call(jpeg, Some(out.as_mut()))?;
    Ok(())
}

fn call(jpeg: &[u8], out: Option<&mut [u8]>) -> Result<(u32, u32), JpegError> {
    if jpeg.is_empty() {
        return Err(JpegError::Corrupt("empty buffer".into()));
    }
    let (mut w, mut h, mut c) = (0 as c_uint, 0 as c_uint, 0 as c_int);
    let mut msg = [0u8; 256];
    let (ptr, cap) = match out {
        Some(o) => (o.as_mut_ptr(), o.len()),
        None => (std::ptr::null_mut(), 0),
    };
    // SAFETY: `jpeg` and `out` are valid for the lengths given; the C side writes at most `cap`
    // bytes to `ptr` (it checks width*height*3 against cap first) and at most `msg.len()` to msg.
    let rc = unsafe {
        graspd_jpeg_decode(
            jpeg.as_ptr(),
            jpeg.len() as c_ulong,
            ptr,
            cap,
            &mut w,
            &mut h,
            &mut c,
            msg.as_mut_ptr().cast(),
            msg.len(),
        )
    };
    let text = || {
        let end = msg.iter().position(|&b| b == 0).unwrap_or(msg.len());
        String::from_utf8_lossy(&msg[..end]).into_owned()
    };
    match rc {
        0 => Ok((w, h)),
        2 => Err(JpegError::Unsupported(text())),
        _ => Err(JpegError::Corrupt(text())),
    }
}

/// True when `bytes` start with a JPEG start-of-image marker.
pub fn is_jpeg(bytes: &[u8]) -> bool {
    bytes.starts_with(&[0xFF, 0xD8, 0xFF])
}

/// Read an image file as RGB the way PIL's `Image.open(path).convert("RGB")` does: JPEG (by its
/// magic bytes, whatever the extension) through libjpeg-turbo, anything else through `image`
/// (PNG decoding is lossless, so every decoder agrees).
pub fn open_rgb(path: &std::path::Path) -> Result<RgbImage, OpenImageError> {
    let bytes = std::fs::read(path).map_err(|source| OpenImageError::Io { path: path.to_owned(), source })?;
    if is_jpeg(&bytes) {
        let mut out = RgbImage::new(0, 0);
        decode_into(&bytes, None, &mut out).map_err(|source| OpenImageError::Jpeg { path: path.to_owned(), source })?;
        return Ok(out);
    }
    image::load_from_memory(&bytes)
        .map(|i| i.to_rgb8())
        .map_err(|source| OpenImageError::Image { path: path.to_owned(), source })
}
