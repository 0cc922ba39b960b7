//! The ToF–camera lag of a ToF-calibration run (docs/fusion.md, "ToF latency from the
//! calibration run"). Pure math: pad tracks and readings in, lag out.
//!
//! While the camera moves along a straight line without turning above a flat floor, a pad's
//! undistorted pixel is a linear-fractional function of its sensor's range — the projective image
//! of a line, ranges being affine in the camera's travel:
//! u = A / (d + e) + C, v = B / (d + e) + D, with e the sensor's range offset along its beam
//! (mounting height, range bias; eq. 36–39 are the case e = 0). Readings stamped τ after they were
//! measured pair each frame with the range of τ before it; read at the frame's time + τ they lie
//! on such a curve again. The estimate is the lag whose curves fit best over all sensors.
//!
//! At constant speed a lag is exactly a range offset (d − vτ), absorbed by e: such a run has no
//! estimate, which the standard error says. A rise whose speed changes (from rest, to rest, a
//! pause) tells the lag by the curve's shape.

use crate::time_offset::{
    best_of, block_jackknife, clean_readings, lag_table, median, median_interval, smooth,
    LagOptions, TRIM_SIGMAS,
};

/// One sensor's pad and readings in a ToF-calibration run.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct PadTrack {
    /// The pad's centroid in the frames that found it: (t_s, u_px, v_px), undistorted, in time order.
    pub pixels: Vec<(f64, f64, f64)>,
    /// The sensor's readings at their stamps: (t_s, d_m), in time order.
    pub measured: Vec<(f64, f64)>,
}

/// How late a calibration run's ToF readings are stamped against its frames.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct CalibLag {
    /// The lag (s): the reading stamped at t + lag_s was measured at frame time t.
    pub lag_s: f64,
    /// Standard error of `lag_s` (s): the larger of the cost's curvature and a block jackknife.
    pub std_error_s: f64,
    /// RMS pixel residual of the pads' curves at the estimate (px, per coordinate).
    pub rms_px: f64,
    /// Pad samples used.
    pub samples: usize,
    /// How much the speed changes over the samples: std / RMS of the range's rate at the frames.
    /// A lag moves each range by speed × lag and a range offset by a constant, so this is the
    /// share of a lag's effect no offset absorbs: 0 at constant speed, 0.34 for one rise from
    /// rest to rest (over the frames a ± 100 ms search keeps), ~0.7 stepped. Below [`MIN_SPEED_VARIATION`] only the curve's exact shape
    /// would tell the lag, and a lens or footprint not modelled exactly fakes one.
    pub speed_variation: f64,
}

/// Least [`CalibLag::speed_variation`] for the lag to be told: a constant-speed rise of the
/// mocked bench (0.05) had a best lag 67 ms off its true one at a 4.5 ms standard error.
pub const MIN_SPEED_VARIATION: f64 = 0.3;

impl CalibLag {
    /// The run tells the lag: its speed changes enough and the standard error is within the bar.
    pub fn told(&self, opts: &LagOptions) -> bool {
        self.speed_variation >= MIN_SPEED_VARIATION && self.std_error_s <= opts.max_std_error_s
    }
}

/// std / RMS of the ranges' rate (central difference of the smoothed series over ± 50 ms) at
/// the counted samples' times, over all sensors; 0 without motion.
fn speed_variation(tracks: &[Track], measured: &[Vec<(f64, f64)>], opts: &LagOptions) -> f64 {
    const H: f64 = 0.05;
    let mut v = Vec::new();
    for (t, m) in tracks.iter().zip(measured) {
        let sigma_s = 2.0 * median_interval(m).unwrap_or(0.01);
        for (p, _) in t.pixels.iter().zip(&t.counted).filter(|(_, &ok)| ok) {
            if let (Some(a), Some(b)) = (
                smooth(m, p.0 - H, sigma_s, opts.max_gap_s),
                smooth(m, p.0 + H, sigma_s, opts.max_gap_s),
            ) {
                v.push((b - a) / (2.0 * H));
            }
        }
    }
    if v.len() < 2 {
        return 0.0;
    }
    let n = v.len() as f64;
    let mean = v.iter().sum::<f64>() / n;
    let ms = v.iter().map(|x| x * x).sum::<f64>() / n;
    if ms <= 0.0 {
        return 0.0;
    }
    ((ms - mean * mean).max(0.0) / ms).sqrt()
}

