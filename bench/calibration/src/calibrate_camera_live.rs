//! `crhf calibrate camera --live ADDRESS`: chessboard capture from a live camera with coverage
//! feedback in the spirit of ROS camera_calibration (x, y, size, skew), auto-capturing still views
//! that add coverage, then the ordinary Zhang calibration (paper §2.2) of the recorded views.

use anyhow::Context;
use crhf_bridge::address::Address;
use crhf_clock::SharedClock;
use crhf_devices::{CapturedFrame, DeviceError, DeviceErrorKind, FrameSource};
use crhf_estimator::chessboard::{detect_chessboard, DetectorOptions};
use crhf_estimator::{CameraModel, Image, Pose};
use crhf_hw_mocks::chessboard::Chessboard;
use crhf_hw_mocks::render::Renderer;
use crhf_runs::rundir::{
    CameraSection, ChessboardSection, RunDirWriter, RunKind, RunSection, RunToml,
};
use crhf_runs::synth_camera::{plan_views, CameraSynthOptions, PlannedView};
use futures::future::BoxFuture;
use nalgebra::{Point2, Translation3};
use std::path::{Path, PathBuf};
use std::time::Duration;

/// Names of the four coverage parameters.
pub const PARAMS: [&str; 4] = ["x", "y", "size", "skew"];
/// Span of each parameter over the captured views that counts as full coverage (ROS's values).
pub const FULL_SPAN: [f64; 4] = [0.7, 0.7, 0.4, 0.5];

/// Where a view puts the board, each in 0..=1 (ROS camera_calibration's parameters): x and y of
/// the board's centre over the free image span, size = √(board area / image area), skew = how far
/// the outline's corner angle is from 90°.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ViewParams {
    /// Horizontal position.
    pub x: f64,
    /// Vertical position.
    pub y: f64,
    /// Apparent size.
    pub size: f64,
    /// Perspective skew.
    pub skew: f64,
}

impl ViewParams {
    /// As an array in [`PARAMS`] order.
    pub fn to_array(self) -> [f64; 4] {
        [self.x, self.y, self.size, self.skew]
    }
}

/// Angle at `b` between `a` and `c` (rad).
fn angle(a: Point2<f64>, b: Point2<f64>, c: Point2<f64>) -> f64 {
    let (ab, cb) = (a - b, c - b);
    (ab.dot(&cb) / (ab.norm() * cb.norm()).max(1e-12))
        .clamp(-1.0, 1.0)
        .acos()
}

/// The coverage parameters of a detected board (corners row-major, `cols` per row).
pub fn view_params(
    corners: &[Point2<f64>],
    cols: usize,
    width: u32,
    height: u32,
) -> Option<ViewParams> {
    let n = corners.len();
    if cols < 2 || n < 2 * cols || !n.is_multiple_of(cols) {
        return None;
    }
    let (ul, ur, dr, dl) = (
        corners[0],
        corners[cols - 1],
        corners[n - 1],
        corners[n - cols],
    );
    // Quadrilateral area from its diagonals.
    let (p, q) = (dl - ur, dr - ul);
    let area = (p.x * q.y - p.y * q.x).abs() / 2.0;
    let border = area.sqrt();
    let (w, h) = (width as f64, height as f64);
    let mx = corners.iter().map(|c| c.x).sum::<f64>() / n as f64;
    let my = corners.iter().map(|c| c.y).sum::<f64>() / n as f64;
    let pos = |m: f64, span: f64| ((m - border / 2.0) / (span - border).max(1.0)).clamp(0.0, 1.0);
    let skew = (2.0 * (std::f64::consts::FRAC_PI_2 - angle(ul, ur, dr)).abs()).min(1.0);
    Some(ViewParams {
        x: pos(mx, w),
        y: pos(my, h),
        size: (area / (w * h)).sqrt().min(1.0),
        skew,
    })
}

/// The captured views' parameters and what they cover.
#[derive(Debug, Clone, Default)]
pub struct Coverage {
    /// Parameters of each captured view.
    pub views: Vec<ViewParams>,
}

impl Coverage {
    /// Per parameter: span covered / [`FULL_SPAN`], capped at 1.
    pub fn progress(&self) -> [f64; 4] {
        let mut out = [0.0; 4];
        for (k, o) in out.iter_mut().enumerate() {
            let vals = self.views.iter().map(|v| v.to_array()[k]);
            let (lo, hi) = vals.fold((f64::INFINITY, f64::NEG_INFINITY), |(a, b), v| {
                (a.min(v), b.max(v))
            });
            if hi >= lo {
                *o = ((hi - lo) / FULL_SPAN[k]).min(1.0);
            }
        }
        out
    }

