//! Held-out scenes from a renderer that is none of ours (tests/peers/independent_scene.py:
//! OpenCV's lens, the AprilTag C library's own tag image, its own ToF geometry), written in the
//! run-directory layout and taken through the user's commands, `crhf calibrate tof` then `crhf
//! replay`, as a lab's recordings would be (issue 17). The rig is bent (sensors 3 mm off their
//! drawn places, beams 1.5° off the axis) and the ranges are stamped 20 ± 2 ms late, and nothing
//! in run.toml says so; the camera is 640×480 with a real lens, the deck cluttered. A second
//! flight puts the deck off the axis with noisy ranges (σ 5 mm).
//!
//! Needs python3 with opencv-python-headless, numpy and scipy (`bash scripts/setup.sh --python`)
//! and Debian's libapriltag (`scripts/setup.sh`).

use crhf_runs::calib::CalibFile;
use crhf_tests::{crhf_bin, peer_script, python, require_python, scored};
use std::path::Path;
use std::process::Command;

/// The stdout of `cmd`, which must succeed (`what` names it in the failure, with its stderr).
fn stdout_of(cmd: &mut Command, what: &str) -> String {
    let o = cmd
        .output()
        .unwrap_or_else(|e| panic!("running {what}: {e}"));
    assert!(
        o.status.success(),
        "{what}: {}",
        String::from_utf8_lossy(&o.stderr)
    );
    String::from_utf8_lossy(&o.stdout).into_owned()
}

/// Render one run with the independent renderer; returns the JSON line it prints (the true rig).
fn render(out: &Path, args: &[&str]) -> String {
    stdout_of(
        Command::new(python())
            .arg(peer_script("independent_scene.py"))
            .arg(out)
            .args(["--size", "640x480", "--seed", "4"])
            .args(args),
        &format!("independent_scene.py {args:?}"),
    )
}

/// `crhf ARGS`, which must succeed; its stdout.
fn crhf(args: &[&str]) -> String {
    stdout_of(
        Command::new(crhf_bin())
            .args(args)
            .env("CRHF_LOG", "warn")
            .env("NO_COLOR", "1"),
        &format!("crhf {args:?}"),
    )
}

/// The `[x, y, z]` triples of `key` in the renderer's JSON line.
fn triples(json: &str, key: &str) -> Vec<[f64; 3]> {
    let v: serde_json::Value = serde_json::from_str(json.trim()).expect("the renderer's JSON");
    v[key]
        .as_array()
        .unwrap_or_else(|| panic!("no {key} in {json}"))
        .iter()
        .map(|p| [0, 1, 2].map(|i| p[i].as_f64().expect("a number")))
        .collect()
}

/// Fused's MAE on each of x, y, z, roll and pitch within `factor` × the better of CRHF's and
/// ATDA's, scored from `poses` of `run` (each axis printed; `what` names the scene).
fn fused_within_best(run: &Path, poses: &str, factor: f64, what: &str) {
    let [c, a, f] = ["crhf", "atda", "fused"].map(|m| scored(run, poses, m));
    for (k, axis) in ["x", "y", "z", "roll", "pitch"].iter().enumerate() {
        let of = |m: &crhf_runs::report::MethodAccuracy| {
            if k < 3 {
                m.mae_t[k]
            } else {
                m.mae_r[k - 3]
            }
        };
        let best = of(&c).min(of(&a));
        let unit = if k < 3 { 1e3 } else { 1f64.to_degrees() };
        eprintln!(
            "{what}, {axis}: crhf {:.3} atda {:.3} fused {:.3} (mm or °)",
            of(&c) * unit,
            of(&a) * unit,
            of(&f) * unit
        );
        assert!(
            of(&f) <= factor * best,
            "{what}, {axis}: fused MAE {:.3e} > {factor} × the better of crhf {:.3e} and atda {:.3e}",
            of(&f),
            of(&c),
            of(&a)
        );
    }
}

const BENT_LATE: [&str; 8] = [
    "--shift-mm",
    "3",
    "--tilt-deg",
    "1.5",
    "--latency-ms",
    "20",
    "--jitter-ms",
    "2",
];

