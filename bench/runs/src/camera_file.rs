//! camera.toml (read/write), OpenCV YAML export, and imports: OpenCV YAML, ROS camera_info, Kalibr.
//! Intrinsics and distortion of the paper's eq. 1–5 in OpenCV's order [k1, k2, p1, p2, k3].
//!
//! camera.toml's `[camera]` table is exactly `rundir::CameraSection` with every field present
//! (the ToF calibration reads it that way); `[calibration]` is optional metadata. All these
//! formats use OpenCV's pixel convention (centre of the top-left pixel at (0, 0)), which is ours
//! (docs/conventions.md), so nothing is shifted on import. YAML is read by a small reader of the
//! block and flow subset these files use (maps, sequences, scalars, `!!opencv-matrix` tags,
//! comments).
//!
//! One module per format: `camera_toml` (ours), `opencv` (OpenCV and ROS YAML, one importer),
//! `kalibr`, and [`yaml`], the reader they share; their public functions are re-exported here.

mod camera_toml;
mod kalibr;
mod opencv;
mod ros;
pub mod yaml;

pub use camera_toml::{read_camera_toml, write_camera_toml};
pub use opencv::write_opencv_yaml;
pub use ros::{camera_info_path, write_ros_camera_info};

use crate::rundir::RunDirError;
use crhf_estimator::CameraModel;
use crhf_platform::ErrorKind;
use serde::{Deserialize, Serialize};
use std::path::Path;

/// Errors here are [`RunDirError`]s naming the file and field at fault, of kind
/// [`ErrorKind::BadInput`]: a bad camera file exits 65 like other bad input (README's table).
const KIND: ErrorKind = ErrorKind::BadInput;

/// Metadata of a calibration, `[calibration]` of camera.toml (every field optional).
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct CalibrationMeta {
    /// RMS reprojection error, px (OpenCV's definition).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub rms_px: Option<f64>,
    /// Views used in the final fit.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub views_used: Option<usize>,
    /// Views without a usable board.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub views_rejected: Option<usize>,
    /// Views left out as outliers.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub views_outliers: Option<usize>,
    /// Chessboard inner corners [cols, rows] and square edge.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub board: Option<String>,
    /// 1σ of [fx, fy, cx, cy, k1, k2, p1, p2, k3].
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub std_dev: Option<Vec<f64>>,
    /// Skew, px, when it was estimated (the model then ignores it: reported only).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub skew_px: Option<f64>,
    /// Parameters held fixed (e.g. "k3", "p1 p2", "fx/fy").
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub fixed: Option<Vec<String>>,
    /// When written, UTC, RFC 3339.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub written_utc: Option<String>,
    /// Tool and version.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub tool: Option<String>,
    /// Where the numbers come from (a run directory, an imported file).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub provenance: Option<String>,
}

/// This tool and version, for provenance.
pub fn tool_version() -> String {
    format!("crhf {}", env!("CARGO_PKG_VERSION"))
}

/// Now, UTC, RFC 3339 (seconds).
pub fn utc_now() -> String {
    let s = std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map(|d| d.as_secs() as i64)
        .unwrap_or(0);
    let (days, rem) = (s.div_euclid(86_400), s.rem_euclid(86_400));
    // Civil date from days since 1970-01-01 (H. Hinnant's algorithm).
    let z = days + 719_468;
    let era = z.div_euclid(146_097);
    let doe = z - era * 146_097;
    let yoe = (doe - doe / 1460 + doe / 36_524 - doe / 146_096) / 365;
    let doy = doe - (365 * yoe + yoe / 4 - yoe / 100);
    let mp = (5 * doy + 2) / 153;
    let d = doy - (153 * mp + 2) / 5 + 1;
    let m = if mp < 10 { mp + 3 } else { mp - 9 };
    let y = yoe + era * 400 + (m <= 2) as i64;
    format!(
        "{y:04}-{m:02}-{d:02}T{:02}:{:02}:{:02}Z",
        rem / 3600,
        (rem / 60) % 60,
        rem % 60
    )
}

fn io_err(path: &Path, what: &str, e: impl std::fmt::Display) -> RunDirError {
    RunDirError {
        kind: KIND,
        file: path.to_path_buf(),
        line: None,
        field: None,
        msg: format!("{what}: {e}"),
    }
}

fn field_err(path: &Path, field: &str, msg: impl Into<String>) -> RunDirError {
    RunDirError {
        kind: KIND,
        file: path.to_path_buf(),
        line: None,
        field: Some(field.to_string()),
        msg: msg.into(),
    }
}

/// The file is not valid TOML or YAML at `line`.
fn syntax_err(path: &Path, line: usize, msg: impl Into<String>) -> RunDirError {
    RunDirError {
        kind: KIND,
        file: path.to_path_buf(),
        line: Some(line),
        field: None,
        msg: msg.into(),
    }
}

/// The file describes a camera model we do not support.
fn unsupported(path: &Path, msg: impl std::fmt::Display) -> RunDirError {
    RunDirError {
        kind: KIND,
        file: path.to_path_buf(),
        line: None,
        field: None,
        msg: format!("unsupported camera model: {msg}"),
    }
}

/// The file is none of the known formats.
fn unknown_format(path: &Path) -> RunDirError {
    RunDirError {
        kind: KIND,
        file: path.to_path_buf(),
        line: None,
        field: None,
        msg: "not a camera file this tool knows (camera.toml, OpenCV YAML with camera_matrix and \
              distortion_coefficients, ROS camera_info YAML, Kalibr camchain YAML)"
            .into(),
    }
}

/// Check a camera's numbers ([`CameraModel::validate`]), naming the file and field at fault.
fn validate(path: &Path, c: &CameraModel) -> Result<(), RunDirError> {
    c.validate().map_err(|e| field_err(path, &e.field, e.msg))
}

