//! Safe wrapper over the 29 symbols Debian's libapriltag 3.3.0 exports (docs/architecture.md), and ATDA.
//! ATDA = the library's `estimate_tag_pose` (homography + orthogonal iteration), the paper's baseline.

use crate::camera::CameraModel;
use crate::image::Image;
use crate::pose::Pose;
use apriltag_sys as sys;
use nalgebra::{Matrix3, Point2, Rotation3, Translation3, UnitQuaternion, Vector3};
use std::ffi::CStr;
use thiserror::Error;

/// Errors of the AprilTag wrapper.
#[derive(Debug, Error, PartialEq)]
pub enum TagError {
    /// The family name is not one the library provides.
    #[error("unknown AprilTag family {0:?} (known: {known})", known = TagFamily::KNOWN.join(", "))]
    UnknownFamily(String),
    /// The tag id is outside the family.
    #[error("tag id {id} outside family {family} ({ncodes} codes)")]
    BadId {
        /// Family name.
        family: String,
        /// Requested id.
        id: u32,
        /// Codes in the family.
        ncodes: u32,
    },
    /// The library returned a null pointer.
    #[error("libapriltag returned NULL from {0}")]
    Null(&'static str),
    /// A detector option is out of range.
    #[error("detector option {field} = {value} is out of range")]
    BadOption {
        /// Option name.
        field: &'static str,
        /// Offending value.
        value: f64,
    },
}

type CreateFn = unsafe extern "C" fn() -> *mut sys::apriltag_family_t;
type DestroyFn = unsafe extern "C" fn(*mut sys::apriltag_family_t);

fn family_fns(name: &str) -> Option<(CreateFn, DestroyFn)> {
    Some(match name {
        "tag36h11" => (sys::tag36h11_create, sys::tag36h11_destroy),
        "tag25h9" => (sys::tag25h9_create, sys::tag25h9_destroy),
        "tag16h5" => (sys::tag16h5_create, sys::tag16h5_destroy),
        "tagCircle21h7" => (sys::tagCircle21h7_create, sys::tagCircle21h7_destroy),
        "tagCircle49h12" => (sys::tagCircle49h12_create, sys::tagCircle49h12_destroy),
        "tagCustom48h12" => (sys::tagCustom48h12_create, sys::tagCustom48h12_destroy),
        "tagStandard41h12" => (sys::tagStandard41h12_create, sys::tagStandard41h12_destroy),
        "tagStandard52h13" => (sys::tagStandard52h13_create, sys::tagStandard52h13_destroy),
        _ => return None,
    })
}

/// One AprilTag family from the C library (its own code table).
pub struct TagFamily {
    ptr: *mut sys::apriltag_family_t,
    destroy: DestroyFn,
    name: String,
}

/// The printed image of one tag: `total_width²` cells, 0 = black, 255 = white, row-major,
/// row 0 at the top, as the library's reference images print it.
#[derive(Debug, Clone, PartialEq)]
pub struct TagCodeImage {
    /// Cells per side of the whole image (tag36h11: 10).
    pub total_width: usize,
    /// Cells per side of the black border square (tag36h11: 8); its edge is the tag size.
    pub width_at_border: usize,
    /// Cell values, row-major.
    pub cells: Vec<u8>,
}

impl TagCodeImage {
    /// Cell value at column `x`, row `y`.
    pub fn cell(&self, x: usize, y: usize) -> u8 {
        self.cells[y * self.total_width + x]
    }
}

impl TagFamily {
    /// Family names the Debian library exports.
    pub const KNOWN: [&'static str; 8] = [
        "tag36h11",
        "tag25h9",
        "tag16h5",
        "tagCircle21h7",
        "tagCircle49h12",
        "tagCustom48h12",
        "tagStandard41h12",
        "tagStandard52h13",
    ];

    /// Create a family by name (e.g. `tag36h11`).
    pub fn new(name: &str) -> Result<Self, TagError> {
        let (create, destroy) =
            family_fns(name).ok_or_else(|| TagError::UnknownFamily(name.to_string()))?;
        // SAFETY: the create functions take no arguments and return an owned family.
        let ptr = unsafe { create() };
        if ptr.is_null() {
            return Err(TagError::Null("tag family create"));
        }
        Ok(Self {
            ptr,
            destroy,
            name: name.to_string(),
        })
    }

