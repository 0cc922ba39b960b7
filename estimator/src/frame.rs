//! One frame through the whole estimator: detect the tag, track its corners, solve CRHF, ATDA
//! and the fused estimate (crate::fusion) side by side. The live daemon and offline replay both call this, so they agree bit for bit.

use crate::apriltag::{atda_pose, Detector, DetectorOptions, TagDetection, TagError};
use crate::camera::CameraModel;
use crate::crhf::{CrhfOptions, RigSensor, TofIntrinsics};
use crate::fusion::{FusedMode, Fusion, FusionOptions, Geometry};
use crate::image::Image;
use crate::kalman::{CornerSource, CornerTracker, CornerTrackerOptions};
use crate::pose::Pose;
use crate::tof::TofTable;
use serde::{Deserialize, Serialize};

/// The tag being tracked: the one tag model (run.toml's `[tag]` is this type, and the renderer's
/// `TagConfig` holds one).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct TagSpec {
    /// AprilTag family.
    pub family: String,
    /// Tag id.
    pub id: u32,
    /// Edge of the black border square (m).
    pub size_m: f64,
    /// Other tags on the pad (`[[tag.extra]]`; crate::pad): found in its place when the main
    /// tag is not. Empty for a pad with one tag.
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub extra: Vec<crate::pad::PadTag>,
}

/// Everything calibrated about the rig.
#[derive(Debug, Clone, PartialEq)]
pub struct Calibration {
    /// Camera intrinsics and distortion.
    pub camera: CameraModel,
    /// ToF sensors in the camera frame.
    pub rig: Vec<RigSensor>,
    /// Distance → pixel tables, one per sensor where calibrated.
    pub tables: Vec<Option<TofTable>>,
}

/// Estimator options (the `[estimator]` table of configs).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct EstimatorOptions {
    /// AprilTag detector.
    pub detector: DetectorOptions,
    /// CRHF solver.
    pub crhf: CrhfOptions,
    /// Corner tracker (Kalman).
    pub tracker: CornerTrackerOptions,
    /// Range readings further than this from a frame's time are not used for it (s).
    pub range_window_s: f64,
    /// The fused method.
    pub fused: FusionOptions,
    /// `lookahead` (accuracy first, the default) or `causal` (latency first): which range
    /// readings a frame may use (docs/daemon.md, "Latency").
    pub alignment: crate::align::Alignment,
    /// The ToF beams' full angle (degrees, the sensor's datasheet: TFmini 2.3, TF-Luna 2,
    /// TFmini-S 3.6): each range is corrected for what its footprint lights
    /// (crate::footprint) where the detect stage sampled the frame under the beams. 0 (the
    /// default) takes every range on its beam's axis.
    pub tof_footprint_deg: f64,
}

impl Default for EstimatorOptions {
    fn default() -> Self {
        Self {
            detector: DetectorOptions::default(),
            crhf: CrhfOptions::default(),
            tracker: CornerTrackerOptions::default(),
            range_window_s: 0.05,
            fused: FusionOptions::default(),
            alignment: crate::align::Alignment::default(),
            tof_footprint_deg: 0.0,
        }
    }
}

impl EstimatorOptions {
    /// Check values serde cannot: `Err((key, why))` with the key's path in this table
    /// (`crhf.range_sigma_m`, `fused.plane_only_max_xy_m`, …).
    pub fn check(&self) -> Result<(), (String, String)> {
        self.crhf
            .check()
            .map_err(|(k, m)| (format!("crhf.{k}"), m))?;
        self.fused
            .check()
            .map_err(|(k, m)| (format!("fused.{k}"), m))?;
        if !(self.tof_footprint_deg.is_finite() && (0.0..=10.0).contains(&self.tof_footprint_deg)) {
            return Err((
                "tof_footprint_deg".into(),
                format!(
                    "{} must be a full angle in 0..=10 degrees",
                    self.tof_footprint_deg
                ),
            ));
        }
        if !(self.range_window_s > 0.0 && self.range_window_s.is_finite()) {
            return Err((
                "range_window_s".into(),
                format!("{} must be positive", self.range_window_s),
            ));
        }
        Ok(())
    }
}

/// How a method's estimate was made (or why there is none).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum EstimateMode {
    /// Tag seen, every sensor used.
    Full,
    /// Tag seen, plane from fewer sensors than the rig has (one lost or rejected).
    Degraded,
    /// Tag corners predicted across an occlusion.
    Predicted,
    /// No usable plane (fewer than three ranges).
    NoPlane,
    /// No tag (and nothing to predict from).
    NoTag,
    /// The solver failed on this frame's data.
    Failed,
    /// Tag seen, no ToF: the image alone (fused).
    ImageOnly,
    /// Tag lost: z, roll, pitch from the ToF plane, x, y, yaw predicted (fused; flagged).
    PlaneOnly,
    /// The ToF plane and the tag disagree on the deck's normal beyond their noise (CRHF;
    /// invalid): a bad range the plane fit cannot see, e.g. one of only three sensors.
    PlaneMismatch,
}

