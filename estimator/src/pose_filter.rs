//! Causal temporal filter on the tag pose: a constant-velocity deck-motion model on SE(3)
//! (error state), pose and range updates with innovation gating, covariance out. Beyond the paper.
//!
//! The paper's Kalman filter (eq. 28–35) runs on the four corners; this one runs on the pose the
//! fused solve gives, with that solve's covariance as the measurement noise, so a noisy frame
//! (small far tag, noisy ToF) is smoothed and a clean one passes through. State: rotation `R`
//! and translation `t` of the tag in the camera frame, angular velocity `ω` and velocity `v`
//! (camera frame); error state `[δθ, δt, δω, δv]` with left rotation perturbations. Process
//! noise: white angular and linear acceleration of configured spectral densities. Measurements:
//! - a pose with its 6×6 covariance (the fused solve);
//! - ToF ranges alone (tag lost): each the beam–plane distance of the predicted pose, which
//!   observes z, roll and pitch and leaves x, y and yaw to the motion model.
//!
//! An innovation whose Mahalanobis distance exceeds the gate is rejected; after
//! `max_rejections` in a row the filter restarts from the measurement (the motion really
//! changed). A running mean of the normalised innovation squared scales the measurement
//! covariance up when the solves' covariances prove optimistic.

use crate::joint::{difference, perturb, predicted_range, RangeObservation};
use crate::pose::Pose;
use nalgebra::{Matrix3, Matrix6, SMatrix, SVector, UnitQuaternion, Vector3, Vector6};
use serde::{Deserialize, Serialize};

type Mat12 = SMatrix<f64, 12, 12>;
type Vec12 = SVector<f64, 12>;

/// Options of the pose filter (the `[fused.filter]` table).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct PoseFilterOptions {
    /// Spectral density of the white linear acceleration (m²/s³).
    pub accel_psd: f64,
    /// Spectral density of the white angular acceleration (rad²/s³).
    pub angular_accel_psd: f64,
    /// σ of the velocity when the filter starts (m/s).
    pub initial_velocity_sigma_m_s: f64,
    /// σ of the angular velocity when the filter starts (rad/s).
    pub initial_angular_velocity_sigma_rad_s: f64,
    /// Innovation gate, in σ of a standard normal (turned into a χ² bound per dimension).
    pub gate_sigmas: f64,
    /// Rejections in a row after which the filter restarts from the measurement.
    pub max_rejections: usize,
    /// Weight of a new normalised innovation in its running mean (0 = never adapt).
    pub adapt_rate: f64,
    /// Longest prediction without any measurement (s); beyond it the filter forgets.
    pub max_coast_s: f64,
}

impl Default for PoseFilterOptions {
    fn default() -> Self {
        Self {
            accel_psd: 0.05,
            angular_accel_psd: 0.05,
            initial_velocity_sigma_m_s: 0.5,
            initial_angular_velocity_sigma_rad_s: 0.5,
            gate_sigmas: 4.5,
            max_rejections: 2,
            adapt_rate: 0.05,
            max_coast_s: 1.0,
        }
    }
}

/// What an update did.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum UpdateOutcome {
    /// The filter started from this measurement.
    Initialized,
    /// Accepted; normalised innovation squared per dimension.
    Accepted(f64),
    /// Rejected by the gate; normalised innovation squared per dimension.
    Rejected(f64),
    /// Rejected too often: restarted from this measurement.
    Restarted,
    /// Nothing to update (no state, or degenerate measurement).
    Skipped,
}

impl UpdateOutcome {
    /// Whether the measurement entered the estimate.
    pub fn used(&self) -> bool {
        matches!(
            self,
            UpdateOutcome::Initialized | UpdateOutcome::Accepted(_) | UpdateOutcome::Restarted
        )
    }
}

#[derive(Debug, Clone, Copy, PartialEq)]
struct State {
    pose: Pose,
    omega: Vector3<f64>,
    vel: Vector3<f64>,
    p: Mat12,
}

/// χ² bound for `k` dimensions at the tail probability of `z` standard-normal σ
/// (Wilson–Hilferty: within 4 % of the exact quantile for k = 1, 2 % for k ≥ 3).
pub fn chi2_gate(k: usize, z: f64) -> f64 {
    let k = k.max(1) as f64;
    let a = 2.0 / (9.0 * k);
    k * (1.0 - a + z * a.sqrt()).powi(3)
}

