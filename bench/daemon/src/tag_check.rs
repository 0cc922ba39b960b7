//! Is the configured tag the one on the deck? Two checks the daemon runs on what it sees, each
//! turning a silent "no tag" or a wrong scale into one clear warning (issue 14):
//!
//! - [`WrongTag`]: tags of the family are detected, but none with the configured id, for half a
//!   second → "seeing tag36h11 id 3, configured id 0".
//! - [`TagSize`]: the ToF plane gives the deck's depth independently of the tag; the detected
//!   corners back-projected onto that plane give the tag's printed size. When that disagrees with
//!   `[tag] size_m` → "tag looks 0.199 m, not 0.16 m".
//!
//! Both rate-limit themselves. No paper equations (the back-projection is eq. 46–53's ray–plane
//! intersection, with the plane through the ToF range on the optical axis).

use crhf_estimator::apriltag::TagDetection;
use crhf_estimator::frame::FrameEstimate;
use crhf_estimator::CameraModel;
use nalgebra::{Point2, Vector3};

/// How long other tags must be seen without the configured one before the warning (s).
pub const WRONG_TAG_AFTER_S: f64 = 0.5;
/// Seconds between repeats of a warning that still holds.
pub const REPEAT_S: f64 = 30.0;
/// Relative disagreement of the apparent size beyond which [`TagSize`] warns.
pub const SIZE_TOLERANCE: f64 = 0.05;
/// Size samples [`TagSize`] takes the median of.
const SIZE_SAMPLES: usize = 15;

/// Watches for tags in view that are not the configured one.
#[derive(Debug, Clone)]
pub struct WrongTag {
    family: String,
    /// The pad's ids, the main tag's first.
    ids: Vec<u32>,
    /// Since when only other ids have been seen.
    since_s: Option<f64>,
    /// When the warning was last given, and for which ids.
    warned: Option<(f64, Vec<u32>)>,
}

impl WrongTag {
    /// Watch for `family` tags other than the pad's `ids` (the main tag's first).
    pub fn new(family: &str, ids: Vec<u32>) -> Self {
        WrongTag {
            family: family.to_string(),
            ids,
            since_s: None,
            warned: None,
        }
    }

    /// One frame's detections (every id) at capture time `t_s`: the warning to give, if any.
    pub fn observe(&mut self, t_s: f64, all: &[TagDetection]) -> Option<String> {
        let ours = all.iter().any(|d| self.ids.contains(&d.id));
        if all.is_empty() || ours {
            self.since_s = None;
            if ours {
                self.warned = None;
            }
            return None;
        }
        let since = *self.since_s.get_or_insert(t_s);
        if t_s - since < WRONG_TAG_AFTER_S {
            return None;
        }
        let mut ids: Vec<u32> = all.iter().map(|d| d.id).collect();
        ids.sort_unstable();
        ids.dedup();
        let due = match &self.warned {
            None => true,
            Some((at, seen)) => *seen != ids || t_s - at >= REPEAT_S,
        };
        if !due {
            return None;
        }
        self.warned = Some((t_s, ids.clone()));
        let list: Vec<String> = ids.iter().map(u32::to_string).collect();
        Some(format!(
            "seeing {} id {}, configured id {} ([tag] id): is the right tag on the deck?",
            self.family,
            list.join(", "),
            self.ids.first().copied().unwrap_or_default()
        ))
    }
}

/// Compares the tag's apparent size on the ToF plane with the configured one.
#[derive(Debug, Clone)]
pub struct TagSize {
    camera: CameraModel,
    size_m: f64,
    samples: Vec<f64>,
    warned_s: Option<f64>,
}

impl TagSize {
    /// Check detections through `camera` against a tag of edge `size_m`.
    pub fn new(camera: CameraModel, size_m: f64) -> Self {
        TagSize {
            camera,
            size_m,
            samples: Vec::with_capacity(SIZE_SAMPLES),
            warned_s: None,
        }
    }

