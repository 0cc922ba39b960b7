//! The shared world state the serial mocks read and write: true ToF ranges for sensor k at time t,
//! and the Stewart platform's commanded and actual legs/pose. No paper equations.

use std::sync::{Arc, Mutex};

/// What the serial mocks need from the world. The renderer's world plugs in by implementing this.
pub trait MockWorld: Send + Sync {
    /// True range (m) along sensor `sensor`'s (1..=4) beam at world time `t_s`; `None` = no return.
    fn tof_range_m(&self, sensor: u8, t_s: f64) -> Option<f64>;

    /// The range and, where the world models it, the signal strength of that return (`None`:
    /// the mock's configured strength). Default: [`MockWorld::tof_range_m`], no strength.
    fn tof_return(&self, sensor: u8, t_s: f64) -> Option<TofReturn> {
        self.tof_range_m(sensor, t_s).map(TofReturn::range)
    }

    /// The Stewart mock reports, at each `$FB`, the legs it was told to reach and where they are (m).
    fn platform_legs(&self, _t_s: f64, _commanded_m: [f64; 6], _actual_m: [f64; 6]) {}
}

/// What a ToF sensor's beam returns: its range and, where the world models it, its strength.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct TofReturn {
    /// Range (m).
    pub range_m: f64,
    /// Signal strength the sensor reports (its units, 0..=65535); `None` = the mock's own.
    pub strength: Option<u16>,
}

impl TofReturn {
    /// A return of `range_m` without a modelled strength.
    pub fn range(range_m: f64) -> Self {
        Self {
            range_m,
            strength: None,
        }
    }
}

/// Platform pose relative to its home frame: x, y, z (m), roll, pitch, yaw (rad).
pub type PoseArray = [f64; 6];

/// A world that wants platform poses rather than legs (the renderer's). The bench wraps it with
/// forward kinematics (`crhf_devices::sim::FkWorld`) to make a [`MockWorld`].
pub trait PoseWorld: Send + Sync {
    /// True range (m) along sensor `sensor`'s beam at world time `t_s`; `None` = no return.
    fn tof_range_m(&self, sensor: u8, t_s: f64) -> Option<f64>;
    /// As [`MockWorld::tof_return`].
    fn tof_return(&self, sensor: u8, t_s: f64) -> Option<TofReturn> {
        self.tof_range_m(sensor, t_s).map(TofReturn::range)
    }
    /// The platform's commanded and actual (FK of the mock's legs) pose at `t_s`.
    fn platform_pose(&self, _t_s: f64, _commanded: PoseArray, _actual: PoseArray) {}
}

/// Last platform report: (time s, target legs, actual legs).
type LegsReport = (f64, [f64; 6], [f64; 6]);

/// The simplest world: settable ranges per sensor, and the last legs the platform reported.
#[derive(Debug, Default)]
pub struct SharedWorld {
    ranges: Mutex<[Option<f64>; 4]>,
    legs: Mutex<Option<LegsReport>>,
}

impl SharedWorld {
    /// Every sensor sees `range_m`.
    pub fn with_ranges(range_m: [Option<f64>; 4]) -> Arc<Self> {
        Arc::new(SharedWorld {
            ranges: Mutex::new(range_m),
            legs: Mutex::new(None),
        })
    }

    /// Set what sensor `sensor` (1..=4) sees from now on.
    pub fn set_range(&self, sensor: u8, range_m: Option<f64>) {
        if let Some(slot) = self
            .ranges
            .lock()
            .unwrap_or_else(|p| p.into_inner())
            .get_mut((sensor as usize).wrapping_sub(1))
        {
            *slot = range_m;
        }
    }

    /// The last (time, commanded, actual) legs (m) the platform mock reported.
    pub fn last_legs(&self) -> Option<(f64, [f64; 6], [f64; 6])> {
        *self.legs.lock().unwrap_or_else(|p| p.into_inner())
    }
}

impl MockWorld for SharedWorld {
    fn tof_range_m(&self, sensor: u8, _t_s: f64) -> Option<f64> {
        self.ranges
            .lock()
            .unwrap_or_else(|p| p.into_inner())
            .get((sensor as usize).wrapping_sub(1))
            .copied()
            .flatten()
    }

    fn platform_legs(&self, t_s: f64, commanded_m: [f64; 6], actual_m: [f64; 6]) {
        *self.legs.lock().unwrap_or_else(|p| p.into_inner()) = Some((t_s, commanded_m, actual_m));
    }
}

/// A world from a closure giving the range of sensor k at time t.
pub struct FnWorld<F>(pub F);

impl<F: Fn(u8, f64) -> Option<f64> + Send + Sync> MockWorld for FnWorld<F> {
    fn tof_range_m(&self, sensor: u8, t_s: f64) -> Option<f64> {
        (self.0)(sensor, t_s)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn shared_world_sets_and_reports() {
        let w = SharedWorld::with_ranges([Some(1.0), None, Some(2.0), Some(3.0)]);
        assert_eq!(w.tof_range_m(1, 0.0), Some(1.0));
        assert_eq!(w.tof_range_m(2, 0.0), None);
        w.set_range(2, Some(1.5));
        assert_eq!(w.tof_range_m(2, 0.0), Some(1.5));
        assert_eq!(w.tof_range_m(0, 0.0), None);
        assert_eq!(w.tof_range_m(5, 0.0), None);
        w.platform_legs(1.0, [0.5; 6], [0.4; 6]);
        assert_eq!(w.last_legs(), Some((1.0, [0.5; 6], [0.4; 6])));
        let f = FnWorld(|k: u8, t: f64| Some(k as f64 + t));
        assert_eq!(f.tof_range_m(2, 0.5), Some(2.5));
    }
}
