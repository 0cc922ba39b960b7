//! `crhf calibrate camera RUN`: chessboard detection over a run's frames, Zhang calibration,
//! camera.toml + OpenCV YAML + a residual plot (paper §2.1–2.2); `--import` reads other tools' files.
//!
//! Output: a table of every frame (used, rejected with the reason, or outlier, with its RMS), the
//! overall RMS and intrinsics (with 1σ), and, where run.toml has nominal intrinsics, the
//! difference to them (for synthetic runs that is the truth).

use anyhow::Context;
use crhf_estimator::chessboard::{
    board_points, detect_chessboard, BoardRejection, DetectorOptions,
};
use crhf_estimator::zhang::{calibrate, Calibration, CalibrationOptions};
use crhf_estimator::CameraModel;
use crhf_runs::camera_file::{self, CalibrationMeta, ImportOptions};
use crhf_runs::rundir::{ChessboardSection, RunDir, RunDirError, RunKind};
use nalgebra::Point2;
use std::path::{Path, PathBuf};

/// Arguments of `crhf calibrate camera`.
#[derive(clap::Args, Debug)]
pub struct CameraCalibArgs {
    /// Run directory of chessboard views (`[run] kind = "camera_calibration"`).
    #[arg(required_unless_present_any = ["import", "live"])]
    pub run: Option<PathBuf>,
    /// Capture live instead: `sim:chessboard?seed=1` (the mocks' moving board) or
    /// `v4l2:/dev/video0` (with --width, --height, or --config); views are auto-captured by coverage.
    #[arg(long, conflicts_with_all = ["run", "import"])]
    pub live: Option<String>,
    /// Live: the board's inner corners, COLSxROWS.
    #[arg(long, default_value = "10x7", requires = "live")]
    pub board: String,
    /// Live: the board's square edge (m).
    #[arg(long, default_value_t = 0.07, requires = "live")]
    pub square_m: f64,
    /// Live: views needed once x, y, size and skew are covered.
    #[arg(long, default_value_t = 15, requires = "live")]
    pub min_views: usize,
    /// Live: stop capturing at this many views whatever the coverage.
    #[arg(long, default_value_t = 40, requires = "live")]
    pub max_views: usize,
    /// Live: give up after this long (s).
    #[arg(long, default_value_t = 300.0, requires = "live")]
    pub timeout_s: f64,
    /// Live: run directory the captured views are recorded to (default camera-live-{time}).
    #[arg(long, requires = "live")]
    pub record: Option<PathBuf>,
    /// Live V4L2: format, rate, bench.toml.
    #[command(flatten)]
    pub camera: crate::calibrate_camera_live::LiveCameraArgs,
    /// camera.toml to write (default RUN/camera.toml; with --import, camera.toml here).
    #[arg(long)]
    pub out: Option<PathBuf>,
    /// OpenCV YAML to write as well (default: beside --out, `<stem>_opencv.yaml`).
    #[arg(long)]
    pub yaml: Option<PathBuf>,
    /// Do not write the OpenCV YAML.
    #[arg(long)]
    pub no_yaml: bool,
    /// Residual plot (default: beside --out, `<stem>_residuals.png`).
    #[arg(long)]
    pub residuals_png: Option<PathBuf>,
    /// Fix k3 = 0 (narrow lenses, where k3 is not determined).
    #[arg(long)]
    pub fix_k3: bool,
    /// Fix p1 = p2 = 0.
    #[arg(long)]
    pub zero_tangential: bool,
    /// Fix fx / fy to this ratio.
    #[arg(long)]
    pub aspect_ratio: Option<f64>,
    /// Estimate skew too (reported only: the OpenCV model has none).
    #[arg(long)]
    pub estimate_skew: bool,
    /// Keep views flagged as outliers in the final fit.
    #[arg(long)]
    pub keep_outliers: bool,
    /// Import a calibration instead: OpenCV YAML, ROS camera_info YAML, Kalibr camchain, camera.toml.
    #[arg(long, conflicts_with = "run")]
    pub import: Option<PathBuf>,
    /// Camera of a Kalibr camchain to import (default cam0).
    #[arg(long, requires = "import")]
    pub kalibr_camera: Option<String>,
    /// Image width, when the imported file has none.
    #[arg(long, requires = "height")]
    pub width: Option<u32>,
    /// Image height, when the imported file has none.
    #[arg(long, requires = "width")]
    pub height: Option<u32>,
}

