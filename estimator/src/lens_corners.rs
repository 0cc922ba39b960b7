//! Tag corners measured again through the lens (docs/fusion.md, "Corners measured again,
//! through the lens"). The AprilTag library fits straight lines to a tag's border edges in the
//! image as captured; through a wide-angle lens those edges are curved, so off the optical axis
//! the fitted corners are biased by tenths of a pixel — and the tag's apparent size, which fixes
//! ATDA's depth, with them (a smaller bias remains without distortion). Here each border edge is
//! measured again at points along it (where the luma profile across it crosses half-way between
//! its dark and light levels, to a fraction of a pixel), the points are undistorted, a straight
//! line is fitted to each edge where straight lines are straight (the pinhole image), and the
//! corners are the intersections, distorted back to the image. The detection's corners
//! (eq. 46–53 back-project them) then agree with the lens model the rest of the estimator uses.

use crate::apriltag::{homography_from_corners, TagDetection};
use crate::camera::CameraModel;
use crate::image::Image;
use nalgebra::{Point2, Vector2};

/// Samples taken along each edge.
const SAMPLES: usize = 40;
/// A refined corner further than this from the library's (px) is not trusted.
const MAX_MOVE_PX: f64 = 2.0;

/// Bilinear luma at `p` (docs/conventions.md pixels), `None` outside the image.
fn luma_at(img: &Image, p: Point2<f64>) -> Option<f64> {
    let (x, y) = (p.x, p.y);
    if !(x >= 0.0 && y >= 0.0 && x < (img.width - 1) as f64 && y < (img.height - 1) as f64) {
        return None;
    }
    let (x0, y0) = (x.floor() as u32, y.floor() as u32);
    let (fx, fy) = (x - x0 as f64, y - y0 as f64);
    let l = |xx, yy| img.luma(xx, yy) as f64;
    let top = l(x0, y0) * (1.0 - fx) + l(x0 + 1, y0) * fx;
    let bot = l(x0, y0 + 1) * (1.0 - fx) + l(x0 + 1, y0 + 1) * fx;
    Some(top * (1.0 - fy) + bot * fy)
}

/// The edge's position near `p` along the unit normal `n` (pointing out of the tag): where the
/// luma profile across the edge crosses half-way between the border's dark level (the inner end
/// of the ±`reach_px` profile) and the light level outside (its outer end), interpolated between
/// samples; `None` when the step is weak. The mid-level crossing is unbiased for a blurred or
/// anti-aliased step, where the steepest point of a bilinear profile sits on a pixel boundary.
fn edge_point(img: &Image, p: Point2<f64>, n: Vector2<f64>, reach_px: f64) -> Option<Point2<f64>> {
    let step = 0.25;
    let k = (reach_px / step).round() as i32;
    let offs: Vec<f64> = (-k..=k).map(|i| i as f64 * step).collect();
    let vals: Vec<f64> = offs
        .iter()
        .map(|o| luma_at(img, p + n * *o))
        .collect::<Option<_>>()?;
    let m = vals.len();
    let lo = vals[..3].iter().sum::<f64>() / 3.0;
    let hi = vals[m - 3..].iter().sum::<f64>() / 3.0;
    if (hi - lo).abs() < 20.0 {
        return None;
    }
    let mid = 0.5 * (lo + hi);
    // The crossing nearest the straight edge the library fitted.
    let mut best: Option<f64> = None;
    for i in 0..m - 1 {
        let (a, b) = (vals[i] - mid, vals[i + 1] - mid);
        if a == 0.0 || a.signum() != b.signum() {
            let f = if (a - b).abs() > 0.0 {
                a / (a - b)
            } else {
                0.0
            };
            let o = offs[i] + f * step;
            if best.is_none_or(|x| o.abs() < x.abs()) {
                best = Some(o);
            }
        }
    }
    best.map(|o| p + n * o)
}

