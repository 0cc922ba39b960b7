//! Motion profiles: TOML scripts of hold / ramp / sines / sea_state / csv segments, joined without jumps
//! in pose or velocity, sampled as platform poses relative to home. No paper equations (docs/profiles.md).

pub mod check;
pub mod sea_state;

pub use crate::stewart::{Axis, PlatformPose, Pose6};
pub use check::{check_profile, CheckReport, ProfileViolation};

use sea_state::{SeaState, SeaStateSpec};
use serde::{Deserialize, Serialize};
use std::path::{Path, PathBuf};

/// A pose as written in TOML: metres and degrees, every field optional (0).
#[derive(Debug, Clone, Copy, PartialEq, Default, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct PoseSpec {
    /// x (m).
    #[serde(default)]
    pub x_m: f64,
    /// y (m).
    #[serde(default)]
    pub y_m: f64,
    /// z (m).
    #[serde(default)]
    pub z_m: f64,
    /// Roll (degrees).
    #[serde(default)]
    pub roll_deg: f64,
    /// Pitch (degrees).
    #[serde(default)]
    pub pitch_deg: f64,
    /// Yaw (degrees).
    #[serde(default)]
    pub yaw_deg: f64,
}

impl PoseSpec {
    /// In SI.
    pub fn to_pose(&self) -> Pose6 {
        Pose6 {
            x: self.x_m,
            y: self.y_m,
            z: self.z_m,
            roll: self.roll_deg.to_radians(),
            pitch: self.pitch_deg.to_radians(),
            yaw: self.yaw_deg.to_radians(),
        }
    }
}

/// One sinusoid: amplitude (m for x/y/z, degrees for angles), period, phase.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SineSpec {
    /// Which axis.
    pub axis: Axis,
    /// Amplitude (m) — translations only.
    #[serde(default)]
    pub amplitude_m: Option<f64>,
    /// Amplitude (degrees) — angles only.
    #[serde(default)]
    pub amplitude_deg: Option<f64>,
    /// Period (s).
    pub period_s: f64,
    /// Phase (degrees) of A·sin(2π t / T + φ).
    #[serde(default)]
    pub phase_deg: f64,
}

/// A segment as written in TOML.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(tag = "kind", rename_all = "snake_case", deny_unknown_fields)]
pub enum SegmentSpec {
    /// Stay where the previous segment ended.
    Hold {
        /// Length (s).
        duration_s: f64,
        /// Blend time (s) for this segment's start; default the profile's.
        #[serde(default)]
        blend_s: Option<f64>,
    },
    /// Move to a pose with a quintic (zero velocity and acceleration at both ends).
    Ramp {
        /// Length (s).
        duration_s: f64,
        /// Target pose.
        to: PoseSpec,
        /// Blend time (s).
        #[serde(default)]
        blend_s: Option<f64>,
    },
    /// Per-axis sums of sinusoids about a centre.
    Sines {
        /// Length (s).
        duration_s: f64,
        /// Centre pose; default: where the previous segment ended.
        #[serde(default)]
        center: Option<PoseSpec>,
        /// The sinusoids.
        components: Vec<SineSpec>,
        /// Blend time (s).
        #[serde(default)]
        blend_s: Option<f64>,
    },
    /// Heave, roll and pitch from a wave spectrum, about a centre.
    SeaState(SeaStateSpec),
    /// Play back a recorded deck-motion CSV (t_s plus any of x_m,y_m,z_m,roll_deg,pitch_deg,yaw_deg).
    Csv {
        /// The file, relative to the profile.
        file: PathBuf,
        /// Length (s); default: the file's.
        #[serde(default)]
        duration_s: Option<f64>,
        /// Blend time (s).
        #[serde(default)]
        blend_s: Option<f64>,
    },
}

impl SegmentSpec {
    /// The `kind` word.
    pub fn kind(&self) -> &'static str {
        match self {
            SegmentSpec::Hold { .. } => "hold",
            SegmentSpec::Ramp { .. } => "ramp",
            SegmentSpec::Sines { .. } => "sines",
            SegmentSpec::SeaState(_) => "sea_state",
            SegmentSpec::Csv { .. } => "csv",
        }
    }
}

