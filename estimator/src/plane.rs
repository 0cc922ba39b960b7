//! The deck plane in the camera frame from ToF touch points: least squares over every valid
//! sensor with residual-based outlier rejection (the paper's eq. 36–39 uses three in a cross product).

use nalgebra::{Matrix3, Vector3};

/// A plane `n · p = offset` in the camera frame, `n` unit, oriented away from the camera (n.z > 0).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct DeckPlane {
    /// Unit normal, pointing away from the camera (into the platform, the tag's +z).
    pub normal: Vector3<f64>,
    /// Signed distance of the plane from the camera centre along `normal` (m, > 0 in front).
    pub offset: f64,
}

impl DeckPlane {
    /// Plane through `p` with normal `n` (re-oriented so n.z > 0).
    pub fn from_point_normal(p: Vector3<f64>, n: Vector3<f64>) -> Option<Self> {
        let mut n = n.try_normalize(1e-15)?;
        if n.z < 0.0 {
            n = -n;
        }
        Some(Self {
            normal: n,
            offset: n.dot(&p),
        })
    }

    /// Signed distance of `p` from the plane (m).
    pub fn distance(&self, p: &Vector3<f64>) -> f64 {
        self.normal.dot(p) - self.offset
    }

    /// Intersection of the ray `t · dir` (t > 0) from the camera centre with the plane (eq. 46–53).
    pub fn intersect_ray(&self, dir: &Vector3<f64>) -> Option<Vector3<f64>> {
        let den = self.normal.dot(dir);
        if den.abs() < 1e-12 {
            return None;
        }
        let t = self.offset / den;
        (t > 0.0).then(|| dir * t)
    }

    /// Intersection of a beam `origin + s · dir` (s > 0) with the plane: the range it would read.
    pub fn beam_range(&self, origin: &Vector3<f64>, dir: &Vector3<f64>) -> Option<f64> {
        let den = self.normal.dot(dir);
        if den.abs() < 1e-12 {
            return None;
        }
        let s = (self.offset - self.normal.dot(origin)) / den;
        (s > 0.0).then_some(s)
    }

    /// Tilt of the plane: angle between its normal and the optical axis (rad).
    pub fn tilt(&self) -> f64 {
        self.normal.z.clamp(-1.0, 1.0).acos()
    }
}

/// Total-least-squares plane through ≥ 3 points (smallest singular direction of the scatter).
pub fn fit_plane(points: &[Vector3<f64>]) -> Option<DeckPlane> {
    if points.len() < 3 {
        return None;
    }
    let c = points.iter().fold(Vector3::zeros(), |a, p| a + p) / points.len() as f64;
    let mut s = Matrix3::zeros();
    for p in points {
        let d = p - c;
        s += d * d.transpose();
    }
    let eig = s.symmetric_eigen();
    let (imin, _) = eig
        .eigenvalues
        .iter()
        .enumerate()
        .min_by(|a, b| a.1.total_cmp(b.1))?;
    // Degenerate (collinear) points: the two smallest eigenvalues both vanish.
    let mut ev: Vec<f64> = eig.eigenvalues.iter().copied().collect();
    ev.sort_by(f64::total_cmp);
    if ev[1] <= 1e-14 * ev[2].max(1e-30) {
        return None;
    }
    DeckPlane::from_point_normal(c, eig.eigenvectors.column(imin).into_owned())
}