/// Total-least-squares line through `pts`: (a point on it, its unit direction).
fn fit_line(pts: &[Point2<f64>]) -> Option<(Point2<f64>, Vector2<f64>)> {
    if pts.len() < 6 {
        return None;
    }
    let n = pts.len() as f64;
    let c = pts.iter().fold(Vector2::zeros(), |a, p| a + p.coords) / n;
    let (mut sxx, mut sxy, mut syy) = (0.0, 0.0, 0.0);
    for p in pts {
        let d = p.coords - c;
        sxx += d.x * d.x;
        sxy += d.x * d.y;
        syy += d.y * d.y;
    }
    // Direction: the major eigenvector of the scatter matrix.
    let theta = 0.5 * (2.0 * sxy).atan2(sxx - syy);
    Some((Point2::from(c), Vector2::new(theta.cos(), theta.sin())))
}

fn intersect(
    a: (Point2<f64>, Vector2<f64>),
    b: (Point2<f64>, Vector2<f64>),
) -> Option<Point2<f64>> {
    let den = a.1.x * b.1.y - a.1.y * b.1.x;
    if den.abs() < 1e-9 {
        return None;
    }
    let w = b.0 - a.0;
    let t = (w.x * b.1.y - w.y * b.1.x) / den;
    Some(a.0 + a.1 * t)
}

/// An ideal (undistorted) pixel of `cam` back to the image as captured.
fn distort_pixel(cam: &CameraModel, p: Point2<f64>) -> Point2<f64> {
    let n = Vector2::new((p.x - cam.cx) / cam.fx, (p.y - cam.cy) / cam.fy);
    cam.normalized_to_pixel(cam.distort_normalized(n))
}

/// `det` with its corners measured again through `cam` (module docs; with no distortion the
/// straight lines are fitted in the image itself); `det` as it is when an edge cannot be
/// measured well enough (a blurred, occluded or clipped border).
pub fn refine_for_lens(img: &Image, cam: &CameraModel, det: &TagDetection) -> TagDetection {
    refine(img, cam, det).unwrap_or_else(|| det.clone())
}

fn refine(img: &Image, cam: &CameraModel, det: &TagDetection) -> Option<TagDetection> {
    let c = det.corners;
    // The library's corners go round the quad; the outward normal of each edge points away
    // from the tag's centre.
    let centre = Point2::from((c[0].coords + c[1].coords + c[2].coords + c[3].coords) / 4.0);
    let mut lines = Vec::with_capacity(4);
    for k in 0..4 {
        let (a, b) = (c[k], c[(k + 1) % 4]);
        let along = b - a;
        let len = along.norm();
        if len < 12.0 {
            return None;
        }
        let t = along / len;
        let mut nrm = Vector2::new(-t.y, t.x);
        if nrm.dot(&(a - centre)) < 0.0 {
            nrm = -nrm;
        }
        // A border bit is about a tenth of the edge (tag36h11: 10 bits across the border):
        // stay well inside it so the border's inner edge is never taken for the outer one.
        let reach = (0.05 * len).clamp(1.0, 3.0);
        let mut pts = Vec::with_capacity(SAMPLES);
        for s in 0..SAMPLES {
            // Away from the corners, where the neighbouring edge would mix in.
            let f = 0.15 + 0.7 * s as f64 / (SAMPLES - 1) as f64;
            if let Some(e) = edge_point(img, a + along * f, nrm, reach) {
                pts.push(cam.undistort_pixel(e));
            }
        }
        lines.push(fit_line(&pts)?);
    }
    let mut out = [Point2::origin(); 4];
    for k in 0..4 {
        // Corner k joins edge k−1 (from corner k−1) and edge k (to corner k+1).
        let ideal = intersect(lines[(k + 3) % 4], lines[k])?;
        let p = distort_pixel(cam, ideal);
        if !(p.x.is_finite() && p.y.is_finite()) || (p - c[k]).norm() > MAX_MOVE_PX {
            return None;
        }
        out[k] = p;
    }
    let homography = homography_from_corners(&out)?;
    let h = homography * nalgebra::Vector3::new(0.0, 0.0, 1.0);
    Some(TagDetection {
        corners: out,
        center: Point2::new(h.x / h.z, h.y / h.z),
        homography,
        ..det.clone()
    })
}
