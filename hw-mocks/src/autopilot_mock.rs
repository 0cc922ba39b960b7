//! A mock autopilot on UDP (MAVLink 2, the `mavlink` crate): HEARTBEAT 1 Hz, ATTITUDE and
//! LOCAL_POSITION_NED 50 Hz, TIMESYNC answered and asked on its own clock, every LANDING_TARGET
//! recorded with its arrival time and judged independently (stale, non-finite, far from truth).
//! No paper equations.
//!
//! It binds 127.0.0.1:0 and replies to whoever last sent to it (the companion's `udpout`).
//! Its clock is its own: seconds since `epoch` plus `clock_offset_s`, the clock its TIMESYNC
//! answers and `time_boot_ms` use. `time_usec` is stamped on the companion's clock (docs/mavlink.md);
//! the mock maps it onto its own with the offset its own TIMESYNC requests measured (as PX4's
//! `sync_stamp` does) and judges the age there, so a stale capture, or a companion clock that
//! stepped since the last round trip, shows up as a stale or future target. Faults: [`AutopilotFault::Gone`] (a dead link: nothing sent, nothing
//! read — datagrams arriving meanwhile are dropped and counted), [`AutopilotFault::AttitudeStale`]
//! (ATTITUDE stops, the rest goes on) and [`AutopilotFault::PositionStale`].

use mavlink::dialects::development::{
    LandingTargetType, MavAutopilot, MavBool, MavFrame, MavMessage, MavModeFlag, MavState, MavType,
    ATTITUDE_DATA, HEARTBEAT_DATA, LANDING_TARGET_DATA, LOCAL_POSITION_NED_DATA, TIMESYNC_DATA,
};
use mavlink::{MavHeader, MavlinkReader, MavlinkVersion};
use std::collections::VecDeque;
use std::net::{SocketAddr, UdpSocket};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Mutex};
use std::thread::JoinHandle;
use std::time::{Duration, Instant};

/// Which flight stack the mock says it is (HEARTBEAT `autopilot`).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum AutopilotKind {
    /// MAV_AUTOPILOT_PX4.
    Px4,
    /// MAV_AUTOPILOT_ARDUPILOTMEGA.
    ArduPilot,
}

/// Expected target position (x, y, z in the message's frame, metres) at a `time_usec` given in
/// the autopilot's clock (seconds); `None` = no truth for that time.
pub type TargetTruth = Arc<dyn Fn(f64) -> Option<[f64; 3]> + Send + Sync>;

/// Vehicle state at an autopilot time (seconds): (roll, pitch, yaw) rad, local NED position m.
pub type VehicleTrack = Arc<dyn Fn(f64) -> ([f64; 3], [f64; 3]) + Send + Sync>;

/// Mock autopilot settings.
#[derive(Clone)]
pub struct AutopilotMockConfig {
    /// PX4 or ArduPilot.
    pub kind: AutopilotKind,
    /// Our system id (the vehicle's).
    pub sysid: u8,
    /// Our component id (1 = MAV_COMP_ID_AUTOPILOT1).
    pub compid: u8,
    /// The mock's clock is `epoch.elapsed() + clock_offset_s` (seconds).
    pub clock_offset_s: f64,
    /// Start of the mock's clock (default: when spawned). Give the companion's run epoch to make
    /// autopilot time = run time + `clock_offset_s` exactly.
    pub epoch: Option<Instant>,
    /// HEARTBEAT rate (Hz).
    pub heartbeat_hz: f64,
    /// ATTITUDE rate (Hz; 0 = off).
    pub attitude_hz: f64,
    /// LOCAL_POSITION_NED rate (Hz; 0 = off).
    pub position_hz: f64,
    /// Our own TIMESYNC request rate (Hz; 0 = off: then targets cannot be judged for age).
    pub timesync_hz: f64,
    /// A target captured longer than this before it arrived, on our clock, is counted stale
    /// (seconds); one this far in our future is counted as from the future.
    pub stale_age_s: f64,
    /// Truth to compare each target's x, y, z against (optional); called with `time_usec` in
    /// seconds as stamped (the companion's clock).
    pub truth: Option<TargetTruth>,
    /// A target farther than this from the truth is counted far (metres).
    pub truth_tolerance_m: f64,
    /// The vehicle's attitude and position (default: level, yaw 0, at the origin).
    pub vehicle: Option<VehicleTrack>,
    /// Keep every received LANDING_TARGET for [`AutopilotMock::targets`] (default); off, only the
    /// counters are kept (a soak measuring memory should not grow the mock's log).
    pub record_targets: bool,
}