impl EstimateMode {
    /// Name as written in poses.csv.
    pub fn as_str(&self) -> &'static str {
        match self {
            EstimateMode::Full => "full",
            EstimateMode::Degraded => "degraded",
            EstimateMode::Predicted => "predicted",
            EstimateMode::NoPlane => "no_plane",
            EstimateMode::NoTag => "no_tag",
            EstimateMode::Failed => "failed",
            EstimateMode::ImageOnly => "image_only",
            EstimateMode::PlaneOnly => "plane_only",
            EstimateMode::PlaneMismatch => "plane_mismatch",
        }
    }
}

/// One method's output for a frame.
#[derive(Debug, Clone, PartialEq)]
pub struct MethodEstimate {
    /// The pose, when valid.
    pub pose: Option<Pose>,
    /// How it was made.
    pub mode: EstimateMode,
}

impl MethodEstimate {
    /// Whether the estimate may be used.
    pub fn valid(&self) -> bool {
        self.pose.is_some()
    }
}

/// Everything the estimator said about one frame.
#[derive(Debug, Clone, PartialEq)]
pub struct FrameEstimate {
    /// Capture time (s).
    pub t_s: f64,
    /// The tracked tag's detection, if seen.
    pub detection: Option<TagDetection>,
    /// CRHF.
    pub crhf: MethodEstimate,
    /// ATDA (the library's pose).
    pub atda: MethodEstimate,
    /// Fused (joint corner + ToF solve, filtered).
    pub fused: MethodEstimate,
    /// Covariance of the fused pose `[δθ, δt]` (rad², m²), when valid.
    pub fused_covariance: Option<nalgebra::Matrix6<f64>>,
    /// Intrinsics from the touch points (eq. 40–45), for the report.
    pub tof_intrinsics: Option<TofIntrinsics>,
    /// The fused range: distance from the camera to the deck plane along the optical axis (m).
    pub range_m: Option<f64>,
    /// Sensors the plane used.
    pub sensors_used: usize,
}

/// The per-frame estimator. Holds the detector, so create it on the thread that uses it.
pub struct FrameEstimator {
    detector: Detector,
    tracker: CornerTracker,
    fusion: Fusion,
    plane_noise: crate::plane::PlaneNoiseLearner,
    /// Calibration.
    pub calib: Calibration,
    /// The tag.
    pub tag: TagSpec,
    /// Options.
    pub opts: EstimatorOptions,
}

impl FrameEstimator {
    /// Build from a calibration, the tag and options.
    pub fn new(calib: Calibration, tag: TagSpec, opts: EstimatorOptions) -> Result<Self, TagError> {
        let detector = Detector::new(&tag.family, &opts.detector)?;
        Ok(Self {
            detector,
            tracker: CornerTracker::new(opts.tracker),
            fusion: Fusion::new(calib.rig.len(), opts.fused),
            plane_noise: crate::plane::PlaneNoiseLearner::default(),
            calib,
            tag,
            opts,
        })
    }

    /// Buffer one raw ToF reading (sensor `idx` 0-based, stamped at arrival; `None` = no
    /// reading) for the fused method's range filter. Without any, fused uses the aligned ranges.
    pub fn push_range(&mut self, idx: usize, t_s: f64, d_m: Option<f64>) {
        self.fusion.push_range(idx, t_s, d_m);
    }

    /// Detect the tracked tag: best decision margin among detections with its id, else placed
    /// from the pad's other tags (crate::pad::main_detection).
    pub fn detect(&mut self, img: &Image) -> Option<TagDetection> {
        let found = self.detector.detect(img);
        crate::pad::main_detection(found, &self.tag, &self.calib.camera)
    }

    /// Process a frame captured at `t_s` with the ranges aligned to it (one per rig sensor).
    pub fn process(&mut self, t_s: f64, img: &Image, ranges: &[Option<f64>]) -> FrameEstimate {
        let det = self.detect(img);
        self.process_detection(t_s, det, ranges)
    }

    /// The finder's footprint probe for this estimator's rig and options (`None` when
    /// `tof_footprint_deg` is 0): the detect stage samples what [`Self::process_detection`]
    /// corrects the ranges with.
    pub fn footprint_probe(&self) -> Option<crate::roi::FootprintProbe> {
        footprint_probe(&self.calib, &self.tag, &self.opts)
    }

