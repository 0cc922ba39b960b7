//! Opening devices by address, `sim:` included: a `sim:` address starts the hw-mocks device on a PTY
//! and connects the real driver to it, so simulated runs exercise the same bytes. No paper equations.

use super::{
    DeviceError, DeviceErrorKind, StewartDriver, StewartDriverConfig, TofConfig, TofDriver,
    TofProtocol,
};
use crate::benewake::DistanceUnit;
use crhf_bridge::address::Address;
use crhf_clock::{MonotonicClock, SharedClock};
use crhf_hw_mocks::device_state::{MockWorld, PoseWorld, SharedWorld};
use crhf_hw_mocks::stewart_mock::{StewartMock, StewartMockConfig};
use crhf_hw_mocks::tof_mock::{TofMock, TofMockConfig, TofWire};
use crhf_platform::stewart::geometry::Actuator;
use crhf_platform::stewart::{Pose6, Stewart};
use std::sync::{Arc, Mutex};

fn param<T: std::str::FromStr>(addr: &Address, name: &str, default: T) -> Result<T, DeviceError> {
    addr.sim_param(name)
        .map(|v| v.unwrap_or(default))
        .map_err(|e| DeviceError::new(addr.to_string(), DeviceErrorKind::Config, e.to_string()))
}

fn check_params(addr: &Address, known: &[&str]) -> Result<(), DeviceError> {
    if let Address::Sim { params, .. } = addr {
        for k in params.keys() {
            if !known.contains(&k.as_str()) {
                return Err(DeviceError::new(
                    addr.to_string(),
                    DeviceErrorKind::Config,
                    format!("unknown parameter {k:?} (known: {})", known.join(", ")),
                ));
            }
        }
    }
    Ok(())
}

/// Open a ToF sensor: `serial:PATH:BAUD` (protocol from `cfg`), or a simulated one:
/// `sim:benewake` / `sim:tfmini` / `sim:tfluna` / `sim:ascii` with `d_m` (range, default 1.5),
/// `hz`, `noise_m`, `dropout`, `unit` (cm|mm), `strength`, `seed`.
pub async fn open_range_sensor(
    addr: &Address,
    mut cfg: TofConfig,
    clock: SharedClock,
) -> Result<TofDriver<tokio_serial::SerialStream>, DeviceError> {
    match addr {
        Address::Serial { .. } => TofDriver::open(addr, cfg, clock).await,
        Address::Sim { kind, .. } => {
            check_params(
                addr,
                &[
                    "d_m", "hz", "noise_m", "dropout", "unit", "strength", "seed",
                ],
            )?;
            let d_m: f64 = param(addr, "d_m", 1.5)?;
            let unit: String = param(addr, "unit", "cm".to_string())?;
            let mut m = match kind.as_str() {
                "benewake" | "tfmini" | "tfluna" => {
                    cfg.protocol = TofProtocol::Benewake;
                    let max_range_m = if kind == "tfluna" { 8.0 } else { 12.0 };
                    cfg.max_range_m = max_range_m;
                    let mm = match unit.as_str() {
                        "cm" => false,
                        "mm" => true,
                        other => {
                            return Err(DeviceError::new(
                                addr.to_string(),
                                DeviceErrorKind::Config,
                                format!("unit {other:?} is not cm or mm"),
                            ))
                        }
                    };
                    cfg.unit = if mm {
                        DistanceUnit::Mm
                    } else {
                        DistanceUnit::Cm
                    };
                    let mut m = TofMockConfig::benewake(cfg.sensor);
                    m.wire = TofWire::Benewake {
                        mm,
                        strength: param(addr, "strength", 800u16)?,
                        max_range_m,
                    };
                    m
                }
                "ascii" => {
                    cfg.protocol = TofProtocol::Ascii;
                    TofMockConfig::ascii(cfg.sensor)
                }
                other => {
                    return Err(DeviceError::new(
                        addr.to_string(),
                        DeviceErrorKind::Unsupported,
                        format!(
                            "no simulated range sensor {other:?} (benewake, tfmini, tfluna, ascii)"
                        ),
                    ))
                }
            };
            m.rate_hz = param(addr, "hz", m.rate_hz)?;
            m.noise_sigma_m = param(addr, "noise_m", 0.0)?;
            m.dropout_prob = param(addr, "dropout", 0.0)?;
            m.seed = param(addr, "seed", m.seed)?;
            let mut ranges = [None; 4];
            ranges[(cfg.sensor as usize).clamp(1, 4) - 1] = Some(d_m);
            let world = SharedWorld::with_ranges(ranges);
            let mock = TofMock::spawn(m, world, MonotonicClock::new()).map_err(|e| {
                DeviceError::new(addr.to_string(), DeviceErrorKind::Open, e.to_string())
            })?;
            let port = Address::Serial {
                path: mock.path().to_string(),
                baud: 115_200,
            };
            let d = TofDriver::open(&port, cfg, clock).await?;
            Ok(d.keep_alive(Box::new(mock)))
        }
        other => Err(DeviceError::new(
            other.to_string(),
            DeviceErrorKind::Unsupported,
            "a range sensor needs a serial: or sim: address",
        )),
    }
}

