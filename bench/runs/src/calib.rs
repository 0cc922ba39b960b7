//! calib.toml (docs/run-directory.md): intrinsics, distortion, rig, per-sensor distance → pixel tables, the
//! hyperbola fits and their residuals, and provenance. Read back into the estimator's `Calibration`.

use crate::rundir::{
    read_toml, validate_tag, CameraSection, RigSection, RunDirError, RunToml, SensorSpec,
    TagSection,
};
use crhf_estimator::crhf::{RigSensor, TofIntrinsics};
use crhf_estimator::frame::{Calibration, TagSpec};
use crhf_estimator::tof::{HyperbolaFit, TofTable};
use crhf_estimator::CameraModel;
use serde::{Deserialize, Serialize};
use std::path::Path;

pub use crhf_estimator::tof::MAX_TABLE_REVERSAL_PX;

/// One sensor's table as stored.
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct TofTableEntry {
    /// Sensor number (1-based).
    pub sensor: u8,
    /// Pad colour.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub color: Option<String>,
    /// Distances, m (strictly increasing).
    pub d_m: Vec<f64>,
    /// Pad centroid u at each distance, raw image px.
    pub u_px: Vec<f64>,
    /// Pad centroid v at each distance, raw image px.
    pub v_px: Vec<f64>,
    /// Robust fit u(d) = a/d + c.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub fit_u: Option<HyperbolaFit>,
    /// Robust fit v(d) = a/d + c.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub fit_v: Option<HyperbolaFit>,
    /// Frames where the pad was found / considered.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub frames_used: Option<usize>,
}

/// Where a calibration came from.
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq, Default)]
pub struct Provenance {
    /// The run directory calibrated.
    #[serde(default)]
    pub run: String,
    /// Where the intrinsics came from (`camera.toml` path or `nominal`).
    #[serde(default)]
    pub intrinsics_from: String,
    /// Tool and version.
    #[serde(default)]
    pub tool: String,
    /// Seconds since the Unix epoch when written.
    #[serde(default)]
    pub written_unix_s: u64,
    /// Frames in the run.
    #[serde(default)]
    pub frames: usize,
    /// How the run was taken (`guided live` for `crhf calibrate tof --live`; empty = offline).
    #[serde(default, skip_serializing_if = "String::is_empty")]
    pub mode: String,
    /// The devices a live calibration read (camera, ToF sensors, platform), by address.
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub devices: Vec<String>,
    /// Samples captured (frames with all pads found and still) by a live calibration.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub samples: Option<usize>,
    /// Seconds the live session took until coverage was complete.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub session_s: Option<f64>,
}

/// The whole calib.toml.
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
pub struct CalibFile {
    /// Intrinsics and distortion.
    pub camera: CameraSection,
    /// The tag (copied from the run when known).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub tag: Option<TagSection>,
    /// ToF rig geometry.
    pub rig: RigSection,
    /// Tables, one per sensor that was calibrated.
    #[serde(default)]
    pub tof: Vec<TofTableEntry>,
    /// Intrinsics estimated from the tables over the whole calibration run (eq. 40–45).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub tof_intrinsics: Option<TofIntrinsics>,
    /// The ToF–camera lag the calibration run told (docs/calibration.md, "ToF latency").
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub tof_latency: Option<TofLatencySection>,
    /// Provenance.
    #[serde(default)]
    pub provenance: Provenance,
}

/// `[tof_latency]` of calib.toml: how late the calibration run's ToF readings were stamped
/// against its frames (`crhf_estimator::calib_lag`), and what was taken off them.
#[derive(Debug, Clone, Copy, Serialize, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct TofLatencySection {
    /// The search's best lag (ms): a reading stamped this long after a frame was measured at it;
    /// absent when the run has no best lag.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub estimated_ms: Option<f64>,
    /// Its standard error (ms).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub std_error_ms: Option<f64>,
    /// RMS residual of the pads' curves at the estimate (px).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub rms_px: Option<f64>,
    /// How much the run's speed changed (std / RMS of the ranges' rate): under
    /// `crhf_estimator::calib_lag::MIN_SPEED_VARIATION` a lag is not told from a range offset.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub speed_variation: Option<f64>,
    /// Taken off every ToF stamp before the tables were fitted (ms); 0 when the run's motion
    /// did not pin the lag (standard error over 3 ms, speed too even) or it is not told from zero.
    pub applied_ms: f64,
    /// `applied_ms` was given (`crhf calibrate tof --tof-latency-ms`), not estimated.
    #[serde(default, skip_serializing_if = "std::ops::Not::not")]
    pub given: bool,
}

