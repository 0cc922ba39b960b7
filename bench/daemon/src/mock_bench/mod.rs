//! The mocked bench: PTY ToF sensors and a PTY Stewart controller driven by the real drivers,
//! the renderer drawing the deck where the Stewart mock's legs put it, MAVLink to a loopback UDP
//! peer, all assembled around the daemon's pipeline. `crhf sim`, `crhf validate` on a `[sim]`
//! bench, the guided live calibration, the fault matrix and the soak fly it.

mod peer;

pub use peer::{LoopbackPeer, PeerCheck, PeerTarget};

use crate::fault_sources::{tag_region_from_world, CameraFaults, FaultyFrames};
use crate::pipeline::{self, DaemonReport, Devices, PipelineConfig};
use crate::recorder::FrameRecording;
use crate::sim_world::{camera_from_home, PlatformTrack, SimWorld, SimWorldRef, TrackedDeck};
use crate::sources::SyntheticSource;
use anyhow::Context;
use crhf_bridge::address::Address;
use crhf_clock::{MockClock, MonotonicClock, SharedClock};
use crhf_devices::sim::{stewart_mock_config, FkWorld};
use crhf_devices::{
    RangeSource, StewartDriver, StewartDriverConfig, TofConfig, TofDriver, TofProtocol,
};
use crhf_hw_mocks::autopilot_mock::{AutopilotKind, AutopilotMock, AutopilotMockConfig};
use crhf_hw_mocks::device_state::MockWorld;
use crhf_hw_mocks::stewart_mock::{StewartFault, StewartMock};
use crhf_hw_mocks::tof_mock::{TofFault, TofMock, TofMockConfig, TofWire};
use crhf_hw_mocks::world::{RisingCamera, TagConfig, World};
use crhf_platform::motion::Profile;
use crhf_runs::calib::CalibFile;
use crhf_runs::synth::SceneArgs;
use std::path::{Path, PathBuf};

use std::sync::Arc;
use std::time::{Duration, Instant};

/// The built-in dynamic-deck profile (profiles/dynamic-deck.toml).
pub const BUILTIN_PROFILE: &str = include_str!("../../../../profiles/dynamic-deck.toml");

/// Duration of the live ToF-calibration rise (0.3 → 2.0 m), seconds.
pub const LIVE_RISE_S: f64 = 10.0;

/// The mocked bench's options (`crhf sim`, validate, the fault matrix and the soak fly it).
#[derive(clap::Args, Debug, Clone)]
pub struct MockBenchArgs {
    /// Motion profile to fly (TOML); default: the built-in dynamic deck (profiles/dynamic-deck.toml).
    #[arg(long)]
    pub profile: Option<PathBuf>,
    /// Flight duration (s); default: the profile's length (live) or 120 s (`--offline`).
    #[arg(long)]
    pub duration: Option<f64>,
    /// Camera height above the platform's home top plate (m).
    #[arg(long, default_value_t = 1.2)]
    pub height: f64,
    /// Stream LANDING_TARGET here instead of the built-in loopback peer (udpout:HOST:PORT …).
    #[arg(long)]
    pub mavlink: Option<String>,
    /// Autopilot profile for MAVLink: ardupilot, px4 or px4-vte.
    #[arg(long, default_value = "ardupilot")]
    pub autopilot: String,
    /// Run on the wall clock. The live bench always does (its mocks are paced serial lines);
    /// the flag is accepted for scripts and documents the fact.
    #[arg(long)]
    pub realtime: bool,
    /// Save every n-th frame image of the flight (1 = all: the recording replays bit for bit; 0 = none).
    #[arg(long, default_value_t = 1)]
    pub frames_every: u64,
    /// Fault drill: pull ToF sensor S's cable at T seconds into the flight (`S@T`, repeatable).
    #[arg(long, value_parser = parse_at)]
    pub kill_tof: Vec<(u8, f64)>,
    /// Fault drill: pull the Stewart controller's cable at T seconds into the flight.
    #[arg(long)]
    pub kill_stewart: Option<f64>,
    /// Seconds between status lines (0 = none).
    #[arg(long, default_value_t = 2.0)]
    pub status_every: f64,
    /// Scene and sensor options (noise, blur, ToF model, seed).
    #[command(flatten)]
    pub scene: SceneArgs,
    /// How late the PTY ToF mocks stamp their readings (0: the bench's, 20 ± 2 ms on the
    /// realistic one).
    #[command(flatten)]
    pub timing: crhf_runs::synth::TofTimingArgs,
    /// Serve the flight live over the Foxglove WebSocket protocol on HOST:PORT.
    #[arg(long, value_name = "HOST:PORT")]
    pub foxglove: Option<String>,
    /// How the flight's frames are searched: `roi` (a window around the tracked tag at full
    /// resolution, the whole frame to acquire; the live default, the same corners as a
    /// decimation-1 full search) or `full` (every frame whole).
    #[arg(long, default_value = "roi")]
    pub detector: crhf_estimator::roi::DetectorMode,
}

