//! The fused method (issue 7) end to end on short synthetic scenes: rendered frames and simulated
//! ToF from hw-mocks, the ToF rig calibrated from its own synthetic run, replayed through the
//! estimator, scored against the renderer's ground truth. Thresholds are the targets.

use crhf_eval::bench_accuracy::{
    run_scene, scenes, shared_calibration, Scene, SceneResult, Tamper,
};
use crhf_runs::replay::TofLatency;
use crhf_runs::report::MethodAccuracy;
use crhf_runs::rundir::read_poses;
use std::path::{Path, PathBuf};
use std::sync::OnceLock;

const DURATION_S: f64 = 4.0;
const SEED: u64 = 11;

/// One calibration shared by every test (the rig is the same in every scene).
fn calib() -> &'static (tempfile::TempDir, PathBuf) {
    static C: OnceLock<(tempfile::TempDir, PathBuf)> = OnceLock::new();
    C.get_or_init(|| {
        let dir = tempfile::tempdir().unwrap();
        let p = shared_calibration(dir.path(), SEED).unwrap();
        (dir, p)
    })
}

fn scene(name: &str) -> Scene {
    scenes(SEED, DURATION_S)
        .into_iter()
        .find(|s| s.name == name)
        .unwrap_or_else(|| panic!("no scene {name}"))
}

fn run(s: &Scene, work: &Path) -> SceneResult {
    run_scene(
        s,
        work,
        &calib().1,
        DURATION_S,
        2,
        None,
        TofLatency::Estimate,
    )
    .unwrap()
}

fn method<'a>(r: &'a SceneResult, m: &str) -> &'a MethodAccuracy {
    r.method(m).unwrap_or_else(|| panic!("no {m} rows"))
}

fn tilt_mae(a: &MethodAccuracy) -> f64 {
    a.mae_r[0].hypot(a.mae_r[1])
}

#[test]
fn fused_is_within_five_percent_of_the_better_method_on_every_axis() {
    let work = tempfile::tempdir().unwrap();
    for name in [
        "h1.2-tof_s5-blur0.0",
        "h2.0-tof_s20q10-blur0.8",
        "h3.0-tof_exact-blur0.8",
        "h2.0-tof_s5-sensor4_dead",
        "h2.0-tof_s5-dropout20-outlier2",
        "h2.0-no_tof",
    ] {
        let r = run(&scene(name), work.path());
        let f = method(&r, "fused");
        assert!(
            f.coverage() > 0.99,
            "{name}: fused valid on {:.1}% of frames",
            100.0 * f.coverage()
        );
        let q = r.ratios().expect("fused and another method scored");
        for (k, axis) in ["x", "y", "z", "roll", "pitch", "yaw"].iter().enumerate() {
            assert!(q[k] <= 1.05, "{name}: fused/best {axis} = {:.3}", q[k]);
        }
    }
}

#[test]
fn at_three_metres_with_noisy_tof_fused_halves_atda_and_never_flips() {
    let work = tempfile::tempdir().unwrap();
    for name in ["h3.0-tof_s5-blur0.0", "h3.0-tof_s5-blur0.8"] {
        let r = run(&scene(name), work.path());
        let (f, a) = (method(&r, "fused"), method(&r, "atda"));
        assert!(
            f.mae_t[2] <= 0.5 * a.mae_t[2],
            "{name}: z MAE fused {:.2} mm, atda {:.2} mm",
            f.mae_t[2] * 1e3,
            a.mae_t[2] * 1e3
        );
        assert!(
            tilt_mae(f) <= 0.5 * tilt_mae(a),
            "{name}: tilt MAE fused {:.3}°, atda {:.3}°",
            tilt_mae(f).to_degrees(),
            tilt_mae(a).to_degrees()
        );
        assert!(
            f.max_tilt.to_degrees() <= 5.0,
            "{name}: a fused frame tilted {:.2}° off",
            f.max_tilt.to_degrees()
        );
    }
}

#[test]
fn with_exact_tof_fused_is_within_a_fifth_of_a_millimetre_and_a_tenth_of_a_degree() {
    let work = tempfile::tempdir().unwrap();
    for name in ["h1.2-tof_exact-blur0.0", "h3.0-tof_exact-blur0.0"] {
        let r = run(&scene(name), work.path());
        let f = method(&r, "fused");
        for k in 0..3 {
            assert!(
                f.mae_t[k] <= 0.2e-3,
                "{name}: axis {k} MAE {:.4} mm",
                f.mae_t[k] * 1e3
            );
            assert!(
                f.mae_r[k].to_degrees() <= 0.1,
                "{name}: angle {k} MAE {:.4}°",
                f.mae_r[k].to_degrees()
            );
        }
    }
}

#[test]
fn an_occlusion_is_flagged_never_stale_recovers_within_two_frames_then_times_out() {
    let work = tempfile::tempdir().unwrap();
    // 1 s without the tag: plane-only while the predicted x, y, yaw are within the stated
    // bounds (`plane_only_max_xy_m`, `plane_only_max_yaw_deg`), invalid after; never stale.
    let short = Scene {
        name: "occl-1s".into(),
        tamper: Tamper::Occlusion {
            from_s: 1.5,
            len_s: 1.0,
        },
        ..scene("h2.0-tof_s5-occlusion1s")
    };
    let r = run(&short, work.path());
    let o = r.occlusion.clone().unwrap();
    assert_eq!(o.occluded, 20);
    assert_eq!(
        o.unflagged_valid, 0,
        "a frame without the tag was not flagged"
    );
    assert!(
        (1..=10).contains(&o.plane_only),
        "plane-only on {} of 20 frames (the prediction bound allows a few tenths of a second)",
        o.plane_only
    );
    assert!(
        o.frames_to_recover.is_some_and(|n| n <= 2),
        "recovered after {:?} frames",
        o.frames_to_recover
    );
    // What plane-only rows claim (z, roll, pitch) is measured, not held: bounded by ToF noise
    // even though the deck keeps moving through the occlusion.
    let f = method(&r, "fused");
    assert!(
        f.max_t[2] < 10e-3,
        "plane-only z error up to {:.1} mm",
        f.max_t[2] * 1e3
    );
    assert!(f.max_r[0].max(f.max_r[1]).to_degrees() < 3.0);

    // 2 s without the tag: after the configured 1 s the output is invalid, never a stale pose.
    let long = Scene {
        name: "occl-2s".into(),
        tamper: Tamper::Occlusion {
            from_s: 1.0,
            len_s: 2.0,
        },
        ..short.clone()
    };
    run(&long, work.path());
    let poses = read_poses(&work.path().join("occl-2s/poses.csv")).unwrap();
    for p in poses.iter().filter(|p| p.method == "fused") {
        let lost_for = p.t_s - 0.95;
        if (1.0..3.0).contains(&p.t_s) && lost_for > 1.0 + 1e-6 {
            assert!(
                !p.valid,
                "t {:.2}: valid {:.2} s after the tag was lost",
                p.t_s, lost_for
            );
        }
        if (1.0..3.0).contains(&p.t_s) && p.valid {
            assert_eq!(p.mode.as_deref(), Some("plane_only"), "t {:.2}", p.t_s);
        }
    }
}
