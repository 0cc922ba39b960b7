//! The mocked bench: PTY ToF sensors and a PTY Stewart controller driven by the real drivers,
//! the renderer drawing the deck where the Stewart mock's legs put it, MAVLink to a loopback UDP
//! peer, all assembled around the daemon's pipeline. `crhf sim`, `crhf validate` on a `[sim]`
//! bench, the guided live calibration, the fault matrix and the soak fly it.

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
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::Arc;
use std::time::{Duration, Instant};

/// The built-in dynamic-deck profile (profiles/dynamic-deck.toml).
pub const BUILTIN_PROFILE: &str = include_str!("../../../profiles/dynamic-deck.toml");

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

/// How the loopback peer judges each LANDING_TARGET, independently of the daemon: its own clock
/// (the run's epoch), the simulator's truth, its own decoding of the MAVLink 2 bytes.
#[derive(Clone)]
pub struct PeerCheck {
    /// The run clock's epoch (`time_usec` is on this clock: the peer answers no TIMESYNC).
    pub epoch: Instant,
    /// A target older than this on arrival (s) counts as stale.
    pub max_age_s: f64,
    /// The world whose truth (tag in the camera frame, from the Stewart mock's legs) judges it.
    pub world: Arc<SimWorld>,
    /// `distance` further than this from |truth| at `time_usec` (m) counts as invalid.
    pub tolerance_m: f64,
}

/// One LANDING_TARGET as the peer received it.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PeerTarget {
    /// Arrival on the run clock (s).
    pub t_recv_s: f64,
    /// `time_usec` in seconds, mapped to the world's clock through our last TIMESYNC request.
    pub t_capture_s: f64,
    /// Stale on arrival (older than `max_age_s`), or time_usec in the future.
    pub stale: bool,
    /// Non-finite fields, `position_valid` not set, or the position or `distance` far from truth.
    pub invalid: bool,
    /// Arrival − capture on the peer's reading of our clock (s).
    pub age_s: f64,
    /// |x y z − truth| (m).
    pub error_m: f64,
}

/// A loopback MAVLink peer: counts LANDING_TARGET (id 149) MAVLink 2 frames arriving on UDP and,
/// given a [`PeerCheck`], judges each one.
pub struct LoopbackPeer {
    port: u16,
    landing_targets: Arc<AtomicU64>,
    received: Arc<std::sync::Mutex<Vec<PeerTarget>>>,
    stop: Arc<std::sync::atomic::AtomicBool>,
}

/// LANDING_TARGET's payload, MAVLink 2 trailing zeros restored: time_usec u64, angle_x, angle_y,
/// distance, size_x, size_y f32, target_num, frame u8, then the extensions x, y, z, q[4] f32,
/// type, position_valid u8.
const LANDING_TARGET_LEN: usize = 60;

fn f32_at(p: &[u8], i: usize) -> f32 {
    f32::from_le_bytes([p[i], p[i + 1], p[i + 2], p[i + 3]])
}

/// Our clock minus the peer's (s), as the last TIMESYNC request of ours said (`ts1` = our clock, in
/// ns): what an autopilot maps `time_usec` through. Zero until one arrives (same epoch).
fn timesync_offset(payload: &[u8], t_recv_s: f64) -> Option<f64> {
    let mut p = [0u8; 16];
    let n = payload.len().min(16);
    p[..n].copy_from_slice(&payload[..n]);
    let tc1 = i64::from_le_bytes(p[..8].try_into().ok()?);
    let ts1 = i64::from_le_bytes(p[8..16].try_into().ok()?);
    (tc1 == 0 && ts1 > 0).then_some(ts1 as f64 * 1e-9 - t_recv_s)
}

