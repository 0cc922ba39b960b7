//! Both planar-pose solutions of a tag from its corners (IPPE, Collins & Bartoli 2014): the
//! homography's Jacobian at the tag centre fixes two rotations; beyond the paper (docs/fusion.md, the flip).
//!
//! A small planar target seen in perspective has two poses that explain its image almost
//! equally well: the true one and one tilted the other way about the line of sight. AprilTag's
//! `estimate_tag_pose` returns the one with the lower reprojection error, which at long range
//! and with blur is the wrong one often enough to flip the estimate by several degrees. The
//! fused estimator starts from both and keeps the one the ToF plane supports.
//!
//! Derivation (ours, in the notation of the code): with the model point at the origin, its
//! image `v = (p, q, 1)` and the Jacobian `J` of the model-to-image map there satisfy
//! `M·R₁₂ = t_z·J`, where `M = [[1, 0, −p], [0, 1, −q]]` and `R₁₂` are the first two columns of
//! the rotation. Rotating the camera frame by `R_v` (taking `v` to +z) makes `M·R_vᵀ = [B | 0]`,
//! so the top 2×2 block of `R_v·R₁₂` is `t_z·B⁻¹J` and its third row `b` obeys
//! `t_z²·ÃᵀÃ + bᵀb = I` (Ã = B⁻¹J): `t_z = 1/σ_max(Ã)` and `b` is fixed up to its sign — the
//! two solutions. The translation of each then follows by linear least squares over all points.

use crate::camera::CameraModel;
use crate::kabsch::tag_square;
use crate::pose::Pose;
use nalgebra::{
    Matrix2, Matrix3, Point2, Rotation3, SMatrix, SVector, Translation3, Unit, UnitQuaternion,
    Vector2, Vector3,
};

/// One planar-pose solution and how well it explains the corners.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PlanarPose {
    /// Tag → camera pose.
    pub pose: Pose,
    /// RMS reprojection error over the corners through the full camera model (px).
    pub reproj_rms_px: f64,
}

/// Homography mapping model points (x, y) to image points (u, v), normalised so `H[(2, 2)] = 1`,
/// by least squares over ≥ 4 correspondences (DLT with h₂₂ fixed; the model origin must be
/// visible, which it is for any tag in front of the camera).
pub fn homography(model: &[Vector2<f64>], image: &[Vector2<f64>]) -> Option<Matrix3<f64>> {
    let n = model.len();
    if n < 4 || image.len() != n {
        return None;
    }
    // Condition both point sets: centroid to the origin, mean distance √2.
    let norm = |pts: &[Vector2<f64>]| -> Option<Matrix3<f64>> {
        let c = pts.iter().fold(Vector2::zeros(), |a, p| a + p) / n as f64;
        let d = pts.iter().map(|p| (p - c).norm()).sum::<f64>() / n as f64;
        if d.is_nan() || d < 1e-15 {
            return None;
        }
        let s = std::f64::consts::SQRT_2 / d;
        Some(Matrix3::new(
            s,
            0.0,
            -s * c.x,
            0.0,
            s,
            -s * c.y,
            0.0,
            0.0,
            1.0,
        ))
    };
    let tm = norm(model)?;
    let ti = norm(image)?;
    let tr = |t: &Matrix3<f64>, p: &Vector2<f64>| {
        let q = t * Vector3::new(p.x, p.y, 1.0);
        Vector2::new(q.x, q.y)
    };
    let mut ata = SMatrix::<f64, 8, 8>::zeros();
    let mut atb = SVector::<f64, 8>::zeros();
    for (m, i) in model.iter().zip(image) {
        let (x, y) = {
            let q = tr(&tm, m);
            (q.x, q.y)
        };
        let (u, v) = {
            let q = tr(&ti, i);
            (q.x, q.y)
        };
        let r1 = SVector::<f64, 8>::from_column_slice(&[x, y, 1.0, 0.0, 0.0, 0.0, -u * x, -u * y]);
        let r2 = SVector::<f64, 8>::from_column_slice(&[0.0, 0.0, 0.0, x, y, 1.0, -v * x, -v * y]);
        ata += r1 * r1.transpose() + r2 * r2.transpose();
        atb += r1 * u + r2 * v;
    }
    let h = ata.cholesky()?.solve(&atb);
    let hn = Matrix3::new(h[0], h[1], h[2], h[3], h[4], h[5], h[6], h[7], 1.0);
    let full = ti.try_inverse()? * hn * tm;
    let s = full[(2, 2)];
    if s.abs() < 1e-15 || !full.iter().all(|v| v.is_finite()) {
        return None;
    }
    Some(full / s)
}

