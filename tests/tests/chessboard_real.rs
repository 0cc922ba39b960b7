//! The chessboard detector and camera calibration on real photographs (issue 17, part 3):
//! OpenCV's own calibration samples (640×480) and Udacity's `camera_cal` (1280×720), a 9×6 board
//! with strong radial distortion in both (tests/fixtures/chessboard-real/), judged against OpenCV
//! on the same images (tests/peers/opencv_chessboard_real.py):
//! - every view either of OpenCV's finders (`findChessboardCorners`, `findChessboardCornersSB`)
//!   finds is detected by ours;
//! - each of our corners is one of OpenCV's (one-to-one, within a fraction of a square): no row
//!   invented past the board's edge or on the background;
//! - on the views both OpenCV finders use, fx and fy agree within 0.4 %, cx and cy within 2 px
//!   with OpenCV's calibration from the finder whose corners fit better (lower RMS), and with the
//!   other's within that plus the two finders' own spread;
//! - OpenCV's `calibrateCamera` on our corners gives our calibration (the corners differ, not the
//!   calibration);
//! - views short of the image's corners, whose five-coefficient fit folds the lens over, are
//!   fitted again with k3 = 0 and still agree with OpenCV.
//!
//! And on synthetic renders made like these photographs (same size, board, focal length and
//! distortion; blur, noise, uneven light), where the true corners are known: ours are nearer the
//! truth than either OpenCV finder's, and SB's calibration is the farthest from the true camera.
//!
//! Needs python3 with opencv-python-headless and numpy (`bash scripts/setup.sh --python`).

use crhf_calibration::calibrate_camera::{calibrate_run, FrameStatus};
use crhf_estimator::camera::CameraModel;
use crhf_estimator::chessboard::board_points;
use crhf_estimator::zhang::{calibrate, CalibrationOptions};
use crhf_hw_mocks::chessboard::Chessboard;
use crhf_runs::synth_camera::{
    plan_views, write_camera_calibration_run, CameraSynthOptions, PlannedView,
};
use crhf_tests::{peer_script, python, require_python};
use nalgebra::{Point2, Point3};
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::process::Command;

fn fixture(name: &str) -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("fixtures/chessboard-real")
        .join(name)
}

/// OpenCV's corners per frame: (classic findChessboardCorners + cornerSubPix, SB).
type Corners = BTreeMap<u64, Vec<Point2<f64>>>;

fn peer(run: &Path, extra: &[&str]) -> String {
    peer_with_input(run, extra, "")
}

/// The peer with `input` on its stdin.
fn peer_with_input(run: &Path, extra: &[&str], input: &str) -> String {
    use std::io::Write;
    use std::process::Stdio;
    let mut child = Command::new(python())
        .arg(peer_script("opencv_chessboard_real.py"))
        .arg(run)
        .args(extra)
        .stdin(Stdio::piped())
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .expect("run the OpenCV peer");
    child
        .stdin
        .take()
        .unwrap()
        .write_all(input.as_bytes())
        .unwrap();
    let out = child.wait_with_output().expect("OpenCV peer output");
    let text = String::from_utf8_lossy(&out.stdout).into_owned();
    assert!(
        out.status.success(),
        "OpenCV peer failed: {text} {}",
        String::from_utf8_lossy(&out.stderr)
    );
    text
}

fn opencv_corners(run: &Path) -> (Corners, Corners) {
    let (mut classic, mut sb) = (Corners::new(), Corners::new());
    for line in peer(run, &[]).lines() {
        let mut f = line.split_whitespace();
        let kind = f.next().unwrap();
        let frame: u64 = f.next().unwrap().parse().unwrap();
        let v: Vec<f64> = f.map(|s| s.parse().unwrap()).collect();
        let pts = v.chunks(2).map(|c| Point2::new(c[0], c[1])).collect();
        match kind {
            "classic" => classic.insert(frame, pts),
            "sb" => sb.insert(frame, pts),
            other => panic!("peer line {other}"),
        };
    }
    (classic, sb)
}

/// The six numbers after `kind` in the peer's output: (views, rms, fx, fy, cx, cy).
fn calib_line(text: &str, kind: &str) -> [f64; 6] {
    let line = text
        .lines()
        .find_map(|l| l.strip_prefix(kind))
        .unwrap_or_else(|| panic!("no {kind} in {text}"));
    let v: Vec<f64> = line
        .split_whitespace()
        .map(|s| s.parse().unwrap())
        .collect();
    [v[0], v[1], v[2], v[3], v[4], v[5]]
}

