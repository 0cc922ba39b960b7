//! Capture time of a V4L2 buffer: what its flags say about the driver's timestamp (clock and the
//! instant of the frame it marks) and the mapping onto the run clock, with the capture time at the
//! exposure's middle where the driver says enough and a configured offset otherwise
//! (docs/daemon.md, "Camera timestamps"). Plain functions, no ioctl. No paper equations.

use std::fmt;

/// `V4L2_BUF_FLAG_TIMESTAMP_MASK`.
pub const FLAG_TIMESTAMP_MASK: u32 = 0x0000_e000;
/// `V4L2_BUF_FLAG_TIMESTAMP_MONOTONIC`: the timestamp is on `CLOCK_MONOTONIC`.
pub const FLAG_TIMESTAMP_MONOTONIC: u32 = 0x0000_2000;
/// `V4L2_BUF_FLAG_TIMESTAMP_COPY`: the timestamp was copied from an output buffer.
pub const FLAG_TIMESTAMP_COPY: u32 = 0x0000_4000;
/// `V4L2_BUF_FLAG_TSTAMP_SRC_MASK`.
pub const FLAG_TSTAMP_SRC_MASK: u32 = 0x0007_0000;
/// `V4L2_BUF_FLAG_TSTAMP_SRC_SOE`: the timestamp marks the start of exposure.
pub const FLAG_TSTAMP_SRC_SOE: u32 = 0x0001_0000;
/// `V4L2_BUF_FLAG_ERROR`: the buffer is done but its data are corrupt.
pub const FLAG_ERROR: u32 = 0x0000_0040;

/// A driver timestamp further from "now" than this (either way) is not on this machine's
/// monotonic clock, whatever the flags say; the dequeue time is used instead (s).
pub const IMPLAUSIBLE_AGE_S: f64 = 1.0;

/// The clock a driver stamped a buffer on.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum StampClock {
    /// `CLOCK_MONOTONIC` (what every capture driver uses since Linux 3.10).
    Monotonic,
    /// Copied from elsewhere (mem2mem): not a capture time.
    Copy,
    /// Not said: not usable as a capture time.
    Unknown,
}

/// The instant of the frame the driver's timestamp marks.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum StampSource {
    /// Start of exposure (`TSTAMP_SRC_SOE`, e.g. uvcvideo).
    StartOfExposure,
    /// End of frame: the last line received (`TSTAMP_SRC_EOF`, the V4L2 default).
    EndOfFrame,
}

/// What a buffer's flags say about its timestamp.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct BufferStamp {
    /// Which clock.
    pub clock: StampClock,
    /// Which instant.
    pub source: StampSource,
}

impl BufferStamp {
    /// Read the timestamp type and source out of `v4l2_buffer.flags`.
    pub fn from_flags(flags: u32) -> Self {
        let clock = match flags & FLAG_TIMESTAMP_MASK {
            FLAG_TIMESTAMP_MONOTONIC => StampClock::Monotonic,
            FLAG_TIMESTAMP_COPY => StampClock::Copy,
            _ => StampClock::Unknown,
        };
        let source = if flags & FLAG_TSTAMP_SRC_MASK == FLAG_TSTAMP_SRC_SOE {
            StampSource::StartOfExposure
        } else {
            StampSource::EndOfFrame
        };
        BufferStamp { clock, source }
    }
}

impl fmt::Display for BufferStamp {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        let clock = match self.clock {
            StampClock::Monotonic => "CLOCK_MONOTONIC",
            StampClock::Copy => "copied (not a capture time)",
            StampClock::Unknown => "unknown clock (not a capture time)",
        };
        let source = match self.source {
            StampSource::StartOfExposure => "start of exposure",
            StampSource::EndOfFrame => "end of frame",
        };
        write!(f, "{clock}, {source}")
    }
}

