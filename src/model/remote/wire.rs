//! What goes over the wire to a graspd model on Triton, and how its answer is read back: the
//! request's three inputs, Triton's raw BYTES layout, and the checks that turn an `ANSWER` into
//! the [`QueryOutput`] the local runtime would have returned. No network here (unit-tested).
//!
//! The served model (`models/triton_repo.py`, its `model.py`) takes `IMAGE` (UINT8, the working
//! image, W×W×3), `OBJECT` and `PACKAGE_ID` (BYTES, one element each) and answers `ANSWER`
//! (BYTES, one UTF-8 JSON object: the raw model outputs, the box and crop it used, its grasp).
//! graspd does not take the server's word for the numbers: it decodes the tokens itself with the
//! local runtime's own rules, and refuses an answer whose box, crop or grasp disagree with them,
//! because turn 2 ran on the server's crop: a crop graspd would not have cut means the answer is
//! not the local algorithm's.

use std::collections::HashMap;

use image::RgbImage;
use serde::Deserialize;

use super::proto::model_infer_request::{InferInputTensor, InferRequestedOutputTensor};
use super::proto::{ModelInferRequest, ModelInferResponse, ModelParameter};
use crate::grasp::GraspRect;
use crate::model::decode::{self, ActionDtype};
use crate::model::{Head, Manifest, QueryOutput, QueryTimings};

pub const INPUT_IMAGE: &str = "IMAGE";
pub const INPUT_OBJECT: &str = "OBJECT";
pub const INPUT_PACKAGE_ID: &str = "PACKAGE_ID";
pub const OUTPUT_ANSWER: &str = "ANSWER";
/// ModelConfig parameters the served model states (models/vcot/triton_repo.py writes them).
pub const PARAM_PACKAGE_ID: &str = "graspd_package_id";
pub const PARAM_MANIFEST: &str = "graspd_manifest";

/// One element of Triton's raw BYTES tensor: a u32 little-endian length, then the bytes.
pub fn bytes_element(b: &[u8]) -> Vec<u8> {
    let mut out = Vec::with_capacity(4 + b.len());
    out.extend_from_slice(&(b.len() as u32).to_le_bytes());
    out.extend_from_slice(b);
    out
}

/// The elements of a raw BYTES tensor; an error says how the buffer is malformed.
pub fn bytes_elements(raw: &[u8]) -> Result<Vec<&[u8]>, String> {
    let mut out = Vec::new();
    let mut rest = raw;
    while !rest.is_empty() {
        let Some((len, tail)) = rest.split_first_chunk::<4>() else {
            return Err(format!("a BYTES element's length is cut short ({} bytes left)", rest.len()));
        };
        let len = u32::from_le_bytes(*len) as usize;
        if tail.len() < len {
            return Err(format!("a BYTES element claims {len} bytes, {} follow", tail.len()));
        }
        out.push(&tail[..len]);
        rest = &tail[len..];
    }
    Ok(out)
}

/// What the served model states about itself in its ModelConfig.
#[derive(Debug, Clone)]
pub struct Served {
    pub package_id: String,
    pub manifest: Manifest,
    /// `max_batch_size` > 0: every input and output has a leading batch dimension.
    pub batched: bool,
}

impl Served {
    pub fn from_config(max_batch_size: i32, parameters: &HashMap<String, ModelParameter>) -> Result<Served, String> {
        let param = |k: &str| {
            parameters.get(k).map(|p| p.string_value.clone()).ok_or_else(|| {
                format!("its config has no `{k}` parameter: is it a graspd model (models/triton_repo.py)?")
            })
        };
        let package_id = param(PARAM_PACKAGE_ID)?;
        let text = param(PARAM_MANIFEST)?;
        let manifest = Manifest::parse(&text, std::path::Path::new(PARAM_MANIFEST)).map_err(|e| e.to_string())?;
        Ok(Served { package_id, manifest, batched: max_batch_size > 0 })
    }
}