/// (views, rms, fx, fy, cx, cy) of OpenCV's calibrations on `frames`: from SB corners, and
/// from the classic finder's.
fn opencv_calibrations(run: &Path, frames: &[u64]) -> ([f64; 6], [f64; 6]) {
    let list: Vec<String> = frames.iter().map(|f| f.to_string()).collect();
    let text = peer(run, &["--calibrate", &list.join(",")]);
    (
        calib_line(&text, "calib "),
        calib_line(&text, "calib_classic "),
    )
}

/// OpenCV's `calibrateCamera` on our corners: (views, rms, fx, fy, cx, cy).
fn opencv_on_corners(run: &Path, frames: &[u64], corners: &[Vec<Point2<f64>>]) -> [f64; 6] {
    let mut input = String::new();
    for (f, view) in frames.iter().zip(corners) {
        input.push_str(&f.to_string());
        for p in view {
            input.push_str(&format!(" {:.5} {:.5}", p.x, p.y));
        }
        input.push('\n');
    }
    calib_line(
        &peer_with_input(run, &["--calibrate-given"], &input),
        "calib_given ",
    )
}

/// Match our corners to OpenCV's one-to-one by nearest neighbour: (median, max) distance, px,
/// or `None` when two of ours share a nearest OpenCV corner (a row displaced or invented).
fn agreement(ours: &[Point2<f64>], theirs: &[Point2<f64>]) -> Option<(f64, f64)> {
    let mut taken = vec![false; theirs.len()];
    let mut d = Vec::with_capacity(ours.len());
    for p in ours {
        let (k, dist) = theirs
            .iter()
            .enumerate()
            .map(|(k, q)| (k, (p - q).norm()))
            .min_by(|a, b| a.1.total_cmp(&b.1))?;
        if std::mem::replace(&mut taken[k], true) {
            return None;
        }
        d.push(dist);
    }
    d.sort_by(|a, b| a.total_cmp(b));
    Some((d[d.len() / 2], *d.last()?))
}

