//! The simulated sensor's linear stages: the per-pixel illumination (gain × vignetting × gradient)
//! and the Gaussian blur.

use super::{LinearImage, RenderOptions};
use crhf_estimator::CameraModel;

/// Per-pixel gain × vignetting × gradient, or `None` when it is uniform.
pub(super) fn illumination_map(c: &CameraModel, o: &RenderOptions) -> Option<Vec<f32>> {
    if o.vignetting == 0.0 && o.gradient == [0.0, 0.0] {
        return None;
    }
    let (w, h) = (c.width as f64, c.height as f64);
    let far_u = c.cx.abs().max((w - 1.0 - c.cx).abs());
    let far_v = c.cy.abs().max((h - 1.0 - c.cy).abs());
    let r2_corner = (far_u * far_u + far_v * far_v).max(1.0);
    let mut map = Vec::with_capacity(c.width as usize * c.height as usize);
    for v in 0..c.height {
        for u in 0..c.width {
            let (du, dv) = (u as f64 - c.cx, v as f64 - c.cy);
            let vig = 1.0 - o.vignetting * (du * du + dv * dv) / r2_corner;
            let grad = 1.0 + o.gradient[0] * du / w + o.gradient[1] * dv / h;
            map.push((o.gain * vig * grad).max(0.0) as f32);
        }
    }
    Some(map)
}

/// Separable Gaussian blur, kernel radius ⌈3σ⌉, edges clamped (replicated), sampled kernel
/// normalised to 1 (as OpenCV's `GaussianBlur`).
pub(super) fn gaussian_blur(img: &mut LinearImage, sigma_px: f64) {
    if sigma_px <= 0.0 || img.data.is_empty() {
        return;
    }
    let rad = (3.0 * sigma_px).ceil() as usize;
    let mut k: Vec<f32> = (0..=2 * rad)
        .map(|i| {
            let d = i as f64 - rad as f64;
            (-d * d / (2.0 * sigma_px * sigma_px)).exp() as f32
        })
        .collect();
    let sum: f32 = k.iter().sum();
    k.iter_mut().for_each(|v| *v /= sum);
    let (w, h, ch) = (img.width as usize, img.height as usize, img.channels);
    let rw = w * ch;
    // Horizontal: each row padded by replication, then one axpy per tap over the whole row.
    let mut pad = vec![0f32; (w + 2 * rad) * ch];
    let mut acc = vec![0f32; rw];
    for row in img.data.chunks_mut(rw) {
        for x in 0..w + 2 * rad {
            let src = x.saturating_sub(rad).min(w - 1);
            pad[x * ch..(x + 1) * ch].copy_from_slice(&row[src * ch..(src + 1) * ch]);
        }
        acc.iter_mut().for_each(|v| *v = 0.0);
        for (i, kv) in k.iter().enumerate() {
            for (a, p) in acc.iter_mut().zip(&pad[i * ch..i * ch + rw]) {
                *a += kv * p;
            }
        }
        row.copy_from_slice(&acc);
    }
    // Vertical: one axpy per tap over whole rows (rows clamped at the edges).
    let src = img.data.clone();
    for y in 0..h {
        acc.iter_mut().for_each(|v| *v = 0.0);
        for (i, kv) in k.iter().enumerate() {
            let yy = (y + i).saturating_sub(rad).min(h - 1);
            for (a, p) in acc.iter_mut().zip(&src[yy * rw..(yy + 1) * rw]) {
                *a += kv * p;
            }
        }
        img.data[y * rw..(y + 1) * rw].copy_from_slice(&acc);
    }
}
