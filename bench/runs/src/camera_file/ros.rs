//! ROS `camera_info` YAML, as ROS's `camera_calibration` package writes it (`ost.yaml`) and
//! `camera_info_manager` reads it: image size, camera name, K, `plumb_bob` D = [k1, k2, p1, p2, k3]
//! (OpenCV's order, docs/conventions.md), R = I and P = [K | 0] for a monocular camera. Imported
//! by the OpenCV/ROS reader beside it (`crhf calibrate camera --import camera_info.yaml`).

use super::validate;
use crate::rundir::RunDirError;
use crhf_estimator::CameraModel;
use std::fmt::Write as _;
use std::path::Path;

/// Where `crhf calibrate camera` puts the ROS file beside camera.toml `out`: `camera_info.yaml`
/// for `camera.toml`, `<stem>_camera_info.yaml` otherwise.
pub fn camera_info_path(out: &Path) -> std::path::PathBuf {
    let stem = out.file_stem().and_then(|s| s.to_str()).unwrap_or("camera");
    if stem == "camera" {
        out.with_file_name("camera_info.yaml")
    } else {
        out.with_file_name(format!("{stem}_camera_info.yaml"))
    }
}

/// Write `camera` as a ROS camera_info YAML named `camera_name`.
pub fn write_ros_camera_info(
    path: &Path,
    camera: &CameraModel,
    camera_name: &str,
) -> Result<(), RunDirError> {
    validate(path, camera)?;
    let f = |v: f64| format!("{v:?}");
    let list = |v: &[f64]| v.iter().map(|x| f(*x)).collect::<Vec<_>>().join(", ");
    let k = [
        camera.fx, 0.0, camera.cx, 0.0, camera.fy, camera.cy, 0.0, 0.0, 1.0,
    ];
    let r = [1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0];
    let p = [
        camera.fx, 0.0, camera.cx, 0.0, 0.0, camera.fy, camera.cy, 0.0, 0.0, 0.0, 1.0, 0.0,
    ];
    let mut s = String::new();
    let _ = writeln!(s, "image_width: {}", camera.width);
    let _ = writeln!(s, "image_height: {}", camera.height);
    let _ = writeln!(s, "camera_name: {camera_name}");
    let mat = |s: &mut String, name: &str, rows: usize, cols: usize, data: &[f64]| {
        let _ = writeln!(
            s,
            "{name}:\n  rows: {rows}\n  cols: {cols}\n  data: [{}]",
            list(data)
        );
    };
    mat(&mut s, "camera_matrix", 3, 3, &k);
    let _ = writeln!(s, "distortion_model: plumb_bob");
    mat(&mut s, "distortion_coefficients", 1, 5, &camera.dist);
    mat(&mut s, "rectification_matrix", 3, 3, &r);
    mat(&mut s, "projection_matrix", 3, 4, &p);
    std::fs::write(path, s).map_err(|e| RunDirError::file(path, format!("cannot write: {e}")))
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::camera_file::{import_camera, ImportOptions};

    #[test]
    fn written_camera_info_imports_back_to_the_same_camera() {
        let d = tempfile::tempdir().unwrap();
        let p = d.path().join("camera_info.yaml");
        let mut c = CameraModel::paper_default();
        c.dist = [-0.12, 0.034, 1e-4, -2e-4, 0.0051];
        write_ros_camera_info(&p, &c, "crhf_camera").unwrap();
        let text = std::fs::read_to_string(&p).unwrap();
        assert!(text.contains("distortion_model: plumb_bob"), "{text}");
        let imp = import_camera(&p, &ImportOptions::default()).unwrap();
        assert_eq!(imp.camera, c);
    }
}
