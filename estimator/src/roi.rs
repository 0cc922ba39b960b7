//! Tracked-window (ROI) tag detection: after a detection, the next frame is searched only in a
//! window around the corners a constant-velocity track predicts, at full resolution; the whole
//! frame (decimated) is searched only to acquire or re-acquire the tag, or at a set interval.
//! No paper equations (docs/daemon.md, "Detector modes").
//!
//! The window's margin grows with the corners' speed and the time since the last detection,
//! plus a fixed part and a fraction of the tag's size in pixels (the prediction's uncertainty).
//! Windows are aligned to the library's 4-pixel threshold tiles, so inside a window the C
//! detector sees the same pixels and computes the same thresholds as a full-frame search at
//! decimation 1 around the tag: the corners are the same, shifted back by the window offset.

use crate::apriltag::{Detector, DetectorOptions, TagDetection, TagError, Window};
use crate::image::Image;
use nalgebra::{Point2, Vector2};
use serde::{Deserialize, Serialize};

/// How each frame is searched.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum DetectorMode {
    /// The whole frame every time, at `quad_decimate`.
    #[default]
    Full,
    /// A window around each tracked tag at decimation 1; the whole frame to (re)acquire.
    Roi,
}

impl std::str::FromStr for DetectorMode {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, String> {
        match s {
            "full" => Ok(Self::Full),
            "roi" => Ok(Self::Roi),
            _ => Err(format!("detector mode {s:?}: expected roi or full")),
        }
    }
}

/// Options of the tracked-window search.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct RoiOptions {
    /// Quad decimation of the whole-frame search that (re)acquires the tag.
    pub full_decimate: f32,
    /// Search the whole frame every this many frames even while tracking (0 = never: only
    /// when the tag is lost).
    pub full_every: u32,
    /// Fixed margin around the predicted corners (px).
    pub margin_px: f64,
    /// Margin as a fraction of the tag's edge in pixels (0.15: past the tag's one-cell quiet
    /// zone, 0.125 of its edge, with `margin_px` beyond it for the threshold tiles).
    pub margin_tag: f64,
    /// Margin per pixel the corners are predicted to move (× speed × time since seen).
    pub margin_motion: f64,
    /// A track older than this is dropped: the next frame searches the whole image (s).
    pub max_age_s: f64,
}

impl Default for RoiOptions {
    fn default() -> Self {
        Self {
            full_decimate: 2.0,
            full_every: 0,
            margin_px: 12.0,
            margin_tag: 0.15,
            margin_motion: 1.5,
            max_age_s: 0.5,
        }
    }
}

/// The library's threshold tile edge (libapriltag 3.3 `apriltag_quad_thresh.c`, `tilesz`).
pub const TILE_PX: u32 = 4;

/// One tracked tag: its last corners, when, and their velocity (px/s) if seen twice.
#[derive(Debug, Clone, PartialEq)]
struct Track {
    id: u32,
    t_s: f64,
    corners: [Point2<f64>; 4],
    velocity: Option<[Vector2<f64>; 4]>,
}

/// The window around `corners` moving at `velocity` (px/s), `dt_s` after they were seen, in a
/// `width` × `height` image, aligned to the library's threshold tiles.
pub fn predict_window(
    corners: &[Point2<f64>; 4],
    velocity: Option<&[Vector2<f64>; 4]>,
    dt_s: f64,
    width: u32,
    height: u32,
    opts: &RoiOptions,
) -> Window {
    let dt = dt_s.max(0.0);
    let mut pred = *corners;
    let mut motion: f64 = 0.0;
    if let Some(v) = velocity {
        for (p, v) in pred.iter_mut().zip(v) {
            *p += v * dt;
            motion = motion.max(v.norm() * dt);
        }
    }
    let edge = (0..4)
        .map(|k| (corners[k] - corners[(k + 1) % 4]).norm())
        .fold(0.0, f64::max);
    let m = opts.margin_px + opts.margin_tag * edge + opts.margin_motion * motion;
    let (mut x0, mut y0, mut x1, mut y1) = (f64::MAX, f64::MAX, f64::MIN, f64::MIN);
    for p in &pred {
        x0 = x0.min(p.x - m);
        y0 = y0.min(p.y - m);
        x1 = x1.max(p.x + m);
        y1 = y1.max(p.y + m);
    }
    align_window(x0, y0, x1, y1, width, height)
}

