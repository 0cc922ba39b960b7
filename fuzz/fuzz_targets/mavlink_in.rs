//! What arrives over MAVLink (docs/mavlink.md, issue 8): arbitrary bytes framed by the `mavlink` crate's
//! reader, each decoded message handed to the bridge core as if from the link, interleaved
//! with estimates. No panic, and nothing non-finite ever leaves as a target.
#![no_main]

use crhf_bridge::dialect::MavMessage;
use crhf_bridge::mavlink::{MavlinkReader, Message};
use crhf_bridge::{BridgeConfig, BridgeCore, Profile, TargetEstimate};
use libfuzzer_sys::fuzz_target;
use nalgebra::Isometry3;

fn finite_out(out: &[crhf_bridge::Outgoing]) {
    for o in out {
        let mut buf = [0u8; 300];
        let n = o
            .message
            .ser(crhf_bridge::mavlink::MavlinkVersion::V2, &mut buf);
        assert!(n <= buf.len());
        if let MavMessage::LANDING_TARGET(d) = &o.message {
            assert!([d.x, d.y, d.z, d.distance, d.angle_x, d.angle_y]
                .iter()
                .all(|v| v.is_finite()));
            assert!(d.q.iter().all(|v| v.is_finite()));
        }
        if let MavMessage::TARGET_RELATIVE(d) = &o.message {
            assert!([d.x, d.y, d.z].iter().all(|v| v.is_finite()));
            assert!(d.q_sensor.iter().all(|v| v.is_finite()));
        }
    }
}

fuzz_target!(|data: &[u8]| {
    let Some((sel, bytes)) = data.split_first() else {
        return;
    };
    let profile = match sel % 3 {
        0 => Profile::Ardupilot,
        1 => Profile::Px4,
        _ => Profile::Px4Vte,
    };
    let Ok(mut core) = BridgeCore::new(BridgeConfig {
        profile,
        ..Default::default()
    }) else {
        return;
    };
    let mut reader = MavlinkReader::new(bytes);
    let mut now = 1.0;
    for _ in 0..10_000 {
        match reader.read_any_message::<MavMessage>() {
            Ok((h, m)) => {
                now += 0.004;
                finite_out(&core.handle_message(&h, &m, now));
                let est = TargetEstimate::new(now - 0.01, Isometry3::translation(0.1, -0.2, 2.0));
                if let Ok(out) = core.submit(&est, now) {
                    finite_out(&out);
                }
                finite_out(&core.poll(now));
            }
            Err(crhf_bridge::mavlink::error::MessageReadError::Io(_)) => break,
            Err(_) => continue,
        }
    }
});
