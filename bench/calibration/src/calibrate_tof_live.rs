//! `crhf calibrate tof --live`: the guided ToF–camera calibration on live devices. Per frame it
//! segments the four pads (eq. 11–16), tracks coverage of the distance range and stillness, and
//! captures a sample (the frame and the ranges around it) whenever the rig has moved a step and
//! holds still; it records the run (SPEC §5) and fits it with the offline code path (eq. 36–45).

use crate::calibrate_tof::{
    fit_tables, miss_reason, pad_specs, segment_frame, PadOverrides, TofCalibCli,
};
use anyhow::Context;
use crhf_daemon::config::DaemonConfig;
use crhf_daemon::pipeline::q6;
use crhf_devices::{
    CapturedFrame, DeviceError, FrameSource, RangeSource, RangeStatus, SharedClock,
};
use crhf_estimator::align::RangeAligner;
use crhf_estimator::segment::{PadFound, PadMiss, PadSpec};
use crhf_estimator::tof::{TofSample, TofTable};
use crhf_estimator::CameraModel;
use crhf_runs::calib::{CalibFile, Provenance};
use crhf_runs::rundir::{
    CameraSection, RangeRow, RigSection, RunDirError, RunDirWriter, RunKind, RunSection, RunToml,
    TagSection,
};
use serde::Deserialize;
use std::collections::VecDeque;
use std::io::{IsTerminal, Write};
use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::time::Duration;
use tokio::sync::watch;

mod platform;
mod sim;

use platform::open_platform_heave;
pub use platform::StewartHeave;
pub use sim::{
    guided_on_mocks, load_live_config, sim_steps_1_2, SimLiveArgs, SimRigMover, SIM_RIG_START_M,
};

/// `[calibrate_tof]` of bench.toml: what the guided live calibration must cover, and when the
/// rig counts as still.
#[derive(Debug, Clone, Deserialize, PartialEq)]
#[serde(default, deny_unknown_fields)]
pub struct LiveCalibConfig {
    /// Distance range to cover, metres `[near, far]`.
    pub range_m: [f64; 2],
    /// Coverage bin width, metres; the rig is guided in steps of `step_m / samples_per_bin`.
    pub step_m: f64,
    /// Samples needed in every bin.
    pub samples_per_bin: usize,
    /// Stillness window, seconds: distances and centroids are judged over it.
    pub still_window_s: f64,
    /// Largest peak-to-peak range change of any sensor over the window, metres.
    pub still_range_m: f64,
    /// Largest peak-to-peak centroid change of any pad over the window, pixels.
    pub still_px: f64,
    /// Give up after this many seconds.
    pub timeout_s: f64,
    /// Range readings further than this from a frame are not used for it (s), as offline.
    pub range_window_s: f64,
    /// Smallest pad blob accepted (pixels), as offline.
    pub min_area_px: u32,
    /// Largest acceptable RMSE of a sensor's `a/d + c` fit (px); above it the calibration fails.
    pub max_rmse_px: f64,
}

impl Default for LiveCalibConfig {
    fn default() -> Self {
        LiveCalibConfig {
            range_m: [0.3, 2.0],
            step_m: 0.1,
            samples_per_bin: 2,
            still_window_s: 0.3,
            still_range_m: 0.01,
            still_px: 1.0,
            timeout_s: 600.0,
            range_window_s: 0.05,
            min_area_px: 30,
            max_rmse_px: 0.5,
        }
    }
}

impl LiveCalibConfig {
    /// Check what serde cannot; errors name `calibrate_tof.<key>` in `file`.
    pub fn validate(&self, file: &Path) -> Result<(), RunDirError> {
        let bad = |k: &str, msg: &str| RunDirError {
            kind: crhf_platform::ErrorKind::BadInput,
            file: file.to_path_buf(),
            line: None,
            field: Some(format!("calibrate_tof.{k}")),
            msg: msg.to_string(),
        };
        let pos = |v: f64| v > 0.0 && v.is_finite();
        let [near, far] = self.range_m;
        if !(pos(near) && pos(far) && far > near) {
            return Err(bad("range_m", "must be [near, far] with 0 < near < far"));
        }
        if !(pos(self.step_m) && self.step_m <= far - near) {
            return Err(bad("step_m", "must be positive and at most far − near"));
        }
        let bins = (far - near) / self.step_m;
        if (bins - bins.round()).abs() > 1e-6 {
            return Err(bad(
                "step_m",
                "range_m must span a whole number of steps (e.g. 0.3–2.0 m in 0.1 m steps)",
            ));
        }
        if self.samples_per_bin == 0 {
            return Err(bad("samples_per_bin", "must be at least 1"));
        }
        for (k, v) in [
            ("still_window_s", self.still_window_s),
            ("still_range_m", self.still_range_m),
            ("still_px", self.still_px),
            ("timeout_s", self.timeout_s),
            ("range_window_s", self.range_window_s),
            ("max_rmse_px", self.max_rmse_px),
        ] {
            if !pos(v) {
                return Err(bad(k, "must be positive"));
            }
        }
        Ok(())
    }
}

