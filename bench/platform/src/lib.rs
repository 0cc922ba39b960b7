//! The Stewart platform as math: geometry, inverse/forward kinematics, safety limits, motion profiles and their dry-run check. No I/O.

pub mod motion;
pub mod stewart;
