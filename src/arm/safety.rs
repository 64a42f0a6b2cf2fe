//! The safety envelope: every target is checked here before any frame for
//! it is sent. A refused target carries the reason.

use thiserror::Error;

use nalgebra::Vector3;

use super::settings::{ArmSettings, WorkspaceBox};
use crate::geometry::{Base, Pose, Tool};

/// A grasp step's tool z may be this far from straight down (−z base), degrees. The
/// sequence descends and lifts along base z, which is only the approach axis for a
/// top-down tool.
pub const TOP_DOWN_TOLERANCE_DEG: f64 = 1.0;

#[derive(Debug, Clone, PartialEq, Error)]
pub enum SafetyViolation {
    #[error("pose {0:?} has a non-finite coordinate")]
    NotFinite(Pose<Base, Tool>),
    #[error("grasp pose {pose} is not top-down: tool z is {tilt_deg:.2}° from straight down (at most {max_deg}°)")]
    NotTopDown { pose: Pose<Base, Tool>, tilt_deg: f64, max_deg: f64 },
    #[error("({x:.3}, {y:.3}, {z:.3}) m is outside the workspace box {bounds:?}")]
    OutsideWorkspace { x: f64, y: f64, z: f64, bounds: WorkspaceBox },
    #[error("z = {z:.3} m is below the table plane + minimum height ({floor:.3} m)")]
    BelowTable { z: f64, floor: f64 },
    #[error("({x:.3}, {y:.3}, {z:.3}) m is {distance:.3} m from the base, beyond the {reach:.3} m reach")]
    OutOfReach { x: f64, y: f64, z: f64, distance: f64, reach: f64 },
    #[error("gripper opening {opening:.4} m is outside the gripper's {min:.4}..{max:.4} m")]
    OpeningOutOfRange { opening: f64, min: f64, max: f64 },
}

/// The checks, built from `ArmSettings`.
#[derive(Debug, Clone, PartialEq)]
pub struct SafetyEnvelope {
    pub workspace: WorkspaceBox,
    /// table_z + min_height: the lowest allowed tool z.
    pub floor_z: f64,
    pub reach_radius: f64,
    pub min_opening: f64,
    pub max_opening: f64,
}

impl SafetyEnvelope {
    pub fn from_settings(s: &ArmSettings) -> Self {
        Self {
            workspace: s.workspace,
            floor_z: s.table_z_m + s.min_height_m,
            reach_radius: s.reach_radius_m,
            min_opening: s.gripper_min_opening_m,
            max_opening: s.gripper_max_opening_m,
        }
    }

    /// Accepts a tool target or says why not.
    pub fn check_pose(&self, p: &Pose<Base, Tool>) -> Result<(), SafetyViolation> {
        if !p.is_finite() {
            return Err(SafetyViolation::NotFinite(*p));
        }
        let t = p.translation();
        let (x, y, z) = (t.x, t.y, t.z);
        if z < self.floor_z {
            return Err(SafetyViolation::BelowTable { z, floor: self.floor_z });
        }
        if !self.workspace.contains([x, y, z]) {
            return Err(SafetyViolation::OutsideWorkspace { x, y, z, bounds: self.workspace });
        }
        let distance = (x * x + y * y + z * z).sqrt();
        if distance > self.reach_radius {
            return Err(SafetyViolation::OutOfReach { x, y, z, distance, reach: self.reach_radius });
        }
        Ok(())
    }

    /// [`Self::check_pose`], and the tool points straight down (within
    /// [`TOP_DOWN_TOLERANCE_DEG`]): every move of a grasp sequence.
    pub fn check_grasp_pose(&self, p: &Pose<Base, Tool>) -> Result<(), SafetyViolation> {
        self.check_pose(p)?;
        let down = p.transform_vector(&Vector3::z()).dot(&-Vector3::z()).clamp(-1.0, 1.0);
        let tilt_deg = down.acos().to_degrees();
        if tilt_deg > TOP_DOWN_TOLERANCE_DEG {
            return Err(SafetyViolation::NotTopDown { pose: *p, tilt_deg, max_deg: TOP_DOWN_TOLERANCE_DEG });
        }
        Ok(())
    }

