//! `crhf replay RUN --mavlink ADDR --autopilot P [--realtime]`: stream a replayed flight to an
//! autopilot (or SITL) through the one target gate (`crate::gate`) and [`TargetStream`], as the
//! live daemon sends it (docs/mavlink.md, "Replay streaming").
//!
//! Every frame is estimated exactly as in an offline replay (the same `replay_frames`), its
//! poses.csv rows are written as usual, and the flown method's target is judged by the gate —
//! plane-only never sent, predictions only within `max_degradation` and the coasting limit, the
//! daemon's staleness rule — before the bridge's own checks. Each frame keeps its recorded
//! capture time: the stream runs on a [`ReplayClock`] on the recording's timeline, and answers
//! TIMESYNC on it. Without `--realtime` that clock steps to each frame's time as the frame is
//! offered (frames go out as fast as they are estimated, thinned by the rate cap); with it the
//! clock runs at the recording's pace from its first frame. Profiles that pair the target with
//! live vehicle state (`px4`, `px4-vte`) need `--realtime`: a stepped clock has no present to
//! pair with.

use crate::gate::{Fly, GateConfig, Refusal, TargetGate};
use crate::target_stream::{MavlinkConfig, StreamStats, TargetStream};
use anyhow::Context;
use crhf_bridge::address::Address;
use crhf_bridge::Profile;
use crhf_clock::Clock;
use crhf_runs::replay::{default_threads, pose_rows, replay_frames, setup, ReplaySummary};
use crhf_runs::rundir::{PosesWriter, RunDir, RunKind};
use std::collections::BTreeMap;
use std::fmt;
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::{Arc, OnceLock};
use std::time::{Duration, Instant};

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
    /// Detector mode, overriding `--options`: `full` (every frame searched whole) or `roi`
    /// (a window around the tracked tag, the whole frame to re-acquire; docs/daemon.md).
    #[arg(long, conflicts_with = "mavlink")]
    pub detector: Option<crhf_estimator::roi::DetectorMode>,
    /// ToF readings were stamped this long after they were measured (ms; 0 = as recorded).
    /// Default: estimated from the run and applied (docs/calibration.md, "ToF latency").
    #[arg(long)]
    pub tof_latency_ms: Option<f64>,
    /// Stream the estimates to an autopilot as the live daemon would.
    #[command(flatten)]
    pub stream: StreamArgs,
}

/// MAVLink streaming options of `crhf replay`.
#[derive(clap::Args, Debug, Clone, Default)]
pub struct StreamArgs {
    /// Stream estimates to an autopilot: `udpout:HOST:PORT`, `udpin:HOST:PORT`, `tcp:HOST:PORT`
    /// (SITL: 5760), `tcpin:PORT`, `udp://@:PORT`, `serial:DEV:BAUD` … (docs/mavlink.md, "Transports").
    #[arg(long, requires = "autopilot")]
    pub mavlink: Option<String>,
    /// Autopilot profile: `ardupilot`, `px4` or `px4-vte` (see docs/mavlink.md).
    #[arg(long, requires = "mavlink", value_parser = ["ardupilot", "px4", "px4-vte"])]
    pub autopilot: Option<String>,
    /// Keep the recording's pace instead of sending as fast as frames are estimated (needed for
    /// `px4` and `px4-vte`, which pair each target with live vehicle state).
    #[arg(long, requires = "mavlink")]
    pub realtime: bool,
    /// The estimate flown on: `daemon` (fused, else CRHF, else ATDA, as the live daemon), or one
    /// poses.csv method alone: `fused`, `crhf`, `atda`.
    #[arg(long, default_value = "daemon", requires = "mavlink", value_parser = ["daemon", "fused", "crhf", "atda"])]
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

/// A replayed run's own timeline, which the stream stamps and answers TIMESYNC on, so every
/// frame goes out with its recorded capture time and nothing is stamped later than that.
#[derive(Debug)]
pub struct ReplayClock {
    /// Runs at the recording's pace (`--realtime`) from the moment the first frame came round.
    paced: bool,
    started: OnceLock<Instant>,
    /// The first frame's time (paced) or the latest frame's (stepped), as f64 bits.
    t_bits: AtomicU64,
}

impl ReplayClock {
    /// `--realtime`: at `first_t_s` until the first frame comes round, then at the recording's
    /// pace.
    pub fn paced(first_t_s: f64) -> Self {
        ReplayClock {
            paced: true,
            started: OnceLock::new(),
            t_bits: AtomicU64::new(first_t_s.to_bits()),
        }
    }

    /// Without `--realtime`: at `first_t_s` until a later frame comes round.
    pub fn stepped(first_t_s: f64) -> Self {
        ReplayClock {
            paced: false,
            started: OnceLock::new(),
            t_bits: AtomicU64::new(first_t_s.to_bits()),
        }
    }

