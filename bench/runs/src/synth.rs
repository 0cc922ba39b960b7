//! `crhf synth {camera-calibration|tof-calibration|flight} OUT`: synthetic run directories
//! (docs/run-directory.md) from the hw-mocks renderer and ToF simulation, with truth.csv.

use crate::rundir::{
    CameraSection, RangeRow, RigSection, RunDirWriter, RunKind, RunSection, RunToml, SensorSpec,
};
use anyhow::Context;
use crhf_hw_mocks::render::OutputFormat;
use crhf_hw_mocks::world::{
    DeckMotion, PadConfig, RisingCamera, SineDeck, StaticDeck, TagConfig, TofSchedule, World,
    WorldConfig,
};
use std::path::{Path, PathBuf};

/// Scene and sensor options shared by the synthetic runs.
#[derive(clap::Args, Debug, Clone)]
pub struct SceneArgs {
    /// Seed of image and ToF noise.
    #[arg(long, default_value_t = 1)]
    pub seed: u64,
    /// Frame rate (Hz).
    #[arg(long, default_value_t = 20.0)]
    pub rate: f64,
    /// ToF Gaussian noise σ (mm).
    #[arg(long, default_value_t = 0.0)]
    pub tof_sigma_mm: f64,
    /// ToF quantisation step (mm): 1 = mm output, 10 = cm output, 0 = none.
    #[arg(long, default_value_t = 1.0)]
    pub tof_quantum_mm: f64,
    /// ToF dropout probability per reading.
    #[arg(long, default_value_t = 0.0)]
    pub tof_dropout: f64,
    /// ToF outlier probability per reading.
    #[arg(long, default_value_t = 0.0)]
    pub tof_outlier: f64,
    /// ToF reading rate (Hz).
    #[arg(long, default_value_t = 100.0)]
    pub tof_rate: f64,
    /// Gaussian blur σ (px).
    #[arg(long, default_value_t = 0.0)]
    pub blur_px: f64,
    /// Additive image noise σ (grey levels).
    #[arg(long, default_value_t = 0.0)]
    pub noise: f64,
    /// Lighting gain (on the realistic bench, × its nominal exposure 0.8).
    #[arg(long, default_value_t = 1.0)]
    pub gain: f64,
    /// Render gray frames instead of RGB.
    #[arg(long)]
    pub gray: bool,
    /// Lens distortion k1,k2,p1,p2,k3 (default none).
    #[arg(long, value_delimiter = ',', allow_hyphen_values = true)]
    pub distortion: Option<Vec<f64>>,
    /// Image size WxH (default the paper's 512x512); focal lengths scale with the width,
    /// the principal point sits at the centre, unless `--intrinsics` gives them.
    #[arg(long, value_parser = parse_size)]
    pub size: Option<(u32, u32)>,
    /// Intrinsics fx,fy,cx,cy in pixels (default: follow `--size`).
    #[arg(long, value_delimiter = ',', allow_hyphen_values = true)]
    pub intrinsics: Option<Vec<f64>>,
    /// What lies around the tag board: `plain` (nothing) or `cluttered` (a textured deck).
    #[arg(long, default_value = "plain", value_parser = ["plain", "cluttered"])]
    pub deck: String,
    /// A bent rig: each ToF sensor sits this far (mm) off its drawn place, in a direction of
    /// the camera's x–y plane drawn from `--rig-seed`. run.toml keeps the drawn rig: only the
    /// simulator knows (the ToF calibration has to find it).
    #[arg(long, default_value_t = 0.0)]
    pub rig_offset_mm: f64,
    /// A bent rig: each ToF beam tilted this far (degrees) off the optical axis, towards a
    /// direction drawn from `--rig-seed`; run.toml still says +z.
    #[arg(long, default_value_t = 0.0)]
    pub beam_tilt_deg: f64,
    /// Seed of the bent rig's directions (the same rig for its calibration and its flights,
    /// whatever their noise `--seed`).
    #[arg(long, default_value_t = 1)]
    pub rig_seed: u64,
    /// `ideal`: the exact model (rig as drawn, the camera run.toml states, ToF stamped when
    /// measured) for tests of the math; `realistic`: a lab's bench (docs/fusion.md, "The
    /// realistic bench"): the rig bent 3 mm / 1.5° (unless `--rig-offset-mm`/`--beam-tilt-deg`
    /// say otherwise), ToF stamped 20 ± 2 ms late, and a real lens (focal lengths and principal
    /// point off the drawing, radial distortion) known only through camera calibration, run.toml
    /// stating the drawing; each ToF beam a 2.3° cone over the scene (the lab floor 2 m out
    /// beyond the deck), the frame gain hunting ± 15 %, and the camera driver stamping frames
    /// 8 ms after mid-exposure (which the software is told, unless
    /// `--camera-timestamp-offset-ms` says otherwise). Default: `crhf sim` realistic, `crhf
    /// synth` ideal.
    #[arg(long, value_parser = ["ideal", "realistic"])]
    pub bench: Option<String>,
    /// Exposure time (ms): each frame integrates the deck's own motion over it (motion blur),
    /// centred on the frame's time. Default: 8 ms on the realistic bench, 0 (an instant) on the
    /// ideal one.
    #[arg(long)]
    pub exposure_ms: Option<f64>,
    /// Full angle (degrees) of each ToF beam's cone: the reading is the strength-weighted return
    /// of the footprint (a black tag cell returns less than a white one; across the deck's edge
    /// the floor below mixes in). 0 = one ray; default 0, the realistic bench 2.3 (a TFmini).
    #[arg(long)]
    pub footprint_deg: Option<f64>,
    /// The lab floor, this far (m) along the optical axis, that beams off the deck return from;
    /// default: none (no return) on the ideal bench, 2.0 m on the realistic one.
    #[arg(long)]
    pub tof_floor_m: Option<f64>,
    /// Auto-exposure hunting: the frame gain drifts by up to ± this fraction (and the black
    /// level by up to ± 40× it in grey levels) over seconds; default 0, the realistic bench 0.15.
    #[arg(long)]
    pub exposure_drift: Option<f64>,
    /// The synthetic camera's driver stamps each frame this long (ms) after the middle of its
    /// exposure (end of readout); default 0, the realistic bench 8.
    #[arg(long)]
    pub camera_stamp_lag_ms: Option<f64>,
    /// What the user told the software about it (bench.toml's `camera.timestamp_offset_ms`):
    /// taken off every frame stamp. Default: the driver's documented lag (`--camera-stamp-lag-ms`,
    /// a user who read the docs); 0 shows what happens when they do not.
    #[arg(long, allow_hyphen_values = true)]
    pub camera_timestamp_offset_ms: Option<f64>,
    /// Another tag on the pad (repeatable): `ID,SIZE_M,X_M,Y_M`, the main tag's family and
    /// orientation, centred at (X, Y) of the main tag's frame; run.toml lists it under
    /// `[[tag.extra]]` and the board grows to carry it (docs/run-directory.md).
    #[arg(long = "extra-tag", value_parser = parse_pad_tag, allow_hyphen_values = true)]
    pub extra_tag: Vec<crhf_estimator::pad::PadTag>,
}

