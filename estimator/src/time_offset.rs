//! ToF–camera time offset: how late the ToF readings are stamped relative to the camera frames
//! (docs/calibration.md, "ToF latency"). Pure math: series in, lag out.
//!
//! For every sensor, a reference series is what the camera alone predicts that sensor reads
//! (its beam intersected with the tag plane of each frame) and the measured series is the
//! sensor's readings as stamped. A reading stamped at `t + τ` that was measured at `t` agrees
//! best with the reference when the measured series is read at `t + τ`; the estimate is the lag
//! minimising the mean squared disagreement (a constant per-sensor offset removed, which absorbs
//! a rig that is not mounted as drawn), on a grid refined by a parabola through the three best
//! points. A run whose motion does not tell lags apart (a static deck, a constant-speed rise) has
//! no estimate.

use crate::pose::Pose;
use nalgebra::Vector3;

/// One sensor's two series, each `(t_s, value_m)` in time order.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct LagChannel {
    /// What the camera predicts at its frame times.
    pub reference: Vec<(f64, f64)>,
    /// The sensor's readings at their stamps.
    pub measured: Vec<(f64, f64)>,
}

/// Search options of [`estimate_lag`].
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct LagOptions {
    /// Lags searched: −max_lag_s ..= max_lag_s (s).
    pub max_lag_s: f64,
    /// Grid step (s).
    pub step_s: f64,
    /// Measured readings further apart than this are not interpolated between (s).
    pub max_gap_s: f64,
    /// Reference samples needed over all channels.
    pub min_samples: usize,
    /// Largest standard error of an estimate (s): a run whose motion does not pin the lag this
    /// well has no estimate.
    pub max_std_error_s: f64,
    /// Half-width of the parabola measuring the cost's curvature (s).
    pub curvature_span_s: f64,
}

impl Default for LagOptions {
    fn default() -> Self {
        Self {
            max_lag_s: 0.1,
            step_s: 0.001,
            max_gap_s: 0.05,
            min_samples: 40,
            max_std_error_s: 0.003,
            curvature_span_s: 0.02,
        }
    }
}

/// A time-offset estimate.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct LagEstimate {
    /// How late the measured series is stamped (s): measured(t + lag_s) ≈ reference(t).
    pub lag_s: f64,
    /// RMS disagreement at the estimate (m).
    pub rms_m: f64,
    /// Standard error of `lag_s` (s), from the cost's curvature and the residual at the estimate.
    pub std_error_s: f64,
    /// Reference samples used.
    pub samples: usize,
}

/// Linear interpolation of a time-ordered series at `t`, `None` outside it or across a gap.
fn interp(series: &[(f64, f64)], t: f64, max_gap_s: f64) -> Option<f64> {
    let i = series.partition_point(|p| p.0 <= t);
    if i == 0 || i == series.len() {
        return (i > 0 && series[i - 1].0 == t).then(|| series[i - 1].1);
    }
    let (a, b) = (series[i - 1], series[i]);
    if b.0 - a.0 > max_gap_s {
        return None;
    }
    let w = if b.0 > a.0 {
        (t - a.0) / (b.0 - a.0)
    } else {
        0.0
    };
    Some(a.1 + w * (b.1 - a.1))
}

/// Mean squared disagreement at `lag` over the reference samples usable at every lag searched.
fn cost(channels: &[LagChannel], usable: &[Vec<bool>], lag: f64, gap: f64) -> Option<(f64, usize)> {
    let mut sum = 0.0;
    let mut n = 0usize;
    for (c, ok) in channels.iter().zip(usable) {
        let res: Vec<f64> = c
            .reference
            .iter()
            .zip(ok)
            .filter(|(_, &u)| u)
            .filter_map(|(&(t, r), _)| interp(&c.measured, t + lag, gap).map(|m| m - r))
            .collect();
        if res.is_empty() {
            continue;
        }
        let mean = res.iter().sum::<f64>() / res.len() as f64;
        sum += res.iter().map(|e| (e - mean).powi(2)).sum::<f64>();
        n += res.len();
    }
    (n > 0).then(|| (sum / n as f64, n))
}

