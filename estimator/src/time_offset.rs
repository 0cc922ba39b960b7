//! ToF–camera time offset: how late the ToF readings are stamped relative to the camera frames
//! (docs/fusion.md, "The realistic bench", and docs/daemon.md, "ToF latency"). Pure math: series in, lag out.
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

/// The measured series smoothed at `t`: a local linear fit over the readings within 4 σ_k of
/// `t`, weighted by a Gaussian of σ_k = `sigma_s`. `None` outside the series or across a gap
/// wider than `max_gap_s`.
///
/// Why a Gaussian of two reading intervals, not interpolation: the frames keep one phase
/// against the readings (20 Hz against 100 Hz), and reading the measured series at `t + lag`
/// moves that phase with the lag. Interpolated between two noisy readings a value has σ²/2 of
/// noise midway and σ² at a reading, so the cost rippled with the lag by a share of σ² — at
/// σ 5 mm more than a heaving deck's curvature a few milliseconds from the best lag: 18.9 ±
/// 8.4 ms for 20 on a recorded flight. A Gaussian this wide sampled at regular readings has
/// the same weights' sums at every phase (to e^−79, Poisson summation), so the noise it leaves
/// does not depend on the lag, and its zero phase shifts nothing.
pub(crate) fn smooth(series: &[(f64, f64)], t: f64, sigma_s: f64, max_gap_s: f64) -> Option<f64> {
    let i = series.partition_point(|p| p.0 <= t);
    if i == 0 || i == series.len() {
        return (i > 0 && series[i - 1].0 == t).then(|| series[i - 1].1);
    }
    if series[i].0 - series[i - 1].0 > max_gap_s {
        return None;
    }
    let reach = 4.0 * sigma_s;
    let lo = series[..i].partition_point(|p| p.0 < t - reach);
    let hi = i + series[i..].partition_point(|p| p.0 <= t + reach);
    let inv = -0.5 / (sigma_s * sigma_s);
    let (mut s0, mut s1, mut s2, mut t0, mut t1) = (0.0, 0.0, 0.0, 0.0, 0.0);
    for &(ti, yi) in &series[lo..hi] {
        let u = ti - t;
        let w = (inv * u * u).exp();
        s0 += w;
        s1 += w * u;
        s2 += w * u * u;
        t0 += w * yi;
        t1 += w * u * yi;
    }
    let det = s0 * s2 - s1 * s1;
    if det <= 1e-9 * s0 * s2 {
        return Some(t0 / s0);
    }
    Some((s2 * t0 - s1 * t1) / det)
}

/// The median sample interval of a series (s), `None` with fewer than two distinct times.
pub(crate) fn median_interval(series: &[(f64, f64)]) -> Option<f64> {
    let dt: Vec<f64> = series
        .windows(2)
        .map(|w| w[1].0 - w[0].0)
        .filter(|d| *d > 0.0)
        .collect();
    (!dt.is_empty()).then(|| median(dt))
}

