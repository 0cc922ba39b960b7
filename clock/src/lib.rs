//! The run clock every crate stamps with: monotonic seconds since the run's start
//! (docs/conventions.md, "Time"). No paper equations.
//!
//! [`Clock`] is the trait the devices, the daemon, the bridge and the mocks read; [`SharedClock`]
//! is how it is handed around. [`MonotonicClock`] is the real one (an `Instant` as zero, so every
//! clock built on one epoch reads the same time); [`MockClock`] moves only by hand (tests, dry
//! runs) or follows another clock with an offset that can be stepped (the fault matrix's clock
//! steps, docs/faults.md).
#![deny(missing_docs)]

use std::fmt;
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::Arc;
use std::time::Instant;

/// Seconds since the run's start; monotonic unless deliberately stepped ([`MockClock::step`]).
pub trait Clock: Send + Sync + fmt::Debug {
    /// Seconds since the run's start.
    fn now_s(&self) -> f64;
}

/// A shared handle to a clock: every holder reads the same time.
pub type SharedClock = Arc<dyn Clock>;

/// The real clock: `Instant` (CLOCK_MONOTONIC) elapsed since a chosen start.
#[derive(Debug, Clone, Copy)]
pub struct MonotonicClock {
    start: Instant,
}

impl MonotonicClock {
    /// A clock whose zero is now.
    pub fn new() -> Self {
        MonotonicClock {
            start: Instant::now(),
        }
    }

    /// A clock whose zero is `start` (the run's start, shared by the host and every mock).
    pub fn since(start: Instant) -> Self {
        MonotonicClock { start }
    }
}

impl Default for MonotonicClock {
    fn default() -> Self {
        Self::new()
    }
}

impl Clock for MonotonicClock {
    fn now_s(&self) -> f64 {
        self.start.elapsed().as_secs_f64()
    }
}

/// A clock moved by hand: frozen ([`MockClock::new`]) or following a base clock
/// ([`MockClock::following`]); it reads `base + offset`, and [`set`](MockClock::set),
/// [`advance`](MockClock::advance) and [`step`](MockClock::step) move the offset.
#[derive(Debug)]
pub struct MockClock {
    base: Option<SharedClock>,
    offset_bits: AtomicU64,
    steps: AtomicU64,
}

impl MockClock {
    /// A clock standing at `t_s` until moved.
    pub fn new(t_s: f64) -> Self {
        MockClock {
            base: None,
            offset_bits: AtomicU64::new(t_s.to_bits()),
            steps: AtomicU64::new(0),
        }
    }

    /// A clock reading `base` until moved (a run clock that can be stepped).
    pub fn following(base: SharedClock) -> Self {
        MockClock {
            base: Some(base),
            offset_bits: AtomicU64::new(0f64.to_bits()),
            steps: AtomicU64::new(0),
        }
    }

    fn base_s(&self) -> f64 {
        self.base.as_ref().map_or(0.0, |b| b.now_s())
    }

    fn add_offset(&self, dt_s: f64) {
        // The closure always returns Some, so the update cannot fail.
        let _ = self
            .offset_bits
            .fetch_update(Ordering::SeqCst, Ordering::SeqCst, |cur| {
                Some((f64::from_bits(cur) + dt_s).to_bits())
            });
    }

    /// Read `t_s` from now on.
    pub fn set(&self, t_s: f64) {
        let offset = t_s - self.base_s();
        self.offset_bits.store(offset.to_bits(), Ordering::SeqCst);
    }

    /// Move forward by `dt_s` (time passing, as a test wants it).
    pub fn advance(&self, dt_s: f64) {
        self.add_offset(dt_s);
    }

    /// Step the reading by `dt_s` seconds (negative: back) from now on, as an NTP step or a
    /// suspend would: counted in [`steps`](Self::steps) and logged as a warning.
    pub fn step(&self, dt_s: f64) {
        self.add_offset(dt_s);
        self.steps.fetch_add(1, Ordering::SeqCst);
        tracing::warn!(dt_s, offset_s = self.offset_s(), "run clock stepped");
    }

