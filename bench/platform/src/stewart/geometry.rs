//! Stewart-platform geometry as configured (TOML): joint rings, actuator type and limits, home pose.
//! No paper equations; the rotary-arm closed form is in `kinematics.rs`. Lengths in config are mm where named so.

use super::safety::MotionLimits;
use nalgebra::Vector3;
use serde::{Deserialize, Serialize};
use std::path::Path;

/// Six joints on a circle: radius and angle of each, in leg order.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct JointRing {
    /// Radius of the joint circle (m).
    pub radius_m: f64,
    /// Angle of each joint about +z from +x (degrees), in leg order.
    pub angles_deg: [f64; 6],
    /// Height of the joints in their own frame (m); default 0.
    #[serde(default)]
    pub z_m: f64,
}

impl JointRing {
    /// Joint positions in the ring's frame (m).
    pub fn points(&self) -> [Vector3<f64>; 6] {
        std::array::from_fn(|i| {
            let a = self.angles_deg[i].to_radians();
            Vector3::new(self.radius_m * a.cos(), self.radius_m * a.sin(), self.z_m)
        })
    }
}

/// What drives each leg.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(tag = "type", rename_all = "snake_case", deny_unknown_fields)]
pub enum Actuator {
    /// Linear actuators: joint-to-joint length between a minimum and a maximum (mm).
    Linear {
        /// Shortest joint-to-joint length (mm).
        min_mm: f64,
        /// Longest joint-to-joint length (mm).
        max_mm: f64,
        /// Fastest leg speed (mm/s); none = unchecked.
        #[serde(default)]
        max_speed_mm_s: Option<f64>,
    },
    /// Rotary servos with a horn (arm) and a rod; the leg "length" is servo axis → platform joint.
    Rotary {
        /// Servo horn length, axis to rod joint (mm).
        horn_mm: f64,
        /// Rod length, horn joint to platform joint (mm).
        rod_mm: f64,
        /// Angle of each horn's plane of rotation about +z from +x (degrees), in leg order.
        beta_deg: [f64; 6],
        /// Lowest servo angle (degrees; 0 = horn horizontal).
        servo_min_deg: f64,
        /// Highest servo angle (degrees).
        servo_max_deg: f64,
        /// Fastest servo speed (deg/s); none = unchecked.
        #[serde(default)]
        max_speed_deg_s: Option<f64>,
    },
}

/// The home pose: where the platform sits when homed.
#[derive(Debug, Clone, PartialEq, Default, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct HomeConfig {
    /// Height of the platform frame above the base frame at home (m); default: legs at mid-stroke
    /// (linear) or horns horizontal (rotary).
    #[serde(default)]
    pub height_m: Option<f64>,
}

/// The whole platform description, as read from TOML.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct StewartConfig {
    /// Base joints (or servo axes) in the base frame.
    pub base: JointRing,
    /// Platform joints in the platform frame.
    pub platform: JointRing,
    /// Leg drive and its limits.
    pub actuator: Actuator,
    /// Home pose.
    #[serde(default)]
    pub home: HomeConfig,
    /// Per-axis velocity and acceleration limits.
    #[serde(default)]
    pub limits: MotionLimits,
}

/// Why a geometry is unusable.
#[derive(Debug, thiserror::Error)]
pub enum GeometryError {
    /// The file could not be read.
    #[error("{path}: {source}")]
    Read {
        /// File at fault.
        path: String,
        /// Cause.
        source: std::io::Error,
    },
    /// The TOML does not describe a platform.
    #[error("{path}: {message}")]
    Parse {
        /// File at fault.
        path: String,
        /// What toml said (with line and field).
        message: String,
    },
    /// A field has an impossible value.
    #[error("platform geometry: {field}: {message}")]
    Invalid {
        /// Field at fault.
        field: &'static str,
        /// Why.
        message: String,
    },
}

impl Default for StewartConfig {
    /// The lab bench: 6-6 linear platform, base ⌀400 mm, platform ⌀300 mm, 400–560 mm legs.
    fn default() -> Self {
        StewartConfig {
            base: JointRing {
                radius_m: 0.20,
                angles_deg: [10.0, 110.0, 130.0, 230.0, 250.0, 350.0],
                z_m: 0.0,
            },
            platform: JointRing {
                radius_m: 0.15,
                angles_deg: [50.0, 70.0, 170.0, 190.0, 290.0, 310.0],
                z_m: 0.0,
            },
            actuator: Actuator::Linear {
                min_mm: 400.0,
                max_mm: 560.0,
                max_speed_mm_s: Some(250.0),
            },
            home: HomeConfig::default(),
            limits: MotionLimits::default(),
        }
    }
}

