//! `crhf bench latency` (docs/targets.md, docs/daemon.md "Latency"): the mocked bench of
//! `crhf sim` flown in real time twice in one run, with look-ahead alignment (accuracy first)
//! and with causal alignment (latency first), on the same calibration, scene and profile.
//! Prints capture → wire latency, detection and post-detection time and the fused method's
//! accuracy of both, and ends with
//! `latency lookahead p99 <A> ms causal p99 <B> ms detection p99 <C> ms`. No paper equations.

use anyhow::Context;
use crhf_calibration::calibrate_camera::calibrate_synthetic;
use crhf_calibration::calibrate_tof::synthetic_with_camera;
use crhf_daemon::mock_bench::{fly_live_with, MockBenchArgs};
use crhf_daemon::pipeline::DaemonReport;
use crhf_estimator::align::Alignment;
use crhf_estimator::frame::EstimatorOptions;
use crhf_estimator::roi::DetectorMode;
use crhf_hw_mocks::world::RisingCamera;
use crhf_runs::report::accuracy;
use crhf_runs::rundir::{read_poses, read_truth};
use std::path::{Path, PathBuf};

/// Arguments of `crhf bench latency`.
#[derive(clap::Args, Debug, Clone)]
pub struct LatencyArgs {
    /// Seconds flown per alignment.
    #[arg(long, default_value_t = 20.0)]
    pub duration: f64,
    /// Frame rate (Hz).
    #[arg(long, default_value_t = 30.0)]
    pub rate: f64,
    /// Image size WxH (default the paper's 512x512).
    #[arg(long)]
    pub size: Option<String>,
    /// The bench flown: `ideal` (the default: an instant exposure, ranges stamped when
    /// measured) or `realistic` (`crhf sim`'s: an 8 ms exposure, late ranges, a rig off its
    /// drawing, intrinsics from calibration).
    #[arg(long, default_value = "ideal", value_parser = ["ideal", "realistic"])]
    pub bench: String,
    /// The synthetic camera's exposure (ms; default the bench's, 0 or 8): a frame exists half an
    /// exposure after its capture (mid-exposure) time, before any pipeline can start on it.
    #[arg(long)]
    pub exposure_ms: Option<f64>,
    /// Detector mode of both flights.
    #[arg(long, default_value = "roi")]
    pub detector: DetectorMode,
    /// Keep the run directories here (default: a temporary directory, removed).
    #[arg(long)]
    pub out: Option<PathBuf>,
}

/// What one flight measured.
#[derive(Debug, Clone)]
pub struct Flight {
    /// The alignment flown.
    pub alignment: Alignment,
    /// The daemon's report (latency, detection and solve percentiles).
    pub report: DaemonReport,
    /// Fused method's mean translation error norm (m) against FK truth, if scored.
    pub fused_mae_m: Option<f64>,
}

fn mock_args(a: &LatencyArgs) -> anyhow::Result<MockBenchArgs> {
    #[derive(clap::Parser)]
    struct Cli {
        #[command(flatten)]
        sim: MockBenchArgs,
    }
    let mut argv = vec![
        "latency".to_string(),
        "--duration".into(),
        format!("{}", a.duration),
        "--rate".into(),
        format!("{}", a.rate),
        "--frames-every".into(),
        "0".into(),
        "--status-every".into(),
        "0".into(),
        "--bench".into(),
        a.bench.clone(),
    ];
    if let Some(s) = &a.size {
        argv.extend([
            "--size".into(),
            s.clone(),
            "--deck".into(),
            "cluttered".into(),
        ]);
    }
    if let Some(e) = a.exposure_ms {
        argv.extend(["--exposure-ms".into(), format!("{e}")]);
    }
    use clap::Parser;
    Ok(Cli::try_parse_from(argv)?.sim)
}

fn fly(
    sim: &MockBenchArgs,
    calib: &Path,
    dir: &Path,
    alignment: Alignment,
    detector: DetectorMode,
) -> anyhow::Result<Flight> {
    if dir.exists() {
        std::fs::remove_dir_all(dir)?;
    }
    let mut opts = EstimatorOptions {
        alignment,
        ..EstimatorOptions::default()
    };
    opts.detector.mode = detector;
    let (report, _) = crhf_daemon::runtime()?.block_on(fly_live_with(sim, calib, dir, opts))?;
    let poses = read_poses(&dir.join("poses.csv"))?;
    let truth = read_truth(&dir.join("truth.csv"))?;
    let fused_mae_m = accuracy(&poses, &truth)
        .into_iter()
        .find(|m| m.method == "fused" && m.scored > 0)
        .map(|m| m.mean_t_norm);
    Ok(Flight {
        alignment,
        report,
        fused_mae_m,
    })
}

