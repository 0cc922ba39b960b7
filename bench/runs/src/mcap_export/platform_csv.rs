//! platform.csv (docs/run-directory.md): the Stewart controller's feedback as the daemon received
//! it — controller state, the six measured legs, and the forward kinematics of those legs (the
//! platform in its base frame) — one row per `$FB`; `/platform` in the MCAP.

use crate::rundir::{read_text, RunDirError};
use crhf_estimator::Pose;
use nalgebra::{Quaternion, Translation3, UnitQuaternion};
use std::path::Path;

/// Header of platform.csv (legs in the configured order; the pose is empty when FK failed).
pub const PLATFORM_HEADER: &str =
    "t_s,state,leg1_m,leg2_m,leg3_m,leg4_m,leg5_m,leg6_m,x_m,y_m,z_m,qw,qx,qy,qz";

/// One feedback row.
#[derive(Debug, Clone, PartialEq)]
pub struct PlatformRow {
    /// Arrival time on the run clock (s).
    pub t_s: f64,
    /// Controller state (`IDLE`, `MOVING`, `HOMING`, `FAULT` …).
    pub state: String,
    /// Measured leg lengths (m).
    pub legs_m: [f64; 6],
    /// FK of the measured legs: the platform in its base frame.
    pub fk: Option<Pose>,
}

impl PlatformRow {
    /// The row as a platform.csv line (no newline).
    pub fn line(&self) -> String {
        let legs: Vec<String> = self.legs_m.iter().map(|l| format!("{l:.6}")).collect();
        let pose = match &self.fk {
            Some(p) => {
                let t = p.translation.vector;
                let q = crhf_estimator::pose::quat_wxyz(p);
                format!(
                    "{:.6},{:.6},{:.6},{:.9},{:.9},{:.9},{:.9}",
                    t.x, t.y, t.z, q[0], q[1], q[2], q[3]
                )
            }
            None => ",,,,,,".into(),
        };
        format!(
            "{:.6},{},{},{pose}",
            self.t_s,
            self.state.replace([',', '\n', '\r'], " "),
            legs.join(",")
        )
    }
}

/// Read platform.csv; errors name the line and column.
pub fn read_platform(path: &Path) -> Result<Vec<PlatformRow>, RunDirError> {
    let text = read_text(path)?;
    let mut lines = text.lines().enumerate();
    match lines.next() {
        Some((_, h)) if h.trim_end() == PLATFORM_HEADER => {}
        _ => {
            return Err(RunDirError::at(
                path,
                1,
                "header",
                format!("expected {PLATFORM_HEADER:?}"),
            ))
        }
    }
    let names: Vec<&str> = PLATFORM_HEADER.split(',').collect();
    let mut out = Vec::new();
    for (i, l) in lines {
        if l.trim().is_empty() {
            continue;
        }
        let f: Vec<&str> = l.split(',').collect();
        if f.len() != names.len() {
            return Err(RunDirError::at(
                path,
                i + 1,
                "row",
                format!("{} fields, expected {}", f.len(), names.len()),
            ));
        }
        let num = |k: usize| -> Result<f64, RunDirError> {
            f[k].trim()
                .parse::<f64>()
                .ok()
                .filter(|v| v.is_finite())
                .ok_or_else(|| {
                    RunDirError::at(path, i + 1, names[k], format!("{:?} is not a number", f[k]))
                })
        };
        let mut legs_m = [0.0; 6];
        for (k, leg) in legs_m.iter_mut().enumerate() {
            *leg = num(2 + k)?;
        }
        let fk = if f[8..].iter().all(|v| v.trim().is_empty()) {
            None
        } else {
            let v: Vec<f64> = (8..15).map(num).collect::<Result<_, _>>()?;
            let q = UnitQuaternion::from_quaternion(Quaternion::new(v[3], v[4], v[5], v[6]));
            Some(Pose::from_parts(Translation3::new(v[0], v[1], v[2]), q))
        };
        out.push(PlatformRow {
            t_s: num(0)?,
            state: f[1].trim().into(),
            legs_m,
            fk,
        });
    }
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn rows_read_back_as_written_and_a_bad_leg_is_named() {
        let d = tempfile::tempdir().unwrap();
        let p = d.path().join("platform.csv");
        let pose = Pose::from_parts(
            Translation3::new(0.01, -0.02, 0.3),
            UnitQuaternion::from_euler_angles(0.05, -0.02, 0.3),
        );
        let rows = [
            PlatformRow {
                t_s: 0.5,
                state: "MOVING".into(),
                legs_m: [0.41, 0.42, 0.43, 0.44, 0.45, 0.46],
                fk: Some(pose),
            },
            PlatformRow {
                t_s: 0.52,
                state: "FAULT".into(),
                legs_m: [0.4; 6],
                fk: None,
            },
        ];
        let text: Vec<String> = std::iter::once(PLATFORM_HEADER.to_string())
            .chain(rows.iter().map(PlatformRow::line))
            .collect();
        std::fs::write(&p, text.join("\n") + "\n").unwrap();
        let back = read_platform(&p).unwrap();
        assert_eq!(back.len(), 2);
        assert_eq!(back[0].state, "MOVING");
        assert_eq!(back[0].legs_m, rows[0].legs_m);
        let fk = back[0].fk.unwrap();
        assert!((fk.translation.vector - pose.translation.vector).norm() < 1e-6);
        assert!(fk.rotation.angle_to(&pose.rotation) < 1e-8);
        assert_eq!(back[1].fk, None);

        std::fs::write(
            &p,
            format!("{PLATFORM_HEADER}\n0.5,IDLE,0.4,0.4,x,0.4,0.4,0.4,,,,,,,\n"),
        )
        .unwrap();
        let e = read_platform(&p).unwrap_err().to_string();
        assert!(e.contains("leg3_m") && e.contains(":2"), "{e}");
    }
}
