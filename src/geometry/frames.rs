//! Typed coordinate frames and rigid poses.
//!
//! `Pose<A, B>` is the transform `A_T_B`: it maps coordinates expressed in frame `B`
//! into frame `A` (p_A = A_T_B · p_B), the same meaning as OpenCV's "gripper2base"
//! = base_T_gripper. Frames are zero-sized marker types, so `Pose<A, B> * Pose<B, C>`
//! compiles to `Pose<A, C>` and composing in the wrong order is a type error.
//!
//! ```
//! use graspd::geometry::frames::{Base, Camera, Pose, Tool};
//! let base_t_tool = Pose::<Base, Tool>::identity();
//! let tool_t_cam = Pose::<Tool, Camera>::identity();
//! let base_t_cam: Pose<Base, Camera> = base_t_tool * tool_t_cam;
//! # let _ = base_t_cam;
//! ```
//!
//! Composing frames that do not chain is a compile error:
//!
//! ```compile_fail
//! use graspd::geometry::frames::{Base, Camera, Pose, Target, Tool};
//! let base_t_tool = Pose::<Base, Tool>::identity();
//! let cam_t_target = Pose::<Camera, Target>::identity();
//! let _ = base_t_tool * cam_t_target; // Tool ≠ Camera
//! ```
//!
//! Inside graspd every tool pose is a `Pose<Base, Tool>` (metres, a rotation; no Euler
//! angles). Kortex speaks metres and *degrees* with extrinsic X-Y-Z Euler angles
//! (R = Rz(θz)·Ry(θy)·Rx(θx)). That convention is implemented once, by
//! [`KortexPose::to_pose`] and [`KortexPose::from_pose`]: [`KortexPose`] is the user-facing
//! form of a tool pose in config, record, sample and CLI files, and the wire conversion
//! (`arm::kortex::pose`, f32 `Base.Pose` messages) goes through the same two functions.

use std::fmt;
use std::marker::PhantomData;
use std::ops::Mul;

use nalgebra::{Isometry3, Matrix3, Matrix4, Point3, Rotation3, Translation3, UnitQuaternion, Vector3};
use serde::{Deserialize, Serialize};

use super::GeometryError;

/// A coordinate frame marker.
pub trait Frame: 'static {
    /// Name used in messages and file keys.
    const NAME: &'static str;
}

