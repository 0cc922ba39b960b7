//! `crhf validate --config bench.toml --profile P`: fly a profile on the bench (real devices through
//! the daemon, or the mocked bench of a `[sim]` section), record the run, score every method against
//! FK truth in the paper's Table 5 layout and judge one method per axis against `[validate]`.

use anyhow::Context;
use crhf_daemon::config::DaemonConfig;
use crhf_daemon::mock_bench::MockBenchArgs;
use crhf_platform::{ErrorKind, KindedError};
use crhf_runs::report::{accuracy, format_table, MethodAccuracy};
use serde::Deserialize;
use std::path::PathBuf;

/// Arguments of `crhf validate`.
#[derive(clap::Args, Debug, Clone)]
pub struct ValidateArgs {
    /// The bench's TOML (docs/bench.toml for real devices, docs/bench-sim.toml for the mocks).
    #[arg(long)]
    pub config: PathBuf,
    /// Motion profile to fly (default: `[stewart].profile` / `[sim].profile`).
    #[arg(long)]
    pub profile: Option<PathBuf>,
    /// calib.toml to validate (default: the config's `calib`).
    #[arg(long)]
    pub calib: Option<PathBuf>,
    /// Run directory to record (default: `[record].dir`, else `validate-runs/{time}`); must be new.
    #[arg(long)]
    pub out: Option<PathBuf>,
    /// Stop after this many seconds (default: when the profile has been flown).
    #[arg(long)]
    pub duration: Option<f64>,
}

/// The six axes of the accuracy table: name, unit.
pub const AXES: [(&str, &str); 6] = [
    ("x", "mm"),
    ("y", "mm"),
    ("z", "mm"),
    ("roll", "deg"),
    ("pitch", "deg"),
    ("yaw", "deg"),
];

/// `[validate]`: which method is judged and its per-axis mean-absolute-error limits.
#[derive(Debug, Clone, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct ValidateConfig {
    /// Method judged: `fused` (default), `crhf` or `atda`; every method is shown.
    #[serde(default = "default_method")]
    pub method: String,
    /// MAE limit on x (mm).
    #[serde(default = "default_mm")]
    pub x_mm: f64,
    /// MAE limit on y (mm).
    #[serde(default = "default_mm")]
    pub y_mm: f64,
    /// MAE limit on z (mm).
    #[serde(default = "default_mm")]
    pub z_mm: f64,
    /// MAE limit on roll (degrees).
    #[serde(default = "default_deg")]
    pub roll_deg: f64,
    /// MAE limit on pitch (degrees).
    #[serde(default = "default_deg")]
    pub pitch_deg: f64,
    /// MAE limit on yaw (degrees).
    #[serde(default = "default_deg")]
    pub yaw_deg: f64,
    /// Smallest fraction of frames the judged method must score (valid pose with truth).
    #[serde(default = "default_coverage")]
    pub min_coverage: f64,
}

fn default_method() -> String {
    "fused".into()
}
fn default_mm() -> f64 {
    5.0
}
fn default_deg() -> f64 {
    1.5
}
fn default_coverage() -> f64 {
    0.9
}

impl Default for ValidateConfig {
    fn default() -> Self {
        ValidateConfig {
            method: default_method(),
            x_mm: default_mm(),
            y_mm: default_mm(),
            z_mm: default_mm(),
            roll_deg: default_deg(),
            pitch_deg: default_deg(),
            yaw_deg: default_deg(),
            min_coverage: default_coverage(),
        }
    }
}

impl ValidateConfig {
    /// The six limits in [`AXES`] order (mm, degrees).
    pub fn limits(&self) -> [f64; 6] {
        [
            self.x_mm,
            self.y_mm,
            self.z_mm,
            self.roll_deg,
            self.pitch_deg,
            self.yaw_deg,
        ]
    }

    /// Values serde cannot check: `Err((key, why))`.
    pub fn check(&self) -> Result<(), (String, String)> {
        if !["fused", "crhf", "atda"].contains(&self.method.as_str()) {
            return Err((
                "method".into(),
                format!("{:?} is not fused, crhf or atda", self.method),
            ));
        }
        for ((axis, unit), v) in AXES.iter().zip(self.limits()) {
            if !(v > 0.0 && v.is_finite()) {
                return Err((format!("{axis}_{unit}"), format!("{v} must be positive")));
            }
        }
        if !(0.0..=1.0).contains(&self.min_coverage) {
            return Err(("min_coverage".into(), "must be within 0..=1".into()));
        }
        Ok(())
    }
}

