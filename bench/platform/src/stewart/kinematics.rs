//! Inverse kinematics (leg = |p + R·pᵢ − bᵢ|, rotary horns by the closed-form arm angle) and
//! forward kinematics by Newton's method from the last pose, with failure detection. No paper equations.

use super::geometry::{Actuator, GeometryError, StewartConfig};
use super::pose::Pose6;
use super::safety::{LegQuantity, Violation};
use nalgebra::{Matrix3, Matrix6, Vector3, Vector6};

/// A configured platform, ready for kinematics.
#[derive(Debug, Clone)]
pub struct Stewart {
    config: StewartConfig,
    base: [Vector3<f64>; 6],
    platform: [Vector3<f64>; 6],
    home_height_m: f64,
}

/// Leg values for one pose, all within limits.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct LegSolution {
    /// Joint-to-joint (linear) or servo-axis-to-joint (rotary) lengths (m), in leg order.
    pub lengths_m: [f64; 6],
    /// Servo horn angles (rad) for a rotary platform.
    pub servo_rad: Option<[f64; 6]>,
}

/// A forward-kinematics result.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct FkSolution {
    /// The pose whose legs match the measured ones.
    pub pose: Pose6,
    /// Newton iterations used.
    pub iterations: u32,
    /// Largest leg residual at the solution (m).
    pub residual_m: f64,
}

/// Why forward kinematics failed.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum FkError {
    /// A measured length (or the starting pose) is not a finite positive number.
    #[error("forward kinematics: leg {leg} length {value} m is not usable")]
    BadInput {
        /// Leg 1..6 at fault (0 = the starting pose).
        leg: usize,
        /// The value.
        value: f64,
    },
    /// The Jacobian is singular near the pose (a kinematic singularity).
    #[error("forward kinematics: singular Jacobian after {iterations} iterations")]
    Singular {
        /// Iterations done.
        iterations: u32,
    },
    /// Newton did not converge: the lengths are inconsistent or too far from the last pose.
    #[error("forward kinematics: no convergence in {iterations} iterations (residual {residual_m:.3e} m)")]
    NoConvergence {
        /// Iterations done.
        iterations: u32,
        /// Largest leg residual left (m).
        residual_m: f64,
    },
}

/// Largest Newton step (m for translations, rad for angles); keeps a far guess from jumping branches.
const MAX_STEP: f64 = 0.05;
/// Newton iterations before giving up.
const MAX_ITER: u32 = 30;
/// Converged when every leg residual is below this (m).
const FK_TOL_M: f64 = 1e-12;

impl Stewart {
    /// Build from a validated config; computes the default home height where none is given.
    pub fn new(config: StewartConfig) -> Result<Self, crate::Error> {
        config.validate()?;
        let base = config.base.points();
        let platform = config.platform.points();
        let home_height_m = match config.home.height_m {
            Some(h) => h,
            None => default_home_height(&config, &base, &platform)?,
        };
        let s = Stewart {
            config,
            base,
            platform,
            home_height_m,
        };
        // The home pose itself must be reachable, or nothing will be.
        s.ik(&Pose6::ZERO).map_err(|v| GeometryError::Invalid {
            field: "home.height_m",
            message: format!("home pose is out of limits: {v}"),
        })?;
        Ok(s)
    }

    /// The configuration this platform was built from.
    pub fn config(&self) -> &StewartConfig {
        &self.config
    }

    /// Height of the platform frame above the base frame at home (m).
    pub fn home_height_m(&self) -> f64 {
        self.home_height_m
    }

    /// Base joints (servo axes for rotary) in the base frame (m).
    pub fn base_joints(&self) -> &[Vector3<f64>; 6] {
        &self.base
    }

    /// Platform joints in the platform frame (m).
    pub fn platform_joints(&self) -> &[Vector3<f64>; 6] {
        &self.platform
    }

    /// Vectors from each base joint to its platform joint, in the base frame (m).
    pub fn leg_vectors(&self, pose: &Pose6) -> [Vector3<f64>; 6] {
        let r = pose.rotation().to_rotation_matrix().into_inner();
        let t = Vector3::new(pose.x, pose.y, pose.z + self.home_height_m);
        std::array::from_fn(|i| t + r * self.platform[i] - self.base[i])
    }

    /// Leg lengths (m) for a pose, without any limit check.
    pub fn leg_lengths(&self, pose: &Pose6) -> [f64; 6] {
        self.leg_vectors(pose).map(|l| l.norm())
    }

    /// Leg lengths at home (m).
    pub fn home_lengths(&self) -> [f64; 6] {
        self.leg_lengths(&Pose6::ZERO)
    }

