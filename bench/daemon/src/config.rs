//! `crhf run --config bench.toml`: the daemon's one TOML file, validated at start with errors
//! naming the file, line and key (unknown keys rejected). See docs/bench.toml and docs/daemon.md.

use crate::target_stream::MavlinkConfig;
use crhf_bridge::address::Address;
use crhf_devices::benewake::DistanceUnit;
use crhf_devices::camera::CameraFormat;
use crhf_devices::{TofConfig, TofProtocol};
use crhf_estimator::frame::EstimatorOptions;
use crhf_platform::ErrorKind;
use crhf_runs::rundir::{parse_toml, read_text, validate_tag, RunDirError, TagSection};
use crhf_runs::synth::SceneArgs;
use serde::Deserialize;
use std::path::{Path, PathBuf};

/// The whole bench.toml.
#[derive(Debug, Clone, Deserialize)]
pub struct DaemonConfig {
    /// calib.toml (intrinsics, rig geometry, ToF tables), relative to this file.
    pub calib: PathBuf,
    /// The tag to track; default: calib.toml's `[tag]`.
    #[serde(default)]
    pub tag: Option<TagSection>,
    /// The camera (absent with `[sim]`).
    #[serde(default)]
    pub camera: Option<CameraConfig>,
    /// ToF sensors, in rig order (sensor 1 first; each entry's `driver.sensor` is its number).
    #[serde(default)]
    pub tof: Vec<TofEntry>,
    /// The Stewart platform (optional: without it the daemon only streams).
    #[serde(default)]
    pub stewart: Option<StewartSection>,
    /// Estimator options (`[estimator.detector]`, `[estimator.crhf]`, `[estimator.tracker]`, `range_window_s`).
    #[serde(default)]
    pub estimator: EstimatorOptions,
    /// MAVLink output (optional): the bridge's own table, `address` and `profile` included.
    #[serde(default)]
    pub mavlink: Option<MavlinkConfig>,
    /// Recording.
    #[serde(default)]
    pub record: RecordConfig,
    /// Status line.
    #[serde(default)]
    pub status: StatusConfig,
    /// Stop after this many seconds (default: run until Ctrl-C / SIGTERM).
    #[serde(default)]
    pub duration_s: Option<f64>,
    /// The mocked bench instead of `[camera]`, `[[tof]]` and `[stewart]` (docs/bench-sim.toml).
    #[serde(default)]
    pub sim: Option<SimBenchConfig>,
    /// The target gate's residual limits (`crate::gate::ResidualLimits`).
    #[serde(default)]
    pub gate: crate::gate::ResidualLimits,
    /// `[foxglove]`: the live view (`crate::live_view`).
    #[serde(default)]
    pub foxglove: Option<FoxgloveConfig>,
    /// The ToF latency (docs/daemon.md, "ToF latency"): `"calibration"` (the default: the ToF
    /// calibration's, joined with estimates that agree), `"log"` (estimate and report),
    /// `"apply"` (take a significant estimate off the stamps) or milliseconds (fixed).
    #[serde(default)]
    pub tof_latency: crate::pipeline::TofLatencyMode,
}

/// `[foxglove]`: serve the live view over the Foxglove WebSocket protocol.
#[derive(Debug, Clone, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct FoxgloveConfig {
    /// `host:port` to listen on (e.g. "127.0.0.1:8765").
    pub listen: String,
}

/// The top-level keys [`DaemonConfig`] owns; every other top-level key must be one a caller
/// names as owned by another tool (`crhf_calibration::SECTIONS`), or the file is refused.
pub const DAEMON_KEYS: &[&str] = &[
    "calib",
    "tag",
    "camera",
    "tof",
    "stewart",
    "estimator",
    "mavlink",
    "record",
    "status",
    "duration_s",
    "sim",
    "gate",
    "foxglove",
    "tof_latency",
];

