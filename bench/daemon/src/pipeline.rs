//! The daemon's pipeline (tokio): one task per device (camera, each ToF sensor, the Stewart
//! controller and its profile runner), ranges aligned to frame times with the estimator crate's
//! `RangeAligner` exactly as `crhf replay` does, the estimator on its own thread behind a
//! latest-value channel, the bridge thread (never sends invalid or stale poses), the recorder and a
//! status line. No paper equations.

pub use super::health::{
    flat_frame, HealthEvent, HealthKind, HealthLog, CLOCK_HOLD_S, LINK_LOST_S,
};
use super::health::{
    ClockCheck, ClockStepGuard, CornerGate, JumpVerdict, LinkWatch, CAMERA_STALL_S,
};
use super::latest::Latest;
use super::recorder::{FrameRecording, Record, RecordSummary, Recorder};
use super::sim_world::tag_in_camera;
use crate::target_stream::{MavlinkConfig, TargetStream};
use crhf_bridge::runner::SubmitOutcome;
use crhf_bridge::{Degradation, TargetEstimate};
use crhf_clock::SharedClock;
use crhf_devices::{
    CapturedFrame, FrameSource, RangeSource, RangeStatus, StewartDriver, StopTiming,
};
use crhf_estimator::align::RangeAligner;
use crhf_estimator::apriltag::{Detector, TagDetection};
use crhf_estimator::frame::{
    Calibration, EstimateMode, EstimatorOptions, FrameEstimate, FrameEstimator, TagSpec,
};
use crhf_estimator::Pose;
use crhf_platform::motion::Profile;
use crhf_runs::calib::CalibFile;
use crhf_runs::rundir::{pose_fields, FrameRow, RangeRow, RunToml};
use std::path::PathBuf;
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::{mpsc, Arc, Mutex};
use std::time::{Duration, Instant};
use tokio::sync::watch;

/// The devices the pipeline runs.
pub struct Devices {
    /// The camera (V4L2, synthetic or replay).
    pub frames: Box<dyn FrameSource>,
    /// ToF sensors with their rig number (1..=4).
    pub tof: Vec<(u8, Box<dyn RangeSource>)>,
    /// The Stewart controller, if the bench has one.
    pub stewart: Option<StewartDriver>,
}

/// Where status lines go (default: the log).
pub type StatusSink = Box<dyn Fn(&str) + Send + Sync>;

/// Everything else the pipeline needs.
pub struct PipelineConfig {
    /// The run clock every sample is stamped with.
    pub clock: SharedClock,
    /// Calibration.
    pub calib: Calibration,
    /// The calib.toml it came from (copied into the recording so `crhf replay RUN` finds it).
    pub calib_file: Option<CalibFile>,
    /// The tag.
    pub tag: TagSpec,
    /// Estimator options (written to RUN/estimator.toml).
    pub opts: EstimatorOptions,
    /// MAVLink output: the bridge table with `address` set.
    pub mavlink: Option<MavlinkConfig>,
    /// Profile to fly (needs a Stewart controller).
    pub profile: Option<Profile>,
    /// Profile command rate (Hz).
    pub command_rate_hz: f64,
    /// Platform home frame → camera frame, to put FK truth in the camera frame.
    pub camera_from_home: Option<Pose>,
    /// Recording: run directory and which images to save.
    pub record: Option<(PathBuf, FrameRecording)>,
    /// run.toml of the recording.
    pub meta: RunToml,
    /// Stop after this long (s).
    pub duration_s: Option<f64>,
    /// Stop when the profile has been flown.
    pub end_with_profile: bool,
    /// Seconds between status lines (0 = none).
    pub status_interval_s: f64,
    /// Called with each status line (default: the log).
    pub on_status: Option<StatusSink>,
}

/// What a run did.
#[derive(Debug, Clone, Default)]
pub struct DaemonReport {
    /// Why it stopped.
    pub stop_reason: String,
    /// Run time (s).
    pub elapsed_s: f64,
    /// Frames captured.
    pub frames_captured: u64,
    /// Frames the estimator never saw (a newer frame replaced them).
    pub frames_dropped: u64,
    /// Frames estimated.
    pub frames_estimated: u64,
    /// Frames with the tag detected.
    pub detected: u64,
    /// Frames with a valid CRHF pose.
    pub crhf_valid: u64,
    /// Frames with a valid ATDA pose.
    pub atda_valid: u64,
    /// LANDING_TARGETs written.
    pub targets_sent: u64,
    /// Estimates the bridge did not send (invalid, rate cap, no vehicle state …).
    pub targets_suppressed: u64,
    /// Valid estimates refused here for being older than `max_age_s`.
    pub stale_refused: u64,
    /// Estimates finished after the stop began (never sent).
    pub not_sent_stopping: u64,
    /// Oldest capture age of anything sent (s).
    pub max_sent_age_s: f64,
    /// Capture → on the wire (s): p50, p99, max.
    pub latency_s: Option<(f64, f64, f64)>,
    /// Mean estimator time per frame (s), detection included.
    pub mean_estimate_s: f64,
    /// The MAVLink stream's own summary line.
    pub stream: Option<String>,
    /// Sensors (1..=4) lost during the run.
    pub tof_lost: Vec<u8>,
    /// Whether the profile ran to its end.
    pub profile_completed: Option<bool>,
    /// Platform fault or error that stopped the profile.
    pub platform_fault: Option<String>,
    /// Whether the platform was homed at the end.
    pub homed: Option<bool>,
    /// What was recorded.
    pub record: Option<RecordSummary>,
    /// Health changes the daemon noticed, in time order.
    pub health: Vec<HealthEvent>,
    /// Every `$STOP` the Stewart driver sent on a fault, with detection and write times.
    pub platform_stops: Vec<StopTiming>,
}

/// The tracked tag in one image: best decision margin among detections with its id (as replay).
pub fn detect_tag(
    det: &mut Detector,
    img: &crhf_estimator::Image,
    id: u32,
) -> Option<TagDetection> {
    det.detect(img)
        .into_iter()
        .filter(|d| d.id == id)
        .max_by(|a, b| a.decision_margin.total_cmp(&b.decision_margin))
}

/// Round to the six decimals the run directory stores, so live and replay see the same numbers.
pub fn q6(v: f64) -> f64 {
    format!("{v:.6}").parse().unwrap_or(v)
}

/// Slack after the alignment window before a frame is estimated without a sensor's next reading.
const ALIGN_SLACK_S: f64 = 0.03;

