//! The renderer against independent truth: libapriltag's corners vs projected 3-D corners,
//! pad centroids vs projected pad centres, determinism of whole worlds.

use crhf_estimator::apriltag::{Detector, DetectorOptions};
use crhf_estimator::pose::from_euler_rpy;
use crhf_estimator::{CameraModel, Image, Pose};
use crhf_hw_mocks::render::{OutputFormat, RenderOptions, Renderer};
use crhf_hw_mocks::scene::{TagBoard, TagBoardColours};
use crhf_hw_mocks::world::{PadConfig, RisingCamera, SceneTexture, TagConfig, World, WorldConfig};
use nalgebra::{Point3, Translation3, Vector2};
use rand::{rngs::StdRng, Rng, SeedableRng};

fn board() -> TagBoard {
    TagBoard::from_family_name("tag36h11", 3, 0.2, 0.6, TagBoardColours::default()).unwrap()
}

/// Detected-minus-projected corner offsets (px) of tag 3, in detection order.
fn corner_offsets(
    cam: &CameraModel,
    img: &Image,
    pose: &Pose,
    board: &TagBoard,
) -> [Vector2<f64>; 4] {
    let mut det = Detector::new("tag36h11", &DetectorOptions::default()).unwrap();
    let found = det.detect(img);
    let d = found
        .iter()
        .find(|d| d.id == 3)
        .unwrap_or_else(|| panic!("tag not detected at {pose:?}"));
    let c = board.corners();
    [0, 1, 2, 3].map(|k| {
        let p = pose * Point3::new(c[k][0], c[k][1], 0.0);
        d.corners[k] - cam.project(&p.coords).unwrap()
    })
}

/// Largest corner error (px) of one frame.
fn corner_error(cam: &CameraModel, img: &Image, pose: &Pose, board: &TagBoard) -> f64 {
    corner_offsets(cam, img, pose, board)
        .iter()
        .map(|e| e.norm())
        .fold(0.0, f64::max)
}

/// Seeded random tag poses at height `h`: centre within ±5 % of h off-axis, roll and pitch
/// within ±7° (tilt ≤ 10°), any yaw.
fn poses_at(h: f64, n: usize, seed: u64) -> Vec<Pose> {
    let mut rng = StdRng::seed_from_u64(seed);
    let lim = 7f64.to_radians();
    (0..n)
        .map(|_| {
            let (x, y) = (
                rng.gen_range(-0.05..0.05) * h,
                rng.gen_range(-0.05..0.05) * h,
            );
            let (r, p) = (rng.gen_range(-lim..lim), rng.gen_range(-lim..lim));
            let yaw = rng.gen_range(-std::f64::consts::PI..std::f64::consts::PI);
            Pose::from_parts(Translation3::new(x, y, h), from_euler_rpy(r, p, yaw))
        })
        .collect()
}

/// Corner statistics over `poses`: (RMS, max, mean offset) in px.
fn corner_stats(r: &Renderer, poses: &[Pose], b: &TagBoard) -> (f64, f64, Vector2<f64>) {
    let cam = *r.camera();
    let (mut s2, mut max, mut mean, mut n) = (0.0, 0.0f64, Vector2::zeros(), 0.0);
    for pose in poses {
        for e in corner_offsets(&cam, &r.render(pose, b, 0), pose, b) {
            s2 += e.norm_squared();
            max = max.max(e.norm());
            mean += e;
            n += 1.0;
        }
    }
    ((s2 / n).sqrt(), max, mean / n)
}

fn gray(cam: CameraModel) -> Renderer {
    let opts = RenderOptions {
        format: OutputFormat::Gray,
        ..Default::default()
    };
    Renderer::new(cam, opts).unwrap()
}

