//! `crhf bench accuracy` (docs/targets.md): synthesise a scenario matrix (altitude 1.2 / 2 / 3 m; ToF
//! exact / σ 5 mm / σ 20 mm on a 1 cm grid; blur 0 / 0.8 px; dropouts and outliers; a dead
//! sensor; no ToF; a 1 s occlusion), calibrate the ToF rig once, replay every scene and print
//! per-axis MAE and max error for crhf, atda and fused with fused / best-of-others ratios, then
//! the issue-7 targets as pass/fail lines. With `--predictor`, the deck-motion predictor's
//! quiescent-window precision and recall on the shipped sea-state profiles.

use anyhow::Context;
use crhf_estimator::predictor::{quiet_over, DeckPredictor, DeckState, PredictorOptions};
use crhf_estimator::{Image, PixelFormat};
use crhf_hw_mocks::world::RisingCamera;
use crhf_runs::report::{accuracy, MethodAccuracy};
use crhf_runs::rundir::{read_poses, save_png, RunDir};
use crhf_runs::synth::{dynamic_deck, SceneArgs};
use std::fmt::Write as _;
use std::path::{Path, PathBuf};

/// Arguments of `crhf bench accuracy`.
#[derive(clap::Args, Debug)]
pub struct AccuracyArgs {
    /// Short scenes (3 s each) for a run of a few minutes.
    #[arg(long)]
    pub quick: bool,
    /// Scene length (s); default 3 with --quick, else 10.
    #[arg(long)]
    pub duration: Option<f64>,
    /// Working directory for the synthetic runs (default: a directory under the system temp).
    #[arg(long)]
    pub work: Option<PathBuf>,
    /// Keep the run directories (default: removed after scoring).
    #[arg(long)]
    pub keep: bool,
    /// Only scenes whose name contains this.
    #[arg(long)]
    pub only: Option<String>,
    /// Seed of image and ToF noise.
    #[arg(long, default_value_t = 7)]
    pub seed: u64,
    /// Worker threads for rendering and detection (default: all cores).
    #[arg(long)]
    pub threads: Option<usize>,
    /// Estimator options for the replays (TOML, as `crhf replay --options`); default, on the
    /// realistic bench: `tof_footprint_deg` = its beams' angle.
    #[arg(long)]
    pub options: Option<PathBuf>,
    /// Also (or, with --predictor-only, only) score the deck-motion predictor.
    #[arg(long)]
    pub predictor: bool,
    /// Score only the deck-motion predictor.
    #[arg(long)]
    pub predictor_only: bool,
    /// Predictor options (TOML, the `[predictor]` table's fields at top level).
    #[arg(long)]
    pub predictor_options: Option<PathBuf>,
    /// Motion profiles for the predictor (default: the shipped sea-state profiles).
    #[arg(long, value_delimiter = ',')]
    pub profiles: Option<Vec<PathBuf>>,
    /// The bench the scenes are rendered on: `ideal` (the exact model; the targets of
    /// docs/targets.md) or `realistic` (docs/fusion.md: rig bent 3 mm / 1.5°, ToF 20 ± 2 ms late,
    /// a lens known only through camera calibration, which is run first).
    #[arg(long, default_value = "ideal", value_parser = ["ideal", "realistic"])]
    pub bench: String,
}

/// What is done to a synthesised scene before replay.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Tamper {
    /// Nothing.
    None,
    /// Sensor 4 never reads.
    DeadSensor,
    /// No ToF reading at all.
    NoTof,
    /// Frames in [from, from + len) show no tag (black), ranges continue.
    Occlusion {
        /// Start (s).
        from_s: f64,
        /// Length (s).
        len_s: f64,
    },
}

/// One scene of the matrix.
#[derive(Debug, Clone)]
pub struct Scene {
    /// Name (printed, and the run directory's name).
    pub name: String,
    /// Nominal deck height (m).
    pub height_m: f64,
    /// Sensor and image options.
    pub args: SceneArgs,
    /// Post-synthesis change.
    pub tamper: Tamper,
}