/// A profile file as written.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ProfileSpec {
    /// Short name.
    pub name: String,
    /// What it is for.
    #[serde(default)]
    pub description: String,
    /// Where the profile starts (default home).
    #[serde(default)]
    pub start: PoseSpec,
    /// Default blend time at joins (s): how long the mismatch of pose and velocity takes to fade.
    #[serde(default = "default_blend")]
    pub blend_s: f64,
    /// The segments, in order.
    #[serde(rename = "segment")]
    pub segments: Vec<SegmentSpec>,
}

fn default_blend() -> f64 {
    1.0
}

/// A bad profile file: which file, which segment, what.
#[derive(Debug, thiserror::Error)]
#[error("{file}: {message}")]
pub struct ProfileError {
    /// The file at fault.
    pub file: String,
    /// What is wrong (with line, segment and field where known).
    pub message: String,
}

/// The pose function of one segment before blending: f(τ), f′(τ), f″(τ).
#[derive(Debug, Clone)]
enum Shape {
    Constant(Pose6),
    Quintic {
        from: Pose6,
        to: Pose6,
        duration: f64,
    },
    Sines {
        center: Pose6,
        waves: Vec<(Axis, f64, f64, f64)>,
    }, // axis, amplitude (SI), ω, φ
    Sea {
        center: Pose6,
        sea: Box<SeaState>,
    },
    Table(Box<Table>),
}

/// Cubic Hermite playback of a sampled track (Catmull–Rom slopes, one-sided at the ends).
#[derive(Debug, Clone)]
struct Table {
    t: Vec<f64>,
    p: Vec<Pose6>,
    m: Vec<Pose6>,
}

impl Table {
    fn new(t: Vec<f64>, p: Vec<Pose6>) -> Table {
        let n = t.len();
        let m = (0..n)
            .map(|i| {
                let (a, b) = if i == 0 {
                    (0, 1)
                } else if i == n - 1 {
                    (n - 2, n - 1)
                } else {
                    (i - 1, i + 1)
                };
                p[b].sub(&p[a]).scale(1.0 / (t[b] - t[a]))
            })
            .collect();
        Table { t, p, m }
    }

    fn eval(&self, tau: f64) -> [Pose6; 3] {
        let t = self.t[0] + tau;
        let n = self.t.len();
        let i = match self.t.partition_point(|x| *x <= t) {
            0 => 0,
            k if k >= n => n - 2,
            k => k - 1,
        };
        let h = self.t[i + 1] - self.t[i];
        let s = ((t - self.t[i]) / h).clamp(0.0, 1.0);
        let (s2, s3) = (s * s, s * s * s);
        let (h00, h10, h01, h11) = (
            2.0 * s3 - 3.0 * s2 + 1.0,
            s3 - 2.0 * s2 + s,
            -2.0 * s3 + 3.0 * s2,
            s3 - s2,
        );
        let (d00, d10, d01, d11) = (
            6.0 * s2 - 6.0 * s,
            3.0 * s2 - 4.0 * s + 1.0,
            -6.0 * s2 + 6.0 * s,
            3.0 * s2 - 2.0 * s,
        );
        let (e00, e10, e01, e11) = (
            12.0 * s - 6.0,
            6.0 * s - 4.0,
            -12.0 * s + 6.0,
            6.0 * s - 2.0,
        );
        let (p0, p1, m0, m1) = (self.p[i], self.p[i + 1], self.m[i], self.m[i + 1]);
        let comb = |a: f64, b: f64, c: f64, d: f64, k: f64| {
            Pose6::ZERO
                .add_scaled(&p0, a * k)
                .add_scaled(&m0, b * h * k)
                .add_scaled(&p1, c * k)
                .add_scaled(&m1, d * h * k)
        };
        [
            comb(h00, h10, h01, h11, 1.0),
            comb(d00, d10, d01, d11, 1.0 / h),
            comb(e00, e10, e01, e11, 1.0 / (h * h)),
        ]
    }
}

