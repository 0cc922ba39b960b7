//! CRHF per frame: ToF touch points → deck plane; focal lengths and principal point from the
//! touch points' table pixels (eq. 40–45); corners back-projected on the plane (eq. 46–53); Kabsch (eq. 54–62).

use crate::camera::CameraModel;
use crate::kabsch::{kabsch, tag_square};
use crate::plane::{fit_plane_robust, DeckPlane, PlaneFit};
use crate::pose::Pose;
use crate::tof::TofTable;
use nalgebra::{Matrix2, Point2, Vector2, Vector3};
use serde::{Deserialize, Serialize};

/// One ToF sensor: beam origin and unit direction in the camera frame.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct RigSensor {
    /// Beam origin (m).
    pub position: Vector3<f64>,
    /// Unit beam direction (default +z).
    pub direction: Vector3<f64>,
}

impl RigSensor {
    /// Sensor at (x, y, 0) with its beam along +z.
    pub fn at_xy(x: f64, y: f64) -> Self {
        Self {
            position: Vector3::new(x, y, 0.0),
            direction: Vector3::z(),
        }
    }

    /// Touch point of the beam at range `d` (m).
    pub fn touch_point(&self, d: f64) -> Vector3<f64> {
        self.position + self.direction * d
    }
}

/// Which intrinsics back-project the corners.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, Default)]
#[serde(rename_all = "snake_case")]
pub enum IntrinsicsSource {
    /// The calibrated (or nominal) camera model, with its distortion.
    #[default]
    Calibrated,
    /// Focal lengths and principal point from the ToF touch points (eq. 40–45), per frame.
    Tof,
}

/// Options of the CRHF solver.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct CrhfOptions {
    /// Intrinsics used to back-project the corners.
    pub intrinsics: IntrinsicsSource,
    /// Touch points further than this from the fitted plane are outliers (m).
    pub plane_outlier_m: f64,
}

impl Default for CrhfOptions {
    fn default() -> Self {
        Self {
            intrinsics: IntrinsicsSource::Calibrated,
            plane_outlier_m: 0.03,
        }
    }
}

/// Focal lengths and principal point estimated from ToF touch points (eq. 40–45).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct TofIntrinsics {
    /// fx (px).
    pub fx: f64,
    /// fy (px).
    pub fy: f64,
    /// cx (px).
    pub cx: f64,
    /// cy (px).
    pub cy: f64,
}

/// Least squares of `pixel = f · ratio + c` over ≥ 2 samples with distinct ratios.
fn fit_axis(ratio: &[f64], pixel: &[f64]) -> Option<(f64, f64)> {
    let n = ratio.len();
    if n < 2 {
        return None;
    }
    let mut a = Matrix2::zeros();
    let mut b = Vector2::zeros();
    for i in 0..n {
        a += Matrix2::new(ratio[i] * ratio[i], ratio[i], ratio[i], 1.0);
        b += Vector2::new(ratio[i] * pixel[i], pixel[i]);
    }
    if a.determinant().abs() < 1e-12 {
        return None;
    }
    let s = a.try_inverse()? * b;
    Some((s[0], s[1]))
}

/// One touch point seen by the camera: its 3-D position and its (undistorted) pixel.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct TouchObservation {
    /// Touch point in the camera frame (m).
    pub point: Vector3<f64>,
    /// Its pixel (px, undistorted).
    pub pixel: Point2<f64>,
}

/// Focal lengths and principal point from touch points (eq. 40–45): least squares of
/// `u_i = fx·X_i/Z_i + cx`, `v_i = fy·Y_i/Z_i + cy` over every observation.
pub fn fit_intrinsics(obs: &[TouchObservation]) -> Option<TofIntrinsics> {
    let ok: Vec<&TouchObservation> = obs.iter().filter(|o| o.point.z > 0.0).collect();
    let rx: Vec<f64> = ok.iter().map(|o| o.point.x / o.point.z).collect();
    let ry: Vec<f64> = ok.iter().map(|o| o.point.y / o.point.z).collect();
    let pu: Vec<f64> = ok.iter().map(|o| o.pixel.x).collect();
    let pv: Vec<f64> = ok.iter().map(|o| o.pixel.y).collect();
    let (fx, cx) = fit_axis(&rx, &pu)?;
    let (fy, cy) = fit_axis(&ry, &pv)?;
    (fx > 0.0 && fy > 0.0).then_some(TofIntrinsics { fx, fy, cx, cy })
}

