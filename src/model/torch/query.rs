//! [`TorchVcot`] as a [`GraspModel`]: turn 1 detects the object's box in the working
//! image, turn 2 reads the grasp from the image and its crop, decoded by the rule chosen.

use std::time::Instant;

use image::RgbImage;
use tch::Tensor;

use super::TorchVcot;
use crate::model::decode::{self, DecodeRule, PixelBox};
use crate::model::prompt;
use crate::model::{GraspModel, Head, ModelError, QueryOutput, QueryTimings};

impl GraspModel for TorchVcot {
    fn working_size(&self) -> u32 {
        self.manifest.working_size
    }

    fn head(&self) -> Head {
        self.manifest.head
    }

    fn set_decode_rule(&mut self, rule: DecodeRule) {
        self.decode_rule = rule;
    }

    fn set_bench_fallback_box(&mut self, fallback: Option<PixelBox>) {
        self.bench_fallback_box = fallback;
    }

    fn strict_reads(&self, out: &QueryOutput) -> bool {
        let t = &self.manifest.token_ids;
        let grasp0 = t.grasp0.unwrap_or(t.loc0);
        decode::strict_reads(&out.detect_ids, t.loc0, t.loc_count)
            && decode::strict_reads(&out.grasp_ids, grasp0, t.loc_count)
    }

    fn query(&mut self, working: &RgbImage, object: &str) -> Result<QueryOutput, ModelError> {
        let _guard = tch::no_grad_guard();
        let t0 = Instant::now();
        let object = prompt::check_object(object)?;
        let size = self.manifest.working_size;
        if working.dimensions() != (size, size) {
            return Err(ModelError::BadInput(format!(
                "working image is {:?}, expected {size}x{size}",
                working.dimensions()
            )));
        }
        let mut timings = QueryTimings::default();
        let ids1 = self.prompter.detect(object)?;
        let ids2 = self.prompter.grasp(object)?;
        timings.preprocess = t0.elapsed();

        let t = Instant::now();
        let feat_w = self.encode(&[working])?;
        timings.encode_image = t.elapsed();

        let t = Instant::now();
        let detect_ids = self.greedy(&ids1, &feat_w, 4, true)?;
        timings.detect = t.elapsed();
        let tok = &self.manifest.token_ids;
        let decoded = match self.decode_rule {
            DecodeRule::Strict => decode::decode_box(&detect_ids, tok, size),
            DecodeRule::Official => decode::decode_box_official(&self.prompter.decode(&detect_ids)?, tok, size),
        };
        let bbox: PixelBox = match (decoded, self.bench_fallback_box) {
            (Ok(b), _) => b,
            (Err(_), Some(b)) => b,
            (Err(e), None) => return Err(e),
        };
        let crop = decode::crop_region(bbox, size as i64, size as i64);

        let t = Instant::now();
        let crop_img = image::imageops::crop_imm(
            working,
            crop.left as u32,
            crop.top as u32,
            (crop.right - crop.left) as u32,
            (crop.bottom - crop.top) as u32,
        )
        .to_image();
        let feat_c = self.encode(&[&crop_img])?;
        let features = Tensor::cat(&[feat_w, feat_c], 0);
        timings.encode_crop = t.elapsed();

        let t = Instant::now();
        let (actions, grasp_ids, grasp) = match self.manifest.head {
            Head::Mlp => {
                let a = self.mlp_actions(&ids2, &features)?;
                let g = decode::decode_mlp(&a, size, self.manifest.angle_bins, self.action_dtype)?;
                (a, Vec::new(), g)
            }
            Head::Lm => {
                let ids = self.greedy(&ids2, &features, 5, false)?;
                let g = match self.decode_rule {
                    DecodeRule::Strict => decode::decode_lm(&ids, tok, size)?,
                    DecodeRule::Official => decode::decode_lm_official(&self.prompter.decode(&ids)?, tok, size)?,
                };
                (Vec::new(), ids, g)
            }
        };
        timings.grasp = t.elapsed();
        timings.total = t0.elapsed();
        Ok(QueryOutput { object: object.to_string(), detect_ids, bbox, crop, actions, grasp_ids, grasp, timings })
    }
}