    /// A view adds coverage when its parameters differ from every captured one by more than
    /// `min_distance` (sum of absolute differences, as ROS).
    pub fn adds(&self, p: &ViewParams, min_distance: f64) -> bool {
        let a = p.to_array();
        self.views.iter().all(|v| {
            let b = v.to_array();
            a.iter().zip(&b).map(|(x, y)| (x - y).abs()).sum::<f64>() > min_distance
        })
    }

    /// Coverage complete and at least `min_views`, or `max_views` reached.
    pub fn enough(&self, min_views: usize, max_views: usize) -> bool {
        self.views.len() >= max_views
            || (self.views.len() >= min_views && self.progress().iter().all(|p| *p >= 1.0))
    }

    /// One line of bars: `x [#####-----] 50% …`.
    pub fn bars(&self) -> String {
        let p = self.progress();
        PARAMS
            .iter()
            .zip(p)
            .map(|(n, v)| {
                let k = (v * 10.0).round() as usize;
                format!(
                    "{n} [{}{}] {:>3.0}%",
                    "#".repeat(k),
                    "-".repeat(10 - k),
                    100.0 * v
                )
            })
            .collect::<Vec<_>>()
            .join("  ")
    }
}

/// Options of the live capture.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct LiveOptions {
    /// Views needed once coverage is complete.
    pub min_views: usize,
    /// Views after which capture stops whatever the coverage.
    pub max_views: usize,
    /// A view must differ from every captured one by this much (sum over the four parameters).
    pub min_distance: f64,
    /// Board corners must have moved less than this since the previous frame (mean, px): still.
    pub still_px: f64,
    /// Give up after this long (s).
    pub timeout_s: f64,
}

impl Default for LiveOptions {
    fn default() -> Self {
        LiveOptions {
            min_views: 15,
            max_views: 40,
            min_distance: 0.2,
            still_px: 1.0,
            timeout_s: 300.0,
        }
    }
}

/// One captured view.
pub struct CapturedView {
    /// Capture time (s).
    pub t_s: f64,
    /// The image.
    pub image: Image,
    /// Its coverage parameters.
    pub params: ViewParams,
}

/// What the capture collected.
pub struct LiveCapture {
    /// The views, in capture order.
    pub views: Vec<CapturedView>,
    /// Coverage of the views.
    pub coverage: Coverage,
    /// Frames looked at.
    pub frames_seen: u64,
    /// Frames with the whole board.
    pub frames_detected: u64,
    /// Seconds spent.
    pub elapsed_s: f64,
}

/// Watch `source`, capture still views that add coverage, until enough (or the timeout).
pub async fn capture(
    source: &mut dyn FrameSource,
    cols: usize,
    rows: usize,
    opts: &LiveOptions,
) -> anyhow::Result<LiveCapture> {
    let t0 = std::time::Instant::now();
    let pb = crhf_runs::progress::bar(opts.min_views as u64, "views");
    let mut cov = Coverage::default();
    let mut views = Vec::new();
    let mut prev: Option<Vec<Point2<f64>>> = None;
    let (mut seen, mut detected) = (0u64, 0u64);
    while !cov.enough(opts.min_views, opts.max_views) {
        if t0.elapsed().as_secs_f64() > opts.timeout_s {
            pb.finish_and_clear();
            anyhow::bail!(
                "coverage incomplete after {:.0} s: {} views; {} — move the board to the uncovered \
                 positions, sizes and tilts (or raise --timeout-s)",
                opts.timeout_s,
                views.len(),
                cov.bars()
            );
        }
        let CapturedFrame { t_s, image } = source
            .next_frame()
            .await
            .with_context(|| format!("camera {}", source.device()))?;
        seen += 1;
        let (image, found) = tokio::task::spawn_blocking(move || {
            let r = detect_chessboard(&image, cols, rows, &DetectorOptions::default());
            (image, r)
        })
        .await
        .context("chessboard detection task")?;
        let Ok(found) = found else {
            prev = None;
            continue;
        };
        detected += 1;
        let corners = found.corners;
        let still = prev.as_ref().is_some_and(|p| {
            let moved: f64 = p.iter().zip(&corners).map(|(a, b)| (a - b).norm()).sum();
            p.len() == corners.len() && moved < opts.still_px * corners.len() as f64
        });
        if let (true, Some(params)) = (
            still,
            view_params(&corners, cols, image.width, image.height),
        ) {
            if cov.adds(&params, opts.min_distance) {
                cov.views.push(params);
                tracing::info!(
                    "view {} captured at {t_s:.2} s (x {:.2} y {:.2} size {:.2} skew {:.2}): {}",
                    cov.views.len(),
                    params.x,
                    params.y,
                    params.size,
                    params.skew,
                    cov.bars()
                );
                views.push(CapturedView {
                    t_s,
                    image: image.clone(),
                    params,
                });
            }
        }
        pb.set_position(cov.views.len() as u64);
        pb.set_message(cov.bars());
        prev = Some(corners);
    }
    pb.finish_and_clear();
    Ok(LiveCapture {
        views,
        coverage: cov,
        frames_seen: seen,
        frames_detected: detected,
        elapsed_s: t0.elapsed().as_secs_f64(),
    })
}

