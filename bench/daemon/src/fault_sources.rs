//! Fault injection for the fault matrix (`crhf bench faults`): a [`FrameSource`] wrapper that
//! stalls, blanks, saturates, tears or occludes frames on command (the clock that steps is
//! `crhf_clock::MockClock::following`). No paper equations.
//!
//! Faults start when injected and last their `Duration` of wall time. A stall holds
//! `next_frame` back and then resumes with *fresh* frames (anything captured before the stall
//! ended is discarded, as a camera that froze would not hand over a backlog); the image faults
//! rewrite the frame the wrapped source delivered, keeping its capture time.

use super::sim_world::SimWorld;
use crhf_clock::SharedClock;
use crhf_devices::{CapturedFrame, DeviceError, FrameSource};
use crhf_estimator::{Image, PixelFormat};
use futures::future::BoxFuture;
use nalgebra::Vector3;
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

/// One camera fault, starting when injected.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum CameraFault {
    /// `next_frame` does not return for this long, then fresh frames follow (no backlog).
    Stall(Duration),
    /// Every frame all black (luma 0) for this long.
    Black(Duration),
    /// Every frame all white (luma 255) for this long.
    Saturated(Duration),
    /// Torn frames for this long: the lower part of each image is the previous frame's, shifted
    /// sideways, as a capture that tore between two exposures.
    Torn(Duration),
    /// The tag hidden under a flat patch for this long (the whole frame without a tag region).
    Occlude(Duration),
}

/// How many frames each fault touched (for the fault matrix's report).
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct CameraFaultCounts {
    /// Stalls served (each one a `next_frame` held back).
    pub stalls: u64,
    /// Frames discarded after a stall because they were captured before it ended.
    pub stale_discarded: u64,
    /// Frames blanked.
    pub black: u64,
    /// Frames saturated.
    pub saturated: u64,
    /// Frames torn.
    pub torn: u64,
    /// Frames with the tag painted over.
    pub occluded: u64,
}

#[derive(Debug, Default)]
struct FaultWindows {
    stall: Option<Instant>,
    black: Option<Instant>,
    saturated: Option<Instant>,
    torn: Option<Instant>,
    occlude: Option<Instant>,
    counts: CameraFaultCounts,
}

/// Which image faults apply to one frame.
#[derive(Debug, Clone, Copy, Default)]
struct ActiveImageFaults {
    black: bool,
    saturated: bool,
    torn: bool,
    occlude: bool,
}

fn active(until: Option<Instant>, now: Instant) -> bool {
    until.is_some_and(|u| now < u)
}

/// A cloneable handle that injects faults into a [`FaultyFrames`] from any thread.
#[derive(Debug, Clone, Default)]
pub struct CameraFaults {
    inner: Arc<Mutex<FaultWindows>>,
}

impl CameraFaults {
    /// A handle with no fault active.
    pub fn new() -> Self {
        Self::default()
    }

    fn lock(&self) -> std::sync::MutexGuard<'_, FaultWindows> {
        self.inner.lock().unwrap_or_else(|p| p.into_inner())
    }

    /// Start `fault` now (a second fault of the same kind replaces the first's end time).
    pub fn inject(&self, fault: CameraFault) {
        let now = Instant::now();
        let mut w = self.lock();
        let (slot, d) = match fault {
            CameraFault::Stall(d) => (&mut w.stall, d),
            CameraFault::Black(d) => (&mut w.black, d),
            CameraFault::Saturated(d) => (&mut w.saturated, d),
            CameraFault::Torn(d) => (&mut w.torn, d),
            CameraFault::Occlude(d) => (&mut w.occlude, d),
        };
        *slot = Some(now + d);
        tracing::warn!(?fault, "camera fault injected");
    }

    /// End every fault now.
    pub fn clear(&self) {
        let mut w = self.lock();
        let counts = w.counts;
        *w = FaultWindows {
            counts,
            ..Default::default()
        };
    }

    /// Frames each fault has touched so far.
    pub fn counts(&self) -> CameraFaultCounts {
        self.lock().counts
    }

    /// Whether any fault is active now.
    pub fn any_active(&self) -> bool {
        let now = Instant::now();
        let w = self.lock();
        [w.stall, w.black, w.saturated, w.torn, w.occlude]
            .into_iter()
            .any(|u| active(u, now))
    }

    fn stall_until(&self) -> Option<Instant> {
        let w = self.lock();
        w.stall.filter(|u| Instant::now() < *u)
    }

    fn image_faults(&self) -> ActiveImageFaults {
        let now = Instant::now();
        let w = self.lock();
        ActiveImageFaults {
            black: active(w.black, now),
            saturated: active(w.saturated, now),
            torn: active(w.torn, now),
            occlude: active(w.occlude, now),
        }
    }

    fn count(&self, f: impl FnOnce(&mut CameraFaultCounts)) {
        f(&mut self.lock().counts);
    }
}

