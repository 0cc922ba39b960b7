//! ToF range simulation: exact ray–plane distance along each beam, then a seeded sensor noise model.
//! The forward model of the paper's ToF touch points (beam ∩ platform plane), the geometry CRHF inverts.
//!
//! Noise model, applied in this order to each reading: beyond `max_range_m` (or below
//! `min_range_m`, or no intersection) → no reading; with probability `dropout_prob` → no
//! reading; with probability `outlier_prob` → a uniform value in `outlier_range_m`; otherwise
//! exact + N(0, σ²). Then quantisation to `quantum_m` (rounding). Every reading draws from its
//! own RNG seeded by (seed, sensor, sample index), so readings do not depend on query order.
//! The plane is unbounded (a beam off the painted board still hits the deck plane).
//!
//! **Beam footprint** (`footprint_deg` > 0, [`TofSim::measure_scene`]): a real sensor's beam is a
//! cone (TFmini ≈ 2.3° full angle, TF-Luna 2°, TFmini-S 3.6°) and a single-return sensor reports
//! the strength-weighted range of everything the cone lights. The cone is a fixed set of
//! [`FOOTPRINT_RINGS`] × [`FOOTPRINT_RAYS_PER_RING`] rays on equal-area rings (each ray stands
//! for the same solid angle of a uniform beam); ray i returns w_i = ρ_i·cos γ_i / d_i² (a
//! Lambertian target of reflectance ρ — the texture's brightness — at incidence γ, range d), and
//! the reading is Σ w_i d_i / Σ w_i before the noise above. Rays off the textured area go on to
//! a level background floor `background_m` along the optical axis (or return nothing), so a
//! footprint straddling the deck's edge reads a mix of deck and floor — the "flying pixel" — and
//! a weaker strength. The strength is `strength_at_1m` · mean_i(ρ_i cos γ_i d_i^−exponent).

use crhf_estimator::Pose;
use nalgebra::{Unit, Vector3};
use rand::{rngs::StdRng, Rng, SeedableRng};
use rand_distr::StandardNormal;
use serde::{Deserialize, Serialize};
use thiserror::Error;

/// Where a ToF sensor sits and where it looks, in the camera frame (docs/conventions.md).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SensorMount {
    /// Beam origin in the camera frame, metres.
    pub pos: [f64; 3],
    /// Beam direction (unit) in the camera frame; `[0, 0, 1]` (+z) by default.
    #[serde(default = "plus_z")]
    pub dir: [f64; 3],
}

fn plus_z() -> [f64; 3] {
    [0.0, 0.0, 1.0]
}

impl SensorMount {
    /// A sensor at (x, y, 0) in the camera frame looking along +z.
    pub fn at(x: f64, y: f64) -> Self {
        Self {
            pos: [x, y, 0.0],
            dir: plus_z(),
        }
    }

    /// The beam direction as a unit vector (`None` if `dir` is zero or not finite).
    pub fn unit_dir(&self) -> Option<Unit<Vector3<f64>>> {
        let d = Vector3::from(self.dir);
        if !d.iter().all(|v| v.is_finite()) {
            return None;
        }
        Unit::try_new(d, 1e-12)
    }

    /// Exact distance along the beam to the z = 0 plane of `plane_to_camera`; `None` if the
    /// beam is parallel to the plane or meets it behind the sensor.
    pub fn exact_range(&self, plane_to_camera: &Pose) -> Option<f64> {
        let d = self.unit_dir()?;
        let n = plane_to_camera.rotation * Vector3::z();
        let t = plane_to_camera.translation.vector;
        let p = Vector3::from(self.pos);
        let nd = n.dot(&d);
        let s = n.dot(&(t - p)) / nd;
        (s > 0.0 && s.is_finite()).then_some(s)
    }

    /// The touch point (camera frame) at distance `d_m` along the beam.
    pub fn point_at(&self, d_m: f64) -> Option<Vector3<f64>> {
        Some(Vector3::from(self.pos) + self.unit_dir()?.into_inner() * d_m)
    }
}

/// The paper's rig (docs/architecture.md): four sensors at 45° on a 0.137 m radius, in the run files'
/// order: 1 (+x, −y) blue, 2 (+x, +y) green, 3 (−x, +y) yellow, 4 (−x, −y) red.
pub fn paper_rig() -> Vec<SensorMount> {
    let a = 0.137 * std::f64::consts::FRAC_1_SQRT_2;
    vec![
        SensorMount::at(a, -a),
        SensorMount::at(a, a),
        SensorMount::at(-a, a),
        SensorMount::at(-a, -a),
    ]
}

/// Colour names of the paper rig's pads, in sensor order.
pub const PAPER_RIG_COLOURS: [&str; 4] = ["blue", "green", "yellow", "red"];