/// `[sim]`: the mocked bench of `crhf sim` (renderer camera, PTY ToF ×4, PTY Stewart controller).
#[derive(Debug, Clone, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct SimBenchConfig {
    /// Camera above the platform's home top plate (m).
    #[serde(default = "default_sim_height")]
    pub height_m: f64,
    /// Profile to fly (default: the built-in dynamic deck), relative to the config.
    #[serde(default)]
    pub profile: Option<PathBuf>,
    /// Noise and image seed.
    #[serde(default = "default_sim_seed")]
    pub seed: u64,
    /// Frame rate (Hz).
    #[serde(default = "default_sim_rate")]
    pub rate_hz: f64,
    /// ToF Gaussian noise σ (mm).
    #[serde(default)]
    pub tof_sigma_mm: f64,
    /// ToF dropout probability per reading.
    #[serde(default)]
    pub tof_dropout: f64,
    /// Image noise σ (grey levels).
    #[serde(default)]
    pub noise: f64,
    /// Gaussian blur σ (px).
    #[serde(default)]
    pub blur_px: f64,
    /// `ideal` (default: the exact model, the rig as drawn) or `realistic` (a lab's bench, as
    /// `crhf sim` flies it: docs/fusion.md, "The realistic bench"); the calib file must then come
    /// from a calibration of the same bench (`crhf sim --out DIR`, same `rig_seed`).
    #[serde(default)]
    pub bench: Option<SimBenchKind>,
    /// What lies around the tag board: `plain` (default) or `cluttered`.
    #[serde(default)]
    pub deck: Option<SimDeck>,
    /// Image size [width, height] (default 512 × 512); the intrinsics follow it.
    #[serde(default)]
    pub size: Option<[u32; 2]>,
    /// Render grey frames instead of RGB.
    #[serde(default)]
    pub gray: bool,
    /// Lens distortion [k1, k2, p1, p2, k3] (default none; the realistic bench's own).
    #[serde(default)]
    pub distortion: Option<[f64; 5]>,
    /// ToF quantisation step (mm): 1 = mm output (default), 10 = cm output, 0 = none.
    #[serde(default)]
    pub tof_quantum_mm: Option<f64>,
    /// ToF outlier probability per reading.
    #[serde(default)]
    pub tof_outlier: f64,
    /// ToF reading rate (Hz, default 100).
    #[serde(default)]
    pub tof_rate_hz: Option<f64>,
    /// ToF readings stamped this long (ms) after they were measured (default: the bench's, 20 on
    /// the realistic one, 0 on the ideal one).
    #[serde(default)]
    pub tof_latency_ms: f64,
    /// … varying by ± this much (ms, ≤ the latency).
    #[serde(default)]
    pub tof_jitter_ms: f64,
    /// Each sensor this far (mm) off its drawn place (default: the bench's, 3 on the realistic).
    #[serde(default)]
    pub rig_offset_mm: Option<f64>,
    /// Each beam tilted this far (°) off the optical axis (default: the bench's, 1.5 realistic).
    #[serde(default)]
    pub beam_tilt_deg: Option<f64>,
    /// Seed of the bent rig's directions.
    #[serde(default)]
    pub rig_seed: Option<u64>,
    /// Full angle (°) of each ToF beam's cone (default: the bench's, 2.3 realistic).
    #[serde(default)]
    pub footprint_deg: Option<f64>,
    /// Exposure (ms): motion blur of the deck's own motion (default: the bench's, 8 realistic).
    #[serde(default)]
    pub exposure_ms: Option<f64>,
    /// The camera driver stamps frames this long (ms) after mid-exposure (default: the bench's,
    /// 8 realistic).
    #[serde(default)]
    pub camera_stamp_lag_ms: Option<f64>,
}

/// `[sim] bench`.
#[derive(Debug, Clone, Copy, Deserialize, PartialEq, Eq)]
#[serde(rename_all = "lowercase")]
pub enum SimBenchKind {
    /// The exact model, for tests of the math.
    Ideal,
    /// A lab's bench: rig bent, ToF late with footprints, a real lens known through calibration.
    Realistic,
}

/// `[sim] deck`.
#[derive(Debug, Clone, Copy, Deserialize, PartialEq, Eq)]
#[serde(rename_all = "lowercase")]
pub enum SimDeck {
    /// Nothing around the tag board.
    Plain,
    /// A textured deck around it.
    Cluttered,
}

fn default_sim_height() -> f64 {
    1.2
}
fn default_sim_seed() -> u64 {
    1
}
fn default_sim_rate() -> f64 {
    20.0
}