/// The scenario matrix of issue 7.
pub fn scenes(seed: u64, duration_s: f64) -> Vec<Scene> {
    let mut v = Vec::new();
    let tofs: [(&str, f64, f64); 3] = [
        ("exact", 0.0, 0.0),
        ("s5", 5.0, 1.0),
        ("s20q10", 20.0, 10.0),
    ];
    for h in [1.2, 2.0, 3.0] {
        for (tn, sigma, q) in tofs {
            for blur in [0.0, 0.8] {
                v.push(Scene {
                    name: format!("h{h:.1}-tof_{tn}-blur{blur:.1}"),
                    height_m: h,
                    args: SceneArgs {
                        seed,
                        tof_sigma_mm: sigma,
                        tof_quantum_mm: q,
                        blur_px: blur,
                        ..SceneArgs::default()
                    },
                    tamper: Tamper::None,
                });
            }
        }
    }
    let base = |seed| SceneArgs {
        seed,
        tof_sigma_mm: 5.0,
        tof_quantum_mm: 1.0,
        blur_px: 0.8,
        ..SceneArgs::default()
    };
    v.push(Scene {
        name: "h2.0-tof_s5-dropout20-outlier2".into(),
        height_m: 2.0,
        args: SceneArgs {
            tof_dropout: 0.2,
            tof_outlier: 0.02,
            ..base(seed)
        },
        tamper: Tamper::None,
    });
    v.push(Scene {
        name: "h2.0-tof_s5-sensor4_dead".into(),
        height_m: 2.0,
        args: base(seed),
        tamper: Tamper::DeadSensor,
    });
    v.push(Scene {
        name: "h2.0-no_tof".into(),
        height_m: 2.0,
        args: base(seed),
        tamper: Tamper::NoTof,
    });
    let occl_len = 1.0;
    v.push(Scene {
        name: "h2.0-tof_s5-occlusion1s".into(),
        height_m: 2.0,
        args: base(seed),
        tamper: Tamper::Occlusion {
            from_s: (duration_s - occl_len).max(0.0) * 0.5,
            len_s: occl_len,
        },
    });
    v
}

fn tamper(run: &Path, t: Tamper) -> anyhow::Result<()> {
    let ranges = run.join("ranges.csv");
    match t {
        Tamper::None => {}
        Tamper::DeadSensor | Tamper::NoTof => {
            let text = std::fs::read_to_string(&ranges)
                .with_context(|| format!("reading {}", ranges.display()))?;
            let mut out = String::new();
            for (i, l) in text.lines().enumerate() {
                let f: Vec<&str> = l.split(',').collect();
                if i > 0 && f.len() >= 3 {
                    if t == Tamper::NoTof {
                        continue;
                    }
                    if f[1] == "4" {
                        let _ = writeln!(out, "{},{},,", f[0], f[1]);
                        continue;
                    }
                }
                out.push_str(l);
                out.push('\n');
            }
            std::fs::write(&ranges, out)
                .with_context(|| format!("writing {}", ranges.display()))?;
        }
        Tamper::Occlusion { from_s, len_s } => {
            let rd = RunDir::open(run)?;
            let (w, h) = (rd.meta.camera.width, rd.meta.camera.height);
            let black = Image::new(w, h, PixelFormat::Gray8);
            for f in &rd.frames {
                if f.t_s >= from_s - 1e-9 && f.t_s < from_s + len_s - 1e-9 {
                    save_png(&run.join(&f.file), &black)?;
                }
            }
        }
    }
    Ok(())
}

/// Occlusion behaviour of the fused method in a scene with a tag-less interval.
#[derive(Debug, Clone, Default)]
pub struct OcclusionCheck {
    /// Frames inside the occlusion.
    pub occluded: usize,
    /// Of those, frames whose fused row is valid and not flagged `plane_only` (stale).
    pub unflagged_valid: usize,
    /// Of those, frames flagged `plane_only`.
    pub plane_only: usize,
    /// Frames after the tag reappears until fused is valid and unflagged again.
    pub frames_to_recover: Option<usize>,
}

fn occlusion_check(
    poses: &[crhf_runs::rundir::PoseRow],
    from_s: f64,
    len_s: f64,
) -> OcclusionCheck {
    let mut c = OcclusionCheck::default();
    let end = from_s + len_s;
    let mut after = 0usize;
    for r in poses.iter().filter(|r| r.method == "fused") {
        let mode = r.mode.as_deref().unwrap_or("");
        if r.t_s >= from_s - 1e-9 && r.t_s < end - 1e-9 {
            c.occluded += 1;
            if r.valid && mode == "plane_only" {
                c.plane_only += 1;
            } else if r.valid {
                c.unflagged_valid += 1;
            }
        } else if r.t_s >= end - 1e-9 && c.frames_to_recover.is_none() {
            after += 1;
            if r.valid && mode != "plane_only" {
                c.frames_to_recover = Some(after);
            }
        }
    }
    c
}

