//! `crhf bench faults`: the fault-injection matrix on the live mocked bench (issue 8). Each row
//! injects one fault into the mocks, then reads detection and recovery from the daemon's own health
//! events and counts, independently of the daemon, what reached the autopilot (the judging loopback
//! peer) and the platform (every `$LEGS` the controller mock received). No paper equations.
//!
//! Submodules: `rows` (the matrix: what each row injects and expects), `inject` (one row on a
//! fresh live bench, measured), `judge` (detection, recovery and the independent checks of what
//! reached the autopilot and the platform), `report` (the table).

mod inject;
mod judge;
mod report;
mod rows;

use anyhow::Context;
pub use inject::{prepare_calibration, run_row};
pub use judge::RowResult;
use report::format_table;
use rows::ROWS;
pub use rows::{row, FaultRow, Injection, Peer};
use std::path::PathBuf;

/// Arguments of `crhf bench faults`.
#[derive(clap::Args, Debug, Clone)]
pub struct FaultsArgs {
    /// Run only these rows (by id, repeatable); default: all. `--list` prints the ids.
    #[arg(long)]
    pub only: Vec<String>,
    /// Print the rows and what each injects, then exit.
    #[arg(long)]
    pub list: bool,
    /// Working directory (the calibration run, the ToF ports' stable links).
    #[arg(long, default_value = "faults-out")]
    pub out: PathBuf,
    /// Scene seed.
    #[arg(long, default_value_t = 1)]
    pub seed: u64,
}

/// When a fault is injected, run-clock seconds after the pipeline starts (the platform is homed
/// and flying the profile by then, the estimator tracking).
pub(crate) const INJECT_AT_S: f64 = 2.5;
/// Seconds of bench per row.
pub(crate) const ROW_DURATION_S: f64 = 6.5;
/// The `$STOP` budget: fault detected → `$STOP` at the controller (s). A printed target.
pub(crate) const STOP_TARGET_S: f64 = 0.020;

/// Run `crhf bench faults`.
pub fn run(a: FaultsArgs) -> anyhow::Result<()> {
    if a.list {
        for r in ROWS {
            println!("{:<18} {}", r.id, r.what);
        }
        return Ok(());
    }
    let rows: Vec<&FaultRow> = if a.only.is_empty() {
        ROWS.iter().collect()
    } else {
        a.only
            .iter()
            .map(|id| row(id).with_context(|| format!("--only {id:?}: no such row (see --list)")))
            .collect::<anyhow::Result<_>>()?
    };
    std::fs::create_dir_all(&a.out).with_context(|| format!("creating {}", a.out.display()))?;
    eprintln!(
        "calibrating (synthetic ToF calibration run) in {}",
        a.out.display()
    );
    let calib = prepare_calibration(&a.out, a.seed)?;
    let pb = crhf_runs::progress::bar(rows.len() as u64, "fault matrix");
    let mut results = Vec::new();
    for r in rows {
        pb.set_message(r.id.to_string());
        let res = run_row(r, &calib, &a.out, a.seed).with_context(|| format!("row {}", r.id))?;
        for e in &res.report.health {
            tracing::debug!(
                row = r.id,
                "{:.3} {} {}: {}",
                e.t_s,
                e.source,
                e.kind.name(),
                e.detail
            );
        }
        results.push(res);
        pb.inc(1);
    }
    pb.finish_and_clear();
    let table = format_table(&results);
    print!("{table}");
    let stops: Vec<f64> = results.iter().filter_map(|r| r.stop_seen_s).collect();
    if let Some(worst) = stops.iter().copied().reduce(f64::max) {
        println!(
            "$STOP at the controller after detection: worst {:.1} ms over {} faults (target ≤ {:.0} ms){}",
            worst * 1e3,
            stops.len(),
            STOP_TARGET_S * 1e3,
            if worst > STOP_TARGET_S { ": TARGET MISSED" } else { "" }
        );
    }
    std::fs::write(a.out.join("faults.txt"), &table)?;
    let failed: Vec<&str> = results
        .iter()
        .filter(|r| !r.failures().is_empty())
        .map(|r| r.row.id)
        .collect();
    if !failed.is_empty() {
        anyhow::bail!("fault matrix: rows failed: {}", failed.join(", "));
    }
    println!(
        "all {} rows detected and recovered; nothing stale, invalid or out of limits sent",
        results.len()
    );
    Ok(())
}
