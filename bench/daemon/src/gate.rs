//! The one target gate: which estimate of a frame may go to an autopilot, and whether it may go
//! now. Every path to an autopilot asks it — the live pipeline (`pipeline/send.rs`) and
//! `crhf replay --mavlink` (`replay_stream.rs`) — before the bridge applies its own wire checks
//! (docs/mavlink.md, "The target gate" and "What is never sent"). No paper equations.
//!
//! The rules, in the order they are applied:
//!
//! 1. **Mode**: the flown method's pose ([`Fly`]); `plane_only` (tag lost: x, y and yaw are
//!    predicted) is never a target — the daemon's choice falls back to CRHF, then ATDA.
//! 2. **Staleness**: nothing older than `max_age_s` minus a send margin (so the age on the wire
//!    stays within `max_age_s` too) at the time it is judged.
//! 3. **Coasting**: a pose made without a detection on its frame is a prediction, labelled at
//!    least `coasting`, and only sent while the tag was last seen at most `coast_limit_s` before
//!    (the tracker's `max_occlusion_s`).
//! 4. **Degradation**: nothing worse than `max_degradation` (`[mavlink]`).
//! 5. **Finiteness**: a non-finite pose or capture time is never sent (a non-finite range is
//!    dropped, the pose still goes).
//! 6. **Residuals** ([`ResidualLimits`], `[gate]` of bench.toml): a pose whose own evidence
//!    contradicts it is never sent, whatever the calibration files said — the tag must face the
//!    camera (a tag is only seen from its front: a mirrored camera, `fx < 0`, gives a pose seen
//!    from behind), the pose's corners reprojected must land on the frame's detected corners,
//!    and its plane must cross the optical axis where the ToF plane does.

use crate::target_stream::MavlinkConfig;
use crhf_bridge::{Degradation, TargetEstimate};
use crhf_estimator::apriltag::CORNER_TAG_UNITS;
use crhf_estimator::frame::{EstimateMode, EstimatorOptions, FrameEstimate};
use crhf_estimator::{CameraModel, Pose};
use nalgebra::Vector3;
use serde::Deserialize;
use std::collections::BTreeMap;
use std::fmt;
use std::str::FromStr;

/// 1σ of a fused target: position along the camera axes (m) and yaw about the optical axis (rad),
/// from the fused covariance of `[δθ, δt]` (camera frame).
pub type TargetStd = Option<([f64; 3], f64)>;

/// Which method's estimate a path flies on.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum Fly {
    /// What the live daemon flies: fused unless plane-only, else CRHF, else ATDA.
    #[default]
    Daemon,
    /// The fused method only.
    Fused,
    /// CRHF only.
    Crhf,
    /// ATDA only.
    Atda,
}

impl Fly {
    /// The name `--fly` takes.
    pub fn name(self) -> &'static str {
        match self {
            Fly::Daemon => "daemon",
            Fly::Fused => "fused",
            Fly::Crhf => "crhf",
            Fly::Atda => "atda",
        }
    }
}

impl fmt::Display for Fly {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.name())
    }
}

impl FromStr for Fly {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, Self::Err> {
        match s.trim().to_ascii_lowercase().as_str() {
            "daemon" => Ok(Fly::Daemon),
            "fused" => Ok(Fly::Fused),
            "crhf" => Ok(Fly::Crhf),
            "atda" => Ok(Fly::Atda),
            _ => Err(format!(
                "unknown method {s:?} (expected daemon, fused, crhf or atda)"
            )),
        }
    }
}

/// A frame's candidate target, before the gate's rules.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Target {
    /// Tag pose in the camera frame.
    pub pose: Pose,
    /// How degraded the method says it is.
    pub degradation: Degradation,
    /// Its uncertainty (fused targets only).
    pub std: TargetStd,
}

/// The fused target: valid and not plane-only, labelled by its mode, with its 1σ.
fn fused_target(e: &FrameEstimate) -> Option<Target> {
    if !e.fused.valid() || e.fused.mode == EstimateMode::PlaneOnly {
        return None;
    }
    let pose = e.fused.pose?;
    let degradation = match e.fused.mode {
        EstimateMode::Degraded => Degradation::ReducedRange,
        EstimateMode::ImageOnly => Degradation::CameraOnly,
        EstimateMode::Predicted => Degradation::Coasting,
        _ => Degradation::Nominal,
    };
    let std = e.fused_covariance.and_then(|c| {
        let s = [c[(3, 3)].sqrt(), c[(4, 4)].sqrt(), c[(5, 5)].sqrt()];
        let yaw = c[(2, 2)].sqrt();
        (s.iter().all(|v| v.is_finite()) && yaw.is_finite()).then_some((s, yaw))
    });
    Some(Target {
        pose,
        degradation,
        std,
    })
}

/// The CRHF target, labelled by its mode.
fn crhf_target(e: &FrameEstimate) -> Option<Target> {
    let pose = e.crhf.pose?;
    let degradation = match e.crhf.mode {
        EstimateMode::Degraded => Degradation::ReducedRange,
        EstimateMode::Predicted => Degradation::Coasting,
        _ => Degradation::Nominal,
    };
    Some(Target {
        pose,
        degradation,
        std: None,
    })
}

