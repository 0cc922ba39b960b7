//! Every ToF sample around a frame, not just the two that bracket it: a robust local line fit per
//! sensor at the frame time, with the reading noise learned from the fit residuals. Beyond the paper.
//!
//! The sensors run at ~100 Hz against 20–30 Hz frames, so five or more readings fall within a
//! frame period. Fitting `d(τ) = a + b·τ` (τ = sample time − frame time) over a short window and
//! taking `a` averages their noise while following the deck's motion. Readings further than a
//! few σ from the fit are dropped (outliers); the σ of one reading is learned per sensor from
//! the residuals (with the fit's degrees of freedom) and floored at the quantisation noise
//! `q/√12`, where the quantum `q` is either configured or recognised from the values themselves
//! (all readings on a 1 mm or 1 cm grid). When a sensor reads the same quantised value over the
//! whole window (a still deck), its errors are one shared bias, so the estimate keeps the full
//! `q/√12` instead of dividing it by the number of samples.

use serde::{Deserialize, Serialize};
use std::collections::VecDeque;

/// Options of the range filter (the `[fused.range]` table).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct RangeFilterOptions {
    /// Readings up to this long before the frame are used (s).
    pub back_s: f64,
    /// Readings up to this long after the frame are used (s); 0 = strictly causal. The live
    /// daemon only sees readings that have arrived, so keep this within the detection time.
    pub forward_s: f64,
    /// When fewer than `min_samples` readings fall in the window, it grows back to this (s).
    pub max_back_s: f64,
    /// Readings wanted for a line fit.
    pub min_samples: usize,
    /// No reading within this of the frame time → the sensor is missing for the frame (s).
    pub max_gap_s: f64,
    /// Polynomial order of the local fit: 0 = mean, 1 = line, 2 = parabola.
    pub order: usize,
    /// Highest order when no reading lies after the frame time (causal alignment, or a sensor
    /// whose next reading is missing): the fit is then extrapolated to its window's end, where
    /// a parabola's noise is about twice a line's.
    pub end_order: usize,
    /// σ of one reading (m); `None` = learn it from the residuals.
    pub sigma_m: Option<f64>,
    /// Quantisation step (m); `None` = recognise it from the readings (1 cm, 5 mm, 2 mm, 1 mm…).
    pub quantum_m: Option<f64>,
    /// σ assumed before anything is learned (m).
    pub initial_sigma_m: f64,
    /// Floor of the learned σ (m).
    pub min_sigma_m: f64,
    /// Readings further than this many σ from the fit are outliers.
    pub outlier_sigmas: f64,
    /// Weight of a new residual estimate in the learned variance (0–1).
    pub learn_rate: f64,
}

impl Default for RangeFilterOptions {
    fn default() -> Self {
        Self {
            back_s: 0.06,
            forward_s: 0.012,
            max_back_s: 0.15,
            min_samples: 4,
            max_gap_s: 0.05,
            order: 2,
            end_order: 1,
            sigma_m: None,
            quantum_m: None,
            initial_sigma_m: 0.01,
            min_sigma_m: 0.000002,
            outlier_sigmas: 4.0,
            learn_rate: 0.03,
        }
    }
}

/// The filtered range of one sensor at a frame time.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct RangeEstimate {
    /// Range at the frame time (m).
    pub range_m: f64,
    /// σ of that range (m).
    pub sigma_m: f64,
    /// Rate of change (m/s; 0 from a mean or a single reading).
    pub rate_m_s: f64,
    /// Readings used.
    pub samples: usize,
    /// Readings rejected as outliers.
    pub rejected: usize,
}

/// Candidate quanta, coarsest first.
const QUANTA_M: [f64; 6] = [0.01, 0.005, 0.002, 0.001, 0.0005, 0.0001];
/// Readings that must agree before a quantum is believed.
const QUANTUM_EVIDENCE: u32 = 20;
/// Distinct values those readings must take: a constant reading lies on every grid and says
/// nothing about its quantum (a level deck at exactly 2.000 m is not a 1 cm sensor).
const QUANTUM_DISTINCT: usize = 3;
/// The quantum assumed while the readings cannot tell (the commonest ToF resolution).
const DEFAULT_QUANTUM_M: f64 = 0.001;

