//! The model's outputs turned into boxes and grasps, exactly as VCoT-Grasp's
//! reference code does it (truncations and orderings included), plus the
//! zoom-in crop rule. Pure functions: all of them are unit-tested against the
//! worked examples of the VCoT fact sheet.

use serde::Serialize;

use super::{ModelError, TokenIds};

/// An axis-aligned box in working-image pixels, PIL style: (x1, y1) inclusive.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
pub struct PixelBox {
    pub x1: i64,
    pub y1: i64,
    pub x2: i64,
    pub y2: i64,
}

/// A square crop region (left, top inclusive; right, bottom exclusive).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
pub struct CropRegion {
    pub left: i64,
    pub top: i64,
    pub right: i64,
    pub bottom: i64,
}

/// A planar grasp in working-image pixels: centre (x, y), opening `w`, jaw size
/// `h`, angle θ in degrees (the `w` side runs along (cos θ, sin θ), y down).
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct PixelGrasp {
    pub x: f64,
    pub y: f64,
    pub w: f64,
    pub h: f64,
    pub theta_deg: f64,
}

fn loc_values(ids: &[i64], tok: &TokenIds, want: usize) -> Result<Vec<i64>, String> {
    if ids.len() != want {
        return Err(format!("expected {want} tokens, got {} ({ids:?})", ids.len()));
    }
    ids.iter()
        .map(|&id| {
            let n = id - tok.loc0;
            if (0..tok.loc_count).contains(&n) {
                Ok(n)
            } else {
                Err(format!("token {id} is not a <loc> token (in {ids:?})"))
            }
        })
        .collect()
}

/// Turn-1 output: 4 `<loc>` ids in PaliGemma order (y1, x1, y2, x2) → a box in W.
/// Strict: y2 > y1 and x2 > x1 on the raw numbers; pixel = int(n/1023 · size).
pub fn decode_box(ids: &[i64], tok: &TokenIds, size: u32) -> Result<PixelBox, ModelError> {
    let n = loc_values(ids, tok, 4).map_err(ModelError::BoxDecode)?;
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

/// MLP head: a[0..4] = x, y, w, h normalised by the working size (truncated to
/// whole pixels, not clamped, as the reference does), a[4..] = angle-bin logits;
/// θ = 180/bins · argmax (the bin's lower edge).
pub fn decode_mlp(actions: &[f32], size: u32, bins: usize) -> Result<PixelGrasp, ModelError> {
    if actions.len() != 4 + bins {
        return Err(ModelError::BadOutput(format!("action head gave {} values, expected {}", actions.len(), 4 + bins)));
    }
    if let Some(i) = actions.iter().position(|a| !a.is_finite()) {
        return Err(ModelError::BadOutput(format!("action value {i} is not finite: {}", actions[i])));
    }
    let px = |a: f32| (a as f64 * size as f64).trunc();
    // First maximum wins, like torch.argmax.
    let (best, _) = actions[4..]
        .iter()
        .enumerate()
        .fold((0, f32::NEG_INFINITY), |(bi, bv), (i, &v)| if v > bv { (i, v) } else { (bi, bv) });
    Ok(PixelGrasp {
        x: px(actions[0]),
        y: px(actions[1]),
        w: px(actions[2]),
        h: px(actions[3]),
        theta_deg: best as f64 * 180.0 / bins as f64,
    })
}

/// LM head (`LM_pretrained`): 5 `<loc>` ids, order x, y, w, h, θ; x..h = int(n/1023·size),
/// θ = n/1023 · 180 degrees.
pub fn decode_lm(ids: &[i64], tok: &TokenIds, size: u32) -> Result<PixelGrasp, ModelError> {
    let n = loc_values(ids, tok, 5).map_err(|m| ModelError::BadOutput(format!("grasp tokens: {m}")))?;
    let bins = (tok.loc_count - 1) as f64;
    let px = |v: i64| ((v as f64 / bins) * size as f64).trunc();
    Ok(PixelGrasp {
        x: px(n[0]),
        y: px(n[1]),
        w: px(n[2]),
        h: px(n[3]),
        theta_deg: n[4] as f64 / bins * 180.0,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    fn tok() -> TokenIds {
        TokenIds { pad: 0, eos: 1, bos: 2, newline: 108, image: 257152, action: 257153, loc0: 256000, loc_count: 1024 }
    }

    #[test]
    fn box_worked_example() {
        // Fact sheet §2.4: locs (300, 200, 700, 650) → box (81, 121, 264, 284).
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
    }

    #[test]
    fn crop_worked_examples() {
        // Fact sheet §3 table.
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
        let g = decode_mlp(&a, 416, 18).unwrap();
        assert_eq!((g.x, g.y, g.w, g.h, g.theta_deg), (208.0, 104.0, 41.0, 20.0, 30.0));
        let mut neg = a.clone();
        neg[0] = -0.001; // int() truncates toward zero
        assert_eq!(decode_mlp(&neg, 416, 18).unwrap().x, 0.0);
        assert!(decode_mlp(&a[..21], 416, 18).is_err());
        let mut nan = a.clone();
        nan[2] = f32::NAN;
        assert!(decode_mlp(&nan, 416, 18).is_err());
    }

    #[test]
    fn lm_decode() {
        let ids: Vec<i64> = [512, 256, 100, 50, 1023].iter().map(|n| 256000 + n).collect();
        let g = decode_lm(&ids, &tok(), 416).unwrap();
        assert_eq!((g.x, g.y, g.w, g.h), (208.0, 104.0, 40.0, 20.0));
        assert!((g.theta_deg - 180.0).abs() < 1e-12);
    }
}
