//! `crhf calibrate tof RUN`: segment the four colour pads in every frame of a ToF-calibration run,
//! pair each centroid with its sensor's range at the frame time, and write calib.toml (paper §3.2).

use anyhow::Context;
use crhf_estimator::align::RangeAligner;
use crhf_estimator::crhf::{fit_intrinsics, RigSensor, TofIntrinsics, TouchObservation};
use crhf_estimator::segment::{find_pad, PadFound, PadMiss, PadSpec, Region, YCbCrRange};
use crhf_estimator::tof::{TofSample, TofTable};
use crhf_estimator::{CameraModel, Image};
use crhf_runs::calib::{rig_sensors, CalibFile, Provenance, TofLatencySection, TofTableEntry};
use crhf_runs::rundir::{read_toml, CameraSection, RigSection, RunDir, RunDirError, RunKind};
use nalgebra::Point2;
use serde::Deserialize;
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

/// Options of an offline `crhf calibrate tof` (what [`calibrate`] reads).
#[derive(Debug, Clone)]
pub struct TofCalibArgs {
    /// ToF-calibration run directory (docs/run-directory.md, kind = "tof_calibration").
    pub run: PathBuf,
    /// Camera intrinsics (camera.toml); default: the run's nominal ones.
    pub camera: Option<PathBuf>,
    /// Output file (default RUN/calib.toml).
    pub out: Option<PathBuf>,
    /// Per-pad thresholds and regions (TOML).
    pub pads: Option<PathBuf>,
    /// Range readings further than this from a frame are not used (s).
    pub range_window_s: f64,
    /// Smallest pad blob accepted (pixels).
    pub min_area_px: u32,
    /// The ToF latency to take off the stamps (ms), as a flight's `crhf replay` estimated it;
    /// `None`: what the run itself tells (nothing at constant speed).
    pub tof_latency_ms: Option<f64>,
}

impl TofCalibArgs {
    /// Offline calibration of `run` with the default options.
    pub fn for_run(run: &Path) -> Self {
        TofCalibArgs {
            run: run.to_path_buf(),
            camera: None,
            out: None,
            pads: None,
            range_window_s: 0.05,
            min_area_px: 30,
            tof_latency_ms: None,
        }
    }
}

/// Arguments of `crhf calibrate tof`: offline over a run directory, or `--live` guided.
#[derive(clap::Args, Debug)]
pub struct TofCalibCli {
    /// ToF-calibration run directory (docs/run-directory.md, kind = "tof_calibration"); with `--live`, where
    /// the guided session records (default: `[record] dir` of the config with `{time}`, else
    /// `tof-calibration-{time}` beside the config).
    #[arg(required_unless_present = "live")]
    pub run: Option<PathBuf>,
    /// Guided live calibration from the bench's camera and ToF sensors (needs `--config`).
    #[arg(long, requires = "config")]
    pub live: bool,
    /// The bench's TOML (`[camera]`, `[[tof]]`, `[calibrate_tof]`); its `calib` file supplies
    /// the intrinsics and the `[rig]` with each sensor's pad colour.
    #[arg(long)]
    pub config: Option<PathBuf>,
    /// With `--live`: fine heave steps of the Stewart platform under the pads between rig moves.
    #[arg(long, requires = "live")]
    pub use_platform: bool,
    /// Camera intrinsics (camera.toml from `crhf calibrate camera`); default: the run's nominal
    /// ones (offline) or the config's calib file (live).
    #[arg(long)]
    pub camera: Option<PathBuf>,
    /// Output file (default RUN/calib.toml).
    #[arg(long)]
    pub out: Option<PathBuf>,
    /// Per-pad thresholds and regions (TOML, see docs/calibration.md); default: built-in colours.
    #[arg(long)]
    pub pads: Option<PathBuf>,
    /// Range readings further than this from a frame are not used (s); live: `[calibrate_tof]`.
    #[arg(long, default_value_t = 0.05)]
    pub range_window_s: f64,
    /// Smallest pad blob accepted (pixels); live: `[calibrate_tof]`.
    #[arg(long, default_value_t = 30)]
    pub min_area_px: u32,
    /// Take this ToF latency (ms) off the stamps before fitting the tables — what `crhf replay`
    /// estimated on a flight of the same sensors — instead of what the run tells (a rise at
    /// constant speed tells none). Offline only.
    #[arg(long, conflicts_with = "live", allow_hyphen_values = true)]
    pub tof_latency_ms: Option<f64>,
}

