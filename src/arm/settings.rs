//! `[arm]` settings. Lengths in metres, angles in degrees (human-facing),
//! times in milliseconds or seconds as the field name says.

use std::time::Duration;

use serde::Deserialize;

use super::kortex::client::KortexConfig;
use super::CartesianSpeed;
use crate::geometry::{Base, Pose, Tool};

/// Axis-aligned workspace box in the base frame, metres.
#[derive(Debug, Clone, Copy, PartialEq, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct WorkspaceBox {
    pub x_min: f64,
    pub x_max: f64,
    pub y_min: f64,
    pub y_max: f64,
    pub z_min: f64,
    pub z_max: f64,
}

impl Default for WorkspaceBox {
    /// A table-top region in front of a Gen3 mounted at the table edge.
    fn default() -> Self {
        Self { x_min: 0.20, x_max: 0.80, y_min: -0.45, y_max: 0.45, z_min: -0.05, z_max: 0.70 }
    }
}

impl WorkspaceBox {
    pub fn contains(&self, p: [f64; 3]) -> bool {
        (self.x_min..=self.x_max).contains(&p[0])
            && (self.y_min..=self.y_max).contains(&p[1])
            && (self.z_min..=self.z_max).contains(&p[2])
    }
}

/// Where to put a grasped object: base-frame position (m) and yaw (degrees), top-down.
#[derive(Debug, Clone, Copy, PartialEq, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct PlacePose {
    pub x: f64,
    pub y: f64,
    pub z: f64,
    #[serde(default)]
    pub yaw_deg: f64,
}

impl PlacePose {
    /// The top-down tool pose at the place position.
    pub fn to_pose(&self) -> Pose<Base, Tool> {
        Pose::top_down(self.x, self.y, self.z, self.yaw_deg.to_radians())
    }
}

/// Login for the arm. Supplied by the caller (the lead's credential source);
/// this module never reads it from a file. `Debug` hides the password.
#[derive(Clone, PartialEq, Eq)]
pub struct ArmCredentials {
    pub username: String,
    pub password: String,
}

impl std::fmt::Debug for ArmCredentials {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("ArmCredentials").field("username", &self.username).field("password", &"<redacted>").finish()
    }
}

/// `[arm] missed_grasp`.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Deserialize, serde::Serialize)]
#[serde(rename_all = "snake_case")]
pub enum MissedGraspPolicy {
    /// The command ends `missed`.
    Report,
    /// One more try with the next frame; then `missed`.
    Retry,
}

/// `[arm]`. The grasp's tool pose, wrist yaw included, comes from geometry
/// (`geometry.finger_axis_deg` sets the fingers' opening direction; the removed
/// `arm.tool_yaw_offset_deg` is refused by `Config::load` with a pointer there).
#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct ArmSettings {
    /// Arm IP or host name.
    pub address: String,
    pub port: u16,
    /// Kortex user; the password is never stored here (see `credentials`).
    pub username: String,
    pub connect_timeout_ms: u64,
    /// Per-call reply timeout.
    pub call_timeout_ms: u64,
    /// CreateSession: the arm closes an idle session after this.
    pub session_inactivity_timeout_ms: u32,
    /// CreateSession: the arm stops motion of a silent client after this.
    pub connection_inactivity_timeout_ms: u32,
    /// Wait for ACTION_END at most this long per move.
    pub move_timeout_s: f64,
    /// Wait for the fingers to settle at most this long.
    pub gripper_timeout_s: f64,
    pub linear_speed_mps: f64,
    pub angular_speed_dps: f64,
    /// Pre-grasp height above the grasp point.
    pub approach_clearance_m: f64,
    /// Lift after closing, above the grasp point.
    pub lift_height_m: f64,
    /// Extra opening beyond the predicted grasp width.
    pub gripper_margin_m: f64,
    /// After closing, a measured opening further than this from the predicted width (or a
    /// gripper closed fully) makes the command `missed`.
    pub missed_grasp_tolerance_m: f64,
    /// What the daemon does with a missed grasp: report it, or retry once with the next frame.
    pub missed_grasp: MissedGraspPolicy,
    /// The lift check (eye-to-hand only; 0 = off): after closing, lift this far, look again
    /// for the named object, and put back what was taken if the model now sees the named
    /// object elsewhere (a wrong-object grasp). Below `lift_height_m`.
    pub lift_check_m: f64,
    /// The lift check holds when the new box overlaps the first box, moved by the lift, by
    /// at least this IoU.
    pub lift_check_min_iou: f64,
    pub workspace: WorkspaceBox,
    /// Table plane height in the base frame: `[cell] table_z_m`, handed over by
    /// `Config::load` (not a key of `[arm]`; `arm.table_z_m` is refused with a pointer there).
    #[serde(skip)]
    pub table_z_m: f64,
    /// Minimum tool height above the table plane.
    pub min_height_m: f64,
    /// Maximum distance of the tool from the base origin.
    pub reach_radius_m: f64,
    /// Gripper stroke: position 0 (open) = max opening, 1 (closed) = min opening.
    pub gripper_min_opening_m: f64,
    pub gripper_max_opening_m: f64,
    /// Stored joint action run by `home`.
    pub home_action_name: String,
    /// Go Home after a grasp without a place pose.
    pub home_after_grasp: bool,
    pub place: Option<PlacePose>,
    /// Plan and check, but send no motion command: `[dry_run] enabled`, handed over by
    /// `Config::load` (not a key of `[arm]`; `arm.dry_run` is refused with a pointer there).
    /// `graspd dry-run` sets it for its own run.
    #[serde(skip)]
    pub dry_run: bool,
}

