//! The fused per-frame pose: Levenberg–Marquardt on SE(3) over the tag corners' reprojection
//! residuals and the ToF ray–plane range residuals, from several starts, with covariance. Beyond the paper.
//!
//! CRHF (eq. 36–62) trusts the ToF plane completely and ATDA trusts the image completely; this
//! weighs both by their noise. Residuals, each divided by its σ and passed through a Huber loss:
//! - corner k: `π(R·X_k + t) − c_k` (px, through the full camera model with distortion, X_k the
//!   ideal tag square of eq. 62), σ in pixels from config or learned online;
//! - sensor i: `ρ_i(R, t) − r_i` (m), `ρ_i` the distance along beam i from its origin to the
//!   plane through t with normal `R·ẑ` (the forward model of eq. 36–39), σ from the range filter.
//!
//! Starts: the CRHF pose, both planar (IPPE) solutions and the temporal filter's prediction; the
//! lowest cost wins, which is how the ToF plane picks between the two planar solutions (ending
//! the flips) and how, without ToF, the filter does. The state is perturbed on the left in the
//! camera frame, `R ← exp(δθ)·R`, `t ← t + δt`; the covariance is `(JᵀWJ)⁻¹` in those coordinates
//! (order δθx, δθy, δθz, δtx, δty, δtz). The residual degrees of freedom per block (from the
//! leverages) let the caller learn σ_px online without bias.

use crate::camera::CameraModel;
use crate::kabsch::tag_square;
use crate::pose::Pose;
use nalgebra::{Matrix6, Point2, Translation3, UnitQuaternion, Vector3, Vector6};
use serde::{Deserialize, Serialize};

/// Options of the joint solve.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct JointOptions {
    /// Huber threshold in σ (residuals beyond it count linearly).
    pub huber_sigmas: f64,
    /// Levenberg–Marquardt iterations per start.
    pub max_iterations: usize,
    /// Two solutions closer than this in rotation (rad) are the same.
    pub same_rotation_rad: f64,
    /// A range further than this many σ from the solution is dropped and the frame re-solved.
    pub reject_range_sigmas: f64,
    /// A start this close (rotation, rad) to a solution already found, and within
    /// `start_merge_m` of it, lies in its basin and is not refined again: it would converge
    /// to the same solution (the planar ambiguity's basins are tenths of a radian apart).
    pub start_merge_rad: f64,
    /// Translation part of the `start_merge_rad` test (m).
    pub start_merge_m: f64,
}

impl Default for JointOptions {
    fn default() -> Self {
        Self {
            huber_sigmas: 3.0,
            max_iterations: 30,
            same_rotation_rad: 1e-3,
            reject_range_sigmas: 8.0,
            start_merge_rad: 0.01,
            start_merge_m: 0.01,
        }
    }
}

/// One ToF range as the joint solve sees it.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct RangeObservation {
    /// Sensor index (0-based).
    pub sensor: usize,
    /// Beam origin in the camera frame (m).
    pub origin: Vector3<f64>,
    /// Unit beam direction in the camera frame.
    pub direction: Vector3<f64>,
    /// Measured range (m).
    pub range_m: f64,
    /// Its σ (m).
    pub sigma_m: f64,
}

/// Distance along the beam from `origin` in `direction` to the tag plane of `pose`
/// (z = 0 of the tag frame); `None` when the beam runs parallel to it.
pub fn predicted_range(
    pose: &Pose,
    origin: &Vector3<f64>,
    direction: &Vector3<f64>,
) -> Option<f64> {
    let n = pose.rotation * Vector3::z();
    let den = n.dot(direction);
    if den.abs() < 1e-9 {
        return None;
    }
    Some(n.dot(&(pose.translation.vector - origin)) / den)
}

/// Apply a left perturbation `[δθ, δt]` to a pose.
pub fn perturb(pose: &Pose, d: &Vector6<f64>) -> Pose {
    let dr = UnitQuaternion::from_scaled_axis(Vector3::new(d[0], d[1], d[2]));
    Pose::from_parts(
        Translation3::from(pose.translation.vector + Vector3::new(d[3], d[4], d[5])),
        dr * pose.rotation,
    )
}

