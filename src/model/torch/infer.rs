//! The steps of a query on tensors: SigLIP features, token embeddings with the `<image>`
//! rows merged in, the prompt's attention bias, one decoder step through `next_token`,
//! greedy decoding with a KV cache, and the MLP head's actions.

use std::time::Instant;

use image::RgbImage;
use tch::{Device, IValue, Kind, Tensor};

use super::message::torch_err;
use super::TorchVcot;
use crate::model::{preprocess, MaskConvention, ModelError};

/// Additive mask value for blocked positions (softmax weight exactly 0).
const BLOCKED: f64 = -1e30;

impl TorchVcot {
    /// SigLIP features of the given images, `[n·image_tokens, D]`.
    pub(super) fn encode(&self, images: &[&RgbImage]) -> Result<Tensor, ModelError> {
        let s = self.manifest.image_size;
        let mut px = Vec::with_capacity(images.len() * 3 * (s * s) as usize);
        for img in images {
            px.extend(preprocess::siglip_pixels(img, s, self.manifest.image_mean, self.manifest.image_std));
        }
        let x = Tensor::from_slice(&px).view([images.len() as i64, 3, s as i64, s as i64]).to_device(self.device);
        let f = self.encode_images.forward_ts(&[x]).map_err(torch_err)?;
        let expect = [images.len() as i64, self.manifest.image_tokens as i64, self.manifest.hidden_size as i64];
        if f.size() != expect {
            return Err(ModelError::BadOutput(format!("encode_images gave {:?}, expected {expect:?}", f.size())));
        }
        Ok(f.view([-1, self.manifest.hidden_size as i64]))
    }

    /// The embedding module on token ids `[1, T]` (with the mapped rows for int8 packages).
    pub(super) fn embed_ids(&self, ids: Tensor) -> Result<Tensor, tch::TchError> {
        match &self.embed_rows {
            Some(rows) => self.embed_tokens.forward_ts(&[ids, rows.shallow_clone()]),
            None => self.embed_tokens.forward_ts(&[ids]),
        }
    }

    /// Token embeddings with the `<image>` rows replaced by image features, in order.
    fn embed(&self, ids: &[i64], features: Option<&Tensor>) -> Result<Tensor, ModelError> {
        let t = Tensor::from_slice(ids).view([1, -1]).to_device(self.device);
        let mut e = self.embed_ids(t).map_err(torch_err)?;
        let image_pos: Vec<i64> = ids
            .iter()
            .enumerate()
            .filter(|(_, &id)| id == self.manifest.token_ids.image)
            .map(|(i, _)| i as i64)
            .collect();
        if let Some(f) = features {
            if f.size()[0] != image_pos.len() as i64 {
                return Err(ModelError::BadInput(format!(
                    "{} image features for {} <image> tokens",
                    f.size()[0],
                    image_pos.len()
                )));
            }
            let index = Tensor::from_slice(&image_pos).to_device(self.device);
            e = e.index_copy(1, &index, &f.unsqueeze(0));
        }
        Ok(e)
    }

    /// Additive attention bias for a prompt of `t` tokens, or None where every query sees every
    /// key (a prefix-bidirectional prompt): the package's `*_visible` methods then run without
    /// one. A single decode step always sees its whole past.
    fn prompt_bias(&self, t: i64) -> Option<Tensor> {
        match self.manifest.mask {
            MaskConvention::PrefixBidirectional => None,
            // Query i may not see keys after itself.
            MaskConvention::Causal => {
                let blocked = Tensor::ones([t, t], (Kind::Float, self.device)).triu(1) * BLOCKED;
                Some(blocked.view([1, 1, t, t]))
            }
        }
    }

    pub(super) fn positions(&self, from: i64, n: i64) -> Tensor {
        Tensor::arange_start(from, from + n, (Kind::Int64, self.device)).view([1, n])
    }

