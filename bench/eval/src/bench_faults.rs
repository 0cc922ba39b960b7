//! `crhf bench faults`: the fault-injection matrix on the live mocked bench (issue 8). Each row
//! injects one fault into the mocks, then reads detection and recovery from the daemon's own health
//! events and counts, independently of the daemon, what reached the autopilot (the judging loopback
//! peer) and the platform (every `$LEGS` the controller mock received). No paper equations.

use anyhow::Context;
use crhf_calibration::calibrate_tof::{calibrate, TofCalibArgs};
use crhf_clock::MockClock;
use crhf_daemon::fault_sources::{CameraFault, CameraFaults};
use crhf_daemon::mock_bench::{live_bench, LiveBench, LiveFaults, MockBenchArgs, PeerTarget};
use crhf_daemon::pipeline::{self, DaemonReport, HealthEvent, HealthKind};
use crhf_hw_mocks::autopilot_mock::{AutopilotFault, AutopilotKind, AutopilotMock};
use crhf_hw_mocks::stewart_mock::{StewartFault, StewartMock, StewartMockStats};
use crhf_hw_mocks::tof_mock::{TofFault, TofMock};
use crhf_hw_mocks::world::RisingCamera;
use crhf_platform::stewart::{Actuator, Stewart};
use crhf_runs::synth::SceneArgs;
use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::time::Duration;

/// Arguments of `crhf bench faults`.
#[derive(clap::Args, Debug, Clone)]
pub struct FaultsArgs {
    /// Run only these rows (by id, repeatable); default: all. `--list` prints the ids.
    #[arg(long)]
    pub only: Vec<String>,
    /// Print the rows and what each injects, then exit.
    #[arg(long)]
    pub list: bool,
    /// Working directory (the calibration run, the ToF ports' stable links).
    #[arg(long, default_value = "faults-out")]
    pub out: PathBuf,
    /// Scene seed.
    #[arg(long, default_value_t = 1)]
    pub seed: u64,
}

/// When a fault is injected, run-clock seconds after the pipeline starts (the platform is homed
/// and flying the profile by then, the estimator tracking).
pub const INJECT_AT_S: f64 = 2.5;
/// Seconds of bench per row.
pub const ROW_DURATION_S: f64 = 6.5;
/// The `$STOP` budget: fault detected → `$STOP` at the controller (s). A printed target.
pub const STOP_TARGET_S: f64 = 0.020;

/// What a row does to the bench.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Injection {
    /// The same ToF fault into each listed sensor (1..=4).
    Tof(&'static [u8], TofFault),
    /// A Stewart-controller fault.
    Stewart(StewartFault),
    /// A camera fault (the frame source wrapper).
    Camera(CameraFault),
    /// Step the run clock every device and the daemon read by this much (s).
    ClockStep(f64),
    /// A fault of the mock autopilot.
    Autopilot(AutopilotFault),
}

/// Who the feed goes to.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Peer {
    /// The judging loopback peer (ardupilot profile; answers nothing).
    Loopback,
    /// The mock autopilot, as this kind, with the daemon on this profile (`ardupilot`, `px4`).
    Autopilot(AutopilotKind, &'static str),
}

/// One row of the matrix.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct FaultRow {
    /// Short id (`--only`, test names).
    pub id: &'static str,
    /// What is injected, in words.
    pub what: &'static str,
    /// The injection.
    pub inject: Injection,
    /// How long the fault lasts (s): recovery is timed from its end (0: instantaneous or
    /// permanent, timed from the injection).
    pub lasts_s: f64,
    /// Health sources that must report it (all of them) and later recover.
    pub sources: &'static [&'static str],
    /// The daemon must put `$STOP` on the wire for it.
    pub expects_stop: bool,
    /// Who the feed goes to.
    pub peer: Peer,
}

impl FaultRow {
    /// Seconds of bench the row runs: the fault, then at least 2 s to recover.
    pub fn duration_s(&self) -> f64 {
        ROW_DURATION_S.max(INJECT_AT_S + self.lasts_s + 2.0)
    }
}

const fn silence(
    id: &'static str,
    what: &'static str,
    s: &'static [u8],
    src: &'static [&'static str],
) -> FaultRow {
    FaultRow {
        id,
        what,
        inject: Injection::Tof(s, TofFault::Silence(Duration::from_millis(1500))),
        lasts_s: 1.5,
        sources: src,
        expects_stop: false,
        peer: Peer::Loopback,
    }
}

