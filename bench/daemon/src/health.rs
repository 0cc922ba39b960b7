//! The daemon's health: events (what degraded, was lost, went invalid, recovered, when) and the
//! small guards that raise them — featureless frames, tag corners off their track (a corrupt
//! image), run-clock steps, a silent autopilot. Used by the pipeline. No paper equations.

use crhf_clock::SharedClock;
use std::sync::Mutex;
use std::time::{Duration, Instant};

/// What kind of health change the daemon noticed.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum HealthKind {
    /// Still working, with less (a sensor silent, bytes dropped, a command re-sent, reduced output).
    Degraded,
    /// A device is gone (port closed, controller fault).
    Lost,
    /// The output is invalid (nothing sent).
    Invalid,
    /// Back to normal (or, for the platform, safe).
    Recovered,
}

impl HealthKind {
    /// Lower-case name, as logs and tables print it.
    pub fn name(self) -> &'static str {
        match self {
            HealthKind::Degraded => "degraded",
            HealthKind::Lost => "lost",
            HealthKind::Invalid => "invalid",
            HealthKind::Recovered => "recovered",
        }
    }
}

/// One health change, stamped on the run clock when the daemon itself noticed it.
#[derive(Debug, Clone, PartialEq)]
pub struct HealthEvent {
    /// Run time (s).
    pub t_s: f64,
    /// What changed: `tof1`..`tof4`, `camera`, `platform`, `output`.
    pub source: String,
    /// The change.
    pub kind: HealthKind,
    /// Human-readable detail.
    pub detail: String,
}

/// Where health events go while the run lasts (also logged).
#[derive(Debug, Default)]
pub struct HealthLog {
    events: Mutex<Vec<HealthEvent>>,
    /// Where each event is also sent as it happens (the live view's `/log`).
    tap: Mutex<Option<std::sync::mpsc::Sender<crate::recorder::Record>>>,
}

impl HealthLog {
    /// Record an event now.
    pub fn push(&self, clock: &SharedClock, source: &str, kind: HealthKind, detail: String) {
        self.push_at(clock.now_s(), source, kind, detail);
    }

    /// Record an event that happened at `t_s`.
    pub fn push_at(&self, t_s: f64, source: &str, kind: HealthKind, detail: String) {
        match kind {
            HealthKind::Recovered => tracing::info!("{source} {}: {detail}", kind.name()),
            _ => tracing::warn!("{source} {}: {detail}", kind.name()),
        }
        let e = HealthEvent {
            t_s,
            source: source.to_string(),
            kind,
            detail,
        };
        if let Some(tx) = &*self.tap.lock().unwrap_or_else(|p| p.into_inner()) {
            let _ = tx.send(crate::recorder::Record::Health(e.clone()));
        }
        let mut v = self.events.lock().unwrap_or_else(|p| p.into_inner());
        // Bounded: a flapping device must not grow memory in a long run.
        if v.len() < 100_000 {
            v.push(e);
        }
    }

    /// Send every event from now on to `tx` as well (the live view), until [`Self::untap`].
    pub fn tap(&self, tx: std::sync::mpsc::Sender<crate::recorder::Record>) {
        *self.tap.lock().unwrap_or_else(|p| p.into_inner()) = Some(tx);
    }

    /// Stop sending events to the tap (dropping its sender, so the channel can close).
    pub fn untap(&self) {
        self.tap.lock().unwrap_or_else(|p| p.into_inner()).take();
    }

    /// Everything so far, in the order recorded.
    pub fn events(&self) -> Vec<HealthEvent> {
        self.events
            .lock()
            .unwrap_or_else(|p| p.into_inner())
            .clone()
    }
}

/// A frame whose sampled luma spans less than this is featureless (black, saturated, lens cap).
pub(crate) const FLAT_SPAN: u8 = 6;

/// The mean luma of a featureless frame (a 64 × 64 sample spans under [`FLAT_SPAN`]); `None` for a
/// frame with content.
pub fn flat_frame(img: &crhf_estimator::Image) -> Option<u8> {
    if img.width == 0 || img.height == 0 {
        return Some(0);
    }
    if img.data.len() < img.format.row_bytes(img.width) * img.height as usize {
        return None; // malformed: the estimator reports it, not this check
    }
    let (sx, sy) = ((img.width / 64).max(1), (img.height / 64).max(1));
    let (mut lo, mut hi, mut sum, mut n) = (u8::MAX, 0u8, 0u64, 0u64);
    for y in (0..img.height).step_by(sy as usize) {
        for x in (0..img.width).step_by(sx as usize) {
            let l = img.luma(x, y);
            lo = lo.min(l);
            hi = hi.max(l);
            sum += l as u64;
            n += 1;
        }
    }
    (hi - lo < FLAT_SPAN).then(|| (sum / n.max(1)) as u8)
}

