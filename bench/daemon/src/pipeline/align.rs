//! The align stage: one task per ToF sensor (readings, health, a lost port reopened), one task
//! feeding every reading to the estimator crate's `RangeAligner` exactly as `crhf replay` feeds
//! ranges.csv, and the estimator's wait for a frame's ranges to be all in. No paper equations.

use super::stats::{lock, Stats};
use super::{q6, RecordTx};
use crate::health::HealthKind;
use crate::recorder::Record;
use crhf_clock::SharedClock;
use crhf_devices::{RangeReading, RangeSource, RangeStatus};
use crhf_estimator::align::{Alignment, RangeAligner};
use crhf_runs::rundir::RangeRow;
use std::sync::atomic::Ordering;
use std::sync::{Arc, Mutex};
use std::time::Duration;
use tokio::sync::watch;
use tokio::task::JoinHandle;

/// How long past the alignment window a frame waits for a sensor whose reader has not said it
/// has nothing older (a hung reader task) before it is estimated without that sensor (s).
pub(super) const HUNG_READER_S: f64 = 0.15;

/// A ToF reader that has had no reading for this long says so, moving its sensor's mark.
const HEARD_TICK: Duration = Duration::from_millis(5);

/// A raw reading for the fused method's range filter: sensor index, time, distance.
pub(super) type RawReading = (usize, f64, Option<f64>);

/// The aligner plus what is needed to know when a frame's ranges are all in.
pub(super) struct AlignState {
    pub(super) aligner: RangeAligner,
    /// Raw readings not yet given to the fused method's range filter.
    pub(super) raw: Vec<RawReading>,
    /// How far past a frame's time the range filter looks (s).
    pub(super) lead_s: f64,
    pub(super) last_valid: Vec<f64>,
    /// Per sensor, the (aligned) time up to which everything it will ever deliver is in: its
    /// latest reading's stamp, or later when its reader has waited since with nothing to read.
    pub(super) last_any: Vec<f64>,
    pub(super) dead: Vec<bool>,
    /// Look-ahead (wait for the readings around a frame) or causal (take what has arrived).
    pub(super) alignment: Alignment,
    /// The ToF latency taken off every reading's arrival stamp (s; `super::latency`).
    pub(super) shift_s: f64,
    /// Valid readings as they arrived (stamp, distance) per sensor, for the latency estimate.
    arrived: Vec<std::collections::VecDeque<(f64, f64)>>,
}

/// The aligner shared by the range task (writer) and the estimator (reader).
pub(super) type SharedAlign = Arc<Mutex<AlignState>>;

impl AlignState {
    /// An aligner for `nsens` sensors over `window_s`, the range filter looking `lead_s` ahead;
    /// sensors numbered in `present` (1-based) are live, the others count as lost from the start.
    pub(super) fn new(nsens: usize, window_s: f64, lead_s: f64, present: &[u8]) -> Self {
        let mut dead = vec![true; nsens];
        for s in present {
            if let Some(d) = dead.get_mut((*s as usize).wrapping_sub(1)) {
                *d = false;
            }
        }
        AlignState {
            aligner: RangeAligner::new(nsens, window_s),
            raw: Vec::new(),
            lead_s: lead_s.max(0.0),
            last_valid: vec![f64::NEG_INFINITY; nsens],
            last_any: vec![f64::NEG_INFINITY; nsens],
            dead,
            alignment: Alignment::Lookahead,
            shift_s: 0.0,
            arrived: vec![std::collections::VecDeque::new(); nsens],
        }
    }

    /// Each sensor's valid readings since `since_s`, at their arrival stamps, in time order.
    pub(super) fn arrivals(&self, since_s: f64) -> Vec<Vec<(f64, f64)>> {
        self.arrived
            .iter()
            .map(|q| q.iter().filter(|r| r.0 >= since_s).copied().collect())
            .collect()
    }

    /// The same with `alignment`; causal alignment looks no reading past a frame's time.
    pub(super) fn with_alignment(mut self, alignment: Alignment) -> Self {
        self.lead_s = alignment.lead_s(self.lead_s);
        self.alignment = alignment;
        self
    }

