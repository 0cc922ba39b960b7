//! Planar ray-caster: supersampled pixels → undistorted rays → plane hit → texture, then blur, light, noise.
//! Inverts the camera model of the paper's eq. 1–5 (OpenCV distortion) to render what that camera sees.
//!
//! Pixel convention (docs/conventions.md): pixel (u, v) covers [u − ½, u + ½] × [v − ½, v + ½],
//! the centre of the top-left pixel is (0, 0). Each pixel averages n × n stratified samples
//! (correlated multi-jittered: one per stratum, one per sub-row and sub-column, pattern hashed per
//! pixel, see `sampling::sample_offset`), so edges at any angle are area-averaged without the
//! lattice bias of a fixed grid. Pixels whose footprint the texture reports uniform skip sampling
//! (same value, ~10× faster; see [`crate::scene::PlanarTexture::coverage`]); a pixel one
//! axis-aligned texture edge crosses (a tag cell's or the deck's) takes the exact area on each
//! side of it from its four corners' plane points ([`below_fraction`]), the limit the samples
//! approach; only pixels where edges meet or curves pass are sampled. Each sample's ray is
//! the undistortion of that point by the renderer's own lens ([`lens::Lens`], not the
//! estimator's `CameraModel`), so a point `p` of the plane lands exactly where
//! `Lens::project(p)` (and OpenCV's `projectPoints`) says. Rays are computed once per camera and cached (exact affine rays
//! when there is no distortion). The simulated sensor is linear: samples are averaged in output
//! units, then (in this order) scaled by gain × vignetting × gradient plus offset, blurred
//! (Gaussian, σ px), given additive Gaussian noise (σ grey levels, seeded) and rounded to 8 bits
//! (`sensor`: the illumination map and the blur).

pub mod lens;
mod sampling;
mod sensor;

use crate::scene::{Colour, Coverage, PlanarTexture};
use crhf_estimator::{CameraModel, Image, PixelFormat, Pose};
use lens::Lens;
use rand::{rngs::StdRng, SeedableRng};
use rand_distr::{Distribution, StandardNormal};
use sampling::{pixel_offsets, sample_offset};
use sensor::{gaussian_blur, illumination_map};
use serde::{Deserialize, Serialize};
use std::sync::Arc;
use thiserror::Error;

/// Output pixel format of the renderer.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum OutputFormat {
    /// 8-bit luma (BT.601 weights of the linear colour).
    Gray,
    /// 8-bit RGB.
    Rgb,
}

/// Rendering options; `Default` is a clean 4×4-supersampled RGB frame.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct RenderOptions {
    /// Samples per pixel side (n × n per pixel), 1..=16.
    pub supersampling: u32,
    /// Gaussian blur σ in pixels (0 = none).
    pub blur_sigma_px: f64,
    /// Additive Gaussian noise σ in grey levels (0 = none).
    pub noise_sigma: f64,
    /// Multiplicative gain on the scene radiance (lighting change).
    pub gain: f64,
    /// Additive offset in grey levels (ambient light / black level).
    pub offset: f64,
    /// Vignetting: radiance × (1 − vignetting · (r / r_corner)²), r from the principal point.
    pub vignetting: f64,
    /// Linear illumination gradient: × (1 + g_u·(u − cx)/width + g_v·(v − cy)/height).
    pub gradient: [f64; 2],
    /// Colour where a ray misses the plane or the textured area.
    pub background: Colour,
    /// Output format.
    pub format: OutputFormat,
    /// Threads for the ray-casting pass (1 or 2 make sense on the bench machine).
    pub threads: usize,
    /// Exposure time (s) for motion blur: [`Renderer::render_exposure`] averages this many
    /// instants of it (0 s = the instant itself). The scene's motion over the exposure is the
    /// caller's (see `World::render_at`).
    pub exposure_s: f64,
    /// Instants averaged over the exposure (stratified: the middle of each of n equal slices).
    pub exposure_samples: u32,
}

impl Default for RenderOptions {
    fn default() -> Self {
        Self {
            supersampling: 4,
            blur_sigma_px: 0.0,
            noise_sigma: 0.0,
            gain: 1.0,
            offset: 0.0,
            vignetting: 0.0,
            gradient: [0.0, 0.0],
            background: [40.0; 3],
            format: OutputFormat::Rgb,
            threads: 1,
            exposure_s: 0.0,
            exposure_samples: 4,
        }
    }
}

/// Errors in the renderer's configuration.
#[derive(Debug, Error, PartialEq)]
pub enum RenderError {
    /// An option is out of its range.
    #[error("render option {field} = {value} is out of range ({range})")]
    BadOption {
        /// Option at fault.
        field: &'static str,
        /// Offending value.
        value: f64,
        /// The accepted range.
        range: &'static str,
    },
    /// The camera model is unusable (zero size, non-finite or zero focal length).
    #[error("camera model field {field} = {value} is unusable for rendering")]
    BadCamera {
        /// Field at fault.
        field: &'static str,
        /// Offending value.
        value: f64,
    },
}

impl RenderOptions {
    /// Check every option's range.
    pub fn validate(&self) -> Result<(), RenderError> {
        let bad = |field, value: f64, range| {
            Err(RenderError::BadOption {
                field,
                value,
                range,
            })
        };
        if !(1..=16).contains(&self.supersampling) {
            return bad("supersampling", self.supersampling as f64, "1..=16");
        }
        if !(self.blur_sigma_px >= 0.0 && self.blur_sigma_px <= 50.0) {
            return bad("blur_sigma_px", self.blur_sigma_px, "0..=50");
        }
        if !(self.noise_sigma >= 0.0 && self.noise_sigma <= 255.0) {
            return bad("noise_sigma", self.noise_sigma, "0..=255");
        }
        if !(self.gain >= 0.0 && self.gain.is_finite()) {
            return bad("gain", self.gain, "finite, ≥ 0");
        }
        if !self.offset.is_finite() {
            return bad("offset", self.offset, "finite");
        }
        if !(self.vignetting >= 0.0 && self.vignetting <= 1.0) {
            return bad("vignetting", self.vignetting, "0..=1");
        }
        for g in self.gradient {
            if g.is_nan() || g.abs() > 2.0 {
                return bad("gradient", g, "-2..=2");
            }
        }
        for c in self.background {
            if !(0.0..=255.0).contains(&c) {
                return bad("background", c as f64, "0..=255");
            }
        }
        if !(1..=64).contains(&self.threads) {
            return bad("threads", self.threads as f64, "1..=64");
        }
        if !(self.exposure_s >= 0.0 && self.exposure_s <= 1.0) {
            return bad("exposure_s", self.exposure_s, "0..=1");
        }
        if !(1..=64).contains(&self.exposure_samples) {
            return bad("exposure_samples", self.exposure_samples as f64, "1..=64");
        }
        Ok(())
    }
}