pub(crate) fn median(mut v: Vec<f64>) -> f64 {
    v.sort_by(f64::total_cmp);
    v[v.len() / 2]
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
const JACKKNIFE_BLOCKS: usize = 8;

/// Reference samples further than this many robust σ from their channel's median residual are
/// left out after the first pass.
pub(crate) const TRIM_SIGMAS: f64 = 4.0;

/// The lag of the measured series behind the reference, `None` when the series cannot tell it
/// (too few samples, too little motion, or the best lag at the edge of the search); see
/// [`lag_search`]. The estimate must also have a standard error within
/// `opts.max_std_error_s`.
pub fn estimate_lag(channels: &[LagChannel], opts: &LagOptions) -> Option<LagEstimate> {
    lag_search(channels, opts).filter(|e| e.std_error_s <= opts.max_std_error_s)
}

/// One channel ready for the search.
struct Chan {
    /// Reference sample times (s) and values (m).
    reference: Vec<(f64, f64)>,
    /// The smoothed measured series at each reference time + each lag of the grid
    /// (`table[i][j]`, lag −K + j steps); rows with a gap anywhere are not counted.
    table: Vec<Vec<f64>>,
    /// Reference samples counted (their row is complete and, after the first pass, not trimmed).
    counted: Vec<bool>,
    /// 1 / the channel's residual variance (1 in the first pass).
    weight: f64,
}

/// The weighted mean squared disagreement at grid lag `j`, each channel's mean removed, over
/// the counted samples `keep` allows; and the samples.
fn cost(chs: &[Chan], j: usize, keep: &dyn Fn(f64) -> bool) -> Option<(f64, usize)> {
    let (mut sum, mut wn, mut samples) = (0.0, 0.0, 0usize);
    for c in chs {
        let (mut s1, mut s2, mut n) = (0.0, 0.0, 0usize);
        for ((row, &(_, r)), _) in c
            .table
            .iter()
            .zip(&c.reference)
            .zip(&c.counted)
            .filter(|((_, &(t, _)), &ok)| ok && keep(t))
        {
            let d = row[j] - r;
            s1 += d;
            s2 += d * d;
            n += 1;
        }
        if n > 0 {
            sum += c.weight * (s2 - s1 * s1 / n as f64);
            wn += c.weight * n as f64;
            samples += n;
        }
    }
    (wn > 0.0).then(|| (sum / wn, samples))
}

/// A sensor's readings without stray returns ([`without_outliers`], 5 mm floor) or non-finite
/// values.
pub(crate) fn clean_readings(measured: &[(f64, f64)]) -> Vec<(f64, f64)> {
    without_outliers(measured, 0.005)
        .into_iter()
        .filter(|p| p.0.is_finite() && p.1.is_finite())
        .collect()
}

/// The readings smoothed ([`smooth`], σ two median reading intervals) at each of `times` plus
/// each lag of the grid (`table[i][j]` at lag (j − k) steps), and whether row i is complete (a
/// row with a gap anywhere is not counted and left empty).
pub(crate) fn lag_table(
    times: impl Iterator<Item = f64>,
    measured: &[(f64, f64)],
    opts: &LagOptions,
    k: usize,
) -> (Vec<Vec<f64>>, Vec<bool>) {
    let sigma_s = 2.0 * median_interval(measured).unwrap_or(0.01);
    let rows: Vec<Option<Vec<f64>>> = times
        .map(|t| {
            (0..=2 * k)
                .map(|j| {
                    let lag = (j as f64 - k as f64) * opts.step_s;
                    smooth(measured, t + lag, sigma_s, opts.max_gap_s)
                })
                .collect()
        })
        .collect();
    let counted = rows.iter().map(Option::is_some).collect();
    (
        rows.into_iter().map(Option::unwrap_or_default).collect(),
        counted,
    )
}

/// [`best_of`] the channels' cost curve (curvature in m²/s²) over the samples `keep` allows.
fn best_lag(
    chs: &[Chan],
    opts: &LagOptions,
    k: usize,
    keep: &dyn Fn(f64) -> bool,
) -> Option<(f64, f64, f64, usize)> {
    let costs: Vec<Option<(f64, usize)>> = (0..=2 * k).map(|j| cost(chs, j, keep)).collect();
    best_of(&costs, opts, k)
}

/// The best lag (s) of a cost curve over the grid (`costs[j]` at lag (j − k) steps: the cost and
/// its samples), refined by a parabola through its neighbours; the cost's curvature there
/// (per s²), the cost at the best grid point and its samples. `None` at the edge of the search
/// or without curvature.
pub(crate) fn best_of(
    costs: &[Option<(f64, usize)>],
    opts: &LagOptions,
    k: usize,
) -> Option<(f64, f64, f64, usize)> {
    let (ib, cb, nb) = costs
        .iter()
        .enumerate()
        .filter_map(|(i, c)| c.map(|(c, n)| (i, c, n)))
        .min_by(|a, b| a.1.total_cmp(&b.1))?;
    if ib == 0 || ib + 1 == costs.len() {
        return None;
    }
    let at = |i: usize| costs.get(i).copied().flatten().map(|c| c.0);
    let w = ((opts.curvature_span_s / opts.step_s).round() as usize).max(1);
    let (Some(lo), Some(hi)) = (ib.checked_sub(w).and_then(at), at(ib + w)) else {
        return None;
    };
    let span = w as f64 * opts.step_s;
    let curvature = (lo + hi - 2.0 * cb) / (2.0 * span * span);
    if !(curvature > 0.0 && curvature.is_finite()) {
        return None;
    }
    let (cm, cp) = (at(ib - 1)?, at(ib + 1)?);
    let denom = cm - 2.0 * cb + cp;
    let frac = if denom > 0.0 {
        (0.5 * (cm - cp) / denom).clamp(-0.5, 0.5)
    } else {
        0.0
    };
    Some((
        (ib as f64 - k as f64 + frac) * opts.step_s,
        curvature,
        cb,
        nb,
    ))
}

/// [`estimate_lag`] without its last test: the best lag and its standard error even when that
/// error is over `opts.max_std_error_s` (so a caller can say by how much the run fell short).
///
/// Outliers are removed from both series first ([`without_outliers`], 5 mm floor). The cost of
/// a lag is the mean squared difference between each reference sample and the measured series
/// smoothed ([`smooth`], σ_k two median reading intervals) at the sample's time + the lag, each
/// channel's mean removed (which absorbs a rig not mounted as drawn); the lag minimising it is
/// refined by a parabola through the grid's three best points.
///
/// Two passes: the first weighs every channel alike; the second weighs each by the inverse of
/// its residual variance at the first pass's lag (a sensor whose beam the camera predicts
/// poorly, or whose readings are noisier, counts less) and leaves out reference samples beyond
/// [`TRIM_SIGMAS`] robust σ (a misdetected frame, a pose flip). The standard error is the larger
/// of the cost's curvature (samples as independent) and a block jackknife (the time span in
/// eight blocks, each left out once): residuals of a smooth motion are not independent.
pub fn lag_search(channels: &[LagChannel], opts: &LagOptions) -> Option<LagEstimate> {
    if !(opts.step_s > 0.0 && opts.max_lag_s > opts.step_s) {
        return None;
    }
    let k = (opts.max_lag_s / opts.step_s).round() as usize;
    let mut chs: Vec<Chan> = channels
        .iter()
        .map(|c| {
            let reference: Vec<(f64, f64)> = without_outliers(&c.reference, 0.005)
                .into_iter()
                .filter(|p| p.0.is_finite() && p.1.is_finite())
                .collect();
            let measured = clean_readings(&c.measured);
            let (table, counted) = lag_table(reference.iter().map(|p| p.0), &measured, opts, k);
            Chan {
                counted,
                table,
                reference,
                weight: 1.0,
            }
        })
        .collect();
    let count = |chs: &[Chan]| -> usize {
        chs.iter()
            .map(|c| c.counted.iter().filter(|&&b| b).count())
            .sum()
    };
    if count(&chs) < opts.min_samples {
        return None;
    }
    let all = |_: f64| true;
    let (first, ..) = best_lag(&chs, opts, k, &all)?;
    // Second pass: weigh and trim by the first pass's residuals (at its nearest grid lag).
    let j1 = ((first / opts.step_s).round() as i64 + k as i64).clamp(0, 2 * k as i64) as usize;
    for c in &mut chs {
        let res: Vec<Option<f64>> = c
            .table
            .iter()
            .zip(&c.reference)
            .zip(&c.counted)
            .map(|((row, &(_, r)), &ok)| ok.then(|| row[j1] - r))
            .collect();
        let kept: Vec<f64> = res.iter().flatten().copied().collect();
        if kept.len() < 3 {
            c.counted.iter_mut().for_each(|b| *b = false);
            continue;
        }
        let med = median(kept.clone());
        // A 0.1 mm floor: exact ranges would otherwise weigh without bound.
        let sigma = (1.4826 * median(kept.iter().map(|e| (e - med).abs()).collect())).max(1e-4);
        c.weight = 1.0 / (sigma * sigma);
        for (b, e) in c.counted.iter_mut().zip(&res) {
            *b = e.is_some_and(|e| (e - med).abs() <= TRIM_SIGMAS * sigma);
        }
    }
    if count(&chs) < opts.min_samples {
        return None;
    }
    let (lag_s, curvature, c_best, samples) = best_lag(&chs, opts, k, &all)?;
    let curvature_se = (c_best.max(0.0) / (samples as f64 * curvature)).sqrt();
    let times = chs.iter().flat_map(|c| c.reference.iter().map(|q| q.0));
    let jack = block_jackknife(times, |keep| Some(best_lag(&chs, opts, k, keep)?.0))?;
    let std_error_s = curvature_se.max(jack);
    if !std_error_s.is_finite() {
        return None;
    }
    Some(LagEstimate {
        lag_s,
        rms_m: c_best.max(0.0).sqrt(),
        std_error_s,
        samples,
    })
}

/// The block jackknife standard error of a lag over the span of `times`: the span in
/// [`JACKKNIFE_BLOCKS`] blocks, `best(keep)` the lag with the samples `keep` allows (one block
/// left out). `None` when a block's absence leaves nothing to tell the lag: the run cannot vouch
/// for it.
pub(crate) fn block_jackknife(
    times: impl Iterator<Item = f64>,
    best: impl Fn(&dyn Fn(f64) -> bool) -> Option<f64>,
) -> Option<f64> {
    let (t0, t1) = times.fold((f64::INFINITY, f64::NEG_INFINITY), |(a, b), t| {
        (a.min(t), b.max(t))
    });
    let span = (t1 - t0).max(1e-9);
    let mut lags = Vec::with_capacity(JACKKNIFE_BLOCKS);
    for b in 0..JACKKNIFE_BLOCKS {
        let lo = t0 + span * b as f64 / JACKKNIFE_BLOCKS as f64;
        let hi = t0 + span * (b + 1) as f64 / JACKKNIFE_BLOCKS as f64;
        lags.push(best(&move |t: f64| !(t >= lo && t <= hi))?);
    }
    let n = lags.len() as f64;
    let mean = lags.iter().sum::<f64>() / n;
    Some(((n - 1.0) / n * lags.iter().map(|l| (l - mean).powi(2)).sum::<f64>()).sqrt())
}

/// A run's lag `(lag_s, std_error_s)` joined with an earlier estimate of the same sensors'
/// (`prior`, the ToF calibration's): their inverse-variance mean and its standard error where the
/// two agree (differ by at most three standard errors of their difference), `None` where they do
/// not — then the run's own tells what the sensors do now. A prior without a standard error
/// (given, not estimated) is not joined.
pub fn join_prior(run: (f64, f64), prior: (f64, Option<f64>)) -> Option<(f64, f64)> {
    let (l1, s1) = run;
    let (l2, s2) = (prior.0, prior.1?);
    if !(s1 > 0.0 && s2 > 0.0 && l1.is_finite() && l2.is_finite()) {
        return None;
    }
    let (w1, w2) = (1.0 / (s1 * s1), 1.0 / (s2 * s2));
    if (l1 - l2).abs() > 3.0 * (s1 * s1 + s2 * s2).sqrt() {
        return None;
    }
    Some(((w1 * l1 + w2 * l2) / (w1 + w2), (1.0 / (w1 + w2)).sqrt()))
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
    #[test]
    fn a_prior_is_joined_by_inverse_variance_only_where_it_agrees() {
        // 17.9 ± 1.2 and 20.3 ± 0.6 ms: weights 1/1.44 and 1/0.36.
        let (l, se) = super::join_prior((0.0179, 0.0012), (0.0203, Some(0.0006))).unwrap();
        assert!((l - 0.01982).abs() < 1e-6, "{l}");
        assert!((se - (1.0f64 / (1.0 / 1.44e-6 + 1.0 / 0.36e-6)).sqrt()).abs() < 1e-9);
        // 5 ms apart at ± 1 ms each: 3.5 σ of the difference, not the same sensors' latency.
        assert_eq!(
            super::join_prior((0.015, 0.001), (0.020, Some(0.001))),
            None
        );
        // A given latency has no standard error: not joined.
        assert_eq!(super::join_prior((0.018, 0.001), (0.020, None)), None);
    }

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
                p.1 += rng.gen_range(-0.03..0.03);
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

    /// A camera whose tag pose flips for a few frames (as ATDA's does at range, a tilt of a few
    /// degrees one way and the other): the reference of two sensors jumps up by 8 mm and of the
    /// other two down, in three bursts of half a second, while the readings carry 5 mm of
    /// Gaussian noise. One pass of least squares followed the bursts (19 ± 8 ms on such a
    /// recorded flight); the second pass leaves them out and weighs each channel by its noise.
    #[test]
    fn pose_flips_and_noisy_readings_still_tell_the_lag() {
        use rand_distr::{Distribution, Normal};
        let noise = Normal::new(0.0, 0.005).unwrap();
        let flipped = |t: f64| [1.0, 4.0, 7.5].iter().any(|b| (t - b).abs() < 0.25);
        for seed in 0..6u64 {
            let mut rng = rand::rngs::StdRng::seed_from_u64(100 + seed);
            let lag = 0.02;
            let c: Vec<LagChannel> = (0..4)
                .map(|s| LagChannel {
                    reference: (0..200)
                        .map(|i| {
                            let t = i as f64 / 20.0;
                            let flip = if flipped(t) { 0.008 } else { 0.0 };
                            let sign = if s < 2 { 1.0 } else { -1.0 };
                            (t, heave(t) + sign * flip + rng.gen_range(-0.0005..0.0005))
                        })
                        .collect(),
                    measured: (0..1000)
                        .map(|k| {
                            let t = 0.0037 + k as f64 / 100.0;
                            (t + lag, heave(t) + noise.sample(&mut rng))
                        })
                        .collect(),
                })
                .collect();
            let e = estimate_lag(&c, &LagOptions::default()).expect("a heaving deck tells it");
            assert!((e.lag_s - lag).abs() < 0.002, "seed {seed}: {e:?}");
            assert!(e.std_error_s < 0.0015, "seed {seed}: {e:?}");
        }
    }

    /// The built-in dynamic deck's heave at 2 m, readings with 5 mm of noise quantised to 1 mm
    /// and a fifth of them dropped: the lag within 2.5 ms of 20 on every seed (1.4 ms rms over
    /// these six), and within 3.5 of its standard errors. (A tent smoother with its noise taken off gave 14.4 ± 8.7
    /// here, and replayed flights with such dropouts 27.7 ± 1.2 ms.)
    #[test]
    fn dropouts_and_noisy_readings_do_not_bias_the_lag() {
        use rand_distr::{Distribution, Normal};
        let deck = |t: f64| {
            2.0 + 0.15 * (std::f64::consts::TAU / 7.3 * t).sin()
                + 0.05 * (std::f64::consts::TAU / 3.1 * t + 0.7).sin()
        };
        let noise = Normal::new(0.0, 0.005).unwrap();
        for seed in 0..6u64 {
            let mut rng = rand::rngs::StdRng::seed_from_u64(200 + seed);
            let c: Vec<LagChannel> = (0..4)
                .map(|_| LagChannel {
                    reference: (0..200)
                        .map(|i| {
                            let t = i as f64 / 20.0;
                            (t, deck(t) + 0.2 * noise.sample(&mut rng))
                        })
                        .collect(),
                    measured: (0..1000)
                        .filter_map(|k| {
                            let t = 0.0037 + k as f64 / 100.0;
                            let d = ((deck(t) + noise.sample(&mut rng)) * 1000.0).round() / 1000.0;
                            (rng.gen::<f64>() >= 0.2).then_some((t + 0.02, d))
                        })
                        .collect(),
                })
                .collect();
            let e = lag_search(&c, &LagOptions::default()).expect("a heaving deck tells it");
            assert!((e.lag_s - 0.02).abs() < 0.0025, "seed {seed}: {e:?}");
            assert!(
                (e.lag_s - 0.02).abs() < 3.5 * e.std_error_s.max(2e-4),
                "seed {seed}: {e:?}"
            );
        }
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
