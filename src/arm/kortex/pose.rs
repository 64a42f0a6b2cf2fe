//! Tool poses on the wire: `Pose<Base, Tool>` ⇄ the Kortex `Base.Pose` message (metres and
//! degrees as f32), one function each way. Every pose graspd sends or reads passes here
//! (the fake arm, standing in for the arm, keeps its own state in wire units). The Euler
//! convention itself is [`KortexPose::to_pose`] / [`KortexPose::from_pose`], the same
//! functions the config, record and sample files use, so the wire and the files cannot
//! disagree.

use super::proto::base;
use crate::geometry::{Base, GeometryError, KortexPose, Pose, Tool};

/// `base_T_tool` → the message sent to the arm (e.g. in `ReachPose`). A top-down pose
/// reads (180, 0, ψ) (see [`KortexPose::from_pose`] for the −180° and gimbal-lock rules).
///
/// An angle within 1e-9° of zero is sent as 0: that is rounding left by the quaternion a
/// `Pose` stores (a pose typed as (180, 0, 90) comes back with θy ≈ 1e-14°), far below
/// the f32 resolution of the other angles, and the arm should see the 0 that was meant.
pub fn to_wire(pose: &Pose<Base, Tool>) -> base::Pose {
    let k = KortexPose::from_pose(pose);
    let angle = |deg: f64| if deg.abs() < 1e-9 { 0.0 } else { deg as f32 };
    base::Pose {
        x: k.x as f32,
        y: k.y as f32,
        z: k.z as f32,
        theta_x: angle(k.theta_x),
        theta_y: angle(k.theta_y),
        theta_z: angle(k.theta_z),
    }
}

/// A message from the arm (a measured pose, a fake arm's state) → `base_T_tool`.
/// Fails on a non-finite value.
pub fn from_wire(p: &base::Pose) -> Result<Pose<Base, Tool>, GeometryError> {
    KortexPose {
        x: f64::from(p.x),
        y: f64::from(p.y),
        z: f64::from(p.z),
        theta_x: f64::from(p.theta_x),
        theta_y: f64::from(p.theta_y),
        theta_z: f64::from(p.theta_z),
    }
    .to_pose()
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::geometry::frames::{rot_x, rot_y, rot_z};
    use nalgebra::Vector3;

    /// Rotation angle between two poses (radians) and translation difference (metres).
    fn diff(a: &Pose<Base, Tool>, b: &Pose<Base, Tool>) -> (f64, f64) {
        let d = a.inverse() * *b;
        (d.isometry().rotation.angle(), d.translation().norm())
    }

    #[test]
    fn top_down_poses_are_180_0_yaw_on_the_wire_and_round_trip() {
        for yaw_deg in [0.0f64, 90.0, -90.0, 179.0, 45.0, -135.0, 180.0] {
            let p = Pose::<Base, Tool>::top_down(0.5, -0.1, 0.2, yaw_deg.to_radians());
            let w = to_wire(&p);
            assert_eq!((w.x, w.y, w.z), (0.5, -0.1, 0.2), "{w:?}");
            // What ArmPose::to_kortex sent before: exactly 180, exactly 0, yaw as f32.
            assert_eq!(w.theta_x, 180.0, "yaw {yaw_deg}: {w:?}");
            assert_eq!(w.theta_y, 0.0, "yaw {yaw_deg}: {w:?}");
            assert_eq!(w.theta_z, yaw_deg as f32, "yaw {yaw_deg}: {w:?}");
            let back = from_wire(&w).unwrap();
            let (ang, dist) = diff(&p, &back);
            assert!(ang < 1e-6 && dist < 1e-7, "yaw {yaw_deg}: {ang} rad, {dist} m");
            // And the message read back is sent again unchanged.
            assert_eq!(to_wire(&back), w);
        }
    }

    #[test]
    fn tilted_poses_round_trip_within_f32() {
        for (tx, ty, tz) in [(170.0, 10.0, 0.0), (-150.0, 25.0, 60.0), (90.0, 0.0, 90.0), (10.0, -80.0, -170.0)] {
            let k = KortexPose { x: 0.4, y: 0.05, z: 0.3, theta_x: tx, theta_y: ty, theta_z: tz };
            let p = k.to_pose().unwrap();
            let w = to_wire(&p);
            assert!(
                (f64::from(w.theta_x) - tx).abs() < 1e-4
                    && (f64::from(w.theta_y) - ty).abs() < 1e-4
                    && (f64::from(w.theta_z) - tz).abs() < 1e-4,
                "{k:?} -> {w:?}"
            );
            let (ang, dist) = diff(&p, &from_wire(&w).unwrap());
            assert!(ang < 1e-6 && dist < 1e-7, "{k:?}: {ang} rad, {dist} m");
        }
    }

    #[test]
    fn gimbal_lock_round_trips_as_a_rotation() {
        // θy = 90°: only θz − θx is defined; the wire carries it all in θz, θx = 0.
        let p = Pose::<Base, Tool>::from_parts(
            rot_z(0.2) * rot_y(std::f64::consts::FRAC_PI_2) * rot_x(0.7),
            Vector3::new(0.5, 0.0, 0.3),
        );
        let w = to_wire(&p);
        assert_eq!(w.theta_x, 0.0, "{w:?}");
        assert!((w.theta_y - 90.0).abs() < 1e-4, "{w:?}");
        let (ang, dist) = diff(&p, &from_wire(&w).unwrap());
        assert!(ang < 1e-6 && dist < 1e-7, "{ang} rad, {dist} m");
    }

    #[test]
    fn minus_180_is_sent_as_plus_180_and_nan_is_refused() {
        let w = base::Pose { x: 0.5, y: 0.0, z: 0.3, theta_x: -180.0, theta_y: 0.0, theta_z: 30.0 };
        let p = from_wire(&w).unwrap();
        let again = to_wire(&p);
        assert_eq!(again.theta_x, 180.0, "{again:?}");
        assert!((again.theta_z - 30.0).abs() < 1e-5 && again.theta_y.abs() < 1e-5, "{again:?}");
        assert!(from_wire(&base::Pose { theta_y: f32::NAN, ..w }).is_err());
    }
}
