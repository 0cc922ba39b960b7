//! The ToF beams as the calibration found them (docs/fusion.md, "Bent rigs"): each sensor's
//! distance → pixel table (eq. 18–27) is a touch point seen at several distances, so it fixes
//! the beam's line in the camera frame — where the sensor really sits and where it really
//! points — not only the pixel it touches. A rig mounted off its drawing (mm off, beams tilted
//! a degree or two) is absorbed here, as the paper's calibration premise says; touch points
//! (eq. 36–39) then come from the calibrated line, not the drawn one.
//!
//! Model: the touch point at range d is P(d) = o + d·b (|b| = 1), seen at the undistorted
//! normalised pixel (x, y) = (P_x / P_z, P_y / P_z). The beam origin's depth o_z is taken from
//! the drawing (a camera rising over a floor cannot tell it from the rest); o_x, o_y, b_x, b_y
//! solve x·(o_z + d·b_z) = o_x + d·b_x (and the same in y) by linear least squares, b_z =
//! √(1 − b_x² − b_y²) refined in a few passes.

use crate::camera::CameraModel;
use crate::crhf::RigSensor;
use crate::tof::TofTable;
use nalgebra::{Point2, Vector3};

/// How far a table may move a beam from its drawing before it is distrusted (m, rad).
pub const MAX_BEAM_SHIFT_M: f64 = 0.05;
/// See [`MAX_BEAM_SHIFT_M`].
pub const MAX_BEAM_TILT_RAD: f64 = 0.26;
/// The fitted line is used only when its standard errors are within these (m at the origin,
/// rad in direction): otherwise the table's distances span too little to tell the line.
pub const MAX_BEAM_STD_M: f64 = 0.002;
/// See [`MAX_BEAM_STD_M`].
pub const MAX_BEAM_STD_RAD: f64 = 0.0035;

/// A beam line fitted to a table.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct BeamFit {
    /// The calibrated sensor (origin and unit direction in the camera frame).
    pub sensor: RigSensor,
    /// Standard error of the origin's x–y (m).
    pub std_m: f64,
    /// Standard error of the direction (rad).
    pub std_rad: f64,
    /// RMS reprojection residual of the table's points (px).
    pub rms_px: f64,
    /// Origin moved from the drawing (m, in x–y).
    pub shift_m: f64,
    /// Angle between the fitted and the drawn direction (rad).
    pub tilt_rad: f64,
}

impl BeamFit {
    /// Whether the fit is well determined and plausible (see the constants).
    pub fn usable(&self) -> bool {
        self.std_m <= MAX_BEAM_STD_M
            && self.std_rad <= MAX_BEAM_STD_RAD
            && self.shift_m <= MAX_BEAM_SHIFT_M
            && self.tilt_rad <= MAX_BEAM_TILT_RAD
    }
}

/// Fit sensor `drawn`'s beam to its table `t` seen through `cam` (module docs). `None` with
/// fewer than 4 table points or a degenerate spread of distances.
pub fn fit_beam(cam: &CameraModel, t: &TofTable, drawn: &RigSensor) -> Option<BeamFit> {
    let n = t.d_m.len();
    if n < 4 {
        return None;
    }
    let pts: Vec<(f64, f64, f64)> = (0..n)
        .map(|i| {
            let q = cam.undistort_to_normalized(Point2::new(t.u_px[i], t.v_px[i]));
            (t.d_m[i], q.x, q.y)
        })
        .collect();
    if pts
        .iter()
        .any(|p| !(p.0.is_finite() && p.1.is_finite() && p.2.is_finite()))
    {
        return None;
    }
    let oz = drawn.position.z;
    let mut bz = drawn.direction.normalize().z.clamp(0.5, 1.0);
    let mut sol = [[0.0; 2]; 2];
    let mut inv = [0.0f64; 3];
    for _ in 0..6 {
        // Regress y_i = x_i·(o_z + d_i·b_z) on (1, d_i): intercept o, slope b (per axis).
        let (mut s1, mut sd, mut sdd) = (0.0, 0.0, 0.0);
        let mut sy = [0.0; 2];
        let mut syd = [0.0; 2];
        for &(d, x, y) in &pts {
            let depth = oz + d * bz;
            s1 += 1.0;
            sd += d;
            sdd += d * d;
            for (k, q) in [x, y].into_iter().enumerate() {
                sy[k] += q * depth;
                syd[k] += q * depth * d;
            }
        }
        let det = s1 * sdd - sd * sd;
        if !(det > 1e-12 * s1 * s1) {
            return None;
        }
        inv = [sdd / det, -sd / det, s1 / det];
        for k in 0..2 {
            let o = (sdd * sy[k] - sd * syd[k]) / det;
            let b = (s1 * syd[k] - sd * sy[k]) / det;
            sol[k] = [o, b];
        }
        let (bx, by) = (sol[0][1], sol[1][1]);
        let r2 = bx * bx + by * by;
        if !(r2 < 0.75) {
            return None;
        }
        bz = (1.0 - r2).sqrt();
    }
    // Residual variance per axis (in depth-scaled units), for the standard errors.
    let mut ss = [0.0f64; 2];
    let mut rms = 0.0;
    let position = Vector3::new(sol[0][0], sol[1][0], oz);
    let direction = Vector3::new(sol[0][1], sol[1][1], bz);
    for &(d, x, y) in &pts {
        let depth = oz + d * bz;
        for (k, q) in [x, y].into_iter().enumerate() {
            let r = q * depth - (sol[k][0] + d * sol[k][1]);
            ss[k] += r * r;
        }
        let p = position + direction * d;
        if p.z > 0.0 {
            let px = cam.normalized_to_pixel(nalgebra::Vector2::new(p.x / p.z, p.y / p.z));
            let ideal = cam.normalized_to_pixel(nalgebra::Vector2::new(x, y));
            rms += (px - ideal).norm_squared();
        }
    }
    let dof = (n - 2) as f64;
    let var = ss[0].max(ss[1]) / dof;
    let std_m = (var * inv[0]).sqrt();
    let std_rad = (var * inv[2]).sqrt();
    let drawn_dir = drawn.direction.normalize();
    let shift = (position - drawn.position).xy().norm();
    let tilt = direction.dot(&drawn_dir).clamp(-1.0, 1.0).acos();
    Some(BeamFit {
        sensor: RigSensor {
            position,
            direction,
        },
        std_m,
        std_rad,
        rms_px: (rms / n as f64).sqrt(),
        shift_m: shift,
        tilt_rad: tilt,
    })
}