/// The mocks' moving chessboard: the board visits the views `crhf synth camera-calibration`
/// plans (seeded), holding each for part of `dwell_s` and gliding to the next in the rest.
pub struct MovingChessboard {
    name: String,
    renderer: Renderer,
    board: Chessboard,
    plan: Vec<Pose>,
    clock: SharedClock,
    rate_hz: f64,
    dwell_s: f64,
    next: u64,
    seed: u64,
}

/// A board close to the camera, nearly square-on, as large as fits the image (`k` varies the
/// tilt); `None` if no such pose keeps every square inside.
fn close_view(cam: &CameraModel, board: &Chessboard, k: usize) -> Option<Pose> {
    let tilt = [(0.0, 0.0), (0.15, -0.1), (-0.12, 0.12), (0.1, 0.15)][k % 4];
    let q = crhf_estimator::pose::from_euler_rpy(tilt.0, tilt.1, 0.0);
    let centre = nalgebra::Vector3::new(0.0, 0.0, 1.0);
    let mut d = 0.6;
    while d < 1.2 {
        let pose = Pose::from_parts(Translation3::from(centre * d - q * board.centre()), q);
        let fits = board.outer_corners().iter().all(|c| {
            cam.project(&(pose * nalgebra::Point3::new(c.x, c.y, 0.0)).coords)
                .is_some_and(|p| {
                    p.x >= 6.0
                        && p.y >= 6.0
                        && p.x <= cam.width as f64 - 7.0
                        && p.y <= cam.height as f64 - 7.0
                })
        });
        if fits {
            return Some(pose);
        }
        d += 0.02;
    }
    None
}

/// Share of each dwell the board holds still.
const HOLD: f64 = 0.6;

impl MovingChessboard {
    /// A board of `opts` in front of `opts.camera`, frames at `rate_hz` on `clock`.
    pub fn new(
        name: String,
        opts: &CameraSynthOptions,
        seed: u64,
        rate_hz: f64,
        dwell_s: f64,
        clock: SharedClock,
    ) -> anyhow::Result<Self> {
        let plan: Vec<Pose> = plan_views(
            seed,
            &CameraSynthOptions {
                bad_views: false,
                ..opts.clone()
            },
        )?
        .into_iter()
        .filter_map(|v| match v {
            PlannedView::Board(p) => Some(p),
            _ => None,
        })
        .collect();
        let board = Chessboard::new(opts.cols, opts.rows, opts.square_m, opts.square_m / 2.0)
            .context("chessboard")?;
        // The planned views keep the board at 0.9 m and beyond; a person calibrating also brings
        // it close, filling the image (ROS's size coverage). Every fourth stop is such a view.
        let mut plan = plan;
        let mut k = 0;
        let mut i = 2;
        while i <= plan.len() {
            if let Some(p) = close_view(&opts.camera, &board, k) {
                plan.insert(i, p);
            }
            k += 1;
            i += 4;
        }
        let renderer = crhf_runs::synth_camera::chessboard_renderer(opts)?;
        let next = (clock.now_s() * rate_hz).ceil().max(0.0) as u64;
        Ok(MovingChessboard {
            name,
            renderer,
            board,
            plan,
            clock,
            rate_hz,
            dwell_s,
            next,
            seed,
        })
    }

