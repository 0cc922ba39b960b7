//! The bridge on every transport, against pymavlink's own transports (tests/peers/mavlink_peer.py
//! opens `mavutil.mavlink_connection(URL)`): TCP client to a pymavlink `tcpin:` server (as to
//! ArduPilot SITL on 5760) including the server restarting, TCP server with two pymavlink
//! clients at once, UDP listen answering the last sender, UDP send, MAVROS-style `udp://`.
//! Each peer plays the autopilot and reports what reached it: LANDING_TARGETs (z checked), our
//! HEARTBEATs under the sysid learned from its own, TIMESYNC answers, no echo, no duplicate.
//! Also: the exit codes `crhf` gives for an unresolvable host, a missing serial port and a bare
//! device path (docs/mavlink.md, "Transports").

use crhf_bridge::{Bridge, BridgeConfig, TargetEstimate};
use crhf_clock::MonotonicClock;
use crhf_tests::{crhf_bin, json_number, peer_script, require_python, PythonPeer};
use nalgebra::Isometry3;
use std::collections::BTreeSet;
use std::path::Path;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;
use std::thread::JoinHandle;
use std::time::{Duration, Instant};

/// The tag 2 m below the camera: LANDING_TARGET z (body FRD, ArduPilot profile) is 2.
const Z_M: f64 = 2.0;

fn free_port() -> u16 {
    std::net::TcpListener::bind("127.0.0.1:0")
        .and_then(|s| s.local_addr())
        .expect("bind an ephemeral port")
        .port()
}

fn need_pymavlink(test: &str) {
    // A test that cannot run fails: it is never counted as passed.
    require_python(test, "pymavlink");
}

/// crhf's bridge on `address`, fed a valid estimate every 50 ms until dropped.
struct Crhf {
    bridge: Arc<Bridge>,
    stop: Arc<AtomicBool>,
    feeder: Option<JoinHandle<()>>,
}

impl Crhf {
    fn start(address: &str) -> Crhf {
        let clock = Arc::new(MonotonicClock::new());
        let bridge = Arc::new(
            Bridge::connect(address, BridgeConfig::default(), clock)
                .unwrap_or_else(|e| panic!("bridge on {address}: {e}")),
        );
        let stop = Arc::new(AtomicBool::new(false));
        let (b, s) = (bridge.clone(), stop.clone());
        let feeder = std::thread::spawn(move || {
            while !s.load(Ordering::SeqCst) {
                std::thread::sleep(Duration::from_millis(50));
                let now = b.now_s();
                let mut est = TargetEstimate::new(now, Isometry3::translation(0.1, -0.2, Z_M));
                est.range_m = Some(Z_M);
                b.submit_at(&est, now);
            }
        });
        Crhf {
            bridge,
            stop,
            feeder: Some(feeder),
        }
    }
}

impl Drop for Crhf {
    fn drop(&mut self) {
        self.stop.store(true, Ordering::SeqCst);
        if let Some(t) = self.feeder.take() {
            let _ = t.join();
        }
    }
}

fn spawn_peer(url: &str, role: &str, duration_s: f64) -> PythonPeer {
    PythonPeer::spawn(
        &peer_script("mavlink_peer.py"),
        &[
            "--url".into(),
            url.into(),
            "--role".into(),
            role.into(),
            "--duration".into(),
            duration_s.to_string(),
        ],
    )
}

/// Wait for the peer to finish; its SUMMARY line.
fn summary(peer: &mut PythonPeer) -> String {
    let deadline = Instant::now() + Duration::from_secs(40);
    loop {
        peer.drain();
        if let Some(st) = peer.child().try_wait().expect("peer wait") {
            peer.drain();
            assert!(st.success(), "peer failed ({st}): {:?}", peer.seen);
            break;
        }
        assert!(Instant::now() < deadline, "peer did not finish");
        std::thread::sleep(Duration::from_millis(50));
    }
    peer.line("SUMMARY ")
        .unwrap_or_else(|| panic!("no SUMMARY: {:?}", peer.seen))
        .to_string()
}

/// What an autopilot peer must have seen from crhf on a working link.
fn check_autopilot_peer(peer: &mut PythonPeer, label: &str) {
    let s = summary(peer);
    let n = |k: &str| json_number(&s, k).unwrap_or_else(|| panic!("{label}: no {k} in {s}"));
    assert!(n("LANDING_TARGET") >= 10.0, "{label}: {s}");
    // Our HEARTBEAT, under the sysid learned from the peer's own (1) and compid 191.
    assert!(n("1/191") >= 2.0, "{label}: {s}");
    assert!(n("timesync_answers") >= 3.0, "{label}: {s}");
    assert_eq!(n("duplicates"), 0.0, "{label}: {s}");
    let mut targets = 0;
    for l in &peer.seen {
        assert!(
            !l.contains("\"ECHO\""),
            "{label}: our own frame came back: {l}"
        );
        if l.starts_with("{\"msg\": \"LANDING_TARGET\"") {
            let z = json_number(l, "z").expect("z");
            assert!((z - Z_M).abs() < 1e-4, "{label}: {l}");
            targets += 1;
        }
    }
    assert_eq!(targets as f64, n("LANDING_TARGET"), "{label}");
}