/// Optional per-pad overrides read from `--pads`.
#[derive(Debug, Clone, Deserialize, Default)]
#[serde(deny_unknown_fields)]
pub struct PadOverrides {
    /// By colour name: thresholds.
    #[serde(default)]
    pub colors: BTreeMap<String, YCbCrRange>,
    /// By sensor number (as a string key "1".."4"): search region.
    #[serde(default)]
    pub regions: BTreeMap<String, Region>,
}

/// Load the intrinsics: `--camera` file or the run's nominal values.
pub fn camera_for_run(
    run: &RunDir,
    camera: Option<&Path>,
) -> anyhow::Result<(CameraModel, String)> {
    match camera {
        Some(p) => {
            let c = crhf_runs::calib::load_camera_toml(p)?;
            if (c.width, c.height) != (run.meta.camera.width, run.meta.camera.height) {
                anyhow::bail!(
                    "{}: camera is {}x{} but the run's images are {}x{}",
                    p.display(),
                    c.width,
                    c.height,
                    run.meta.camera.width,
                    run.meta.camera.height
                );
            }
            Ok((c, p.display().to_string()))
        }
        None => {
            let c = run.meta.camera.nominal().ok_or_else(|| RunDirError {
                kind: crhf_platform::ErrorKind::BadInput,
                file: run.path.join("run.toml"),
                line: None,
                field: Some("camera".into()),
                msg: "no nominal fx, fy, cx, cy: pass --camera camera.toml".into(),
            })?;
            Ok((c, "nominal (run.toml)".into()))
        }
    }
}

/// Per-sensor outcome counts while segmenting.
#[derive(Debug, Default, Clone)]
struct PadStats {
    found: usize,
    no_range: usize,
    misses: BTreeMap<String, usize>,
}

/// Each sensor's pad colour name and segmentation spec: thresholds by colour (overridable), the
/// sensor's image quadrant as search region (overridable). Errors name `file` and the rig field.
pub fn pad_specs(
    rig_sec: &RigSection,
    cam: &CameraModel,
    overrides: &PadOverrides,
    min_area_px: u32,
    file: &Path,
) -> Result<Vec<(String, PadSpec)>, RunDirError> {
    let mut specs = Vec::new();
    for (i, s) in rig_sec.sensors.iter().enumerate() {
        let color = s.color.clone().ok_or_else(|| RunDirError {
            kind: crhf_platform::ErrorKind::BadInput,
            file: file.to_path_buf(),
            line: None,
            field: Some(format!("rig.sensors[{i}].color")),
            msg: "ToF calibration needs each sensor's pad colour".into(),
        })?;
        let range = overrides
            .colors
            .get(&color)
            .copied()
            .or_else(|| YCbCrRange::for_color(&color))
            .ok_or_else(|| RunDirError {
                kind: crhf_platform::ErrorKind::BadInput,
                file: file.to_path_buf(),
                line: None,
                field: Some(format!("rig.sensors[{i}].color")),
                msg: format!("unknown colour {color:?} (built in: blue, green, yellow, red; others need --pads)"),
            })?;
        let region = overrides
            .regions
            .get(&(i + 1).to_string())
            .copied()
            .unwrap_or_else(|| Region::quadrant(cam.width, cam.height, s.x, s.y, cam.cx, cam.cy));
        specs.push((
            color,
            PadSpec {
                range,
                region,
                min_area_px,
            },
        ));
    }
    Ok(specs)
}

/// Segment every sensor's pad in one frame (eq. 11–16), in sensor order.
pub fn segment_frame(
    img: &Image,
    specs: &[(String, PadSpec)],
    cam: &CameraModel,
) -> Vec<Result<PadFound, PadMiss>> {
    specs
        .iter()
        .map(|(_, spec)| find_pad(img, spec, Some(cam)))
        .collect()
}

/// Why a pad was not found, in a few words (the guided UI and the per-sensor miss counts).
pub fn miss_reason(m: &PadMiss) -> &'static str {
    match m {
        PadMiss::EmptyRegion => "region outside the image",
        PadMiss::WrongColor => "wrong colour (none in its region)",
        PadMiss::TooSmall { .. } => "too small",
        PadMiss::CutByRegionEdge => "not in its region (cut by the edge)",
    }
}

