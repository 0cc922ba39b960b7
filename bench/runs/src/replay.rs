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
use crhf_estimator::time_offset;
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
    /// ToF latency: estimated and applied.
    pub tof_latency: LatencyReport,
}

/// Calibration, tag and options for replaying `run`.
pub struct ReplaySetup {
    /// Calibration.
    pub calib: Calibration,
    /// Tag.
    pub tag: TagSpec,
    /// Options.
    pub opts: EstimatorOptions,
    /// ToF stamps: as recorded (the default of [`setup`]), estimated or a given latency.
    pub tof_latency: TofLatency,
    /// The latency the ToF calibration took off its stamps (s; calib.toml `[tof_latency]
    /// applied_ms`), when it took one, and its standard error (s; none when it was given): the
    /// sensors' latency as far as the calibration knew it, joined with a run's own estimate
    /// where the two agree and used where the run's motion does not tell one.
    pub calib_latency: Option<(f64, Option<f64>)>,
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
        Some(p) => {
            let o: EstimatorOptions = read_toml(p)?;
            o.check().map_err(|(k, m)| RunDirError {
                kind: crhf_platform::ErrorKind::BadInput,
                file: p.to_path_buf(),
                line: None,
                field: Some(k.to_string()),
                msg: m.to_string(),
            })?;
            o
        }
        None => EstimatorOptions::default(),
    };
    let calib_latency = cf.as_ref().and_then(CalibFile::tof_latency_prior);
    Ok(ReplaySetup {
        calib: calibration,
        tag,
        opts,
        tof_latency: TofLatency::AsRecorded,
        calib_latency,
    })
}

/// How a replay treats the ToF stamps.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub enum TofLatency {
    /// Use the stamps as recorded.
    AsRecorded,
    /// Estimate the ToF–camera lag from the run (estimator::time_offset) and apply it; where
    /// the run's motion does not tell it, apply the calibration's
    /// ([`ReplaySetup::calib_latency`]).
    #[default]
    Estimate,
    /// The readings were stamped this long after they were measured (s); 0 = as recorded.
    Fixed(f64),
    /// The calibration's latency ([`ReplaySetup::calib_latency`]; as recorded without one),
    /// known before the run: what a replay streamed in real time applies.
    Calibration,
}

/// An estimate below this (s), or below three of its standard errors, is not told from zero and
/// is not applied, so a run without latency replays exactly as its stamps say.
pub const LATENCY_DEAD_BAND_S: f64 = 0.001;

/// What a replay did about ToF latency.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct LatencyReport {
    /// The estimate (s), when the run's motion tells it.
    pub estimated_s: Option<f64>,
    /// RMS disagreement between camera-predicted and measured ranges at the estimate (m).
    pub rms_m: Option<f64>,
    /// Standard error of the estimate (s).
    pub std_error_s: Option<f64>,
    /// The latency taken off every ToF stamp (s).
    pub applied_s: f64,
    /// The search's best lag and its standard error (s) when that error was over the bar an
    /// estimate needs (`LagOptions::max_std_error_s`): why nothing was estimated.
    pub rejected: Option<(f64, f64)>,
    /// `applied_s` is the ToF calibration's latency (calib.toml `[tof_latency]`), the run's own
    /// motion not telling one.
    pub from_calibration: bool,
    /// The calibration's latency and standard error (s) the run's estimate was joined with
    /// (`time_offset::join_prior`): `applied_s` is their inverse-variance mean.
    pub joined: Option<(f64, f64)>,
}

