//! The chessboard detector and camera calibration on real photographs (issue 17, part 3):
//! OpenCV's own calibration samples (tests/fixtures/chessboard-real/, 640×480, a 9×6 board,
//! strong radial distortion), judged against OpenCV on the same images
//! (tests/peers/opencv_chessboard_real.py):
//! - every view OpenCV's `findChessboardCorners` finds is detected by ours;
//! - each of our corners is one of OpenCV's (one-to-one, within a fraction of a square): no row
//!   invented past the board's edge or on the background;
//! - on the views both calibrations use, fx and fy agree with OpenCV's calibration from its
//!   classic corners within 0.4 %, cx and cy within 2 px, and with its calibration from
//!   `findChessboardCornersSB` within the spread of OpenCV's own two finders (1 %, 3 px);
//! - OpenCV's `calibrateCamera` on our corners gives our calibration (the corners differ, not the
//!   calibration).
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

fn check(name: &str) {
    require_python("real chessboard photographs vs OpenCV", "cv2, numpy");
    let run = fixture(name);
    let o = calibrate_run(&run, &CalibrationOptions::default()).unwrap();
    let (classic, sb) = opencv_corners(&run);
    assert!(classic.len() >= 12, "OpenCV found only {}", classic.len());

    // Every view OpenCV finds, ours finds, and each of our corners is one of OpenCV's.
    let mut common = Vec::new();
    let mut common_corners = Vec::new();
    for f in &o.frames {
        let Some(cv) = classic.get(&f.frame) else {
            continue;
        };
        let FrameStatus::Detected { view } = f.status else {
            panic!(
                "{name} frame {} ({}): OpenCV finds the board, ours: {:?}",
                f.frame, f.file, f.status
            );
        };
        let ours = &o.corners[view];
        assert_eq!(ours.len(), cv.len(), "frame {}", f.frame);
        // A square is 25–60 px here: a displaced or invented row would be ≥ 20 px off.
        let reference = sb.get(&f.frame).unwrap_or(cv);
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
        if sb.contains_key(&f.frame) && !o.calibration.views[view].outlier {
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
        640,
        480,
        &CalibrationOptions::default(),
    )
    .unwrap()
    .camera;
    let (sb_cal, classic_cal) = opencv_calibrations(&run, &common);
    // (fx, fy relative; cx, cy px) of ours against one of OpenCV's calibrations.
    let diff = |label: &str, [views, rms, fx, fy, cx, cy]: [f64; 6]| -> [f64; 4] {
        assert_eq!(views as usize, common.len());
        let d = [
            (ours.fx - fx) / fx,
            (ours.fy - fy) / fy,
            ours.cx - cx,
            ours.cy - cy,
        ];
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
    let sb_d = diff("SB", sb_cal);
    let classic_d = diff("classic", classic_cal);
    // OpenCV's calibrateCamera on our corners is our calibration: what separates ours from SB's
    // is the corners, not the calibration (same model k1 k2 p1 p2 k3, no skew, same optimum).
    let on_ours = opencv_on_corners(&run, &common, &common_corners);
    let same = diff("calibrateCamera on our corners", on_ours);
    assert!(
        same[0].abs() < 2e-4 && same[1].abs() < 2e-4 && same[2].abs() < 0.1 && same[3].abs() < 0.1,
        "{name}: OpenCV's calibration of our corners differs from ours: {same:?}"
    );
    // The bar against the classic finder is the (0.4 %, 2 px). Against SB it is the
    // spread of OpenCV's own two finders (right: 0.76 % in fx, 2.5 px in cx; left: 1.5 px in
    // cy), not the 0.4 % / 2 px: SB's corners sit up to ~0.2 px inward of ours and the
    // classic finder's 200–300 px from the image centre and fit the lens model worse (RMS 0.25
    // px against 0.19–0.21 classic and 0.16–0.18 ours), and on renders like these photographs,
    // where the truth is known, SB's corners are 0.2–0.35 px off and its fx 1–2 % off
    // (`sb_is_farther_from_the_truth_on_renders_like_these_photographs`), so SB is not a
    // reference to 0.4 % here.
    assert!(
        classic_d[0].abs() < 0.004 && classic_d[1].abs() < 0.004,
        "{name}: fx {} fy {} vs OpenCV classic",
        classic_d[0],
        classic_d[1]
    );
    assert!(
        classic_d[2].abs() < 2.0 && classic_d[3].abs() < 2.0,
        "{name}: cx {} cy {} px vs OpenCV classic",
        classic_d[2],
        classic_d[3]
    );
    assert!(
        sb_d[0].abs() < 0.01 && sb_d[1].abs() < 0.01,
        "{name}: fx {} fy {} vs OpenCV SB",
        sb_d[0],
        sb_d[1]
    );
    assert!(
        sb_d[2].abs() < 3.0 && sb_d[3].abs() < 3.0,
        "{name}: cx {} cy {} px vs OpenCV SB",
        sb_d[2],
        sb_d[3]
    );
}

#[test]
#[cfg_attr(
    crhf_skip_py,
    ignore = "CRHF_SKIP_PY=1 at build time: needs python3 with cv2, numpy"
)]
fn left_camera_photographs_match_opencv() {
    check("left");
}

#[test]
#[cfg_attr(
    crhf_skip_py,
    ignore = "CRHF_SKIP_PY=1 at build time: needs python3 with cv2, numpy"
)]
fn right_camera_photographs_match_opencv() {
    check("right");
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