impl TofLatencySection {
    /// The latency taken off (s) and, when estimated rather than given, its standard error (s):
    /// what a flight starts from and joins its own estimate with. `None` when nothing was taken
    /// off.
    pub fn prior_s(&self) -> Option<(f64, Option<f64>)> {
        (self.applied_ms != 0.0).then(|| {
            let se = (!self.given).then_some(self.std_error_ms).flatten();
            (self.applied_ms / 1000.0, se.map(|s| s / 1000.0))
        })
    }
}

/// Rig sensors of a `[rig]` section.
pub fn rig_sensors(rig: &RigSection) -> Vec<RigSensor> {
    rig.sensors
        .iter()
        .map(|s: &SensorSpec| RigSensor {
            position: s.position(),
            direction: s.direction(),
        })
        .collect()
}

impl CalibFile {
    /// Read and validate every value ([`CalibFile::validate`]); errors name the file and field.
    pub fn load(path: &Path) -> Result<Self, RunDirError> {
        let c: CalibFile = read_toml(path)?;
        c.validate(path)?;
        Ok(c)
    }

    /// Check every value a pose depends on, naming `path` and the field at fault: the camera
    /// (complete, and [`CameraModel::validate`]), the tag, the rig, and each table: a sensor of
    /// the rig, once; distances finite, positive and strictly increasing; pixels finite and each
    /// of u, v monotone in distance within [`MAX_TABLE_REVERSAL_PX`] (a fixed beam's touch
    /// point moves one way as the floor recedes); touch-point intrinsics finite.
    pub fn validate(&self, path: &Path) -> Result<(), RunDirError> {
        let err = |field: String, msg: String| RunDirError {
            kind: crhf_platform::ErrorKind::BadInput,
            file: path.to_path_buf(),
            line: None,
            field: Some(field),
            msg,
        };
        if self.camera.nominal().is_none() {
            return Err(err("camera".into(), "needs fx, fy, cx, cy".into()));
        }
        self.camera.validate(path, "camera")?;
        if let Some(t) = &self.tag {
            validate_tag(path, "tag", t)?;
        }
        self.rig.validate(path, "rig")?;
        let mut seen = Vec::new();
        for (i, t) in self.tof.iter().enumerate() {
            let field = format!("tof[{i}]");
            if t.sensor == 0 || t.sensor as usize > self.rig.sensors.len() {
                return Err(err(
                    format!("{field}.sensor"),
                    format!(
                        "sensor {} not in [rig] ({} sensors)",
                        t.sensor,
                        self.rig.sensors.len()
                    ),
                ));
            }
            if seen.contains(&t.sensor) {
                return Err(err(
                    format!("{field}.sensor"),
                    format!("sensor {} has a second table", t.sensor),
                ));
            }
            seen.push(t.sensor);
            for (k, col) in [("d_m", &t.d_m), ("u_px", &t.u_px), ("v_px", &t.v_px)] {
                if let Some(j) = col.iter().position(|v| !v.is_finite()) {
                    return Err(err(
                        format!("{field}.{k}[{j}]"),
                        format!("{} is not finite", col[j]),
                    ));
                }
            }
            if let Some(j) = t.d_m.iter().position(|&d| d <= 0.0) {
                return Err(err(
                    format!("{field}.d_m[{j}]"),
                    format!("{} m: distances must be positive", t.d_m[j]),
                ));
            }
            if let Some(j) = t.d_m.windows(2).position(|w| w[1] <= w[0]) {
                return Err(err(
                    format!("{field}.d_m[{}]", j + 1),
                    format!(
                        "{} after {}: distances must be strictly increasing",
                        t.d_m[j + 1],
                        t.d_m[j]
                    ),
                ));
            }
            let tab =
                TofTable::from_columns(t.sensor, t.d_m.clone(), t.u_px.clone(), t.v_px.clone())
                    .map_err(|e| err(field.clone(), e.to_string()))?;
            let rev = tab.reversal_px();
            if rev > MAX_TABLE_REVERSAL_PX {
                return Err(err(
                    field,
                    format!(
                        "u or v turns back by {rev:.2} px as the distance grows (more than \
                         {MAX_TABLE_REVERSAL_PX} px): a fixed beam's pixel is monotone in distance \
                         (a pad mistaken, or the sensor moved)"
                    ),
                ));
            }
        }
        if let Some(k) = &self.tof_intrinsics {
            for (f, v) in [("fx", k.fx), ("fy", k.fy), ("cx", k.cx), ("cy", k.cy)] {
                if !v.is_finite() {
                    return Err(err(
                        format!("tof_intrinsics.{f}"),
                        format!("{v} is not finite"),
                    ));
                }
            }
        }
        if let Some(l) = &self.tof_latency {
            for (f, v, signed) in [
                ("estimated_ms", l.estimated_ms, true),
                ("std_error_ms", l.std_error_ms, false),
                ("applied_ms", Some(l.applied_ms), true),
                ("rms_px", l.rms_px, false),
                ("speed_variation", l.speed_variation, false),
            ] {
                if let Some(v) = v {
                    if !v.is_finite() || (v < 0.0 && !signed) {
                        return Err(err(
                            format!("tof_latency.{f}"),
                            format!("{v}: needs a finite number (not negative for an error)"),
                        ));
                    }
                }
            }
        }
        Ok(())
    }