/// A rotation taking the unit vector `v` to +z (the identity when `v` already is +z).
fn rotation_to_z(v: &Vector3<f64>) -> Matrix3<f64> {
    let v = v.normalize();
    let axis = v.cross(&Vector3::z());
    let s = axis.norm();
    let c = v.z;
    if s < 1e-15 {
        return if c > 0.0 {
            Matrix3::identity()
        } else {
            Rotation3::from_axis_angle(&Vector3::x_axis(), std::f64::consts::PI).into_inner()
        };
    }
    Rotation3::from_axis_angle(&Unit::new_normalize(axis), s.atan2(c)).into_inner()
}

/// The two rotations IPPE gives for image point `(p, q)` of the model origin and the 2×2 Jacobian
/// `j` of the model-to-normalised-image map there (see the module comment).
pub fn ippe_rotations(p: f64, q: f64, j: &Matrix2<f64>) -> Option<[Matrix3<f64>; 2]> {
    let rv = rotation_to_z(&Vector3::new(p, q, 1.0));
    let m = SMatrix::<f64, 2, 3>::new(1.0, 0.0, -p, 0.0, 1.0, -q);
    let mr = m * rv.transpose();
    let b = Matrix2::new(mr[(0, 0)], mr[(0, 1)], mr[(1, 0)], mr[(1, 1)]);
    let a = b.try_inverse()? * j;
    let gamma = a.svd(false, false).singular_values.max();
    if !(gamma.is_finite() && gamma > 1e-15) {
        return None;
    }
    let rt = a / gamma;
    let b0 = (1.0 - rt[(0, 0)].powi(2) - rt[(1, 0)].powi(2))
        .max(0.0)
        .sqrt();
    let mut b1 = (1.0 - rt[(0, 1)].powi(2) - rt[(1, 1)].powi(2))
        .max(0.0)
        .sqrt();
    // Off-diagonal of I − R̃ᵀR̃ is b0·b1: it fixes the relative sign.
    if -(rt[(0, 0)] * rt[(0, 1)] + rt[(1, 0)] * rt[(1, 1)]) < 0.0 {
        b1 = -b1;
    }
    let build = |sgn: f64| -> Matrix3<f64> {
        let c1 = Vector3::new(rt[(0, 0)], rt[(1, 0)], sgn * b0);
        let c2 = Vector3::new(rt[(0, 1)], rt[(1, 1)], sgn * b1);
        let c3 = c1.cross(&c2);
        rv.transpose() * Matrix3::from_columns(&[c1, c2, c3])
    };
    Some([build(1.0), build(-1.0)])
}

/// Translation that best explains `image` (normalised coordinates) for model points on z = 0
/// under rotation `r`: linear least squares of `u·(r₃·X + t_z) = r₁·X + t_x` (and v alike).
pub fn planar_translation(
    r: &Matrix3<f64>,
    model: &[Vector2<f64>],
    image: &[Vector2<f64>],
) -> Option<Vector3<f64>> {
    let mut ata = Matrix3::zeros();
    let mut atb = Vector3::zeros();
    for (m, i) in model.iter().zip(image) {
        let x = r * Vector3::new(m.x, m.y, 0.0);
        let rows = [
            (Vector3::new(1.0, 0.0, -i.x), i.x * x.z - x.x),
            (Vector3::new(0.0, 1.0, -i.y), i.y * x.z - x.y),
        ];
        for (a, b) in rows {
            ata += a * a.transpose();
            atb += a * b;
        }
    }
    let t = ata.try_inverse()? * atb;
    t.iter().all(|v| v.is_finite()).then_some(t)
}

