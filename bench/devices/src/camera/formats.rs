//! V4L2 buffer → [`Image`] conversions: GREY and YUYV copied row by row without the driver's row
//! padding (YUYV stays Y'CbCr, docs/conventions.md), MJPG decoded when the `v4l2` feature brings a JPEG decoder.

use crhf_estimator::image::{Image, PixelFormat};
use serde::{Deserialize, Serialize};
use std::fmt;
use std::str::FromStr;

/// The capture formats the bench accepts.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "UPPERCASE")]
pub enum CameraFormat {
    /// 8-bit luma (`GREY`).
    Grey,
    /// YUYV 4:2:2 (`YUYV`).
    Yuyv,
    /// Motion JPEG (`MJPG`).
    Mjpg,
}

impl CameraFormat {
    /// The V4L2 FourCC.
    pub fn fourcc(self) -> [u8; 4] {
        match self {
            CameraFormat::Grey => *b"GREY",
            CameraFormat::Yuyv => *b"YUYV",
            CameraFormat::Mjpg => *b"MJPG",
        }
    }

    /// The format of a V4L2 FourCC, if it is one the bench converts.
    pub fn from_fourcc(c: [u8; 4]) -> Option<Self> {
        [CameraFormat::Grey, CameraFormat::Yuyv, CameraFormat::Mjpg]
            .into_iter()
            .find(|f| f.fourcc() == c)
    }
}

impl fmt::Display for CameraFormat {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(std::str::from_utf8(&self.fourcc()).unwrap_or("????"))
    }
}

impl FromStr for CameraFormat {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, String> {
        match s.to_ascii_uppercase().as_str() {
            "GREY" | "GRAY" => Ok(CameraFormat::Grey),
            "YUYV" => Ok(CameraFormat::Yuyv),
            "MJPG" | "MJPEG" => Ok(CameraFormat::Mjpg),
            other => Err(format!("camera format {other:?} is not GREY, YUYV or MJPG")),
        }
    }
}

/// Why a buffer could not become an image.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum FormatError {
    /// The buffer is shorter than the negotiated size needs.
    #[error("{format} buffer of {got} bytes is too short for {width}x{height} (stride {stride}): need {need}")]
    Short {
        /// Format.
        format: CameraFormat,
        /// Width (px).
        width: u32,
        /// Height (px).
        height: u32,
        /// Bytes per row as the driver reports it.
        stride: usize,
        /// Bytes needed.
        need: usize,
        /// Bytes given.
        got: usize,
    },
    /// The stride is smaller than one row of pixels, or YUYV has an odd width.
    #[error("bad geometry: {0}")]
    Geometry(String),
    /// MJPG could not be decoded (or no decoder is built in).
    #[error("MJPG: {0}")]
    Jpeg(String),
}

/// Convert one driver buffer of `format` at `width`×`height`, `stride` bytes per row
/// (0 = tightly packed), into an image.
pub fn convert(
    format: CameraFormat,
    width: u32,
    height: u32,
    stride: usize,
    buf: &[u8],
) -> Result<Image, FormatError> {
    let (pf, row) = match format {
        CameraFormat::Grey => (PixelFormat::Gray8, width as usize),
        CameraFormat::Yuyv => {
            if !width.is_multiple_of(2) {
                return Err(FormatError::Geometry(format!("YUYV width {width} is odd")));
            }
            (PixelFormat::Yuyv, 2 * width as usize)
        }
        CameraFormat::Mjpg => return decode_mjpg(width, height, buf),
    };
    let stride = if stride == 0 { row } else { stride };
    if stride < row {
        return Err(FormatError::Geometry(format!(
            "stride {stride} < {row} bytes per row"
        )));
    }
    let h = height as usize;
    let need = if h == 0 { 0 } else { stride * (h - 1) + row };
    if buf.len() < need {
        return Err(FormatError::Short {
            format,
            width,
            height,
            stride,
            need,
            got: buf.len(),
        });
    }
    let mut data = Vec::with_capacity(row * h);
    for y in 0..h {
        data.extend_from_slice(&buf[y * stride..y * stride + row]);
    }
    Ok(Image {
        width,
        height,
        format: pf,
        data,
    })
}

