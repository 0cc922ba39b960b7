//! The guided session itself: range readers and the camera on tasks, per frame the pad
//! segmentation (eq. 11–16), stillness and coverage, a captured sample when both hold, the rig
//! (and platform heave) asked to the next slot; at the end the offline fit of the captured frames
//! (eq. 36–45).

use super::coverage::SensorHistory;
use super::screen::{draw, Screen, SensorStatus};
use super::{live_run_meta, Coverage, LiveCalibConfig, LiveDevices, LiveOutcome, LiveSetup};
use crate::calibrate_tof::{fit_tables, pad_specs, segment_frame};
use anyhow::Context;
use crhf_clock::SharedClock;
use crhf_daemon::pipeline::q6;
use crhf_devices::{CapturedFrame, DeviceError, RangeStatus};
use crhf_estimator::align::RangeAligner;
use crhf_estimator::segment::PadSpec;
use crhf_estimator::tof::TofSample;
use crhf_runs::calib::{CalibFile, Provenance};
use crhf_runs::rundir::{CameraSection, RangeRow, RunDirWriter};
use std::sync::Arc;
use std::time::Duration;
use tokio::sync::watch;

/// A captured sample: the frame number and time, and each pad's centroid.
#[derive(Debug, Clone)]
struct Captured {
    t_s: f64,
    pads: Vec<(f64, f64)>,
}

/// What a range reader task sends.
enum RangeMsg {
    Reading(crhf_devices::RangeReading),
    Lost(u8, String),
}

