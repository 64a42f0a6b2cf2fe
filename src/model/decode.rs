//! The model's outputs turned into boxes and grasps, exactly as VCoT-Grasp's
//! reference code does it (truncations, orderings and the dtype of each product
//! included), plus the zoom-in crop rule. Pure functions: all of them are
//! unit-tested against the worked examples of docs/spec/vcot-inference.md.
//!
//! Two rules read the generated tokens. [`DecodeRule::Strict`] (the robot's, and
//! the default) takes only `<loc>` tokens (`<pos>` for an `LM_new` grasp) and
//! refuses anything else. [`DecodeRule::Official`] is the official code's
//! `parse_token_str`: every run of digits in the decoded text counts, so
//! `<seg089><seg089><loc0370><loc0370>` is the box (89, 89, 370, 370); it exists so
//! that `graspd eval --decode official` reproduces published numbers.

use serde::Serialize;

use super::{ModelError, TokenIds};
use crate::grasp::GraspRect;

/// An axis-aligned box in working-image pixels, PIL style: (x1, y1) inclusive.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
pub struct PixelBox {
    pub x1: i64,
    pub y1: i64,
    pub x2: i64,
    pub y2: i64,
}

impl PixelBox {
    /// Intersection over union with `other`, ends exclusive as this type's boxes are (0 when
    /// either box is empty). `eval::run::box_iou` scores against label extents, which are
    /// inclusive.
    pub fn iou(&self, other: &PixelBox) -> f64 {
        let area = |b: &PixelBox| ((b.x2 - b.x1).max(0) * (b.y2 - b.y1).max(0)) as f64;
        let (w, h) = (
            (self.x2.min(other.x2) - self.x1.max(other.x1)).max(0),
            (self.y2.min(other.y2) - self.y1.max(other.y1)).max(0),
        );
        let inter = (w * h) as f64;
        let union = area(self) + area(other) - inter;
        if union > 0.0 {
            inter / union
        } else {
            0.0
        }
    }

    /// The midpoint of the corners: where a grasp "at the box" lies (the kind check's windows).
    pub fn centre(&self) -> (f64, f64) {
        ((self.x1 + self.x2) as f64 / 2.0, (self.y1 + self.y2) as f64 / 2.0)
    }

    /// The same box moved by (dx, dy) pixels, rounded.
    pub fn shifted(&self, dx: f64, dy: f64) -> PixelBox {
        let (dx, dy) = (dx.round() as i64, dy.round() as i64);
        PixelBox { x1: self.x1 + dx, y1: self.y1 + dy, x2: self.x2 + dx, y2: self.y2 + dy }
    }
}

/// A square crop region (left, top inclusive; right, bottom exclusive).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
pub struct CropRegion {
    pub left: i64,
    pub top: i64,
    pub right: i64,
    pub bottom: i64,
}

/// How generated tokens become numbers (see the module comment).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize)]
#[serde(rename_all = "lowercase")]
pub enum DecodeRule {
    #[default]
    Strict,
    Official,
}

impl std::str::FromStr for DecodeRule {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, String> {
        match s {
            "strict" => Ok(DecodeRule::Strict),
            "official" => Ok(DecodeRule::Official),
            other => Err(format!("decode rule `{other}`: expected strict or official")),
        }
    }
}

/// The official `parse_token_str`: `[int(s) for s in re.findall(r"\d+", text)]`. (Python's `\d`
/// also matches non-ASCII decimal digits; Gemma's pieces that hold those are not numbers a
/// box could come from, and here they end a run. A run past i64 saturates.)
pub fn digit_runs(text: &str) -> Vec<i64> {
    let mut out = Vec::new();
    let mut cur: Option<i64> = None;
    for c in text.chars() {
        match c.to_digit(10).filter(|_| c.is_ascii_digit()) {
            Some(d) => cur = Some(cur.unwrap_or(0).saturating_mul(10).saturating_add(d as i64)),
            None => out.extend(cur.take()),
        }
    }
    out.extend(cur);
    out
}

