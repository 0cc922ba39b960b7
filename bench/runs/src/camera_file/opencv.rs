//! OpenCV `FileStorage` YAML (written and imported) and ROS `camera_info` YAML (imported): both
//! hold a 3×3 camera matrix and OpenCV's distortion coefficients.

use super::yaml;
use super::{field_err, io_err, unsupported, validate, CalibrationMeta, CameraFormat};
use super::{unknown_format, ImportOptions, Imported};
use crate::rundir::RunDirError;
use crhf_estimator::CameraModel;
use std::fmt::Write as _;
use std::path::Path;

/// Write an OpenCV `FileStorage` YAML (as OpenCV's calibration sample writes it): image_width,
/// image_height, camera_matrix, distortion_coefficients (1×5), avg_reprojection_error.
pub fn write_opencv_yaml(
    path: &Path,
    camera: &CameraModel,
    rms_px: Option<f64>,
) -> Result<(), RunDirError> {
    validate(path, camera)?;
    let f = |v: f64| format!("{v:?}");
    let mut s = String::from("%YAML:1.0\n---\n");
    let _ = writeln!(s, "image_width: {}", camera.width);
    let _ = writeln!(s, "image_height: {}", camera.height);
    let _ = writeln!(
        s,
        "camera_matrix: !!opencv-matrix\n   rows: 3\n   cols: 3\n   dt: d\n   data: [ {}, 0., {}, 0., {}, {}, 0., 0., 1. ]",
        f(camera.fx),
        f(camera.cx),
        f(camera.fy),
        f(camera.cy)
    );
    let d: Vec<String> = camera.dist.iter().map(|v| f(*v)).collect();
    let _ = writeln!(
        s,
        "distortion_coefficients: !!opencv-matrix\n   rows: 1\n   cols: 5\n   dt: d\n   data: [ {} ]",
        d.join(", ")
    );
    if let Some(r) = rms_px {
        let _ = writeln!(s, "avg_reprojection_error: {}", f(r));
    }
    std::fs::write(path, s).map_err(|e| io_err(path, "cannot write", e))
}

pub(super) fn numbers(path: &Path, field: &str, v: &yaml::Value) -> Result<Vec<f64>, RunDirError> {
    let seq = v
        .as_seq()
        .ok_or_else(|| field_err(path, field, "expected a list of numbers"))?;
    seq.iter()
        .map(|x| {
            x.as_f64()
                .ok_or_else(|| field_err(path, field, format!("{:?} is not a number", x.as_str())))
        })
        .collect()
}

/// Matrix data: an OpenCV/ROS `{rows, cols, data}` map, or a bare list.
fn matrix(path: &Path, field: &str, v: &yaml::Value) -> Result<Vec<f64>, RunDirError> {
    match v.get("data") {
        Some(d) => {
            let data = numbers(path, &format!("{field}.data"), d)?;
            if let (Some(r), Some(c)) = (
                v.get("rows").and_then(|x| x.as_f64()),
                v.get("cols").and_then(|x| x.as_f64()),
            ) {
                if (r * c) as usize != data.len() {
                    return Err(field_err(
                        path,
                        &format!("{field}.data"),
                        format!("{} values for a {r}x{c} matrix", data.len()),
                    ));
                }
            }
            Ok(data)
        }
        None => numbers(path, field, v),
    }
}

/// The five OpenCV coefficients from 4, 5 or more; more only if the extra ones are zero.
fn five_coefficients(path: &Path, field: &str, d: &[f64]) -> Result<[f64; 5], RunDirError> {
    let mut out = [0.0; 5];
    match d.len() {
        0 => {}
        4 | 5 => out[..d.len()].copy_from_slice(d),
        n if n > 5 && d[5..].iter().all(|v| *v == 0.0) => out.copy_from_slice(&d[..5]),
        n => {
            return Err(unsupported(
                path,
                format!(
                    "`{field}` has {n} coefficients with non-zero terms beyond k3 (rational, \
                     thin-prism or tilted model); only OpenCV's 5-term plumb_bob model is supported"
                ),
            ))
        }
    }
    Ok(out)
}

fn lookup<'a>(doc: &'a yaml::Value, names: &[&str]) -> Option<(&'a yaml::Value, String)> {
    names
        .iter()
        .find_map(|n| doc.get(n).map(|v| (v, n.to_string())))
}