    /// Family name.
    pub fn name(&self) -> &str {
        &self.name
    }

    /// Number of codes (tag ids) in the family.
    pub fn ncodes(&self) -> u32 {
        // SAFETY: ptr is a valid family for our lifetime.
        unsafe { (*self.ptr).ncodes }
    }

    /// Name as the library stores it.
    pub fn library_name(&self) -> String {
        // SAFETY: name is a NUL-terminated static string in the family.
        unsafe {
            CStr::from_ptr((*self.ptr).name)
                .to_string_lossy()
                .into_owned()
        }
    }

    /// The tag image for `id`, built from the family's code table exactly as the
    /// library's `apriltag_to_image` does.
    pub fn code_image(&self, id: u32) -> Result<TagCodeImage, TagError> {
        // SAFETY: ptr valid; arrays have nbits entries, codes has ncodes.
        let f = unsafe { &*self.ptr };
        if id >= f.ncodes {
            return Err(TagError::BadId {
                family: self.name.clone(),
                id,
                ncodes: f.ncodes,
            });
        }
        let tw = f.total_width as usize;
        let wab = f.width_at_border as usize;
        let code = unsafe { *f.codes.add(id as usize) };
        let mut cells = vec![0u8; tw * tw];
        let wbw = wab + if f.reversed_border { 0 } else { 2 };
        let wbs = (tw - wbw) / 2;
        for i in 0..wbw.saturating_sub(1) {
            cells[wbs * tw + wbs + i] = 255;
            cells[(wbs + i) * tw + tw - 1 - wbs] = 255;
            cells[(tw - 1 - wbs) * tw + wbs + i + 1] = 255;
            cells[(wbs + 1 + i) * tw + wbs] = 255;
        }
        let bs = (tw - wab) / 2;
        for i in 0..f.nbits as usize {
            if code & (1u64 << (f.nbits as usize - i - 1)) != 0 {
                let (bx, by) = unsafe { (*f.bit_x.add(i) as usize, *f.bit_y.add(i) as usize) };
                cells[(by + bs) * tw + bx + bs] = 255;
            }
        }
        Ok(TagCodeImage {
            total_width: tw,
            width_at_border: wab,
            cells,
        })
    }

