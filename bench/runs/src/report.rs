//! `crhf report RUN`: accuracy of every method in poses.csv against truth.csv, per axis, in the
//! paper's Table 5 layout (mean absolute error in mm and degrees), with max errors and coverage.

use crate::rundir::{read_poses, read_truth, PoseRow, RangeRow, TruthRow};
use crhf_estimator::pose::euler_error;
use crhf_estimator::Pose;
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

/// Arguments of `crhf report`.
#[derive(clap::Args, Debug)]
pub struct ReportArgs {
    /// Run directory with truth.csv.
    pub run: PathBuf,
    /// Poses to score (default RUN/poses.csv).
    #[arg(long)]
    pub poses: Option<PathBuf>,
    /// Directory for the figures and index.html (default RUN/report).
    #[arg(long, conflicts_with = "no_plots")]
    pub plots: Option<PathBuf>,
    /// Print the table only; draw no figures.
    #[arg(long)]
    pub no_plots: bool,
    /// For a calibration run: the calib.toml / camera.toml to draw (default RUN/calib.toml or
    /// RUN/camera.toml).
    #[arg(long)]
    pub calib: Option<PathBuf>,
}

/// Per-axis accuracy of one method.
#[derive(Debug, Clone, PartialEq)]
pub struct MethodAccuracy {
    /// Method name.
    pub method: String,
    /// Frames with a row for this method.
    pub frames: usize,
    /// Frames with a valid pose that could be scored.
    pub scored: usize,
    /// Mean absolute error x, y, z (m).
    pub mae_t: [f64; 3],
    /// Mean absolute error roll, pitch, yaw (rad).
    pub mae_r: [f64; 3],
    /// Max absolute error x, y, z (m).
    pub max_t: [f64; 3],
    /// Max absolute error roll, pitch, yaw (rad).
    pub max_r: [f64; 3],
    /// Mean translation error norm (m).
    pub mean_t_norm: f64,
    /// Max tilt error: angle between estimated and true tag normals (rad).
    pub max_tilt: f64,
}

impl MethodAccuracy {
    /// Fraction of frames with a scored pose.
    pub fn coverage(&self) -> f64 {
        self.scored as f64 / self.frames.max(1) as f64
    }
}

/// Truth at `t`: the nearest sample within 1 ms, else linear/slerp interpolation inside the span.
pub fn truth_at(truth: &[TruthRow], t: f64) -> Option<Pose> {
    if truth.is_empty() {
        return None;
    }
    let i = truth.partition_point(|r| r.t_s < t);
    let near = |k: usize| {
        truth
            .get(k)
            .filter(|r| (r.t_s - t).abs() <= 1e-3)
            .map(|r| r.pose)
    };
    if let Some(p) = near(i).or_else(|| i.checked_sub(1).and_then(near)) {
        return Some(p);
    }
    if i == 0 || i >= truth.len() {
        return None;
    }
    let (a, b) = (&truth[i - 1], &truth[i]);
    let f = (t - a.t_s) / (b.t_s - a.t_s);
    let tr = a
        .pose
        .translation
        .vector
        .lerp(&b.pose.translation.vector, f);
    let rot = a.pose.rotation.slerp(&b.pose.rotation, f);
    Some(Pose::from_parts(tr.into(), rot))
}

/// Score every method of `poses` against `truth`.
/// [`accuracy`] on the common frame set: only the frames where every method of `poses` has a
/// valid row claiming all six axes (no `plane_only`), so methods are compared on the same
/// frames (a method valid only on easy frames cannot look better for it).
pub fn accuracy_common(poses: &[PoseRow], truth: &[TruthRow]) -> Vec<MethodAccuracy> {
    let methods: std::collections::BTreeSet<&str> =
        poses.iter().map(|p| p.method.as_str()).collect();
    let mut good: BTreeMap<u64, usize> = BTreeMap::new();
    for p in poses {
        if p.valid && p.pose.is_some() && p.mode.as_deref() != Some("plane_only") {
            *good.entry(p.frame).or_default() += 1;
        }
    }
    let keep: Vec<PoseRow> = poses
        .iter()
        .filter(|p| good.get(&p.frame) == Some(&methods.len()))
        .cloned()
        .collect();
    accuracy(&keep, truth)
}

