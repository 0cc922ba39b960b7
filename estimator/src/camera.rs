//! Pinhole camera with OpenCV's distortion model (k1 k2 p1 p2 k3): project, distort, undistort.
//! Implements the camera model of the paper's §2.1 (eq. 1–5) in OpenCV's parameter order.

use nalgebra::{Matrix2, Matrix3, Point2, Vector2, Vector3};
use serde::{Deserialize, Serialize};

/// Distortion coefficients in OpenCV's order `[k1, k2, p1, p2, k3]`.
pub type Distortion = [f64; 5];

/// Why a camera's numbers cannot be used: the field at fault and what is wrong with it.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[error("field `{field}`: {msg}")]
pub struct CameraError {
    /// The field at fault (`fx`, `cx`, `distortion[0]`, `width` …).
    pub field: String,
    /// What is wrong.
    pub msg: String,
}

fn cam_err(field: impl Into<String>, msg: impl Into<String>) -> CameraError {
    CameraError {
        field: field.into(),
        msg: msg.into(),
    }
}

/// Largest |k1|, |k2|, |k3| accepted: far beyond any lens the pinhole + Brown model fits
/// (fisheye lenses need another model), small enough that the polynomial stays meaningful.
pub const MAX_RADIAL_COEFF: f64 = 1e3;

/// Largest |p1|, |p2| accepted: real lenses are at 1e-3; 0.1 is already a tilted sensor.
pub const MAX_TANGENTIAL_COEFF: f64 = 0.1;

/// A calibrated camera: image size, intrinsics and lens distortion.
///
/// Pixel origin: the centre of the top-left pixel is (0, 0), u right, v down (docs/conventions.md).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct CameraModel {
    /// Image width in pixels.
    pub width: u32,
    /// Image height in pixels.
    pub height: u32,
    /// Focal length along u, pixels.
    pub fx: f64,
    /// Focal length along v, pixels.
    pub fy: f64,
    /// Principal point u, pixels.
    pub cx: f64,
    /// Principal point v, pixels.
    pub cy: f64,
    /// Distortion `[k1, k2, p1, p2, k3]`.
    #[serde(default)]
    pub dist: Distortion,
}

impl CameraModel {
    /// The paper's camera (docs/architecture.md): 512×512, K = [458.5 0 258.7735; 0 457.855 252.308].
    pub fn paper_default() -> Self {
        Self {
            width: 512,
            height: 512,
            fx: 458.5,
            fy: 457.855,
            cx: 258.7735,
            cy: 252.308,
            dist: [0.0; 5],
        }
    }

    /// Check every number before anything uses it (the C AprilTag library aborts on NaN, zero
    /// or non-finite intrinsics): size > 0; fx, fy finite and > 0; the principal point finite and
    /// inside the image; distortion finite, within [`MAX_RADIAL_COEFF`] /
    /// [`MAX_TANGENTIAL_COEFF`], and its radial map (eq. 3) increasing out to the image's
    /// corners, so that every pixel has one undistorted ray.
    pub fn validate(&self) -> Result<(), CameraError> {
        if self.width == 0 || self.height == 0 {
            return Err(cam_err(
                if self.width == 0 { "width" } else { "height" },
                format!("image size {}x{} is empty", self.width, self.height),
            ));
        }
        for (f, v) in [("fx", self.fx), ("fy", self.fy)] {
            if !v.is_finite() {
                return Err(cam_err(f, format!("{v} is not a finite focal length (px)")));
            }
            if v <= 0.0 {
                return Err(cam_err(
                    f,
                    format!("{v} must be positive (a focal length in pixels)"),
                ));
            }
        }
        for (f, v, n) in [("cx", self.cx, self.width), ("cy", self.cy, self.height)] {
            if !v.is_finite() {
                return Err(cam_err(f, format!("{v} is not finite")));
            }
            // Pixel centres run from 0 to n − 1; the image's edges are half a pixel beyond.
            if !(-0.5..=n as f64 - 0.5).contains(&v) {
                return Err(cam_err(
                    f,
                    format!(
                        "principal point {v} px is outside the image (0..{} px)",
                        n as f64 - 1.0
                    ),
                ));
            }
        }
        const NAMES: [&str; 5] = ["k1", "k2", "p1", "p2", "k3"];
        for (i, &v) in self.dist.iter().enumerate() {
            let field = format!("distortion[{i}] ({})", NAMES[i]);
            if !v.is_finite() {
                return Err(cam_err(field, format!("{v} is not finite")));
            }
            let max = if i == 2 || i == 3 {
                MAX_TANGENTIAL_COEFF
            } else {
                MAX_RADIAL_COEFF
            };
            if v.abs() > max {
                return Err(cam_err(field, format!("|{v}| is beyond {max}")));
            }
        }
        // The radial map r_d = r (1 + k1 r² + k2 r⁴ + k3 r⁶) must rise until it reaches the
        // distorted radius of the farthest image corner; where it turns back first, pixels
        // beyond have no ray (or two) and undistortion is meaningless.
        let [k1, k2, _, _, k3] = self.dist;
        let corner = [(0.0, 0.0), (self.width as f64, 0.0)]
            .into_iter()
            .chain([
                (0.0, self.height as f64),
                (self.width as f64, self.height as f64),
            ])
            .map(|(u, v)| {
                let (x, y) = ((u - 0.5 - self.cx) / self.fx, (v - 0.5 - self.cy) / self.fy);
                (x * x + y * y).sqrt()
            })
            .fold(0.0, f64::max);
        let mut r: f64 = 0.0;
        let step = (corner / 2000.0).max(1e-6);
        while r * (1.0 + r * r * (k1 + r * r * (k2 + r * r * k3))) < corner {
            let r2 = r * r;
            let slope = 1.0 + r2 * (3.0 * k1 + r2 * (5.0 * k2 + 7.0 * k3 * r2));
            if slope <= 0.0 {
                return Err(cam_err(
                    "distortion",
                    format!(
                        "[k1, k2, k3] = [{k1}, {k2}, {k3}] fold the image over at r = {r:.3} \
                         (normalised) before its corners (r_d = {corner:.3}): not a lens this model fits \
                         (fit k3 = 0, or with views nearer the image's corners)"
                    ),
                ));
            }
            r += step;
            if r > 100.0 * corner.max(1.0) {
                break;
            }
        }
        Ok(())
    }