/// The ATDA target: always camera-only.
fn atda_target(e: &FrameEstimate) -> Option<Target> {
    e.atda.pose.map(|pose| Target {
        pose,
        degradation: Degradation::CameraOnly,
        std: None,
    })
}

/// The candidate target of `fly` for a frame (rule 1): `None` when that method has no pose or
/// only a plane-only one.
pub fn candidate(e: &FrameEstimate, fly: Fly) -> Option<Target> {
    match fly {
        Fly::Daemon => fused_target(e)
            .or_else(|| crhf_target(e))
            .or_else(|| atda_target(e)),
        Fly::Fused => fused_target(e),
        Fly::Crhf => crhf_target(e),
        Fly::Atda => atda_target(e),
    }
}

/// The target the daemon offers for a frame: fused when valid and not plane-only (issue 7), else
/// CRHF, else ATDA (docs/fusion.md, degradation), else none. Rule 1 only: see [`TargetGate`].
pub fn target_of(e: &FrameEstimate) -> Option<(Pose, Degradation)> {
    target_with_std(e).map(|(p, d, _)| (p, d))
}

/// [`target_of`] with the uncertainty the `px4-vte` profile sends (fused targets only).
pub fn target_with_std(e: &FrameEstimate) -> Option<(Pose, Degradation, TargetStd)> {
    candidate(e, Fly::Daemon).map(|t| (t.pose, t.degradation, t.std))
}

/// How far a pose's own residuals may be off before it is refused: `[gate]` of bench.toml.
/// Each limit is the larger of an absolute and a relative bound, so neither a distant small tag
/// (pixel noise) nor a close large one (tiny relative errors, many pixels) is refused for noise.
#[derive(Debug, Clone, Copy, PartialEq, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct ResidualLimits {
    /// RMS distance (px) of the pose's reprojected corners from the detected ones …
    pub max_reprojection_px: f64,
    /// … or this fraction of the tag's mean edge in the image, whichever is larger.
    pub max_reprojection_rel: f64,
    /// Where the pose's tag plane crosses the optical axis vs where the ToF plane does (m) …
    pub max_plane_m: f64,
    /// … or this fraction of the ToF range, whichever is larger.
    pub max_plane_rel: f64,
    /// Largest angle (deg) between the line of sight and the tag's normal: beyond it the tag
    /// is seen edge-on or from behind, which no detection can be.
    pub max_view_angle_deg: f64,
}

impl Default for ResidualLimits {
    fn default() -> Self {
        ResidualLimits {
            max_reprojection_px: 4.0,
            max_reprojection_rel: 0.08,
            max_plane_m: 0.08,
            max_plane_rel: 0.08,
            max_view_angle_deg: 80.0,
        }
    }
}

impl ResidualLimits {
    /// Values serde cannot check: `Err((key, why))`.
    pub fn check(&self) -> Result<(), (String, String)> {
        for (k, v) in [
            ("max_reprojection_px", self.max_reprojection_px),
            ("max_reprojection_rel", self.max_reprojection_rel),
            ("max_plane_m", self.max_plane_m),
            ("max_plane_rel", self.max_plane_rel),
        ] {
            if !(v > 0.0 && v.is_finite()) {
                return Err((k.into(), format!("{v} must be positive")));
            }
        }
        if !(self.max_view_angle_deg > 0.0 && self.max_view_angle_deg < 90.0) {
            return Err((
                "max_view_angle_deg".into(),
                format!("{} must be within 0..90", self.max_view_angle_deg),
            ));
        }
        Ok(())
    }
}

/// What the residual rule checks a pose against: the camera and tag the estimate was made with
/// and the limits.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ResidualCheck {
    /// The camera the estimator used.
    pub camera: CameraModel,
    /// The tag's edge (m).
    pub tag_size_m: f64,
    /// The limits.
    pub limits: ResidualLimits,
}

/// A pose's residuals against its own frame's evidence.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Residuals {
    /// Angle (deg) between the line of sight to the tag and the tag's normal (into the tag).
    pub view_angle_deg: f64,
    /// RMS corner reprojection error (px) and the tag's mean edge (px); `None` without a
    /// detection on the frame (a prediction) or when a corner projects behind the camera.
    pub reprojection_px: Option<(f64, f64)>,
    /// The pose's plane minus the ToF plane along the optical axis (m), and the ToF range;
    /// `None` without a ToF plane.
    pub plane_m: Option<(f64, f64)>,
}

