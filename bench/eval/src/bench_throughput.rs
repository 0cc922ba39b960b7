//! `crhf bench throughput` (docs/targets.md): in one run, on the same frames, full-frame AprilTag
//! detection (decimation 1), tracked-window (ROI) detection, and the whole pipeline — align
//! ranges, detect, estimate, encode and send LANDING_TARGET over UDP, on the daemon's threads.
//! Frames are rendered (`--size`, a cluttered deck) or decoded from a run directory (`--run`)
//! before any timing. Ends with `roi/full <ratio>x pipeline/roi <ratio>x`.

use anyhow::Context;
use crhf_bridge::TargetEstimate;
use crhf_daemon::pipeline::find_tag;
use crhf_daemon::pipeline::{q6, target_of};
use crhf_daemon::target_stream::{MavlinkConfig, TargetStream};
use crhf_estimator::align::RangeAligner;
use crhf_estimator::apriltag::{DetectorOptions, TagDetection};
use crhf_estimator::frame::{Calibration, EstimatorOptions, FrameEstimator, TagSpec};
use crhf_estimator::roi::{DetectorMode, TagFinder};
use crhf_estimator::Image;
use crhf_hw_mocks::world::{TofSchedule, World, WorldConfig};
use crhf_runs::synth::SceneArgs;
use std::sync::mpsc;
use std::time::Instant;

/// Arguments of `crhf bench throughput`.
#[derive(clap::Args, Debug)]
pub struct ThroughputArgs {
    /// Frames rendered (the built-in dynamic deck at 20 Hz); with `--run`, the first this many.
    #[arg(long, default_value_t = 200)]
    pub frames: usize,
    /// Rounds of full-frame, ROI and pipeline, back to back (best rates, median paired ratios).
    #[arg(long, default_value_t = 7)]
    pub rounds: usize,
    /// Image size WxH of the rendered frames (default the paper's 512x512).
    #[arg(long, value_parser = crhf_runs::synth::parse_size)]
    pub size: Option<(u32, u32)>,
    /// Frames (and ranges, calibration from run.toml) from this run directory instead.
    #[arg(long)]
    pub run: Option<std::path::PathBuf>,
    /// The pipeline's detector mode.
    #[arg(long, default_value = "roi")]
    pub detector: DetectorMode,
    /// What lies around the rendered tag board: `cluttered` (a textured deck) or `plain`.
    #[arg(long, default_value = "cluttered", value_parser = ["plain", "cluttered"])]
    pub deck: String,
}

/// Rates measured by one run.
#[derive(Debug, Clone, Copy)]
pub struct Throughput {
    /// Full-frame detection at decimation 1 (frames/s, best round).
    pub full_fps: f64,
    /// Tracked-window detection (frames/s, best round).
    pub roi_fps: f64,
    /// Whole pipeline (frames/s, best round).
    pub pipeline_fps: f64,
    /// LANDING_TARGETs written in the best pipeline round.
    pub sent: u64,
    /// Median over rounds of ROI / full-frame rate, each pair measured back to back (load
    /// drift on a shared machine mostly cancels within a pair).
    pub roi_over_full: f64,
    /// Median over rounds of pipeline / ROI rate.
    pub pipeline_over_roi: f64,
    /// Frames the ROI search found the tag in, and the full-frame search.
    pub found: (usize, usize),
    /// Mean corner distance between ROI and full-frame detections of the same frame (px).
    pub corner_diff_px: f64,
    /// Whole-frame searches the ROI detector made (acquisition, re-acquisition).
    pub roi_full_searches: usize,
}

fn full_round(
    frames: &[(f64, Image)],
    tag: &TagSpec,
    opts: &EstimatorOptions,
) -> anyhow::Result<(f64, Vec<Option<TagDetection>>)> {
    let o = DetectorOptions {
        quad_decimate: 1.0,
        mode: DetectorMode::Full,
        ..opts.detector
    };
    let mut det = TagFinder::new(&tag.family, &o)?;
    let t0 = Instant::now();
    let found: Vec<_> = frames
        .iter()
        .map(|(t, f)| find_tag(&mut det, f, *t, tag))
        .collect();
    Ok((frames.len() as f64 / t0.elapsed().as_secs_f64(), found))
}