impl Shape {
    fn eval(&self, tau: f64) -> [Pose6; 3] {
        match self {
            Shape::Constant(p) => [*p, Pose6::ZERO, Pose6::ZERO],
            Shape::Quintic { from, to, duration } => {
                let x = (tau / duration).clamp(0.0, 1.0);
                let (s, ds, dds) = smoothstep5(x);
                let d = to.sub(from);
                [
                    from.add_scaled(&d, s),
                    d.scale(ds / duration),
                    d.scale(dds / (duration * duration)),
                ]
            }
            Shape::Sines { center, waves } => {
                let (mut p, mut v, mut a) = (*center, Pose6::ZERO, Pose6::ZERO);
                for (axis, amp, w, phi) in waves {
                    let (s, c) = (w * tau + phi).sin_cos();
                    p.set(*axis, p.get(*axis) + amp * s);
                    v.set(*axis, v.get(*axis) + amp * w * c);
                    a.set(*axis, a.get(*axis) - amp * w * w * s);
                }
                [p, v, a]
            }
            Shape::Sea { center, sea } => {
                let [h, r, p] = sea.eval(tau);
                let mut out = [*center, Pose6::ZERO, Pose6::ZERO];
                for k in 0..3 {
                    out[k].z += h[k];
                    out[k].roll += r[k];
                    out[k].pitch += p[k];
                }
                out
            }
            Shape::Table(t) => t.eval(tau),
        }
    }
}

/// s(x) = 10x³ − 15x⁴ + 6x⁵ and its first two derivatives: 0→1 with zero slope and curvature at both ends.
fn smoothstep5(x: f64) -> (f64, f64, f64) {
    let x = x.clamp(0.0, 1.0);
    let (x2, x3) = (x * x, x * x * x);
    (
        x3 * (10.0 - 15.0 * x + 6.0 * x2),
        30.0 * x2 * (1.0 - x) * (1.0 - x),
        60.0 * x - 180.0 * x2 + 120.0 * x3,
    )
}

#[derive(Debug, Clone)]
struct Segment {
    kind: &'static str,
    start_s: f64,
    duration_s: f64,
    shape: Shape,
    /// Pose and velocity mismatch at the join, faded out over `blend_s`.
    dp: Pose6,
    dv: Pose6,
    blend_s: f64,
}

impl Segment {
    fn eval(&self, tau: f64) -> [Pose6; 3] {
        let [p, v, a] = self.shape.eval(tau);
        if self.blend_s <= 0.0 || tau >= self.blend_s {
            return [p, v, a];
        }
        // c(τ) = w(τ)·(Δp + Δv·τ), w = 1 − s(τ/T): c(0) = Δp, c′(0) = Δv, c(T) = c′(T) = 0.
        let (s, ds, dds) = smoothstep5(tau / self.blend_s);
        let (w, dw, ddw) = (
            1.0 - s,
            -ds / self.blend_s,
            -dds / (self.blend_s * self.blend_s),
        );
        let lin = self.dp.add_scaled(&self.dv, tau);
        [
            p.add_scaled(&lin, w),
            v.add_scaled(&lin, dw).add_scaled(&self.dv, w),
            a.add_scaled(&lin, ddw).add_scaled(&self.dv, 2.0 * dw),
        ]
    }
}

/// Where a segment sits in a profile.
#[derive(Debug, Clone, PartialEq)]
pub struct SegmentInfo {
    /// Its `kind`.
    pub kind: &'static str,
    /// Start time in the profile (s).
    pub start_s: f64,
    /// Length (s).
    pub duration_s: f64,
}

/// A loaded profile: sample it at any time.
#[derive(Debug, Clone)]
pub struct Profile {
    name: String,
    description: String,
    segments: Vec<Segment>,
    duration_s: f64,
    end: Pose6,
}

