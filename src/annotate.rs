//! Annotated images for operators and for eval failures: the detected box
//! (yellow), the zoom-in crop (blue) and the grasp rectangle (green, with the
//! jaws drawn thick) over the working image.

use image::{Rgb, RgbImage};

use crate::grasp::GraspRect;
use crate::model::{CropRegion, PixelBox};

const YELLOW: Rgb<u8> = Rgb([255, 220, 0]);
const BLUE: Rgb<u8> = Rgb([40, 120, 255]);
const GREEN: Rgb<u8> = Rgb([0, 230, 60]);
const RED: Rgb<u8> = Rgb([255, 40, 40]);

fn put(img: &mut RgbImage, x: i64, y: i64, c: Rgb<u8>) {
    if x >= 0 && y >= 0 && (x as u32) < img.width() && (y as u32) < img.height() {
        img.put_pixel(x as u32, y as u32, c);
    }
}

/// A line of the given thickness (square brush), clipped to the image.
pub fn line(img: &mut RgbImage, (x0, y0): (f64, f64), (x1, y1): (f64, f64), c: Rgb<u8>, thick: i64) {
    let steps = (x1 - x0).abs().max((y1 - y0).abs()).ceil().max(1.0) as i64;
    for i in 0..=steps {
        let t = i as f64 / steps as f64;
        let (x, y) = ((x0 + t * (x1 - x0)).round() as i64, (y0 + t * (y1 - y0)).round() as i64);
        for dy in -(thick / 2)..=(thick - 1) / 2 {
            for dx in -(thick / 2)..=(thick - 1) / 2 {
                put(img, x + dx, y + dy, c);
            }
        }
    }
}

fn rect(img: &mut RgbImage, l: i64, t: i64, r: i64, b: i64, c: Rgb<u8>) {
    let (l, t, r, b) = (l as f64, t as f64, (r - 1) as f64, (b - 1) as f64);
    for (p, q) in [((l, t), (r, t)), ((r, t), (r, b)), ((r, b), (l, b)), ((l, b), (l, t))] {
        line(img, p, q, c, 2);
    }
}

/// Corners of the grasp rectangle, in the metric's (cv2.boxPoints) order: the
/// jaw sides are 0–1 and 2–3, the opening sides 1–2 and 3–0.
pub fn grasp_corners(g: &GraspRect) -> [(f64, f64); 4] {
    g.corners().map(|[x, y]| (x, y))
}

/// A grasp rectangle's outline in one colour (ground truth in eval images).
pub fn draw_outline(img: &mut RgbImage, g: &GraspRect, c: Rgb<u8>) {
    let k = grasp_corners(g);
    for i in 0..4 {
        line(img, k[i], k[(i + 1) % 4], c, 1);
    }
}

pub fn draw_grasp(img: &mut RgbImage, g: &GraspRect) {
    let k = grasp_corners(g);
    // Sides along the opening thin, jaw sides thick.
    line(img, k[1], k[2], GREEN, 1);
    line(img, k[3], k[0], GREEN, 1);
    line(img, k[0], k[1], GREEN, 4);
    line(img, k[2], k[3], GREEN, 4);
    line(img, (g.x - 3.0, g.y), (g.x + 3.0, g.y), RED, 1);
    line(img, (g.x, g.y - 3.0), (g.x, g.y + 3.0), RED, 1);
}

/// Draws whatever stages produced a result.
pub fn annotate(
    working: &RgbImage,
    bbox: Option<&PixelBox>,
    crop: Option<&CropRegion>,
    grasp: Option<&GraspRect>,
) -> RgbImage {
    let mut img = working.clone();
    if let Some(c) = crop {
        rect(&mut img, c.left, c.top, c.right, c.bottom, BLUE);
    }
    if let Some(b) = bbox {
        rect(&mut img, b.x1, b.y1, b.x2 + 1, b.y2 + 1, YELLOW);
    }
    if let Some(g) = grasp {
        draw_grasp(&mut img, g);
    }
    img
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn corners_follow_cv2_box_points() {
        // θ = 90°: the opening (w) runs along +y on screen.
        let g = GraspRect { x: 100.0, y: 100.0, w: 40.0, h: 10.0, theta_deg: 90.0 };
        let k = grasp_corners(&g);
        let ys: Vec<f64> = k.iter().map(|p| p.1).collect();
        let xs: Vec<f64> = k.iter().map(|p| p.0).collect();
        assert!((ys.iter().cloned().fold(f64::MIN, f64::max) - 120.0).abs() < 1e-9);
        assert!((xs.iter().cloned().fold(f64::MIN, f64::max) - 105.0).abs() < 1e-9);
    }

    #[test]
    fn drawing_changes_pixels_and_clips() {
        let base = RgbImage::new(64, 64);
        let g = GraspRect { x: 60.0, y: 60.0, w: 50.0, h: 10.0, theta_deg: 30.0 };
        let out = annotate(&base, Some(&PixelBox { x1: 5, y1: 5, x2: 20, y2: 20 }), None, Some(&g));
        assert_eq!(*out.get_pixel(5, 5), YELLOW);
        assert_eq!(*out.get_pixel(60, 60), RED);
        assert!(out.pixels().filter(|p| **p == GREEN).count() > 20);
    }
}