impl MockBenchArgs {
    /// The defaults of `crhf sim` flying `scene` for `duration_s` seconds: the built-in profile,
    /// camera 1.2 m above home, the loopback MAVLink peer (ArduPilot profile), every frame
    /// recorded, no fault drill, no status lines, no live view.
    pub fn flight(scene: SceneArgs, duration_s: f64) -> Self {
        MockBenchArgs {
            profile: None,
            duration: Some(duration_s),
            height: 1.2,
            mavlink: None,
            autopilot: "ardupilot".into(),
            realtime: true,
            frames_every: 1,
            kill_tof: vec![],
            kill_stewart: None,
            status_every: 0.0,
            scene,
            timing: crhf_runs::synth::TofTimingArgs::default(),
            foxglove: None,
            detector: crhf_estimator::roi::DetectorMode::Roi,
        }
    }

    /// The estimator options the live flight runs with by default (the detector mode set).
    pub fn estimator_options(&self) -> crhf_estimator::frame::EstimatorOptions {
        let mut opts = crhf_estimator::frame::EstimatorOptions::default();
        opts.detector.mode = self.detector;
        // The beam angle as the sensors' datasheet gives it (a user who read it).
        opts.tof_footprint_deg = self.scene.footprint_deg();
        opts
    }
}

fn parse_at(s: &str) -> Result<(u8, f64), String> {
    let (a, b) = s.split_once('@').ok_or("expected S@T, e.g. 2@3.5")?;
    let sensor: u8 = a
        .parse()
        .map_err(|_| format!("{a:?} is not a sensor number"))?;
    if !(1..=4).contains(&sensor) {
        return Err(format!("sensor {sensor} is not 1..=4"));
    }
    let t: f64 = b
        .parse()
        .map_err(|_| format!("{b:?} is not a time in seconds"))?;
    Ok((sensor, t))
}