/// Fewest samples a sensor's curve is fitted on (it has five parameters).
const MIN_PER_SENSOR: usize = 10;

/// One sensor ready for the search.
struct Track {
    /// (t, u, v) of each pad sample.
    pixels: Vec<(f64, f64, f64)>,
    /// The smoothed range at each sample's time + each lag of the grid (`table[i][j]`).
    table: Vec<Vec<f64>>,
    /// Samples counted (complete row and, after the first pass, not trimmed).
    counted: Vec<bool>,
    /// 1 / the sensor's residual variance (1 in the first pass).
    weight: f64,
}

/// The least-squares curve u = A/(d+e) + C, v = B/(d+e) + D through `pts` (d, u, v) at offset e:
/// its residual sum of squares and (A, C, B, D). `None` where d + e ≤ 0 or x has no spread.
fn fit_at(pts: &[(f64, f64, f64)], e: f64) -> Option<(f64, [f64; 4])> {
    let n = pts.len() as f64;
    if pts.iter().any(|p| p.0 + e <= 0.0) || pts.len() < 3 {
        return None;
    }
    let (mut mx, mut mu, mut mv) = (0.0, 0.0, 0.0);
    for &(d, u, v) in pts {
        mx += 1.0 / (d + e);
        mu += u;
        mv += v;
    }
    (mx, mu, mv) = (mx / n, mu / n, mv / n);
    let (mut sxx, mut sxu, mut sxv, mut suu, mut svv) = (0.0, 0.0, 0.0, 0.0, 0.0);
    for &(d, u, v) in pts {
        let (x, du, dv) = (1.0 / (d + e) - mx, u - mu, v - mv);
        sxx += x * x;
        sxu += x * du;
        sxv += x * dv;
        suu += du * du;
        svv += dv * dv;
    }
    if !(sxx > 1e-18) {
        return None;
    }
    let (a, b) = (sxu / sxx, sxv / sxx);
    let ssr = (suu - a * sxu).max(0.0) + (svv - b * sxv).max(0.0);
    Some((ssr, [a, mu - a * mx, b, mv - b * mx]))
}

/// The best curve through `pts` over the offset e: (residual sum of squares, e, coefficients).
/// e is searched on a geometric grid of d_min + e from 0.05 d_min to 10 d_max, then by golden
/// section between the best point's neighbours.
fn best_fit(pts: &[(f64, f64, f64)]) -> Option<(f64, f64, [f64; 4])> {
    let (lo, hi) = pts.iter().fold((f64::INFINITY, 0.0f64), |(a, b), p| {
        (a.min(p.0), b.max(p.0))
    });
    if !(lo > 0.0 && hi.is_finite()) {
        return None;
    }
    const GRID: usize = 24;
    let (q0, q1) = (0.05 * lo, 10.0 * hi);
    let q = |k: usize| q0 * (q1 / q0).powf(k as f64 / (GRID - 1) as f64);
    let ssr = |qq: f64| fit_at(pts, qq - lo).map_or(f64::INFINITY, |f| f.0);
    let (kb, _) = (0..GRID)
        .map(|k| (k, ssr(q(k))))
        .min_by(|a, b| a.1.total_cmp(&b.1))?;
    let (mut a, mut b) = (q(kb.saturating_sub(1)), q((kb + 1).min(GRID - 1)));
    let g = 0.5 * (5f64.sqrt() - 1.0);
    let (mut c, mut d) = (b - g * (b - a), a + g * (b - a));
    let (mut fc, mut fd) = (ssr(c), ssr(d));
    for _ in 0..40 {
        if fc < fd {
            (b, d, fd) = (d, c, fc);
            c = b - g * (b - a);
            fc = ssr(c);
        } else {
            (a, c, fc) = (c, d, fd);
            d = a + g * (b - a);
            fd = ssr(d);
        }
    }
    let e = 0.5 * (a + b) - lo;
    fit_at(pts, e).map(|(s, coef)| (s, e, coef))
}

