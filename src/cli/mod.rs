//! The `graspd` command line, shared by its two binaries (not part of the library):
//!
//! * `graspd` (src/main.rs) links no libtorch, so that the commands an operator types while
//!   the arm moves (`grasp stop`, `grasp`, `arm stop`) start in milliseconds. It runs every
//!   command itself except those that load a model ([`Cmd::needs_model`]), for which it
//!   executes `graspd-model` beside it with the same arguments.
//! * `graspd-model` (src/bin/graspd-model) is the same command line built with the model
//!   runtime: `run`, `dry-run`, `infer`, `prelabel`, `eval`, `doctor` and `sim trial`.
//!
//! Thin by design: every subcommand parses its arguments and calls into the library.
//!
//! Exit codes: 0 success; 1 the operation failed (a refused grasp, an unreachable
//! device, a bad model output); 2 usage error or a subcommand not built yet;
//! 3 invalid configuration.

use std::path::PathBuf;
use std::process::ExitCode;

use anyhow::Context;
use clap::{Parser, Subcommand};

use graspd::config::{Config, ConfigError};

pub const DEFAULT_CONFIG: &str = "firmware_config/graspd.toml";

#[derive(Parser)]
#[command(name = "graspd", version, about = "Tell a robot arm what to grasp")]
pub struct Cli {
    #[command(subcommand)]
    pub cmd: Cmd,
}

#[derive(Subcommand)]
pub enum CalibrateCmd {
    /// Solve AX = XB from collected samples and write the extrinsics file.
    Solve {
        /// Samples: JSON `{"samples":[{"base_T_gripper":4x4,"cam_T_target":4x4},...]}` or JSONL.
        #[arg(long)]
        samples: PathBuf,
        /// eye-in-hand or eye-to-hand.
        #[arg(long, default_value = "eye-in-hand")]
        setup: String,
        /// tsai, park, daniilidis or refined (joint nonlinear refinement).
        #[arg(long, default_value = "refined")]
        method: String,
        #[arg(long)]
        out: PathBuf,
        #[arg(long)]
        json: bool,
    },
    /// Move the arm through poses (envelope-checked), detect the AprilTag in each frame,
    /// and write the samples file `calibrate solve` reads.
    Collect {
        #[arg(long, default_value = DEFAULT_CONFIG)]
        config: PathBuf,
        /// Poses: JSONL / JSON of Kortex poses x,y,z,theta_x,theta_y,theta_z (m, deg).
        #[arg(long, conflicts_with = "auto")]
        poses: Option<PathBuf>,
        /// Generate N poses on a spherical cap looking at [calibrate.collect.auto] centre.
        #[arg(long)]
        auto: Option<usize>,
        #[arg(long)]
        out: PathBuf,
        #[arg(long)]
        json: bool,
    },
}