/// Sensor noise model; `Default` is exact ranges quantised to 1 mm, 12 m max range.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct TofNoise {
    /// Gaussian noise σ, metres.
    pub sigma_m: f64,
    /// Quantisation step, metres (0.01 for cm output, 0.001 for mm); 0 = none.
    pub quantum_m: f64,
    /// Probability of no reading.
    pub dropout_prob: f64,
    /// Probability of an outlier drawn uniformly from `outlier_range_m`.
    pub outlier_prob: f64,
    /// Range of outlier values, metres.
    pub outlier_range_m: [f64; 2],
    /// Beyond this the sensor gives no reading, metres.
    pub max_range_m: f64,
    /// Below this (blind zone) the sensor gives no reading, metres.
    pub min_range_m: f64,
    /// Signal strength reported at 1 m.
    pub strength_at_1m: f64,
    /// Strength falls as d^−exponent (0 = constant, 2 = inverse square).
    pub strength_exponent: f64,
    /// Full angle of the beam's cone, degrees (0 = one ray along the axis; TFmini ≈ 2.3).
    pub footprint_deg: f64,
    /// With a footprint: a level floor this far along the camera's optical axis (m) that rays
    /// off the textured area return from; `None` = they return nothing.
    pub background_m: Option<f64>,
    /// Reflectance (0..=1) of that floor.
    pub background_reflectance: f64,
}

impl Default for TofNoise {
    fn default() -> Self {
        Self {
            sigma_m: 0.0,
            quantum_m: 0.001,
            dropout_prob: 0.0,
            outlier_prob: 0.0,
            outlier_range_m: [0.1, 12.0],
            max_range_m: 12.0,
            min_range_m: 0.0,
            strength_at_1m: 1000.0,
            strength_exponent: 0.0,
            footprint_deg: 0.0,
            background_m: None,
            background_reflectance: 0.16,
        }
    }
}

impl TofNoise {
    /// The strength one ray reports for a reading of `d_m` (an outlier's too): falling as
    /// d^−exponent.
    pub fn ray_strength(&self, d_m: f64) -> u16 {
        let fall = if d_m > 0.0 {
            d_m.powf(-self.strength_exponent)
        } else {
            1.0
        };
        clamp_strength(self.strength_at_1m * fall)
    }

    /// The strength a footprint reports for its return `ret`.
    pub fn footprint_strength(&self, ret: &FootprintReturn) -> u16 {
        clamp_strength(self.strength_at_1m * ret.relative_strength)
    }
}

/// A strength as the sensor's 16-bit field carries it, at least 1.
fn clamp_strength(s: f64) -> u16 {
    s.round().clamp(1.0, 65535.0) as u16
}

/// Rings of the footprint's ray set. A sensor integrates its cone continuously: with 4 rings of
/// 12 the sum of point samples over a tag's sharp cells jittered as cells crossed rays (at 3 m a
/// 2.3° cone spans six 2 cm cells; 1.4 mm on a deck pitched 8°), a noise of the simulator's
/// (docs/fusion.md); the error falls as 1 / rays, 0.05 mm with 24 × 72.
pub const FOOTPRINT_RINGS: usize = 24;
/// Rays on each ring of the footprint (a multiple of 2: the set is symmetric through its axis).
pub const FOOTPRINT_RAYS_PER_RING: usize = 72;

/// The footprint's rays as (off-axis angle, azimuth) pairs (rad) for a cone of full angle
/// `full_rad`: ring k at θ_half·√((k + ½)/K) (equal-area rings, equal rays per ring, so each ray
/// stands for the same solid angle), azimuths (j + (k + ½)/K)·2π/M — no ray lies on a line
/// through the axis at a multiple of 2π/M (the x and y axes among them), and the set is
/// symmetric through the axis, so a straight edge through the axis splits it half and half.
pub fn footprint_rays(full_rad: f64) -> Vec<(f64, f64)> {
    let (k_n, m_n) = (FOOTPRINT_RINGS, FOOTPRINT_RAYS_PER_RING);
    let half = full_rad / 2.0;
    let mut v = Vec::with_capacity(k_n * m_n);
    for k in 0..k_n {
        let theta = half * ((k as f64 + 0.5) / k_n as f64).sqrt();
        for j in 0..m_n {
            let phi =
                (j as f64 + (k as f64 + 0.5) / k_n as f64) * std::f64::consts::TAU / m_n as f64;
            v.push((theta, phi));
        }
    }
    v
}

/// What a footprint returned before the sensor noise: the strength-weighted range and the
/// relative strength (1 = a white target filling the beam at 1 m, normal incidence).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct FootprintReturn {
    /// Σ w_i d_i / Σ w_i, metres.
    pub range_m: f64,
    /// mean_i(ρ_i cos γ_i d_i^−exponent).
    pub relative_strength: f64,
    /// Share of the return weight Σ w_i that came from the deck plane (0..=1).
    pub deck_share: f64,
}

