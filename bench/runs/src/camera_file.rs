//! camera.toml (read/write), OpenCV YAML export, and imports: OpenCV YAML, ROS camera_info, Kalibr.
//! Intrinsics and distortion of the paper's eq. 1–5 in OpenCV's order [k1, k2, p1, p2, k3].
//!
//! camera.toml's `[camera]` table is exactly `rundir::CameraSection` with every field present
//! (the ToF calibration reads it that way); `[calibration]` is optional metadata. All these
//! formats use OpenCV's pixel convention (centre of the top-left pixel at (0, 0)), which is ours
//! (SPEC §3), so nothing is shifted on import. YAML is read by a small reader of the block and
//! flow subset these files use (maps, sequences, scalars, `!!opencv-matrix` tags, comments).

use crate::rundir::CameraSection;
use crhf_estimator::CameraModel;
use serde::{Deserialize, Serialize};
use std::fmt::Write as _;
use std::path::{Path, PathBuf};

/// An error reading, writing or importing a camera file, naming the file and field at fault.
#[derive(Debug, thiserror::Error)]
pub enum CameraFileError {
    /// The file could not be read or written.
    #[error("{}: {msg}", path.display())]
    Io {
        /// File.
        path: PathBuf,
        /// What failed.
        msg: String,
    },
    /// The file is not valid TOML/YAML.
    #[error("{}:{line}: {msg}", path.display())]
    Syntax {
        /// File.
        path: PathBuf,
        /// 1-based line.
        line: usize,
        /// What is wrong.
        msg: String,
    },
    /// A required field is missing or malformed.
    #[error("{}: field `{field}`: {msg}", path.display())]
    Field {
        /// File.
        path: PathBuf,
        /// Field at fault.
        field: String,
        /// What is wrong.
        msg: String,
    },
    /// The file describes a model we do not support.
    #[error("{}: unsupported camera model: {msg}", path.display())]
    Unsupported {
        /// File.
        path: PathBuf,
        /// Which model and why.
        msg: String,
    },
    /// The file is none of the known formats.
    #[error(
        "{}: not a camera file this tool knows (camera.toml, OpenCV YAML with camera_matrix and \
         distortion_coefficients, ROS camera_info YAML, Kalibr camchain YAML)",
        path.display()
    )]
    UnknownFormat {
        /// File.
        path: PathBuf,
    },
}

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

/// The `[camera]` table as written: every field present.
#[derive(Debug, Clone, Serialize)]
struct CameraTable {
    width: u32,
    height: u32,
    fx: f64,
    fy: f64,
    cx: f64,
    cy: f64,
    distortion: [f64; 5],
}

#[derive(Debug, Clone, Serialize)]
struct CameraTomlOut<'a> {
    camera: CameraTable,
    #[serde(skip_serializing_if = "Option::is_none")]
    calibration: Option<&'a CalibrationMeta>,
}

