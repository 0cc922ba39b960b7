//! The V4L2 frame source: open and negotiate through the `v4l` crate, then mmap streaming of our
//! own over its `v4l::v4l2` ioctl wrappers (poll with a timeout, the buffer's flags and timestamp
//! read as the driver set them, a stop that never panics). Capture runs on its own thread, which
//! turns a stall into an error within three frame periods and reopens the device with backoff;
//! the decisions (negotiation check, capture time, stall timeout and backoff, the reopen loop)
//! are the plain functions of [`super::negotiate`], [`super::timing`] and [`super::capture_loop`]
//! (docs/daemon.md, "V4L2 camera"). No paper equations.

use super::capture_loop::{self, FrameStream, Step};
use super::formats::{convert, CameraFormat, FormatError};
use super::negotiate::{self, Negotiated, Wanted};
use super::timing::{self, BufferStamp, CaptureBasis, StampPolicy};
use crate::{CapturedFrame, DeviceError, DeviceErrorKind, FrameSource};
use crhf_clock::SharedClock;
use futures::future::BoxFuture;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;
use std::time::{Duration, Instant};
use tokio::sync::mpsc;
use v4l::capability::Flags as CapFlags;
use v4l::parameters::Capabilities as ParamCaps;
use v4l::v4l_sys::{v4l2_buffer, v4l2_requestbuffers};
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
    /// How long after the exposure's middle the timestamp used lies, where the driver does not
    /// say enough (`camera.timestamp_offset_ms`, in s; docs/daemon.md).
    pub timestamp_offset_s: f64,
}

impl V4l2Config {
    /// `path` at `width`×`height` `format`, `rate_hz`; 4 buffers, no timestamp offset.
    pub fn new(path: &str, format: CameraFormat, width: u32, height: u32, rate_hz: u32) -> Self {
        V4l2Config {
            path: path.to_string(),
            format,
            width,
            height,
            rate_hz,
            buffers: 4,
            timestamp_offset_s: 0.0,
        }
    }

    /// The device's name in errors and logs: `v4l2:PATH`.
    pub fn name(&self) -> String {
        format!("v4l2:{}", self.path)
    }

    fn wanted(&self) -> Wanted {
        Wanted {
            format: self.format,
            width: self.width,
            height: self.height,
            rate_hz: self.rate_hz,
        }
    }
}

/// `V4L2_CID_EXPOSURE_AUTO`.
const CID_EXPOSURE_AUTO: u32 = 0x009a_0901;
/// `V4L2_CID_EXPOSURE_ABSOLUTE` (units of 100 µs).
const CID_EXPOSURE_ABSOLUTE: u32 = 0x009a_0902;
/// `V4L2_EXPOSURE_MANUAL`, `V4L2_EXPOSURE_SHUTTER_PRIORITY`: a fixed exposure time.
const EXPOSURE_FIXED: [i64; 2] = [1, 2];
/// `V4L2_BUF_TYPE_VIDEO_CAPTURE`.
const BUF_TYPE_CAPTURE: u32 = 1;
/// `V4L2_MEMORY_MMAP`.
const MEMORY_MMAP: u32 = 1;

/// An opened device with the format the driver accepted.
pub struct Opened {
    /// The device.
    pub dev: Device,
    /// What the driver gave.
    pub got: Negotiated,
    /// The fixed exposure the driver reports (s), if any.
    pub exposure_s: Option<f64>,
}

/// Open `path` as a V4L2 capture device (its node exists, answers `VIDIOC_QUERYCAP`, captures
/// video and streams).
pub fn open_device(path: &str) -> Result<Device, DeviceError> {
    let name = format!("v4l2:{path}");
    let dev = Device::with_path(path).map_err(|e| {
        DeviceError::new(
            &name,
            DeviceErrorKind::Open,
            format!("cannot open {path}: {e}"),
        )
    })?;
    let caps = dev.query_caps().map_err(|e| {
        DeviceError::new(
            &name,
            DeviceErrorKind::Unsupported,
            format!("{path} is not a V4L2 device (VIDIOC_QUERYCAP: {e})"),
        )
    })?;
    if !caps.capabilities.contains(CapFlags::VIDEO_CAPTURE)
        || !caps.capabilities.contains(CapFlags::STREAMING)
    {
        return Err(DeviceError::new(
            &name,
            DeviceErrorKind::Unsupported,
            format!(
                "{path} ({}, driver {}) cannot stream video capture (capabilities {})",
                caps.card, caps.driver, caps.capabilities
            ),
        ));
    }
    Ok(dev)
}

