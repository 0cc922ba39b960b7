//! `crhf bench throughput` (docs/targets.md): the whole pipeline's frame rate — align ranges, detect,
//! estimate, encode and send LANDING_TARGET over UDP, on the daemon's threads — beside the
//! AprilTag detector's own rate on the same frames, in one run. Target: ratio ≥ 0.9.

use anyhow::Context;
use crhf_bridge::TargetEstimate;
use crhf_daemon::pipeline::{q6, target_of};
use crhf_daemon::target_stream::{MavlinkConfig, TargetStream};
use crhf_estimator::align::RangeAligner;
use crhf_estimator::apriltag::Detector;
use crhf_estimator::frame::{Calibration, EstimatorOptions, FrameEstimator, TagSpec};
use crhf_estimator::Image;
use crhf_hw_mocks::world::{TagConfig, TofSchedule, World, WorldConfig};
use std::sync::mpsc;
use std::time::Instant;

/// Arguments of `crhf bench throughput`.
#[derive(clap::Args, Debug)]
pub struct ThroughputArgs {
    /// Frames rendered (the built-in dynamic deck at 20 Hz).
    #[arg(long, default_value_t = 200)]
    pub frames: usize,
    /// Alternating rounds of detector-alone and pipeline (best rates and the median paired ratio).
    #[arg(long, default_value_t = 7)]
    pub rounds: usize,
    /// AprilTag quad decimation (1 = full resolution).
    #[arg(long, default_value_t = 1.0)]
    pub quad_decimate: f32,
}

/// Rates measured by one run.
#[derive(Debug, Clone, Copy)]
pub struct Throughput {
    /// Detector alone (frames/s).
    pub detector_fps: f64,
    /// Whole pipeline (frames/s).
    pub pipeline_fps: f64,
    /// LANDING_TARGETs written in the best pipeline round.
    pub sent: u64,
    /// Median over rounds of pipeline / detector, each pair measured back to back (load drift
    /// on a shared machine mostly cancels within a pair).
    pub median_ratio: f64,
}

fn detector_round(frames: &[Image], tag: &TagSpec, opts: &EstimatorOptions) -> anyhow::Result<f64> {
    let mut det = Detector::new(&tag.family, &opts.detector)?;
    let t0 = Instant::now();
    let mut seen = 0usize;
    for f in frames {
        seen += det.detect(f).iter().any(|d| d.id == tag.id) as usize;
    }
    let s = t0.elapsed().as_secs_f64();
    if seen < frames.len() / 2 {
        anyhow::bail!(
            "the detector found the tag in only {seen} of {} frames",
            frames.len()
        );
    }
    Ok(frames.len() as f64 / s)
}

fn pipeline_round(
    frames: &[(f64, Image)],
    ranges: &[(usize, f64, Option<f64>)],
    calib: &Calibration,
    tag: &TagSpec,
    opts: &EstimatorOptions,
    port: u16,
) -> anyhow::Result<(f64, u64)> {
    let mut mav = MavlinkConfig::default();
    mav.max_rate_hz = 10_000.0;
    mav.address = Some(format!("udpout:127.0.0.1:{port}"));
    let mut stream = TargetStream::connect(&format!("udpout:127.0.0.1:{port}"), "ardupilot", &mav)?;
    stream.set_tag_size(Some(tag.size_m));
    let t0 = Instant::now();
    let sent = std::thread::scope(|scope| -> anyhow::Result<u64> {
        // Camera → estimator: a two-slot queue (back-pressure, so every frame is measured).
        let (ftx, frx0) = mpsc::sync_channel::<&(f64, Image)>(2);
        // Detection on its own thread, as in the daemon.
        let (dtx, frx) = mpsc::sync_channel::<(
            &(f64, Image),
            Option<crhf_estimator::apriltag::TagDetection>,
        )>(2);
        let (btx, brx) = mpsc::channel::<(f64, crhf_estimator::frame::FrameEstimate)>();
        scope.spawn(move || {
            for f in frames {
                if ftx.send(f).is_err() {
                    return;
                }
            }
        });
        let det_thread = scope.spawn(move || -> anyhow::Result<()> {
            let mut det = Detector::new(&tag.family, &opts.detector)?;
            for f in frx0.iter() {
                let d = crhf_daemon::pipeline::detect_tag(&mut det, &f.1, tag.id);
                if dtx.send((f, d)).is_err() {
                    break;
                }
            }
            Ok(())
        });
        let est_thread = scope.spawn(move || -> anyhow::Result<()> {
            let mut est = FrameEstimator::new(calib.clone(), tag.clone(), *opts)?;
            let mut aligner = RangeAligner::new(calib.rig.len(), opts.range_window_s);
            let mut held: Vec<(usize, f64, Option<f64>)> = Vec::new();
            let lead = opts.fused.range.forward_s.max(0.0);
            let mut next = 0usize;
            for ((t, _), det) in frx.iter() {
                let t = q6(*t);
                while let Some(&(i, tr, d)) = ranges.get(next) {
                    if tr > t + opts.range_window_s.max(lead) {
                        break;
                    }
                    aligner.push(i, tr, d);
                    if tr <= t + lead {
                        est.push_range(i, tr, d);
                    } else {
                        // Fed at the next frame (its horizon), as the daemon does.
                        held.push((i, tr, d));
                    }
                    next += 1;
                }
                held.retain(|&(i, tr, d)| {
                    if tr <= t + lead {
                        est.push_range(i, tr, d);
                        false
                    } else {
                        true
                    }
                });
                let r = aligner.all_at(t);
                let e = est.process_detection(t, det, &r);
                aligner.forget_before(t);
                if btx.send((t, e)).is_err() {
                    break;
                }
            }
            Ok(())
        });
        let mut sent = 0u64;
        for (_, e) in brx.iter() {
            let now = stream.now_s();
            if let Some((pose, deg)) = target_of(&e) {
                let te = TargetEstimate {
                    valid: true,
                    range_m: e.range_m,
                    degradation: deg,
                    // Re-stamped "captured now": the frames are replayed faster than real time.
                    ..TargetEstimate::new(now, pose)
                };
                if let crhf_bridge::runner::SubmitOutcome::Sent { .. } =
                    stream.send_estimate(&te, now)
                {
                    sent += 1;
                }
            }
        }
        est_thread
            .join()
            .map_err(|_| anyhow::anyhow!("estimator thread panicked"))??;
        det_thread
            .join()
            .map_err(|_| anyhow::anyhow!("detector thread panicked"))??;
        Ok(sent)
    })?;
    Ok((frames.len() as f64 / t0.elapsed().as_secs_f64(), sent))
}