impl std::fmt::Debug for AutopilotMockConfig {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("AutopilotMockConfig")
            .field("kind", &self.kind)
            .field("sysid", &self.sysid)
            .field("compid", &self.compid)
            .field("clock_offset_s", &self.clock_offset_s)
            .field("heartbeat_hz", &self.heartbeat_hz)
            .field("attitude_hz", &self.attitude_hz)
            .field("position_hz", &self.position_hz)
            .field("timesync_hz", &self.timesync_hz)
            .field("stale_age_s", &self.stale_age_s)
            .field("truth", &self.truth.is_some())
            .field("truth_tolerance_m", &self.truth_tolerance_m)
            .field("vehicle", &self.vehicle.is_some())
            .field("record_targets", &self.record_targets)
            .finish()
    }
}

impl AutopilotMockConfig {
    /// Defaults for `kind`: sysid 1 compid 1, clock 1000 s ahead, 1 Hz heartbeat, 50 Hz
    /// attitude and position, 5 Hz TIMESYNC, stale after 0.5 s (PX4's close-to-ground bound).
    pub fn new(kind: AutopilotKind) -> Self {
        AutopilotMockConfig {
            kind,
            sysid: 1,
            compid: 1,
            clock_offset_s: 1000.0,
            epoch: None,
            heartbeat_hz: 1.0,
            attitude_hz: 50.0,
            position_hz: 50.0,
            timesync_hz: 5.0,
            stale_age_s: 0.5,
            truth: None,
            truth_tolerance_m: 0.05,
            vehicle: None,
            record_targets: true,
        }
    }
}

/// A fault the mock plays, starting when injected.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum AutopilotFault {
    /// A dead link for this long: nothing sent, nothing read (arrivals dropped).
    Gone(Duration),
    /// No ATTITUDE for this long (heartbeats, position, TIMESYNC go on).
    AttitudeStale(Duration),
    /// No LOCAL_POSITION_NED for this long.
    PositionStale(Duration),
}

/// One LANDING_TARGET as the mock received it.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ReceivedTarget {
    /// Arrival time on the mock's clock (s).
    pub rx_s: f64,
    /// The message's `time_usec`.
    pub time_usec: u64,
    /// Arrival − capture on the mock's clock (`time_usec` mapped through its TIMESYNC estimate;
    /// `None` before the first TIMESYNC round trip), seconds.
    pub age_s: Option<f64>,
    /// The message's frame (MAV_FRAME number).
    pub frame: u8,
    /// x, y, z (m).
    pub xyz: [f32; 3],
    /// q (w, x, y, z).
    pub q: [f32; 4],
    /// distance (m).
    pub distance: f32,
    /// angle_x, angle_y (rad).
    pub angles: [f32; 2],
    /// position_valid.
    pub position_valid: bool,
    /// Older than `stale_age_s`.
    pub stale: bool,
    /// More than `stale_age_s` in the future.
    pub future: bool,
    /// Any non-finite field.
    pub non_finite: bool,
    /// |xyz − truth| where truth exists (m).
    pub truth_error_m: Option<f64>,
}

/// What the mock has seen and sent.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct AutopilotCounts {
    /// LANDING_TARGETs received.
    pub landing_targets: u64,
    /// The oldest on arrival, on the mock's clock (s; 0 before any synced one).
    pub max_age_s: f64,
    /// … of which stale (older than `stale_age_s` on the mock's clock).
    pub stale: u64,
    /// … of which stamped more than `stale_age_s` in the mock's future.
    pub future: u64,
    /// … of which arrived before any TIMESYNC round trip (age unknown).
    pub unsynced: u64,
    /// … of which with a non-finite field.
    pub non_finite: u64,
    /// … of which farther than `truth_tolerance_m` from the truth.
    pub far_from_truth: u64,
    /// … of which compared with a truth.
    pub truth_checked: u64,
    /// TARGET_RELATIVE messages received (px4-vte profile).
    pub target_relative: u64,
    /// HEARTBEATs received from the companion.
    pub companion_heartbeats: u64,
    /// TIMESYNC requests answered.
    pub timesync_answered: u64,
    /// Replies to our own TIMESYNC requests.
    pub timesync_replies: u64,
    /// Datagrams dropped while the link was gone.
    pub dropped_while_gone: u64,
    /// Datagrams with bytes that did not decode.
    pub undecodable: u64,
    /// HEARTBEATs sent.
    pub heartbeats_sent: u64,
    /// ATTITUDEs sent.
    pub attitudes_sent: u64,
    /// LOCAL_POSITION_NEDs sent.
    pub positions_sent: u64,
}

