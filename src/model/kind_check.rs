//! The kind check: a second opinion on the model's box, from a classifier trained apart from it.
//!
//! The VCoT model sometimes grounds a name on a neighbour and is as sure of it as of a right
//! box; its own second look repeats the mistake (in the simulated cell's eye-to-hand trials,
//! "ball" on a yellow cup seen obliquely, in both looks). A small crop classifier
//! (`models/train_kind_check.py`) reads the working image around the box at full resolution,
//! where the VCoT model saw the whole scene as 8 × 8 patches, so its errors are its own. When
//! the command names a kind the classifier knows and the box does not look like it, the
//! command is refused before any pose is planned: a refusal costs the operator a repeat, a
//! wrong grasp costs the object.
//!
//! The package (`models/train_kind_check.py export`): `manifest.json` (format
//! `graspd-kind-check-1`, the kinds, the colours, the crop margin, the verify cases) and one
//! TorchScript module, `forward(uint8 [3, H, W]) -> float32 [K + C]`: probabilities over the
//! kinds, then, apart, over the colours. It resizes the crop itself, so graspd and the Python
//! trainer feed it the same numbers.

use std::path::{Path, PathBuf};

use image::RgbImage;
use serde::{Deserialize, Serialize};

use super::{ModelError, PixelBox};

/// The package format this graspd reads.
pub const FORMAT: &str = "graspd-kind-check-1";

/// `[model] kind_check_min_probability` when the file does not set it.
pub(crate) fn default_min_probability() -> f64 {
    0.1
}

/// The package's `manifest.json`.
#[derive(Debug, Clone, Deserialize)]
pub struct KindManifest {
    pub format: String,
    /// The classes, in the module's output order; `none` is the bare table.
    pub kinds: Vec<String>,
    /// The colours it names, after the kinds in its output (a distribution of their own).
    /// Empty: the package checks kinds only.
    #[serde(default)]
    pub colours: Vec<String>,
    pub none: String,
    /// The square crop is the box's longer side grown by this fraction on each side.
    pub margin: f64,
    pub module: String,
    /// Boxes on [`pattern_image`] and the probabilities the exporter's module gave for them:
    /// graspd's crop through the loaded module must give the same, or the package is refused.
    pub verify: Vec<VerifyCase>,
}

#[derive(Debug, Clone, Deserialize)]
pub struct VerifyCase {
    #[serde(rename = "box")]
    pub bbox: [i64; 4],
    pub probabilities: Vec<f32>,
}

/// The verify cases' image (`models/vcot/kind_check.py` `pattern_image`): integer arithmetic,
/// so both sides draw it exactly.
pub fn pattern_image(size: u32) -> RgbImage {
    RgbImage::from_fn(size, size, |x, y| {
        let (x, y) = (x as u64, y as u64);
        image::Rgb([((x * 7 + y * 3) % 256) as u8, ((x * 5 + y * 11) % 256) as u8, ((x * x + 3 * y) % 256) as u8])
    })
}

/// Largest difference a verify case may show (the probabilities are stored to 7 places).
const VERIFY_TOLERANCE: f32 = 1e-4;

impl KindManifest {
    pub fn load(package: &Path) -> Result<KindManifest, ModelError> {
        let path = package.join("manifest.json");
        let text =
            std::fs::read_to_string(&path).map_err(|source| ModelError::ManifestIo { path: path.clone(), source })?;
        let m: KindManifest =
            serde_json::from_str(&text).map_err(|source| ModelError::ManifestJson { path: path.clone(), source })?;
        if m.format != FORMAT {
            return Err(ModelError::Package(format!(
                "{}: format {:?}, expected {FORMAT:?} (a kind-check package from models/train_kind_check.py export)",
                path.display(),
                m.format
            )));
        }
        if m.kinds.len() < 2 || !m.kinds.contains(&m.none) {
            return Err(ModelError::Package(format!(
                "{}: kinds {:?} must list at least two classes, `{}` among them",
                path.display(),
                m.kinds,
                m.none
            )));
        }
        if !(m.margin.is_finite() && (0.0..=2.0).contains(&m.margin)) {
            return Err(ModelError::Package(format!("{}: margin {} is not in [0, 2]", path.display(), m.margin)));
        }
        let n = m.kinds.len() + m.colours.len();
        if m.verify.is_empty() || m.verify.iter().any(|c| c.probabilities.len() != n) {
            return Err(ModelError::Package(format!(
                "{}: verify must hold cases of {n} probabilities each, kinds then colours (re-export the package)",
                path.display()
            )));
        }
        Ok(m)
    }

