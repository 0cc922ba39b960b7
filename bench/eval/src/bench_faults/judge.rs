//! Judging a row: detection and recovery from the daemon's own health events, what the output
//! did, and, independently of the daemon, every `$LEGS` the controller received checked against
//! the geometry.

use super::FaultRow;
use crhf_daemon::mock_bench::PeerTarget;
use crhf_daemon::pipeline::{DaemonReport, HealthEvent, HealthKind};
use crhf_hw_mocks::stewart_mock::StewartMockStats;
use crhf_platform::stewart::{Actuator, Stewart};

/// What one row measured.
#[derive(Debug, Clone)]
pub struct RowResult {
    /// The row.
    pub row: FaultRow,
    /// Injection time (run clock, s).
    pub injected_s: f64,
    /// Injection → the daemon's first event for every source (s); `None`: not detected.
    pub detected_after_s: Option<f64>,
    /// What the output did between injection and recovery (the `output` events).
    pub output: String,
    /// End of the fault → the daemon's recovery event for every source (s); `None`: not recovered.
    pub recovered_after_s: Option<f64>,
    /// LANDING_TARGETs the peer judged stale or invalid (must be 0).
    pub bad_targets: u64,
    /// LANDING_TARGETs the peer received.
    pub targets: u64,
    /// The first stale or invalid one, if any.
    pub first_bad_target: Option<PeerTarget>,
    /// Valid targets the peer received after recovery (the feed continuing).
    pub targets_after_recovery: u64,
    /// `$LEGS` lines outside the stroke or the leg-speed limit, or after a `$STOP` with no `$HOME`
    /// (must be 0), with the first one described.
    pub bad_legs: (u64, Option<String>),
    /// `$LEGS` lines the controller received.
    pub legs: u64,
    /// Fault detected → `$STOP` written by the driver (s).
    pub stop_written_s: Option<f64>,
    /// Fault detected → `$STOP` received by the controller mock (s).
    pub stop_seen_s: Option<f64>,
    /// The daemon's report.
    pub report: DaemonReport,
}

impl RowResult {
    /// Everything the row must show: detected, recovered, the feed continuing, both counts zero,
    /// and `$STOP` on the wire where the fault calls for one.
    pub fn failures(&self) -> Vec<String> {
        let mut f = Vec::new();
        if self.detected_after_s.is_none() {
            f.push("not detected".to_string());
        }
        if self.recovered_after_s.is_none() {
            f.push("not recovered".to_string());
        }
        if self.targets_after_recovery == 0 {
            f.push("no valid target after recovery".to_string());
        }
        if self.bad_targets > 0 {
            let first = self.first_bad_target.map_or(String::new(), |t| {
                format!(
                    " (first: captured {:.3} s, age {:.1} ms, {:.1} cm off truth)",
                    t.t_capture_s,
                    t.age_s * 1e3,
                    t.error_m * 1e2
                )
            });
            f.push(format!(
                "{} stale/invalid targets sent{first}",
                self.bad_targets
            ));
        }
        if self.bad_legs.0 > 0 {
            f.push(format!(
                "{} legs outside limits ({})",
                self.bad_legs.0,
                self.bad_legs.1.as_deref().unwrap_or("")
            ));
        }
        if self.row.expects_stop && self.stop_seen_s.is_none() {
            f.push("no $STOP reached the controller".to_string());
        }
        f
    }
}

/// First event of `source` at or after `t` matching `pred`.
fn first_event<'a>(
    ev: &'a [HealthEvent],
    source: &str,
    t: f64,
    pred: impl Fn(HealthKind) -> bool,
) -> Option<&'a HealthEvent> {
    ev.iter()
        .find(|e| e.source == source && e.t_s >= t && pred(e.kind))
}