/// The left-perturbation difference `a ⊖ b` (so that `perturb(b, a ⊖ b) = a`).
pub fn difference(a: &Pose, b: &Pose) -> Vector6<f64> {
    let r = (a.rotation * b.rotation.inverse()).scaled_axis();
    let t = a.translation.vector - b.translation.vector;
    Vector6::new(r.x, r.y, r.z, t.x, t.y, t.z)
}

/// The measurements of one frame.
#[derive(Debug, Clone, PartialEq)]
pub struct JointProblem<'a> {
    /// Camera model (with distortion) the corners were seen through.
    pub camera: &'a CameraModel,
    /// Edge of the black border square (m).
    pub tag_size_m: f64,
    /// Detected corners (pixels as docs/conventions.md defines them, detection order), if the tag was seen.
    pub corners: Option<[Point2<f64>; 4]>,
    /// σ of one corner coordinate (px).
    pub corner_sigma_px: f64,
    /// Ranges.
    pub ranges: Vec<RangeObservation>,
}

/// Where a solution started.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum StartKind {
    /// The CRHF pose.
    Crhf,
    /// The planar solution with the lower reprojection error.
    PlanarBest,
    /// The other planar solution.
    PlanarOther,
    /// The temporal filter's prediction.
    Prediction,
}

/// The joint solution of one frame.
#[derive(Debug, Clone, PartialEq)]
pub struct JointSolution {
    /// Tag → camera pose.
    pub pose: Pose,
    /// Covariance of `[δθ, δt]` (rad², m²).
    pub covariance: Matrix6<f64>,
    /// Robust cost Σρ(r/σ) at the solution.
    pub cost: f64,
    /// Which start converged here.
    pub start: StartKind,
    /// Cost of the best solution distinct from this one (another basin), if any.
    pub rival_cost: Option<f64>,
    /// Σ of squared corner residuals (px²) and their degrees of freedom.
    pub corner_ssr_px2: f64,
    /// Residual degrees of freedom of the corner block (8 − its leverage).
    pub corner_dof: f64,
    /// Per range observation: residual `measured − predicted` (m).
    pub range_residuals_m: Vec<f64>,
    /// Per range observation: its leverage `J_iᵀ·A⁻¹·J_i` (whitened, without the Huber weight),
    /// the share of it the fit absorbs; its residual's expected square is (1 − h)·σ².
    pub range_leverages: Vec<f64>,
    /// RMS corner reprojection error (px).
    pub corner_rms_px: f64,
    /// LM iterations used.
    pub iterations: usize,
    /// Sensors whose ranges were dropped as outliers.
    pub rejected_sensors: Vec<usize>,
}

struct Eval {
    /// Whitened residuals.
    r: Residuals,
    /// Rows that are corners (the first `nc`).
    nc: usize,
}

/// Most residuals a frame has: 8 corner coordinates and up to 24 ranges.
const MAX_RESIDUALS: usize = 32;

/// Whitened residuals held inline: the LM loop evaluates them ~15 times per iteration, and a
/// heap allocation each time cost more than the arithmetic.
#[derive(Clone, Copy)]
struct Residuals {
    v: [f64; MAX_RESIDUALS],
    n: usize,
}

impl Residuals {
    fn push(&mut self, x: f64) -> Option<()> {
        *self.v.get_mut(self.n)? = x;
        self.n += 1;
        Some(())
    }
}

impl std::ops::Deref for Residuals {
    type Target = [f64];
    fn deref(&self) -> &[f64] {
        &self.v[..self.n]
    }
}