    /// Write as TOML.
    pub fn save(&self, path: &Path) -> Result<(), RunDirError> {
        let text =
            toml::to_string_pretty(self).map_err(|e| RunDirError::file(path, e.to_string()))?;
        std::fs::write(path, text)
            .map_err(|e| RunDirError::file(path, format!("cannot write: {e}")))
    }

    /// The camera model.
    pub fn camera_model(&self) -> CameraModel {
        // Validated in `load`; a hand-built file without intrinsics falls back to the paper's.
        self.camera
            .nominal()
            .unwrap_or_else(CameraModel::paper_default)
    }

    /// The estimator's calibration: each sensor's beam as its table found it where the table
    /// tells it (estimator::beam), else as `[rig]` draws it.
    pub fn calibration(&self) -> Calibration {
        self.with_beam_fits().0
    }

    /// The latency this calibration took off its ToF stamps and its standard error (s), as a
    /// flight starts from it ([`TofLatencySection::prior_s`]); `None` when it took none.
    pub fn tof_latency_prior(&self) -> Option<(f64, Option<f64>)> {
        self.tof_latency.and_then(|l| l.prior_s())
    }

    /// Each sensor's beam fitted to its table (`None` without a table or a line to fit).
    pub fn beam_fits(&self) -> Vec<Option<crhf_estimator::beam::BeamFit>> {
        self.with_beam_fits().1
    }

    /// The calibration and the beam fits its rig was made from.
    fn with_beam_fits(&self) -> (Calibration, Vec<Option<crhf_estimator::beam::BeamFit>>) {
        let drawn = rig_sensors(&self.rig);
        let mut tables: Vec<Option<TofTable>> = vec![None; drawn.len()];
        for t in &self.tof {
            if let (Some(slot), Ok(tab)) = (
                tables.get_mut(t.sensor as usize - 1),
                TofTable::from_columns(t.sensor, t.d_m.clone(), t.u_px.clone(), t.v_px.clone()),
            ) {
                *slot = Some(tab);
            }
        }
        let camera = self.camera_model();
        let (rig, fits) = crhf_estimator::beam::calibrated_rig(&camera, &drawn, &tables);
        (
            Calibration {
                camera,
                rig,
                tables,
            },
            fits,
        )
    }
}

/// The tag of a run (run.toml `[tag]`), or of the calibration when the run has none.
pub fn tag_spec(
    run: &RunToml,
    calib: Option<&CalibFile>,
    run_toml: &Path,
) -> Result<TagSpec, RunDirError> {
    let t = run
        .tag
        .as_ref()
        .or_else(|| calib.and_then(|c| c.tag.as_ref()))
        .ok_or_else(|| RunDirError {
            kind: crhf_platform::ErrorKind::BadInput,
            file: run_toml.to_path_buf(),
            line: None,
            field: Some("tag".into()),
            msg: "missing [tag] (family, id, size_m)".into(),
        })?;
    Ok(t.clone())
}

/// Load a camera file: a `[camera]` table with width, height, fx, fy, cx, cy, distortion.
pub fn load_camera_toml(path: &Path) -> Result<CameraModel, RunDirError> {
    #[derive(Deserialize)]
    struct CameraOnly {
        camera: CameraSection,
    }
    let c: CameraOnly = read_toml(path)?;
    c.camera.validate(path, "camera")?;
    c.camera.nominal().ok_or_else(|| RunDirError {
        kind: crhf_platform::ErrorKind::BadInput,
        file: path.to_path_buf(),
        line: None,
        field: Some("camera".into()),
        msg: "needs fx, fy, cx, cy".into(),
    })
}