/// What became of one frame.
#[derive(Debug, Clone, PartialEq)]
pub enum FrameStatus {
    /// A complete board was found; `view` indexes [`CameraCalibOutcome::calibration`]'s views.
    Detected {
        /// Index into the calibration's views.
        view: usize,
    },
    /// No usable board, and why.
    Rejected(BoardRejection),
    /// The image could not be read.
    Unreadable(String),
}

/// One frame of the run and its fate.
#[derive(Debug, Clone, PartialEq)]
pub struct FrameOutcome {
    /// Frame number.
    pub frame: u64,
    /// Image path relative to the run.
    pub file: String,
    /// Detection result.
    pub status: FrameStatus,
}

/// Everything a camera calibration of a run produced.
#[derive(Debug, Clone)]
pub struct CameraCalibOutcome {
    /// The calibration (views in detection order).
    pub calibration: Calibration,
    /// Every frame of frames.csv, in order.
    pub frames: Vec<FrameOutcome>,
    /// The board.
    pub board: ChessboardSection,
    /// Nominal camera of run.toml, when it has one (the truth, for synthetic runs).
    pub nominal: Option<CameraModel>,
    /// Detected corners of each calibration view.
    pub corners: Vec<Vec<Point2<f64>>>,
    /// Set when the five-coefficient fit folded the image over and k3 was fixed at 0.
    pub k3_refit: Option<K3Refit>,
}

/// Why a calibration was fitted again with k3 = 0, and what the five-coefficient fit was.
#[derive(Debug, Clone)]
pub struct K3Refit {
    /// What [`CameraModel::validate`] said of the five-coefficient fit.
    pub reason: String,
    /// The five-coefficient fit, not written.
    pub full: CameraModel,
    /// Its RMS reprojection error, px.
    pub full_rms_px: f64,
}

impl CameraCalibOutcome {
    /// Frames rejected by detection.
    pub fn rejected(&self) -> usize {
        self.frames
            .iter()
            .filter(|f| !matches!(f.status, FrameStatus::Detected { .. }))
            .count()
    }
    /// Views left out as outliers.
    pub fn outliers(&self) -> usize {
        self.calibration.views.iter().filter(|v| !v.used).count()
    }
}

fn options_from(a: &CameraCalibArgs) -> CalibrationOptions {
    CalibrationOptions {
        estimate_skew: a.estimate_skew,
        fix_k3: a.fix_k3,
        zero_tangential: a.zero_tangential,
        aspect_ratio: a.aspect_ratio,
        drop_outliers: !a.keep_outliers,
        ..CalibrationOptions::default()
    }
}