/// Something that moves the camera rig when asked (a lift, a simulated rig); `None` on a bench
/// where a person moves it by following the instructions.
pub trait RigMover: Send {
    /// What it is, for the provenance and the screen.
    fn name(&self) -> &str;
    /// Start moving so that the sensors read about `distance_m`; returns at once.
    fn move_to(&mut self, distance_m: f64) -> Result<(), DeviceError>;
}

/// Fine heave steps between rig moves (`--use-platform`): the Stewart platform under the pads.
pub trait HeaveStepper: Send {
    /// What it is.
    fn name(&self) -> &str;
    /// Start moving the platform top to `heave_m` above home (positive = towards the camera).
    fn heave_to(&mut self, heave_m: f64)
        -> futures::future::BoxFuture<'_, Result<(), DeviceError>>;
}

/// The coverage of the distance range: bins of `step_m`, `per_bin` samples needed in each.
#[derive(Debug, Clone)]
pub struct Coverage {
    near: f64,
    far: f64,
    step: f64,
    per_bin: usize,
    samples: Vec<f64>,
}

impl Coverage {
    /// Empty coverage for `cfg`.
    pub fn new(cfg: &LiveCalibConfig) -> Self {
        Coverage {
            near: cfg.range_m[0],
            far: cfg.range_m[1],
            step: cfg.step_m,
            per_bin: cfg.samples_per_bin,
            samples: Vec::new(),
        }
    }

    /// Number of bins.
    pub fn bins(&self) -> usize {
        (((self.far - self.near) / self.step) - 1e-9)
            .ceil()
            .max(1.0) as usize
    }

    /// The bin holding `d`, if it is in range.
    pub fn bin_of(&self, d: f64) -> Option<usize> {
        if !(d >= self.near && d <= self.far) {
            return None;
        }
        Some((((d - self.near) / self.step) as usize).min(self.bins() - 1))
    }

    /// Samples per bin.
    pub fn counts(&self) -> Vec<usize> {
        let mut c = vec![0; self.bins()];
        for &d in &self.samples {
            if let Some(b) = self.bin_of(d) {
                c[b] += 1;
            }
        }
        c
    }

    /// Every bin has its samples.
    pub fn complete(&self) -> bool {
        self.counts().iter().all(|&c| c >= self.per_bin)
    }

    /// The guided step between samples, metres.
    pub fn capture_step(&self) -> f64 {
        self.step / self.per_bin as f64
    }

    /// Samples taken.
    pub fn len(&self) -> usize {
        self.samples.len()
    }

    /// No sample yet.
    pub fn is_empty(&self) -> bool {
        self.samples.is_empty()
    }

    /// Samples needed in all.
    pub fn needed(&self) -> usize {
        self.bins() * self.per_bin
    }

    fn far_from_samples(&self, d: f64) -> bool {
        let min_gap = 0.5 * self.capture_step();
        self.samples.iter().all(|s| (s - d).abs() >= min_gap)
    }

    /// A sample at `d` would add coverage: in range, its bin not full, at least half a capture
    /// step from every earlier sample (the distances have moved).
    pub fn accepts(&self, d: f64) -> bool {
        match self.bin_of(d) {
            Some(b) => self.counts()[b] < self.per_bin && self.far_from_samples(d),
            None => false,
        }
    }

    /// Record a sample at `d`.
    pub fn add(&mut self, d: f64) {
        self.samples.push(d);
    }

