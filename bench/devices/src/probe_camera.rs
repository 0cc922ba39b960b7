//! `crhf probe camera v4l2:/dev/videoN`: what a V4L2 camera offers (formats, sizes, rates, as
//! `v4l2-ctl --list-formats-ext` shows them), then N frames grabbed with the daemon's own
//! streaming: the measured rate, the interval jitter, dropped frames, and the timestamp source
//! with the capture-time rule it selects (docs/daemon.md, "V4L2 camera"). No paper equations.

use crate::camera::negotiate::{self, fourcc_str, Negotiated};
use crate::camera::timing::{self, BufferStamp, StampClock, StampPolicy};
use crate::camera::{convert, CameraFormat};
use crate::{DeviceError, DeviceErrorKind};
use crhf_bridge::address::Address;
use std::fmt::Write as _;
use std::sync::atomic::AtomicBool;

/// `crhf probe camera`.
#[derive(clap::Args, Debug)]
pub struct CameraArgs {
    /// The camera: `v4l2:/dev/video0`.
    pub address: String,
    /// Frames to grab after the listing (0: list only).
    #[arg(long, default_value_t = 60)]
    pub frames: u32,
    /// Grab in this pixel format (GREY, YUYV, MJPG; default: the device's current format).
    #[arg(long)]
    pub format: Option<CameraFormat>,
    /// Grab at this width (with --height; default: the current size).
    #[arg(long, requires = "height")]
    pub width: Option<u32>,
    /// Grab at this height (with --width).
    #[arg(long, requires = "width")]
    pub height: Option<u32>,
    /// Ask for this frame rate (Hz; default: the current one).
    #[arg(long)]
    pub rate_hz: Option<u32>,
}

/// One grabbed frame as the driver handed it over.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Sample {
    /// `v4l2_buffer.flags`.
    pub flags: u32,
    /// The driver's timestamp (s), `None` when zero.
    pub stamp_s: Option<f64>,
    /// `CLOCK_MONOTONIC` at dequeue (s).
    pub dequeued_s: f64,
    /// The driver's frame counter.
    pub sequence: u32,
}

/// What the grabbed frames measure.
#[derive(Debug, Clone, PartialEq)]
pub struct Summary {
    /// Frames.
    pub frames: usize,
    /// The first frame's timestamp flags.
    pub stamp: BufferStamp,
    /// Whether the intervals are from the driver's timestamps (else from dequeue times).
    pub driver_times: bool,
    /// Frames per second over the whole grab.
    pub fps: f64,
    /// Mean frame interval (s).
    pub mean_interval_s: f64,
    /// Standard deviation of the intervals (s).
    pub jitter_sd_s: f64,
    /// Largest deviation of one interval from the mean (s).
    pub jitter_max_s: f64,
    /// Frames the sequence counter says were skipped.
    pub dropped: u64,
    /// Mean age of the driver's timestamp at dequeue (s), when it is on `CLOCK_MONOTONIC`.
    pub mean_age_s: Option<f64>,
}