    /// The reading minus the base's, seconds: everything set, advanced and stepped so far.
    pub fn offset_s(&self) -> f64 {
        f64::from_bits(self.offset_bits.load(Ordering::SeqCst))
    }

    /// How many steps were applied.
    pub fn steps(&self) -> u64 {
        self.steps.load(Ordering::SeqCst)
    }
}

impl Default for MockClock {
    fn default() -> Self {
        Self::new(0.0)
    }
}

impl Clock for MockClock {
    fn now_s(&self) -> f64 {
        self.base_s() + self.offset_s()
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::time::Duration;

    #[test]
    fn monotonic_reads_never_go_back_and_track_elapsed_time() {
        let c = MonotonicClock::new();
        let mut last = c.now_s();
        assert!((0.0..0.5).contains(&last), "starts near zero: {last}");
        for _ in 0..1000 {
            let t = c.now_s();
            assert!(t >= last, "{t} after {last}");
            last = t;
        }
        std::thread::sleep(Duration::from_millis(20));
        assert!(c.now_s() - last >= 0.020, "20 ms of sleep show");
    }

    #[test]
    fn clocks_on_one_epoch_agree() {
        let epoch = Instant::now() - Duration::from_secs(3);
        let (a, b) = (MonotonicClock::since(epoch), MonotonicClock::since(epoch));
        let (ta, tb) = (a.now_s(), b.now_s());
        assert!(ta >= 3.0 && tb >= ta && tb - ta < 0.1, "{ta} {tb}");
    }

    #[test]
    fn mock_moves_only_by_hand() {
        let c = MockClock::new(10.0);
        assert_eq!(c.now_s(), 10.0);
        std::thread::sleep(Duration::from_millis(5));
        assert_eq!(c.now_s(), 10.0, "frozen between moves");
        c.advance(0.25);
        assert_eq!(c.now_s(), 10.25);
        c.set(2.0);
        assert_eq!(c.now_s(), 2.0);
        assert_eq!(c.steps(), 0, "set and advance are not steps");
        c.step(-0.5);
        assert_eq!((c.now_s(), c.steps()), (1.5, 1));
        assert_eq!(MockClock::default().now_s(), 0.0);
    }

    #[test]
    fn following_mock_steps_forward_and_back_over_its_base() {
        let base = Arc::new(MockClock::new(5.0));
        let c = MockClock::following(base.clone());
        assert_eq!(c.now_s(), 5.0);
        c.step(2.5);
        assert_eq!(c.now_s(), 7.5);
        base.advance(1.0);
        assert_eq!(c.now_s(), 8.5, "follows the base after a step");
        c.step(-4.0);
        assert_eq!(c.now_s(), 4.5, "steps back");
        assert_eq!((c.offset_s(), c.steps()), (-1.5, 2));
        c.set(100.0);
        base.advance(1.0);
        assert_eq!(c.now_s(), 101.0, "set keeps following the base");
    }

    #[test]
    fn following_a_monotonic_clock_keeps_running() {
        let c = MockClock::following(Arc::new(MonotonicClock::new()));
        c.step(0.5);
        let t0 = c.now_s();
        assert!(t0 >= 0.5);
        std::thread::sleep(Duration::from_millis(10));
        assert!(c.now_s() - t0 >= 0.010);
    }

    #[test]
    fn shared_handles_see_the_same_time() {
        let mock = Arc::new(MockClock::new(1.0));
        let a: SharedClock = mock.clone();
        let b = a.clone();
        mock.advance(0.5);
        assert_eq!((a.now_s(), b.now_s()), (1.5, 1.5));
        mock.step(-1.0);
        assert_eq!((a.now_s(), b.now_s()), (0.5, 0.5));
        // Steps across threads all land.
        let threads: Vec<_> = (0..4)
            .map(|_| {
                let m = mock.clone();
                std::thread::spawn(move || (0..100).for_each(|_| m.step(0.25)))
            })
            .collect();
        for t in threads {
            t.join().unwrap();
        }
        assert_eq!((b.now_s(), mock.steps()), (100.5, 401));
    }
}
