//! Dry run of a profile against a platform: every sample's legs, velocities, accelerations and leg
//! speeds within limits, with a margin so the poses between samples stay in limits too. No paper equations.

use super::Profile;
use crate::stewart::geometry::Actuator;
use crate::stewart::safety::{check_sample, LegQuantity, Violation};
use crate::stewart::{Axis, Pose6, Stewart};
use std::fmt;

/// Default dry-run rate (Hz).
pub const CHECK_HZ: f64 = 500.0;

/// A bound on |leg acceleration| (m/s²) any pose within the axis limits can have: the linear and
/// angular acceleration limits through the platform radius, plus the centripetal term of the
/// fastest leg-direction change. Used for the between-samples margin ½·A·(dt/2)².
fn leg_acceleration_bound(stewart: &Stewart) -> f64 {
    let cfg = stewart.config();
    let (v, a) = (
        cfg.limits.velocity_si().to_array(),
        cfg.limits.acceleration_si().to_array(),
    );
    let lin_a = a[..3].iter().cloned().fold(0.0, f64::max);
    let ang_a = a[3..].iter().cloned().fold(0.0, f64::max);
    let lin_v = v[..3].iter().cloned().fold(0.0, f64::max);
    let ang_v = v[3..].iter().cloned().fold(0.0, f64::max);
    let r = cfg.platform.radius_m;
    let shortest = stewart
        .home_lengths()
        .iter()
        .cloned()
        .fold(f64::INFINITY, f64::min)
        / 2.0;
    3f64.sqrt() * (lin_a + ang_a * r) + 3.0 * (lin_v + ang_v * r).powi(2) / shortest
}

/// The first place a profile breaks a limit.
#[derive(Debug, Clone, PartialEq)]
pub struct ProfileViolation {
    /// Profile time (s).
    pub t_s: f64,
    /// Segment number (1-based).
    pub segment: usize,
    /// Segment kind.
    pub kind: &'static str,
    /// What is violated, by how much.
    pub violation: Violation,
}

impl fmt::Display for ProfileViolation {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(
            f,
            "t = {:.3} s (segment {}, {}): {}",
            self.t_s, self.segment, self.kind, self.violation
        )
    }
}

impl std::error::Error for ProfileViolation {}

/// What a passing dry run saw.
#[derive(Debug, Clone, PartialEq)]
pub struct CheckReport {
    /// Samples checked.
    pub samples: usize,
    /// Profile length (s).
    pub duration_s: f64,
    /// Largest |pose| per axis (m, rad).
    pub peak_pose: Pose6,
    /// Largest |velocity| per axis.
    pub peak_velocity: Pose6,
    /// Largest |acceleration| per axis.
    pub peak_acceleration: Pose6,
    /// Shortest and longest length of each leg (mm).
    pub leg_range_mm: [(f64, f64); 6],
    /// Closest approach of any leg to its length limits (mm; servo limits in degrees for rotary).
    pub min_clearance: f64,
}