impl LatencyReport {
    /// What the replay did about the ToF latency, as one line for the user; `estimate_wanted`
    /// false (a latency given, or a stream that cannot estimate) says nothing where nothing was
    /// estimated and nothing applied.
    pub fn describe(&self, estimate_wanted: bool) -> Option<String> {
        let ms = |s: f64| s * 1000.0;
        let bar_ms = ms(time_offset::LagOptions::default().max_std_error_s);
        Some(match (self.estimated_s, self.rejected) {
            (Some(e), _) => {
                let se = ms(self.std_error_s.unwrap_or(0.0));
                match self.joined {
                    Some((c, cs)) => format!(
                        "ToF latency estimated {:.1} ms (± {se:.1} ms), joined with the \
                         calibration's {:.1} ms (± {:.1} ms): applied {:.1} ms",
                        ms(e),
                        ms(c),
                        ms(cs),
                        ms(self.applied_s)
                    ),
                    None => format!(
                        "ToF latency estimated {:.1} ms (± {se:.1} ms), applied {:.1} ms",
                        ms(e),
                        ms(self.applied_s)
                    ),
                }
            }
            (None, Some((lag, se))) if self.from_calibration => format!(
                "ToF latency {:.1} ms from the calibration (calib.toml [tof_latency]) applied: \
                 the run's own motion tells {:.1} ms ± {:.1} ms, over the {bar_ms:.1} ms an \
                 estimate needs",
                ms(self.applied_s),
                ms(lag),
                ms(se)
            ),
            (None, None) if self.from_calibration => format!(
                "ToF latency {:.1} ms from the calibration (calib.toml [tof_latency]) applied",
                ms(self.applied_s)
            ),
            (None, _) if self.applied_s != 0.0 => {
                format!("ToF latency {:.1} ms (given)", ms(self.applied_s))
            }
            (None, Some((lag, se))) if estimate_wanted => format!(
                "ToF latency not estimated: the run's motion tells {:.1} ms ± {:.1} ms, over the \
                 {bar_ms:.1} ms an estimate needs (a longer or livelier run, or --tof-latency-ms)",
                ms(lag),
                ms(se)
            ),
            (None, None) if estimate_wanted => {
                "ToF latency not estimated (the run's motion does not tell it)".into()
            }
            _ => return None,
        })
    }
}

/// The ToF–camera lag of `run`: each sensor's readings against the range its beam would read on
/// the tag plane of every frame's ATDA pose (`detections[i]` is frame i's) — with the footprint
/// model told (`footprint_deg` > 0, the estimator's `tof_footprint_deg`), the range its footprint
/// would return there (the axis range plus `footprint::bias_m` over the frame's sampled
/// reflectance), since the tag's cells moving under a cone shift its return as the deck moves:
/// a 2.3° footprint read 18.6 ± 0.8 ms for 20 on the axis range, 20.0 with no footprint. The
/// search's best, whatever its standard error (`time_offset::lag_search`): the caller holds it
/// to the bar.
pub fn estimate_tof_latency(
    run: &RunDir,
    calib: &Calibration,
    tag_size_m: f64,
    detections: &[Option<TagDetection>],
    footprint_deg: f64,
) -> Option<crhf_estimator::time_offset::LagEstimate> {
    use crhf_estimator::footprint::{expected_ranges, rig_cones};
    use crhf_estimator::time_offset::{lag_search, LagChannel, LagOptions};
    let rays = rig_cones(&calib.rig, footprint_deg);
    let mut channels = vec![LagChannel::default(); calib.rig.len()];
    for (f, det) in run.frames.iter().zip(detections) {
        let Some(d) = det else { continue };
        let Some(p) = crhf_estimator::apriltag::atda_pose(d, &calib.camera, tag_size_m) else {
            continue;
        };
        let expected = expected_ranges(&p.pose, &calib.rig, &rays, d.footprint.as_deref());
        for (c, r) in channels.iter_mut().zip(expected) {
            if let Some(r) = r {
                c.reference.push((f.t_s, r));
            }
        }
    }
    for (c, m) in channels
        .iter_mut()
        .zip(run.readings_by_sensor(calib.rig.len()))
    {
        c.measured = m;
    }
    lag_search(&channels, &LagOptions::default())
}

/// The estimator stage: ranges fed in time order, frames estimated in order.
struct Stage {
    est: FrameEstimator,
    aligner: crhf_estimator::align::RangeAligner,
    by_time: Vec<crate::rundir::RangeRow>,
    cursor: usize,
    nsensors: usize,
    range_lead_s: f64,
    alignment: crhf_estimator::align::Alignment,
    summary: ReplaySummary,
    k_sum: [f64; 4],
    k_n: usize,
}

impl Stage {
    fn new(
        setup: ReplaySetup,
        ranges: &[crate::rundir::RangeRow],
        shift_s: f64,
    ) -> anyhow::Result<Self> {
        let nsensors = setup.calib.rig.len();
        let mut aligner =
            crhf_estimator::align::RangeAligner::new(nsensors, setup.opts.range_window_s);
        let mut by_time: Vec<crate::rundir::RangeRow> = ranges
            .iter()
            .map(|r| crate::rundir::RangeRow {
                t_s: r.t_s - shift_s,
                ..*r
            })
            .collect();
        by_time.sort_by(|a, b| a.t_s.total_cmp(&b.t_s));
        for r in &by_time {
            aligner.push(r.sensor as usize - 1, r.t_s, r.d_m);
        }
        let alignment = setup.opts.alignment;
        let range_lead_s = alignment.lead_s(setup.opts.fused.range.forward_s);
        Ok(Self {
            est: FrameEstimator::new(setup.calib, setup.tag, setup.opts)?,
            aligner,
            by_time,
            cursor: 0,
            nsensors,
            range_lead_s,
            alignment,
            summary: ReplaySummary::default(),
            k_sum: [0.0; 4],
            k_n: 0,
        })
    }