    /// The library's own `apriltag_to_image` (freed with libc `free`: two allocations in 3.3.0).
    pub fn library_code_image(&self, id: u32) -> Result<TagCodeImage, TagError> {
        if id >= self.ncodes() {
            return Err(TagError::BadId {
                family: self.name.clone(),
                id,
                ncodes: self.ncodes(),
            });
        }
        // SAFETY: id in range (the C asserts it), family valid.
        let im = unsafe { sys::apriltag_to_image(self.ptr, id as i32) };
        if im.is_null() {
            return Err(TagError::Null("apriltag_to_image"));
        }
        let (w, h, stride, buf) = unsafe { ((*im).width, (*im).height, (*im).stride, (*im).buf) };
        let mut cells = Vec::with_capacity((w * h) as usize);
        for y in 0..h {
            for x in 0..w {
                cells.push(unsafe { *buf.add((y * stride + x) as usize) });
            }
        }
        // SAFETY: image_u8_create_stride callocs the buffer and the struct separately.
        unsafe {
            libc::free(buf as *mut libc::c_void);
            libc::free(im as *mut libc::c_void);
        }
        Ok(TagCodeImage {
            total_width: w as usize,
            width_at_border: unsafe { (*self.ptr).width_at_border } as usize,
            cells,
        })
    }
}

impl Drop for TagFamily {
    fn drop(&mut self) {
        // SAFETY: created by the matching create function, destroyed once.
        unsafe { (self.destroy)(self.ptr) }
    }
}

/// Detector options (the library's fields).
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct DetectorOptions {
    /// Decimation of the quad search (1 = full resolution).
    pub quad_decimate: f32,
    /// Gaussian blur σ before quad search (0 = none).
    pub quad_sigma: f32,
    /// Worker threads inside the library (`nthreads` in bench.toml works too).
    #[serde(alias = "nthreads")]
    pub threads: u32,
    /// Refine edges of decimated quads against the full image.
    pub refine_edges: bool,
    /// Decode sharpening.
    pub decode_sharpening: f64,
    /// Reject detections with more corrected bits than this.
    pub max_hamming: u32,
    /// `full`: every frame searched whole at `quad_decimate`; `roi`: a window around the
    /// tracked tag at full resolution, the whole frame only to (re)acquire (docs/daemon.md).
    pub mode: crate::roi::DetectorMode,
    /// The tracked-window search (`mode = "roi"`).
    pub roi: crate::roi::RoiOptions,
}

impl Default for DetectorOptions {
    fn default() -> Self {
        Self {
            quad_decimate: 1.0,
            quad_sigma: 0.0,
            // Two: the bench machine's cores; a window search is short either way.
            threads: 2,
            refine_edges: true,
            decode_sharpening: 0.25,
            max_hamming: 1,
            mode: crate::roi::DetectorMode::Full,
            roi: crate::roi::RoiOptions::default(),
        }
    }
}

/// One decoded tag, corners in docs/conventions.md pixels (top-left pixel centre at (0, 0)).
#[derive(Debug, Clone, PartialEq)]
pub struct TagDetection {
    /// Tag id.
    pub id: u32,
    /// Bits corrected.
    pub hamming: u32,
    /// The library's decision margin (higher is better).
    pub decision_margin: f32,
    /// Corners in the library's order: tag-frame (−s/2, +s/2), (+s/2, +s/2), (+s/2, −s/2), (−s/2, −s/2).
    pub corners: [Point2<f64>; 4],
    /// Tag centre in pixels.
    pub center: Point2<f64>,
    /// Homography from tag coordinates in [−1, 1]² to pixels as docs/conventions.md defines them.
    pub homography: Matrix3<f64>,
    /// The reflectance under each rig sensor's beam footprint in this frame, where the finder
    /// was told the rig (crate::footprint; `None` otherwise).
    pub footprint: Option<std::sync::Arc<FootprintSamples>>,
    /// Where the tag was not itself seen but placed from its pad's other tags
    /// (crate::pad::main_detection): those tags as detected. `None` for a tag seen itself.
    pub pad: Option<std::sync::Arc<Vec<crate::pad::PadSource>>>,
}

/// Per rig sensor, the reflectance under each ray of its footprint cone
/// (`crate::footprint::sample_reflectance`); `None` where the footprint leaves the image.
pub type FootprintSamples = Vec<Option<Vec<f32>>>;

/// Tag-frame coordinates (units of half the tag size) of the four corners in detection order.
pub const CORNER_TAG_UNITS: [[f64; 2]; 4] = [[-1.0, 1.0], [1.0, 1.0], [1.0, -1.0], [-1.0, -1.0]];

/// An AprilTag detector with one family. Not `Send`: create it on the thread that uses it.
pub struct Detector {
    td: *mut sys::apriltag_detector_t,
    family: TagFamily,
    max_hamming: u32,
    /// Luma of an RGB/YUYV frame or window, reused from frame to frame.
    scratch: Vec<u8>,
}

/// A rectangle of an image: pixels [x0, x0 + width) × [y0, y0 + height).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Window {
    /// First column.
    pub x0: u32,
    /// First row.
    pub y0: u32,
    /// Columns.
    pub width: u32,
    /// Rows.
    pub height: u32,
}

impl Window {
    /// The whole of a `width` × `height` image.
    pub fn full(width: u32, height: u32) -> Self {
        Self {
            x0: 0,
            y0: 0,
            width,
            height,
        }
    }

    /// This window cut to a `width` × `height` image (possibly empty).
    pub fn clipped(self, width: u32, height: u32) -> Self {
        let x0 = self.x0.min(width);
        let y0 = self.y0.min(height);
        Self {
            x0,
            y0,
            width: self.width.min(width - x0),
            height: self.height.min(height - y0),
        }
    }

    /// Pixels in the window.
    pub fn area(&self) -> u64 {
        self.width as u64 * self.height as u64
    }
}

/// The library's pixel origin: the top-left pixel's centre is (0.5, 0.5) (apriltag#121).
pub const LIBRARY_PIXEL_OFFSET: f64 = 0.5;

