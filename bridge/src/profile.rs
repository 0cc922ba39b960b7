//! Per-autopilot encoders: LANDING_TARGET (ArduPilot, PX4), TARGET_RELATIVE (PX4 VTE), DISTANCE_SENSOR.
//! No paper equations; field meanings are pinned in docs/mavlink.md and /shared/autopilot-notes.md.

use crate::config::{BridgeConfig, Degradation, Profile};
use crate::frames::{
    line_of_sight_angles, quat_wxyz_f32, rotate_std, tag_angular_size, Mount, VehiclePose,
};
use mavlink::dialects::development::{
    LandingTargetType, MavBool, MavDistanceSensor, MavFrame, MavMessage, MavSensorOrientation,
    TargetObsFrame, DISTANCE_SENSOR_DATA, LANDING_TARGET_DATA, TARGET_RELATIVE_DATA,
};
use nalgebra::{Isometry3, UnitQuaternion, Vector3};

/// One estimate of the landing tag, as the estimator hands it to the bridge.
#[derive(Debug, Clone, PartialEq)]
pub struct TargetEstimate {
    /// Image capture time, our monotonic seconds since the run's start.
    pub capture_t_s: f64,
    /// Tag pose in the camera frame (tag → camera; docs/conventions.md axes).
    pub tag_in_camera: Isometry3<f64>,
    /// The estimator's own validity flag.
    pub valid: bool,
    /// How degraded the estimate is.
    pub degradation: Degradation,
    /// Fused downward range, metres (for DISTANCE_SENSOR when enabled).
    pub range_m: Option<f64>,
    /// Position standard deviation along the camera axes, metres.
    pub pos_std_cam_m: Option<[f64; 3]>,
    /// Yaw (about the optical axis) standard deviation, radians.
    pub yaw_std_rad: Option<f64>,
    /// Tag edge length, metres (for size_x / size_y).
    pub tag_size_m: Option<f64>,
}

impl TargetEstimate {
    /// A valid nominal estimate with no covariance, range or tag size.
    pub fn new(capture_t_s: f64, tag_in_camera: Isometry3<f64>) -> Self {
        TargetEstimate {
            capture_t_s,
            tag_in_camera,
            valid: true,
            degradation: Degradation::Nominal,
            range_m: None,
            pos_std_cam_m: None,
            yaw_std_rad: None,
            tag_size_m: None,
        }
    }
}

/// Microseconds of our clock, as `time_usec` / `timestamp` carry it.
pub fn usec(t_s: f64) -> u64 {
    (t_s * 1e6).round().max(0.0) as u64
}

fn landing_target_common(
    cfg: &BridgeConfig,
    est: &TargetEstimate,
    line_of_sight_body: &Vector3<f64>,
) -> LANDING_TARGET_DATA {
    let los = line_of_sight_body;
    let (angle_x, angle_y) = line_of_sight_angles(los);
    let (size_x, size_y) = est
        .tag_size_m
        .map_or((0.0, 0.0), |s| tag_angular_size(&est.tag_in_camera, s));
    LANDING_TARGET_DATA {
        time_usec: usec(est.capture_t_s),
        angle_x: angle_x as f32,
        angle_y: angle_y as f32,
        // ArduPilot divides (x, y, z) by `distance` to get its unit line of sight.
        distance: los.norm() as f32,
        size_x: size_x as f32,
        size_y: size_y as f32,
        target_num: cfg.target_num,
        frame: MavFrame::MAV_FRAME_BODY_FRD,
        x: los.x as f32,
        y: los.y as f32,
        z: los.z as f32,
        q: [1.0, 0.0, 0.0, 0.0],
        mavtype: LandingTargetType::LANDING_TARGET_TYPE_VISION_FIDUCIAL,
        position_valid: MavBool::MAV_BOOL_TRUE,
    }
}

