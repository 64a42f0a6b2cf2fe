//! The grasp sequence: open → pre-grasp → descend → close → lift → place or Home.
//!
//! The whole plan is built and checked against the safety envelope before
//! the first command is sent, so a refused grasp sends nothing. During
//! execution, any failure (abort, timeout, lost connection, server error)
//! sends Stop and leaves the arm stopped. A close that measures a miss (nothing
//! between the fingers, or an opening off the predicted width: something else)
//! releases in place and retreats instead of lifting: the arm never carries what it
//! was not aimed at. With `lift_check_m` set, the lift stops there for a second look
//! ([`HeldCheck`]); a look that finds the named object elsewhere puts the object back.

use nalgebra::Vector3;
use serde::Serialize;

use super::safety::SafetyEnvelope;
use super::settings::ArmSettings;
use super::{ArmError, ArmMotion};
use crate::geometry::{Base, Pose, Tool};

/// A grasp in the arm's base frame, as the geometry stage computed it.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct GraspTarget {
    /// The commanded tool pose at the grasp: top-down, the wrist yaw already chosen
    /// (opening direction + `geometry.finger_axis_deg`, the half-turn nearer the current
    /// wrist), the TCP offset included. The sequence moves to it unchanged.
    pub tool_pose: Pose<Base, Tool>,
    /// Object width across the fingers, metres.
    pub opening_m: f64,
}

/// The lift check's question to perception: is what the fingers hold the object that was
/// named? The pipeline answers it with a second frame and model query (eye-to-hand).
pub trait HeldCheck {
    /// `Ok(())`: carry on lifting; `Err(why)`: put the object back where it was taken.
    fn check_held(&mut self) -> Result<(), String>;
}

#[derive(Debug, Clone, PartialEq)]
pub enum StepKind {
    /// Gripper position, 0 = open … 1 = closed.
    Gripper {
        position: f64,
    },
    /// Close the gripper fully and check the measured opening against the predicted width
    /// ([`grasp_missed`]; not in a dry run, which measures nothing). On a miss, `on_miss` runs
    /// (release, retreat, Home) in place of the rest of the plan.
    Close {
        expected_opening_m: f64,
        on_miss: Vec<Step>,
    },
    MoveTo(Pose<Base, Tool>),
    /// The lift check ([`HeldCheck`]; not in a dry run, which has no second frame). On a
    /// rejection, `on_reject` (down to the grasp, release, retreat, Home) runs in place of
    /// the rest of the plan.
    CheckHeld {
        on_reject: Vec<Step>,
    },
    /// Run the stored joint action of this name.
    Home(String),
}

#[derive(Debug, Clone, PartialEq)]
pub struct Step {
    pub label: &'static str,
    pub kind: StepKind,
}

/// What a completed grasp did.
#[derive(Debug, Clone, Default, PartialEq, Serialize)]
pub struct GraspReport {
    pub steps_done: usize,
    /// Gripper position measured after closing (0..1); ≈1 means it closed on nothing.
    pub closed_position: Option<f64>,
    /// Why the close was a miss ([`grasp_missed`]); the arm then released and retreated.
    pub missed: Option<String>,
    /// Why the lift check put the object back ([`HeldCheck`]).
    pub put_back: Option<String>,
}