/// Read back the current format and frame interval.
pub fn current(dev: &Device, name: &str) -> Result<Negotiated, DeviceError> {
    let fmt = dev.format().map_err(|e| {
        DeviceError::new(
            name,
            DeviceErrorKind::Unsupported,
            format!("VIDIOC_G_FMT: {e} (not a video capture node?)"),
        )
    })?;
    let interval = dev.params().ok().and_then(|p| {
        (p.capabilities.contains(ParamCaps::TIME_PER_FRAME)
            && p.interval.numerator > 0
            && p.interval.denominator > 0)
            .then_some((p.interval.numerator, p.interval.denominator))
    });
    Ok(Negotiated {
        fourcc: fourcc_bytes(fmt.fourcc),
        width: fmt.width,
        height: fmt.height,
        stride: fmt.stride,
        size_image: fmt.size,
        interval,
    })
}

fn fourcc_bytes(c: FourCC) -> [u8; 4] {
    c.repr
}

/// The fixed exposure time the driver reports (s): only under manual or shutter-priority
/// exposure, where `EXPOSURE_ABSOLUTE` is the exposure of every frame.
pub fn fixed_exposure_s(dev: &Device) -> Option<f64> {
    let int = |id| match dev.control(id).ok()?.value {
        v4l::control::Value::Integer(v) => Some(v),
        _ => None,
    };
    let mode = int(CID_EXPOSURE_AUTO)?;
    if !EXPOSURE_FIXED.contains(&mode) {
        return None;
    }
    let abs = int(CID_EXPOSURE_ABSOLUTE)?;
    (abs > 0).then_some(abs as f64 * 100e-6)
}

/// Open, set the configured format and rate, and check what the driver gave: a format the
/// pipeline cannot use is refused ([`DeviceErrorKind::Unsupported`], exit 69) naming both.
pub fn open_negotiated(cfg: &V4l2Config) -> Result<Opened, DeviceError> {
    let name = cfg.name();
    if !(cfg.timestamp_offset_s.is_finite() && cfg.timestamp_offset_s.abs() <= 1.0) {
        return Err(DeviceError::new(
            &name,
            DeviceErrorKind::Config,
            format!(
                "camera.timestamp_offset_ms = {} ms: must be finite and within ±1000 ms",
                cfg.timestamp_offset_s * 1e3
            ),
        ));
    }
    if cfg.width == 0 || cfg.height == 0 || cfg.rate_hz == 0 {
        return Err(DeviceError::new(
            &name,
            DeviceErrorKind::Config,
            format!(
                "camera {}x{} at {} Hz: width, height and rate must be positive",
                cfg.width, cfg.height, cfg.rate_hz
            ),
        ));
    }
    let dev = open_device(&cfg.path)?;
    let mut fmt = dev.format().map_err(|e| {
        DeviceError::new(
            &name,
            DeviceErrorKind::Unsupported,
            format!("VIDIOC_G_FMT: {e} (not a video capture node?)"),
        )
    })?;
    fmt.width = cfg.width;
    fmt.height = cfg.height;
    fmt.fourcc = FourCC::new(&cfg.format.fourcc());
    if let Err(e) = dev.set_format(&fmt) {
        // EBUSY: another process streams from it.
        return Err(redetail(
            DeviceError::from_io(&name, &e),
            format!("VIDIOC_S_FMT: {e}"),
        ));
    }
    if let Ok(mut p) = dev.params() {
        if p.capabilities.contains(ParamCaps::TIME_PER_FRAME) {
            p.interval = Fraction::new(1, cfg.rate_hz.max(1));
            if let Err(e) = dev.set_params(&p) {
                tracing::warn!(device = %name, "VIDIOC_S_PARM {} Hz: {e}", cfg.rate_hz);
            }
        }
    }
    let got = current(&dev, &name)?;
    negotiate::check(&cfg.wanted(), &got)
        .map_err(|why| DeviceError::new(&name, DeviceErrorKind::Unsupported, why))?;
    let exposure_s = fixed_exposure_s(&dev);
    Ok(Opened {
        dev,
        got,
        exposure_s,
    })
}

