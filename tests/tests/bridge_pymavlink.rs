//! The MAVLink bridge against an independent MAVLink implementation: pymavlink playing the autopilot.
//! tests/peers/autopilot.py checks every frame and field against its own geometry (docs/mavlink.md).
//!
//! Needs python3 with pymavlink, numpy and scipy (`bash scripts/setup.sh --python`).
//! Without them these tests FAIL; set CRHF_SKIP_PY=1 to skip them explicitly.

use crhf_bridge::{
    Bridge, BridgeConfig, BridgeStats, Degradation, MountConfig, Profile, SubmitOutcome,
    TargetEstimate,
};
use crhf_clock::MonotonicClock;
use crhf_daemon::target_stream::TargetStream;
use crhf_tests::{
    json_number, peer_script, peer_tag_in_camera as tag_in_camera, require_python, PythonPeer,
};
use nalgebra::Isometry3;
use std::sync::Arc;
use std::time::{Duration, Instant};

/// A pose no correct message may carry: if any invalid/stale/degraded estimate leaks,
/// the peer sees geometry off its trajectory and fails.
fn poison() -> Isometry3<f64> {
    Isometry3::translation(3.0, -2.0, 1.0)
}

fn free_udp_port() -> u16 {
    std::net::UdpSocket::bind("127.0.0.1:0")
        .and_then(|s| s.local_addr())
        .expect("bind an ephemeral port")
        .port()
}

struct Scenario {
    profile: Profile,
    mount: MountConfig,
    /// The bridge listens (udpin) and the peer connects, instead of the other way round.
    bridge_listens: bool,
    /// Drive the bench's TargetStream (the replay/daemon path) instead of the Bridge.
    via_target_stream: bool,
    peer_args: Vec<String>,
}

/// The two ways in: the bridge itself, or the bench glue replay and the daemon use.
enum Feed {
    Bridge(Bridge),
    Stream(TargetStream),
}

impl Feed {
    fn open(address: &str, cfg: BridgeConfig, via_target_stream: bool) -> Feed {
        if via_target_stream {
            let mut s = TargetStream::connect(address, cfg.profile.name(), &cfg)
                .expect("TargetStream::connect");
            s.set_tag_size(Some(TAG_SIZE_M));
            Feed::Stream(s)
        } else {
            Feed::Bridge(
                Bridge::connect(address, cfg, Arc::new(MonotonicClock::new()))
                    .expect("Bridge::connect"),
            )
        }
    }
    fn now_s(&self) -> f64 {
        match self {
            Feed::Bridge(b) => b.now_s(),
            Feed::Stream(s) => s.now_s(),
        }
    }
    fn stats(&self) -> BridgeStats {
        match self {
            Feed::Bridge(b) => b.stats(),
            Feed::Stream(s) => s.stats().bridge,
        }
    }
    fn submit(&mut self, est: &TargetEstimate, now: f64) -> SubmitOutcome {
        match self {
            Feed::Bridge(b) => b.submit_at(est, now),
            // The replay path: pose, validity and range only; degradation needs the full call.
            Feed::Stream(s) if est.degradation == Degradation::Nominal => s.send(
                est.capture_t_s,
                &est.tag_in_camera,
                est.valid,
                est.range_m,
                now,
            ),
            Feed::Stream(s) => s.send_estimate(est, now),
        }
    }
}

struct Outcome {
    stats: BridgeStats,
    result: String,
    submitted: [u64; 4],
}

const SYSID: u8 = 42;
const TAG_SIZE_M: f64 = 0.3;
const POS_STD_CAM: [f64; 3] = [0.01, 0.02, 0.03];
const YAW_STD: f64 = 0.05;

