//! Simulated bench devices and the scene renderer, driven by one world state (docs/architecture.md).
//! Mocks speak the real wire protocols over PTYs and UDP.

pub mod autopilot_mock;
pub mod chessboard;
pub mod clutter;
pub mod device_state;
pub mod movable_rig;
pub mod pty;
pub mod range_model;
pub mod render;
pub mod scene;
pub mod stewart_mock;
pub mod tof_mock;
pub mod world;
