//! `crhf replay --mavlink ADDR --autopilot ardupilot` against a pymavlink autopilot
//! (tests/peers/landing_listener.py, which keeps TIMESYNC as an autopilot does): the replayed
//! flight goes out through the daemon's one target gate, each LANDING_TARGET stamped with its
//! frame's recorded capture time.
//!
//! - `--realtime`: every valid estimate of the flown method reaches the peer as a BODY_FRD
//!   LANDING_TARGET at the recording's pace, with the distance of the pose written to poses.csv
//!   and of the simulator's truth, fresh on the peer's clock.
//! - As fast as it goes, over an occlusion longer than the coasting limit: nothing for a frame
//!   whose tag was hidden longer than that, coasting within it, nothing predicted at all under
//!   `max_degradation = "camera-only"`, and no stamp later than its frame's capture time.
//!
//! The two run one at a time (the realtime one is paced; two replays side by side on two cores
//! would make it late) and share one ToF calibration.

use crhf_calibration::calibrate_tof::synthetic;
use crhf_daemon::replay_stream::{replay_and_stream, ReplayStreamStats, StreamArgs};
use crhf_estimator::{Image, PixelFormat};
use crhf_hw_mocks::world::RisingCamera;
use crhf_runs::replay::ReplaySummary;
use crhf_runs::rundir::{read_poses, read_truth, save_png, PoseRow, RunDir};
use crhf_runs::synth::{dynamic_deck, flight, SceneArgs};
use crhf_tests::{json_number, python, require_python};
use std::io::{BufRead, BufReader};
use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};
use std::sync::{Mutex, OnceLock};

/// The tracker's default `max_occlusion_s`: the gate's coasting limit.
const COAST_LIMIT_S: f64 = 0.25;

fn num(line: &str, key: &str) -> f64 {
    json_number(line, key).unwrap_or_else(|| panic!("{key} in {line}"))
}

/// The working directory and the calibration both tests share.
fn calibration() -> &'static (tempfile::TempDir, PathBuf) {
    static CALIB: OnceLock<(tempfile::TempDir, PathBuf)> = OnceLock::new();
    CALIB.get_or_init(|| {
        let dir = tempfile::tempdir().expect("temp dir");
        let calib = synthetic(
            &dir.path().join("cal"),
            &SceneArgs::default(),
            RisingCamera::default(),
        )
        .unwrap();
        (dir, calib)
    })
}

/// One replay at a time.
static SERIAL: Mutex<()> = Mutex::new(());

/// A 3 s dynamic-deck flight (60 frames at 20 Hz) in `dir/name`.
fn synth_flight(dir: &Path, name: &str) -> PathBuf {
    let run = dir.join(name);
    flight(
        &run,
        &SceneArgs::default(),
        Box::new(dynamic_deck(1.2, 1.0)),
        3.0,
        "replay_mavlink test".into(),
    )
    .unwrap();
    run
}

/// Hide the tag from `from_s` for `len_s`: those frames' images become black (the ToF ranges
/// stay), as the accuracy bench's occlusion scene does.
fn occlude(run: &Path, from_s: f64, len_s: f64) -> usize {
    let rd = RunDir::open(run).unwrap();
    let (w, h) = (rd.meta.camera.width, rd.meta.camera.height);
    let black = Image::new(w, h, PixelFormat::Gray8);
    let mut n = 0;
    for f in &rd.frames {
        if f.t_s >= from_s - 1e-9 && f.t_s < from_s + len_s - 1e-9 {
            save_png(&run.join(&f.file), &black).unwrap();
            n += 1;
        }
    }
    n
}

/// Replay `run` to a fresh pymavlink peer; the peer's JSON lines, one per LANDING_TARGET.
fn replay_to_peer(
    run: &Path,
    poses: &Path,
    realtime: bool,
    fly: &str,
    mavlink_config: Option<PathBuf>,
) -> (ReplaySummary, ReplayStreamStats, Vec<String>) {
    let (_, calib) = calibration();
    let script = Path::new(env!("CARGO_MANIFEST_DIR")).join("peers/landing_listener.py");
    // Idle long enough to outlast a stretch of frames that send nothing (the occlusion).
    let mut peer = Command::new(python())
        .arg(script)
        .args(["--idle", "3.0", "--timeout", "90"])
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
    let args = StreamArgs {
        mavlink: Some(format!("udpout:127.0.0.1:{port}")),
        autopilot: Some("ardupilot".into()),
        realtime,
        fly: fly.into(),
        mavlink_config,
    };
    let (summary, stats) =
        replay_and_stream(run, Some(calib), None, poses, 2, None, &args).unwrap();
    println!("{stats}");
    let got: Vec<String> = lines.map_while(Result::ok).collect();
    assert!(peer.wait().unwrap().success());
    (summary, stats, got)
}

