//! Frame chain camera → body FRD → local NED, and the LANDING_TARGET angles (docs/conventions.md, docs/mavlink.md).
//! No paper equations: p_body = R_cb·t_cam + offset, p_ned = p_vehicle + R_nb·p_body.

use crate::config::MountConfig;
use nalgebra::{Isometry3, Matrix3, Rotation3, Translation3, UnitQuaternion, Vector3};

/// Camera → body FRD for the default mount: looking down, image top toward the nose.
///
/// Camera x (image right) = body right (+y), camera y (image down) = body backward (−x),
/// camera z (optical axis) = body down (+z): a +90° rotation about body z.
pub fn default_downward_camera() -> UnitQuaternion<f64> {
    let m = Matrix3::new(
        0.0, -1.0, 0.0, //
        1.0, 0.0, 0.0, //
        0.0, 0.0, 1.0,
    );
    UnitQuaternion::from_rotation_matrix(&Rotation3::from_matrix_unchecked(m))
}

/// Body → NED from Euler angles as ATTITUDE carries them (R = Rz(yaw)·Ry(pitch)·Rx(roll)).
pub fn attitude_from_euler(roll: f64, pitch: f64, yaw: f64) -> UnitQuaternion<f64> {
    UnitQuaternion::from_euler_angles(roll, pitch, yaw)
}

/// Hamilton quaternion as `[w, x, y, z]`, in f32 for the wire.
pub fn quat_wxyz_f32(q: &UnitQuaternion<f64>) -> [f32; 4] {
    let q = q.quaternion();
    [q.w as f32, q.i as f32, q.j as f32, q.k as f32]
}

/// Where the camera sits on the vehicle.
#[derive(Debug, Clone, PartialEq)]
pub struct Mount {
    /// Rotation taking camera-frame vectors into body FRD.
    pub body_from_camera: UnitQuaternion<f64>,
    /// Camera optical centre in body FRD, metres.
    pub offset_body_m: Vector3<f64>,
}

impl Default for Mount {
    fn default() -> Self {
        Mount {
            body_from_camera: default_downward_camera(),
            offset_body_m: Vector3::zeros(),
        }
    }
}

impl Mount {
    /// The mount a [`MountConfig`] describes (tilt applied in body axes after the default mount).
    pub fn from_config(c: &MountConfig) -> Self {
        let [r, p, y] = c.rpy_deg.map(f64::to_radians);
        let tilt = UnitQuaternion::from_euler_angles(r, p, y);
        Mount {
            body_from_camera: tilt * default_downward_camera(),
            offset_body_m: Vector3::from(c.offset_m),
        }
    }

    /// The tag's pose relative to the camera, expressed in body FRD axes (rotation only, no
    /// lever arm): the line of sight ArduPilot expects, since it adds PLND_CAM_POS itself.
    pub fn tag_from_camera_in_body_axes(&self, tag_in_camera: &Isometry3<f64>) -> Isometry3<f64> {
        Isometry3::from_parts(Translation3::identity(), self.body_from_camera) * tag_in_camera
    }

    /// The tag's pose in body FRD, given its pose in the camera frame (tag → camera).
    pub fn tag_in_body(&self, tag_in_camera: &Isometry3<f64>) -> Isometry3<f64> {
        let camera_in_body = Isometry3::from_parts(
            Translation3::from(self.offset_body_m),
            self.body_from_camera,
        );
        camera_in_body * tag_in_camera
    }
}

/// The vehicle's pose in the local NED frame at one instant.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct VehiclePose {
    /// Body FRD → NED rotation.
    pub attitude: UnitQuaternion<f64>,
    /// Vehicle origin in local NED, metres (EKF origin).
    pub position_ned_m: Vector3<f64>,
}

impl VehiclePose {
    /// The tag's absolute pose in local NED, given its pose in body FRD.
    pub fn tag_in_ned(&self, tag_in_body: &Isometry3<f64>) -> Isometry3<f64> {
        let body_in_ned =
            Isometry3::from_parts(Translation3::from(self.position_ned_m), self.attitude);
        body_in_ned * tag_in_body
    }
}