impl JointProblem<'_> {
    fn residuals(&self, pose: &Pose) -> Option<Eval> {
        let mut r = Residuals {
            v: [0.0; MAX_RESIDUALS],
            n: 0,
        };
        let mut nc = 0;
        if let Some(c) = &self.corners {
            for (x, m) in tag_square(self.tag_size_m).iter().zip(c) {
                let p = self
                    .camera
                    .project(&(pose.rotation * x + pose.translation.vector))?;
                r.push((p.x - m.x) / self.corner_sigma_px)?;
                r.push((p.y - m.y) / self.corner_sigma_px)?;
            }
            nc = 8;
        }
        for o in &self.ranges {
            let rho = predicted_range(pose, &o.origin, &o.direction)?;
            r.push((rho - o.range_m) / o.sigma_m)?;
        }
        Some(Eval { r, nc })
    }

    /// Numeric Jacobian of the whitened residuals in the left-perturbation coordinates.
    fn jacobian(&self, pose: &Pose, n: usize) -> Option<Vec<Vector6<f64>>> {
        let mut j = vec![Vector6::zeros(); n];
        for k in 0..6 {
            // Rotations in rad, translations in m: both well resolved by 1e-6.
            let h = 1e-6;
            let mut d = Vector6::zeros();
            d[k] = h;
            let rp = self.residuals(&perturb(pose, &d))?;
            d[k] = -h;
            let rm = self.residuals(&perturb(pose, &d))?;
            if rp.r.len() != n || rm.r.len() != n {
                return None;
            }
            for (i, row) in j.iter_mut().enumerate() {
                row[k] = (rp.r[i] - rm.r[i]) / (2.0 * h);
            }
        }
        Some(j)
    }
}

fn huber(r: f64, k: f64) -> (f64, f64) {
    let a = r.abs();
    if a <= k {
        (0.5 * r * r, 1.0)
    } else {
        (k * a - 0.5 * k * k, k / a)
    }
}

fn robust_cost(r: &[f64], k: f64) -> f64 {
    r.iter().map(|&v| huber(v, k).0).sum()
}

/// Normal equations `A = Σ w JᵢJᵢᵀ`, `g = Σ w Jᵢ rᵢ` with Huber weights.
fn normal_equations(j: &[Vector6<f64>], r: &[f64], k: f64) -> (Matrix6<f64>, Vector6<f64>) {
    let mut a = Matrix6::zeros();
    let mut g = Vector6::zeros();
    for (ji, &ri) in j.iter().zip(r) {
        let w = huber(ri, k).1;
        a += w * ji * ji.transpose();
        g += w * ji * ri;
    }
    (a, g)
}

/// Levenberg–Marquardt from one start; `None` when the problem is degenerate there.
fn refine(p: &JointProblem, start: &Pose, opts: &JointOptions) -> Option<(Pose, f64, usize)> {
    let k = opts.huber_sigmas;
    let mut x = *start;
    let mut e = p.residuals(&x)?;
    let n = e.r.len();
    if n < 6 {
        return None;
    }
    let mut cost = robust_cost(&e.r, k);
    let mut lambda = 1e-4;
    let mut it = 0;
    while it < opts.max_iterations {
        it += 1;
        let j = p.jacobian(&x, n)?;
        let (a, g) = normal_equations(&j, &e.r, k);
        let mut improved = false;
        let mut small = false;
        for _ in 0..12 {
            let mut damped = a;
            for i in 0..6 {
                damped[(i, i)] += lambda * a[(i, i)].max(1e-12);
            }
            let Some(ch) = damped.cholesky() else {
                lambda *= 10.0;
                continue;
            };
            let step = -ch.solve(&g);
            let xn = perturb(&x, &step);
            if let Some(en) = p.residuals(&xn) {
                let cn = robust_cost(&en.r, k);
                if cn <= cost {
                    small = step.norm() < 1e-11 || cost - cn < 1e-14 * (1.0 + cost);
                    x = xn;
                    e = en;
                    cost = cn;
                    lambda = (lambda / 10.0).max(1e-9);
                    improved = true;
                    break;
                }
            }
            lambda *= 10.0;
        }
        if !improved || small {
            break;
        }
    }
    Some((x, cost, it))
}

