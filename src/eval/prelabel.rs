//! Pre-labels for a new cell: a model package boxes and grasps each named object in recorded
//! frames, written as CVAT 1.1 XML ("CVAT for images 1.1") for an operator to correct in CVAT
//! rather than label from nothing. The XML is the layout `models/train.py` reads: per object
//! found, a box with the object's name as its label and its grasp as a rotated box with the same
//! label (width = the gripper opening, `rotation` = θ), in the frame's pixel coordinates. An
//! object the model does not find gets no shapes; the summary says which.

use std::path::{Path, PathBuf};

use super::run::EvalError;
use crate::geometry::{RoiSpec, WorkingImageMap};
use crate::grasp::GraspRect;
use crate::model::{preprocess, GraspModel};

/// One object the model found in one frame, in frame pixels (CVAT's continuous coordinates:
/// pixel i spans [i, i + 1)).
#[derive(Debug, Clone, PartialEq)]
pub struct PreLabel {
    pub object: String,
    /// x1, y1, x2, y2.
    pub bbox: [f64; 4],
    pub grasp: GraspRect,
}

/// One frame's pre-labels, and the objects the model gave no box for (with its reason).
#[derive(Debug, Clone)]
pub struct FrameLabels {
    /// The file name, as CVAT matches it against the task's images.
    pub name: String,
    pub width: u32,
    pub height: u32,
    pub found: Vec<PreLabel>,
    pub not_found: Vec<(String, String)>,
}

/// The frames of a recording folder, as dry-run replays them: its `recording.json`'s if it has
/// one (what `graspd record` writes), else every PNG and JPEG in name order.
pub fn frame_files(dir: &Path) -> Result<Vec<PathBuf>, EvalError> {
    let source = crate::camera::RecordedSource::open(dir, false)?;
    Ok(source.recording().frames.iter().map(|f| dir.join(&f.file)).collect())
}

/// Working-image coordinates back to the frame's continuous ones: the inverse of
/// `models/vcot/train_data.py`'s (c − x0)·s, so that `train.py` reads back exactly the model's box.
fn to_frame(map: &WorkingImageMap, x: f64, y: f64) -> (f64, f64) {
    let s = map.scale();
    (map.x0 as f64 + x / s, map.y0 as f64 + y / s)
}

/// Runs one query per frame and object on the frame's working image (the configured `roi`).
pub fn prelabel(
    model: &mut dyn GraspModel,
    frames: &[PathBuf],
    objects: &[String],
    roi: RoiSpec,
) -> Result<Vec<FrameLabels>, EvalError> {
    let mut out = Vec::with_capacity(frames.len());
    for path in frames {
        let img = crate::camera::jpeg::open_rgb(path)?;
        let map = WorkingImageMap::new(roi, img.width(), img.height(), model.working_size())
            .map_err(|e| EvalError::BadInput(format!("{}: {e}", path.display())))?;
        let working = preprocess::working_image_from(&img, map.x0, map.y0, map.side, map.working);
        let name = path.file_name().map_or_else(|| path.display().to_string(), |n| n.to_string_lossy().into_owned());
        let mut frame =
            FrameLabels { name, width: img.width(), height: img.height(), found: vec![], not_found: vec![] };
        for object in objects {
            match model.query(&working, object) {
                Ok(q) => {
                    let b = q.bbox;
                    let (x1, y1) = to_frame(&map, b.x1 as f64, b.y1 as f64);
                    let (x2, y2) = to_frame(&map, b.x2 as f64, b.y2 as f64);
                    let g = q.grasp;
                    let (gx, gy) = to_frame(&map, g.x, g.y);
                    let s = map.scale();
                    frame.found.push(PreLabel {
                        object: object.clone(),
                        bbox: [x1, y1, x2, y2],
                        grasp: GraspRect::new(gx, gy, g.w / s, g.h / s, g.theta_deg),
                    });
                }
                Err(e) => frame.not_found.push((object.clone(), e.to_string())),
            }
        }
        out.push(frame);
    }
    Ok(out)
}

fn escape(s: &str) -> String {
    s.replace('&', "&amp;").replace('<', "&lt;").replace('>', "&gt;").replace('"', "&quot;").replace('\'', "&apos;")
}

