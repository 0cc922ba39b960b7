//! The mocked bench's loopback MAVLink peer: answers nothing, counts and judges every
//! LANDING_TARGET independently of the daemon (its own clock, the simulator's truth, the messages
//! as the MAVLink crate decodes them).

use crate::sim_world::SimWorld;
use anyhow::Context;
use crhf_bridge::dialect::{MavBool, MavMessage, LANDING_TARGET_DATA, TIMESYNC_DATA};
use crhf_bridge::mavlink::MavlinkReader;
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::Arc;
use std::time::{Duration, Instant};

/// How the loopback peer judges each LANDING_TARGET, independently of the daemon: its own clock
/// (the run's epoch), the simulator's truth, the messages as the MAVLink crate decodes them.
#[derive(Clone)]
pub struct PeerCheck {
    /// The run clock's epoch (`time_usec` is on this clock: the peer answers no TIMESYNC).
    pub epoch: Instant,
    /// A target older than this on arrival (s) counts as stale.
    pub max_age_s: f64,
    /// The world whose truth (tag in the camera frame, from the Stewart mock's legs) judges it.
    pub world: Arc<SimWorld>,
    /// `distance` further than this from |truth| at `time_usec` (m) counts as invalid.
    pub tolerance_m: f64,
}

/// One LANDING_TARGET as the peer received it.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PeerTarget {
    /// Arrival on the run clock (s).
    pub t_recv_s: f64,
    /// `time_usec` in seconds, mapped to the world's clock through our last TIMESYNC request.
    pub t_capture_s: f64,
    /// Stale on arrival (older than `max_age_s`), or time_usec in the future.
    pub stale: bool,
    /// Non-finite fields, `position_valid` not set, or the position or `distance` far from truth.
    pub invalid: bool,
    /// Arrival − capture on the peer's reading of our clock (s).
    pub age_s: f64,
    /// |x y z − truth| (m).
    pub error_m: f64,
}

/// A loopback MAVLink peer: counts LANDING_TARGET messages arriving on UDP and, given a
/// [`PeerCheck`], judges each one.
pub struct LoopbackPeer {
    port: u16,
    landing_targets: Arc<AtomicU64>,
    received: Arc<std::sync::Mutex<Vec<PeerTarget>>>,
    stop: Arc<std::sync::atomic::AtomicBool>,
}

/// Our clock minus the peer's (s), from a TIMESYNC request of ours (`ts1` = our clock in ns,
/// `tc1 = 0`) received at `t_recv_s` on the peer's clock: what an autopilot maps `time_usec`
/// through. `None` for anything else (a reply).
fn timesync_offset(ts: &TIMESYNC_DATA, t_recv_s: f64) -> Option<f64> {
    (ts.tc1 == 0 && ts.ts1 > 0).then_some(ts.ts1 as f64 * 1e-9 - t_recv_s)
}

/// One LANDING_TARGET judged on the peer's clock (the run's epoch, shifted by the last
/// TIMESYNC) against the simulator's truth at its capture time.
fn judge(lt: &LANDING_TARGET_DATA, check: &PeerCheck, ours_minus_peer_s: f64) -> PeerTarget {
    let t_recv_s = check.epoch.elapsed().as_secs_f64();
    let t_capture_s = lt.time_usec as f64 * 1e-6;
    let floats = [
        lt.angle_x,
        lt.angle_y,
        lt.distance,
        lt.size_x,
        lt.size_y,
        lt.x,
        lt.y,
        lt.z,
        lt.q[0],
        lt.q[1],
        lt.q[2],
        lt.q[3],
    ];
    let distance = lt.distance as f64;
    let age = t_recv_s + ours_minus_peer_s - t_capture_s;
    let stale = !(age >= -1e-3 && age <= check.max_age_s);
    // Truth at the capture time on the world's clock, in body axes as the ardupilot profile sends.
    let t_world = t_capture_s - ours_minus_peer_s;
    let truth = check.world.world.truth(t_world).translation.vector;
    let want = crhf_bridge::frames::Mount::default().body_from_camera * truth;
    let got = nalgebra::Vector3::new(lt.x as f64, lt.y as f64, lt.z as f64);
    let error_m = (got - want).norm();
    let invalid = floats.iter().any(|v| !v.is_finite())
        || lt.position_valid != MavBool::MAV_BOOL_TRUE
        || (distance - truth.norm()).abs() > check.tolerance_m
        || error_m.is_nan()
        || error_m > check.tolerance_m;
    PeerTarget {
        t_recv_s,
        t_capture_s: t_world,
        age_s: age,
        error_m,
        stale,
        invalid,
    }
}