/// Four Benewake ToF mocks (mm output) on PTYs reading `world`, each with the real driver on the
/// other end.
/// With `links`, each sensor is opened at the stable path `links/tofN` (so it can be replugged).
pub async fn tof_bench(
    args: &MockBenchArgs,
    n: usize,
    world: &Arc<dyn MockWorld>,
    epoch: Instant,
    clock: &SharedClock,
    links: Option<&Path>,
) -> anyhow::Result<(Vec<TofMock>, Vec<(u8, Box<dyn RangeSource>)>)> {
    let mut mocks = Vec::new();
    let mut tof: Vec<(u8, Box<dyn RangeSource>)> = Vec::new();
    for s in 1..=n.min(4) as u8 {
        let mut m = TofMockConfig::benewake(s);
        m.wire = TofWire::Benewake {
            mm: true,
            strength: 800,
            max_range_m: 12.0,
        };
        m.rate_hz = args.scene.tof_rate;
        m.noise_sigma_m = args.scene.tof_sigma_mm / 1000.0;
        m.dropout_prob = args.scene.tof_dropout;
        m.outlier_prob = args.scene.tof_outlier;
        m.seed = args.scene.seed.wrapping_mul(31).wrapping_add(s as u64);
        let link = links.map(|d| d.join(format!("tof{s}")));
        let mock = TofMock::spawn_at(m, world.clone(), MonotonicClock::since(epoch), link)
            .with_context(|| format!("starting ToF mock {s}"))?;
        let mut tc = TofConfig::new(s, TofProtocol::Benewake);
        tc.unit = crhf_devices::benewake::DistanceUnit::Mm;
        let addr = Address::Serial {
            path: mock.path().to_string(),
            baud: 115_200,
        };
        let d = TofDriver::open(&addr, tc, clock.clone()).await?;
        tof.push((s, Box::new(d)));
        mocks.push(mock);
    }
    Ok((mocks, tof))
}

/// The run.toml `[rig]` of a pad floor: each sensor's mount as drawn (`drawn`, not as the
/// simulator may have bent it) and its pad's colour.
pub fn pad_rig_section(
    drawn: &[crhf_hw_mocks::range_model::SensorMount],
    pads: &crhf_hw_mocks::world::PadConfig,
) -> crhf_runs::rundir::RigSection {
    crhf_runs::rundir::RigSection {
        sensors: drawn
            .iter()
            .zip(&pads.colours)
            .map(|(m, c)| {
                let default_dir = m.dir[0] == 0.0 && m.dir[1] == 0.0 && m.dir[2] > 0.0;
                crhf_runs::rundir::SensorSpec {
                    x: m.pos[0],
                    y: m.pos[1],
                    z: (m.pos[2] != 0.0).then_some(m.pos[2]),
                    dir: (!default_dir).then_some(crhf_runs::rundir::DirSpec::Array(m.dir)),
                    color: Some(c.clone()),
                }
            })
            .collect(),
    }
}

/// Record the ToF calibration run live through the same devices: the synthetic camera rising
/// over the four pads, the PTY ToF mocks ranging the same floor (docs/fusion.md step 2).
pub async fn record_tof_calibration_live(
    args: &MockBenchArgs,
    cal_dir: &Path,
    rise: RisingCamera,
) -> anyhow::Result<DaemonReport> {
    let epoch = Instant::now();
    let clock: SharedClock = Arc::new(MonotonicClock::since(epoch));
    let wcfg = live_world_config(args)?;
    let pads = crhf_hw_mocks::world::PadConfig::default();
    let world = World::tof_calibration(&wcfg, &pads, rise).context("building the pad floor")?;
    let rig = pad_rig_section(&args.scene.drawn_rig(), &pads);
    let camera = args.scene.nominal_camera()?;
    let tag_cfg = TagConfig::default();
    let meta = crhf_runs::rundir::RunToml {
        camera: crhf_runs::rundir::CameraSection::from_model(&camera),
        tag: Some(tag_cfg.spec.clone()),
        rig: Some(rig.clone()),
        run: crhf_runs::rundir::RunSection {
            kind: crhf_runs::rundir::RunKind::TofCalibration,
            chessboard: None,
            description: Some(format!(
                "crhf sim: live ToF calibration, camera rising {:.2}→{:.2} m over {:.2} s through the PTY ToF mocks, seed {}",
                rise.start_m, rise.end_m, rise.duration_s, args.scene.seed
            )),
        },
        chessboard: None,
    };
    let calib = crhf_estimator::frame::Calibration {
        camera,
        rig: crhf_runs::calib::rig_sensors(&rig),
        tables: vec![None; rig.sensors.len()],
    };
    let n = rig.sensors.len();
    let sim = Arc::new(SimWorld {
        world,
        track: Arc::new(PlatformTrack::default()),
        tof_lag_s: tof_lag_s(args)?,
        camera_stamp_error_s: args.scene.camera_stamp_error_s(),
    });
    let mock_world: Arc<dyn MockWorld> = Arc::new(FkWorld::new(
        SimWorldRef(sim.clone()),
        crhf_devices::probe::load_platform(None)?,
    ));
    let (_mocks, tof) = tof_bench(args, n, &mock_world, epoch, &clock, None).await?;
    let frames = SyntheticSource::new(sim, clock.clone(), args.scene.rate);
    let pcfg = PipelineConfig {
        clock,
        calib,
        calib_file: None,
        tag: tag_cfg.spec,
        opts: crhf_estimator::frame::EstimatorOptions::default(),
        mavlink: None,
        profile: None,
        command_rate_hz: 50.0,
        camera_from_home: None,
        record: Some((cal_dir.to_path_buf(), FrameRecording::All)),
        meta,
        duration_s: Some(rise.duration_s + 0.1),
        end_with_profile: false,
        status_interval_s: 0.0,
        on_status: None,
        gate: Default::default(),
        live_view: None,
        // A calibration run has no tag to estimate it from.
        tof_latency: crate::pipeline::TofLatencyMode::Log,
    };
    pipeline::run(
        Devices {
            frames: Box::new(frames),
            tof,
            stewart: None::<StewartDriver>,
        },
        pcfg,
        crate::stop_on_signals(),
    )
    .await
}