/// Builds the grasp plan and checks every target; nothing is sent.
pub fn plan_grasp(grasp: &GraspTarget, settings: &ArmSettings) -> Result<Vec<Step>, ArmError> {
    let env = SafetyEnvelope::from_settings(settings);
    if !grasp.tool_pose.is_finite() {
        return Err(ArmError::InvalidInput(format!("grasp tool pose {:?} is not finite", grasp.tool_pose)));
    }
    env.check_opening(grasp.opening_m)?;
    // Open wider than the object by the margin, as far as the stroke allows.
    let open_width = (grasp.opening_m + settings.gripper_margin_m).min(env.max_opening);
    let open_position = env.opening_to_position(open_width)?;
    let at = grasp.tool_pose;
    let raised = |p: &Pose<Base, Tool>, dz: f64| p.with_translation(p.translation() + Vector3::new(0.0, 0.0, dz));
    let pre = raised(&at, settings.approach_clearance_m);
    let lift = raised(&at, settings.lift_height_m);

    let home = settings
        .home_after_grasp
        .then(|| Step { label: "home", kind: StepKind::Home(settings.home_action_name.clone()) });
    // A miss lets go where it closed and backs off straight up, then Home (the observe pose a
    // retry's frame comes from): nothing it should not hold is carried.
    let on_miss: Vec<Step> = [
        Step { label: "release (missed)", kind: StepKind::Gripper { position: open_position } },
        Step { label: "retreat (missed)", kind: StepKind::MoveTo(pre) },
    ]
    .into_iter()
    .chain(home.clone())
    .collect();
    let mut steps = vec![
        Step { label: "open gripper", kind: StepKind::Gripper { position: open_position } },
        Step { label: "pre-grasp", kind: StepKind::MoveTo(pre) },
        Step { label: "descend", kind: StepKind::MoveTo(at) },
        Step { label: "close gripper", kind: StepKind::Close { expected_opening_m: grasp.opening_m, on_miss } },
    ];
    if settings.lift_check_m > 0.0 {
        // Lowered back onto the spot it came from, the object is let go as a miss lets go.
        let on_reject = [
            Step { label: "put back (lift check)", kind: StepKind::MoveTo(at) },
            Step { label: "release (lift check)", kind: StepKind::Gripper { position: open_position } },
            Step { label: "retreat (lift check)", kind: StepKind::MoveTo(pre) },
        ]
        .into_iter()
        .chain(home.clone())
        .collect();
        steps.extend([
            Step { label: "lift to look", kind: StepKind::MoveTo(raised(&at, settings.lift_check_m)) },
            Step { label: "look again", kind: StepKind::CheckHeld { on_reject } },
        ]);
    }
    steps.push(Step { label: "lift", kind: StepKind::MoveTo(lift) });
    if let Some(place) = &settings.place {
        let p = place.to_pose();
        let above = raised(&p, settings.approach_clearance_m);
        steps.extend([
            Step { label: "above place", kind: StepKind::MoveTo(above) },
            Step { label: "place", kind: StepKind::MoveTo(p) },
            Step { label: "release", kind: StepKind::Gripper { position: open_position } },
            Step { label: "retreat", kind: StepKind::MoveTo(above) },
        ]);
    } else if let Some(home) = home {
        steps.push(home);
    }
    let recovery = steps.iter().flat_map(|s| match &s.kind {
        StepKind::Close { on_miss, .. } => on_miss.as_slice(),
        StepKind::CheckHeld { on_reject } => on_reject.as_slice(),
        _ => &[],
    });
    for s in steps.iter().chain(recovery) {
        if let StepKind::MoveTo(p) = &s.kind {
            env.check_grasp_pose(p)?;
        }
    }
    Ok(steps)
}

/// After closing: `Some(why)` when the fingers closed on nothing, or stopped outside
/// `expected_opening ± missed_grasp_tolerance_m` (on something else, or not across the
/// object). `closed_position` is the measured gripper position (0 open … 1 closed).
pub fn grasp_missed(closed_position: f64, expected_opening: f64, settings: &ArmSettings) -> Option<String> {
    let lo = settings.gripper_min_opening_m;
    let opening = opening_of(closed_position, settings);
    let tol = settings.missed_grasp_tolerance_m;
    if closed_position >= 0.995 || opening <= lo + 1e-3 {
        Some(format!("the gripper closed fully ({:.1} mm): nothing between the fingers", opening * 1e3))
    } else if (opening - expected_opening).abs() > tol {
        Some(format!(
            "the gripper stopped at {:.1} mm, expected {:.1} ± {:.1} mm: not the object that was aimed at",
            opening * 1e3,
            expected_opening * 1e3,
            tol * 1e3
        ))
    } else {
        None
    }
}

/// The measured opening of a gripper position, metres.
pub fn opening_of(position: f64, settings: &ArmSettings) -> f64 {
    let (lo, hi) = (settings.gripper_min_opening_m, settings.gripper_max_opening_m);
    hi - position.clamp(0.0, 1.0) * (hi - lo)
}