    /// The 3×3 intrinsic matrix K.
    pub fn k(&self) -> Matrix3<f64> {
        Matrix3::new(self.fx, 0.0, self.cx, 0.0, self.fy, self.cy, 0.0, 0.0, 1.0)
    }

    /// True when every distortion coefficient is zero.
    pub fn is_undistorted(&self) -> bool {
        self.dist.iter().all(|&d| d == 0.0)
    }

    /// Apply lens distortion to normalised image coordinates (x/z, y/z) (eq. 3–4, OpenCV model).
    pub fn distort_normalized(&self, p: Vector2<f64>) -> Vector2<f64> {
        let [k1, k2, p1, p2, k3] = self.dist;
        let (x, y) = (p.x, p.y);
        let r2 = x * x + y * y;
        let radial = 1.0 + r2 * (k1 + r2 * (k2 + r2 * k3));
        Vector2::new(
            x * radial + 2.0 * p1 * x * y + p2 * (r2 + 2.0 * x * x),
            y * radial + p1 * (r2 + 2.0 * y * y) + 2.0 * p2 * x * y,
        )
    }

    /// Jacobian of [`Self::distort_normalized`] with respect to (x, y).
    fn distort_jacobian(&self, p: Vector2<f64>) -> Matrix2<f64> {
        let [k1, k2, p1, p2, k3] = self.dist;
        let (x, y) = (p.x, p.y);
        let r2 = x * x + y * y;
        let radial = 1.0 + r2 * (k1 + r2 * (k2 + r2 * k3));
        // d radial / d r2
        let dr = k1 + r2 * (2.0 * k2 + 3.0 * k3 * r2);
        let dxx = radial + x * dr * 2.0 * x + 2.0 * p1 * y + p2 * 6.0 * x;
        let dxy = x * dr * 2.0 * y + 2.0 * p1 * x + p2 * 2.0 * y;
        let dyx = y * dr * 2.0 * x + p1 * 2.0 * x + 2.0 * p2 * y;
        let dyy = radial + y * dr * 2.0 * y + p1 * 6.0 * y + 2.0 * p2 * x;
        Matrix2::new(dxx, dxy, dyx, dyy)
    }

    /// Normalised (distorted) coordinates → pixel (eq. 5).
    pub fn normalized_to_pixel(&self, d: Vector2<f64>) -> Point2<f64> {
        Point2::new(self.fx * d.x + self.cx, self.fy * d.y + self.cy)
    }

    /// Pixel → normalised (still distorted) coordinates.
    pub fn pixel_to_distorted_normalized(&self, px: Point2<f64>) -> Vector2<f64> {
        Vector2::new((px.x - self.cx) / self.fx, (px.y - self.cy) / self.fy)
    }

    /// Project a camera-frame point to a pixel; `None` behind the camera (eq. 1–5).
    pub fn project(&self, p_cam: &Vector3<f64>) -> Option<Point2<f64>> {
        if p_cam.z <= 1e-12 {
            return None;
        }
        let n = Vector2::new(p_cam.x / p_cam.z, p_cam.y / p_cam.z);
        Some(self.normalized_to_pixel(self.distort_normalized(n)))
    }

