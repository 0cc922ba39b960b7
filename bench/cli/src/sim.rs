//! `crhf sim`: the whole bench in one process, no hardware, no config. A ToF calibration run
//! (synthesised), calibration, then the live daemon against the mocks — PTY ToF sensors and a PTY
//! Stewart controller driven by the real drivers, the renderer drawing the deck where the Stewart
//! mock's legs put it, MAVLink to a loopback UDP peer — flying the built-in dynamic-deck profile,
//! then the accuracy table against FK truth. `--offline` keeps the earlier all-synthetic flight.

use crhf_calibration::calibrate_tof::{calibrate, TofCalibArgs};
use crhf_daemon::mock_bench::{fly_live, record_tof_calibration_live, MockBenchArgs, LIVE_RISE_S};
use crhf_daemon::pipeline::DaemonReport;
use crhf_hw_mocks::world::{RisingCamera, SineDeck};
use crhf_runs::calib::print_summary;
use crhf_runs::report::{accuracy, format_table, MethodAccuracy};
use crhf_runs::rundir::{read_poses, read_truth};
use crhf_runs::synth::dynamic_deck;
use std::path::PathBuf;

/// Arguments of `crhf sim`.
#[derive(clap::Args, Debug, Clone)]
pub struct SimArgs {
    /// Output directory (holds `tof_calibration/`, `flight/`, `report.txt`).
    #[arg(long, default_value = "sim-out")]
    pub out: PathBuf,
    /// The earlier all-synthetic flight (rendered and replayed offline, no devices).
    #[arg(long)]
    pub offline: bool,
    /// Empty `tof_calibration/` and `flight/` of an earlier run first (else they are refused).
    #[arg(long)]
    pub force: bool,
    /// The mocked bench: profile, height, MAVLink, fault drills, scene.
    #[command(flatten)]
    pub bench: MockBenchArgs,
    /// The guided live ToF calibration instead of the scripted rise (`--calibrate-live`).
    #[command(flatten)]
    pub live_cal: crhf_calibration::calibrate_tof_live::SimLiveArgs,
}

/// What `crhf sim` measured.
pub struct SimOutcome {
    /// Accuracy per method.
    pub accuracy: Vec<MethodAccuracy>,
    /// Frames flown.
    pub frames: usize,
    /// The live daemon's report (`None` with `--offline`).
    pub daemon: Option<DaemonReport>,
    /// LANDING_TARGETs the loopback peer received (`None` with `--mavlink` or `--offline`).
    pub peer_landing_targets: Option<u64>,
}

/// The realistic bench's camera calibration: chessboard views through the simulator's real lens
/// (synthesised), calibrated; the intrinsics every later step uses (`camera.toml`).
fn calibrate_camera(args: &SimArgs, dir: &std::path::Path) -> anyhow::Result<PathBuf> {
    let lens = args.bench.scene.world_config()?.camera;
    eprintln!(
        "[0/4] camera calibration: 20 chessboard views through the simulated lens ({}x{})",
        lens.width, lens.height
    );
    let (out, outcome) =
        crhf_calibration::calibrate_camera::calibrate_synthetic(dir, lens, args.bench.scene.seed)?;
    let c = &outcome.calibration;
    let drawn = args.bench.scene.nominal_camera()?;
    eprintln!(
        "      fx {:.2} fy {:.2} cx {:.2} cy {:.2} (the drawing says {:.2} {:.2} {:.2} {:.2}), RMS {:.3} px",
        c.camera.fx, c.camera.fy, c.camera.cx, c.camera.cy, drawn.fx, drawn.fy, drawn.cx, drawn.cy, c.rms_px
    );
    Ok(out)
}

/// " in N steps" for a stepped rise, nothing at constant speed.
fn in_steps(rise: &RisingCamera) -> String {
    match rise.steps {
        0 => String::new(),
        n => format!(" in {n} steps"),
    }
}

