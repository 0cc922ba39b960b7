//! The Stewart platform as math: geometry, inverse/forward kinematics, safety limits, motion profiles and their dry-run check. No I/O.

pub mod error;
pub mod motion;
pub mod stewart;

pub use error::{Error, ErrorKind, KindedError};