fn roi_round(
    frames: &[(f64, Image)],
    tag: &TagSpec,
    opts: &EstimatorOptions,
) -> anyhow::Result<(f64, Vec<Option<TagDetection>>, usize)> {
    let o = DetectorOptions {
        mode: DetectorMode::Roi,
        ..opts.detector
    };
    let mut det = TagFinder::new(&tag.family, &o)?;
    let mut full = 0;
    let t0 = Instant::now();
    let found: Vec<_> = frames
        .iter()
        .map(|(t, f)| {
            let d = find_tag(&mut det, f, *t, tag);
            full += det.last_search().full as usize;
            d
        })
        .collect();
    Ok((
        frames.len() as f64 / t0.elapsed().as_secs_f64(),
        found,
        full,
    ))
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
            let mut det = TagFinder::new(&tag.family, &opts.detector)?;
            for f in frx0.iter() {
                let d = find_tag(&mut det, &f.1, f.0, tag);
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
            let lead = opts.alignment.lead_s(opts.fused.range.forward_s);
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
                let r = aligner.frame_ranges(t, opts.alignment);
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

/// The frames, ranges, calibration and tag of one run: rendered, or decoded from `--run`.
type Source = (
    Vec<(f64, Image)>,
    Vec<(usize, f64, Option<f64>)>,
    Calibration,
    TagSpec,
    EstimatorOptions,
);

fn rendered(a: &ThroughputArgs) -> anyhow::Result<Source> {
    let scene = SceneArgs {
        size: a.size,
        deck: a.deck.clone(),
        ..SceneArgs::default()
    };
    let cfg: WorldConfig = scene.world_config()?;
    let tag_cfg = scene.tag_config();
    let world = World::builtin_flight(&cfg, &tag_cfg).context("building the world")?;
    let rate = 20.0;
    let dur = a.frames.max(1) as f64 / rate;
    eprintln!(
        "rendering {} {}x{} frames of the built-in dynamic deck ({} deck)…",
        a.frames, cfg.camera.width, cfg.camera.height, a.deck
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
    Ok((
        frames,
        ranges,
        calib,
        tag_cfg.spec.clone(),
        EstimatorOptions::default(),
    ))
}

fn from_run(path: &std::path::Path, n: usize) -> anyhow::Result<Source> {
    let run = crhf_runs::rundir::RunDir::open(path)?;
    let s = crhf_runs::replay::setup(&run, None, None)?;
    eprintln!(
        "decoding {} frames of {}…",
        n.min(run.frames.len()),
        path.display()
    );
    let frames = run
        .frames
        .iter()
        .take(n)
        .map(|f| Ok((f.t_s, run.load_frame(f)?)))
        .collect::<anyhow::Result<Vec<_>>>()?;
    let t_end = frames.last().map_or(0.0, |f| f.0) + 0.1;
    let mut ranges: Vec<(usize, f64, Option<f64>)> = run
        .ranges
        .iter()
        .filter(|r| r.t_s <= t_end && r.sensor >= 1 && (r.sensor as usize) <= s.calib.rig.len())
        .map(|r| (r.sensor as usize - 1, r.t_s, r.d_m))
        .collect();
    ranges.sort_by(|a, b| a.1.total_cmp(&b.1));
    Ok((frames, ranges, s.calib, s.tag, s.opts))
}

/// Measure the three rates on the same frames.
pub fn measure(a: &ThroughputArgs) -> anyhow::Result<Throughput> {
    let (frames, ranges, calib, tag, mut opts) = match &a.run {
        Some(p) => from_run(p, a.frames.max(1))?,
        None => rendered(a)?,
    };
    if frames.is_empty() {
        anyhow::bail!("no frames to time");
    }
    opts.detector.mode = a.detector;
    // A UDP sink so sends really go out.
    let sink = std::net::UdpSocket::bind("127.0.0.1:0")?;
    let port = sink.local_addr()?.port();
    let mut best = Throughput {
        full_fps: 0.0,
        roi_fps: 0.0,
        pipeline_fps: 0.0,
        sent: 0,
        roi_over_full: 0.0,
        pipeline_over_roi: 0.0,
        found: (0, 0),
        corner_diff_px: 0.0,
        roi_full_searches: 0,
    };
    let (mut r1, mut r2) = (Vec::new(), Vec::new());
    for round in 0..a.rounds.max(1) {
        let (f, full_found) = full_round(&frames, &tag, &opts)?;
        let (r, roi_found, searches) = roi_round(&frames, &tag, &opts)?;
        let (p, sent) = pipeline_round(&frames, &ranges, &calib, &tag, &opts, port)?;
        eprintln!(
            "round {}: full-frame {f:.1} fps, ROI {r:.1} fps, pipeline ({:?}) {p:.1} fps ({sent} sent)",
            round + 1,
            a.detector
        );
        r1.push(r / f);
        r2.push(p / r);
        best.full_fps = best.full_fps.max(f);
        best.roi_fps = best.roi_fps.max(r);
        if p > best.pipeline_fps {
            best.pipeline_fps = p;
            best.sent = sent;
        }
        if round == 0 {
            let count = |v: &[Option<TagDetection>]| v.iter().filter(|d| d.is_some()).count();
            best.found = (count(&roi_found), count(&full_found));
            let diffs: Vec<f64> = roi_found
                .iter()
                .zip(&full_found)
                .filter_map(|(a, b)| Some((a.as_ref()?, b.as_ref()?)))
                .map(|(a, b)| {
                    (0..4)
                        .map(|k| (a.corners[k] - b.corners[k]).norm())
                        .sum::<f64>()
                        / 4.0
                })
                .collect();
            best.corner_diff_px = diffs.iter().sum::<f64>() / diffs.len().max(1) as f64;
            best.roi_full_searches = searches;
        }
    }
    drop(sink);
    let median = |v: &mut Vec<f64>| {
        v.sort_by(f64::total_cmp);
        v[v.len() / 2]
    };
    best.roi_over_full = median(&mut r1);
    best.pipeline_over_roi = median(&mut r2);
    Ok(best)
}

/// Run `crhf bench throughput`.
pub fn run(a: ThroughputArgs) -> anyhow::Result<()> {
    let t = measure(&a)?;
    println!(
        "full-frame detection (decimate 1) {:.1} fps | ROI detection {:.1} fps ({} whole-frame searches) | whole pipeline ({:?}: align, detect, estimate, encode, send) {:.1} fps, {} LANDING_TARGET sent (best rounds)",
        t.full_fps, t.roi_fps, t.roi_full_searches, a.detector, t.pipeline_fps, t.sent
    );
    println!(
        "tag found: ROI {} / full-frame {} frames; mean ROI − full-frame corner distance {:.4} px",
        t.found.0, t.found.1, t.corner_diff_px
    );
    println!(
        "targets (docs/targets.md): roi/full ≥ 8x at 1280x720 and 1920x1080; pipeline/roi ≥ 0.9x"
    );
    println!(
        "roi/full {:.2}x pipeline/roi {:.2}x",
        t.roi_over_full, t.pipeline_over_roi
    );
    Ok(())
}
