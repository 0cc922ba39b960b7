//! Whole-pose safety: a pose is refused whole (never clamped leg by leg) when any leg leaves its
//! limits, or the pose's velocity/acceleration exceeds the per-axis limits. No paper equations.

use super::geometry::{Actuator, GeometryError};
use super::kinematics::{LegSolution, Stewart};
use super::pose::{Axis, PlatformPose, Pose6};
use serde::{Deserialize, Serialize};
use std::fmt;

/// Per-axis velocity limits, as written in TOML (degrees at the edge).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct VelocityLimits {
    /// |ẋ| max (m/s).
    pub x_m_s: f64,
    /// |ẏ| max (m/s).
    pub y_m_s: f64,
    /// |ż| max (m/s).
    pub z_m_s: f64,
    /// |roll rate| max (deg/s).
    pub roll_deg_s: f64,
    /// |pitch rate| max (deg/s).
    pub pitch_deg_s: f64,
    /// |yaw rate| max (deg/s).
    pub yaw_deg_s: f64,
}

/// Per-axis acceleration limits, as written in TOML (degrees at the edge).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct AccelerationLimits {
    /// |ẍ| max (m/s²).
    pub x_m_s2: f64,
    /// |ÿ| max (m/s²).
    pub y_m_s2: f64,
    /// |z̈| max (m/s²).
    pub z_m_s2: f64,
    /// |roll acceleration| max (deg/s²).
    pub roll_deg_s2: f64,
    /// |pitch acceleration| max (deg/s²).
    pub pitch_deg_s2: f64,
    /// |yaw acceleration| max (deg/s²).
    pub yaw_deg_s2: f64,
}

/// Velocity and acceleration limits per axis.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct MotionLimits {
    /// Velocity limits.
    pub velocity: VelocityLimits,
    /// Acceleration limits.
    pub acceleration: AccelerationLimits,
}

impl Default for MotionLimits {
    /// A cautious lab bench: 0.15 m/s, 40°/s; 1.5 m/s², 400°/s².
    fn default() -> Self {
        MotionLimits {
            velocity: VelocityLimits {
                x_m_s: 0.15,
                y_m_s: 0.15,
                z_m_s: 0.15,
                roll_deg_s: 40.0,
                pitch_deg_s: 40.0,
                yaw_deg_s: 40.0,
            },
            acceleration: AccelerationLimits {
                x_m_s2: 1.5,
                y_m_s2: 1.5,
                z_m_s2: 1.5,
                roll_deg_s2: 400.0,
                pitch_deg_s2: 400.0,
                yaw_deg_s2: 400.0,
            },
        }
    }
}

impl MotionLimits {
    /// Velocity limits in SI (m/s, rad/s).
    pub fn velocity_si(&self) -> Pose6 {
        let v = &self.velocity;
        Pose6 {
            x: v.x_m_s,
            y: v.y_m_s,
            z: v.z_m_s,
            roll: v.roll_deg_s.to_radians(),
            pitch: v.pitch_deg_s.to_radians(),
            yaw: v.yaw_deg_s.to_radians(),
        }
    }

    /// Acceleration limits in SI (m/s², rad/s²).
    pub fn acceleration_si(&self) -> Pose6 {
        let a = &self.acceleration;
        Pose6 {
            x: a.x_m_s2,
            y: a.y_m_s2,
            z: a.z_m_s2,
            roll: a.roll_deg_s2.to_radians(),
            pitch: a.pitch_deg_s2.to_radians(),
            yaw: a.yaw_deg_s2.to_radians(),
        }
    }

    /// Every limit must be a positive number.
    pub fn validate(&self) -> Result<(), GeometryError> {
        for (v, name) in self
            .velocity_si()
            .to_array()
            .iter()
            .zip([
                "x_m_s",
                "y_m_s",
                "z_m_s",
                "roll_deg_s",
                "pitch_deg_s",
                "yaw_deg_s",
            ])
            .chain(self.acceleration_si().to_array().iter().zip([
                "x_m_s2",
                "y_m_s2",
                "z_m_s2",
                "roll_deg_s2",
                "pitch_deg_s2",
                "yaw_deg_s2",
            ]))
        {
            if !(v.is_finite() && *v > 0.0) {
                return Err(GeometryError::Invalid {
                    field: "limits",
                    message: format!("{name} = {v} is not a positive limit"),
                });
            }
        }
        Ok(())
    }
}