/// One dequeued buffer: where it is and what the driver said of it.
#[derive(Debug, Clone, Copy)]
pub struct Dequeued {
    /// Buffer index.
    pub index: usize,
    /// Bytes of data.
    pub bytesused: u32,
    /// `v4l2_buffer.flags`.
    pub flags: u32,
    /// The driver's timestamp (s), `None` when zero.
    pub stamp_s: Option<f64>,
    /// The driver's frame counter.
    pub sequence: u32,
}

/// mmap streaming over the raw ioctls: buffers queued, `STREAMON` at start; `STREAMOFF`, unmap
/// and free on drop, whose failures are logged, never panicked on (upstream `Stream::drop` does).
pub struct MmapStream {
    dev: Device,
    name: String,
    bufs: Vec<(*mut u8, usize)>,
    streaming: bool,
}

// SAFETY: the mapped buffers are owned by this stream alone and only read through `&self`.
unsafe impl Send for MmapStream {}

fn ioctl(
    dev: &Device,
    req: v4l::v4l2::vidioc::_IOC_TYPE,
    arg: *mut std::os::raw::c_void,
) -> std::io::Result<()> {
    // SAFETY: `arg` points at the struct `req` expects, owned by the caller for the call.
    unsafe { v4l::v4l2::ioctl(dev.handle().fd(), req, arg) }
}

fn zeroed_buffer() -> v4l2_buffer {
    // SAFETY: v4l2_buffer is a plain C struct (integers, a timeval, a union of integers and a
    // pointer) for which all-zero is valid.
    let mut b: v4l2_buffer = unsafe { std::mem::zeroed() };
    b.type_ = BUF_TYPE_CAPTURE;
    b.memory = MEMORY_MMAP;
    b
}

impl MmapStream {
    /// Request `count` buffers, map and queue them, start streaming.
    pub fn start(dev: Device, name: &str, count: u32) -> Result<Self, DeviceError> {
        let io = |what: &str, e: std::io::Error| {
            redetail(DeviceError::from_io(name, &e), format!("{what}: {e}"))
        };
        // SAFETY: as zeroed_buffer.
        let mut req: v4l2_requestbuffers = unsafe { std::mem::zeroed() };
        req.count = count.max(2);
        req.type_ = BUF_TYPE_CAPTURE;
        req.memory = MEMORY_MMAP;
        ioctl(
            &dev,
            v4l::v4l2::vidioc::VIDIOC_REQBUFS,
            &mut req as *mut _ as *mut _,
        )
        .map_err(|e| io("VIDIOC_REQBUFS", e))?;
        let mut s = MmapStream {
            dev,
            name: name.to_string(),
            bufs: Vec::new(),
            streaming: false,
        };
        for index in 0..req.count {
            let mut b = zeroed_buffer();
            b.index = index;
            ioctl(
                &s.dev,
                v4l::v4l2::vidioc::VIDIOC_QUERYBUF,
                &mut b as *mut _ as *mut _,
            )
            .map_err(|e| io("VIDIOC_QUERYBUF", e))?;
            // SAFETY: maps the buffer the driver just described; unmapped in Drop.
            let ptr = unsafe {
                v4l::v4l2::mmap(
                    std::ptr::null_mut(),
                    b.length as usize,
                    libc::PROT_READ | libc::PROT_WRITE,
                    libc::MAP_SHARED,
                    s.dev.handle().fd(),
                    b.m.offset as libc::off_t,
                )
            }
            .map_err(|e| io("mmap", e))?;
            s.bufs.push((ptr as *mut u8, b.length as usize));
        }
        for index in 0..s.bufs.len() {
            s.queue(index)?;
        }
        let mut typ = BUF_TYPE_CAPTURE;
        ioctl(
            &s.dev,
            v4l::v4l2::vidioc::VIDIOC_STREAMON,
            &mut typ as *mut _ as *mut _,
        )
        .map_err(|e| io("VIDIOC_STREAMON", e))?;
        s.streaming = true;
        Ok(s)
    }

