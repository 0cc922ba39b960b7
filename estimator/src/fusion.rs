//! The `fused` method per frame: range filter → joint corner + ToF solve → pose filter, with the
//! degradation ladder of docs/fusion.md. Beyond the paper; pure and causal, so the live daemon and
//! replay run exactly this code.
//!
//! Per frame:
//! 1. every ToF reading pushed so far is filtered to the frame time ([`RangeFilter`]), giving a
//!    range and its σ per sensor (sensors without a recent reading are missing);
//! 2. tag seen → [`solve_joint`] over the four corners and all ranges, started from the CRHF pose
//!    (eq. 36–62), both planar (IPPE) solutions and the filter's prediction; the ToF plane picks
//!    the planar solution (no flips). Modes: `full` (every sensor), `degraded` (fewer, ≥ 1),
//!    `image_only` (no ToF: the image alone, the filter guarding against flips);
//! 3. tag lost → while the last tag is younger than `occlusion_s` and ≥ 3 ranges exist, the
//!    filter is updated with the ranges alone: z, roll and pitch measured, x, y, yaw predicted,
//!    mode `plane_only` (flagged) while the predicted x/y/yaw σ stay within
//!    `plane_only_max_xy_m` / `plane_only_max_yaw_deg` (× `plane_only_sigmas`); otherwise the
//!    output is invalid (`no_tag`), never stale;
//! 4. the pose filter ([`PoseFilter`]) takes the joint pose and covariance; the output is its
//!    posterior when `smooth` is on and the update was accepted, else the frame's own solve;
//! 5. the ranges' scatter about the solve beyond their own σ is learned as a range model
//!    variance (a rig off its drawing, uncalibrated) and added to every range from then on.

use crate::apriltag::TagDetection;
use crate::camera::CameraModel;
use crate::crhf::RigSensor;
use crate::ippe::tag_pose_candidates;
use crate::joint::{
    predicted_range, solve_joint, JointOptions, JointProblem, JointSolution, RangeObservation,
    StartKind,
};
use crate::pose::Pose;
use crate::pose_filter::{PoseFilter, PoseFilterOptions, UpdateOutcome};
use crate::range_filter::{RangeFilter, RangeFilterOptions};
use nalgebra::Matrix6;
use serde::{Deserialize, Serialize};

/// How many times its corners-only residual variance the first frame's joint solve may leave
/// the corners before the ranges are taken to have forced them (see `Fusion::step`).
const FORCED_CORNERS: f64 = 4.0;

/// Largest residual of a dropped range still taken as the rig's model error (m); beyond, the
/// beam saw another surface (see `Fusion::learn_range_model`).
const RANGE_MODEL_MAX_M: f64 = 0.01;

/// Range model error left to the ranges' own σ (m): that much disagreement between the ranges
/// and the tag is as likely the camera's (calibrated intrinsics a few hundredths of a percent
/// off move the tag by tenths of a millimetre at 1–3 m, `crhf bench accuracy --bench
/// realistic`), and loosening exact ranges for it hands the solve the camera's error.
const RANGE_MODEL_FLOOR_M: f64 = 0.0005;

/// Options of the fused method (the `[fused]` table).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct FusionOptions {
    /// Joint solve.
    pub joint: JointOptions,
    /// Range filter.
    pub range: RangeFilterOptions,
    /// Pose filter.
    pub filter: PoseFilterOptions,
    /// σ of one corner coordinate (px); `None` = learn it from the solves' residuals.
    pub corner_sigma_px: Option<f64>,
    /// Corner σ before anything is learned (px).
    pub initial_corner_sigma_px: f64,
    /// Floor of the learned corner σ (px).
    pub min_corner_sigma_px: f64,
    /// Weight of one frame in the learned corner variance (0–1).
    pub corner_learn_rate: f64,
    /// Weight of one frame in the learned range model variance (0–1; 0 = off): what the ranges
    /// disagree with the joint solution beyond their own scatter (a rig off its model).
    pub range_model_learn_rate: f64,
    /// σ of a range when only frame-aligned ranges are given (no raw readings pushed) (m).
    pub aligned_range_sigma_m: f64,
    /// Longest tag loss bridged by plane-only output (s); then invalid.
    pub occlusion_s: f64,
    /// A `plane_only` row is valid only while `plane_only_sigmas` × its predicted horizontal
    /// σ (√(σx² + σy²) of the filter's covariance, growing with the time since the tag) stays
    /// within this (m).
    pub plane_only_max_xy_m: f64,
    /// … and `plane_only_sigmas` × its predicted yaw σ within this (degrees).
    pub plane_only_max_yaw_deg: f64,
    /// How many predicted σ must fit in the bounds above.
    pub plane_only_sigmas: f64,
    /// Output the filter's posterior instead of the frame's own solve.
    pub smooth: bool,
}

