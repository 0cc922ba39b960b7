//! Trust and MAVLink 2 signing against pymavlink's own signing (issue 8 item 6, docs/security.md).
//! tests/peers/signed_autopilot.py plays a signing PX4 autopilot (autopilot.py's geometry
//! checks) and, beside it, unsigned, foreign-key, replaying and stranger senders that poison
//! vehicle state and TIMESYNC. The bridge must sign everything, drop and count all of them,
//! and still feed correct targets.
//!
//! Needs python3 with pymavlink, numpy and scipy (`bash scripts/setup.sh --python`).
//! Without them these tests FAIL; set CRHF_SKIP_PY=1 to skip them explicitly.

use crhf_bridge::{Bridge, BridgeConfig, BridgeError, MountConfig, Profile, TargetEstimate};
use crhf_clock::MonotonicClock;
use crhf_tests::{
    json_number, peer_script, peer_tag_in_camera as tag_in_camera, require_python, PythonPeer,
};
use std::path::{Path, PathBuf};
use std::process::ExitStatus;
use std::sync::Arc;
use std::time::{Duration, Instant};

const SYSID: u8 = 42;
const TAG_SIZE_M: f64 = 0.3;
const POS_STD_CAM: [f64; 3] = [0.01, 0.02, 0.03];
const YAW_STD: f64 = 0.05;

/// A private temporary directory holding key files, removed on drop.
struct KeyDir(PathBuf);

impl KeyDir {
    fn new(tag: &str) -> KeyDir {
        let d = std::env::temp_dir().join(format!("crhf-signing-{tag}-{}", std::process::id()));
        std::fs::create_dir_all(&d).expect("key dir");
        KeyDir(d)
    }

    /// Write `bytes` to `name` with Unix mode `mode`.
    fn write(&self, name: &str, bytes: &[u8], mode: u32) -> PathBuf {
        use std::os::unix::fs::PermissionsExt;
        let p = self.0.join(name);
        std::fs::write(&p, bytes).expect("write key");
        std::fs::set_permissions(&p, std::fs::Permissions::from_mode(mode)).expect("chmod");
        p
    }
}

impl Drop for KeyDir {
    fn drop(&mut self) {
        let _ = std::fs::remove_dir_all(&self.0);
    }
}

/// 32 key bytes from the kernel, as docs/security.md creates them.
fn random_key() -> Vec<u8> {
    let mut k = vec![0u8; 32];
    std::io::Read::read_exact(
        &mut std::fs::File::open("/dev/urandom").expect("/dev/urandom"),
        &mut k,
    )
    .expect("32 random bytes");
    k
}

/// The signing pymavlink autopilot (tests/peers/signed_autopilot.py) for `key`.
fn spawn_peer(key: &Path) -> PythonPeer {
    let mut args: Vec<String> = vec![
        "--profile".into(),
        "px4".into(),
        "--key-file".into(),
        key.display().to_string(),
        "--sysid".into(),
        SYSID.to_string(),
        "--tag-size".into(),
        TAG_SIZE_M.to_string(),
        "--yaw-std".into(),
        YAW_STD.to_string(),
        "--pos-std-cam".into(),
    ];
    args.extend(POS_STD_CAM.iter().map(|v| v.to_string()));
    args.extend(["--mount-offset-m", "0.05", "0.02", "0.10"].map(String::from));
    PythonPeer::spawn(&peer_script("signed_autopilot.py"), &args)
}

fn config(key: Option<PathBuf>) -> BridgeConfig {
    BridgeConfig {
        profile: Profile::Px4,
        mount: MountConfig {
            rpy_deg: [0.0; 3],
            offset_m: [0.05, 0.02, 0.10],
        },
        // The hardened setup docs/security.md recommends: the autopilot pinned, not learned.
        autopilot_sysid: Some(SYSID),
        autopilot_compid: Some(1),
        signing_key_file: key,
        ..Default::default()
    }
}

/// Feed targets until the peer exits; returns its exit status.
fn feed(peer: &mut PythonPeer, bridge: &Bridge, limit: Duration) -> ExitStatus {
    let deadline = Instant::now() + limit;
    loop {
        if let Some(st) = peer.child().try_wait().expect("peer wait") {
            return st;
        }
        assert!(Instant::now() < deadline, "peer did not finish in time");
        std::thread::sleep(Duration::from_millis(25));
        peer.drain();
        if bridge.stats().autopilot.is_none() {
            continue;
        }
        let now = bridge.now_s();
        let capture = now - 0.015;
        let est = TargetEstimate {
            range_m: Some(2.5),
            pos_std_cam_m: Some(POS_STD_CAM),
            yaw_std_rad: Some(YAW_STD),
            tag_size_m: Some(TAG_SIZE_M),
            ..TargetEstimate::new(capture, tag_in_camera(capture))
        };
        let _ = bridge.submit_at(&est, now);
    }
}

#[test]
fn key_files_open_to_group_or_others_or_malformed_are_refused_with_the_reason() {
    let dir = KeyDir::new("refuse");
    let key = random_key();
    for mode in [0o644, 0o640, 0o604] {
        let p = dir.write("open.key", &key, mode);
        let e = Bridge::connect(
            "udpout:127.0.0.1:9",
            config(Some(p)),
            Arc::new(MonotonicClock::new()),
        )
        .err()
        .expect("an open key file must be refused");
        let msg = e.to_string();
        assert!(matches!(e, BridgeError::Key(_)), "{msg}");
        assert!(
            msg.contains("open.key") && msg.contains("chmod 600"),
            "{msg}"
        );
    }
    let p = dir.write("short.key", &key[..31], 0o600);
    let msg = Bridge::connect(
        "udpout:127.0.0.1:9",
        config(Some(p)),
        Arc::new(MonotonicClock::new()),
    )
    .err()
    .expect("a 31-byte key must be refused")
    .to_string();
    assert!(
        msg.contains("short.key") && msg.contains("malformed") && msg.contains("32"),
        "{msg}"
    );
}