/// No frame for this long is a camera stall (health event), s.
pub(crate) const CAMERA_STALL_S: f64 = 0.25;

/// The largest relative acceleration between camera and tag believed (m/s²): a landing drone
/// over a deck stays well under half a g. Tag corners jumping beyond it came from a corrupt image (a
/// torn frame puts the previous exposure, shifted, under the tear).
pub(crate) const JUMP_ACCEL_M_S2: f64 = 3.0;
/// Corner noise and model slack allowed on top of the acceleration bound (px).
pub(crate) const JUMP_FLOOR_PX: f64 = 3.0;
/// A track older than this (s) is not extrapolated: the next detection starts a new one.
pub(crate) const JUMP_TRACK_S: f64 = 0.3;
/// After this many refusals in a row the track itself is presumed wrong and re-anchored.
pub(crate) const JUMP_MAX_REFUSED: u32 = 3;

/// What [`CornerGate::check`] decided.
#[derive(Debug, Clone, Copy, PartialEq)]
pub(crate) enum JumpVerdict {
    Accepted,
    Refused {
        off_px: f64,
        gate_px: f64,
    },
    /// Accepted as the start of a new track after this many refusals.
    Reanchored(u32),
}

/// Drops a detection whose corners jump off the constant-velocity extrapolation of the last two
/// accepted detections by more than [`JUMP_ACCEL_M_S2`] allows at the tag's image scale (plus
/// [`JUMP_FLOOR_PX`]), before the estimator (and its tracker) sees it.
#[derive(Debug, Default)]
pub(crate) struct CornerGate {
    track: Vec<(f64, [nalgebra::Point2<f64>; 4])>,
    refused: u32,
    /// The tag id the track follows.
    id: Option<u32>,
}

impl CornerGate {
    pub(crate) fn check(
        &mut self,
        t: f64,
        id: u32,
        c: &[nalgebra::Point2<f64>; 4],
        tag_size_m: f64,
    ) -> JumpVerdict {
        if self.id != Some(id) {
            self.track.clear();
            self.refused = 0;
            self.id = Some(id);
        }
        self.track
            .retain(|(ti, _)| t - ti <= JUMP_TRACK_S && *ti < t);
        let verdict = match self.track.as_slice() {
            [.., (ta, ca), (tb, cb)] => {
                let (span, dt) = (tb - ta, t - tb);
                let off_px = (0..4)
                    .map(|i| {
                        let pred = cb[i] + (cb[i] - ca[i]) * (dt / span);
                        (c[i] - pred).norm()
                    })
                    .fold(0.0, f64::max);
                // Pixels per metre at the tag: its mean edge in the image over its size.
                let edge_px = (0..4).map(|i| (c[(i + 1) % 4] - c[i]).norm()).sum::<f64>() / 4.0;
                let px_per_m = edge_px / tag_size_m.max(1e-6);
                let gate_px = JUMP_FLOOR_PX + 0.5 * JUMP_ACCEL_M_S2 * px_per_m * dt * (dt + span);
                if off_px <= gate_px {
                    JumpVerdict::Accepted
                } else if self.refused + 1 >= JUMP_MAX_REFUSED {
                    JumpVerdict::Reanchored(self.refused + 1)
                } else {
                    JumpVerdict::Refused { off_px, gate_px }
                }
            }
            _ => JumpVerdict::Accepted,
        };
        match verdict {
            JumpVerdict::Refused { .. } => self.refused += 1,
            JumpVerdict::Accepted => {
                self.refused = 0;
                self.track.push((t, *c));
                if self.track.len() > 2 {
                    self.track.remove(0);
                }
            }
            JumpVerdict::Reanchored(_) => {
                self.refused = 0;
                self.track = vec![(t, *c)];
            }
        }
        verdict
    }
}

/// Nothing from the autopilot for this long (s) is a lost link: it answers our 1 Hz TIMESYNC at
/// the least, and usually streams its attitude.
pub const LINK_LOST_S: f64 = 2.0;

/// Watches what the autopilot sends (TIMESYNC, attitude, position, as the bridge counts them).
#[derive(Debug, Default)]
pub(crate) struct LinkWatch {
    last: u64,
    last_change_s: f64,
    alive: bool,
    lost: bool,
}