fn judge(payload: &[u8], check: &PeerCheck, ours_minus_peer_s: f64) -> PeerTarget {
    let mut p = [0u8; LANDING_TARGET_LEN];
    let n = payload.len().min(LANDING_TARGET_LEN);
    p[..n].copy_from_slice(&payload[..n]);
    let t_recv_s = check.epoch.elapsed().as_secs_f64();
    let mut t = [0u8; 8];
    t.copy_from_slice(&p[..8]);
    let t_capture_s = u64::from_le_bytes(t) as f64 * 1e-6;
    let floats: Vec<f32> = [8, 12, 16, 20, 24, 30, 34, 38, 42, 46, 50, 54]
        .iter()
        .map(|&i| f32_at(&p, i))
        .collect();
    let distance = f32_at(&p, 16) as f64;
    let age = t_recv_s + ours_minus_peer_s - t_capture_s;
    let stale = !(age >= -1e-3 && age <= check.max_age_s);
    // Truth at the capture time on the world's clock, in body axes as the ardupilot profile sends.
    let t_world = t_capture_s - ours_minus_peer_s;
    let truth = check.world.world.truth(t_world).translation.vector;
    let want = crhf_bridge::frames::Mount::default().body_from_camera * truth;
    let got = nalgebra::Vector3::new(
        f32_at(&p, 30) as f64,
        f32_at(&p, 34) as f64,
        f32_at(&p, 38) as f64,
    );
    let error_m = (got - want).norm();
    let invalid = floats.iter().any(|v| !v.is_finite())
        || p[59] != 1
        || (distance - truth.norm()).abs() > check.tolerance_m
        || error_m.is_nan()
        || error_m > check.tolerance_m;
    PeerTarget {
        t_recv_s,
        t_capture_s: t_world,
        age_s: age,
        error_m,
        stale,
        invalid,
    }
}

impl LoopbackPeer {
    /// Listen on a free UDP port of 127.0.0.1.
    pub fn start(check: Option<PeerCheck>) -> anyhow::Result<Self> {
        let sock = std::net::UdpSocket::bind("127.0.0.1:0").context("binding the loopback peer")?;
        sock.set_read_timeout(Some(Duration::from_millis(100)))?;
        let port = sock.local_addr()?.port();
        let landing_targets = Arc::new(AtomicU64::new(0));
        let received = Arc::new(std::sync::Mutex::new(Vec::new()));
        let stop = Arc::new(std::sync::atomic::AtomicBool::new(false));
        let (n, s, rx) = (landing_targets.clone(), stop.clone(), received.clone());
        std::thread::Builder::new()
            .name("mavlink-peer".into())
            .spawn(move || {
                let mut buf = [0u8; 2048];
                let mut ours_minus_peer = 0.0;
                while !s.load(Ordering::SeqCst) {
                    let Ok(len) = sock.recv(&mut buf) else {
                        continue;
                    };
                    let mut i = 0;
                    // A datagram may carry several frames: walk them by their length byte.
                    while i + 10 <= len {
                        if buf[i] != 0xFD {
                            i += 1;
                            continue;
                        }
                        let plen = buf[i + 1] as usize;
                        let signed = buf[i + 2] & 1 != 0;
                        let msgid = buf[i + 7] as u32
                            | (buf[i + 8] as u32) << 8
                            | (buf[i + 9] as u32) << 16;
                        let end = (i + 10 + plen).min(len);
                        if let (111, Some(c)) = (msgid, &check) {
                            let t = c.epoch.elapsed().as_secs_f64();
                            if let Some(o) = timesync_offset(&buf[i + 10..end], t) {
                                ours_minus_peer = o;
                            }
                        }
                        if msgid == 149 {
                            n.fetch_add(1, Ordering::Relaxed);
                            if let Some(c) = &check {
                                let t = judge(&buf[i + 10..end], c, ours_minus_peer);
                                rx.lock().unwrap_or_else(|p| p.into_inner()).push(t);
                            }
                        }
                        i += 12 + plen + if signed { 13 } else { 0 };
                    }
                }
            })?;
        Ok(LoopbackPeer {
            port,
            landing_targets,
            received,
            stop,
        })
    }