#[derive(Default)]
struct State {
    counts: AutopilotCounts,
    targets: Vec<ReceivedTarget>,
    gone_until: Option<Instant>,
    attitude_stale_until: Option<Instant>,
    position_stale_until: Option<Instant>,
    /// Companion clock − our clock, from the latest reply to our TIMESYNC (s), and its RTT.
    companion_offset: Option<(f64, f64)>,
}

struct Shared {
    state: Mutex<State>,
    stop: AtomicBool,
}

impl Shared {
    fn lock(&self) -> std::sync::MutexGuard<'_, State> {
        self.state.lock().unwrap_or_else(|p| p.into_inner())
    }
}

/// A running mock autopilot (its thread stops when dropped).
pub struct AutopilotMock {
    port: u16,
    shared: Arc<Shared>,
    epoch: Instant,
    clock_offset_s: f64,
    thread: Option<JoinHandle<()>>,
}

impl AutopilotMock {
    /// Bind 127.0.0.1:0 and start playing the autopilot.
    pub fn spawn(cfg: AutopilotMockConfig) -> std::io::Result<Self> {
        let sock = UdpSocket::bind("127.0.0.1:0")?;
        let port = sock.local_addr()?.port();
        let epoch = cfg.epoch.unwrap_or_else(Instant::now);
        let shared = Arc::new(Shared {
            state: Mutex::new(State::default()),
            stop: AtomicBool::new(false),
        });
        let clock_offset_s = cfg.clock_offset_s;
        let s = shared.clone();
        let thread = std::thread::Builder::new()
            .name("autopilot-mock".into())
            .spawn(move || Runner::new(cfg, sock, s, epoch).run())?;
        Ok(AutopilotMock {
            port,
            shared,
            epoch,
            clock_offset_s,
            thread: Some(thread),
        })
    }

    /// The UDP port it listens on.
    pub fn port(&self) -> u16 {
        self.port
    }

    /// The address the companion should send to: `udpout:127.0.0.1:PORT`.
    pub fn address(&self) -> String {
        format!("udpout:127.0.0.1:{}", self.port)
    }

    /// The mock's clock now (s).
    pub fn now_s(&self) -> f64 {
        self.epoch.elapsed().as_secs_f64() + self.clock_offset_s
    }

    /// Start a fault now.
    pub fn inject(&self, fault: AutopilotFault) {
        let until = Instant::now();
        let mut st = self.shared.lock();
        match fault {
            AutopilotFault::Gone(d) => st.gone_until = Some(until + d),
            AutopilotFault::AttitudeStale(d) => st.attitude_stale_until = Some(until + d),
            AutopilotFault::PositionStale(d) => st.position_stale_until = Some(until + d),
        }
    }

    /// Counters so far.
    pub fn counts(&self) -> AutopilotCounts {
        self.shared.lock().counts
    }

    /// Every LANDING_TARGET received so far, in arrival order.
    pub fn targets(&self) -> Vec<ReceivedTarget> {
        self.shared.lock().targets.clone()
    }

    /// Take the received LANDING_TARGETs (the counters keep counting).
    pub fn take_targets(&self) -> Vec<ReceivedTarget> {
        std::mem::take(&mut self.shared.lock().targets)
    }

    /// Companion clock − mock clock from the latest TIMESYNC reply (s), and that round trip (s).
    pub fn companion_offset(&self) -> Option<(f64, f64)> {
        self.shared.lock().companion_offset
    }
}

impl Drop for AutopilotMock {
    fn drop(&mut self) {
        self.shared.stop.store(true, Ordering::SeqCst);
        if let Some(t) = self.thread.take() {
            let _ = t.join();
        }
    }
}

/// A periodic send: next due time and period.
struct Every {
    next: Instant,
    period: Option<Duration>,
}

impl Every {
    fn new(hz: f64, now: Instant) -> Self {
        Every {
            next: now,
            period: (hz > 0.0 && hz.is_finite()).then(|| Duration::from_secs_f64(1.0 / hz)),
        }
    }

    /// Whether a send is due at `now`; schedules the next one (no burst after a pause).
    fn due(&mut self, now: Instant) -> bool {
        let Some(p) = self.period else {
            return false;
        };
        if now < self.next {
            return false;
        }
        self.next += p;
        if self.next <= now {
            self.next = now + p;
        }
        true
    }

    fn next(&self) -> Option<Instant> {
        self.period.map(|_| self.next)
    }
}

struct Runner {
    cfg: AutopilotMockConfig,
    sock: UdpSocket,
    shared: Arc<Shared>,
    epoch: Instant,
    peer: Option<SocketAddr>,
    seq: u8,
    pending_timesync: VecDeque<i64>,
}