/// The causal pose filter.
#[derive(Debug, Clone)]
pub struct PoseFilter {
    /// Options.
    pub opts: PoseFilterOptions,
    state: Option<State>,
    t_s: f64,
    t_measured_s: f64,
    rejections: usize,
    nis_mean: f64,
}

impl PoseFilter {
    /// A filter with `opts`, not started.
    pub fn new(opts: PoseFilterOptions) -> Self {
        Self {
            opts,
            state: None,
            t_s: f64::NEG_INFINITY,
            t_measured_s: f64::NEG_INFINITY,
            rejections: 0,
            nis_mean: 1.0,
        }
    }

    /// Forget everything.
    pub fn reset(&mut self) {
        self.state = None;
        self.rejections = 0;
    }

    /// Whether the filter has a state.
    pub fn is_initialized(&self) -> bool {
        self.state.is_some()
    }

    /// Time of the last measurement used (s).
    pub fn last_measurement_s(&self) -> f64 {
        self.t_measured_s
    }

    /// Current pose estimate.
    pub fn pose(&self) -> Option<Pose> {
        self.state.map(|s| s.pose)
    }

    /// Covariance of the pose `[δθ, δt]` (rad², m²).
    pub fn covariance(&self) -> Option<Matrix6<f64>> {
        self.state
            .map(|s| s.p.fixed_view::<6, 6>(0, 0).into_owned())
    }

    /// Angular velocity (rad/s) and velocity (m/s) in the camera frame.
    pub fn velocity(&self) -> Option<(Vector3<f64>, Vector3<f64>)> {
        self.state.map(|s| (s.omega, s.vel))
    }

    /// Running mean of the normalised innovation squared per dimension (1 = consistent).
    pub fn nis_mean(&self) -> f64 {
        self.nis_mean
    }

    fn init(&mut self, t_s: f64, z: &Pose, cov: &Matrix6<f64>) {
        let mut p = Mat12::zeros();
        p.fixed_view_mut::<6, 6>(0, 0).copy_from(cov);
        let sw = self.opts.initial_angular_velocity_sigma_rad_s.powi(2);
        let sv = self.opts.initial_velocity_sigma_m_s.powi(2);
        for i in 0..3 {
            p[(6 + i, 6 + i)] = sw;
            p[(9 + i, 9 + i)] = sv;
        }
        self.state = Some(State {
            pose: *z,
            omega: Vector3::zeros(),
            vel: Vector3::zeros(),
            p,
        });
        self.t_s = t_s;
        self.t_measured_s = t_s;
        self.rejections = 0;
    }

    /// Propagate the state to `t_s` (no-op for times at or before the current one). Forgets
    /// the state when it has coasted longer than `max_coast_s` without a measurement.
    pub fn predict_to(&mut self, t_s: f64) {
        let Some(s) = &mut self.state else {
            return;
        };
        if t_s - self.t_measured_s > self.opts.max_coast_s || !t_s.is_finite() {
            self.state = None;
            return;
        }
        let dt = t_s - self.t_s;
        if dt <= 0.0 {
            return;
        }
        let rot = UnitQuaternion::from_scaled_axis(s.omega * dt);
        s.pose = Pose::from_parts(
            (s.pose.translation.vector + s.vel * dt).into(),
            rot * s.pose.rotation,
        );
        let mut f = Mat12::identity();
        f.fixed_view_mut::<3, 3>(0, 0)
            .copy_from(&rot.to_rotation_matrix().into_inner());
        f.fixed_view_mut::<3, 3>(0, 6)
            .copy_from(&(Matrix3::identity() * dt));
        f.fixed_view_mut::<3, 3>(3, 9)
            .copy_from(&(Matrix3::identity() * dt));
        let mut q = Mat12::zeros();
        for (qd, off) in [(self.opts.angular_accel_psd, 0), (self.opts.accel_psd, 3)] {
            for i in 0..3 {
                let (a, b) = (off + i, off + 6 + i);
                q[(a, a)] = qd * dt.powi(3) / 3.0;
                q[(a, b)] = qd * dt.powi(2) / 2.0;
                q[(b, a)] = qd * dt.powi(2) / 2.0;
                q[(b, b)] = qd * dt;
            }
        }
        s.p = f * s.p * f.transpose() + q;
        self.t_s = t_s;
    }