/// One axis judged.
#[derive(Debug, Clone, PartialEq)]
pub struct AxisVerdict {
    /// Axis name (`x` … `yaw`).
    pub axis: &'static str,
    /// Unit of `mae` and `limit` (`mm` or `deg`).
    pub unit: &'static str,
    /// Mean absolute error measured.
    pub mae: f64,
    /// Limit from `[validate]`.
    pub limit: f64,
    /// `mae <= limit`.
    pub pass: bool,
}

/// The verdict on one method.
#[derive(Debug, Clone, PartialEq)]
pub struct Verdict {
    /// Method judged.
    pub method: String,
    /// Per axis, [`AXES`] order.
    pub axes: Vec<AxisVerdict>,
    /// Fraction of frames scored.
    pub coverage: f64,
    /// Required coverage.
    pub min_coverage: f64,
}

impl Verdict {
    /// Names of what failed: axes over their limit, and `coverage` when too few frames scored.
    pub fn failing(&self) -> Vec<String> {
        let mut f: Vec<String> = self
            .axes
            .iter()
            .filter(|a| !a.pass)
            .map(|a| a.axis.to_string())
            .collect();
        if self.coverage < self.min_coverage {
            f.push("coverage".into());
        }
        f
    }

    /// Every axis within its limit and enough frames scored.
    pub fn pass(&self) -> bool {
        self.failing().is_empty()
    }
}

/// Judge `method` of `acc` against `tol`; a method with no rows fails on coverage.
pub fn judge(acc: &[MethodAccuracy], tol: &ValidateConfig) -> Verdict {
    let m = acc.iter().find(|a| a.method == tol.method);
    let axes = AXES
        .iter()
        .zip(tol.limits())
        .enumerate()
        .map(|(k, ((axis, unit), limit))| {
            let mae = match m {
                Some(a) if a.scored > 0 && k < 3 => a.mae_t[k] * 1000.0,
                Some(a) if a.scored > 0 => a.mae_r[k - 3].to_degrees(),
                _ => f64::NAN,
            };
            AxisVerdict {
                axis,
                unit,
                mae,
                limit,
                // NaN (nothing scored) fails.
                pass: mae <= limit,
            }
        })
        .collect();
    Verdict {
        method: tol.method.clone(),
        axes,
        coverage: m.map(MethodAccuracy::coverage).unwrap_or(0.0),
        min_coverage: tol.min_coverage,
    }
}

/// The verdict as text: one line per axis, then PASS or FAIL naming what failed.
pub fn format_verdict(v: &Verdict) -> String {
    let mut s = format!(
        "validation of `{}` (mean absolute error ≤ limit):\n",
        v.method
    );
    for a in &v.axes {
        s.push_str(&format!(
            "  {:<6} {:>8.3} {:<3} ≤ {:>7.3} {:<3}  {}\n",
            a.axis,
            a.mae,
            a.unit,
            a.limit,
            a.unit,
            if a.pass { "PASS" } else { "FAIL" }
        ));
    }
    s.push_str(&format!(
        "  coverage {:>6.1} %  ≥ {:>5.1} %      {}\n",
        100.0 * v.coverage,
        100.0 * v.min_coverage,
        if v.coverage >= v.min_coverage {
            "PASS"
        } else {
            "FAIL"
        }
    ));
    if v.pass() {
        s.push_str("PASS\n");
    } else {
        s.push_str(&format!("FAIL: {}\n", v.failing().join(", ")));
    }
    s
}

/// `crhf validate` judged the calibration not good enough: this crate's one error type, of kind
/// [`ErrorKind::ValidationFailed`] (exit code [`crhf_platform::error::VALIDATION_FAILED`]); every
/// other failure here is a lower crate's error with context.
#[derive(Debug, thiserror::Error)]
#[error("validation FAILED for `{method}` on {}: see {}", failing.join(", "), report.display())]
pub struct ValidationFailed {
    /// Method judged.
    pub method: String,
    /// Axes (and `coverage`) that failed.
    pub failing: Vec<String>,
    /// The verdict file written in the run directory.
    pub report: PathBuf,
}

impl KindedError for ValidationFailed {
    fn error_kind(&self) -> ErrorKind {
        ErrorKind::ValidationFailed
    }
}

/// What `crhf validate` measured.
#[derive(Debug, Clone)]
pub struct ValidateOutcome {
    /// The recorded run directory (`crhf report` works on it).
    pub run_dir: PathBuf,
    /// Accuracy of every method.
    pub accuracy: Vec<MethodAccuracy>,
    /// The verdict on the judged method.
    pub verdict: Verdict,
    /// The Table 5 layout text.
    pub table: String,
}