/// Measure `samples` (at least two): intervals from the driver's monotonic timestamps when every
/// frame has a plausible one, else from the dequeue times.
pub fn summarize(samples: &[Sample]) -> Option<Summary> {
    if samples.len() < 2 {
        return None;
    }
    let stamp = BufferStamp::from_flags(samples[0].flags);
    let plausible = |s: &Sample| {
        BufferStamp::from_flags(s.flags).clock == StampClock::Monotonic
            && s.stamp_s
                .is_some_and(|t| (s.dequeued_s - t).abs() <= timing::IMPLAUSIBLE_AGE_S)
    };
    let driver_times = samples.iter().all(plausible);
    let times: Vec<f64> = samples
        .iter()
        .map(|s| {
            if driver_times {
                s.stamp_s.unwrap_or(s.dequeued_s)
            } else {
                s.dequeued_s
            }
        })
        .collect();
    let iv: Vec<f64> = times.windows(2).map(|w| w[1] - w[0]).collect();
    let n = iv.len() as f64;
    let mean = iv.iter().sum::<f64>() / n;
    let sd = (iv.iter().map(|d| (d - mean).powi(2)).sum::<f64>() / n).sqrt();
    let max = iv.iter().map(|d| (d - mean).abs()).fold(0.0, f64::max);
    let span = times[times.len() - 1] - times[0];
    let dropped = samples
        .windows(2)
        .map(|w| w[1].sequence.wrapping_sub(w[0].sequence).saturating_sub(1) as u64)
        .sum();
    let mean_age_s = driver_times.then(|| {
        samples
            .iter()
            .map(|s| s.dequeued_s - s.stamp_s.unwrap_or(s.dequeued_s))
            .sum::<f64>()
            / samples.len() as f64
    });
    Some(Summary {
        frames: samples.len(),
        stamp,
        driver_times,
        fps: if span > 0.0 { n / span } else { f64::INFINITY },
        mean_interval_s: mean,
        jitter_sd_s: sd,
        jitter_max_s: max,
        dropped,
        mean_age_s,
    })
}

/// The summary as the probe prints it, with the capture-time rule `exposure_s` selects.
pub fn summary_text(s: &Summary, exposure_s: Option<f64>) -> String {
    let mut o = String::new();
    let _ = writeln!(
        o,
        "grabbed {} frames: {:.2} fps (mean interval {:.2} ms, from {}), jitter sd {:.2} ms, max {:.2} ms, {} dropped by sequence",
        s.frames,
        s.fps,
        s.mean_interval_s * 1e3,
        if s.driver_times { "driver timestamps" } else { "dequeue times" },
        s.jitter_sd_s * 1e3,
        s.jitter_max_s * 1e3,
        s.dropped
    );
    let _ = writeln!(o, "timestamps: {}", s.stamp);
    if let Some(a) = s.mean_age_s {
        let _ = writeln!(o, "timestamp age at dequeue: {:.2} ms mean", a * 1e3);
    }
    let _ = writeln!(
        o,
        "exposure: {}",
        exposure_s.map_or("auto or not reported".to_string(), |e| format!(
            "{:.2} ms (fixed)",
            e * 1e3
        ))
    );
    // The rule the daemon applies to such buffers (docs/daemon.md, "Camera timestamps").
    let stamp_s = s.driver_times.then_some(1.0);
    let (_, basis) = timing::capture_time(
        s.stamp,
        stamp_s,
        1.0,
        1.0,
        StampPolicy {
            exposure_s,
            offset_s: 0.0,
        },
    );
    let _ = writeln!(o, "capture time in crhf: {}", basis.name());
    o
}

fn interval_text(f: &v4l::Fraction) -> String {
    if f.numerator == 0 || f.denominator == 0 {
        return "?".into();
    }
    let s = f.numerator as f64 / f.denominator as f64;
    format!("{s:.3}s ({:.3} fps)", 1.0 / s)
}

/// The formats, sizes and intervals of `dev`, in `v4l2-ctl --list-formats-ext`'s layout.
fn list_formats(dev: &v4l::Device) -> Result<String, std::io::Error> {
    use v4l::frameinterval::FrameIntervalEnum;
    use v4l::framesize::FrameSizeEnum;
    use v4l::video::Capture;
    let mut o = String::from("ioctl: VIDIOC_ENUM_FMT\n\tType: Video Capture\n\n");
    for (i, f) in dev.enum_formats()?.iter().enumerate() {
        let _ = writeln!(
            o,
            "\t[{i}]: '{}' ({})",
            fourcc_str(f.fourcc.repr),
            f.description
        );
        for size in dev.enum_framesizes(f.fourcc).unwrap_or_default() {
            match size.size {
                FrameSizeEnum::Discrete(d) => {
                    let _ = writeln!(o, "\t\tSize: Discrete {}x{}", d.width, d.height);
                    for iv in dev
                        .enum_frameintervals(f.fourcc, d.width, d.height)
                        .unwrap_or_default()
                    {
                        match iv.interval {
                            FrameIntervalEnum::Discrete(fr) => {
                                let _ =
                                    writeln!(o, "\t\t\tInterval: Discrete {}", interval_text(&fr));
                            }
                            FrameIntervalEnum::Stepwise(st) => {
                                let _ = writeln!(
                                    o,
                                    "\t\t\tInterval: Stepwise {} - {} with step {}",
                                    interval_text(&st.min),
                                    interval_text(&st.max),
                                    interval_text(&st.step)
                                );
                            }
                        }
                    }
                }
                FrameSizeEnum::Stepwise(st) => {
                    let _ = writeln!(o, "\t\tSize: Stepwise {st}");
                }
            }
        }
        o.push('\n');
    }
    Ok(o)
}