#[derive(Subcommand)]
pub enum SimCmd {
    /// Closed-loop trials: graspd's pipeline against the simulated cell (fake arm holding the scene, simulated camera).
    Trial {
        #[arg(long, default_value_t = 20)]
        trials: usize,
        #[arg(long, default_value_t = 0)]
        seed: u64,
        /// eye-in-hand or eye-to-hand (default: the configured geometry.mode).
        #[arg(long)]
        setup: Option<String>,
        /// Perception: `oracle` (the true box and grasp), a model package folder,
        /// `remote:grpc://HOST:PORT/MODEL[?package_id=ID]` (a Triton server), or `remote` (the config's [model.remote]).
        #[arg(long, default_value = "oracle")]
        model: String,
        #[arg(long, default_value = "seen")]
        split: String,
        /// Annotated PNG per trial (true boxes beside the model's) and trials.jsonl.
        #[arg(long)]
        out: Option<PathBuf>,
        /// The fake arm's time scale (1 = real time).
        #[arg(long, default_value_t = 0.01)]
        time_scale: f64,
        #[arg(long, default_value = "cpu")]
        device: String,
        /// Name an object that is not on the table in every command (the same scenes): the
        /// right answer is a refusal, and the figure is how often another object is grasped.
        #[arg(long)]
        absent: bool,
        /// `[arm] lift_check_m` for these trials (metres; 0 = off; default: the config's).
        /// Eye-to-hand only: lift this far, look again, put back what is not the named object.
        #[arg(long)]
        lift_check: Option<f64>,
        /// Draw the gripper and the wrist in the fixed camera's frames (eye-to-hand): the
        /// fingers hide part of what they hold, as on a real cell.
        #[arg(long)]
        draw_gripper: bool,
        /// The kind check's package (`off`: none; default: the config's `[model] kind_check`):
        /// refuse a box that does not look like the named kind.
        #[arg(long)]
        kind_check: Option<String>,
        /// `[model] kind_check_min_probability` for these trials (0: record, refuse nothing;
        /// default: the config's).
        #[arg(long)]
        kind_check_min_probability: Option<f64>,
        #[arg(long, default_value = DEFAULT_CONFIG)]
        config: PathBuf,
        #[arg(long)]
        json: bool,
    },
    /// Render a scene file as the configured camera sees it: a camera frame (PNG), usable as a recorded frame.
    Render {
        /// Scene file (TOML or JSON), e.g. firmware_config/scenes/demo.toml.
        #[arg(long)]
        scene: PathBuf,
        /// The camera frame (PNG).
        #[arg(long)]
        out: PathBuf,
        /// eye-in-hand (at the observe pose) or eye-to-hand; default: the configured geometry.mode.
        #[arg(long)]
        view: Option<String>,
        /// Also write the 416² working image.
        #[arg(long)]
        working: Option<PathBuf>,
        #[arg(long, default_value = DEFAULT_CONFIG)]
        config: PathBuf,
    },
    /// Write synthetic scenes as a dataset: images/<scene>.png (416² working images) + labels.jsonl.
    Dataset {
        /// seen, unseen-colour, unseen-background or unseen-clutter.
        #[arg(long)]
        split: String,
        #[arg(long)]
        scenes: usize,
        #[arg(long, default_value_t = 0)]
        seed: u64,
        #[arg(long)]
        out: PathBuf,
        #[arg(long, default_value = DEFAULT_CONFIG)]
        config: PathBuf,
        /// Worker threads (the output does not depend on it).
        #[arg(long, default_value_t = 1)]
        jobs: usize,
        /// Share of scenes seen by the eye-to-hand camera (training sets may lean on it).
        #[arg(long, default_value_t = graspd::sim::dataset::Emphasis::default().eye_to_hand_share)]
        eye_to_hand_share: f64,
        /// Probability that a later graspable object shares a colour or kind with an earlier
        /// one and stands near it (training sets; 0 for evaluation sets).
        #[arg(long, default_value_t = graspd::sim::dataset::Emphasis::default().confusable)]
        confusable: f64,
        #[arg(long)]
        json: bool,
    },
}

