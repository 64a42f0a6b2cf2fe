//! AprilTag detection through Debian's `libapriltag3` (3.3), loaded at run time.
//!
//! Loading with `libloading` (like the PocketSphinx binding) keeps the crate buildable
//! without the library: only `graspd calibrate collect` and its tests need it
//! (`apt-get install libapriltag3`, or `libapriltag-dev` for the headers).
//! The `#[repr(C)]` structs mirror `/usr/include/apriltag/apriltag.h`,
//! `common/image_types.h`, `common/zarray.h` and `common/matd.h` of 3.3 on LP64.

use std::ffi::{c_char, c_int, c_uint, c_void};

use image::GrayImage;
use serde::{Deserialize, Serialize};

use super::CollectError;

/// The soname in Debian 12 (package libapriltag3).
pub const LIBAPRILTAG: &str = "libapriltag.so.3";

/// libapriltag 3.3 puts pixel centres at +0.5 (pixel i covers [i, i+1]); OpenCV and
/// [`Intrinsics`](crate::geometry::Intrinsics) at integers. Measured on rendered tags:
/// the corners sit 0.50 ± 0.07 px right of and below the true projection.
/// Left uncorrected this is a 0.3 mm bias at 0.5 m with f = 900 px (0.5 px × 0.5 m / 900 px ≈ 0.28 mm).
pub const PIXEL_CENTRE_OFFSET: f64 = 0.5;

/// Tag families with a plain (non-reversed) border, for which the tag size is the side
/// of the black square.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, Default)]
#[serde(rename_all = "lowercase")]
pub enum TagFamily {
    #[default]
    Tag36h11,
    Tag25h9,
    Tag16h5,
}

impl TagFamily {
    pub fn name(self) -> &'static str {
        match self {
            TagFamily::Tag36h11 => "tag36h11",
            TagFamily::Tag25h9 => "tag25h9",
            TagFamily::Tag16h5 => "tag16h5",
        }
    }
}

// ------------------------------------------------------------------ C layouts (3.3)

#[repr(C)]
struct Matd {
    nrows: c_uint,
    ncols: c_uint,
    data: [f64; 0],
}

#[repr(C)]
struct Zarray {
    el_sz: usize,
    size: c_int,
    alloc: c_int,
    data: *mut c_char,
}

#[repr(C)]
struct ImageU8 {
    width: i32,
    height: i32,
    stride: i32,
    buf: *mut u8,
}

#[repr(C)]
struct ApriltagFamily {
    ncodes: u32,
    codes: *mut u64,
    width_at_border: c_int,
    total_width: c_int,
    reversed_border: bool,
    nbits: u32,
    bit_x: *mut u32,
    bit_y: *mut u32,
    h: u32,
    name: *mut c_char,
    impl_: *mut c_void,
}

#[repr(C)]
struct QuadThreshParams {
    min_cluster_pixels: c_int,
    max_nmaxima: c_int,
    critical_rad: f32,
    cos_critical_rad: f32,
    max_line_fit_mse: f32,
    min_white_black_diff: c_int,
    deglitch: c_int,
}

#[repr(C)]
struct ApriltagDetectorT {
    nthreads: c_int,
    quad_decimate: f32,
    quad_sigma: f32,
    refine_edges: bool,
    decode_sharpening: f64,
    debug: bool,
    qtp: QuadThreshParams,
    tp: *mut c_void,
    nedges: u32,
    nsegments: u32,
    nquads: u32,
    tag_families: *mut Zarray,
    wp: *mut c_void,
    mutex: libc::pthread_mutex_t,
}

#[repr(C)]
struct ApriltagDetection {
    family: *mut ApriltagFamily,
    id: c_int,
    hamming: c_int,
    decision_margin: f32,
    h: *mut Matd,
    c: [f64; 2],
    p: [[f64; 2]; 4],
}

