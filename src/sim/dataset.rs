//! `graspd sim dataset`: synthetic scenes as training / evaluation data.
//!
//! Layout (described for users in docs/sim-dataset.md):
//! `images/<scene>.png` (the 416² working image, lossless), `labels.jsonl` (one line per
//! graspable object), `scenes.jsonl` (each scene, its camera pose and its visible distractors)
//! and `dataset.json`.
//! Scene `i` of (`seed`, `split`) depends on nothing else, so a dataset is bit-identical
//! for a seed whatever `--jobs` or `--scenes` says.

use std::io::Write;
use std::path::{Path, PathBuf};
use std::time::Instant;

use image::RgbImage;
use serde::{Deserialize, Serialize};

use super::cell::{CellViews, SampledView};
use super::labels::{grasp_rect, working_boxes};
use super::scene::{generate, CellStyle, Scene, Split};
use super::{Rng, SimError};
use crate::geometry::HandEyeSetup;
use crate::model::preprocess;

/// Finger pad size of a 2F-85 across the opening direction: the rectangles' h.
pub const JAW_M: f64 = 0.022;
/// Objects hidden more than this are not labelled (still drawn, as clutter).
pub const MIN_VISIBLE_FRACTION: f64 = 0.5;
/// Nor are objects smaller than this in the working image, pixels.
pub const MIN_MASK_PX: u32 = 80;

/// One line of `labels.jsonl`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct LabelLine {
    /// `<scene>_<k>`: scene id and the object's index in the scene.
    pub id: String,
    /// Relative to the dataset folder.
    pub image: String,
    /// The prompt's object name ("red cup", or "cup" where that is unique).
    pub object: String,
    pub kind: String,
    pub colour: String,
    pub split: String,
    /// Visible extent (x1, y1, x2, y2), inclusive working-image pixels.
    #[serde(rename = "box")]
    pub bbox: [u32; 4],
    /// (x, y, w, h, θ°) in working-image pixels, θ in [0, 180), y down.
    pub grasps: Vec<[f64; 5]>,
    /// The camera frame the working image was cut from.
    pub frame_size: [u32; 2],
    pub scene: String,
    /// eye_in_hand or eye_to_hand.
    pub view: HandEyeSetup,
    pub visible_fraction: f64,
}

/// One line of `scenes.jsonl`: enough to re-render the scene or replay it in the simulated cell.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct SceneLine {
    pub scene: String,
    pub view: HandEyeSetup,
    /// 4×4 row-major, metres.
    #[serde(rename = "base_T_camera")]
    pub base_t_camera: [[f64; 4]; 4],
    pub objects: Scene,
    /// The distractors drawn in the working image, by the labels' visibility rules: what a
    /// box on clutter looks like (the kind check learns these as "none").
    #[serde(default)]
    pub clutter: Vec<ClutterBox>,
}

/// A distractor's visible extent in the working image (`scenes.jsonl` `clutter`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ClutterBox {
    /// The object's index in the scene.
    pub index: usize,
    pub kind: String,
    pub colour: String,
    /// (x1, y1, x2, y2), inclusive working-image pixels, as a label's box.
    #[serde(rename = "box")]
    pub bbox: [u32; 4],
    pub visible_fraction: f64,
}

/// A rendered scene and its labels.
pub struct Sample {
    pub id: String,
    pub scene: Scene,
    pub view: SampledView,
    pub working: RgbImage,
    pub labels: Vec<LabelLine>,
    pub clutter: Vec<ClutterBox>,
}

fn round3(v: f64) -> f64 {
    (v * 1000.0).round() / 1000.0 + 0.0
}

/// How a training set leans away from the plain distribution, on the cases the model gets
/// wrong: more fixed-camera (oblique) views, and neighbours sharing a colour or a kind
/// (`generate`'s `confusable`). The default is the plain distribution, draw for draw.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct Emphasis {
    /// Share of scenes drawn from the eye-to-hand camera.
    pub eye_to_hand_share: f64,
    pub confusable: f64,
}

impl Default for Emphasis {
    fn default() -> Self {
        Emphasis { eye_to_hand_share: 0.5, confusable: 0.0 }
    }
}

impl Emphasis {
    pub fn validate(&self) -> Result<(), SimError> {
        for (name, v) in [("eye-to-hand share", self.eye_to_hand_share), ("confusable", self.confusable)] {
            if !(0.0..=1.0).contains(&v) {
                return Err(SimError::BadArgument(format!("{name} {v}: expected a probability in [0, 1]")));
            }
        }
        Ok(())
    }
}