/// Fit each sensor's table from its samples (`TofTable::from_calibration_samples`: stray ranges
/// left out, the track smoothed and held monotone): PCHIP table, robust `a/d + c` fits with
/// residuals, and the touch-point intrinsics (eq. 36–45). A sensor
/// without a table is warned about and left out; no table at all is an error.
pub fn fit_tables(
    specs: &[(String, PadSpec)],
    rig: &[RigSensor],
    cam: &CameraModel,
    samples: &[Vec<TofSample>],
    found: &[usize],
) -> anyhow::Result<(Vec<TofTableEntry>, Option<TofIntrinsics>)> {
    let mut entries = Vec::new();
    let mut tables: Vec<Option<TofTable>> = vec![None; rig.len()];
    for (k, (color, _)) in specs.iter().enumerate() {
        let Some(sk) = samples.get(k) else { continue };
        match TofTable::from_calibration_samples(k as u8 + 1, sk, 1e-6) {
            Ok((t, c)) => {
                // A stray range puts a pad's centroid at a distance it was not seen at; a few
                // are a sensor's outliers, many a pad mistaken or a sensor that moved.
                if c.off_track() > 0 {
                    let msg = format!(
                        "sensor {} ({color}): {} of {} samples left out, their range off the track \
                         the others draw (stray readings)",
                        k + 1,
                        c.off_track(),
                        c.samples
                    );
                    for x in &c.left_out {
                        tracing::debug!(
                            "sensor {}: left out d {:.4} m at ({:.2}, {:.2}) px",
                            k + 1,
                            x.d_m,
                            x.u_px,
                            x.v_px
                        );
                    }
                    if c.off_track() * 10 > c.samples {
                        tracing::warn!("{msg} — check the pad and the sensor");
                    } else {
                        tracing::info!("{msg}");
                    }
                }
                entries.push(TofTableEntry {
                    sensor: k as u8 + 1,
                    color: Some(color.clone()),
                    fit_u: t.fit_u,
                    fit_v: t.fit_v,
                    d_m: t.d_m.clone(),
                    u_px: t.u_px.clone(),
                    v_px: t.v_px.clone(),
                    frames_used: found.get(k).copied(),
                });
                if let Some(slot) = tables.get_mut(k) {
                    *slot = Some(t);
                }
            }
            Err(e) => tracing::warn!("sensor {} ({color}): no table: {e}", k + 1),
        }
    }
    if entries.is_empty() {
        anyhow::bail!("no pad found in any frame with a range");
    }
    // Touch points on each beam as its table found it (estimator::beam), the drawing where the
    // table cannot tell the line.
    let (beams, _) = crhf_estimator::beam::calibrated_rig(cam, rig, &tables);
    // Observed at the tables' knots: the samples less their stray ranges, smoothed along the
    // track.
    let mut obs = Vec::new();
    for (k, t) in tables.iter().enumerate() {
        let Some(t) = t else { continue };
        for i in 0..t.d_m.len() {
            let pix = cam.undistort_pixel(Point2::new(t.u_px[i], t.v_px[i]));
            obs.push(TouchObservation {
                point: beams[k].touch_point(t.d_m[i]),
                pixel: pix,
            });
        }
    }
    Ok((entries, fit_intrinsics(&obs)))
}