    /// The pose and covariance predicted at `t_s`, without changing the filter.
    pub fn predicted(&self, t_s: f64) -> Option<(Pose, Matrix6<f64>)> {
        let mut c = self.clone();
        c.predict_to(t_s);
        Some((c.pose()?, c.covariance()?))
    }

    fn adapt(&mut self, nis_per_dim: f64) {
        let a = self.opts.adapt_rate;
        if a > 0.0 {
            // Clamp each sample so one wild frame cannot blow the scale up.
            self.nis_mean += a * (nis_per_dim.min(25.0) - self.nis_mean);
        }
    }

    /// Measurement-noise scale from the innovation statistics (≥ 1: only ever less trusting).
    pub fn noise_scale(&self) -> f64 {
        self.nis_mean.max(1.0)
    }

    /// Update with a measured pose and its covariance at `t_s`.
    pub fn update_pose(&mut self, t_s: f64, z: &Pose, cov: &Matrix6<f64>) -> UpdateOutcome {
        if !cov.iter().all(|v| v.is_finite()) {
            return UpdateOutcome::Skipped;
        }
        if self.state.is_none() {
            self.init(t_s, z, cov);
            return UpdateOutcome::Initialized;
        }
        self.predict_to(t_s);
        let Some(s) = &mut self.state else {
            self.init(t_s, z, cov);
            return UpdateOutcome::Initialized;
        };
        let y = difference(z, &s.pose);
        let r = cov * self.nis_mean.max(1.0);
        let p66 = s.p.fixed_view::<6, 6>(0, 0).into_owned();
        let Some(s_inv) = (p66 + r).try_inverse() else {
            return UpdateOutcome::Skipped;
        };
        let d2 = (y.transpose() * s_inv * y)[0];
        let nis = d2 / 6.0;
        if d2 > chi2_gate(6, self.opts.gate_sigmas) {
            self.rejections += 1;
            if self.rejections > self.opts.max_rejections {
                self.init(t_s, z, cov);
                return UpdateOutcome::Restarted;
            }
            return UpdateOutcome::Rejected(nis);
        }
        // K = P Hᵀ S⁻¹ with H = [I₆ 0].
        let pht = s.p.fixed_view::<12, 6>(0, 0).into_owned();
        let k = pht * s_inv;
        let dx: Vec12 = k * y;
        let mut ikh = Mat12::identity();
        let block = ikh.fixed_view::<12, 6>(0, 0) - k;
        ikh.fixed_view_mut::<12, 6>(0, 0).copy_from(&block);
        // Joseph form keeps P symmetric and positive.
        s.p = ikh * s.p * ikh.transpose() + k * r * k.transpose();
        Self::inject(s, &dx);
        self.rejections = 0;
        self.t_measured_s = t_s;
        self.adapt(nis);
        UpdateOutcome::Accepted(nis)
    }