    /// One decoder call through `next_token`: the greedy token comes back as an id (the package
    /// screens the fp32 head exactly), so no 257216-float logits vector crosses the boundary.
    fn decoder_step(
        &self,
        embeds: Tensor,
        pos: Tensor,
        bias: Option<Tensor>,
        k: Tensor,
        v: Tensor,
    ) -> Result<(i64, Tensor, Tensor), ModelError> {
        let t = Instant::now();
        let out = match bias {
            Some(bias) => self.decoder.method_is("next_token", &[embeds, pos, bias, k, v].map(IValue::Tensor)),
            None => self.decoder.method_is("next_token_visible", &[embeds, pos, k, v].map(IValue::Tensor)),
        }
        .map_err(torch_err)?;
        let IValue::Tuple(mut parts) = out else {
            return Err(ModelError::BadOutput("decoder.next_token did not return a tuple".into()));
        };
        if parts.len() != 3 {
            return Err(ModelError::BadOutput(format!(
                "decoder.next_token returned {} values, expected 3",
                parts.len()
            )));
        }
        let (Some(IValue::Tensor(v)), Some(IValue::Tensor(k)), Some(IValue::Tensor(tok))) =
            (parts.pop(), parts.pop(), parts.pop())
        else {
            return Err(ModelError::BadOutput("decoder.next_token returned non-tensors".into()));
        };
        if tok.size() != [2] {
            return Err(ModelError::BadOutput(format!(
                "decoder.next_token gave a token tensor of shape {:?}",
                tok.size()
            )));
        }
        let next = tok.int64_value(&[0]);
        log::trace!("next token {next} ({} candidate head rows, {:.2?})", tok.int64_value(&[1]), t.elapsed());
        if next < 0 || next >= self.manifest.vocab_size as i64 {
            return Err(ModelError::BadOutput(if next == -1 {
                "the decoder produced non-finite values (NaN or infinity)".to_string()
            } else {
                format!("decoder.next_token gave token {next}, outside the vocabulary")
            }));
        }
        Ok((next, k, v))
    }

    /// Greedy decoding of up to `n` tokens with a KV cache (HF `generate` with
    /// `do_sample=False`): stops early at `<eos>`, which is kept in the result.
    /// `box_or_eos` (turn 1): a first `<eos>` stands only if it outweighs every `<loc>` token
    /// together ([`Self::box_or_eos`]).
    pub(super) fn greedy(
        &self,
        ids: &[i64],
        features: &Tensor,
        n: usize,
        box_or_eos: bool,
    ) -> Result<Vec<i64>, ModelError> {
        let m = &self.manifest;
        let l = ids.len() as i64;
        let empty = Tensor::zeros(
            [m.num_layers as i64, 1, m.num_kv_heads as i64, 0, m.head_dim as i64],
            (Kind::Float, self.device),
        );
        let embeds = self.embed(ids, Some(features))?;
        let (mut tok, mut k, mut v) = self.decoder_step(
            embeds.shallow_clone(),
            self.positions(1, l),
            self.prompt_bias(l),
            empty.shallow_clone(),
            empty.shallow_clone(),
        )?;
        if box_or_eos && tok == m.token_ids.eos {
            (tok, k, v) = self.box_or_eos(embeds, l, empty)?;
        }
        let mut out = vec![tok];
        while out.len() < n && tok != m.token_ids.eos {
            let e = self.embed(&[tok], None)?;
            // PaliGemma positions are 1-based: the first fed-back token is at L + 1.
            let pos = self.positions(l + out.len() as i64, 1);
            (tok, k, v) = self.decoder_step(e, pos, None, k, v)?;
            out.push(tok);
        }
        Ok(out)
    }