#[derive(Debug, Clone, Deserialize)]
struct CameraTomlIn {
    camera: CameraSection,
    #[serde(default)]
    calibration: Option<CalibrationMeta>,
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

fn io_err(path: &Path, what: &str, e: impl std::fmt::Display) -> CameraFileError {
    CameraFileError::Io {
        path: path.to_path_buf(),
        msg: format!("{what}: {e}"),
    }
}

fn field_err(path: &Path, field: &str, msg: impl Into<String>) -> CameraFileError {
    CameraFileError::Field {
        path: path.to_path_buf(),
        field: field.to_string(),
        msg: msg.into(),
    }
}

/// Check a camera's numbers, naming the field at fault.
fn validate(path: &Path, c: &CameraModel) -> Result<(), CameraFileError> {
    if c.width == 0 || c.height == 0 {
        return Err(field_err(
            path,
            "width/height",
            format!("image size {}x{} is empty", c.width, c.height),
        ));
    }
    for (f, v) in [("fx", c.fx), ("fy", c.fy)] {
        if !(v > 0.0 && v.is_finite()) {
            return Err(field_err(path, f, format!("{v} must be positive")));
        }
    }
    for (f, v) in [("cx", c.cx), ("cy", c.cy)] {
        if !v.is_finite() {
            return Err(field_err(path, f, format!("{v} is not finite")));
        }
    }
    if let Some(v) = c.dist.iter().find(|v| !v.is_finite()) {
        return Err(field_err(path, "distortion", format!("{v} is not finite")));
    }
    Ok(())
}

/// Write camera.toml.
pub fn write_camera_toml(
    path: &Path,
    camera: &CameraModel,
    meta: Option<&CalibrationMeta>,
) -> Result<(), CameraFileError> {
    validate(path, camera)?;
    let doc = CameraTomlOut {
        camera: CameraTable {
            width: camera.width,
            height: camera.height,
            fx: camera.fx,
            fy: camera.fy,
            cx: camera.cx,
            cy: camera.cy,
            distortion: camera.dist,
        },
        calibration: meta,
    };
    let mut text = String::from(
        "# Camera intrinsics (crhf). Pixels: centre of the top-left pixel is (0, 0) (OpenCV's).\n\
         # distortion = [k1, k2, p1, p2, k3], OpenCV's model and order.\n",
    );
    text.push_str(&toml::to_string_pretty(&doc).map_err(|e| io_err(path, "cannot encode", e))?);
    std::fs::write(path, text).map_err(|e| io_err(path, "cannot write", e))
}

/// Read camera.toml: the camera and its `[calibration]` metadata.
pub fn read_camera_toml(
    path: &Path,
) -> Result<(CameraModel, Option<CalibrationMeta>), CameraFileError> {
    let text = std::fs::read_to_string(path).map_err(|e| io_err(path, "cannot read", e))?;
    parse_camera_toml(path, &text)
}

fn parse_camera_toml(
    path: &Path,
    text: &str,
) -> Result<(CameraModel, Option<CalibrationMeta>), CameraFileError> {
    let doc: CameraTomlIn = toml::from_str(text).map_err(|e| CameraFileError::Syntax {
        path: path.to_path_buf(),
        line: e
            .span()
            .map(|s| text[..s.start.min(text.len())].matches('\n').count() + 1)
            .unwrap_or(0),
        msg: e.message().to_string(),
    })?;
    let c = &doc.camera;
    let need = |v: Option<f64>, f: &str| {
        v.ok_or_else(|| {
            field_err(
                path,
                &format!("camera.{f}"),
                "missing (camera.toml needs fx fy cx cy)",
            )
        })
    };
    let d = c.distortion.clone().unwrap_or_default();
    if !(d.is_empty() || d.len() == 5) {
        return Err(field_err(
            path,
            "camera.distortion",
            format!("{} coefficients, expected 5 [k1, k2, p1, p2, k3]", d.len()),
        ));
    }
    let mut dist = [0.0; 5];
    dist[..d.len()].copy_from_slice(&d);
    let cam = CameraModel {
        width: c.width,
        height: c.height,
        fx: need(c.fx, "fx")?,
        fy: need(c.fy, "fy")?,
        cx: need(c.cx, "cx")?,
        cy: need(c.cy, "cy")?,
        dist,
    };
    validate(path, &cam)?;
    Ok((cam, doc.calibration))
}

/// Write an OpenCV `FileStorage` YAML (as OpenCV's calibration sample writes it): image_width,
/// image_height, camera_matrix, distortion_coefficients (1×5), avg_reprojection_error.
pub fn write_opencv_yaml(
    path: &Path,
    camera: &CameraModel,
    rms_px: Option<f64>,
) -> Result<(), CameraFileError> {
    validate(path, camera)?;
    let f = |v: f64| format!("{v:?}");
    let mut s = String::from("%YAML:1.0\n---\n");
    let _ = writeln!(s, "image_width: {}", camera.width);
    let _ = writeln!(s, "image_height: {}", camera.height);
    let _ = writeln!(
        s,
        "camera_matrix: !!opencv-matrix\n   rows: 3\n   cols: 3\n   dt: d\n   data: [ {}, 0., {}, 0., {}, {}, 0., 0., 1. ]",
        f(camera.fx),
        f(camera.cx),
        f(camera.fy),
        f(camera.cy)
    );
    let d: Vec<String> = camera.dist.iter().map(|v| f(*v)).collect();
    let _ = writeln!(
        s,
        "distortion_coefficients: !!opencv-matrix\n   rows: 1\n   cols: 5\n   dt: d\n   data: [ {} ]",
        d.join(", ")
    );
    if let Some(r) = rms_px {
        let _ = writeln!(s, "avg_reprojection_error: {}", f(r));
    }
    std::fs::write(path, s).map_err(|e| io_err(path, "cannot write", e))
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
pub fn import_camera(path: &Path, opts: &ImportOptions) -> Result<Imported, CameraFileError> {
    let text = std::fs::read_to_string(path).map_err(|e| io_err(path, "cannot read", e))?;
    let trimmed = text.trim_start();
    let is_toml = path.extension().is_some_and(|e| e == "toml")
        || trimmed.starts_with("[camera]")
        || (trimmed.starts_with('#') && text.contains("\n[camera]"));
    if is_toml {
        let (camera, meta) = parse_camera_toml(path, &text)?;
        return Ok(Imported {
            camera,
            format: CameraFormat::CameraToml,
            meta,
        });
    }
    let doc = yaml::parse(&text).map_err(|(line, msg)| CameraFileError::Syntax {
        path: path.to_path_buf(),
        line,
        msg,
    })?;
    let top = doc.as_map().ok_or_else(|| CameraFileError::UnknownFormat {
        path: path.to_path_buf(),
    })?;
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
        return import_kalibr(path, &doc, &kalibr_keys, opts);
    }
    let opencv = text.contains("!!opencv-matrix") || trimmed.starts_with("%YAML:1.");
    let format = if !opencv && (doc.get("distortion_model").is_some() || doc.get("K").is_some()) {
        CameraFormat::RosCameraInfo
    } else {
        CameraFormat::OpenCvYaml
    };
    import_matrix_yaml(path, &doc, format, opts)
}

/// Load a camera from camera.toml or any importable YAML (see [`import_camera`]).
pub fn load_camera(path: &Path) -> anyhow::Result<CameraModel> {
    Ok(import_camera(path, &ImportOptions::default())?.camera)
}

fn numbers(path: &Path, field: &str, v: &yaml::Value) -> Result<Vec<f64>, CameraFileError> {
    let seq = v
        .as_seq()
        .ok_or_else(|| field_err(path, field, "expected a list of numbers"))?;
    seq.iter()
        .map(|x| {
            x.as_f64()
                .ok_or_else(|| field_err(path, field, format!("{:?} is not a number", x.as_str())))
        })
        .collect()
}

/// Matrix data: an OpenCV/ROS `{rows, cols, data}` map, or a bare list.
fn matrix(path: &Path, field: &str, v: &yaml::Value) -> Result<Vec<f64>, CameraFileError> {
    match v.get("data") {
        Some(d) => {
            let data = numbers(path, &format!("{field}.data"), d)?;
            if let (Some(r), Some(c)) = (
                v.get("rows").and_then(|x| x.as_f64()),
                v.get("cols").and_then(|x| x.as_f64()),
            ) {
                if (r * c) as usize != data.len() {
                    return Err(field_err(
                        path,
                        &format!("{field}.data"),
                        format!("{} values for a {r}x{c} matrix", data.len()),
                    ));
                }
            }
            Ok(data)
        }
        None => numbers(path, field, v),
    }
}

/// The five OpenCV coefficients from 4, 5 or more; more only if the extra ones are zero.
fn five_coefficients(path: &Path, field: &str, d: &[f64]) -> Result<[f64; 5], CameraFileError> {
    let mut out = [0.0; 5];
    match d.len() {
        0 => {}
        4 | 5 => out[..d.len()].copy_from_slice(d),
        n if n > 5 && d[5..].iter().all(|v| *v == 0.0) => out.copy_from_slice(&d[..5]),
        n => {
            return Err(CameraFileError::Unsupported {
                path: path.to_path_buf(),
                msg: format!(
                    "`{field}` has {n} coefficients with non-zero terms beyond k3 (rational, \
                     thin-prism or tilted model); only OpenCV's 5-term plumb_bob model is supported"
                ),
            })
        }
    }
    Ok(out)
}

fn lookup<'a>(doc: &'a yaml::Value, names: &[&str]) -> Option<(&'a yaml::Value, String)> {
    names
        .iter()
        .find_map(|n| doc.get(n).map(|v| (v, n.to_string())))
}

