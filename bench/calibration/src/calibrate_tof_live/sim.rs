//! The guided ToF calibration on the mocked bench (`crhf sim --calibrate-live`): the pads under a
//! hw-mocks `MovableRig` that moves when the guidance asks, PTY ToF mocks, the renderer as camera.

use super::{
    finish, max_table_difference_px, run_session, HeaveStepper, LiveCalibConfig, LiveDevices,
    LiveOutcome, LiveSetup, RigMover, Screen, StewartHeave,
};
use crate::calibrate_tof::PadOverrides;
use anyhow::Context;
use crhf_clock::SharedClock;
use crhf_devices::DeviceError;
use crhf_hw_mocks::movable_rig::{MovableRig, RigMotion};
use crhf_hw_mocks::world::World;
use serde::Deserialize;
use std::path::{Path, PathBuf};
use std::sync::Arc;

/// `crhf sim --calibrate-live`: the guided session instead of the scripted rise.
#[derive(clap::Args, Debug, Clone, Default)]
pub struct SimLiveArgs {
    /// Step [1/4] is the guided live ToF calibration: the simulated rig moves itself when the
    /// guidance asks, the session captures samples until the range is covered.
    #[arg(long)]
    pub calibrate_live: bool,
    /// With `--calibrate-live`: the pads lie on the Stewart mock, whose heave adds fine steps.
    #[arg(long, requires = "calibrate_live")]
    pub use_platform: bool,
    /// With `--calibrate-live`: the `[calibrate_tof]` section to use (TOML file holding it);
    /// default: the built-in defaults.
    #[arg(long, requires = "calibrate_live")]
    pub calibrate_config: Option<PathBuf>,
}

/// The simulated rig as a [`RigMover`]: the target distance becomes the rig height (beams along
/// the optical axis over a level floor), the move starting now on the run clock.
pub struct SimRigMover {
    rig: Arc<MovableRig>,
    clock: SharedClock,
}

impl RigMover for SimRigMover {
    fn name(&self) -> &str {
        "simulated rig"
    }

    fn move_to(&mut self, distance_m: f64) -> Result<(), DeviceError> {
        self.rig.move_to(self.clock.now_s(), distance_m);
        Ok(())
    }
}

/// Where the simulated rig starts (m above the pads).
pub const SIM_RIG_START_M: f64 = 0.8;

/// The `[calibrate_tof]` of `--calibrate-config` (a TOML file with that table), or the defaults.
pub fn load_live_config(path: Option<&Path>) -> anyhow::Result<LiveCalibConfig> {
    #[derive(Deserialize)]
    struct Only {
        #[serde(default)]
        calibrate_tof: LiveCalibConfig,
    }
    Ok(match path {
        Some(p) => {
            let c: Only = crhf_runs::rundir::read_toml(p)?;
            c.calibrate_tof.validate(p)?;
            c.calibrate_tof
        }
        None => LiveCalibConfig::default(),
    })
}

