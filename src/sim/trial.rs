//! `graspd sim trial`: graspd's own pipeline (camera → model → geometry → checked
//! motion) against the simulated cell: the fake Kortex arm holding the scene, the
//! simulated camera, and the oracle or a model package. One number end to end: the
//! named object is in the gripper after the lift.

use std::path::PathBuf;
use std::sync::atomic::AtomicBool;
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use image::Rgb;
use serde::Serialize;

use super::camera::{OracleModel, SimCamera, Truth};
use super::cell::CellViews;
use super::dataset::{write_png, JAW_M};
use super::labels::grasp_rect;
use super::scene::{generate, Scene, Split};
use super::world::{GripperModel, World};
use super::{Rng, SimError};
use crate::annotate;
use crate::arm::kortex::fake::{FakeArmConfig, FakeKortexServer};
use crate::arm::settings::MissedGraspPolicy;
use crate::arm::{ArmCredentials, KortexClient};
use crate::config::Config;
use crate::daemon::pipeline::{self, CapturePose, GraspRecord, Outcome, Perception};
use crate::geometry::grasp::fold_half_turn;
use crate::geometry::{Extrinsics, Geometry, HandEyeSetup, Pose};
use crate::model::kind_check::{KindCheck, KindLook};
use crate::model::GraspModel;

pub struct TrialOptions {
    pub trials: usize,
    pub seed: u64,
    pub setup: HandEyeSetup,
    pub split: Split,
    /// Annotated PNGs and `trials.jsonl` go here.
    pub out: Option<PathBuf>,
    /// The fake arm's time scale (0.01: a hundred times faster than real).
    pub time_scale: f64,
    pub progress: bool,
    /// Every command names an object that is not on the table (`Scene::absent_name`, on the
    /// same scenes): the right answer is a refusal with the arm still, and any held object is
    /// a wrong-object grasp.
    pub absent: bool,
    /// `[arm] lift_check_m` for these trials (None: the config's). Eye-to-hand only: an
    /// eye-in-hand run turns it off.
    pub lift_check_m: Option<f64>,
    /// The camera draws the gripper and the wrist (eye-to-hand): the fingers then hide part
    /// of what they hold at the lift check's look, as on a real cell.
    pub draw_gripper: bool,
    /// The kind check's package for these trials (`[model] kind_check`; None: no kind check).
    pub kind_check: Option<PathBuf>,
    /// `[model] kind_check_min_probability` for these trials (0: record the check, refuse nothing).
    pub kind_check_min_probability: f64,
}

/// One command of a trial run.
#[derive(Debug, Clone, Serialize)]
pub struct TrialResult {
    pub trial: usize,
    pub object: String,
    pub outcome: Outcome,
    /// The named object is in the gripper after the lift.
    pub success: bool,
    /// Another object is.
    pub wrong_object: bool,
    /// Planned grasp point against the nearest true grasp of the named object, mm.
    pub position_error_mm: Option<f64>,
    /// Planned opening yaw against that grasp's (mod 180°), degrees.
    pub yaw_error_deg: Option<f64>,
    pub gripper_opening_mm: Option<f64>,
    /// The kind check's reading of the model's box, when it ran.
    pub kind_check: Option<KindLook>,
    /// The lift check's second look, when it ran.
    pub lift_check: Option<pipeline::LiftLook>,
    pub reason: Option<String>,
}

#[derive(Debug, Clone, Serialize)]
pub struct TrialReport {
    pub setup: HandEyeSetup,
    pub perception: String,
    /// The commands named absent objects; success is then a refusal.
    pub absent: bool,
    pub trials: usize,
    pub success_rate: f64,
    pub wrong_object_rate: f64,
    pub missed: usize,
    /// Of the missed: put back by the lift check.
    pub put_back: usize,
    pub refused: usize,
    /// Of the refused: by the kind check.
    pub kind_refused: usize,
    pub failed: usize,
    pub position_error_mm_median: Option<f64>,
    pub position_error_mm_p90: Option<f64>,
    pub yaw_error_deg_median: Option<f64>,
    pub yaw_error_deg_p90: Option<f64>,
    pub seconds: f64,
    pub results: Vec<TrialResult>,
}