/// Every row, in the order the table prints them.
pub const ROWS: &[FaultRow] = &[
    silence("tof1-silent", "ToF 1 silent 1.5 s", &[1], &["tof1"]),
    silence("tof2-silent", "ToF 2 silent 1.5 s", &[2], &["tof2"]),
    silence("tof3-silent", "ToF 3 silent 1.5 s", &[3], &["tof3"]),
    silence("tof4-silent", "ToF 4 silent 1.5 s", &[4], &["tof4"]),
    silence(
        "tof-two-silent",
        "ToF 1+3 silent 1.5 s",
        &[1, 3],
        &["tof1", "tof3"],
    ),
    silence(
        "tof-all-silent",
        "all ToF silent 1.5 s",
        &[1, 2, 3, 4],
        &["tof1", "tof2", "tof3", "tof4"],
    ),
    FaultRow {
        id: "tof-garbage",
        what: "ToF 2 garbage burst 600 B",
        inject: Injection::Tof(&[2], TofFault::GarbageBurst(600)),
        lasts_s: 0.0,
        sources: &["tof2"],
        expects_stop: false,
        peer: Peer::Loopback,
    },
    FaultRow {
        id: "tof-wrong-baud",
        what: "ToF 3 wrong-baud noise 1 s",
        inject: Injection::Tof(&[3], TofFault::WrongBaud(Duration::from_secs(1))),
        lasts_s: 1.0,
        sources: &["tof3"],
        expects_stop: false,
        peer: Peer::Loopback,
    },
    FaultRow {
        id: "tof-replug",
        what: "ToF 4 port gone 1 s, back",
        inject: Injection::Tof(&[4], TofFault::Replug(Duration::from_secs(1))),
        lasts_s: 1.0,
        sources: &["tof4"],
        expects_stop: false,
        peer: Peer::Loopback,
    },
    FaultRow {
        id: "camera-stall",
        what: "camera stall 2 s",
        inject: Injection::Camera(CameraFault::Stall(Duration::from_secs(2))),
        lasts_s: 2.0,
        sources: &["camera"],
        expects_stop: false,
        peer: Peer::Loopback,
    },
    FaultRow {
        id: "camera-black",
        what: "black frames 1 s",
        inject: Injection::Camera(CameraFault::Black(Duration::from_secs(1))),
        lasts_s: 1.0,
        sources: &["camera"],
        expects_stop: false,
        peer: Peer::Loopback,
    },
    FaultRow {
        id: "camera-saturated",
        what: "saturated frames 1 s",
        inject: Injection::Camera(CameraFault::Saturated(Duration::from_secs(1))),
        lasts_s: 1.0,
        sources: &["camera"],
        expects_stop: false,
        peer: Peer::Loopback,
    },
    FaultRow {
        id: "camera-torn",
        what: "torn frames 1 s",
        inject: Injection::Camera(CameraFault::Torn(Duration::from_secs(1))),
        lasts_s: 1.0,
        sources: &["camera"],
        expects_stop: false,
        peer: Peer::Loopback,
    },
    FaultRow {
        id: "tag-occluded-short",
        what: "tag occluded 0.2 s",
        inject: Injection::Camera(CameraFault::Occlude(Duration::from_millis(200))),
        lasts_s: 0.2,
        sources: &["output"],
        expects_stop: false,
        peer: Peer::Loopback,
    },
    FaultRow {
        id: "tag-occluded-long",
        what: "tag occluded 3 s",
        inject: Injection::Camera(CameraFault::Occlude(Duration::from_secs(3))),
        lasts_s: 3.0,
        sources: &["output"],
        expects_stop: false,
        peer: Peer::Loopback,
    },
    FaultRow {
        id: "clock-step-forward",
        what: "our clock steps +0.5 s",
        inject: Injection::ClockStep(0.5),
        lasts_s: 0.0,
        sources: &["clock"],
        expects_stop: false,
        peer: Peer::Loopback,
    },
    FaultRow {
        id: "clock-step-back",
        what: "our clock steps -0.5 s",
        inject: Injection::ClockStep(-0.5),
        lasts_s: 0.0,
        sources: &["clock"],
        expects_stop: false,
        peer: Peer::Loopback,
    },
    FaultRow {
        id: "mavlink-gone",
        what: "MAVLink peer gone 3 s, back",
        inject: Injection::Autopilot(AutopilotFault::Gone(Duration::from_secs(3))),
        lasts_s: 3.0,
        sources: &["mavlink"],
        expects_stop: false,
        peer: Peer::Autopilot(AutopilotKind::ArduPilot, "ardupilot"),
    },
    FaultRow {
        id: "vehicle-stale-px4",
        what: "vehicle attitude stale 1 s (px4)",
        inject: Injection::Autopilot(AutopilotFault::AttitudeStale(Duration::from_secs(1))),
        lasts_s: 1.0,
        sources: &["vehicle"],
        expects_stop: false,
        peer: Peer::Autopilot(AutopilotKind::Px4, "px4"),
    },
    FaultRow {
        id: "stewart-nak",
        what: "Stewart $NAK CHECKSUM x2",
        inject: Injection::Stewart(StewartFault::NakLegs(2)),
        lasts_s: 0.0,
        sources: &["platform"],
        expects_stop: false,
        peer: Peer::Loopback,
    },
    FaultRow {
        id: "stewart-fault",
        what: "Stewart $FAULT,DRIVE",
        inject: Injection::Stewart(StewartFault::Latch("DRIVE")),
        lasts_s: 0.0,
        sources: &["platform"],
        expects_stop: true,
        peer: Peer::Loopback,
    },
    FaultRow {
        id: "stewart-fb-stall",
        what: "Stewart feedback stall 0.6 s",
        inject: Injection::Stewart(StewartFault::MuteFeedback(Duration::from_millis(600))),
        lasts_s: 0.6,
        sources: &["platform"],
        expects_stop: true,
        peer: Peer::Loopback,
    },
    FaultRow {
        id: "stewart-dead",
        what: "Stewart dead mid-profile",
        inject: Injection::Stewart(StewartFault::Disconnect),
        lasts_s: 0.0,
        sources: &["platform"],
        expects_stop: false,
        peer: Peer::Loopback,
    },
];

