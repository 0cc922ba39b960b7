//! Crash-safe recording (issue 8 item 4): `kill -9` the `crhf` binary mid-flight in `crhf sim`,
//! then `crhf replay` must accept the run directory it left, and what the kill lost is measured
//! against the recorder's flush interval.
//!
//! The run clock at the kill is not visible from outside, so it is estimated from the files
//! themselves: while the flight runs, ranges.csv is polled and the newest reading on disk
//! (ToF arrival times, 100 Hz per sensor) is paired with the wall time of the poll; the upper
//! envelope of (newest on disk − wall) is the run clock's offset from the wall clock, to within
//! the poll period (a poll always falls just after some flush).

use crhf_daemon::recorder::DEFAULT_FLUSH_INTERVAL_S;
use crhf_tests::crhf_bin;
use std::path::Path;
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

/// Newest first-column time among the complete lines of a CSV (header skipped).
fn newest_t(path: &Path) -> Option<f64> {
    let text = std::fs::read_to_string(path).ok()?;
    let complete = match text.rfind('\n') {
        Some(i) => &text[..i],
        None => return None,
    };
    complete
        .lines()
        .skip(1)
        .filter_map(|l| l.split(',').next()?.parse::<f64>().ok())
        .fold(None, |m: Option<f64>, t| Some(m.map_or(t, |m| m.max(t))))
}

/// Newest value of column `col` among complete lines.
fn newest_col(path: &Path, col: usize) -> Option<f64> {
    let text = std::fs::read_to_string(path).ok()?;
    let complete = &text[..text.rfind('\n')?];
    complete
        .lines()
        .skip(1)
        .filter_map(|l| l.split(',').nth(col)?.parse::<f64>().ok())
        .fold(None, |m: Option<f64>, t| Some(m.map_or(t, |m| m.max(t))))
}

#[test]
fn kill_9_mid_flight_leaves_a_run_directory_replay_accepts() {
    let bin = crhf_bin();
    let tmp = tempfile::tempdir().unwrap();
    let out = tmp.path().join("sim");
    let log = std::fs::File::create(tmp.path().join("sim.log")).unwrap();
    let mut child = Command::new(&bin)
        .args([
            "sim",
            "--bench",
            "ideal",
            "--duration",
            "30",
            "--status-every",
            "0",
            "--out",
        ])
        .arg(&out)
        .stdout(Stdio::null())
        .stderr(log)
        .spawn()
        .expect("spawning crhf sim");
    let flight = out.join("flight");
    let ranges = flight.join("ranges.csv");

    // Wait for the flight to be recording, then watch it for a few seconds.
    let start = Instant::now();
    let wall0 = Instant::now();
    let mut offset: Option<f64> = None; // run clock − wall clock (s), upper envelope
    let mut first_seen: Option<Instant> = None;
    loop {
        if let Ok(Some(st)) = child.try_wait() {
            let log = std::fs::read_to_string(tmp.path().join("sim.log")).unwrap_or_default();
            panic!("crhf sim exited early ({st}):\n{log}");
        }
        assert!(
            start.elapsed() < Duration::from_secs(240),
            "the flight never started recording"
        );
        let w = wall0.elapsed().as_secs_f64();
        if let Some(t) = newest_t(&ranges) {
            first_seen.get_or_insert_with(Instant::now);
            let o = t - w;
            offset = Some(offset.map_or(o, |p: f64| p.max(o)));
        }
        if first_seen.is_some_and(|f| f.elapsed() > Duration::from_secs(5)) {
            break;
        }
        std::thread::sleep(Duration::from_millis(10));
    }
    // kill -9 (SIGKILL: no handler runs, no buffer is flushed).
    let kill_wall = wall0.elapsed().as_secs_f64();
    child.kill().expect("SIGKILL");
    let st = child.wait().unwrap();
    assert!(!st.success(), "killed, not exited: {st}");
    let clock_at_kill = kill_wall + offset.unwrap();

    // What survived, file by file: (first column, the run clock) newest time on disk.
    let lost = |what: &str, newest: Option<f64>| {
        let t = newest.unwrap_or_else(|| panic!("{what}: nothing recorded"));
        let lost = clock_at_kill - t;
        eprintln!(
            "{what}: newest row {t:.3} s, kill at {clock_at_kill:.3} s on the run clock: {:.0} ms lost",
            lost * 1e3
        );
        lost
    };
    let l_ranges = lost("ranges.csv", newest_t(&ranges));
    let l_truth = lost("truth.csv", newest_t(&flight.join("truth.csv")));
    // poses.csv / mavlink.csv are stamped with capture times: a frame's row is written after
    // its estimate (capture → estimate ≈ the pipeline latency, well under 0.2 s here).
    let l_poses = lost("poses.csv", newest_col(&flight.join("poses.csv"), 1));
    let l_mav = lost(
        "mavlink.csv (sent)",
        newest_col(&flight.join("mavlink.csv"), 1),
    );
    let bound = DEFAULT_FLUSH_INTERVAL_S + 0.3;
    for (what, l) in [("ranges", l_ranges), ("truth", l_truth), ("mavlink", l_mav)] {
        assert!(
            l <= bound,
            "{what}: {l:.3} s lost, more than the flush interval + 0.3 s"
        );
        // Not negative beyond the estimate's resolution: the offset envelope is sane.
        assert!(l > -0.05, "{what}: newest row {l:.3} s after the kill?");
    }
    assert!(l_poses <= bound + 0.2, "poses: {l_poses:.3} s lost");

    // The run directory replays: torn last lines (if any) skipped with a warning, not an error.
    let replayed = tmp.path().join("replayed.csv");
    let r = Command::new(&bin)
        .arg("replay")
        .arg(&flight)
        .arg("--calib")
        .arg(flight.join("calib.toml"))
        .arg("--out")
        .arg(&replayed)
        .output()
        .expect("running crhf replay");
    assert!(
        r.status.success(),
        "crhf replay failed on the killed run: {}",
        String::from_utf8_lossy(&r.stderr)
    );
    let rows = std::fs::read_to_string(&replayed).unwrap().lines().count() - 1;
    let frames = crhf_runs::rundir::read_frames(&flight.join("frames.csv")).unwrap();
    assert!(frames.len() > 50, "{} frames recorded", frames.len());
    assert!(
        rows >= 2 * frames.len(),
        "{rows} pose rows for {} frames",
        frames.len()
    );
}
