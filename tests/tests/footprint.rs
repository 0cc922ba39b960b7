//! ToF beam footprints (issue 17): every beam a 2.3° cone whose reading is the strength-weighted
//! return of what it lights, the lab floor 2 m out beyond the deck. A deck whose edge one beam
//! crosses back and forth makes that sensor's readings "fly" (board and floor mixed, then the
//! floor alone); the estimator must reject or down-weight it, and every pose it calls valid must
//! stay within 20 mm of the simulator's truth (truth.csv). The centre of the deck: the footprint
//! over black and white tag cells must not cost the accuracy bar either, and an estimator told
//! the beams' angle (`tof_footprint_deg`) must take most of that cost back.

use crhf_calibration::calibrate_tof::synthetic;
use crhf_estimator::pose::from_euler_rpy;
use crhf_estimator::Pose;
use crhf_hw_mocks::world::RisingCamera;
use crhf_runs::replay::{replay_to_file_with, ReplayOverrides, TofLatency};
use crhf_runs::report::{accuracy, truth_at, MethodAccuracy};
use crhf_runs::rundir::{read_poses, read_truth, PoseRow, RunDir};
use crhf_runs::synth::{dynamic_deck, flight_timed, SceneArgs, TofTimingArgs};
use nalgebra::{Translation3, Vector2};
use std::path::{Path, PathBuf};

/// The ideal bench with footprints: only the cones differ from the exact model.
fn footprints(seed: u64) -> SceneArgs {
    SceneArgs {
        seed,
        footprint_deg: Some(2.3),
        tof_floor_m: Some(2.0),
        ..SceneArgs::default()
    }
}

/// Board half-edge (TagConfig's 0.6 m board).
const HALF_BOARD_M: f64 = 0.3;
/// The deck's yaw in the edge scene.
const YAW: f64 = -0.35;
/// The paper rig's sensor 3 (−x, +y), the one whose beam crosses the edge.
fn sensor3() -> Vector2<f64> {
    let a = 0.137 * std::f64::consts::FRAC_1_SQRT_2;
    Vector2::new(-a, a)
}

/// A deck yawed −20° whose −x edge runs through sensor 3's beam axis at rest, swaying ±35 mm
/// across that edge (period 4 s) while heaving ±80 mm around 1.3 m and rocking ±3°: beam 3 goes
/// from fully on the board to fully on the floor; the other beams stay ≥ 30 mm inside it.
fn edge_deck(t: f64) -> Pose {
    let w = |p: f64, ph: f64| (std::f64::consts::TAU * t / p + ph).sin();
    let rot = nalgebra::Rotation2::new(YAW);
    // Plane point (−0.3, 0) under sensor 3 at rest: centre = s3 − R(ψ)·(−0.3, 0).
    let rest = sensor3() - rot * Vector2::new(-HALF_BOARD_M, 0.0);
    // Sway along the edge's normal (the deck's x axis in the camera frame).
    let sway = rot * Vector2::new(0.035 * w(4.0, 0.0), 0.0);
    let c = rest + sway;
    Pose::from_parts(
        Translation3::new(c.x, c.y, 1.3 + 0.08 * w(6.1, 0.5)),
        from_euler_rpy(
            0.05 * w(5.3, 0.2),
            0.05 * w(7.1, 1.3),
            YAW + 0.02 * w(9.0, 0.0),
        ),
    )
}

/// Replay `run` (estimator options `options`, TOML, if given) into `poses`; its rows.
fn replay(run: &Path, calib: &Path, poses: &str, options: Option<&str>) -> Vec<PoseRow> {
    replay_summary(run, calib, poses, options, TofLatency::AsRecorded);
    read_poses(&run.join(poses)).unwrap()
}

/// Replay `run` into `poses` with `options` (TOML text, written beside it) and the ToF stamps
/// as `latency` says; the replay's summary.
fn replay_summary(
    run: &Path,
    calib: &Path,
    poses: &str,
    options: Option<&str>,
    latency: TofLatency,
) -> crhf_runs::replay::ReplaySummary {
    let overrides = ReplayOverrides {
        latency,
        ..Default::default()
    };
    let opt_path = options.map(|text| {
        let p = run.join(format!("{poses}.options.toml"));
        std::fs::write(&p, text).unwrap();
        p
    });
    replay_to_file_with(
        run,
        Some(calib),
        opt_path.as_deref(),
        &run.join(poses),
        2,
        overrides,
    )
    .unwrap()
}

/// Valid rows of method `m` and the worst translation error among them (m).
fn worst_valid(rows: &[PoseRow], truth: &[crhf_runs::rundir::TruthRow], m: &str) -> (usize, f64) {
    let (mut valid, mut worst) = (0usize, 0.0f64);
    for r in rows.iter().filter(|r| r.method == m && r.valid) {
        let (Some(p), Some(t)) = (r.pose, truth_at(truth, r.t_s)) else {
            continue;
        };
        valid += 1;
        worst = worst.max((p.translation.vector - t.translation.vector).norm());
    }
    (valid, worst)
}