    pub fn module_path(&self, package: &Path) -> PathBuf {
        package.join(&self.module)
    }
}

/// What classifies a crop: the TorchScript module, or a scripted fake in tests.
pub trait KindClassifier: Send {
    /// Probabilities over the manifest's kinds, then its colours, for a crop of any size.
    fn classify(&mut self, crop: &RgbImage) -> Result<Vec<f32>, ModelError>;
}

/// The square crop of an inclusive working-image box: `(x0, y0, side)`. The trainer
/// (`models/vcot/kind_check.py`, `crop_window`) computes the same integers.
pub fn crop_window(b: &PixelBox, margin: f64) -> (i64, i64, u32) {
    let (w, h) = ((b.x2 - b.x1 + 1) as f64, (b.y2 - b.y1 + 1) as f64);
    let side = ((w.max(h) * (1.0 + 2.0 * margin) + 0.5).floor() as i64).max(8);
    let (cx, cy) = ((b.x1 + b.x2 + 1) as f64 / 2.0, (b.y1 + b.y2 + 1) as f64 / 2.0);
    let x0 = (cx - side as f64 / 2.0 + 0.5).floor() as i64;
    let y0 = (cy - side as f64 / 2.0 + 0.5).floor() as i64;
    (x0, y0, side as u32)
}

/// The crop itself, black where it leaves the image (as in training).
pub fn square_crop(img: &RgbImage, b: &PixelBox, margin: f64) -> RgbImage {
    let (x0, y0, side) = crop_window(b, margin);
    let (w, h) = (img.width() as i64, img.height() as i64);
    RgbImage::from_fn(side, side, |x, y| {
        let (sx, sy) = (x0 + x as i64, y0 + y as i64);
        if (0..w).contains(&sx) && (0..h).contains(&sy) {
            *img.get_pixel(sx as u32, sy as u32)
        } else {
            image::Rgb([0, 0, 0])
        }
    })
}

/// The one kind the command names, among the classifier's (`none` excluded): "the red cup" →
/// cup. A command naming none of them, or two ("the cup by the ball"), is not checked.
pub fn named_kind<'k>(object: &str, kinds: &'k [String], none: &str) -> Option<&'k str> {
    the_one_named(object, kinds.iter().filter(|k| k.as_str() != none))
}

/// The one colour the command names among the classifier's: "the red cup" → red.
pub fn named_colour<'c>(object: &str, colours: &'c [String]) -> Option<&'c str> {
    the_one_named(object, colours.iter())
}

fn the_one_named<'a>(object: &str, names: impl Iterator<Item = &'a String>) -> Option<&'a str> {
    let words: Vec<String> =
        object.split(|c: char| !c.is_alphanumeric()).filter(|w| !w.is_empty()).map(|w| w.to_lowercase()).collect();
    let mut named = names.filter(|n| words.iter().any(|w| w == *n));
    match (named.next(), named.next()) {
        (Some(n), None) => Some(n.as_str()),
        _ => None,
    }
}

/// Which window of the working image a look read.
#[derive(Debug, Clone, Copy, Serialize, PartialEq, Eq)]
#[serde(rename_all = "snake_case")]
pub enum Window {
    /// The model's box.
    Box,
    /// The same box moved so that its centre is the grasp's: what the fingers will close on.
    Grasp,
}

/// A grasp this many box sides (or less) from the box's centre reads the same window: one
/// look is enough.
const SAME_WINDOW: f64 = 0.1;

/// The check's reading of a command, for its record: the deciding look (the lower
/// [`KindLook::decisive`] of the two windows).
#[derive(Debug, Clone, Serialize, PartialEq)]
pub struct KindLook {
    pub window: Window,
    /// The kind the command names.
    pub named: String,
    pub p_named: f64,
    /// What the box looks like most (possibly `none`, the bare table).
    pub seen: String,
    pub p_seen: f64,
    /// The named colour's reading, when the command names one the classifier knows.
    pub colour: Option<ColourLook>,
    /// The check's threshold on `p_named` (and the colour's).
    pub min_probability: f64,
    pub passed: bool,
}