/// The scores of one scene.
#[derive(Debug, Clone)]
pub struct SceneResult {
    /// The scene.
    pub scene: Scene,
    /// Accuracy per method.
    pub acc: Vec<MethodAccuracy>,
    /// Accuracy per method on the common frame set (frames every method has valid).
    pub common: Vec<MethodAccuracy>,
    /// Occlusion behaviour, for the occlusion scene.
    pub occlusion: Option<OcclusionCheck>,
}

impl SceneResult {
    /// A method's accuracy.
    pub fn method(&self, m: &str) -> Option<&MethodAccuracy> {
        self.acc.iter().find(|a| a.method == m)
    }

    /// Per axis (x, y, z, roll, pitch, yaw): fused MAE / the better of crhf and atda (methods
    /// without a scored frame do not count).
    pub fn ratios(&self) -> Option<[f64; 6]> {
        ratios_of(&self.acc)
    }

    /// [`Self::ratios`] on the common frame set.
    pub fn common_ratios(&self) -> Option<[f64; 6]> {
        ratios_of(&self.common)
    }
}

/// Per axis: fused MAE / the better of crhf and atda among `acc`.
fn ratios_of(acc: &[MethodAccuracy]) -> Option<[f64; 6]> {
    let method = |m: &str| acc.iter().find(|a| a.method == m);
    let f = method("fused").filter(|a| a.scored > 0)?;
    let others: Vec<&MethodAccuracy> = ["crhf", "atda"]
        .iter()
        .filter_map(|m| method(m))
        .filter(|a| a.scored > 0)
        .collect();
    if others.is_empty() {
        return None;
    }
    let mut r = [0.0; 6];
    for (k, v) in r.iter_mut().enumerate() {
        let get = |a: &MethodAccuracy| if k < 3 { a.mae_t[k] } else { a.mae_r[k - 3] };
        let best = others.iter().map(|a| get(a)).fold(f64::INFINITY, f64::min);
        *v = get(f) / best.max(1e-12);
    }
    Some(r)
}

/// Synthesise, replay and score one scene under `work` with the shared calibration.
pub fn run_scene(
    scene: &Scene,
    work: &Path,
    calib: &Path,
    duration_s: f64,
    threads: usize,
    options: Option<&Path>,
    latency: crhf_runs::replay::TofLatency,
) -> anyhow::Result<SceneResult> {
    let dir = work.join(&scene.name);
    if dir.exists() {
        std::fs::remove_dir_all(&dir).with_context(|| format!("clearing {}", dir.display()))?;
    }
    crhf_runs::synth::flight(
        &dir,
        &scene.args,
        Box::new(dynamic_deck(scene.height_m, 1.0)),
        duration_s,
        format!("crhf bench accuracy scene {}", scene.name),
    )?;
    tamper(&dir, scene.tamper)?;
    let poses_path = dir.join("poses.csv");
    crhf_runs::replay::replay_to_file_with(
        &dir,
        Some(calib),
        options,
        &poses_path,
        threads,
        crhf_runs::replay::ReplayOverrides {
            mode: None,
            latency,
        },
    )?;
    let rd = RunDir::open(&dir)?;
    let truth = rd.truth.context("synthetic run without truth")?;
    let poses = read_poses(&poses_path)?;
    let acc = accuracy(&poses, &truth);
    let common = crhf_runs::report::accuracy_common(&poses, &truth);
    let occlusion = match scene.tamper {
        Tamper::Occlusion { from_s, len_s } => Some(occlusion_check(&poses, from_s, len_s)),
        _ => None,
    };
    Ok(SceneResult {
        scene: scene.clone(),
        acc,
        common,
        occlusion,
    })
}