/// Where the sample rays come from: exact affine rays, or a per-sample cache (distortion).
#[derive(Debug, Clone)]
enum Rays {
    /// No distortion: rays are affine in the pixel position, computed as needed.
    Affine,
    /// Undistorted normalised (x, y) of every sample: pixel-major, n² samples per pixel;
    /// and of every pixel corner (u ± ½, v ± ½): (w + 1) × (h + 1), row-major.
    Cached {
        samples: Arc<Vec<[f32; 2]>>,
        corners: Arc<Vec<[f64; 2]>>,
    },
}

/// A frame renderer for one camera: caches the sample rays, reuses them for every frame.
#[derive(Debug, Clone)]
pub struct Renderer {
    camera: CameraModel,
    opts: RenderOptions,
    rays: Rays,
    /// Per-pixel illumination factor (gain × vignetting × gradient), `None` when uniform.
    illumination: Option<Arc<Vec<f32>>>,
}

/// Float image before quantisation: interleaved channels (1 or 3), output units 0..255.
#[derive(Debug, Clone, PartialEq)]
pub struct LinearImage {
    /// Width in pixels.
    pub width: u32,
    /// Height in pixels.
    pub height: u32,
    /// Channels per pixel (1 or 3).
    pub channels: usize,
    /// Row-major interleaved values.
    pub data: Vec<f32>,
}

/// Refuse a camera the renderer cannot use; the error names the field.
fn check_camera(c: &CameraModel) -> Result<(), RenderError> {
    let bad = |field, value: f64| Err(RenderError::BadCamera { field, value });
    if c.width == 0 || c.width > 16384 {
        return bad("width", c.width as f64);
    }
    if c.height == 0 || c.height > 16384 {
        return bad("height", c.height as f64);
    }
    for (field, v) in [("fx", c.fx), ("fy", c.fy)] {
        if !(v.is_finite() && v.abs() > 1e-9) {
            return bad(field, v);
        }
    }
    for (field, v) in [("cx", c.cx), ("cy", c.cy)] {
        if !v.is_finite() {
            return bad(field, v);
        }
    }
    if let Some(d) = c.dist.iter().find(|d| !d.is_finite()) {
        return bad("dist", *d);
    }
    Ok(())
}

impl Renderer {
    /// Build a renderer: validates the options and computes the ray cache (once per camera).
    pub fn new(camera: CameraModel, opts: RenderOptions) -> Result<Self, RenderError> {
        check_camera(&camera)?;
        opts.validate()?;
        let n = opts.supersampling as usize;
        let (w, h) = (camera.width as usize, camera.height as usize);
        let lens = Lens::of(&camera);
        let rays = if lens.is_pinhole() {
            let _ = (w, h);
            Rays::Affine
        } else {
            let corners = (0..(w + 1) * (h + 1))
                .map(|k| {
                    let (u, v) = ((k % (w + 1)) as f64 - 0.5, (k / (w + 1)) as f64 - 0.5);
                    lens.ray(u, v)
                })
                .collect();
            Rays::Cached {
                samples: Arc::new(distorted_rays(&camera, &lens, n, opts.threads)),
                corners: Arc::new(corners),
            }
        };
        let illumination = illumination_map(&camera, &opts).map(Arc::new);
        Ok(Self {
            camera,
            opts,
            rays,
            illumination,
        })
    }

    /// The same camera (and its ray cache) with other options; the cache is rebuilt only if
    /// the supersampling changes.
    pub fn with_options(&self, opts: RenderOptions) -> Result<Self, RenderError> {
        if opts.supersampling != self.opts.supersampling {
            return Self::new(self.camera, opts);
        }
        opts.validate()?;
        let illumination = illumination_map(&self.camera, &opts).map(Arc::new);
        Ok(Self {
            camera: self.camera,
            opts,
            rays: self.rays.clone(),
            illumination,
        })
    }

    /// The camera.
    pub fn camera(&self) -> &CameraModel {
        &self.camera
    }

    /// The options.
    pub fn options(&self) -> &RenderOptions {
        &self.opts
    }

    /// Render `texture` on the plane whose frame maps to the camera frame by `plane_to_camera`
    /// (the plane is its own z = 0). `seed` drives the noise: same seed, same bytes.
    pub fn render<T: PlanarTexture + Sync + ?Sized>(
        &self,
        plane_to_camera: &Pose,
        texture: &T,
        seed: u64,
    ) -> Image {
        let lin = self.render_linear(plane_to_camera, texture, seed);
        self.quantise(lin)
    }

    /// Render an exposure: the scene at each of `instants` (the poses, with each its texture,
    /// at the middles of equal slices of the exposure) averaged in linear units — motion blur as
    /// the sensor integrates it — then lit, blurred, given noise and quantised once, as
    /// [`Self::render`] does for one instant. One instant is exactly [`Self::render`].
    pub fn render_exposure<T: PlanarTexture + Sync>(
        &self,
        instants: &[(Pose, T)],
        seed: u64,
    ) -> Image {
        let Some(((first_pose, first_tex), rest)) = instants.split_first() else {
            return self.quantise(LinearImage {
                width: self.camera.width,
                height: self.camera.height,
                channels: self.channels(),
                data: vec![
                    0.0;
                    (self.camera.width * self.camera.height) as usize * self.channels()
                ],
            });
        };
        let mut img = self.cast(first_pose, first_tex);
        for (pose, tex) in rest {
            let next = self.cast(pose, tex);
            for (a, b) in img.data.iter_mut().zip(&next.data) {
                *a += b;
            }
        }
        let inv = 1.0 / instants.len() as f32;
        if instants.len() > 1 {
            img.data.iter_mut().for_each(|v| *v *= inv);
        }
        self.finish(&mut img, seed);
        self.quantise(img)
    }

    /// Channels of the output format.
    fn channels(&self) -> usize {
        match self.opts.format {
            OutputFormat::Gray => 1,
            OutputFormat::Rgb => 3,
        }
    }

    /// Round a linear image to 8-bit pixels of the output format.
    fn quantise(&self, lin: LinearImage) -> Image {
        let format = match self.opts.format {
            OutputFormat::Gray => PixelFormat::Gray8,
            OutputFormat::Rgb => PixelFormat::Rgb8,
        };
        // Round half up (negative values clamp to 0 first); `as` saturates at 255.
        let data = lin.data.iter().map(|&v| (v.max(0.0) + 0.5) as u8).collect();
        Image {
            width: lin.width,
            height: lin.height,
            format,
            data,
        }
    }