/// Parse `ID,SIZE_M,X_M,Y_M` (e.g. `5,0.1,0.8,0`).
pub fn parse_pad_tag(s: &str) -> Result<crhf_estimator::pad::PadTag, String> {
    let f: Vec<&str> = s.split(',').map(str::trim).collect();
    let bad = || format!("pad tag {s:?} is not ID,SIZE_M,X_M,Y_M (e.g. 5,0.1,0.8,0)");
    let [id, size, x, y] = f[..] else {
        return Err(bad());
    };
    let num = |v: &str| v.parse::<f64>().map_err(|_| bad());
    Ok(crhf_estimator::pad::PadTag {
        id: id.parse().map_err(|_| bad())?,
        size_m: num(size)?,
        x_m: num(x)?,
        y_m: num(y)?,
    })
}

/// The realistic bench's ToF beam: a TFmini's 2.3° full angle.
pub const REALISTIC_FOOTPRINT_DEG: f64 = 2.3;
/// The realistic bench's lab floor beyond the deck, along the optical axis (m).
pub const REALISTIC_FLOOR_M: f64 = 2.0;
/// The realistic bench's auto-exposure hunting: ± 15 % gain.
pub const REALISTIC_EXPOSURE_DRIFT: f64 = 0.15;
/// The realistic bench's nominal exposure (× `--gain`): white paper at 204 of 255, the headroom
/// an auto exposure keeps for its highlights, so the ± 15 % hunting does not clip them.
pub const REALISTIC_GAIN: f64 = 0.8;
/// The realistic bench's camera stamps: end of readout, this long after mid-exposure (ms).
pub const REALISTIC_CAMERA_STAMP_LAG_MS: f64 = 8.0;

/// The realistic bench's rig: sensors this far off their drawn places (mm) …
pub const REALISTIC_RIG_OFFSET_MM: f64 = 3.0;
/// … and beams tilted this far off the optical axis (degrees).
pub const REALISTIC_BEAM_TILT_DEG: f64 = 1.5;
/// Moves of the realistic bench's ToF-calibration rise (`RisingCamera::steps`) in `crhf sim`
/// and `crhf bench accuracy --bench realistic`, as a lab steps a gantry through altitudes: a
/// speed that changes lets the calibration tell the ToF latency and fit its tables without it.
/// With ranges stamped 20 ms late, 8 steps calibrate the exact-range scenes' pitch to 0.026 /
/// 0.058 / 0.134° at 1.2 / 2 / 3 m, where a constant-speed rise (whose lag the tables absorb as
/// a range offset) gave 0.065 / 0.082 / 0.164°.
pub const REALISTIC_CALIBRATION_STEPS: u32 = 8;

/// The realistic bench's ToF strength: a white target filling the beam at 1 m reads 6000,
/// falling as 1/d² and with the reflectance under the footprint (the lab floor's 0.16 reads 240 at
/// 2 m; a strength under the driver's floor of 100 is no reading, as on a TFmini).
pub const REALISTIC_TOF_STRENGTH: (f64, f64) = (6000.0, 2.0);

/// The realistic bench's ToF latency and jitter (ms).
pub const REALISTIC_TOF_LATENCY_MS: (f64, f64) = (20.0, 2.0);
/// The realistic bench's exposure (ms, unless `--exposure-ms`): motion blur of the deck's own
/// motion.
pub const REALISTIC_EXPOSURE_MS: f64 = 8.0;
/// The realistic bench's lens distortion k1, k2, p1, p2, k3 (unless `--distortion`).
pub const REALISTIC_DISTORTION: [f64; 5] = [-0.12, 0.035, 0.0006, -0.0004, 0.0];

/// The camera a realistic bench really has for `drawn`: focal lengths 1.2 % / 0.9 % longer,
/// principal point (+2.6, −1.9) px off, the given distortion.
pub fn realistic_camera(
    drawn: &crhf_estimator::CameraModel,
    dist: [f64; 5],
) -> crhf_estimator::CameraModel {
    crhf_estimator::CameraModel {
        fx: drawn.fx * 1.012,
        fy: drawn.fy * 1.009,
        cx: drawn.cx + 2.6,
        cy: drawn.cy - 1.9,
        dist,
        ..*drawn
    }
}

