//! A ToF beam's footprint on the deck, as the estimator models it (docs/fusion.md, "The beam
//! footprint"). A single-return ToF sensor whose beam is a cone of full angle α reports the
//! return-weighted mean range of what the cone lights, w = ρ·cos γ / d² per element (ρ the
//! surface's reflectance, γ the incidence, d the range), not the range on its axis that CRHF's
//! touch points (eq. 18–45) assume. Over a uniform surface the difference is a fraction of a
//! millimetre; over the tag's black border and white quiet zone the return leans towards the
//! white side, off the axis, and on a tilted deck that is a millimetre or two of range.
//!
//! The estimator predicts that difference and takes it off each reading: the reflectance under
//! each beam is read from the frame itself (the camera sees the deck under the beams), at the
//! points where a fixed cone of rays ([`cone_rays`]) meets the deck plane of the frame's
//! tag pose ([`sample_reflectance`], in the detect stage, which has the image); the bias
//! (footprint mean − axis range) is then computed on the deck plane the ranges give
//! ([`bias_m`]). A beam whose footprint leaves the image has no samples and no correction.

use crate::camera::CameraModel;
use crate::crhf::RigSensor;
use crate::image::Image;
use crate::plane::DeckPlane;
use crate::pose::Pose;
use nalgebra::{Point2, Vector3};

/// Rings of the model's cone (equal solid angle each).
pub const RINGS: usize = 8;
/// Rays per ring.
pub const RAYS_PER_RING: usize = 24;

/// The cone's rays for a beam along `axis` (unit) with full angle `full_angle_rad`: `RINGS` ×
/// `RAYS_PER_RING` unit directions, each standing for the same solid angle of a uniform beam
/// (ring k at 1 − cos θ = (k + ½)/RINGS · (1 − cos α/2); alternate rings turned half a step).
pub fn cone_rays(axis: &Vector3<f64>, full_angle_rad: f64) -> Vec<Vector3<f64>> {
    let Some(a) = axis.try_normalize(1e-12) else {
        return Vec::new();
    };
    let helper = if a.x.abs() < 0.9 {
        Vector3::x()
    } else {
        Vector3::y()
    };
    let u = (helper - a * a.dot(&helper)).normalize();
    let v = a.cross(&u);
    let c_half = 1.0 - (0.5 * full_angle_rad).cos();
    let mut out = Vec::with_capacity(RINGS * RAYS_PER_RING);
    for k in 0..RINGS {
        let theta = (1.0 - (k as f64 + 0.5) / RINGS as f64 * c_half).acos();
        let (st, ct) = theta.sin_cos();
        for j in 0..RAYS_PER_RING {
            let phi =
                std::f64::consts::TAU * (j as f64 + 0.5 * (k % 2) as f64) / RAYS_PER_RING as f64;
            let (sp, cp) = phi.sin_cos();
            out.push(a * ct + (u * cp + v * sp) * st);
        }
    }
    out
}

/// Luma at a sub-pixel position (bilinear; pixel centres at integers), `None` outside.
fn bilinear(img: &Image, p: Point2<f64>) -> Option<f64> {
    let (w, h) = (img.width as f64, img.height as f64);
    if !(p.x >= 0.0 && p.y >= 0.0 && p.x <= w - 1.0 && p.y <= h - 1.0) {
        return None;
    }
    let (x0, y0) = (p.x.floor() as u32, p.y.floor() as u32);
    let (x1, y1) = ((x0 + 1).min(img.width - 1), (y0 + 1).min(img.height - 1));
    let (fx, fy) = (p.x - x0 as f64, p.y - y0 as f64);
    let l = |x, y| img.luma(x, y) as f64;
    Some(
        (l(x0, y0) * (1.0 - fx) + l(x1, y0) * fx) * (1.0 - fy)
            + (l(x0, y1) * (1.0 - fx) + l(x1, y1) * fx) * fy,
    )
}

/// The reflectance (luma / 255) under each of `rays` (the sensor's [`cone_rays`]) from
/// `sensor`, where they meet the deck plane of `deck` (plane → camera, the tag's z = 0), seen
/// through `camera` in `img`. `None` when a ray misses the plane or its point falls outside the
/// image.
pub fn sample_reflectance(
    img: &Image,
    camera: &CameraModel,
    deck: &Pose,
    sensor: &RigSensor,
    rays: &[Vector3<f64>],
) -> Option<Vec<f32>> {
    let n = deck.rotation * Vector3::z();
    let plane = DeckPlane::from_point_normal(deck.translation.vector, n)?;
    rays.iter()
        .map(|r| {
            let s = plane.beam_range(&sensor.position, r)?;
            let px = camera.project(&(sensor.position + r * s))?;
            bilinear(img, px).map(|l| (l / 255.0) as f32)
        })
        .collect()
}