/// Which per-leg quantity is out of limits.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum LegQuantity {
    /// Joint-to-joint length (mm).
    LengthMm,
    /// Servo horn angle (degrees).
    ServoDeg,
    /// Leg speed (mm/s).
    SpeedMmS,
    /// Servo speed (deg/s).
    ServoSpeedDegS,
}

impl LegQuantity {
    fn describe(self) -> (&'static str, &'static str) {
        match self {
            LegQuantity::LengthMm => ("length", "mm"),
            LegQuantity::ServoDeg => ("servo angle", "deg"),
            LegQuantity::SpeedMmS => ("speed", "mm/s"),
            LegQuantity::ServoSpeedDegS => ("servo speed", "deg/s"),
        }
    }
}

/// Why a pose was refused. Values are in edge units (mm, degrees) for legs, SI for axes.
#[derive(Debug, Clone, PartialEq)]
pub enum Violation {
    /// The pose has a NaN or infinite component.
    NotFinite,
    /// A leg quantity is beyond its limit.
    Leg {
        /// Leg number, 1..=6.
        leg: usize,
        /// What is out.
        quantity: LegQuantity,
        /// Its value (edge units).
        value: f64,
        /// The limit it crosses (edge units).
        limit: f64,
    },
    /// A rotary leg's rod cannot reach its platform joint at any horn angle.
    Unreachable {
        /// Leg number, 1..=6.
        leg: usize,
    },
    /// The pose's velocity on an axis exceeds its limit.
    Velocity {
        /// The axis.
        axis: Axis,
        /// |velocity| (m/s or rad/s).
        value: f64,
        /// Limit (m/s or rad/s).
        limit: f64,
    },
    /// The pose's acceleration on an axis exceeds its limit.
    Acceleration {
        /// The axis.
        axis: Axis,
        /// |acceleration| (m/s² or rad/s²).
        value: f64,
        /// Limit (m/s² or rad/s²).
        limit: f64,
    },
    /// Two successive commands imply a speed above the limit (a jump in pose).
    Jump {
        /// The axis.
        axis: Axis,
        /// Implied |velocity| (m/s or rad/s).
        value: f64,
        /// Limit (m/s or rad/s).
        limit: f64,
    },
}

impl Violation {
    /// A leg violation (leg index 0-based in, 1-based stored).
    pub fn leg(i: usize, quantity: LegQuantity, value: f64, limit: f64) -> Violation {
        Violation::Leg {
            leg: i + 1,
            quantity,
            value,
            limit,
        }
    }

    /// By how much the limit is exceeded (edge units: mm, deg, mm/s, deg/s, or mm/s², deg/s²).
    pub fn excess(&self) -> f64 {
        match self {
            Violation::NotFinite | Violation::Unreachable { .. } => f64::INFINITY,
            Violation::Leg { value, limit, .. } => (value - limit).abs(),
            Violation::Velocity { axis, value, limit }
            | Violation::Acceleration { axis, value, limit }
            | Violation::Jump { axis, value, limit } => axis.to_edge_units(value - limit),
        }
    }

    /// The leg at fault, if one is.
    pub fn leg_number(&self) -> Option<usize> {
        match self {
            Violation::Leg { leg, .. } | Violation::Unreachable { leg } => Some(*leg),
            _ => None,
        }
    }

    /// The axis at fault, if one is.
    pub fn axis(&self) -> Option<Axis> {
        match self {
            Violation::Velocity { axis, .. }
            | Violation::Acceleration { axis, .. }
            | Violation::Jump { axis, .. } => Some(*axis),
            _ => None,
        }
    }
}