/// The tile-aligned window covering pixels [x0, x1] × [y0, y1] (pixel centres), cut to the image.
pub fn align_window(x0: f64, y0: f64, x1: f64, y1: f64, width: u32, height: u32) -> Window {
    if !(x0.is_finite() && y0.is_finite() && x1.is_finite() && y1.is_finite()) {
        return Window::full(width, height);
    }
    let lo = |v: f64, max: u32| -> u32 {
        let v = v.floor().clamp(0.0, max as f64) as u32;
        v / TILE_PX * TILE_PX
    };
    let hi = |v: f64, max: u32| -> u32 {
        let v = (v.ceil() + 1.0).clamp(0.0, max as f64) as u32;
        v.div_ceil(TILE_PX).saturating_mul(TILE_PX).min(max)
    };
    let (ax, ay) = (lo(x0, width), lo(y0, height));
    let (bx, by) = (hi(x1, width), hi(y1, height));
    Window {
        x0: ax,
        y0: ay,
        width: bx.saturating_sub(ax),
        height: by.saturating_sub(ay),
    }
}

/// How the last frame was searched.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct SearchReport {
    /// Windows searched.
    pub windows: u32,
    /// Pixels searched in windows.
    pub window_px: u64,
    /// Whether the whole frame was searched.
    pub full: bool,
}

/// A detector that searches as `DetectorOptions::mode` says and keeps the tracks.
/// Not `Send` (it holds the C detector): create it on the thread that uses it.
pub struct TagFinder {
    detector: Detector,
    mode: DetectorMode,
    roi: RoiOptions,
    tracks: Vec<Track>,
    /// Where the main tag of a pad was last placed from its other tags (crate::pad): its
    /// window is searched too, so the tag is found again as it comes back into the frame,
    /// but a miss there calls for no whole-frame search (it was not seen).
    placed: Option<Track>,
    since_full: u32,
    last: SearchReport,
    /// The last search's detections whose id was not asked for.
    others: Vec<TagDetection>,
    /// The lens the frames come through: corners are measured again through it
    /// (crate::lens_corners).
    lens: Option<crate::camera::CameraModel>,
    /// The rig whose footprints each detection samples (crate::footprint).
    footprint: Option<FootprintProbe>,
}

/// What a finder needs to sample the reflectance under the rig's beams (crate::footprint):
/// the frame's deck plane comes from the detection's ATDA pose.
#[derive(Debug, Clone, PartialEq)]
pub struct FootprintProbe {
    /// The calibrated camera.
    pub camera: crate::camera::CameraModel,
    /// The ToF sensors (camera frame).
    pub rig: Vec<crate::crhf::RigSensor>,
    /// The beams' full angle (rad).
    pub full_angle_rad: f64,
    /// Each sensor's footprint cone (`crate::footprint::cone_rays`), cast for every frame.
    pub rays: Vec<Vec<nalgebra::Vector3<f64>>>,
    /// The pad's tags: each detection's plane comes from its own tag's size.
    pub tag: crate::frame::TagSpec,
}

impl TagFinder {
    /// A finder for `family` with `opts` (its `mode` and `roi` included).
    pub fn new(family: &str, opts: &DetectorOptions) -> Result<Self, TagError> {
        let r = &opts.roi;
        let bad = |field, value: f64| Err(TagError::BadOption { field, value });
        if !(1.0..=8.0).contains(&r.full_decimate) {
            return bad("roi.full_decimate", r.full_decimate as f64);
        }
        for (field, v) in [
            ("roi.margin_px", r.margin_px),
            ("roi.margin_tag", r.margin_tag),
            ("roi.margin_motion", r.margin_motion),
            ("roi.max_age_s", r.max_age_s),
        ] {
            if !(v >= 0.0 && v.is_finite()) {
                return bad(field, v);
            }
        }
        Ok(Self {
            detector: Detector::new(family, opts)?,
            mode: opts.mode,
            roi: opts.roi,
            tracks: Vec::new(),
            placed: None,
            since_full: 0,
            last: SearchReport::default(),
            others: Vec::new(),
            lens: None,
            footprint: None,
        })
    }