#[derive(Subcommand)]
pub enum Cmd {
    /// Run the daemon (the systemd service).
    Run {
        #[arg(long, default_value = DEFAULT_CONFIG)]
        config: PathBuf,
    },
    /// Send a grasp command to a running daemon ("red cup", "pick up the banana", "stop").
    Grasp {
        what: String,
        #[arg(long, default_value = DEFAULT_CONFIG)]
        config: PathBuf,
        /// Control socket (default: the config's commands.socket_path).
        #[arg(long)]
        socket: Option<PathBuf>,
        #[arg(long)]
        json: bool,
        /// Answer when the grasp has finished, with its result.
        #[arg(long)]
        wait: bool,
    },
    /// A grasp on recorded frames: replay → model → pose → checked motion plan, nothing sent.
    DryRun {
        #[arg(long, default_value = DEFAULT_CONFIG)]
        config: PathBuf,
        /// Object name or utterance.
        #[arg(long, default_value = "cup")]
        object: String,
        /// Recorded frames (default: the config's dry_run.frames).
        #[arg(long)]
        frames: Option<PathBuf>,
        /// Model package or `remote:grpc://HOST:PORT/MODEL[?package_id=ID]` (default: the config's [model]).
        #[arg(long)]
        model: Option<PathBuf>,
        #[arg(long)]
        out: Option<PathBuf>,
        #[arg(long)]
        json: bool,
    },
    /// Run one VCoT query on an image file.
    Infer {
        /// Model package folder (models/export.py output), or `remote:grpc://HOST:PORT/MODEL[?package_id=ID]`.
        #[arg(long)]
        model: PathBuf,
        #[arg(long)]
        image: PathBuf,
        #[arg(long)]
        object: String,
        #[arg(long, default_value = "cpu")]
        device: String,
        #[arg(long)]
        json: bool,
        /// Write the working image with the box, the crop and the grasp drawn.
        #[arg(long)]
        annotate: Option<PathBuf>,
    },
    /// Pre-label recorded frames for correction in CVAT: the model boxes and grasps each named
    /// object; writes CVAT 1.1 XML (a box and a rotated grasp box per object found).
    Prelabel {
        /// Model package folder (the deployed one, a fine-tuned one, or the exported 3B).
        #[arg(long)]
        model: PathBuf,
        /// Recorded frames (PNG or JPEG), as `graspd record` writes them.
        #[arg(long)]
        frames: PathBuf,
        /// The cell's object names, comma-separated ("red cup,banana").
        #[arg(long, value_delimiter = ',', required = true)]
        objects: Vec<String>,
        /// The cell's config: its `geometry.roi` picks the working image, as inference does.
        #[arg(long, default_value = DEFAULT_CONFIG)]
        config: PathBuf,
        /// The CVAT 1.1 annotations file to write.
        #[arg(long)]
        out: PathBuf,
        #[arg(long, default_value = "cpu")]
        device: String,
    },
    /// Pixel grasp (camera pixels) → base-frame pose.
    PixelToPose {
        #[arg(long)]
        intrinsics: PathBuf,
        #[arg(long)]
        extrinsics: PathBuf,
        #[arg(long, allow_hyphen_values = true)]
        table_z: f64,
        /// Tool pose at capture (eye-in-hand): x,y,z,theta_x,theta_y,theta_z (m, deg).
        #[arg(long, allow_hyphen_values = true)]
        arm_pose: Option<String>,
        /// x,y,w,h,theta (camera pixels, degrees).
        #[arg(long, allow_hyphen_values = true)]
        grasp: String,
        #[arg(long)]
        json: bool,
    },
    /// Hand-eye calibration.
    #[command(subcommand)]
    Calibrate(CalibrateCmd),
    /// Score model packages with VCoT's metric on a Grasp-Anything-layout dataset or on
    /// graspd's own (a folder with labels.jsonl, as `graspd sim dataset` writes).
    Eval(EvalArgs),
    /// Talk to the arm directly: status, home, stop, open, close, clear-faults, gripper P, move --pose X,Y,Z,TX,TY,TZ.
    Arm {
        action: String,
        /// The gripper position (0 open … 1 closed).
        value: Option<String>,
        /// Target of `move`: x,y,z (m), theta_x,theta_y,theta_z (deg); checked against the workspace.
        #[arg(long, allow_hyphen_values = true)]
        pose: Option<String>,
        #[arg(long, default_value = DEFAULT_CONFIG)]
        config: PathBuf,
        #[arg(long)]
        json: bool,
    },
    /// Serve a fake Kortex arm on loopback, for tests and demos.
    #[command(after_help = graspd::arm::kortex::fake::fault_help())]
    FakeArm {
        #[arg(long, default_value = "127.0.0.1:10000")]
        listen: String,
        /// Inject a fault: abort[:SUB], drop, stall, error:UID:CODE:SUB[:TEXT], no-reply:UID, delay:UID:MS, malformed:UID (below).
        #[arg(long = "fault")]
        faults: Vec<String>,
        /// Tool pose at start-up and after Home: x,y,z (m), theta_x,theta_y,theta_z (deg).
        /// The default is the Gen3's Home, which looks sideways; a wrist camera needs a pose
        /// looking down at the table, e.g. 0.45,0,0.22,180,0,90.
        #[arg(long, allow_hyphen_values = true)]
        home_pose: Option<String>,
        /// Multiplies every simulated duration (0.1: ten times faster than a real arm).
        #[arg(long, default_value_t = 1.0)]
        time_scale: f64,
        /// Open connections served at once; more are closed when accepted.
        #[arg(long, default_value_t = 16)]
        max_connections: usize,
        /// An object this wide (m) is between the fingers at every close: the 2F-85 stops
        /// on it and its feedback reads that opening. Without it the fingers close fully,
        /// which graspd reports as a missed grasp.
        #[arg(long)]
        object_width_m: Option<f64>,
    },
    /// Check the cell: config, camera (a test frame), calibration, model (a warm-up
    /// query), arm (session, state, faults), control socket. Nothing moves.
    Doctor {
        #[arg(long, default_value = DEFAULT_CONFIG)]
        config: PathBuf,
        /// Only list this V4L2 device's formats, sizes, frame rates and controls.
        #[arg(long)]
        device: Option<String>,
    },
    /// Record frames from the configured camera for dry-run replay.
    Record {
        #[arg(long, default_value = DEFAULT_CONFIG)]
        config: PathBuf,
        #[arg(long, default_value_t = 10)]
        frames: usize,
        #[arg(long)]
        out: PathBuf,
    },
    /// The simulated cell: synthetic datasets, scene renders and closed-loop trials.
    #[command(subcommand)]
    Sim(SimCmd),
    /// Validate a configuration file and every file it names (model package, calibration,
    /// recorded frames, password, voice model), and print the typed result.
    CheckConfig { file: PathBuf },
}