#[test]
fn detected_corners_land_on_the_projected_corners() {
    // The detector's own corner noise on clean frames is ≈ 0.1 px RMS (it does not shrink with
    // more supersampling, so it is the library's, not the renderer's). A half-pixel origin
    // slip would show as a 0.5 px mean offset, a scale error as growing errors: the mean
    // bounds pin the docs/conventions.md pixel convention end to end.
    let r = gray(CameraModel::paper_default());
    let b = board();
    for (k, h) in [1.2, 2.0, 3.0].into_iter().enumerate() {
        let (rms, max, mean) = corner_stats(&r, &poses_at(h, 12, k as u64), &b);
        println!(
            "corners at {h} m, 12 poses: RMS {rms:.3} px, max {max:.3} px, mean ({:+.3}, {:+.3})",
            mean.x, mean.y
        );
        assert!(rms < 0.15, "{h} m: RMS {rms} px");
        assert!(max < 0.35, "{h} m: max {max} px");
        assert!(mean.norm() < 0.04, "{h} m: mean offset {mean}");
    }
}

#[test]
fn distorted_lens_corners_match_the_distortion_model() {
    // Mild barrel distortion: the tag's straight edges bend by well under a pixel across the
    // tag, so the detector's straight-line fit still lands on the true corners.
    let cam = CameraModel {
        dist: [-0.12, 0.04, 0.0005, -0.0004, 0.0],
        ..CameraModel::paper_default()
    };
    let b = board();
    let poses = poses_at(2.0, 8, 7);
    let (rms, max, mean) = corner_stats(&gray(cam), &poses, &b);
    println!(
        "corners at 2 m, distorted lens: RMS {rms:.3} px, max {max:.3} px, mean ({:+.3}, {:+.3})",
        mean.x, mean.y
    );
    assert!(
        rms < 0.15 && max < 0.35 && mean.norm() < 0.05,
        "RMS {rms}, max {max}, mean {mean}"
    );
    // The same scene rendered as if undistorted is off by pixels at the corners: the
    // test above would notice a renderer that ignored the distortion.
    let pose = Pose::from_parts(
        Translation3::new(0.3, -0.2, 2.0),
        from_euler_rpy(0.05, 0.0, 0.3),
    );
    let img = gray(cam.without_distortion()).render(&pose, &b, 0);
    assert!(corner_error(&cam, &img, &pose, &b) > 0.5);
    let img = gray(cam).render(&pose, &b, 0);
    assert!(corner_error(&cam, &img, &pose, &b) < 0.35);
}

#[test]
fn noisy_blurred_frames_still_detect_near_truth() {
    let cam = CameraModel::paper_default();
    let r = Renderer::new(
        cam,
        RenderOptions {
            blur_sigma_px: 0.8,
            noise_sigma: 2.0,
            gain: 0.8,
            offset: 15.0,
            vignetting: 0.3,
            ..Default::default()
        },
    )
    .unwrap();
    let b = board();
    let pose = poses_at(1.2, 1, 3)[0];
    let err = corner_error(&cam, &r.render(&pose, &b, 99), &pose, &b);
    println!("corner error at 1.2 m with blur 0.8 px, noise σ 2, lighting: {err:.3} px");
    assert!(err < 0.3, "{err} px");
}

#[test]
fn pad_centroids_are_the_projected_pad_centres() {
    // Level floor, beams along +z: each pad is a circle in the image (fronto-parallel), so the
    // coverage-weighted centroid of its pixels is exactly the projection of its centre.
    let cfg = WorldConfig::default();
    let w = World::tof_calibration(&cfg, &PadConfig::default(), RisingCamera::default()).unwrap();
    let cam = *w.camera();
    let SceneTexture::Pads(floor) = w.texture() else {
        panic!("not a pad floor")
    };
    for t in [0.0, 1.5, 3.75] {
        let img = w.render_at(0, t);
        let pose = w.truth(t);
        for pad in floor.pads() {
            // Coverage from the channel where the pad differs most from the gray floor.
            let ch = (0..3)
                .max_by(|&a, &b| {
                    (pad.colour[a] - 128.0)
                        .abs()
                        .total_cmp(&(pad.colour[b] - 128.0).abs())
                })
                .unwrap();
            let want = cam
                .project(&(pose * Point3::new(pad.centre_m[0], pad.centre_m[1], 0.0)).coords)
                .unwrap();
            let rad_px = pad.radius_m / pose.translation.z * cam.fx + 3.0;
            let (mut s, mut su, mut sv) = (0.0, 0.0, 0.0);
            for v in 0..cam.height {
                for u in 0..cam.width {
                    if ((u as f64 - want.x).powi(2) + (v as f64 - want.y).powi(2)).sqrt() > rad_px {
                        continue;
                    }
                    let val = img.data[3 * (v * cam.width + u) as usize + ch] as f64;
                    let f = (val - 128.0) / (pad.colour[ch] as f64 - 128.0);
                    s += f;
                    su += f * u as f64;
                    sv += f * v as f64;
                }
            }
            let err = ((su / s - want.x).powi(2) + (sv / s - want.y).powi(2)).sqrt();
            assert!(
                err < 0.02,
                "t {t}: pad {:?} centroid off by {err} px",
                pad.colour
            );
        }
    }
}