/// The row with this id.
pub fn row(id: &str) -> Option<&'static FaultRow> {
    ROWS.iter().find(|r| r.id == id)
}

/// What one row measured.
#[derive(Debug, Clone)]
pub struct RowResult {
    /// The row.
    pub row: FaultRow,
    /// Injection time (run clock, s).
    pub injected_s: f64,
    /// Injection → the daemon's first event for every source (s); `None`: not detected.
    pub detected_after_s: Option<f64>,
    /// What the output did between injection and recovery (the `output` events).
    pub output: String,
    /// End of the fault → the daemon's recovery event for every source (s); `None`: not recovered.
    pub recovered_after_s: Option<f64>,
    /// LANDING_TARGETs the peer judged stale or invalid (must be 0).
    pub bad_targets: u64,
    /// LANDING_TARGETs the peer received.
    pub targets: u64,
    /// The first stale or invalid one, if any.
    pub first_bad_target: Option<PeerTarget>,
    /// Valid targets the peer received after recovery (the feed continuing).
    pub targets_after_recovery: u64,
    /// `$LEGS` lines outside the stroke or the leg-speed limit, or after a `$STOP` with no `$HOME`
    /// (must be 0), with the first one described.
    pub bad_legs: (u64, Option<String>),
    /// `$LEGS` lines the controller received.
    pub legs: u64,
    /// Fault detected → `$STOP` written by the driver (s).
    pub stop_written_s: Option<f64>,
    /// Fault detected → `$STOP` received by the controller mock (s).
    pub stop_seen_s: Option<f64>,
    /// The daemon's report.
    pub report: DaemonReport,
}

impl RowResult {
    /// Everything the row must show: detected, recovered, the feed continuing, both counts zero,
    /// and `$STOP` on the wire where the fault calls for one.
    pub fn failures(&self) -> Vec<String> {
        let mut f = Vec::new();
        if self.detected_after_s.is_none() {
            f.push("not detected".to_string());
        }
        if self.recovered_after_s.is_none() {
            f.push("not recovered".to_string());
        }
        if self.targets_after_recovery == 0 {
            f.push("no valid target after recovery".to_string());
        }
        if self.bad_targets > 0 {
            let first = self.first_bad_target.map_or(String::new(), |t| {
                format!(
                    " (first: captured {:.3} s, age {:.1} ms, {:.1} cm off truth)",
                    t.t_capture_s,
                    t.age_s * 1e3,
                    t.error_m * 1e2
                )
            });
            f.push(format!(
                "{} stale/invalid targets sent{first}",
                self.bad_targets
            ));
        }
        if self.bad_legs.0 > 0 {
            f.push(format!(
                "{} legs outside limits ({})",
                self.bad_legs.0,
                self.bad_legs.1.as_deref().unwrap_or("")
            ));
        }
        if self.row.expects_stop && self.stop_seen_s.is_none() {
            f.push("no $STOP reached the controller".to_string());
        }
        f
    }
}

