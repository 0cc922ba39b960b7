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

impl TofTable {
    /// Build a table from samples: sorted by distance, samples closer than `merge_m` merged
    /// (averaged), so PCHIP sees strictly increasing knots.
    pub fn from_samples(
        sensor: u8,
        samples: &[TofSample],
        merge_m: f64,
    ) -> Result<Self, TofTableError> {
        let mut s: Vec<TofSample> = samples
            .iter()
            .copied()
            .filter(|x| {
                x.d_m.is_finite() && x.u_px.is_finite() && x.v_px.is_finite() && x.d_m > 0.0
            })
            .collect();
        s.sort_by(|a, b| a.d_m.total_cmp(&b.d_m));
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
