//! `crhf validate` on the mocked bench (issue 9 item 4): the shipped docs/bench-sim.toml flies the
//! short validation profile through the PTY mocks; a good ToF calibration PASSes, the same
//! calib.toml with sensor 1's u table shifted FAILs on the axis the geometry predicts.
//!
//! One test function: the two flights share a calibration and run one after the other (wall clock).

use crhf_calibration::calibrate_tof::{calibrate, TofCalibArgs};
use crhf_calibration::validate::{self, ValidateArgs, VALIDATE_TXT};
use crhf_hw_mocks::world::RisingCamera;
use crhf_runs::calib::CalibFile;
use crhf_runs::synth::SceneArgs;
use std::path::{Path, PathBuf};

fn repo(p: &str) -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("..").join(p)
}

fn args(calib: &Path, out: &Path) -> ValidateArgs {
    ValidateArgs {
        config: repo("docs/bench-sim.toml"),
        profile: Some(repo("profiles/validate.toml")),
        calib: Some(calib.to_path_buf()),
        out: Some(out.to_path_buf()),
        duration: None,
    }
}

#[test]
fn validate_passes_a_good_calibration_and_names_the_axis_of_a_shifted_table() {
    let tmp = tempfile::tempdir().unwrap();

    // A ToF calibration made with the mocks' renderer: synthetic rise, then `crhf calibrate tof`.
    let cal = tmp.path().join("tof_calibration");
    crhf_runs::synth::tof_calibration(&cal, &SceneArgs::default(), RisingCamera::default())
        .unwrap();
    let good = calibrate(&TofCalibArgs::for_run(&cal)).unwrap();
    let good_path = tmp.path().join("calib.toml");
    good.save(&good_path).unwrap();

    // 1. Good calibration: PASS on every axis, a run directory `crhf report` scores.
    let o = validate::validate(&args(&good_path, &tmp.path().join("good"))).unwrap();
    assert!(
        o.verdict.pass(),
        "good calibration failed:\n{}",
        std::fs::read_to_string(o.run_dir.join(VALIDATE_TXT)).unwrap()
    );
    assert_eq!(o.verdict.method, "crhf");
    let crhf = o.accuracy.iter().find(|a| a.method == "crhf").unwrap();
    assert!(crhf.scored >= 100, "{} frames scored", crhf.scored);
    let rescored = crhf_runs::report::report(&o.run_dir, None).unwrap();
    assert_eq!(
        rescored, o.accuracy,
        "crhf report on the run gives the same table"
    );
    let good_x_mm = crhf.mae_t[0] * 1000.0;

    // 2. Sensor 1's u table shifted by +20 px. The tables fix where each beam runs
    //    (estimator::beam), so this table says sensor 1's beam is tilted by 20/fx rad (2.5°) in
    //    x: its touch point lies 20/fx·z ≈ 52 mm off the real one at 1.2 m, which a deck tilting
    //    ±5° turns into millimetres of range on one corner of the plane — the deck's tilt
    //    (roll, pitch) fails, its position does not.
    let mut bad = CalibFile::load(&good_path).unwrap();
    let t = bad.tof.iter_mut().find(|t| t.sensor == 1).unwrap();
    for u in &mut t.u_px {
        *u += 20.0;
    }
    let bad_path = tmp.path().join("calib-shifted.toml");
    bad.save(&bad_path).unwrap();
    let a = args(&bad_path, &tmp.path().join("shifted"));
    let o = validate::validate(&a).unwrap();
    // Coverage (frames with a valid estimate) depends on the host keeping up, not on the table:
    // judged in the good run above, not here.
    let axes: Vec<String> = o
        .verdict
        .failing()
        .into_iter()
        .filter(|f| f != "coverage")
        .collect();
    let text = std::fs::read_to_string(o.run_dir.join(VALIDATE_TXT)).unwrap();
    assert!(
        !axes.is_empty() && axes.iter().all(|a| a == "roll" || a == "pitch"),
        "{axes:?}\n{text}"
    );
    let crhf = o.accuracy.iter().find(|a| a.method == "crhf").unwrap();
    assert!(
        crhf.mae_t[0] * 1000.0 < 0.5 + good_x_mm,
        "x MAE {:.3} mm",
        crhf.mae_t[0] * 1000.0
    );
    assert!(text.contains(&format!("FAIL: {}", axes[0])), "{text}");
    let first_axis = axes[0].clone();

    // 3. `crhf validate` itself: FAIL is an error naming the axis, with exit code 3.
    let e = validate::run(ValidateArgs {
        out: Some(tmp.path().join("shifted-again")),
        ..a
    })
    .unwrap_err();
    assert_eq!(
        crhf_cli::exit_code_for(&e),
        crhf_platform::error::VALIDATION_FAILED
    );
    assert!(
        format!("{e:#}").contains(&format!("on {first_axis}")),
        "{e:#}"
    );

    // 4. The run directory must be new: nothing recorded over an old run.
    let e = validate::validate(&args(&good_path, &tmp.path().join("good"))).unwrap_err();
    assert!(format!("{e:#}").contains("not empty"), "{e:#}");

    // 5. The real-device path (the daemon, `[camera]` / `[[tof]]` / `[stewart]` by address):
    //    a replayed camera, simulated ToF sensors at a fixed range and a simulated controller
    //    flying the profile. The images do not follow the platform, so the verdict is FAIL, but
    //    the run is recorded, scored against the controller's FK truth and judged on all axes.
    let flight = tmp.path().join("flight");
    crhf_runs::synth::flight(
        &flight,
        &SceneArgs::default(),
        Box::new(crhf_runs::synth::dynamic_deck(1.2, 1.0)),
        3.0,
        "validate: replayed camera".into(),
    )
    .unwrap();
    let mut toml = format!(
        "calib = {good_path:?}\n[camera]\naddress = \"replay:{}\"\nwidth = 512\nheight = 512\n",
        flight.display()
    );
    for _ in 0..4 {
        toml.push_str("[[tof]]\naddress = \"sim:benewake?d_m=1.2&unit=mm\"\nunit = \"mm\"\n");
    }
    toml.push_str("[stewart]\naddress = \"sim:stewart\"\ncamera_height_m = 1.2\n[status]\ninterval_s = 0.0\n[validate]\nmethod = \"crhf\"\n");
    let cfg = tmp.path().join("bench.toml");
    std::fs::write(&cfg, toml).unwrap();
    let o = validate::validate(&ValidateArgs {
        config: cfg,
        profile: Some(repo("profiles/validate.toml")),
        calib: None,
        out: Some(tmp.path().join("devices")),
        duration: Some(3.0),
    })
    .unwrap();
    let truth = crhf_runs::rundir::read_truth(&o.run_dir.join("truth.csv")).unwrap();
    assert!(
        truth.len() > 100,
        "{} FK truth rows from the controller",
        truth.len()
    );
    let crhf = o.accuracy.iter().find(|a| a.method == "crhf").unwrap();
    assert!(crhf.scored > 20, "{} CRHF frames scored", crhf.scored);
    assert!(
        o.verdict.axes.iter().all(|a| a.mae.is_finite()),
        "{:?}",
        o.verdict
    );
}
