//! What the V4L2 driver gave against what the config asked, and whether the pipeline can use it
//! (docs/daemon.md, "Camera"); the stall timeout and the reopen backoff of the capture thread.
//! Plain functions and state, no ioctl. No paper equations.

use super::formats::CameraFormat;
use std::fmt;
use std::time::Duration;

/// What the driver reports after `VIDIOC_S_FMT` / `VIDIOC_S_PARM`.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Negotiated {
    /// Pixel format FourCC.
    pub fourcc: [u8; 4],
    /// Width (px).
    pub width: u32,
    /// Height (px).
    pub height: u32,
    /// Bytes per line (0: packed).
    pub stride: u32,
    /// Bytes of one image (0: not said).
    pub size_image: u32,
    /// Frame interval `numerator/denominator` s, when the driver reports one (`TIMEPERFRAME`).
    pub interval: Option<(u32, u32)>,
}

impl Negotiated {
    /// The frame rate the interval gives (Hz), when there is one.
    pub fn rate_hz(&self) -> Option<f64> {
        match self.interval {
            Some((n, d)) if n > 0 && d > 0 => Some(d as f64 / n as f64),
            _ => None,
        }
    }
}

impl fmt::Display for Negotiated {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(
            f,
            "{}x{} {} (stride {} B, image {} B)",
            self.width,
            self.height,
            fourcc_str(self.fourcc),
            self.stride,
            self.size_image
        )?;
        match self.rate_hz() {
            Some(r) => write!(f, " at {r:.2} Hz"),
            None => write!(f, ", frame rate not reported"),
        }
    }
}

/// A FourCC as text (`????` for bytes that are not printable).
pub fn fourcc_str(c: [u8; 4]) -> String {
    if c.iter().all(|b| b.is_ascii_graphic() || *b == b' ') {
        String::from_utf8_lossy(&c).into_owned()
    } else {
        format!("{:#010x}", u32::from_le_bytes(c))
    }
}

/// What the config asks for.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Wanted {
    /// Pixel format.
    pub format: CameraFormat,
    /// Width (px).
    pub width: u32,
    /// Height (px).
    pub height: u32,
    /// Frame rate (Hz).
    pub rate_hz: u32,
}

/// A driver rate this far below the one asked is refused: the stall guard, the Kalman filter's
/// timing and the target rate are set for the configured rate.
pub const MIN_RATE_FRACTION: f64 = 0.9;

/// Can the pipeline use what the driver gave? `Err` names every difference: another pixel format
/// (the converter would misread the bytes), another size (calib.toml is for the configured one),
/// a stride or image size too small for the rows, a rate under [`MIN_RATE_FRACTION`] of the one
/// asked. A higher rate is fine (the detector takes the latest frame); a driver that reports no
/// rate is accepted and measured.
pub fn check(want: &Wanted, got: &Negotiated) -> Result<(), String> {
    let mut why = Vec::new();
    if got.fourcc != want.format.fourcc() {
        why.push(format!(
            "pixel format {} instead of {}",
            fourcc_str(got.fourcc),
            want.format
        ));
    }
    if (got.width, got.height) != (want.width, want.height) {
        why.push(format!(
            "size {}x{} instead of {}x{} (calib.toml is for the configured size)",
            got.width, got.height, want.width, want.height
        ));
    }
    let row = match want.format {
        CameraFormat::Grey => Some(want.width as u64),
        CameraFormat::Yuyv => Some(2 * want.width as u64),
        CameraFormat::Mjpg => None,
    };
    if let (Some(row), true) = (row, why.is_empty()) {
        if got.stride != 0 && (got.stride as u64) < row {
            why.push(format!(
                "stride {} B is shorter than a row of {row} B",
                got.stride
            ));
        }
        let line = (got.stride as u64).max(row);
        if got.size_image != 0 && (got.size_image as u64) < line * want.height as u64 {
            why.push(format!(
                "image size {} B is less than {} rows of {line} B",
                got.size_image, want.height
            ));
        }
    }
    if want.format == CameraFormat::Yuyv && want.width % 2 == 1 {
        why.push(format!("YUYV needs an even width, not {}", want.width));
    }
    if let Some(r) = got.rate_hz() {
        if r < MIN_RATE_FRACTION * want.rate_hz as f64 {
            why.push(format!(
                "frame rate {r:.2} Hz instead of {} Hz",
                want.rate_hz
            ));
        }
    }
    if why.is_empty() {
        Ok(())
    } else {
        Err(format!(
            "the driver gave {got}, which the pipeline cannot use: {}; asked {}x{} {} at {} Hz \
             (`crhf probe camera` lists what the device offers)",
            why.join("; "),
            want.width,
            want.height,
            want.format,
            want.rate_hz
        ))
    }
}

/// Frame periods without a frame that make a stall.
pub const STALL_PERIODS: f64 = 3.0;
/// The shortest stall timeout whatever the rate (scheduling jitter on a loaded machine).
pub const STALL_FLOOR: Duration = Duration::from_millis(40);
/// Extra time allowed for the first frame after `STREAMON` (sensor start-up, auto exposure).
pub const FIRST_FRAME_GRACE: Duration = Duration::from_millis(1500);

/// How long the capture thread waits for a frame before it reports a stall: three frame periods
/// at `rate_hz` (the negotiated rate, else the configured one), floored at [`STALL_FLOOR`]; the
/// first frame of a stream gets [`FIRST_FRAME_GRACE`] more.
pub fn stall_timeout(rate_hz: f64, first_frame: bool) -> Duration {
    let rate = if rate_hz.is_finite() && rate_hz > 0.0 {
        rate_hz
    } else {
        1.0
    };
    let t = Duration::from_secs_f64(STALL_PERIODS / rate).max(STALL_FLOOR);
    if first_frame {
        t + FIRST_FRAME_GRACE
    } else {
        t
    }
}