/// Both planar poses of model points on the tag plane (z = 0) from their undistorted,
/// normalised image coordinates. The model is centred on its centroid for the Jacobian, so
/// any planar layout works; results are in the original model frame.
pub fn ippe_planar(model: &[Vector2<f64>], image: &[Vector2<f64>]) -> Option<[Pose; 2]> {
    let n = model.len();
    if n < 4 || image.len() != n {
        return None;
    }
    let c = model.iter().fold(Vector2::zeros(), |a, p| a + p) / n as f64;
    let centred: Vec<Vector2<f64>> = model.iter().map(|p| p - c).collect();
    let h = homography(&centred, image)?;
    // Image of the (centred) origin and the Jacobian of the map there.
    let (p, q) = (h[(0, 2)], h[(1, 2)]);
    let j = Matrix2::new(
        h[(0, 0)] - p * h[(2, 0)],
        h[(0, 1)] - p * h[(2, 1)],
        h[(1, 0)] - q * h[(2, 0)],
        h[(1, 1)] - q * h[(2, 1)],
    );
    let rots = ippe_rotations(p, q, &j)?;
    let mut out = [Pose::identity(); 2];
    for (k, r) in rots.iter().enumerate() {
        let t = planar_translation(r, &centred, image)?;
        // Undo the centring: X_centred = X − c  ⇒  t_original = t − R·c.
        let t0 = t - r * Vector3::new(c.x, c.y, 0.0);
        let rot = UnitQuaternion::from_rotation_matrix(&Rotation3::from_matrix_unchecked(*r));
        out[k] = Pose::from_parts(Translation3::from(t0), rot);
    }
    Some(out)
}

/// RMS reprojection error (px) of the tag square of edge `tag_size_m` under `pose`.
pub fn reprojection_rms(
    cam: &CameraModel,
    pose: &Pose,
    corners: &[Point2<f64>; 4],
    tag_size_m: f64,
) -> f64 {
    let sq = tag_square(tag_size_m);
    let mut s = 0.0;
    for (x, c) in sq.iter().zip(corners) {
        match cam.project(&(pose.rotation * x + pose.translation.vector)) {
            Some(p) => s += (p - c).norm_squared(),
            None => return f64::INFINITY,
        }
    }
    (s / 4.0).sqrt()
}

