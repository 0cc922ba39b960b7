//! `crhf replay RUN`: the estimator offline over a recorded or synthetic run directory → poses.csv.
//! Decoding and tag detection run on worker threads; tracking and solving stay in frame order.

use crate::calib::{tag_spec, CalibFile};
use crate::rundir::{read_toml, FrameRow, PoseRow, PosesWriter, RunDir, RunDirError, RunKind};
use anyhow::Context;
use crhf_estimator::apriltag::TagDetection;
use crhf_estimator::frame::{
    Calibration, EstimatorOptions, FrameEstimate, FrameEstimator, TagSpec,
};
use crhf_estimator::roi::TagFinder;
use std::collections::BTreeMap;
use std::path::Path;
use std::sync::mpsc;

/// What a replay did.
#[derive(Debug, Clone, Default)]
pub struct ReplaySummary {
    /// Frames processed.
    pub frames: usize,
    /// Frames where the tag was detected.
    pub detected: usize,
    /// Frames with a valid CRHF pose.
    pub crhf_valid: usize,
    /// Frames with a valid ATDA pose.
    pub atda_valid: usize,
    /// Frames with a valid fused pose.
    pub fused_valid: usize,
    /// Mean of the per-frame ToF intrinsics (fx, fy, cx, cy), when tables exist.
    pub tof_intrinsics_mean: Option<[f64; 4]>,
}

/// Calibration, tag and options for replaying `run`.
pub struct ReplaySetup {
    /// Calibration.
    pub calib: Calibration,
    /// Tag.
    pub tag: TagSpec,
    /// Options.
    pub opts: EstimatorOptions,
}

/// Resolve calibration and options for a run (`calib` = explicit file or RUN/calib.toml).
pub fn setup(
    run: &RunDir,
    calib: Option<&Path>,
    options: Option<&Path>,
) -> anyhow::Result<ReplaySetup> {
    let default = run.path.join("calib.toml");
    let calib_path = calib
        .map(Path::to_path_buf)
        .or_else(|| default.exists().then_some(default));
    let (calibration, cf) = match &calib_path {
        Some(p) => {
            let cf = CalibFile::load(p)?;
            (cf.calibration(), Some(cf))
        }
        None => {
            tracing::warn!(
                "{}: no calib.toml; using the run's nominal intrinsics and rig (no ToF tables)",
                run.path.display()
            );
            let cam = run.meta.camera.nominal().ok_or_else(|| RunDirError {
                kind: crhf_platform::ErrorKind::BadInput,
                file: run.path.join("run.toml"),
                line: None,
                field: Some("camera".into()),
                msg: "no nominal intrinsics and no --calib".into(),
            })?;
            let rig = run.meta.rig.as_ref().context("run has no [rig]")?;
            (
                Calibration {
                    camera: cam,
                    rig: crate::calib::rig_sensors(rig),
                    tables: vec![None; rig.sensors.len()],
                },
                None,
            )
        }
    };
    if let Some(rig) = &run.meta.rig {
        if rig.sensors.len() != calibration.rig.len() {
            anyhow::bail!(
                "{}: the run has {} ToF sensors but the calibration has {}",
                run.path.display(),
                rig.sensors.len(),
                calibration.rig.len()
            );
        }
    }
    let (w, h) = (run.meta.camera.width, run.meta.camera.height);
    if (w, h) != (calibration.camera.width, calibration.camera.height) {
        anyhow::bail!(
            "calibration is for {}x{} images, the run's are {w}x{h}",
            calibration.camera.width,
            calibration.camera.height
        );
    }
    let tag = tag_spec(&run.meta, cf.as_ref(), &run.path.join("run.toml"))?;
    let opts: EstimatorOptions = match options {
        Some(p) => read_toml(p)?,
        None => EstimatorOptions::default(),
    };
    Ok(ReplaySetup {
        calib: calibration,
        tag,
        opts,
    })
}