/// How a frame's capture time was found.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum CaptureBasis {
    /// Start-of-exposure timestamp plus half the exposure the driver reports: the exposure's
    /// middle, as the driver says it.
    MidExposure,
    /// The driver's monotonic timestamp minus `camera.timestamp_offset_ms`.
    DriverOffset,
    /// No usable driver timestamp: the dequeue time minus `camera.timestamp_offset_ms`.
    ArrivalOffset,
}

impl CaptureBasis {
    /// Short name, as logs and the probe print it.
    pub fn name(self) -> &'static str {
        match self {
            CaptureBasis::MidExposure => "mid-exposure (driver SOE + exposure/2)",
            CaptureBasis::DriverOffset => "driver timestamp - offset",
            CaptureBasis::ArrivalOffset => "dequeue time - offset",
        }
    }
}

/// What is known beyond the buffer: the exposure the driver reports and the configured offset.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct StampPolicy {
    /// Exposure time (s), when the driver reports a fixed one (manual or shutter-priority
    /// exposure); `None` under auto exposure or when the control is missing.
    pub exposure_s: Option<f64>,
    /// `camera.timestamp_offset_ms` in seconds: how long after the exposure's middle the
    /// timestamp used lies (negative for a start-of-exposure stamp with unknown exposure).
    pub offset_s: f64,
}

/// The capture time on the run clock of a buffer stamped `stamp_s` (the driver's timestamp in
/// seconds, `None` when zero), dequeued when `CLOCK_MONOTONIC` read `mono_now_s` and the run clock
/// `run_now_s`. Never later than `run_now_s`.
pub fn capture_time(
    stamp: BufferStamp,
    stamp_s: Option<f64>,
    mono_now_s: f64,
    run_now_s: f64,
    policy: StampPolicy,
) -> (f64, CaptureBasis) {
    let usable = stamp_s.filter(|ts| {
        stamp.clock == StampClock::Monotonic
            && ts.is_finite()
            && (mono_now_s - ts).abs() <= IMPLAUSIBLE_AGE_S
    });
    let (mono_t, basis) = match (usable, stamp.source, policy.exposure_s) {
        (Some(ts), StampSource::StartOfExposure, Some(e)) if e.is_finite() && e >= 0.0 => {
            (ts + e / 2.0, CaptureBasis::MidExposure)
        }
        (Some(ts), _, _) => (ts - policy.offset_s, CaptureBasis::DriverOffset),
        (None, _, _) => (mono_now_s - policy.offset_s, CaptureBasis::ArrivalOffset),
    };
    let t = run_now_s - (mono_now_s - mono_t);
    (t.min(run_now_s), basis)
}

#[cfg(test)]
mod tests {
    use super::*;

    const NO_EXP: StampPolicy = StampPolicy {
        exposure_s: None,
        offset_s: 0.0,
    };

    #[test]
    fn flags_decode_as_the_kernel_defines_them() {
        // videodev2.h: MONOTONIC 0x2000, COPY 0x4000, SRC_SOE 0x10000, SRC_EOF 0.
        assert_eq!(
            BufferStamp::from_flags(0x2000 | 0x1 | 0x4),
            BufferStamp {
                clock: StampClock::Monotonic,
                source: StampSource::EndOfFrame
            }
        );
        assert_eq!(
            BufferStamp::from_flags(0x0001_2000),
            BufferStamp {
                clock: StampClock::Monotonic,
                source: StampSource::StartOfExposure
            }
        );
        assert_eq!(BufferStamp::from_flags(0x4000).clock, StampClock::Copy);
        assert_eq!(BufferStamp::from_flags(0).clock, StampClock::Unknown);
        // An unknown source value (reserved bits of the mask) is not start of exposure.
        assert_eq!(
            BufferStamp::from_flags(0x0002_2000).source,
            StampSource::EndOfFrame
        );
        assert_eq!(
            BufferStamp::from_flags(0x0001_2000).to_string(),
            "CLOCK_MONOTONIC, start of exposure"
        );
    }