/// One query as a ModelInferRequest: the working image and the object, raw, and the package id
/// the cell expects (the server refuses the request when it serves another).
pub fn infer_request(
    model_name: &str,
    id: u64,
    served: &Served,
    working: &RgbImage,
    object: &str,
    package_id: &str,
) -> ModelInferRequest {
    let (w, h) = working.dimensions();
    let lead: &[i64] = if served.batched { &[1] } else { &[] };
    let input = |name: &str, datatype: &str, dims: &[i64]| InferInputTensor {
        name: name.into(),
        datatype: datatype.into(),
        shape: lead.iter().chain(dims).copied().collect(),
        parameters: HashMap::new(),
    };
    ModelInferRequest {
        model_name: model_name.into(),
        model_version: String::new(),
        id: id.to_string(),
        parameters: HashMap::new(),
        inputs: vec![
            input(INPUT_IMAGE, "UINT8", &[h as i64, w as i64, 3]),
            input(INPUT_OBJECT, "BYTES", &[1]),
            input(INPUT_PACKAGE_ID, "BYTES", &[1]),
        ],
        outputs: vec![InferRequestedOutputTensor { name: OUTPUT_ANSWER.into(), parameters: HashMap::new() }],
        raw_input_contents: vec![
            working.as_raw().clone(),
            bytes_element(object.as_bytes()),
            bytes_element(package_id.as_bytes()),
        ],
    }
}

#[derive(Debug, Clone, Deserialize)]
pub struct Answer {
    pub package_id: String,
    pub head: Head,
    pub detect_ids: Vec<i64>,
    pub bbox: Option<[i64; 4]>,
    pub crop: Option<[i64; 4]>,
    #[serde(default)]
    pub actions: Vec<f32>,
    #[serde(default)]
    pub grasp_ids: Vec<i64>,
    pub grasp: Option<AnswerGrasp>,
    pub error: Option<AnswerError>,
    #[serde(default)]
    pub timings_ms: HashMap<String, f64>,
}

#[derive(Debug, Clone, Deserialize)]
pub struct AnswerGrasp {
    pub x: f64,
    pub y: f64,
    pub w: f64,
    pub h: f64,
    pub theta_deg: f64,
}

#[derive(Debug, Clone, Deserialize)]
pub struct AnswerError {
    /// `box_decode` (turn 1 gave no box) or `bad_output` (turn 2 gave no grasp).
    pub kind: String,
    pub message: String,
}

/// Why an answer was not taken: the server's fault (a malformed answer), or the model's
/// (no box, no grasp: what the local runtime would also have refused).
#[derive(Debug)]
pub enum Refusal {
    Malformed(String),
    Model(crate::model::ModelError),
}

/// The one `ANSWER` element of a response, parsed.
pub fn read_answer(resp: &ModelInferResponse, max_bytes: usize) -> Result<Answer, String> {
    let Some(i) = resp.outputs.iter().position(|o| o.name == OUTPUT_ANSWER) else {
        let names: Vec<&str> = resp.outputs.iter().map(|o| o.name.as_str()).collect();
        return Err(format!("the response has no {OUTPUT_ANSWER} output (outputs: {names:?})"));
    };
    if resp.outputs[i].datatype != "BYTES" {
        return Err(format!("{OUTPUT_ANSWER} is {}, expected BYTES", resp.outputs[i].datatype));
    }
    let raw = resp.raw_output_contents.get(i).ok_or_else(|| {
        format!(
            "{OUTPUT_ANSWER} has no raw contents ({} for {} outputs)",
            resp.raw_output_contents.len(),
            resp.outputs.len()
        )
    })?;
    let elems = bytes_elements(raw)?;
    let [text] = elems.as_slice() else {
        return Err(format!("{OUTPUT_ANSWER} holds {} elements, expected 1", elems.len()));
    };
    if text.len() > max_bytes {
        return Err(format!("{OUTPUT_ANSWER} is {} bytes, more than the {max_bytes} an answer may take", text.len()));
    }
    serde_json::from_slice(text).map_err(|e| format!("{OUTPUT_ANSWER} is not a graspd answer: {e}"))
}

