//! Safety interlocks on the wire (issue 8 item 3): random motion profiles — hold, ramp, sines and
//! sea_state with random parameters, many beyond the workspace — flown by the real Stewart driver
//! into the PTY controller mock, with injected faults. Every `$LEGS` line the mock received is
//! parsed here, independently of the host's codec, and checked against the platform geometry:
//! every leg inside its stroke, no jump above the velocity limits (per axis, by FK of the wire
//! legs) or the leg-speed limit between successive commands, nothing after a `$STOP`.
//! Also measures how soon `$STOP` reaches the controller after a fault (target ≤ 20 ms): a
//! printed figure, not a timed assertion.

use crhf_bridge::address::Address;
use crhf_clock::{MonotonicClock, SharedClock};
use crhf_devices::fly::{fly, FlightLog};
use crhf_devices::sim::stewart_mock_config;
use crhf_devices::{StewartDriver, StewartDriverConfig};
use crhf_hw_mocks::device_state::SharedWorld;
use crhf_hw_mocks::stewart_mock::{StewartFault, StewartMock, StewartMockStats};
use crhf_platform::motion::Profile;
use crhf_platform::stewart::{Actuator, Axis, Pose6, Stewart, StewartConfig};
use proptest::prelude::*;
use std::fmt::Write as _;
use std::path::Path;
use std::sync::Arc;
use std::time::Duration;
use tokio::time::timeout;

/// Command rate of the flights (Hz), as `crhf profile fly` uses.
const RATE_HZ: f64 = 50.0;
/// The host refuses an implied speed between two commands above this × the limit (safety.rs).
const JUMP_MARGIN: f64 = 1.1;

struct Rig {
    mock: StewartMock,
    driver: StewartDriver,
    stewart: Stewart,
    clock: SharedClock,
    /// Driver clock just before it opened (the guard's reference is home at about this time).
    t_open: f64,
}