impl SimBenchConfig {
    /// Values serde cannot check: `Err((key, why))`.
    pub fn check(&self) -> Result<(), (String, String)> {
        let pos = |k: &str, v: f64| {
            if v > 0.0 && v.is_finite() {
                Ok(())
            } else {
                Err((k.to_string(), format!("{v} must be positive")))
            }
        };
        let nonneg = |k: &str, v: f64| {
            if v >= 0.0 && v.is_finite() {
                Ok(())
            } else {
                Err((k.to_string(), format!("{v} must be >= 0")))
            }
        };
        pos("height_m", self.height_m)?;
        pos("rate_hz", self.rate_hz)?;
        nonneg("tof_sigma_mm", self.tof_sigma_mm)?;
        nonneg("noise", self.noise)?;
        nonneg("blur_px", self.blur_px)?;
        if !(0.0..1.0).contains(&self.tof_dropout) {
            return Err(("tof_dropout".into(), "must be within 0..1".into()));
        }
        if !(0.0..1.0).contains(&self.tof_outlier) {
            return Err(("tof_outlier".into(), "must be within 0..1".into()));
        }
        for (k, v) in [
            ("tof_quantum_mm", self.tof_quantum_mm),
            ("rig_offset_mm", self.rig_offset_mm),
            ("beam_tilt_deg", self.beam_tilt_deg),
            ("footprint_deg", self.footprint_deg),
            ("exposure_ms", self.exposure_ms),
            ("camera_stamp_lag_ms", self.camera_stamp_lag_ms),
        ] {
            if let Some(v) = v {
                nonneg(k, v)?;
            }
        }
        if let Some(r) = self.tof_rate_hz {
            pos("tof_rate_hz", r)?;
        }
        // The simulator's own limits (crhf synth's flags).
        if self.rig_offset_mm.is_some_and(|t| t > 50.0) {
            return Err(("rig_offset_mm".into(), "must be at most 50 mm".into()));
        }
        if self.beam_tilt_deg.is_some_and(|t| t > 15.0) {
            return Err(("beam_tilt_deg".into(), "must be at most 15°".into()));
        }
        if self.footprint_deg.is_some_and(|t| t > 10.0) {
            return Err(("footprint_deg".into(), "must be at most 10°".into()));
        }
        if let Some([w, h]) = self.size {
            if !(16..=8192).contains(&w) || !(16..=8192).contains(&h) {
                return Err((
                    "size".into(),
                    format!("[{w}, {h}]: each within 16..=8192 px"),
                ));
            }
        }
        if let Some(k) = self.distortion {
            if let Some(i) = k.iter().position(|v| !v.is_finite()) {
                return Err((
                    format!("distortion[{i}]"),
                    format!("{} is not finite", k[i]),
                ));
            }
        }
        nonneg("tof_latency_ms", self.tof_latency_ms)?;
        nonneg("tof_jitter_ms", self.tof_jitter_ms)?;
        if self.tof_jitter_ms > self.tof_latency_ms {
            return Err((
                "tof_jitter_ms".into(),
                format!(
                    "{} ms is more than tof_latency_ms ({} ms): a reading would be stamped before it was measured",
                    self.tof_jitter_ms, self.tof_latency_ms
                ),
            ));
        }
        Ok(())
    }

    /// The scene options of `crhf sim` these settings describe.
    pub fn scene(&self) -> SceneArgs {
        let d = SceneArgs::default();
        SceneArgs {
            seed: self.seed,
            rate: self.rate_hz,
            tof_sigma_mm: self.tof_sigma_mm,
            tof_dropout: self.tof_dropout,
            noise: self.noise,
            blur_px: self.blur_px,
            bench: self.bench.map(|b| match b {
                SimBenchKind::Ideal => "ideal".into(),
                SimBenchKind::Realistic => "realistic".into(),
            }),
            deck: match self.deck {
                Some(SimDeck::Cluttered) => "cluttered".into(),
                _ => "plain".into(),
            },
            size: self.size.map(|[w, h]| (w, h)),
            gray: self.gray,
            distortion: self.distortion.map(|k| k.to_vec()),
            tof_quantum_mm: self.tof_quantum_mm.unwrap_or(d.tof_quantum_mm),
            tof_outlier: self.tof_outlier,
            tof_rate: self.tof_rate_hz.unwrap_or(d.tof_rate),
            rig_offset_mm: self.rig_offset_mm.unwrap_or(d.rig_offset_mm),
            beam_tilt_deg: self.beam_tilt_deg.unwrap_or(d.beam_tilt_deg),
            rig_seed: self.rig_seed.unwrap_or(d.rig_seed),
            footprint_deg: self.footprint_deg,
            exposure_ms: self.exposure_ms,
            camera_stamp_lag_ms: self.camera_stamp_lag_ms,
            ..d
        }
    }

    /// How late the ToF mocks stamp their readings.
    pub fn timing(&self) -> crhf_runs::synth::TofTimingArgs {
        crhf_runs::synth::TofTimingArgs {
            tof_latency_ms: self.tof_latency_ms,
            tof_jitter_ms: self.tof_jitter_ms,
        }
    }
}

/// `[camera]`.
#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct CameraConfig {
    /// `v4l2:/dev/video0`, or `replay:RUN_DIR` to feed a recording's frames.
    pub address: Address,
    /// GREY, YUYV or MJPG (V4L2).
    #[serde(default = "default_format")]
    pub format: CameraFormat,
    /// Width (px); must match calib.toml.
    pub width: u32,
    /// Height (px); must match calib.toml.
    pub height: u32,
    /// Frame rate (Hz).
    #[serde(default = "default_rate")]
    pub rate_hz: u32,
    /// mmap buffers (V4L2).
    #[serde(default = "default_buffers")]
    pub buffers: u32,
    /// How long after the exposure's middle the camera's timestamp lies where the driver does
    /// not say (ms, V4L2; docs/daemon.md "Camera timestamps").
    #[serde(default)]
    pub timestamp_offset_ms: f64,
    /// Replay at the recorded pace (replay: addresses).
    #[serde(default = "yes")]
    pub realtime: bool,
}