    fn step(&mut self, f: &FrameRow, det: Option<TagDetection>) -> FrameEstimate {
        let ranges = self.aligner.frame_ranges(f.t_s, self.alignment);
        // Raw readings for the fused method's range filter, fed in time order up to the frame's
        // time plus the filter's forward window (none with causal alignment): what a live daemon
        // would have received by then.
        while let Some(r) = self.by_time.get(self.cursor) {
            if r.t_s > f.t_s + self.range_lead_s {
                break;
            }
            if r.sensor >= 1 && (r.sensor as usize) <= self.nsensors {
                self.est.push_range(r.sensor as usize - 1, r.t_s, r.d_m);
            }
            self.cursor += 1;
        }
        let e = self.est.process_detection(f.t_s, det, &ranges);
        let s = &mut self.summary;
        s.frames += 1;
        s.detected += e.detection.is_some() as usize;
        s.crhf_valid += e.crhf.valid() as usize;
        s.atda_valid += e.atda.valid() as usize;
        s.fused_valid += e.fused.valid() as usize;
        if let Some(k) = e.tof_intrinsics {
            self.k_sum[0] += k.fx;
            self.k_sum[1] += k.fy;
            self.k_sum[2] += k.cx;
            self.k_sum[3] += k.cy;
            self.k_n += 1;
        }
        e
    }

    fn finish(self) -> ReplaySummary {
        let mut s = self.summary;
        if self.k_n > 0 {
            s.tof_intrinsics_mean = Some(self.k_sum.map(|v| v / self.k_n as f64));
        }
        s
    }
}