    /// Undistort a pixel to normalised ideal coordinates (x/z, y/z).
    ///
    /// Newton iterations on the distortion map, converged to 1e-6 px in the image
    /// (far tighter than OpenCV's fixed five fixed-point steps).
    pub fn undistort_to_normalized(&self, px: Point2<f64>) -> Vector2<f64> {
        let target = self.pixel_to_distorted_normalized(px);
        if self.is_undistorted() {
            return target;
        }
        let tol = 1e-7 / self.fx.abs().max(self.fy.abs()).max(1.0);
        let mut x = target;
        for _ in 0..50 {
            let r = self.distort_normalized(x) - target;
            if r.abs().max() < tol * 0.1 {
                break;
            }
            let j = self.distort_jacobian(x);
            let step = match j.try_inverse() {
                Some(ji) => ji * r,
                None => r,
            };
            // Damp absurd steps (far outside the valid field of the polynomial).
            let step = if step.norm() > 1.0 {
                step / step.norm()
            } else {
                step
            };
            x -= step;
        }
        x
    }

    /// Undistort a pixel to an ideal (distortion-free) pixel with the same K.
    pub fn undistort_pixel(&self, px: Point2<f64>) -> Point2<f64> {
        let n = self.undistort_to_normalized(px);
        self.normalized_to_pixel(n)
    }

    /// Unit-free ray direction (x/z, y/z, 1) through a pixel, in the camera frame.
    pub fn pixel_ray(&self, px: Point2<f64>) -> Vector3<f64> {
        let n = self.undistort_to_normalized(px);
        Vector3::new(n.x, n.y, 1.0)
    }

    /// The same camera with its distortion removed.
    pub fn without_distortion(&self) -> Self {
        Self {
            dist: [0.0; 5],
            ..*self
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn distorted() -> CameraModel {
        CameraModel {
            dist: [-0.28, 0.09, 0.0012, -0.0007, -0.012],
            ..CameraModel::paper_default()
        }
    }

    #[test]
    fn validate_accepts_real_cameras_and_names_the_bad_field() {
        CameraModel::paper_default().validate().unwrap();
        distorted().validate().unwrap();
        let bad = |f: fn(&mut CameraModel)| {
            let mut c = distorted();
            f(&mut c);
            c.validate().unwrap_err()
        };
        assert_eq!(bad(|c| c.fx = -458.5).field, "fx");
        assert_eq!(bad(|c| c.fx = f64::INFINITY).field, "fx");
        assert_eq!(bad(|c| c.fx = 0.0).field, "fx");
        assert_eq!(bad(|c| c.fy = f64::NAN).field, "fy");
        assert_eq!(bad(|c| c.cx = f64::NAN).field, "cx");
        assert_eq!(bad(|c| c.cy = 600.0).field, "cy");
        assert_eq!(bad(|c| c.cx = -3.0).field, "cx");
        assert_eq!(bad(|c| c.width = 0).field, "width");
        assert_eq!(bad(|c| c.dist[1] = f64::NAN).field, "distortion[1] (k2)");
        assert_eq!(bad(|c| c.dist[3] = 0.5).field, "distortion[3] (p2)");
        assert_eq!(bad(|c| c.dist[0] = 1e9).field, "distortion[0] (k1)");
        // k1 = −2 turns the radial map back at r ≈ 0.41, inside this image (corner r ≈ 0.79).
        let e = bad(|c| c.dist = [-2.0, 0.0, 0.0, 0.0, 0.0]);
        assert_eq!(e.field, "distortion", "{e}");
        assert!(e.msg.contains("fold"), "{e}");
        // The same k1 on a narrow view (long focal length) never reaches the fold: accepted.
        let mut tele = distorted();
        tele.dist = [-2.0, 0.0, 0.0, 0.0, 0.0];
        tele.fx = 4000.0;
        tele.fy = 4000.0;
        tele.validate().unwrap();
    }

    #[test]
    fn project_centre_is_principal_point() {
        let c = distorted();
        let p = c.project(&Vector3::new(0.0, 0.0, 2.0)).unwrap();
        assert!((p.x - c.cx).abs() < 1e-12 && (p.y - c.cy).abs() < 1e-12);
    }

    #[test]
    fn undistort_inverts_distort_over_the_image() {
        let c = distorted();
        let mut worst: f64 = 0.0;
        for iu in 0..=16 {
            for iv in 0..=16 {
                let px = Point2::new(iu as f64 * 511.0 / 16.0, iv as f64 * 511.0 / 16.0);
                let n = c.undistort_to_normalized(px);
                let back = c.normalized_to_pixel(c.distort_normalized(n));
                worst = worst.max((back - px).norm());
            }
        }
        assert!(worst < 1e-6, "worst round trip {worst} px");
    }

    #[test]
    fn jacobian_matches_finite_differences() {
        let c = distorted();
        let p = Vector2::new(0.31, -0.22);
        let j = c.distort_jacobian(p);
        let h = 1e-7;
        for k in 0..2 {
            let mut dp = Vector2::zeros();
            dp[k] = h;
            let fd = (c.distort_normalized(p + dp) - c.distort_normalized(p - dp)) / (2.0 * h);
            assert!((fd - j.column(k)).norm() < 1e-6);
        }
    }
}
