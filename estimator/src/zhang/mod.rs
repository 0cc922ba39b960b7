//! Zhang camera calibration from planar-target views: normalised-DLT homographies, closed-form K,
//! then Levenberg–Marquardt over fx fy cx cy, k1 k2 p1 p2 k3 and every view pose (paper §2.2, eq. 1–5).
//!
//! Steps (the paper's 1–5): (1) normalise board and image points, (2) DLT homography per view,
//! (3) closed-form intrinsics from the homographies' constraints on B = K⁻ᵀK⁻¹, (4) each view's pose
//! from K⁻¹H, (5) joint refinement of everything on the reprojection error, OpenCV's model and order.
//! RMS is OpenCV's: sqrt(Σ|eᵢ|² / N) over the N corners.
//!
//! Submodules: `homography` (steps 1, 2 and 4), `closed_form` (3), `projection` (the camera model
//! with its Jacobians), `refine` (5, Levenberg–Marquardt).

mod closed_form;
mod homography;
mod projection;
mod refine;

use crate::camera::CameraModel;
use crate::lm::{self, LmOptions};
use crate::pose::Pose;
use closed_form::{closed_form_focal, closed_form_zhang};
pub(crate) use homography::homography_dlt;
use homography::pose_from_homography;
use nalgebra::{Point2, Vector2};
use projection::{camera_of, theta_of, view_residuals, NI};
use refine::{refine_pose, BundleProblem, IntrinsicMap};
use thiserror::Error;

/// Errors of [`calibrate`].
#[derive(Debug, Clone, Error, PartialEq)]
pub enum CalibrationError {
    /// Fewer usable views than the options require.
    #[error("too few usable views: {usable}, need at least {needed}")]
    TooFewViews {
        /// Views that could be used.
        usable: usize,
        /// Views required.
        needed: usize,
    },
    /// A view's point count differs from the board's.
    #[error("view {view} has {got} points, the board has {expected}")]
    PointCount {
        /// Index of the view.
        view: usize,
        /// Points in the view.
        got: usize,
        /// Points on the board.
        expected: usize,
    },
    /// The board has fewer than 4 points, or they are collinear.
    #[error("the board needs at least 4 non-collinear points, it has {0}")]
    BoardTooSmall(usize),
    /// The image size is zero.
    #[error("image size {width}x{height} is empty")]
    ImageSize {
        /// Width.
        width: u32,
        /// Height.
        height: u32,
    },
    /// The views do not determine the camera (e.g. all fronto-parallel, or collinear points).
    #[error("degenerate views: {0}")]
    Degenerate(String),
}

/// What [`calibrate`] estimates and how it treats outliers.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct CalibrationOptions {
    /// Estimate skew (u = fx·x + skew·y + cx). Default off: skew fixed at 0, as OpenCV's model.
    pub estimate_skew: bool,
    /// Fix k3 = 0 (OpenCV's `CALIB_FIX_K3`), for narrow lenses where k3 is not determined.
    pub fix_k3: bool,
    /// Fix p1 = p2 = 0 (OpenCV's `CALIB_ZERO_TANGENT_DIST`).
    pub zero_tangential: bool,
    /// Fix fx / fy to this ratio (OpenCV's `CALIB_FIX_ASPECT_RATIO`).
    pub aspect_ratio: Option<f64>,
    /// A view is an outlier when its RMS exceeds this × the median view RMS …
    pub outlier_factor: f64,
    /// … and this absolute floor, px.
    pub outlier_min_px: f64,
    /// Leave outlier views out and refine again, when at least `min_views` remain.
    pub drop_outliers: bool,
    /// Fewest views to calibrate from.
    pub min_views: usize,
    /// Stopping rules of the joint refinement.
    pub lm: LmOptions,
}

impl Default for CalibrationOptions {
    fn default() -> Self {
        Self {
            estimate_skew: false,
            fix_k3: false,
            zero_tangential: false,
            aspect_ratio: None,
            outlier_factor: 3.0,
            outlier_min_px: 0.5,
            drop_outliers: true,
            min_views: 3,
            lm: LmOptions {
                max_iterations: 100,
                cost_tolerance: 1e-10,
                step_tolerance: 1e-10,
                ..LmOptions::default()
            },
        }
    }
}