#[test]
#[cfg_attr(
    crhf_skip_py,
    ignore = "CRHF_SKIP_PY=1 at build time: needs python3 with pymavlink, numpy, scipy"
)]
fn signed_px4_feed_survives_unsigned_foreign_key_replayed_and_stranger_traffic() {
    require_python(
        "signed_px4_feed_survives_unsigned_foreign_key_replayed_and_stranger_traffic",
        "pymavlink, numpy, scipy",
    );
    let dir = KeyDir::new("feed");
    let key = dir.write("autopilot.key", &random_key(), 0o600);
    let mut peer = spawn_peer(&key);
    let port = peer.port();
    let bridge = Bridge::connect(
        &format!("udpout:127.0.0.1:{port}"),
        config(Some(key)),
        Arc::new(MonotonicClock::new()),
    )
    .expect("Bridge::connect with a private key");
    let status = feed(&mut peer, &bridge, Duration::from_secs(45));
    // Let the service thread take what is still in the socket.
    std::thread::sleep(Duration::from_millis(300));
    peer.drain();
    let s = bridge.stats();
    drop(bridge);
    println!("bridge stats: {s:#?}");
    assert!(
        status.success(),
        "the signing pymavlink peer rejected the bridge ({status}): {:#?}",
        peer.seen
    );
    let result = peer.line("RESULT ").expect("RESULT line").to_string();
    let n = |k: &str| json_number(&result, k).unwrap_or_else(|| panic!("{k} in {result}")) as u64;
    // Everything the attackers sent was counted where it belongs (loopback UDP: all of it
    // arrives; a datagram or two may still be in flight when the peer stops).
    let near = |got: u64, sent: u64, what: &str| {
        assert!(
            got <= sent && got + 2 >= sent,
            "{what}: bridge counted {got}, attackers sent {sent}"
        );
    };
    assert!(s.signing);
    near(
        s.unsigned_dropped,
        n("injected_unsigned"),
        "unsigned dropped",
    );
    near(
        s.bad_signature_dropped,
        n("injected_foreign_key") + n("injected_replay"),
        "bad signatures dropped",
    );
    near(
        s.untrusted_dropped,
        n("injected_stranger"),
        "untrusted dropped",
    );
    assert!(n("injected_unsigned") >= 20 && n("injected_replay") >= 5);
    assert!(s.signed_accepted > 100, "{}", s.signed_accepted);
    // The autopilot is who the config pins, despite the stranger's vehicle HEARTBEATs.
    assert!(n("injected_stranger_heartbeats") > 0);
    assert_eq!(s.autopilot, Some((SYSID, 1)));
    // Our clock estimate agrees with the peer's: no forged TIMESYNC reply got in.
    let ours = s.timesync_offset_s.expect("our TIMESYNC offset");
    let theirs = json_number(&result, "peer_minus_bridge_offset_s").expect("peer offset");
    assert!(
        (ours - theirs).abs() < 0.005,
        "offset ours {ours}, peer {theirs}"
    );
    assert!(s.sent >= 30 && s.attitude_samples > 20 && s.position_samples > 20);
    assert!(n("bridge_good_signatures") > 30);
    println!(
        "signing: {} frames verified; dropped {} unsigned, {} badly signed, {} from strangers",
        s.signed_accepted, s.unsigned_dropped, s.bad_signature_dropped, s.untrusted_dropped
    );
}

#[test]
#[cfg_attr(
    crhf_skip_py,
    ignore = "CRHF_SKIP_PY=1 at build time: needs python3 with pymavlink, numpy, scipy"
)]
fn an_unsigned_bridge_is_rejected_by_the_signing_peer() {
    require_python(
        "an_unsigned_bridge_is_rejected_by_the_signing_peer",
        "pymavlink, numpy, scipy",
    );
    // The other direction of the same check: the peer really verifies what it gets.
    let dir = KeyDir::new("unsigned");
    let key = dir.write("autopilot.key", &random_key(), 0o600);
    let mut peer = spawn_peer(&key);
    let port = peer.port();
    let bridge = Bridge::connect(
        &format!("udpout:127.0.0.1:{port}"),
        config(None),
        Arc::new(MonotonicClock::new()),
    )
    .expect("Bridge::connect");
    // Without a key the bridge reads the peer's signed frames (it does not check them)
    // but sends unsigned ones, which the peer must refuse.
    let deadline = Instant::now() + Duration::from_secs(20);
    let status = loop {
        if let Some(st) = peer.child().try_wait().expect("peer wait") {
            break st;
        }
        assert!(Instant::now() < deadline, "peer did not finish in time");
        std::thread::sleep(Duration::from_millis(25));
        let now = bridge.now_s();
        let _ = bridge.submit_at(
            &TargetEstimate::new(now - 0.01, tag_in_camera(now - 0.01)),
            now,
        );
    };
    peer.drain();
    let s = bridge.stats();
    drop(bridge);
    assert!(!status.success(), "the peer accepted unsigned frames");
    let fail = peer.line("FAIL: ").expect("a FAIL line");
    assert!(fail.contains("undecodable"), "{fail}");
    assert!(!s.signing && s.unsigned_dropped == 0);
}
