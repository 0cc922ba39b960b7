//! Writing a run directory: run.toml, then append-only CSV files flushed as they grow.

use super::{save_png, PoseRow, RangeRow, RunDirError, RunToml};
use super::{FRAMES_HEADER, POSES_HEADER, RANGES_HEADER, TRUTH_HEADER};
use crhf_estimator::{Image, Pose};
use std::fs::{self, File};
use std::io::{BufWriter, Write};
use std::path::{Path, PathBuf};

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

/// Writes a run directory in the layout of docs/daemon.md ("Recording").
pub struct RunDirWriter {
    /// Directory.
    pub path: PathBuf,
    frames: CsvAppender,
    ranges: Option<CsvAppender>,
    truth: Option<CsvAppender>,
}

/// Make `path` ready to become a new run directory. A directory with anything in it is refused
/// (bad input, naming it): new frames written over an old run would be scored with its
/// leftovers. With `force` it is emptied first — only when it is a run directory (it has a
/// run.toml), so `--force` never deletes a folder that is not a run.
pub fn prepare_run_dir(path: &Path, force: bool) -> Result<(), RunDirError> {
    let mut entries = match fs::read_dir(path) {
        Ok(e) => e,
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => return Ok(()),
        Err(e) => {
            if path.exists() && !path.is_dir() {
                return Err(RunDirError::file(
                    path,
                    "exists and is not a directory: cannot write a run directory here",
                ));
            }
            return Err(RunDirError::file(path, format!("cannot read: {e}")));
        }
    };
    if entries.next().is_none() {
        return Ok(());
    }
    if !force {
        return Err(RunDirError::file(
            path,
            "is not empty: refusing to write a run over what is there (choose a new \
             directory, or pass --force to empty this one first)",
        ));
    }
    if !path.join("run.toml").is_file() {
        return Err(RunDirError::file(
            path,
            "is not empty and has no run.toml: --force empties only run directories",
        ));
    }
    for e in fs::read_dir(path).map_err(|e| RunDirError::file(path, format!("cannot read: {e}")))? {
        let p = e
            .map_err(|e| RunDirError::file(path, format!("cannot read: {e}")))?
            .path();
        let r = if p.is_dir() && !p.is_symlink() {
            fs::remove_dir_all(&p)
        } else {
            fs::remove_file(&p)
        };
        r.map_err(|e| RunDirError::file(&p, format!("cannot remove (--force): {e}")))?;
    }
    tracing::info!("{}: emptied (--force)", path.display());
    Ok(())
}

impl RunDirWriter {
    /// Create the directory (and `frames/`), write run.toml and the CSV headers. A directory
    /// that is not empty is refused ([`prepare_run_dir`]; `--force` empties it before).
    pub fn create(
        path: &Path,
        meta: &RunToml,
        with_ranges: bool,
        with_truth: bool,
    ) -> Result<Self, RunDirError> {
        prepare_run_dir(path, false)?;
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
    use crate::rundir::*;
    use crhf_estimator::{CameraModel, PixelFormat};

    fn tmp() -> tempfile::TempDir {
        tempfile::tempdir().unwrap()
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
                extra: Vec::new(),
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
