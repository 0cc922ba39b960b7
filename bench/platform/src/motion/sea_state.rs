//! Sea-state deck motion: a seeded sum of sinusoids from a JONSWAP or Pierson–Moskowitz wave spectrum
//! (aᵢ = √(2·S(ωᵢ)·Δω)), through second-order heave/roll/pitch responses, scaled in time and size to the bench.
//! No paper equations (the paper's deck motion is scripted); spectra per DNV-RP-C205 §3.5.

use rand::rngs::StdRng;
use rand::{Rng, SeedableRng};
use serde::{Deserialize, Serialize};
use std::f64::consts::PI;

/// Which wave spectrum.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Spectrum {
    /// Fully developed sea.
    PiersonMoskowitz,
    /// Fetch-limited sea with peak enhancement γ.
    Jonswap,
}

/// Pierson–Moskowitz spectral density S(ω) (m²·s) for significant height `hs` (m) and peak ωp (rad/s).
pub fn pierson_moskowitz(omega: f64, hs: f64, wp: f64) -> f64 {
    if omega <= 0.0 {
        return 0.0;
    }
    5.0 / 16.0 * hs * hs * wp.powi(4) * omega.powi(-5) * (-1.25 * (wp / omega).powi(4)).exp()
}

/// JONSWAP spectral density: PM · (1 − 0.287 ln γ) · γ^exp(−(ω−ωp)²/(2σ²ωp²)), σ = 0.07 / 0.09.
pub fn jonswap(omega: f64, hs: f64, wp: f64, gamma: f64) -> f64 {
    let sigma = if omega <= wp { 0.07 } else { 0.09 };
    let r = (-(omega - wp).powi(2) / (2.0 * sigma * sigma * wp * wp)).exp();
    (1.0 - 0.287 * gamma.ln()) * pierson_moskowitz(omega, hs, wp) * gamma.powf(r)
}

/// A second-order response: gain and phase at frequency ratio r = ω/ωn with damping ζ.
pub fn second_order(r: f64, zeta: f64) -> (f64, f64) {
    let re = 1.0 - r * r;
    let im = 2.0 * zeta * r;
    (1.0 / (re * re + im * im).sqrt(), -im.atan2(re))
}

/// The sea-state segment as written in TOML.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SeaStateSpec {
    /// Segment length (s, bench time).
    pub duration_s: f64,
    /// Centre pose; default: where the previous segment ended.
    #[serde(default)]
    pub center: Option<super::PoseSpec>,
    /// Blend time (s); default the profile's.
    #[serde(default)]
    pub blend_s: Option<f64>,
    /// Spectrum shape.
    pub spectrum: Spectrum,
    /// Significant wave height Hs (m, full scale).
    pub hs_m: f64,
    /// Peak period Tp (s, full scale).
    pub tp_s: f64,
    /// JONSWAP peak enhancement (default 3.3).
    #[serde(default = "default_gamma")]
    pub gamma: f64,
    /// Random seed for phases and frequencies.
    pub seed: u64,
    /// Number of sinusoids (default 64).
    #[serde(default = "default_components")]
    pub components: usize,
    /// Wave direction relative to the platform's x axis (degrees; 0 = head seas, pitch only).
    #[serde(default)]
    pub heading_deg: f64,
    /// Heave natural period (s, full scale; default 6).
    #[serde(default = "default_heave_t")]
    pub heave_period_s: f64,
    /// Heave damping ratio (default 0.5).
    #[serde(default = "default_heave_zeta")]
    pub heave_damping: f64,
    /// Roll natural period (s; default 9).
    #[serde(default = "default_roll_t")]
    pub roll_period_s: f64,
    /// Roll damping ratio (default 0.15).
    #[serde(default = "default_roll_zeta")]
    pub roll_damping: f64,
    /// Pitch natural period (s; default 5).
    #[serde(default = "default_pitch_t")]
    pub pitch_period_s: f64,
    /// Pitch damping ratio (default 0.5).
    #[serde(default = "default_pitch_zeta")]
    pub pitch_damping: f64,
    /// Bench time per full-scale second: < 1 speeds the sea up (Froude: √scale). Default 1.
    #[serde(default = "one")]
    pub time_scale: f64,
    /// Scale heave so its peak over the segment is this (m); default: unscaled.
    #[serde(default)]
    pub heave_max_m: Option<f64>,
    /// Scale roll and pitch together so the larger peak is this (degrees); default: unscaled.
    #[serde(default)]
    pub tilt_max_deg: Option<f64>,
}

fn default_gamma() -> f64 {
    3.3
}
fn default_components() -> usize {
    64
}
fn default_heave_t() -> f64 {
    6.0
}
fn default_heave_zeta() -> f64 {
    0.5
}
fn default_roll_t() -> f64 {
    9.0
}
fn default_roll_zeta() -> f64 {
    0.15
}
fn default_pitch_t() -> f64 {
    5.0
}
fn default_pitch_zeta() -> f64 {
    0.5
}
fn one() -> f64 {
    1.0
}

