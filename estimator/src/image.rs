//! Owned 8-bit images in the pixel formats the pipeline reads: GREY, RGB24 and YUYV 4:2:2.
//! No codec here (the estimator does no I/O): PNG and V4L2 live in `bench`.

use thiserror::Error;

/// Pixel layout of an [`Image`].
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum PixelFormat {
    /// One byte per pixel, luma.
    Gray8,
    /// Three bytes per pixel, R G B.
    Rgb8,
    /// YUYV 4:2:2 (V4L2 `YUYV`): Y0 Cb Y1 Cr per pixel pair; width must be even.
    Yuyv,
}

impl PixelFormat {
    /// Bytes per row for `width` pixels.
    pub fn row_bytes(self, width: u32) -> usize {
        match self {
            PixelFormat::Gray8 => width as usize,
            PixelFormat::Rgb8 => 3 * width as usize,
            PixelFormat::Yuyv => 2 * width as usize,
        }
    }
}

/// Errors building an image from raw bytes.
#[derive(Debug, Error, PartialEq)]
pub enum ImageError {
    /// The byte count does not match width × height × bytes per pixel.
    #[error("image buffer has {got} bytes, {width}x{height} {format:?} needs {need}")]
    Size {
        /// Width in pixels.
        width: u32,
        /// Height in pixels.
        height: u32,
        /// Pixel format.
        format: PixelFormat,
        /// Bytes given.
        got: usize,
        /// Bytes needed.
        need: usize,
    },
    /// YUYV needs an even width.
    #[error("YUYV image width {0} is odd")]
    OddYuyvWidth(u32),
}

/// A tightly packed 8-bit image.
#[derive(Debug, Clone, PartialEq)]
pub struct Image {
    /// Width in pixels.
    pub width: u32,
    /// Height in pixels.
    pub height: u32,
    /// Pixel layout.
    pub format: PixelFormat,
    /// Row-major bytes, no padding.
    pub data: Vec<u8>,
}

/// The BT.601 luma of an RGB pixel rounded to a byte: exactly `rgb_to_ycbcr(..).0.round()`
/// (the value is in 0..=255), without the libm call `round` is on baseline x86-64.
#[inline]
pub fn rgb_luma_u8(r: u8, g: u8, b: u8) -> u8 {
    let l = rgb_to_ycbcr(r, g, b).0.clamp(0.0, 255.0);
    let t = l as u32;
    // l − t is exact (l < 2²³): half-way rounds up, as `round` does for positive values.
    (t + (l - t as f32 >= 0.5) as u32).min(255) as u8
}

/// BT.601 full-range Y'CbCr of one pixel (the paper's eq. 11).
#[inline]
pub fn rgb_to_ycbcr(r: u8, g: u8, b: u8) -> (f32, f32, f32) {
    let (r, g, b) = (r as f32, g as f32, b as f32);
    let y = 0.299 * r + 0.587 * g + 0.114 * b;
    let cb = 128.0 - 0.168_736 * r - 0.331_264 * g + 0.5 * b;
    let cr = 128.0 + 0.5 * r - 0.418_688 * g - 0.081_312 * b;
    (y, cb, cr)
}

/// BT.601 full-range Y'CbCr → RGB, clamped to bytes.
#[inline]
pub fn ycbcr_to_rgb(y: f32, cb: f32, cr: f32) -> (u8, u8, u8) {
    let r = y + 1.402 * (cr - 128.0);
    let g = y - 0.344_136 * (cb - 128.0) - 0.714_136 * (cr - 128.0);
    let b = y + 1.772 * (cb - 128.0);
    let c = |v: f32| v.round().clamp(0.0, 255.0) as u8;
    (c(r), c(g), c(b))
}

impl Image {
    /// Wrap raw bytes, checking their size against the format.
    pub fn from_raw(
        width: u32,
        height: u32,
        format: PixelFormat,
        data: Vec<u8>,
    ) -> Result<Self, ImageError> {
        if format == PixelFormat::Yuyv && width % 2 == 1 {
            return Err(ImageError::OddYuyvWidth(width));
        }
        let need = format.row_bytes(width) * height as usize;
        if data.len() != need {
            return Err(ImageError::Size {
                width,
                height,
                format,
                got: data.len(),
                need,
            });
        }
        Ok(Self {
            width,
            height,
            format,
            data,
        })
    }

