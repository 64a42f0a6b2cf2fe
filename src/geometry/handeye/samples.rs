//! The samples file: one [`SampleRecord`] per sample (robot pose and target pose, each in
//! one of two forms), as a `{"samples": [...]}` document or JSON Lines, with errors that
//! name the line, the column and the field.

use nalgebra::{Rotation3, Vector3};
use serde::{Deserialize, Serialize};

use super::HandEyeSample;
use crate::geometry::frames::{KortexPose, Pose};

/// One record of the samples file.
///
/// Robot pose: `base_T_gripper` (4×4 row-major, metres) **or** `robot_pose` (Kortex
/// units: metres and degrees, extrinsic XYZ). Target pose in the camera: `cam_T_target`
/// (4×4, metres) **or** `target_rvec` (Rodrigues, radians) + `target_tvec_m` (metres) as
/// solvePnP gives them — convert a board measured in millimetres first.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SampleRecord {
    #[serde(rename = "base_T_gripper", default, skip_serializing_if = "Option::is_none")]
    pub base_t_gripper: Option<[[f64; 4]; 4]>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub robot_pose: Option<KortexPose>,
    #[serde(rename = "cam_T_target", default, skip_serializing_if = "Option::is_none")]
    pub cam_t_target: Option<[[f64; 4]; 4]>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub target_rvec: Option<[f64; 3]>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub target_tvec_m: Option<[f64; 3]>,
    /// Free text the collector may record (image file name, …); ignored by the solver.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub note: Option<String>,
}

impl SampleRecord {
    pub fn to_sample(&self) -> Result<HandEyeSample, String> {
        let base_t_gripper = match (&self.base_t_gripper, &self.robot_pose) {
            (Some(m), None) => Pose::from_rows(m).map_err(|e| format!("base_T_gripper: {e}"))?,
            (None, Some(k)) => k.to_pose().map_err(|e| format!("robot_pose: {e}"))?,
            _ => return Err("give exactly one of base_T_gripper or robot_pose".into()),
        };
        let cam_t_target = match (&self.cam_t_target, &self.target_rvec, &self.target_tvec_m) {
            (Some(m), None, None) => Pose::from_rows(m).map_err(|e| format!("cam_T_target: {e}"))?,
            (None, Some(r), Some(t)) => {
                if r.iter().chain(t).any(|v| !v.is_finite()) {
                    return Err("target_rvec/target_tvec_m has a non-finite value".into());
                }
                Pose::from_parts(Rotation3::from_scaled_axis(Vector3::from(*r)), Vector3::from(*t))
            }
            _ => return Err("give exactly one of cam_T_target or target_rvec + target_tvec_m".into()),
        };
        Ok(HandEyeSample { base_t_gripper, cam_t_target })
    }
}

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct SamplesDoc {
    samples: Vec<SampleRecord>,
}

/// Parses a samples file: a JSON document `{"samples": [record, …]}` or JSON Lines (one
/// record per line; blank lines skipped).
pub fn parse_samples(text: &str) -> Result<Vec<HandEyeSample>, String> {
    // The form is told by the first key, not by whether the whole text parses: a document
    // with one bad value must be reported as that value, not as a JSON Lines record with an
    // unknown field `samples`.
    let records: Vec<(usize, SampleRecord)> = if is_samples_doc(text) {
        let doc: SamplesDoc = parse_json(text, 0)?;
        doc.samples.into_iter().enumerate().collect()
    } else {
        let mut out = Vec::new();
        for (ln, line) in text.lines().enumerate() {
            if line.trim().is_empty() {
                continue;
            }
            out.push((ln, parse_json(line, ln)?));
        }
        out
    };
    records
        .iter()
        .enumerate()
        .map(|(k, (ln, r))| r.to_sample().map_err(|e| format!("sample {k} (line/index {}): {e}", ln + 1)))
        .collect()
}

/// Whether `text` is the `{"samples": [...]}` document form (its first key is `samples`).
fn is_samples_doc(text: &str) -> bool {
    text.trim_start().strip_prefix('{').is_some_and(|rest| rest.trim_start().starts_with("\"samples\""))
}

