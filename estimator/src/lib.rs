//! CRHF estimator: pure math and vision, no I/O (docs/architecture.md).
//! Camera model, pad segmentation, ToF tables, PCHIP, plane, back-projection, Kabsch, Kalman, AprilTag, ATDA.
#![deny(missing_docs)]

pub mod align;
pub mod apriltag;
pub mod beam;
pub mod calib_lag;
pub mod camera;
pub mod chessboard;
pub mod crhf;
pub mod footprint;
pub mod frame;
pub mod fusion;
pub mod hull;
pub mod image;
pub mod ippe;
pub mod joint;
pub mod kabsch;
pub mod kalman;
pub mod lens_corners;
pub mod lm;
pub mod pad;
pub mod pchip;
pub mod plane;
pub mod pose;
pub mod pose_filter;
pub mod predictor;
pub mod range_filter;
pub mod roi;
pub mod segment;
pub mod time_offset;
pub mod tof;
pub mod zhang;

pub use camera::CameraModel;
pub use image::{Image, PixelFormat};
pub use pose::Pose;