/// Per-method accuracy of `poses` against `truth` (valid rows with a truth sample near them).
pub fn accuracy(poses: &[PoseRow], truth: &[TruthRow]) -> Vec<MethodAccuracy> {
    let mut by: BTreeMap<String, MethodAccuracy> = BTreeMap::new();
    // Per method: sums of |error| per axis (x, y, z, roll, pitch, yaw), scored rows per axis,
    // and the translation-norm sum over rows that claim all six axes.
    let mut sums: BTreeMap<String, ([f64; 6], [usize; 6], f64, usize)> = BTreeMap::new();
    for r in poses {
        let a = by
            .entry(r.method.clone())
            .or_insert_with(|| MethodAccuracy {
                method: r.method.clone(),
                frames: 0,
                scored: 0,
                mae_t: [0.0; 3],
                mae_r: [0.0; 3],
                max_t: [0.0; 3],
                max_r: [0.0; 3],
                mean_t_norm: 0.0,
                max_tilt: 0.0,
            });
        a.frames += 1;
        let (Some(p), true) = (r.pose, r.valid) else {
            continue;
        };
        let Some(t) = truth_at(truth, r.t_s) else {
            continue;
        };
        a.scored += 1;
        // A `plane_only` row (tag lost) claims z, roll and pitch only; x, y, yaw are predictions.
        let plane_only = r.mode.as_deref() == Some("plane_only");
        let claimed = |k: usize| !plane_only || (2..=4).contains(&k);
        let dt = p.translation.vector - t.translation.vector;
        let dr = euler_error(&p.rotation, &t.rotation);
        let nz = p.rotation * nalgebra::Vector3::z();
        let tz = t.rotation * nalgebra::Vector3::z();
        a.max_tilt = a.max_tilt.max(nz.angle(&tz));
        let s = sums
            .entry(r.method.clone())
            .or_insert(([0.0; 6], [0; 6], 0.0, 0));
        for k in 0..3 {
            if claimed(k) {
                s.0[k] += dt[k].abs();
                s.1[k] += 1;
                a.max_t[k] = a.max_t[k].max(dt[k].abs());
            }
            if claimed(k + 3) {
                s.0[k + 3] += dr[k].abs();
                s.1[k + 3] += 1;
                a.max_r[k] = a.max_r[k].max(dr[k].abs());
            }
        }
        if !plane_only {
            s.2 += dt.norm();
            s.3 += 1;
        }
    }
    for (m, a) in by.iter_mut() {
        if let Some(s) = sums.get(m) {
            let mean = |k: usize| s.0[k] / s.1[k].max(1) as f64;
            for k in 0..3 {
                a.mae_t[k] = mean(k);
                a.mae_r[k] = mean(k + 3);
            }
            a.mean_t_norm = s.2 / s.3.max(1) as f64;
        }
    }
    // Paper order first: crhf, atda, then fused and anything else.
    let order = |m: &str| match m {
        "crhf" => 0,
        "atda" => 1,
        "fused" => 2,
        _ => 3,
    };
    let mut v: Vec<MethodAccuracy> = by.into_values().collect();
    v.sort_by_key(|a| (order(&a.method), a.method.clone()));
    v
}

/// The accuracy table as text (the paper's Table 5 layout plus max errors and coverage).
/// Rows flagged `plane_only` are scored on z, roll and pitch only (what they claim).
pub fn format_table(acc: &[MethodAccuracy]) -> String {
    let mut s = String::new();
    s.push_str("            mean absolute error                         | max absolute error\n");
    s.push_str(
        "method   x mm    y mm    z mm   roll °  pitch °  yaw °  |  x mm    y mm    z mm   roll °  pitch °  yaw °  | coverage\n",
    );
    for a in acc {
        let mm = |v: f64| v * 1000.0;
        let dg = f64::to_degrees;
        s.push_str(&format!(
            "{:<6} {:>6.3}  {:>6.3}  {:>6.3}  {:>6.3}  {:>6.3}  {:>6.3}  | {:>6.2}  {:>6.2}  {:>6.2}  {:>6.2}  {:>6.2}  {:>6.2}  | {:>5.1}% ({}/{})\n",
            a.method,
            mm(a.mae_t[0]),
            mm(a.mae_t[1]),
            mm(a.mae_t[2]),
            dg(a.mae_r[0]),
            dg(a.mae_r[1]),
            dg(a.mae_r[2]),
            mm(a.max_t[0]),
            mm(a.max_t[1]),
            mm(a.max_t[2]),
            dg(a.max_r[0]),
            dg(a.max_r[1]),
            dg(a.max_r[2]),
            100.0 * a.coverage(),
            a.scored,
            a.frames
        ));
    }
    s
}

/// Score a run's poses file against its truth.
pub fn report(run: &Path, poses: Option<&Path>) -> anyhow::Result<Vec<MethodAccuracy>> {
    let (poses, truth) = load(run, poses)?;
    Ok(accuracy(&poses, &truth))
}