/// The reopen backoff: 0.2 s doubling to 5 s after each failed attempt (open, negotiation, a
/// stall, an I/O error), back to 0.2 s once a reopened stream delivers a good frame.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Backoff {
    next: Duration,
}

/// The first reopen wait.
pub const BACKOFF_MIN: Duration = Duration::from_millis(200);
/// The longest reopen wait.
pub const BACKOFF_MAX: Duration = Duration::from_secs(5);

impl Default for Backoff {
    fn default() -> Self {
        Backoff { next: BACKOFF_MIN }
    }
}

impl Backoff {
    /// An attempt failed: how long to wait before the next one (and double it for after that).
    pub fn failed(&mut self) -> Duration {
        let wait = self.next;
        self.next = (self.next * 2).min(BACKOFF_MAX);
        wait
    }

    /// A good frame arrived: the next failure waits [`BACKOFF_MIN`] again.
    pub fn good_frame(&mut self) {
        self.next = BACKOFF_MIN;
    }

    /// The wait the next failure would get.
    pub fn peek(&self) -> Duration {
        self.next
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn want() -> Wanted {
        Wanted {
            format: CameraFormat::Yuyv,
            width: 640,
            height: 480,
            rate_hz: 30,
        }
    }

    fn gave() -> Negotiated {
        Negotiated {
            fourcc: *b"YUYV",
            width: 640,
            height: 480,
            stride: 1280,
            size_image: 614_400,
            interval: Some((1, 30)),
        }
    }

    #[test]
    fn what_was_asked_is_accepted() {
        assert_eq!(check(&want(), &gave()), Ok(()));
        // A higher rate, a padded stride, no rate reported, a near rate: all usable.
        for g in [
            Negotiated {
                interval: Some((1, 60)),
                ..gave()
            },
            Negotiated {
                stride: 1536,
                size_image: 1536 * 480,
                ..gave()
            },
            Negotiated {
                interval: None,
                ..gave()
            },
            Negotiated {
                interval: Some((1001, 30000)), // 29.97 Hz
                ..gave()
            },
            Negotiated {
                stride: 0,
                size_image: 0,
                ..gave()
            },
        ] {
            assert_eq!(check(&want(), &g), Ok(()), "{g}");
        }
    }

    #[test]
    fn what_the_pipeline_cannot_use_is_refused_with_the_reason() {
        let cases: [(Negotiated, &str); 5] = [
            (
                Negotiated {
                    fourcc: *b"MJPG",
                    ..gave()
                },
                "pixel format MJPG instead of YUYV",
            ),
            (
                Negotiated {
                    width: 1280,
                    height: 720,
                    stride: 2560,
                    ..gave()
                },
                "size 1280x720 instead of 640x480",
            ),
            (
                Negotiated {
                    stride: 640,
                    ..gave()
                },
                "stride 640 B is shorter than a row of 1280 B",
            ),
            (
                Negotiated {
                    size_image: 1280 * 479,
                    ..gave()
                },
                "image size 613120 B is less than 480 rows of 1280 B",
            ),
            (
                Negotiated {
                    interval: Some((1, 15)),
                    ..gave()
                },
                "frame rate 15.00 Hz instead of 30 Hz",
            ),
        ];
        for (g, phrase) in cases {
            let e = check(&want(), &g).unwrap_err();
            assert!(e.contains(phrase), "{e}");
            assert!(e.contains("the driver gave") && e.contains("asked 640x480 YUYV at 30 Hz"));
        }
        let odd = Wanted {
            width: 641,
            ..want()
        };
        let g = Negotiated {
            width: 641,
            stride: 1282,
            size_image: 1282 * 480,
            ..gave()
        };
        assert!(check(&odd, &g).unwrap_err().contains("even width"));
    }

    #[test]
    fn mjpg_has_no_row_check_and_grey_rows_are_one_byte_a_pixel() {
        let w = Wanted {
            format: CameraFormat::Mjpg,
            ..want()
        };
        let g = Negotiated {
            fourcc: *b"MJPG",
            stride: 0,
            size_image: 80_000,
            ..gave()
        };
        assert_eq!(check(&w, &g), Ok(()));
        let w = Wanted {
            format: CameraFormat::Grey,
            ..want()
        };
        let g = Negotiated {
            fourcc: *b"GREY",
            stride: 640,
            size_image: 640 * 480,
            ..gave()
        };
        assert_eq!(check(&w, &g), Ok(()));
    }

    #[test]
    fn stall_is_three_frame_periods() {
        assert_eq!(stall_timeout(30.0, false), Duration::from_millis(100));
        assert_eq!(stall_timeout(10.0, false), Duration::from_millis(300));
        assert_eq!(stall_timeout(1000.0, false), STALL_FLOOR);
        assert_eq!(
            stall_timeout(30.0, true),
            Duration::from_millis(100) + FIRST_FRAME_GRACE
        );
        assert_eq!(stall_timeout(f64::NAN, false), Duration::from_secs(3));
    }

    #[test]
    fn backoff_doubles_to_its_cap_and_resets_on_a_good_frame() {
        let mut b = Backoff::default();
        let waits: Vec<u64> = (0..8).map(|_| b.failed().as_millis() as u64).collect();
        assert_eq!(waits, [200, 400, 800, 1600, 3200, 5000, 5000, 5000]);
        b.good_frame();
        assert_eq!(b.failed(), BACKOFF_MIN);
        assert_eq!(b.peek(), Duration::from_millis(400));
    }

    #[test]
    fn fourcc_text() {
        assert_eq!(fourcc_str(*b"YUYV"), "YUYV");
        assert_eq!(fourcc_str([0, 1, 2, 3]), "0x03020100");
    }
}
