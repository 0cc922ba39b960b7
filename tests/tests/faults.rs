//! The fault-injection matrix (issue 8), one test per row: each injects its fault into the live
//! mocked bench (PTY ToF sensors and Stewart controller under the real drivers, the synthetic
//! camera behind the fault wrapper, MAVLink to the judging loopback peer) and checks what the row
//! must show: the daemon detected it and recovered (from its own health events), no stale or
//! invalid LANDING_TARGET reached the peer (judged there against simulator truth and the peer's
//! clock), no `$LEGS` outside the stroke or speed limits or after a `$STOP` reached the controller,
//! the feed went on, and `$STOP` reached the controller where the fault calls for one.
//!
//! Rows share one calibration and run one at a time (each is seconds of real-time bench; running
//! them side by side on two cores would starve the 100 Hz mocks). Timing targets (the 20 ms `$STOP`
//! budget) are printed by `crhf bench faults`; here only gross bounds.

use crhf_eval::bench_faults::{prepare_calibration, row, run_row, RowResult};
use std::path::PathBuf;
use std::sync::{Mutex, OnceLock};

/// The working directory and calibration all rows share.
fn calibration() -> &'static (tempfile::TempDir, PathBuf) {
    static CALIB: OnceLock<(tempfile::TempDir, PathBuf)> = OnceLock::new();
    CALIB.get_or_init(|| {
        let dir = tempfile::tempdir().expect("temp dir");
        let calib = prepare_calibration(dir.path(), 1).expect("calibration");
        (dir, calib)
    })
}

/// One row at a time.
static SERIAL: Mutex<()> = Mutex::new(());

fn run(id: &str) -> RowResult {
    let _one = SERIAL.lock().unwrap_or_else(|p| p.into_inner());
    let (dir, calib) = calibration();
    let r = row(id).unwrap_or_else(|| panic!("no row {id}"));
    let res = run_row(r, calib, dir.path(), 1).unwrap_or_else(|e| panic!("row {id}: {e:#}"));
    let events: Vec<String> = res
        .report
        .health
        .iter()
        .map(|e| format!("{:.3} {} {}: {}", e.t_s, e.source, e.kind.name(), e.detail))
        .collect();
    eprintln!(
        "{id}: injected at {:.3} s, detected {:?}, recovered {:?}, output {}, targets {} ({} bad), legs {} ({} bad), $STOP seen {:?}\n  {}",
        res.injected_s,
        res.detected_after_s,
        res.recovered_after_s,
        res.output,
        res.targets,
        res.bad_targets,
        res.legs,
        res.bad_legs.0,
        res.stop_seen_s,
        events.join("\n  ")
    );
    let f = res.failures();
    assert!(f.is_empty(), "row {id}: {}", f.join("; "));
    // The bench really ran: the peer heard the feed (even around a 3 s occlusion), the
    // controller heard the profile.
    assert!(res.targets > 25, "row {id}: only {} targets", res.targets);
    assert!(res.legs > 50, "row {id}: only {} $LEGS", res.legs);
    res
}

/// Gross bounds only (the figures are `crhf bench faults`'s).
fn detected_within(r: &RowResult, s: f64) {
    let d = r.detected_after_s.expect("detected");
    assert!(d <= s, "{}: detected after {d} s", r.row.id);
}

fn recovered_within(r: &RowResult, s: f64) {
    let d = r.recovered_after_s.expect("recovered");
    assert!(d <= s, "{}: recovered after {d} s", r.row.id);
}

#[test]
fn tof1_silent() {
    let r = run("tof1-silent");
    detected_within(&r, 0.6);
    recovered_within(&r, 0.5);
    assert!(r.output.contains("reduced-range"), "{}", r.output);
}

#[test]
fn tof2_silent() {
    let r = run("tof2-silent");
    detected_within(&r, 0.6);
    recovered_within(&r, 0.5);
}

#[test]
fn tof3_silent() {
    let r = run("tof3-silent");
    detected_within(&r, 0.6);
    recovered_within(&r, 0.5);
}

