//! Run directories (SPEC §5): `run.toml`, `frames.csv` + `frames/`, `ranges.csv`, `truth.csv`, `poses.csv`.
//! Readers name the file, line and field at fault; writers append and flush so nothing recorded is lost.

use crhf_estimator::{CameraModel, Image, PixelFormat, Pose};
use nalgebra::Vector3;
use serde::{Deserialize, Serialize};
use std::fmt;
use std::fs::{self, File};
use std::io::{BufWriter, Write};
use std::path::{Path, PathBuf};

/// An error in a run directory, naming the file and, where known, the line and field.
#[derive(Debug, thiserror::Error)]
pub struct RunDirError {
    /// File at fault.
    pub file: PathBuf,
    /// 1-based line, when the fault is in a line.
    pub line: Option<usize>,
    /// Field (column or key) at fault.
    pub field: Option<String>,
    /// What is wrong.
    pub msg: String,
}

impl fmt::Display for RunDirError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(f, "{}", self.file.display())?;
        if let Some(l) = self.line {
            write!(f, ":{l}")?;
        }
        if let Some(fl) = &self.field {
            write!(f, ": field `{fl}`")?;
        }
        write!(f, ": {}", self.msg)
    }
}

impl RunDirError {
    /// Error about a whole file.
    pub fn file(file: &Path, msg: impl Into<String>) -> Self {
        Self {
            file: file.to_path_buf(),
            line: None,
            field: None,
            msg: msg.into(),
        }
    }
    /// Error about one field of one line.
    pub fn at(file: &Path, line: usize, field: &str, msg: impl Into<String>) -> Self {
        Self {
            file: file.to_path_buf(),
            line: Some(line),
            field: Some(field.to_string()),
            msg: msg.into(),
        }
    }
}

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

/// `[tag]` of run.toml.
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
pub struct TagSection {
    /// AprilTag family, e.g. `tag36h11`.
    pub family: String,
    /// Tag id.
    pub id: u32,
    /// Edge of the black border square, m.
    pub size_m: f64,
}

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

/// One row of frames.csv.
#[derive(Debug, Clone, PartialEq)]
pub struct FrameRow {
    /// Frame number.
    pub frame: u64,
    /// Capture time, s.
    pub t_s: f64,
    /// Image path relative to the run directory.
    pub file: String,
}

/// One row of ranges.csv.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct RangeRow {
    /// Arrival time, s.
    pub t_s: f64,
    /// Sensor number, 1-based.
    pub sensor: u8,
    /// Distance, m; `None` = no reading.
    pub d_m: Option<f64>,
    /// Signal strength (sensor units), when given.
    pub strength: Option<f64>,
}

/// One row of truth.csv.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct TruthRow {
    /// Time, s.
    pub t_s: f64,
    /// Tag pose in the camera frame.
    pub pose: Pose,
}

/// One row of poses.csv.
#[derive(Debug, Clone, PartialEq)]
pub struct PoseRow {
    /// Frame number.
    pub frame: u64,
    /// Capture time, s.
    pub t_s: f64,
    /// `crhf`, `atda` or `fused`.
    pub method: String,
    /// Estimate valid.
    pub valid: bool,
    /// Pose, when valid (or partially, for degraded modes).
    pub pose: Option<Pose>,
    /// Optional trailing mode column.
    pub mode: Option<String>,
}

/// Column header of frames.csv.
pub const FRAMES_HEADER: &str = "frame,t_s,file";
/// Column header of ranges.csv.
pub const RANGES_HEADER: &str = "t_s,sensor,d_m,strength";
/// Column header of truth.csv.
pub const TRUTH_HEADER: &str = "t_s,x_m,y_m,z_m,qw,qx,qy,qz";
/// Column header of poses.csv (SPEC columns; `mode` may trail).
pub const POSES_HEADER: &str = "frame,t_s,method,valid,x_m,y_m,z_m,qw,qx,qy,qz";

/// A CSV line split into fields, with its 1-based line number.
struct CsvLine<'a> {
    line: usize,
    fields: Vec<&'a str>,
    /// The file's last line, with no newline after it: what a crash mid-write leaves.
    maybe_torn: bool,
}

/// A line that failed to parse: an error, unless it is a last line cut short by a crash, which
/// is skipped with a warning (everything before it is intact).
fn skip_if_torn(path: &Path, l: &CsvLine, e: RunDirError) -> Result<(), RunDirError> {
    if l.maybe_torn {
        tracing::warn!(
            "{}:{}: torn last line skipped ({e})",
            path.display(),
            l.line
        );
        Ok(())
    } else {
        Err(e)
    }
}

