//! `crhf calibrate camera` writes camera_info.yaml in ROS's `camera_calibration` layout beside
//! camera.toml: read back with Python's yaml (not our reader) and checked against camera.toml,
//! then imported again with `--import` to the same camera.

use crhf_runs::calib::load_camera_toml;
use crhf_runs::synth_camera::{write_camera_calibration_run, CameraSynthOptions};
use crhf_tests::{crhf_bin, python, require_python};
use serde_json::Value;
use std::process::Command;

/// Equal to 1e-12 relative (serde_json's float parsing may differ from Python's repr by an ulp).
fn close(got: &[f64], want: &[f64]) {
    assert_eq!(got.len(), want.len(), "{got:?} vs {want:?}");
    for (g, w) in got.iter().zip(want) {
        assert!(
            (g - w).abs() <= 1e-12 * w.abs().max(1.0),
            "{got:?} vs {want:?}"
        );
    }
}

const READ_YAML: &str =
    "import json, sys, yaml; print(json.dumps(yaml.safe_load(open(sys.argv[1]))))";

#[test]
#[cfg_attr(
    crhf_skip_py,
    ignore = "CRHF_SKIP_PY=1 at build time: needs python3 with yaml"
)]
fn camera_info_yaml_is_ros_layout_and_matches_camera_toml() {
    require_python(
        "camera_info_yaml_is_ros_layout_and_matches_camera_toml",
        "yaml",
    );
    let dir = tempfile::tempdir().unwrap();
    let run = dir.path().join("cc");
    write_camera_calibration_run(&run, 11, &CameraSynthOptions::default()).unwrap();
    let st = Command::new(crhf_bin())
        .args(["calibrate", "camera"])
        .arg(&run)
        .status()
        .unwrap();
    assert!(st.success());
    let cam = load_camera_toml(&run.join("camera.toml")).unwrap();
    let info = run.join("camera_info.yaml");
    let out = Command::new(python())
        .args(["-c", READ_YAML])
        .arg(&info)
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let y: Value = serde_json::from_slice(&out.stdout).unwrap();
    let nums = |v: &Value| -> Vec<f64> {
        v.as_array()
            .unwrap()
            .iter()
            .map(|x| x.as_f64().unwrap())
            .collect()
    };
    assert_eq!(y["image_width"], cam.width);
    assert_eq!(y["image_height"], cam.height);
    assert!(y["camera_name"].is_string());
    assert_eq!(y["distortion_model"], "plumb_bob");
    assert_eq!(
        (
            y["camera_matrix"]["rows"].as_u64(),
            y["camera_matrix"]["cols"].as_u64()
        ),
        (Some(3), Some(3))
    );
    close(
        &nums(&y["camera_matrix"]["data"]),
        &[cam.fx, 0.0, cam.cx, 0.0, cam.fy, cam.cy, 0.0, 0.0, 1.0],
    );
    assert_eq!(y["distortion_coefficients"]["cols"], 5);
    close(&nums(&y["distortion_coefficients"]["data"]), &cam.dist);
    close(
        &nums(&y["rectification_matrix"]["data"]),
        &[1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0],
    );
    assert_eq!(
        (
            y["projection_matrix"]["rows"].as_u64(),
            y["projection_matrix"]["cols"].as_u64()
        ),
        (Some(3), Some(4))
    );
    close(
        &nums(&y["projection_matrix"]["data"]),
        &[
            cam.fx, 0.0, cam.cx, 0.0, 0.0, cam.fy, cam.cy, 0.0, 0.0, 0.0, 1.0, 0.0,
        ],
    );

    // And it imports back as the same camera.
    let back = dir.path().join("back.toml");
    let st = Command::new(crhf_bin())
        .args(["calibrate", "camera", "--import"])
        .arg(&info)
        .arg("--out")
        .arg(&back)
        .status()
        .unwrap();
    assert!(st.success());
    assert_eq!(load_camera_toml(&back).unwrap(), cam);
}
