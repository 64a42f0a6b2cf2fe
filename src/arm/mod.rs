//! Stage 4: the arm and gripper over Kinova's Kortex protocol, behind a safety envelope.
//!
//! Layers, bottom up:
//! - [`kortex`]: the wire protocol (codec, client, fake arm server);
//! - the hardware boundary, in two halves: [`ArmMotion`] (`&mut self`: move, gripper,
//!   Home; one owner) and [`ArmControl`] (`&self`, `Send + Sync`: stop, measured pose,
//!   fault state; the stop path's, from any thread); [`Arm`] is both on one link. Both
//!   are implemented by [`kortex::KortexClient`] and by [`DryRunArm`] (records the plan,
//!   sends no motion);
//! - [`safety`]: the envelope every target is checked against before it is sent;
//! - [`motion`]: the grasp sequence built on `Arm`;
//! - [`cli`]: what `graspd arm …` and `graspd fake-arm` call.
//!
//! Tool poses are `Pose<Base, Tool>` (geometry's typed frames) everywhere here: in the
//! arm traits, the plan, the envelope. Degrees only appear in Kortex messages, converted
//! in [`kortex::pose`].

pub mod cli;
pub mod kortex;
pub mod motion;
pub mod safety;
pub mod settings;

use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;
use std::time::Duration;

use thiserror::Error;

use crate::geometry::{Base, Pose, Tool};

pub use kortex::client::{KortexClient, KortexConfig, KortexError};
pub use safety::{SafetyEnvelope, SafetyViolation};
pub use settings::{ArmCredentials, ArmSettings, PlacePose, WorkspaceBox};

/// Interrupts every wait of one arm link at once (a move's ACTION_END, a reply,
/// the gripper settling), from any thread: `stop` and SIGTERM raise it while the
/// arm thread is blocked in a motion. Until cleared, the link refuses new calls
/// (Stop excepted) with [`KortexError::Interrupted`].
#[derive(Debug, Clone, Default)]
pub struct Interrupt(Arc<AtomicBool>);

impl Interrupt {
    pub fn raise(&self) {
        self.0.store(true, Ordering::SeqCst);
    }
    /// Re-arms the link for the next command.
    pub fn clear(&self) {
        self.0.store(false, Ordering::SeqCst);
    }
    pub fn is_raised(&self) -> bool {
        self.0.load(Ordering::SeqCst)
    }
}

/// Cartesian speed limits for one move.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize)]
pub struct CartesianSpeed {
    /// Translation speed, m/s.
    pub linear_mps: f64,
    /// Orientation speed, rad/s (sent to Kortex in deg/s).
    pub angular_radps: f64,
}

/// `Common.ArmState` as a Rust enum; unknown values are kept.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum ArmState {
    BaseInitialization,
    Idle,
    Initialization,
    InFault,
    Maintenance,
    ServoingLowLevel,
    ServoingReady,
    ServoingPlayingSequence,
    ServoingManuallyControlled,
    BrakeReleasing,
    Other(i32),
}

impl ArmState {
    pub fn from_kortex(v: i32) -> Self {
        match v {
            1 => Self::BaseInitialization,
            2 => Self::Idle,
            3 => Self::Initialization,
            4 => Self::InFault,
            5 => Self::Maintenance,
            6 => Self::ServoingLowLevel,
            7 => Self::ServoingReady,
            8 => Self::ServoingPlayingSequence,
            9 => Self::ServoingManuallyControlled,
            10 => Self::BrakeReleasing,
            other => Self::Other(other),
        }
    }
}