/// Parse a simple CSV file (no quoting; SPEC §5 files have none): check the header, yield lines.
///
/// A torn last line (no trailing newline, wrong field count) is dropped with a warning: that is
/// what a crash mid-write leaves, and everything before it is intact.
fn parse_csv<'a>(
    path: &Path,
    text: &'a str,
    header: &[&str],
    min_fields: usize,
) -> Result<Vec<CsvLine<'a>>, RunDirError> {
    let mut lines = text.split('\n').enumerate().peekable();
    let mut out = Vec::new();
    let hdr = loop {
        match lines.next() {
            Some((_, l)) if l.trim().is_empty() => continue,
            Some((i, l)) => break (i + 1, l.trim_end_matches('\r')),
            None => return Err(RunDirError::file(path, "empty file: no header line")),
        }
    };
    let cols: Vec<&str> = hdr.1.split(',').map(str::trim).collect();
    if cols.len() < header.len() || cols[..header.len()] != *header {
        return Err(RunDirError {
            file: path.to_path_buf(),
            line: Some(hdr.0),
            field: None,
            msg: format!("header is {:?}, expected {:?}", hdr.1, header.join(",")),
        });
    }
    let ends_with_newline = text.ends_with('\n');
    while let Some((i, l)) = lines.next() {
        let is_last = lines.peek().is_none();
        let l = l.trim_end_matches('\r');
        if l.trim().is_empty() {
            continue;
        }
        let fields: Vec<&str> = l.split(',').map(str::trim).collect();
        if fields.len() < min_fields {
            if is_last && !ends_with_newline {
                tracing::warn!(
                    "{}:{}: torn last line skipped ({} of {} fields)",
                    path.display(),
                    i + 1,
                    fields.len(),
                    min_fields
                );
                continue;
            }
            return Err(RunDirError {
                file: path.to_path_buf(),
                line: Some(i + 1),
                field: None,
                msg: format!("{} fields, expected {}", fields.len(), min_fields),
            });
        }
        out.push(CsvLine {
            line: i + 1,
            fields,
            maybe_torn: is_last && !ends_with_newline,
        });
    }
    Ok(out)
}

fn num(path: &Path, l: &CsvLine, idx: usize, name: &str) -> Result<f64, RunDirError> {
    let s = l.fields[idx];
    let v: f64 = s
        .parse()
        .map_err(|_| RunDirError::at(path, l.line, name, format!("{s:?} is not a number")))?;
    if !v.is_finite() {
        return Err(RunDirError::at(
            path,
            l.line,
            name,
            format!("{s:?} is not finite"),
        ));
    }
    Ok(v)
}

fn opt_num(path: &Path, l: &CsvLine, idx: usize, name: &str) -> Result<Option<f64>, RunDirError> {
    match l.fields.get(idx) {
        None => Ok(None),
        Some(s) if s.is_empty() || s.eq_ignore_ascii_case("nan") => Ok(None),
        Some(_) => num(path, l, idx, name).map(Some),
    }
}

fn read_text(path: &Path) -> Result<String, RunDirError> {
    fs::read_to_string(path).map_err(|e| RunDirError::file(path, format!("cannot read: {e}")))
}

/// Seven pose fields x,y,z,qw,qx,qy,qz starting at column `first`.
fn pose_from_fields(
    path: &Path,
    l: &CsvLine,
    first: usize,
    names: &[&str; 7],
) -> Result<Pose, RunDirError> {
    let mut v = [0.0; 7];
    for k in 0..7 {
        v[k] = num(path, l, first + k, names[k])?;
    }
    let qn = (v[3] * v[3] + v[4] * v[4] + v[5] * v[5] + v[6] * v[6]).sqrt();
    if !(qn > 0.5 && qn < 1.5) {
        return Err(RunDirError::at(
            path,
            l.line,
            names[3],
            format!("quaternion norm {qn:.4} is not ~1"),
        ));
    }
    Ok(crhf_estimator::pose::pose_from_parts(
        [v[0], v[1], v[2]],
        [v[3], v[4], v[5], v[6]],
    ))
}

