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
use sampling::pixel_offsets;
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

/// Where the sample rays come from: exact affine rays, or a cache of pixel-corner rays
/// (distortion) between which a sample's ray is interpolated.
#[derive(Debug, Clone)]
enum Rays {
    /// No distortion: rays are affine in the pixel position, computed as needed.
    Affine,
    /// Undistorted normalised (x, y) of every pixel corner (u ± ½, v ± ½): (w + 1) × (h + 1),
    /// row-major. A sample's ray is the bilinear blend of its pixel's four corner rays: the
    /// inverse lens map is smooth, so across one pixel that is within ~1e-4 px of the exact
    /// inverse (`interpolated_sample_rays_are_the_lens_inverse` bounds it), and the table is
    /// n² times smaller and cheaper to build than one exact solve per sample.
    Cached { corners: Arc<Vec<[f64; 2]>> },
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
        let (w, h) = (camera.width as usize, camera.height as usize);
        let lens = Lens::of(&camera);
        let rays = if lens.is_pinhole() {
            Rays::Affine
        } else {
            Rays::Cached {
                corners: Arc::new(corner_rays(&lens, w, h, opts.threads)),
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

    /// The same camera (and its ray cache, which holds pixel corners only and so serves any
    /// supersampling) with other options.
    pub fn with_options(&self, opts: RenderOptions) -> Result<Self, RenderError> {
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

    /// [`Self::render_exposure`] for one texture seen at each of `poses`: the same image (each
    /// pixel the mean of its instants, up to float rounding), cast in one pass, so that a pixel
    /// the texture calls uniform over the whole exposure is looked at once instead of once per
    /// instant (most of a blurred frame: 2–3× faster at 4 instants).
    pub fn render_exposure_of<T: PlanarTexture + Sync + ?Sized>(
        &self,
        poses: &[Pose],
        texture: &T,
        seed: u64,
    ) -> Image {
        let planes: Vec<PlaneHit> = poses.iter().map(PlaneHit::new).collect();
        if planes.is_empty() {
            return self.render_exposure::<&T>(&[], seed);
        }
        let mut img = self.cast_instants(&planes, texture);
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
        self.cast_instants(&[PlaneHit::new(pose)], texture)
    }

    /// The ray-casting pass over one texture seen from several planes (the instants of an
    /// exposure): each pixel the mean of its area average at every instant.
    fn cast_instants<T: PlanarTexture + Sync + ?Sized>(
        &self,
        planes: &[PlaneHit],
        texture: &T,
    ) -> LinearImage {
        let (w, h) = (self.camera.width as usize, self.camera.height as usize);
        let ch = match self.opts.format {
            OutputFormat::Gray => 1,
            OutputFormat::Rgb => 3,
        };
        let mut data = vec![0f32; w * h * ch];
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
                    planes,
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
            Rays::Cached { corners } => {
                let n = self.opts.supersampling as usize;
                self.cast_rows(
                    planes,
                    texture,
                    row0,
                    out,
                    ch,
                    |u, v, out: &mut [(f64, f64)]| {
                        pixel_offsets(u, v, n, out);
                        let i = v * (w + 1) + u;
                        let (c00, c10) = (corners[i], corners[i + 1]);
                        let (c01, c11) = (corners[i + w + 1], corners[i + w + 2]);
                        for o in out.iter_mut() {
                            *o = bilinear(c00, c10, c01, c11, o.0 + 0.5, o.1 + 0.5);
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

    /// Cast the pixels of rows `row0..` into `out` (whole rows, `ch` channels), each the mean
    /// over the `planes` (instants) of its area average.
    ///
    /// `rays(u, v, out)` writes the n² sample rays of pixel (u, v); `corner(k, l)` the ray through pixel corner
    /// (k − ½, l − ½). The image is walked in blocks of 8 × 8 pixels. A block (then a pixel)
    /// whose boundary corners all hit the plane at every instant, and whose footprint's bounding
    /// box over all instants (with a 1 % margin, which covers the slight curvature lens
    /// distortion gives the footprint's sides) the texture calls uniform, takes that colour
    /// without sampling: the value its n × n samples at every instant would average to, since
    /// they all lie inside that box. A pixel that is not uniform over the whole exposure is
    /// averaged instant by instant (exact edge area, or samples).
    #[allow(clippy::too_many_arguments)]
    #[inline(always)]
    fn cast_rows<T, R, C>(
        &self,
        planes: &[PlaneHit],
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
        let kn = planes.len();
        let inv_k = 1.0 / kn as f32;
        let bg = self.opts.background;
        // What the texture promises over a bounding box of plane points (all must have hit).
        let cover = |b: &BBox| -> Coverage {
            if !b.all_hit {
                return Coverage::Mixed;
            }
            let m = 0.01 * (b.x1 - b.x0).max(b.y1 - b.y0) + 1e-9;
            texture.coverage(b.x0 - m, b.y0 - m, b.x1 + m, b.y1 + m)
        };
        let put = |out: &mut [f32], u: usize, r: usize, c: Colour| {
            let i = r * w + u;
            if ch == 1 {
                out[i] = 0.299 * c[0] + 0.587 * c[1] + 0.114 * c[2];
            } else {
                out[3 * i..3 * i + 3].copy_from_slice(&c);
            }
        };
        // Per instant, plane hits at the corners of the current block's pixels, (BLOCK + 1)²
        // row-major.
        let mut grids = vec![None; kn * G * G];
        let mut samples = [(0.0, 0.0); sampling::MAX_N * sampling::MAX_N];
        // The colour of pixel (u, r) at one instant, given what the texture says over the
        // pixel's corners `q` then.
        let mut at_instant = |plane: &PlaneHit,
                              cov: Coverage,
                              q: [Option<(f64, f64)>; 4],
                              u: usize,
                              r: usize|
         -> Colour {
            match (cov, q) {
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
                    mix(lo, hi, f)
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
            }
        };
        for by in (0..rows).step_by(BLOCK) {
            let bh = BLOCK.min(rows - by);
            for bx in (0..w).step_by(BLOCK) {
                let bw = BLOCK.min(w - bx);
                // The block's corners and side midpoints first: enough to decide a uniform
                // block (its sides bulge under distortion by far less than the box's 1 %
                // margin between these points: ~0.002 px on the realistic lens).
                let mut probe = BBox::new();
                for plane in planes {
                    for (k, l) in [
                        (0, 0),
                        (bw / 2, 0),
                        (bw, 0),
                        (bw, bh / 2),
                        (bw, bh),
                        (bw / 2, bh),
                        (0, bh),
                        (0, bh / 2),
                    ] {
                        let (x, y) = corner(bx + k, row0 + by + l);
                        probe.add(plane.hit(x, y));
                    }
                }
                let block = cover(&probe);
                if let Coverage::Uniform(c) = block {
                    let c = c.unwrap_or(bg);
                    for r in by..by + bh {
                        if ch == 1 {
                            let grey = 0.299 * c[0] + 0.587 * c[1] + 0.114 * c[2];
                            out[r * w + bx..r * w + bx + bw].fill(grey);
                        } else {
                            for u in bx..bx + bw {
                                put(out, u, r, c);
                            }
                        }
                    }
                    continue;
                }
                for (plane, grid) in planes.iter().zip(grids.chunks_mut(G * G)) {
                    let hit = |k: usize, l: usize| {
                        let (x, y) = corner(bx + k, row0 + by + l);
                        plane.hit(x, y)
                    };
                    for k in 0..=bw {
                        grid[k] = hit(k, 0);
                        grid[bh * G + k] = hit(k, bh);
                    }
                    for l in 1..bh {
                        grid[l * G] = hit(0, l);
                        grid[l * G + bw] = hit(bw, l);
                    }
                }
                let mut inside_hit = true;
                for (plane, grid) in planes.iter().zip(grids.chunks_mut(G * G)) {
                    for l in 1..bh {
                        for k in 1..bw {
                            let (x, y) = corner(bx + k, row0 + by + l);
                            let p = plane.hit(x, y);
                            inside_hit &= p.is_some();
                            grid[l * G + k] = p;
                        }
                    }
                }
                // Regions of the block, largest first (the block itself, whose coverage is
                // known): uniform → one colour; one straight edge across it (over the whole
                // exposure) → every pixel its exact area on each side, from its corners, no
                // texture lookup; else split in four down to single pixels, which are averaged
                // instant by instant.
                let mut stack: [(usize, usize, usize, usize); 4 * 4] = [(0, 0, 0, 0); 16];
                let mut top = 0usize;
                let mut known = Some(block);
                if !inside_hit {
                    // Rays inside missed the plane: the footprint is no box; go pixel by pixel.
                    known = Some(Coverage::Mixed);
                }
                stack[0] = (0, 0, bw, bh);
                top += 1;
                while top > 0 {
                    top -= 1;
                    let (k0, l0, kw, lh) = stack[top];
                    let cov = match known.take() {
                        Some(c) => c,
                        None => {
                            let mut b = BBox::new();
                            for grid in grids.chunks(G * G) {
                                for k in k0..=k0 + kw {
                                    b.add(grid[l0 * G + k]);
                                    b.add(grid[(l0 + lh) * G + k]);
                                }
                                for l in l0 + 1..l0 + lh {
                                    b.add(grid[l * G + k0]);
                                    b.add(grid[l * G + k0 + kw]);
                                }
                            }
                            cover(&b)
                        }
                    };
                    match cov {
                        Coverage::Uniform(c) => {
                            let c = c.unwrap_or(bg);
                            for l in l0..l0 + lh {
                                for k in k0..k0 + kw {
                                    put(out, bx + k, by + l, c);
                                }
                            }
                        }
                        Coverage::Edge {
                            vertical,
                            at,
                            below,
                            above,
                        } if inside_hit => {
                            let (lo, hi) = (below.unwrap_or(bg), above.unwrap_or(bg));
                            let g = |p: Option<(f64, f64)>| {
                                let (x, y) = p.unwrap_or_default();
                                (if vertical { x } else { y }) - at
                            };
                            for l in l0..l0 + lh {
                                for k in k0..k0 + kw {
                                    let mut f = 0f32;
                                    for grid in grids.chunks(G * G) {
                                        f += below_fraction(
                                            g(grid[l * G + k]),
                                            g(grid[l * G + k + 1]),
                                            g(grid[(l + 1) * G + k]),
                                            g(grid[(l + 1) * G + k + 1]),
                                        ) as f32;
                                    }
                                    let f = f * inv_k;
                                    put(out, bx + k, by + l, mix(lo, hi, f));
                                }
                            }
                        }
                        cov if kw == 1 && lh == 1 || !inside_hit => {
                            for l in l0..l0 + lh {
                                for k in k0..k0 + kw {
                                    let (u, r) = (bx + k, by + l);
                                    let quad = |grid: &[Option<(f64, f64)>]| {
                                        [
                                            grid[l * G + k],
                                            grid[l * G + k + 1],
                                            grid[(l + 1) * G + k],
                                            grid[(l + 1) * G + k + 1],
                                        ]
                                    };
                                    let c = if kn == 1 && kw == 1 && lh == 1 {
                                        // This pixel's own coverage: the one just asked.
                                        at_instant(&planes[0], cov, quad(&grids), u, r)
                                    } else {
                                        let mut acc = [0f32; 3];
                                        for (plane, grid) in planes.iter().zip(grids.chunks(G * G))
                                        {
                                            let q = quad(grid);
                                            let mut b = BBox::new();
                                            for p in q {
                                                b.add(p);
                                            }
                                            let c = at_instant(plane, cover(&b), q, u, r);
                                            acc[0] += c[0];
                                            acc[1] += c[1];
                                            acc[2] += c[2];
                                        }
                                        [acc[0] * inv_k, acc[1] * inv_k, acc[2] * inv_k]
                                    };
                                    put(out, u, r, c);
                                }
                            }
                        }
                        _ => {
                            // Split in four (halves rounded; a one-wide side is not split).
                            let (kw0, lh0) = (kw.div_ceil(2), lh.div_ceil(2));
                            for (dk, w_) in [(0, kw0), (kw0, kw - kw0)] {
                                for (dl, h_) in [(0, lh0), (lh0, lh - lh0)] {
                                    if w_ > 0 && h_ > 0 {
                                        stack[top] = (k0 + dk, l0 + dl, w_, h_);
                                        top += 1;
                                    }
                                }
                            }
                        }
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

/// A pixel's colour with `lo` over the fraction `f` of it and `hi` over the rest.
#[inline(always)]
fn mix(lo: Colour, hi: Colour, f: f32) -> Colour {
    [0, 1, 2].map(|k| lo[k] * f + hi[k] * (1.0 - f))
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

/// The bounding box of plane points, and whether every ray behind them hit the plane.
#[derive(Debug, Clone, Copy)]
struct BBox {
    x0: f64,
    y0: f64,
    x1: f64,
    y1: f64,
    all_hit: bool,
}

impl BBox {
    #[inline(always)]
    fn new() -> Self {
        Self {
            x0: f64::MAX,
            y0: f64::MAX,
            x1: f64::MIN,
            y1: f64::MIN,
            all_hit: true,
        }
    }

    #[inline(always)]
    fn add(&mut self, p: Option<(f64, f64)>) {
        match p {
            Some((x, y)) => {
                self.x0 = if x < self.x0 { x } else { self.x0 };
                self.x1 = if x > self.x1 { x } else { self.x1 };
                self.y0 = if y < self.y0 { y } else { self.y0 };
                self.y1 = if y > self.y1 { y } else { self.y1 };
            }
            None => self.all_hit = false,
        }
    }
}

/// Pixels per side of the blocks the ray-caster tests for uniform texture.
const BLOCK: usize = 8;

/// Undistorted normalised rays of every pixel corner (u − ½, v − ½), u in 0..=w, v in 0..=h,
/// row-major, solved on `threads` threads.
fn corner_rays(lens: &Lens, w: usize, h: usize, threads: usize) -> Vec<[f64; 2]> {
    let mut rays = vec![[0f64; 2]; (w + 1) * (h + 1)];
    let fill = |l0: usize, chunk: &mut [[f64; 2]]| {
        for (k, r) in chunk.iter_mut().enumerate() {
            let (u, v) = ((k % (w + 1)) as f64 - 0.5, (l0 + k / (w + 1)) as f64 - 0.5);
            *r = lens.ray(u, v);
        }
    };
    let threads = threads.clamp(1, h + 1);
    if threads == 1 {
        fill(0, &mut rays);
    } else {
        let rows_per = (h + 1).div_ceil(threads);
        std::thread::scope(|s| {
            for (k, chunk) in rays.chunks_mut(rows_per * (w + 1)).enumerate() {
                let fill = &fill;
                s.spawn(move || fill(k * rows_per, chunk));
            }
        });
    }
    rays
}

/// The bilinear blend of four corner rays at fractions (a, b) ∈ [0, 1]² of the pixel
/// (a along u from c00 to c10, b along v from c00 to c01).
#[inline(always)]
fn bilinear(
    c00: [f64; 2],
    c10: [f64; 2],
    c01: [f64; 2],
    c11: [f64; 2],
    a: f64,
    b: f64,
) -> (f64, f64) {
    let top = [
        c00[0] + a * (c10[0] - c00[0]),
        c00[1] + a * (c10[1] - c00[1]),
    ];
    let bot = [
        c01[0] + a * (c11[0] - c01[0]),
        c01[1] + a * (c11[1] - c01[1]),
    ];
    (
        top[0] + b * (bot[0] - top[0]),
        top[1] + b * (bot[1] - top[1]),
    )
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
    fn one_pass_exposure_is_the_mean_of_its_instants() {
        // A cluttered deck with the tag's kind of edges, moving ~3 px over 4 instants, through
        // a pinhole and a distorted lens, grey and RGB: the one-pass cast is the mean of the

        let tex = crate::clutter::DeckClutter {
            cell_m: 0.02,
            ..Default::default()
        }
        .texture();
        for dist in [[0.0; 5], [-0.25, 0.08, 0.001, -0.0008, -0.01]] {
            for format in [OutputFormat::Gray, OutputFormat::Rgb] {
                let cam = CameraModel {
                    dist,
                    ..CameraModel::paper_default()
                };
                let opts = RenderOptions {
                    format,
                    threads: 2,
                    ..Default::default()
                };
                let r = Renderer::new(cam, opts).unwrap();
                let poses: Vec<Pose> = (0..4)
                    .map(|k| {
                        Pose::from_parts(
                            Translation3::new(0.003 * k as f64, -0.002 * k as f64, 1.2),
                            UnitQuaternion::from_euler_angles(0.05, -0.03, 0.2 + 0.004 * k as f64),
                        )
                    })
                    .collect();
                let planes: Vec<PlaneHit> = poses.iter().map(PlaneHit::new).collect();
                let one = r.cast_instants(&planes, &tex);
                let mut mean = vec![0f32; one.data.len()];
                for p in &poses {
                    for (m, v) in mean.iter_mut().zip(&r.cast(p, &tex).data) {
                        *m += v / 4.0;
                    }
                }
                let worst = one
                    .data
                    .iter()
                    .zip(&mean)
                    .map(|(a, b)| (a - b).abs())
                    .fold(0f32, f32::max);
                assert!(worst < 1e-3, "{format:?} dist {dist:?}: off by {worst}");
                // And it is really blurred: unlike the first instant alone.
                let first = r.cast(&poses[0], &tex);
                let moved = one
                    .data
                    .iter()
                    .zip(&first.data)
                    .filter(|(a, b)| (*a - *b).abs() > 1.0);
                assert!(moved.count() > 1000);
            }
        }
    }

    #[test]
    fn interpolated_sample_rays_are_the_lens_inverse() {
        // Strong barrel distortion at 1280×720 (corners ~25 % pulled in): a sample's ray
        // blended from its pixel's corner rays lands, through the forward model, on the sample.
        for (w, h, fx) in [(1280u32, 720u32, 900.0), (512, 512, 458.5)] {
            let cam = CameraModel {
                width: w,
                height: h,
                fx,
                fy: fx * 0.998,
                cx: w as f64 / 2.0 + 3.3,
                cy: h as f64 / 2.0 - 2.1,
                dist: [-0.32, 0.12, 0.0012, -0.0009, -0.02],
            };
            let lens = Lens::of(&cam);
            let (wu, hu) = (w as usize, h as usize);
            let corners = corner_rays(&lens, wu, hu, 2);
            let mut worst: f64 = 0.0;
            let mut offs = [(0.0, 0.0); 16];
            for v in (0..hu).step_by(7) {
                for u in (0..wu).step_by(11) {
                    pixel_offsets(u, v, 4, &mut offs);
                    let i = v * (wu + 1) + u;
                    for o in offs {
                        let (x, y) = bilinear(
                            corners[i],
                            corners[i + 1],
                            corners[i + wu + 1],
                            corners[i + wu + 2],
                            o.0 + 0.5,
                            o.1 + 0.5,
                        );
                        let p = lens.project([x, y, 1.0]).unwrap();
                        let e = (p[0] - (u as f64 + o.0)).hypot(p[1] - (v as f64 + o.1));
                        worst = worst.max(e);
                    }
                }
            }
            assert!(worst < 1e-3, "{w}x{h}: interpolated ray off by {worst} px");
            println!("{w}x{h}: worst {worst:.2e} px");
        }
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
