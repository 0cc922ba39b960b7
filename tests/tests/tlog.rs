//! The MAVLink telemetry log, read back by pymavlink (tests/peers/tlog_reader.py opens it with
//! `mavutil.mavlink_connection(PATH)`, as MAVExplorer does): `crhf replay --mavlink` to a
//! pymavlink autopilot (tests/peers/landing_listener.py) writes mavlink.tlog beside its poses,
//! holding every LANDING_TARGET the autopilot received (same capture stamps, same count as the
//! stream's own counter) and the autopilot's HEARTBEATs, with monotone record stamps inside the
//! wall-clock span of the replay (docs/mavlink.md, "Telemetry log").

use crhf_calibration::calibrate_tof::synthetic;
use crhf_daemon::replay_stream::{replay_and_stream, StreamArgs};
use crhf_hw_mocks::world::RisingCamera;
use crhf_runs::synth::{dynamic_deck, flight, SceneArgs};
use crhf_tests::{json_number, peer_script, python, require_python};
use std::collections::BTreeSet;
use std::io::{BufRead, BufReader};
use std::process::{Command, Stdio};
use std::time::{SystemTime, UNIX_EPOCH};

fn wall_s() -> f64 {
    SystemTime::now()
        .duration_since(UNIX_EPOCH)
        .unwrap()
        .as_secs_f64()
}

#[test]
#[cfg_attr(
    crhf_skip_py,
    ignore = "CRHF_SKIP_PY=1 at build time: needs python3 with pymavlink"
)]
fn replay_writes_a_tlog_that_pymavlink_reads_back() {
    let name = "replay_writes_a_tlog_that_pymavlink_reads_back";
    require_python(name, "pymavlink");
    let dir = tempfile::tempdir().unwrap();
    let calib = synthetic(
        &dir.path().join("cal"),
        &SceneArgs::default(),
        RisingCamera::default(),
    )
    .unwrap();
    let run = dir.path().join("flight");
    flight(
        &run,
        &SceneArgs::default(),
        Box::new(dynamic_deck(1.2, 1.0)),
        2.0,
        "tlog test".into(),
    )
    .unwrap();
    let out = dir.path().join("replayed");
    std::fs::create_dir_all(&out).unwrap();

    let mut peer = Command::new(python())
        .arg(peer_script("landing_listener.py"))
        .args(["--idle", "1.5", "--timeout", "90"])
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
        realtime: false,
        fly: "daemon".into(),
        mavlink_config: None,
    };
    let t_start = wall_s();
    let (_, stats) = replay_and_stream(
        &run,
        Some(&calib),
        None,
        &out.join("poses.csv"),
        2,
        None,
        &args,
    )
    .unwrap();
    let t_end = wall_s();
    println!("{stats}");
    let received: BTreeSet<u64> = lines
        .map_while(Result::ok)
        .filter_map(|l| json_number(&l, "time_usec").map(|t| t as u64))
        .collect();
    assert!(peer.wait().unwrap().success());
    let sent = stats.stream.bridge.sent;
    assert!(sent >= 10, "{stats}");
    assert_eq!(
        received.len() as u64,
        sent,
        "the peer got what the stream sent"
    );

    let tlog = out.join("mavlink.tlog");
    let o = Command::new(python())
        .arg(peer_script("tlog_reader.py"))
        .arg(&tlog)
        .env("MAVLINK20", "1")
        .output()
        .unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let text = String::from_utf8(o.stdout).unwrap();
    let summary = text
        .lines()
        .find_map(|l| l.strip_prefix("SUMMARY "))
        .expect("SUMMARY");
    println!("tlog: {summary}");
    assert!(summary.contains("\"monotone\": true"), "{summary}");
    assert_eq!(json_number(summary, "bad_data"), Some(0.0), "{summary}");
    let (t0, t1) = (
        json_number(summary, "t_first").unwrap(),
        json_number(summary, "t_last").unwrap(),
    );
    assert!(
        t0 >= t_start - 1.0 && t1 <= t_end + 1.0 && t0 <= t1,
        "record stamps {t0}..{t1} outside the replay's {t_start}..{t_end}"
    );
    let mut logged_targets = BTreeSet::new();
    let mut autopilot_heartbeats = 0;
    let mut our_heartbeats = 0;
    for l in text.lines().filter(|l| l.starts_with('{')) {
        let is = |t: &str| l.contains(&format!("\"type\": \"{t}\""));
        if is("LANDING_TARGET") {
            assert!(l.contains("\"src\": [1, 191]"), "{l}");
            assert!(
                logged_targets.insert(json_number(l, "time_usec").unwrap() as u64),
                "twice: {l}"
            );
        } else if is("HEARTBEAT") && l.contains("\"src\": [1, 1]") {
            autopilot_heartbeats += 1;
        } else if is("HEARTBEAT") && l.contains("\"src\": [1, 191]") {
            our_heartbeats += 1;
        }
    }
    assert_eq!(
        logged_targets, received,
        "every target sent is in the tlog, once"
    );
    assert!(autopilot_heartbeats >= 1, "received HEARTBEATs are logged");
    assert!(our_heartbeats >= 1, "our HEARTBEATs are logged");
    // The recording's own directory keeps a live run's tlog: replaying in place writes beside it.
    assert!(!run.join("mavlink.tlog").exists());
}