/// The colour half of a look.
#[derive(Debug, Clone, Serialize, PartialEq)]
pub struct ColourLook {
    pub named: String,
    pub p_named: f64,
    pub seen: String,
    pub p_seen: f64,
}

impl KindLook {
    /// The probability the threshold holds: the named kind's, or the named colour's if lower.
    pub fn decisive(&self) -> f64 {
        self.colour.as_ref().map_or(self.p_named, |c| c.p_named.min(self.p_named))
    }
}

/// The loaded check.
pub struct KindCheck {
    manifest: KindManifest,
    classifier: Box<dyn KindClassifier>,
    /// Refuse when the named kind's probability, or the named colour's, is below this.
    pub min_probability: f64,
}

impl KindCheck {
    pub fn new(manifest: KindManifest, classifier: Box<dyn KindClassifier>, min_probability: f64) -> KindCheck {
        KindCheck { manifest, classifier, min_probability }
    }

    /// Loads a package with libtorch, and refuses it unless graspd's crops of the manifest's
    /// verify cases, through the module, give the exporter's probabilities.
    #[cfg(feature = "libtorch")]
    pub fn load(package: &Path, min_probability: f64) -> Result<KindCheck, ModelError> {
        let manifest = KindManifest::load(package)?;
        let classifier = torch::TorchKindClassifier::load(&manifest.module_path(package))?;
        let mut check = KindCheck::new(manifest, Box::new(classifier), min_probability);
        check.verify().map_err(|why| ModelError::Package(format!("kind check {}: {why}", package.display())))?;
        Ok(check)
    }

    /// Runs the manifest's verify cases; the first disagreement, if any.
    pub fn verify(&mut self) -> Result<(), String> {
        let img = pattern_image(416);
        for case in self.manifest.verify.clone() {
            let [x1, y1, x2, y2] = case.bbox;
            let b = PixelBox { x1, y1, x2, y2 };
            let p =
                self.classifier.classify(&square_crop(&img, &b, self.manifest.margin)).map_err(|e| e.to_string())?;
            // (NaN is never close.)
            let close = p.iter().zip(&case.probabilities).all(|(a, b)| (a - b).abs() <= VERIFY_TOLERANCE);
            let worst = p.iter().zip(&case.probabilities).map(|(a, b)| (a - b).abs()).fold(0.0, f32::max);
            if p.len() != case.probabilities.len() || !close {
                return Err(format!(
                    "the module answers {p:?} for verify box {:?}, the exporter's {:?} (differs by {worst})",
                    case.bbox, case.probabilities
                ));
            }
        }
        Ok(())
    }

    #[cfg(not(feature = "libtorch"))]
    pub fn load(_package: &Path, _min_probability: f64) -> Result<KindCheck, ModelError> {
        Err(ModelError::NoLibtorch)
    }

    pub fn kinds(&self) -> &[String] {
        &self.manifest.kinds
    }

    /// Looks at the box the model drew for `object` (kind and colour) and, when the grasp is off
    /// its centre, at the box moved onto the grasp (kind): a box that straddles the named object
    /// and a neighbour shows the named kind while the fingers close on the neighbour. The
    /// deciding look is the one less like what the command names. `Ok(None)`: the command
    /// names no kind the classifier knows, so there is nothing to check.
    pub fn look(
        &mut self,
        working: &RgbImage,
        bbox: &PixelBox,
        grasp_xy: (f64, f64),
        object: &str,
    ) -> Result<Option<KindLook>, ModelError> {
        let Some(named) = named_kind(object, &self.manifest.kinds, &self.manifest.none).map(str::to_string) else {
            return Ok(None);
        };
        let colour = named_colour(object, &self.manifest.colours).map(str::to_string);
        let named = (named.as_str(), colour.as_deref());
        let mut look = self.look_in(working, bbox, named, Window::Box)?;
        let (cx, cy) = bbox.centre();
        let side = (bbox.x2 - bbox.x1).max(bbox.y2 - bbox.y1).max(1) as f64;
        let (dx, dy) = (grasp_xy.0 - cx, grasp_xy.1 - cy);
        if dx.hypot(dy) > SAME_WINDOW * side {
            // Kind only: the part under the fingers can be another colour than the object (a
            // marker's white body under its green cap's name).
            let at_grasp = self.look_in(working, &bbox.shifted(dx, dy), (named.0, None), Window::Grasp)?;
            if at_grasp.decisive() < look.decisive() {
                look = at_grasp;
            }
        }
        Ok(Some(look))
    }

