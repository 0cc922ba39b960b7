//! The simulated world every mock reads: camera, ToF rig, the textured plane and its motion over time.
//! Gives frames (renderer), ranges (ToF simulation) and the truth pose at any time t; no paper equations.
//!
//! The plane's pose is always given in the camera frame (plane frame → camera frame, the tag pose
//! of docs/conventions.md): the hovering camera is the reference, the deck moves under it. Scenes:
//! - **flight**: a [`TagBoard`] on a moving deck driven by any [`DeckMotion`] — the built-in
//!   [`SineDeck::builtin`] dynamic deck, a [`StaticDeck`], a closure, or a motion profile
//!   (another helper's TOML profiles plug in through the same trait; [`ViewedFrom`] turns a
//!   deck pose in the platform base frame into the camera frame);
//! - **ToF calibration**: a [`PadFloor`] with one disc centred under each beam, the camera rising
//!   ([`RisingCamera`], 0.3 → 2 m by default);
//! - **live ToF calibration**: the same floor under a camera moved while the run goes on
//!   ([`crate::movable_rig::MovableRig`]);
//! - **custom**: any [`PlanarTexture`] (e.g. a chessboard) with any motion.
//!
//! Frames are stamped t = k / rate; frame k's noise is seeded by (seed, k), ToF reading k of
//! sensor s by (seed, s, k), so any frame or reading can be regenerated on its own.
//!
//! ```
//! use crhf_hw_mocks::world::{TagConfig, TofSchedule, World, WorldConfig};
//! let world = World::builtin_flight(&WorldConfig::default(), &TagConfig::default()).unwrap();
//! for frame in world.frames(20.0, 0.1).unwrap() {
//!     // frame.t_s, frame.image (crhf_estimator::Image), frame.truth (tag → camera Pose)
//!     assert!((frame.truth.translation.z - 1.2).abs() < 0.2);
//! }
//! // 100 Hz, first reading 3.7 ms in; sensor 1..=4, d_m = None when there is no reading.
//! for r in world.tof_stream(&TofSchedule::default(), 0.1).unwrap() {
//!     assert!(r.sensor >= 1 && r.sensor <= 4 && r.d_m.is_some() && r.strength > 0);
//! }
//! ```

use crate::range_model::{
    mix, paper_rig, SensorMount, TofNoise, TofReading, TofSim, TofSimError, PAPER_RIG_COLOURS,
};
use crate::render::{RenderError, RenderOptions, Renderer};
use crate::scene::{
    named_colour, Colour, Pad, PadFloor, PlanarTexture, SceneError, TagBoard, TagBoardColours,
    FLOOR_GRAY,
};
use crhf_estimator::frame::TagSpec;
use crhf_estimator::pose::from_euler_rpy;
use crhf_estimator::{CameraModel, Image, Pose};
use nalgebra::{Point3, Translation3, UnitQuaternion};
use serde::{Deserialize, Serialize};
use std::f64::consts::TAU;
use std::sync::Arc;
use thiserror::Error;

/// The pose of the textured plane (plane frame → camera frame) as a function of time (s).
pub trait DeckMotion: Send + Sync {
    /// Plane → camera pose at time `t_s`.
    fn pose(&self, t_s: f64) -> Pose;
}

impl<F: Fn(f64) -> Pose + Send + Sync> DeckMotion for F {
    fn pose(&self, t_s: f64) -> Pose {
        self(t_s)
    }
}

/// A deck that never moves.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct StaticDeck(pub Pose);

impl StaticDeck {
    /// A level deck (rotation = identity) at `height_m` straight below the camera.
    pub fn level(height_m: f64) -> Self {
        Self(Pose::from_parts(
            Translation3::new(0.0, 0.0, height_m),
            UnitQuaternion::identity(),
        ))
    }
}

impl DeckMotion for StaticDeck {
    fn pose(&self, _t_s: f64) -> Pose {
        self.0
    }
}

/// One sinusoid: `amplitude · sin(2π t / period_s + phase_rad)`.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Sine {
    /// Amplitude (metres for translations, radians for angles).
    pub amplitude: f64,
    /// Period, seconds.
    pub period_s: f64,
    /// Phase, radians.
    #[serde(default)]
    pub phase_rad: f64,
}

fn sum_of(s: &[Sine], t: f64) -> f64 {
    s.iter()
        .map(|w| w.amplitude * (TAU * t / w.period_s + w.phase_rad).sin())
        .sum()
}

/// A deck moving by sums of sines per axis around a nominal level pose at `nominal_m`.
///
/// Translation = nominal + (Σx, Σy, Σheave) in the camera frame (heave along the optical axis);
/// rotation = Rz(Σyaw)·Ry(Σpitch)·Rx(Σroll) about the tag centre (docs/conventions.md Euler order).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct SineDeck {
    /// Nominal tag centre in the camera frame, metres.
    pub nominal_m: [f64; 3],
    /// Sway along camera x, metres.
    pub x: Vec<Sine>,
    /// Surge along camera y, metres.
    pub y: Vec<Sine>,
    /// Heave along camera z, metres.
    pub heave: Vec<Sine>,
    /// Roll about x, radians.
    pub roll: Vec<Sine>,
    /// Pitch about y, radians.
    pub pitch: Vec<Sine>,
    /// Yaw about z, radians.
    pub yaw: Vec<Sine>,
}

impl Default for SineDeck {
    fn default() -> Self {
        Self::builtin()
    }
}

impl SineDeck {
    /// The built-in dynamic deck (used by `crhf sim` and `crhf synth flight`), 120 s long:
    ///
    /// | axis  | components (amplitude, period, phase) |
    /// |-------|----------------------------------------|
    /// | x     | 40 mm, 13.1 s, 0.5 rad |
    /// | y     | 30 mm, 17.9 s, 2.3 rad |
    /// | heave | 150 mm, 7.3 s, 0; 50 mm, 3.1 s, 0.7 rad — around 1.2 m |
    /// | roll  | 6°, 9.7 s, 0.3 rad; 2°, 4.3 s, 1.1 rad |
    /// | pitch | 5°, 11.3 s, 1.9 rad; 2°, 5.1 s, 0.4 rad |
    /// | yaw   | 10°, 23 s, 0; 3°, 6.7 s, 2.0 rad |
    ///
    /// Height stays in 1.0–1.4 m, tilt (angle of the deck normal to the optical axis) reaches
    /// about 10°; the periods are incommensurate so 120 s never repeats.
    pub fn builtin() -> Self {
        let d = |deg: f64| deg.to_radians();
        let s = |amplitude, period_s, phase_rad| Sine {
            amplitude,
            period_s,
            phase_rad,
        };
        Self {
            nominal_m: [0.0, 0.0, 1.2],
            x: vec![s(0.04, 13.1, 0.5)],
            y: vec![s(0.03, 17.9, 2.3)],
            heave: vec![s(0.15, 7.3, 0.0), s(0.05, 3.1, 0.7)],
            roll: vec![s(d(6.0), 9.7, 0.3), s(d(2.0), 4.3, 1.1)],
            pitch: vec![s(d(5.0), 11.3, 1.9), s(d(2.0), 5.1, 0.4)],
            yaw: vec![s(d(10.0), 23.0, 0.0), s(d(3.0), 6.7, 2.0)],
        }
    }