/// One sinusoid of one axis: A·cos(ω t + φ).
#[derive(Debug, Clone, Copy, PartialEq)]
struct Wave {
    amp: f64,
    omega: f64,
    phase: f64,
}

/// Built sea-state motion: heave (m), roll and pitch (rad) as sums of sinusoids in bench time.
#[derive(Debug, Clone, PartialEq)]
pub struct SeaState {
    heave: Vec<Wave>,
    roll: Vec<Wave>,
    pitch: Vec<Wave>,
}

/// (value, first derivative, second derivative) of a sum of cosines at t.
fn eval(waves: &[Wave], t: f64) -> [f64; 3] {
    let mut out = [0.0; 3];
    for w in waves {
        let (s, c) = (w.omega * t + w.phase).sin_cos();
        out[0] += w.amp * c;
        out[1] -= w.amp * w.omega * s;
        out[2] -= w.amp * w.omega * w.omega * c;
    }
    out
}

impl SeaState {
    /// Build from the spec for a segment of `duration_s` (bench seconds); errors name the field.
    pub fn build(spec: &SeaStateSpec, duration_s: f64) -> Result<SeaState, String> {
        let pos = |v: f64, name: &str| {
            if v.is_finite() && v > 0.0 {
                Ok(())
            } else {
                Err(format!("{name} = {v} must be a positive number"))
            }
        };
        pos(spec.hs_m, "hs_m")?;
        pos(spec.tp_s, "tp_s")?;
        pos(spec.gamma, "gamma")?;
        pos(spec.heave_period_s, "heave_period_s")?;
        pos(spec.roll_period_s, "roll_period_s")?;
        pos(spec.pitch_period_s, "pitch_period_s")?;
        pos(spec.time_scale, "time_scale")?;
        for (v, name) in [
            (spec.heave_damping, "heave_damping"),
            (spec.roll_damping, "roll_damping"),
            (spec.pitch_damping, "pitch_damping"),
        ] {
            if !(v.is_finite() && v >= 0.0) {
                return Err(format!("{name} = {v} must be ≥ 0"));
            }
        }
        if !(1..=4096).contains(&spec.components) {
            return Err(format!("components = {} must be 1..=4096", spec.components));
        }
        let wp = 2.0 * PI / spec.tp_s;
        let (w_lo, w_hi) = (0.5 * wp, 3.0 * wp);
        let n = spec.components;
        let dw = (w_hi - w_lo) / n as f64;
        let mut rng = StdRng::seed_from_u64(spec.seed);
        let mu = spec.heading_deg.to_radians();
        let (wh, wr, wpi) = (
            2.0 * PI / spec.heave_period_s,
            2.0 * PI / spec.roll_period_s,
            2.0 * PI / spec.pitch_period_s,
        );
        let (mut heave, mut roll, mut pitch) = (vec![], vec![], vec![]);
        for i in 0..n {
            // Jitter inside each bin so the sum does not repeat with period 2π/Δω.
            let omega = w_lo + (i as f64 + rng.gen_range(0.0..1.0)) * dw;
            let phase = rng.gen_range(0.0..2.0 * PI);
            let s = match spec.spectrum {
                Spectrum::PiersonMoskowitz => pierson_moskowitz(omega, spec.hs_m, wp),
                Spectrum::Jonswap => jonswap(omega, spec.hs_m, wp, spec.gamma),
            };
            let a = (2.0 * s * dw).sqrt();
            // Deep-water wave number: slope amplitude k·a.
            let k = omega * omega / 9.80665;
            let bench_omega = omega / spec.time_scale;
            let (gh, ph) = second_order(omega / wh, spec.heave_damping);
            heave.push(Wave {
                amp: a * gh,
                omega: bench_omega,
                phase: phase + ph,
            });
            // Slopes: ∂η/∂x = a k cosμ sin(·), ∂η/∂y = a k sinμ sin(·); sin = cos(· − π/2).
            // Pitch (about y) tilts the deck to follow −∂η/∂x, roll (about x) follows ∂η/∂y.
            let (gr, pr) = second_order(omega / wr, spec.roll_damping);
            roll.push(Wave {
                amp: a * k * mu.sin() * gr,
                omega: bench_omega,
                phase: phase - PI / 2.0 + pr,
            });
            let (gp, pp) = second_order(omega / wpi, spec.pitch_damping);
            pitch.push(Wave {
                amp: -a * k * mu.cos() * gp,
                omega: bench_omega,
                phase: phase - PI / 2.0 + pp,
            });
        }
        let mut sea = SeaState { heave, roll, pitch };
        let peak = |w: &[Wave]| {
            let steps = ((duration_s * 200.0).ceil() as usize).max(2);
            (0..=steps)
                .map(|k| eval(w, duration_s * k as f64 / steps as f64)[0].abs())
                .fold(0.0, f64::max)
        };
        if let Some(h) = spec.heave_max_m {
            pos(h, "heave_max_m")?;
            let p = peak(&sea.heave);
            if p > 0.0 {
                sea.heave.iter_mut().for_each(|w| w.amp *= h / p);
            }
        }
        if let Some(tilt) = spec.tilt_max_deg {
            pos(tilt, "tilt_max_deg")?;
            let p = peak(&sea.roll).max(peak(&sea.pitch));
            if p > 0.0 {
                let k = tilt.to_radians() / p;
                sea.roll.iter_mut().for_each(|w| w.amp *= k);
                sea.pitch.iter_mut().for_each(|w| w.amp *= k);
            }
        }
        Ok(sea)
    }

