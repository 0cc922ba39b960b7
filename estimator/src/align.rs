//! Aligning asynchronous ToF readings to a frame's capture time (docs/run-directory.md): linear interpolation
//! between the valid readings around it, or the nearest within the window; none → sensor missing.

/// How a frame's ranges are chosen (`[estimator] alignment`, docs/daemon.md "Latency").
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Alignment {
    /// Accuracy first: interpolate between the readings around the capture time, so the
    /// estimate waits for every sensor's next reading and the range filter's look-ahead.
    #[default]
    Lookahead,
    /// Latency first: only readings stamped up to the capture time (what has arrived when
    /// detection ends), the range filter extrapolating them to it; no wait.
    Causal,
}

impl Alignment {
    /// How far past a frame's time its readings may lie, given the range filter's look-ahead.
    pub fn lead_s(self, forward_s: f64) -> f64 {
        match self {
            Alignment::Lookahead => forward_s.max(0.0),
            Alignment::Causal => 0.0,
        }
    }
}

/// Readings of all sensors, each sorted by time, queried at frame times.
#[derive(Debug, Clone, Default)]
pub struct RangeAligner {
    /// Per sensor: (time s, distance m) of valid readings, sorted by time.
    series: Vec<Vec<(f64, f64)>>,
    /// Largest gap between a frame and a reading that may be used (s).
    pub window_s: f64,
}

impl RangeAligner {
    /// An aligner for `nsensors` sensors with a window (s).
    pub fn new(nsensors: usize, window_s: f64) -> Self {
        Self {
            series: vec![Vec::new(); nsensors],
            window_s,
        }
    }

    /// Add a reading of sensor `idx` (0-based); `None` distances (no reading) are not stored.
    /// Readings may arrive out of order; they are kept sorted.
    pub fn push(&mut self, idx: usize, t_s: f64, d_m: Option<f64>) {
        let (Some(s), Some(d)) = (self.series.get_mut(idx), d_m) else {
            return;
        };
        if !t_s.is_finite() || !d.is_finite() {
            return;
        }
        match s.last() {
            Some(&(tl, _)) if tl > t_s => {
                let at = s.partition_point(|&(t, _)| t <= t_s);
                s.insert(at, (t_s, d));
            }
            _ => s.push((t_s, d)),
        }
    }

    /// Drop readings older than `t_s` minus the window (keeps live memory bounded).
    pub fn forget_before(&mut self, t_s: f64) {
        for s in &mut self.series {
            let cut = s.partition_point(|&(t, _)| t < t_s - self.window_s);
            // Keep one reading before the cut so interpolation still brackets.
            let cut = cut.saturating_sub(1);
            if cut > 0 {
                s.drain(..cut);
            }
        }
    }

    /// Number of sensors.
    pub fn nsensors(&self) -> usize {
        self.series.len()
    }

    /// The latest reading time of sensor `idx`.
    pub fn latest(&self, idx: usize) -> Option<f64> {
        self.series.get(idx).and_then(|s| s.last()).map(|r| r.0)
    }

    /// Range of sensor `idx` at `t_s`.
    pub fn at(&self, idx: usize, t_s: f64) -> Option<f64> {
        let s = self.series.get(idx)?;
        let i = s.partition_point(|&(t, _)| t <= t_s);
        let before = i.checked_sub(1).map(|k| s[k]);
        let after = s.get(i).copied();
        let w = self.window_s;
        match (before, after) {
            (Some((t0, d0)), Some((t1, d1))) if t_s - t0 <= w && t1 - t_s <= w => {
                if t1 > t0 {
                    Some(d0 + (d1 - d0) * (t_s - t0) / (t1 - t0))
                } else {
                    Some(d0)
                }
            }
            (Some((t0, d0)), after) => {
                let db = t_s - t0;
                match after {
                    Some((t1, d1)) if t1 - t_s < db && t1 - t_s <= w => Some(d1),
                    _ if db <= w => Some(d0),
                    _ => None,
                }
            }
            (None, Some((t1, d1))) if t1 - t_s <= w => Some(d1),
            _ => None,
        }
    }

    /// Ranges of every sensor at `t_s`.
    pub fn all_at(&self, t_s: f64) -> Vec<Option<f64>> {
        (0..self.series.len()).map(|i| self.at(i, t_s)).collect()
    }

    /// Range of sensor `idx` at `t_s` from readings stamped up to `t_s` only: the latest one
    /// within the window (readings after `t_s`, even if already stored, are not looked at).
    pub fn at_causal(&self, idx: usize, t_s: f64) -> Option<f64> {
        let s = self.series.get(idx)?;
        let i = s.partition_point(|&(t, _)| t <= t_s);
        let (t0, d0) = s.get(i.checked_sub(1)?).copied()?;
        (t_s - t0 <= self.window_s).then_some(d0)
    }

    /// Ranges of every sensor at `t_s` as `alignment` chooses them.
    pub fn frame_ranges(&self, t_s: f64, alignment: Alignment) -> Vec<Option<f64>> {
        match alignment {
            Alignment::Lookahead => self.all_at(t_s),
            Alignment::Causal => (0..self.series.len())
                .map(|i| self.at_causal(i, t_s))
                .collect(),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn interpolates_between_bracketing_readings() {
        let mut a = RangeAligner::new(2, 0.05);
        a.push(0, 0.00, Some(1.0));
        a.push(0, 0.01, Some(1.1));
        a.push(0, 0.02, None);
        assert!((a.at(0, 0.004).unwrap() - 1.04).abs() < 1e-12);
        // Past the last reading: nearest within the window.
        assert_eq!(a.at(0, 0.03), Some(1.1));
        assert_eq!(a.at(0, 0.07), None);
        assert_eq!(a.at(1, 0.0), None);
    }

    #[test]
    fn a_gap_longer_than_the_window_is_not_bridged() {
        let mut a = RangeAligner::new(1, 0.02);
        a.push(0, 0.0, Some(1.0));
        a.push(0, 0.1, Some(2.0));
        assert_eq!(a.at(0, 0.05), None);
        assert_eq!(a.at(0, 0.015), Some(1.0));
        assert_eq!(a.at(0, 0.09), Some(2.0));
    }

    #[test]
    fn out_of_order_readings_are_sorted_and_old_ones_forgotten() {
        let mut a = RangeAligner::new(1, 0.05);
        a.push(0, 0.02, Some(1.2));
        a.push(0, 0.00, Some(1.0));
        assert!((a.at(0, 0.01).unwrap() - 1.1).abs() < 1e-12);
        for k in 3..100 {
            a.push(0, k as f64 * 0.01, Some(1.0));
        }
        a.forget_before(0.9);
        assert!(a.series[0].len() < 20);
        assert!(a.at(0, 0.95).is_some());
    }
}