    /// Duration of the built-in flight, seconds.
    pub const BUILTIN_DURATION_S: f64 = 120.0;

    /// Check that every period is positive and every value finite.
    pub fn validate(&self) -> Result<(), WorldError> {
        let axes = [
            ("x", &self.x),
            ("y", &self.y),
            ("heave", &self.heave),
            ("roll", &self.roll),
            ("pitch", &self.pitch),
            ("yaw", &self.yaw),
        ];
        for (axis, comps) in axes {
            for c in comps.iter() {
                let ok = c.period_s > 0.0
                    && c.period_s.is_finite()
                    && c.amplitude.is_finite()
                    && c.phase_rad.is_finite();
                if !ok {
                    return Err(WorldError::BadMotion {
                        field: axis,
                        why: "period must be positive, amplitude and phase finite",
                    });
                }
            }
        }
        if !self.nominal_m.iter().all(|v| v.is_finite()) {
            return Err(WorldError::BadMotion {
                field: "nominal_m",
                why: "must be finite",
            });
        }
        Ok(())
    }
}

impl DeckMotion for SineDeck {
    fn pose(&self, t: f64) -> Pose {
        let [nx, ny, nz] = self.nominal_m;
        let tr = Translation3::new(
            nx + sum_of(&self.x, t),
            ny + sum_of(&self.y, t),
            nz + sum_of(&self.heave, t),
        );
        let q = from_euler_rpy(
            sum_of(&self.roll, t),
            sum_of(&self.pitch, t),
            sum_of(&self.yaw, t),
        );
        Pose::from_parts(tr, q)
    }
}

/// A deck motion given in some base frame (e.g. the Stewart platform's), seen from a camera
/// fixed at `camera_from_base` (base → camera): pose = camera_from_base · deck(t).
pub struct ViewedFrom<M: DeckMotion> {
    /// Base frame → camera frame.
    pub camera_from_base: Pose,
    /// Deck (tag) frame → base frame, over time.
    pub deck_in_base: M,
}

impl<M: DeckMotion> DeckMotion for ViewedFrom<M> {
    fn pose(&self, t: f64) -> Pose {
        self.camera_from_base * self.deck_in_base.pose(t)
    }
}

/// The ToF-calibration motion: a level floor, the camera rising linearly from `start_m` to
/// `end_m` over `duration_s` (then holding).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct RisingCamera {
    /// Height at t = 0, metres.
    pub start_m: f64,
    /// Height at t = duration_s, metres.
    pub end_m: f64,
    /// Duration of the rise, seconds.
    pub duration_s: f64,
    /// 0: at constant speed throughout. N ≥ 1: in N equal moves, each from rest to rest
    /// (smoothstep) over [`RisingCamera::MOVE_SHARE`] of its share of the duration and then held,
    /// as a gantry stepping through altitudes does.
    pub steps: u32,
}

impl Default for RisingCamera {
    /// 0.3 → 2.0 m over 3.75 s at constant speed: frames 0..=75 at 20 Hz (`frames(20.0, 3.8)`)
    /// end at 2.0 m.
    fn default() -> Self {
        Self {
            start_m: 0.3,
            end_m: 2.0,
            duration_s: 3.75,
            steps: 0,
        }
    }
}

impl RisingCamera {
    /// Share of each step's time spent moving (the rest is the hold).
    pub const MOVE_SHARE: f64 = 0.6;

    /// Floor height below the camera at time `t`.
    pub fn height(&self, t: f64) -> f64 {
        let f = (t / self.duration_s).clamp(0.0, 1.0);
        let f = if self.steps == 0 {
            f
        } else {
            let n = self.steps as f64;
            let k = (f * n).floor().min(n - 1.0);
            let m = ((f * n - k) / Self::MOVE_SHARE).clamp(0.0, 1.0);
            (k + m * m * (3.0 - 2.0 * m)) / n
        };
        self.start_m + (self.end_m - self.start_m) * f
    }
}

impl DeckMotion for RisingCamera {
    fn pose(&self, t: f64) -> Pose {
        StaticDeck::level(self.height(t)).0
    }
}

/// The tag on the flight deck: the estimator's tag (family, id, size; the one tag model every
/// run.toml, config and estimator shares) on its board. Written flat: `family`, `id`, `size_m`,
/// `board_size_m`, `colours`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct TagConfig {
    /// The tag: AprilTag family, id and edge of the black border square (m).
    #[serde(flatten)]
    pub spec: TagSpec,
    /// Edge of the light-gray square board carrying the tag, metres.
    #[serde(default = "default_board_size_m")]
    pub board_size_m: f64,
    /// Colours of tag and board.
    #[serde(default)]
    pub colours: TagBoardColours,
    /// A cluttered deck around the board (`None`: the board alone on the background).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub deck: Option<crate::clutter::DeckClutter>,
}

fn default_board_size_m() -> f64 {
    0.6
}

impl Default for TagConfig {
    fn default() -> Self {
        Self {
            spec: TagSpec {
                family: "tag36h11".into(),
                id: 3,
                size_m: 0.2,
                extra: Vec::new(),
            },
            board_size_m: default_board_size_m(),
            colours: TagBoardColours::default(),
            deck: None,
        }
    }
}

/// The calibration pads on the ToF-calibration floor.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct PadConfig {
    /// Disc radius, metres (6 cm discs by default).
    pub radius_m: f64,
    /// Colour names, one per sensor in sensor order (blue, green, yellow, red).
    pub colours: Vec<String>,
    /// Explicit disc centres (floor coordinates, metres); `None` = centred under each beam.
    pub centres_m: Option<Vec<[f64; 2]>>,
    /// With `centres_m` `None`: each disc is centred where its beam really touches the floor in
    /// every frame (the spot a lab marks under a beam, wherever a tilted beam moves it as the
    /// camera rises), not only half-way up the rise. For beams along +z over a level floor the
    /// two are the same.
    pub follow_beams: bool,
    /// Floor colour.
    pub floor: Colour,
}

impl Default for PadConfig {
    fn default() -> Self {
        Self {
            radius_m: 0.03,
            colours: PAPER_RIG_COLOURS.iter().map(|s| s.to_string()).collect(),
            centres_m: None,
            follow_beams: true,
            floor: FLOOR_GRAY,
        }
    }
}

/// Camera, rig, rendering, ToF noise and seed: what every scene shares.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct WorldConfig {
    /// The camera (paper's 512×512 by default).
    pub camera: CameraModel,
    /// ToF sensors, index 0 = sensor 1 (the paper's rig by default).
    pub rig: Vec<SensorMount>,
    /// Renderer options.
    pub render: RenderOptions,
    /// ToF noise model.
    pub tof: TofNoise,
    /// Master seed for image noise and ToF noise.
    pub seed: u64,
    /// The camera's exposure and black level drifting frame by frame (`None`: steady).
    pub exposure: Option<ExposureDrift>,
}

