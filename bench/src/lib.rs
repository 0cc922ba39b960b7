//! The `crhf` bench: devices, daemon, calibration runs, recording, replay and reports (SPEC §2).
//! Estimator math lives in `crhf-estimator`; this crate only wires it to files and devices.

pub mod bench_accuracy;
pub mod bench_faults;
pub mod bench_soak;
pub mod bench_throughput;
pub mod benchmarks;
pub mod calib;
pub mod calibrate_camera;
pub mod calibrate_camera_live;
pub mod calibrate_tof;
pub mod calibrate_tof_live;
pub mod camera;
pub mod camera_file;
pub mod daemon;
pub mod logging;
pub mod predictability;
pub mod probe;
pub mod profile_cmd;
pub mod progress;
pub mod replay;
pub mod replay_stream;
pub mod report;
pub mod report_calib;
pub mod report_plots;
pub mod rundir;
pub mod sim;
pub mod synth;
pub mod synth_camera;
pub mod target_stream;
pub mod validate;

/// Exit codes that mean something (sysexits.h where one fits).
pub mod exit {
    /// Bad input data: a malformed run directory, config or profile.
    pub const DATA_ERR: u8 = 65;
    /// A device could not be opened or stopped answering.
    pub const UNAVAILABLE: u8 = 69;
    /// Any other failure.
    pub const FAILURE: u8 = 1;
    /// `crhf validate` ran and the calibration FAILED its tolerances (an axis or coverage).
    pub const VALIDATION_FAILED: u8 = 3;
}

/// Map an error chain to a process exit code.
pub fn exit_code_for(e: &anyhow::Error) -> u8 {
    for cause in e.chain() {
        if cause.downcast_ref::<validate::ValidationFailed>().is_some() {
            return exit::VALIDATION_FAILED;
        }
        if cause.downcast_ref::<rundir::RunDirError>().is_some() {
            return exit::DATA_ERR;
        }
        if let Some(code) = devices::exit_code_for_cause(cause) {
            return code;
        }
    }
    exit::FAILURE
}
pub mod devices;
pub mod motion;
pub mod stewart;