/// The aligner plus what is needed to know when a frame's ranges are all in.
struct AlignState {
    aligner: RangeAligner,
    /// Raw readings (sensor index, t, d) not yet given to the fused method's range filter.
    raw: Vec<(usize, f64, Option<f64>)>,
    /// How far past a frame's time the range filter looks (s).
    lead_s: f64,
    last_valid: Vec<f64>,
    last_any: Vec<f64>,
    dead: Vec<bool>,
}

impl AlignState {
    /// Every reading that `RangeAligner::at(t)` or the range filter (up to t + lead) can use has
    /// arrived, or cannot arrive any more.
    fn ready(&self, t: f64, now: f64) -> bool {
        let w = self.aligner.window_s;
        let lead = self.lead_s;
        if now > t + w.max(lead) + ALIGN_SLACK_S {
            return true;
        }
        (0..self.dead.len()).all(|s| {
            self.dead[s]
                || ((self.last_valid[s] > t || self.last_any[s] > t + w)
                    && self.last_any[s] > t + lead)
        })
    }

    /// The raw readings up to `horizon`, in time order (arrival order at equal times), as
    /// `crhf replay` feeds them from ranges.csv.
    fn take_raw(&mut self, horizon: f64) -> Vec<(usize, f64, Option<f64>)> {
        let mut out: Vec<(usize, f64, Option<f64>)> = Vec::new();
        self.raw.retain(|r| {
            if r.1 <= horizon {
                out.push(*r);
                false
            } else {
                true
            }
        });
        out.sort_by(|a, b| a.1.total_cmp(&b.1));
        out
    }
}

#[derive(Default)]
struct Stats {
    captured: AtomicU64,
    capture_errors: AtomicU64,
    estimated: AtomicU64,
    detected: AtomicU64,
    crhf_valid: AtomicU64,
    atda_valid: AtomicU64,
    sent: AtomicU64,
    suppressed: AtomicU64,
    stale: AtomicU64,
    at_stop: AtomicU64,
    est_ns: AtomicU64,
    tof_readings: [AtomicU64; 4],
    tof_valid: [AtomicU64; 4],
    tof_lost: [AtomicBool; 4],
    feedback: AtomicU64,
    latencies: Mutex<LatencyHistogram>,
    max_sent_age: Mutex<f64>,
    platform: Mutex<String>,
    health: HealthLog,
    clock_guard: Mutex<Option<ClockStepGuard>>,
}

impl Stats {
    /// Check the run clock (`now_s`) for a step, logging the step and the end of its hold; true
    /// while targets are held.
    fn clock_holding(&self, now_s: f64) -> bool {
        let mut g = lock(&self.clock_guard);
        let g = g.get_or_insert_with(|| ClockStepGuard::new(now_s));
        match g.check(now_s) {
            ClockCheck::Steady => {}
            ClockCheck::Stepped(d) => self.health.push_at(
                now_s,
                "clock",
                HealthKind::Invalid,
                format!("run clock stepped by {d:+.3} s: no target for {CLOCK_HOLD_S} s"),
            ),
            ClockCheck::Released => self.health.push_at(
                now_s,
                "clock",
                HealthKind::Recovered,
                "targets again after the clock step".into(),
            ),
        }
        g.holding()
    }
}

fn lock<T>(m: &Mutex<T>) -> std::sync::MutexGuard<'_, T> {
    m.lock().unwrap_or_else(|p| p.into_inner())
}

/// Capture → wire latencies in 50 µs bins up to 2 s (fixed memory however long the run).
pub struct LatencyHistogram {
    bins: Vec<u64>,
    n: u64,
    max_s: f64,
}

const LAT_BIN_S: f64 = 50e-6;

impl Default for LatencyHistogram {
    fn default() -> Self {
        LatencyHistogram {
            bins: vec![0; 40_001],
            n: 0,
            max_s: 0.0,
        }
    }
}

impl LatencyHistogram {
    /// Count one latency (s).
    pub fn add(&mut self, s: f64) {
        let s = s.max(0.0);
        let i = ((s / LAT_BIN_S) as usize).min(self.bins.len() - 1);
        self.bins[i] += 1;
        self.n += 1;
        self.max_s = self.max_s.max(s);
    }

    /// (p50, p99, max) in seconds (bin upper edges, max exact); `None` when empty.
    pub fn percentiles(&self) -> Option<(f64, f64, f64)> {
        if self.n == 0 {
            return None;
        }
        let at = |q: f64| {
            let want = ((self.n as f64) * q).ceil().max(1.0) as u64;
            let mut acc = 0;
            for (i, c) in self.bins.iter().enumerate() {
                acc += c;
                if acc >= want {
                    return ((i + 1) as f64 * LAT_BIN_S).min(self.max_s);
                }
            }
            self.max_s
        };
        Some((at(0.5), at(0.99), self.max_s))
    }
}

/// The target to send for a frame: fused when valid and not plane-only (issue 7), else CRHF,
/// else ATDA (SPEC §1 degradation), else none.
pub fn target_of(e: &FrameEstimate) -> Option<(Pose, Degradation)> {
    target_with_std(e).map(|(p, d, _)| (p, d))
}

/// 1σ of a fused target: position along the camera axes (m) and yaw about the optical axis (rad),
/// from the fused covariance of `[δθ, δt]` (camera frame).
pub type TargetStd = Option<([f64; 3], f64)>;

/// [`target_of`] with the uncertainty the `px4-vte` profile sends (fused targets only).
pub fn target_with_std(e: &FrameEstimate) -> Option<(Pose, Degradation, TargetStd)> {
    if e.fused.valid() && e.fused.mode != EstimateMode::PlaneOnly {
        if let Some(p) = e.fused.pose {
            let d = match e.fused.mode {
                EstimateMode::Degraded => Degradation::ReducedRange,
                EstimateMode::ImageOnly => Degradation::CameraOnly,
                EstimateMode::Predicted => Degradation::Coasting,
                _ => Degradation::Nominal,
            };
            let std = e.fused_covariance.and_then(|c| {
                let s = [c[(3, 3)].sqrt(), c[(4, 4)].sqrt(), c[(5, 5)].sqrt()];
                let yaw = c[(2, 2)].sqrt();
                (s.iter().all(|v| v.is_finite()) && yaw.is_finite()).then_some((s, yaw))
            });
            return Some((p, d, std));
        }
    }
    crhf_or_atda(e).map(|(p, d)| (p, d, None))
}

