//! `crhf replay --mavlink ADDR --autopilot ardupilot --realtime` against a pymavlink autopilot
//! (tests/peers/landing_listener.py): every valid estimate of the flown method reaches the
//! peer as a BODY_FRD LANDING_TARGET, at the recording's pace, with the distance of the pose
//! written to poses.csv and of the simulator's truth; invalid frames send nothing.

use crhf_calibration::calibrate_tof::{calibrate, TofCalibArgs};
use crhf_daemon::replay_stream::{replay_and_stream, StreamArgs};
use crhf_hw_mocks::world::RisingCamera;
use crhf_runs::rundir::{read_poses, read_truth};
use crhf_runs::synth::{dynamic_deck, flight, tof_calibration, SceneArgs};
use crhf_tests::{json_number, python, python_ready};
use std::io::{BufRead, BufReader};
use std::process::{Command, Stdio};

fn num(line: &str, key: &str) -> f64 {
    json_number(line, key).unwrap_or_else(|| panic!("{key} in {line}"))
}

#[test]
fn replayed_flight_reaches_a_pymavlink_autopilot_as_the_daemon_would_send_it() {
    if !python_ready(
        "replayed_flight_reaches_a_pymavlink_autopilot_as_the_daemon_would_send_it",
        "pymavlink",
    ) {
        return;
    }
    let dir = tempfile::tempdir().unwrap();
    let scene = SceneArgs::default();
    let cal = dir.path().join("cal");
    tof_calibration(&cal, &scene, RisingCamera::default()).unwrap();
    let c = calibrate(&TofCalibArgs::for_run(&cal)).unwrap();
    let calib = cal.join("calib.toml");
    c.save(&calib).unwrap();
    let run = dir.path().join("flight");
    flight(
        &run,
        &scene,
        Box::new(dynamic_deck(1.2, 1.0)),
        3.0,
        "replay_mavlink test".into(),
    )
    .unwrap();

    let script = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("peers/landing_listener.py");
    let mut peer = Command::new(python())
        .arg(script)
        .args(["--idle", "1.5", "--timeout", "60"])
        .env("MAVLINK20", "1")
        .stdout(Stdio::piped())
        .spawn()
        .unwrap();
    let mut lines = BufReader::new(peer.stdout.take().unwrap()).lines();
    let first = lines.next().unwrap().unwrap();
    let port: u16 = first
        .strip_prefix("PORT ")
        .expect(&first)
        .trim()
        .parse()
        .unwrap();

    let poses_path = run.join("poses.csv");
    let args = StreamArgs {
        mavlink: Some(format!("udpout:127.0.0.1:{port}")),
        autopilot: Some("ardupilot".into()),
        realtime: true,
        fly: "crhf".into(),
        mavlink_config: None,
    };
    let (summary, stats) =
        replay_and_stream(&run, Some(&calib), None, &poses_path, 2, &args).unwrap();
    println!("{stats}");
    let got: Vec<String> = lines.map_while(Result::ok).collect();
    assert!(peer.wait().unwrap().success());

    let poses = read_poses(&poses_path).unwrap();
    let valid: Vec<_> = poses
        .iter()
        .filter(|r| r.method == "crhf" && r.valid)
        .collect();
    assert_eq!(summary.frames, 60);
    assert!(valid.len() >= 55, "{} valid crhf frames", valid.len());
    assert_eq!(
        got.len(),
        valid.len(),
        "one LANDING_TARGET per valid estimate"
    );
    let truth = read_truth(&run.join("truth.csv")).unwrap();
    let mut last_us: Option<f64> = None;
    for (line, row) in got.iter().zip(&valid) {
        assert_eq!(num(line, "frame"), 12.0, "MAV_FRAME_BODY_FRD: {line}");
        assert_eq!(num(line, "position_valid"), 1.0, "{line}");
        let d = num(line, "distance");
        let pose = row.pose.unwrap();
        assert!(
            (d - pose.translation.vector.norm()).abs() < 1e-5,
            "{d} vs poses.csv {line}"
        );
        let tr = truth
            .iter()
            .find(|t| (t.t_s - row.t_s).abs() < 1e-6)
            .expect("truth at the frame time");
        assert!(
            (d - tr.pose.translation.vector.norm()).abs() < 2e-3,
            "{d} vs truth"
        );
        let xyz = [num(line, "x"), num(line, "y"), num(line, "z")];
        let n = (xyz[0].powi(2) + xyz[1].powi(2) + xyz[2].powi(2)).sqrt();
        assert!((n - d).abs() < 1e-4, "|xyz| {n} vs distance {d}");
        // --realtime keeps the recording's pace in time_usec (frames 50 ms apart at 20 Hz).
        let us = num(line, "time_usec");
        if let Some(prev) = last_us {
            assert!(us > prev, "time_usec not increasing");
        }
        last_us = Some(us);
    }
    // Pace: the first and last messages are as far apart as their frames were recorded.
    let first_us = num(&got[0], "time_usec");
    let span_rec = valid.last().unwrap().t_s - valid[0].t_s;
    assert!(((last_us.unwrap() - first_us) * 1e-6 - span_rec).abs() < 1e-4);
}