#[test]
#[cfg_attr(
    crhf_skip_py,
    ignore = "CRHF_SKIP_PY=1 at build time: needs python3 with cv2, numpy, scipy"
)]
fn a_bent_rig_with_late_ranges_rendered_independently_is_calibrated_and_flown_within_the_bars() {
    require_python("independent scene renderer", "cv2, numpy, scipy");
    let dir = tempfile::tempdir().unwrap();
    let cal = dir.path().join("cal");
    let rig = render(
        &cal,
        &[
            &["--kind", "tof_calibration", "--duration-s", "9"][..],
            &BENT_LATE,
        ]
        .concat(),
    );
    crhf(&["calibrate", "tof", cal.to_str().unwrap()]);
    let calib = CalibFile::load(&cal.join("calib.toml")).unwrap();

    // The calibration finds the beams where they are, not where run.toml draws them …
    let (origins, beams) = (triples(&rig, "origins"), triples(&rig, "beams"));
    for (i, fit) in calib.beam_fits().iter().enumerate() {
        let f = fit
            .as_ref()
            .unwrap_or_else(|| panic!("beam {} not fitted", i + 1));
        let off = ((f.sensor.position.x - origins[i][0]).powi(2)
            + (f.sensor.position.y - origins[i][1]).powi(2))
        .sqrt();
        let d = f.sensor.direction;
        let cos = d.x * beams[i][0] + d.y * beams[i][1] + d.z * beams[i][2];
        let angle = cos.min(1.0).acos().to_degrees();
        assert!(
            off < 0.5e-3 && angle < 0.05,
            "beam {}: {:.2} mm, {angle:.3}° from the truth ({:.1} mm, {:.2}° off the drawing)",
            i + 1,
            off * 1e3,
            f.shift_m * 1e3,
            f.tilt_rad.to_degrees()
        );
        assert!(f.shift_m > 2e-3 && f.tilt_rad.to_degrees() > 1.3, "{f:?}");
    }
    // … and the latency its stepped rise shows.
    let lat = calib.tof_latency.expect("a stepped rise tells the latency");
    assert!((lat.applied_ms - 20.0).abs() <= 3.0, "{lat:?}");

    let flight = dir.path().join("flight");
    render(
        &flight,
        &[
            &["--kind", "flight", "--clutter", "--duration-s", "6"][..],
            &BENT_LATE,
        ]
        .concat(),
    );
    let said = crhf(&[
        "replay",
        flight.to_str().unwrap(),
        "--calib",
        cal.join("calib.toml").to_str().unwrap(),
    ]);
    let applied: f64 = said
        .split("applied ")
        .nth(1)
        .and_then(|s| s.split(" ms").next())
        .and_then(|s| s.trim().parse().ok())
        .unwrap_or_else(|| panic!("no applied ToF latency in:\n{said}"));
    assert!(
        (applied - 20.0).abs() <= 3.0,
        "applied {applied} ms:\n{said}"
    );

    for m in ["crhf", "fused"] {
        let a = scored(&flight, "poses.csv", m);
        assert!(a.coverage() > 0.99, "{m}: coverage {}", a.coverage());
        let [x, y, z] = a.mae_t.map(|v| v * 1e3);
        let [roll, pitch, _] = a.mae_r.map(f64::to_degrees);
        assert!(
            x <= 1.0 && y <= 1.0 && z <= 1.0 && roll <= 0.2 && pitch <= 0.2,
            "{m}: MAE {x:.3} {y:.3} {z:.3} mm, {roll:.3} {pitch:.3}° (bar 1 mm, 0.2°)"
        );
    }
    let f = scored(&flight, "poses.csv", "fused");
    eprintln!(
        "fused MAE {:?} mm, {:?}°; applied latency {applied} ms, calibration's {} ms",
        f.mae_t.map(|v| v * 1e3),
        f.mae_r.map(f64::to_degrees),
        lat.applied_ms
    );
    let (z, tilt) = (f.mae_t[2] * 1e3, f.mae_r[0].max(f.mae_r[1]).to_degrees());
    assert!(
        z <= 0.25 && tilt <= 0.1,
        "fused z {z:.3} mm, tilt {tilt:.3}° (bar 0.25 mm, 0.1°)"
    );

    // The same flight without the calibration: the rig is bent off the drawing the estimator
    // assumes, the ranges' own scatter is that of 1 mm steps, and they disagree with the deck
    // plane by millimetres. Fused must learn that as range model error rather than follow the
    // ranges or drop a different sensor each frame (before: z 0.87 mm, 5 × ATDA's, tilt worse
    // than either method's).
    crhf(&[
        "replay",
        flight.to_str().unwrap(),
        "--out",
        flight.join("poses-uncalibrated.csv").to_str().unwrap(),
    ]);
    fused_within_best(
        &flight,
        "poses-uncalibrated.csv",
        1.25,
        "uncalibrated bent rig",
    );

    // The deck 0.33 m off the axis with ranges σ 5 mm: the touch points lie far from the tag,
    // the ranges say little about it, and fused must still be as good as the better method.
    let off = dir.path().join("off-axis");
    render(
        &off,
        &[
            &["--kind", "flight", "--clutter", "--duration-s", "6"][..],
            &["--deck-x-m", "0.3", "--deck-y-m", "0.15", "--sigma-mm", "5"],
            &BENT_LATE,
        ]
        .concat(),
    );
    crhf(&[
        "replay",
        off.to_str().unwrap(),
        "--calib",
        cal.join("calib.toml").to_str().unwrap(),
    ]);
    fused_within_best(&off, "poses.csv", 1.05, "off axis");
}