    /// Each sensor's footprint bias (m, to take off its reading; 0 where unknown): computed on
    /// the plane of the corrected touch points, twice (crate::footprint::bias_m).
    fn footprint_bias(&self, det: Option<&TagDetection>, ranges: &[Option<f64>]) -> Vec<f64> {
        let rig = &self.calib.rig;
        let mut bias = vec![0.0; rig.len()];
        let alpha = self.opts.tof_footprint_deg.to_radians();
        let Some(samples) = det
            .and_then(|d| d.footprint.as_ref())
            .filter(|_| alpha > 0.0)
        else {
            return bias;
        };
        let rays = crate::footprint::rig_cones(rig, self.opts.tof_footprint_deg);
        for _ in 0..2 {
            let pts: Vec<nalgebra::Vector3<f64>> =
                crate::crhf::touch_points(rig, &less(ranges, &bias))
                    .into_iter()
                    .map(|(_, p)| p)
                    .collect();
            let Some(plane) = crate::plane::fit_plane(&pts) else {
                return vec![0.0; rig.len()];
            };
            for (i, (s, r)) in rig.iter().zip(&rays).enumerate() {
                if let Some(Some(rho)) = samples.get(i) {
                    // A footprint bias is millimetres; anything larger is not this model's.
                    bias[i] = crate::footprint::bias_m(&plane, s, r, rho)
                        .filter(|b| b.abs() < 0.02)
                        .unwrap_or(0.0);
                }
            }
        }
        bias
    }

    /// Process a frame whose detection is already known (benchmarks, tests).
    pub fn process_detection(
        &mut self,
        t_s: f64,
        det: Option<TagDetection>,
        raw_ranges: &[Option<f64>],
    ) -> FrameEstimate {
        let cam = self.calib.camera;
        let bias = self.footprint_bias(det.as_ref(), raw_ranges);
        let corrected = less(raw_ranges, &bias);
        let ranges = &corrected[..];
        let tracked = self.tracker.step(t_s, det.as_ref().map(|d| &d.corners));
        // A main tag placed from its pad's other tags: CRHF fits the pad to those tags' own
        // corners (crate::crhf::solve_frame_on_pad); the sensor blame looks at the largest.
        let pad = det.as_ref().and_then(|d| d.pad.clone());
        let blame_tag = match pad.as_deref().and_then(|p| crate::pad::largest(p)) {
            Some((t, c)) => Some((*c, t.size_m)),
            None => tracked.as_ref().map(|(c, _)| (*c, self.tag.size_m)),
        };
        // The tag cross-check's corner σ: as configured, else what the fused solve has learned
        // from its reprojection residuals (floored at 0.1 px).
        let mut crhf_opts = self.opts.crhf;
        if crhf_opts.tag_corner_sigma_px.is_none() {
            crhf_opts.tag_corner_sigma_px = Some(self.fusion.corner_sigma_px().max(0.1));
        }
        // The plane test's range σ: as configured, raised to what the four-point plane residuals
        // of recent frames show (robustly: their median).
        // A sensor the tag blames (a footprint across the deck's edge) is left out of the plane,
        // and its frame out of the learning: a sensor off the deck for most of a minute must not
        // teach the test that such residuals are noise (which would let it through).
        let blamed = blame_tag
            .filter(|_| crhf_opts.tag_blame)
            .and_then(|(c, size)| {
                crate::crhf::tag_blamed_sensor(&cam, &self.calib.rig, ranges, &c, size, &crhf_opts)
            });
        let mut kept: Vec<Option<f64>> = ranges.to_vec();
        if let Some(k) = blamed {
            kept[k] = None;
        }
        let tp = crate::crhf::touch_points(&self.calib.rig, ranges);
        if tp.len() == 4 && blamed.is_none() {
            let pts: Vec<nalgebra::Vector3<f64>> = tp.iter().map(|(_, p)| *p).collect();
            if let Some(n) = crate::plane::residual_norm(&pts) {
                self.plane_noise.push(n);
            }
        }
        if crhf_opts.learn_range_sigma {
            if let Some(s) = self.plane_noise.sigma_m() {
                crhf_opts.range_sigma_m = crhf_opts.range_sigma_m.max(s);
            }
        }
        let sol = crate::crhf::solve_frame_on_pad(
            &cam,
            &self.calib.rig,
            &self.calib.tables,
            &kept,
            tracked.as_ref().map(|(c, _)| c),
            self.tag.size_m,
            pad.as_deref().map(|p| &p[..]),
            &crhf_opts,
        );
        let n_used = sol.sensors_used.len();
        let crhf_mode = match (&sol.plane, &tracked, &sol.pose) {
            (None, _, _) => EstimateMode::NoPlane,
            _ if sol.plane_mismatch() => EstimateMode::PlaneMismatch,
            (Some(_), None, _) => EstimateMode::NoTag,
            (Some(_), Some(_), None) => EstimateMode::Failed,
            (Some(_), Some((_, CornerSource::Predicted)), Some(_)) => EstimateMode::Predicted,
            (Some(_), Some(_), Some(_)) if n_used < self.calib.rig.len() => EstimateMode::Degraded,
            _ => EstimateMode::Full,
        };
        let atda = match &det {
            Some(d) => match atda_pose(d, &cam, self.tag.size_m) {
                Some(p) => MethodEstimate {
                    pose: Some(p.pose),
                    mode: EstimateMode::Full,
                },
                None => MethodEstimate {
                    pose: None,
                    mode: EstimateMode::Failed,
                },
            },
            None => MethodEstimate {
                pose: None,
                mode: EstimateMode::NoTag,
            },
        };
        // The fused method sees a placed main tag where CRHF's pad fit puts it (consistent with
        // the ToF plane), not where the small tags' homography extrapolates it.
        let placed = match (&det, &sol.pose) {
            (Some(d), Some(p)) if d.pad.is_some() => {
                crate::pad::project_main(d, p, &cam, &self.tag)
            }
            _ => None,
        };
        let f = self.fusion.step(
            t_s,
            &Geometry {
                camera: &cam,
                rig: &self.calib.rig,
                tag_size_m: self.tag.size_m,
            },
            placed.as_ref().or(det.as_ref()),
            sol.pose.as_ref(),
            raw_ranges,
            &bias,
        );
        let fused_mode = match f.mode {
            FusedMode::Full => EstimateMode::Full,
            FusedMode::Degraded => EstimateMode::Degraded,
            FusedMode::ImageOnly => EstimateMode::ImageOnly,
            FusedMode::PlaneOnly => EstimateMode::PlaneOnly,
            FusedMode::NoTag => EstimateMode::NoTag,
            FusedMode::Failed => EstimateMode::Failed,
        };
        let range_m = sol
            .plane
            .as_ref()
            .and_then(|p| p.plane.intersect_ray(&nalgebra::Vector3::z()))
            .map(|p| p.z);
        FrameEstimate {
            t_s,
            detection: det,
            crhf: MethodEstimate {
                pose: sol.pose,
                mode: crhf_mode,
            },
            atda,
            fused: MethodEstimate {
                pose: f.pose,
                mode: fused_mode,
            },
            fused_covariance: f.covariance,
            tof_intrinsics: sol.tof_intrinsics,
            range_m,
            sensors_used: n_used,
        }
    }
}

