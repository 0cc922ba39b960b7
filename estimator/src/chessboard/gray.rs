//! The float gray image the detector works on: clamped access, bilinear samples, Gaussian blur,
//! 2×2 downsampling.

use crate::image::Image;
use nalgebra::Point2;

/// A float gray image with clamped access.
#[derive(Debug, Clone)]
pub(super) struct Gray {
    /// Width, px.
    pub(super) w: usize,
    /// Height, px.
    pub(super) h: usize,
    /// Values, row-major.
    pub(super) d: Vec<f32>,
}

impl Gray {
    /// The image's luma as floats.
    pub(super) fn from_image(img: &Image) -> Self {
        let g = img.to_gray();
        Self {
            w: g.width as usize,
            h: g.height as usize,
            d: g.data.iter().map(|&v| v as f32).collect(),
        }
    }

    /// Value at (x, y), coordinates clamped to the image.
    #[inline]
    pub(super) fn at(&self, x: isize, y: isize) -> f32 {
        let x = x.clamp(0, self.w as isize - 1) as usize;
        let y = y.clamp(0, self.h as isize - 1) as usize;
        self.d[y * self.w + x]
    }

    /// Bilinear sample at (x, y) in pixel-centre coordinates, clamped at the border.
    #[inline]
    pub(super) fn bilinear(&self, x: f64, y: f64) -> f32 {
        let x0 = x.floor();
        let y0 = y.floor();
        let fx = (x - x0) as f32;
        let fy = (y - y0) as f32;
        let (xi, yi) = (x0 as isize, y0 as isize);
        let a = self.at(xi, yi);
        let b = self.at(xi + 1, yi);
        let c = self.at(xi, yi + 1);
        let d = self.at(xi + 1, yi + 1);
        (a * (1.0 - fx) + b * fx) * (1.0 - fy) + (c * (1.0 - fx) + d * fx) * fy
    }

    /// Separable Gaussian blur (kernel radius 3σ).
    pub(super) fn blur(&self, sigma: f64) -> Self {
        let r = (3.0 * sigma).ceil().max(1.0) as isize;
        let k: Vec<f32> = (-r..=r)
            .map(|i| (-(i * i) as f64 / (2.0 * sigma * sigma)).exp() as f32)
            .collect();
        let ks: f32 = k.iter().sum();
        let k: Vec<f32> = k.iter().map(|v| v / ks).collect();
        let mut tmp = vec![0.0f32; self.d.len()];
        for y in 0..self.h {
            for x in 0..self.w {
                let mut s = 0.0;
                for (i, kv) in k.iter().enumerate() {
                    s += kv * self.at(x as isize + i as isize - r, y as isize);
                }
                tmp[y * self.w + x] = s;
            }
        }
        let t = Gray {
            w: self.w,
            h: self.h,
            d: tmp,
        };
        let mut out = vec![0.0f32; self.d.len()];
        for y in 0..self.h {
            for x in 0..self.w {
                let mut s = 0.0;
                for (i, kv) in k.iter().enumerate() {
                    s += kv * t.at(x as isize, y as isize + i as isize - r);
                }
                out[y * self.w + x] = s;
            }
        }
        Gray {
            w: self.w,
            h: self.h,
            d: out,
        }
    }

    /// 2×2 box downsampling: half-image pixel (i, j) is centred on full-image (2i + ½, 2j + ½).
    pub(super) fn half(&self) -> Self {
        let (w, h) = (self.w / 2, self.h / 2);
        let mut d = vec![0.0f32; w * h];
        for y in 0..h {
            for x in 0..w {
                let (xs, ys) = (2 * x as isize, 2 * y as isize);
                d[y * w + x] = 0.25
                    * (self.at(xs, ys)
                        + self.at(xs + 1, ys)
                        + self.at(xs, ys + 1)
                        + self.at(xs + 1, ys + 1));
            }
        }
        Gray { w, h, d }
    }

    /// Mean of a small cross of bilinear samples around (x, y), `r` px apart.
    pub(super) fn patch_mean(&self, p: Point2<f64>, r: f64) -> f32 {
        let mut s = self.bilinear(p.x, p.y);
        for (dx, dy) in [(r, 0.0), (-r, 0.0), (0.0, r), (0.0, -r)] {
            s += self.bilinear(p.x + dx, p.y + dy);
        }
        s / 5.0
    }
}