/// ArduPilot: LANDING_TARGET in MAV_FRAME_BODY_FRD; x y z = the camera → tag vector in body
/// axes (ArduPilot adds PLND_CAM_POS itself), distance = |xyz|, angles, q in body FRD.
pub fn ardupilot_landing_target(
    cfg: &BridgeConfig,
    mount: &Mount,
    est: &TargetEstimate,
) -> MavMessage {
    let rel = mount.tag_from_camera_in_body_axes(&est.tag_in_camera);
    let mut m = landing_target_common(cfg, est, &rel.translation.vector);
    m.q = quat_wxyz_f32(&rel.rotation);
    MavMessage::LANDING_TARGET(m)
}

/// PX4: LANDING_TARGET in MAV_FRAME_LOCAL_NED with the target's absolute position
/// (vehicle position + attitude · (lever arm + camera → tag)) and orientation; angles and
/// distance still describe the camera's line of sight in body axes.
pub fn px4_landing_target(
    cfg: &BridgeConfig,
    mount: &Mount,
    vehicle: &VehiclePose,
    est: &TargetEstimate,
) -> MavMessage {
    let rel = mount.tag_from_camera_in_body_axes(&est.tag_in_camera);
    let ned = vehicle.tag_in_ned(&mount.tag_in_body(&est.tag_in_camera));
    let mut m = landing_target_common(cfg, est, &rel.translation.vector);
    let p = ned.translation.vector;
    m.frame = MavFrame::MAV_FRAME_LOCAL_NED;
    m.x = p.x as f32;
    m.y = p.y as f32;
    m.z = p.z as f32;
    m.q = quat_wxyz_f32(&ned.rotation);
    MavMessage::LANDING_TARGET(m)
}

/// PX4 VTE: TARGET_RELATIVE in body FRD, q_sensor = body → NED attitude at the image time.
pub fn px4_vte_target_relative(
    cfg: &BridgeConfig,
    mount: &Mount,
    attitude: &UnitQuaternion<f64>,
    est: &TargetEstimate,
) -> MavMessage {
    let body = mount.tag_in_body(&est.tag_in_camera);
    let p = body.translation.vector;
    let std_cam = est.pos_std_cam_m.unwrap_or([cfg.vte_default_pos_std_m; 3]);
    let std_body = rotate_std(&mount.body_from_camera, &std_cam);
    let yaw_std = est
        .yaw_std_rad
        .unwrap_or(cfg.vte_default_yaw_std_deg.to_radians());
    MavMessage::TARGET_RELATIVE(TARGET_RELATIVE_DATA {
        timestamp: usec(est.capture_t_s),
        x: p.x as f32,
        y: p.y as f32,
        z: p.z as f32,
        pos_std: std_body.map(|s| s as f32),
        yaw_std: yaw_std as f32,
        q_target: quat_wxyz_f32(&body.rotation),
        q_sensor: quat_wxyz_f32(attitude),
        id: cfg.target_num,
        frame: TargetObsFrame::TARGET_OBS_FRAME_BODY_FRD,
        mavtype: LandingTargetType::LANDING_TARGET_TYPE_VISION_FIDUCIAL,
    })
}

/// One fused downward range as DISTANCE_SENSOR (ROTATION_PITCH_270), stamped in our clock.
pub fn distance_sensor(cfg: &BridgeConfig, capture_t_s: f64, range_m: f64) -> MavMessage {
    let cm = (range_m * 100.0).round().clamp(0.0, u16::MAX as f64) as u16;
    MavMessage::DISTANCE_SENSOR(DISTANCE_SENSOR_DATA {
        time_boot_ms: (capture_t_s * 1e3).round().clamp(0.0, u32::MAX as f64) as u32,
        min_distance: cfg.distance_min_cm,
        max_distance: cfg.distance_max_cm,
        current_distance: cm,
        mavtype: MavDistanceSensor::MAV_DISTANCE_SENSOR_LASER,
        id: 0,
        orientation: MavSensorOrientation::MAV_SENSOR_ROTATION_PITCH_270,
        covariance: u8::MAX,
        ..Default::default()
    })
}

