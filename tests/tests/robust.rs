//! An estimator that survives a real rig (issue 17): noisy ToF must not make CRHF throw frames
//! away, and a fused row marked valid while the tag is hidden must really be close to the truth.
//! Synthetic scenes from hw-mocks, replayed and scored against the renderer's ground truth.

use crhf_eval::bench_accuracy::{run_scene, shared_calibration, Scene, Tamper};
use crhf_runs::replay::TofLatency;
use crhf_runs::report::truth_at;
use crhf_runs::rundir::{read_poses, read_truth, PoseRow};
use crhf_runs::synth::SceneArgs;
use std::path::{Path, PathBuf};
use std::sync::OnceLock;

const SEED: u64 = 11;

fn calib() -> &'static (tempfile::TempDir, PathBuf) {
    static C: OnceLock<(tempfile::TempDir, PathBuf)> = OnceLock::new();
    C.get_or_init(|| {
        let dir = tempfile::tempdir().unwrap();
        let p = shared_calibration(dir.path(), SEED).unwrap();
        (dir, p)
    })
}

fn scene(name: &str, args: SceneArgs, tamper: Tamper) -> Scene {
    Scene {
        name: name.into(),
        height_m: 2.0,
        args: SceneArgs { seed: SEED, ..args },
        tamper,
    }
}

/// Replay `s` (with estimator options `options`, TOML, if given) and read its rows and truth.
fn rows(
    s: &Scene,
    work: &Path,
    duration_s: f64,
    options: Option<&str>,
) -> (Vec<PoseRow>, Vec<crhf_runs::rundir::TruthRow>) {
    let opt_path = options.map(|text| {
        let p = work.join(format!("{}-options.toml", s.name));
        std::fs::write(&p, text).unwrap();
        p
    });
    run_scene(
        s,
        work,
        &calib().1,
        duration_s,
        2,
        opt_path.as_deref(),
        TofLatency::Estimate,
    )
    .unwrap();
    let dir = work.join(&s.name);
    (
        read_poses(&dir.join("poses.csv")).unwrap(),
        read_truth(&dir.join("truth.csv")).unwrap(),
    )
}

/// Translation error of a valid row (m), `None` for invalid rows.
fn t_error(r: &PoseRow, truth: &[crhf_runs::rundir::TruthRow]) -> Option<f64> {
    let p = r.pose.filter(|_| r.valid)?;
    let t = truth_at(truth, r.t_s)?;
    Some((p.translation.vector - t.translation.vector).norm())
}

#[test]
fn through_a_one_second_occlusion_every_valid_fused_row_is_within_20_mm() {
    let work = tempfile::tempdir().unwrap();
    let (from_s, len_s) = (1.5, 1.0);
    let s = scene(
        "occl-1s",
        SceneArgs {
            tof_sigma_mm: 5.0,
            tof_quantum_mm: 1.0,
            blur_px: 0.8,
            ..SceneArgs::default()
        },
        Tamper::Occlusion { from_s, len_s },
    );
    let (poses, truth) = rows(&s, work.path(), 4.0, None);
    let fused: Vec<&PoseRow> = poses.iter().filter(|r| r.method == "fused").collect();
    let hidden = |r: &PoseRow| r.t_s >= from_s - 1e-9 && r.t_s < from_s + len_s - 1e-9;
    let (mut valid_hidden, mut over, mut worst, mut worst_hidden) = (0, 0, 0.0f64, 0.0f64);
    for r in &fused {
        let Some(e) = t_error(r, &truth) else {
            continue;
        };
        if hidden(r) {
            valid_hidden += 1;
            worst_hidden = worst_hidden.max(e);
            assert_eq!(r.mode.as_deref(), Some("plane_only"), "t {:.2}", r.t_s);
        }
        worst = worst.max(e);
        if e > 0.020 {
            over += 1;
            eprintln!("t {:.2}: valid fused row {:.1} mm off", r.t_s, e * 1e3);
        }
    }
    eprintln!(
        "occlusion {len_s} s: {valid_hidden} of 20 hidden frames valid (plane_only), worst of \
         them {:.1} mm off; {over} valid rows > 20 mm off, worst valid row {:.1} mm",
        worst_hidden * 1e3,
        worst * 1e3
    );
    assert_eq!(over, 0, "{over} valid fused rows more than 20 mm off truth");
    // The bridge still works for as long as the prediction is good: the first hidden frames.
    assert!(
        valid_hidden >= 2,
        "only {valid_hidden} hidden frames bridged"
    );
    // Once the tag is back, fused is valid again at once.
    let back = fused
        .iter()
        .find(|r| r.t_s >= from_s + len_s - 1e-9)
        .unwrap();
    assert!(back.valid && back.mode.as_deref() != Some("plane_only"));
}