/// Lower-tail standard-normal quantile Φ⁻¹(p) for 0 < p < 1 (Acklam's rational approximation,
/// relative error < 1.2e-9).
pub fn normal_quantile(p: f64) -> f64 {
    const A: [f64; 6] = [
        -3.969683028665376e+01,
        2.209460984245205e+02,
        -2.759285104469687e+02,
        1.383_577_518_672_69e+02,
        -3.066479806614716e+01,
        2.506628277459239e+00,
    ];
    const B: [f64; 5] = [
        -5.447609879822406e+01,
        1.615858368580409e+02,
        -1.556989798598866e+02,
        6.680131188771972e+01,
        -1.328068155288572e+01,
    ];
    const C: [f64; 6] = [
        -7.784894002430293e-03,
        -3.223964580411365e-01,
        -2.400758277161838e+00,
        -2.549732539343734e+00,
        4.374664141464968e+00,
        2.938163982698783e+00,
    ];
    const D: [f64; 4] = [
        7.784695709041462e-03,
        3.224671290700398e-01,
        2.445134137142996e+00,
        3.754408661907416e+00,
    ];
    if !(p > 0.0 && p < 1.0) {
        return if p <= 0.0 {
            f64::NEG_INFINITY
        } else {
            f64::INFINITY
        };
    }
    let tail = |q: f64| {
        let q = (-2.0 * q.ln()).sqrt();
        (((((C[0] * q + C[1]) * q + C[2]) * q + C[3]) * q + C[4]) * q + C[5])
            / ((((D[0] * q + D[1]) * q + D[2]) * q + D[3]) * q + 1.0)
    };
    const P_LOW: f64 = 0.02425;
    if p < P_LOW {
        tail(p)
    } else if p > 1.0 - P_LOW {
        -tail(1.0 - p)
    } else {
        let q = p - 0.5;
        let r = q * q;
        (((((A[0] * r + A[1]) * r + A[2]) * r + A[3]) * r + A[4]) * r + A[5]) * q
            / (((((B[0] * r + B[1]) * r + B[2]) * r + B[3]) * r + B[4]) * r + 1.0)
    }
}

/// Upper quantile of χ² with `k` degrees of freedom: P(χ²ₖ > x) = `alpha`. Exact for k = 1
/// (the square of a two-sided normal quantile), Wilson–Hilferty beyond (within 2 % for k ≥ 2).
pub fn chi2_upper_quantile(k: usize, alpha: f64) -> f64 {
    if k <= 1 {
        return normal_quantile(alpha / 2.0).powi(2);
    }
    let z = -normal_quantile(alpha);
    let a = 2.0 / (9.0 * k as f64);
    k as f64 * (1.0 - a + z * a.sqrt()).powi(3).max(0.0)
}

/// Noise of the touch points, for the plane's consistency test.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PlaneNoise {
    /// σ of one touch point along its beam, quantisation included (m).
    pub sigma_m: f64,
    /// Probability that a plane whose points carry only this noise is flagged (false reject).
    pub false_reject: f64,
}

impl PlaneNoise {
    /// Gaussian noise of σ `sigma_m` plus rounding to a grid of `quantum_m` (uniform, q²/12).
    pub fn new(sigma_m: f64, quantum_m: f64, false_reject: f64) -> Self {
        Self {
            sigma_m: (sigma_m.powi(2) + quantum_m.powi(2) / 12.0).sqrt(),
            false_reject,
        }
    }

    /// Largest residual norm √SSR that `n` points of this noise reach with probability
    /// `1 − false_reject` (m): SSR/σ² is χ² with n − 3 degrees of freedom. For four points that
    /// is one degree of freedom, so the bound is z(1 − α/2)·σ (2.58 σ at α = 1 %).
    pub fn residual_bound_m(&self, n: usize) -> f64 {
        if n <= 3 {
            return f64::INFINITY;
        }
        self.sigma_m * chi2_upper_quantile(n - 3, self.false_reject).sqrt()
    }
}

/// √(sum of squared distances) of `points` from their total-least-squares plane (m).
pub fn residual_norm(points: &[Vector3<f64>]) -> Option<f64> {
    let p = fit_plane(points)?;
    Some(
        points
            .iter()
            .map(|q| p.distance(q).powi(2))
            .sum::<f64>()
            .sqrt(),
    )
}