/// A series with its outliers removed (a Hampel filter): a sample further than
/// max(6 σ, `floor_m`) from the median of its ±3 neighbours (fewer at the ends) goes, σ being 1.4826 × the median of
/// those distances over the series. A ToF sensor's stray returns (a reading metres off) and a
/// misdetected frame would otherwise pull the least-squares lag anywhere in the search.
pub fn without_outliers(series: &[(f64, f64)], floor_m: f64) -> Vec<(f64, f64)> {
    let n = series.len();
    if n < 7 {
        return series.to_vec();
    }
    let dev: Vec<f64> = (0..n)
        .map(|i| {
            // Symmetric, so a steady slope leaves the median on the sample (shrunk at the ends).
            let h = 3.min(i).min(n - 1 - i);
            let mut w: Vec<f64> = series[i - h..=i + h].iter().map(|p| p.1).collect();
            w.sort_by(f64::total_cmp);
            (series[i].1 - w[w.len() / 2]).abs()
        })
        .collect();
    let mut sorted = dev.clone();
    sorted.sort_by(f64::total_cmp);
    let sigma = 1.4826 * sorted[n / 2];
    let limit = (6.0 * sigma).max(floor_m);
    series
        .iter()
        .zip(&dev)
        .filter(|(_, d)| **d <= limit)
        .map(|(p, _)| *p)
        .collect()
}

/// Blocks of the reference's time span left out one at a time for the jackknife error.
const JACKKNIFE_BLOCKS: usize = 4;

/// The lag of the measured series behind the reference, `None` when the series cannot tell it
/// (too few samples, too little motion, or the best lag at the edge of the search). Outliers
/// are removed from both series first ([`without_outliers`], 5 mm floor). The standard error is
/// the larger of the cost's curvature (independent residuals) and a block jackknife (the run's
/// time span in four blocks, each left out once): residuals of a smooth motion are not
/// independent, and the curvature alone claimed ±2 ms for a 9 ms lag of a latency-free run.
pub fn estimate_lag(channels: &[LagChannel], opts: &LagOptions) -> Option<LagEstimate> {
    lag_search(channels, opts).filter(|e| e.std_error_s <= opts.max_std_error_s)
}

/// [`estimate_lag`] without its last test: the best lag and its standard error even when that
/// error is over `opts.max_std_error_s` (so a caller can say by how much the run fell short).
pub fn lag_search(channels: &[LagChannel], opts: &LagOptions) -> Option<LagEstimate> {
    if !(opts.step_s > 0.0 && opts.max_lag_s > opts.step_s) {
        return None;
    }
    let cleaned: Vec<LagChannel> = channels
        .iter()
        .map(|c| LagChannel {
            reference: without_outliers(&c.reference, 0.005),
            measured: without_outliers(&c.measured, 0.005),
        })
        .collect();
    let channels = &cleaned[..];
    let gap = opts.max_gap_s;
    // A reference sample counts only where the measured series exists at every lag searched.
    let usable: Vec<Vec<bool>> = channels
        .iter()
        .map(|c| {
            c.reference
                .iter()
                .map(|&(t, r)| {
                    r.is_finite()
                        && interp(&c.measured, t - opts.max_lag_s, gap).is_some()
                        && interp(&c.measured, t + opts.max_lag_s, gap).is_some()
                })
                .collect()
        })
        .collect();
    let total: usize = usable
        .iter()
        .map(|u| u.iter().filter(|&&b| b).count())
        .sum();
    if total < opts.min_samples {
        return None;
    }
    let best = best_lag(channels, &usable, opts)?;
    // Block jackknife over time.
    let (t0, t1) = channels
        .iter()
        .flat_map(|c| c.reference.iter().map(|p| p.0))
        .fold((f64::INFINITY, f64::NEG_INFINITY), |(a, b), t| {
            (a.min(t), b.max(t))
        });
    let span = (t1 - t0).max(1e-9);
    let mut lags = Vec::with_capacity(JACKKNIFE_BLOCKS);
    for k in 0..JACKKNIFE_BLOCKS {
        let (lo, hi) = (
            t0 + span * k as f64 / JACKKNIFE_BLOCKS as f64,
            t0 + span * (k + 1) as f64 / JACKKNIFE_BLOCKS as f64,
        );
        let u: Vec<Vec<bool>> = channels
            .iter()
            .zip(&usable)
            .map(|(c, ok)| {
                c.reference
                    .iter()
                    .zip(ok)
                    .map(|(p, &o)| o && !(p.0 >= lo && p.0 <= hi))
                    .collect()
            })
            .collect();
        // A block whose absence leaves nothing to tell the lag: the run cannot vouch for it.
        lags.push(best_lag(channels, &u, opts)?.lag_s);
    }
    let n = lags.len() as f64;
    let mean = lags.iter().sum::<f64>() / n;
    let jack = ((n - 1.0) / n * lags.iter().map(|l| (l - mean).powi(2)).sum::<f64>()).sqrt();
    let std_error_s = best.std_error_s.max(jack);
    if !std_error_s.is_finite() {
        return None;
    }
    Some(LagEstimate {
        std_error_s,
        ..best
    })
}