/// Which format a camera file was in.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum CameraFormat {
    /// Our camera.toml.
    CameraToml,
    /// OpenCV `FileStorage` YAML.
    OpenCvYaml,
    /// ROS `camera_info` YAML (camera_calibration_parsers), or a `CameraInfo` message dump.
    RosCameraInfo,
    /// Kalibr camchain YAML (pinhole-radtan).
    KalibrCamchain,
}

impl std::fmt::Display for CameraFormat {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(match self {
            CameraFormat::CameraToml => "camera.toml",
            CameraFormat::OpenCvYaml => "OpenCV YAML",
            CameraFormat::RosCameraInfo => "ROS camera_info YAML",
            CameraFormat::KalibrCamchain => "Kalibr camchain YAML",
        })
    }
}

/// Options of [`import_camera`].
#[derive(Debug, Clone, Default, PartialEq)]
pub struct ImportOptions {
    /// Kalibr camera to take (default `cam0`).
    pub kalibr_camera: Option<String>,
    /// Image size when the file has none (OpenCV files written by hand often lack it).
    pub size: Option<(u32, u32)>,
}

/// A camera read from some file.
#[derive(Debug, Clone, PartialEq)]
pub struct Imported {
    /// The camera.
    pub camera: CameraModel,
    /// The format it was read from.
    pub format: CameraFormat,
    /// Metadata (camera.toml's `[calibration]`, or an OpenCV file's avg_reprojection_error).
    pub meta: Option<CalibrationMeta>,
}

/// Read any supported camera file: camera.toml, OpenCV YAML, ROS camera_info or Kalibr camchain.
pub fn import_camera(path: &Path, opts: &ImportOptions) -> Result<Imported, RunDirError> {
    let text = std::fs::read_to_string(path).map_err(|e| io_err(path, "cannot read", e))?;
    let trimmed = text.trim_start();
    let is_toml = path.extension().is_some_and(|e| e == "toml")
        || trimmed.starts_with("[camera]")
        || (trimmed.starts_with('#') && text.contains("\n[camera]"));
    if is_toml {
        let (camera, meta) = camera_toml::parse_camera_toml(path, &text)?;
        return Ok(Imported {
            camera,
            format: CameraFormat::CameraToml,
            meta,
        });
    }
    let doc = yaml::parse(&text).map_err(|(line, msg)| syntax_err(path, line, msg))?;
    let top = doc.as_map().ok_or_else(|| unknown_format(path))?;
    // Kalibr: camN maps with camera_model.
    let kalibr_keys: Vec<&str> = top
        .iter()
        .filter(|(k, v)| {
            k.starts_with("cam")
                && k[3..].chars().all(|c| c.is_ascii_digit())
                && v.get("camera_model").is_some()
        })
        .map(|(k, _)| k.as_str())
        .collect();
    if !kalibr_keys.is_empty() {
        return kalibr::import_kalibr(path, &doc, &kalibr_keys, opts);
    }
    let opencv = text.contains("!!opencv-matrix") || trimmed.starts_with("%YAML:1.");
    let format = if !opencv && (doc.get("distortion_model").is_some() || doc.get("K").is_some()) {
        CameraFormat::RosCameraInfo
    } else {
        CameraFormat::OpenCvYaml
    };
    opencv::import_matrix_yaml(path, &doc, format, opts)
}

/// Load a camera from camera.toml or any importable YAML (see [`import_camera`]).
pub fn load_camera(path: &Path) -> anyhow::Result<CameraModel> {
    Ok(import_camera(path, &ImportOptions::default())?.camera)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn tmp() -> tempfile::TempDir {
        tempfile::tempdir().unwrap()
    }

    #[test]
    fn unknown_and_broken_files_are_clear_errors() {
        let d = tmp();
        let p = d.path().join("x.yaml");
        std::fs::write(&p, "foo: 1\nbar: [1, 2\n").unwrap();
        let e = import_camera(&p, &ImportOptions::default()).unwrap_err();
        assert_eq!((e.line, e.kind), (Some(2), ErrorKind::BadInput), "{e}");
        std::fs::write(&p, "foo: 1\n").unwrap();
        let e = import_camera(&p, &ImportOptions::default()).unwrap_err();
        assert!(e.msg.starts_with("not a camera file"), "{e}");
        std::fs::write(
            &p,
            "camera_matrix: [500, 0, 320, 0, 500, 240, 0, 0, 1]\ndist_coeffs: [0.1, 0, 0, 0, 0]\n",
        )
        .unwrap();
        let e = import_camera(&p, &ImportOptions::default()).unwrap_err();
        assert!(e.to_string().contains("--width"), "{e}");
        let i = import_camera(
            &p,
            &ImportOptions {
                size: Some((640, 480)),
                ..Default::default()
            },
        )
        .unwrap();
        assert_eq!(i.camera.dist[0], 0.1);
        std::fs::write(&p, "image_width: 640\nimage_height: 480\ncamera_matrix: [500, 0, 320, 0, 500, 240, 0, 0, 1]\n\
            distortion_coefficients: [0.1, 0, 0, 0, 0, 0.3, 0, 0]\n").unwrap();
        let e = import_camera(&p, &ImportOptions::default()).unwrap_err();
        assert!(e.to_string().contains("plumb_bob"), "{e}");
    }

    #[test]
    fn utc_now_is_rfc3339() {
        let s = utc_now();
        assert_eq!(s.len(), 20, "{s}");
        assert!(
            s.ends_with('Z') && &s[4..5] == "-" && &s[10..11] == "T",
            "{s}"
        );
        assert!(s.as_str() > "2024-01-01");
    }
}
