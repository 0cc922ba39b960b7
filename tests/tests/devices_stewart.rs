//! The real Stewart driver against the PTY controller mock: FK truth at 100 Hz, a profile flown with
//! the truth following the command within the mock's lag, faults that stop the platform, watchdogs,
//! NAKs and retries, the host's whole-pose refusal, and homing on shutdown.

use crhf_bridge::address::Address;
use crhf_clock::{MonotonicClock, SharedClock};
use crhf_devices::fly::{fly, FlightLog};
use crhf_devices::sim::stewart_mock_config;
use crhf_devices::stewart_proto::{ControllerState, FaultCode};
use crhf_devices::{
    DeviceErrorKind, DriverFault, PlatformController, PlatformFeedback, StewartDriver,
    StewartDriverConfig,
};
use crhf_hw_mocks::device_state::SharedWorld;
use crhf_hw_mocks::stewart_mock::{MockState, StewartFault, StewartMock, StewartMockConfig};
use crhf_platform::motion::Profile;
use crhf_platform::stewart::{PlatformPose, Pose6, Stewart, StewartConfig};
use std::path::Path;
use std::sync::{Arc, Mutex};
use std::time::Duration;
use tokio::time::timeout;

const PATIENCE: Duration = Duration::from_secs(5);

struct Bench {
    mock: StewartMock,
    driver: StewartDriver,
    world: Arc<SharedWorld>,
    stewart: Stewart,
    clock: SharedClock,
}

async fn bench(tweak: impl FnOnce(&mut StewartMockConfig)) -> Bench {
    let stewart = Stewart::new(StewartConfig::default()).unwrap();
    let mut cfg = stewart_mock_config(&stewart);
    tweak(&mut cfg);
    let world = SharedWorld::with_ranges([None; 4]);
    let mock = StewartMock::spawn(cfg, world.clone(), MonotonicClock::new()).unwrap();
    let addr: Address = format!("serial:{}:115200", mock.path()).parse().unwrap();
    let clock: SharedClock = Arc::new(MonotonicClock::new());
    let driver = timeout(
        PATIENCE,
        StewartDriver::open(
            &addr,
            stewart.clone(),
            StewartDriverConfig::default(),
            clock.clone(),
        ),
    )
    .await
    .expect("open timed out")
    .expect("open failed");
    Bench {
        mock,
        driver,
        world,
        stewart,
        clock,
    }
}

fn profile(text: &str) -> Profile {
    Profile::from_toml(text, Path::new("."), "<test>").unwrap()
}

/// Record every `$FB` the driver publishes, on the side.
fn record(
    d: &StewartDriver,
) -> (
    Arc<Mutex<Vec<PlatformFeedback>>>,
    tokio::task::JoinHandle<()>,
) {
    let log = Arc::new(Mutex::new(vec![]));
    let mut rx = d.feedback_watch();
    let l = log.clone();
    let h = tokio::spawn(async move {
        while rx.changed().await.is_ok() {
            if let Some(f) = *rx.borrow_and_update() {
                l.lock().unwrap().push(f);
            }
        }
    });
    (log, h)
}