async fn rig() -> Rig {
    let stewart = Stewart::new(StewartConfig::default()).expect("default geometry");
    let cfg = stewart_mock_config(&stewart);
    let mock = StewartMock::spawn(
        cfg,
        SharedWorld::with_ranges([None; 4]),
        MonotonicClock::new(),
    )
    .expect("spawn the mock");
    let addr: Address = format!("serial:{}:115200", mock.path())
        .parse()
        .expect("address");
    let clock: SharedClock = Arc::new(MonotonicClock::new());
    let t_open = clock.now_s();
    let driver = timeout(
        Duration::from_secs(5),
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
    Rig {
        mock,
        driver,
        stewart,
        clock,
        t_open,
    }
}

/// One `$LEGS` line as the controller received it.
#[derive(Debug, Clone, PartialEq)]
struct WireLegs {
    /// Index in the mock's received lines.
    index: usize,
    /// The six lengths as printed (mm, two decimals).
    text: [String; 6],
    /// The same, parsed (mm).
    mm: [f64; 6],
}

/// Parse `LEGS,<seq>,<l1>,…,<l6>` (the mock has already checked `*HH`): our own reading of
/// docs/stewart-protocol.md, not the host's codec.
fn parse_legs(index: usize, body: &str) -> Result<WireLegs, String> {
    let f: Vec<&str> = body.split(',').collect();
    if f.len() != 8 || f[0] != "LEGS" {
        return Err(format!("line {index} {body:?}: not LEGS with 6 lengths"));
    }
    f[1].parse::<u16>()
        .map_err(|_| format!("line {index} {body:?}: bad seq"))?;
    let mut text: [String; 6] = Default::default();
    let mut mm = [0.0; 6];
    for i in 0..6 {
        let s = f[2 + i];
        let two_decimals = s.split_once('.').is_some_and(|(a, b)| {
            !a.is_empty() && b.len() == 2 && b.bytes().all(|c| c.is_ascii_digit())
        });
        let v: f64 = s
            .parse()
            .map_err(|_| format!("line {index} {body:?}: leg {} not a number", i + 1))?;
        if !two_decimals || !v.is_finite() {
            return Err(format!(
                "line {index} {body:?}: leg {} {s:?} is not mm with two decimals",
                i + 1
            ));
        }
        text[i] = s.to_string();
        mm[i] = v;
    }
    Ok(WireLegs { index, text, mm })
}

/// The lengths the host must have printed for a pose: IK from the geometry, two decimals.
fn printed(stewart: &Stewart, pose: &Pose6) -> [String; 6] {
    stewart
        .leg_lengths(pose)
        .map(|l| format!("{:.2}", l * 1000.0))
}

/// Check everything the controller received in one flight; returns the worst ratios seen
/// (leg speed / limit, axis speed / limit) for the figures.
fn check_wire(
    stewart: &Stewart,
    stats: &StewartMockStats,
    log: &FlightLog,
    t_open: f64,
) -> Result<(f64, f64), String> {
    let cfg = stewart.config();
    let Actuator::Linear {
        min_mm,
        max_mm,
        max_speed_mm_s,
    } = cfg.actuator
    else {
        return Err("the default geometry is linear".into());
    };
    let vmax = cfg.limits.velocity_si();
    let mut wire = Vec::new();
    let mut stopped_at = None;
    for (i, body) in stats.received.iter().enumerate() {
        if body.starts_with("STOP,") && stopped_at.is_none() {
            stopped_at = Some(i);
        }
        if body.starts_with("HOME,") {
            stopped_at = None;
        }
        if body.starts_with("LEGS") {
            if let Some(s) = stopped_at {
                return Err(format!(
                    "line {i} {body:?} sent after $STOP (line {s}) with no $HOME"
                ));
            }
            wire.push(parse_legs(i, body)?);
        }
    }
    // 1. Every leg inside its stroke, and the legs describe a reachable pose.
    let mut guess = Pose6::ZERO;
    let mut poses = Vec::new();
    for w in &wire {
        for (i, l) in w.mm.iter().enumerate() {
            if !(*l >= min_mm && *l <= max_mm) {
                return Err(format!(
                    "line {}: leg {} = {l} mm outside [{min_mm}, {max_mm}]",
                    w.index,
                    i + 1
                ));
            }
        }
        let fk = stewart
            .fk(&w.mm.map(|l| l / 1000.0), &guess)
            .map_err(|e| format!("line {}: legs of no pose: {e}", w.index))?;
        guess = fk.pose;
        poses.push(fk.pose);
    }
    // 2. Host times: each wire line is the command the host logged with the same printed legs
    //    (re-sends repeat it). Walk both in order.
    let logged: Vec<(f64, [String; 6])> = log
        .commanded
        .iter()
        .map(|(now, _, p)| (*now, printed(stewart, &p.pose)))
        .collect();
    let mut k = 0usize;
    let mut times = Vec::with_capacity(wire.len());
    for (n, w) in wire.iter().enumerate() {
        while k < logged.len() && logged[k].1 != w.text {
            k += 1;
        }
        if k < logged.len() {
            times.push(Some((logged[k].0, k)));
        } else if wire[n..].iter().all(|x| x.text == w.text) {
            // The last command may have gone out, with its re-sends, and failed (no ACK, a
            // fault): the flight stopped without logging it.
            times.push(None);
        } else {
            return Err(format!(
                "line {}: LEGS the host never logged as commanded",
                w.index
            ));
        }
    }
    // 3. Between successive distinct commands: implied axis speeds (FK of the wire legs) and
    //    leg speeds within the limits (the jump margin, plus 0.01 mm of print rounding).
    let home_text = printed(stewart, &Pose6::ZERO);
    let home_mm = stewart.home_lengths().map(|l| l * 1000.0);
    let mut prev: (f64, [f64; 6], Pose6, [String; 6]) = (t_open, home_mm, Pose6::ZERO, home_text);
    let (mut worst_leg, mut worst_axis) = (0.0f64, 0.0f64);
    for ((w, pose), t) in wire.iter().zip(&poses).zip(&times) {
        let Some((t, k)) = *t else { continue };
        if w.text == prev.3 {
            // Same legs again (a hold or a re-send): the reference moves on in time.
            prev.0 = prev.0.max(log_time_of_last_equal(&logged, k, &w.text));
            continue;
        }
        let dt = t - prev.0;
        if !(dt > 0.0) {
            return Err(format!(
                "line {}: new legs with no time since the last ({dt} s)",
                w.index
            ));
        }
        for i in 0..6 {
            let speed = ((w.mm[i] - prev.1[i]).abs() - 0.011).max(0.0) / dt;
            if let Some(max) = max_speed_mm_s {
                worst_leg = worst_leg.max(speed / max);
                if speed > max * JUMP_MARGIN {
                    return Err(format!(
                        "line {}: leg {} moves {:.2} mm in {:.1} ms = {speed:.0} mm/s > {max} mm/s",
                        w.index,
                        i + 1,
                        w.mm[i] - prev.1[i],
                        dt * 1e3
                    ));
                }
            }
        }
        let d = pose.sub(&prev.2);
        for axis in Axis::ALL {
            let slack = if matches!(axis, Axis::Roll | Axis::Pitch | Axis::Yaw) {
                2e-4
            } else {
                2e-5
            };
            let speed = (d.get(axis).abs() - slack).max(0.0) / dt;
            worst_axis = worst_axis.max(speed / vmax.get(axis));
            if speed > vmax.get(axis) * JUMP_MARGIN {
                return Err(format!(
                    "line {}: {axis} implied speed {speed:.4}/s over {:.1} ms above {:.4}/s",
                    w.index,
                    dt * 1e3,
                    vmax.get(axis)
                ));
            }
        }
        prev = (
            log_time_of_last_equal(&logged, k, &w.text),
            w.mm,
            *pose,
            w.text.clone(),
        );
    }
    Ok((worst_leg, worst_axis))
}

/// The host time of the last of the run of logged commands equal to `text` starting at `k`.
fn log_time_of_last_equal(logged: &[(f64, [String; 6])], k: usize, text: &[String; 6]) -> f64 {
    let mut j = k;
    while j + 1 < logged.len() && logged[j + 1].1 == *text {
        j += 1;
    }
    logged[j].0
}

/// A size: mostly within what the bench can fly, often far beyond it (the legs have ±80 mm of
/// stroke; the velocity limits are 0.15 m/s and 40°/s).
fn size() -> impl Strategy<Value = f64> {
    prop_oneof![3 => 0.0..0.15f64, 1 => 0.15..1.0f64]
}

/// A random segment, as TOML. Amplitudes reach far past the workspace and periods go short
/// enough to break the velocity and acceleration limits.
fn segment() -> impl Strategy<Value = String> {
    let axis = prop_oneof![
        Just("x"),
        Just("y"),
        Just("z"),
        Just("roll"),
        Just("pitch"),
        Just("yaw")
    ];
    let period = prop_oneof![3 => 1.0..4.0f64, 1 => 0.25..1.0f64];
    let component = (axis, size(), period, 0.0..360.0f64).prop_map(|(a, amp, p, ph)| {
        let amp = if matches!(a, "roll" | "pitch" | "yaw") {
            format!("amplitude_deg = {:.3}", amp * 25.0)
        } else {
            format!("amplitude_m = {:.4}", amp * 0.12)
        };
        format!("{{ axis = \"{a}\", {amp}, period_s = {p:.3}, phase_deg = {ph:.1} }}")
    });
    let dur = 0.2..0.8f64;
    prop_oneof![
        dur.clone()
            .prop_map(|d| format!("kind = \"hold\"\nduration_s = {d:.3}\n")),
        (dur.clone(), prop::array::uniform6(size()), prop::array::uniform6(any::<bool>())).prop_map(|(d, mut v, neg)| {
            for i in 0..6 {
                if neg[i] {
                    v[i] = -v[i];
                }
            }
            format!(
                "kind = \"ramp\"\nduration_s = {d:.3}\nto = {{ x_m = {:.4}, y_m = {:.4}, z_m = {:.4}, \
                 roll_deg = {:.3}, pitch_deg = {:.3}, yaw_deg = {:.3} }}\n",
                v[0] * 0.1,
                v[1] * 0.1,
                v[2] * 0.1,
                v[3] * 20.0,
                v[4] * 20.0,
                v[5] * 20.0
            )
        }),
        (dur.clone(), prop::collection::vec(component, 1..4)).prop_map(|(d, c)| {
            format!(
                "kind = \"sines\"\nduration_s = {d:.3}\ncomponents = [{}]\n",
                c.join(", ")
            )
        }),
        (
            dur,
            any::<bool>(),
            (0.2..6.0f64, 2.0..12.0f64, 0u64..1_000_000, 0.05..4.0f64),
            prop::option::of((size(), size())),
        )
            .prop_map(|(d, jonswap, (hs, tp, seed, scale), scaled)| {
                let mut t = format!(
                    "kind = \"sea_state\"\nduration_s = {d:.3}\nspectrum = \"{}\"\nhs_m = {hs:.3}\n\
                     tp_s = {tp:.3}\nseed = {seed}\ntime_scale = {scale:.3}\n",
                    if jonswap { "jonswap" } else { "pierson_moskowitz" }
                );
                if let Some((h, a)) = scaled {
                    let _ = write!(t, "heave_max_m = {:.4}\ntilt_max_deg = {:.3}\n", h * 0.12, a * 25.0);
                }
                t
            }),
    ]
}

/// A fault injected mid-flight, or none.
fn fault() -> impl Strategy<Value = Option<StewartFault>> {
    prop_oneof![
        3 => Just(None),
        1 => Just(Some(StewartFault::Latch("DRIVE"))),
        1 => Just(Some(StewartFault::Latch("LIMIT"))),
        1 => Just(Some(StewartFault::MuteFeedback(Duration::from_millis(400)))),
        1 => Just(Some(StewartFault::Freeze(Duration::from_millis(300)))),
        1 => (1usize..4).prop_map(|n| Some(StewartFault::CorruptAcks(n))),
        1 => (1usize..6).prop_map(|n| Some(StewartFault::CorruptOutput(n))),
    ]
}

fn profile_text(blend: f64, segments: &[String]) -> String {
    let mut t = format!("name = \"random\"\nblend_s = {blend:.3}\n");
    for s in segments {
        let _ = write!(t, "[[segment]]\n{s}");
    }
    t
}

fn runtime() -> tokio::runtime::Runtime {
    tokio::runtime::Builder::new_multi_thread()
        .worker_threads(2)
        .enable_all()
        .build()
        .expect("tokio runtime")
}

proptest! {
    // Each case flies about a second in real time through a PTY: few cases, no shrinking
    // marathons, no persistence file in the source tree.
    #![proptest_config(ProptestConfig {
        cases: 14,
        max_shrink_iters: 16,
        failure_persistence: None,
        ..ProptestConfig::default()
    })]

    #[test]
    fn no_legs_line_leaves_the_host_outside_leg_or_rate_limits(
        blend in 0.0..0.5f64,
        segments in prop::collection::vec(segment(), 1..4),
        fault in fault(),
        fault_at in 0.05..0.8f64,
    ) {
        let text = profile_text(blend, &segments);
        let profile = match Profile::from_toml(&text, Path::new("."), "<random>") {
            Ok(p) => p,
            // A segment the builder itself refuses (e.g. a spectrum it cannot scale) is not a
            // flight; the property is about what does fly.
            Err(e) => { println!("not a profile: {e}"); return Ok(()); }
        };
        let rt = runtime();
        let (stats, log, result, stewart, t_open) = rt.block_on(async {
            let mut r = rig().await;
            let mut log = FlightLog::default();
            let mock = &r.mock;
            let flight = fly(&profile, &mut r.driver, r.clock.as_ref(), RATE_HZ, &mut log);
            let inject = async {
                tokio::time::sleep(Duration::from_secs_f64(fault_at)).await;
                if let Some(f) = fault {
                    mock.inject(f);
                }
            };
            let (res, ()) = tokio::join!(timeout(Duration::from_secs(10), flight), inject);
            // Let the last lines reach the controller.
            tokio::time::sleep(Duration::from_millis(30)).await;
            let result = match res {
                Ok(Ok(())) => "completed".to_string(),
                Ok(Err(e)) => format!("stopped: {e}"),
                Err(_) => "hung".to_string(),
            };
            (r.mock.stats(), log, result, r.stewart.clone(), r.t_open)
        });
        prop_assert_ne!(result.as_str(), "hung");
        let n_legs = stats.received.iter().filter(|l| l.starts_with("LEGS")).count();
        match check_wire(&stewart, &stats, &log, t_open) {
            Ok((leg, axis)) => println!(
                "{:>4} LEGS, fault {fault:?} at {fault_at:.2} s, {result}; worst leg speed {:.1} %, \
                 worst axis speed {:.1} % of the limit",
                n_legs, leg * 100.0, axis * 100.0
            ),
            Err(why) => {
                return Err(TestCaseError::fail(format!("{why}\nprofile:\n{text}\nresult: {result}")));
            }
        }
    }
}