impl Default for WorldConfig {
    fn default() -> Self {
        Self {
            camera: CameraModel::paper_default(),
            rig: paper_rig(),
            render: RenderOptions::default(),
            tof: TofNoise::default(),
            seed: 0,
            exposure: None,
        }
    }
}

/// An auto-exposure hunting: the frame's gain and black level drift slowly, as sums of two
/// sines of incommensurate periods with phases drawn from the world's seed. Frame k at t has
/// gain = `RenderOptions::gain` · (1 + `gain_amplitude` · (0.6 sin(2πt/P₁ + φ₁) + 0.4 sin(2πt/P₂ + φ₂)))
/// and offset = `RenderOptions::offset` + `offset_amplitude` · sin(2πt/P₃ + φ₃); P = `periods_s`.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct ExposureDrift {
    /// Largest relative gain excursion (0.15 = ±15 %).
    pub gain_amplitude: f64,
    /// Largest black-level excursion, grey levels.
    pub offset_amplitude: f64,
    /// Periods P₁, P₂ (gain) and P₃ (black level), seconds.
    pub periods_s: [f64; 3],
}

impl Default for ExposureDrift {
    /// ±15 % gain over 4.7 s and 11.3 s, ±6 grey levels of black level over 7.9 s.
    fn default() -> Self {
        Self {
            gain_amplitude: 0.15,
            offset_amplitude: 6.0,
            periods_s: [4.7, 11.3, 7.9],
        }
    }
}

impl ExposureDrift {
    /// (gain factor, black-level offset in grey levels) at `t_s` for a world of seed `seed`.
    pub fn at(&self, t_s: f64, seed: u64) -> (f64, f64) {
        let phase = |k: u64| {
            (mix(seed ^ 0xE7A0_5000_0000_0000 ^ k) >> 11) as f64 / (1u64 << 53) as f64 * TAU
        };
        let w = |k: usize| TAU * t_s / self.periods_s[k] + phase(k as u64);
        let g = 1.0 + self.gain_amplitude * (0.6 * w(0).sin() + 0.4 * w(1).sin());
        (g, self.offset_amplitude * w(2).sin())
    }

    /// Check the amplitudes (gain within ±90 %) and periods (positive, finite).
    pub fn validate(&self) -> Result<(), WorldError> {
        if !(self.gain_amplitude >= 0.0 && self.gain_amplitude <= 0.9) {
            return Err(WorldError::BadRate {
                field: "exposure.gain_amplitude (0..=0.9)",
                value: self.gain_amplitude,
            });
        }
        if !(self.offset_amplitude >= 0.0 && self.offset_amplitude <= 100.0) {
            return Err(WorldError::BadRate {
                field: "exposure.offset_amplitude (0..=100)",
                value: self.offset_amplitude,
            });
        }
        for p in self.periods_s {
            if !(p > 0.0 && p.is_finite()) {
                return Err(WorldError::BadRate {
                    field: "exposure.periods_s",
                    value: p,
                });
            }
        }
        Ok(())
    }
}

/// Reflectance of the darkest print in the near infrared the ToF sensors see (matte black ink
/// or paper still returns a few per cent; 0 would let a footprint inside a black border return
/// nothing at all).
pub const BLACK_REFLECTANCE: f64 = 0.05;

/// A colour's reflectance for the ToF sensors' footprint: from [`BLACK_REFLECTANCE`] (black)
/// to 1 (white), linear in its mean channel (a black tag cell returns less than a white one).
pub fn reflectance(c: Colour) -> f64 {
    let m = ((c[0] + c[1] + c[2]) as f64 / (3.0 * 255.0)).clamp(0.0, 1.0);
    BLACK_REFLECTANCE + (1.0 - BLACK_REFLECTANCE) * m
}

/// Errors building a world.
#[derive(Debug, Error, PartialEq)]
pub enum WorldError {
    /// Renderer configuration.
    #[error(transparent)]
    Render(#[from] RenderError),
    /// ToF configuration.
    #[error(transparent)]
    Tof(#[from] TofSimError),
    /// Scene (tag, pads) configuration.
    #[error(transparent)]
    Scene(#[from] SceneError),
    /// The pad list does not match the rig.
    #[error("pads: {got} {what} given for {sensors} sensors")]
    PadCount {
        /// What was counted (colours, centres).
        what: &'static str,
        /// How many were given.
        got: usize,
        /// Sensors in the rig.
        sensors: usize,
    },
    /// A beam never meets the calibration floor, so no pad can sit under it.
    #[error("ToF sensor {sensor}'s beam does not meet the calibration floor")]
    BeamMissesFloor {
        /// Sensor number, 1-based.
        sensor: usize,
    },
    /// A motion parameter is unusable.
    #[error("deck motion field {field}: {why}")]
    BadMotion {
        /// Field at fault.
        field: &'static str,
        /// What is wrong.
        why: &'static str,
    },
    /// A rate or duration is not positive and finite.
    #[error("{field} = {value} must be positive and finite")]
    BadRate {
        /// Field at fault.
        field: &'static str,
        /// Offending value.
        value: f64,
    },
}

/// What is painted on the plane.
#[derive(Clone)]
pub enum SceneTexture {
    /// The AprilTag board (flight scenes).
    Tag(TagBoard),
    /// The four-pad floor (ToF calibration).
    Pads(PadFloor),
    /// Anything else (e.g. a chessboard).
    Custom(Arc<dyn PlanarTexture + Send + Sync>),
}

impl std::fmt::Debug for SceneTexture {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            SceneTexture::Tag(b) => f.debug_tuple("Tag").field(b).finish(),
            SceneTexture::Pads(p) => f.debug_tuple("Pads").field(p).finish(),
            SceneTexture::Custom(_) => f.write_str("Custom(..)"),
        }
    }
}

/// One rendered frame with its truth.
#[derive(Debug, Clone, PartialEq)]
pub struct Frame {
    /// Frame number from 0.
    pub index: u64,
    /// Capture time, seconds since the run's start.
    pub t_s: f64,
    /// The image.
    pub image: Image,
    /// Plane (tag) → camera pose at `t_s`.
    pub truth: Pose,
}

/// One ToF reading in the asynchronous stream.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct TofSample {
    /// Capture time, seconds since the run's start.
    pub t_s: f64,
    /// Sensor number, 1-based (as in ranges.csv).
    pub sensor: u8,
    /// Measured distance, metres; `None` = no reading.
    pub d_m: Option<f64>,
    /// Signal strength (0 with no reading).
    pub strength: u16,
    /// Exact geometric range at `t_s` (truth).
    pub exact_m: Option<f64>,
}

