//! TIMESYNC offset and round-trip estimator with outlier rejection (docs/mavlink.md, MAVLink TIMESYNC).
//! No paper equations: offset = t_remote − (t_send + t_recv)/2 over the fastest round trips.

use std::collections::VecDeque;

/// What became of one round-trip sample.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum SampleVerdict {
    /// Used for the estimate.
    Accepted,
    /// Round trip negative, non-finite or above the configured maximum.
    RejectedRtt,
    /// Round trip far slower than the recent ones (queued somewhere): its offset is unreliable.
    RejectedSlow,
    /// Offset far from the current estimate while the round trip was fine.
    RejectedOffset,
    /// Several offset jumps in a row: the remote clock stepped (reboot); estimate restarted.
    Reset,
}

#[derive(Debug, Clone, Copy)]
struct Sample {
    rtt_s: f64,
    offset_s: f64,
}

/// Running estimate of `remote clock − local clock` from TIMESYNC round trips.
#[derive(Debug, Clone)]
pub struct TimesyncEstimator {
    window: VecDeque<Sample>,
    capacity: usize,
    max_rtt_s: f64,
    consecutive_offset_rejects: u32,
    accepted: u64,
    rejected: u64,
    resets: u64,
}

/// Offset rejections in a row that mean the remote clock really jumped.
const RESET_AFTER: u32 = 5;
/// A sample this many times slower than the window's median is rejected.
const SLOW_FACTOR: f64 = 3.0;
/// Samples needed before "slow" and "offset" outlier tests apply.
const MIN_FOR_OUTLIERS: usize = 4;

impl TimesyncEstimator {
    /// An estimator over the last `capacity` accepted samples, rejecting RTT > `max_rtt_s`.
    pub fn new(capacity: usize, max_rtt_s: f64) -> Self {
        TimesyncEstimator {
            window: VecDeque::with_capacity(capacity.max(1)),
            capacity: capacity.max(1),
            max_rtt_s,
            consecutive_offset_rejects: 0,
            accepted: 0,
            rejected: 0,
            resets: 0,
        }
    }

    /// Add a round trip: our request left at `local_send_s`, the reply carried the remote's
    /// `remote_s` and arrived at `local_recv_s` (all seconds).
    pub fn add(&mut self, local_send_s: f64, remote_s: f64, local_recv_s: f64) -> SampleVerdict {
        let rtt = local_recv_s - local_send_s;
        if !rtt.is_finite() || !remote_s.is_finite() || rtt < 0.0 || rtt > self.max_rtt_s {
            self.rejected += 1;
            return SampleVerdict::RejectedRtt;
        }
        let offset = remote_s - 0.5 * (local_send_s + local_recv_s);
        if self.window.len() >= MIN_FOR_OUTLIERS {
            let med_rtt = median(self.window.iter().map(|s| s.rtt_s));
            // 1 ms floor: on loopback the median RTT is microseconds and jitter dominates.
            if rtt > SLOW_FACTOR * med_rtt.max(1e-3) {
                self.rejected += 1;
                return SampleVerdict::RejectedSlow;
            }
            let est = self.offset_s().unwrap_or(offset);
            // An honest sample lies within half its own round trip of the truth, and so does
            // the estimate: allow both plus 1 ms of clock granularity.
            let tolerance = 0.5 * (rtt + med_rtt) + 1e-3;
            if (offset - est).abs() > tolerance {
                self.consecutive_offset_rejects += 1;
                if self.consecutive_offset_rejects >= RESET_AFTER {
                    self.window.clear();
                    self.consecutive_offset_rejects = 0;
                    self.resets += 1;
                    self.push(Sample {
                        rtt_s: rtt,
                        offset_s: offset,
                    });
                    return SampleVerdict::Reset;
                }
                self.rejected += 1;
                return SampleVerdict::RejectedOffset;
            }
        }
        self.consecutive_offset_rejects = 0;
        self.push(Sample {
            rtt_s: rtt,
            offset_s: offset,
        });
        SampleVerdict::Accepted
    }

    fn push(&mut self, s: Sample) {
        if self.window.len() == self.capacity {
            self.window.pop_front();
        }
        self.window.push_back(s);
        self.accepted += 1;
    }

    /// `remote − local`, seconds: the median offset of the samples whose round trip is within
    /// 1.5× (plus 0.2 ms) of the fastest in the window. `None` before the first sample.
    pub fn offset_s(&self) -> Option<f64> {
        let min_rtt = self
            .window
            .iter()
            .map(|s| s.rtt_s)
            .fold(f64::INFINITY, f64::min);
        if !min_rtt.is_finite() {
            return None;
        }
        let limit = 1.5 * min_rtt + 2e-4;
        Some(median(
            self.window
                .iter()
                .filter(|s| s.rtt_s <= limit)
                .map(|s| s.offset_s),
        ))
    }

    /// Median round-trip time of the accepted samples, seconds.
    pub fn rtt_s(&self) -> Option<f64> {
        (!self.window.is_empty()).then(|| median(self.window.iter().map(|s| s.rtt_s)))
    }

    /// A remote-clock time expressed in our clock, when an offset is known.
    pub fn remote_to_local(&self, remote_s: f64) -> Option<f64> {
        self.offset_s().map(|o| remote_s - o)
    }

    /// Samples currently in the window (restarts at zero after a reset).
    pub fn window_len(&self) -> usize {
        self.window.len()
    }