struct Api {
    _lib: libloading::Library,
    detector_create: unsafe extern "C" fn() -> *mut ApriltagDetectorT,
    detector_destroy: unsafe extern "C" fn(*mut ApriltagDetectorT),
    add_family_bits: unsafe extern "C" fn(*mut ApriltagDetectorT, *mut ApriltagFamily, c_int),
    detect: unsafe extern "C" fn(*mut ApriltagDetectorT, *mut ImageU8) -> *mut Zarray,
    detections_destroy: unsafe extern "C" fn(*mut Zarray),
    to_image: unsafe extern "C" fn(*mut ApriltagFamily, c_int) -> *mut ImageU8,
    family_create: unsafe extern "C" fn() -> *mut ApriltagFamily,
    family_destroy: unsafe extern "C" fn(*mut ApriltagFamily),
}

impl Api {
    fn load(family: TagFamily) -> Result<Api, CollectError> {
        // SAFETY: libapriltag's initialisers have no preconditions.
        let lib = unsafe { libloading::Library::new(LIBAPRILTAG) }
            .map_err(|source| CollectError::AprilTagLoad { symbol: None, source })?;
        macro_rules! sym {
            ($name:expr) => {{
                let name: &str = $name;
                let mut z = name.as_bytes().to_vec();
                z.push(0);
                // SAFETY: the symbol has the declared signature in apriltag 3.3's headers.
                *unsafe { lib.get(&z) }
                    .map_err(|source| CollectError::AprilTagLoad { symbol: Some(name.to_owned()), source })?
            }};
        }
        let fam = family.name();
        Ok(Api {
            detector_create: sym!("apriltag_detector_create"),
            detector_destroy: sym!("apriltag_detector_destroy"),
            add_family_bits: sym!("apriltag_detector_add_family_bits"),
            detect: sym!("apriltag_detector_detect"),
            detections_destroy: sym!("apriltag_detections_destroy"),
            to_image: sym!("apriltag_to_image"),
            family_create: sym!(&format!("{fam}_create")),
            family_destroy: sym!(&format!("{fam}_destroy")),
            _lib: lib,
        })
    }
}

/// Detector tuning (the fields of `apriltag_detector_t` that matter).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct AprilTagConfig {
    pub family: TagFamily,
    /// Bit errors the decoder may correct (`bits_corrected`); 0–2 for tag36h11.
    pub max_hamming: u32,
    /// Quad search on an image decimated by this factor; corners are refined at full
    /// resolution afterwards (`refine_edges`), so 2 loses little accuracy.
    pub quad_decimate: f32,
    /// Gaussian blur σ before the quad search (0 = none).
    pub quad_sigma: f32,
    pub decode_sharpening: f64,
    pub nthreads: u32,
}

impl Default for AprilTagConfig {
    fn default() -> Self {
        AprilTagConfig {
            family: TagFamily::Tag36h11,
            max_hamming: 1,
            quad_decimate: 1.0,
            quad_sigma: 0.0,
            decode_sharpening: 0.25,
            nthreads: 1,
        }
    }
}

impl AprilTagConfig {
    pub fn validate(&self) -> Vec<(String, String)> {
        let mut e = Vec::new();
        if self.max_hamming > 3 {
            e.push((
                "max_hamming".into(),
                format!("{} must be ≤ 3 (more corrected bits accept false detections)", self.max_hamming),
            ));
        }
        if !(self.quad_decimate.is_finite() && (1.0..=8.0).contains(&self.quad_decimate)) {
            e.push(("quad_decimate".into(), format!("{} must be in [1, 8]", self.quad_decimate)));
        }
        if !(self.quad_sigma.is_finite() && (0.0..=5.0).contains(&self.quad_sigma)) {
            e.push(("quad_sigma".into(), format!("{} must be in [0, 5]", self.quad_sigma)));
        }
        if !(self.decode_sharpening.is_finite() && (0.0..=2.0).contains(&self.decode_sharpening)) {
            e.push(("decode_sharpening".into(), format!("{} must be in [0, 2]", self.decode_sharpening)));
        }
        if !(1..=64).contains(&self.nthreads) {
            e.push(("nthreads".into(), format!("{} must be in 1..=64", self.nthreads)));
        }
        e
    }
}