fn image_size(
    path: &Path,
    doc: &yaml::Value,
    opts: &ImportOptions,
) -> Result<(u32, u32), RunDirError> {
    let get = |names: &[&str]| lookup(doc, names).and_then(|(v, _)| v.as_f64());
    let w = get(&["image_width", "width", "imageWidth"]);
    let h = get(&["image_height", "height", "imageHeight"]);
    let pair = lookup(doc, &["image_size", "imageSize", "resolution"]).and_then(|(v, _)| {
        v.as_seq()
            .map(|s| s.iter().filter_map(|x| x.as_f64()).collect::<Vec<_>>())
    });
    let size = match (w, h, pair) {
        (Some(w), Some(h), _) => Some((w, h)),
        (_, _, Some(p)) if p.len() == 2 => Some((p[0], p[1])),
        _ => None,
    };
    match (size, opts.size) {
        (Some((w, h)), _) if w >= 1.0 && h >= 1.0 && w.fract() == 0.0 && h.fract() == 0.0 => {
            Ok((w as u32, h as u32))
        }
        (Some((w, h)), _) => Err(field_err(
            path,
            "image_width/image_height",
            format!("{w}x{h} is not an image size"),
        )),
        (None, Some(s)) => Ok(s),
        (None, None) => Err(field_err(
            path,
            "image_width/image_height",
            "missing: give the image size (--width, --height)",
        )),
    }
}