fn token_values(ids: &[i64], first: i64, count: i64, what: &str, want: usize) -> Result<Vec<i64>, String> {
    if ids.len() != want {
        return Err(format!("expected {want} tokens, got {} ({ids:?})", ids.len()));
    }
    ids.iter()
        .map(|&id| {
            let n = id - first;
            if (0..count).contains(&n) {
                Ok(n)
            } else {
                Err(format!("token {id} is not a {what} token (in {ids:?})"))
            }
        })
        .collect()
}

fn loc_values(ids: &[i64], tok: &TokenIds, want: usize) -> Result<Vec<i64>, String> {
    token_values(ids, tok.loc0, tok.loc_count, "<loc>", want)
}

/// Whether the strict rule reads these as `<loc>` numbers (4 box or 5 grasp tokens, all in the
/// token set): where it does, both rules give the same numbers.
pub fn strict_reads(ids: &[i64], first: i64, count: i64) -> bool {
    ids.iter().all(|&id| (first..first + count).contains(&id))
}

/// Turn-1 output: 4 `<loc>` ids in PaliGemma order (y1, x1, y2, x2) → a box in W.
/// Strict: y2 > y1 and x2 > x1 on the raw numbers; pixel = int(n/1023 · size).
pub fn decode_box(ids: &[i64], tok: &TokenIds, size: u32) -> Result<PixelBox, ModelError> {
    if ids.first() == Some(&tok.eos) {
        // A model trained with absent-object prompts (train.py --absent-ratio) answers so.
        return Err(ModelError::BoxDecode("the model answered that the named object is not in view (<eos>)".into()));
    }
    let n = loc_values(ids, tok, 4).map_err(ModelError::BoxDecode)?;
    box_of(&n, tok, size)
}

/// The official rule on turn 1: the digit runs of the decoded text, exactly 4 of them
/// (`str_to_bbox`), then as [`decode_box`].
pub fn decode_box_official(text: &str, tok: &TokenIds, size: u32) -> Result<PixelBox, ModelError> {
    let n = digit_runs(text);
    if n.len() != 4 {
        return Err(ModelError::BoxDecode(format!("official rule: {} numbers in {text:?}, expected 4", n.len())));
    }
    // Digits of any piece count (e.g. "2024"): past this they are no coordinate, and the crop
    // arithmetic must not overflow.
    if let Some(v) = n.iter().find(|&&v| v > 1_000_000_000) {
        return Err(ModelError::BoxDecode(format!("official rule: number {v} in {text:?} is no coordinate")));
    }
    box_of(&n, tok, size)
}

fn box_of(n: &[i64], tok: &TokenIds, size: u32) -> Result<PixelBox, ModelError> {
    let (y1, x1, y2, x2) = (n[0], n[1], n[2], n[3]);
    if y2 <= y1 || x2 <= x1 {
        return Err(ModelError::BoxDecode(format!(
            "degenerate box: loc values (y1, x1, y2, x2) = ({y1}, {x1}, {y2}, {x2})"
        )));
    }
    let bins = (tok.loc_count - 1) as f64;
    let px = |v: i64| ((v as f64 / bins) * size as f64) as i64;
    Ok(PixelBox { x1: px(x1), y1: px(y1), x2: px(x2), y2: px(y2) })
}