/// One photograph set against OpenCV: detection, corner agreement and intrinsics.
fn check(name: &str, run: &Path) {
    require_python("real chessboard photographs vs OpenCV", "cv2, numpy");
    let o = calibrate_run(run, &CalibrationOptions::default()).unwrap();
    let (classic, sb) = opencv_corners(run);
    assert!(
        classic.len().max(sb.len()) >= 12,
        "OpenCV found only {} / {}",
        classic.len(),
        sb.len()
    );

    // Every view either OpenCV finder finds, ours finds, and each of our corners is one of
    // OpenCV's.
    let mut common = Vec::new();
    let mut common_corners = Vec::new();
    for f in &o.frames {
        let Some(reference) = sb.get(&f.frame).or(classic.get(&f.frame)) else {
            continue;
        };
        let FrameStatus::Detected { view } = f.status else {
            panic!(
                "{name} frame {} ({}): OpenCV finds the board, ours: {:?}",
                f.frame, f.file, f.status
            );
        };
        let ours = &o.corners[view];
        assert_eq!(ours.len(), reference.len(), "frame {}", f.frame);
        // A square is 25–60 px here: a displaced or invented row would be ≥ 20 px off.
        let (median, max) = agreement(ours, reference).unwrap_or_else(|| {
            panic!(
                "{name} frame {}: corners not one-to-one with OpenCV's",
                f.frame
            )
        });
        println!(
            "{name} frame {}: vs OpenCV median {median:.3} px, max {max:.3} px",
            f.frame
        );
        assert!(
            median < 0.35 && max < 6.0,
            "{name} frame {}: median {median} max {max}",
            f.frame
        );
        if sb.contains_key(&f.frame)
            && classic.contains_key(&f.frame)
            && !o.calibration.views[view].outlier
        {
            common.push(f.frame);
            common_corners.push(ours.clone());
        }
    }
    assert!(
        common.len() >= 9,
        "{name}: only {} views in common",
        common.len()
    );

    // Intrinsics on the views both use.
    let object = board_points(
        o.board.cols as usize,
        o.board.rows as usize,
        o.board.square_m,
    );
    let ours = calibrate(
        &object,
        &common_corners,
        o.calibration.camera.width,
        o.calibration.camera.height,
        &CalibrationOptions::default(),
    )
    .unwrap()
    .camera;
    let (sb_cal, classic_cal) = opencv_calibrations(run, &common);
    // (fx, fy relative; cx, cy px) of `a` against `b`, both (views, rms, fx, fy, cx, cy).
    let diff = |a: [f64; 6], b: [f64; 6]| -> [f64; 4] {
        [
            (a[2] - b[2]) / b[2],
            (a[3] - b[3]) / b[3],
            a[4] - b[4],
            a[5] - b[5],
        ]
    };
    let ours_line = [0.0, 0.0, ours.fx, ours.fy, ours.cx, ours.cy];
    let show = |label: &str, [views, rms, fx, fy, cx, cy]: [f64; 6]| -> [f64; 4] {
        assert_eq!(views as usize, common.len());
        let d = diff(ours_line, [views, rms, fx, fy, cx, cy]);
        println!(
            "{name}, {} views: ours fx {:.2} fy {:.2} cx {:.2} cy {:.2}; OpenCV {label} (rms {rms:.3}) \
             fx {fx:.2} fy {fy:.2} cx {cx:.2} cy {cy:.2}: fx {:+.3} % fy {:+.3} % cx {:+.2} px cy {:+.2} px",
            common.len(),
            ours.fx,
            ours.fy,
            ours.cx,
            ours.cy,
            100.0 * d[0],
            100.0 * d[1],
            d[2],
            d[3]
        );
        d
    };
    let sb_d = show("SB", sb_cal);
    let classic_d = show("classic", classic_cal);
    // OpenCV's calibrateCamera on our corners is our calibration: what separates ours from
    // OpenCV's is the corners, not the calibration (same model k1 k2 p1 p2 k3, no skew, same
    // optimum).
    let on_ours = opencv_on_corners(run, &common, &common_corners);
    let same = show("calibrateCamera on our corners", on_ours);
    assert!(
        same[0].abs() < 2e-4 && same[1].abs() < 2e-4 && same[2].abs() < 0.1 && same[3].abs() < 0.1,
        "{name}: OpenCV's calibration of our corners differs from ours: {same:?}"
    );
    // The bar (0.4 %, 2 px) holds against OpenCV's most accurate corners on these
    // photographs: the finder whose corners fit the lens model better (the lower RMS). On
    // OpenCV's own samples that is the classic finder: SB's corners sit up to ~0.2 px inward of
    // ours and the classic finder's 200–300 px from the image centre and fit worse (RMS 0.25
    // px against 0.19–0.21 classic and 0.16–0.18 ours), and on renders like those photographs,
    // where the truth is known, SB's corners are 0.2–0.35 px off and its fx 1–2 % off
    // (`sb_is_farther_from_the_truth_on_renders_like_these_photographs`). On Udacity's it is SB
    // (RMS 0.83 against the classic finder's 1.10). Against the other finder: that bar plus
    // the two OpenCV finders' own spread.
    let (best, best_d, other, other_d, spread) = if sb_cal[1] < classic_cal[1] {
        ("SB", sb_d, "classic", classic_d, diff(classic_cal, sb_cal))
    } else {
        ("classic", classic_d, "SB", sb_d, diff(sb_cal, classic_cal))
    };
    let bar = [0.004, 0.004, 2.0, 2.0];
    for (k, what) in ["fx", "fy", "cx", "cy"].iter().enumerate() {
        assert!(
            best_d[k].abs() < bar[k],
            "{name}: {what} {} vs OpenCV {best} (the better fit), bar {}",
            best_d[k],
            bar[k]
        );
        assert!(
            other_d[k].abs() < bar[k] + spread[k].abs(),
            "{name}: {what} {} vs OpenCV {other}, bar {} + the finders' spread {}",
            other_d[k],
            bar[k],
            spread[k]
        );
    }
}

#[test]
#[cfg_attr(
    crhf_skip_py,
    ignore = "CRHF_SKIP_PY=1 at build time: needs python3 with cv2, numpy"
)]
fn left_camera_photographs_match_opencv() {
    check("left", &fixture("left"));
}

#[test]
#[cfg_attr(
    crhf_skip_py,
    ignore = "CRHF_SKIP_PY=1 at build time: needs python3 with cv2, numpy"
)]
fn right_camera_photographs_match_opencv() {
    check("right", &fixture("right"));
}

/// A run directory of Udacity's 1280×720 photographs (tests/fixtures/chessboard-real/udacity,
/// kept as the published JPEGs), less the frames in `drop`.
fn udacity_run(dir: &Path, drop: &[u64]) -> PathBuf {
    require_python("real chessboard photographs vs OpenCV", "cv2, numpy");
    let run = dir.join("udacity");
    let list: Vec<String> = drop.iter().map(|f| f.to_string()).collect();
    peer(
        &fixture("udacity"),
        &[
            "--make-run",
            run.to_str().unwrap(),
            "--drop",
            &list.join(","),
        ],
    );
    run
}

