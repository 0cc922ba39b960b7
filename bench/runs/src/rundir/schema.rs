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
        let dist = self.nominal_distortion();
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

    /// Check the section's numbers (`prefix` names the table in messages, e.g. `camera`): the
    /// distortion has 5 coefficients (or none), and with fx fy cx cy known the camera passes
    /// [`CameraModel::validate`]; any of them given alone is still finite and fx, fy > 0.
    pub fn validate(&self, file: &Path, prefix: &str) -> Result<(), RunDirError> {
        let err = |field: &str, msg: String| RunDirError {
            kind: ErrorKind::BadInput,
            file: file.to_path_buf(),
            line: None,
            field: Some(format!("{prefix}.{field}")),
            msg,
        };
        if let Some(d) = &self.distortion {
            if d.len() != 5 && !d.is_empty() {
                return Err(err(
                    "distortion",
                    format!("{} coefficients, expected 5 [k1, k2, p1, p2, k3]", d.len()),
                ));
            }
        }
        // Fill the unknown ones with harmless values so every given one is checked.
        let cam = CameraModel {
            width: self.width,
            height: self.height,
            fx: self.fx.unwrap_or(1.0),
            fy: self.fy.unwrap_or(1.0),
            cx: self.cx.unwrap_or(self.width as f64 / 2.0),
            cy: self.cy.unwrap_or(self.height as f64 / 2.0),
            dist: self.nominal_distortion(),
        };
        let partial = self.nominal().is_none();
        match cam.validate() {
            Ok(()) => Ok(()),
            // A fold of the distortion is only judged against real intrinsics.
            Err(e) if partial && e.field == "distortion" => Ok(()),
            Err(e) => Err(err(&e.field, e.msg)),
        }
    }

    fn nominal_distortion(&self) -> [f64; 5] {
        let mut dist = [0.0; 5];
        if let Some(d) = &self.distortion {
            for (i, v) in d.iter().take(5).enumerate() {
                dist[i] = *v;
            }
        }
        dist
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

/// Farthest a ToF sensor may sit from the camera centre (m): the rig is a hand's breadth, and
/// a sensor metres away is a unit slip (mm written as m).
pub const MAX_RIG_OFFSET_M: f64 = 2.0;

impl RigSection {
    /// Check the rig (`prefix` names it in messages, e.g. `rig`): one to four sensors, each
    /// position finite and within [`MAX_RIG_OFFSET_M`], each beam direction finite, non-zero
    /// and pointing down the camera's +z (at the floor the camera looks at).
    pub fn validate(&self, file: &Path, prefix: &str) -> Result<(), RunDirError> {
        let err = |field: String, msg: String| RunDirError {
            kind: ErrorKind::BadInput,
            file: file.to_path_buf(),
            line: None,
            field: Some(field),
            msg,
        };
        if self.sensors.is_empty() {
            return Err(err(format!("{prefix}.sensors"), "no sensors".into()));
        }
        if self.sensors.len() > 4 {
            return Err(err(
                format!("{prefix}.sensors"),
                format!("{} sensors, at most 4", self.sensors.len()),
            ));
        }
        for (i, s) in self.sensors.iter().enumerate() {
            let f = |k: &str| format!("{prefix}.sensors[{i}].{k}");
            for (k, v) in [("x", s.x), ("y", s.y), ("z", s.z.unwrap_or(0.0))] {
                if !v.is_finite() {
                    return Err(err(f(k), format!("{v} is not finite")));
                }
                if v.abs() > MAX_RIG_OFFSET_M {
                    return Err(err(
                        f(k),
                        format!(
                            "{v} m from the camera: beyond {MAX_RIG_OFFSET_M} m (mm written as m?)"
                        ),
                    ));
                }
            }
            if let Some(d) = s.dir {
                let v = d.vector();
                if v.iter().any(|c| !c.is_finite()) {
                    return Err(err(f("dir"), "not finite".into()));
                }
                if v.norm() < 1e-9 {
                    return Err(err(f("dir"), "zero direction".into()));
                }
                if v.z / v.norm() < 0.5 {
                    return Err(err(
                        f("dir"),
                        format!(
                            "[{}, {}, {}] is more than 60° off the camera's +z axis: a beam must look where the camera does",
                            v.x, v.y, v.z
                        ),
                    ));
                }
            }
        }
        Ok(())
    }
}

/// Check a `[tag]` table (`prefix` names it, e.g. `tag`): a family the AprilTag library has,
/// an id inside that family and a finite, positive size of at most 10 m; its `[[tag.extra]]`
/// pad tags (crhf_estimator::pad) with ids of the family, distinct, and not overlapping.
pub fn validate_tag(file: &Path, prefix: &str, t: &TagSection) -> Result<(), RunDirError> {
    use crhf_estimator::apriltag::TagFamily;
    let err = |field: &str, msg: String| RunDirError {
        kind: ErrorKind::BadInput,
        file: file.to_path_buf(),
        line: None,
        field: Some(format!("{prefix}.{field}")),
        msg,
    };
    let family = TagFamily::new(&t.family).map_err(|e| err("family", e.to_string()))?;
    if t.id >= family.ncodes() {
        return Err(err(
            "id",
            format!(
                "{} is outside {} (ids 0..={})",
                t.id,
                t.family,
                family.ncodes().saturating_sub(1)
            ),
        ));
    }
    if !(t.size_m > 0.0 && t.size_m.is_finite()) {
        return Err(err(
            "size_m",
            format!("{} must be a positive, finite edge length (m)", t.size_m),
        ));
    }
    if t.size_m > 10.0 {
        return Err(err(
            "size_m",
            format!("{} m is not a tag edge (mm written as m?)", t.size_m),
        ));
    }
    t.check_extra().map_err(|(k, m)| err(&k, m))?;
    for (k, e) in t.extra.iter().enumerate() {
        if e.id >= family.ncodes() {
            return Err(err(
                &format!("extra[{}].id", k + 1),
                format!("{} is outside {}", e.id, t.family),
            ));
        }
    }
    Ok(())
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
    meta.camera.validate(path, "camera")?;
    if let Some(t) = &meta.tag {
        validate_tag(path, "tag", t)?;
    }
    if let Some(r) = &meta.rig {
        r.validate(path, "rig")?;
    }
    if let Some(b) = meta.chessboard() {
        let key = if meta.chessboard.is_some() {
            "chessboard"
        } else {
            "run.chessboard"
        };
        if b.cols < 2 || b.rows < 2 {
            return Err(field_err(
                &format!("{key}.cols"),
                format!("{}x{} inner corners: at least 2x2", b.cols, b.rows),
            ));
        }
        if !(b.square_m > 0.0 && b.square_m.is_finite()) {
            return Err(field_err(
                &format!("{key}.square_m"),
                format!("{} must be positive", b.square_m),
            ));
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
