//! The real ToF driver against the PTY sensor mocks: readings carry the world's ranges, resync after
//! garbage with exact counters, NoData after silence and recovery, start-up commands, disconnects.

use crhf_bridge::address::Address;
use crhf_clock::{MonotonicClock, SharedClock};
use crhf_devices::benewake::{CommandFrame, DistanceUnit};
use crhf_devices::SerialStream;
use crhf_devices::{
    DeviceErrorKind, RangeReading, RangeStatus, TofConfig, TofCounters, TofDriver, TofProtocol,
};
use crhf_hw_mocks::device_state::SharedWorld;
use crhf_hw_mocks::tof_mock::{TofFault, TofMock, TofMockConfig, TofMockStats};
use std::sync::Arc;
use std::time::Duration;
use tokio::time::timeout;

/// Generous: the CI machine has two cores and builds run beside the tests.
const PATIENCE: Duration = Duration::from_secs(5);
const LONG: Duration = Duration::from_secs(3600);

fn clock() -> SharedClock {
    Arc::new(MonotonicClock::new())
}

async fn open(mock: &TofMock, cfg: TofConfig) -> TofDriver<SerialStream> {
    let addr: Address = format!("serial:{}:115200", mock.path()).parse().unwrap();
    timeout(PATIENCE, TofDriver::open(&addr, cfg, clock()))
        .await
        .expect("open timed out")
        .expect("open failed")
}

async fn read(d: &mut TofDriver<SerialStream>) -> RangeReading {
    timeout(PATIENCE, d.read())
        .await
        .expect("no reading within the patience window")
        .expect("driver error")
}

/// Read until a NoData reading: afterwards nothing the mock sent is still in flight.
async fn drain_until_no_data(d: &mut TofDriver<SerialStream>) -> Vec<RangeReading> {
    let mut out = vec![];
    loop {
        let r = read(d).await;
        out.push(r);
        if r.status == RangeStatus::NoData {
            return out;
        }
    }
}

fn delta(a: &TofMockStats, b: &TofMockStats) -> (u64, u64, u64) {
    (
        b.frames_sent - a.frames_sent,
        b.bad_checksum_sent - a.bad_checksum_sent,
        b.garbage_bytes_sent - a.garbage_bytes_sent,
    )
}

