//! [`ArmMotion`] and [`ArmControl`] for the real Kortex client: the official move-and-wait pattern
//! (kortex-wire.md §6.2): subscribe to ActionTopic, start the action, wait
//! for ACTION_END / ACTION_ABORT, unsubscribe whatever happened.

use std::thread;
use std::time::{Duration, Instant};

use super::client::{sub_error_name, ActionSubscription, KortexClient, KortexError};
use super::proto::base;
use crate::arm::{ArmControl, ArmError, ArmMotion, ArmState, CartesianSpeed, Interrupt};
use crate::geometry::{Base, Pose, Tool};

const GRIPPER_POLL: Duration = Duration::from_millis(20);
/// Close enough to the commanded gripper position (0..1 scale).
const GRIPPER_TOLERANCE: f64 = 0.01;
/// Fingers that moved less than this over `GRIPPER_STABLE_POLLS` polls have
/// stopped (typically on an object when closing).
const GRIPPER_STILL: f64 = 0.002;
const GRIPPER_STABLE_POLLS: usize = 5;

fn wait_for_action_end(sub: &ActionSubscription, what: &str, timeout: Duration) -> Result<(), ArmError> {
    let deadline = Instant::now() + timeout;
    loop {
        let left = deadline.saturating_duration_since(Instant::now());
        if left.is_zero() {
            return Err(ArmError::MotionTimeout { what: what.to_owned(), timeout_s: timeout.as_secs_f64() });
        }
        match sub.recv_timeout(left) {
            Ok(n) => match base::ActionEvent::try_from(n.action_event) {
                Ok(base::ActionEvent::ActionEnd) => return Ok(()),
                Ok(base::ActionEvent::ActionAbort) => {
                    let sub_code = n.abort_details as u32;
                    return Err(ArmError::Aborted {
                        what: what.to_owned(),
                        sub_code,
                        reason: sub_error_name(sub_code),
                    });
                }
                // START, FEEDBACK, PREPROCESS_* …: not the end of the action.
                other => log::debug!("{what}: action event {other:?}"),
            },
            Err(KortexError::Interrupted { .. }) => return Err(ArmError::Interrupted { what: what.to_owned() }),
            Err(KortexError::Timeout { .. }) => {
                return Err(ArmError::MotionTimeout { what: what.to_owned(), timeout_s: timeout.as_secs_f64() })
            }
            Err(e) => return Err(e.into()),
        }
    }
}

impl KortexClient {
    fn run_action(
        &self,
        what: &str,
        timeout: Duration,
        start: impl FnOnce(&Self) -> Result<(), KortexError>,
    ) -> Result<(), ArmError> {
        // Subscribe before starting, so the END cannot be missed.
        let sub = self.subscribe_action_topic()?;
        let result = start(self).map_err(ArmError::from).and_then(|()| wait_for_action_end(&sub, what, timeout));
        if self.interrupt_handle().is_raised() {
            // Stopped: do not wait on the link for an Unsubscribe reply; the
            // handle ends with the session, and its notifications are ignored.
            log::debug!("{what}: interrupted; Unsubscribe skipped");
        } else if let Err(e) = self.unsubscribe(&sub) {
            log::warn!("{what}: Unsubscribe failed: {e}");
        }
        result
    }
}

impl ArmMotion for KortexClient {
    fn move_to_pose(
        &mut self,
        target: &Pose<Base, Tool>,
        speed: &CartesianSpeed,
        timeout: Duration,
    ) -> Result<(), ArmError> {
        if !target.is_finite() {
            return Err(ArmError::InvalidInput(format!("target pose {target:?} is not finite")));
        }
        let pose = super::pose::to_wire(target);
        let speed = base::CartesianSpeed {
            translation: speed.linear_mps as f32,
            orientation: speed.angular_radps.to_degrees() as f32,
        };
        let what = format!("move to {target}");
        self.run_action(&what, timeout, |c| c.reach_pose(&pose, Some(speed)))
    }

    fn home(&mut self, action_name: &str, timeout: Duration) -> Result<(), ArmError> {
        let handle = self.find_joint_action(action_name)?;
        let what = format!("action {action_name:?}");
        self.run_action(&what, timeout, |c| c.execute_action_from_reference(&handle))
    }

    fn set_gripper(&mut self, position: f64, timeout: Duration) -> Result<f64, ArmError> {
        self.send_gripper_position(position)?;
        // Gripper actions may never send ACTION_END (§6.2), so poll the fingers.
        let start = Instant::now();
        let mut history: Vec<f64> = Vec::new();
        loop {
            let Some(v) = self.get_measured_gripper_position()? else {
                return Err(ArmError::NoGripper);
            };
            let v = f64::from(v);
            if (v - position).abs() <= GRIPPER_TOLERANCE {
                return Ok(v);
            }
            history.push(v);
            if history.len() > GRIPPER_STABLE_POLLS {
                let window = &history[history.len() - GRIPPER_STABLE_POLLS - 1..];
                let (lo, hi) = window.iter().fold((f64::MAX, f64::MIN), |(lo, hi), &x| (lo.min(x), hi.max(x)));
                if hi - lo < GRIPPER_STILL {
                    return Ok(v);
                }
            }
            if self.interrupt_handle().is_raised() {
                return Err(ArmError::Interrupted { what: format!("gripper to {position:.3} (at {v:.3})") });
            }
            if start.elapsed() >= timeout {
                return Err(ArmError::MotionTimeout {
                    what: format!("gripper to {position:.3} (at {v:.3})"),
                    timeout_s: timeout.as_secs_f64(),
                });
            }
            thread::sleep(GRIPPER_POLL);
        }
    }

    fn stop(&mut self) -> Result<(), ArmError> {
        Ok(KortexClient::stop(self)?)
    }

    fn begin_sequence(&mut self) {
        KortexClient::begin_sequence(self)
    }

    fn end_sequence(&mut self) {
        KortexClient::end_sequence(self)
    }

    fn motion_frames_sent(&self) -> Option<u64> {
        Some(KortexClient::motion_frames_sent(self))
    }

    fn interrupt(&self) -> Option<Interrupt> {
        Some(self.interrupt_handle())
    }
}

/// Every call here takes `&self` on a client that may be shared between threads. Stop is
/// never refused by the client's interrupt, and is re-sent once on a new session if the
/// connection turns out to be dead (it is retry-safe, a motion is not).
impl ArmControl for KortexClient {
    fn stop_now(&self, reply_within: Duration) -> Result<(), ArmError> {
        Ok(self.stop_within(reply_within)?)
    }

    fn emergency_stop(&self) -> Result<(), ArmError> {
        Ok(self.apply_emergency_stop()?)
    }

    fn clear_faults(&self) -> Result<(), ArmError> {
        Ok(KortexClient::clear_faults(self)?)
    }

    fn measured_pose(&self) -> Result<Pose<Base, Tool>, ArmError> {
        let p = self.get_measured_cartesian_pose()?;
        super::pose::from_wire(&p).map_err(|source| ArmError::MeasuredPose { wire: format!("{p:?}"), source })
    }

    fn measured_gripper(&self) -> Result<Option<f64>, ArmError> {
        Ok(self.get_measured_gripper_position()?.map(f64::from))
    }

    fn arm_state(&self) -> Result<ArmState, ArmError> {
        Ok(ArmState::from_kortex(self.get_arm_state()?.active_state))
    }
}
