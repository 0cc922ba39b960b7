//! The guided live ToF calibration on the mocked bench (issue 9): `crhf sim --calibrate-live`
//! run as a child process with its stdout and stderr on a PTY, the screen read back from the
//! master. The guidance and the coverage bar must be drawn (ANSI redraws: it is a terminal), full
//! coverage reached by the simulated rig moving itself; the live calib.toml must agree with the
//! camera's projection of the beams' touch points and with an offline `crhf calibrate tof` of the
//! recorded run to 0.05 px.

use crhf_calibration::calibrate_tof::{calibrate, TofCalibArgs};
use crhf_estimator::tof::TofTable;
use crhf_hw_mocks::pty::Pty;
use crhf_runs::calib::CalibFile;
use crhf_runs::rundir::{RunDir, RunKind};
use crhf_tests::crhf_bin;
use nalgebra::Vector3;
use std::path::Path;
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

/// A small terminal: text, `\n`, `\r`, and the CSI sequences the guided screen uses (`nF` lines
/// up, `2K` clear line, `J` clear below); colours and other CSI are ignored.
#[derive(Default)]
struct Screen {
    rows: Vec<String>,
    row: usize,
    col: usize,
}

impl Screen {
    fn feed(&mut self, text: &str) {
        let mut it = text.chars().peekable();
        while let Some(c) = it.next() {
            match c {
                '\n' => {
                    self.row += 1;
                    self.col = 0;
                }
                '\r' => self.col = 0,
                '\x1b' if it.peek() == Some(&'[') => {
                    it.next();
                    let mut arg = String::new();
                    let mut fin = ' ';
                    for d in it.by_ref() {
                        if d.is_ascii_digit() || d == ';' || d == '?' {
                            arg.push(d);
                        } else {
                            fin = d;
                            break;
                        }
                    }
                    let n: usize = arg.parse().unwrap_or(1);
                    match fin {
                        'F' => {
                            self.row = self.row.saturating_sub(n);
                            self.col = 0;
                        }
                        'K' => {
                            if let Some(r) = self.rows.get_mut(self.row) {
                                r.clear();
                            }
                        }
                        'J' => {
                            self.rows.truncate(self.row + 1);
                            if let Some(r) = self.rows.get_mut(self.row) {
                                *r = r.chars().take(self.col).collect();
                            }
                        }
                        _ => {}
                    }
                }
                c => {
                    while self.rows.len() <= self.row {
                        self.rows.push(String::new());
                    }
                    let r = &mut self.rows[self.row];
                    let mut chars: Vec<char> = r.chars().collect();
                    while chars.len() < self.col {
                        chars.push(' ');
                    }
                    if self.col < chars.len() {
                        chars[self.col] = c;
                    } else {
                        chars.push(c);
                    }
                    *r = chars.into_iter().collect();
                    self.col += 1;
                }
            }
        }
    }
}

/// One sim run at a time: two at once on a small CI host would starve the serial mocks.
static SERIAL: std::sync::Mutex<()> = std::sync::Mutex::new(());

/// Run `crhf ARGS` with stdout and stderr on a PTY; returns everything the master read.
fn run_on_pty(args: &[&str]) -> String {
    let mut pty = Pty::open().unwrap();
    let slave = || {
        std::fs::OpenOptions::new()
            .read(true)
            .write(true)
            .open(pty.path())
            .unwrap()
    };
    let (o, e) = (slave(), slave());
    let t0 = Instant::now();
    let mut child = Command::new(crhf_bin())
        .args(args)
        .env("CRHF_LOG", "warn")
        .stdin(Stdio::null())
        .stdout(Stdio::from(o))
        .stderr(Stdio::from(e))
        .spawn()
        .unwrap();
    // Read the master all along (a full PTY buffer would block the child).
    let mut raw = Vec::new();
    let status = loop {
        pty.read_available(&mut raw).unwrap();
        if let Some(s) = child.try_wait().unwrap() {
            break s;
        }
        if t0.elapsed() > Duration::from_secs(180) {
            let _ = child.kill();
            panic!(
                "crhf {args:?} still running after 180 s; screen so far:\n{}",
                String::from_utf8_lossy(&raw)
            );
        }
        std::thread::sleep(Duration::from_millis(5));
    };
    std::thread::sleep(Duration::from_millis(50));
    while pty.read_available(&mut raw).unwrap() > 0 {}
    let text = String::from_utf8_lossy(&raw).into_owned();
    assert!(status.success(), "exit {status}:\n{text}");
    text
}