/// The results as a table: per scene, MAE and max per axis for each method, then the ratio row.
pub fn format_results(results: &[SceneResult]) -> String {
    let mut s = String::new();
    let _ = writeln!(
        s,
        "{:<34} {:<6} | {:>7} {:>7} {:>7} {:>7} {:>7} {:>7} | {:>7} {:>7} {:>7} {:>7} {:>7} {:>7} | {:>6} {:>5}",
        "scene", "method", "x mm", "y mm", "z mm", "roll°", "pitch°", "yaw°", "max x", "max y",
        "max z", "max r°", "max p°", "max yw°", "tilt°", "cov%"
    );
    let _ = writeln!(
        s,
        "{:<34} {:<6} | {:^47} | {:^47} |",
        "", "", "mean absolute error", "max absolute error"
    );
    for r in results {
        for m in ["crhf", "atda", "fused"] {
            let Some(a) = r.method(m) else { continue };
            let mm = |v: f64| v * 1000.0;
            let dg = f64::to_degrees;
            if a.scored == 0 {
                let _ = writeln!(
                    s,
                    "{:<34} {:<6} | {:^47} | {:^47} | {:>6} {:>5.1}",
                    r.scene.name, m, "no valid frame", "", "", 0.0
                );
                continue;
            }
            let _ = writeln!(
                s,
                "{:<34} {:<6} | {:>7.3} {:>7.3} {:>7.3} {:>7.3} {:>7.3} {:>7.3} | {:>7.2} {:>7.2} {:>7.2} {:>7.2} {:>7.2} {:>7.2} | {:>6.2} {:>5.1}",
                r.scene.name,
                m,
                mm(a.mae_t[0]),
                mm(a.mae_t[1]),
                mm(a.mae_t[2]),
                dg(a.mae_r[0]),
                dg(a.mae_r[1]),
                dg(a.mae_r[2]),
                mm(a.max_t[0]),
                mm(a.max_t[1]),
                mm(a.max_t[2]),
                dg(a.max_r[0]),
                dg(a.max_r[1]),
                dg(a.max_r[2]),
                dg(a.max_tilt),
                100.0 * a.coverage()
            );
        }
        if let Some(q) = r.ratios() {
            let _ = writeln!(
                s,
                "{:<34} {:<6} | {:>7.2} {:>7.2} {:>7.2} {:>7.2} {:>7.2} {:>7.2} |",
                r.scene.name, "ratio", q[0], q[1], q[2], q[3], q[4], q[5]
            );
        }
        // The same methods on the frames all of them have valid.
        let n = r.common.first().map_or(0, |a| a.scored);
        for m in ["crhf", "atda", "fused"] {
            let Some(a) = r.common.iter().find(|a| a.method == m && a.scored > 0) else {
                continue;
            };
            let _ = writeln!(
                s,
                "{:<34} {:<6} | {:>7.3} {:>7.3} {:>7.3} {:>7.3} {:>7.3} {:>7.3} | common frames: {n}",
                r.scene.name,
                format!("{m}="),
                a.mae_t[0] * 1e3,
                a.mae_t[1] * 1e3,
                a.mae_t[2] * 1e3,
                a.mae_r[0].to_degrees(),
                a.mae_r[1].to_degrees(),
                a.mae_r[2].to_degrees(),
            );
        }
        if let Some(q) = r.common_ratios() {
            let _ = writeln!(
                s,
                "{:<34} {:<6} | {:>7.2} {:>7.2} {:>7.2} {:>7.2} {:>7.2} {:>7.2} |",
                r.scene.name, "ratio=", q[0], q[1], q[2], q[3], q[4], q[5]
            );
        }
        if let Some(o) = &r.occlusion {
            let _ = writeln!(
                s,
                "{:<34} occlusion: {} frames, {} flagged plane_only, {} valid unflagged (stale), recovered {}",
                r.scene.name,
                o.occluded,
                o.plane_only,
                o.unflagged_valid,
                o.frames_to_recover
                    .map(|n| format!("on frame {n} after reappearance"))
                    .unwrap_or_else(|| "never".into())
            );
        }
    }
    s
}