/// The received target as the peer saw it: `time_usec` (s), and the same time mapped onto the
/// peer's clock through its TIMESYNC offset and back again (what an autopilot believes the
/// capture time was, on the sender's clock).
fn stamps(line: &str) -> (f64, f64) {
    let time_s = num(line, "time_usec") * 1e-6;
    let offset = json_number(line, "offset_s")
        .unwrap_or_else(|| panic!("no TIMESYNC reply before this target: {line}"));
    let on_peer_clock = num(line, "t_capture_peer");
    assert!((on_peer_clock + offset - time_s).abs() < 1e-6, "{line}");
    (time_s, on_peer_clock + offset)
}

/// The frame whose pose (any method) the target carries: body FRD x y z (default mount) against
/// every pose in poses.csv; `None` when no frame's pose matches.
fn frame_of<'a>(line: &str, poses: &'a [PoseRow]) -> Option<&'a PoseRow> {
    let body = nalgebra::Vector3::new(num(line, "x"), num(line, "y"), num(line, "z"));
    let mount = crhf_bridge::frames::Mount::default();
    let hits: Vec<&PoseRow> = poses
        .iter()
        .filter(|r| {
            r.pose.is_some_and(|p| {
                (mount.body_from_camera * p.translation.vector - body).norm() < 2e-5
            })
        })
        .collect();
    if let Some(h) = hits.first() {
        assert!(
            hits.iter().all(|r| r.frame == h.frame),
            "target matches poses of several frames: {line}"
        );
    }
    hits.first().copied()
}

