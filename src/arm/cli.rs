//! Entry points for `graspd fake-arm` and `graspd arm <command>`.
//!
//! Wiring in main.rs (sketch):
//! ```text
//! graspd fake-arm --listen 127.0.0.1:10000 [--fault drop|stall|abort[:SUB]|error:UID:CODE:SUB[:TEXT]|…]
//!     run_fake_arm(&listen, FakeArmConfig::default(), &faults /* each parsed with str::parse::<FakeFault> */)
//! graspd arm status|home|stop|open|close|clear-faults|gripper P|move --pose x,y,z,tx,ty,tz [--json]
//!     let mut arm = connect(&cfg.arm, &cfg.arm.credentials(password))?;
//!     let out = run_arm_command(&mut arm, &cmd, &cfg.arm)?;   // ArmCommand::Move(parse_pose_arg(s)?)
//!     println!("{}", if json { serde_json::to_string(&out)? } else { out.to_string() });
//! ```

use std::convert::Infallible;

use serde::Serialize;

use super::kortex::fake::{FakeArmConfig, FakeError, FakeFault, FakeKortexServer};
use super::motion::{home_checked, move_checked, stop_after_failure};
use super::settings::ArmSettings;
use super::{Arm, ArmError, ArmState, DryRunArm};
use crate::geometry::{Base, KortexPose, Pose, Tool};

/// `graspd fake-arm --listen 127.0.0.1:PORT [--fault SPEC]…`: serves until
/// the process is killed. Fault specs: see `FakeFault::from_str`.
pub fn run_fake_arm(listen: &str, cfg: FakeArmConfig, faults: &[FakeFault]) -> Result<Infallible, FakeError> {
    let server = FakeKortexServer::start(listen, cfg)?;
    for f in faults {
        server.inject(f.clone());
    }
    log::info!("fake arm ready on {}", server.addr());
    server.serve_forever()
}

/// Ctrl-C / SIGTERM during `graspd arm …`: interrupts the wait in progress, so the
/// command fails at once and sends Stop, instead of the process dying mid-move (or
/// waiting out a stalled link) with the arm still moving. A second signal exits at once
/// with status 130 (the operator means it).
pub fn interrupt_on_signal(interrupt: super::Interrupt) -> std::io::Result<()> {
    use signal_hook::consts::{SIGINT, SIGTERM};
    let mut signals = signal_hook::iterator::Signals::new([SIGINT, SIGTERM])?;
    std::thread::Builder::new()
        .name("graspd-arm-signal".into())
        .spawn(move || {
            for (n, signal) in signals.forever().enumerate() {
                if n > 0 {
                    signal_hook::low_level::exit(130);
                }
                log::warn!("signal {signal}: stopping the arm");
                interrupt.raise();
            }
        })
        .map(|_| ())
}

#[derive(Debug, Clone, PartialEq)]
pub enum ArmCommand {
    Status,
    Home,
    Stop,
    Open,
    Close,
    /// Gripper position 0 (open) … 1 (closed).
    Gripper(f64),
    Move(Pose<Base, Tool>),
    ClearFaults,
}

/// Parses `x,y,z,theta_x,theta_y,theta_z` in metres and degrees (Kortex units).
pub fn parse_pose_arg(s: &str) -> Result<Pose<Base, Tool>, ArmError> {
    KortexPose::parse_csv(s)
        .and_then(|k| k.to_pose())
        .map_err(|source| ArmError::BadPose { input: s.to_owned(), source })
}

/// Printable outcome of one command (`--json` prints `serde_json` of it).
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct ArmCommandOutput {
    pub command: String,
    pub ok: bool,
    pub dry_run: bool,
    pub state: Option<String>,
    /// x, y, z (m), theta_x, theta_y, theta_z (deg): the Kortex convention.
    pub pose: Option<[f64; 6]>,
    pub gripper: Option<f64>,
}