/// First event of `source` at or after `t` matching `pred`.
fn first_event<'a>(
    ev: &'a [HealthEvent],
    source: &str,
    t: f64,
    pred: impl Fn(HealthKind) -> bool,
) -> Option<&'a HealthEvent> {
    ev.iter()
        .find(|e| e.source == source && e.t_s >= t && pred(e.kind))
}

/// Detection and recovery of a row from the daemon's events: (detected after, recovered after).
/// Detected: every source's first non-recovered event at or after the injection, timed from it.
/// Recovered: every source's first recovered event after its last trouble event of the fault
/// (from the injection to the fault's end, or to the detection for an instantaneous fault; later
/// trouble is not the fault's), timed from the end of the fault; 0 when an intermittent fault's
/// last effect had already cleared before the fault ended. Events after `t_stop` (the run's own
/// shutdown) are ignored.
pub fn detection(
    row: &FaultRow,
    ev: &[HealthEvent],
    injected_s: f64,
    t_stop: f64,
) -> (Option<f64>, Option<f64>) {
    // A millisecond of slack: the injection is stamped just after the mock was told.
    let t0 = injected_s - 1e-3;
    let t_end = injected_s + row.lasts_s;
    let mut det: Option<f64> = Some(0.0);
    let mut rec: Option<f64> = Some(0.0);
    for src in row.sources {
        let d = first_event(ev, src, t0, |k| k != HealthKind::Recovered);
        det = match (det, d) {
            (Some(a), Some(e)) => Some(a.max(e.t_s - injected_s)),
            _ => None,
        };
        let r = d.and_then(|d| {
            let window_end = t_end.max(d.t_s);
            let mine: Vec<&HealthEvent> = ev
                .iter()
                .filter(|e| e.source == *src && e.t_s >= t0 && e.t_s <= t_stop)
                .collect();
            let last = mine
                .iter()
                .rposition(|e| e.kind != HealthKind::Recovered && e.t_s <= window_end)?;
            mine[last + 1..]
                .iter()
                .find(|e| e.kind == HealthKind::Recovered)
                .copied()
        });
        rec = match (rec, r) {
            (Some(a), Some(e)) => Some(a.max((e.t_s - t_end).max(0.0))),
            _ => None,
        };
    }
    (det, if det.is_some() { rec } else { None })
}

/// The output events in `[from, to]`, summarised (`nominal` if there were none).
fn output_summary(ev: &[HealthEvent], from: f64, to: f64) -> String {
    let mut seen: Vec<String> = Vec::new();
    for e in ev
        .iter()
        .filter(|e| e.source == "output" && e.t_s >= from && e.t_s <= to)
    {
        let what = match e.kind {
            HealthKind::Invalid => "invalid".to_string(),
            HealthKind::Recovered => continue,
            _ => e.detail.split(": ").nth(1).unwrap_or(&e.detail).to_string(),
        };
        if !seen.contains(&what) {
            seen.push(what);
        }
    }
    if seen.is_empty() {
        "nominal".into()
    } else {
        seen.join(", ")
    }
}

/// Check every `$LEGS` the controller received against the geometry, independently of the host:
/// each leg inside its stroke, leg speed between successive commands (by the controller's receive
/// times) within 1.1 × the actuator's limit, nothing between a `$STOP` and the next `$HOME`.
/// Returns (violations, the first described, `$LEGS` count).
pub fn check_legs(stewart: &Stewart, stats: &StewartMockStats) -> (u64, Option<String>, u64) {
    let Actuator::Linear {
        min_mm,
        max_mm,
        max_speed_mm_s,
    } = stewart.config().actuator
    else {
        return (1, Some("not a linear actuator geometry".into()), 0);
    };
    let mut bad = 0u64;
    let mut first = None;
    let mut legs_n = 0u64;
    let mut stopped = false;
    let mut prev: Option<(f64, [f64; 6])> = None;
    // The host commands at 50 Hz: two lines closer than half a period are judged at half a period
    // (receive-time jitter is not speed).
    let min_dt = 0.5 / 50.0;
    for (i, body) in stats.received.iter().enumerate() {
        let t = stats.received_t_s.get(i).copied().unwrap_or(0.0);
        if body.starts_with("STOP,") {
            stopped = true;
            prev = None;
            continue;
        }
        if body.starts_with("HOME,") {
            stopped = false;
            prev = None;
            continue;
        }
        if !body.starts_with("LEGS,") {
            continue;
        }
        legs_n += 1;
        let f: Vec<&str> = body.split(',').collect();
        let mm: Vec<f64> = f.iter().skip(2).filter_map(|v| v.parse().ok()).collect();
        let mut why = None;
        if mm.len() != 6 || mm.iter().any(|v| !v.is_finite()) {
            why = Some(format!("line {i} {body:?}: not six lengths"));
        } else if stopped {
            why = Some(format!("line {i}: $LEGS after $STOP without $HOME"));
        } else if let Some(l) = mm.iter().find(|l| **l < min_mm || **l > max_mm) {
            why = Some(format!("line {i}: leg {l} mm outside [{min_mm}, {max_mm}]"));
        } else if let (Some((tp, lp)), Some(vmax)) = (prev, max_speed_mm_s) {
            let dt = (t - tp).max(min_dt);
            let v = mm
                .iter()
                .zip(&lp)
                .map(|(a, b)| ((a - b).abs() - 0.01).max(0.0) / dt)
                .fold(0.0, f64::max);
            if v > 1.1 * vmax {
                why = Some(format!("line {i}: leg speed {v:.0} mm/s over {vmax} mm/s"));
            }
        }
        if mm.len() == 6 {
            let mut a = [0.0; 6];
            a.copy_from_slice(&mm);
            // A re-send repeats the legs: the command's time is its first arrival.
            if prev.is_none_or(|(_, p)| p != a) {
                prev = Some((t, a));
            }
        }
        if let Some(w) = why {
            bad += 1;
            first.get_or_insert(w);
        }
    }
    (bad, first, legs_n)
}

