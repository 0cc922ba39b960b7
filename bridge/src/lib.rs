//! MAVLink bridge: LANDING_TARGET, HEARTBEAT, TIMESYNC out; vehicle state in (docs/mavlink.md).
//! Frame chain camera → body FRD → local NED; transports by address.
pub mod address;
pub mod config;
pub mod core;
pub mod frames;
pub mod link;
pub mod profile;
pub mod router;
pub mod runner;
pub mod signing;
pub mod timesync;
pub mod tlog;
pub mod vehicle;

pub use crate::config::{BridgeConfig, Degradation, MountConfig, Profile};
pub use crate::core::{BridgeCore, BridgeStats, Outgoing, Suppressed};
pub use crate::profile::TargetEstimate;
pub use crate::runner::{Bridge, BridgeError, SubmitOutcome};
pub use crate::signing::{KeyError, Signer};
/// The `mavlink` crate as the bridge uses it (features pinned in the workspace).
pub use mavlink;
/// The generated MAVLink dialect the bridge speaks (development ⊃ common).
pub use mavlink::dialects::development as dialect;
