//! The renderer's own lens: pinhole + Brown–Conrady distortion (OpenCV's 5-coefficient model,
//! k1 k2 p1 p2 k3, skew 0) and its inverse, written here and not borrowed from the estimator's
//! `CameraModel`, so that a bug in `crhf_estimator::camera` shows up as an error in every
//! simulated run instead of cancelling out (docs/architecture.md, "Simulator"). The only thing
//! taken from `CameraModel` is its parameter values. Checked against OpenCV's `projectPoints`
//! in tests/tests/render_lens.rs.
//!
//! Pixels follow docs/conventions.md (top-left pixel centre at (0, 0), as OpenCV's).
//!
//! Forward: (X, Y, Z) → (x, y) = (X/Z, Y/Z); r² = x² + y²;
//! x' = x (1 + k1 r² + k2 r⁴ + k3 r⁶) + 2 p1 x y + p2 (r² + 2x²),
//! y' = y (1 + k1 r² + k2 r⁴ + k3 r⁶) + p1 (r² + 2y²) + 2 p2 x y; (u, v) = (fx x' + cx, fy y' + cy).
//!
//! Inverse: the fixed-point iteration of OpenCV's `undistortPoints` (x ← (x'_target − δ(x)) /
//! radial(x)) to get close, then Gauss–Newton with a central-difference Jacobian until the
//! reprojection is within 1e-9 px.

use crhf_estimator::CameraModel;

/// Pinhole + Brown–Conrady lens of the renderer.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Lens {
    /// Focal length along u, px.
    pub fx: f64,
    /// Focal length along v, px.
    pub fy: f64,
    /// Principal point u, px.
    pub cx: f64,
    /// Principal point v, px.
    pub cy: f64,
    /// Radial k1, k2, k3 and tangential p1, p2 (OpenCV order k1 k2 p1 p2 k3).
    pub dist: [f64; 5],
}

impl Lens {
    /// The lens with a camera's parameter values.
    pub fn of(c: &CameraModel) -> Self {
        Self {
            fx: c.fx,
            fy: c.fy,
            cx: c.cx,
            cy: c.cy,
            dist: c.dist,
        }
    }

    /// No distortion at all (rays are then affine in the pixel).
    pub fn is_pinhole(&self) -> bool {
        self.dist.iter().all(|d| *d == 0.0)
    }

    /// Distorted normalised coordinates of ideal ones (the model above).
    pub fn distort(&self, x: f64, y: f64) -> (f64, f64) {
        let [k1, k2, p1, p2, k3] = self.dist;
        let r2 = x * x + y * y;
        let radial = 1.0 + k1 * r2 + k2 * r2 * r2 + k3 * r2 * r2 * r2;
        (
            x * radial + 2.0 * p1 * x * y + p2 * (r2 + 2.0 * x * x),
            y * radial + p1 * (r2 + 2.0 * y * y) + 2.0 * p2 * x * y,
        )
    }

    /// Pixel of a camera-frame point; `None` at or behind the camera centre.
    pub fn project(&self, p: [f64; 3]) -> Option<[f64; 2]> {
        if p[2] <= 1e-12 || !p.iter().all(|v| v.is_finite()) {
            return None;
        }
        let (xd, yd) = self.distort(p[0] / p[2], p[1] / p[2]);
        Some([self.fx * xd + self.cx, self.fy * yd + self.cy])
    }