/// The grid search and its refinement over the `usable` reference samples: the lag, the cost
/// there and the curvature-based standard error.
fn best_lag(
    channels: &[LagChannel],
    usable: &[Vec<bool>],
    opts: &LagOptions,
) -> Option<LagEstimate> {
    let gap = opts.max_gap_s;
    let k = (opts.max_lag_s / opts.step_s).round() as i64;
    let grid: Vec<(f64, f64)> = (-k..=k)
        .filter_map(|i| {
            let lag = i as f64 * opts.step_s;
            cost(channels, usable, lag, gap).map(|(c, _)| (lag, c))
        })
        .collect();
    let (ib, &(lag_b, c_b)) = grid
        .iter()
        .enumerate()
        .min_by(|a, b| a.1 .1.total_cmp(&b.1 .1))?;
    if ib == 0 || ib + 1 == grid.len() {
        return None;
    }
    // Curvature: C(τ) ≈ C₀ + var(v)·(τ − τ₀)² with v the range rate, so a least-squares lag has
    // variance C₀ / (N·var(v)). Readings 100 Hz against frames 20 Hz: each frame sample counts once.
    let w = ((opts.curvature_span_s / opts.step_s).round() as usize).max(1);
    let (Some(lo), Some(hi)) = (
        ib.checked_sub(w).and_then(|j| grid.get(j)),
        grid.get(ib + w),
    ) else {
        return None;
    };
    let span = w as f64 * opts.step_s;
    let curvature = (lo.1 + hi.1 - 2.0 * c_b) / (2.0 * span * span);
    if !(curvature > 0.0 && curvature.is_finite()) {
        return None;
    }
    // Parabola through the best grid point and its neighbours.
    let (cm, cp) = (grid[ib - 1].1, grid[ib + 1].1);
    let denom = cm - 2.0 * c_b + cp;
    let frac = if denom > 0.0 {
        (0.5 * (cm - cp) / denom).clamp(-0.5, 0.5)
    } else {
        0.0
    };
    let lag_s = lag_b + frac * opts.step_s;
    let (c, samples) = cost(channels, usable, lag_s, gap)?;
    let std_error_s = (c.max(0.0) / (samples as f64 * curvature)).sqrt();
    Some(LagEstimate {
        lag_s,
        rms_m: c.sqrt(),
        std_error_s,
        samples,
    })
}