/// Solve one frame from `starts`; the lowest-cost solution, with its covariance and rival.
/// Ranges far off the solution (`reject_range_sigmas`) are dropped and the frame re-solved,
/// one at a time while at least three corners' worth of constraints remain.
pub fn solve_joint(
    p: &JointProblem,
    starts: &[(StartKind, Pose)],
    opts: &JointOptions,
) -> Option<JointSolution> {
    let mut sol = solve_joint_once(p, starts, opts)?;
    let mut prob = p.clone();
    let mut rejected = Vec::new();
    loop {
        let worst = sol
            .range_residuals_m
            .iter()
            .zip(&prob.ranges)
            .enumerate()
            .map(|(i, (r, o))| (i, (r / o.sigma_m).abs()))
            .max_by(|a, b| a.1.total_cmp(&b.1));
        match worst {
            Some((i, z)) if z > opts.reject_range_sigmas && prob.corners.is_some() => {
                rejected.push(prob.ranges[i].sensor);
                prob.ranges.remove(i);
                let start = [(sol.start, sol.pose)];
                match solve_joint_once(&prob, &start, opts) {
                    Some(s) => sol = s,
                    None => break,
                }
            }
            _ => break,
        }
    }
    rejected.sort_unstable();
    sol.rejected_sensors = rejected;
    Some(sol)
}