#[test]
fn the_checker_itself_rejects_bad_lines() {
    // The property is only as good as its checker: out-of-stroke, jumps, malformed numbers and
    // LEGS after STOP must all be caught.
    let stewart = Stewart::new(StewartConfig::default()).unwrap();
    let home = stewart.home_lengths().map(|l| l * 1000.0);
    let legs = |v: [f64; 6]| {
        let mut s = "LEGS,1".to_string();
        for l in v {
            let _ = write!(s, ",{l:.2}");
        }
        s
    };
    let stats = |lines: Vec<String>| StewartMockStats {
        received_us: (0..lines.len() as u64).map(|k| k * 20_000).collect(),
        received: lines,
        ..Default::default()
    };
    let mut up = Pose6::ZERO;
    up.z = 0.002;
    let log_of = |poses: &[Pose6], t0: f64| FlightLog {
        commanded: poses
            .iter()
            .enumerate()
            .map(|(k, p)| {
                (
                    t0 + 0.02 * (k + 1) as f64,
                    0.0,
                    crhf_platform::stewart::PlatformPose::at_rest(*p),
                )
            })
            .collect(),
        feedback: vec![],
    };
    let l_up = stewart.leg_lengths(&up).map(|l| l * 1000.0);
    // A slow step up is fine.
    let good = stats(vec![legs(l_up)]);
    assert!(check_wire(&stewart, &good, &log_of(&[up], 0.0), 0.0).is_ok());
    // The same step in 1 ms is a jump.
    let e = check_wire(&stewart, &good, &log_of(&[up], -0.019), 0.0).unwrap_err();
    assert!(e.contains("mm/s") || e.contains("implied"), "{e}");
    // Out of stroke.
    let mut far = home;
    far[2] = 600.0;
    let e = check_wire(
        &stewart,
        &stats(vec![legs(far)]),
        &FlightLog::default(),
        0.0,
    )
    .unwrap_err();
    assert!(e.contains("outside"), "{e}");
    // After STOP.
    let e = check_wire(
        &stewart,
        &stats(vec!["STOP,0".into(), legs(l_up)]),
        &log_of(&[up], 0.0),
        0.0,
    )
    .unwrap_err();
    assert!(e.contains("after $STOP"), "{e}");
    // Malformed.
    assert!(parse_legs(0, "LEGS,1,480.0,480.00,480.00,480.00,480.00,480.00").is_err());
    assert!(parse_legs(0, "LEGS,1,nan,480.00,480.00,480.00,480.00,480.00").is_err());
    assert!(parse_legs(0, "LEGS,1,480.00,480.00").is_err());
}

