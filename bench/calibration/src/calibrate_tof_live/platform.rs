//! `--use-platform` of the guided ToF calibration: heave steps of the Stewart platform carrying
//! the pads, ramped through the real driver and its safety gate. No paper equations.

use super::HeaveStepper;
use anyhow::Context;
use crhf_clock::SharedClock;
use crhf_daemon::config::DaemonConfig;
use crhf_devices::DeviceError;
use std::time::Duration;

/// `--use-platform`: the Stewart platform under the pads heaves by ramps the safety gate accepts
/// (half-cosine, peak 0.1 m/s), commanded at 50 Hz through the real driver.
pub struct StewartHeave {
    driver: crhf_devices::StewartDriver,
    clock: SharedClock,
    heave_m: f64,
    name: String,
}

impl StewartHeave {
    /// Over an open driver (homed first).
    pub async fn new(
        mut driver: crhf_devices::StewartDriver,
        clock: SharedClock,
    ) -> Result<Self, DeviceError> {
        driver.home_platform().await?;
        let name = format!(
            "platform {}",
            crhf_devices::PlatformController::device(&driver)
        );
        Ok(StewartHeave {
            driver,
            clock,
            heave_m: 0.0,
            name,
        })
    }
}

impl HeaveStepper for StewartHeave {
    fn name(&self) -> &str {
        &self.name
    }

    fn heave_to(
        &mut self,
        heave_m: f64,
    ) -> futures::future::BoxFuture<'_, Result<(), DeviceError>> {
        Box::pin(async move {
            use crhf_platform::stewart::{PlatformPose, Pose6};
            let (from, delta) = (self.heave_m, heave_m - self.heave_m);
            let dur = (delta.abs() * std::f64::consts::FRAC_PI_2 / 0.1).max(0.2);
            let t0 = self.clock.now_s();
            let mut tick = tokio::time::interval(Duration::from_millis(20));
            loop {
                tick.tick().await;
                let t = self.clock.now_s();
                let f = ((t - t0) / dur).min(1.0);
                let w = std::f64::consts::PI / dur;
                let (z, v, a) = if f < 1.0 {
                    let ph = std::f64::consts::PI * f;
                    (
                        from + delta * 0.5 * (1.0 - ph.cos()),
                        delta * 0.5 * w * ph.sin(),
                        delta * 0.5 * w * w * ph.cos(),
                    )
                } else {
                    (heave_m, 0.0, 0.0)
                };
                let axis = |z: f64| Pose6::from_array([0.0, 0.0, z, 0.0, 0.0, 0.0]);
                let target = PlatformPose {
                    pose: axis(z),
                    velocity: axis(v),
                    acceleration: axis(a),
                };
                self.driver.command_pose(t, &target).await?;
                // Hold the end pose a little longer: the controller must see commands until
                // it has settled (its watchdog trips after 500 ms without one while moving).
                if t - t0 >= dur + 0.4 {
                    break;
                }
            }
            self.heave_m = heave_m;
            Ok(())
        })
    }
}

/// The driver settings for heave steps: a patient ACK timeout (300 ms), since nothing here is
/// latency-critical and a loaded host must not fail a calibration on a late ACK.
pub(super) fn heave_driver_config() -> crhf_devices::StewartDriverConfig {
    crhf_devices::StewartDriverConfig {
        ack_timeout: Duration::from_millis(300),
        ..Default::default()
    }
}

pub(super) async fn open_platform_heave(
    cfg: &DaemonConfig,
    clock: SharedClock,
) -> anyhow::Result<Box<dyn HeaveStepper>> {
    let s = cfg
        .stewart
        .as_ref()
        .context("--use-platform needs a [stewart] section in the config")?;
    let geom = crhf_devices::probe::load_platform(s.platform.as_deref())?;
    let d = crhf_devices::sim::open_stewart(&s.address, geom, heave_driver_config(), clock.clone())
        .await
        .with_context(|| format!("stewart {}", s.address))?;
    Ok(Box::new(StewartHeave::new(d, clock).await?))
}
