//! Sub-pixel corner refinement: gradient orthogonality (Förstner; OpenCV's `cornerSubPix`) to get
//! close, then Newton on the saddle of the Gaussian-interpolated image (no pixel-phase bias).

use super::gray::Gray;
use nalgebra::Point2;

/// Sub-pixel corner by gradient orthogonality (Förstner 1987; OpenCV's `cornerSubPix`): every
/// gradient in the window is orthogonal to the vector from the corner to its pixel. Gaussian
/// window weights; iterates on bilinear resampling until the move is under 0.001 px.
pub(super) fn corner_subpix(
    g: &Gray,
    start: Point2<f64>,
    half: usize,
    iters: usize,
) -> Option<Point2<f64>> {
    let hw = half as isize;
    let side = 2 * half + 1;
    // Gaussian weights as OpenCV: exp(−(x² + y²)) with x, y normalised by the half-size.
    let mut mask = vec![0.0f64; side * side];
    for y in 0..side {
        for x in 0..side {
            let u = (x as f64 - half as f64) / half as f64;
            let v = (y as f64 - half as f64) / half as f64;
            mask[y * side + x] = (-(u * u + v * v)).exp();
        }
    }
    let ps = side + 2;
    let mut patch = vec![0.0f64; ps * ps];
    let mut c = start;
    for _ in 0..iters {
        for y in 0..ps {
            for x in 0..ps {
                let dx = x as f64 - (half + 1) as f64;
                let dy = y as f64 - (half + 1) as f64;
                patch[y * ps + x] = g.bilinear(c.x + dx, c.y + dy) as f64;
            }
        }
        let (mut a, mut b, mut cc, mut bb1, mut bb2) = (0.0, 0.0, 0.0, 0.0, 0.0);
        for y in 0..side {
            for x in 0..side {
                let (px, py) = (x + 1, y + 1);
                let gx = patch[py * ps + px + 1] - patch[py * ps + px - 1];
                let gy = patch[(py + 1) * ps + px] - patch[(py - 1) * ps + px];
                let m = mask[y * side + x];
                let (gxx, gxy, gyy) = (gx * gx * m, gx * gy * m, gy * gy * m);
                let ox = x as f64 - hw as f64;
                let oy = y as f64 - hw as f64;
                a += gxx;
                b += gxy;
                cc += gyy;
                bb1 += gxx * ox + gxy * oy;
                bb2 += gxy * ox + gyy * oy;
            }
        }
        let det = a * cc - b * b;
        if det.abs() <= f64::EPSILON * (a * cc).abs().max(1e-300) {
            return None;
        }
        let dx = (cc * bb1 - b * bb2) / det;
        let dy = (-b * bb1 + a * bb2) / det;
        let next = Point2::new(c.x + dx, c.y + dy);
        let moved = dx * dx + dy * dy;
        c = next;
        if (c - start).norm() > half as f64 * 1.5
            || c.x < 0.0
            || c.y < 0.0
            || c.x > (g.w - 1) as f64
            || c.y > (g.h - 1) as f64
        {
            return None;
        }
        if moved < 1e-6 {
            break;
        }
    }
    Some(c)
}