/// The answer as the local runtime's [`QueryOutput`], decoded with graspd's own (strict) rules and
/// checked against what the server says it did.
pub fn to_output(
    answer: Answer,
    served: &Served,
    object: &str,
    total: std::time::Duration,
) -> Result<QueryOutput, Refusal> {
    let m = &served.manifest;
    let bad = |s: String| Err(Refusal::Malformed(s));
    if answer.package_id != served.package_id {
        return bad(format!("answered for package {}, the model serves {}", answer.package_id, served.package_id));
    }
    if answer.head != m.head {
        return bad(format!("answered with a {:?} head, the package has a {:?} head", answer.head, m.head));
    }
    let size = m.working_size;
    let said = |kind: &str| answer.error.as_ref().is_some_and(|e| e.kind == kind);
    let bbox = match decode::decode_box(&answer.detect_ids, &m.token_ids, size) {
        Ok(b) => b,
        // The server's own rule may have read these tokens; graspd's strict one does not.
        Err(e) => return Err(Refusal::Model(e)),
    };
    if said("box_decode") {
        return bad(format!("said turn 1 gave no box, but its tokens {:?} read as {bbox:?}", answer.detect_ids));
    }
    if answer.bbox != Some([bbox.x1, bbox.y1, bbox.x2, bbox.y2]) {
        return bad(format!(
            "its box {:?} is not what its tokens {:?} read as, {bbox:?}",
            answer.bbox, answer.detect_ids
        ));
    }
    let crop = decode::crop_region(bbox, size as i64, size as i64);
    if answer.crop != Some([crop.left, crop.top, crop.right, crop.bottom]) {
        return bad(format!("turn 2 ran on crop {:?}; graspd cuts {crop:?} from that box", answer.crop));
    }
    let grasp = match m.head {
        Head::Mlp => {
            let dtype = ActionDtype::from_manifest(&m.dtype).map_err(Refusal::Model)?;
            decode::decode_mlp(&answer.actions, size, m.angle_bins, dtype)
        }
        Head::Lm => decode::decode_lm(&answer.grasp_ids, &m.token_ids, size),
    };
    let grasp = match grasp {
        Ok(g) => g,
        Err(e) => return Err(Refusal::Model(e)),
    };
    if said("bad_output") {
        return bad(format!("said turn 2 gave no grasp, but its outputs read as {grasp:?}"));
    }
    match &answer.grasp {
        Some(g) if same_grasp(g, &grasp) => {}
        other => return bad(format!("its grasp {other:?} is not what its outputs read as, {grasp:?}")),
    }
    let ms =
        |k: &str| std::time::Duration::from_secs_f64(answer.timings_ms.get(k).copied().unwrap_or(0.0).max(0.0) / 1e3);
    let timings = QueryTimings {
        preprocess: Default::default(),
        encode_image: ms("encode_image"),
        detect: ms("detect"),
        encode_crop: ms("encode_crop"),
        grasp: ms("grasp"),
        total,
    };
    let (actions, grasp_ids) = match m.head {
        Head::Mlp => (answer.actions, Vec::new()),
        Head::Lm => (Vec::new(), answer.grasp_ids),
    };
    Ok(QueryOutput {
        object: object.into(),
        detect_ids: answer.detect_ids,
        bbox,
        crop,
        actions,
        grasp_ids,
        grasp,
        timings,
    })
}

/// The server's pixels are integers; its angle went through a float64 (LM) or the package's
/// dtype (MLP), as graspd's: equal to far below a thousandth of a degree.
fn same_grasp(g: &AnswerGrasp, ours: &GraspRect) -> bool {
    g.x == ours.x && g.y == ours.y && g.w == ours.w && g.h == ours.h && (g.theta_deg - ours.theta_deg).abs() < 1e-6
}

#[cfg(test)]
mod tests {
    use super::*;