/// VCoT's `crop_bbox` (from Visual CoT's visual sampler): a square of side
/// ≥ 100 around the box with a 15 px margin, shifted to stay inside the image.
pub fn crop_region(b: PixelBox, width: i64, height: i64) -> CropRegion {
    const MIN_HALF: i64 = 50;
    const EDGE: i64 = 15;
    let (mut x1, mut y1, mut x2, mut y2) = (b.x1, b.y1, b.x2, b.y2);
    if x1 + y1 + x2 + y2 < 5 {
        // The reference takes such a box to be normalised.
        let m = width.max(height);
        (x1, y1, x2, y2) = (x1 * m, y1 * m, x2 * m, y2 * m);
    }
    if width > height {
        let o = (width - height).div_euclid(2);
        y1 = (y1 - o).max(0);
        y2 = (y2 - o).max(0);
    } else {
        let o = (height - width).div_euclid(2);
        x1 = (x1 - o).max(0);
        x2 = (x2 - o).max(0);
    }
    let mut cx = (x1 + x2).div_euclid(2);
    let mut cy = (y1 + y2).div_euclid(2);
    let half = ((x2 - x1).div_euclid(2).max((y2 - y1).div_euclid(2)) + EDGE).max(MIN_HALF);
    if cx - half < 0 {
        cx += half - cx;
    }
    if cy - half < 0 {
        cy += half - cy;
    }
    if cx + half > width {
        cx -= cx + half - width;
    }
    if cy + half > height {
        cy -= cy + half - height;
    }
    CropRegion {
        left: (cx - half).max(0),
        top: (cy - half).max(0),
        right: (cx + half).min(width),
        bottom: (cy + half).min(height),
    }
}

/// The dtype the package computes in: the official decoding multiplies in it.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum ActionDtype {
    F32,
    Bf16,
}

impl ActionDtype {
    /// From the manifest's `dtype` (fp32 | bf16); int8 packages compute their head in fp32.
    pub fn from_manifest(dtype: &str) -> Result<ActionDtype, ModelError> {
        match dtype {
            "fp32" => Ok(ActionDtype::F32),
            "bf16" => Ok(ActionDtype::Bf16),
            other => Err(ModelError::Package(format!("manifest dtype `{other}`: expected fp32 or bf16"))),
        }
    }

    /// One tensor operation's result rounded to this dtype (PyTorch computes bf16 ops in f32 and
    /// rounds to nearest even).
    fn round(self, v: f32) -> f32 {
        match self {
            ActionDtype::F32 => v,
            ActionDtype::Bf16 => bf16_round(v),
        }
    }
}

/// f32 → nearest bf16 (ties to even), as an f32.
pub fn bf16_round(v: f32) -> f32 {
    if v.is_nan() {
        return v;
    }
    let b = v.to_bits();
    let bias = 0x7FFF + ((b >> 16) & 1);
    f32::from_bits(b.wrapping_add(bias) & 0xFFFF_0000)
}

/// MLP head: a[0..4] = x, y, w, h normalised by the working size, a[4..] = angle-bin logits.
/// As the official `denormalize_rect_grasp_with_angle_bins` on the package's tensor:
/// `int(a_i * size)` with the product rounded to `dtype` (f32 products of bf16 values are exact,
/// then rounded to bf16), truncated, not clamped; θ = `argmax * 180 / bins` with each step rounded
/// to `dtype` (the bin's lower edge).
pub fn decode_mlp(actions: &[f32], size: u32, bins: usize, dtype: ActionDtype) -> Result<GraspRect, ModelError> {
    if actions.len() != 4 + bins {
        return Err(ModelError::BadOutput(format!("action head gave {} values, expected {}", actions.len(), 4 + bins)));
    }
    if let Some(i) = actions.iter().position(|a| !a.is_finite()) {
        return Err(ModelError::BadOutput(format!("action value {i} is not finite: {}", actions[i])));
    }
    let px = |a: f32| dtype.round(dtype.round(a) * size as f32).trunc() as f64;
    // First maximum wins, like torch.argmax.
    let (best, _) =
        actions[4..]
            .iter()
            .enumerate()
            .fold((0, f32::NEG_INFINITY), |(bi, bv), (i, &v)| if v > bv { (i, v) } else { (bi, bv) });
    let theta = dtype.round(dtype.round(best as f32 * 180.0) / bins as f32);
    Ok(GraspRect {
        x: px(actions[0]),
        y: px(actions[1]),
        w: px(actions[2]),
        h: px(actions[3]),
        theta_deg: theta as f64,
    })
}

