//! `crhf bench soak --minutes N`: the mocked bench of `crhf sim` (PTY ToF ×4, PTY Stewart, the
//! synthetic camera, MAVLink to the mock autopilot) run in real time at 30 Hz for N minutes;
//! prints resident memory at start and end, frames dropped and capture → wire latency p50/p99
//! per minute. Targets (10 min): RSS growth < 5 MB, drops < 1 %, p99 flat within 20 %, and no
//! target older than two frame periods sent (docs/targets.md). No paper equations.

use anyhow::Context;
use crhf_calibration::calibrate_tof::{calibrate, TofCalibArgs};
use crhf_daemon::mock_bench::{fly_live, record_tof_calibration_live, MockBenchArgs, LIVE_RISE_S};
use crhf_daemon::pipeline::DaemonReport;
use crhf_hw_mocks::autopilot_mock::{
    AutopilotCounts, AutopilotKind, AutopilotMock, AutopilotMockConfig,
};
use crhf_hw_mocks::world::RisingCamera;
use crhf_runs::rundir::read_poses;
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

/// Arguments of `crhf bench soak`.
#[derive(clap::Args, Debug, Clone)]
pub struct SoakArgs {
    /// Minutes of flight, in real time.
    #[arg(long, default_value_t = 10.0)]
    pub minutes: f64,
    /// Camera rate (Hz).
    #[arg(long, default_value_t = 30.0)]
    pub rate: f64,
    /// Keep the calibration and flight recordings here (default: a temporary directory, removed).
    #[arg(long)]
    pub out: Option<PathBuf>,
    /// Autopilot profile the bridge speaks and the mock autopilot plays: ardupilot, px4, px4-vte.
    #[arg(long, default_value = "ardupilot")]
    pub autopilot: String,
    /// Seconds between the daemon's status lines (0 = none).
    #[arg(long, default_value_t = 60.0)]
    pub status_every: f64,
}

/// One minute of the soak.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SoakMinute {
    /// Minute number, 1-based.
    pub minute: usize,
    /// Length of this bucket (s): 60, less for the last one.
    pub length_s: f64,
    /// Frames estimated with a capture time in this minute.
    pub estimated: u64,
    /// Frame slots of the camera rate in this minute that were not estimated.
    pub missed: u64,
    /// LANDING_TARGETs sent.
    pub sent: u64,
    /// Capture → wire latency p50, p99, max (s), of the targets sent.
    pub latency_s: Option<(f64, f64, f64)>,
    /// Resident memory at the end of the minute (bytes).
    pub rss_bytes: Option<u64>,
}

/// What a soak measured.
#[derive(Debug, Clone)]
pub struct SoakFigures {
    /// Flight length (s).
    pub duration_s: f64,
    /// Camera rate (Hz).
    pub rate_hz: f64,
    /// Resident memory once the flight is warmed up (after [`warm_up_s`]) and at its last
    /// sample before the stop (bytes).
    pub rss_start_end: (u64, u64),
    /// Resident memory just before the flight's devices were opened (bytes).
    pub rss_before: u64,
    /// Per-minute figures.
    pub minutes: Vec<SoakMinute>,
    /// Frame slots at the camera rate from the first estimated frame to the last.
    pub expected_frames: u64,
    /// Frames estimated (rows of poses.csv per method).
    pub estimated_frames: u64,
    /// The daemon's own report.
    pub daemon: DaemonReport,
    /// Oldest target on the wire per the daemon's own mavlink.csv (t_sent − t_capture, s):
    /// shown beside the verdict, which is the mock autopilot's ([`SoakFigures::oldest_verdict`]).
    pub max_sent_age_s: f64,
    /// What the mock autopilot received and judged.
    pub autopilot: AutopilotCounts,
}

impl SoakFigures {
    /// Resident memory growth over the flight (MB, signed).
    pub fn rss_growth_mb(&self) -> f64 {
        (self.rss_start_end.1 as f64 - self.rss_start_end.0 as f64) / 1e6
    }

    /// Frame slots not estimated, as a fraction of the slots at the camera rate.
    pub fn drop_fraction(&self) -> f64 {
        let est = self.estimated_frames.min(self.expected_frames);
        (self.expected_frames - est) as f64 / self.expected_frames.max(1) as f64
    }

