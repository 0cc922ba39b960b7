//! Streams landing-target estimates to an autopilot over MAVLink: the transport replay and the
//! daemon share, behind the one target gate (`crate::gate`). No paper equations; all MAVLink
//! logic (frames, profiles, TIMESYNC, wire checks) lives in `crhf-bridge`.
//!
//! # Use
//!
//! The daemon's send stage (`pipeline/send.rs`) and `crhf replay RUN --mavlink ADDR --autopilot
//! P` (`replay_stream.rs`) both do this, with the clock capture times are on:
//!
//! ```ignore
//! use crhf_daemon::gate::{GateConfig, Refusal, TargetGate};
//! use crhf_daemon::target_stream::{MavlinkConfig, TargetStream};
//! let cfg = MavlinkConfig::default();              // or the daemon TOML's [mavlink] table
//! let mut stream = TargetStream::connect_with_clock(&address, profile, &cfg, clock.clone())?;
//! stream.set_tag_size(Some(tag.size_m));
//! let mut gate = TargetGate::new(GateConfig::new(&cfg, &estimator_options));
//! for e in estimates {
//!     let now = clock.now_s();
//!     let judged = gate.judge(&e, now);             // mode, staleness, coasting, degradation
//!     if !matches!(judged.verdict, Err(Refusal::Stale { .. })) {
//!         stream.send_estimate(&judged.for_bridge(&e), now);
//!     }
//! }
//! eprintln!("{}", stream.stats());                  // includes the PLND_LAG hint
//! ```
//!
//! Vehicle state (PX4 profiles) always comes from the link, live: a replay stamps frames with
//! their recorded capture times on a replayed clock, and needs `--realtime` for PX4
//! (docs/mavlink.md, "Replay streaming").

use anyhow::Context;
use crhf_bridge::address::Address;
use crhf_bridge::link::Link;
use crhf_bridge::runner::SubmitOutcome;
use crhf_bridge::{Bridge, BridgeStats, Degradation, Profile, Signer, TargetEstimate};
use crhf_clock::{MonotonicClock, SharedClock};
use nalgebra::Isometry3;
use std::fmt;
use std::sync::Arc;

/// The `[mavlink]` table of the daemon's TOML (serde, unknown fields rejected).
pub use crhf_bridge::BridgeConfig as MavlinkConfig;

/// A live MAVLink feed of landing targets.
pub struct TargetStream {
    bridge: Bridge,
    address: String,
    tag_size_m: Option<f64>,
}

/// Counters and figures of a stream, printable as one status line.
#[derive(Debug, Clone, PartialEq)]
pub struct StreamStats {
    /// The address streamed to.
    pub address: String,
    /// The profile in use.
    pub profile: Profile,
    /// The bridge's own counters: sent, suppressed by reason, TIMESYNC offset and RTT, latency.
    pub bridge: BridgeStats,
    /// Messages the link failed to write.
    pub send_errors: u64,
}

impl StreamStats {
    /// A PLND_LAG suggestion for ArduPilot from the median capture → wire latency, seconds.
    ///
    /// This is only our part of the lag (capture stamp to send); add the camera's exposure
    /// and readout if the capture stamp is taken at the end of the frame.
    pub fn suggested_plnd_lag_s(&self) -> Option<f64> {
        self.bridge
            .latency_s
            .map(|(p50, _, _)| ((p50 * 100.0).ceil() / 100.0).clamp(0.02, 0.25))
    }
}

impl fmt::Display for StreamStats {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        let b = &self.bridge;
        write!(
            f,
            "MAVLink {} ({}): {} sent",
            self.address, self.profile, b.sent
        )?;
        if !b.suppressed.is_empty() {
            let parts: Vec<String> = b
                .suppressed
                .iter()
                .map(|(k, n)| format!("{k} {n}"))
                .collect();
            write!(f, ", not sent: {}", parts.join(", "))?;
        }
        match (b.timesync_offset_s, b.timesync_rtt_s) {
            (Some(o), Some(r)) => write!(f, "; timesync offset {o:.6} s, rtt {:.2} ms", r * 1e3)?,
            _ => write!(f, "; timesync not converged")?,
        }
        if let Some((p50, p99, max)) = b.latency_s {
            write!(
                f,
                "; latency p50 {:.1} ms p99 {:.1} ms max {:.1} ms",
                p50 * 1e3,
                p99 * 1e3,
                max * 1e3
            )?;
        }
        if let Some(lag) = self.suggested_plnd_lag_s() {
            if self.profile == Profile::Ardupilot {
                write!(f, " (ArduPilot: PLND_LAG ≈ {lag:.2})")?;
            }
        }
        if self.send_errors > 0 {
            write!(f, "; {} send errors", self.send_errors)?;
        }
        Ok(())
    }
}