/// LM head: 5 grasp tokens, order x, y, w, h, θ; x..h = int(n/1023·size), θ = n/1023 · 180
/// degrees (Python floats, f64). `LM_pretrained` writes them as `<loc>` tokens, `LM_new` as its
/// own `<pos>` tokens (`TokenIds::grasp0`).
pub fn decode_lm(ids: &[i64], tok: &TokenIds, size: u32) -> Result<GraspRect, ModelError> {
    let (first, what) = match tok.grasp0 {
        Some(g) => (g, "<pos>"),
        None => (tok.loc0, "<loc>"),
    };
    let n = token_values(ids, first, tok.loc_count, what, 5)
        .map_err(|m| ModelError::BadOutput(format!("grasp tokens: {m}")))?;
    Ok(lm_grasp_of(&n, tok, size))
}

/// The official rule on the LM head's turn 2: exactly 5 digit runs in the decoded text.
pub fn decode_lm_official(text: &str, tok: &TokenIds, size: u32) -> Result<GraspRect, ModelError> {
    let n = digit_runs(text);
    if n.len() != 5 {
        return Err(ModelError::BadOutput(format!(
            "official rule: {} numbers in the grasp text {text:?}, expected 5",
            n.len()
        )));
    }
    Ok(lm_grasp_of(&n, tok, size))
}

fn lm_grasp_of(n: &[i64], tok: &TokenIds, size: u32) -> GraspRect {
    let bins = (tok.loc_count - 1) as f64;
    let px = |v: i64| ((v as f64 / bins) * size as f64).trunc();
    GraspRect { x: px(n[0]), y: px(n[1]), w: px(n[2]), h: px(n[3]), theta_deg: n[4] as f64 / bins * 180.0 }
}

#[cfg(test)]
mod tests {

    #[test]
    fn box_iou_and_shift() {
        let a = PixelBox { x1: 0, y1: 0, x2: 10, y2: 10 };
        assert_eq!(a.iou(&a), 1.0);
        let b = a.shifted(5.0, 0.0);
        assert_eq!(b, PixelBox { x1: 5, y1: 0, x2: 15, y2: 10 });
        assert!((a.iou(&b) - 50.0 / 150.0).abs() < 1e-12);
        assert_eq!(a.iou(&a.shifted(-10.4, 0.0)), 0.0, "touching edges share no area");
        let empty = PixelBox { x1: 3, y1: 3, x2: 3, y2: 9 };
        assert_eq!(empty.iou(&empty), 0.0);
    }

    use super::*;

    fn tok() -> TokenIds {
        TokenIds {
            pad: 0,
            eos: 1,
            bos: 2,
            newline: 108,
            image: 257152,
            action: 257153,
            loc0: 256000,
            loc_count: 1024,
            grasp0: None,
        }
    }

    #[test]
    fn box_worked_example() {
        // docs/spec/vcot-inference.md §2.4: locs (300, 200, 700, 650) → box (81, 121, 264, 284).
        let ids: Vec<i64> = [300, 200, 700, 650].iter().map(|n| 256000 + n).collect();
        let b = decode_box(&ids, &tok(), 416).unwrap();
        assert_eq!(b, PixelBox { x1: 81, y1: 121, x2: 264, y2: 284 });
    }

    #[test]
    fn box_refuses_bad_tokens() {
        let t = tok();
        assert!(decode_box(&[256000, 256000, 256100, 256100, 1], &t, 416).is_err());
        assert!(decode_box(&[256000, 256000, 256100], &t, 416).is_err());
        assert!(decode_box(&[256000, 256000, 256100, 5], &t, 416).is_err());
        // y2 == y1 is degenerate.
        assert!(decode_box(&[256010, 256000, 256010, 256100], &t, 416).is_err());
        assert!(decode_box(&[257024, 256000, 256100, 256100], &t, 416).is_err());
        // <eos> first: the model says the object is not there, and the error says so.
        let e = decode_box(&[1, 256000, 256100, 256100], &t, 416).unwrap_err().to_string();
        assert!(e.contains("not in view"), "{e}");
    }