/// Detection and recovery of a row from the daemon's events: (detected after, recovered after).
/// Detected: every source's first non-recovered event at or after the injection, timed from it.
/// Recovered: every source's first recovered event after its last trouble event of the fault
/// (from the injection to the fault's end, or to the detection for an instantaneous fault; later
/// trouble is not the fault's), timed from the end of the fault; 0 when an intermittent fault's
/// last effect had already cleared before the fault ended. Events after `t_stop` (the run's own
/// shutdown) are ignored.
pub(super) fn detection(
    row: &FaultRow,
    ev: &[HealthEvent],
    injected_s: f64,
    t_stop: f64,
) -> (Option<f64>, Option<f64>) {
    // A millisecond of slack: the injection is stamped just after the mock was told.
    let t0 = injected_s - 1e-3;
    let t_end = injected_s + row.lasts_s;
    let mut det: Option<f64> = Some(0.0);
    let mut rec: Option<f64> = Some(0.0);
    for src in row.sources {
        let d = first_event(ev, src, t0, |k| k != HealthKind::Recovered);
        det = match (det, d) {
            (Some(a), Some(e)) => Some(a.max(e.t_s - injected_s)),
            _ => None,
        };
        let r = d.and_then(|d| {
            let window_end = t_end.max(d.t_s);
            let mine: Vec<&HealthEvent> = ev
                .iter()
                .filter(|e| e.source == *src && e.t_s >= t0 && e.t_s <= t_stop)
                .collect();
            let last = mine
                .iter()
                .rposition(|e| e.kind != HealthKind::Recovered && e.t_s <= window_end)?;
            mine[last + 1..]
                .iter()
                .find(|e| e.kind == HealthKind::Recovered)
                .copied()
        });
        rec = match (rec, r) {
            (Some(a), Some(e)) => Some(a.max((e.t_s - t_end).max(0.0))),
            _ => None,
        };
    }
    (det, if det.is_some() { rec } else { None })
}

/// The output events in `[from, to]`, summarised (`nominal` if there were none).
pub(super) fn output_summary(ev: &[HealthEvent], from: f64, to: f64) -> String {
    let mut seen: Vec<String> = Vec::new();
    for e in ev
        .iter()
        .filter(|e| e.source == "output" && e.t_s >= from && e.t_s <= to)
    {
        let what = match e.kind {
            HealthKind::Invalid => "invalid".to_string(),
            HealthKind::Recovered => continue,
            _ => e.detail.split(": ").nth(1).unwrap_or(&e.detail).to_string(),
        };
        if !seen.contains(&what) {
            seen.push(what);
        }
    }
    if seen.is_empty() {
        "nominal".into()
    } else {
        seen.join(", ")
    }
}

