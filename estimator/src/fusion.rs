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
//!    mode `plane_only` (flagged); otherwise the output is invalid (`no_tag`), never stale;
//! 4. the pose filter ([`PoseFilter`]) takes the joint pose and covariance; the output is its
//!    posterior when `smooth` is on and the update was accepted, else the frame's own solve.

use crate::apriltag::TagDetection;
use crate::camera::CameraModel;
use crate::crhf::RigSensor;
use crate::ippe::tag_pose_candidates;
use crate::joint::{solve_joint, JointOptions, JointProblem, RangeObservation, StartKind};
use crate::pose::Pose;
use crate::pose_filter::{PoseFilter, PoseFilterOptions, UpdateOutcome};
use crate::range_filter::{RangeFilter, RangeFilterOptions};
use nalgebra::Matrix6;
use serde::{Deserialize, Serialize};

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
    /// σ of a range when only frame-aligned ranges are given (no raw readings pushed) (m).
    pub aligned_range_sigma_m: f64,
    /// Longest tag loss bridged by plane-only output (s); then invalid.
    pub occlusion_s: f64,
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
            min_corner_sigma_px: 0.02,
            corner_learn_rate: 0.05,
            aligned_range_sigma_m: 0.005,
            occlusion_s: 1.0,
            smooth: true,
        }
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

    /// The range observations of a frame: filtered readings if any were pushed, else `aligned`.
    fn observations(
        &mut self,
        t_s: f64,
        rig: &[RigSensor],
        aligned: &[Option<f64>],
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
        obs.retain(|o| o.range_m.is_finite() && o.range_m > 0.0);
        obs
    }

    /// The fused estimate at `t_s` from the detection (if the tag was seen), the CRHF pose of the
    /// same frame (a start) and the frame-aligned ranges (used only when no reading was pushed).
    pub fn step(
        &mut self,
        t_s: f64,
        geo: &Geometry,
        det: Option<&TagDetection>,
        crhf: Option<&Pose>,
        aligned: &[Option<f64>],
    ) -> FusedEstimate {
        let (camera, rig, tag_size_m) = (geo.camera, geo.rig, geo.tag_size_m);
        let obs = self.observations(t_s, rig, aligned);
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
        let Some(sol) = solve_joint(&problem, &starts, &self.opts.joint) else {
            return invalid(FusedMode::Failed);
        };
        self.last_tag_s = t_s;
        // Learn the corner σ from this frame's residuals (their degrees of freedom unbias it).
        if self.opts.corner_sigma_px.is_none() && sol.corner_dof > 0.5 {
            let v = sol.corner_ssr_px2 / sol.corner_dof;
            if v.is_finite() {
                let a = self.opts.corner_learn_rate.clamp(0.0, 1.0);
                self.corner_var = Some(match self.corner_var {
                    Some(old) => old + a * (v.min(25.0 * old.max(1e-4)) - old),
                    None => v,
                });
            }
        }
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
            out.pose = self.filter.pose();
            out.covariance = self.filter.covariance();
            out.mode = FusedMode::PlaneOnly;
            out.sensors_used = obs.len();
        }
        out
    }
}