impl LinkWatch {
    pub(crate) fn check(&mut self, now_s: f64, b: &crhf_bridge::BridgeStats, health: &HealthLog) {
        let n = b.timesync_answered
            + b.timesync_accepted
            + b.timesync_rejected
            + b.attitude_samples
            + b.position_samples;
        if n != self.last {
            self.last = n;
            self.last_change_s = now_s;
            if self.lost {
                health.push_at(
                    now_s,
                    "mavlink",
                    HealthKind::Recovered,
                    "the autopilot is heard again".into(),
                );
            }
            (self.alive, self.lost) = (true, false);
        } else if self.alive && now_s - self.last_change_s > LINK_LOST_S {
            health.push_at(
                now_s,
                "mavlink",
                HealthKind::Lost,
                format!("nothing from the autopilot for {LINK_LOST_S} s"),
            );
            (self.alive, self.lost) = (false, true);
        }
    }
}

/// A run-clock reading this far (s) from the monotonic timer's is a clock step.
pub(crate) const CLOCK_STEP_S: f64 = 0.02;
/// After a clock step no target goes out for this long (s): capture times on either side of the
/// step do not compare, and the autopilot's TIMESYNC mapping has to follow our new clock.
pub const CLOCK_HOLD_S: f64 = 1.0;

/// What [`ClockStepGuard::check`] found.
#[derive(Debug, Clone, Copy, PartialEq)]
pub(crate) enum ClockCheck {
    Steady,
    /// Stepped by this much (s); holding.
    Stepped(f64),
    /// The hold after a step just ended.
    Released,
}

/// Watches the run clock against the monotonic timer (what the run clock should be, give or take
/// a constant) and holds the output after a step.
pub(crate) struct ClockStepGuard {
    mono: Instant,
    offset_s: f64,
    pub(crate) hold_until: Option<Instant>,
}

impl ClockStepGuard {
    pub(crate) fn new(now_s: f64) -> Self {
        ClockStepGuard {
            mono: Instant::now(),
            offset_s: now_s,
            hold_until: None,
        }
    }

    pub(crate) fn check(&mut self, now_s: f64) -> ClockCheck {
        let off = now_s - self.mono.elapsed().as_secs_f64();
        let d = off - self.offset_s;
        if d.abs() > CLOCK_STEP_S {
            self.offset_s = off;
            self.hold_until = Some(Instant::now() + Duration::from_secs_f64(CLOCK_HOLD_S));
            return ClockCheck::Stepped(d);
        }
        match self.hold_until {
            Some(t) if Instant::now() >= t => {
                self.hold_until = None;
                ClockCheck::Released
            }
            _ => ClockCheck::Steady,
        }
    }