/// Where the tag is in the image at a capture time: a convex polygon in docs/conventions.md pixels.
pub type TagRegion = Arc<dyn Fn(f64) -> Option<Vec<[f64; 2]>> + Send + Sync>;

/// The tag's region in the mocked bench's images, from the world's truth pose and camera model:
/// the tag square grown by `margin` (1.0 = the black border; 1.3 also hides the quiet zone's edge).
pub fn tag_region_from_world(sim: Arc<SimWorld>, tag_size_m: f64, margin: f64) -> TagRegion {
    Arc::new(move |t_s: f64| {
        let pose = sim.world.truth(t_s);
        let cam = sim.world.camera();
        let h = 0.5 * tag_size_m * margin;
        crhf_estimator::apriltag::CORNER_TAG_UNITS
            .iter()
            .map(|[x, y]| {
                let p = pose * nalgebra::Point3::new(x * h, y * h, 0.0);
                cam.project(&Vector3::new(p.x, p.y, p.z))
                    .map(|q| [q.x, q.y])
            })
            .collect()
    })
}

/// Flat patch colour (luma) painted over an occluded tag: mid grey, no edges inside.
pub const OCCLUDER_LUMA: u8 = 128;

/// Horizontal shift of the torn part, as a fraction of the width.
const TEAR_SHIFT: f64 = 1.0 / 16.0;

/// A [`FrameSource`] wrapper that applies the faults its [`CameraFaults`] handle injects.
pub struct FaultyFrames<S: FrameSource> {
    inner: S,
    faults: CameraFaults,
    clock: SharedClock,
    region: Option<TagRegion>,
    previous: Option<Image>,
    fresh_after_s: f64,
    fresh_tolerance_s: f64,
    torn_frames: u64,
    whole_occlusions_logged: bool,
}

impl<S: FrameSource> FaultyFrames<S> {
    /// Wrap `inner`; `clock` is the run clock the frames are stamped on (to discard a backlog
    /// after a stall). Returns the wrapper and the handle that drives it.
    pub fn new(inner: S, clock: SharedClock) -> (Self, CameraFaults) {
        let faults = CameraFaults::new();
        (
            FaultyFrames {
                inner,
                faults: faults.clone(),
                clock,
                region: None,
                previous: None,
                fresh_after_s: f64::NEG_INFINITY,
                fresh_tolerance_s: 0.1,
                torn_frames: 0,
                whole_occlusions_logged: false,
            },
            faults,
        )
    }

    /// Occlude only this region (the tag) instead of the whole frame.
    pub fn with_tag_region(mut self, region: TagRegion) -> Self {
        self.region = Some(region);
        self
    }

    /// After a stall, frames captured more than this before it ended are discarded (default
    /// 0.1 s: a synthetic camera's first frame after a stall is up to one period old).
    pub fn with_fresh_tolerance(mut self, tolerance_s: f64) -> Self {
        self.fresh_tolerance_s = tolerance_s.max(0.0);
        self
    }

    /// The wrapped source.
    pub fn inner(&self) -> &S {
        &self.inner
    }