/// Make (once per directory) the calibration the rows fly with: the synthetic ToF calibration run
/// (camera rising over the pads), calibrated; and dry-run the built-in profile the rows fly
/// (each row then skips it).
pub fn prepare_calibration(dir: &Path, seed: u64) -> anyhow::Result<PathBuf> {
    crhf_daemon::mock_bench::check_profile(
        &crhf_daemon::mock_bench::load_profile(None)?,
        &crhf_devices::probe::load_platform(None)?,
    )?;
    let calib = dir.join("tof_calibration").join("calib.toml");
    if calib.is_file() {
        return Ok(calib);
    }
    let run = dir.join("tof_calibration");
    if run.exists() {
        std::fs::remove_dir_all(&run)?;
    }
    let scene = SceneArgs {
        seed,
        ..SceneArgs::default()
    };
    crhf_runs::synth::tof_calibration(&run, &scene, RisingCamera::default())?;
    let c = calibrate(&TofCalibArgs::for_run(&run))?;
    c.save(&calib)?;
    Ok(calib)
}

fn sim_args(seed: u64, row: &FaultRow) -> MockBenchArgs {
    MockBenchArgs {
        profile: None,
        duration: Some(row.duration_s()),
        height: 1.2,
        mavlink: None,
        autopilot: match row.peer {
            Peer::Loopback => "ardupilot".into(),
            Peer::Autopilot(_, profile) => profile.into(),
        },
        realtime: true,
        frames_every: 0,
        kill_tof: vec![],
        kill_stewart: None,
        status_every: 0.0,
        scene: SceneArgs {
            seed,
            ..SceneArgs::default()
        },
    }
}

fn inject(
    inj: Injection,
    tof: &[TofMock],
    stewart: &StewartMock,
    camera: Option<&CameraFaults>,
    clock: Option<&MockClock>,
    autopilot: Option<&AutopilotMock>,
) {
    match inj {
        Injection::Autopilot(f) => {
            if let Some(a) = autopilot {
                a.inject(f);
            }
        }
        Injection::Tof(sensors, f) => {
            for s in sensors {
                if let Some(m) = tof.get(*s as usize - 1) {
                    m.inject(f);
                }
            }
        }
        Injection::Stewart(f) => stewart.inject(f),
        Injection::Camera(f) => {
            if let Some(c) = camera {
                c.inject(f);
            }
        }
        Injection::ClockStep(d) => {
            if let Some(c) = clock {
                c.step(d);
            }
        }
    }
}

/// The mock autopilot's own judgement of each LANDING_TARGET, as [`PeerTarget`]s: stale or from
/// the future on its clock (through its TIMESYNC), non-finite, not position-valid, or far from truth.
fn autopilot_targets(a: &AutopilotMock) -> Vec<PeerTarget> {
    a.targets()
        .iter()
        .map(|t| PeerTarget {
            t_recv_s: f64::NAN,
            t_capture_s: t.time_usec as f64 * 1e-6,
            stale: t.stale || t.future,
            invalid: t.non_finite
                || !t.position_valid
                || t.truth_error_m.is_some_and(|e| !(e <= 0.02)),
            age_s: t.age_s.unwrap_or(f64::NAN),
            error_m: t.truth_error_m.unwrap_or(f64::NAN),
        })
        .collect()
}