impl Detector {
    /// Create a detector for `family` with `opts`.
    pub fn new(family: &str, opts: &DetectorOptions) -> Result<Self, TagError> {
        if !(1.0..=8.0).contains(&opts.quad_decimate) {
            return Err(TagError::BadOption {
                field: "quad_decimate",
                value: opts.quad_decimate as f64,
            });
        }
        if !(0.0..=10.0).contains(&opts.quad_sigma) {
            return Err(TagError::BadOption {
                field: "quad_sigma",
                value: opts.quad_sigma as f64,
            });
        }
        if opts.threads == 0 || opts.threads > 64 {
            return Err(TagError::BadOption {
                field: "threads",
                value: opts.threads as f64,
            });
        }
        let family = TagFamily::new(family)?;
        // SAFETY: plain constructor.
        let td = unsafe { sys::apriltag_detector_create() };
        if td.is_null() {
            return Err(TagError::Null("apriltag_detector_create"));
        }
        unsafe {
            (*td).quad_decimate = opts.quad_decimate;
            (*td).quad_sigma = opts.quad_sigma;
            (*td).nthreads = opts.threads as i32;
            (*td).refine_edges = opts.refine_edges as i32;
            (*td).decode_sharpening = opts.decode_sharpening;
            // bits_corrected: the library allocates its quick-decode table for this many.
            sys::apriltag_detector_add_family_bits(td, family.ptr, opts.max_hamming.min(3) as i32);
        }
        Ok(Self {
            td,
            family,
            max_hamming: opts.max_hamming,
            scratch: Vec::new(),
        })
    }

    /// The detector's family.
    pub fn family(&self) -> &TagFamily {
        &self.family
    }

    /// Detect tags in the luma of `img` (gray, RGB or YUYV).
    pub fn detect(&mut self, img: &Image) -> Vec<TagDetection> {
        self.detect_in(img, None, None)
    }

    /// Detect tags in `window` of `img` (the whole image if `None`) at quad decimation
    /// `decimate` (the detector's own if `None`); corners, centre and homography come back in
    /// whole-image pixels. A gray image is handed to the library as a strided view of its own
    /// bytes (no copy); RGB and YUYV have the window's luma extracted into a reused buffer.
    ///
    /// With the window's origin on the library's 4-pixel threshold tiles and the tag's
    /// neighbourhood inside it, the library sees exactly the pixels, tiles and thresholds a
    /// full-frame search at decimation 1 sees around the tag, so the corners are the same
    /// (`crate::roi::align_window` aligns windows that way).
    pub fn detect_in(
        &mut self,
        img: &Image,
        window: Option<Window>,
        decimate: Option<f32>,
    ) -> Vec<TagDetection> {
        let win = window
            .unwrap_or(Window::full(img.width, img.height))
            .clipped(img.width, img.height);
        if win.area() == 0 || img.data.len() < img.format.row_bytes(img.width) * img.height as usize
        {
            return Vec::new();
        }
        if img.format == crate::image::PixelFormat::Gray8 {
            let stride = img.width as usize;
            let start = win.y0 as usize * stride + win.x0 as usize;
            let view = sys::image_u8_t {
                width: win.width as i32,
                height: win.height as i32,
                stride: stride as i32,
                buf: img.data[start..].as_ptr() as *mut u8,
            };
            // SAFETY: the view's rows lie inside img.data (win is clipped to the image).
            unsafe { self.run(view, decimate, win) }
        } else {
            let mut buf = std::mem::take(&mut self.scratch);
            img.luma_window_into(win.x0, win.y0, win.width, win.height, &mut buf);
            let view = sys::image_u8_t {
                width: win.width as i32,
                height: win.height as i32,
                stride: win.width as i32,
                buf: buf.as_ptr() as *mut u8,
            };
            // SAFETY: buf holds width × height bytes for the call.
            let out = unsafe { self.run(view, decimate, win) };
            self.scratch = buf;
            out
        }
    }

    /// Detect tags in a packed gray buffer.
    pub fn detect_gray(&mut self, width: u32, height: u32, luma: &[u8]) -> Vec<TagDetection> {
        if luma.len() < width as usize * height as usize || width == 0 || height == 0 {
            return Vec::new();
        }
        let view = sys::image_u8_t {
            width: width as i32,
            height: height as i32,
            stride: width as i32,
            buf: luma.as_ptr() as *mut u8,
        };
        // SAFETY: view points at width*height readable bytes for the call.
        unsafe { self.run(view, None, Window::full(width, height)) }
    }

