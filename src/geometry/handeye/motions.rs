//! From samples to what the solvers take: the measurements Hg and Hc for the setup, the
//! pairwise motions (capped for large sets), and the checks that refuse too few samples,
//! translations in millimetres, and motions that all rotate about one axis.

use nalgebra::{Isometry3, Vector3};

use super::{HandEyeSample, Motions};
use crate::geometry::extrinsics::HandEyeSetup;
use crate::geometry::GeometryError;

/// A motion must rotate at least this much for its axis to count in the degeneracy check.
const MIN_MOTION_DEG: f64 = 2.0;
/// The rotation axes of the motions must spread at least this much (OpenCV: "2 motions
/// with non parallel rotation axes").
const MIN_AXIS_SPREAD_DEG: f64 = 5.0;
/// Translations above this look like millimetres, not metres (no arm's reach is 5 m).
const MAX_PLAUSIBLE_TRANSLATION_M: f64 = 5.0;

pub(super) fn measurements(
    samples: &[HandEyeSample],
    setup: HandEyeSetup,
) -> Result<(Motions, Motions), GeometryError> {
    if samples.len() < 3 {
        return Err(GeometryError::HandEyeDegenerate(format!(
            "{} samples; at least 3 are required (10–15 with rotations about two axes recommended)",
            samples.len()
        )));
    }
    let hg = samples
        .iter()
        .map(|s| match setup {
            HandEyeSetup::EyeInHand => *s.base_t_gripper.isometry(),
            HandEyeSetup::EyeToHand => s.base_t_gripper.isometry().inverse(),
        })
        .collect();
    let hc = samples.iter().map(|s| *s.cam_t_target.isometry()).collect();
    Ok((hg, hc))
}

pub(super) fn check_plausible_units(samples: &[HandEyeSample]) -> Result<(), GeometryError> {
    for (i, s) in samples.iter().enumerate() {
        let tc = s.cam_t_target.translation().norm();
        let tg = s.base_t_gripper.translation().norm();
        if tc > MAX_PLAUSIBLE_TRANSLATION_M || tg > MAX_PLAUSIBLE_TRANSLATION_M {
            return Err(GeometryError::HandEyeDegenerate(format!(
                "sample {i}: translation of {:.1} m is implausible; is the board (or the pose) in millimetres? graspd needs metres",
                tc.max(tg)
            )));
        }
    }
    Ok(())
}

/// The most motions the classical solvers take: all pairs of up to 100 samples. Every
/// solver is linear in the motions, and all pairs of n samples are n²/2 of them.
const MAX_MOTIONS: usize = 4950;

/// Relative motions between samples: every pair while that is at most [`MAX_MOTIONS`];
/// beyond, each sample with the next m samples (cyclically), so that every sample is in 2m
/// motions and the total stays near the cap. The refinement still uses every sample.
pub(super) fn motions(hg: &[Isometry3<f64>], hc: &[Isometry3<f64>]) -> (Motions, Motions) {
    let n = hg.len();
    let pairs: Vec<(usize, usize)> = if n * n.saturating_sub(1) / 2 <= MAX_MOTIONS {
        (0..n).flat_map(|i| ((i + 1)..n).map(move |j| (i, j))).collect()
    } else {
        let m = (MAX_MOTIONS / n).max(1);
        (0..n).flat_map(|i| (1..=m).map(move |k| (i, (i + k) % n))).collect()
    };
    pairs.iter().map(|&(i, j)| (hg[j].inverse() * hg[i], hc[j] * hc[i].inverse())).unzip()
}