/// Run the estimator over every frame in time order, calling `on_frame` with each result.
pub fn replay_frames(
    run: &RunDir,
    setup: ReplaySetup,
    threads: usize,
    mut on_frame: impl FnMut(&FrameRow, &FrameEstimate) -> anyhow::Result<()>,
) -> anyhow::Result<ReplaySummary> {
    let nsensors = setup.calib.rig.len();
    let mut aligner = crhf_estimator::align::RangeAligner::new(nsensors, setup.opts.range_window_s);
    for r in &run.ranges {
        aligner.push(r.sensor as usize - 1, r.t_s, r.d_m);
    }
    let family = setup.tag.family.clone();
    let det_opts = setup.opts.detector;
    let tag_id = setup.tag.id;
    let alignment = setup.opts.alignment;
    let range_lead_s = alignment.lead_s(setup.opts.fused.range.forward_s);
    let mut est = FrameEstimator::new(setup.calib, setup.tag, setup.opts)?;
    // Raw readings for the fused method's range filter, fed in time order up to each frame's
    // time plus the filter's forward window (what a live daemon would have received by then).
    let mut by_time: Vec<&crate::rundir::RangeRow> = run.ranges.iter().collect();
    by_time.sort_by(|a, b| a.t_s.total_cmp(&b.t_s));
    let mut range_cursor = 0usize;
    // A tracked-window search needs the frames in order: one detection worker.
    let roi = det_opts.mode == crhf_estimator::roi::DetectorMode::Roi;
    let threads = if roi { 1 } else { threads.clamp(1, 16) };
    let frames = &run.frames;
    let pb = crate::progress::bar(frames.len() as u64, "replaying");
    let mut summary = ReplaySummary::default();
    let mut k_sum = [0.0; 4];
    let mut k_n = 0usize;
    std::thread::scope(|scope| -> anyhow::Result<()> {
        let (tx, rx) =
            mpsc::sync_channel::<(usize, Result<Option<TagDetection>, RunDirError>)>(4 * threads);
        for w in 0..threads {
            let tx = tx.clone();
            let family = family.clone();
            scope.spawn(move || {
                // The detector is created on the thread that uses it (docs/architecture.md).
                let mut det = match TagFinder::new(&family, &det_opts) {
                    Ok(d) => d,
                    Err(_) => return,
                };
                for i in (w..frames.len()).step_by(threads) {
                    let res = run.load_frame(&frames[i]).map(|img| {
                        det.find(&img, frames[i].t_s, &[tag_id])
                            .into_iter()
                            .max_by(|a, b| a.decision_margin.total_cmp(&b.decision_margin))
                    });
                    if tx.send((i, res)).is_err() {
                        return;
                    }
                }
            });
        }
        drop(tx);
        let mut pending: BTreeMap<usize, Result<Option<TagDetection>, RunDirError>> =
            BTreeMap::new();
        let mut next = 0usize;
        for msg in rx.iter() {
            pending.insert(msg.0, msg.1);
            while let Some(res) = pending.remove(&next) {
                let f = &frames[next];
                let det = res?;
                let ranges = aligner.frame_ranges(f.t_s, alignment);
                while let Some(r) = by_time.get(range_cursor) {
                    if r.t_s > f.t_s + range_lead_s {
                        break;
                    }
                    if r.sensor >= 1 && (r.sensor as usize) <= nsensors {
                        est.push_range(r.sensor as usize - 1, r.t_s, r.d_m);
                    }
                    range_cursor += 1;
                }
                let e = est.process_detection(f.t_s, det, &ranges);
                summary.frames += 1;
                summary.detected += e.detection.is_some() as usize;
                summary.crhf_valid += e.crhf.valid() as usize;
                summary.atda_valid += e.atda.valid() as usize;
                summary.fused_valid += e.fused.valid() as usize;
                if let Some(k) = e.tof_intrinsics {
                    k_sum[0] += k.fx;
                    k_sum[1] += k.fy;
                    k_sum[2] += k.cx;
                    k_sum[3] += k.cy;
                    k_n += 1;
                }
                on_frame(f, &e)?;
                pb.inc(1);
                next += 1;
            }
        }
        if next != frames.len() {
            anyhow::bail!("detector could not be created for family {family:?}");
        }
        Ok(())
    })?;
    pb.finish_and_clear();
    if k_n > 0 {
        summary.tof_intrinsics_mean = Some(k_sum.map(|v| v / k_n as f64));
    }
    Ok(summary)
}

/// The poses.csv rows of one frame: one per method.
pub fn pose_rows(f: &FrameRow, e: &FrameEstimate) -> [PoseRow; 3] {
    let row = |method: &str, m: &crhf_estimator::frame::MethodEstimate| PoseRow {
        frame: f.frame,
        t_s: f.t_s,
        method: method.to_string(),
        valid: m.valid(),
        pose: m.pose,
        mode: Some(m.mode.as_str().to_string()),
    };
    [
        row("crhf", &e.crhf),
        row("atda", &e.atda),
        row("fused", &e.fused),
    ]
}

/// Replay `run_path` into `out` (poses.csv).
pub fn replay_to_file(
    run_path: &Path,
    calib: Option<&Path>,
    options: Option<&Path>,
    out: &Path,
    threads: usize,
) -> anyhow::Result<ReplaySummary> {
    replay_to_file_with(run_path, calib, options, out, threads, None)
}

/// [`replay_to_file`] with the detector mode (`crhf replay --detector roi|full`) overriding
/// the options file's.
pub fn replay_to_file_with(
    run_path: &Path,
    calib: Option<&Path>,
    options: Option<&Path>,
    out: &Path,
    threads: usize,
    mode: Option<crhf_estimator::roi::DetectorMode>,
) -> anyhow::Result<ReplaySummary> {
    let run = RunDir::open(run_path)?;
    if run.meta.run.kind == RunKind::CameraCalibration {
        return Err(crate::rundir::RunDirError {
            field: Some("run.kind".into()),
            ..crate::rundir::RunDirError::file(
                &run_path.join("run.toml"),
                "is camera_calibration: such a run has no poses to estimate",
            )
        }
        .into());
    }
    let mut s = setup(&run, calib, options)?;
    if let Some(m) = mode {
        s.opts.detector.mode = m;
    }
    let mut w = PosesWriter::create(out, true)?;
    let summary = replay_frames(&run, s, threads, |f, e| {
        for r in pose_rows(f, e) {
            w.row(&r)?;
        }
        Ok(())
    })?;
    w.flush()?;
    Ok(summary)
}

/// Default worker count: the machine's cores.
pub fn default_threads() -> usize {
    std::thread::available_parallelism()
        .map(|n| n.get())
        .unwrap_or(1)
}
