//! Device traits the daemon is written against (range source, platform controller, frame source),
//! their error kinds, and opening devices by address; they stamp on `crhf_clock`'s run clock. No
//! paper equations.

pub mod ascii_mm;
pub mod benewake;
pub mod camera;
pub mod fly;
pub mod probe;
#[cfg(feature = "v4l2")]
pub mod probe_camera;
pub mod sim;
pub mod stewart_driver;
pub mod stewart_proto;
pub mod tof;

use crhf_bridge::address::Address;
use crhf_platform::stewart::{PlatformPose, Pose6};
use futures::future::BoxFuture;
use std::fmt;

pub use stewart_driver::{
    DriverFault, PlatformFeedback, StewartDriver, StewartDriverConfig, StopTiming,
};
pub use stewart_proto::ControllerState;
pub use tof::{TofConfig, TofCounters, TofDriver, TofProtocol};
/// The serial port type the drivers own (re-exported so callers need no tokio-serial dependency).
pub use tokio_serial::SerialStream;

/// What kind of failure a device had, for generic code to react to.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum DeviceErrorKind {
    /// The address or configuration is unusable.
    Config,
    /// The device could not be opened.
    Open,
    /// A read or write failed.
    Io,
    /// The device went away (port closed, cable pulled).
    Disconnected,
    /// The device did not answer in time.
    Timeout,
    /// The device answered something the protocol does not allow.
    Protocol,
    /// The device (or our safety gate) refused a command.
    Rejected,
    /// The device is in a latched fault.
    Fault,
    /// This kind of device cannot be reached through that address.
    Unsupported,
}

impl fmt::Display for DeviceErrorKind {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(match self {
            DeviceErrorKind::Config => "bad configuration",
            DeviceErrorKind::Open => "cannot open",
            DeviceErrorKind::Io => "I/O error",
            DeviceErrorKind::Disconnected => "disconnected",
            DeviceErrorKind::Timeout => "timeout",
            DeviceErrorKind::Protocol => "protocol error",
            DeviceErrorKind::Rejected => "rejected",
            DeviceErrorKind::Fault => "fault",
            DeviceErrorKind::Unsupported => "unsupported",
        })
    }
}

/// A device failure: which device, what kind, and the detail.
#[derive(Debug, Clone, thiserror::Error)]
#[error("{device}: {kind}: {detail}")]
pub struct DeviceError {
    device: String,
    kind: DeviceErrorKind,
    detail: String,
}

/// A bad address or configuration is bad input; every other device failure means the device is
/// unavailable.
impl crhf_platform::KindedError for DeviceError {
    fn error_kind(&self) -> crhf_platform::ErrorKind {
        match self.kind {
            DeviceErrorKind::Config => crhf_platform::ErrorKind::BadInput,
            _ => crhf_platform::ErrorKind::Unavailable,
        }
    }
}

impl DeviceError {
    /// A new error for `device`.
    pub fn new(
        device: impl Into<String>,
        kind: DeviceErrorKind,
        detail: impl Into<String>,
    ) -> Self {
        DeviceError {
            device: device.into(),
            kind,
            detail: detail.into(),
        }
    }

    /// What kind of failure.
    pub fn kind(&self) -> DeviceErrorKind {
        self.kind
    }

    /// The device at fault (its name or address).
    pub fn device(&self) -> &str {
        &self.device
    }

    /// The detail message.
    pub fn detail(&self) -> &str {
        &self.detail
    }

    /// From an I/O error: broken pipes and EIO on a serial port mean the device went away.
    pub fn from_io(device: &str, e: &std::io::Error) -> Self {
        use std::io::ErrorKind as K;
        let kind = match e.kind() {
            K::BrokenPipe | K::UnexpectedEof | K::ConnectionReset | K::NotConnected => {
                DeviceErrorKind::Disconnected
            }
            _ if e.raw_os_error() == Some(5) => DeviceErrorKind::Disconnected, // EIO: PTY/USB gone
            K::TimedOut => DeviceErrorKind::Timeout,
            _ => DeviceErrorKind::Io,
        };
        DeviceError::new(device, kind, e.to_string())
    }
}

/// Why a range reading carries no distance (or that it does).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum RangeStatus {
    /// A valid distance.
    Valid,
    /// Signal below the strength floor, or the sensor's "weak" marker (0xFFFF / −1).
    Weak,
    /// Receiver saturated (distance −2, or strength 0xFFFF).
    Saturated,
    /// Ambient light flood (distance −4).
    AmbientFlood,
    /// Beyond the model's maximum range, or zero.
    OutOfRange,
    /// No valid reading for the no-data timeout (200 ms by default).
    NoData,
}