/// Fraction of CRHF rows without a pose because the plane (or its check) rejected the ranges.
fn crhf_rejected(poses: &[PoseRow]) -> (usize, usize) {
    let c: Vec<&PoseRow> = poses.iter().filter(|r| r.method == "crhf").collect();
    let rej = c
        .iter()
        .filter(|r| matches!(r.mode.as_deref(), Some("no_plane" | "plane_mismatch")))
        .count();
    (rej, c.len())
}

#[test]
fn at_20_mm_tof_noise_crhf_keeps_its_frames_when_told_the_noise() {
    let work = tempfile::tempdir().unwrap();
    let args = SceneArgs {
        tof_sigma_mm: 20.0,
        tof_quantum_mm: 1.0,
        ..SceneArgs::default()
    };
    // Before: the plane test held to the stated 5 mm (nothing learned), as the old fixed bound.
    let s = scene("s20-fixed", args.clone(), Tamper::None);
    let fixed = "[crhf]\nlearn_range_sigma = false\n";
    let (poses, truth) = rows(&s, work.path(), 6.0, Some(fixed));
    let (rej0, n0) = crhf_rejected(&poses);
    let f0 = rej0 as f64 / n0 as f64;
    eprintln!(
        "ToF σ 20 mm, range σ held at the default 5 mm: CRHF rejected {rej0}/{n0} frames ({:.1} %)",
        100.0 * f0
    );
    // After: the defaults (σ learned from the readings) and the noise stated in the options.
    let mut after = Vec::new();
    for (name, opts) in [
        ("s20-default", None),
        ("s20-told", Some("[crhf]\nrange_sigma_m = 0.02\n")),
    ] {
        let s = scene(name, args.clone(), Tamper::None);
        let (poses, _) = rows(&s, work.path(), 6.0, opts);
        let (rej, n) = crhf_rejected(&poses);
        let f = rej as f64 / n as f64;
        eprintln!(
            "ToF σ 20 mm, {}: CRHF rejected {rej}/{n} frames ({:.1} %)",
            opts.map_or("default options", |_| "range_sigma_m = 0.02"),
            100.0 * f
        );
        assert_eq!(n, n0);
        // Learned: the first frames (before 8 planes were seen) are held to the stated 5 mm.
        let limit = if opts.is_none() { 0.06 } else { 0.03 };
        assert!(f <= limit, "{name}: still {:.1} % rejected", 100.0 * f);
        assert!(f < 0.25 * f0, "{name}: {f} vs {f0}");
        after.push(poses);
    }
    assert!(n0 > 100 && f0 > 0.2, "the fixed bound rejected only {f0}");
    let poses = &after[0];
    // What it keeps is still a pose: within the noise of the plane, not garbage.
    let crhf_z: Vec<f64> = poses
        .iter()
        .filter(|r| r.method == "crhf")
        .filter_map(|r| {
            let p = r.pose.filter(|_| r.valid)?;
            Some((p.translation.z - truth_at(&truth, r.t_s)?.translation.z).abs())
        })
        .collect();
    let mae = crhf_z.iter().sum::<f64>() / crhf_z.len() as f64;
    eprintln!("kept CRHF z MAE {:.1} mm", mae * 1e3);
    assert!(mae < 0.025, "kept CRHF z MAE {:.1} mm", mae * 1e3);
}