/// `graspd eval`'s options.
#[derive(clap::Args)]
pub struct EvalArgs {
    /// Model package or `remote:grpc://HOST:PORT/MODEL[?package_id=ID]`; repeat to compare on the same samples.
    #[arg(long = "model", required = true)]
    pub models: Vec<PathBuf>,
    #[arg(long)]
    pub dataset: PathBuf,
    /// Grasp-Anything layout: the split CSV (`<scene>_<k>,object,description`), required.
    /// labels.jsonl layout: optional, keeps only that split (e.g. `seen`).
    #[arg(long)]
    pub split: Option<PathBuf>,
    #[arg(long)]
    pub limit: Option<usize>,
    /// vcot (published numbers) or classic (Cornell/Jacquard modulo-π).
    #[arg(long, default_value = "vcot")]
    pub rule: String,
    /// How generated tokens are read: strict (only <loc> tokens, what the robot runs) or
    /// official (every digit run of the decoded text, as the official eval's parse_token_str).
    #[arg(long, default_value = "strict")]
    pub decode: String,
    #[arg(long)]
    pub json: bool,
    /// Per-sample predictions (JSONL) and annotated failures.
    #[arg(long)]
    pub out: Option<PathBuf>,
    /// Continue from the JSONL in --out.
    #[arg(long)]
    pub resume: bool,
    #[arg(long, default_value = "cpu")]
    pub device: String,
}

pub fn print<T: serde::Serialize + std::fmt::Display>(v: &T, json: bool) -> anyhow::Result<()> {
    if json {
        println!("{}", serde_json::to_string_pretty(v)?);
    } else {
        println!("{v}");
    }
    Ok(())
}