#[test]
#[cfg_attr(
    crhf_skip_py,
    ignore = "CRHF_SKIP_PY=1 at build time: needs python3 with pymavlink"
)]
fn the_daemon_records_its_mavlink_traffic_as_a_tlog() {
    let name = "the_daemon_records_its_mavlink_traffic_as_a_tlog";
    require_python(name, "pymavlink");
    // `crhf sim` runs the live daemon on the mocked bench and records the flight.
    let dir = tempfile::tempdir().unwrap();
    let t_start = wall_s();
    let o = Command::new(crhf_tests::crhf_bin())
        .args(["sim", "--bench", "ideal", "--duration", "2", "--out"])
        .arg(dir.path())
        .output()
        .unwrap();
    let t_end = wall_s();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let run = dir.path().join("flight");
    let o = Command::new(python())
        .arg(peer_script("tlog_reader.py"))
        .arg(run.join("mavlink.tlog"))
        .env("MAVLINK20", "1")
        .output()
        .unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let text = String::from_utf8(o.stdout).unwrap();
    let summary = text
        .lines()
        .find_map(|l| l.strip_prefix("SUMMARY "))
        .expect("SUMMARY");
    assert!(summary.contains("\"monotone\": true"), "{summary}");
    let (t0, t1) = (
        json_number(summary, "t_first").unwrap(),
        json_number(summary, "t_last").unwrap(),
    );
    assert!(
        t0 >= t_start - 1.0 && t1 <= t_end + 1.0,
        "{t0}..{t1} vs {t_start}..{t_end}"
    );
    // The targets in the tlog are the ones the daemon recorded as sent (mavlink.csv), by
    // capture time (µs), each once.
    let logged: Vec<u64> = text
        .lines()
        .filter(|l| l.contains("\"type\": \"LANDING_TARGET\""))
        .map(|l| json_number(l, "time_usec").unwrap() as u64)
        .collect();
    let csv = std::fs::read_to_string(run.join("mavlink.csv")).unwrap();
    let recorded: BTreeSet<u64> = csv
        .lines()
        .skip(1)
        .map(|l| {
            let t: f64 = l.split(',').next().unwrap().parse().unwrap();
            (t * 1e6).round() as u64
        })
        .collect();
    assert!(recorded.len() >= 10, "{csv}");
    let logged_set: BTreeSet<u64> = logged.iter().copied().collect();
    assert_eq!(logged_set.len(), logged.len(), "a target logged twice");
    assert_eq!(logged_set, recorded);
    assert!(
        text.contains("\"type\": \"HEARTBEAT\", \"src\": [1, 191]"),
        "{summary}"
    );
}

