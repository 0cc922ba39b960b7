//! run.toml: the camera, tag, ToF rig and run kind of a run directory, and its validation.

use super::{read_toml, RunDirError};
use crhf_estimator::CameraModel;
use crhf_platform::ErrorKind;
use nalgebra::Vector3;
use serde::{Deserialize, Serialize};
use std::path::Path;

/// `[camera]` of run.toml: size, and nominal intrinsics where known.
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
pub struct CameraSection {
    /// Image width, px.
    pub width: u32,
    /// Image height, px.
    pub height: u32,
    /// Nominal fx, px.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub fx: Option<f64>,
    /// Nominal fy, px.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub fy: Option<f64>,
    /// Nominal cx, px.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub cx: Option<f64>,
    /// Nominal cy, px.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub cy: Option<f64>,
    /// Distortion [k1, k2, p1, p2, k3].
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub distortion: Option<Vec<f64>>,
}

impl CameraSection {
    /// The nominal camera model, when fx fy cx cy are all known.
    pub fn nominal(&self) -> Option<CameraModel> {
        let mut dist = [0.0; 5];
        if let Some(d) = &self.distortion {
            for (i, v) in d.iter().take(5).enumerate() {
                dist[i] = *v;
            }
        }
        Some(CameraModel {
            width: self.width,
            height: self.height,
            fx: self.fx?,
            fy: self.fy?,
            cx: self.cx?,
            cy: self.cy?,
            dist,
        })
    }

    /// The section describing a known camera.
    pub fn from_model(c: &CameraModel) -> Self {
        Self {
            width: c.width,
            height: c.height,
            fx: Some(c.fx),
            fy: Some(c.fy),
            cx: Some(c.cx),
            cy: Some(c.cy),
            distortion: Some(c.dist.to_vec()),
        }
    }
}

/// `[tag]` of run.toml (and of calib.toml and bench.toml): the estimator's tag model itself.
pub type TagSection = crhf_estimator::frame::TagSpec;

/// A beam direction, written `dir = [x, y, z]` or `dir = { x, y, z }`.
#[derive(Debug, Clone, Copy, Serialize, Deserialize, PartialEq)]
#[serde(untagged)]
pub enum DirSpec {
    /// `[x, y, z]`.
    Array([f64; 3]),
    /// `{ x, y, z }`.
    Table {
        /// x.
        x: f64,
        /// y.
        y: f64,
        /// z.
        z: f64,
    },
}

impl DirSpec {
    /// As a vector.
    pub fn vector(&self) -> Vector3<f64> {
        match *self {
            DirSpec::Array([x, y, z]) => Vector3::new(x, y, z),
            DirSpec::Table { x, y, z } => Vector3::new(x, y, z),
        }
    }
}

/// One ToF sensor of `[rig]`.
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
pub struct SensorSpec {
    /// x in the camera frame, m.
    pub x: f64,
    /// y in the camera frame, m.
    pub y: f64,
    /// z in the camera frame, m (default 0).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub z: Option<f64>,
    /// Beam direction (default +z).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub dir: Option<DirSpec>,
    /// Pad colour name (blue, green, yellow, red).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub color: Option<String>,
}

impl SensorSpec {
    /// Sensor origin in the camera frame.
    pub fn position(&self) -> Vector3<f64> {
        Vector3::new(self.x, self.y, self.z.unwrap_or(0.0))
    }
    /// Unit beam direction.
    pub fn direction(&self) -> Vector3<f64> {
        self.dir
            .map(|d| d.vector())
            .and_then(|v| v.try_normalize(1e-12))
            .unwrap_or_else(Vector3::z)
    }
}

/// `[rig]` of run.toml.
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
pub struct RigSection {
    /// Sensors 1..N in order.
    pub sensors: Vec<SensorSpec>,
}

/// Kind of run.
#[derive(Debug, Clone, Copy, Serialize, Deserialize, PartialEq, Eq)]
#[serde(rename_all = "snake_case")]
pub enum RunKind {
    /// Chessboard views.
    CameraCalibration,
    /// Colour pads under the beams, camera rising.
    TofCalibration,
    /// Tag on a (moving) platform.
    Flight,
}