/// The range σ learned from the residual norms of recent four-point planes: each is |N(0, σ²)|
/// for a consistent plane (one degree of freedom), so σ ≈ median / 0.6745, which a minority of
/// frames with a bad sensor cannot move far.
#[derive(Debug, Clone, Default)]
pub struct PlaneNoiseLearner {
    norms: std::collections::VecDeque<f64>,
}

impl PlaneNoiseLearner {
    /// Residual norms kept (the most recent).
    pub const WINDOW: usize = 200;
    /// Fewest norms before a σ is given.
    pub const MIN_SAMPLES: usize = 8;

    /// Add the residual norm of one four-point plane (m); non-finite values are ignored.
    pub fn push(&mut self, norm_m: f64) {
        if !norm_m.is_finite() {
            return;
        }
        if self.norms.len() == Self::WINDOW {
            self.norms.pop_front();
        }
        self.norms.push_back(norm_m.abs());
    }

    /// σ of one range (m), once [`Self::MIN_SAMPLES`] planes were seen.
    pub fn sigma_m(&self) -> Option<f64> {
        if self.norms.len() < Self::MIN_SAMPLES {
            return None;
        }
        let mut v: Vec<f64> = self.norms.iter().copied().collect();
        let mid = v.len() / 2;
        let (_, m, _) = v.select_nth_unstable_by(mid, f64::total_cmp);
        Some(*m / 0.674_489_75)
    }
}

/// A plane fit and which points it kept.
#[derive(Debug, Clone, PartialEq)]
pub struct PlaneFit {
    /// The plane.
    pub plane: DeckPlane,
    /// For each input point, whether it was kept.
    pub inliers: Vec<bool>,
    /// RMS distance of the kept points (m).
    pub rms_m: f64,
    /// √(sum of squared distances) of the kept points (m): for four points, |uᵀe| of the one
    /// residual direction u, whatever the rig's layout.
    pub residual_norm_m: f64,
    /// False when the kept points disagree beyond their noise and no single point can be
    /// blamed (four points, one bad: every three of them make a perfect plane).
    pub consistent: bool,
}