/// Whether every float of a target message is finite (LANDING_TARGET, TARGET_RELATIVE).
pub fn all_finite(msg: &MavMessage) -> bool {
    match msg {
        MavMessage::LANDING_TARGET(d) => [
            d.angle_x, d.angle_y, d.distance, d.size_x, d.size_y, d.x, d.y, d.z,
        ]
        .iter()
        .chain(&d.q)
        .all(|v| v.is_finite()),
        MavMessage::TARGET_RELATIVE(d) => [d.x, d.y, d.z, d.yaw_std]
            .iter()
            .chain(&d.pos_std)
            .chain(&d.q_target)
            .chain(&d.q_sensor)
            .all(|v| v.is_finite()),
        _ => true,
    }
}

/// The profile's target message (vehicle state only used by the PX4 profiles).
pub fn encode(
    cfg: &BridgeConfig,
    mount: &Mount,
    vehicle: Option<&VehiclePose>,
    attitude: Option<&UnitQuaternion<f64>>,
    est: &TargetEstimate,
) -> Option<MavMessage> {
    match cfg.profile {
        Profile::Ardupilot => Some(ardupilot_landing_target(cfg, mount, est)),
        Profile::Px4 => vehicle.map(|v| px4_landing_target(cfg, mount, v, est)),
        Profile::Px4Vte => attitude.map(|q| px4_vte_target_relative(cfg, mount, q, est)),
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::config::MountConfig;
    use crate::frames::attitude_from_euler;
    use mavlink::{MavHeader, MavlinkVersion};
    use nalgebra::Translation3;

    fn est(t: [f64; 3]) -> TargetEstimate {
        TargetEstimate {
            tag_size_m: Some(0.3),
            ..TargetEstimate::new(12.345678, Isometry3::translation(t[0], t[1], t[2]))
        }
    }

    fn lt(m: MavMessage) -> LANDING_TARGET_DATA {
        match m {
            MavMessage::LANDING_TARGET(d) => d,
            other => panic!("{other:?}"),
        }
    }

    #[test]
    fn ardupilot_fields() {
        let cfg = BridgeConfig::default();
        let d = lt(ardupilot_landing_target(
            &cfg,
            &Mount::default(),
            &est([0.3, -0.4, 2.0]),
        ));
        assert_eq!(d.frame, MavFrame::MAV_FRAME_BODY_FRD);
        assert_eq!(d.position_valid, MavBool::MAV_BOOL_TRUE);
        assert_eq!(
            d.mavtype,
            LandingTargetType::LANDING_TARGET_TYPE_VISION_FIDUCIAL
        );
        assert_eq!(d.time_usec, 12_345_678);
        // Camera (0.3, −0.4, 2) → body (0.4, 0.3, 2).
        assert!((d.x - 0.4).abs() < 1e-6 && (d.y - 0.3).abs() < 1e-6 && (d.z - 2.0).abs() < 1e-6);
        let r = (0.16f32 + 0.09 + 4.0).sqrt();
        assert!((d.distance - r).abs() < 1e-6);
        assert!((d.angle_x - 0.3f32.atan2(2.0)).abs() < 1e-6);
        assert!((d.angle_y - (-0.4f32).atan2(2.0)).abs() < 1e-6);
        assert!(d.size_x > 0.1 && d.size_x < 0.16, "{}", d.size_x);
    }

    #[test]
    fn px4_fields_are_absolute_local_ned() {
        let cfg = BridgeConfig {
            profile: Profile::Px4,
            ..Default::default()
        };
        let v = VehiclePose {
            attitude: attitude_from_euler(0.0, 0.0, std::f64::consts::FRAC_PI_2),
            position_ned_m: Vector3::new(10.0, 5.0, -3.0),
        };
        let d = lt(px4_landing_target(
            &cfg,
            &Mount::default(),
            &v,
            &est([0.1, 0.2, 3.0]),
        ));
        assert_eq!(d.frame, MavFrame::MAV_FRAME_LOCAL_NED);
        assert!((d.x - 9.9).abs() < 1e-5 && (d.y - 4.8).abs() < 1e-5 && d.z.abs() < 1e-5);
    }

    #[test]
    fn vte_fields_rotate_std_into_body() {
        let cfg = BridgeConfig {
            profile: Profile::Px4Vte,
            ..Default::default()
        };
        let mount = Mount::from_config(&MountConfig::default());
        let mut e = est([0.1, 0.2, 3.0]);
        e.pos_std_cam_m = Some([0.01, 0.02, 0.05]);
        let att = attitude_from_euler(0.1, -0.2, 1.0);
        match px4_vte_target_relative(&cfg, &mount, &att, &e) {
            MavMessage::TARGET_RELATIVE(d) => {
                assert_eq!(d.frame, TargetObsFrame::TARGET_OBS_FRAME_BODY_FRD);
                assert!((d.x + 0.2).abs() < 1e-6 && (d.y - 0.1).abs() < 1e-6);
                assert!((d.pos_std[0] - 0.02).abs() < 1e-6 && (d.pos_std[1] - 0.01).abs() < 1e-6);
                assert_eq!(d.q_sensor, quat_wxyz_f32(&att));
                assert!((d.yaw_std - 5f32.to_radians()).abs() < 1e-6);
            }
            other => panic!("{other:?}"),
        }
    }

    #[test]
    fn extension_fields_reach_the_wire_untruncated() {
        // position_valid = 1 is the last payload byte, so no zero truncation can drop it:
        // the MAVLink 2 payload must be the full 60 bytes (30 without the extensions).
        let cfg = BridgeConfig::default();
        let msg = ardupilot_landing_target(&cfg, &Mount::default(), &est([0.0, 0.0, 2.0]));
        let mut buf = Vec::new();
        mavlink::write_versioned_msg(&mut buf, MavlinkVersion::V2, MavHeader::default(), &msg)
            .unwrap();
        assert_eq!(buf[0], 0xFD);
        assert_eq!(buf[1], 60, "payload length");
        assert_eq!(u32::from_le_bytes([buf[7], buf[8], buf[9], 0]), 149);
        assert_eq!(buf[10 + 59], 1, "position_valid is the last byte");
        // And it decodes back to the same fields.
        let mut r = mavlink::MavlinkReader::new(&buf[..]);
        let (_, back) = r.read_any_message::<MavMessage>().unwrap();
        assert_eq!(lt(back), lt(msg));
    }

    #[test]
    fn tilted_camera_offset_mount_in_the_message() {
        let cfg = BridgeConfig {
            mount: MountConfig {
                rpy_deg: [0.0, 30.0, 0.0],
                offset_m: [0.1, 0.0, 0.05],
            },
            ..Default::default()
        };
        let mount = Mount::from_config(&cfg.mount);
        let e = TargetEstimate::new(
            1.0,
            Isometry3::from_parts(Translation3::new(0.0, 0.0, 2.0), UnitQuaternion::identity()),
        );
        // ArduPilot: camera → tag in body axes, the lever arm left to PLND_CAM_POS.
        let d = lt(ardupilot_landing_target(&cfg, &mount, &e));
        assert!((d.x - 1.0).abs() < 1e-6, "{}", d.x);
        assert!((d.z - 3f32.sqrt()).abs() < 1e-6, "{}", d.z);
        assert!((d.distance - 2.0).abs() < 1e-6);
        assert_eq!((d.size_x, d.size_y), (0.0, 0.0));
        // PX4 (absolute NED, level vehicle at the origin heading north): lever arm included.
        let v = VehiclePose {
            attitude: UnitQuaternion::identity(),
            position_ned_m: Vector3::zeros(),
        };
        let d = lt(px4_landing_target(&cfg, &mount, &v, &e));
        assert!((d.x - 1.1).abs() < 1e-6, "{}", d.x);
        assert!((d.z - (3f32.sqrt() + 0.05)).abs() < 1e-6, "{}", d.z);
        assert!(
            (d.distance - 2.0).abs() < 1e-6,
            "distance is the camera's line of sight"
        );
    }
}
