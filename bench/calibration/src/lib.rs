//! Camera and ToF calibration workflows, offline and live, and `crhf validate`.

pub mod calibrate_camera;
pub mod calibrate_camera_live;
pub mod calibrate_tof;
pub mod calibrate_tof_live;
pub mod validate;

use crhf_runs::rundir::{read_toml, RunDirError};
use serde::Deserialize;
use std::path::Path;

/// The bench.toml sections this crate owns; the daemon's config accepts them beside its own.
pub const SECTIONS: &[&str] = &["validate", "calibrate_tof"];

/// This crate's sections of a bench.toml (the daemon's own are read by `DaemonConfig`).
#[derive(Debug, Clone, Default, Deserialize)]
pub struct BenchSections {
    /// `crhf validate` tolerances (docs/calibration.md §4).
    #[serde(default)]
    pub validate: Option<validate::ValidateConfig>,
    /// The guided live ToF calibration (`crhf calibrate tof --live`).
    #[serde(default)]
    pub calibrate_tof: calibrate_tof_live::LiveCalibConfig,
}

impl BenchSections {
    /// Read and check this crate's sections of `path`; errors name the file, line and key.
    pub fn load(path: &Path) -> Result<Self, RunDirError> {
        let s: BenchSections = read_toml(path)?;
        if let Some(v) = &s.validate {
            v.check().map_err(|(k, m)| RunDirError {
                kind: crhf_platform::ErrorKind::BadInput,
                file: path.to_path_buf(),
                line: None,
                field: Some(format!("validate.{k}")),
                msg: m,
            })?;
        }
        s.calibrate_tof.validate(path)?;
        Ok(s)
    }
}

/// Load the daemon's config and this crate's sections of the same bench.toml.
pub fn load_bench_toml(
    path: &Path,
) -> Result<(crhf_daemon::config::DaemonConfig, BenchSections), RunDirError> {
    let daemon = crhf_daemon::config::DaemonConfig::load_beside(path, SECTIONS)?;
    let own = BenchSections::load(path)?;
    Ok((daemon, own))
}