impl RangeStatus {
    /// Short name for logs and CSV.
    pub fn name(self) -> &'static str {
        match self {
            RangeStatus::Valid => "valid",
            RangeStatus::Weak => "weak",
            RangeStatus::Saturated => "saturated",
            RangeStatus::AmbientFlood => "ambient",
            RangeStatus::OutOfRange => "out_of_range",
            RangeStatus::NoData => "no_data",
        }
    }
}

/// One range sample, stamped with its arrival time.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct RangeReading {
    /// Arrival time of the frame's last byte on the monotonic clock (s).
    pub t_s: f64,
    /// Sensor number, 1..=4.
    pub sensor: u8,
    /// Distance (m); `None` unless `status` is `Valid`.
    pub distance_m: Option<f64>,
    /// Signal strength as the sensor reports it, where it does.
    pub strength: Option<u16>,
    /// Validity.
    pub status: RangeStatus,
}

/// A source of range readings (one ToF sensor).
pub trait RangeSource: Send {
    /// The device's name (its address).
    fn device(&self) -> &str;
    /// The next reading, valid or not; `NoData` readings come after the no-data timeout.
    ///
    /// Cancel-safe, and readings are stamped when read: once a call is dropped unfinished at
    /// clock time T, every reading returned afterwards is stamped T or later (the daemon's
    /// align stage relies on it to know a silent sensor has nothing older to deliver).
    fn next_reading(&mut self) -> BoxFuture<'_, Result<RangeReading, DeviceError>>;
    /// Bytes dropped and frames refused so far while resynchronising (`None`: not counted).
    fn resync_count(&self) -> Option<u64> {
        None
    }
    /// Open the same device again after it was lost (`None`: this source cannot be reopened).
    fn reopen(&self) -> Option<BoxFuture<'static, Result<Box<dyn RangeSource>, DeviceError>>> {
        None
    }
}

/// One camera frame with its capture time.
#[derive(Debug, Clone)]
pub struct CapturedFrame {
    /// Capture time on the monotonic clock (s).
    pub t_s: f64,
    /// The image.
    pub image: crhf_estimator::Image,
}

/// A source of camera frames (V4L2, the renderer, a replay).
pub trait FrameSource: Send {
    /// The device's name (its address).
    fn device(&self) -> &str;
    /// The next frame.
    fn next_frame(&mut self) -> BoxFuture<'_, Result<CapturedFrame, DeviceError>>;
}

/// A motion platform the host commands and reads back.
pub trait PlatformController: Send {
    /// The device's name (its address).
    fn device(&self) -> &str;
    /// Command a pose for time `t_s`; refused whole when out of limits, before anything is sent.
    fn command(
        &mut self,
        t_s: f64,
        target: &PlatformPose,
    ) -> BoxFuture<'_, Result<(), DeviceError>>;
    /// Move home (clears a latched fault) and wait until there.
    fn home(&mut self) -> BoxFuture<'_, Result<(), DeviceError>>;
    /// Stop and hold; latches a fault until `home`.
    fn stop(&mut self) -> BoxFuture<'_, Result<(), DeviceError>>;
    /// The latest feedback (measured legs and their FK pose), if any arrived.
    fn feedback(&self) -> Option<PlatformFeedback>;
    /// The FK pose of the latest feedback: the bench's ground truth.
    fn measured_pose(&self) -> Option<Pose6> {
        self.feedback().and_then(|f| f.pose)
    }
}

/// Open a serial port named by a `serial:` address (tokio-serial, 8N1, no flow control).
pub fn open_serial(addr: &Address) -> Result<tokio_serial::SerialStream, DeviceError> {
    use tokio_serial::SerialPortBuilderExt;
    match addr {
        Address::Serial { path, baud } => {
            use tokio_serial::SerialPort;
            let port = tokio_serial::new(path, *baud)
                .data_bits(tokio_serial::DataBits::Eight)
                .parity(tokio_serial::Parity::None)
                .stop_bits(tokio_serial::StopBits::One)
                .flow_control(tokio_serial::FlowControl::None)
                .open_native_async()
                .map_err(|e| {
                    DeviceError::new(addr.to_string(), DeviceErrorKind::Open, e.to_string())
                })?;
            // Whatever the device sent before we opened is stale: its arrival time is unknown.
            port.clear(tokio_serial::ClearBuffer::Input).map_err(|e| {
                DeviceError::new(addr.to_string(), DeviceErrorKind::Open, e.to_string())
            })?;
            Ok(port)
        }
        other => Err(DeviceError::new(
            other.to_string(),
            DeviceErrorKind::Unsupported,
            "not a serial: address",
        )),
    }
}
