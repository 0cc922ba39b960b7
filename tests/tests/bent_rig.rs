//! A bent rig (issue 17): the ToF sensors 3 mm off their drawn places, the beams tilted 1.5°,
//! nothing in run.toml saying so. The ToF calibration run of the same rig finds each beam's
//! line from its distance → pixel table (estimator::beam), and the flight replayed with that
//! calibration meets the accuracy bar against the renderer's truth; the same flight with the
//! rig as drawn does not (so the bar is the calibration's doing).

use crhf_calibration::calibrate_tof::synthetic;
use crhf_hw_mocks::world::RisingCamera;
use crhf_runs::calib::CalibFile;
use crhf_runs::replay::{replay_to_file_with, ReplayOverrides, TofLatency};
use crhf_runs::synth::{dynamic_deck, flight_timed, SceneArgs, TofTimingArgs};
use crhf_tests::scored as method;

fn bent(seed: u64) -> SceneArgs {
    SceneArgs {
        seed,
        rig_offset_mm: 3.0,
        beam_tilt_deg: 1.5,
        rig_seed: 5,
        ..SceneArgs::default()
    }
}

fn as_recorded() -> ReplayOverrides {
    ReplayOverrides {
        latency: TofLatency::AsRecorded,
        ..Default::default()
    }
}

#[test]
fn the_tof_calibration_finds_the_bent_beams_and_the_flight_meets_the_bar() {
    let dir = tempfile::tempdir().unwrap();
    let calib = synthetic(&dir.path().join("cal"), &bent(11), RisingCamera::default()).unwrap();

    // The beams the calibration found, against the simulator's own (the truth of the mount).
    let truth_rig = bent(11).world_config().unwrap().rig;
    let fits = CalibFile::load(&calib).unwrap().beam_fits();
    assert_eq!(fits.len(), 4);
    for (i, (f, m)) in fits.iter().zip(&truth_rig).enumerate() {
        let f = f.unwrap_or_else(|| panic!("sensor {}: no beam fitted", i + 1));
        assert!(f.usable(), "sensor {}: {f:?}", i + 1);
        let d = nalgebra::Vector3::from(m.dir).normalize();
        let at = |p: nalgebra::Vector3<f64>, b: nalgebra::Vector3<f64>| p + b * 1.5;
        let miss = (at(f.sensor.position, f.sensor.direction) - at(m.pos.into(), d)).norm();
        assert!(
            miss < 0.5e-3,
            "sensor {}: touch point at 1.5 m {:.2} mm off",
            i + 1,
            miss * 1e3
        );
        assert!((f.tilt_rad.to_degrees() - 1.5).abs() < 0.1, "{f:?}");
        assert!((f.shift_m * 1e3 - 3.0).abs() < 0.5, "{f:?}");
    }

    // A deck heaving and tilting 1.5 m below, ranges quantised to 1 mm.
    let run = dir.path().join("flight");
    flight_timed(
        &run,
        &bent(12),
        &TofTimingArgs::default(),
        Box::new(dynamic_deck(1.5, 1.0)),
        6.0,
        "bent rig, dynamic deck at 1.5 m".into(),
    )
    .unwrap();
    replay_to_file_with(
        &run,
        Some(&calib),
        None,
        &run.join("poses.csv"),
        2,
        as_recorded(),
    )
    .unwrap();
    for m in ["crhf", "fused"] {
        let a = method(&run, "poses.csv", m);
        assert!(a.coverage() > 0.9, "{m}: {a:?}");
        let t = a.mae_t.map(|v| v * 1e3);
        let tilt = a.mae_r[0].max(a.mae_r[1]).to_degrees();
        eprintln!(
            "{m}: MAE x {:.3} y {:.3} z {:.3} mm, tilt {tilt:.3}°",
            t[0], t[1], t[2]
        );
        assert!(t.iter().all(|v| *v <= 1.0), "{m}: {t:?} mm");
        assert!(tilt <= 0.2, "{m}: tilt {tilt}°");
    }

    // The same flight with the rig as drawn (no tables to find the lines): CRHF's tilt is off.
    let mut drawn = CalibFile::load(&calib).unwrap();
    drawn.tof.clear();
    drawn.tof_intrinsics = None;
    let drawn_path = dir.path().join("drawn.toml");
    drawn.save(&drawn_path).unwrap();
    replay_to_file_with(
        &run,
        Some(&drawn_path),
        None,
        &run.join("poses-drawn.csv"),
        2,
        as_recorded(),
    )
    .unwrap();
    let a = method(&run, "poses-drawn.csv", "crhf");
    let tilt = a.mae_r[0].max(a.mae_r[1]).to_degrees();
    eprintln!(
        "crhf with the drawn rig: tilt {tilt:.3}°, z {:.3} mm",
        a.mae_t[2] * 1e3
    );
    assert!(
        tilt > 0.2,
        "the drawn rig should miss the bar: tilt {tilt}°"
    );
}
