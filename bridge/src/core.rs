//! The bridge's state machine, free of sockets and clocks: identity, TIMESYNC, vehicle state, gating.
//! No paper equations. Every entry point takes `now_s` (our monotonic seconds) so tests are exact.

use crate::config::{BridgeConfig, ConfigError, Degradation, Profile};
use crate::frames::{attitude_from_euler, Mount};
use crate::profile::{self, TargetEstimate};
use crate::timesync::{SampleVerdict, TimesyncEstimator};
use crate::vehicle::{Freshness, StateError, VehicleStateBuffer};
use mavlink::dialects::development::{
    MavAutopilot, MavMessage, MavModeFlag, MavState, MavType, HEARTBEAT_DATA, TIMESYNC_DATA,
};
use mavlink::{MavHeader, Message};
use nalgebra::{Quaternion, UnitQuaternion, Vector3};
use std::collections::{BTreeMap, VecDeque};
use std::fmt;

/// MAV_COMP_ID_AUTOPILOT1: where vehicle state comes from until a HEARTBEAT says otherwise.
const AUTOPILOT_COMPID: u8 = 1;
/// Our own TIMESYNC requests older than this are forgotten, seconds.
const PENDING_TIMESYNC_S: f64 = 5.0;
/// A capture time this far in the future is a clock error, not an estimate, seconds.
const FUTURE_TOLERANCE_S: f64 = 0.005;
/// TIMESYNC requests go at 10 Hz until this many samples are in the estimator's window.
const FAST_TIMESYNC_SAMPLES: usize = 8;
/// Vehicle-frame targets wait this long after our first TIMESYNC request for a reply before
/// vehicle state is placed by arrival time instead, seconds.
const TIMESYNC_GRACE_S: f64 = 2.0;
/// Latencies kept for percentiles.
const LATENCY_WINDOW: usize = 2048;
/// Euler angles beyond this (rad) in ATTITUDE are refused: no autopilot reports them.
const MAX_EULER_RAD: f32 = 4.0 * std::f32::consts::PI;
/// LOCAL_POSITION_NED components beyond this (m) are refused as broken input.
const MAX_LOCAL_POSITION_M: f64 = 1.0e6;

/// A message ready for the wire, with its header (sequence already assigned).
#[derive(Debug, Clone, PartialEq)]
pub struct Outgoing {
    /// Our system and component ids, and the link sequence number.
    pub header: MavHeader,
    /// The message.
    pub message: MavMessage,
}

/// Why an estimate was not sent.
#[derive(Debug, Clone, PartialEq)]
pub enum Suppressed {
    /// The estimator flagged it invalid.
    Invalid,
    /// More degraded than `max_degradation` (plane-only always is).
    Degraded(Degradation),
    /// Older than `max_age_s` when it reached the bridge.
    Stale {
        /// now − capture time, seconds.
        age_s: f64,
    },
    /// Capture time ahead of our clock: a clock error upstream.
    FromFuture {
        /// capture time − now, seconds.
        ahead_s: f64,
    },
    /// Capture time not after the last sent one (time_usec must be monotonic).
    OutOfOrder,
    /// Within 1/max_rate_hz of the last sent capture time.
    RateLimited,
    /// Pose has NaN/inf, the tag is behind the camera, or the distance is zero.
    BadGeometry(&'static str),
    /// The profile needs vehicle state at the image time and there is none fresh.
    NoVehicleState(StateError),
}

impl Suppressed {
    /// A short stable key for counters and logs.
    pub fn key(&self) -> &'static str {
        match self {
            Suppressed::Invalid => "invalid",
            Suppressed::Degraded(_) => "degraded",
            Suppressed::Stale { .. } => "stale",
            Suppressed::FromFuture { .. } => "from_future",
            Suppressed::OutOfOrder => "out_of_order",
            Suppressed::RateLimited => "rate_limited",
            Suppressed::BadGeometry(_) => "bad_geometry",
            Suppressed::NoVehicleState(_) => "no_vehicle_state",
        }
    }
}

impl fmt::Display for Suppressed {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            Suppressed::Invalid => write!(f, "estimate flagged invalid"),
            Suppressed::Degraded(d) => {
                write!(f, "estimate degraded to {d}, beyond the configured limit")
            }
            Suppressed::Stale { age_s } => write!(f, "estimate is {age_s:.3} s old"),
            Suppressed::FromFuture { ahead_s } => {
                write!(
                    f,
                    "capture time is {ahead_s:.3} s in the future (clock error)"
                )
            }
            Suppressed::OutOfOrder => write!(f, "capture time not after the last sent target"),
            Suppressed::RateLimited => write!(f, "rate cap"),
            Suppressed::BadGeometry(why) => write!(f, "bad geometry: {why}"),
            Suppressed::NoVehicleState(e) => write!(f, "no fresh vehicle state: {e}"),
        }
    }
}

/// Counters and figures for logs and status.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct BridgeStats {
    /// Target messages produced.
    pub sent: u64,
    /// Estimates not sent, by [`Suppressed::key`].
    pub suppressed: BTreeMap<&'static str, u64>,
    /// HEARTBEATs produced.
    pub heartbeats: u64,
    /// TIMESYNC requests from the autopilot answered.
    pub timesync_answered: u64,
    /// Our own TIMESYNC requests sent.
    pub timesync_requests: u64,
    /// Replies to our requests used for the estimate.
    pub timesync_accepted: u64,
    /// Replies to our requests rejected as outliers.
    pub timesync_rejected: u64,
    /// Autopilot clock − our clock, seconds.
    pub timesync_offset_s: Option<f64>,
    /// Median TIMESYNC round trip, seconds.
    pub timesync_rtt_s: Option<f64>,
    /// ATTITUDE / ATTITUDE_QUATERNION samples taken.
    pub attitude_samples: u64,
    /// Vehicle-state messages refused as non-finite or out of range (hostile or broken input).
    pub rejected_inputs: u64,
    /// LOCAL_POSITION_NED samples taken.
    pub position_samples: u64,
    /// Autopilot (sysid, compid) learned from its HEARTBEAT.
    pub autopilot: Option<(u8, u8)>,
    /// Vehicle state and TIMESYNC from anyone but the autopilot, ignored.
    pub untrusted_dropped: u64,
    /// TIMESYNC requests beyond `timesync_answer_max_hz`, not answered.
    pub timesync_flood_dropped: u64,
    /// Whether the link signs and checks signatures (MAVLink 2 signing).
    pub signing: bool,
    /// Incoming frames with a valid signature (signing on).
    pub signed_accepted: u64,
    /// Incoming unsigned frames dropped (signing on).
    pub unsigned_dropped: u64,
    /// Incoming frames with a bad, replayed or foreign-key signature dropped (signing on).
    pub bad_signature_dropped: u64,
    /// now − capture time at the moment of sending: (median, p99, max), seconds.
    pub latency_s: Option<(f64, f64, f64)>,
}