    /// Give buffer `index` back to the driver.
    pub fn queue(&mut self, index: usize) -> Result<(), DeviceError> {
        let mut b = zeroed_buffer();
        b.index = index as u32;
        ioctl(
            &self.dev,
            v4l::v4l2::vidioc::VIDIOC_QBUF,
            &mut b as *mut _ as *mut _,
        )
        .map_err(|e| {
            redetail(
                DeviceError::from_io(&self.name, &e),
                format!("VIDIOC_QBUF: {e}"),
            )
        })
    }

    /// Wait up to `timeout` for a filled buffer, looking at `stop` every 50 ms; `Ok(None)` on
    /// timeout or stop.
    pub fn dequeue(
        &mut self,
        timeout: Duration,
        stop: &AtomicBool,
    ) -> Result<Option<Dequeued>, DeviceError> {
        let until = Instant::now() + timeout;
        loop {
            if stop.load(Ordering::SeqCst) {
                return Ok(None);
            }
            let left = until.saturating_duration_since(Instant::now());
            if left.is_zero() {
                return Ok(None);
            }
            let slice = left.min(Duration::from_millis(50)).as_millis().max(1) as i32;
            let ready = match self.dev.handle().poll(libc::POLLIN, slice) {
                Ok(n) => n,
                Err(e) if e.kind() == std::io::ErrorKind::Interrupted => continue,
                Err(e) => return Err(DeviceError::from_io(&self.name, &e)),
            };
            if ready == 0 {
                continue;
            }
            let mut b = zeroed_buffer();
            match ioctl(
                &self.dev,
                v4l::v4l2::vidioc::VIDIOC_DQBUF,
                &mut b as *mut _ as *mut _,
            ) {
                Ok(()) => {}
                // Readable but no buffer (POLLERR while not streaming): do not spin.
                Err(e) if e.kind() == std::io::ErrorKind::WouldBlock => {
                    std::thread::sleep(Duration::from_millis(2));
                    continue;
                }
                Err(e) => {
                    let kind = match e.raw_os_error() {
                        Some(libc::ENODEV) | Some(libc::EIO) | Some(libc::EPIPE) => {
                            DeviceErrorKind::Disconnected
                        }
                        _ => DeviceErrorKind::Io,
                    };
                    return Err(DeviceError::new(
                        &self.name,
                        kind,
                        format!("VIDIOC_DQBUF: {e}"),
                    ));
                }
            }
            let ts = b.timestamp.tv_sec as f64 + b.timestamp.tv_usec as f64 * 1e-6;
            return Ok(Some(Dequeued {
                index: b.index as usize,
                bytesused: b.bytesused,
                flags: b.flags,
                stamp_s: (ts > 0.0).then_some(ts),
                sequence: b.sequence,
            }));
        }
    }

    /// The data of a dequeued buffer (`bytesused` bytes, clamped to the mapping).
    pub fn data(&self, d: &Dequeued) -> &[u8] {
        match self.bufs.get(d.index) {
            // SAFETY: the mapping is `len` bytes and lives as long as `self`; the driver does not
            // write a dequeued buffer until it is queued again.
            Some(&(ptr, len)) => unsafe {
                std::slice::from_raw_parts(ptr, (d.bytesused as usize).min(len))
            },
            None => &[],
        }
    }
}