    /// Per-minute p99 relative to their median: (lowest, highest) − 1, over buckets of at
    /// least 30 s; `None` with fewer than two.
    pub fn p99_spread(&self) -> Option<(f64, f64)> {
        let p: Vec<f64> = self
            .minutes
            .iter()
            .filter(|m| m.length_s >= 30.0)
            .filter_map(|m| m.latency_s.map(|l| l.1))
            .collect();
        if p.len() < 2 {
            return None;
        }
        let med = median(&p);
        let lo = p.iter().cloned().fold(f64::INFINITY, f64::min);
        let hi = p.iter().cloned().fold(f64::NEG_INFINITY, f64::max);
        Some((lo / med - 1.0, hi / med - 1.0))
    }

    /// Two frame periods: the oldest a target may be when sent (docs/targets.md).
    pub fn max_age_allowed_s(&self) -> f64 {
        2.0 / self.rate_hz
    }

    /// The "oldest target" verdict, judged from outside as the fault matrix does: at the mock
    /// autopilot, on its own clock (arrival − `time_usec` through its TIMESYNC estimate), not
    /// from what the daemon wrote about itself. Met when targets were judged, none older than
    /// two periods and none from the future; targets before the first TIMESYNC are not judged.
    pub fn oldest_verdict(&self) -> bool {
        let a = &self.autopilot;
        a.landing_targets > a.unsynced
            && a.stale == 0
            && a.future == 0
            && a.max_age_s <= self.max_age_allowed_s()
    }
}

/// When the RSS baseline is taken: one minute into the flight (a third of it if shorter), once
/// buffers, histograms and thread stacks have reached their working size.
pub fn warm_up_s(duration_s: f64) -> f64 {
    (duration_s / 3.0).min(60.0)
}

fn median(v: &[f64]) -> f64 {
    let mut s = v.to_vec();
    s.sort_by(f64::total_cmp);
    let n = s.len();
    if n == 0 {
        f64::NAN
    } else if n % 2 == 1 {
        s[n / 2]
    } else {
        0.5 * (s[n / 2 - 1] + s[n / 2])
    }
}

/// (p50, p99, max) of `v` (nearest rank); `None` when empty.
fn percentiles(v: &mut [f64]) -> Option<(f64, f64, f64)> {
    if v.is_empty() {
        return None;
    }
    v.sort_by(f64::total_cmp);
    let at = |q: f64| v[((v.len() as f64 * q).ceil() as usize).clamp(1, v.len()) - 1];
    Some((at(0.5), at(0.99), v[v.len() - 1]))
}

/// This process's resident set size from /proc/self/status (bytes).
pub fn rss_bytes() -> Option<u64> {
    let s = std::fs::read_to_string("/proc/self/status").ok()?;
    let line = s.lines().find(|l| l.starts_with("VmRSS:"))?;
    let kb: u64 = line.split_whitespace().nth(1)?.parse().ok()?;
    Some(kb * 1024)
}

/// Samples RSS once a second on its own thread.
struct RssSampler {
    samples: Arc<Mutex<Vec<(Instant, u64)>>>,
    stop: Arc<AtomicBool>,
    thread: Option<std::thread::JoinHandle<()>>,
}

impl RssSampler {
    fn start() -> Self {
        let samples = Arc::new(Mutex::new(Vec::new()));
        let stop = Arc::new(AtomicBool::new(false));
        let (s, st) = (samples.clone(), stop.clone());
        let thread = std::thread::Builder::new()
            .name("rss-sampler".into())
            .spawn(move || {
                while !st.load(Ordering::SeqCst) {
                    if let Some(r) = rss_bytes() {
                        s.lock()
                            .unwrap_or_else(|p| p.into_inner())
                            .push((Instant::now(), r));
                    }
                    std::thread::sleep(Duration::from_millis(250));
                }
            })
            .ok();
        RssSampler {
            samples,
            stop,
            thread,
        }
    }

    fn finish(mut self) -> Vec<(Instant, u64)> {
        self.stop.store(true, Ordering::SeqCst);
        if let Some(t) = self.thread.take() {
            let _ = t.join();
        }
        std::mem::take(&mut *self.samples.lock().unwrap_or_else(|p| p.into_inner()))
    }
}