/// Run the guided calibration on the mocked bench: the pads under a [`MovableRig`] (on the
/// Stewart mock with `use_platform`), four PTY ToF mocks read by the real drivers, the renderer
/// as camera. Records `cal_dir` and returns the session's outcome.
pub async fn guided_on_mocks(
    args: &crhf_daemon::mock_bench::MockBenchArgs,
    live: &SimLiveArgs,
    cal_dir: &Path,
    cfg: &LiveCalibConfig,
    camera_file: Option<&Path>,
) -> anyhow::Result<LiveOutcome> {
    use crhf_clock::MonotonicClock;
    use crhf_daemon::sim_world::{PlatformTrack, SimWorld, SimWorldRef};
    use crhf_hw_mocks::device_state::MockWorld;
    let epoch = std::time::Instant::now();
    let clock: SharedClock = Arc::new(MonotonicClock::since(epoch));
    let wcfg = args.scene.world_config()?;
    let pads = crhf_hw_mocks::world::PadConfig::default();
    let rig = Arc::new(MovableRig::new(SIM_RIG_START_M, RigMotion::default())?);
    let track = Arc::new(PlatformTrack::default());
    let use_platform = live.use_platform;
    let height = {
        let (rig, track) = (rig.clone(), track.clone());
        // The platform's heave (up, towards the camera) brings the pads closer.
        move |t: f64| rig.height(t) - if use_platform { track.at(t).z } else { 0.0 }
    };
    let world = World::tof_calibration_movable(
        &wcfg,
        &pads,
        Box::new(height),
        0.5 * (cfg.range_m[0] + cfg.range_m[1]),
    )
    .context("building the pad floor")?;
    let rig_section = crhf_daemon::mock_bench::pad_rig_section(&args.scene.drawn_rig(), &pads);
    // The intrinsics the calibration works with: camera.toml from a camera calibration, else
    // the drawing (run.toml's nominal camera; the simulator's own on the ideal bench).
    let (camera, intrinsics_from) = match camera_file {
        Some(p) => (
            crhf_runs::calib::load_camera_toml(p)?,
            p.display().to_string(),
        ),
        None => (
            args.scene.nominal_camera()?,
            "nominal (simulated camera's drawing)".to_string(),
        ),
    };
    let n = rig_section.sensors.len();
    let sim = Arc::new(SimWorld {
        world,
        track,
        tof_lag_s: crhf_daemon::mock_bench::tof_lag_s(args)?,
        camera_stamp_error_s: args.scene.camera_stamp_error_s(),
    });
    let stewart = crhf_devices::probe::load_platform(None)?;
    let mock_world: Arc<dyn MockWorld> = Arc::new(crhf_devices::sim::FkWorld::new(
        SimWorldRef(sim.clone()),
        stewart.clone(),
    ));
    let (_mocks, tof) =
        crhf_daemon::mock_bench::tof_bench(args, n, &mock_world, epoch, &clock, None).await?;
    let mut devices: Vec<String> = (1..=n)
        .map(|s| format!("tof {s} PTY mock (benewake, mm)"))
        .collect();
    devices.insert(0, format!("camera synthetic {} Hz", args.scene.rate));
    let (_smock, heave) = if use_platform {
        let smock = crhf_hw_mocks::stewart_mock::StewartMock::spawn(
            crhf_devices::sim::stewart_mock_config(&stewart),
            mock_world.clone(),
            MonotonicClock::since(epoch),
        )
        .context("starting the Stewart mock")?;
        let addr = crhf_bridge::address::Address::Serial {
            path: smock.path().to_string(),
            baud: 115_200,
        };
        let driver = crhf_devices::StewartDriver::open(
            &addr,
            stewart,
            super::platform::heave_driver_config(),
            clock.clone(),
        )
        .await?;
        devices.push("stewart PTY mock".into());
        let h: Box<dyn HeaveStepper> = Box::new(StewartHeave::new(driver, clock.clone()).await?);
        (Some(smock), Some(h))
    } else {
        (None, None)
    };
    devices.push("rig mover: simulated rig".into());
    let frames = crhf_daemon::sources::SyntheticSource::new(sim, clock.clone(), args.scene.rate);
    let setup = LiveSetup {
        camera,
        intrinsics_from,
        rig: rig_section,
        tag: Some(crhf_hw_mocks::world::TagConfig::default().spec),
        pads: PadOverrides::default(),
        rig_file: cal_dir.join("run.toml"),
        run_dir: cal_dir.to_path_buf(),
        description: format!(
            "crhf sim --calibrate-live: guided ToF calibration, the simulated rig moving when asked{}, seed {}",
            if use_platform { ", platform heave steps" } else { "" },
            args.scene.seed
        ),
        devices,
    };
    let mover: Box<dyn RigMover> = Box::new(SimRigMover {
        rig,
        clock: clock.clone(),
    });
    let mut screen = Screen::new();
    run_session(
        LiveDevices {
            frames: Box::new(frames),
            tof,
            mover: Some(mover),
            heave,
        },
        &setup,
        cfg,
        clock,
        &mut screen,
        crhf_daemon::stop_on_signals(),
    )
    .await
}

/// `crhf sim --calibrate-live` steps [1/4] and [2/4]: the guided session on the mocks writes
/// `calib_path`; the recorded run is then calibrated offline and the tables compared.
pub fn sim_steps_1_2(
    args: &crhf_daemon::mock_bench::MockBenchArgs,
    live: &SimLiveArgs,
    cal_dir: &Path,
    calib_path: &Path,
    camera_file: Option<&Path>,
) -> anyhow::Result<()> {
    let cfg = load_live_config(live.calibrate_config.as_deref())?;
    eprintln!(
        "[1/4] guided live ToF calibration through the mocked bench: the simulated rig moves when asked, PTY ToF ×4{}",
        if live.use_platform { ", PTY Stewart heave steps" } else { "" }
    );
    let outcome = crhf_daemon::runtime()?.block_on(guided_on_mocks(
        args,
        live,
        cal_dir,
        &cfg,
        camera_file,
    ))?;
    finish(&outcome, calib_path, cfg.max_rmse_px)?;
    eprintln!("[2/4] offline check: crhf calibrate tof of the recorded run");
    let offline = crate::calibrate_tof::calibrate(&crate::calibrate_tof::TofCalibArgs {
        range_window_s: cfg.range_window_s,
        min_area_px: cfg.min_area_px,
        camera: camera_file.map(Path::to_path_buf),
        ..crate::calibrate_tof::TofCalibArgs::for_run(cal_dir)
    })?;
    let off_path = cal_dir.join("calib_offline.toml");
    offline.save(&off_path)?;
    match max_table_difference_px(&outcome.calib, &offline) {
        Some(d) => eprintln!(
            "      live vs offline tables: largest difference {d:.4} px ({})",
            off_path.display()
        ),
        None => anyhow::bail!("the offline calibration shares no sensor with the live one"),
    }
    Ok(())
}