fn sub(a: &TofCounters, b: &TofCounters) -> TofCounters {
    TofCounters {
        frames: b.frames - a.frames,
        bad_checksum: b.bad_checksum - a.bad_checksum,
        bad_lines: b.bad_lines - a.bad_lines,
        dropped_bytes: b.dropped_bytes - a.dropped_bytes,
        invalid_readings: b.invalid_readings - a.invalid_readings,
        no_data: b.no_data - a.no_data,
        responses: b.responses - a.responses,
        unanswered_commands: b.unanswered_commands - a.unanswered_commands,
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn four_benewake_sensors_read_the_ranges_the_world_implies() {
    let world = SharedWorld::with_ranges([Some(1.11), Some(1.22), Some(1.33), Some(1.44)]);
    let wc = MonotonicClock::new();
    let mocks: Vec<TofMock> = (1..=4)
        .map(|k| TofMock::spawn(TofMockConfig::benewake(k), world.clone(), wc).unwrap())
        .collect();
    let mut drivers = vec![];
    for (k, m) in mocks.iter().enumerate() {
        drivers.push(open(m, TofConfig::new(k as u8 + 1, TofProtocol::Benewake)).await);
    }
    let mut last_t = [f64::NEG_INFINITY; 4];
    for _ in 0..20 {
        for (k, d) in drivers.iter_mut().enumerate() {
            let r = read(d).await;
            assert_eq!(r.sensor, k as u8 + 1);
            assert_eq!(r.status, RangeStatus::Valid, "{r:?}");
            let want = 1.11 + 0.11 * k as f64;
            assert!((r.distance_m.unwrap() - want).abs() < 1e-12, "{r:?}");
            assert_eq!(r.strength, Some(800));
            assert!(r.t_s >= last_t[k], "arrival stamps go forward");
            last_t[k] = r.t_s;
        }
    }
    // The world changes: the sensor follows, in cm.
    world.set_range(2, Some(2.468));
    let d = &mut drivers[1];
    let mut seen = false;
    for _ in 0..100 {
        let r = read(d).await;
        if r.distance_m.is_some_and(|m| (m - 2.47).abs() < 1e-12) {
            seen = true;
            break;
        }
        assert!(
            (r.distance_m.unwrap() - 1.22).abs() < 1e-12,
            "only old or new values: {r:?}"
        );
    }
    assert!(seen, "the new range never arrived");
    for d in &drivers {
        assert_eq!(d.counters().bad_checksum, 0);
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn garbage_and_bad_checksums_resync_with_exact_counters() {
    let world = SharedWorld::with_ranges([Some(1.53), None, None, None]);
    let mock = TofMock::spawn(TofMockConfig::benewake(1), world, MonotonicClock::new()).unwrap();
    let mut d = open(&mock, TofConfig::new(1, TofProtocol::Benewake)).await;
    for _ in 0..10 {
        read(&mut d).await;
    }
    // Quiesce: after NoData nothing is in flight, so both sides' counters can be compared.
    mock.inject(TofFault::Silence(LONG));
    drain_until_no_data(&mut d).await;
    let (m0, c0) = (mock.stats(), d.counters());
    mock.inject(TofFault::GarbageBurst(37));
    mock.inject(TofFault::BadChecksum(3));
    mock.inject(TofFault::Resume);
    let mut valid = 0;
    while valid < 10 {
        let r = read(&mut d).await;
        if r.status == RangeStatus::Valid {
            assert!((r.distance_m.unwrap() - 1.53).abs() < 1e-12, "{r:?}");
            valid += 1;
        }
    }
    mock.inject(TofFault::GarbageBurst(11));
    for _ in 0..5 {
        read(&mut d).await;
    }
    mock.inject(TofFault::Silence(LONG));
    drain_until_no_data(&mut d).await;
    let (m1, c1) = (mock.stats(), d.counters());
    let (frames, bad, garbage) = delta(&m0, &m1);
    let c = sub(&c0, &c1);
    assert_eq!((bad, garbage), (3, 48));
    assert_eq!(c.frames, frames, "every good frame sent was decoded");
    assert_eq!(c.bad_checksum, bad);
    assert_eq!(
        c.dropped_bytes,
        garbage + 9 * bad,
        "garbage plus each bad frame, byte by byte"
    );
    assert_eq!(c.invalid_readings, 0);
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn no_data_after_silence_then_recovery() {
    let world = SharedWorld::with_ranges([Some(0.987), None, None, None]);
    let mock = TofMock::spawn(TofMockConfig::benewake(1), world, MonotonicClock::new()).unwrap();
    let mut d = open(&mock, TofConfig::new(1, TofProtocol::Benewake)).await;
    let mut last_valid = read(&mut d).await;
    assert_eq!(last_valid.status, RangeStatus::Valid);
    mock.inject(TofFault::Silence(Duration::from_millis(700)));
    let mut no_data = vec![];
    let after = loop {
        let r = read(&mut d).await;
        match r.status {
            RangeStatus::NoData => no_data.push(r),
            RangeStatus::Valid if no_data.is_empty() => last_valid = r,
            RangeStatus::Valid => break r,
            s => panic!("unexpected {s:?}"),
        }
    };
    assert!(!no_data.is_empty());
    // The driver's promise: NoData only after 200 ms without a valid reading, then every 200 ms.
    assert!(
        no_data[0].t_s - last_valid.t_s >= 0.199,
        "{} → {}",
        last_valid.t_s,
        no_data[0].t_s
    );
    for w in no_data.windows(2) {
        assert!(w[1].t_s - w[0].t_s >= 0.199);
    }
    assert!(no_data
        .iter()
        .all(|r| r.distance_m.is_none() && r.sensor == 1));
    assert!((after.distance_m.unwrap() - 0.99).abs() < 1e-12);
    assert_eq!(d.counters().no_data, no_data.len() as u64);
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn weak_returns_are_readings_without_distance_and_still_time_out() {
    let world = SharedWorld::with_ranges([None, None, None, None]);
    let mock = TofMock::spawn(
        TofMockConfig::benewake(1),
        world.clone(),
        MonotonicClock::new(),
    )
    .unwrap();
    let mut d = open(&mock, TofConfig::new(1, TofProtocol::Benewake)).await;
    let rs = drain_until_no_data(&mut d).await;
    // Weak frames (0xFFFF, strength 10) arrive at 100 Hz, yet no valid one: NoData after 200 ms.
    assert!(rs.len() > 5, "{}", rs.len());
    assert!(rs[..rs.len() - 1]
        .iter()
        .all(|r| r.status == RangeStatus::Weak && r.distance_m.is_none()));
    assert!(d.counters().invalid_readings >= rs.len() as u64 - 1);
    world.set_range(1, Some(1.0));
    loop {
        if read(&mut d).await.status == RangeStatus::Valid {
            break;
        }
    }
}

/// Ranges fixed per sensor, strength 6000 at 1 m falling as 1/d² (the realistic bench's model).
struct InverseSquare([f64; 4]);

impl crhf_hw_mocks::device_state::MockWorld for InverseSquare {
    fn tof_range_m(&self, sensor: u8, _t_s: f64) -> Option<f64> {
        self.0.get(sensor as usize - 1).copied()
    }
    fn tof_return(&self, sensor: u8, t_s: f64) -> Option<crhf_hw_mocks::device_state::TofReturn> {
        let d = self.tof_range_m(sensor, t_s)?;
        Some(crhf_hw_mocks::device_state::TofReturn {
            range_m: d,
            strength: Some((6000.0 / (d * d)).round() as u16),
        })
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_wire_carries_the_worlds_strength_and_a_weak_return_is_no_distance() {
    let world = Arc::new(InverseSquare([0.8, 2.5, 9.0, 1.0]));
    let wc = MonotonicClock::new();
    let mut got = vec![];
    for k in 1..=3u8 {
        let mock = TofMock::spawn(TofMockConfig::benewake(k), world.clone(), wc).unwrap();
        let mut d = open(&mock, TofConfig::new(k, TofProtocol::Benewake)).await;
        let r = read(&mut d).await;
        got.push((r.status, r.strength, r.distance_m));
    }
    // 6000 / 0.8² = 9375 and 6000 / 2.5² = 960: valid, with the world's strength, not the
    // configured 800; 6000 / 81 = 74, under the driver's floor of 100: weak, no distance.
    assert_eq!(
        got[0],
        (RangeStatus::Valid, Some(9375), Some(0.8)),
        "{got:?}"
    );
    assert_eq!(
        got[1],
        (RangeStatus::Valid, Some(960), Some(2.5)),
        "{got:?}"
    );
    assert_eq!(got[2].0, RangeStatus::Weak, "{got:?}");
    assert_eq!((got[2].1, got[2].2), (Some(74), None), "{got:?}");
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn startup_commands_set_rate_and_mm_output() {
    let world = SharedWorld::with_ranges([Some(1.534), None, None, None]);
    let mock = TofMock::spawn(TofMockConfig::benewake(1), world, MonotonicClock::new()).unwrap();
    let mut cfg = TofConfig::new(1, TofProtocol::Benewake);
    cfg.unit = DistanceUnit::Mm;
    cfg.startup = vec![
        CommandFrame::frame_rate(50),
        CommandFrame::output_format(DistanceUnit::Mm),
        CommandFrame::save(),
    ];
    let mut d = open(&mock, cfg).await;
    let s = mock.stats();
    assert_eq!(s.commands_answered, 3);
    assert_eq!(s.rate_hz, 50.0);
    assert!(s.mm);
    let c = d.counters();
    assert_eq!((c.responses, c.unanswered_commands), (3, 0));
    for _ in 0..10 {
        let r = read(&mut d).await;
        assert!(
            (r.distance_m.unwrap() - 1.534).abs() < 1e-12,
            "mm resolution: {r:?}"
        );
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn wrong_baud_noise_then_resync() {
    let world = SharedWorld::with_ranges([Some(2.05), None, None, None]);
    let mock = TofMock::spawn(TofMockConfig::benewake(1), world, MonotonicClock::new()).unwrap();
    let mut d = open(&mock, TofConfig::new(1, TofProtocol::Benewake)).await;
    read(&mut d).await;
    let before = d.counters();
    mock.inject(TofFault::WrongBaud(Duration::from_millis(300)));
    tokio::time::sleep(Duration::from_millis(150)).await;
    // Random bytes may by chance hold a frame with a good checksum: count only what follows.
    let mut good_after = 0;
    let t_end = tokio::time::Instant::now() + PATIENCE;
    while good_after < 20 && tokio::time::Instant::now() < t_end {
        let r = read(&mut d).await;
        if mock.stats().noise_bytes_sent > 0
            && r.distance_m.is_some_and(|m| (m - 2.05).abs() < 1e-12)
        {
            good_after += 1;
        }
    }
    assert_eq!(good_after, 20, "readings resumed after the noise");
    let after = d.counters();
    assert!(
        after.dropped_bytes > before.dropped_bytes + 100,
        "{before:?} → {after:?}"
    );
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn ascii_lines_with_garbage_and_spoilt_lines() {
    let world = SharedWorld::with_ranges([Some(1.2345), None, None, None]);
    let mock = TofMock::spawn(TofMockConfig::ascii(1), world, MonotonicClock::new()).unwrap();
    let mut d = open(&mock, TofConfig::new(1, TofProtocol::Ascii)).await;
    for _ in 0..5 {
        let r = read(&mut d).await;
        assert_eq!(r.status, RangeStatus::Valid);
        assert!(
            (r.distance_m.unwrap() - 1.235).abs() < 1e-12,
            "mm rounding: {r:?}"
        );
        assert_eq!(r.strength, None);
    }
    mock.inject(TofFault::Silence(LONG));
    drain_until_no_data(&mut d).await;
    let (m0, c0) = (mock.stats(), d.counters());
    // Garbage glues onto the next line and spoils it; spoilt lines ("1235x") are bad too.
    mock.inject(TofFault::GarbageBurst(6));
    mock.inject(TofFault::BadChecksum(2));
    mock.inject(TofFault::Resume);
    for _ in 0..8 {
        read(&mut d).await;
    }
    mock.inject(TofFault::Silence(LONG));
    drain_until_no_data(&mut d).await;
    let (m1, c1) = (mock.stats(), d.counters());
    let (frames, spoilt, garbage) = delta(&m0, &m1);
    let c = sub(&c0, &c1);
    assert_eq!((spoilt, garbage), (2, 6));
    // The garbage is dropped byte-wise; when it glues onto the next line, that line is lost
    // with it (whether it does depends on where the burst lands between lines).
    assert!((2..=3).contains(&c.bad_lines), "{c:?}");
    assert!(c.dropped_bytes >= 6, "{c:?}");
    assert_eq!(
        c.frames,
        frames - (c.bad_lines - 2),
        "{c:?} vs {frames} sent"
    );
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_pulled_cable_is_a_disconnect_error() {
    let world = SharedWorld::with_ranges([Some(1.0), None, None, None]);
    let mock = TofMock::spawn(TofMockConfig::benewake(1), world, MonotonicClock::new()).unwrap();
    let mut d = open(&mock, TofConfig::new(1, TofProtocol::Benewake)).await;
    read(&mut d).await;
    mock.inject(TofFault::Disconnect);
    let err = timeout(PATIENCE, async {
        loop {
            if let Err(e) = d.read().await {
                return e;
            }
        }
    })
    .await
    .expect("no error after the disconnect");
    assert_eq!(err.kind(), DeviceErrorKind::Disconnected, "{err}");
    assert!(err.device().contains("serial:/dev/"), "{err}");
}