/// Logs each suppression reason at most once per interval, with the count in between.
#[derive(Debug, Clone, Default)]
struct LogLimiter {
    last: BTreeMap<&'static str, (f64, u64)>,
}

impl LogLimiter {
    /// Returns how many were swallowed since the last log when it is time to log again.
    fn should_log(&mut self, key: &'static str, now_s: f64, interval_s: f64) -> Option<u64> {
        match self.last.get_mut(key) {
            None => {
                self.last.insert(key, (now_s, 0));
                Some(0)
            }
            Some((t, n)) if now_s - *t >= interval_s => {
                let swallowed = *n;
                *t = now_s;
                *n = 0;
                Some(swallowed)
            }
            Some((_, n)) => {
                *n += 1;
                None
            }
        }
    }
}

/// The bridge: feed it what the link receives and what the estimator produces; it says what to send.
#[derive(Debug, Clone)]
pub struct BridgeCore {
    cfg: BridgeConfig,
    mount: Mount,
    sequence: u8,
    autopilot: Option<(u8, u8)>,
    timesync: TimesyncEstimator,
    pending_timesync: VecDeque<(i64, f64)>,
    vehicle: VehicleStateBuffer,
    started_s: Option<f64>,
    next_heartbeat_s: f64,
    next_timesync_s: f64,
    /// When our first TIMESYNC request went out (the grace for a reply starts there).
    first_timesync_request_s: Option<f64>,
    /// The arrival-time fallback has been announced in the log.
    arrival_fallback_logged: bool,
    last_estimate_s: Option<f64>,
    last_valid_s: Option<f64>,
    last_sent_capture_s: Option<f64>,
    heartbeat_stopped_logged: bool,
    latencies: VecDeque<f64>,
    stats: BridgeStats,
    logs: LogLimiter,
    /// TIMESYNC answer budget (token bucket): tokens, and when it was last refilled.
    timesync_budget: (f64, Option<f64>),
}

fn ns(t_s: f64) -> i64 {
    (t_s * 1e9).round() as i64
}

impl BridgeCore {
    /// A bridge for this configuration (validated).
    pub fn new(cfg: BridgeConfig) -> Result<Self, ConfigError> {
        cfg.validate()?;
        Ok(BridgeCore {
            mount: Mount::from_config(&cfg.mount),
            timesync: TimesyncEstimator::new(32, cfg.timesync_max_rtt_s),
            cfg,
            sequence: 0,
            autopilot: None,
            pending_timesync: VecDeque::new(),
            vehicle: VehicleStateBuffer::new(),
            started_s: None,
            next_heartbeat_s: f64::NEG_INFINITY,
            next_timesync_s: f64::NEG_INFINITY,
            first_timesync_request_s: None,
            arrival_fallback_logged: false,
            last_estimate_s: None,
            last_valid_s: None,
            last_sent_capture_s: None,
            heartbeat_stopped_logged: false,
            latencies: VecDeque::new(),
            stats: BridgeStats::default(),
            logs: LogLimiter::default(),
            timesync_budget: (0.0, None),
        })
    }

    /// The configuration in use.
    pub fn config(&self) -> &BridgeConfig {
        &self.cfg
    }

    /// The camera mounting in use.
    pub fn mount(&self) -> &Mount {
        &self.mount
    }

    /// Our system id: configured, else the autopilot's once learned, else 1.
    pub fn sysid(&self) -> u8 {
        self.cfg.sysid.or(self.autopilot.map(|a| a.0)).unwrap_or(1)
    }

    /// Current TIMESYNC estimate of autopilot − our clock, seconds.
    pub fn timesync_offset_s(&self) -> Option<f64> {
        self.timesync.offset_s()
    }

    /// Counters and figures so far.
    pub fn stats(&self) -> BridgeStats {
        let mut s = self.stats.clone();
        s.timesync_offset_s = self.timesync.offset_s();
        s.timesync_rtt_s = self.timesync.rtt_s();
        s.timesync_accepted = self.timesync.accepted();
        s.timesync_rejected = self.timesync.rejected();
        s.autopilot = self.autopilot;
        if !self.latencies.is_empty() {
            let mut v: Vec<f64> = self.latencies.iter().copied().collect();
            v.sort_by(f64::total_cmp);
            let pick = |q: f64| v[((v.len() - 1) as f64 * q).round() as usize];
            s.latency_s = Some((pick(0.5), pick(0.99), v[v.len() - 1]));
        }
        s
    }

    fn out(&mut self, message: MavMessage) -> Outgoing {
        let header = MavHeader {
            system_id: self.sysid() as u32,
            component_id: self.cfg.compid,
            sequence: self.sequence,
        };
        self.sequence = self.sequence.wrapping_add(1);
        Outgoing { header, message }
    }

    /// The autopilot sysid the configuration pins, if any.
    fn trusted_sysid(&self) -> Option<u8> {
        self.cfg.autopilot_sysid.or(self.cfg.sysid)
    }

    /// The (sysid, compid) whose vehicle state and TIMESYNC we accept: the learned autopilot,
    /// else the configured one, else (our sysid, MAV_COMP_ID_AUTOPILOT1).
    pub fn trusted_autopilot(&self) -> (u8, u8) {
        self.autopilot.unwrap_or((
            self.trusted_sysid().unwrap_or(self.sysid()),
            self.cfg.autopilot_compid.unwrap_or(AUTOPILOT_COMPID),
        ))
    }

    fn is_autopilot(&self, h: &MavHeader) -> bool {
        let (s, c) = self.trusted_autopilot();
        h.system_id == s as u32 && h.component_id == c
    }