/// Errors of the arm stage.
#[derive(Debug, Error)]
pub enum ArmError {
    #[error(transparent)]
    Kortex(#[from] KortexError),
    #[error("target refused by the safety envelope: {0}")]
    Safety(#[from] SafetyViolation),
    #[error("{what} was aborted by the arm: {reason} (sub-code {sub_code})")]
    Aborted { what: String, sub_code: u32, reason: String },
    #[error("{what} did not finish within {timeout_s:.1} s")]
    MotionTimeout { what: String, timeout_s: f64 },
    #[error("{what} was interrupted by stop")]
    Interrupted { what: String },
    /// A request refused before anything moved; the text says why (built from the request's values).
    #[error("invalid request: {0}")]
    InvalidInput(String),
    /// A pose argument (`x,y,z,theta_x,theta_y,theta_z`) that does not parse or is not finite.
    #[error("invalid request: pose {input:?}: {source}")]
    BadPose {
        input: String,
        #[source]
        source: crate::geometry::GeometryError,
    },
    /// A motion command after the operator said stop (the daemon's interlock).
    #[error("stopped by the operator")]
    StoppedByOperator,
    #[error("the arm reports no gripper finger")]
    NoGripper,
    /// The measured pose as the arm sent it (`Debug` of the wire message), and why it is unusable.
    #[error("the arm reported an unusable tool pose: {wire}: {source}")]
    MeasuredPose {
        wire: String,
        #[source]
        source: crate::geometry::GeometryError,
    },
    #[error("grasp step {step} ({description}) failed: {source}; stop {stop_outcome}")]
    StepFailed {
        step: usize,
        description: String,
        #[source]
        source: Box<ArmError>,
        /// "sent" or why Stop could not be sent.
        stop_outcome: String,
    },
    /// A single `graspd arm` command (move, home, gripper) failed and Stop was tried.
    /// The cause is in the message, not chained as a source, so it prints once.
    #[error("{command} failed: {cause}; stop {stop_outcome}")]
    CommandFailed { command: String, cause: Box<ArmError>, stop_outcome: String },
}

/// The motion half of the hardware boundary: one link that moves the arm and its gripper,
/// owned by one thread (`&mut self`: a grasp sequence, `graspd arm`, calibration).
///
/// Motion calls block until the arm reports the end of the motion (or fail);
/// they never check the safety envelope themselves — [`motion`] and [`cli`]
/// do that before calling. While a call blocks, [`ArmControl`] (another link, or the
/// same client from another thread) stops the arm and [`ArmMotion::interrupt`] ends the wait.
pub trait ArmMotion {
    /// Moves the tool to `target` at `speed`; waits for ACTION_END.
    fn move_to_pose(
        &mut self,
        target: &Pose<Base, Tool>,
        speed: &CartesianSpeed,
        timeout: Duration,
    ) -> Result<(), ArmError>;
    /// Runs the stored joint-angle action called `action_name` (e.g. "Home"); waits for ACTION_END.
    fn home(&mut self, action_name: &str, timeout: Duration) -> Result<(), ArmError>;
    /// Gripper position, 0 = fully open, 1 = fully closed; waits until the
    /// fingers stop moving and returns the measured position.
    fn set_gripper(&mut self, position: f64, timeout: Duration) -> Result<f64, ArmError>;
    /// Stops the motion this link started, on this link: what a failed step (or
    /// `graspd arm stop`) sends. The operator's stop goes through [`ArmControl::stop_now`].
    fn stop(&mut self) -> Result<(), ArmError>;
    /// A motion sequence starts: from now on a lost link must end it, not be
    /// replaced by a new session (only Stop may reconnect).
    fn begin_sequence(&mut self) {}
    /// The sequence is over (either way): reconnecting is allowed again.
    fn end_sequence(&mut self) {}
    /// Motion frames written to the arm so far; `None` for a link that sends none.
    fn motion_frames_sent(&self) -> Option<u64> {
        None
    }
    /// What ends this link's waits from another thread (the stop path raises it);
    /// `None` for a link that never waits on an arm.
    fn interrupt(&self) -> Option<Interrupt> {
        None
    }
    /// True for a link that records motions instead of sending them ([`DryRunArm`]).
    fn is_dry_run(&self) -> bool {
        false
    }
    /// A dry run's motions planned since the last call; `None` for a link that sends.
    fn take_plan(&mut self) -> Option<Vec<PlannedMotion>> {
        None
    }
}

/// The control half: stop, measurements and fault state. `&self` and `Send + Sync`, so the
/// stop path (the operator's stop, the stop datagram, SIGTERM) and capture-time pose reads
/// use it from any thread while a motion call blocks on the [`ArmMotion`] link.
pub trait ArmControl: Send + Sync {
    /// Sends Stop now, waiting at most `reply_within` for the arm's acknowledgement (the
    /// frame is on the wire before the wait starts). Never refused by an interrupt.
    fn stop_now(&self, reply_within: Duration) -> Result<(), ArmError>;
    fn emergency_stop(&self) -> Result<(), ArmError>;
    fn clear_faults(&self) -> Result<(), ArmError>;
    fn measured_pose(&self) -> Result<Pose<Base, Tool>, ArmError>;
    /// Measured gripper position 0..1, `None` if no gripper is reported.
    fn measured_gripper(&self) -> Result<Option<f64>, ArmError>;
    fn arm_state(&self) -> Result<ArmState, ArmError>;
}

/// Both halves on one link, for the single-threaded tools (`graspd arm`, calibration, the
/// simulated cell): anything that is [`ArmMotion`] and [`ArmControl`].
pub trait Arm: ArmMotion + ArmControl {}

impl<T: ArmMotion + ArmControl + ?Sized> Arm for T {}

/// One motion command as recorded by [`DryRunArm`] (records show it as `daemon::record::MotionKind`).
#[derive(Debug, Clone, PartialEq)]
pub enum PlannedMotion {
    MoveTo { target: Pose<Base, Tool>, speed: CartesianSpeed },
    Home { action_name: String },
    Gripper { position: f64 },
    Stop,
}

/// Dry run: records every motion command and sends none. Control calls (reads, Stop,
/// emergency stop, clearing faults: none of them motion) go to `inner` when one is given,
/// so a dry run against a real arm still sees real measurements; without one reads fail
/// and Stop has nothing to stop.
pub struct DryRunArm<A> {
    inner: Option<A>,
    plan: Vec<PlannedMotion>,
}

impl<A> DryRunArm<A> {
    pub fn new(inner: Option<A>) -> Self {
        Self { inner, plan: Vec::new() }
    }
    pub fn plan(&self) -> &[PlannedMotion] {
        &self.plan
    }
    /// The plan recorded so far, leaving it empty for the next command.
    pub fn take_plan(&mut self) -> Vec<PlannedMotion> {
        std::mem::take(&mut self.plan)
    }
    pub fn into_inner(self) -> Option<A> {
        self.inner
    }
    fn read<T>(&self, f: impl FnOnce(&A) -> Result<T, ArmError>) -> Result<T, ArmError> {
        match self.inner.as_ref() {
            Some(a) => f(a),
            None => Err(ArmError::InvalidInput("dry run without an arm connection has no measurements".into())),
        }
    }
}

impl<A> ArmMotion for DryRunArm<A> {
    fn move_to_pose(
        &mut self,
        target: &Pose<Base, Tool>,
        speed: &CartesianSpeed,
        _timeout: Duration,
    ) -> Result<(), ArmError> {
        log::info!("dry run: would move to {target}");
        self.plan.push(PlannedMotion::MoveTo { target: *target, speed: *speed });
        Ok(())
    }
    fn home(&mut self, action_name: &str, _timeout: Duration) -> Result<(), ArmError> {
        log::info!("dry run: would run action {action_name:?}");
        self.plan.push(PlannedMotion::Home { action_name: action_name.to_owned() });
        Ok(())
    }
    fn set_gripper(&mut self, position: f64, _timeout: Duration) -> Result<f64, ArmError> {
        log::info!("dry run: would set the gripper to {position:.3}");
        self.plan.push(PlannedMotion::Gripper { position });
        Ok(position)
    }
    fn stop(&mut self) -> Result<(), ArmError> {
        // Stop is not motion; recording it keeps the plan honest about faults.
        self.plan.push(PlannedMotion::Stop);
        Ok(())
    }
    fn is_dry_run(&self) -> bool {
        true
    }
    fn take_plan(&mut self) -> Option<Vec<PlannedMotion>> {
        Some(DryRunArm::take_plan(self))
    }
}

impl<A: ArmControl> ArmControl for DryRunArm<A> {
    fn stop_now(&self, reply_within: Duration) -> Result<(), ArmError> {
        match &self.inner {
            Some(a) => a.stop_now(reply_within),
            None => Ok(()),
        }
    }
    fn emergency_stop(&self) -> Result<(), ArmError> {
        self.read(|a| a.emergency_stop())
    }
    fn clear_faults(&self) -> Result<(), ArmError> {
        self.read(|a| a.clear_faults())
    }
    fn measured_pose(&self) -> Result<Pose<Base, Tool>, ArmError> {
        self.read(|a| a.measured_pose())
    }
    fn measured_gripper(&self) -> Result<Option<f64>, ArmError> {
        self.read(|a| a.measured_gripper())
    }
    fn arm_state(&self) -> Result<ArmState, ArmError> {
        self.read(|a| a.arm_state())
    }
}

impl<A: ArmMotion + ?Sized> ArmMotion for &mut A {
    fn move_to_pose(
        &mut self,
        target: &Pose<Base, Tool>,
        speed: &CartesianSpeed,
        timeout: Duration,
    ) -> Result<(), ArmError> {
        (**self).move_to_pose(target, speed, timeout)
    }
    fn home(&mut self, action_name: &str, timeout: Duration) -> Result<(), ArmError> {
        (**self).home(action_name, timeout)
    }
    fn set_gripper(&mut self, position: f64, timeout: Duration) -> Result<f64, ArmError> {
        (**self).set_gripper(position, timeout)
    }
    fn stop(&mut self) -> Result<(), ArmError> {
        (**self).stop()
    }
    fn begin_sequence(&mut self) {
        (**self).begin_sequence()
    }
    fn end_sequence(&mut self) {
        (**self).end_sequence()
    }
    fn motion_frames_sent(&self) -> Option<u64> {
        (**self).motion_frames_sent()
    }
    fn interrupt(&self) -> Option<Interrupt> {
        (**self).interrupt()
    }
    fn is_dry_run(&self) -> bool {
        (**self).is_dry_run()
    }
    fn take_plan(&mut self) -> Option<Vec<PlannedMotion>> {
        (**self).take_plan()
    }
}

impl<A: ArmControl + ?Sized> ArmControl for &mut A {
    fn stop_now(&self, reply_within: Duration) -> Result<(), ArmError> {
        (**self).stop_now(reply_within)
    }
    fn emergency_stop(&self) -> Result<(), ArmError> {
        (**self).emergency_stop()
    }
    fn clear_faults(&self) -> Result<(), ArmError> {
        (**self).clear_faults()
    }
    fn measured_pose(&self) -> Result<Pose<Base, Tool>, ArmError> {
        (**self).measured_pose()
    }
    fn measured_gripper(&self) -> Result<Option<f64>, ArmError> {
        (**self).measured_gripper()
    }
    fn arm_state(&self) -> Result<ArmState, ArmError> {
        (**self).arm_state()
    }
}

/// Connects to the arm and opens a session (`settings` must have passed `validate`): the one
/// place the daemon, `graspd arm`, `graspd doctor` and calibration open a link.
pub fn connect(settings: &ArmSettings, credentials: &ArmCredentials) -> Result<KortexClient, ArmError> {
    Ok(KortexClient::connect(settings.kortex_config(credentials))?)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn dry_run_records_motion_and_fails_reads_without_an_arm() {
        let mut dry: DryRunArm<KortexClient> = DryRunArm::new(None);
        assert!(dry.is_dry_run() && dry.interrupt().is_none());
        let speed = CartesianSpeed { linear_mps: 0.1, angular_radps: 0.5 };
        let pose = Pose::<Base, Tool>::top_down(0.4, 0.0, 0.3, 0.0);
        dry.move_to_pose(&pose, &speed, Duration::from_secs(1)).unwrap();
        dry.set_gripper(0.2, Duration::from_secs(1)).unwrap();
        dry.home("Home", Duration::from_secs(1)).unwrap();
        assert_eq!(
            dry.plan(),
            &[
                PlannedMotion::MoveTo { target: pose, speed },
                PlannedMotion::Gripper { position: 0.2 },
                PlannedMotion::Home { action_name: "Home".into() }
            ]
        );
        assert!(dry.measured_pose().is_err());
        // Stop without an arm has nothing to stop; it is not an error.
        assert!(dry.stop_now(Duration::from_millis(10)).is_ok());
        assert_eq!(ArmMotion::take_plan(&mut dry).map(|p| p.len()), Some(3));
        assert!(dry.plan().is_empty());
    }

    /// The stop path holds the control half as a shared trait object.
    #[test]
    fn control_is_a_shared_trait_object() {
        fn shared(_: std::sync::Arc<dyn ArmControl>) {}
        shared(std::sync::Arc::new(DryRunArm::<KortexClient>::new(None)));
    }
}