/// Run the simulated bench and return its accuracy.
pub fn simulate(args: &SimArgs) -> anyhow::Result<SimOutcome> {
    // The realistic bench unless --bench says otherwise (docs/fusion.md, "The realistic bench").
    let mut args = args.clone();
    args.bench.scene = args.bench.scene.with_default_bench("realistic");
    let args = &args;
    std::fs::create_dir_all(&args.out)?;
    let cam_dir = args.out.join("camera_calibration");
    let cal_dir = args.out.join("tof_calibration");
    let flight_dir = args.out.join("flight");
    for d in [&cam_dir, &cal_dir, &flight_dir] {
        crhf_runs::rundir::prepare_run_dir(d, args.force)?;
    }
    // The intrinsics: through calibration on the realistic bench, the simulator's own on the
    // ideal one (run.toml states them).
    let camera_file = if args.bench.scene.realistic() {
        Some(calibrate_camera(args, &cam_dir)?)
    } else {
        None
    };
    let calib_path = cal_dir.join("calib.toml");
    // Stepped on the realistic bench, so the calibration tells its ToF latency.
    let rise = RisingCamera {
        steps: args.bench.scene.calibration_steps(),
        ..RisingCamera::default()
    };
    if args.live_cal.calibrate_live {
        crhf_calibration::calibrate_tof_live::sim_steps_1_2(
            &args.bench,
            &args.live_cal,
            &cal_dir,
            &calib_path,
            camera_file.as_deref(),
        )?;
    } else if args.offline {
        eprintln!(
            "[1/4] ToF calibration run (offline): camera rising 0.3 → 2.0 m{} over the four pads",
            in_steps(&rise)
        );
        crhf_runs::synth::tof_calibration_timed(
            &cal_dir,
            &args.bench.scene,
            &args.bench.timing,
            rise,
        )?;
    } else {
        eprintln!(
            "[1/4] ToF calibration run through the mocked bench: camera rising 0.3 → 2.0 m over {LIVE_RISE_S} s{} above the four pads, PTY ToF ×4",
            in_steps(&rise)
        );
        // Slower than the offline rise: live ToF stamps carry the host's scheduling jitter, and
        // a slow camera turns milliseconds of it into fractions of a millimetre.
        let rise = RisingCamera {
            duration_s: LIVE_RISE_S,
            ..rise
        };
        let r = crhf_daemon::runtime()?.block_on(record_tof_calibration_live(
            &args.bench,
            &cal_dir,
            rise,
        ))?;
        eprintln!(
            "      {} frames, {} range readings recorded",
            r.record.as_ref().map(|x| x.frames).unwrap_or(0),
            r.record.as_ref().map(|x| x.ranges).unwrap_or(0)
        );
    }
    if !args.live_cal.calibrate_live {
        eprintln!("[2/4] calibrating ToF → pixel tables");
        let calib_args = TofCalibArgs {
            camera: camera_file.clone(),
            ..TofCalibArgs::for_run(&cal_dir)
        };
        let calib = calibrate(&calib_args)?;
        calib.save(&calib_path)?;
        print_summary(&calib);
    }
    let poses_path = flight_dir.join("poses.csv");
    let (frames, daemon, peer) = if args.offline {
        let duration = args.bench.duration.unwrap_or(SineDeck::BUILTIN_DURATION_S);
        eprintln!(
            "[3/4] flight (offline): built-in dynamic deck at {:.2} m for {:.0} s at {} Hz",
            args.bench.height, duration, args.bench.scene.rate
        );
        let frames = crhf_runs::synth::flight_timed(
            &flight_dir,
            &args.bench.scene,
            &args.bench.timing,
            Box::new(dynamic_deck(args.bench.height, 1.0)),
            duration,
            format!(
                "crhf sim: built-in dynamic deck at {} m, seed {}",
                args.bench.height, args.bench.scene.seed
            ),
        )?;
        eprintln!("[4/4] replaying {frames} frames through the estimator");
        // The options the live bench would fly with (the beams' footprint angle told), kept
        // beside the flight as a live recording keeps them.
        let est_path = flight_dir.join("estimator.toml");
        crhf_runs::rundir::write_toml(&est_path, &args.bench.estimator_options())?;
        let s = crhf_runs::replay::replay_to_file(
            &flight_dir,
            Some(&calib_path),
            Some(&est_path),
            &poses_path,
            crhf_runs::replay::default_threads(),
        )?;
        if let Some(line) = s.tof_latency.describe(true) {
            eprintln!("      flight: {line}");
        }
        (frames, None, None)
    } else {
        eprintln!(
            "[3/4] flight: the daemon on the mocked bench (PTY ToF ×4, PTY Stewart, synthetic camera at {} Hz, MAVLink {})",
            args.bench.scene.rate,
            args.bench.mavlink.as_deref().unwrap_or("to a loopback peer")
        );
        let (report, peer) =
            crhf_daemon::runtime()?.block_on(fly_live(&args.bench, &calib_path, &flight_dir))?;
        eprint!("{report}");
        if let Some(n) = peer {
            eprintln!("loopback peer received {n} LANDING_TARGET messages");
        }
        eprintln!("[4/4] scoring the recorded poses against FK truth");
        (report.frames_estimated as usize, Some(report), peer)
    };
    let poses = read_poses(&poses_path)?;
    let truth = read_truth(&flight_dir.join("truth.csv"))?;
    let acc = accuracy(&poses, &truth);
    let table = format_table(&acc);
    let detected = poses
        .iter()
        .filter(|p| p.method == "atda" && p.valid)
        .count();
    println!(
        "\nAccuracy against ground truth ({frames} frames, tag detected in {:.1}%):",
        100.0 * detected as f64 / frames.max(1) as f64
    );
    print!("{table}");
    std::fs::write(args.out.join("report.txt"), &table)?;
    // The runs as MCAP (Foxglove): the live recorder wrote the flight's at close; the calibration
    // run's is written again now that its calib.toml is beside it.
    let offline_flight = args.offline.then_some(&flight_dir);
    for d in std::iter::once(&cal_dir).chain(offline_flight) {
        crhf_runs::mcap_export::write_beside(d);
    }
    for d in [&cal_dir, &flight_dir] {
        let m = d.join("run.mcap");
        if m.exists() {
            println!("MCAP (open in Foxglove): {}", m.display());
        }
    }
    // The flight's and the calibration's reports (figures are not fatal: a host without fonts).
    let flight_report = flight_dir.join("report");
    let reports = [
        crhf_runs::report_plots::write_report(&flight_report, "flight", &poses, &truth, &table),
        crhf_runs::report_calib::report_calibration(
            &cal_dir,
            crhf_runs::rundir::RunKind::TofCalibration,
            Some(&calib_path),
            None,
            false,
        ),
    ];
    for (what, r) in ["flight", "calibration"].into_iter().zip(reports) {
        match r {
            Ok(files) => {
                if let Some(i) = files.iter().find(|f| f.ends_with("index.html")) {
                    println!("report ({what}): {}", i.display());
                }
            }
            Err(e) => eprintln!("warning: {what} report: {e:#}"),
        }
    }
    println!("\nrun directories and report in {}", args.out.display());
    Ok(SimOutcome {
        accuracy: acc,
        frames,
        daemon,
        peer_landing_targets: peer,
    })
}

/// Run `crhf sim`.
pub fn run(args: SimArgs) -> anyhow::Result<()> {
    simulate(&args).map(|_| ())
}
