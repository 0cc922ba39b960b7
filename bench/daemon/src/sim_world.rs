//! The mocked bench's one world: the Stewart mock's legs (through FK) move the deck, the renderer
//! draws it, the ToF mocks range it — so frames, ranges and FK truth agree. No paper equations.

use crhf_estimator::Pose;
use crhf_hw_mocks::device_state::{PoseArray, PoseWorld, TofReturn};
use crhf_hw_mocks::world::{DeckMotion, World};
use crhf_platform::stewart::Pose6;
use nalgebra::{Translation3, UnitQuaternion, Vector3};
use std::collections::VecDeque;
use std::sync::{Arc, Mutex};

/// Camera frame from the platform's home frame, for a camera `height_m` above the home top plate
/// looking straight down: x stays, y and z flip (the platform's z is up, the camera's down).
pub fn camera_from_home(height_m: f64) -> Pose {
    Pose::from_parts(
        Translation3::new(0.0, 0.0, height_m),
        UnitQuaternion::from_axis_angle(&Vector3::x_axis(), std::f64::consts::PI),
    )
}

/// The tag pose in the camera frame for a platform pose (relative to home): a level platform at
/// home under a level camera gives identity rotation and (0, 0, height) (docs/conventions.md).
pub fn tag_in_camera(camera_from_home: &Pose, platform: &Pose6) -> Pose {
    let flip = UnitQuaternion::from_axis_angle(&Vector3::x_axis(), std::f64::consts::PI);
    camera_from_home * platform.isometry() * Pose::from_parts(Translation3::identity(), flip)
}

/// How far past the newest platform report [`PlatformTrack::at`] carries the motion on (s).
pub const EXTRAPOLATE_S: f64 = 0.02;

/// Recent actual platform poses (mock time, pose), interpolated at any time.
#[derive(Debug, Default)]
pub struct PlatformTrack {
    hist: Mutex<VecDeque<(f64, PoseArray)>>,
}

impl PlatformTrack {
    /// Record where the platform is at `t_s`.
    pub fn push(&self, t_s: f64, pose: PoseArray) {
        let mut h = self.hist.lock().unwrap_or_else(|p| p.into_inner());
        if h.back().is_some_and(|b| b.0 >= t_s) {
            return;
        }
        h.push_back((t_s, pose));
        while h.len() > 2048 {
            h.pop_front();
        }
    }

    /// The pose at `t_s`: linear between the reports around it; past the newest, carried on at
    /// the last two reports' rate for up to [`EXTRAPOLATE_S`] (the Stewart mock reports every
    /// 2 ms; a frame rendered ahead of its exposure's end, or a reading asked for "now", would
    /// otherwise show the platform up to a report period ago — a lag the camera and the ToF mocks
    /// need not share); held beyond that and before the first.
    pub fn at(&self, t_s: f64) -> Pose6 {
        let h = self.hist.lock().unwrap_or_else(|p| p.into_inner());
        let i = h.partition_point(|r| r.0 <= t_s);
        let n = h.len();
        let a = match (i.checked_sub(1).and_then(|k| h.get(k)), h.get(i)) {
            (Some(a), Some(b)) if b.0 > a.0 => {
                let f = (t_s - a.0) / (b.0 - a.0);
                std::array::from_fn(|k| a.1[k] + f * (b.1[k] - a.1[k]))
            }
            (Some(b), None) if n >= 2 && b.0 > h[n - 2].0 => {
                let a = &h[n - 2];
                let f = (t_s - b.0).min(EXTRAPOLATE_S) / (b.0 - a.0);
                std::array::from_fn(|k| b.1[k] + f * (b.1[k] - a.1[k]))
            }
            (Some(a), _) => a.1,
            (None, Some(b)) => b.1,
            (None, None) => [0.0; 6],
        };
        Pose6::from_array(a)
    }
}

/// The deck motion the renderer sees: the tracked platform, viewed from the camera.
pub struct TrackedDeck {
    /// Where the platform is.
    pub track: Arc<PlatformTrack>,
    /// Home frame → camera frame.
    pub camera_from_home: Pose,
}

impl DeckMotion for TrackedDeck {
    fn pose(&self, t_s: f64) -> Pose {
        tag_in_camera(&self.camera_from_home, &self.track.at(t_s))
    }
}

