//! ToF–camera tables: per sensor, distance → pixel (u, v) of the beam's touch point, queried by
//! PCHIP, with the robust hyperbola fit u(d) = a/d + c as a diagnostic (paper §3.2, eq. 17–27, Table 4).

use crate::pchip::{Pchip, PchipError};
use serde::{Deserialize, Serialize};
use thiserror::Error;

/// Errors building a ToF table.
#[derive(Debug, Error, PartialEq)]
pub enum TofTableError {
    /// Not enough distinct distances.
    #[error("sensor {sensor}: {got} distinct distances, need at least {need}")]
    TooFewSamples {
        /// Sensor number.
        sensor: u8,
        /// Distinct distances.
        got: usize,
        /// Needed.
        need: usize,
    },
    /// Interpolant construction failed.
    #[error("sensor {sensor}: {source}")]
    Pchip {
        /// Sensor number.
        sensor: u8,
        /// Cause.
        source: PchipError,
    },
}

/// Result of the robust fit `value(d) = a/d + c`.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct HyperbolaFit {
    /// Coefficient a (px·m).
    pub a: f64,
    /// Offset c (px).
    pub c: f64,
    /// Root-mean-square residual (px).
    pub rmse_px: f64,
    /// Mean absolute residual (px).
    pub mae_px: f64,
    /// Largest absolute residual (px).
    pub max_abs_px: f64,
}

impl HyperbolaFit {
    /// Evaluate a/d + c.
    pub fn eval(&self, d: f64) -> f64 {
        self.a / d + self.c
    }
}

/// Least-absolute-residual fit of `v = a/d + c` (eq. 17–27, robust variant).
///
/// The model is linear in (a, c), so the L1 problem is solved by iteratively reweighted least
/// squares (weights 1/|r|), which converges to the least-absolute-residual solution — the same
/// optimum a Levenberg–Marquardt run on the L1 cost reaches, without its step control.
pub fn fit_hyperbola(d: &[f64], v: &[f64]) -> Option<HyperbolaFit> {
    let n = d.len().min(v.len());
    if n < 2 {
        return None;
    }
    let solve = |w: &[f64]| -> Option<(f64, f64)> {
        // Weighted normal equations for [1/d, 1] · [a, c].
        let (mut s_xx, mut s_x, mut s_1, mut s_xy, mut s_y) = (0.0, 0.0, 0.0, 0.0, 0.0);
        for i in 0..n {
            let x = 1.0 / d[i];
            s_xx += w[i] * x * x;
            s_x += w[i] * x;
            s_1 += w[i];
            s_xy += w[i] * x * v[i];
            s_y += w[i] * v[i];
        }
        let det = s_xx * s_1 - s_x * s_x;
        if det.abs() < 1e-300 {
            return None;
        }
        Some((
            (s_xy * s_1 - s_x * s_y) / det,
            (s_xx * s_y - s_x * s_xy) / det,
        ))
    };
    let mut w = vec![1.0; n];
    let (mut a, mut c) = solve(&w)?;
    let scale = v.iter().map(|x| x.abs()).fold(1.0, f64::max);
    for _ in 0..100 {
        for i in 0..n {
            let r = (v[i] - (a / d[i] + c)).abs();
            w[i] = 1.0 / r.max(1e-9 * scale);
        }
        let (a2, c2) = solve(&w)?;
        let done = (a2 - a).abs() < 1e-12 * a.abs().max(1.0) && (c2 - c).abs() < 1e-12 * scale;
        a = a2;
        c = c2;
        if done {
            break;
        }
    }
    let res: Vec<f64> = (0..n).map(|i| v[i] - (a / d[i] + c)).collect();
    let rmse = (res.iter().map(|r| r * r).sum::<f64>() / n as f64).sqrt();
    let mae = res.iter().map(|r| r.abs()).sum::<f64>() / n as f64;
    let max_abs = res.iter().map(|r| r.abs()).fold(0.0, f64::max);
    Some(HyperbolaFit {
        a,
        c,
        rmse_px: rmse,
        mae_px: mae,
        max_abs_px: max_abs,
    })
}

/// One calibration sample: a distance and the pad centroid seen at it.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct TofSample {
    /// Distance measured by the sensor (m).
    pub d_m: f64,
    /// Centroid u (px, raw image).
    pub u_px: f64,
    /// Centroid v (px, raw image).
    pub v_px: f64,
}