/// Dry-run a profile against the platform's workspace (docs/architecture.md: before the platform moves).
pub fn check_profile(
    profile: &Profile,
    stewart: &crhf_platform::stewart::Stewart,
) -> anyhow::Result<()> {
    crhf_platform::motion::check_profile(profile, stewart, crhf_platform::motion::check::CHECK_HZ)
        .map_err(|v| anyhow::Error::new(v).context(format!("profile {:?}", profile.name())))?;
    Ok(())
}

/// The profile `crhf sim` flies.
pub fn load_profile(path: Option<&Path>) -> anyhow::Result<Profile> {
    Ok(match path {
        Some(p) => Profile::load(p)?,
        None => Profile::from_toml(
            BUILTIN_PROFILE,
            Path::new("profiles"),
            "built-in dynamic-deck",
        )?,
    })
}

/// The live mocked bench, assembled and not yet running: hand `devices` and `cfg` to
/// [`pipeline::run`]; the mocks, the peer and the world stay here for fault injection and checks.
pub struct LiveBench {
    /// The devices (real drivers on the mocks' PTYs).
    pub devices: Devices,
    /// The pipeline configuration (recording off unless a flight directory was given).
    pub cfg: PipelineConfig,
    /// The four ToF mocks, sensor 1 first.
    pub tof_mocks: Vec<TofMock>,
    /// The Stewart controller mock.
    pub stewart_mock: StewartMock,
    /// The loopback MAVLink peer (`None` with `--mavlink`).
    pub peer: Option<LoopbackPeer>,
    /// The one world the mocks share.
    pub world: Arc<SimWorld>,
    /// The platform geometry.
    pub stewart: crhf_platform::stewart::Stewart,
    /// Epoch of the run clock and every mock clock.
    pub epoch: Instant,
    /// Flight duration (s).
    pub duration_s: f64,
    /// The camera's fault handle (when assembled with `faults`).
    pub camera_faults: Option<CameraFaults>,
    /// The steppable run clock every device and the pipeline read (when assembled with `faults`).
    pub clock: Option<Arc<MockClock>>,
    /// The mock autopilot the feed goes to instead of the loopback peer (when asked for).
    pub autopilot: Option<AutopilotMock>,
}