/// Print the paper's Table 4 layout: per sensor, the fit and its residuals.
pub fn print_summary(c: &CalibFile) {
    println!("ToF–camera calibration ({} sensors)", c.tof.len());
    println!(
        "{:>6} {:>7} {:>5} {:>13} {:>9} {:>9} {:>13} {:>9} {:>9}",
        "sensor", "colour", "n", "d range (m)", "a_u", "c_u", "RMSE u (px)", "a_v", "c_v"
    );
    for t in &c.tof {
        let (a_u, c_u, r_u) =
            t.fit_u
                .map(|f| (f.a, f.c, f.rmse_px))
                .unwrap_or((f64::NAN, f64::NAN, f64::NAN));
        let (a_v, c_v, r_v) =
            t.fit_v
                .map(|f| (f.a, f.c, f.rmse_px))
                .unwrap_or((f64::NAN, f64::NAN, f64::NAN));
        println!(
            "{:>6} {:>7} {:>5} {:>6.3}–{:<6.3} {:>9.3} {:>9.3} {:>13.4} {:>9.3} {:>9.3}   RMSE v {:.4} px",
            t.sensor,
            t.color.as_deref().unwrap_or("-"),
            t.d_m.len(),
            t.d_m.first().copied().unwrap_or(f64::NAN),
            t.d_m.last().copied().unwrap_or(f64::NAN),
            a_u,
            c_u,
            r_u,
            a_v,
            c_v,
            r_v
        );
    }
    let drawn = rig_sensors(&c.rig);
    for (i, f) in c.beam_fits().iter().enumerate() {
        let Some(f) = f else { continue };
        let p = f.sensor.position;
        let d = f.sensor.direction;
        let moved = (p - drawn[i].position).xy();
        println!(
            "beam {}: origin ({:+.4}, {:+.4}) m, {:.1} mm off the drawing ({:+.1}, {:+.1}); direction ({:+.4}, {:+.4}, {:.4}), {:.2}° off; ± {:.2} mm ± {:.3}°, residual {:.3} px — {}",
            i + 1,
            p.x,
            p.y,
            f.shift_m * 1000.0,
            moved.x * 1000.0,
            moved.y * 1000.0,
            d.x,
            d.y,
            d.z,
            f.tilt_rad.to_degrees(),
            f.std_m * 1000.0,
            f.std_rad.to_degrees(),
            f.rms_px,
            if f.usable() {
                "used for touch points"
            } else {
                "not told well enough: the drawing is used"
            }
        );
    }
    let cam = c.camera_model();
    println!(
        "intrinsics used: fx {:.3} fy {:.3} cx {:.3} cy {:.3} ({})",
        cam.fx, cam.fy, cam.cx, cam.cy, c.provenance.intrinsics_from
    );
    if let Some(line) = touch_point_intrinsics_line(c) {
        println!("{line}");
    }
    println!("{}", tof_latency_line(c.tof_latency.as_ref()));
}

/// What a calibration run told of its ToF latency (`[tof_latency]`), as one line (printed and
/// logged by `crhf calibrate tof`).
pub fn tof_latency_line(latency: Option<&TofLatencySection>) -> String {
    use crhf_estimator::calib_lag::MIN_SPEED_VARIATION;
    let none = "ToF latency: not estimated (no best lag within ± 100 ms: too few pad samples, or a rise at constant speed)";
    let Some(l) = latency else {
        return none.into();
    };
    let best = match (l.estimated_ms, l.std_error_ms) {
        (Some(e), Some(s)) => Some(format!("{e:.1} ms (± {s:.1} ms)")),
        _ => None,
    };
    if l.given {
        return format!(
            "ToF latency {:.1} ms as given, taken off the stamps before the tables were fitted (the run's own estimate: {})",
            l.applied_ms,
            best.unwrap_or_else(|| "none".into())
        );
    }
    let Some(best) = best else {
        return none.into();
    };
    let speed = l.speed_variation.unwrap_or(0.0);
    if l.applied_ms != 0.0 {
        format!("ToF latency estimated {best}, taken off the stamps before the tables were fitted")
    } else if speed < MIN_SPEED_VARIATION {
        format!(
            "ToF latency not told by this run (best {best}): its speed hardly changes (variation {speed:.2} < {MIN_SPEED_VARIATION}), and at constant speed a lag is a range offset; stamps used as recorded — rise in steps, or give --tof-latency-ms from a flight's `crhf replay`"
        )
    } else if l.std_error_ms.unwrap_or(f64::INFINITY) > 3.0 {
        format!("ToF latency not told by this run (best {best}, over the 3 ms bar); stamps used as recorded")
    } else {
        format!("ToF latency estimated {best}: not told from zero, stamps used as recorded")
    }
}

/// The touch-point intrinsics (eq. 40–45) of `c` beside the ones it uses, as one line (`None`
/// without touch-point intrinsics); printed by `crhf calibrate tof`, shown in its report.
pub fn touch_point_intrinsics_line(c: &CalibFile) -> Option<String> {
    let (k, cam) = (c.tof_intrinsics?, c.camera_model());
    Some(format!(
        "from the touch points (eq. 40–45): fx {:.3} fy {:.3} cx {:.3} cy {:.3} (Δ {:+.2} % {:+.2} % {:+.2} px {:+.2} px)",
        k.fx,
        k.fy,
        k.cx,
        k.cy,
        100.0 * (k.fx / cam.fx - 1.0),
        100.0 * (k.fy / cam.fy - 1.0),
        k.cx - cam.cx,
        k.cy - cam.cy
    ))
}