macro_rules! frame {
    ($(#[$doc:meta])* $name:ident, $label:expr) => {
        $(#[$doc])*
        #[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
        pub struct $name;
        impl Frame for $name {
            const NAME: &'static str = $label;
        }
    };
}

frame!(
    /// The robot base frame (Kortex "base"): z up, the table plane is z = const.
    Base,
    "base"
);
frame!(
    /// The tool frame the arm is commanded in (Kortex tool / end-effector, the gripper).
    Tool,
    "tool"
);
frame!(
    /// The camera optical frame: x right, y down, z forward (OpenCV convention).
    Camera,
    "camera"
);
frame!(
    /// The calibration target (chessboard / tag) frame.
    Target,
    "target"
);
frame!(
    /// The table frame (origin on the table surface, z up).
    Table,
    "table"
);

/// The gripper is the tool: OpenCV calls it "gripper", Kortex "tool".
pub type Gripper = Tool;

/// The rigid transform `To_T_From` (maps coordinates in `From` to `To`).
pub struct Pose<To, From> {
    iso: Isometry3<f64>,
    // fn() -> … keeps the marker Send + Sync and free of drop-check concerns.
    _frames: PhantomData<fn() -> (To, From)>,
}

// Manual impls: derives would demand `To: Clone` etc. on the markers.
impl<To, From> Clone for Pose<To, From> {
    fn clone(&self) -> Self {
        *self
    }
}
impl<To, From> Copy for Pose<To, From> {}
impl<To: Frame, From: Frame> fmt::Debug for Pose<To, From> {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        let t = self.iso.translation.vector;
        let (rx, ry, rz) = self.iso.rotation.euler_angles();
        write!(
            f,
            "{}_T_{} {{ t: [{:.6}, {:.6}, {:.6}] m, rpy: [{:.4}, {:.4}, {:.4}] deg }}",
            To::NAME,
            From::NAME,
            t.x,
            t.y,
            t.z,
            rx.to_degrees(),
            ry.to_degrees(),
            rz.to_degrees()
        )
    }
}
impl<To, From> PartialEq for Pose<To, From> {
    fn eq(&self, other: &Self) -> bool {
        self.iso == other.iso
    }
}

impl<To, From> Pose<To, From> {
    /// Wraps an untyped isometry; the caller asserts its frames.
    pub fn from_isometry(iso: Isometry3<f64>) -> Self {
        Pose { iso, _frames: PhantomData }
    }

    /// The identity transform (the two frames coincide).
    pub fn identity() -> Self {
        Self::from_isometry(Isometry3::identity())
    }

    /// From a rotation and a translation in metres.
    pub fn from_parts(rotation: Rotation3<f64>, translation_m: Vector3<f64>) -> Self {
        Self::from_isometry(Isometry3::from_parts(
            Translation3::from(translation_m),
            UnitQuaternion::from_rotation_matrix(&rotation),
        ))
    }

    /// From a 4×4 homogeneous matrix (metres). The rotation block must be a proper
    /// rotation to 1e-6; it is re-orthonormalised so that round-off does not accumulate.
    pub fn from_matrix(m: &Matrix4<f64>) -> Result<Self, GeometryError> {
        if m.iter().any(|v| !v.is_finite()) {
            return Err(GeometryError::BadTransform("matrix has a non-finite entry".into()));
        }
        let bottom = [m[(3, 0)], m[(3, 1)], m[(3, 2)], m[(3, 3)]];
        let expect = [0.0, 0.0, 0.0, 1.0];
        if bottom.iter().zip(expect).any(|(a, b)| (a - b).abs() > 1e-9) {
            return Err(GeometryError::BadTransform(format!(
                "last row is {bottom:?}, a rigid transform needs [0, 0, 0, 1]"
            )));
        }
        let r: Matrix3<f64> = m.fixed_view::<3, 3>(0, 0).into_owned();
        let orth = (r.transpose() * r - Matrix3::identity()).norm();
        let det = r.determinant();
        if orth > 1e-6 || (det - 1.0).abs() > 1e-6 {
            return Err(GeometryError::BadTransform(format!(
                "rotation block is not a rotation (|RᵀR − I| = {orth:.2e}, det = {det:.6}); \
                 a reflection or a scaled matrix is not a rigid transform"
            )));
        }
        let t = Vector3::new(m[(0, 3)], m[(1, 3)], m[(2, 3)]);
        // Start from the quaternion of the (nearly orthonormal) block so that an exact
        // rotation comes back bit-for-bit close, then polish to the nearest rotation.
        let guess = UnitQuaternion::from_rotation_matrix(&Rotation3::from_matrix_unchecked(r)).to_rotation_matrix();
        let rot = Rotation3::from_matrix_eps(&r, 1e-15, 100, guess);
        Ok(Self::from_parts(rot, t))
    }

    /// From a row-major 4×4 (the file format of samples and extrinsics).
    pub fn from_rows(rows: &[[f64; 4]; 4]) -> Result<Self, GeometryError> {
        let m = Matrix4::from_fn(|r, c| rows[r][c]);
        Self::from_matrix(&m)
    }

    /// The 4×4 homogeneous matrix.
    pub fn to_matrix(&self) -> Matrix4<f64> {
        self.iso.to_homogeneous()
    }

    /// Row-major 4×4.
    pub fn to_rows(&self) -> [[f64; 4]; 4] {
        let m = self.to_matrix();
        let mut out = [[0.0; 4]; 4];
        for (r, row) in out.iter_mut().enumerate() {
            for (c, v) in row.iter_mut().enumerate() {
                *v = m[(r, c)];
            }
        }
        out
    }

    /// The untyped isometry (for numeric code such as the hand-eye solvers).
    pub fn isometry(&self) -> &Isometry3<f64> {
        &self.iso
    }

    /// Rotation part.
    pub fn rotation(&self) -> Rotation3<f64> {
        self.iso.rotation.to_rotation_matrix()
    }

    /// Translation in metres: the origin of `From` expressed in `To`.
    pub fn translation(&self) -> Vector3<f64> {
        self.iso.translation.vector
    }

    /// `From_T_To`.
    pub fn inverse(&self) -> Pose<From, To> {
        Pose::from_isometry(self.iso.inverse())
    }

    /// Maps a point expressed in `From` into `To`.
    pub fn transform_point(&self, p: &Point<From>) -> Point<To> {
        Point::new(self.iso.transform_point(&p.p))
    }

    /// Rotates a direction expressed in `From` into `To` (no translation).
    pub fn transform_vector(&self, v: &Vector3<f64>) -> Vector3<f64> {
        self.iso.rotation.transform_vector(v)
    }

    /// The same rotation with another translation (metres).
    pub fn with_translation(&self, translation_m: Vector3<f64>) -> Self {
        Self::from_isometry(Isometry3::from_parts(Translation3::from(translation_m), self.iso.rotation))
    }

    /// Every number of the transform is finite.
    pub fn is_finite(&self) -> bool {
        self.iso.translation.vector.iter().chain(self.iso.rotation.coords.iter()).all(|v| v.is_finite())
    }
}

impl Pose<Base, Tool> {
    /// A top-down tool pose: tool z pointing straight down (−z base), turned `yaw_rad`
    /// about base z, at (x, y, z) metres. R = Rz(yaw)·Rx(180°), Kortex (180°, 0, yaw).
    ///
    /// Built from its quaternion (0, cos(yaw/2), sin(yaw/2), 0) rather than from the
    /// matrix product, so that the tilt terms are exactly zero and the wire reads
    /// θx = 180, θy = 0 exactly, as a hand-typed top-down pose would.
    pub fn top_down(x: f64, y: f64, z: f64, yaw_rad: f64) -> Self {
        let (s, c) = (yaw_rad / 2.0).sin_cos();
        let q = UnitQuaternion::new_unchecked(nalgebra::Quaternion::new(0.0, c, s, 0.0));
        Self::from_isometry(Isometry3::from_parts(Translation3::new(x, y, z), q))
    }
}

/// Kortex units, `(x, y, z) m, (θx, θy, θz)°`, as the arm's web app shows a tool pose.
impl fmt::Display for Pose<Base, Tool> {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        let k = KortexPose::from_pose(self);
        write!(f, "({:.4}, {:.4}, {:.4}) m, ({:.2}, {:.2}, {:.2})°", k.x, k.y, k.z, k.theta_x, k.theta_y, k.theta_z)
    }
}