/// LANDING_TARGET `angle_x = atan2(y, z)`, `angle_y = atan2(−x, z)` of a body-FRD point.
///
/// These invert ArduPilot's angle path, which rebuilds the line of sight as
/// `(−tan(angle_y), tan(angle_x), 1)`.
pub fn line_of_sight_angles(p_body: &Vector3<f64>) -> (f64, f64) {
    (p_body.y.atan2(p_body.z), (-p_body.x).atan2(p_body.z))
}

/// Angular size of a square tag (edge `size_m`) as seen by the camera, radians (x, y).
///
/// The extent of the four corners' angles atan2(x, z) and atan2(y, z) in the camera
/// frame, so a tilted tag shrinks along its tilt.
pub fn tag_angular_size(tag_in_camera: &Isometry3<f64>, size_m: f64) -> (f64, f64) {
    let h = size_m / 2.0;
    let mut ax = (f64::INFINITY, f64::NEG_INFINITY);
    let mut ay = (f64::INFINITY, f64::NEG_INFINITY);
    for (sx, sy) in [(-h, -h), (h, -h), (h, h), (-h, h)] {
        let c = tag_in_camera * nalgebra::Point3::new(sx, sy, 0.0);
        let (a, b) = (c.x.atan2(c.z), c.y.atan2(c.z));
        ax = (ax.0.min(a), ax.1.max(a));
        ay = (ay.0.min(b), ay.1.max(b));
    }
    (ax.1 - ax.0, ay.1 - ay.0)
}

