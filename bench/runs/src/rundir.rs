//! Run directories (the layout docs/daemon.md's "Recording" describes): `run.toml`, `frames.csv` +
//! `frames/`, `ranges.csv`, `truth.csv`, `poses.csv`. Readers name the file, line and field at
//! fault; writers append and flush so nothing recorded is lost.
//!
//! [`schema`] is run.toml, [`rows`] the CSV files and their readers, [`writers`] the appending
//! writers; everything is re-exported here, so `rundir::X` names it wherever it lives.

pub mod rows;
pub mod schema;
pub mod writers;

pub use rows::{
    read_frames, read_poses, read_ranges, read_truth, FrameRow, PoseRow, RangeRow, TruthRow,
    FRAMES_HEADER, POSES_HEADER, RANGES_HEADER, TRUTH_HEADER,
};
pub use schema::{
    read_run_toml, validate_tag, CameraSection, ChessboardSection, DirSpec, RigSection, RunKind,
    RunSection, RunToml, SensorSpec, TagSection, MAX_RIG_OFFSET_M,
};
pub use writers::{pose_fields, prepare_run_dir, CsvAppender, PosesWriter, RunDirWriter};

use crhf_estimator::{Image, PixelFormat};
use crhf_platform::{ErrorKind, KindedError};
use std::fmt;
use std::fs;
use std::path::{Path, PathBuf};

/// An error in a file this crate reads or writes (a run directory, calib.toml, a camera file, a
/// config read through [`read_toml`]), naming the file and, where known, the line and field: the
/// crate's one error type, its [`ErrorKind`] giving the exit code.
#[derive(Debug, thiserror::Error)]
pub struct RunDirError {
    /// What kind of failure (bad input for everything but camera files, see `camera_file`).
    pub kind: ErrorKind,
    /// File at fault.
    pub file: PathBuf,
    /// 1-based line, when the fault is in a line.
    pub line: Option<usize>,
    /// Field (column or key) at fault.
    pub field: Option<String>,
    /// What is wrong.
    pub msg: String,
}

impl KindedError for RunDirError {
    fn error_kind(&self) -> ErrorKind {
        self.kind
    }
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
            kind: ErrorKind::BadInput,
            file: file.to_path_buf(),
            line: None,
            field: None,
            msg: msg.into(),
        }
    }
    /// Error about a command-line flag (reported as the field of "command line", bad input).
    pub fn flag(flag: &str, msg: impl Into<String>) -> Self {
        Self {
            kind: ErrorKind::BadInput,
            file: PathBuf::from("command line"),
            line: None,
            field: Some(flag.to_string()),
            msg: msg.into(),
        }
    }
    /// Error about one field of one line.
    pub fn at(file: &Path, line: usize, field: &str, msg: impl Into<String>) -> Self {
        Self {
            kind: ErrorKind::BadInput,
            file: file.to_path_buf(),
            line: Some(line),
            field: Some(field.to_string()),
            msg: msg.into(),
        }
    }
}

/// Read a text file; an error names the file.
pub fn read_text(path: &Path) -> Result<String, RunDirError> {
    fs::read_to_string(path).map_err(|e| RunDirError::file(path, format!("cannot read: {e}")))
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
    /// Each of `n` sensors' readings with a distance, `(t_s, d_m)` in time order (index 0 =
    /// sensor 1; rows of other sensors left out).
    pub fn readings_by_sensor(&self, n: usize) -> Vec<Vec<(f64, f64)>> {
        let mut out = vec![Vec::new(); n];
        for r in &self.ranges {
            if let (Some(s), Some(d)) = (
                (r.sensor as usize)
                    .checked_sub(1)
                    .and_then(|i| out.get_mut(i)),
                r.d_m,
            ) {
                s.push((r.t_s, d));
            }
        }
        for s in &mut out {
            s.sort_by(|a, b| a.0.total_cmp(&b.0));
        }
        out
    }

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
                kind: ErrorKind::BadInput,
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
    parse_toml(path, &read_text(path)?)
}

/// Write `value` to `path` as TOML (the estimator.toml a run replays with, …).
pub fn write_toml<T: serde::Serialize>(path: &Path, value: &T) -> anyhow::Result<()> {
    use anyhow::Context;
    let text = toml::to_string_pretty(value).with_context(|| format!("{}", path.display()))?;
    std::fs::write(path, text).with_context(|| format!("writing {}", path.display()))
}

/// Parse `text`, already read from `path`, into `T`; errors name the file and line.
pub fn parse_toml<T: serde::de::DeserializeOwned>(
    path: &Path,
    text: &str,
) -> Result<T, RunDirError> {
    toml::from_str(text).map_err(|e| {
        let line = e
            .span()
            .map(|s| text[..s.start.min(text.len())].matches('\n').count() + 1);
        RunDirError {
            kind: ErrorKind::BadInput,
            file: path.to_path_buf(),
            line,
            field: None,
            msg: e.message().to_string(),
        }
    })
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
                "unsupported pixel format {:?}: docs/run-directory.md frames are 8-bit RGB or gray",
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

#[cfg(test)]
mod tests {
    use super::*;
    use crhf_estimator::CameraModel;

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
    fn missing_run_toml_is_an_error() {
        let d = tmp();
        let e = RunDir::open(d.path()).unwrap_err();
        assert!(e.file.ends_with("run.toml"));
    }
}
