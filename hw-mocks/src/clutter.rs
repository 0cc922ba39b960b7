//! A cluttered deck around the landing pad: what a real downward camera sees beyond the tag
//! board (panels, markings, dark and light patches), so the detector meets realistic frames.
//!
//! The deck is a square of `size_m` cut into cells of `cell_m`; each cell has a hashed grey
//! level and, one cell in two, an axis-aligned patch of contrasting grey inside it. The texture
//! is piecewise constant with axis-aligned edges, so [`PlanarTexture::coverage`] can answer
//! exactly and the renderer still skips supersampling inside a patch. Many patches are dark
//! quads on light cells: the AprilTag detector fits and rejects every one of them, which is what
//! makes full-frame detection on a real deck expensive.

use crate::scene::{Colour, Coverage, PlanarTexture};
use serde::{Deserialize, Serialize};

/// The cluttered deck's parameters.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct DeckClutter {
    /// Pattern seed.
    pub seed: u64,
    /// Cell edge, metres.
    pub cell_m: f64,
    /// Edge of the square deck, metres (beyond it: the renderer's background).
    pub size_m: f64,
}

impl Default for DeckClutter {
    fn default() -> Self {
        Self {
            seed: 7,
            cell_m: 0.05,
            size_m: 6.0,
        }
    }
}

/// One cell: its grey and its optional patch `[a, b) × [c, d)` in cell fractions.
struct Cell {
    base: Colour,
    patch: Option<([f64; 4], Colour)>,
}

impl DeckClutter {
    /// Whether the parameters are usable (positive, finite, a cell smaller than the deck).
    pub fn is_valid(&self) -> bool {
        self.cell_m > 0.0
            && self.cell_m.is_finite()
            && self.size_m.is_finite()
            && self.size_m > self.cell_m
    }

    /// The texture these parameters describe.
    pub fn texture(&self) -> ClutterTexture {
        ClutterTexture {
            seed: self.seed,
            inv_cell: 1.0 / self.cell_m,
            half: self.size_m / 2.0,
        }
    }
}

/// The cluttered deck as a texture (reciprocal cell size precomputed: no division per sample).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ClutterTexture {
    seed: u64,
    inv_cell: f64,
    half: f64,
}

impl ClutterTexture {
    #[inline]
    fn cell(&self, i: i64, j: i64) -> Cell {
        let h = hash(self.seed, i, j);
        let unit = |shift: u32| ((h >> shift) & 0xff) as f64 / 255.0;
        let g = 60.0 + 150.0 * unit(0) as f32;
        // A faint tint, so RGB frames are not all grey.
        let tint = |g: f32| [g, g * 0.97, g * 0.92];
        let patch = (h >> 8) & 1 == 1;
        let patch = patch.then(|| {
            let a = 0.1 + 0.3 * unit(16);
            let b = a + 0.25 + 0.3 * unit(24);
            let c = 0.1 + 0.3 * unit(32);
            let d = c + 0.25 + 0.3 * unit(40);
            let p = if g > 135.0 {
                15.0 + 50.0 * unit(48) as f32
            } else {
                190.0 + 50.0 * unit(48) as f32
            };
            ([a, b.min(0.95), c, d.min(0.95)], tint(p))
        });
        Cell {
            base: tint(g),
            patch,
        }
    }

    /// Cell index and fraction of a coordinate (monotonic in the coordinate within a cell).
    #[inline]
    fn split(&self, x: f64) -> (i64, f64) {
        // floor without the libm call (baseline x86-64 has no rounding instruction).
        let s = x * self.inv_cell;
        let t = s as i64;
        let i = t - (s < t as f64) as i64;
        (i, s - i as f64)
    }
}

impl PlanarTexture for ClutterTexture {
    #[inline]
    fn colour(&self, x: f64, y: f64) -> Option<Colour> {
        let h = self.half;
        if x.abs() > h || y.abs() > h {
            return None;
        }
        let ((i, fx), (j, fy)) = (self.split(x), self.split(y));
        let c = self.cell(i, j);
        Some(match c.patch {
            Some(([a, b, cc, d], p)) if fx >= a && fx < b && fy >= cc && fy < d => p,
            _ => c.base,
        })
    }