impl fmt::Display for Violation {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            Violation::NotFinite => write!(f, "pose is not finite"),
            Violation::Leg {
                leg,
                quantity,
                value,
                limit,
            } => {
                let (what, unit) = quantity.describe();
                let side = if value > limit { "above" } else { "below" };
                write!(
                    f,
                    "leg {leg} {what} {value:.2} {unit} is {:.2} {unit} {side} its limit {limit:.2} {unit}",
                    (value - limit).abs()
                )
            }
            Violation::Unreachable { leg } => {
                write!(f, "leg {leg}: the rod cannot reach its platform joint")
            }
            Violation::Velocity { axis, value, limit }
            | Violation::Acceleration { axis, value, limit }
            | Violation::Jump { axis, value, limit } => {
                let (what, suffix) = match self {
                    Violation::Velocity { .. } => ("velocity", "/s"),
                    Violation::Acceleration { .. } => ("acceleration", "/s²"),
                    _ => ("jump (implied velocity between commands)", "/s"),
                };
                let u = axis.edge_unit();
                write!(
                    f,
                    "{axis} {what} {:.2} {u}{suffix} exceeds its limit {:.2} {u}{suffix} by {:.2} {u}{suffix}",
                    axis.to_edge_units(*value),
                    axis.to_edge_units(*limit),
                    self.excess()
                )
            }
        }
    }
}

/// Check one pose sample against leg limits, per-axis velocity and acceleration limits, and leg
/// speeds. Returns the leg solution when every check passes; refuses the pose whole otherwise.
pub fn check_sample(stewart: &Stewart, sample: &PlatformPose) -> Result<LegSolution, Violation> {
    if !(sample.pose.is_finite() && sample.velocity.is_finite() && sample.acceleration.is_finite())
    {
        return Err(Violation::NotFinite);
    }
    let sol = stewart.ik(&sample.pose)?;
    let limits = &stewart.config().limits;
    let (vmax, amax) = (limits.velocity_si(), limits.acceleration_si());
    for axis in Axis::ALL {
        let v = sample.velocity.get(axis).abs();
        if v > vmax.get(axis) {
            return Err(Violation::Velocity {
                axis,
                value: v,
                limit: vmax.get(axis),
            });
        }
    }
    for axis in Axis::ALL {
        let a = sample.acceleration.get(axis).abs();
        if a > amax.get(axis) {
            return Err(Violation::Acceleration {
                axis,
                value: a,
                limit: amax.get(axis),
            });
        }
    }
    match &stewart.config().actuator {
        Actuator::Linear {
            max_speed_mm_s: Some(max),
            ..
        } => {
            let rates = stewart.leg_rates(&sample.pose, &sample.velocity);
            for (i, r) in rates.iter().enumerate() {
                let mm_s = r.abs() * 1000.0;
                if mm_s > *max {
                    return Err(Violation::leg(i, LegQuantity::SpeedMmS, mm_s, *max));
                }
            }
        }
        Actuator::Rotary {
            max_speed_deg_s: Some(max),
            ..
        } => {
            // Servo rates by a central difference along the velocity: the closed form has no simple derivative.
            let h = 1e-4;
            let ahead = stewart.leg_vectors(&sample.pose.add_scaled(&sample.velocity, h));
            let behind = stewart.leg_vectors(&sample.pose.add_scaled(&sample.velocity, -h));
            for i in 0..6 {
                if let (Some(a), Some(b)) = (
                    stewart.servo_angle(i, &ahead[i]),
                    stewart.servo_angle(i, &behind[i]),
                ) {
                    let deg_s = ((a - b) / (2.0 * h)).abs().to_degrees();
                    if deg_s > *max {
                        return Err(Violation::leg(i, LegQuantity::ServoSpeedDegS, deg_s, *max));
                    }
                }
            }
        }
        _ => {}
    }
    Ok(sol)
}

/// The host's gate before anything is sent: [`check_sample`] plus a jump check between successive
/// commands (the speed implied by two accepted poses may not exceed the limit by more than 10 %).
#[derive(Debug, Clone)]
pub struct SafetyGuard {
    stewart: Stewart,
    last: Option<(f64, Pose6)>,
}

/// Tolerance on the implied speed between two commands (sampling a smooth profile never exceeds 1).
const JUMP_MARGIN: f64 = 1.1;

impl SafetyGuard {
    /// A guard for this platform; the first command is compared with `start` (usually home).
    pub fn new(stewart: Stewart) -> Self {
        SafetyGuard {
            stewart,
            last: None,
        }
    }