/// Largest step (px) a table's u or v may take against its trend ([`TofTable::reversal_px`]):
/// pad centroids are measured to a fraction of a pixel, and a calibration smooths noisy ranges
/// before it writes a table ([`TofTable::from_calibration_samples`]), so more is a pad
/// mistaken, not noise.
pub const MAX_TABLE_REVERSAL_PX: f64 = 2.0;

/// Neighbours on each side (by distance) a calibration sample is judged against
/// ([`off_track`]).
pub const TRACK_NEIGHBOURS: usize = 8;
/// A sample further from its neighbours' track than this many of their robust σ (plus
/// [`TRACK_FLOOR_PX`]) in u or v is off the track ([`off_track`]).
pub const TRACK_SIGMAS: f64 = 5.0;
/// See [`TRACK_SIGMAS`] (px): the pad centroid's own noise, below which nothing is an outlier.
pub const TRACK_FLOOR_PX: f64 = 0.5;
/// See [`TRACK_SIGMAS`] (m): along the track, a range this close to its neighbours' is not a
/// stray whatever their spread (a millimetre-quantised sensor starting a rise reads 2 mm off).
pub const TRACK_FLOOR_M: f64 = 0.005;

/// Candidate pairs [`gross_strays`] tries.
const GROSS_PAIRS: usize = 500;

/// The samples of `s` whose distance is grossly off the track most samples lie on: a
/// least-median-of-squares fit of u, v = a/d + c (eq. 17–27) over pairs of samples, each sample
/// judged by how far its distance lies from the one its pixel tells (along the track, in metres
/// at that distance), beyond 8 robust σ of all and 3 cm. High-breakdown: a stray range far past
/// the rise (a reading drawn from 0.1–12 m) has the leverage to pull any least-squares or L1
/// fit of the few samples around it, not this one.
fn gross_strays(s: &[TofSample]) -> Vec<bool> {
    let n = s.len();
    let x: Vec<f64> = s.iter().map(|p| 1.0 / p.d_m).collect();
    let along = |a: [f64; 2], c: [f64; 2], i: usize| -> f64 {
        let den = a[0] * a[0] + a[1] * a[1];
        let xp = (a[0] * (s[i].u_px - c[0]) + a[1] * (s[i].v_px - c[1])) / den;
        if xp > 1e-3 {
            (x[i] - xp).abs() / (xp * xp)
        } else {
            f64::INFINITY
        }
    };
    let mut best: Option<(f64, [f64; 2], [f64; 2])> = None;
    let mut e = vec![0.0; n];
    // A fixed xorshift: the same samples give the same table.
    let mut state = 0x9E37_79B9_7F4A_7C15u64;
    let mut next = |m: usize| {
        state ^= state << 13;
        state ^= state >> 7;
        state ^= state << 17;
        (state % m as u64) as usize
    };
    for _ in 0..GROSS_PAIRS {
        let (i, j) = (next(n), next(n));
        let dx = x[i] - x[j];
        if dx.abs() < 1e-6 {
            continue;
        }
        let a = [(s[i].u_px - s[j].u_px) / dx, (s[i].v_px - s[j].v_px) / dx];
        if a[0] * a[0] + a[1] * a[1] < 1e-6 {
            continue;
        }
        let c = [s[i].u_px - a[0] * x[i], s[i].v_px - a[1] * x[i]];
        for (k, ek) in e.iter_mut().enumerate() {
            *ek = along(a, c, k);
        }
        let (_, med, _) = e.select_nth_unstable_by(n / 2, f64::total_cmp);
        let med = *med;
        if best.is_none_or(|b| med < b.0) {
            best = Some((med, a, c));
        }
    }
    let Some((med, a, c)) = best else {
        return vec![false; n];
    };
    let limit = (8.0 * 1.4826 * med).max(0.03);
    (0..n).map(|k| along(a, c, k) > limit).collect()
}