    /// Handle one received message; returns the replies to send (TIMESYNC answers).
    pub fn handle_message(&mut self, h: &MavHeader, msg: &MavMessage, now_s: f64) -> Vec<Outgoing> {
        match msg {
            MavMessage::HEARTBEAT(hb) => {
                self.on_heartbeat(h, hb);
                Vec::new()
            }
            MavMessage::TIMESYNC(_)
            | MavMessage::ATTITUDE(_)
            | MavMessage::ATTITUDE_QUATERNION(_)
            | MavMessage::LOCAL_POSITION_NED(_)
                if !self.is_autopilot(h) =>
            {
                // Trust (issue 8): only the autopilot may move our clock or the vehicle state.
                self.stats.untrusted_dropped += 1;
                if let Some(n) = self
                    .logs
                    .should_log("untrusted", now_s, self.cfg.log_interval_s)
                {
                    let (s, c) = self.trusted_autopilot();
                    tracing::warn!(
                        sysid = h.system_id,
                        compid = h.component_id,
                        message = msg.message_name(),
                        swallowed_since_last = n,
                        "ignored vehicle state/TIMESYNC from a system that is not the autopilot ({s}/{c})"
                    );
                }
                Vec::new()
            }
            MavMessage::TIMESYNC(ts) => self.on_timesync(h, ts, now_s),
            MavMessage::ATTITUDE(a) => {
                // Untrusted input: a NaN or absurd angle would poison every PX4 target after it.
                let angles = [a.roll, a.pitch, a.yaw];
                if angles
                    .iter()
                    .all(|x| x.is_finite() && x.abs() <= MAX_EULER_RAD)
                {
                    let q = attitude_from_euler(a.roll as f64, a.pitch as f64, a.yaw as f64);
                    self.vehicle
                        .push_attitude(a.time_boot_ms as f64 * 1e-3, now_s, q);
                    self.stats.attitude_samples += 1;
                } else {
                    self.stats.rejected_inputs += 1;
                }
                Vec::new()
            }
            MavMessage::ATTITUDE_QUATERNION(a) => {
                let q = Quaternion::new(a.q1 as f64, a.q2 as f64, a.q3 as f64, a.q4 as f64);
                if q.coords.iter().all(|c| c.is_finite()) && (q.norm() - 1.0).abs() < 0.1 {
                    self.vehicle.push_attitude(
                        a.time_boot_ms as f64 * 1e-3,
                        now_s,
                        UnitQuaternion::from_quaternion(q),
                    );
                    self.stats.attitude_samples += 1;
                } else {
                    self.stats.rejected_inputs += 1;
                }
                Vec::new()
            }
            MavMessage::LOCAL_POSITION_NED(p) => {
                let v = Vector3::new(p.x as f64, p.y as f64, p.z as f64);
                if v.iter()
                    .all(|c| c.is_finite() && c.abs() <= MAX_LOCAL_POSITION_M)
                {
                    self.vehicle
                        .push_position(p.time_boot_ms as f64 * 1e-3, now_s, v);
                    self.stats.position_samples += 1;
                } else {
                    self.stats.rejected_inputs += 1;
                }
                Vec::new()
            }
            _ => Vec::new(),
        }
    }

    fn on_heartbeat(&mut self, h: &MavHeader, hb: &HEARTBEAT_DATA) {
        let is_vehicle = hb.autopilot != MavAutopilot::MAV_AUTOPILOT_INVALID
            && !matches!(
                hb.mavtype,
                MavType::MAV_TYPE_GCS | MavType::MAV_TYPE_ONBOARD_CONTROLLER
            );
        if !is_vehicle || self.autopilot.is_some() || h.system_id > 255 {
            return;
        }
        let sys = h.system_id as u8;
        if self.trusted_sysid().is_some_and(|want| want != sys)
            || self
                .cfg
                .autopilot_compid
                .is_some_and(|want| want != h.component_id)
        {
            return;
        }
        self.autopilot = Some((sys, h.component_id));
        tracing::info!(
            sysid = sys,
            compid = h.component_id,
            autopilot = ?hb.autopilot,
            "autopilot found; we speak as sysid {} compid {}",
            self.sysid(),
            self.cfg.compid
        );
    }

    fn on_timesync(&mut self, h: &MavHeader, ts: &TIMESYNC_DATA, now_s: f64) -> Vec<Outgoing> {
        let for_us = (ts.target_system == 0 || ts.target_system == self.sysid())
            && (ts.target_component == 0 || ts.target_component == self.cfg.compid);
        if !for_us {
            return Vec::new();
        }
        if ts.tc1 == 0 {
            // A request: answered within a budget, so a flood cannot make us one.
            let rate = self.cfg.timesync_answer_max_hz;
            let (tokens, last) = self.timesync_budget;
            let dt = last.map_or(1.0, |t| (now_s - t).max(0.0));
            let tokens = (tokens + dt * rate).min(rate.max(1.0));
            if tokens < 1.0 {
                self.timesync_budget = (tokens, Some(now_s));
                self.stats.timesync_flood_dropped += 1;
                if let Some(n) =
                    self.logs
                        .should_log("timesync_flood", now_s, self.cfg.log_interval_s)
                {
                    tracing::warn!(
                        swallowed_since_last = n,
                        "TIMESYNC requests above {rate} Hz: not answered"
                    );
                }
                return Vec::new();
            }
            self.timesync_budget = (tokens - 1.0, Some(now_s));
            // Mirror ts1, put our clock (the one time_usec uses) in tc1.
            self.stats.timesync_answered += 1;
            let reply = MavMessage::TIMESYNC(TIMESYNC_DATA {
                tc1: ns(now_s).max(1),
                ts1: ts.ts1,
                target_system: h.system_id.min(255) as u8,
                target_component: h.component_id,
            });
            return vec![self.out(reply)];
        }
        // A reply: only to a request of ours still pending.
        if let Some(i) = self.pending_timesync.iter().position(|p| p.0 == ts.ts1) {
            let (_, sent_s) = self.pending_timesync.remove(i).unwrap_or_default();
            let verdict = self.timesync.add(sent_s, ts.tc1 as f64 * 1e-9, now_s);
            match verdict {
                SampleVerdict::Accepted => {}
                SampleVerdict::Reset => tracing::warn!(
                    offset_s = self.timesync.offset_s(),
                    "TIMESYNC: autopilot clock jumped; offset estimate restarted"
                ),
                other => {
                    if let Some(n) =
                        self.logs
                            .should_log("timesync_outlier", now_s, self.cfg.log_interval_s)
                    {
                        tracing::debug!(verdict = ?other, rtt_s = now_s - sent_s, swallowed = n, "TIMESYNC sample rejected");
                    }
                }
            }
        }
        Vec::new()
    }