fn run(s: Scenario) -> Outcome {
    let mut args: Vec<String> = vec![
        "--profile".into(),
        s.profile.name().into(),
        "--sysid".into(),
        SYSID.to_string(),
        "--tag-size".into(),
        TAG_SIZE_M.to_string(),
        "--yaw-std".into(),
        YAW_STD.to_string(),
        "--pos-std-cam".into(),
    ];
    args.extend(POS_STD_CAM.iter().map(|v| v.to_string()));
    args.push("--mount-rpy-deg".into());
    args.extend(s.mount.rpy_deg.iter().map(|v| v.to_string()));
    args.push("--mount-offset-m".into());
    args.extend(s.mount.offset_m.iter().map(|v| v.to_string()));
    args.extend(s.peer_args.iter().cloned());

    let cfg = BridgeConfig {
        profile: s.profile,
        mount: s.mount.clone(),
        ..Default::default()
    };
    let (mut peer, mut bridge) = if s.bridge_listens {
        let port = free_udp_port();
        let bridge = Feed::open(&format!("udpin:127.0.0.1:{port}"), cfg, s.via_target_stream);
        args.extend(["--connect".into(), port.to_string()]);
        (
            PythonPeer::spawn(&peer_script("autopilot.py"), &args),
            bridge,
        )
    } else {
        let mut peer = PythonPeer::spawn(&peer_script("autopilot.py"), &args);
        let port = peer.port();
        let bridge = Feed::open(
            &format!("udpout:127.0.0.1:{port}"),
            cfg,
            s.via_target_stream,
        );
        (peer, bridge)
    };

    // [good, invalid, stale, plane-only]
    let mut submitted = [0u64; 4];
    let deadline = Instant::now() + Duration::from_secs(40);
    let mut k: u64 = 0;
    let status = loop {
        if let Some(st) = peer.child().try_wait().expect("peer wait") {
            break st;
        }
        assert!(Instant::now() < deadline, "peer did not finish in time");
        std::thread::sleep(Duration::from_millis(25));
        peer.drain();
        // Speak as the vehicle's sysid from the first target on: wait for its HEARTBEAT.
        if bridge.stats().autopilot.is_none() {
            continue;
        }
        k += 1;
        let now = bridge.now_s();
        let capture = now - 0.015;
        let mut est = TargetEstimate {
            range_m: Some(2.5),
            pos_std_cam_m: Some(POS_STD_CAM),
            yaw_std_rad: Some(YAW_STD),
            tag_size_m: Some(TAG_SIZE_M),
            ..TargetEstimate::new(capture, tag_in_camera(capture))
        };
        let kind = match k % 6 {
            0 => {
                est.valid = false;
                1
            }
            3 => {
                est.capture_t_s = now - 1.0;
                2
            }
            5 => {
                est.degradation = Degradation::PlaneOnly;
                3
            }
            _ => 0,
        };
        if kind != 0 {
            est.tag_in_camera = poison();
        }
        submitted[kind] += 1;
        let out = bridge.submit(&est, now);
        if kind != 0 {
            assert!(
                matches!(out, SubmitOutcome::Suppressed(_)),
                "bad estimate {kind} was sent: {out:?}"
            );
        }
    };
    std::thread::sleep(Duration::from_millis(50));
    peer.drain();
    let stats = bridge.stats();
    drop(bridge);
    println!("bridge stats: {stats:#?}");
    assert!(
        status.success(),
        "the pymavlink peer rejected the bridge's output ({status}): {:#?}",
        peer.seen
    );
    let result = peer.line("RESULT ").expect("RESULT line").to_string();
    Outcome {
        stats,
        result,
        submitted,
    }
}

/// What every profile must show in the bridge's own counters.
fn common_checks(o: &Outcome) {
    let s = &o.stats;
    assert!(s.sent >= 20, "sent {}", s.sent);
    assert_eq!(
        s.suppressed.get("invalid").copied().unwrap_or(0),
        o.submitted[1]
    );
    assert_eq!(
        s.suppressed.get("stale").copied().unwrap_or(0),
        o.submitted[2]
    );
    assert_eq!(
        s.suppressed.get("degraded").copied().unwrap_or(0),
        o.submitted[3]
    );
    assert!(o.submitted[1] > 0 && o.submitted[2] > 0 && o.submitted[3] > 0);
    assert!(s.heartbeats >= 2);
    assert!(s.timesync_answered >= 3, "answered {}", s.timesync_answered);
    assert_eq!(s.autopilot, Some((SYSID, 1)));
    // Both ends estimate the clock offset independently; they agree within a few ms.
    let ours = s.timesync_offset_s.expect("our TIMESYNC offset estimate");
    let theirs = json_number(&o.result, "peer_minus_bridge_offset_s").expect("peer offset");
    assert!(
        (ours - theirs).abs() < 0.005,
        "offset: ours {ours} s, peer's {theirs} s"
    );
    assert!(
        ours > 4000.0,
        "the peer's clock runs 5000 s ahead of CLOCK_MONOTONIC"
    );
    let rtt = s.timesync_rtt_s.expect("rtt");
    assert!(rtt > 0.0 && rtt < 0.05, "rtt {rtt}");
    let (p50, p99, max) = s.latency_s.expect("latency figures");
    assert!(p50 > 0.0 && p50 <= p99 && p99 <= max);
}