    #[test]
    fn crop_worked_examples() {
        // docs/spec/vcot-inference.md §3 table.
        let cases = [
            ((100, 120, 180, 200), (85, 105, 195, 215)),
            ((5, 400, 25, 414), (0, 316, 100, 416)),
            ((200, 10, 390, 60), (185, 0, 405, 220)),
            ((0, 0, 416, 416), (0, 0, 416, 416)),
            ((0, 0, 1, 1), (0, 0, 416, 416)),
        ];
        for ((x1, y1, x2, y2), (l, t, r, b)) in cases {
            let c = crop_region(PixelBox { x1, y1, x2, y2 }, 416, 416);
            assert_eq!(c, CropRegion { left: l, top: t, right: r, bottom: b }, "box {:?}", (x1, y1, x2, y2));
        }
    }

    #[test]
    fn crop_is_square_and_inside() {
        let mut s = 12345u64;
        let mut rnd = |m: i64| {
            s = s.wrapping_mul(6364136223846793005).wrapping_add(1442695040888963407);
            ((s >> 33) as i64) % m
        };
        for _ in 0..1000 {
            let (a, b, c, d) = (rnd(416), rnd(416), rnd(416), rnd(416));
            let bx = PixelBox { x1: a.min(b), y1: c.min(d), x2: a.max(b) + 1, y2: c.max(d) + 1 };
            let r = crop_region(bx, 416, 416);
            assert!(r.left >= 0 && r.top >= 0 && r.right <= 416 && r.bottom <= 416);
            assert_eq!(r.right - r.left, r.bottom - r.top, "{bx:?} -> {r:?}");
            assert!(r.right - r.left >= 100);
        }
    }

    #[test]
    fn mlp_decode_truncates_and_bins() {
        let mut a = vec![0.5f32, 0.25, 0.1, 0.05];
        let mut logits = vec![0.0f32; 18];
        logits[3] = 2.0;
        logits[7] = 2.0; // tie: the first maximum wins
        a.extend(logits);
        let g = decode_mlp(&a, 416, 18, ActionDtype::F32).unwrap();
        assert_eq!((g.x, g.y, g.w, g.h, g.theta_deg), (208.0, 104.0, 41.0, 20.0, 30.0));
        let mut neg = a.clone();
        neg[0] = -0.001; // int() truncates toward zero
        assert_eq!(decode_mlp(&neg, 416, 18, ActionDtype::F32).unwrap().x, 0.0);
        assert!(decode_mlp(&a[..21], 416, 18, ActionDtype::F32).is_err());
        let mut nan = a.clone();
        nan[2] = f32::NAN;
        assert!(decode_mlp(&nan, 416, 18, ActionDtype::F32).is_err());
    }

    #[test]
    fn lm_decode() {
        let ids: Vec<i64> = [512, 256, 100, 50, 1023].iter().map(|n| 256000 + n).collect();
        let g = decode_lm(&ids, &tok(), 416).unwrap();
        assert_eq!((g.x, g.y, g.w, g.h), (208.0, 104.0, 40.0, 20.0));
        assert!((g.theta_deg - 180.0).abs() < 1e-12);
    }