    /// Inverse kinematics with limits: the whole pose is refused if any leg leaves its limits.
    pub fn ik(&self, pose: &Pose6) -> Result<LegSolution, Violation> {
        if !pose.is_finite() {
            return Err(Violation::NotFinite);
        }
        let legs = self.leg_vectors(pose);
        let lengths_m = legs.map(|l| l.norm());
        match &self.config.actuator {
            Actuator::Linear { min_mm, max_mm, .. } => {
                // Report the worst leg so the message says by how much the pose is out.
                let mut worst: Option<Violation> = None;
                for (i, l) in lengths_m.iter().enumerate() {
                    let mm = l * 1000.0;
                    let v = if mm < *min_mm {
                        Some(Violation::leg(i, LegQuantity::LengthMm, mm, *min_mm))
                    } else if mm > *max_mm {
                        Some(Violation::leg(i, LegQuantity::LengthMm, mm, *max_mm))
                    } else {
                        None
                    };
                    if let Some(v) = v {
                        if worst.as_ref().is_none_or(|w| v.excess() > w.excess()) {
                            worst = Some(v);
                        }
                    }
                }
                match worst {
                    Some(v) => Err(v),
                    None => Ok(LegSolution {
                        lengths_m,
                        servo_rad: None,
                    }),
                }
            }
            Actuator::Rotary {
                servo_min_deg,
                servo_max_deg,
                ..
            } => {
                let mut angles = [0.0; 6];
                let mut worst: Option<Violation> = None;
                for (i, l) in legs.iter().enumerate() {
                    let v = match self.servo_angle(i, l) {
                        None => Some(Violation::Unreachable { leg: i + 1 }),
                        Some(a) => {
                            angles[i] = a;
                            let deg = a.to_degrees();
                            if deg < *servo_min_deg {
                                Some(Violation::leg(
                                    i,
                                    LegQuantity::ServoDeg,
                                    deg,
                                    *servo_min_deg,
                                ))
                            } else if deg > *servo_max_deg {
                                Some(Violation::leg(
                                    i,
                                    LegQuantity::ServoDeg,
                                    deg,
                                    *servo_max_deg,
                                ))
                            } else {
                                None
                            }
                        }
                    };
                    if let Some(v) = v {
                        let replace = match (&worst, &v) {
                            (None, _) => true,
                            (Some(Violation::Unreachable { .. }), _) => false,
                            (_, Violation::Unreachable { .. }) => true,
                            (Some(w), v) => v.excess() > w.excess(),
                        };
                        if replace {
                            worst = Some(v);
                        }
                    }
                }
                match worst {
                    Some(v) => Err(v),
                    None => Ok(LegSolution {
                        lengths_m,
                        servo_rad: Some(angles),
                    }),
                }
            }
        }
    }

    /// Servo horn angle (rad) of leg `i` for leg vector `l`, by the closed form
    /// α = asin(L/√(M²+N²)) − atan2(N, M); `None` when the rod cannot reach (or not rotary).
    pub fn servo_angle(&self, i: usize, l: &Vector3<f64>) -> Option<f64> {
        let Actuator::Rotary {
            horn_mm,
            rod_mm,
            beta_deg,
            ..
        } = &self.config.actuator
        else {
            return None;
        };
        let a = horn_mm / 1000.0;
        let s = rod_mm / 1000.0;
        let beta = beta_deg[i].to_radians();
        let big_l = l.norm_squared() - (s * s - a * a);
        let m = 2.0 * a * l.z;
        let n = 2.0 * a * (beta.cos() * l.x + beta.sin() * l.y);
        let den = (m * m + n * n).sqrt();
        if den <= 0.0 || big_l.abs() > den {
            return None;
        }
        Some((big_l / den).asin() - n.atan2(m))
    }

    /// Horn tip (rod's lower joint) of leg `i` at servo angle `alpha` (rad), base frame (m).
    pub fn horn_tip(&self, i: usize, alpha: f64) -> Option<Vector3<f64>> {
        let Actuator::Rotary {
            horn_mm, beta_deg, ..
        } = &self.config.actuator
        else {
            return None;
        };
        let a = horn_mm / 1000.0;
        let beta = beta_deg[i].to_radians();
        Some(
            self.base[i]
                + a * Vector3::new(
                    alpha.cos() * beta.cos(),
                    alpha.cos() * beta.sin(),
                    alpha.sin(),
                ),
        )
    }

