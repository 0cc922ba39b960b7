//! Fly a profile through a platform controller: sample on the clock, command, record feedback;
//! any error stops the platform. No paper equations.

use crate::{DeviceError, PlatformController, PlatformFeedback};
use crhf_clock::Clock;
use crhf_platform::motion::Profile;
use crhf_platform::stewart::PlatformPose;
use std::time::Duration;

/// What was commanded and what came back.
#[derive(Debug, Clone, Default)]
pub struct FlightLog {
    /// (clock time, profile time, commanded pose).
    pub commanded: Vec<(f64, f64, PlatformPose)>,
    /// Feedback seen at each command tick (new ones only).
    pub feedback: Vec<PlatformFeedback>,
}

/// Fly `profile` from its start: command at `rate_hz`, profile time from `clock` (missed ticks are
/// skipped, never replayed). On any error the platform is stopped and the error returned.
pub async fn fly(
    profile: &Profile,
    ctl: &mut dyn PlatformController,
    clock: &dyn Clock,
    rate_hz: f64,
    log: &mut FlightLog,
) -> Result<(), DeviceError> {
    let period = Duration::from_secs_f64(1.0 / rate_hz.clamp(1.0, 1000.0));
    let mut tick = tokio::time::interval(period);
    tick.set_missed_tick_behavior(tokio::time::MissedTickBehavior::Skip);
    let t_start = clock.now_s();
    let mut last_fb = f64::NEG_INFINITY;
    loop {
        tick.tick().await;
        let now = clock.now_s();
        let t = (now - t_start).min(profile.duration());
        let target = profile.sample(t);
        if let Err(e) = ctl.command(now, &target).await {
            tracing::error!("profile {:?} stopped at t = {t:.3} s: {e}", profile.name());
            let _ = ctl.stop().await;
            return Err(e);
        }
        log.commanded.push((now, t, target));
        if let Some(f) = ctl.feedback() {
            if f.t_s > last_fb {
                last_fb = f.t_s;
                log.feedback.push(f);
            }
        }
        if t >= profile.duration() {
            return Ok(());
        }
    }
}