/// The rig the estimator uses: each sensor's calibrated beam ([`fit_beam`]) where its table
/// tells it ([`BeamFit::usable`]), else its drawing. Returns the fits beside (for reports).
pub fn calibrated_rig(
    cam: &CameraModel,
    drawn: &[RigSensor],
    tables: &[Option<TofTable>],
) -> (Vec<RigSensor>, Vec<Option<BeamFit>>) {
    let fits: Vec<Option<BeamFit>> = drawn
        .iter()
        .enumerate()
        .map(|(i, s)| {
            tables
                .get(i)
                .and_then(|t| t.as_ref())
                .and_then(|t| fit_beam(cam, t, s))
        })
        .collect();
    let rig = drawn
        .iter()
        .zip(&fits)
        .map(|(s, f)| match f {
            Some(f) if f.usable() => f.sensor,
            _ => *s,
        })
        .collect();
    (rig, fits)
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A table of `sensor` seen by `cam` between 0.4 and 2 m, pixels rounded to `q_px`.
    fn table(cam: &CameraModel, s: &RigSensor, q_px: f64) -> TofTable {
        let mut d = Vec::new();
        let mut u = Vec::new();
        let mut v = Vec::new();
        for k in 0..60 {
            let dk = 0.4 + 1.6 * k as f64 / 59.0;
            let p = s.position + s.direction * dk;
            let px = cam.project(&p).unwrap();
            let r = |x: f64| {
                if q_px > 0.0 {
                    (x / q_px).round() * q_px
                } else {
                    x
                }
            };
            d.push(dk);
            u.push(r(px.x));
            v.push(r(px.y));
        }
        TofTable::from_columns(1, d, u, v).unwrap()
    }

    fn bent() -> RigSensor {
        let tilt = 1.5f64.to_radians();
        RigSensor {
            position: Vector3::new(0.0969 + 0.002, -0.0969 - 0.0022, 0.0),
            direction: Vector3::new(tilt.sin() * 0.6, tilt.sin() * -0.8, tilt.cos()).normalize(),
        }
    }

    #[test]
    fn recovers_a_bent_beam_from_its_table_through_a_distorted_lens() {
        let cam = CameraModel {
            dist: [-0.2, 0.05, 0.0005, -0.0003, 0.0],
            ..CameraModel::paper_default()
        };
        let truth = bent();
        let drawn = RigSensor::at_xy(0.0969, -0.0969);
        let f = fit_beam(&cam, &table(&cam, &truth, 0.0), &drawn).unwrap();
        assert!((f.sensor.position - truth.position).norm() < 1e-6, "{f:?}");
        assert!(f.sensor.direction.angle(&truth.direction) < 1e-6, "{f:?}");
        assert!(f.usable());
        assert!((f.tilt_rad.to_degrees() - 1.5).abs() < 1e-3);
        assert!((f.shift_m - (0.002f64.hypot(0.0022))).abs() < 1e-6);
    }

    #[test]
    fn pixel_rounding_leaves_the_beam_within_a_tenth_of_a_millimetre_and_degree() {
        let cam = CameraModel::paper_default();
        let truth = bent();
        let drawn = RigSensor::at_xy(0.0969, -0.0969);
        let f = fit_beam(&cam, &table(&cam, &truth, 0.1), &drawn).unwrap();
        let p = f.sensor.touch_point(1.5);
        let q = truth.touch_point(1.5);
        assert!((p - q).norm() < 1e-4, "{:?} vs {:?}", p, q);
        assert!(f.sensor.direction.angle(&truth.direction).to_degrees() < 0.1);
        assert!(f.usable());
    }

    #[test]
    fn a_table_over_too_short_a_span_keeps_the_drawing() {
        let cam = CameraModel::paper_default();
        let truth = bent();
        let drawn = RigSensor::at_xy(0.0969, -0.0969);
        let full = table(&cam, &truth, 0.5);
        // Five points within 2 cm of distance, half-pixel rounding: the line is not told.
        let short = TofTable::from_columns(
            1,
            full.d_m[20..25].to_vec(),
            full.u_px[20..25].to_vec(),
            full.v_px[20..25].to_vec(),
        )
        .unwrap();
        let (rig, fits) = calibrated_rig(&cam, &[drawn], &[Some(short)]);
        assert!(!fits[0].unwrap().usable(), "{:?}", fits[0]);
        assert_eq!(rig[0], drawn);
        let (rig, _) = calibrated_rig(&cam, &[drawn], &[None]);
        assert_eq!(rig[0], drawn);
    }
}
