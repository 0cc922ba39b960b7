//! What arrives over MAVLink is untrusted: NaN or huge attitudes and positions, time going
//! backwards, TIMESYNC garbage, floods, other systems. Whatever comes in, the bridge must not
//! panic and must never put a non-finite or invalid target on the wire (issue 8, docs/mavlink.md).

use crhf_bridge::dialect::{
    MavAutopilot, MavBool, MavMessage, MavType, ATTITUDE_DATA, ATTITUDE_QUATERNION_DATA,
    HEARTBEAT_DATA, LOCAL_POSITION_NED_DATA, TIMESYNC_DATA,
};
use crhf_bridge::mavlink::MavHeader;
use crhf_bridge::{BridgeConfig, BridgeCore, Outgoing, Profile, TargetEstimate};
use nalgebra::{Isometry3, Translation3, UnitQuaternion};
use proptest::prelude::*;

/// A hostile f32: mostly ordinary, often extreme.
fn wild_f32() -> impl Strategy<Value = f32> {
    prop_oneof![
        4 => -10.0f32..10.0,
        1 => Just(f32::NAN),
        1 => Just(f32::INFINITY),
        1 => Just(f32::NEG_INFINITY),
        1 => Just(f32::MAX),
        1 => Just(-f32::MAX),
        1 => Just(f32::MIN_POSITIVE),
        1 => any::<f32>(),
    ]
}

/// One incoming message from the autopilot (sysid 1, compid 1) or a stranger.
fn incoming() -> impl Strategy<Value = (MavHeader, MavMessage)> {
    let header = prop_oneof![
        4 => Just((1u8, 1u8)),
        1 => (any::<u8>(), any::<u8>()),
    ]
    .prop_map(|(s, c)| MavHeader {
        system_id: s as u32,
        component_id: c,
        sequence: 0,
    });
    let time_ms = prop_oneof![Just(0u32), 0u32..100_000, Just(u32::MAX)];
    let msg = prop_oneof![
        Just(MavMessage::HEARTBEAT(HEARTBEAT_DATA {
            mavtype: MavType::MAV_TYPE_QUADROTOR,
            autopilot: MavAutopilot::MAV_AUTOPILOT_PX4,
            ..Default::default()
        })),
        (time_ms.clone(), wild_f32(), wild_f32(), wild_f32()).prop_map(|(t, r, p, y)| {
            MavMessage::ATTITUDE(ATTITUDE_DATA {
                time_boot_ms: t,
                roll: r,
                pitch: p,
                yaw: y,
                ..Default::default()
            })
        }),
        (time_ms.clone(), prop::array::uniform4(wild_f32())).prop_map(|(t, q)| {
            MavMessage::ATTITUDE_QUATERNION(ATTITUDE_QUATERNION_DATA {
                time_boot_ms: t,
                q1: q[0],
                q2: q[1],
                q3: q[2],
                q4: q[3],
                ..Default::default()
            })
        }),
        (time_ms, prop::array::uniform3(wild_f32())).prop_map(|(t, p)| {
            MavMessage::LOCAL_POSITION_NED(LOCAL_POSITION_NED_DATA {
                time_boot_ms: t,
                x: p[0],
                y: p[1],
                z: p[2],
                ..Default::default()
            })
        }),
        (any::<i64>(), any::<i64>()).prop_map(|(tc1, ts1)| {
            MavMessage::TIMESYNC(TIMESYNC_DATA {
                tc1,
                ts1,
                ..Default::default()
            })
        }),
    ];
    (header, msg)
}

/// An estimate offered by the estimator, sane or not.
fn estimate() -> impl Strategy<Value = (bool, [f64; 3], [f64; 3], f64)> {
    let coord = prop_oneof![8 => -3.0..3.0f64, 1 => Just(f64::NAN), 1 => Just(1e30)];
    (
        any::<bool>(),
        [
            coord.clone(),
            coord.clone(),
            prop_oneof![8 => 0.2..10.0f64, 1 => Just(-1.0), 1 => Just(f64::NAN)],
        ],
        prop::array::uniform3(-3.2..3.2f64),
        prop_oneof![Just(0.0), 0.0..0.2f64, Just(-5.0), Just(1e9)],
    )
}

fn check(out: &[Outgoing]) -> Result<(), TestCaseError> {
    for o in out {
        if let MavMessage::LANDING_TARGET(d) = &o.message {
            let v = [
                d.x, d.y, d.z, d.distance, d.angle_x, d.angle_y, d.size_x, d.size_y,
            ];
            prop_assert!(
                v.iter().all(|c| c.is_finite()),
                "non-finite target on the wire: {d:?}"
            );
            prop_assert!(d.q.iter().all(|c| c.is_finite()), "non-finite q: {d:?}");
            prop_assert_eq!(d.position_valid, MavBool::MAV_BOOL_TRUE);
            prop_assert!(d.distance > 0.0, "{d:?}");
        }
        if let MavMessage::TARGET_RELATIVE(d) = &o.message {
            let v = [
                d.x,
                d.y,
                d.z,
                d.yaw_std,
                d.pos_std[0],
                d.pos_std[1],
                d.pos_std[2],
            ];
            prop_assert!(
                v.iter().all(|c| c.is_finite()),
                "non-finite target on the wire: {d:?}"
            );
            prop_assert!(d.q_sensor.iter().all(|c| c.is_finite()), "{d:?}");
        }
    }
    Ok(())
}

fn profile() -> impl Strategy<Value = Profile> {
    prop_oneof![
        Just(Profile::Ardupilot),
        Just(Profile::Px4),
        Just(Profile::Px4Vte)
    ]
}

proptest! {
    #![proptest_config(ProptestConfig { cases: 300, ..ProptestConfig::default() })]

    #[test]
    fn hostile_traffic_never_puts_a_bad_target_on_the_wire(
        profile in profile(),
        steps in prop::collection::vec(
            (prop::collection::vec(incoming(), 0..6), estimate(), -0.05..0.1f64),
            1..60,
        ),
    ) {
        let mut core = BridgeCore::new(BridgeConfig { profile, ..Default::default() }).unwrap();
        let mut now = 10.0;
        for (msgs, (valid, t, rpy, age), dt) in steps {
            // Our clock mostly advances, sometimes steps back.
            now += dt;
            for (h, m) in &msgs {
                check(&core.handle_message(h, m, now))?;
            }
            let pose = Isometry3::from_parts(
                Translation3::new(t[0], t[1], t[2]),
                UnitQuaternion::from_euler_angles(rpy[0], rpy[1], rpy[2]),
            );
            let est = TargetEstimate { valid, ..TargetEstimate::new(now - age, pose) };
            if let Ok(out) = core.submit(&est, now) {
                prop_assert!(valid, "an invalid estimate was sent");
                check(&out)?;
            }
            check(&core.poll(now))?;
        }
    }
}
