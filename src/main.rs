//! The `graspd` command line. Thin by design: every subcommand parses its
//! arguments and calls into the library.
//!
//! Exit codes: 0 success; 1 the operation failed (a refused grasp, an unreachable
//! device, a bad model output); 2 usage error or a subcommand not built yet;
//! 3 invalid configuration.

use std::path::PathBuf;
use std::process::ExitCode;

use anyhow::Context;
use clap::{Parser, Subcommand};

use graspd::config::{Config, ConfigError};

const DEFAULT_CONFIG: &str = "firmware_config/graspd.toml";

#[derive(Parser)]
#[command(name = "graspd", version, about = "Tell a robot arm what to grasp")]
struct Cli {
    #[command(subcommand)]
    cmd: Cmd,
}

#[derive(Subcommand)]
enum Cmd {
    /// Run the daemon (the systemd service).
    Run {
        #[arg(long, default_value = DEFAULT_CONFIG)]
        config: PathBuf,
    },
    /// Send a grasp command to a running daemon.
    Grasp {
        /// Object name or utterance ("red cup", "pick up the banana").
        what: String,
        #[arg(long, default_value = DEFAULT_CONFIG)]
        config: PathBuf,
        #[arg(long)]
        json: bool,
        #[arg(long)]
        wait: bool,
    },
    /// A grasp on recorded frames: camera replay → model → pose → motion plan, no motion sent.
    DryRun {
        #[arg(long, default_value = DEFAULT_CONFIG)]
        config: PathBuf,
        /// Object name or utterance.
        #[arg(long, default_value = "red cup")]
        object: String,
        #[arg(long)]
        json: bool,
    },
    /// Run one VCoT query on an image file.
    Infer {
        /// Model package folder (models/export.py output).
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
    },
    /// Hand-eye calibration.
    Calibrate,
    /// Score model packages on a Grasp-Anything-layout dataset.
    Eval,
    /// Talk to the arm directly (status, home, stop, open, close).
    Arm,
    /// Serve a fake Kortex arm on loopback, for tests and demos.
    FakeArm,
    /// List the camera's formats and controls.
    Doctor,
    /// Validate a configuration file and print the typed result.
    CheckConfig { file: PathBuf },
}

fn not_built(name: &str) -> ExitCode {
    eprintln!("graspd {name}: not implemented in this build yet");
    ExitCode::from(2)
}

fn load_config(path: &PathBuf) -> Result<Config, ExitCode> {
    Config::load(path).map_err(|e| {
        eprintln!("{e}");
        match e {
            ConfigError::Invalid(_) => ExitCode::from(3),
            _ => ExitCode::from(1),
        }
    })
}

fn infer(model: PathBuf, image: PathBuf, object: String, device: String, json: bool) -> anyhow::Result<()> {
    let mut m = graspd::model::load(&model, &device).with_context(|| format!("loading {}", model.display()))?;
    let img = image::open(&image).with_context(|| format!("reading {}", image.display()))?.to_rgb8();
    let working = graspd::model::preprocess::working_image(&img, m.working_size());
    let out = m.query(&working, &object)?;
    if json {
        println!("{}", serde_json::to_string_pretty(&out)?);
    } else {
        let g = out.grasp;
        println!(
            "box ({}, {}, {}, {})  crop ({}, {}, {}, {})  grasp x={} y={} w={} h={} θ={}°  in {:.0?}",
            out.bbox.x1, out.bbox.y1, out.bbox.x2, out.bbox.y2, out.crop.left, out.crop.top, out.crop.right,
            out.crop.bottom, g.x, g.y, g.w, g.h, g.theta_deg, out.timings.total
        );
    }
    Ok(())
}

fn main() -> ExitCode {
    graspd::logging::init();
    let cli = Cli::parse();
    let result = match cli.cmd {
        Cmd::CheckConfig { file } => match load_config(&file) {
            Ok(c) => {
                println!("{c:#?}");
                println!("{}: OK", file.display());
                Ok(())
            }
            Err(code) => return code,
        },
        Cmd::Infer { model, image, object, device, json } => infer(model, image, object, device, json),
        Cmd::Run { .. } => return not_built("run"),
        Cmd::Grasp { .. } => return not_built("grasp"),
        Cmd::DryRun { .. } => return not_built("dry-run"),
        Cmd::Calibrate => return not_built("calibrate"),
        Cmd::Eval => return not_built("eval"),
        Cmd::Arm => return not_built("arm"),
        Cmd::FakeArm => return not_built("fake-arm"),
        Cmd::Doctor => return not_built("doctor"),
    };
    match result {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("graspd: {e:#}");
            ExitCode::from(1)
        }
    }
}
