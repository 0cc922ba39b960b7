//! The live view (`crhf sim --foxglove`, `crhf run --foxglove`): an independent client — Python
//! `websockets` speaking the Foxglove WebSocket protocol v1 (`foxglove.sdk.v1`, formerly
//! `foxglove.websocket.v1`; tests/peers/foxglove_client.py) — subscribes to
//! /pose/fused and /camera/image while the daemon flies the mocked bench, and every pose it gets
//! is the one the recording wrote to poses.csv for that capture time; images arrive as PNG at no
//! more than the live view's image rate.

use crhf_calibration::calibrate_tof::synthetic;
use crhf_daemon::live_view::IMAGE_HZ;
use crhf_daemon::mock_bench::{fly_live, MockBenchArgs};
use crhf_hw_mocks::world::RisingCamera;
use crhf_runs::rundir::read_poses;
use crhf_runs::synth::SceneArgs;
use crhf_tests::{peer_script, require_python, PythonPeer};
use serde_json::Value;
use std::time::{Duration, Instant};

#[test]
#[cfg_attr(
    crhf_skip_py,
    ignore = "CRHF_SKIP_PY=1 at build time: needs python3 with websockets, mcap_protobuf"
)]
fn a_websocket_client_gets_the_recorded_poses_and_rate_bounded_images_live() {
    require_python(
        "a_websocket_client_gets_the_recorded_poses_and_rate_bounded_images_live",
        "websockets, mcap_protobuf",
    );
    let dir = tempfile::tempdir().unwrap();
    let scene = SceneArgs::default();
    let calib = synthetic(&dir.path().join("cal"), &scene, RisingCamera::default()).unwrap();
    let port = std::net::TcpListener::bind("127.0.0.1:0")
        .unwrap()
        .local_addr()
        .unwrap()
        .port();
    let duration = 4.0;
    let bench = MockBenchArgs {
        foxglove: Some(format!("127.0.0.1:{port}")),
        ..MockBenchArgs::flight(scene, duration)
    };
    // The client waits for the server and reads until it closes (the run's end).
    let mut peer = PythonPeer::spawn(
        &peer_script("foxglove_client.py"),
        &[
            format!("ws://127.0.0.1:{port}"),
            "100000".into(),
            "100000".into(),
            "60".into(),
        ],
    );
    let run = dir.path().join("flight");
    let rt = crhf_daemon::runtime().unwrap();
    let (r, _) = rt.block_on(fly_live(&bench, &calib, &run)).unwrap();
    assert!(r.frames_estimated > 40, "{} frames", r.frames_estimated);
    let deadline = Instant::now() + Duration::from_secs(20);
    while peer.child().try_wait().unwrap().is_none() && Instant::now() < deadline {
        std::thread::sleep(Duration::from_millis(100));
    }
    peer.drain();
    let lines: Vec<Value> = peer
        .seen
        .iter()
        .map(|l| serde_json::from_str(l).unwrap_or_else(|e| panic!("{l}: {e}")))
        .collect();
    assert!(
        lines.iter().any(|l| l["connected"] == "foxglove.sdk.v1"),
        "{lines:?}"
    );
    assert!(lines
        .iter()
        .any(|l| l["advertised"] == "/pose/fused" && l["schema"] == "foxglove.PoseInFrame"));
    let done = lines
        .iter()
        .find(|l| l["done"] == true)
        .expect("client ended");

    let rows: Vec<_> = read_poses(&run.join("poses.csv"))
        .unwrap()
        .into_iter()
        .filter(|p| p.method == "fused" && p.valid)
        .collect();
    let poses: Vec<&Value> = lines
        .iter()
        .filter(|l| l["topic"] == "/pose/fused")
        .collect();
    // Connected within the run's first seconds: most of the flight's poses arrive.
    assert!(
        poses.len() as f64 > 0.3 * rows.len() as f64,
        "{} poses live of {} recorded",
        poses.len(),
        rows.len()
    );
    for p in &poses {
        assert_eq!(p["frame_id"], "camera");
        let t = p["t_ns"].as_f64().unwrap() / 1e9;
        let row = rows
            .iter()
            .find(|r| (r.t_s - t).abs() < 1e-6)
            .unwrap_or_else(|| panic!("live pose at {t} s is not in poses.csv"));
        let got: Vec<f64> = p["pose"]
            .as_array()
            .unwrap()
            .iter()
            .map(|v| v.as_f64().unwrap())
            .collect();
        let pose = row.pose.unwrap();
        let tv = pose.translation.vector;
        let q = crhf_estimator::pose::quat_wxyz(&pose);
        let want = [tv.x, tv.y, tv.z, q[0], q[1], q[2], q[3]];
        for k in 0..7 {
            assert!(
                (got[k] - want[k]).abs() < 1e-6,
                "t {t}: field {k} live {} recorded {}",
                got[k],
                want[k]
            );
        }
    }

    let images: Vec<&Value> = lines
        .iter()
        .filter(|l| l["topic"] == "/camera/image")
        .collect();
    assert!(images.len() >= 3, "{} images", images.len());
    assert!(
        (images.len() as f64) <= IMAGE_HZ * duration + 1.0,
        "{} images in {duration} s: not rate bounded",
        images.len()
    );
    for w in images.windows(2) {
        let dt = (w[1]["t_ns"].as_f64().unwrap() - w[0]["t_ns"].as_f64().unwrap()) / 1e9;
        assert!(dt >= 1.0 / IMAGE_HZ - 1e-6, "images {dt} s apart");
    }
    assert!(images
        .iter()
        .all(|i| i["png"] == true && i["format"] == "png"));
    assert_eq!(done["poses"].as_u64().unwrap(), poses.len() as u64);
}