/// Run `crhf probe camera`.
pub fn run(a: CameraArgs) -> anyhow::Result<()> {
    let addr: Address = a.address.parse()?;
    let Address::V4l2 { path } = addr else {
        return Err(DeviceError::new(
            &a.address,
            DeviceErrorKind::Config,
            "not a camera address (expected v4l2:/dev/videoN)",
        )
        .into());
    };
    let name = format!("v4l2:{path}");
    let dev = crate::camera::v4l2::open_device(&path)?;
    if let Ok(c) = dev.query_caps() {
        println!(
            "{name}: card \"{}\", driver {}, bus {}",
            c.card, c.driver, c.bus
        );
    }
    match list_formats(&dev) {
        Ok(l) => print!("{l}"),
        Err(e) => println!("VIDIOC_ENUM_FMT: {e}"),
    }
    if a.frames == 0 {
        return Ok(());
    }
    let got = set_format(&dev, &name, &a)?;
    println!("negotiated: {got}");
    let exposure_s = crate::camera::v4l2::fixed_exposure_s(&dev);
    let format = CameraFormat::from_fourcc(got.fourcc);
    let rate = got.rate_hz().unwrap_or(30.0);
    let mut s = crate::camera::v4l2::MmapStream::start(dev, &name, 4)?;
    let stop = AtomicBool::new(false);
    let mut samples = Vec::new();
    let mut first_convert: Option<String> = None;
    for k in 0..a.frames.max(2) {
        let timeout = negotiate::stall_timeout(rate, k == 0);
        let d = s.dequeue(timeout, &stop)?.ok_or_else(|| {
            DeviceError::new(
                &name,
                DeviceErrorKind::Timeout,
                format!(
                    "no frame for {:.0} ms after {k} frames",
                    timeout.as_secs_f64() * 1e3
                ),
            )
        })?;
        samples.push(Sample {
            flags: d.flags,
            stamp_s: d.stamp_s,
            dequeued_s: monotonic_s(),
            sequence: d.sequence,
        });
        if first_convert.is_none() {
            first_convert = Some(match format {
                Some(f) => match convert(f, got.width, got.height, got.stride as usize, s.data(&d))
                {
                    Ok(_) => format!("{f} frames convert ({} bytes)", d.bytesused),
                    Err(e) => format!("{f} frame does not convert: {e}"),
                },
                None => format!(
                    "{} is not a format crhf converts (GREY, YUYV, MJPG)",
                    fourcc_str(got.fourcc)
                ),
            });
        }
        s.queue(d.index)?;
    }
    if let Some(c) = first_convert {
        println!("{c}");
    }
    if let Some(sum) = summarize(&samples) {
        print!("{}", summary_text(&sum, exposure_s));
    }
    Ok(())
}

