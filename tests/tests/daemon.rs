//! The daemon against the mocked bench (issue 5): `crhf sim`'s live path — PTY ToF sensors and a
//! PTY Stewart controller driven by the real drivers, the renderer drawing the deck where the
//! Stewart mock's legs put it, MAVLink to a loopback UDP peer — checked against simulator truth,
//! the recording against docs/run-directory.md and against `crhf replay`, and the fault drills.
//!
//! One test function: the drills share a calibration, and the last one sends this process SIGINT.

use crhf_cli::sim::{simulate, SimArgs};
use crhf_daemon::mock_bench::{fly_live, MockBenchArgs};
use crhf_runs::rundir::{read_poses, RunDir};
use crhf_runs::synth::SceneArgs;
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

fn args(out: &Path, duration: f64) -> SimArgs {
    SimArgs {
        out: out.to_path_buf(),
        offline: false,
        force: false,
        live_cal: Default::default(),
        // The exact model: this test holds the daemon's machinery (recording, replay bit for
        // bit, faults); tests/realistic_bench.rs flies the realistic one.
        bench: MockBenchArgs::flight(
            SceneArgs {
                bench: Some("ideal".into()),
                ..SceneArgs::default()
            },
            duration,
        ),
    }
}

/// mavlink.csv rows: (t_capture, t_sent, degradation).
fn mavlink_rows(dir: &Path) -> Vec<(f64, f64, String)> {
    let text = std::fs::read_to_string(dir.join("mavlink.csv")).unwrap();
    let mut lines = text.lines();
    assert_eq!(lines.next().unwrap(), crhf_daemon::recorder::MAVLINK_HEADER);
    lines
        .map(|l| {
            let f: Vec<&str> = l.split(',').collect();
            (
                f[0].parse().unwrap(),
                f[1].parse().unwrap(),
                f[3].to_string(),
            )
        })
        .collect()
}

/// poses.csv lines by method, as text (bit-for-bit comparison).
fn pose_lines(path: &Path) -> BTreeMap<String, Vec<String>> {
    let text = std::fs::read_to_string(path).unwrap();
    let mut by: BTreeMap<String, Vec<String>> = BTreeMap::new();
    for l in text.lines().skip(1) {
        let m = l.split(',').nth(2).unwrap().to_string();
        by.entry(m).or_default().push(l.to_string());
    }
    by
}

fn check_run_dir(dir: &Path, estimated: u64) -> RunDir {
    let run =
        RunDir::open(dir).expect("the recording is a valid docs/run-directory.md run directory");
    assert_eq!(
        run.frames.len() as u64,
        estimated,
        "one frames.csv row per estimated frame"
    );
    for f in &run.frames {
        assert!(dir.join(&f.file).is_file(), "{} missing", f.file);
    }
    assert!(run.meta.tag.is_some() && run.meta.rig.as_ref().unwrap().sensors.len() == 4);
    assert!(dir.join("calib.toml").is_file() && dir.join("estimator.toml").is_file());
    let poses = read_poses(&dir.join("poses.csv")).unwrap();
    let methods = pose_lines(&dir.join("poses.csv"));
    assert!(
        methods.contains_key("crhf") && methods.contains_key("atda"),
        "{}: methods {:?}, {} frames estimated",
        dir.display(),
        methods.keys().collect::<Vec<_>>(),
        estimated
    );
    for (m, rows) in &methods {
        assert_eq!(rows.len() as u64, estimated, "one {m} row per frame");
    }
    assert_eq!(poses.len(), methods.values().map(Vec::len).sum::<usize>());
    run
}