/// The sensor's points at grid lag `j` over the counted samples `keep` allows.
fn points(t: &Track, j: usize, keep: &dyn Fn(f64) -> bool) -> Vec<(f64, f64, f64)> {
    t.pixels
        .iter()
        .zip(&t.table)
        .zip(&t.counted)
        .filter(|((p, _), &ok)| ok && keep(p.0))
        .map(|((p, row), _)| (row[j], p.1, p.2))
        .collect()
}

/// The weighted mean residual (px² per sample, u and v together) at grid lag `j`; its samples.
fn cost(tracks: &[Track], j: usize, keep: &dyn Fn(f64) -> bool) -> Option<(f64, usize)> {
    let (mut sum, mut wn, mut samples) = (0.0, 0.0, 0usize);
    for t in tracks {
        let pts = points(t, j, keep);
        if pts.len() < MIN_PER_SENSOR {
            continue;
        }
        let (ssr, ..) = best_fit(&pts)?;
        sum += t.weight * ssr;
        wn += t.weight * pts.len() as f64;
        samples += pts.len();
    }
    (wn > 0.0).then(|| (sum / wn, samples))
}

fn best_lag(
    tracks: &[Track],
    opts: &LagOptions,
    k: usize,
    keep: &dyn Fn(f64) -> bool,
) -> Option<(f64, f64, f64, usize)> {
    let costs: Vec<Option<(f64, usize)>> = (0..=2 * k).map(|j| cost(tracks, j, keep)).collect();
    best_of(&costs, opts, k)
}