fn crhf_or_atda(e: &FrameEstimate) -> Option<(Pose, Degradation)> {
    if let Some(p) = e.crhf.pose {
        let d = match e.crhf.mode {
            EstimateMode::Degraded => Degradation::ReducedRange,
            EstimateMode::Predicted => Degradation::Coasting,
            _ => Degradation::Nominal,
        };
        return Some((p, d));
    }
    e.atda.pose.map(|p| (p, Degradation::CameraOnly))
}

enum RangeMsg {
    Reading(crhf_devices::RangeReading),
    Lost(u8),
    Back(u8),
}

/// First and longest pause between attempts to reopen a lost ToF port.
const REOPEN_BACKOFF: (Duration, Duration) =
    (Duration::from_millis(50), Duration::from_millis(250));

/// One ToF sensor: readings to the aligner, health events (silent, resynchronising, lost,
/// back), and a lost port reopened at its configured path with exponential backoff.
async fn tof_task(
    sensor: u8,
    mut src: Box<dyn RangeSource>,
    rtx: tokio::sync::mpsc::UnboundedSender<RangeMsg>,
    mut stop: watch::Receiver<bool>,
    stats: Arc<Stats>,
    clock: SharedClock,
) {
    let name = format!("tof{sensor}");
    let health = &stats.health;
    let mut degraded = false;
    let mut resync = src.resync_count().unwrap_or(0);
    loop {
        let r = tokio::select! {
            biased;
            _ = stop.changed() => return,
            r = src.next_reading() => r,
        };
        match r {
            Ok(r) => {
                let n = src.resync_count().unwrap_or(0);
                if n > resync {
                    health.push(
                        &clock,
                        &name,
                        HealthKind::Degraded,
                        format!("{} bytes/frames dropped resynchronising", n - resync),
                    );
                    degraded = true;
                    resync = n;
                }
                match r.status {
                    RangeStatus::Valid if degraded => {
                        health.push(
                            &clock,
                            &name,
                            HealthKind::Recovered,
                            "valid readings again".into(),
                        );
                        degraded = false;
                    }
                    RangeStatus::NoData if !degraded => {
                        health.push(
                            &clock,
                            &name,
                            HealthKind::Degraded,
                            "no valid reading within the no-data timeout".into(),
                        );
                        degraded = true;
                    }
                    _ => {}
                }
                if rtx.send(RangeMsg::Reading(r)).is_err() {
                    return;
                }
            }
            Err(e) => {
                health.push(
                    &clock,
                    &name,
                    HealthKind::Lost,
                    format!("{e}; degrading to the remaining sensors"),
                );
                let _ = rtx.send(RangeMsg::Lost(sensor));
                let Some(_) = src.reopen() else { return };
                let mut wait = REOPEN_BACKOFF.0;
                let mut tries = 0u32;
                loop {
                    tokio::select! {
                        biased;
                        _ = stop.changed() => return,
                        _ = tokio::time::sleep(wait) => {}
                    }
                    tries += 1;
                    let Some(f) = src.reopen() else { return };
                    match f.await {
                        Ok(s) => {
                            src = s;
                            break;
                        }
                        Err(e) => {
                            if tries == 1 || tries.is_multiple_of(20) {
                                tracing::debug!("ToF sensor {sensor}: reopen attempt {tries}: {e}");
                            }
                            wait = (wait * 2).min(REOPEN_BACKOFF.1);
                        }
                    }
                }
                resync = src.resync_count().unwrap_or(0);
                // Back once a valid reading comes (the port alone proves nothing).
                degraded = true;
                health.push(
                    &clock,
                    &name,
                    HealthKind::Degraded,
                    format!("port reopened after {tries} attempts"),
                );
                let _ = rtx.send(RangeMsg::Back(sensor));
            }
        }
    }
}

struct BridgeMsg {
    frame: u64,
    est: FrameEstimate,
}

fn status_line(
    stats: &Stats,
    clock: &SharedClock,
    prev: &mut (f64, u64, u64, [u64; 4], u64),
) -> String {
    let now = clock.now_s();
    let dt = (now - prev.0).max(1e-6);
    let cap = stats.captured.load(Ordering::Relaxed);
    let est = stats.estimated.load(Ordering::Relaxed);
    let fb = stats.feedback.load(Ordering::Relaxed);
    let mut tof = Vec::new();
    let mut rd = [0u64; 4];
    for s in 0..4 {
        rd[s] = stats.tof_readings[s].load(Ordering::Relaxed);
        let rate = (rd[s] - prev.3[s]) as f64 / dt;
        if stats.tof_lost[s].load(Ordering::Relaxed) {
            tof.push(format!("{}:LOST", s + 1));
        } else if rd[s] > 0 {
            tof.push(format!("{}:{rate:.0}Hz", s + 1));
        }
    }
    let lat = lock(&stats.latencies).percentiles();
    let n = est.max(1) as f64;
    let mut l = format!(
        "t {now:.1} s | camera {:.1} fps, estimator {:.1} fps, dropped {} | crhf {:.0}% atda {:.0}% | tof {}",
        (cap - prev.1) as f64 / dt,
        (est - prev.2) as f64 / dt,
        cap.saturating_sub(est),
        100.0 * stats.crhf_valid.load(Ordering::Relaxed) as f64 / n,
        100.0 * stats.atda_valid.load(Ordering::Relaxed) as f64 / n,
        if tof.is_empty() { "none".to_string() } else { tof.join(" ") },
    );
    let platform = lock(&stats.platform).clone();
    if !platform.is_empty() {
        l.push_str(&format!(
            " | platform {platform} fb {:.0}Hz",
            (fb - prev.4) as f64 / dt
        ));
    }
    l.push_str(&format!(
        " | mavlink sent {} suppressed {} stale {}",
        stats.sent.load(Ordering::Relaxed),
        stats.suppressed.load(Ordering::Relaxed),
        stats.stale.load(Ordering::Relaxed)
    ));
    if let Some((p50, p99, _)) = lat {
        l.push_str(&format!(
            " latency p50 {:.1} ms p99 {:.1} ms",
            p50 * 1e3,
            p99 * 1e3
        ));
    }
    *prev = (now, cap, est, rd, fb);
    l
}