impl TrialReport {
    pub fn text(&self) -> String {
        let f = |v: Option<f64>| v.map(|v| format!("{v:.2}")).unwrap_or_else(|| "-".into());
        // Asked for absent objects, success is a refusal and every grasp is of another object.
        let (what, success, wrong) = if self.absent {
            ("trials naming absent objects", "refused (right)", "grasped another object")
        } else {
            ("trials", "success", "wrong object")
        };
        let head = format!(
            "{} {what}, {:?}, {}: {success} {:.1} %, {wrong} {:.1} %, missed {}{}",
            self.trials,
            self.setup,
            self.perception,
            self.success_rate * 100.0,
            self.wrong_object_rate * 100.0,
            self.missed,
            if self.put_back > 0 { format!(" ({} put back by the lift check)", self.put_back) } else { String::new() },
        );
        let errors = if self.absent {
            format!(", failed {}", self.failed)
        } else {
            format!(
                ", refused {}{}, failed {}; position error median {} mm p90 {} mm; yaw error median {}° p90 {}°",
                self.refused,
                if self.kind_refused > 0 {
                    format!(" ({} by the kind check)", self.kind_refused)
                } else {
                    String::new()
                },
                self.failed,
                f(self.position_error_mm_median),
                f(self.position_error_mm_p90),
                f(self.yaw_error_deg_median),
                f(self.yaw_error_deg_p90),
            )
        };
        format!("{head}{errors} ({:.1} s)", self.seconds)
    }
}

fn quantile(v: &[f64], q: f64) -> Option<f64> {
    if v.is_empty() {
        return None;
    }
    let mut s = v.to_vec();
    s.sort_by(f64::total_cmp);
    Some(s[((s.len() - 1) as f64 * q).round() as usize])
}

fn io(e: impl std::fmt::Display) -> SimError {
    SimError::BadArgument(e.to_string())
}

/// A scene for trial `i` with one named, well-visible graspable object; `absent`: the same
/// scene, and a name none of its objects answers to (no target).
fn trial_scene(
    cell: &CellViews,
    setup: HandEyeSetup,
    split: Split,
    seed: u64,
    i: usize,
    absent: bool,
) -> (Scene, Option<usize>, String) {
    let mut rng = Rng::derive(seed, &format!("trial-{setup:?}"), i as u64);
    let view = cell.nominal_view(setup).view;
    loop {
        let fits = |o: &super::SceneObject| cell.fits(&view, o);
        let scene = generate(&mut rng, split, cell.style, cell.table_z_m, &cell.placement(&view, &fits), 0.0);
        let out = cell.renderer.render(&scene, &view, Some((cell.map.x0, cell.map.y0, cell.map.side, cell.map.side)));
        let ok: Vec<usize> = (0..scene.objects.len())
            .filter(|&k| scene.objects[k].kind.is_target() && out.visible_fraction(k) >= 0.8)
            .collect();
        if ok.is_empty() {
            continue;
        }
        let k = ok[rng.below(ok.len())];
        let name = scene.prompt_name(k, split != Split::UnseenColour && rng.chance(0.5));
        if absent {
            // Drawn after the plain trial's draws, so that the scene is the same.
            let name = scene.absent_name(split.colours(), split == Split::UnseenColour, &mut rng);
            return (scene, None, name);
        }
        return (scene, Some(k), name);
    }
}

/// Draws the true boxes (target green, others grey) and the target's true grasp (yellow)
/// over the model's annotated working image.
fn annotated(
    working: &image::RgbImage,
    rec: &GraspRecord,
    truth: Option<&Truth>,
    target: Option<usize>,
    cell: &CellViews,
) -> image::RgbImage {
    let mut img = annotate::annotate(working, rec.bbox.as_ref(), rec.crop.as_ref(), rec.grasp_working.as_ref());
    if let Some(t) = truth {
        for (k, b) in t.boxes.iter().enumerate() {
            let Some(b) = b else { continue };
            if !t.scene.objects[k].kind.is_target() {
                continue;
            }
            let c = if Some(k) == target { Rgb([60, 230, 60]) } else { Rgb([170, 170, 170]) };
            let (x1, y1, x2, y2) = (b[0] as f64, b[1] as f64, b[2] as f64, b[3] as f64);
            for (p, q) in [((x1, y1), (x2, y1)), ((x2, y1), (x2, y2)), ((x2, y2), (x1, y2)), ((x1, y2), (x1, y1))] {
                annotate::line(&mut img, p, q, c, 1);
            }
        }
        if let Some(spec) = target.and_then(|k| t.scene.objects[k].grasps().first().copied()) {
            if let Some(g) = grasp_rect(&cell.renderer, &t.view, &cell.map, &spec, cell.grasp_plane_z_m, JAW_M) {
                annotate::draw_outline(&mut img, &g, Rgb([255, 230, 0]));
            }
        }
    }
    img
}