    fn look_in(
        &mut self,
        working: &RgbImage,
        bbox: &PixelBox,
        (kind, colour): (&str, Option<&str>),
        window: Window,
    ) -> Result<KindLook, ModelError> {
        let m = &self.manifest;
        let p = self.classifier.classify(&square_crop(working, bbox, m.margin))?;
        if p.len() != m.kinds.len() + m.colours.len() || p.iter().any(|v| !v.is_finite()) {
            return Err(ModelError::BadOutput(format!(
                "the kind check answered {} values for {} kinds and {} colours",
                p.len(),
                m.kinds.len(),
                m.colours.len()
            )));
        }
        let (pk, pc) = p.split_at(m.kinds.len());
        // Over one distribution: p of the named, the likeliest and its p.
        let read = |names: &[String], p: &[f32], named: &str| {
            let at = names.iter().position(|n| n == named).map_or(0.0, |i| p[i] as f64);
            let (best, top) = p.iter().enumerate().fold((0, f32::MIN), |a, (i, &v)| if v > a.1 { (i, v) } else { a });
            (at, names[best].clone(), top as f64)
        };
        let (p_named, seen, p_seen) = read(&m.kinds, pk, kind);
        let colour = colour.map(|c| {
            let (p_named, seen, p_seen) = read(&m.colours, pc, c);
            ColourLook { named: c.to_string(), p_named, seen, p_seen }
        });
        let mut look = KindLook {
            window,
            named: kind.to_string(),
            p_named,
            seen,
            p_seen,
            colour,
            min_probability: self.min_probability,
            passed: false,
        };
        look.passed = look.decisive() >= self.min_probability;
        Ok(look)
    }
}

impl KindLook {
    /// Why a failed look refuses the command.
    pub fn reason(&self, object: &str) -> String {
        let what = match self.window {
            Window::Box => format!("the box the model found for \"{object}\" looks"),
            Window::Grasp => format!("the grasp the model chose for \"{object}\" closes on what looks"),
        };
        let min = self.min_probability;
        match &self.colour {
            Some(c) if self.p_named >= min => format!(
                "{what} {} (p {:.2}), not {} (p {:.2}, below the kind check's {min:.2}): refused before it is grasped",
                c.seen, c.p_seen, c.named, c.p_named
            ),
            _ => {
                let seen = if self.seen == "none" { "the bare table".to_string() } else { format!("a {}", self.seen) };
                format!(
                    "{what} like {seen} (p {:.2}), not a {} (p {:.2}, below the kind check's {min:.2}): refused before \
                     it is grasped",
                    self.p_seen, self.named, self.p_named
                )
            }
        }
    }
}

#[cfg(feature = "libtorch")]
mod torch {
    use std::path::Path;

    use image::RgbImage;
    use tch::{CModule, Device, Kind, Tensor};

    use super::KindClassifier;
    use crate::model::ModelError;

    pub struct TorchKindClassifier {
        module: CModule,
    }

    impl TorchKindClassifier {
        pub fn load(path: &Path) -> Result<TorchKindClassifier, ModelError> {
            let mut module = CModule::load_on_device(path, Device::Cpu)
                .map_err(|e| ModelError::Package(format!("cannot load the kind check {}: {e}", path.display())))?;
            module.set_eval();
            Ok(TorchKindClassifier { module })
        }
    }

    impl KindClassifier for TorchKindClassifier {
        fn classify(&mut self, crop: &RgbImage) -> Result<Vec<f32>, ModelError> {
            let (w, h) = crop.dimensions();
            let x = Tensor::from_slice(crop.as_raw()).view([h as i64, w as i64, 3]).permute([2, 0, 1]).contiguous();
            let _guard = tch::no_grad_guard();
            let p = self.module.forward_ts(&[x]).map_err(|e| ModelError::Torch(e.to_string()))?;
            Vec::<f32>::try_from(p.to_kind(Kind::Float).flatten(0, -1)).map_err(|e| ModelError::Torch(e.to_string()))
        }
    }
}