    /// The frame recorded at `t_s` comes round: paced, wait until the clock reaches it (its
    /// first call starts the clock); stepped, move the clock to it (never back). Returns the
    /// clock's time then.
    pub fn frame_at(&self, t_s: f64) -> f64 {
        if self.paced {
            self.started.get_or_init(Instant::now);
            let wait = t_s - self.now_s();
            if wait > 0.0 {
                std::thread::sleep(Duration::from_secs_f64(wait));
            }
        } else {
            let _ = self
                .t_bits
                .fetch_update(Ordering::SeqCst, Ordering::SeqCst, |b| {
                    (t_s > f64::from_bits(b)).then_some(t_s.to_bits())
                });
        }
        self.now_s()
    }
}

impl Clock for ReplayClock {
    fn now_s(&self) -> f64 {
        let t = f64::from_bits(self.t_bits.load(Ordering::SeqCst));
        match self.started.get() {
            Some(start) => t + start.elapsed().as_secs_f64(),
            None => t,
        }
    }
}

/// What a replay stream did: the gate's refusals and the stream's own line.
#[derive(Debug, Clone)]
pub struct ReplayStreamStats {
    /// Frames the gate refused, by `Refusal::key`.
    pub refused: BTreeMap<&'static str, u64>,
    /// The stream: sent, not sent by the bridge (by reason), TIMESYNC, latency.
    pub stream: StreamStats,
}

impl fmt::Display for ReplayStreamStats {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(f, "{}", self.stream)?;
        if !self.refused.is_empty() {
            let parts: Vec<String> = self
                .refused
                .iter()
                .map(|(k, n)| format!("{k} {n}"))
                .collect();
            write!(f, "; refused by the gate: {}", parts.join(", "))?;
        }
        Ok(())
    }
}

/// Replay `run_path` into `out` (poses.csv) and stream the `args.fly` targets to `args.mavlink`
/// through the gate, each stamped with its frame's recorded capture time; the ToF stamps less
/// `tof_latency_s` when given, else less the calibration's latency (calib.toml `[tof_latency]`).
pub fn replay_and_stream(
    run_path: &Path,
    calib: Option<&Path>,
    options: Option<&Path>,
    out: &Path,
    threads: usize,
    tof_latency_s: Option<f64>,
    args: &StreamArgs,
) -> anyhow::Result<(ReplaySummary, ReplayStreamStats)> {
    let address: Address = args
        .mavlink
        .as_deref()
        .context("--mavlink is required")?
        .parse()
        .context("--mavlink")?;
    let profile_name = args
        .autopilot
        .as_deref()
        .context("--autopilot is required")?;
    let profile: Profile = profile_name
        .parse()
        .with_context(|| format!("--autopilot {profile_name:?}"))?;
    let fly: Fly = args
        .fly
        .parse()
        .map_err(|e| anyhow::anyhow!("--fly: {e}"))?;
    if profile != Profile::Ardupilot && !args.realtime {
        anyhow::bail!(
            "--autopilot {profile}: this profile pairs each target with the vehicle's state at \
             its capture time, which a replay only has at the recording's pace: add --realtime"
        );
    }
    let run = RunDir::open(run_path)?;
    if run.meta.run.kind == RunKind::CameraCalibration {
        return Err(crhf_runs::rundir::RunDirError {
            field: Some("run.kind".into()),
            ..crhf_runs::rundir::RunDirError::file(
                &run_path.join("run.toml"),
                "is camera_calibration: such a run has no poses to stream",
            )
        }
        .into());
    }
    let cfg = match &args.mavlink_config {
        Some(p) => load_mavlink_config(p)?,
        None => MavlinkConfig::default(),
    };
    let mut s = setup(&run, calib, options)?;
    // Streamed, the frames go out as they are estimated: the latency must be known before the
    // run (given, or the calibration's), not estimated from all of it.
    s.tof_latency = match tof_latency_s {
        Some(l) => crhf_runs::replay::TofLatency::Fixed(l),
        None => crhf_runs::replay::TofLatency::Calibration,
    };
    let mut gate = TargetGate::new(
        GateConfig {
            fly,
            ..GateConfig::new(&cfg, &s.opts)
        }
        .with_residuals(s.calib.camera, s.tag.size_m, Default::default()),
    );
    let first_t_s = run.frames.first().map_or(0.0, |f| f.t_s);
    let clock = Arc::new(if args.realtime {
        ReplayClock::paced(first_t_s)
    } else {
        ReplayClock::stepped(first_t_s)
    });
    // Every frame sent and received, beside the poses (docs/mavlink.md, "Telemetry log"); in the
    // run directory itself under its own name, so a live recording's mavlink.tlog is kept.
    let out_dir = out
        .parent()
        .filter(|d| !d.as_os_str().is_empty())
        .unwrap_or(Path::new("."));
    let same_dir = match (out_dir.canonicalize(), run_path.canonicalize()) {
        (Ok(a), Ok(b)) => a == b,
        _ => false,
    };
    let tlog = out_dir.join(if same_dir {
        "mavlink-replay.tlog"
    } else {
        "mavlink.tlog"
    });
    let mut stream = TargetStream::connect_links(
        std::slice::from_ref(&address),
        profile,
        &cfg,
        clock.clone(),
        Some(&tlog),
    )?;
    tracing::info!(file = %tlog.display(), "MAVLink traffic logged");
    stream.set_tag_size(Some(s.tag.size_m));
    let mut w = PosesWriter::create(out, true)?;
    let summary = replay_frames(&run, s, threads, |f, e| {
        for r in &pose_rows(f, e) {
            w.row(r)?;
        }
        let now = clock.frame_at(e.t_s);
        let judged = gate.judge(e, now);
        if !matches!(judged.verdict, Err(Refusal::Stale { .. })) {
            stream.send_estimate(&judged.for_bridge(e), now);
        }
        Ok(())
    })?;
    w.flush()?;
    Ok((
        summary,
        ReplayStreamStats {
            refused: gate.refused().clone(),
            stream: stream.stats(),
        },
    ))
}