fn read_csv_track(path: &Path) -> Result<Table, String> {
    let mut rdr = csv::ReaderBuilder::new()
        .trim(csv::Trim::All)
        .from_path(path)
        .map_err(|e| format!("{}: {e}", path.display()))?;
    let headers = rdr
        .headers()
        .map_err(|e| format!("{}: {e}", path.display()))?
        .clone();
    let col = |name: &str| headers.iter().position(|h| h == name);
    let t_col = col("t_s").ok_or_else(|| format!("{}: no t_s column", path.display()))?;
    let names = ["x_m", "y_m", "z_m", "roll_deg", "pitch_deg", "yaw_deg"];
    let cols: Vec<Option<usize>> = names.iter().map(|n| col(n)).collect();
    for h in headers.iter() {
        if h != "t_s" && !names.contains(&h) {
            return Err(format!(
                "{}: unknown column {h:?} (expected t_s and any of {})",
                path.display(),
                names.join(",")
            ));
        }
    }
    let (mut t, mut p) = (vec![], vec![]);
    for (k, rec) in rdr.records().enumerate() {
        let line = k + 2;
        let rec = rec.map_err(|e| format!("{}:{line}: {e}", path.display()))?;
        let get = |c: usize, name: &str| -> Result<f64, String> {
            let s = rec.get(c).unwrap_or("");
            s.parse::<f64>()
                .ok()
                .filter(|v| v.is_finite())
                .ok_or_else(|| format!("{}:{line}: {name} {s:?} is not a number", path.display()))
        };
        let ts = get(t_col, "t_s")?;
        if let Some(&last) = t.last() {
            if ts <= last {
                return Err(format!(
                    "{}:{line}: t_s {ts} does not increase",
                    path.display()
                ));
            }
        }
        let mut a = [0.0; 6];
        for (i, c) in cols.iter().enumerate() {
            if let Some(c) = c {
                a[i] = get(*c, names[i])?;
                if i >= 3 {
                    a[i] = a[i].to_radians();
                }
            }
        }
        t.push(ts);
        p.push(Pose6::from_array(a));
    }
    if t.len() < 2 {
        return Err(format!("{}: needs at least two rows", path.display()));
    }
    Ok(Table::new(t, p))
}

impl Profile {
    /// Read a profile file (CSV segments are found relative to it).
    pub fn load(path: &Path) -> Result<Profile, crate::Error> {
        let text = std::fs::read_to_string(path).map_err(|e| ProfileError {
            file: path.display().to_string(),
            message: e.to_string(),
        })?;
        let dir = path.parent().unwrap_or_else(|| Path::new("."));
        Profile::from_toml(&text, dir, &path.display().to_string())
    }

    /// Parse profile text; `dir` resolves CSV files, `origin` names the file in errors.
    pub fn from_toml(text: &str, dir: &Path, origin: &str) -> Result<Profile, crate::Error> {
        let err = |message: String| ProfileError {
            file: origin.to_string(),
            message,
        };
        let spec: ProfileSpec = toml::from_str(text).map_err(|e| err(e.to_string()))?;
        Ok(Profile::build(&spec, dir).map_err(err)?)
    }