/// Read a run's poses file (default RUN/poses.csv) and its truth.csv.
pub fn load(run: &Path, poses: Option<&Path>) -> anyhow::Result<(Vec<PoseRow>, Vec<TruthRow>)> {
    let tp = run.join("truth.csv");
    if !tp.exists() {
        return Err(
            crate::rundir::RunDirError::file(&tp, "missing, so accuracy cannot be scored").into(),
        );
    }
    let truth = read_truth(&tp)?;
    let pp = poses
        .map(Path::to_path_buf)
        .unwrap_or_else(|| run.join("poses.csv"));
    if !pp.exists() {
        return Err(crate::rundir::RunDirError::file(
            &pp,
            format!(
                "missing: no poses (run `crhf replay {}` first)",
                run.display()
            ),
        )
        .into());
    }
    let poses = read_poses(&pp)?;
    Ok((poses, truth))
}

/// What a run without truth can say: validity per method, the fused estimate's mode timeline,
/// what went on the wire and its capture → wire latency (mavlink.csv), ToF rate and dropouts per
/// sensor (ranges.csv).
pub fn flight_summary(run: &Path, poses: &[PoseRow]) -> anyhow::Result<String> {
    use std::fmt::Write as _;
    let mut s = String::new();
    let mut methods: Vec<&str> = poses.iter().map(|p| p.method.as_str()).collect();
    methods.sort();
    methods.dedup();
    let _ = writeln!(s, "Estimates (poses.csv):");
    for m in &methods {
        let rows: Vec<&PoseRow> = poses.iter().filter(|p| p.method == *m).collect();
        let valid = rows.iter().filter(|p| p.valid).count();
        let _ = writeln!(
            s,
            "  {m:<6} {valid:>6} valid of {:>6} frames ({:.1} %)",
            rows.len(),
            100.0 * valid as f64 / rows.len().max(1) as f64
        );
    }
    // The fused estimate's mode timeline: each change, and time per mode.
    let mut fused: Vec<&PoseRow> = poses.iter().filter(|p| p.method == "fused").collect();
    fused.sort_by(|a, b| a.t_s.total_cmp(&b.t_s));
    let mode_of = |p: &PoseRow| -> String {
        match (&p.mode, p.valid) {
            (Some(m), true) if !m.is_empty() => m.clone(),
            (_, true) => "valid".into(),
            (_, false) => "invalid".into(),
        }
    };
    let mut per_mode: BTreeMap<String, usize> = BTreeMap::new();
    let mut changes = Vec::new();
    let mut last: Option<String> = None;
    for p in &fused {
        let m = mode_of(p);
        *per_mode.entry(m.clone()).or_default() += 1;
        if last.as_ref() != Some(&m) {
            changes.push(format!("{:>9.3} s  frame {:>6}  {m}", p.t_s, p.frame));
            last = Some(m);
        }
    }
    let _ = writeln!(
        s,
        "\nFused mode / validity timeline ({} changes):",
        changes.len()
    );
    for c in changes.iter().take(50) {
        let _ = writeln!(s, "  {c}");
    }
    if changes.len() > 50 {
        let _ = writeln!(s, "  … {} more", changes.len() - 50);
    }
    for (m, n) in &per_mode {
        let _ = writeln!(s, "  {m:<12} {n:>6} frames");
    }
    let mp = run.join("mavlink.csv");
    if mp.exists() {
        let sent = crate::mcap_export::mavlink_csv::read_mavlink(&mp)?;
        let _ = writeln!(
            s,
            "\nSent to the autopilot (mavlink.csv): {} LANDING_TARGET",
            sent.len()
        );
        let mut by: BTreeMap<&str, usize> = BTreeMap::new();
        for r in &sent {
            *by.entry(r.degradation.as_str()).or_default() += 1;
        }
        for (d, n) in &by {
            let _ = writeln!(s, "  {d:<12} {n:>6}");
        }
        let mut lat: Vec<f64> = sent
            .iter()
            .map(|r| (r.t_sent_s - r.t_capture_s) * 1e3)
            .collect();
        lat.sort_by(f64::total_cmp);
        if !lat.is_empty() {
            let q = |f: f64| lat[((lat.len() - 1) as f64 * f).round() as usize];
            let _ = writeln!(
                s,
                "  capture → wire latency: p50 {:.1} ms, p90 {:.1} ms, p99 {:.1} ms, max {:.1} ms",
                q(0.5),
                q(0.9),
                q(0.99),
                q(1.0)
            );
            let _ = writeln!(s, "  latency histogram (5 ms bins):");
            let mut bins = [0usize; 21];
            for v in &lat {
                bins[((v / 5.0).max(0.0) as usize).min(20)] += 1;
            }
            let peak = bins.iter().copied().max().unwrap_or(1).max(1);
            for (i, n) in bins.iter().enumerate().filter(|(_, n)| **n > 0) {
                let label = if i == 20 {
                    "≥ 100 ms".to_string()
                } else {
                    format!("{:>3}–{:<3} ms", i * 5, i * 5 + 5)
                };
                let bar = "#".repeat((40 * n).div_ceil(peak));
                let _ = writeln!(s, "    {label:>11} {n:>6} {bar}");
            }
        }
    } else {
        let _ = writeln!(s, "\nNothing sent (no mavlink.csv).");
    }
    let rp = run.join("ranges.csv");
    if rp.exists() {
        let ranges = crate::rundir::read_ranges(&rp, 0)?;
        let (t0, t1) = ranges
            .iter()
            .fold((f64::INFINITY, f64::NEG_INFINITY), |(a, b), r| {
                (a.min(r.t_s), b.max(r.t_s))
            });
        let span = (t1 - t0).max(1e-9);
        let mut sensors: Vec<u8> = ranges.iter().map(|r| r.sensor).collect();
        sensors.sort();
        sensors.dedup();
        let _ = writeln!(s, "\nToF (ranges.csv, {span:.1} s):");
        let _ = writeln!(
            s,
            "  sensor  readings  rate (Hz)  dropouts  longest gap (s)"
        );
        for k in sensors {
            let rows: Vec<&RangeRow> = ranges.iter().filter(|r| r.sensor == k).collect();
            let good: Vec<f64> = rows
                .iter()
                .filter(|r| r.d_m.is_some())
                .map(|r| r.t_s)
                .collect();
            let gap = good.windows(2).map(|w| w[1] - w[0]).fold(0.0f64, f64::max);
            let _ = writeln!(
                s,
                "  {k:>6}  {:>8}  {:>9.1}  {:>8}  {gap:>15.3}",
                rows.len(),
                good.len() as f64 / span,
                rows.len() - good.len()
            );
        }
    }
    Ok(s)
}