    /// Where to go next from `current`: the nearest open slot (slot centres every capture step).
    pub fn next_target(&self, current: f64) -> Option<f64> {
        let cs = self.capture_step();
        let counts = self.counts();
        let n = self.bins() * self.per_bin;
        (0..n)
            .map(|j| (self.near + (j as f64 + 0.5) * cs).min(self.far))
            .filter(|&d| {
                self.bin_of(d).is_some_and(|b| counts[b] < self.per_bin) && self.far_from_samples(d)
            })
            .min_by(|a, b| (a - current).abs().total_cmp(&(b - current).abs()))
    }

    /// `[##::....] 0.30–2.00 m`: `#` a full bin, `:` a started one, `.` an empty one.
    pub fn bar(&self) -> String {
        let bar: String = self
            .counts()
            .iter()
            .map(|&c| {
                if c >= self.per_bin {
                    '#'
                } else if c > 0 {
                    ':'
                } else {
                    '.'
                }
            })
            .collect();
        format!("[{bar}] {:.2}–{:.2} m", self.near, self.far)
    }
}

/// Per-sensor recent history, for the stillness test.
#[derive(Debug, Default, Clone)]
struct SensorHistory {
    ranges: VecDeque<(f64, Option<f64>)>,
    centroids: VecDeque<(f64, f64, f64)>,
}

fn p2p(it: impl Iterator<Item = f64>) -> f64 {
    let (mut lo, mut hi) = (f64::INFINITY, f64::NEG_INFINITY);
    for v in it {
        lo = lo.min(v);
        hi = hi.max(v);
    }
    if hi >= lo {
        hi - lo
    } else {
        f64::INFINITY
    }
}

impl SensorHistory {
    fn push_range(&mut self, t: f64, d: Option<f64>, window: f64) {
        self.ranges.push_back((t, d));
        while self.ranges.front().is_some_and(|r| r.0 < t - window) {
            self.ranges.pop_front();
        }
    }

    fn push_centroid(&mut self, t: f64, c: Option<(f64, f64)>, window: f64) {
        match c {
            Some((u, v)) => self.centroids.push_back((t, u, v)),
            // A miss breaks stillness: the pad must be seen throughout the window.
            None => self.centroids.clear(),
        }
        while self.centroids.front().is_some_and(|r| r.0 < t - window) {
            self.centroids.pop_front();
        }
    }

    /// Still over the window ending at `t`: valid ranges and centroids spanning most of it,
    /// within the peak-to-peak limits.
    fn still(&self, t: f64, cfg: &LiveCalibConfig) -> bool {
        let span = 0.8 * cfg.still_window_s;
        let ranges_ok = self.ranges.len() >= 3
            && self.ranges.iter().all(|r| r.1.is_some())
            && self.ranges.front().is_some_and(|r| t - r.0 >= span)
            && p2p(self.ranges.iter().filter_map(|r| r.1)) <= cfg.still_range_m;
        let pads_ok = self.centroids.len() >= 2
            && self.centroids.front().is_some_and(|c| t - c.0 >= span)
            && p2p(self.centroids.iter().map(|c| c.1)) <= cfg.still_px
            && p2p(self.centroids.iter().map(|c| c.2)) <= cfg.still_px;
        ranges_ok && pads_ok
    }

    fn latest_d(&self) -> Option<f64> {
        self.ranges.back().and_then(|r| r.1)
    }
}

/// What the session knows about one sensor right now.
#[derive(Debug, Clone, Default)]
struct SensorStatus {
    pad: Option<Result<PadFound, PadMiss>>,
    still: bool,
    lost: bool,
}

/// The guided session's terminal block: redrawn in place on a TTY (ANSI cursor moves), plain
/// log lines otherwise (only when the instruction or the sample count changes).
pub struct Screen {
    tty: bool,
    drawn: usize,
    last_key: String,
}

impl Default for Screen {
    fn default() -> Self {
        Self::new()
    }
}

impl Screen {
    /// On stderr; ANSI redraws when it is a terminal.
    pub fn new() -> Self {
        Screen {
            tty: std::io::stderr().is_terminal(),
            drawn: 0,
            last_key: String::new(),
        }
    }