/// Each range less its sensor's bias (`bias[i]`; sensors past its end unchanged).
fn less(ranges: &[Option<f64>], bias: &[f64]) -> Vec<Option<f64>> {
    ranges
        .iter()
        .enumerate()
        .map(|(i, r)| r.map(|r| r - bias.get(i).copied().unwrap_or(0.0)))
        .collect()
}

/// The finder's footprint probe for `calib`, `tag` and `opts` (`None` when
/// `opts.tof_footprint_deg` is 0).
pub fn footprint_probe(
    calib: &Calibration,
    tag: &TagSpec,
    opts: &EstimatorOptions,
) -> Option<crate::roi::FootprintProbe> {
    (opts.tof_footprint_deg > 0.0).then(|| crate::roi::FootprintProbe {
        camera: calib.camera,
        rig: calib.rig.clone(),
        full_angle_rad: opts.tof_footprint_deg.to_radians(),
        rays: crate::footprint::rig_cones(&calib.rig, opts.tof_footprint_deg),
        tag: tag.clone(),
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_footprint_angle_is_checked_and_named() {
        let with = |deg: f64| EstimatorOptions {
            tof_footprint_deg: deg,
            ..EstimatorOptions::default()
        };
        assert_eq!(with(0.0).check(), Ok(()));
        assert_eq!(with(2.3).check(), Ok(()));
        for bad in [-1.0, 12.0, f64::NAN] {
            let e = with(bad).check().unwrap_err();
            assert_eq!(e.0, "tof_footprint_deg", "{bad}: {e:?}");
        }
        // No angle, no probe: the detect stage samples nothing.
        let calib = Calibration {
            camera: CameraModel::paper_default(),
            rig: vec![RigSensor::at_xy(0.1, 0.1)],
            tables: vec![None],
        };
        let tag = TagSpec {
            family: "tag36h11".into(),
            id: 0,
            size_m: 0.2,
            extra: Vec::new(),
        };
        assert_eq!(footprint_probe(&calib, &tag, &with(0.0)), None);
        let p = footprint_probe(&calib, &tag, &with(2.3)).unwrap();
        assert!((p.full_angle_rad - 2.3f64.to_radians()).abs() < 1e-15);
        assert_eq!(p.rig, calib.rig);
    }
}