impl<A, B, C> Mul<Pose<B, C>> for Pose<A, B> {
    type Output = Pose<A, C>;
    fn mul(self, rhs: Pose<B, C>) -> Pose<A, C> {
        Pose::from_isometry(self.iso * rhs.iso)
    }
}

impl<A, B> Mul<Point<B>> for Pose<A, B> {
    type Output = Point<A>;
    fn mul(self, rhs: Point<B>) -> Point<A> {
        self.transform_point(&rhs)
    }
}

/// A point (metres) expressed in frame `F`.
pub struct Point<F> {
    /// Coordinates in metres.
    pub p: Point3<f64>,
    _frame: PhantomData<fn() -> F>,
}
impl<F> Clone for Point<F> {
    fn clone(&self) -> Self {
        *self
    }
}
impl<F> Copy for Point<F> {}
impl<F: Frame> fmt::Debug for Point<F> {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(f, "Point<{}>[{:.6}, {:.6}, {:.6}]", F::NAME, self.p.x, self.p.y, self.p.z)
    }
}
impl<F> PartialEq for Point<F> {
    fn eq(&self, other: &Self) -> bool {
        self.p == other.p
    }
}
impl<F> Point<F> {
    /// Wraps coordinates in metres.
    pub fn new(p: Point3<f64>) -> Self {
        Point { p, _frame: PhantomData }
    }
    /// From x, y, z in metres.
    pub fn xyz(x: f64, y: f64, z: f64) -> Self {
        Self::new(Point3::new(x, y, z))
    }
}