fn active(until: Option<Instant>, now: Instant) -> bool {
    until.is_some_and(|u| now < u)
}

impl Runner {
    fn new(cfg: AutopilotMockConfig, sock: UdpSocket, shared: Arc<Shared>, epoch: Instant) -> Self {
        Runner {
            cfg,
            sock,
            shared,
            epoch,
            peer: None,
            seq: 0,
            pending_timesync: VecDeque::new(),
        }
    }

    fn clock_s(&self, at: Instant) -> f64 {
        at.saturating_duration_since(self.epoch).as_secs_f64() + self.cfg.clock_offset_s
    }

    fn run(mut self) {
        let now = Instant::now();
        let mut hb = Every::new(self.cfg.heartbeat_hz, now);
        let mut att = Every::new(self.cfg.attitude_hz, now);
        let mut pos = Every::new(self.cfg.position_hz, now);
        let mut ts = Every::new(self.cfg.timesync_hz, now);
        let mut buf = vec![0u8; 65_536];
        while !self.shared.stop.load(Ordering::SeqCst) {
            let now = Instant::now();
            let next = [hb.next(), att.next(), pos.next(), ts.next()]
                .into_iter()
                .flatten()
                .min()
                .unwrap_or(now + Duration::from_millis(20));
            let wait = next
                .saturating_duration_since(now)
                .clamp(Duration::from_micros(500), Duration::from_millis(20));
            let _ = self.sock.set_read_timeout(Some(wait));
            if let Ok((len, from)) = self.sock.recv_from(&mut buf) {
                let rx = Instant::now();
                let gone = active(self.shared.lock().gone_until, rx);
                if gone {
                    self.shared.lock().counts.dropped_while_gone += 1;
                } else {
                    self.peer = Some(from);
                    let data = buf[..len].to_vec();
                    self.on_datagram(&data, rx);
                }
            }
            let now = Instant::now();
            let (gone, att_stale, pos_stale) = {
                let st = self.shared.lock();
                (
                    active(st.gone_until, now),
                    active(st.attitude_stale_until, now),
                    active(st.position_stale_until, now),
                )
            };
            let t = self.clock_s(now);
            let send = !gone && self.peer.is_some();
            if hb.due(now) && send {
                self.send_heartbeat();
            }
            if att.due(now) && send && !att_stale {
                self.send_attitude(t);
            }
            if pos.due(now) && send && !pos_stale {
                self.send_position(t);
            }
            if ts.due(now) && send {
                let ts1 = (t * 1e9).round() as i64;
                self.pending_timesync.push_back(ts1);
                while self.pending_timesync.len() > 16 {
                    self.pending_timesync.pop_front();
                }
                self.send(MavMessage::TIMESYNC(TIMESYNC_DATA {
                    tc1: 0,
                    ts1,
                    target_system: 0,
                    target_component: 0,
                }));
            }
        }
    }

    fn send(&mut self, msg: MavMessage) {
        let Some(peer) = self.peer else { return };
        let header = MavHeader {
            system_id: self.cfg.sysid as u32,
            component_id: self.cfg.compid,
            sequence: self.seq,
        };
        self.seq = self.seq.wrapping_add(1);
        let mut out = Vec::with_capacity(64);
        if mavlink::write_versioned_msg(&mut out, MavlinkVersion::V2, header, &msg).is_ok() {
            let _ = self.sock.send_to(&out, peer);
        }
    }

    fn send_heartbeat(&mut self) {
        let autopilot = match self.cfg.kind {
            AutopilotKind::Px4 => MavAutopilot::MAV_AUTOPILOT_PX4,
            AutopilotKind::ArduPilot => MavAutopilot::MAV_AUTOPILOT_ARDUPILOTMEGA,
        };
        self.send(MavMessage::HEARTBEAT(HEARTBEAT_DATA {
            custom_mode: 0,
            mavtype: MavType::MAV_TYPE_QUADROTOR,
            autopilot,
            base_mode: MavModeFlag::MAV_MODE_FLAG_CUSTOM_MODE_ENABLED,
            system_status: MavState::MAV_STATE_ACTIVE,
            mavlink_version: 3,
        }));
        self.shared.lock().counts.heartbeats_sent += 1;
    }

    fn vehicle(&self, t: f64) -> ([f64; 3], [f64; 3]) {
        self.cfg
            .vehicle
            .as_ref()
            .map_or(([0.0; 3], [0.0; 3]), |v| v(t))
    }