/// Run the pipeline until `stop` turns true (Ctrl-C / SIGTERM), the duration passes, the profile
/// ends (`end_with_profile`) or the frame source ends (a replay). Then: stop sending targets, stop
/// the camera, estimate what is in flight, home the platform, flush and close the recording.
pub async fn run(
    devices: Devices,
    cfg: PipelineConfig,
    mut stop: watch::Receiver<bool>,
) -> anyhow::Result<DaemonReport> {
    let clock = cfg.clock.clone();
    let t_begin = clock.now_s();
    let stats = Arc::new(Stats::default());
    let nsens = cfg.calib.rig.len();
    let window = cfg.opts.range_window_s;

    // Recorder first: a run that cannot be recorded should not start.
    let recorder = match &cfg.record {
        Some((dir, frames)) => {
            let r = Recorder::start(dir, &cfg.meta, *frames)?;
            if let Some(cf) = &cfg.calib_file {
                cf.save(&dir.join("calib.toml"))?;
            }
            std::fs::write(
                dir.join("estimator.toml"),
                toml::to_string_pretty(&cfg.opts)?,
            )?;
            Some(r)
        }
        None => None,
    };
    let rec_tx = recorder.as_ref().and_then(|r| r.sender());
    let mut tof_dead = vec![true; nsens];
    for (s, _) in &devices.tof {
        if let Some(d) = tof_dead.get_mut((*s as usize).wrapping_sub(1)) {
            *d = false;
        }
    }
    let align = Arc::new(Mutex::new(AlignState {
        aligner: RangeAligner::new(nsens, window),
        raw: Vec::new(),
        lead_s: cfg.opts.fused.range.forward_s.max(0.0),
        last_valid: vec![f64::NEG_INFINITY; nsens],
        last_any: vec![f64::NEG_INFINITY; nsens],
        dead: tof_dead,
    }));
    let latest: Arc<Latest<(u64, CapturedFrame)>> = Arc::new(Latest::new());
    let sending = Arc::new(AtomicBool::new(true));
    let (stop_cam_tx, stop_cam) = watch::channel(false);
    let (stop_dev_tx, stop_dev) = watch::channel(false);
    let (end_tx, mut end_rx) = tokio::sync::mpsc::unbounded_channel::<String>();

    // MAVLink before the devices start: a bad address fails the run up front.
    let stream = match &cfg.mavlink {
        Some(m) => {
            let addr = m.address.clone().unwrap_or_default();
            let mut s =
                TargetStream::connect_with_clock(&addr, m.profile.name(), m, clock.clone())?;
            s.set_tag_size(Some(cfg.tag.size_m));
            Some((s, m.max_age_s))
        }
        None => None,
    };

    // ToF sensors → aligner task.
    let (rtx, mut rrx) = tokio::sync::mpsc::unbounded_channel::<RangeMsg>();
    let mut tof_tasks = Vec::new();
    for (sensor, src) in devices.tof {
        let rtx = rtx.clone();
        let stop = stop_dev.clone();
        let (stats, clock) = (stats.clone(), clock.clone());
        tof_tasks.push(tokio::spawn(tof_task(sensor, src, rtx, stop, stats, clock)));
    }
    drop(rtx);
    let aligner_task = {
        let (align, stats, rec) = (align.clone(), stats.clone(), rec_tx.clone());
        tokio::spawn(async move {
            let mut last_prune = f64::NEG_INFINITY;
            while let Some(m) = rrx.recv().await {
                match m {
                    RangeMsg::Reading(r) => {
                        let idx = (r.sensor as usize).wrapping_sub(1);
                        if idx >= nsens {
                            continue;
                        }
                        let t = q6(r.t_s);
                        if t - last_prune > 1.0 {
                            // Frames prune the aligner as they go; with the camera gone, bound it
                            // here (only readings far older than any frame still to come).
                            last_prune = t;
                            let mut a = lock(&align);
                            let horizon = t - 2.0;
                            a.aligner.forget_before(horizon);
                            a.raw.retain(|r| r.1 >= horizon);
                        }
                        let d = if r.status == RangeStatus::Valid {
                            r.distance_m.map(q6)
                        } else {
                            None
                        };
                        {
                            let mut a = lock(&align);
                            a.aligner.push(idx, t, d);
                            a.raw.push((idx, t, d));
                            a.last_any[idx] = a.last_any[idx].max(t);
                            if d.is_some() {
                                a.last_valid[idx] = a.last_valid[idx].max(t);
                            }
                        }
                        if idx < 4 {
                            stats.tof_readings[idx].fetch_add(1, Ordering::Relaxed);
                            if d.is_some() {
                                stats.tof_valid[idx].fetch_add(1, Ordering::Relaxed);
                            }
                        }
                        if let Some(tx) = &rec {
                            let _ = tx.send(Record::Range(RangeRow {
                                t_s: t,
                                sensor: r.sensor,
                                d_m: d,
                                strength: r.strength.map(f64::from),
                            }));
                        }
                    }
                    RangeMsg::Lost(s) | RangeMsg::Back(s) => {
                        let back = matches!(m, RangeMsg::Back(_));
                        let idx = (s as usize).wrapping_sub(1);
                        if let Some(d) = lock(&align).dead.get_mut(idx) {
                            *d = !back;
                        }
                        if idx < 4 {
                            stats.tof_lost[idx].store(!back, Ordering::Relaxed);
                        }
                    }
                }
            }
        })
    };

    // Camera task → latest-value slot.
    let frame_task = {
        let (latest, stats, end_tx) = (latest.clone(), stats.clone(), end_tx.clone());
        let clock = clock.clone();
        let mut frames = devices.frames;
        let mut stop = stop_cam;
        tokio::spawn(async move {
            let mut flat: Option<u8> = None;
            let mut n = 0u64;
            let mut errors_in_row = 0u32;
            loop {
                tokio::select! {
                    biased;
                    _ = stop.changed() => break,
                    r = frames.next_frame() => match r {
                        Ok(f) => {
                            let was_flat = flat;
                            flat = flat_frame(&f.image);
                            match (was_flat, flat) {
                                (None, Some(m)) => stats.health.push(&clock, "camera", HealthKind::Degraded, format!("featureless frame (luma {m}: black, saturated or no image)")),
                                (Some(_), None) => stats.health.push(&clock, "camera", HealthKind::Recovered, "frames with content again".into()),
                                _ => {}
                            }
                            errors_in_row = 0;
                            stats.captured.fetch_add(1, Ordering::Relaxed);
                            latest.put((n, f));
                            n += 1;
                        }
                        Err(e) if e.kind() == crhf_devices::DeviceErrorKind::Disconnected
                            && frames.device().starts_with("replay:") => {
                            let _ = end_tx.send(e.detail().to_string());
                            break;
                        }
                        Err(e) => {
                            stats.capture_errors.fetch_add(1, Ordering::Relaxed);
                            errors_in_row += 1;
                            if errors_in_row == 1 || errors_in_row.is_multiple_of(50) {
                                tracing::error!("camera: {e} ({errors_in_row} in a row); no valid output meanwhile");
                            }
                            tokio::time::sleep(Duration::from_millis(100)).await;
                        }
                    }
                }
            }
            latest.close();
        })
    };

    // Estimator thread.
    let (btx, brx) = mpsc::channel::<BridgeMsg>();
    let est_thread = {
        let (latest, align, stats, clock, rec) = (
            latest.clone(),
            align.clone(),
            stats.clone(),
            clock.clone(),
            rec_tx.clone(),
        );
        let (calib, tag, opts) = (cfg.calib.clone(), cfg.tag.clone(), cfg.opts);
        std::thread::Builder::new().name("estimator".into()).spawn(
            move || -> anyhow::Result<()> {
                let (family, det_opts, tag_id) = (tag.family.clone(), opts.detector, tag.id);
                let tag_size_m = tag.size_m;
                let mut est = FrameEstimator::new(calib, tag, opts)?;
                // Detection runs on its own thread, overlapping the wait for a frame's ranges and
                // the previous frame's solve; the estimator stays strictly in frame order.
                let (dtx, drx) =
                    mpsc::sync_channel::<(u64, CapturedFrame, Option<TagDetection>, Duration)>(1);
                std::thread::scope(|sc| -> anyhow::Result<()> {
                    let latest = &latest;
                    let detector = std::thread::Builder::new()
                        .name("detector".into())
                        .spawn_scoped(sc, move || -> anyhow::Result<()> {
                            // The detector is created on the thread that uses it (SPEC §4).
                            let mut det = Detector::new(&family, &det_opts)?;
                            while let Some((n, f)) = latest.take() {
                                let t0 = Instant::now();
                                let d = detect_tag(&mut det, &f.image, tag_id);
                                if dtx.send((n, f, d, t0.elapsed())).is_err() {
                                    break;
                                }
                            }
                            Ok(())
                        })?;
                    let mut gate = CornerGate::default();
                    let mut dropping = false;
                    for (n, f, mut det, det_time) in drx.iter() {
                        let t = q6(f.t_s);
                        if let Some(d) = &det {
                            match gate.check(t, &d.corners, tag_size_m) {
                                JumpVerdict::Accepted => {
                                    if dropping {
                                        stats.health.push(&clock, "camera", HealthKind::Recovered, format!("frame {n}: tag corners on their track again"));
                                        dropping = false;
                                    }
                                }
                                JumpVerdict::Refused { off_px, gate_px } => {
                                    stats.health.push(&clock, "camera", HealthKind::Degraded, format!("frame {n}: tag corners {off_px:.0} px off their track (gate {gate_px:.0} px): corrupt image, detection dropped"));
                                    dropping = true;
                                    det = None;
                                }
                                JumpVerdict::Reanchored(k) => {
                                    stats.health.push(&clock, "camera", HealthKind::Recovered, format!("frame {n}: tag track re-anchored after {k} dropped detections"));
                                    dropping = false;
                                }
                            }
                        }
                        while !lock(&align).ready(t, clock.now_s()) {
                            std::thread::sleep(Duration::from_millis(1));
                        }
                        let (ranges, raw) = {
                            let mut a = lock(&align);
                            let lead = a.lead_s;
                            (a.aligner.all_at(t), a.take_raw(t + lead))
                        };
                        // The fused method's range filter gets every reading, as replay gives it.
                        for (i, tr, d) in raw {
                            est.push_range(i, tr, d);
                        }
                        let t0 = Instant::now()
                            .checked_sub(det_time)
                            .unwrap_or_else(Instant::now);
                        let e = est.process_detection(t, det, &ranges);
                        stats
                            .est_ns
                            .fetch_add(t0.elapsed().as_nanos() as u64, Ordering::Relaxed);
                        lock(&align).aligner.forget_before(t);
                        stats.estimated.fetch_add(1, Ordering::Relaxed);
                        stats
                            .detected
                            .fetch_add(e.detection.is_some() as u64, Ordering::Relaxed);
                        stats
                            .crhf_valid
                            .fetch_add(e.crhf.valid() as u64, Ordering::Relaxed);
                        stats
                            .atda_valid
                            .fetch_add(e.atda.valid() as u64, Ordering::Relaxed);
                        if let Some(tx) = &rec {
                            let row = FrameRow {
                                frame: n,
                                t_s: t,
                                file: format!("frames/{n:06}.png"),
                            };
                            let poses = crhf_runs::replay::pose_rows(&row, &e).to_vec();
                            let _ = tx.send(Record::Frame {
                                frame: n,
                                t_s: t,
                                image: Box::new(f.image),
                                poses,
                            });
                        }
                        let _ = btx.send(BridgeMsg { frame: n, est: e });
                    }
                    detector
                        .join()
                        .map_err(|_| anyhow::anyhow!("detector thread panicked"))?
                })
            },
        )?
    };

    // Bridge thread: never sends an invalid or stale target; stops sending the moment we stop.
    let bridge_thread = {
        let (stats, clock, sending, rec) = (
            stats.clone(),
            clock.clone(),
            sending.clone(),
            rec_tx.clone(),
        );
        std::thread::Builder::new()
            .name("bridge".into())
            .spawn(move || -> Option<String> {
                let (mut stream, max_age) = match stream {
                    Some(s) => s,
                    None => {
                        for _ in brx.iter() {}
                        return None;
                    }
                };
                // Judged before encoding and writing: keep a margin so the age *on the wire* stays
                // within max_age_s too (a starved host can take milliseconds to write).
                let send_margin = (0.2 * max_age).max(0.002);
                let mut output: Option<Option<Degradation>> = None;
                let (mut vehicle_stale, mut link) = (false, LinkWatch::default());
                for m in brx.iter() {
                    if !sending.load(Ordering::SeqCst) {
                        stats.at_stop.fetch_add(1, Ordering::Relaxed);
                        continue;
                    }
                    let now = clock.now_s();
                    // Checked here too (not only by the watch task): a target stamped after a
                    // step must not slip out before the watch's next tick.
                    if stats.clock_holding(now) {
                        stats.suppressed.fetch_add(1, Ordering::Relaxed);
                        continue;
                    }
                    let e = &m.est;
                    let sent_before = stats.sent.load(Ordering::Relaxed);
                    let target = target_with_std(e);
                    let valid = target.is_some();
                    let state = target.as_ref().map(|t| t.1);
                    if output != Some(state) {
                        let (kind, detail) = match state {
                            None => (
                                HealthKind::Invalid,
                                "no valid pose: nothing sent".to_string(),
                            ),
                            Some(Degradation::Nominal) => {
                                (HealthKind::Recovered, "nominal".to_string())
                            }
                            Some(d) => (HealthKind::Degraded, d.name().to_string()),
                        };
                        // The first state of the run is only news when it is not nominal.
                        if output.is_some() || kind != HealthKind::Recovered {
                            stats.health.push_at(
                                now,
                                "output",
                                kind,
                                format!("frame {}: {detail}", m.frame),
                            );
                        }
                        output = Some(state);
                    }
                    if valid && now - e.t_s > max_age - send_margin {
                        stats.stale.fetch_add(1, Ordering::Relaxed);
                        continue;
                    }
                    let (pose, deg, std) =
                        target.unwrap_or((Pose::identity(), Degradation::PlaneOnly, None));
                    let te = TargetEstimate {
                        valid,
                        range_m: e.range_m,
                        degradation: deg,
                        pos_std_cam_m: std.map(|s| s.0),
                        yaw_std_rad: std.map(|s| s.1),
                        ..TargetEstimate::new(e.t_s, pose)
                    };
                    match stream.send_estimate(&te, now) {
                        SubmitOutcome::Sent { .. } => {
                            let t_sent = clock.now_s();
                            let age = t_sent - e.t_s;
                            stats.sent.fetch_add(1, Ordering::Relaxed);
                            lock(&stats.latencies).add(age);
                            let mut mx = lock(&stats.max_sent_age);
                            *mx = mx.max(age);
                            drop(mx);
                            if let Some(tx) = &rec {
                                let _ = tx.send(Record::Mavlink(format!(
                                    "{:.6},{t_sent:.6},{},{},{},{}",
                                    e.t_s,
                                    m.frame,
                                    deg.name(),
                                    pose_fields(&pose),
                                    e.range_m.map(|r| format!("{r:.4}")).unwrap_or_default()
                                )));
                            }
                        }
                        SubmitOutcome::Suppressed(why) => {
                            stats.suppressed.fetch_add(1, Ordering::Relaxed);
                            if let crhf_bridge::Suppressed::NoVehicleState(e) = &why {
                                if !vehicle_stale {
                                    stats.health.push_at(
                                        now,
                                        "vehicle",
                                        HealthKind::Invalid,
                                        format!("{e}: nothing sent"),
                                    );
                                    vehicle_stale = true;
                                }
                            }
                        }
                    }
                    if vehicle_stale && stats.sent.load(Ordering::Relaxed) > sent_before {
                        stats.health.push_at(
                            now,
                            "vehicle",
                            HealthKind::Recovered,
                            "fresh vehicle state: targets again".into(),
                        );
                        vehicle_stale = false;
                    }
                    link.check(now, &stream.stats().bridge, &stats.health);
                }
                Some(stream.stats().to_string())
            })?
    };

    // Stewart: truth from feedback, profile runner, homing at the end.
    let stewart_task = devices.stewart.map(|mut d| {
        let (stats, clock, rec, end_tx) =
            (stats.clone(), clock.clone(), rec_tx.clone(), end_tx.clone());
        let mut stop = stop_dev.clone();
        let profile = cfg.profile.clone();
        let rate = cfg.command_rate_hz;
        let mount = cfg.camera_from_home;
        let end_with_profile = cfg.end_with_profile;
        tokio::spawn(async move {
            let mut faults = d.fault_watch();
            let mut stop_faults = stop.clone();
            let (fault_stats, fault_clock) = (stats.clone(), clock.clone());
            let fault_events = tokio::spawn(async move {
                let mut was = false;
                loop {
                    tokio::select! {
                        biased;
                        _ = stop_faults.changed() => break,
                        r = faults.changed() => if r.is_err() { break },
                    }
                    let f = faults.borrow_and_update().clone();
                    match f {
                        Some(f) if !was => {
                            let kind = match f {
                                crhf_devices::DriverFault::Stopped => HealthKind::Degraded,
                                _ => HealthKind::Lost,
                            };
                            fault_stats
                                .health
                                .push(&fault_clock, "platform", kind, f.to_string());
                            was = true;
                        }
                        // Cleared by $HOME: recovered once homed (the platform task says so).
                        None if was => was = false,
                        _ => {}
                    }
                }
            });
            let mut fbw = d.feedback_watch();
            let mut stop_truth = stop.clone();
            let truth_stats = stats.clone();
            let truth = tokio::spawn(async move {
                loop {
                    tokio::select! {
                        biased;
                        _ = stop_truth.changed() => break,
                        r = fbw.changed() => if r.is_err() { break },
                    }
                    let Some(f) = *fbw.borrow_and_update() else {
                        continue;
                    };
                    truth_stats.feedback.fetch_add(1, Ordering::Relaxed);
                    *lock(&truth_stats.platform) = format!("{:?}", f.state).to_uppercase();
                    if let (Some(p), Some(m), Some(tx)) = (f.pose, mount, &rec) {
                        let _ = tx.send(Record::Truth(q6(f.t_s), tag_in_camera(&m, &p)));
                    }
                }
            });
            let mut completed = None;
            let mut fault = None;
            if let Some(p) = profile {
                completed = Some(false);
                match d.home_platform().await {
                    Err(e) => {
                        tracing::error!("platform: cannot home before the profile: {e}");
                        fault = Some(e.to_string());
                    }
                    Ok(()) => {
                        tracing::info!("flying profile {:?} ({:.1} s)", p.name(), p.duration());
                        let mut tick = tokio::time::interval(Duration::from_secs_f64(1.0 / rate));
                        tick.set_missed_tick_behavior(tokio::time::MissedTickBehavior::Skip);
                        let t_mono = tokio::time::Instant::now();
                        let (mut resent, mut resending) = (d.counters().resent, false);
                        loop {
                            tokio::select! {
                                biased;
                                _ = stop.changed() => break,
                                _ = tick.tick() => {}
                            }
                            let now = clock.now_s();
                            // Profile time runs on the monotonic timer, not the run clock: a step
                            // of the run clock must not make the platform jump along the profile
                            // (the guard still judges each command at its run-clock time).
                            let t = t_mono.elapsed().as_secs_f64().min(p.duration());
                            if let Err(e) = d.command_pose(now, &p.sample(t)).await {
                                tracing::error!("platform: profile stopped at t = {t:.2} s: {e}");
                                let _ = d.stop_platform().await;
                                fault = Some(e.to_string());
                                break;
                            }
                            let n = d.counters().resent;
                            if n > resent {
                                stats.health.push(
                                    &clock,
                                    "platform",
                                    HealthKind::Degraded,
                                    format!(
                                        "{} command re-send(s) (NAK CHECKSUM or no ACK)",
                                        n - resent
                                    ),
                                );
                                resent = n;
                                resending = true;
                            } else if resending {
                                stats.health.push(
                                    &clock,
                                    "platform",
                                    HealthKind::Recovered,
                                    "commands acknowledged first time again".into(),
                                );
                                resending = false;
                            }
                            if t >= p.duration() {
                                completed = Some(true);
                                tracing::info!("profile {:?} flown", p.name());
                                if end_with_profile {
                                    let _ = end_tx.send("profile flown".into());
                                }
                                break;
                            }
                        }
                    }
                }
            }
            if fault.is_some() {
                // The profile stopped on a fault and nothing more of it is commanded; $STOP went
                // out. Home once the controller answers again (a feedback stall may outlast the
                // first attempts), unless it is gone; the estimator and the feed go on meanwhile.
                let mut attempts = 0u32;
                loop {
                    attempts += 1;
                    let gone = matches!(d.fault(), Some(crhf_devices::DriverFault::Disconnected(_)));
                    if gone {
                        stats.health.push(&clock, "platform", HealthKind::Recovered, "profile abandoned, nothing more commanded (controller gone)".into());
                        break;
                    }
                    match d.home_platform().await {
                        Ok(()) => {
                            stats.health.push(&clock, "platform", HealthKind::Recovered, format!("profile abandoned, platform stopped and homed (attempt {attempts})"));
                            break;
                        }
                        Err(e) => tracing::warn!("platform: homing after the fault failed (attempt {attempts}): {e}"),
                    }
                    tokio::select! {
                        biased;
                        _ = stop.wait_for(|s| *s) => break,
                        _ = tokio::time::sleep(Duration::from_millis(300)) => {}
                    }
                }
            }
            let gone = matches!(d.fault(), Some(crhf_devices::DriverFault::Disconnected(_)));
            if !gone {
                // Hold home until asked to stop.
                let _ = stop.wait_for(|s| *s).await;
            }
            let homed = match d.home_platform().await {
                Ok(()) => {
                    tracing::info!("platform homed");
                    true
                }
                Err(e) => {
                    tracing::error!("platform: homing failed: {e}");
                    false
                }
            };
            let stops = d.stop_timings();
            if let Err(e) = d.shutdown().await {
                tracing::debug!("platform shutdown: {e}");
            }
            fault_events.abort();
            let _ = truth.await;
            (completed, fault, homed, stops)
        })
    });

    // Camera watch: a stalled or failing camera is a health event (frames simply stop coming).
    let camera_watch = {
        let (stats, clock) = (stats.clone(), clock.clone());
        tokio::spawn(async move {
            let mut tick = tokio::time::interval(Duration::from_millis(20));
            tick.set_missed_tick_behavior(tokio::time::MissedTickBehavior::Skip);
            // The monotonic timer: a step of the run clock must not hide (or fake) a stall.
            let mono = Instant::now();
            let (mut last_n, mut last_t, mut stalled) = (0u64, 0.0, false);
            loop {
                tick.tick().await;
                stats.clock_holding(clock.now_s());
                let (n, now) = (
                    stats.captured.load(Ordering::Relaxed),
                    mono.elapsed().as_secs_f64(),
                );
                if n != last_n {
                    if stalled {
                        stats.health.push(
                            &clock,
                            "camera",
                            HealthKind::Recovered,
                            "frames again".into(),
                        );
                        stalled = false;
                    }
                    (last_n, last_t) = (n, now);
                } else if !stalled && n > 0 && now - last_t > CAMERA_STALL_S {
                    stats.health.push(
                        &clock,
                        "camera",
                        HealthKind::Degraded,
                        format!("no frame for {:.0} ms", CAMERA_STALL_S * 1e3),
                    );
                    stalled = true;
                }
            }
        })
    };

    // Status line.
    let status_task = (cfg.status_interval_s > 0.0).then(|| {
        let (stats, clock) = (stats.clone(), clock.clone());
        let every = Duration::from_secs_f64(cfg.status_interval_s);
        let on_status = cfg.on_status;
        tokio::spawn(async move {
            let mut prev = (clock.now_s(), 0, 0, [0; 4], 0);
            let mut tick = tokio::time::interval(every);
            tick.tick().await;
            loop {
                tick.tick().await;
                let l = status_line(&stats, &clock, &mut prev);
                match &on_status {
                    Some(f) => f(&l),
                    None => tracing::info!("{l}"),
                }
            }
        })
    });

    let duration = cfg
        .duration_s
        .map(Duration::from_secs_f64)
        .unwrap_or(Duration::MAX / 4);
    let stop_reason = tokio::select! {
        _ = stop.wait_for(|s| *s) => "signal".to_string(),
        r = end_rx.recv() => r.unwrap_or_else(|| "ended".into()),
        _ = tokio::time::sleep(duration) => "duration reached".to_string(),
    };
    tracing::info!("stopping: {stop_reason}");
    // 1. No target leaves after this point.
    sending.store(false, Ordering::SeqCst);
    // 2. Camera off; the estimator finishes the frame it has (its ranges are still arriving).
    let _ = stop_cam_tx.send(true);
    let _ = frame_task.await;
    let est_result = tokio::task::spawn_blocking(move || est_thread.join())
        .await
        .map_err(|e| anyhow::anyhow!("estimator join: {e}"))?;
    let stream_summary = tokio::task::spawn_blocking(move || bridge_thread.join())
        .await
        .map_err(|e| anyhow::anyhow!("bridge join: {e}"))?
        .unwrap_or(None);
    // 3. Devices off, platform home.
    let _ = stop_dev_tx.send(true);
    for t in tof_tasks {
        let _ = t.await;
    }
    let _ = aligner_task.await;
    let (profile_completed, platform_fault, homed, platform_stops) = match stewart_task {
        Some(t) => match t.await {
            Ok((c, f, h, s)) => (c, f, Some(h), s),
            Err(e) => (
                None,
                Some(format!("platform task: {e}")),
                Some(false),
                Vec::new(),
            ),
        },
        None => (None, None, None, Vec::new()),
    };
    if let Some(t) = status_task {
        t.abort();
    }
    camera_watch.abort();
    // 4. Flush and close the recording.
    drop(rec_tx);
    drop(end_tx);
    let record = match recorder {
        Some(r) => Some(r.finish()?),
        None => None,
    };
    match est_result {
        Ok(Ok(())) => {}
        Ok(Err(e)) => return Err(e.context("estimator")),
        Err(_) => anyhow::bail!("estimator thread panicked"),
    }
    let (put, dropped) = latest.counts();
    let est_n = stats.estimated.load(Ordering::Relaxed);
    let report = DaemonReport {
        stop_reason,
        elapsed_s: clock.now_s() - t_begin,
        frames_captured: put,
        frames_dropped: dropped,
        frames_estimated: est_n,
        detected: stats.detected.load(Ordering::Relaxed),
        crhf_valid: stats.crhf_valid.load(Ordering::Relaxed),
        atda_valid: stats.atda_valid.load(Ordering::Relaxed),
        targets_sent: stats.sent.load(Ordering::Relaxed),
        targets_suppressed: stats.suppressed.load(Ordering::Relaxed),
        stale_refused: stats.stale.load(Ordering::Relaxed),
        not_sent_stopping: stats.at_stop.load(Ordering::Relaxed),
        max_sent_age_s: *lock(&stats.max_sent_age),
        latency_s: lock(&stats.latencies).percentiles(),
        mean_estimate_s: stats.est_ns.load(Ordering::Relaxed) as f64 * 1e-9 / est_n.max(1) as f64,
        stream: stream_summary,
        tof_lost: (0..4)
            .filter(|&s| stats.tof_lost[s].load(Ordering::Relaxed))
            .map(|s| s as u8 + 1)
            .collect(),
        profile_completed,
        platform_fault,
        homed,
        record,
        health: stats.health.events(),
        platform_stops,
    };
    Ok(report)
}

