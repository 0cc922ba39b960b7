//! The daemon: `crhf run --config bench.toml` on real devices, and the same pipeline under
//! `crhf sim` on the mocks (docs/architecture.md, docs/run-directory.md, README.md). See docs/daemon.md.

pub mod config;
pub mod fault_sources;
pub mod gate;
pub mod health;
pub mod latest;
pub mod live_view;
pub mod mock_bench;
pub mod notify;
pub mod pipeline;
pub mod recorder;
pub mod replay_stream;
pub mod sim_world;
pub mod sources;
pub mod tag_check;
pub mod target_stream;

use anyhow::Context;
use config::DaemonConfig;
use crhf_bridge::address::Address;
use crhf_clock::{MonotonicClock, SharedClock};
use crhf_devices::StewartDriverConfig;
use crhf_estimator::frame::TagSpec;
use crhf_runs::calib::CalibFile;
use crhf_runs::rundir::{CameraSection, RunKind, RunSection, RunToml};
use pipeline::{Devices, PipelineConfig};
use recorder::FrameRecording;
use std::path::PathBuf;
use std::sync::Arc;
use tokio::sync::watch;

/// Arguments of `crhf run`.
#[derive(clap::Args, Debug)]
pub struct RunArgs {
    /// The bench's TOML (see docs/bench.toml).
    #[arg(long)]
    pub config: PathBuf,
    /// Stop after this many seconds (overrides `duration_s`).
    #[arg(long)]
    pub duration: Option<f64>,
    /// Empty `[record] dir` first if it holds an earlier run (else a non-empty one is refused).
    #[arg(long)]
    pub force: bool,
    /// Serve the live view (Foxglove WebSocket) on HOST:PORT (overrides `[foxglove] listen`).
    #[arg(long, value_name = "HOST:PORT")]
    pub foxglove: Option<String>,
}

/// A watch that turns true on Ctrl-C or SIGTERM (a second one exits at once with 130).
///
/// One listener for the whole process, on its own thread and runtime: tokio's signal delivery is
/// driven by a runtime, and the daemon's runtimes come and go (tests, `crhf sim`).
pub fn stop_on_signals() -> watch::Receiver<bool> {
    static STOP: std::sync::OnceLock<watch::Sender<bool>> = std::sync::OnceLock::new();
    STOP.get_or_init(|| {
        let (tx, _) = watch::channel(false);
        let t = tx.clone();
        let spawned = std::thread::Builder::new()
            .name("signals".into())
            .spawn(move || {
                let rt = match tokio::runtime::Builder::new_current_thread().enable_all().build() {
                    Ok(rt) => rt,
                    Err(e) => {
                        tracing::warn!("cannot watch signals: {e}");
                        return;
                    }
                };
                rt.block_on(async move {
                    #[cfg(unix)]
                    let mut term =
                        tokio::signal::unix::signal(tokio::signal::unix::SignalKind::terminate())
                            .ok();
                    // A second signal more than 1 s after the first forces the exit (one keypress
                    // can reach us twice, e.g. through `timeout`).
                    let mut first: Option<std::time::Instant> = None;
                    loop {
                        #[cfg(unix)]
                        let which = tokio::select! {
                            _ = tokio::signal::ctrl_c() => "SIGINT",
                            Some(_) = async { match term.as_mut() { Some(s) => s.recv().await, None => std::future::pending().await } } => "SIGTERM",
                        };
                        #[cfg(not(unix))]
                        let which = {
                            let _ = tokio::signal::ctrl_c().await;
                            "Ctrl-C"
                        };
                        if let Some(f) = first {
                            if f.elapsed().as_secs_f64() > 1.0 {
                                eprintln!("crhf: second {which}: exiting without cleanup");
                                std::process::exit(130);
                            }
                            continue;
                        }
                        first = Some(std::time::Instant::now());
                        tracing::info!("{which}: shutting down (again to force)");
                        t.send_replace(true);
                    }
                });
            });
        if let Err(e) = spawned {
            tracing::warn!("cannot watch signals: {e}");
        }
        tx
    })
    .subscribe()
}