    /// Show the block. `key` is what must change for a non-terminal to print it again.
    pub fn show(&mut self, lines: &[String], key: &str) {
        let mut err = std::io::stderr().lock();
        if self.tty {
            let mut s = String::new();
            if self.drawn > 0 {
                s.push_str(&format!("\x1b[{}F", self.drawn));
            }
            for l in lines {
                s.push_str("\x1b[2K");
                s.push_str(l);
                s.push('\n');
            }
            s.push_str("\x1b[J");
            let _ = err.write_all(s.as_bytes());
            self.drawn = lines.len();
        } else if key != self.last_key {
            // Plain log lines: the coverage and the instruction (the last two lines).
            for l in &lines[lines.len().saturating_sub(2)..] {
                let _ = writeln!(err, "{}", l.trim_start());
            }
        }
        let _ = err.flush();
        self.last_key = key.to_string();
    }

    /// A line that stays (above the block on a terminal).
    pub fn event(&mut self, line: &str) {
        let mut err = std::io::stderr().lock();
        if self.tty && self.drawn > 0 {
            let _ = write!(err, "\x1b[{}F\x1b[J", self.drawn);
            self.drawn = 0;
        }
        let _ = writeln!(err, "{line}");
        let _ = err.flush();
    }
}

/// What the guided session needs besides the devices.
pub struct LiveSetup {
    /// Intrinsics used for segmentation (undistorted hulls) and the fit.
    pub camera: CameraModel,
    /// Where the intrinsics came from.
    pub intrinsics_from: String,
    /// Rig geometry with each sensor's pad colour.
    pub rig: RigSection,
    /// The tag, copied into calib.toml.
    pub tag: Option<TagSection>,
    /// Pad threshold / region overrides.
    pub pads: PadOverrides,
    /// The file errors about the rig are reported against (calib.toml or run.toml).
    pub rig_file: PathBuf,
    /// Run directory to record.
    pub run_dir: PathBuf,
    /// run.toml description.
    pub description: String,
    /// Device addresses, for the provenance.
    pub devices: Vec<String>,
}

/// The devices of a session.
pub struct LiveDevices {
    /// The camera.
    pub frames: Box<dyn FrameSource>,
    /// ToF sensors (sensor number, source).
    pub tof: Vec<(u8, Box<dyn RangeSource>)>,
    /// Moves the rig when asked (None: a person follows the instructions).
    pub mover: Option<Box<dyn RigMover>>,
    /// Adds fine heave steps between rig moves (`--use-platform`).
    pub heave: Option<Box<dyn HeaveStepper>>,
}

/// What the session produced.
#[derive(Debug, Clone)]
pub struct LiveOutcome {
    /// The calibration (not yet written).
    pub calib: CalibFile,
    /// The recorded run directory.
    pub run_dir: PathBuf,
    /// Samples captured.
    pub samples: usize,
    /// Session length, s.
    pub elapsed_s: f64,
    /// Range readings recorded.
    pub ranges: u64,
}

/// A captured sample: the frame number and time, and each pad's centroid.
#[derive(Debug, Clone)]
struct Captured {
    t_s: f64,
    pads: Vec<(f64, f64)>,
}

enum RangeMsg {
    Reading(crhf_devices::RangeReading),
    Lost(u8, String),
}

fn guidance(current: Option<f64>, target: Option<f64>, tol: f64) -> (String, bool) {
    match (current, target) {
        (_, None) => ("coverage complete — fitting".into(), true),
        (None, Some(t)) => (
            format!("waiting for ranges from every sensor (then move to ~{t:.2} m)"),
            false,
        ),
        (Some(c), Some(t)) => {
            let diff = t - c;
            if diff.abs() <= tol {
                (format!("hold the rig still at ~{t:.2} m"), true)
            } else {
                let cm = (diff.abs() * 100.0).round().max(1.0);
                let verb = if diff > 0.0 { "raise" } else { "lower" };
                (format!("{verb} the rig ~{cm:.0} cm (to ~{t:.2} m)"), false)
            }
        }
    }
}

/// The run.toml of a guided session.
pub fn live_run_meta(setup: &LiveSetup) -> RunToml {
    RunToml {
        camera: CameraSection::from_model(&setup.camera),
        tag: setup.tag.clone(),
        rig: Some(setup.rig.clone()),
        run: RunSection {
            kind: RunKind::TofCalibration,
            chessboard: None,
            description: Some(setup.description.clone()),
        },
        chessboard: None,
    }
}