    /// A black image.
    pub fn new(width: u32, height: u32, format: PixelFormat) -> Self {
        let need = format.row_bytes(width) * height as usize;
        Self {
            width,
            height,
            format,
            data: vec![0; need],
        }
    }

    /// Luma of pixel (x, y).
    #[inline]
    pub fn luma(&self, x: u32, y: u32) -> u8 {
        let i = y as usize * self.format.row_bytes(self.width);
        match self.format {
            PixelFormat::Gray8 => self.data[i + x as usize],
            PixelFormat::Rgb8 => {
                let p = i + 3 * x as usize;
                rgb_luma_u8(self.data[p], self.data[p + 1], self.data[p + 2])
            }
            PixelFormat::Yuyv => self.data[i + 2 * x as usize],
        }
    }

    /// Y'CbCr of pixel (x, y); gray images have Cb = Cr = 128.
    #[inline]
    pub fn ycbcr(&self, x: u32, y: u32) -> (f32, f32, f32) {
        let i = y as usize * self.format.row_bytes(self.width);
        match self.format {
            PixelFormat::Gray8 => (self.data[i + x as usize] as f32, 128.0, 128.0),
            PixelFormat::Rgb8 => {
                let p = i + 3 * x as usize;
                rgb_to_ycbcr(self.data[p], self.data[p + 1], self.data[p + 2])
            }
            PixelFormat::Yuyv => {
                // Chroma is shared by the pixel pair: Y0 Cb Y1 Cr.
                let pair = i + 4 * (x as usize / 2);
                let yv = self.data[i + 2 * x as usize] as f32;
                (yv, self.data[pair + 1] as f32, self.data[pair + 3] as f32)
            }
        }
    }

    /// The luma plane as a gray image (copy; a no-op conversion for gray).
    pub fn to_gray(&self) -> Image {
        if self.format == PixelFormat::Gray8 {
            return self.clone();
        }
        let mut out = Image::new(self.width, self.height, PixelFormat::Gray8);
        for y in 0..self.height {
            for x in 0..self.width {
                out.data[(y * self.width + x) as usize] = self.luma(x, y);
            }
        }
        out
    }

    /// The luma of the window [x0, x0 + w) × [y0, y0 + h) packed into `out` (resized to
    /// w × h), the values [`Self::luma`] gives: YUYV's Y bytes as they are, RGB through
    /// BT.601. The caller keeps `out` from frame to frame, so no allocation once it is grown.
    pub fn luma_window_into(&self, x0: u32, y0: u32, w: u32, h: u32, out: &mut Vec<u8>) {
        let (w, h) = (
            w.min(self.width.saturating_sub(x0)),
            h.min(self.height.saturating_sub(y0)),
        );
        out.clear();
        out.reserve(w as usize * h as usize);
        let row = self.format.row_bytes(self.width);
        for y in y0..y0 + h {
            let r = &self.data[y as usize * row..(y as usize + 1) * row];
            match self.format {
                PixelFormat::Gray8 => out.extend_from_slice(&r[x0 as usize..(x0 + w) as usize]),
                PixelFormat::Yuyv => out.extend(
                    r[2 * x0 as usize..2 * (x0 + w) as usize]
                        .iter()
                        .step_by(2)
                        .copied(),
                ),
                PixelFormat::Rgb8 => out.extend(
                    r[3 * x0 as usize..3 * (x0 + w) as usize]
                        .chunks_exact(3)
                        .map(|p| rgb_luma_u8(p[0], p[1], p[2])),
                ),
            }
        }
    }

    /// Convert to packed RGB (YUYV through BT.601, gray replicated).
    pub fn to_rgb(&self) -> Image {
        if self.format == PixelFormat::Rgb8 {
            return self.clone();
        }
        let mut out = Image::new(self.width, self.height, PixelFormat::Rgb8);
        for y in 0..self.height {
            for x in 0..self.width {
                let (l, cb, cr) = self.ycbcr(x, y);
                let (r, g, b) = ycbcr_to_rgb(l, cb, cr);
                let p = 3 * (y * self.width + x) as usize;
                out.data[p] = r;
                out.data[p + 1] = g;
                out.data[p + 2] = b;
            }
        }
        out
    }