impl ResidualCheck {
    /// The residuals of `pose` against frame `e`.
    pub fn residuals(&self, e: &FrameEstimate, pose: &Pose) -> Residuals {
        let t = pose.translation.vector;
        // docs/conventions.md: the tag's z points into the platform, away from the camera.
        let n = pose.rotation * Vector3::z();
        let cos = n.dot(&t) / t.norm().max(1e-12);
        let view_angle_deg = cos.clamp(-1.0, 1.0).acos().to_degrees();
        let reprojection_px = e.detection.as_ref().and_then(|d| {
            let h = self.tag_size_m / 2.0;
            let mut sq = 0.0;
            for (k, [x, y]) in CORNER_TAG_UNITS.iter().enumerate() {
                let p = pose * nalgebra::Point3::new(x * h, y * h, 0.0);
                let px = self.camera.project(&p.coords)?;
                sq += (px - d.corners[k]).norm_squared();
            }
            let edge = (0..4)
                .map(|k| (d.corners[(k + 1) % 4] - d.corners[k]).norm())
                .sum::<f64>()
                / 4.0;
            Some(((sq / 4.0).sqrt(), edge))
        });
        let plane_m = e.range_m.filter(|r| r.is_finite()).and_then(|r| {
            // The tag plane n·(p − t) = 0 meets the optical axis p = (0, 0, s) at s = n·t / n_z.
            (n.z.abs() > 1e-6).then(|| (n.dot(&t) / n.z - r, r))
        });
        Residuals {
            view_angle_deg,
            reprojection_px,
            plane_m,
        }
    }

    /// The refusal `pose` earns on frame `e`, if any.
    pub fn judge(&self, e: &FrameEstimate, pose: &Pose) -> Option<Refusal> {
        let l = &self.limits;
        let r = self.residuals(e, pose);
        if !(r.view_angle_deg <= l.max_view_angle_deg) {
            return Some(Refusal::FacingAway {
                view_angle_deg: r.view_angle_deg,
            });
        }
        if let Some((px, edge)) = r.reprojection_px {
            if !(px <= l.max_reprojection_px.max(l.max_reprojection_rel * edge)) {
                return Some(Refusal::Reprojection { rms_px: px });
            }
        }
        if let Some((dz, range)) = r.plane_m {
            if !(dz.abs() <= l.max_plane_m.max(l.max_plane_rel * range)) {
                return Some(Refusal::PlaneResidual { off_m: dz });
            }
        }
        None
    }
}

/// What the gate is set to.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct GateConfig {
    /// The method flown on.
    pub fly: Fly,
    /// Nothing older than this on the wire (s): `[mavlink] max_age_s`.
    pub max_age_s: f64,
    /// Worst degradation still sent: `[mavlink] max_degradation` (plane-only never is).
    pub max_degradation: Degradation,
    /// A prediction is sent only this long after the tag was last seen (s): the tracker's
    /// `max_occlusion_s`.
    pub coast_limit_s: f64,
    /// The residual rule (6); `None` skips it (a gate that knows no camera).
    pub residuals: Option<ResidualCheck>,
}

impl GateConfig {
    /// The daemon's gate for a `[mavlink]` table and the estimator's options (no residual rule
    /// until [`GateConfig::with_residuals`]).
    pub fn new(mavlink: &MavlinkConfig, opts: &EstimatorOptions) -> Self {
        GateConfig {
            fly: Fly::Daemon,
            max_age_s: mavlink.max_age_s,
            max_degradation: mavlink.max_degradation,
            coast_limit_s: opts.tracker.max_occlusion_s,
            residuals: None,
        }
    }

    /// The same gate checking each pose's residuals against the camera and tag it was made with.
    pub fn with_residuals(
        self,
        camera: CameraModel,
        tag_size_m: f64,
        limits: ResidualLimits,
    ) -> Self {
        GateConfig {
            residuals: Some(ResidualCheck {
                camera,
                tag_size_m,
                limits,
            }),
            ..self
        }
    }

    /// Judged before encoding and writing: this margin keeps the age *on the wire* within
    /// `max_age_s` too (a starved host can take milliseconds to write), seconds.
    pub fn send_margin_s(&self) -> f64 {
        (0.2 * self.max_age_s).max(0.002)
    }
}

/// Why the gate refused a frame's target.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Refusal {
    /// The flown method has no pose (or only a plane-only one) on this frame.
    NoTarget,
    /// Older than `max_age_s` less the send margin when judged.
    Stale {
        /// now − capture time (s).
        age_s: f64,
    },
    /// A prediction made longer after the tag was last seen than the coasting limit.
    CoastedTooLong {
        /// capture time − time the tag was last seen (s); `None`: never seen.
        since_seen_s: Option<f64>,
    },
    /// More degraded than `max_degradation`.
    Degraded(Degradation),
    /// Non-finite pose or capture time.
    NonFinite,
    /// The tag would be seen edge-on or from behind (rule 6).
    FacingAway {
        /// Angle between the line of sight and the tag's normal (deg).
        view_angle_deg: f64,
    },
    /// The pose's corners reprojected miss the detected ones (rule 6).
    Reprojection {
        /// RMS corner error (px).
        rms_px: f64,
    },
    /// The pose's plane is not where the ToF sensors measure it (rule 6).
    PlaneResidual {
        /// Pose plane − ToF plane along the optical axis (m).
        off_m: f64,
    },
}

impl Refusal {
    /// A short stable key for counters.
    pub fn key(&self) -> &'static str {
        match self {
            Refusal::NoTarget => "no_target",
            Refusal::Stale { .. } => "stale",
            Refusal::CoastedTooLong { .. } => "coasted_too_long",
            Refusal::Degraded(_) => "degraded",
            Refusal::NonFinite => "non_finite",
            Refusal::FacingAway { .. } => "facing_away",
            Refusal::Reprojection { .. } => "reprojection",
            Refusal::PlaneResidual { .. } => "plane_residual",
        }
    }
}

