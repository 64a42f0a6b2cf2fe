//! `graspd eval`: every sample of a split through the same runtime the daemon
//! uses, scored with VCoT's metric. Several models are run on the same samples
//! so that what an export or int8 quantization cost shows as disagreements.

use std::collections::{BTreeMap, HashSet};
use std::io::{BufRead, Write};
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::{Duration, Instant};

use serde::{Deserialize, Serialize};

use super::dataset::{Dataset, DatasetError, SampleRef};
use super::metric::{self, SuccessRule};
use crate::grasp::GraspRect;
use crate::model::decode::DecodeRule;
use crate::model::{preprocess, GraspModel, ModelError};

#[derive(Debug, thiserror::Error)]
pub enum EvalError {
    #[error(transparent)]
    Dataset(#[from] DatasetError),
    #[error("{}: {source}", path.display())]
    Io {
        path: PathBuf,
        #[source]
        source: std::io::Error,
    },
    #[error(transparent)]
    Image(#[from] crate::camera::jpeg::OpenImageError),
    #[error(transparent)]
    Frames(#[from] crate::camera::CameraError),
    #[error("{}: {source}", path.display())]
    Annotation {
        path: PathBuf,
        #[source]
        source: image::ImageError,
    },
    #[error("model `{0}`: {1}")]
    Model(String, ModelError),
    /// Input that cannot be labelled (a frame the configured region does not fit).
    #[error("{0}")]
    BadInput(String),
}

/// One model's result on one sample: a line of `predictions-<model>.jsonl`.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct Prediction {
    pub id: String,
    pub object: String,
    pub success: bool,
    /// Why no grasp was produced (box decode failure, bad output), if so.
    pub failure: Option<String>,
    pub box_decoded: bool,
    pub grasp: Option<[f64; 5]>,
    pub best_iou: f64,
    pub latency_ms: f64,
    /// Under `--decode official`, for an answer: whether graspd's strict rule reads its tokens too.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub strict_reads: Option<bool>,
    /// IoU of the decoded box with the ground-truth box, where the dataset has one.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub box_iou: Option<f64>,
}

#[derive(Debug, Clone, Default, Serialize)]
pub struct ModelReport {
    pub model: String,
    pub samples: usize,
    pub successes: usize,
    pub success_rate: f64,
    pub box_decode_failures: usize,
    /// Queries that gave a grasp under the run's decoding rule.
    pub answers: usize,
    /// Under `--decode official`: how many of those answers graspd's strict rule accepts.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub answers_strict: Option<usize>,
    /// Samples whose decoded box has IoU >= 0.5 with the ground truth, of those with one.
    pub box_iou_050: Option<(usize, usize)>,
    pub per_object: BTreeMap<String, (usize, usize)>,
    pub latency_ms_p50: f64,
    pub latency_ms_p90: f64,
    pub latency_ms_p99: f64,
}

#[derive(Debug, Clone, Default, Serialize)]
pub struct EvalReport {
    pub rule: String,
    /// How generated tokens were read: strict (graspd's) or official (`parse_token_str`).
    pub decode: DecodeRule,
    pub interrupted: bool,
    pub models: Vec<ModelReport>,
    /// Sample ids where the models' success flags differ (comparison mode).
    pub disagreements: Vec<String>,
    /// Sample ids where the models' predictions differ at all (a grasp, or whether
    /// one decoded): what quantization changed even where the score did not.
    pub different_predictions: Vec<String>,
}

pub struct EvalOptions {
    pub limit: Option<usize>,
    pub rule: SuccessRule,
    pub decode: DecodeRule,
    pub out: Option<PathBuf>,
    pub resume: bool,
    /// Checked between samples: set by the Ctrl-C handler.
    pub stop: std::sync::Arc<AtomicBool>,
    pub progress: bool,
}

/// Scores one prediction against all ground-truth grasps of its sample.
pub fn score(grasp: &GraspRect, gts: &[super::dataset::GtGrasp], rule: SuccessRule) -> (bool, f64) {
    let pred = *grasp;
    let mut best = 0.0f64;
    let mut ok = false;
    for g in gts {
        let gt = g.rect;
        best = best.max(metric::iou(&pred, &gt));
        ok |= metric::success(&pred, &gt, rule);
    }
    (ok, best)
}

/// IoU of a decoded box with a ground-truth box, both as inclusive pixel extents.
pub fn box_iou(b: &crate::model::decode::PixelBox, gt: [u32; 4]) -> f64 {
    let area = |x1: f64, y1: f64, x2: f64, y2: f64| (x2 - x1 + 1.0).max(0.0) * (y2 - y1 + 1.0).max(0.0);
    let (px1, py1, px2, py2) = (b.x1 as f64, b.y1 as f64, b.x2 as f64, b.y2 as f64);
    let [gx1, gy1, gx2, gy2] = gt.map(f64::from);
    let inter = area(px1.max(gx1), py1.max(gy1), px2.min(gx2), py2.min(gy2));
    let union = area(px1, py1, px2, py2) + area(gx1, gy1, gx2, gy2) - inter;
    if union > 0.0 {
        inter / union
    } else {
        0.0
    }
}

fn percentile(sorted: &[f64], q: f64) -> f64 {
    if sorted.is_empty() {
        return 0.0;
    }
    sorted[((sorted.len() - 1) as f64 * q).round() as usize]
}

fn report_of(model: &str, preds: &[Prediction], decode: DecodeRule) -> ModelReport {
    let mut r = ModelReport { model: model.to_string(), samples: preds.len(), ..Default::default() };
    if decode == DecodeRule::Official {
        r.answers_strict = Some(0);
    }
    let mut lat: Vec<f64> = Vec::new();
    for p in preds {
        let e = r.per_object.entry(p.object.clone()).or_default();
        e.1 += 1;
        if p.success {
            r.successes += 1;
            e.0 += 1;
        }
        if !p.box_decoded {
            r.box_decode_failures += 1;
        }
        if p.grasp.is_some() {
            r.answers += 1;
        }
        if let Some(strict) = p.strict_reads {
            *r.answers_strict.get_or_insert(0) += usize::from(strict);
        }
        if let Some(iou) = p.box_iou {
            let b = r.box_iou_050.get_or_insert((0, 0));
            b.1 += 1;
            b.0 += usize::from(iou >= 0.5);
        }
        lat.push(p.latency_ms);
    }
    lat.sort_by(f64::total_cmp);
    r.success_rate = if preds.is_empty() { 0.0 } else { r.successes as f64 / preds.len() as f64 };
    r.latency_ms_p50 = percentile(&lat, 0.5);
    r.latency_ms_p90 = percentile(&lat, 0.9);
    r.latency_ms_p99 = percentile(&lat, 0.99);
    r
}

/// The predictions of an earlier run, with their lines as written (kept verbatim:
/// re-serialising could change a float's last digit).
fn read_jsonl(path: &Path) -> Result<Vec<(Prediction, String)>, EvalError> {
    let io = |source| EvalError::Io { path: path.to_owned(), source };
    let f = std::fs::File::open(path).map_err(io)?;
    let mut out = Vec::new();
    for (i, line) in std::io::BufReader::new(f).lines().enumerate() {
        let line = line.map_err(io)?;
        if line.trim().is_empty() {
            continue;
        }
        // A line cut short by an interrupt is dropped, and that sample runs again.
        match serde_json::from_str(&line) {
            Ok(p) => out.push((p, line)),
            Err(e) => log::warn!("{}:{}: skipping unreadable line ({e})", path.display(), i + 1),
        }
    }
    Ok(out)
}

struct Progress {
    enabled: bool,
    start: Instant,
    total: usize,
    last: Instant,
}

impl Progress {
    fn tick(&mut self, done: usize) {
        if !self.enabled || (self.last.elapsed() < Duration::from_millis(500) && done < self.total) {
            return;
        }
        self.last = Instant::now();
        let rate = done as f64 / self.start.elapsed().as_secs_f64().max(1e-9);
        let eta = (self.total - done) as f64 / rate.max(1e-9);
        let width = 30;
        let filled = width * done / self.total.max(1);
        eprint!(
            "\r[{}{}] {done}/{} {rate:.2} samples/s ETA {eta:.0}s ",
            "#".repeat(filled),
            " ".repeat(width - filled),
            self.total
        );
        if done == self.total {
            eprintln!();
        }
    }
}

/// Runs every model on the split's samples (the same samples for all).
pub fn run(
    models: &mut [(String, Box<dyn GraspModel>)],
    dataset: &Dataset,
    samples: &[SampleRef],
    opts: &EvalOptions,
) -> Result<EvalReport, EvalError> {
    let samples = &samples[..opts.limit.unwrap_or(samples.len()).min(samples.len())];
    let mut all: Vec<Vec<Prediction>> = Vec::new();
    let mut writers = Vec::new();
    if let Some(out) = &opts.out {
        std::fs::create_dir_all(out.join("failures"))
            .map_err(|source| EvalError::Io { path: out.to_owned(), source })?;
    }
    for (_, model) in models.iter_mut() {
        model.set_decode_rule(opts.decode);
    }
    for (name, _) in models.iter() {
        let mut preds = Vec::new();
        if let Some(out) = &opts.out {
            let path = out.join(format!("predictions-{}.jsonl", sanitize(name)));
            let kept = if opts.resume && path.exists() { read_jsonl(&path)? } else { Vec::new() };
            let io = |source| EvalError::Io { path: path.clone(), source };
            let mut f = std::fs::File::create(&path).map_err(io)?;
            // Rewrite what was kept so the file holds only whole lines.
            for (p, line) in kept {
                writeln!(f, "{line}").map_err(io)?;
                preds.push(p);
            }
            writers.push(Some((f, path)));
        } else {
            writers.push(None);
        }
        all.push(preds);
    }

    let mut progress =
        Progress { enabled: opts.progress, start: Instant::now(), total: samples.len(), last: Instant::now() };
    let mut interrupted = false;
    for (n, s) in samples.iter().enumerate() {
        if opts.stop.load(Ordering::Relaxed) {
            interrupted = true;
            break;
        }
        let mut image: Option<image::RgbImage> = None;
        let mut gts = None;
        for (mi, (name, model)) in models.iter_mut().enumerate() {
            if all[mi].iter().any(|p| p.id == s.id) {
                continue;
            }
            let img = match &image {
                Some(i) => i,
                None => {
                    let path = dataset.image_path(s);
                    let i = crate::camera::jpeg::open_rgb(&path)?;
                    image.insert(preprocess::working_image(&i, model.working_size()))
                }
            };
            let gts = match &gts {
                Some(g) => g,
                None => gts.insert(dataset.grasps(s)?),
            };
            let t = Instant::now();
            let result = model.query(img, &s.object);
            let latency_ms = t.elapsed().as_secs_f64() * 1e3;
            let pred = match &result {
                Ok(o) => {
                    let (success, best_iou) = score(&o.grasp, gts, opts.rule);
                    let g = o.grasp;
                    Prediction {
                        id: s.id.clone(),
                        object: s.object.clone(),
                        success,
                        failure: None,
                        box_decoded: true,
                        grasp: Some([g.x, g.y, g.w, g.h, g.theta_deg]),
                        best_iou,
                        latency_ms,
                        strict_reads: (opts.decode == DecodeRule::Official).then(|| model.strict_reads(o)),
                        box_iou: dataset.gt_box(s).map(|b| box_iou(&o.bbox, b)),
                    }
                }
                Err(e @ (ModelError::BoxDecode(_) | ModelError::BadOutput(_))) => Prediction {
                    id: s.id.clone(),
                    object: s.object.clone(),
                    success: false,
                    box_decoded: !matches!(e, ModelError::BoxDecode(_)),
                    failure: Some(e.to_string()),
                    grasp: None,
                    best_iou: 0.0,
                    latency_ms,
                    strict_reads: None,
                    box_iou: dataset.gt_box(s).map(|_| 0.0),
                },
                Err(e) => return Err(EvalError::Model(name.clone(), clone_err(e))),
            };
            if let (Some(out), false) = (&opts.out, pred.success) {
                let (bbox, crop, grasp) = match &result {
                    Ok(o) => (Some(&o.bbox), Some(&o.crop), Some(&o.grasp)),
                    Err(_) => (None, None, None),
                };
                let mut a = crate::annotate::annotate(img, bbox, crop, grasp);
                for g in gts.iter() {
                    let gt = g.rect;
                    crate::annotate::draw_outline(&mut a, &gt, image::Rgb([255, 0, 255]));
                }
                let path = out.join("failures").join(format!("{}-{}.png", s.id, sanitize(name)));
                a.save(&path).map_err(|source| EvalError::Annotation { path, source })?;
            }
            if let Some((f, path)) = writers[mi].as_mut() {
                let io = |source| EvalError::Io { path: path.clone(), source };
                writeln!(f, "{}", serde_json::to_string(&pred).unwrap()).map_err(io)?;
                f.flush().map_err(io)?;
            }
            all[mi].push(pred);
        }
        progress.tick(n + 1);
    }
    if interrupted && opts.progress {
        eprintln!("\ninterrupted: partial result");
    }

    // Only samples every model has scored count, so comparisons are like for like.
    let ids: Vec<&str> = samples.iter().map(|s| s.id.as_str()).collect();
    let done: HashSet<&str> =
        ids.iter().copied().filter(|id| all.iter().all(|preds| preds.iter().any(|p| p.id == *id))).collect();
    let mut report =
        EvalReport { rule: format!("{:?}", opts.rule), decode: opts.decode, interrupted, ..Default::default() };
    for ((name, _), preds) in models.iter().zip(&all) {
        let kept: Vec<Prediction> = preds.iter().filter(|p| done.contains(p.id.as_str())).cloned().collect();
        report.models.push(report_of(name, &kept, opts.decode));
    }
    if all.len() > 1 {
        for id in ids.iter().filter(|id| done.contains(**id)) {
            let preds: Vec<&Prediction> = all.iter().map(|preds| preds.iter().find(|p| p.id == *id).unwrap()).collect();
            if preds.iter().any(|p| p.success != preds[0].success) {
                report.disagreements.push(id.to_string());
            }
            if preds.iter().any(|p| p.grasp != preds[0].grasp || p.box_decoded != preds[0].box_decoded) {
                report.different_predictions.push(id.to_string());
            }
        }
    }
    Ok(report)
}

fn clone_err(e: &ModelError) -> ModelError {
    match e {
        ModelError::NoLibtorch => ModelError::NoLibtorch,
        other => ModelError::Torch(other.to_string()),
    }
}

fn sanitize(s: &str) -> String {
    s.chars().map(|c| if c.is_ascii_alphanumeric() || c == '-' || c == '_' { c } else { '_' }).collect()
}

impl EvalReport {
    /// A human-readable summary.
    pub fn text(&self) -> String {
        let mut s = String::new();
        for m in &self.models {
            s += &format!(
                "{}: {}/{} = {:.2}% success ({}), {} box-decode failures, latency p50 {:.1} ms p90 {:.1} ms p99 {:.1} ms\n",
                m.model,
                m.successes,
                m.samples,
                100.0 * m.success_rate,
                self.rule,
                m.box_decode_failures,
                m.latency_ms_p50,
                m.latency_ms_p90,
                m.latency_ms_p99
            );
            match m.answers_strict {
                Some(strict) => {
                    s += &format!(
                    "    answers: {} under the official decoding rule, {strict} of them under graspd's strict rule\n",
                    m.answers
                )
                }
                None => s += &format!("    answers: {} ({:?} decoding rule)\n", m.answers, self.decode),
            }
            if let Some((ok, n)) = m.box_iou_050 {
                s += &format!("    box IoU >= 0.5: {ok}/{n} = {:.2}%\n", 100.0 * ok as f64 / n.max(1) as f64);
            }
            for (obj, (ok, n)) in &m.per_object {
                s += &format!("    {obj:<24} {ok}/{n}\n");
            }
        }
        if self.models.len() > 1 {
            s += &format!(
                "disagreements (success differs): {} samples {:?}\n",
                self.disagreements.len(),
                self.disagreements
            );
            s += &format!("different predictions: {} samples\n", self.different_predictions.len());
        }
        if self.interrupted {
            s += "(interrupted: partial result; rerun with --resume to continue)\n";
        }
        s
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::eval::dataset::GtGrasp;

    fn gt(x: f64, y: f64, theta_deg: f64) -> GtGrasp {
        GtGrasp { quality: 1.0, rect: GraspRect::new(x, y, 60.0, 20.0, theta_deg) }
    }

    #[test]
    fn a_prediction_matching_any_ground_truth_succeeds() {
        let pred = GraspRect { x: 100.0, y: 100.0, w: 60.0, h: 20.0, theta_deg: 10.0 };
        let gts = [gt(300.0, 300.0, 10.0), gt(100.0, 100.0, 10.0)];
        let (ok, iou) = score(&pred, &gts, SuccessRule::Vcot);
        assert!(ok && (iou - 1.0).abs() < 1e-9);
        // Same rectangle, 40° off: IoU passes, the angle test does not.
        let (ok, _) = score(&pred, &[gt(100.0, 100.0, 50.0)], SuccessRule::Vcot);
        assert!(!ok);
        // 175° vs 5° is a 10° difference for a parallel gripper.
        let p = GraspRect { theta_deg: 175.0, ..pred };
        assert!(score(&p, &[gt(100.0, 100.0, 5.0)], SuccessRule::Vcot).0);
        assert!(!score(&pred, &[], SuccessRule::Vcot).0);
    }

    #[test]
    fn box_iou_of_inclusive_extents() {
        use crate::model::decode::PixelBox;
        let b = PixelBox { x1: 10, y1: 10, x2: 19, y2: 19 }; // 10 x 10 px
        assert_eq!(box_iou(&b, [10, 10, 19, 19]), 1.0);
        assert!((box_iou(&b, [15, 10, 24, 19]) - 50.0 / 150.0).abs() < 1e-12);
        assert_eq!(box_iou(&b, [30, 30, 40, 40]), 0.0);
    }

    #[test]
    fn report_counts_objects_failures_and_percentiles() {
        let p = |id: &str, obj: &str, success: bool, decoded: bool, ms: f64| Prediction {
            id: id.into(),
            object: obj.into(),
            success,
            failure: None,
            box_decoded: decoded,
            grasp: None,
            best_iou: 0.0,
            latency_ms: ms,
            strict_reads: None,
            box_iou: Some(if success { 0.7 } else { 0.2 }),
        };
        let r = report_of(
            "m",
            &[
                p("a_0", "cup", true, true, 10.0),
                p("b_0", "cup", false, false, 30.0),
                p("c_0", "pen", false, true, 20.0),
            ],
            DecodeRule::Strict,
        );
        assert_eq!((r.samples, r.successes, r.box_decode_failures), (3, 1, 1));
        assert_eq!(r.box_iou_050, Some((1, 3)));
        assert!((r.success_rate - 1.0 / 3.0).abs() < 1e-12);
        assert_eq!(r.per_object["cup"], (1, 2));
        assert_eq!(r.latency_ms_p50, 20.0);
    }
}