/// The ToF–camera lag of a calibration run from its pads' tracks (`pads_at[k]`: sensor k's
/// centroids, raw pixels, at their frames' times) and its readings
/// (`crhf_estimator::calib_lag`); applied when the run tells it (`CalibLag::told`: the speed
/// changes, the standard error within 3 ms) and it is told from zero (over [`crhf_runs::replay::LATENCY_DEAD_BAND_S`] and three standard errors), as a
/// replay applies a flight's. `None` when the search has no minimum (too few samples, or none
/// inside ± 100 ms). Logged either way.
pub fn estimate_latency(
    run: &RunDir,
    cam: &CameraModel,
    pads_at: &[Vec<(f64, Point2<f64>)>],
) -> Option<TofLatencySection> {
    use crhf_estimator::calib_lag::{calibration_lag, PadTrack};
    use crhf_estimator::time_offset::LagOptions;
    let tracks: Vec<PadTrack> = pads_at
        .iter()
        .zip(run.readings_by_sensor(pads_at.len()))
        .map(|(track, measured)| PadTrack {
            pixels: track
                .iter()
                .map(|(t, c)| {
                    let p = cam.undistort_pixel(*c);
                    (*t, p.x, p.y)
                })
                .collect(),
            measured,
        })
        .collect();
    let opts = LagOptions::default();
    let Some(e) = calibration_lag(&tracks, &opts) else {
        tracing::info!("{}", crhf_runs::calib::tof_latency_line(None));
        return None;
    };
    let told = e.told(&opts);
    let apply = told
        && e.lag_s.abs() >= crhf_runs::replay::LATENCY_DEAD_BAND_S
        && e.lag_s.abs() >= 3.0 * e.std_error_s;
    let section = TofLatencySection {
        estimated_ms: Some(e.lag_s * 1e3),
        std_error_ms: Some(e.std_error_s * 1e3),
        rms_px: Some(e.rms_px),
        speed_variation: Some(e.speed_variation),
        applied_ms: if apply { e.lag_s * 1e3 } else { 0.0 },
        given: false,
    };
    tracing::info!("{}", crhf_runs::calib::tof_latency_line(Some(&section)));
    Some(section)
}

/// Run the calibration and return the calib file (not yet written).
pub fn calibrate(args: &TofCalibArgs) -> anyhow::Result<CalibFile> {
    let run = RunDir::open(&args.run)?;
    if run.meta.run.kind != RunKind::TofCalibration {
        return Err(RunDirError {
            kind: crhf_platform::ErrorKind::BadInput,
            file: run.path.join("run.toml"),
            line: None,
            field: Some("run.kind".into()),
            msg: format!(
                "is {:?}; ToF calibration needs kind = \"tof_calibration\"",
                run.meta.run.kind
            ),
        }
        .into());
    }
    if let Some(ms) = args.tof_latency_ms {
        if !(ms.is_finite() && ms.abs() <= 500.0) {
            return Err(RunDirError::flag(
                "--tof-latency-ms",
                format!("--tof-latency-ms {ms}: need a finite latency within ± 500 ms"),
            )
            .into());
        }
    }
    let (cam, intrinsics_from) = camera_for_run(&run, args.camera.as_deref())?;
    let rig_sec = run.meta.rig.clone().context("run has no [rig]")?;
    let rig = rig_sensors(&rig_sec);
    let overrides: PadOverrides = match &args.pads {
        Some(p) => read_toml(p)?,
        None => PadOverrides::default(),
    };
    let specs = pad_specs(
        &rig_sec,
        &cam,
        &overrides,
        args.min_area_px,
        &run.path.join("run.toml"),
    )?;
    let mut aligner = RangeAligner::new(rig.len(), args.range_window_s);
    for r in &run.ranges {
        aligner.push(r.sensor as usize - 1, r.t_s, r.d_m);
    }
    let pb = crhf_runs::progress::bar(run.frames.len() as u64, "segmenting pads");
    // Each sensor's pad centroids (raw pixels) at their frames' times.
    let mut pads_at: Vec<Vec<(f64, Point2<f64>)>> = vec![Vec::new(); rig.len()];
    let mut stats = vec![PadStats::default(); rig.len()];
    for f in &run.frames {
        let img = run.load_frame(f)?;
        if (img.width, img.height) != (cam.width, cam.height) {
            return Err(RunDirError::file(
                &run.path.join(&f.file),
                format!(
                    "image is {}x{}, camera is {}x{}",
                    img.width, img.height, cam.width, cam.height
                ),
            )
            .into());
        }
        let pads = segment_frame(&img, &specs, &cam);
        for (k, pad) in pads.into_iter().enumerate() {
            match pad {
                Ok(p) => pads_at[k].push((f.t_s, p.centroid)),
                Err(m) => {
                    *stats[k]
                        .misses
                        .entry(miss_reason(&m).to_string())
                        .or_default() += 1
                }
            }
        }
        pb.inc(1);
    }
    pb.finish_and_clear();
    let mut latency = estimate_latency(&run, &cam, &pads_at);
    if let Some(ms) = args.tof_latency_ms {
        let l = latency.get_or_insert(TofLatencySection {
            estimated_ms: None,
            std_error_ms: None,
            rms_px: None,
            speed_variation: None,
            applied_ms: 0.0,
            given: true,
        });
        (l.applied_ms, l.given) = (ms, true);
        tracing::info!("{}", crhf_runs::calib::tof_latency_line(Some(l)));
    }
    let applied_s = latency.map_or(0.0, |l| l.applied_ms * 1e-3);
    // Each centroid paired with its sensor's range measured at the frame: read at the frame's
    // time plus the lag applied.
    let mut samples: Vec<Vec<TofSample>> = vec![Vec::new(); rig.len()];
    for (k, track) in pads_at.iter().enumerate() {
        for (t, c) in track {
            match aligner.at(k, t + applied_s) {
                Some(d) => {
                    stats[k].found += 1;
                    samples[k].push(TofSample {
                        d_m: d,
                        u_px: c.x,
                        v_px: c.y,
                    });
                }
                None => stats[k].no_range += 1,
            }
        }
    }
    for (k, (color, _)) in specs.iter().enumerate() {
        if !stats[k].misses.is_empty() || stats[k].no_range > 0 {
            tracing::info!(
                "sensor {} ({color}): pad not found in {:?}; {} frames without a range",
                k + 1,
                stats[k].misses,
                stats[k].no_range
            );
        }
    }
    let found: Vec<usize> = stats.iter().map(|s| s.found).collect();
    let (entries, tof_intrinsics) = fit_tables(&specs, &rig, &cam, &samples, &found)
        .with_context(|| format!("{}: nothing to calibrate", run.path.display()))?;
    Ok(CalibFile {
        camera: CameraSection::from_model(&cam),
        tag: run.meta.tag.clone(),
        rig: rig_sec,
        tof: entries,
        tof_intrinsics,
        tof_latency: latency,
        provenance: Provenance {
            run: run.path.display().to_string(),
            intrinsics_from,
            tool: format!("crhf {}", env!("CARGO_PKG_VERSION")),
            written_unix_s: std::time::SystemTime::now()
                .duration_since(std::time::UNIX_EPOCH)
                .map(|d| d.as_secs())
                .unwrap_or(0),
            frames: run.frames.len(),
            ..Provenance::default()
        },
    })
}

