//! The `crhf` binary's library half: clap arguments, logging, dispatch and the `crhf sim`
//! command; the work itself lives in the `bench/` crates below (docs/architecture.md).

pub mod benchmarks;
pub mod logging;
pub mod profile_cmd;
pub mod sim;

use crhf_devices::exit;

/// Map an error chain to a process exit code.
pub fn exit_code_for(e: &anyhow::Error) -> u8 {
    for cause in e.chain() {
        if cause
            .downcast_ref::<crhf_calibration::validate::ValidationFailed>()
            .is_some()
        {
            return exit::VALIDATION_FAILED;
        }
        if cause
            .downcast_ref::<crhf_runs::rundir::RunDirError>()
            .is_some()
        {
            return exit::DATA_ERR;
        }
        if let Some(code) = crhf_devices::exit_code_for_cause(cause) {
            return code;
        }
    }
    exit::FAILURE
}
