//! `crhf calibrate tof --live`: the guided ToF–camera calibration on live devices. Per frame it
//! segments the four pads (eq. 11–16), tracks coverage of the distance range and stillness, and
//! captures a sample (the frame and the ranges around it) whenever the rig has moved a step and
//! holds still; it records the run directory (docs/calibration.md, "Live, guided") and fits it
//! with the offline code path (eq. 36–45).
//!
//! Here: the `[calibrate_tof]` config, the rig traits, the session's inputs and outputs, and
//! `run_live`. Submodules: `coverage` (distance bins, stillness), `session` (the capture loop and
//! the fit), `screen` (the terminal block and the guidance), `checks` (judging and writing the
//! result), `platform` (`--use-platform` heave steps), `sim` (the session on the mocked bench).

use crate::calibrate_tof::{PadOverrides, TofCalibCli};
use anyhow::Context;
use crhf_clock::SharedClock;
use crhf_daemon::config::DaemonConfig;
use crhf_devices::{DeviceError, FrameSource, RangeSource};
use crhf_estimator::CameraModel;
use crhf_runs::calib::CalibFile;
use crhf_runs::rundir::{
    CameraSection, RigSection, RunDirError, RunKind, RunSection, RunToml, TagSection,
};
use serde::Deserialize;
use std::path::{Path, PathBuf};
use std::sync::Arc;

mod checks;
mod coverage;
mod platform;
mod screen;
mod session;
mod sim;

use checks::{finish, max_table_difference_px};
use coverage::Coverage;
use platform::{open_platform_heave, StewartHeave};
use screen::Screen;
use session::run_session;
pub use sim::{sim_steps_1_2, SimLiveArgs};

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
pub(crate) trait RigMover: Send {
    /// What it is, for the provenance and the screen.
    fn name(&self) -> &str;
    /// Start moving so that the sensors read about `distance_m`; returns at once.
    fn move_to(&mut self, distance_m: f64) -> Result<(), DeviceError>;
}

/// Fine heave steps between rig moves (`--use-platform`): the Stewart platform under the pads.
pub(crate) trait HeaveStepper: Send {
    /// What it is.
    fn name(&self) -> &str;
    /// Start moving the platform top to `heave_m` above home (positive = towards the camera).
    fn heave_to(&mut self, heave_m: f64)
        -> futures::future::BoxFuture<'_, Result<(), DeviceError>>;
}

/// What the guided session needs besides the devices.
pub(crate) struct LiveSetup {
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
pub(crate) struct LiveDevices {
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
pub(crate) struct LiveOutcome {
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

/// The run.toml of a guided session.
fn live_run_meta(setup: &LiveSetup) -> RunToml {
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

/// Where a live session records: `RUN` if given, else the config's `[record] dir` (with
/// `{time}`), else `tof-calibration-{time}` beside the config. An existing non-empty directory
/// is refused (a recording is never overwritten).
fn live_run_dir(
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

/// Run `crhf calibrate tof --live --config bench.toml`.
pub(crate) fn run_live(cli: &TofCalibCli) -> anyhow::Result<()> {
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
        let clock: SharedClock = Arc::new(crhf_clock::MonotonicClock::new());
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

#[cfg(test)]
mod tests {
    use super::*;

    fn cfg() -> LiveCalibConfig {
        LiveCalibConfig::default()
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
            tof_latency_ms: None,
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