    /// Convert RGB or gray to YUYV (chroma averaged over each pixel pair).
    pub fn to_yuyv(&self) -> Result<Image, ImageError> {
        if self.format == PixelFormat::Yuyv {
            return Ok(self.clone());
        }
        if self.width % 2 == 1 {
            return Err(ImageError::OddYuyvWidth(self.width));
        }
        let mut out = Image::new(self.width, self.height, PixelFormat::Yuyv);
        let q = |v: f32| v.round().clamp(0.0, 255.0) as u8;
        for y in 0..self.height {
            for x in (0..self.width).step_by(2) {
                let (y0, cb0, cr0) = self.ycbcr(x, y);
                let (y1, cb1, cr1) = self.ycbcr(x + 1, y);
                let p = (y as usize * self.width as usize + x as usize) * 2;
                out.data[p] = q(y0);
                out.data[p + 1] = q((cb0 + cb1) * 0.5);
                out.data[p + 2] = q(y1);
                out.data[p + 3] = q((cr0 + cr1) * 0.5);
            }
        }
        Ok(out)
    }
}

#[cfg(test)]
mod tests {
    #[test]
    fn rgb_luma_u8_rounds_as_round_does() {
        for r in (0..=255u8).step_by(3) {
            for g in (0..=255u8).step_by(3) {
                for b in 0..=255u8 {
                    let want = rgb_to_ycbcr(r, g, b).0.round().clamp(0.0, 255.0) as u8;
                    assert_eq!(rgb_luma_u8(r, g, b), want, "({r}, {g}, {b})");
                }
            }
        }
    }

    use super::*;

    #[test]
    fn ycbcr_round_trip_is_within_one_level() {
        for &(r, g, b) in &[
            (0, 0, 0),
            (255, 255, 255),
            (30, 80, 200),
            (250, 10, 10),
            (5, 200, 60),
        ] {
            let (y, cb, cr) = rgb_to_ycbcr(r, g, b);
            let (r2, g2, b2) = ycbcr_to_rgb(y, cb, cr);
            assert!((r as i32 - r2 as i32).abs() <= 1);
            assert!((g as i32 - g2 as i32).abs() <= 1);
            assert!((b as i32 - b2 as i32).abs() <= 1);
        }
    }

    #[test]
    fn yuyv_reads_the_same_chroma_as_rgb_for_flat_colour() {
        let mut rgb = Image::new(4, 2, PixelFormat::Rgb8);
        for px in rgb.data.chunks_mut(3) {
            px.copy_from_slice(&[40, 90, 210]);
        }
        let yuyv = rgb.to_yuyv().unwrap();
        let (y, cb, cr) = rgb.ycbcr(1, 1);
        let (y2, cb2, cr2) = yuyv.ycbcr(1, 1);
        assert!((y - y2).abs() <= 0.5 && (cb - cb2).abs() <= 0.5 && (cr - cr2).abs() <= 0.5);
    }

    #[test]
    fn window_luma_is_the_pixels_luma() {
        let mut rgb = Image::new(6, 4, PixelFormat::Rgb8);
        for (i, v) in rgb.data.iter_mut().enumerate() {
            *v = (i * 37 % 251) as u8;
        }
        let yuyv = rgb.to_yuyv().unwrap();
        let gray = rgb.to_gray();
        let mut out = Vec::new();
        for img in [&rgb, &yuyv, &gray] {
            img.luma_window_into(1, 1, 4, 2, &mut out);
            assert_eq!(out.len(), 8);
            for y in 0..2 {
                for x in 0..4 {
                    assert_eq!(out[(y * 4 + x) as usize], img.luma(x + 1, y + 1));
                }
            }
            // Cut to the image.
            img.luma_window_into(4, 3, 9, 9, &mut out);
            assert_eq!(out, vec![img.luma(4, 3), img.luma(5, 3)]);
        }
    }

    #[test]
    fn from_raw_checks_size() {
        assert!(Image::from_raw(3, 3, PixelFormat::Gray8, vec![0; 8]).is_err());
        assert!(Image::from_raw(3, 2, PixelFormat::Yuyv, vec![0; 12]).is_err());
        assert!(Image::from_raw(4, 2, PixelFormat::Yuyv, vec![0; 16]).is_ok());
    }
}