/// Chessboard of a camera-calibration run.
#[derive(Debug, Clone, Copy, Serialize, Deserialize, PartialEq)]
pub struct ChessboardSection {
    /// Inner corners per row.
    pub cols: u32,
    /// Inner corners per column.
    pub rows: u32,
    /// Square edge, m.
    pub square_m: f64,
}

/// `[run]` of run.toml.
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
pub struct RunSection {
    /// What was run.
    pub kind: RunKind,
    /// Chessboard (camera calibration), when written inside `[run]`.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub chessboard: Option<ChessboardSection>,
    /// Free-form description.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub description: Option<String>,
}

/// The whole run.toml.
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
pub struct RunToml {
    /// Camera.
    pub camera: CameraSection,
    /// Tag (optional for calibration runs).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub tag: Option<TagSection>,
    /// ToF rig (optional for camera calibration).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub rig: Option<RigSection>,
    /// Run kind.
    pub run: RunSection,
    /// Chessboard, when written as a top-level table.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub chessboard: Option<ChessboardSection>,
}

impl RunToml {
    /// The chessboard wherever it was written.
    pub fn chessboard(&self) -> Option<ChessboardSection> {
        self.chessboard.or(self.run.chessboard)
    }
}

/// Read and validate run.toml.
pub fn read_run_toml(path: &Path) -> Result<RunToml, RunDirError> {
    let meta: RunToml = read_toml(path)?;
    let field_err = |field: &str, msg: String| RunDirError {
        kind: ErrorKind::BadInput,
        file: path.to_path_buf(),
        line: None,
        field: Some(field.to_string()),
        msg,
    };
    if meta.camera.width == 0 || meta.camera.height == 0 {
        return Err(field_err(
            "camera.width",
            "image size must be non-zero".into(),
        ));
    }
    if let Some(d) = &meta.camera.distortion {
        if d.len() != 5 && !d.is_empty() {
            return Err(field_err(
                "camera.distortion",
                format!("{} coefficients, expected 5 [k1, k2, p1, p2, k3]", d.len()),
            ));
        }
    }
    for (k, v) in [("camera.fx", meta.camera.fx), ("camera.fy", meta.camera.fy)] {
        if let Some(v) = v {
            if !(v > 0.0 && v.is_finite()) {
                return Err(field_err(k, format!("{v} must be positive")));
            }
        }
    }
    if let Some(t) = &meta.tag {
        if !(t.size_m > 0.0 && t.size_m.is_finite()) {
            return Err(field_err(
                "tag.size_m",
                format!("{} must be positive", t.size_m),
            ));
        }
    }
    if let Some(r) = &meta.rig {
        if r.sensors.is_empty() {
            return Err(field_err("rig.sensors", "no sensors".into()));
        }
        for (i, s) in r.sensors.iter().enumerate() {
            if !(s.x.is_finite() && s.y.is_finite()) {
                return Err(field_err(
                    &format!("rig.sensors[{i}]"),
                    "position not finite".into(),
                ));
            }
            if let Some(d) = s.dir {
                if d.vector().norm() < 1e-9 {
                    return Err(field_err(
                        &format!("rig.sensors[{i}].dir"),
                        "zero direction".into(),
                    ));
                }
            }
        }
    }
    if meta.run.kind == RunKind::CameraCalibration && meta.chessboard().is_none() {
        return Err(field_err(
            "chessboard",
            "camera_calibration run needs [chessboard] cols, rows, square_m".into(),
        ));
    }
    Ok(meta)
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::fs;

    fn tmp() -> tempfile::TempDir {
        tempfile::tempdir().unwrap()
    }

    #[test]
    fn run_toml_type_error_has_a_line() {
        let d = tmp();
        let p = d.path().join("run.toml");
        fs::write(
            &p,
            "[camera]\nwidth = 512\nheight = \"x\"\n[run]\nkind = \"flight\"\n",
        )
        .unwrap();
        let e = read_run_toml(&p).unwrap_err();
        assert_eq!(e.line, Some(3), "{e}");
    }
}
