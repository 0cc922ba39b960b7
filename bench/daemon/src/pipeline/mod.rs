//! The daemon's pipeline (tokio): one frame followed through named stages, each in its own
//! module, from capture to the wire and the recording (docs/daemon.md, "The pipeline";
//! docs/architecture.md, "One frame, capture to the wire"):
//!
//! 1. **capture** ([`capture`]) — the camera task puts each frame in a latest-value slot;
//! 2. **align** ([`align`]) — one task per ToF sensor, every reading into the estimator crate's
//!    `RangeAligner` exactly as `crhf replay` feeds ranges.csv;
//! 3. **detect** ([`detect`]) — the AprilTag detector on its own thread, then the corner gate;
//! 4. **estimate** ([`estimate`]) — on the estimator thread, in frame order, once the frame's
//!    ranges are in;
//! 5. **gate** and 6. **send** ([`send`]) — on the bridge thread: the one target gate
//!    (`crate::gate`), then the MAVLink stream;
//! 7. **record** ([`record`]) — rows to the recorder thread from the stages above.
//!
//! Beside them: the platform ([`platform`]: truth, profile, homing) and the counters and status
//! line ([`stats`]). [`run`] starts the stages, waits for the stop and shuts them down in order.
//! No paper equations.

mod align;
mod capture;
mod detect;
mod estimate;
mod latency;
pub use latency::TofLatencyMode;
mod platform;
mod record;
mod send;
mod stats;

pub use super::health::{
    flat_frame, HealthEvent, HealthKind, HealthLog, CLOCK_HOLD_S, LINK_LOST_S,
};
pub use crate::gate::{target_of, target_with_std, TargetStd};
pub use detect::{detect_tag, find_tag};
pub use platform::Platform;
pub use stats::LatencyHistogram;

use super::latest::Latest;
use super::recorder::{FrameRecording, Record, RecordSummary};
use crate::target_stream::MavlinkConfig;
use crhf_clock::SharedClock;
use crhf_devices::{FrameSource, RangeSource, StewartDriver, StopTiming};
use crhf_estimator::frame::{Calibration, EstimatorOptions, TagSpec};
use crhf_estimator::Pose;
use crhf_platform::motion::Profile;
use crhf_runs::calib::CalibFile;
use crhf_runs::rundir::RunToml;
use platform::{PlatformLinks, PlatformOutcome, PlatformPlan};
use stats::{lock, Stats};
use std::path::PathBuf;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;
use std::time::Duration;
use tokio::sync::watch;

/// Where the stages send what they record (`None`: the run is not recorded).
type RecordTx = Option<std::sync::mpsc::Sender<Record>>;

/// The devices the pipeline runs; the platform is any [`Platform`] (the Stewart driver on a
/// bench, a fake in tests).
pub struct Devices<P: Platform = StewartDriver> {
    /// The camera (V4L2, synthetic or replay).
    pub frames: Box<dyn FrameSource>,
    /// ToF sensors with their rig number (1..=4).
    pub tof: Vec<(u8, Box<dyn RangeSource>)>,
    /// The motion platform (the Stewart controller), if the bench has one.
    pub stewart: Option<P>,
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
    /// The target gate's residual limits (`[gate]` of bench.toml).
    pub gate: crate::gate::ResidualLimits,
    /// Serve the live view (Foxglove WebSocket) on this `host:port` (`crate::live_view`).
    pub live_view: Option<String>,
    /// The ToF latency: estimated and logged, applied, or fixed (bench.toml `tof_latency`).
    pub tof_latency: TofLatencyMode,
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
    /// Frame arrival (handed over by the camera) → on the wire (s): p50, p99, max.
    pub arrival_latency_s: Option<(f64, f64, f64)>,
    /// Capture → frame arrival (s; the camera's exposure end and readout): p50, p99, max.
    pub delivery_s: Option<(f64, f64, f64)>,
    /// Mean estimator time per frame (s), detection included.
    pub mean_estimate_s: f64,
    /// Detection time per frame (s): p50, p99, max.
    pub detection_s: Option<(f64, f64, f64)>,
    /// Estimator time after detection per frame (s): p50, p99, max.
    pub solve_s: Option<(f64, f64, f64)>,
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
    /// The ToF latency estimated while running: estimate, its standard error, applied (s).
    pub tof_latency_s: Option<(f64, f64, f64)>,
}

/// Round to the six decimals the run directory stores, so live and replay see the same numbers.
pub fn q6(v: f64) -> f64 {
    format!("{v:.6}").parse().unwrap_or(v)
}