fn default_format() -> CameraFormat {
    CameraFormat::Yuyv
}
fn default_rate() -> u32 {
    30
}
fn default_buffers() -> u32 {
    4
}
fn yes() -> bool {
    true
}

/// One `[[tof]]` sensor: where it is and the driver settings its table gives.
#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(from = "TofTable")]
pub struct TofEntry {
    /// `serial:/dev/ttyUSB0:115200`.
    pub address: Address,
    /// [`TofConfig::new`]'s defaults for the protocol, with the keys the table sets.
    pub driver: TofConfig,
}

/// The keys of a `[[tof]]` table as written; every default is [`TofConfig::new`]'s.
#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct TofTable {
    /// The sensor's address.
    address: Address,
    /// `benewake` (9-byte frames, the default) or `ascii` (millimetre lines).
    #[serde(default)]
    protocol: TofProtocol,
    /// Benewake output unit: `cm` or `mm`.
    unit: Option<DistanceUnit>,
    /// Benewake strength floor.
    strength_floor: Option<u16>,
    /// Readings at or beyond this are out of range (m).
    max_range_m: Option<f64>,
}

impl From<TofTable> for TofEntry {
    fn from(t: TofTable) -> Self {
        // Numbered by its place in the file once the whole list is read (`DaemonConfig::load`).
        let mut driver = TofConfig::new(1, t.protocol);
        if let Some(u) = t.unit {
            driver.unit = u;
        }
        if let Some(f) = t.strength_floor {
            driver.strength_floor = f;
        }
        if let Some(m) = t.max_range_m {
            driver.max_range_m = m;
        }
        TofEntry {
            address: t.address,
            driver,
        }
    }
}

/// `[stewart]`.
#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct StewartSection {
    /// `serial:/dev/ttyUSB4:115200`.
    pub address: Address,
    /// Platform geometry TOML (default: the built-in bench platform).
    #[serde(default)]
    pub platform: Option<PathBuf>,
    /// Camera above the home top plate, looking straight down (m): places FK truth in the camera frame.
    pub camera_height_m: f64,
    /// Motion profile to fly (TOML); none = hold home and stream.
    #[serde(default)]
    pub profile: Option<PathBuf>,
    /// Command rate (Hz).
    #[serde(default = "default_cmd_rate")]
    pub command_rate_hz: f64,
}

fn default_cmd_rate() -> f64 {
    50.0
}

/// `[record]`.
#[derive(Debug, Clone, Default, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RecordConfig {
    /// Run directory to write (none = no recording); `{time}` becomes the start time (UTC, s).
    #[serde(default)]
    pub dir: Option<PathBuf>,
    /// Save every n-th frame's image (1 = all, replays bit for bit; 0 = none).
    #[serde(default = "one")]
    pub frames_every: u64,
}

fn one() -> u64 {
    1
}

/// `[status]`.
#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct StatusConfig {
    /// Seconds between status lines (0 = none).
    #[serde(default = "default_interval")]
    pub interval_s: f64,
}

fn default_interval() -> f64 {
    2.0
}

impl Default for StatusConfig {
    fn default() -> Self {
        StatusConfig {
            interval_s: default_interval(),
        }
    }
}

/// Refuse a top-level key neither [`DAEMON_KEYS`] nor `foreign` names, with its line.
fn check_top_level_keys(path: &Path, text: &str, foreign: &[&str]) -> Result<(), RunDirError> {
    let table: toml::Table = parse_toml(path, text)?;
    for key in table.keys() {
        if DAEMON_KEYS.contains(&key.as_str()) || foreign.contains(&key.as_str()) {
            continue;
        }
        let line = text.lines().position(|l| {
            let l = l.trim_start().trim_start_matches('[').trim_start();
            l.strip_prefix(key.as_str())
                .is_some_and(|rest| rest.starts_with([']', '.', ' ', '=']))
        });
        let mut known: Vec<&str> = DAEMON_KEYS.iter().chain(foreign).copied().collect();
        known.sort_unstable();
        return Err(RunDirError {
            kind: ErrorKind::BadInput,
            file: path.to_path_buf(),
            line: line.map(|i| i + 1),
            field: Some(key.clone()),
            msg: format!("unknown key `{key}`, expected one of {}", known.join(", ")),
        });
    }
    Ok(())
}