/// When the ToF sensors sample: reading k of sensor s (1-based) is at
/// `offset_s + (s − 1)·stagger_s + k / rate_hz`.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct TofSchedule {
    /// Readings per second per sensor.
    pub rate_hz: f64,
    /// Time of the first reading of sensor 1, seconds.
    pub offset_s: f64,
    /// Extra delay per sensor number, seconds (0 = all four together).
    pub stagger_s: f64,
}

impl Default for TofSchedule {
    /// 100 Hz, first reading 3.7 ms after the first frame (as in the example run), no stagger.
    fn default() -> Self {
        Self {
            rate_hz: 100.0,
            offset_s: 0.0037,
            stagger_s: 0.0,
        }
    }
}

/// The shared truth of one simulated run.
pub struct World {
    camera: CameraModel,
    texture: SceneTexture,
    motion: Box<dyn DeckMotion>,
    renderer: Renderer,
    tof: TofSim,
    seed: u64,
    pad_colours: Vec<String>,
    /// Pads re-centred under the beams in every frame ([`PadConfig::follow_beams`]).
    follow: Option<PadFloorSpec>,
    /// Per-frame exposure drift.
    exposure: Option<ExposureDrift>,
}

/// The discs and floor of a pad floor whose discs follow the beams.
#[derive(Debug, Clone)]
struct PadFloorSpec {
    radius_m: f64,
    colours: Vec<crate::scene::Colour>,
    floor: crate::scene::Colour,
}

/// Salt separating frame-noise seeds from ToF seeds.
const FRAME_SALT: u64 = 0xF7A3_E5C1_0000_0000;

impl World {
    /// A world showing `texture` moved by `motion`.
    pub fn new(
        cfg: &WorldConfig,
        texture: SceneTexture,
        motion: Box<dyn DeckMotion>,
    ) -> Result<Self, WorldError> {
        let renderer = Renderer::new(cfg.camera, cfg.render.clone())?;
        let tof = TofSim::new(cfg.rig.clone(), cfg.tof, cfg.seed)?;
        if let Some(e) = &cfg.exposure {
            e.validate()?;
        }
        Ok(Self {
            camera: cfg.camera,
            texture,
            motion,
            renderer,
            tof,
            seed: cfg.seed,
            pad_colours: Vec::new(),
            follow: None,
            exposure: cfg.exposure,
        })
    }

    /// A flight scene: the tag board moved by `motion` (e.g. `SineDeck::builtin()` or
    /// `StaticDeck::level(2.0)`).
    pub fn flight(
        cfg: &WorldConfig,
        tag: &TagConfig,
        motion: Box<dyn DeckMotion>,
    ) -> Result<Self, WorldError> {
        let board = TagBoard::from_family_name(
            &tag.spec.family,
            tag.spec.id,
            tag.spec.size_m,
            tag.board_size_m,
            tag.colours,
        )?
        .with_extra(
            &crhf_estimator::apriltag::TagFamily::new(&tag.spec.family)
                .map_err(SceneError::from)?,
            &tag.spec.extra,
        )?
        .with_deck(tag.deck)?;
        Self::new(cfg, SceneTexture::Tag(board), motion)
    }

    /// The built-in dynamic-deck flight (120 s of [`SineDeck::builtin`]).
    pub fn builtin_flight(cfg: &WorldConfig, tag: &TagConfig) -> Result<Self, WorldError> {
        Self::flight(cfg, tag, Box::new(SineDeck::builtin()))
    }

    /// The static-deck scene: a level tag board at `height_m`.
    pub fn static_deck(
        cfg: &WorldConfig,
        tag: &TagConfig,
        height_m: f64,
    ) -> Result<Self, WorldError> {
        if !(height_m > 0.0 && height_m.is_finite()) {
            return Err(WorldError::BadRate {
                field: "height_m",
                value: height_m,
            });
        }
        Self::flight(cfg, tag, Box::new(StaticDeck::level(height_m)))
    }

    /// The ToF-calibration scene: one pad per sensor on a level floor, the camera rising.
    /// Pads sit where each beam meets the floor half-way up the rise (for the default +z
    /// beams that is straight below the sensor at every height).
    pub fn tof_calibration(
        cfg: &WorldConfig,
        pads: &PadConfig,
        rise: RisingCamera,
    ) -> Result<Self, WorldError> {
        for (field, v) in [
            ("rise.start_m", rise.start_m),
            ("rise.end_m", rise.end_m),
            ("rise.duration_s", rise.duration_s),
        ] {
            if !(v > 0.0 && v.is_finite()) {
                return Err(WorldError::BadRate { field, value: v });
            }
        }
        Self::pad_floor(cfg, pads, Box::new(rise), 0.5 * (rise.start_m + rise.end_m))
    }

    /// The live ToF-calibration scene: the pads of [`World::tof_calibration`] under a camera
    /// whose height over them is `camera_height(t)`, set while the run goes on — e.g. a
    /// [`crate::movable_rig::MovableRig`]'s height (a person or a lift moving the rig when asked), less the heave of
    /// a platform carrying the pads. Pads sit where each beam meets the floor at `pad_height_m`.
    pub fn tof_calibration_movable(
        cfg: &WorldConfig,
        pads: &PadConfig,
        camera_height: Box<dyn Fn(f64) -> f64 + Send + Sync>,
        pad_height_m: f64,
    ) -> Result<Self, WorldError> {
        if !(pad_height_m > 0.0 && pad_height_m.is_finite()) {
            return Err(WorldError::BadRate {
                field: "pad_height_m",
                value: pad_height_m,
            });
        }
        let motion = move |t: f64| StaticDeck::level(camera_height(t)).0;
        Self::pad_floor(cfg, pads, Box::new(motion), pad_height_m)
    }

    fn pad_floor(
        cfg: &WorldConfig,
        pads: &PadConfig,
        motion: Box<dyn DeckMotion>,
        pad_height_m: f64,
    ) -> Result<Self, WorldError> {
        let n = cfg.rig.len();
        if pads.colours.len() != n {
            return Err(WorldError::PadCount {
                what: "colours",
                got: pads.colours.len(),
                sensors: n,
            });
        }
        let centres: Vec<[f64; 2]> = match &pads.centres_m {
            Some(c) if c.len() != n => {
                return Err(WorldError::PadCount {
                    what: "centres",
                    got: c.len(),
                    sensors: n,
                })
            }
            Some(c) => c.clone(),
            None => {
                let mid = StaticDeck::level(pad_height_m).0;
                let mut v = Vec::with_capacity(n);
                for (k, m) in cfg.rig.iter().enumerate() {
                    let hit = m
                        .exact_range(&mid)
                        .and_then(|d| m.point_at(d))
                        .ok_or(WorldError::BeamMissesFloor { sensor: k + 1 })?;
                    let p = mid.inverse() * Point3::from(hit);
                    v.push([p.x, p.y]);
                }
                v
            }
        };
        let mut list = Vec::with_capacity(n);
        for (name, c) in pads.colours.iter().zip(&centres) {
            list.push(Pad {
                centre_m: *c,
                radius_m: pads.radius_m,
                colour: named_colour(name)?,
            });
        }
        let follow = (pads.follow_beams && pads.centres_m.is_none()).then(|| PadFloorSpec {
            radius_m: pads.radius_m,
            colours: list.iter().map(|p| p.colour).collect(),
            floor: pads.floor,
        });
        let floor = PadFloor::new(list, pads.floor, None)?;
        // The pads are told apart by colour (the paper's Table 1): the calibration scene is
        // rendered in RGB whatever the flight's format.
        let rgb = WorldConfig {
            render: crate::render::RenderOptions {
                format: crate::render::OutputFormat::Rgb,
                ..cfg.render.clone()
            },
            ..cfg.clone()
        };
        let mut w = Self::new(&rgb, SceneTexture::Pads(floor), motion)?;
        w.pad_colours = pads.colours.clone();
        w.follow = follow;
        Ok(w)
    }