pub(super) fn import_matrix_yaml(
    path: &Path,
    doc: &yaml::Value,
    format: CameraFormat,
    opts: &ImportOptions,
) -> Result<Imported, RunDirError> {
    let (kv, kname) = lookup(
        doc,
        &[
            "camera_matrix",
            "cameraMatrix",
            "K",
            "intrinsic_matrix",
            "Camera_Matrix",
        ],
    )
    .ok_or_else(|| unknown_format(path))?;
    let k = matrix(path, &kname, kv)?;
    if k.len() != 9 {
        return Err(field_err(
            path,
            &kname,
            format!("{} values, expected a 3x3 matrix", k.len()),
        ));
    }
    if let Some(model) = doc.get("distortion_model").and_then(|v| v.as_str()) {
        match model {
            "plumb_bob" | "rational_polynomial" | "radtan" => {}
            other => {
                return Err(unsupported(
                    path,
                    format!(
                        "distortion_model `{other}`: only plumb_bob (OpenCV's k1 k2 p1 p2 k3) is \
                         supported{}",
                        if other == "equidistant" {
                            " (equidistant is the fisheye model: calibrate with crhf instead)"
                        } else {
                            ""
                        }
                    ),
                ))
            }
        }
    }
    let dist = match lookup(
        doc,
        &[
            "distortion_coefficients",
            "dist_coeffs",
            "distCoeffs",
            "dist_coeff",
            "D",
            "distortion",
            "Distortion_Coefficients",
        ],
    ) {
        Some((v, name)) => five_coefficients(path, &name, &matrix(path, &name, v)?)?,
        None => {
            return Err(field_err(
                path,
                "distortion_coefficients",
                "missing (write [0, 0, 0, 0, 0] for a camera without distortion)",
            ))
        }
    };
    if k[1] != 0.0 {
        // OpenCV's model has no skew; refuse rather than silently drop it.
        return Err(unsupported(
            path,
            format!(
                "camera matrix has skew K[0][1] = {}; the OpenCV model has none",
                k[1]
            ),
        ));
    }
    if k[3] != 0.0 || k[6] != 0.0 || k[7] != 0.0 || (k[8] - 1.0).abs() > 1e-12 {
        return Err(field_err(
            path,
            &kname,
            "not an intrinsic matrix [fx 0 cx; 0 fy cy; 0 0 1]",
        ));
    }
    let (width, height) = image_size(path, doc, opts)?;
    let camera = CameraModel {
        width,
        height,
        fx: k[0],
        fy: k[4],
        cx: k[2],
        cy: k[5],
        dist,
    };
    validate(path, &camera)?;
    let meta = doc
        .get("avg_reprojection_error")
        .and_then(|v| v.as_f64())
        .map(|r| CalibrationMeta {
            rms_px: Some(r),
            ..Default::default()
        });
    Ok(Imported {
        camera,
        format,
        meta,
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::camera_file::import_camera;

    fn tmp() -> tempfile::TempDir {
        tempfile::tempdir().unwrap()
    }

    fn cam() -> CameraModel {
        CameraModel {
            dist: [-0.25, 0.08, 0.0011, -0.0006, -0.01],
            ..CameraModel::paper_default()
        }
    }

    #[test]
    fn opencv_yaml_round_trips_through_the_importer() {
        let d = tmp();
        let p = d.path().join("camera.yaml");
        write_opencv_yaml(&p, &cam(), Some(0.2)).unwrap();
        let i = import_camera(&p, &ImportOptions::default()).unwrap();
        assert_eq!(i.format, CameraFormat::OpenCvYaml);
        assert_eq!(i.camera, cam());
        assert_eq!(i.meta.unwrap().rms_px, Some(0.2));
    }

    #[test]
    fn imports_an_opencv_sample_file() {
        // As OpenCV's samples/cpp/calibration.cpp writes it (numbers over several lines).
        let text = "%YAML:1.0\n---\ncalibration_time: \"Mon 01 Jan 2024\"\nimage_width: 640\nimage_height: 480\n\
            board_width: 9\nboard_height: 6\nsquare_size: 2.5000000372529030e-02\nflags: 0\n\
            camera_matrix: !!opencv-matrix\n   rows: 3\n   cols: 3\n   dt: d\n\
            \x20  data: [ 5.3591573396163199e+02, 0., 3.4228315473308373e+02, 0.,\n\
            \x20      5.3591573396163199e+02, 2.3557082909788173e+02, 0., 0., 1. ]\n\
            distortion_coefficients: !!opencv-matrix\n   rows: 5\n   cols: 1\n   dt: d\n\
            \x20  data: [ -2.6637260909660682e-01, -3.8588898922304653e-02,\n\
            \x20      1.7831947042852964e-03, -2.8122100441115472e-04,\n\
            \x20      2.3839153080878486e-01 ]\navg_reprojection_error: 3.9259098975581364e-01\n";
        let d = tmp();
        let p = d.path().join("out_camera_data.yml");
        std::fs::write(&p, text).unwrap();
        let i = import_camera(&p, &ImportOptions::default()).unwrap();
        assert_eq!(i.format, CameraFormat::OpenCvYaml);
        let c = i.camera;
        assert_eq!((c.width, c.height), (640, 480));
        assert_eq!(c.fx, 5.359_157_339_616_32e2);
        assert_eq!(c.cy, 235.570_829_097_881_73);
        assert_eq!(c.dist[4], 0.238_391_530_808_784_86);
    }

    #[test]
    fn imports_ros_camera_info() {
        let text = "image_width: 752\nimage_height: 480\ncamera_name: narrow_stereo\ncamera_matrix:\n  rows: 3\n  cols: 3\n  \
            data: [458.654, 0, 367.215, 0, 457.296, 248.375, 0, 0, 1]\ndistortion_model: plumb_bob\n\
            distortion_coefficients:\n  rows: 1\n  cols: 5\n  data: [-0.28340811, 0.07395907, 0.00019359, 1.76187114e-05, 0]\n\
            rectification_matrix:\n  rows: 3\n  cols: 3\n  data: [1, 0, 0, 0, 1, 0, 0, 0, 1]\n\
            projection_matrix:\n  rows: 3\n  cols: 4\n  data: [458.654, 0, 367.215, 0, 0, 457.296, 248.375, 0, 0, 0, 1, 0]\n";
        let d = tmp();
        let p = d.path().join("ost.yaml");
        std::fs::write(&p, text).unwrap();
        let i = import_camera(&p, &ImportOptions::default()).unwrap();
        assert_eq!(i.format, CameraFormat::RosCameraInfo);
        assert_eq!(i.camera.fx, 458.654);
        assert_eq!(
            i.camera.dist,
            [-0.28340811, 0.07395907, 0.00019359, 1.76187114e-05, 0.0]
        );
        std::fs::write(&p, text.replace("plumb_bob", "equidistant")).unwrap();
        let e = import_camera(&p, &ImportOptions::default()).unwrap_err();
        assert!(e.msg.starts_with("unsupported camera model: "), "{e}");
        assert!(e.to_string().contains("equidistant"), "{e}");
    }
}