#[derive(Debug, Clone, Default)]
struct SensorState {
    /// (time, distance), sorted by time.
    samples: VecDeque<(f64, f64)>,
    /// Learned variance of one reading (m²).
    var: Option<f64>,
    /// Per candidate quantum: consecutive readings on its grid.
    on_grid: [u32; QUANTA_M.len()],
    /// Per candidate quantum: up to [`QUANTUM_DISTINCT`] distinct grid values among them.
    grid_values: [[Option<i64>; QUANTUM_DISTINCT]; QUANTA_M.len()],
    /// Fits that have contributed to `var`.
    fits: u32,
}

impl SensorState {
    fn quantum(&self) -> f64 {
        let mut on_some_grid = false;
        for (i, q) in QUANTA_M.iter().enumerate() {
            if self.on_grid[i] >= QUANTUM_EVIDENCE {
                on_some_grid = true;
                if self.grid_values[i].iter().all(Option::is_some) {
                    return *q;
                }
            }
        }
        // On a grid but constant so far: assume the common 1 mm rather than the coarsest grid
        // the constant happens to lie on. Off every grid: an unquantised sensor.
        if on_some_grid {
            DEFAULT_QUANTUM_M
        } else {
            0.0
        }
    }

    fn observe_grid(&mut self, d: f64) {
        for (i, q) in QUANTA_M.iter().enumerate() {
            let k = d / q;
            // Files print micrometres; allow for that rounding and for float noise.
            if (k - k.round()).abs() * q < 2e-7 {
                self.on_grid[i] = self.on_grid[i].saturating_add(1);
                let kr = k.round() as i64;
                let vals = &mut self.grid_values[i];
                if !vals.contains(&Some(kr)) {
                    if let Some(slot) = vals.iter_mut().find(|v| v.is_none()) {
                        *slot = Some(kr);
                    }
                }
            } else {
                self.on_grid[i] = 0;
                self.grid_values[i] = [None; QUANTUM_DISTINCT];
            }
        }
    }
}

/// Buffers every reading of every sensor and estimates each range at frame times.
#[derive(Debug, Clone)]
pub struct RangeFilter {
    /// Options.
    pub opts: RangeFilterOptions,
    sensors: Vec<SensorState>,
}

/// Readings closer in time than this count as one time for the fit's order (s).
const MIN_TIME_SEPARATION_S: f64 = 0.002;
/// No deck moves its range faster than this (m/s): bounds the fit's extrapolation.
const MAX_RANGE_RATE_M_S: f64 = 3.0;

/// Number of distinct sample times in `pts` (sorted by time), `sep` apart at least.
fn distinct_times(pts: &[(f64, f64)], sep: f64) -> usize {
    let mut t: Vec<f64> = pts.iter().map(|p| p.0).collect();
    t.sort_by(f64::total_cmp);
    let mut n = 0;
    let mut last = f64::NEG_INFINITY;
    for x in t {
        if x - last >= sep {
            n += 1;
            last = x;
        }
    }
    n
}

/// Solve the (order+1)-parameter weighted-free least squares of `d` on powers of `τ`; returns
/// the coefficients and the leverage of τ = 0 (the variance factor of the intercept).
fn poly_fit(pts: &[(f64, f64)], order: usize) -> Option<([f64; 3], f64)> {
    let p = order.min(2) + 1;
    if pts.len() < p {
        return None;
    }
    // Scale τ for conditioning.
    let scale = pts
        .iter()
        .map(|(t, _)| t.abs())
        .fold(0.0, f64::max)
        .max(1e-3);
    let mut a = nalgebra::Matrix3::<f64>::zeros();
    let mut b = nalgebra::Vector3::<f64>::zeros();
    for &(t, d) in pts {
        let x = t / scale;
        let row = nalgebra::Vector3::new(1.0, x, x * x);
        for i in 0..p {
            b[i] += row[i] * d;
            for j in 0..p {
                a[(i, j)] += row[i] * row[j];
            }
        }
    }
    for i in p..3 {
        a[(i, i)] = 1.0;
    }
    let inv = a.try_inverse()?;
    let c = inv * b;
    if !c.iter().all(|v| v.is_finite()) {
        return None;
    }
    Some(([c[0], c[1] / scale, c[2] / (scale * scale)], inv[(0, 0)]))
}

impl RangeFilter {
    /// A filter for `nsensors` sensors.
    pub fn new(nsensors: usize, opts: RangeFilterOptions) -> Self {
        Self {
            opts,
            sensors: vec![SensorState::default(); nsensors],
        }
    }

    /// Number of sensors.
    pub fn nsensors(&self) -> usize {
        self.sensors.len()
    }