fn image_size(
    path: &Path,
    doc: &yaml::Value,
    opts: &ImportOptions,
) -> Result<(u32, u32), CameraFileError> {
    let get = |names: &[&str]| lookup(doc, names).and_then(|(v, _)| v.as_f64());
    let w = get(&["image_width", "width", "imageWidth"]);
    let h = get(&["image_height", "height", "imageHeight"]);
    let pair = lookup(doc, &["image_size", "imageSize", "resolution"]).and_then(|(v, _)| {
        v.as_seq()
            .map(|s| s.iter().filter_map(|x| x.as_f64()).collect::<Vec<_>>())
    });
    let size = match (w, h, pair) {
        (Some(w), Some(h), _) => Some((w, h)),
        (_, _, Some(p)) if p.len() == 2 => Some((p[0], p[1])),
        _ => None,
    };
    match (size, opts.size) {
        (Some((w, h)), _) if w >= 1.0 && h >= 1.0 && w.fract() == 0.0 && h.fract() == 0.0 => {
            Ok((w as u32, h as u32))
        }
        (Some((w, h)), _) => Err(field_err(
            path,
            "image_width/image_height",
            format!("{w}x{h} is not an image size"),
        )),
        (None, Some(s)) => Ok(s),
        (None, None) => Err(field_err(
            path,
            "image_width/image_height",
            "missing: give the image size (--width, --height)",
        )),
    }
}

