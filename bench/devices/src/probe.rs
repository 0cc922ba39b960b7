//! `crhf probe tof|stewart ADDRESS`: check a device on the bench with the daemon's own drivers,
//! printing readings, feedback, the FK pose and the counters. No paper equations.

use crate::benewake::{CommandFrame, DistanceUnit};
use crate::sim::{open_range_sensor, open_stewart};
use crate::{RangeStatus, StewartDriverConfig, TofConfig, TofProtocol};
use anyhow::Context;
use crhf_bridge::address::Address;
use crhf_clock::{MonotonicClock, SharedClock};
use crhf_platform::stewart::{Stewart, StewartConfig};
use std::path::PathBuf;
use std::sync::Arc;
use std::time::Duration;

/// Subcommands.
#[derive(clap::Subcommand, Debug)]
pub enum ProbeCmd {
    /// Read a ToF sensor: print each reading (distance, strength, status) and the counters.
    Tof(TofArgs),
    /// Talk to a Stewart controller: ping, read feedback, show the FK pose; `--home` homes it.
    Stewart(StewartArgs),
}

/// `crhf probe tof`.
#[derive(clap::Args, Debug)]
pub struct TofArgs {
    /// Device address: `serial:/dev/ttyUSB0:115200`, or `sim:benewake?d_m=1.5`.
    pub address: String,
    /// Wire protocol of a serial sensor.
    #[arg(long, default_value = "benewake", value_parser = ["benewake", "ascii"])]
    pub protocol: String,
    /// Readings to print (NoData readings count) before stopping.
    #[arg(long, default_value_t = 20)]
    pub count: u64,
    /// Sensor number 1..=4, as the rig numbers it.
    #[arg(long, default_value_t = 1)]
    pub sensor: u8,
    /// Benewake output unit the sensor is set to.
    #[arg(long, default_value = "cm", value_parser = ["cm", "mm"])]
    pub unit: String,
    /// Benewake strength floor: weaker readings are "weak".
    #[arg(long, default_value_t = 100)]
    pub strength_floor: u16,
    /// Maximum range (m); default: 12 for Benewake, 4 for ASCII.
    #[arg(long)]
    pub max_range_m: Option<f64>,
    /// Benewake: set this frame rate (Hz) at start-up.
    #[arg(long)]
    pub frame_rate: Option<u16>,
    /// Benewake: also command the output unit (`--unit`) at start-up.
    #[arg(long)]
    pub set_unit: bool,
    /// Benewake: save the start-up settings to the sensor's flash.
    #[arg(long)]
    pub save: bool,
}

/// `crhf probe stewart`.
#[derive(clap::Args, Debug)]
pub struct StewartArgs {
    /// Device address: `serial:/dev/ttyUSB1:115200`, or `sim:stewart`.
    pub address: String,
    /// Platform geometry (TOML); default: the built-in bench platform.
    #[arg(long)]
    pub platform: Option<PathBuf>,
    /// Home the platform (clears a latched fault) and wait until it is there; a controller that
    /// settles IDLE elsewhere is reported at once, its legs against the configured home.
    #[arg(long)]
    pub home: bool,
    /// How long to watch the feedback (s).
    #[arg(long, default_value_t = 1.0)]
    pub seconds: f64,
}

/// Run the subcommand.
pub fn run(c: ProbeCmd) -> anyhow::Result<()> {
    let rt = tokio::runtime::Builder::new_multi_thread()
        .worker_threads(2)
        .enable_all()
        .build()
        .context("starting the async runtime")?;
    match c {
        ProbeCmd::Tof(a) => rt.block_on(probe_tof(a)),
        ProbeCmd::Stewart(a) => rt.block_on(probe_stewart(a)),
    }
}

/// Load a platform geometry, or the built-in one.
pub fn load_platform(path: Option<&std::path::Path>) -> anyhow::Result<Stewart> {
    let cfg = match path {
        Some(p) => StewartConfig::load(p)?,
        None => StewartConfig::default(),
    };
    Ok(Stewart::new(cfg)?)
}