    /// Build from a parsed spec.
    pub fn build(spec: &ProfileSpec, dir: &Path) -> Result<Profile, String> {
        if spec.segments.is_empty() {
            return Err("a profile needs at least one [[segment]]".into());
        }
        if !(spec.blend_s.is_finite() && spec.blend_s >= 0.0) {
            return Err(format!("blend_s = {} must be ≥ 0", spec.blend_s));
        }
        let mut segments = Vec::with_capacity(spec.segments.len());
        let mut t0 = 0.0;
        let (mut p_end, mut v_end) = (spec.start.to_pose(), Pose6::ZERO);
        for (i, seg) in spec.segments.iter().enumerate() {
            let ctx = |m: String| format!("segment {} ({}): {m}", i + 1, seg.kind());
            let check_duration = |d: f64| {
                if d.is_finite() && d > 0.0 {
                    Ok(d)
                } else {
                    Err(ctx(format!("duration_s = {d} must be positive")))
                }
            };
            let (duration, shape, blend) = match seg {
                SegmentSpec::Hold {
                    duration_s,
                    blend_s,
                } => (
                    check_duration(*duration_s)?,
                    Shape::Constant(p_end),
                    *blend_s,
                ),
                SegmentSpec::Ramp {
                    duration_s,
                    to,
                    blend_s,
                } => {
                    let d = check_duration(*duration_s)?;
                    (
                        d,
                        Shape::Quintic {
                            from: p_end,
                            to: to.to_pose(),
                            duration: d,
                        },
                        *blend_s,
                    )
                }
                SegmentSpec::Sines {
                    duration_s,
                    center,
                    components,
                    blend_s,
                } => {
                    let d = check_duration(*duration_s)?;
                    let mut waves = vec![];
                    for (k, c) in components.iter().enumerate() {
                        let cctx = |m: &str| ctx(format!("component {} ({}): {m}", k + 1, c.axis));
                        let amp = match (c.axis.is_angle(), c.amplitude_m, c.amplitude_deg) {
                            (false, Some(a), None) => a,
                            (true, None, Some(a)) => a.to_radians(),
                            (false, _, _) => {
                                return Err(cctx(
                                    "a translation needs amplitude_m (and no amplitude_deg)",
                                ))
                            }
                            (true, _, _) => {
                                return Err(cctx(
                                    "an angle needs amplitude_deg (and no amplitude_m)",
                                ))
                            }
                        };
                        if !(amp.is_finite()
                            && c.period_s.is_finite()
                            && c.period_s > 0.0
                            && c.phase_deg.is_finite())
                        {
                            return Err(cctx(
                                "amplitude, period_s > 0 and phase_deg must be numbers",
                            ));
                        }
                        waves.push((
                            c.axis,
                            amp,
                            2.0 * std::f64::consts::PI / c.period_s,
                            c.phase_deg.to_radians(),
                        ));
                    }
                    let center = center.map(|c| c.to_pose()).unwrap_or(p_end);
                    (d, Shape::Sines { center, waves }, *blend_s)
                }
                SegmentSpec::SeaState(sea) => {
                    let d = check_duration(sea.duration_s)?;
                    let built = SeaState::build(sea, d).map_err(ctx)?;
                    let center = sea.center.map(|c| c.to_pose()).unwrap_or(p_end);
                    (
                        d,
                        Shape::Sea {
                            center,
                            sea: Box::new(built),
                        },
                        sea.blend_s,
                    )
                }
                SegmentSpec::Csv {
                    file,
                    duration_s,
                    blend_s,
                } => {
                    let table = read_csv_track(&dir.join(file)).map_err(ctx)?;
                    let span = table.t[table.t.len() - 1] - table.t[0];
                    let d = match duration_s {
                        Some(d) => check_duration(*d)?.min(span),
                        None => span,
                    };
                    (d, Shape::Table(Box::new(table)), *blend_s)
                }
            };
            let blend = blend.unwrap_or(spec.blend_s);
            if !(blend.is_finite() && blend >= 0.0) {
                return Err(ctx(format!("blend_s = {blend} must be ≥ 0")));
            }
            let [p0, v0, _] = shape.eval(0.0);
            let seg = Segment {
                kind: seg.kind(),
                start_s: t0,
                duration_s: duration,
                shape,
                dp: p_end.sub(&p0),
                dv: v_end.sub(&v0),
                blend_s: blend.min(duration / 2.0),
            };
            let [pe, ve, _] = seg.eval(duration);
            p_end = pe;
            v_end = ve;
            t0 += duration;
            segments.push(seg);
        }
        Ok(Profile {
            name: spec.name.clone(),
            description: spec.description.clone(),
            segments,
            duration_s: t0,
            end: p_end,
        })
    }

    /// Its name.
    pub fn name(&self) -> &str {
        &self.name
    }

    /// Its description.
    pub fn description(&self) -> &str {
        &self.description
    }