    /// True when no reading has been pushed yet.
    pub fn is_empty(&self) -> bool {
        self.sensors.iter().all(|s| s.samples.is_empty())
    }

    /// Add a reading of sensor `idx` (0-based) captured at `t_s`; `None` (no reading) is ignored.
    /// Readings may arrive out of order.
    pub fn push(&mut self, idx: usize, t_s: f64, d_m: Option<f64>) {
        let (Some(s), Some(d)) = (self.sensors.get_mut(idx), d_m) else {
            return;
        };
        if !(t_s.is_finite() && d.is_finite() && d > 0.0) {
            return;
        }
        s.observe_grid(d);
        match s.samples.back() {
            Some(&(tl, _)) if tl > t_s => {
                let at = s.samples.partition_point(|&(t, _)| t <= t_s);
                s.samples.insert(at, (t_s, d));
            }
            _ => s.samples.push_back((t_s, d)),
        }
    }

    /// Drop readings that no frame at or after `t_s` can use (keeps live memory bounded).
    pub fn forget_before(&mut self, t_s: f64) {
        let keep = self
            .opts
            .max_back_s
            .max(self.opts.back_s)
            .max(self.opts.max_gap_s);
        for s in &mut self.sensors {
            while s.samples.front().is_some_and(|&(t, _)| t < t_s - keep) {
                s.samples.pop_front();
            }
        }
    }

    /// The quantum in force for sensor `idx` (configured or recognised; 0 = none seen).
    pub fn quantum_m(&self, idx: usize) -> f64 {
        self.opts
            .quantum_m
            .unwrap_or_else(|| self.sensors.get(idx).map_or(0.0, SensorState::quantum))
    }

    /// Whether sensor `idx`'s reading σ is configured or has been learned from at least one fit.
    pub fn sigma_known(&self, idx: usize) -> bool {
        self.opts.sigma_m.is_some() || self.sensors.get(idx).is_some_and(|s| s.var.is_some())
    }

    /// σ of one reading of sensor `idx` (configured, else learned, floored at `q/√12`).
    pub fn reading_sigma_m(&self, idx: usize) -> f64 {
        let q = self.quantum_m(idx);
        let learned = match (self.opts.sigma_m, self.sensors.get(idx).and_then(|s| s.var)) {
            (Some(s), _) => s,
            (None, Some(v)) => v.sqrt(),
            (None, None) => self.opts.initial_sigma_m,
        };
        learned.max(self.opts.min_sigma_m).max(q / 12f64.sqrt())
    }