/// The footprint's bias for `sensor` on `plane` (camera frame): the return-weighted mean range
/// of its cone minus the range on its axis (m), `rho[i]` the reflectance under `rays[i]` (the
/// sensor's [`cone_rays`]). `None` when the axis or every ray misses the plane, or `rho` is not
/// the cone's.
pub fn bias_m(
    plane: &DeckPlane,
    sensor: &RigSensor,
    rays: &[Vector3<f64>],
    rho: &[f32],
) -> Option<f64> {
    if rays.len() != rho.len() {
        return None;
    }
    let axis = plane.beam_range(&sensor.position, &sensor.direction.try_normalize(1e-12)?)?;
    let (mut sw, mut swd) = (0.0, 0.0);
    for (r, &p) in rays.iter().zip(rho) {
        let Some(d) = plane.beam_range(&sensor.position, r) else {
            continue;
        };
        let w = (p.max(0.0) as f64) * plane.normal.dot(r).abs() / (d * d);
        sw += w;
        swd += w * d;
    }
    (sw > 0.0).then(|| swd / sw - axis)
}

/// Every rig sensor's [`cone_rays`] for beams of full angle `full_angle_deg`; none when the
/// angle is not positive (ranges then taken on the beam axis).
pub fn rig_cones(rig: &[RigSensor], full_angle_deg: f64) -> Vec<Vec<Vector3<f64>>> {
    if full_angle_deg > 0.0 {
        rig.iter()
            .map(|s| cone_rays(&s.direction, full_angle_deg.to_radians()))
            .collect()
    } else {
        Vec::new()
    }
}