/// Which of `s` (sorted by distance) are off the beam's track: a stray range (a sensor's
/// outlier, a reading interpolated across one) puts a sample at a distance whose pixel it does
/// not have. Gross strays first ([`gross_strays`]); then each remaining sample against a robust
/// `a/d + c` fit (eq. 17–27) of its [`TRACK_NEIGHBOURS`] remaining neighbours on each side
/// (local, so lens distortion and a beam origin off the camera's plane do not bend the model),
/// [`TRACK_SIGMAS`] × the neighbours' own robust spread (1.4826 × median absolute residual)
/// apart: along the track in metres of range (plus [`TRACK_FLOOR_M`], or [`TRACK_FLOOR_PX`] of
/// it where that is more), across it in pixels (plus [`TRACK_FLOOR_PX`]), so σ 20 mm ranges
/// near the lens are not strays. Fewer than
/// 2 × [`TRACK_NEIGHBOURS`] + 1 samples: none is judged.
pub fn off_track(s: &[TofSample]) -> Vec<bool> {
    let n = s.len();
    let w = TRACK_NEIGHBOURS;
    if n < 2 * w + 1 {
        return vec![false; n];
    }
    let mut out = gross_strays(s);
    let kept: Vec<usize> = (0..n).filter(|&i| !out[i]).collect();
    let m = kept.len();
    if m < 2 * w + 1 {
        return out;
    }
    let mut d = Vec::with_capacity(2 * w);
    let (mut us, mut vs) = (Vec::with_capacity(2 * w), Vec::with_capacity(2 * w));
    let (mut along, mut perp) = (Vec::with_capacity(2 * w), Vec::with_capacity(2 * w));
    let median = |v: &mut Vec<f64>| {
        v.sort_by(f64::total_cmp);
        0.5 * (v[(v.len() - 1) / 2] + v[v.len() / 2])
    };
    for (r, &i) in kept.iter().enumerate() {
        let lo = r.saturating_sub(w).min(m - 2 * w - 1);
        let idx: Vec<usize> = (lo..lo + 2 * w + 1)
            .filter(|&q| q != r)
            .map(|q| kept[q])
            .collect();
        d.clear();
        d.extend(idx.iter().map(|&j| s[j].d_m));
        us.clear();
        us.extend(idx.iter().map(|&j| s[j].u_px));
        vs.clear();
        vs.extend(idx.iter().map(|&j| s[j].v_px));
        let (Some(fu), Some(fv)) = (fit_hyperbola(&d, &us), fit_hyperbola(&d, &vs)) else {
            continue;
        };
        // A residual split along the track (the pixel's motion per metre of range there,
        // −a/d²) and across it: a range error moves a sample along, in metres; a pad's
        // centroid error across, in pixels. The neighbours' own residuals give each its scale,
        // so σ 20 mm ranges near the lens (10 px) are not strays and 0.2 px there is one.
        let split = |p: &TofSample| {
            let g = [-fu.a / (p.d_m * p.d_m), -fv.a / (p.d_m * p.d_m)];
            let g2 = (g[0] * g[0] + g[1] * g[1]).max(1e-12);
            let e = [p.u_px - fu.eval(p.d_m), p.v_px - fv.eval(p.d_m)];
            let a = (e[0] * g[0] + e[1] * g[1]) / g2;
            let c = (e[0] * g[1] - e[1] * g[0]).abs() / g2.sqrt();
            (a.abs(), c, g2.sqrt())
        };
        along.clear();
        perp.clear();
        for &j in &idx {
            let (a, c, _) = split(&s[j]);
            along.push(a);
            perp.push(c);
        }
        let (sa, sc) = (1.4826 * median(&mut along), 1.4826 * median(&mut perp));
        let (a, c, g) = split(&s[i]);
        let floor_m = TRACK_FLOOR_M.max(TRACK_FLOOR_PX / g);
        if a > TRACK_SIGMAS * sa + floor_m || c > TRACK_SIGMAS * sc + TRACK_FLOOR_PX {
            out[i] = true;
        }
    }
    out
}