/// The issue-7 targets as (description, pass) lines.
pub fn targets(results: &[SceneResult]) -> Vec<(String, bool)> {
    let mut v = Vec::new();
    let axes = ["x", "y", "z", "roll", "pitch", "yaw"];
    let mut worst = (0.0f64, String::new());
    let mut fails = Vec::new();
    for r in results {
        if let Some(q) = r.ratios() {
            for (k, x) in q.iter().enumerate() {
                if *x > worst.0 {
                    worst = (*x, format!("{} {}", r.scene.name, axes[k]));
                }
                if *x > 1.05 {
                    fails.push(format!("{} {} {:.2}", r.scene.name, axes[k], x));
                }
            }
        }
    }
    v.push((
        format!(
            "every scene: fused per-axis MAE ≤ 1.05 × best of crhf/atda (worst {:.3} at {}){}",
            worst.0,
            worst.1,
            if fails.is_empty() {
                String::new()
            } else {
                format!("; over: {}", fails.join(", "))
            }
        ),
        fails.is_empty(),
    ));
    for r in results.iter().filter(|r| {
        r.scene.height_m == 3.0
            && r.scene.args.tof_sigma_mm == 5.0
            && r.scene.tamper == Tamper::None
    }) {
        if let (Some(f), Some(a)) = (r.method("fused"), r.method("atda")) {
            let tilt = |m: &MethodAccuracy| m.mae_r[0].hypot(m.mae_r[1]);
            let zr = f.mae_t[2] / a.mae_t[2].max(1e-12);
            let tr = tilt(f) / tilt(a).max(1e-12);
            v.push((
                format!(
                    "{}: fused z MAE / atda {:.2}, tilt (roll⊕pitch) MAE / atda {:.2} (≤ 0.5); max tilt error {:.2}° (≤ 5°)",
                    r.scene.name,
                    zr,
                    tr,
                    f.max_tilt.to_degrees()
                ),
                zr <= 0.5 && tr <= 0.5 && f.max_tilt.to_degrees() <= 5.0,
            ));
        }
    }
    for r in results
        .iter()
        .filter(|r| r.scene.args.tof_sigma_mm == 0.0 && r.scene.tamper == Tamper::None)
    {
        if let Some(f) = r.method("fused") {
            let t = f.mae_t.iter().fold(0.0f64, |a, b| a.max(*b)) * 1000.0;
            let a = f.mae_r.iter().fold(0.0f64, |a, b| a.max(*b)).to_degrees();
            v.push((
                format!(
                    "{}: fused worst-axis MAE {:.3} mm (≤ 0.2), {:.3}° (≤ 0.1)",
                    r.scene.name, t, a
                ),
                t <= 0.2 && a <= 0.1,
            ));
        }
    }
    for r in results {
        if let Some(o) = &r.occlusion {
            let ok = o.unflagged_valid == 0 && o.frames_to_recover.is_some_and(|n| n <= 2);
            v.push((
                format!(
                    "{}: occlusion flagged ({} of {} frames plane_only, {} stale), valid again on frame {} (≤ 2)",
                    r.scene.name,
                    o.plane_only,
                    o.occluded,
                    o.unflagged_valid,
                    o.frames_to_recover.map(|n| n.to_string()).unwrap_or_else(|| "never".into())
                ),
                ok,
            ));
        }
    }
    v
}

/// Render the ToF calibration run once and calibrate it; returns the calib.toml path.
pub fn shared_calibration(work: &Path, seed: u64) -> anyhow::Result<PathBuf> {
    shared_calibration_on(work, seed, None)
}

/// [`shared_calibration`] on `bench` (`Some("realistic")`: the camera is calibrated first from
/// 20 synthetic chessboard views through the scenes' lens, and the ToF calibration uses it).
pub fn shared_calibration_on(
    work: &Path,
    seed: u64,
    bench: Option<&str>,
) -> anyhow::Result<PathBuf> {
    let dir = work.join("tof-calibration");
    for d in [&dir, &work.join("camera-calibration")] {
        if d.exists() {
            std::fs::remove_dir_all(d).with_context(|| format!("clearing {}", d.display()))?;
        }
    }
    let scene = SceneArgs {
        seed,
        tof_quantum_mm: 0.0,
        bench: bench.map(str::to_string),
        ..SceneArgs::default()
    };
    let camera = if scene.realistic() {
        let (out, _) = crhf_calibration::calibrate_camera::calibrate_synthetic(
            &work.join("camera-calibration"),
            scene.world_config()?.camera,
            seed,
        )?;
        Some(out)
    } else {
        None
    };
    crhf_runs::synth::tof_calibration(
        &dir,
        &scene,
        RisingCamera {
            start_m: 0.3,
            end_m: 3.5,
            duration_s: 4.0,
            steps: scene.calibration_steps(),
        },
    )?;
    let args = crhf_calibration::calibrate_tof::TofCalibArgs {
        camera,
        ..crhf_calibration::calibrate_tof::TofCalibArgs::for_run(&dir)
    };
    let c = crhf_calibration::calibrate_tof::calibrate(&args)?;
    let out = dir.join("calib.toml");
    c.save(&out)?;
    Ok(out)
}