/// Scene `index` of the split: generated, drawn and labelled. Retries (from the same
/// stream) until at least one object is labelled.
pub fn make_sample(cell: &CellViews, split: Split, seed: u64, index: u64, lean: &Emphasis) -> Sample {
    let mut rng = Rng::derive(seed, split.name(), index);
    let id = match cell.style {
        CellStyle::Graspd => format!("{}-s{seed}-{index:06}", split.name()),
        style => format!("{}-{}-s{seed}-{index:06}", style.name(), split.name()),
    };
    let m = cell.map;
    let mut last = None;
    for _ in 0..12 {
        let setup =
            if rng.chance(1.0 - lean.eye_to_hand_share) { HandEyeSetup::EyeInHand } else { HandEyeSetup::EyeToHand };
        let view = cell.sample_view(&mut rng, setup);
        let fits = |o: &super::SceneObject| cell.fits(&view.view, o);
        let place = cell.placement(&view.view, &fits);
        let scene = generate(&mut rng, split, cell.style, cell.table_z_m, &place, lean.confusable);
        let out = cell.renderer.render(&scene, &view.view, Some((m.x0, m.y0, m.side, m.side)));
        let working = preprocess::working_image_from(&out.rgb, m.x0, m.y0, m.side, m.working);
        let (mut labels, mut clutter) = (Vec::new(), Vec::new());
        let boxes = working_boxes(&out, &m, scene.objects.len());
        for (k, o) in scene.objects.iter().enumerate() {
            if out.visible_fraction(k) < MIN_VISIBLE_FRACTION {
                continue;
            }
            let Some((bbox, n)) = boxes[k] else { continue };
            if n < MIN_MASK_PX {
                continue;
            }
            if !o.kind.is_target() {
                clutter.push(ClutterBox {
                    index: k,
                    kind: o.kind.name().to_string(),
                    colour: o.colour.clone(),
                    bbox,
                    visible_fraction: round3(out.visible_fraction(k)),
                });
                continue;
            }
            let grasps: Vec<[f64; 5]> = o
                .grasps()
                .iter()
                .filter_map(|g| grasp_rect(&cell.renderer, &view.view, &m, g, cell.grasp_plane_z_m, JAW_M))
                .filter(|g| (0.0..m.working as f64).contains(&g.x) && (0.0..m.working as f64).contains(&g.y))
                .map(|g| [g.x, g.y, g.w, g.h, g.theta_deg].map(round3))
                .collect();
            if grasps.is_empty() {
                continue;
            }
            let prefer_full = split != Split::UnseenColour && rng.chance(0.5);
            labels.push(LabelLine {
                id: format!("{id}_{k}"),
                image: format!("images/{id}.png"),
                object: scene.prompt_name(k, prefer_full),
                kind: o.kind.name().to_string(),
                colour: o.colour.clone(),
                split: split.name().to_string(),
                bbox,
                grasps,
                frame_size: [cell.renderer.width(), cell.renderer.height()],
                scene: id.clone(),
                view: setup,
                visible_fraction: round3(out.visible_fraction(k)),
            });
        }
        let done = !labels.is_empty();
        last = Some(Sample { id: id.clone(), scene, view, working, labels, clutter });
        if done {
            break;
        }
    }
    last.expect("at least one attempt")
}

/// What `graspd sim dataset` wrote.
#[derive(Debug, Clone, Serialize)]
pub struct DatasetReport {
    pub format: &'static str,
    pub split: String,
    pub seed: u64,
    pub scenes: usize,
    pub labels: usize,
    pub eye_in_hand_scenes: usize,
    pub working_size: u32,
    pub frame_size: [u32; 2],
    pub roi: [u32; 3],
    pub grasp_plane_z_m: f64,
    pub jaw_m: f64,
    pub emphasis: Emphasis,
    pub seconds: f64,
}

pub struct DatasetOptions {
    pub split: Split,
    pub scenes: usize,
    pub seed: u64,
    pub out: PathBuf,
    pub jobs: usize,
    pub progress: bool,
    pub emphasis: Emphasis,
}

fn werr(path: &Path, e: impl std::fmt::Display) -> SimError {
    SimError::Write { path: path.to_owned(), message: e.to_string() }
}

