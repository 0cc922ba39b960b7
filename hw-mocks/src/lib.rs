//! Simulated bench devices and the scene renderer, driven by one world state (SPEC §6).
//! Mocks speak the real wire protocols over PTYs and UDP.

pub mod autopilot_mock;
pub mod chessboard;
pub mod mock_world;
pub mod movable_rig;
pub mod pty;
pub mod render;
pub mod scene;
pub mod stewart_mock;
pub mod tof_mock;
pub mod tof_sim;
pub mod world;