    /// This finder with every detection's corners measured again through `cam`
    /// (crate::lens_corners); without it, corners are as the library found them.
    pub fn with_lens(mut self, cam: crate::camera::CameraModel) -> Self {
        self.lens = Some(cam);
        self
    }

    /// This finder with every detection carrying the reflectance under the rig's beam
    /// footprints ([`TagDetection::footprint`]); `None` or a zero angle samples nothing.
    pub fn with_footprint(mut self, probe: Option<FootprintProbe>) -> Self {
        self.footprint = probe.filter(|p| p.full_angle_rad > 0.0);
        self
    }

    /// The mode.
    pub fn mode(&self) -> DetectorMode {
        self.mode
    }

    /// How the last frame was searched.
    pub fn last_search(&self) -> SearchReport {
        self.last
    }

    /// Forget every track: the next frame is searched whole.
    pub fn reset(&mut self) {
        self.tracks.clear();
        self.placed = None;
    }

    /// The windows the next frame at `t_s` would be searched in (empty: the whole frame).
    pub fn windows(&self, t_s: f64, width: u32, height: u32) -> Vec<Window> {
        let mut out: Vec<Window> = Vec::new();
        for tr in self.tracks.iter().chain(&self.placed) {
            let w = predict_window(
                &tr.corners,
                tr.velocity.as_ref(),
                t_s - tr.t_s,
                width,
                height,
                &self.roi,
            );
            // Overlapping windows merge into their bounding box (one library call).
            if let Some(o) = out.iter_mut().find(|o| overlaps(o, &w)) {
                *o = union(o, &w);
            } else if w.area() > 0 {
                out.push(w);
            }
        }
        out
    }

    /// The last search's detections whose id was not in `ids` (a wrong tag on the deck shows
    /// here; only what was searched: in `roi` mode, the windows or the decimated frame).
    pub fn others(&self) -> &[TagDetection] {
        &self.others
    }

    /// Detections in `img` captured at `t_s` whose id is in `ids` (every id if empty).
    ///
    /// `full` mode: the whole frame. `roi` mode: the tracked tags' windows; the whole frame,
    /// decimated, when nothing is tracked, when a window misses its tag (the same frame, so a
    /// tag that jumped out of its window is found at once), or every `full_every` frames.
    pub fn find(&mut self, img: &Image, t_s: f64, ids: &[u32]) -> Vec<TagDetection> {
        let wanted = |d: &TagDetection| ids.is_empty() || ids.contains(&d.id);
        self.last = SearchReport::default();
        let mut others: Vec<TagDetection> = Vec::new();
        let mut keep = |d: &TagDetection| {
            if wanted(d) {
                true
            } else {
                if !others.iter().any(|o| o.id == d.id) {
                    others.push(d.clone());
                }
                false
            }
        };
        if self.mode == DetectorMode::Full {
            self.last.full = true;
            let found = self
                .detector
                .detect(img)
                .into_iter()
                .filter(&mut keep)
                .collect();
            self.others = others;
            return self.through_lens(img, found);
        }
        self.tracks
            .retain(|tr| t_s - tr.t_s <= self.roi.max_age_s && t_s >= tr.t_s);
        if self.tracks.is_empty() {
            self.placed = None;
        }
        let periodic = self.roi.full_every > 0 && self.since_full + 1 >= self.roi.full_every;
        let mut found: Vec<TagDetection> = Vec::new();
        let mut complete = false;
        if !self.tracks.is_empty() && !periodic {
            for w in self.windows(t_s, img.width, img.height) {
                self.last.windows += 1;
                self.last.window_px += w.area();
                found.extend(
                    self.detector
                        .detect_in(img, Some(w), Some(1.0))
                        .into_iter()
                        .filter(&mut keep),
                );
            }
            dedup(&mut found);
            complete = self
                .tracks
                .iter()
                .all(|tr| found.iter().any(|d| d.id == tr.id));
        }
        if !complete {
            self.last.full = true;
            self.since_full = 0;
            let full: Vec<TagDetection> = self
                .detector
                .detect_in(img, None, Some(self.roi.full_decimate))
                .into_iter()
                .filter(&mut keep)
                .collect();
            // Window detections (decimation 1) win over the decimated search's for their id.
            for d in full {
                if !found.iter().any(|f| f.id == d.id) {
                    found.push(d);
                }
            }
        } else {
            self.since_full += 1;
        }
        self.others = others;
        // The tracks follow the corners the estimator gets.
        let found = self.through_lens(img, found);
        self.update(t_s, &found);
        found
    }