/// Rotation about x by `a` radians.
pub fn rot_x(a: f64) -> Rotation3<f64> {
    Rotation3::from_axis_angle(&Vector3::x_axis(), a)
}
/// Rotation about y by `a` radians.
pub fn rot_y(a: f64) -> Rotation3<f64> {
    Rotation3::from_axis_angle(&Vector3::y_axis(), a)
}
/// Rotation about z by `a` radians.
pub fn rot_z(a: f64) -> Rotation3<f64> {
    Rotation3::from_axis_angle(&Vector3::z_axis(), a)
}

/// A tool pose in Kortex units, the form people and files use: position in metres,
/// orientation as extrinsic X-Y-Z Tait-Bryan angles in **degrees** (rotate about fixed x,
/// then fixed y, then fixed z, so R = Rz(θz)·Ry(θy)·Rx(θx)), as the Kortex Web App shows
/// it. The tool frame's pose in the base frame.
///
/// This is a units type for serde (config `capture_pose`, poses files, hand-eye samples,
/// records, `--arm-pose` / `--home-pose`), not a second pose type: code works with
/// `Pose<Base, Tool>` and converts at the edge with [`KortexPose::to_pose`] /
/// [`KortexPose::from_pose`], the one implementation of the Euler convention (the f32 wire
/// messages of `arm::kortex::pose` go through them too).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct KortexPose {
    /// metres
    pub x: f64,
    /// metres
    pub y: f64,
    /// metres
    pub z: f64,
    /// degrees
    pub theta_x: f64,
    /// degrees
    pub theta_y: f64,
    /// degrees
    pub theta_z: f64,
}

impl KortexPose {
    /// Parses `x,y,z,theta_x,theta_y,theta_z` (metres, degrees), the CLI form.
    pub fn parse_csv(s: &str) -> Result<Self, GeometryError> {
        let v = parse_floats(s, 6, "arm pose x,y,z,theta_x,theta_y,theta_z (m, deg)")?;
        Ok(KortexPose { x: v[0], y: v[1], z: v[2], theta_x: v[3], theta_y: v[4], theta_z: v[5] })
    }

    /// Converts to `base_T_tool`: the one implementation of Kortex angles → rotation.
    pub fn to_pose(&self) -> Result<Pose<Base, Tool>, GeometryError> {
        let vals = [self.x, self.y, self.z, self.theta_x, self.theta_y, self.theta_z];
        if vals.iter().any(|v| !v.is_finite()) {
            return Err(GeometryError::BadTransform(format!("Kortex pose has a non-finite value: {self:?}")));
        }
        let r = rot_z(self.theta_z.to_radians()) * rot_y(self.theta_y.to_radians()) * rot_x(self.theta_x.to_radians());
        Ok(Pose::from_parts(r, Vector3::new(self.x, self.y, self.z)))
    }

    /// Converts `base_T_tool` to Kortex units: the one implementation of rotation → Kortex angles.
    ///
    /// θy is taken in [−90°, 90°]; at gimbal lock (|θy| = 90°) θx is set to 0. A θx of
    /// −180° is reported as +180° (the same rotation) so that top-down poses read
    /// (180, 0, ψ). Compare rotations, not triples: near the singularities other
    /// triples describe the same pose.
    pub fn from_pose(pose: &Pose<Base, Tool>) -> Self {
        let r = pose.rotation().into_inner();
        let t = pose.translation();
        let sy = (-r[(2, 0)]).clamp(-1.0, 1.0);
        let theta_y = sy.asin();
        let (theta_x, theta_z) = if r[(2, 0)].abs() < 1.0 - 1e-12 {
            (r[(2, 1)].atan2(r[(2, 2)]), r[(1, 0)].atan2(r[(0, 0)]))
        } else {
            // cos θy = 0: only θz ∓ θx is defined; put it all in θz.
            (0.0, (-r[(0, 1)]).atan2(r[(1, 1)]))
        };
        let mut tx = theta_x.to_degrees();
        if (tx + 180.0).abs() < 1e-9 {
            tx = 180.0;
        }
        KortexPose {
            x: t.x,
            y: t.y,
            z: t.z,
            // `+ 0.0` turns −0.0 into 0.0 for tidy output.
            theta_x: tx + 0.0,
            theta_y: theta_y.to_degrees() + 0.0,
            theta_z: theta_z.to_degrees() + 0.0,
        }
    }
}

