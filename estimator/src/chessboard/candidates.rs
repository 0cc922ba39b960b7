//! X-corner candidates: the ChESS response on a 16-sample ring, non-maximum suppression with a
//! parabolic sub-pixel peak, and a uniform-grid index to find candidates near a point.

use super::gray::Gray;
use nalgebra::Point2;

/// A ring of 16 integer offsets at radius ≈ `r` (the ChESS sampling pattern).
fn ring(r: f64) -> [(isize, isize); 16] {
    let mut out = [(0, 0); 16];
    for (k, o) in out.iter_mut().enumerate() {
        let t = k as f64 * std::f64::consts::TAU / 16.0;
        *o = (
            (r * t.cos()).round() as isize,
            (r * t.sin()).round() as isize,
        );
    }
    out
}

/// ChESS X-corner response (Bennett & Lasenby 2014) for every pixel at least `r + 1` from the
/// border (0 elsewhere): sum response − diff response − 16 × |ring mean − local mean|.
pub(super) fn chess_response(g: &Gray, r: usize) -> Vec<f32> {
    let ringo = ring(r as f64);
    let (w, h) = (g.w, g.h);
    let mut out = vec![0.0f32; w * h];
    let m = r + 1;
    if w <= 2 * m || h <= 2 * m {
        return out;
    }
    let offs: Vec<isize> = ringo.iter().map(|(dx, dy)| dy * w as isize + dx).collect();
    for y in m..h - m {
        for x in m..w - m {
            let c = (y * w + x) as isize;
            let mut s = [0.0f32; 16];
            for k in 0..16 {
                s[k] = g.d[(c + offs[k]) as usize];
            }
            let mut sr = 0.0;
            for n in 0..4 {
                sr += ((s[n] + s[n + 8]) - (s[n + 4] + s[n + 12])).abs();
            }
            let mut dr = 0.0;
            for n in 0..8 {
                dr += (s[n] - s[n + 8]).abs();
            }
            let ring_mean: f32 = s.iter().sum::<f32>() / 16.0;
            let cu = c as usize;
            let local = (g.d[cu] + g.d[cu - 1] + g.d[cu + 1] + g.d[cu - w] + g.d[cu + w]) / 5.0;
            out[cu] = sr - dr - 16.0 * (ring_mean - local).abs();
        }
    }
    out
}

/// An X-corner candidate.
#[derive(Debug, Clone, Copy)]
pub(super) struct Cand {
    /// Sub-pixel position.
    pub(super) p: Point2<f64>,
    /// ChESS response.
    resp: f32,
}

/// Local maxima of the response in a (2·nms + 1)² window above a threshold, with a parabolic
/// sub-pixel peak.
pub(super) fn candidates(resp: &[f32], w: usize, h: usize, nms: usize) -> Vec<Cand> {
    let max = resp.iter().copied().fold(0.0f32, f32::max);
    let thr = (0.05 * max).max(20.0);
    let mut out = Vec::new();
    let n = nms as isize;
    for y in 1..h.saturating_sub(1) {
        for x in 1..w.saturating_sub(1) {
            let v = resp[y * w + x];
            if v < thr {
                continue;
            }
            let mut is_max = true;
            'win: for dy in -n..=n {
                for dx in -n..=n {
                    if dx == 0 && dy == 0 {
                        continue;
                    }
                    let (xx, yy) = (x as isize + dx, y as isize + dy);
                    if xx < 0 || yy < 0 || xx >= w as isize || yy >= h as isize {
                        continue;
                    }
                    let o = resp[yy as usize * w + xx as usize];
                    // Ties go to the first pixel in raster order.
                    if o > v || (o == v && (dy < 0 || (dy == 0 && dx < 0))) {
                        is_max = false;
                        break 'win;
                    }
                }
            }
            if !is_max {
                continue;
            }
            let at = |dx: isize, dy: isize| {
                resp[(y as isize + dy) as usize * w + (x as isize + dx) as usize] as f64
            };
            let sub = |l: f64, c: f64, r: f64| {
                let d = l - 2.0 * c + r;
                if d < 0.0 {
                    (0.5 * (l - r) / d).clamp(-0.5, 0.5)
                } else {
                    0.0
                }
            };
            let ox = sub(at(-1, 0), v as f64, at(1, 0));
            let oy = sub(at(0, -1), v as f64, at(0, 1));
            out.push(Cand {
                p: Point2::new(x as f64 + ox, y as f64 + oy),
                resp: v,
            });
        }
    }
    out.sort_by(|a, b| b.resp.total_cmp(&a.resp));
    out.truncate(4000);
    out
}

/// Uniform-grid spatial index over candidate positions.
pub(super) struct Buckets {
    cell: f64,
    nx: usize,
    ny: usize,
    cells: Vec<Vec<usize>>,
}

impl Buckets {
    /// Index `c` in cells of `cell` px over a `w × h` image.
    pub(super) fn new(c: &[Cand], w: usize, h: usize, cell: f64) -> Self {
        let nx = (w as f64 / cell).ceil().max(1.0) as usize;
        let ny = (h as f64 / cell).ceil().max(1.0) as usize;
        let mut cells = vec![Vec::new(); nx * ny];
        for (i, k) in c.iter().enumerate() {
            let (bx, by) = Self::bin(cell, nx, ny, k.p);
            cells[by * nx + bx].push(i);
        }
        Self {
            cell,
            nx,
            ny,
            cells,
        }
    }

    fn bin(cell: f64, nx: usize, ny: usize, p: Point2<f64>) -> (usize, usize) {
        let bx = (p.x / cell).floor().clamp(0.0, nx as f64 - 1.0) as usize;
        let by = (p.y / cell).floor().clamp(0.0, ny as f64 - 1.0) as usize;
        (bx, by)
    }

    /// Candidates within `radius` of `p`.
    pub(super) fn near(&self, c: &[Cand], p: Point2<f64>, radius: f64, out: &mut Vec<usize>) {
        out.clear();
        let r = (radius / self.cell).ceil() as isize;
        let (bx, by) = Self::bin(self.cell, self.nx, self.ny, p);
        for yy in (by as isize - r).max(0)..=(by as isize + r).min(self.ny as isize - 1) {
            for xx in (bx as isize - r).max(0)..=(bx as isize + r).min(self.nx as isize - 1) {
                for &i in &self.cells[yy as usize * self.nx + xx as usize] {
                    if (c[i].p - p).norm() <= radius {
                        out.push(i);
                    }
                }
            }
        }
    }
}
