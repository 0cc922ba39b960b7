//! Exit codes that mean something (sysexits.h where one fits).

/// Bad input data: a malformed run directory, config or profile.
pub const DATA_ERR: u8 = 65;
/// A device could not be opened or stopped answering.
pub const UNAVAILABLE: u8 = 69;
/// Any other failure.
pub const FAILURE: u8 = 1;
/// `crhf validate` ran and the calibration FAILED its tolerances (an axis or coverage).
pub const VALIDATION_FAILED: u8 = 3;
