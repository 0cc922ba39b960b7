//! Synthetic camera-calibration runs: chessboard views rendered through a known distorted camera.
//! The input of Zhang calibration (paper §2.2); run.toml's [camera] holds the truth (docs/run-directory.md).
//!
//! Views are drawn from a seed: each aims the board centre at its own cell of a grid over the
//! image (so corners and edges, where distortion is largest, are covered), at 0.9–2 m (up to 2.9 m towards the rim), tilted up
//! to ±35° about both board axes, some turned by ±90° or 180°. Every view keeps all squares inside
//! the image. Lighting (gain, gradient) varies per view. Optionally one view without a board and
//! one with the board partly outside the image, which calibration must reject with the reason.

use crate::rundir::{CameraSection, ChessboardSection, RunDirWriter, RunKind, RunSection, RunToml};
use anyhow::Context;
use crhf_estimator::pose::from_euler_rpy;
use crhf_estimator::{CameraModel, Pose};
use crhf_hw_mocks::chessboard::Chessboard;
use crhf_hw_mocks::render::{OutputFormat, RenderOptions, Renderer};
use nalgebra::{Point2, Point3, Translation3, Vector3};
use rand::{rngs::StdRng, Rng, SeedableRng};
use std::path::Path;

/// What [`write_camera_calibration_run`] renders.
#[derive(Debug, Clone, PartialEq)]
pub struct CameraSynthOptions {
    /// The true camera (written to run.toml as the nominal camera).
    pub camera: CameraModel,
    /// Good views (all corners visible).
    pub views: usize,
    /// Inner corners per row.
    pub cols: usize,
    /// Inner corners per column.
    pub rows: usize,
    /// Square edge, m.
    pub square_m: f64,
    /// Additive image noise σ, grey levels.
    pub noise_sigma: f64,
    /// Optical blur σ, px.
    pub blur_sigma_px: f64,
    /// Renderer samples per pixel side (8: edges exact to ~0.01 px; 4 leaves ~0.08 px).
    pub supersampling: u32,
    /// Add one view without a board and one with the board partly out of the image.
    pub bad_views: bool,
    /// Renderer threads.
    pub threads: usize,
}

impl CameraSynthOptions {
    /// The default synthetic lens: the paper's camera (docs/architecture.md) with a typical wide-angle
    /// distortion (−14 % radial at the image corners).
    pub fn default_camera() -> CameraModel {
        CameraModel {
            dist: [-0.25, 0.08, 0.0011, -0.0006, -0.01],
            ..CameraModel::paper_default()
        }
    }
}

impl Default for CameraSynthOptions {
    fn default() -> Self {
        Self {
            camera: Self::default_camera(),
            views: 20,
            cols: 10,
            rows: 7,
            square_m: 0.07,
            noise_sigma: 1.5,
            blur_sigma_px: 0.6,
            supersampling: 8,
            bad_views: true,
            threads: 2,
        }
    }
}

/// One planned view.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum PlannedView {
    /// The whole board in view.
    Board(Pose),
    /// No board in view.
    Empty,
    /// Board partly outside the image.
    Partial(Pose),
}

/// Pixels of the board's outer square corners and inner corners, `None` if any is behind the
/// camera.
fn board_pixels(cam: &CameraModel, board: &Chessboard, pose: &Pose) -> Option<Vec<Point2<f64>>> {
    board
        .outer_corners()
        .iter()
        .chain(board.inner_corners().iter())
        .map(|p| cam.project(&(pose * Point3::new(p.x, p.y, 0.0)).coords))
        .collect()
}

/// Edges of the squares sampled along the outline (distortion bends them outward).
fn outline_pixels(cam: &CameraModel, board: &Chessboard, pose: &Pose) -> Option<Vec<Point2<f64>>> {
    let c = board.outer_corners();
    let mut out = Vec::new();
    for k in 0..4 {
        let (a, b) = (c[k], c[(k + 1) % 4]);
        for s in 0..=16 {
            let t = s as f64 / 16.0;
            let p = a + (b - a) * t;
            out.push(cam.project(&(pose * Point3::new(p.x, p.y, 0.0)).coords)?);
        }
    }
    Some(out)
}

fn inside(p: &Point2<f64>, cam: &CameraModel, margin: f64) -> bool {
    p.x >= margin
        && p.y >= margin
        && p.x <= cam.width as f64 - 1.0 - margin
        && p.y <= cam.height as f64 - 1.0 - margin
}

/// A pose putting the board centre on the ray through `target` at depth `d`.
fn pose_towards(
    cam: &CameraModel,
    board: &Chessboard,
    target: Point2<f64>,
    d: f64,
    rpy: (f64, f64, f64),
) -> Pose {
    let ray = cam.pixel_ray(target);
    let centre = ray * d;
    let q = from_euler_rpy(rpy.0, rpy.1, rpy.2);
    Pose::from_parts(Translation3::from(centre - q * board.centre()), q)
}