/// A synthetic ToF-calibration run of `scene` (the camera rising as `rise`) written to `dir`,
/// calibrated with the default options, `dir/calib.toml` written; its path.
pub fn synthetic(
    dir: &Path,
    scene: &crhf_runs::synth::SceneArgs,
    rise: crhf_hw_mocks::world::RisingCamera,
) -> anyhow::Result<PathBuf> {
    synthetic_with_camera(dir, scene, rise, None)
}

/// [`synthetic`], calibrated with the intrinsics of `camera` (a camera.toml) where given, else
/// run.toml's.
pub fn synthetic_with_camera(
    dir: &Path,
    scene: &crhf_runs::synth::SceneArgs,
    rise: crhf_hw_mocks::world::RisingCamera,
    camera: Option<PathBuf>,
) -> anyhow::Result<PathBuf> {
    crhf_runs::synth::tof_calibration(dir, scene, rise)?;
    let out = dir.join("calib.toml");
    calibrate(&TofCalibArgs {
        camera,
        ..TofCalibArgs::for_run(dir)
    })?
    .save(&out)?;
    Ok(out)
}

/// Run `crhf calibrate tof`.
pub fn run(cli: TofCalibCli) -> anyhow::Result<()> {
    if cli.live {
        return crate::calibrate_tof_live::run_live(&cli);
    }
    let run = cli
        .run
        .clone()
        .context("no run directory given (crhf calibrate tof RUN)")?;
    let args = TofCalibArgs {
        run,
        camera: cli.camera,
        out: cli.out,
        pads: cli.pads,
        range_window_s: cli.range_window_s,
        min_area_px: cli.min_area_px,
        tof_latency_ms: cli.tof_latency_ms,
    };
    let c = calibrate(&args)?;
    let out = args
        .out
        .clone()
        .unwrap_or_else(|| args.run.join("calib.toml"));
    c.save(&out)?;
    crhf_runs::calib::print_summary(&c);
    println!("wrote {}", out.display());
    Ok(())
}