/// Both planar poses of a square tag of edge `tag_size_m` from its four detected corners
/// (pixels as docs/conventions.md defines them, detection order), best reprojection first. Solutions with the tag behind the
/// camera are dropped.
pub fn tag_pose_candidates(
    cam: &CameraModel,
    corners: &[Point2<f64>; 4],
    tag_size_m: f64,
) -> Vec<PlanarPose> {
    if !(tag_size_m > 0.0 && tag_size_m.is_finite()) {
        return Vec::new();
    }
    let model: Vec<Vector2<f64>> = tag_square(tag_size_m)
        .iter()
        .map(|p| Vector2::new(p.x, p.y))
        .collect();
    let image: Vec<Vector2<f64>> = corners
        .iter()
        .map(|c| cam.undistort_to_normalized(*c))
        .collect();
    let Some(poses) = ippe_planar(&model, &image) else {
        return Vec::new();
    };
    let mut v: Vec<PlanarPose> = poses
        .iter()
        .filter(|p| p.translation.vector.z > 0.0)
        .map(|p| PlanarPose {
            pose: *p,
            reproj_rms_px: reprojection_rms(cam, p, corners, tag_size_m),
        })
        .filter(|p| p.reproj_rms_px.is_finite())
        .collect();
    v.sort_by(|a, b| a.reproj_rms_px.total_cmp(&b.reproj_rms_px));
    v
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::pose::from_euler_rpy;

    fn project_all(cam: &CameraModel, pose: &Pose, size: f64) -> [Point2<f64>; 4] {
        tag_square(size).map(|q| {
            cam.project(&(pose.rotation * q + pose.translation.vector))
                .unwrap()
        })
    }

    #[test]
    fn homography_maps_model_to_image() {
        let model = [
            Vector2::new(-1.0, 1.0),
            Vector2::new(1.0, 1.0),
            Vector2::new(1.0, -1.0),
            Vector2::new(-1.0, -1.0),
        ];
        let h0 = Matrix3::new(0.8, 0.1, 0.05, -0.2, 0.9, -0.03, 0.1, -0.05, 1.0);
        let image: Vec<Vector2<f64>> = model
            .iter()
            .map(|m| {
                let q = h0 * Vector3::new(m.x, m.y, 1.0);
                Vector2::new(q.x / q.z, q.y / q.z)
            })
            .collect();
        let h = homography(&model, &image).unwrap();
        assert!((h - h0).norm() < 1e-10, "{h}");
    }

    #[test]
    fn one_solution_is_the_truth_and_the_other_the_mirror_about_the_line_of_sight() {
        let cam = CameraModel {
            dist: [-0.15, 0.03, 0.0008, -0.0004, 0.0],
            ..CameraModel::paper_default()
        };
        for (k, (roll, pitch, yaw, x, y, z)) in [
            (0.10, -0.05, 0.4, 0.03, -0.02, 1.2),
            (-0.2, 0.15, -2.0, -0.3, 0.2, 2.5),
            (0.02, 0.01, 3.0, 0.0, 0.0, 3.0),
            (0.3, 0.0, 0.0, 0.1, 0.1, 0.8),
        ]
        .into_iter()
        .enumerate()
        {
            let truth =
                Pose::from_parts(Translation3::new(x, y, z), from_euler_rpy(roll, pitch, yaw));
            let corners = project_all(&cam, &truth, 0.2);
            let c = tag_pose_candidates(&cam, &corners, 0.2);
            assert_eq!(c.len(), 2, "case {k}");
            // Exact corners: the best solution is the truth to numerical precision.
            assert!(
                c[0].reproj_rms_px < 1e-8,
                "case {k}: {}",
                c[0].reproj_rms_px
            );
            assert!(
                c[0].pose.rotation.angle_to(&truth.rotation) < 1e-8,
                "case {k}"
            );
            assert!(
                (c[0].pose.translation.vector - truth.translation.vector).norm() < 1e-8,
                "case {k}"
            );
            // The other: tag normals mirrored about the viewing ray of the tag centre.
            let ray = truth.translation.vector.normalize();
            let n_true = truth.rotation * Vector3::z();
            let mirrored = 2.0 * ray.dot(&n_true) * ray - n_true;
            let n_other = c[1].pose.rotation * Vector3::z();
            assert!(
                n_other.angle(&mirrored) < 0.02,
                "case {k}: other normal {n_other:?} vs mirror {mirrored:?}"
            );
        }
    }

    #[test]
    fn fronto_parallel_tag_has_a_double_root() {
        let cam = CameraModel::paper_default();
        let truth = Pose::from_parts(Translation3::new(0.0, 0.0, 1.5), UnitQuaternion::identity());
        let corners = project_all(&cam, &truth, 0.2);
        let c = tag_pose_candidates(&cam, &corners, 0.2);
        assert!(!c.is_empty());
        assert!(c[0].pose.rotation.angle_to(&truth.rotation) < 1e-7);
    }

    #[test]
    fn degenerate_input_gives_nothing() {
        let cam = CameraModel::paper_default();
        let p = Point2::new(100.0, 100.0);
        assert!(tag_pose_candidates(&cam, &[p; 4], 0.2).is_empty());
        let corners = project_all(
            &cam,
            &Pose::from_parts(Translation3::new(0.0, 0.0, 1.0), UnitQuaternion::identity()),
            0.2,
        );
        assert!(tag_pose_candidates(&cam, &corners, -1.0).is_empty());
    }
}