/// Detect the tracked tag in every frame on worker threads, handing results to `sink` in frame
/// order. A tracked-window (ROI) search needs the frames in order: one worker.
fn detect_in_order(
    run: &RunDir,
    tag: &TagSpec,
    det_opts: &crhf_estimator::apriltag::DetectorOptions,
    lens: crhf_estimator::CameraModel,
    probe: Option<crhf_estimator::roi::FootprintProbe>,
    threads: usize,
    mut sink: impl FnMut(usize, Option<TagDetection>) -> anyhow::Result<()>,
) -> anyhow::Result<()> {
    let family = tag.family.clone();
    let roi = det_opts.mode == crhf_estimator::roi::DetectorMode::Roi;
    let threads = if roi { 1 } else { threads.clamp(1, 16) };
    let frames = &run.frames;
    std::thread::scope(|scope| -> anyhow::Result<()> {
        let (tx, rx) =
            mpsc::sync_channel::<(usize, Result<Option<TagDetection>, RunDirError>)>(4 * threads);
        for w in 0..threads {
            let tx = tx.clone();
            let family = family.clone();
            let probe = probe.clone();
            scope.spawn(move || {
                // The detector is created on the thread that uses it (docs/architecture.md).
                let mut det = match TagFinder::new(&family, det_opts) {
                    Ok(d) => d.with_lens(lens).with_footprint(probe),
                    Err(_) => return,
                };
                for i in (w..frames.len()).step_by(threads) {
                    let res = run
                        .load_frame(&frames[i])
                        .map(|img| det.find_main(&img, frames[i].t_s, tag));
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
                sink(next, res?)?;
                next += 1;
            }
        }
        if next != frames.len() {
            anyhow::bail!("detector could not be created for family {family:?}");
        }
        Ok(())
    })
}

/// Run the estimator over every frame in time order, calling `on_frame` with each result.
/// With [`TofLatency::Estimate`] every frame is detected first, the lag estimated, then the
/// frames estimated with the ToF stamps shifted; otherwise frames stream through.
pub fn replay_frames(
    run: &RunDir,
    setup: ReplaySetup,
    threads: usize,
    mut on_frame: impl FnMut(&FrameRow, &FrameEstimate) -> anyhow::Result<()>,
) -> anyhow::Result<ReplaySummary> {
    let frames = &run.frames;
    let pb = crate::progress::bar(frames.len() as u64, "replaying");
    let tag = setup.tag.clone();
    let det_opts = setup.opts.detector;
    let mut report = LatencyReport::default();
    let summary = match setup.tof_latency {
        TofLatency::Estimate => {
            let mut dets: Vec<Option<TagDetection>> = Vec::with_capacity(frames.len());
            // A frame that cannot be read ends the detection there; the frames before it are
            // still estimated and handed on (nothing already read is lost), then the error.
            let lens = setup.calib.camera;
            let probe = crhf_estimator::frame::footprint_probe(&setup.calib, &tag, &setup.opts);
            let detected = detect_in_order(run, &tag, &det_opts, lens, probe, threads, |_, d| {
                dets.push(d);
                Ok(())
            });
            let bar = crhf_estimator::time_offset::LagOptions::default().max_std_error_s;
            match estimate_tof_latency(
                run,
                &setup.calib,
                tag.size_m,
                &dets,
                setup.opts.tof_footprint_deg,
            ) {
                Some(e) if e.std_error_s <= bar => {
                    report.estimated_s = Some(e.lag_s);
                    report.rms_m = Some(e.rms_m);
                    report.std_error_s = Some(e.std_error_s);
                    let (mut lag, mut se) = (e.lag_s, e.std_error_s);
                    let prior = setup.calib_latency;
                    if let Some(j) =
                        prior.and_then(|p| time_offset::join_prior((e.lag_s, e.std_error_s), p))
                    {
                        (lag, se) = j;
                        report.joined = prior.map(|(l, s)| (l, s.unwrap_or(0.0)));
                    }
                    if lag.abs() >= LATENCY_DEAD_BAND_S.max(3.0 * se) {
                        report.applied_s = lag;
                    }
                }
                Some(e) => report.rejected = Some((e.lag_s, e.std_error_s)),
                None => {}
            }
            // The sensors' latency does not change between the calibration and a flight: where
            // the flight cannot tell it (too short, too still, too noisy), the calibration's.
            if report.estimated_s.is_none() {
                if let Some((l, _)) = setup.calib_latency {
                    report.applied_s = l;
                    report.from_calibration = true;
                }
            }
            let mut stage = Stage::new(setup, &run.ranges, report.applied_s)?;
            for (f, d) in frames.iter().zip(dets) {
                let e = stage.step(f, d);
                on_frame(f, &e)?;
                pb.inc(1);
            }
            detected?;
            stage.finish()
        }
        policy => {
            let shift = match policy {
                TofLatency::Fixed(l) => l,
                TofLatency::Calibration => {
                    report.from_calibration = setup.calib_latency.is_some();
                    setup.calib_latency.map_or(0.0, |c| c.0)
                }
                _ => 0.0,
            };
            report.applied_s = shift;
            let mut stage = Stage::new(setup, &run.ranges, shift)?;
            let lens = stage.est.calib.camera;
            let probe = stage.est.footprint_probe();
            detect_in_order(run, &tag, &det_opts, lens, probe, threads, |i, d| {
                let f = &frames[i];
                let e = stage.step(f, d);
                on_frame(f, &e)?;
                pb.inc(1);
                Ok(())
            })?;
            stage.finish()
        }
    };
    pb.finish_and_clear();
    Ok(ReplaySummary {
        tof_latency: report,
        ..summary
    })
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

/// Replay `run_path` into `out` (poses.csv), the ToF latency estimated and applied.
pub fn replay_to_file(
    run_path: &Path,
    calib: Option<&Path>,
    options: Option<&Path>,
    out: &Path,
    threads: usize,
) -> anyhow::Result<ReplaySummary> {
    replay_to_file_with(
        run_path,
        calib,
        options,
        out,
        threads,
        ReplayOverrides::default(),
    )
}

/// What `crhf replay` flags override in the options file and the defaults.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct ReplayOverrides {
    /// The detector mode (`--detector roi|full`).
    pub mode: Option<crhf_estimator::roi::DetectorMode>,
    /// The ToF stamps (`--tof-latency-ms`); default: estimated from the run and applied.
    pub latency: TofLatency,
}

/// [`replay_to_file`] with `overrides` (detector mode, ToF latency) applied.
pub fn replay_to_file_with(
    run_path: &Path,
    calib: Option<&Path>,
    options: Option<&Path>,
    out: &Path,
    threads: usize,
    overrides: ReplayOverrides,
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
    if let Some(m) = overrides.mode {
        s.opts.detector.mode = m;
    }
    s.tof_latency = overrides.latency;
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