/// The board faces the camera (its z axis points away) at no more than 65° from the line of sight.
fn faces_camera(pose: &Pose) -> bool {
    let n = pose.rotation * Vector3::z();
    let los = pose.translation.vector.normalize();
    n.dot(&los) > 65f64.to_radians().cos()
}

/// Plan the views of a run from its seed (deterministic).
pub fn plan_views(seed: u64, opts: &CameraSynthOptions) -> anyhow::Result<Vec<PlannedView>> {
    let cam = &opts.camera;
    let board = Chessboard::new(opts.cols, opts.rows, opts.square_m, opts.square_m / 2.0)
        .context("chessboard")?;
    let mut rng = StdRng::seed_from_u64(seed);
    let n = opts.views;
    // A grid of image cells, about as many as views, visited in a shuffled order.
    let gx = ((n as f64 * cam.width as f64 / cam.height as f64)
        .sqrt()
        .ceil() as usize)
        .max(1);
    let gy = n.div_ceil(gx).max(1);
    let mut cells: Vec<(usize, usize)> =
        (0..gy).flat_map(|j| (0..gx).map(move |i| (i, j))).collect();
    for k in (1..cells.len()).rev() {
        cells.swap(k, rng.gen_range(0..=k));
    }
    let turns = [
        0.0,
        0.0,
        0.0,
        0.0,
        std::f64::consts::FRAC_PI_2,
        -std::f64::consts::FRAC_PI_2,
        std::f64::consts::PI,
    ];
    let mut out = Vec::new();
    for k in 0..n {
        let (ci, cj) = cells[k % cells.len()];
        let mut found = None;
        for attempt in 0..400 {
            // Relax towards the image centre and farther away if the cell is hard to fill.
            let relax = (attempt as f64 / 400.0).min(0.8);
            let u = (ci as f64 + rng.gen_range(0.0..1.0)) / gx as f64;
            let v = (cj as f64 + rng.gen_range(0.0..1.0)) / gy as f64;
            let u = 0.5 + (u - 0.5) * (1.0 - relax);
            let v = 0.5 + (v - 0.5) * (1.0 - relax);
            let target = Point2::new(u * (cam.width as f64 - 1.0), v * (cam.height as f64 - 1.0));
            // Boards aimed at the image's edges and corners go farther away (smaller), so corners
            // reach the rim where distortion is largest and calibration would otherwise extrapolate.
            let ecc = (2.0 * (u - 0.5).abs()).max(2.0 * (v - 0.5).abs());
            let d = rng.gen_range(0.9..2.0) + 0.9 * ecc * ecc;
            let tilt = 0.61 * (1.0 - 0.5 * relax);
            let rpy = (
                rng.gen_range(-tilt..tilt),
                rng.gen_range(-tilt..tilt),
                rng.gen_range(-0.3..0.3) + turns[rng.gen_range(0..turns.len())],
            );
            let pose = pose_towards(cam, &board, target, d, rpy);
            if !faces_camera(&pose) {
                continue;
            }
            let ok = outline_pixels(cam, &board, &pose)
                .zip(board_pixels(cam, &board, &pose))
                .is_some_and(|(o, b)| o.iter().chain(b.iter()).all(|p| inside(p, cam, 4.0)));
            if ok {
                found = Some(pose);
                break;
            }
        }
        let pose = found.with_context(|| {
            format!(
                "could not place view {k} of a {}x{} board ({} m squares) in a {}x{} image: \
                 board too large for the field of view",
                opts.cols, opts.rows, opts.square_m, cam.width, cam.height
            )
        })?;
        out.push(PlannedView::Board(pose));
    }
    if opts.bad_views {
        // Partial: board centre near the right edge, some inner corners outside.
        let mut partial = None;
        for _ in 0..200 {
            let target = Point2::new(
                cam.width as f64 * rng.gen_range(0.9..0.98),
                cam.height as f64 * rng.gen_range(0.35..0.65),
            );
            let pose = pose_towards(
                cam,
                &board,
                target,
                rng.gen_range(1.1..1.5),
                (
                    rng.gen_range(-0.2..0.2),
                    rng.gen_range(-0.2..0.2),
                    rng.gen_range(-0.2..0.2),
                ),
            );
            if let Some(px) = board_pixels(cam, &board, &pose) {
                let inner = &px[4..];
                let visible = inner.iter().filter(|p| inside(p, cam, 0.0)).count();
                if visible >= inner.len() / 4 && visible <= inner.len() * 3 / 4 {
                    partial = Some(pose);
                    break;
                }
            }
        }
        let partial = partial.context("could not place the partial view")?;
        let at = |f: f64| ((out.len() as f64 * f) as usize).min(out.len());
        let (a, b) = (at(0.3), at(0.7));
        out.insert(b, PlannedView::Partial(partial));
        out.insert(a, PlannedView::Empty);
    }
    Ok(out)
}