/// One tag found in an image. Corners in camera pixels (OpenCV convention: integer
/// coordinates at pixel centres), in the library's order: the corners of the tag image
/// (see [`TagBits`]) at (−1,1), (1,1), (1,−1), (−1,−1) in units of half the black square,
/// x along the tag image's columns and y along its rows ([`super::pnp::tag_corners`]).
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct TagDetection {
    pub id: u32,
    pub hamming: u32,
    pub decision_margin: f32,
    pub center_px: [f64; 2],
    pub corners_px: [[f64; 2]; 4],
}

/// The printable pattern of one tag: `total_width`² modules, 0 = black, 255 = white,
/// row-major; the black square spans the middle `width_at_border` modules.
#[derive(Debug, Clone, PartialEq)]
pub struct TagBits {
    pub total_width: u32,
    pub width_at_border: u32,
    pub modules: Vec<u8>,
}

/// A libapriltag detector with one family.
pub struct AprilTagDetector {
    api: Api,
    td: *mut ApriltagDetectorT,
    fam: *mut ApriltagFamily,
    cfg: AprilTagConfig,
}

// SAFETY: the detector is only used through &mut self (never from two threads at once)
// and libapriltag keeps no thread-affine state.
unsafe impl Send for AprilTagDetector {}

impl AprilTagDetector {
    pub fn new(cfg: &AprilTagConfig) -> Result<Self, CollectError> {
        let problems = cfg.validate();
        if !problems.is_empty() {
            return Err(CollectError::Settings(problems));
        }
        let api = Api::load(cfg.family)?;
        // SAFETY: plain constructors; null checked below.
        let fam = unsafe { (api.family_create)() };
        if fam.is_null() {
            return Err(CollectError::AprilTag(format!("{}_create returned NULL", cfg.family.name())));
        }
        let td = unsafe { (api.detector_create)() };
        if td.is_null() {
            unsafe { (api.family_destroy)(fam) };
            return Err(CollectError::AprilTag("apriltag_detector_create returned NULL".into()));
        }
        // SAFETY: td is a valid detector; the fields written are plain values read by detect().
        unsafe {
            (*td).nthreads = cfg.nthreads as c_int;
            (*td).quad_decimate = cfg.quad_decimate;
            (*td).quad_sigma = cfg.quad_sigma;
            (*td).refine_edges = true;
            (*td).decode_sharpening = cfg.decode_sharpening;
            (*td).debug = false;
            (api.add_family_bits)(td, fam, cfg.max_hamming as c_int);
        }
        Ok(AprilTagDetector { api, td, fam, cfg: cfg.clone() })
    }

    pub fn config(&self) -> &AprilTagConfig {
        &self.cfg
    }

    /// Number of codes in the family (valid ids are 0..ncodes).
    pub fn ncodes(&self) -> u32 {
        // SAFETY: fam is valid for the detector's lifetime.
        unsafe { (*self.fam).ncodes }
    }

    /// All tags in a grey image.
    pub fn detect_grey(&mut self, img: &GrayImage) -> Result<Vec<TagDetection>, CollectError> {
        let (w, h) = img.dimensions();
        if w < 16 || h < 16 || w > i32::MAX as u32 / 2 || h > i32::MAX as u32 / 2 {
            return Err(CollectError::AprilTag(format!("image {w}×{h} is too small or too large to search for tags")));
        }
        // The library takes a mutable pointer; give it a copy so `img` stays untouched.
        let mut buf = img.as_raw().clone();
        let mut im = ImageU8 { width: w as i32, height: h as i32, stride: w as i32, buf: buf.as_mut_ptr() };
        // SAFETY: td is valid, im describes `buf` (w×h, stride w) which outlives the call.
        let za = unsafe { (self.api.detect)(self.td, &mut im) };
        if za.is_null() {
            return Err(CollectError::AprilTag("apriltag_detector_detect returned NULL".into()));
        }
        let mut out = Vec::new();
        // SAFETY: za is a zarray of `apriltag_detection_t*` owned by us until destroyed.
        unsafe {
            let n = (*za).size.max(0) as usize;
            debug_assert_eq!((*za).el_sz, std::mem::size_of::<*mut ApriltagDetection>());
            let items = (*za).data as *const *mut ApriltagDetection;
            for i in 0..n {
                let d = &**items.add(i);
                let px = |p: [f64; 2]| [p[0] - PIXEL_CENTRE_OFFSET, p[1] - PIXEL_CENTRE_OFFSET];
                out.push(TagDetection {
                    id: d.id.max(0) as u32,
                    hamming: d.hamming.max(0) as u32,
                    decision_margin: d.decision_margin,
                    center_px: px(d.c),
                    corners_px: d.p.map(px),
                });
            }
            (self.api.detections_destroy)(za);
        }
        Ok(out)
    }