impl std::fmt::Display for DaemonReport {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        writeln!(
            f,
            "stopped after {:.1} s ({})",
            self.elapsed_s, self.stop_reason
        )?;
        let n = self.frames_estimated.max(1) as f64;
        writeln!(
            f,
            "frames: {} captured, {} estimated, {} dropped (estimator busy); tag {:.1}%, crhf valid {:.1}%, atda valid {:.1}%; {:.1} ms per estimate",
            self.frames_captured,
            self.frames_estimated,
            self.frames_dropped,
            100.0 * self.detected as f64 / n,
            100.0 * self.crhf_valid as f64 / n,
            100.0 * self.atda_valid as f64 / n,
            self.mean_estimate_s * 1e3
        )?;
        write!(
            f,
            "targets: {} sent, {} not sent by the bridge, {} refused as stale, {} after the stop; oldest sent {:.1} ms",
            self.targets_sent,
            self.targets_suppressed,
            self.stale_refused,
            self.not_sent_stopping,
            self.max_sent_age_s * 1e3
        )?;
        if let Some((p50, p99, mx)) = self.latency_s {
            write!(
                f,
                "; capture → wire p50 {:.1} ms, p99 {:.1} ms, max {:.1} ms",
                p50 * 1e3,
                p99 * 1e3,
                mx * 1e3
            )?;
        }
        writeln!(f)?;
        if let Some(s) = &self.stream {
            writeln!(f, "{s}")?;
        }
        if !self.tof_lost.is_empty() {
            writeln!(f, "ToF sensors lost: {:?}", self.tof_lost)?;
        }
        if let Some(c) = self.profile_completed {
            writeln!(f, "profile flown to the end: {c}")?;
        }
        if let Some(e) = &self.platform_fault {
            writeln!(f, "platform fault: {e}")?;
        }
        if let Some(h) = self.homed {
            writeln!(f, "platform homed: {h}")?;
        }
        if let Some(r) = &self.record {
            writeln!(
                f,
                "recorded {}: {} frames, {} ranges, {} truth, {} poses, {} MAVLink rows",
                r.dir.display(),
                r.frames,
                r.ranges,
                r.truth,
                r.poses,
                r.mavlink
            )?;
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn latency_histogram_percentiles() {
        let mut h = LatencyHistogram::default();
        assert!(h.percentiles().is_none());
        for i in 1..=100 {
            h.add(i as f64 * 1e-3);
        }
        let (p50, p99, max) = h.percentiles().unwrap();
        assert!((p50 - 0.050).abs() <= LAT_BIN_S + 1e-12, "{p50}");
        assert!((p99 - 0.099).abs() <= LAT_BIN_S + 1e-12, "{p99}");
        assert_eq!(max, 0.1);
        h.add(50.0); // beyond the last bin: counted, max exact
        assert_eq!(h.percentiles().unwrap().2, 50.0);
    }

    fn state() -> AlignState {
        AlignState {
            aligner: RangeAligner::new(2, 0.05),
            raw: Vec::new(),
            lead_s: 0.012,
            last_valid: vec![f64::NEG_INFINITY; 2],
            last_any: vec![f64::NEG_INFINITY; 2],
            dead: vec![false; 2],
        }
    }

    #[test]
    fn a_frame_waits_for_every_sensors_next_reading() {
        let mut a = state();
        let t = 1.0;
        assert!(!a.ready(t, 1.0));
        a.last_valid[0] = 1.02;
        a.last_any[0] = 1.02;
        assert!(
            !a.ready(t, 1.02),
            "sensor 2 has not reported past the frame"
        );
        a.last_valid[1] = 1.005;
        a.last_any[1] = 1.005;
        assert!(
            !a.ready(t, 1.02),
            "sensor 2 not yet past the range filter's lead"
        );
        a.last_any[1] = 1.013;
        assert!(a.ready(t, 1.02));
        // A lost sensor is not waited for; a silent one only until the window and slack pass.
        let mut b = state();
        b.dead = vec![true, true];
        assert!(b.ready(t, 1.0));
        let c = state();
        assert!(!c.ready(t, 1.0 + 0.05 + ALIGN_SLACK_S));
        assert!(c.ready(t, 1.0 + 0.051 + ALIGN_SLACK_S));
    }

    #[test]
    fn raw_readings_come_out_in_time_order_up_to_the_horizon() {
        let mut a = state();
        a.raw = vec![
            (0, 1.00, Some(1.0)),
            (1, 0.99, Some(2.0)),
            (0, 1.02, None),
            (1, 1.01, Some(2.1)),
        ];
        let got = a.take_raw(1.012);
        assert_eq!(
            got,
            vec![
                (1, 0.99, Some(2.0)),
                (0, 1.00, Some(1.0)),
                (1, 1.01, Some(2.1))
            ]
        );
        assert_eq!(a.raw, vec![(0, 1.02, None)]);
    }

    #[test]
    fn q6_is_what_the_csv_holds() {
        for v in [0.1234567891, 1.0 / 3.0, 12.5e-7, 123.4564999] {
            let text = format!("{v:.6}");
            assert_eq!(q6(v), text.parse::<f64>().unwrap());
        }
    }
}