impl Default for FusionOptions {
    fn default() -> Self {
        Self {
            joint: JointOptions::default(),
            range: RangeFilterOptions::default(),
            filter: PoseFilterOptions::default(),
            corner_sigma_px: None,
            initial_corner_sigma_px: 0.3,
            min_corner_sigma_px: 0.01,
            corner_learn_rate: 0.05,
            range_model_learn_rate: 0.05,
            aligned_range_sigma_m: 0.005,
            occlusion_s: 1.0,
            plane_only_max_xy_m: 0.02,
            plane_only_max_yaw_deg: 2.0,
            plane_only_sigmas: 2.0,
            smooth: true,
        }
    }
}

impl FusionOptions {
    /// Check values serde cannot: `Err((field, why))` names the offending field.
    pub fn check(&self) -> Result<(), (String, String)> {
        for (k, v) in [
            ("occlusion_s", self.occlusion_s),
            ("plane_only_max_xy_m", self.plane_only_max_xy_m),
            ("plane_only_max_yaw_deg", self.plane_only_max_yaw_deg),
            ("plane_only_sigmas", self.plane_only_sigmas),
            ("aligned_range_sigma_m", self.aligned_range_sigma_m),
        ] {
            if !(v > 0.0 && v.is_finite()) {
                return Err((k.into(), format!("{v} must be positive")));
            }
        }
        for (k, v) in [
            ("corner_learn_rate", self.corner_learn_rate),
            ("range_model_learn_rate", self.range_model_learn_rate),
        ] {
            if !(0.0..=1.0).contains(&v) {
                return Err((k.into(), format!("{v} must be within 0..=1")));
            }
        }
        Ok(())
    }

    /// Whether a pose covariance `[δθ, δt]` (rad², m²) is tight enough in x, y and yaw (camera
    /// frame) for a `plane_only` row to be valid.
    pub fn plane_only_within_bounds(&self, cov: &Matrix6<f64>) -> bool {
        let k = self.plane_only_sigmas;
        let xy = (cov[(3, 3)] + cov[(4, 4)]).max(0.0).sqrt();
        let yaw = cov[(2, 2)].max(0.0).sqrt();
        k * xy <= self.plane_only_max_xy_m && k * yaw <= self.plane_only_max_yaw_deg.to_radians()
    }
}

/// How the fused estimate of a frame was made.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum FusedMode {
    /// Tag and every sensor.
    Full,
    /// Tag and fewer sensors than the rig has.
    Degraded,
    /// Tag, no ToF.
    ImageOnly,
    /// Tag lost: z, roll, pitch from the ranges; x, y, yaw predicted (flagged).
    PlaneOnly,
    /// Nothing usable (invalid).
    NoTag,
    /// The solve failed (invalid).
    Failed,
}

/// The fused output of one frame.
#[derive(Debug, Clone, PartialEq)]
pub struct FusedEstimate {
    /// Pose, when valid.
    pub pose: Option<Pose>,
    /// Covariance of `[δθ, δt]` (rad², m²) of the output.
    pub covariance: Option<Matrix6<f64>>,
    /// How it was made.
    pub mode: FusedMode,
    /// Ranges used (after outlier rejection).
    pub sensors_used: usize,
    /// Which start won (tag seen).
    pub start: Option<StartKind>,
    /// Corner σ used this frame (px).
    pub corner_sigma_px: f64,
}

/// What the fused solve needs to know about the camera, the rig and the tag.
#[derive(Debug, Clone, Copy)]
pub struct Geometry<'a> {
    /// Camera model (with distortion).
    pub camera: &'a CameraModel,
    /// ToF sensors in the camera frame.
    pub rig: &'a [RigSensor],
    /// Edge of the tag's black border square (m).
    pub tag_size_m: f64,
}

