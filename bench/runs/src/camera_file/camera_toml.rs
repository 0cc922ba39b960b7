//! camera.toml: our own camera file, `[camera]` (exactly `rundir::CameraSection` with every
//! field present) and the optional `[calibration]` metadata.

use super::{field_err, io_err, syntax_err, validate, CalibrationMeta};
use crate::rundir::CameraSection;
use crate::rundir::RunDirError;
use crhf_estimator::CameraModel;
use serde::{Deserialize, Serialize};
use std::path::Path;

/// The `[camera]` table as written: every field present.
#[derive(Debug, Clone, Serialize)]
struct CameraTable {
    width: u32,
    height: u32,
    fx: f64,
    fy: f64,
    cx: f64,
    cy: f64,
    distortion: [f64; 5],
}

#[derive(Debug, Clone, Serialize)]
struct CameraTomlOut<'a> {
    camera: CameraTable,
    #[serde(skip_serializing_if = "Option::is_none")]
    calibration: Option<&'a CalibrationMeta>,
}

#[derive(Debug, Clone, Deserialize)]
struct CameraTomlIn {
    camera: CameraSection,
    #[serde(default)]
    calibration: Option<CalibrationMeta>,
}

/// Write camera.toml.
pub fn write_camera_toml(
    path: &Path,
    camera: &CameraModel,
    meta: Option<&CalibrationMeta>,
) -> Result<(), RunDirError> {
    validate(path, camera)?;
    let doc = CameraTomlOut {
        camera: CameraTable {
            width: camera.width,
            height: camera.height,
            fx: camera.fx,
            fy: camera.fy,
            cx: camera.cx,
            cy: camera.cy,
            distortion: camera.dist,
        },
        calibration: meta,
    };
    let mut text = String::from(
        "# Camera intrinsics (crhf). Pixels: centre of the top-left pixel is (0, 0) (OpenCV's).\n\
         # distortion = [k1, k2, p1, p2, k3], OpenCV's model and order.\n",
    );
    text.push_str(&toml::to_string_pretty(&doc).map_err(|e| io_err(path, "cannot encode", e))?);
    std::fs::write(path, text).map_err(|e| io_err(path, "cannot write", e))
}

/// Read camera.toml: the camera and its `[calibration]` metadata.
pub fn read_camera_toml(
    path: &Path,
) -> Result<(CameraModel, Option<CalibrationMeta>), RunDirError> {
    let text = std::fs::read_to_string(path).map_err(|e| io_err(path, "cannot read", e))?;
    parse_camera_toml(path, &text)
}

pub(super) fn parse_camera_toml(
    path: &Path,
    text: &str,
) -> Result<(CameraModel, Option<CalibrationMeta>), RunDirError> {
    let doc: CameraTomlIn = toml::from_str(text).map_err(|e| {
        let line = e
            .span()
            .map(|s| text[..s.start.min(text.len())].matches('\n').count() + 1)
            .unwrap_or(0);
        syntax_err(path, line, e.message())
    })?;
    let c = &doc.camera;
    let need = |v: Option<f64>, f: &str| {
        v.ok_or_else(|| {
            field_err(
                path,
                &format!("camera.{f}"),
                "missing (camera.toml needs fx fy cx cy)",
            )
        })
    };
    let d = c.distortion.clone().unwrap_or_default();
    if !(d.is_empty() || d.len() == 5) {
        return Err(field_err(
            path,
            "camera.distortion",
            format!("{} coefficients, expected 5 [k1, k2, p1, p2, k3]", d.len()),
        ));
    }
    let mut dist = [0.0; 5];
    dist[..d.len()].copy_from_slice(&d);
    let cam = CameraModel {
        width: c.width,
        height: c.height,
        fx: need(c.fx, "fx")?,
        fy: need(c.fy, "fy")?,
        cx: need(c.cx, "cx")?,
        cy: need(c.cy, "cy")?,
        dist,
    };
    validate(path, &cam)?;
    Ok((cam, doc.calibration))
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::camera_file::{load_camera, tool_version, utc_now};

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
    fn camera_toml_round_trips_and_is_a_camera_section() {
        let d = tmp();
        let p = d.path().join("camera.toml");
        let meta = CalibrationMeta {
            rms_px: Some(0.123),
            views_used: Some(19),
            tool: Some(tool_version()),
            written_utc: Some(utc_now()),
            ..Default::default()
        };
        write_camera_toml(&p, &cam(), Some(&meta)).unwrap();
        let (c, m) = read_camera_toml(&p).unwrap();
        assert_eq!(c, cam());
        assert_eq!(m.unwrap(), meta);
        // The ToF calibration reads [camera] as a CameraSection.
        #[derive(Deserialize)]
        struct Doc {
            camera: CameraSection,
        }
        let doc: Doc = toml::from_str(&std::fs::read_to_string(&p).unwrap()).unwrap();
        assert_eq!(doc.camera.nominal().unwrap(), cam());
        assert_eq!(load_camera(&p).unwrap(), cam());
    }

    #[test]
    fn camera_toml_errors_name_the_field() {
        let d = tmp();
        let p = d.path().join("camera.toml");
        std::fs::write(
            &p,
            "[camera]\nwidth = 640\nheight = 480\nfx = 500.0\nfy = 500.0\ncx = 320.0\n",
        )
        .unwrap();
        let e = read_camera_toml(&p).unwrap_err().to_string();
        assert!(e.contains("camera.cy") && e.contains("camera.toml"), "{e}");
        std::fs::write(
            &p,
            "[camera]\nwidth = 640\nheight = 480\nfx = -5.0\nfy = 500.0\ncx = 320.0\ncy = 240.0\n",
        )
        .unwrap();
        let e = read_camera_toml(&p).unwrap_err().to_string();
        assert!(e.contains("`fx`"), "{e}");
        std::fs::write(&p, "[camera]\nwidth = 640\nheight = \"x\"\n").unwrap();
        let e = read_camera_toml(&p).unwrap_err().to_string();
        assert!(e.contains("camera.toml:3"), "{e}");
    }
}