    /// Accepts a gripper opening (metres) or says why not.
    pub fn check_opening(&self, opening: f64) -> Result<(), SafetyViolation> {
        if !(opening.is_finite() && opening >= self.min_opening && opening <= self.max_opening) {
            return Err(SafetyViolation::OpeningOutOfRange { opening, min: self.min_opening, max: self.max_opening });
        }
        Ok(())
    }

    /// Gripper opening (m) → Kortex position (0 = open … 1 = closed), after the range check.
    pub fn opening_to_position(&self, opening: f64) -> Result<f64, SafetyViolation> {
        self.check_opening(opening)?;
        Ok(((self.max_opening - opening) / (self.max_opening - self.min_opening)).clamp(0.0, 1.0))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn env() -> SafetyEnvelope {
        SafetyEnvelope::from_settings(&ArmSettings::default())
    }

    #[test]
    fn accepts_a_pose_inside_everything() {
        assert_eq!(env().check_pose(&Pose::<Base, Tool>::top_down(0.5, 0.0, 0.2, 0.3)), Ok(()));
    }

    #[test]
    fn refuses_each_violation_with_its_reason() {
        let e = env();
        assert!(matches!(
            e.check_pose(&Pose::<Base, Tool>::top_down(0.5, 0.0, 0.005, 0.0)),
            Err(SafetyViolation::BelowTable { .. })
        ));
        assert!(matches!(
            e.check_pose(&Pose::<Base, Tool>::top_down(0.1, 0.0, 0.2, 0.0)),
            Err(SafetyViolation::OutsideWorkspace { .. })
        ));
        assert!(matches!(
            e.check_pose(&Pose::<Base, Tool>::top_down(0.5, 0.0, f64::NAN, 0.0)),
            Err(SafetyViolation::NotFinite(_))
        ));
        // Inside the box corner but beyond the reach sphere.
        assert!(matches!(
            e.check_pose(&Pose::<Base, Tool>::top_down(0.8, 0.45, 0.6, 0.0)),
            Err(SafetyViolation::OutOfReach { .. })
        ));
        assert!(matches!(e.check_opening(0.09), Err(SafetyViolation::OpeningOutOfRange { .. })));
        assert!(matches!(e.check_opening(-0.001), Err(SafetyViolation::OpeningOutOfRange { .. })));
        let msg = e.check_pose(&Pose::<Base, Tool>::top_down(0.5, 0.0, 0.0, 0.0)).unwrap_err().to_string();
        assert!(msg.contains("below the table"), "{msg}");
    }

    #[test]
    fn grasp_poses_must_point_down() {
        let e = env();
        assert_eq!(e.check_grasp_pose(&Pose::<Base, Tool>::top_down(0.5, 0.0, 0.2, 2.5)), Ok(()));
        let tilted =
            crate::geometry::KortexPose { x: 0.5, y: 0.0, z: 0.2, theta_x: 170.0, theta_y: 0.0, theta_z: 30.0 }
                .to_pose()
                .unwrap();
        assert_eq!(e.check_pose(&tilted), Ok(()), "a tilted pose is fine for a plain move");
        let err = e.check_grasp_pose(&tilted).unwrap_err();
        assert!(matches!(err, SafetyViolation::NotTopDown { tilt_deg, .. } if (tilt_deg - 10.0).abs() < 1e-9), "{err}");
        assert!(err.to_string().contains("not top-down"), "{err}");
        // The position checks still come first.
        assert!(matches!(
            e.check_grasp_pose(&Pose::<Base, Tool>::top_down(0.5, 0.0, 0.0, 0.0)),
            Err(SafetyViolation::BelowTable { .. })
        ));
    }

    #[test]
    fn opening_maps_to_the_kortex_position_scale() {
        let e = env();
        assert_eq!(e.opening_to_position(0.085).unwrap(), 0.0);
        assert_eq!(e.opening_to_position(0.0).unwrap(), 1.0);
        assert!((e.opening_to_position(0.0425).unwrap() - 0.5).abs() < 1e-12);
    }
}
