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
//! `graspd-kind-check-1`, the kinds, the crop margin) and one TorchScript module,
//! `forward(uint8 [3, H, W]) -> float32 [K]` probabilities; it resizes the crop itself, so
//! graspd and the Python trainer feed it the same numbers.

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
        if m.verify.is_empty() || m.verify.iter().any(|c| c.probabilities.len() != m.kinds.len()) {
            return Err(ModelError::Package(format!(
                "{}: verify must hold cases of {} probabilities each (re-export the package)",
                path.display(),
                m.kinds.len()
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
    /// Probabilities over the manifest's kinds for an uncropped-size crop.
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
    let words: Vec<String> =
        object.split(|c: char| !c.is_alphanumeric()).filter(|w| !w.is_empty()).map(|w| w.to_lowercase()).collect();
    let mut named = kinds.iter().filter(|k| k.as_str() != none && words.iter().any(|w| w == *k));
    match (named.next(), named.next()) {
        (Some(k), None) => Some(k.as_str()),
        _ => None,
    }
}

/// The check's reading of one box, for the command's record.
#[derive(Debug, Clone, Serialize, PartialEq)]
pub struct KindLook {
    /// The kind the command names.
    pub named: String,
    pub p_named: f64,
    /// What the box looks like most (possibly `none`, the bare table).
    pub seen: String,
    pub p_seen: f64,
    /// The check's threshold on `p_named`.
    pub min_probability: f64,
    pub passed: bool,
}

/// The loaded check.
pub struct KindCheck {
    manifest: KindManifest,
    classifier: Box<dyn KindClassifier>,
    /// Refuse when the named kind's probability is below this.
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

    /// Looks at the box the model drew for `object`. `Ok(None)`: the command names no kind the
    /// classifier knows, so there is nothing to check.
    pub fn look(&mut self, working: &RgbImage, bbox: &PixelBox, object: &str) -> Result<Option<KindLook>, ModelError> {
        let Some(named) = named_kind(object, &self.manifest.kinds, &self.manifest.none) else {
            return Ok(None);
        };
        let p = self.classifier.classify(&square_crop(working, bbox, self.manifest.margin))?;
        if p.len() != self.manifest.kinds.len() || p.iter().any(|v| !v.is_finite()) {
            return Err(ModelError::BadOutput(format!(
                "the kind check answered {} values for {} kinds",
                p.len(),
                self.manifest.kinds.len()
            )));
        }
        let at = |k: &str| self.manifest.kinds.iter().position(|n| n == k).map_or(0.0, |i| p[i] as f64);
        let (best, p_seen) = p.iter().enumerate().fold((0, f32::MIN), |a, (i, &v)| if v > a.1 { (i, v) } else { a });
        let p_named = at(named);
        Ok(Some(KindLook {
            named: named.to_string(),
            p_named,
            seen: self.manifest.kinds[best].clone(),
            p_seen: p_seen as f64,
            min_probability: self.min_probability,
            passed: p_named >= self.min_probability,
        }))
    }
}

impl KindLook {
    /// Why a failed look refuses the command.
    pub fn reason(&self, object: &str) -> String {
        let seen = if self.seen == "none" { "the bare table".to_string() } else { format!("a {}", self.seen) };
        format!(
            "the box the model found for \"{object}\" looks like {seen} (p {:.2}), not a {} (p {:.2}, below the kind \
             check's {:.2}): refused before it is grasped",
            self.p_seen, self.named, self.p_named, self.min_probability
        )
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
    /// The crops it was shown.
    pub crops: Vec<(u32, u32)>,
}

impl KindClassifier for FakeKindClassifier {
    fn classify(&mut self, crop: &RgbImage) -> Result<Vec<f32>, ModelError> {
        self.crops.push(crop.dimensions());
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
            none: "none".into(),
            margin: 0.15,
            module: "m.pt".into(),
            verify: vec![VerifyCase { bbox: [0, 0, 9, 9], probabilities: vec![0.2, 0.3, 0.5] }],
        }
    }

    #[test]
    fn verify_refuses_a_module_that_answers_otherwise() {
        let fake =
            FakeKindClassifier { answers: vec![vec![0.2, 0.3, 0.5], vec![0.2, 0.31, 0.49]].into(), crops: vec![] };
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
        let fake =
            FakeKindClassifier { answers: vec![vec![0.02, 0.95, 0.03], vec![0.6, 0.3, 0.1]].into(), crops: vec![] };
        let mut check = KindCheck::new(manifest(), Box::new(fake), 0.1);
        let img = RgbImage::new(416, 416);
        let b = PixelBox { x1: 100, y1: 100, x2: 159, y2: 139 };
        let look = check.look(&img, &b, "ball").unwrap().unwrap();
        assert!(!look.passed);
        assert_eq!((look.seen.as_str(), look.named.as_str()), ("cup", "ball"));
        let why = look.reason("ball");
        assert!(why.contains("looks like a cup (p 0.95), not a ball (p 0.02"), "{why}");
        assert!(check.look(&img, &b, "red ball").unwrap().unwrap().passed);
        // Not a kind it knows: not checked, and nothing classified.
        assert_eq!(check.look(&img, &b, "stapler").unwrap(), None);
    }

    #[test]
    fn a_wrong_sized_answer_is_an_error_not_a_pass() {
        let fake = FakeKindClassifier { answers: vec![vec![1.0]].into(), crops: vec![] };
        let mut check = KindCheck::new(manifest(), Box::new(fake), 0.1);
        let e = check.look(&RgbImage::new(416, 416), &PixelBox { x1: 0, y1: 0, x2: 9, y2: 9 }, "cup").unwrap_err();
        assert!(e.to_string().contains("1 values for 3 kinds"), "{e}");
    }
}