impl StewartConfig {
    /// Read and validate a TOML file.
    pub fn load(path: &Path) -> Result<Self, crate::Error> {
        let text = std::fs::read_to_string(path).map_err(|source| GeometryError::Read {
            path: path.display().to_string(),
            source,
        })?;
        Ok(Self::parse(&text).map_err(|e| match e {
            GeometryError::Parse { message, .. } => GeometryError::Parse {
                path: path.display().to_string(),
                message,
            },
            other => other,
        })?)
    }

    /// Parse and validate TOML text.
    pub fn from_toml(text: &str) -> Result<Self, crate::Error> {
        Ok(Self::parse(text)?)
    }

    fn parse(text: &str) -> Result<Self, GeometryError> {
        let cfg: StewartConfig = toml::from_str(text).map_err(|e| GeometryError::Parse {
            path: "<platform toml>".into(),
            message: e.to_string(),
        })?;
        cfg.validate()?;
        Ok(cfg)
    }

    /// Check every field for a usable value.
    pub fn validate(&self) -> Result<(), GeometryError> {
        let bad =
            |field: &'static str, message: String| Err(GeometryError::Invalid { field, message });
        if !(self.base.radius_m.is_finite() && self.base.radius_m > 0.0) {
            return bad(
                "base.radius_m",
                format!("{} is not a positive length", self.base.radius_m),
            );
        }
        if !(self.platform.radius_m.is_finite() && self.platform.radius_m > 0.0) {
            return bad(
                "platform.radius_m",
                format!("{} is not a positive length", self.platform.radius_m),
            );
        }
        if self
            .base
            .angles_deg
            .iter()
            .chain(&self.platform.angles_deg)
            .any(|a| !a.is_finite())
        {
            return bad("angles_deg", "angles must be finite".into());
        }
        match &self.actuator {
            Actuator::Linear {
                min_mm,
                max_mm,
                max_speed_mm_s,
            } => {
                if !(min_mm.is_finite() && *min_mm > 0.0 && max_mm.is_finite() && max_mm > min_mm) {
                    return bad(
                        "actuator.min_mm/max_mm",
                        format!("need 0 < min_mm < max_mm, got {min_mm} and {max_mm}"),
                    );
                }
                if let Some(s) = max_speed_mm_s {
                    if !(s.is_finite() && *s > 0.0) {
                        return bad("actuator.max_speed_mm_s", format!("{s} is not positive"));
                    }
                }
            }
            Actuator::Rotary {
                horn_mm,
                rod_mm,
                servo_min_deg,
                servo_max_deg,
                max_speed_deg_s,
                beta_deg,
            } => {
                if !(horn_mm.is_finite()
                    && *horn_mm > 0.0
                    && rod_mm.is_finite()
                    && rod_mm > horn_mm)
                {
                    return bad(
                        "actuator.horn_mm/rod_mm",
                        format!("need 0 < horn_mm < rod_mm, got {horn_mm} and {rod_mm}"),
                    );
                }
                if !(servo_min_deg < servo_max_deg
                    && *servo_min_deg > -90.0
                    && *servo_max_deg < 90.0)
                {
                    return bad(
                        "actuator.servo_min_deg/servo_max_deg",
                        format!(
                            "need −90 < servo_min_deg < servo_max_deg < 90, got {servo_min_deg} and {servo_max_deg}"
                        ),
                    );
                }
                if beta_deg.iter().any(|b| !b.is_finite()) {
                    return bad("actuator.beta_deg", "angles must be finite".into());
                }
                if let Some(s) = max_speed_deg_s {
                    if !(s.is_finite() && *s > 0.0) {
                        return bad("actuator.max_speed_deg_s", format!("{s} is not positive"));
                    }
                }
            }
        }
        if let Some(h) = self.home.height_m {
            if !(h.is_finite() && h > 0.0) {
                return bad("home.height_m", format!("{h} is not a positive height"));
            }
        }
        self.limits.validate()?;
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_documented_platform_file_is_the_default_and_round_trips() {
        let doc = include_str!("../../../../docs/profiles.md");
        let block = doc
            .split("## The platform file")
            .nth(1)
            .and_then(|s| s.split("```toml").nth(1))
            .and_then(|s| s.split("```").next())
            .expect("platform block");
        let cfg = StewartConfig::from_toml(block).unwrap();
        assert_eq!(cfg, StewartConfig::default());
        let text = toml::to_string(&cfg).unwrap();
        assert_eq!(StewartConfig::from_toml(&text).unwrap(), cfg);
    }

    #[test]
    fn bad_values_name_their_field() {
        let mut cfg = StewartConfig::default();
        cfg.actuator = Actuator::Linear {
            min_mm: 500.0,
            max_mm: 400.0,
            max_speed_mm_s: None,
        };
        let e = cfg.validate().unwrap_err().to_string();
        assert!(e.contains("min_mm"), "{e}");
        let e = StewartConfig::from_toml("[base]\nradius_m = 0.2\n")
            .unwrap_err()
            .to_string();
        assert!(e.contains("angles_deg") || e.contains("missing"), "{e}");
    }
}