/// The pre-labels as a CVAT 1.1 annotations file, its labels being the object names.
pub fn cvat_xml(frames: &[FrameLabels], objects: &[String]) -> String {
    let mut x = String::from("<?xml version=\"1.0\" encoding=\"utf-8\"?>\n<annotations>\n  <version>1.1</version>\n");
    x += "  <meta>\n    <task>\n      <name>graspd pre-labels</name>\n      <labels>\n";
    for o in objects {
        x += &format!(
            "        <label>\n          <name>{}</name>\n          <type>rectangle</type>\n        </label>\n",
            escape(o)
        );
    }
    x += "      </labels>\n    </task>\n  </meta>\n";
    for (id, f) in frames.iter().enumerate() {
        x += &format!(
            "  <image id=\"{id}\" name=\"{}\" width=\"{}\" height=\"{}\">\n",
            escape(&f.name),
            f.width,
            f.height
        );
        for p in &f.found {
            let label = escape(&p.object);
            let [x1, y1, x2, y2] = p.bbox;
            x += &format!(
                "    <box label=\"{label}\" source=\"auto\" occluded=\"0\" xtl=\"{x1:.2}\" ytl=\"{y1:.2}\" \
                 xbr=\"{x2:.2}\" ybr=\"{y2:.2}\" z_order=\"0\">\n    </box>\n"
            );
            // The grasp: a box rotated by θ about its centre (CVAT's rotation: degrees, [0, 360)).
            let g = p.grasp;
            x += &format!(
                "    <box label=\"{label}\" source=\"auto\" occluded=\"0\" xtl=\"{:.2}\" ytl=\"{:.2}\" \
                 xbr=\"{:.2}\" ybr=\"{:.2}\" rotation=\"{:.2}\" z_order=\"0\">\n    </box>\n",
                g.x - g.w / 2.0,
                g.y - g.h / 2.0,
                g.x + g.w / 2.0,
                g.y + g.h / 2.0,
                g.theta_deg.rem_euclid(360.0)
            );
        }
        x += "  </image>\n";
    }
    x += "</annotations>\n";
    x
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::model::FakeModel;

    #[test]
    fn a_found_object_gets_its_box_and_its_grasp_as_a_rotated_box_in_frame_pixels() {
        let frames = vec![FrameLabels {
            name: "f&0.png".into(),
            width: 640,
            height: 480,
            found: vec![PreLabel {
                object: "red \"cup\"".into(),
                bbox: [10.0, 20.0, 110.5, 220.25],
                grasp: GraspRect::new(60.0, 120.0, 40.0, 20.0, -30.0),
            }],
            not_found: vec![("ball".into(), "no box".into())],
        }];
        let x = cvat_xml(&frames, &["red \"cup\"".into(), "ball".into()]);
        assert!(x.contains("<image id=\"0\" name=\"f&amp;0.png\" width=\"640\" height=\"480\">"), "{x}");
        assert!(x.contains("label=\"red &quot;cup&quot;\" source=\"auto\" occluded=\"0\" xtl=\"10.00\" ytl=\"20.00\" xbr=\"110.50\" ybr=\"220.25\" z_order"), "{x}");
        assert!(x.contains("xtl=\"40.00\" ytl=\"110.00\" xbr=\"80.00\" ybr=\"130.00\" rotation=\"330.00\""), "{x}");
        assert_eq!(x.matches("<box ").count(), 2);
        assert!(x.contains("<name>ball</name>"));
    }

    #[test]
    fn working_boxes_map_back_through_the_configured_region_and_misses_are_listed() {
        use crate::model::decode::{crop_region, PixelBox};
        use crate::model::{ModelError, QueryOutput};
        let dir = tempfile::tempdir().unwrap();
        let frame = dir.path().join("frame_000.png");
        image::RgbImage::new(640, 480).save(&frame).unwrap();
        // Centred ROI: (80, 0, side 480) -> 416, s = 416/480.
        let bbox = PixelBox { x1: 104, y1: 52, x2: 208, y2: 416 };
        let hit = QueryOutput {
            object: "cup".into(),
            detect_ids: vec![],
            bbox,
            crop: crop_region(bbox, 416, 416),
            actions: vec![],
            grasp_ids: vec![],
            grasp: GraspRect::new(156.0, 208.0, 52.0, 26.0, 95.0),
            timings: Default::default(),
        };
        let mut m = FakeModel::new(vec![Ok(hit), Err(ModelError::BadOutput("no box".into()))]);
        let got = prelabel(&mut m, &frame_files(dir.path()).unwrap(), &["cup".into(), "ball".into()], RoiSpec::Centred)
            .unwrap();
        assert_eq!(m.queries, ["cup", "ball"]);
        let f = &got[0];
        assert_eq!((f.name.as_str(), f.width, f.height), ("frame_000.png", 640, 480));
        let s = 480.0 / 416.0;
        let want = [80.0 + 104.0 * s, 52.0 * s, 80.0 + 208.0 * s, 416.0 * s];
        assert!(f.found[0].bbox.iter().zip(want).all(|(a, b)| (a - b).abs() < 1e-9), "{:?}", f.found[0].bbox);
        let g = f.found[0].grasp;
        assert!((g.x - (80.0 + 156.0 * s)).abs() < 1e-9 && (g.w - 52.0 * s).abs() < 1e-9 && g.theta_deg == 95.0);
        assert_eq!(f.not_found[0].0, "ball");
        assert!(frame_files(&dir.path().join("none")).is_err());
    }
}