/// Check `profile` on `stewart` at `check_hz`; the first violation (time, axis or leg, by how much)
/// is the error. Leg limits are checked with a margin of half a step's motion plus a curvature
/// allowance, so that a pose between two samples cannot leave the limits either.
pub fn check_profile(
    profile: &Profile,
    stewart: &Stewart,
    check_hz: f64,
) -> Result<CheckReport, crate::Error> {
    let dt = 1.0 / check_hz.max(1.0);
    let n = (profile.duration() / dt).ceil() as usize;
    let mut report = CheckReport {
        samples: 0,
        duration_s: profile.duration(),
        peak_pose: Pose6::ZERO,
        peak_velocity: Pose6::ZERO,
        peak_acceleration: Pose6::ZERO,
        leg_range_mm: [(f64::INFINITY, f64::NEG_INFINITY); 6],
        min_clearance: f64::INFINITY,
    };
    // Between two samples a leg is at most |ṡ|·dt/2 + ½·A·(dt/2)² from the nearer one.
    let curvature_mm = 0.5 * leg_acceleration_bound(stewart) * (dt / 2.0).powi(2) * 1000.0;
    let fail = |t: f64, v: Violation| {
        let k = profile.segment_at(t);
        crate::Error::Violation(ProfileViolation {
            t_s: t,
            segment: k + 1,
            kind: profile.segments()[k].kind,
            violation: v,
        })
    };
    // The platform starts at home: a profile starting elsewhere would jump there in one step.
    let start = profile.sample(0.0).pose;
    let vmax = stewart.config().limits.velocity_si();
    for axis in Axis::ALL {
        let d = start.get(axis).abs();
        if d > 1e-9 {
            return Err(fail(
                0.0,
                Violation::Jump {
                    axis,
                    value: d / dt,
                    limit: vmax.get(axis),
                },
            ));
        }
    }
    for k in 0..=n {
        let t = (k as f64 * dt).min(profile.duration());
        let s = profile.sample(t);
        let sol = check_sample(stewart, &s).map_err(|v| fail(t, v))?;
        match &stewart.config().actuator {
            Actuator::Linear { min_mm, max_mm, .. } => {
                let rates = stewart.leg_rates(&s.pose, &s.velocity);
                for i in 0..6 {
                    let l = sol.lengths_m[i] * 1000.0;
                    let margin = rates[i].abs() * 1000.0 * dt / 2.0 + curvature_mm;
                    if l + margin > *max_mm {
                        return Err(fail(
                            t,
                            Violation::leg(i, LegQuantity::LengthMm, l + margin, *max_mm),
                        ));
                    }
                    if l - margin < *min_mm {
                        return Err(fail(
                            t,
                            Violation::leg(i, LegQuantity::LengthMm, l - margin, *min_mm),
                        ));
                    }
                    let r = &mut report.leg_range_mm[i];
                    *r = (r.0.min(l), r.1.max(l));
                    report.min_clearance = report.min_clearance.min(max_mm - l).min(l - min_mm);
                }
            }
            Actuator::Rotary {
                servo_min_deg,
                servo_max_deg,
                horn_mm,
                ..
            } => {
                // The horn turns the leg's length change into angle: radians ≈ mm / horn mm.
                let curvature_deg = (curvature_mm / horn_mm).to_degrees();
                let angles = sol.servo_rad.unwrap_or([0.0; 6]);
                let h = 1e-4;
                let ahead = stewart.leg_vectors(&s.pose.add_scaled(&s.velocity, h));
                for i in 0..6 {
                    let a = angles[i].to_degrees();
                    let rate = stewart
                        .servo_angle(i, &ahead[i])
                        .map(|b| (b.to_degrees() - a) / h)
                        .unwrap_or(f64::INFINITY);
                    let margin = rate.abs() * dt / 2.0 + curvature_deg;
                    if a + margin > *servo_max_deg {
                        return Err(fail(
                            t,
                            Violation::leg(i, LegQuantity::ServoDeg, a + margin, *servo_max_deg),
                        ));
                    }
                    if a - margin < *servo_min_deg {
                        return Err(fail(
                            t,
                            Violation::leg(i, LegQuantity::ServoDeg, a - margin, *servo_min_deg),
                        ));
                    }
                    let l = sol.lengths_m[i] * 1000.0;
                    let r = &mut report.leg_range_mm[i];
                    *r = (r.0.min(l), r.1.max(l));
                    report.min_clearance = report
                        .min_clearance
                        .min(servo_max_deg - a)
                        .min(a - servo_min_deg);
                }
            }
        }
        for axis in Axis::ALL {
            let upd = |p: &mut Pose6, v: f64| p.set(axis, p.get(axis).max(v.abs()));
            upd(&mut report.peak_pose, s.pose.get(axis));
            upd(&mut report.peak_velocity, s.velocity.get(axis));
            upd(&mut report.peak_acceleration, s.acceleration.get(axis));
        }
        report.samples += 1;
    }
    Ok(report)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::stewart::StewartConfig;
    use proptest::prelude::*;
    use std::path::Path;

    fn stewart() -> Stewart {
        Stewart::new(StewartConfig::default()).unwrap()
    }

    fn sines(z_amp: f64, roll_deg: f64, period: f64) -> Profile {
        let text = format!(
            r#"name = "p"
blend_s = 1.0
[[segment]]
kind = "sines"
duration_s = 6.0
components = [
  {{ axis = "z", amplitude_m = {z_amp}, period_s = {period} }},
  {{ axis = "roll", amplitude_deg = {roll_deg}, period_s = {p2}, phase_deg = 30 }},
]
[[segment]]
kind = "ramp"
duration_s = 3.0
to = {{}}"#,
            p2 = period * 1.3
        );
        Profile::from_toml(&text, Path::new("."), "<test>").unwrap()
    }

    #[test]
    fn a_gentle_profile_passes_and_reports_its_peaks() {
        let r = check_profile(&sines(0.01, 2.0, 4.0), &stewart(), CHECK_HZ).unwrap();
        assert_eq!(r.samples, 4501);
        assert!(
            r.peak_pose.z > 0.009 && r.peak_pose.z < 0.0125,
            "{}",
            r.peak_pose.z
        );
        assert!(r.min_clearance > 10.0);
    }

    /// The violation a failed check reports.
    fn violation(r: Result<CheckReport, crate::Error>) -> ProfileViolation {
        match r {
            Err(crate::Error::Violation(v)) => v,
            other => panic!("expected a violation, got {other:?}"),
        }
    }

    #[test]
    fn too_fast_names_axis_time_and_excess() {
        // 20 mm at 1 s period: 0.126 m/s peak … and 0.79 m/s² peak: the acceleration limit is hit first?
        // No: 1.5 m/s² allows it; make it 0.5 s: 0.25 m/s > 0.15 m/s.
        let e = violation(check_profile(&sines(0.02, 0.0, 0.5), &stewart(), CHECK_HZ));
        assert_eq!(e.segment, 1);
        match e.violation {
            Violation::Velocity { axis, value, limit } => {
                assert_eq!(axis, Axis::Z);
                assert!(value > limit);
            }
            Violation::Acceleration { axis, .. } => assert_eq!(axis, Axis::Z),
            ref other => panic!("{other:?}"),
        }
        assert!(e.to_string().starts_with("t = "), "{e}");
    }

    #[test]
    fn too_far_names_the_leg() {
        // 90 mm heave is beyond the 400–560 mm stroke (±80 mm along the legs).
        let e = violation(check_profile(&sines(0.09, 0.0, 8.0), &stewart(), CHECK_HZ));
        assert!(
            matches!(e.violation, Violation::Leg { quantity: LegQuantity::LengthMm, limit, .. } if limit == 560.0),
            "{e}"
        );
        assert!(e.violation.leg_number().is_some());
    }

    proptest! {
        #![proptest_config(ProptestConfig::with_cases(24))]

        #[test]
        fn every_pose_an_accepted_profile_reaches_has_all_legs_in_limits(
            z in 0.0f64..0.09, roll in 0.0f64..14.0, period in 2.0f64..8.0,
            times in proptest::collection::vec(0.0f64..9.0, 200),
        ) {
            let s = stewart();
            let p = sines(z, roll, period);
            if check_profile(&p, &s, CHECK_HZ).is_ok() {
                for t in times {
                    prop_assert!(s.ik(&p.sample(t).pose).is_ok(), "t = {}", t);
                }
            }
        }
    }
}
