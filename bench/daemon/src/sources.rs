//! Frame sources behind [`FrameSource`]: the renderer over the shared mock world (paced on the run
//! clock), and a replay of a run directory's frames. V4L2 lives in `crhf_devices::camera`. No paper equations.

use super::sim_world::SimWorld;
use crhf_clock::SharedClock;
use crhf_devices::{CapturedFrame, DeviceError, DeviceErrorKind, FrameSource};
use crhf_runs::rundir::RunDir;
use futures::future::BoxFuture;
use std::sync::Arc;
use std::time::Duration;

/// Renders the shared world at `rate_hz` on the run clock: frame k captured (mid-exposure) at
/// t = k / rate and handed over when its exposure ends, as a sensor that reads out at once would
/// (the render starts early enough for that, on the platform track carried past its newest
/// report); late frames are skipped, not queued.
pub struct SyntheticSource {
    world: Arc<SimWorld>,
    clock: SharedClock,
    rate_hz: f64,
    next: u64,
    skipped: u64,
    /// Recent render times (s), newest last: how early the next render starts.
    renders: std::collections::VecDeque<f64>,
}

/// The longest lead a render is given before its frame's exposure ends (s): the platform track
/// carries the motion past its newest report (every 2 ms) for `sim_world::EXTRAPOLATE_S` (20 ms).
pub const MAX_RENDER_LEAD_S: f64 = 0.008;
/// Render times remembered for the lead.
const RENDER_HISTORY: usize = 32;

impl SyntheticSource {
    /// A source over `world` at `rate_hz`, frame 0 at the clock's next whole period.
    pub fn new(world: Arc<SimWorld>, clock: SharedClock, rate_hz: f64) -> Self {
        let next = (clock.now_s() * rate_hz).ceil().max(0.0) as u64;
        SyntheticSource {
            world,
            clock,
            rate_hz,
            next,
            skipped: 0,
            renders: std::collections::VecDeque::with_capacity(RENDER_HISTORY),
        }
    }

    /// How long before the exposure's end to start rendering: the slowest recent render and a
    /// quarter more, at most [`MAX_RENDER_LEAD_S`] (2 ms before the first).
    fn lead_s(&self) -> f64 {
        let slowest = self.renders.iter().copied().fold(0.0, f64::max);
        if self.renders.is_empty() {
            0.002
        } else {
            (1.25 * slowest).min(MAX_RENDER_LEAD_S)
        }
    }

    /// Frame slots skipped because rendering fell behind.
    pub fn skipped(&self) -> u64 {
        self.skipped
    }
}

impl FrameSource for SyntheticSource {
    fn device(&self) -> &str {
        "synthetic"
    }

    fn next_frame(&mut self) -> BoxFuture<'_, Result<CapturedFrame, DeviceError>> {
        Box::pin(async move {
            let now = self.clock.now_s();
            let due = (now * self.rate_hz).floor() as u64;
            if due > self.next {
                // Behind: the slots in between are gone (a camera does not wait for us either).
                self.skipped += due - self.next;
                self.next = due;
            }
            let k = self.next;
            self.next += 1;
            let t_s = k as f64 / self.rate_hz;
            // Captured (mid-exposure) at t_s, read out when the exposure ends.
            let ready_s = t_s + 0.5 * self.world.world.renderer().options().exposure_s;
            let lead = self.lead_s();
            let wait = ready_s - lead - self.clock.now_s();
            // Coarse waits on the runtime's timer (1 ms ticks), the last ones on the render
            // thread, which sleeps to within tens of µs.
            if wait > 0.002 {
                tokio::time::sleep(Duration::from_secs_f64(wait - 0.0015)).await;
            }
            let (world, clock) = (self.world.clone(), self.clock.clone());
            let (image, render_s) = tokio::task::spawn_blocking(move || {
                // (At most a quarter second at a time: a run clock stepped back must not hold
                // the camera.)
                let until = |t: f64| {
                    let d = t - clock.now_s();
                    if d > 0.0 {
                        std::thread::sleep(Duration::from_secs_f64(d.min(0.25)));
                    }
                    d
                };
                until(ready_s - lead);
                let started = std::time::Instant::now();
                let image = world.world.render_at(k, t_s);
                let render_s = started.elapsed().as_secs_f64();
                // Not before the exposure has ended.
                until(ready_s);
                (image, render_s)
            })
            .await
            .map_err(|e| DeviceError::new("synthetic", DeviceErrorKind::Io, e.to_string()))?;
            if self.renders.len() == RENDER_HISTORY {
                self.renders.pop_front();
            }
            self.renders.push_back(render_s);
            // Captured (mid-exposure) at t_s; stamped as the driver and the configured
            // `camera.timestamp_offset_ms` leave it.
            Ok(CapturedFrame {
                t_s: t_s + self.world.camera_stamp_error_s,
                image,
            })
        })
    }
}

