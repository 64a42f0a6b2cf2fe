//! `graspd-model`: the `graspd` command line built with the model runtime (libtorch).
//! `graspd` executes it for the commands that load a model ([`cli::Cmd::needs_model`]);
//! it runs the other commands too, as `graspd` does (src/cli/mod.rs).

use std::path::PathBuf;
use std::process::ExitCode;

use anyhow::Context;

use graspd::config::Config;

#[path = "../../cli/mod.rs"]
mod cli;

use cli::{exit_code, Cmd, EvalArgs, SimCmd};

/// The model's commands, in this process.
struct InProcess;

impl cli::ModelCommands for InProcess {
    fn run(&self, cmd: Cmd) -> ExitCode {
        let result: anyhow::Result<bool> = match cmd {
            Cmd::Infer { model, image, object, device, json, annotate } => {
                infer(model, image, object, device, json, annotate).map(|_| true)
            }
            Cmd::DryRun { config, object, frames, model, out, json } => {
                dry_run(config, object, frames, model, out, json)
            }
            Cmd::Run { config } => match Config::load(&config).map_err(cli::config_error) {
                Ok(cfg) => graspd::daemon::service::run_from_config(&cfg).map(|_| true).map_err(Into::into),
                Err(code) => return code,
            },
            Cmd::Eval(args) => eval(args).map(|_| true),
            Cmd::Prelabel { model, frames, objects, config, out, device } => {
                prelabel(model, frames, objects, config, out, device)
            }
            Cmd::Doctor { config, .. } => {
                let checks = graspd::daemon::doctor::run(&config);
                print!("{}", graspd::daemon::doctor::table(&checks));
                Ok(checks.iter().all(|c| c.status != graspd::daemon::doctor::Status::Fail))
            }
            Cmd::Sim(SimCmd::Trial {
                trials,
                seed,
                setup,
                model,
                split,
                out,
                time_scale,
                device,
                absent,
                lift_check,
                draw_gripper,
                kind_check,
                kind_check_min_probability,
                config,
                json,
            }) => (|| {
                use graspd::sim::{trial, Split};
                let cfg = Config::load(&config)?;
                let setup = match setup {
                    Some(v) => graspd::geometry::HandEyeSetup::parse(&v)?,
                    None => cfg.geometry.mode,
                };
                let model = match model.as_str() {
                    "oracle" => None,
                    spec => Some((spec.to_string(), open_model(spec, &device, &cfg.model)?)),
                };
                let opts = trial::TrialOptions {
                    trials,
                    seed,
                    setup,
                    split: Split::parse(&split)?,
                    out,
                    time_scale,
                    progress: !json,
                    absent,
                    lift_check_m: lift_check,
                    draw_gripper,
                    kind_check: match kind_check.as_deref() {
                        None => cfg.model.kind_check.clone(),
                        Some("off") => None,
                        Some(p) => Some(PathBuf::from(p)),
                    },
                    kind_check_min_probability: kind_check_min_probability
                        .unwrap_or(cfg.model.kind_check_min_probability),
                };
                let r = trial::run_trials(&cfg, &opts, model)?;
                if json {
                    println!("{}", serde_json::to_string_pretty(&r)?);
                } else {
                    println!("{}", r.text());
                }
                Ok(r.success_rate > 0.0 || r.trials == 0)
            })(),
            _ => unreachable!("cli::main runs the commands that load no model"),
        };
        exit_code(result)
    }
}

fn main() -> ExitCode {
    cli::main(&InProcess)
}

