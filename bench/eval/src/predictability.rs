//! How predictable a sea-state profile is: an upper bound on the quiescent-window precision that
//! ANY predictor can reach on it, printed beside the deck-motion predictor's own figures by
//! `crhf bench accuracy --predictor`. Beyond the paper; no paper equations.
//!
//! The sea-state segments are seeded sums of many random-phase sinusoids, i.e. (very nearly)
//! Gaussian processes. For a Gaussian process the best forecast of the future given the past is
//! linear, and its error `e` is Gaussian with a covariance that does not depend on the past. The
//! quiescent set `Q` (tilt and heave rate under their limits at every instant of the window) is
//! convex and symmetric about zero, so by Anderson's inequality `P(m + e ∈ Q) ≤ P(e ∈ Q)` for any
//! forecast `m`: no announcement rule can be right more often than the fraction of forecast-error
//! trajectories that are themselves quiescent — the precision it would have if every forecast
//! said "exactly level and still".
//!
//! That fraction is measured here with a near-optimal linear forecaster: a direct regression of
//! each channel's truth `h` steps ahead on the last `order` noisy samples of all three channels,
//! trained on independent realisations of the same spectra (the profile re-seeded) and evaluated on
//! the profile itself, fed the same noise as the predictor's benchmark. A weaker forecaster would
//! give a lower figure, so `order` is chosen where the figure has stopped growing (see
//! docs/fusion.md).

use crhf_estimator::predictor::{quiet_over, DeckState, PredictorOptions};
use crhf_platform::motion::{Profile, ProfileSpec, SegmentSpec};
use nalgebra::{DMatrix, DVector};
use rand::SeedableRng;
use rand_distr::{Distribution, Normal};
use std::path::Path;

/// The bound and how it was measured.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PrecisionBound {
    /// Fraction of forecast-error trajectories that are quiescent (the precision bound).
    pub bound: f64,
    /// Origins scored.
    pub origins: usize,
    /// Forecaster memory, samples per channel.
    pub order: usize,
}

/// The profile's sea-state segments re-seeded (`None` if it has none: a recording or sines, whose
/// spectrum we do not know, so no independent realisation to train on).
pub fn reseeded(spec: &ProfileSpec, k: u64) -> Option<ProfileSpec> {
    let mut out = spec.clone();
    let mut any = false;
    for s in &mut out.segments {
        if let SegmentSpec::SeaState(ss) = s {
            ss.seed = ss
                .seed
                .wrapping_mul(6_364_136_223_846_793_005)
                .wrapping_add(1_442_695_040_888_963_407 ^ k);
            any = true;
        }
    }
    any.then_some(out)
}

/// Truth and noisy (σ 0.5 mm, 0.1°, as the predictor benchmark feeds) heave/roll/pitch on a grid.
fn series(prof: &Profile, dt: f64, seed: u64) -> (Vec<[f64; 3]>, Vec<[f64; 3]>) {
    let mut rng = rand::rngs::StdRng::seed_from_u64(seed);
    let nz = Normal::new(0.0, 0.0005).expect("σ > 0");
    let na = Normal::new(0.0, 0.1f64.to_radians()).expect("σ > 0");
    let n = (prof.duration() / dt).floor() as usize;
    let (mut truth, mut noisy) = (Vec::with_capacity(n), Vec::with_capacity(n));
    for k in 0..n {
        let p = prof.sample(k as f64 * dt).pose;
        let t = [p.z, p.roll, p.pitch];
        truth.push(t);
        noisy.push([
            t[0] + nz.sample(&mut rng),
            t[1] + na.sample(&mut rng),
            t[2] + na.sample(&mut rng),
        ]);
    }
    (truth, noisy)
}

/// Regressors at origin `k`: 1, then the last `p` samples of each channel (newest first).
fn features(x: &[[f64; 3]], k: usize, p: usize, out: &mut [f64]) {
    out[0] = 1.0;
    for c in 0..3 {
        for i in 0..p {
            out[1 + c * p + i] = x[k - i][c];
        }
    }
}