/// Check every `$LEGS` the controller received against the geometry, independently of the host:
/// each leg inside its stroke, leg speed between successive commands (by the controller's receive
/// times) within 1.1 × the actuator's limit, nothing between a `$STOP` and the next `$HOME`.
/// Returns (violations, the first described, `$LEGS` count).
pub(super) fn check_legs(
    stewart: &Stewart,
    stats: &StewartMockStats,
) -> (u64, Option<String>, u64) {
    let Actuator::Linear {
        min_mm,
        max_mm,
        max_speed_mm_s,
    } = stewart.config().actuator
    else {
        return (1, Some("not a linear actuator geometry".into()), 0);
    };
    let mut bad = 0u64;
    let mut first = None;
    let mut legs_n = 0u64;
    let mut stopped = false;
    let mut prev: Option<(f64, [f64; 6])> = None;
    // The host commands at 50 Hz: two lines closer than half a period are judged at half a period
    // (receive-time jitter is not speed).
    let min_dt = 0.5 / 50.0;
    for (i, body) in stats.received.iter().enumerate() {
        let t = stats.received_t_s.get(i).copied().unwrap_or(0.0);
        if body.starts_with("STOP,") {
            stopped = true;
            prev = None;
            continue;
        }
        if body.starts_with("HOME,") {
            stopped = false;
            prev = None;
            continue;
        }
        if !body.starts_with("LEGS,") {
            continue;
        }
        legs_n += 1;
        let f: Vec<&str> = body.split(',').collect();
        let mm: Vec<f64> = f.iter().skip(2).filter_map(|v| v.parse().ok()).collect();
        let mut why = None;
        if mm.len() != 6 || mm.iter().any(|v| !v.is_finite()) {
            why = Some(format!("line {i} {body:?}: not six lengths"));
        } else if stopped {
            why = Some(format!("line {i}: $LEGS after $STOP without $HOME"));
        } else if let Some(l) = mm.iter().find(|l| **l < min_mm || **l > max_mm) {
            why = Some(format!("line {i}: leg {l} mm outside [{min_mm}, {max_mm}]"));
        } else if let (Some((tp, lp)), Some(vmax)) = (prev, max_speed_mm_s) {
            let dt = (t - tp).max(min_dt);
            let v = mm
                .iter()
                .zip(&lp)
                .map(|(a, b)| ((a - b).abs() - 0.01).max(0.0) / dt)
                .fold(0.0, f64::max);
            if v > 1.1 * vmax {
                why = Some(format!("line {i}: leg speed {v:.0} mm/s over {vmax} mm/s"));
            }
        }
        if mm.len() == 6 {
            let mut a = [0.0; 6];
            a.copy_from_slice(&mm);
            // A re-send repeats the legs: the command's time is its first arrival.
            if prev.is_none_or(|(_, p)| p != a) {
                prev = Some((t, a));
            }
        }
        if let Some(w) = why {
            bad += 1;
            first.get_or_insert(w);
        }
    }
    (bad, first, legs_n)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::bench_faults::row;

    fn ev(t_s: f64, source: &str, kind: HealthKind) -> HealthEvent {
        HealthEvent {
            t_s,
            source: source.into(),
            kind,
            detail: String::new(),
        }
    }

    #[test]
    fn detection_and_recovery_from_events() {
        let r = row("tof-two-silent").unwrap();
        let inj = 2.5;
        let events = vec![
            ev(0.1, "tof1", HealthKind::Degraded), // start-up: before the injection
            ev(0.1, "tof1", HealthKind::Recovered),
            ev(2.7, "tof1", HealthKind::Degraded),
            ev(2.72, "tof3", HealthKind::Degraded),
            ev(4.01, "tof1", HealthKind::Recovered),
            ev(4.03, "tof3", HealthKind::Recovered),
            ev(5.5, "tof3", HealthKind::Degraded), // later trouble, not this fault's
        ];
        let (d, rec) = detection(r, &events, inj, 10.0);
        assert!((d.unwrap() - 0.22).abs() < 1e-9);
        // Recovery timed from the fault's end (2.5 + 1.5 = 4.0): the later of the two.
        assert!((rec.unwrap() - 0.03).abs() < 1e-9);
        // One source never reporting: not detected, so not recovered either.
        let (d, rec) = detection(r, &events[..3], inj, 10.0);
        assert_eq!((d, rec), (None, None));
        // A source with no recovery after its trouble: not recovered.
        let e2 = vec![events[2].clone(), events[3].clone(), events[5].clone()];
        assert!(detection(r, &e2, inj, 10.0).0.is_some());
        assert_eq!(detection(r, &e2, inj, 10.0).1, None);
    }

    fn stats(lines: &[(&str, f64)]) -> StewartMockStats {
        StewartMockStats {
            received: lines.iter().map(|l| l.0.to_string()).collect(),
            received_t_s: lines.iter().map(|l| l.1).collect(),
            ..Default::default()
        }
    }

    #[test]
    fn legs_checked_against_stroke_speed_and_stop() {
        let stewart = crhf_devices::probe::load_platform(None).unwrap();
        let Actuator::Linear {
            min_mm,
            max_mm,
            max_speed_mm_s,
        } = stewart.config().actuator
        else {
            panic!("linear")
        };
        let vmax = max_speed_mm_s.unwrap_or(f64::INFINITY);
        let mid = 0.5 * (min_mm + max_mm);
        let legs =
            |seq: u32, l: f64| format!("LEGS,{seq},{l:.2},{l:.2},{l:.2},{l:.2},{l:.2},{l:.2}");
        // 0.5 × the speed limit over 20 ms, a re-send 1 ms later (same legs): all fine.
        let step = 0.5 * vmax * 0.02;
        let ok = stats(&[
            (&legs(0, mid), 0.0),
            (&legs(1, mid + step), 0.02),
            (&legs(2, mid + step), 0.021),
            (&legs(3, mid + 2.0 * step), 0.04),
        ]);
        assert_eq!(check_legs(&stewart, &ok).0, 0);
        // Outside the stroke.
        let (n, why, count) = check_legs(&stewart, &stats(&[(&legs(0, max_mm + 1.0), 0.0)]));
        assert_eq!((n, count), (1, 1));
        assert!(why.unwrap().contains("outside"));
        // Three times the speed limit between two commands.
        let fast = stats(&[
            (&legs(0, mid), 0.0),
            (&legs(1, mid + 3.0 * vmax * 0.02), 0.02),
        ]);
        assert!(check_legs(&stewart, &fast).1.unwrap().contains("leg speed"));
        // After $STOP, before $HOME.
        let after = stats(&[
            (&legs(0, mid), 0.0),
            ("STOP,1", 0.01),
            (&legs(2, mid), 0.02),
            ("HOME,3", 0.03),
            (&legs(4, mid), 0.5),
        ]);
        let (n, why, _) = check_legs(&stewart, &after);
        assert_eq!(n, 1);
        assert!(why.unwrap().contains("after $STOP"));
    }
}
