//! `crhf bench liveview` (docs/targets.md): what the live view (`crhf run --foxglove`) costs the
//! estimator. The same rendered frames go through detection, estimation and the record stage's
//! hand-off (`Record::Frame` with its poses, every range reading), once into a bare channel (the
//! recorder's, with nothing behind it) and once through the live view's tee with its WebSocket
//! server listening and no client; alternate rounds, printed side by side. Target: ratio ≥ 0.98.

use anyhow::Context;
use crhf_daemon::live_view::{self, LiveScene};
use crhf_daemon::pipeline::{detect_tag, q6};
use crhf_daemon::recorder::Record;
use crhf_estimator::align::RangeAligner;
use crhf_estimator::apriltag::Detector;
use crhf_estimator::frame::{Calibration, EstimatorOptions, FrameEstimator, TagSpec};
use crhf_estimator::Image;
use crhf_hw_mocks::world::{TagConfig, TofSchedule, World, WorldConfig};
use crhf_runs::rundir::{FrameRow, RangeRow, SensorSpec};
use std::sync::mpsc;
use std::time::Instant;

/// Arguments of `crhf bench liveview`.
#[derive(clap::Args, Debug)]
pub struct LiveviewArgs {
    /// Frames rendered (the built-in dynamic deck at 20 Hz).
    #[arg(long, default_value_t = 200)]
    pub frames: usize,
    /// Alternating rounds without and with the live view (best rates, median paired ratio).
    #[arg(long, default_value_t = 7)]
    pub rounds: usize,
    /// AprilTag quad decimation (1 = full resolution).
    #[arg(long, default_value_t = 1.0)]
    pub quad_decimate: f32,
}

/// One round: every frame detected, estimated and handed to `tx` with its ranges; frames/s.
fn round(
    frames: &[(f64, Image)],
    ranges: &[(usize, f64, Option<f64>)],
    calib: &Calibration,
    tag: &TagSpec,
    opts: &EstimatorOptions,
    tx: mpsc::Sender<Record>,
) -> anyhow::Result<f64> {
    let mut det = Detector::new(&tag.family, &opts.detector)?;
    let mut est = FrameEstimator::new(calib.clone(), tag.clone(), *opts)?;
    let mut aligner = RangeAligner::new(calib.rig.len(), opts.range_window_s);
    let mut next = 0usize;
    let t0 = Instant::now();
    for (n, (t, img)) in frames.iter().enumerate() {
        while let Some(&(i, tr, d)) = ranges.get(next) {
            if tr > *t {
                break;
            }
            aligner.push(i, tr, d);
            est.push_range(i, tr, d);
            let _ = tx.send(Record::Range(RangeRow {
                t_s: tr,
                sensor: i as u8 + 1,
                d_m: d,
                strength: None,
            }));
            next += 1;
        }
        let d = detect_tag(&mut det, img, tag, &calib.camera);
        let r = aligner.all_at(*t);
        let e = est.process_detection(*t, d, &r);
        let row = FrameRow {
            frame: n as u64,
            t_s: *t,
            file: String::new(),
        };
        let _ = tx.send(Record::Frame {
            frame: n as u64,
            t_s: *t,
            image: Box::new(img.clone()),
            poses: crhf_runs::replay::pose_rows(&row, &e).to_vec(),
        });
    }
    Ok(frames.len() as f64 / t0.elapsed().as_secs_f64())
}

/// Run `crhf bench liveview`.
pub fn run(a: LiveviewArgs) -> anyhow::Result<()> {
    let cfg = WorldConfig::default();
    let tag_cfg = TagConfig::default();
    let world = World::builtin_flight(&cfg, &tag_cfg).context("building the world")?;
    let rate = 20.0;
    let dur = a.frames.max(1) as f64 / rate;
    eprintln!(
        "rendering {} frames of the built-in dynamic deck…",
        a.frames
    );
    let frames: Vec<(f64, Image)> = world
        .frames(rate, dur)?
        .map(|f| (q6(f.t_s), f.image))
        .collect();
    let ranges: Vec<(usize, f64, Option<f64>)> = world
        .tof_stream(&TofSchedule::default(), dur + 0.1)?
        .into_iter()
        .map(|s| (s.sensor as usize - 1, q6(s.t_s), s.d_m.map(q6)))
        .collect();
    let rig: Vec<_> = world
        .rig()
        .iter()
        .map(|m| crhf_estimator::crhf::RigSensor {
            position: nalgebra::Vector3::from(m.pos),
            direction: nalgebra::Vector3::from(m.dir).normalize(),
        })
        .collect();
    let sensors: Vec<SensorSpec> = world
        .rig()
        .iter()
        .map(|m| SensorSpec {
            x: m.pos[0],
            y: m.pos[1],
            z: Some(m.pos[2]),
            dir: None,
            color: None,
        })
        .collect();
    let calib = Calibration {
        camera: *world.camera(),
        tables: vec![None; rig.len()],
        rig,
    };
    let tag = tag_cfg.spec.clone();
    let mut opts = EstimatorOptions::default();
    opts.detector.quad_decimate = a.quad_decimate;
    let scene = LiveScene {
        calib: calib.clone(),
        sensors,
        tag: (tag.id, tag.size_m),
    };
    let (mut best_off, mut best_on) = (0.0f64, 0.0f64);
    let mut ratios = Vec::new();
    for k in 0..a.rounds.max(1) {
        // Without: the bare channel, drained as the recorder drains it.
        let (tx, rx) = mpsc::channel::<Record>();
        let drain = std::thread::spawn(move || rx.iter().count());
        let off = round(&frames, &ranges, &calib, &tag, &opts, tx)?;
        let _ = drain.join();
        // With: the live view's tee and server, no client connected.
        let (tx, view) = live_view::start("127.0.0.1:0", scene.clone(), None)?;
        let on = round(&frames, &ranges, &calib, &tag, &opts, tx)?;
        view.finish();
        eprintln!(
            "round {}: without live view {off:.1} fps, with (no client) {on:.1} fps",
            k + 1
        );
        best_off = best_off.max(off);
        best_on = best_on.max(on);
        ratios.push(on / off);
    }
    ratios.sort_by(f64::total_cmp);
    let ratio = ratios[ratios.len() / 2];
    println!(
        "estimator without live view {best_off:.1} fps | with --foxglove, no client {best_on:.1} fps (best rounds) | ratio {ratio:.3} (median of back-to-back round pairs; target ≥ 0.98) | {} frames",
        a.frames
    );
    if ratio < 0.98 {
        eprintln!("below target: the idle live view costs the estimator more than 2 %");
    }
    Ok(())
}