/// Detect the board in every frame (in parallel) and calibrate.
pub fn calibrate_run(run: &Path, opts: &CalibrationOptions) -> anyhow::Result<CameraCalibOutcome> {
    let rd = RunDir::open(run)?;
    let toml_path = run.join("run.toml");
    if rd.meta.run.kind != RunKind::CameraCalibration {
        return Err(RunDirError {
            kind: crhf_platform::ErrorKind::BadInput,
            file: toml_path,
            line: None,
            field: Some("run.kind".into()),
            msg: format!(
                "is {:?}; camera calibration needs kind = \"camera_calibration\"",
                rd.meta.run.kind
            ),
        }
        .into());
    }
    let board = rd.meta.chessboard().ok_or_else(|| RunDirError {
        kind: crhf_platform::ErrorKind::BadInput,
        file: toml_path.clone(),
        line: None,
        field: Some("chessboard".into()),
        msg: "missing [chessboard] cols, rows, square_m".into(),
    })?;
    if board.cols < 3 || board.rows < 3 || !(board.square_m > 0.0 && board.square_m.is_finite()) {
        return Err(RunDirError {
            kind: crhf_platform::ErrorKind::BadInput,
            file: toml_path,
            line: None,
            field: Some("chessboard".into()),
            msg: format!(
                "{}x{} inner corners of {} m: need at least 3x3 and a positive square size",
                board.cols, board.rows, board.square_m
            ),
        }
        .into());
    }
    let (cols, rows) = (board.cols as usize, board.rows as usize);
    let (width, height) = (rd.meta.camera.width, rd.meta.camera.height);
    let bar = crhf_runs::progress::bar(rd.frames.len() as u64, "detecting boards");
    // Detection in parallel over the frames (the machine has 2 cores).
    let threads = std::thread::available_parallelism()
        .map(|n| n.get())
        .unwrap_or(1)
        .clamp(1, 4);
    let frames = &rd.frames;
    let mut results: Vec<Option<Result<Vec<Point2<f64>>, FrameStatus>>> = vec![None; frames.len()];
    std::thread::scope(|s| {
        let chunks: Vec<_> = results
            .chunks_mut(frames.len().div_ceil(threads).max(1))
            .collect();
        let mut start = 0;
        for chunk in chunks {
            let first = start;
            start += chunk.len();
            let rd = &rd;
            let bar = &bar;
            s.spawn(move || {
                for (k, slot) in chunk.iter_mut().enumerate() {
                    let f = &frames[first + k];
                    let r = match rd.load_frame(f) {
                        Err(e) => Err(FrameStatus::Unreadable(e.to_string())),
                        Ok(img) if img.width != width || img.height != height => {
                            Err(FrameStatus::Unreadable(format!(
                                "image is {}x{}, run.toml [camera] says {width}x{height}",
                                img.width, img.height
                            )))
                        }
                        Ok(img) => detect_chessboard(&img, cols, rows, &DetectorOptions::default())
                            .map(|c| c.corners)
                            .map_err(FrameStatus::Rejected),
                    };
                    *slot = Some(r);
                    bar.inc(1);
                }
            });
        }
    });
    bar.finish_and_clear();
    let mut out_frames = Vec::with_capacity(frames.len());
    let mut corners = Vec::new();
    for (f, r) in frames.iter().zip(results) {
        let status = match r {
            Some(Ok(c)) => {
                corners.push(c);
                FrameStatus::Detected {
                    view: corners.len() - 1,
                }
            }
            Some(Err(s)) => s,
            None => FrameStatus::Unreadable("not processed".into()),
        };
        out_frames.push(FrameOutcome {
            frame: f.frame,
            file: f.file.clone(),
            status,
        });
    }
    let needed = opts.min_views.max(2);
    if corners.len() < needed {
        let reasons: Vec<String> = out_frames
            .iter()
            .filter_map(|f| match &f.status {
                FrameStatus::Rejected(r) => Some(format!("frame {}: {r}", f.frame)),
                FrameStatus::Unreadable(e) => Some(format!("frame {}: {e}", f.frame)),
                _ => None,
            })
            .take(5)
            .collect();
        return Err(RunDirError {
            kind: crhf_platform::ErrorKind::BadInput,
            file: run.join("frames.csv"),
            line: None,
            field: None,
            msg: format!(
                "only {} of {} frames show the whole {cols}x{rows} board; calibration needs at least \
                 {needed} (15–25 varied views are recommended){}{}",
                corners.len(),
                frames.len(),
                if reasons.is_empty() { "" } else { ". Rejected: " },
                reasons.join("; ")
            ),
        }
        .into());
    }
    let object = board_points(cols, rows, board.square_m);
    let context = || {
        format!(
            "calibrating from {} views of {}",
            corners.len(),
            run.display()
        )
    };
    let mut calibration =
        calibrate(&object, &corners, width, height, opts).with_context(context)?;
    let mut k3_refit = None;
    // Views that stop short of the image's corners leave k3 free to bend the radial map back
    // before them (OpenCV writes such a lens; camera.toml refuses it, CameraModel::validate):
    // fit again with k3 = 0, which holds over the whole image, and say so.
    // A refit that fails keeps the first fit, whose write then names the fold.
    match calibration.camera.validate() {
        Err(folded) if !opts.fix_k3 && folded.field == "distortion" => {
            let refit_opts = CalibrationOptions {
                fix_k3: true,
                ..*opts
            };
            let refit = calibrate(&object, &corners, width, height, &refit_opts);
            if let Some(refit) = refit.ok().filter(|r| r.camera.validate().is_ok()) {
                k3_refit = Some(K3Refit {
                    reason: folded.msg,
                    full: calibration.camera,
                    full_rms_px: calibration.rms_px,
                });
                calibration = refit;
            }
        }
        _ => {}
    }
    Ok(CameraCalibOutcome {
        calibration,
        frames: out_frames,
        board,
        nominal: rd.meta.camera.nominal(),
        corners,
        k3_refit,
    })
}