/// The dotted key a TOML error on `line` is about (`tof[0].unit`, `camera.address`; a table's
/// own name on its header line), from the table headers above the line and its `key =`.
fn key_at(text: &str, line: usize) -> Option<String> {
    let mut table = String::new();
    let mut arrays: Vec<(String, usize)> = Vec::new();
    for (i, raw) in text.lines().enumerate().take(line) {
        let l = raw.trim();
        let here = i + 1 == line;
        if let Some(rest) = l.strip_prefix("[[") {
            let name = rest.split("]]").next().unwrap_or("").trim().to_string();
            let n = match arrays.iter_mut().find(|(a, _)| *a == name) {
                Some((_, n)) => {
                    *n += 1;
                    *n
                }
                None => {
                    arrays.push((name.clone(), 0));
                    0
                }
            };
            table = format!("{name}[{n}]");
        } else if let Some(rest) = l.strip_prefix('[') {
            table = rest.split(']').next().unwrap_or("").trim().to_string();
        } else if here {
            let key = l.split_once('=').map(|(k, _)| k.trim().trim_matches('"'));
            return match key {
                Some(k) if !k.is_empty() && table.is_empty() => Some(k.to_string()),
                Some(k) if !k.is_empty() => Some(format!("{table}.{k}")),
                _ => (!table.is_empty()).then_some(table),
            };
        }
        if here {
            return (!table.is_empty()).then_some(table);
        }
    }
    None
}

fn bad(file: &Path, key: &str, msg: impl Into<String>) -> RunDirError {
    RunDirError {
        kind: ErrorKind::BadInput,
        file: file.to_path_buf(),
        line: None,
        field: Some(key.to_string()),
        msg: msg.into(),
    }
}

impl DaemonConfig {
    /// Read and validate `path`; relative paths inside are resolved against its directory.
    /// Top-level keys other than [`DAEMON_KEYS`] are refused.
    pub fn load(path: &Path) -> Result<Self, RunDirError> {
        Self::load_beside(path, &[])
    }

    /// As [`DaemonConfig::load`], accepting the top-level sections `foreign` that other tools
    /// own in the same bench.toml (they parse and check them themselves).
    pub fn load_beside(path: &Path, foreign: &[&str]) -> Result<Self, RunDirError> {
        let text = read_text(path)?;
        check_top_level_keys(path, &text, foreign)?;
        let mut c: DaemonConfig = parse_toml(path, &text).map_err(|mut e| {
            // A value serde refused (an address, protocol, unit, …): name its key too.
            if let (None, Some(line)) = (&e.field, e.line) {
                e.field = key_at(&text, line);
            }
            e
        })?;
        for (i, t) in c.tof.iter_mut().enumerate() {
            t.driver.sensor = u8::try_from(i + 1).unwrap_or(u8::MAX);
        }
        let base = path.parent().unwrap_or(Path::new("."));
        let fix = |p: &mut PathBuf| {
            if p.is_relative() {
                *p = base.join(&*p);
            }
        };
        fix(&mut c.calib);
        if let Some(s) = &mut c.stewart {
            if let Some(p) = &mut s.platform {
                fix(p);
            }
            if let Some(p) = &mut s.profile {
                fix(p);
            }
        }
        if let Some(d) = &mut c.record.dir {
            fix(d);
        }
        if let Some(p) = c.sim.as_mut().and_then(|s| s.profile.as_mut()) {
            fix(p);
        }
        c.validate(path)?;
        Ok(c)
    }