    /// The platform being guarded.
    pub fn stewart(&self) -> &Stewart {
        &self.stewart
    }

    /// Declare where the platform is (after homing, or from FK truth) at time `t_s`.
    pub fn reset(&mut self, t_s: f64, pose: Pose6) {
        self.last = Some((t_s, pose));
    }

    /// Check a command for time `t_s`; on success it becomes the reference for the next one.
    pub fn check(&mut self, t_s: f64, target: &PlatformPose) -> Result<LegSolution, Violation> {
        let sol = check_sample(&self.stewart, target)?;
        if let Some((t0, p0)) = self.last {
            let dt = t_s - t0;
            let d = target.pose.sub(&p0);
            let vmax = self.stewart.config().limits.velocity_si();
            for axis in Axis::ALL {
                let dist = d.get(axis).abs();
                if dist == 0.0 {
                    continue;
                }
                let implied = if dt > 0.0 { dist / dt } else { f64::INFINITY };
                if implied > vmax.get(axis) * JUMP_MARGIN {
                    return Err(Violation::Jump {
                        axis,
                        value: implied,
                        limit: vmax.get(axis),
                    });
                }
            }
        }
        self.last = Some((t_s, target.pose));
        Ok(sol)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::stewart::geometry::StewartConfig;

    fn guard() -> SafetyGuard {
        SafetyGuard::new(Stewart::new(StewartConfig::default()).unwrap())
    }

    #[test]
    fn velocity_and_acceleration_limits_name_the_axis_and_excess() {
        let s = Stewart::new(StewartConfig::default()).unwrap();
        let mut p = PlatformPose::default();
        p.velocity.roll = 50f64.to_radians();
        let v = check_sample(&s, &p).unwrap_err();
        assert_eq!(v.axis(), Some(Axis::Roll));
        assert!((v.excess() - 10.0).abs() < 1e-9, "{v}");
        assert!(v.to_string().contains("roll velocity"), "{v}");
        let mut p = PlatformPose::default();
        p.acceleration.z = 2.0;
        let v = check_sample(&s, &p).unwrap_err();
        assert_eq!(v.axis(), Some(Axis::Z));
        assert!((v.excess() - 500.0).abs() < 1e-9, "{v}");
    }

    #[test]
    fn leg_speed_limit_uses_the_jacobian() {
        let s = Stewart::new(StewartConfig::default()).unwrap();
        // Pure heave at home: every leg moves at ż·cos(leg elevation); 0.15 m/s is within limits,
        // but a faster-legged config check: with max 100 mm/s the same motion is refused.
        let mut cfg = StewartConfig::default();
        cfg.actuator = Actuator::Linear {
            min_mm: 400.0,
            max_mm: 560.0,
            max_speed_mm_s: Some(100.0),
        };
        let slow = Stewart::new(cfg).unwrap();
        let mut p = PlatformPose::default();
        p.velocity.z = 0.14;
        assert!(check_sample(&s, &p).is_ok());
        let legs = s.leg_vectors(&Pose6::ZERO);
        let expect = 0.14 * legs[0].z / legs[0].norm() * 1000.0;
        match check_sample(&slow, &p).unwrap_err() {
            Violation::Leg {
                quantity: LegQuantity::SpeedMmS,
                value,
                ..
            } => assert!((value - expect).abs() < 1e-9, "{value} vs {expect}"),
            other => panic!("{other:?}"),
        }
    }

    #[test]
    fn a_jump_between_commands_is_refused_and_not_remembered() {
        let mut g = guard();
        g.reset(0.0, Pose6::ZERO);
        let step = PlatformPose::at_rest(Pose6 {
            z: 0.01,
            ..Pose6::ZERO
        });
        // 10 mm in 10 ms is 1 m/s: refused.
        let v = g.check(0.01, &step).unwrap_err();
        assert!(matches!(v, Violation::Jump { axis: Axis::Z, .. }), "{v}");
        // The refused pose was not accepted: the same pose 100 ms later (0.1 m/s) passes.
        assert!(g.check(0.1, &step).is_ok());
    }
}