    /// Everything [`Self::render`] does except the final rounding to bytes.
    pub fn render_linear<T: PlanarTexture + Sync + ?Sized>(
        &self,
        plane_to_camera: &Pose,
        texture: &T,
        seed: u64,
    ) -> LinearImage {
        let mut img = self.cast(plane_to_camera, texture);
        self.finish(&mut img, seed);
        img
    }

    /// Light, optical blur and noise, in this order, on a cast image.
    fn finish(&self, img: &mut LinearImage, seed: u64) {
        self.light(img);
        if self.opts.blur_sigma_px > 0.0 {
            gaussian_blur(img, self.opts.blur_sigma_px);
        }
        if self.opts.noise_sigma > 0.0 {
            let mut rng = StdRng::seed_from_u64(seed);
            let s = self.opts.noise_sigma as f32;
            for v in img.data.iter_mut() {
                let z: f32 = StandardNormal.sample(&mut rng);
                *v += s * z;
            }
        }
    }

    /// The ray-casting pass: supersampled area average of the texture, no light or noise.
    fn cast<T: PlanarTexture + Sync + ?Sized>(&self, pose: &Pose, texture: &T) -> LinearImage {
        let (w, h) = (self.camera.width as usize, self.camera.height as usize);
        let ch = match self.opts.format {
            OutputFormat::Gray => 1,
            OutputFormat::Rgb => 3,
        };
        let mut data = vec![0f32; w * h * ch];
        let plane = PlaneHit::new(pose);
        // Bands of whole blocks, one per thread.
        let threads = self.opts.threads.min(h.div_ceil(BLOCK)).max(1);
        let rows_per = h.div_ceil(BLOCK).div_ceil(threads) * BLOCK;
        let job = |row0: usize, out: &mut [f32]| match &self.rays {
            Rays::Affine => {
                let c = &self.camera;
                let n = self.opts.supersampling as usize;
                // Multiplications by the reciprocal focal lengths: no division per sample.
                let (ifx, ify) = (1.0 / c.fx, 1.0 / c.fy);
                self.cast_rows(
                    &plane,
                    texture,
                    row0,
                    out,
                    ch,
                    |u, v, out: &mut [(f64, f64)]| {
                        pixel_offsets(u, v, n, out);
                        let (x0, y0) = ((u as f64 - c.cx) * ifx, (v as f64 - c.cy) * ify);
                        for o in out.iter_mut() {
                            *o = (x0 + o.0 * ifx, y0 + o.1 * ify);
                        }
                    },
                    |k, l| {
                        (
                            (k as f64 - 0.5 - c.cx) / c.fx,
                            (l as f64 - 0.5 - c.cy) / c.fy,
                        )
                    },
                )
            }
            Rays::Cached { samples, corners } => {
                let nn = (self.opts.supersampling * self.opts.supersampling) as usize;
                self.cast_rows(
                    &plane,
                    texture,
                    row0,
                    out,
                    ch,
                    |u, v, out: &mut [(f64, f64)]| {
                        let at = &samples[(v * w + u) * nn..(v * w + u + 1) * nn];
                        for (o, p) in out.iter_mut().zip(at) {
                            *o = (p[0] as f64, p[1] as f64);
                        }
                    },
                    |k, l| {
                        let p = corners[l * (w + 1) + k];
                        (p[0], p[1])
                    },
                )
            }
        };
        if threads == 1 {
            job(0, &mut data);
        } else {
            std::thread::scope(|s| {
                for (k, chunk) in data.chunks_mut(rows_per * w * ch).enumerate() {
                    let job = &job;
                    s.spawn(move || job(k * rows_per, chunk));
                }
            });
        }
        LinearImage {
            width: w as u32,
            height: h as u32,
            channels: ch,
            data,
        }
    }

    /// Cast the pixels of rows `row0..` into `out` (whole rows, `ch` channels).
    ///
    /// `rays(u, v, out)` writes the n² sample rays of pixel (u, v); `corner(k, l)` the ray through pixel corner
    /// (k − ½, l − ½). The image is walked in blocks of 8 × 8 pixels. A block (then a pixel)
    /// whose boundary corners all hit the plane, and whose footprint's bounding box (with a
    /// 1 % margin, which covers the slight curvature lens distortion gives the footprint's
    /// sides) the texture calls uniform, takes that colour without sampling: the value its
    /// n × n samples would average to, since they all lie inside the footprint.
    #[allow(clippy::too_many_arguments)]
    #[inline(always)]
    fn cast_rows<T, R, C>(
        &self,
        plane: &PlaneHit,
        texture: &T,
        row0: usize,
        out: &mut [f32],
        ch: usize,
        rays: R,
        corner: C,
    ) where
        T: PlanarTexture + ?Sized,
        R: Fn(usize, usize, &mut [(f64, f64)]),
        C: Fn(usize, usize) -> (f64, f64),
    {
        const G: usize = BLOCK + 1;
        let w = self.camera.width as usize;
        let rows = out.len() / (w * ch);
        let n = self.opts.supersampling as usize;
        let inv = 1.0 / (n * n) as f32;
        let bg = self.opts.background;
        // What the texture promises over the bounding box of these plane points (all must hit).
        let cover = |pts: &mut dyn Iterator<Item = Option<(f64, f64)>>| -> Coverage {
            let (mut x0, mut y0, mut x1, mut y1) = (f64::MAX, f64::MAX, f64::MIN, f64::MIN);
            for p in pts {
                let Some((x, y)) = p else {
                    return Coverage::Mixed;
                };
                x0 = if x < x0 { x } else { x0 };
                x1 = if x > x1 { x } else { x1 };
                y0 = if y < y0 { y } else { y0 };
                y1 = if y > y1 { y } else { y1 };
            }
            let m = 0.01 * (x1 - x0).max(y1 - y0) + 1e-9;
            texture.coverage(x0 - m, y0 - m, x1 + m, y1 + m)
        };
        let uniform = |pts: &mut dyn Iterator<Item = Option<(f64, f64)>>| -> Option<Colour> {
            match cover(pts) {
                Coverage::Uniform(c) => Some(c.unwrap_or(bg)),
                _ => None,
            }
        };
        let put = |out: &mut [f32], u: usize, r: usize, c: Colour| {
            let i = r * w + u;
            if ch == 1 {
                out[i] = 0.299 * c[0] + 0.587 * c[1] + 0.114 * c[2];
            } else {
                out[3 * i..3 * i + 3].copy_from_slice(&c);
            }
        };
        // Plane hits at the corners of the current block's pixels, (BLOCK + 1)² row-major.
        let mut grid = [None; G * G];
        let mut samples = [(0.0, 0.0); sampling::MAX_N * sampling::MAX_N];
        for by in (0..rows).step_by(BLOCK) {
            let bh = BLOCK.min(rows - by);
            for bx in (0..w).step_by(BLOCK) {
                let bw = BLOCK.min(w - bx);
                let hit = |k: usize, l: usize| {
                    let (x, y) = corner(bx + k, row0 + by + l);
                    plane.hit(x, y)
                };
                // The block's boundary first: enough to decide a uniform block.
                for k in 0..=bw {
                    grid[k] = hit(k, 0);
                    grid[bh * G + k] = hit(k, bh);
                }
                for l in 1..bh {
                    grid[l * G] = hit(0, l);
                    grid[l * G + bw] = hit(bw, l);
                }
                let mut border = (0..=bw)
                    .flat_map(|k| [grid[k], grid[bh * G + k]])
                    .chain((1..bh).flat_map(|l| [grid[l * G], grid[l * G + bw]]));
                if let Some(c) = uniform(&mut border) {
                    for r in by..by + bh {
                        for u in bx..bx + bw {
                            put(out, u, r, c);
                        }
                    }
                    continue;
                }
                for l in 1..bh {
                    for k in 1..bw {
                        grid[l * G + k] = hit(k, l);
                    }
                }
                for l in 0..bh {
                    for k in 0..bw {
                        let (u, r) = (bx + k, by + l);
                        let q = [
                            grid[l * G + k],
                            grid[l * G + k + 1],
                            grid[(l + 1) * G + k],
                            grid[(l + 1) * G + k + 1],
                        ];
                        let c = match (cover(&mut q.into_iter()), q) {
                            (Coverage::Uniform(c), _) => c.unwrap_or(bg),
                            (
                                Coverage::Edge {
                                    vertical,
                                    at,
                                    below,
                                    above,
                                },
                                [Some(p00), Some(p10), Some(p01), Some(p11)],
                            ) => {
                                let g = |p: (f64, f64)| (if vertical { p.0 } else { p.1 }) - at;
                                let f = below_fraction(g(p00), g(p10), g(p01), g(p11)) as f32;
                                let (lo, hi) = (below.unwrap_or(bg), above.unwrap_or(bg));
                                [0, 1, 2].map(|k| lo[k] * f + hi[k] * (1.0 - f))
                            }
                            _ => {
                                let mut acc = [0f32; 3];
                                let buf = &mut samples[..n * n];
                                rays(u, row0 + r, buf);
                                for &(x, y) in buf.iter() {
                                    let c = match plane.hit(x, y) {
                                        Some((px, py)) => texture.colour(px, py).unwrap_or(bg),
                                        None => bg,
                                    };
                                    acc[0] += c[0];
                                    acc[1] += c[1];
                                    acc[2] += c[2];
                                }
                                [acc[0] * inv, acc[1] * inv, acc[2] * inv]
                            }
                        };
                        put(out, u, r, c);
                    }
                }
            }
        }
    }