/// Run the pipeline until `stop` turns true (Ctrl-C / SIGTERM), the duration passes, the profile
/// ends (`end_with_profile`) or the frame source ends (a replay). Then: stop sending targets, stop
/// the camera, estimate what is in flight, home the platform, flush and close the recording.
pub async fn run<P: Platform + 'static>(
    devices: Devices<P>,
    cfg: PipelineConfig,
    mut stop: watch::Receiver<bool>,
) -> anyhow::Result<DaemonReport> {
    let clock = cfg.clock.clone();
    let t_begin = clock.now_s();
    let stats = Arc::new(Stats::default());

    // Record first: a run that cannot be recorded should not start.
    let recorder = record::start(&cfg)?;
    let rec_tx: RecordTx = recorder.as_ref().and_then(|r| r.sender());
    let (rec_tx, live) = record::live_view(&cfg, rec_tx)?;
    // Health events reach the live view's /log as they happen (events.csv is written at close).
    if let (Some(_), Some(tx)) = (&live, &rec_tx) {
        stats.health.tap(tx.clone());
    }
    let present: Vec<u8> = devices.tof.iter().map(|(s, _)| *s).collect();
    let align = Arc::new(std::sync::Mutex::new(
        align::AlignState::new(
            cfg.calib.rig.len(),
            cfg.opts.range_window_s,
            cfg.opts.fused.range.forward_s,
            &present,
        )
        .with_alignment(cfg.opts.alignment),
    ));
    let latest: capture::FrameSlot = Arc::new(Latest::new());
    let sending = Arc::new(AtomicBool::new(true));
    let (stop_cam_tx, stop_cam) = watch::channel(false);
    let (stop_dev_tx, stop_dev) = watch::channel(false);
    let (end_tx, mut end_rx) = tokio::sync::mpsc::unbounded_channel::<String>();
    // MAVLink before the devices start: a bad address fails the run up front.
    let output = send::connect(&cfg)?;

    // 2. Align: ToF sensors → the aligner (started before the camera, as ever, so a frame's
    // ranges are already arriving when it is captured).
    let ranges = align::spawn(
        devices.tof,
        align.clone(),
        stop_dev.clone(),
        stats.clone(),
        clock.clone(),
        rec_tx.clone(),
    );
    // 1. Capture: camera → the latest-value slot.
    let camera = capture::spawn(
        devices.frames,
        latest.clone(),
        stop_cam.clone(),
        end_tx.clone(),
        stats.clone(),
        clock.clone(),
    );
    // 3–4. Detect and estimate (each estimated frame recorded).
    let (est_thread, estimates) = estimate::spawn(
        estimate::EstimatorSetup {
            calib: cfg.calib.clone(),
            tag: cfg.tag.clone(),
            opts: cfg.opts,
            tof_latency: cfg.tof_latency,
            calib_latency: cfg
                .calib_file
                .as_ref()
                .and_then(crhf_runs::calib::CalibFile::tof_latency_prior),
        },
        latest.clone(),
        align,
        stats.clone(),
        clock.clone(),
        rec_tx.clone(),
    )?;
    // 5–6. Gate and send (each target sent recorded).
    let bridge_thread = send::spawn(
        output,
        estimates,
        sending.clone(),
        stats.clone(),
        clock.clone(),
        rec_tx.clone(),
    )?;
    // The platform: truth from feedback, the profile, homing at the end.
    let platform_task = devices.stewart.map(|d| {
        platform::spawn(
            Box::new(d),
            PlatformPlan {
                profile: cfg.profile.clone(),
                command_rate_hz: cfg.command_rate_hz,
                camera_from_home: cfg.camera_from_home,
                end_with_profile: cfg.end_with_profile,
            },
            PlatformLinks {
                stop: stop_dev.clone(),
                end_tx: end_tx.clone(),
                stats: stats.clone(),
                clock: clock.clone(),
                rec: rec_tx.clone(),
            },
        )
    });
    let camera_watch = capture::spawn_watch(stats.clone(), clock.clone(), stop_cam);
    let status_task = (cfg.status_interval_s > 0.0).then(|| {
        stats::spawn_status(
            stats.clone(),
            clock.clone(),
            cfg.status_interval_s,
            cfg.on_status,
        )
    });

    let stop_reason = tokio::select! {
        _ = stop.wait_for(|s| *s) => "signal".to_string(),
        r = end_rx.recv() => r.unwrap_or_else(|| "ended".into()),
        _ = tokio::time::sleep(cfg.duration_s.map(Duration::from_secs_f64).unwrap_or(Duration::MAX / 4)) => "duration reached".to_string(),
    };
    tracing::info!("stopping: {stop_reason}");
    // 1. No target leaves after this point.
    sending.store(false, Ordering::SeqCst);
    // 2. Camera off; the estimator finishes the frame it has (its ranges are still arriving).
    let _ = stop_cam_tx.send(true);
    let _ = camera.await;
    let est_result = tokio::task::spawn_blocking(move || est_thread.join())
        .await
        .map_err(|e| anyhow::anyhow!("estimator join: {e}"))?;
    let stream_summary = tokio::task::spawn_blocking(move || bridge_thread.join())
        .await
        .map_err(|e| anyhow::anyhow!("bridge join: {e}"))?
        .unwrap_or(None);
    // 3. Devices off, platform home.
    let _ = stop_dev_tx.send(true);
    ranges.join().await;
    let platform = match platform_task {
        Some(t) => Some(t.await.unwrap_or_else(|e| PlatformOutcome {
            completed: None,
            fault: Some(format!("platform task: {e}")),
            homed: false,
            stops: Vec::new(),
        })),
        None => None,
    };
    if let Some(t) = status_task {
        t.abort();
    }
    camera_watch.abort();
    // 4. Flush and close the recording.
    stats.health.untap();
    drop(rec_tx);
    drop(end_tx);
    let record = match recorder {
        Some(r) => Some(r.finish_with_health(&stats.health.events())?),
        None => None,
    };
    if let Some(l) = live {
        l.finish();
    }
    match est_result {
        Ok(Ok(())) => {}
        Ok(Err(e)) => return Err(e.context("estimator")),
        Err(_) => anyhow::bail!("estimator thread panicked"),
    }
    let (put, dropped) = latest.counts();
    Ok(report(Ending {
        stop_reason,
        elapsed_s: clock.now_s() - t_begin,
        frames: (put, dropped),
        stream: stream_summary,
        platform,
        record,
        stats: &stats,
    }))
}