    /// Update with ToF ranges alone at `t_s` (tag lost): observes the plane, i.e. z, roll and
    /// pitch; x, y and yaw keep following the motion model. Iterated twice (the plane is nonlinear).
    pub fn update_ranges(&mut self, t_s: f64, obs: &[RangeObservation]) -> UpdateOutcome {
        if self.state.is_none() || obs.is_empty() {
            return UpdateOutcome::Skipped;
        }
        self.predict_to(t_s);
        let Some(s0) = self.state else {
            return UpdateOutcome::Skipped;
        };
        let m = obs.len();
        let scale = self.nis_mean.max(1.0);
        let mut x = s0;
        let mut nis = 0.0;
        for iter in 0..2 {
            // Innovation at the current iterate, linearised there (iterated EKF).
            let mut h = nalgebra::DMatrix::<f64>::zeros(m, 12);
            let mut y = nalgebra::DVector::<f64>::zeros(m);
            let mut rm = nalgebra::DMatrix::<f64>::zeros(m, m);
            let dx0 = difference(&x.pose, &s0.pose);
            for (i, o) in obs.iter().enumerate() {
                let Some(rho) = predicted_range(&x.pose, &o.origin, &o.direction) else {
                    return UpdateOutcome::Skipped;
                };
                for k in 0..6 {
                    let mut d = Vector6::zeros();
                    d[k] = 1e-6;
                    let a = predicted_range(&perturb(&x.pose, &d), &o.origin, &o.direction);
                    d[k] = -1e-6;
                    let b = predicted_range(&perturb(&x.pose, &d), &o.origin, &o.direction);
                    let (Some(a), Some(b)) = (a, b) else {
                        return UpdateOutcome::Skipped;
                    };
                    h[(i, k)] = (a - b) / 2e-6;
                }
                // IEKF: y = z − h(x_i) − H (x₀ − x_i).
                let hrow: f64 = (0..6).map(|k| h[(i, k)] * dx0[k]).sum();
                y[i] = o.range_m - rho + hrow;
                rm[(i, i)] = o.sigma_m.powi(2) * scale;
            }
            let p = nalgebra::DMatrix::from_column_slice(12, 12, s0.p.as_slice());
            let sm = &h * &p * h.transpose() + &rm;
            let Some(s_inv) = sm.clone().try_inverse() else {
                return UpdateOutcome::Skipped;
            };
            if iter == 0 {
                let d2 = (y.transpose() * &s_inv * &y)[0];
                nis = d2 / m as f64;
                if d2 > chi2_gate(m, self.opts.gate_sigmas) {
                    self.rejections += 1;
                    return UpdateOutcome::Rejected(nis);
                }
            }
            let k = &p * h.transpose() * s_inv;
            let dx = &k * &y;
            let mut next = s0;
            let dxs = Vec12::from_iterator(dx.iter().copied());
            Self::inject(&mut next, &dxs);
            if iter == 1 {
                let ikh = nalgebra::DMatrix::<f64>::identity(12, 12) - &k * &h;
                let pn = &ikh * &p * ikh.transpose() + &k * &rm * k.transpose();
                next.p = Mat12::from_column_slice(pn.as_slice());
            }
            x = next;
        }
        self.state = Some(x);
        self.rejections = 0;
        self.t_measured_s = t_s;
        UpdateOutcome::Accepted(nis)
    }