/// The fused estimator's state across frames.
#[derive(Debug, Clone)]
pub struct Fusion {
    /// Options.
    pub opts: FusionOptions,
    ranges: RangeFilter,
    filter: PoseFilter,
    corner_var: Option<f64>,
    /// Learned range model variance (m²), added to every range's own.
    range_model_var: f64,
    /// Frames the range model variance has learned from.
    range_model_frames: u64,
    /// The ranges' own variance (m²), averaged as `range_model_var` is.
    range_own_var: f64,
    /// Frames the corner variance has learned from.
    corner_frames: u64,
    last_tag_s: f64,
}

impl Fusion {
    /// A fused estimator for a rig of `nsensors`.
    pub fn new(nsensors: usize, opts: FusionOptions) -> Self {
        Self {
            opts,
            ranges: RangeFilter::new(nsensors, opts.range),
            filter: PoseFilter::new(opts.filter),
            corner_var: None,
            range_model_var: 0.0,
            range_model_frames: 0,
            range_own_var: 0.0,
            corner_frames: 0,
            last_tag_s: f64::NEG_INFINITY,
        }
    }

    /// Buffer one ToF reading of sensor `idx` (0-based) stamped `t_s` (`None` = no reading).
    pub fn push_range(&mut self, idx: usize, t_s: f64, d_m: Option<f64>) {
        self.ranges.push(idx, t_s, d_m);
    }

    /// Corner σ in use (px).
    pub fn corner_sigma_px(&self) -> f64 {
        match self.opts.corner_sigma_px {
            Some(s) => s,
            None => self
                .corner_var
                .map(f64::sqrt)
                .unwrap_or(self.opts.initial_corner_sigma_px)
                .max(self.opts.min_corner_sigma_px),
        }
    }

    /// The range observations of a frame: filtered readings if any were pushed, else `aligned`,
    /// each less its sensor's footprint bias (`bias_m[i]`, 0 where absent).
    fn observations(
        &mut self,
        t_s: f64,
        rig: &[RigSensor],
        aligned: &[Option<f64>],
        bias_m: &[f64],
    ) -> Vec<RangeObservation> {
        let mut obs = Vec::new();
        if !self.ranges.is_empty() {
            self.ranges
                .forget_before(t_s - 4.0 * self.opts.range.max_back_s.max(0.1));
            let known: Vec<bool> = (0..self.ranges.nsensors())
                .map(|i| self.ranges.sigma_known(i))
                .collect();
            for (i, e) in self.ranges.estimate_all(t_s).into_iter().enumerate() {
                if let (Some(e), Some(s)) = (e, rig.get(i)) {
                    obs.push(RangeObservation {
                        sensor: i,
                        origin: s.position,
                        direction: s.direction,
                        range_m: e.range_m,
                        sigma_m: e.sigma_m.max(1e-6),
                    });
                }
            }
            // First readings of a sensor (nothing learned yet): rather than the initial guess,
            // bound σ by how well the touch points agree on one plane (3× the plane-fit RMS).
            if known.iter().any(|k| !k) && obs.len() >= 4 {
                let pts: Vec<nalgebra::Vector3<f64>> = obs
                    .iter()
                    .map(|o| o.origin + o.direction * o.range_m)
                    .collect();
                if let Some(fit) = crate::plane::fit_plane(&pts) {
                    let dof = (pts.len() - 3) as f64;
                    let ssr: f64 = pts.iter().map(|p| fit.distance(p).powi(2)).sum();
                    let bound = (3.0 * (ssr / dof).sqrt()).max(self.opts.range.min_sigma_m);
                    for o in obs.iter_mut().filter(|o| !known[o.sensor]) {
                        o.sigma_m = o.sigma_m.min(bound).max(1e-6);
                    }
                }
            }
        } else {
            for (i, (s, d)) in rig.iter().zip(aligned).enumerate() {
                if let Some(d) = d.filter(|d| d.is_finite() && *d > 0.0) {
                    obs.push(RangeObservation {
                        sensor: i,
                        origin: s.position,
                        direction: s.direction,
                        range_m: d,
                        sigma_m: self.opts.aligned_range_sigma_m.max(1e-6),
                    });
                }
            }
        }
        let model_var = self.range_model_applied();
        for o in &mut obs {
            o.range_m -= bias_m.get(o.sensor).copied().unwrap_or(0.0);
            o.sigma_m = (o.sigma_m * o.sigma_m + model_var).sqrt();
        }
        obs.retain(|o| o.range_m.is_finite() && o.range_m > 0.0);
        obs
    }