/// Every table point within `tol_px` of the camera's projection of the beam's touch point
/// (beams along +z from the sensor's position in the camera frame): independent truth.
fn tables_match_projection(c: &CalibFile, tol_px: f64) {
    let cam = c.camera_model();
    for t in &c.tof {
        let s = &c.rig.sensors[t.sensor as usize - 1];
        for (i, &d) in t.d_m.iter().enumerate() {
            let p = cam.project(&Vector3::new(s.x, s.y, d)).unwrap();
            let e = (p.x - t.u_px[i]).abs().max((p.y - t.v_px[i]).abs());
            assert!(
                e < tol_px,
                "sensor {} at {d:.3} m: {e:.3} px from the projection",
                t.sensor
            );
        }
    }
}

/// Largest live − offline table difference (px), PCHIP evaluated over [lo, hi].
fn live_vs_offline_px(live: &CalibFile, cal: &Path, lo: f64, hi: f64) -> f64 {
    let offline = calibrate(&TofCalibArgs::for_run(cal)).unwrap();
    assert_eq!(offline.tof.len(), live.tof.len());
    let mut worst = 0.0f64;
    for (a, b) in live.tof.iter().zip(&offline.tof) {
        assert_eq!(a.sensor, b.sensor);
        let ta = TofTable::from_columns(a.sensor, a.d_m.clone(), a.u_px.clone(), a.v_px.clone())
            .unwrap();
        let tb = TofTable::from_columns(b.sensor, b.d_m.clone(), b.u_px.clone(), b.v_px.clone())
            .unwrap();
        for k in 0..=300 {
            let d = lo + (hi - lo) * k as f64 / 300.0;
            let (pa, pb) = (ta.pixel_at(d), tb.pixel_at(d));
            worst = worst.max((pa.0 - pb.0).abs()).max((pa.1 - pb.1).abs());
        }
    }
    worst
}

#[test]
fn guided_calibration_under_a_pty_covers_the_range_and_matches_offline() {
    let _one = SERIAL.lock().unwrap_or_else(|p| p.into_inner());
    let tmp = tempfile::tempdir().unwrap();
    let out = tmp.path().join("sim");
    let t0 = Instant::now();
    let text = run_on_pty(&[
        "sim",
        "--bench",
        "ideal",
        "--calibrate-live",
        "--duration",
        "1",
        "--out",
        out.to_str().unwrap(),
    ]);

    // On a terminal the block is redrawn in place, and the guidance is live.
    assert!(
        text.contains("\x1b[2K") && text.contains("F\x1b[2K"),
        "no in-place redraw"
    );
    assert!(
        text.contains("lower the rig ~") || text.contains("raise the rig ~"),
        "no move instruction"
    );
    assert!(text.contains("hold the rig still"), "no hold instruction");
    assert!(text.contains("coverage [.................] 0.30–2.00 m"));
    assert!(
        text.contains("pad found") && text.contains("sensor 4 red"),
        "no per-sensor status"
    );
    let mut screen = Screen::default();
    screen.feed(&text);
    let shown = screen.rows.join("\n");
    // The last drawn block (what the user sees at the end) shows full coverage.
    assert!(
        shown.contains("coverage [#################] 0.30–2.00 m"),
        "final screen:\n{shown}"
    );
    assert!(shown.contains("next: coverage complete"), "{shown}");
    assert!(shown.contains("sample  34/34"), "{shown}");
    assert!(shown.contains("wrote "), "{shown}");

    // The recorded run: kind tof_calibration, one frame per sample, every ToF reading.
    let cal = out.join("tof_calibration");
    let run = RunDir::open(&cal).unwrap();
    assert_eq!(run.meta.run.kind, RunKind::TofCalibration);
    assert_eq!(run.frames.len(), 34);
    assert!(
        run.ranges.len() > 4 * 100 * 5,
        "{} ranges",
        run.ranges.len()
    );

    let live = CalibFile::load(&cal.join("calib.toml")).unwrap();
    assert_eq!(live.provenance.mode, "guided live");
    assert_eq!(live.provenance.samples, Some(34));
    assert!(
        live.provenance.devices.len() >= 5,
        "{:?}",
        live.provenance.devices
    );
    assert_eq!(live.tof.len(), 4);
    for t in &live.tof {
        // Two samples in every 10 cm bin of 0.30–2.00 m.
        for b in 0..17 {
            let lo = 0.3 + 0.1 * b as f64;
            let n = t.d_m.iter().filter(|&&d| d >= lo && d < lo + 0.1).count();
            assert!(
                n >= 2,
                "sensor {} has {n} samples in [{lo:.1}, {:.1})",
                t.sensor,
                lo + 0.1
            );
        }
    }
    tables_match_projection(&live, 0.3);
    // Offline `crhf calibrate tof` of the recorded run reproduces the live tables.
    let worst = live_vs_offline_px(&live, &cal, 0.33, 1.97);
    assert!(worst <= 0.05, "live vs offline {worst} px");
    eprintln!(
        "guided calibration under a PTY: {:.1} s in all, session {:?} s",
        t0.elapsed().as_secs_f64(),
        live.provenance.session_s
    );
}