fn method(rows: &[PoseRow], truth: &[crhf_runs::rundir::TruthRow], m: &str) -> MethodAccuracy {
    accuracy(rows, truth)
        .into_iter()
        .find(|a| a.method == m)
        .unwrap_or_else(|| panic!("no {m} rows"))
}

/// Under `dir`: a ToF calibration of the footprint bench (seed `seed`), then a flight of
/// `motion` (seed `seed + 1`, ranges stamped as measured); the calib.toml, the run and its truth.
fn calibrated_flight(
    dir: &Path,
    seed: u64,
    motion: Box<dyn crhf_hw_mocks::world::DeckMotion>,
    duration_s: f64,
    what: &str,
) -> (PathBuf, PathBuf, Vec<crhf_runs::rundir::TruthRow>) {
    let calib = synthetic(&dir.join("cal"), &footprints(seed), RisingCamera::default()).unwrap();
    let run = dir.join("flight");
    flight_timed(
        &run,
        &footprints(seed + 1),
        &TofTimingArgs::default(),
        motion,
        duration_s,
        what.into(),
    )
    .unwrap();
    let truth = read_truth(&run.join("truth.csv")).unwrap();
    (calib, run, truth)
}

#[test]
fn a_beam_crossing_the_deck_edge_flies_and_no_valid_pose_follows_it() {
    let dir = tempfile::tempdir().unwrap();
    let (calib, run, truth) = calibrated_flight(
        dir.path(),
        21,
        Box::new(edge_deck),
        16.0,
        "footprint: beam 3 across the deck edge",
    );

    // The scene does what it claims: sensor 3 reads the board, mixtures and the floor; the
    // others the board (their axis ranges within the footprint's path excess, < 1 mm).
    let rd = RunDir::open(&run).unwrap();
    let world_rig = footprints(22).world_config().unwrap().rig;
    let (mut on, mut mixed, mut floor) = (0, 0, 0);
    for r in &rd.ranges {
        let (Some(d), Some(t)) = (r.d_m, truth_at(&truth, r.t_s)) else {
            continue;
        };
        let m = &world_rig[r.sensor as usize - 1];
        let axis = m.exact_range(&t).unwrap();
        let err = d - axis;
        if r.sensor == 3 {
            match err {
                e if e.abs() < 2e-3 => on += 1,
                e if e > 0.6 => floor += 1,
                e if e > 0.01 => mixed += 1,
                _ => {}
            }
        } else {
            assert!(
                err.abs() < 2e-3,
                "sensor {} off by {err} at {}",
                r.sensor,
                r.t_s
            );
        }
    }
    eprintln!("sensor 3: {on} on the board, {mixed} flying, {floor} on the floor");
    assert!(
        on > 200 && mixed > 100 && floor > 200,
        "{on} {mixed} {floor}"
    );

    let rows = replay(&run, &calib, "poses.csv", None);
    // Every pose called valid is within 20 mm of the truth, whichever way the estimator dealt
    // with the flying sensor; and most frames keep a valid fused pose.
    for m in ["crhf", "fused"] {
        let (mut valid, mut worst) = (0usize, 0.0f64);
        let all = rows.iter().filter(|r| r.method == m).count();
        for r in rows.iter().filter(|r| r.method == m && r.valid) {
            let (Some(p), Some(t)) = (r.pose, truth_at(&truth, r.t_s)) else {
                continue;
            };
            valid += 1;
            let e = (p.translation.vector - t.translation.vector).norm();
            worst = worst.max(e);
            assert!(
                e < 0.020,
                "{m} frame {} at {:.2} s: valid but {:.1} mm off",
                r.frame,
                r.t_s,
                e * 1e3
            );
        }
        eprintln!("{m}: {valid}/{all} valid, worst {:.2} mm", worst * 1e3);
        let a = method(&rows, &truth, m);
        let t = a.mae_t.map(|v| v * 1e3);
        let tilt = a.mae_r[0].max(a.mae_r[1]).to_degrees();
        eprintln!(
            "{m}: MAE x {:.3} y {:.3} z {:.3} mm, tilt {tilt:.3}°",
            t[0], t[1], t[2]
        );
        assert!(valid as f64 > 0.8 * all as f64, "{m} valid {valid}/{all}");
        if m == "fused" {
            assert!(
                valid as f64 > 0.95 * all as f64,
                "fused valid {valid}/{all}"
            );
            assert!(t.iter().all(|v| *v <= 2.0), "fused {t:?} mm");
        }
    }

    // Without the tag's blame the plane test learns the flying sensor's residuals as noise and
    // lets its planes through: valid CRHF poses far off (so the bound above is the blame's doing).
    let rows = replay(
        &run,
        &calib,
        "poses-noblame.csv",
        Some("[crhf]\ntag_blame = false\n"),
    );
    let (valid, worst) = worst_valid(&rows, &truth, "crhf");
    eprintln!(
        "crhf without the blame: {valid} valid, worst {:.1} mm",
        worst * 1e3
    );
    assert!(
        worst > 0.05,
        "without the blame the worst valid CRHF row is {worst} m off"
    );
}

