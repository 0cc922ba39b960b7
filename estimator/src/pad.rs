//! A landing pad carrying several tags: the main tag (run.toml's `[tag]`, whose pose every method
//! reports) and others of the same family printed in its plane, each at a known place and size
//! (`[[tag.extra]]`, docs/run-directory.md). When the main tag is not detected — out of the frame
//! on the final approach, under the drone's shadow or a leg — any other pad tag in view gives its
//! corners: every detected pad tag's corners fix the pad plane's homography, through which the
//! main tag's corners are placed where they would be seen. Downstream (tracker, CRHF, ATDA, fused)
//! nothing changes. No paper equations (a plane's homography by the normalised DLT, crate::ippe).

use crate::apriltag::{homography_from_corners, TagDetection, CORNER_TAG_UNITS};
use crate::camera::CameraModel;
use crate::frame::TagSpec;
use nalgebra::{Point2, Vector2, Vector3};
use serde::{Deserialize, Serialize};

/// One of a pad's tags as detected: its place on the pad and its corners (pixels, detector
/// order).
pub type PadSource = (PadTag, [Point2<f64>; 4]);

/// Another tag on the pad: the main tag's family, printed in its plane with the same
/// orientation, its centre at (`x_m`, `y_m`) of the main tag's frame (docs/conventions.md).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct PadTag {
    /// Tag id (distinct from the main tag's and every other pad tag's).
    pub id: u32,
    /// Edge of its black border square (m).
    pub size_m: f64,
    /// Its centre's x in the main tag's frame (m).
    pub x_m: f64,
    /// Its centre's y in the main tag's frame (m).
    pub y_m: f64,
}

impl PadTag {
    /// Its four outer corners in the main tag's frame, in the detector's corner order.
    pub fn corners_m(&self) -> [[f64; 2]; 4] {
        let h = self.size_m / 2.0;
        CORNER_TAG_UNITS.map(|[u, v]| [self.x_m + u * h, self.y_m + v * h])
    }
}

impl TagSpec {
    /// Every id on the pad, the main tag's first.
    pub fn ids(&self) -> Vec<u32> {
        std::iter::once(self.id)
            .chain(self.extra.iter().map(|e| e.id))
            .collect()
    }

    /// The main tag as a [`PadTag`]: at the origin of its own frame.
    pub fn main(&self) -> PadTag {
        PadTag {
            id: self.id,
            size_m: self.size_m,
            x_m: 0.0,
            y_m: 0.0,
        }
    }

    /// The pad tag with this id as a [`PadTag`] (the main tag at the origin).
    pub fn pad_tag(&self, id: u32) -> Option<PadTag> {
        if id == self.id {
            return Some(self.main());
        }
        self.extra.iter().copied().find(|e| e.id == id)
    }

    /// Edge of the pad tag with this id (m).
    pub fn size_of(&self, id: u32) -> Option<f64> {
        self.pad_tag(id).map(|t| t.size_m)
    }

    /// Check the extra tags: `Err((key, why))`, the key relative to `[tag]`
    /// (`extra[2].size_m`): distinct ids, positive sizes, finite places, black borders that
    /// do not overlap each other or the main tag's.
    pub fn check_extra(&self) -> Result<(), (String, String)> {
        let all: Vec<PadTag> = std::iter::once(self.main())
            .chain(self.extra.iter().copied())
            .collect();
        for (k, e) in self.extra.iter().enumerate() {
            let key = |f: &str| format!("extra[{}].{f}", k + 1);
            if !(e.size_m > 0.0 && e.size_m.is_finite() && e.size_m <= 10.0) {
                return Err((
                    key("size_m"),
                    format!("{} must be a positive edge of at most 10 m", e.size_m),
                ));
            }
            for (f, v) in [("x_m", e.x_m), ("y_m", e.y_m)] {
                if !(v.is_finite() && v.abs() <= 100.0) {
                    return Err((key(f), format!("{v} must be a finite place within 100 m")));
                }
            }
            for o in &all[..k + 1] {
                if o.id == e.id {
                    return Err((
                        key("id"),
                        format!("{} is already on the pad: each tag needs its own id", e.id),
                    ));
                }
                let reach = (o.size_m + e.size_m) / 2.0;
                if (o.x_m - e.x_m).abs() < reach && (o.y_m - e.y_m).abs() < reach {
                    return Err((
                        key("x_m"),
                        format!(
                            "tag {} at ({}, {}) overlaps tag {}: printed tags cannot overlap",
                            e.id, e.x_m, e.y_m, o.id
                        ),
                    ));
                }
            }
        }
        Ok(())
    }
}

