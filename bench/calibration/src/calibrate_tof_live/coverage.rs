//! What the guided session has covered and whether the rig holds still: the distance range in
//! bins of `step_m` with `samples_per_bin` each, and each sensor's recent ranges and pad centroids.

use super::LiveCalibConfig;
use std::collections::VecDeque;

/// The coverage of the distance range: bins of `step_m`, `per_bin` samples needed in each.
#[derive(Debug, Clone)]
pub(crate) struct Coverage {
    near: f64,
    far: f64,
    step: f64,
    per_bin: usize,
    samples: Vec<f64>,
}

impl Coverage {
    /// Empty coverage for `cfg`.
    pub(crate) fn new(cfg: &LiveCalibConfig) -> Self {
        Coverage {
            near: cfg.range_m[0],
            far: cfg.range_m[1],
            step: cfg.step_m,
            per_bin: cfg.samples_per_bin,
            samples: Vec::new(),
        }
    }

    /// Number of bins.
    pub(crate) fn bins(&self) -> usize {
        (((self.far - self.near) / self.step) - 1e-9)
            .ceil()
            .max(1.0) as usize
    }

    /// The bin holding `d`, if it is in range.
    pub(crate) fn bin_of(&self, d: f64) -> Option<usize> {
        if !(d >= self.near && d <= self.far) {
            return None;
        }
        Some((((d - self.near) / self.step) as usize).min(self.bins() - 1))
    }

    /// Samples per bin.
    pub(crate) fn counts(&self) -> Vec<usize> {
        let mut c = vec![0; self.bins()];
        for &d in &self.samples {
            if let Some(b) = self.bin_of(d) {
                c[b] += 1;
            }
        }
        c
    }

    /// Every bin has its samples.
    pub(crate) fn complete(&self) -> bool {
        self.counts().iter().all(|&c| c >= self.per_bin)
    }

    /// The guided step between samples, metres.
    pub(crate) fn capture_step(&self) -> f64 {
        self.step / self.per_bin as f64
    }

    /// Samples taken.
    pub(crate) fn len(&self) -> usize {
        self.samples.len()
    }

    /// Samples needed in all.
    pub(crate) fn needed(&self) -> usize {
        self.bins() * self.per_bin
    }

    fn far_from_samples(&self, d: f64) -> bool {
        let min_gap = 0.5 * self.capture_step();
        self.samples.iter().all(|s| (s - d).abs() >= min_gap)
    }

    /// A sample at `d` would add coverage: in range, its bin not full, at least half a capture
    /// step from every earlier sample (the distances have moved).
    pub(crate) fn accepts(&self, d: f64) -> bool {
        match self.bin_of(d) {
            Some(b) => self.counts()[b] < self.per_bin && self.far_from_samples(d),
            None => false,
        }
    }

    /// Record a sample at `d`.
    pub(crate) fn add(&mut self, d: f64) {
        self.samples.push(d);
    }

    /// Where to go next from `current`: the nearest open slot (slot centres every capture step).
    pub(crate) fn next_target(&self, current: f64) -> Option<f64> {
        let cs = self.capture_step();
        let counts = self.counts();
        let n = self.bins() * self.per_bin;
        (0..n)
            .map(|j| (self.near + (j as f64 + 0.5) * cs).min(self.far))
            .filter(|&d| {
                self.bin_of(d).is_some_and(|b| counts[b] < self.per_bin) && self.far_from_samples(d)
            })
            .min_by(|a, b| (a - current).abs().total_cmp(&(b - current).abs()))
    }

    /// `[##::....] 0.30–2.00 m`: `#` a full bin, `:` a started one, `.` an empty one.
    pub(crate) fn bar(&self) -> String {
        let bar: String = self
            .counts()
            .iter()
            .map(|&c| {
                if c >= self.per_bin {
                    '#'
                } else if c > 0 {
                    ':'
                } else {
                    '.'
                }
            })
            .collect();
        format!("[{bar}] {:.2}–{:.2} m", self.near, self.far)
    }
}

/// Per-sensor recent history, for the stillness test.
#[derive(Debug, Default, Clone)]
pub(super) struct SensorHistory {
    /// (t, distance) of the recent readings; `None`: no valid reading.
    ranges: VecDeque<(f64, Option<f64>)>,
    /// (t, u, v) of the recent pad centroids, since the last miss.
    centroids: VecDeque<(f64, f64, f64)>,
}

/// Peak-to-peak of the values; infinite when there are none.
fn p2p(it: impl Iterator<Item = f64>) -> f64 {
    let (mut lo, mut hi) = (f64::INFINITY, f64::NEG_INFINITY);
    for v in it {
        lo = lo.min(v);
        hi = hi.max(v);
    }
    if hi >= lo {
        hi - lo
    } else {
        f64::INFINITY
    }
}

impl SensorHistory {
    /// Add a reading at `t` and forget those older than `window` s.
    pub(super) fn push_range(&mut self, t: f64, d: Option<f64>, window: f64) {
        self.ranges.push_back((t, d));
        while self.ranges.front().is_some_and(|r| r.0 < t - window) {
            self.ranges.pop_front();
        }
    }

