//! `crhf sim` on its default, realistic bench (issue 17, docs/fusion.md "The realistic bench"):
//! a lens off its drawing known only through camera calibration, a rig bent 3 mm / 1.5° that
//! run.toml draws straight, ToF mocks sending every reading 20 ± 2 ms after measuring it. Judged
//! against the simulator's own truth: the camera calibration finds the lens, the ToF calibration
//! the bent beams, the daemon the latency while flying, and the estimates meet the bar.

use crhf_cli::sim::{simulate, SimArgs};
use crhf_daemon::mock_bench::MockBenchArgs;
use crhf_runs::calib::{load_camera_toml, CalibFile};
use crhf_runs::synth::SceneArgs;

#[test]
fn the_realistic_bench_is_calibrated_and_flown_within_the_bar() {
    let tmp = tempfile::tempdir().unwrap();
    let out = tmp.path().join("sim");
    let scene = SceneArgs::default();
    assert_eq!(scene.bench, None, "crhf sim's own default, realistic");
    let a = SimArgs {
        out: out.clone(),
        offline: false,
        force: false,
        live_cal: Default::default(),
        bench: MockBenchArgs {
            frames_every: 0,
            ..MockBenchArgs::flight(scene.clone(), 40.0)
        },
    };
    let o = simulate(&a).unwrap();
    let realistic = scene.with_default_bench("realistic");
    let lens = realistic.world_config().unwrap().camera;
    let drawn = realistic.nominal_camera().unwrap();

    // The lens, from its chessboard views: close to the truth, not to the drawing.
    let cam = load_camera_toml(&out.join("camera_calibration/camera.toml")).unwrap();
    assert!(
        (cam.fx / lens.fx - 1.0).abs() < 0.002,
        "fx {} vs {}",
        cam.fx,
        lens.fx
    );
    assert!(
        (cam.fy / lens.fy - 1.0).abs() < 0.002,
        "fy {} vs {}",
        cam.fy,
        lens.fy
    );
    assert!(
        (cam.cx - lens.cx).abs() < 0.5 && (cam.cy - lens.cy).abs() < 0.5,
        "{cam:?}"
    );
    assert!(
        (lens.fx / drawn.fx - 1.0).abs() > 0.01,
        "the lens is off its drawing"
    );

    // The bent beams, from the ToF calibration (recorded with late ToF: within a millimetre).
    let calib = CalibFile::load(&out.join("tof_calibration/calib.toml")).unwrap();
    let truth_rig = realistic.world_config().unwrap().rig;
    for (i, (f, m)) in calib.beam_fits().iter().zip(&truth_rig).enumerate() {
        let f = f.unwrap_or_else(|| panic!("sensor {}: no beam", i + 1));
        assert!(f.usable(), "sensor {}: {f:?}", i + 1);
        let dir = nalgebra::Vector3::from(m.dir).normalize();
        let at = f.sensor.position + f.sensor.direction * 1.2;
        let truth_at = nalgebra::Vector3::from(m.pos) + dir * 1.2;
        assert!(
            (at - truth_at).norm() < 1.5e-3,
            "sensor {}: {:?}",
            i + 1,
            at - truth_at
        );
        assert!(
            (f.tilt_rad.to_degrees() - 1.5).abs() < 0.15,
            "sensor {}: {f:?}",
            i + 1
        );
    }

    // The latency, estimated by the daemon while flying (the last estimate, over 30 s).
    let r = o.daemon.as_ref().unwrap();
    let (est, se, applied) = r
        .tof_latency_s
        .expect("the daemon estimated the ToF latency");
    eprintln!(
        "ToF latency {:.1} ± {:.1} ms, applied {:.1} ms",
        est * 1e3,
        se * 1e3,
        applied * 1e3
    );
    assert!((est - 0.020).abs() < 0.005, "estimated {} ms", est * 1e3);
    assert!(
        (applied - 0.020).abs() < 0.005,
        "applied {} ms",
        applied * 1e3
    );

    // The flight against FK truth.
    for m in ["crhf", "fused"] {
        let a = o.accuracy.iter().find(|x| x.method == m).unwrap();
        assert!(a.coverage() > 0.95, "{m}: {a:?}");
        let t = a.mae_t.map(|v| v * 1e3);
        let tilt = a.mae_r[0].max(a.mae_r[1]).to_degrees();
        eprintln!(
            "{m}: MAE x {:.3} y {:.3} z {:.3} mm, tilt {tilt:.3}°",
            t[0], t[1], t[2]
        );
        assert!(t.iter().all(|v| *v <= 1.0), "{m}: {t:?} mm");
        // The bar, with the beams' 2.3° footprints modelled (crhf sim tells the
        // estimator their angle): measured crhf 0.098°, fused 0.074° (0.197° / 0.184° when each
        // range was taken on its beam's axis).
        assert!(tilt <= 0.2, "{m}: tilt {tilt}°");
    }
}