/// Plays a run directory's frames back; with `realtime`, paced on the run clock at their recorded
/// times (offset to start now), otherwise as fast as they are asked for.
pub struct ReplaySource {
    run: Arc<RunDir>,
    clock: SharedClock,
    realtime: bool,
    next: usize,
    t0: Option<(f64, f64)>,
    name: String,
}

impl ReplaySource {
    /// Open `run` for playback.
    pub fn new(run: Arc<RunDir>, clock: SharedClock, realtime: bool) -> Self {
        let name = format!("replay:{}", run.path.display());
        ReplaySource {
            run,
            clock,
            realtime,
            next: 0,
            t0: None,
            name,
        }
    }
}

impl FrameSource for ReplaySource {
    fn device(&self) -> &str {
        &self.name
    }

    fn next_frame(&mut self) -> BoxFuture<'_, Result<CapturedFrame, DeviceError>> {
        Box::pin(async move {
            let Some(f) = self.run.frames.get(self.next).cloned() else {
                return Err(DeviceError::new(
                    &self.name,
                    DeviceErrorKind::Disconnected,
                    "end of recording",
                ));
            };
            self.next += 1;
            let (rec0, now0) = *self.t0.get_or_insert((f.t_s, self.clock.now_s()));
            let t_s = if self.realtime {
                let t = now0 + (f.t_s - rec0);
                let wait = t - self.clock.now_s();
                if wait > 0.0 {
                    tokio::time::sleep(Duration::from_secs_f64(wait)).await;
                }
                t
            } else {
                f.t_s
            };
            let run = self.run.clone();
            let image = tokio::task::spawn_blocking(move || run.load_frame(&f))
                .await
                .map_err(|e| DeviceError::new(&self.name, DeviceErrorKind::Io, e.to_string()))?
                .map_err(|e| DeviceError::new(&self.name, DeviceErrorKind::Io, e.to_string()))?;
            Ok(CapturedFrame { t_s, image })
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crhf_clock::MonotonicClock;
    use crhf_hw_mocks::world::{TagConfig, World, WorldConfig};

    /// A source over a static deck seen with an `exposure_s` exposure.
    fn source(exposure_s: f64, rate_hz: f64) -> (SyntheticSource, SharedClock) {
        let mut cfg = WorldConfig::default();
        cfg.render.exposure_s = exposure_s;
        let world = World::static_deck(&cfg, &TagConfig::default(), 1.0).unwrap();
        let sim = Arc::new(SimWorld {
            world,
            track: Default::default(),
            tof_lag_s: (0.0, 0.0),
            camera_stamp_error_s: 0.0,
        });
        let clock: SharedClock = Arc::new(MonotonicClock::new());
        (SyntheticSource::new(sim, clock.clone(), rate_hz), clock)
    }

    #[test]
    fn frames_come_at_their_slots_never_before_their_exposure_ends() {
        let rt = tokio::runtime::Builder::new_current_thread()
            .enable_time()
            .build()
            .unwrap();
        let (mut src, clock) = source(0.008, 50.0);
        rt.block_on(async {
            let mut last = None;
            for _ in 0..6 {
                let f = src.next_frame().await.unwrap();
                let now = clock.now_s();
                // Stamped at its slot (mid-exposure), handed over once the exposure has ended.
                let k = (f.t_s * 50.0).round();
                assert!((f.t_s - k / 50.0).abs() < 1e-12, "slot stamp {}", f.t_s);
                assert!(
                    now >= f.t_s + 0.004,
                    "handed over at {now}, capture {}",
                    f.t_s
                );
                if let Some(prev) = last {
                    assert!(f.t_s > prev, "stamps increase");
                }
                last = Some(f.t_s);
                assert!(f.image.width > 0);
            }
        });
        // The renders were timed for the next lead, within its cap.
        assert_eq!(src.renders.len(), 6);
        let lead = src.lead_s();
        assert!(lead > 0.0 && lead <= MAX_RENDER_LEAD_S, "lead {lead}");
    }
}
