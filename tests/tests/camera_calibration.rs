//! Camera calibration end to end (issue 6): synthetic chessboard views through a known distorted
//! camera → `calibrate_run` → intrinsics against the truth, and against OpenCV's
//! `calibrateCamera` on the very same images (tests/peers/opencv_calibrate.py).
//! Needs python3 with opencv-python-headless and numpy (`bash scripts/setup.sh --python`).

use crhf_calibration::calibrate_camera::{
    calibrate_run, covered_radius_px, undistortion_difference_within_px, FrameStatus,
};
use crhf_estimator::camera::CameraModel;
use crhf_estimator::chessboard::BoardRejection;
use crhf_estimator::zhang::CalibrationOptions;
use crhf_runs::synth_camera::{write_camera_calibration_run, CameraSynthOptions};
use crhf_tests::{python, require_python};
use std::path::Path;
use std::process::Command;

/// OpenCV's intrinsics and RMS on the run, from the peer script's JSON line.
fn opencv(run: &Path) -> (CameraModel, f64) {
    let script = Path::new(env!("CARGO_MANIFEST_DIR")).join("peers/opencv_calibrate.py");
    let out = Command::new(python())
        .arg(script)
        .arg(run)
        .output()
        .expect("run the OpenCV peer");
    let text = String::from_utf8_lossy(&out.stdout);
    assert!(
        out.status.success(),
        "OpenCV peer failed: {text} {}",
        String::from_utf8_lossy(&out.stderr)
    );
    let field = |name: &str| -> f64 {
        let key = format!("\"{name}\": ");
        let at = text
            .find(&key)
            .unwrap_or_else(|| panic!("{name} in {text}"))
            + key.len();
        text[at..]
            .split([',', '}'])
            .next()
            .unwrap()
            .trim()
            .parse()
            .unwrap()
    };
    let dist_at = text.find("\"dist\": [").unwrap() + 9;
    let d: Vec<f64> = text[dist_at..]
        .split(']')
        .next()
        .unwrap()
        .split(',')
        .map(|v| v.trim().parse().unwrap())
        .collect();
    let mut cam = CameraModel::paper_default();
    cam.fx = field("fx");
    cam.fy = field("fy");
    cam.cx = field("cx");
    cam.cy = field("cy");
    cam.dist = [d[0], d[1], d[2], d[3], d[4]];
    (cam, field("rms"))
}

fn rel_err(a: &CameraModel, t: &CameraModel) -> [f64; 4] {
    [
        ((a.fx - t.fx) / t.fx).abs(),
        ((a.fy - t.fy) / t.fy).abs(),
        ((a.cx - t.cx) / t.cx).abs(),
        ((a.cy - t.cy) / t.cy).abs(),
    ]
}

#[test]
fn calibration_recovers_the_true_camera() {
    let dir = tempfile::tempdir().unwrap();
    let run = dir.path().join("cc");
    let opts = CameraSynthOptions::default();
    let truth = opts.camera;
    write_camera_calibration_run(&run, 11, &opts).unwrap();
    let o = calibrate_run(&run, &CalibrationOptions::default()).unwrap();

    // The two planted bad views are rejected, each with its reason; the rest are used.
    let rejected: Vec<&BoardRejection> = o
        .frames
        .iter()
        .filter_map(|f| match &f.status {
            FrameStatus::Rejected(r) => Some(r),
            _ => None,
        })
        .collect();
    assert_eq!(rejected.len(), 2, "{rejected:?}");
    assert!(
        rejected.iter().any(|r| r.to_string().contains("not found")),
        "{rejected:?}"
    );
    assert!(
        rejected
            .iter()
            .any(|r| r.to_string().contains("incomplete")),
        "{rejected:?}"
    );
    let used = o.calibration.views.iter().filter(|v| v.used).count();
    assert!(used >= opts.views - 1, "{used} views used");

    // Against the truth: 0.2 % on fx fy cx cy, 0.1 px of undistortion where the views reach.
    let cam = &o.calibration.camera;
    let ours = rel_err(cam, &truth);
    assert!(ours.iter().all(|e| *e < 0.002), "{ours:?}");
    let r = covered_radius_px(&o, &truth);
    assert!(r > 250.0, "views reach only {r} px from the centre");
    let ud = undistortion_difference_within_px(cam, &truth, r);
    assert!(ud < 0.1, "undistortion differs by {ud} px within {r} px");
}

/// The same run calibrated by OpenCV (tests/peers/opencv_calibrate.py): ours is as good.
#[test]
#[cfg_attr(
    crhf_skip_py,
    ignore = "CRHF_SKIP_PY=1 at build time: needs python3 with cv2, numpy"
)]
fn calibration_matches_opencv() {
    require_python("calibration_matches_opencv", "cv2, numpy");
    let dir = tempfile::tempdir().unwrap();
    let run = dir.path().join("cc");
    let opts = CameraSynthOptions::default();
    let truth = opts.camera;
    write_camera_calibration_run(&run, 11, &opts).unwrap();
    let o = calibrate_run(&run, &CalibrationOptions::default()).unwrap();

    let cam = &o.calibration.camera;
    let ours = rel_err(cam, &truth);
    let (cv, cv_rms) = opencv(&run);
    let theirs = rel_err(&cv, &truth);
    println!(
        "ours: rms {:.4} px, |err| fx fy cx cy {:?}; OpenCV: rms {cv_rms:.4} px, {theirs:?}",
        o.calibration.rms_px, ours
    );
    assert!(
        o.calibration.rms_px <= 1.1 * cv_rms,
        "RMS {} vs OpenCV {cv_rms}",
        o.calibration.rms_px
    );
    for k in 0..4 {
        assert!(
            ours[k] <= theirs[k] + 0.001,
            "parameter {k}: {} vs OpenCV {}",
            ours[k],
            theirs[k]
        );
    }
}

#[test]
fn too_few_views_is_a_clear_error() {
    let dir = tempfile::tempdir().unwrap();
    let run = dir.path().join("cc");
    let opts = CameraSynthOptions {
        views: 2,
        ..Default::default()
    };
    write_camera_calibration_run(&run, 3, &opts).unwrap();
    let e = calibrate_run(&run, &CalibrationOptions::default()).unwrap_err();
    let msg = format!("{e:#}");
    // Names the file, how many views are usable and needed, and why the others were rejected.
    assert!(
        msg.contains("frames.csv") && msg.contains("only 2 of 4"),
        "{msg}"
    );
    assert!(
        msg.contains("at least 3") && msg.contains("board not found"),
        "{msg}"
    );
}