async fn probe_tof(a: TofArgs) -> anyhow::Result<()> {
    let addr: Address = a.address.parse()?;
    let protocol: TofProtocol = a.protocol.parse().map_err(anyhow::Error::msg)?;
    let mut cfg = TofConfig::new(a.sensor, protocol);
    cfg.unit = if a.unit == "mm" {
        DistanceUnit::Mm
    } else {
        DistanceUnit::Cm
    };
    cfg.strength_floor = a.strength_floor;
    if let Some(m) = a.max_range_m {
        cfg.max_range_m = m;
    }
    if let Some(hz) = a.frame_rate {
        cfg.startup.push(CommandFrame::frame_rate(hz));
    }
    if a.set_unit {
        cfg.startup.push(CommandFrame::output_format(cfg.unit));
    }
    if a.save {
        cfg.startup.push(CommandFrame::save());
    }
    let clock: SharedClock = Arc::new(MonotonicClock::new());
    let mut d = open_range_sensor(&addr, cfg, clock.clone()).await?;
    println!(
        "probe tof {addr}: {:?}, sensor {}",
        d.config().protocol,
        a.sensor
    );
    let mut valid = 0u64;
    let mut result = Ok(());
    for _ in 0..a.count {
        match d.read().await {
            Ok(r) => {
                let dist = r
                    .distance_m
                    .map(|m| format!("{m:8.3} m"))
                    .unwrap_or_else(|| "       - m".into());
                let strength = r
                    .strength
                    .map(|s| s.to_string())
                    .unwrap_or_else(|| "-".into());
                println!(
                    "t = {:9.4} s  sensor {}  {dist}  strength {strength:>5}  {}",
                    r.t_s,
                    r.sensor,
                    if r.status == RangeStatus::NoData {
                        "NoData"
                    } else {
                        r.status.name()
                    }
                );
                if r.status == RangeStatus::Valid {
                    valid += 1;
                }
            }
            Err(e) => {
                result = Err(e);
                break;
            }
        }
    }
    let c = d.counters();
    println!(
        "counters: frames {}, bad checksum {}, bad lines {}, dropped bytes {}, invalid readings {}, no-data {}, responses {}, unanswered commands {}",
        c.frames, c.bad_checksum, c.bad_lines, c.dropped_bytes, c.invalid_readings, c.no_data, c.responses, c.unanswered_commands
    );
    result?;
    if valid == 0 {
        return Err(crate::DeviceError::new(
            addr.to_string(),
            crate::DeviceErrorKind::Timeout,
            "no valid reading",
        )
        .into());
    }
    Ok(())
}

async fn probe_stewart(a: StewartArgs) -> anyhow::Result<()> {
    let addr: Address = a.address.parse()?;
    let stewart = load_platform(a.platform.as_deref())?;
    let clock: SharedClock = Arc::new(MonotonicClock::new());
    let mut d = open_stewart(
        &addr,
        stewart.clone(),
        StewartDriverConfig::default(),
        clock.clone(),
    )
    .await?;
    for k in 0..3 {
        let rtt = d.ping().await?;
        println!("ping {}: {:.1} ms", k + 1, rtt.as_secs_f64() * 1000.0);
    }
    let mut fb = d.feedback_watch();
    let t0 = clock.now_s();
    let mut n = 0u64;
    let deadline = tokio::time::Instant::now() + Duration::from_secs_f64(a.seconds.max(0.05));
    while let Ok(Ok(())) = tokio::time::timeout_at(deadline, fb.changed()).await {
        n += 1;
    }
    let dt = clock.now_s() - t0;
    let home_mm = stewart.home_lengths().map(|l| l * 1000.0);
    println!("feedback: {n} $FB in {dt:.2} s ({:.1} Hz)", n as f64 / dt);
    print_feedback(&d, &home_mm);
    if let Some(f) = d.fault() {
        println!("fault latched: {f}");
    }
    if a.home {
        println!("homing …");
        let tol = StewartDriverConfig::default().home_tolerance_mm;
        let watch = settled_elsewhere(d.feedback_watch(), home_mm, tol, clock.now_s());
        tokio::select! {
            r = d.home_platform() => r?,
            report = watch => {
                return Err(crate::DeviceError::new(
                    addr.to_string(),
                    crate::DeviceErrorKind::Config,
                    report,
                )
                .into());
            }
        }
        println!("home reached");
        print_feedback(&d, &home_mm);
    }
    let c = d.counters();
    println!(
        "counters: messages {}, bad checksum {}, bad syntax {}, dropped bytes {}, feedback {}, FK failures {}, resent {}",
        c.lines.messages, c.lines.bad_checksum, c.lines.bad_syntax, c.lines.dropped_bytes, c.feedback, c.fk_failures, c.resent
    );
    d.shutdown().await?;
    Ok(())
}

