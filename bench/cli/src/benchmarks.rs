//! `crhf bench …`: the benchmarks of docs/targets.md, each printing its figure beside the baseline
//! measured in the same run.

/// Benchmarks.
#[derive(clap::Subcommand, Debug)]
pub enum BenchCmd {
    /// Scenario matrix (altitude, ToF noise, blur, dropouts, occlusion): MAE per axis for crhf,
    /// atda and fused, with fused / best-of-others ratios.
    Accuracy(crhf_eval::bench_accuracy::AccuracyArgs),
    /// Full-frame and tracked-window (ROI) detection and the whole pipeline on the same frames
    /// (rendered at `--size` or from `--run`): `roi/full <ratio>x pipeline/roi <ratio>x`.
    Throughput(crhf_eval::bench_throughput::ThroughputArgs),
    /// The estimator's frame rate with the live view (`--foxglove`, no client) beside without.
    Liveview(crhf_eval::bench_liveview::LiveviewArgs),
    /// The mocked bench in real time with look-ahead and with causal alignment: capture → wire
    /// p99 of each beside detection p99, and the fused method's accuracy of each.
    Latency(crhf_eval::bench_latency::LatencyArgs),
    /// Fault-injection matrix on the live mocked bench: per fault, detected / output / recovered,
    /// stale or invalid targets sent and legs commanded outside limits (both must be 0), `$STOP`
    /// latency; non-zero exit if any row fails.
    Faults(crhf_eval::bench_faults::FaultsArgs),
    /// The mocked bench in real time at 30 Hz for N minutes: RSS at start and end, frames
    /// dropped, capture → wire latency p50/p99 per minute.
    Soak(crhf_eval::bench_soak::SoakArgs),
}

/// Run a benchmark.
pub fn run(c: BenchCmd) -> anyhow::Result<()> {
    match c {
        BenchCmd::Accuracy(a) => crhf_eval::bench_accuracy::run(a),
        BenchCmd::Throughput(a) => crhf_eval::bench_throughput::run(a),
        BenchCmd::Liveview(a) => crhf_eval::bench_liveview::run(a),
        BenchCmd::Latency(a) => crhf_eval::bench_latency::run(a),
        BenchCmd::Faults(a) => crhf_eval::bench_faults::run(a),
        BenchCmd::Soak(a) => crhf_eval::bench_soak::run(a),
    }
}