impl fmt::Display for Refusal {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            Refusal::NoTarget => write!(f, "no valid pose"),
            Refusal::Stale { age_s } => write!(f, "{age_s:.3} s old"),
            Refusal::CoastedTooLong {
                since_seen_s: Some(s),
            } => write!(f, "predicted {s:.3} s after the tag was last seen"),
            Refusal::CoastedTooLong { since_seen_s: None } => {
                write!(f, "predicted, the tag never seen")
            }
            Refusal::Degraded(d) => write!(f, "degraded to {d}, beyond max_degradation"),
            Refusal::NonFinite => write!(f, "non-finite pose or capture time"),
            Refusal::FacingAway { view_angle_deg } => write!(
                f,
                "the tag would face away from the camera ({view_angle_deg:.0}° off the line of sight): check fx, fy"
            ),
            Refusal::Reprojection { rms_px } => write!(
                f,
                "its corners reprojected miss the detection by {rms_px:.1} px RMS: check the camera and [tag] size_m"
            ),
            Refusal::PlaneResidual { off_m } => write!(
                f,
                "its plane is {off_m:+.3} m from the ToF plane on the optical axis: check the camera and [tag] size_m"
            ),
        }
    }
}

/// One frame as the gate judged it.
#[derive(Debug, Clone, PartialEq)]
pub struct Judged {
    /// The candidate (what the output health reports), before the rules.
    pub target: Option<Target>,
    /// The estimate to send, or why not.
    pub verdict: Result<TargetEstimate, Refusal>,
}

impl Judged {
    /// What to hand the bridge for a frame that is not stale: the estimate to send, or an
    /// invalid one (nothing is sent; the bridge still sees the pipeline alive for HEARTBEAT).
    pub fn for_bridge(&self, e: &FrameEstimate) -> TargetEstimate {
        match &self.verdict {
            Ok(te) => te.clone(),
            Err(_) => TargetEstimate {
                valid: false,
                range_m: e.range_m,
                degradation: Degradation::PlaneOnly,
                ..TargetEstimate::new(e.t_s, Pose::identity())
            },
        }
    }
}

/// The gate: rules and the one piece of state they need (when the tag was last seen).
#[derive(Debug, Clone)]
pub struct TargetGate {
    cfg: GateConfig,
    last_seen_s: Option<f64>,
    refused: BTreeMap<&'static str, u64>,
}

impl TargetGate {
    /// A gate with these rules; the tag not yet seen.
    pub fn new(cfg: GateConfig) -> Self {
        TargetGate {
            cfg,
            last_seen_s: None,
            refused: BTreeMap::new(),
        }
    }

    /// Its rules.
    pub fn config(&self) -> &GateConfig {
        &self.cfg
    }

    /// Note a frame that will not be judged (e.g. held back while stopping), so the coasting
    /// limit still counts from the tag's last sighting.
    pub fn observe(&mut self, e: &FrameEstimate) {
        if e.detection.is_some() && e.t_s.is_finite() {
            self.last_seen_s = Some(self.last_seen_s.map_or(e.t_s, |s| s.max(e.t_s)));
        }
    }

    /// Judge a frame's target at `now_s` (the clock capture times are on).
    pub fn judge(&mut self, e: &FrameEstimate, now_s: f64) -> Judged {
        self.observe(e);
        let target = candidate(e, self.cfg.fly);
        let verdict = self.rules(e, target.as_ref(), now_s);
        if let Err(r) = &verdict {
            *self.refused.entry(r.key()).or_insert(0) += 1;
        }
        Judged { target, verdict }
    }

    fn rules(
        &self,
        e: &FrameEstimate,
        target: Option<&Target>,
        now_s: f64,
    ) -> Result<TargetEstimate, Refusal> {
        let t = target.ok_or(Refusal::NoTarget)?;
        let age_s = now_s - e.t_s;
        if age_s > self.cfg.max_age_s - self.cfg.send_margin_s() {
            return Err(Refusal::Stale { age_s });
        }
        let mut degradation = t.degradation;
        // A pose without a detection on its frame is a prediction, whatever the method says.
        if e.detection.is_none() || degradation == Degradation::Coasting {
            degradation = degradation.max(Degradation::Coasting);
            let since_seen_s = self.last_seen_s.map(|s| e.t_s - s);
            if !since_seen_s.is_some_and(|s| s <= self.cfg.coast_limit_s) {
                return Err(Refusal::CoastedTooLong { since_seen_s });
            }
        }
        if degradation == Degradation::PlaneOnly || degradation > self.cfg.max_degradation {
            return Err(Refusal::Degraded(degradation));
        }
        let finite = e.t_s.is_finite()
            && t.pose.translation.vector.iter().all(|c| c.is_finite())
            && t.pose.rotation.coords.iter().all(|c| c.is_finite());
        if !finite {
            return Err(Refusal::NonFinite);
        }
        if let Some(r) = self.cfg.residuals.and_then(|c| c.judge(e, &t.pose)) {
            return Err(r);
        }
        Ok(TargetEstimate {
            valid: true,
            range_m: e.range_m.filter(|r| r.is_finite()),
            degradation,
            pos_std_cam_m: t.std.map(|s| s.0),
            yaw_std_rad: t.std.map(|s| s.1),
            ..TargetEstimate::new(e.t_s, t.pose)
        })
    }

