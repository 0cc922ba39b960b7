//! Kalibr camchain YAML (imported): a `pinhole` camera with `radtan` (or no) distortion maps onto
//! OpenCV's model; other Kalibr models are refused by name.

use super::opencv::numbers;
use super::yaml;
use super::{field_err, unsupported, validate, CameraFormat, ImportOptions, Imported};
use crate::rundir::RunDirError;
use crhf_estimator::CameraModel;
use std::path::Path;

pub(super) fn import_kalibr(
    path: &Path,
    doc: &yaml::Value,
    cams: &[&str],
    opts: &ImportOptions,
) -> Result<Imported, RunDirError> {
    let name = opts.kalibr_camera.as_deref().unwrap_or("cam0");
    let cam = doc.get(name).ok_or_else(|| {
        field_err(
            path,
            name,
            format!(
                "no such camera in the camchain (it has {})",
                cams.join(", ")
            ),
        )
    })?;
    let f = |k: &str| format!("{name}.{k}");
    let model = cam
        .get("camera_model")
        .and_then(|v| v.as_str())
        .unwrap_or("");
    if model != "pinhole" {
        return Err(unsupported(
            path,
            format!(
                "{name}: camera_model `{model}`; only `pinhole` (with radtan distortion) maps onto \
                 OpenCV's model (omni, ds, eucm do not)"
            ),
        ));
    }
    let dmodel = cam
        .get("distortion_model")
        .and_then(|v| v.as_str())
        .unwrap_or("none");
    let intr = numbers(
        path,
        &f("intrinsics"),
        cam.get("intrinsics")
            .ok_or_else(|| field_err(path, &f("intrinsics"), "missing"))?,
    )?;
    if intr.len() != 4 {
        return Err(field_err(
            path,
            &f("intrinsics"),
            format!("{} values, expected [fu, fv, pu, pv]", intr.len()),
        ));
    }
    let dist = match dmodel {
        "radtan" => {
            let d = numbers(
                path,
                &f("distortion_coeffs"),
                cam.get("distortion_coeffs")
                    .ok_or_else(|| field_err(path, &f("distortion_coeffs"), "missing"))?,
            )?;
            if d.len() != 4 {
                return Err(field_err(
                    path,
                    &f("distortion_coeffs"),
                    format!("{} values, radtan has [k1, k2, r1, r2]", d.len()),
                ));
            }
            [d[0], d[1], d[2], d[3], 0.0]
        }
        "none" => [0.0; 5],
        other => {
            return Err(unsupported(
                path,
                format!(
                    "{name}: distortion_model `{other}`; only `radtan` (OpenCV's k1 k2 p1 p2) is \
                     supported{}",
                    if other == "equidistant" {
                        " (equidistant is the fisheye model)"
                    } else {
                        ""
                    }
                ),
            ))
        }
    };
    let res = cam
        .get("resolution")
        .map(|v| numbers(path, &f("resolution"), v))
        .transpose()?;
    let (width, height) = match (res, opts.size) {
        (Some(r), _) if r.len() == 2 && r[0] >= 1.0 && r[1] >= 1.0 => (r[0] as u32, r[1] as u32),
        (Some(r), _) => {
            return Err(field_err(
                path,
                &f("resolution"),
                format!("{r:?} is not [width, height]"),
            ))
        }
        (None, Some(s)) => s,
        (None, None) => {
            return Err(field_err(
                path,
                &f("resolution"),
                "missing: give the image size (--width, --height)",
            ))
        }
    };
    let camera = CameraModel {
        width,
        height,
        fx: intr[0],
        fy: intr[1],
        cx: intr[2],
        cy: intr[3],
        dist,
    };
    validate(path, &camera)?;
    Ok(Imported {
        camera,
        format: CameraFormat::KalibrCamchain,
        meta: None,
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::camera_file::import_camera;

    fn tmp() -> tempfile::TempDir {
        tempfile::tempdir().unwrap()
    }

    #[test]
    fn imports_a_kalibr_camchain_and_refuses_other_models() {
        let text = "cam0:\n  T_cam_imu:\n  - [0.0148655429818, -0.999880929698, 0.00414029679422, -0.0216401454975]\n  \
            - [0.999557249008, 0.0149672133247, 0.025715529948, -0.064676986768]\n  \
            - [-0.0257744366974, 0.00375618835797, 0.999660727178, 0.00981073058949]\n  - [0.0, 0.0, 0.0, 1.0]\n  \
            cam_overlaps: [1]\n  camera_model: pinhole\n  distortion_coeffs: [-0.28340811, 0.07395907, 0.00019359, 1.76187114e-05]\n  \
            distortion_model: radtan\n  intrinsics: [458.654, 457.296, 367.215, 248.375]\n  resolution: [752, 480]\n  \
            rostopic: /cam0/image_raw  # left\ncam1:\n  camera_model: omni\n  distortion_model: radtan\n  \
            intrinsics: [0.8, 457.587, 456.134, 379.999, 255.238]\n  resolution: [752, 480]\n";
        let d = tmp();
        let p = d.path().join("camchain.yaml");
        std::fs::write(&p, text).unwrap();
        let i = import_camera(&p, &ImportOptions::default()).unwrap();
        assert_eq!(i.format, CameraFormat::KalibrCamchain);
        assert_eq!((i.camera.width, i.camera.height), (752, 480));
        assert_eq!(
            (i.camera.fx, i.camera.fy, i.camera.cx, i.camera.cy),
            (458.654, 457.296, 367.215, 248.375)
        );
        assert_eq!(
            i.camera.dist,
            [-0.28340811, 0.07395907, 0.00019359, 1.76187114e-05, 0.0]
        );
        let e = import_camera(
            &p,
            &ImportOptions {
                kalibr_camera: Some("cam1".into()),
                ..Default::default()
            },
        )
        .unwrap_err();
        assert!(e.to_string().contains("omni"), "{e}");
        let e = import_camera(
            &p,
            &ImportOptions {
                kalibr_camera: Some("cam7".into()),
                ..Default::default()
            },
        )
        .unwrap_err();
        assert!(e.to_string().contains("cam0, cam1"), "{e}");
    }
}