/// Parses `n` comma-separated finite floats.
pub(crate) fn parse_floats(s: &str, n: usize, what: &str) -> Result<Vec<f64>, GeometryError> {
    let parts: Vec<&str> = s.split(',').map(str::trim).collect();
    if parts.len() != n {
        return Err(GeometryError::BadArgument(format!(
            "{what}: expected {n} comma-separated numbers, got {} in {s:?}",
            parts.len()
        )));
    }
    parts
        .iter()
        .map(|p| match p.parse::<f64>() {
            Ok(v) if v.is_finite() => Ok(v),
            _ => Err(GeometryError::BadArgument(format!("{what}: {p:?} is not a finite number"))),
        })
        .collect()
}

/// Wraps an angle in radians to (−π, π].
pub fn wrap_pi(a: f64) -> f64 {
    let w = (a + std::f64::consts::PI).rem_euclid(2.0 * std::f64::consts::PI) - std::f64::consts::PI;
    if w <= -std::f64::consts::PI {
        w + 2.0 * std::f64::consts::PI
    } else {
        w
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn close(a: &Matrix4<f64>, b: &Matrix4<f64>, tol: f64) -> bool {
        (a - b).abs().max() < tol
    }

    #[test]
    fn composition_follows_frames() {
        let b_t = Pose::<Base, Tool>::from_parts(rot_z(0.3), Vector3::new(0.1, 0.2, 0.3));
        let t_c = Pose::<Tool, Camera>::from_parts(rot_x(0.5), Vector3::new(0.0, 0.05, 0.1));
        let b_c: Pose<Base, Camera> = b_t * t_c;
        let p_c = Point::<Camera>::xyz(0.01, -0.02, 0.4);
        let via = b_t * (t_c * p_c);
        let direct = b_c * p_c;
        assert!((via.p - direct.p).norm() < 1e-15);
        let back: Pose<Camera, Base> = b_c.inverse();
        assert!(close(&(back * b_c).to_matrix(), &Matrix4::identity(), 1e-15));
    }

    #[test]
    fn kortex_matches_explicit_rz_ry_rx() {
        let k = KortexPose { x: 0.4, y: -0.1, z: 0.3, theta_x: 10.0, theta_y: 20.0, theta_z: 30.0 };
        let r = k.to_pose().unwrap().rotation().into_inner();
        let (a, b, c) = (10f64.to_radians(), 20f64.to_radians(), 30f64.to_radians());
        let rx = Matrix3::new(1.0, 0.0, 0.0, 0.0, a.cos(), -a.sin(), 0.0, a.sin(), a.cos());
        let ry = Matrix3::new(b.cos(), 0.0, b.sin(), 0.0, 1.0, 0.0, -b.sin(), 0.0, b.cos());
        let rz = Matrix3::new(c.cos(), -c.sin(), 0.0, c.sin(), c.cos(), 0.0, 0.0, 0.0, 1.0);
        assert!((r - rz * ry * rx).abs().max() < 1e-15);
        // Intrinsic X-Y'-Z'' (= Rx·Ry·Rz) is a different matrix: guard against mixing them up.
        assert!((r - rx * ry * rz).abs().max() > 0.1);
    }

    #[test]
    fn kortex_round_trip_over_a_grid() {
        for tx in (-170..=180).step_by(35) {
            for ty in (-85..=85).step_by(17) {
                for tz in (-175..=180).step_by(25) {
                    let k = KortexPose {
                        x: 0.1,
                        y: 0.2,
                        z: 0.3,
                        theta_x: tx as f64,
                        theta_y: ty as f64,
                        theta_z: tz as f64,
                    };
                    let p = k.to_pose().unwrap();
                    let k2 = KortexPose::from_pose(&p);
                    let p2 = k2.to_pose().unwrap();
                    assert!(close(&p.to_matrix(), &p2.to_matrix(), 1e-12), "{k:?} -> {k2:?}");
                    assert!((k2.theta_y - ty as f64).abs() < 1e-9);
                }
            }
        }
    }

    #[test]
    fn kortex_gimbal_lock_round_trips_as_rotation() {
        let k = KortexPose { x: 0.0, y: 0.0, z: 0.0, theta_x: 40.0, theta_y: 90.0, theta_z: 10.0 };
        let p = k.to_pose().unwrap();
        let k2 = KortexPose::from_pose(&p);
        assert_eq!(k2.theta_x, 0.0);
        assert!(close(&p.to_matrix(), &k2.to_pose().unwrap().to_matrix(), 1e-12));
    }

    #[test]
    fn top_down_is_180_0_psi() {
        let psi = 37.0f64;
        let p = Pose::<Base, Tool>::from_parts(rot_z(psi.to_radians()) * rot_x(std::f64::consts::PI), Vector3::zeros());
        let k = KortexPose::from_pose(&p);
        assert!((k.theta_x - 180.0).abs() < 1e-9 && k.theta_y.abs() < 1e-9 && (k.theta_z - psi).abs() < 1e-9, "{k:?}");
    }

    #[test]
    fn top_down_is_rz_times_rx_180_with_exact_zero_tilt() {
        for yaw_deg in [0.0f64, 90.0, -90.0, 179.0, -33.0] {
            let yaw = yaw_deg.to_radians();
            let p = Pose::<Base, Tool>::top_down(0.4, -0.2, 0.1, yaw);
            let want =
                Pose::<Base, Tool>::from_parts(rot_z(yaw) * rot_x(std::f64::consts::PI), Vector3::new(0.4, -0.2, 0.1));
            assert!(close(&p.to_matrix(), &want.to_matrix(), 1e-15), "{p:?} vs {want:?}");
            let r = p.rotation().into_inner();
            assert_eq!((r[(2, 0)], r[(2, 1)]), (0.0, 0.0), "tilt terms of yaw {yaw_deg}");
            let k = KortexPose::from_pose(&p);
            assert!(k.theta_x == 180.0 && k.theta_y == 0.0 && (k.theta_z - yaw_deg).abs() < 1e-12, "{k:?}");
        }
        let p = Pose::<Base, Tool>::top_down(0.4, -0.2, 0.1, 0.7);
        let q = p.with_translation(Vector3::new(0.5, 0.0, 0.3));
        assert_eq!(q.rotation(), p.rotation());
        assert_eq!(q.translation(), Vector3::new(0.5, 0.0, 0.3));
        assert!(p.is_finite() && !Pose::<Base, Tool>::top_down(0.4, f64::NAN, 0.1, 0.0).is_finite());
        assert_eq!(
            Pose::<Base, Tool>::top_down(0.5, -0.1, 0.2, std::f64::consts::FRAC_PI_4).to_string(),
            "(0.5000, -0.1000, 0.2000) m, (180.00, 0.00, 45.00)°"
        );
    }

    #[test]
    fn from_matrix_rejects_non_rigid() {
        let mut m = Matrix4::identity();
        m[(0, 0)] = -1.0; // reflection
        assert!(Pose::<Base, Camera>::from_matrix(&m).is_err());
        let mut m = Matrix4::identity();
        m[(3, 0)] = 0.5;
        assert!(Pose::<Base, Camera>::from_matrix(&m).is_err());
        let mut m = Matrix4::identity() * 2.0;
        m[(3, 3)] = 1.0;
        assert!(Pose::<Base, Camera>::from_matrix(&m).is_err());
    }

    #[test]
    fn parse_csv_errors_are_clear() {
        assert!(KortexPose::parse_csv("1,2,3").unwrap_err().to_string().contains("expected 6"));
        assert!(KortexPose::parse_csv("1,2,3,4,5,x").unwrap_err().to_string().contains("\"x\""));
        assert_eq!(KortexPose::parse_csv("0.1, 0.2,0.3,180,0,90").unwrap().theta_x, 180.0);
    }

    #[test]
    fn wrap_pi_range() {
        use std::f64::consts::PI;
        assert!((wrap_pi(3.0 * PI) - PI).abs() < 1e-12);
        assert!((wrap_pi(-PI) - PI).abs() < 1e-12);
        assert!((wrap_pi(0.25) - 0.25).abs() < 1e-15);
    }
}
