//! ToF latency (issue 17): readings stamped 20 ms after they were measured, nothing in run.toml
//! saying so. The replay estimates the lag from the run, applies it, and the fused z gets closer
//! to the renderer's truth than with the stamps as recorded.

use crhf_calibration::calibrate_tof::synthetic;
use crhf_hw_mocks::world::RisingCamera;
use crhf_runs::replay::{replay_to_file, replay_to_file_with, ReplayOverrides, TofLatency};
use crhf_runs::synth::{dynamic_deck, flight_timed, SceneArgs, TofTimingArgs};
use crhf_tests::scored as method;
use std::path::{Path, PathBuf};

fn calibrated(dir: &Path, scene: &SceneArgs) -> PathBuf {
    synthetic(&dir.join("cal"), scene, RisingCamera::default()).unwrap()
}

fn heaving_flight(run: &Path, scene: &SceneArgs, latency_ms: f64, jitter_ms: f64) {
    let timing = TofTimingArgs {
        tof_latency_ms: latency_ms,
        tof_jitter_ms: jitter_ms,
    };
    flight_timed(
        run,
        scene,
        &timing,
        Box::new(dynamic_deck(1.2, 1.0)),
        10.0,
        "heaving deck, ToF stamped late".into(),
    )
    .unwrap();
}

#[test]
fn replay_estimates_and_applies_a_20_ms_tof_latency() {
    let dir = tempfile::tempdir().unwrap();
    let scene = SceneArgs::default();
    let calib = calibrated(dir.path(), &scene);
    let run = dir.path().join("flight");
    heaving_flight(&run, &scene, 20.0, 2.0);
    // The stamps are arrival times: the first reading is measured 3.7 ms in, stamped ≥ 21.7 ms.
    let ranges = crhf_runs::rundir::RunDir::open(&run).unwrap().ranges;
    assert!(ranges[0].t_s >= 0.0037 + 0.018 - 1e-9, "{}", ranges[0].t_s);

    let s = replay_to_file(&run, Some(&calib), None, &run.join("poses.csv"), 2).unwrap();
    let est = s
        .tof_latency
        .estimated_s
        .expect("a heaving deck tells the lag");
    assert!((est - 0.020).abs() <= 0.003, "estimated {} ms", est * 1e3);
    assert_eq!(s.tof_latency.applied_s, est);

    let raw = replay_to_file_with(
        &run,
        Some(&calib),
        None,
        &run.join("poses-raw.csv"),
        2,
        ReplayOverrides {
            latency: TofLatency::Fixed(0.0),
            ..Default::default()
        },
    )
    .unwrap();
    assert_eq!(raw.tof_latency.estimated_s, None);
    assert_eq!(raw.tof_latency.applied_s, 0.0);

    let applied = method(&run, "poses.csv", "fused");
    let as_recorded = method(&run, "poses-raw.csv", "fused");
    assert!(applied.coverage() > 0.99 && as_recorded.coverage() > 0.99);
    assert!(
        applied.mae_t[2] < as_recorded.mae_t[2],
        "fused z MAE {} m with the estimate applied, {} m as recorded",
        applied.mae_t[2],
        as_recorded.mae_t[2]
    );
    // A given latency is applied as given, the same as the estimate to within its error.
    let given = replay_to_file_with(
        &run,
        Some(&calib),
        None,
        &run.join("poses-given.csv"),
        2,
        ReplayOverrides {
            latency: TofLatency::Fixed(0.020),
            ..Default::default()
        },
    )
    .unwrap();
    assert_eq!(given.tof_latency.applied_s, 0.020);
    let given_acc = method(&run, "poses-given.csv", "fused");
    assert!(given_acc.mae_t[2] < as_recorded.mae_t[2]);
}