/// The drawn rig bent as `--rig-offset-mm` / `--beam-tilt-deg` say: sensor k moved by
/// `offset_m` towards angle φ_k and its beam tilted by `tilt_rad` towards angle ψ_k (φ, ψ
/// uniform, from `seed`). What the simulator's ToF sensors really are.
pub fn bend_rig(
    drawn: &[crhf_hw_mocks::range_model::SensorMount],
    offset_m: f64,
    tilt_rad: f64,
    seed: u64,
) -> Vec<crhf_hw_mocks::range_model::SensorMount> {
    use rand::{Rng, SeedableRng};
    let mut rng = rand::rngs::StdRng::seed_from_u64(seed ^ 0xB3E7_0000_0000_0017);
    drawn
        .iter()
        .map(|m| {
            let phi: f64 = rng.gen_range(0.0..std::f64::consts::TAU);
            let psi: f64 = rng.gen_range(0.0..std::f64::consts::TAU);
            let mut b = *m;
            b.pos[0] += offset_m * phi.cos();
            b.pos[1] += offset_m * phi.sin();
            let (st, ct) = tilt_rad.sin_cos();
            let d = nalgebra::Vector3::from(m.dir).normalize();
            // Tilt about the axis perpendicular to the beam and to (cos ψ, sin ψ, 0).
            let towards = nalgebra::Vector3::new(psi.cos(), psi.sin(), 0.0);
            let side = (towards - d * d.dot(&towards)).normalize();
            b.dir = (d * ct + side * st).normalize().into();
            b
        })
        .collect()
}

/// A bad scene flag: bad input (exit 65) naming the flag.
fn flag_error(flag: &str, msg: String) -> anyhow::Error {
    crate::rundir::RunDirError::flag(flag, msg).into()
}

/// `v` when it is finite and within `range`, else the flag's error: "`flag` `v`: need `need`".
fn flag_within(
    flag: &str,
    v: f64,
    range: std::ops::RangeInclusive<f64>,
    need: &str,
) -> anyhow::Result<f64> {
    if v.is_finite() && range.contains(&v) {
        Ok(v)
    } else {
        Err(flag_error(flag, format!("{flag} {v}: need {need}")))
    }
}

/// Parse `WxH` (e.g. `1280x720`).
pub fn parse_size(s: &str) -> Result<(u32, u32), String> {
    let (w, h) = s
        .split_once(['x', 'X'])
        .ok_or_else(|| format!("size {s:?} is not WxH (e.g. 1280x720)"))?;
    let dim = |v: &str| match v.trim().parse::<u32>() {
        Ok(n) if (16..=8192).contains(&n) => Ok(n),
        _ => Err(format!(
            "size {s:?}: {v:?} is not a whole number of pixels in 16..=8192"
        )),
    };
    Ok((dim(w)?, dim(h)?))
}

/// The paper's camera resized to `width` × `height`: fx, fy scale with the width (the same
/// field of view across), the principal point at the image centre ((W − 1)/2, (H − 1)/2 in
/// docs/conventions.md pixels), no distortion.
pub fn camera_for_size(width: u32, height: u32) -> crhf_estimator::CameraModel {
    let p = crhf_estimator::CameraModel::paper_default();
    let s = width as f64 / p.width as f64;
    crhf_estimator::CameraModel {
        width,
        height,
        fx: p.fx * s,
        fy: p.fy * s,
        cx: (width as f64 - 1.0) / 2.0,
        cy: (height as f64 - 1.0) / 2.0,
        dist: [0.0; 5],
    }
}

impl Default for SceneArgs {
    fn default() -> Self {
        Self {
            seed: 1,
            rate: 20.0,
            tof_sigma_mm: 0.0,
            tof_quantum_mm: 1.0,
            tof_dropout: 0.0,
            tof_outlier: 0.0,
            tof_rate: 100.0,
            blur_px: 0.0,
            noise: 0.0,
            gain: 1.0,
            gray: false,
            distortion: None,
            size: None,
            intrinsics: None,
            deck: "plain".into(),
            rig_offset_mm: 0.0,
            beam_tilt_deg: 0.0,
            rig_seed: 1,
            bench: None,
            exposure_ms: None,
            footprint_deg: None,
            tof_floor_m: None,
            exposure_drift: None,
            camera_stamp_lag_ms: None,
            camera_timestamp_offset_ms: None,
            extra_tag: Vec::new(),
        }
    }
}

impl SceneArgs {
    /// The rig as drawn (what run.toml says): the paper's.
    pub fn drawn_rig(&self) -> Vec<crhf_hw_mocks::range_model::SensorMount> {
        WorldConfig::default().rig
    }

    /// Whether the bench is the realistic one (`--bench realistic`).
    pub fn realistic(&self) -> bool {
        self.bench.as_deref() == Some("realistic")
    }

    /// These options with the bench `kind` unless `--bench` chose one.
    pub fn with_default_bench(&self, kind: &str) -> Self {
        let mut s = self.clone();
        s.bench.get_or_insert_with(|| kind.to_string());
        s
    }

    /// The ToF stamping: `given`, or the realistic bench's latency where none was given.
    pub fn tof_timing(&self, given: &TofTimingArgs) -> TofTimingArgs {
        if self.realistic() && given.tof_latency_ms == 0.0 {
            TofTimingArgs {
                tof_latency_ms: REALISTIC_TOF_LATENCY_MS.0,
                tof_jitter_ms: REALISTIC_TOF_LATENCY_MS.1,
            }
        } else {
            *given
        }
    }

    /// `given`, else `realistic` on the realistic bench and 0 (the imperfection off) on the
    /// ideal one.
    fn or_bench(&self, given: Option<f64>, realistic: f64) -> f64 {
        given.unwrap_or(if self.realistic() { realistic } else { 0.0 })
    }

    /// Moves of this bench's ToF-calibration rise (`RisingCamera::steps`):
    /// [`REALISTIC_CALIBRATION_STEPS`] on the realistic bench; the ideal one stamps ranges when
    /// measured and keeps its constant-speed rise (0).
    pub fn calibration_steps(&self) -> u32 {
        if self.realistic() {
            REALISTIC_CALIBRATION_STEPS
        } else {
            0
        }
    }

    /// The ToF footprint's full angle (degrees): `--footprint-deg`, else the bench's.
    pub fn footprint_deg(&self) -> f64 {
        self.or_bench(self.footprint_deg, REALISTIC_FOOTPRINT_DEG)
    }

    /// How long after mid-exposure the synthetic camera's driver stamps a frame (s).
    pub fn camera_stamp_lag_s(&self) -> f64 {
        self.or_bench(self.camera_stamp_lag_ms, REALISTIC_CAMERA_STAMP_LAG_MS) / 1000.0
    }