/// (t_capture_s, t_sent_s) of every LANDING_TARGET in a recording's mavlink.csv; a torn last
/// line (the run was killed) is skipped.
pub fn read_sent_times(path: &Path) -> anyhow::Result<Vec<(f64, f64)>> {
    let text = std::fs::read_to_string(path).with_context(|| format!("{}", path.display()))?;
    let mut out = Vec::new();
    let n = text.lines().count();
    for (i, l) in text.lines().enumerate().skip(1) {
        if i + 1 == n && !text.ends_with('\n') {
            // Every line the recorder writes ends in a newline: one without was cut short.
            tracing::warn!("{}:{}: torn last line skipped", path.display(), i + 1);
            continue;
        }
        let mut f = l.split(',');
        match (
            f.next().map(str::parse::<f64>),
            f.next().map(str::parse::<f64>),
        ) {
            (Some(Ok(c)), Some(Ok(s))) => out.push((c, s)),
            _ => anyhow::bail!(
                "{}:{}: bad t_capture_s/t_sent_s {l:?}",
                path.display(),
                i + 1
            ),
        }
    }
    Ok(out)
}

fn sim_args(args: &SoakArgs, mavlink: &str) -> anyhow::Result<MockBenchArgs> {
    #[derive(clap::Parser)]
    struct Cli {
        #[command(flatten)]
        sim: MockBenchArgs,
    }
    let secs = format!("{}", args.minutes * 60.0);
    let argv = [
        "soak".to_string(),
        "--duration".into(),
        secs,
        "--rate".into(),
        format!("{}", args.rate),
        "--frames-every".into(),
        "0".into(),
        "--mavlink".into(),
        mavlink.into(),
        "--autopilot".into(),
        args.autopilot.clone(),
        "--status-every".into(),
        format!("{}", args.status_every),
    ];
    use clap::Parser;
    Ok(Cli::try_parse_from(argv)?.sim)
}

/// Run the soak and return its figures (nothing printed but progress and status lines).
pub fn soak(args: &SoakArgs) -> anyhow::Result<SoakFigures> {
    anyhow::ensure!(
        args.minutes > 0.0 && args.minutes.is_finite(),
        "--minutes must be positive, got {}",
        args.minutes
    );
    anyhow::ensure!(
        args.rate > 0.0 && args.rate.is_finite(),
        "--rate must be positive, got {}",
        args.rate
    );
    let kind = match args.autopilot.as_str() {
        "ardupilot" => AutopilotKind::ArduPilot,
        "px4" | "px4-vte" => AutopilotKind::Px4,
        other => anyhow::bail!("--autopilot {other:?}: expected ardupilot, px4 or px4-vte"),
    };
    let (out, temporary) = match &args.out {
        Some(d) => (d.clone(), false),
        None => (
            std::env::temp_dir().join(format!("crhf-soak-{}", std::process::id())),
            true,
        ),
    };
    std::fs::create_dir_all(&out).with_context(|| format!("creating {}", out.display()))?;
    let result = soak_in(args, kind, &out);
    if temporary {
        let _ = std::fs::remove_dir_all(&out);
    }
    result
}