    const MANIFEST: &str = r#"{"format_version": 3, "head": "lm", "hidden_size": 8, "vocab_size": 2240,
        "num_layers": 1, "num_kv_heads": 1, "head_dim": 8, "image_tokens": 64, "image_size": 224,
        "working_size": 416, "num_action_tokens": 22, "angle_bins": 18,
        "token_ids": {"pad": 0, "eos": 1, "bos": 2, "newline": 4, "image": 2176, "action": 2177, "loc0": 1024, "loc_count": 1024},
        "mask": "prefix_bidirectional", "dtype": "fp32", "image_mean": [0.5, 0.5, 0.5], "image_std": [0.5, 0.5, 0.5],
        "files": {"encode_images": "e.pt", "embed_tokens": "t.pt", "decoder": "d.pt", "tokenizer": "tokenizer.json"}}"#;

    fn served() -> Served {
        let mut p = HashMap::new();
        p.insert(PARAM_PACKAGE_ID.to_string(), ModelParameter { string_value: "abc".into() });
        p.insert(PARAM_MANIFEST.to_string(), ModelParameter { string_value: MANIFEST.into() });
        Served::from_config(8, &p).expect("the test manifest parses")
    }

    /// A self-consistent LM answer: box from locs (100,100,300,300), its crop, grasp from 5 locs.
    fn answer() -> Answer {
        let loc = |n: i64| 1024 + n;
        let px = |n: i64| (n as f64 / 1023.0 * 416.0) as i64;
        let b = decode::PixelBox { x1: px(100), y1: px(100), x2: px(300), y2: px(300) };
        let c = decode::crop_region(b, 416, 416);
        let g = [512, 256, 100, 50, 512];
        Answer {
            package_id: "abc".into(),
            head: Head::Lm,
            detect_ids: vec![loc(100), loc(100), loc(300), loc(300)],
            bbox: Some([b.x1, b.y1, b.x2, b.y2]),
            crop: Some([c.left, c.top, c.right, c.bottom]),
            actions: vec![],
            grasp_ids: g.iter().map(|&n| loc(n)).collect(),
            grasp: Some(AnswerGrasp {
                x: px(g[0]) as f64,
                y: px(g[1]) as f64,
                w: px(g[2]) as f64,
                h: px(g[3]) as f64,
                theta_deg: g[4] as f64 / 1023.0 * 180.0,
            }),
            error: None,
            timings_ms: HashMap::new(),
        }
    }

    #[test]
    fn bytes_elements_round_trip_and_refuse_a_cut_buffer() {
        let mut raw = bytes_element(b"cup");
        raw.extend(bytes_element(b""));
        assert_eq!(bytes_elements(&raw).unwrap(), vec![&b"cup"[..], &b""[..]]);
        assert!(bytes_elements(&raw[..5]).unwrap_err().contains("claims 3 bytes"));
        assert!(bytes_elements(&[1, 0]).unwrap_err().contains("cut short"));
    }

    #[test]
    fn a_consistent_answer_is_the_local_output() {
        let out = to_output(answer(), &served(), "cup", Default::default()).map_err(|e| format!("{e:?}")).unwrap();
        assert_eq!(out.detect_ids.len(), 4);
        assert_eq!(out.grasp.w, (100.0f64 / 1023.0 * 416.0).trunc());
    }

    #[test]
    fn an_answer_that_disagrees_with_its_tokens_is_refused() {
        let s = served();
        let mut a = answer();
        a.crop = Some([0, 0, 100, 100]);
        assert!(
            matches!(to_output(a, &s, "cup", Default::default()), Err(Refusal::Malformed(m)) if m.contains("crop"))
        );
        let mut a = answer();
        a.grasp.as_mut().unwrap().x += 1.0;
        assert!(
            matches!(to_output(a, &s, "cup", Default::default()), Err(Refusal::Malformed(m)) if m.contains("grasp"))
        );
        let mut a = answer();
        a.package_id = "other".into();
        assert!(
            matches!(to_output(a, &s, "cup", Default::default()), Err(Refusal::Malformed(m)) if m.contains("package"))
        );
    }

    #[test]
    fn no_box_is_the_models_refusal_as_locally() {
        let mut a = answer();
        a.detect_ids = vec![1];
        a.bbox = None;
        a.crop = None;
        a.error = Some(AnswerError { kind: "box_decode".into(), message: "no 4 numbers".into() });
        assert!(matches!(
            to_output(a, &served(), "cup", Default::default()),
            Err(Refusal::Model(crate::model::ModelError::BoxDecode(_)))
        ));
    }

    #[test]
    fn the_request_carries_the_batch_dimension_the_model_declares() {
        let s = served();
        let img = RgbImage::new(416, 416);
        let r = infer_request("m", 7, &s, &img, "cup", "abc");
        assert_eq!(r.inputs[0].shape, vec![1, 416, 416, 3]);
        assert_eq!(r.raw_input_contents[0].len(), 416 * 416 * 3);
        assert_eq!(bytes_elements(&r.raw_input_contents[1]).unwrap(), vec![&b"cup"[..]]);
        let unbatched = Served { batched: false, ..s };
        assert_eq!(infer_request("m", 7, &unbatched, &img, "cup", "abc").inputs[1].shape, vec![1]);
    }
}