    /// Run the library on `view` (window `win` of the image) and shift the results back.
    ///
    /// # Safety
    /// `view` must describe `height` rows of `width` readable bytes `stride` apart.
    unsafe fn run(
        &mut self,
        mut view: sys::image_u8_t,
        decimate: Option<f32>,
        win: Window,
    ) -> Vec<TagDetection> {
        // The library reads but does not write the buffer; the view is ours, not freed by C.
        let saved = (*self.td).quad_decimate;
        if let Some(d) = decimate {
            (*self.td).quad_decimate = d.clamp(1.0, 8.0);
        }
        let zs = sys::apriltag_detector_detect(self.td, &mut view);
        (*self.td).quad_decimate = saved;
        if zs.is_null() {
            return Vec::new();
        }
        let mut out = Vec::new();
        let za = &*zs;
        // Library pixels of the window → docs/conventions.md pixels of the whole image.
        let (ox, oy) = (
            win.x0 as f64 - LIBRARY_PIXEL_OFFSET,
            win.y0 as f64 - LIBRARY_PIXEL_OFFSET,
        );
        for i in 0..za.size.max(0) as usize {
            let detp = *(za.data.add(i * za.el_sz) as *const *mut sys::apriltag_detection_t);
            let d = &*detp;
            if d.hamming < 0 || d.hamming as u32 > self.max_hamming {
                continue;
            }
            let corners = [0, 1, 2, 3].map(|k| Point2::new(d.p[k][0] + ox, d.p[k][1] + oy));
            let mut h = Matrix3::zeros();
            let hm = &*d.H;
            if hm.nrows == 3 && hm.ncols == 3 {
                let data = hm.data.as_ptr();
                for r in 0..3 {
                    for c in 0..3 {
                        h[(r, c)] = *data.add(r * 3 + c);
                    }
                }
            }
            // Shift the homography to pixels as docs/conventions.md defines them:
            // [1 0 ox; 0 1 oy; 0 0 1] · H (ox = window origin − the library's ½).
            let shift = Matrix3::new(1.0, 0.0, ox, 0.0, 1.0, oy, 0.0, 0.0, 1.0);
            out.push(TagDetection {
                id: d.id as u32,
                hamming: d.hamming as u32,
                decision_margin: d.decision_margin,
                corners,
                center: Point2::new(d.c[0] + ox, d.c[1] + oy),
                homography: shift * h,
                footprint: None,
                pad: None,
            });
        }
        sys::apriltag_detections_destroy(zs);
        out
    }
}

impl Drop for Detector {
    fn drop(&mut self) {
        // SAFETY: created by apriltag_detector_create; the family outlives it (dropped after).
        unsafe { sys::apriltag_detector_destroy(self.td) }
    }
}

/// A `matd_t` with room for 3×3 data, laid out as the 3.3.0 flexible-array struct.
#[repr(C)]
struct Matd3x3 {
    nrows: u32,
    ncols: u32,
    data: [f64; 9],
}

/// Read a library-allocated `matd_t` and free it (one allocation in 3.3.0).
///
/// # Safety
/// `m` must be null or a `matd_t` allocated by libapriltag, not used afterwards.
unsafe fn take_matd(m: *mut sys::matd_t) -> Option<Vec<f64>> {
    if m.is_null() {
        return None;
    }
    let (r, c) = ((*m).nrows as usize, (*m).ncols as usize);
    let p = (*m).data.as_ptr();
    let v = (0..r * c).map(|i| *p.add(i)).collect();
    libc::free(m as *mut libc::c_void);
    Some(v)
}

/// Result of the library's pose estimate.
#[derive(Debug, Clone, PartialEq)]
pub struct AtdaPose {
    /// Tag → camera pose.
    pub pose: Pose,
    /// The library's object-space error of the chosen solution.
    pub error: f64,
}