/// Fit a plane to touch points with outlier rejection.
///
/// While five or more points remain, each point is tested against the plane of the others
/// (leave-one-out) and the worst is dropped if its residual exceeds `outlier_m` (or, when the
/// noise is larger, the `false_reject` quantile of a leave-one-out residual, taken as √2 σ).
/// Then the kept points are tested together: with n ≥ 4 their residual norm must stay within
/// [`PlaneNoise::residual_bound_m`], else the fit is flagged `consistent = false` (with four
/// points a single outlier cannot be identified); three points always make a plane.
pub fn fit_plane_robust(
    points: &[Vector3<f64>],
    outlier_m: f64,
    noise: &PlaneNoise,
) -> Option<PlaneFit> {
    let loo_m = outlier_m
        .max(-normal_quantile(noise.false_reject / 2.0) * noise.sigma_m * std::f64::consts::SQRT_2);
    let mut keep = vec![true; points.len()];
    loop {
        let idx: Vec<usize> = (0..points.len()).filter(|i| keep[*i]).collect();
        if idx.len() < 5 {
            break;
        }
        let mut worst: Option<(usize, f64)> = None;
        for &i in &idx {
            let others: Vec<Vector3<f64>> = idx
                .iter()
                .filter(|j| **j != i)
                .map(|j| points[*j])
                .collect();
            if let Some(p) = fit_plane(&others) {
                let r = p.distance(&points[i]).abs();
                if worst.is_none_or(|(_, w)| r > w) {
                    worst = Some((i, r));
                }
            }
        }
        match worst {
            Some((i, r)) if r > loo_m => keep[i] = false,
            _ => break,
        }
    }
    let kept: Vec<Vector3<f64>> = points
        .iter()
        .zip(&keep)
        .filter(|(_, k)| **k)
        .map(|(p, _)| *p)
        .collect();
    let plane = fit_plane(&kept)?;
    let ssr = kept.iter().map(|p| plane.distance(p).powi(2)).sum::<f64>();
    let residual_norm_m = ssr.sqrt();
    Some(PlaneFit {
        plane,
        inliers: keep,
        rms_m: (ssr / kept.len() as f64).sqrt(),
        residual_norm_m,
        consistent: residual_norm_m <= noise.residual_bound_m(kept.len()),
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;

    fn plane_points(n: Vector3<f64>, offset: f64, xy: &[(f64, f64)]) -> Vec<Vector3<f64>> {
        // Points on n·p = offset at given (x, y).
        xy.iter()
            .map(|&(x, y)| Vector3::new(x, y, (offset - n.x * x - n.y * y) / n.z))
            .collect()
    }

    /// The default noise model: σ 5 mm on a 1 mm grid, 1 % false rejects.
    fn mm_noise() -> PlaneNoise {
        PlaneNoise::new(0.005, 0.001, 0.01)
    }

    /// Standard normal draws (Box–Muller), seeded.
    struct Gauss(rand::rngs::StdRng);
    impl Gauss {
        fn new(seed: u64) -> Self {
            use rand::SeedableRng;
            Self(rand::rngs::StdRng::seed_from_u64(seed))
        }
        fn uniform(&mut self) -> f64 {
            use rand::Rng;
            self.0.gen::<f64>()
        }
        fn normal(&mut self) -> f64 {
            let u = self.uniform().max(1e-300);
            (-2.0 * u.ln()).sqrt() * (std::f64::consts::TAU * self.uniform()).cos()
        }
    }

    /// The paper's rig: four beams along +z at (±a, ±a), a = 0.137 m / √2.
    const RIG: [(f64, f64); 4] = [
        (0.0969, -0.0969),
        (0.0969, 0.0969),
        (-0.0969, 0.0969),
        (-0.0969, -0.0969),
    ];

    /// Touch points of the rig on a random deck (tilt ≤ 12°, 0.5–3 m) with ranges carrying
    /// Gaussian noise `sigma` rounded to `quantum`; sensor `bad` (if any) reads `bad_m` long.
    fn noisy_touch_points(
        g: &mut Gauss,
        sigma: f64,
        quantum: f64,
        bad: Option<(usize, f64)>,
    ) -> Vec<Vector3<f64>> {
        let tilt = 12f64.to_radians() * g.uniform();
        let az = std::f64::consts::TAU * g.uniform();
        let n = Vector3::new(tilt.sin() * az.cos(), tilt.sin() * az.sin(), tilt.cos());
        let plane =
            DeckPlane::from_point_normal(Vector3::new(0.0, 0.0, 0.5 + 2.5 * g.uniform()), n)
                .unwrap();
        RIG.iter()
            .enumerate()
            .map(|(i, &(x, y))| {
                let o = Vector3::new(x, y, 0.0);
                let mut d = plane.beam_range(&o, &Vector3::z()).unwrap() + sigma * g.normal();
                if quantum > 0.0 {
                    d = (d / quantum).round() * quantum;
                }
                if let Some((k, e)) = bad.filter(|(k, _)| *k == i) {
                    let _ = k;
                    d += e;
                }
                o + Vector3::z() * d
            })
            .collect()
    }

    #[test]
    fn normal_and_chi2_quantiles_match_tables() {
        assert!((normal_quantile(0.005) + 2.575_829_3).abs() < 1e-6);
        assert!((normal_quantile(0.975) - 1.959_964_0).abs() < 1e-6);
        assert!(normal_quantile(0.5).abs() < 1e-12);
        assert!((normal_quantile(0.1) + 1.281_551_6).abs() < 1e-6);
        // χ²₁(0.99) = 6.635, χ²₂(0.99) = 9.210, χ²₅(0.95) = 11.070.
        assert!((chi2_upper_quantile(1, 0.01) - 6.634_897).abs() < 1e-4);
        assert!((chi2_upper_quantile(2, 0.01) / 9.210_340 - 1.0).abs() < 0.02);
        assert!((chi2_upper_quantile(5, 0.05) / 11.070_50 - 1.0).abs() < 0.02);
    }

    /// Monte-Carlo: consistent four-point planes with Gaussian range noise σ are flagged at the
    /// stated 1 % (a little less: the perpendicular noise is σ·cos tilt), where the old fixed
    /// 7.5 mm max-residual bound threw away a third of them at σ 20 mm.
    #[test]
    fn four_point_false_reject_rate_is_the_stated_one() {
        let trials = 20_000;
        for (sigma, quantum) in [(0.020, 0.001), (0.005, 0.001), (0.020, 0.010)] {
            let noise = PlaneNoise::new(sigma, quantum, 0.01);
            let mut g = Gauss::new(17);
            let (mut flagged, mut old_flagged) = (0usize, 0usize);
            for _ in 0..trials {
                let pts = noisy_touch_points(&mut g, sigma, quantum, None);
                let f = fit_plane_robust(&pts, 0.03, &noise).unwrap();
                flagged += usize::from(!f.consistent);
                let max_r = pts
                    .iter()
                    .map(|p| f.plane.distance(p).abs())
                    .fold(0.0, f64::max);
                old_flagged += usize::from(max_r > 0.03 / 4.0);
            }
            let rate = flagged as f64 / trials as f64;
            let old = old_flagged as f64 / trials as f64;
            assert!(
                (0.006..=0.012).contains(&rate),
                "σ {sigma} q {quantum}: {:.2} % flagged",
                100.0 * rate
            );
            if sigma >= 0.02 {
                assert!(old > 0.3, "old rule flagged {:.1} %", 100.0 * old);
            }
        }
    }

    /// The defaults still suit exact and 1 mm-quantised ToF: no false rejects from rounding alone.
    #[test]
    fn quantisation_alone_is_never_flagged_with_the_defaults() {
        let mut g = Gauss::new(3);
        for _ in 0..5_000 {
            let pts = noisy_touch_points(&mut g, 0.0, 0.001, None);
            assert!(
                fit_plane_robust(&pts, 0.03, &mm_noise())
                    .unwrap()
                    .consistent
            );
        }
    }

    /// One sensor off by ten σ among four is still caught nearly always: its residual norm is
    /// half its error on the paper's square rig (5 σ against a 2.58 σ bound), a little less
    /// since the total-least-squares plane leans towards it (measured 95.6 % at σ 20 mm).
    #[test]
    fn one_point_ten_sigma_off_is_flagged() {
        for (sigma, quantum) in [(0.020, 0.001), (0.005, 0.001)] {
            let noise = PlaneNoise::new(sigma, quantum, 0.01);
            let mut g = Gauss::new(5);
            let trials = 4_000;
            let mut caught = 0;
            for t in 0..trials {
                let sign = if t % 2 == 0 { 1.0 } else { -1.0 };
                let pts =
                    noisy_touch_points(&mut g, sigma, quantum, Some((t % 4, sign * 10.0 * sigma)));
                caught += usize::from(!fit_plane_robust(&pts, 0.03, &noise).unwrap().consistent);
            }
            let rate = caught as f64 / trials as f64;
            assert!(rate >= 0.94, "σ {sigma}: caught {:.1} %", 100.0 * rate);
        }
        // And the default's 1 mm grid with exact ranges catches a 30 mm outlier every time.
        let mut g = Gauss::new(6);
        for k in 0..4 {
            let pts = noisy_touch_points(&mut g, 0.0, 0.001, Some((k, 0.03)));
            assert!(
                !fit_plane_robust(&pts, 0.03, &mm_noise())
                    .unwrap()
                    .consistent
            );
        }
    }

    #[test]
    fn the_learned_sigma_is_the_noise_and_ignores_a_minority_of_bad_frames() {
        let mut g = Gauss::new(8);
        let mut l = PlaneNoiseLearner::default();
        for k in 0..PlaneNoiseLearner::WINDOW {
            assert_eq!(l.sigma_m().is_some(), k >= PlaneNoiseLearner::MIN_SAMPLES);
            // One frame in ten with a sensor 0.5–2 m off (a wild reading).
            let bad = (k % 10 == 3).then(|| (k % 4, 0.5 + 1.5 * g.uniform()));
            let pts = noisy_touch_points(&mut g, 0.02, 0.001, bad);
            l.push(residual_norm(&pts).unwrap());
        }
        let s = l.sigma_m().unwrap();
        assert!((0.017..0.025).contains(&s), "learned σ {s}");
    }

    proptest! {
        #[test]
        fn recovers_random_planes(nx in -0.4f64..0.4, ny in -0.4f64..0.4, off in 0.3f64..5.0) {
            let n = Vector3::new(nx, ny, 1.0).normalize();
            let pts = plane_points(n, off, &[(0.097, -0.097), (0.097, 0.097), (-0.097, 0.097), (-0.097, -0.097)]);
            let p = fit_plane(&pts).unwrap();
            prop_assert!((p.normal - n).norm() < 1e-9);
            prop_assert!((p.offset - off).abs() < 1e-9);
        }
    }

    #[test]
    fn rejects_one_outlier_among_five() {
        let n = Vector3::new(0.1, -0.05, 1.0).normalize();
        let mut pts = plane_points(
            n,
            1.5,
            &[
                (0.1, -0.1),
                (0.1, 0.1),
                (-0.1, 0.1),
                (-0.1, -0.1),
                (0.0, 0.12),
            ],
        );
        pts[2].z += 0.08;
        let f = fit_plane_robust(&pts, 0.01, &mm_noise()).unwrap();
        assert_eq!(f.inliers, vec![true, true, false, true, true]);
        assert!((f.plane.normal - n).norm() < 1e-9);
        assert!(f.consistent);
    }

    #[test]
    fn four_points_with_one_outlier_are_flagged_inconsistent() {
        let n = Vector3::new(0.1, -0.05, 1.0).normalize();
        let mut pts = plane_points(
            n,
            1.5,
            &[(0.1, -0.1), (0.1, 0.1), (-0.1, 0.1), (-0.1, -0.1)],
        );
        assert!(
            fit_plane_robust(&pts, 0.01, &mm_noise())
                .unwrap()
                .consistent
        );
        pts[1].z += 0.05;
        assert!(
            !fit_plane_robust(&pts, 0.01, &mm_noise())
                .unwrap()
                .consistent
        );
    }

    #[test]
    fn three_points_make_a_plane_and_collinear_do_not() {
        let n = Vector3::new(0.0, 0.2, 1.0).normalize();
        let pts = plane_points(n, 2.0, &[(0.1, -0.1), (0.1, 0.1), (-0.1, 0.1)]);
        let f = fit_plane_robust(&pts, 0.001, &mm_noise()).unwrap();
        assert!((f.plane.normal - n).norm() < 1e-9);
        let line = [
            Vector3::new(0.0, 0.0, 1.0),
            Vector3::new(0.1, 0.0, 1.0),
            Vector3::new(0.2, 0.0, 1.0),
        ];
        assert!(fit_plane(&line).is_none());
    }

    #[test]
    fn ray_and_beam_intersections() {
        let p =
            DeckPlane::from_point_normal(Vector3::new(0.0, 0.0, 2.0), Vector3::new(0.0, 0.0, -1.0))
                .unwrap();
        assert!(p.normal.z > 0.0);
        let hit = p.intersect_ray(&Vector3::new(0.5, 0.0, 1.0)).unwrap();
        assert!((hit - Vector3::new(1.0, 0.0, 2.0)).norm() < 1e-12);
        let r = p
            .beam_range(&Vector3::new(0.1, 0.1, 0.0), &Vector3::z())
            .unwrap();
        assert!((r - 2.0).abs() < 1e-12);
    }
}