/// What [`live_bench`] adds for fault injection.
#[derive(Debug, Clone, Default)]
pub struct LiveFaults<'a> {
    /// Open each ToF sensor at the stable path `DIR/tofN` (so it can be replugged).
    pub tof_links: Option<&'a Path>,
    /// Wrap the camera in [`FaultyFrames`] (tag occlusion placed from the world's truth) and run
    /// every device on a [`MockClock`] that follows the run clock and can be stepped.
    pub camera_and_clock: bool,
    /// Stream to a mock autopilot of this kind (heartbeats, attitude, TIMESYNC; judging every
    /// target on its own clock against truth) instead of the loopback peer.
    pub autopilot: Option<AutopilotKind>,
    /// The caller has already dry-run the profile against the workspace (seconds of IK in a debug
    /// build, the same for every row of a matrix): do not repeat it.
    pub profile_checked: bool,
}

/// Assemble the live mocked bench of `crhf sim` (and `crhf bench faults`): world, Stewart mock and
/// driver, four PTY ToF mocks and drivers (at stable paths under `tof_links` if given), synthetic
/// camera, a judging loopback peer, and the pipeline configuration.
pub async fn live_bench(
    args: &MockBenchArgs,
    calib_path: &Path,
    flight_dir: Option<&Path>,
    faults: LiveFaults<'_>,
) -> anyhow::Result<LiveBench> {
    let stewart = crhf_devices::probe::load_platform(None)?;
    let profile = load_profile(args.profile.as_deref())?;
    if !faults.profile_checked {
        check_profile(&profile, &stewart)?;
    }
    let duration = args.duration.unwrap_or(profile.duration() + 2.0);
    let calib_file = CalibFile::load(calib_path)?;
    let tag_cfg = args.scene.tag_config();
    let tag = tag_cfg.spec.clone();
    let clocks = BenchClocks::new(faults.camera_and_clock);
    let mount = camera_from_home(args.height);
    let (sim, mock_world) = flight_world(args, &tag_cfg, mount, &stewart)?;
    let (stewart_mock, driver) = stewart_bench(&stewart, &mock_world, &clocks).await?;
    let (tof_mocks, tof) = tof_bench(
        args,
        calib_file.calibration().rig.len(),
        &mock_world,
        clocks.epoch,
        &clocks.run,
        faults.tof_links,
    )
    .await?;
    // Nothing older than two frame periods goes on the wire (docs/daemon.md, soak).
    let max_age_s = 2.0 / args.scene.rate;
    let peers = mavlink_peer(args, faults.autopilot, &sim, clocks.epoch, max_age_s)?;
    let mav = mavlink_config(args, &peers, max_age_s)?;
    let (frames, camera_faults) =
        camera(args, &sim, &clocks.run, tag.size_m, faults.camera_and_clock);
    let meta = crate::run_meta(
        &calib_file,
        &tag,
        format!(
            "crhf sim: live mocked bench, profile {:?}, camera {} m above home, seed {}",
            profile.name(),
            args.height,
            args.scene.seed
        ),
    );
    let cfg = PipelineConfig {
        clock: clocks.run.clone(),
        calib: calib_file.calibration(),
        calib_file: Some(calib_file),
        tag,
        opts: args.estimator_options(),
        mavlink: Some(mav),
        profile: Some(profile),
        command_rate_hz: 50.0,
        camera_from_home: Some(mount),
        record: flight_dir.map(|d| (d.to_path_buf(), crate::frame_recording(args.frames_every))),
        meta,
        duration_s: Some(duration),
        // With an explicit --duration the run lasts that long (profile flown, then home held).
        end_with_profile: args.duration.is_none(),
        status_interval_s: args.status_every,
        on_status: None,
        gate: Default::default(),
        live_view: args.foxglove.clone(),
        // The realistic bench's ToF mocks answer late: the daemon estimates and applies it.
        tof_latency: if args.scene.realistic() {
            crate::pipeline::TofLatencyMode::Apply
        } else {
            crate::pipeline::TofLatencyMode::Log
        },
    };
    Ok(LiveBench {
        devices: Devices {
            frames,
            tof,
            stewart: Some(driver),
        },
        cfg,
        tof_mocks,
        stewart_mock,
        peer: peers.loopback,
        world: sim,
        stewart,
        epoch: clocks.epoch,
        duration_s: duration,
        camera_faults,
        clock: clocks.steppable,
        autopilot: peers.autopilot,
    })
}