/// The main tag's detection among a frame's `found` detections (any ids; those not on the pad
/// are ignored): the main tag itself where it was found (best decision margin), else its
/// corners placed through the homography of every other pad tag found (the best detection of
/// each; see the module doc), `None` when no pad tag was found or their corners cannot place it
/// (behind the camera, beyond where the lens model inverts).
pub fn main_detection(
    found: Vec<TagDetection>,
    tag: &TagSpec,
    cam: &CameraModel,
) -> Option<TagDetection> {
    let best = |id: u32| {
        found
            .iter()
            .filter(|d| d.id == id)
            .max_by(|a, b| a.decision_margin.total_cmp(&b.decision_margin))
    };
    if let Some(m) = best(tag.id) {
        return Some(m.clone());
    }
    let others: Vec<TagDetection> = tag
        .extra
        .iter()
        .filter_map(|e| best(e.id).cloned())
        .collect();
    placed_main(&others, tag, cam)
}

/// The main tag's corners placed through the pad-plane homography of `others` (each a pad
/// tag of `tag`, one detection per id).
fn placed_main(others: &[TagDetection], tag: &TagSpec, cam: &CameraModel) -> Option<TagDetection> {
    let mut plane: Vec<Vector2<f64>> = Vec::new();
    let mut image: Vec<Vector2<f64>> = Vec::new();
    for d in others {
        let p = tag.pad_tag(d.id)?;
        for (k, [x, y]) in p.corners_m().into_iter().enumerate() {
            plane.push(Vector2::new(x, y));
            image.push(cam.undistort_to_normalized(d.corners[k]));
        }
    }
    // The normalised DLT over every corner. It scales w to 1 at the pad's origin (the main
    // tag's centre), which needs that point off the camera's horizon plane only, not in the
    // image; one behind the camera fails the sign checks below.
    let h = crate::ippe::homography(&plane, &image)?;
    // Every observed corner in front of the camera fixes the sign of w for the plane.
    let w = |xy: &Vector2<f64>| (h * Vector3::new(xy.x, xy.y, 1.0)).z;
    let sign = w(&plane[0]).signum();
    if plane.iter().any(|xy| w(xy) * sign <= 0.0) {
        return None;
    }
    let place = |xy: [f64; 2]| -> Option<Point2<f64>> {
        let v = h * Vector3::new(xy[0], xy[1], 1.0);
        if v.z * sign <= 1e-9 * v.norm() {
            return None;
        }
        let n = Vector2::new(v.x / v.z, v.y / v.z);
        let px = cam.normalized_to_pixel(cam.distort_normalized(n));
        // Far outside the image the distortion polynomial folds back: only a pixel the lens
        // model maps back to the same ray is a place.
        let back = cam.undistort_to_normalized(px);
        ((back - n).norm() <= 1e-6 * (1.0 + n.norm()) && px.x.is_finite() && px.y.is_finite())
            .then_some(px)
    };
    let c = tag.main().corners_m().map(place);
    let corners = [c[0]?, c[1]?, c[2]?, c[3]?];
    let center = place([0.0, 0.0])?;
    let source = others
        .iter()
        .max_by(|a, b| a.decision_margin.total_cmp(&b.decision_margin))?;
    Some(TagDetection {
        id: tag.id,
        hamming: others.iter().map(|d| d.hamming).max().unwrap_or(0),
        decision_margin: others
            .iter()
            .map(|d| d.decision_margin)
            .fold(f32::INFINITY, f32::min),
        homography: homography_from_corners(&corners)?,
        corners,
        center,
        // The reflectance under the beams depends on the deck plane only, which every pad tag
        // shares: the best placed tag's samples are the main tag's.
        footprint: source.footprint.clone(),
        pad: Some(std::sync::Arc::new(
            others
                .iter()
                .filter_map(|d| Some((tag.pad_tag(d.id)?, d.corners)))
                .collect(),
        )),
    })
}