/// What the shutdown gathered for the report.
struct Ending<'a> {
    stop_reason: String,
    elapsed_s: f64,
    /// Frames put in the capture slot, and dropped there.
    frames: (u64, u64),
    stream: Option<String>,
    platform: Option<PlatformOutcome>,
    record: Option<RecordSummary>,
    stats: &'a Stats,
}

/// The run's report from its counters and what the shutdown gathered.
fn report(end: Ending<'_>) -> DaemonReport {
    let stats = end.stats;
    let est_n = stats.estimated.load(Ordering::Relaxed);
    let (profile_completed, platform_fault, homed, platform_stops) = match end.platform {
        Some(p) => (p.completed, p.fault, Some(p.homed), p.stops),
        None => (None, None, None, Vec::new()),
    };
    DaemonReport {
        stop_reason: end.stop_reason,
        elapsed_s: end.elapsed_s,
        frames_captured: end.frames.0,
        frames_dropped: end.frames.1,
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
        arrival_latency_s: lock(&stats.arrival_latencies).percentiles(),
        delivery_s: lock(&stats.delivery_latencies).percentiles(),
        detection_s: lock(&stats.detect_times).percentiles(),
        solve_s: lock(&stats.solve_times).percentiles(),
        mean_estimate_s: stats.est_ns.load(Ordering::Relaxed) as f64 * 1e-9 / est_n.max(1) as f64,
        stream: end.stream,
        tof_lost: (0..4)
            .filter(|&s| stats.tof_lost[s].load(Ordering::Relaxed))
            .map(|s| s as u8 + 1)
            .collect(),
        profile_completed,
        platform_fault,
        homed,
        record: end.record,
        health: stats.health.events(),
        platform_stops,
        tof_latency_s: *lock(&stats.tof_latency),
    }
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
        if let (Some((d50, d99, _)), Some((p50, p99, _))) =
            (self.delivery_s, self.arrival_latency_s)
        {
            write!(
                f,
                " (camera delivery p50 {:.1} ms, p99 {:.1} ms; frame arrival → wire p50 {:.1} ms, p99 {:.1} ms)",
                d50 * 1e3,
                d99 * 1e3,
                p50 * 1e3,
                p99 * 1e3
            )?;
        }
        writeln!(f)?;
        if let Some(s) = &self.stream {
            writeln!(f, "{s}")?;
        }
        if let Some((e, se, applied)) = self.tof_latency_s {
            writeln!(
                f,
                "ToF latency estimated {:.1} ms (± {:.1} ms), applied {:.1} ms",
                e * 1e3,
                se * 1e3,
                applied * 1e3
            )?;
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
    fn q6_is_what_the_csv_holds() {
        for v in [0.1234567891, 1.0 / 3.0, 12.5e-7, 123.4564999] {
            let text = format!("{v:.6}");
            assert_eq!(q6(v), text.parse::<f64>().unwrap());
        }
    }
}