/// Fly both alignments; the flights in the order look-ahead, causal.
pub fn measure(a: &LatencyArgs, out: &Path) -> anyhow::Result<[Flight; 2]> {
    let sim = mock_args(a)?;
    let cal_dir = out.join("tof_calibration");
    if cal_dir.exists() {
        std::fs::remove_dir_all(&cal_dir)?;
    }
    // The intrinsics as `crhf sim` has them: through a camera calibration on the realistic
    // bench, the simulator's own on the ideal one.
    let camera = if sim.scene.realistic() {
        eprintln!("latency [0/3]: camera calibration (20 synthetic chessboard views)");
        let lens = sim.scene.world_config()?.camera;
        let dir = out.join("camera_calibration");
        if dir.exists() {
            std::fs::remove_dir_all(&dir)?;
        }
        Some(calibrate_synthetic(&dir, lens, sim.scene.seed)?.0)
    } else {
        None
    };
    eprintln!("latency [1/3]: ToF calibration (synthetic rise over the four pads)");
    // Stepped on the realistic bench, as `crhf sim` calibrates, so the tables carry no lag.
    let rise = RisingCamera {
        steps: sim.scene.calibration_steps(),
        ..RisingCamera::default()
    };
    let calib_path = synthetic_with_camera(&cal_dir, &sim.scene, rise, camera)?;
    eprintln!(
        "latency [2/3]: {} s at {} Hz in real time, look-ahead alignment",
        a.duration, a.rate
    );
    let look = fly(
        &sim,
        &calib_path,
        &out.join("lookahead"),
        Alignment::Lookahead,
        a.detector,
    )?;
    eprintln!("latency [3/3]: the same, causal alignment");
    let causal = fly(
        &sim,
        &calib_path,
        &out.join("causal"),
        Alignment::Causal,
        a.detector,
    )?;
    Ok([look, causal])
}

fn ms(v: Option<(f64, f64, f64)>, k: usize) -> f64 {
    v.map_or(f64::NAN, |p| [p.0, p.1, p.2][k] * 1e3)
}

/// Run `crhf bench latency`.
pub fn run(a: LatencyArgs) -> anyhow::Result<()> {
    let (out, temporary) = match &a.out {
        Some(d) => (d.clone(), false),
        None => (
            std::env::temp_dir().join(format!("crhf-latency-{}", std::process::id())),
            true,
        ),
    };
    std::fs::create_dir_all(&out).with_context(|| format!("creating {}", out.display()))?;
    let result = measure(&a, &out);
    if temporary {
        let _ = std::fs::remove_dir_all(&out);
    }
    let flights = result?;
    for f in &flights {
        let r = &f.report;
        println!(
            "{:?}: {} frames, {} sent | capture → wire p50 {:.1} ms p99 {:.1} ms max {:.1} ms | detection p50 {:.2} ms p99 {:.2} ms | after detection p50 {:.2} ms p99 {:.2} ms | fused MAE {}",
            f.alignment,
            r.frames_estimated,
            r.targets_sent,
            ms(r.latency_s, 0),
            ms(r.latency_s, 1),
            ms(r.latency_s, 2),
            ms(r.detection_s, 0),
            ms(r.detection_s, 1),
            ms(r.solve_s, 0),
            ms(r.solve_s, 1),
            f.fused_mae_m
                .map_or("n/a".into(), |m| format!("{:.2} mm", m * 1e3)),
        );
    }
    let [look, causal] = &flights;
    if let (Some(l), Some(c)) = (look.fused_mae_m, causal.fused_mae_m) {
        println!(
            "fused MAE causal / look-ahead {:.3} (target ≤ 1.15); targets (docs/targets.md): causal p99 ≤ detection p99 + 3 ms",
            c / l
        );
    }
    let det_p99 = ms(causal.report.detection_s, 1).max(ms(look.report.detection_s, 1));
    // The camera's part: a frame exists once its exposure has ended, half an exposure after its
    // capture (mid-exposure) time; the synthetic sensor hands it over then (it reads out at once).
    println!(
        "camera delivery (capture → arrival): lookahead p50 {:.1} ms p99 {:.1} ms causal p50 {:.1} ms p99 {:.1} ms (exposure {:.1} ms: its half comes before any pipeline)",
        ms(look.report.delivery_s, 0),
        ms(look.report.delivery_s, 1),
        ms(causal.report.delivery_s, 0),
        ms(causal.report.delivery_s, 1),
        mock_args(&a)?.scene.world_config()?.render.exposure_s * 1e3,
    );
    // What the pipeline adds after the camera hands a frame over.
    println!(
        "from frame arrival: lookahead p99 {:.1} ms causal p99 {:.1} ms (causal − detection p99 {:+.1} ms; target ≤ +3 ms)",
        ms(look.report.arrival_latency_s, 1),
        ms(causal.report.arrival_latency_s, 1),
        ms(causal.report.arrival_latency_s, 1) - det_p99
    );
    println!(
        "latency lookahead p99 {:.1} ms causal p99 {:.1} ms detection p99 {:.1} ms",
        ms(look.report.latency_s, 1),
        ms(causal.report.latency_s, 1),
        det_p99
    );
    Ok(())
}