fn infer(
    model: PathBuf,
    image: PathBuf,
    object: String,
    device: String,
    json: bool,
    annotate: Option<PathBuf>,
) -> anyhow::Result<()> {
    let t0 = std::time::Instant::now();
    let mut m = open_model(&model.to_string_lossy(), &device, &no_config())?;
    let load_s = t0.elapsed().as_secs_f64();
    // The package's resident cost once loaded (the peak during load can be higher): on stderr,
    // beside the JSON (whose keys are the reference's), and there even when the query then fails
    // (scripts/bench-3b.sh reads it).
    let resident = resident_mib();
    eprintln!(
        "graspd infer: {} loaded in {load_s:.1} s; resident {} after load",
        model.display(),
        resident.map_or("unknown".into(), |r| format!("{r:.0} MiB"))
    );
    // JPEG through libjpeg-turbo as PIL decodes it (the official code's pixels).
    let img = graspd::camera::jpeg::open_rgb(&image).map_err(|e| anyhow::anyhow!("reading {e}"))?;
    let working = graspd::model::preprocess::working_image(&img, m.working_size());
    let result = m.query(&working, &object);
    if let (Some(path), Ok(out)) = (&annotate, &result) {
        graspd::annotate::annotate(&working, Some(&out.bbox), Some(&out.crop), Some(&out.grasp))
            .save(path)
            .with_context(|| format!("writing {}", path.display()))?;
    } else if let Some(path) = &annotate {
        working.save(path).with_context(|| format!("writing {}", path.display()))?;
    }
    let out = result?;
    if json {
        println!("{}", serde_json::to_string_pretty(&out.infer_json(m.head()))?);
    } else {
        let g = out.grasp;
        println!(
            "box ({}, {}, {}, {})  crop ({}, {}, {}, {})  grasp x={} y={} w={} h={} θ={}°  in {:.0?}",
            out.bbox.x1,
            out.bbox.y1,
            out.bbox.x2,
            out.bbox.y2,
            out.crop.left,
            out.crop.top,
            out.crop.right,
            out.crop.bottom,
            g.x,
            g.y,
            g.w,
            g.h,
            g.theta_deg,
            out.timings.total
        );
    }
    Ok(())
}

/// A `--model`: a package folder, `remote:grpc://HOST:PORT/MODEL[?package_id=ID]`, or (with a
/// config) `remote` for its `[model.remote]`.
fn open_model(
    spec: &str,
    device: &str,
    settings: &graspd::model::ModelSettings,
) -> anyhow::Result<Box<dyn graspd::model::GraspModel>> {
    graspd::model::open_spec(spec, device, settings).with_context(|| format!("loading {spec}"))
}

/// The model settings of a command that reads no config (`remote` then names nothing).
fn no_config() -> graspd::model::ModelSettings {
    toml::from_str("").expect("every [model] field has a default")
}

/// This process's resident set (VmRSS) in MiB; `None` where /proc is not Linux's.
fn resident_mib() -> Option<f64> {
    let status = std::fs::read_to_string("/proc/self/status").ok()?;
    let kb: f64 =
        status.lines().find_map(|l| l.strip_prefix("VmRSS:"))?.trim().trim_end_matches("kB").trim().parse().ok()?;
    Some(kb / 1024.0)
}

fn dry_run(
    config: PathBuf,
    object: String,
    frames: Option<PathBuf>,
    model: Option<PathBuf>,
    out: Option<PathBuf>,
    json: bool,
) -> anyhow::Result<bool> {
    let mut cfg = Config::load(&config)?;
    if let Some(f) = frames {
        cfg.dry_run.frames = f;
    }
    if let Some(m) = model {
        let spec = m.to_string_lossy();
        if spec.starts_with("remote:") {
            cfg.model.backend = graspd::model::Backend::Remote;
            cfg.model.remote =
                Some(graspd::model::remote::RemoteSettings::parse_spec(&spec).map_err(anyhow::Error::msg)?);
            cfg.model.package = PathBuf::new();
        } else {
            cfg.model.backend = graspd::model::Backend::Local;
            cfg.model.package = m;
        }
    }
    if let Some(o) = out {
        cfg.dry_run.out_dir = o;
    }
    let (rec, written) = graspd::daemon::dry_run(&cfg, &object)?;
    if json {
        println!("{}", serde_json::to_string_pretty(&rec)?);
    } else {
        println!("{}", rec.summary());
        for m in &rec.motions {
            println!("  planned, not sent: {}", m.motion);
        }
        for p in &written {
            println!("  wrote {}", p.display());
        }
    }
    Ok(rec.outcome == graspd::daemon::pipeline::Outcome::Succeeded)
}