fn arm(action: String, value: Option<String>, pose: Option<String>, config: PathBuf, json: bool) -> anyhow::Result<()> {
    use graspd::arm::cli::{parse_pose_arg, run_arm_command, ArmCommand};
    use graspd::arm::connect;
    let cfg = Config::load(&config)?;
    let cmd = match (action.as_str(), value) {
        ("status", None) => ArmCommand::Status,
        ("home", None) => ArmCommand::Home,
        ("stop", None) => ArmCommand::Stop,
        ("open", None) => ArmCommand::Open,
        ("close", None) => ArmCommand::Close,
        ("clear-faults", None) => ArmCommand::ClearFaults,
        ("gripper", Some(v)) => ArmCommand::Gripper(v.parse().context("gripper position 0..1")?),
        ("move", None) => {
            ArmCommand::Move(parse_pose_arg(&pose.context("move needs --pose x,y,z,theta_x,theta_y,theta_z")?)?)
        }
        (a, v) => anyhow::bail!(
            "arm {a} {}: expected status|home|stop|open|close|clear-faults|gripper P|move X,Y,Z,TX,TY,TZ",
            v.unwrap_or_default()
        ),
    };
    if cfg.dry_run.enabled && !matches!(cmd, ArmCommand::Status | ArmCommand::Stop) {
        anyhow::bail!("dry_run.enabled is set: graspd arm only reads status or stops");
    }
    let password = cfg.credentials.resolve()?;
    let mut client = connect(&cfg.arm, &cfg.arm.credentials(password))?;
    graspd::arm::cli::interrupt_on_signal(client.interrupt_handle())?;
    let out = run_arm_command(&mut client, &cmd, &cfg.arm)?;
    print(&out, json)
}

impl Cmd {
    /// The commands that load a model, which only `graspd-model` runs: the daemon, dry-run,
    /// `infer`, `prelabel`, `eval`, the full `doctor` (its warm-up query) and `sim trial`.
    pub fn needs_model(&self) -> bool {
        matches!(
            self,
            Cmd::Run { .. }
                | Cmd::DryRun { .. }
                | Cmd::Infer { .. }
                | Cmd::Prelabel { .. }
                | Cmd::Eval(_)
                | Cmd::Doctor { device: None, .. }
                | Cmd::Sim(SimCmd::Trial { .. })
        )
    }
}

/// How a binary runs the commands that load a model ([`Cmd::needs_model`]).
pub trait ModelCommands {
    fn run(&self, cmd: Cmd) -> ExitCode;
}