    /// Check values serde cannot: every error names its key.
    pub fn validate(&self, file: &Path) -> Result<(), RunDirError> {
        if let Some(sim) = &self.sim {
            sim.check()
                .map_err(|(k, m)| bad(file, &format!("sim.{k}"), m))?;
            for (present, key) in [
                (self.camera.is_some(), "camera"),
                (!self.tof.is_empty(), "tof"),
                (self.stewart.is_some(), "stewart"),
            ] {
                if present {
                    return Err(bad(
                        file,
                        key,
                        "not with [sim]: the mocked bench brings its own camera, ToF sensors and Stewart controller",
                    ));
                }
            }
        }
        let camera = match (&self.camera, &self.sim) {
            (Some(c), _) => c,
            (None, Some(_)) => return self.validate_outputs(file),
            (None, None) => {
                return Err(bad(
                    file,
                    "camera",
                    "missing [camera] (or a [sim] section for the mocked bench)",
                ))
            }
        };
        match &camera.address {
            Address::V4l2 { .. } | Address::Replay { .. } => {}
            other => {
                return Err(bad(
                    file,
                    "camera.address",
                    format!("{other} is not a camera (v4l2:PATH or replay:RUN)"),
                ))
            }
        }
        if camera.width == 0 || camera.height == 0 {
            return Err(bad(
                file,
                "camera.width",
                "width and height must be positive",
            ));
        }
        if camera.rate_hz == 0 {
            return Err(bad(file, "camera.rate_hz", "must be positive"));
        }
        if !(camera.timestamp_offset_ms.is_finite() && camera.timestamp_offset_ms.abs() <= 1000.0) {
            return Err(bad(
                file,
                "camera.timestamp_offset_ms",
                format!(
                    "{}: must be finite and within ±1000 ms",
                    camera.timestamp_offset_ms
                ),
            ));
        }
        if self.tof.len() > 4 {
            return Err(bad(
                file,
                "tof",
                format!("{} sensors given, at most 4", self.tof.len()),
            ));
        }
        for (i, t) in self.tof.iter().enumerate() {
            let m = t.driver.max_range_m;
            if !(m > 0.0 && m.is_finite()) {
                return Err(bad(
                    file,
                    &format!("tof[{i}].max_range_m"),
                    "must be positive",
                ));
            }
        }
        if let Some(s) = &self.stewart {
            if !(s.camera_height_m > 0.0 && s.camera_height_m.is_finite()) {
                return Err(bad(file, "stewart.camera_height_m", "must be positive"));
            }
            if !(s.command_rate_hz >= 1.0 && s.command_rate_hz <= 1000.0) {
                return Err(bad(
                    file,
                    "stewart.command_rate_hz",
                    "must be within 1..=1000",
                ));
            }
        }
        self.validate_outputs(file)
    }