/// PNG, fast compression: lossless and deterministic.
pub fn write_png(path: &Path, img: &RgbImage) -> Result<(), SimError> {
    use image::codecs::png::{CompressionType, FilterType, PngEncoder};
    use image::ImageEncoder;
    let f = std::fs::File::create(path).map_err(|e| werr(path, e))?;
    let enc = PngEncoder::new_with_quality(std::io::BufWriter::new(f), CompressionType::Fast, FilterType::Adaptive);
    enc.write_image(img.as_raw(), img.width(), img.height(), image::ExtendedColorType::Rgb8).map_err(|e| werr(path, e))
}

/// Writes the dataset (see the module comment).
pub fn write_dataset(cell: &CellViews, opts: &DatasetOptions) -> Result<DatasetReport, SimError> {
    opts.emphasis.validate()?;
    let start = Instant::now();
    let images = opts.out.join("images");
    std::fs::create_dir_all(&images).map_err(|e| werr(&images, e))?;
    let open = |name: &str| {
        let p = opts.out.join(name);
        std::fs::File::create(&p).map(std::io::BufWriter::new).map_err(|e| werr(&p, e))
    };
    let (mut labels_f, mut scenes_f) = (open("labels.jsonl")?, open("scenes.jsonl")?);
    let jobs = opts.jobs.max(1);
    let (mut n_labels, mut n_eih) = (0, 0);
    let batch = 32 * jobs;
    let mut done = 0;
    while done < opts.scenes {
        let end = (done + batch).min(opts.scenes);
        // Each worker draws every `jobs`-th scene of the batch; results are written in order.
        let mut results: Vec<Option<Result<Sample, SimError>>> = (done..end).map(|_| None).collect();
        std::thread::scope(|s| {
            let handles: Vec<_> = (0..jobs)
                .map(|t| {
                    let images = &images;
                    s.spawn(move || {
                        let mut mine = Vec::new();
                        for i in (done + t..end).step_by(jobs) {
                            let sample = make_sample(cell, opts.split, opts.seed, i as u64, &opts.emphasis);
                            let r =
                                write_png(&images.join(format!("{}.png", sample.id)), &sample.working).map(|_| sample);
                            mine.push((i, r));
                        }
                        mine
                    })
                })
                .collect();
            for h in handles {
                for (i, r) in h.join().expect("dataset worker panicked") {
                    results[i - done] = Some(r);
                }
            }
        });
        for r in results {
            let sample = r.expect("every index drawn")?;
            let io = |e: std::io::Error| werr(&opts.out, e);
            for l in &sample.labels {
                writeln!(labels_f, "{}", serde_json::to_string(l).expect("serialisable")).map_err(io)?;
            }
            n_labels += sample.labels.len();
            n_eih += (sample.view.setup == HandEyeSetup::EyeInHand) as usize;
            let line = SceneLine {
                scene: sample.id.clone(),
                view: sample.view.setup,
                base_t_camera: sample.view.view.base_t_camera.to_rows(),
                objects: sample.scene,
                clutter: sample.clutter,
            };
            writeln!(scenes_f, "{}", serde_json::to_string(&line).expect("serialisable")).map_err(io)?;
        }
        done = end;
        if opts.progress {
            let rate = done as f64 / start.elapsed().as_secs_f64().max(1e-9);
            eprint!("\r{done}/{} scenes, {rate:.0} scenes/s ", opts.scenes);
        }
    }
    if opts.progress {
        eprintln!();
    }
    labels_f.flush().map_err(|e| werr(&opts.out, e))?;
    scenes_f.flush().map_err(|e| werr(&opts.out, e))?;
    let m = cell.map;
    let report = DatasetReport {
        format: "graspd-sim-1",
        split: opts.split.name().to_string(),
        seed: opts.seed,
        scenes: opts.scenes,
        labels: n_labels,
        eye_in_hand_scenes: n_eih,
        working_size: m.working,
        frame_size: [cell.renderer.width(), cell.renderer.height()],
        roi: [m.x0, m.y0, m.side],
        grasp_plane_z_m: cell.grasp_plane_z_m,
        jaw_m: JAW_M,
        emphasis: opts.emphasis,
        seconds: start.elapsed().as_secs_f64(),
    };
    // The manifest leaves out the wall time, so that it too is identical run to run.
    let mut manifest = serde_json::to_value(&report).expect("serialisable");
    manifest.as_object_mut().expect("an object").remove("seconds");
    let p = opts.out.join("dataset.json");
    std::fs::write(&p, serde_json::to_string_pretty(&manifest).expect("serialisable") + "\n")
        .map_err(|e| werr(&p, e))?;
    Ok(report)
}