/// Length of the realistic bench's latency-calibration flight (s): a scene's 10 s pins the lag
/// at 1.2 and 2 m (18.6 ± 0.8, 18.9 ± 1.7 ms for 20 ± 2) but not at 3 m or with σ 20 mm ranges
/// (± 5–16 ms, over the 3 ms an estimate needs); 30 s at 1.5 m gives 21.4 ± 0.7 ms.
pub const LATENCY_FLIGHT_S: f64 = 30.0;

/// The ToF latency of the realistic bench, as a user finds it once for a rig: a
/// [`LATENCY_FLIGHT_S`] flight of the dynamic deck at 1.5 m replayed with the estimate
/// (`crhf replay` prints the same), then given to every scene as `--tof-latency-ms` would.
/// Falls back to each scene's own estimate when the flight does not tell it.
pub fn shared_latency(
    work: &Path,
    calib: &Path,
    seed: u64,
    threads: usize,
) -> anyhow::Result<crhf_runs::replay::TofLatency> {
    use crhf_runs::replay::TofLatency;
    let dir = work.join("latency-calibration");
    if dir.exists() {
        std::fs::remove_dir_all(&dir).with_context(|| format!("clearing {}", dir.display()))?;
    }
    let scene = SceneArgs {
        seed: seed ^ 0x1A7E,
        bench: Some("realistic".into()),
        ..SceneArgs::default()
    };
    eprintln!(
        "estimating the ToF latency from a {LATENCY_FLIGHT_S} s flight at 1.5 m in {}",
        dir.display()
    );
    crhf_runs::synth::flight(
        &dir,
        &scene,
        Box::new(dynamic_deck(1.5, 1.0)),
        LATENCY_FLIGHT_S,
        "crhf bench accuracy: ToF latency calibration flight".into(),
    )?;
    let s = crhf_runs::replay::replay_to_file(
        &dir,
        Some(calib),
        None,
        &dir.join("poses.csv"),
        threads,
    )?;
    let l = s.tof_latency;
    Ok(match (l.estimated_s, l.std_error_s) {
        (Some(e), Some(se)) => {
            println!(
                "ToF latency from the {LATENCY_FLIGHT_S} s calibration flight: {:.1} ms (± {:.1} ms){}, {:.1} ms given to every scene",
                e * 1e3,
                se * 1e3,
                match l.joined {
                    Some((c, cs)) => format!(
                        ", joined with the ToF calibration's {:.1} ms (± {:.1} ms)",
                        c * 1e3,
                        cs * 1e3
                    ),
                    None => String::new(),
                },
                l.applied_s * 1e3
            );
            TofLatency::Fixed(l.applied_s)
        }
        _ => {
            println!(
                "ToF latency not told by the {LATENCY_FLIGHT_S} s calibration flight: each scene estimates its own"
            );
            TofLatency::Estimate
        }
    })
}