/// Measure both rates on the same rendered frames.
pub fn measure(a: &ThroughputArgs) -> anyhow::Result<Throughput> {
    let cfg = WorldConfig::default();
    let tag_cfg = TagConfig::default();
    let world = World::builtin_flight(&cfg, &tag_cfg).context("building the world")?;
    let rate = 20.0;
    let dur = a.frames.max(1) as f64 / rate;
    eprintln!(
        "rendering {} frames of the built-in dynamic deck…",
        a.frames
    );
    let frames: Vec<(f64, Image)> = world.frames(rate, dur)?.map(|f| (f.t_s, f.image)).collect();
    let ranges: Vec<(usize, f64, Option<f64>)> = world
        .tof_stream(&TofSchedule::default(), dur + 0.1)?
        .into_iter()
        .map(|s| (s.sensor as usize - 1, q6(s.t_s), s.d_m.map(q6)))
        .collect();
    let camera = *world.camera();
    let rig = world
        .rig()
        .iter()
        .map(|m| crhf_estimator::crhf::RigSensor {
            position: nalgebra::Vector3::from(m.pos),
            direction: nalgebra::Vector3::from(m.dir).normalize(),
        })
        .collect::<Vec<_>>();
    let calib = Calibration {
        camera,
        tables: vec![None; rig.len()],
        rig,
    };
    let tag = tag_cfg.spec.clone();
    let mut opts = EstimatorOptions::default();
    opts.detector.quad_decimate = a.quad_decimate;
    let images: Vec<Image> = frames.iter().map(|f| f.1.clone()).collect();
    // A UDP sink so sends really go out.
    let sink = std::net::UdpSocket::bind("127.0.0.1:0")?;
    let port = sink.local_addr()?.port();
    let mut best = Throughput {
        detector_fps: 0.0,
        pipeline_fps: 0.0,
        sent: 0,
        median_ratio: 0.0,
    };
    let mut ratios = Vec::new();
    for round in 0..a.rounds.max(1) {
        let d = detector_round(&images, &tag, &opts)?;
        let (p, sent) = pipeline_round(&frames, &ranges, &calib, &tag, &opts, port)?;
        eprintln!(
            "round {}: detector {d:.1} fps, pipeline {p:.1} fps ({sent} sent)",
            round + 1
        );
        ratios.push(p / d);
        best.detector_fps = best.detector_fps.max(d);
        if p > best.pipeline_fps {
            best.pipeline_fps = p;
            best.sent = sent;
        }
    }
    drop(sink);
    ratios.sort_by(f64::total_cmp);
    best.median_ratio = ratios[ratios.len() / 2];
    Ok(best)
}

/// Run `crhf bench throughput`.
pub fn run(a: ThroughputArgs) -> anyhow::Result<()> {
    let t = measure(&a)?;
    let ratio = t.median_ratio;
    println!(
        "detector alone {:.1} fps | whole pipeline (align, detect, estimate, encode, send) {:.1} fps (best rounds) | ratio {:.3} (median of back-to-back round pairs; target ≥ 0.9) | {} LANDING_TARGET sent, {} frames, quad_decimate {}",
        t.detector_fps, t.pipeline_fps, ratio, t.sent, a.frames, a.quad_decimate
    );
    if ratio < 0.9 {
        eprintln!("below target: the pipeline costs more than 10 % over detection");
    }
    Ok(())
}