    /// The board → camera pose at `t_s`.
    pub fn pose_at(&self, t_s: f64) -> Pose {
        let n = self.plan.len();
        let seg = (t_s / self.dwell_s).max(0.0);
        let i = seg.floor() as usize % n;
        let f = seg.fract();
        if f < HOLD {
            return self.plan[i];
        }
        let s = (f - HOLD) / (1.0 - HOLD);
        let s = s * s * (3.0 - 2.0 * s);
        let (a, b) = (&self.plan[i], &self.plan[(i + 1) % n]);
        let tr = a.translation.vector.lerp(&b.translation.vector, s);
        Pose::from_parts(Translation3::from(tr), a.rotation.slerp(&b.rotation, s))
    }

    /// Open `sim:chessboard` with `seed`, `rate_hz` (10), `dwell_s` (1.0), `views` (30),
    /// `noise` (1.5), `supersampling` (4): the paper's camera with the synthetic lens.
    pub fn open(addr: &Address, clock: SharedClock) -> Result<Self, DeviceError> {
        let cfg = |e: String| DeviceError::new(addr.to_string(), DeviceErrorKind::Config, e);
        let p = |name: &str, d: f64| -> Result<f64, DeviceError> {
            addr.sim_param(name)
                .map(|v| v.unwrap_or(d))
                .map_err(|e| cfg(e.to_string()))
        };
        let seed = p("seed", 1.0)? as u64;
        let rate = p("rate_hz", 10.0)?;
        let dwell = p("dwell_s", 1.0)?;
        if !(rate > 0.0 && dwell > 0.0) {
            return Err(cfg("rate_hz and dwell_s must be positive".into()));
        }
        let opts = CameraSynthOptions {
            views: p("views", 30.0)? as usize,
            noise_sigma: p("noise", 1.5)?,
            supersampling: p("supersampling", 4.0)? as u32,
            bad_views: false,
            ..CameraSynthOptions::default()
        };
        MovingChessboard::new(addr.to_string(), &opts, seed, rate, dwell, clock)
            .map_err(|e| cfg(format!("{e:#}")))
    }
}

impl FrameSource for MovingChessboard {
    fn device(&self) -> &str {
        &self.name
    }

    fn next_frame(&mut self) -> BoxFuture<'_, Result<CapturedFrame, DeviceError>> {
        Box::pin(async move {
            let due = (self.clock.now_s() * self.rate_hz).floor() as u64;
            // Behind: a camera does not wait for us; the slots in between are gone.
            self.next = self.next.max(due);
            let k = self.next;
            self.next += 1;
            let t_s = k as f64 / self.rate_hz;
            let wait = t_s - self.clock.now_s();
            if wait > 0.0 {
                tokio::time::sleep(Duration::from_secs_f64(wait)).await;
            }
            let pose = self.pose_at(t_s);
            let image = self.renderer.render(
                &pose,
                &self.board,
                self.seed.wrapping_mul(1_000_003).wrapping_add(k),
            );
            Ok(CapturedFrame { t_s, image })
        })
    }
}

/// A live camera: the source, the truth when simulated, the image size.
pub type LiveCamera = (Box<dyn FrameSource>, Option<CameraModel>, (u32, u32));

/// How `--live` captures from a V4L2 camera: format, size and rate from the flags, else from
/// `--config bench.toml`'s `[camera]`, else YUYV at 30 Hz (the size has no default).
#[derive(clap::Args, Debug, Clone, Default)]
pub struct LiveCameraArgs {
    /// Live V4L2: pixel format GREY, YUYV or MJPG (default: the config's, else YUYV).
    #[arg(long, requires = "live")]
    pub format: Option<crhf_devices::camera::CameraFormat>,
    /// Live V4L2: frame rate (Hz) (default: the config's, else 30).
    #[arg(long, requires = "live")]
    pub rate_hz: Option<u32>,
    /// Live V4L2: take format, size, rate, buffers and timestamp offset from this bench.toml's
    /// `[camera]` (flags given win).
    #[arg(long, requires = "live")]
    pub config: Option<PathBuf>,
}

