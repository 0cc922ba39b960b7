//! What a failure means, once for every bench crate: an [`ErrorKind`] and the process exit code it
//! gives (README's exit-code table; sysexits.h where one fits), and this crate's one error type.
//!
//! Every bench crate has one public error type that implements [`KindedError`]; the `crhf` binary
//! walks an error chain and asks each cause it knows for its kind (`crhf_cli::exit_code_for`).

use crate::motion::{ProfileError, ProfileViolation};
use crate::stewart::{FkError, GeometryError};

/// Exit code: bad input data (a malformed run directory, config or profile; EX_DATAERR).
pub const DATA_ERR: u8 = 65;
/// Exit code: a device could not be opened or stopped answering (EX_UNAVAILABLE).
pub const UNAVAILABLE: u8 = 69;
/// Exit code: any other failure.
pub const FAILURE: u8 = 1;
/// Exit code: `crhf validate` ran and the calibration FAILED its tolerances (an axis or coverage).
pub const VALIDATION_FAILED: u8 = 3;

/// What kind of failure an error is, as far as the caller (and the exit code) is concerned.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum ErrorKind {
    /// The input data is malformed: the message names the file, line and field.
    BadInput,
    /// A device could not be opened or stopped answering.
    Unavailable,
    /// `crhf validate` ran and the calibration failed its tolerances.
    ValidationFailed,
    /// Anything else.
    Other,
}

impl ErrorKind {
    /// The process exit code for this kind.
    pub fn exit_code(self) -> u8 {
        match self {
            ErrorKind::BadInput => DATA_ERR,
            ErrorKind::Unavailable => UNAVAILABLE,
            ErrorKind::ValidationFailed => VALIDATION_FAILED,
            ErrorKind::Other => FAILURE,
        }
    }
}

/// An error that knows its [`ErrorKind`]: each bench crate's one public error type.
pub trait KindedError: std::error::Error {
    /// What kind of failure this is.
    fn error_kind(&self) -> ErrorKind;
}

/// This crate's error: a bad profile or platform file, a profile that breaks the platform's
/// limits, or forward kinematics that found no pose.
#[derive(Debug, thiserror::Error)]
pub enum Error {
    /// A profile file that cannot be read or parsed.
    #[error(transparent)]
    Profile(#[from] ProfileError),
    /// A profile that leaves the platform's limits (the dry-run check).
    #[error(transparent)]
    Violation(#[from] ProfileViolation),
    /// A platform geometry that cannot be read or is unusable.
    #[error(transparent)]
    Geometry(#[from] GeometryError),
    /// Forward kinematics found no pose for the measured legs.
    #[error(transparent)]
    Kinematics(#[from] FkError),
}

impl KindedError for Error {
    fn error_kind(&self) -> ErrorKind {
        match self {
            Error::Profile(_) | Error::Violation(_) | Error::Geometry(_) => ErrorKind::BadInput,
            // Measured legs, not input: nothing the user can fix in a file.
            Error::Kinematics(_) => ErrorKind::Other,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn kinds_give_the_readme_exit_codes() {
        assert_eq!(ErrorKind::BadInput.exit_code(), 65);
        assert_eq!(ErrorKind::Unavailable.exit_code(), 69);
        assert_eq!(ErrorKind::ValidationFailed.exit_code(), 3);
        assert_eq!(ErrorKind::Other.exit_code(), 1);
    }

    #[test]
    fn profile_and_geometry_errors_are_bad_input_and_read_as_before() {
        let e = crate::motion::Profile::from_toml("name = 1", std::path::Path::new("."), "p.toml")
            .unwrap_err();
        assert_eq!(e.error_kind(), ErrorKind::BadInput);
        assert!(e.to_string().starts_with("p.toml: "), "{e}");
        let e = crate::stewart::StewartConfig::load(std::path::Path::new("/no/such/platform.toml"))
            .unwrap_err();
        assert_eq!(e.error_kind(), ErrorKind::BadInput);
        assert!(e.to_string().starts_with("/no/such/platform.toml: "), "{e}");
        let fk = Error::from(FkError::Singular { iterations: 3 });
        assert_eq!(fk.error_kind(), ErrorKind::Other);
    }
}