/// Homography from tag units [−1, 1]² to the given (pixel) points by 4-point DLT.
pub fn homography_from_corners(corners: &[Point2<f64>; 4]) -> Option<Matrix3<f64>> {
    let mut a = nalgebra::SMatrix::<f64, 8, 9>::zeros();
    for (k, c) in corners.iter().enumerate() {
        let [x, y] = CORNER_TAG_UNITS[k];
        let (u, v) = (c.x, c.y);
        a.row_mut(2 * k)
            .copy_from_slice(&[x, y, 1.0, 0.0, 0.0, 0.0, -u * x, -u * y, -u]);
        a.row_mut(2 * k + 1)
            .copy_from_slice(&[0.0, 0.0, 0.0, x, y, 1.0, -v * x, -v * y, -v]);
    }
    let ata = a.transpose() * a;
    let eig = ata.symmetric_eigen();
    let (imin, _) = eig
        .eigenvalues
        .iter()
        .enumerate()
        .min_by(|a, b| a.1.total_cmp(b.1))?;
    let h = eig.eigenvectors.column(imin);
    let m = Matrix3::new(h[0], h[1], h[2], h[3], h[4], h[5], h[6], h[7], h[8]);
    if m[(2, 2)].abs() < 1e-300 {
        return None;
    }
    Some(m / m[(2, 2)])
}