/// The fit of one input view.
#[derive(Debug, Clone, PartialEq)]
pub struct ViewFit {
    /// Index of the view in the input.
    pub index: usize,
    /// Board → camera pose (board frame: x along the rows of points, z into the board).
    pub pose: Pose,
    /// RMS reprojection error of this view, px.
    pub rms_px: f64,
    /// Largest corner error of this view, px.
    pub max_px: f64,
    /// Per-corner residual (projected − observed), px, in board order.
    pub residuals: Vec<Vector2<f64>>,
    /// Flagged as an outlier (RMS far above the others).
    pub outlier: bool,
    /// Part of the final joint refinement.
    pub used: bool,
}

/// Result of [`calibrate`].
#[derive(Debug, Clone, PartialEq)]
pub struct Calibration {
    /// Intrinsics and distortion.
    pub camera: CameraModel,
    /// Skew, px (0 unless `estimate_skew`).
    pub skew: f64,
    /// RMS reprojection error over the views used, px (OpenCV's definition).
    pub rms_px: f64,
    /// One entry per input view, in input order.
    pub views: Vec<ViewFit>,
    /// 1σ standard deviations of fx fy cx cy k1 k2 p1 p2 k3 (0 where fixed).
    pub intrinsics_std: [f64; 9],
    /// The closed-form camera (no distortion) the refinement started from.
    pub initial: CameraModel,
    /// Iterations of the joint refinement.
    pub iterations: usize,
    /// The joint refinement met a convergence criterion.
    pub converged: bool,
}

impl Calibration {
    /// Number of views used in the final refinement.
    pub fn views_used(&self) -> usize {
        self.views.iter().filter(|v| v.used).count()
    }
}

fn rms(res: &[Vector2<f64>]) -> f64 {
    (res.iter().map(|e| e.norm_squared()).sum::<f64>() / res.len().max(1) as f64).sqrt()
}

/// Median of a non-empty slice.
fn median(v: &[f64]) -> f64 {
    let mut s = v.to_vec();
    s.sort_by(|a, b| a.total_cmp(b));
    let n = s.len();
    if n == 0 {
        return 0.0;
    }
    if n % 2 == 1 {
        s[n / 2]
    } else {
        0.5 * (s[n / 2 - 1] + s[n / 2])
    }
}

/// A closed-form camera is plausible when its focal lengths are positive and comparable and its
/// principal point lies inside the image.
fn plausible(k: &[f64; 4], width: u32, height: u32) -> bool {
    let [fx, fy, cx, cy] = *k;
    // Above 50 × the image size the field of view is under ~1°: the views did not constrain f.
    let fmax = 50.0 * width.max(height) as f64;
    fx > 0.0
        && fy > 0.0
        && fx < fmax
        && fy < fmax
        && (0.5..2.0).contains(&(fx / fy))
        && (0.0..width as f64).contains(&cx)
        && (0.0..height as f64).contains(&cy)
}