#[test]
fn a_run_without_latency_replays_as_recorded() {
    let dir = tempfile::tempdir().unwrap();
    let scene = SceneArgs::default();
    let run = dir.path().join("flight");
    heaving_flight(&run, &scene, 0.0, 0.0);
    let s = replay_to_file(&run, None, None, &run.join("poses.csv"), 2).unwrap();
    let est = s
        .tof_latency
        .estimated_s
        .expect("a heaving deck tells the lag");
    assert!(est.abs() < 0.001, "estimated {} ms", est * 1e3);
    assert_eq!(s.tof_latency.applied_s, 0.0);
    let raw = replay_to_file_with(
        &run,
        None,
        None,
        &run.join("poses-raw.csv"),
        2,
        ReplayOverrides {
            latency: TofLatency::Fixed(0.0),
            ..Default::default()
        },
    )
    .unwrap();
    assert_eq!(s.fused_valid, raw.fused_valid);
    assert_eq!(
        std::fs::read_to_string(run.join("poses.csv")).unwrap(),
        std::fs::read_to_string(run.join("poses-raw.csv")).unwrap()
    );
}

/// A ToF-calibration run of the ideal bench (rig as drawn, camera stamps exact) with readings
/// stamped 20 ± 2 ms late, the camera rising 0.3 → 2 m in `steps` moves (0: constant speed),
/// calibrated offline with the run's intrinsics.
fn late_calibration(dir: &Path, steps: u32) -> crhf_runs::calib::CalibFile {
    let run = dir.join(format!("cal{steps}"));
    let timing = TofTimingArgs {
        tof_latency_ms: 20.0,
        tof_jitter_ms: 2.0,
    };
    let rise = RisingCamera {
        duration_s: 4.2,
        steps,
        ..RisingCamera::default()
    };
    crhf_runs::synth::tof_calibration_timed(&run, &SceneArgs::default(), &timing, rise).unwrap();
    crhf_calibration::calibrate_tof::calibrate(
        &crhf_calibration::calibrate_tof::TofCalibArgs::for_run(&run),
    )
    .unwrap()
}

/// The worst beam's origin shift (mm) and tilt (°) off the drawing, which is the truth here.
fn worst_beam(c: &crhf_runs::calib::CalibFile) -> (f64, f64) {
    c.beam_fits().iter().fold((0.0, 0.0), |(s, t), f| {
        let f = f.as_ref().expect("every beam fitted");
        (s.max(f.shift_m * 1e3), t.max(f.tilt_rad.to_degrees()))
    })
}

#[test]
fn calibrate_tof_estimates_the_latency_of_a_stepped_rise_and_fits_the_tables_without_it() {
    let dir = tempfile::tempdir().unwrap();
    let stepped = late_calibration(dir.path(), 6);
    let l = stepped.tof_latency.expect("a stepped rise has a best lag");
    let (est, se) = (l.estimated_ms.unwrap(), l.std_error_ms.unwrap());
    assert!((est - 20.0).abs() <= 2.0 && se < 1.5, "{l:?}");
    assert_eq!((l.applied_ms, l.given), (est, false));
    assert!(l.speed_variation.unwrap() > 0.5, "{l:?}");
    let (shift, tilt) = worst_beam(&stepped);
    assert!(shift < 0.3 && tilt < 0.02, "stepped: {shift} mm, {tilt}°");

    // At constant speed the lag is a range offset: not told, nothing applied, and the tables
    // carry it (the beams come out millimetres off, which the stepped rise avoided).
    let constant = late_calibration(dir.path(), 0);
    if let Some(l) = constant.tof_latency {
        assert_eq!(l.applied_ms, 0.0, "{l:?}");
        assert!(l.speed_variation.is_none_or(|v| v < 0.1), "{l:?}");
    }
    let (shift, tilt) = worst_beam(&constant);
    assert!(
        shift > 1.0 || tilt > 0.04,
        "constant speed: {shift} mm, {tilt}°"
    );

    // … which the latency a flight told (`--tof-latency-ms`) takes out again.
    let given = crhf_calibration::calibrate_tof::calibrate(
        &crhf_calibration::calibrate_tof::TofCalibArgs {
            tof_latency_ms: Some(20.0),
            ..crhf_calibration::calibrate_tof::TofCalibArgs::for_run(&dir.path().join("cal0"))
        },
    )
    .unwrap();
    let g = given.tof_latency.unwrap();
    assert_eq!((g.applied_ms, g.given), (20.0, true));
    let (shift, tilt) = worst_beam(&given);
    assert!(shift < 0.3 && tilt < 0.02, "given: {shift} mm, {tilt}°");

    // The section survives calib.toml and is validated on load.
    let path = dir.path().join("calib.toml");
    stepped.save(&path).unwrap();
    let back = crhf_runs::calib::CalibFile::load(&path).unwrap();
    assert_eq!(back.tof_latency, stepped.tof_latency);
    let text = std::fs::read_to_string(&path)
        .unwrap()
        .replace(&format!("std_error_ms = {se}"), "std_error_ms = -1.0");
    std::fs::write(&path, text).unwrap();
    let err = crhf_runs::calib::CalibFile::load(&path)
        .unwrap_err()
        .to_string();
    assert!(err.contains("tof_latency.std_error_ms"), "{err}");
}

