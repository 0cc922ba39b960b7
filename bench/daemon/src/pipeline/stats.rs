//! What the stages count as the run goes (frames, ranges, targets, latencies, health) and the
//! status line printed from it. No paper equations.

use crate::health::{ClockCheck, ClockStepGuard, HealthKind, HealthLog, CLOCK_HOLD_S};
use crhf_clock::SharedClock;
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::{Arc, Mutex};
use std::time::Duration;

use super::StatusSink;

/// The run's counters, shared by every stage.
#[derive(Default)]
pub(super) struct Stats {
    pub(super) captured: AtomicU64,
    pub(super) capture_errors: AtomicU64,
    pub(super) estimated: AtomicU64,
    pub(super) detected: AtomicU64,
    pub(super) crhf_valid: AtomicU64,
    pub(super) atda_valid: AtomicU64,
    pub(super) sent: AtomicU64,
    pub(super) suppressed: AtomicU64,
    pub(super) stale: AtomicU64,
    pub(super) at_stop: AtomicU64,
    pub(super) est_ns: AtomicU64,
    pub(super) tof_readings: [AtomicU64; 4],
    pub(super) tof_valid: [AtomicU64; 4],
    pub(super) tof_lost: [AtomicBool; 4],
    pub(super) feedback: AtomicU64,
    pub(super) latencies: Mutex<LatencyHistogram>,
    /// Frame arrival (the source handed it over) → on the wire: what the pipeline itself adds
    /// after the camera (a camera delivers a frame after its exposure and readout).
    pub(super) arrival_latencies: Mutex<LatencyHistogram>,
    /// Capture (the frame's stamp) → arrival: the camera's own delivery, before the pipeline.
    pub(super) delivery_latencies: Mutex<LatencyHistogram>,
    /// When each recent frame arrived (frame number → run-clock s), for `arrival_latencies`.
    pub(super) arrivals: Mutex<std::collections::BTreeMap<u64, f64>>,
    /// Detection time per frame (the detect stage, luma extraction included).
    pub(super) detect_times: Mutex<LatencyHistogram>,
    /// Estimator time per frame after detection (the fused solve, CRHF, ATDA, filters).
    pub(super) solve_times: Mutex<LatencyHistogram>,
    pub(super) max_sent_age: Mutex<f64>,
    pub(super) platform: Mutex<String>,
    pub(super) health: HealthLog,
    /// The online ToF latency: last estimate and its standard error, and what is applied (s).
    pub(super) tof_latency: Mutex<Option<(f64, f64, f64)>>,
    clock_guard: Mutex<Option<ClockStepGuard>>,
}

impl Stats {
    /// Check the run clock (`now_s`) for a step, logging the step and the end of its hold; true
    /// while targets are held.
    pub(super) fn clock_holding(&self, now_s: f64) -> bool {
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

    /// Frame `n`, captured at `capture_s`, arrived at `t_s` (frames older than 256 before it are
    /// forgotten).
    pub(super) fn arrived(&self, n: u64, t_s: f64, capture_s: f64) {
        lock(&self.delivery_latencies).add(t_s - capture_s);
        let mut a = lock(&self.arrivals);
        a.insert(n, t_s);
        while a.first_key_value().is_some_and(|(k, _)| *k + 256 < n) {
            a.pop_first();
        }
    }

    /// Count frame `n`'s target on the wire at `t_sent_s`, `age_s` after its capture.
    pub(super) fn count_sent(&self, n: u64, t_sent_s: f64, age_s: f64) {
        self.sent.fetch_add(1, Ordering::Relaxed);
        lock(&self.latencies).add(age_s);
        if let Some(a) = lock(&self.arrivals).remove(&n) {
            lock(&self.arrival_latencies).add((t_sent_s - a).max(0.0));
        }
        let mut mx = lock(&self.max_sent_age);
        *mx = mx.max(age_s);
    }
}

/// Lock, taking the data of a poisoned mutex as it is (a panicked stage must not stop the rest).
pub(super) fn lock<T>(m: &Mutex<T>) -> std::sync::MutexGuard<'_, T> {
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

/// The counters at the previous status line: time, frames captured and estimated, ToF readings
/// per sensor, platform feedback.
type StatusMark = (f64, u64, u64, [u64; 4], u64);

/// One status line: rates since `prev` (then moved to now), validity, ToF, platform, MAVLink.
fn status_line(stats: &Stats, clock: &SharedClock, prev: &mut StatusMark) -> String {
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

/// The status task: a line every `interval_s` to `on_status` (default: the log).
pub(super) fn spawn_status(
    stats: Arc<Stats>,
    clock: SharedClock,
    interval_s: f64,
    on_status: Option<StatusSink>,
) -> tokio::task::JoinHandle<()> {
    let every = Duration::from_secs_f64(interval_s);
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
}