/// A scripted classifier for tests: answers the queued probabilities in order.
pub struct FakeKindClassifier {
    pub answers: std::collections::VecDeque<Vec<f32>>,
}

impl KindClassifier for FakeKindClassifier {
    fn classify(&mut self, _crop: &RgbImage) -> Result<Vec<f32>, ModelError> {
        self.answers.pop_front().ok_or_else(|| ModelError::BadOutput("fake kind classifier has no answer left".into()))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn kinds() -> Vec<String> {
        ["ball", "cup", "none"].iter().map(|s| s.to_string()).collect()
    }

    fn manifest() -> KindManifest {
        KindManifest {
            format: FORMAT.into(),
            kinds: kinds(),
            colours: vec![],
            none: "none".into(),
            margin: 0.15,
            module: "m.pt".into(),
            verify: vec![VerifyCase { bbox: [0, 0, 9, 9], probabilities: vec![0.2, 0.3, 0.5] }],
        }
    }

    #[test]
    fn verify_refuses_a_module_that_answers_otherwise() {
        let fake = FakeKindClassifier { answers: vec![vec![0.2, 0.3, 0.5], vec![0.2, 0.31, 0.49]].into() };
        let mut check = KindCheck::new(manifest(), Box::new(fake), 0.1);
        assert!(check.verify().is_ok());
        let e = check.verify().unwrap_err();
        assert!(e.contains("verify box [0, 0, 9, 9]"), "{e}");
    }

    #[test]
    fn the_crop_window_is_the_trainers() {
        // Values from models/vcot/kind_check.py crop_window (the Python test checks the same).
        assert_eq!(crop_window(&PixelBox { x1: 336, y1: 244, x2: 400, y2: 304 }, 0.15), (326, 232, 85));
        assert_eq!(crop_window(&PixelBox { x1: 0, y1: 0, x2: 3, y2: 3 }, 0.15), (-2, -2, 8));
        let img = RgbImage::from_pixel(416, 416, image::Rgb([200, 10, 10]));
        let c = square_crop(&img, &PixelBox { x1: 380, y1: 380, x2: 415, y2: 415 }, 0.15);
        assert_eq!(c.dimensions(), (47, 47));
        assert_eq!(c.get_pixel(0, 0).0, [200, 10, 10]);
        assert_eq!(c.get_pixel(46, 46).0, [0, 0, 0]);
    }

    #[test]
    fn only_a_single_known_kind_is_checked() {
        let k = kinds();
        assert_eq!(named_kind("ball", &k, "none"), Some("ball"));
        assert_eq!(named_kind("the Red CUP", &k, "none"), Some("cup"));
        assert_eq!(named_kind("cup by the ball", &k, "none"), None);
        assert_eq!(named_kind("cupboard", &k, "none"), None);
        assert_eq!(named_kind("none", &k, "none"), None);
    }

    #[test]
    fn a_box_that_looks_like_another_kind_fails_and_says_so() {
        let fake = FakeKindClassifier { answers: vec![vec![0.02, 0.95, 0.03], vec![0.6, 0.3, 0.1]].into() };
        let mut check = KindCheck::new(manifest(), Box::new(fake), 0.1);
        let img = RgbImage::new(416, 416);
        let b = PixelBox { x1: 100, y1: 100, x2: 159, y2: 139 };
        let centre = (129.5, 119.5);
        let look = check.look(&img, &b, centre, "ball").unwrap().unwrap();
        assert!(!look.passed);
        assert_eq!((look.seen.as_str(), look.named.as_str()), ("cup", "ball"));
        let why = look.reason("ball");
        assert!(why.contains("looks like a cup (p 0.95), not a ball (p 0.02"), "{why}");
        assert!(check.look(&img, &b, centre, "red ball").unwrap().unwrap().passed);
        // Not a kind it knows: not checked, and nothing classified.
        assert_eq!(check.look(&img, &b, centre, "stapler").unwrap(), None);
    }

    /// Seed 4001's trial 211: a box over the named bottle and the ball beside it, the grasp on
    /// the ball. The box looks like a bottle; the window on the grasp does not.
    #[test]
    fn a_grasp_off_the_box_centre_is_looked_at_too_and_the_worse_look_decides() {
        let fake = FakeKindClassifier {
            answers: vec![vec![0.2, 0.7, 0.1], vec![0.9, 0.05, 0.05], vec![0.1, 0.8, 0.1], vec![0.1, 0.85, 0.05]]
                .into(),
        };
        let mut check = KindCheck::new(manifest(), Box::new(fake), 0.1);
        let img = RgbImage::new(416, 416);
        let b = PixelBox { x1: 100, y1: 100, x2: 159, y2: 139 };
        let look = check.look(&img, &b, (155.0, 125.0), "cup").unwrap().unwrap();
        assert_eq!((look.window, look.seen.as_str(), look.passed), (Window::Grasp, "ball", false), "{look:?}");
        assert!(look
            .reason("cup")
            .starts_with("the grasp the model chose for \"cup\" closes on what looks like a ball"));
        // Both windows like a cup: the box's look stands when it is the lower.
        let look = check.look(&img, &b, (155.0, 125.0), "cup").unwrap().unwrap();
        assert_eq!((look.window, look.passed), (Window::Box, true), "{look:?}");
    }

    #[test]
    fn a_named_colour_is_checked_apart_from_the_kind() {
        let mut m = manifest();
        m.colours = vec!["blue".into(), "red".into()];
        m.verify[0].probabilities = vec![0.2, 0.3, 0.5, 0.5, 0.5];
        // A cup, surely; blue, not red. Then a red cup. Then a cup with no colour named.
        let answers = vec![
            vec![0.01, 0.98, 0.01, 0.95, 0.05],
            vec![0.01, 0.98, 0.01, 0.2, 0.8],
            vec![0.01, 0.98, 0.01, 0.95, 0.05],
        ];
        let fake = FakeKindClassifier { answers: answers.into() };
        let mut check = KindCheck::new(m, Box::new(fake), 0.1);
        let img = RgbImage::new(416, 416);
        let b = PixelBox { x1: 100, y1: 100, x2: 159, y2: 139 };
        let look = check.look(&img, &b, (129.5, 119.5), "the red cup").unwrap().unwrap();
        assert!(!look.passed && look.p_named > 0.9, "{look:?}");
        let why = look.reason("the red cup");
        assert!(why.contains("looks blue (p 0.95), not red (p 0.05"), "{why}");
        assert!(check.look(&img, &b, (129.5, 119.5), "red cup").unwrap().unwrap().passed);
        let look = check.look(&img, &b, (129.5, 119.5), "cup").unwrap().unwrap();
        assert!(look.passed && look.colour.is_none(), "{look:?}");
    }

    /// The oracle's grasp on a green marker's white body: the grasp window reads the kind only.
    #[test]
    fn the_grasp_window_does_not_judge_the_colour() {
        let mut m = manifest();
        m.colours = vec!["green".into(), "white".into()];
        m.verify[0].probabilities = vec![0.2, 0.3, 0.5, 0.5, 0.5];
        // The box: a green cup. At the grasp: a cup, white.
        let answers = vec![vec![0.01, 0.98, 0.01, 0.9, 0.1], vec![0.01, 0.97, 0.02, 0.05, 0.95]];
        let fake = FakeKindClassifier { answers: answers.into() };
        let mut check = KindCheck::new(m, Box::new(fake), 0.1);
        let b = PixelBox { x1: 100, y1: 100, x2: 159, y2: 139 };
        let look = check.look(&RgbImage::new(416, 416), &b, (155.0, 125.0), "green cup").unwrap().unwrap();
        assert!(look.passed, "{look:?}");
    }

    #[test]
    fn a_wrong_sized_answer_is_an_error_not_a_pass() {
        let fake = FakeKindClassifier { answers: vec![vec![1.0]].into() };
        let mut check = KindCheck::new(manifest(), Box::new(fake), 0.1);
        let e = check
            .look(&RgbImage::new(416, 416), &PixelBox { x1: 0, y1: 0, x2: 9, y2: 9 }, (4.5, 4.5), "cup")
            .unwrap_err();
        assert!(e.to_string().contains("1 values for 3 kinds and 0 colours"), "{e}");
    }
}