/// Sends Stop after a failure and says how that went.
pub(crate) fn stop_after_failure<A: ArmMotion + ?Sized>(arm: &mut A) -> String {
    match arm.stop() {
        Ok(()) => "sent".into(),
        Err(e) => {
            log::error!("Stop after a failed step could not be sent: {e}");
            format!("failed: {e}")
        }
    }
}

/// Runs a checked plan step by step. Each target is re-checked right before it is sent.
pub fn execute_plan<A: ArmMotion + ?Sized>(
    arm: &mut A,
    steps: &[Step],
    settings: &ArmSettings,
) -> Result<GraspReport, ArmError> {
    let mut report = GraspReport::default();
    execute_plan_into(arm, steps, settings, &mut report).map(|()| report)
}

/// [`execute_plan`] that fills `report` as it goes, so the steps that ran are
/// known on failure too.
pub fn execute_plan_into<A: ArmMotion + ?Sized>(
    arm: &mut A,
    steps: &[Step],
    settings: &ArmSettings,
    report: &mut GraspReport,
) -> Result<(), ArmError> {
    execute_plan_checked(arm, steps, settings, report, None)
}

/// [`execute_plan_into`] with the lift check's second look. A plan with a lift check and
/// no `check` puts the object back: what cannot be checked is not carried.
pub fn execute_plan_checked<A: ArmMotion + ?Sized>(
    arm: &mut A,
    steps: &[Step],
    settings: &ArmSettings,
    report: &mut GraspReport,
    check: Option<&mut dyn HeldCheck>,
) -> Result<(), ArmError> {
    let env = SafetyEnvelope::from_settings(settings);
    arm.begin_sequence();
    let result = run_steps(arm, steps, settings, &env, report, check);
    arm.end_sequence();
    result
}

fn run_steps<A: ArmMotion + ?Sized>(
    arm: &mut A,
    steps: &[Step],
    settings: &ArmSettings,
    env: &SafetyEnvelope,
    report: &mut GraspReport,
    mut check: Option<&mut dyn HeldCheck>,
) -> Result<(), ArmError> {
    let speed = settings.speed();
    // Step numbers run on through a miss's recovery steps, so a failure names the one that ran.
    let mut n = 0;
    let mut run = |arm: &mut A, step: &Step, report: &mut GraspReport| -> Result<(), ArmError> {
        n += 1;
        log::info!("grasp step {n}: {}", step.label);
        let result = match &step.kind {
            StepKind::MoveTo(p) => env
                .check_grasp_pose(p)
                .map_err(ArmError::from)
                .and_then(|()| arm.move_to_pose(p, &speed, settings.move_timeout())),
            StepKind::Gripper { position } => arm.set_gripper(*position, settings.gripper_timeout()).map(|_| ()),
            StepKind::Close { expected_opening_m, .. } => arm.set_gripper(1.0, settings.gripper_timeout()).map(|p| {
                report.closed_position = Some(p);
                if !arm.is_dry_run() {
                    report.missed = grasp_missed(p, *expected_opening_m, settings);
                }
            }),
            StepKind::Home(name) => arm.home(name, settings.move_timeout()),
            // Decided below, where the check is at hand; a dry run has no second frame.
            StepKind::CheckHeld { .. } => Ok(()),
        };
        if let Err(e) = result {
            let stop_outcome = stop_after_failure(arm);
            return Err(ArmError::StepFailed {
                step: n,
                description: step.label.to_owned(),
                source: Box::new(e),
                stop_outcome,
            });
        }
        report.steps_done = n;
        Ok(())
    };
    for step in steps {
        run(arm, step, report)?;
        if let (StepKind::Close { on_miss, .. }, Some(why)) = (&step.kind, &report.missed) {
            log::warn!("grasp missed: {why}; releasing in place and retreating");
            for s in on_miss {
                run(arm, s, report)?;
            }
            break;
        }
        if let (StepKind::CheckHeld { on_reject }, false) = (&step.kind, arm.is_dry_run()) {
            report.put_back = match check.as_deref_mut() {
                Some(c) => c.check_held().err(),
                None => Some("the lift check is configured but this grasp has no camera to look with".into()),
            };
            if let Some(why) = &report.put_back {
                log::warn!("lift check: {why}; putting the object back");
                for s in on_reject {
                    run(arm, s, report)?;
                }
                break;
            }
        }
    }
    Ok(())
}

