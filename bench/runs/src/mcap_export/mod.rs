//! MCAP recordings of runs, in Foxglove's well-known schemas (`crhf export RUN`, and the
//! `run.mcap` every recording writes beside its CSV files). The topics and schemas are
//! [`channels::TOPICS`]; README's "Open a run in Foxglove" and docs/foxglove-layout.json bind to them.
//!
//! [`export`] reads a run directory (docs/run-directory.md) and writes every row of it, in
//! capture-time order: each frame's PNG as-is (no re-encoding), its poses, annotations and `/tf`,
//! every ToF reading, truth, every target sent (mavlink.csv), and on `/log` the degradations
//! (poses.csv's `mode`) and the daemon's health events (events.csv).

pub mod annotate;
pub mod channels;
pub mod events;
pub mod mavlink_csv;
pub mod platform_csv;

pub use events::EVENTS_HEADER;
pub use platform_csv::PLATFORM_HEADER;

use crate::calib::{load_camera_toml, CalibFile};
use crate::rundir::{read_poses, PoseRow, RunDir, RunDirError};
use annotate::{annotations, projected_corners, touch_pixel, TouchPoint};
use anyhow::Context as _;
use channels::{LogLevel, RunChannels};
use crhf_estimator::align::RangeAligner;
use crhf_estimator::tof::TofTable;
use crhf_estimator::CameraModel;
use std::collections::BTreeMap;
use std::fs::File;
use std::io::BufWriter;
use std::path::{Path, PathBuf};

/// `crhf export RUN [--out FILE]`.
#[derive(clap::Args, Debug, Clone)]
pub struct ExportArgs {
    /// Run directory (docs/run-directory.md).
    pub run: PathBuf,
    /// Output file (default RUN/run.mcap).
    #[arg(long)]
    pub out: Option<PathBuf>,
}

/// What an export wrote: messages per topic.
#[derive(Debug, Clone, Default)]
pub struct ExportSummary {
    /// The MCAP file.
    pub path: PathBuf,
    /// Messages written per topic.
    pub counts: BTreeMap<&'static str, u64>,
}

/// Seconds between repeats of `/camera/calibration` (a panel opened mid-run finds one soon).
const CALIBRATION_EVERY_S: f64 = 1.0;

/// One thing to write, at its time.
enum Event {
    Frame(usize),
    Poses(u64),
    Range(usize),
    Truth(usize),
    Target(usize),
    Platform(usize),
    Log(LogLevel, String),
}

/// The camera in use for a run: calib.toml's (with its ToF tables), else camera.toml's, else
/// run.toml's nominal intrinsics.
fn camera_of(run: &RunDir) -> Result<(Option<CameraModel>, Vec<Option<TofTable>>), RunDirError> {
    let cp = run.path.join("calib.toml");
    if cp.exists() {
        let c = CalibFile::load(&cp)?;
        let cal = c.calibration();
        return Ok((Some(cal.camera), cal.tables));
    }
    let ct = run.path.join("camera.toml");
    if ct.exists() {
        return Ok((Some(load_camera_toml(&ct)?), Vec::new()));
    }
    Ok((run.meta.camera.nominal(), Vec::new()))
}

/// run.toml's name of a run kind.
fn kind_name(k: crate::rundir::RunKind) -> &'static str {
    use crate::rundir::RunKind as K;
    match k {
        K::CameraCalibration => "camera_calibration",
        K::TofCalibration => "tof_calibration",
        K::Flight => "flight",
    }
}