    /// What the software takes off every frame stamp (s): `--camera-timestamp-offset-ms`, else
    /// the driver's documented lag.
    pub fn camera_timestamp_offset_s(&self) -> f64 {
        self.camera_timestamp_offset_ms
            .map_or(self.camera_stamp_lag_s(), |v| v / 1000.0)
    }

    /// Frame stamps minus the true mid-exposure times (s): the driver's lag less what the
    /// software takes off. 0 when the user knows the lag (or there is none).
    pub fn camera_stamp_error_s(&self) -> f64 {
        self.camera_stamp_lag_s() - self.camera_timestamp_offset_s()
    }

    /// Check the camera stamping options (finite, within ±1 s as bench.toml's).
    fn check_camera_stamps(&self) -> anyhow::Result<()> {
        for (flag, v) in [
            ("--camera-stamp-lag-ms", self.camera_stamp_lag_ms),
            (
                "--camera-timestamp-offset-ms",
                self.camera_timestamp_offset_ms,
            ),
        ] {
            if let Some(v) = v {
                if !(v.is_finite() && v.abs() <= 1000.0) {
                    return Err(flag_error(
                        flag,
                        format!("{flag} {v}: must be finite and within ±1000 ms"),
                    ));
                }
            }
        }
        Ok(())
    }

    /// The camera as drawn: what run.toml states — the simulator's own camera on the ideal
    /// bench; on the realistic one the drawing (no distortion, focal lengths and principal point
    /// as `--size`/`--intrinsics` say), which the lens really differs from.
    pub fn nominal_camera(&self) -> anyhow::Result<crhf_estimator::CameraModel> {
        if !self.realistic() {
            return Ok(self.world_config()?.camera);
        }
        let drawn = SceneArgs {
            bench: None,
            distortion: None,
            ..self.clone()
        };
        Ok(drawn.world_config()?.camera)
    }

    /// The world configuration these options describe (the rig bent as they say).
    pub fn world_config(&self) -> anyhow::Result<WorldConfig> {
        let mut cfg = WorldConfig::default();
        cfg.seed = self.seed;
        let (mut off, mut tilt) = (self.rig_offset_mm, self.beam_tilt_deg);
        if self.realistic() && off == 0.0 && tilt == 0.0 {
            (off, tilt) = (REALISTIC_RIG_OFFSET_MM, REALISTIC_BEAM_TILT_DEG);
        }
        if !(off.is_finite() && (0.0..=50.0).contains(&off)) {
            return Err(flag_error(
                "--rig-offset-mm",
                format!("--rig-offset-mm {off}: need 0 ≤ offset ≤ 50 mm"),
            ));
        }
        if !(tilt.is_finite() && (0.0..=15.0).contains(&tilt)) {
            return Err(flag_error(
                "--beam-tilt-deg",
                format!("--beam-tilt-deg {tilt}: need 0 ≤ tilt ≤ 15°"),
            ));
        }
        if off > 0.0 || tilt > 0.0 {
            cfg.rig = bend_rig(
                &self.drawn_rig(),
                off / 1000.0,
                tilt.to_radians(),
                self.rig_seed,
            );
        }
        cfg.tof.footprint_deg = flag_within(
            "--footprint-deg",
            self.footprint_deg(),
            0.0..=10.0,
            "0 ≤ full angle ≤ 10°",
        )?;
        cfg.tof.background_m = match self.tof_floor_m {
            Some(f) if !(f > 0.0 && f.is_finite()) => {
                return Err(flag_error(
                    "--tof-floor-m",
                    format!("--tof-floor-m {f}: need a positive distance"),
                ))
            }
            Some(f) => Some(f),
            None => self.realistic().then_some(REALISTIC_FLOOR_M),
        };
        cfg.tof.background_reflectance = crhf_hw_mocks::world::reflectance(cfg.render.background);
        if self.realistic() {
            (cfg.tof.strength_at_1m, cfg.tof.strength_exponent) = REALISTIC_TOF_STRENGTH;
        }
        let drift = flag_within(
            "--exposure-drift",
            self.or_bench(self.exposure_drift, REALISTIC_EXPOSURE_DRIFT),
            0.0..=0.5,
            "0 ≤ drift ≤ 0.5",
        )?;
        cfg.exposure = (drift > 0.0).then(|| crhf_hw_mocks::world::ExposureDrift {
            gain_amplitude: drift,
            offset_amplitude: 40.0 * drift,
            ..Default::default()
        });
        self.check_camera_stamps()?;
        cfg.tof.sigma_m = self.tof_sigma_mm / 1000.0;
        cfg.tof.quantum_m = self.tof_quantum_mm / 1000.0;
        cfg.tof.dropout_prob = self.tof_dropout;
        cfg.tof.outlier_prob = self.tof_outlier;
        cfg.render.blur_sigma_px = self.blur_px;
        cfg.render.noise_sigma = self.noise;
        cfg.render.gain = self.gain
            * if self.realistic() {
                REALISTIC_GAIN
            } else {
                1.0
            };
        cfg.render.threads = 1;
        let exposure_ms = flag_within(
            "--exposure-ms",
            self.or_bench(self.exposure_ms, REALISTIC_EXPOSURE_MS),
            0.0..=200.0,
            "0 ≤ exposure ≤ 200 ms",
        )?;
        cfg.render.exposure_s = exposure_ms / 1000.0;
        if self.gray {
            cfg.render.format = OutputFormat::Gray;
        }
        if let Some((w, h)) = self.size {
            cfg.camera = camera_for_size(w, h);
        }
        if let Some(k) = &self.intrinsics {
            if k.len() != 4 || k.iter().any(|v| !v.is_finite()) || k[0] <= 0.0 || k[1] <= 0.0 {
                return Err(flag_error(
                    "--intrinsics",
                    format!(
                        "--intrinsics needs 4 finite values fx,fy,cx,cy (fx, fy > 0), got {k:?}"
                    ),
                ));
            }
            (cfg.camera.fx, cfg.camera.fy, cfg.camera.cx, cfg.camera.cy) = (k[0], k[1], k[2], k[3]);
        }
        if let Some(d) = &self.distortion {
            if d.len() != 5 {
                return Err(flag_error(
                    "--distortion",
                    format!(
                        "--distortion needs 5 values k1,k2,p1,p2,k3, got {}",
                        d.len()
                    ),
                ));
            }
            for (i, v) in d.iter().enumerate() {
                cfg.camera.dist[i] = *v;
            }
        }
        if self.realistic() {
            let dist = match &self.distortion {
                Some(_) => cfg.camera.dist,
                None => REALISTIC_DISTORTION,
            };
            cfg.camera = realistic_camera(&cfg.camera, dist);
        }
        Ok(cfg)
    }
}