/// Run one row on a fresh live bench (its own runtime, ~[`ROW_DURATION_S`] of wall clock).
pub fn run_row(row: &FaultRow, calib: &Path, work: &Path, seed: u64) -> anyhow::Result<RowResult> {
    let links = work.join(format!("ports-{}", row.id));
    std::fs::create_dir_all(&links)?;
    let args = sim_args(seed, row);
    let rt = crhf_daemon::runtime()?;
    let r = rt.block_on(run_row_async(row, &args, calib, &links));
    let _ = std::fs::remove_dir_all(&links);
    r
}

async fn run_row_async(
    row: &FaultRow,
    args: &MockBenchArgs,
    calib: &Path,
    links: &Path,
) -> anyhow::Result<RowResult> {
    let LiveBench {
        devices,
        cfg,
        tof_mocks,
        stewart_mock,
        peer,
        stewart,
        epoch,
        camera_faults,
        clock,
        autopilot,
        ..
    } = live_bench(
        args,
        calib,
        None,
        LiveFaults {
            tof_links: Some(links),
            camera_and_clock: true,
            autopilot: match row.peer {
                Peer::Loopback => None,
                Peer::Autopilot(kind, _) => Some(kind),
            },
            profile_checked: true,
        },
    )
    .await
    .context("assembling the mocked bench")?;
    let autopilot = autopilot.map(Arc::new);
    let (tof_mocks, stewart_mock) = (Arc::new(tof_mocks), Arc::new(stewart_mock));
    let (_stop_tx, stop) = tokio::sync::watch::channel(false);
    // Injection and the daemon's events on the run clock (stepped in the clock rows); the peer's
    // capture times and the mocks' on the world clock (the epoch): world = run - step offset.
    let run_now = {
        let c = clock.clone();
        move || match &c {
            Some(c) => crhf_clock::Clock::now_s(c.as_ref()),
            None => epoch.elapsed().as_secs_f64(),
        }
    };
    let t_start = run_now();
    let injector = {
        let run_now = run_now.clone();
        let (tof, st, inj) = (tof_mocks.clone(), stewart_mock.clone(), row.inject);
        let (cam, clk, ap) = (camera_faults.clone(), clock.clone(), autopilot.clone());
        tokio::spawn(async move {
            tokio::time::sleep(Duration::from_secs_f64(INJECT_AT_S)).await;
            inject(inj, &tof, &st, cam.as_ref(), clk.as_deref(), ap.as_deref());
            run_now()
        })
    };
    let report = pipeline::run(devices, cfg, stop).await?;
    let injected_s = injector.await.unwrap_or(t_start + INJECT_AT_S).max(t_start);
    // Let the last datagrams land.
    tokio::time::sleep(Duration::from_millis(100)).await;
    let offset = clock.as_ref().map_or(0.0, |c| c.offset_s());
    let targets: Vec<PeerTarget> = match (&peer, &autopilot) {
        (Some(p), _) => p.received(),
        (None, Some(a)) => autopilot_targets(a),
        (None, None) => anyhow::bail!("the matrix needs a judging peer"),
    };
    // The run's own shutdown (camera off, platform homing) is not part of the row.
    let t_stop = t_start + row.duration_s() - 0.05;
    let (detected_after_s, recovered_after_s) = detection(row, &report.health, injected_s, t_stop);
    let t_rec = recovered_after_s.map(|r| injected_s + row.lasts_s + r);
    let t_rec_world = t_rec.map(|t| t - offset);
    let mut output = output_summary(
        &report.health,
        injected_s - 1e-3,
        t_rec.unwrap_or(f64::INFINITY),
    );
    // Nothing captured in the fault's middle reached the autopilot: say so (a stall sends nothing
    // and so leaves no output event).
    if row.lasts_s >= 0.5 {
        let (a, b) = (injected_s + 0.3, injected_s + row.lasts_s - 0.15);
        if !targets
            .iter()
            .any(|t| t.t_capture_s >= a && t.t_capture_s <= b)
        {
            output = if output == "nominal" {
                "none received".into()
            } else {
                format!("{output}, none received")
            };
        }
    }
    let bad_targets = targets.iter().filter(|t| t.stale || t.invalid).count() as u64;
    let targets_after_recovery = t_rec_world.map_or(0, |tr| {
        targets
            .iter()
            .filter(|t| t.t_capture_s >= tr && !t.stale && !t.invalid)
            .count() as u64
    });
    let ms = stewart_mock.stats();
    let (nbad, first_bad, legs) = check_legs(&stewart, &ms);
    let stop_t = report
        .platform_stops
        .iter()
        .find(|s| s.detected_s >= injected_s - 1e-3);
    let stop_written_s = stop_t.and_then(|s| s.written_s.map(|w| w - s.detected_s));
    let stop_seen_s = stop_t.and_then(|s| {
        ms.received
            .iter()
            .zip(&ms.received_t_s)
            .find(|(b, t)| b.starts_with("STOP,") && **t >= s.detected_s - offset - 1e-3)
            .map(|(_, t)| t - (s.detected_s - offset))
    });
    Ok(RowResult {
        row: *row,
        injected_s,
        detected_after_s,
        output,
        recovered_after_s,
        bad_targets,
        targets: targets.len() as u64,
        first_bad_target: targets.iter().find(|t| t.stale || t.invalid).copied(),
        targets_after_recovery,
        bad_legs: (nbad, first_bad),
        legs,
        stop_written_s,
        stop_seen_s,
        report,
    })
}

