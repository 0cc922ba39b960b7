//! The `crhf` binary and V4L2 cameras that are not there: `probe camera` and `run` exit 69
//! (device unavailable) naming the path; a non-camera address is bad input (65). The V4L2 code is
//! in the default build, so none of these says "built without V4L2".

use std::path::Path;
use std::process::Command;

fn crhf(dir: &Path, args: &[&str]) -> (i32, String, String) {
    let out = Command::new(env!("CARGO_BIN_EXE_crhf"))
        .current_dir(dir)
        .args(args)
        .env("NO_COLOR", "1")
        .output()
        .unwrap();
    (
        out.status.code().unwrap_or(-1),
        String::from_utf8_lossy(&out.stdout).into_owned(),
        String::from_utf8_lossy(&out.stderr).into_owned(),
    )
}

#[test]
fn probe_camera_without_the_device_exits_69_naming_the_path() {
    let d = tempfile::tempdir().unwrap();
    let (code, _, err) = crhf(
        d.path(),
        &[
            "probe",
            "camera",
            "v4l2:/dev/crhf-test-no-camera",
            "--frames",
            "3",
        ],
    );
    assert_eq!(code, 69, "{err}");
    assert!(err.contains("/dev/crhf-test-no-camera"), "{err}");
    assert!(!err.contains("without V4L2"), "{err}");
}

#[test]
fn probe_camera_on_a_node_that_is_no_camera_exits_69_and_a_wrong_scheme_65() {
    let d = tempfile::tempdir().unwrap();
    let (code, _, err) = crhf(d.path(), &["probe", "camera", "v4l2:/dev/null"]);
    assert_eq!(code, 69, "{err}");
    assert!(err.contains("/dev/null is not a V4L2 device"), "{err}");
    let (code, _, err) = crhf(d.path(), &["probe", "camera", "serial:/dev/ttyUSB0:115200"]);
    assert_eq!(code, 65, "{err}");
    assert!(err.contains("not a camera address"), "{err}");
}

#[test]
fn run_with_a_missing_v4l2_camera_exits_69_naming_it() {
    let d = tempfile::tempdir().unwrap();
    let fixture =
        Path::new(env!("CARGO_MANIFEST_DIR")).join("../../tests/fixtures/tof_calibration");
    let (code, _, err) = crhf(
        d.path(),
        &[
            "calibrate",
            "tof",
            fixture.to_str().unwrap(),
            "--out",
            d.path().join("calib.toml").to_str().unwrap(),
        ],
    );
    assert_eq!(code, 0, "{err}");
    std::fs::write(
        d.path().join("bench.toml"),
        "calib = \"calib.toml\"\n[camera]\naddress = \"v4l2:/dev/crhf-test-no-camera\"\n\
         width = 512\nheight = 512\n[mavlink]\naddress = \"udpout:127.0.0.1:9\"\n",
    )
    .unwrap();
    let (code, _, err) = crhf(
        d.path(),
        &["run", "--config", "bench.toml", "--duration", "1"],
    );
    assert_eq!(code, 69, "{err}");
    assert!(err.contains("v4l2:/dev/crhf-test-no-camera"), "{err}");
    assert!(!err.contains("without V4L2"), "{err}");
}

#[test]
fn a_bad_timestamp_offset_is_bad_input_naming_the_field() {
    let d = tempfile::tempdir().unwrap();
    for v in ["nan", "inf", "5000.0"] {
        std::fs::write(
            d.path().join("bench.toml"),
            format!(
                "calib = \"calib.toml\"\n[camera]\naddress = \"v4l2:/dev/crhf-test-no-camera\"\n\
                 width = 512\nheight = 512\ntimestamp_offset_ms = {v}\n\
                 [mavlink]\naddress = \"udpout:127.0.0.1:9\"\n"
            ),
        )
        .unwrap();
        let (code, _, err) = crhf(d.path(), &["run", "--config", "bench.toml"]);
        assert_eq!(code, 65, "{v}: {err}");
        assert!(
            err.contains("bench.toml") && err.contains("camera.timestamp_offset_ms"),
            "{v}: {err}"
        );
    }
}