    fn coverage(&self, x0: f64, y0: f64, x1: f64, y1: f64) -> Coverage {
        let h = self.half;
        if x0 > h || x1 < -h || y0 > h || y1 < -h {
            return Coverage::Uniform(None);
        }
        if x0 < -h || x1 > h || y0 < -h || y1 > h {
            return Coverage::Mixed;
        }
        let ((i0, fx0), (i1, fx1)) = (self.split(x0), self.split(x1));
        let ((j0, fy0), (j1, fy1)) = (self.split(y0), self.split(y1));
        let cell_m = 1.0 / self.inv_cell;
        let edge = |vertical, at: f64, below: Colour, above: Colour| {
            if below == above {
                Coverage::Uniform(Some(below))
            } else {
                Coverage::Edge {
                    vertical,
                    at,
                    below: Some(below),
                    above: Some(above),
                }
            }
        };
        match (i1 - i0, j1 - j0) {
            (0, 0) => {
                let c = self.cell(i0, j0);
                let Some(([a, b, cc, d], p)) = c.patch else {
                    return Coverage::Uniform(Some(c.base));
                };
                let (inside_x, inside_y) = (fx0 >= a && fx1 < b, fy0 >= cc && fy1 < d);
                if inside_x && inside_y {
                    Coverage::Uniform(Some(p))
                } else if fx1 < a || fx0 >= b || fy1 < cc || fy0 >= d {
                    Coverage::Uniform(Some(c.base))
                } else if inside_y && fx0 < a && fx1 < b {
                    edge(true, (i0 as f64 + a) * cell_m, c.base, p)
                } else if inside_y && fx0 >= a && fx1 >= b {
                    edge(true, (i0 as f64 + b) * cell_m, p, c.base)
                } else if inside_x && fy0 < cc && fy1 < d {
                    edge(false, (j0 as f64 + cc) * cell_m, c.base, p)
                } else if inside_x && fy0 >= cc && fy1 >= d {
                    edge(false, (j0 as f64 + d) * cell_m, p, c.base)
                } else {
                    Coverage::Mixed
                }
            }
            (1, 0) => {
                let lo = self.cell(i0, j0).uniform_over([fx0, 1.0], [fy0, fy1]);
                let hi = self.cell(i1, j0).uniform_over([0.0, fx1], [fy0, fy1]);
                match (lo, hi) {
                    (Some(lo), Some(hi)) => edge(true, i1 as f64 * cell_m, lo, hi),
                    _ => Coverage::Mixed,
                }
            }
            (0, 1) => {
                let lo = self.cell(i0, j0).uniform_over([fx0, fx1], [fy0, 1.0]);
                let hi = self.cell(i0, j1).uniform_over([fx0, fx1], [0.0, fy1]);
                match (lo, hi) {
                    (Some(lo), Some(hi)) => edge(false, j1 as f64 * cell_m, lo, hi),
                    _ => Coverage::Mixed,
                }
            }
            _ => Coverage::Mixed,
        }
    }
}

impl Cell {
    /// The cell's colour over the closed box `[fx] × [fy]` of cell fractions, if uniform.
    #[inline]
    fn uniform_over(&self, [fx0, fx1]: [f64; 2], [fy0, fy1]: [f64; 2]) -> Option<Colour> {
        match self.patch {
            None => Some(self.base),
            Some(([a, b, cc, d], p)) => {
                if fx0 >= a && fx1 < b && fy0 >= cc && fy1 < d {
                    Some(p)
                } else if fx1 < a || fx0 >= b || fy1 < cc || fy0 >= d {
                    Some(self.base)
                } else {
                    None
                }
            }
        }
    }
}

/// A 64-bit hash of a cell (splitmix64 of the seed and both indices).
#[inline]
fn hash(seed: u64, i: i64, j: i64) -> u64 {
    let mut z = seed
        ^ (i as u64).wrapping_mul(0x9E37_79B9_7F4A_7C15)
        ^ (j as u64).wrapping_mul(0xC2B2_AE3D_27D4_EB4F);
    z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
    z ^ (z >> 31)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn coverage_agrees_with_point_samples() {
        use rand::{Rng, SeedableRng};
        let t = DeckClutter::default().texture();
        let mut rng = rand::rngs::StdRng::seed_from_u64(3);
        let (mut uniform, mut edge, mut mixed) = (0, 0, 0);
        for _ in 0..20000 {
            let (x0, y0) = (rng.gen_range(-3.2..3.2), rng.gen_range(-3.2..3.2));
            let size = 0.06 * rng.gen_range(0.0..1.0f64).powi(3);
            let (x1, y1) = (x0 + size, y0 + size * rng.gen_range(0.0..1.0));
            match crate::scene::assert_coverage_agrees(&t, x0, y0, x1, y1) {
                Coverage::Uniform(_) => uniform += 1,
                Coverage::Edge { .. } => edge += 1,
                Coverage::Mixed => mixed += 1,
            }
        }
        assert!(
            uniform > 5000 && edge > 1000 && mixed > 300,
            "{uniform} uniform, {edge} edge, {mixed} mixed"
        );
    }

    #[test]
    fn the_deck_is_cluttered_and_bounded() {
        let t = DeckClutter::default().texture();
        // Many distinct greys and patches over a 1 m square.
        let mut greys = std::collections::BTreeSet::new();
        let mut patches = 0;
        for i in 0..20 {
            for j in 0..20 {
                let c = t.cell(i, j);
                greys.insert(c.base[0] as u32);
                patches += c.patch.is_some() as usize;
            }
        }
        assert!(greys.len() > 100, "{} greys", greys.len());
        assert!((120..280).contains(&patches), "{patches} patches");
        assert_eq!(t.colour(3.01, 0.0), None);
        assert!(t.colour(2.99, -2.99).is_some());
        assert!(!DeckClutter {
            cell_m: 0.0,
            ..DeckClutter::default()
        }
        .is_valid());
    }
}