/// ATDA: the library's `estimate_tag_pose` for one detection (docs/fusion.md item 5).
///
/// With lens distortion the corners are undistorted first and the homography refit,
/// so the library sees an ideal pinhole view. Returns `None` if the library fails.
pub fn atda_pose(det: &TagDetection, cam: &CameraModel, tag_size_m: f64) -> Option<AtdaPose> {
    // The library asserts (aborts the process) on NaN, zero or infinite numbers: none reach it.
    let finite = det
        .corners
        .iter()
        .all(|p| p.x.is_finite() && p.y.is_finite())
        && det.homography.iter().all(|v| v.is_finite());
    if cam.validate().is_err() || !(tag_size_m > 0.0 && tag_size_m.is_finite()) || !finite {
        return None;
    }
    let o = LIBRARY_PIXEL_OFFSET;
    let (corners, h_spec) = if cam.is_undistorted() {
        (det.corners, det.homography)
    } else {
        let c = det.corners.map(|p| cam.undistort_pixel(p));
        let h = homography_from_corners(&c)?;
        (c, h)
    };
    // Back to the library's pixel origin.
    let unshift = Matrix3::new(1.0, 0.0, o, 0.0, 1.0, o, 0.0, 0.0, 1.0);
    let h_lib = unshift * h_spec;
    let mut hm = Box::new(Matd3x3 {
        nrows: 3,
        ncols: 3,
        data: [0.0; 9],
    });
    for r in 0..3 {
        for c in 0..3 {
            hm.data[r * 3 + c] = h_lib[(r, c)];
        }
    }
    let mut d = sys::apriltag_detection_t {
        family: std::ptr::null_mut(),
        id: det.id as i32,
        hamming: det.hamming as i32,
        decision_margin: det.decision_margin,
        H: &mut *hm as *mut Matd3x3 as *mut sys::matd_t,
        c: [det.center.x + o, det.center.y + o],
        p: corners.map(|p| [p.x + o, p.y + o]),
    };
    let mut info = sys::apriltag_detection_info_t {
        det: &mut d,
        tagsize: tag_size_m,
        fx: cam.fx,
        fy: cam.fy,
        cx: cam.cx + o,
        cy: cam.cy + o,
    };
    let mut pose = sys::apriltag_pose_t {
        R: std::ptr::null_mut(),
        t: std::ptr::null_mut(),
    };
    // SAFETY: info and d are valid for the call; H points at our own 3x3 matd layout,
    // which the library reads and never frees. R and t are library-allocated, freed below.
    let err = unsafe { sys::estimate_tag_pose(&mut info, &mut pose) };
    let r = unsafe { take_matd(pose.R) };
    let t = unsafe { take_matd(pose.t) };
    drop(hm);
    let (r, t) = (r?, t?);
    if r.len() != 9 || t.len() != 3 || !err.is_finite() {
        return None;
    }
    let rm = Matrix3::from_row_slice(&r);
    if rm.iter().any(|v| !v.is_finite()) || t.iter().any(|v| !v.is_finite()) {
        return None;
    }
    let rot = UnitQuaternion::from_rotation_matrix(&Rotation3::from_matrix(&rm));
    Some(AtdaPose {
        pose: Pose::from_parts(Translation3::from(Vector3::new(t[0], t[1], t[2])), rot),
        error: err,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn code_image_matches_the_library() {
        let f = TagFamily::new("tag36h11").unwrap();
        assert_eq!(f.ncodes(), 587);
        assert_eq!(f.library_name(), "tag36h11");
        for id in [0, 1, 17, 586] {
            let ours = f.code_image(id).unwrap();
            let lib = f.library_code_image(id).unwrap();
            assert_eq!(ours, lib, "id {id}");
            assert_eq!(ours.total_width, 10);
            assert_eq!(ours.width_at_border, 8);
            // Black border ring at cells 1 and 8, white outer ring at 0 and 9.
            for i in 1..9 {
                assert_eq!(ours.cell(i, 1), 0);
                assert_eq!(ours.cell(1, i), 0);
                assert_eq!(ours.cell(i, 0), 255);
            }
        }
        assert!(matches!(f.code_image(587), Err(TagError::BadId { .. })));
    }

    #[test]
    fn unknown_family_is_an_error() {
        assert!(matches!(
            TagFamily::new("tag99h1"),
            Err(TagError::UnknownFamily(_))
        ));
    }

    #[test]
    fn homography_maps_the_corners() {
        let c = [
            Point2::new(100.0, 300.0),
            Point2::new(310.0, 290.0),
            Point2::new(300.0, 95.0),
            Point2::new(105.0, 110.0),
        ];
        let h = homography_from_corners(&c).unwrap();
        for (k, p) in c.iter().enumerate() {
            let [x, y] = CORNER_TAG_UNITS[k];
            let q = h * Vector3::new(x, y, 1.0);
            assert!((q.x / q.z - p.x).abs() < 1e-9 && (q.y / q.z - p.y).abs() < 1e-9);
        }
    }

    #[test]
    fn atda_refuses_numbers_that_would_abort_the_library() {
        let cam = CameraModel::paper_default();
        // A 0.2 m tag 1 m straight below the camera, projected by the pinhole model.
        let corners = CORNER_TAG_UNITS
            .map(|[x, y]| cam.project(&Vector3::new(0.1 * x, -0.1 * y, 1.0)).unwrap());
        let det = TagDetection {
            id: 0,
            hamming: 0,
            decision_margin: 50.0,
            corners,
            center: cam.project(&Vector3::new(0.0, 0.0, 1.0)).unwrap(),
            homography: homography_from_corners(&corners).unwrap(),
            footprint: None,
            pad: None,
        };
        let good = atda_pose(&det, &cam, 0.2).expect("a clean view has a pose");
        assert!((good.pose.translation.vector.z - 1.0).abs() < 1e-3);
        // Each of these made `matd_svd_tall` assert (exit 134) before the guard.
        let bad = |f: fn(&mut CameraModel)| {
            let mut c = cam;
            f(&mut c);
            c
        };
        for c in [
            bad(|c| c.fx = 0.0),
            bad(|c| c.fx = f64::NAN),
            bad(|c| c.cx = f64::NAN),
            bad(|c| c.dist[0] = f64::NAN),
            bad(|c| c.fx = -458.5),
            bad(|c| c.fy = f64::INFINITY),
        ] {
            assert!(atda_pose(&det, &c, 0.2).is_none(), "{c:?}");
        }
        assert!(atda_pose(&det, &cam, f64::NAN).is_none());
        assert!(atda_pose(&det, &cam, 0.0).is_none());
        let mut nan_corner = det.clone();
        nan_corner.corners[2].x = f64::NAN;
        assert!(atda_pose(&nan_corner, &cam, 0.2).is_none());
    }

    #[test]
    fn empty_image_gives_no_detections() {
        let mut d = Detector::new("tag36h11", &DetectorOptions::default()).unwrap();
        let img = Image::new(64, 48, crate::image::PixelFormat::Gray8);
        assert!(d.detect(&img).is_empty());
        assert!(d.detect_gray(10, 10, &[0; 5]).is_empty());
    }
}