    /// Refusals so far, by [`Refusal::key`].
    pub fn refused(&self) -> &BTreeMap<&'static str, u64> {
        &self.refused
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crhf_estimator::apriltag::TagDetection;
    use crhf_estimator::frame::MethodEstimate;
    use nalgebra::{Point2, Translation3, UnitQuaternion};

    fn method(mode: EstimateMode, z: Option<f64>) -> MethodEstimate {
        MethodEstimate {
            pose: z.map(|z| Pose::translation(0.01, 0.02, z)),
            mode,
        }
    }

    fn detection() -> TagDetection {
        TagDetection {
            id: 0,
            hamming: 0,
            decision_margin: 80.0,
            corners: [
                Point2::new(300.0, 200.0),
                Point2::new(340.0, 200.0),
                Point2::new(340.0, 240.0),
                Point2::new(300.0, 240.0),
            ],
            center: Point2::new(320.0, 220.0),
            homography: nalgebra::Matrix3::identity(),
            footprint: None,
            pad: None,
        }
    }

    /// A frame at `t` where the tag is seen (every method valid, fused full) or not.
    fn frame(t: f64, seen: bool) -> FrameEstimate {
        FrameEstimate {
            t_s: t,
            detection: seen.then(detection),
            crhf: method(EstimateMode::Full, Some(2.0)),
            atda: method(EstimateMode::Full, Some(2.1)),
            fused: method(EstimateMode::Full, Some(2.2)),
            fused_covariance: None,
            tof_intrinsics: None,
            range_m: Some(2.0),
            sensors_used: 4,
        }
    }

    /// The tag hidden at `t`: fused plane-only, CRHF predicted, no ATDA.
    fn hidden(t: f64) -> FrameEstimate {
        FrameEstimate {
            crhf: method(EstimateMode::Predicted, Some(2.0)),
            atda: method(EstimateMode::NoTag, None),
            fused: method(EstimateMode::PlaneOnly, Some(2.2)),
            ..frame(t, false)
        }
    }

    fn cfg() -> GateConfig {
        GateConfig {
            fly: Fly::Daemon,
            max_age_s: 0.1,
            max_degradation: Degradation::Coasting,
            coast_limit_s: 0.25,
            residuals: None,
        }
    }

    fn sent(j: &Judged) -> Option<(f64, Degradation)> {
        j.verdict
            .as_ref()
            .ok()
            .map(|te| (te.tag_in_camera.translation.vector.z, te.degradation))
    }

    #[test]
    fn daemon_flies_fused_then_crhf_then_atda_and_never_plane_only() {
        let mut g = TargetGate::new(cfg());
        let j = g.judge(&frame(1.0, true), 1.0);
        assert_eq!(sent(&j), Some((2.2, Degradation::Nominal)));
        // Fused plane-only: the daemon falls back to CRHF's (predicted) pose.
        let j = g.judge(&hidden(1.05), 1.05);
        assert_eq!(sent(&j), Some((2.0, Degradation::Coasting)));
        // Flying fused alone, a plane-only frame is no target at all.
        let mut f = TargetGate::new(GateConfig {
            fly: Fly::Fused,
            ..cfg()
        });
        f.judge(&frame(1.0, true), 1.0);
        let j = f.judge(&hidden(1.05), 1.05);
        assert_eq!(j.verdict, Err(Refusal::NoTarget));
        // ATDA alone is camera-only; with no pose anywhere nothing is offered.
        let mut a = TargetGate::new(GateConfig {
            fly: Fly::Atda,
            ..cfg()
        });
        assert_eq!(
            sent(&a.judge(&frame(1.0, true), 1.0)),
            Some((2.1, Degradation::CameraOnly))
        );
        let none = FrameEstimate {
            crhf: method(EstimateMode::NoTag, None),
            ..hidden(1.1)
        };
        let j = g.judge(&none, 1.1);
        assert_eq!((j.target, j.verdict), (None, Err(Refusal::NoTarget)));
        assert_eq!(g.refused()["no_target"], 1);
    }

    #[test]
    fn predictions_only_within_the_coasting_limit() {
        let mut g = TargetGate::new(cfg());
        assert!(g.judge(&frame(1.0, true), 1.0).verdict.is_ok());
        for (t, ok) in [(1.1, true), (1.25, true), (1.2501, false), (1.5, false)] {
            let j = g.judge(&hidden(t), t);
            assert_eq!(j.verdict.is_ok(), ok, "t = {t}: {:?}", j.verdict);
            if !ok {
                assert!(matches!(
                    j.verdict,
                    Err(Refusal::CoastedTooLong { since_seen_s: Some(s) }) if (s - (t - 1.0)).abs() < 1e-9
                ));
            }
        }
        // Seen again: nominal at once, and the limit counts from the new sighting.
        assert!(g.judge(&frame(1.6, true), 1.6).verdict.is_ok());
        assert!(g.judge(&hidden(1.8), 1.8).verdict.is_ok());
        // Never seen: a prediction is refused outright.
        let mut fresh = TargetGate::new(cfg());
        assert_eq!(
            fresh.judge(&hidden(0.0), 0.0).verdict,
            Err(Refusal::CoastedTooLong { since_seen_s: None })
        );
        // A frame held back (observed, not judged) still counts as a sighting.
        let mut h = TargetGate::new(cfg());
        h.observe(&frame(2.0, true));
        assert!(h.judge(&hidden(2.1), 2.1).verdict.is_ok());
    }