    /// The main tag of `tag`'s pad in `img` captured at `t_s` (every pad id searched, as
    /// [`Self::find`]): best decision margin, else placed from the pad's other tags through the
    /// finder's lens (crate::pad::main_detection; without a lens, in pixels).
    pub fn find_main(
        &mut self,
        img: &Image,
        t_s: f64,
        tag: &crate::frame::TagSpec,
    ) -> Option<TagDetection> {
        let found = self.find(img, t_s, &tag.ids());
        let cam = self.lens.unwrap_or(crate::camera::CameraModel {
            width: img.width,
            height: img.height,
            fx: 1.0,
            fy: 1.0,
            cx: 0.0,
            cy: 0.0,
            dist: [0.0; 5],
        });
        let main = crate::pad::main_detection(found, tag, &cam);
        // A placed main tag is looked for where it was placed on the next frame.
        self.placed = main
            .as_ref()
            .filter(|d| d.pad.is_some() && self.mode == DetectorMode::Roi)
            .map(|d| Track {
                id: d.id,
                t_s,
                corners: d.corners,
                velocity: None,
            });
        main
    }

    /// `found` with corners measured again through the lens (when the finder has one).
    fn through_lens(&self, img: &Image, found: Vec<TagDetection>) -> Vec<TagDetection> {
        let found: Vec<TagDetection> = match &self.lens {
            Some(cam) => found
                .iter()
                .map(|d| crate::lens_corners::refine_for_lens(img, cam, d))
                .collect(),
            None => found,
        };
        match &self.footprint {
            Some(p) => found
                .into_iter()
                .map(|mut d| {
                    let size = p.tag.size_of(d.id).unwrap_or(p.tag.size_m);
                    d.footprint = crate::apriltag::atda_pose(&d, &p.camera, size).map(|a| {
                        std::sync::Arc::new(
                            p.rig
                                .iter()
                                .zip(&p.rays)
                                .map(|(s, rays)| {
                                    crate::footprint::sample_reflectance(
                                        img, &p.camera, &a.pose, s, rays,
                                    )
                                })
                                .collect(),
                        )
                    });
                    d
                })
                .collect(),
            None => found,
        }
    }

    /// Replace the tracks by this frame's detections (velocity from the previous sighting).
    fn update(&mut self, t_s: f64, dets: &[TagDetection]) {
        let mut next = Vec::with_capacity(dets.len());
        for d in dets {
            let velocity = self
                .tracks
                .iter()
                .find(|tr| tr.id == d.id && t_s > tr.t_s)
                .map(|tr| {
                    let dt = t_s - tr.t_s;
                    [0, 1, 2, 3].map(|k| (d.corners[k] - tr.corners[k]) / dt)
                });
            next.push(Track {
                id: d.id,
                t_s,
                corners: d.corners,
                velocity,
            });
        }
        self.tracks = next;
    }
}

/// Keep the best decision margin per (id, nearly equal centre): two merged windows can both
/// hold a tag only once, but two windows of one tag must not report it twice.
fn dedup(found: &mut Vec<TagDetection>) {
    found.sort_by(|a, b| b.decision_margin.total_cmp(&a.decision_margin));
    let mut out: Vec<TagDetection> = Vec::with_capacity(found.len());
    for d in found.drain(..) {
        if !out
            .iter()
            .any(|o| o.id == d.id && (o.center - d.center).norm() < 2.0)
        {
            out.push(d);
        }
    }
    *found = out;
}

