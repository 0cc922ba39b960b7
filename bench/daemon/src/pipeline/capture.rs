//! The capture stage: the camera task puts each frame, stamped with its capture time, in the
//! latest-value slot the detector takes from (a busy estimator drops frames, never queues them),
//! and a watch turns a stalled or featureless camera into health events. No paper equations.

use super::stats::Stats;
use crate::health::{flat_frame, HealthKind, CAMERA_STALL_S};
use crate::latest::Latest;
use crhf_clock::SharedClock;
use crhf_devices::{CapturedFrame, DeviceErrorKind, FrameSource};
use std::sync::atomic::Ordering;
use std::sync::Arc;
use std::time::{Duration, Instant};
use tokio::sync::watch;
use tokio::task::JoinHandle;

/// The slot between the camera and the detector: frame number and frame.
pub(super) type FrameSlot = Arc<Latest<(u64, CapturedFrame)>>;

/// Start the camera task: frames into `latest` until `stop` (or a replay ends: its reason goes
/// to `end_tx`); the slot is closed when it returns.
pub(super) fn spawn(
    mut frames: Box<dyn FrameSource>,
    latest: FrameSlot,
    mut stop: watch::Receiver<bool>,
    end_tx: tokio::sync::mpsc::UnboundedSender<String>,
    stats: Arc<Stats>,
    clock: SharedClock,
) -> JoinHandle<()> {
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
                        flat = report_flat(flat, &f, &stats, &clock);
                        if errors_in_row > 0 {
                            stats.health.push(
                                &clock,
                                "camera",
                                HealthKind::Recovered,
                                format!("frames again after {errors_in_row} camera error(s)"),
                            );
                        }
                        errors_in_row = 0;
                        stats.captured.fetch_add(1, Ordering::Relaxed);
                        stats.arrived(n, clock.now_s(), f.t_s);
                        latest.put((n, f));
                        n += 1;
                    }
                    Err(e) if e.kind() == DeviceErrorKind::Disconnected
                        && frames.device().starts_with("replay:") => {
                        let _ = end_tx.send(e.detail().to_string());
                        break;
                    }
                    Err(e) => {
                        stats.capture_errors.fetch_add(1, Ordering::Relaxed);
                        errors_in_row += 1;
                        if errors_in_row == 1 {
                            stats.health.push(&clock, "camera", error_health(e.kind()), e.to_string());
                        }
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
}

/// The health kind of a camera error: no frames at all (gone, stalled, refused) is lost; one bad
/// buffer is degraded.
fn error_health(kind: DeviceErrorKind) -> HealthKind {
    match kind {
        DeviceErrorKind::Disconnected
        | DeviceErrorKind::Open
        | DeviceErrorKind::Timeout
        | DeviceErrorKind::Unsupported
        | DeviceErrorKind::Config => HealthKind::Lost,
        _ => HealthKind::Degraded,
    }
}

/// A featureless frame (black, saturated, no image) after frames with content is a health event,
/// and so is content again; returns the new state (`Some(luma)` while featureless).
fn report_flat(
    was: Option<u8>,
    f: &CapturedFrame,
    stats: &Stats,
    clock: &SharedClock,
) -> Option<u8> {
    let now = flat_frame(&f.image);
    match (was, now) {
        (None, Some(m)) => stats.health.push(
            clock,
            "camera",
            HealthKind::Degraded,
            format!("featureless frame (luma {m}: black, saturated or no image)"),
        ),
        (Some(_), None) => stats.health.push(
            clock,
            "camera",
            HealthKind::Recovered,
            "frames with content again".into(),
        ),
        _ => {}
    }
    now
}

/// Start the camera watch: a camera whose frames simply stop coming is a health event (unless the
/// source already reported an error for it, which the camera task turned into one); it also ticks
/// the run-clock step guard. Once `camera_off` turns true (the shutdown turned the camera off on
/// purpose) frames are no longer expected: no stall is reported. Runs until aborted.
pub(super) fn spawn_watch(
    stats: Arc<Stats>,
    clock: SharedClock,
    camera_off: watch::Receiver<bool>,
) -> JoinHandle<()> {
    tokio::spawn(async move {
        let mut tick = tokio::time::interval(Duration::from_millis(20));
        tick.set_missed_tick_behavior(tokio::time::MissedTickBehavior::Skip);
        // The monotonic timer: a step of the run clock must not hide (or fake) a stall.
        let mono = Instant::now();
        let (mut last_n, mut last_t, mut stalled) = (0u64, 0.0, false);
        let (mut errors_at_frame, mut told) = (0u64, false);
        loop {
            tick.tick().await;
            stats.clock_holding(clock.now_s());
            let (n, now) = (
                stats.captured.load(Ordering::Relaxed),
                mono.elapsed().as_secs_f64(),
            );
            let errors = stats.capture_errors.load(Ordering::Relaxed);
            // The watchdog's view (crate::notify): alive while frames come, or before the first
            // one as long as the camera reports no error.
            let live = crate::notify::daemon_liveness();
            if *camera_off.borrow() {
                // Shutting down (the platform homing can take seconds): alive, nothing stalled.
                live.beat();
                continue;
            }
            if n != last_n || (!stalled && (n > 0 || errors == 0)) {
                live.beat();
            } else {
                live.stall(&if n == 0 {
                    "camera: no frame yet, capture errors".to_string()
                } else {
                    format!("camera: no frame for over {:.0} ms", CAMERA_STALL_S * 1e3)
                });
            }
            if n != last_n {
                errors_at_frame = errors;
                if stalled && told {
                    stats.health.push(
                        &clock,
                        "camera",
                        HealthKind::Recovered,
                        "frames again".into(),
                    );
                }
                stalled = false;
                (last_n, last_t) = (n, now);
            } else if !stalled && n > 0 && now - last_t > CAMERA_STALL_S {
                // An error since the last frame was already a health event (the camera task's).
                told = errors == errors_at_frame;
                if told {
                    stats.health.push(
                        &clock,
                        "camera",
                        HealthKind::Degraded,
                        format!("no frame for {:.0} ms", CAMERA_STALL_S * 1e3),
                    );
                }
                stalled = true;
            }
        }
    })
}