/// The V4L2 settings for `path`: flags first, then `camera` (a bench.toml's `[camera]`), then
/// YUYV at 30 Hz; the size must come from one of them.
pub fn v4l2_settings(
    path: &str,
    flags: &LiveCameraArgs,
    size: Option<(u32, u32)>,
    camera: Option<&crhf_daemon::config::CameraConfig>,
) -> anyhow::Result<crhf_devices::camera::v4l2::V4l2Config> {
    use crhf_devices::camera::{v4l2::V4l2Config, CameraFormat};
    let (width, height) = size.or(camera.map(|c| (c.width, c.height))).context(
        "a V4L2 camera needs --width and --height (or --config bench.toml with a [camera])",
    )?;
    let format = flags
        .format
        .or(camera.map(|c| c.format))
        .unwrap_or(CameraFormat::Yuyv);
    let rate = flags.rate_hz.or(camera.map(|c| c.rate_hz)).unwrap_or(30);
    if rate == 0 {
        anyhow::bail!("--rate-hz 0: must be positive");
    }
    let mut cfg = V4l2Config::new(path, format, width, height, rate);
    if let Some(c) = camera {
        cfg.buffers = c.buffers;
        cfg.timestamp_offset_s = c.timestamp_offset_ms * 1e-3;
    }
    Ok(cfg)
}

/// The camera at `address`: `sim:chessboard?…` (the mocks), or `v4l2:/dev/videoN` at the
/// format, size and rate [`v4l2_settings`] picks.
pub fn open_camera(
    address: &str,
    size: Option<(u32, u32)>,
    flags: &LiveCameraArgs,
    clock: SharedClock,
) -> anyhow::Result<LiveCamera> {
    let addr: Address = address.parse()?;
    match &addr {
        Address::Sim { kind, .. } if kind == "chessboard" => {
            let s = MovingChessboard::open(&addr, clock)?;
            let cam = *s.renderer.camera();
            Ok((Box::new(s), Some(cam), (cam.width, cam.height)))
        }
        #[cfg(feature = "v4l2")]
        Address::V4l2 { path } => {
            let camera = match &flags.config {
                Some(p) => crate::load_bench_toml(p)?.0.camera,
                None => None,
            };
            let cfg = v4l2_settings(path, flags, size, camera.as_ref())?;
            let wh = (cfg.width, cfg.height);
            eprintln!(
                "{}: {}x{} {} at {} Hz",
                cfg.name(),
                cfg.width,
                cfg.height,
                cfg.format,
                cfg.rate_hz
            );
            let src = crhf_devices::camera::v4l2::V4l2Source::open(cfg, clock)?;
            Ok((Box::new(src), None, wh))
        }
        other => {
            let _ = (size, flags);
            anyhow::bail!(
                "--live {other}: not a live camera (sim:chessboard, or v4l2:/dev/videoN in a build with the v4l2 feature)"
            )
        }
    }
}

/// Record the captured views as a camera-calibration run directory (docs/run-directory.md).
pub fn write_run(
    dir: &Path,
    cap: &LiveCapture,
    board: ChessboardSection,
    size: (u32, u32),
    truth: Option<&CameraModel>,
    device: &str,
) -> anyhow::Result<()> {
    let camera = match truth {
        Some(c) => CameraSection::from_model(c),
        None => CameraSection {
            width: size.0,
            height: size.1,
            fx: None,
            fy: None,
            cx: None,
            cy: None,
            distortion: None,
        },
    };
    let p = cap.coverage.progress();
    let meta = RunToml {
        camera,
        tag: None,
        rig: None,
        run: RunSection {
            kind: RunKind::CameraCalibration,
            chessboard: None,
            description: Some(format!(
                "crhf calibrate camera --live {device}: {} views auto-captured of {} frames ({} with the board) in {:.1} s, recorded {}; coverage x {:.0}% y {:.0}% size {:.0}% skew {:.0}%{}",
                cap.views.len(),
                cap.frames_seen,
                cap.frames_detected,
                cap.elapsed_s,
                crhf_runs::camera_file::utc_now(),
                100.0 * p[0],
                100.0 * p[1],
                100.0 * p[2],
                100.0 * p[3],
                if truth.is_some() { "; [camera] is the simulator's truth" } else { "" }
            )),
        },
        chessboard: Some(board),
    };
    let mut w = RunDirWriter::create(dir, &meta, false, false)?;
    for (k, v) in cap.views.iter().enumerate() {
        w.frame(k as u64, v.t_s, &v.image)?;
    }
    w.flush()?;
    crhf_runs::mcap_export::write_beside(dir);
    Ok(())
}