/// The live bench's clocks: one epoch for the host clock and every mock (world time = run time),
/// and the run clock the devices and the pipeline read (steppable when faults are injected).
struct BenchClocks {
    epoch: Instant,
    run: SharedClock,
    steppable: Option<Arc<MockClock>>,
}

impl BenchClocks {
    fn new(steppable: bool) -> Self {
        let epoch = Instant::now();
        let base: SharedClock = Arc::new(MonotonicClock::since(epoch));
        let steppable = steppable.then(|| Arc::new(MockClock::following(base.clone())));
        let run: SharedClock = match &steppable {
            Some(c) => c.clone(),
            None => base,
        };
        BenchClocks {
            epoch,
            run,
            steppable,
        }
    }
}

/// The simulated flight: the deck where the Stewart mock's legs put it, under the camera `mount`
/// above home; and the same world as the serial mocks see it (forward kinematics of the legs).
/// The scene's world for the live bench: as `crhf synth` renders it, but each frame on every
/// core (the live camera renders one frame at a time, against the clock; `crhf synth` renders
/// whole frames in parallel instead).
fn live_world_config(args: &MockBenchArgs) -> anyhow::Result<crhf_hw_mocks::world::WorldConfig> {
    let mut wcfg = args.scene.world_config()?;
    wcfg.render.threads = crhf_runs::replay::default_threads().clamp(1, 8);
    Ok(wcfg)
}

fn flight_world(
    args: &MockBenchArgs,
    tag_cfg: &TagConfig,
    mount: crhf_estimator::Pose,
    stewart: &crhf_platform::stewart::Stewart,
) -> anyhow::Result<(Arc<SimWorld>, Arc<dyn MockWorld>)> {
    let track = Arc::new(PlatformTrack::default());
    let wcfg = live_world_config(args)?;
    let world = World::flight(
        &wcfg,
        tag_cfg,
        Box::new(TrackedDeck {
            track: track.clone(),
            camera_from_home: mount,
        }),
    )
    .context("building the simulated world")?;
    let sim = Arc::new(SimWorld {
        world,
        track,
        tof_lag_s: tof_lag_s(args)?,
        camera_stamp_error_s: args.scene.camera_stamp_error_s(),
    });
    let mock_world: Arc<dyn MockWorld> =
        Arc::new(FkWorld::new(SimWorldRef(sim.clone()), stewart.clone()));
    Ok((sim, mock_world))
}

/// The ToF mocks' latency and jitter (s): as `--tof-latency-ms` says, else the realistic
/// bench's, else none.
pub fn tof_lag_s(args: &MockBenchArgs) -> anyhow::Result<(f64, f64)> {
    args.timing.check()?;
    let t = args.scene.tof_timing(&args.timing);
    Ok((t.tof_latency_ms / 1000.0, t.tof_jitter_ms / 1000.0))
}

/// The Stewart controller mock on a PTY, with the real driver on the other end.
async fn stewart_bench(
    stewart: &crhf_platform::stewart::Stewart,
    mock_world: &Arc<dyn MockWorld>,
    clocks: &BenchClocks,
) -> anyhow::Result<(StewartMock, StewartDriver)> {
    let smock = StewartMock::spawn(
        stewart_mock_config(stewart),
        mock_world.clone(),
        MonotonicClock::since(clocks.epoch),
    )
    .context("starting the Stewart mock")?;
    let saddr = Address::Serial {
        path: smock.path().to_string(),
        baud: 115_200,
    };
    let driver = StewartDriver::open(
        &saddr,
        stewart.clone(),
        StewartDriverConfig::default(),
        clocks.run.clone(),
    )
    .await?;
    Ok((smock, driver))
}