    /// Ideal normalised coordinates (x/z, y/z) of the ray that lands on pixel (u, v).
    pub fn ray(&self, u: f64, v: f64) -> [f64; 2] {
        let (tx, ty) = ((u - self.cx) / self.fx, (v - self.cy) / self.fy);
        if self.is_pinhole() {
            return [tx, ty];
        }
        let [k1, k2, p1, p2, k3] = self.dist;
        // OpenCV's fixed-point iteration.
        let (mut x, mut y) = (tx, ty);
        for _ in 0..20 {
            let r2 = x * x + y * y;
            let radial = 1.0 + k1 * r2 + k2 * r2 * r2 + k3 * r2 * r2 * r2;
            if !(radial.is_finite() && radial > 0.05) {
                break;
            }
            let dx = 2.0 * p1 * x * y + p2 * (r2 + 2.0 * x * x);
            let dy = p1 * (r2 + 2.0 * y * y) + 2.0 * p2 * x * y;
            let (nx, ny) = ((tx - dx) / radial, (ty - dy) / radial);
            let step = (nx - x).abs().max((ny - y).abs());
            (x, y) = (nx, ny);
            // Converged to far below what Gauss–Newton polishes next.
            if step < 1e-12 {
                break;
            }
        }
        // Gauss–Newton on the residual, central-difference Jacobian.
        let tol = 1e-9 / self.fx.abs().max(self.fy.abs()).max(1.0);
        for _ in 0..30 {
            let (fx0, fy0) = self.distort(x, y);
            let (rx, ry) = (fx0 - tx, fy0 - ty);
            if rx.abs().max(ry.abs()) < tol {
                break;
            }
            let h = 1e-7 * (1.0 + x.abs().max(y.abs()));
            let (ax, ay) = self.distort(x + h, y);
            let (bx, by) = self.distort(x - h, y);
            let (cx, cy) = self.distort(x, y + h);
            let (dx, dy) = self.distort(x, y - h);
            let (j11, j21) = ((ax - bx) / (2.0 * h), (ay - by) / (2.0 * h));
            let (j12, j22) = ((cx - dx) / (2.0 * h), (cy - dy) / (2.0 * h));
            let det = j11 * j22 - j12 * j21;
            if det.abs() < 1e-12 || !det.is_finite() {
                break;
            }
            let sx = (j22 * rx - j12 * ry) / det;
            let sy = (-j21 * rx + j11 * ry) / det;
            // Damp steps far outside the polynomial's valid field.
            let n = (sx * sx + sy * sy).sqrt();
            let k = if n > 0.5 { 0.5 / n } else { 1.0 };
            x -= k * sx;
            y -= k * sy;
        }
        [x, y]
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn lens() -> Lens {
        Lens {
            fx: 458.5,
            fy: 457.855,
            cx: 258.7735,
            cy: 252.308,
            dist: [-0.25, 0.08, 0.0011, -0.0006, -0.01],
        }
    }

    #[test]
    fn the_ray_of_a_pixel_projects_back_onto_it() {
        let l = lens();
        let mut worst: f64 = 0.0;
        for v in (0..512).step_by(17) {
            for u in (0..512).step_by(13) {
                let (u, v) = (u as f64 + 0.3, v as f64 - 0.2);
                let [x, y] = l.ray(u, v);
                let p = l.project([x * 2.0, y * 2.0, 2.0]).unwrap();
                worst = worst.max((p[0] - u).hypot(p[1] - v));
            }
        }
        assert!(worst < 1e-6, "round trip off by {worst} px");
    }

    #[test]
    fn a_pinhole_lens_is_affine_and_the_centre_maps_to_the_axis() {
        let l = Lens {
            dist: [0.0; 5],
            ..lens()
        };
        assert!(l.is_pinhole());
        let [x, y] = l.ray(l.cx + l.fx * 0.1, l.cy - l.fy * 0.2);
        assert!((x - 0.1).abs() < 1e-15 && (y + 0.2).abs() < 1e-15);
        let d = lens();
        let [x, y] = d.ray(d.cx, d.cy);
        assert!(x.abs() < 1e-12 && y.abs() < 1e-12);
        // Barrel distortion (k1 < 0): an off-axis point lands nearer the centre than a pinhole's.
        let p = d.project([0.3, 0.0, 1.0]).unwrap();
        assert!(
            p[0] - d.cx < 0.3 * d.fx && p[0] - d.cx > 0.25 * d.fx,
            "{p:?}"
        );
        assert!(d.project([0.0, 0.0, -1.0]).is_none());
    }
}
