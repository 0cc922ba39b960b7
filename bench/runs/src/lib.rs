//! Recorded runs: the run-directory format, calibration and camera files (OpenCV/ROS/Kalibr), synthetic runs, replay, reports and figures.

pub mod calib;
pub mod camera_file;
pub mod mcap_export;
pub mod profile_plot;
pub mod progress;
pub mod replay;
pub mod report;
pub mod report_calib;
pub mod report_plots;
pub mod rundir;
pub mod synth;
pub mod synth_camera;