/// Who the feed goes to: the `--mavlink` address, a mock autopilot, or the judging loopback peer.
struct Peers {
    autopilot: Option<AutopilotMock>,
    loopback: Option<LoopbackPeer>,
    address: Address,
}

/// Start the mock autopilot (when asked for) or, without `--mavlink`, the judging loopback peer.
fn mavlink_peer(
    args: &MockBenchArgs,
    autopilot: Option<AutopilotKind>,
    sim: &Arc<SimWorld>,
    epoch: Instant,
    max_age_s: f64,
) -> anyhow::Result<Peers> {
    let autopilot = match autopilot {
        Some(kind) => {
            let mut c = AutopilotMockConfig::new(kind);
            c.epoch = Some(epoch);
            c.stale_age_s = max_age_s + 0.005;
            c.truth_tolerance_m = 0.02;
            // The vehicle hovers level at the origin (the default track): body FRD = local NED,
            // so both profiles' x y z are the camera → tag vector in body axes.
            let w = sim.clone();
            c.truth = Some(Arc::new(move |t_s: f64| {
                let v = crhf_bridge::frames::Mount::default().body_from_camera
                    * w.world.truth(t_s).translation.vector;
                Some([v.x, v.y, v.z])
            }));
            Some(AutopilotMock::spawn(c).context("starting the mock autopilot")?)
        }
        None => None,
    };
    let loopback = if args.mavlink.is_none() && autopilot.is_none() {
        Some(LoopbackPeer::start(Some(PeerCheck {
            epoch,
            // UDP on the loopback adds well under a millisecond.
            max_age_s: max_age_s + 0.005,
            world: sim.clone(),
            tolerance_m: 0.02,
        }))?)
    } else {
        None
    };
    let address = match (&args.mavlink, &loopback, &autopilot) {
        (Some(a), _, _) => a.parse().context("--mavlink")?,
        (None, _, Some(ap)) => ap
            .address()
            .parse()
            .context("the mock autopilot's address")?,
        (None, Some(p), None) => Address::UdpOut {
            host: "127.0.0.1".into(),
            port: p.port(),
        },
        (None, None, None) => unreachable!("a peer is started when no address is given"),
    };
    Ok(Peers {
        autopilot,
        loopback,
        address,
    })
}

/// The `[mavlink]` table of the live bench: `--autopilot`, the peer's address, `max_age_s`.
fn mavlink_config(
    args: &MockBenchArgs,
    peers: &Peers,
    max_age_s: f64,
) -> anyhow::Result<crate::target_stream::MavlinkConfig> {
    let mut mav = crate::target_stream::MavlinkConfig::default();
    mav.profile = args
        .autopilot
        .parse()
        .map_err(|e| anyhow::anyhow!("--autopilot: {e}"))?;
    mav.address = Some(peers.address.to_string());
    mav.max_age_s = max_age_s;
    Ok(mav)
}

/// The synthetic camera over the world; with `faults`, wrapped in [`FaultyFrames`] (tag
/// occlusion placed from the world's truth).
fn camera(
    args: &MockBenchArgs,
    sim: &Arc<SimWorld>,
    clock: &SharedClock,
    tag_size_m: f64,
    faults: bool,
) -> (Box<dyn crhf_devices::FrameSource>, Option<CameraFaults>) {
    let synthetic = SyntheticSource::new(sim.clone(), clock.clone(), args.scene.rate);
    if !faults {
        return (Box::new(synthetic), None);
    }
    let (f, h) = FaultyFrames::new(synthetic, clock.clone());
    let f = f.with_tag_region(tag_region_from_world(sim.clone(), tag_size_m, 1.3));
    (Box::new(f), Some(h))
}