/// The table of frames, the RMS and intrinsics, as printed.
pub fn report_text(o: &CameraCalibOutcome) -> String {
    use std::fmt::Write as _;
    let c = &o.calibration;
    let mut s = String::new();
    let _ = writeln!(
        s,
        "{:>6}  {:<22} {:<9} {:>8} {:>8}  note",
        "frame", "file", "status", "rms_px", "max_px"
    );
    for f in &o.frames {
        match &f.status {
            FrameStatus::Detected { view } => {
                let v = &c.views[*view];
                let status = if v.used { "used" } else { "outlier" };
                let note = if v.outlier && v.used {
                    "flagged, kept (--keep-outliers)"
                } else if v.outlier {
                    "left out of the fit"
                } else {
                    ""
                };
                let _ = writeln!(
                    s,
                    "{:>6}  {:<22} {:<9} {:>8.4} {:>8.4}  {note}",
                    f.frame, f.file, status, v.rms_px, v.max_px
                );
            }
            FrameStatus::Rejected(r) => {
                let _ = writeln!(
                    s,
                    "{:>6}  {:<22} {:<9} {:>8} {:>8}  {r}",
                    f.frame, f.file, "rejected", "-", "-"
                );
            }
            FrameStatus::Unreadable(e) => {
                let _ = writeln!(
                    s,
                    "{:>6}  {:<22} {:<9} {:>8} {:>8}  {e}",
                    f.frame, f.file, "unread", "-", "-"
                );
            }
        }
    }
    let k = &c.camera;
    let sd = &c.intrinsics_std;
    let _ = writeln!(
        s,
        "\n{} views used, {} rejected, {} outliers; RMS reprojection error {:.4} px{}",
        c.views_used(),
        o.rejected(),
        o.outliers(),
        c.rms_px,
        if c.converged {
            ""
        } else {
            " (refinement hit its iteration limit)"
        }
    );
    let _ = writeln!(
        s,
        "  fx = {:.4} ± {:.4} px   fy = {:.4} ± {:.4} px",
        k.fx, sd[0], k.fy, sd[1]
    );
    let _ = writeln!(
        s,
        "  cx = {:.4} ± {:.4} px   cy = {:.4} ± {:.4} px",
        k.cx, sd[2], k.cy, sd[3]
    );
    let _ = writeln!(
        s,
        "  k1 k2 p1 p2 k3 = [{:.6}, {:.6}, {:.6}, {:.6}, {:.6}]",
        k.dist[0], k.dist[1], k.dist[2], k.dist[3], k.dist[4]
    );
    if c.skew != 0.0 {
        let _ = writeln!(s, "  skew = {:.5} px (reported only)", c.skew);
    }
    if let Some(r) = &o.k3_refit {
        let f = &r.full;
        let _ = writeln!(
            s,
            "  k3 fixed at 0: the fit with k3 (RMS {:.4} px; fx {:.4} fy {:.4} cx {:.4} cy {:.4}) is \
             not kept: {}. The views reach r ≤ {:.0} px of the principal point; views nearer the \
             image's corners determine k3",
            r.full_rms_px,
            f.fx,
            f.fy,
            f.cx,
            f.cy,
            r.reason,
            covered_radius_px(o, k)
        );
    }
    if let Some(n) = &o.nominal {
        let pct = |a: f64, b: f64| 100.0 * (a - b) / b;
        let _ = writeln!(
            s,
            "  vs run.toml nominal: fx {:+.3}%  fy {:+.3}%  cx {:+.3}%  cy {:+.3}%  undistortion max {:.3} px \
             where the views reach (r ≤ {:.0} px), {:.3} px over the whole image",
            pct(k.fx, n.fx),
            pct(k.fy, n.fy),
            pct(k.cx, n.cx),
            pct(k.cy, n.cy),
            undistortion_difference_within_px(k, n, covered_radius_px(o, n)),
            covered_radius_px(o, n),
            undistortion_difference_px(k, n)
        );
    }
    s
}