    /// Every reading that `RangeAligner::at(t)` or the range filter (up to t + lead) can use has
    /// arrived, or cannot arrive any more. Decided on the readers' marks, not on the wall clock
    /// (save a hung reader, after `HUNG_READER_S`): a reader starved of CPU holds the frame until
    /// its readings are in, so `crhf replay` sees the same readings as the live estimate did.
    pub(super) fn ready(&self, t: f64, now: f64) -> bool {
        if self.alignment == Alignment::Causal {
            // Every reading stamped up to t arrived before the frame was even detected.
            return true;
        }
        let w = self.aligner.window_s;
        let lead = self.lead_s;
        if now > t + w.max(lead) + HUNG_READER_S {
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
    pub(super) fn take_raw(&mut self, horizon: f64) -> Vec<RawReading> {
        let mut out: Vec<RawReading> = Vec::new();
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

    /// Take one reading stamped `t` at arrival (rounded as ranges.csv holds it): kept as it
    /// arrived for the latency estimate, and aligned at `t` less the latency now applied.
    fn push(&mut self, idx: usize, t_arrival: f64, d: Option<f64>) {
        if let (Some(q), Some(v)) = (self.arrived.get_mut(idx), d) {
            q.push_back((t_arrival, v));
            while q
                .front()
                .is_some_and(|f| f.0 < t_arrival - super::latency::WINDOW_S - 1.0)
            {
                q.pop_front();
            }
        }
        let t = self.aligned(t_arrival);
        self.aligner.push(idx, t, d);
        self.raw.push((idx, t, d));
        self.last_any[idx] = self.last_any[idx].max(t);
        if d.is_some() {
            self.last_valid[idx] = self.last_valid[idx].max(t);
        }
    }

    /// An arrival stamp less the latency now applied (rounded as ranges.csv holds stamps).
    fn aligned(&self, t_arrival: f64) -> f64 {
        if self.shift_s == 0.0 {
            t_arrival
        } else {
            super::q6(t_arrival - self.shift_s)
        }
    }

    /// Sensor `idx`'s reader has waited up to `t_arrival` (its clock) with nothing to read:
    /// every reading still to come is stamped later (`RangeSource`'s contract).
    fn heard(&mut self, idx: usize, t_arrival: f64) {
        let t = self.aligned(t_arrival);
        if let Some(m) = self.last_any.get_mut(idx) {
            *m = m.max(t);
        }
    }
}

/// Wait until frame time `t`'s ranges are all in (or cannot come), then take them: the aligned
/// range per sensor and the raw readings up to t + lead for the range filter.
pub(super) fn ranges_for_frame(
    align: &SharedAlign,
    t: f64,
    clock: &SharedClock,
) -> (Vec<Option<f64>>, Vec<RawReading>) {
    while !lock(align).ready(t, clock.now_s()) {
        std::thread::sleep(Duration::from_millis(1));
    }
    let mut a = lock(align);
    let lead = a.lead_s;
    (a.aligner.frame_ranges(t, a.alignment), a.take_raw(t + lead))
}

/// What a ToF task tells the range task.
enum RangeMsg {
    Reading(RangeReading),
    /// The sensor's reader has had nothing to read up to this time (its clock, s).
    Heard(u8, f64),
    Lost(u8),
    Back(u8),
}

/// First and longest pause between attempts to reopen a lost ToF port.
const REOPEN_BACKOFF: (Duration, Duration) =
    (Duration::from_millis(50), Duration::from_millis(250));

/// The running align stage: one task per sensor and the range task.
pub(super) struct RangeTasks {
    sensors: Vec<JoinHandle<()>>,
    aligner: JoinHandle<()>,
}

impl RangeTasks {
    /// Wait for every sensor task (stopped by their stop watch), then the range task.
    pub(super) async fn join(self) {
        for t in self.sensors {
            let _ = t.await;
        }
        let _ = self.aligner.await;
    }
}

/// Start the align stage: a task per sensor in `tof`, stopped by `stop`, feeding `align`.
pub(super) fn spawn(
    tof: Vec<(u8, Box<dyn RangeSource>)>,
    align: SharedAlign,
    stop: watch::Receiver<bool>,
    stats: Arc<Stats>,
    clock: SharedClock,
    rec: RecordTx,
) -> RangeTasks {
    let nsens = lock(&align).dead.len();
    let (rtx, rrx) = tokio::sync::mpsc::unbounded_channel::<RangeMsg>();
    let mut sensors = Vec::new();
    for (sensor, src) in tof {
        let (rtx, stop) = (rtx.clone(), stop.clone());
        let (stats, clock) = (stats.clone(), clock.clone());
        sensors.push(tokio::spawn(tof_task(sensor, src, rtx, stop, stats, clock)));
    }
    drop(rtx);
    let aligner = tokio::spawn(range_task(rrx, align, nsens, stats, rec));
    RangeTasks { sensors, aligner }
}

/// Every reading into the aligner (and ranges.csv); lost and returning sensors marked.
async fn range_task(
    mut rrx: tokio::sync::mpsc::UnboundedReceiver<RangeMsg>,
    align: SharedAlign,
    nsens: usize,
    stats: Arc<Stats>,
    rec: RecordTx,
) {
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
                    // Frames prune the aligner as they go; with the camera gone, bound it here
                    // (only readings far older than any frame still to come).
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
                lock(&align).push(idx, t, d);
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
            RangeMsg::Heard(s, t) => {
                let idx = (s as usize).wrapping_sub(1);
                lock(&align).heard(idx, q6(t));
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
}

/// Bytes a ToF driver may drop before its first frame without a health event: the partial
/// frame a port opened mid-stream joins (a Benewake frame is 9 bytes, an ASCII line ≤ 16).
const JOIN_SLACK: u64 = 16;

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
    // Until the first frame: a port opened mid-stream drops the partial frame it joined.
    let mut joined = false;
    loop {
        let r = tokio::select! {
            biased;
            _ = stop.changed() => return,
            r = tokio::time::timeout(HEARD_TICK, src.next_reading()) => r,
        };
        let Ok(r) = r else {
            // Nothing to read for a tick (the read is cancel-safe): say how far we have heard.
            if rtx.send(RangeMsg::Heard(sensor, clock.now_s())).is_err() {
                return;
            }
            continue;
        };
        match r {
            Ok(r) => {
                let n = src.resync_count().unwrap_or(0);
                if n > resync && !joined && n - resync <= JOIN_SLACK {
                    // The tail of a frame sent before the port opened: counted, not a fault.
                    tracing::debug!(
                        "{name}: joined the stream mid-frame, {} bytes skipped",
                        n - resync
                    );
                    resync = n;
                }
                joined = true;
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
                let Some((reopened, tries)) = reopen(sensor, src, &mut stop).await else {
                    return;
                };
                src = reopened;
                resync = src.resync_count().unwrap_or(0);
                joined = false;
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

/// Reopen a lost sensor's port with exponential backoff: the new source and the attempts it
/// took; `None` when it cannot be reopened or the stage is stopping.
async fn reopen(
    sensor: u8,
    src: Box<dyn RangeSource>,
    stop: &mut watch::Receiver<bool>,
) -> Option<(Box<dyn RangeSource>, u32)> {
    // A source that cannot be reopened says so at once (the attempt itself is dropped unpolled).
    drop(src.reopen()?);
    let mut wait = REOPEN_BACKOFF.0;
    let mut tries = 0u32;
    loop {
        tokio::select! {
            biased;
            _ = stop.changed() => return None,
            _ = tokio::time::sleep(wait) => {}
        }
        tries += 1;
        let attempt = src.reopen()?;
        match attempt.await {
            Ok(s) => return Some((s, tries)),
            Err(e) => {
                if tries == 1 || tries.is_multiple_of(20) {
                    tracing::debug!("ToF sensor {sensor}: reopen attempt {tries}: {e}");
                }
                wait = (wait * 2).min(REOPEN_BACKOFF.1);
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A sensor that delivers scripted readings, each with the resync count after it, then
    /// nothing.
    struct Scripted {
        script: std::collections::VecDeque<(u64, RangeStatus)>,
        resync: u64,
    }

    impl RangeSource for Scripted {
        fn device(&self) -> &str {
            "scripted"
        }
        fn next_reading(
            &mut self,
        ) -> futures::future::BoxFuture<'_, Result<RangeReading, crhf_devices::DeviceError>>
        {
            Box::pin(async move {
                let Some((resync, status)) = self.script.pop_front() else {
                    return std::future::pending().await;
                };
                self.resync = resync;
                Ok(RangeReading {
                    t_s: 0.0,
                    sensor: 1,
                    distance_m: (status == RangeStatus::Valid).then_some(1.0),
                    strength: None,
                    status,
                })
            })
        }
        fn resync_count(&self) -> Option<u64> {
            Some(self.resync)
        }
    }

    /// The health events of tof1 over `script`.
    fn resync_events(script: &[(u64, RangeStatus)]) -> Vec<String> {
        let rt = tokio::runtime::Builder::new_current_thread()
            .enable_all()
            .build()
            .unwrap();
        let stats = Arc::new(Stats::default());
        let clock: SharedClock = Arc::new(crhf_clock::MockClock::new(0.0));
        let src = Box::new(Scripted {
            script: script.iter().copied().collect(),
            resync: 0,
        });
        let (rtx, mut rrx) = tokio::sync::mpsc::unbounded_channel();
        let (stop_tx, stop) = watch::channel(false);
        let st = stats.clone();
        rt.block_on(async move {
            let task = tokio::spawn(tof_task(1, src, rtx, stop, st, clock));
            let mut readings = 0;
            while readings < script.len() {
                if let Some(RangeMsg::Reading(..)) = rrx.recv().await {
                    readings += 1;
                }
            }
            let _ = stop_tx.send(true);
            let _ = task.await;
        });
        stats
            .health
            .events()
            .iter()
            .map(|e| format!("{} {}: {}", e.source, e.kind.name(), e.detail))
            .collect()
    }

    #[test]
    fn joining_a_stream_mid_frame_is_counted_not_a_fault_garbage_later_is() {
        use RangeStatus::Valid;
        // The tail of a frame before the first: no event.
        assert_eq!(
            resync_events(&[(8, Valid), (8, Valid)]),
            Vec::<String>::new()
        );
        // The same 8 bytes after a frame: degraded, then recovered.
        let later = resync_events(&[(0, Valid), (8, Valid), (8, Valid)]);
        assert!(
            later[0].contains("degraded: 8 bytes/frames dropped"),
            "{later:?}"
        );
        // More than a partial frame before the first (garbage on the line, a wrong baud rate)
        // is a fault even then.
        let garbage = resync_events(&[(200, Valid)]);
        assert!(
            garbage[0].contains("degraded: 200 bytes/frames dropped"),
            "{garbage:?}"
        );
    }

    fn state() -> AlignState {
        AlignState::new(2, 0.05, 0.012, &[1, 2])
    }

    #[test]
    fn causal_alignment_takes_only_readings_up_to_the_frame_at_once() {
        let mut a = state().with_alignment(Alignment::Causal);
        assert_eq!(a.lead_s, 0.0);
        a.push(0, 0.99, Some(1.0));
        a.push(0, 1.01, Some(2.0));
        a.push(1, 0.995, Some(3.0));
        // Ready with sensor 2's next reading still to come, and no look at 1.01.
        assert!(a.ready(1.0, 1.0));
        assert_eq!(
            a.aligner.frame_ranges(1.0, a.alignment),
            vec![Some(1.0), Some(3.0)]
        );
        let raw = a.take_raw(1.0 + a.lead_s);
        assert_eq!(raw, vec![(0, 0.99, Some(1.0)), (1, 0.995, Some(3.0))]);
        // Look-ahead interpolates with the later reading instead.
        assert_eq!(
            a.aligner.frame_ranges(1.0, Alignment::Lookahead)[0],
            Some(1.5)
        );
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
        // A lost sensor is not waited for; a hung reader only until the window and its bound.
        let b = AlignState::new(2, 0.05, 0.012, &[]);
        assert!(b.ready(t, 1.0));
        let c = state();
        assert!(!c.ready(t, 1.0 + 0.05 + HUNG_READER_S));
        assert!(c.ready(t, 1.0 + 0.051 + HUNG_READER_S));
    }

    #[test]
    fn a_silent_sensor_releases_the_frame_by_its_readers_mark_a_starved_one_holds_it() {
        let mut a = state();
        let t = 1.0;
        a.push(0, 1.02, Some(1.0));
        // Sensor 2 sends nothing, but its reader has waited past the window: nothing to wait for.
        a.heard(1, 1.03);
        assert!(
            !a.ready(t, 1.03),
            "heard only to 1.03, the window runs to 1.05"
        );
        a.heard(1, 1.0505);
        assert!(a.ready(t, 1.0505));
        // Sensor 2's reader starved: 100 ms on, its reading stamped 1.004 is still not in
        // and nothing says it has none, so the frame waits (the old wall-clock rule let go at
        // 1.08, and replay then used a reading the live estimate had not).
        let mut b = state();
        b.push(0, 1.02, Some(1.0));
        assert!(!b.ready(t, 1.1));
        b.push(1, 1.004, Some(2.0));
        assert!(!b.ready(t, 1.1), "1.004 is before the lead");
        b.heard(1, 1.013);
        assert!(b.ready(t, 1.1));
        // With a latency taken off the stamps, the mark moves by the same shift.
        let mut c = state();
        c.shift_s = 0.02;
        c.push(0, 1.04, Some(1.0));
        c.heard(1, 1.06);
        assert_eq!(c.last_any[1], 1.04);
        assert!(!c.ready(t, 1.1));
        c.heard(1, 1.0705);
        assert!(c.ready(t, 1.1));
    }

    #[test]
    fn sensors_missing_from_the_bench_count_as_lost() {
        let a = AlignState::new(4, 0.05, 0.0, &[1, 3, 9]);
        assert_eq!(a.dead, vec![false, true, false, true]);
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
    fn a_reading_moves_its_sensors_marks() {
        let mut a = state();
        a.push(0, 1.0, Some(1.5));
        a.push(0, 1.01, None);
        assert_eq!((a.last_valid[0], a.last_any[0]), (1.0, 1.01));
        assert_eq!(a.raw.len(), 2);
        assert_eq!(a.aligner.all_at(1.0)[0], Some(1.5));
    }
}