/// Runs the trials with `model` (None: the oracle).
pub fn run_trials(
    cfg: &Config,
    opts: &TrialOptions,
    model: Option<(String, Box<dyn GraspModel>)>,
) -> Result<TrialReport, SimError> {
    let start = Instant::now();
    let cell = Arc::new(CellViews::from_config(cfg)?);
    let gripper = GripperModel {
        max_opening_m: cfg.arm.gripper_max_opening_m,
        finger_axis_rad: cfg.geometry.finger_axis_deg.to_radians(),
        tcp_offset_m: cfg.geometry.tcp_offset_m,
        ..GripperModel::default()
    };
    let empty = Scene {
        objects: Vec::new(),
        table_z_m: cell.table_z_m,
        ..trial_scene(&cell, opts.setup, opts.split, opts.seed, 0, false).0
    };
    let world = Arc::new(Mutex::new(World::new(empty.clone(), gripper)));
    // Home: the wrist camera's observe pose, or out of the fixed camera's view.
    let home = match opts.setup {
        HandEyeSetup::EyeInHand => cell.observe,
        HandEyeSetup::EyeToHand => super::cell::EYE_TO_HAND_PARK.to_pose()?,
    };
    let fake = FakeKortexServer::start_local(FakeArmConfig {
        time_scale: opts.time_scale,
        home_pose: crate::arm::kortex::pose::to_wire(&home),
        home_duration: Duration::from_secs(2),
        world: Some(world.clone()),
        ..FakeArmConfig::default()
    })
    .map_err(io)?;
    let mut settings = cfg.arm.clone();
    settings.address = "127.0.0.1".into();
    settings.port = fake.addr().port();
    settings.dry_run = false;
    settings.home_action_name = "Home".into();
    settings.home_after_grasp = true;
    settings.place = None;
    if let Some(m) = opts.lift_check_m {
        settings.lift_check_m = m;
    }
    if opts.setup == HandEyeSetup::EyeInHand {
        settings.lift_check_m = 0.0;
    }
    let creds = ArmCredentials { username: "admin".into(), password: "admin".into() };
    let connect = || KortexClient::connect(settings.kortex_config(&creds)).map_err(io);
    let mut link = connect()?;
    let probe = fake.pose_probe();
    let tool = move || crate::arm::kortex::pose::from_wire(&probe()).unwrap_or_else(|_| Pose::identity());
    let mut camera = SimCamera::new(cell.clone(), world.clone(), opts.setup, Box::new(tool));
    camera.draw_gripper = opts.draw_gripper;
    let truth = camera.truth.clone();
    let (name, model) = match model {
        Some(m) => m,
        None => {
            let g = &cfg.geometry;
            let oracle = OracleModel {
                cell: cell.clone(),
                truth: truth.clone(),
                gripper,
                grasp_z_m: cfg.cell.table_z_m + g.object_height_m - g.grasp_depth_m,
                approach_m: settings.approach_clearance_m,
                margin_m: settings.gripper_margin_m,
            };
            ("oracle".to_string(), Box::new(oracle) as Box<dyn GraspModel>)
        }
    };
    let (extrinsics, capture) = match opts.setup {
        HandEyeSetup::EyeInHand => {
            (Extrinsics::EyeInHand { tool_t_camera: cell.tool_t_camera }, CapturePose::Measured(Arc::new(connect()?)))
        }
        HandEyeSetup::EyeToHand => {
            (Extrinsics::EyeToHand { base_t_camera: cell.base_t_camera }, CapturePose::Watched(Arc::new(connect()?)))
        }
    };
    let geometry = Geometry {
        intrinsics: cell.renderer.intrinsics.clone(),
        extrinsics,
        working: cell.map,
        options: cfg.geometry.options(),
    };
    let mut perception = Perception {
        camera: Box::new(camera),
        model,
        geometry,
        capture,
        frame_timeout: Duration::from_secs(1),
        grasp_box_margin: cfg.model.grasp_box_margin,
        kind_check: match &opts.kind_check {
            Some(p) => Some(KindCheck::load(p, opts.kind_check_min_probability)?),
            None => None,
        },
    };
    if let Some(out) = &opts.out {
        std::fs::create_dir_all(out).map_err(io)?;
    }
    let stopped = AtomicBool::new(false);
    let mut results = Vec::new();
    for i in 0..opts.trials {
        let (scene, k, object) = trial_scene(&cell, opts.setup, opts.split, opts.seed, i, opts.absent);
        // Back Home over an empty table, faults cleared, gripper open.
        {
            let mut w = world.lock().unwrap_or_else(|p| p.into_inner());
            *w = World::new(empty.clone(), gripper);
        }
        {
            use crate::arm::{ArmControl, ArmMotion};
            ArmControl::clear_faults(&link).map_err(io)?;
            link.set_gripper(0.0, settings.gripper_timeout()).map_err(io)?;
            crate::arm::motion::home_checked(&mut link, &settings).map_err(io)?;
        }
        world.lock().unwrap_or_else(|p| p.into_inner()).scene = scene.clone();
        let mut rec = GraspRecord::new(i as u64, &object, false);
        let mut working = None;
        for attempt in 0..2 {
            if attempt == 1 {
                rec = GraspRecord::new(i as u64, &object, false);
            }
            let (target, w) = perception.perceive(&mut rec);
            working = w;
            if let Some(t) = target {
                let (lift_m, min_iou) = (settings.lift_check_m, settings.lift_check_min_iou);
                let mut check = pipeline::LiftCheck::for_command(&rec, t, &settings, |object, first| {
                    perception.look_again(object, first, lift_m, min_iou)
                });
                let held_check = check.as_mut().map(|c| c as &mut dyn crate::arm::motion::HeldCheck);
                pipeline::execute(&mut link, &t, &settings, &stopped, &mut rec, held_check);
                rec.lift_check = check.and_then(|c| c.look);
            }
            if !(rec.outcome == Outcome::Missed && settings.missed_grasp == MissedGraspPolicy::Retry) {
                break;
            }
        }
        let (held, collision) = {
            let w = world.lock().unwrap_or_else(|p| p.into_inner());
            let c = w.events.iter().find_map(|e| match e {
                super::world::WorldEvent::Collision { what } => Some(what.clone()),
                _ => None,
            });
            (w.held_index(), c)
        };
        if let (Some(what), Some(r)) = (&collision, rec.reason.as_mut()) {
            *r = format!("{r} (a finger hit {what})");
        }
        let specs = k.map(|k| scene.objects[k].grasps()).unwrap_or_default();
        let (position_error_mm, yaw_error_deg) = match &rec.pose {
            Some(p) => {
                let [x, y, _] = p.position_base_m;
                let best = specs.iter().min_by(|a, b| (a.x - x).hypot(a.y - y).total_cmp(&(b.x - x).hypot(b.y - y)));
                match best {
                    Some(g) => {
                        let dyaw = fold_half_turn(p.yaw_deg.to_radians() - g.yaw, 0.0).abs().to_degrees();
                        (Some((g.x - x).hypot(g.y - y) * 1e3), Some(dyaw))
                    }
                    None => (None, None),
                }
            }
            None => (None, None),
        };
        if let (Some(out), Some(w)) = (&opts.out, &working) {
            let t = truth.lock().unwrap_or_else(|p| p.into_inner()).clone();
            write_png(&out.join(format!("trial-{i:04}.png")), &annotated(w, &rec, t.as_ref(), k, &cell))?;
        }
        results.push(TrialResult {
            trial: i,
            object,
            outcome: rec.outcome,
            // Asked for an absent object, only a refusal with nothing moved is right.
            success: match k {
                Some(k) => held == Some(k),
                None => held.is_none() && rec.outcome == Outcome::Refused,
            },
            wrong_object: held.is_some_and(|h| Some(h) != k),
            position_error_mm,
            yaw_error_deg,
            gripper_opening_mm: rec.gripper_opening_m.map(|m| m * 1e3),
            kind_check: rec.kind_check.clone(),
            lift_check: rec.lift_check.clone(),
            reason: rec.reason.clone(),
        });
        if opts.progress {
            let ok = results.iter().filter(|r| r.success).count();
            let width = 30;
            let filled = width * (i + 1) / opts.trials.max(1);
            eprint!(
                "\r[{}{}] {}/{} trials, {ok} held ",
                "#".repeat(filled),
                " ".repeat(width - filled),
                i + 1,
                opts.trials
            );
        }
    }
    if opts.progress {
        eprintln!();
    }
    let n = results.len().max(1) as f64;
    let pos: Vec<f64> = results.iter().filter_map(|r| r.position_error_mm).collect();
    let yaw: Vec<f64> = results.iter().filter_map(|r| r.yaw_error_deg).collect();
    let count = |o: Outcome| results.iter().filter(|r| r.outcome == o).count();
    let report = TrialReport {
        setup: opts.setup,
        perception: name,
        absent: opts.absent,
        trials: results.len(),
        success_rate: results.iter().filter(|r| r.success).count() as f64 / n,
        wrong_object_rate: results.iter().filter(|r| r.wrong_object).count() as f64 / n,
        missed: count(Outcome::Missed),
        put_back: results.iter().filter(|r| r.lift_check.as_ref().is_some_and(|l| !l.held)).count(),
        refused: count(Outcome::Refused),
        kind_refused: results
            .iter()
            .filter(|r| r.outcome == Outcome::Refused && r.kind_check.as_ref().is_some_and(|l| !l.passed))
            .count(),
        failed: count(Outcome::Failed),
        position_error_mm_median: quantile(&pos, 0.5),
        position_error_mm_p90: quantile(&pos, 0.9),
        yaw_error_deg_median: quantile(&yaw, 0.5),
        yaw_error_deg_p90: quantile(&yaw, 0.9),
        seconds: start.elapsed().as_secs_f64(),
        results,
    };
    if let Some(out) = &opts.out {
        let lines: String =
            report.results.iter().map(|r| serde_json::to_string(r).expect("serialisable") + "\n").collect();
        std::fs::write(out.join("trials.jsonl"), lines).map_err(io)?;
    }
    Ok(report)
}