    /// Samples accepted so far.
    pub fn accepted(&self) -> u64 {
        self.accepted
    }

    /// Samples rejected as outliers so far.
    pub fn rejected(&self) -> u64 {
        self.rejected
    }

    /// Times the estimate restarted after a remote clock step.
    pub fn resets(&self) -> u64 {
        self.resets
    }
}

fn median(it: impl Iterator<Item = f64>) -> f64 {
    let mut v: Vec<f64> = it.collect();
    if v.is_empty() {
        return f64::NAN;
    }
    v.sort_by(f64::total_cmp);
    let n = v.len();
    if n % 2 == 1 {
        v[n / 2]
    } else {
        0.5 * (v[n / 2 - 1] + v[n / 2])
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Remote clock = local + 1000.25 s; symmetric paths of `d` seconds each way.
    fn trip(e: &mut TimesyncEstimator, t: f64, up: f64, down: f64) -> SampleVerdict {
        let remote_at_arrival = t + up + 1000.25;
        e.add(t, remote_at_arrival, t + up + down)
    }

    #[test]
    fn symmetric_round_trips_give_the_exact_offset() {
        let mut e = TimesyncEstimator::new(16, 0.1);
        assert_eq!(e.offset_s(), None);
        for k in 0..10 {
            assert_eq!(
                trip(&mut e, k as f64, 0.002, 0.002),
                SampleVerdict::Accepted
            );
        }
        assert!((e.offset_s().unwrap() - 1000.25).abs() < 1e-9);
        assert!((e.rtt_s().unwrap() - 0.004).abs() < 1e-12);
        assert!((e.remote_to_local(1010.25).unwrap() - 10.0).abs() < 1e-9);
    }

    #[test]
    fn slow_asymmetric_trips_are_rejected_and_do_not_bias_the_estimate() {
        let mut e = TimesyncEstimator::new(16, 0.5);
        for k in 0..6 {
            trip(&mut e, k as f64, 0.001, 0.001);
        }
        // A reply queued 80 ms on the way back: offset would be 40 ms wrong.
        assert_eq!(trip(&mut e, 6.0, 0.001, 0.08), SampleVerdict::RejectedSlow);
        // Over the configured maximum.
        assert_eq!(trip(&mut e, 7.0, 0.3, 0.3), SampleVerdict::RejectedRtt);
        // Negative round trip (clock went backwards).
        assert_eq!(e.add(8.0, 1008.25, 7.9), SampleVerdict::RejectedRtt);
        assert!((e.offset_s().unwrap() - 1000.25).abs() < 1e-9);
        assert_eq!(e.rejected(), 3);
    }

    #[test]
    fn estimate_prefers_the_fastest_trips() {
        let mut e = TimesyncEstimator::new(16, 0.5);
        // Fast symmetric trips mixed with moderately slow asymmetric ones (within 3× median).
        for k in 0..12 {
            if k % 3 == 0 {
                trip(&mut e, k as f64, 0.001, 0.004);
            } else {
                trip(&mut e, k as f64, 0.001, 0.001);
            }
        }
        assert!((e.offset_s().unwrap() - 1000.25).abs() < 1e-9);
    }

    #[test]
    fn a_single_offset_jump_is_rejected_but_a_persistent_one_resets() {
        let mut e = TimesyncEstimator::new(16, 0.5);
        for k in 0..6 {
            trip(&mut e, k as f64, 0.001, 0.001);
        }
        // One sample with a 50 ms offset error at a normal RTT: rejected.
        assert_eq!(
            e.add(6.0, 6.001 + 1000.30, 6.002),
            SampleVerdict::RejectedOffset
        );
        assert!((e.offset_s().unwrap() - 1000.25).abs() < 1e-9);
        // The autopilot rebooted: its clock now reads local − 5 s, persistently.
        let verdicts: Vec<_> = (7..7 + RESET_AFTER)
            .map(|k| {
                let t = k as f64;
                e.add(t, t + 0.001 - 5.0, t + 0.002)
            })
            .collect();
        // The 50 ms outlier already counted as the first of the run of jumps.
        assert_eq!(verdicts[..3], [SampleVerdict::RejectedOffset; 3]);
        assert_eq!(verdicts[3], SampleVerdict::Reset);
        assert_eq!(verdicts[4], SampleVerdict::Accepted);
        assert_eq!(e.resets(), 1);
        assert!((e.offset_s().unwrap() + 5.0).abs() < 1e-9);
    }

    mod props {
        use super::*;
        use proptest::prelude::*;

        proptest! {
            #[test]
            fn estimate_is_within_half_the_fastest_round_trip(
                offset in -1e4..1e4f64,
                delays in prop::collection::vec((0.0..0.01f64, 0.0..0.01f64), 1..40),
            ) {
                let mut e = TimesyncEstimator::new(32, 0.1);
                for (k, (up, down)) in delays.iter().enumerate() {
                    let t = k as f64 * 0.1;
                    e.add(t, t + up + offset, t + up + down);
                }
                // Every sample errs by at most half its round trip; the estimate is a median
                // of the window's samples within 1.5x (+0.2 ms) of its fastest.
                let best = e.window.iter().map(|s| s.rtt_s).fold(f64::INFINITY, f64::min);
                let err = (e.offset_s().unwrap() - offset).abs();
                prop_assert!(err <= 0.5 * (1.5 * best + 2e-4) + 1e-9, "err {err}, best rtt {best}");
            }
        }
    }
}