/// Errors in the ToF simulation's configuration.
#[derive(Debug, Error, PartialEq)]
pub enum TofSimError {
    /// A noise parameter is out of range.
    #[error("ToF noise field {field} = {value} is out of range ({range})")]
    BadNoise {
        /// Field at fault.
        field: &'static str,
        /// Offending value.
        value: f64,
        /// Accepted range.
        range: &'static str,
    },
    /// A sensor's beam direction is zero or not finite.
    #[error("ToF sensor {sensor} has an unusable beam direction {dir:?}")]
    BadDirection {
        /// Sensor number, 1-based.
        sensor: usize,
        /// The direction given.
        dir: [f64; 3],
    },
    /// A sensor's position is not finite.
    #[error("ToF sensor {sensor} has a non-finite position {pos:?}")]
    BadPosition {
        /// Sensor number, 1-based.
        sensor: usize,
        /// The position given.
        pos: [f64; 3],
    },
}

impl TofNoise {
    /// Check every field's range.
    pub fn validate(&self) -> Result<(), TofSimError> {
        let bad = |field, value, range| {
            Err(TofSimError::BadNoise {
                field,
                value,
                range,
            })
        };
        let prob = |v: f64| (0.0..=1.0).contains(&v);
        if !(self.sigma_m >= 0.0 && self.sigma_m.is_finite()) {
            return bad("sigma_m", self.sigma_m, "finite, ≥ 0");
        }
        if !(self.quantum_m >= 0.0 && self.quantum_m <= 1.0) {
            return bad("quantum_m", self.quantum_m, "0..=1");
        }
        if !prob(self.dropout_prob) {
            return bad("dropout_prob", self.dropout_prob, "0..=1");
        }
        if !prob(self.outlier_prob) {
            return bad("outlier_prob", self.outlier_prob, "0..=1");
        }
        let [lo, hi] = self.outlier_range_m;
        if !(lo.is_finite() && hi.is_finite() && lo <= hi) {
            return bad("outlier_range_m", hi - lo, "finite, lo ≤ hi");
        }
        if self.max_range_m.is_nan() || self.max_range_m <= 0.0 {
            return bad("max_range_m", self.max_range_m, "> 0");
        }
        if !(self.min_range_m >= 0.0 && self.min_range_m < self.max_range_m) {
            return bad("min_range_m", self.min_range_m, "0 ≤ min < max_range_m");
        }
        if !(self.strength_at_1m >= 0.0 && self.strength_at_1m <= 65535.0) {
            return bad("strength_at_1m", self.strength_at_1m, "0..=65535");
        }
        if !(self.strength_exponent >= 0.0 && self.strength_exponent <= 4.0) {
            return bad("strength_exponent", self.strength_exponent, "0..=4");
        }
        if !(self.footprint_deg >= 0.0 && self.footprint_deg <= 20.0) {
            return bad("footprint_deg", self.footprint_deg, "0..=20");
        }
        if let Some(b) = self.background_m {
            if !(b > 0.0 && b.is_finite()) {
                return bad("background_m", b, "finite, > 0");
            }
        }
        if !(0.0..=1.0).contains(&self.background_reflectance) {
            return bad(
                "background_reflectance",
                self.background_reflectance,
                "0..=1",
            );
        }
        Ok(())
    }
}

/// One simulated reading.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct TofReading {
    /// Measured distance, metres; `None` = no reading.
    pub d_m: Option<f64>,
    /// Signal strength (0 with no reading).
    pub strength: u16,
    /// The exact geometric range (truth), `None` when the beam misses the plane.
    pub exact_m: Option<f64>,
    /// True if this reading is a simulated outlier.
    pub outlier: bool,
}

/// A rig of ToF sensors with one noise model and one seed.
#[derive(Debug, Clone, PartialEq)]
pub struct TofSim {
    mounts: Vec<SensorMount>,
    noise: TofNoise,
    seed: u64,
    /// The footprint's rays as (tan θ, cos φ, sin φ), fixed by `noise.footprint_deg`.
    cone: Vec<(f64, f64, f64)>,
}

/// SplitMix64 finaliser: spreads (seed, sensor, index) into independent RNG seeds.
pub fn mix(mut z: u64) -> u64 {
    z = z.wrapping_add(0x9E37_79B9_7F4A_7C15);
    z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
    z ^ (z >> 31)
}