impl SceneArgs {
    /// The flight tag (the default tag, with `--extra-tag`'s pad tags) on the deck `--deck`
    /// names; the board grows to carry every pad tag with a margin.
    pub fn tag_config(&self) -> TagConfig {
        let mut t = TagConfig {
            deck: (self.deck == "cluttered").then(crhf_hw_mocks::clutter::DeckClutter::default),
            ..TagConfig::default()
        };
        // tag36h11's image with its quiet zone is 10/8 of the border: 0.625 of the edge each
        // side of the centre, and a margin of a tenth of the edge.
        for e in &self.extra_tag {
            let reach = e.x_m.abs().max(e.y_m.abs()) + 0.725 * e.size_m;
            t.board_size_m = t.board_size_m.max(2.0 * reach);
        }
        t.spec.extra = self.extra_tag.clone();
        t
    }
}

/// How the ToF readings are stamped: at byte arrival, `latency_ms` (± `jitter_ms`, uniform)
/// after they were measured. Known only to the simulator: run.toml does not say so.
#[derive(clap::Args, Debug, Clone, Copy, Default, PartialEq)]
pub struct TofTimingArgs {
    /// ToF latency (ms): each reading is stamped this long after it was measured.
    #[arg(long, default_value_t = 0.0)]
    pub tof_latency_ms: f64,
    /// ToF latency jitter (ms): the latency varies uniformly by ± this much (a sensor's
    /// readings still arrive in order).
    #[arg(long, default_value_t = 0.0)]
    pub tof_jitter_ms: f64,
}

impl TofTimingArgs {
    /// 0 ≤ jitter ≤ latency, both finite (a reading is never stamped before it was measured).
    pub fn check(&self) -> anyhow::Result<()> {
        let (l, j) = (self.tof_latency_ms, self.tof_jitter_ms);
        if !(l.is_finite() && l >= 0.0 && j.is_finite() && j >= 0.0 && j <= l) {
            return Err(flag_error(
                "--tof-jitter-ms",
                format!(
                    "--tof-latency-ms {l} / --tof-jitter-ms {j}: need 0 ≤ jitter ≤ latency (finite)"
                ),
            ));
        }
        Ok(())
    }

    /// Arrival stamps for `samples` (measurement times), reproducible from `seed`.
    fn stamp(
        &self,
        samples: &mut [crhf_hw_mocks::world::TofSample],
        seed: u64,
    ) -> anyhow::Result<()> {
        use rand::{Rng, SeedableRng};
        self.check()?;
        let (l, j) = (self.tof_latency_ms, self.tof_jitter_ms);
        if l == 0.0 {
            return Ok(());
        }
        let mut rng = rand::rngs::StdRng::seed_from_u64(seed ^ 0x1A7E_4C70_0000_0017);
        let mut last: std::collections::HashMap<u8, f64> = Default::default();
        for s in samples.iter_mut() {
            let jit = if j > 0.0 { rng.gen_range(-j..=j) } else { 0.0 };
            let arrival = s.t_s + (l + jit) / 1000.0;
            let prev = last.get(&s.sensor).copied().unwrap_or(f64::NEG_INFINITY);
            s.t_s = arrival.max(prev);
            last.insert(s.sensor, s.t_s);
        }
        samples.sort_by(|a, b| a.t_s.total_cmp(&b.t_s).then(a.sensor.cmp(&b.sensor)));
        Ok(())
    }
}

/// Arguments of `crhf synth`.
#[derive(clap::Args, Debug)]
pub struct SynthArgs {
    /// Which run to make.
    #[command(subcommand)]
    pub kind: SynthKind,
    /// Empty the output run directory first if it holds an old run (else a non-empty one is refused).
    #[arg(long, global = true)]
    pub force: bool,
}

/// The kinds of synthetic run.
#[derive(clap::Subcommand, Debug)]
pub enum SynthKind {
    /// Chessboard views (10 × 7 inner corners, 7 cm squares) for `crhf calibrate camera`.
    CameraCalibration {
        /// Output run directory.
        out: PathBuf,
        /// Seed.
        #[arg(long, default_value_t = 1)]
        seed: u64,
        /// Good views (every corner visible).
        #[arg(long, default_value_t = 20)]
        views: usize,
        /// Image noise σ, grey levels.
        #[arg(long, default_value_t = 1.5)]
        noise: f64,
        /// Optical blur σ, px.
        #[arg(long, default_value_t = 0.6)]
        blur: f64,
        /// Leave out the view without a board and the partial view.
        #[arg(long)]
        no_bad_views: bool,
    },
    /// Four colour pads under the beams, the camera rising, for `crhf calibrate tof`.
    TofCalibration {
        /// Output run directory.
        out: PathBuf,
        /// Scene options.
        #[command(flatten)]
        scene: SceneArgs,
        /// Height at the start (m).
        #[arg(long, default_value_t = 0.3)]
        start_m: f64,
        /// Height at the end (m).
        #[arg(long, default_value_t = 2.0)]
        end_m: f64,
        /// Duration of the rise (s).
        #[arg(long, default_value_t = 3.75)]
        duration: f64,
        /// Rise in this many moves, each from rest to rest and then held (0: constant speed).
        /// A speed that changes lets `crhf calibrate tof` estimate the ToF latency.
        #[arg(long, default_value_t = 0)]
        steps: u32,
        /// ToF stamping.
        #[command(flatten)]
        timing: TofTimingArgs,
    },
    /// A tag on a moving deck: the built-in dynamic deck, or a static deck with --static-height.
    Flight {
        /// Output run directory.
        out: PathBuf,
        /// Scene options.
        #[command(flatten)]
        scene: SceneArgs,
        /// Duration (s); the built-in dynamic deck is documented for 120 s.
        #[arg(long, default_value_t = 120.0)]
        duration: f64,
        /// Static level deck at this height (m) instead of the dynamic deck.
        #[arg(long)]
        static_height: Option<f64>,
        /// Nominal height of the dynamic deck (m).
        #[arg(long, default_value_t = 1.2)]
        height: f64,
        /// Scale of the dynamic deck's motion amplitudes (1 = as documented).
        #[arg(long, default_value_t = 1.0)]
        motion_scale: f64,
        /// The dynamic deck's centre off the optical axis, X,Y in the camera frame (m).
        #[arg(long, value_delimiter = ',', allow_hyphen_values = true)]
        deck_offset_m: Option<Vec<f64>>,
        /// ToF stamping.
        #[command(flatten)]
        timing: TofTimingArgs,
    },
}