/// Each of `s` (sorted by distance) replaced by the track its neighbours and it draw there: a
/// robust `a/d + c` fit (eq. 17–27) of the [`TRACK_NEIGHBOURS`] samples on each side and itself,
/// in u and in v, evaluated at its distance — a local smoother, so the table follows the pads'
/// mean track rather than each centroid's noise or each range's (samples with noisy ranges
/// scatter across the track's order). Fewer than 2 × [`TRACK_NEIGHBOURS`] + 1 samples: as given.
fn smooth_track(s: &[TofSample]) -> Vec<TofSample> {
    let n = s.len();
    let w = TRACK_NEIGHBOURS;
    if n < 2 * w + 1 {
        return s.to_vec();
    }
    (0..n)
        .map(|i| {
            let lo = i.saturating_sub(w).min(n - 2 * w - 1);
            let win = &s[lo..lo + 2 * w + 1];
            let d: Vec<f64> = win.iter().map(|p| p.d_m).collect();
            let us: Vec<f64> = win.iter().map(|p| p.u_px).collect();
            let vs: Vec<f64> = win.iter().map(|p| p.v_px).collect();
            match (fit_hyperbola(&d, &us), fit_hyperbola(&d, &vs)) {
                (Some(fu), Some(fv)) => TofSample {
                    d_m: s[i].d_m,
                    u_px: fu.eval(s[i].d_m),
                    v_px: fv.eval(s[i].d_m),
                },
                _ => s[i],
            }
        })
        .collect()
}

/// What [`TofTable::from_calibration_samples`] did with a sensor's samples.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct TableCleaning {
    /// Usable samples given (finite, positive distance).
    pub samples: usize,
    /// The samples left out as off the track ([`off_track`]), by distance.
    pub left_out: Vec<TofSample>,
    /// Knots of the table written.
    pub knots: usize,
    /// The samples turned back by more than their noise and were smoothed and pooled.
    pub smoothed: bool,
}

impl TableCleaning {
    /// How many samples were left out as off the track.
    pub fn off_track(&self) -> usize {
        self.left_out.len()
    }
}

/// Pool adjacent samples (sorted by distance) until u and v are each monotone in the direction
/// `trend` gives (+1 rising with distance, −1 falling, 0 not held to one) and the distances
/// strictly increasing (over `merge_m`): pool-adjacent-violators, each pool the mean of its
/// samples. A fixed beam's pixel is monotone in distance; a noisy range (σ 20 mm is 10 px near
/// the lens) shuffles the samples' order, and the pooled table is the least-squares monotone
/// one.
fn pool_monotone(s: &[TofSample], trend: [f64; 2], merge_m: f64) -> (Vec<f64>, Vec<f64>, Vec<f64>) {
    // (sum d, sum u, sum v, count)
    let mut pools: Vec<[f64; 4]> = Vec::with_capacity(s.len());
    let mean = |p: &[f64; 4]| (p[0] / p[3], p[1] / p[3], p[2] / p[3]);
    for x in s {
        pools.push([x.d_m, x.u_px, x.v_px, 1.0]);
        while pools.len() >= 2 {
            let (a, b) = (mean(&pools[pools.len() - 2]), mean(&pools[pools.len() - 1]));
            let against = b.0 - a.0 <= merge_m.max(0.0)
                || trend[0] * (b.1 - a.1) < 0.0
                || trend[1] * (b.2 - a.2) < 0.0;
            if !against {
                break;
            }
            let top = pools.pop().expect("two pools");
            let last = pools.last_mut().expect("two pools");
            for k in 0..4 {
                last[k] += top[k];
            }
        }
    }
    let mut d = Vec::with_capacity(pools.len());
    let mut u = Vec::with_capacity(pools.len());
    let mut v = Vec::with_capacity(pools.len());
    for p in &pools {
        let (pd, pu, pv) = mean(p);
        d.push(pd);
        u.push(pu);
        v.push(pv);
    }
    (d, u, v)
}

/// Distance → pixel table of one sensor, with its PCHIP interpolants and fits.
#[derive(Debug, Clone, PartialEq)]
pub struct TofTable {
    /// Sensor number (1-based).
    pub sensor: u8,
    /// Distances (strictly increasing, m).
    pub d_m: Vec<f64>,
    /// u at each distance (px).
    pub u_px: Vec<f64>,
    /// v at each distance (px).
    pub v_px: Vec<f64>,
    u: Pchip,
    v: Pchip,
    /// Robust fit of u(d).
    pub fit_u: Option<HyperbolaFit>,
    /// Robust fit of v(d).
    pub fit_v: Option<HyperbolaFit>,
}