fn soak_in(args: &SoakArgs, kind: AutopilotKind, out: &Path) -> anyhow::Result<SoakFigures> {
    let mut mcfg = AutopilotMockConfig::new(kind);
    // Judged on the mock's own clock: anything older than two periods on arrival is stale.
    mcfg.stale_age_s = 2.0 / args.rate;
    // It runs in this process: a log of every target would be counted as the daemon's growth.
    mcfg.record_targets = false;
    let mock = AutopilotMock::spawn(mcfg).context("starting the mock autopilot")?;
    let sim = sim_args(args, &mock.address())?;
    let cal_dir = out.join("tof_calibration");
    let flight_dir = out.join("flight");
    for d in [&cal_dir, &flight_dir] {
        if d.exists() {
            std::fs::remove_dir_all(d)?;
        }
    }
    eprintln!("soak [1/3]: ToF calibration through the mocked bench ({LIVE_RISE_S} s rise)");
    // Stepped on the realistic bench, as `crhf sim` calibrates, so the tables carry no lag.
    let rise = RisingCamera {
        duration_s: LIVE_RISE_S,
        steps: sim.scene.calibration_steps(),
        ..RisingCamera::default()
    };
    crhf_daemon::runtime()?.block_on(record_tof_calibration_live(&sim, &cal_dir, rise))?;
    let calib = calibrate(&TofCalibArgs::for_run(&cal_dir))?;
    let calib_path = cal_dir.join("calib.toml");
    calib.save(&calib_path)?;

    eprintln!(
        "soak [2/3]: {:.1} min at {} Hz in real time, MAVLink ({}) to the mock autopilot on {}",
        args.minutes,
        args.rate,
        args.autopilot,
        mock.address()
    );
    let sampler = RssSampler::start();
    let t_start = Instant::now();
    let rss_before = rss_bytes().unwrap_or(0);
    let (daemon, _) = crhf_daemon::runtime()?.block_on(fly_live(&sim, &calib_path, &flight_dir))?;
    let samples = sampler.finish();
    // Let the last datagrams land before reading the mock's counts.
    std::thread::sleep(Duration::from_millis(200));
    let autopilot = mock.counts();
    drop(mock);

    eprintln!("soak [3/3]: per-minute figures from the recording");
    let duration_s = args.minutes * 60.0;
    let sent = read_sent_times(&flight_dir.join("mavlink.csv"))?;
    let times: Vec<f64> = read_poses(&flight_dir.join("poses.csv"))?
        .into_iter()
        .filter(|p| p.method == "crhf")
        .map(|p| p.t_s)
        .collect();
    anyhow::ensure!(!times.is_empty(), "the soak estimated no frame");
    // Minutes of the flight as the camera saw it: from the first estimated frame.
    let t0 = times.iter().cloned().fold(f64::INFINITY, f64::min);
    let t1 = times.iter().cloned().fold(f64::NEG_INFINITY, f64::max);
    let slot = |t: f64| ((t - t0) * args.rate).round();
    let span = t1 - t0 + 1.0 / args.rate;
    // Minute buckets holding frames (18 000 frames at 30 Hz span 599.97 s: ten, not eleven).
    let nmin = ((t1 - t0) / 60.0).floor() as usize + 1;
    // RSS sample nearest to `s` seconds into the flight, and the flight's end in that time.
    let flight_end = samples
        .last()
        .map_or(0.0, |s| s.0.duration_since(t_start).as_secs_f64())
        .min(duration_s + 5.0);
    let rss_at = |s: f64| {
        let at = t_start + Duration::from_secs_f64(s.max(0.0));
        samples
            .iter()
            .min_by_key(|x| if x.0 > at { x.0 - at } else { at - x.0 })
            .map(|x| x.1)
    };
    let mut minutes = Vec::with_capacity(nmin);
    for m in 0..nmin {
        let (a, b) = (60.0 * m as f64, (60.0 * (m + 1) as f64).min(span));
        let estimated = times
            .iter()
            .filter(|&&t| t - t0 >= a - 1e-9 && t - t0 < b - 1e-9)
            .count() as u64;
        let slots = ((b * args.rate).round() - (a * args.rate).round()).max(0.0) as u64;
        let mut lat: Vec<f64> = sent
            .iter()
            .filter(|s| s.0 - t0 >= a - 1e-9 && s.0 - t0 < b - 1e-9)
            .map(|s| s.1 - s.0)
            .collect();
        let n_sent = lat.len() as u64;
        minutes.push(SoakMinute {
            minute: m + 1,
            length_s: b - a,
            estimated,
            missed: slots.saturating_sub(estimated),
            sent: n_sent,
            latency_s: percentiles(&mut lat),
            rss_bytes: rss_at((b + (flight_end - span)).min(flight_end - 0.5)),
        });
    }
    let max_sent_age_s = sent.iter().map(|s| s.1 - s.0).fold(0.0f64, f64::max);
    let rss_start = rss_at(flight_end - span + warm_up_s(span)).unwrap_or(0);
    let rss_end = rss_at(flight_end - 0.5).unwrap_or(0);
    Ok(SoakFigures {
        duration_s,
        rate_hz: args.rate,
        rss_start_end: (rss_start, rss_end),
        rss_before,
        minutes,
        expected_frames: slot(t1) as u64 + 1,
        estimated_frames: times.len() as u64,
        daemon,
        max_sent_age_s,
        autopilot,
    })
}

fn verdict(ok: bool) -> &'static str {
    if ok {
        "met"
    } else {
        "NOT MET"
    }
}