/// The range a beam from `position` along `direction` (camera frame) reads on the plane z = 0 of
/// `plane_to_camera`, `None` when it misses (parallel or behind).
pub fn beam_range(
    plane_to_camera: &Pose,
    position: &Vector3<f64>,
    direction: &Vector3<f64>,
) -> Option<f64> {
    let u = direction.try_normalize(1e-12)?;
    let n = plane_to_camera.rotation * Vector3::z();
    let p = plane_to_camera.translation.vector;
    let nu = n.dot(&u);
    if nu.abs() < 1e-9 {
        return None;
    }
    let d = n.dot(&(p - position)) / nu;
    (d > 0.0 && d.is_finite()).then_some(d)
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::{Rng, SeedableRng};

    #[test]
    fn stray_returns_are_removed_and_the_signal_kept() {
        let mut rng = rand::rngs::StdRng::seed_from_u64(3);
        let mut s: Vec<(f64, f64)> = (0..400)
            .map(|k| {
                let t = k as f64 * 0.01;
                (t, heave(t) + rng.gen_range(-0.002..0.002))
            })
            .collect();
        for k in [17usize, 18, 150, 333] {
            s[k].1 = heave(s[k].0) + rng.gen_range(0.3..5.0);
        }
        let kept = without_outliers(&s, 0.005);
        let gone: Vec<usize> = (0..s.len()).filter(|i| !kept.contains(&s[*i])).collect();
        assert_eq!(gone, vec![17, 18, 150, 333]);
        assert!(kept.iter().all(|p| (p.1 - heave(p.0)).abs() < 0.003));
    }

    fn heave(t: f64) -> f64 {
        1.2 + 0.04 * (std::f64::consts::TAU * 0.5 * t).sin()
            + 0.015 * (std::f64::consts::TAU * 1.7 * t + 0.4).sin()
    }

    /// Reference at 20 Hz with noise; readings at 100 Hz, measured `lag` before their stamp,
    /// quantised to 1 mm and offset by a per-sensor mounting error.
    fn channels(motion: impl Fn(f64) -> f64, lag: f64, seed: u64) -> Vec<LagChannel> {
        let mut rng = rand::rngs::StdRng::seed_from_u64(seed);
        (0..4)
            .map(|s| {
                let offset = 0.003 * s as f64 - 0.004;
                let reference = (0..200)
                    .map(|i| {
                        let t = i as f64 / 20.0;
                        (t, motion(t) + rng.gen_range(-0.0008..0.0008))
                    })
                    .collect();
                let measured = (0..1000)
                    .map(|k| {
                        let t = 0.0037 + k as f64 / 100.0;
                        let d = ((motion(t) + offset) * 1000.0).round() / 1000.0;
                        (t + lag, d)
                    })
                    .collect();
                LagChannel {
                    reference,
                    measured,
                }
            })
            .collect()
    }

    #[test]
    fn recovers_known_lags() {
        for (i, lag) in [0.0, 0.005, 0.0198, 0.03, -0.012].into_iter().enumerate() {
            let e = estimate_lag(&channels(heave, lag, i as u64), &LagOptions::default())
                .expect("heaving deck is observable");
            assert!(
                (e.lag_s - lag).abs() < 0.0007,
                "lag {lag}: estimated {}",
                e.lag_s
            );
            assert!(e.rms_m < 0.002, "rms {}", e.rms_m);
            assert!(e.std_error_s < 0.0005, "std error {}", e.std_error_s);
        }
    }

    #[test]
    fn static_and_constant_speed_runs_have_no_estimate() {
        let o = LagOptions::default();
        assert_eq!(estimate_lag(&channels(|_| 1.5, 0.02, 1), &o), None);
        // Constant speed: a lag is indistinguishable from a mounting offset.
        assert_eq!(
            estimate_lag(&channels(|t| 0.3 + 0.4 * t, 0.02, 2), &o),
            None
        );
    }

    /// A noisy reference: the search still finds the lag, with a standard error over the bar,
    /// so estimate_lag refuses it and lag_search says by how much.
    #[test]
    fn a_noisy_run_is_refused_with_its_search_result() {
        let mut rng = rand::rngs::StdRng::seed_from_u64(9);
        let mut c = channels(heave, 0.02, 4);
        for ch in &mut c {
            for p in &mut ch.reference {
                p.1 += rng.gen_range(-0.012..0.012);
            }
        }
        let o = LagOptions::default();
        assert_eq!(estimate_lag(&c, &o), None);
        let s = lag_search(&c, &o).expect("the search has a best lag");
        assert!(s.std_error_s > o.max_std_error_s, "{s:?}");
        assert!((s.lag_s - 0.02).abs() < 3.0 * s.std_error_s, "{s:?}");
        // The clean run: both agree.
        let clean = channels(heave, 0.02, 4);
        assert_eq!(estimate_lag(&clean, &o), lag_search(&clean, &o));
    }

    #[test]
    fn too_few_samples_have_no_estimate() {
        let mut c = channels(heave, 0.02, 3);
        for ch in &mut c {
            ch.reference.truncate(5);
        }
        assert_eq!(estimate_lag(&c, &LagOptions::default()), None);
    }

    #[test]
    fn beam_range_of_tilted_plane() {
        use crate::pose::from_euler_rpy;
        let pose = Pose::from_parts(
            nalgebra::Translation3::new(0.0, 0.0, 1.5),
            from_euler_rpy(0.1, 0.0, 0.0),
        );
        let pos = Vector3::new(0.0, 0.05, 0.0);
        let d = beam_range(&pose, &pos, &Vector3::z()).unwrap();
        // The hit point lies on the plane: its plane-frame z is 0.
        let hit = pos + d * Vector3::z();
        let local = pose.inverse_transform_point(&nalgebra::Point3::from(hit));
        assert!(local.z.abs() < 1e-12, "{}", local.z);
        assert_eq!(beam_range(&pose, &pos, &Vector3::x()), None);
    }
}
