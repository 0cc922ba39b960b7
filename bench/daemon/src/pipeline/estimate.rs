//! The estimate stage: on its own thread, strictly in frame order, each detected frame is
//! screened by the corner gate, waits for its ranges (the align stage), is estimated by the
//! same `FrameEstimator::process_detection` as `crhf replay`, counted, recorded, and handed to
//! the send stage. No paper equations (they are in the estimator crate).

use super::align::{ranges_for_frame, SharedAlign};
use super::capture::FrameSlot;
use super::detect::{run_detector, Detected, Screen};
use super::stats::{lock, Stats};
use super::{q6, record, RecordTx};
use crhf_clock::SharedClock;
use crhf_estimator::frame::{
    Calibration, EstimatorOptions, FrameEstimate, FrameEstimator, TagSpec,
};
use std::sync::atomic::Ordering;
use std::sync::{mpsc, Arc};
use std::thread::JoinHandle;
use std::time::Instant;

/// One estimated frame on its way to the send stage.
pub(super) struct Estimated {
    /// Frame number.
    pub(super) frame: u64,
    /// What the estimator said.
    pub(super) est: FrameEstimate,
}

/// What the estimator runs with.
pub(super) struct EstimatorSetup {
    pub(super) calib: Calibration,
    pub(super) tag: TagSpec,
    pub(super) opts: EstimatorOptions,
    pub(super) tof_latency: super::latency::TofLatencyMode,
    /// The ToF calibration's latency and its standard error (s; calib.toml `[tof_latency]`), if
    /// it took one.
    pub(super) calib_latency: Option<(f64, Option<f64>)>,
}

/// Start the detect and estimate stages: frames from `latest` until it closes, estimates to the
/// returned receiver in frame order.
pub(super) fn spawn(
    setup: EstimatorSetup,
    latest: FrameSlot,
    align: SharedAlign,
    stats: Arc<Stats>,
    clock: SharedClock,
    rec: RecordTx,
) -> anyhow::Result<(JoinHandle<anyhow::Result<()>>, mpsc::Receiver<Estimated>)> {
    let (tx, rx) = mpsc::channel::<Estimated>();
    let thread = std::thread::Builder::new()
        .name("estimator".into())
        .spawn(move || estimator_thread(setup, latest, align, stats, clock, rec, tx))?;
    Ok((thread, rx))
}

fn estimator_thread(
    setup: EstimatorSetup,
    latest: FrameSlot,
    align: SharedAlign,
    stats: Arc<Stats>,
    clock: SharedClock,
    rec: RecordTx,
    out: mpsc::Sender<Estimated>,
) -> anyhow::Result<()> {
    let EstimatorSetup {
        calib,
        tag,
        opts,
        tof_latency,
        calib_latency,
    } = setup;
    let (pad, det_opts) = (tag.clone(), opts.detector);
    let tag_size_m = tag.size_m;
    let mut est = FrameEstimator::new(calib, tag, opts)?;
    let mut size_check = crate::tag_check::TagSize::new(est.calib.camera, tag_size_m);
    let mut latency = super::latency::LatencyTracker::new(
        est.calib.rig.clone(),
        est.opts.tof_footprint_deg,
        tof_latency,
        calib_latency,
        &align,
    );
    let lens = est.calib.camera;
    let probe = est.footprint_probe();
    // Detection runs on its own thread, overlapping the wait for a frame's ranges and the
    // previous frame's solve; the estimator stays strictly in frame order.
    let (dtx, drx) = mpsc::sync_channel::<Detected>(1);
    std::thread::scope(|sc| -> anyhow::Result<()> {
        let latest = &latest;
        let detector = std::thread::Builder::new()
            .name("detector".into())
            .spawn_scoped(sc, move || {
                run_detector(latest, &pad, &det_opts, lens, probe, dtx)
            })?;
        let mut screen = Screen::default();
        for (n, f, det, det_time) in drx.iter() {
            let t = q6(f.t_s);
            let det = screen.check(n, t, det, tag_size_m, &stats, &clock);
            let (ranges, raw) = ranges_for_frame(&align, t, &clock);
            // The fused method's range filter gets every reading, as replay gives it.
            for (i, tr, d) in raw {
                est.push_range(i, tr, d);
            }
            let t1 = Instant::now();
            let t0 = t1.checked_sub(det_time).unwrap_or(t1);
            // The footprint samples the latency estimate needs too (a shared handle, no copy).
            let footprint = det.as_ref().and_then(|d| d.footprint.clone());
            let e = est.process_detection(t, det, &ranges);
            // The camera-only plane of this frame, for the latency estimate, as `crhf replay`
            // makes it: ATDA is the library's pose of the raw detection with the calibrated
            // camera (no tracker, no ToF intrinsics in between).
            let atda = e.atda.pose.filter(|_| e.atda.valid());
            let solve = t1.elapsed();
            if let Some(w) = size_check.observe(&e) {
                tracing::warn!("{w}");
            }
            if let Some(m) = latency.observe(t, atda.as_ref(), footprint.as_deref(), &align) {
                tracing::info!("{m}");
            }
            if let Some(l) = latency.last {
                *lock(&stats.tof_latency) = Some((l.lag_s, l.std_error_s, latency.applied_s));
            }
            stats
                .est_ns
                .fetch_add(t0.elapsed().as_nanos() as u64, Ordering::Relaxed);
            lock(&stats.detect_times).add(det_time.as_secs_f64());
            lock(&stats.solve_times).add(solve.as_secs_f64());
            lock(&align).aligner.forget_before(t);
            count(&stats, &e);
            if let Some(tx) = &rec {
                let _ = tx.send(record::frame(n, t, f.image, &e));
            }
            let _ = out.send(Estimated { frame: n, est: e });
        }
        detector
            .join()
            .map_err(|_| anyhow::anyhow!("detector thread panicked"))?
    })
}

/// Count one estimated frame: estimated, tag detected, CRHF and ATDA valid.
fn count(stats: &Stats, e: &FrameEstimate) {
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
}