#[test]
fn footprints_over_the_tag_cells_keep_the_accuracy_bar() {
    let dir = tempfile::tempdir().unwrap();
    let (calib, run, truth) = calibrated_flight(
        dir.path(),
        31,
        Box::new(dynamic_deck(1.2, 1.0)),
        12.0,
        "footprint: the built-in dynamic deck",
    );
    let rows = replay(&run, &calib, "poses.csv", None);
    // The estimator told the beams' angle models each footprint from the frame's own pixels
    // under it (crhf_estimator::footprint) and takes its bias off the range.
    let told = replay(
        &run,
        &calib,
        "poses-told.csv",
        Some("tof_footprint_deg = 2.3\n"),
    );
    for m in ["crhf", "fused"] {
        let summary = |rows: &[PoseRow], what: &str| {
            let a = method(rows, &truth, m);
            assert!(a.coverage() > 0.95, "{m} {what}: {a:?}");
            let t = a.mae_t.map(|v| v * 1e3);
            let tilt = a.mae_r[0].max(a.mae_r[1]).to_degrees();
            eprintln!(
                "{m} {what}: MAE x {:.3} y {:.3} z {:.3} mm, tilt {tilt:.3}°",
                t[0], t[1], t[2]
            );
            assert!(t.iter().all(|v| *v <= 1.0), "{m} {what}: {t:?} mm");
            assert!(tilt <= 0.2, "{m} {what}: tilt {tilt}°");
            (t[2], tilt)
        };
        let (z, tilt) = summary(&rows, "on the beam axis");
        let (zc, tiltc) = summary(&told, "footprint modelled");
        // Measured: crhf z 0.247 → 0.144 mm, tilt 0.116 → 0.066° (without footprints at all
        // 0.099 mm, 0.048°); fused 0.199 → 0.117 mm, 0.092 → 0.056°.
        assert!(zc <= 0.75 * z, "{m}: z {z} → {zc} mm");
        assert!(tiltc <= 0.75 * tilt, "{m}: tilt {tilt} → {tiltc}°");
    }
}

/// A bent rig (beams 1.5° off the axis, sensors 3 mm off) with 2.3° footprints, ranges stamped
/// 20 ms late, nothing in run.toml saying so. The latency search compares each reading with the
/// range the camera predicts; the tag's cells moving under a tilted cone shift its return as the
/// deck moves, and a reference on the beam's axis read 18.9 ms (`crhf replay`, 1.2 m). Told the
/// footprint, the replay predicts the footprint's return instead (20.3 ms).
#[test]
fn the_tof_latency_estimate_models_the_footprint_when_told() {
    let dir = tempfile::tempdir().unwrap();
    let bent = |seed| SceneArgs {
        rig_offset_mm: 3.0,
        beam_tilt_deg: 1.5,
        ..footprints(seed)
    };
    let calib = synthetic(&dir.path().join("cal"), &bent(41), RisingCamera::default()).unwrap();
    let run = dir.path().join("flight");
    flight_timed(
        &run,
        &SceneArgs {
            tof_quantum_mm: 0.0,
            ..bent(42)
        },
        &TofTimingArgs {
            tof_latency_ms: 20.0,
            tof_jitter_ms: 0.0,
        },
        Box::new(dynamic_deck(1.2, 1.0)),
        10.0,
        "footprint: late ranges on a bent rig".into(),
    )
    .unwrap();
    let estimate = |options: &str, poses: &str| {
        replay_summary(&run, &calib, poses, Some(options), TofLatency::Estimate)
            .tof_latency
            .estimated_s
            .expect("a heaving deck tells the lag")
    };
    let axis = estimate("tof_footprint_deg = 0\n", "poses-axis.csv");
    let told = estimate("tof_footprint_deg = 2.3\n", "poses-told.csv");
    eprintln!(
        "ToF latency: {:.2} ms on the beam axis, {:.2} ms with the footprint modelled",
        axis * 1e3,
        told * 1e3
    );
    assert!((told - 0.020).abs() < 0.001, "told: {} ms", told * 1e3);
    assert!(
        (told - 0.020).abs() < (axis - 0.020).abs(),
        "axis {} ms, told {} ms",
        axis * 1e3,
        told * 1e3
    );
}