fn ms(v: Option<f64>) -> String {
    v.map_or("-".into(), |s| format!("{:.0} ms", s * 1e3))
}

/// The matrix as a table, one row per fault.
pub fn format_table(results: &[RowResult]) -> String {
    let mut t = format!(
        "{:<32} {:>9} {:<36} {:>10} {:>9} {:>8} {:>15} {}\n",
        "fault",
        "detected",
        "output did",
        "recovered",
        "stale/inv",
        "legs out",
        "$STOP wr/seen",
        "result"
    );
    for r in results {
        let stop = if r.row.expects_stop || r.stop_seen_s.is_some() {
            let seen = r
                .stop_seen_s
                .map_or("-".into(), |s| format!("{:.1}", s * 1e3));
            let wr = r
                .stop_written_s
                .map_or("-".into(), |s| format!("{:.1}", s * 1e3));
            let over = r.stop_seen_s.is_some_and(|s| s > STOP_TARGET_S);
            format!("{wr}/{seen} ms{}", if over { "!" } else { "" })
        } else {
            "-".into()
        };
        let f = r.failures();
        t.push_str(&format!(
            "{:<32} {:>9} {:<36} {:>10} {:>9} {:>8} {:>15} {}\n",
            r.row.what,
            ms(r.detected_after_s),
            r.output,
            ms(r.recovered_after_s),
            format!("{}/{}", r.bad_targets, r.targets),
            format!("{}/{}", r.bad_legs.0, r.legs),
            stop,
            if f.is_empty() {
                "ok".to_string()
            } else {
                format!("FAIL: {}", f.join("; "))
            }
        ));
    }
    t
}

