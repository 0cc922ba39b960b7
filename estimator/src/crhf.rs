//! CRHF per frame: ToF touch points → deck plane; focal lengths and principal point from the
//! touch points' table pixels (eq. 40–45); corners back-projected on the plane (eq. 46–53); Kabsch (eq. 54–62).

use crate::camera::CameraModel;
use crate::ippe::tag_pose_candidates;
use crate::kabsch::{kabsch, tag_square};
use crate::plane::{fit_plane_robust, DeckPlane, PlaneFit, PlaneNoise};
use crate::pose::Pose;
use crate::tof::TofTable;
use nalgebra::{Matrix2, Matrix3, Point2, Vector2, Vector3};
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

/// Corner σ of the tag cross-check when nothing better is known (px).
pub const DEFAULT_TAG_CORNER_SIGMA_PX: f64 = 0.5;

/// Factor on the σ of the tag's normal linearised from its corners: a small tag's planar
/// normal has heavier tails than that Gaussian (Monte-Carlo, 0.2 m tag at 1–2.5 m, corners
/// σ 0.3 px: 99th percentile at 4.4 σ where a Gaussian has 3.0 σ), so the bound widens by
/// 4.4 / 3.0 (test `a_three_sensor_plane_agrees_with_the_tag_within_the_stated_rate`).
pub const TAG_NORMAL_SIGMA_INFLATION: f64 = 1.5;

/// Options of the CRHF solver.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct CrhfOptions {
    /// Intrinsics used to back-project the corners.
    pub intrinsics: IntrinsicsSource,
    /// With five or more sensors, a touch point further than this from the plane of the others
    /// is an outlier (m); raised to the noise's own bound when `range_sigma_m` is larger.
    pub plane_outlier_m: f64,
    /// Expected σ of one aligned ToF range (m): the plane's consistency test and the tag
    /// cross-check are set from it (eq. 36–39 fit; docs/fusion.md, "Plane consistency").
    pub range_sigma_m: f64,
    /// Rounding step of the ToF ranges (m); adds q²/12 to the range variance (0 = none).
    pub range_quantum_m: f64,
    /// Raise `range_sigma_m` to the σ learned from recent four-point planes (the median of
    /// their residual norms / 0.674), so a rig noisier than stated is not thrown away (frame
    /// estimator).
    pub learn_range_sigma: bool,
    /// Probability that a plane (or tag cross-check) carrying only the stated noise is
    /// rejected: the false-reject rate of both tests.
    pub plane_false_reject: f64,
    /// Cross-check the ToF plane's normal against the tag's own (its corners' homography):
    /// a frame where they disagree beyond their noise has no CRHF pose (`plane_mismatch`).
    pub tag_normal_check: bool,
    /// Four sensors that disagree: leave out the one the tag blames ([`tag_blamed_sensor`]),
    /// and keep that frame out of the σ learning (frame estimator).
    pub tag_blame: bool,
    /// σ of one tag corner coordinate for that check (px); `None` = the fused method's
    /// learned corner σ (the frame estimator), [`DEFAULT_TAG_CORNER_SIGMA_PX`] standalone.
    pub tag_corner_sigma_px: Option<f64>,
}

impl Default for CrhfOptions {
    fn default() -> Self {
        Self {
            intrinsics: IntrinsicsSource::Calibrated,
            plane_outlier_m: 0.03,
            range_sigma_m: 0.005,
            range_quantum_m: 0.001,
            learn_range_sigma: true,
            plane_false_reject: 0.01,
            tag_normal_check: true,
            tag_blame: true,
            tag_corner_sigma_px: None,
        }
    }
}

impl CrhfOptions {
    /// The touch points' noise model these options state.
    pub fn plane_noise(&self) -> PlaneNoise {
        PlaneNoise::new(
            self.range_sigma_m,
            self.range_quantum_m,
            self.plane_false_reject,
        )
    }