    /// The fused estimate at `t_s` from the detection (if the tag was seen), the CRHF pose of the
    /// same frame (a start) and the frame-aligned ranges (used only when no reading was pushed),
    /// every range less its sensor's footprint bias `bias_m` (crate::footprint; empty = none).
    pub fn step(
        &mut self,
        t_s: f64,
        geo: &Geometry,
        det: Option<&TagDetection>,
        crhf: Option<&Pose>,
        aligned: &[Option<f64>],
        bias_m: &[f64],
    ) -> FusedEstimate {
        let (camera, rig, tag_size_m) = (geo.camera, geo.rig, geo.tag_size_m);
        let obs = self.observations(t_s, rig, aligned, bias_m);
        let sigma_px = self.corner_sigma_px();
        let invalid = |mode| FusedEstimate {
            pose: None,
            covariance: None,
            mode,
            sensors_used: 0,
            start: None,
            corner_sigma_px: sigma_px,
        };
        if !t_s.is_finite() {
            return invalid(FusedMode::Failed);
        }
        let Some(det) = det else {
            return self.tag_lost(t_s, &obs, sigma_px);
        };
        let mut starts: Vec<(StartKind, Pose)> = Vec::with_capacity(4);
        if let Some(p) = crhf {
            starts.push((StartKind::Crhf, *p));
        }
        let kinds = [StartKind::PlanarBest, StartKind::PlanarOther];
        for (c, k) in tag_pose_candidates(camera, &det.corners, tag_size_m)
            .iter()
            .zip(kinds)
        {
            starts.push((k, c.pose));
        }
        if let Some((p, _)) = self.filter.predicted(t_s) {
            starts.push((StartKind::Prediction, p));
        }
        let problem = JointProblem {
            camera,
            tag_size_m,
            corners: Some(det.corners),
            corner_sigma_px: sigma_px,
            ranges: obs,
        };
        let Some(mut sol) = solve_joint(&problem, &starts, &self.opts.joint) else {
            return invalid(FusedMode::Failed);
        };
        self.last_tag_s = t_s;
        // Learn the corner σ from this frame's residuals (their degrees of freedom unbias it),
        // an exponential average (`corner_learn_rate`). (A plain 1/n mean over the first frames
        // learned faster but trusted small tags' correlated corner errors too early: fused pitch
        // 1.055 × CRHF's at 3 m with exact ranges, `crhf bench accuracy --quick`.)
        let mut sigma_px = sigma_px;
        // The first frame's ranges carry only a bounded σ (see `observations`): where that
        // bound trusted noisy ranges, their pull shows up as corner residuals, which would be
        // learned as corner noise for the next few dozen frames. That frame teaches the corner
        // σ from the corners alone instead when the joint solve left the corners more than
        // `FORCED_CORNERS` times the residual variance they have alone (independent 800×600
        // off-axis scene, ranges σ 5 mm: fused z 0.31 mm against ATDA's 0.27 before, 0.23 with
        // this).
        let first = if self.opts.corner_sigma_px.is_none()
            && self.corner_var.is_none()
            && !problem.ranges.is_empty()
        {
            let corners_only = JointProblem {
                ranges: Vec::new(),
                ..problem.clone()
            };
            let planar: Vec<(StartKind, Pose)> = starts
                .iter()
                .filter(|(k, _)| matches!(k, StartKind::PlanarBest | StartKind::PlanarOther))
                .cloned()
                .collect();
            solve_joint(&corners_only, &planar, &self.opts.joint)
                .filter(|s| s.corner_dof > 0.5 && sol.corner_dof > 0.5)
                .filter(|s| {
                    sol.corner_ssr_px2 / sol.corner_dof
                        > FORCED_CORNERS * s.corner_ssr_px2 / s.corner_dof
                })
                .map(|s| (s.corner_ssr_px2, s.corner_dof))
        } else {
            None
        };
        let (ssr, dof) = first.unwrap_or((sol.corner_ssr_px2, sol.corner_dof));
        if self.opts.corner_sigma_px.is_none() && dof > 0.5 {
            let v = ssr / dof;
            if v.is_finite() {
                let a = self.opts.corner_learn_rate.clamp(0.0, 1.0);
                self.corner_var = Some(match self.corner_var {
                    Some(old) => old + a * (v.min(25.0 * old.max(1e-4)) - old),
                    None => v,
                });
                self.corner_frames += 1;
                // The very first frame was solved with the initial guess: solve it again with
                // what it taught (once per estimator).
                if self.corner_frames == 1 {
                    let learned = self.corner_sigma_px();
                    let again = JointProblem {
                        corner_sigma_px: learned,
                        ..problem.clone()
                    };
                    if let Some(s) = solve_joint(&again, &starts, &self.opts.joint) {
                        sol = s;
                        sigma_px = learned;
                    }
                }
            }
        }
        self.learn_range_model(&problem.ranges, &sol);
        let used = problem.ranges.len() - sol.rejected_sensors.len();
        let mode = if used == 0 {
            FusedMode::ImageOnly
        } else if used < rig.len() {
            FusedMode::Degraded
        } else {
            FusedMode::Full
        };
        let outcome = self.filter.update_pose(t_s, &sol.pose, &sol.covariance);
        let (pose, cov) = match (self.opts.smooth, outcome) {
            (true, UpdateOutcome::Accepted(_)) => (
                self.filter.pose().unwrap_or(sol.pose),
                self.filter.covariance().unwrap_or(sol.covariance),
            ),
            _ => (sol.pose, sol.covariance),
        };
        FusedEstimate {
            pose: Some(pose),
            covariance: Some(cov),
            mode,
            sensors_used: used,
            start: Some(sol.start),
            corner_sigma_px: sigma_px,
        }
    }