/// Radius from `cam`'s principal point of the farthest corner any used view detected: beyond it
/// the distortion polynomial is extrapolated.
pub fn covered_radius_px(o: &CameraCalibOutcome, cam: &CameraModel) -> f64 {
    let c = Point2::new(cam.cx, cam.cy);
    o.calibration
        .views
        .iter()
        .zip(&o.corners)
        .filter(|(v, _)| v.used)
        .flat_map(|(_, px)| px.iter())
        .map(|p| (p - c).norm())
        .fold(0.0, f64::max)
}

/// [`undistortion_difference_px`] over the grid points within `radius_px` of `b`'s principal point.
pub fn undistortion_difference_within_px(a: &CameraModel, b: &CameraModel, radius_px: f64) -> f64 {
    let c = Point2::new(b.cx, b.cy);
    let mut worst: f64 = 0.0;
    for i in 0..=32 {
        for j in 0..=32 {
            let p = Point2::new(
                i as f64 * (a.width as f64 - 1.0) / 32.0,
                j as f64 * (a.height as f64 - 1.0) / 32.0,
            );
            if (p - c).norm() <= radius_px {
                worst = worst.max((a.undistort_pixel(p) - b.undistort_pixel(p)).norm());
            }
        }
    }
    worst
}

/// Largest difference, over a 33×33 grid covering the whole image, between the ideal pixels two
/// cameras undistort the same pixel to (each with its own K).
pub fn undistortion_difference_px(a: &CameraModel, b: &CameraModel) -> f64 {
    undistortion_difference_within_px(a, b, f64::INFINITY)
}

/// camera.toml metadata of an outcome.
pub fn meta_of(o: &CameraCalibOutcome, run: &Path, opts: &CalibrationOptions) -> CalibrationMeta {
    let c = &o.calibration;
    let mut fixed = Vec::new();
    if !opts.estimate_skew {
        fixed.push("skew = 0".to_string());
    }
    if opts.fix_k3 {
        fixed.push("k3 = 0".to_string());
    } else if o.k3_refit.is_some() {
        fixed.push("k3 = 0 (the fit with k3 folded the image over before its corners)".to_string());
    }
    if opts.zero_tangential {
        fixed.push("p1 = p2 = 0".to_string());
    }
    if let Some(r) = opts.aspect_ratio {
        fixed.push(format!("fx/fy = {r}"));
    }
    CalibrationMeta {
        rms_px: Some(c.rms_px),
        views_used: Some(c.views_used()),
        views_rejected: Some(o.rejected()),
        views_outliers: Some(o.outliers()),
        board: Some(format!(
            "{}x{} inner corners, {} m squares",
            o.board.cols, o.board.rows, o.board.square_m
        )),
        std_dev: Some(c.intrinsics_std.to_vec()),
        skew_px: opts.estimate_skew.then_some(c.skew),
        fixed: Some(fixed),
        written_utc: Some(camera_file::utc_now()),
        tool: Some(camera_file::tool_version()),
        provenance: Some(format!(
            "chessboard calibration (Zhang + LM) of run {} ({} frames)",
            run.display(),
            o.frames.len()
        )),
    }
}

fn beside(out: &Path, suffix: &str) -> PathBuf {
    let stem = out
        .file_stem()
        .map(|s| s.to_string_lossy().into_owned())
        .unwrap_or_else(|| "camera".into());
    out.with_file_name(format!("{stem}{suffix}"))
}