    fn apply(&mut self, frame: &mut CapturedFrame) {
        let f = self.faults.image_faults();
        let original = frame.image.clone();
        if f.torn {
            self.torn_frames += 1;
            let prev = self.previous.as_ref().unwrap_or(&original);
            tear(&mut frame.image, prev, self.torn_frames);
            self.faults.count(|c| c.torn += 1);
        }
        if f.occlude {
            let poly = self.region.as_ref().and_then(|r| r(frame.t_s));
            match poly {
                Some(p) => fill_polygon(&mut frame.image, &p, OCCLUDER_LUMA),
                None => {
                    if self.region.is_none() && !self.whole_occlusions_logged {
                        self.whole_occlusions_logged = true;
                        tracing::warn!(
                            "occlusion without a tag region: the whole frame is covered"
                        );
                    }
                    fill(&mut frame.image, OCCLUDER_LUMA);
                }
            }
            self.faults.count(|c| c.occluded += 1);
        }
        if f.saturated {
            fill(&mut frame.image, 255);
            self.faults.count(|c| c.saturated += 1);
        }
        if f.black {
            fill(&mut frame.image, 0);
            self.faults.count(|c| c.black += 1);
        }
        // A tear shows the previous *capture*, not the previous faulted output.
        self.previous = Some(original);
    }
}

impl<S: FrameSource> FrameSource for FaultyFrames<S> {
    fn device(&self) -> &str {
        self.inner.device()
    }

    fn next_frame(&mut self) -> BoxFuture<'_, Result<CapturedFrame, DeviceError>> {
        Box::pin(async move {
            loop {
                if let Some(until) = self.faults.stall_until() {
                    self.faults.count(|c| c.stalls += 1);
                    tokio::time::sleep_until(tokio::time::Instant::from_std(until)).await;
                    self.fresh_after_s = self.clock.now_s();
                    // The frame before the stall is not "previous" to what comes after it.
                    self.previous = None;
                    continue;
                }
                let mut frame = self.inner.next_frame().await?;
                if self.faults.stall_until().is_some() {
                    // The stall began while this frame was on its way: it is part of the backlog.
                    self.faults.count(|c| c.stale_discarded += 1);
                    continue;
                }
                if frame.t_s < self.fresh_after_s - self.fresh_tolerance_s {
                    self.faults.count(|c| c.stale_discarded += 1);
                    continue;
                }
                self.apply(&mut frame);
                return Ok(frame);
            }
        })
    }
}

/// Paint the whole image with one luma (chroma neutral).
fn fill(img: &mut Image, luma: u8) {
    match img.format {
        PixelFormat::Gray8 | PixelFormat::Rgb8 => img.data.fill(luma),
        PixelFormat::Yuyv => {
            for (i, b) in img.data.iter_mut().enumerate() {
                *b = if i % 2 == 0 { luma } else { 128 };
            }
        }
    }
}

/// Set pixel (x, y) to a grey of `luma` in any format (YUYV: its luma byte, the pair's chroma neutral).
fn set_pixel(img: &mut Image, x: usize, y: usize, luma: u8) {
    let w = img.width as usize;
    match img.format {
        PixelFormat::Gray8 => img.data[y * w + x] = luma,
        PixelFormat::Rgb8 => {
            let i = 3 * (y * w + x);
            img.data[i..i + 3].fill(luma);
        }
        PixelFormat::Yuyv => {
            let i = 2 * (y * w + x);
            img.data[i] = luma;
            img.data[i + 1] = 128;
        }
    }
}