/// What the peer thread shares with its handle.
#[derive(Clone)]
struct PeerShared {
    landing_targets: Arc<AtomicU64>,
    received: Arc<std::sync::Mutex<Vec<PeerTarget>>>,
    stop: Arc<std::sync::atomic::AtomicBool>,
}

/// The peer thread: every datagram decoded by the bridge crate's MAVLink reader (a datagram may
/// carry several frames), TIMESYNC requests tracked, LANDING_TARGETs counted and judged.
fn serve_peer(sock: std::net::UdpSocket, check: Option<PeerCheck>, shared: PeerShared) {
    let mut buf = [0u8; 2048];
    let mut ours_minus_peer = 0.0;
    while !shared.stop.load(Ordering::SeqCst) {
        let Ok(len) = sock.recv(&mut buf) else {
            continue;
        };
        let mut reader = MavlinkReader::new(&buf[..len]);
        while let Ok((_, msg)) = reader.read_any_message::<MavMessage>() {
            match (&msg, &check) {
                (MavMessage::TIMESYNC(ts), Some(c)) => {
                    if let Some(o) = timesync_offset(ts, c.epoch.elapsed().as_secs_f64()) {
                        ours_minus_peer = o;
                    }
                }
                (MavMessage::LANDING_TARGET(lt), c) => {
                    shared.landing_targets.fetch_add(1, Ordering::Relaxed);
                    if let Some(c) = c {
                        let t = judge(lt, c, ours_minus_peer);
                        shared
                            .received
                            .lock()
                            .unwrap_or_else(|p| p.into_inner())
                            .push(t);
                    }
                }
                _ => {}
            }
        }
    }
}

impl LoopbackPeer {
    /// Listen on a free UDP port of 127.0.0.1.
    pub fn start(check: Option<PeerCheck>) -> anyhow::Result<Self> {
        let sock = std::net::UdpSocket::bind("127.0.0.1:0").context("binding the loopback peer")?;
        sock.set_read_timeout(Some(Duration::from_millis(100)))?;
        let port = sock.local_addr()?.port();
        let shared = PeerShared {
            landing_targets: Arc::new(AtomicU64::new(0)),
            received: Arc::new(std::sync::Mutex::new(Vec::new())),
            stop: Arc::new(std::sync::atomic::AtomicBool::new(false)),
        };
        let s = shared.clone();
        std::thread::Builder::new()
            .name("mavlink-peer".into())
            .spawn(move || serve_peer(sock, check, s))?;
        Ok(LoopbackPeer {
            port,
            landing_targets: shared.landing_targets,
            received: shared.received,
            stop: shared.stop,
        })
    }

    /// The UDP port it listens on.
    pub fn port(&self) -> u16 {
        self.port
    }

    /// LANDING_TARGETs received so far.
    pub fn landing_targets(&self) -> u64 {
        self.landing_targets.load(Ordering::Relaxed)
    }

    /// Every judged LANDING_TARGET so far (empty without a [`PeerCheck`]).
    pub fn received(&self) -> Vec<PeerTarget> {
        self.received
            .lock()
            .unwrap_or_else(|p| p.into_inner())
            .clone()
    }
}

impl Drop for LoopbackPeer {
    fn drop(&mut self) {
        self.stop.store(true, Ordering::SeqCst);
    }
}