#[test]
#[cfg_attr(
    crhf_skip_py,
    ignore = "CRHF_SKIP_PY=1 at build time: needs python3 with pymavlink, numpy, scipy"
)]
fn ardupilot_profile_over_udpout_with_a_pitched_offset_camera() {
    require_python(
        "ardupilot_profile_over_udpout_with_a_pitched_offset_camera",
        "pymavlink, numpy, scipy",
    );
    let o = run(Scenario {
        profile: Profile::Ardupilot,
        mount: MountConfig {
            rpy_deg: [0.0, 20.0, 0.0],
            offset_m: [0.10, -0.05, 0.08],
        },
        bridge_listens: false,
        via_target_stream: false,
        peer_args: vec![],
    });
    common_checks(&o);
}

#[test]
#[cfg_attr(
    crhf_skip_py,
    ignore = "CRHF_SKIP_PY=1 at build time: needs python3 with pymavlink, numpy, scipy"
)]
fn px4_profile_over_udpin_waits_for_vehicle_state() {
    require_python(
        "px4_profile_over_udpin_waits_for_vehicle_state",
        "pymavlink, numpy, scipy",
    );
    let o = run(Scenario {
        profile: Profile::Px4,
        mount: MountConfig {
            rpy_deg: [0.0, 0.0, 0.0],
            offset_m: [0.05, 0.02, 0.10],
        },
        bridge_listens: true,
        via_target_stream: false,
        // No vehicle state for the first second: nothing may be sent meanwhile.
        peer_args: vec!["--state-delay".into(), "1.0".into(), "--quaternion".into()],
    });
    common_checks(&o);
    assert!(
        o.stats
            .suppressed
            .get("no_vehicle_state")
            .copied()
            .unwrap_or(0)
            > 0,
        "estimates before any vehicle state must be suppressed: {:?}",
        o.stats.suppressed
    );
    assert!(o.stats.attitude_samples > 20 && o.stats.position_samples > 20);
}

#[test]
#[cfg_attr(
    crhf_skip_py,
    ignore = "CRHF_SKIP_PY=1 at build time: needs python3 with pymavlink, numpy, scipy"
)]
fn px4_vte_profile_sends_target_relative_with_attitude_and_std() {
    require_python(
        "px4_vte_profile_sends_target_relative_with_attitude_and_std",
        "pymavlink, numpy, scipy",
    );
    let o = run(Scenario {
        profile: Profile::Px4Vte,
        mount: MountConfig {
            rpy_deg: [0.0, 10.0, 15.0],
            offset_m: [0.0, 0.0, 0.05],
        },
        bridge_listens: false,
        via_target_stream: false,
        peer_args: vec![],
    });
    common_checks(&o);
}

#[test]
#[cfg_attr(
    crhf_skip_py,
    ignore = "CRHF_SKIP_PY=1 at build time: needs python3 with pymavlink, numpy, scipy"
)]
fn target_stream_replay_path_feeds_ardupilot_over_udpin() {
    require_python(
        "target_stream_replay_path_feeds_ardupilot_over_udpin",
        "pymavlink, numpy, scipy",
    );
    let o = run(Scenario {
        profile: Profile::Ardupilot,
        mount: MountConfig::default(),
        bridge_listens: true,
        via_target_stream: true,
        peer_args: vec![],
    });
    common_checks(&o);
}