impl Default for ArmSettings {
    fn default() -> Self {
        Self {
            address: "192.168.1.10".into(),
            port: 10000,
            username: "admin".into(),
            connect_timeout_ms: 2000,
            call_timeout_ms: 3000,
            session_inactivity_timeout_ms: 60_000,
            connection_inactivity_timeout_ms: 2000,
            move_timeout_s: 20.0,
            gripper_timeout_s: 5.0,
            linear_speed_mps: 0.10,
            angular_speed_dps: 30.0,
            approach_clearance_m: 0.10,
            lift_height_m: 0.15,
            gripper_margin_m: 0.01,
            missed_grasp_tolerance_m: 0.015,
            missed_grasp: MissedGraspPolicy::Report,
            lift_check_m: 0.0,
            lift_check_min_iou: 0.1,
            workspace: WorkspaceBox::default(),
            table_z_m: 0.0,
            min_height_m: 0.01,
            reach_radius_m: 0.90,
            gripper_min_opening_m: 0.0,
            gripper_max_opening_m: 0.085,
            home_action_name: "Home".into(),
            home_after_grasp: true,
            place: None,
            dry_run: false,
        }
    }
}

impl ArmSettings {
    /// Problems as (key path within `[arm]`, message); empty when valid.
    pub fn validate(&self) -> Vec<(String, String)> {
        let mut errs = Vec::new();
        let mut err = |k: &str, m: String| errs.push((k.to_owned(), m));
        if self.address.trim().is_empty() {
            err("address", "must not be empty".into());
        }
        if self.username.is_empty() {
            err("username", "must not be empty".into());
        }
        if self.port == 0 {
            err("port", "must not be 0 (the Kortex TCP port is 10000)".into());
        }
        for (k, v) in [("connect_timeout_ms", self.connect_timeout_ms), ("call_timeout_ms", self.call_timeout_ms)] {
            if v == 0 {
                err(k, "must be > 0".into());
            }
        }
        // Upper bounds: a timeout becomes an `Instant + Duration` (a huge one overflows and
        // panics) and is how long a stalled link keeps a grasp waiting.
        for (k, v, max) in [
            ("connect_timeout_ms", self.connect_timeout_ms, 60_000),
            ("call_timeout_ms", self.call_timeout_ms, 60_000),
            ("connection_inactivity_timeout_ms", u64::from(self.connection_inactivity_timeout_ms), 60_000),
            ("session_inactivity_timeout_ms", u64::from(self.session_inactivity_timeout_ms), 86_400_000),
        ] {
            if v > max {
                err(k, format!("{v} ms is above the {max} ms this setting allows"));
            }
        }
        for (k, v, max) in
            [("move_timeout_s", self.move_timeout_s, 600.0), ("gripper_timeout_s", self.gripper_timeout_s, 120.0)]
        {
            if v > max {
                err(k, format!("{v} s is above the {max} s this setting allows"));
            }
        }
        if self.connection_inactivity_timeout_ms < 300 {
            err(
                "connection_inactivity_timeout_ms",
                format!(
                    "{} ms is shorter than the 150 ms keep-alive can guarantee; use ≥ 300",
                    self.connection_inactivity_timeout_ms
                ),
            );
        }
        if u64::from(self.session_inactivity_timeout_ms) < self.call_timeout_ms {
            err("session_inactivity_timeout_ms", "must be at least call_timeout_ms".into());
        }
        let positive = [
            ("move_timeout_s", self.move_timeout_s),
            ("gripper_timeout_s", self.gripper_timeout_s),
            ("linear_speed_mps", self.linear_speed_mps),
            ("angular_speed_dps", self.angular_speed_dps),
            ("reach_radius_m", self.reach_radius_m),
        ];
        for (k, v) in positive {
            if !(v.is_finite() && v > 0.0) {
                err(k, format!("must be a positive number, got {v}"));
            }
        }
        // Gen3 limits: 0.5 m/s Cartesian, ~100 deg/s orientation (Kinova user guide).
        if self.linear_speed_mps > 0.5 {
            err("linear_speed_mps", format!("{} m/s exceeds the Gen3's 0.5 m/s", self.linear_speed_mps));
        }
        if self.angular_speed_dps > 100.0 {
            err("angular_speed_dps", format!("{} deg/s exceeds 100 deg/s", self.angular_speed_dps));
        }
        if !(self.missed_grasp_tolerance_m.is_finite() && self.missed_grasp_tolerance_m > 0.0) {
            err("missed_grasp_tolerance_m", format!("must be > 0, got {}", self.missed_grasp_tolerance_m));
        }
        if !(self.lift_check_m.is_finite() && self.lift_check_m >= 0.0) {
            err("lift_check_m", format!("must be ≥ 0 (0: no lift check), got {}", self.lift_check_m));
        } else if self.lift_check_m > 0.0 && self.lift_check_m >= self.lift_height_m {
            err(
                "lift_check_m",
                format!(
                    "{} m must be below lift_height_m ({} m): the check looks on the way up",
                    self.lift_check_m, self.lift_height_m
                ),
            );
        }
        if !(self.lift_check_min_iou > 0.0 && self.lift_check_min_iou <= 1.0) {
            err("lift_check_min_iou", format!("must be in (0, 1], got {}", self.lift_check_min_iou));
        }
        let non_negative = [
            ("approach_clearance_m", self.approach_clearance_m),
            ("lift_height_m", self.lift_height_m),
            ("gripper_margin_m", self.gripper_margin_m),
            ("min_height_m", self.min_height_m),
            ("gripper_min_opening_m", self.gripper_min_opening_m),
        ];
        for (k, v) in non_negative {
            if !(v.is_finite() && v >= 0.0) {
                err(k, format!("must be ≥ 0, got {v}"));
            }
        }
        if !(self.gripper_max_opening_m.is_finite() && self.gripper_max_opening_m > self.gripper_min_opening_m) {
            err("gripper_max_opening_m", format!("must exceed gripper_min_opening_m ({})", self.gripper_min_opening_m));
        }
        if self.gripper_max_opening_m > 0.2 {
            err(
                "gripper_max_opening_m",
                format!("{} m is not a parallel gripper stroke (2F-85: 0.085)", self.gripper_max_opening_m),
            );
        }
        let w = &self.workspace;
        for (axis, lo, hi) in [("x", w.x_min, w.x_max), ("y", w.y_min, w.y_max), ("z", w.z_min, w.z_max)] {
            if !(lo.is_finite() && hi.is_finite() && lo < hi) {
                err(&format!("workspace.{axis}_max"), format!("{axis}_min ({lo}) must be below {axis}_max ({hi})"));
            }
        }
        if self.table_z_m + self.min_height_m > w.z_max {
            err(
                "min_height_m",
                format!(
                    "cell.table_z_m ({}) + min_height_m ({}) is above workspace.z_max ({}): nothing is reachable",
                    self.table_z_m, self.min_height_m, w.z_max
                ),
            );
        }
        if self.home_action_name.trim().is_empty() {
            err("home_action_name", "must not be empty".into());
        }
        if let Some(p) = &self.place {
            if ![p.x, p.y, p.z, p.yaw_deg].iter().all(|v| v.is_finite()) {
                err("place", "all coordinates must be numbers".into());
            } else if !w.contains([p.x, p.y, p.z]) {
                err("place", format!("({}, {}, {}) is outside the workspace box", p.x, p.y, p.z));
            } else if p.z < self.table_z_m + self.min_height_m {
                err(
                    "place.z",
                    format!(
                        "{} m is below cell.table_z_m + min_height_m ({} m)",
                        p.z,
                        self.table_z_m + self.min_height_m
                    ),
                );
            }
        }
        errs
    }