/// Plot the residuals: image-plane arrows (magnified) and a (du, dv) scatter with the RMS circle.
pub fn residual_plot(o: &CameraCalibOutcome, path: &Path) -> anyhow::Result<()> {
    use plotters::prelude::*;
    let c = &o.calibration;
    let (w, h) = (c.camera.width as f64, c.camera.height as f64);
    let root = BitMapBackend::new(path, (1400, 640)).into_drawing_area();
    root.fill(&WHITE)?;
    let (left, right) = root.split_horizontally(760);
    let max_res = c
        .views
        .iter()
        .filter(|v| v.used)
        .flat_map(|v| v.residuals.iter().map(|r| r.norm()))
        .fold(1e-6, f64::max);
    // Arrows of the largest residual ≈ 4 % of the image width.
    let mag = (0.04 * w / max_res).max(1.0).round();
    let mut chart = ChartBuilder::on(&left)
        .caption(
            format!(
                "reprojection residuals ×{mag:.0} (RMS {:.4} px, {} views)",
                c.rms_px,
                c.views_used()
            ),
            ("sans-serif", 18),
        )
        .margin(12)
        .x_label_area_size(32)
        .y_label_area_size(44)
        .build_cartesian_2d(0f64..w, -h..0f64)?;
    // v grows downwards in images: plot −v, label v.
    chart
        .configure_mesh()
        .x_desc("u (px)")
        .y_desc("v (px)")
        .y_label_formatter(&|v| format!("{:.0}", -v))
        .draw()?;
    for (k, v) in c.views.iter().enumerate() {
        let colour = if v.used {
            Palette99::pick(k).to_rgba()
        } else {
            RED.to_rgba()
        };
        let pts = &o.corners[k];
        chart.draw_series(pts.iter().zip(&v.residuals).map(|(p, r)| {
            PathElement::new(
                vec![(p.x, -p.y), (p.x + mag * r.x, -(p.y + mag * r.y))],
                colour.stroke_width(1),
            )
        }))?;
        chart.draw_series(
            pts.iter()
                .map(|p| Circle::new((p.x, -p.y), 1, colour.filled())),
        )?;
    }
    let lim = c
        .views
        .iter()
        .filter(|v| v.used)
        .flat_map(|v| v.residuals.iter().map(|r| r.x.abs().max(r.y.abs())))
        .fold(3.0 * c.rms_px, f64::max)
        * 1.1;
    let mut sc = ChartBuilder::on(&right)
        .caption("residual (projected − detected)", ("sans-serif", 18))
        .margin(12)
        .x_label_area_size(32)
        .y_label_area_size(52)
        .build_cartesian_2d(-lim..lim, -lim..lim)?;
    sc.configure_mesh()
        .x_desc("du (px)")
        .y_desc("dv (px, down)")
        .y_label_formatter(&|v| format!("{:.2}", -v))
        .draw()?;
    for (k, v) in c.views.iter().enumerate() {
        let colour = if v.used {
            Palette99::pick(k).to_rgba()
        } else {
            RED.to_rgba()
        };
        sc.draw_series(
            v.residuals
                .iter()
                .filter(|r| r.x.abs() <= lim && r.y.abs() <= lim)
                .map(|r| Circle::new((r.x, -r.y), 2, colour.filled())),
        )?;
    }
    let circle: Vec<(f64, f64)> = (0..=64)
        .map(|i| {
            let t = i as f64 / 64.0 * std::f64::consts::TAU;
            (c.rms_px * t.cos(), c.rms_px * t.sin())
        })
        .collect();
    sc.draw_series(std::iter::once(PathElement::new(
        circle,
        BLACK.stroke_width(2),
    )))?
    .label(format!("RMS {:.4} px", c.rms_px))
    .legend(|(x, y)| PathElement::new(vec![(x, y), (x + 16, y)], BLACK.stroke_width(2)));
    sc.configure_series_labels()
        .background_style(WHITE.mix(0.8))
        .border_style(BLACK)
        .draw()?;
    root.present()?;
    Ok(())
}

