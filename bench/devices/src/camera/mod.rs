//! Camera sources: V4L2 capture (feature `v4l2`, on by default) and what it decides without an
//! ioctl — pixel-format conversions, the negotiation check, stall and backoff, capture time from
//! the buffer's flags — as plain functions built and tested everywhere. No paper equations.

pub mod capture_loop;
pub mod formats;
pub mod negotiate;
pub mod timing;
#[cfg(feature = "v4l2")]
pub mod v4l2;

pub use formats::{convert, CameraFormat, FormatError};

#[cfg(test)]
mod tests {
    /// A real camera: `CRHF_V4L2_DEVICE=/dev/video0 [CRHF_V4L2_FORMAT=YUYV CRHF_V4L2_SIZE=640x480]
    /// cargo test -p crhf-devices -- --ignored real_v4l2`. Ignored (reported as such, never as
    /// passed) everywhere else; run without a device (or with the v4l2 feature off) it fails.
    #[test]
    #[ignore = "needs a V4L2 camera: CRHF_V4L2_DEVICE=/dev/videoN cargo test -p crhf-devices -- --ignored"]
    fn real_v4l2_device_streams_with_increasing_capture_times() {
        let Ok(dev) = std::env::var("CRHF_V4L2_DEVICE") else {
            panic!("SKIPPED is not a pass: set CRHF_V4L2_DEVICE=/dev/videoN to run this test");
        };
        #[cfg(not(feature = "v4l2"))]
        {
            panic!("{dev}: this build has no V4L2 (the v4l2 feature is off)");
        }
        #[cfg(feature = "v4l2")]
        {
            use crate::FrameSource;
            use crhf_clock::MonotonicClock;
            let format: super::CameraFormat = std::env::var("CRHF_V4L2_FORMAT")
                .unwrap_or_else(|_| "YUYV".into())
                .parse()
                .unwrap();
            let size = std::env::var("CRHF_V4L2_SIZE").unwrap_or_else(|_| "640x480".into());
            let (w, h) = size.split_once('x').unwrap();
            let cfg = super::v4l2::V4l2Config::new(
                &dev,
                format,
                w.parse().unwrap(),
                h.parse().unwrap(),
                30,
            );
            let rt = tokio::runtime::Runtime::new().unwrap();
            rt.block_on(async {
                let clock = std::sync::Arc::new(MonotonicClock::new());
                let mut src = super::v4l2::V4l2Source::open(cfg.clone(), clock.clone()).unwrap();
                let mut last = f64::NEG_INFINITY;
                for _ in 0..10 {
                    let f = src.next_frame().await.unwrap();
                    assert_eq!((f.image.width, f.image.height), (cfg.width, cfg.height));
                    assert!(f.t_s > last && f.t_s <= crhf_clock::Clock::now_s(&*clock));
                    last = f.t_s;
                }
            });
        }
    }
}