/// Default run directory of a live capture.
pub fn default_run_dir() -> PathBuf {
    let unix = std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map(|d| d.as_secs())
        .unwrap_or(0);
    PathBuf::from(format!("camera-live-{unix}"))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn live_v4l2_settings_come_from_flags_then_config_then_defaults() {
        use crhf_devices::camera::CameraFormat;
        let none = LiveCameraArgs::default();
        let e = v4l2_settings("/dev/video0", &none, None, None).unwrap_err();
        assert!(e.to_string().contains("--width and --height"), "{e}");
        let c = v4l2_settings("/dev/video0", &none, Some((640, 480)), None).unwrap();
        assert_eq!(
            (c.format, c.width, c.height, c.rate_hz),
            (CameraFormat::Yuyv, 640, 480, 30)
        );
        let cam: crhf_daemon::config::CameraConfig = toml_camera(
            "address = \"v4l2:/dev/video2\"\nformat = \"GREY\"\nwidth = 1280\nheight = 800\nrate_hz = 60\nbuffers = 6\ntimestamp_offset_ms = 12.5\n",
        );
        let c = v4l2_settings("/dev/video2", &none, None, Some(&cam)).unwrap();
        assert_eq!(
            (c.format, c.width, c.height, c.rate_hz, c.buffers),
            (CameraFormat::Grey, 1280, 800, 60, 6)
        );
        assert!((c.timestamp_offset_s - 0.0125).abs() < 1e-12);
        let flags = LiveCameraArgs {
            format: Some(CameraFormat::Mjpg),
            rate_hz: Some(15),
            config: None,
        };
        let c = v4l2_settings("/dev/video2", &flags, Some((320, 240)), Some(&cam)).unwrap();
        assert_eq!(
            (c.format, c.width, c.height, c.rate_hz),
            (CameraFormat::Mjpg, 320, 240, 15)
        );
        let zero = LiveCameraArgs {
            rate_hz: Some(0),
            ..LiveCameraArgs::default()
        };
        assert!(v4l2_settings("/dev/video0", &zero, Some((8, 8)), None).is_err());
    }

    fn toml_camera(text: &str) -> crhf_daemon::config::CameraConfig {
        crhf_runs::rundir::parse_toml(std::path::Path::new("bench.toml"), text).unwrap()
    }

    fn grid(cols: usize, rows: usize, x0: f64, y0: f64, step: f64) -> Vec<Point2<f64>> {
        (0..rows)
            .flat_map(|r| {
                (0..cols).map(move |c| Point2::new(x0 + c as f64 * step, y0 + r as f64 * step))
            })
            .collect()
    }

    #[test]
    fn params_of_known_boards() {
        // A square-on board centred in a 500×500 image, 200 px across: x = y = 0.5, no skew,
        // size = 200 / 500.
        let c = grid(5, 5, 150.0, 150.0, 50.0);
        let p = view_params(&c, 5, 500, 500).unwrap();
        assert!(
            (p.x - 0.5).abs() < 1e-9 && (p.y - 0.5).abs() < 1e-9,
            "{p:?}"
        );
        assert!(p.skew.abs() < 1e-9 && (p.size - 0.4).abs() < 1e-9, "{p:?}");
        // The same board in the top-left corner: x = y = 0.
        let p = view_params(&grid(5, 5, 0.0, 0.0, 50.0), 5, 500, 500).unwrap();
        assert!(p.x < 1e-9 && p.y < 1e-9, "{p:?}");
        // Sheared by 0.25 rad at the top-right corner: skew = 2 × 0.25.
        let s = 0.25f64.tan();
        let sheared: Vec<Point2<f64>> = c
            .iter()
            .map(|q| Point2::new(q.x + s * (q.y - 150.0), q.y))
            .collect();
        let p = view_params(&sheared, 5, 500, 500).unwrap();
        assert!((p.skew - 0.5).abs() < 1e-6, "{p:?}");
    }

    #[test]
    fn coverage_needs_spread_views() {
        let mut cov = Coverage::default();
        let v = |x, y, size, skew| ViewParams { x, y, size, skew };
        cov.views.push(v(0.5, 0.5, 0.3, 0.0));
        assert!(!cov.adds(&v(0.55, 0.5, 0.3, 0.05), 0.2), "too close");
        assert!(cov.adds(&v(0.1, 0.5, 0.3, 0.0), 0.2));
        for (x, y, s, k) in [(0.0, 0.0, 0.2, 0.0), (0.8, 0.9, 0.7, 0.6)] {
            cov.views.push(v(x, y, s, k));
        }
        assert_eq!(cov.progress(), [1.0, 1.0, 1.0, 1.0]);
        assert!(!cov.enough(15, 40), "three views are not enough");
        assert!(cov.enough(3, 40));
        assert!(cov.bars().starts_with("x [##########] 100%"));
    }
}