    /// Checks of the sections every bench has (real or `[sim]`): MAVLink, status, duration, estimator.
    fn validate_outputs(&self, file: &Path) -> Result<(), RunDirError> {
        if let Some(t) = &self.tag {
            validate_tag(file, "tag", t)?;
        }
        self.gate
            .check()
            .map_err(|(k, m)| bad(file, &format!("gate.{k}"), m))?;
        if let Some(m) = &self.mavlink {
            if m.links.is_empty() {
                let a = m.address.as_deref().ok_or_else(|| {
                    bad(
                        file,
                        "mavlink.address",
                        "missing (udpout:HOST:PORT, udpin:…, tcp:…, serial:…; or mavlink.links)",
                    )
                })?;
                a.parse::<Address>()
                    .map_err(|e| bad(file, "mavlink.address", e.to_string()))?;
            }
            m.validate()
                .map_err(|e| bad(file, "mavlink", e.to_string()))?;
        }
        if !(self.status.interval_s >= 0.0 && self.status.interval_s.is_finite()) {
            return Err(bad(file, "status.interval_s", "must be >= 0"));
        }
        if let Some(d) = self.duration_s {
            if !(d > 0.0 && d.is_finite()) {
                return Err(bad(file, "duration_s", "must be positive"));
            }
        }
        self.estimator
            .check()
            .map_err(|(k, m)| bad(file, &format!("estimator.{k}"), m))?;
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const GOOD: &str = r#"
calib = "calib.toml"
[camera]
address = "v4l2:/dev/video0"
format = "GREY"
width = 640
height = 480
[[tof]]
address = "serial:/dev/ttyUSB0:115200"
unit = "mm"
[stewart]
address = "serial:/dev/ttyUSB4:115200"
camera_height_m = 1.2
profile = "deck.toml"
[mavlink]
address = "udpout:127.0.0.1:14550"
profile = "ardupilot"
[record]
dir = "runs/x"
"#;

    fn load(text: &str) -> Result<DaemonConfig, RunDirError> {
        let d = tempfile::tempdir().unwrap();
        let p = d.path().join("bench.toml");
        std::fs::write(&p, text).unwrap();
        DaemonConfig::load(&p)
    }

    #[test]
    fn the_example_shape_loads_and_paths_resolve_next_to_it() {
        let c = load(GOOD).unwrap();
        assert!(c.calib.ends_with("calib.toml") && c.calib.is_absolute());
        assert_eq!(c.camera.as_ref().unwrap().format, CameraFormat::Grey);
        let t = &c.tof[0];
        assert_eq!(t.address.to_string(), "serial:/dev/ttyUSB0:115200");
        assert_eq!(t.driver.unit, DistanceUnit::Mm);
        // Every key not given is TofConfig::new's default, and the sensor is numbered by place.
        let mut expect = TofConfig::new(1, TofProtocol::Benewake);
        expect.unit = DistanceUnit::Mm;
        assert_eq!(t.driver, expect);
        assert!(matches!(
            c.stewart.as_ref().unwrap().address,
            Address::Serial { baud: 115200, .. }
        ));
        assert_eq!(c.record.frames_every, 1);
    }

    /// The sections docs/bench.toml carries for `crhf-calibration` (its `SECTIONS`; this crate
    /// cannot name that one, which sits above it).
    const CALIBRATION_SECTIONS: &[&str] = &["validate", "calibrate_tof"];

    #[test]
    fn docs_example_is_valid() {
        let p = Path::new(env!("CARGO_MANIFEST_DIR")).join("../../docs/bench.toml");
        // Its [validate] and [calibrate_tof] belong to crhf-calibration (its `SECTIONS`, a crate
        // above this one), which reads them itself; on their own they are refused.
        let e = DaemonConfig::load(&p).unwrap_err();
        assert_eq!(e.field.as_deref(), Some("calibrate_tof"), "{e}");
        let c = DaemonConfig::load_beside(&p, CALIBRATION_SECTIONS).unwrap();
        assert_eq!(c.tof.len(), 4);
        assert_eq!(
            c.tof.iter().map(|t| t.driver.sensor).collect::<Vec<_>>(),
            [1, 2, 3, 4]
        );
    }

    #[test]
    fn an_unknown_top_level_key_is_refused_with_its_line() {
        let e = load(&format!("{GOOD}\n[valdiate]\nmethod = \"crhf\"\n")).unwrap_err();
        assert_eq!(e.field.as_deref(), Some("valdiate"), "{e}");
        let line = GOOD.lines().count() + 2;
        assert_eq!(e.line, Some(line), "{e}");
        assert!(e.to_string().contains("unknown key"), "{e}");
    }

    #[test]
    fn errors_name_the_key() {
        let e = load(&GOOD.replace("camera_height_m = 1.2", "camera_hieght_m = 1.2")).unwrap_err();
        assert!(e.to_string().contains("camera_hieght_m"), "{e}");
        assert!(e.line.is_some());
        let e = load(&GOOD.replace("unit = \"mm\"", "unit = \"in\"")).unwrap_err();
        assert_eq!(e.field.as_deref(), Some("tof[0].unit"));
        let e = load(&GOOD.replace("v4l2:/dev/video0", "serial:/dev/x:9600")).unwrap_err();
        assert_eq!(e.field.as_deref(), Some("camera.address"));
        let e = load(&GOOD.replace("udpout:127.0.0.1:14550", "carrier-pigeon")).unwrap_err();
        assert_eq!(e.field.as_deref(), Some("mavlink.address"));
        // Estimator options serde cannot check (docs/fusion.md): named with their table path.
        for (table, kv, key) in [
            (
                "estimator.crhf",
                "range_sigma_m = 0.0",
                "estimator.crhf.range_sigma_m",
            ),
            (
                "estimator.crhf",
                "plane_false_reject = 1.5",
                "estimator.crhf.plane_false_reject",
            ),
            (
                "estimator.fused",
                "plane_only_max_xy_m = -0.02",
                "estimator.fused.plane_only_max_xy_m",
            ),
        ] {
            let e = load(&format!("{GOOD}\n[{table}]\n{kv}\n")).unwrap_err();
            assert_eq!(e.field.as_deref(), Some(key), "{e}");
        }
        assert!(load(&format!("{GOOD}\n[estimator.crhf]\nrange_sigma_m = 0.02\n")).is_ok());
    }

    const SIM: &str = r#"
calib = "calib.toml"
[sim]
bench = "realistic"
deck = "cluttered"
size = [1280, 720]
gray = true
tof_quantum_mm = 10.0
tof_latency_ms = 15.0
tof_jitter_ms = 3.0
beam_tilt_deg = 1.0
rig_seed = 4
footprint_deg = 3.0
"#;

    #[test]
    fn the_sim_bench_takes_the_realistic_keys_and_names_a_bad_one() {
        let c = load(SIM).unwrap();
        let sim = c.sim.as_ref().unwrap();
        let scene = sim.scene();
        assert!(scene.realistic());
        assert_eq!(
            (scene.deck.as_str(), scene.size, scene.gray),
            ("cluttered", Some((1280, 720)), true)
        );
        assert_eq!((scene.tof_quantum_mm, scene.beam_tilt_deg), (10.0, 1.0));
        assert_eq!((scene.rig_seed, scene.footprint_deg()), (4, 3.0));
        // Keys not given keep the bench's own values.
        assert_eq!(scene.rig_offset_mm, SceneArgs::default().rig_offset_mm);
        assert_eq!(scene.exposure_ms, None);
        let t = scene.tof_timing(&sim.timing());
        assert_eq!((t.tof_latency_ms, t.tof_jitter_ms), (15.0, 3.0));
        // The realistic bench's latency when none is given; none on the ideal bench.
        let plain = load("calib = \"c.toml\"\n[sim]\nbench = \"realistic\"\n").unwrap();
        let p = plain.sim.unwrap();
        assert_eq!(p.scene().tof_timing(&p.timing()).tof_latency_ms, 20.0);
        let ideal = load("calib = \"c.toml\"\n[sim]\n").unwrap().sim.unwrap();
        assert!(!ideal.scene().realistic());
        assert_eq!(
            ideal.scene().tof_timing(&ideal.timing()).tof_latency_ms,
            0.0
        );

        for (from, to, key) in [
            (
                "tof_jitter_ms = 3.0",
                "tof_jitter_ms = 30.0",
                "sim.tof_jitter_ms",
            ),
            ("size = [1280, 720]", "size = [1280, 0]", "sim.size"),
            (
                "beam_tilt_deg = 1.0",
                "beam_tilt_deg = -1.0",
                "sim.beam_tilt_deg",
            ),
            (
                "footprint_deg = 3.0",
                "footprint_deg = 45.0",
                "sim.footprint_deg",
            ),
        ] {
            let e = load(&SIM.replace(from, to)).unwrap_err();
            assert_eq!(e.field.as_deref(), Some(key), "{e}");
        }
        let e = load(&SIM.replace("\"realistic\"", "\"lab\"")).unwrap_err();
        assert!(e.to_string().contains("bench") && e.line.is_some(), "{e}");
    }

    /// The 1-based line of `text` that contains `needle`.
    fn line_of(text: &str, needle: &str) -> usize {
        text.lines().position(|l| l.contains(needle)).unwrap() + 1
    }

    #[test]
    fn a_bad_typed_value_is_reported_with_its_file_line_and_key() {
        let text = GOOD.replace("unit = \"mm\"", "unit = \"mm\"\nprotocol = \"lidar\"");
        let e = load(&text).unwrap_err();
        assert_eq!(e.line, Some(line_of(&text, "lidar")), "{e}");
        assert_eq!(e.field.as_deref(), Some("tof[0].protocol"), "{e}");
        assert!(e.msg.contains("benewake or ascii"), "{e}");
        assert!(e.file.ends_with("bench.toml"), "{e}");
        assert_eq!(e.kind, ErrorKind::BadInput);
        // A second sensor's bad address: its own index, its own line, the parser's reason.
        let text = GOOD.replace(
            "unit = \"mm\"\n",
            "unit = \"mm\"\n[[tof]]\naddress = \"serial:/dev/ttyUSB1\"\n",
        );
        let e = load(&text).unwrap_err();
        assert_eq!(e.line, Some(line_of(&text, "ttyUSB1")), "{e}");
        assert_eq!(e.field.as_deref(), Some("tof[1].address"), "{e}");
        assert!(e.msg.contains("baud"), "{e}");
        let text = GOOD.replace("v4l2:/dev/video0", "v4l2:");
        let e = load(&text).unwrap_err();
        assert_eq!(e.line, Some(line_of(&text, "v4l2:")), "{e}");
        assert!(
            e.to_string().contains(&format!(
                "bench.toml:{}: field `camera.address`: v4l2: address is missing its path",
                line_of(&text, "v4l2:")
            )),
            "{e}"
        );
        // A missing key is reported at its table.
        let text = GOOD.replace("address = \"serial:/dev/ttyUSB4:115200\"\n", "");
        let e = load(&text).unwrap_err();
        assert_eq!(e.field.as_deref(), Some("stewart"), "{e}");
        assert!(e.msg.contains("address"), "{e}");
    }

    #[test]
    fn tof_defaults_are_the_drivers_and_sensors_are_numbered_in_order() {
        let text = GOOD.replace(
            "unit = \"mm\"\n",
            "unit = \"mm\"\n[[tof]]\naddress = \"serial:/dev/ttyUSB1:115200\"\nprotocol = \"ascii\"\n",
        );
        let c = load(&text).unwrap();
        assert_eq!(c.tof.len(), 2);
        let mut ascii = TofConfig::new(2, TofProtocol::Ascii);
        assert_eq!(c.tof[1].driver, ascii);
        ascii.max_range_m = 3.0;
        let c = load(&text.replace(
            "protocol = \"ascii\"",
            "protocol = \"ascii\"\nmax_range_m = 3.0",
        ))
        .unwrap();
        assert_eq!(c.tof[1].driver, ascii);
        let e = load(&text.replace("protocol = \"ascii\"", "max_range_m = -1.0")).unwrap_err();
        assert_eq!(e.field.as_deref(), Some("tof[1].max_range_m"), "{e}");
    }
}