    fn send_attitude(&mut self, t: f64) {
        let (rpy, _) = self.vehicle(t);
        self.send(MavMessage::ATTITUDE(ATTITUDE_DATA {
            time_boot_ms: (t * 1e3) as u32,
            roll: rpy[0] as f32,
            pitch: rpy[1] as f32,
            yaw: rpy[2] as f32,
            rollspeed: 0.0,
            pitchspeed: 0.0,
            yawspeed: 0.0,
        }));
        self.shared.lock().counts.attitudes_sent += 1;
    }

    fn send_position(&mut self, t: f64) {
        let (_, p) = self.vehicle(t);
        self.send(MavMessage::LOCAL_POSITION_NED(LOCAL_POSITION_NED_DATA {
            time_boot_ms: (t * 1e3) as u32,
            x: p[0] as f32,
            y: p[1] as f32,
            z: p[2] as f32,
            vx: 0.0,
            vy: 0.0,
            vz: 0.0,
        }));
        self.shared.lock().counts.positions_sent += 1;
    }

    fn on_datagram(&mut self, data: &[u8], rx: Instant) {
        let mut reader = MavlinkReader::new(data);
        let mut decoded = 0usize;
        while let Ok((h, msg)) = reader.read_any_message::<MavMessage>() {
            decoded += 1;
            self.on_message(&h, &msg, rx);
        }
        if decoded == 0 {
            self.shared.lock().counts.undecodable += 1;
        }
    }

    fn on_message(&mut self, h: &MavHeader, msg: &MavMessage, rx: Instant) {
        let t = self.clock_s(rx);
        match msg {
            MavMessage::HEARTBEAT(_) => self.shared.lock().counts.companion_heartbeats += 1,
            MavMessage::TIMESYNC(ts) if ts.tc1 == 0 => {
                // A request: mirror ts1, our clock in tc1 (as PX4's and ArduPilot's handlers do).
                self.send(MavMessage::TIMESYNC(TIMESYNC_DATA {
                    tc1: ((t * 1e9).round() as i64).max(1),
                    ts1: ts.ts1,
                    target_system: h.system_id.min(255) as u8,
                    target_component: h.component_id,
                }));
                self.shared.lock().counts.timesync_answered += 1;
            }
            MavMessage::TIMESYNC(ts) => {
                if let Some(i) = self.pending_timesync.iter().position(|&p| p == ts.ts1) {
                    self.pending_timesync.remove(i);
                    let sent = ts.ts1 as f64 * 1e-9;
                    let rtt = t - sent;
                    let offset = ts.tc1 as f64 * 1e-9 - 0.5 * (sent + t);
                    let mut st = self.shared.lock();
                    st.counts.timesync_replies += 1;
                    st.companion_offset = Some((offset, rtt));
                }
            }
            MavMessage::LANDING_TARGET(lt) => {
                let r = self.judge(lt, t);
                let mut st = self.shared.lock();
                let c = &mut st.counts;
                c.landing_targets += 1;
                c.stale += r.stale as u64;
                c.future += r.future as u64;
                c.unsynced += r.age_s.is_none() as u64;
                c.max_age_s = r.age_s.map_or(c.max_age_s, |a| c.max_age_s.max(a));
                c.non_finite += r.non_finite as u64;
                if let Some(e) = r.truth_error_m {
                    c.truth_checked += 1;
                    c.far_from_truth += (!(e <= self.cfg.truth_tolerance_m)) as u64;
                }
                if self.cfg.record_targets {
                    st.targets.push(r);
                }
            }
            MavMessage::TARGET_RELATIVE(_) => self.shared.lock().counts.target_relative += 1,
            _ => {}
        }
    }

    /// Judge one LANDING_TARGET with nothing but its own fields and the mock's clock.
    fn judge(&self, lt: &LANDING_TARGET_DATA, rx_s: f64) -> ReceivedTarget {
        let offset = self.shared.lock().companion_offset.map(|o| o.0);
        let age_s = offset.map(|o| rx_s - (lt.time_usec as f64 * 1e-6 - o));
        let fields = [
            lt.x,
            lt.y,
            lt.z,
            lt.q[0],
            lt.q[1],
            lt.q[2],
            lt.q[3],
            lt.distance,
            lt.angle_x,
            lt.angle_y,
            lt.size_x,
            lt.size_y,
        ];
        let non_finite = fields.iter().any(|v| !v.is_finite());
        let truth_error_m = self
            .cfg
            .truth
            .as_ref()
            .and_then(|f| f(lt.time_usec as f64 * 1e-6))
            .map(|p| {
                let d = [lt.x as f64 - p[0], lt.y as f64 - p[1], lt.z as f64 - p[2]];
                (d[0] * d[0] + d[1] * d[1] + d[2] * d[2]).sqrt()
            })
            .map(|e| if e.is_finite() { e } else { f64::INFINITY });
        ReceivedTarget {
            rx_s,
            time_usec: lt.time_usec,
            age_s,
            frame: lt.frame as u8,
            xyz: [lt.x, lt.y, lt.z],
            q: lt.q,
            distance: lt.distance,
            angles: [lt.angle_x, lt.angle_y],
            position_valid: lt.position_valid == MavBool::MAV_BOOL_TRUE,
            stale: age_s.is_some_and(|a| a > self.cfg.stale_age_s),
            future: age_s.is_some_and(|a| a < -self.cfg.stale_age_s),
            non_finite,
            truth_error_m,
        }
    }
}