/// Intrinsics of one frame from its ranges and the sensors' tables (eq. 40–45). Table pixels are
/// undistorted with `cam`'s distortion when given, so the result is a pinhole estimate. A range
/// outside its table's calibrated range is not used (the tables are never extrapolated), so past
/// the tables the frame has no ToF intrinsics at all.
pub fn tof_intrinsics(
    rig: &[RigSensor],
    ranges: &[Option<f64>],
    tables: &[Option<TofTable>],
    cam: Option<&CameraModel>,
) -> Option<TofIntrinsics> {
    let mut obs = Vec::new();
    for (i, s) in rig.iter().enumerate() {
        let (Some(Some(d)), Some(Some(t))) = (ranges.get(i), tables.get(i)) else {
            continue;
        };
        let Some((u, v)) = t.pixel_within(*d) else {
            continue;
        };
        let mut pixel = Point2::new(u, v);
        if let Some(c) = cam.filter(|c| !c.is_undistorted()) {
            pixel = c.undistort_pixel(pixel);
        }
        obs.push(TouchObservation {
            point: s.touch_point(*d),
            pixel,
        });
    }
    fit_intrinsics(&obs)
}

/// Touch points of the sensors that have a range (index, point).
pub fn touch_points(rig: &[RigSensor], ranges: &[Option<f64>]) -> Vec<(usize, Vector3<f64>)> {
    rig.iter()
        .zip(ranges)
        .enumerate()
        .filter_map(|(i, (s, r))| {
            r.filter(|d| d.is_finite() && *d > 0.0)
                .map(|d| (i, s.touch_point(d)))
        })
        .collect()
}

/// The deck plane from the ranges: all valid sensors, outliers rejected by residual; `None`
/// when fewer than three sensors remain or the points disagree with no single one to blame.
pub fn deck_plane(
    rig: &[RigSensor],
    ranges: &[Option<f64>],
    outlier_m: f64,
) -> Option<(PlaneFit, Vec<usize>)> {
    let tp = touch_points(rig, ranges);
    let pts: Vec<Vector3<f64>> = tp.iter().map(|(_, p)| *p).collect();
    let fit = fit_plane_robust(&pts, outlier_m).filter(|f| f.consistent)?;
    let used = tp
        .iter()
        .zip(&fit.inliers)
        .filter(|(_, k)| **k)
        .map(|((i, _), _)| *i)
        .collect();
    Some((fit, used))
}

/// Back-project the four corners on the plane (eq. 46–53): undistort, ray, intersect.
pub fn backproject_corners(
    cam: &CameraModel,
    plane: &DeckPlane,
    corners: &[Point2<f64>; 4],
) -> Option<[Vector3<f64>; 4]> {
    let mut out = [Vector3::zeros(); 4];
    for (k, c) in corners.iter().enumerate() {
        out[k] = plane.intersect_ray(&cam.pixel_ray(*c))?;
    }
    Some(out)
}

/// What the CRHF solver produced for one frame.
#[derive(Debug, Clone, PartialEq)]
pub struct CrhfSolution {
    /// Tag pose (needs a plane and the corners).
    pub pose: Option<Pose>,
    /// Deck plane from the ranges, when ≥ 3 sensors agree.
    pub plane: Option<PlaneFit>,
    /// Sensors the plane used (0-based).
    pub sensors_used: Vec<usize>,
    /// Intrinsics from the touch points, when tables are available.
    pub tof_intrinsics: Option<TofIntrinsics>,
}

