//! Levenberg–Marquardt refinement (step 5): the joint reprojection problem over the free
//! intrinsics and every view's pose, and a single view's pose under fixed intrinsics.

use super::projection::{project, NI};
use super::CalibrationOptions;
use crate::lm::{self, LeastSquares, LmOptions};
use crate::pose::Pose;
use nalgebra::{
    DMatrix, DVector, Matrix3, Point2, Rotation3, Translation3, UnitQuaternion, Vector3,
};

/// θ = base + Σ xf[j]·cols[j]: free intrinsic parameters mapped linearly onto θ (ties, fixes).
#[derive(Debug, Clone)]
pub(super) struct IntrinsicMap {
    /// θ when every free parameter is 0.
    base: [f64; NI],
    /// θ per unit of each free parameter.
    pub(super) cols: Vec<[f64; NI]>,
}

impl IntrinsicMap {
    /// The free parameters `opts` leaves: fx, fy (or one f tied by the aspect ratio), cx, cy, skew,
    /// k1, k2, p1, p2, k3 unless fixed.
    pub(super) fn build(opts: &CalibrationOptions) -> Self {
        let mut cols = Vec::new();
        let unit = |i: usize| {
            let mut c = [0.0; NI];
            c[i] = 1.0;
            c
        };
        match opts.aspect_ratio {
            Some(r) => {
                let mut c = unit(0);
                c[1] = 1.0 / r;
                cols.push(c);
            }
            None => {
                cols.push(unit(0));
                cols.push(unit(1));
            }
        }
        cols.push(unit(2));
        cols.push(unit(3));
        if opts.estimate_skew {
            cols.push(unit(4));
        }
        cols.push(unit(5));
        cols.push(unit(6));
        if !opts.zero_tangential {
            cols.push(unit(7));
            cols.push(unit(8));
        }
        if !opts.fix_k3 {
            cols.push(unit(9));
        }
        Self {
            base: [0.0; NI],
            cols,
        }
    }

    /// No free parameter: θ fixed.
    fn fixed(theta: [f64; NI]) -> Self {
        Self {
            base: theta,
            cols: Vec::new(),
        }
    }

    /// θ of the free parameters.
    fn full(&self, xf: &[f64]) -> [f64; NI] {
        let mut t = self.base;
        for (c, x) in self.cols.iter().zip(xf) {
            for i in 0..NI {
                t[i] += c[i] * x;
            }
        }
        t
    }

    /// Least-squares free parameters reproducing `theta` (exact for θ in the map's range).
    fn free_from(&self, theta: &[f64; NI]) -> Vec<f64> {
        self.cols
            .iter()
            .map(|c| {
                let nn: f64 = c.iter().map(|v| v * v).sum();
                let d: f64 = c.iter().zip(theta).map(|(a, b)| a * b).sum();
                d / nn
            })
            .collect()
    }
}

/// Joint reprojection problem: x = [free intrinsics | (ω, t) per view].
pub(super) struct BundleProblem<'a> {
    /// Board points (z = 0).
    pub(super) object: &'a [Point2<f64>],
    /// Observed image points per view, in board order.
    pub(super) views: Vec<&'a [Point2<f64>]>,
    /// Free intrinsics → θ.
    pub(super) map: IntrinsicMap,
}

impl BundleProblem<'_> {
    /// Number of free intrinsics.
    fn nf(&self) -> usize {
        self.map.cols.len()
    }

    /// Rotation matrix and translation of view `v` in `x`.
    fn pose_of(&self, x: &DVector<f64>, v: usize) -> (Matrix3<f64>, Vector3<f64>) {
        let o = self.nf() + 6 * v;
        let w = Vector3::new(x[o], x[o + 1], x[o + 2]);
        let t = Vector3::new(x[o + 3], x[o + 4], x[o + 5]);
        (*Rotation3::new(w).matrix(), t)
    }

    /// θ of `x`.
    pub(super) fn theta(&self, x: &DVector<f64>) -> [f64; NI] {
        self.map.full(&x.as_slice()[..self.nf()])
    }

    /// `x` of θ and the view poses.
    pub(super) fn pack(&self, theta: &[f64; NI], poses: &[Pose]) -> DVector<f64> {
        let mut x = self.map.free_from(theta);
        for p in poses {
            let w = p.rotation.scaled_axis();
            let t = p.translation.vector;
            x.extend_from_slice(&[w.x, w.y, w.z, t.x, t.y, t.z]);
        }
        DVector::from_vec(x)
    }

    /// The pose of view `v` in `x`.
    pub(super) fn unpack_pose(&self, x: &DVector<f64>, v: usize) -> Pose {
        let o = self.nf() + 6 * v;
        let w = Vector3::new(x[o], x[o + 1], x[o + 2]);
        Pose::from_parts(
            Translation3::new(x[o + 3], x[o + 4], x[o + 5]),
            UnitQuaternion::from_scaled_axis(w),
        )
    }
}