/// Apply the flags (format, size, rate) that were given and read back what the driver took.
fn set_format(dev: &v4l::Device, name: &str, a: &CameraArgs) -> anyhow::Result<Negotiated> {
    use v4l::video::Capture;
    if a.format.is_some() || a.width.is_some() {
        let mut fmt = dev.format().map_err(|e| DeviceError::from_io(name, &e))?;
        if let Some(f) = a.format {
            fmt.fourcc = v4l::FourCC::new(&f.fourcc());
        }
        if let (Some(w), Some(h)) = (a.width, a.height) {
            (fmt.width, fmt.height) = (w, h);
        }
        dev.set_format(&fmt)
            .map_err(|e| DeviceError::from_io(name, &e))?;
    }
    if let Some(r) = a.rate_hz {
        if let Ok(mut p) = dev.params() {
            p.interval = v4l::Fraction::new(1, r.max(1));
            if let Err(e) = dev.set_params(&p) {
                println!("VIDIOC_S_PARM {r} Hz: {e}");
            }
        }
    }
    Ok(crate::camera::v4l2::current(dev, name)?)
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

#[cfg(test)]
mod tests {
    use super::*;
    use crate::camera::timing::{FLAG_TIMESTAMP_MONOTONIC, FLAG_TSTAMP_SRC_SOE};

    fn samples(stamps: &[f64], age: f64, flags: u32, seq: &[u32]) -> Vec<Sample> {
        stamps
            .iter()
            .zip(seq)
            .map(|(&t, &q)| Sample {
                flags,
                stamp_s: Some(t),
                dequeued_s: t + age,
                sequence: q,
            })
            .collect()
    }

    #[test]
    fn rate_jitter_and_drops_from_driver_timestamps() {
        // 30 Hz with one late frame (+4 ms, then -4 ms) and one frame skipped by sequence.
        let p = 1.0 / 30.0;
        let t = [0.0, p, 2.0 * p + 0.004, 3.0 * p, 5.0 * p, 6.0 * p];
        let s = samples(
            &t.map(|x| 100.0 + x),
            0.012,
            FLAG_TIMESTAMP_MONOTONIC | FLAG_TSTAMP_SRC_SOE,
            &[7, 8, 9, 10, 12, 13],
        );
        let sum = summarize(&s).unwrap();
        assert!(sum.driver_times);
        assert_eq!(sum.frames, 6);
        assert_eq!(sum.dropped, 1);
        assert!((sum.fps - 5.0 / (6.0 * p)).abs() < 1e-9, "{}", sum.fps);
        assert!((sum.mean_interval_s - 6.0 * p / 5.0).abs() < 1e-9);
        // The 2-period gap is the largest deviation: 2p - 1.2p = 0.8p.
        assert!(
            (sum.jitter_max_s - 0.8 * p).abs() < 1e-9,
            "{}",
            sum.jitter_max_s
        );
        assert!((sum.mean_age_s.unwrap() - 0.012).abs() < 1e-9);
        let text = summary_text(&sum, Some(0.01));
        assert!(
            text.contains("CLOCK_MONOTONIC, start of exposure"),
            "{text}"
        );
        assert!(text.contains("mid-exposure"), "{text}");
        assert!(summary_text(&sum, None).contains("driver timestamp - offset"));
    }

    #[test]
    fn without_usable_driver_stamps_the_dequeue_times_are_measured() {
        let mut s = samples(&[1.0, 1.1, 1.2], 0.0, 0, &[0, 1, 2]);
        for (k, x) in s.iter_mut().enumerate() {
            x.dequeued_s = 50.0 + 0.05 * k as f64;
        }
        let sum = summarize(&s).unwrap();
        assert!(!sum.driver_times);
        assert!((sum.fps - 20.0).abs() < 1e-9, "{}", sum.fps);
        assert!(sum.jitter_sd_s < 1e-9 && sum.mean_age_s.is_none());
        assert!(summary_text(&sum, None).contains("dequeue time - offset"));
        assert!(summarize(&s[..1]).is_none());
    }

    #[test]
    fn a_missing_device_is_unavailable_naming_its_path() {
        let e = run(CameraArgs {
            address: "v4l2:/dev/crhf-no-camera".into(),
            frames: 3,
            format: None,
            width: None,
            height: None,
            rate_hz: None,
        })
        .unwrap_err();
        let d = e.downcast_ref::<DeviceError>().unwrap();
        assert_eq!(d.kind(), DeviceErrorKind::Open);
        assert!(e.to_string().contains("/dev/crhf-no-camera"), "{e}");
    }
}