/// File in the run directory holding the table and the verdict.
pub const VALIDATE_TXT: &str = "validate.txt";

fn unix_now() -> u64 {
    std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map(|d| d.as_secs())
        .unwrap_or(0)
}

/// The run directory: `--out`, `[record].dir` or `validate-runs/{time}`; it must not hold files.
fn run_dir(args: &ValidateArgs, cfg: &DaemonConfig) -> anyhow::Result<PathBuf> {
    let dir = args
        .out
        .clone()
        .or_else(|| cfg.record.dir.clone())
        .unwrap_or_else(|| PathBuf::from("validate-runs/{time}"));
    let dir = PathBuf::from(
        dir.to_string_lossy()
            .replace("{time}", &unix_now().to_string()),
    );
    if dir.exists()
        && std::fs::read_dir(&dir)
            .map(|mut d| d.next().is_some())
            .unwrap_or(true)
    {
        anyhow::bail!(
            "{}: already exists and is not empty (validate records a new run; pass --out)",
            dir.display()
        );
    }
    Ok(dir)
}

/// Fly, record, score and judge; the verdict is returned, not turned into an error.
pub fn validate(args: &ValidateArgs) -> anyhow::Result<ValidateOutcome> {
    let (mut cfg, own) = crate::load_bench_toml(&args.config)?;
    let tol = own.validate.clone().unwrap_or_default();
    if let Some(c) = &args.calib {
        cfg.calib = c.clone();
    }
    let dir = run_dir(args, &cfg)?;
    if cfg.estimator.crhf.intrinsics == crhf_estimator::crhf::IntrinsicsSource::Calibrated {
        tracing::info!(
            "[estimator.crhf] intrinsics = \"calibrated\": the ToF pixel tables do not enter the pose; \
             set intrinsics = \"tof\" to validate them (docs/calibration.md)"
        );
    }
    let rt = crhf_daemon::runtime()?;
    if let Some(sim) = cfg.sim.clone() {
        let sa = MockBenchArgs {
            profile: args.profile.clone().or(sim.profile.clone()),
            duration: args.duration,
            height: sim.height_m,
            mavlink: cfg.mavlink.as_ref().and_then(|m| m.address.clone()),
            autopilot: cfg
                .mavlink
                .as_ref()
                .map(|m| m.profile.to_string())
                .unwrap_or_else(|| "ardupilot".into()),
            realtime: true,
            frames_every: cfg.record.frames_every,
            kill_tof: Vec::new(),
            kill_stewart: None,
            status_every: cfg.status.interval_s,
            scene: sim.scene(),
            timing: sim.timing(),
            foxglove: None,
            detector: cfg.estimator.detector.mode,
        };
        eprintln!(
            "validate: flying {} on the mocked bench (camera {} m above home), recording {}",
            sa.profile
                .as_deref()
                .map(|p| p.display().to_string())
                .unwrap_or_else(|| "the built-in dynamic deck".into()),
            sa.height,
            dir.display()
        );
        let (report, _) = rt.block_on(crhf_daemon::mock_bench::fly_live_with(
            &sa,
            &cfg.calib,
            &dir,
            cfg.estimator,
        ))?;
        eprint!("{report}");
    } else {
        let s = cfg.stewart.as_mut().with_context(|| {
            format!(
                "{}: validate needs [stewart] (its forward kinematics is the truth) or [sim]",
                args.config.display()
            )
        })?;
        if let Some(p) = &args.profile {
            s.profile = Some(p.clone());
        }
        if s.profile.is_none() {
            anyhow::bail!(
                "{}: no profile to fly: pass --profile or set [stewart].profile",
                args.config.display()
            );
        }
        cfg.record.dir = Some(dir.clone());
        eprintln!(
            "validate: flying {} on the bench, recording {}",
            s.profile
                .as_ref()
                .map(|p| p.display())
                .unwrap_or_else(|| unreachable!()),
            dir.display()
        );
        let report = rt.block_on(crhf_daemon::run_config(cfg, args.duration, true))?;
        eprint!("{report}");
    }
    drop(rt);
    let (poses, truth) = crhf_runs::report::load(&dir, None)?;
    let acc = accuracy(&poses, &truth);
    let table = format_table(&acc);
    let verdict = judge(&acc, &tol);
    let text = format!("{table}\n{}", format_verdict(&verdict));
    let p = dir.join(VALIDATE_TXT);
    std::fs::write(&p, &text).with_context(|| format!("writing {}", p.display()))?;
    Ok(ValidateOutcome {
        run_dir: dir,
        accuracy: acc,
        verdict,
        table,
    })
}