fn overlaps(a: &Window, b: &Window) -> bool {
    a.x0 < b.x0 + b.width
        && b.x0 < a.x0 + a.width
        && a.y0 < b.y0 + b.height
        && b.y0 < a.y0 + a.height
}

fn union(a: &Window, b: &Window) -> Window {
    let x0 = a.x0.min(b.x0);
    let y0 = a.y0.min(b.y0);
    let x1 = (a.x0 + a.width).max(b.x0 + b.width);
    let y1 = (a.y0 + a.height).max(b.y0 + b.height);
    Window {
        x0,
        y0,
        width: x1 - x0,
        height: y1 - y0,
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::apriltag::TagFamily;
    use crate::image::PixelFormat;
    use nalgebra::Matrix3;

    /// A gray `w` × `h` frame: a cluttered background (hashed 9-px blocks with dark squares)
    /// and tag 3 of tag36h11 mapped by the homography `h` from tag units [−1, 1]² (border
    /// square) to pixels, 4 × 4 supersampled. An independent renderer: the estimator's own
    /// projection code is not used.
    fn frame(w: u32, h: u32, hmg: &Matrix3<f64>) -> Image {
        let code = TagFamily::new("tag36h11").unwrap().code_image(3).unwrap();
        let inv = hmg.try_inverse().unwrap();
        let (tw, wab) = (code.total_width as f64, code.width_at_border as f64);
        let mut img = Image::new(w, h, PixelFormat::Gray8);
        for v in 0..h {
            for u in 0..w {
                let mut acc = 0.0;
                for s in 0..16 {
                    let (x, y) = (
                        u as f64 + ((s % 4) as f64 + 0.5) / 4.0 - 0.5,
                        v as f64 + ((s / 4) as f64 + 0.5) / 4.0 - 0.5,
                    );
                    let q = inv * nalgebra::Vector3::new(x, y, 1.0);
                    // Tag units → cells: the border square spans wab cells of the tw image.
                    let (cx, cy) = (
                        (q.x / q.z + 1.0) / 2.0 * wab + (tw - wab) / 2.0,
                        (q.y / q.z + 1.0) / 2.0 * wab + (tw - wab) / 2.0,
                    );
                    let val = if cx >= 0.0 && cy >= 0.0 && cx < tw && cy < tw {
                        code.cell(cx as usize, cy as usize) as f64
                    } else {
                        let (bx, by) = ((x / 9.0).floor() as i64, (y / 9.0).floor() as i64);
                        let hsh = (bx.wrapping_mul(73_856_093) ^ by.wrapping_mul(19_349_663))
                            .rem_euclid(251) as f64;
                        let (fx, fy) = (x / 9.0 - bx as f64, y / 9.0 - by as f64);
                        if hsh < 120.0 && fx > 0.3 && fx < 0.7 && fy > 0.3 && fy < 0.7 {
                            20.0
                        } else {
                            90.0 + hsh * 0.5
                        }
                    };
                    acc += val;
                }
                img.data[(v * w + u) as usize] = (acc / 16.0).round() as u8;
            }
        }
        img
    }

    /// Tag centred at (cx, cy), half-edge `s` px, rotated by `a`, with a little perspective.
    fn homography(cx: f64, cy: f64, s: f64, a: f64) -> Matrix3<f64> {
        let (c, sn) = (a.cos(), a.sin());
        Matrix3::new(
            s * c,
            -s * sn,
            cx,
            s * sn,
            s * c,
            cy,
            0.0004 * s,
            0.0002 * s,
            1.0,
        )
    }

    /// Full-frame and window corners agree to this (px): the library computes in float32
    /// in its own coordinates; corner noise on real frames is ~0.05 px.
    const SAME: f64 = 0.02;

    fn opts(mode: DetectorMode) -> DetectorOptions {
        DetectorOptions {
            mode,
            threads: 1,
            ..DetectorOptions::default()
        }
    }

    #[test]
    fn window_corners_equal_full_frame_corners_exactly() {
        let img = frame(320, 240, &homography(150.3, 118.7, 40.0, 0.3));
        let mut full = Detector::new("tag36h11", &opts(DetectorMode::Full)).unwrap();
        let d_full = full.detect(&img);
        assert_eq!(d_full.len(), 1, "the full-frame search finds the tag");
        let d = &d_full[0];
        // Windows at several tile-aligned offsets and sizes around the tag: the same pixels,
        // tiles and thresholds, so the same corners up to the library's float32 arithmetic in
        // window coordinates (its centroid-slope sort can order a tie differently), `SAME`.
        let mut seen = 0;
        for (m, dx, dy) in [(16.0, 0.0, 0.0), (24.0, 5.0, -3.0), (40.0, -7.0, 9.0)] {
            let xs = d.corners.iter().map(|p| p.x);
            let ys = d.corners.iter().map(|p| p.y);
            let (x0, x1) = (
                xs.clone().fold(f64::MAX, f64::min),
                xs.fold(f64::MIN, f64::max),
            );
            let (y0, y1) = (
                ys.clone().fold(f64::MAX, f64::min),
                ys.fold(f64::MIN, f64::max),
            );
            let w = align_window(x0 - m + dx, y0 - m + dy, x1 + m + dx, y1 + m + dy, 320, 240);
            assert_eq!((w.x0 % TILE_PX, w.y0 % TILE_PX), (0, 0));
            assert!(w.x0 > 0 && w.y0 > 0 && w.area() < 320 * 240 / 2);
            let r = full.detect_in(&img, Some(w), Some(1.0));
            assert_eq!(r.len(), 1, "window {w:?}");
            for k in 0..4 {
                assert!(
                    (r[0].corners[k] - d.corners[k]).norm() < SAME,
                    "window {w:?} corner {k}: {} vs {}",
                    r[0].corners[k],
                    d.corners[k]
                );
            }
            assert!((r[0].center - d.center).norm() < SAME);
            let hd = (r[0].homography / r[0].homography[(2, 2)]
                - d.homography / d.homography[(2, 2)])
                .abs()
                .max();
            assert!(hd < 1e-3, "homography differs by {hd}");
            seen += 1;
        }
        assert_eq!(seen, 3);
        // The same pixels in RGB and YUYV: the extracted window luma gives the same corners.
        let mut rgb = Image::new(320, 240, PixelFormat::Rgb8);
        for (i, v) in img.data.iter().enumerate() {
            rgb.data[3 * i..3 * i + 3].copy_from_slice(&[*v; 3]);
        }
        let w = align_window(100.0, 70.0, 200.0, 170.0, 320, 240);
        for im in [rgb.clone(), rgb.to_yuyv().unwrap()] {
            let r = full.detect_in(&im, Some(w), Some(1.0));
            assert_eq!(r.len(), 1);
            assert!((r[0].corners[0] - d.corners[0]).norm() < SAME);
        }
    }

    #[test]
    fn window_results_are_shifted_back_by_the_offset_exactly() {
        // The window (x0, y0, w, h) of `big` holds exactly the bytes of `small`, so the library
        // returns the same numbers for both: our corners must differ by the offset alone.
        let small = frame(200, 160, &homography(95.2, 81.6, 36.0, -0.4));
        let (x0, y0) = (52u32, 36u32);
        let mut big = Image::new(400, 300, PixelFormat::Gray8);
        for v in 0..160 {
            let row = &small.data[(v * 200) as usize..((v + 1) * 200) as usize];
            let at = ((v + y0) * 400 + x0) as usize;
            big.data[at..at + 200].copy_from_slice(row);
        }
        let mut det = Detector::new("tag36h11", &opts(DetectorMode::Full)).unwrap();
        let a = det.detect(&small);
        let w = Window {
            x0,
            y0,
            width: 200,
            height: 160,
        };
        let b = det.detect_in(&big, Some(w), Some(1.0));
        assert_eq!((a.len(), b.len()), (1, 1));
        let off = Vector2::new(x0 as f64, y0 as f64);
        for k in 0..4 {
            assert_eq!(b[0].corners[k], a[0].corners[k] + off, "corner {k}");
        }
        assert_eq!(b[0].center, a[0].center + off);
        // The homography maps tag units to the shifted corners.
        for (k, [x, y]) in crate::apriltag::CORNER_TAG_UNITS.iter().enumerate() {
            let q = b[0].homography * nalgebra::Vector3::new(*x, *y, 1.0);
            assert!((Point2::new(q.x / q.z, q.y / q.z) - b[0].corners[k]).norm() < 1e-6);
        }
    }

    #[test]
    fn the_finder_tracks_in_windows_and_reacquires_after_a_loss() {
        let mut f = TagFinder::new("tag36h11", &opts(DetectorMode::Roi)).unwrap();
        let mut full = Detector::new("tag36h11", &opts(DetectorMode::Full)).unwrap();
        let blank = frame(320, 240, &homography(-500.0, -500.0, 10.0, 0.0));
        let mut t = 0.0;
        // The tag moves 3 px per frame to the right; frames 6..9 it is hidden.
        for k in 0..14 {
            t = k as f64 * 0.05;
            let hidden = (6..9).contains(&k);
            let img = if hidden {
                blank.clone()
            } else {
                frame(
                    320,
                    240,
                    &homography(120.0 + 3.0 * k as f64, 110.0, 36.0, 0.2),
                )
            };
            let got = f.find(&img, t, &[3]);
            let s = f.last_search();
            if hidden {
                assert!(got.is_empty());
                continue;
            }
            assert_eq!(got.len(), 1, "frame {k}");
            match k {
                // Acquisition and the first frame after the loss: the whole frame.
                0 | 9 => assert!(s.full && s.windows == 0, "frame {k}: {s:?}"),
                _ => {
                    assert!(!s.full && s.windows == 1, "frame {k}: {s:?}");
                    assert!(s.window_px < 320 * 240 / 3, "frame {k}: {s:?}");
                    // Inside a window: exactly the full-frame decimation-1 corners.
                    let d = &full.detect(&img)[0];
                    for c in 0..4 {
                        let e = (got[0].corners[c] - d.corners[c]).norm();
                        assert!(
                            e < SAME,
                            "frame {k} corner {c}: {e} px, {s:?} {:?}",
                            f.windows(t, 320, 240)
                        );
                    }
                }
            }
        }
        assert!(t > 0.6);
        // A jump out of the window is found in the same frame by the whole-frame fallback.
        let img = frame(320, 240, &homography(250.0, 60.0, 36.0, 0.2));
        let got = f.find(&img, t + 0.05, &[3]);
        assert_eq!(got.len(), 1);
        assert!(f.last_search().full && f.last_search().windows == 1);
        // Other ids are not reported; full mode searches the whole frame every time.
        assert!(f.find(&img, t + 0.1, &[4]).is_empty());
        let mut ff = TagFinder::new("tag36h11", &opts(DetectorMode::Full)).unwrap();
        assert_eq!(ff.find(&img, 0.0, &[]).len(), 1);
        assert!(ff.last_search().full);
    }

    #[test]
    fn windows_grow_with_motion_and_stay_in_the_image() {
        let c = [
            Point2::new(100.0, 140.0),
            Point2::new(140.0, 140.0),
            Point2::new(140.0, 100.0),
            Point2::new(100.0, 100.0),
        ];
        let o = RoiOptions::default();
        let still = predict_window(&c, None, 0.05, 640, 480, &o);
        let v = [Vector2::new(400.0, 0.0); 4];
        let moving = predict_window(&c, Some(&v), 0.05, 640, 480, &o);
        assert!(moving.width > still.width + 20, "{still:?} {moving:?}");
        assert!(moving.x0 + moving.width > still.x0 + still.width + 20);
        let edge = predict_window(
            &c.map(|p| p - Vector2::new(99.0, 99.0)),
            None,
            0.0,
            64,
            48,
            &o,
        );
        assert_eq!((edge.x0, edge.y0), (0, 0));
        assert!(edge.x0 + edge.width <= 64 && edge.y0 + edge.height <= 48);
        assert_eq!("roi".parse::<DetectorMode>(), Ok(DetectorMode::Roi));
        assert!("fast".parse::<DetectorMode>().is_err());
        let bad = DetectorOptions {
            roi: RoiOptions {
                margin_px: -1.0,
                ..o
            },
            ..DetectorOptions::default()
        };
        assert!(TagFinder::new("tag36h11", &bad).is_err());
    }
}