/// The run.toml `[rig]` of `drawn` (the rig as drawn, not as the simulator bent it).
pub fn rig_section(
    drawn: &[crhf_hw_mocks::range_model::SensorMount],
    colours: &[&str],
) -> RigSection {
    RigSection {
        sensors: drawn
            .iter()
            .enumerate()
            .map(|(i, m)| {
                let dir = m.dir;
                let default_dir = dir[0] == 0.0 && dir[1] == 0.0 && dir[2] > 0.0;
                SensorSpec {
                    x: m.pos[0],
                    y: m.pos[1],
                    z: (m.pos[2] != 0.0).then_some(m.pos[2]),
                    dir: (!default_dir).then_some(crate::rundir::DirSpec::Array(dir)),
                    color: colours.get(i).map(|c| c.to_string()),
                }
            })
            .collect(),
    }
}

/// Write every frame, range and truth of `world` over `duration_s` into a run directory.
pub fn write_world_run(
    out: &Path,
    world: &World,
    meta: &RunToml,
    rate_hz: f64,
    tof_rate_hz: f64,
    duration_s: f64,
) -> anyhow::Result<usize> {
    write_world_run_timed(
        out,
        world,
        meta,
        rate_hz,
        tof_rate_hz,
        duration_s,
        &TofTimingArgs::default(),
    )
}

/// [`write_world_run`] with the ToF readings stamped as `timing` says (readings arriving after
/// the run's end are not written).
pub fn write_world_run_timed(
    out: &Path,
    world: &World,
    meta: &RunToml,
    rate_hz: f64,
    tof_rate_hz: f64,
    duration_s: f64,
    timing: &TofTimingArgs,
) -> anyhow::Result<usize> {
    write_world_run_stamped(
        out,
        world,
        meta,
        (rate_hz, tof_rate_hz, duration_s),
        timing,
        0.0,
    )
}

/// [`write_world_run_timed`] with every frame stamped `camera_stamp_error_s` after its true
/// capture time (mid-exposure) in frames.csv — a driver's stamp the software did not correct
/// ([`SceneArgs::camera_stamp_error_s`]); truth.csv keeps the true times.
pub fn write_world_run_stamped(
    out: &Path,
    world: &World,
    meta: &RunToml,
    (rate_hz, tof_rate_hz, duration_s): (f64, f64, f64),
    timing: &TofTimingArgs,
    camera_stamp_error_s: f64,
) -> anyhow::Result<usize> {
    let n = (duration_s * rate_hz).round() as u64;
    if n == 0 {
        anyhow::bail!("duration {duration_s} s at {rate_hz} Hz gives no frames");
    }
    let mut w = RunDirWriter::create(out, meta, true, true)?;
    let schedule = TofSchedule {
        rate_hz: tof_rate_hz,
        ..TofSchedule::default()
    };
    let mut samples = world.tof_stream(&schedule, duration_s)?;
    timing.stamp(&mut samples, world.seed())?;
    for s in samples.into_iter().filter(|s| s.t_s < duration_s) {
        w.range(&RangeRow {
            t_s: s.t_s,
            sensor: s.sensor,
            d_m: s.d_m,
            strength: Some(s.strength as f64),
        })?;
    }
    // Render and encode on every core; rows are written in frame order after.
    let threads = crate::replay::default_threads().clamp(1, 8) as u64;
    let pb = crate::progress::bar(n, "rendering");
    let results: Vec<anyhow::Result<()>> = std::thread::scope(|scope| {
        let handles: Vec<_> = (0..threads)
            .map(|k| {
                let pb = pb.clone();
                scope.spawn(move || -> anyhow::Result<()> {
                    let mut i = k;
                    while i < n {
                        let t = i as f64 / rate_hz;
                        let img = world.render_at(i, t);
                        let p = out.join(format!("frames/{i:06}.png"));
                        crate::rundir::save_png(&p, &img)?;
                        pb.inc(1);
                        i += threads;
                    }
                    Ok(())
                })
            })
            .collect();
        handles
            .into_iter()
            .map(|h| {
                h.join()
                    .unwrap_or_else(|_| Err(anyhow::anyhow!("render thread panicked")))
            })
            .collect()
    });
    pb.finish_and_clear();
    for r in results {
        r?;
    }
    for i in 0..n {
        let t = i as f64 / rate_hz;
        w.frame_row(i, t + camera_stamp_error_s)?;
        w.truth(t, &world.truth(t))?;
    }
    w.flush()?;
    Ok(n as usize)
}