/// The samples with finite values and a positive distance, sorted by distance.
fn finite_by_distance(samples: &[TofSample]) -> Vec<TofSample> {
    let mut s: Vec<TofSample> = samples
        .iter()
        .copied()
        .filter(|x| x.d_m.is_finite() && x.u_px.is_finite() && x.v_px.is_finite() && x.d_m > 0.0)
        .collect();
    s.sort_by(|a, b| a.d_m.total_cmp(&b.d_m));
    s
}

impl TofTable {
    /// Build a table from samples: sorted by distance, samples closer than `merge_m` merged
    /// (averaged), so PCHIP sees strictly increasing knots.
    pub fn from_samples(
        sensor: u8,
        samples: &[TofSample],
        merge_m: f64,
    ) -> Result<Self, TofTableError> {
        let s = finite_by_distance(samples);
        let (mut d, mut u, mut v) = (Vec::new(), Vec::new(), Vec::new());
        let mut i = 0;
        while i < s.len() {
            let mut j = i + 1;
            while j < s.len() && s[j].d_m - s[i].d_m <= merge_m.max(0.0) {
                j += 1;
            }
            let k = (j - i) as f64;
            d.push(s[i..j].iter().map(|x| x.d_m).sum::<f64>() / k);
            u.push(s[i..j].iter().map(|x| x.u_px).sum::<f64>() / k);
            v.push(s[i..j].iter().map(|x| x.v_px).sum::<f64>() / k);
            i = j;
        }
        Self::from_columns(sensor, d, u, v)
    }

    /// Build a calibration run's table from its samples: samples off their neighbours' track
    /// left out ([`off_track`]: stray ranges); if the rest turn back by more than their noise
    /// ([`TofTable::reversal_tolerance_px`]), smoothed along the track ([`smooth_track`]) and
    /// pooled until the table is monotone in
    /// distance ([`pool_monotone`]) along each axis whose trend stands out of the noise (its
    /// change over the table more than 10 × the global robust fit's spread); samples closer
    /// than `merge_m` pooled too. What [`TofTable::from_samples`] would keep of clean samples
    /// it keeps; noisy ranges give a table a replay accepts instead of one that turns back.
    pub fn from_calibration_samples(
        sensor: u8,
        samples: &[TofSample],
        merge_m: f64,
    ) -> Result<(Self, TableCleaning), TofTableError> {
        let s = finite_by_distance(samples);
        let mut report = TableCleaning {
            samples: s.len(),
            ..TableCleaning::default()
        };
        let mut off = off_track(&s).into_iter();
        let (left_out, kept): (Vec<TofSample>, Vec<TofSample>) =
            s.iter().partition(|_| off.next().unwrap_or(false));
        report.left_out = left_out;
        // Samples that already draw a monotone track (within their noise and well within what a
        // replay accepts, as a clean run's do) are the table as they are, the paper's (eq.
        // 18–27); only a track that turns back is smoothed and pooled.
        let raw = Self::from_samples(sensor, &kept, merge_m)?;
        let rev = raw.reversal_px();
        if rev <= raw.reversal_tolerance_px() && rev <= 0.5 * MAX_TABLE_REVERSAL_PX {
            report.knots = raw.d_m.len();
            return Ok((raw, report));
        }
        report.smoothed = true;
        let d: Vec<f64> = kept.iter().map(|x| x.d_m).collect();
        let trend = [|x: &TofSample| x.u_px, |x: &TofSample| x.v_px].map(|axis| {
            let vals: Vec<f64> = kept.iter().map(axis).collect();
            let (Some(f), Some(&d0), Some(&d1)) = (fit_hyperbola(&d, &vals), d.first(), d.last())
            else {
                return 0.0;
            };
            let res: Vec<f64> = d
                .iter()
                .zip(&vals)
                .map(|(&di, &vi)| (vi - f.eval(di)).abs())
                .collect();
            let spread = 1.4826 * crate::time_offset::median(res);
            let change = f.a * (1.0 / d1 - 1.0 / d0);
            if change.abs() > 10.0 * spread.max(0.01) {
                change.signum()
            } else {
                0.0
            }
        });
        let (d, u, v) = pool_monotone(&smooth_track(&kept), trend, merge_m);
        report.knots = d.len();
        Ok((Self::from_columns(sensor, d, u, v)?, report))
    }