/// Run the guided session until coverage is complete (or Ctrl-C / timeout), then fit.
pub(crate) async fn run_session(
    devices: LiveDevices,
    setup: &LiveSetup,
    cfg: &LiveCalibConfig,
    clock: SharedClock,
    screen: &mut Screen,
    mut stop: watch::Receiver<bool>,
) -> anyhow::Result<LiveOutcome> {
    let cam = setup.camera;
    let specs: Arc<Vec<(String, PadSpec)>> = Arc::new(pad_specs(
        &setup.rig,
        &cam,
        &setup.pads,
        cfg.min_area_px,
        &setup.rig_file,
    )?);
    let n = specs.len();
    let mut writer = RunDirWriter::create(&setup.run_dir, &live_run_meta(setup), true, false)?;

    let (rtx, mut rrx) = tokio::sync::mpsc::unbounded_channel::<RangeMsg>();
    let mut tasks = Vec::new();
    for (sensor, mut src) in devices.tof {
        let rtx = rtx.clone();
        tasks.push(tokio::spawn(async move {
            loop {
                match src.next_reading().await {
                    Ok(r) => {
                        if rtx.send(RangeMsg::Reading(r)).is_err() {
                            break;
                        }
                    }
                    Err(e) => {
                        let _ = rtx.send(RangeMsg::Lost(sensor, e.to_string()));
                        break;
                    }
                }
            }
        }));
    }
    drop(rtx);
    let (ftx, mut frx) = tokio::sync::mpsc::channel::<Result<CapturedFrame, DeviceError>>(2);
    {
        let mut frames = devices.frames;
        tasks.push(tokio::spawn(async move {
            loop {
                let r = frames.next_frame().await;
                let failed = r.is_err();
                if let Err(e) = &r {
                    if e.kind() == crhf_devices::DeviceErrorKind::Disconnected
                        && frames.device().starts_with("replay:")
                    {
                        // A replayed camera has run out of frames: the session ends with it.
                        tracing::warn!("camera: {e}");
                        break;
                    }
                }
                // The camera does not wait for us: a frame that finds the queue full is dropped.
                match ftx.try_send(r) {
                    Err(tokio::sync::mpsc::error::TrySendError::Closed(_)) => break,
                    _ if failed => tokio::time::sleep(Duration::from_millis(100)).await,
                    _ => {}
                }
            }
        }));
    }

    let mut mover = devices.mover;
    let mut heave = devices.heave;
    let mut aligner = RangeAligner::new(n, cfg.range_window_s);
    let mut hist = vec![SensorHistory::default(); n];
    let mut status = vec![SensorStatus::default(); n];
    let mut coverage = Coverage::new(cfg);
    let mut captured: Vec<Captured> = Vec::new();
    let mut ranges_written = 0u64;
    let mut frame_no = 0u64;
    let mut last_asked: Option<f64> = None;
    // Where the rig was last sent (or told to go), platform heave aside.
    let mut rig_at: Option<f64> = None;
    let mut heave_now = 0.0f64;
    let mut finishing_at: Option<f64> = None;
    let t_start = clock.now_s();
    let mut last_draw = f64::NEG_INFINITY;
    let mut tick = tokio::time::interval(Duration::from_millis(200));
    let tol = 0.25 * coverage.capture_step();
    screen.event(&format!(
        "guided ToF calibration: {} bins of {:.0} cm over {:.2}–{:.2} m, {} sample(s) each; rig mover: {}",
        coverage.bins(),
        cfg.step_m * 100.0,
        cfg.range_m[0],
        cfg.range_m[1],
        cfg.samples_per_bin,
        mover.as_ref().map_or("none (move the rig by hand as told)", |m| m.name())
    ));
    let result: anyhow::Result<()> = loop {
        let now = clock.now_s();
        if let Some(end) = finishing_at {
            if now >= end {
                break Ok(());
            }
        }
        if now - t_start > cfg.timeout_s {
            break Err(anyhow::anyhow!(
                "timed out after {:.0} s (calibrate_tof.timeout_s) with {}/{} samples, coverage {}",
                cfg.timeout_s,
                coverage.len(),
                coverage.needed(),
                coverage.bar()
            ));
        }
        let frame = tokio::select! {
            biased;
            _ = stop.changed() => break Err(anyhow::anyhow!(
                "interrupted with {}/{} samples; the run so far is in {}",
                coverage.len(), coverage.needed(), setup.run_dir.display()
            )),
            m = rrx.recv() => {
                match m {
                    Some(RangeMsg::Reading(r)) => {
                        let idx = (r.sensor as usize).wrapping_sub(1);
                        if idx < n {
                            let t = q6(r.t_s);
                            let d = if r.status == RangeStatus::Valid { r.distance_m.map(q6) } else { None };
                            aligner.push(idx, t, d);
                            hist[idx].push_range(t, d, cfg.still_window_s);
                            writer.range(&RangeRow { t_s: t, sensor: r.sensor, d_m: d, strength: r.strength.map(f64::from) })?;
                            ranges_written += 1;
                        }
                    }
                    Some(RangeMsg::Lost(s, e)) => {
                        if let Some(st) = status.get_mut((s as usize).wrapping_sub(1)) {
                            st.lost = true;
                        }
                        break Err(anyhow::anyhow!("ToF sensor {s} lost: {e}; every sensor is needed to calibrate"));
                    }
                    None => break Err(anyhow::anyhow!("every ToF sensor stopped")),
                }
                None
            }
            f = frx.recv() => match f {
                Some(Ok(f)) => Some(f),
                Some(Err(e)) => {
                    tracing::warn!("camera: {e}");
                    None
                }
                None => break Err(anyhow::anyhow!(
                    "the camera stopped with {}/{} samples, coverage {}; the run so far is in {}",
                    coverage.len(), coverage.needed(), coverage.bar(), setup.run_dir.display()
                )),
            },
            _ = tick.tick() => None,
        };
        if let Some(f) = frame {
            let t = q6(f.t_s);
            frame_no += 1;
            if (f.image.width, f.image.height) != (cam.width, cam.height) {
                break Err(anyhow::anyhow!(
                    "camera gives {}x{} images, the calibration's camera is {}x{}",
                    f.image.width,
                    f.image.height,
                    cam.width,
                    cam.height
                ));
            }
            let sp = specs.clone();
            let (img, pads) = tokio::task::spawn_blocking(move || {
                let pads = segment_frame(&f.image, &sp, &cam);
                (f.image, pads)
            })
            .await
            .context("pad segmentation")?;
            for (k, p) in pads.into_iter().enumerate() {
                hist[k].push_centroid(
                    t,
                    p.as_ref().ok().map(|p| (p.centroid.x, p.centroid.y)),
                    cfg.still_window_s,
                );
                status[k].still = hist[k].still(t, cfg);
                status[k].pad = Some(p);
            }
            let all_found = status.iter().all(|s| matches!(s.pad, Some(Ok(_))));
            let ds: Vec<Option<f64>> = hist.iter().map(|h| h.latest_d()).collect();
            let mean_d = ds
                .iter()
                .copied()
                .collect::<Option<Vec<f64>>>()
                .map(|v| v.iter().sum::<f64>() / v.len() as f64);
            if finishing_at.is_none()
                && all_found
                && status.iter().all(|s| s.still)
                && mean_d.is_some_and(|d| coverage.accepts(d))
            {
                let d = mean_d.unwrap_or_default();
                writer.frame(frame_no, t, &img)?;
                let pads = status
                    .iter()
                    .filter_map(|s| match &s.pad {
                        Some(Ok(p)) => Some((p.centroid.x, p.centroid.y)),
                        _ => None,
                    })
                    .collect();
                captured.push(Captured { t_s: t, pads });
                coverage.add(d);
                screen.event(&format!(
                    "  sample {:>3}/{} at {d:.3} m (frame {frame_no}, t {t:.2} s)",
                    coverage.len(),
                    coverage.needed()
                ));
                if coverage.complete() {
                    // Keep reading until the ranges after the last frame are in.
                    finishing_at = Some(clock.now_s() + cfg.range_window_s + 0.15);
                }
            }
            let target = coverage.next_target(mean_d.unwrap_or(cfg.range_m[0]));
            if let Some(tg) = target.filter(|&tg| last_asked.is_none_or(|a| (a - tg).abs() > 1e-9))
            {
                last_asked = Some(tg);
                match (rig_at, heave.as_mut()) {
                    // A fine step within the bin the rig is in: heave the platform instead
                    // (up, towards the camera, shortens the distances).
                    (Some(r), Some(h)) if coverage.bin_of(r) == coverage.bin_of(tg) => {
                        heave_now = r - tg;
                        h.heave_to(heave_now).await?;
                        screen.event(&format!(
                            "  {}: heave {:+.3} m for ~{tg:.3} m",
                            h.name(),
                            heave_now
                        ));
                    }
                    _ => {
                        if heave_now != 0.0 {
                            if let Some(h) = heave.as_mut() {
                                heave_now = 0.0;
                                h.heave_to(0.0).await?;
                            }
                        }
                        if let Some(m) = mover.as_mut() {
                            m.move_to(tg)?;
                            screen.event(&format!("  {}: moving the rig to ~{tg:.3} m", m.name()));
                        }
                        rig_at = Some(tg);
                    }
                }
            }
            if now - last_draw >= 0.1 || finishing_at.is_some() {
                last_draw = now;
                let (lines, key) = draw(
                    &specs,
                    &status,
                    &ds,
                    &coverage,
                    mean_d,
                    target,
                    tol,
                    now - t_start,
                );
                screen.show(&lines, &key);
            }
        }
    };
    for t in &tasks {
        t.abort();
    }
    writer.flush()?;
    if let Some(h) = heave.as_mut() {
        if heave_now != 0.0 {
            let _ = h.heave_to(0.0).await;
        }
    }
    result?;
    let elapsed_s = clock.now_s() - t_start;
    crhf_runs::mcap_export::write_beside(&setup.run_dir);

    // The fit: every captured frame's centroids with the ranges aligned at its time, exactly as
    // `crhf calibrate tof` of the recorded run does it.
    let mut samples: Vec<Vec<TofSample>> = vec![Vec::new(); n];
    let mut found = vec![0usize; n];
    for c in &captured {
        for (k, &(u, v)) in c.pads.iter().enumerate() {
            if let Some(d) = aligner.at(k, c.t_s) {
                found[k] += 1;
                samples[k].push(TofSample {
                    d_m: d,
                    u_px: u,
                    v_px: v,
                });
            }
        }
    }
    let rig = crhf_runs::calib::rig_sensors(&setup.rig);
    let (entries, tof_intrinsics) = fit_tables(&specs, &rig, &cam, &samples, &found)?;
    let calib = CalibFile {
        camera: CameraSection::from_model(&cam),
        tag: setup.tag.clone(),
        rig: setup.rig.clone(),
        tof: entries,
        tof_intrinsics,
        // Still samples only: the stamps' lag costs them nothing and the session cannot tell it.
        tof_latency: None,
        provenance: Provenance {
            run: setup.run_dir.display().to_string(),
            intrinsics_from: setup.intrinsics_from.clone(),
            tool: format!("crhf {}", env!("CARGO_PKG_VERSION")),
            written_unix_s: std::time::SystemTime::now()
                .duration_since(std::time::UNIX_EPOCH)
                .map(|d| d.as_secs())
                .unwrap_or(0),
            frames: captured.len(),
            mode: "guided live".into(),
            devices: setup.devices.clone(),
            samples: Some(captured.len()),
            session_s: Some((elapsed_s * 10.0).round() / 10.0),
        },
    };
    Ok(LiveOutcome {
        calib,
        run_dir: setup.run_dir.clone(),
        samples: captured.len(),
        elapsed_s,
        ranges: ranges_written,
    })
}
