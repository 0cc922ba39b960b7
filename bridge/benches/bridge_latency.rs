//! Benchmark: the bridge's share of capture → LANDING_TARGET on the wire (docs/targets.md "+2 ms").
//! Prints submit → datagram-received latency beside raw UDP send → receive, same run, same sockets.

use crhf_bridge::dialect::{MavMessage, ATTITUDE_DATA, LOCAL_POSITION_NED_DATA};
use crhf_bridge::mavlink::MavHeader;
use crhf_bridge::{Bridge, BridgeConfig, BridgeCore, Profile, SubmitOutcome, TargetEstimate};
use crhf_clock::MonotonicClock;
use nalgebra::Isometry3;
use std::net::UdpSocket;
use std::sync::Arc;
use std::time::{Duration, Instant};

const N: usize = 2000;

fn percentiles(mut v: Vec<f64>) -> (f64, f64, f64) {
    v.sort_by(f64::total_cmp);
    let q = |p: f64| v[((v.len() - 1) as f64 * p).round() as usize];
    (q(0.5), q(0.99), v[v.len() - 1])
}

fn us(t: (f64, f64, f64)) -> String {
    format!(
        "p50 {:7.1} µs  p99 {:7.1} µs  max {:8.1} µs",
        t.0 * 1e6,
        t.1 * 1e6,
        t.2 * 1e6
    )
}

/// Wait for the next datagram that carries message id 149 (skips HEARTBEAT / TIMESYNC).
fn recv_landing_target(rx: &UdpSocket, buf: &mut [u8]) -> bool {
    loop {
        match rx.recv(buf) {
            Ok(n) if n > 10 && u32::from_le_bytes([buf[7], buf[8], buf[9], 0]) == 149 => {
                return true
            }
            Ok(_) => continue,
            Err(_) => return false,
        }
    }
}

fn main() {
    let rx = UdpSocket::bind("127.0.0.1:0").unwrap();
    rx.set_read_timeout(Some(Duration::from_secs(2))).unwrap();
    let port = rx.local_addr().unwrap().port();
    let mut buf = [0u8; 2048];

    // Baseline: a plain 72-byte datagram over the same loopback path.
    let tx = UdpSocket::bind("127.0.0.1:0").unwrap();
    let payload = [0xFDu8; 72];
    let mut raw = Vec::with_capacity(N);
    for _ in 0..N {
        let t0 = Instant::now();
        tx.send_to(&payload, ("127.0.0.1", port)).unwrap();
        rx.recv(&mut buf).unwrap();
        raw.push(t0.elapsed().as_secs_f64());
    }

    // The bridge: gate, encode, write; the service thread runs beside it as live.
    let cfg = BridgeConfig {
        max_rate_hz: 0.0,
        ..Default::default()
    };
    let bridge = Bridge::connect(
        &format!("udpout:127.0.0.1:{port}"),
        cfg,
        Arc::new(MonotonicClock::new()),
    )
    .unwrap();
    let pose = Isometry3::translation(0.1, -0.2, 2.5);
    let mut lat = Vec::with_capacity(N);
    let mut last = -1.0;
    for _ in 0..N {
        let mut now = bridge.now_s();
        if now <= last {
            now = last + 1e-6;
        }
        last = now;
        let est = TargetEstimate::new(now, pose);
        let t0 = Instant::now();
        let out = bridge.submit_at(&est, now);
        assert!(matches!(out, SubmitOutcome::Sent { .. }), "{out:?}");
        assert!(recv_landing_target(&rx, &mut buf), "no LANDING_TARGET");
        lat.push(t0.elapsed().as_secs_f64());
    }
    drop(bridge);

    // Pure core, PX4 profile (vehicle-state interpolation + NED chain + encode), no I/O.
    let mut core = BridgeCore::new(BridgeConfig {
        profile: Profile::Px4,
        max_rate_hz: 0.0,
        ..Default::default()
    })
    .unwrap();
    let ap = MavHeader {
        system_id: 1,
        component_id: 1,
        sequence: 0,
    };
    for k in 0..100 {
        let t = k as f64 * 0.02;
        let ms = (t * 1e3).round() as u32;
        core.handle_message(
            &ap,
            &MavMessage::ATTITUDE(ATTITUDE_DATA {
                time_boot_ms: ms,
                yaw: t as f32,
                ..Default::default()
            }),
            t,
        );
        core.handle_message(
            &ap,
            &MavMessage::LOCAL_POSITION_NED(LOCAL_POSITION_NED_DATA {
                time_boot_ms: ms,
                x: t as f32,
                ..Default::default()
            }),
            t,
        );
    }
    let m = 100_000;
    let t0 = Instant::now();
    let mut sent = 0;
    for k in 0..m {
        let t = 1.0 + k as f64 * (0.9 / m as f64);
        if core.submit(&TargetEstimate::new(t, pose), t + 0.01).is_ok() {
            sent += 1;
        }
    }
    let per = t0.elapsed().as_secs_f64() / m as f64;
    assert_eq!(sent, m);

    let raw = percentiles(raw);
    let lat = percentiles(lat);
    println!("loopback UDP send→recv (baseline)      {}", us(raw));
    println!("bridge submit→LANDING_TARGET received  {}", us(lat));
    println!(
        "bridge overhead over the baseline        p50 {:+.1} µs  p99 {:+.1} µs  (ratio p99 {:.2}×)",
        (lat.0 - raw.0) * 1e6,
        (lat.1 - raw.1) * 1e6,
        lat.1 / raw.1
    );
    println!(
        "BridgeCore::submit, px4 profile, no I/O  {:.2} µs per estimate ({} estimates)",
        per * 1e6,
        m
    );
    println!(
        "docs/targets.md budget for the bridge: 2 ms at p99 → {} (p99 {:.3} ms)",
        if lat.1 <= 2e-3 { "met" } else { "NOT met" },
        lat.1 * 1e3
    );
}