    pub(crate) fn holding(&self) -> bool {
        self.hold_until.is_some()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn square(cx: f64, cy: f64, half: f64) -> [nalgebra::Point2<f64>; 4] {
        [
            nalgebra::Point2::new(cx - half, cy + half),
            nalgebra::Point2::new(cx + half, cy + half),
            nalgebra::Point2::new(cx + half, cy - half),
            nalgebra::Point2::new(cx - half, cy - half),
        ]
    }

    #[test]
    fn corner_gate_follows_smooth_motion_and_drops_a_shifted_tag() {
        // A 0.1 m tag 100 px wide (1000 px/m) moving 0.2 m/s = 200 px/s right, 20 Hz.
        let mut g = CornerGate::default();
        let at = |k: u32| 256.0 + 200.0 * 0.05 * k as f64;
        for k in 0..5 {
            assert_eq!(
                g.check(0.05 * k as f64, 3, &square(at(k), 256.0, 50.0), 0.1),
                JumpVerdict::Accepted,
                "frame {k}"
            );
        }
        // Frame 5 torn: the previous exposure's tag shifted 32 px (1/16 of 512).
        let v = g.check(0.25, 3, &square(at(4) + 32.0, 256.0, 50.0), 0.1);
        let JumpVerdict::Refused { off_px, gate_px } = v else {
            panic!("{v:?}")
        };
        // 32 px shift less the 10 px the tag moved since; gate = 3 + 0.5·3·1000·0.05·0.1.
        assert!((off_px - 22.0).abs() < 1e-9, "{off_px}");
        assert!((gate_px - (3.0 + 0.5 * 3.0 * 1000.0 * 0.05 * 0.1)).abs() < 1e-9);
        // The next good frame is on the extrapolated track again.
        assert_eq!(
            g.check(0.30, 3, &square(at(6), 256.0, 50.0), 0.1),
            JumpVerdict::Accepted
        );
        // A real jump (a new track) is taken after three refusals.
        let far = |k: u32| square(at(6) + 200.0 + 10.0 * k as f64, 256.0, 50.0);
        assert!(matches!(
            g.check(0.35, 3, &far(0), 0.1),
            JumpVerdict::Refused { .. }
        ));
        assert!(matches!(
            g.check(0.40, 3, &far(1), 0.1),
            JumpVerdict::Refused { .. }
        ));
        assert_eq!(g.check(0.45, 3, &far(2), 0.1), JumpVerdict::Reanchored(3));
        // After a gap longer than the track is kept, anything starts a new track.
        assert_eq!(
            g.check(2.0, 3, &square(10.0, 10.0, 50.0), 0.1),
            JumpVerdict::Accepted
        );
        // Another tag of the pad (the main one placed from it) starts its own track at once.
        let other = square(400.0, 400.0, 20.0);
        assert_eq!(
            g.check(2.05, 3, &square(10.0, 10.0, 50.0), 0.1),
            JumpVerdict::Accepted
        );
        assert_eq!(g.check(2.10, 5, &other, 0.04), JumpVerdict::Accepted);
        assert_eq!(g.check(2.15, 5, &other, 0.04), JumpVerdict::Accepted);
        assert!(matches!(
            g.check(2.20, 5, &square(450.0, 400.0, 20.0), 0.04),
            JumpVerdict::Refused { .. }
        ));
    }

    #[test]
    fn clock_step_guard_holds_after_a_step_either_way() {
        let base = 100.0;
        let mut g = ClockStepGuard::new(base);
        let mono = Instant::now();
        let now = |off: f64| base + mono.elapsed().as_secs_f64() + off;
        assert_eq!(g.check(now(0.0)), ClockCheck::Steady);
        assert!(!g.holding());
        // Jitter well under the threshold is not a step.
        assert_eq!(g.check(now(0.005)), ClockCheck::Steady);
        let ClockCheck::Stepped(d) = g.check(now(0.5)) else {
            panic!("a +0.5 s step not seen")
        };
        assert!((d - 0.5).abs() < 0.01, "{d}");
        assert!(g.holding());
        // The new offset is the reference now: no second step, still holding.
        assert_eq!(g.check(now(0.5)), ClockCheck::Steady);
        assert!(g.holding());
        let ClockCheck::Stepped(d) = g.check(now(-0.5)) else {
            panic!("a -1 s step not seen")
        };
        assert!((d + 1.0).abs() < 0.01, "{d}");
        // Released once the hold has passed on the monotonic timer.
        g.hold_until = Some(Instant::now());
        assert_eq!(g.check(now(-0.5)), ClockCheck::Released);
        assert!(!g.holding());
    }

    #[test]
    fn link_watch_reports_a_silent_autopilot_only_once_heard() {
        let log = HealthLog::default();
        let mut w = LinkWatch::default();
        let mut b = crhf_bridge::BridgeStats::default();
        // Never heard (a peer that sends nothing): no event, however long.
        w.check(0.0, &b, &log);
        w.check(10.0, &b, &log);
        assert!(log.events().is_empty());
        b.attitude_samples = 1;
        w.check(10.1, &b, &log);
        w.check(10.1 + LINK_LOST_S - 0.01, &b, &log);
        assert!(log.events().is_empty());
        w.check(10.1 + LINK_LOST_S + 0.01, &b, &log);
        b.timesync_accepted = 1;
        w.check(13.0, &b, &log);
        let kinds: Vec<HealthKind> = log.events().iter().map(|e| e.kind).collect();
        assert_eq!(kinds, vec![HealthKind::Lost, HealthKind::Recovered]);
        assert!(log.events().iter().all(|e| e.source == "mavlink"));
    }

    #[test]
    fn featureless_frames_are_flat() {
        use crhf_estimator::{Image, PixelFormat};
        let img = |data: Vec<u8>| Image {
            width: 64,
            height: 64,
            format: PixelFormat::Gray8,
            data,
        };
        assert_eq!(flat_frame(&img(vec![0; 64 * 64])), Some(0));
        assert_eq!(flat_frame(&img(vec![255; 64 * 64])), Some(255));
        let mut tag = vec![200u8; 64 * 64];
        tag[32 * 64 + 32] = 10;
        assert_eq!(flat_frame(&img(tag)), None);
        // Malformed (short) buffers are the estimator's business, not a panic here.
        assert_eq!(flat_frame(&img(vec![0; 10])), None);
    }
}