    /// Turn 1's first step again, through the package's full head (`forward`), when greedy
    /// answered `<eos>` ("not in view", which models trained with absent-object prompts say):
    /// a box's first `<loc>` is spread over neighbouring bins, so the single likeliest bin can
    /// lose to `<eos>` while a box is the likelier answer. The total probability decides, all
    /// `<loc>` tokens against `<eos>`, as `box_or_eos_token` in models/vcot/common.py does; a
    /// box then starts with the likeliest `<loc>` (first on ties). Costs one more prompt pass,
    /// on this path only.
    fn box_or_eos(&self, embeds: Tensor, l: i64, empty: Tensor) -> Result<(i64, Tensor, Tensor), ModelError> {
        let tok = &self.manifest.token_ids;
        let bias = self.prompt_bias(l).unwrap_or_else(|| Tensor::zeros([1, 1, l, l], (Kind::Float, self.device)));
        let out = self
            .decoder
            .method_is(
                "forward",
                &[embeds, self.positions(1, l), bias, empty.shallow_clone(), empty].map(IValue::Tensor),
            )
            .map_err(torch_err)?;
        let IValue::Tuple(mut parts) = out else {
            return Err(ModelError::BadOutput("decoder.forward did not return a tuple".into()));
        };
        let (Some(IValue::Tensor(v)), Some(IValue::Tensor(k)), Some(IValue::Tensor(logits)), None) =
            (parts.pop(), parts.pop(), parts.pop(), parts.pop())
        else {
            return Err(ModelError::BadOutput("decoder.forward did not return (logits, k, v)".into()));
        };
        Ok((box_or_eos_choice(&logits, tok), k, v))
    }

    pub(super) fn mlp_actions(&self, ids: &[i64], features: &Tensor) -> Result<Vec<f32>, ModelError> {
        let l = ids.len() as i64;
        let action_pos: Vec<i64> = ids
            .iter()
            .enumerate()
            .filter(|(_, &id)| id == self.manifest.token_ids.action)
            .map(|(i, _)| i as i64)
            .collect();
        let embeds = self.embed(ids, Some(features))?;
        let index = Tensor::from_slice(&action_pos).to_device(self.device);
        let pos = self.positions(1, l);
        let out = match self.prompt_bias(l) {
            Some(bias) => self.decoder.method_is("grasp", &[embeds, pos, bias, index].map(IValue::Tensor)),
            None => self.decoder.method_is("grasp_visible", &[embeds, pos, index].map(IValue::Tensor)),
        };
        let a = match out.map_err(|e| {
            ModelError::Package(format!("decoder.pt has no usable `grasp`/`grasp_visible` method (MLP head): {e}"))
        })? {
            IValue::Tensor(t) => t,
            other => return Err(ModelError::BadOutput(format!("decoder.grasp returned {other:?}"))),
        };
        let a = a.to_device(Device::Cpu).to_kind(Kind::Float).flatten(0, -1);
        Vec::<f32>::try_from(&a).map_err(torch_err)
    }
}

/// `<eos>` or the likeliest `<loc>` (first on ties), whichever side has more probability in
/// total: the rule of [`TorchVcot::box_or_eos`] on one step's logits (any shape of V values).
fn box_or_eos_choice(logits: &Tensor, tok: &crate::model::TokenIds) -> i64 {
    let logits = logits.to_device(Device::Cpu).to_kind(Kind::Double).flatten(0, -1);
    let p = logits.softmax(0, Kind::Double);
    let locs = p.narrow(0, tok.loc0, tok.loc_count).sum(Kind::Double).double_value(&[]);
    if locs > p.double_value(&[tok.eos]) {
        tok.loc0 + logits.narrow(0, tok.loc0, tok.loc_count).argmax(0, false).int64_value(&[])
    } else {
        tok.eos
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::model::TokenIds;

    #[test]
    fn a_box_wins_over_eos_by_its_total_probability() {
        // The same cases as models/tests: `<eos>` at logit 2 against 20 `<loc>` tokens.
        let tok = TokenIds {
            pad: 0,
            eos: 1,
            bos: 2,
            newline: 3,
            image: 38,
            action: 39,
            loc0: 10,
            loc_count: 20,
            grasp0: None,
        };
        let mut v = vec![-10.0f32; 40];
        v[1] = 2.0;
        for x in &mut v[10..30] {
            *x = 0.5; // 20 e^0.5 = 33.0 > e^2 = 7.39: a box, its first (tied) `<loc>`
        }
        assert_eq!(box_or_eos_choice(&Tensor::from_slice(&v), &tok), 10);
        v[17] = 0.6;
        assert_eq!(box_or_eos_choice(&Tensor::from_slice(&v).view([1, 40]), &tok), 17);
        for x in &mut v[10..30] {
            *x = -1.0; // 20 e^-1 = 7.36 < 7.39: no box
        }
        assert_eq!(box_or_eos_choice(&Tensor::from_slice(&v), &tok), 1);
    }
}