    /// Build from stored columns (calib.toml), distances strictly increasing.
    pub fn from_columns(
        sensor: u8,
        d: Vec<f64>,
        u: Vec<f64>,
        v: Vec<f64>,
    ) -> Result<Self, TofTableError> {
        if d.len() < 2 {
            return Err(TofTableError::TooFewSamples {
                sensor,
                got: d.len(),
                need: 2,
            });
        }
        let up = Pchip::new(&d, &u).map_err(|source| TofTableError::Pchip { sensor, source })?;
        let vp = Pchip::new(&d, &v).map_err(|source| TofTableError::Pchip { sensor, source })?;
        let fit_u = fit_hyperbola(&d, &u);
        let fit_v = fit_hyperbola(&d, &v);
        Ok(Self {
            sensor,
            d_m: d,
            u_px: u,
            v_px: v,
            u: up,
            v: vp,
            fit_u,
            fit_v,
        })
    }

    /// Pixel of the touch point at distance `d` (PCHIP; extrapolated past the ends).
    pub fn pixel_at(&self, d: f64) -> (f64, f64) {
        (self.u.eval(d), self.v.eval(d))
    }

    /// Pixel of the touch point at distance `d`, only within the table's measured range: `None`
    /// past either end, where the PCHIP would extrapolate its end cubic (a table calibrated over
    /// 0.3–2 m says nothing reliable about 3 m).
    pub fn pixel_within(&self, d: f64) -> Option<(f64, f64)> {
        let (lo, hi) = self.domain();
        (d.is_finite() && d >= lo && d <= hi).then(|| self.pixel_at(d))
    }

    /// Distance range covered by the table.
    pub fn domain(&self) -> (f64, f64) {
        self.u.domain()
    }

    /// True when u and v are each monotone over the table (they must be, for a fixed beam).
    pub fn is_monotone(&self) -> bool {
        self.reversal_px() == 0.0
    }

    /// The largest step (px) of u or v against its overall trend: 0 for a monotone table. A fixed
    /// beam's pixel is monotone in distance, so a reversal larger than the samples' noise means a
    /// pad mistaken or a beam moved; one within the noise is only noise.
    pub fn reversal_px(&self) -> f64 {
        let rev = |a: &[f64]| {
            let s = if a.last() >= a.first() { 1.0 } else { -1.0 };
            let mut top = f64::NEG_INFINITY;
            let mut worst = 0.0f64;
            for &x in a {
                top = top.max(s * x);
                worst = worst.max(top - s * x);
            }
            worst
        };
        rev(&self.u_px).max(rev(&self.v_px))
    }