    /// The camera.
    pub fn camera(&self) -> &CameraModel {
        &self.camera
    }

    /// The ToF sensors (index 0 = sensor 1).
    pub fn rig(&self) -> &[SensorMount] {
        self.tof.mounts()
    }

    /// The master seed of image and ToF noise.
    pub fn seed(&self) -> u64 {
        self.seed
    }

    /// Pad colour names in sensor order (ToF-calibration scenes; empty otherwise).
    pub fn pad_colours(&self) -> &[String] {
        &self.pad_colours
    }

    /// What is painted on the plane.
    pub fn texture(&self) -> &SceneTexture {
        &self.texture
    }

    /// The renderer (camera and options).
    pub fn renderer(&self) -> &Renderer {
        &self.renderer
    }

    /// Plane (tag) → camera pose at `t_s`: the truth.
    pub fn truth(&self, t_s: f64) -> Pose {
        self.motion.pose(t_s)
    }

    /// Render the view at `t_s` with frame `index`'s noise (and the exposure drift at `t_s`,
    /// when it drifts). With an exposure time (`RenderOptions::exposure_s` > 0) `t_s` is its
    /// middle: the deck's own motion over up to `exposure_samples` equal slices of it is averaged
    /// (motion blur), so the blurred frame is centred on the truth at `t_s`.
    pub fn render_at(&self, index: u64, t_s: f64) -> Image {
        let seed = mix(self.seed ^ FRAME_SALT ^ mix(index));
        let drifted = self.exposure.and_then(|e| {
            let (g, o) = e.at(t_s, self.seed);
            let base = self.renderer.options();
            let opts = RenderOptions {
                gain: base.gain * g,
                offset: base.offset + o,
                ..base.clone()
            };
            self.renderer.with_options(opts).ok()
        });
        let renderer = drifted.as_ref().unwrap_or(&self.renderer);
        let opts = renderer.options();
        let n = if opts.exposure_s > 0.0 && opts.exposure_samples > 1 {
            let half = 0.5 * opts.exposure_s;
            let blur = self.image_motion_px(t_s - half, t_s + half);
            // As many instants as the blur needs (a quarter pixel apart), at most the option's:
            // a deck at rest costs one render.
            ((blur / 0.25).ceil() as usize).clamp(1, opts.exposure_samples as usize)
        } else {
            1
        };
        if n > 1 {
            let times = (0..n).map(|i| t_s + opts.exposure_s * ((i as f64 + 0.5) / n as f64 - 0.5));
            let poses: Vec<Pose> = times.map(|t| self.truth(t)).collect();
            return match &self.texture {
                SceneTexture::Tag(b) => renderer.render_exposure_of(&poses, b, seed),
                SceneTexture::Pads(p) => {
                    let at: Vec<_> = poses
                        .into_iter()
                        .map(|pose| {
                            let floor = self.pads_under_beams(&pose).unwrap_or_else(|| p.clone());
                            (pose, floor)
                        })
                        .collect();
                    renderer.render_exposure(&at, seed)
                }
                SceneTexture::Custom(c) => renderer.render_exposure_of(&poses, c.as_ref(), seed),
            };
        }
        let pose = self.truth(t_s);
        match &self.texture {
            SceneTexture::Tag(b) => renderer.render(&pose, b, seed),
            SceneTexture::Pads(p) => match self.pads_under_beams(&pose) {
                Some(moved) => renderer.render(&pose, &moved, seed),
                None => renderer.render(&pose, p, seed),
            },
            SceneTexture::Custom(c) => renderer.render(&pose, c.as_ref(), seed),
        }
    }

    /// How far (px, pinhole) points of the plane near its origin move in the image between
    /// `t0` and `t1`: the length of the motion blur an exposure over them shows.
    fn image_motion_px(&self, t0: f64, t1: f64) -> f64 {
        let (a, b) = (self.truth(t0), self.truth(t1));
        let cam = self.renderer.camera();
        let px = |pose: &Pose, p: Point3<f64>| {
            let q = pose * p;
            (cam.fx * q.x / q.z, cam.fy * q.y / q.z)
        };
        [
            (-0.1, -0.1),
            (0.1, -0.1),
            (0.1, 0.1),
            (-0.1, 0.1),
            (0.0, 0.0),
        ]
        .iter()
        .map(|&(x, y)| {
            let p = Point3::new(x, y, 0.0);
            let ((u0, v0), (u1, v1)) = (px(&a, p), px(&b, p));
            let d = ((u1 - u0).powi(2) + (v1 - v0).powi(2)).sqrt();
            if d.is_finite() {
                d
            } else {
                0.0
            }
        })
        .fold(0.0, f64::max)
    }

    /// The (gain factor, black-level offset) frames at `t_s` are rendered with on top of the
    /// configured ones ((1, 0) when the exposure is steady).
    pub fn exposure_at(&self, t_s: f64) -> (f64, f64) {
        self.exposure.map_or((1.0, 0.0), |e| e.at(t_s, self.seed))
    }

    /// `f` given the reflectance of the scene's texture at the plane pose `pose` (the pads where
    /// they are at `pose`).
    fn with_reflectance<R>(
        &self,
        pose: &Pose,
        f: impl FnOnce(&dyn Fn(f64, f64) -> Option<f64>) -> R,
    ) -> R {
        let refl = |t: &dyn PlanarTexture, x: f64, y: f64| t.colour(x, y).map(reflectance);
        match &self.texture {
            SceneTexture::Tag(b) => f(&|x, y| refl(b, x, y)),
            SceneTexture::Pads(p) => {
                let moved = self.pads_under_beams(pose);
                let floor = moved.as_ref().unwrap_or(p);
                f(&|x, y| refl(floor, x, y))
            }
            SceneTexture::Custom(c) => f(&|x, y| refl(c.as_ref(), x, y)),
        }
    }

    /// Reading `index` of sensor `sensor` (0-based) at the plane pose `pose`: the footprint over
    /// the scene's texture, or the single ray on the unbounded plane (range_model docs).
    fn measure_tof(&self, sensor: usize, index: u64, pose: &Pose) -> Option<TofReading> {
        if self.tof.noise().footprint_deg == 0.0 {
            return self.tof.measure(sensor, index, pose);
        }
        self.with_reflectance(pose, |r| self.tof.measure_scene(sensor, index, pose, r))
    }