impl LeastSquares for BundleProblem<'_> {
    fn num_params(&self) -> usize {
        self.nf() + 6 * self.views.len()
    }

    fn residuals(&self, x: &DVector<f64>) -> Option<DVector<f64>> {
        let th = self.theta(x);
        if !(th[0] > 0.0 && th[1] > 0.0) {
            return None;
        }
        let mut r = DVector::zeros(2 * self.object.len() * self.views.len());
        let mut k = 0;
        for (v, obs) in self.views.iter().enumerate() {
            let (rot, t) = self.pose_of(x, v);
            for (xb, o) in self.object.iter().zip(obs.iter()) {
                let (uv, _, _) = project(&th, &rot, &t, xb, false)?;
                r[k] = uv[0] - o.x;
                r[k + 1] = uv[1] - o.y;
                k += 2;
            }
        }
        Some(r)
    }

    fn normal_equations(&self, x: &DVector<f64>) -> Option<(DMatrix<f64>, DVector<f64>, f64)> {
        let th = self.theta(x);
        if !(th[0] > 0.0 && th[1] > 0.0) {
            return None;
        }
        let nf = self.nf();
        let n = self.num_params();
        let mut a = DMatrix::zeros(n, n);
        let mut g = DVector::zeros(n);
        let mut cost = 0.0;
        let m = &self.map.cols;
        let mut jf = vec![[0.0; 2]; nf];
        for (v, obs) in self.views.iter().enumerate() {
            let (rot, t) = self.pose_of(x, v);
            let o = nf + 6 * v;
            for (xb, ob) in self.object.iter().zip(obs.iter()) {
                let (uv, ji, jp) = project(&th, &rot, &t, xb, true)?;
                let r = [uv[0] - ob.x, uv[1] - ob.y];
                cost += r[0] * r[0] + r[1] * r[1];
                for (j, col) in m.iter().enumerate() {
                    for rr in 0..2 {
                        jf[j][rr] = (0..NI).map(|i| ji[rr][i] * col[i]).sum();
                    }
                }
                // Intrinsic–intrinsic and intrinsic–pose blocks.
                for i in 0..nf {
                    for j in i..nf {
                        a[(i, j)] += jf[i][0] * jf[j][0] + jf[i][1] * jf[j][1];
                    }
                    for c in 0..6 {
                        a[(i, o + c)] += jf[i][0] * jp[0][c] + jf[i][1] * jp[1][c];
                    }
                    g[i] += jf[i][0] * r[0] + jf[i][1] * r[1];
                }
                for c in 0..6 {
                    for d in c..6 {
                        a[(o + c, o + d)] += jp[0][c] * jp[0][d] + jp[1][c] * jp[1][d];
                    }
                    g[o + c] += jp[0][c] * r[0] + jp[1][c] * r[1];
                }
            }
        }
        // Mirror the upper triangle.
        for i in 0..n {
            for j in 0..i {
                a[(i, j)] = a[(j, i)];
            }
        }
        Some((a, g, cost))
    }

    fn retract(&self, x: &DVector<f64>, step: &DVector<f64>) -> DVector<f64> {
        let nf = self.nf();
        let mut out = x.clone();
        for i in 0..nf {
            out[i] += step[i];
        }
        for v in 0..self.views.len() {
            let o = nf + 6 * v;
            let w = Vector3::new(x[o], x[o + 1], x[o + 2]);
            let dw = Vector3::new(step[o], step[o + 1], step[o + 2]);
            let r = Rotation3::new(dw) * Rotation3::new(w);
            let wn = r.scaled_axis();
            out[o] = wn.x;
            out[o + 1] = wn.y;
            out[o + 2] = wn.z;
            for c in 3..6 {
                out[o + c] += step[o + c];
            }
        }
        out
    }
}

/// Refine one view's pose with the intrinsics fixed.
pub(super) fn refine_pose(
    theta: &[f64; NI],
    object: &[Point2<f64>],
    observed: &[Point2<f64>],
    pose: Pose,
) -> Pose {
    let p = BundleProblem {
        object,
        views: vec![observed],
        map: IntrinsicMap::fixed(*theta),
    };
    let x0 = p.pack(theta, &[pose]);
    let r = lm::minimize(
        &p,
        x0,
        &LmOptions {
            max_iterations: 50,
            ..LmOptions::default()
        },
    );
    if r.cost.is_finite() {
        p.unpack_pose(&r.x, 0)
    } else {
        pose
    }
}