/// Fill a convex polygon (docs/conventions.md pixel coordinates: pixel centres at integers) with a flat grey.
fn fill_polygon(img: &mut Image, poly: &[[f64; 2]], luma: u8) {
    if poly.len() < 3 || poly.iter().any(|p| !p[0].is_finite() || !p[1].is_finite()) {
        fill(img, luma);
        return;
    }
    let (w, h) = (img.width as f64, img.height as f64);
    let x0 = poly.iter().map(|p| p[0]).fold(f64::INFINITY, f64::min);
    let x1 = poly.iter().map(|p| p[0]).fold(f64::NEG_INFINITY, f64::max);
    let y0 = poly.iter().map(|p| p[1]).fold(f64::INFINITY, f64::min);
    let y1 = poly.iter().map(|p| p[1]).fold(f64::NEG_INFINITY, f64::max);
    if x1 < 0.0 || y1 < 0.0 || x0 > w - 1.0 || y0 > h - 1.0 {
        return;
    }
    // Orientation-independent inside test: all edge cross products share one sign.
    let inside = |x: f64, y: f64| {
        let mut sign = 0.0f64;
        for k in 0..poly.len() {
            let a = poly[k];
            let b = poly[(k + 1) % poly.len()];
            let c = (b[0] - a[0]) * (y - a[1]) - (b[1] - a[1]) * (x - a[0]);
            if c != 0.0 {
                if sign != 0.0 && c.signum() != sign {
                    return false;
                }
                sign = c.signum();
            }
        }
        true
    };
    let ys = y0.floor().max(0.0) as usize..=(y1.ceil().min(h - 1.0)) as usize;
    for y in ys {
        for x in x0.floor().max(0.0) as usize..=(x1.ceil().min(w - 1.0)) as usize {
            if inside(x as f64, y as f64) {
                set_pixel(img, x, y, luma);
            }
        }
    }
}

/// The tear line (first row taken from the previous frame) for torn frame number `n`: it wanders
/// between 40 % and 70 % of the height, as a rolling readout that lost sync would.
pub fn tear_row(height: u32, n: u64) -> usize {
    let frac = 0.4 + 0.3 * ((n.wrapping_mul(2_654_435_761) % 1000) as f64 / 1000.0);
    ((height as f64 * frac) as usize).min(height.saturating_sub(1) as usize)
}