    /// Estimate sensor `idx`'s range at `t_s` from the readings around it, learning the reading
    /// noise from the fit. `None` when no reading lies within `max_gap_s` of `t_s`.
    pub fn estimate(&mut self, idx: usize, t_s: f64) -> Option<RangeEstimate> {
        let o = self.opts;
        let sigma_read = self.reading_sigma_m(idx);
        let q = self.quantum_m(idx);
        let s = self.sensors.get_mut(idx)?;
        let lo = s.samples.partition_point(|&(t, _)| t < t_s - o.max_back_s);
        let hi = s.samples.partition_point(|&(t, _)| t <= t_s + o.forward_s);
        let all: Vec<(f64, f64)> = s
            .samples
            .range(lo..hi)
            .map(|&(t, d)| (t - t_s, d))
            .collect();
        let nearest = all
            .iter()
            .map(|(t, _)| t.abs())
            .fold(f64::INFINITY, f64::min);
        if nearest > o.max_gap_s {
            return None;
        }
        // The short window, grown back to `max_back_s` only if it holds too few readings.
        let mut pts: Vec<(f64, f64)> = all
            .iter()
            .copied()
            .filter(|(t, _)| *t >= -o.back_s)
            .collect();
        if pts.len() < o.min_samples {
            let extra = o.min_samples - pts.len();
            let older: Vec<(f64, f64)> = all
                .iter()
                .copied()
                .filter(|(t, _)| *t < -o.back_s)
                .collect();
            let from = older.len().saturating_sub(extra);
            let mut v = older[from..].to_vec();
            v.extend(pts);
            pts = v;
        }
        let n0 = pts.len();
        // Readings from a loaded host arrive in bursts sharing one timestamp: what fixes a slope
        // or a curvature is the number of distinct times, not of readings. A parabola through
        // two time clusters is singular and extrapolates anywhere.
        let distinct = distinct_times(&pts, MIN_TIME_SEPARATION_S);
        // Order drops until the fit keeps two spare readings to test residuals with.
        let ahead = pts.iter().any(|p| p.0 > 0.0);
        let max_order = if ahead {
            o.order
        } else {
            o.order.min(o.end_order)
        };
        let order = (0..=max_order.min(2))
            .rev()
            .find(|p| pts.len() >= p + 3 && distinct > *p + usize::from(*p > 0))
            .unwrap_or(0);
        if pts.len() == 1 || pts.len() < order + 1 {
            let (t, d) = pts
                .iter()
                .min_by(|a, b| a.0.abs().total_cmp(&b.0.abs()))
                .copied()?;
            let _ = t;
            return Some(RangeEstimate {
                range_m: d,
                sigma_m: sigma_read,
                rate_m_s: 0.0,
                samples: 1,
                rejected: 0,
            });
        }
        // Robust fit: drop the worst reading while it is further than k·σ from the line.
        // Outliers are judged against a line (a parabola would bend to an outlier at the window's
        // end); the estimate then comes from the full-order fit of the readings kept.
        let rej_order = order.min(1);
        let mut fit = poly_fit(&pts, rej_order)?;
        loop {
            let resid = |p: &(f64, f64), c: &[f64; 3]| p.1 - (c[0] + c[1] * p.0 + c[2] * p.0 * p.0);
            // σ for the test: the learned one, or the residual spread (MAD) before learning.
            let mut r: Vec<f64> = pts.iter().map(|p| resid(p, &fit.0).abs()).collect();
            let (iw, &rw) = r.iter().enumerate().max_by(|a, b| a.1.total_cmp(b.1))?;
            r.sort_by(f64::total_cmp);
            let mad = 1.4826 * r[r.len() / 2];
            let sig = if s.var.is_some() || o.sigma_m.is_some() {
                sigma_read
            } else {
                mad.max(sigma_read.min(o.initial_sigma_m))
                    .max(o.min_sigma_m)
            };
            let thresh = (o.outlier_sigmas * sig).max(q);
            if rw > thresh && pts.len() > order + 3 {
                pts.remove(iw);
                fit = poly_fit(&pts, rej_order)?;
            } else {
                break;
            }
        }
        let (c, lev) = if rej_order == order {
            fit
        } else {
            poly_fit(&pts, order)?
        };
        let n = pts.len();
        let dof = n as f64 - (order + 1) as f64;
        let ssr: f64 = pts
            .iter()
            .map(|p| (p.1 - (c[0] + c[1] * p.0 + c[2] * p.0 * p.0)).powi(2))
            .sum();
        if o.sigma_m.is_none() && dof >= 2.0 {
            let v = ssr / dof;
            // A plain mean over the first fits, then an exponential one: early frames neither
            // trust one lucky fit nor wait for a slow average to converge.
            s.fits = s.fits.saturating_add(1);
            let a = o.learn_rate.max(1.0 / s.fits as f64);
            s.var = Some(match s.var {
                Some(old) => old + a * (v - old),
                None => v,
            });
        }
        // σ of one reading as just learned (the first fit of a sensor sets it, so the very first
        // frames do not carry the initial guess).
        let sigma_now = self.reading_sigma_m(idx);
        let mut var = sigma_now.powi(2) * lev;
        // A still deck on a quantised sensor: every reading carries the same rounding error.
        let (dmin, dmax) = pts
            .iter()
            .fold((f64::INFINITY, f64::NEG_INFINITY), |(a, b), p| {
                (a.min(p.1), b.max(p.1))
            });
        if q > 0.0 && dmax - dmin <= q * 1.001 {
            var = var.max(q * q / 12.0);
        }
        // Never leave the readings' envelope by more than the deck can move in the gap to the
        // nearest reading: an ill-conditioned fit falls back to that reading.
        let gap = pts.iter().map(|p| p.0.abs()).fold(f64::INFINITY, f64::min);
        let slack = MAX_RANGE_RATE_M_S * gap + 4.0 * sigma_now + q;
        if !(c[0] >= dmin - slack && c[0] <= dmax + slack) || c[1].abs() > MAX_RANGE_RATE_M_S {
            let (_, d) = pts
                .iter()
                .min_by(|a, b| a.0.abs().total_cmp(&b.0.abs()))
                .copied()?;
            return Some(RangeEstimate {
                range_m: d,
                sigma_m: sigma_now.max(q / 12f64.sqrt()),
                rate_m_s: 0.0,
                samples: 1,
                rejected: n0 - 1,
            });
        }
        Some(RangeEstimate {
            range_m: c[0],
            sigma_m: var.sqrt(),
            rate_m_s: c[1],
            samples: n,
            rejected: n0 - n,
        })
    }