async fn wait_for(what: &str, mut f: impl FnMut() -> bool) {
    let t = tokio::time::Instant::now() + PATIENCE;
    while !f() {
        assert!(
            tokio::time::Instant::now() < t,
            "timed out waiting for {what}"
        );
        tokio::time::sleep(Duration::from_millis(5)).await;
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn feedback_arrives_at_100_hz_and_fk_puts_the_platform_at_home() {
    let b = bench(|_| {}).await;
    let (log, h) = record(&b.driver);
    let rtt = b.driver.ping().await.unwrap();
    assert!(rtt < PATIENCE);
    tokio::time::sleep(Duration::from_millis(500)).await;
    h.abort();
    let fbs = log.lock().unwrap().clone();
    // 100 Hz nominal; a busy machine may stretch it, never compress it.
    assert!(
        fbs.len() >= 25 && fbs.len() <= 60,
        "{} $FB in 0.5 s",
        fbs.len()
    );
    let span_ms = fbs.last().unwrap().uptime_ms - fbs[0].uptime_ms;
    assert!(
        span_ms as f64 >= 9.0 * (fbs.len() - 1) as f64,
        "uptime steps ≥ 10 ms (jitter allowed)"
    );
    for f in &fbs {
        assert_eq!(f.state, ControllerState::Idle);
        let p = f.pose.expect("FK failed");
        for v in p.to_array() {
            assert!(v.abs() < 1e-5, "{p:?}"); // legs are printed to 0.01 mm
        }
    }
    assert_eq!(b.driver.counters().lines.bad_checksum, 0);
    assert_eq!(b.driver.counters().fk_failures, 0);
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_profile_flown_through_the_mock_is_followed_within_its_lag() {
    let mut b = bench(|_| {}).await;
    let p = profile(
        r#"name = "t"
blend_s = 0.5
[[segment]]
kind = "hold"
duration_s = 0.3
[[segment]]
kind = "sines"
duration_s = 3.0
components = [
  { axis = "z", amplitude_m = 0.01, period_s = 2.0 },
  { axis = "roll", amplitude_deg = 3.0, period_s = 2.5, phase_deg = 30 },
  { axis = "y", amplitude_m = 0.005, period_s = 3.0 },
]
[[segment]]
kind = "ramp"
duration_s = 1.0
to = {}
[[segment]]
kind = "hold"
duration_s = 0.5"#,
    );
    let (fb_log, h) = record(&b.driver);
    let mut log = FlightLog::default();
    let t0 = b.clock.now_s();
    timeout(
        Duration::from_secs(20),
        fly(&p, &mut b.driver, b.clock.as_ref(), 50.0, &mut log),
    )
    .await
    .expect("fly timed out")
    .expect("fly failed");
    h.abort();
    assert!(
        log.commanded.len() > 100,
        "{} commands",
        log.commanded.len()
    );
    let fbs = fb_log.lock().unwrap().clone();
    // Predict the mock's legs independently, on the controller's own clock (so that scheduling
    // stalls on a busy machine do not matter): each $LEGS target applies when the controller took
    // it, and the legs follow with the mock's first-order lag (τ = 30 ms). Each $FB's measured legs,
    // decoded by the driver, must lie on that track to within the 0.01 mm print resolution plus
    // 2 ms of leg motion (the $FB clock is in whole ms).
    let tau = stewart_mock_config(&b.stewart).tau_s;
    let stats = b.mock.stats();
    let cmds: Vec<(f64, [f64; 6])> = stats
        .received
        .iter()
        .zip(&stats.received_us)
        .filter(|(l, _)| l.starts_with("LEGS,"))
        .map(|(l, us)| {
            let v: Vec<f64> = l
                .split(',')
                .skip(2)
                .map(|x| x.parse::<f64>().unwrap() / 1000.0)
                .collect();
            (*us as f64 * 1e-6, [v[0], v[1], v[2], v[3], v[4], v[5]])
        })
        .collect();
    assert_eq!(
        cmds.len(),
        log.commanded.len(),
        "every command reached the controller"
    );
    let predict = |t: f64| {
        let (mut x, mut target, mut t0) = (
            b.stewart.home_lengths(),
            b.stewart.home_lengths(),
            f64::NEG_INFINITY,
        );
        let advance = |x: &mut [f64; 6], target: &[f64; 6], t0: f64, t1: f64| {
            if t0.is_finite() && t1 > t0 {
                let k = 1.0 - (-(t1 - t0) / tau).exp();
                for i in 0..6 {
                    x[i] += k * (target[i] - x[i]);
                }
            }
        };
        for (tc, legs) in cmds.iter().filter(|c| c.0 <= t) {
            advance(&mut x, &target, t0, *tc);
            target = *legs;
            t0 = *tc;
        }
        advance(&mut x, &target, t0, t);
        x
    };
    let max_diff = |a: &[f64; 6], b: &[f64; 6]| {
        a.iter()
            .zip(b)
            .map(|(x, y)| (x - y).abs())
            .fold(0.0, f64::max)
    };
    let (mut worst_ratio, mut moving, mut sum_e2, mut sum_m2) = (0.0f64, 0, 0.0, 0.0);
    for f in fbs.iter().filter(|f| f.t_s > t0 + 0.35) {
        let t_fb = f.uptime_ms as f64 / 1000.0;
        let best = (-2..=6)
            .map(|k| max_diff(&f.legs_m, &predict(t_fb + k as f64 * 0.00025)))
            .fold(f64::INFINITY, f64::min);
        let leg_speed = max_diff(&predict(t_fb + 0.0005), &predict(t_fb - 0.0005)) / 0.001;
        let ratio = best / (1e-5 + leg_speed * 0.002);
        if ratio > 1.0 {
            eprintln!(
                "t {:.3}: best {:.4} mm, leg speed {:.1} mm/s, ratio {ratio:.2}",
                f.t_s - t0,
                best * 1e3,
                leg_speed * 1e3
            );
        }
        worst_ratio = worst_ratio.max(ratio);
        let cmd = p.sample((f.t_s - t0).min(p.duration()));
        if cmd.velocity.translation().norm() > 0.01 {
            moving += 1;
        }
        // Truth (FK of the measured legs) against the commanded pose: the lag, small next to the motion.
        let truth = f.pose.expect("FK failed");
        sum_e2 += truth.sub(&cmd.pose).translation().norm_squared();
        sum_m2 += cmd.pose.translation().norm_squared();
    }
    assert!(moving > 50, "{moving} feedback samples while moving");
    assert!(
        worst_ratio <= 1.0,
        "measured legs strayed {worst_ratio:.2}× the bound from the lagged commands"
    );
    assert!(
        sum_e2 < 0.05 * sum_m2,
        "tracking error is not small against the motion"
    );
    // Truth agrees with the mock's own (unquantised) legs.
    let (_, _, actual) = b.world.last_legs().unwrap();
    let fk = b.stewart.fk(&actual, &Pose6::ZERO).unwrap().pose;
    let last = b.driver.feedback().unwrap().pose.unwrap();
    assert!(fk.sub(&last).translation().norm() < 0.5e-3);
    // The profile ends at home, at rest.
    wait_for("settling", || b.mock.stats().state == MockState::Hold).await;
    let f = b.driver.feedback().unwrap();
    assert!(f.pose.unwrap().translation().norm() < 2e-5, "{:?}", f.pose);
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_fault_mid_profile_stops_the_platform() {
    let mut b = bench(|_| {}).await;
    let p = profile(
        r#"name = "t"
[[segment]]
kind = "sines"
duration_s = 4.0
components = [{ axis = "z", amplitude_m = 0.02, period_s = 2.0 }]"#,
    );
    let mut log = FlightLog::default();
    let mock = &b.mock;
    let fly_fut = fly(&p, &mut b.driver, b.clock.as_ref(), 50.0, &mut log);
    // A drive fault one second in, while the profile flies.
    let inject = async {
        tokio::time::sleep(Duration::from_millis(1000)).await;
        mock.inject(StewartFault::Latch("DRIVE"));
    };
    let (r, ()) = tokio::join!(timeout(Duration::from_secs(10), fly_fut), inject);
    let err = r
        .expect("fly hung")
        .expect_err("the profile must stop on the fault");
    assert_eq!(err.kind(), DeviceErrorKind::Fault, "{err}");
    assert_eq!(
        b.driver.fault(),
        Some(DriverFault::Controller(FaultCode::Drive))
    );
    let last_cmd_t = log.commanded.last().unwrap().1;
    assert!(last_cmd_t < 2.0, "stopped early, at {last_cmd_t} s");
    // The host answered the fault with $STOP, and the platform holds still.
    wait_for("$STOP", || {
        b.mock
            .stats()
            .received
            .iter()
            .any(|l| l.starts_with("STOP,"))
    })
    .await;
    let a = b.mock.stats().actual_mm;
    tokio::time::sleep(Duration::from_millis(200)).await;
    let s = b.mock.stats();
    assert_eq!(s.state, MockState::Fault);
    for (x, y) in a.iter().zip(&s.actual_mm) {
        assert!(
            (x - y).abs() < 0.01,
            "legs still moving: {a:?} → {:?}",
            s.actual_mm
        );
    }
    // Nothing more is sent while the fault is latched…
    let n_legs = s.received.iter().filter(|l| l.starts_with("LEGS")).count();
    let e = b
        .driver
        .command_pose(b.clock.now_s(), &PlatformPose::at_rest(Pose6::ZERO))
        .await
        .unwrap_err();
    assert_eq!(e.kind(), DeviceErrorKind::Fault);
    assert_eq!(
        b.mock
            .stats()
            .received
            .iter()
            .filter(|l| l.starts_with("LEGS"))
            .count(),
        n_legs
    );
    // …until homing clears it.
    timeout(Duration::from_secs(15), b.driver.home_platform())
        .await
        .unwrap()
        .unwrap();
    assert_eq!(b.driver.fault(), None);
    assert_eq!(b.mock.stats().state, MockState::Idle);
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn no_feedback_for_200_ms_stops_the_platform() {
    let mut b = bench(|_| {}).await;
    let mut faults = b.driver.fault_watch();
    // Start a slow move, then the feedback path breaks (commands still get through).
    let target = PlatformPose::at_rest(Pose6 {
        z: 0.01,
        ..Pose6::ZERO
    });
    b.driver
        .command_pose(b.clock.now_s() + 1.0, &target)
        .await
        .unwrap();
    let t_mute = b.clock.now_s();
    b.mock
        .inject(StewartFault::MuteFeedback(Duration::from_millis(800)));
    timeout(PATIENCE, faults.wait_for(|f| f.is_some()))
        .await
        .expect("no fault")
        .unwrap();
    let t_fault = b.clock.now_s();
    match b.driver.fault() {
        Some(DriverFault::Watchdog { silent_ms }) => assert!(silent_ms >= 200, "{silent_ms}"),
        other => panic!("{other:?}"),
    }
    assert!(
        t_fault - t_mute >= 0.19,
        "watchdog fired after {:.3} s",
        t_fault - t_mute
    );
    wait_for("$STOP", || {
        b.mock
            .stats()
            .received
            .iter()
            .any(|l| l.starts_with("STOP,"))
    })
    .await;
    assert_eq!(b.mock.stats().state, MockState::Fault);
    // Feedback returns; homing recovers.
    let mut fb = b.driver.feedback_watch();
    fb.borrow_and_update();
    timeout(PATIENCE, fb.changed())
        .await
        .expect("feedback never returned")
        .unwrap();
    timeout(Duration::from_secs(15), b.driver.home_platform())
        .await
        .unwrap()
        .unwrap();
    assert_eq!(b.mock.stats().state, MockState::Idle);
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_controller_watchdog_faults_a_host_that_stops_commanding() {
    // A slow platform (50 mm/s) told to move far keeps MOVING; the host then goes quiet.
    let mut b = bench(|c| c.rate_limit_mm_s = 50.0).await;
    let target = PlatformPose::at_rest(Pose6 {
        z: 0.04,
        ..Pose6::ZERO
    });
    b.driver
        .command_pose(b.clock.now_s() + 10.0, &target)
        .await
        .unwrap();
    let mut faults = b.driver.fault_watch();
    timeout(PATIENCE, faults.wait_for(|f| f.is_some()))
        .await
        .expect("no fault")
        .unwrap();
    assert_eq!(
        b.driver.fault(),
        Some(DriverFault::Controller(FaultCode::Watchdog))
    );
    assert_eq!(b.mock.stats().faults_sent, vec!["WATCHDOG"]);
    wait_for("$STOP", || {
        b.mock
            .stats()
            .received
            .iter()
            .any(|l| l.starts_with("STOP,"))
    })
    .await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn naks_and_corrupted_replies() {
    // The controller's own stroke is narrower than the host's geometry: it NAKs with RANGE.
    let mut b = bench(|c| {
        c.min_mm = 470.0;
        c.max_mm = 490.0;
    })
    .await;
    let far = PlatformPose::at_rest(Pose6 {
        z: 0.015,
        ..Pose6::ZERO
    });
    let e = b
        .driver
        .command_pose(b.clock.now_s() + 10.0, &far)
        .await
        .unwrap_err();
    assert_eq!(e.kind(), DeviceErrorKind::Rejected, "{e}");
    assert!(e.detail().contains("RANGE"), "{e}");
    assert_eq!(b.mock.stats().naks, vec!["RANGE"]);
    // A corrupted ACK is not trusted: the driver times out, re-sends (new seq) and gets a good one.
    b.mock.inject(StewartFault::CorruptAcks(1));
    tokio::time::sleep(Duration::from_millis(30)).await; // let the mock take the fault first
    let before = b.driver.counters();
    let acks_before = b.mock.stats().acks;
    b.driver.ping().await.unwrap();
    let after = b.driver.counters();
    assert_eq!(after.lines.bad_checksum, before.lines.bad_checksum + 1);
    assert_eq!(after.resent, before.resent + 1);
    assert_eq!(b.mock.stats().acks, acks_before + 2);
    let pings: Vec<String> = b
        .mock
        .stats()
        .received
        .iter()
        .filter(|l| l.starts_with("PING"))
        .cloned()
        .collect();
    let n = pings.len();
    assert_ne!(pings[n - 1], pings[n - 2], "the re-send carries a new seq");
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_host_refuses_a_whole_pose_before_sending_anything() {
    let mut b = bench(|_| {}).await;
    // Out of stroke: one leg would exceed 560 mm.
    let e = b
        .driver
        .command_pose(
            b.clock.now_s() + 10.0,
            &PlatformPose::at_rest(Pose6 {
                z: 0.1,
                ..Pose6::ZERO
            }),
        )
        .await
        .unwrap_err();
    assert_eq!(e.kind(), DeviceErrorKind::Rejected);
    assert!(e.detail().contains("leg"), "{e}");
    // A jump: 10 mm in 10 ms.
    let e = b
        .driver
        .command_pose(
            b.clock.now_s() + 0.01,
            &PlatformPose::at_rest(Pose6 {
                z: 0.01,
                ..Pose6::ZERO
            }),
        )
        .await
        .unwrap_err();
    assert!(e.detail().contains("jump"), "{e}");
    tokio::time::sleep(Duration::from_millis(50)).await;
    assert_eq!(
        b.mock
            .stats()
            .received
            .iter()
            .filter(|l| l.starts_with("LEGS"))
            .count(),
        0
    );
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn shutdown_homes_the_platform() {
    let mut b = bench(|_| {}).await;
    let p = profile(
        r#"name = "t"
[[segment]]
kind = "ramp"
duration_s = 0.6
to = { z_m = 0.012, pitch_deg = 2.0 }"#,
    );
    let mut log = FlightLog::default();
    fly(&p, &mut b.driver, b.clock.as_ref(), 50.0, &mut log)
        .await
        .unwrap();
    wait_for("the ramp's end", || b.mock.stats().state == MockState::Hold).await;
    let away = b.driver.feedback().unwrap().pose.unwrap();
    assert!((away.z - 0.012).abs() < 1e-4, "{away:?}");
    let mock = b.mock;
    timeout(Duration::from_secs(15), b.driver.shutdown())
        .await
        .unwrap()
        .unwrap();
    let s = mock.stats();
    assert!(s.received.iter().any(|l| l.starts_with("HOME,")));
    assert_eq!(s.state, MockState::Idle);
    let home = b.stewart.home_lengths();
    for (a, h) in s.actual_mm.iter().zip(home) {
        assert!((a - h * 1000.0).abs() < 0.5, "{a} vs {}", h * 1000.0);
    }
}