/// The run.toml of a synthetic run.
fn meta_for(
    nominal: &crhf_estimator::CameraModel,
    drawn: &[crhf_hw_mocks::range_model::SensorMount],
    kind: RunKind,
    tag: Option<&TagConfig>,
    colours: &[&str],
    description: String,
) -> RunToml {
    RunToml {
        camera: CameraSection::from_model(nominal),
        tag: tag.map(|t| t.spec.clone()),
        rig: Some(rig_section(drawn, colours)),
        run: RunSection {
            kind,
            chessboard: None,
            description: Some(description),
        },
        chessboard: None,
    }
}

/// Write a ToF-calibration run.
pub fn tof_calibration(out: &Path, scene: &SceneArgs, rise: RisingCamera) -> anyhow::Result<usize> {
    tof_calibration_timed(out, scene, &TofTimingArgs::default(), rise)
}

/// [`tof_calibration`] with the ToF readings stamped as `timing` says.
pub fn tof_calibration_timed(
    out: &Path,
    scene: &SceneArgs,
    timing: &TofTimingArgs,
    rise: RisingCamera,
) -> anyhow::Result<usize> {
    let timing = &scene.tof_timing(timing);
    let cfg = scene.world_config()?;
    let pads = PadConfig::default();
    let world =
        World::tof_calibration(&cfg, &pads, rise).context("building the ToF-calibration scene")?;
    let colours: Vec<&str> = pads.colours.iter().map(String::as_str).collect();
    let meta = meta_for(
        &scene.nominal_camera()?,
        &scene.drawn_rig(),
        RunKind::TofCalibration,
        Some(&TagConfig::default()),
        &colours,
        format!(
            "crhf synth tof-calibration: camera rising {:.2}→{:.2} m over {:.2} s{}, seed {}",
            rise.start_m,
            rise.end_m,
            rise.duration_s,
            match rise.steps {
                0 => String::new(),
                n => format!(" in {n} steps"),
            },
            scene.seed
        ),
    );
    write_world_run_stamped(
        out,
        &world,
        &meta,
        (scene.rate, scene.tof_rate, rise.duration_s),
        timing,
        scene.camera_stamp_error_s(),
    )
}

/// The built-in dynamic deck at a nominal height, amplitudes scaled.
pub fn dynamic_deck(height_m: f64, scale: f64) -> SineDeck {
    let mut d = SineDeck::builtin();
    d.nominal_m[2] = height_m;
    for axis in [
        &mut d.x,
        &mut d.y,
        &mut d.heave,
        &mut d.roll,
        &mut d.pitch,
        &mut d.yaw,
    ] {
        for s in axis.iter_mut() {
            s.amplitude *= scale;
        }
    }
    d
}

/// Write a flight run over `motion`.
pub fn flight(
    out: &Path,
    scene: &SceneArgs,
    motion: Box<dyn DeckMotion>,
    duration_s: f64,
    description: String,
) -> anyhow::Result<usize> {
    flight_timed(
        out,
        scene,
        &TofTimingArgs::default(),
        motion,
        duration_s,
        description,
    )
}

/// [`flight`] with the ToF readings stamped as `timing` says.
pub fn flight_timed(
    out: &Path,
    scene: &SceneArgs,
    timing: &TofTimingArgs,
    motion: Box<dyn DeckMotion>,
    duration_s: f64,
    description: String,
) -> anyhow::Result<usize> {
    let timing = &scene.tof_timing(timing);
    let cfg = scene.world_config()?;
    let tag = scene.tag_config();
    crate::rundir::validate_tag(Path::new("--extra-tag"), "tag", &tag.spec)
        .map_err(|e| flag_error("--extra-tag", e.to_string()))?;
    let world = World::flight(&cfg, &tag, motion).context("building the flight scene")?;
    let colours: Vec<&str> = crhf_hw_mocks::range_model::PAPER_RIG_COLOURS.to_vec();
    let meta = meta_for(
        &scene.nominal_camera()?,
        &scene.drawn_rig(),
        RunKind::Flight,
        Some(&tag),
        &colours,
        description,
    );
    write_world_run_stamped(
        out,
        &world,
        &meta,
        (scene.rate, scene.tof_rate, duration_s),
        timing,
        scene.camera_stamp_error_s(),
    )
}