    /// Estimates of every sensor at `t_s`.
    pub fn estimate_all(&mut self, t_s: f64) -> Vec<Option<RangeEstimate>> {
        (0..self.sensors.len())
            .map(|i| self.estimate(i, t_s))
            .collect()
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::{Rng, SeedableRng};

    fn gauss(rng: &mut impl Rng) -> f64 {
        // Box–Muller.
        let u1: f64 = rng.gen_range(1e-12..1.0);
        let u2: f64 = rng.gen_range(0.0..1.0);
        (-2.0 * u1.ln()).sqrt() * (std::f64::consts::TAU * u2).cos()
    }

    /// A heaving deck: range = 1.2 + 0.15 sin(0.86 t).
    fn truth(t: f64) -> f64 {
        1.2 + 0.15 * (0.86 * t).sin()
    }

    #[test]
    fn bursts_sharing_one_timestamp_never_extrapolate_wildly() {
        // A loaded host delivers readings in bursts: several values of one sensor stamped with
        // the same instant, 40 ms apart (seen in a 10-minute daemon soak). The deck moves at
        // 5 cm/s; every estimate must stay within a few mm of the truth.
        let mut f = RangeFilter::new(1, RangeFilterOptions::default());
        let d = |t: f64| 1.2 + 0.05 * t;
        let mut worst: f64 = 0.0;
        for burst in 0..200 {
            let tb = 10.0 + burst as f64 * 0.04;
            for k in 0..4 {
                // Readings made 10 ms apart, all stamped at the burst's arrival time.
                let made = tb - 0.03 + 0.01 * k as f64;
                let v = (d(made) * 1000.0).round() / 1000.0;
                f.push(0, tb, Some(v));
            }
            if burst > 3 {
                let tf = tb - 0.02;
                if let Some(e) = f.estimate(0, tf) {
                    assert!(e.range_m.is_finite() && e.sigma_m.is_finite());
                    worst = worst.max((e.range_m - d(tf)).abs());
                }
            }
        }
        assert!(worst < 0.005, "worst error {worst} m");
    }

    #[test]
    fn averages_noise_while_following_motion_and_learns_sigma() {
        let mut rng = rand::rngs::StdRng::seed_from_u64(7);
        let mut f = RangeFilter::new(1, RangeFilterOptions::default());
        let sigma = 0.005;
        let (mut e_filt, mut e_raw, mut n) = (0.0, 0.0, 0);
        for k in 0..3000 {
            let t = 0.0037 + k as f64 * 0.01;
            f.push(0, t, Some(truth(t) + sigma * gauss(&mut rng)));
            // A frame every 5 readings, estimated once its forward window has arrived.
            if k % 5 == 4 && k > 20 {
                let tf = t - 0.02;
                let e = f.estimate(0, tf).unwrap();
                e_filt += (e.range_m - truth(tf)).powi(2);
                // The reading nearest the frame, as a two-point interpolation would roughly see.
                e_raw += sigma * sigma;
                n += 1;
            }
        }
        let rms = (e_filt / n as f64).sqrt();
        let raw = (e_raw / n as f64).sqrt();
        assert!(rms < 0.6 * raw, "filtered rms {rms} vs one reading {raw}");
        let learned = f.reading_sigma_m(0);
        assert!((learned - sigma).abs() < 0.2 * sigma, "learned σ {learned}");
        // The reported σ of an estimate is honest: close to the rms error.
        let e = f.estimate(0, 20.0).unwrap();
        assert!(
            e.sigma_m > 0.5 * rms && e.sigma_m < 2.0 * rms,
            "σ {} vs rms {rms}",
            e.sigma_m
        );
    }

    #[test]
    fn a_fit_ending_at_the_frame_is_a_line_with_less_noise_than_a_parabola() {
        // Causal alignment: each frame sees only the readings up to it. On the heaving deck
        // with σ 3 mm readings at 100 Hz, the line (end_order 1, the default) extrapolated to
        // the window's end errs less than the parabola (end_order 2) on the same readings.
        let rms = |end_order: usize| {
            let mut rng = rand::rngs::StdRng::seed_from_u64(11);
            let opts = RangeFilterOptions {
                end_order,
                ..Default::default()
            };
            let mut f = RangeFilter::new(1, opts);
            let (mut e2, mut n) = (0.0, 0);
            for k in 0..6000 {
                let t = 0.0037 + k as f64 * 0.01;
                f.push(0, t, Some(truth(t) + 0.003 * gauss(&mut rng)));
                if k % 3 == 2 && k > 20 {
                    // The frame 1 ms after the reading: nothing after it yet.
                    let tf = t + 0.001;
                    let e = f.estimate(0, tf).unwrap();
                    e2 += (e.range_m - truth(tf)).powi(2);
                    n += 1;
                }
            }
            (e2 / n as f64).sqrt()
        };
        let (line, parabola) = (rms(1), rms(2));
        println!("causal rms: line {line:.5} m, parabola {parabola:.5} m");
        assert!(line < 0.85 * parabola, "line {line} vs parabola {parabola}");
    }

    #[test]
    fn outliers_are_dropped() {
        let mut f = RangeFilter::new(1, RangeFilterOptions::default());
        for k in 0..200 {
            let t = k as f64 * 0.01;
            let d = if k % 17 == 3 { 7.5 } else { truth(t) };
            f.push(0, t, Some(d));
        }
        for k in 30..190 {
            let t = k as f64 * 0.01 + 0.005;
            let e = f.estimate(0, t).unwrap();
            assert!((e.range_m - truth(t)).abs() < 1e-4, "t {t}: {}", e.range_m);
        }
    }

    #[test]
    fn recognises_the_quantum_and_keeps_its_bias_on_a_still_deck() {
        let mut f = RangeFilter::new(2, RangeFilterOptions::default());
        for k in 0..100 {
            let t = k as f64 * 0.01;
            // mm output: moving for half a second, then still at 1.251 m.
            let d = if k < 50 {
                1.2 + k as f64 * 0.001
            } else {
                1.251
            };
            f.push(0, t, Some(d));
            f.push(1, t, Some((truth(t) * 100.0).round() / 100.0));
        }
        assert_eq!(f.quantum_m(0), 0.001);
        assert_eq!(f.quantum_m(1), 0.01);
        // Learning starts from the configured prior; a few frames later it has converged.
        for k in 0..5 {
            f.estimate(0, 0.6 + 0.05 * k as f64);
        }
        let e = f.estimate(0, 0.9).unwrap();
        assert!((e.range_m - 1.251).abs() < 1e-12);
        assert!(
            (e.sigma_m - 0.001 / 12f64.sqrt()).abs() < 1e-9,
            "σ {}",
            e.sigma_m
        );
        assert!(f.reading_sigma_m(1) >= 0.01 / 12f64.sqrt());
    }

    #[test]
    fn a_constant_reading_is_not_taken_for_a_coarse_sensor() {
        // A level deck at exactly 2.000 m on a mm sensor reads 2.000 for ever: that value lies on
        // the 1 cm grid too, but proves nothing about it. A cm sensor shows itself once it moves.
        let mut f = RangeFilter::new(2, RangeFilterOptions::default());
        for k in 0..200 {
            let t = k as f64 * 0.01;
            f.push(0, t, Some(2.0));
            f.push(
                1,
                t,
                Some(if k < 100 {
                    2.0
                } else {
                    2.0 + 0.01 * ((k - 100) / 10) as f64
                }),
            );
        }
        assert_eq!(f.quantum_m(0), 0.001);
        assert_eq!(f.quantum_m(1), 0.01);
    }

    #[test]
    fn gaps_make_a_sensor_missing_and_memory_stays_bounded() {
        let mut f = RangeFilter::new(1, RangeFilterOptions::default());
        f.push(0, 0.0, Some(1.0));
        f.push(0, 0.01, None);
        assert!(f.estimate(0, 0.2).is_none());
        let e = f.estimate(0, 0.02).unwrap();
        assert_eq!((e.range_m, e.samples), (1.0, 1));
        for k in 0..1000 {
            f.push(0, k as f64 * 0.01, Some(1.0));
        }
        f.forget_before(9.0);
        let kept = &f.sensors[0].samples;
        assert!(kept.front().unwrap().0 >= 9.0 - 0.15 - 1e-9 && kept.len() < 120);
        assert!(f.estimate(0, 9.5).is_some());
        assert!(f.estimate(3, 9.5).is_none());
    }
}