    /// ∂(leg length)/∂(pose): row i is the gradient of leg i's length over (x, y, z, roll, pitch, yaw).
    pub fn jacobian(&self, pose: &Pose6) -> Matrix6<f64> {
        let (sr, cr) = pose.roll.sin_cos();
        let (sp, cp) = pose.pitch.sin_cos();
        let (sy, cy) = pose.yaw.sin_cos();
        let rx = Matrix3::new(1.0, 0.0, 0.0, 0.0, cr, -sr, 0.0, sr, cr);
        let ry = Matrix3::new(cp, 0.0, sp, 0.0, 1.0, 0.0, -sp, 0.0, cp);
        let rz = Matrix3::new(cy, -sy, 0.0, sy, cy, 0.0, 0.0, 0.0, 1.0);
        let drx = Matrix3::new(0.0, 0.0, 0.0, 0.0, -sr, -cr, 0.0, cr, -sr);
        let dry = Matrix3::new(-sp, 0.0, cp, 0.0, 0.0, 0.0, -cp, 0.0, -sp);
        let drz = Matrix3::new(-sy, -cy, 0.0, cy, -sy, 0.0, 0.0, 0.0, 0.0);
        let d_roll = rz * ry * drx;
        let d_pitch = rz * dry * rx;
        let d_yaw = drz * ry * rx;
        let legs = self.leg_vectors(pose);
        let mut j = Matrix6::zeros();
        for i in 0..6 {
            let u = legs[i] / legs[i].norm();
            let pi = self.platform[i];
            let row = [
                u.x,
                u.y,
                u.z,
                u.dot(&(d_roll * pi)),
                u.dot(&(d_pitch * pi)),
                u.dot(&(d_yaw * pi)),
            ];
            for (c, v) in row.iter().enumerate() {
                j[(i, c)] = *v;
            }
        }
        j
    }

    /// Leg speeds (m/s) of a pose moving at `velocity` (per-axis rates).
    pub fn leg_rates(&self, pose: &Pose6, velocity: &Pose6) -> [f64; 6] {
        let qd = Vector6::from_row_slice(&velocity.to_array());
        let r = self.jacobian(pose) * qd;
        std::array::from_fn(|i| r[i])
    }

    /// Forward kinematics: the pose whose legs have `lengths_m`, by Newton's method from `guess`
    /// (normally the last pose). Fails on singular Jacobians and non-convergence.
    pub fn fk(&self, lengths_m: &[f64; 6], guess: &Pose6) -> Result<FkSolution, FkError> {
        for (i, l) in lengths_m.iter().enumerate() {
            if !(l.is_finite() && *l > 0.0) {
                return Err(FkError::BadInput {
                    leg: i + 1,
                    value: *l,
                });
            }
        }
        if !guess.is_finite() {
            return Err(FkError::BadInput {
                leg: 0,
                value: f64::NAN,
            });
        }
        let target = Vector6::from_row_slice(lengths_m);
        let mut q = Vector6::from_row_slice(&guess.to_array());
        let mut residual_m = f64::INFINITY;
        for it in 0..=MAX_ITER {
            let pose = Pose6::from_array(std::array::from_fn(|i| q[i]));
            let r = Vector6::from_row_slice(&self.leg_lengths(&pose)) - target;
            residual_m = r.amax();
            if residual_m < FK_TOL_M {
                return Ok(FkSolution {
                    pose,
                    iterations: it,
                    residual_m,
                });
            }
            if it == MAX_ITER {
                break;
            }
            let j = self.jacobian(&pose);
            let Some(mut step) = j.lu().solve(&(-r)) else {
                return Err(FkError::Singular { iterations: it });
            };
            if !step.iter().all(|v| v.is_finite()) {
                return Err(FkError::Singular { iterations: it });
            }
            let big = step.amax();
            if big > MAX_STEP {
                step *= MAX_STEP / big;
            }
            q += step;
        }
        Err(FkError::NoConvergence {
            iterations: MAX_ITER,
            residual_m,
        })
    }
}