#[test]
#[cfg_attr(
    crhf_skip_py,
    ignore = "CRHF_SKIP_PY=1 at build time: needs python3 with pymavlink"
)]
fn tcp_client_to_a_pymavlink_server_and_back_after_it_restarts() {
    need_pymavlink("tcp_client_to_a_pymavlink_server_and_back_after_it_restarts");
    let port = free_port();
    let url = format!("tcpin:127.0.0.1:{port}");
    let mut first = spawn_peer(&url, "autopilot", 2.5);
    first.port();
    let crhf = Crhf::start(&format!("tcp:127.0.0.1:{port}"));
    check_autopilot_peer(&mut first, "first server");
    // The autopilot restarts on the same port: crhf reconnects by itself.
    let mut second = spawn_peer(&url, "autopilot", 3.5);
    check_autopilot_peer(&mut second, "restarted server");
    assert_eq!(crhf.bridge.stats().autopilot, Some((1, 1)));
}

#[test]
#[cfg_attr(
    crhf_skip_py,
    ignore = "CRHF_SKIP_PY=1 at build time: needs python3 with pymavlink"
)]
fn tcp_server_serves_two_pymavlink_clients_at_once() {
    need_pymavlink("tcp_server_serves_two_pymavlink_clients_at_once");
    let port = free_port();
    let _crhf = Crhf::start(&format!("tcpin:127.0.0.1:{port}"));
    let url = format!("tcp:127.0.0.1:{port}");
    let mut a = spawn_peer(&url, "autopilot", 3.0);
    let mut b = spawn_peer(&url, "autopilot", 3.0);
    check_autopilot_peer(&mut a, "client a");
    check_autopilot_peer(&mut b, "client b");
}

#[test]
#[cfg_attr(
    crhf_skip_py,
    ignore = "CRHF_SKIP_PY=1 at build time: needs python3 with pymavlink"
)]
fn udp_listen_answers_the_pymavlink_sender() {
    need_pymavlink("udp_listen_answers_the_pymavlink_sender");
    let port = free_port();
    // pymavlink's `udp:` listens as udpin does.
    let _crhf = Crhf::start(&format!("udp:127.0.0.1:{port}"));
    let mut p = spawn_peer(&format!("udpout:127.0.0.1:{port}"), "autopilot", 3.0);
    check_autopilot_peer(&mut p, "udp listen");
}

#[test]
#[cfg_attr(
    crhf_skip_py,
    ignore = "CRHF_SKIP_PY=1 at build time: needs python3 with pymavlink"
)]
fn mavros_udp_listen_url_answers_the_pymavlink_sender() {
    need_pymavlink("mavros_udp_listen_url_answers_the_pymavlink_sender");
    let port = free_port();
    let _crhf = Crhf::start(&format!("udp://@:{port}"));
    let mut p = spawn_peer(&format!("udpout:127.0.0.1:{port}"), "autopilot", 3.0);
    check_autopilot_peer(&mut p, "udp://@:port");
}

#[test]
#[cfg_attr(
    crhf_skip_py,
    ignore = "CRHF_SKIP_PY=1 at build time: needs python3 with pymavlink"
)]
fn udp_send_reaches_a_pymavlink_listener() {
    need_pymavlink("udp_send_reaches_a_pymavlink_listener");
    let port = free_port();
    let mut p = spawn_peer(&format!("udpin:127.0.0.1:{port}"), "autopilot", 3.0);
    p.port();
    let _crhf = Crhf::start(&format!("udp://127.0.0.1:{port}"));
    check_autopilot_peer(&mut p, "udp send");
}

/// `crhf replay … --mavlink ADDR`: its exit code and stderr.
fn replay_to(address: &str) -> (i32, String) {
    let fixture = Path::new(env!("CARGO_MANIFEST_DIR")).join("fixtures/flight");
    let out = tempfile::tempdir().unwrap();
    let o = std::process::Command::new(crhf_bin())
        .arg("replay")
        .arg(&fixture)
        .args(["--mavlink", address, "--autopilot", "ardupilot", "--out"])
        .arg(out.path().join("poses.csv"))
        .output()
        .expect("run crhf");
    (
        o.status.code().unwrap_or(-1),
        String::from_utf8_lossy(&o.stderr).into_owned(),
    )
}

#[test]
fn unreachable_links_exit_69_and_a_bare_device_path_exits_65_with_a_suggestion() {
    let (code, err) = replay_to("tcp:no-such-host.invalid:5760");
    assert_eq!(code, 69, "{err}");
    assert!(err.contains("no-such-host.invalid"), "{err}");
    let (code, err) = replay_to("serial:/dev/crhf-no-such-port:57600");
    assert_eq!(code, 69, "{err}");
    assert!(err.contains("/dev/crhf-no-such-port"), "{err}");
    let (code, err) = replay_to("/dev/ttyUSB0");
    assert_eq!(code, 65, "{err}");
    assert!(
        err.contains("did you mean `serial:/dev/ttyUSB0:57600`?"),
        "{err}"
    );
}