#[test]
fn a_flight_takes_the_calibrations_latency_where_its_own_motion_cannot_tell_it() {
    let dir = tempfile::tempdir().unwrap();
    let cal = late_calibration(dir.path(), 6);
    let told = cal.tof_latency.expect("a stepped rise tells the lag");
    let (cal_s, cal_se) = (told.applied_ms / 1e3, told.std_error_ms.unwrap() / 1e3);
    assert!((cal_s - 0.020).abs() <= 0.002, "{told:?}");
    let path = dir.path().join("calib.toml");
    cal.save(&path).unwrap();
    let late = TofTimingArgs {
        tof_latency_ms: 20.0,
        tof_jitter_ms: 2.0,
    };

    // A still deck tells no lag: the calibration's is applied, and said to be.
    let still = dir.path().join("still");
    flight_timed(
        &still,
        &SceneArgs::default(),
        &late,
        Box::new(dynamic_deck(1.2, 0.0)),
        3.0,
        "still deck, ToF stamped late".into(),
    )
    .unwrap();
    let s = replay_to_file(&still, Some(&path), None, &still.join("poses.csv"), 2).unwrap();
    let l = s.tof_latency;
    assert_eq!(l.estimated_s, None, "{l:?}");
    assert!(l.from_calibration && l.applied_s == cal_s, "{l:?}");
    assert!(l.describe(true).unwrap().contains("from the calibration"));

    // A heaving deck tells it; the two agree and are joined: the applied lag lies between them,
    // nearer the one with the smaller standard error.
    let heave = dir.path().join("heave");
    heaving_flight(&heave, &SceneArgs::default(), 20.0, 2.0);
    let s = replay_to_file(&heave, Some(&path), None, &heave.join("poses.csv"), 2).unwrap();
    let l = s.tof_latency;
    let (est, se) = (l.estimated_s.unwrap(), l.std_error_s.unwrap());
    assert_eq!(l.joined, Some((cal_s, cal_se)), "{l:?}");
    let w = (1.0 / (se * se)) / (1.0 / (se * se) + 1.0 / (cal_se * cal_se));
    assert!(
        (l.applied_s - (w * est + (1.0 - w) * cal_s)).abs() < 1e-12,
        "{l:?}"
    );
    assert!((l.applied_s - 0.020).abs() <= 0.003, "{l:?}");

    // What a stream applies: the calibration's, known before the first frame.
    let s = replay_to_file_with(
        &heave,
        Some(&path),
        None,
        &heave.join("poses-streamed.csv"),
        2,
        ReplayOverrides {
            latency: TofLatency::Calibration,
            ..Default::default()
        },
    )
    .unwrap();
    assert!(s.tof_latency.from_calibration && s.tof_latency.applied_s == cal_s);
}