    /// What sensor `sensor` (1-based) reads at `t_s` before its noise: the footprint's
    /// strength-weighted range over the scene (range_model docs), or the axis's exact range
    /// without a footprint; `None` = no return. What the PTY ToF mocks range.
    pub fn noiseless_range(&self, sensor: u8, t_s: f64) -> Option<f64> {
        self.noiseless_return(sensor, t_s).map(|r| r.0)
    }

    /// [`World::noiseless_range`] and the strength the sensor reports with it (`TofNoise`'s
    /// model: over the footprint's reflectance and distance, or the one ray's distance).
    pub fn noiseless_return(&self, sensor: u8, t_s: f64) -> Option<(f64, u16)> {
        let m = self.rig().get((sensor as usize).checked_sub(1)?)?;
        let pose = self.truth(t_s);
        let nz = self.tof.noise();
        if nz.footprint_deg == 0.0 {
            let d = m.exact_range(&pose)?;
            return Some((d, nz.ray_strength(d)));
        }
        let ret = self.with_reflectance(&pose, |r| self.tof.footprint_return(m, &pose, r))?;
        Some((ret.range_m, nz.footprint_strength(&ret)))
    }

    /// The pad floor with each disc centred where its beam touches the floor at `pose`
    /// (`None` unless the pads follow the beams, or when a beam misses the floor).
    fn pads_under_beams(&self, pose: &Pose) -> Option<PadFloor> {
        let spec = self.follow.as_ref()?;
        let mut list = Vec::with_capacity(spec.colours.len());
        for (m, colour) in self.tof.mounts().iter().zip(&spec.colours) {
            let hit = m.exact_range(pose).and_then(|d| m.point_at(d))?;
            let p = pose.inverse() * Point3::from(hit);
            list.push(Pad {
                centre_m: [p.x, p.y],
                radius_m: spec.radius_m,
                colour: *colour,
            });
        }
        PadFloor::new(list, spec.floor, None).ok()
    }

    /// Frame `index` at `rate_hz` (t = index / rate_hz).
    pub fn frame(&self, index: u64, rate_hz: f64) -> Frame {
        let t_s = index as f64 / rate_hz;
        Frame {
            index,
            t_s,
            image: self.render_at(index, t_s),
            truth: self.truth(t_s),
        }
    }

    /// All frames of a run of `duration_s` at `rate_hz`: t = k / rate for k < round(duration·rate).
    pub fn frames(&self, rate_hz: f64, duration_s: f64) -> Result<Frames<'_>, WorldError> {
        let count = count(rate_hz, duration_s)?;
        Ok(Frames {
            world: self,
            rate_hz,
            next: 0,
            count,
        })
    }

    /// Reading `index` of every sensor against the plane at `t_s` (index 0 = sensor 1).
    pub fn ranges_at(&self, t_s: f64, index: u64) -> Vec<TofReading> {
        let pose = self.truth(t_s);
        (0..self.tof.mounts().len())
            .filter_map(|s| self.measure_tof(s, index, &pose))
            .collect()
    }

    /// One reading of sensor `sensor` (1-based) at `t_s`, noise from reading number `index`.
    pub fn range(&self, sensor: u8, t_s: f64, index: u64) -> Option<TofReading> {
        let s = (sensor as usize).checked_sub(1)?;
        self.measure_tof(s, index, &self.truth(t_s))
    }

    /// The asynchronous ToF stream of a run of `duration_s`, in time order (sensor order at
    /// equal times): every reading with t < duration_s.
    pub fn tof_stream(
        &self,
        schedule: &TofSchedule,
        duration_s: f64,
    ) -> Result<Vec<TofSample>, WorldError> {
        if !(schedule.rate_hz > 0.0 && schedule.rate_hz.is_finite()) {
            return Err(WorldError::BadRate {
                field: "tof rate_hz",
                value: schedule.rate_hz,
            });
        }
        for (field, v) in [
            ("tof offset_s", schedule.offset_s),
            ("tof stagger_s", schedule.stagger_s),
        ] {
            if !(v >= 0.0 && v.is_finite()) {
                return Err(WorldError::BadRate { field, value: v });
            }
        }
        if !(duration_s > 0.0 && duration_s.is_finite()) {
            return Err(WorldError::BadRate {
                field: "duration_s",
                value: duration_s,
            });
        }
        let mut out = Vec::new();
        for s in 0..self.tof.mounts().len() {
            let t0 = schedule.offset_s + s as f64 * schedule.stagger_s;
            let mut k = 0u64;
            loop {
                let t_s = t0 + k as f64 / schedule.rate_hz;
                if t_s >= duration_s {
                    break;
                }
                if let Some(r) = self.measure_tof(s, k, &self.truth(t_s)) {
                    out.push(TofSample {
                        t_s,
                        sensor: (s + 1) as u8,
                        d_m: r.d_m,
                        strength: r.strength,
                        exact_m: r.exact_m,
                    });
                }
                k += 1;
            }
        }
        out.sort_by(|a, b| a.t_s.total_cmp(&b.t_s).then(a.sensor.cmp(&b.sensor)));
        Ok(out)
    }
}

fn count(rate_hz: f64, duration_s: f64) -> Result<u64, WorldError> {
    if !(rate_hz > 0.0 && rate_hz.is_finite()) {
        return Err(WorldError::BadRate {
            field: "frame rate_hz",
            value: rate_hz,
        });
    }
    if !(duration_s > 0.0 && duration_s.is_finite()) {
        return Err(WorldError::BadRate {
            field: "duration_s",
            value: duration_s,
        });
    }
    Ok((duration_s * rate_hz).round() as u64)
}

/// Iterator over the frames of a run (see [`World::frames`]).
pub struct Frames<'a> {
    world: &'a World,
    rate_hz: f64,
    next: u64,
    count: u64,
}

impl Iterator for Frames<'_> {
    type Item = Frame;
    fn next(&mut self) -> Option<Frame> {
        if self.next >= self.count {
            return None;
        }
        let f = self.world.frame(self.next, self.rate_hz);
        self.next += 1;
        Some(f)
    }

    fn size_hint(&self) -> (usize, Option<usize>) {
        let n = (self.count - self.next) as usize;
        (n, Some(n))
    }
}

impl ExactSizeIterator for Frames<'_> {}

#[cfg(test)]
mod tests {
    use super::*;
    use crhf_estimator::pose::tilt;