/// Run `crhf bench faults`.
pub fn run(a: FaultsArgs) -> anyhow::Result<()> {
    if a.list {
        for r in ROWS {
            println!("{:<18} {}", r.id, r.what);
        }
        return Ok(());
    }
    let rows: Vec<&FaultRow> = if a.only.is_empty() {
        ROWS.iter().collect()
    } else {
        a.only
            .iter()
            .map(|id| row(id).with_context(|| format!("--only {id:?}: no such row (see --list)")))
            .collect::<anyhow::Result<_>>()?
    };
    std::fs::create_dir_all(&a.out).with_context(|| format!("creating {}", a.out.display()))?;
    eprintln!(
        "calibrating (synthetic ToF calibration run) in {}",
        a.out.display()
    );
    let calib = prepare_calibration(&a.out, a.seed)?;
    let pb = crhf_runs::progress::bar(rows.len() as u64, "fault matrix");
    let mut results = Vec::new();
    for r in rows {
        pb.set_message(r.id.to_string());
        let res = run_row(r, &calib, &a.out, a.seed).with_context(|| format!("row {}", r.id))?;
        for e in &res.report.health {
            tracing::debug!(
                row = r.id,
                "{:.3} {} {}: {}",
                e.t_s,
                e.source,
                e.kind.name(),
                e.detail
            );
        }
        results.push(res);
        pb.inc(1);
    }
    pb.finish_and_clear();
    let table = format_table(&results);
    print!("{table}");
    let stops: Vec<f64> = results.iter().filter_map(|r| r.stop_seen_s).collect();
    if let Some(worst) = stops.iter().copied().reduce(f64::max) {
        println!(
            "$STOP at the controller after detection: worst {:.1} ms over {} faults (target ≤ {:.0} ms){}",
            worst * 1e3,
            stops.len(),
            STOP_TARGET_S * 1e3,
            if worst > STOP_TARGET_S { ": TARGET MISSED" } else { "" }
        );
    }
    std::fs::write(a.out.join("faults.txt"), &table)?;
    let failed: Vec<&str> = results
        .iter()
        .filter(|r| !r.failures().is_empty())
        .map(|r| r.row.id)
        .collect();
    if !failed.is_empty() {
        anyhow::bail!("fault matrix: rows failed: {}", failed.join(", "));
    }
    println!(
        "all {} rows detected and recovered; nothing stale, invalid or out of limits sent",
        results.len()
    );
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    fn ev(t_s: f64, source: &str, kind: HealthKind) -> HealthEvent {
        HealthEvent {
            t_s,
            source: source.into(),
            kind,
            detail: String::new(),
        }
    }

    #[test]
    fn detection_and_recovery_from_events() {
        let r = row("tof-two-silent").unwrap();
        let inj = 2.5;
        let events = vec![
            ev(0.1, "tof1", HealthKind::Degraded), // start-up: before the injection
            ev(0.1, "tof1", HealthKind::Recovered),
            ev(2.7, "tof1", HealthKind::Degraded),
            ev(2.72, "tof3", HealthKind::Degraded),
            ev(4.01, "tof1", HealthKind::Recovered),
            ev(4.03, "tof3", HealthKind::Recovered),
            ev(5.5, "tof3", HealthKind::Degraded), // later trouble, not this fault's
        ];
        let (d, rec) = detection(r, &events, inj, 10.0);
        assert!((d.unwrap() - 0.22).abs() < 1e-9);
        // Recovery timed from the fault's end (2.5 + 1.5 = 4.0): the later of the two.
        assert!((rec.unwrap() - 0.03).abs() < 1e-9);
        // One source never reporting: not detected, so not recovered either.
        let (d, rec) = detection(r, &events[..3], inj, 10.0);
        assert_eq!((d, rec), (None, None));
        // A source with no recovery after its trouble: not recovered.
        let e2 = vec![events[2].clone(), events[3].clone(), events[5].clone()];
        assert!(detection(r, &e2, inj, 10.0).0.is_some());
        assert_eq!(detection(r, &e2, inj, 10.0).1, None);
    }

    fn stats(lines: &[(&str, f64)]) -> StewartMockStats {
        StewartMockStats {
            received: lines.iter().map(|l| l.0.to_string()).collect(),
            received_t_s: lines.iter().map(|l| l.1).collect(),
            ..Default::default()
        }
    }

    #[test]
    fn legs_checked_against_stroke_speed_and_stop() {
        let stewart = crhf_devices::probe::load_platform(None).unwrap();
        let Actuator::Linear {
            min_mm,
            max_mm,
            max_speed_mm_s,
        } = stewart.config().actuator
        else {
            panic!("linear")
        };
        let vmax = max_speed_mm_s.unwrap_or(f64::INFINITY);
        let mid = 0.5 * (min_mm + max_mm);
        let legs =
            |seq: u32, l: f64| format!("LEGS,{seq},{l:.2},{l:.2},{l:.2},{l:.2},{l:.2},{l:.2}");
        // 0.5 × the speed limit over 20 ms, a re-send 1 ms later (same legs): all fine.
        let step = 0.5 * vmax * 0.02;
        let ok = stats(&[
            (&legs(0, mid), 0.0),
            (&legs(1, mid + step), 0.02),
            (&legs(2, mid + step), 0.021),
            (&legs(3, mid + 2.0 * step), 0.04),
        ]);
        assert_eq!(check_legs(&stewart, &ok).0, 0);
        // Outside the stroke.
        let (n, why, count) = check_legs(&stewart, &stats(&[(&legs(0, max_mm + 1.0), 0.0)]));
        assert_eq!((n, count), (1, 1));
        assert!(why.unwrap().contains("outside"));
        // Three times the speed limit between two commands.
        let fast = stats(&[
            (&legs(0, mid), 0.0),
            (&legs(1, mid + 3.0 * vmax * 0.02), 0.02),
        ]);
        assert!(check_legs(&stewart, &fast).1.unwrap().contains("leg speed"));
        // After $STOP, before $HOME.
        let after = stats(&[
            (&legs(0, mid), 0.0),
            ("STOP,1", 0.01),
            (&legs(2, mid), 0.02),
            ("HOME,3", 0.03),
            (&legs(4, mid), 0.5),
        ]);
        let (n, why, _) = check_legs(&stewart, &after);
        assert_eq!(n, 1);
        assert!(why.unwrap().contains("after $STOP"));
    }
}