    /// Without a TIMESYNC offset, vehicle state could only be placed by its arrival time, which
    /// is late by the link's delay (at 1.6 m/s, 10 ms of it is 16 mm of target). While our
    /// requests are enabled, wait `TIMESYNC_GRACE_S` from the first for a reply; after that
    /// (an autopilot that never answers) fall back to arrival time, said once in the log.
    fn await_timesync(&mut self, now_s: f64) -> Result<(), Suppressed> {
        if self.cfg.timesync_period_s <= 0.0 {
            return Ok(());
        }
        match self.first_timesync_request_s {
            Some(t0) if now_s - t0 >= TIMESYNC_GRACE_S => {
                if !self.arrival_fallback_logged {
                    self.arrival_fallback_logged = true;
                    tracing::warn!(
                        "no TIMESYNC reply from the autopilot in {TIMESYNC_GRACE_S} s: vehicle \
                         state is placed by its arrival time (late by the link's delay)"
                    );
                }
                Ok(())
            }
            _ => Err(Suppressed::NoVehicleState(StateError::Missing(
                "TIMESYNC reply",
            ))),
        }
    }

    fn heartbeat_status(&mut self, now_s: f64) -> Option<MavState> {
        let started = *self.started_s.get_or_insert(now_s);
        match self.last_estimate_s {
            None if now_s - started <= self.cfg.startup_grace_s => Some(MavState::MAV_STATE_BOOT),
            Some(t) if now_s - t <= self.cfg.pipeline_dead_s => {
                let healthy = self
                    .last_valid_s
                    .is_some_and(|v| now_s - v <= self.cfg.health_timeout_s);
                Some(if healthy {
                    MavState::MAV_STATE_ACTIVE
                } else {
                    MavState::MAV_STATE_STANDBY
                })
            }
            _ => None,
        }
    }

    /// Periodic duties due at `now_s`: HEARTBEAT (1 Hz, while the pipeline lives) and our
    /// TIMESYNC requests. Call often (every 10–50 ms); returns what to send.
    pub fn poll(&mut self, now_s: f64) -> Vec<Outgoing> {
        let mut out = Vec::new();
        if now_s >= self.next_heartbeat_s {
            self.next_heartbeat_s =
                if self.next_heartbeat_s.is_finite() && now_s - self.next_heartbeat_s < 1.0 {
                    self.next_heartbeat_s + 1.0
                } else {
                    now_s + 1.0
                };
            match self.heartbeat_status(now_s) {
                Some(status) => {
                    self.heartbeat_stopped_logged = false;
                    self.stats.heartbeats += 1;
                    let hb = MavMessage::HEARTBEAT(HEARTBEAT_DATA {
                        custom_mode: 0,
                        mavtype: MavType::MAV_TYPE_ONBOARD_CONTROLLER,
                        autopilot: MavAutopilot::MAV_AUTOPILOT_INVALID,
                        base_mode: MavModeFlag::empty(),
                        system_status: status,
                        mavlink_version: 3,
                    });
                    out.push(self.out(hb));
                }
                None => {
                    if !self.heartbeat_stopped_logged {
                        self.heartbeat_stopped_logged = true;
                        tracing::warn!(
                            "no estimate for over {} s: pipeline presumed dead, HEARTBEAT stopped",
                            self.cfg.pipeline_dead_s
                        );
                    }
                }
            }
        }
        if self.cfg.timesync_period_s > 0.0 && now_s >= self.next_timesync_s {
            // Converge fast (10 Hz, as PX4 does) until the window has a few samples.
            let period = if self.timesync.window_len() < FAST_TIMESYNC_SAMPLES {
                self.cfg.timesync_period_s.min(0.1)
            } else {
                self.cfg.timesync_period_s
            };
            self.next_timesync_s = now_s + period;
            self.first_timesync_request_s.get_or_insert(now_s);
            let ts1 = ns(now_s).max(1);
            self.pending_timesync
                .retain(|p| now_s - p.1 <= PENDING_TIMESYNC_S);
            self.pending_timesync.push_back((ts1, now_s));
            self.stats.timesync_requests += 1;
            let req = MavMessage::TIMESYNC(TIMESYNC_DATA {
                tc1: 0,
                ts1,
                target_system: 0,
                target_component: 0,
            });
            out.push(self.out(req));
        }
        out
    }

    /// Offer one estimate at our time `now_s`; returns the messages to send, or why not.
    pub fn submit(
        &mut self,
        est: &TargetEstimate,
        now_s: f64,
    ) -> Result<Vec<Outgoing>, Suppressed> {
        self.last_estimate_s = Some(now_s);
        self.started_s.get_or_insert(now_s);
        // Healthy = the estimator produces estimates we would send (rate cap aside).
        if est.valid && est.degradation <= self.cfg.max_degradation {
            self.last_valid_s = Some(now_s);
        }
        match self.gate(est, now_s) {
            Ok(out) => {
                self.stats.sent += 1;
                self.last_sent_capture_s = Some(est.capture_t_s);
                if self.latencies.len() == LATENCY_WINDOW {
                    self.latencies.pop_front();
                }
                self.latencies.push_back(now_s - est.capture_t_s);
                Ok(out)
            }
            Err(why) => {
                *self.stats.suppressed.entry(why.key()).or_insert(0) += 1;
                // Rate limiting is the normal case above the cap, not news.
                if why != Suppressed::RateLimited {
                    if let Some(n) = self
                        .logs
                        .should_log(why.key(), now_s, self.cfg.log_interval_s)
                    {
                        tracing::warn!(
                            profile = %self.cfg.profile,
                            swallowed_since_last = n,
                            "landing target not sent: {why}"
                        );
                    }
                }
                Err(why)
            }
        }
    }