/// `crhf run --config bench.toml` with `[mavlink] links`: a pymavlink autopilot served over TCP
/// (as SITL) and a pymavlink GCS over UDP, routed through the daemon; the run's tlog holds what
/// was sent (mavlink.csv) and what both peers said.
#[test]
#[cfg_attr(
    crhf_skip_py,
    ignore = "CRHF_SKIP_PY=1 at build time: needs python3 with pymavlink"
)]
fn crhf_run_routes_its_configured_links_and_logs_them() {
    let name = "crhf_run_routes_its_configured_links_and_logs_them";
    require_python(name, "pymavlink");
    let dir = tempfile::tempdir().unwrap();
    let calib = synthetic(
        &dir.path().join("cal"),
        &SceneArgs::default(),
        RisingCamera::default(),
    )
    .unwrap();
    let flight_dir = dir.path().join("flight");
    flight(
        &flight_dir,
        &SceneArgs::default(),
        Box::new(dynamic_deck(1.2, 1.0)),
        6.0,
        "links test".into(),
    )
    .unwrap();
    let free = || {
        std::net::TcpListener::bind("127.0.0.1:0")
            .unwrap()
            .local_addr()
            .unwrap()
            .port()
    };
    let (ap_port, gcs_port) = (free(), free());
    let peer = |url: String, role: &str, secs: &str| {
        crhf_tests::PythonPeer::spawn(
            &peer_script("mavlink_peer.py"),
            &[
                "--url".into(),
                url,
                "--role".into(),
                role.into(),
                "--duration".into(),
                secs.into(),
            ],
        )
    };
    let mut ap = peer(format!("tcpin:127.0.0.1:{ap_port}"), "autopilot", "11");
    ap.port();
    let run_dir = dir.path().join("run");
    let mut toml = format!(
        "calib = {calib:?}\nduration_s = 6.0\n[camera]\naddress = \"replay:{}\"\nwidth = 512\nheight = 512\n",
        flight_dir.display()
    );
    for _ in 0..4 {
        toml.push_str("[[tof]]\naddress = \"sim:benewake?d_m=1.2&unit=mm\"\nunit = \"mm\"\n");
    }
    toml.push_str(&format!(
        "[stewart]\naddress = \"sim:stewart\"\ncamera_height_m = 1.2\n[mavlink]\n\
         links = [\"tcp:127.0.0.1:{ap_port}\", \"udp://@:{gcs_port}\"]\nprofile = \"ardupilot\"\n\
         [record]\ndir = {run_dir:?}\n"
    ));
    let cfg = dir.path().join("bench.toml");
    std::fs::write(&cfg, toml).unwrap();
    let daemon = std::thread::spawn(move || {
        crhf_daemon::run(
            crhf_daemon::RunArgs {
                config: cfg,
                duration: None,
                force: false,
                foxglove: None,
            },
            crhf_calibration::SECTIONS,
        )
        .map_err(|e| format!("{e:#}"))
    });
    std::thread::sleep(std::time::Duration::from_millis(500));
    // The GCS is done well before the run (6 s of recording) ends, so every command it sent had a
    // daemon to cross.
    let mut gcs = peer(format!("udpout:127.0.0.1:{gcs_port}"), "gcs", "2");
    daemon.join().unwrap().expect("crhf run");
    for p in [&mut ap, &mut gcs] {
        assert!(p.child().wait().unwrap().success());
        p.drain();
    }
    let ap_sum = ap.line("SUMMARY ").expect("autopilot SUMMARY").to_string();
    let gcs_sum = gcs.line("SUMMARY ").expect("GCS SUMMARY").to_string();
    println!("autopilot {ap_sum}\ngcs {gcs_sum}");
    let csv = std::fs::read_to_string(run_dir.join("mavlink.csv")).unwrap();
    let recorded = csv.lines().skip(1).count() as f64;
    assert!(recorded >= 20.0, "{csv}");
    // Our targets reach the autopilot's link, not the GCS's; the GCS hears the autopilot; the
    // GCS's commands reach the autopilot; nothing duplicated or echoed.
    assert_eq!(
        json_number(&ap_sum, "LANDING_TARGET"),
        Some(recorded),
        "{ap_sum}"
    );
    assert_eq!(
        json_number(&gcs_sum, "LANDING_TARGET"),
        Some(0.0),
        "{gcs_sum}"
    );
    assert!(
        json_number(&gcs_sum, "1/1").unwrap_or(0.0) >= 3.0,
        "{gcs_sum}"
    );
    let commands = json_number(&gcs_sum, "commands_sent").unwrap();
    let delivered = ap
        .seen
        .iter()
        .filter(|l| l.starts_with("{\"msg\": \"COMMAND_LONG\""))
        .count() as f64;
    assert!(
        commands >= 3.0 && delivered == commands,
        "{commands} sent, {delivered} delivered"
    );
    for (p, s) in [(&ap, &ap_sum), (&gcs, &gcs_sum)] {
        assert_eq!(json_number(s, "duplicates"), Some(0.0), "{s}");
        assert!(p.seen.iter().all(|l| !l.contains("\"ECHO\"")));
    }
    // The tlog: what was sent, and what both peers said, each once.
    let o = Command::new(python())
        .arg(peer_script("tlog_reader.py"))
        .arg(run_dir.join("mavlink.tlog"))
        .env("MAVLINK20", "1")
        .output()
        .unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let text = String::from_utf8(o.stdout).unwrap();
    let count = |t: &str, src: &str| {
        text.lines()
            .filter(|l| l.contains(&format!("\"type\": \"{t}\", \"src\": {src}")))
            .count() as f64
    };
    assert_eq!(count("LANDING_TARGET", "[1, 191]"), recorded);
    assert!(count("HEARTBEAT", "[1, 1]") >= 3.0);
    assert!(count("HEARTBEAT", "[255, 190]") >= 3.0);
    assert_eq!(count("COMMAND_LONG", "[255, 190]"), commands);
}