/// Largest angle between two of the lines `axes` (unit vectors, sign ignored), or at
/// least `threshold_deg` when some pair reaches it. A double sweep (the line farthest from
/// the first, then the one farthest from that) settles every well-spread set in two linear
/// passes; only sets that fail it are compared pair by pair.
fn axis_spread_deg(axes: &[Vector3<f64>], threshold_deg: f64) -> f64 {
    let angle = |u: &Vector3<f64>, v: &Vector3<f64>| u.dot(v).abs().min(1.0).acos().to_degrees();
    // Index of the axis farthest from axes[from], and its angle.
    let farthest = |from: usize| {
        (0..axes.len())
            .map(|i| (angle(&axes[from], &axes[i]), i))
            .fold((0.0, from), |b, x| if x.0 > b.0 { x } else { b })
    };
    if axes.is_empty() {
        return 0.0;
    }
    let (_, far) = farthest(0);
    let (sweep, _) = farthest(far);
    if sweep >= threshold_deg {
        return sweep;
    }
    let mut spread: f64 = sweep;
    for i in 0..axes.len() {
        for j in (i + 1)..axes.len() {
            spread = spread.max(angle(&axes[i], &axes[j]));
        }
    }
    spread
}

pub(super) fn check_degenerate(a: &[Isometry3<f64>]) -> Result<(), GeometryError> {
    let axes: Vec<Vector3<f64>> = a
        .iter()
        .filter_map(|m| m.rotation.axis_angle())
        .filter(|(_, ang)| ang.to_degrees() >= MIN_MOTION_DEG)
        .map(|(ax, _)| ax.into_inner())
        .collect();
    if axes.len() < 2 {
        return Err(GeometryError::HandEyeDegenerate(format!(
            "the gripper rotates less than {MIN_MOTION_DEG}° between (almost) all samples; rotation cannot be observed"
        )));
    }
    let spread = axis_spread_deg(&axes, MIN_AXIS_SPREAD_DEG);
    if spread < MIN_AXIS_SPREAD_DEG {
        return Err(GeometryError::HandEyeDegenerate(format!(
            "all motions rotate about nearly the same axis (spread {spread:.2}° < {MIN_AXIS_SPREAD_DEG}°); \
             add poses that rotate the gripper about a second axis"
        )));
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The double sweep agrees with the pairwise maximum, above and below the threshold.
    #[test]
    fn axis_spread_matches_the_pairwise_maximum() {
        let ax = |deg: f64, tilt: f64| {
            Vector3::new(
                deg.to_radians().cos() * tilt.to_radians().cos(),
                deg.to_radians().sin() * tilt.to_radians().cos(),
                tilt.to_radians().sin(),
            )
        };
        let pairwise = |a: &[Vector3<f64>]| {
            let mut m: f64 = 0.0;
            for i in 0..a.len() {
                for j in (i + 1)..a.len() {
                    m = m.max(a[i].dot(&a[j]).abs().min(1.0).acos().to_degrees());
                }
            }
            m
        };
        // Narrow cone (below the threshold): the exact value.
        let narrow: Vec<_> = (0..40).map(|k| ax((k % 7) as f64 * 0.5, (k % 5) as f64 * 0.4)).collect();
        assert!((axis_spread_deg(&narrow, 5.0) - pairwise(&narrow)).abs() < 1e-9);
        // Antiparallel axes are the same line.
        let flipped: Vec<_> = narrow.iter().enumerate().map(|(k, a)| if k % 2 == 0 { -a } else { *a }).collect();
        assert!((axis_spread_deg(&flipped, 5.0) - pairwise(&narrow)).abs() < 1e-9);
        // Wide sets pass at or above the threshold, and 100 000 axes take two linear passes.
        let wide: Vec<_> = (0..100_000).map(|k| ax((k % 90) as f64, (k % 13) as f64)).collect();
        assert!(axis_spread_deg(&wide, 5.0) >= 5.0);
        assert_eq!(axis_spread_deg(&[], 5.0), 0.0);
    }

    /// More samples than all pairs allow: each sample still appears in the motions, whose
    /// count stays at the cap, and small sets keep every pair.
    #[test]
    fn motions_are_capped_and_cover_every_sample() {
        let hs: Vec<Isometry3<f64>> = (0..1000).map(|k| Isometry3::translation(k as f64 * 1e-3, 0.0, 0.0)).collect();
        let (a, b) = motions(&hs, &hs);
        assert!(a.len() <= MAX_MOTIONS && a.len() == b.len() && a.len() >= MAX_MOTIONS - 1000, "{}", a.len());
        let (a, _) = motions(&hs[..100], &hs[..100]);
        assert_eq!(a.len(), 4950);
    }
}
