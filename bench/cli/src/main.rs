//! `crhf`: the CRHF bench driver and MAVLink bridge (README.md).
//! One binary, one subcommand per job; `--help` on each.

use clap::{Parser, Subcommand};
use crhf_calibration::{calibrate_camera, calibrate_tof, validate};
use crhf_cli::{profile_cmd, sim};
use crhf_daemon as daemon;
use crhf_daemon::replay_stream as replay;
use crhf_devices::probe;
use crhf_runs::{mcap_export, report, synth};
use std::process::ExitCode;

/// CRHF: camera and range-sensor fusion for landing on moving platforms.
#[derive(Parser, Debug)]
#[command(name = "crhf", version, about, long_about = None)]
struct Cli {
    /// Log filter (tracing `EnvFilter` syntax), e.g. `info` or `crhf_daemon=debug`.
    #[arg(long, global = true, default_value = "info", env = "CRHF_LOG")]
    log: String,
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand, Debug)]
enum Command {
    /// The whole bench in one process against the mocks: calibrate, fly, report.
    Sim(sim::SimArgs),
    /// The live daemon on real devices: capture, range, estimate, stream, fly, record.
    Run(daemon::RunArgs),
    /// Write a synthetic run directory (docs/run-directory.md) from the renderer.
    Synth(synth::SynthArgs),
    /// Calibrate the camera (chessboard) or the ToF–camera rig (colour pads).
    #[command(subcommand)]
    Calibrate(CalibrateCmd),
    /// Offline estimation over a run directory → poses.csv.
    Replay(replay::ReplayArgs),
    /// Accuracy table (paper's Table 5 layout) for a run with truth.
    Report(report::ReportArgs),
    /// Write RUN/run.mcap (Foxglove's well-known schemas) from any run directory.
    Export(mcap_export::ExportArgs),
    /// Fly a profile, score against FK truth, PASS/FAIL per axis against `[validate]` (exit 3 on FAIL).
    Validate(validate::ValidateArgs),
    /// Check a device on the bench.
    #[command(subcommand)]
    Probe(ProbeCli),
    /// Motion profiles: dry-run against the workspace, plot.
    #[command(subcommand)]
    Profile(profile_cmd::ProfileCmd),
    /// Benchmarks of docs/targets.md.
    #[command(subcommand)]
    Bench(crhf_cli::benchmarks::BenchCmd),
}

/// `crhf probe`: the camera here, the ToF sensors and the controller in crhf-devices' probe.
#[derive(Subcommand, Debug)]
enum ProbeCli {
    /// List a V4L2 camera's formats, sizes and rates; grab frames: fps, jitter, timestamp source.
    Camera(crhf_devices::probe_camera::CameraArgs),
    #[command(flatten)]
    Device(probe::ProbeCmd),
}

#[derive(Subcommand, Debug)]
enum CalibrateCmd {
    /// Camera intrinsics from chessboard views → camera.toml.
    Camera(calibrate_camera::CameraCalibArgs),
    /// ToF sensor → pixel tables from colour pads → calib.toml.
    Tof(calibrate_tof::TofCalibCli),
}

fn main() -> ExitCode {
    let cli = Cli::parse();
    crhf_cli::logging::init(&cli.log);
    let result = match cli.command {
        Command::Sim(a) => sim::run(a),
        Command::Run(a) => daemon::run(a, crhf_calibration::SECTIONS),
        Command::Synth(a) => synth::run(a),
        Command::Calibrate(CalibrateCmd::Camera(a)) => calibrate_camera::run(a),
        Command::Calibrate(CalibrateCmd::Tof(a)) => calibrate_tof::run(a),
        Command::Replay(a) => replay::run(a),
        Command::Report(a) => report::run(a),
        Command::Export(a) => mcap_export::run(a),
        Command::Validate(a) => validate::run(a),
        Command::Probe(ProbeCli::Camera(a)) => crhf_devices::probe_camera::run(a),
        Command::Probe(ProbeCli::Device(c)) => probe::run(c),
        Command::Profile(c) => profile_cmd::run(c),
        Command::Bench(c) => crhf_cli::benchmarks::run(c),
    };
    match result {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("crhf: error: {e:#}");
            ExitCode::from(crhf_cli::exit_code_for(&e))
        }
    }
}