/// Run `crhf replay`.
pub fn run(args: ReplayArgs) -> anyhow::Result<()> {
    let out = args
        .out
        .clone()
        .unwrap_or_else(|| args.run.join("poses.csv"));
    let threads = args.threads.unwrap_or_else(default_threads);
    let given_s = match args.tof_latency_ms {
        Some(ms) if ms.is_finite() => Some(ms / 1000.0),
        Some(ms) => anyhow::bail!("--tof-latency-ms {ms}: not a number of milliseconds"),
        None => None,
    };
    let s = if args.stream.mavlink.is_some() {
        let (s, stats) = replay_and_stream(
            &args.run,
            args.calib.as_deref(),
            args.options.as_deref(),
            &out,
            threads,
            given_s,
            &args.stream,
        )?;
        println!("{stats}");
        s
    } else {
        let latency = match given_s {
            Some(l) => crhf_runs::replay::TofLatency::Fixed(l),
            None => crhf_runs::replay::TofLatency::Estimate,
        };
        crhf_runs::replay::replay_to_file_with(
            &args.run,
            args.calib.as_deref(),
            args.options.as_deref(),
            &out,
            threads,
            crhf_runs::replay::ReplayOverrides {
                mode: args.detector,
                latency,
            },
        )?
    };
    let wanted = args.tof_latency_ms.is_none() && args.stream.mavlink.is_none();
    if let Some(line) = s.tof_latency.describe(wanted) {
        println!("{line}");
    }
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

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_stepped_clock_moves_to_each_frame_and_never_back() {
        let c = ReplayClock::stepped(3.0);
        assert_eq!(c.now_s(), 3.0);
        assert_eq!(c.frame_at(3.05), 3.05);
        assert_eq!(c.frame_at(3.02), 3.05, "never back");
        let t0 = Instant::now();
        assert_eq!(c.frame_at(10.0), 10.0);
        assert!(t0.elapsed() < Duration::from_millis(30), "never waits");
        std::thread::sleep(Duration::from_millis(20));
        assert_eq!(c.now_s(), 10.0, "stands still between frames");
    }

    #[test]
    fn a_paced_clock_runs_from_the_first_frame_and_waits_for_the_next() {
        let c = ReplayClock::paced(3.0);
        std::thread::sleep(Duration::from_millis(20));
        assert_eq!(c.now_s(), 3.0, "waits for the first frame");
        let first = c.frame_at(3.0);
        assert!((3.0..3.02).contains(&first), "{first}");
        let t0 = Instant::now();
        let now = c.frame_at(3.06);
        assert!(
            t0.elapsed() >= Duration::from_millis(55),
            "{:?}",
            t0.elapsed()
        );
        assert!((3.06..3.5).contains(&now), "{now}");
        // A frame already due is not waited for.
        let t1 = Instant::now();
        assert!(c.frame_at(3.01) >= 3.06);
        assert!(t1.elapsed() < Duration::from_millis(30));
    }

    #[test]
    fn px4_profiles_need_realtime_and_bad_names_are_named() {
        let d = tempfile::tempdir().unwrap();
        let args = |autopilot: &str, realtime: bool, fly: &str| StreamArgs {
            mavlink: Some("udpout:127.0.0.1:9".into()),
            autopilot: Some(autopilot.into()),
            realtime,
            fly: fly.into(),
            mavlink_config: None,
        };
        let out = d.path().join("poses.csv");
        let run = d.path().join("no-such-run");
        for p in ["px4", "px4-vte"] {
            let e = replay_and_stream(&run, None, None, &out, 1, None, &args(p, false, "daemon"))
                .unwrap_err();
            assert!(format!("{e:#}").contains("--realtime"), "{e:#}");
        }
        // With --realtime it gets as far as the run directory.
        let e = replay_and_stream(
            &run,
            None,
            None,
            &out,
            1,
            None,
            &args("px4", true, "daemon"),
        )
        .unwrap_err();
        assert!(format!("{e:#}").contains("no-such-run"), "{e:#}");
        let e = replay_and_stream(
            &run,
            None,
            None,
            &out,
            1,
            None,
            &args("ardupilot", false, "plane"),
        )
        .unwrap_err();
        assert!(format!("{e:#}").contains("--fly"), "{e:#}");
        let e = replay_and_stream(
            &run,
            None,
            None,
            &out,
            1,
            None,
            &args("betaflight", false, "crhf"),
        )
        .unwrap_err();
        assert!(format!("{e:#}").contains("betaflight"), "{e:#}");
    }
}