fn import_matrix_yaml(
    path: &Path,
    doc: &yaml::Value,
    format: CameraFormat,
    opts: &ImportOptions,
) -> Result<Imported, CameraFileError> {
    let (kv, kname) = lookup(
        doc,
        &[
            "camera_matrix",
            "cameraMatrix",
            "K",
            "intrinsic_matrix",
            "Camera_Matrix",
        ],
    )
    .ok_or_else(|| CameraFileError::UnknownFormat {
        path: path.to_path_buf(),
    })?;
    let k = matrix(path, &kname, kv)?;
    if k.len() != 9 {
        return Err(field_err(
            path,
            &kname,
            format!("{} values, expected a 3x3 matrix", k.len()),
        ));
    }
    if let Some(model) = doc.get("distortion_model").and_then(|v| v.as_str()) {
        match model {
            "plumb_bob" | "rational_polynomial" | "radtan" => {}
            other => {
                return Err(CameraFileError::Unsupported {
                    path: path.to_path_buf(),
                    msg: format!(
                        "distortion_model `{other}`: only plumb_bob (OpenCV's k1 k2 p1 p2 k3) is \
                         supported{}",
                        if other == "equidistant" {
                            " (equidistant is the fisheye model: calibrate with crhf instead)"
                        } else {
                            ""
                        }
                    ),
                })
            }
        }
    }
    let dist = match lookup(
        doc,
        &[
            "distortion_coefficients",
            "dist_coeffs",
            "distCoeffs",
            "dist_coeff",
            "D",
            "distortion",
            "Distortion_Coefficients",
        ],
    ) {
        Some((v, name)) => five_coefficients(path, &name, &matrix(path, &name, v)?)?,
        None => {
            return Err(field_err(
                path,
                "distortion_coefficients",
                "missing (write [0, 0, 0, 0, 0] for a camera without distortion)",
            ))
        }
    };
    if k[1] != 0.0 {
        // OpenCV's model has no skew; refuse rather than silently drop it.
        return Err(CameraFileError::Unsupported {
            path: path.to_path_buf(),
            msg: format!(
                "camera matrix has skew K[0][1] = {}; the OpenCV model has none",
                k[1]
            ),
        });
    }
    if k[3] != 0.0 || k[6] != 0.0 || k[7] != 0.0 || (k[8] - 1.0).abs() > 1e-12 {
        return Err(field_err(
            path,
            &kname,
            "not an intrinsic matrix [fx 0 cx; 0 fy cy; 0 0 1]",
        ));
    }
    let (width, height) = image_size(path, doc, opts)?;
    let camera = CameraModel {
        width,
        height,
        fx: k[0],
        fy: k[4],
        cx: k[2],
        cy: k[5],
        dist,
    };
    validate(path, &camera)?;
    let meta = doc
        .get("avg_reprojection_error")
        .and_then(|v| v.as_f64())
        .map(|r| CalibrationMeta {
            rms_px: Some(r),
            ..Default::default()
        });
    Ok(Imported {
        camera,
        format,
        meta,
    })
}

fn import_kalibr(
    path: &Path,
    doc: &yaml::Value,
    cams: &[&str],
    opts: &ImportOptions,
) -> Result<Imported, CameraFileError> {
    let name = opts.kalibr_camera.as_deref().unwrap_or("cam0");
    let cam = doc.get(name).ok_or_else(|| {
        field_err(
            path,
            name,
            format!(
                "no such camera in the camchain (it has {})",
                cams.join(", ")
            ),
        )
    })?;
    let f = |k: &str| format!("{name}.{k}");
    let model = cam
        .get("camera_model")
        .and_then(|v| v.as_str())
        .unwrap_or("");
    if model != "pinhole" {
        return Err(CameraFileError::Unsupported {
            path: path.to_path_buf(),
            msg: format!(
                "{name}: camera_model `{model}`; only `pinhole` (with radtan distortion) maps onto \
                 OpenCV's model (omni, ds, eucm do not)"
            ),
        });
    }
    let dmodel = cam
        .get("distortion_model")
        .and_then(|v| v.as_str())
        .unwrap_or("none");
    let intr = numbers(
        path,
        &f("intrinsics"),
        cam.get("intrinsics")
            .ok_or_else(|| field_err(path, &f("intrinsics"), "missing"))?,
    )?;
    if intr.len() != 4 {
        return Err(field_err(
            path,
            &f("intrinsics"),
            format!("{} values, expected [fu, fv, pu, pv]", intr.len()),
        ));
    }
    let dist = match dmodel {
        "radtan" => {
            let d = numbers(
                path,
                &f("distortion_coeffs"),
                cam.get("distortion_coeffs")
                    .ok_or_else(|| field_err(path, &f("distortion_coeffs"), "missing"))?,
            )?;
            if d.len() != 4 {
                return Err(field_err(
                    path,
                    &f("distortion_coeffs"),
                    format!("{} values, radtan has [k1, k2, r1, r2]", d.len()),
                ));
            }
            [d[0], d[1], d[2], d[3], 0.0]
        }
        "none" => [0.0; 5],
        other => {
            return Err(CameraFileError::Unsupported {
                path: path.to_path_buf(),
                msg: format!(
                    "{name}: distortion_model `{other}`; only `radtan` (OpenCV's k1 k2 p1 p2) is \
                     supported{}",
                    if other == "equidistant" {
                        " (equidistant is the fisheye model)"
                    } else {
                        ""
                    }
                ),
            })
        }
    };
    let res = cam
        .get("resolution")
        .map(|v| numbers(path, &f("resolution"), v))
        .transpose()?;
    let (width, height) = match (res, opts.size) {
        (Some(r), _) if r.len() == 2 && r[0] >= 1.0 && r[1] >= 1.0 => (r[0] as u32, r[1] as u32),
        (Some(r), _) => {
            return Err(field_err(
                path,
                &f("resolution"),
                format!("{r:?} is not [width, height]"),
            ))
        }
        (None, Some(s)) => s,
        (None, None) => {
            return Err(field_err(
                path,
                &f("resolution"),
                "missing: give the image size (--width, --height)",
            ))
        }
    };
    let camera = CameraModel {
        width,
        height,
        fx: intr[0],
        fy: intr[1],
        cx: intr[2],
        cy: intr[3],
        dist,
    };
    validate(path, &camera)?;
    Ok(Imported {
        camera,
        format: CameraFormat::KalibrCamchain,
        meta: None,
    })
}

