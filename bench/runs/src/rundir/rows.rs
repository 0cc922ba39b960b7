//! The CSV files of a run directory (frames, ranges, truth, poses): their rows, headers and
//! readers. Every error names the file, line and column; a last line torn by a crash is skipped.

use super::{read_text, RunDirError};
use crhf_estimator::Pose;
use crhf_platform::ErrorKind;
use std::path::Path;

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
/// Column header of poses.csv (docs/daemon.md, Recording; `mode` may trail).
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

/// Parse a simple CSV file (no quoting; run-directory files have none): check the header, yield lines.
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
            kind: ErrorKind::BadInput,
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
                kind: ErrorKind::BadInput,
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

#[cfg(test)]
mod tests {
    use super::*;
    use std::fs;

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
    fn wrong_header_is_an_error() {
        let d = tmp();
        let p = d.path().join("frames.csv");
        fs::write(&p, "frame,time,file\n").unwrap();
        assert!(read_frames(&p).unwrap_err().to_string().contains("header"));
    }
}