/// Parses the command line and runs it: the model's commands through `models`, every
/// other command here.
pub fn main(models: &dyn ModelCommands) -> ExitCode {
    graspd::logging::init();
    let cli = Cli::parse();
    if cli.cmd.needs_model() {
        return models.run(cli.cmd);
    }
    let result: anyhow::Result<bool> = match cli.cmd {
        Cmd::CheckConfig { file } => match Config::load_and_check_files(&file).map_err(config_error) {
            Ok(c) => {
                println!("{c:#?}");
                println!("{}", c.shared_facts());
                println!("{}: OK", file.display());
                Ok(true)
            }
            Err(code) => return code,
        },
        Cmd::Grasp { what, config, socket, json, wait } => (|| {
            let socket = match socket {
                Some(s) => s,
                None => Config::load(&config)?.commands.socket_path,
            };
            let (text, ok) = graspd::command::socket::grasp_cli(&socket, &what, wait, json)?;
            println!("{text}");
            Ok(ok)
        })(),
        Cmd::PixelToPose { intrinsics, extrinsics, table_z, arm_pose, grasp, json } => (|| {
            let arm_pose = arm_pose.map(|p| graspd::geometry::KortexPose::parse_csv(&p)).transpose()?;
            let g = graspd::geometry::parse_grasp_csv(&grasp)?;
            let r = graspd::geometry::pixel_to_pose_cli(
                &intrinsics,
                &extrinsics,
                table_z,
                arm_pose,
                (g.x, g.y, g.w, g.h, g.theta_deg),
            )?;
            if json {
                println!("{}", serde_json::to_string(&r)?);
            } else {
                println!("{}", serde_json::to_string_pretty(&r)?);
            }
            Ok(true)
        })(),
        Cmd::Calibrate(CalibrateCmd::Solve { samples, setup, method, out, json }) => (|| {
            let setup = match setup.replace('_', "-").as_str() {
                "eye-in-hand" => graspd::geometry::HandEyeSetup::EyeInHand,
                "eye-to-hand" => graspd::geometry::HandEyeSetup::EyeToHand,
                other => anyhow::bail!("--setup {other}: expected eye-in-hand or eye-to-hand"),
            };
            let method = graspd::geometry::HandEyeMethod::parse(&method)?;
            let r = graspd::geometry::solve_from_files(&samples, setup, method, &out)?;
            if json {
                println!("{}", serde_json::to_string_pretty(&r)?);
            } else {
                println!(
                    "{:?} {}: {} samples, residual {:.2} mm / {:.3}°, wrote {}",
                    r.setup, r.method, r.samples, r.residual_rms_mm, r.residual_rms_deg, r.out
                );
            }
            Ok(true)
        })(),
        Cmd::Calibrate(CalibrateCmd::Collect { config, poses, auto, out, json }) => (|| {
            use graspd::calibrate::{run_collect, PoseSource};
            let cfg = Config::load(&config)?;
            let source = match (poses, auto) {
                (Some(f), None) => PoseSource::File(f),
                (None, Some(n)) => PoseSource::Auto(n),
                _ => anyhow::bail!("give --poses FILE or --auto N"),
            };
            let password = cfg.credentials.resolve()?;
            let creds = cfg.arm.credentials(password);
            let report = run_collect(
                &cfg.arm,
                &creds,
                &cfg.camera,
                &cfg.geometry.intrinsics_path,
                &cfg.calibrate.collect,
                &source,
                &out,
            )?;
            print(&report, json)?;
            Ok(report.enough_for_solve)
        })(),
        Cmd::Arm { action, value, pose, config, json } => arm(action, value, pose, config, json).map(|_| true),
        Cmd::FakeArm { listen, faults, home_pose, time_scale, max_connections, object_width_m } => (|| {
            let faults: Vec<graspd::arm::kortex::fake::FakeFault> = faults
                .iter()
                .map(|f| f.parse())
                .collect::<Result<_, _>>()
                .map_err(|e| anyhow::anyhow!("--fault: {e}"))?;
            let mut cfg = graspd::arm::kortex::fake::FakeArmConfig::default();
            if let Some(p) = home_pose {
                let k = graspd::geometry::KortexPose::parse_csv(&p).context("--home-pose")?;
                cfg.home_pose = graspd::arm::kortex::pose::to_wire(&k.to_pose().context("--home-pose")?);
            }
            if !(time_scale.is_finite() && time_scale > 0.0 && time_scale <= 100.0) {
                anyhow::bail!("--time-scale {time_scale}: expected a number in (0, 100]");
            }
            cfg.time_scale = time_scale;
            if !(1..=1024).contains(&max_connections) {
                anyhow::bail!("--max-connections {max_connections}: expected 1..=1024");
            }
            cfg.max_connections = max_connections;
            if let Some(w) = object_width_m {
                // The Robotiq 2F-85's stroke: position 0 is 85 mm open, 1 is closed.
                const STROKE_M: f64 = 0.085;
                if !(w.is_finite() && w > 0.0 && w < STROKE_M) {
                    anyhow::bail!("--object-width-m {w}: expected a width in (0, {STROKE_M}) m");
                }
                cfg.gripper_object_at = Some(((STROKE_M - w) / STROKE_M) as f32);
            }
            graspd::arm::cli::run_fake_arm(&listen, cfg, &faults)?;
            Ok(true)
        })(),
        Cmd::Sim(SimCmd::Render { scene, out, view, working, config }) => (|| {
            use graspd::sim::{cell::CellViews, dataset::write_png, Scene};
            let cfg = Config::load(&config)?;
            let cell = CellViews::from_config(&cfg)?;
            let setup = match view {
                Some(v) => graspd::geometry::HandEyeSetup::parse(&v)?,
                None => cfg.geometry.mode,
            };
            let scene = Scene::load(&scene)?;
            let v = cell.nominal_view(setup);
            let frame = cell.renderer.render(&scene, &v.view, None);
            write_png(&out, &frame.rgb)?;
            println!("wrote {} ({}×{}, {:?})", out.display(), frame.rgb.width(), frame.rgb.height(), setup);
            if let Some(w) = working {
                let m = cell.map;
                write_png(
                    &w,
                    &graspd::model::preprocess::working_image_from(&frame.rgb, m.x0, m.y0, m.side, m.working),
                )?;
                println!("wrote {}", w.display());
            }
            let ((x0, x1), (y0, y1)) = cell.table_region(&v.view);
            println!("the working image sees the table over x {x0:.3}..{x1:.3} m, y {y0:.3}..{y1:.3} m (base frame, within the workspace)");
            for (k, o) in scene.objects.iter().enumerate() {
                if !cell.fits(&v.view, o) {
                    println!(
                        "note: object {k} ({}) is not wholly inside the working image or the workspace",
                        o.full_name()
                    );
                }
            }
            Ok(true)
        })(),
        Cmd::Sim(SimCmd::Dataset { split, scenes, seed, out, config, jobs, eye_to_hand_share, confusable, json }) => {
            (|| {
                use graspd::sim::{cell::CellViews, dataset, Split};
                let cfg = Config::load(&config)?;
                let cell = CellViews::from_config(&cfg)?;
                let opts = dataset::DatasetOptions {
                    split: Split::parse(&split)?,
                    scenes,
                    seed,
                    out: out.clone(),
                    jobs,
                    progress: !json,
                    emphasis: dataset::Emphasis { eye_to_hand_share, confusable },
                };
                let r = dataset::write_dataset(&cell, &opts)?;
                if json {
                    println!("{}", serde_json::to_string_pretty(&r)?);
                } else {
                    println!(
                        "{} scenes ({} eye-in-hand), {} labels of split {} in {:.1} s: wrote {}",
                        r.scenes,
                        r.eye_in_hand_scenes,
                        r.labels,
                        r.split,
                        r.seconds,
                        out.display()
                    );
                }
                Ok(true)
            })()
        }
        Cmd::Record { config, frames, out } => (|| {
            let cfg = Config::load(&config)?;
            let mut source = graspd::camera::open_source(&cfg.camera)?;
            let rec = graspd::camera::record(source.as_mut(), frames, &out)?;
            println!("recorded {} frames to {}", rec.frames.len(), out.display());
            Ok(true)
        })(),
        Cmd::Doctor { device: Some(device), .. } => (|| {
            println!("{}", graspd::camera::v4l2::doctor(&device)?);
            Ok(true)
        })(),
        Cmd::Run { .. }
        | Cmd::DryRun { .. }
        | Cmd::Infer { .. }
        | Cmd::Prelabel { .. }
        | Cmd::Eval(_)
        | Cmd::Doctor { device: None, .. }
        | Cmd::Sim(SimCmd::Trial { .. }) => unreachable!("needs_model() sent it to ModelCommands"),
    };
    exit_code(result)
}

/// A configuration that cannot be used, on stderr, and its exit code: 3 when it is invalid (the
/// error names file, key and line), 1 when it cannot be read.
pub fn config_error(e: ConfigError) -> ExitCode {
    eprintln!("{e}");
    match e {
        ConfigError::Invalid(_) => ExitCode::from(3),
        _ => ExitCode::from(1),
    }
}

/// The exit code of a command's result (see the module comment), its error on stderr.
pub fn exit_code(result: anyhow::Result<bool>) -> ExitCode {
    match result {
        Ok(true) => ExitCode::SUCCESS,
        Ok(false) => ExitCode::from(1),
        Err(e) => {
            eprintln!("graspd: {e:#}");
            ExitCode::from(1)
        }
    }
}