    pub fn move_timeout(&self) -> Duration {
        Duration::from_secs_f64(self.move_timeout_s.max(0.0))
    }

    pub fn gripper_timeout(&self) -> Duration {
        Duration::from_secs_f64(self.gripper_timeout_s.max(0.0))
    }

    pub fn speed(&self) -> CartesianSpeed {
        CartesianSpeed { linear_mps: self.linear_speed_mps, angular_radps: self.angular_speed_dps.to_radians() }
    }

    /// The login for `username` with a password from the caller's credential source.
    pub fn credentials(&self, password: String) -> ArmCredentials {
        ArmCredentials { username: self.username.clone(), password }
    }

    /// Client parameters for these settings and the given login.
    pub fn kortex_config(&self, credentials: &ArmCredentials) -> KortexConfig {
        KortexConfig {
            host: self.address.clone(),
            port: self.port,
            username: credentials.username.clone(),
            password: credentials.password.clone(),
            connect_timeout: Duration::from_millis(self.connect_timeout_ms),
            call_timeout: Duration::from_millis(self.call_timeout_ms),
            session_inactivity_timeout_ms: self.session_inactivity_timeout_ms,
            connection_inactivity_timeout_ms: self.connection_inactivity_timeout_ms,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn defaults_are_valid() {
        assert_eq!(ArmSettings::default().validate(), vec![]);
        assert_eq!(ArmSettings::default().port, 10000);
        assert_eq!(ArmSettings::default().move_timeout(), Duration::from_secs(20));
    }

    #[test]
    fn bad_values_are_reported_with_their_key() {
        let mut s = ArmSettings { linear_speed_mps: 0.0, ..ArmSettings::default() };
        s.workspace.x_min = 1.0;
        s.gripper_max_opening_m = 0.0;
        s.place = Some(PlacePose { x: 5.0, y: 0.0, z: 0.2, yaw_deg: 0.0 });
        let keys: Vec<String> = s.validate().into_iter().map(|(k, _)| k).collect();
        assert!(keys.contains(&"linear_speed_mps".to_string()), "{keys:?}");
        assert!(keys.contains(&"workspace.x_max".to_string()), "{keys:?}");
        assert!(keys.contains(&"gripper_max_opening_m".to_string()), "{keys:?}");
        assert!(keys.contains(&"place".to_string()), "{keys:?}");
    }

    #[test]
    fn parses_from_toml_and_rejects_unknown_keys() {
        let s: ArmSettings = toml::from_str("address = '10.0.0.5'\n[workspace]\nx_min=0.1\nx_max=0.7\ny_min=-0.3\ny_max=0.3\nz_min=0\nz_max=0.5\n[place]\nx=0.3\ny=0.3\nz=0.1\n").unwrap();
        assert_eq!(s.address, "10.0.0.5");
        assert_eq!(s.port, 10000);
        assert_eq!(s.place.unwrap().yaw_deg, 0.0);
        assert!(toml::from_str::<ArmSettings>("adress = 'x'").is_err());
        // Set once elsewhere ([cell] table_z_m, [dry_run] enabled): not keys of [arm].
        assert!(toml::from_str::<ArmSettings>("table_z_m = 0.0").is_err());
        assert!(toml::from_str::<ArmSettings>("dry_run = true").is_err());
    }

    #[test]
    fn credentials_are_not_printed() {
        let c = ArmSettings::default().credentials("s3cret".into());
        assert_eq!(c.username, "admin");
        assert!(!format!("{c:?}").contains("s3cret"));
        assert!(!format!("{:?}", ArmSettings::default().kortex_config(&c)).contains("s3cret"));
    }
}