/// The run.toml of a live recording.
pub fn run_meta(calib: &CalibFile, tag: &TagSpec, description: String) -> RunToml {
    RunToml {
        camera: calib.camera.clone(),
        tag: Some(tag.clone()),
        rig: Some(calib.rig.clone()),
        run: RunSection {
            kind: RunKind::Flight,
            chessboard: None,
            description: Some(description),
        },
        chessboard: None,
    }
}

/// The image-saving policy of `frames_every`.
pub fn frame_recording(every: u64) -> FrameRecording {
    match every {
        0 => FrameRecording::Off,
        1 => FrameRecording::All,
        n => FrameRecording::Every(n),
    }
}

/// A tokio runtime for the daemon (two workers: the estimator has its own thread).
pub fn runtime() -> anyhow::Result<tokio::runtime::Runtime> {
    tokio::runtime::Builder::new_multi_thread()
        .worker_threads(2)
        .enable_all()
        .build()
        .context("starting the async runtime")
}

/// Open the configured camera (`[camera] address`).
pub async fn open_camera(
    cfg: &DaemonConfig,
    clock: SharedClock,
) -> anyhow::Result<Box<dyn crhf_devices::FrameSource>> {
    let c = cfg
        .camera
        .as_ref()
        .context("no [camera] in the config (a [sim] bench runs under `crhf validate`)")?;
    match c.address.clone() {
        Address::Replay { path } => {
            let run = crhf_runs::rundir::RunDir::open(std::path::Path::new(&path))?;
            Ok(Box::new(sources::ReplaySource::new(
                Arc::new(run),
                clock,
                c.realtime,
            )))
        }
        #[cfg(feature = "v4l2")]
        Address::V4l2 { path } => Ok(Box::new(crhf_devices::camera::v4l2::V4l2Source::open(
            crhf_devices::camera::v4l2::V4l2Config {
                buffers: c.buffers,
                timestamp_offset_s: c.timestamp_offset_ms * 1e-3,
                ..crhf_devices::camera::v4l2::V4l2Config::new(
                    &path, c.format, c.width, c.height, c.rate_hz,
                )
            },
            clock,
        )?)),
        #[cfg(not(feature = "v4l2"))]
        Address::V4l2 { .. } => anyhow::bail!(
            "camera.address {}: this crhf was built without V4L2 (cargo build -p crhf-cli --features v4l2)",
            c.address
        ),
        other => anyhow::bail!("camera.address {other}: not a camera"),
    }
}

/// Open the configured ToF sensors (`[[tof]]`), numbered 1.. in order.
pub async fn open_tof(
    cfg: &DaemonConfig,
    clock: SharedClock,
) -> anyhow::Result<Vec<(u8, Box<dyn crhf_devices::RangeSource>)>> {
    let mut tof: Vec<(u8, Box<dyn crhf_devices::RangeSource>)> = Vec::new();
    for (i, t) in cfg.tof.iter().enumerate() {
        let sensor = t.driver.sensor;
        let d = crhf_devices::sim::open_range_sensor(&t.address, t.driver.clone(), clock.clone())
            .await
            .with_context(|| format!("tof[{i}] {}", t.address))?;
        tof.push((sensor, Box::new(d)));
    }
    Ok(tof)
}

/// Run `crhf run`.
/// `foreign` names the bench.toml sections other tools own (accepted, not read here).
pub fn run(args: RunArgs, foreign: &[&str]) -> anyhow::Result<()> {
    let mut cfg = DaemonConfig::load_beside(&args.config, foreign)?;
    if let Some(listen) = args.foxglove {
        cfg.foxglove = Some(config::FoxgloveConfig { listen });
    }
    if cfg.sim.is_some() {
        anyhow::bail!(
            "{}: a [sim] bench is flown by `crhf validate --config` (or use `crhf sim`)",
            args.config.display()
        );
    }
    if let Some(d) = cfg
        .record
        .dir
        .as_ref()
        .filter(|d| !d.to_string_lossy().contains("{time}"))
    {
        crhf_runs::rundir::prepare_run_dir(d, args.force)?;
    }
    let report = runtime()?.block_on(run_config(cfg, args.duration, false))?;
    print!("{report}");
    Ok(())
}

