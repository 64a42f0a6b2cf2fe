//! Per-view quality checks: which detection is the calibration tag ([`select`]), whether
//! its planar pose is ambiguous ([`ambiguity`]) and how far the arm moved during a capture.

use super::{CollectOptions, PnpSolution, TagDetection};
use crate::geometry::frames::{Base, Pose, Tool};

/// Why a planar pose cannot be trusted: the mirrored tilt explains the corners almost
/// as well (planar PnP's two-solution ambiguity: a marker seen square-on flips between them;
/// docs/sources.md).
pub fn ambiguity(sol: &PnpSolution, opts: &CollectOptions) -> Option<String> {
    let alt = sol.alternative_rms_px?;
    (alt < opts.min_flip_ratio * sol.rms_px || alt < sol.rms_px + 0.2).then(|| {
        format!("pose ambiguous (the mirrored tilt fits with {alt:.3} px vs {:.3} px); tilt the camera more against the tag", sol.rms_px)
    })
}

/// Picks the calibration tag among the detections, or says why none qualifies.
pub fn select(dets: &[TagDetection], opts: &CollectOptions) -> Result<TagDetection, String> {
    let ids: Vec<u32> = dets.iter().map(|d| d.id).collect();
    let wanted: Vec<&TagDetection> = match opts.tag_id {
        Some(id) => dets.iter().filter(|d| d.id == id).collect(),
        None => dets.iter().collect(),
    };
    let d = match (wanted.as_slice(), opts.tag_id) {
        ([], None) => return Err("no tag detected".into()),
        ([], Some(id)) => return Err(format!("tag {id} not detected (seen: {ids:?})")),
        ([one], _) => **one,
        (_, None) => return Err(format!("several tags in view ({ids:?}) and no tag_id configured")),
        (many, Some(id)) => {
            return Err(format!("tag {id} detected {} times; the id must be unique in view", many.len()))
        }
    };
    if d.hamming > opts.max_hamming {
        return Err(format!("tag {}: {} corrected bits (max {})", d.id, d.hamming, opts.max_hamming));
    }
    if d.decision_margin < opts.min_decision_margin {
        return Err(format!(
            "tag {}: decision margin {:.1} below {:.1} (poor contrast or blur)",
            d.id, d.decision_margin, opts.min_decision_margin
        ));
    }
    Ok(d)
}

/// Change between two measured poses: (mm, degrees).
pub(super) fn pose_change(a: &Pose<Base, Tool>, b: &Pose<Base, Tool>) -> (f64, f64) {
    let d = a.inverse() * *b;
    // The quaternion's angle: Rotation3::angle is NaN within round-off of the identity.
    (d.translation().norm() * 1000.0, d.isometry().rotation.angle().to_degrees())
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::calibrate::CollectSettings;

    fn det(id: u32, hamming: u32, margin: f32) -> TagDetection {
        TagDetection { id, hamming, decision_margin: margin, center_px: [0.0; 2], corners_px: [[0.0; 2]; 4] }
    }

    #[test]
    fn selection_reasons() {
        let mut o = CollectSettings::default().options(None);
        assert_eq!(select(&[], &o).unwrap_err(), "no tag detected");
        assert!(select(&[det(1, 0, 80.0), det(2, 0, 80.0)], &o).unwrap_err().contains("several tags"));
        assert!(select(&[det(1, 0, 10.0)], &o).unwrap_err().contains("decision margin"));
        assert!(select(&[det(1, 2, 80.0)], &o).unwrap_err().contains("corrected bits"));
        o.tag_id = Some(2);
        assert_eq!(select(&[det(1, 0, 80.0), det(2, 0, 80.0)], &o).unwrap().id, 2);
        assert!(select(&[det(1, 0, 80.0)], &o).unwrap_err().contains("tag 2 not detected"));
    }
}