#[cfg(feature = "v4l2")]
fn decode_mjpg(width: u32, height: u32, buf: &[u8]) -> Result<Image, FormatError> {
    let img = image::load_from_memory_with_format(buf, image::ImageFormat::Jpeg)
        .map_err(|e| FormatError::Jpeg(e.to_string()))?
        .to_rgb8();
    if (img.width(), img.height()) != (width, height) {
        return Err(FormatError::Jpeg(format!(
            "decoded {}x{}, negotiated {width}x{height}",
            img.width(),
            img.height()
        )));
    }
    Ok(Image {
        width,
        height,
        format: PixelFormat::Rgb8,
        data: img.into_raw(),
    })
}

#[cfg(not(feature = "v4l2"))]
fn decode_mjpg(_width: u32, _height: u32, _buf: &[u8]) -> Result<Image, FormatError> {
    Err(FormatError::Jpeg(
        "no JPEG decoder in this build (build crhf-devices with --features v4l2)".into(),
    ))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn grey_rows_lose_the_driver_padding() {
        // 3×2 image, stride 4: the fourth byte of each row is padding.
        let buf = [1, 2, 3, 99, 4, 5, 6, 99];
        let img = convert(CameraFormat::Grey, 3, 2, 4, &buf).unwrap();
        assert_eq!(img.format, PixelFormat::Gray8);
        assert_eq!(img.data, vec![1, 2, 3, 4, 5, 6]);
        // The last row may end without padding.
        let img = convert(CameraFormat::Grey, 3, 2, 4, &buf[..7]).unwrap();
        assert_eq!(img.data, vec![1, 2, 3, 4, 5, 6]);
    }

    #[test]
    fn yuyv_stays_ycbcr_and_its_luma_is_the_y_bytes() {
        // Two pixels per 4 bytes: Y0 Cb Y1 Cr. 2×2 image, packed.
        let buf = [10, 128, 20, 128, 30, 100, 40, 160];
        let img = convert(CameraFormat::Yuyv, 2, 2, 0, &buf).unwrap();
        assert_eq!(img.format, PixelFormat::Yuyv);
        assert_eq!(img.data, buf.to_vec());
        assert_eq!(
            [
                img.luma(0, 0),
                img.luma(1, 0),
                img.luma(0, 1),
                img.luma(1, 1)
            ],
            [10, 20, 30, 40]
        );
        let (y, cb, cr) = img.ycbcr(1, 1);
        assert_eq!((y, cb, cr), (40.0, 100.0, 160.0));
    }

    #[test]
    fn bad_buffers_are_errors_not_panics() {
        assert!(matches!(
            convert(CameraFormat::Grey, 4, 4, 4, &[0; 15]),
            Err(FormatError::Short {
                need: 16,
                got: 15,
                ..
            })
        ));
        assert!(matches!(
            convert(CameraFormat::Grey, 4, 4, 3, &[0; 64]),
            Err(FormatError::Geometry(_))
        ));
        assert!(matches!(
            convert(CameraFormat::Yuyv, 3, 2, 0, &[0; 64]),
            Err(FormatError::Geometry(_))
        ));
        assert!(convert(CameraFormat::Mjpg, 4, 4, 0, &[0xFF, 0xD8, 0x00]).is_err());
    }

    #[test]
    fn formats_parse_by_fourcc() {
        for f in [CameraFormat::Grey, CameraFormat::Yuyv, CameraFormat::Mjpg] {
            assert_eq!(f.to_string().parse::<CameraFormat>().unwrap(), f);
        }
        assert!("RGB3".parse::<CameraFormat>().is_err());
    }
}