/// A reader for the YAML subset of camera files: block maps and sequences by indentation,
/// flow sequences (possibly over several lines, nested), scalars (plain or quoted), tags
/// (ignored), comments, `%` directives and `---` / `...` markers.
pub mod yaml {
    /// A parsed YAML node.
    #[derive(Debug, Clone, PartialEq)]
    pub enum Value {
        /// A scalar, unquoted.
        Scalar(String),
        /// A sequence.
        Seq(Vec<Value>),
        /// A map, in file order.
        Map(Vec<(String, Value)>),
        /// An empty value (`key:` with nothing under it).
        Null,
    }

    impl Value {
        /// Map entry by key.
        pub fn get(&self, key: &str) -> Option<&Value> {
            match self {
                Value::Map(m) => m.iter().find(|(k, _)| k == key).map(|(_, v)| v),
                _ => None,
            }
        }
        /// The map's entries.
        pub fn as_map(&self) -> Option<&[(String, Value)]> {
            match self {
                Value::Map(m) => Some(m),
                _ => None,
            }
        }
        /// The sequence's items.
        pub fn as_seq(&self) -> Option<&[Value]> {
            match self {
                Value::Seq(s) => Some(s),
                _ => None,
            }
        }
        /// The scalar text.
        pub fn as_str(&self) -> Option<&str> {
            match self {
                Value::Scalar(s) => Some(s),
                _ => None,
            }
        }
        /// The scalar as a number (YAML/OpenCV spellings: `1.`, `.5`, `1e-3`, `.nan`).
        pub fn as_f64(&self) -> Option<f64> {
            let s = self.as_str()?.trim();
            match s {
                ".nan" | ".NaN" | ".NAN" => return Some(f64::NAN),
                ".inf" | ".Inf" | "+.inf" => return Some(f64::INFINITY),
                "-.inf" | "-.Inf" => return Some(f64::NEG_INFINITY),
                _ => {}
            }
            s.parse::<f64>().ok()
        }
    }

    struct Line {
        no: usize,
        indent: usize,
        text: String,
    }

    /// Strip a comment: `#` at the start or after whitespace, outside quotes.
    fn strip_comment(s: &str) -> &str {
        let mut quote: Option<char> = None;
        let mut prev_ws = true;
        for (i, c) in s.char_indices() {
            match quote {
                Some(q) if c == q => quote = None,
                Some(_) => {}
                None if c == '"' || c == '\'' => quote = Some(c),
                None if c == '#' && prev_ws => return &s[..i],
                None => {}
            }
            prev_ws = c.is_whitespace();
        }
        s
    }

    fn unquote(s: &str) -> String {
        let t = s.trim();
        if t.len() >= 2
            && ((t.starts_with('"') && t.ends_with('"'))
                || (t.starts_with('\'') && t.ends_with('\'')))
        {
            t[1..t.len() - 1].to_string()
        } else {
            t.to_string()
        }
    }

    /// Drop a leading tag (`!!opencv-matrix`, `!foo`).
    fn strip_tag(s: &str) -> &str {
        let t = s.trim_start();
        if t.starts_with('!') {
            match t.find(char::is_whitespace) {
                Some(i) => t[i..].trim_start(),
                None => "",
            }
        } else {
            t
        }
    }

    /// Split `key: value` at the first `: ` (or a trailing `:`) outside quotes and brackets.
    fn split_key(s: &str) -> Option<(String, &str)> {
        let mut quote: Option<char> = None;
        let mut depth = 0i32;
        let b = s.as_bytes();
        for (i, c) in s.char_indices() {
            match quote {
                Some(q) if c == q => quote = None,
                Some(_) => {}
                None => match c {
                    '"' | '\'' if i == 0 => quote = Some(c),
                    '[' | '{' => depth += 1,
                    ']' | '}' => depth -= 1,
                    ':' if depth == 0 && (i + 1 == b.len() || b[i + 1] == b' ') => {
                        return Some((unquote(&s[..i]), s[i + 1..].trim()));
                    }
                    _ => {}
                },
            }
        }
        None
    }