#[test]
fn daemon_on_the_mocked_bench() {
    let tmp = tempfile::tempdir().unwrap();

    // 1. Nominal flight: accuracy, coverage, MAVLink, homing, recording, replay bit for bit.
    let out = tmp.path().join("nominal");
    let dur = 6.0;
    let a = args(&out, dur);
    let o = simulate(&a).unwrap();
    let r = o.daemon.as_ref().unwrap();
    let rate = a.bench.scene.rate;
    assert!(
        r.frames_estimated as f64 >= 0.7 * dur * rate,
        "{} frames estimated in {dur} s at {rate} Hz",
        r.frames_estimated
    );
    // The daemon's output (fused, else CRHF, else ATDA) is valid on ≥ 95 % of frames; CRHF itself needs the
    // ToF readings in time, which a starved host can miss (100 % on an idle machine).
    let flight_poses = read_poses(&out.join("flight/poses.csv")).unwrap();
    let valid_frames: std::collections::BTreeSet<u64> = flight_poses
        .iter()
        .filter(|p| {
            matches!(p.method.as_str(), "fused" | "crhf" | "atda")
                && p.valid
                && p.mode.as_deref() != Some("plane_only")
        })
        .map(|p| p.frame)
        .collect();
    assert!(
        valid_frames.len() as f64 >= 0.95 * r.frames_estimated as f64,
        "output valid on {} of {} frames",
        valid_frames.len(),
        r.frames_estimated
    );
    assert!(
        r.crhf_valid as f64 >= 0.85 * r.frames_estimated as f64,
        "crhf valid on {} of {} frames",
        r.crhf_valid,
        r.frames_estimated
    );
    let crhf = o.accuracy.iter().find(|m| m.method == "crhf").unwrap();
    for k in 0..3 {
        assert!(
            crhf.mae_t[k] < 1.0e-3,
            "crhf MAE axis {k}: {} m",
            crhf.mae_t[k]
        );
        assert!(
            crhf.mae_r[k].to_degrees() < 0.3,
            "crhf MAE angle {k}: {}°",
            crhf.mae_r[k].to_degrees()
        );
    }
    assert_eq!(r.homed, Some(true), "platform homed at the end");
    // The camera turned off for the shutdown (while the platform homes) is not a stalled camera.
    let stalls: Vec<_> = r
        .health
        .iter()
        .filter(|e| e.source == "camera" && e.detail.contains("no frame"))
        .collect();
    assert!(stalls.is_empty(), "camera stalls reported: {stalls:?}");
    // Every estimate is accounted for: sent, not sent by the bridge, or refused as stale here
    // (the cores are shared, so how many go stale under load is counted, not asserted).
    assert_eq!(
        r.targets_sent + r.targets_suppressed + r.stale_refused + r.not_sent_stopping,
        r.frames_estimated
    );
    let two_periods = 2.0 / rate;
    assert!(
        r.max_sent_age_s <= two_periods,
        "sent a target {} s old",
        r.max_sent_age_s
    );
    let peer = o.peer_landing_targets.unwrap();
    assert_eq!(
        peer, r.targets_sent,
        "the loopback peer got every LANDING_TARGET"
    );
    assert!(
        peer as f64 >= 0.5 * r.frames_estimated as f64,
        "{peer} LANDING_TARGETs for {} frames",
        r.frames_estimated
    );
    let flight = out.join("flight");
    let run = check_run_dir(&flight, r.frames_estimated);
    let mav = mavlink_rows(&flight);
    assert_eq!(mav.len() as u64, r.targets_sent);
    for (tc, ts, _) in &mav {
        assert!(
            ts - tc >= 0.0 && ts - tc <= two_periods,
            "stale target: captured {tc}, sent {ts}"
        );
    }
    // FK truth at the feedback rate; all four sensors at their rate.
    let truth = run.truth.as_ref().unwrap();
    assert!(
        truth.len() as f64 > 0.8 * 100.0 * dur,
        "{} truth rows",
        truth.len()
    );
    for s in 1..=4u8 {
        let n = run
            .ranges
            .iter()
            .filter(|x| x.sensor == s && x.d_m.is_some())
            .count();
        assert!(n as f64 > 0.8 * 100.0 * dur, "sensor {s}: {n} readings");
    }
    // Replay through `crhf replay`'s code: the same poses, bit for bit.
    let replayed = tmp.path().join("replayed.csv");
    crhf_runs::replay::replay_to_file(
        &flight,
        None,
        Some(&flight.join("estimator.toml")),
        &replayed,
        2,
    )
    .unwrap();
    let live = pose_lines(&flight.join("poses.csv"));
    let again = pose_lines(&replayed);
    assert_eq!(
        live.keys().collect::<Vec<_>>(),
        again.keys().collect::<Vec<_>>()
    );
    for (m, rows) in &live {
        assert_eq!(rows, &again[m], "{m}: replay differs from the live run");
    }
    let calib = out.join("tof_calibration/calib.toml");

    let rt = crhf_daemon::runtime().unwrap();

    // 1b. A pymavlink autopilot (tests/peers/landing_listener.py) gets every LANDING_TARGET the
    //     daemon wrote, at the frame rate, in the ArduPilot profile's form.
    let script = Path::new(env!("CARGO_MANIFEST_DIR")).join("peers/landing_listener.py");
    let python = std::env::var("CRHF_PYTHON").unwrap_or_else(|_| "python3".into());
    let mut listener = std::process::Command::new(python)
        .arg(script)
        .args(["--idle", "1.5", "--timeout", "60"])
        .env("MAVLINK20", "1")
        .stdout(std::process::Stdio::piped())
        .spawn()
        .expect("python3 with pymavlink (scripts/test.sh installs it)");
    let mut lines =
        std::io::BufRead::lines(std::io::BufReader::new(listener.stdout.take().unwrap()));
    let first = lines.next().unwrap().unwrap();
    let port: u16 = first
        .strip_prefix("PORT ")
        .expect(&first)
        .trim()
        .parse()
        .unwrap();
    let mut a = args(&tmp.path().join("pymavlink"), 4.0);
    a.bench.mavlink = Some(format!("udpout:127.0.0.1:{port}"));
    let dir = tmp.path().join("pymavlink/flight");
    let (r, _) = rt.block_on(fly_live(&a.bench, &calib, &dir)).unwrap();
    let got: Vec<String> = lines.map_while(Result::ok).collect();
    assert!(listener.wait().unwrap().success());
    assert_eq!(
        got.len() as u64,
        r.targets_sent,
        "pymavlink saw every LANDING_TARGET"
    );
    assert!(
        got.len() as f64 >= 0.5 * 4.0 * rate,
        "{} LANDING_TARGETs in 4 s at {rate} Hz",
        got.len()
    );
    for l in &got {
        assert!(l.contains("\"position_valid\": 1"), "{l}");
        assert!(l.contains("\"type\": 2"), "vision fiducial: {l}");
    }

    // 2. ToF sensors pulled one, then the rest: three-sensor planes, then ATDA; nothing stale.
    let mut a = args(&tmp.path().join("tof"), 6.0);
    a.bench.kill_tof = vec![(1, 2.0), (2, 4.0), (3, 4.0), (4, 4.0)];
    let dir = tmp.path().join("tof/flight");
    let (r, _) = rt.block_on(fly_live(&a.bench, &calib, &dir)).unwrap();
    assert_eq!(r.tof_lost, vec![1, 2, 3, 4]);
    let run = check_run_dir(&dir, r.frames_estimated);
    let t0 = run.frames[0].t_s;
    let poses = read_poses(&dir.join("poses.csv")).unwrap();
    let mode_at = |m: &str, lo: f64, hi: f64| -> Vec<String> {
        poses
            .iter()
            .filter(|p| p.method == m && p.t_s > t0 + lo && p.t_s < t0 + hi)
            .map(|p| p.mode.clone().unwrap_or_default())
            .collect()
    };
    let before = mode_at("crhf", 0.5, 1.8);
    assert!(before.iter().all(|m| m == "full"), "{before:?}");
    let three = mode_at("crhf", 2.5, 3.8);
    assert!(
        !three.is_empty() && three.iter().all(|m| m == "degraded"),
        "{three:?}"
    );
    let none = mode_at("crhf", 4.6, 5.8);
    assert!(
        !none.is_empty() && none.iter().all(|m| m == "no_plane"),
        "{none:?}"
    );
    let atda = mode_at("atda", 4.6, 5.8);
    assert!(
        atda.iter().all(|m| m == "full"),
        "ATDA carries on: {atda:?}"
    );
    let mav = mavlink_rows(&dir);
    let deg = |lo: f64, hi: f64| -> Vec<&str> {
        mav.iter()
            .filter(|(tc, _, _)| *tc > t0 + lo && *tc < t0 + hi)
            .map(|(_, _, d)| d.as_str())
            .collect()
    };
    assert!(deg(2.5, 3.8).iter().all(|d| *d == "reduced-range"));
    let late = deg(4.6, 5.8);
    assert!(
        !late.is_empty() && late.iter().all(|d| *d == "camera-only"),
        "{late:?}"
    );
    for (tc, ts, _) in &mav {
        assert!(
            ts - tc <= two_periods,
            "stale target: captured {tc}, sent {ts}"
        );
    }
    assert_eq!(r.homed, Some(true));

    // 3. Stewart controller pulled mid-profile: the profile stops with a fault, streaming goes on.
    let mut a = args(&tmp.path().join("stewart"), 5.0);
    a.bench.kill_stewart = Some(2.0);
    let dir = tmp.path().join("stewart/flight");
    let (r, _) = rt.block_on(fly_live(&a.bench, &calib, &dir)).unwrap();
    assert_eq!(r.profile_completed, Some(false));
    assert!(r.platform_fault.is_some(), "{r}");
    assert_eq!(r.homed, Some(false), "a pulled controller cannot be homed");
    let run = check_run_dir(&dir, r.frames_estimated);
    let t0 = run.frames[0].t_s;
    let after = run.frames.iter().filter(|f| f.t_s > t0 + 2.5).count();
    assert!(
        after as f64 > 0.5 * 2.5 * rate,
        "streaming continued: {after} frames after the pull; {r}"
    );
    let sent_after = mavlink_rows(&dir).iter().filter(|m| m.0 > t0 + 2.5).count();
    assert!(sent_after > 0, "targets still sent after the pull; {r}");

    // 4. `crhf run --config`: a replay camera over the nominal recording, simulated ToF sensors
    //    and controller by address, MAVLink to a UDP socket here, a recording; no profile.
    let peer = std::net::UdpSocket::bind("127.0.0.1:0").unwrap();
    peer.set_read_timeout(Some(std::time::Duration::from_millis(200)))
        .unwrap();
    let port = peer.local_addr().unwrap().port();
    let run_dir = tmp.path().join("run-rec");
    let cfg_path = tmp.path().join("bench.toml");
    let mut toml = format!(
        "calib = {calib:?}\nduration_s = 3.0\n[camera]\naddress = \"replay:{}\"\nwidth = 512\nheight = 512\n",
        flight.display()
    );
    for _ in 0..4 {
        toml.push_str("[[tof]]\naddress = \"sim:benewake?d_m=1.2&unit=mm\"\nunit = \"mm\"\n");
    }
    toml.push_str(&format!(
        "[stewart]\naddress = \"sim:stewart\"\ncamera_height_m = 1.2\n[mavlink]\naddress = \"udpout:127.0.0.1:{port}\"\nprofile = \"ardupilot\"\n[record]\ndir = {run_dir:?}\n[status]\ninterval_s = 1.0\n"
    ));
    std::fs::write(&cfg_path, toml).unwrap();
    let counter = std::thread::spawn(move || {
        let mut buf = [0u8; 2048];
        let mut n = 0;
        let t0 = std::time::Instant::now();
        while t0.elapsed().as_secs_f64() < 8.0 {
            if let Ok(len) = peer.recv(&mut buf) {
                // MAVLink 2 frames: 0xFD, len, flags, …, msgid (3 bytes LE) at offset 7.
                if len > 10 && buf[0] == 0xFD && buf[7] == 149 && buf[8] == 0 && buf[9] == 0 {
                    n += 1;
                }
            }
        }
        n
    });
    crhf_daemon::run(
        crhf_daemon::RunArgs {
            config: cfg_path,
            duration: None,
            force: false,
            foxglove: None,
        },
        crhf_calibration::SECTIONS,
    )
    .expect("crhf run --config bench.toml");
    let received = counter.join().unwrap();
    let rec = RunDir::open(&run_dir).expect("crhf run recorded a run directory");
    assert!(
        rec.frames.len() >= 30,
        "{} frames recorded",
        rec.frames.len()
    );
    assert!(
        rec.ranges.len() >= 4 * 150,
        "{} ranges recorded",
        rec.ranges.len()
    );
    assert!(!rec.truth.as_ref().unwrap().is_empty(), "FK truth recorded");
    assert!(received >= 20, "{received} LANDING_TARGETs from crhf run");
    let bad = std::fs::read_to_string(tmp.path().join("bench.toml"))
        .unwrap()
        .replace("camera_height_m", "camera_heigth_m");
    std::fs::write(tmp.path().join("bad.toml"), bad).unwrap();
    let e = crhf_daemon::run(
        crhf_daemon::RunArgs {
            config: tmp.path().join("bad.toml"),
            duration: None,
            force: false,
            foxglove: None,
        },
        &[],
    )
    .unwrap_err();
    assert!(format!("{e:#}").contains("camera_heigth_m"), "{e:#}");

    // 5. SIGINT mid-run: stop sending, home, a complete recording.
    let mut a = args(&tmp.path().join("sigint"), 30.0);
    a.bench.status_every = 1.0;
    let dir: PathBuf = tmp.path().join("sigint/flight");
    let pid = std::process::id();
    let watch = dir.join("poses.csv");
    let killer = std::thread::spawn(move || {
        // SIGINT once the daemon has recorded a couple of seconds of frames.
        let t0 = std::time::Instant::now();
        while t0.elapsed().as_secs() < 60 {
            let n = std::fs::read_to_string(&watch)
                .map(|t| t.lines().count())
                .unwrap_or(0);
            if n > 3 * 40 {
                break;
            }
            std::thread::sleep(std::time::Duration::from_millis(100));
        }
        std::process::Command::new("kill")
            .args(["-INT", &pid.to_string()])
            .status()
            .unwrap();
    });
    let (r, _) = rt.block_on(fly_live(&a.bench, &calib, &dir)).unwrap();
    killer.join().unwrap();
    assert_eq!(r.stop_reason, "signal");
    assert!(r.elapsed_s < 25.0, "{r}");
    assert!(r.frames_estimated >= 30, "{r}");
    assert_eq!(r.homed, Some(true));
    check_run_dir(&dir, r.frames_estimated);
    let mav = mavlink_rows(&dir);
    assert_eq!(mav.len() as u64, r.targets_sent);
}