    fn inject(s: &mut State, dx: &Vec12) {
        let d6 = Vector6::new(dx[0], dx[1], dx[2], dx[3], dx[4], dx[5]);
        s.pose = perturb(&s.pose, &d6);
        s.omega += Vector3::new(dx[6], dx[7], dx[8]);
        s.vel += Vector3::new(dx[9], dx[10], dx[11]);
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::pose::from_euler_rpy;
    use nalgebra::Translation3;
    use rand::{Rng, SeedableRng};

    fn gauss(rng: &mut impl Rng) -> f64 {
        let u1: f64 = rng.gen_range(1e-12..1.0);
        let u2: f64 = rng.gen_range(0.0..1.0);
        (-2.0 * u1.ln()).sqrt() * (std::f64::consts::TAU * u2).cos()
    }

    fn deck(t: f64) -> Pose {
        Pose::from_parts(
            Translation3::new(
                0.04 * (0.48 * t).sin(),
                0.03 * (0.35 * t).cos(),
                2.0 + 0.1 * (0.86 * t).sin(),
            ),
            from_euler_rpy(
                0.1 * (0.65 * t).sin(),
                0.08 * (0.56 * t + 1.0).sin(),
                0.2 * (0.27 * t).sin(),
            ),
        )
    }

    fn noisy(rng: &mut impl Rng, p: &Pose, sr: f64, st: f64) -> Pose {
        let d = Vector6::new(
            sr * gauss(rng),
            sr * gauss(rng),
            sr * gauss(rng),
            st * gauss(rng),
            st * gauss(rng),
            st * gauss(rng),
        );
        perturb(p, &d)
    }

    #[test]
    fn chi2_gate_is_close_to_the_exact_quantiles() {
        // χ² quantiles at p = 0.999 (z = 3.090): 10.83, 16.27, 22.46.
        for (k, exact) in [(1, 10.83), (3, 16.27), (6, 22.46)] {
            let g = chi2_gate(k, 3.0902);
            let tol = if k == 1 { 0.04 } else { 0.02 };
            assert!((g - exact).abs() / exact < tol, "k {k}: {g} vs {exact}");
        }
    }

    #[test]
    fn smooths_noisy_poses_of_a_moving_deck_without_lagging() {
        let mut rng = rand::rngs::StdRng::seed_from_u64(2);
        let (sr, st) = (0.01, 0.004);
        let cov = Matrix6::from_diagonal(&Vector6::new(
            sr * sr,
            sr * sr,
            sr * sr,
            st * st,
            st * st,
            st * st,
        ));
        let mut f = PoseFilter::new(PoseFilterOptions::default());
        let (mut e_meas, mut e_filt, mut bias) = (0.0, 0.0, Vector3::zeros());
        let n = 2000;
        for k in 0..n {
            let t = k as f64 * 0.05;
            let truth = deck(t);
            let z = noisy(&mut rng, &truth, sr, st);
            assert!(f.update_pose(t, &z, &cov).used());
            if k > 40 {
                e_meas += difference(&z, &truth).fixed_rows::<3>(3).norm_squared();
                let d = difference(&f.pose().unwrap(), &truth);
                e_filt += d.fixed_rows::<3>(3).norm_squared();
                bias += d.fixed_rows::<3>(3).into_owned();
            }
        }
        let m = (n - 41) as f64;
        let (rm, rf) = ((e_meas / m).sqrt(), (e_filt / m).sqrt());
        assert!(rf < 0.9 * rm, "filtered {rf} vs measured {rm}");
        assert!((bias / m).norm() < 0.2 * st, "lag bias {:?}", bias / m);
        // Consistent: the innovations are about as large as predicted.
        assert!((0.6..1.6).contains(&f.nis_mean()), "NIS {}", f.nis_mean());
    }

    #[test]
    fn gates_a_flip_and_restarts_on_a_real_jump() {
        let mut f = PoseFilter::new(PoseFilterOptions::default());
        let cov = Matrix6::from_diagonal(&Vector6::repeat(1e-6));
        for k in 0..40 {
            let t = k as f64 * 0.05;
            f.update_pose(t, &deck(t), &cov);
        }
        // One flipped frame (tilted 15° the wrong way) is rejected, the output stays put.
        let t = 2.0;
        let flipped = Pose::from_parts(
            deck(t).translation,
            from_euler_rpy(-0.26, 0.0, 0.0) * deck(t).rotation,
        );
        assert!(matches!(
            f.update_pose(t, &flipped, &cov),
            UpdateOutcome::Rejected(_)
        ));
        assert!(f.pose().unwrap().rotation.angle_to(&deck(t).rotation) < 0.01);
        // A persistent jump (the tag moved) wins after max_rejections.
        let moved = |t: f64| Pose::from_parts(Translation3::new(0.3, 0.0, 2.5), deck(t).rotation);
        let mut outcomes = Vec::new();
        for k in 41..45 {
            let t = k as f64 * 0.05;
            outcomes.push(f.update_pose(t, &moved(t), &cov));
        }
        assert!(outcomes.contains(&UpdateOutcome::Restarted), "{outcomes:?}");
        assert!(
            (f.pose().unwrap().translation.vector - moved(2.2).translation.vector).norm() < 1e-3
        );
    }

    #[test]
    fn ranges_alone_keep_the_plane_current_while_x_y_yaw_coast() {
        let a = 0.137 / 2f64.sqrt();
        let rig = [(a, -a), (a, a), (-a, a), (-a, -a)];
        let mut f = PoseFilter::new(PoseFilterOptions::default());
        let cov = Matrix6::from_diagonal(&Vector6::repeat(1e-8));
        for k in 0..60 {
            let t = k as f64 * 0.05;
            f.update_pose(t, &deck(t), &cov);
        }
        let mut worst_tilt: f64 = 0.0;
        let mut worst_z: f64 = 0.0;
        for k in 60..70 {
            let t = k as f64 * 0.05;
            let truth = deck(t);
            let obs: Vec<RangeObservation> = rig
                .iter()
                .enumerate()
                .map(|(i, &(x, y))| {
                    let o = Vector3::new(x, y, 0.0);
                    RangeObservation {
                        sensor: i,
                        origin: o,
                        direction: Vector3::z(),
                        range_m: predicted_range(&truth, &o, &Vector3::z()).unwrap(),
                        sigma_m: 0.0005,
                    }
                })
                .collect();
            assert!(f.update_ranges(t, &obs).used());
            let p = f.pose().unwrap();
            let n_err = (p.rotation * Vector3::z()).angle(&(truth.rotation * Vector3::z()));
            worst_tilt = worst_tilt.max(n_err);
            worst_z = worst_z.max((p.translation.z - truth.translation.z).abs());
        }
        assert!(
            worst_tilt < 0.3f64.to_radians(),
            "tilt {}°",
            worst_tilt.to_degrees()
        );
        assert!(worst_z < 0.002, "z {worst_z}");
        // Without any measurement for longer than max_coast_s the filter forgets.
        f.predict_to(3.5 + 1.5);
        assert!(!f.is_initialized());
    }
}