/// The report's title: the run directory's name.
fn run_title(run: &Path) -> String {
    run.file_name()
        .map(|n| n.to_string_lossy().into_owned())
        .unwrap_or_else(|| run.display().to_string())
}

/// Run `crhf report`.
pub fn run(args: ReportArgs) -> anyhow::Result<()> {
    // Calibration runs get the calibration report (pixel tables, per-view errors).
    let kind = crate::report_calib::run_kind(&args.run)?;
    if kind != crate::rundir::RunKind::Flight {
        for f in crate::report_calib::report_calibration(
            &args.run,
            kind,
            args.calib.as_deref(),
            args.plots.as_deref(),
            args.no_plots,
        )? {
            println!("wrote {}", f.display());
        }
        return Ok(());
    }
    if !args.run.join("truth.csv").exists() {
        // A real landing has no truth: what the estimators did, what was sent, how the sensors were.
        let pp = args
            .poses
            .clone()
            .unwrap_or_else(|| args.run.join("poses.csv"));
        let poses = read_poses(&pp)?;
        let summary = flight_summary(&args.run, &poses)?;
        print!("{summary}");
        if args.no_plots {
            return Ok(());
        }
        let dir = args
            .plots
            .clone()
            .unwrap_or_else(|| args.run.join("report"));
        let title = run_title(&args.run);
        let pb = crate::progress::bar(1, "drawing figures");
        let files =
            crate::report_plots::write_report_without_truth(&dir, &title, &poses, &summary)?;
        pb.inc(1);
        pb.finish_and_clear();
        for f in files {
            println!("wrote {}", f.display());
        }
        return Ok(());
    }
    let (poses, truth) = load(&args.run, args.poses.as_deref())?;
    let table = format_table(&accuracy(&poses, &truth));
    print!("{table}");
    if args.no_plots {
        return Ok(());
    }
    let dir = args.plots.unwrap_or_else(|| args.run.join("report"));
    let title = run_title(&args.run);
    let pb = crate::progress::bar(1, "drawing figures");
    let files = crate::report_plots::write_report(&dir, &title, &poses, &truth, &table)?;
    pb.inc(1);
    pb.finish_and_clear();
    for f in files {
        println!("wrote {}", f.display());
    }
    Ok(())
}