/// The soak's printed report.
pub fn format_figures(f: &SoakFigures) -> String {
    use std::fmt::Write;
    let mb = |b: u64| b as f64 / 1e6;
    let ms = |s: f64| s * 1e3;
    let mut o = String::new();
    let _ = writeln!(
        o,
        "soak: {:.1} min at {} Hz on the mocked bench (PTY ToF x4, PTY Stewart, synthetic camera, MAVLink to the mock autopilot)",
        f.duration_s / 60.0,
        f.rate_hz
    );
    let _ = writeln!(
        o,
        "minute  frames  missed    sent  p50 ms  p99 ms  max ms  RSS MB"
    );
    for m in &f.minutes {
        let (p50, p99, mx) = m.latency_s.unwrap_or((f64::NAN, f64::NAN, f64::NAN));
        let _ = writeln!(
            o,
            "{:>6}  {:>6}  {:>6}  {:>6}  {:>6.1}  {:>6.1}  {:>6.1}  {:>6.1}",
            m.minute,
            m.estimated,
            m.missed,
            m.sent,
            ms(p50),
            ms(p99),
            ms(mx),
            m.rss_bytes.map_or(f64::NAN, mb)
        );
    }
    let g = f.rss_growth_mb();
    let _ = writeln!(
        o,
        "RSS: {:.1} MB before the flight; {:.1} MB at {:.0} s in (warmed up), {:.1} MB at the end: growth {g:+.1} MB (target < 5 MB: {})",
        mb(f.rss_before),
        mb(f.rss_start_end.0),
        warm_up_s(f.duration_s),
        mb(f.rss_start_end.1),
        verdict(g < 5.0)
    );
    let d = &f.daemon;
    let df = f.drop_fraction();
    let _ = writeln!(
        o,
        "frames: {} slots at {} Hz from the first frame to the last, {} captured, {} estimated, {} dropped by the estimator; slots not estimated {:.2} % (target < 1 %: {})",
        f.expected_frames,
        f.rate_hz,
        d.frames_captured,
        f.estimated_frames,
        d.frames_dropped,
        100.0 * df,
        verdict(df < 0.01)
    );
    match f.p99_spread() {
        Some((lo, hi)) => {
            let _ = writeln!(
                o,
                "p99 per minute vs their median: {:+.0} % … {:+.0} % (target within 20 %: {})",
                100.0 * lo,
                100.0 * hi,
                verdict(lo >= -0.2 && hi <= 0.2)
            );
        }
        None => {
            let _ = writeln!(o, "p99 per minute: fewer than two full minutes, not judged");
        }
    }
    let allowed = f.max_age_allowed_s();
    let _ = writeln!(
        o,
        "oldest target on arrival at the mock autopilot, on its clock: {:.1} ms (docs/targets.md: ≤ 2 periods = {:.1} ms: {}); the daemon's own mavlink.csv says {:.1} ms when sent; {} sent, {} refused as stale, {} suppressed",
        ms(f.autopilot.max_age_s),
        ms(allowed),
        verdict(f.oldest_verdict()),
        ms(f.max_sent_age_s),
        d.targets_sent,
        d.stale_refused,
        d.targets_suppressed
    );
    let a = &f.autopilot;
    let _ = writeln!(
        o,
        "mock autopilot: {} LANDING_TARGET received, {} older than {:.1} ms on its clock, {} from its future, {} before TIMESYNC, {} non-finite",
        a.landing_targets,
        a.stale,
        ms(allowed),
        a.future,
        a.unsynced,
        a.non_finite
    );
    o
}

