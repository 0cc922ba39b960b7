//! The benches that judge the whole system: accuracy, faults, soak, throughput, latency, predictability.

pub mod bench_accuracy;
pub mod bench_faults;
pub mod bench_latency;
pub mod bench_liveview;
pub mod bench_soak;
pub mod bench_throughput;
pub mod predictability;
