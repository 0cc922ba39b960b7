//! The renderer's own lens (hw-mocks `render::lens`, not the estimator's `CameraModel`) against
//! OpenCV's `projectPoints` (tests/peers/opencv_project_points.py), issue 17:
//! - `Lens::project` of points across the field of view equals OpenCV's pixel;
//! - the ray `Lens::ray` casts through a pixel projects, in OpenCV, back onto that pixel;
//! - a small blob rendered on a tilted plane has its centroid where OpenCV projects its centre.
//!
//! Needs python3 with opencv-python-headless and numpy (`bash scripts/setup.sh --python`).

use crhf_estimator::{CameraModel, Pose};
use crhf_hw_mocks::render::lens::Lens;
use crhf_hw_mocks::render::{OutputFormat, RenderOptions, Renderer};
use crhf_hw_mocks::scene::{Colour, PlanarTexture};
use crhf_tests::{peer_script, python, require_python};
use nalgebra::{Point3, Translation3, UnitQuaternion};
use std::io::Write;
use std::process::{Command, Stdio};

/// A strongly distorted camera with tangential terms (every coefficient non-zero).
fn camera() -> CameraModel {
    CameraModel {
        dist: [-0.28, 0.11, 0.0013, -0.0009, -0.025],
        ..CameraModel::paper_default()
    }
}

/// OpenCV's pixels of camera-frame points.
fn opencv_project(c: &CameraModel, pts: &[[f64; 3]]) -> Vec<[f64; 2]> {
    let mut input = format!(
        "{} {} {} {} {} {} {} {} {}\n",
        c.fx, c.fy, c.cx, c.cy, c.dist[0], c.dist[1], c.dist[2], c.dist[3], c.dist[4]
    );
    for p in pts {
        input += &format!("{:.17e} {:.17e} {:.17e}\n", p[0], p[1], p[2]);
    }
    let mut child = Command::new(python())
        .arg(peer_script("opencv_project_points.py"))
        .stdin(Stdio::piped())
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .expect("run the OpenCV peer");
    child
        .stdin
        .take()
        .unwrap()
        .write_all(input.as_bytes())
        .unwrap();
    let out = child.wait_with_output().unwrap();
    assert!(
        out.status.success(),
        "OpenCV peer failed: {}",
        String::from_utf8_lossy(&out.stderr)
    );
    let got: Vec<[f64; 2]> = String::from_utf8_lossy(&out.stdout)
        .lines()
        .map(|l| {
            let v: Vec<f64> = l.split_whitespace().map(|s| s.parse().unwrap()).collect();
            [v[0], v[1]]
        })
        .collect();
    assert_eq!(got.len(), pts.len());
    got
}

fn ready() {
    require_python("renderer lens vs OpenCV projectPoints", "cv2, numpy");
}

#[test]
#[cfg_attr(
    crhf_skip_py,
    ignore = "CRHF_SKIP_PY=1 at build time: needs python3 with cv2, numpy"
)]
fn lens_projection_and_rays_match_opencv_project_points() {
    ready();
    let cam = camera();
    let lens = Lens::of(&cam);
    // Points over the whole field of view (up to the image corners) at 0.5–3 m.
    let mut pts = Vec::new();
    for (k, z) in [0.5, 1.2, 3.0].iter().enumerate() {
        for i in -6..=6 {
            for j in -6..=6 {
                let (x, y) = (i as f64 * 0.085, j as f64 * 0.085 + 0.01 * k as f64);
                pts.push([x * z, y * z, *z]);
            }
        }
    }
    let cv = opencv_project(&cam, &pts);
    let mut worst: f64 = 0.0;
    for (p, q) in pts.iter().zip(&cv) {
        let ours = lens.project(*p).unwrap();
        worst = worst.max((ours[0] - q[0]).hypot(ours[1] - q[1]));
    }
    println!(
        "project vs OpenCV: max {worst:.2e} px over {} points",
        pts.len()
    );
    assert!(
        worst < 1e-6,
        "Lens::project differs from OpenCV by {worst} px"
    );

    // Rays through pixels over the whole image, sent back through OpenCV.
    let mut pixels = Vec::new();
    let mut rays = Vec::new();
    for v in (0..=cam.height).step_by(32) {
        for u in (0..=cam.width).step_by(32) {
            let (u, v) = (u as f64 - 0.5, v as f64 - 0.5);
            let [x, y] = lens.ray(u, v);
            pixels.push([u, v]);
            rays.push([x, y, 1.0]);
        }
    }
    let back = opencv_project(&cam, &rays);
    let worst = pixels
        .iter()
        .zip(&back)
        .map(|(a, b)| (a[0] - b[0]).hypot(a[1] - b[1]))
        .fold(0.0, f64::max);
    println!("ray → OpenCV projectPoints → pixel: max {worst:.2e} px");
    assert!(worst < 1e-5, "Lens::ray off by {worst} px in OpenCV");
}

/// A smooth blob of σ `.1` m around plane point `.0`.
struct Blob([f64; 2], f64);

impl PlanarTexture for Blob {
    fn colour(&self, x: f64, y: f64) -> Option<Colour> {
        let r2 = ((x - self.0[0]).powi(2) + (y - self.0[1]).powi(2)) / (self.1 * self.1);
        let v = if r2 < 50.0 {
            255.0 * (-0.5 * r2).exp()
        } else {
            0.0
        };
        Some([v as f32; 3])
    }
}

#[test]
#[cfg_attr(
    crhf_skip_py,
    ignore = "CRHF_SKIP_PY=1 at build time: needs python3 with cv2, numpy"
)]
fn rendered_points_land_where_opencv_projects_them() {
    ready();
    let cam = camera();
    let r = Renderer::new(
        cam,
        RenderOptions {
            supersampling: 8,
            format: OutputFormat::Gray,
            ..Default::default()
        },
    )
    .unwrap();
    let pose = Pose::from_parts(
        Translation3::new(0.03, 0.02, 1.4),
        UnitQuaternion::from_euler_angles(-0.12, 0.08, 0.5),
    );
    let centres = [[0.0, 0.0], [0.45, -0.35], [-0.5, 0.5], [0.55, 0.4]];
    let cam_pts: Vec<[f64; 3]> = centres
        .iter()
        .map(|p| {
            let q = pose * Point3::new(p[0], p[1], 0.0);
            [q.x, q.y, q.z]
        })
        .collect();
    let cv = opencv_project(&cam, &cam_pts);
    for (p, want) in centres.iter().zip(&cv) {
        // σ 3 mm ≈ 1 px: curvature across it moves the centroid by < 0.002 px.
        let img = r.render_linear(&pose, &Blob(*p, 0.003), 0);
        let (mut s, mut su, mut sv) = (0.0, 0.0, 0.0);
        for v in 0..cam.height as usize {
            for u in 0..cam.width as usize {
                let m = img.data[v * cam.width as usize + u] as f64;
                s += m;
                su += m * u as f64;
                sv += m * v as f64;
            }
        }
        let err = (su / s - want[0]).hypot(sv / s - want[1]);
        println!("blob at {p:?}: centroid vs OpenCV {err:.4} px");
        assert!(
            err < 0.005,
            "blob at {p:?}: {err} px from OpenCV's projection"
        );
    }
}