/// Standard deviations along body axes of a diagonal camera-frame covariance (σ_x, σ_y, σ_z).
pub fn rotate_std(body_from_camera: &UnitQuaternion<f64>, std_cam: &[f64; 3]) -> [f64; 3] {
    let r = body_from_camera.to_rotation_matrix().into_inner();
    let cov = Matrix3::from_diagonal(&Vector3::from(std_cam.map(|s| s * s)));
    let b = r * cov * r.transpose();
    [b[(0, 0)].sqrt(), b[(1, 1)].sqrt(), b[(2, 2)].sqrt()]
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::f64::consts::FRAC_PI_2;

    fn close(a: &Vector3<f64>, b: [f64; 3], tol: f64) {
        let b = Vector3::from(b);
        assert!((a - b).norm() < tol, "{a:?} != {b:?}");
    }

    fn at(t: [f64; 3]) -> Isometry3<f64> {
        Isometry3::translation(t[0], t[1], t[2])
    }

    #[test]
    fn default_mount_maps_image_right_to_body_right_and_image_down_to_backward() {
        let m = Mount::default();
        // Camera x (image right) → body +y; camera y (image down, toward the tail) → body −x.
        close(&(m.body_from_camera * Vector3::x()), [0.0, 1.0, 0.0], 1e-12);
        close(
            &(m.body_from_camera * Vector3::y()),
            [-1.0, 0.0, 0.0],
            1e-12,
        );
        close(&(m.body_from_camera * Vector3::z()), [0.0, 0.0, 1.0], 1e-12);
        // Tag 0.1 m image-right, 0.2 m image-down, 2 m below: 0.2 m behind, 0.1 m right, 2 m down.
        let p = m.tag_in_body(&at([0.1, 0.2, 2.0])).translation.vector;
        close(&p, [-0.2, 0.1, 2.0], 1e-12);
        let (ax, ay) = line_of_sight_angles(&p);
        assert!((ax - (0.1f64 / 2.0).atan()).abs() < 1e-12);
        assert!((ay - (0.2f64 / 2.0).atan()).abs() < 1e-12);
    }

    #[test]
    fn ardupilot_rebuilds_our_line_of_sight_from_the_angles() {
        // AC_PrecLand's angle path: (−tan(angle_y), tan(angle_x), 1) must point at the target.
        let p = Vector3::new(0.7, -0.4, 3.0);
        let (ax, ay) = line_of_sight_angles(&p);
        let los = Vector3::new(-ay.tan(), ax.tan(), 1.0);
        close(
            &(los.normalize()),
            [p.x / p.norm(), p.y / p.norm(), p.z / p.norm()],
            1e-12,
        );
    }

    #[test]
    fn camera_pitched_forward_30_degrees() {
        let m = Mount::from_config(&MountConfig {
            rpy_deg: [0.0, 30.0, 0.0],
            offset_m: [0.0; 3],
        });
        // On the optical axis at 2 m: 2·sin30 = 1 m ahead, 2·cos30 = 1.732 m down.
        let p = m.tag_in_body(&at([0.0, 0.0, 2.0])).translation.vector;
        close(&p, [1.0, 0.0, 3f64.sqrt()], 1e-12);
        // Image right is still body right.
        let p = m.tag_in_body(&at([0.5, 0.0, 0.0])).translation.vector;
        close(&p, [0.0, 0.5, 0.0], 1e-12);
        // Image top (−y) points forward and up, 30° above the horizontal.
        close(
            &(m.body_from_camera * -Vector3::y()),
            [0.75f64.sqrt(), 0.0, -0.5],
            1e-12,
        );
    }

    #[test]
    fn camera_rolled_left_and_yawed() {
        // Roll +90°: optical axis to the left (−y body).
        let m = Mount::from_config(&MountConfig {
            rpy_deg: [90.0, 0.0, 0.0],
            offset_m: [0.0; 3],
        });
        close(
            &(m.body_from_camera * Vector3::z()),
            [0.0, -1.0, 0.0],
            1e-12,
        );
        // Yaw +90° about the optical axis: image top turns from the nose to the right wing.
        let m = Mount::from_config(&MountConfig {
            rpy_deg: [0.0, 0.0, 90.0],
            offset_m: [0.0; 3],
        });
        close(
            &(m.body_from_camera * -Vector3::y()),
            [0.0, 1.0, 0.0],
            1e-12,
        );
    }

    #[test]
    fn offset_camera_adds_its_lever_arm() {
        let m = Mount::from_config(&MountConfig {
            rpy_deg: [0.0; 3],
            offset_m: [0.1, -0.05, 0.08],
        });
        let p = m.tag_in_body(&at([0.0, 0.0, 2.0])).translation.vector;
        close(&p, [0.1, -0.05, 2.08], 1e-12);
        let p = m.tag_in_body(&at([0.3, 0.0, 1.0])).translation.vector;
        close(&p, [0.1, 0.25, 1.08], 1e-12);
        // The camera-relative line of sight ignores the lever arm.
        let p = m
            .tag_from_camera_in_body_axes(&at([0.3, 0.0, 1.0]))
            .translation
            .vector;
        close(&p, [0.0, 0.3, 1.0], 1e-12);
    }

    #[test]
    fn vehicle_yawed_90_degrees_east() {
        // Heading east (yaw +90°): body forward = east, body right = south.
        let v = VehiclePose {
            attitude: attitude_from_euler(0.0, 0.0, FRAC_PI_2),
            position_ned_m: Vector3::new(10.0, 5.0, -3.0),
        };
        let body = Mount::default().tag_in_body(&at([0.1, 0.2, 3.0]));
        // Body (−0.2, 0.1, 3): 0.2 m west and 0.1 m south of the vehicle, 3 m below.
        let p = v.tag_in_ned(&body).translation.vector;
        close(&p, [10.0 - 0.1, 5.0 - 0.2, 0.0], 1e-12);
    }

    #[test]
    fn vehicle_pitched_nose_up_moves_a_target_below_ahead() {
        // Nose up 10°: the belly faces forward, so a target along body z lies ahead (north).
        let th = 10f64.to_radians();
        let v = VehiclePose {
            attitude: attitude_from_euler(0.0, th, 0.0),
            position_ned_m: Vector3::zeros(),
        };
        let p = v.tag_in_ned(&at([0.0, 0.0, 2.0])).translation.vector;
        close(&p, [2.0 * th.sin(), 0.0, 2.0 * th.cos()], 1e-12);
    }

    #[test]
    fn level_tag_under_level_camera_has_orientation_of_the_mount() {
        let m = Mount::default();
        let body = m.tag_in_body(&at([0.0, 0.0, 2.0]));
        // Tag x (image right) = body right, tag y = body backward: the mount rotation itself.
        let q = body.rotation;
        assert!(q.angle_to(&default_downward_camera()) < 1e-12);
        let w = quat_wxyz_f32(&q);
        let h = std::f32::consts::FRAC_1_SQRT_2;
        for (a, b) in w.iter().zip([h, 0.0, 0.0, h]) {
            assert!((a - b).abs() < 1e-6, "{w:?}");
        }
    }

    #[test]
    fn angular_size_of_a_facing_tag() {
        // 0.2 m tag at 2 m straight ahead: each side spans 2·atan(0.1/2).
        let (sx, sy) = tag_angular_size(&at([0.0, 0.0, 2.0]), 0.2);
        let want = 2.0 * (0.05f64).atan();
        assert!((sx - want).abs() < 1e-12 && (sy - want).abs() < 1e-12);
        // Tilted 60° about the tag's x axis: the y extent shrinks, x stays nearly the same.
        let tilted = Isometry3::from_parts(
            Translation3::new(0.0, 0.0, 2.0),
            UnitQuaternion::from_euler_angles(60f64.to_radians(), 0.0, 0.0),
        );
        let (sx2, sy2) = tag_angular_size(&tilted, 0.2);
        assert!(sy2 < 0.6 * want && sy2 > 0.4 * want, "{sy2} vs {want}");
        assert!((sx2 - want).abs() < 0.05 * want);
    }

    #[test]
    fn std_rotates_with_the_mount() {
        let s = rotate_std(&default_downward_camera(), &[0.01, 0.02, 0.03]);
        // camera x ↔ body y, camera y ↔ body x.
        for (a, b) in s.iter().zip([0.02, 0.01, 0.03]) {
            assert!((a - b).abs() < 1e-12, "{s:?}");
        }
    }

    mod props {
        use super::*;
        use proptest::prelude::*;

        fn pose() -> impl Strategy<Value = Isometry3<f64>> {
            (
                -1.0..1.0f64,
                -1.0..1.0f64,
                0.3..10.0f64,
                -3.2..3.2f64,
                -0.8..0.8f64,
                -0.8..0.8f64,
            )
                .prop_map(|(x, y, z, yaw, pitch, roll)| {
                    Isometry3::from_parts(
                        Translation3::new(x, y, z),
                        UnitQuaternion::from_euler_angles(roll, pitch, yaw),
                    )
                })
        }

        proptest! {
            #[test]
            fn chain_preserves_distances_and_inverts(
                tag in pose(),
                rpy in prop::array::uniform3(-90.0..90.0f64),
                off in prop::array::uniform3(-0.5..0.5f64),
                att in prop::array::uniform3(-3.0..3.0f64),
                pos in prop::array::uniform3(-50.0..50.0f64),
            ) {
                let m = Mount::from_config(&MountConfig { rpy_deg: rpy, offset_m: off });
                let los = m.tag_from_camera_in_body_axes(&tag).translation.vector;
                // A rotation: the camera's range to the tag is unchanged.
                prop_assert!((los.norm() - tag.translation.vector.norm()).abs() < 1e-9);
                let body = m.tag_in_body(&tag);
                prop_assert!((body.translation.vector - los - Vector3::from(off)).norm() < 1e-9);
                let v = VehiclePose {
                    attitude: attitude_from_euler(att[0], att[1], att[2]),
                    position_ned_m: Vector3::from(pos),
                };
                let ned = v.tag_in_ned(&body);
                // Undo the chain by hand: back to the camera frame.
                let back = m.body_from_camera.inverse()
                    * (v.attitude.inverse() * (ned.translation.vector - v.position_ned_m)
                        - m.offset_body_m);
                prop_assert!((back - tag.translation.vector).norm() < 1e-9);
                prop_assert!(ned.rotation.angle_to(&(v.attitude * m.body_from_camera * tag.rotation)) < 1e-9);
            }

            #[test]
            fn angles_rebuild_the_line_of_sight(x in -5.0..5.0f64, y in -5.0..5.0f64, z in 0.1..10.0f64) {
                let p = Vector3::new(x, y, z);
                let (ax, ay) = line_of_sight_angles(&p);
                let los = Vector3::new(-ay.tan(), ax.tan(), 1.0).normalize();
                prop_assert!((los - p.normalize()).norm() < 1e-9);
            }
        }
    }
}