fn solve_joint_once(
    p: &JointProblem,
    starts: &[(StartKind, Pose)],
    opts: &JointOptions,
) -> Option<JointSolution> {
    if p.corner_sigma_px.partial_cmp(&0.0) != Some(std::cmp::Ordering::Greater)
        || p.ranges
            .iter()
            .any(|o| o.sigma_m.partial_cmp(&0.0) != Some(std::cmp::Ordering::Greater))
    {
        return None;
    }
    let mut sols: Vec<(StartKind, Pose, f64, usize)> = Vec::new();
    for (kind, s) in starts {
        if s.translation.vector.z <= 0.0 {
            continue;
        }
        let in_basin = sols.iter().any(|(_, x, _, _)| {
            x.rotation.angle_to(&s.rotation) < opts.start_merge_rad
                && (x.translation.vector - s.translation.vector).norm() < opts.start_merge_m
        });
        if in_basin {
            continue;
        }
        if let Some((x, c, it)) = refine(p, s, opts) {
            if c.is_finite() && x.translation.vector.z > 0.0 {
                sols.push((*kind, x, c, it));
            }
        }
    }
    sols.sort_by(|a, b| a.2.total_cmp(&b.2));
    let (start, pose, cost, iterations) = *sols.first()?;
    let rival_cost = sols
        .iter()
        .skip(1)
        .find(|s| s.1.rotation.angle_to(&pose.rotation) > opts.same_rotation_rad)
        .map(|s| s.2);
    let e = p.residuals(&pose)?;
    let n = e.r.len();
    let j = p.jacobian(&pose, n)?;
    let (a, _) = normal_equations(&j, &e.r, opts.huber_sigmas);
    let cov = a.try_inverse()?;
    if !cov.iter().all(|v| v.is_finite()) || cov.diagonal().iter().any(|v| *v <= 0.0) {
        return None;
    }
    // Leverages h_i = w_i·J_iᵀ·A⁻¹·J_i: how much of each residual the fit absorbs.
    let mut lev_c = 0.0;
    let mut ssr_c = 0.0;
    for (i, ji) in j.iter().enumerate().take(e.nc) {
        let w = huber(e.r[i], opts.huber_sigmas).1;
        lev_c += w * (ji.transpose() * cov * ji)[0];
        ssr_c += (e.r[i] * p.corner_sigma_px).powi(2);
    }
    let range_residuals_m = p
        .ranges
        .iter()
        .zip(&e.r[e.nc..])
        .map(|(o, r)| -r * o.sigma_m)
        .collect();
    let range_leverages = j[e.nc..]
        .iter()
        .map(|ji| (ji.transpose() * cov * ji)[0])
        .collect();
    Some(JointSolution {
        pose,
        covariance: cov,
        cost,
        start,
        rival_cost,
        corner_ssr_px2: ssr_c,
        corner_dof: (e.nc as f64 - lev_c).max(0.0),
        range_residuals_m,
        range_leverages,
        corner_rms_px: if e.nc > 0 {
            (ssr_c / (e.nc as f64 / 2.0)).sqrt()
        } else {
            0.0
        },
        iterations,
        rejected_sensors: Vec::new(),
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::ippe::tag_pose_candidates;
    use crate::pose::from_euler_rpy;
    use rand::{Rng, SeedableRng};

    fn paper_rig() -> Vec<(Vector3<f64>, Vector3<f64>)> {
        let a = 0.137 / 2f64.sqrt();
        [(a, -a), (a, a), (-a, a), (-a, -a)]
            .iter()
            .map(|&(x, y)| (Vector3::new(x, y, 0.0), Vector3::z()))
            .collect()
    }

    fn gauss(rng: &mut impl Rng) -> f64 {
        let u1: f64 = rng.gen_range(1e-12..1.0);
        let u2: f64 = rng.gen_range(0.0..1.0);
        (-2.0 * u1.ln()).sqrt() * (std::f64::consts::TAU * u2).cos()
    }

    fn observe(
        cam: &CameraModel,
        truth: &Pose,
        sigma_px: f64,
        sigma_m: f64,
        rng: &mut impl Rng,
    ) -> ([Point2<f64>; 4], Vec<RangeObservation>) {
        let corners = tag_square(0.2).map(|q| {
            let p = cam
                .project(&(truth.rotation * q + truth.translation.vector))
                .unwrap();
            Point2::new(p.x + sigma_px * gauss(rng), p.y + sigma_px * gauss(rng))
        });
        let ranges = paper_rig()
            .iter()
            .enumerate()
            .map(|(i, (o, d))| RangeObservation {
                sensor: i,
                origin: *o,
                direction: *d,
                range_m: predicted_range(truth, o, d).unwrap() + sigma_m * gauss(rng),
                sigma_m: sigma_m.max(1e-6),
            })
            .collect();
        (corners, ranges)
    }

    #[test]
    fn exact_data_give_the_exact_pose_from_either_planar_start() {
        let cam = CameraModel {
            dist: [-0.2, 0.05, 0.001, -0.001, 0.0],
            ..CameraModel::paper_default()
        };
        let truth = Pose::from_parts(
            Translation3::new(0.05, -0.03, 2.0),
            from_euler_rpy(0.12, -0.08, 0.7),
        );
        let mut rng = rand::rngs::StdRng::seed_from_u64(1);
        let (corners, ranges) = observe(&cam, &truth, 0.0, 0.0, &mut rng);
        let p = JointProblem {
            camera: &cam,
            tag_size_m: 0.2,
            corners: Some(corners),
            corner_sigma_px: 0.1,
            ranges,
        };
        let cands = tag_pose_candidates(&cam, &corners, 0.2);
        for c in &cands {
            let s = solve_joint(
                &p,
                &[(StartKind::PlanarBest, c.pose)],
                &JointOptions::default(),
            )
            .unwrap();
            assert!(s.pose.rotation.angle_to(&truth.rotation) < 1e-8);
            assert!((s.pose.translation.vector - truth.translation.vector).norm() < 1e-8);
        }
    }

    #[test]
    fn ranges_pick_the_true_planar_solution_where_the_image_cannot() {
        // Far, small tag with noisy corners: the planar solution with the better reprojection
        // is often the flipped one; the ToF plane decides.
        let cam = CameraModel::paper_default();
        let mut rng = rand::rngs::StdRng::seed_from_u64(3);
        let trials = 300;
        let (mut image_flips, mut fused_flips) = (0, 0);
        let flip = 5f64.to_radians();
        let normal_err =
            |a: &Pose, b: &Pose| (a.rotation * Vector3::z()).angle(&(b.rotation * Vector3::z()));
        for _ in 0..trials {
            let truth = Pose::from_parts(
                Translation3::new(rng.gen_range(-0.3..0.3), rng.gen_range(-0.3..0.3), 3.0),
                from_euler_rpy(rng.gen_range(-0.15..0.15), rng.gen_range(-0.15..0.15), 0.3),
            );
            let (corners, ranges) = observe(&cam, &truth, 0.15, 0.005, &mut rng);
            let cands = tag_pose_candidates(&cam, &corners, 0.2);
            if normal_err(&cands[0].pose, &truth) > flip {
                image_flips += 1;
            }
            let kinds = [StartKind::PlanarBest, StartKind::PlanarOther];
            let starts: Vec<(StartKind, Pose)> =
                cands.iter().zip(kinds).map(|(c, k)| (k, c.pose)).collect();
            let p = JointProblem {
                camera: &cam,
                tag_size_m: 0.2,
                corners: Some(corners),
                corner_sigma_px: 0.15,
                ranges,
            };
            let s = solve_joint(&p, &starts, &JointOptions::default()).unwrap();
            if normal_err(&s.pose, &truth) > flip {
                fused_flips += 1;
            }
        }
        assert!(
            image_flips >= 10,
            "the scene must be ambiguous for the image: {image_flips} flips"
        );
        assert_eq!(fused_flips, 0, "image alone flipped {image_flips}/{trials}");
    }

    #[test]
    fn covariance_matches_the_scatter_of_solutions() {
        let cam = CameraModel::paper_default();
        let truth = Pose::from_parts(
            Translation3::new(0.02, 0.01, 1.5),
            from_euler_rpy(0.05, 0.03, -0.4),
        );
        let mut rng = rand::rngs::StdRng::seed_from_u64(11);
        let n = 300;
        let mut errs = Vec::new();
        let mut cov = Matrix6::zeros();
        for _ in 0..n {
            let (corners, ranges) = observe(&cam, &truth, 0.2, 0.003, &mut rng);
            let p = JointProblem {
                camera: &cam,
                tag_size_m: 0.2,
                corners: Some(corners),
                corner_sigma_px: 0.2,
                ranges,
            };
            let s = solve_joint(&p, &[(StartKind::Crhf, truth)], &JointOptions::default()).unwrap();
            errs.push(difference(&s.pose, &truth));
            cov = s.covariance;
            // The corner block's dof: 12 residuals − 6 parameters split between the blocks.
            assert!(s.corner_dof > 1.0 && s.corner_dof < 8.0);
        }
        for k in 0..6 {
            let var = errs.iter().map(|e| e[k] * e[k]).sum::<f64>() / n as f64;
            let ratio = var / cov[(k, k)];
            assert!(
                (0.7..1.4).contains(&ratio),
                "axis {k}: empirical/predicted variance {ratio}"
            );
        }
    }

    #[test]
    fn an_outlier_range_is_down_weighted() {
        let cam = CameraModel::paper_default();
        let truth = Pose::from_parts(
            Translation3::new(0.0, 0.0, 1.2),
            from_euler_rpy(0.05, -0.02, 0.1),
        );
        let mut rng = rand::rngs::StdRng::seed_from_u64(5);
        let (corners, ranges) = observe(&cam, &truth, 0.05, 0.001, &mut rng);
        let mut bad = ranges.clone();
        bad[2].range_m += 0.4;
        let mut without = ranges.clone();
        without.remove(2);
        let problem = |r: Vec<RangeObservation>| JointProblem {
            camera: &cam,
            tag_size_m: 0.2,
            corners: Some(corners),
            corner_sigma_px: 0.05,
            ranges: r,
        };
        let start = [(
            StartKind::PlanarBest,
            tag_pose_candidates(&cam, &corners, 0.2)[0].pose,
        )];
        let o = JointOptions::default();
        let s = solve_joint(&problem(bad), &start, &o).unwrap();
        let reference = solve_joint(&problem(without), &start, &o).unwrap();
        assert_eq!(s.rejected_sensors, vec![2]);
        assert!(s.pose.rotation.angle_to(&reference.pose.rotation) < 1e-9);
        assert!((s.pose.translation.vector - reference.pose.translation.vector).norm() < 1e-9);
    }
}