    /// Apply gain, the illumination map and the offset.
    fn light(&self, img: &mut LinearImage) {
        let (g, o) = (self.opts.gain as f32, self.opts.offset as f32);
        match &self.illumination {
            Some(map) => {
                for (px, f) in img.data.chunks_mut(img.channels).zip(map.iter()) {
                    for v in px {
                        *v = *v * f + o;
                    }
                }
            }
            None if g != 1.0 || o != 0.0 => {
                for v in img.data.iter_mut() {
                    *v = *v * g + o;
                }
            }
            None => {}
        }
    }
}

/// The fraction of a pixel where a function of the plane point is negative, from its values at
/// the pixel's corners (top-left, top-right, bottom-left, bottom-right): the exact area of a
/// half-plane in the unit square, the function taken linear across the pixel (its least-squares
/// plane through the four corners). That is the area a straight edge cuts from the pixel, which
/// n × n supersampling approximates: the distribution function of a·U + b·V, U, V uniform on
/// [−½, ½] (a trapezoid: quadratic ramps of width |a| + |b| − ||a| − |b||, flat between).
fn below_fraction(g00: f64, g10: f64, g01: f64, g11: f64) -> f64 {
    let g0 = 0.25 * (g00 + g10 + g01 + g11);
    let (a, b) = (
        0.5 * ((g10 + g11) - (g00 + g01)),
        0.5 * ((g01 + g11) - (g00 + g10)),
    );
    let (a, b) = (a.abs().max(b.abs()), a.abs().min(b.abs()));
    let z = -g0;
    if !(a > 0.0) {
        return if z > 0.0 { 1.0 } else { 0.0 };
    }
    if b < 1e-6 * a {
        return (z / a + 0.5).clamp(0.0, 1.0);
    }
    let (p, m) = (0.5 * (a + b), 0.5 * (a - b));
    let ramp = |x: f64| if x > 0.0 { 0.5 * x * x } else { 0.0 };
    ((ramp(z + p) - ramp(z + m) - ramp(z - m) + ramp(z - p)) / (a * b)).clamp(0.0, 1.0)
}

/// Pixels per side of the blocks the ray-caster tests for uniform texture.
const BLOCK: usize = 8;

/// Undistorted normalised rays of every sample (pixel-major, n² samples per pixel).
fn distorted_rays(c: &CameraModel, lens: &Lens, n: usize, threads: usize) -> Vec<[f32; 2]> {
    let (w, h, nn) = (c.width as usize, c.height as usize, n * n);
    let mut rays = vec![[0f32; 2]; w * h * nn];
    let fill = |v0: usize, chunk: &mut [[f32; 2]]| {
        for (k, r) in chunk.iter_mut().enumerate() {
            let (pix, s) = (k / nn, k % nn);
            let (u, v) = (pix % w, v0 + pix / w);
            let (du, dv) = sample_offset(u, v, s, n);
            let [x, y] = lens.ray(u as f64 + du, v as f64 + dv);
            *r = [x as f32, y as f32];
        }
    };
    let threads = threads.clamp(1, h);
    if threads == 1 {
        fill(0, &mut rays);
    } else {
        let rows_per = h.div_ceil(threads);
        std::thread::scope(|s| {
            for (k, chunk) in rays.chunks_mut(rows_per * w * nn).enumerate() {
                let fill = &fill;
                s.spawn(move || fill(k * rows_per, chunk));
            }
        });
    }
    rays
}

/// Ray–plane intersection in plane coordinates, precomputed from the plane's pose.
///
/// A ray d = (x, y, 1) from the camera centre hits the plane at s·d with s = (n·t)/(n·d)
/// (n = R e₃, t = plane origin); its plane coordinates are (s·r₁·d − r₁·t, s·r₂·d − r₂·t).
#[derive(Debug, Clone, Copy)]
pub(crate) struct PlaneHit {
    r1: [f64; 3],
    r2: [f64; 3],
    n: [f64; 3],
    r1t: f64,
    r2t: f64,
    nt: f64,
}