/// A run directory opened for reading.
#[derive(Debug, Clone)]
pub struct RunDir {
    /// Its path.
    pub path: PathBuf,
    /// run.toml.
    pub meta: RunToml,
    /// frames.csv, sorted by time.
    pub frames: Vec<FrameRow>,
    /// ranges.csv, sorted by time (empty when absent for camera calibration).
    pub ranges: Vec<RangeRow>,
    /// truth.csv, when present.
    pub truth: Option<Vec<TruthRow>>,
}

impl RunDir {
    /// Read run.toml and the CSV files, validating every line.
    pub fn open(path: &Path) -> Result<Self, RunDirError> {
        if !path.is_dir() {
            return Err(RunDirError::file(
                path,
                "not a run directory (no such directory)",
            ));
        }
        let meta = read_run_toml(&path.join("run.toml"))?;
        let mut frames = read_frames(&path.join("frames.csv"))?;
        // A run cut short (killed, power lost) may leave its newest image half written: that
        // one frame is dropped with a warning; any other unreadable image stays an error.
        if let Some(last) = frames.iter().max_by_key(|f| f.frame) {
            let p = path.join(&last.file);
            if let Err(e) = load_png(&p) {
                tracing::warn!(
                    "{e}: the last frame's image is unreadable (run cut short?); frame {} skipped",
                    last.frame
                );
                let n = last.frame;
                frames.retain(|f| f.frame != n);
            }
        }
        let rp = path.join("ranges.csv");
        let nsensors = meta.rig.as_ref().map(|r| r.sensors.len()).unwrap_or(0);
        let ranges = if rp.exists() {
            read_ranges(&rp, nsensors)?
        } else if meta.run.kind == RunKind::CameraCalibration {
            Vec::new()
        } else {
            return Err(RunDirError::file(
                &rp,
                "missing (required for ToF and flight runs)",
            ));
        };
        let tp = path.join("truth.csv");
        let truth = if tp.exists() {
            Some(read_truth(&tp)?)
        } else {
            None
        };
        if meta.run.kind != RunKind::CameraCalibration && meta.rig.is_none() {
            return Err(RunDirError {
                file: path.join("run.toml"),
                line: None,
                field: Some("rig".into()),
                msg: "missing [rig] (needed for ToF and flight runs)".into(),
            });
        }
        Ok(Self {
            path: path.to_path_buf(),
            meta,
            frames,
            ranges,
            truth,
        })
    }

    /// Load the image of one frame.
    pub fn load_frame(&self, f: &FrameRow) -> Result<Image, RunDirError> {
        let p = self.path.join(&f.file);
        load_png(&p)
    }
}

/// Read a TOML file into `T`, errors naming the file and line.
pub fn read_toml<T: serde::de::DeserializeOwned>(path: &Path) -> Result<T, RunDirError> {
    let text = read_text(path)?;
    toml::from_str(&text).map_err(|e| {
        let line = e
            .span()
            .map(|s| text[..s.start.min(text.len())].matches('\n').count() + 1);
        RunDirError {
            file: path.to_path_buf(),
            line,
            field: None,
            msg: e.message().to_string(),
        }
    })
}