/// Run `crhf validate`: print the table and the verdict; FAIL is an error with its own exit code.
pub fn run(args: ValidateArgs) -> anyhow::Result<()> {
    let o = validate(&args)?;
    println!("\nAccuracy against FK truth ({}):", o.run_dir.display());
    print!("{}", o.table);
    println!();
    print!("{}", format_verdict(&o.verdict));
    println!(
        "run directory {} (`crhf report {}` draws it)",
        o.run_dir.display(),
        o.run_dir.display()
    );
    if o.verdict.pass() {
        Ok(())
    } else {
        Err(ValidationFailed {
            method: o.verdict.method.clone(),
            failing: o.verdict.failing(),
            report: o.run_dir.join(VALIDATE_TXT),
        }
        .into())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn acc(method: &str, mae_t_mm: [f64; 3], mae_r_deg: [f64; 3], scored: usize) -> MethodAccuracy {
        MethodAccuracy {
            method: method.into(),
            frames: 100,
            scored,
            mae_t: mae_t_mm.map(|v| v / 1000.0),
            mae_r: mae_r_deg.map(f64::to_radians),
            max_t: [0.0; 3],
            max_r: [0.0; 3],
            mean_t_norm: 0.0,
            max_tilt: 0.0,
        }
    }

    #[test]
    fn judges_the_configured_method_per_axis() {
        let tol = ValidateConfig {
            method: "crhf".into(),
            z_mm: 1.0,
            pitch_deg: 0.2,
            ..ValidateConfig::default()
        };
        let a = vec![
            acc("crhf", [0.5, 0.5, 1.5], [0.1, 0.3, 0.1], 95),
            acc("fused", [0.1; 3], [0.01; 3], 100),
        ];
        let v = judge(&a, &tol);
        assert_eq!(v.method, "crhf");
        assert_eq!(v.failing(), vec!["z".to_string(), "pitch".to_string()]);
        let text = format_verdict(&v);
        assert!(text.ends_with("FAIL: z, pitch\n"), "{text}");
        let v = judge(&a, &ValidateConfig::default());
        assert!(v.pass(), "{}", format_verdict(&v));
    }

    #[test]
    fn a_method_without_rows_or_coverage_fails() {
        let a = vec![acc("crhf", [0.1; 3], [0.1; 3], 50)];
        let v = judge(&a, &ValidateConfig::default());
        assert_eq!(v.failing().len(), 7, "fused has no rows: {:?}", v.failing());
        let tol = ValidateConfig {
            method: "crhf".into(),
            ..ValidateConfig::default()
        };
        assert_eq!(judge(&a, &tol).failing(), vec!["coverage".to_string()]);
    }

    #[test]
    fn the_shipped_sim_bench_config_loads() {
        let p = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../../docs/bench-sim.toml");
        let (c, own) = crate::load_bench_toml(&p).unwrap();
        assert!(c.sim.is_some() && c.camera.is_none());
        assert_eq!(own.validate.unwrap().method, "crhf");
        let text = std::fs::read_to_string(&p).unwrap();
        let d = tempfile::tempdir().unwrap();
        let bad = d.path().join("bench.toml");
        std::fs::write(&bad, text.replace("x_mm = 1.0", "x_mm = -1.0")).unwrap();
        let e = crate::load_bench_toml(&bad).map(|(c, _)| c).unwrap_err();
        assert_eq!(e.field.as_deref(), Some("validate.x_mm"), "{e}");
        let with_camera = format!(
            "{text}\n[camera]\naddress = \"v4l2:/dev/video0\"\nwidth = 512\nheight = 512\n"
        );
        std::fs::write(&bad, with_camera).unwrap();
        let e = crate::load_bench_toml(&bad).map(|(c, _)| c).unwrap_err();
        assert_eq!(e.field.as_deref(), Some("camera"), "{e}");
    }

    #[test]
    fn bad_tolerances_name_their_key() {
        let t = ValidateConfig {
            roll_deg: -1.0,
            ..ValidateConfig::default()
        };
        assert_eq!(t.check().unwrap_err().0, "roll_deg");
        let t = ValidateConfig {
            method: "magic".into(),
            ..ValidateConfig::default()
        };
        assert_eq!(t.check().unwrap_err().0, "method");
    }
}