/// Calibrate a camera from views of a planar target.
///
/// `object` are the board points in the board plane (metres, z = 0); each view lists the image
/// points (docs/conventions.md pixels) of the same board points in the same order. Views flagged as outliers
/// are left out of the final refinement when `opts.drop_outliers` and enough views remain; their
/// poses and errors are then computed under the final intrinsics.
pub fn calibrate(
    object: &[Point2<f64>],
    views: &[Vec<Point2<f64>>],
    width: u32,
    height: u32,
    opts: &CalibrationOptions,
) -> Result<Calibration, CalibrationError> {
    if width == 0 || height == 0 {
        return Err(CalibrationError::ImageSize { width, height });
    }
    if object.len() < 4 {
        return Err(CalibrationError::BoardTooSmall(object.len()));
    }
    for (i, v) in views.iter().enumerate() {
        if v.len() != object.len() {
            return Err(CalibrationError::PointCount {
                view: i,
                got: v.len(),
                expected: object.len(),
            });
        }
    }
    let needed = opts.min_views.max(2);
    if views.len() < needed {
        return Err(CalibrationError::TooFewViews {
            usable: views.len(),
            needed,
        });
    }
    // Steps 1–2: homographies.
    let mut hs = Vec::with_capacity(views.len());
    for (i, v) in views.iter().enumerate() {
        let h = homography_dlt(object, v).ok_or_else(|| {
            CalibrationError::Degenerate(format!(
                "view {i}: no homography (board points or image points collinear)"
            ))
        })?;
        hs.push(h);
    }
    // Step 3: closed-form intrinsics; OpenCV's centred-principal-point form as the fallback.
    let centre = ((width as f64 - 1.0) / 2.0, (height as f64 - 1.0) / 2.0);
    let k0 = closed_form_zhang(&hs, width, height)
        .filter(|k| plausible(k, width, height))
        .or_else(|| {
            closed_form_focal(&hs, centre.0, centre.1).map(|[fx, fy]| [fx, fy, centre.0, centre.1])
        })
        .filter(|k| plausible(k, width, height))
        .ok_or_else(|| {
            CalibrationError::Degenerate(
                "no closed-form intrinsics: the views need varied tilts (not all parallel to the image)"
                    .into(),
            )
        })?;
    let [mut fx0, mut fy0, cx0, cy0] = k0;
    if let Some(r) = opts.aspect_ratio {
        let f = 0.5 * (fx0 + fy0 * r);
        fx0 = f;
        fy0 = f / r;
    }
    let initial = CameraModel {
        width,
        height,
        fx: fx0,
        fy: fy0,
        cx: cx0,
        cy: cy0,
        dist: [0.0; 5],
    };
    let theta0 = theta_of(&initial, 0.0);
    // Step 4: poses, each refined alone under the closed-form camera.
    let kmat = initial.k();
    let mut poses = Vec::with_capacity(views.len());
    for (i, (h, v)) in hs.iter().zip(views).enumerate() {
        let p = pose_from_homography(&kmat, h).ok_or_else(|| {
            CalibrationError::Degenerate(format!("view {i}: no pose from its homography"))
        })?;
        poses.push(refine_pose(&theta0, object, v, p));
    }
    // Step 5: joint refinement, then outlier views out and again.
    let map = IntrinsicMap::build(opts);
    let all: Vec<usize> = (0..views.len()).collect();
    let joint = |idx: &[usize], theta: &[f64; NI], poses: &[Pose]| {
        let p = BundleProblem {
            object,
            views: idx.iter().map(|&i| views[i].as_slice()).collect(),
            map: map.clone(),
        };
        let start: Vec<Pose> = idx.iter().map(|&i| poses[i]).collect();
        let x0 = p.pack(theta, &start);
        let r = lm::minimize(&p, x0, &opts.lm);
        let th = p.theta(&r.x);
        let mut out_poses = poses.to_vec();
        for (k, &i) in idx.iter().enumerate() {
            out_poses[i] = p.unpack_pose(&r.x, k);
        }
        (r, th, out_poses)
    };
    let (mut report, mut theta, mut poses) = joint(&all, &theta0, &poses);
    if !report.cost.is_finite() {
        return Err(CalibrationError::Degenerate(
            "reprojection undefined at the closed-form start (board behind the camera?)".into(),
        ));
    }
    let view_rms = |theta: &[f64; NI], poses: &[Pose]| -> Vec<f64> {
        let cam = camera_of(theta, width, height);
        views
            .iter()
            .zip(poses)
            .map(|(v, p)| rms(&view_residuals(&cam, theta[4], p, object, v)))
            .collect()
    };
    let rms0 = view_rms(&theta, &poses);
    let threshold = (opts.outlier_factor * median(&rms0)).max(opts.outlier_min_px);
    let outlier: Vec<bool> = rms0.iter().map(|&r| r.is_nan() || r > threshold).collect();
    let mut used: Vec<bool> = vec![true; views.len()];
    let kept: Vec<usize> = all.iter().copied().filter(|&i| !outlier[i]).collect();
    if opts.drop_outliers && kept.len() < views.len() && kept.len() >= needed {
        let (r2, th2, p2) = joint(&kept, &theta, &poses);
        if r2.cost.is_finite() {
            report = r2;
            theta = th2;
            poses = p2;
            for i in 0..views.len() {
                used[i] = !outlier[i];
                if outlier[i] {
                    poses[i] = refine_pose(&theta, object, &views[i], poses[i]);
                }
            }
        }
    }
    let camera = camera_of(&theta, width, height);
    let skew = theta[4];
    if !plausible(&[camera.fx, camera.fy, camera.cx, camera.cy], width, height)
        || !camera.dist.iter().all(|d| d.is_finite())
    {
        return Err(CalibrationError::Degenerate(format!(
            "refinement ended at an implausible camera (fx {:.1}, fy {:.1}, cx {:.1}, cy {:.1})",
            camera.fx, camera.fy, camera.cx, camera.cy
        )));
    }
    let mut fits = Vec::with_capacity(views.len());
    let mut sum_sq = 0.0;
    let mut count = 0usize;
    for (i, v) in views.iter().enumerate() {
        let res = view_residuals(&camera, skew, &poses[i], object, v);
        if used[i] {
            sum_sq += res.iter().map(|e| e.norm_squared()).sum::<f64>();
            count += res.len();
        }
        fits.push(ViewFit {
            index: i,
            pose: poses[i],
            rms_px: rms(&res),
            max_px: res.iter().map(|e| e.norm()).fold(0.0, f64::max),
            residuals: res,
            outlier: outlier[i],
            used: used[i],
        });
    }
    let rms_px = (sum_sq / count.max(1) as f64).sqrt();
    // 1σ of the intrinsics from (JᵀJ)⁻¹ scaled by the residual variance (as OpenCV's stdDeviations).
    let mut intrinsics_std = [0.0; 9];
    if let Some(jtj) = &report.jtj {
        let dof = (2 * count) as f64 - jtj.nrows() as f64;
        if dof > 0.0 {
            if let Some(cov) = jtj.clone().try_inverse() {
                let s2 = report.cost / dof;
                let nf = map.cols.len();
                // θ index → reported index (skew is not reported).
                let report_idx = [0usize, 1, 2, 3, 5, 6, 7, 8, 9];
                for (out, &ti) in report_idx.iter().enumerate() {
                    let mut var = 0.0;
                    for a in 0..nf {
                        for b in 0..nf {
                            var += map.cols[a][ti] * cov[(a, b)] * map.cols[b][ti];
                        }
                    }
                    intrinsics_std[out] = (s2 * var).max(0.0).sqrt();
                }
            }
        }
    }
    Ok(Calibration {
        camera,
        skew,
        rms_px,
        views: fits,
        intrinsics_std,
        initial,
        iterations: report.iterations,
        converged: report.converged(),
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::pose::from_euler_rpy;
    use nalgebra::{Translation3, Vector3};
    use rand::{Rng, SeedableRng};

    fn truth_camera() -> CameraModel {
        CameraModel {
            dist: [-0.25, 0.08, 0.0011, -0.0006, -0.01],
            ..CameraModel::paper_default()
        }
    }

    fn board(cols: usize, rows: usize, s: f64) -> Vec<Point2<f64>> {
        (0..rows)
            .flat_map(|r| (0..cols).map(move |c| Point2::new(c as f64 * s, r as f64 * s)))
            .collect()
    }

    /// Board → camera pose with the board centre at `centre` and the given tilts.
    fn pose_at(roll: f64, pitch: f64, yaw: f64, centre: Vector3<f64>, bc: Vector3<f64>) -> Pose {
        let q = from_euler_rpy(roll, pitch, yaw);
        let t = centre - q * bc;
        Pose::from_parts(Translation3::from(t), q)
    }

    type Views = (Vec<Point2<f64>>, Vec<Vec<Point2<f64>>>, Vec<Pose>);

    /// Twenty varied views of a 10×7 board with 7 cm squares, all corners inside the image.
    fn views(cam: &CameraModel, noise_px: f64, seed: u64) -> Views {
        let obj = board(10, 7, 0.07);
        let bc = Vector3::new(4.5 * 0.07, 3.0 * 0.07, 0.0);
        let mut rng = rand::rngs::StdRng::seed_from_u64(seed);
        let mut out = Vec::new();
        let mut poses = Vec::new();
        while out.len() < 20 {
            let d = rng.gen_range(1.1..1.8);
            let c = Vector3::new(
                rng.gen_range(-0.25..0.25) * d,
                rng.gen_range(-0.25..0.25) * d,
                d,
            );
            let p = pose_at(
                rng.gen_range(-0.6..0.6),
                rng.gen_range(-0.6..0.6),
                rng.gen_range(-0.5..0.5),
                c,
                bc,
            );
            let pts: Option<Vec<Point2<f64>>> = obj
                .iter()
                .map(|b| cam.project(&(p * nalgebra::Point3::new(b.x, b.y, 0.0)).coords))
                .collect();
            let Some(pts) = pts else { continue };
            if pts
                .iter()
                .any(|q| q.x < 5.0 || q.y < 5.0 || q.x > 506.0 || q.y > 506.0)
            {
                continue;
            }
            let pts = pts
                .into_iter()
                .map(|q| {
                    let n: f64 = rng.gen_range(-1.0..1.0);
                    let m: f64 = rng.gen_range(-1.0..1.0);
                    // Uniform on [−√3σ, √3σ] has standard deviation σ.
                    Point2::new(
                        q.x + n * noise_px * 3f64.sqrt(),
                        q.y + m * noise_px * 3f64.sqrt(),
                    )
                })
                .collect();
            out.push(pts);
            poses.push(p);
        }
        (obj, out, poses)
    }

    #[test]
    fn exact_views_give_the_exact_camera_and_poses() {
        let cam = truth_camera();
        let (obj, v, poses) = views(&cam, 0.0, 1);
        let c = calibrate(&obj, &v, 512, 512, &CalibrationOptions::default()).unwrap();
        let k = c.camera;
        for (e, t) in [
            (k.fx, cam.fx),
            (k.fy, cam.fy),
            (k.cx, cam.cx),
            (k.cy, cam.cy),
        ] {
            assert!((e - t).abs() < 1e-6, "{e} vs {t}");
        }
        for i in 0..5 {
            assert!((k.dist[i] - cam.dist[i]).abs() < 1e-7, "{:?}", k.dist);
        }
        assert!(c.rms_px < 1e-6, "rms {}", c.rms_px);
        for (f, p) in c.views.iter().zip(&poses) {
            assert!((f.pose.translation.vector - p.translation.vector).norm() < 1e-8);
            assert!(f.pose.rotation.angle_to(&p.rotation) < 1e-8);
            assert!(f.used && !f.outlier);
        }
        // The closed form (no distortion) starts within a few percent.
        assert!((c.initial.fx / cam.fx - 1.0).abs() < 0.1, "{:?}", c.initial);
    }

    #[test]
    fn noisy_views_stay_within_the_issue_targets() {
        let cam = truth_camera();
        let (obj, v, _) = views(&cam, 0.1, 2);
        let c = calibrate(&obj, &v, 512, 512, &CalibrationOptions::default()).unwrap();
        let k = c.camera;
        for (e, t) in [
            (k.fx, cam.fx),
            (k.fy, cam.fy),
            (k.cx, cam.cx),
            (k.cy, cam.cy),
        ] {
            assert!((e / t - 1.0).abs() < 0.002, "{e} vs {t}");
        }
        // RMS ≈ σ·√2·√(1 − params/observations) for 2-D errors of σ per axis.
        assert!(c.rms_px > 0.11 && c.rms_px < 0.16, "rms {}", c.rms_px);
        // The reported 1σ are of the size of the actual errors.
        assert!(
            c.intrinsics_std[0] > 0.01 && c.intrinsics_std[0] < 1.0,
            "{:?}",
            c.intrinsics_std
        );
        assert!((k.fx - cam.fx).abs() < 4.0 * c.intrinsics_std[0]);
    }

    #[test]
    fn an_outlier_view_is_flagged_and_left_out() {
        let cam = truth_camera();
        let (obj, mut v, _) = views(&cam, 0.05, 3);
        // Swap two corners of view 7: a mis-ordered detection.
        v[7].swap(10, 11);
        let c = calibrate(&obj, &v, 512, 512, &CalibrationOptions::default()).unwrap();
        assert!(
            c.views[7].outlier && !c.views[7].used,
            "{:?}",
            c.views[7].rms_px
        );
        assert_eq!(c.views.iter().filter(|f| f.outlier).count(), 1);
        assert_eq!(c.views_used(), 19);
        assert!((c.camera.fx / cam.fx - 1.0).abs() < 0.001);
        assert!(c.rms_px < 0.1);
        // Without dropping, the same view is flagged but the fit is worse.
        let keep = CalibrationOptions {
            drop_outliers: false,
            ..Default::default()
        };
        let c2 = calibrate(&obj, &v, 512, 512, &keep).unwrap();
        assert!(c2.views[7].outlier && c2.views[7].used);
        assert!(c2.rms_px > 2.0 * c.rms_px);
    }

    #[test]
    fn fixed_parameters_stay_fixed() {
        let mut cam = truth_camera();
        cam.dist[4] = 0.0;
        cam.dist[2] = 0.0;
        cam.dist[3] = 0.0;
        cam.fy = cam.fx;
        let (obj, v, _) = views(&cam, 0.05, 4);
        let opts = CalibrationOptions {
            fix_k3: true,
            zero_tangential: true,
            aspect_ratio: Some(1.0),
            ..Default::default()
        };
        let c = calibrate(&obj, &v, 512, 512, &opts).unwrap();
        assert_eq!(c.camera.dist[4], 0.0);
        assert_eq!(c.camera.dist[2], 0.0);
        assert_eq!(c.camera.dist[3], 0.0);
        assert!((c.camera.fx - c.camera.fy).abs() < 1e-9);
        assert!((c.camera.fx / cam.fx - 1.0).abs() < 0.001);
        assert_eq!(c.intrinsics_std[8], 0.0);
    }

    #[test]
    fn skew_is_estimated_when_asked() {
        let cam = truth_camera();
        let (obj, v, _) = views(&cam, 0.0, 5);
        let opts = CalibrationOptions {
            estimate_skew: true,
            ..Default::default()
        };
        let c = calibrate(&obj, &v, 512, 512, &opts).unwrap();
        assert!(c.skew.abs() < 1e-5, "skew {}", c.skew);
        assert!((c.camera.fx - cam.fx).abs() < 1e-5);
    }

    #[test]
    fn too_few_views_and_bad_input_are_errors() {
        let cam = truth_camera();
        let (obj, v, _) = views(&cam, 0.0, 6);
        let e = calibrate(&obj, &v[..2], 512, 512, &CalibrationOptions::default()).unwrap_err();
        assert_eq!(
            e,
            CalibrationError::TooFewViews {
                usable: 2,
                needed: 3
            }
        );
        let mut short = v.clone();
        short[1].pop();
        let e = calibrate(&obj, &short, 512, 512, &CalibrationOptions::default()).unwrap_err();
        assert!(
            matches!(e, CalibrationError::PointCount { view: 1, .. }),
            "{e}"
        );
        // All views identical and fronto-parallel: no closed form.
        let flat = pose_at(
            0.0,
            0.0,
            0.0,
            Vector3::new(0.0, 0.0, 1.5),
            Vector3::new(0.315, 0.21, 0.0),
        );
        let pts: Vec<Point2<f64>> = obj
            .iter()
            .map(|b| {
                cam.without_distortion()
                    .project(&(flat * nalgebra::Point3::new(b.x, b.y, 0.0)).coords)
                    .unwrap()
            })
            .collect();
        let same = vec![pts; 5];
        let e = calibrate(&obj, &same, 512, 512, &CalibrationOptions::default());
        assert!(
            matches!(e, Err(CalibrationError::Degenerate(_))),
            "{:?}",
            e.map(|c| c.camera)
        );
    }
}
