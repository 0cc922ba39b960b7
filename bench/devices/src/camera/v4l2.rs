//! The V4L2 frame source (feature `v4l2`): mmap streaming through the `v4l` crate, the driver's
//! buffer timestamp as capture time, reconnect with backoff. Thin by design: it cannot run in CI.

use super::formats::{convert, CameraFormat};
use crate::{CapturedFrame, DeviceError, DeviceErrorKind, FrameSource};
use crhf_clock::SharedClock;
use futures::future::BoxFuture;
use std::time::Duration;
use tokio::sync::mpsc;
use v4l::buffer::Type;
use v4l::io::mmap::Stream;
use v4l::io::traits::CaptureStream;
use v4l::video::Capture;
use v4l::{Device, FourCC, Fraction};

/// What to open and negotiate.
#[derive(Debug, Clone, PartialEq)]
pub struct V4l2Config {
    /// Device path, e.g. `/dev/video0`.
    pub path: String,
    /// Pixel format.
    pub format: CameraFormat,
    /// Width (px).
    pub width: u32,
    /// Height (px).
    pub height: u32,
    /// Frame rate (Hz).
    pub rate_hz: u32,
    /// mmap buffers.
    pub buffers: u32,
}

/// A V4L2 camera; capture runs on its own thread and reconnects by itself.
pub struct V4l2Source {
    device: String,
    rx: mpsc::Receiver<Result<CapturedFrame, DeviceError>>,
    stop: std::sync::Arc<std::sync::atomic::AtomicBool>,
}

fn monotonic_s() -> f64 {
    let mut ts = libc::timespec {
        tv_sec: 0,
        tv_nsec: 0,
    };
    // SAFETY: clock_gettime writes one timespec we own.
    unsafe { libc::clock_gettime(libc::CLOCK_MONOTONIC, &mut ts) };
    ts.tv_sec as f64 + ts.tv_nsec as f64 * 1e-9
}

fn io_err(dev: &str, e: std::io::Error) -> DeviceError {
    DeviceError::from_io(dev, &e)
}

/// Open, negotiate, stream until an error; frames go to `tx`.
fn stream_once(
    cfg: &V4l2Config,
    clock: &SharedClock,
    tx: &mpsc::Sender<Result<CapturedFrame, DeviceError>>,
    stop: &std::sync::atomic::AtomicBool,
) -> Result<(), DeviceError> {
    let name = format!("v4l2:{}", cfg.path);
    let dev = Device::with_path(&cfg.path)
        .map_err(|e| DeviceError::new(&name, DeviceErrorKind::Open, e.to_string()))?;
    let mut fmt = dev.format().map_err(|e| io_err(&name, e))?;
    fmt.width = cfg.width;
    fmt.height = cfg.height;
    fmt.fourcc = FourCC::new(&cfg.format.fourcc());
    let fmt = dev.set_format(&fmt).map_err(|e| io_err(&name, e))?;
    if fmt.fourcc != FourCC::new(&cfg.format.fourcc())
        || (fmt.width, fmt.height) != (cfg.width, cfg.height)
    {
        return Err(DeviceError::new(
            &name,
            DeviceErrorKind::Config,
            format!(
                "driver offers {}x{} {}, config asks {}x{} {}",
                fmt.width, fmt.height, fmt.fourcc, cfg.width, cfg.height, cfg.format
            ),
        ));
    }
    let mut params = dev.params().map_err(|e| io_err(&name, e))?;
    params.interval = Fraction::new(1, cfg.rate_hz.max(1));
    let _ = dev.set_params(&params);
    let mut stream = Stream::with_buffers(&dev, Type::VideoCapture, cfg.buffers.max(2))
        .map_err(|e| io_err(&name, e))?;
    tracing::info!(device = %name, "streaming {}x{} {} at {} Hz", cfg.width, cfg.height, cfg.format, cfg.rate_hz);
    while !stop.load(std::sync::atomic::Ordering::SeqCst) {
        let (buf, meta) = stream.next().map_err(|e| io_err(&name, e))?;
        // The buffer timestamp is CLOCK_MONOTONIC at capture: map it onto the run clock.
        let ts = meta.timestamp.sec as f64 + meta.timestamp.usec as f64 * 1e-6;
        let age = if ts > 0.0 {
            (monotonic_s() - ts).max(0.0)
        } else {
            0.0
        };
        let t_s = clock.now_s() - age;
        let used = (meta.bytesused as usize).min(buf.len());
        let frame = convert(
            cfg.format,
            fmt.width,
            fmt.height,
            fmt.stride as usize,
            &buf[..used],
        )
        .map(|image| CapturedFrame { t_s, image })
        .map_err(|e| DeviceError::new(&name, DeviceErrorKind::Protocol, e.to_string()));
        if tx.blocking_send(frame).is_err() {
            return Ok(());
        }
    }
    Ok(())
}

impl V4l2Source {
    /// Start capturing; a lost device is reopened with backoff (0.2 s doubling to 5 s), logged,
    /// and the pipeline sees no frames (so no valid output) meanwhile.
    pub fn open(cfg: V4l2Config, clock: SharedClock) -> Result<Self, DeviceError> {
        let device = format!("v4l2:{}", cfg.path);
        let (tx, rx) = mpsc::channel(2);
        let stop = std::sync::Arc::new(std::sync::atomic::AtomicBool::new(false));
        let s2 = stop.clone();
        let name = device.clone();
        std::thread::Builder::new()
            .name("v4l2".into())
            .spawn(move || {
                let mut backoff = Duration::from_millis(200);
                while !s2.load(std::sync::atomic::Ordering::SeqCst) && !tx.is_closed() {
                    match stream_once(&cfg, &clock, &tx, &s2) {
                        Ok(()) => return,
                        Err(e) if e.kind() == DeviceErrorKind::Config => {
                            let _ = tx.blocking_send(Err(e));
                            return;
                        }
                        Err(e) => {
                            tracing::warn!(device = %name, "{e}; reconnecting in {:.1} s", backoff.as_secs_f64());
                            std::thread::sleep(backoff);
                            backoff = (backoff * 2).min(Duration::from_secs(5));
                        }
                    }
                }
            })
            .map_err(|e| DeviceError::new(&device, DeviceErrorKind::Open, e.to_string()))?;
        Ok(V4l2Source { device, rx, stop })
    }
}

impl Drop for V4l2Source {
    fn drop(&mut self) {
        self.stop.store(true, std::sync::atomic::Ordering::SeqCst);
    }
}

impl FrameSource for V4l2Source {
    fn device(&self) -> &str {
        &self.device
    }

    fn next_frame(&mut self) -> BoxFuture<'_, Result<CapturedFrame, DeviceError>> {
        Box::pin(async move {
            match self.rx.recv().await {
                Some(r) => r,
                None => Err(DeviceError::new(
                    &self.device,
                    DeviceErrorKind::Disconnected,
                    "capture thread ended",
                )),
            }
        })
    }
}