#[test]
fn worlds_are_deterministic_in_their_seed() {
    let cfg = |seed| WorldConfig {
        render: RenderOptions {
            noise_sigma: 2.0,
            ..Default::default()
        },
        seed,
        ..Default::default()
    };
    let a = World::builtin_flight(&cfg(5), &TagConfig::default()).unwrap();
    let b = World::builtin_flight(&cfg(5), &TagConfig::default()).unwrap();
    let c = World::builtin_flight(&cfg(6), &TagConfig::default()).unwrap();
    // Frame 7 regenerated on its own equals frame 7 of the sequence.
    let seq: Vec<_> = a.frames(20.0, 0.4).unwrap().collect();
    assert_eq!(seq[7], b.frame(7, 20.0));
    assert_ne!(seq[7].image, c.frame(7, 20.0).image);
    assert_eq!(seq[7].truth, c.frame(7, 20.0).truth);
    // Consecutive frames differ (the deck moves and the noise is fresh).
    assert_ne!(seq[6].image, seq[7].image);
}

#[test]
fn a_pads_other_tags_are_printed_where_its_layout_puts_them() {
    use crhf_estimator::pad::PadTag;
    let extra = [
        PadTag {
            id: 5,
            size_m: 0.1,
            x_m: 0.25,
            y_m: -0.05,
        },
        PadTag {
            id: 6,
            size_m: 0.06,
            x_m: -0.05,
            y_m: 0.22,
        },
    ];
    let family = crhf_estimator::apriltag::TagFamily::new("tag36h11").unwrap();
    let b = TagBoard::from_family_name("tag36h11", 3, 0.2, 0.8, TagBoardColours::default())
        .unwrap()
        .with_extra(&family, &extra)
        .unwrap();
    let r = gray(CameraModel::paper_default());
    let cam = *r.camera();
    let mut det = Detector::new("tag36h11", &DetectorOptions::default()).unwrap();
    let mut worst = 0.0f64;
    for pose in poses_at(1.0, 6, 11) {
        let found = det.detect(&r.render(&pose, &b, 0));
        // The main tag is where it always was; each pad tag at its place, its own size.
        let tags = std::iter::once((3, 0.2, 0.0, 0.0))
            .chain(extra.iter().map(|e| (e.id, e.size_m, e.x_m, e.y_m)));
        for (id, size, x, y) in tags {
            let d = found
                .iter()
                .find(|d| d.id == id)
                .unwrap_or_else(|| panic!("tag {id} not detected at {pose:?}"));
            for (k, [u, v]) in crhf_estimator::apriltag::CORNER_TAG_UNITS
                .iter()
                .enumerate()
            {
                let p = pose * Point3::new(x + u * size / 2.0, y + v * size / 2.0, 0.0);
                worst = worst.max((d.corners[k] - cam.project(&p.coords).unwrap()).norm());
            }
        }
        assert_eq!(found.len(), 3, "only the pad's three tags: {found:?}");
    }
    println!("pad tags at 1 m: worst corner {worst:.3} px");
    assert!(worst < 0.35, "worst corner {worst} px");
}