/// Saddle point of the Gaussian-interpolated image, I(x) = Σₖ Iₖ·G_σ(x − k), by Newton on ∇I = 0.
///
/// An X-junction is point-symmetric about its corner, and so is any blur of it (optics, pixel
/// area, this σ), so its gradient vanishes exactly at the corner. Interpolating with a Gaussian
/// of σ ≳ 0.8 px makes the sampled sum alias-free, so the stationary point carries no
/// pixel-phase bias (unlike bilinear resampling, which biases `cornerSubPix` by up to ~0.07 px).
pub(super) fn saddle_refine(
    g: &Gray,
    start: Point2<f64>,
    sigma: f64,
    iters: usize,
) -> Option<Point2<f64>> {
    let r = (4.0 * sigma).ceil() as isize;
    let is2 = 1.0 / (2.0 * sigma * sigma);
    let s2 = sigma * sigma;
    let mut c = start;
    // The window mean, subtracted so the truncated window adds no gradient of its own.
    let (sx0, sy0) = (start.x.round() as isize, start.y.round() as isize);
    let mut mean = 0.0;
    for ky in sy0 - r..=sy0 + r {
        for kx in sx0 - r..=sx0 + r {
            mean += g.at(kx, ky) as f64;
        }
    }
    mean /= ((2 * r + 1) * (2 * r + 1)) as f64;
    for _ in 0..iters {
        let (cx, cy) = (c.x.round() as isize, c.y.round() as isize);
        let (mut gx, mut gy, mut hxx, mut hxy, mut hyy) = (0.0, 0.0, 0.0, 0.0, 0.0);
        for ky in cy - r..=cy + r {
            for kx in cx - r..=cx + r {
                let dx = c.x - kx as f64;
                let dy = c.y - ky as f64;
                let gw = (-(dx * dx + dy * dy) * is2).exp();
                let v = (g.at(kx, ky) as f64 - mean) * gw;
                gx -= v * dx / s2;
                gy -= v * dy / s2;
                hxx += v * (dx * dx / s2 - 1.0) / s2;
                hyy += v * (dy * dy / s2 - 1.0) / s2;
                hxy += v * dx * dy / (s2 * s2);
            }
        }
        let det = hxx * hyy - hxy * hxy;
        if det.is_nan() || det >= 0.0 {
            return None;
        }
        let sx = (hyy * gx - hxy * gy) / det;
        let sy = (-hxy * gx + hxx * gy) / det;
        c = Point2::new(c.x - sx, c.y - sy);
        if (c - start).norm() > 3.0 * sigma.max(1.0) {
            return None;
        }
        if sx * sx + sy * sy < 1e-8 {
            break;
        }
    }
    Some(c)
}

#[cfg(test)]
mod tests {
    use super::*;

    /// An ideal X-corner at `c` with exact pixel-area coverage, blurred by `blur` px.
    fn ideal_corner(c: Point2<f64>, blur: f64) -> Gray {
        let (w, h) = (41usize, 41usize);
        // The bright quadrants are x ≥ cx, y ≥ cy and x < cx, y < cy.
        let frac = |lo: f64, c: f64| ((lo + 1.0 - c).clamp(0.0, 1.0)) as f32;
        let mut d = vec![0.0f32; w * h];
        for y in 0..h {
            for x in 0..w {
                let fx = frac(x as f64 - 0.5, c.x);
                let fy = frac(y as f64 - 0.5, c.y);
                let bright = fx * fy + (1.0 - fx) * (1.0 - fy);
                d[y * w + x] = 40.0 + 160.0 * bright;
            }
        }
        let g = Gray { w, h, d };
        if blur > 0.0 {
            g.blur(blur)
        } else {
            g
        }
    }

    #[test]
    fn saddle_refinement_has_no_pixel_phase_bias() {
        let mut worst_saddle: f64 = 0.0;
        let mut worst_ortho: f64 = 0.0;
        for (k, blur) in [0.0, 0.8, 1.5].iter().enumerate() {
            for phase in 0..5 {
                let c = Point2::new(
                    20.0 + 0.2 * phase as f64 + 0.05 * k as f64,
                    19.9 - 0.17 * phase as f64,
                );
                let g = ideal_corner(c, *blur);
                let start = Point2::new(c.x.round() + 0.6, c.y.round() - 0.6);
                let o = corner_subpix(&g, start, 5, 40).unwrap();
                let q = saddle_refine(&g, o, 3.0, 30).unwrap();
                worst_saddle = worst_saddle.max((q - c).norm());
                worst_ortho = worst_ortho.max((o - c).norm());
            }
        }
        assert!(worst_saddle < 0.003, "saddle worst {worst_saddle}");
        // Gradient orthogonality on bilinear resampling (OpenCV's method) is biased by the phase:
        // the reason for the saddle step.
        assert!(
            worst_ortho > 0.02 && worst_ortho < 0.2,
            "orthogonality worst {worst_ortho}"
        );
    }
}
