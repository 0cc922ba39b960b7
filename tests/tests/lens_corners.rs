//! Tag corners measured again through the lens (estimator::lens_corners) against the renderer's
//! truth: a tag rendered off the optical axis through a strongly distorting lens (and through an
//! ideal one), its corners from the AprilTag library and refined, each compared with the true
//! corners projected by the renderer's own lens (hw-mocks render::lens, checked against OpenCV in
//! tests/render_lens.rs) — not by the estimator's camera model.

use crhf_estimator::apriltag::{Detector, DetectorOptions};
use crhf_estimator::lens_corners::refine_for_lens;
use crhf_estimator::pose::from_euler_rpy;
use crhf_estimator::{CameraModel, Pose};
use crhf_hw_mocks::render::lens::Lens;
use crhf_hw_mocks::world::{TagConfig, World, WorldConfig};
use nalgebra::{Point3, Translation3};

/// Mean corner error (px) of the library's corners and of the refined ones, over several poses.
fn corner_errors(dist: [f64; 5]) -> (f64, f64, usize) {
    let cam = CameraModel {
        dist,
        ..CameraModel::paper_default()
    };
    let lens = Lens::of(&cam);
    let tag = TagConfig::default();
    let s = tag.spec.size_m / 2.0;
    let mut det = Detector::new(&tag.spec.family, &DetectorOptions::default()).unwrap();
    let (mut lib, mut refined, mut n) = (0.0, 0.0, 0usize);
    for (k, (x, y, z, r, p, yaw)) in [
        (0.30, 0.20, 1.5, 0.10, -0.05, 0.4),
        (-0.25, 0.28, 1.4, -0.08, 0.12, -0.9),
        (0.05, -0.32, 1.6, 0.0, 0.15, 2.0),
        (-0.30, -0.22, 1.3, 0.12, 0.0, 0.1),
        (0.0, 0.0, 1.2, 0.05, 0.05, 0.7),
    ]
    .into_iter()
    .enumerate()
    {
        let pose = Pose::from_parts(Translation3::new(x, y, z), from_euler_rpy(r, p, yaw));
        let cfg = WorldConfig {
            camera: cam,
            seed: k as u64 + 1,
            ..WorldConfig::default()
        };
        let world = World::flight(&cfg, &tag, Box::new(move |_t: f64| pose)).unwrap();
        let img = world.render_at(0, 0.0);
        let found = det.detect(&img);
        let d = found
            .iter()
            .find(|d| d.id == tag.spec.id)
            .unwrap_or_else(|| panic!("pose {k}: tag not found"));
        let better = refine_for_lens(&img, &cam, d);
        // Library corner order: tag-frame (−s, +s), (+s, +s), (+s, −s), (−s, −s).
        for (i, [tx, ty]) in [[-s, s], [s, s], [s, -s], [-s, -s]].into_iter().enumerate() {
            let p = pose * Point3::new(tx, ty, 0.0);
            let [u, v] = lens.project([p.x, p.y, p.z]).unwrap();
            let truth = nalgebra::Point2::new(u, v);
            lib += (d.corners[i] - truth).norm();
            refined += (better.corners[i] - truth).norm();
            n += 1;
        }
    }
    (lib / n as f64, refined / n as f64, n)
}

#[test]
fn refined_corners_are_closer_to_the_truth_through_a_distorting_lens() {
    let (lib, refined, n) = corner_errors([-0.3, 0.12, 0.0008, -0.0005, -0.02]);
    eprintln!("distorted: library {lib:.3} px, refined {refined:.3} px over {n} corners");
    assert!(
        refined < 0.6 * lib,
        "library {lib:.3} px, refined {refined:.3} px"
    );
    assert!(refined < 0.1, "refined corners {refined:.3} px off");
}

#[test]
fn refined_corners_are_no_worse_through_an_ideal_lens() {
    let (lib, refined, n) = corner_errors([0.0; 5]);
    eprintln!("pinhole: library {lib:.3} px, refined {refined:.3} px over {n} corners");
    assert!(
        refined <= lib,
        "library {lib:.3} px, refined {refined:.3} px"
    );
    assert!(refined < 0.1, "refined corners {refined:.3} px off");
}