#[test]
#[cfg_attr(
    crhf_skip_py,
    ignore = "CRHF_SKIP_PY=1 at build time: needs python3 with cv2, numpy"
)]
fn udacity_photographs_at_1280x720_match_opencv() {
    let dir = tempfile::tempdir().unwrap();
    check("udacity", &udacity_run(dir.path(), &[]));
}

/// Views that stop short of the image's corners (Udacity's set without calibration7 and
/// calibration15) leave k3 free, and the five-coefficient fit bends the radial map back before
/// the corners, as OpenCV's own does on these views (k3 −0.30): camera.toml would refuse it, so
/// the calibration is fitted again with k3 = 0 and said so, and still lands within the issue's
/// bar of OpenCV's five-coefficient calibration from SB's corners on the same views.
#[test]
#[cfg_attr(
    crhf_skip_py,
    ignore = "CRHF_SKIP_PY=1 at build time: needs python3 with cv2, numpy"
)]
fn views_short_of_the_corners_are_fitted_again_with_k3_fixed() {
    let dir = tempfile::tempdir().unwrap();
    let run = udacity_run(dir.path(), &[6, 14]);
    let o = calibrate_run(&run, &CalibrationOptions::default()).unwrap();
    let refit = o
        .k3_refit
        .as_ref()
        .expect("the five-coefficient fit on these views folds the image over");
    assert!(
        refit.full.validate().is_err(),
        "the fit set aside validates"
    );
    assert!(refit.reason.contains("fold"), "{}", refit.reason);
    let cam = &o.calibration.camera;
    cam.validate().unwrap();
    assert_eq!(cam.dist[4], 0.0);
    assert!(
        o.calibration.rms_px < 1.01 * refit.full_rms_px,
        "k3 = 0 costs RMS {} against {}",
        o.calibration.rms_px,
        refit.full_rms_px
    );
    let report = crhf_calibration::calibrate_camera::report_text(&o);
    assert!(report.contains("k3 fixed at 0"), "{report}");
    let used: Vec<u64> = o
        .frames
        .iter()
        .filter_map(|f| match f.status {
            FrameStatus::Detected { view } if o.calibration.views[view].used => Some(f.frame),
            _ => None,
        })
        .collect();
    assert_eq!(used.len(), 16, "views used: {used:?}");
    let list: Vec<String> = used.iter().map(|f| f.to_string()).collect();
    let [views, rms, fx, fy, cx, cy] =
        calib_line(&peer(&run, &["--calibrate", &list.join(",")]), "calib ");
    println!(
        "k3 = 0: fx {:.2} fy {:.2} cx {:.2} cy {:.2} (RMS {:.3}, five-coefficient {:.3}); OpenCV SB, \
         {views} views, RMS {rms:.3}: fx {fx:.2} fy {fy:.2} cx {cx:.2} cy {cy:.2}",
        cam.fx, cam.fy, cam.cx, cam.cy, o.calibration.rms_px, refit.full_rms_px
    );
    assert!(((cam.fx - fx) / fx).abs() < 0.004, "fx {} vs {fx}", cam.fx);
    assert!(((cam.fy - fy) / fy).abs() < 0.004, "fy {} vs {fy}", cam.fy);
    assert!((cam.cx - cx).abs() < 2.0, "cx {} vs {cx}", cam.cx);
    assert!((cam.cy - cy).abs() < 2.0, "cy {} vs {cy}", cam.cy);
}

/// RMS distance, px, between corresponding corners.
fn rms_px(a: &[Point2<f64>], b: &[Point2<f64>]) -> f64 {
    (a.iter()
        .zip(b)
        .map(|(p, q)| (p - q).norm_squared())
        .sum::<f64>()
        / a.len() as f64)
        .sqrt()
}

/// `corners` reordered to follow `truth` (each true corner's nearest), or `None` when that is not
/// one-to-one.
fn follow(truth: &[Point2<f64>], corners: &[Point2<f64>]) -> Option<Vec<Point2<f64>>> {
    let mut taken = vec![false; corners.len()];
    truth
        .iter()
        .map(|t| {
            let (k, q) = corners
                .iter()
                .enumerate()
                .min_by(|a, b| (a.1 - t).norm().total_cmp(&(b.1 - t).norm()))?;
            (!std::mem::replace(&mut taken[k], true)).then_some(*q)
        })
        .collect()
}