    /// Parse a flow sequence `[a, b, [c, d]]`; returns the value and the rest of the text.
    fn flow(s: &str) -> Result<(Value, &str), String> {
        let s = s.trim_start();
        if let Some(rest) = s.strip_prefix('[') {
            let mut items = Vec::new();
            let mut rest = rest.trim_start();
            loop {
                if let Some(r) = rest.strip_prefix(']') {
                    return Ok((Value::Seq(items), r));
                }
                let (v, r) = flow(rest)?;
                items.push(v);
                let r = r.trim_start();
                if let Some(r2) = r.strip_prefix(',') {
                    rest = r2.trim_start();
                } else if r.starts_with(']') {
                    rest = r;
                } else {
                    return Err(format!("expected `,` or `]` in a flow sequence near {r:?}"));
                }
            }
        } else if s.starts_with('{') {
            Err("flow maps `{...}` are not supported in camera files".into())
        } else {
            let end = s.find([',', ']']).unwrap_or(s.len());
            Ok((Value::Scalar(unquote(&s[..end])), &s[end..]))
        }
    }

    fn scalar_or_flow(v: &str, no: usize) -> Result<Value, (usize, String)> {
        let v = strip_tag(v);
        if v.is_empty() {
            Ok(Value::Null)
        } else if v.starts_with('[') || v.starts_with('{') {
            let (val, rest) = flow(v).map_err(|e| (no, e))?;
            if !rest.trim().is_empty() {
                return Err((no, format!("text after a flow sequence: {:?}", rest.trim())));
            }
            Ok(val)
        } else {
            Ok(Value::Scalar(unquote(v)))
        }
    }

    /// Parse a document.
    pub fn parse(text: &str) -> Result<Value, (usize, String)> {
        let mut lines: Vec<Line> = Vec::new();
        let mut pending: Option<Line> = None;
        let mut depth = 0i32;
        for (i, raw) in text.lines().enumerate() {
            let no = i + 1;
            let l = strip_comment(raw.trim_end_matches('\r'));
            if pending.is_none() {
                let t = l.trim();
                if t.is_empty() || t.starts_with('%') || t == "---" || t == "..." {
                    continue;
                }
                let indent = l.len() - l.trim_start_matches(' ').len();
                if l[indent..].starts_with('\t') {
                    return Err((no, "tab used for indentation".into()));
                }
                pending = Some(Line {
                    no,
                    indent,
                    text: l.trim().to_string(),
                });
            } else if let Some(p) = pending.as_mut() {
                p.text.push(' ');
                p.text.push_str(l.trim());
            }
            // A flow sequence may continue over lines: join until brackets balance.
            let p = pending.as_ref().map(|p| p.text.clone()).unwrap_or_default();
            depth = bracket_depth(&p);
            if depth <= 0 {
                if let Some(p) = pending.take() {
                    lines.push(p);
                }
            }
        }
        if let Some(p) = pending {
            if depth > 0 {
                return Err((p.no, "unclosed `[`".into()));
            }
            lines.push(p);
        }
        if lines.is_empty() {
            return Ok(Value::Null);
        }
        let mut pos = 0;
        let v = block(&lines, &mut pos, lines[0].indent)?;
        if pos < lines.len() {
            return Err((lines[pos].no, "unexpected indentation".into()));
        }
        Ok(v)
    }

    fn bracket_depth(s: &str) -> i32 {
        let mut d = 0;
        let mut quote: Option<char> = None;
        for c in s.chars() {
            match quote {
                Some(q) if c == q => quote = None,
                Some(_) => {}
                None => match c {
                    '"' | '\'' => quote = Some(c),
                    '[' | '{' => d += 1,
                    ']' | '}' => d -= 1,
                    _ => {}
                },
            }
        }
        d
    }

    fn is_item(t: &str) -> bool {
        t == "-" || t.starts_with("- ")
    }

    /// A block (map or sequence) whose lines sit at `indent`.
    fn block(lines: &[Line], pos: &mut usize, indent: usize) -> Result<Value, (usize, String)> {
        if is_item(&lines[*pos].text) {
            let mut items = Vec::new();
            while *pos < lines.len() && lines[*pos].indent == indent && is_item(&lines[*pos].text) {
                let l = &lines[*pos];
                let rest = l.text[1..].trim_start().to_string();
                let no = l.no;
                *pos += 1;
                if rest.is_empty() {
                    items.push(child(lines, pos, indent, no)?);
                } else if split_key(&rest).is_some() && !rest.starts_with('[') {
                    // "- key: value" opens a map whose keys sit two columns in.
                    let inner = vec![Line {
                        no,
                        indent: indent + 2,
                        text: rest,
                    }];
                    let mut merged: Vec<Line> = inner;
                    while *pos < lines.len() && lines[*pos].indent > indent {
                        let l2 = &lines[*pos];
                        merged.push(Line {
                            no: l2.no,
                            indent: l2.indent,
                            text: l2.text.clone(),
                        });
                        *pos += 1;
                    }
                    let mut p2 = 0;
                    items.push(block(&merged, &mut p2, indent + 2)?);
                } else {
                    items.push(scalar_or_flow(&rest, no)?);
                }
            }
            return Ok(Value::Seq(items));
        }
        let mut map = Vec::new();
        while *pos < lines.len() && lines[*pos].indent == indent {
            let l = &lines[*pos];
            if is_item(&l.text) {
                return Err((l.no, "a list item where a key was expected".into()));
            }
            let (key, val) = split_key(&l.text)
                .ok_or_else(|| (l.no, format!("expected `key: value`, found {:?}", l.text)))?;
            let no = l.no;
            *pos += 1;
            let v = strip_tag(val);
            let value = if v.is_empty() {
                child(lines, pos, indent, no)?
            } else {
                scalar_or_flow(v, no)?
            };
            map.push((key, value));
        }
        Ok(Value::Map(map))
    }