impl TargetStream {
    /// Open `address` (UDP, TCP or serial, docs/mavlink.md "Transports") for autopilot `profile`
    /// (`ardupilot`, `px4`, `px4-vte`; overrides `opts.profile`), clock starting now: the
    /// convenience for strings from a command line, each named in its error.
    pub fn connect(address: &str, profile: &str, opts: &MavlinkConfig) -> anyhow::Result<Self> {
        let address: Address = address
            .parse()
            .with_context(|| format!("--mavlink {address:?}"))?;
        let profile: Profile = profile
            .parse()
            .with_context(|| format!("--autopilot {profile:?}"))?;
        let clock: SharedClock = Arc::new(MonotonicClock::new());
        Self::connect_with_clock(&address, profile, opts, clock)
    }

    /// Open `address` for `profile` (overrides `opts.profile`), stamping with `clock` (the
    /// daemon's run clock, a replay's replayed clock).
    pub fn connect_with_clock(
        address: &Address,
        profile: Profile,
        opts: &MavlinkConfig,
        clock: SharedClock,
    ) -> anyhow::Result<Self> {
        let cfg = MavlinkConfig {
            links: Vec::new(),
            ..opts.clone()
        };
        Self::connect_links(std::slice::from_ref(address), profile, &cfg, clock, None)
    }

    /// Open every address in `addresses` at once (routed between as mavlink-router does,
    /// docs/mavlink.md "Several links") for `profile`, stamping with `clock`; with `tlog`, every
    /// frame sent and received is written there (docs/mavlink.md, "Telemetry log").
    pub fn connect_links(
        addresses: &[Address],
        profile: Profile,
        opts: &MavlinkConfig,
        clock: SharedClock,
        tlog: Option<&std::path::Path>,
    ) -> anyhow::Result<Self> {
        let names: Vec<String> = addresses.iter().map(Address::to_string).collect();
        let joined = names.join(" + ");
        let cfg = MavlinkConfig {
            profile,
            address: names.first().cloned(),
            links: names.iter().skip(1).cloned().collect(),
            ..opts.clone()
        };
        let writer = match tlog {
            Some(p) => Some(
                crhf_bridge::tlog::TlogWriter::create(p)
                    .with_context(|| format!("creating the MAVLink tlog {}", p.display()))?,
            ),
            None => None,
        };
        let started = open_link(addresses, &cfg)
            .and_then(|link| Ok(Bridge::start_logged(link, cfg, clock, writer)?));
        let bridge = started.with_context(|| format!("starting the MAVLink bridge on {joined}"))?;
        Ok(TargetStream {
            bridge,
            address: joined,
            tag_size_m: None,
        })
    }

    /// Tag edge length for LANDING_TARGET size_x / size_y (0 when unknown).
    pub fn set_tag_size(&mut self, tag_size_m: Option<f64>) {
        self.tag_size_m = tag_size_m;
    }

    /// The stream's clock, seconds (same clock as capture times must use).
    pub fn now_s(&self) -> f64 {
        self.bridge.now_s()
    }

    /// Offer one estimate: tag pose in the camera frame at `capture_t_s`, judged at `now_t_s`.
    /// Nothing is sent when invalid, stale, rate-capped or (PX4) without fresh vehicle state.
    pub fn send(
        &mut self,
        capture_t_s: f64,
        pose: &Isometry3<f64>,
        valid: bool,
        range_m: Option<f64>,
        now_t_s: f64,
    ) -> SubmitOutcome {
        let est = TargetEstimate {
            valid,
            range_m,
            tag_size_m: self.tag_size_m,
            degradation: Degradation::Nominal,
            ..TargetEstimate::new(capture_t_s, *pose)
        };
        self.bridge.submit_at(&est, now_t_s)
    }