/// The daemon on the devices of `cfg` (not `[sim]`); with `end_with_profile` it stops once the
/// profile has been flown (`crhf validate`).
pub async fn run_config(
    cfg: DaemonConfig,
    duration: Option<f64>,
    end_with_profile: bool,
) -> anyhow::Result<pipeline::DaemonReport> {
    let calib_file = CalibFile::load(&cfg.calib)?;
    let calib = calib_file.calibration();
    let camera = cfg.camera.as_ref().context("no [camera] in the config")?;
    if (calib.camera.width, calib.camera.height) != (camera.width, camera.height) {
        anyhow::bail!(
            "camera.width/height {}x{} do not match {} ({}x{})",
            camera.width,
            camera.height,
            cfg.calib.display(),
            calib.camera.width,
            calib.camera.height
        );
    }
    let tag: TagSpec = cfg
        .tag
        .clone()
        .or_else(|| calib_file.tag.clone())
        .with_context(|| format!("no [tag] in the config nor in {}", cfg.calib.display()))?;
    if cfg.tof.len() != calib.rig.len() {
        tracing::warn!(
            "{} [[tof]] sensors configured, the rig has {}: the missing ones count as lost",
            cfg.tof.len(),
            calib.rig.len()
        );
    }
    let clock: SharedClock = Arc::new(MonotonicClock::new());
    let stop = stop_on_signals();
    let frames = open_camera(&cfg, clock.clone()).await?;
    let tof = open_tof(&cfg, clock.clone()).await?;
    let (stewart, profile, mount, rate) = match &cfg.stewart {
        Some(s) => {
            let geom = crhf_devices::probe::load_platform(s.platform.as_deref())?;
            let profile = match &s.profile {
                Some(p) => {
                    let prof = crhf_platform::motion::Profile::load(p)?;
                    crhf_platform::motion::check_profile(
                        &prof,
                        &geom,
                        crhf_platform::motion::check::CHECK_HZ,
                    )
                    .map_err(|v| anyhow::Error::new(v).context(p.display().to_string()))?;
                    Some(prof)
                }
                None => None,
            };
            let d = crhf_devices::sim::open_stewart(
                &s.address,
                geom,
                StewartDriverConfig::default(),
                clock.clone(),
            )
            .await
            .with_context(|| format!("stewart {}", s.address))?;
            (
                Some(d),
                profile,
                Some(sim_world::camera_from_home(s.camera_height_m)),
                s.command_rate_hz,
            )
        }
        None => (None, None, None, 50.0),
    };
    let record = cfg.record.dir.as_ref().map(|d| {
        let unix = std::time::SystemTime::now()
            .duration_since(std::time::UNIX_EPOCH)
            .map(|d| d.as_secs())
            .unwrap_or(0);
        let dir = PathBuf::from(d.to_string_lossy().replace("{time}", &unix.to_string()));
        (dir, frame_recording(cfg.record.frames_every))
    });
    let meta = run_meta(
        &calib_file,
        &tag,
        format!("crhf run --config ({})", camera.address),
    );
    let status = format!("crhf run: camera {}", camera.address);
    let _ = CameraSection::from_model(&calib.camera);
    let pcfg = PipelineConfig {
        clock,
        calib,
        calib_file: Some(calib_file),
        tag,
        opts: cfg.estimator,
        mavlink: cfg.mavlink.clone(),
        profile,
        command_rate_hz: rate,
        camera_from_home: mount,
        record,
        meta,
        duration_s: duration.or(cfg.duration_s),
        end_with_profile,
        status_interval_s: cfg.status.interval_s,
        on_status: None,
        gate: cfg.gate,
        live_view: cfg.foxglove.as_ref().map(|f| f.listen.clone()),
        tof_latency: cfg.tof_latency,
    };
    // Under systemd (Type=notify): READY=1 now, WATCHDOG=1 from the camera watch's health.
    let _notify = notify::NotifySession::from_env(&status);
    pipeline::run(
        Devices {
            frames,
            tof,
            stewart,
        },
        pcfg,
        stop,
    )
    .await
}
