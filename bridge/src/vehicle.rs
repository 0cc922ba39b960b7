//! Vehicle-state buffers (ATTITUDE / ATTITUDE_QUATERNION, LOCAL_POSITION_NED) interpolated to image time.
//! No paper equations: linear interpolation of position, slerp of attitude, between bracketing samples.

use crate::frames::VehiclePose;
use nalgebra::{UnitQuaternion, Vector3};
use std::collections::VecDeque;

/// One timestamped sample, kept with both the autopilot's time and our arrival time.
#[derive(Debug, Clone, Copy)]
struct Stamped<T> {
    remote_s: f64,
    arrival_s: f64,
    value: T,
}

/// Why no vehicle state exists for an image time.
#[derive(Debug, Clone, Copy, PartialEq, thiserror::Error)]
pub enum StateError {
    /// Nothing of this kind received yet.
    #[error("no {0} received from the autopilot yet")]
    Missing(&'static str),
    /// One sample only, and the image is after it: its motion since is unknown.
    #[error("only one {what} sample so far, older than the image: its motion is unknown")]
    Lone {
        /// `attitude` or `position`.
        what: &'static str,
    },
    /// The image is newer than the newest sample by more than allowed.
    #[error("{what} is {ahead_s:.3} s older than the image (max {max_s:.3} s)")]
    TooOld {
        /// `attitude` or `position`.
        what: &'static str,
        /// Image time − newest sample time, seconds.
        ahead_s: f64,
        /// The configured bound.
        max_s: f64,
    },
    /// The image is older than everything buffered.
    #[error("image time is {behind_s:.3} s before the oldest buffered {what}")]
    BeforeBuffer {
        /// `attitude` or `position`.
        what: &'static str,
        /// Oldest sample time − image time, seconds.
        behind_s: f64,
    },
    /// The two samples around the image are too far apart to interpolate.
    #[error("{what} samples around the image are {gap_s:.3} s apart (max {max_s:.3} s)")]
    Gap {
        /// `attitude` or `position`.
        what: &'static str,
        /// Spacing of the bracketing samples, seconds.
        gap_s: f64,
        /// The configured bound.
        max_s: f64,
    },
}

/// How far image times may stray from the samples.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Freshness {
    /// Extrapolate the newest two samples for at most this past the newest, seconds.
    pub max_extrapolation_s: f64,
    /// Do not interpolate across samples further apart than this, seconds.
    pub max_gap_s: f64,
}

/// Seconds of history kept; older samples are dropped as new ones arrive.
const HISTORY_S: f64 = 2.0;

/// Attitude and position histories of the vehicle.
#[derive(Debug, Clone, Default)]
pub struct VehicleStateBuffer {
    attitude: VecDeque<Stamped<UnitQuaternion<f64>>>,
    position: VecDeque<Stamped<Vector3<f64>>>,
}

fn insert<T: Copy>(buf: &mut VecDeque<Stamped<T>>, s: Stamped<T>) {
    // Same autopilot timestamp (ATTITUDE and ATTITUDE_QUATERNION of one cycle): newest wins.
    if let Some(last) = buf.back_mut() {
        if last.remote_s == s.remote_s {
            *last = s;
            return;
        }
    }
    // Usually in order; tolerate a reordered UDP datagram.
    let pos = buf
        .iter()
        .rposition(|x| x.remote_s < s.remote_s)
        .map_or(0, |i| i + 1);
    if pos < buf.len() && buf[pos].remote_s == s.remote_s {
        buf[pos] = s;
    } else {
        buf.insert(pos, s);
    }
    let newest = buf.back().map_or(s.remote_s, |b| b.remote_s);
    while buf.front().is_some_and(|f| newest - f.remote_s > HISTORY_S) {
        buf.pop_front();
    }
    // A remote clock that jumped backwards (reboot) leaves newer-looking junk at the back.
    if buf
        .back()
        .is_some_and(|b| b.remote_s > s.remote_s + HISTORY_S)
    {
        buf.clear();
        buf.push_back(s);
    }
}