    /// The value under a `key:` or `-` line: a deeper block, a sequence at the same indent
    /// (allowed under a map key), or nothing.
    fn child(
        lines: &[Line],
        pos: &mut usize,
        indent: usize,
        _no: usize,
    ) -> Result<Value, (usize, String)> {
        match lines.get(*pos) {
            Some(n) if n.indent > indent => block(lines, pos, n.indent),
            Some(n) if n.indent == indent && is_item(&n.text) => block(lines, pos, indent),
            _ => Ok(Value::Null),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn tmp() -> tempfile::TempDir {
        tempfile::tempdir().unwrap()
    }

    fn cam() -> CameraModel {
        CameraModel {
            dist: [-0.25, 0.08, 0.0011, -0.0006, -0.01],
            ..CameraModel::paper_default()
        }
    }

    #[test]
    fn camera_toml_round_trips_and_is_a_camera_section() {
        let d = tmp();
        let p = d.path().join("camera.toml");
        let meta = CalibrationMeta {
            rms_px: Some(0.123),
            views_used: Some(19),
            tool: Some(tool_version()),
            written_utc: Some(utc_now()),
            ..Default::default()
        };
        write_camera_toml(&p, &cam(), Some(&meta)).unwrap();
        let (c, m) = read_camera_toml(&p).unwrap();
        assert_eq!(c, cam());
        assert_eq!(m.unwrap(), meta);
        // The ToF calibration reads [camera] as a CameraSection.
        #[derive(Deserialize)]
        struct Doc {
            camera: CameraSection,
        }
        let doc: Doc = toml::from_str(&std::fs::read_to_string(&p).unwrap()).unwrap();
        assert_eq!(doc.camera.nominal().unwrap(), cam());
        assert_eq!(load_camera(&p).unwrap(), cam());
    }

    #[test]
    fn camera_toml_errors_name_the_field() {
        let d = tmp();
        let p = d.path().join("camera.toml");
        std::fs::write(
            &p,
            "[camera]\nwidth = 640\nheight = 480\nfx = 500.0\nfy = 500.0\ncx = 320.0\n",
        )
        .unwrap();
        let e = read_camera_toml(&p).unwrap_err().to_string();
        assert!(e.contains("camera.cy") && e.contains("camera.toml"), "{e}");
        std::fs::write(
            &p,
            "[camera]\nwidth = 640\nheight = 480\nfx = -5.0\nfy = 500.0\ncx = 320.0\ncy = 240.0\n",
        )
        .unwrap();
        let e = read_camera_toml(&p).unwrap_err().to_string();
        assert!(e.contains("`fx`"), "{e}");
        std::fs::write(&p, "[camera]\nwidth = 640\nheight = \"x\"\n").unwrap();
        let e = read_camera_toml(&p).unwrap_err().to_string();
        assert!(e.contains("camera.toml:3"), "{e}");
    }

    #[test]
    fn opencv_yaml_round_trips_through_the_importer() {
        let d = tmp();
        let p = d.path().join("camera.yaml");
        write_opencv_yaml(&p, &cam(), Some(0.2)).unwrap();
        let i = import_camera(&p, &ImportOptions::default()).unwrap();
        assert_eq!(i.format, CameraFormat::OpenCvYaml);
        assert_eq!(i.camera, cam());
        assert_eq!(i.meta.unwrap().rms_px, Some(0.2));
    }

    #[test]
    fn imports_an_opencv_sample_file() {
        // As OpenCV's samples/cpp/calibration.cpp writes it (numbers over several lines).
        let text = "%YAML:1.0\n---\ncalibration_time: \"Mon 01 Jan 2024\"\nimage_width: 640\nimage_height: 480\n\
            board_width: 9\nboard_height: 6\nsquare_size: 2.5000000372529030e-02\nflags: 0\n\
            camera_matrix: !!opencv-matrix\n   rows: 3\n   cols: 3\n   dt: d\n\
            \x20  data: [ 5.3591573396163199e+02, 0., 3.4228315473308373e+02, 0.,\n\
            \x20      5.3591573396163199e+02, 2.3557082909788173e+02, 0., 0., 1. ]\n\
            distortion_coefficients: !!opencv-matrix\n   rows: 5\n   cols: 1\n   dt: d\n\
            \x20  data: [ -2.6637260909660682e-01, -3.8588898922304653e-02,\n\
            \x20      1.7831947042852964e-03, -2.8122100441115472e-04,\n\
            \x20      2.3839153080878486e-01 ]\navg_reprojection_error: 3.9259098975581364e-01\n";
        let d = tmp();
        let p = d.path().join("out_camera_data.yml");
        std::fs::write(&p, text).unwrap();
        let i = import_camera(&p, &ImportOptions::default()).unwrap();
        assert_eq!(i.format, CameraFormat::OpenCvYaml);
        let c = i.camera;
        assert_eq!((c.width, c.height), (640, 480));
        assert_eq!(c.fx, 5.359_157_339_616_32e2);
        assert_eq!(c.cy, 235.570_829_097_881_73);
        assert_eq!(c.dist[4], 0.238_391_530_808_784_86);
    }

    #[test]
    fn imports_ros_camera_info() {
        let text = "image_width: 752\nimage_height: 480\ncamera_name: narrow_stereo\ncamera_matrix:\n  rows: 3\n  cols: 3\n  \
            data: [458.654, 0, 367.215, 0, 457.296, 248.375, 0, 0, 1]\ndistortion_model: plumb_bob\n\
            distortion_coefficients:\n  rows: 1\n  cols: 5\n  data: [-0.28340811, 0.07395907, 0.00019359, 1.76187114e-05, 0]\n\
            rectification_matrix:\n  rows: 3\n  cols: 3\n  data: [1, 0, 0, 0, 1, 0, 0, 0, 1]\n\
            projection_matrix:\n  rows: 3\n  cols: 4\n  data: [458.654, 0, 367.215, 0, 0, 457.296, 248.375, 0, 0, 0, 1, 0]\n";
        let d = tmp();
        let p = d.path().join("ost.yaml");
        std::fs::write(&p, text).unwrap();
        let i = import_camera(&p, &ImportOptions::default()).unwrap();
        assert_eq!(i.format, CameraFormat::RosCameraInfo);
        assert_eq!(i.camera.fx, 458.654);
        assert_eq!(
            i.camera.dist,
            [-0.28340811, 0.07395907, 0.00019359, 1.76187114e-05, 0.0]
        );
        std::fs::write(&p, text.replace("plumb_bob", "equidistant")).unwrap();
        let e = import_camera(&p, &ImportOptions::default()).unwrap_err();
        assert!(matches!(e, CameraFileError::Unsupported { .. }), "{e}");
        assert!(e.to_string().contains("equidistant"), "{e}");
    }

    #[test]
    fn imports_a_kalibr_camchain_and_refuses_other_models() {
        let text = "cam0:\n  T_cam_imu:\n  - [0.0148655429818, -0.999880929698, 0.00414029679422, -0.0216401454975]\n  \
            - [0.999557249008, 0.0149672133247, 0.025715529948, -0.064676986768]\n  \
            - [-0.0257744366974, 0.00375618835797, 0.999660727178, 0.00981073058949]\n  - [0.0, 0.0, 0.0, 1.0]\n  \
            cam_overlaps: [1]\n  camera_model: pinhole\n  distortion_coeffs: [-0.28340811, 0.07395907, 0.00019359, 1.76187114e-05]\n  \
            distortion_model: radtan\n  intrinsics: [458.654, 457.296, 367.215, 248.375]\n  resolution: [752, 480]\n  \
            rostopic: /cam0/image_raw  # left\ncam1:\n  camera_model: omni\n  distortion_model: radtan\n  \
            intrinsics: [0.8, 457.587, 456.134, 379.999, 255.238]\n  resolution: [752, 480]\n";
        let d = tmp();
        let p = d.path().join("camchain.yaml");
        std::fs::write(&p, text).unwrap();
        let i = import_camera(&p, &ImportOptions::default()).unwrap();
        assert_eq!(i.format, CameraFormat::KalibrCamchain);
        assert_eq!((i.camera.width, i.camera.height), (752, 480));
        assert_eq!(
            (i.camera.fx, i.camera.fy, i.camera.cx, i.camera.cy),
            (458.654, 457.296, 367.215, 248.375)
        );
        assert_eq!(
            i.camera.dist,
            [-0.28340811, 0.07395907, 0.00019359, 1.76187114e-05, 0.0]
        );
        let e = import_camera(
            &p,
            &ImportOptions {
                kalibr_camera: Some("cam1".into()),
                ..Default::default()
            },
        )
        .unwrap_err();
        assert!(e.to_string().contains("omni"), "{e}");
        let e = import_camera(
            &p,
            &ImportOptions {
                kalibr_camera: Some("cam7".into()),
                ..Default::default()
            },
        )
        .unwrap_err();
        assert!(e.to_string().contains("cam0, cam1"), "{e}");
    }

    #[test]
    fn unknown_and_broken_files_are_clear_errors() {
        let d = tmp();
        let p = d.path().join("x.yaml");
        std::fs::write(&p, "foo: 1\nbar: [1, 2\n").unwrap();
        let e = import_camera(&p, &ImportOptions::default()).unwrap_err();
        assert!(matches!(e, CameraFileError::Syntax { line: 2, .. }), "{e}");
        std::fs::write(&p, "foo: 1\n").unwrap();
        let e = import_camera(&p, &ImportOptions::default()).unwrap_err();
        assert!(matches!(e, CameraFileError::UnknownFormat { .. }), "{e}");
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