    /// The UDP port it listens on.
    pub fn port(&self) -> u16 {
        self.port
    }

    /// LANDING_TARGETs received so far.
    pub fn landing_targets(&self) -> u64 {
        self.landing_targets.load(Ordering::Relaxed)
    }

    /// Every judged LANDING_TARGET so far (empty without a [`PeerCheck`]).
    pub fn received(&self) -> Vec<PeerTarget> {
        self.received
            .lock()
            .unwrap_or_else(|p| p.into_inner())
            .clone()
    }
}

impl Drop for LoopbackPeer {
    fn drop(&mut self) {
        self.stop.store(true, Ordering::SeqCst);
    }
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

/// The run.toml `[rig]` of a pad-floor world: each sensor's mount and its pad's colour.
pub fn pad_rig_section(
    world: &World,
    pads: &crhf_hw_mocks::world::PadConfig,
) -> crhf_runs::rundir::RigSection {
    crhf_runs::rundir::RigSection {
        sensors: world
            .rig()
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
/// over the four pads, the PTY ToF mocks ranging the same floor (SPEC §1 step 2).
pub async fn record_tof_calibration_live(
    args: &MockBenchArgs,
    cal_dir: &Path,
    rise: RisingCamera,
) -> anyhow::Result<DaemonReport> {
    let epoch = Instant::now();
    let clock: SharedClock = Arc::new(MonotonicClock::since(epoch));
    let wcfg = args.scene.world_config()?;
    let pads = crhf_hw_mocks::world::PadConfig::default();
    let world = World::tof_calibration(&wcfg, &pads, rise).context("building the pad floor")?;
    let rig = pad_rig_section(&world, &pads);
    let camera = *world.camera();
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
    };
    pipeline::run(
        Devices {
            frames: Box::new(frames),
            tof,
            stewart: None,
        },
        pcfg,
        crate::stop_on_signals(),
    )
    .await
}

/// Dry-run a profile against the platform's workspace (SPEC §4: before the platform moves).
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
    let tof_links = faults.tof_links;
    let stewart = crhf_devices::probe::load_platform(None)?;
    let profile = load_profile(args.profile.as_deref())?;
    if !faults.profile_checked {
        check_profile(&profile, &stewart)?;
    }
    let duration = args.duration.unwrap_or(profile.duration() + 2.0);
    let calib_file = CalibFile::load(calib_path)?;
    let calib = calib_file.calibration();
    let tag_cfg = TagConfig::default();
    let tag = tag_cfg.spec.clone();

    // One epoch for the host clock and every mock: world time = run time.
    let epoch = Instant::now();
    let base: SharedClock = Arc::new(MonotonicClock::since(epoch));
    let steppable = faults
        .camera_and_clock
        .then(|| Arc::new(MockClock::following(base.clone())));
    let clock: SharedClock = match &steppable {
        Some(c) => c.clone(),
        None => base,
    };
    let mount = camera_from_home(args.height);
    let track = Arc::new(PlatformTrack::default());
    let wcfg = args.scene.world_config()?;
    let world = World::flight(
        &wcfg,
        &tag_cfg,
        Box::new(TrackedDeck {
            track: track.clone(),
            camera_from_home: mount,
        }),
    )
    .context("building the simulated world")?;
    let sim = Arc::new(SimWorld { world, track });
    let mock_world: Arc<dyn MockWorld> =
        Arc::new(FkWorld::new(SimWorldRef(sim.clone()), stewart.clone()));

    // Stewart controller mock on a PTY, the real driver on the other end.
    let smock = StewartMock::spawn(
        stewart_mock_config(&stewart),
        mock_world.clone(),
        MonotonicClock::since(epoch),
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
        clock.clone(),
    )
    .await?;

    // Four Benewake sensors in mm on PTYs.
    let (tof_mocks, tof) =
        tof_bench(args, calib.rig.len(), &mock_world, epoch, &clock, tof_links).await?;

    // SPEC §9: nothing older than two frame periods goes on the wire.
    let max_age_s = 2.0 / args.scene.rate;
    let autopilot = match faults.autopilot {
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
    let peer = if args.mavlink.is_none() && autopilot.is_none() {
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
    let address = match (&args.mavlink, &peer, &autopilot) {
        (Some(a), _, _) => a.clone(),
        (None, _, Some(ap)) => ap.address(),
        (None, Some(p), None) => format!("udpout:127.0.0.1:{}", p.port),
        (None, None, None) => unreachable!("a peer is started when no address is given"),
    };
    let mut mav = crate::target_stream::MavlinkConfig::default();
    mav.profile = args
        .autopilot
        .parse()
        .map_err(|e| anyhow::anyhow!("--autopilot: {e}"))?;
    mav.address = Some(address);
    mav.max_age_s = max_age_s;

    let synthetic = SyntheticSource::new(sim.clone(), clock.clone(), args.scene.rate);
    let (frames, camera_faults): (Box<dyn crhf_devices::FrameSource>, _) =
        if faults.camera_and_clock {
            let (f, h) = FaultyFrames::new(synthetic, clock.clone());
            let f = f.with_tag_region(tag_region_from_world(sim.clone(), tag.size_m, 1.3));
            (Box::new(f), Some(h))
        } else {
            (Box::new(synthetic), None)
        };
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
        clock: clock.clone(),
        calib,
        calib_file: Some(calib_file),
        tag,
        opts: crhf_estimator::frame::EstimatorOptions::default(),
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
    };
    Ok(LiveBench {
        devices: Devices {
            frames,
            tof,
            stewart: Some(driver),
        },
        cfg,
        tof_mocks,
        stewart_mock: smock,
        peer,
        world: sim,
        stewart,
        epoch,
        duration_s: duration,
        camera_faults,
        clock: steppable,
        autopilot,
    })
}

/// Fly the live mocked bench: returns the daemon's report and the peer's LANDING_TARGET count.
pub async fn fly_live(
    args: &MockBenchArgs,
    calib_path: &Path,
    flight_dir: &Path,
) -> anyhow::Result<(DaemonReport, Option<u64>)> {
    fly_live_with(
        args,
        calib_path,
        flight_dir,
        crhf_estimator::frame::EstimatorOptions::default(),
    )
    .await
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
        stewart_mock: smock,
        peer,
        epoch,
        duration_s: duration,
        ..
    } = live_bench(args, calib_path, Some(flight_dir), LiveFaults::default()).await?;
    let clock: SharedClock = Arc::new(MonotonicClock::since(epoch));
    let pb = crhf_runs::progress::bar((duration * 10.0).round() as u64, "flying");
    let pb2 = pb.clone();
    let t0 = clock.now_s();
    let clock2 = clock.clone();
    cfg.on_status = Some(Box::new(move |l: &str| {
        pb2.set_position(((clock2.now_s() - t0) * 10.0).max(0.0) as u64);
        pb2.suspend(|| eprintln!("{l}"));
    }));
    cfg.opts = opts;
    let pcfg = cfg;

    // Fault drills.
    let tof_mocks = Arc::new(tof_mocks);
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
    let smock = Arc::new(smock);
    if let Some(at) = args.kill_stewart {
        let m = smock.clone();
        drills.push(tokio::spawn(async move {
            tokio::time::sleep(Duration::from_secs_f64(at)).await;
            tracing::warn!("fault drill: pulling the Stewart controller's cable");
            m.inject(StewartFault::Disconnect);
        }));
    }

    let stop = crate::stop_on_signals();
    let report = pipeline::run(devices, pcfg, stop).await;
    pb.finish_and_clear();
    for d in drills {
        d.abort();
    }
    let report = report?;
    // Let the last datagrams land before reading the peer's count.
    tokio::time::sleep(Duration::from_millis(200)).await;
    let received = peer.as_ref().map(LoopbackPeer::landing_targets);
    Ok((report, received))
}