    #[test]
    fn monotonic_stamp_maps_by_its_age_onto_the_run_clock() {
        let eof = BufferStamp::from_flags(FLAG_TIMESTAMP_MONOTONIC);
        // Dequeued at mono 1000.040, stamped 1000.000: 40 ms old; the run clock reads 5.0.
        let (t, b) = capture_time(eof, Some(1000.0), 1000.040, 5.0, NO_EXP);
        assert!((t - 4.960).abs() < 1e-9, "{t}");
        assert_eq!(b, CaptureBasis::DriverOffset);
        // The offset moves it back further.
        let pol = StampPolicy {
            exposure_s: None,
            offset_s: 0.010,
        };
        let (t, _) = capture_time(eof, Some(1000.0), 1000.040, 5.0, pol);
        assert!((t - 4.950).abs() < 1e-9, "{t}");
        // A known exposure does not apply to an end-of-frame stamp (readout is unknown).
        let pol = StampPolicy {
            exposure_s: Some(0.008),
            offset_s: 0.010,
        };
        let (t, b) = capture_time(eof, Some(1000.0), 1000.040, 5.0, pol);
        assert!((t - 4.950).abs() < 1e-9 && b == CaptureBasis::DriverOffset);
    }

    #[test]
    fn start_of_exposure_with_known_exposure_is_the_exposures_middle() {
        let soe = BufferStamp::from_flags(FLAG_TIMESTAMP_MONOTONIC | FLAG_TSTAMP_SRC_SOE);
        let pol = StampPolicy {
            exposure_s: Some(0.020),
            offset_s: 0.5, // ignored: the driver said enough
        };
        let (t, b) = capture_time(soe, Some(100.0), 100.050, 10.0, pol);
        // Exposure 100.000..100.020, middle 100.010, 40 ms before the dequeue.
        assert!((t - 9.960).abs() < 1e-9, "{t}");
        assert_eq!(b, CaptureBasis::MidExposure);
        // Unknown exposure: the stamp minus the (here negative) offset.
        let pol = StampPolicy {
            exposure_s: None,
            offset_s: -0.005,
        };
        let (t, b) = capture_time(soe, Some(100.0), 100.050, 10.0, pol);
        assert!((t - 9.955).abs() < 1e-9, "{t}");
        assert_eq!(b, CaptureBasis::DriverOffset);
    }

    #[test]
    fn unusable_stamps_fall_back_to_the_dequeue_time() {
        let pol = StampPolicy {
            exposure_s: Some(0.01),
            offset_s: 0.030,
        };
        for (flags, ts) in [
            (FLAG_TIMESTAMP_MONOTONIC, None),                 // zero timestamp
            (FLAG_TIMESTAMP_COPY, Some(99.99)),               // copied
            (0, Some(99.99)),                                 // unknown clock
            (FLAG_TIMESTAMP_MONOTONIC, Some(1.7e9)),          // realtime, not monotonic
            (FLAG_TIMESTAMP_MONOTONIC, Some(f64::NAN)),       // garbage
            (FLAG_TIMESTAMP_MONOTONIC | 0x10000, Some(50.0)), // 50 s old
        ] {
            let (t, b) = capture_time(BufferStamp::from_flags(flags), ts, 100.0, 7.0, pol);
            assert_eq!(b, CaptureBasis::ArrivalOffset, "{flags:#x} {ts:?}");
            assert!((t - 6.970).abs() < 1e-9, "{flags:#x} {ts:?}: {t}");
        }
    }

    #[test]
    fn capture_time_is_never_in_the_future() {
        let soe = BufferStamp::from_flags(FLAG_TIMESTAMP_MONOTONIC | FLAG_TSTAMP_SRC_SOE);
        let pol = StampPolicy {
            exposure_s: None,
            offset_s: -0.5,
        };
        let (t, _) = capture_time(soe, Some(100.0), 100.010, 3.0, pol);
        assert_eq!(t, 3.0);
    }
}