    /// Heave, roll, pitch: each (value, rate, acceleration) at bench time `t`.
    pub fn eval(&self, t: f64) -> [[f64; 3]; 3] {
        [
            eval(&self.heave, t),
            eval(&self.roll, t),
            eval(&self.pitch, t),
        ]
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// ∫S dω by the trapezoid rule on a fine grid.
    fn m0(f: impl Fn(f64) -> f64) -> f64 {
        let (a, b, n) = (0.05, 10.0, 200_000);
        let h = (b - a) / n as f64;
        (0..=n)
            .map(|i| {
                let w = a + i as f64 * h;
                let c = if i == 0 || i == n { 0.5 } else { 1.0 };
                c * f(w)
            })
            .sum::<f64>()
            * h
    }

    #[test]
    fn spectra_have_the_significant_height_they_were_given() {
        // Hs = 4·√m0 for both (JONSWAP's normalisation 1 − 0.287 ln γ is approximate: ±2 %).
        let (hs, wp) = (2.5, 2.0 * PI / 8.0);
        let pm = 4.0 * m0(|w| pierson_moskowitz(w, hs, wp)).sqrt();
        assert!((pm - hs).abs() < 1e-3 * hs, "PM Hs {pm}");
        let js = 4.0 * m0(|w| jonswap(w, hs, wp, 3.3)).sqrt();
        assert!((js - hs).abs() < 0.02 * hs, "JONSWAP Hs {js}");
        // The PM peak is at ωp.
        let dw = 1e-4;
        assert!(pierson_moskowitz(wp, hs, wp) > pierson_moskowitz(wp - dw, hs, wp));
        assert!(pierson_moskowitz(wp, hs, wp) > pierson_moskowitz(wp + dw, hs, wp));
    }

    #[test]
    fn second_order_response_known_points() {
        assert_eq!(second_order(0.0, 0.3), (1.0, 0.0));
        let (g, p) = second_order(1.0, 0.25);
        assert!((g - 2.0).abs() < 1e-12 && (p + PI / 2.0).abs() < 1e-12);
    }

    fn spec() -> SeaStateSpec {
        toml::from_str(
            r#"duration_s = 20.0
spectrum = "jonswap"
hs_m = 1.25
tp_s = 7.5
seed = 3
heading_deg = 30
time_scale = 0.5
heave_max_m = 0.02
tilt_max_deg = 3.0"#,
        )
        .unwrap()
    }

    #[test]
    fn seeded_scaled_and_differentiated_correctly() {
        let a = SeaState::build(&spec(), 20.0).unwrap();
        let b = SeaState::build(&spec(), 20.0).unwrap();
        assert_eq!(a, b);
        let mut s2 = spec();
        s2.seed = 4;
        assert_ne!(a, SeaState::build(&s2, 20.0).unwrap());
        // Peaks as asked (on the 200 Hz grid the scaling used).
        let (mut hmax, mut tmax) = (0.0f64, 0.0f64);
        for k in 0..=4000 {
            let e = a.eval(20.0 * k as f64 / 4000.0);
            hmax = hmax.max(e[0][0].abs());
            tmax = tmax.max(e[1][0].abs()).max(e[2][0].abs());
        }
        assert!((hmax - 0.02).abs() < 1e-12, "{hmax}");
        assert!((tmax - 3f64.to_radians()).abs() < 1e-12, "{tmax}");
        // Rates are the derivatives of the values.
        let h = 1e-5;
        for t in [0.3, 5.0, 17.2] {
            let (p, m, c) = (a.eval(t + h), a.eval(t - h), a.eval(t));
            for axis in 0..3 {
                let fd = (p[axis][0] - m[axis][0]) / (2.0 * h);
                assert!((fd - c[axis][1]).abs() < 1e-7, "rate axis {axis}");
                let fd2 = (p[axis][1] - m[axis][1]) / (2.0 * h);
                assert!((fd2 - c[axis][2]).abs() < 1e-6, "acc axis {axis}");
            }
        }
    }

    #[test]
    fn head_seas_do_not_roll() {
        let mut s = spec();
        s.heading_deg = 0.0;
        s.tilt_max_deg = None;
        let a = SeaState::build(&s, 10.0).unwrap();
        for k in 0..100 {
            assert!(a.eval(k as f64 * 0.1)[1][0].abs() < 1e-15);
        }
        let mut bad = spec();
        bad.tp_s = 0.0;
        assert!(SeaState::build(&bad, 10.0).unwrap_err().contains("tp_s"));
    }
}