/// The lag of the readings behind the frames of a ToF-calibration run, whatever its standard
/// error (the caller holds it to `opts.max_std_error_s`); `None` when too few samples, or the
/// best lag at the edge of the search.
///
/// As [`crate::time_offset::lag_search`]: stray readings removed
/// ([`crate::time_offset::without_outliers`], 5 mm floor), the readings smoothed at each frame's time + each lag of the grid, two passes (the
/// second weighing each sensor by the inverse of its residual variance at the first pass's lag
/// and leaving out pad samples beyond [`TRIM_SIGMAS`] robust σ: a pad cut by the image edge),
/// the best grid lag refined by a parabola, the standard error the larger of the curvature's and
/// a block jackknife's.
pub fn calibration_lag(tracks: &[PadTrack], opts: &LagOptions) -> Option<CalibLag> {
    if !(opts.step_s > 0.0 && opts.max_lag_s > opts.step_s) {
        return None;
    }
    let k = (opts.max_lag_s / opts.step_s).round() as usize;
    let measured: Vec<Vec<(f64, f64)>> = tracks
        .iter()
        .map(|tr| clean_readings(&tr.measured))
        .collect();
    let mut ts: Vec<Track> = tracks
        .iter()
        .zip(&measured)
        .map(|(tr, measured)| {
            let pixels: Vec<(f64, f64, f64)> = tr
                .pixels
                .iter()
                .copied()
                .filter(|p| p.0.is_finite() && p.1.is_finite() && p.2.is_finite())
                .collect();
            let (table, counted) = lag_table(pixels.iter().map(|p| p.0), measured, opts, k);
            Track {
                counted,
                table,
                pixels,
                weight: 1.0,
            }
        })
        .collect();
    let count = |ts: &[Track]| -> usize {
        ts.iter()
            .map(|t| t.counted.iter().filter(|&&b| b).count())
            .sum()
    };
    if count(&ts) < opts.min_samples {
        return None;
    }
    let all = |_: f64| true;
    let (first, ..) = best_lag(&ts, opts, k, &all)?;
    // Second pass: weigh and trim by the first pass's residuals (at its nearest grid lag).
    let j1 = ((first / opts.step_s).round() as i64 + k as i64).clamp(0, 2 * k as i64) as usize;
    for t in &mut ts {
        let pts = points(t, j1, &all);
        let fit = (pts.len() >= MIN_PER_SENSOR)
            .then(|| best_fit(&pts))
            .flatten();
        let Some((_, e, [a, c, b, d])) = fit else {
            t.counted.iter_mut().for_each(|x| *x = false);
            continue;
        };
        let res: Vec<f64> = pts
            .iter()
            .map(|&(dd, u, v)| {
                let x = 1.0 / (dd + e);
                (u - a * x - c).hypot(v - b * x - d)
            })
            .collect();
        // A 0.01 px floor: exact centroids would otherwise weigh without bound.
        let sigma = (1.4826 * median(res.clone())).max(0.01);
        t.weight = 1.0 / (sigma * sigma);
        let mut r = res.iter();
        for ok in t.counted.iter_mut().filter(|ok| **ok) {
            *ok = r.next().is_some_and(|e| *e <= TRIM_SIGMAS * sigma);
        }
    }
    if count(&ts) < opts.min_samples {
        return None;
    }
    let (lag_s, curvature, c_best, samples) = best_lag(&ts, opts, k, &all)?;
    // Two residuals (u, v) per sample: σ² per residual is c/2 over 2n residuals.
    let curvature_se = (c_best.max(0.0) / (2.0 * samples as f64 * curvature)).sqrt();
    let times = ts.iter().flat_map(|t| t.pixels.iter().map(|p| p.0));
    let jack = block_jackknife(times, |keep| Some(best_lag(&ts, opts, k, keep)?.0))?;
    let std_error_s = curvature_se.max(jack);
    if !std_error_s.is_finite() {
        return None;
    }
    Some(CalibLag {
        lag_s,
        std_error_s,
        rms_px: (0.5 * c_best.max(0.0)).sqrt(),
        samples,
        speed_variation: speed_variation(&ts, &measured, opts),
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::{Rng, SeedableRng};

    /// Four pads under beams tilted off the axis (range offsets e of a few mm), the camera's
    /// height `h(t)` above the floor; frames at 20 Hz with 0.1 px centroid noise, readings at
    /// 100 Hz quantised to 1 mm, measured `lag` before their stamp.
    fn tracks(h: impl Fn(f64) -> f64, duration_s: f64, lag: f64, seed: u64) -> Vec<PadTrack> {
        let mut rng = rand::rngs::StdRng::seed_from_u64(seed);
        let (fx, fy, cx, cy) = (458.5, 457.9, 258.8, 252.3);
        [
            (0.097, 0.097),
            (-0.097, 0.097),
            (-0.097, -0.097),
            (0.097, -0.097),
        ]
        .iter()
        .enumerate()
        .map(|(s, &(x, y))| {
            // The pad sits where the beam touches the floor at mid-rise; the range is
            // along a beam 1.5° off the axis, from a sensor mounted 2 mm + s mm above the lens.
            let (dz, z0) = (1.5f64.to_radians().cos(), -0.002 - 0.001 * s as f64);
            let range = |t: f64| (h(t) - z0) / dz;
            let frames = (duration_s * 20.0) as usize;
            let pixels = (0..=frames)
                .map(|i| {
                    let t = i as f64 / 20.0;
                    let z = h(t);
                    (
                        t,
                        fx * x / z + cx + rng.gen_range(-0.17..0.17),
                        fy * y / z + cy + rng.gen_range(-0.17..0.17),
                    )
                })
                .collect();
            let measured = (0..(duration_s * 100.0) as usize)
                .map(|k| {
                    let t = 0.0043 + k as f64 / 100.0;
                    (t + lag, (range(t) * 1000.0).round() / 1000.0)
                })
                .collect();
            PadTrack { pixels, measured }
        })
        .collect()
    }

    /// 0.3 → 2 m over 3.75 s from rest to rest (smoothstep).
    fn from_rest(t: f64) -> f64 {
        let f = (t / 3.75).clamp(0.0, 1.0);
        0.3 + 1.7 * f * f * (3.0 - 2.0 * f)
    }

    /// 0.3 → 2 m in six steps, each 0.4 s of motion from rest to rest and a 0.3 s hold.
    fn stepped(t: f64) -> f64 {
        let k = (t / 0.7).floor().clamp(0.0, 5.0);
        let f = ((t - 0.7 * k) / 0.4).clamp(0.0, 1.0);
        0.3 + 1.7 / 6.0 * (k + f * f * (3.0 - 2.0 * f))
    }

    #[test]
    fn a_stepped_rise_tells_the_lag() {
        for (i, lag) in [0.0, 0.012, 0.02, 0.035].into_iter().enumerate() {
            let e = calibration_lag(&tracks(stepped, 4.2, lag, i as u64), &LagOptions::default())
                .expect("a stepped rise tells the lag");
            assert!(
                (e.lag_s - lag).abs() < 0.001,
                "lag {lag}: estimated {:.2} ± {:.2} ms",
                e.lag_s * 1e3,
                e.std_error_s * 1e3
            );
            assert!(
                e.std_error_s < 0.0015,
                "std error {} ms",
                e.std_error_s * 1e3
            );
            assert!(e.rms_px < 0.15, "rms {} px", e.rms_px);
            assert!(
                e.speed_variation > 0.6 && e.told(&LagOptions::default()),
                "{e:?}"
            );
        }
    }

    #[test]
    fn a_single_rise_from_rest_to_rest_tells_it_less_surely() {
        // Its speed changes only at the ends: the estimate is near, its jackknife error wider.
        for (i, lag) in [0.0, 0.012, 0.02, 0.035].into_iter().enumerate() {
            let e = calibration_lag(
                &tracks(from_rest, 3.75, lag, i as u64),
                &LagOptions::default(),
            )
            .expect("a rise from rest has a best lag");
            assert!(
                (e.lag_s - lag).abs() < 0.002,
                "lag {lag}: estimated {:.2} ± {:.2} ms",
                e.lag_s * 1e3,
                e.std_error_s * 1e3
            );
            assert!(
                e.std_error_s < 0.012,
                "std error {} ms",
                e.std_error_s * 1e3
            );
            assert!((0.3..0.45).contains(&e.speed_variation), "{e:?}");
        }
    }

    #[test]
    fn a_constant_speed_rise_between_holds_tells_the_lag_by_its_starts_and_stops() {
        // Still for 0.5 s at each end: the abrupt start and stop are where the lag shows.
        let held = |t: f64| 0.3 + 1.7 * ((t - 0.5) / 3.75).clamp(0.0, 1.0);
        for (i, lag) in [0.0, 0.02].into_iter().enumerate() {
            let e = calibration_lag(
                &tracks(held, 4.75, lag, 20 + i as u64),
                &LagOptions::default(),
            )
            .expect("a best lag");
            assert!(e.told(&LagOptions::default()), "lag {lag}: {e:?}");
            assert!((e.lag_s - lag).abs() < 0.001, "lag {lag}: {e:?}");
        }
    }

    #[test]
    fn a_constant_speed_rise_cannot_tell_a_lag_from_a_range_offset() {
        let e = calibration_lag(
            &tracks(|t| 0.3 + 1.7 * t / 3.75, 3.75, 0.02, 7),
            &LagOptions::default(),
        );
        // Either no minimum inside the search or one the run cannot vouch for.
        assert!(e.is_none_or(|e| !e.told(&LagOptions::default())), "{e:?}");
        if let Some(e) = e {
            assert!(e.speed_variation < 0.05, "{e:?}");
        }
    }

    #[test]
    fn the_curve_is_exact_for_a_straight_beam() {
        // u = A/(d+e)+C holds exactly for a tilted beam from a sensor above the lens.
        let pts: Vec<(f64, f64, f64)> = (0..30)
            .map(|i| {
                let h = 0.3 + 0.05 * i as f64;
                let d = (h + 0.004) / 0.999;
                (d, 458.5 * 0.097 / h + 258.8, 457.9 * -0.05 / h + 252.3)
            })
            .collect();
        let (ssr, e, _) = best_fit(&pts).unwrap();
        assert!(ssr < 1e-9, "ssr {ssr}");
        assert!((e - (-0.004 / 0.999)).abs() < 1e-5, "e {e}");
    }
}
