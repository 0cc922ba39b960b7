//! Closed-form intrinsics (step 3): Zhang's constraints on B = K⁻ᵀK⁻¹ from the homographies, and
//! OpenCV's focal-only form with the principal point fixed, the fallback.

use nalgebra::{DMatrix, DVector, Matrix3};

/// Zhang's v_ij row: hᵢᵀ B hⱼ = v_ij · b with b = (B11, B12, B22, B13, B23, B33).
fn v_row(h: &Matrix3<f64>, i: usize, j: usize) -> [f64; 6] {
    let hi = h.column(i);
    let hj = h.column(j);
    [
        hi[0] * hj[0],
        hi[0] * hj[1] + hi[1] * hj[0],
        hi[1] * hj[1],
        hi[2] * hj[0] + hi[0] * hj[2],
        hi[2] * hj[1] + hi[1] * hj[2],
        hi[2] * hj[2],
    ]
}

/// Closed-form K from homographies (Zhang 2000, appendix B), skew constrained to 0.
///
/// Image points are first mapped by an affine normalisation so that B's entries are of one
/// scale; K is mapped back. Returns (fx, fy, cx, cy).
pub(super) fn closed_form_zhang(hs: &[Matrix3<f64>], width: u32, height: u32) -> Option<[f64; 4]> {
    let s = 2.0 / (width as f64 + height as f64);
    let (c0, r0) = ((width as f64 - 1.0) / 2.0, (height as f64 - 1.0) / 2.0);
    let t = Matrix3::new(s, 0.0, -s * c0, 0.0, s, -s * r0, 0.0, 0.0, 1.0);
    let mut v = DMatrix::zeros(2 * hs.len() + 1, 6);
    for (k, h) in hs.iter().enumerate() {
        let hn = t * h;
        let hn = hn / hn.norm();
        let v12 = v_row(&hn, 0, 1);
        let v11 = v_row(&hn, 0, 0);
        let v22 = v_row(&hn, 1, 1);
        for c in 0..6 {
            v[(2 * k, c)] = v12[c];
            v[(2 * k + 1, c)] = v11[c] - v22[c];
        }
    }
    // Zero skew: B12 = 0, as a heavily weighted row.
    v[(2 * hs.len(), 1)] = 10.0;
    let vtv = v.tr_mul(&v);
    let eig = vtv.symmetric_eigen();
    let (imin, _) = eig
        .eigenvalues
        .iter()
        .enumerate()
        .min_by(|a, b| a.1.total_cmp(b.1))?;
    let mut b: Vec<f64> = eig.eigenvectors.column(imin).iter().copied().collect();
    if b[0] < 0.0 {
        b.iter_mut().for_each(|x| *x = -*x);
    }
    let (b11, b12, b22, b13, b23, b33) = (b[0], b[1], b[2], b[3], b[4], b[5]);
    let den = b11 * b22 - b12 * b12;
    if b11 <= 0.0 || den <= 0.0 {
        return None;
    }
    let v0 = (b12 * b13 - b11 * b23) / den;
    let lambda = b33 - (b13 * b13 + v0 * (b12 * b13 - b11 * b23)) / b11;
    if lambda / b11 <= 0.0 {
        return None;
    }
    let alpha = (lambda / b11).sqrt();
    let beta = (lambda * b11 / den).sqrt();
    let gamma = -b12 * alpha * alpha * beta / lambda;
    let u0 = gamma * v0 / beta - b13 * alpha * alpha / lambda;
    let k = [alpha / s, beta / s, u0 / s + c0, v0 / s + r0];
    k.iter().all(|x| x.is_finite()).then_some(k)
}

/// Focal lengths from homographies with the principal point fixed at (cx, cy) (OpenCV's
/// `initIntrinsicParams2D`): orthogonality and equal norm of the first two rotation columns.
pub(super) fn closed_form_focal(hs: &[Matrix3<f64>], cx: f64, cy: f64) -> Option<[f64; 2]> {
    let k0inv = Matrix3::new(1.0, 0.0, -cx, 0.0, 1.0, -cy, 0.0, 0.0, 1.0);
    let mut a = DMatrix::zeros(2 * hs.len(), 2);
    let mut rhs = DVector::zeros(2 * hs.len());
    for (k, h) in hs.iter().enumerate() {
        let g = k0inv * h;
        let g = g / g.norm();
        let (g1, g2) = (g.column(0), g.column(1));
        a[(2 * k, 0)] = g1[0] * g2[0];
        a[(2 * k, 1)] = g1[1] * g2[1];
        rhs[2 * k] = -g1[2] * g2[2];
        a[(2 * k + 1, 0)] = g1[0] * g1[0] - g2[0] * g2[0];
        a[(2 * k + 1, 1)] = g1[1] * g1[1] - g2[1] * g2[1];
        rhs[2 * k + 1] = -(g1[2] * g1[2] - g2[2] * g2[2]);
    }
    let sol = (a.tr_mul(&a)).try_inverse()? * a.tr_mul(&rhs);
    if sol[0] <= 0.0 || sol[1] <= 0.0 {
        return None;
    }
    Some([1.0 / sol[0].sqrt(), 1.0 / sol[1].sqrt()])
}