/// Count of the peer's JSON lines for message `msg` from `src` ("[255, 190]").
fn lines_of(peer: &PythonPeer, msg: &str, src: &str) -> Vec<String> {
    peer.seen
        .iter()
        .filter(|l| {
            l.starts_with(&format!("{{\"msg\": \"{msg}\""))
                && l.contains(&format!("\"src\": {src}"))
        })
        .cloned()
        .collect()
}

#[test]
#[cfg_attr(
    crhf_skip_py,
    ignore = "CRHF_SKIP_PY=1 at build time: needs python3 with pymavlink"
)]
fn a_gcs_shares_the_autopilot_link_through_crhf() {
    need_pymavlink("a_gcs_shares_the_autopilot_link_through_crhf");
    use crhf_daemon::target_stream::{MavlinkConfig, TargetStream};
    // The autopilot as SITL serves it (TCP), the GCS as MAVProxy/QGC would send to us (UDP).
    let ap_port = free_port();
    let gcs_port = free_port();
    let mut ap = spawn_peer(&format!("tcpin:127.0.0.1:{ap_port}"), "autopilot", 6.0);
    ap.port();
    let addresses: Vec<crhf_bridge::address::Address> = [
        format!("tcp:127.0.0.1:{ap_port}"),
        format!("udp://@:{gcs_port}"),
    ]
    .iter()
    .map(|a| a.parse().unwrap())
    .collect();
    let clock = Arc::new(MonotonicClock::new());
    let mut stream = TargetStream::connect_links(
        &addresses,
        crhf_bridge::Profile::Ardupilot,
        &MavlinkConfig::default(),
        clock,
        None,
    )
    .unwrap();
    let mut gcs = spawn_peer(&format!("udpout:127.0.0.1:{gcs_port}"), "gcs", 4.0);
    let deadline = Instant::now() + Duration::from_secs(40);
    while ap.child().try_wait().unwrap().is_none() || gcs.child().try_wait().unwrap().is_none() {
        assert!(Instant::now() < deadline, "peers did not finish");
        std::thread::sleep(Duration::from_millis(50));
        let now = stream.now_s();
        stream.send(
            now,
            &Isometry3::translation(0.0, 0.0, Z_M),
            true,
            Some(Z_M),
            now,
        );
        ap.drain();
        gcs.drain();
    }
    let (ap_sum, gcs_sum) = (summary(&mut ap), summary(&mut gcs));
    println!("{}", stream.stats());
    // The GCS sees the autopilot's HEARTBEAT through crhf, never its own frames, nothing twice,
    // and none of our LANDING_TARGETs (they go to the autopilot's link).
    let gcs_n = |k: &str| json_number(&gcs_sum, k).unwrap_or(0.0);
    assert!(gcs_n("1/1") >= 5.0, "{gcs_sum}");
    assert_eq!(gcs_n("duplicates"), 0.0, "{gcs_sum}");
    assert_eq!(gcs_n("LANDING_TARGET"), 0.0, "{gcs_sum}");
    assert!(
        gcs.seen.iter().all(|l| !l.contains("\"ECHO\"")),
        "echo at the GCS"
    );
    let commands = gcs_n("commands_sent");
    assert!(commands >= 5.0, "{gcs_sum}");
    // Every COMMAND_LONG the GCS sent reached the autopilot, once, as addressed.
    let got = lines_of(&ap, "COMMAND_LONG", "[255, 190]");
    let params: BTreeSet<u64> = got
        .iter()
        .map(|l| json_number(l, "param1").unwrap() as u64)
        .collect();
    assert_eq!(params.len(), got.len(), "a command arrived twice: {got:?}");
    assert_eq!(
        params,
        (1..=commands as u64)
            .map(|k| 1000 + k)
            .collect::<BTreeSet<_>>(),
        "{ap_sum}"
    );
    assert!(got.iter().all(|l| l.contains("\"target\": [1, 1]")));
    // The autopilot hears the GCS's heartbeat, gets our targets and heartbeats, no echo, no
    // duplicates.
    let ap_n = |k: &str| json_number(&ap_sum, k).unwrap_or(0.0);
    assert!(ap_n("255/190") >= 5.0, "{ap_sum}");
    assert!(ap_n("1/191") >= 2.0, "{ap_sum}");
    assert!(ap_n("LANDING_TARGET") >= 20.0, "{ap_sum}");
    assert_eq!(ap_n("duplicates"), 0.0, "{ap_sum}");
    assert!(
        ap.seen.iter().all(|l| !l.contains("\"ECHO\"")),
        "echo at the autopilot"
    );
}