    /// Check values serde cannot: `Err((field, why))` names the offending field.
    pub fn check(&self) -> Result<(), (String, String)> {
        for (k, v) in [
            ("plane_outlier_m", self.plane_outlier_m),
            ("range_sigma_m", self.range_sigma_m),
            (
                "tag_corner_sigma_px",
                self.tag_corner_sigma_px
                    .unwrap_or(DEFAULT_TAG_CORNER_SIGMA_PX),
            ),
        ] {
            if !(v > 0.0 && v.is_finite()) {
                return Err((k.into(), format!("{v} must be positive")));
            }
        }
        let q = self.range_quantum_m;
        if !(q >= 0.0 && q.is_finite()) {
            return Err(("range_quantum_m".into(), format!("{q} must be >= 0")));
        }
        let a = self.plane_false_reject;
        if !(a > 0.0 && a < 0.5) {
            return Err((
                "plane_false_reject".into(),
                format!("{a} must be within 0..0.5 (a probability)"),
            ));
        }
        Ok(())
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

/// The deck plane from the ranges (eq. 36–39): all valid sensors, outliers rejected by residual;
/// `None` when fewer than three sensors remain or the points disagree beyond `noise` with no
/// single one to blame.
pub fn deck_plane(
    rig: &[RigSensor],
    ranges: &[Option<f64>],
    outlier_m: f64,
    noise: &PlaneNoise,
) -> Option<(PlaneFit, Vec<usize>)> {
    let tp = touch_points(rig, ranges);
    let pts: Vec<Vector3<f64>> = tp.iter().map(|(_, p)| *p).collect();
    let fit = fit_plane_robust(&pts, outlier_m, noise).filter(|f| f.consistent)?;
    let used = tp
        .iter()
        .zip(&fit.inliers)
        .filter(|(_, k)| **k)
        .map(|((i, _), _)| *i)
        .collect();
    Some((fit, used))
}

/// How well the ToF plane's normal agrees with the tag's own normal (from its corners).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct NormalCheck {
    /// Angle between the plane normal and the nearer of the tag's two planar normals (rad).
    pub angle_rad: f64,
    /// The noise bound on that angle (rad): exceeded with probability `plane_false_reject`
    /// when both normals carry only their stated noise.
    pub bound_rad: f64,
}

impl NormalCheck {
    /// Whether the normals agree within the bound.
    pub fn agrees(&self) -> bool {
        self.angle_rad <= self.bound_rad
    }
}

/// Largest eigenvalue of a symmetric 3×3 matrix.
fn max_eigen(m: &Matrix3<f64>) -> f64 {
    m.symmetric_eigenvalues().max()
}

/// Covariance of the normal of the plane through `points` (camera frame) from range noise
/// `sigma_m` along z: the fit z = a + b·x + c·y has cov(a, b, c) = σ²(AᵀA)⁻¹ with rows
/// A = [1, x, y], and n ∝ (−b, −c, 1) (eq. 36–39's plane, perturbed).
fn plane_normal_cov(points: &[Vector3<f64>], sigma_m: f64) -> Option<Matrix3<f64>> {
    let mut ata = Matrix3::zeros();
    for p in points {
        let a = Vector3::new(1.0, p.x, p.y);
        ata += a * a.transpose();
    }
    let inv = ata.try_inverse()?;
    let mut c = Matrix3::zeros();
    c.fixed_view_mut::<2, 2>(0, 0)
        .copy_from(&inv.fixed_view::<2, 2>(1, 1));
    Some(c * sigma_m.powi(2))
}

/// Compare the ToF plane (fit through `points`) with the tag's planar poses from `corners`.
/// Each candidate's normal covariance comes from a central-difference Jacobian over the eight
/// corner coordinates (σ `corner_sigma_px` each), the plane's from its fit; the bound on the
/// angle is √(−2 ln α · (λmax(Σ_plane) + λmax(Σ_tag))), a Rayleigh tail made conservative by
/// the largest eigenvalues, Σ_tag widened by [`TAG_NORMAL_SIGMA_INFLATION`]. `None` when the
/// tag gives no planar pose.
pub fn normal_check(
    cam: &CameraModel,
    plane: &DeckPlane,
    points: &[Vector3<f64>],
    corners: &[Point2<f64>; 4],
    tag_size_m: f64,
    opts: &CrhfOptions,
) -> Option<NormalCheck> {
    let normals = |c: &[Point2<f64>; 4]| -> Vec<Vector3<f64>> {
        tag_pose_candidates(cam, c, tag_size_m)
            .iter()
            .map(|p| {
                let n = p.pose.rotation * Vector3::z();
                if n.z < 0.0 {
                    -n
                } else {
                    n
                }
            })
            .collect()
    };
    let cands = normals(corners);
    if cands.is_empty() {
        return None;
    }
    let plane_cov = plane_normal_cov(points, opts.plane_noise().sigma_m)?;
    let k2 = -2.0 * opts.plane_false_reject.ln();
    let sigma_px = opts
        .tag_corner_sigma_px
        .unwrap_or(DEFAULT_TAG_CORNER_SIGMA_PX);
    // Secant over one σ rather than a tangent: a small tag's normal is nonlinear in its corners.
    let h = sigma_px.max(1e-3);
    let mut best: Option<NormalCheck> = None;
    for n0 in &cands {
        let mut tag_cov = Matrix3::zeros();
        for k in 0..8 {
            let mut dn = Vector3::zeros();
            for sign in [1.0, -1.0] {
                let mut c = *corners;
                c[k / 2][k % 2] += sign * h;
                // The perturbed candidate nearest this one (the two may swap order).
                let Some(n) = normals(&c)
                    .into_iter()
                    .max_by(|a, b| a.dot(n0).total_cmp(&b.dot(n0)))
                else {
                    continue;
                };
                dn += sign * n / (2.0 * h);
            }
            tag_cov += dn * dn.transpose();
        }
        tag_cov *= (TAG_NORMAL_SIGMA_INFLATION * sigma_px).powi(2);
        let angle = n0.dot(&plane.normal).clamp(-1.0, 1.0).acos();
        let bound = (k2 * (max_eigen(&plane_cov) + max_eigen(&tag_cov))).sqrt();
        let c = NormalCheck {
            angle_rad: angle,
            bound_rad: bound,
        };
        if best.is_none_or(|b| c.angle_rad / c.bound_rad < b.angle_rad / b.bound_rad) {
            best = Some(c);
        }
    }
    best
}

/// The one sensor of four that the tag blames for an inconsistent plane, if any.
///
/// Four touch points that disagree beyond `opts`' stated noise cannot say which of them is off
/// (every three make a perfect plane: [`fit_plane_robust`]). The tag can: each three-sensor
/// plane is held against the tag's normal ([`normal_check`]); when exactly one of them agrees —
/// the plane without sensor k — sensor k is blamed (a footprint half off the deck's edge, a beam
/// on the floor beyond it). `None` when the four agree within the noise, when not exactly four
/// sensors have a range, or when the tag cannot tell (none or several agree: noise larger than
/// stated looks like that, and is left to the plane test).
pub fn tag_blamed_sensor(
    cam: &CameraModel,
    rig: &[RigSensor],
    ranges: &[Option<f64>],
    corners: &[Point2<f64>; 4],
    tag_size_m: f64,
    opts: &CrhfOptions,
) -> Option<usize> {
    let tp = touch_points(rig, ranges);
    if tp.len() != 4 {
        return None;
    }
    let pts: Vec<Vector3<f64>> = tp.iter().map(|(_, p)| *p).collect();
    let noise = opts.plane_noise();
    if crate::plane::residual_norm(&pts)? <= noise.residual_bound_m(4) {
        return None;
    }
    let mut agreeing = Vec::new();
    for k in 0..4 {
        let others: Vec<Vector3<f64>> = (0..4).filter(|j| *j != k).map(|j| pts[j]).collect();
        let Some(plane) = crate::plane::fit_plane(&others) else {
            continue;
        };
        let c = normal_check(cam, &plane, &others, corners, tag_size_m, opts)?;
        if c.agrees() {
            agreeing.push(k);
        }
    }
    match agreeing[..] {
        [k] => Some(tp[k].0),
        _ => None,
    }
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
    /// The plane's normal against the tag's (when checked); disagreement leaves no pose.
    pub normal_check: Option<NormalCheck>,
}

impl CrhfSolution {
    /// Whether the ToF plane and the tag disagree on the deck's normal beyond their noise.
    pub fn plane_mismatch(&self) -> bool {
        self.normal_check.is_some_and(|c| !c.agrees())
    }
}

/// Solve one frame (eq. 36–62): plane from ranges, corners back-projected on it, Kabsch to the
/// ideal square of edge `tag_size_m`. With `tag_normal_check`, a plane whose normal disagrees
/// with the tag's own (three sensors always fit exactly; four can hide a twist) gives no pose.
pub fn solve_frame(
    cam: &CameraModel,
    rig: &[RigSensor],
    tables: &[Option<TofTable>],
    ranges: &[Option<f64>],
    corners: Option<&[Point2<f64>; 4]>,
    tag_size_m: f64,
    opts: &CrhfOptions,
) -> CrhfSolution {
    solve_frame_on_pad(cam, rig, tables, ranges, corners, tag_size_m, None, opts)
}

/// [`solve_frame`] for a main tag placed from its pad's other tags (`pad`: those tags as
/// detected, crate::pad): every source corner is back-projected on the plane and Kabsch
/// (eq. 54–62) fits the pad's layout to all of them — the ToF plane fixes depth and tilt, so a
/// small tag's weak tilt is not carried over the lever to the main tag — and the normal
/// cross-check takes the largest source tag. Without `pad`, exactly [`solve_frame`].
#[allow(clippy::too_many_arguments)]
pub fn solve_frame_on_pad(
    cam: &CameraModel,
    rig: &[RigSensor],
    tables: &[Option<TofTable>],
    ranges: &[Option<f64>],
    corners: Option<&[Point2<f64>; 4]>,
    tag_size_m: f64,
    pad: Option<&[crate::pad::PadSource]>,
    opts: &CrhfOptions,
) -> CrhfSolution {
    let pad = pad.filter(|p| !p.is_empty());
    // The tag whose corners cross-check the plane: the largest seen.
    let (check_corners, check_size) = match pad.and_then(crate::pad::largest) {
        Some((t, c)) => (Some(c), t.size_m),
        None => (corners, tag_size_m),
    };
    let plane = deck_plane(rig, ranges, opts.plane_outlier_m, &opts.plane_noise());
    let tof_k = tof_intrinsics(rig, ranges, tables, Some(cam));
    let (plane, used) = match plane {
        Some((p, u)) => (Some(p), u),
        None => (None, Vec::new()),
    };
    let tp: Vec<Vector3<f64>> = touch_points(rig, ranges)
        .into_iter()
        .filter(|(i, _)| used.contains(i))
        .map(|(_, p)| p)
        .collect();
    let check = match (&plane, check_corners) {
        (Some(pf), Some(c)) if opts.tag_normal_check => {
            normal_check(cam, &pf.plane, &tp, c, check_size, opts)
        }
        _ => None,
    };
    let mismatch = check.is_some_and(|c| !c.agrees());
    let pose = match (&plane, corners) {
        _ if mismatch => None,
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
            bp_cam.and_then(|bc| match pad {
                Some(src) => {
                    let pts: Option<Vec<[Vector3<f64>; 4]>> = src
                        .iter()
                        .map(|(_, c)| backproject_corners(&bc, &pf.plane, c))
                        .collect();
                    kabsch(&crate::pad::model_points(src), &pts?.concat())
                }
                None => backproject_corners(&bc, &pf.plane, c)
                    .and_then(|pts| kabsch(&tag_square(tag_size_m), &pts)),
            })
        }
        _ => None,
    };
    CrhfSolution {
        pose,
        plane,
        sensors_used: used,
        tof_intrinsics: tof_k,
        normal_check: check,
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

    /// Seeded standard normal draws (Box–Muller).
    fn gauss(rng: &mut rand::rngs::StdRng) -> f64 {
        use rand::Rng;
        let u: f64 = rng.gen::<f64>().max(1e-300);
        (-2.0 * u.ln()).sqrt() * (std::f64::consts::TAU * rng.gen::<f64>()).cos()
    }

    /// A random deck 1–2.5 m away, tilted ≤ 10°, with x, y offsets of ± 0.2 m.
    fn random_pose(rng: &mut rand::rngs::StdRng) -> Pose {
        use rand::Rng;
        Pose::from_parts(
            Translation3::new(
                rng.gen_range(-0.2..0.2),
                rng.gen_range(-0.2..0.2),
                rng.gen_range(1.0..2.5),
            ),
            from_euler_rpy(
                rng.gen_range(-0.12..0.12),
                rng.gen_range(-0.12..0.12),
                rng.gen_range(-3.0..3.0),
            ),
        )
    }

    /// One random deck pose seen by the paper's rig: ranges with noise `sigma`, rounded to 1 mm,
    /// and the 0.2 m tag's corners with 0.3 px of noise (drawn in that order from `rng`).
    fn noisy_view(
        rng: &mut rand::rngs::StdRng,
        cam: &CameraModel,
        rig: &[RigSensor],
        sigma: f64,
    ) -> (Vec<Option<f64>>, [Point2<f64>; 4]) {
        let truth = random_pose(rng);
        let ranges = exact_ranges(rig, &truth)
            .into_iter()
            .map(|d| d.map(|d| ((d + sigma * gauss(rng)) / 0.001).round() * 0.001))
            .collect();
        let mut corners = projected_corners(cam, &truth, 0.2);
        for c in corners.iter_mut() {
            c.x += 0.3 * gauss(rng);
            c.y += 0.3 * gauss(rng);
        }
        (ranges, corners)
    }

    /// Monte-Carlo over noisy frames (ranges σ, corners 0.3 px): how often CRHF reports a
    /// plane mismatch, with sensors `drop` missing and `bad` = (sensor, error m) added.
    fn mismatch_rate(sigma: f64, drop: &[usize], bad: Option<(usize, f64)>, trials: usize) -> f64 {
        use rand::SeedableRng;
        let cam = CameraModel::paper_default();
        let rig = paper_rig();
        let opts = CrhfOptions {
            range_sigma_m: sigma,
            tag_corner_sigma_px: Some(0.3),
            ..Default::default()
        };
        let mut rng = rand::rngs::StdRng::seed_from_u64(23);
        let mut n = 0;
        let mut mism = 0;
        while n < trials {
            let (mut ranges, corners) = noisy_view(&mut rng, &cam, &rig, sigma);
            for &k in drop {
                ranges[k] = None;
            }
            if let Some((k, e)) = bad {
                ranges[k] = ranges[k].map(|d| d + e);
            }
            let s = solve_frame(&cam, &rig, &[], &ranges, Some(&corners), 0.2, &opts);
            if s.plane.is_none() {
                continue;
            }
            n += 1;
            mism += usize::from(s.plane_mismatch());
            assert_eq!(s.pose.is_none(), s.plane_mismatch());
        }
        mism as f64 / n as f64
    }

    /// Monte-Carlo as [`mismatch_rate`]: how often [`tag_blamed_sensor`] blames (sensor k, any
    /// other) with range noise `sigma` and sensor `bad.0` off by `bad.1`.
    fn blame_rates(sigma: f64, bad: Option<(usize, f64)>, trials: usize) -> (f64, f64) {
        use rand::SeedableRng;
        let cam = CameraModel::paper_default();
        let rig = paper_rig();
        let opts = CrhfOptions {
            range_sigma_m: sigma,
            tag_corner_sigma_px: Some(0.3),
            ..Default::default()
        };
        let mut rng = rand::rngs::StdRng::seed_from_u64(29);
        let (mut right, mut wrong) = (0, 0);
        for _ in 0..trials {
            let (mut ranges, corners) = noisy_view(&mut rng, &cam, &rig, sigma);
            if let Some((k, e)) = bad {
                ranges[k] = ranges[k].map(|d| d + e);
            }
            match tag_blamed_sensor(&cam, &rig, &ranges, &corners, 0.2, &opts) {
                Some(k) if Some(k) == bad.map(|b| b.0) => right += 1,
                Some(_) => wrong += 1,
                None => {}
            }
        }
        (right as f64 / trials as f64, wrong as f64 / trials as f64)
    }

    #[test]
    fn the_tag_blames_the_one_sensor_off_the_deck() {
        // A beam on the floor 0.3–0.7 m beyond the deck (a footprint off its edge): the four
        // points disagree and only the plane of the other three agrees with the tag's normal.
        for (k, e) in [(2, 0.3), (0, 0.7), (3, 0.15)] {
            let (right, wrong) = blame_rates(0.005, Some((k, e)), 400);
            eprintln!("sensor {k} {e} m off: blamed {right}, another {wrong}");
            assert!(
                right >= 0.9 && wrong <= 0.01,
                "sensor {k} {e} m: {right} / {wrong}"
            );
        }
        // Consistent frames (stated noise): blamed only when the plane test itself would reject
        // the frame, at most its false-reject rate (1 %), and never when it agrees.
        let (_, wrong) = blame_rates(0.005, None, 2_000);
        assert!(wrong <= 0.01, "clean frames blamed {:.2} %", 100.0 * wrong);
        let (_, wrong) = blame_rates(0.0, None, 200);
        assert_eq!(wrong, 0.0);
    }

    #[test]
    fn a_three_sensor_plane_agrees_with_the_tag_within_the_stated_rate() {
        // Range-limited (σ 20 mm), balanced (5 mm) and tag-limited (0.1 mm): ≤ 1 % stated.
        for sigma in [0.0001, 0.005, 0.02] {
            let rate = mismatch_rate(sigma, &[1], None, 3_000);
            assert!(rate <= 0.015, "σ {sigma}: {:.2} % mismatched", 100.0 * rate);
        }
        // Four sensors, consistent: the cross-check adds (almost) no rejects either.
        let rate = mismatch_rate(0.005, &[], None, 2_000);
        assert!(rate <= 0.015, "four sensors: {:.2} %", 100.0 * rate);
    }

    #[test]
    fn a_bad_range_among_three_sensors_is_caught_by_the_tag() {
        // Three sensors always fit a plane exactly: only the tag can tell a bad one. A 0.2 m tag
        // at 1–2.5 m knows its normal to several degrees, so at σ 5 mm and corners 0.3 px a
        // reading 20 cm off is caught nearly always, 10 cm most of the time.
        let r20 = mismatch_rate(0.005, &[1], Some((0, 0.20)), 1_000);
        let r10 = mismatch_rate(0.005, &[1], Some((2, -0.10)), 1_000);
        eprintln!("caught: 20 cm {r20}, 10 cm {r10}");
        assert!(r20 >= 0.95, "20 cm: caught {:.1} %", 100.0 * r20);
        assert!(r10 >= 0.7, "10 cm: caught {:.1} %", 100.0 * r10);
    }

    #[test]
    fn a_plane_tilted_off_the_tag_is_flagged_even_with_four_sensors() {
        // Every sensor consistent with one plane, 20° off the tag's (a twisted rig, say): the
        // plane test cannot see it, the tag can when its corners are sharp (σ 0.2 px); with
        // 0.5 px corners a 0.2 m tag at 1.2 m knows its normal only to ~10° and lets it pass.
        let cam = CameraModel::paper_default();
        let rig = paper_rig();
        let truth = truth_pose();
        let wrong = Pose::from_parts(
            truth.translation,
            from_euler_rpy(0.08 + 20f64.to_radians(), -0.05, 0.4),
        );
        let ranges = exact_ranges(&rig, &wrong);
        let corners = projected_corners(&cam, &truth, 0.2);
        let sharp = CrhfOptions {
            tag_corner_sigma_px: Some(0.2),
            ..Default::default()
        };
        let s = solve_frame(&cam, &rig, &[], &ranges, Some(&corners), 0.2, &sharp);
        let c = s.normal_check.unwrap();
        assert!(
            s.plane.is_some() && s.plane_mismatch() && s.pose.is_none(),
            "{c:?}"
        );
        assert!((c.angle_rad.to_degrees() - 20.0).abs() < 0.5, "{c:?}");
        let blurred = CrhfOptions {
            tag_corner_sigma_px: Some(0.5),
            ..sharp
        };
        let s = solve_frame(&cam, &rig, &[], &ranges, Some(&corners), 0.2, &blurred);
        assert!(
            !s.plane_mismatch() && s.pose.is_some(),
            "{:?}",
            s.normal_check
        );
        // Without the check the (wrong) pose comes out whatever the corners.
        let off = CrhfOptions {
            tag_normal_check: false,
            ..sharp
        };
        let s = solve_frame(&cam, &rig, &[], &ranges, Some(&corners), 0.2, &off);
        assert!(s.pose.is_some() && s.normal_check.is_none());
        // The true plane agrees.
        let ranges = exact_ranges(&rig, &truth);
        let s = solve_frame(&cam, &rig, &[], &ranges, Some(&corners), 0.2, &sharp);
        assert!(s.normal_check.unwrap().angle_rad < 1e-3 && s.pose.is_some());
    }

    #[test]
    fn options_are_checked_by_name() {
        assert_eq!(CrhfOptions::default().check(), Ok(()));
        for (o, k) in [
            (
                CrhfOptions {
                    range_sigma_m: 0.0,
                    ..Default::default()
                },
                "range_sigma_m",
            ),
            (
                CrhfOptions {
                    range_quantum_m: f64::NAN,
                    ..Default::default()
                },
                "range_quantum_m",
            ),
            (
                CrhfOptions {
                    plane_false_reject: 0.7,
                    ..Default::default()
                },
                "plane_false_reject",
            ),
            (
                CrhfOptions {
                    tag_corner_sigma_px: Some(f64::INFINITY),
                    ..Default::default()
                },
                "tag_corner_sigma_px",
            ),
        ] {
            assert_eq!(o.check().unwrap_err().0, k);
        }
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