    #[test]
    fn official_rule_takes_every_digit_run() {
        let t = tok();
        assert_eq!(digit_runs("<seg089><seg089><loc0370><loc0370>"), [89, 89, 370, 370]);
        assert_eq!(digit_runs("a1b22 333"), [1, 22, 333]);
        assert_eq!(digit_runs("no digits"), Vec::<i64>::new());
        // The issue's example: the strict rule refuses the <seg> tokens, the official one reads
        // them as numbers (pixel = int(n / 1023 * 416)).
        let ids = [257024 + 89, 257024 + 89, 256000 + 370, 256000 + 370];
        assert!(decode_box(&ids, &t, 416).is_err());
        let b = decode_box_official("<seg089><seg089><loc0370><loc0370>", &t, 416).unwrap();
        assert_eq!(b, PixelBox { x1: 36, y1: 36, x2: 150, y2: 150 });
        // Same numbers as the strict rule wherever that accepts.
        let locs: Vec<i64> = [300, 200, 700, 650].iter().map(|n| 256000 + n).collect();
        assert_eq!(
            decode_box_official("<loc0300><loc0200><loc0700><loc0650>", &t, 416).unwrap(),
            decode_box(&locs, &t, 416).unwrap()
        );
        assert!(strict_reads(&locs, t.loc0, t.loc_count) && !strict_reads(&ids, t.loc0, t.loc_count));
        assert!(decode_box_official("<loc0300><loc0200><loc0700>", &t, 416).is_err());
        assert!(decode_box_official("<loc0300><loc0200><loc0100><loc0650>", &t, 416).is_err());
        assert!(decode_box_official("<loc0300><loc0200><loc0700>99999999999999999999999", &t, 416).is_err());
        let g = decode_lm_official("<loc0512><seg010>256<loc0100><loc0050><loc1023>", &t, 416);
        assert!(g.is_err(), "6 numbers");
        let g = decode_lm_official("<loc0512><seg256><loc0100><loc0050><loc1023>", &t, 416).unwrap();
        assert_eq!((g.x, g.y, g.w, g.h), (208.0, 104.0, 40.0, 20.0));
        assert_eq!("official".parse::<DecodeRule>().unwrap(), DecodeRule::Official);
        assert!("loose".parse::<DecodeRule>().is_err());
    }

    #[test]
    fn lm_new_grasp_reads_pos_tokens() {
        let t = TokenIds { grasp0: Some(257154), ..tok() };
        let ids: Vec<i64> = [512, 256, 100, 50, 1023].iter().map(|n| 257154 + n).collect();
        let g = decode_lm(&ids, &t, 416).unwrap();
        assert_eq!((g.x, g.y, g.w, g.h), (208.0, 104.0, 40.0, 20.0));
        let locs: Vec<i64> = [512, 256, 100, 50, 1023].iter().map(|n| 256000 + n).collect();
        assert!(decode_lm(&locs, &t, 416).unwrap_err().to_string().contains("<pos>"));
    }

    #[test]
    fn mlp_pixels_are_multiplied_in_the_package_dtype() {
        let bins = |first: f32| {
            let mut a = vec![first; 4];
            a.extend(std::iter::repeat_n(0.0f32, 18));
            a
        };
        // f32: a value whose f32 product truncates one pixel above the f64 one (the old rule).
        let v = f32::from_bits(0x3F0B_13B1); // 0x1.162762p-1
        assert_eq!((v as f64 * 416.0).trunc(), 225.0);
        assert_eq!(decode_mlp(&bins(v), 416, 18, ActionDtype::F32).unwrap().x, 226.0);
        // bf16: over every bf16 value in [0.05, 1), 160 of 563 land a pixel away from the f64
        // product (the official decode in bf16, as demo.py runs it; counted in Python too).
        let (mut n, mut moved) = (0, 0);
        for bits in 0u32..=0xFFFF {
            let x = f32::from_bits(bits << 16);
            if !(0.05..1.0).contains(&x) {
                continue;
            }
            n += 1;
            let bf = decode_mlp(&bins(x), 416, 18, ActionDtype::Bf16).unwrap().x;
            moved += usize::from(bf != (x as f64 * 416.0).trunc());
        }
        assert_eq!((n, moved), (563, 160));
        // 0.052734375 (bf16-exact): 21.94 in f64, 22 once rounded to bf16.
        assert_eq!(decode_mlp(&bins(0.052734375), 416, 18, ActionDtype::Bf16).unwrap().x, 22.0);
        assert_eq!(decode_mlp(&bins(0.052734375), 416, 18, ActionDtype::F32).unwrap().x, 21.0);
        // θ: bin · 180 / 18 in bf16 is exactly 10 · bin for every bin.
        for b in 0..18 {
            let mut a = bins(0.5);
            a[4 + b] = 1.0;
            assert_eq!(decode_mlp(&a, 416, 18, ActionDtype::Bf16).unwrap().theta_deg, 10.0 * b as f64);
        }
        assert_eq!(bf16_round(1.0 + 1.0 / 256.0), 1.0); // a tie rounds to even
        assert!(ActionDtype::from_manifest("fp16").is_err());
    }
}