    #[test]
    fn a_pose_without_a_detection_is_a_prediction_whatever_its_label() {
        let mut g = TargetGate::new(cfg());
        g.judge(&frame(1.0, true), 1.0);
        // A method claiming a full pose on a frame with no detection: labelled coasting.
        let j = g.judge(&frame(1.1, false), 1.1);
        assert_eq!(sent(&j), Some((2.2, Degradation::Coasting)));
        let j = g.judge(&frame(1.5, false), 1.5);
        assert!(matches!(j.verdict, Err(Refusal::CoastedTooLong { .. })));
    }

    #[test]
    fn max_degradation_is_applied() {
        let mut g = TargetGate::new(GateConfig {
            max_degradation: Degradation::CameraOnly,
            ..cfg()
        });
        g.judge(&frame(1.0, true), 1.0);
        let j = g.judge(&hidden(1.05), 1.05);
        assert_eq!(j.verdict, Err(Refusal::Degraded(Degradation::Coasting)));
        // The candidate is still reported (the output health names what was refused).
        assert_eq!(j.target.map(|t| t.degradation), Some(Degradation::Coasting));
        let camera_only = FrameEstimate {
            fused: method(EstimateMode::ImageOnly, Some(2.2)),
            ..frame(1.1, true)
        };
        assert_eq!(
            sent(&g.judge(&camera_only, 1.1)),
            Some((2.2, Degradation::CameraOnly))
        );
        let mut strict = TargetGate::new(GateConfig {
            max_degradation: Degradation::Nominal,
            ..cfg()
        });
        let reduced = FrameEstimate {
            fused: method(EstimateMode::Degraded, Some(2.2)),
            ..frame(1.0, true)
        };
        assert_eq!(
            strict.judge(&reduced, 1.0).verdict,
            Err(Refusal::Degraded(Degradation::ReducedRange))
        );
    }

    #[test]
    fn the_staleness_rule_keeps_a_send_margin() {
        let c = cfg();
        assert!((c.send_margin_s() - 0.02).abs() < 1e-12);
        let mut g = TargetGate::new(c);
        assert!(g.judge(&frame(1.0, true), 1.079).verdict.is_ok());
        let j = g.judge(&frame(1.1, true), 1.1 + 0.081);
        assert!(
            matches!(j.verdict, Err(Refusal::Stale { age_s }) if (age_s - 0.081).abs() < 1e-9),
            "{:?}",
            j.verdict
        );
        assert_eq!(g.refused()["stale"], 1);
        // The margin has a floor for very short max ages.
        let short = GateConfig {
            max_age_s: 0.005,
            ..cfg()
        };
        assert_eq!(short.send_margin_s(), 0.002);
    }

    #[test]
    fn non_finite_poses_are_refused_and_bad_ranges_dropped() {
        let mut g = TargetGate::new(cfg());
        let nan = FrameEstimate {
            fused: MethodEstimate {
                pose: Some(Pose::from_parts(
                    Translation3::new(f64::NAN, 0.0, 2.0),
                    UnitQuaternion::identity(),
                )),
                mode: EstimateMode::Full,
            },
            ..frame(1.0, true)
        };
        let j = g.judge(&nan, 1.0);
        assert_eq!(j.verdict, Err(Refusal::NonFinite));
        // What the bridge gets instead: invalid, so nothing is sent.
        let b = j.for_bridge(&nan);
        assert!(!b.valid && b.degradation == Degradation::PlaneOnly && b.capture_t_s == 1.0);
        let bad_range = FrameEstimate {
            range_m: Some(f64::INFINITY),
            ..frame(1.1, true)
        };
        let te = g.judge(&bad_range, 1.1).verdict.unwrap();
        assert_eq!(te.range_m, None);
        assert_eq!(te.capture_t_s, 1.1, "stamped with the frame's capture time");
    }

    #[test]
    fn fused_std_comes_from_the_covariance_and_fly_names_parse() {
        let mut e = frame(1.0, true);
        let mut c = nalgebra::Matrix6::<f64>::identity() * 1e-4;
        c[(2, 2)] = 4e-4;
        e.fused_covariance = Some(c);
        let (_, _, std) = target_with_std(&e).unwrap();
        let (s, yaw) = std.unwrap();
        assert!((s[0] - 0.01).abs() < 1e-12 && (yaw - 0.02).abs() < 1e-12);
        let te = TargetGate::new(cfg()).judge(&e, 1.0).verdict.unwrap();
        assert_eq!(te.pos_std_cam_m, Some(s));
        for f in [Fly::Daemon, Fly::Fused, Fly::Crhf, Fly::Atda] {
            assert_eq!(f.name().parse::<Fly>(), Ok(f));
        }
        assert!("plane"
            .parse::<Fly>()
            .unwrap_err()
            .contains("daemon, fused"));
    }