/// How long a controller's legs must hold still, IDLE, before it is judged settled (s).
const SETTLED_S: f64 = 0.5;

/// Wait for feedback newer than `t_from` showing the controller IDLE with legs still (within
/// 0.05 mm) for [`SETTLED_S`] but some leg beyond `tol_mm` of `home_mm`: it has finished homing
/// to a home that is not the configured one. Returns what it reports, leg by leg; pends for ever
/// while the controller moves or is home (the homing itself then ends the wait).
async fn settled_elsewhere(
    mut fb: tokio::sync::watch::Receiver<Option<crate::stewart_driver::PlatformFeedback>>,
    home_mm: [f64; 6],
    tol_mm: f64,
    t_from: f64,
) -> String {
    let mut still_since: Option<(f64, [f64; 6])> = None;
    loop {
        if fb.changed().await.is_err() {
            return std::future::pending().await;
        }
        let Some(f) = *fb.borrow_and_update() else {
            continue;
        };
        if f.t_s <= t_from {
            continue;
        }
        let legs = f.legs_m.map(|l| l * 1000.0);
        let idle = f.state == crate::ControllerState::Idle;
        let still = still_since
            .is_some_and(|(_, prev)| prev.iter().zip(&legs).all(|(a, b)| (a - b).abs() <= 0.05));
        if !(idle && still) {
            still_since = idle.then_some((f.t_s, legs));
            continue;
        }
        let (since, _) = still_since.expect("still implies a start");
        let off: Vec<f64> = legs.iter().zip(&home_mm).map(|(l, h)| l - h).collect();
        if f.t_s - since < SETTLED_S || off.iter().all(|d| d.abs() <= tol_mm) {
            continue;
        }
        let fmt = |v: &[f64], sign: bool| {
            v.iter()
                .map(|x| {
                    if sign {
                        format!("{x:+.2}")
                    } else {
                        format!("{x:.2}")
                    }
                })
                .collect::<Vec<_>>()
                .join(" ")
        };
        return format!(
            "the controller reports {} with legs {} mm, {} mm from the configured home {} mm \
             (tolerance {tol_mm} mm): its home is not this platform's — check --platform / the \
             platform file's home against the controller's",
            f.state.word(),
            fmt(&legs, false),
            fmt(&off, true),
            fmt(&home_mm, false),
        );
    }
}

fn print_feedback(d: &crate::StewartDriver, home_mm: &[f64; 6]) {
    use crate::PlatformController;
    let Some(f) = d.feedback() else {
        println!("no feedback");
        return;
    };
    let legs: Vec<String> = f
        .legs_m
        .iter()
        .map(|l| format!("{:.2}", l * 1000.0))
        .collect();
    let off: Vec<String> = f
        .legs_m
        .iter()
        .zip(home_mm)
        .map(|(l, h)| format!("{:+.2}", l * 1000.0 - h))
        .collect();
    println!("state {}  uptime {} ms", f.state.word(), f.uptime_ms);
    println!(
        "legs (mm): {}   (from home: {})",
        legs.join(" "),
        off.join(" ")
    );
    match f.pose {
        Some(p) => println!(
            "FK pose: x {:+.2} mm  y {:+.2} mm  z {:+.2} mm  roll {:+.3}°  pitch {:+.3}°  yaw {:+.3}°  ({} Newton iterations)",
            p.x * 1000.0,
            p.y * 1000.0,
            p.z * 1000.0,
            p.roll.to_degrees(),
            p.pitch.to_degrees(),
            p.yaw.to_degrees(),
            f.fk_iterations
        ),
        None => println!("FK pose: failed (legs inconsistent with the configured geometry?)"),
    }
}