/// Run `crhf bench soak`.
pub fn run(args: SoakArgs) -> anyhow::Result<()> {
    let f = soak(&args)?;
    print!("{}", format_figures(&f));
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn rss_is_read_from_proc() {
        let r = rss_bytes().expect("/proc/self/status VmRSS");
        // Grows when we touch 20 MB.
        let v = vec![1u8; 20_000_000];
        let r2 = rss_bytes().unwrap();
        assert!(v.iter().map(|&b| b as u64).sum::<u64>() == 20_000_000);
        assert!(r2 > r + 15_000_000, "{r} → {r2}");
    }

    #[test]
    fn percentiles_and_spread() {
        let mut v: Vec<f64> = (1..=100).map(|k| k as f64).collect();
        assert_eq!(percentiles(&mut v), Some((50.0, 99.0, 100.0)));
        assert_eq!(percentiles(&mut []), None);
        let minute = |p99: f64| SoakMinute {
            minute: 1,
            length_s: 60.0,
            estimated: 0,
            missed: 0,
            sent: 0,
            latency_s: Some((0.0, p99, p99)),
            rss_bytes: None,
        };
        let f = SoakFigures {
            duration_s: 180.0,
            rate_hz: 30.0,
            rss_start_end: (10_000_000, 12_500_000),
            rss_before: 9_000_000,
            minutes: vec![minute(0.040), minute(0.050), minute(0.045)],
            expected_frames: 5400,
            estimated_frames: 5346,
            daemon: DaemonReport::default(),
            max_sent_age_s: 0.05,
            autopilot: AutopilotCounts::default(),
        };
        let (lo, hi) = f.p99_spread().unwrap();
        assert!((lo + 1.0 / 9.0).abs() < 1e-9 && (hi - 1.0 / 9.0).abs() < 1e-9);
        assert!((f.drop_fraction() - 0.01).abs() < 1e-12);
        assert!((f.rss_growth_mb() - 2.5).abs() < 1e-12);
        let text = format_figures(&f);
        assert!(
            text.contains("growth +2.5 MB (target < 5 MB: met)"),
            "{text}"
        );
        // The oldest-target verdict is the mock autopilot's, whatever mavlink.csv says.
        let judged = |a: AutopilotCounts| SoakFigures {
            autopilot: a,
            ..f.clone()
        };
        let good = AutopilotCounts {
            landing_targets: 100,
            unsynced: 2,
            max_age_s: 0.04,
            ..Default::default()
        };
        assert!(judged(good).oldest_verdict());
        assert!(format_figures(&judged(good)).contains("on its clock: 40.0 ms"));
        assert!(!judged(AutopilotCounts { stale: 1, ..good }).oldest_verdict());
        assert!(!judged(AutopilotCounts { future: 1, ..good }).oldest_verdict());
        assert!(!judged(AutopilotCounts {
            max_age_s: 0.08,
            ..good
        })
        .oldest_verdict());
        assert!(!judged(AutopilotCounts {
            unsynced: 100,
            ..good
        })
        .oldest_verdict());
        assert!(!judged(AutopilotCounts::default()).oldest_verdict());
        assert!(
            text.contains("not estimated 1.00 % (target < 1 %: NOT MET)"),
            "{text}"
        );
    }

    #[test]
    fn sent_times_skip_a_torn_last_line_only() {
        let d = tempfile::tempdir().unwrap();
        let p = d.path().join("mavlink.csv");
        std::fs::write(
            &p,
            format!(
                "{}\n1.0,1.02,0,nominal\n1.1,1.1",
                crhf_daemon::recorder::MAVLINK_HEADER
            ),
        )
        .unwrap();
        assert_eq!(read_sent_times(&p).unwrap(), vec![(1.0, 1.02)]);
        std::fs::write(&p, "h\n1.0,1.02,0\n1.1,1.2,0\n").unwrap();
        assert_eq!(read_sent_times(&p).unwrap(), vec![(1.0, 1.02), (1.1, 1.2)]);
        std::fs::write(&p, "h\n1.0,x,0\n1.1,1.2,0\n").unwrap();
        let e = read_sent_times(&p).unwrap_err().to_string();
        assert!(e.contains(":2:"), "{e}");
    }

    /// A short soak on the real mocked bench: only gross bounds (the figures are the benchmark's).
    #[test]
    fn half_minute_soak_flies_and_reports() {
        let d = tempfile::tempdir().unwrap();
        let f = soak(&SoakArgs {
            minutes: 0.5,
            rate: 30.0,
            out: Some(d.path().to_path_buf()),
            autopilot: "ardupilot".into(),
            status_every: 0.0,
        })
        .unwrap();
        assert_eq!(f.minutes.len(), 1);
        assert!(f.estimated_frames as f64 > 0.5 * f.expected_frames as f64);
        assert!(f.expected_frames as f64 > 0.8 * 30.0 * 30.0);
        assert!(f.daemon.targets_sent > 0);
        // Independent of our bookkeeping: the mock autopilot received them, none non-finite.
        assert!(f.autopilot.landing_targets >= f.daemon.targets_sent * 9 / 10);
        assert_eq!(f.autopilot.non_finite, 0);
        // Gross bound only: the gate refuses at 0.9 × two periods before the send, and t_sent is
        // read after it, which a debug build on a loaded host stretches (the figure is the
        // release benchmark's).
        assert!(
            f.max_sent_age_s <= 2.0 * f.max_age_allowed_s(),
            "oldest sent {:.1} ms",
            f.max_sent_age_s * 1e3
        );
        // The same bound judged where the verdict is: at the mock autopilot, on its clock.
        assert!(f.autopilot.landing_targets > f.autopilot.unsynced);
        assert!(
            f.autopilot.max_age_s > 0.0 && f.autopilot.max_age_s <= 2.0 * f.max_age_allowed_s(),
            "oldest on arrival {:.1} ms",
            f.autopilot.max_age_s * 1e3
        );
        assert!(f.rss_start_end.0 > 0 && f.rss_growth_mb().abs() < 200.0);
        assert!(format_figures(&f).contains("minute"));
    }
}