impl Drop for MmapStream {
    fn drop(&mut self) {
        if self.streaming {
            let mut typ = BUF_TYPE_CAPTURE;
            if let Err(e) = ioctl(
                &self.dev,
                v4l::v4l2::vidioc::VIDIOC_STREAMOFF,
                &mut typ as *mut _ as *mut _,
            ) {
                tracing::debug!(device = %self.name, "VIDIOC_STREAMOFF: {e}");
            }
        }
        for &(ptr, len) in &self.bufs {
            // SAFETY: each pair is a mapping made in `start` and not unmapped before.
            if let Err(e) = unsafe { v4l::v4l2::munmap(ptr as *mut _, len) } {
                tracing::debug!(device = %self.name, "munmap: {e}");
            }
        }
        // SAFETY: as zeroed_buffer.
        let mut req: v4l2_requestbuffers = unsafe { std::mem::zeroed() };
        req.type_ = BUF_TYPE_CAPTURE;
        req.memory = MEMORY_MMAP;
        let _ = ioctl(
            &self.dev,
            v4l::v4l2::vidioc::VIDIOC_REQBUFS,
            &mut req as *mut _ as *mut _,
        );
    }
}

/// The same device and kind, another detail.
fn redetail(e: DeviceError, detail: String) -> DeviceError {
    DeviceError::new(e.device(), e.kind(), detail)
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

/// An open V4L2 stream as the capture loop drives it: a stall of three frame periods, an I/O
/// error or a buffer that no longer fits the negotiated format ends it (the loop reopens).
struct V4l2Stream {
    s: MmapStream,
    name: String,
    format: CameraFormat,
    got: Negotiated,
    rate: f64,
    policy: StampPolicy,
    clock: SharedClock,
    first: bool,
    told: Option<(BufferStamp, CaptureBasis)>,
    corrupt: u64,
}

impl V4l2Stream {
    /// Start streaming `opened`.
    fn start(opened: Opened, cfg: &V4l2Config, clock: SharedClock) -> Result<Self, DeviceError> {
        let name = cfg.name();
        let Opened {
            dev,
            got,
            exposure_s,
        } = opened;
        let s = MmapStream::start(dev, &name, cfg.buffers)?;
        tracing::info!(device = %name, "streaming: driver gave {got}; exposure {}",
            exposure_s.map_or("auto (not reported)".to_string(), |e| format!("{:.2} ms", e * 1e3)));
        Ok(V4l2Stream {
            s,
            name,
            format: cfg.format,
            rate: got.rate_hz().unwrap_or(cfg.rate_hz.max(1) as f64),
            got,
            policy: StampPolicy {
                exposure_s,
                offset_s: cfg.timestamp_offset_s,
            },
            clock,
            first: true,
            told: None,
            corrupt: 0,
        })
    }
}

impl FrameStream for V4l2Stream {
    fn step(&mut self, stop: &AtomicBool) -> Result<Step, DeviceError> {
        let name = &self.name;
        let timeout = negotiate::stall_timeout(self.rate, self.first);
        let Some(d) = self.s.dequeue(timeout, stop)? else {
            if stop.load(Ordering::SeqCst) {
                return Ok(Step::Stopped);
            }
            return Err(DeviceError::new(
                name,
                DeviceErrorKind::Timeout,
                format!(
                    "no frame for {:.0} ms ({} frame periods at {:.1} Hz){}",
                    timeout.as_secs_f64() * 1e3,
                    negotiate::STALL_PERIODS,
                    self.rate,
                    if self.first { " after STREAMON" } else { "" }
                ),
            ));
        };
        let (mono_now, run_now) = (monotonic_s(), self.clock.now_s());
        if d.flags & timing::FLAG_ERROR != 0 {
            self.corrupt += 1;
            self.s.queue(d.index)?;
            return Ok(Step::Bad(DeviceError::new(
                name,
                DeviceErrorKind::Protocol,
                format!(
                    "driver flagged buffer {} corrupt ({} so far): dropped",
                    d.sequence, self.corrupt
                ),
            )));
        }
        let stamp = BufferStamp::from_flags(d.flags);
        let (t_s, basis) = timing::capture_time(stamp, d.stamp_s, mono_now, run_now, self.policy);
        if self.told != Some((stamp, basis)) {
            tracing::info!(device = %name, "timestamps: {stamp}; capture time = {}", basis.name());
            self.told = Some((stamp, basis));
        }
        let g = self.got;
        let image = convert(
            self.format,
            g.width,
            g.height,
            g.stride as usize,
            self.s.data(&d),
        );
        self.s.queue(d.index)?;
        match image {
            Ok(image) => {
                self.first = false;
                Ok(Step::Frame(CapturedFrame { t_s, image }))
            }
            // A raw buffer shorter than the format: the driver's format changed under us.
            Err(e @ FormatError::Short { .. }) => Err(DeviceError::new(
                name,
                DeviceErrorKind::Protocol,
                format!("{e}: the format changed; renegotiating"),
            )),
            Err(e) => Ok(Step::Bad(DeviceError::new(
                name,
                DeviceErrorKind::Protocol,
                e.to_string(),
            ))),
        }
    }
}

/// A V4L2 camera; capture runs on its own thread and reopens the device by itself.
pub struct V4l2Source {
    device: String,
    rx: mpsc::Receiver<Result<CapturedFrame, DeviceError>>,
    stop: Arc<AtomicBool>,
}

impl V4l2Source {
    /// Open and negotiate now (a missing device, or a format the pipeline cannot use, is an error
    /// here, exit 69), then capture on a thread. Afterwards a stall (three frame periods), a lost
    /// device or a changed format comes out of [`FrameSource::next_frame`] as an error — the
    /// daemon's health event — and the thread reopens with backoff (0.2 s doubling to 5 s, reset
    /// by a good frame); no frames, so no valid output, meanwhile.
    pub fn open(cfg: V4l2Config, clock: SharedClock) -> Result<Self, DeviceError> {
        let device = cfg.name();
        let first = open_negotiated(&cfg)?;
        let (tx, rx) = mpsc::channel(2);
        let stop = Arc::new(AtomicBool::new(false));
        let s2 = stop.clone();
        let name = device.clone();
        std::thread::Builder::new()
            .name("v4l2".into())
            .spawn(move || {
                // The first stream starts here, on the thread, so its failure is reported too.
                let mut first = Some(first);
                let open = || match first.take() {
                    Some(o) => V4l2Stream::start(o, &cfg, clock.clone()),
                    None => V4l2Stream::start(open_negotiated(&cfg)?, &cfg, clock.clone()),
                };
                capture_loop::run(&name, None, open, &tx, &s2)
            })
            .map_err(|e| DeviceError::new(&device, DeviceErrorKind::Open, e.to_string()))?;
        Ok(V4l2Source { device, rx, stop })
    }
}

impl Drop for V4l2Source {
    fn drop(&mut self) {
        self.stop.store(true, Ordering::SeqCst);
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

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_missing_device_is_unavailable_and_named() {
        let cfg = V4l2Config::new("/dev/crhf-no-such-video", CameraFormat::Yuyv, 640, 480, 30);
        let clock: SharedClock = Arc::new(crhf_clock::MonotonicClock::new());
        let e = V4l2Source::open(cfg, clock).err().unwrap();
        assert_eq!(e.kind(), DeviceErrorKind::Open);
        assert!(e.to_string().contains("/dev/crhf-no-such-video"), "{e}");
        assert_eq!(
            crhf_platform::KindedError::error_kind(&e),
            crhf_platform::ErrorKind::Unavailable
        );
    }

    #[test]
    fn a_bad_timestamp_offset_is_bad_input_before_the_device_is_opened() {
        for off in [f64::NAN, 2.0, f64::INFINITY] {
            let mut cfg = V4l2Config::new("/dev/null", CameraFormat::Yuyv, 640, 480, 30);
            cfg.timestamp_offset_s = off;
            let e = open_negotiated(&cfg).err().unwrap();
            assert_eq!(e.kind(), DeviceErrorKind::Config, "{e}");
            assert!(e.to_string().contains("timestamp_offset_ms"), "{e}");
        }
    }

    #[test]
    fn a_file_that_is_not_a_video_device_is_refused_as_unsupported() {
        let e = open_device("/dev/null").err().unwrap();
        assert_eq!(e.kind(), DeviceErrorKind::Unsupported, "{e}");
        assert!(e.to_string().contains("not a V4L2 device"), "{e}");
    }
}
