//! A camera rig whose height above the calibration floor is set while the run goes on (the lift or
//! the person of a live ToF calibration): each move eases in and out, then settles with a decaying
//! wobble, as a rig on a stand does. No paper equations.

use crate::world::WorldError;
use std::sync::Mutex;

/// How the rig moves when told to.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct RigMotion {
    /// Travel speed, m/s (the move takes |Δh| / speed, at least `min_move_s`).
    pub speed_mps: f64,
    /// Shortest move, s.
    pub min_move_s: f64,
    /// Wobble amplitude after a move as a fraction of its length (capped by `max_wobble_m`).
    pub wobble_frac: f64,
    /// Largest wobble amplitude, m.
    pub max_wobble_m: f64,
    /// Wobble decay time constant, s.
    pub wobble_tau_s: f64,
    /// Wobble period, s.
    pub wobble_period_s: f64,
}

impl Default for RigMotion {
    /// 0.25 m/s, a 5 % wobble of at most 3 mm decaying in 0.12 s at 4 Hz.
    fn default() -> Self {
        RigMotion {
            speed_mps: 0.25,
            min_move_s: 0.1,
            wobble_frac: 0.05,
            max_wobble_m: 0.003,
            wobble_tau_s: 0.12,
            wobble_period_s: 0.25,
        }
    }
}

#[derive(Debug, Clone, Copy)]
struct Move {
    t0_s: f64,
    from_m: f64,
    to_m: f64,
    duration_s: f64,
    wobble_m: f64,
}

/// The rig's height over time: a history of moves, each started from wherever the rig was.
#[derive(Debug)]
pub struct MovableRig {
    start_m: f64,
    motion: RigMotion,
    moves: Mutex<Vec<Move>>,
}

impl MovableRig {
    /// A rig resting at `start_m` above the floor.
    pub fn new(start_m: f64, motion: RigMotion) -> Result<Self, WorldError> {
        for (field, v) in [
            ("rig.start_m", start_m),
            ("rig.speed_mps", motion.speed_mps),
            ("rig.min_move_s", motion.min_move_s),
            ("rig.wobble_tau_s", motion.wobble_tau_s),
            ("rig.wobble_period_s", motion.wobble_period_s),
        ] {
            if !(v > 0.0 && v.is_finite()) {
                return Err(WorldError::BadRate { field, value: v });
            }
        }
        Ok(MovableRig {
            start_m,
            motion,
            moves: Mutex::new(Vec::new()),
        })
    }

    /// Start moving to `height_m` at time `t_s` (from where the rig is then). Moves are kept in
    /// time order: one stamped before the latest is started at the latest's time instead.
    pub fn move_to(&self, t_s: f64, height_m: f64) {
        if !(height_m > 0.0 && height_m.is_finite()) {
            return;
        }
        let mut moves = self.moves.lock().unwrap_or_else(|p| p.into_inner());
        let t0 = moves.last().map_or(t_s, |m| m.t0_s.max(t_s));
        let from = height_at(self.start_m, &moves, t0, &self.motion);
        let len = (height_m - from).abs();
        let m = &self.motion;
        moves.push(Move {
            t0_s: t0,
            from_m: from,
            to_m: height_m,
            duration_s: (len / m.speed_mps).max(m.min_move_s),
            wobble_m: (m.wobble_frac * len).min(m.max_wobble_m),
        });
    }

    /// Height above the floor at `t_s`.
    pub fn height(&self, t_s: f64) -> f64 {
        let moves = self.moves.lock().unwrap_or_else(|p| p.into_inner());
        height_at(self.start_m, &moves, t_s, &self.motion)
    }

    /// When the latest move has settled to within 0.1 mm (its start when there is none).
    pub fn settled_at(&self) -> f64 {
        let moves = self.moves.lock().unwrap_or_else(|p| p.into_inner());
        moves.last().map_or(0.0, |m| {
            let ratio = (m.wobble_m / 1e-4).max(1.0);
            m.t0_s + m.duration_s + self.motion.wobble_tau_s * ratio.ln()
        })
    }
}

fn height_at(start_m: f64, moves: &[Move], t_s: f64, motion: &RigMotion) -> f64 {
    let i = moves.partition_point(|m| m.t0_s <= t_s);
    match i.checked_sub(1).and_then(|k| moves.get(k)) {
        None => start_m,
        Some(m) => m.at(t_s, motion),
    }
}

impl Move {
    fn at(&self, t_s: f64, motion: &RigMotion) -> f64 {
        let dt = t_s - self.t0_s;
        if dt < self.duration_s {
            // Ease in and out: half a cosine.
            let f = (dt / self.duration_s).clamp(0.0, 1.0);
            let s = 0.5 * (1.0 - (std::f64::consts::PI * f).cos());
            return self.from_m + (self.to_m - self.from_m) * s;
        }
        let tail = dt - self.duration_s;
        let dir = (self.to_m - self.from_m).signum();
        self.to_m
            + dir
                * self.wobble_m
                * (-tail / motion.wobble_tau_s).exp()
                * (std::f64::consts::TAU * tail / motion.wobble_period_s).sin()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_move_travels_then_settles_at_the_target() {
        let rig = MovableRig::new(0.5, RigMotion::default()).unwrap();
        assert_eq!(rig.height(3.0), 0.5);
        rig.move_to(1.0, 0.6);
        assert_eq!(rig.height(0.5), 0.5, "the past does not change");
        assert!(
            (rig.height(1.0) - 0.5).abs() < 1e-12,
            "continuous at the start"
        );
        let mid = rig.height(1.2);
        assert!(mid > 0.52 && mid < 0.58, "half-way: {mid}");
        // 0.1 m at 0.25 m/s = 0.4 s; then a wobble of at most 3 mm that dies out.
        let wob = (0..50)
            .map(|k| (rig.height(1.4 + k as f64 * 0.01) - 0.6).abs())
            .fold(0.0f64, f64::max);
        assert!(wob > 1e-4 && wob <= 0.003 + 1e-12, "wobble {wob}");
        let settled = rig.settled_at();
        assert!(settled > 1.4 && settled < 2.5, "{settled}");
        assert!((rig.height(settled + 0.01) - 0.6).abs() < 1.5e-4);
    }

    #[test]
    fn a_second_move_starts_from_where_the_rig_is() {
        let rig = MovableRig::new(1.0, RigMotion::default()).unwrap();
        rig.move_to(0.0, 2.0);
        let h = rig.height(1.0);
        rig.move_to(1.0, 0.5);
        assert!((rig.height(1.0) - h).abs() < 1e-12);
        assert!((rig.height(20.0) - 0.5).abs() < 1e-9);
        assert!(MovableRig::new(0.0, RigMotion::default()).is_err());
    }
}