#[test]
fn tof4_silent() {
    let r = run("tof4-silent");
    detected_within(&r, 0.6);
    recovered_within(&r, 0.5);
}

#[test]
fn tof_two_silent() {
    let r = run("tof-two-silent");
    detected_within(&r, 0.6);
    recovered_within(&r, 0.5);
}

#[test]
fn tof_all_silent() {
    let r = run("tof-all-silent");
    detected_within(&r, 0.6);
    recovered_within(&r, 0.5);
    // No range at all: the camera-only (ATDA) pose, still judged valid against truth.
    assert!(r.output.contains("camera-only"), "{}", r.output);
}

#[test]
fn tof_garbage_burst() {
    let r = run("tof-garbage");
    detected_within(&r, 0.5);
    recovered_within(&r, 0.5);
}

#[test]
fn tof_wrong_baud() {
    let r = run("tof-wrong-baud");
    detected_within(&r, 0.6);
    recovered_within(&r, 0.6);
}

#[test]
fn tof_port_gone_and_back() {
    let r = run("tof-replug");
    detected_within(&r, 0.3);
    // Reopened at the same path, backoff capped at 250 ms, then a valid reading.
    recovered_within(&r, 1.0);
}

#[test]
fn camera_stall() {
    let r = run("camera-stall");
    detected_within(&r, 0.6);
    recovered_within(&r, 0.6);
    assert!(r.output.contains("none received"), "{}", r.output);
}

#[test]
fn camera_black() {
    let r = run("camera-black");
    detected_within(&r, 0.3);
    recovered_within(&r, 0.5);
}

#[test]
fn camera_saturated() {
    let r = run("camera-saturated");
    detected_within(&r, 0.3);
    recovered_within(&r, 0.5);
}

#[test]
fn camera_torn() {
    let r = run("camera-torn");
    detected_within(&r, 0.6);
    recovered_within(&r, 1.0);
}

#[test]
fn tag_occluded_short() {
    let r = run("tag-occluded-short");
    detected_within(&r, 0.3);
    recovered_within(&r, 0.5);
}

#[test]
fn tag_occluded_long() {
    let r = run("tag-occluded-long");
    detected_within(&r, 0.3);
    recovered_within(&r, 0.6);
    assert!(r.output.contains("invalid"), "{}", r.output);
}

#[test]
fn stewart_nak() {
    let r = run("stewart-nak");
    detected_within(&r, 0.3);
    recovered_within(&r, 0.3);
}

#[test]
fn stewart_fault() {
    let r = run("stewart-fault");
    detected_within(&r, 0.2);
    recovered_within(&r, 3.0);
    let s = r.stop_seen_s.expect("$STOP seen");
    assert!(s < 0.2, "$STOP seen {s} s after detection");
}

#[test]
fn stewart_feedback_stall() {
    let r = run("stewart-fb-stall");
    // The driver's 200 ms feedback watchdog.
    detected_within(&r, 0.5);
    recovered_within(&r, 3.0);
    let s = r.stop_seen_s.expect("$STOP seen");
    assert!(s < 0.2, "$STOP seen {s} s after detection");
}

#[test]
fn stewart_dead_mid_profile() {
    let r = run("stewart-dead");
    detected_within(&r, 0.3);
    recovered_within(&r, 1.0);
}

#[test]
fn clock_step_forward() {
    let r = run("clock-step-forward");
    detected_within(&r, 0.2);
    // The daemon holds targets for CLOCK_HOLD_S after a step.
    recovered_within(&r, 1.5);
}

#[test]
fn clock_step_back() {
    let r = run("clock-step-back");
    detected_within(&r, 0.2);
    recovered_within(&r, 1.5);
}

#[test]
fn mavlink_peer_gone_and_back() {
    let r = run("mavlink-gone");
    // LINK_LOST_S of silence.
    detected_within(&r, 2.6);
    recovered_within(&r, 0.5);
}

#[test]
fn vehicle_state_stale_px4() {
    let r = run("vehicle-stale-px4");
    detected_within(&r, 0.3);
    recovered_within(&r, 0.5);
    assert!(r.output.contains("none received"), "{}", r.output);
}