/// Rows from [`tear_row`] down come from `prev`, shifted right by [`TEAR_SHIFT`] of the width
/// (the leftmost columns repeat the previous frame's edge pixel).
fn tear(img: &mut Image, prev: &Image, n: u64) {
    if prev.width != img.width || prev.height != img.height || prev.format != img.format {
        return;
    }
    let row = img.format.row_bytes(img.width);
    let bpp = match img.format {
        PixelFormat::Gray8 => 1,
        PixelFormat::Rgb8 => 3,
        // Whole YUYV pairs, so chroma stays paired with its luma.
        PixelFormat::Yuyv => 4,
    };
    let units = row / bpp;
    let shift = ((units as f64 * TEAR_SHIFT).round() as usize).min(units);
    for y in tear_row(img.height, n)..img.height as usize {
        let src = &prev.data[y * row..(y + 1) * row];
        let dst = &mut img.data[y * row..(y + 1) * row];
        for u in 0..units {
            let from = u.saturating_sub(shift);
            dst[u * bpp..(u + 1) * bpp].copy_from_slice(&src[from * bpp..(from + 1) * bpp]);
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crhf_clock::{MockClock, MonotonicClock};
    use crhf_devices::DeviceErrorKind;
    use crhf_estimator::apriltag::{Detector, DetectorOptions};
    use crhf_hw_mocks::world::{TagConfig, World, WorldConfig};

    /// Frames k = 0, 1, … at `rate_hz` on `clock`, stamped at their slot, paced like a camera;
    /// the image encodes the frame number in every pixel so tests can tell frames apart.
    struct Counter {
        clock: SharedClock,
        rate_hz: f64,
        next: u64,
        format: PixelFormat,
    }

    impl FrameSource for Counter {
        fn device(&self) -> &str {
            "counter"
        }
        fn next_frame(&mut self) -> BoxFuture<'_, Result<CapturedFrame, DeviceError>> {
            Box::pin(async move {
                let due = (self.clock.now_s() * self.rate_hz).floor() as u64;
                self.next = self.next.max(due);
                let t_s = self.next as f64 / self.rate_hz;
                let wait = t_s - self.clock.now_s();
                if wait > 0.0 {
                    tokio::time::sleep(Duration::from_secs_f64(wait)).await;
                }
                let k = self.next;
                self.next += 1;
                let mut image = Image::new(32, 8, self.format);
                for (i, b) in image.data.iter_mut().enumerate() {
                    *b = (k as usize * 7 + i) as u8;
                }
                Ok(CapturedFrame { t_s, image })
            })
        }
    }

    fn counter(clock: &SharedClock, format: PixelFormat) -> Counter {
        Counter {
            clock: clock.clone(),
            rate_hz: 50.0,
            next: 0,
            format,
        }
    }

    fn rt() -> tokio::runtime::Runtime {
        tokio::runtime::Builder::new_current_thread()
            .enable_time()
            .build()
            .unwrap()
    }

    #[test]
    fn no_fault_passes_frames_through_untouched() {
        rt().block_on(async {
            let clock: SharedClock = Arc::new(MonotonicClock::new());
            let mut plain = counter(&clock, PixelFormat::Gray8);
            let (mut f, h) = FaultyFrames::new(counter(&clock, PixelFormat::Gray8), clock.clone());
            let a = f.next_frame().await.unwrap();
            let b = plain.next_frame().await.unwrap();
            assert_eq!(a.image, b.image);
            assert!(!h.any_active());
            assert_eq!(h.counts(), CameraFaultCounts::default());
        });
    }

    #[test]
    fn stall_holds_next_frame_then_resumes_with_fresh_frames() {
        rt().block_on(async {
            let clock: SharedClock = Arc::new(MonotonicClock::new());
            let (mut f, h) = FaultyFrames::new(counter(&clock, PixelFormat::Gray8), clock.clone());
            f.next_frame().await.unwrap();
            h.inject(CameraFault::Stall(Duration::from_millis(300)));
            let asked = clock.now_s();
            let fr = f.next_frame().await.unwrap();
            let got = clock.now_s();
            assert!(got - asked >= 0.29, "returned after {:.3} s", got - asked);
            // Fresh: about a frame period old when handed over, not a 0.3 s backlog (generous bound).
            assert!(got - fr.t_s <= 0.1, "frame {:.3} s old", got - fr.t_s);
            assert!(fr.t_s >= asked + 0.28);
            assert_eq!(h.counts().stalls, 1);
            // And then frames keep flowing at the camera's rate.
            let next = f.next_frame().await.unwrap();
            assert!((next.t_s - fr.t_s - 0.02).abs() < 1e-9);
        });
    }

    /// A source that queues: every frame it ever captured is delivered, oldest first (a V4L2
    /// queue that filled during a freeze).
    struct Backlog {
        queue: std::collections::VecDeque<CapturedFrame>,
    }

    impl FrameSource for Backlog {
        fn device(&self) -> &str {
            "backlog"
        }
        fn next_frame(&mut self) -> BoxFuture<'_, Result<CapturedFrame, DeviceError>> {
            Box::pin(async move {
                self.queue.pop_front().ok_or_else(|| {
                    DeviceError::new("backlog", DeviceErrorKind::Disconnected, "end")
                })
            })
        }
    }

    #[test]
    fn a_backlog_captured_during_the_stall_is_discarded() {
        rt().block_on(async {
            let clock = Arc::new(MockClock::new(10.0));
            let shared: SharedClock = clock.clone();
            let queue = (0..10)
                .map(|k| CapturedFrame {
                    t_s: 10.0 + 0.1 * k as f64,
                    image: Image::new(2, 2, PixelFormat::Gray8),
                })
                .collect();
            let (mut f, h) = FaultyFrames::new(Backlog { queue }, shared);
            h.inject(CameraFault::Stall(Duration::from_millis(50)));
            // The clock "ran" 0.75 s during the stall: frames before 10.65 s are the backlog.
            clock.set(10.75);
            let fr = f.next_frame().await.unwrap();
            assert!((fr.t_s - 10.7).abs() < 1e-9, "got {}", fr.t_s);
            assert_eq!(h.counts().stale_discarded, 7);
        });
    }

    #[test]
    fn black_and_saturated_fill_every_pixel_then_end() {
        rt().block_on(async {
            let clock: SharedClock = Arc::new(MonotonicClock::new());
            for format in [PixelFormat::Gray8, PixelFormat::Rgb8, PixelFormat::Yuyv] {
                let (mut f, h) = FaultyFrames::new(counter(&clock, format), clock.clone());
                h.inject(CameraFault::Black(Duration::from_millis(100)));
                let b = f.next_frame().await.unwrap();
                assert!((0..8).all(|y| (0..32).all(|x| b.image.luma(x, y) == 0)));
                h.clear();
                h.inject(CameraFault::Saturated(Duration::from_millis(100)));
                let s = f.next_frame().await.unwrap();
                assert!((0..8).all(|y| (0..32).all(|x| s.image.luma(x, y) == 255)));
                if format == PixelFormat::Yuyv {
                    assert!(s.image.data.iter().skip(1).step_by(2).all(|&c| c == 128));
                }
                tokio::time::sleep(Duration::from_millis(120)).await;
                let ok = f.next_frame().await.unwrap();
                assert!(ok.image.data.iter().any(|&v| v != 0 && v != 255));
                let c = h.counts();
                assert_eq!((c.black, c.saturated), (1, 1));
            }
        });
    }

    #[test]
    fn torn_frame_is_this_frame_above_the_tear_and_the_previous_one_shifted_below() {
        rt().block_on(async {
            let clock: SharedClock = Arc::new(MonotonicClock::new());
            let mut plain = counter(&clock, PixelFormat::Gray8);
            let (mut f, h) = FaultyFrames::new(counter(&clock, PixelFormat::Gray8), clock.clone());
            let prev = f.next_frame().await.unwrap();
            let _ = plain.next_frame().await.unwrap();
            h.inject(CameraFault::Torn(Duration::from_secs(5)));
            let torn = f.next_frame().await.unwrap();
            let clean = plain.next_frame().await.unwrap();
            assert_eq!(torn.t_s, clean.t_s);
            let cut = tear_row(8, 1);
            assert!(cut > 0 && cut < 8);
            let shift = (32.0 * TEAR_SHIFT).round() as u32;
            for y in 0..8 {
                for x in 0..32 {
                    let want = if (y as usize) < cut {
                        clean.image.luma(x, y)
                    } else {
                        prev.image.luma(x.saturating_sub(shift), y)
                    };
                    assert_eq!(torn.image.luma(x, y), want, "pixel ({x}, {y})");
                }
            }
            assert_ne!(torn.image, clean.image);
            assert_eq!(h.counts().torn, 1);
        });
    }

    #[test]
    fn occlusion_hides_the_tag_from_the_detector_then_it_returns() {
        let cfg = WorldConfig::default();
        let tag = TagConfig::default();
        let world = World::static_deck(&cfg, &tag, 1.0).unwrap();
        let sim = Arc::new(SimWorld {
            world,
            track: Default::default(),
            tof_lag_s: (0.0, 0.0),
            camera_stamp_error_s: 0.0,
        });
        struct Render(Arc<SimWorld>, u64);
        impl FrameSource for Render {
            fn device(&self) -> &str {
                "render"
            }
            fn next_frame(&mut self) -> BoxFuture<'_, Result<CapturedFrame, DeviceError>> {
                self.1 += 1;
                let t_s = self.1 as f64 * 0.05;
                let image = self.0.world.render_at(self.1, t_s);
                Box::pin(async move { Ok(CapturedFrame { t_s, image }) })
            }
        }
        let clock: SharedClock = Arc::new(MonotonicClock::new());
        let (f, h) = FaultyFrames::new(Render(sim.clone(), 0), clock);
        let mut f = f.with_tag_region(tag_region_from_world(sim.clone(), tag.spec.size_m, 1.3));
        let mut det = Detector::new(&tag.spec.family, &DetectorOptions::default()).unwrap();
        rt().block_on(async {
            let seen = f.next_frame().await.unwrap();
            assert_eq!(det.detect(&seen.image).len(), 1, "tag visible before");
            h.inject(CameraFault::Occlude(Duration::from_millis(150)));
            let hidden = f.next_frame().await.unwrap();
            assert!(det.detect(&hidden.image).is_empty(), "tag hidden");
            // Only the tag region was painted: the image corners are the untouched scene.
            let clean = sim.world.render_at(2, hidden.t_s);
            assert_eq!(hidden.image.luma(0, 0), clean.luma(0, 0));
            let n = hidden
                .image
                .data
                .iter()
                .zip(&clean.data)
                .filter(|(a, b)| a != b)
                .count();
            let area = hidden.image.data.len();
            assert!(n > 0 && n < area / 2, "{n} of {area} bytes changed");
            tokio::time::sleep(Duration::from_millis(170)).await;
            let back = f.next_frame().await.unwrap();
            assert_eq!(det.detect(&back.image).len(), 1, "tag visible after");
        });
        assert_eq!(h.counts().occluded, 1);
    }

    #[test]
    fn mock_autopilot_judges_the_real_bridge_fresh_until_our_clock_steps() {
        use crate::target_stream::{MavlinkConfig, TargetStream};
        use crhf_bridge::SubmitOutcome;
        use crhf_hw_mocks::autopilot_mock::{AutopilotKind, AutopilotMock, AutopilotMockConfig};
        let mut cfg = AutopilotMockConfig::new(AutopilotKind::ArduPilot);
        // One TIMESYNC round trip at start, the next 2 s later: the step below lands in between.
        cfg.timesync_hz = 0.5;
        cfg.truth = Some(Arc::new(|_| Some([0.0, 0.0, 2.0])));
        let mock = AutopilotMock::spawn(cfg).unwrap();
        let clock = Arc::new(MockClock::following(Arc::new(MonotonicClock::new())));
        let mut stream = TargetStream::connect_with_clock(
            &mock.address().parse().unwrap(),
            crhf_bridge::Profile::Ardupilot,
            &MavlinkConfig::default(),
            clock.clone(),
        )
        .unwrap();
        let t0 = Instant::now();
        while mock.companion_offset().is_none() || stream.stats().bridge.autopilot.is_none() {
            assert!(
                t0.elapsed() < Duration::from_secs(5),
                "bridge and mock never met"
            );
            std::thread::sleep(Duration::from_millis(10));
        }
        // Camera-frame tag straight below: body FRD (default mount) puts it at (0, 0, 2).
        let pose = nalgebra::Isometry3::translation(0.0, 0.0, 2.0);
        for _ in 0..5 {
            let now = stream.now_s();
            let out = stream.send(now - 0.01, &pose, true, Some(2.0), now);
            assert!(matches!(out, SubmitOutcome::Sent { .. }), "{out:?}");
            std::thread::sleep(Duration::from_millis(30));
        }
        std::thread::sleep(Duration::from_millis(100));
        let k = mock.counts();
        assert_eq!((k.landing_targets, k.stale, k.future), (5, 0, 0), "{k:?}");
        assert_eq!(
            (k.non_finite, k.far_from_truth, k.unsynced),
            (0, 0, 0),
            "{k:?}"
        );
        for t in mock.targets() {
            let a = t.age_s.unwrap();
            assert!((0.0..0.2).contains(&a), "age {a}");
        }
        // Our clock jumps 1 s ahead: the autopilot, still on the old mapping, sees the future.
        clock.step(1.0);
        let now = stream.now_s();
        let out = stream.send(now - 0.01, &pose, true, Some(2.0), now);
        assert!(matches!(out, SubmitOutcome::Sent { .. }), "{out:?}");
        std::thread::sleep(Duration::from_millis(100));
        let k = mock.counts();
        assert_eq!((k.landing_targets, k.future), (6, 1), "{k:?}");
        let a = mock.targets()[5].age_s.unwrap();
        assert!((a + 1.0).abs() < 0.1, "age after the step {a}");
    }
}