    /// Total length (s).
    pub fn duration(&self) -> f64 {
        self.duration_s
    }

    /// The segments' kinds, start times and lengths.
    pub fn segments(&self) -> Vec<SegmentInfo> {
        self.segments
            .iter()
            .map(|s| SegmentInfo {
                kind: s.kind,
                start_s: s.start_s,
                duration_s: s.duration_s,
            })
            .collect()
    }

    /// Index of the segment playing at `t`.
    pub fn segment_at(&self, t: f64) -> usize {
        self.segments
            .partition_point(|s| s.start_s <= t)
            .saturating_sub(1)
    }

    /// Platform pose (relative to home), velocity and acceleration at profile time `t` (s).
    /// Before 0 it is the start pose, after the end the end pose, both at rest.
    pub fn sample(&self, t: f64) -> PlatformPose {
        if !(t >= 0.0) {
            return PlatformPose::at_rest(self.segments[0].eval(0.0)[0]);
        }
        if t >= self.duration_s {
            return PlatformPose::at_rest(self.end);
        }
        let seg = &self.segments[self.segment_at(t)];
        let [pose, velocity, acceleration] = seg.eval(t - seg.start_s);
        PlatformPose {
            pose,
            velocity,
            acceleration,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn profile(text: &str) -> Profile {
        Profile::from_toml(text, Path::new("."), "<test>").unwrap()
    }

    #[test]
    fn ramp_reaches_its_target_at_rest_and_hold_stays() {
        let p = profile(
            r#"name = "t"
[[segment]]
kind = "ramp"
duration_s = 2.0
to = { z_m = 0.02, roll_deg = 3.0 }
[[segment]]
kind = "hold"
duration_s = 1.0"#,
        );
        assert_eq!(p.duration(), 3.0);
        let mid = p.sample(1.0);
        assert!((mid.pose.z - 0.01).abs() < 1e-15);
        // Quintic peak speed: 15/8 · Δ/T.
        assert!((mid.velocity.z - 15.0 / 8.0 * 0.02 / 2.0).abs() < 1e-12);
        let end = p.sample(2.5);
        assert!(
            (end.pose.z - 0.02).abs() < 1e-15 && (end.pose.roll - 3f64.to_radians()).abs() < 1e-15
        );
        assert_eq!(end.velocity, Pose6::ZERO);
    }

    #[test]
    fn joins_have_no_jump_in_pose_or_velocity() {
        // Sines start at full velocity (phase 0: A·ω·cos 0) and off-centre (phase 90°): both mismatched.
        let p = profile(
            r#"name = "t"
blend_s = 0.5
[[segment]]
kind = "hold"
duration_s = 1.0
[[segment]]
kind = "sines"
duration_s = 4.0
components = [
  { axis = "z", amplitude_m = 0.01, period_s = 2.0 },
  { axis = "pitch", amplitude_deg = 2.0, period_s = 3.0, phase_deg = 90 },
]
[[segment]]
kind = "ramp"
duration_s = 2.0
to = { x_m = 0.01 }"#,
        );
        for join in [1.0, 5.0] {
            let e = 1e-9;
            let (a, b) = (p.sample(join - e), p.sample(join + e));
            for axis in Axis::ALL {
                assert!(
                    (a.pose.get(axis) - b.pose.get(axis)).abs() < 1e-9,
                    "pose {axis} at {join}"
                );
                assert!(
                    (a.velocity.get(axis) - b.velocity.get(axis)).abs() < 1e-7,
                    "velocity {axis} at {join}"
                );
            }
        }
        // After the blend the sines are exactly as written.
        let s = p.sample(1.0 + 1.7);
        let want = 0.01 * (std::f64::consts::PI * 1.7).sin();
        assert!((s.pose.z - want).abs() < 1e-15);
    }

    #[test]
    fn sampled_velocity_and_acceleration_are_derivatives() {
        let p = profile(
            r#"name = "t"
blend_s = 0.8
[[segment]]
kind = "sines"
duration_s = 3.0
components = [{ axis = "y", amplitude_m = 0.01, period_s = 1.3, phase_deg = 40 }]
[[segment]]
kind = "sea_state"
duration_s = 5.0
spectrum = "pierson_moskowitz"
hs_m = 2.0
tp_s = 8.0
seed = 9
heading_deg = 45
time_scale = 0.4"#,
        );
        let h = 1e-6;
        for t in [0.2, 0.5, 2.9, 3.3, 3.6, 7.0] {
            let (a, b, c) = (p.sample(t - h), p.sample(t + h), p.sample(t));
            for axis in Axis::ALL {
                let fd = (b.pose.get(axis) - a.pose.get(axis)) / (2.0 * h);
                assert!(
                    (fd - c.velocity.get(axis)).abs() < 1e-6,
                    "v {axis} at {t}: {fd} vs {}",
                    c.velocity.get(axis)
                );
                let fd2 = (b.velocity.get(axis) - a.velocity.get(axis)) / (2.0 * h);
                assert!(
                    (fd2 - c.acceleration.get(axis)).abs() < 1e-4,
                    "a {axis} at {t}"
                );
            }
        }
    }

    #[test]
    fn csv_playback_interpolates_through_its_rows() {
        let dir = tempfile::tempdir().unwrap();
        let f = dir.path().join("deck.csv");
        std::fs::write(
            &f,
            "t_s,z_m,roll_deg\n10,0,0\n11,0.01,1\n12,0.015,0\n13,0.0,-1\n",
        )
        .unwrap();
        let p = Profile::from_toml(
            "name = \"c\"\nblend_s = 0\n[[segment]]\nkind = \"csv\"\nfile = \"deck.csv\"\n",
            dir.path(),
            "<test>",
        )
        .unwrap();
        assert_eq!(p.duration(), 3.0);
        assert!((p.sample(1.0).pose.z - 0.01).abs() < 1e-15);
        assert!((p.sample(2.0).pose.roll - 0.0).abs() < 1e-15);
        // Catmull–Rom slope at row 2: (0.015 − 0) / 2 s.
        assert!((p.sample(1.0).velocity.z - 0.0075).abs() < 1e-12);
        std::fs::write(&f, "t_s,z_m\n0,0\n0,1\n").unwrap();
        let e = Profile::from_toml(
            "name = \"c\"\n[[segment]]\nkind = \"csv\"\nfile = \"deck.csv\"\n",
            dir.path(),
            "<test>",
        )
        .unwrap_err();
        let e = e.to_string();
        assert!(
            e.contains("deck.csv:3") && e.contains("does not increase"),
            "{e}"
        );
    }

    #[test]
    fn errors_name_segment_and_field() {
        let e = Profile::from_toml(
            "name = \"x\"\n[[segment]]\nkind = \"hold\"\nduration_s = 1\n[[segment]]\nkind = \"sines\"\nduration_s = 2\ncomponents = [{ axis = \"roll\", amplitude_m = 0.1, period_s = 1 }]\n",
            Path::new("."),
            "bad.toml",
        )
        .unwrap_err();
        assert!(
            e.to_string()
                .starts_with("bad.toml: segment 2 (sines): component 1 (roll)"),
            "{e}"
        );
        let e = Profile::from_toml(
            "name = \"x\"\n[[segment]]\nkind = \"hover\"\n",
            Path::new("."),
            "bad.toml",
        )
        .unwrap_err();
        assert!(e.to_string().contains("hover"), "{e}");
        // A misspelt field in a sea_state segment is refused, not ignored.
        let e = Profile::from_toml(
            "name = \"x\"\n[[segment]]\nkind = \"sea_state\"\nduration_s = 5\nspectrum = \"jonswap\"\nhs_m = 1\ntp_s = 6\nseed = 1\nheave_max = 0.02\n",
            Path::new("."),
            "bad.toml",
        )
        .unwrap_err();
        assert!(e.to_string().contains("heave_max"), "{e}");
    }
}