    /// A tilted deck 1.2 m below the camera and what each part of the bench sees of it: the
    /// detection (the true camera's projection of the tag's corners) and the four ToF ranges
    /// (ray–plane intersections along the paper's rig beams).
    struct Scene {
        truth: Pose,
        camera: CameraModel,
        size_m: f64,
        rig: Vec<crhf_estimator::crhf::RigSensor>,
    }

    impl Scene {
        fn new() -> Self {
            let truth = Pose::from_parts(
                Translation3::new(0.05, -0.03, 1.2),
                crhf_estimator::pose::from_euler_rpy(0.08, -0.05, 0.3),
            );
            let rig = [(1.0, -1.0), (1.0, 1.0), (-1.0, 1.0), (-1.0, -1.0)]
                .map(|(x, y)| crhf_estimator::crhf::RigSensor {
                    position: Vector3::new(0.097 * x, 0.097 * y, 0.0),
                    direction: Vector3::z(),
                })
                .to_vec();
            Scene {
                truth,
                camera: CameraModel::paper_default(),
                size_m: 0.2,
                rig,
            }
        }

        fn detection(&self) -> TagDetection {
            let h = self.size_m / 2.0;
            let corners = CORNER_TAG_UNITS.map(|[x, y]| {
                let p = self.truth * nalgebra::Point3::new(x * h, y * h, 0.0);
                self.camera.project(&p.coords).unwrap()
            });
            let c = self.camera.project(&self.truth.translation.vector).unwrap();
            TagDetection {
                id: 0,
                hamming: 0,
                decision_margin: 80.0,
                corners,
                center: c,
                homography: crhf_estimator::apriltag::homography_from_corners(&corners).unwrap(),
                footprint: None,
                pad: None,
            }
        }

        /// Distance along each beam to the deck plane.
        fn ranges(&self) -> Vec<Option<f64>> {
            let n = self.truth.rotation * Vector3::z();
            let p0 = self.truth.translation.vector;
            self.rig
                .iter()
                .map(|s| Some(n.dot(&(p0 - s.position)) / n.dot(&s.direction)))
                .collect()
        }

        /// The ToF plane's range on the optical axis.
        fn axis_range(&self) -> f64 {
            let n = self.truth.rotation * Vector3::z();
            n.dot(&self.truth.translation.vector) / n.z
        }

        /// Each sensor's distance → pixel table, through the true camera.
        fn tables(&self) -> Vec<Option<crhf_estimator::tof::TofTable>> {
            self.rig
                .iter()
                .enumerate()
                .map(|(i, s)| {
                    let d: Vec<f64> = (0..30).map(|k| 0.3 + 0.1 * k as f64).collect();
                    let px: Vec<_> = d
                        .iter()
                        .map(|&d| {
                            self.camera
                                .project(&(s.position + d * s.direction))
                                .unwrap()
                        })
                        .collect();
                    crhf_estimator::tof::TofTable::from_columns(
                        i as u8 + 1,
                        d.clone(),
                        px.iter().map(|p| p.x).collect(),
                        px.iter().map(|p| p.y).collect(),
                    )
                    .ok()
                })
                .collect()
        }

        fn check(&self, camera: CameraModel, size_m: f64) -> ResidualCheck {
            ResidualCheck {
                camera,
                tag_size_m: size_m,
                limits: ResidualLimits::default(),
            }
        }

        /// A frame estimate offering `pose` (every method) on the seen tag.
        fn offering(&self, pose: Pose) -> FrameEstimate {
            let m = MethodEstimate {
                pose: Some(pose),
                mode: EstimateMode::Full,
            };
            FrameEstimate {
                t_s: 1.0,
                detection: Some(self.detection()),
                crhf: m.clone(),
                atda: m.clone(),
                fused: m,
                fused_covariance: None,
                tof_intrinsics: None,
                range_m: Some(self.axis_range()),
                sensors_used: 4,
            }
        }
    }

    #[test]
    fn the_true_pose_passes_the_residual_rule_and_a_mirrored_one_does_not() {
        let s = Scene::new();
        let check = s.check(s.camera, s.size_m);
        let e = s.offering(s.truth);
        let r = check.residuals(&e, &s.truth);
        assert!(r.reprojection_px.unwrap().0 < 1e-9, "{r:?}");
        assert!(r.plane_m.unwrap().0.abs() < 1e-9, "{r:?}");
        assert!(r.view_angle_deg < 10.0, "{r:?}");
        assert_eq!(check.judge(&e, &s.truth), None);
        // Turned over (seen from behind): what a mirrored camera (fx < 0) makes of the tag.
        let flipped = s.truth * UnitQuaternion::from_euler_angles(std::f64::consts::PI, 0.0, 0.0);
        assert!(matches!(
            check.judge(&s.offering(flipped), &flipped),
            Some(Refusal::FacingAway { view_angle_deg }) if view_angle_deg > 170.0
        ));
    }