    /// The tag's edge (m) that the detection's corners span on the plane with unit normal `n`
    /// crossing the optical axis at `range_m` (the corners' rays meet it, eq. 46–53).
    pub fn apparent_size(
        &self,
        corners: &[Point2<f64>; 4],
        range_m: f64,
        n: Vector3<f64>,
    ) -> Option<f64> {
        let on_axis = Vector3::new(0.0, 0.0, range_m);
        let mut p = [Vector3::zeros(); 4];
        for (k, c) in corners.iter().enumerate() {
            let r = self.camera.pixel_ray(*c);
            let den = n.dot(&r);
            if den.abs() < 1e-9 {
                return None;
            }
            p[k] = r * (n.dot(&on_axis) / den);
        }
        let edge = (0..4).map(|k| (p[(k + 1) % 4] - p[k]).norm()).sum::<f64>() / 4.0;
        (edge.is_finite() && edge > 0.0).then_some(edge)
    }

    /// One estimated frame: the warning to give, if any. Uses frames with a detection and a
    /// ToF range; the plane's tilt is the CRHF pose's (the ToF plane's, eq. 36–39) when there
    /// is one, else level. A main tag placed from its pad's other tags (crhf_estimator::pad)
    /// is not measured: its corners are where the layout says, not where the print is.
    pub fn observe(&mut self, e: &FrameEstimate) -> Option<String> {
        let d = e.detection.as_ref().filter(|d| d.pad.is_none())?;
        let range = e.range_m.filter(|r| r.is_finite() && *r > 0.0)?;
        let n = e
            .crhf
            .pose
            .map(|p| p.rotation * Vector3::z())
            .filter(|n| n.z > 0.5)
            .unwrap_or_else(Vector3::z);
        let s = self.apparent_size(&d.corners, range, n)?;
        self.samples.push(s);
        if self.samples.len() < SIZE_SAMPLES {
            return None;
        }
        let mut v = std::mem::take(&mut self.samples);
        v.sort_by(f64::total_cmp);
        let looks = v[v.len() / 2];
        if (looks / self.size_m - 1.0).abs() <= SIZE_TOLERANCE {
            self.warned_s = None;
            return None;
        }
        if self.warned_s.is_some_and(|w| e.t_s - w < REPEAT_S) {
            return None;
        }
        self.warned_s = Some(e.t_s);
        Some(format!(
            "tag looks {looks:.3} m, not {} m ([tag] size_m): the ToF depth and the tag's size in \
             the image disagree (a wrong size_m, or a camera calibration that is off)",
            self.size_m
        ))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crhf_estimator::apriltag::CORNER_TAG_UNITS;
    use crhf_estimator::frame::{EstimateMode, MethodEstimate};
    use crhf_estimator::Pose;
    use nalgebra::{Point3, Translation3};

    fn det(id: u32) -> TagDetection {
        TagDetection {
            id,
            hamming: 0,
            decision_margin: 50.0,
            corners: [Point2::new(0.0, 0.0); 4],
            center: Point2::new(0.0, 0.0),
            homography: nalgebra::Matrix3::identity(),
            footprint: None,
            pad: None,
        }
    }

    #[test]
    fn another_tag_in_view_is_named_within_a_second_and_not_repeated() {
        let mut w = WrongTag::new("tag36h11", vec![0]);
        let mut first = None;
        for k in 0..40 {
            let t = 10.0 + 0.05 * k as f64;
            if let Some(m) = w.observe(t, &[det(3)]) {
                assert!(first.is_none(), "warned twice: {m}");
                first = Some((t, m));
            }
        }
        let (t, m) = first.expect("a warning");
        assert!(
            t - 10.0 < 1.0 && t - 10.0 >= WRONG_TAG_AFTER_S,
            "after {} s",
            t - 10.0
        );
        assert!(
            m.starts_with("seeing tag36h11 id 3, configured id 0"),
            "{m}"
        );
        // A new set of ids is news at once; the same one again only after REPEAT_S.
        let m = w.observe(12.1, &[det(5), det(3)]).unwrap();
        assert!(m.contains("id 3, 5, configured id 0"), "{m}");
        assert!(w.observe(12.2, &[det(5), det(3)]).is_none());
        assert!(w.observe(12.1 + REPEAT_S, &[det(5), det(3)]).is_some());
    }

    #[test]
    fn the_configured_tag_or_an_empty_view_is_no_warning() {
        let mut w = WrongTag::new("tag36h11", vec![0]);
        for k in 0..40 {
            let t = 0.05 * k as f64;
            // The configured tag beside another: fine. Nothing seen at all: not this check's business.
            assert!(w.observe(t, &[det(3), det(0)]).is_none());
            assert!(w.observe(t + 0.01, &[]).is_none());
        }
        // A wrong tag seen on and off for under half a second at a time never warns.
        for k in 0..40 {
            let t = 10.0 + 0.05 * k as f64;
            let view = if k % 8 == 0 {
                vec![det(0)]
            } else {
                vec![det(3)]
            };
            assert!(w.observe(t, &view).is_none(), "t = {t}");
        }
    }

    /// A frame of a `true_size` tag at pose `pose` seen through `cam`, the ToF range on the
    /// optical axis exact, and CRHF's pose (its plane's tilt) as given.
    fn frame(cam: &CameraModel, pose: Pose, true_size: f64, t: f64) -> FrameEstimate {
        let h = true_size / 2.0;
        let corners = CORNER_TAG_UNITS.map(|[x, y]| {
            cam.project(&(pose * Point3::new(x * h, y * h, 0.0)).coords)
                .unwrap()
        });
        let n = pose.rotation * Vector3::z();
        let range = n.dot(&pose.translation.vector) / n.z;
        FrameEstimate {
            t_s: t,
            detection: Some(TagDetection { corners, ..det(0) }),
            crhf: MethodEstimate {
                pose: Some(pose),
                mode: EstimateMode::Full,
            },
            atda: MethodEstimate {
                pose: None,
                mode: EstimateMode::NoTag,
            },
            fused: MethodEstimate {
                pose: None,
                mode: EstimateMode::NoTag,
            },
            fused_covariance: None,
            tof_intrinsics: None,
            range_m: Some(range),
            sensors_used: 4,
        }
    }

    #[test]
    fn a_wrong_size_m_is_named_with_the_size_that_fits() {
        let cam = CameraModel {
            dist: [-0.2, 0.05, 0.0, 0.0, 0.0],
            ..CameraModel::paper_default()
        };
        let pose = Pose::from_parts(
            Translation3::new(0.06, -0.04, 1.3),
            crhf_estimator::pose::from_euler_rpy(0.1, -0.07, 0.5),
        );
        // The deck carries a 0.199 m tag; bench.toml says 0.16 m.
        let mut c = TagSize::new(cam, 0.16);
        let d = frame(&cam, pose, 0.199, 0.0);
        let s = c
            .apparent_size(&d.detection.as_ref().unwrap().corners, 1.3, Vector3::z())
            .unwrap();
        assert!((s - 0.199).abs() < 0.01, "level-plane guess {s}");
        let mut warned = Vec::new();
        for k in 0..60 {
            if let Some(m) = c.observe(&frame(&cam, pose, 0.199, 0.05 * k as f64)) {
                warned.push(m);
            }
        }
        assert_eq!(warned.len(), 1, "{warned:?}");
        assert!(
            warned[0].starts_with("tag looks 0.199 m, not 0.16 m"),
            "{}",
            warned[0]
        );
        // The right size, tilted or not: silent.
        let mut ok = TagSize::new(cam, 0.199);
        for k in 0..60 {
            assert_eq!(ok.observe(&frame(&cam, pose, 0.199, 0.05 * k as f64)), None);
        }
        // No range, no detection: nothing to judge.
        let mut none = TagSize::new(cam, 0.16);
        for k in 0..60 {
            let mut e = frame(&cam, pose, 0.199, 0.05 * k as f64);
            e.range_m = None;
            assert_eq!(none.observe(&e), None);
        }
    }
}