/// Run `crhf bench accuracy`.
pub fn run(a: AccuracyArgs) -> anyhow::Result<()> {
    let threads = a.threads.unwrap_or_else(crhf_runs::replay::default_threads);
    if !a.predictor_only {
        let duration = a.duration.unwrap_or(if a.quick { 3.0 } else { 10.0 });
        let work = a.work.clone().unwrap_or_else(|| {
            std::env::temp_dir().join(format!("crhf-bench-accuracy-{}", std::process::id()))
        });
        std::fs::create_dir_all(&work).with_context(|| format!("creating {}", work.display()))?;
        eprintln!(
            "calibrating the ToF rig (synthetic rise 0.3 → 3.5 m) in {}",
            work.display()
        );
        let calib = shared_calibration_on(&work, a.seed, Some(a.bench.as_str()))?;
        let latency = if a.bench == "realistic" {
            shared_latency(&work, &calib, a.seed, threads)?
        } else {
            crhf_runs::replay::TofLatency::Estimate
        };
        // The realistic bench's beams have a footprint; the estimator is told their angle, as
        // the sensors' datasheet gives it, unless --options says otherwise.
        let options = match (&a.options, a.bench.as_str()) {
            (None, "realistic") => {
                let p = work.join("estimator.toml");
                let opts = crhf_estimator::frame::EstimatorOptions {
                    tof_footprint_deg: SceneArgs {
                        bench: Some("realistic".into()),
                        ..SceneArgs::default()
                    }
                    .footprint_deg(),
                    ..Default::default()
                };
                crhf_runs::rundir::write_toml(&p, &opts)?;
                Some(p)
            }
            (o, _) => o.clone(),
        };
        let list: Vec<Scene> = scenes(a.seed, duration)
            .into_iter()
            .filter(|s| a.only.as_deref().is_none_or(|o| s.name.contains(o)))
            .map(|mut s| {
                s.args.bench = Some(a.bench.clone());
                s
            })
            .collect();
        let pb = crhf_runs::progress::bar(list.len() as u64, "scenes");
        let mut results = Vec::new();
        for s in &list {
            pb.set_message(s.name.clone());
            let r = run_scene(
                s,
                &work,
                &calib,
                duration,
                threads,
                options.as_deref(),
                latency,
            )
            .with_context(|| format!("scene {}", s.name))?;
            if !a.keep {
                let _ = std::fs::remove_dir_all(work.join(&s.name));
            }
            results.push(r);
            pb.inc(1);
        }
        pb.finish_and_clear();
        println!(
            "crhf bench accuracy: {} scenes of {duration} s at 20 Hz, built-in dynamic deck, {} bench, seed {} (rows `method=` and `ratio=`: the frames every method has valid)",
            results.len(),
            a.bench,
            a.seed
        );
        print!("{}", format_results(&results));
        println!();
        for (d, ok) in targets(&results) {
            println!("[{}] {d}", if ok { "PASS" } else { "FAIL" });
        }
        if !a.keep {
            let _ = std::fs::remove_dir_all(&work);
        } else {
            println!("run directories kept in {}", work.display());
        }
    }
    if a.predictor || a.predictor_only {
        let profiles = a.profiles.clone().unwrap_or_else(|| {
            ["sea-state-3.toml", "sea-state-5-scaled.toml"]
                .iter()
                .map(|p| PathBuf::from("profiles").join(p))
                .collect()
        });
        let popts: PredictorOptions = match &a.predictor_options {
            Some(p) => crhf_runs::rundir::read_toml(p)?,
            None => PredictorOptions::default(),
        };
        println!();
        println!(
            "deck-motion predictor: quiescent windows (tilt < {:.1}°, |heave rate| < {:.0} mm/s for ≥ {:.1} s), fed the profile's truth + noise (σ 0.5 mm, 0.1°) at 20 Hz",
            popts.tilt_limit_rad.to_degrees(),
            popts.heave_rate_limit_m_s * 1e3,
            popts.min_quiet_s
        );
        println!(
            "{:<28} {:>8} {:>10} {:>8} {:>8} {:>10} {:>8}",
            "profile", "horizon", "truth quiet", "precision", "recall", "announced", "bound"
        );
        let mut worst2 = f64::INFINITY;
        let mut bound2 = f64::INFINITY;
        for p in &profiles {
            let prof = crhf_platform::motion::Profile::load(p)
                .map_err(|e| anyhow::anyhow!("{e}"))
                .with_context(|| format!("loading {}", p.display()))?;
            for h in [1.0, 2.0, 3.0] {
                let s = predictor_score(&prof, h, a.seed, popts);
                // What no predictor can beat on this profile (crate::predictability).
                let b = crate::predictability::precision_bound(p, h, &popts, a.seed)?;
                println!(
                    "{:<28} {:>6.1} s {:>9.1}% {:>8.3} {:>8.3} {:>10} {:>8}",
                    prof.name(),
                    h,
                    100.0 * s.truth_quiet_fraction,
                    s.precision,
                    s.recall,
                    s.announced,
                    b.map(|b| format!("{:.3}", b.bound))
                        .unwrap_or_else(|| "-".into())
                );
                if h == 2.0 && s.announced > 0 {
                    worst2 = worst2.min(s.precision);
                    if let Some(b) = b {
                        bound2 = bound2.min(b.bound);
                    }
                }
            }
        }
        if worst2.is_finite() {
            println!(
                "[{}] quiescent-window precision at 2 s ≥ 0.8 on every profile (worst {worst2:.3})",
                if worst2 >= 0.8 { "PASS" } else { "FAIL" }
            );
            if bound2 < 0.8 {
                println!(
                    "       no predictor can reach 0.8 there: the bound (forecast-error trajectories that are \
                     themselves quiescent, Anderson's inequality; docs/fusion.md) is {bound2:.3}"
                );
            }
        } else {
            println!("[FAIL] no quiescent window announced at 2 s");
        }
    }
    Ok(())
}

