//! mavlink.csv (docs/run-directory.md): what the daemon put on the wire per frame. Read for the
//! MCAP export (`/mavlink/landing_target`) and the report's latency and sent-target figures;
//! errors name the file, line and column.

use crate::rundir::{read_text, RunDirError};
use std::path::Path;

/// Columns of mavlink.csv, in order.
pub const COLUMNS: [&str; 12] = [
    "t_capture_s",
    "t_sent_s",
    "frame",
    "degradation",
    "x_m",
    "y_m",
    "z_m",
    "qw",
    "qx",
    "qy",
    "qz",
    "range_m",
];

/// One row of mavlink.csv.
#[derive(Debug, Clone, PartialEq)]
pub struct TargetRow {
    /// Capture time of the frame (s).
    pub t_capture_s: f64,
    /// Time it went on the wire (s).
    pub t_sent_s: f64,
    /// Frame number.
    pub frame: u64,
    /// Degradation name (`nominal`, `coasting`, …).
    pub degradation: String,
    /// x, y, z (m), qw, qx, qy, qz in the camera frame.
    pub pose: [f64; 7],
    /// Range to the deck (m), when sent.
    pub range_m: Option<f64>,
}

impl TargetRow {
    /// The row as a JSON object keyed by column name (range_m null when empty).
    pub fn json(&self) -> serde_json::Value {
        let mut m = serde_json::Map::new();
        m.insert("t_capture_s".into(), self.t_capture_s.into());
        m.insert("t_sent_s".into(), self.t_sent_s.into());
        m.insert("frame".into(), self.frame.into());
        m.insert("degradation".into(), self.degradation.clone().into());
        for (k, v) in COLUMNS[4..11].iter().zip(self.pose) {
            m.insert((*k).into(), v.into());
        }
        m.insert("range_m".into(), self.range_m.into());
        serde_json::Value::Object(m)
    }
}

/// Read mavlink.csv; a torn last line (no newline: a crash mid-write) is skipped.
pub fn read_mavlink(path: &Path) -> Result<Vec<TargetRow>, RunDirError> {
    let text = read_text(path)?;
    let mut lines = text.split('\n').enumerate();
    let header = COLUMNS.join(",");
    match lines.next() {
        Some((_, h)) if h.trim_end_matches('\r') == header => {}
        Some((_, h)) => {
            return Err(RunDirError::at(
                path,
                1,
                "header",
                format!("header is {h:?}, expected {header:?}"),
            ))
        }
        None => return Err(RunDirError::file(path, "empty file: no header line")),
    }
    let ends_with_newline = text.ends_with('\n');
    let n_lines = text.split('\n').count();
    let mut out = Vec::new();
    for (i, l) in lines {
        let l = l.trim_end_matches('\r');
        if l.trim().is_empty() {
            continue;
        }
        let line = i + 1;
        let torn = i + 1 == n_lines && !ends_with_newline;
        match parse(path, line, l) {
            Ok(r) => out.push(r),
            Err(e) if torn => tracing::warn!("{e}: torn last line skipped"),
            Err(e) => return Err(e),
        }
    }
    Ok(out)
}

/// One mavlink.csv data line, as the recorder is handed it.
pub fn parse_line(l: &str) -> Result<TargetRow, RunDirError> {
    parse(Path::new("mavlink.csv"), 0, l)
}

fn parse(path: &Path, line: usize, l: &str) -> Result<TargetRow, RunDirError> {
    let f: Vec<&str> = l.split(',').map(str::trim).collect();
    if f.len() < COLUMNS.len() {
        return Err(RunDirError::at(
            path,
            line,
            COLUMNS[f.len().min(COLUMNS.len() - 1)],
            format!("{} fields, expected {}", f.len(), COLUMNS.len()),
        ));
    }
    let num = |k: usize| -> Result<f64, RunDirError> {
        f[k].parse::<f64>()
            .ok()
            .filter(|v| v.is_finite())
            .ok_or_else(|| {
                RunDirError::at(
                    path,
                    line,
                    COLUMNS[k],
                    format!("{:?} is not a number", f[k]),
                )
            })
    };
    let frame = f[2].parse::<u64>().map_err(|_| {
        RunDirError::at(
            path,
            line,
            "frame",
            format!("{:?} is not a frame number", f[2]),
        )
    })?;
    let mut pose = [0.0; 7];
    for (k, p) in pose.iter_mut().enumerate() {
        *p = num(4 + k)?;
    }
    Ok(TargetRow {
        t_capture_s: num(0)?,
        t_sent_s: num(1)?,
        frame,
        degradation: f[3].to_string(),
        pose,
        range_m: if f[11].is_empty() {
            None
        } else {
            Some(num(11)?)
        },
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn reads_rows_and_names_the_bad_field() {
        let d = tempfile::tempdir().unwrap();
        let p = d.path().join("mavlink.csv");
        let h = COLUMNS.join(",");
        std::fs::write(
            &p,
            format!("{h}\n0.05,0.062,1,nominal,0.1,0.2,1.5,1,0,0,0,1.52\n0.10,0.111,2,coasting,0.1,0.2,1.5,1,0,0,0,\n"),
        )
        .unwrap();
        let r = read_mavlink(&p).unwrap();
        assert_eq!(r.len(), 2);
        assert_eq!(r[0].range_m, Some(1.52));
        assert_eq!(r[1].degradation, "coasting");
        assert_eq!(r[1].range_m, None);
        assert_eq!(r[0].json()["z_m"], 1.5);
        std::fs::write(&p, format!("{h}\n0.05,x,1,nominal,0.1,0.2,1.5,1,0,0,0,\n")).unwrap();
        let e = read_mavlink(&p).unwrap_err().to_string();
        assert!(e.contains(":2") && e.contains("t_sent_s"), "{e}");
    }
}