fn import(a: &CameraCalibArgs, src: &Path) -> anyhow::Result<()> {
    let opts = ImportOptions {
        kalibr_camera: a.kalibr_camera.clone(),
        size: a.width.zip(a.height),
    };
    let imp = camera_file::import_camera(src, &opts)?;
    let out = a
        .out
        .clone()
        .unwrap_or_else(|| PathBuf::from("camera.toml"));
    let mut meta = imp.meta.clone().unwrap_or_default();
    meta.written_utc = Some(camera_file::utc_now());
    meta.tool = Some(camera_file::tool_version());
    meta.provenance = Some(format!("imported from {} ({})", src.display(), imp.format));
    camera_file::write_camera_toml(&out, &imp.camera, Some(&meta))?;
    let k = &imp.camera;
    println!(
        "imported {} ({}): {}x{}, fx {:.4} fy {:.4} cx {:.4} cy {:.4}, k1 k2 p1 p2 k3 = {:?}",
        src.display(),
        imp.format,
        k.width,
        k.height,
        k.fx,
        k.fy,
        k.cx,
        k.cy,
        k.dist
    );
    println!("wrote {}", out.display());
    if !a.no_yaml {
        if let Some(y) = &a.yaml {
            camera_file::write_opencv_yaml(y, k, meta.rms_px)?;
            println!("wrote {}", y.display());
        }
    }
    Ok(())
}

/// `--live`: capture views by coverage into a run directory; returns it and a provenance note.
fn capture_live(a: &CameraCalibArgs, address: &str) -> anyhow::Result<(PathBuf, String)> {
    use crate::calibrate_camera_live as live;
    let (cols, rows) = a
        .board
        .split_once(['x', 'X'])
        .and_then(|(c, r)| Some((c.trim().parse::<u32>().ok()?, r.trim().parse::<u32>().ok()?)))
        .filter(|(c, r)| *c >= 3 && *r >= 3)
        .with_context(|| {
            format!(
                "--board {:?}: expected COLSxROWS inner corners, e.g. 10x7",
                a.board
            )
        })?;
    if !(a.square_m > 0.0 && a.square_m.is_finite()) {
        anyhow::bail!("--square-m {}: must be positive", a.square_m);
    }
    let dir = a.record.clone().unwrap_or_else(live::default_run_dir);
    if dir.join("run.toml").exists() {
        anyhow::bail!(
            "{}: already holds a run (choose another --record)",
            dir.display()
        );
    }
    let opts = live::LiveOptions {
        min_views: a.min_views.max(3),
        max_views: a.max_views.max(a.min_views.max(3)),
        timeout_s: a.timeout_s,
        ..live::LiveOptions::default()
    };
    let rt = crhf_daemon::runtime()?;
    let cap = rt.block_on(async {
        let clock: crhf_clock::SharedClock = std::sync::Arc::new(crhf_clock::MonotonicClock::new());
        let size = a.width.zip(a.height);
        let (mut src, truth, wh) = live::open_camera(address, size, &a.camera, clock)?;
        eprintln!(
            "live capture from {address}: show the {cols}x{rows} board at every position, size and tilt; \
             still views that add coverage are captured"
        );
        let cap = live::capture(src.as_mut(), cols as usize, rows as usize, &opts).await?;
        anyhow::Ok((cap, truth, wh))
    })?;
    let (cap, truth, wh) = cap;
    live::write_run(
        &dir,
        &cap,
        ChessboardSection {
            cols,
            rows,
            square_m: a.square_m,
        },
        wh,
        truth.as_ref(),
        address,
    )?;
    let p = cap.coverage.progress();
    let note = format!(
        "live capture from {address}: {} views auto-captured of {} frames in {:.1} s, coverage x {:.0}% y {:.0}% size {:.0}% skew {:.0}%",
        cap.views.len(),
        cap.frames_seen,
        cap.elapsed_s,
        100.0 * p[0],
        100.0 * p[1],
        100.0 * p[2],
        100.0 * p[3]
    );
    eprintln!("{note}; recorded {}", dir.display());
    Ok((dir, note))
}

