//! End to end on run directories: synthesise with the renderer, calibrate, replay, score against
//! the renderer's ground truth; and replay the independent example runs in tests/fixtures.

use crhf_calibration::calibrate_tof::{calibrate, TofCalibArgs};
use crhf_hw_mocks::world::{RisingCamera, StaticDeck};
use crhf_runs::replay::replay_to_file;
use crhf_runs::report::{accuracy, MethodAccuracy};
use crhf_runs::rundir::{read_poses, read_truth};
use crhf_runs::synth::{dynamic_deck, flight, tof_calibration, SceneArgs};
use std::path::{Path, PathBuf};

fn calib_args(run: &Path) -> TofCalibArgs {
    TofCalibArgs::for_run(run)
}

fn calibrated(dir: &Path, scene: &SceneArgs) -> PathBuf {
    let cal = dir.join("cal");
    tof_calibration(&cal, scene, RisingCamera::default()).unwrap();
    let c = calibrate(&calib_args(&cal)).unwrap();
    let p = cal.join("calib.toml");
    c.save(&p).unwrap();
    p
}

fn score(run: &Path) -> Vec<MethodAccuracy> {
    accuracy(
        &read_poses(&run.join("poses.csv")).unwrap(),
        &read_truth(&run.join("truth.csv")).unwrap(),
    )
}

fn method<'a>(acc: &'a [MethodAccuracy], m: &str) -> &'a MethodAccuracy {
    acc.iter()
        .find(|a| a.method == m)
        .unwrap_or_else(|| panic!("no {m} rows"))
}

#[test]
fn crhf_on_a_dynamic_deck_with_exact_tof_is_sub_millimetre() {
    let dir = tempfile::tempdir().unwrap();
    let scene = SceneArgs::default();
    let calib = calibrated(dir.path(), &scene);
    let run = dir.path().join("flight");
    flight(
        &run,
        &scene,
        Box::new(dynamic_deck(1.2, 1.0)),
        8.0,
        "test".into(),
    )
    .unwrap();
    let s = replay_to_file(&run, Some(&calib), None, &run.join("poses.csv"), 2).unwrap();
    assert_eq!(s.frames, 160);
    let acc = score(&run);
    let crhf = method(&acc, "crhf");
    assert!(crhf.coverage() > 0.99, "crhf coverage {}", crhf.coverage());
    for k in 0..3 {
        assert!(
            crhf.mae_t[k] <= 0.5e-3,
            "crhf axis {k} MAE {} m",
            crhf.mae_t[k]
        );
        assert!(
            crhf.mae_r[k].to_degrees() <= 0.2,
            "crhf angle {k} MAE {}°",
            crhf.mae_r[k].to_degrees()
        );
    }
    // The baseline is computed side by side on the same frames.
    assert!(method(&acc, "atda").coverage() > 0.99);
}

#[test]
fn static_platform_at_two_metres_is_within_a_millimetre() {
    let dir = tempfile::tempdir().unwrap();
    let scene = SceneArgs::default();
    let calib = calibrated(dir.path(), &scene);
    let run = dir.path().join("static");
    flight(
        &run,
        &scene,
        Box::new(StaticDeck::level(2.0)),
        1.0,
        "static".into(),
    )
    .unwrap();
    replay_to_file(&run, Some(&calib), None, &run.join("poses.csv"), 2).unwrap();
    let acc = score(&run);
    let crhf = method(&acc, "crhf");
    assert_eq!(crhf.scored, 20);
    assert!(
        crhf.mean_t_norm <= 1e-3,
        "static 2 m translation error {} m",
        crhf.mean_t_norm
    );
}

#[test]
fn calibration_recovers_the_touch_point_pixels() {
    // Independent truth: the pixel of each beam's touch point is the projection of
    // (x_i, y_i, d) through the renderer's camera.
    let dir = tempfile::tempdir().unwrap();
    let scene = SceneArgs {
        distortion: Some(vec![-0.12, 0.03, 0.0008, -0.0005, 0.0]),
        ..SceneArgs::default()
    };
    let cal = dir.path().join("cal");
    tof_calibration(&cal, &scene, RisingCamera::default()).unwrap();
    let c = calibrate(&calib_args(&cal)).unwrap();
    let cam = c.camera_model();
    let rig = crhf_runs::calib::rig_sensors(&c.rig);
    let mut errs = Vec::new();
    for t in &c.tof {
        for i in 0..t.d_m.len() {
            let p = cam
                .project(&rig[t.sensor as usize - 1].touch_point(t.d_m[i]))
                .unwrap();
            errs.push(((p.x - t.u_px[i]).powi(2) + (p.y - t.v_px[i]).powi(2)).sqrt());
        }
    }
    assert_eq!(c.tof.len(), 4);
    errs.sort_by(f64::total_cmp);
    let median = errs[errs.len() / 2];
    let worst = errs[errs.len() - 1];
    // Ranges are quantised to 1 mm and the first frame precedes the first reading by 3.7 ms:
    // at 0.3 m either moves the pixel by ~0.3-0.6 px. Elsewhere the centroid is the touch point.
    assert!(median < 0.15, "median table pixel error {median} px");
    assert!(worst < 1.0, "worst table pixel error {worst} px");
}

fn examples() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("fixtures")
}

#[test]
fn independent_example_runs_calibrate_and_replay() {
    let ex = examples();
    assert!(ex.exists(), "example runs missing at {}", ex.display());
    let dir = tempfile::tempdir().unwrap();
    let c = calibrate(&calib_args(&ex.join("tof_calibration"))).unwrap();
    assert_eq!(c.tof.len(), 4, "all four pads found in the example frames");
    let calib = dir.path().join("calib.toml");
    c.save(&calib).unwrap();
    let poses = dir.path().join("poses.csv");
    let s = replay_to_file(&ex.join("flight"), Some(&calib), None, &poses, 2).unwrap();
    assert_eq!(s.frames, 3);
    let acc = accuracy(
        &read_poses(&poses).unwrap(),
        &read_truth(&ex.join("flight/truth.csv")).unwrap(),
    );
    let crhf = method(&acc, "crhf");
    let atda = method(&acc, "atda");
    assert_eq!((crhf.scored, atda.scored), (3, 3));
    // Three frames say nothing statistical, but a wrong convention (pixel origin, corner order,
    // quaternion order, frame axes) is centimetres or tens of degrees off. The example's ranges
    // carry ~5 mm of noise, which alone tilts the CRHF plane by about a degree.
    assert!(
        crhf.mean_t_norm < 3e-3,
        "crhf example translation error {} m",
        crhf.mean_t_norm
    );
    assert!(
        crhf.max_tilt.to_degrees() < 3.0,
        "crhf example tilt error {}°",
        crhf.max_tilt.to_degrees()
    );
    assert!(
        atda.mean_t_norm < 3e-3,
        "atda example translation error {} m",
        atda.mean_t_norm
    );
    assert!(
        atda.max_tilt.to_degrees() < 2.0,
        "atda example tilt error {}°",
        atda.max_tilt.to_degrees()
    );
    assert!(
        crhf.max_r[2].to_degrees() < 0.5 && atda.max_r[2].to_degrees() < 0.5,
        "yaw off"
    );
}