/// The mock controller's settings for a platform: home lengths and stroke from its geometry.
pub fn stewart_mock_config(stewart: &Stewart) -> StewartMockConfig {
    let home_mm = stewart.home_lengths().map(|l| l * 1000.0);
    let (min_mm, max_mm) = match &stewart.config().actuator {
        Actuator::Linear { min_mm, max_mm, .. } => (*min_mm, *max_mm),
        // A rotary platform's "length" is servo axis → joint: the rod ± horn bounds it.
        Actuator::Rotary {
            horn_mm, rod_mm, ..
        } => (rod_mm - horn_mm, rod_mm + horn_mm),
    };
    StewartMockConfig::new(home_mm, min_mm, max_mm)
}

/// Open a Stewart controller: `serial:PATH:BAUD`, or `sim:stewart` with `tau_s`, `rate_mm_s`,
/// `noise_mm` (the mock follows the platform's own geometry).
pub async fn open_stewart(
    addr: &Address,
    stewart: Stewart,
    cfg: StewartDriverConfig,
    clock: SharedClock,
) -> Result<StewartDriver, DeviceError> {
    match addr {
        Address::Serial { .. } => StewartDriver::open(addr, stewart, cfg, clock).await,
        Address::Sim { kind, .. } if kind == "stewart" => {
            check_params(addr, &["tau_s", "rate_mm_s", "noise_mm", "home_offset_mm"])?;
            let mut m = stewart_mock_config(&stewart);
            // A controller whose own home differs from the platform file's (probe tests).
            let off = param(addr, "home_offset_mm", 0.0)?;
            m.home_mm = m.home_mm.map(|h| h + off);
            m.tau_s = param(addr, "tau_s", m.tau_s)?;
            m.rate_limit_mm_s = param(addr, "rate_mm_s", m.rate_limit_mm_s)?;
            m.noise_mm = param(addr, "noise_mm", m.noise_mm)?;
            let world: Arc<dyn MockWorld> = SharedWorld::with_ranges([None; 4]);
            let mock = StewartMock::spawn(m, world, MonotonicClock::new()).map_err(|e| {
                DeviceError::new(addr.to_string(), DeviceErrorKind::Open, e.to_string())
            })?;
            let port = Address::Serial {
                path: mock.path().to_string(),
                baud: 115_200,
            };
            let d = StewartDriver::open(&port, stewart, cfg, clock).await?;
            Ok(d.keep_alive(Box::new(mock)))
        }
        other => Err(DeviceError::new(
            other.to_string(),
            DeviceErrorKind::Unsupported,
            "a Stewart controller needs a serial: or sim:stewart address",
        )),
    }
}

/// Adapts a pose-based world (the renderer's) to the serial mocks: the Stewart mock's legs go through
/// forward kinematics (Newton from the previous pose) into platform poses.
pub struct FkWorld<W> {
    world: W,
    stewart: Stewart,
    last: Mutex<(Pose6, Pose6)>,
}

impl<W: PoseWorld> FkWorld<W> {
    /// Wrap `world` for a platform of geometry `stewart`.
    pub fn new(world: W, stewart: Stewart) -> Self {
        FkWorld {
            world,
            stewart,
            last: Mutex::new((Pose6::ZERO, Pose6::ZERO)),
        }
    }

    /// The wrapped world.
    pub fn inner(&self) -> &W {
        &self.world
    }
}

impl<W: PoseWorld> MockWorld for FkWorld<W> {
    fn tof_range_m(&self, sensor: u8, t_s: f64) -> Option<f64> {
        self.world.tof_range_m(sensor, t_s)
    }

    fn tof_return(&self, sensor: u8, t_s: f64) -> Option<crhf_hw_mocks::device_state::TofReturn> {
        self.world.tof_return(sensor, t_s)
    }

    fn platform_legs(&self, t_s: f64, commanded_m: [f64; 6], actual_m: [f64; 6]) {
        let mut last = self.last.lock().unwrap_or_else(|p| p.into_inner());
        let solve = |legs: &[f64; 6], guess: &Pose6| {
            self.stewart
                .fk(legs, guess)
                .or_else(|_| self.stewart.fk(legs, &Pose6::ZERO))
                .map(|s| s.pose)
                .unwrap_or(*guess)
        };
        let commanded = solve(&commanded_m, &last.0);
        let actual = solve(&actual_m, &last.1);
        *last = (commanded, actual);
        drop(last);
        self.world
            .platform_pose(t_s, commanded.to_array(), actual.to_array());
    }
}