    /// The pattern of tag `id`, from the library's own `apriltag_to_image`.
    pub fn tag_bits(&self, id: u32) -> Result<TagBits, CollectError> {
        if id >= self.ncodes() {
            // apriltag_to_image asserts (aborts) on an out-of-range id.
            return Err(CollectError::AprilTag(format!(
                "{} has ids 0..{}, not {id}",
                self.cfg.family.name(),
                self.ncodes()
            )));
        }
        // SAFETY: id is in range; the returned image was malloc'ed by libapriltag's
        // image_u8_create (buffer and struct), which libapriltag.so does not export a
        // destructor for, so it is released with libc::free like image_u8_destroy does.
        unsafe {
            let im = (self.api.to_image)(self.fam, id as c_int);
            if im.is_null() {
                return Err(CollectError::AprilTag("apriltag_to_image returned NULL".into()));
            }
            let (w, h, stride) = ((*im).width as usize, (*im).height as usize, (*im).stride as usize);
            let mut modules = Vec::with_capacity(w * h);
            for r in 0..h {
                let row = std::slice::from_raw_parts((*im).buf.add(r * stride), w);
                modules.extend_from_slice(row);
            }
            libc::free((*im).buf as *mut c_void);
            libc::free(im as *mut c_void);
            let wab = (*self.fam).width_at_border;
            if w != h || wab <= 0 || wab as usize > w {
                return Err(CollectError::AprilTag(format!("unexpected tag image {w}×{h} (width_at_border {wab})")));
            }
            Ok(TagBits { total_width: w as u32, width_at_border: wab as u32, modules })
        }
    }
}

impl Drop for AprilTagDetector {
    fn drop(&mut self) {
        // SAFETY: the detector refers to the family, so it goes first.
        unsafe {
            (self.api.detector_destroy)(self.td);
            (self.api.family_destroy)(self.fam);
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn layouts_match_apriltag_3_3_on_lp64() {
        // Sizes from the 3.3 headers on x86_64/aarch64 (checked with sizeof in C).
        assert_eq!(std::mem::size_of::<ImageU8>(), 24);
        assert_eq!(std::mem::size_of::<Zarray>(), 24);
        assert_eq!(std::mem::size_of::<ApriltagDetection>(), 8 + 4 + 4 + 4 + 4 + 8 + 16 + 64);
        assert_eq!(std::mem::offset_of!(ApriltagDetection, p), 48);
        assert_eq!(std::mem::size_of::<ApriltagFamily>(), 72);
    }

    #[test]
    fn tag36h11_id0_pattern_comes_from_the_library() {
        let det = AprilTagDetector::new(&AprilTagConfig::default()).expect("libapriltag3 installed");
        assert_eq!(det.ncodes(), 587);
        let b = det.tag_bits(0).unwrap();
        assert_eq!((b.total_width, b.width_at_border), (10, 8));
        // Outer ring white, the ring inside it black.
        for i in 0..10 {
            assert_eq!(b.modules[i], 255);
            assert_eq!(b.modules[90 + i], 255);
        }
        for i in 1..9 {
            assert_eq!(b.modules[10 + i], 0);
            assert_eq!(b.modules[80 + i], 0);
        }
        assert!(det.tag_bits(587).is_err());
        // Different ids differ.
        assert_ne!(det.tag_bits(1).unwrap().modules, b.modules);
    }

    #[test]
    fn blank_image_has_no_tags() {
        let mut det = AprilTagDetector::new(&AprilTagConfig::default()).unwrap();
        let img = GrayImage::from_pixel(64, 48, image::Luma([128]));
        assert!(det.detect_grey(&img).unwrap().is_empty());
        assert!(det.detect_grey(&GrayImage::new(4, 4)).is_err());
    }
}