    fn gate(&mut self, est: &TargetEstimate, now_s: f64) -> Result<Vec<Outgoing>, Suppressed> {
        if !est.valid {
            return Err(Suppressed::Invalid);
        }
        if est.degradation == Degradation::PlaneOnly || est.degradation > self.cfg.max_degradation {
            return Err(Suppressed::Degraded(est.degradation));
        }
        let t = &est.tag_in_camera;
        let finite = t.translation.vector.iter().all(|c| c.is_finite())
            && t.rotation.coords.iter().all(|c| c.is_finite())
            && est.capture_t_s.is_finite();
        if !finite {
            return Err(Suppressed::BadGeometry("non-finite pose or time"));
        }
        if t.translation.vector.z <= 0.0 {
            return Err(Suppressed::BadGeometry("tag not in front of the camera"));
        }
        let age = now_s - est.capture_t_s;
        if age > self.cfg.max_age_s {
            return Err(Suppressed::Stale { age_s: age });
        }
        if age < -FUTURE_TOLERANCE_S {
            return Err(Suppressed::FromFuture { ahead_s: -age });
        }
        if let Some(last) = self.last_sent_capture_s {
            if est.capture_t_s <= last {
                return Err(Suppressed::OutOfOrder);
            }
            // Half a microsecond of slack: capture times come from a camera at exactly 1/f.
            if self.cfg.max_rate_hz > 0.0
                && est.capture_t_s - last < 1.0 / self.cfg.max_rate_hz - 5e-7
            {
                return Err(Suppressed::RateLimited);
            }
        }
        if self.mount.tag_in_body(t).translation.vector.norm() < 1e-6 {
            return Err(Suppressed::BadGeometry("zero distance"));
        }
        let fresh = Freshness {
            max_extrapolation_s: self.cfg.state_max_extrapolation_s,
            max_gap_s: self.cfg.state_max_gap_s,
        };
        let offset = self.timesync.offset_s();
        if self.cfg.profile != Profile::Ardupilot && offset.is_none() {
            self.await_timesync(now_s)?;
        }
        let (vehicle, attitude) = match self.cfg.profile {
            Profile::Ardupilot => (None, None),
            Profile::Px4 => {
                let v = self
                    .vehicle
                    .pose_at(est.capture_t_s, offset, fresh)
                    .map_err(Suppressed::NoVehicleState)?;
                (Some(v), None)
            }
            Profile::Px4Vte => {
                let q = self
                    .vehicle
                    .attitude_at(est.capture_t_s, offset, fresh)
                    .map_err(Suppressed::NoVehicleState)?;
                (None, Some(q))
            }
        };
        let msg = profile::encode(
            &self.cfg,
            &self.mount,
            vehicle.as_ref(),
            attitude.as_ref(),
            est,
        )
        .ok_or(Suppressed::NoVehicleState(StateError::Missing(
            "vehicle state",
        )))?;
        if !profile::all_finite(&msg) {
            // Belt and braces: whatever got through the inputs, nothing non-finite goes out.
            return Err(Suppressed::BadGeometry("non-finite output"));
        }
        let mut out = vec![self.out(msg)];
        if self.cfg.distance_sensor {
            if let Some(r) = est.range_m.filter(|r| r.is_finite() && *r > 0.0) {
                let ds = profile::distance_sensor(&self.cfg, est.capture_t_s, r);
                out.push(self.out(ds));
            }
        }
        Ok(out)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::config::MountConfig;
    use mavlink::dialects::development::{
        ATTITUDE_DATA, LANDING_TARGET_DATA, LOCAL_POSITION_NED_DATA,
    };
    use nalgebra::Isometry3;
    use std::f64::consts::FRAC_PI_2;

    const AP: MavHeader = MavHeader {
        system_id: 7,
        component_id: 1,
        sequence: 0,
    };

    fn core(profile: Profile) -> BridgeCore {
        BridgeCore::new(BridgeConfig {
            profile,
            ..Default::default()
        })
        .unwrap()
    }

    fn est(t: f64) -> TargetEstimate {
        TargetEstimate::new(t, Isometry3::translation(0.1, 0.2, 3.0))
    }

    fn autopilot_heartbeat() -> MavMessage {
        MavMessage::HEARTBEAT(HEARTBEAT_DATA {
            mavtype: MavType::MAV_TYPE_QUADROTOR,
            autopilot: MavAutopilot::MAV_AUTOPILOT_PX4,
            ..Default::default()
        })
    }

    fn lt(o: &Outgoing) -> &LANDING_TARGET_DATA {
        match &o.message {
            MavMessage::LANDING_TARGET(d) => d,
            other => panic!("{other:?}"),
        }
    }

    #[test]
    fn learns_sysid_from_the_autopilot_heartbeat_and_ignores_gcs() {
        let mut c = core(Profile::Ardupilot);
        assert_eq!(c.sysid(), 1);
        let gcs = MavMessage::HEARTBEAT(HEARTBEAT_DATA {
            mavtype: MavType::MAV_TYPE_GCS,
            autopilot: MavAutopilot::MAV_AUTOPILOT_INVALID,
            ..Default::default()
        });
        c.handle_message(
            &MavHeader {
                system_id: 255,
                component_id: 190,
                sequence: 0,
            },
            &gcs,
            0.0,
        );
        assert_eq!(c.sysid(), 1);
        c.handle_message(&AP, &autopilot_heartbeat(), 0.0);
        assert_eq!(c.sysid(), 7);
        let hb = c.poll(0.1);
        assert_eq!(hb[0].header.system_id, 7);
        assert_eq!(hb[0].header.component_id, 191);
        // A configured sysid wins and heartbeats from other vehicles are ignored.
        let mut c = BridgeCore::new(BridgeConfig {
            sysid: Some(3),
            ..Default::default()
        })
        .unwrap();
        c.handle_message(&AP, &autopilot_heartbeat(), 0.0);
        assert_eq!((c.sysid(), c.stats().autopilot), (3, None));
    }

    #[test]
    fn heartbeat_is_1hz_and_active_only_while_healthy_then_stops_when_dead() {
        let mut c = core(Profile::Ardupilot);
        let status = |o: &[Outgoing]| {
            o.iter().find_map(|o| match &o.message {
                MavMessage::HEARTBEAT(h) => {
                    assert_eq!(h.mavtype, MavType::MAV_TYPE_ONBOARD_CONTROLLER);
                    assert_eq!(h.autopilot, MavAutopilot::MAV_AUTOPILOT_INVALID);
                    Some(h.system_status)
                }
                _ => None,
            })
        };
        assert_eq!(status(&c.poll(0.0)), Some(MavState::MAV_STATE_BOOT));
        assert_eq!(status(&c.poll(0.5)), None, "not due yet");
        assert_eq!(status(&c.poll(1.0)), Some(MavState::MAV_STATE_BOOT));
        c.submit(&est(1.19), 1.2).unwrap();
        assert_eq!(status(&c.poll(2.0)), Some(MavState::MAV_STATE_ACTIVE));
        // Estimates keep coming but are invalid: alive, not healthy.
        let mut bad = est(2.49);
        bad.valid = false;
        assert!(c.submit(&bad, 2.5).is_err());
        assert_eq!(status(&c.poll(3.0)), Some(MavState::MAV_STATE_STANDBY));
        // Nothing at all for more than pipeline_dead_s (3 s): heartbeats stop.
        assert_eq!(status(&c.poll(5.4)), Some(MavState::MAV_STATE_STANDBY));
        assert_eq!(status(&c.poll(6.5)), None);
        assert_eq!(status(&c.poll(7.0)), None, "not due");
        // The pipeline comes back.
        c.submit(&est(7.49), 7.5).unwrap();
        assert_eq!(status(&c.poll(8.0)), Some(MavState::MAV_STATE_ACTIVE));
        assert_eq!(c.stats().heartbeats, 6);
    }

    #[test]
    fn no_estimate_ever_stops_heartbeats_after_the_startup_grace() {
        let mut c = core(Profile::Ardupilot);
        let n = (0..30)
            .filter(|k| {
                c.poll(*k as f64)
                    .iter()
                    .any(|o| matches!(o.message, MavMessage::HEARTBEAT(_)))
            })
            .count();
        assert_eq!(n, 11, "t = 0..=10 s");
    }

    #[test]
    fn answers_timesync_requests_with_the_time_usec_clock() {
        let mut c = core(Profile::Ardupilot);
        c.handle_message(&AP, &autopilot_heartbeat(), 0.0);
        let req = MavMessage::TIMESYNC(TIMESYNC_DATA {
            tc1: 0,
            ts1: 123_456_789_000,
            ..Default::default()
        });
        let out = c.handle_message(&AP, &req, 4.25);
        assert_eq!(out.len(), 1);
        match &out[0].message {
            MavMessage::TIMESYNC(r) => {
                assert_eq!(r.ts1, 123_456_789_000);
                assert_eq!(r.tc1, 4_250_000_000);
                assert_eq!((r.target_system, r.target_component), (7, 1));
            }
            other => panic!("{other:?}"),
        }
        // The same clock stamps time_usec.
        let sent = c.submit(&est(4.2), 4.25).unwrap();
        assert_eq!(lt(&sent[0]).time_usec, 4_200_000);
        // Requests addressed to someone else are not ours to answer.
        let other = MavMessage::TIMESYNC(TIMESYNC_DATA {
            tc1: 0,
            ts1: 5,
            target_system: 9,
            target_component: 1,
        });
        assert!(c.handle_message(&AP, &other, 4.3).is_empty());
    }

    #[test]
    fn own_timesync_requests_estimate_offset_and_rtt() {
        let mut c = core(Profile::Ardupilot);
        c.handle_message(&AP, &autopilot_heartbeat(), 0.0);
        // Autopilot clock = ours + 500 s; 2 ms each way.
        for k in 0..8 {
            let t = k as f64;
            let out = c.poll(t);
            let ts1 = out
                .iter()
                .find_map(|o| match &o.message {
                    MavMessage::TIMESYNC(r) if r.tc1 == 0 => Some(r.ts1),
                    _ => None,
                })
                .expect("a request every second");
            let reply = MavMessage::TIMESYNC(TIMESYNC_DATA {
                tc1: ((t + 0.002 + 500.0) * 1e9) as i64,
                ts1,
                ..Default::default()
            });
            assert!(c.handle_message(&AP, &reply, t + 0.004).is_empty());
        }
        let s = c.stats();
        assert!((s.timesync_offset_s.unwrap() - 500.0).abs() < 1e-6);
        assert!((s.timesync_rtt_s.unwrap() - 0.004).abs() < 1e-6);
        assert_eq!((s.timesync_requests, s.timesync_accepted), (8, 8));
        // A reply to a request we never sent is ignored.
        let stray = MavMessage::TIMESYNC(TIMESYNC_DATA {
            tc1: 1,
            ts1: 42,
            ..Default::default()
        });
        c.handle_message(&AP, &stray, 9.0);
        assert_eq!(c.stats().timesync_accepted, 8);
    }

    #[test]
    fn timesync_requests_go_at_10hz_until_converged_then_at_the_configured_period() {
        let mut c = core(Profile::Ardupilot);
        c.handle_message(&AP, &autopilot_heartbeat(), 0.0);
        let mut times = Vec::new();
        for k in 0..400 {
            let t = k as f64 * 0.01;
            for o in c.poll(t) {
                if let MavMessage::TIMESYNC(r) = &o.message {
                    times.push(t);
                    let reply = MavMessage::TIMESYNC(TIMESYNC_DATA {
                        tc1: ((t + 0.001 + 50.0) * 1e9) as i64,
                        ts1: r.ts1,
                        ..Default::default()
                    });
                    c.handle_message(&AP, &reply, t + 0.002);
                }
            }
        }
        // 0.1 s apart until eight replies are in (the 9th request left before the 8th
        // reply came back), then one per second. Polling is every 10 ms.
        let gaps: Vec<f64> = times.windows(2).map(|w| w[1] - w[0]).collect();
        assert!(
            gaps[..8].iter().all(|g| (g - 0.1).abs() < 0.011),
            "{times:?}"
        );
        assert!(
            gaps[8..].iter().all(|g| (g - 1.0).abs() < 0.011),
            "{times:?}"
        );
        assert_eq!(gaps.len(), 11);
    }

    #[test]
    fn stale_invalid_degraded_and_future_estimates_produce_nothing() {
        let mut c = core(Profile::Ardupilot);
        let mut e = est(1.0);
        e.valid = false;
        assert_eq!(c.submit(&e, 1.01), Err(Suppressed::Invalid));
        let mut e = est(1.0);
        e.degradation = Degradation::PlaneOnly;
        assert_eq!(
            c.submit(&e, 1.01),
            Err(Suppressed::Degraded(Degradation::PlaneOnly))
        );
        assert!(matches!(
            c.submit(&est(1.0), 1.3),
            Err(Suppressed::Stale { .. })
        ));
        assert!(matches!(
            c.submit(&est(1.1), 1.0),
            Err(Suppressed::FromFuture { .. })
        ));
        let mut e = est(1.0);
        e.tag_in_camera.translation.vector.z = -1.0;
        assert!(matches!(
            c.submit(&e, 1.01),
            Err(Suppressed::BadGeometry(_))
        ));
        e.tag_in_camera.translation.vector.x = f64::NAN;
        assert!(matches!(
            c.submit(&e, 1.01),
            Err(Suppressed::BadGeometry(_))
        ));
        let s = c.stats();
        assert_eq!(s.sent, 0);
        assert_eq!(s.suppressed.values().sum::<u64>(), 6);
        assert_eq!(s.suppressed["bad_geometry"], 2);

        // A stricter limit refuses camera-only; the default allows it.
        let mut strict = BridgeCore::new(BridgeConfig {
            max_degradation: Degradation::ReducedRange,
            ..Default::default()
        })
        .unwrap();
        let mut e = est(1.0);
        e.degradation = Degradation::CameraOnly;
        assert!(strict.submit(&e, 1.01).is_err());
        assert!(c.submit(&e, 1.01).is_ok());
    }

    #[test]
    fn rate_cap_and_monotonic_time_usec() {
        let mut c = BridgeCore::new(BridgeConfig {
            max_rate_hz: 20.0,
            ..Default::default()
        })
        .unwrap();
        // A 100 Hz stream through a 20 Hz cap: every fifth frame.
        let sent = (0..50)
            .filter(|k| {
                let t = 1.0 + *k as f64 * 0.01;
                c.submit(&est(t), t + 0.005).is_ok()
            })
            .count();
        assert_eq!(sent, 10);
        assert_eq!(c.submit(&est(1.3), 1.31), Err(Suppressed::OutOfOrder));
    }

    #[test]
    fn px4_needs_fresh_vehicle_state_and_uses_it_at_the_image_time() {
        let mut c = arrival_time_core();
        assert!(matches!(
            c.submit(&est(1.0), 1.01),
            Err(Suppressed::NoVehicleState(StateError::Missing("attitude")))
        ));
        // Heading east, moving north at 2 m/s; samples every 20 ms, arrival = stamp.
        c.handle_message(&AP, &autopilot_heartbeat(), 0.0);
        feed_vehicle(&mut c, 0.0, 1.2, 0.0, 0.0);
        // Image at 1.01 s (between samples): vehicle at x = 12.02.
        let out = c.submit(&est(1.01), 1.05).unwrap();
        let d = lt(&out[0]);
        assert_eq!(
            d.frame,
            mavlink::dialects::development::MavFrame::MAV_FRAME_LOCAL_NED
        );
        assert!((d.x - (12.02 - 0.1)).abs() < 1e-4, "{}", d.x);
        assert!((d.y - 4.8).abs() < 1e-4 && d.z.abs() < 1e-4);
        // Vehicle state stops at 1.2 s; an image at 1.4 s has none fresh.
        assert!(matches!(
            c.submit(&est(1.4), 1.41),
            Err(Suppressed::NoVehicleState(StateError::TooOld { .. }))
        ));
        // State from another component (a camera, a GCS) is not the vehicle's.
        let mut c2 = core(Profile::Px4);
        let cam = MavHeader {
            system_id: 1,
            component_id: 100,
            sequence: 0,
        };
        c2.handle_message(&cam, &MavMessage::ATTITUDE(ATTITUDE_DATA::default()), 0.0);
        assert_eq!(c2.stats().attitude_samples, 0);
    }

    /// A PX4 bridge without TIMESYNC requests of its own: vehicle state is placed by arrival
    /// time from the start.
    fn arrival_time_core() -> BridgeCore {
        BridgeCore::new(BridgeConfig {
            profile: Profile::Px4,
            timesync_period_s: 0.0,
            ..Default::default()
        })
        .unwrap()
    }

    /// Feed a moving vehicle's ATTITUDE + LOCAL_POSITION_NED stamped `t + clock_s` at 50 Hz
    /// for `t` in [t0, t1], arriving `delay_s` late: north at 2 m/s, heading east.
    fn feed_vehicle(c: &mut BridgeCore, t0: f64, t1: f64, clock_s: f64, delay_s: f64) {
        for k in 0..=((t1 - t0) / 0.02).round() as usize {
            let t = t0 + k as f64 * 0.02;
            let ms = ((t + clock_s) * 1e3).round() as u32;
            let att = MavMessage::ATTITUDE(ATTITUDE_DATA {
                time_boot_ms: ms,
                yaw: FRAC_PI_2 as f32,
                ..Default::default()
            });
            let pos = MavMessage::LOCAL_POSITION_NED(LOCAL_POSITION_NED_DATA {
                time_boot_ms: ms,
                x: (10.0 + 2.0 * t) as f32,
                y: 5.0,
                z: -3.0,
                ..Default::default()
            });
            c.handle_message(&AP, &att, t + delay_s);
            c.handle_message(&AP, &pos, t + delay_s);
        }
    }

    #[test]
    fn vehicle_frame_targets_wait_for_timesync_then_fall_back_to_arrival_time() {
        // The autopilot's clock is 100 s ahead of ours; its state arrives 15 ms late, which
        // placed by arrival would put the target 30 mm behind the moving vehicle.
        let mut c = core(Profile::Px4);
        c.handle_message(&AP, &autopilot_heartbeat(), 0.0);
        let req = |o: &[Outgoing]| {
            o.iter().find_map(|o| match &o.message {
                MavMessage::TIMESYNC(r) if r.tc1 == 0 => Some(r.ts1),
                _ => None,
            })
        };
        let ts1 = req(&c.poll(0.0)).expect("our first TIMESYNC request");
        feed_vehicle(&mut c, 0.0, 0.5, 100.0, 0.015);
        assert!(matches!(
            c.submit(&est(0.5), 0.52),
            Err(Suppressed::NoVehicleState(StateError::Missing(
                "TIMESYNC reply"
            )))
        ));
        // The reply (4 ms round trip, symmetric): the offset is known and the target exact.
        let reply = MavMessage::TIMESYNC(TIMESYNC_DATA {
            tc1: ns(100.002),
            ts1,
            ..Default::default()
        });
        c.handle_message(&AP, &reply, 0.004);
        let out = c.submit(&est(0.49), 0.53).unwrap();
        let d = lt(&out[0]);
        assert!((d.x - (10.98 - 0.1)).abs() < 1e-4, "{}", d.x);
        // An autopilot that never answers: refused for 2 s after our first request, then
        // placed by arrival (15 ms late here, so 30 mm behind: the fallback's known cost).
        let mut c = core(Profile::Px4);
        c.handle_message(&AP, &autopilot_heartbeat(), 0.0);
        let mut sent = Vec::new();
        for k in 0..=150 {
            let t = k as f64 * 0.02;
            c.poll(t);
            feed_vehicle(&mut c, t, t, 100.0, 0.015);
            if let Ok(out) = c.submit(&est(t - 0.001), t + 0.02) {
                sent.push((t + 0.02, lt(&out[0]).x));
            }
        }
        let first = sent.first().expect("targets after the grace").0;
        assert!((2.0..2.03).contains(&first), "first sent at {first}");
        let (now, x) = sent[sent.len() / 2];
        let truth = 10.0 + 2.0 * (now - 0.021) - 0.1;
        assert!(
            (x as f64 - (truth - 0.03)).abs() < 1e-3,
            "x {x} truth {truth}"
        );
    }

    #[test]
    fn a_lone_vehicle_sample_is_not_sent_as_the_state_at_a_later_image() {
        let mut c = arrival_time_core();
        c.handle_message(&AP, &autopilot_heartbeat(), 0.0);
        feed_vehicle(&mut c, 1.0, 1.0, 0.0, 0.0);
        assert!(matches!(
            c.submit(&est(1.01), 1.02),
            Err(Suppressed::NoVehicleState(StateError::Lone { .. }))
        ));
        feed_vehicle(&mut c, 1.02, 1.02, 0.0, 0.0);
        let out = c.submit(&est(1.03), 1.04).unwrap();
        assert!((lt(&out[0]).x - (12.06 - 0.1)).abs() < 1e-4);
    }

    fn request(ts1: i64) -> MavMessage {
        MavMessage::TIMESYNC(TIMESYNC_DATA {
            tc1: 0,
            ts1,
            ..Default::default()
        })
    }

    #[test]
    fn only_the_autopilot_moves_our_clock_or_the_vehicle_state() {
        let mut c = core(Profile::Px4);
        c.handle_message(&AP, &autopilot_heartbeat(), 0.0);
        assert_eq!(c.trusted_autopilot(), (7, 1));
        let gcs = MavHeader {
            system_id: 255,
            component_id: 190,
            sequence: 0,
        };
        let same_sys_other_comp = MavHeader {
            system_id: 7,
            component_id: 100,
            sequence: 0,
        };
        let att = MavMessage::ATTITUDE(ATTITUDE_DATA {
            time_boot_ms: 100,
            yaw: 1.0,
            ..Default::default()
        });
        let pos = MavMessage::LOCAL_POSITION_NED(LOCAL_POSITION_NED_DATA {
            time_boot_ms: 100,
            ..Default::default()
        });
        for h in [&gcs, &same_sys_other_comp] {
            assert!(c.handle_message(h, &request(5), 0.1).is_empty());
            c.handle_message(h, &att, 0.1);
            c.handle_message(h, &pos, 0.1);
        }
        // A forged reply to one of our own pending requests, from a stranger.
        let ts1 = c
            .poll(0.2)
            .iter()
            .find_map(|o| match &o.message {
                MavMessage::TIMESYNC(r) if r.tc1 == 0 => Some(r.ts1),
                _ => None,
            })
            .unwrap();
        let forged = MavMessage::TIMESYNC(TIMESYNC_DATA {
            tc1: 999_000_000_000,
            ts1,
            ..Default::default()
        });
        c.handle_message(&gcs, &forged, 0.201);
        let s = c.stats();
        assert_eq!(s.untrusted_dropped, 7);
        assert_eq!((s.attitude_samples, s.position_samples), (0, 0));
        assert_eq!((s.timesync_answered, s.timesync_accepted), (0, 0));
        assert_eq!(s.timesync_offset_s, None);
        // The real autopilot's reply to the same request is taken.
        let real = MavMessage::TIMESYNC(TIMESYNC_DATA {
            tc1: 1_000_000_000,
            ts1,
            ..Default::default()
        });
        c.handle_message(&AP, &real, 0.202);
        assert_eq!(c.stats().timesync_accepted, 1);
        assert_eq!(c.handle_message(&AP, &request(6), 0.3).len(), 1);
        c.handle_message(&AP, &att, 0.3);
        assert_eq!(c.stats().attitude_samples, 1);
    }

    #[test]
    fn a_configured_autopilot_cannot_be_displaced_by_another_vehicle_heartbeat() {
        let mut c = BridgeCore::new(BridgeConfig {
            autopilot_sysid: Some(7),
            autopilot_compid: Some(1),
            ..Default::default()
        })
        .unwrap();
        // Trusted before any HEARTBEAT arrives.
        assert_eq!(c.handle_message(&AP, &request(1), 0.0).len(), 1);
        let impostor = MavHeader {
            system_id: 7,
            component_id: 2,
            sequence: 0,
        };
        c.handle_message(&impostor, &autopilot_heartbeat(), 0.1);
        assert_eq!(c.stats().autopilot, None);
        assert!(c.handle_message(&impostor, &request(2), 0.2).is_empty());
        c.handle_message(&AP, &autopilot_heartbeat(), 0.3);
        assert_eq!(c.stats().autopilot, Some((7, 1)));
        assert_eq!(c.sysid(), 7, "we speak as the vehicle's system");
        // Unconfigured: the first vehicle HEARTBEAT wins and later ones change nothing.
        let mut c = core(Profile::Ardupilot);
        c.handle_message(&AP, &autopilot_heartbeat(), 0.0);
        c.handle_message(&impostor, &autopilot_heartbeat(), 0.1);
        assert_eq!(c.stats().autopilot, Some((7, 1)));
        assert!(BridgeCore::new(BridgeConfig {
            autopilot_compid: Some(0),
            ..Default::default()
        })
        .is_err());
    }

    #[test]
    fn a_timesync_request_flood_is_answered_within_the_budget_only() {
        let mut c = core(Profile::Ardupilot);
        c.handle_message(&AP, &autopilot_heartbeat(), 0.0);
        // 1000 requests per second for 2 s from the autopilot itself.
        let mut answered = 0;
        for k in 0..2000 {
            answered += c
                .handle_message(&AP, &request(k + 1), k as f64 * 1e-3)
                .len();
        }
        let s = c.stats();
        // A burst of one second's budget, then 20 per second.
        assert!((58..=61).contains(&answered), "{answered}");
        assert_eq!(s.timesync_answered as usize, answered);
        assert_eq!(s.timesync_flood_dropped as usize, 2000 - answered);
        // A normal 5 Hz requester afterwards is answered every time.
        for k in 0..10 {
            let t = 3.0 + k as f64 * 0.2;
            assert_eq!(c.handle_message(&AP, &request(5000 + k), t).len(), 1);
        }
    }

    #[test]
    fn distance_sensor_only_when_enabled() {
        let mut e = est(1.0);
        e.range_m = Some(2.3456);
        let mut c = core(Profile::Ardupilot);
        assert_eq!(c.submit(&e, 1.01).unwrap().len(), 1);
        let mut c = BridgeCore::new(BridgeConfig {
            distance_sensor: true,
            mount: MountConfig::default(),
            ..Default::default()
        })
        .unwrap();
        let out = c.submit(&e, 1.01).unwrap();
        match &out[1].message {
            MavMessage::DISTANCE_SENSOR(d) => {
                assert_eq!(d.current_distance, 235);
                assert_eq!(
                    d.orientation,
                    mavlink::dialects::development::MavSensorOrientation::MAV_SENSOR_ROTATION_PITCH_270
                );
            }
            other => panic!("{other:?}"),
        }
        assert_eq!(
            out[1].header.sequence,
            out[0].header.sequence.wrapping_add(1)
        );
    }
}