/// Measure the precision bound of `spec` at `horizon_s` (see the module docs); `None` when the
/// profile has no seeded sea state or is too short.
pub fn precision_bound(
    spec_path: &Path,
    horizon_s: f64,
    opts: &PredictorOptions,
    seed: u64,
) -> anyhow::Result<Option<PrecisionBound>> {
    const TWINS: u64 = 8;
    const ORDER: usize = 48;
    let text = std::fs::read_to_string(spec_path)
        .map_err(|e| anyhow::anyhow!("{}: {e}", spec_path.display()))?;
    let spec: ProfileSpec =
        toml::from_str(&text).map_err(|e| anyhow::anyhow!("{}: {e}", spec_path.display()))?;
    let dir = spec_path.parent().unwrap_or_else(|| Path::new("."));
    let build = |s: &ProfileSpec| {
        Profile::build(s, dir).map_err(|e| anyhow::anyhow!("{}: {e}", spec_path.display()))
    };
    let dt = opts.sample_dt_s;
    let from = ((horizon_s / dt).round() as usize).max(1);
    let last = from + (opts.min_quiet_s / dt).ceil() as usize;
    let (p, nf) = (ORDER, 3 * ORDER + 1);
    let leads: Vec<usize> = (from - 1..=last).collect();
    // Normal equations over every twin: one XᵀX, one Xᵀy per (lead, channel).
    let mut xtx = DMatrix::<f64>::zeros(nf, nf);
    let mut xty = DMatrix::<f64>::zeros(nf, leads.len() * 3);
    let mut f = vec![0.0; nf];
    for k in 0..TWINS {
        let Some(twin) = reseeded(&spec, k) else {
            return Ok(None);
        };
        let (truth, noisy) = series(&build(&twin)?, dt, seed ^ (0x9E37 + k));
        if noisy.len() < p + last + 1 {
            return Ok(None);
        }
        let n = noisy.len() - last - (p - 1);
        let mut x = DMatrix::<f64>::zeros(n, nf);
        let mut y = DMatrix::<f64>::zeros(n, leads.len() * 3);
        for (r, o) in (p - 1..p - 1 + n).enumerate() {
            features(&noisy, o, p, &mut f);
            x.row_mut(r).copy_from_slice(&f);
            for (j, &h) in leads.iter().enumerate() {
                for c in 0..3 {
                    y[(r, j * 3 + c)] = truth[o + h][c];
                }
            }
        }
        xtx += x.transpose() * &x;
        xty += x.transpose() * &y;
    }
    let ridge = 1e-9 * (0..nf).map(|i| xtx[(i, i)]).sum::<f64>() / nf as f64;
    for i in 0..nf {
        xtx[(i, i)] += ridge;
    }
    let Some(chol) = xtx.cholesky() else {
        return Ok(None);
    };
    let w = chol.solve(&xty);
    // Score on the profile itself, over the origins the predictor benchmark scores.
    let (truth, noisy) = series(&build(&spec)?, dt, seed);
    let duration = noisy.len() as f64 * dt;
    let (mut quiet, mut origins) = (0usize, 0usize);
    let mut traj = vec![DeckState::default(); last + 2];
    for o in p - 1..noisy.len().saturating_sub(last + 1) {
        let t = o as f64 * dt;
        if t < opts.min_history_s || t + horizon_s + opts.min_quiet_s > duration {
            continue;
        }
        features(&noisy, o, p, &mut f);
        let fv = DVector::from_column_slice(&f);
        for (j, &h) in leads.iter().enumerate() {
            let e: [f64; 3] =
                std::array::from_fn(|c| truth[o + h][c] - w.column(j * 3 + c).dot(&fv));
            traj[h] = DeckState {
                heave_m: e[0],
                roll_rad: e[1],
                pitch_rad: e[2],
            };
        }
        if let Some(q) = quiet_over(&traj, dt, from, opts, 1.0) {
            origins += 1;
            quiet += q as usize;
        }
    }
    Ok((origins > 0).then(|| PrecisionBound {
        bound: quiet as f64 / origins as f64,
        origins,
        order: p,
    }))
}

#[cfg(test)]
mod tests {
    use super::*;

    const SEA: &str = r#"
name = "t"
[[segment]]
kind = "sea_state"
duration_s = 60.0
spectrum = "jonswap"
hs_m = 1.25
tp_s = 7.5
gamma = 3.3
seed = 3
time_scale = 0.5
heave_max_m = 0.02
tilt_max_deg = 4.0
"#;

    #[test]
    fn reseeding_changes_the_waves_and_only_sea_states_qualify() {
        let spec: ProfileSpec = toml::from_str(SEA).unwrap();
        let a = Profile::build(&spec, Path::new(".")).unwrap();
        let b = Profile::build(&reseeded(&spec, 0).unwrap(), Path::new(".")).unwrap();
        let (pa, pb) = (a.sample(20.0).pose, b.sample(20.0).pose);
        assert!((pa.pitch - pb.pitch).abs() + (pa.z - pb.z).abs() > 1e-6);
        let hold: ProfileSpec =
            toml::from_str("name = \"h\"\n[[segment]]\nkind = \"hold\"\nduration_s = 5.0\n")
                .unwrap();
        assert!(reseeded(&hold, 0).is_none());
    }

    #[test]
    fn bound_is_a_probability_falling_with_the_horizon_and_one_for_a_still_deck() {
        let dir = tempfile::tempdir().unwrap();
        let sea = dir.path().join("sea.toml");
        std::fs::write(&sea, SEA).unwrap();
        let opts = PredictorOptions::default();
        let near = precision_bound(&sea, 0.5, &opts, 1).unwrap().unwrap();
        let far = precision_bound(&sea, 3.0, &opts, 1).unwrap().unwrap();
        assert!(near.origins > 100 && far.origins > 100);
        assert!((0.0..=1.0).contains(&far.bound));
        // Half a second ahead the forecast is nearly exact; three seconds ahead it is not.
        assert!(near.bound > 0.9, "{near:?}");
        assert!(far.bound < near.bound, "{near:?} {far:?}");
        // Tiny waves: every error trajectory is far inside the limits.
        let calm = SEA
            .replace("heave_max_m = 0.02", "heave_max_m = 0.0005")
            .replace("tilt_max_deg = 4.0", "tilt_max_deg = 0.2");
        std::fs::write(&sea, calm).unwrap();
        let still = precision_bound(&sea, 3.0, &opts, 1).unwrap().unwrap();
        assert_eq!(still.bound, 1.0, "{still:?}");
    }
}