fn eval(args: EvalArgs) -> anyhow::Result<()> {
    let EvalArgs { models, dataset, split, limit, rule, decode, json, out, resume, device } = args;
    use graspd::eval::{dataset::Dataset, metric::SuccessRule, run};
    let rule = match rule.as_str() {
        "vcot" => SuccessRule::Vcot,
        "classic" => SuccessRule::ClassicModPi,
        other => anyhow::bail!("--rule {other}: expected vcot or classic"),
    };
    let decode: graspd::model::decode::DecodeRule = decode.parse().map_err(|e| anyhow::anyhow!("--decode: {e}"))?;
    if resume && out.is_none() {
        anyhow::bail!("--resume needs --out (where the predictions are)");
    }
    let ds = Dataset::open(&dataset)?;
    let samples = if ds.has_labels_jsonl() {
        let name = split.as_ref().map(|s| s.to_string_lossy().to_string());
        let s = ds.jsonl_samples(name.as_deref());
        if s.is_empty() {
            anyhow::bail!(
                "{}: no samples{}",
                dataset.join("labels.jsonl").display(),
                name.map(|n| format!(" of split `{n}`")).unwrap_or_default()
            );
        }
        s
    } else {
        let split = split.context("--split: the Grasp-Anything layout needs its split CSV")?;
        graspd::eval::dataset::read_split(&split)?
    };
    let mut loaded = Vec::new();
    for m in &models {
        let name = m.file_name().map(|n| n.to_string_lossy().to_string()).unwrap_or_else(|| m.display().to_string());
        loaded.push((name, open_model(&m.to_string_lossy(), &device, &no_config())?));
    }
    // Ctrl-C ends the run after the current sample; what was scored is kept (--resume goes on).
    let stop = std::sync::Arc::new(std::sync::atomic::AtomicBool::new(false));
    signal_hook::flag::register(signal_hook::consts::SIGINT, stop.clone())?;
    let opts = run::EvalOptions { limit, rule, decode, out, resume, stop, progress: !json };
    let report = run::run(&mut loaded, &ds, &samples, &opts)?;
    if json {
        println!("{}", serde_json::to_string_pretty(&report)?);
    } else {
        print!("{}", report.text());
    }
    Ok(())
}

fn prelabel(
    model: PathBuf,
    frames: PathBuf,
    objects: Vec<String>,
    config: PathBuf,
    out: PathBuf,
    device: String,
) -> anyhow::Result<bool> {
    use graspd::eval::prelabel;
    let objects: Vec<String> = objects.iter().map(|o| o.trim().to_string()).filter(|o| !o.is_empty()).collect();
    anyhow::ensure!(!objects.is_empty(), "--objects: no object names");
    let roi = Config::load(&config)?.geometry.roi;
    let mut m = open_model(&model.to_string_lossy(), &device, &no_config())?;
    let files = prelabel::frame_files(&frames)?;
    let labels = prelabel::prelabel(m.as_mut(), &files, &objects, roi)?;
    std::fs::write(&out, prelabel::cvat_xml(&labels, &objects))
        .with_context(|| format!("writing {}", out.display()))?;
    for o in &objects {
        let found = labels.iter().filter(|f| f.found.iter().any(|p| &p.object == o)).count();
        println!("{o}: found in {found} of {} frames", labels.len());
    }
    for f in &labels {
        for (o, why) in &f.not_found {
            println!("  {}: no {o:?}: {why}", f.name);
        }
    }
    println!(
        "wrote {} (CVAT for images 1.1: import it into the task holding these frames, then correct)",
        out.display()
    );
    Ok(true)
}
