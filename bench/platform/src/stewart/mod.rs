//! Stewart platform: geometry from config, inverse and forward kinematics, whole-pose safety checks.
//! No paper equations (bench hardware): leg = |p + R·pᵢ − bᵢ|, FK by Newton from the last pose (docs/stewart-protocol.md).

pub mod geometry;
pub mod kinematics;
pub mod pose;
pub mod safety;

pub use geometry::{Actuator, GeometryError, JointRing, StewartConfig};
pub use kinematics::{FkError, FkSolution, LegSolution, Stewart};
pub use pose::{Axis, PlatformPose, Pose6};
pub use safety::{MotionLimits, SafetyGuard, Violation};
