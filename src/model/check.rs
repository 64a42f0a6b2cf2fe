//! Consistency checks on one query's answer, run before any pose is planned.
//!
//! A VCoT answer can be well formed and still aim at the wrong object. In the simulated
//! cell one kind of wrong-object grasp shows in the answer itself: the grasp (turn 2) lay
//! far outside the box the model had drawn for the named object (turn 1), on a neighbour.
//! graspd refuses such an answer instead of grasping it: a refused command costs the
//! operator a repeat, a wrong grasp costs the object.

use super::QueryOutput;

/// `[model] grasp_box_margin` when the file does not set it.
pub(crate) fn default_box_margin() -> f64 {
    // In 300 eye-to-hand trials the grasps that held the named object lay up to 15 px
    // outside thin boxes; the one that held a neighbour lay 105 px outside.
    0.3
}

/// Refuses a grasp whose centre lies outside the detected box, grown on each side by
/// `margin` times the box's longer side (a thin object's box is narrower than the error
/// of a grasp that still holds it).
pub fn grasp_in_box(out: &QueryOutput, margin: f64) -> Result<(), String> {
    let b = &out.bbox;
    let m = margin * ((b.x2 - b.x1 + 1).max(b.y2 - b.y1 + 1)) as f64;
    let (x, y) = (out.grasp.x, out.grasp.y);
    let inside = x >= b.x1 as f64 - m && x <= b.x2 as f64 + m && y >= b.y1 as f64 - m && y <= b.y2 as f64 + m;
    if inside {
        Ok(())
    } else {
        Err(format!(
            "the grasp at ({x:.0}, {y:.0}) px lies outside the box the model found for \"{}\" \
             ({}, {})-({}, {}) px: turn 2 aimed elsewhere",
            out.object, b.x1, b.y1, b.x2, b.y2
        ))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::grasp::GraspRect;
    use crate::model::decode::PixelBox;
    use crate::model::{CropRegion, QueryTimings};

    fn output(bbox: PixelBox, x: f64, y: f64) -> QueryOutput {
        QueryOutput {
            object: "cup".into(),
            detect_ids: vec![],
            bbox,
            crop: CropRegion { left: 0, top: 0, right: 416, bottom: 416 },
            actions: vec![],
            grasp_ids: vec![],
            grasp: GraspRect { x, y, w: 40.0, h: 20.0, theta_deg: 0.0 },
            timings: QueryTimings::default(),
        }
    }

    const B: PixelBox = PixelBox { x1: 100, y1: 100, x2: 199, y2: 199 };

    #[test]
    fn a_grasp_outside_its_box_is_refused_with_both_positions() {
        assert!(grasp_in_box(&output(B, 150.0, 150.0), 0.3).is_ok());
        // 25 px outside a 100 px box: inside the 30 px margin; 35 px is not.
        assert!(grasp_in_box(&output(B, 224.0, 150.0), 0.3).is_ok());
        let e = grasp_in_box(&output(B, 234.0, 118.0), 0.3).unwrap_err();
        assert!(e.contains("(234, 118)") && e.contains("(100, 100)-(199, 199)"), "{e}");
        assert!(grasp_in_box(&output(B, 150.0, 90.0), 0.0).is_err());
        // A thin box takes its margin from its longer side: a marker 20 x 100 px.
        let thin = PixelBox { x1: 100, y1: 100, x2: 119, y2: 199 };
        assert!(grasp_in_box(&output(thin, 140.0, 150.0), 0.3).is_ok());
        assert!(grasp_in_box(&output(thin, 160.0, 150.0), 0.3).is_err());
    }
}
