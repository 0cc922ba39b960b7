//! Running one row: the calibration the rows share, a fresh live mocked bench, the fault injected
//! at `INJECT_AT_S`, then what the daemon reported and what the peer and the controller received.

use super::judge::{check_legs, detection, output_summary};
use super::{FaultRow, Injection, Peer, RowResult, INJECT_AT_S};
use anyhow::Context;
use crhf_clock::MockClock;
use crhf_daemon::fault_sources::CameraFaults;
use crhf_daemon::mock_bench::{live_bench, LiveBench, LiveFaults, MockBenchArgs, PeerTarget};
use crhf_daemon::pipeline;
use crhf_hw_mocks::autopilot_mock::AutopilotMock;
use crhf_hw_mocks::stewart_mock::StewartMock;
use crhf_hw_mocks::tof_mock::TofMock;
use crhf_hw_mocks::world::RisingCamera;
use crhf_runs::synth::SceneArgs;
use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::time::Duration;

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
    crhf_calibration::calibrate_tof::synthetic(&run, &scene, RisingCamera::default())
}

/// The mocked bench's arguments for a row: its duration and autopilot profile, real time.
fn sim_args(seed: u64, row: &FaultRow) -> MockBenchArgs {
    MockBenchArgs {
        autopilot: match row.peer {
            Peer::Loopback => "ardupilot".into(),
            Peer::Autopilot(_, profile) => profile.into(),
        },
        frames_every: 0,
        ..MockBenchArgs::flight(
            SceneArgs {
                seed,
                ..SceneArgs::default()
            },
            row.duration_s(),
        )
    }
}

/// Inject `inj` into the mock (or the clock) it targets.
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

/// Run one row on a fresh live bench: its own runtime, about [`FaultRow::duration_s`] of wall
/// clock.
pub fn run_row(row: &FaultRow, calib: &Path, work: &Path, seed: u64) -> anyhow::Result<RowResult> {
    let links = work.join(format!("ports-{}", row.id));
    std::fs::create_dir_all(&links)?;
    let args = sim_args(seed, row);
    let rt = crhf_daemon::runtime()?;
    let r = rt.block_on(run_row_async(row, &args, calib, &links));
    let _ = std::fs::remove_dir_all(&links);
    r
}

/// [`run_row`] inside the row's runtime.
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