impl PlaneHit {
    /// Precompute the intersection of rays with the z = 0 plane of `plane_to_camera`.
    pub(crate) fn new(plane_to_camera: &Pose) -> Self {
        let r = plane_to_camera.rotation.to_rotation_matrix();
        let m = r.matrix();
        let t = plane_to_camera.translation.vector;
        let col = |k: usize| [m[(0, k)], m[(1, k)], m[(2, k)]];
        let (r1, r2, n) = (col(0), col(1), col(2));
        let dot = |a: [f64; 3]| a[0] * t.x + a[1] * t.y + a[2] * t.z;
        Self {
            r1,
            r2,
            n,
            r1t: dot(r1),
            r2t: dot(r2),
            nt: dot(n),
        }
    }

    /// Plane coordinates where the ray (x, y, 1) meets the plane; `None` if it meets it behind
    /// the camera or runs parallel to it.
    #[inline(always)]
    pub(crate) fn hit(&self, x: f64, y: f64) -> Option<(f64, f64)> {
        let nd = self.n[0] * x + self.n[1] * y + self.n[2];
        let s = self.nt / nd;
        if !(s > 0.0 && s.is_finite()) {
            return None;
        }
        let a = self.r1[0] * x + self.r1[1] * y + self.r1[2];
        let b = self.r2[0] * x + self.r2[1] * y + self.r2[2];
        Some((s * a - self.r1t, s * b - self.r2t))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::scene::Uniform;
    use nalgebra::{Translation3, UnitQuaternion, Vector3};

    /// White for x > edge, black otherwise: a straight edge at a known plane position.
    struct HalfPlane(f64);
    impl PlanarTexture for HalfPlane {
        fn colour(&self, x: f64, _y: f64) -> Option<Colour> {
            Some(if x > self.0 { [255.0; 3] } else { [0.0; 3] })
        }
    }

    fn level(h: f64) -> Pose {
        Pose::from_parts(Translation3::new(0.0, 0.0, h), UnitQuaternion::identity())
    }

    fn small_cam() -> CameraModel {
        CameraModel {
            width: 64,
            height: 48,
            fx: 60.0,
            fy: 61.0,
            cx: 31.3,
            cy: 23.7,
            dist: [0.0; 5],
        }
    }

    #[test]
    fn pixel_centre_convention_pins_the_edge() {
        // An edge projecting exactly onto the centre of column 20 makes that pixel half white;
        // an edge on the boundary between columns 20 and 21 leaves 20 black and 21 white.
        let cam = small_cam();
        let h = 2.0;
        let opts = RenderOptions {
            supersampling: 8,
            format: OutputFormat::Gray,
            ..Default::default()
        };
        let r = Renderer::new(cam, opts).unwrap();
        let edge_at = |u: f64| (u - cam.cx) / cam.fx * h;
        let img = r.render_linear(&level(h), &HalfPlane(edge_at(20.0)), 0);
        let at = |u: usize| img.data[10 * cam.width as usize + u];
        assert!((at(20) - 127.5).abs() < 1e-3, "centre pixel {}", at(20));
        assert_eq!(at(19), 0.0);
        assert_eq!(at(21), 255.0);
        let img = r.render_linear(&level(h), &HalfPlane(edge_at(20.5)), 0);
        let at = |u: usize| img.data[10 * cam.width as usize + u];
        assert_eq!((at(20), at(21)), (0.0, 255.0));
        // A quarter into the pixel: 1 − (0.25 + 0.5) of the samples are white.
        let img = r.render_linear(&level(h), &HalfPlane(edge_at(20.25)), 0);
        assert!((img.data[10 * 64 + 20] - 0.25 * 255.0).abs() < 1e-3);
    }

    #[test]
    fn distorted_cache_puts_plane_points_where_project_says() {
        // A small smooth blob around a plane point: its rendered centroid must be the
        // projection of that point through the distortion model.
        let cam = CameraModel {
            dist: [-0.25, 0.08, 0.001, -0.0008, -0.01],
            ..CameraModel::paper_default()
        };
        struct Blob([f64; 2], f64);
        impl PlanarTexture for Blob {
            fn colour(&self, x: f64, y: f64) -> Option<Colour> {
                let r2 = (x - self.0[0]).powi(2) + (y - self.0[1]).powi(2);
                let r2 = r2 / (self.1 * self.1);
                let v = if r2 < 50.0 {
                    255.0 * (-0.5 * r2).exp()
                } else {
                    0.0
                };
                Some([v as f32; 3])
            }
        }
        let opts = RenderOptions {
            supersampling: 8,
            format: OutputFormat::Gray,
            ..Default::default()
        };
        let r = Renderer::new(cam, opts).unwrap();
        let pose = Pose::from_parts(
            Translation3::new(0.05, -0.02, 1.5),
            UnitQuaternion::from_euler_angles(0.1, -0.05, 0.3),
        );
        for p in [[0.0, 0.0], [0.4, 0.3], [-0.5, 0.45]] {
            // σ = 3 mm ≈ 0.9 px: small enough that perspective and distortion curvature
            // across it move the centroid by < 0.002 px, smooth enough that 8×8 samples
            // integrate it exactly to far below that.
            let blob = Blob(p, 0.003);
            let img = r.render_linear(&pose, &blob, 0);
            let want = cam
                .project(&(pose * nalgebra::Point3::new(p[0], p[1], 0.0)).coords)
                .unwrap();
            let (mut s, mut su, mut sv) = (0.0, 0.0, 0.0);
            for v in 0..cam.height as usize {
                for u in 0..cam.width as usize {
                    let m = img.data[v * cam.width as usize + u] as f64;
                    s += m;
                    su += m * u as f64;
                    sv += m * v as f64;
                }
            }
            let got = (su / s, sv / s);
            let err = ((got.0 - want.x).powi(2) + (got.1 - want.y).powi(2)).sqrt();
            assert!(
                err < 0.005,
                "blob at {p:?}: centroid {got:?} vs projection {want}, {err} px"
            );
        }
    }

    /// A texture hiding its coverage: forces the renderer to sample every pixel.
    struct Sampled<T>(T);
    impl<T: PlanarTexture> PlanarTexture for Sampled<T> {
        fn colour(&self, x: f64, y: f64) -> Option<Colour> {
            self.0.colour(x, y)
        }
    }

    /// A texture telling only its uniform boxes (edges sampled, as before they were named).
    struct NoEdges<T>(T);
    impl<T: PlanarTexture> PlanarTexture for NoEdges<T> {
        fn colour(&self, x: f64, y: f64) -> Option<Colour> {
            self.0.colour(x, y)
        }
        fn coverage(&self, x0: f64, y0: f64, x1: f64, y1: f64) -> Coverage {
            match self.0.coverage(x0, y0, x1, y1) {
                Coverage::Edge { .. } => Coverage::Mixed,
                c => c,
            }
        }
    }

    #[test]
    fn uniform_pixel_shortcut_matches_full_sampling() {
        use crate::scene::{named_colour, Pad, PadFloor, TagBoard, TagBoardColours, FLOOR_GRAY};
        let board = TagBoard::from_family_name("tag36h11", 5, 0.2, 0.6, TagBoardColours::default())
            .unwrap();
        let pads = PadFloor::new(
            vec![
                Pad {
                    centre_m: [0.1, -0.1],
                    radius_m: 0.03,
                    colour: named_colour("blue").unwrap(),
                },
                Pad {
                    centre_m: [-0.1, 0.1],
                    radius_m: 0.03,
                    colour: named_colour("yellow").unwrap(),
                },
            ],
            FLOOR_GRAY,
            Some(0.4),
        )
        .unwrap();
        let pose = Pose::from_parts(
            Translation3::new(0.02, -0.03, 0.9),
            UnitQuaternion::from_euler_angles(0.15, -0.1, 0.6),
        );
        for dist in [[0.0; 5], [-0.25, 0.08, 0.001, -0.0008, -0.01]] {
            let cam = CameraModel {
                width: 160,
                height: 120,
                fx: 150.0,
                fy: 151.0,
                cx: 81.2,
                cy: 58.9,
                dist,
            };
            for n in [3, 4] {
                let opts = RenderOptions {
                    supersampling: n,
                    ..Default::default()
                };
                let r = Renderer::new(cam, opts).unwrap();
                for (fast, slow) in [
                    (
                        r.render_linear(&pose, &NoEdges(&board), 0),
                        r.render_linear(&pose, &Sampled(&board), 0),
                    ),
                    (
                        r.render_linear(&pose, &pads, 0),
                        r.render_linear(&pose, &Sampled(&pads), 0),
                    ),
                ] {
                    let worst = fast
                        .data
                        .iter()
                        .zip(&slow.data)
                        .map(|(a, b)| (a - b).abs())
                        .fold(0.0f32, f32::max);
                    assert!(worst < 1e-3, "n {n}, dist {dist:?}: differs by {worst}");
                }
            }
        }
    }

    /// Exact fraction of pixel (u, v) where a·x + b·y > c (x, y in pixels), by integrating
    /// the clamped chord length column by column.
    fn exact_coverage(u: f64, v: f64, a: f64, b: f64, c: f64) -> f64 {
        let m = 4000;
        (0..m)
            .map(|k| {
                let x = u - 0.5 + (k as f64 + 0.5) / m as f64;
                // Fraction of y in [v − ½, v + ½] with b·y > c − a·x.
                let t = c - a * x;
                if b.abs() < 1e-15 {
                    return if 0.0 > t { 1.0 } else { 0.0 };
                }
                let y0 = t / b;
                ((v + 0.5 - y0).clamp(0.0, 1.0)) * if b > 0.0 { 1.0 } else { 0.0 }
                    + ((y0 - (v - 0.5)).clamp(0.0, 1.0)) * if b < 0.0 { 1.0 } else { 0.0 }
            })
            .sum::<f64>()
            / m as f64
    }

    #[test]
    fn edges_at_any_angle_are_area_averaged_without_bias() {
        // Fronto-parallel plane, fx = fy: an edge a·x + b·y = c on the plane is a straight line
        // in the image, and each pixel must show the exact area fraction on its white side.
        let cam = CameraModel {
            width: 64,
            height: 64,
            fx: 100.0,
            fy: 100.0,
            cx: 31.6,
            cy: 32.2,
            dist: [0.0; 5],
        };
        let h = 1.0;
        struct Edge(f64, f64, f64);
        impl PlanarTexture for Edge {
            fn colour(&self, x: f64, y: f64) -> Option<Colour> {
                Some(if self.0 * x + self.1 * y > self.2 {
                    [255.0; 3]
                } else {
                    [0.0; 3]
                })
            }
        }
        for n in [4, 8] {
            let opts = RenderOptions {
                supersampling: n,
                format: OutputFormat::Gray,
                ..Default::default()
            };
            let r = Renderer::new(cam, opts).unwrap();
            for theta in [0.0, (0.25f64).atan(), 0.3, std::f64::consts::FRAC_PI_4, 1.2] {
                let (a, b) = (theta.cos(), theta.sin());
                let c = 0.0123;
                let img = r.render_linear(&level(h), &Edge(a, b, c), 0);
                // The same line in pixels: plane x = (u − cx)/fx · h.
                let (pa, pb) = (a * h / cam.fx, b * h / cam.fy);
                let pc = c + a * h * cam.cx / cam.fx + b * h * cam.cy / cam.fy;
                let (mut sum, mut sum2, mut count) = (0.0, 0.0, 0.0);
                for v in 0..64 {
                    for u in 0..64 {
                        let want = exact_coverage(u as f64, v as f64, pa, pb, pc);
                        if want > 0.0 && want < 1.0 {
                            let got = img.data[v * 64 + u] as f64 / 255.0;
                            sum += got - want;
                            sum2 += (got - want).powi(2);
                            count += 1.0;
                        }
                    }
                }
                let (mean, rms) = (sum / count, (sum2 / count).sqrt());
                // Mean coverage error along the edge = edge displacement in px (per unit of
                // edge length): ≤ 0.01 px; per-pixel RMS well below one sample's share.
                assert!(
                    mean.abs() < 0.01,
                    "n {n}, θ {theta}: bias {mean} over {count} px"
                );
                assert!(
                    rms < 0.5 / (n * n) as f64 + 0.02,
                    "n {n}, θ {theta}: rms {rms}"
                );
            }
        }
    }

    #[test]
    fn misses_and_behind_the_camera_show_background() {
        let cam = small_cam();
        let r = Renderer::new(cam, RenderOptions::default()).unwrap();
        // Plane 1 m *behind* the camera.
        let img = r.render(&level(-1.0), &Uniform([200.0; 3]), 0);
        assert!(img.data.iter().all(|&v| v == 40));
        // Plane in front: all texture.
        let img = r.render(&level(1.0), &Uniform([200.0; 3]), 0);
        assert!(img.data.iter().all(|&v| v == 200));
        // Plane seen edge-on through the camera centre: parallel rays miss.
        let edge_on = Pose::from_parts(
            Translation3::new(0.0, 0.0, 0.0),
            UnitQuaternion::from_axis_angle(&Vector3::x_axis(), std::f64::consts::FRAC_PI_2),
        );
        let img = r.render(&edge_on, &Uniform([200.0; 3]), 0);
        assert!(img.data.iter().all(|&v| v == 40));
    }

    #[test]
    fn noise_has_the_configured_sigma_and_is_seeded() {
        let cam = small_cam();
        let opts = RenderOptions {
            noise_sigma: 3.0,
            format: OutputFormat::Gray,
            ..Default::default()
        };
        let r = Renderer::new(cam, opts).unwrap();
        let a = r.render_linear(&level(1.0), &Uniform([100.0; 3]), 7);
        let n = a.data.len() as f64;
        let mean = a.data.iter().map(|&v| v as f64).sum::<f64>() / n;
        let var = a
            .data
            .iter()
            .map(|&v| (v as f64 - mean).powi(2))
            .sum::<f64>()
            / (n - 1.0);
        // 3072 samples: standard error of σ̂ ≈ σ/√(2n) ≈ 0.04.
        assert!((mean - 100.0).abs() < 0.25, "mean {mean}");
        assert!((var.sqrt() - 3.0).abs() < 0.15, "sigma {}", var.sqrt());
        let b = r.render(&level(1.0), &Uniform([100.0; 3]), 7);
        let c = r.render(&level(1.0), &Uniform([100.0; 3]), 7);
        let d = r.render(&level(1.0), &Uniform([100.0; 3]), 8);
        assert_eq!(b, c);
        assert_ne!(b, d);
    }

    #[test]
    fn blur_keeps_flat_areas_and_spreads_an_edge_by_sigma() {
        let cam = small_cam();
        let sigma = 1.5;
        let opts = RenderOptions {
            supersampling: 8,
            blur_sigma_px: sigma,
            format: OutputFormat::Gray,
            ..Default::default()
        };
        let r = Renderer::new(cam, opts).unwrap();
        let h = 2.0;
        let edge_u = 30.5; // on a pixel boundary
        let img = r.render_linear(&level(h), &HalfPlane((edge_u - cam.cx) / cam.fx * h), 0);
        let row = &img.data[20 * 64..21 * 64];
        assert!(row[2].abs() < 1e-3 && (row[61] - 255.0).abs() < 1e-3);
        // The line-spread function (differences across the edge) is the blur kernel: centred
        // on the edge, standard deviation σ (a sampled Gaussian, as OpenCV's GaussianBlur).
        let lsf: Vec<f64> = (0..63)
            .map(|u| (row[u + 1] - row[u]) as f64 / 255.0)
            .collect();
        let mass: f64 = lsf.iter().sum();
        let mean = lsf
            .iter()
            .enumerate()
            .map(|(u, l)| (u as f64 + 0.5) * l)
            .sum::<f64>()
            / mass;
        let var = lsf
            .iter()
            .enumerate()
            .map(|(u, l)| (u as f64 + 0.5 - mean).powi(2) * l)
            .sum::<f64>()
            / mass;
        assert!((mass - 1.0).abs() < 1e-4, "edge contrast {mass}");
        assert!((mean - edge_u).abs() < 1e-4, "edge moved to {mean}");
        assert!(
            (var.sqrt() - sigma).abs() < 0.01 * sigma,
            "LSF σ {}",
            var.sqrt()
        );
        // Symmetric about the edge: 127.5 − row[30 − k] = row[31 + k] − 127.5.
        for k in 0..5 {
            assert!((row[30 - k] + row[31 + k] - 255.0).abs() < 1e-3);
        }
    }

    #[test]
    fn gain_offset_vignetting_and_gradient() {
        let cam = small_cam();
        let base = RenderOptions {
            format: OutputFormat::Gray,
            ..Default::default()
        };
        let lit = RenderOptions {
            gain: 0.5,
            offset: 10.0,
            ..base.clone()
        };
        let r = Renderer::new(cam, lit).unwrap();
        let img = r.render_linear(&level(1.0), &Uniform([100.0; 3]), 0);
        assert!(img.data.iter().all(|&v| (v - 60.0).abs() < 1e-4));
        let vig = RenderOptions {
            vignetting: 0.4,
            gradient: [0.2, 0.0],
            ..base
        };
        let r = r.with_options(vig).unwrap();
        let img = r.render_linear(&level(1.0), &Uniform([100.0; 3]), 0);
        let at = |u: usize, v: usize| img.data[v * 64 + u] as f64;
        // Near the principal point: (1 − 0.4·r²/r_c²)(1 + 0.2·du/w) ≈ 1.
        assert!((at(31, 24) - 100.0).abs() < 0.3);
        // r_corner: the farthest of the four corner pixel centres from the principal point.
        let (du, dv) = (-cam.cx, -cam.cy);
        let rc2 = [(0.0, 0.0), (63.0, 0.0), (0.0, 47.0), (63.0, 47.0)]
            .iter()
            .map(|&(u, v): &(f64, f64)| (u - cam.cx).powi(2) + (v - cam.cy).powi(2))
            .fold(0.0, f64::max);
        let want = 100.0 * (1.0 - 0.4 * (du * du + dv * dv) / rc2) * (1.0 + 0.2 * du / 64.0);
        assert!((at(0, 0) - want).abs() < 1e-3, "{} vs {want}", at(0, 0));
        assert!(at(0, 0) < at(31, 24));
    }

    #[test]
    fn two_threads_give_the_same_image() {
        let cam = CameraModel {
            dist: [-0.2, 0.05, 0.0, 0.0, 0.0],
            ..small_cam()
        };
        let one = Renderer::new(cam, RenderOptions::default()).unwrap();
        let two = Renderer::new(
            cam,
            RenderOptions {
                threads: 2,
                ..Default::default()
            },
        )
        .unwrap();
        let pose = Pose::from_parts(
            Translation3::new(0.01, 0.02, 0.8),
            UnitQuaternion::from_euler_angles(0.2, 0.1, 0.5),
        );
        let tex = HalfPlane(0.01);
        assert_eq!(one.render(&pose, &tex, 3), two.render(&pose, &tex, 3));
    }

    #[test]
    fn bad_options_and_cameras_are_refused() {
        let cam = small_cam();
        let e = Renderer::new(
            cam,
            RenderOptions {
                supersampling: 0,
                ..Default::default()
            },
        )
        .unwrap_err();
        assert!(matches!(
            e,
            RenderError::BadOption {
                field: "supersampling",
                ..
            }
        ));
        let e = Renderer::new(
            cam,
            RenderOptions {
                noise_sigma: -1.0,
                ..Default::default()
            },
        )
        .unwrap_err();
        assert!(matches!(
            e,
            RenderError::BadOption {
                field: "noise_sigma",
                ..
            }
        ));
        let e =
            Renderer::new(CameraModel { fx: 0.0, ..cam }, RenderOptions::default()).unwrap_err();
        assert!(matches!(e, RenderError::BadCamera { field: "fx", .. }));
        let e =
            Renderer::new(CameraModel { width: 0, ..cam }, RenderOptions::default()).unwrap_err();
        assert!(matches!(e, RenderError::BadCamera { field: "width", .. }));
    }

    #[test]
    fn below_fraction_is_the_area_under_a_straight_edge() {
        // Against a 400 × 400 grid of the unit pixel: any slope, any offset.
        use rand::{Rng, SeedableRng};
        let mut rng = StdRng::seed_from_u64(5);
        for _ in 0..200 {
            let (g0, a, b) = (
                rng.gen_range(-1.5..1.5),
                rng.gen_range(-2.0..2.0),
                rng.gen_range(-2.0..2.0) * rng.gen_range(0.0..1.0f64).powi(4),
            );
            let g = |s: f64, t: f64| g0 + a * (s - 0.5) + b * (t - 0.5);
            let n = 400;
            let below = (0..n * n)
                .filter(|k| {
                    let (s, t) = ((k % n) as f64 + 0.5, (k / n) as f64 + 0.5);
                    g(s / n as f64, t / n as f64) < 0.0
                })
                .count() as f64
                / (n * n) as f64;
            let f = below_fraction(g(0.0, 0.0), g(1.0, 0.0), g(0.0, 1.0), g(1.0, 1.0));
            assert!(
                (f - below).abs() < 4e-3,
                "g0 {g0} a {a} b {b}: {f} vs {below}"
            );
        }
        assert_eq!(below_fraction(1.0, 1.0, 1.0, 1.0), 0.0);
        assert_eq!(below_fraction(-1.0, -1.0, -1.0, -1.0), 1.0);
        assert_eq!(below_fraction(-0.5, 0.5, -0.5, 0.5), 0.5);
    }

    #[test]
    fn edges_the_texture_names_render_as_their_sampled_area() {
        // A tilted tag board on a cluttered deck: the pixels whose footprint one texture edge
        // crosses take the exact area; sampled with 16 × 16 samples instead (the same texture
        // hiding its coverage), they agree to the sampling's own error.
        let board =
            crate::scene::TagBoard::from_family_name("tag36h11", 0, 0.16, 0.3, Default::default())
                .unwrap()
                .with_deck(Some(crate::clutter::DeckClutter::default()))
                .unwrap();
        let cam = CameraModel {
            width: 160,
            height: 120,
            fx: 150.0,
            fy: 150.0,
            cx: 79.5,
            cy: 59.5,
            dist: [0.0; 5],
        };
        let pose = Pose::from_parts(
            Translation3::new(0.03, -0.02, 0.9),
            UnitQuaternion::from_euler_angles(0.2, -0.15, 0.35),
        );
        let opts = |n| RenderOptions {
            supersampling: n,
            format: OutputFormat::Gray,
            ..Default::default()
        };
        // The same n: pixels no single edge crosses are sampled alike in both.
        let r = Renderer::new(cam, opts(16)).unwrap();
        let exact = r.render_linear(&pose, &board, 0);
        let sampled = r.render_linear(&pose, &Sampled(&board), 0);
        let (mut worst, mut sum, mut edge_px) = (0f32, 0f64, 0);
        for (a, b) in exact.data.iter().zip(&sampled.data) {
            let d = (a - b).abs();
            worst = worst.max(d);
            sum += d as f64;
            edge_px += (d > 0.01) as usize;
        }
        let mean = sum / exact.data.len() as f64;
        assert!(edge_px > 500, "{edge_px} pixels differ: no edges rendered?");
        // 256 stratified samples place an edge to within a few grey levels in the worst pixel
        // (measured: 3.5 worst, 0.08 mean); a swapped side or a wrong edge is off by ~100.
        assert!(worst < 6.0 && mean < 0.15, "worst {worst}, mean {mean}");
    }

    #[test]
    fn an_exposure_averages_the_instants_of_its_motion() {
        // White for x ≥ 0 on a level plane: the edge's column is known at each instant. Over
        // the exposure the plane slides 6 px in x; the blurred row holds the white area of the
        // average edge position (area is conserved exactly), and one instant is `render`.
        struct Step;
        impl PlanarTexture for Step {
            fn colour(&self, x: f64, _y: f64) -> Option<Colour> {
                Some(if x >= 0.0 { [255.0; 3] } else { [0.0; 3] })
            }
            fn coverage(&self, x0: f64, _y0: f64, x1: f64, _y1: f64) -> Coverage {
                if x0 >= 0.0 {
                    Coverage::Uniform(Some([255.0; 3]))
                } else if x1 < 0.0 {
                    Coverage::Uniform(Some([0.0; 3]))
                } else {
                    Coverage::Edge {
                        vertical: true,
                        at: 0.0,
                        below: Some([0.0; 3]),
                        above: Some([255.0; 3]),
                    }
                }
            }
        }
        let cam = small_cam();
        let h = 2.0;
        let opts = RenderOptions {
            format: OutputFormat::Gray,
            ..Default::default()
        };
        let r = Renderer::new(cam, opts).unwrap();
        // The plane origin at column u: x_cam = (u − cx)/fx · h.
        let at_col = |u: f64| {
            Pose::from_parts(
                Translation3::new((u - cam.cx) / cam.fx * h, 0.0, h),
                UnitQuaternion::identity(),
            )
        };
        let cols = [27.1, 29.1, 31.1, 33.1];
        let instants: Vec<_> = cols.iter().map(|&u| (at_col(u), Step)).collect();
        let img = r.render_exposure(&instants, 0);
        let row = &img.data[20 * 64..21 * 64];
        let white: f64 = row.iter().map(|&v| v as f64 / 255.0).sum();
        let mean_col = cols.iter().sum::<f64>() / 4.0;
        // Pixel u covers [u − ½, u + ½]: white from the edge to the right end (63.5).
        assert!(
            (white - (63.5 - mean_col)).abs() < 4.0 / 255.0 * 64.0 / 16.0,
            "white {white} vs {}",
            63.5 - mean_col
        );
        // Blurred over ~6 px: intermediate levels there, none far from it.
        let grey = row.iter().filter(|&&v| v > 0 && v < 255).count();
        assert!((5..=8).contains(&grey), "{grey} grey pixels: {row:?}");
        assert_eq!(
            r.render_exposure(&[(at_col(30.0), Step)], 3),
            r.render(&at_col(30.0), &Step, 3)
        );
    }
}