impl std::fmt::Display for ArmCommandOutput {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "{}: ok{}", self.command, if self.dry_run { " (dry run, nothing sent)" } else { "" })?;
        if let Some(s) = &self.state {
            write!(f, "\n  state:   {s}")?;
        }
        if let Some(p) = &self.pose {
            write!(
                f,
                "\n  pose:    x={:.4} y={:.4} z={:.4} m, θ=({:.2}, {:.2}, {:.2})°",
                p[0], p[1], p[2], p[3], p[4], p[5]
            )?;
        }
        if let Some(g) = self.gripper {
            write!(f, "\n  gripper: {g:.3} (0 open, 1 closed)")?;
        }
        Ok(())
    }
}

fn pose_array(p: &Pose<Base, Tool>) -> [f64; 6] {
    let k = KortexPose::from_pose(p);
    [k.x, k.y, k.z, k.theta_x, k.theta_y, k.theta_z]
}

fn state_name(s: ArmState) -> String {
    format!("{s:?}")
}

/// Runs one `graspd arm` command on a connected arm. Motion goes through the
/// safety envelope; with `settings.dry_run` it is only recorded.
pub fn run_arm_command(
    arm: &mut dyn Arm,
    cmd: &ArmCommand,
    settings: &ArmSettings,
) -> Result<ArmCommandOutput, ArmError> {
    if settings.dry_run {
        let mut dry = DryRunArm::new(Some(arm));
        let mut out = run_on(&mut dry, cmd, settings)?;
        out.dry_run = true;
        return Ok(out);
    }
    run_on(arm, cmd, settings)
}

fn run_on(arm: &mut dyn Arm, cmd: &ArmCommand, settings: &ArmSettings) -> Result<ArmCommandOutput, ArmError> {
    let mut out =
        ArmCommandOutput { command: String::new(), ok: true, dry_run: false, state: None, pose: None, gripper: None };
    match cmd {
        ArmCommand::Status => {
            out.command = "status".into();
            out.state = Some(state_name(arm.arm_state()?));
            out.pose = Some(pose_array(&arm.measured_pose()?));
            out.gripper = arm.measured_gripper()?;
        }
        ArmCommand::Home => {
            out.command = "home".into();
            home_checked(arm, settings)?;
        }
        ArmCommand::Stop => {
            out.command = "stop".into();
            arm.stop()?;
        }
        ArmCommand::ClearFaults => {
            out.command = "clear-faults".into();
            arm.clear_faults()?;
            out.state = Some(state_name(arm.arm_state()?));
        }
        ArmCommand::Open => {
            return run_on(arm, &ArmCommand::Gripper(0.0), settings)
                .map(|o| ArmCommandOutput { command: "open".into(), ..o })
        }
        ArmCommand::Close => {
            return run_on(arm, &ArmCommand::Gripper(1.0), settings)
                .map(|o| ArmCommandOutput { command: "close".into(), ..o })
        }
        ArmCommand::Gripper(p) => {
            let (name, position) = ("gripper", *p);
            out.command = name.into();
            if !(position.is_finite() && (0.0..=1.0).contains(&position)) {
                return Err(ArmError::InvalidInput(format!("gripper position {position} is outside 0..1")));
            }
            match arm.set_gripper(position, settings.gripper_timeout()) {
                Ok(v) => out.gripper = Some(v),
                Err(e) => {
                    let stop_outcome = stop_after_failure(arm);
                    return Err(ArmError::CommandFailed { command: name.into(), cause: Box::new(e), stop_outcome });
                }
            }
        }
        ArmCommand::Move(target) => {
            out.command = "move".into();
            move_checked(arm, target, settings)?;
            out.pose = Some(pose_array(target));
        }
    }
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn pose_argument_is_metres_and_degrees() {
        let p = parse_pose_arg("0.5, 0.1,0.2,180,0,45").unwrap();
        let want = Pose::<Base, Tool>::top_down(0.5, 0.1, 0.2, std::f64::consts::FRAC_PI_4);
        assert_eq!(p.translation(), want.translation());
        assert!((p.inverse() * want).isometry().rotation.angle() < 1e-12);
        let a = pose_array(&p);
        assert!((a[3] - 180.0).abs() < 1e-9 && a[4].abs() < 1e-9 && (a[5] - 45.0).abs() < 1e-9, "{a:?}");
        assert!(parse_pose_arg("1,2,3").is_err());
        assert!(parse_pose_arg("1,2,3,4,5,x").is_err());
        assert!(parse_pose_arg("1,2,3,4,5,inf").is_err());
    }
}