impl TofSim {
    /// Sensors `mounts` (index 0 = sensor 1) with noise model `noise`, seeded by `seed`.
    pub fn new(mounts: Vec<SensorMount>, noise: TofNoise, seed: u64) -> Result<Self, TofSimError> {
        noise.validate()?;
        for (k, m) in mounts.iter().enumerate() {
            if m.unit_dir().is_none() {
                return Err(TofSimError::BadDirection {
                    sensor: k + 1,
                    dir: m.dir,
                });
            }
            if !m.pos.iter().all(|v| v.is_finite()) {
                return Err(TofSimError::BadPosition {
                    sensor: k + 1,
                    pos: m.pos,
                });
            }
        }
        let cone = if noise.footprint_deg > 0.0 {
            footprint_rays(noise.footprint_deg.to_radians())
                .into_iter()
                .map(|(theta, phi)| (theta.tan(), phi.cos(), phi.sin()))
                .collect()
        } else {
            Vec::new()
        };
        Ok(Self {
            mounts,
            noise,
            seed,
            cone,
        })
    }

    /// The sensor mounts (index 0 = sensor 1).
    pub fn mounts(&self) -> &[SensorMount] {
        &self.mounts
    }

    /// The noise model.
    pub fn noise(&self) -> &TofNoise {
        &self.noise
    }

    /// Reading number `index` of sensor `sensor` (0-based) against the plane `plane_to_camera`.
    /// Deterministic in (seed, sensor, index). `None` if there is no such sensor.
    /// With a footprint the plane is white (reflectance 1) and unbounded.
    pub fn measure(&self, sensor: usize, index: u64, plane_to_camera: &Pose) -> Option<TofReading> {
        if self.noise.footprint_deg > 0.0 {
            return self.measure_scene(sensor, index, plane_to_camera, &|_, _| Some(1.0));
        }
        let m = self.mounts.get(sensor)?;
        let exact = m.exact_range(plane_to_camera);
        Some(self.apply_noise(exact, sensor, index))
    }

    /// Reading number `index` of sensor `sensor` against the plane `plane_to_camera` painted
    /// with `reflectance` (plane coordinates, m → 0..=1; `None` off the textured area): with a
    /// footprint, the strength-weighted return of its rays (module docs); without one, exactly
    /// [`Self::measure`] (the unbounded plane). `None` if there is no such sensor.
    pub fn measure_scene(
        &self,
        sensor: usize,
        index: u64,
        plane_to_camera: &Pose,
        reflectance: &dyn Fn(f64, f64) -> Option<f64>,
    ) -> Option<TofReading> {
        let m = self.mounts.get(sensor)?;
        let exact = m.exact_range(plane_to_camera);
        if self.noise.footprint_deg == 0.0 {
            return Some(self.apply_noise(exact, sensor, index));
        }
        let ret = self.footprint_return(m, plane_to_camera, reflectance);
        Some(self.noisy(exact, ret, false, sensor, index))
    }

    /// The footprint's return of mount `m` on the plane `plane_to_camera` (module docs);
    /// `None` when no ray returns anything.
    pub fn footprint_return(
        &self,
        m: &SensorMount,
        plane_to_camera: &Pose,
        reflectance: &dyn Fn(f64, f64) -> Option<f64>,
    ) -> Option<FootprintReturn> {
        let axis = m.unit_dir()?.into_inner();
        // Two unit vectors across the beam.
        let seed = if axis.x.abs() < 0.9 {
            Vector3::x()
        } else {
            Vector3::y()
        };
        let u = (seed - axis * axis.dot(&seed)).normalize();
        let v = axis.cross(&u);
        let n = plane_to_camera.rotation * Vector3::z();
        let t = plane_to_camera.translation.vector;
        let origin = Vector3::from(m.pos);
        let inv = plane_to_camera.inverse();
        let nz = &self.noise;
        let (mut sw, mut swd, mut deck_w, mut strength) = (0.0, 0.0, 0.0, 0.0);
        for &(tan_theta, cp, sp) in &self.cone {
            let d = (axis + (u * cp + v * sp) * tan_theta).normalize();
            // The deck plane first (it lies between the sensor and the floor) …
            let nd = n.dot(&d);
            let s_deck = n.dot(&(t - origin)) / nd;
            let on_deck = (s_deck > 0.0 && s_deck.is_finite())
                .then(|| {
                    let p = inv * nalgebra::Point3::from(origin + d * s_deck);
                    reflectance(p.x, p.y).map(|rho| (s_deck, rho, nd.abs(), true))
                })
                .flatten();
            // … then the background floor.
            let hit = on_deck.or_else(|| {
                let b = nz.background_m?;
                let s = (b - origin.z) / d.z;
                (d.z > 0.0 && s > 0.0).then_some((s, nz.background_reflectance, d.z, false))
            });
            let Some((dist, rho, cos_g, deck)) = hit else {
                continue;
            };
            let rho = rho.clamp(0.0, 1.0);
            let w = rho * cos_g / (dist * dist);
            sw += w;
            swd += w * dist;
            if deck {
                deck_w += w;
            }
            let fall = if nz.strength_exponent == 2.0 {
                1.0 / (dist * dist)
            } else {
                dist.powf(-nz.strength_exponent)
            };
            strength += rho * cos_g * fall;
        }
        (sw > 0.0).then(|| FootprintReturn {
            range_m: swd / sw,
            relative_strength: strength / self.cone.len() as f64,
            deck_share: deck_w / sw,
        })
    }