/// A LANDING_TARGET as a companion would send it (tests and drills): BODY_FRD, position valid.
pub fn landing_target(time_usec: u64, xyz: [f32; 3]) -> MavMessage {
    let d = (xyz[0] * xyz[0] + xyz[1] * xyz[1] + xyz[2] * xyz[2]).sqrt();
    MavMessage::LANDING_TARGET(LANDING_TARGET_DATA {
        time_usec,
        angle_x: xyz[1].atan2(xyz[2]),
        angle_y: (-xyz[0]).atan2(xyz[2]),
        distance: d,
        size_x: 0.0,
        size_y: 0.0,
        target_num: 0,
        frame: MavFrame::MAV_FRAME_BODY_FRD,
        x: xyz[0],
        y: xyz[1],
        z: xyz[2],
        q: [1.0, 0.0, 0.0, 0.0],
        mavtype: LandingTargetType::LANDING_TARGET_TYPE_VISION_FIDUCIAL,
        position_valid: MavBool::MAV_BOOL_TRUE,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A companion on a plain UDP socket, speaking through the `mavlink` crate only.
    struct Companion {
        sock: UdpSocket,
        to: SocketAddr,
        seq: u8,
    }

    impl Companion {
        fn new(mock: &AutopilotMock) -> Self {
            let sock = UdpSocket::bind("127.0.0.1:0").unwrap();
            sock.set_read_timeout(Some(Duration::from_millis(50)))
                .unwrap();
            Companion {
                sock,
                to: format!("127.0.0.1:{}", mock.port()).parse().unwrap(),
                seq: 0,
            }
        }

        fn send(&mut self, msg: &MavMessage) {
            let h = MavHeader {
                system_id: 1,
                component_id: 191,
                sequence: self.seq,
            };
            self.seq = self.seq.wrapping_add(1);
            let mut out = Vec::new();
            mavlink::write_versioned_msg(&mut out, MavlinkVersion::V2, h, msg).unwrap();
            self.sock.send_to(&out, self.to).unwrap();
        }

        fn heartbeat(&mut self) {
            self.send(&MavMessage::HEARTBEAT(HEARTBEAT_DATA {
                mavtype: MavType::MAV_TYPE_ONBOARD_CONTROLLER,
                autopilot: MavAutopilot::MAV_AUTOPILOT_INVALID,
                ..Default::default()
            }));
        }

        /// Everything that arrives for `d`, with its arrival instant.
        fn collect(&self, d: Duration) -> Vec<(Instant, MavHeader, MavMessage)> {
            let end = Instant::now() + d;
            let mut out = Vec::new();
            let mut buf = [0u8; 4096];
            while Instant::now() < end {
                if let Ok(n) = self.sock.recv(&mut buf) {
                    let at = Instant::now();
                    let mut r = MavlinkReader::new(&buf[..n]);
                    while let Ok((h, m)) = r.read_any_message::<MavMessage>() {
                        out.push((at, h, m));
                    }
                }
            }
            out
        }
    }

    fn count(msgs: &[(Instant, MavHeader, MavMessage)], id: u32) -> usize {
        use mavlink::Message;
        msgs.iter().filter(|m| m.2.message_id() == id).count()
    }

    #[test]
    fn streams_heartbeat_and_attitude_as_a_quadrotor_autopilot() {
        let mock = AutopilotMock::spawn(AutopilotMockConfig::new(AutopilotKind::Px4)).unwrap();
        let mut c = Companion::new(&mock);
        c.heartbeat();
        let msgs = c.collect(Duration::from_millis(1500));
        let hbs: Vec<_> = msgs
            .iter()
            .filter_map(|(_, h, m)| match m {
                MavMessage::HEARTBEAT(hb) => Some((h, hb)),
                _ => None,
            })
            .collect();
        assert!(
            (1..=3).contains(&hbs.len()),
            "{} heartbeats in 1.5 s",
            hbs.len()
        );
        for (h, hb) in &hbs {
            assert_eq!((h.system_id, h.component_id), (1, 1));
            assert_eq!(hb.mavtype, MavType::MAV_TYPE_QUADROTOR);
            assert_eq!(hb.autopilot, MavAutopilot::MAV_AUTOPILOT_PX4);
        }
        // 50 Hz for 1.5 s; generous bounds against a loaded host.
        let att = count(&msgs, 30);
        assert!((40..=80).contains(&att), "{att} ATTITUDE in 1.5 s");
        assert!(count(&msgs, 32) >= 40, "LOCAL_POSITION_NED streams too");
        assert_eq!(mock.counts().companion_heartbeats, 1);
    }

    #[test]
    fn answers_timesync_on_its_own_clock() {
        let mut cfg = AutopilotMockConfig::new(AutopilotKind::ArduPilot);
        cfg.clock_offset_s = 4321.0;
        let mock = AutopilotMock::spawn(cfg).unwrap();
        let mut c = Companion::new(&mock);
        c.heartbeat();
        let start = Instant::now();
        let ours = |at: Instant| at.duration_since(start).as_secs_f64() + 7.0;
        let sent = Instant::now();
        let ts1 = (ours(sent) * 1e9) as i64;
        c.send(&MavMessage::TIMESYNC(TIMESYNC_DATA {
            tc1: 0,
            ts1,
            target_system: 1,
            target_component: 1,
        }));
        let msgs = c.collect(Duration::from_millis(300));
        let (at, reply) = msgs
            .iter()
            .find_map(|(at, _, m)| match m {
                MavMessage::TIMESYNC(t) if t.ts1 == ts1 && t.tc1 != 0 => Some((*at, t.clone())),
                _ => None,
            })
            .expect("TIMESYNC answered");
        assert_eq!((reply.target_system, reply.target_component), (1, 191));
        // Its clock ≈ ours + (4321 − 7) at the midpoint of the round trip.
        let mid = 0.5 * (ours(sent) + ours(at));
        let offset = reply.tc1 as f64 * 1e-9 - mid;
        assert!((offset - 4314.0).abs() < 0.05, "offset {offset}");
        // It also asks for our time: a request (tc1 = 0) from it within the first second.
        let asks = c.collect(Duration::from_millis(1100));
        let req = asks.iter().find_map(|(_, _, m)| match m {
            MavMessage::TIMESYNC(t) if t.tc1 == 0 => Some(t.clone()),
            _ => None,
        });
        let req = req.expect("mock sends TIMESYNC requests");
        c.send(&MavMessage::TIMESYNC(TIMESYNC_DATA {
            tc1: (ours(Instant::now()) * 1e9) as i64,
            ts1: req.ts1,
            target_system: 1,
            target_component: 1,
        }));
        std::thread::sleep(Duration::from_millis(100));
        let (off, rtt) = mock.companion_offset().expect("reply measured");
        // Our reply left up to a second after its request: the midpoint is good to half the RTT.
        assert!((0.0..1.5).contains(&rtt), "rtt {rtt}");
        assert!(
            (off + 4314.0).abs() < 0.5 * rtt + 0.02,
            "companion offset {off}"
        );
        assert_eq!(mock.counts().timesync_answered, 1);
    }

    #[test]
    fn judges_each_landing_target_on_its_own_clock_and_truth() {
        let mut cfg = AutopilotMockConfig::new(AutopilotKind::ArduPilot);
        cfg.clock_offset_s = 100.0;
        cfg.stale_age_s = 0.2;
        cfg.truth = Some(Arc::new(|_t| Some([0.0, 0.0, 2.0])));
        cfg.truth_tolerance_m = 0.01;
        let mock = AutopilotMock::spawn(cfg).unwrap();
        let mut c = Companion::new(&mock);
        c.heartbeat();
        // Before any TIMESYNC round trip the age cannot be judged.
        let start = Instant::now();
        let ours_us = || ((start.elapsed().as_secs_f64() + 7.0) * 1e6) as u64;
        c.send(&landing_target(ours_us(), [0.0, 0.0, 2.0]));
        // Answer the mock's TIMESYNC request at once, on our clock.
        let t0 = Instant::now();
        loop {
            assert!(t0.elapsed() < Duration::from_secs(3), "no TIMESYNC request");
            let req = c
                .collect(Duration::from_millis(20))
                .into_iter()
                .find_map(|m| match m.2 {
                    MavMessage::TIMESYNC(t) if t.tc1 == 0 => Some(t),
                    _ => None,
                });
            if let Some(req) = req {
                c.send(&MavMessage::TIMESYNC(TIMESYNC_DATA {
                    tc1: (ours_us() * 1000) as i64,
                    ts1: req.ts1,
                    target_system: 1,
                    target_component: 1,
                }));
                break;
            }
        }
        std::thread::sleep(Duration::from_millis(50));
        c.send(&landing_target(ours_us(), [0.0, 0.0, 2.0])); // fresh, on truth
        c.send(&landing_target(ours_us() - 1_000_000, [0.0, 0.0, 2.0])); // 1 s old
        c.send(&landing_target(ours_us() + 1_000_000, [0.0, 0.0, 2.0])); // 1 s ahead
        c.send(&landing_target(ours_us(), [0.0, 0.1, 2.0])); // 10 cm off
        c.send(&landing_target(ours_us(), [f32::NAN, 0.0, 2.0])); // NaN
        std::thread::sleep(Duration::from_millis(200));
        let k = mock.counts();
        assert_eq!(k.landing_targets, 6);
        assert_eq!(k.unsynced, 1);
        assert_eq!((k.stale, k.future, k.non_finite), (1, 1, 1));
        assert_eq!((k.truth_checked, k.far_from_truth), (6, 2), "off and NaN");
        let t = mock.targets();
        assert_eq!(t[0].age_s, None);
        // The mock's clock runs 93 s ahead of ours, yet a fresh capture is judged fresh.
        let a = t[1].age_s.unwrap();
        assert!((-0.02..0.2).contains(&a), "fresh target aged {a}");
        assert!(!t[1].stale && t[1].truth_error_m.unwrap() < 1e-6);
        assert!((t[2].age_s.unwrap() - 1.0).abs() < 0.1);
        assert!((t[4].truth_error_m.unwrap() - 0.1).abs() < 1e-6);
        assert_eq!(t[1].frame, MavFrame::MAV_FRAME_BODY_FRD as u8);
        assert!(t[1].position_valid);
    }

    #[test]
    fn without_the_target_log_only_counts_are_kept() {
        let mut cfg = AutopilotMockConfig::new(AutopilotKind::ArduPilot);
        cfg.record_targets = false;
        let mock = AutopilotMock::spawn(cfg).unwrap();
        let mut c = Companion::new(&mock);
        for k in 0..3 {
            c.send(&landing_target(k, [0.0, 0.0, 2.0]));
        }
        std::thread::sleep(Duration::from_millis(150));
        assert_eq!(mock.counts().landing_targets, 3);
        assert!(mock.targets().is_empty());
    }

    #[test]
    fn gone_neither_sends_nor_reads_then_comes_back() {
        let mock = AutopilotMock::spawn(AutopilotMockConfig::new(AutopilotKind::Px4)).unwrap();
        let mut c = Companion::new(&mock);
        c.heartbeat();
        assert!(count(&c.collect(Duration::from_millis(300)), 30) > 5);
        mock.inject(AutopilotFault::Gone(Duration::from_millis(600)));
        // Drain what was in flight when the link died.
        c.collect(Duration::from_millis(50));
        let us = (mock.now_s() * 1e6) as u64;
        c.send(&landing_target(us, [0.0, 0.0, 2.0]));
        let during = c.collect(Duration::from_millis(450));
        assert!(
            during.is_empty(),
            "{} messages from a dead link",
            during.len()
        );
        assert_eq!(mock.counts().landing_targets, 0, "nothing read while gone");
        assert_eq!(mock.counts().dropped_while_gone, 1);
        std::thread::sleep(Duration::from_millis(150));
        let after = c.collect(Duration::from_millis(400));
        assert!(count(&after, 30) > 5, "attitude back");
        c.send(&landing_target(
            (mock.now_s() * 1e6) as u64,
            [0.0, 0.0, 2.0],
        ));
        std::thread::sleep(Duration::from_millis(100));
        assert_eq!(mock.counts().landing_targets, 1, "reads again");
    }

    #[test]
    fn attitude_stale_stops_attitude_only() {
        let mock = AutopilotMock::spawn(AutopilotMockConfig::new(AutopilotKind::Px4)).unwrap();
        let mut c = Companion::new(&mock);
        c.heartbeat();
        c.collect(Duration::from_millis(200));
        mock.inject(AutopilotFault::AttitudeStale(Duration::from_millis(1300)));
        c.collect(Duration::from_millis(30));
        let during = c.collect(Duration::from_millis(1150));
        assert_eq!(count(&during, 30), 0, "no ATTITUDE while stale");
        assert!(count(&during, 32) > 20, "position still streams");
        assert!(count(&during, 0) >= 1, "heartbeats go on");
        std::thread::sleep(Duration::from_millis(200));
        assert!(count(&c.collect(Duration::from_millis(300)), 30) > 5);
    }
}
