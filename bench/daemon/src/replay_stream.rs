//! `crhf replay RUN --mavlink ADDR --autopilot P [--realtime]`: stream a replayed flight to an
//! autopilot (or SITL) through [`TargetStream`], the path the live daemon uses (SPEC §7, §8).
//!
//! Every frame is estimated exactly as in an offline replay (the same `replay_frames`), its
//! poses.csv rows are written as usual, and the chosen method's estimate is offered to the
//! stream, which sends nothing for invalid, stale or rate-capped estimates (and, for PX4, when
//! the link has no fresh vehicle state). Without `--realtime` each frame is stamped "captured
//! now", so frames go out as fast as they are estimated (thinned by the rate cap); with it the
//! recording's pace is kept, so a SITL vehicle sees the flight in its own time.

use crate::target_stream::{MavlinkConfig, ReplayPacer, StreamStats, TargetStream};
use anyhow::Context;
use crhf_runs::replay::{
    default_threads, pose_rows, replay_frames, replay_to_file, setup, ReplaySummary,
};
use crhf_runs::rundir::{PosesWriter, RunDir, RunKind};
use std::path::{Path, PathBuf};

/// Arguments of `crhf replay`.
#[derive(clap::Args, Debug)]
pub struct ReplayArgs {
    /// Run directory (docs/run-directory.md).
    pub run: PathBuf,
    /// Calibration (default RUN/calib.toml; without one, the run's nominal intrinsics and rig).
    #[arg(long)]
    pub calib: Option<PathBuf>,
    /// Output poses file (default RUN/poses.csv).
    #[arg(long)]
    pub out: Option<PathBuf>,
    /// Estimator options (TOML: `[detector]`, `[crhf]`, `[tracker]`, `range_window_s`).
    #[arg(long)]
    pub options: Option<PathBuf>,
    /// Worker threads for decoding and detection (default: all cores).
    #[arg(long)]
    pub threads: Option<usize>,
    /// Stream the estimates to an autopilot as the live daemon would.
    #[command(flatten)]
    pub stream: StreamArgs,
}

/// MAVLink streaming options of `crhf replay`.
#[derive(clap::Args, Debug, Clone, Default)]
pub struct StreamArgs {
    /// Stream estimates to an autopilot: `udpout:HOST:PORT`, `udpin:HOST:PORT`, `serial:DEV:BAUD`.
    #[arg(long, requires = "autopilot")]
    pub mavlink: Option<String>,
    /// Autopilot profile: `ardupilot`, `px4` or `px4-vte` (see docs/mavlink.md).
    #[arg(long, requires = "mavlink")]
    pub autopilot: Option<String>,
    /// Keep the recording's pace instead of sending as fast as frames are estimated.
    #[arg(long, requires = "mavlink")]
    pub realtime: bool,
    /// The method whose estimate is flown on (a poses.csv method name).
    #[arg(long, default_value = "fused", requires = "mavlink")]
    pub fly: String,
    /// `[mavlink]` options (TOML: sysid, compid, mount, rate cap, max age …); default: built-in.
    #[arg(long, requires = "mavlink")]
    pub mavlink_config: Option<PathBuf>,
}

/// Load a `[mavlink]` table from a TOML file (the whole file, or its `[mavlink]` table).
pub fn load_mavlink_config(path: &Path) -> anyhow::Result<MavlinkConfig> {
    let text =
        std::fs::read_to_string(path).with_context(|| format!("reading {}", path.display()))?;
    let value: toml::Table =
        toml::from_str(&text).with_context(|| format!("{}", path.display()))?;
    let table = match value.get("mavlink") {
        Some(toml::Value::Table(t)) => t.clone(),
        _ => value,
    };
    table
        .try_into()
        .with_context(|| format!("{}: [mavlink]", path.display()))
}

/// Replay `run_path` into `out` (poses.csv) and stream the `args.fly` estimates to `args.mavlink`.
pub fn replay_and_stream(
    run_path: &Path,
    calib: Option<&Path>,
    options: Option<&Path>,
    out: &Path,
    threads: usize,
    args: &StreamArgs,
) -> anyhow::Result<(ReplaySummary, StreamStats)> {
    let address = args.mavlink.as_deref().context("--mavlink is required")?;
    let profile = args
        .autopilot
        .as_deref()
        .context("--autopilot is required")?;
    let run = RunDir::open(run_path)?;
    if run.meta.run.kind == RunKind::CameraCalibration {
        anyhow::bail!(
            "{}: a camera_calibration run has no poses to stream",
            run_path.display()
        );
    }
    let cfg = match &args.mavlink_config {
        Some(p) => load_mavlink_config(p)?,
        None => MavlinkConfig::default(),
    };
    let s = setup(&run, calib, options)?;
    let tag_size = s.tag.size_m;
    let mut stream = TargetStream::connect(address, profile, &cfg)?;
    stream.set_tag_size(Some(tag_size));
    let mut pacer = ReplayPacer::new(args.realtime);
    let mut w = PosesWriter::create(out, true)?;
    let mut method_seen = false;
    let summary = replay_frames(&run, s, threads, |f, e| {
        let capture_t_s = pacer.capture_time(&stream, f.t_s);
        let rows = pose_rows(f, e);
        for r in &rows {
            w.row(r)?;
        }
        if let Some(r) = rows.iter().find(|r| r.method == args.fly) {
            method_seen = true;
            if let Some(pose) = &r.pose {
                let now = stream.now_s();
                stream.send(capture_t_s, pose, r.valid, e.range_m, now);
            }
        }
        Ok(())
    })?;
    w.flush()?;
    if !method_seen && summary.frames > 0 {
        anyhow::bail!(
            "--fly {}: the estimator produced no such method (poses.csv methods: crhf, atda, fused)",
            args.fly
        );
    }
    Ok((summary, stream.stats()))
}

/// Run `crhf replay`.
pub fn run(args: ReplayArgs) -> anyhow::Result<()> {
    let out = args
        .out
        .clone()
        .unwrap_or_else(|| args.run.join("poses.csv"));
    let threads = args.threads.unwrap_or_else(default_threads);
    let s = if args.stream.mavlink.is_some() {
        let (s, stats) = replay_and_stream(
            &args.run,
            args.calib.as_deref(),
            args.options.as_deref(),
            &out,
            threads,
            &args.stream,
        )?;
        println!("{stats}");
        s
    } else {
        replay_to_file(
            &args.run,
            args.calib.as_deref(),
            args.options.as_deref(),
            &out,
            threads,
        )?
    };
    let pct = |n: usize| 100.0 * n as f64 / s.frames.max(1) as f64;
    println!(
        "{} frames: tag detected {:.1}%, crhf valid {:.1}%, atda valid {:.1}%, fused valid {:.1}%",
        s.frames,
        pct(s.detected),
        pct(s.crhf_valid),
        pct(s.atda_valid),
        pct(s.fused_valid)
    );
    if let Some(k) = s.tof_intrinsics_mean {
        println!(
            "mean intrinsics from touch points (eq. 40–45): fx {:.2} fy {:.2} cx {:.2} cy {:.2}",
            k[0], k[1], k[2], k[3]
        );
    }
    println!("wrote {}", out.display());
    Ok(())
}