/// Read and validate run.toml.
pub fn read_run_toml(path: &Path) -> Result<RunToml, RunDirError> {
    let meta: RunToml = read_toml(path)?;
    let field_err = |field: &str, msg: String| RunDirError {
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

/// Read frames.csv.
pub fn read_frames(path: &Path) -> Result<Vec<FrameRow>, RunDirError> {
    let text = read_text(path)?;
    let lines = parse_csv(path, &text, &["frame", "t_s", "file"], 3)?;
    let mut out = Vec::with_capacity(lines.len());
    let parse = |l: &CsvLine| -> Result<FrameRow, RunDirError> {
        let frame: u64 = l.fields[0].parse().map_err(|_| {
            RunDirError::at(
                path,
                l.line,
                "frame",
                format!("{:?} is not a frame number", l.fields[0]),
            )
        })?;
        let t_s = num(path, l, 1, "t_s")?;
        let file = l.fields[2].to_string();
        if file.is_empty() {
            return Err(RunDirError::at(path, l.line, "file", "empty file name"));
        }
        Ok(FrameRow { frame, t_s, file })
    };
    for l in &lines {
        match parse(l) {
            Ok(v) => out.push(v),
            Err(e) => skip_if_torn(path, l, e)?,
        }
    }
    out.sort_by(|a, b| a.t_s.total_cmp(&b.t_s));
    Ok(out)
}

/// Read ranges.csv; sensors are 1..=`nsensors` (any positive number when 0).
pub fn read_ranges(path: &Path, nsensors: usize) -> Result<Vec<RangeRow>, RunDirError> {
    let text = read_text(path)?;
    let lines = parse_csv(path, &text, &["t_s", "sensor", "d_m"], 3)?;
    let mut out = Vec::with_capacity(lines.len());
    let parse = |l: &CsvLine| -> Result<RangeRow, RunDirError> {
        let t_s = num(path, l, 0, "t_s")?;
        let s = l.fields[1];
        let sensor: u8 = s.parse().map_err(|_| {
            RunDirError::at(
                path,
                l.line,
                "sensor",
                format!("{s:?} is not a sensor number"),
            )
        })?;
        if sensor == 0 || (nsensors > 0 && sensor as usize > nsensors) {
            return Err(RunDirError::at(
                path,
                l.line,
                "sensor",
                format!("unknown sensor {sensor} (run.toml [rig] has {nsensors}, numbered from 1)"),
            ));
        }
        let d_m = opt_num(path, l, 2, "d_m")?;
        if let Some(d) = d_m {
            if d < 0.0 {
                return Err(RunDirError::at(
                    path,
                    l.line,
                    "d_m",
                    format!("negative distance {d}"),
                ));
            }
        }
        let strength = opt_num(path, l, 3, "strength")?;
        Ok(RangeRow {
            t_s,
            sensor,
            d_m,
            strength,
        })
    };
    for l in &lines {
        match parse(l) {
            Ok(v) => out.push(v),
            Err(e) => skip_if_torn(path, l, e)?,
        }
    }
    out.sort_by(|a, b| a.t_s.total_cmp(&b.t_s));
    Ok(out)
}

/// Read truth.csv.
pub fn read_truth(path: &Path) -> Result<Vec<TruthRow>, RunDirError> {
    let text = read_text(path)?;
    let names = ["x_m", "y_m", "z_m", "qw", "qx", "qy", "qz"];
    let mut hdr = vec!["t_s"];
    hdr.extend_from_slice(&names);
    let lines = parse_csv(path, &text, &hdr, 8)?;
    let mut out = Vec::with_capacity(lines.len());
    let parse = |l: &CsvLine| -> Result<TruthRow, RunDirError> {
        let t_s = num(path, l, 0, "t_s")?;
        let pose = pose_from_fields(path, l, 1, &names)?;
        Ok(TruthRow { t_s, pose })
    };
    for l in &lines {
        match parse(l) {
            Ok(v) => out.push(v),
            Err(e) => skip_if_torn(path, l, e)?,
        }
    }
    out.sort_by(|a, b| a.t_s.total_cmp(&b.t_s));
    Ok(out)
}

/// Read poses.csv.
pub fn read_poses(path: &Path) -> Result<Vec<PoseRow>, RunDirError> {
    let text = read_text(path)?;
    let hdr: Vec<&str> = POSES_HEADER.split(',').collect();
    let lines = parse_csv(path, &text, &hdr, 4)?;
    let names = ["x_m", "y_m", "z_m", "qw", "qx", "qy", "qz"];
    let mut out = Vec::with_capacity(lines.len());
    let parse = |l: &CsvLine| -> Result<PoseRow, RunDirError> {
        let frame: u64 = l.fields[0].parse().map_err(|_| {
            RunDirError::at(
                path,
                l.line,
                "frame",
                format!("{:?} is not a frame number", l.fields[0]),
            )
        })?;
        let t_s = num(path, l, 1, "t_s")?;
        let method = l.fields[2].to_string();
        let valid = match l.fields[3] {
            "1" | "true" => true,
            "0" | "false" => false,
            v => {
                return Err(RunDirError::at(
                    path,
                    l.line,
                    "valid",
                    format!("{v:?} is not 0 or 1"),
                ))
            }
        };
        let pose = if l.fields.len() >= 11 && !l.fields[4].is_empty() {
            Some(pose_from_fields(path, l, 4, &names)?)
        } else {
            None
        };
        let mode = l
            .fields
            .get(11)
            .filter(|s| !s.is_empty())
            .map(|s| s.to_string());
        Ok(PoseRow {
            frame,
            t_s,
            method,
            valid,
            pose,
            mode,
        })
    };
    for l in &lines {
        match parse(l) {
            Ok(v) => out.push(v),
            Err(e) => skip_if_torn(path, l, e)?,
        }
    }
    Ok(out)
}

/// Load an 8-bit PNG (gray, gray+alpha, RGB or RGBA) as gray or RGB.
pub fn load_png(path: &Path) -> Result<Image, RunDirError> {
    let img = image::open(path)
        .map_err(|e| RunDirError::file(path, format!("cannot read image: {e}")))?;
    use image::DynamicImage as D;
    let (w, h) = (img.width(), img.height());
    let out = match img {
        D::ImageLuma8(g) => Image::from_raw(w, h, PixelFormat::Gray8, g.into_raw()),
        D::ImageRgb8(rgb) => Image::from_raw(w, h, PixelFormat::Rgb8, rgb.into_raw()),
        D::ImageLumaA8(_) => Image::from_raw(w, h, PixelFormat::Gray8, img.to_luma8().into_raw()),
        D::ImageRgba8(_) => Image::from_raw(w, h, PixelFormat::Rgb8, img.to_rgb8().into_raw()),
        other => {
            return Err(RunDirError::file(
                path,
                format!(
                    "unsupported pixel format {:?}: SPEC §5 frames are 8-bit RGB or gray",
                    other.color()
                ),
            ))
        }
    };
    out.map_err(|e| RunDirError::file(path, e.to_string()))
}

/// Save an image as PNG (YUYV is converted to RGB).
pub fn save_png(path: &Path, img: &Image) -> Result<(), RunDirError> {
    let res = match img.format {
        PixelFormat::Gray8 => image::save_buffer(
            path,
            &img.data,
            img.width,
            img.height,
            image::ExtendedColorType::L8,
        ),
        PixelFormat::Rgb8 => image::save_buffer(
            path,
            &img.data,
            img.width,
            img.height,
            image::ExtendedColorType::Rgb8,
        ),
        PixelFormat::Yuyv => {
            let rgb = img.to_rgb();
            image::save_buffer(
                path,
                &rgb.data,
                rgb.width,
                rgb.height,
                image::ExtendedColorType::Rgb8,
            )
        }
    };
    res.map_err(|e| RunDirError::file(path, format!("cannot write image: {e}")))
}

/// Format a pose as the seven CSV fields x,y,z,qw,qx,qy,qz.
pub fn pose_fields(p: &Pose) -> String {
    let t = p.translation.vector;
    let q = crhf_estimator::pose::quat_wxyz(p);
    format!(
        "{:.7},{:.7},{:.7},{:.8},{:.8},{:.8},{:.8}",
        t.x, t.y, t.z, q[0], q[1], q[2], q[3]
    )
}

/// An append-only CSV file, flushed on demand and on drop.
pub struct CsvAppender {
    path: PathBuf,
    out: BufWriter<File>,
}

impl CsvAppender {
    /// Create (truncate) the file and write its header.
    pub fn create(path: &Path, header: &str) -> Result<Self, RunDirError> {
        let f = File::create(path)
            .map_err(|e| RunDirError::file(path, format!("cannot create: {e}")))?;
        let mut s = Self {
            path: path.to_path_buf(),
            out: BufWriter::new(f),
        };
        s.line(header)?;
        Ok(s)
    }

    /// Append one line (a newline is added).
    pub fn line(&mut self, l: &str) -> Result<(), RunDirError> {
        writeln!(self.out, "{l}")
            .map_err(|e| RunDirError::file(&self.path, format!("write failed: {e}")))
    }

    /// Flush to the OS.
    pub fn flush(&mut self) -> Result<(), RunDirError> {
        self.out
            .flush()
            .map_err(|e| RunDirError::file(&self.path, format!("flush failed: {e}")))
    }
}

impl Drop for CsvAppender {
    fn drop(&mut self) {
        let _ = self.out.flush();
    }
}

/// Writes a run directory in the SPEC §5 layout.
pub struct RunDirWriter {
    /// Directory.
    pub path: PathBuf,
    frames: CsvAppender,
    ranges: Option<CsvAppender>,
    truth: Option<CsvAppender>,
}

impl RunDirWriter {
    /// Create the directory (and `frames/`), write run.toml and the CSV headers.
    pub fn create(
        path: &Path,
        meta: &RunToml,
        with_ranges: bool,
        with_truth: bool,
    ) -> Result<Self, RunDirError> {
        fs::create_dir_all(path.join("frames"))
            .map_err(|e| RunDirError::file(path, format!("cannot create directory: {e}")))?;
        let text = toml::to_string_pretty(meta)
            .map_err(|e| RunDirError::file(&path.join("run.toml"), e.to_string()))?;
        let rt = path.join("run.toml");
        fs::write(&rt, text).map_err(|e| RunDirError::file(&rt, format!("cannot write: {e}")))?;
        Ok(Self {
            path: path.to_path_buf(),
            frames: CsvAppender::create(&path.join("frames.csv"), FRAMES_HEADER)?,
            ranges: if with_ranges {
                Some(CsvAppender::create(
                    &path.join("ranges.csv"),
                    RANGES_HEADER,
                )?)
            } else {
                None
            },
            truth: if with_truth {
                Some(CsvAppender::create(&path.join("truth.csv"), TRUTH_HEADER)?)
            } else {
                None
            },
        })
    }

    /// Save a frame image and its frames.csv row.
    pub fn frame(&mut self, frame: u64, t_s: f64, img: &Image) -> Result<(), RunDirError> {
        let rel = format!("frames/{frame:06}.png");
        save_png(&self.path.join(&rel), img)?;
        self.frames.line(&format!("{frame},{t_s:.6},{rel}"))
    }

    /// Append a frames.csv row for an image already saved as `frames/{frame:06}.png`.
    pub fn frame_row(&mut self, frame: u64, t_s: f64) -> Result<(), RunDirError> {
        self.frames
            .line(&format!("{frame},{t_s:.6},frames/{frame:06}.png"))
    }

    /// Append a ranges.csv row.
    pub fn range(&mut self, r: &RangeRow) -> Result<(), RunDirError> {
        if let Some(w) = &mut self.ranges {
            let d = r.d_m.map(|d| format!("{d:.6}")).unwrap_or_default();
            let s = r.strength.map(|s| format!("{s:.0}")).unwrap_or_default();
            w.line(&format!("{:.6},{},{d},{s}", r.t_s, r.sensor))?;
        }
        Ok(())
    }

    /// Append a truth.csv row.
    pub fn truth(&mut self, t_s: f64, pose: &Pose) -> Result<(), RunDirError> {
        if let Some(w) = &mut self.truth {
            w.line(&format!("{t_s:.6},{}", pose_fields(pose)))?;
        }
        Ok(())
    }

    /// Flush every file.
    pub fn flush(&mut self) -> Result<(), RunDirError> {
        self.frames.flush()?;
        if let Some(w) = &mut self.ranges {
            w.flush()?;
        }
        if let Some(w) = &mut self.truth {
            w.flush()?;
        }
        Ok(())
    }
}

/// Writes poses.csv.
pub struct PosesWriter {
    out: CsvAppender,
    with_mode: bool,
}

impl PosesWriter {
    /// Create poses.csv; `with_mode` adds the trailing `mode` column.
    pub fn create(path: &Path, with_mode: bool) -> Result<Self, RunDirError> {
        let header = if with_mode {
            format!("{POSES_HEADER},mode")
        } else {
            POSES_HEADER.to_string()
        };
        Ok(Self {
            out: CsvAppender::create(path, &header)?,
            with_mode,
        })
    }

    /// Append one row.
    pub fn row(&mut self, r: &PoseRow) -> Result<(), RunDirError> {
        let pose = r
            .pose
            .as_ref()
            .map(pose_fields)
            .unwrap_or_else(|| ",,,,,,".to_string());
        let mut l = format!(
            "{},{:.6},{},{},{pose}",
            r.frame, r.t_s, r.method, r.valid as u8
        );
        if self.with_mode {
            l.push(',');
            l.push_str(r.mode.as_deref().unwrap_or(""));
        }
        self.out.line(&l)
    }

    /// Flush.
    pub fn flush(&mut self) -> Result<(), RunDirError> {
        self.out.flush()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn examples() -> PathBuf {
        PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../../tests/fixtures")
    }

    #[test]
    fn reads_the_independent_examples() {
        let ex = examples();
        if !ex.exists() {
            panic!("example runs not found at {}", ex.display());
        }
        let f = RunDir::open(&ex.join("flight")).unwrap();
        assert_eq!(f.meta.run.kind, RunKind::Flight);
        assert_eq!(f.frames.len(), 3);
        assert_eq!(f.meta.rig.as_ref().unwrap().sensors.len(), 4);
        assert_eq!(
            f.meta.rig.as_ref().unwrap().sensors[0].color.as_deref(),
            Some("blue")
        );
        assert!(f.ranges.len() > 12);
        assert!((f.ranges[0].d_m.unwrap() - 1.038).abs() < 1e-12);
        let tr = f.truth.as_ref().unwrap();
        assert!((tr[0].pose.translation.vector.z - 1.0412194).abs() < 1e-9);
        let img = f.load_frame(&f.frames[0]).unwrap();
        assert_eq!(
            (img.width, img.height, img.format),
            (512, 512, PixelFormat::Rgb8)
        );
        let c = RunDir::open(&ex.join("tof_calibration")).unwrap();
        assert_eq!(c.meta.run.kind, RunKind::TofCalibration);
        assert!(c.meta.camera.nominal().is_some());
    }

    fn tmp() -> tempfile::TempDir {
        tempfile::tempdir().unwrap()
    }

    #[test]
    fn bad_number_names_file_line_field() {
        let d = tmp();
        let p = d.path().join("ranges.csv");
        fs::write(
            &p,
            "t_s,sensor,d_m,strength\n0.0,1,1.0,100\n0.1,2,abc,100\n",
        )
        .unwrap();
        let e = read_ranges(&p, 4).unwrap_err();
        assert_eq!(e.line, Some(3));
        assert_eq!(e.field.as_deref(), Some("d_m"));
        assert!(e.to_string().contains("ranges.csv:3: field `d_m`"), "{e}");
    }

    #[test]
    fn unknown_sensor_is_an_error() {
        let d = tmp();
        let p = d.path().join("ranges.csv");
        fs::write(&p, "t_s,sensor,d_m,strength\n0.0,5,1.0,100\n").unwrap();
        let e = read_ranges(&p, 4).unwrap_err();
        assert_eq!(e.field.as_deref(), Some("sensor"));
    }

    #[test]
    fn empty_distance_is_no_reading_and_torn_last_line_is_skipped() {
        let d = tmp();
        let p = d.path().join("ranges.csv");
        fs::write(
            &p,
            "t_s,sensor,d_m,strength\n0.0,1,,0\n0.1,2,1.5,100\n0.2,3",
        )
        .unwrap();
        let r = read_ranges(&p, 4).unwrap();
        assert_eq!(r.len(), 2);
        assert_eq!(r[0].d_m, None);
        assert_eq!(r[1].d_m, Some(1.5));
    }

    #[test]
    fn a_cut_short_last_line_is_skipped_in_every_file_replay_reads_other_lines_stay_errors() {
        let d = tmp();
        // frames.csv: last line cut inside the file name's number field, i.e. "frames/0000".
        let p = d.path().join("frames.csv");
        fs::write(&p, "frame,t_s,file\n0,0.0,frames/000000.png\n1,0.0").unwrap();
        assert_eq!(read_frames(&p).unwrap().len(), 1);
        fs::write(&p, "frame,t_s,file\n0,0.0,frames/000000.png\n1,0.0x,f.png").unwrap();
        assert_eq!(read_frames(&p).unwrap().len(), 1, "unparsable torn line");
        // ranges.csv: a number cut to "1." and then "1.2e" parses or not: kept or skipped.
        let p = d.path().join("ranges.csv");
        fs::write(&p, "t_s,sensor,d_m,strength\n0.1,1,1.5,9\n0.2,1,1.2e").unwrap();
        assert_eq!(read_ranges(&p, 4).unwrap().len(), 1);
        // truth.csv and poses.csv alike.
        let p = d.path().join("truth.csv");
        fs::write(
            &p,
            "t_s,x_m,y_m,z_m,qw,qx,qy,qz\n0,0,0,1,1,0,0,0\n0.1,0,0,1,1,0,0,-",
        )
        .unwrap();
        assert_eq!(read_truth(&p).unwrap().len(), 1);
        let p = d.path().join("poses.csv");
        fs::write(
            &p,
            format!("{POSES_HEADER}\n0,0.0,crhf,1,0,0,1,1,0,0,0\n1,0.05,crhf,1,0,0,1,1,0,0,"),
        )
        .unwrap();
        assert_eq!(read_poses(&p).unwrap().len(), 1);
        // The same bad line with a newline after it is not a crash remnant: an error, named.
        fs::write(&p, format!("{POSES_HEADER}\n0,0.0,crhf,2,0,0,1,1,0,0,0\n")).unwrap();
        let e = read_poses(&p).unwrap_err().to_string();
        assert!(
            e.contains("poses.csv") && e.contains(":2") && e.contains("valid"),
            "{e}"
        );
        // A bad line that is not the last one is an error even without a final newline.
        let p = d.path().join("ranges.csv");
        fs::write(&p, "t_s,sensor,d_m,strength\n0.1,1,x,9\n0.2,1,1.5,9").unwrap();
        assert!(read_ranges(&p, 4).is_err());
    }

    #[test]
    fn a_truncated_last_frame_image_is_skipped_with_the_run_still_open() {
        let d = tmp();
        let run = d.path().join("run");
        let meta = RunToml {
            camera: CameraSection::from_model(&CameraModel::paper_default()),
            tag: None,
            rig: None,
            run: RunSection {
                kind: RunKind::CameraCalibration,
                chessboard: Some(ChessboardSection {
                    cols: 9,
                    rows: 6,
                    square_m: 0.025,
                }),
                description: None,
            },
            chessboard: None,
        };
        let mut w = RunDirWriter::create(&run, &meta, false, false).unwrap();
        let img = Image::new(8, 8, PixelFormat::Gray8);
        for k in 0..3 {
            w.frame(k, 0.05 * k as f64, &img).unwrap();
        }
        w.flush().unwrap();
        // The newest PNG cut in half, as a kill mid-write leaves it.
        let last = run.join("frames/000002.png");
        let bytes = fs::read(&last).unwrap();
        fs::write(&last, &bytes[..bytes.len() / 2]).unwrap();
        let r = RunDir::open(&run).unwrap();
        assert_eq!(r.frames.iter().map(|f| f.frame).collect::<Vec<_>>(), [0, 1]);
        for f in &r.frames {
            r.load_frame(f).unwrap();
        }
        // An unreadable image that is not the last one is still an error when loaded.
        fs::write(run.join("frames/000000.png"), b"not a png").unwrap();
        let r = RunDir::open(&run).unwrap();
        let e = r.load_frame(&r.frames[0]).unwrap_err().to_string();
        assert!(e.contains("000000.png"), "{e}");
    }

    #[test]
    fn wrong_header_is_an_error() {
        let d = tmp();
        let p = d.path().join("frames.csv");
        fs::write(&p, "frame,time,file\n").unwrap();
        assert!(read_frames(&p).unwrap_err().to_string().contains("header"));
    }

    #[test]
    fn missing_run_toml_is_an_error() {
        let d = tmp();
        let e = RunDir::open(d.path()).unwrap_err();
        assert!(e.file.ends_with("run.toml"));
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

    #[test]
    fn writer_round_trips_through_the_reader() {
        let d = tmp();
        let meta = RunToml {
            camera: CameraSection::from_model(&CameraModel::paper_default()),
            tag: Some(TagSection {
                family: "tag36h11".into(),
                id: 3,
                size_m: 0.2,
            }),
            rig: Some(RigSection {
                sensors: (0..4)
                    .map(|i| SensorSpec {
                        x: i as f64 * 0.1,
                        y: -0.1,
                        z: None,
                        dir: Some(DirSpec::Array([0.0, 0.0, 1.0])),
                        color: Some("red".into()),
                    })
                    .collect(),
            }),
            run: RunSection {
                kind: RunKind::Flight,
                chessboard: None,
                description: None,
            },
            chessboard: None,
        };
        let dir = d.path().join("run");
        {
            let mut w = RunDirWriter::create(&dir, &meta, true, true).unwrap();
            let img = Image::new(8, 6, PixelFormat::Gray8);
            w.frame(0, 0.0, &img).unwrap();
            w.range(&RangeRow {
                t_s: 0.01,
                sensor: 2,
                d_m: Some(1.25),
                strength: Some(900.0),
            })
            .unwrap();
            w.range(&RangeRow {
                t_s: 0.02,
                sensor: 3,
                d_m: None,
                strength: None,
            })
            .unwrap();
            let pose =
                crhf_estimator::pose::pose_from_parts([0.1, -0.2, 1.3], [0.99, 0.05, 0.0, 0.1]);
            w.truth(0.0, &pose).unwrap();
        }
        let r = RunDir::open(&dir).unwrap();
        assert_eq!(r.meta, meta);
        assert_eq!(r.frames[0].file, "frames/000000.png");
        assert_eq!(r.ranges[1].d_m, None);
        assert_eq!(r.ranges[0].d_m, Some(1.25));
        let img = r.load_frame(&r.frames[0]).unwrap();
        assert_eq!(img.width, 8);
        assert!((r.truth.unwrap()[0].pose.translation.vector.y + 0.2).abs() < 1e-7);
    }
}