    /// The range model variance added to every range's own (m²): what was learned beyond
    /// `RANGE_MODEL_FLOOR_M` and beyond the ranges' own variance (below that, the estimate
    /// is within its own scatter: ranges σ 5 mm learned ±1.3 mm of it over 20–40 frames).
    fn range_model_applied(&self) -> f64 {
        let floor = (RANGE_MODEL_FLOOR_M * RANGE_MODEL_FLOOR_M).max(self.range_own_var);
        (self.range_model_var - floor).max(0.0)
    }

    /// Learn the range model variance from a solve's range residuals: what the ranges scatter
    /// about the solution beyond their own σ is the rig's model error (a beam tilted or moved
    /// off where the rig says, uncalibrated: millimetres on a tilting deck where the scatter in
    /// time is micrometres), shared by every range. Variance-component estimation: each
    /// residual's expected square is its redundancy (1 − its leverage in the solve) × its σ²,
    /// so the frame's estimate is (Σ r² − Σ (1 − h) σ_own²) / Σ (1 − h); a plain n − 3 count
    /// of the degrees of freedom fed back on itself (looser ranges, the corners' tilt noise in the residuals,
    /// looser still) until a 3 m solve flipped.
    fn learn_range_model(&mut self, ranges: &[RangeObservation], sol: &JointSolution) {
        let a = self.opts.range_model_learn_rate.clamp(0.0, 1.0);
        let kept: Vec<&RangeObservation> = ranges
            .iter()
            .filter(|o| !sol.rejected_sensors.contains(&o.sensor))
            .collect();
        if a == 0.0
            || ranges.len() < 4
            || kept.len() != sol.range_residuals_m.len()
            || kept.len() != sol.range_leverages.len()
        {
            return;
        }
        let applied = self.range_model_applied();
        let (mut ssr, mut expected_own, mut redundancy) = (0.0, 0.0, 0.0);
        // A sensor dropped this frame is counted too while its residual is a rig's, not another
        // surface's (within `RANGE_MODEL_MAX_M`): else a rig off its model by millimetres, whose
        // ranges' own σ is micrometres, is dropped every frame and never learned from.
        for o in ranges
            .iter()
            .filter(|o| sol.rejected_sensors.contains(&o.sensor))
        {
            let Some(p) = predicted_range(&sol.pose, &o.origin, &o.direction) else {
                return;
            };
            let r = o.range_m - p;
            if r.abs() > RANGE_MODEL_MAX_M {
                continue;
            }
            let own = (o.sigma_m * o.sigma_m - applied).max(0.0);
            ssr += r * r;
            expected_own += own;
            redundancy += 1.0;
        }
        for ((o, r), h) in kept
            .iter()
            .zip(&sol.range_residuals_m)
            .zip(&sol.range_leverages)
        {
            let var = o.sigma_m * o.sigma_m;
            let h = h.clamp(0.0, 1.0);
            ssr += r * r;
            expected_own += (1.0 - h) * (var - applied).max(0.0);
            redundancy += 1.0 - h;
        }
        let estimate = (ssr - expected_own) / redundancy;
        if redundancy > 0.5 && estimate.is_finite() {
            // A running mean over the first 1/a frames, then the exponential average.
            self.range_model_frames += 1;
            let a = a.max(1.0 / self.range_model_frames as f64);
            self.range_model_var =
                (self.range_model_var + a * (estimate - self.range_model_var)).max(0.0);
            self.range_own_var += a * (expected_own / redundancy - self.range_own_var);
        }
    }