fn default_home_height(
    cfg: &StewartConfig,
    base: &[Vector3<f64>; 6],
    platform: &[Vector3<f64>; 6],
) -> Result<f64, GeometryError> {
    let invalid = |m: String| GeometryError::Invalid {
        field: "home.height_m",
        message: m,
    };
    match &cfg.actuator {
        Actuator::Linear { min_mm, max_mm, .. } => {
            let mid = 0.5 * (min_mm + max_mm) / 1000.0;
            let d = platform[0] - base[0];
            let h2 = mid * mid - d.x * d.x - d.y * d.y;
            if h2 <= 0.0 {
                return Err(invalid(format!(
                    "mid-stroke legs ({mid} m) cannot span the {:.3} m between joints",
                    (d.x * d.x + d.y * d.y).sqrt()
                )));
            }
            Ok(h2.sqrt() - d.z)
        }
        Actuator::Rotary {
            horn_mm,
            rod_mm,
            beta_deg,
            ..
        } => {
            let a = horn_mm / 1000.0;
            let s = rod_mm / 1000.0;
            let beta = beta_deg[0].to_radians();
            let tip = base[0] + a * Vector3::new(beta.cos(), beta.sin(), 0.0);
            let d = platform[0] - tip;
            let h2 = s * s - d.x * d.x - d.y * d.y;
            if h2 <= 0.0 {
                return Err(invalid(format!(
                    "rods of {s} m cannot reach from the horn tips to the platform joints"
                )));
            }
            Ok(h2.sqrt() - d.z)
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::stewart::geometry::{HomeConfig, JointRing};
    use crate::stewart::safety::MotionLimits;
    use proptest::prelude::*;
    use proptest::strategy::ValueTree;

    fn linear() -> Stewart {
        Stewart::new(StewartConfig::default()).unwrap()
    }

    fn rotary() -> Stewart {
        Stewart::new(StewartConfig {
            base: JointRing {
                radius_m: 0.07,
                angles_deg: [-15.0, 15.0, 105.0, 135.0, 225.0, 255.0],
                z_m: 0.0,
            },
            platform: JointRing {
                radius_m: 0.05,
                angles_deg: [-40.0, 40.0, 80.0, 160.0, 200.0, 280.0],
                z_m: 0.0,
            },
            actuator: Actuator::Rotary {
                horn_mm: 20.0,
                rod_mm: 110.0,
                beta_deg: [-90.0, 90.0, 30.0, 210.0, 150.0, 330.0],
                servo_min_deg: -60.0,
                servo_max_deg: 60.0,
                max_speed_deg_s: None,
            },
            home: HomeConfig::default(),
            limits: MotionLimits::default(),
        })
        .unwrap()
    }

    #[test]
    fn home_legs_are_mid_stroke_and_pure_heave_lengthens_all_legs_equally() {
        let s = linear();
        for l in s.home_lengths() {
            assert!((l - 0.48).abs() < 1e-12, "{l}");
        }
        // Independent truth: one leg by hand. Base joint at 10°, platform joint at 50°.
        let dz = 0.01;
        let b = Vector3::new(
            0.2 * 10f64.to_radians().cos(),
            0.2 * 10f64.to_radians().sin(),
            0.0,
        );
        let p = Vector3::new(
            0.15 * 50f64.to_radians().cos(),
            0.15 * 50f64.to_radians().sin(),
            s.home_height_m() + dz,
        );
        let l = s.leg_lengths(&Pose6 {
            z: dz,
            ..Pose6::ZERO
        });
        assert!((l[0] - (p - b).norm()).abs() < 1e-15);
        assert!(l.iter().all(|x| (x - l[0]).abs() < 1e-12));
    }

    #[test]
    fn jacobian_matches_finite_differences() {
        let s = linear();
        let q = Pose6 {
            x: 0.01,
            y: -0.02,
            z: 0.015,
            roll: 0.05,
            pitch: -0.04,
            yaw: 0.03,
        };
        let j = s.jacobian(&q);
        let h = 1e-6;
        for c in 0..6 {
            let mut a = q.to_array();
            let mut b = q.to_array();
            a[c] += h;
            b[c] -= h;
            let la = s.leg_lengths(&Pose6::from_array(a));
            let lb = s.leg_lengths(&Pose6::from_array(b));
            for r in 0..6 {
                let fd = (la[r] - lb[r]) / (2.0 * h);
                assert!(
                    (fd - j[(r, c)]).abs() < 1e-8,
                    "J[{r},{c}] {} vs {fd}",
                    j[(r, c)]
                );
            }
        }
    }

    #[test]
    fn rotary_closed_form_puts_the_rod_at_its_length() {
        let s = rotary();
        let q = Pose6 {
            x: 0.005,
            y: 0.003,
            z: 0.01,
            roll: 0.08,
            pitch: -0.05,
            yaw: 0.1,
        };
        let sol = s.ik(&q).unwrap();
        let angles = sol.servo_rad.unwrap();
        let r = q.rotation().to_rotation_matrix().into_inner();
        let t = Vector3::new(q.x, q.y, q.z + s.home_height_m());
        for i in 0..6 {
            let tip = s.horn_tip(i, angles[i]).unwrap();
            let joint = t + r * s.platform_joints()[i];
            assert!(((joint - tip).norm() - 0.110).abs() < 1e-12, "leg {i}");
        }
        // Horns horizontal at home by construction of the default home height (leg 1).
        let home = s.ik(&Pose6::ZERO).unwrap().servo_rad.unwrap();
        assert!(home[0].abs() < 1e-12, "{}", home[0]);
    }

    #[test]
    fn out_of_stroke_pose_is_rejected_naming_the_worst_leg() {
        let s = linear();
        let v = s
            .ik(&Pose6 {
                z: 0.2,
                ..Pose6::ZERO
            })
            .unwrap_err();
        match v {
            Violation::Leg {
                quantity,
                value,
                limit,
                ..
            } => {
                assert_eq!(quantity, LegQuantity::LengthMm);
                assert_eq!(limit, 560.0);
                assert!(value > 560.0);
            }
            other => panic!("{other:?}"),
        }
        // Rotary: far beyond the rod's reach.
        let r = rotary();
        assert!(matches!(
            r.ik(&Pose6 {
                z: 0.3,
                ..Pose6::ZERO
            }),
            Err(Violation::Unreachable { .. })
        ));
    }

    #[test]
    fn fk_detects_inconsistent_lengths() {
        let s = linear();
        // Legs that no pose produces: one leg far longer than the others.
        let mut l = s.home_lengths();
        l[0] += 0.3;
        l[1] -= 0.2;
        assert!(s.fk(&l, &Pose6::ZERO).is_err());
        let mut l = s.home_lengths();
        l[3] = f64::NAN;
        assert!(matches!(
            s.fk(&l, &Pose6::ZERO),
            Err(FkError::BadInput { leg: 4, .. })
        ));
    }

    /// The rotary test platform is a third the size of the linear one: so is its workspace.
    const ROTARY_SCALE: f64 = 0.3;

    fn pose_strategy() -> impl Strategy<Value = Pose6> {
        (
            -0.04f64..0.04,
            -0.04f64..0.04,
            -0.04f64..0.04,
            -0.12f64..0.12,
            -0.12f64..0.12,
            -0.15f64..0.15,
        )
            .prop_map(|(x, y, z, r, p, w)| Pose6 {
                x,
                y,
                z,
                roll: r,
                pitch: p,
                yaw: w,
            })
    }

    #[test]
    fn the_property_workspace_is_mostly_reachable_on_both_platforms() {
        // Keeps the round-trip property honest: most sampled poses must pass IK on each platform.
        let mut runner = proptest::test_runner::TestRunner::deterministic();
        let strat = pose_strategy();
        let (mut lin, mut rot) = (0, 0);
        for _ in 0..400 {
            let q = strat.new_tree(&mut runner).unwrap().current();
            lin += linear().ik(&q).is_ok() as u32;
            rot += rotary().ik(&q.scale(ROTARY_SCALE)).is_ok() as u32;
        }
        assert!(lin > 300 && rot > 300, "linear {lin}/400, rotary {rot}/400");
    }

    proptest! {
        #![proptest_config(ProptestConfig::with_cases(400))]

        #[test]
        fn ik_then_fk_round_trips_to_1e9_over_the_workspace(
            q in pose_strategy(),
            dq in pose_strategy(),
        ) {
            for (s, k) in [(linear(), 1.0), (rotary(), ROTARY_SCALE)] {
                let q = q.scale(k);
                let dq = dq.scale(k);
                let Ok(sol) = s.ik(&q) else { continue };
                // Start from a nearby "last pose", as the driver does at 100 Hz (and from home).
                let guess = q.add_scaled(&dq, 0.1);
                for g in [guess, Pose6::ZERO] {
                    let fk = s.fk(&sol.lengths_m, &g).unwrap();
                    let e = fk.pose.sub(&q).to_array();
                    for (k, v) in e.iter().enumerate() {
                        prop_assert!(v.abs() < 1e-9, "axis {} error {:e} (iterations {})", k, v, fk.iterations);
                    }
                }
            }
        }
    }

    #[test]
    fn fk_from_last_pose_needs_few_iterations() {
        let s = linear();
        let q = Pose6 {
            x: 0.01,
            y: 0.005,
            z: -0.01,
            roll: 0.05,
            pitch: 0.02,
            yaw: -0.03,
        };
        let l = s.ik(&q).unwrap().lengths_m;
        // 10 ms at 0.1 m/s and 0.5 rad/s away: what the driver sees between two $FB.
        let last = q.add_scaled(
            &Pose6 {
                x: 1.0,
                y: 1.0,
                z: 1.0,
                roll: 5.0,
                pitch: 5.0,
                yaw: 5.0,
            },
            -0.001,
        );
        let fk = s.fk(&l, &last).unwrap();
        assert!(fk.iterations <= 4, "{} iterations", fk.iterations);
    }
}