/// The shared world: a hw-mocks [`World`] (whose motion may be a [`TrackedDeck`]) plus the track
/// the Stewart mock writes.
pub struct SimWorld {
    /// Scene, renderer, rig.
    pub world: World,
    /// Platform poses reported by the Stewart mock.
    pub track: Arc<PlatformTrack>,
    /// ToF latency and jitter (s): a reading sent at t was measured at t − latency ± jitter
    /// (the realistic bench; (0, 0) = measured when sent).
    pub tof_lag_s: (f64, f64),
    /// Frame stamps minus the true capture (mid-exposure) times (s): the synthetic driver's lag
    /// less the `camera.timestamp_offset_ms` the software takes off (0 = stamped right).
    pub camera_stamp_error_s: f64,
}

/// A number in [−1, 1] fixed by `sensor` and the µs of `t_s` (the jitter of one reading).
fn jitter_unit(sensor: u8, t_s: f64) -> f64 {
    let h = crhf_hw_mocks::range_model::mix(
        (t_s * 1e6).round() as i64 as u64 ^ ((sensor as u64) << 56),
    );
    (h >> 11) as f64 / (1u64 << 53) as f64 * 2.0 - 1.0
}

/// A shared handle, usable as the serial mocks' world (through `FkWorld`).
#[derive(Clone)]
pub struct SimWorldRef(pub Arc<SimWorld>);

impl SimWorldRef {
    /// When a reading stamped (sent) at `t_s` was measured.
    fn measured_at(&self, sensor: u8, t_s: f64) -> f64 {
        let (lat, jit) = self.0.tof_lag_s;
        if lat > 0.0 {
            t_s - lat - jit * jitter_unit(sensor, t_s)
        } else {
            t_s
        }
    }
}

impl PoseWorld for SimWorldRef {
    fn tof_range_m(&self, sensor: u8, t_s: f64) -> Option<f64> {
        self.tof_return(sensor, t_s).map(|r| r.range_m)
    }

    /// The footprint's return over the scene (the axis's exact range without one) and the
    /// strength the world's ToF model gives it (falling with distance and dark cells).
    fn tof_return(&self, sensor: u8, t_s: f64) -> Option<TofReturn> {
        let (range_m, strength) = self
            .0
            .world
            .noiseless_return(sensor, self.measured_at(sensor, t_s))?;
        Some(TofReturn {
            range_m,
            strength: Some(strength),
        })
    }

    fn platform_pose(&self, t_s: f64, _commanded: PoseArray, actual: PoseArray) {
        self.0.track.push(t_s, actual);
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn home_is_identity_at_the_camera_height() {
        let p = tag_in_camera(&camera_from_home(1.2), &Pose6::ZERO);
        assert!((p.translation.vector - Vector3::new(0.0, 0.0, 1.2)).norm() < 1e-12);
        assert!(p.rotation.angle() < 1e-12);
        // Heave up brings the deck closer to the camera.
        let up = Pose6::from_array([0.0, 0.0, 0.05, 0.0, 0.0, 0.0]);
        let p = tag_in_camera(&camera_from_home(1.2), &up);
        assert!((p.translation.z - 1.15).abs() < 1e-12);
    }

    #[test]
    fn track_interpolates_extrapolates_briefly_and_holds() {
        let t = PlatformTrack::default();
        assert_eq!(t.at(0.0).to_array(), [0.0; 6]);
        t.push(1.0, [0.0, 0.0, 0.01, 0.0, 0.0, 0.0]);
        t.push(2.0, [0.0, 0.0, 0.03, 0.0, 0.0, 0.0]);
        assert!((t.at(1.5).z - 0.02).abs() < 1e-12);
        assert!((t.at(0.5).z - 0.01).abs() < 1e-12);
        // Past the newest report: carried on at its rate for EXTRAPOLATE_S, then held.
        assert!((t.at(2.01).z - (0.03 + 0.02 * 0.01)).abs() < 1e-12);
        assert!((t.at(3.0).z - (0.03 + 0.02 * EXTRAPOLATE_S)).abs() < 1e-12);
        t.push(1.5, [0.0; 6]); // out of order: ignored
        assert!((t.at(1.5).z - 0.02).abs() < 1e-12);
    }
}