/// `det` (a placed main tag) with its corners and centre where `pose` (the main tag's, camera
/// frame) projects them through `cam`; `None` where a corner does not project.
pub fn project_main(
    det: &TagDetection,
    pose: &crate::pose::Pose,
    cam: &CameraModel,
    tag: &TagSpec,
) -> Option<TagDetection> {
    let px = |[x, y]: [f64; 2]| cam.project(&(pose * nalgebra::Point3::new(x, y, 0.0)).coords);
    let c = tag.main().corners_m().map(px);
    let corners = [c[0]?, c[1]?, c[2]?, c[3]?];
    Some(TagDetection {
        homography: homography_from_corners(&corners)?,
        corners,
        center: px([0.0, 0.0])?,
        ..det.clone()
    })
}

/// The largest of a placed detection's pad tags (the best-determined normal).
pub fn largest(sources: &[PadSource]) -> Option<&PadSource> {
    sources
        .iter()
        .max_by(|a, b| a.0.size_m.total_cmp(&b.0.size_m))
}

/// The main tag's frame coordinates (z = 0) of every source corner, in `sources` order.
pub fn model_points(sources: &[PadSource]) -> Vec<Vector3<f64>> {
    sources
        .iter()
        .flat_map(|(t, _)| t.corners_m().map(|[x, y]| Vector3::new(x, y, 0.0)))
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::pose::{from_euler_rpy, Pose};
    use nalgebra::Translation3;

    fn pad() -> TagSpec {
        TagSpec {
            family: "tag36h11".into(),
            id: 3,
            size_m: 0.2,
            extra: vec![
                PadTag {
                    id: 7,
                    size_m: 0.06,
                    x_m: 0.25,
                    y_m: 0.0,
                },
                PadTag {
                    id: 8,
                    size_m: 0.04,
                    x_m: 0.0,
                    y_m: -0.22,
                },
            ],
        }
    }

    fn lens() -> CameraModel {
        let mut c = CameraModel::paper_default();
        c.dist = [-0.12, 0.03, 0.0005, -0.0003, 0.0];
        c
    }

    /// The pad's pose in the camera: tilted, the main tag well left of the image.
    fn deck() -> Pose {
        Pose::from_parts(
            Translation3::new(-0.27, 0.03, 0.9),
            from_euler_rpy(0.08, -0.05, 0.3),
        )
    }

    /// A detection of pad tag `id` seen by `cam` from `pose` (projected, no image), corners
    /// nudged by `noise_px` in a fixed pattern.
    fn seen(tag: &TagSpec, id: u32, cam: &CameraModel, pose: &Pose, noise_px: f64) -> TagDetection {
        let p = tag.pad_tag(id).unwrap();
        let proj = |xy: [f64; 2]| {
            let v = pose * nalgebra::Point3::new(xy[0], xy[1], 0.0);
            cam.project(&v.coords).unwrap()
        };
        let wiggle = [[1.0, -0.5], [-0.7, 0.9], [0.4, 0.8], [-1.0, -0.6]];
        let corners =
            [0, 1, 2, 3].map(|k| proj(p.corners_m()[k]) + noise_px * Vector2::from(wiggle[k]));
        TagDetection {
            id,
            hamming: 0,
            decision_margin: 50.0 + id as f32,
            homography: homography_from_corners(&corners).unwrap(),
            corners,
            center: proj([p.x_m, p.y_m]),
            footprint: None,
            pad: None,
        }
    }

    #[test]
    fn the_main_tag_is_placed_where_the_lens_would_show_it() {
        let (tag, cam, pose) = (pad(), lens(), deck());
        let truth = seen(&tag, 3, &cam, &pose, 0.0);
        for others in [vec![7], vec![8], vec![7, 8]] {
            let found = others
                .iter()
                .map(|&i| seen(&tag, i, &cam, &pose, 0.0))
                .collect();
            let d = main_detection(found, &tag, &cam).expect("placed");
            assert_eq!(d.id, 3);
            for k in 0..4 {
                let e = (d.corners[k] - truth.corners[k]).norm();
                assert!(e < 1e-6, "{others:?} corner {k} off by {e} px");
            }
            assert!((d.center - truth.center).norm() < 1e-6);
        }
    }

    #[test]
    fn the_main_tag_seen_is_taken_as_it_is() {
        let (tag, cam, pose) = (pad(), lens(), deck());
        let main = seen(&tag, 3, &cam, &pose, 0.3);
        let found = vec![seen(&tag, 7, &cam, &pose, 0.0), main.clone()];
        assert_eq!(main_detection(found, &tag, &cam), Some(main));
    }

    #[test]
    fn more_tags_place_it_better_and_strangers_are_ignored() {
        let (tag, cam, pose) = (pad(), lens(), deck());
        let truth = seen(&tag, 3, &cam, &pose, 0.0);
        let err = |ids: &[u32]| {
            let found = ids
                .iter()
                .map(|&i| seen(&tag, i, &cam, &pose, 0.2))
                .collect();
            let d = main_detection(found, &tag, &cam).unwrap();
            (0..4)
                .map(|k| (d.corners[k] - truth.corners[k]).norm())
                .fold(0.0, f64::max)
        };
        let (one, two) = (err(&[8]), err(&[7, 8]));
        assert!(two < one, "two tags {two} px, one {one} px");
        // A tag of another id (not on the pad) places nothing.
        let stranger = seen(&tag, 7, &cam, &pose, 0.0);
        let mut other_pad = pad();
        other_pad.extra.clear();
        assert_eq!(main_detection(vec![stranger], &other_pad, &cam), None);
        assert_eq!(main_detection(Vec::new(), &tag, &cam), None);
    }

    #[test]
    fn a_place_the_lens_model_cannot_reach_is_refused() {
        // Strong barrel distortion folds back beyond r ≈ 1.1: a main tag far outside the
        // image is not placed.
        let tag = pad();
        let mut cam = CameraModel::paper_default();
        cam.dist = [-0.4, 0.0, 0.0, 0.0, 0.0];
        let mut far = tag.clone();
        far.extra[0].x_m = 1.5;
        let at = Pose::from_parts(
            Translation3::new(-1.5, 0.0, 0.6),
            from_euler_rpy(0.0, 0.0, 0.0),
        );
        let d = seen(&far, 7, &cam, &at, 0.0);
        assert_eq!(main_detection(vec![d], &far, &cam), None);
        // The undistorted camera places it (any pinhole place is a place).
        let pin = CameraModel::paper_default();
        let d = seen(&far, 7, &pin, &at, 0.0);
        assert!(main_detection(vec![d], &far, &pin).is_some());
    }

    #[test]
    fn a_bad_pad_is_named_by_its_field() {
        let mut t = pad();
        t.extra[1].id = 7;
        assert_eq!(t.check_extra().unwrap_err().0, "extra[2].id");
        let mut t = pad();
        t.extra[0].size_m = -0.1;
        assert_eq!(t.check_extra().unwrap_err().0, "extra[1].size_m");
        let mut t = pad();
        t.extra[0].x_m = 0.1;
        let (k, why) = t.check_extra().unwrap_err();
        assert_eq!(k, "extra[1].x_m");
        assert!(why.contains("overlaps tag 3"), "{why}");
        let mut t = pad();
        t.extra[1].y_m = f64::NAN;
        assert_eq!(t.check_extra().unwrap_err().0, "extra[2].y_m");
        assert_eq!(pad().check_extra(), Ok(()));
        assert_eq!(pad().ids(), vec![3, 7, 8]);
        assert_eq!(pad().size_of(8), Some(0.04));
    }
}