    #[test]
    fn a_stepped_rise_moves_from_rest_to_rest_and_holds() {
        let r = RisingCamera {
            steps: 4,
            ..RisingCamera::default()
        };
        let share = r.duration_s / 4.0;
        let speed = |t: f64| (r.height(t + 1e-4) - r.height(t - 1e-4)) / 2e-4;
        for k in 0..4 {
            let t0 = k as f64 * share;
            // At rest where each move starts and ends, held until the next.
            assert!(speed(t0 + 1e-3).abs() < 0.01, "step {k} start");
            let end = t0 + RisingCamera::MOVE_SHARE * share;
            assert!(speed(end - 1e-3).abs() < 0.01, "step {k} end");
            let held = r.start_m + (r.end_m - r.start_m) * (k + 1) as f64 / 4.0;
            assert!((r.height(end + 0.05) - held).abs() < 1e-12, "step {k} hold");
            // Faster than the average speed mid-move.
            assert!(
                speed(t0 + 0.5 * RisingCamera::MOVE_SHARE * share)
                    > (r.end_m - r.start_m) / r.duration_s
            );
        }
        let hs: Vec<f64> = (0..=400)
            .map(|i| r.height(i as f64 * r.duration_s / 400.0))
            .collect();
        assert!(hs.windows(2).all(|w| w[1] >= w[0]), "monotone");
        assert_eq!((hs[0], hs[400]), (r.start_m, r.end_m));
        assert_eq!(RisingCamera::default().height(1.0), 0.3 + 1.7 / 3.75);
    }

    #[test]
    fn tag_config_holds_the_estimators_tag_and_is_written_flat() {
        let t = TagConfig::default();
        let text = toml::to_string(&t).unwrap();
        assert!(
            text.starts_with("family = \"tag36h11\"\nid = 3\nsize_m = 0.2\nboard_size_m = 0.6\n"),
            "{text}"
        );
        assert_eq!(toml::from_str::<TagConfig>(&text).unwrap(), t);
        let small: TagConfig =
            toml::from_str("family = \"tag36h11\"\nid = 5\nsize_m = 0.1\n").unwrap();
        assert_eq!(
            small.spec,
            TagSpec {
                family: "tag36h11".into(),
                id: 5,
                size_m: 0.1,
                extra: Vec::new(),
            }
        );
        assert_eq!((small.board_size_m, small.colours), (0.6, t.colours));
        let e =
            toml::from_str::<TagConfig>("family = \"tag36h11\"\nid = 5\nsize_m = 0.1\nsize = 1\n")
                .unwrap_err();
        assert!(e.to_string().contains("unknown field `size`"), "{e}");
    }

    #[test]
    fn builtin_deck_stays_in_its_documented_envelope() {
        let m = SineDeck::builtin();
        m.validate().unwrap();
        let (mut zmin, mut zmax, mut tmax) = (f64::MAX, f64::MIN, 0.0f64);
        for k in 0..2400 {
            let p = m.pose(k as f64 * 0.05);
            let z = p.translation.z;
            zmin = zmin.min(z);
            zmax = zmax.max(z);
            tmax = tmax.max(tilt(&p));
        }
        assert!(
            zmin >= 1.0 - 1e-9 && zmax <= 1.4 + 1e-9,
            "z in [{zmin}, {zmax}]"
        );
        assert!(
            zmin < 1.05 && zmax > 1.35,
            "heave too small: [{zmin}, {zmax}]"
        );
        let tdeg = tmax.to_degrees();
        assert!((8.0..=11.0).contains(&tdeg), "max tilt {tdeg}°");
    }

    #[test]
    fn sine_axes_follow_the_euler_convention() {
        let m = SineDeck {
            nominal_m: [0.0, 0.0, 1.0],
            x: vec![],
            y: vec![],
            heave: vec![],
            roll: vec![Sine {
                amplitude: 0.1,
                period_s: 4.0,
                phase_rad: 0.0,
            }],
            pitch: vec![],
            yaw: vec![],
        };
        // At t = 1 s the roll is 0.1 rad: a rotation about camera x.
        let p = m.pose(1.0);
        let want = UnitQuaternion::from_axis_angle(&nalgebra::Vector3::x_axis(), 0.1);
        assert!(p.rotation.angle_to(&want) < 1e-12);
        assert!((p.translation.z - 1.0).abs() < 1e-15);
    }

    #[test]
    fn closures_and_viewed_from_are_deck_motions() {
        let f = |t: f64| StaticDeck::level(1.0 + t).0;
        assert!((f.pose(0.5).translation.z - 1.5).abs() < 1e-15);
        // Camera 2 m above a base, looking down (base z up → camera z down: rotate π about x).
        let cam_from_base = Pose::from_parts(
            Translation3::new(0.0, 0.0, 2.0),
            UnitQuaternion::from_axis_angle(&nalgebra::Vector3::x_axis(), std::f64::consts::PI),
        );
        let deck = |t: f64| {
            Pose::from_parts(
                Translation3::new(0.0, 0.0, 0.3 + 0.1 * t),
                UnitQuaternion::from_axis_angle(&nalgebra::Vector3::x_axis(), std::f64::consts::PI),
            )
        };
        let v = ViewedFrom {
            camera_from_base: cam_from_base,
            deck_in_base: deck,
        };
        let p = v.pose(1.0);
        // Deck top at 0.4 m above the base: 1.6 m below the camera, level.
        assert!((p.translation.vector - nalgebra::Vector3::new(0.0, 0.0, 1.6)).norm() < 1e-12);
        assert!(p.rotation.angle() < 1e-12);
    }

    #[test]
    fn rising_camera_and_pads_under_the_beams() {
        let cfg = WorldConfig::default();
        let w =
            World::tof_calibration(&cfg, &PadConfig::default(), RisingCamera::default()).unwrap();
        assert!((w.truth(0.0).translation.z - 0.3).abs() < 1e-12);
        assert!((w.truth(3.75).translation.z - 2.0).abs() < 1e-12);
        assert!((w.truth(10.0).translation.z - 2.0).abs() < 1e-12);
        let SceneTexture::Pads(floor) = w.texture() else {
            panic!("not a pad floor")
        };
        for (pad, m) in floor.pads().iter().zip(w.rig()) {
            assert!((pad.centre_m[0] - m.pos[0]).abs() < 1e-12);
            assert!((pad.centre_m[1] - m.pos[1]).abs() < 1e-12);
        }
        assert_eq!(floor.pads()[0].colour, [0.0, 0.0, 255.0]);
        assert_eq!(w.pad_colours()[3], "red");
        let bad = PadConfig {
            colours: vec!["blue".into()],
            ..Default::default()
        };
        assert!(matches!(
            World::tof_calibration(&cfg, &bad, RisingCamera::default()),
            Err(WorldError::PadCount { .. })
        ));
    }