#[test]
fn platform_heave_adds_the_fine_steps() {
    let _one = SERIAL.lock().unwrap_or_else(|p| p.into_inner());
    let tmp = tempfile::tempdir().unwrap();
    let out = tmp.path().join("sim");
    let conf = tmp.path().join("cal.toml");
    std::fs::write(
        &conf,
        "[calibrate_tof]\nrange_m = [0.5, 0.9]\nstep_m = 0.1\nsamples_per_bin = 2\n",
    )
    .unwrap();
    let text = run_on_pty(&[
        "sim",
        "--bench",
        "ideal",
        "--calibrate-live",
        "--use-platform",
        "--calibrate-config",
        conf.to_str().unwrap(),
        "--duration",
        "1",
        "--out",
        out.to_str().unwrap(),
    ]);
    let heaves = text.matches(": heave ").count();
    assert!(heaves >= 2, "{heaves} heave steps:\n{text}");
    assert!(text.contains("coverage [####] 0.50–0.90 m"), "{text}");
    let cal = out.join("tof_calibration");
    let live = CalibFile::load(&cal.join("calib.toml")).unwrap();
    assert_eq!(live.provenance.samples, Some(8));
    assert!(
        live.provenance
            .devices
            .iter()
            .any(|d| d.contains("stewart")),
        "{:?}",
        live.provenance.devices
    );
    // Samples taken on heave steps are where the camera saw the pads and the sensors ranged them.
    tables_match_projection(&live, 0.3);
    let worst = live_vs_offline_px(&live, &cal, 0.53, 0.87);
    assert!(worst <= 0.05, "live vs offline {worst} px");
}

/// `crhf calibrate tof --live --config bench.toml`, the real bench's entry, on stand-in devices
/// (a replayed camera rising over the pads, simulated ToF sensors at a fixed 0.8 m): the devices
/// open, the pads are found, stdout is not a terminal so the screen is plain lines, and since the
/// ranges never agree with a still camera nothing is captured; the replay running out ends the
/// session with an error saying how far coverage got, the ranges recorded.
#[test]
fn live_cli_on_stand_in_devices_reports_plainly_and_stops_with_the_camera() {
    let tmp = tempfile::tempdir().unwrap();
    let syn = tmp.path().join("syn");
    let st = Command::new(crhf_bin())
        .args(["synth", "tof-calibration"])
        .arg(&syn)
        .output()
        .unwrap();
    assert!(
        st.status.success(),
        "{}",
        String::from_utf8_lossy(&st.stderr)
    );
    let calib = calibrate(&TofCalibArgs::for_run(&syn)).unwrap();
    calib.save(&tmp.path().join("calib.toml")).unwrap();
    let tof = "[[tof]]\naddress = \"sim:benewake?d_m=0.8&unit=mm\"\nunit = \"mm\"\n".repeat(4);
    std::fs::write(
        tmp.path().join("bench.toml"),
        format!(
            "calib = \"calib.toml\"\n[camera]\naddress = \"replay:{}\"\nwidth = 512\nheight = 512\n{tof}",
            syn.display()
        ),
    )
    .unwrap();
    let run = tmp.path().join("live");
    let out = Command::new(crhf_bin())
        .args(["calibrate", "tof", "--live", "--config"])
        .arg(tmp.path().join("bench.toml"))
        .arg(&run)
        .env("CRHF_LOG", "warn")
        .output()
        .unwrap();
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(!out.status.success(), "{err}");
    assert!(
        err.contains("the camera stopped with 0/34 samples"),
        "{err}"
    );
    assert!(!err.contains("\x1b[2K"), "ANSI redraws on a pipe:\n{err}");
    assert!(
        err.contains("coverage [.................] 0.30–2.00 m"),
        "{err}"
    );
    assert!(err.contains("next: "), "{err}");
    let r = RunDir::open(&run).unwrap();
    assert_eq!(r.meta.run.kind, RunKind::TofCalibration);
    assert!(r.frames.is_empty());
    assert!(r.ranges.len() > 100, "{} ranges", r.ranges.len());
    assert!(
        r.ranges.iter().all(|x| x.d_m == Some(0.8)),
        "ranges as the sensors sent them"
    );
    assert!(!run.join("calib.toml").exists());
}
