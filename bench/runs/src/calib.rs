//! calib.toml (docs/run-directory.md): intrinsics, distortion, rig, per-sensor distance → pixel tables, the
//! hyperbola fits and their residuals, and provenance. Read back into the estimator's `Calibration`.

use crate::rundir::{
    read_toml, CameraSection, RigSection, RunDirError, RunToml, SensorSpec, TagSection,
};
use crhf_estimator::crhf::{RigSensor, TofIntrinsics};
use crhf_estimator::frame::{Calibration, TagSpec};
use crhf_estimator::tof::{HyperbolaFit, TofTable};
use crhf_estimator::CameraModel;
use serde::{Deserialize, Serialize};
use std::path::Path;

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
    /// Provenance.
    #[serde(default)]
    pub provenance: Provenance,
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
    /// Read and validate.
    pub fn load(path: &Path) -> Result<Self, RunDirError> {
        let c: CalibFile = read_toml(path)?;
        if c.camera.nominal().is_none() {
            return Err(RunDirError {
                kind: crhf_platform::ErrorKind::BadInput,
                file: path.to_path_buf(),
                line: None,
                field: Some("camera".into()),
                msg: "needs fx, fy, cx, cy".into(),
            });
        }
        for (i, t) in c.tof.iter().enumerate() {
            let field = format!("tof[{i}]");
            if t.sensor == 0 || t.sensor as usize > c.rig.sensors.len() {
                return Err(RunDirError {
                    kind: crhf_platform::ErrorKind::BadInput,
                    file: path.to_path_buf(),
                    line: None,
                    field: Some(format!("{field}.sensor")),
                    msg: format!(
                        "sensor {} not in [rig] ({} sensors)",
                        t.sensor,
                        c.rig.sensors.len()
                    ),
                });
            }
            TofTable::from_columns(t.sensor, t.d_m.clone(), t.u_px.clone(), t.v_px.clone())
                .map_err(|e| RunDirError {
                    kind: crhf_platform::ErrorKind::BadInput,
                    file: path.to_path_buf(),
                    line: None,
                    field: Some(field),
                    msg: e.to_string(),
                })?;
        }
        Ok(c)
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

    /// The estimator's calibration.
    pub fn calibration(&self) -> Calibration {
        let rig = rig_sensors(&self.rig);
        let mut tables: Vec<Option<TofTable>> = vec![None; rig.len()];
        for t in &self.tof {
            if let (Some(slot), Ok(tab)) = (
                tables.get_mut(t.sensor as usize - 1),
                TofTable::from_columns(t.sensor, t.d_m.clone(), t.u_px.clone(), t.v_px.clone()),
            ) {
                *slot = Some(tab);
            }
        }
        Calibration {
            camera: self.camera_model(),
            rig,
            tables,
        }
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
    let cam = c.camera_model();
    println!(
        "intrinsics used: fx {:.3} fy {:.3} cx {:.3} cy {:.3} ({})",
        cam.fx, cam.fy, cam.cx, cam.cy, c.provenance.intrinsics_from
    );
    if let Some(line) = touch_point_intrinsics_line(c) {
        println!("{line}");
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