/// The gray renderer of chessboard views for `opts` (sampling, blur, noise, threads).
pub fn chessboard_renderer(opts: &CameraSynthOptions) -> anyhow::Result<Renderer> {
    Renderer::new(
        opts.camera,
        RenderOptions {
            supersampling: opts.supersampling,
            blur_sigma_px: opts.blur_sigma_px,
            noise_sigma: opts.noise_sigma,
            background: [70.0; 3],
            format: OutputFormat::Gray,
            threads: opts.threads.max(1),
            ..Default::default()
        },
    )
    .context("renderer")
}

/// Write a camera-calibration run directory (docs/run-directory.md) to `out`.
///
/// run.toml: `[camera]` = the true camera, `[chessboard]` cols, rows, square_m, `[run] kind =
/// "camera_calibration"`. truth.csv: the board → camera pose of every view showing a board.
pub fn write_camera_calibration_run(
    out: &Path,
    seed: u64,
    opts: &CameraSynthOptions,
) -> anyhow::Result<()> {
    let plan = plan_views(seed, opts)?;
    let board = Chessboard::new(opts.cols, opts.rows, opts.square_m, opts.square_m / 2.0)
        .context("chessboard")?;
    let meta = RunToml {
        camera: CameraSection::from_model(&opts.camera),
        tag: None,
        rig: None,
        run: RunSection {
            kind: RunKind::CameraCalibration,
            chessboard: None,
            description: Some(format!(
                "crhf synth camera-calibration, seed {seed}: {} views of a {}x{} inner-corner board \
                 ({} m squares){}; [camera] is the truth; noise σ {} grey levels, blur σ {} px",
                opts.views,
                opts.cols,
                opts.rows,
                opts.square_m,
                if opts.bad_views {
                    ", plus one view without a board and one with it partly outside the image"
                } else {
                    ""
                },
                opts.noise_sigma,
                opts.blur_sigma_px
            )),
        },
        chessboard: Some(ChessboardSection {
            cols: opts.cols as u32,
            rows: opts.rows as u32,
            square_m: opts.square_m,
        }),
    };
    let base = chessboard_renderer(opts)?;
    let mut w = RunDirWriter::create(out, &meta, false, true)?;
    let mut rng = StdRng::seed_from_u64(seed ^ 0x5eed_cafe);
    for (k, view) in plan.iter().enumerate() {
        let ro = RenderOptions {
            gain: rng.gen_range(0.75..1.15),
            gradient: [rng.gen_range(-0.3..0.3), rng.gen_range(-0.3..0.3)],
            ..base.options().clone()
        };
        let r = base.with_options(ro).context("renderer options")?;
        let t_s = k as f64 * 0.5;
        let noise_seed = seed.wrapping_mul(1000).wrapping_add(k as u64);
        let img = match view {
            PlannedView::Board(p) | PlannedView::Partial(p) => {
                w.truth(t_s, p)?;
                r.render(p, &board, noise_seed)
            }
            PlannedView::Empty => {
                // The board far to the side: only the background (and noise) in view.
                let away = Pose::from_parts(Translation3::new(50.0, 0.0, 1.0), Default::default());
                r.render(&away, &board, noise_seed)
            }
        };
        w.frame(k as u64, t_s, &img)?;
    }
    w.flush()?;
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn plans_are_deterministic_and_cover_the_image() {
        let opts = CameraSynthOptions::default();
        let a = plan_views(7, &opts).unwrap();
        let b = plan_views(7, &opts).unwrap();
        assert_eq!(a, b);
        assert_eq!(a.len(), 22);
        assert_eq!(
            a.iter().filter(|v| matches!(v, PlannedView::Empty)).count(),
            1
        );
        assert_eq!(
            a.iter()
                .filter(|v| matches!(v, PlannedView::Partial(_)))
                .count(),
            1
        );
        // Corners of the good views reach every quadrant's outer part of the image.
        let board = Chessboard::new(10, 7, 0.07, 0.035).unwrap();
        let cam = opts.camera;
        let mut quadrant_reach = [0.0f64; 4];
        for v in &a {
            if let PlannedView::Board(p) = v {
                for q in board_pixels(&cam, &board, p).unwrap() {
                    let (dx, dy) = (q.x - cam.cx, q.y - cam.cy);
                    let k = (dx > 0.0) as usize + 2 * (dy > 0.0) as usize;
                    quadrant_reach[k] = quadrant_reach[k].max((dx * dx + dy * dy).sqrt());
                }
            }
        }
        for r in quadrant_reach {
            assert!(r > 280.0, "corner reach {quadrant_reach:?}");
        }
    }
}