/// Parses JSON whose first line is line `first_line + 1` of the file; an error names the
/// line, the column, the field (`samples[3].cam_T_target[0][2]`) and, for the non-finite
/// literals JSON does not have (`NaN`, `Infinity`), what is wrong with them.
fn parse_json<T: serde::de::DeserializeOwned>(text: &str, first_line: usize) -> Result<T, String> {
    let mut de = serde_json::Deserializer::from_str(text);
    let value = serde_path_to_error::deserialize(&mut de)
        .map_err(|e| (e.path().to_string(), e.into_inner()))
        .and_then(|v| de.end().map(|_| v).map_err(|e| (String::new(), e)));
    value.map_err(|(path, inner)| {
        let (line, col) = (inner.line() + first_line, inner.column());
        let at = text.lines().nth(inner.line().saturating_sub(1)).map(|l| l.chars().skip(col.saturating_sub(1)).collect::<String>()).unwrap_or_default();
        let field = if path.is_empty() || path == "." { String::new() } else { format!(" `{path}`") };
        let literal = ["NaN", "-NaN", "Infinity", "-Infinity", "inf", "-inf", "nan"].into_iter().find(|l| at.starts_with(l));
        match literal {
            Some(l) => format!("line {line} column {col}:{field} is `{l}`: every value of a sample must be a finite number (JSON has no NaN or Infinity)"),
            None => format!("line {line} column {col}:{field} {inner}"),
        }
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn samples_file_both_forms() {
        let jsonl = concat!(
            "{\"robot_pose\":{\"x\":0.4,\"y\":0.0,\"z\":0.3,\"theta_x\":180,\"theta_y\":0,\"theta_z\":90},\"target_rvec\":[0,0,0.1],\"target_tvec_m\":[0,0,0.4]}\n",
            "\n",
            "{\"base_T_gripper\":[[1,0,0,0],[0,1,0,0],[0,0,1,0],[0,0,0,1]],\"cam_T_target\":[[1,0,0,0],[0,1,0,0],[0,0,1,0.5],[0,0,0,1]],\"note\":\"img_0001.png\"}\n"
        );
        let s = parse_samples(jsonl).unwrap();
        assert_eq!(s.len(), 2);
        assert!((s[0].cam_t_target.translation().z - 0.4).abs() < 1e-15);
        let doc = "{\"samples\":[{\"base_T_gripper\":[[1,0,0,0],[0,1,0,0],[0,0,1,0],[0,0,0,1]],\"cam_T_target\":[[1,0,0,0],[0,1,0,0],[0,0,1,0.5],[0,0,0,1]]}]}";
        assert_eq!(parse_samples(doc).unwrap().len(), 1);
        let e = parse_samples("{\"robot_pose\":{\"x\":0,\"y\":0,\"z\":0,\"theta_x\":0,\"theta_y\":0,\"theta_z\":0}}\n")
            .unwrap_err();
        assert!(e.contains("cam_T_target"), "{e}");
        let e = parse_samples("{\"bogus\":1}\n").unwrap_err();
        assert!(e.contains("line 1"), "{e}");
    }

    /// Issue 15 item 11: a `NaN` literal is reported as what it is, where it is, in both
    /// forms (the document form used to say "unknown field `samples`").
    #[test]
    fn non_finite_literals_are_named_with_field_and_line() {
        let doc = "{\"samples\":[{\"base_T_gripper\":[[1,0,0,0],[0,1,0,0],[0,0,1,0],[0,0,0,1]],\"cam_T_target\":[[1,0,0,NaN],[0,1,0,0],[0,0,1,0.5],[0,0,0,1]]}]}";
        let e = parse_samples(doc).unwrap_err();
        assert!(!e.contains("unknown field"), "{e}");
        assert!(e.contains("line 1") && e.contains("`NaN`") && e.contains("samples[0].cam_T_target[0][3]"), "{e}");
        let pretty = "{\n  \"samples\": [\n    {\"robot_pose\": {\"x\": Infinity, \"y\": 0, \"z\": 0, \"theta_x\": 0, \"theta_y\": 0, \"theta_z\": 0}}\n  ]\n}\n";
        let e = parse_samples(pretty).unwrap_err();
        assert!(e.contains("line 3") && e.contains("`Infinity`") && e.contains("samples[0].robot_pose.x"), "{e}");
        let jsonl = "\n{\"robot_pose\":{\"x\":0.4,\"y\":NaN,\"z\":0.3,\"theta_x\":180,\"theta_y\":0,\"theta_z\":90},\"target_rvec\":[0,0,0.1],\"target_tvec_m\":[0,0,0.4]}\n";
        let e = parse_samples(jsonl).unwrap_err();
        assert!(e.contains("line 2") && e.contains("`NaN`") && e.contains("robot_pose.y"), "{e}");
    }
}