    /// The reversal (px) beyond which the table is not monotone for its samples' noise: three
    /// times the worse fit RMSE, and at least 0.05 px.
    pub fn reversal_tolerance_px(&self) -> f64 {
        let rmse = [self.fit_u, self.fit_v]
            .iter()
            .flatten()
            .map(|f| f.rmse_px)
            .fold(0.0, f64::max);
        (3.0 * rmse).max(0.05)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn fit_recovers_exact_hyperbola() {
        let d: Vec<f64> = (0..30).map(|i| 0.3 + 0.05 * i as f64).collect();
        let u: Vec<f64> = d.iter().map(|d| 44.42 / d + 258.77).collect();
        let f = fit_hyperbola(&d, &u).unwrap();
        assert!((f.a - 44.42).abs() < 1e-9 && (f.c - 258.77).abs() < 1e-9);
        assert!(f.rmse_px < 1e-9);
    }

    #[test]
    fn fit_ignores_gross_outliers() {
        let d: Vec<f64> = (0..30).map(|i| 0.3 + 0.05 * i as f64).collect();
        let mut u: Vec<f64> = d.iter().map(|d| -40.0 / d + 250.0).collect();
        u[3] += 30.0;
        u[17] -= 50.0;
        let f = fit_hyperbola(&d, &u).unwrap();
        assert!((f.a + 40.0).abs() < 1e-6, "a = {}", f.a);
        assert!((f.c - 250.0).abs() < 1e-6, "c = {}", f.c);
    }

    #[test]
    fn table_merges_duplicates_and_interpolates() {
        let mut s: Vec<TofSample> = (0..20)
            .map(|i| {
                let d = 0.3 + 0.1 * i as f64;
                TofSample {
                    d_m: d,
                    u_px: 44.0 / d + 258.0,
                    v_px: -44.0 / d + 252.0,
                }
            })
            .collect();
        s.push(s[5]);
        let t = TofTable::from_samples(1, &s, 1e-6).unwrap();
        assert_eq!(t.d_m.len(), 20);
        assert!(t.is_monotone());
        assert_eq!(t.reversal_px(), 0.0);
        let (u, v) = t.pixel_at(0.95);
        assert!((u - (44.0 / 0.95 + 258.0)).abs() < 0.05);
        assert!((v - (-44.0 / 0.95 + 252.0)).abs() < 0.05);
    }

    #[test]
    fn reversal_measures_the_step_against_the_trend() {
        let mk = |bump: f64| {
            let s: Vec<TofSample> = (0..20)
                .map(|i| {
                    let d = 0.3 + 0.1 * i as f64;
                    TofSample {
                        d_m: d,
                        // u falls with distance; sample 12 is pushed back up by `bump`.
                        u_px: 44.0 / d + 258.0 + if i == 12 { bump } else { 0.0 },
                        v_px: 252.0 - 44.0 / d,
                    }
                })
                .collect();
            TofTable::from_samples(1, &s, 1e-6).unwrap()
        };
        // Between d = 1.4 and 1.5 u falls by 44/1.4 − 44/1.5 = 2.095 px: a 2.5 px bump at 1.5 m
        // rises 0.405 px above the sample before it.
        let t = mk(2.5);
        assert!(!t.is_monotone());
        assert!((t.reversal_px() - (2.5 - (44.0 / 1.4 - 44.0 / 1.5))).abs() < 1e-9);
        let tiny = mk(2.1);
        assert!(tiny.reversal_px() < 0.01 && tiny.reversal_px() > 0.0);
        assert!(tiny.reversal_px() < tiny.reversal_tolerance_px());
    }

    /// A calibration rise of `n` samples from 0.3 to 2 m: u = a_u/d + c_u, v = a_v/d + c_v of
    /// the true distance, the recorded distance off by Gaussian `sigma_m`, the pixels by 0.2 px;
    /// samples listed in `stray` read a distance drawn from 0.1–12 m instead.
    fn rise(n: usize, a: [f64; 2], sigma_m: f64, stray: &[usize], seed: u64) -> Vec<TofSample> {
        use rand::{Rng, SeedableRng};
        use rand_distr::{Distribution, Normal};
        let mut rng = rand::rngs::StdRng::seed_from_u64(seed);
        let nd = Normal::new(0.0, sigma_m.max(1e-12)).unwrap();
        let np = Normal::new(0.0, 0.2).unwrap();
        (0..n)
            .map(|i| {
                let d = 0.3 + 1.7 * i as f64 / (n - 1) as f64;
                let read = if stray.contains(&i) {
                    rng.gen_range(0.1..12.0)
                } else {
                    d + if sigma_m > 0.0 {
                        nd.sample(&mut rng)
                    } else {
                        0.0
                    }
                };
                TofSample {
                    d_m: read,
                    u_px: a[0] / d + 258.0 + np.sample(&mut rng),
                    v_px: a[1] / d + 252.0 + np.sample(&mut rng),
                }
            })
            .collect()
    }

    #[test]
    fn stray_ranges_are_off_the_track_and_clean_samples_are_not() {
        let stray = [7, 30, 31, 55, 70];
        for seed in 0..5 {
            let mut s = rise(80, [44.0, -44.0], 0.0, &stray, seed);
            let truth: Vec<bool> = (0..80).map(|i| stray.contains(&i)).collect();
            let mut both: Vec<(TofSample, bool)> = s.iter().copied().zip(truth).collect();
            both.sort_by(|a, b| a.0.d_m.total_cmp(&b.0.d_m));
            s = both.iter().map(|x| x.0).collect();
            let off = off_track(&s);
            for (k, (x, is_stray)) in both.iter().enumerate() {
                // A stray reading within 5 mm of the truth is not off anything.
                let d_true = 44.0 / (x.u_px - 258.0);
                let far = (x.d_m - d_true).abs() > 0.005;
                if *is_stray && far {
                    assert!(off[k], "seed {seed}: stray sample at {:.3} m kept", x.d_m);
                }
                if !is_stray {
                    assert!(
                        !off[k],
                        "seed {seed}: clean sample at {:.3} m left out",
                        x.d_m
                    );
                }
            }
        }
        // Noisy ranges (σ 20 mm) are noise, not strays: few if any left out.
        let s = {
            let mut s = rise(120, [44.0, 44.0], 0.02, &[], 9);
            s.sort_by(|a, b| a.d_m.total_cmp(&b.d_m));
            s
        };
        let n_off = off_track(&s).iter().filter(|&&o| o).count();
        assert!(n_off <= 2, "{n_off} of 120 noisy samples called strays");
    }

    #[test]
    fn a_noisy_rise_gives_a_monotone_table_close_to_the_beams_track() {
        let stray = [12, 40, 41, 77];
        for seed in 0..3 {
            let s = rise(90, [44.0, -46.0], 0.02, &stray, seed);
            // As the samples come, the table turns back by pixels: a replay would refuse it.
            let raw = TofTable::from_samples(1, &s, 1e-6).unwrap();
            assert!(raw.reversal_px() > 5.0, "{}", raw.reversal_px());
            let (t, c) = TofTable::from_calibration_samples(1, &s, 1e-6).unwrap();
            assert_eq!(c.samples, 90);
            assert!(
                c.off_track() >= 3 && c.off_track() <= 6,
                "seed {seed}: {c:?}"
            );
            assert!(c.smoothed);
            assert_eq!(t.reversal_px(), 0.0, "pooled monotone");
            assert!(c.knots >= 10 && c.knots < 90, "{c:?}");
            let (lo, hi) = t.domain();
            assert!(
                lo > 0.2 && hi < 2.1,
                "no stray widens the domain: {lo}..{hi}"
            );
            // The table follows the track as far as the ranges tell it: the mean of the 17
            // samples around a distance has σ 20 / √17 = 4.9 mm, so within 15 mm of range
            // (|du/dd| × 15 mm: 2.6 px at 0.5 m, 0.2 px at 1.9 m) and 0.3 px of centroid noise.
            for d in [0.5, 0.8, 1.2, 1.6, 1.9] {
                let (u, v) = t.pixel_at(d);
                let tol = |a: f64| a.abs() / (d * d) * 0.015 + 0.3;
                assert!(
                    (u - (44.0 / d + 258.0)).abs() < tol(44.0),
                    "seed {seed}: u({d}) = {u}"
                );
                assert!(
                    (v - (-46.0 / d + 252.0)).abs() < tol(46.0),
                    "seed {seed}: v({d}) = {v}"
                );
            }
        }
    }

    #[test]
    fn clean_samples_are_the_table_as_they_came() {
        let s = rise(60, [44.0, -44.0], 0.0, &[], 4);
        let (t, c) = TofTable::from_calibration_samples(1, &s, 1e-6).unwrap();
        assert_eq!(
            (c.off_track(), c.smoothed, c.knots),
            (0, false, 60),
            "{c:?}"
        );
        assert_eq!(t, TofTable::from_samples(1, &s, 1e-6).unwrap());
    }

    #[test]
    fn an_axis_without_a_trend_is_not_held_to_one() {
        // A beam on the optical axis: u does not move with distance, only its noise does.
        // Held to a direction, its noise would pool the whole table into a few knots.
        let s = rise(90, [0.0, 44.0], 0.02, &[], 1);
        let (t, c) = TofTable::from_calibration_samples(1, &s, 1e-6).unwrap();
        assert!(c.smoothed && c.knots >= 10, "{c:?}");
        assert_eq!(t.reversal_px().min(1.0), t.reversal_px(), "u's noise only");
        for d in [0.6, 1.0, 1.5] {
            let (u, v) = t.pixel_at(d);
            assert!((u - 258.0).abs() < 0.3, "u({d}) = {u}");
            assert!(
                (v - (44.0 / d + 252.0)).abs() < 44.0 / (d * d) * 0.015 + 0.3,
                "v({d}) = {v}"
            );
        }
    }

    #[test]
    fn too_few_samples_is_an_error() {
        let s = [TofSample {
            d_m: 1.0,
            u_px: 1.0,
            v_px: 1.0,
        }];
        assert!(matches!(
            TofTable::from_samples(2, &s, 0.0),
            Err(TofTableError::TooFewSamples { sensor: 2, .. })
        ));
    }
}