/// Precision and recall of predicted quiescent windows at one horizon.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PredictorScore {
    /// Of the announced instants, the fraction truly quiescent.
    pub precision: f64,
    /// Of the truly quiescent instants, the fraction announced.
    pub recall: f64,
    /// Instants announced.
    pub announced: usize,
    /// Fraction of scored instants truly quiescent.
    pub truth_quiet_fraction: f64,
}

/// Feed a profile's heave/roll/pitch (plus estimator-like noise) to the predictor at 20 Hz and
/// score its `horizon_s` quiescent-window announcements against the profile's own truth,
/// every 0.1 s once the predictor has its history.
pub fn predictor_score(
    prof: &crhf_platform::motion::Profile,
    horizon_s: f64,
    seed: u64,
    opts: PredictorOptions,
) -> PredictorScore {
    use rand::SeedableRng;
    use rand_distr::{Distribution, Normal};
    let mut rng = rand::rngs::StdRng::seed_from_u64(seed);
    let nz = Normal::new(0.0, 0.0005).expect("σ > 0");
    let na = Normal::new(0.0, 0.1f64.to_radians()).expect("σ > 0");
    let state = |t: f64| {
        let p = prof.sample(t).pose;
        DeckState {
            heave_m: p.z,
            roll_rad: p.roll,
            pitch_rad: p.pitch,
        }
    };
    let dt = opts.sample_dt_s;
    let mut pred = DeckPredictor::new(opts);
    let (mut tp, mut fp, mut fneg, mut quiet, mut scored) =
        (0usize, 0usize, 0usize, 0usize, 0usize);
    let rate = 20.0;
    let n = (prof.duration() * rate) as usize;
    let every = (dt * rate).round().max(1.0) as usize;
    for k in 0..n {
        let t = k as f64 / rate;
        let s = state(t);
        pred.push(
            t,
            DeckState {
                heave_m: s.heave_m + nz.sample(&mut rng),
                roll_rad: s.roll_rad + na.sample(&mut rng),
                pitch_rad: s.pitch_rad + na.sample(&mut rng),
            },
        );
        if k % every != 0 {
            continue;
        }
        let Some(announced) = pred.quiet_at(horizon_s) else {
            continue;
        };
        // Truth on the same grid, from the instant the announcement is about.
        let steps = ((horizon_s + opts.min_quiet_s) / dt).ceil() as usize + 2;
        let traj: Vec<DeckState> = (0..=steps).map(|i| state(t + i as f64 * dt)).collect();
        let from = ((horizon_s / dt).round() as usize).max(1);
        let Some(truly) = quiet_over(&traj, dt, from, &opts, 1.0) else {
            continue;
        };
        if t + horizon_s + opts.min_quiet_s > prof.duration() {
            break;
        }
        scored += 1;
        quiet += truly as usize;
        match (announced, truly) {
            (true, true) => tp += 1,
            (true, false) => fp += 1,
            (false, true) => fneg += 1,
            _ => {}
        }
    }
    PredictorScore {
        precision: if tp + fp > 0 {
            tp as f64 / (tp + fp) as f64
        } else {
            f64::NAN
        },
        recall: if tp + fneg > 0 {
            tp as f64 / (tp + fneg) as f64
        } else {
            f64::NAN
        },
        announced: tp + fp,
        truth_quiet_fraction: quiet as f64 / scored.max(1) as f64,
    }
}