/// Run the guided session until coverage is complete (or Ctrl-C / timeout), then fit.
pub async fn run_session(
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

#[allow(clippy::too_many_arguments)]
fn draw(
    specs: &[(String, PadSpec)],
    status: &[SensorStatus],
    ds: &[Option<f64>],
    coverage: &Coverage,
    mean_d: Option<f64>,
    target: Option<f64>,
    tol: f64,
    elapsed_s: f64,
) -> (Vec<String>, String) {
    let mut lines = vec![format!(
        "ToF calibration: {}/{} samples, {:.0} s",
        coverage.len(),
        coverage.needed(),
        elapsed_s
    )];
    let mut missing = None;
    for (k, ((color, _), st)) in specs.iter().zip(status).enumerate() {
        let d = ds[k].map_or("  no range".into(), |d| format!("d {d:.3} m"));
        let pad = match &st.pad {
            Some(Ok(p)) => format!("pad found  ({:6.1}, {:6.1}) px", p.centroid.x, p.centroid.y),
            Some(Err(m)) => {
                missing.get_or_insert((k + 1, miss_reason(m)));
                format!("no pad: {:<24}", miss_reason(m))
            }
            None => format!("{:<34}", "no frame yet"),
        };
        let still = if st.lost {
            "LOST"
        } else if st.still {
            "still"
        } else {
            "moving"
        };
        lines.push(format!(
            "  sensor {} {:<7} {pad}  {d}  {still}",
            k + 1,
            color
        ));
    }
    lines.push(format!(
        "  coverage {}   now {}",
        coverage.bar(),
        mean_d.map_or("—".into(), |d| format!("{d:.2} m"))
    ));
    let (mut next, at_target) = guidance(mean_d, target, tol);
    if at_target && target.is_some() {
        if let Some((s, why)) = missing {
            next = format!("sensor {s}: pad not found ({why}) — check its pad and the lighting");
        } else if status.iter().any(|s| !s.still) {
            next = format!("{next} (settling)");
        }
    }
    lines.push(format!("  next: {next}"));
    let key = format!("{} {next}", coverage.len());
    (lines, key)
}

/// Where a live session records: `RUN` if given, else the config's `[record] dir` (with
/// `{time}`), else `tof-calibration-{time}` beside the config. An existing non-empty directory
/// is refused (a recording is never overwritten).
pub fn live_run_dir(
    given: Option<&Path>,
    cfg: &DaemonConfig,
    config: &Path,
) -> anyhow::Result<PathBuf> {
    let unix = std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map(|d| d.as_secs())
        .unwrap_or(0);
    let dir = match (given, &cfg.record.dir) {
        (Some(p), _) => p.to_path_buf(),
        (None, Some(d)) => PathBuf::from(d.to_string_lossy().replace("{time}", &unix.to_string())),
        (None, None) => config
            .parent()
            .unwrap_or(Path::new("."))
            .join(format!("tof-calibration-{unix}")),
    };
    if std::fs::read_dir(&dir).is_ok_and(|mut d| d.next().is_some()) {
        anyhow::bail!(
            "{}: exists and is not empty; give another run directory",
            dir.display()
        );
    }
    Ok(dir)
}

/// Check, print and write a finished session's calib.toml to `out`; failed checks are errors
/// (nothing is written then; the recorded run stays for an offline `crhf calibrate tof`).
pub fn finish(o: &LiveOutcome, out: &Path, max_rmse_px: f64) -> anyhow::Result<()> {
    crhf_runs::calib::print_summary(&o.calib);
    println!(
        "{} samples in {:.1} s, {} range readings; run recorded in {}",
        o.samples,
        o.elapsed_s,
        o.ranges,
        o.run_dir.display()
    );
    let problems = check_calibration(&o.calib, max_rmse_px);
    if !problems.is_empty() {
        anyhow::bail!(
            "calibration rejected ({}); not written. Recalibrate offline with `crhf calibrate tof {}` and other --pads, or repeat the session",
            problems.join("; "),
            o.run_dir.display()
        );
    }
    println!("checks: every table monotone, every fit RMSE ≤ {max_rmse_px} px");
    o.calib.save(out)?;
    println!("wrote {}", out.display());
    Ok(())
}

/// Run `crhf calibrate tof --live --config bench.toml`.
pub fn run_live(cli: &TofCalibCli) -> anyhow::Result<()> {
    let config = cli
        .config
        .as_deref()
        .context("--live needs --config bench.toml")?;
    let (cfg, own) = crate::load_bench_toml(config)?;
    let base = CalibFile::load(&cfg.calib).with_context(|| {
        format!(
            "{} (calib in {}): the live calibration reads the intrinsics and the [rig] (sensor positions, pad colours) from it",
            cfg.calib.display(),
            config.display()
        )
    })?;
    let (camera, intrinsics_from) = match &cli.camera {
        Some(p) => (
            crhf_runs::calib::load_camera_toml(p)?,
            p.display().to_string(),
        ),
        None => (base.camera_model(), cfg.calib.display().to_string()),
    };
    let cam_cfg = cfg.camera.as_ref().with_context(|| {
        format!(
            "{}: no [camera]: the live calibration needs the real camera (a [sim] bench calibrates under `crhf sim --calibrate-live`)",
            config.display()
        )
    })?;
    if (camera.width, camera.height) != (cam_cfg.width, cam_cfg.height) {
        anyhow::bail!(
            "{}: camera.width/height {}x{} do not match the intrinsics ({intrinsics_from}: {}x{})",
            config.display(),
            cam_cfg.width,
            cam_cfg.height,
            camera.width,
            camera.height
        );
    }
    if cfg.tof.len() != base.rig.sensors.len() {
        anyhow::bail!(
            "{}: {} [[tof]] sensors, the rig in {} has {}: every sensor is needed to calibrate",
            config.display(),
            cfg.tof.len(),
            cfg.calib.display(),
            base.rig.sensors.len()
        );
    }
    let pads: PadOverrides = match &cli.pads {
        Some(p) => crhf_runs::rundir::read_toml(p)?,
        None => PadOverrides::default(),
    };
    let run_dir = live_run_dir(cli.run.as_deref(), &cfg, config)?;
    let mut devices = vec![format!("camera {}", cam_cfg.address)];
    devices.extend(
        cfg.tof
            .iter()
            .enumerate()
            .map(|(i, t)| format!("tof {} {} ({})", i + 1, t.address, t.driver.protocol)),
    );
    let setup = LiveSetup {
        camera,
        intrinsics_from,
        rig: base.rig.clone(),
        tag: cfg.tag.clone().or(base.tag.clone()),
        pads,
        rig_file: cfg.calib.clone(),
        run_dir: run_dir.clone(),
        description: format!(
            "crhf calibrate tof --live --config {} ({})",
            config.display(),
            cam_cfg.address
        ),
        devices,
    };
    let live = own.calibrate_tof.clone();
    let rt = crhf_daemon::runtime()?;
    let outcome = rt.block_on(async {
        let clock: SharedClock = Arc::new(crhf_devices::MonotonicClock::new());
        let frames = crhf_daemon::open_camera(&cfg, clock.clone()).await?;
        let tof = crhf_daemon::open_tof(&cfg, clock.clone()).await?;
        let heave = if cli.use_platform {
            Some(open_platform_heave(&cfg, clock.clone()).await?)
        } else {
            None
        };
        let mut screen = Screen::new();
        run_session(
            LiveDevices {
                frames,
                tof,
                mover: None,
                heave,
            },
            &setup,
            &live,
            clock,
            &mut screen,
            crhf_daemon::stop_on_signals(),
        )
        .await
    })?;
    let out = cli
        .out
        .clone()
        .unwrap_or_else(|| run_dir.join("calib.toml"));
    finish(&outcome, &out, live.max_rmse_px)
}

/// Largest difference (px) between two calibrations' tables, each sensor's PCHIP evaluated on
/// 200 distances over the span both cover; `None` when they share no sensor.
pub fn max_table_difference_px(a: &CalibFile, b: &CalibFile) -> Option<f64> {
    let mut worst: Option<f64> = None;
    for ta in &a.tof {
        let Some(tb) = b.tof.iter().find(|t| t.sensor == ta.sensor) else {
            continue;
        };
        let (Ok(x), Ok(y)) = (
            TofTable::from_columns(ta.sensor, ta.d_m.clone(), ta.u_px.clone(), ta.v_px.clone()),
            TofTable::from_columns(tb.sensor, tb.d_m.clone(), tb.u_px.clone(), tb.v_px.clone()),
        ) else {
            continue;
        };
        let (lo, hi) = (
            x.domain().0.max(y.domain().0),
            x.domain().1.min(y.domain().1),
        );
        if hi < lo {
            return Some(f64::INFINITY);
        }
        for i in 0..200 {
            let d = lo + (hi - lo) * i as f64 / 199.0;
            let (pa, pb) = (x.pixel_at(d), y.pixel_at(d));
            let e = (pa.0 - pb.0).abs().max((pa.1 - pb.1).abs());
            worst = Some(worst.map_or(e, |w: f64| w.max(e)));
        }
    }
    worst
}

/// The checks of a finished calibration: every table monotone, every fit's RMSE under the limit.
/// Returns one line per problem (empty = good).
pub fn check_calibration(c: &CalibFile, max_rmse_px: f64) -> Vec<String> {
    let mut bad = Vec::new();
    for t in &c.tof {
        match TofTable::from_columns(t.sensor, t.d_m.clone(), t.u_px.clone(), t.v_px.clone()) {
            Ok(tab) if tab.reversal_px() > tab.reversal_tolerance_px() => bad.push(format!(
                "sensor {}: pixel is not monotone in distance (a {:.2} px step back)",
                t.sensor,
                tab.reversal_px()
            )),
            Ok(_) => {}
            Err(e) => bad.push(format!("sensor {}: {e}", t.sensor)),
        }
        for (axis, f) in [("u", t.fit_u), ("v", t.fit_v)] {
            match f {
                Some(f) if f.rmse_px > max_rmse_px => bad.push(format!(
                    "sensor {}: {axis} fit RMSE {:.3} px > {max_rmse_px} px (calibrate_tof.max_rmse_px)",
                    t.sensor, f.rmse_px
                )),
                Some(_) => {}
                None => bad.push(format!("sensor {}: no {axis} fit", t.sensor)),
            }
        }
    }
    bad
}

#[cfg(test)]
mod tests {
    use super::*;

    fn cfg() -> LiveCalibConfig {
        LiveCalibConfig::default()
    }

    #[test]
    fn coverage_bins_targets_and_completion() {
        let mut c = Coverage::new(&cfg());
        assert_eq!(c.bins(), 17);
        assert_eq!(c.needed(), 34);
        assert_eq!(c.bar(), format!("[{}] 0.30–2.00 m", ".".repeat(17)));
        // From 0.52 m the nearest open slot is 0.525 m (slots every 5 cm from 0.325 m).
        let t = c.next_target(0.52).unwrap();
        assert!((t - 0.525).abs() < 1e-9, "{t}");
        assert!(c.accepts(0.52));
        c.add(0.52);
        assert!(!c.accepts(0.53), "too close to the last sample");
        assert!(c.accepts(0.56));
        assert!(c.bar().starts_with("[..:"), "{}", c.bar());
        let t = c.next_target(0.52).unwrap();
        assert!((t - 0.475).abs() < 1e-9 || (t - 0.575).abs() < 1e-9, "{t}");
        c.add(0.575);
        assert!(!c.accepts(0.59), "bin 0.5–0.6 is full");
        assert!(c.bar().starts_with("[..#"), "{}", c.bar());
        assert!(!c.accepts(0.29) && !c.accepts(2.01));
        // Filling every slot completes it, and then there is nowhere to go.
        let mut d = 0.325;
        while let Some(t) = c.next_target(d) {
            c.add(t);
            d = t;
        }
        assert!(c.complete(), "{}", c.bar());
        assert_eq!(c.bar(), format!("[{}] 0.30–2.00 m", "#".repeat(17)));
    }

    #[test]
    fn stillness_needs_the_whole_window_within_limits() {
        let cfg = cfg();
        let mut h = SensorHistory::default();
        for k in 0..40 {
            let t = k as f64 * 0.01;
            h.push_range(t, Some(1.0 + 0.001 * (k % 3) as f64), cfg.still_window_s);
            if k % 5 == 0 {
                h.push_centroid(
                    t,
                    Some((100.0, 200.0 + 0.1 * (k % 2) as f64)),
                    cfg.still_window_s,
                );
            }
        }
        assert!(h.still(0.39, &cfg));
        // A jump in range, a jump in centroid, a missed pad: not still.
        let mut j = h.clone();
        j.push_range(0.4, Some(1.05), cfg.still_window_s);
        assert!(!j.still(0.4, &cfg));
        let mut j = h.clone();
        j.push_centroid(0.4, Some((103.0, 200.0)), cfg.still_window_s);
        assert!(!j.still(0.4, &cfg));
        let mut j = h.clone();
        j.push_centroid(0.4, None, cfg.still_window_s);
        assert!(!j.still(0.4, &cfg));
        // Too short a history.
        let mut s = SensorHistory::default();
        s.push_range(0.0, Some(1.0), 0.3);
        s.push_range(0.05, Some(1.0), 0.3);
        s.push_range(0.1, Some(1.0), 0.3);
        s.push_centroid(0.0, Some((1.0, 1.0)), 0.3);
        s.push_centroid(0.1, Some((1.0, 1.0)), 0.3);
        assert!(!s.still(0.1, &cfg));
    }

    #[test]
    fn guidance_says_which_way_and_how_far() {
        let (g, at) = guidance(Some(0.50), Some(0.60), 0.0125);
        assert_eq!(g, "raise the rig ~10 cm (to ~0.60 m)");
        assert!(!at);
        let (g, _) = guidance(Some(1.00), Some(0.95), 0.0125);
        assert_eq!(g, "lower the rig ~5 cm (to ~0.95 m)");
        let (g, at) = guidance(Some(0.955), Some(0.95), 0.0125);
        assert!(at && g.starts_with("hold the rig still"), "{g}");
        assert!(guidance(Some(1.0), None, 0.01).0.contains("complete"));
    }

    #[test]
    fn config_errors_name_the_key() {
        let f = Path::new("bench.toml");
        cfg().validate(f).unwrap();
        let mut c = cfg();
        c.range_m = [2.0, 0.3];
        assert_eq!(
            c.validate(f).unwrap_err().field.as_deref(),
            Some("calibrate_tof.range_m")
        );
        let mut c = cfg();
        c.step_m = 0.15;
        let e = c.validate(f).unwrap_err();
        assert_eq!(e.field.as_deref(), Some("calibrate_tof.step_m"));
        assert!(e.msg.contains("whole number"), "{e}");
        c.step_m = 0.05;
        c.validate(f).unwrap();
        let mut c = cfg();
        c.samples_per_bin = 0;
        assert_eq!(
            c.validate(f).unwrap_err().field.as_deref(),
            Some("calibrate_tof.samples_per_bin")
        );
        let mut c = cfg();
        c.still_px = -1.0;
        assert_eq!(
            c.validate(f).unwrap_err().field.as_deref(),
            Some("calibrate_tof.still_px")
        );
    }

    #[test]
    fn live_needs_the_calib_file_and_never_overwrites_a_run() {
        let d = tempfile::tempdir().unwrap();
        let cfgp = d.path().join("bench.toml");
        std::fs::write(
            &cfgp,
            "calib = \"missing.toml\"\n[camera]\naddress = \"v4l2:/dev/video0\"\nwidth = 512\nheight = 512\n[calibrate_tof]\nstep_m = 0.05\n",
        )
        .unwrap();
        let cli = TofCalibCli {
            run: None,
            live: true,
            config: Some(cfgp.clone()),
            use_platform: false,
            camera: None,
            out: None,
            pads: None,
            range_window_s: 0.05,
            min_area_px: 30,
        };
        let e = format!("{:#}", run_live(&cli).unwrap_err());
        assert!(e.contains("missing.toml") && e.contains("[rig]"), "{e}");
        let (cfg, own) = crate::load_bench_toml(&cfgp).unwrap();
        assert_eq!(own.calibrate_tof.step_m, 0.05);
        let run = d.path().join("run");
        std::fs::create_dir_all(&run).unwrap();
        assert_eq!(
            live_run_dir(Some(&run), &cfg, &cfgp).unwrap(),
            run,
            "empty: fine"
        );
        std::fs::write(run.join("frames.csv"), "").unwrap();
        let e = live_run_dir(Some(&run), &cfg, &cfgp)
            .unwrap_err()
            .to_string();
        assert!(e.contains("not empty"), "{e}");
        let auto = live_run_dir(None, &cfg, &cfgp).unwrap();
        assert!(auto.starts_with(d.path()) && auto.to_string_lossy().contains("tof-calibration-"));
        // A bad [calibrate_tof] value is named by its key.
        std::fs::write(
            &cfgp,
            "calib = \"c.toml\"\n[camera]\naddress = \"v4l2:/dev/video0\"\nwidth = 512\nheight = 512\n[calibrate_tof]\nrange_m = [1.0, 0.5]\n",
        )
        .unwrap();
        let e = crate::load_bench_toml(&cfgp).unwrap_err();
        assert_eq!(e.field.as_deref(), Some("calibrate_tof.range_m"));
    }
}