/// Solve one frame (eq. 36–62): plane from ranges, corners back-projected on it, Kabsch to the
/// ideal square of edge `tag_size_m`.
pub fn solve_frame(
    cam: &CameraModel,
    rig: &[RigSensor],
    tables: &[Option<TofTable>],
    ranges: &[Option<f64>],
    corners: Option<&[Point2<f64>; 4]>,
    tag_size_m: f64,
    opts: &CrhfOptions,
) -> CrhfSolution {
    let plane = deck_plane(rig, ranges, opts.plane_outlier_m);
    let tof_k = tof_intrinsics(rig, ranges, tables, Some(cam));
    let (plane, used) = match plane {
        Some((p, u)) => (Some(p), u),
        None => (None, Vec::new()),
    };
    let pose = match (&plane, corners) {
        (Some(pf), Some(c)) => {
            let bp_cam = match (opts.intrinsics, tof_k) {
                (IntrinsicsSource::Tof, Some(k)) => Some(CameraModel {
                    fx: k.fx,
                    fy: k.fy,
                    cx: k.cx,
                    cy: k.cy,
                    ..*cam
                }),
                (IntrinsicsSource::Tof, None) => None,
                (IntrinsicsSource::Calibrated, _) => Some(*cam),
            };
            bp_cam
                .and_then(|bc| backproject_corners(&bc, &pf.plane, c))
                .and_then(|pts| kabsch(&tag_square(tag_size_m), &pts))
        }
        _ => None,
    };
    CrhfSolution {
        pose,
        plane,
        sensors_used: used,
        tof_intrinsics: tof_k,
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::pose::from_euler_rpy;
    use crate::tof::TofSample;
    use nalgebra::Translation3;

    fn paper_rig() -> Vec<RigSensor> {
        let a = 0.137 / 2f64.sqrt();
        vec![
            RigSensor::at_xy(a, -a),
            RigSensor::at_xy(a, a),
            RigSensor::at_xy(-a, a),
            RigSensor::at_xy(-a, -a),
        ]
    }

    fn truth_pose() -> Pose {
        Pose::from_parts(
            Translation3::new(0.03, -0.02, 1.2),
            from_euler_rpy(0.08, -0.05, 0.4),
        )
    }

    fn exact_ranges(rig: &[RigSensor], pose: &Pose) -> Vec<Option<f64>> {
        let n = pose.rotation * Vector3::z();
        let plane = DeckPlane::from_point_normal(pose.translation.vector, n).unwrap();
        rig.iter()
            .map(|s| plane.beam_range(&s.position, &s.direction))
            .collect()
    }

    fn projected_corners(cam: &CameraModel, pose: &Pose, size: f64) -> [Point2<f64>; 4] {
        tag_square(size).map(|q| {
            cam.project(&(pose.rotation * q + pose.translation.vector))
                .unwrap()
        })
    }

    #[test]
    fn exact_inputs_give_the_exact_pose() {
        let cam = CameraModel {
            dist: [-0.2, 0.05, 0.001, -0.001, 0.0],
            ..CameraModel::paper_default()
        };
        let rig = paper_rig();
        let truth = truth_pose();
        let ranges = exact_ranges(&rig, &truth);
        let corners = projected_corners(&cam, &truth, 0.2);
        let s = solve_frame(
            &cam,
            &rig,
            &[],
            &ranges,
            Some(&corners),
            0.2,
            &CrhfOptions::default(),
        );
        let p = s.pose.unwrap();
        assert!((p.translation.vector - truth.translation.vector).norm() < 1e-9);
        assert!(p.rotation.angle_to(&truth.rotation) < 1e-9);
        assert_eq!(s.sensors_used, vec![0, 1, 2, 3]);
    }

    #[test]
    fn backprojection_returns_projected_points() {
        let cam = CameraModel {
            dist: [0.1, -0.02, 0.0005, 0.0003, 0.001],
            ..CameraModel::paper_default()
        };
        let truth = truth_pose();
        let plane =
            DeckPlane::from_point_normal(truth.translation.vector, truth.rotation * Vector3::z())
                .unwrap();
        let q = tag_square(0.3).map(|q| truth.rotation * q + truth.translation.vector);
        let px = q.map(|p| cam.project(&p).unwrap());
        let back = backproject_corners(&cam, &plane, &px).unwrap();
        for k in 0..4 {
            assert!((back[k] - q[k]).norm() < 1e-9);
        }
    }

    #[test]
    fn three_sensors_still_solve_and_two_do_not() {
        let cam = CameraModel::paper_default();
        let rig = paper_rig();
        let truth = truth_pose();
        let mut ranges = exact_ranges(&rig, &truth);
        let corners = projected_corners(&cam, &truth, 0.2);
        ranges[1] = None;
        let s = solve_frame(
            &cam,
            &rig,
            &[],
            &ranges,
            Some(&corners),
            0.2,
            &CrhfOptions::default(),
        );
        assert!(s.pose.unwrap().rotation.angle_to(&truth.rotation) < 1e-9);
        ranges[3] = None;
        let s = solve_frame(
            &cam,
            &rig,
            &[],
            &ranges,
            Some(&corners),
            0.2,
            &CrhfOptions::default(),
        );
        assert!(s.pose.is_none() && s.plane.is_none());
    }

    #[test]
    fn an_outlier_sensor_is_rejected_with_a_fifth_sensor() {
        let cam = CameraModel::paper_default();
        let mut rig = paper_rig();
        rig.push(RigSensor::at_xy(0.0, 0.12));
        let truth = truth_pose();
        let mut ranges = exact_ranges(&rig, &truth);
        ranges[0] = ranges[0].map(|d| d + 0.2);
        let corners = projected_corners(&cam, &truth, 0.2);
        let s = solve_frame(
            &cam,
            &rig,
            &[],
            &ranges,
            Some(&corners),
            0.2,
            &CrhfOptions::default(),
        );
        assert_eq!(s.sensors_used, vec![1, 2, 3, 4]);
        assert!(s.pose.unwrap().rotation.angle_to(&truth.rotation) < 1e-9);
    }

    #[test]
    fn tof_intrinsics_recover_the_camera() {
        let cam = CameraModel::paper_default();
        let rig = paper_rig();
        // Tables from the level-floor geometry: u(d) = fx·x/d + cx.
        let tables: Vec<Option<TofTable>> = rig
            .iter()
            .enumerate()
            .map(|(i, s)| {
                let samples: Vec<TofSample> = (0..40)
                    .map(|k| {
                        let d = 0.3 + 0.05 * k as f64;
                        let p = cam.project(&s.touch_point(d)).unwrap();
                        TofSample {
                            d_m: d,
                            u_px: p.x,
                            v_px: p.y,
                        }
                    })
                    .collect();
                Some(TofTable::from_samples(i as u8 + 1, &samples, 0.0).unwrap())
            })
            .collect();
        let ranges = exact_ranges(&rig, &truth_pose());
        let k = tof_intrinsics(&rig, &ranges, &tables, None).unwrap();
        assert!((k.fx - cam.fx).abs() < 0.05, "fx {}", k.fx);
        assert!((k.fy - cam.fy).abs() < 0.05, "fy {}", k.fy);
        assert!((k.cx - cam.cx).abs() < 0.05 && (k.cy - cam.cy).abs() < 0.05);
        let corners = projected_corners(&cam, &truth_pose(), 0.2);
        let opts = CrhfOptions {
            intrinsics: IntrinsicsSource::Tof,
            ..Default::default()
        };
        let s = solve_frame(&cam, &rig, &tables, &ranges, Some(&corners), 0.2, &opts);
        assert!(
            (s.pose.unwrap().translation.vector - truth_pose().translation.vector).norm() < 1e-3
        );

        // Tables cover 0.3–2.25 m. One sensor past them: the other three still give the camera.
        let mut one_out = ranges.clone();
        one_out[2] = Some(2.6);
        let k3 = tof_intrinsics(&rig, &one_out, &tables, None).unwrap();
        assert!((k3.fx - cam.fx).abs() < 0.05 && (k3.cy - cam.cy).abs() < 0.05);
        // The whole deck past the tables: no extrapolated intrinsics, and no ToF-intrinsics pose.
        let far = vec![Some(2.6); 4];
        assert_eq!(tof_intrinsics(&rig, &far, &tables, None), None);
        let s = solve_frame(&cam, &rig, &tables, &far, Some(&corners), 0.2, &opts);
        assert!(s.tof_intrinsics.is_none() && s.pose.is_none(), "{s:?}");
        // Just inside the ends is still used.
        let near_end = vec![Some(2.25), Some(2.2), Some(2.24), Some(2.25)];
        assert!(tof_intrinsics(&rig, &near_end, &tables, None).is_some());
    }
}