/// Plans, checks and runs a grasp.
pub fn run_grasp<A: ArmMotion + ?Sized>(
    arm: &mut A,
    grasp: &GraspTarget,
    settings: &ArmSettings,
) -> Result<GraspReport, ArmError> {
    let plan = plan_grasp(grasp, settings)?;
    execute_plan(arm, &plan, settings)
}

/// One checked move (for `graspd arm move`): envelope first, Stop on failure.
pub fn move_checked<A: ArmMotion + ?Sized>(
    arm: &mut A,
    target: &Pose<Base, Tool>,
    settings: &ArmSettings,
) -> Result<(), ArmError> {
    SafetyEnvelope::from_settings(settings).check_pose(target)?;
    arm.move_to_pose(target, &settings.speed(), settings.move_timeout()).map_err(|e| {
        let stop_outcome = stop_after_failure(arm);
        ArmError::CommandFailed { command: "move".into(), cause: Box::new(e), stop_outcome }
    })
}

/// Runs the Home action, Stop on failure.
pub fn home_checked<A: ArmMotion + ?Sized>(arm: &mut A, settings: &ArmSettings) -> Result<(), ArmError> {
    arm.home(&settings.home_action_name, settings.move_timeout()).map_err(|e| {
        let stop_outcome = stop_after_failure(arm);
        ArmError::CommandFailed { command: "home".into(), cause: Box::new(e), stop_outcome }
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::arm::settings::PlacePose;
    use crate::geometry::KortexPose;
    use std::f64::consts::PI;

    fn at(x: f64, y: f64, z: f64) -> GraspTarget {
        GraspTarget { tool_pose: Pose::top_down(x, y, z, 2.0 - PI), opening_m: 0.04 }
    }

    fn grasp() -> GraspTarget {
        at(0.5, 0.1, 0.03)
    }

    #[test]
    fn a_gripper_closed_fully_or_off_the_expected_width_is_a_miss() {
        let s = ArmSettings::default();
        // 40 mm object: 0.085 m stroke, position (85 − 40) / 85.
        let on = (0.085 - 0.04) / 0.085;
        assert_eq!(grasp_missed(on, 0.04, &s), None);
        assert_eq!(grasp_missed(on, 0.05, &s), None, "within 15 mm");
        assert!(grasp_missed(1.0, 0.04, &s).unwrap().contains("closed fully"));
        assert!(grasp_missed(on, 0.07, &s).unwrap().contains("expected 70.0"));
        assert!((opening_of(on, &s) - 0.04).abs() < 1e-12);
    }

    #[test]
    fn plan_is_open_pregrasp_descend_close_lift_home() {
        let s = ArmSettings::default();
        let plan = plan_grasp(&grasp(), &s).unwrap();
        let labels: Vec<_> = plan.iter().map(|s| s.label).collect();
        assert_eq!(labels, ["open gripper", "pre-grasp", "descend", "close gripper", "lift", "home"]);
        // Opening 0.04 + margin 0.01 = 0.05 of 0.085 → position (0.085-0.05)/0.085.
        match plan[0].kind {
            StepKind::Gripper { position } => assert!((position - 0.035 / 0.085).abs() < 1e-12),
            ref k => panic!("{k:?}"),
        }
        let StepKind::MoveTo(pre) = plan[1].kind else { panic!() };
        let StepKind::MoveTo(at) = plan[2].kind else { panic!() };
        let StepKind::MoveTo(lift) = plan[4].kind else { panic!() };
        let (pre, at, lift) = (pre.translation(), KortexPose::from_pose(&at), lift.translation());
        assert!((pre.z - 0.13).abs() < 1e-12 && (at.z - 0.03).abs() < 1e-12 && (lift.z - 0.18).abs() < 1e-12);
        assert_eq!((pre.x, pre.y), (at.x, at.y), "descent is straight down");
        assert!(at.theta_x == 180.0 && at.theta_y == 0.0, "{at:?}");
        assert!((at.theta_z - (2.0 - PI).to_degrees()).abs() < 1e-9, "geometry's yaw, unchanged: {at:?}");
        // Every move keeps geometry's orientation.
        let StepKind::MoveTo(descend) = plan[2].kind else { panic!() };
        assert_eq!(descend, grasp().tool_pose);
    }

    /// An arm that records what it is sent and whose fingers stop at `closes_at` (0 open … 1 closed).
    struct Recorder {
        closes_at: f64,
        dry: bool,
        calls: Vec<String>,
    }

    impl ArmMotion for Recorder {
        fn move_to_pose(
            &mut self,
            t: &Pose<Base, Tool>,
            _: &super::super::CartesianSpeed,
            _: std::time::Duration,
        ) -> Result<(), ArmError> {
            self.calls.push(format!("move z={:.2}", t.translation().z));
            Ok(())
        }
        fn home(&mut self, name: &str, _: std::time::Duration) -> Result<(), ArmError> {
            self.calls.push(format!("home {name}"));
            Ok(())
        }
        fn set_gripper(&mut self, position: f64, _: std::time::Duration) -> Result<f64, ArmError> {
            self.calls.push(format!("gripper {position:.3}"));
            Ok(if position >= 1.0 { self.closes_at } else { position })
        }
        fn stop(&mut self) -> Result<(), ArmError> {
            self.calls.push("stop".into());
            Ok(())
        }
        fn is_dry_run(&self) -> bool {
            self.dry
        }
    }

    #[test]
    fn a_missed_close_releases_in_place_and_never_lifts() {
        let s = ArmSettings::default();
        let plan = plan_grasp(&grasp(), &s).unwrap();
        let open = format!("gripper {:.3}", 0.035 / 0.085);
        let on_40mm = (0.085 - 0.04) / 0.085;
        let before_close = vec![open.clone(), "move z=0.13".into(), "move z=0.03".into(), "gripper 1.000".into()];
        // Closed on nothing, or on something 30 mm wider than aimed at: let go, back off, Home.
        for closes_at in [1.0, (0.085 - 0.07) / 0.085] {
            let mut arm = Recorder { closes_at, dry: false, calls: Vec::new() };
            let report = execute_plan(&mut arm, &plan, &s).unwrap();
            assert!(report.missed.is_some(), "{closes_at}");
            let mut want = before_close.clone();
            want.extend([open.clone(), "move z=0.13".into(), "home Home".into()]);
            assert_eq!(arm.calls, want, "{closes_at}: released at the grasp, no lift (z=0.18)");
            assert_eq!(report.steps_done, 7);
        }
        // On the object: the lift follows.
        let mut arm = Recorder { closes_at: on_40mm, dry: false, calls: Vec::new() };
        let report = execute_plan(&mut arm, &plan, &s).unwrap();
        assert_eq!(report.missed, None);
        let mut want = before_close.clone();
        want.extend(["move z=0.18".into(), "home Home".into()]);
        assert_eq!(arm.calls, want);
        // A dry run measures nothing, so it never reads a miss.
        let mut arm = Recorder { closes_at: 1.0, dry: true, calls: Vec::new() };
        assert_eq!(execute_plan(&mut arm, &plan, &s).unwrap().missed, None);
        assert!(arm.calls.contains(&"move z=0.18".to_string()));
    }

    /// The lift check's answer, scripted; counts the looks.
    struct Looks {
        answer: Result<(), String>,
        asked: usize,
    }

    impl HeldCheck for Looks {
        fn check_held(&mut self) -> Result<(), String> {
            self.asked += 1;
            self.answer.clone()
        }
    }

    #[test]
    fn a_lift_check_that_sees_the_object_elsewhere_puts_it_back_before_the_lift() {
        let s = ArmSettings { lift_check_m: 0.05, ..ArmSettings::default() };
        let plan = plan_grasp(&grasp(), &s).unwrap();
        let labels: Vec<_> = plan.iter().map(|s| s.label).collect();
        assert_eq!(
            labels,
            ["open gripper", "pre-grasp", "descend", "close gripper", "lift to look", "look again", "lift", "home"]
        );
        let open = format!("gripper {:.3}", 0.035 / 0.085);
        let on_40mm = (0.085 - 0.04) / 0.085;
        let to_look = vec![
            open.clone(),
            "move z=0.13".into(),
            "move z=0.03".into(),
            "gripper 1.000".into(),
            "move z=0.08".into(),
        ];
        let run = |answer: Option<Result<(), String>>, dry: bool| {
            let mut arm = Recorder { closes_at: on_40mm, dry, calls: Vec::new() };
            let mut looks = answer.map(|answer| Looks { answer, asked: 0 });
            let mut report = GraspReport::default();
            let check = looks.as_mut().map(|l| l as &mut dyn HeldCheck);
            execute_plan_checked(&mut arm, &plan, &s, &mut report, check).unwrap();
            (arm.calls, report, looks.map_or(0, |l| l.asked))
        };
        // Seen where it should be: the lift goes on.
        let (calls, report, asked) = run(Some(Ok(())), false);
        let mut want = to_look.clone();
        want.extend(["move z=0.18".into(), "home Home".into()]);
        assert_eq!((calls, report.put_back, asked), (want, None, 1));
        // Seen elsewhere: down onto the spot it came from, let go, back off, Home; no lift.
        let (calls, report, _) = run(Some(Err("seen elsewhere".into())), false);
        let mut want = to_look.clone();
        want.extend(["move z=0.03".into(), open.clone(), "move z=0.13".into(), "home Home".into()]);
        assert_eq!(calls, want);
        assert_eq!(report.put_back.as_deref(), Some("seen elsewhere"));
        // No camera to look with: what cannot be checked is not carried.
        let (calls, report, _) = run(None, false);
        assert!(report.put_back.unwrap().contains("no camera"));
        assert!(!calls.contains(&"move z=0.18".to_string()), "{calls:?}");
        // A dry run has no second frame: it plans the whole lift and asks nothing.
        let (calls, report, asked) = run(Some(Err("never asked".into())), true);
        assert_eq!((report.put_back, asked), (None, 0));
        assert!(calls.contains(&"move z=0.18".to_string()));
        // The check's height is validated against the lift.
        let bad = ArmSettings { lift_check_m: 0.15, ..ArmSettings::default() };
        assert!(
            bad.validate().iter().any(|(k, m)| k == "lift_check_m" && m.contains("below lift_height_m")),
            "{:?}",
            bad.validate()
        );
        let bad = ArmSettings { lift_check_min_iou: 0.0, ..ArmSettings::default() };
        assert!(bad.validate().iter().any(|(k, _)| k == "lift_check_min_iou"));
    }

    #[test]
    fn plan_with_place_releases_and_retreats() {
        let s = ArmSettings {
            place: Some(PlacePose { x: 0.4, y: -0.3, z: 0.05, yaw_deg: 90.0 }),
            ..ArmSettings::default()
        };
        let labels: Vec<_> = plan_grasp(&grasp(), &s).unwrap().iter().map(|s| s.label).collect();
        assert_eq!(
            labels,
            [
                "open gripper",
                "pre-grasp",
                "descend",
                "close gripper",
                "lift",
                "above place",
                "place",
                "release",
                "retreat"
            ]
        );
    }

    #[test]
    fn plan_refuses_before_anything_is_sent() {
        let s = ArmSettings::default();
        let too_wide = GraspTarget { opening_m: 0.1, ..grasp() };
        assert!(matches!(plan_grasp(&too_wide, &s), Err(ArmError::Safety(_))));
        let outside = at(1.5, 0.0, 0.1);
        assert!(matches!(plan_grasp(&outside, &s), Err(ArmError::Safety(_))));
        // The pre-grasp is above z_max although the grasp point is fine.
        let high = at(0.5, 0.0, 0.65);
        assert!(matches!(plan_grasp(&high, &s), Err(ArmError::Safety(_))));
        let nan = GraspTarget { tool_pose: Pose::top_down(0.5, 0.1, 0.03, f64::NAN), ..grasp() };
        assert!(matches!(plan_grasp(&nan, &s), Err(ArmError::InvalidInput(_))));
        // A tool pose that does not point down is refused: the sequence descends along base z.
        let tilted = GraspTarget {
            tool_pose: KortexPose { x: 0.5, y: 0.1, z: 0.03, theta_x: 160.0, theta_y: 0.0, theta_z: 0.0 }
                .to_pose()
                .unwrap(),
            ..grasp()
        };
        assert!(matches!(
            plan_grasp(&tilted, &s),
            Err(ArmError::Safety(crate::arm::SafetyViolation::NotTopDown { .. }))
        ));
    }
}
