//! Frame sources behind [`FrameSource`]: the renderer over the shared mock world (paced on the run
//! clock), and a replay of a run directory's frames. V4L2 lives in `crhf_devices::camera`. No paper equations.

use super::sim_world::SimWorld;
use crhf_clock::SharedClock;
use crhf_devices::{CapturedFrame, DeviceError, DeviceErrorKind, FrameSource};
use crhf_runs::rundir::RunDir;
use futures::future::BoxFuture;
use std::sync::Arc;
use std::time::Duration;

/// Renders the shared world at `rate_hz` on the run clock: frame k at t = k / rate, rendered once
/// its time has come (so the platform pose at t is known); late frames are skipped, not queued.
pub struct SyntheticSource {
    world: Arc<SimWorld>,
    clock: SharedClock,
    rate_hz: f64,
    next: u64,
    skipped: u64,
}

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
            // Capture happens at t_s; render a hair after so the platform track covers it.
            let wait = t_s + 0.002 - self.clock.now_s();
            if wait > 0.0 {
                tokio::time::sleep(Duration::from_secs_f64(wait)).await;
            }
            let world = self.world.clone();
            let image = tokio::task::spawn_blocking(move || world.world.render_at(k, t_s))
                .await
                .map_err(|e| DeviceError::new("synthetic", DeviceErrorKind::Io, e.to_string()))?;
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