    #[test]
    fn an_exposure_blurs_a_moving_deck_and_not_one_at_rest() {
        // The deck slides 0.5 m/s in x at 1 m: over 8 ms that is 4 mm, ~1.9 px at the
        // default camera: several instants, a frame unlike the instant's; at rest, one render.
        let mut cfg = WorldConfig::default();
        cfg.render.format = crate::render::OutputFormat::Gray;
        let sliding = |t: f64| {
            Pose::from_parts(
                Translation3::new(0.5 * t, 0.0, 1.0),
                UnitQuaternion::identity(),
            )
        };
        let still = |_t: f64| StaticDeck::level(1.0).0;
        let tag = TagConfig::default();
        let instant = World::flight(&cfg, &tag, Box::new(sliding)).unwrap();
        let rest = World::flight(&cfg, &tag, Box::new(still)).unwrap();
        cfg.render.exposure_s = 0.008;
        let exposed = World::flight(&cfg, &tag, Box::new(sliding)).unwrap();
        let rest_exposed = World::flight(&cfg, &tag, Box::new(still)).unwrap();
        let blur = exposed.image_motion_px(-0.004, 0.004);
        assert!((1.5..2.5).contains(&blur), "{blur} px");
        let (a, b) = (instant.render_at(3, 0.1), exposed.render_at(3, 0.1));
        let differ = a.data.iter().zip(&b.data).filter(|(x, y)| x != y).count();
        assert!(differ > 500, "{differ} pixels differ");
        assert_eq!(rest.render_at(3, 0.1), rest_exposed.render_at(3, 0.1));
    }

    #[test]
    fn stream_is_asynchronous_sorted_and_reproducible() {
        let cfg = WorldConfig {
            tof: TofNoise {
                sigma_m: 0.003,
                dropout_prob: 0.05,
                ..Default::default()
            },
            seed: 11,
            ..Default::default()
        };
        let w = World::builtin_flight(&cfg, &TagConfig::default()).unwrap();
        let sched = TofSchedule {
            stagger_s: 0.002,
            ..Default::default()
        };
        let s = w.tof_stream(&sched, 1.0).unwrap();
        assert_eq!(s.len(), 4 * 100);
        assert!(s.windows(2).all(|p| p[0].t_s <= p[1].t_s));
        let first3 = s.iter().find(|r| r.sensor == 3).unwrap();
        assert!((first3.t_s - (0.0037 + 2.0 * 0.002)).abs() < 1e-12);
        // Each exact range is the beam–plane distance at that instant.
        for r in &s {
            let m = &w.rig()[r.sensor as usize - 1];
            assert_eq!(r.exact_m, m.exact_range(&w.truth(r.t_s)));
        }
        let again = World::builtin_flight(&cfg, &TagConfig::default()).unwrap();
        assert_eq!(s, again.tof_stream(&sched, 1.0).unwrap());
        assert!(w
            .tof_stream(
                &TofSchedule {
                    rate_hz: 0.0,
                    ..sched
                },
                1.0
            )
            .is_err());
    }

    fn small_camera() -> CameraModel {
        CameraModel {
            width: 64,
            height: 64,
            fx: 60.0,
            fy: 60.0,
            cx: 31.5,
            cy: 31.5,
            dist: [0.0; 5],
        }
    }

    #[test]
    fn exposure_drift_scales_each_frame_by_its_own_gain_and_black_level() {
        let cfg = WorldConfig {
            camera: small_camera(),
            render: RenderOptions {
                format: crate::render::OutputFormat::Gray,
                ..Default::default()
            },
            exposure: Some(ExposureDrift::default()),
            seed: 4,
            ..Default::default()
        };
        let grey = Arc::new(crate::scene::Uniform([100.0; 3]));
        let w = World::new(
            &cfg,
            SceneTexture::Custom(grey),
            Box::new(StaticDeck::level(1.0)),
        )
        .unwrap();
        let (mut lo, mut hi) = (f64::MAX, f64::MIN);
        for k in 0..40u64 {
            let t = k as f64 * 0.75;
            let (g, o) = w.exposure_at(t);
            lo = lo.min(g);
            hi = hi.max(g);
            let img = w.render_at(k, t);
            let mean = img.data.iter().map(|&v| v as f64).sum::<f64>() / img.data.len() as f64;
            // Every pixel is 100·g + o, rounded.
            assert!(
                (mean - (100.0 * g + o)).abs() <= 0.5,
                "frame {k}: {mean} vs {}",
                100.0 * g + o
            );
        }
        assert!(lo >= 0.85 && hi <= 1.15, "gain in [{lo}, {hi}]");
        assert!(hi - lo > 0.15, "the gain hardly drifts: [{lo}, {hi}]");
        // Steady without drift; the drift is the seed's.
        let steady = World::new(
            &WorldConfig {
                exposure: None,
                ..cfg.clone()
            },
            SceneTexture::Custom(Arc::new(crate::scene::Uniform([100.0; 3]))),
            Box::new(StaticDeck::level(1.0)),
        )
        .unwrap();
        assert_eq!(steady.exposure_at(3.0), (1.0, 0.0));
        assert_ne!(
            ExposureDrift::default().at(3.0, 4),
            ExposureDrift::default().at(3.0, 5)
        );
        let bad = WorldConfig {
            exposure: Some(ExposureDrift {
                gain_amplitude: 2.0,
                ..Default::default()
            }),
            ..cfg
        };
        assert!(World::static_deck(&bad, &TagConfig::default(), 1.0).is_err());
    }

    #[test]
    fn a_footprint_on_the_board_edge_reads_between_board_and_floor() {
        // The board (0.6 m) shifted so sensor 3's beam axis (x = −0.0969) meets its edge
        // (plane x = −0.3); the floor 1.3 m further. Sensors 1 and 2 stay well on the board.
        let a = 0.137 * std::f64::consts::FRAC_1_SQRT_2;
        let cfg = WorldConfig {
            tof: TofNoise {
                footprint_deg: 2.3,
                background_m: Some(2.5),
                quantum_m: 0.0,
                ..Default::default()
            },
            ..Default::default()
        };
        let pose = Pose::from_parts(
            Translation3::new(0.3 - a, 0.0, 1.2),
            UnitQuaternion::identity(),
        );
        let w = World::flight(&cfg, &TagConfig::default(), Box::new(StaticDeck(pose))).unwrap();
        let r: Vec<TofReading> = w.ranges_at(0.0, 0);
        for k in [0, 1] {
            let d = r[k].d_m.unwrap();
            assert!((d - 1.2).abs() < 1e-3, "sensor {}: {d}", k + 1);
        }
        let d3 = r[2].d_m.unwrap();
        assert!(d3 > 1.25 && d3 < 2.45, "sensor 3 should fly: {d3}");
        assert!(r[2].strength < r[0].strength);
        assert_eq!(r[2].exact_m, Some(1.2));
        assert_eq!(w.noiseless_range(3, 0.0), Some(d3));
    }

    #[test]
    fn frames_are_stamped_at_the_rate_with_truth() {
        let cfg = WorldConfig {
            camera: small_camera(),
            ..Default::default()
        };
        let w = World::builtin_flight(&cfg, &TagConfig::default()).unwrap();
        let frames: Vec<_> = w.frames(20.0, 0.25).unwrap().collect();
        assert_eq!(frames.len(), 5);
        for (k, f) in frames.iter().enumerate() {
            assert_eq!(f.index, k as u64);
            assert!((f.t_s - k as f64 * 0.05).abs() < 1e-12);
            assert_eq!(f.truth, SineDeck::builtin().pose(f.t_s));
            assert_eq!((f.image.width, f.image.height), (64, 64));
        }
        assert!(w.frames(0.0, 1.0).is_err());
    }
}
