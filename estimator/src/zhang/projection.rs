//! The camera model the refinement fits: θ = (fx, fy, cx, cy, skew, k1, k2, p1, p2, k3), OpenCV's
//! pinhole and distortion (paper eq. 1–5), projection with its Jacobians, and per-view residuals.

use crate::camera::CameraModel;
use crate::pose::Pose;
use nalgebra::{Matrix3, Point2, Vector2, Vector3};

/// Indices of the full intrinsic vector θ = (fx, fy, cx, cy, skew, k1, k2, p1, p2, k3).
pub(super) const NI: usize = 10;

/// Project a board point with θ and a pose; optionally the Jacobians ∂(u,v)/∂θ and ∂(u,v)/∂(δω, δt)
/// (left-multiplicative rotation step).
#[allow(clippy::type_complexity)]
pub(super) fn project(
    th: &[f64; NI],
    rot: &Matrix3<f64>,
    t: &Vector3<f64>,
    xb: &Point2<f64>,
    with_jac: bool,
) -> Option<([f64; 2], [[f64; NI]; 2], [[f64; 6]; 2])> {
    let a = rot * Vector3::new(xb.x, xb.y, 0.0);
    let p = a + t;
    if p.z <= 1e-9 {
        return None;
    }
    let (fx, fy, _cx, _cy, s) = (th[0], th[1], th[2], th[3], th[4]);
    let (k1, k2, p1, p2, k3) = (th[5], th[6], th[7], th[8], th[9]);
    let iz = 1.0 / p.z;
    let x = p.x * iz;
    let y = p.y * iz;
    let r2 = x * x + y * y;
    let r4 = r2 * r2;
    let r6 = r4 * r2;
    let radial = 1.0 + k1 * r2 + k2 * r4 + k3 * r6;
    let xd = x * radial + 2.0 * p1 * x * y + p2 * (r2 + 2.0 * x * x);
    let yd = y * radial + p1 * (r2 + 2.0 * y * y) + 2.0 * p2 * x * y;
    let uv = [fx * xd + s * yd + th[2], fy * yd + th[3]];
    if !with_jac {
        return Some((uv, [[0.0; NI]; 2], [[0.0; 6]; 2]));
    }
    let mut ji = [[0.0; NI]; 2];
    // ∂(xd, yd)/∂(k1, k2, p1, p2, k3)
    let dxd = [x * r2, x * r4, 2.0 * x * y, r2 + 2.0 * x * x, x * r6];
    let dyd = [y * r2, y * r4, r2 + 2.0 * y * y, 2.0 * x * y, y * r6];
    ji[0][0] = xd;
    ji[0][2] = 1.0;
    ji[0][4] = yd;
    ji[1][1] = yd;
    ji[1][3] = 1.0;
    for k in 0..5 {
        ji[0][5 + k] = fx * dxd[k] + s * dyd[k];
        ji[1][5 + k] = fy * dyd[k];
    }
    // ∂(xd, yd)/∂(x, y)
    let dr = k1 + 2.0 * k2 * r2 + 3.0 * k3 * r4;
    let dxx = radial + 2.0 * x * x * dr + 2.0 * p1 * y + 6.0 * p2 * x;
    let dxy = 2.0 * x * y * dr + 2.0 * p1 * x + 2.0 * p2 * y;
    let dyx = 2.0 * x * y * dr + 2.0 * p1 * x + 2.0 * p2 * y;
    let dyy = radial + 2.0 * y * y * dr + 6.0 * p1 * y + 2.0 * p2 * x;
    let du = [fx * dxx + s * dyx, fx * dxy + s * dyy];
    let dv = [fy * dyx, fy * dyy];
    // ∂(x, y)/∂P
    let dn = [[iz, 0.0, -x * iz], [0.0, iz, -y * iz]];
    let mut dp = [[0.0; 3]; 2];
    for c in 0..3 {
        dp[0][c] = du[0] * dn[0][c] + du[1] * dn[1][c];
        dp[1][c] = dv[0] * dn[0][c] + dv[1] * dn[1][c];
    }
    // ∂P/∂δω = −[a]×, ∂P/∂δt = I
    let ax = [[0.0, -a.z, a.y], [a.z, 0.0, -a.x], [-a.y, a.x, 0.0]];
    let mut jp = [[0.0; 6]; 2];
    for r in 0..2 {
        for c in 0..3 {
            jp[r][c] = -(dp[r][0] * ax[0][c] + dp[r][1] * ax[1][c] + dp[r][2] * ax[2][c]);
            jp[r][3 + c] = dp[r][c];
        }
    }
    Some((uv, ji, jp))
}

/// θ of a camera and skew.
pub(super) fn theta_of(c: &CameraModel, skew: f64) -> [f64; NI] {
    let d = c.dist;
    [c.fx, c.fy, c.cx, c.cy, skew, d[0], d[1], d[2], d[3], d[4]]
}

/// The camera of θ (skew dropped) at this image size.
pub(super) fn camera_of(th: &[f64; NI], width: u32, height: u32) -> CameraModel {
    CameraModel {
        width,
        height,
        fx: th[0],
        fy: th[1],
        cx: th[2],
        cy: th[3],
        dist: [th[5], th[6], th[7], th[8], th[9]],
    }
}

/// Per-corner residuals (projected − observed) of one view under a camera, skew and pose.
pub(super) fn view_residuals(
    camera: &CameraModel,
    skew: f64,
    pose: &Pose,
    object: &[Point2<f64>],
    observed: &[Point2<f64>],
) -> Vec<Vector2<f64>> {
    let th = theta_of(camera, skew);
    let rot = *pose.rotation.to_rotation_matrix().matrix();
    let t = pose.translation.vector;
    object
        .iter()
        .zip(observed)
        .map(|(xb, o)| match project(&th, &rot, &t, xb, false) {
            Some((uv, _, _)) => Vector2::new(uv[0] - o.x, uv[1] - o.y),
            None => Vector2::new(f64::INFINITY, f64::INFINITY),
        })
        .collect()
}
