//! `crhf run` under a service manager: with `NOTIFY_SOCKET` and `WATCHDOG_USEC` set it sends
//! `READY=1`, pings `WATCHDOG=1` while its camera delivers, stops pinging (and says why in
//! `STATUS=`) while the camera is stalled, pings again when frames return, and ends with
//! `STOPPING=1`. The camera is a replayed recording with a 1.4 s hole between two frames.

use std::os::unix::net::UnixDatagram;
use std::path::Path;
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

fn crhf(dir: &Path, args: &[&str]) -> Command {
    let mut c = Command::new(env!("CARGO_BIN_EXE_crhf"));
    c.current_dir(dir).args(args).env("NO_COLOR", "1");
    c
}

#[test]
fn run_notifies_ready_and_pings_the_watchdog_only_while_the_camera_delivers() {
    let d = tempfile::tempdir().unwrap();
    let fixtures = Path::new(env!("CARGO_MANIFEST_DIR")).join("../../tests/fixtures");
    let out = crhf(
        d.path(),
        &[
            "calibrate",
            "tof",
            fixtures.join("tof_calibration").to_str().unwrap(),
            "--out",
            "calib.toml",
        ],
    )
    .output()
    .unwrap();
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    // The flight fixture with its third frame 1.4 s late (and four more after it).
    let run = d.path().join("flight");
    std::fs::create_dir_all(run.join("frames")).unwrap();
    for f in ["run.toml", "ranges.csv", "truth.csv"] {
        std::fs::copy(fixtures.join("flight").join(f), run.join(f)).unwrap();
    }
    for e in std::fs::read_dir(fixtures.join("flight/frames")).unwrap() {
        let e = e.unwrap();
        std::fs::copy(e.path(), run.join("frames").join(e.file_name())).unwrap();
    }
    let frames = std::fs::read_to_string(fixtures.join("flight/frames.csv")).unwrap();
    assert!(frames.contains("\n2,0.100000,"), "{frames}");
    // Frames keep coming for 0.2 s after the hole, so the watchdog has a period to ping in
    // before the recording ends (it ended on the late frame: a race with the ping).
    let mut late = frames.replace("\n2,0.100000,", "\n2,1.500000,");
    for (k, t) in [(3, 1.55), (4, 1.60), (5, 1.65), (6, 1.70)] {
        late.push_str(&format!("{k},{t:.6},frames/000002.png\n"));
    }
    std::fs::write(run.join("frames.csv"), late).unwrap();
    std::fs::write(
        d.path().join("bench.toml"),
        "calib = \"calib.toml\"\n[camera]\naddress = \"replay:flight\"\nwidth = 512\nheight = 512\n\
         [mavlink]\naddress = \"udpout:127.0.0.1:9\"\n",
    )
    .unwrap();

    let sock_path = d.path().join("notify.sock");
    let sock = UnixDatagram::bind(&sock_path).unwrap();
    sock.set_read_timeout(Some(Duration::from_millis(20)))
        .unwrap();
    let mut child = crhf(
        d.path(),
        &["run", "--config", "bench.toml", "--duration", "8"],
    )
    .env("NOTIFY_SOCKET", &sock_path)
    .env("WATCHDOG_USEC", "200000")
    .stdout(Stdio::null())
    .stderr(Stdio::piped())
    .spawn()
    .unwrap();
    let t0 = Instant::now();
    let mut msgs: Vec<String> = Vec::new();
    let mut buf = [0u8; 512];
    let status = loop {
        if let Ok(n) = sock.recv(&mut buf) {
            msgs.push(String::from_utf8_lossy(&buf[..n]).into_owned());
        }
        if let Some(s) = child.try_wait().unwrap() {
            while let Ok(n) = sock.recv(&mut buf) {
                msgs.push(String::from_utf8_lossy(&buf[..n]).into_owned());
            }
            break s;
        }
        assert!(
            t0.elapsed() < Duration::from_secs(60),
            "crhf run hung: {msgs:?}"
        );
    };
    let err = std::io::read_to_string(child.stderr.take().unwrap()).unwrap();
    assert!(status.success(), "{err}");

    assert!(msgs[0].starts_with("READY=1\n"), "{msgs:?}");
    assert!(
        msgs[0].contains("STATUS=crhf run: camera replay:flight"),
        "{msgs:?}"
    );
    assert_eq!(
        msgs.last().map(String::as_str),
        Some("STOPPING=1"),
        "{msgs:?}"
    );
    let stalled = msgs
        .iter()
        .position(|m| m.starts_with("STATUS=stalled: camera"))
        .unwrap_or_else(|| panic!("the 1.4 s hole never stalled the watchdog: {msgs:?}"));
    let pings_before = msgs[..stalled]
        .iter()
        .filter(|m| m.starts_with("WATCHDOG=1"))
        .count();
    assert!(pings_before >= 1, "{msgs:?}");
    let recovered = msgs[stalled..]
        .iter()
        .position(|m| m.starts_with("WATCHDOG=1"))
        .map(|i| i + stalled)
        .unwrap_or_else(|| panic!("no ping after the frames came back: {msgs:?}"));
    assert!(msgs[recovered].contains("STATUS=running"), "{msgs:?}");
    // Between the stall and the recovery: reasons only, no ping.
    assert!(
        msgs[stalled..recovered]
            .iter()
            .all(|m| m.starts_with("STATUS=stalled")),
        "{msgs:?}"
    );
}