    #[test]
    fn a_pose_of_the_wrong_size_or_depth_is_refused_and_never_reaches_the_bridge() {
        let s = Scene::new();
        let e = s.offering(s.truth);
        // The tag is 0.2 m; a gate told 0.16 m reprojects corners 20 % short of the detection.
        let small = s.check(s.camera, 0.16);
        assert!(matches!(
            small.judge(&e, &s.truth),
            Some(Refusal::Reprojection { rms_px }) if rms_px > 5.0
        ));
        // A pose 25 % too far whose tag is 25 % too big reprojects exactly (what ATDA makes of
        // a wrong size_m) — but its plane is 0.3 m behind the ToF plane.
        let mut far = s.truth;
        far.translation.vector *= 1.25;
        let big = s.check(s.camera, 0.25);
        let r = big.residuals(&e, &far);
        assert!(r.reprojection_px.unwrap().0 < 1e-6, "{r:?}");
        assert!(matches!(
            big.judge(&e, &far),
            Some(Refusal::PlaneResidual { off_m }) if (off_m - 0.25 * s.axis_range()).abs() < 1e-6
        ));
        // Within the limits: 2 cm of depth error is noise, not a refusal.
        let mut near = s.truth;
        near.translation.vector *= 1.0 + 0.02 / 1.2;
        assert_eq!(s.check(s.camera, s.size_m).judge(&e, &near), None);
        // Through the gate: refused with its key, and the bridge gets an invalid estimate.
        let mut g = TargetGate::new(GateConfig {
            residuals: Some(big),
            ..cfg()
        });
        let far_frame = s.offering(far);
        let j = g.judge(&far_frame, 1.0);
        assert!(matches!(j.verdict, Err(Refusal::PlaneResidual { .. })));
        assert!(!j.for_bridge(&far_frame).valid);
        assert_eq!(g.refused()["plane_residual"], 1);
        assert!(j.verdict.unwrap_err().to_string().contains("size_m"));
    }

    #[test]
    fn residual_limits_are_checked_and_read_from_toml() {
        assert_eq!(ResidualLimits::default().check(), Ok(()));
        let l: ResidualLimits = toml::from_str("max_reprojection_px = 2.5").unwrap();
        assert_eq!(l.max_reprojection_px, 2.5);
        assert_eq!(l.max_plane_m, ResidualLimits::default().max_plane_m);
        let bad = ResidualLimits {
            max_plane_m: f64::NAN,
            ..Default::default()
        };
        assert_eq!(bad.check().unwrap_err().0, "max_plane_m");
        let bad = ResidualLimits {
            max_view_angle_deg: 90.0,
            ..Default::default()
        };
        assert_eq!(bad.check().unwrap_err().0, "max_view_angle_deg");
        assert!(toml::from_str::<ResidualLimits>("max_reproj = 1.0").is_err());
    }

    /// Issue 14's measurement: `fx = -458.5` in calib.toml flew 100 % "valid" poses with x of
    /// the wrong sign and 172° of roll. Load-time validation now refuses the file; here it is
    /// bypassed, the estimator given the mirrored camera directly, and every method's pose of a
    /// real view must still be refused by the gate — while the true camera's poses all pass.
    #[test]
    fn a_mirrored_camera_bypassing_validation_never_yields_a_sent_target() {
        use crhf_estimator::frame::{Calibration, FrameEstimator, TagSpec};
        let s = Scene::new();
        let tag = TagSpec {
            family: "tag36h11".into(),
            id: 0,
            size_m: s.size_m,
            extra: Vec::new(),
        };
        let run = |camera: CameraModel| {
            let calib = Calibration {
                camera,
                rig: s.rig.clone(),
                tables: s.tables(),
            };
            let mut out = Vec::new();
            for fly in [Fly::Daemon, Fly::Fused, Fly::Crhf, Fly::Atda] {
                let mut est =
                    FrameEstimator::new(calib.clone(), tag.clone(), EstimatorOptions::default())
                        .unwrap();
                let mut g = TargetGate::new(
                    GateConfig {
                        fly,
                        max_degradation: Degradation::CameraOnly,
                        ..cfg()
                    }
                    .with_residuals(
                        camera,
                        s.size_m,
                        ResidualLimits::default(),
                    ),
                );
                let mut sent = 0;
                for k in 0..10 {
                    let t = 1.0 + 0.05 * k as f64;
                    let e = est.process_detection(t, Some(s.detection()), &s.ranges());
                    if let Ok(te) = g.judge(&e, t).verdict {
                        sent += 1;
                        assert!(te.valid);
                    }
                }
                out.push((fly, sent, g.refused().clone()));
            }
            out
        };
        for (fly, sent, refused) in run(s.camera) {
            assert_eq!(sent, 10, "true camera, {fly}: {refused:?}");
        }
        let mirrored = CameraModel {
            fx: -458.5,
            ..s.camera
        };
        for (fly, sent, refused) in run(mirrored) {
            assert_eq!(
                sent, 0,
                "fx = -458.5, {fly}: sent {sent}, refused {refused:?}"
            );
        }
    }
}
