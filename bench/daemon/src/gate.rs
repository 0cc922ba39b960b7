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

use crate::target_stream::MavlinkConfig;
use crhf_bridge::{Degradation, TargetEstimate};
use crhf_estimator::frame::{EstimateMode, EstimatorOptions, FrameEstimate};
use crhf_estimator::Pose;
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
}

impl GateConfig {
    /// The daemon's gate for a `[mavlink]` table and the estimator's options.
    pub fn new(mavlink: &MavlinkConfig, opts: &EstimatorOptions) -> Self {
        GateConfig {
            fly: Fly::Daemon,
            max_age_s: mavlink.max_age_s,
            max_degradation: mavlink.max_degradation,
            coast_limit_s: opts.tracker.max_occlusion_s,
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
}