/// Renders like the photographs (640×480, 9×6 board, fx 535, k1 −0.29, blur σ 1.5 px, noise,
/// uneven gain and light), where the truth is known: is SB the better reference?
#[test]
#[cfg_attr(
    crhf_skip_py,
    ignore = "CRHF_SKIP_PY=1 at build time: needs python3 with cv2, numpy"
)]
fn sb_is_farther_from_the_truth_on_renders_like_these_photographs() {
    require_python("SB against the truth on renders", "cv2, numpy");
    let cam = CameraModel {
        width: 640,
        height: 480,
        fx: 535.0,
        fy: 535.0,
        cx: 330.0,
        cy: 240.0,
        dist: [-0.29, 0.11, 0.0, 0.0, -0.02],
    };
    let opts = CameraSynthOptions {
        camera: cam,
        views: 14,
        cols: 9,
        rows: 6,
        square_m: 0.07,
        noise_sigma: 1.5,
        blur_sigma_px: 1.5,
        bad_views: false,
        ..Default::default()
    };
    let dir = tempfile::tempdir().unwrap();
    let run = dir.path().join("like-real");
    let seed = 5;
    write_camera_calibration_run(&run, seed, &opts).unwrap();
    let plan = plan_views(seed, &opts).unwrap();
    let board = Chessboard::new(9, 6, 0.07, 0.035).unwrap();
    let truth_of = |frame: u64| -> Vec<Point2<f64>> {
        let PlannedView::Board(pose) = plan[frame as usize] else {
            panic!("frame {frame} has no board")
        };
        board
            .inner_corners()
            .iter()
            .map(|b| {
                cam.project(&(pose * Point3::new(b.x, b.y, 0.0)).coords)
                    .unwrap()
            })
            .collect()
    };
    let o = calibrate_run(&run, &CalibrationOptions::default()).unwrap();
    let (classic, sb) = opencv_corners(&run);

    // Views all three find; each finder's corners put in the truth's order.
    let (mut frames, mut truths) = (Vec::new(), Vec::new());
    let (mut ours_v, mut sb_v, mut classic_v) = (Vec::new(), Vec::new(), Vec::new());
    for f in &o.frames {
        let FrameStatus::Detected { view } = f.status else {
            continue;
        };
        let (Some(s), Some(c)) = (sb.get(&f.frame), classic.get(&f.frame)) else {
            continue;
        };
        let t = truth_of(f.frame);
        ours_v.push(follow(&t, &o.corners[view]).expect("ours one-to-one with the truth"));
        sb_v.push(follow(&t, s).expect("SB one-to-one with the truth"));
        classic_v.push(follow(&t, c).expect("classic one-to-one with the truth"));
        frames.push(f.frame);
        truths.push(t);
    }
    assert!(frames.len() >= 10, "only {} views in common", frames.len());
    let flat = |v: &[Vec<Point2<f64>>]| -> Vec<Point2<f64>> { v.concat() };
    let t = flat(&truths);
    let (e_ours, e_sb, e_classic) = (
        rms_px(&flat(&ours_v), &t),
        rms_px(&flat(&sb_v), &t),
        rms_px(&flat(&classic_v), &t),
    );
    // Calibrations by OpenCV's calibrateCamera from each set of corners, against the truth.
    let fx_err = |v: &[Vec<Point2<f64>>]| -> f64 {
        let [_, _, fx, fy, _, _] = opencv_on_corners(&run, &frames, v);
        ((fx - cam.fx) / cam.fx)
            .abs()
            .max(((fy - cam.fy) / cam.fy).abs())
    };
    let (f_ours, f_sb, f_classic) = (fx_err(&ours_v), fx_err(&sb_v), fx_err(&classic_v));
    println!(
        "renders like the photographs, {} views: corner RMS vs truth ours {e_ours:.4} px, \
         classic {e_classic:.4} px, SB {e_sb:.4} px; calibrated |fx, fy error| ours {:.3} %, \
         classic {:.3} %, SB {:.3} %",
        frames.len(),
        100.0 * f_ours,
        100.0 * f_classic,
        100.0 * f_sb
    );
    assert!(e_ours < 0.03, "our corners {e_ours} px from the truth");
    assert!(
        e_ours < e_classic && 3.0 * e_ours < e_sb,
        "ours {e_ours}, classic {e_classic}, SB {e_sb}"
    );
    assert!(f_ours < 0.001, "our corners calibrate fx, fy {f_ours} off");
    assert!(
        f_sb > 0.004 && f_sb > f_classic,
        "SB {f_sb}, classic {f_classic}"
    );
}
