//! `crhf calibrate camera --live` on the mocks (issue 9 item 2): the moving simulated chessboard,
//! views auto-captured by x / y / size / skew coverage, then Zhang — checked against the
//! renderer's known intrinsics, with the capture's provenance in camera.toml and run.toml.

use crhf_calibration::calibrate_camera::{run as calibrate_camera, CameraCalibArgs};
use crhf_runs::report_calib::{read_views_csv, views_csv_for};
use crhf_runs::synth_camera::CameraSynthOptions;
use std::path::Path;

fn args(live: &str, record: &Path, min_views: usize, timeout_s: f64) -> CameraCalibArgs {
    CameraCalibArgs {
        run: None,
        out: None,
        yaml: None,
        no_yaml: true,
        residuals_png: None,
        fix_k3: false,
        zero_tangential: false,
        aspect_ratio: None,
        estimate_skew: false,
        keep_outliers: false,
        import: None,
        kalibr_camera: None,
        width: None,
        height: None,
        live: Some(live.into()),
        board: "10x7".into(),
        square_m: 0.07,
        min_views,
        max_views: 40,
        timeout_s,
        record: Some(record.to_path_buf()),
        camera: Default::default(),
    }
}

#[test]
fn live_capture_by_coverage_recovers_the_simulated_camera() {
    let tmp = tempfile::tempdir().unwrap();
    let rec = tmp.path().join("live");
    calibrate_camera(args("sim:chessboard?seed=3", &rec, 12, 240.0)).unwrap();

    let (cam, meta) = crhf_runs::camera_file::read_camera_toml(&rec.join("camera.toml")).unwrap();
    let truth = CameraSynthOptions::default_camera();
    for (name, got, want) in [
        ("fx", cam.fx, truth.fx),
        ("fy", cam.fy, truth.fy),
        ("cx", cam.cx, truth.cx),
        ("cy", cam.cy, truth.cy),
    ] {
        assert!(
            ((got - want) / want).abs() < 0.003,
            "{name} {got:.3} vs truth {want:.3}"
        );
    }
    let meta = meta.unwrap();
    let prov = meta.provenance.unwrap();
    assert!(prov.contains("live capture from sim:chessboard"), "{prov}");
    assert!(
        prov.contains("coverage x 100% y 100% size 100% skew 100%"),
        "{prov}"
    );
    assert!(meta.rms_px.unwrap() < 0.2, "RMS {:?}", meta.rms_px);

    // Every captured view is in the recorded run and was used.
    let views = read_views_csv(&views_csv_for(&rec.join("camera.toml"))).unwrap();
    assert!(views.len() >= 12, "{} views", views.len());
    assert!(views.iter().all(|v| v.status == "used"), "{views:?}");
    let run = crhf_runs::rundir::RunDir::open(&rec).unwrap();
    assert_eq!(run.frames.len(), views.len());
    assert!(run.meta.run.description.unwrap().contains("auto-captured"));

    // Too little time to cover: a clear error saying what is missing, and no calibration.
    let rec2 = tmp.path().join("short");
    let e = calibrate_camera(args("sim:chessboard?seed=4", &rec2, 12, 2.0)).unwrap_err();
    assert!(format!("{e:#}").contains("coverage incomplete"), "{e:#}");
    assert!(!rec2.join("camera.toml").exists());
}