    /// Add a centroid at `t` (a miss clears the history) and forget those older than `window` s.
    pub(super) fn push_centroid(&mut self, t: f64, c: Option<(f64, f64)>, window: f64) {
        match c {
            Some((u, v)) => self.centroids.push_back((t, u, v)),
            // A miss breaks stillness: the pad must be seen throughout the window.
            None => self.centroids.clear(),
        }
        while self.centroids.front().is_some_and(|r| r.0 < t - window) {
            self.centroids.pop_front();
        }
    }

    /// Still over the window ending at `t`: valid ranges and centroids spanning most of it,
    /// within the peak-to-peak limits.
    pub(super) fn still(&self, t: f64, cfg: &LiveCalibConfig) -> bool {
        let span = 0.8 * cfg.still_window_s;
        let ranges_ok = self.ranges.len() >= 3
            && self.ranges.iter().all(|r| r.1.is_some())
            && self.ranges.front().is_some_and(|r| t - r.0 >= span)
            && p2p(self.ranges.iter().filter_map(|r| r.1)) <= cfg.still_range_m;
        let pads_ok = self.centroids.len() >= 2
            && self.centroids.front().is_some_and(|c| t - c.0 >= span)
            && p2p(self.centroids.iter().map(|c| c.1)) <= cfg.still_px
            && p2p(self.centroids.iter().map(|c| c.2)) <= cfg.still_px;
        ranges_ok && pads_ok
    }

    /// The newest reading's distance, if it was valid.
    pub(super) fn latest_d(&self) -> Option<f64> {
        self.ranges.back().and_then(|r| r.1)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn cfg() -> LiveCalibConfig {
        LiveCalibConfig::default()
    }

    #[test]
    fn coverage_bins_targets_and_completion() {
        let mut c = Coverage::new(&cfg());
        assert_eq!(c.bins(), 17);
        assert_eq!(c.needed(), 34);
        assert_eq!(c.bar(), format!("[{}] 0.30–2.00 m", ".".repeat(17)));
        // From 0.52 m the nearest open slot is 0.525 m (slots every 5 cm from 0.325 m).
        let t = c.next_target(0.52).unwrap();
        assert!((t - 0.525).abs() < 1e-9, "{t}");
        assert!(c.accepts(0.52));
        c.add(0.52);
        assert!(!c.accepts(0.53), "too close to the last sample");
        assert!(c.accepts(0.56));
        assert!(c.bar().starts_with("[..:"), "{}", c.bar());
        let t = c.next_target(0.52).unwrap();
        assert!((t - 0.475).abs() < 1e-9 || (t - 0.575).abs() < 1e-9, "{t}");
        c.add(0.575);
        assert!(!c.accepts(0.59), "bin 0.5–0.6 is full");
        assert!(c.bar().starts_with("[..#"), "{}", c.bar());
        assert!(!c.accepts(0.29) && !c.accepts(2.01));
        // Filling every slot completes it, and then there is nowhere to go.
        let mut d = 0.325;
        while let Some(t) = c.next_target(d) {
            c.add(t);
            d = t;
        }
        assert!(c.complete(), "{}", c.bar());
        assert_eq!(c.bar(), format!("[{}] 0.30–2.00 m", "#".repeat(17)));
    }

    #[test]
    fn stillness_needs_the_whole_window_within_limits() {
        let cfg = cfg();
        let mut h = SensorHistory::default();
        for k in 0..40 {
            let t = k as f64 * 0.01;
            h.push_range(t, Some(1.0 + 0.001 * (k % 3) as f64), cfg.still_window_s);
            if k % 5 == 0 {
                h.push_centroid(
                    t,
                    Some((100.0, 200.0 + 0.1 * (k % 2) as f64)),
                    cfg.still_window_s,
                );
            }
        }
        assert!(h.still(0.39, &cfg));
        // A jump in range, a jump in centroid, a missed pad: not still.
        let mut j = h.clone();
        j.push_range(0.4, Some(1.05), cfg.still_window_s);
        assert!(!j.still(0.4, &cfg));
        let mut j = h.clone();
        j.push_centroid(0.4, Some((103.0, 200.0)), cfg.still_window_s);
        assert!(!j.still(0.4, &cfg));
        let mut j = h.clone();
        j.push_centroid(0.4, None, cfg.still_window_s);
        assert!(!j.still(0.4, &cfg));
        // Too short a history.
        let mut s = SensorHistory::default();
        s.push_range(0.0, Some(1.0), 0.3);
        s.push_range(0.05, Some(1.0), 0.3);
        s.push_range(0.1, Some(1.0), 0.3);
        s.push_centroid(0.0, Some((1.0, 1.0)), 0.3);
        s.push_centroid(0.1, Some((1.0, 1.0)), 0.3);
        assert!(!s.still(0.1, &cfg));
    }
}