/// One `$STOP` latency sample, µs on the controller's clock.
async fn stop_latency(kind: &str) -> Option<(u64, String)> {
    let mut r = rig().await;
    let profile = Profile::from_toml(
        "name = \"t\"\n[[segment]]\nkind = \"sines\"\nduration_s = 3.0\n\
         components = [{ axis = \"z\", amplitude_m = 0.01, period_s = 2.0 }]\n",
        Path::new("."),
        "<t>",
    )
    .expect("profile");
    let mut log = FlightLog::default();
    let mock = &r.mock;
    let flight = fly(&profile, &mut r.driver, r.clock.as_ref(), RATE_HZ, &mut log);
    let watch = async {
        tokio::time::sleep(Duration::from_millis(400)).await;
        match kind {
            "fault" => mock.inject(StewartFault::Latch("DRIVE")),
            _ => mock.inject(StewartFault::MuteFeedback(Duration::from_millis(1500))),
        }
        let deadline = tokio::time::Instant::now() + Duration::from_secs(3);
        while tokio::time::Instant::now() < deadline {
            let s = mock.stats();
            if let Some(i) = s.received.iter().position(|l| l.starts_with("STOP,")) {
                return Some((s, i));
            }
            tokio::time::sleep(Duration::from_millis(2)).await;
        }
        None
    };
    let (_, got) = tokio::join!(timeout(Duration::from_secs(10), flight), watch);
    let (s, i) = got?;
    let stop_us = s.received_us[i];
    match kind {
        "fault" => {
            let f = *s.faults_sent_us.first()?;
            Some((stop_us.saturating_sub(f), "after $FAULT was sent".into()))
        }
        _ => {
            // The host's watchdog is 200 ms of silence: detection is due 200 ms after the last $FB.
            let due = s.last_feedback_us + 200_000;
            Some((
                stop_us.saturating_sub(due),
                "after the 200 ms feedback watchdog expired".into(),
            ))
        }
    }
}

#[test]
fn stop_latency_after_a_detected_fault_figure() {
    let rt = runtime();
    for kind in ["fault", "stall"] {
        let mut v: Vec<u64> = Vec::new();
        let mut what = String::new();
        for _ in 0..5 {
            let (us, w) = rt
                .block_on(stop_latency(kind))
                .unwrap_or_else(|| panic!("no $STOP reached the controller ({kind})"));
            v.push(us);
            what = w;
        }
        v.sort_unstable();
        println!(
            "FIGURE $STOP latency {what}: median {:.1} ms, max {:.1} ms over {} runs \
             (controller clock; target ≤ 20 ms)",
            v[v.len() / 2] as f64 / 1e3,
            v[v.len() - 1] as f64 / 1e3,
            v.len()
        );
    }
}