/// Run `crhf synth`.
pub fn run(args: SynthArgs) -> anyhow::Result<()> {
    let target = match &args.kind {
        SynthKind::CameraCalibration { out, .. }
        | SynthKind::TofCalibration { out, .. }
        | SynthKind::Flight { out, .. } => out.clone(),
    };
    crate::rundir::prepare_run_dir(&target, args.force)?;
    let (out, n) = match args.kind {
        SynthKind::CameraCalibration {
            out,
            seed,
            views,
            noise,
            blur,
            no_bad_views,
        } => {
            let opts = crate::synth_camera::CameraSynthOptions {
                views,
                noise_sigma: noise,
                blur_sigma_px: blur,
                bad_views: !no_bad_views,
                ..Default::default()
            };
            crate::synth_camera::write_camera_calibration_run(&out, seed, &opts)?;
            let n = views + if no_bad_views { 0 } else { 2 };
            (out, n)
        }
        SynthKind::TofCalibration {
            out,
            scene,
            start_m,
            end_m,
            duration,
            steps,
            timing,
        } => {
            let rise = RisingCamera {
                start_m,
                end_m,
                duration_s: duration,
                steps,
            };
            let n = tof_calibration_timed(&out, &scene, &timing, rise)?;
            (out, n)
        }
        SynthKind::Flight {
            out,
            scene,
            duration,
            static_height,
            height,
            motion_scale,
            deck_offset_m,
            timing,
        } => {
            let (motion, desc): (Box<dyn DeckMotion>, String) = match static_height {
                Some(h) => (
                    Box::new(StaticDeck::level(h)),
                    format!("static level deck at {h} m"),
                ),
                None => {
                    let mut d = dynamic_deck(height, motion_scale);
                    let (ox, oy) = match deck_offset_m.as_deref() {
                        Some([x, y]) if x.is_finite() && y.is_finite() => (*x, *y),
                        Some(v) => {
                            return Err(flag_error(
                                "--deck-offset-m",
                                format!("--deck-offset-m needs X,Y in metres, got {v:?}"),
                            ))
                        }
                        None => (0.0, 0.0),
                    };
                    d.nominal_m[0] += ox;
                    d.nominal_m[1] += oy;
                    (
                        Box::new(d),
                        format!("built-in dynamic deck (SineDeck::builtin) at {height} m, scale {motion_scale}, centre ({ox}, {oy}) m"),
                    )
                }
            };
            let n = flight_timed(
                &out,
                &scene,
                &timing,
                motion,
                duration,
                format!("crhf synth flight: {desc}, seed {}", scene.seed),
            )?;
            (out, n)
        }
    };
    println!("wrote {} frames to {}", n, out.display());
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    fn tiny(extra: impl FnOnce(&mut SceneArgs)) -> SceneArgs {
        let mut s = SceneArgs {
            size: Some((64, 64)),
            bench: Some("realistic".into()),
            ..SceneArgs::default()
        };
        extra(&mut s);
        s
    }

    /// frames.csv and truth.csv times of a 0.3 s realistic static flight.
    fn stamps(scene: &SceneArgs) -> (Vec<f64>, Vec<f64>) {
        let dir = tempfile::tempdir().unwrap();
        let out = dir.path().join("run");
        flight(
            &out,
            scene,
            Box::new(StaticDeck::level(1.2)),
            0.3,
            "stamps".into(),
        )
        .unwrap();
        let run = crate::rundir::RunDir::open(&out).unwrap();
        let frames = run.frames.iter().map(|f| f.t_s).collect();
        let truth = run.truth.unwrap().iter().map(|t| t.t_s).collect();
        (frames, truth)
    }

    #[test]
    fn frame_stamps_carry_the_drivers_lag_less_what_the_user_told() {
        // Told (the default): stamps at the true mid-exposure times, as truth.csv.
        let (f, t) = stamps(&tiny(|_| {}));
        assert_eq!(f.len(), 6);
        for (k, (a, b)) in f.iter().zip(&t).enumerate() {
            assert!(
                (b - k as f64 / 20.0).abs() < 1e-9 && (a - b).abs() < 1e-6,
                "{a} {b}"
            );
        }
        // Not told: every frame stamp 8 ms late; truth keeps the true times.
        let (f, t) = stamps(&tiny(|s| s.camera_timestamp_offset_ms = Some(0.0)));
        for (a, b) in f.iter().zip(&t) {
            assert!((a - b - 0.008).abs() < 1e-6, "{a} {b}");
        }
        // Told a wrong 5 ms: 3 ms late; the ideal bench has no lag at all.
        let s = tiny(|s| s.camera_timestamp_offset_ms = Some(5.0));
        assert!((s.camera_stamp_error_s() - 0.003).abs() < 1e-12);
        assert_eq!(SceneArgs::default().camera_stamp_error_s(), 0.0);
        let bad = tiny(|s| s.camera_stamp_lag_ms = Some(f64::NAN));
        let e = bad.world_config().unwrap_err();
        let r = e.downcast_ref::<crate::rundir::RunDirError>().unwrap();
        assert_eq!(r.kind, crhf_platform::ErrorKind::BadInput);
        assert!(
            e.to_string().contains("field `--camera-stamp-lag-ms`"),
            "{e}"
        );
    }

    #[test]
    fn the_realistic_bench_s_tof_strength_falls_with_distance_the_ideal_one_s_does_not() {
        use crhf_hw_mocks::world::{StaticDeck, TagConfig, World};
        let strength = |scene: &SceneArgs, h: f64| {
            let w = World::flight(
                &scene.world_config().unwrap(),
                &TagConfig::default(),
                Box::new(StaticDeck::level(h)),
            )
            .unwrap();
            (1..=4u8)
                .map(|k| w.noiseless_return(k, 0.0).unwrap().1 as f64)
                .collect::<Vec<_>>()
        };
        let (near, far) = (strength(&tiny(|_| {}), 1.2), strength(&tiny(|_| {}), 3.0));
        // 1/d² for the brightest returns: (3 / 1.2)² = 6.25, give or take the cells under each
        // footprint; one beam on dark cells at 1.2 m reads a third of the others.
        let max = |v: &[f64]| v.iter().copied().fold(0.0, f64::max);
        assert!(
            (4.0..9.0).contains(&(max(&near) / max(&far))),
            "{near:?} {far:?}"
        );
        assert!(near.iter().any(|n| *n < 0.5 * max(&near)), "{near:?}");
        assert!(max(&near) < REALISTIC_TOF_STRENGTH.0 / 1.44, "{near:?}");
        assert!(far.iter().all(|f| *f > 100.0), "{far:?}");
        let ideal = SceneArgs::default();
        assert_eq!(strength(&ideal, 1.2), strength(&ideal, 3.0));
    }

    #[test]
    fn the_realistic_bench_turns_the_three_on_and_the_flags_off() {
        let cfg = tiny(|_| {}).world_config().unwrap();
        assert_eq!(cfg.tof.footprint_deg, REALISTIC_FOOTPRINT_DEG);
        assert_eq!(cfg.tof.background_m, Some(REALISTIC_FLOOR_M));
        assert_eq!(
            cfg.exposure.unwrap().gain_amplitude,
            REALISTIC_EXPOSURE_DRIFT
        );
        assert_eq!(cfg.render.gain, REALISTIC_GAIN);
        let off = tiny(|s| {
            s.footprint_deg = Some(0.0);
            s.exposure_drift = Some(0.0);
        })
        .world_config()
        .unwrap();
        assert_eq!((off.tof.footprint_deg, off.exposure), (0.0, None));
        let ideal = SceneArgs::default().world_config().unwrap();
        assert_eq!(
            (
                ideal.tof.footprint_deg,
                ideal.tof.background_m,
                ideal.exposure
            ),
            (0.0, None, None)
        );
        assert!(tiny(|s| s.footprint_deg = Some(45.0))
            .world_config()
            .is_err());
    }
}