/// What each rig sensor would read with the tag at `pose` (plane → camera, its z = 0 the deck),
/// as far as the camera can tell: the range on the beam's axis, plus the footprint's
/// [`bias_m`] where the sensor's cone `rays[i]` and the frame's reflectance `samples[i]` are
/// given (a bias beyond 2 cm is a failed sample and left out). The camera-only reference of
/// the ToF latency search (`crate::time_offset`), in `crhf replay` and the daemon alike.
pub fn expected_ranges(
    pose: &Pose,
    rig: &[RigSensor],
    rays: &[Vec<Vector3<f64>>],
    samples: Option<&crate::apriltag::FootprintSamples>,
) -> Vec<Option<f64>> {
    let plane = DeckPlane::from_point_normal(pose.translation.vector, pose.rotation * Vector3::z());
    rig.iter()
        .enumerate()
        .map(|(i, s)| {
            let axis = crate::time_offset::beam_range(pose, &s.position, &s.direction)?;
            let bias = match (plane.as_ref(), rays.get(i), samples.and_then(|f| f.get(i))) {
                (Some(plane), Some(rays), Some(Some(rho))) => bias_m(plane, s, rays, rho)
                    .filter(|b| b.abs() < 0.02)
                    .unwrap_or(0.0),
                _ => 0.0,
            };
            Some(axis + bias)
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    fn tilted(deg: f64, h: f64) -> DeckPlane {
        let t = deg.to_radians();
        DeckPlane::from_point_normal(
            Vector3::new(0.0, 0.0, h),
            Vector3::new(t.sin(), 0.0, t.cos()),
        )
        .unwrap()
    }

    #[test]
    fn rays_fill_the_cone_evenly() {
        let a = Vector3::new(0.02, -0.01, 1.0).normalize();
        let rays = cone_rays(&a, 2.3f64.to_radians());
        assert_eq!(rays.len(), RINGS * RAYS_PER_RING);
        let half = 1.15f64.to_radians();
        assert!(rays
            .iter()
            .all(|r| (r.norm() - 1.0).abs() < 1e-12 && r.dot(&a).acos() < half));
        // Equal solid angle per ray: the mean of 1 − cos θ is half the cone's.
        let m: f64 = rays.iter().map(|r| 1.0 - r.dot(&a)).sum::<f64>() / rays.len() as f64;
        assert!((m / (1.0 - half.cos()) - 0.5).abs() < 1e-9, "{m}");
        // Symmetric about the axis.
        let c = rays.iter().fold(Vector3::zeros(), |s, r| s + r) / rays.len() as f64;
        assert!((c.normalize() - a).norm() < 1e-12);
    }

    /// Uniform plane at normal incidence: the analytic h(1 + θ½²/4) of a uniform cone
    /// (to second order), and no dependence on where the plane is tilted to when ρ is uniform
    /// beyond the geometric second-order term.
    #[test]
    fn uniform_plane_matches_the_analytic_bias() {
        let s = RigSensor::at_xy(0.1, -0.1);
        let alpha = 2.3f64.to_radians();
        let rays = cone_rays(&s.direction, alpha);
        let rho = vec![1.0f32; rays.len()];
        let b = bias_m(&tilted(0.0, 1.5), &s, &rays, &rho).unwrap();
        let expect = 1.5 * (alpha / 2.0).powi(2) / 4.0;
        assert!((b - expect).abs() < 0.02 * expect, "{b} vs {expect}");
    }

    /// Half the footprint black on a tilted deck: the return leans to the white half, whose
    /// mean range differs from the axis by the tilt times the half's centroid offset.
    #[test]
    fn half_black_footprint_on_a_tilted_deck_leans_to_the_white_side() {
        let s = RigSensor::at_xy(0.0, 0.0);
        let alpha = 2.3f64.to_radians();
        let plane = tilted(5.0, 1.5);
        let rays = cone_rays(&s.direction, alpha);
        // Reflectance: white where the ray leans to +x, black (5 %) to −x.
        let rho: Vec<f32> = rays
            .iter()
            .map(|r| if r.x > 0.0 { 1.0 } else { 0.05 })
            .collect();
        // What a uniform footprint reads on this plane (the second-order geometric term).
        let uniform = bias_m(&plane, &s, &rays, &vec![1.0; rays.len()]).unwrap();
        let b = bias_m(&plane, &s, &rays, &rho).unwrap() - uniform;
        // The normal leans to +x: rays to +x meet the plane nearer. Centroid of a half disc of
        // radius R = h·tan(α/2): 4R/(3π); range slope tan 5°; weights 1 : 0.05.
        let r = 1.5 * (alpha / 2.0).tan();
        let lean = 4.0 * r / (3.0 * std::f64::consts::PI) * 5f64.to_radians().tan();
        let expect = -lean * (1.0 - 0.05) / (1.0 + 0.05);
        assert!(b < -0.0008, "{b}");
        assert!((b - expect).abs() < 0.05 * expect.abs(), "{b} vs {expect}");
        // Mirror the reflectance: the sign flips.
        let flipped: Vec<f32> = rho.iter().map(|p| 1.05 - p).collect();
        let bf = bias_m(&plane, &s, &rays, &flipped).unwrap() - uniform;
        assert!((bf + b).abs() < 0.05 * b.abs(), "{bf} vs {b}");
    }

    #[test]
    fn a_wrong_sample_count_has_no_bias() {
        let s = RigSensor::at_xy(0.0, 0.0);
        let rays = cone_rays(&s.direction, 0.04);
        assert_eq!(bias_m(&tilted(0.0, 1.0), &s, &rays, &[1.0; 5]), None);
    }

    #[test]
    fn expected_ranges_add_the_footprint_where_its_samples_are_given() {
        use nalgebra::{Translation3, UnitQuaternion};
        // Deck 1.5 m below, tilted 5° about y; two sensors, the second with no samples.
        let pose = Pose::from_parts(
            Translation3::new(0.0, 0.0, 1.5),
            UnitQuaternion::from_euler_angles(0.0, 5f64.to_radians(), 0.0),
        );
        let rig = [RigSensor::at_xy(0.0, 0.0), RigSensor::at_xy(0.1, 0.0)];
        let rays: Vec<_> = rig
            .iter()
            .map(|s| cone_rays(&s.direction, 2.3f64.to_radians()))
            .collect();
        let half_black: Vec<f32> = rays[0]
            .iter()
            .map(|r| if r.x > 0.0 { 1.0 } else { 0.05 })
            .collect();
        let samples: crate::apriltag::FootprintSamples = vec![Some(half_black.clone()), None];
        let axis: Vec<f64> = rig
            .iter()
            .map(|s| crate::time_offset::beam_range(&pose, &s.position, &s.direction).unwrap())
            .collect();
        let got = expected_ranges(&pose, &rig, &rays, Some(&samples));
        let plane =
            DeckPlane::from_point_normal(pose.translation.vector, pose.rotation * Vector3::z())
                .unwrap();
        let bias = bias_m(&plane, &rig[0], &rays[0], &half_black).unwrap();
        assert!(bias.abs() > 5e-4, "{bias}");
        assert!((got[0].unwrap() - (axis[0] + bias)).abs() < 1e-12);
        assert_eq!(got[1], Some(axis[1]), "no samples: the axis range");
        // Not told the footprint (no rays), or no samples at all: the axis ranges.
        let plain = expected_ranges(&pose, &rig, &[], Some(&samples));
        assert_eq!(plain, vec![Some(axis[0]), Some(axis[1])]);
        assert_eq!(expected_ranges(&pose, &rig, &rays, None), plain);
    }
}