/// Every frame's fate as the per-view table `crhf report` draws.
pub fn view_errors(o: &CameraCalibOutcome) -> Vec<crhf_runs::report_calib::ViewError> {
    o.frames
        .iter()
        .map(|f| {
            let (status, rms, max) = match &f.status {
                FrameStatus::Detected { view } => {
                    let v = &o.calibration.views[*view];
                    (
                        if v.used { "used" } else { "outlier" },
                        Some(v.rms_px),
                        Some(v.max_px),
                    )
                }
                FrameStatus::Rejected(_) => ("rejected", None, None),
                FrameStatus::Unreadable(_) => ("unread", None, None),
            };
            crhf_runs::report_calib::ViewError {
                frame: f.frame,
                file: f.file.clone(),
                status: status.into(),
                rms_px: rms,
                max_px: max,
            }
        })
        .collect()
}

/// Calibrate `run` with the default options and write camera.toml to `out` (no YAML, no plots):
/// the camera step of `crhf sim` on the realistic bench.
pub fn calibrate_to_file(run: &Path, out: &Path) -> anyhow::Result<CameraCalibOutcome> {
    let opts = CalibrationOptions::default();
    let outcome = calibrate_run(run, &opts)?;
    let meta = meta_of(&outcome, run, &opts);
    camera_file::write_camera_toml(out, &outcome.calibration.camera, Some(&meta))?;
    Ok(outcome)
}

/// The realistic bench's camera step (`crhf sim`, `crhf bench accuracy --bench realistic`):
/// 20 chessboard views rendered through `lens` into the run directory `dir` (seed `seed`),
/// calibrated; camera.toml written in `dir`. Returns its path and the outcome.
pub fn calibrate_synthetic(
    dir: &Path,
    lens: CameraModel,
    seed: u64,
) -> anyhow::Result<(PathBuf, CameraCalibOutcome)> {
    let opts = crhf_runs::synth_camera::CameraSynthOptions {
        camera: lens,
        bad_views: false,
        ..Default::default()
    };
    crhf_runs::synth_camera::write_camera_calibration_run(dir, seed, &opts)?;
    let out = dir.join("camera.toml");
    let outcome = calibrate_to_file(dir, &out)?;
    Ok((out, outcome))
}

/// Run `crhf calibrate camera`.
pub fn run(a: CameraCalibArgs) -> anyhow::Result<()> {
    if let Some(src) = &a.import {
        return import(&a, src);
    }
    let mut live_note = None;
    let run = match (&a.run, &a.live) {
        (Some(r), _) => r.clone(),
        (None, Some(addr)) => {
            let (dir, note) = capture_live(&a, addr)?;
            live_note = Some(note);
            dir
        }
        (None, None) => anyhow::bail!("give a run directory, --live ADDRESS or --import FILE"),
    };
    let opts = options_from(&a);
    let outcome = calibrate_run(&run, &opts)?;
    print!("{}", report_text(&outcome));
    let out = a.out.clone().unwrap_or_else(|| run.join("camera.toml"));
    let mut meta = meta_of(&outcome, &run, &opts);
    if let (Some(n), Some(p)) = (live_note, meta.provenance.as_mut()) {
        *p = format!("{p}; {n}");
    }
    camera_file::write_camera_toml(&out, &outcome.calibration.camera, Some(&meta))?;
    println!("wrote {}", out.display());
    if !a.no_yaml {
        let y = a
            .yaml
            .clone()
            .unwrap_or_else(|| beside(&out, "_opencv.yaml"));
        camera_file::write_opencv_yaml(
            &y,
            &outcome.calibration.camera,
            Some(outcome.calibration.rms_px),
        )?;
        println!("wrote {}", y.display());
        let ros = camera_file::camera_info_path(&out);
        camera_file::write_ros_camera_info(&ros, &outcome.calibration.camera, "crhf_camera")?;
        println!("wrote {}", ros.display());
    }
    let views = crhf_runs::report_calib::views_csv_for(&out);
    crhf_runs::report_calib::write_views_csv(&views, &view_errors(&outcome))?;
    println!("wrote {}", views.display());
    let png = a
        .residuals_png
        .clone()
        .unwrap_or_else(|| beside(&out, "_residuals.png"));
    match residual_plot(&outcome, &png) {
        Ok(()) => println!("wrote {}", png.display()),
        // The numbers are written; a plot that cannot be drawn (no fonts) is not fatal.
        Err(e) => tracing::warn!("residual plot {}: {e:#}", png.display()),
    }
    Ok(())
}