    fn tag_lost(&mut self, t_s: f64, obs: &[RangeObservation], sigma_px: f64) -> FusedEstimate {
        let mut out = FusedEstimate {
            pose: None,
            covariance: None,
            mode: FusedMode::NoTag,
            sensors_used: 0,
            start: None,
            corner_sigma_px: sigma_px,
        };
        if t_s - self.last_tag_s > self.opts.occlusion_s {
            self.filter.reset();
            return out;
        }
        if obs.len() < 3 || !self.filter.is_initialized() {
            return out;
        }
        if self.filter.update_ranges(t_s, obs).used() {
            // x, y and yaw are predictions: valid only while their predicted σ is within the
            // stated bounds; the filter keeps following the plane either way.
            let cov = self.filter.covariance();
            if cov.is_some_and(|c| self.opts.plane_only_within_bounds(&c)) {
                out.pose = self.filter.pose();
                out.covariance = cov;
                out.mode = FusedMode::PlaneOnly;
                out.sensors_used = obs.len();
            }
        }
        out
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::apriltag::{homography_from_corners, TagDetection};
    use crate::kabsch::tag_square;
    use crate::plane::DeckPlane;
    use crate::pose::from_euler_rpy;
    use nalgebra::{Translation3, Vector3};
    use rand::{Rng, SeedableRng};

    const TAG: f64 = 0.2;

    fn rig() -> Vec<RigSensor> {
        let a = 0.137 / 2f64.sqrt();
        vec![
            RigSensor::at_xy(a, -a),
            RigSensor::at_xy(a, a),
            RigSensor::at_xy(-a, a),
            RigSensor::at_xy(-a, -a),
        ]
    }

    /// A deck swaying sideways (0.15 m, 3 s: at its turning point, 0.66 m/s², at t = 3 s),
    /// heaving and rolling under a camera 1.5 m up.
    fn truth(t: f64) -> Pose {
        let w = std::f64::consts::TAU;
        Pose::from_parts(
            Translation3::new(
                0.15 * (w * t / 3.0).cos(),
                0.05 * (w * t / 5.0).sin(),
                1.5 + 0.1 * (w * t / 4.0).sin(),
            ),
            from_euler_rpy(
                0.06 * (w * t / 4.5).sin(),
                0.04 * (w * t / 3.5).cos(),
                0.3 + 0.1 * (w * t / 6.0).sin(),
            ),
        )
    }

    fn gauss(rng: &mut rand::rngs::StdRng) -> f64 {
        let u: f64 = rng.gen::<f64>().max(1e-300);
        (-2.0 * u.ln()).sqrt() * (std::f64::consts::TAU * rng.gen::<f64>()).cos()
    }

    /// The deck plane of tag pose `p` (its z axis the normal).
    fn deck_plane(p: &Pose) -> DeckPlane {
        DeckPlane::from_point_normal(p.translation.vector, p.rotation * Vector3::z()).unwrap()
    }

    /// The tag of pose `p` as the detector would report it, corners with noise σ `sigma_px`.
    fn detection(
        cam: &CameraModel,
        p: &Pose,
        sigma_px: f64,
        rng: &mut rand::rngs::StdRng,
    ) -> TagDetection {
        let corners = tag_square(TAG).map(|q| {
            let mut c = cam
                .project(&(p.rotation * q + p.translation.vector))
                .unwrap();
            c.x += sigma_px * gauss(rng);
            c.y += sigma_px * gauss(rng);
            c
        });
        TagDetection {
            id: 0,
            hamming: 0,
            decision_margin: 50.0,
            corners,
            center: cam.project(&p.translation.vector).unwrap(),
            homography: homography_from_corners(&corners).unwrap(),
            footprint: None,
            pad: None,
        }
    }

    /// Run 0–5 s at 20 Hz with the tag hidden in [3, 4) s, ranges (σ 2 mm) throughout; for each
    /// frame: time, hidden, the output and its translation error against the truth (m).
    fn occlusion_run(opts: FusionOptions) -> Vec<(f64, bool, FusedEstimate, Option<f64>)> {
        let cam = CameraModel::paper_default();
        let rig = rig();
        let geo = Geometry {
            camera: &cam,
            rig: &rig,
            tag_size_m: TAG,
        };
        let mut f = Fusion::new(rig.len(), opts);
        let mut rng = rand::rngs::StdRng::seed_from_u64(9);
        let mut out = Vec::new();
        for k in 0..100 {
            let t = k as f64 * 0.05;
            let p = truth(t);
            let plane = deck_plane(&p);
            let ranges: Vec<Option<f64>> = rig
                .iter()
                .map(|s| {
                    plane
                        .beam_range(&s.position, &s.direction)
                        .map(|d| d + 0.002 * gauss(&mut rng))
                })
                .collect();
            let hidden = (3.0..4.0).contains(&t);
            let det = (!hidden).then(|| detection(&cam, &p, 0.1, &mut rng));
            let e = f.step(t, &geo, det.as_ref(), None, &ranges, &[]);
            let err = e
                .pose
                .map(|q| (q.translation.vector - p.translation.vector).norm());
            out.push((t, hidden, e, err));
        }
        out
    }

    /// Corner σ of the bent-rig runs (px).
    const CORNER_PX: f64 = 0.05;

    /// A rig bent off the drawing the estimator is given (each sensor 3 mm off, its beam 1.5°
    /// off the axis), exact ranges at 100 Hz, corners σ 0.05 px, 0–8 s at 20 Hz: the fused z
    /// error per frame (m) and how many frames used every sensor. `bent = false`: the
    /// estimator is given the true rig.
    fn bent_rig_run(opts: FusionOptions, bent: bool) -> (Vec<f64>, usize) {
        let cam = CameraModel::paper_default();
        let drawn = rig();
        let truth_rig: Vec<RigSensor> = drawn
            .iter()
            .enumerate()
            .map(|(i, s)| {
                let a = 0.7 + 1.9 * i as f64;
                let off = Vector3::new(a.cos(), a.sin(), 0.0);
                let tilt = 1.5f64.to_radians();
                RigSensor {
                    position: s.position + 0.003 * off,
                    direction: (Vector3::z() + tilt.tan() * Vector3::new(-a.sin(), a.cos(), 0.0))
                        .normalize(),
                }
            })
            .collect();
        let given = if bent { &drawn } else { &truth_rig };
        let geo = Geometry {
            camera: &cam,
            rig: given,
            tag_size_m: TAG,
        };
        let mut f = Fusion::new(drawn.len(), opts);
        let mut rng = rand::rngs::StdRng::seed_from_u64(3);
        let mut errors = Vec::new();
        let mut full = 0;
        for k in 0..800 {
            let t = k as f64 * 0.01;
            let p = truth(t);
            let plane = deck_plane(&p);
            for (i, s) in truth_rig.iter().enumerate() {
                f.push_range(i, t, plane.beam_range(&s.position, &s.direction));
            }
            if k % 5 != 0 {
                continue;
            }
            let det = detection(&cam, &p, CORNER_PX, &mut rng);
            let e = f.step(t, &geo, Some(&det), None, &[], &[]);
            full += usize::from(e.mode == FusedMode::Full);
            errors.push(e.pose.map_or(f64::INFINITY, |q| {
                (q.translation.vector.z - p.translation.vector.z).abs()
            }));
        }
        (errors, full)
    }

    fn mean(v: &[f64]) -> f64 {
        v.iter().sum::<f64>() / v.len() as f64
    }

    #[test]
    fn a_rig_off_its_drawing_is_learned_as_range_model_error() {
        let off = FusionOptions {
            range_model_learn_rate: 0.0,
            ..Default::default()
        };
        let (learning, learning_full) = bent_rig_run(FusionOptions::default(), true);
        let (fixed, fixed_full) = bent_rig_run(off, true);
        let frames = learning.len();
        println!(
            "bent rig: learning z MAE {:.3} mm, every sensor used in {learning_full}/{frames} \
             frames; not learning {:.3} mm, {fixed_full}/{frames}",
            mean(&learning) * 1e3,
            mean(&fixed) * 1e3
        );
        // Exact ranges (σ micrometres) millimetres off the plane they should share: without
        // the learned model error a sensor is dropped as an outlier in many frames …
        assert!(fixed_full < frames * 3 / 4, "{fixed_full}/{frames}");
        // … with it every sensor stays, and the pose is no worse for it.
        assert!(learning_full > frames * 19 / 20, "{learning_full}/{frames}");
        assert!(mean(&learning) < 1.1 * mean(&fixed));
        // The rig as it is: nothing to learn, and the poses are those without learning.
        let (right_on, _) = bent_rig_run(FusionOptions::default(), false);
        let (right_off, _) = bent_rig_run(off, false);
        assert_eq!(right_on, right_off);
        assert!(mean(&right_on) < 0.2 * mean(&fixed), "{}", mean(&right_on));
    }

    #[test]
    fn plane_only_rows_are_valid_only_while_the_prediction_is_within_bounds() {
        let opts = FusionOptions {
            aligned_range_sigma_m: 0.002,
            ..Default::default()
        };
        let rows = occlusion_run(opts);
        let mut bridged = 0;
        let mut lapsed = false;
        for (t, hidden, e, err) in &rows {
            if let Some(err) = err {
                assert!(*err <= 0.020, "t {t:.2}: valid row {:.1} mm off", err * 1e3);
            }
            if *hidden {
                if e.pose.is_some() {
                    assert_eq!(e.mode, FusedMode::PlaneOnly, "t {t:.2}");
                    assert!(!lapsed, "t {t:.2}: valid again after the bound lapsed");
                    bridged += 1;
                } else {
                    assert_eq!(e.mode, FusedMode::NoTag);
                    lapsed = true;
                }
            } else {
                assert!(e.pose.is_some(), "t {t:.2}: tag seen, no pose");
            }
        }
        assert!(
            (1..20).contains(&bridged),
            "{bridged} of 20 hidden frames bridged"
        );
        // The same run with the bound off (the old behaviour): the sway carries the predicted
        // x far off within the second — what the bound is there to stop.
        let unbounded = FusionOptions {
            plane_only_max_xy_m: 10.0,
            plane_only_max_yaw_deg: 360.0,
            ..opts
        };
        let rows = occlusion_run(unbounded);
        let valid_hidden = rows.iter().filter(|r| r.1 && r.2.pose.is_some()).count();
        let worst = rows
            .iter()
            .filter(|r| r.1)
            .filter_map(|r| r.3)
            .fold(0.0, f64::max);
        eprintln!(
            "bounded: {bridged} of 20 hidden frames bridged; unbounded: {valid_hidden}, worst {:.1} mm",
            worst * 1e3
        );
        assert!(valid_hidden >= 19, "{valid_hidden}");
        assert!(worst > 0.05, "unbounded worst {:.1} mm", worst * 1e3);
    }

    #[test]
    fn the_bound_follows_the_covariance() {
        let o = FusionOptions::default();
        let mut c = Matrix6::zeros();
        // 2 σ of √(σx² + σy²) = 2 · 9.9 mm ≤ 20 mm; yaw 0.5°.
        c[(3, 3)] = 0.007f64.powi(2);
        c[(4, 4)] = 0.007f64.powi(2);
        c[(2, 2)] = 0.5f64.to_radians().powi(2);
        assert!(o.plane_only_within_bounds(&c));
        c[(4, 4)] = 0.0075f64.powi(2);
        assert!(!o.plane_only_within_bounds(&c));
        c[(4, 4)] = 0.0;
        c[(2, 2)] = 1.01f64.to_radians().powi(2);
        assert!(!o.plane_only_within_bounds(&c));
        // z and tilt are measured: they do not count.
        c[(2, 2)] = 0.0;
        c[(5, 5)] = 1.0;
        c[(0, 0)] = 1.0;
        assert!(o.plane_only_within_bounds(&c));
        assert_eq!(o.check(), Ok(()));
        let bad = FusionOptions {
            plane_only_max_xy_m: -1.0,
            ..o
        };
        assert_eq!(bad.check().unwrap_err().0, "plane_only_max_xy_m");
    }
}