#[test]
#[cfg_attr(
    crhf_skip_py,
    ignore = "CRHF_SKIP_PY=1 at build time: needs python3 with pymavlink"
)]
fn replayed_flight_reaches_a_pymavlink_autopilot_as_the_daemon_would_send_it() {
    require_python(
        "replayed_flight_reaches_a_pymavlink_autopilot_as_the_daemon_would_send_it",
        "pymavlink",
    );
    let _one = SERIAL.lock().unwrap_or_else(|p| p.into_inner());
    let dir = tempfile::tempdir().unwrap();
    let run = synth_flight(dir.path(), "flight");
    let poses_path = run.join("poses.csv");
    let (summary, _, got) = replay_to_peer(&run, &poses_path, true, "crhf", None);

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
        // Stamped with the frame's recorded capture time, on the clock TIMESYNC answers on.
        let (time_s, via_timesync) = stamps(line);
        assert!(
            (via_timesync - row.t_s).abs() < 1e-6,
            "stamp {via_timesync} for frame {} recorded at {}",
            row.frame,
            row.t_s
        );
        // Fresh on the autopilot's clock: arrival − capture, both on its clock (within the
        // few milliseconds a Python peer's TIMESYNC estimate is good for).
        let age = num(line, "t_recv") - num(line, "t_capture_peer");
        assert!(
            (-0.01..0.25).contains(&age),
            "age {age} s on the peer: {line}"
        );
        let us = time_s * 1e6;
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

#[test]
#[cfg_attr(
    crhf_skip_py,
    ignore = "CRHF_SKIP_PY=1 at build time: needs python3 with pymavlink"
)]
fn an_occlusion_past_the_coasting_limit_sends_nothing_and_no_stamp_is_late() {
    require_python(
        "an_occlusion_past_the_coasting_limit_sends_nothing_and_no_stamp_is_late",
        "pymavlink",
    );
    let _one = SERIAL.lock().unwrap_or_else(|p| p.into_inner());
    let dir = tempfile::tempdir().unwrap();
    let run = synth_flight(dir.path(), "occluded");
    let (from_s, len_s) = (1.0, 0.8);
    assert_eq!(occlude(&run, from_s, len_s), 16);
    let hidden_for =
        |t: f64| (t >= from_s - 1e-9 && t < from_s + len_s - 1e-9).then_some(t - from_s);

    // As fast as frames are estimated, flying what the daemon flies.
    let poses_path = run.join("poses.csv");
    let (summary, stats, got) = replay_to_peer(&run, &poses_path, false, "daemon", None);
    assert_eq!(summary.frames, 60);
    let poses = read_poses(&poses_path).unwrap();
    // The estimator did see the occlusion: fused is plane-only (a pose with x, y, yaw
    // predicted) at its start, while the prediction is within its bounds, then invalid — what
    // the old replay path sent as a nominal target.
    let plane_only = poses
        .iter()
        .filter(|r| r.method == "fused" && r.pose.is_some())
        .filter(|r| r.mode.as_deref() == Some("plane_only"))
        .count();
    assert!(plane_only >= 1, "{plane_only} plane-only fused frames");
    let stale = poses
        .iter()
        .filter(|r| r.method == "fused" && r.valid && hidden_for(r.t_s).is_some())
        .filter(|r| r.mode.as_deref() != Some("plane_only"))
        .count();
    assert_eq!(stale, 0, "valid fused rows without the tag, not flagged");
    let mut sent_frames = Vec::new();
    for line in &got {
        let row = frame_of(line, &poses)
            .unwrap_or_else(|| panic!("a target that is no frame's pose: {line}"));
        let (_, via_timesync) = stamps(line);
        assert!(
            via_timesync <= row.t_s + 1e-6,
            "frame {} captured at {} stamped later, {via_timesync}",
            row.frame,
            row.t_s
        );
        assert!(
            (via_timesync - row.t_s).abs() < 1e-6,
            "frame {} captured at {} stamped {via_timesync}",
            row.frame,
            row.t_s
        );
        assert_eq!(num(line, "position_valid"), 1.0, "{line}");
        if let Some(h) = hidden_for(row.t_s) {
            assert!(
                h <= COAST_LIMIT_S + 1e-9,
                "frame {} (tag hidden {h:.2} s, limit {COAST_LIMIT_S} s) was sent: {line}",
                row.frame
            );
        }
        sent_frames.push(row.t_s);
    }
    // Within the limit the tracker's prediction goes out (coasting), past it nothing.
    let coasted = sent_frames
        .iter()
        .filter(|t| hidden_for(**t).is_some())
        .count();
    assert!(coasted >= 1, "no coasting target inside the limit");
    let visible = 60 - 16;
    let sent_visible = sent_frames.len() - coasted;
    assert!(
        sent_visible as f64 >= 0.9 * visible as f64,
        "{sent_visible} of {visible} frames with the tag in view sent"
    );
    let past_limit = (0..60)
        .map(|k| k as f64 / 20.0)
        .filter(|t| hidden_for(*t).is_some_and(|h| h > COAST_LIMIT_S + 1e-9))
        .count();
    assert!(
        stats.refused.get("no_target").copied().unwrap_or(0) >= past_limit as u64,
        "{past_limit} frames past the limit, refused {:?}",
        stats.refused
    );

    // max_degradation = camera-only: nothing predicted goes out at all, not even within the limit.
    let cfg = dir.path().join("mavlink.toml");
    std::fs::write(&cfg, "[mavlink]\nmax_degradation = \"camera-only\"\n").unwrap();
    let strict_poses = dir.path().join("poses-strict.csv");
    let (_, stats, got) = replay_to_peer(&run, &strict_poses, false, "daemon", Some(cfg));
    let poses = read_poses(&strict_poses).unwrap();
    for line in &got {
        let row = frame_of(line, &poses).expect("a frame's pose");
        assert!(
            hidden_for(row.t_s).is_none(),
            "frame {} with the tag hidden was sent under max_degradation = camera-only",
            row.frame
        );
    }
    assert!(
        got.len() as f64 >= 0.9 * visible as f64,
        "{} sent",
        got.len()
    );
    assert!(
        stats.refused.get("degraded").copied().unwrap_or(0) >= 1,
        "coasting refused as degraded: {:?}",
        stats.refused
    );
}