impl VehicleStateBuffer {
    /// An empty buffer.
    pub fn new() -> Self {
        Self::default()
    }

    /// Add an attitude (body → NED) stamped `remote_s` by the autopilot, arrived at `arrival_s`.
    pub fn push_attitude(&mut self, remote_s: f64, arrival_s: f64, q: UnitQuaternion<f64>) {
        insert(
            &mut self.attitude,
            Stamped {
                remote_s,
                arrival_s,
                value: q,
            },
        );
    }

    /// Add a local NED position stamped `remote_s` by the autopilot, arrived at `arrival_s`.
    pub fn push_position(&mut self, remote_s: f64, arrival_s: f64, p: Vector3<f64>) {
        insert(
            &mut self.position,
            Stamped {
                remote_s,
                arrival_s,
                value: p,
            },
        );
    }

    /// Attitude at our time `t_s`. `offset_s` = remote − local from TIMESYNC; without it the
    /// arrival times stand in for the autopilot's stamps.
    pub fn attitude_at(
        &self,
        t_s: f64,
        offset_s: Option<f64>,
        f: Freshness,
    ) -> Result<UnitQuaternion<f64>, StateError> {
        sample_at(
            &self.attitude,
            "attitude",
            t_s,
            offset_s,
            f,
            |a, b, u| a.slerp(b, u),
            // Same rotation axis and rate as from a to b, continued to u > 1 (short path).
            |a, b, u| a * (a.inverse() * b).powf(u),
        )
    }

    /// Local NED position at our time `t_s` (see [`Self::attitude_at`]).
    pub fn position_at(
        &self,
        t_s: f64,
        offset_s: Option<f64>,
        f: Freshness,
    ) -> Result<Vector3<f64>, StateError> {
        sample_at(
            &self.position,
            "position",
            t_s,
            offset_s,
            f,
            |a, b, u| a.lerp(b, u),
            |a, b, u| a.lerp(b, u),
        )
    }

    /// Full pose at our time `t_s`: both attitude and position must be fresh.
    pub fn pose_at(
        &self,
        t_s: f64,
        offset_s: Option<f64>,
        f: Freshness,
    ) -> Result<VehiclePose, StateError> {
        Ok(VehiclePose {
            attitude: self.attitude_at(t_s, offset_s, f)?,
            position_ned_m: self.position_at(t_s, offset_s, f)?,
        })
    }

    /// Number of attitude and position samples buffered.
    pub fn len(&self) -> (usize, usize) {
        (self.attitude.len(), self.position.len())
    }

    /// True when nothing at all is buffered.
    pub fn is_empty(&self) -> bool {
        self.attitude.is_empty() && self.position.is_empty()
    }
}