    /// The noise model applied to an exact range (`None` = the beam misses), one ray: the
    /// strength follows the distance read.
    pub fn apply_noise(&self, exact: Option<f64>, sensor: usize, index: u64) -> TofReading {
        let ret = exact.map(|e| FootprintReturn {
            range_m: e,
            relative_strength: 1.0,
            deck_share: 1.0,
        });
        self.noisy(exact, ret, true, sensor, index)
    }

    /// The noise model applied to what the beam returned (`ret`), the axis truth `exact` kept;
    /// `one_ray`: the strength follows the distance read, else the return's.
    fn noisy(
        &self,
        exact: Option<f64>,
        ret: Option<FootprintReturn>,
        one_ray: bool,
        sensor: usize,
        index: u64,
    ) -> TofReading {
        let nz = &self.noise;
        let mut rng = StdRng::seed_from_u64(mix(self.seed ^ mix(((sensor as u64) << 48) ^ index)));
        // Fixed draw order so that every reading consumes the same stream.
        let u_drop: f64 = rng.gen();
        let u_out: f64 = rng.gen();
        let u_val: f64 = rng.gen();
        let z: f64 = rng.sample(StandardNormal);
        let none = TofReading {
            d_m: None,
            strength: 0,
            exact_m: exact,
            outlier: false,
        };
        let Some(ret) = ret else { return none };
        let e = ret.range_m;
        if e > nz.max_range_m || e < nz.min_range_m || u_drop < nz.dropout_prob {
            return none;
        }
        let outlier = u_out < nz.outlier_prob;
        let raw = if outlier {
            let [lo, hi] = nz.outlier_range_m;
            lo + (hi - lo) * u_val
        } else {
            e + nz.sigma_m * z
        };
        let d = if nz.quantum_m > 0.0 {
            (raw / nz.quantum_m).round() * nz.quantum_m
        } else {
            raw
        };
        let d = d.max(0.0);
        TofReading {
            d_m: Some(d),
            strength: if one_ray {
                nz.ray_strength(d)
            } else {
                nz.footprint_strength(&ret)
            },
            exact_m: exact,
            outlier,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use nalgebra::{Point3, Translation3, UnitQuaternion};

    fn level(h: f64) -> Pose {
        Pose::from_parts(Translation3::new(0.0, 0.0, h), UnitQuaternion::identity())
    }

    #[test]
    fn level_plane_gives_the_height() {
        for m in paper_rig() {
            assert!((m.exact_range(&level(1.234)).unwrap() - 1.234).abs() < 1e-15);
        }
        assert_eq!(SensorMount::at(0.0, 0.0).exact_range(&level(-1.0)), None);
    }

    #[test]
    fn tilted_plane_follows_z_equals_h_plus_y_tan_theta() {
        // Rotation θ about x: the plane is z = h + y·tan θ in the camera frame.
        let (h, th) = (1.5, 0.17);
        let pose = Pose::from_parts(
            Translation3::new(0.0, 0.0, h),
            UnitQuaternion::from_axis_angle(&Vector3::x_axis(), th),
        );
        for m in paper_rig() {
            let want = h + m.pos[1] * th.tan();
            assert!((m.exact_range(&pose).unwrap() - want).abs() < 1e-12);
        }
    }

    #[test]
    fn slanted_beam_touches_the_plane() {
        // Any pose, any beam: the touch point lies on the plane (z = 0 in the plane frame).
        let pose = Pose::from_parts(
            Translation3::new(0.1, -0.05, 2.0),
            UnitQuaternion::from_euler_angles(0.2, -0.1, 0.7),
        );
        let d = Vector3::new(0.1, -0.2, 1.0).normalize();
        let m = SensorMount {
            pos: [0.05, 0.08, -0.01],
            dir: [d.x, d.y, d.z],
        };
        let s = m.exact_range(&pose).unwrap();
        let p = m.point_at(s).unwrap();
        let in_plane = pose.inverse() * Point3::from(p);
        assert!(in_plane.z.abs() < 1e-12, "{}", in_plane.z);
        assert!(s > 1.5 && s < 2.6);
    }

    #[test]
    fn exact_model_quantises_to_the_millimetre() {
        let sim = TofSim::new(paper_rig(), TofNoise::default(), 1).unwrap();
        let r = sim.measure(0, 0, &level(1.23456)).unwrap();
        assert!((r.d_m.unwrap() - 1.235).abs() < 1e-12);
        assert_eq!(r.strength, 1000);
        let cm = TofSim::new(
            paper_rig(),
            TofNoise {
                quantum_m: 0.01,
                ..Default::default()
            },
            1,
        )
        .unwrap();
        assert!((cm.measure(2, 5, &level(1.23456)).unwrap().d_m.unwrap() - 1.23).abs() < 1e-12);
        assert!(sim.measure(4, 0, &level(1.0)).is_none());
    }

    #[test]
    fn noise_statistics_match_the_model() {
        let noise = TofNoise {
            sigma_m: 0.005,
            quantum_m: 0.0,
            dropout_prob: 0.1,
            outlier_prob: 0.05,
            outlier_range_m: [0.5, 3.0],
            ..Default::default()
        };
        let sim = TofSim::new(paper_rig(), noise, 42).unwrap();
        let pose = level(2.0);
        let n = 20_000;
        let (mut drops, mut outs, mut good) = (0, 0, Vec::new());
        for k in 0..n {
            let r = sim.measure(1, k, &pose).unwrap();
            match r.d_m {
                None => drops += 1,
                Some(d) if r.outlier => {
                    outs += 1;
                    assert!((0.5..=3.0).contains(&d));
                }
                Some(d) => good.push(d - 2.0),
            }
        }
        let f = |c: i32| c as f64 / n as f64;
        // Binomial standard errors: 0.0021 for 10 %, 0.0015 for 4.5 %.
        assert!((f(drops) - 0.1).abs() < 0.01, "dropouts {}", f(drops));
        assert!((f(outs) - 0.9 * 0.05).abs() < 0.008, "outliers {}", f(outs));
        let m = good.iter().sum::<f64>() / good.len() as f64;
        let sd =
            (good.iter().map(|e| (e - m).powi(2)).sum::<f64>() / (good.len() - 1) as f64).sqrt();
        assert!(m.abs() < 2e-4, "mean {m}");
        assert!((sd - 0.005).abs() < 2.5e-4, "sd {sd}");
    }

    #[test]
    fn range_limits_and_strength() {
        let noise = TofNoise {
            max_range_m: 3.0,
            min_range_m: 0.1,
            strength_at_1m: 1000.0,
            strength_exponent: 2.0,
            ..Default::default()
        };
        let sim = TofSim::new(paper_rig(), noise, 0).unwrap();
        assert_eq!(sim.measure(0, 0, &level(3.2)).unwrap().d_m, None);
        assert_eq!(sim.measure(0, 0, &level(0.05)).unwrap().d_m, None);
        let r = sim.measure(0, 0, &level(2.0)).unwrap();
        assert_eq!((r.d_m, r.strength), (Some(2.0), 250));
    }

    #[test]
    fn readings_are_seeded_and_order_free() {
        let noise = TofNoise {
            sigma_m: 0.01,
            dropout_prob: 0.2,
            ..Default::default()
        };
        let a = TofSim::new(paper_rig(), noise, 5).unwrap();
        let b = TofSim::new(paper_rig(), noise, 5).unwrap();
        let c = TofSim::new(paper_rig(), noise, 6).unwrap();
        let p = level(1.0);
        let fwd: Vec<_> = (0..50).map(|k| a.measure(k % 4, k as u64, &p)).collect();
        let rev: Vec<_> = (0..50)
            .rev()
            .map(|k| b.measure(k % 4, k as u64, &p))
            .collect();
        assert!(fwd.iter().eq(rev.iter().rev()));
        let other: Vec<_> = (0..50).map(|k| c.measure(k % 4, k as u64, &p)).collect();
        assert_ne!(fwd, other);
    }

    fn footprint_sim(deg: f64, background_m: Option<f64>, exponent: f64) -> TofSim {
        let noise = TofNoise {
            quantum_m: 0.0,
            footprint_deg: deg,
            background_m,
            strength_exponent: exponent,
            ..Default::default()
        };
        TofSim::new(vec![SensorMount::at(0.0, 0.0)], noise, 3).unwrap()
    }

    #[test]
    fn footprint_rays_split_half_and_half_about_any_axis_line() {
        let rays = footprint_rays(2.3f64.to_radians());
        assert_eq!(rays.len(), FOOTPRINT_RINGS * FOOTPRINT_RAYS_PER_RING);
        let half = 1.15f64.to_radians();
        assert!(rays.iter().all(|(t, _)| *t > 0.0 && *t < half));
        // Lines through the axis at 0°, 30°, …: never a ray on one, equal counts either side.
        for k in 0..FOOTPRINT_RAYS_PER_RING {
            let a = k as f64 * std::f64::consts::TAU / FOOTPRINT_RAYS_PER_RING as f64;
            let side: Vec<f64> = rays.iter().map(|(_, p)| (p - a).sin()).collect();
            assert!(
                side.iter().all(|s| s.abs() > 1e-3),
                "a ray on the line at {a}"
            );
            assert_eq!(side.iter().filter(|s| **s > 0.0).count(), rays.len() / 2);
        }
    }

    #[test]
    fn footprint_on_a_flat_plane_reads_the_axis_range_plus_its_path_excess() {
        // Normal incidence at h: ray θ runs d = h / cos θ and returns w ∝ cos θ · cos² θ / h², so
        // the mix is h·Σcos²θ / Σcos³θ = h(1 + ⟨θ²⟩/2 + O(θ⁴)), and ⟨θ²⟩ = θ_half²/2 on
        // equal-area rings: h(1 + θ_half²/4) within h·θ_half⁴. Strength (inverse square):
        // 1000·⟨cos³θ⟩/h² = 1000/h²·(1 − ¾θ_half²) within 1000/h²·θ_half⁴.
        for (deg, h) in [(2.3f64, 1.5), (3.6, 0.8), (2.0, 3.0)] {
            let sim = footprint_sim(deg, None, 2.0);
            let th = deg.to_radians() / 2.0;
            let r = sim.measure(0, 0, &level(h)).unwrap();
            let d = r.d_m.unwrap();
            assert!(d > h && d < h / th.cos(), "{d} outside [{h}, h/cos θ]");
            let want = h * (1.0 + th * th / 4.0);
            assert!(
                (d - want).abs() < h * th.powi(4),
                "{deg}° at {h} m: {d} vs {want}"
            );
            let s_want = 1000.0 / (h * h) * (1.0 - 0.75 * th * th);
            assert!((r.strength as f64 - s_want).abs() <= 0.5 + 1000.0 / (h * h) * th.powi(4));
            assert_eq!(r.exact_m, Some(h));
        }
        // The same through measure_scene with a uniform white texture.
        let sim = footprint_sim(2.3, None, 2.0);
        assert_eq!(
            sim.measure_scene(0, 0, &level(1.5), &|_, _| Some(1.0)),
            sim.measure(0, 0, &level(1.5))
        );
    }

    /// The cone's return Σ w d / Σ w by a fine midpoint rule (equal solid angle cells in
    /// (1 − cos θ, φ)), independent of the simulator's ray set: the continuous integral.
    fn fine_return(full_deg: f64, plane: &Pose, rho: &dyn Fn(f64, f64) -> f64) -> f64 {
        let (nt, np) = (300, 600);
        let c_half = 1.0 - (full_deg.to_radians() / 2.0).cos();
        let n = plane.rotation * Vector3::z();
        let t = plane.translation.vector;
        let inv = plane.inverse();
        let (mut sw, mut swd) = (0.0, 0.0);
        for i in 0..nt {
            let theta = (1.0 - (i as f64 + 0.5) / nt as f64 * c_half).acos();
            for j in 0..np {
                let phi = (j as f64 + 0.5) / np as f64 * std::f64::consts::TAU;
                let d = Vector3::new(
                    theta.sin() * phi.cos(),
                    theta.sin() * phi.sin(),
                    theta.cos(),
                );
                let s = n.dot(&t) / n.dot(&d);
                let q = inv * Point3::from(d * s);
                let w = rho(q.x, q.y) * n.dot(&d).abs() / (s * s);
                sw += w;
                swd += w * s;
            }
        }
        swd / sw
    }

    #[test]
    fn footprint_over_sharp_cells_reads_the_cones_integral() {
        // A deck pitched 8° at 3 m printed with 2 cm black (0.05) and white cells, slid across
        // the beam in 2 mm steps: the return's centroid moves with the cells under the cone, and
        // the reading must follow the cone's continuous integral, as a sensor does, not a few
        // point samples stepping across cell edges (4 × 12 rays were 1.4 mm off here, 12 × 36
        // 0.28 mm; 24 × 72 0.05 mm).
        let sim = footprint_sim(2.3, None, 2.0);
        let plane = Pose::from_parts(
            Translation3::new(0.0, 0.0, 3.0),
            UnitQuaternion::from_euler_angles(0.0, 8f64.to_radians(), 0.0),
        );
        let mut worst: f64 = 0.0;
        for k in 0..10 {
            let off = k as f64 * 0.002;
            let rho = move |x: f64, y: f64| {
                let (i, j) = (((x + off) / 0.02).floor() as i64, (y / 0.02).floor() as i64);
                if (i + j).rem_euclid(2) == 0 {
                    1.0
                } else {
                    0.05
                }
            };
            let got = sim
                .footprint_return(&sim.mounts()[0], &plane, &|x, y| Some(rho(x, y)))
                .unwrap()
                .range_m;
            worst = worst.max((got - fine_return(2.3, &plane, &rho)).abs());
        }
        assert!(
            worst < 0.08e-3,
            "{:.3} mm from the cone's integral",
            worst * 1e3
        );
    }

    #[test]
    fn footprint_across_a_step_mixes_deck_and_floor_by_their_returns() {
        // Deck at h1 (reflectance ρ1) for plane x < 0, nothing beyond; floor at h2 (ρ2). The edge
        // runs through the beam axis: half the rays on each. Returns ρ/h² per ray (to θ² order),
        // so the reading is (ρ1/h1 + ρ2/h2) / (ρ1/h1² + ρ2/h2²), the deck's share of the weight
        // (ρ1/h1²) / (ρ1/h1² + ρ2/h2²), both within the θ_half² path and cosine factors.
        let (h1, h2, rho1) = (1.0, 2.2, 0.9);
        let sim = footprint_sim(2.3, Some(h2), 2.0);
        let rho2 = sim.noise().background_reflectance;
        let th = 1.15f64.to_radians();
        let edge = |x: f64, _y: f64| (x < 0.0).then_some(rho1);
        let ret = sim
            .footprint_return(&sim.mounts()[0], &level(h1), &edge)
            .unwrap();
        let (a, b) = (rho1 / (h1 * h1), rho2 / (h2 * h2));
        let want = (a * h1 + b * h2) / (a + b);
        assert!(ret.range_m > h1 && ret.range_m < h2);
        assert!(
            (ret.range_m - want).abs() < 2.0 * h2 * th * th,
            "{} vs {want}",
            ret.range_m
        );
        assert!((ret.deck_share - a / (a + b)).abs() < 3.0 * th * th);
        // Strength: half the rays on the deck, half on the dark far floor.
        let full = sim
            .footprint_return(&sim.mounts()[0], &level(h1), &|_, _| Some(rho1))
            .unwrap();
        let s_want = 0.5 * (rho1 / (h1 * h1) + rho2 / (h2 * h2));
        assert!((ret.relative_strength - s_want).abs() < 3.0 * th * th * s_want);
        assert!(ret.relative_strength < 0.6 * full.relative_strength);
        // No floor: the rays off the deck return nothing, the reading is the deck's.
        let bare = footprint_sim(2.3, None, 2.0);
        let r = bare
            .footprint_return(&bare.mounts()[0], &level(h1), &edge)
            .unwrap();
        assert!((r.range_m - h1).abs() < h1 * th * th && r.deck_share == 1.0);
        // Everything off the deck and no floor: no reading at all.
        let r = bare.measure_scene(0, 0, &level(h1), &|_, _| None).unwrap();
        assert_eq!((r.d_m, r.strength), (None, 0));
    }

    #[test]
    fn black_cells_return_less_and_pull_the_mix_towards_white() {
        // A plane tilted 20° about y: across the footprint the range changes with plane x. Black
        // (ρ 0.05) on one side of x = 0, white on the other: the mix leans to the white half's
        // mean range, ≈ (4/3π)·r·tan 20° ≈ 7 mm off the uniform reading for the footprint radius
        // r = 1.5 m·tan 1.8° = 47 mm; swapping the colours leans it the other way.
        let pose = Pose::from_parts(
            Translation3::new(0.0, 0.0, 1.5),
            UnitQuaternion::from_axis_angle(&Vector3::y_axis(), 0.35),
        );
        let sim = footprint_sim(3.6, None, 2.0);
        let m = &sim.mounts()[0];
        let uni = sim.footprint_return(m, &pose, &|_, _| Some(1.0)).unwrap();
        let wb = |x: f64, _y: f64| Some(if x > 0.0 { 0.05 } else { 1.0 });
        let bw = |x: f64, _y: f64| Some(if x > 0.0 { 1.0 } else { 0.05 });
        let a = sim.footprint_return(m, &pose, &wb).unwrap();
        let b = sim.footprint_return(m, &pose, &bw).unwrap();
        let (da, db) = (a.range_m - uni.range_m, b.range_m - uni.range_m);
        let lean =
            4.0 / (3.0 * std::f64::consts::PI) * 1.5 * 1.8f64.to_radians().tan() * 0.35f64.tan();
        assert!(da * db < 0.0, "{da} {db}");
        for e in [da, db] {
            assert!(
                (e.abs() - 0.95 * lean).abs() < 0.25 * lean,
                "{e} vs ≈{lean}"
            );
        }
        assert!(a.relative_strength < 0.6 * uni.relative_strength);
    }

    #[test]
    fn bad_configuration_is_refused() {
        let e = TofSim::new(
            paper_rig(),
            TofNoise {
                dropout_prob: 1.5,
                ..Default::default()
            },
            0,
        )
        .unwrap_err();
        assert!(matches!(
            e,
            TofSimError::BadNoise {
                field: "dropout_prob",
                ..
            }
        ));
        let e = TofSim::new(
            vec![SensorMount {
                pos: [0.0; 3],
                dir: [0.0; 3],
            }],
            TofNoise::default(),
            0,
        )
        .unwrap_err();
        assert_eq!(
            e,
            TofSimError::BadDirection {
                sensor: 1,
                dir: [0.0; 3]
            }
        );
    }
}
