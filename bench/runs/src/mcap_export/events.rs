//! events.csv (docs/run-directory.md): the daemon's health events — what degraded, was lost,
//! went invalid or recovered, and when — written when a recording closes; `/log` in the MCAP.

use super::channels::LogLevel;
use crate::rundir::{read_text, RunDirError};
use std::path::Path;

/// Header of events.csv.
pub const EVENTS_HEADER: &str = "t_s,source,kind,detail";

/// One health event.
#[derive(Debug, Clone, PartialEq)]
pub struct EventRow {
    /// Run time (s).
    pub t_s: f64,
    /// `tof1`…, `camera`, `platform`, `output`.
    pub source: String,
    /// `degraded`, `lost`, `invalid` or `recovered`.
    pub kind: String,
    /// What happened.
    pub detail: String,
}

impl EventRow {
    /// Its `/log` level: recovered is information, degraded a warning, lost or invalid an error.
    pub fn level(&self) -> LogLevel {
        match self.kind.as_str() {
            "recovered" => LogLevel::Info,
            "degraded" => LogLevel::Warning,
            _ => LogLevel::Error,
        }
    }
}

/// Read events.csv; the detail column may hold commas (it is the last one).
pub fn read_events(path: &Path) -> Result<Vec<EventRow>, RunDirError> {
    let text = read_text(path)?;
    let mut lines = text.lines().enumerate();
    match lines.next() {
        Some((_, h)) if h.trim_end() == EVENTS_HEADER => {}
        _ => {
            return Err(RunDirError::at(
                path,
                1,
                "header",
                format!("expected {EVENTS_HEADER:?}"),
            ))
        }
    }
    let mut out = Vec::new();
    for (i, l) in lines {
        if l.trim().is_empty() {
            continue;
        }
        let f: Vec<&str> = l.splitn(4, ',').collect();
        if f.len() < 4 {
            return Err(RunDirError::at(
                path,
                i + 1,
                "detail",
                format!("{} fields, expected 4", f.len()),
            ));
        }
        let t_s = f[0]
            .trim()
            .parse::<f64>()
            .ok()
            .filter(|t| t.is_finite())
            .ok_or_else(|| {
                RunDirError::at(path, i + 1, "t_s", format!("{:?} is not a number", f[0]))
            })?;
        out.push(EventRow {
            t_s,
            source: f[1].trim().into(),
            kind: f[2].trim().into(),
            detail: f[3].trim().into(),
        });
    }
    Ok(out)
}
