//! Tag pose in the camera frame and the docs/conventions.md angle conventions.
//! Quaternions are (w, x, y, z), Hamilton, rotating tag-frame vectors into the camera frame.

use nalgebra::{Isometry3, Quaternion, Rotation3, Translation3, UnitQuaternion, Vector3};

/// Rigid transform tag → camera: `p_cam = R · p_tag + t`, t = tag centre in the camera frame.
pub type Pose = Isometry3<f64>;

/// Build a pose from a translation (m) and a (w, x, y, z) quaternion (normalised here).
pub fn pose_from_parts(t: [f64; 3], q_wxyz: [f64; 4]) -> Pose {
    let q = UnitQuaternion::from_quaternion(Quaternion::new(
        q_wxyz[0], q_wxyz[1], q_wxyz[2], q_wxyz[3],
    ));
    Isometry3::from_parts(Translation3::new(t[0], t[1], t[2]), q)
}

/// The (w, x, y, z) quaternion of a pose, sign fixed so that w ≥ 0.
pub fn quat_wxyz(pose: &Pose) -> [f64; 4] {
    let q = pose.rotation.quaternion();
    let s = if q.w < 0.0 { -1.0 } else { 1.0 };
    [s * q.w, s * q.i, s * q.j, s * q.k]
}

/// Roll, pitch, yaw (radians) with R = Rz(yaw)·Ry(pitch)·Rx(roll) (docs/conventions.md).
pub fn euler_rpy(r: &UnitQuaternion<f64>) -> [f64; 3] {
    let (roll, pitch, yaw) = r.euler_angles();
    [roll, pitch, yaw]
}

/// Rotation from roll, pitch, yaw (radians), R = Rz(yaw)·Ry(pitch)·Rx(roll).
pub fn from_euler_rpy(roll: f64, pitch: f64, yaw: f64) -> UnitQuaternion<f64> {
    UnitQuaternion::from_euler_angles(roll, pitch, yaw)
}

/// Per-axis angle error (roll, pitch, yaw) of `est` against `truth`, wrapped to (−π, π].
pub fn euler_error(est: &UnitQuaternion<f64>, truth: &UnitQuaternion<f64>) -> [f64; 3] {
    let a = euler_rpy(est);
    let b = euler_rpy(truth);
    let w = |d: f64| {
        let mut d = d % std::f64::consts::TAU;
        if d > std::f64::consts::PI {
            d -= std::f64::consts::TAU;
        } else if d <= -std::f64::consts::PI {
            d += std::f64::consts::TAU;
        }
        d
    };
    [w(a[0] - b[0]), w(a[1] - b[1]), w(a[2] - b[2])]
}

/// Angle (radians) between two rotations.
pub fn rotation_angle_between(a: &UnitQuaternion<f64>, b: &UnitQuaternion<f64>) -> f64 {
    a.angle_to(b)
}

/// Tilt (radians) of the tag's z axis relative to the camera's optical axis.
pub fn tilt(pose: &Pose) -> f64 {
    let n = pose.rotation * Vector3::z();
    n.z.clamp(-1.0, 1.0).acos()
}

/// Rotation matrix of a pose.
pub fn rotation_matrix(pose: &Pose) -> Rotation3<f64> {
    pose.rotation.to_rotation_matrix()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn euler_order_is_zyx() {
        let (r, p, y) = (0.1, -0.2, 0.3);
        let q = from_euler_rpy(r, p, y);
        let m = UnitQuaternion::from_axis_angle(&Vector3::z_axis(), y)
            * UnitQuaternion::from_axis_angle(&Vector3::y_axis(), p)
            * UnitQuaternion::from_axis_angle(&Vector3::x_axis(), r);
        assert!(q.angle_to(&m) < 1e-12);
        let e = euler_rpy(&q);
        assert!((e[0] - r).abs() < 1e-12 && (e[1] - p).abs() < 1e-12 && (e[2] - y).abs() < 1e-12);
    }

    #[test]
    fn quaternion_parts_round_trip() {
        let p = pose_from_parts([0.1, 0.2, 1.5], [0.9, 0.1, -0.2, 0.3]);
        let q = quat_wxyz(&p);
        let p2 = pose_from_parts([0.1, 0.2, 1.5], q);
        assert!(p.rotation.angle_to(&p2.rotation) < 1e-12);
        assert!((q[0] * q[0] + q[1] * q[1] + q[2] * q[2] + q[3] * q[3] - 1.0).abs() < 1e-12);
    }
}