/// Fly the live mocked bench: returns the daemon's report and the peer's LANDING_TARGET count.
pub async fn fly_live(
    args: &MockBenchArgs,
    calib_path: &Path,
    flight_dir: &Path,
) -> anyhow::Result<(DaemonReport, Option<u64>)> {
    fly_live_with(args, calib_path, flight_dir, args.estimator_options()).await
}

/// [`fly_live`] with the estimator options of a bench config (`crhf validate` on a `[sim]` bench).
pub async fn fly_live_with(
    args: &MockBenchArgs,
    calib_path: &Path,
    flight_dir: &Path,
    opts: crhf_estimator::frame::EstimatorOptions,
) -> anyhow::Result<(DaemonReport, Option<u64>)> {
    let LiveBench {
        devices,
        mut cfg,
        tof_mocks,
        stewart_mock,
        peer,
        epoch,
        duration_s,
        ..
    } = live_bench(args, calib_path, Some(flight_dir), LiveFaults::default()).await?;
    cfg.opts = opts;
    let clear_progress = show_progress(&mut cfg, epoch, duration_s);
    // The mocks live until the flight is over (dropping one closes its PTY).
    let (tof_mocks, stewart_mock) = (Arc::new(tof_mocks), Arc::new(stewart_mock));
    let drills = fault_drills(args, &tof_mocks, &stewart_mock);
    let report = pipeline::run(devices, cfg, crate::stop_on_signals()).await;
    clear_progress();
    for d in drills {
        d.abort();
    }
    let report = report?;
    // Let the last datagrams land before reading the peer's count.
    tokio::time::sleep(Duration::from_millis(200)).await;
    let received = peer.as_ref().map(LoopbackPeer::landing_targets);
    Ok((report, received))
}

/// A progress bar over the flight in tenths of a second, moved on the flight clock (also with
/// `--status-every 0`), the status lines printed above it; call what it returns to clear it.
fn show_progress(cfg: &mut PipelineConfig, epoch: Instant, duration_s: f64) -> impl FnOnce() {
    let clock: SharedClock = Arc::new(MonotonicClock::since(epoch));
    let pb = crhf_runs::progress::bar((duration_s * 10.0).round() as u64, "flying");
    let t0 = clock.now_s();
    let bar = pb.clone();
    let ticker = tokio::spawn(async move {
        let mut every = tokio::time::interval(Duration::from_millis(200));
        loop {
            every.tick().await;
            bar.set_position(((clock.now_s() - t0) * 10.0).max(0.0) as u64);
        }
    });
    let bar = pb.clone();
    cfg.on_status = Some(Box::new(move |l: &str| bar.suspend(|| eprintln!("{l}"))));
    move || {
        ticker.abort();
        pb.finish_and_clear()
    }
}

/// The `--kill-tof` and `--kill-stewart` drills: each pulls its cable at its time into the flight.
fn fault_drills(
    args: &MockBenchArgs,
    tof_mocks: &Arc<Vec<TofMock>>,
    stewart_mock: &Arc<StewartMock>,
) -> Vec<tokio::task::JoinHandle<()>> {
    let mut drills = Vec::new();
    for &(s, at) in &args.kill_tof {
        let m = tof_mocks.clone();
        drills.push(tokio::spawn(async move {
            tokio::time::sleep(Duration::from_secs_f64(at)).await;
            tracing::warn!("fault drill: pulling ToF sensor {s}'s cable");
            if let Some(mock) = m.get(s as usize - 1) {
                mock.inject(TofFault::Disconnect);
            }
        }));
    }
    if let Some(at) = args.kill_stewart {
        let m = stewart_mock.clone();
        drills.push(tokio::spawn(async move {
            tokio::time::sleep(Duration::from_secs_f64(at)).await;
            tracing::warn!("fault drill: pulling the Stewart controller's cable");
            m.inject(StewartFault::Disconnect);
        }));
    }
    drills
}