#[allow(clippy::too_many_arguments)]
fn sample_at<T: Copy>(
    buf: &VecDeque<Stamped<T>>,
    what: &'static str,
    t_s: f64,
    offset_s: Option<f64>,
    f: Freshness,
    interp: impl Fn(&T, &T, f64) -> T,
    extrap: impl Fn(&T, &T, f64) -> T,
) -> Result<T, StateError> {
    let local = |s: &Stamped<T>| match offset_s {
        Some(o) => s.remote_s - o,
        None => s.arrival_s,
    };
    let newest = buf.back().ok_or(StateError::Missing(what))?;
    let t_new = local(newest);
    if t_s >= t_new {
        let ahead = t_s - t_new;
        if ahead > f.max_extrapolation_s {
            return Err(StateError::TooOld {
                what,
                ahead_s: ahead,
                max_s: f.max_extrapolation_s,
            });
        }
        if ahead == 0.0 {
            return Ok(newest.value);
        }
        // Continue the last two samples' motion: holding the newest would lag by `ahead` ×
        // velocity (64 mm at 1.6 m/s and 40 ms), so a lone sample or one after a dropout is
        // not carried forward at all.
        let prev = buf
            .len()
            .checked_sub(2)
            .map(|i| &buf[i])
            .ok_or(StateError::Lone { what })?;
        let gap = t_new - local(prev);
        if !(gap > 0.0 && gap <= f.max_gap_s) {
            return Err(StateError::Gap {
                what,
                gap_s: gap,
                max_s: f.max_gap_s,
            });
        }
        return Ok(extrap(&prev.value, &newest.value, 1.0 + ahead / gap));
    }
    // First sample after t (times are monotonic in remote order; arrival nearly so).
    let after = buf
        .iter()
        .position(|s| local(s) > t_s)
        .unwrap_or(buf.len() - 1);
    if after == 0 {
        return Err(StateError::BeforeBuffer {
            what,
            behind_s: local(&buf[0]) - t_s,
        });
    }
    let (a, b) = (&buf[after - 1], &buf[after]);
    let (ta, tb) = (local(a), local(b));
    let gap = tb - ta;
    if gap > f.max_gap_s {
        return Err(StateError::Gap {
            what,
            gap_s: gap,
            max_s: f.max_gap_s,
        });
    }
    let u = if gap > 0.0 {
        ((t_s - ta) / gap).clamp(0.0, 1.0)
    } else {
        1.0
    };
    Ok(interp(&a.value, &b.value, u))
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::frames::attitude_from_euler;

    const F: Freshness = Freshness {
        max_extrapolation_s: 0.05,
        max_gap_s: 0.1,
    };

    fn yaw_of(q: &UnitQuaternion<f64>) -> f64 {
        q.euler_angles().2
    }

    #[test]
    fn empty_buffer_says_what_is_missing() {
        let b = VehicleStateBuffer::new();
        assert_eq!(
            b.attitude_at(1.0, None, F),
            Err(StateError::Missing("attitude"))
        );
        assert_eq!(
            b.position_at(1.0, None, F),
            Err(StateError::Missing("position"))
        );
    }

    #[test]
    fn slerps_attitude_and_lerps_position_between_samples() {
        let mut b = VehicleStateBuffer::new();
        // Remote clock = local + 100 s. Yaw 0° at local 1.00 s, 20° at 1.05 s.
        b.push_attitude(101.00, 1.003, attitude_from_euler(0.0, 0.0, 0.0));
        b.push_attitude(
            101.05,
            1.053,
            attitude_from_euler(0.0, 0.0, 20f64.to_radians()),
        );
        b.push_position(101.00, 1.003, Vector3::new(1.0, 2.0, -3.0));
        b.push_position(101.05, 1.053, Vector3::new(2.0, 2.0, -4.0));
        let q = b.attitude_at(1.01, Some(100.0), F).unwrap();
        assert!((yaw_of(&q) - 4f64.to_radians()).abs() < 1e-9);
        let p = b.position_at(1.04, Some(100.0), F).unwrap();
        assert!((p - Vector3::new(1.8, 2.0, -3.8)).norm() < 1e-9);
        // Without an offset the arrival times (3 ms late) are used instead.
        let q = b.attitude_at(1.013, None, F).unwrap();
        assert!((yaw_of(&q) - 4f64.to_radians()).abs() < 1e-9);
    }

    #[test]
    fn slerp_takes_the_short_way_through_180_degrees() {
        let mut b = VehicleStateBuffer::new();
        b.push_attitude(0.0, 0.0, attitude_from_euler(0.0, 0.0, 170f64.to_radians()));
        b.push_attitude(
            0.1,
            0.1,
            attitude_from_euler(0.0, 0.0, -170f64.to_radians()),
        );
        let q = b.attitude_at(0.05, Some(0.0), F).unwrap();
        assert!((yaw_of(&q).abs() - std::f64::consts::PI).abs() < 1e-9);
    }

    #[test]
    fn extrapolates_the_last_two_samples_briefly() {
        let mut b = VehicleStateBuffer::new();
        // Moving north at 2 m/s and yawing at 1 rad/s, samples every 20 ms.
        for k in 0..5 {
            let t = k as f64 * 0.02;
            b.push_position(t, t, Vector3::new(2.0 * t, 0.0, 0.0));
            b.push_attitude(t, t, attitude_from_euler(0.0, 0.0, 3.0 + t));
        }
        // 30 ms past the newest (0.08 s).
        let p = b.position_at(0.11, Some(0.0), F).unwrap();
        assert!((p - Vector3::new(0.22, 0.0, 0.0)).norm() < 1e-9, "{p:?}");
        // Through ±180° (3.11 rad wraps to −3.17): still the short way, at 1 rad/s.
        let q = b.attitude_at(0.2 - 0.05, Some(0.0), F);
        assert!(q.is_err(), "beyond 50 ms");
        let q = b.attitude_at(0.13, Some(0.0), F).unwrap();
        let want = attitude_from_euler(0.0, 0.0, 3.13);
        assert!(q.angle_to(&want) < 1e-9, "{}", q.angle_to(&want));
    }

    #[test]
    fn a_lone_sample_is_not_carried_forward_nor_one_after_a_dropout() {
        let mut b = VehicleStateBuffer::new();
        b.push_position(10.0, 10.0, Vector3::new(1.0, 0.0, 0.0));
        // Exactly at the sample: that is the state. After it: unknown motion.
        assert_eq!(
            b.position_at(10.0, Some(0.0), F).unwrap(),
            Vector3::new(1.0, 0.0, 0.0)
        );
        assert_eq!(
            b.position_at(10.04, Some(0.0), F),
            Err(StateError::Lone { what: "position" })
        );
        assert!(matches!(
            b.position_at(9.0, Some(0.0), F),
            Err(StateError::BeforeBuffer { .. })
        ));
        // A second sample 20 ms later: 40 ms past it is extrapolated (2 m/s).
        b.push_position(10.02, 10.02, Vector3::new(1.04, 0.0, 0.0));
        let p = b.position_at(10.06, Some(0.0), F).unwrap();
        assert!((p - Vector3::new(1.12, 0.0, 0.0)).norm() < 1e-9, "{p:?}");
        match b.position_at(10.2, Some(0.0), F) {
            Err(StateError::TooOld { ahead_s, .. }) => assert!((ahead_s - 0.18).abs() < 1e-9),
            other => panic!("{other:?}"),
        }
        // The next sample after a 0.3 s dropout (max gap 0.1 s): its motion is not known.
        b.push_position(10.32, 10.32, Vector3::new(1.6, 0.0, 0.0));
        assert!(matches!(
            b.position_at(10.33, Some(0.0), F),
            Err(StateError::Gap { .. })
        ));
    }

    #[test]
    fn refuses_to_interpolate_across_a_dropout() {
        let mut b = VehicleStateBuffer::new();
        b.push_position(0.0, 0.0, Vector3::zeros());
        b.push_position(0.5, 0.5, Vector3::x());
        assert!(matches!(
            b.position_at(0.25, Some(0.0), F),
            Err(StateError::Gap { .. })
        ));
    }

    #[test]
    fn duplicates_replace_reordered_samples_insert_and_history_is_bounded() {
        let mut b = VehicleStateBuffer::new();
        b.push_position(0.0, 0.0, Vector3::zeros());
        b.push_position(0.1, 0.1, Vector3::new(9.0, 9.0, 9.0));
        b.push_position(0.1, 0.1, Vector3::new(1.0, 0.0, 0.0)); // same stamp: replaces
        b.push_position(0.05, 0.12, Vector3::new(0.5, 0.0, 0.0)); // late datagram
        assert_eq!(b.len().1, 3);
        let p = b.position_at(0.075, Some(0.0), F).unwrap();
        assert!((p - Vector3::new(0.75, 0.0, 0.0)).norm() < 1e-9);
        for k in 0..500 {
            let t = 0.2 + k as f64 * 0.02;
            b.push_position(t, t, Vector3::zeros());
        }
        assert!(b.len().1 <= (HISTORY_S / 0.02) as usize + 2);
        // Autopilot reboot: its clock restarts near zero; old history is discarded.
        b.push_position(0.01, 10.2, Vector3::new(4.0, 0.0, 0.0));
        assert_eq!(b.len().1, 1);
    }
}