    /// Offer a full estimate (degradation label, covariance) judged at `now_t_s`.
    pub fn send_estimate(&mut self, est: &TargetEstimate, now_t_s: f64) -> SubmitOutcome {
        let mut est = est.clone();
        if est.tag_size_m.is_none() {
            est.tag_size_m = self.tag_size_m;
        }
        self.bridge.submit_at(&est, now_t_s)
    }

    /// Counters and figures so far.
    pub fn stats(&self) -> StreamStats {
        let bridge = self.bridge.stats();
        StreamStats {
            address: self.address.clone(),
            profile: self.bridge.profile(),
            bridge,
            send_errors: self.bridge.send_errors(),
        }
    }
}

/// The links `addresses` name (routed between when several), signed when `[mavlink]
/// signing_key_file` is set (docs/security.md).
fn open_link(addresses: &[Address], cfg: &MavlinkConfig) -> anyhow::Result<Box<dyn Link>> {
    let signer = match &cfg.signing_key_file {
        Some(path) => Some(Signer::from_key_file(path, cfg.signing_link_id)?),
        None => None,
    };
    if let Some(a) = addresses.iter().find(|a| !a.is_mavlink()) {
        anyhow::bail!("{a}: not a MAVLink address (udpout:, udpin:, tcp:, tcpin:, serial:, …)");
    }
    Ok(crhf_bridge::router::open_links(addresses, signer)?)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crhf_bridge::dialect::{MavAutopilot, MavFrame, MavMessage, MavType, HEARTBEAT_DATA};
    use crhf_bridge::mavlink::{self, MavHeader, MavlinkVersion};
    use crhf_bridge::Suppressed;
    use std::net::UdpSocket;
    use std::time::{Duration, Instant};

    /// A minimal autopilot written with the mavlink crate directly (the Python peer in
    /// tests/ is the independent check; this one only proves the glue is wired).
    struct FakeAutopilot {
        sock: UdpSocket,
        bridge_at: Option<std::net::SocketAddr>,
    }

    impl FakeAutopilot {
        fn new() -> Self {
            let sock = UdpSocket::bind("127.0.0.1:0").unwrap();
            sock.set_read_timeout(Some(Duration::from_millis(50)))
                .unwrap();
            FakeAutopilot {
                sock,
                bridge_at: None,
            }
        }
        fn port(&self) -> u16 {
            self.sock.local_addr().unwrap().port()
        }
        /// Next message from the bridge within `within`.
        fn recv(&mut self, within: Duration) -> Option<(MavHeader, MavMessage)> {
            let t0 = Instant::now();
            let mut buf = [0u8; 2048];
            while t0.elapsed() < within {
                if let Ok((n, from)) = self.sock.recv_from(&mut buf) {
                    self.bridge_at = Some(from);
                    let mut r = mavlink::MavlinkReader::new(&buf[..n]);
                    if let Ok(m) = r.read_any_message::<MavMessage>() {
                        return Some(m);
                    }
                }
            }
            None
        }
        fn send(&self, msg: &MavMessage) {
            let mut buf = Vec::new();
            let h = MavHeader {
                system_id: 9,
                component_id: 1,
                sequence: 0,
            };
            mavlink::write_versioned_msg(&mut buf, MavlinkVersion::V2, h, msg).unwrap();
            self.sock.send_to(&buf, self.bridge_at.unwrap()).unwrap();
        }
    }

    #[test]
    fn streams_to_a_udp_autopilot_and_suppresses_invalid() {
        let mut ap = FakeAutopilot::new();
        let mut stream = TargetStream::connect(
            &format!("udpout:127.0.0.1:{}", ap.port()),
            "ardupilot",
            &MavlinkConfig::default(),
        )
        .unwrap();
        stream.set_tag_size(Some(0.2));
        // The bridge speaks first (HEARTBEAT); answer as a vehicle with sysid 9.
        let (h, first) = ap.recv(Duration::from_secs(5)).expect("bridge heartbeat");
        assert_eq!(h.component_id, 191);
        assert!(
            matches!(first, MavMessage::HEARTBEAT(_)) || matches!(first, MavMessage::TIMESYNC(_))
        );
        ap.send(&MavMessage::HEARTBEAT(HEARTBEAT_DATA {
            mavtype: MavType::MAV_TYPE_QUADROTOR,
            autopilot: MavAutopilot::MAV_AUTOPILOT_ARDUPILOTMEGA,
            ..Default::default()
        }));
        let t0 = Instant::now();
        while stream.stats().bridge.autopilot.is_none() {
            assert!(t0.elapsed() < Duration::from_secs(5), "sysid never learned");
            std::thread::sleep(Duration::from_millis(5));
        }
        let now = stream.now_s();
        let pose = Isometry3::translation(0.0, 0.0, 2.0);
        let bad = stream.send(now - 0.01, &pose, false, None, now);
        assert_eq!(bad, SubmitOutcome::Suppressed(Suppressed::Invalid));
        let good = stream.send(now - 0.005, &pose, true, Some(2.0), now);
        assert!(matches!(good, SubmitOutcome::Sent { .. }), "{good:?}");
        let t0 = Instant::now();
        let target = loop {
            assert!(t0.elapsed() < Duration::from_secs(5), "no LANDING_TARGET");
            if let Some((h, MavMessage::LANDING_TARGET(d))) = ap.recv(Duration::from_millis(100)) {
                assert_eq!(h.system_id, 9);
                break d;
            }
        };
        assert_eq!(target.frame, MavFrame::MAV_FRAME_BODY_FRD);
        assert!((target.z - 2.0).abs() < 1e-6 && (target.distance - 2.0).abs() < 1e-6);
        assert!(target.size_x > 0.09 && target.size_x < 0.11);
        let s = stream.stats();
        assert_eq!((s.bridge.sent, s.bridge.suppressed["invalid"]), (1, 1));
        let line = s.to_string();
        assert!(
            line.contains("1 sent") && line.contains("invalid 1") && line.contains("PLND_LAG"),
            "{line}"
        );
    }

    #[test]
    fn bad_profile_and_address_are_named() {
        let e = TargetStream::connect(
            "udpout:127.0.0.1:1",
            "betaflight",
            &MavlinkConfig::default(),
        )
        .err()
        .unwrap();
        assert!(format!("{e:#}").contains("betaflight"), "{e:#}");
        let e = TargetStream::connect("udpout:nowhere", "px4", &MavlinkConfig::default())
            .err()
            .unwrap();
        assert!(format!("{e:#}").contains("udpout:nowhere"), "{e:#}");
    }

    #[test]
    fn typed_connect_refuses_an_address_that_is_not_mavlink() {
        let clock: SharedClock = Arc::new(MonotonicClock::new());
        let camera = Address::V4l2 {
            path: "/dev/video0".into(),
        };
        let e = TargetStream::connect_with_clock(
            &camera,
            Profile::Ardupilot,
            &MavlinkConfig::default(),
            clock.clone(),
        )
        .err()
        .unwrap();
        let e = format!("{e:#}");
        assert!(
            e.contains("v4l2:/dev/video0") && e.contains("not a MAVLink address"),
            "{e}"
        );
        // A typed UDP address opens, with the profile as given (not the config's).
        let s = TargetStream::connect_with_clock(
            &Address::UdpOut {
                host: "127.0.0.1".into(),
                port: 9,
            },
            Profile::Px4,
            &MavlinkConfig::default(),
            clock,
        )
        .unwrap();
        let st = s.stats();
        assert_eq!(
            (st.profile, st.address.as_str()),
            (Profile::Px4, "udpout:127.0.0.1:9")
        );
    }

    #[test]
    fn plnd_lag_hint_rounds_up_and_clamps() {
        let mut s = StreamStats {
            address: "udpout:x:1".into(),
            profile: Profile::Ardupilot,
            bridge: BridgeStats::default(),
            send_errors: 0,
        };
        assert_eq!(s.suggested_plnd_lag_s(), None);
        s.bridge.latency_s = Some((0.0312, 0.05, 0.06));
        assert_eq!(s.suggested_plnd_lag_s(), Some(0.04));
        s.bridge.latency_s = Some((0.001, 0.002, 0.003));
        assert_eq!(s.suggested_plnd_lag_s(), Some(0.02));
    }
}
