//! Homographies and poses: Hartley-normalised DLT of board → image (steps 1–2), and a view's
//! board → camera pose from its homography and K (step 4).

use crate::pose::Pose;
use nalgebra::{
    DMatrix, Matrix3, Point2, Rotation3, Translation3, UnitQuaternion, Vector2, Vector3,
};

/// Hartley normalisation: translate the centroid to 0, scale the mean distance to √2.
fn normalising_transform(p: &[Point2<f64>]) -> Matrix3<f64> {
    let n = p.len().max(1) as f64;
    let c = p.iter().fold(Vector2::zeros(), |a, q| a + q.coords) / n;
    let d = p.iter().map(|q| (q.coords - c).norm()).sum::<f64>() / n;
    let s = if d > 1e-12 {
        std::f64::consts::SQRT_2 / d
    } else {
        1.0
    };
    Matrix3::new(s, 0.0, -s * c.x, 0.0, s, -s * c.y, 0.0, 0.0, 1.0)
}

/// `h` applied to `p` in homogeneous coordinates; `None` at infinity.
fn apply_h(h: &Matrix3<f64>, p: &Point2<f64>) -> Option<Point2<f64>> {
    let q = h * Vector3::new(p.x, p.y, 1.0);
    (q.z.abs() > 1e-300).then(|| Point2::new(q.x / q.z, q.y / q.z))
}

/// Homography `dst ~ H·src` by the normalised DLT (Hartley & Zisserman alg. 4.2); ≥ 4 points.
///
/// Returns `None` for fewer than four points or a degenerate (collinear) configuration.
/// H is scaled so that H₃₃ = 1 where possible.
pub(crate) fn homography_dlt(src: &[Point2<f64>], dst: &[Point2<f64>]) -> Option<Matrix3<f64>> {
    let n = src.len();
    if n < 4 || dst.len() != n {
        return None;
    }
    let ts = normalising_transform(src);
    let td = normalising_transform(dst);
    let mut a = DMatrix::zeros(2 * n, 9);
    for k in 0..n {
        let s = apply_h(&ts, &src[k])?;
        let d = apply_h(&td, &dst[k])?;
        let (x, y, u, v) = (s.x, s.y, d.x, d.y);
        let r0 = [-x, -y, -1.0, 0.0, 0.0, 0.0, u * x, u * y, u];
        let r1 = [0.0, 0.0, 0.0, -x, -y, -1.0, v * x, v * y, v];
        for c in 0..9 {
            a[(2 * k, c)] = r0[c];
            a[(2 * k + 1, c)] = r1[c];
        }
    }
    // Smallest right singular vector, from the 9×9 normal matrix (points are normalised, so the
    // squared condition number stays harmless).
    let ata = a.tr_mul(&a);
    let eig = ata.symmetric_eigen();
    let (imin, _) = eig
        .eigenvalues
        .iter()
        .enumerate()
        .min_by(|a, b| a.1.total_cmp(b.1))?;
    let (imax, _) = eig
        .eigenvalues
        .iter()
        .enumerate()
        .max_by(|a, b| a.1.total_cmp(b.1))?;
    // Degenerate when the null space is more than one-dimensional.
    let mut sorted: Vec<f64> = eig.eigenvalues.iter().copied().collect();
    sorted.sort_by(|a, b| a.total_cmp(b));
    if sorted[1] <= 1e-10 * eig.eigenvalues[imax].max(1e-300) {
        return None;
    }
    let h = eig.eigenvectors.column(imin);
    let hn = Matrix3::new(h[0], h[1], h[2], h[3], h[4], h[5], h[6], h[7], h[8]);
    let hd = td.try_inverse()? * hn * ts;
    let scale = if hd[(2, 2)].abs() > 1e-12 {
        hd[(2, 2)]
    } else {
        hd.norm()
    };
    let out = hd / scale;
    out.iter().all(|v| v.is_finite()).then_some(out)
}

/// Board → camera pose from a homography and K (Zhang §3.1), rotation orthonormalised by SVD.
pub(super) fn pose_from_homography(k: &Matrix3<f64>, h: &Matrix3<f64>) -> Option<Pose> {
    let a = k.try_inverse()? * h;
    let (a1, a2, a3) = (a.column(0), a.column(1), a.column(2));
    let mut lambda = 2.0 / (a1.norm() + a2.norm());
    if !lambda.is_finite() {
        return None;
    }
    if a3[2] * lambda < 0.0 {
        lambda = -lambda;
    }
    let r1 = a1 * lambda;
    let r2 = a2 * lambda;
    let r3 = r1.cross(&r2);
    let m = Matrix3::from_columns(&[r1, r2, r3]);
    let svd = m.svd(true, true);
    let (u, vt) = (svd.u?, svd.v_t?);
    let mut r = u * vt;
    if r.determinant() < 0.0 {
        let mut u2 = u;
        u2.column_mut(2).neg_mut();
        r = u2 * vt;
    }
    let rot = UnitQuaternion::from_rotation_matrix(&Rotation3::from_matrix_unchecked(r));
    Some(Pose::from_parts(Translation3::from(a3 * lambda), rot))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn dlt_recovers_an_exact_homography() {
        let h = Matrix3::new(1.2, 0.1, 30.0, -0.05, 0.9, 12.0, 1e-4, -2e-4, 1.0);
        let src: Vec<Point2<f64>> = (0..5)
            .flat_map(|r| (0..6).map(move |c| Point2::new(c as f64 * 10.0, r as f64 * 10.0)))
            .collect();
        let dst: Vec<Point2<f64>> = src.iter().map(|p| apply_h(&h, p).unwrap()).collect();
        let e = homography_dlt(&src, &dst).unwrap();
        assert!((e - h).abs().max() < 1e-9, "{e}");
        let collinear: Vec<Point2<f64>> = (0..6)
            .map(|i| Point2::new(i as f64, 2.0 * i as f64))
            .collect();
        assert!(homography_dlt(&collinear, &collinear).is_none());
    }
}