/// Write `out` from the run directory `run`.
pub fn export(run_path: &Path, out: &Path) -> anyhow::Result<ExportSummary> {
    let run = RunDir::open(run_path)?;
    let pp = run.path.join("poses.csv");
    let poses = if pp.exists() {
        read_poses(&pp)?
    } else {
        Vec::new()
    };
    let mp = run.path.join("mavlink.csv");
    let targets = if mp.exists() {
        mavlink_csv::read_mavlink(&mp)?
    } else {
        Vec::new()
    };
    let (camera, tables) = camera_of(&run)?;
    let sensors = run
        .meta
        .rig
        .as_ref()
        .map(|r| r.sensors.clone())
        .unwrap_or_default();
    let colours: Vec<Option<String>> = sensors.iter().map(|s| s.color.clone()).collect();

    let mut by_frame: BTreeMap<u64, Vec<PoseRow>> = BTreeMap::new();
    for p in poses {
        by_frame.entry(p.frame).or_default().push(p);
    }
    let mut aligner = RangeAligner::new(sensors.len(), 0.05);
    for r in &run.ranges {
        aligner.push(r.sensor as usize - 1, r.t_s, r.d_m);
    }

    // Every row at its time; a stable sort keeps a frame's image before its poses.
    let mut events: Vec<(f64, Event)> = Vec::new();
    let first_t = run.frames.first().map_or(0.0, |f| f.t_s);
    events.push((
        first_t,
        Event::Log(
            LogLevel::Info,
            format!(
                "{} run exported from {}",
                kind_name(run.meta.run.kind),
                run.path.display()
            ),
        ),
    ));
    events.extend(
        run.frames
            .iter()
            .enumerate()
            .map(|(i, f)| (f.t_s, Event::Frame(i))),
    );
    let mut last_mode: Option<(bool, String)> = None;
    for (n, rows) in &by_frame {
        let t = rows[0].t_s;
        events.push((t, Event::Poses(*n)));
        if let Some(f) = rows.iter().find(|r| r.method == "fused") {
            let mode = f.mode.clone().unwrap_or_else(|| {
                if f.valid {
                    "valid".into()
                } else {
                    "invalid".into()
                }
            });
            let now = (f.valid, mode);
            if last_mode.as_ref() != Some(&now) {
                let level = if now.1 == "nominal" || now.1 == "valid" {
                    LogLevel::Info
                } else {
                    LogLevel::Warning
                };
                let msg = format!(
                    "frame {n}: fused estimate {}{}",
                    now.1,
                    if now.0 { "" } else { " (not valid, not sent)" }
                );
                events.push((t, Event::Log(level, msg)));
                last_mode = Some(now);
            }
        }
    }
    events.extend(
        run.ranges
            .iter()
            .enumerate()
            .map(|(i, r)| (r.t_s, Event::Range(i))),
    );
    if let Some(tr) = &run.truth {
        events.extend(tr.iter().enumerate().map(|(i, r)| (r.t_s, Event::Truth(i))));
    }
    let pp = run.path.join("platform.csv");
    let platform = if pp.exists() {
        platform_csv::read_platform(&pp)?
    } else {
        Vec::new()
    };
    events.extend(
        platform
            .iter()
            .enumerate()
            .map(|(i, r)| (r.t_s, Event::Platform(i))),
    );
    let ep = run.path.join("events.csv");
    if ep.exists() {
        for e in events::read_events(&ep)? {
            let msg = format!("{} {}: {}", e.source, e.kind, e.detail);
            events.push((e.t_s, Event::Log(e.level(), msg)));
        }
    }
    events.extend(
        targets
            .iter()
            .enumerate()
            .map(|(i, r)| (r.t_capture_s, Event::Target(i))),
    );
    events.sort_by(|a, b| a.0.total_cmp(&b.0));

    let ctx = foxglove::Context::new();
    let file =
        File::create(out).map_err(|e| RunDirError::file(out, format!("cannot create: {e}")))?;
    let writer = ctx
        .mcap_writer()
        .create(BufWriter::new(file))
        .with_context(|| format!("{}: cannot start the MCAP writer", out.display()))?;
    let ch = RunChannels::new(&ctx).context("advertising the MCAP channels")?;
    let mut s = ExportSummary {
        path: out.to_path_buf(),
        ..Default::default()
    };
    let mut count = |topic: &'static str| *s.counts.entry(topic).or_default() += 1;
    let tag = run.meta.tag.clone();
    let mut last_calibration = f64::NEG_INFINITY;
    let bar = crate::progress::bar(events.len() as u64, "export");
    for (t, e) in &events {
        bar.inc(1);
        match e {
            Event::Frame(i) => {
                let f = &run.frames[*i];
                let p = run.path.join(&f.file);
                let data = std::fs::read(&p)
                    .map_err(|e| RunDirError::file(&p, format!("cannot read: {e}")))?;
                if let Some(cam) = &camera {
                    if f.t_s - last_calibration >= CALIBRATION_EVERY_S {
                        ch.calibration(f.t_s, cam);
                        count("/camera/calibration");
                        last_calibration = f.t_s;
                    }
                }
                ch.image(f.t_s, data, "png");
                count("/camera/image");
                let rows = by_frame.get(&f.frame).map(Vec::as_slice).unwrap_or(&[]);
                let best = ["fused", "crhf", "atda"].iter().find_map(|m| {
                    rows.iter()
                        .find(|r| r.method == *m && r.valid)
                        .and_then(|r| r.pose)
                });
                let corners = match (&camera, &tag, &best) {
                    (Some(cam), Some(tag), Some(p)) => projected_corners(cam, p, tag.size_m),
                    _ => None,
                };
                let touch: Vec<TouchPoint> = match &camera {
                    Some(cam) => sensors
                        .iter()
                        .enumerate()
                        .filter_map(|(k, sp)| {
                            let d = aligner.at(k, f.t_s)?;
                            let table = tables.get(k).and_then(Option::as_ref);
                            let px = touch_pixel(cam, table, sp.position(), sp.direction(), d)?;
                            Some(TouchPoint {
                                sensor: k as u8 + 1,
                                px,
                            })
                        })
                        .collect(),
                    None => Vec::new(),
                };
                let a = annotations(f.t_s, tag.as_ref().map(|t| t.id), corners, &touch, &colours);
                ch.annotations(f.t_s, &a);
                count("/camera/annotations");
            }
            Event::Poses(n) => {
                let rows = &by_frame[n];
                ch.pose_rows(rows);
                for r in rows.iter().filter(|r| r.valid && r.pose.is_some()) {
                    count(match r.method.as_str() {
                        "crhf" => "/pose/crhf",
                        "atda" => "/pose/atda",
                        "fused" => "/pose/fused",
                        _ => continue,
                    });
                }
                let fused = rows
                    .iter()
                    .find(|r| r.method == "fused" && r.valid)
                    .and_then(|r| r.pose);
                ch.tf(*t, &sensors, fused.as_ref());
                count("/tf");
            }
            Event::Range(i) => {
                ch.tof(&run.ranges[*i]);
                count("/tof");
            }
            Event::Truth(i) => {
                let r = &run.truth.as_ref().expect("truth events only with truth")[*i];
                ch.truth(r.t_s, &r.pose);
                count("/truth");
            }
            Event::Target(i) => {
                let r = &targets[*i];
                ch.landing_target(r.t_capture_s, &r.json());
                count("/mavlink/landing_target");
            }
            Event::Platform(i) => {
                let r = &platform[*i];
                ch.platform(r.t_s, &r.state, &r.legs_m, r.fk.as_ref());
                count("/platform");
            }
            Event::Log(level, msg) => {
                ch.log(*t, *level, msg);
                count("/log");
            }
        }
    }
    bar.finish_and_clear();
    writer
        .close()
        .with_context(|| format!("{}: cannot finish the MCAP file", out.display()))?;
    Ok(s)
}

/// Write `dir/run.mcap` beside a recording just closed; a failure is logged and leaves the CSV
/// recording as it is (`crhf export RUN` writes the MCAP again). Returns the file written.
pub fn write_beside(dir: &Path) -> Option<PathBuf> {
    let out = dir.join("run.mcap");
    match export(dir, &out) {
        Ok(s) => {
            let n: u64 = s.counts.values().sum();
            tracing::info!("{}: {n} messages", out.display());
            Some(out)
        }
        Err(e) => {
            tracing::warn!(
                "{}: not written ({e:#}); the CSV recording is complete, `crhf export {}` retries",
                out.display(),
                dir.display()
            );
            None
        }
    }
}

/// `crhf export`: write the MCAP, print what went in.
pub fn run(args: ExportArgs) -> anyhow::Result<()> {
    let out = args.out.unwrap_or_else(|| args.run.join("run.mcap"));
    let s = export(&args.run, &out)?;
    println!("wrote {}", s.path.display());
    for (topic, n) in &s.counts {
        println!("  {topic:<26} {n}");
    }
    Ok(())
}
