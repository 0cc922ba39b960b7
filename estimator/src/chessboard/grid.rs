//! Grid growth: from a seed candidate, the two grid directions with the strongest alternating-square
//! pattern, then line by line, each new corner predicted by a homography fitted to its grid
//! neighbours; holes filled from candidates, then by refinement and the checker test.

use super::candidates::{Buckets, Cand};
use super::gray::Gray;
use super::refine::corner_subpix;
use crate::zhang::homography_dlt;
use nalgebra::{Point2, Vector2};
use std::collections::HashMap;

/// Alternating-square score of a corner at `p` with grid half-steps `d1`, `d2`: the four square
/// centres around it must be (bright, dark, bright, dark) or the reverse. Signed: positive when
/// the square along +d1 +d2 is the bright one.
fn checker_signed(g: &Gray, p: Point2<f64>, d1: Vector2<f64>, d2: Vector2<f64>) -> f32 {
    let r = 0.12 * d1.norm().min(d2.norm());
    let a = g.patch_mean(p + (d1 + d2) * 0.5, r);
    let c = g.patch_mean(p - (d1 + d2) * 0.5, r);
    let b = g.patch_mean(p + (d1 - d2) * 0.5, r);
    let d = g.patch_mean(p - (d1 - d2) * 0.5, r);
    let contrast = 0.5 * ((a + c) - (b + d));
    let spread = 0.5 * ((a - c).abs() + (b - d).abs());
    if contrast >= 0.0 {
        (contrast - spread).max(0.0)
    } else {
        (contrast + spread).min(0.0)
    }
}

/// A grid under construction: grid index → image point (and the candidate it came from).
#[derive(Debug, Clone, Default)]
pub(super) struct Grid {
    /// Grid index → (image point, candidate index when it came from one).
    pub(super) pts: HashMap<(i32, i32), (Point2<f64>, Option<usize>)>,
}

impl Grid {
    /// (i min, i max, j min, j max) over the grid's points.
    pub(super) fn bounds(&self) -> (i32, i32, i32, i32) {
        let mut b = (i32::MAX, i32::MIN, i32::MAX, i32::MIN);
        for &(i, j) in self.pts.keys() {
            b.0 = b.0.min(i);
            b.1 = b.1.max(i);
            b.2 = b.2.min(j);
            b.3 = b.3.max(j);
        }
        b
    }

    /// Image point of grid (i, j), if present.
    fn get(&self, i: i32, j: i32) -> Option<Point2<f64>> {
        self.pts.get(&(i, j)).map(|v| v.0)
    }

    /// Predict the image point of grid (i, j) from grid points within `reach` (in grid steps):
    /// a homography when they span two dimensions, else linear extrapolation along a line.
    fn predict(&self, i: i32, j: i32, reach: i32) -> Option<(Point2<f64>, f64)> {
        let mut src = Vec::new();
        let mut dst = Vec::new();
        for di in -reach..=reach {
            for dj in -reach..=reach {
                if let Some(p) = self.get(i + di, j + dj) {
                    src.push(Point2::new((i + di) as f64, (j + dj) as f64));
                    dst.push(p);
                }
            }
        }
        let spacing = self.local_spacing(i, j, reach)?;
        let spans = |f: &dyn Fn(&Point2<f64>) -> f64| {
            let (mn, mx) = src
                .iter()
                .map(f)
                .fold((f64::MAX, f64::MIN), |(a, b), v| (a.min(v), b.max(v)));
            mx - mn
        };
        if src.len() >= 5 && spans(&|p| p.x) >= 1.0 && spans(&|p| p.y) >= 1.0 {
            if let Some(h) = homography_dlt(&src, &dst) {
                let q = h * nalgebra::Vector3::new(i as f64, j as f64, 1.0);
                if q.z.abs() > 1e-12 {
                    return Some((Point2::new(q.x / q.z, q.y / q.z), spacing));
                }
            }
        }
        // Linear extrapolation along the row or column.
        for (si, sj) in [(1, 0), (-1, 0), (0, 1), (0, -1)] {
            if let (Some(a), Some(b)) = (self.get(i - si, j - sj), self.get(i - 2 * si, j - 2 * sj))
            {
                return Some((a + (a - b), spacing));
            }
        }
        None
    }

    /// Typical distance between grid neighbours near (i, j).
    pub(super) fn local_spacing(&self, i: i32, j: i32, reach: i32) -> Option<f64> {
        let mut d = Vec::new();
        for di in -reach..=reach {
            for dj in -reach..=reach {
                if let Some(p) = self.get(i + di, j + dj) {
                    for (si, sj) in [(1, 0), (0, 1)] {
                        if let Some(q) = self.get(i + di + si, j + dj + sj) {
                            d.push((q - p).norm());
                        }
                    }
                }
            }
        }
        if d.is_empty() {
            return None;
        }
        d.sort_by(|a, b| a.total_cmp(b));
        Some(d[d.len() / 2])
    }

    /// Grid half-steps (d1, d2) at (i, j) from its neighbours (central differences where possible).
    fn steps(&self, i: i32, j: i32) -> Option<(Vector2<f64>, Vector2<f64>)> {
        let p = self.get(i, j)?;
        let step = |si: i32, sj: i32| -> Option<Vector2<f64>> {
            match (self.get(i + si, j + sj), self.get(i - si, j - sj)) {
                (Some(a), Some(b)) => Some((a - b) * 0.5),
                (Some(a), None) => Some(a - p),
                (None, Some(b)) => Some(p - b),
                (None, None) => None,
            }
        };
        Some((step(1, 0)?, step(0, 1)?))
    }
}

/// Grow the best grid from the candidates of one pass.
pub(super) fn grow_best(g: &Gray, cands: &[Cand], max_extent: i32, target: usize) -> Option<Grid> {
    if cands.len() < 4 {
        return None;
    }
    let cell = 16.0;
    let buckets = Buckets::new(cands, g.w, g.h, cell);
    let mut in_grid = vec![false; cands.len()];
    let mut best: Option<Grid> = None;
    let mut tried = 0;
    for seed in 0..cands.len() {
        if in_grid[seed] {
            continue;
        }
        tried += 1;
        if tried > 40 {
            break;
        }
        let Some(grid) = grow_from(g, cands, &buckets, seed, max_extent) else {
            continue;
        };
        for v in grid.pts.values() {
            if let Some(c) = v.1 {
                in_grid[c] = true;
            }
        }
        let n = grid.pts.len();
        if best.as_ref().is_none_or(|b| n > b.pts.len()) {
            best = Some(grid);
        }
        if n >= target {
            break;
        }
    }
    best
}

/// Nearest candidate (not yet used) within `radius` of `p`.
fn nearest(
    cands: &[Cand],
    buckets: &Buckets,
    used: &[bool],
    p: Point2<f64>,
    radius: f64,
    scratch: &mut Vec<usize>,
) -> Option<usize> {
    buckets.near(cands, p, radius, scratch);
    scratch
        .iter()
        .copied()
        .filter(|&i| !used[i])
        .min_by(|&a, &b| (cands[a].p - p).norm().total_cmp(&(cands[b].p - p).norm()))
}

/// Grow a grid from one seed candidate; `None` when the seed has no grid structure around it.
fn grow_from(
    g: &Gray,
    cands: &[Cand],
    buckets: &Buckets,
    seed: usize,
    max_extent: i32,
) -> Option<Grid> {
    let s = cands[seed].p;
    // The 8 nearest candidates.
    let mut scratch = Vec::new();
    let mut radius = 12.0;
    let mut neigh: Vec<usize> = Vec::new();
    while radius < (g.w.max(g.h) as f64) {
        buckets.near(cands, s, radius, &mut scratch);
        neigh = scratch.iter().copied().filter(|&i| i != seed).collect();
        if neigh.len() >= 8 {
            break;
        }
        radius *= 1.6;
    }
    neigh.sort_by(|&a, &b| (cands[a].p - s).norm().total_cmp(&(cands[b].p - s).norm()));
    neigh.truncate(8);
    // Lines through the seed: opposite neighbour pairs.
    let mut lines: Vec<(usize, usize)> = Vec::new();
    for (ka, &a) in neigh.iter().enumerate() {
        for &b in &neigh[ka + 1..] {
            let va = cands[a].p - s;
            let vb = cands[b].p - s;
            let (la, lb) = (va.norm(), vb.norm());
            if la < 3.0 || lb < 3.0 {
                continue;
            }
            let ratio = la / lb;
            let cos = va.dot(&vb) / (la * lb);
            if cos < -0.94 && (0.5..2.0).contains(&ratio) {
                lines.push((a, b));
            }
        }
    }
    // Pick the pair of lines with the strongest alternating-square pattern.
    type Line = (usize, usize);
    let mut best: Option<(f32, Line, Line)> = None;
    for (k, &l1) in lines.iter().enumerate() {
        for &l2 in &lines[k + 1..] {
            let d1 = (cands[l1.0].p - cands[l1.1].p) * 0.5;
            let d2 = (cands[l2.0].p - cands[l2.1].p) * 0.5;
            let sin = (d1.x * d2.y - d1.y * d2.x).abs() / (d1.norm() * d2.norm());
            if sin < 0.35 {
                continue;
            }
            let score = checker_signed(g, s, d1, d2).abs();
            if score > 0.0 && best.is_none_or(|b| score > b.0) {
                best = Some((score, l1, l2));
            }
        }
    }
    let (_, l1, l2) = best?;
    let mut used = vec![false; cands.len()];
    let mut grid = Grid::default();
    let put = |grid: &mut Grid, used: &mut [bool], i: i32, j: i32, c: usize| {
        grid.pts.insert((i, j), (cands[c].p, Some(c)));
        used[c] = true;
    };
    put(&mut grid, &mut used, 0, 0, seed);
    put(&mut grid, &mut used, 1, 0, l1.0);
    put(&mut grid, &mut used, -1, 0, l1.1);
    put(&mut grid, &mut used, 0, 1, l2.0);
    put(&mut grid, &mut used, 0, -1, l2.1);
    for (i, j) in [(1, 1), (1, -1), (-1, 1), (-1, -1)] {
        let p = grid.get(i, 0).unwrap_or(s) + (grid.get(0, j).unwrap_or(s) - s);
        let sp = (grid.get(i, 0).unwrap_or(s) - s)
            .norm()
            .min((grid.get(0, j).unwrap_or(s) - s).norm());
        if let Some(c) = nearest(cands, buckets, &used, p, 0.35 * sp, &mut scratch) {
            put(&mut grid, &mut used, i, j, c);
        }
    }
    // Grow line by line until no side takes a new line.
    loop {
        let (i0, i1, j0, j1) = grid.bounds();
        let mut grew = false;
        for side in 0..4 {
            let (i0, i1, j0, j1) = grid.bounds();
            let line: Vec<(i32, i32)> = match side {
                0 if i1 - i0 + 1 < max_extent => (j0..=j1).map(|j| (i1 + 1, j)).collect(),
                1 if i1 - i0 + 1 < max_extent => (j0..=j1).map(|j| (i0 - 1, j)).collect(),
                2 if j1 - j0 + 1 < max_extent => (i0..=i1).map(|i| (i, j1 + 1)).collect(),
                3 if j1 - j0 + 1 < max_extent => (i0..=i1).map(|i| (i, j0 - 1)).collect(),
                _ => continue,
            };
            let mut found = Vec::new();
            for &(i, j) in &line {
                let Some((p, sp)) = grid.predict(i, j, 2) else {
                    continue;
                };
                if let Some(c) = nearest(cands, buckets, &used, p, 0.35 * sp, &mut scratch) {
                    found.push((i, j, c));
                }
            }
            let need = ((line.len() as f64) * 0.6).ceil() as usize;
            if !found.is_empty() && found.len() >= need.max(2.min(line.len())) {
                for (i, j, c) in found {
                    put(&mut grid, &mut used, i, j, c);
                }
                grew = true;
            }
        }
        if !grew || grid.bounds() == (i0, i1, j0, j1) {
            break;
        }
    }
    // Fill holes inside the bounds from candidates near their prediction.
    let (i0, i1, j0, j1) = grid.bounds();
    for _ in 0..2 {
        for i in i0..=i1 {
            for j in j0..=j1 {
                if grid.pts.contains_key(&(i, j)) {
                    continue;
                }
                let Some((p, sp)) = grid.predict(i, j, 2) else {
                    continue;
                };
                if let Some(c) = nearest(cands, buckets, &used, p, 0.4 * sp, &mut scratch) {
                    put(&mut grid, &mut used, i, j, c);
                }
            }
        }
    }
    Some(grid)
}

/// Fill the remaining holes by refining the predicted position and testing the square pattern
/// there (corners whose response fell under the candidate threshold: glare, shadow, blur).
pub(super) fn fill_holes_by_refinement(g: &Gray, raw: &Gray, grid: &mut Grid, half_window: usize) {
    let (i0, i1, j0, j1) = grid.bounds();
    let scores: Vec<f32> = grid
        .pts
        .keys()
        .filter_map(|&(i, j)| {
            let (d1, d2) = grid.steps(i, j)?;
            Some(checker_signed(g, grid.get(i, j)?, d1, d2).abs())
        })
        .collect();
    if scores.is_empty() {
        return;
    }
    let mut s = scores.clone();
    s.sort_by(|a, b| a.total_cmp(b));
    let typical = s[s.len() / 2];
    for i in i0..=i1 {
        for j in j0..=j1 {
            if grid.pts.contains_key(&(i, j)) {
                continue;
            }
            let Some((p, sp)) = grid.predict(i, j, 2) else {
                continue;
            };
            let hw = half_window.min((0.4 * sp).floor().max(2.0) as usize);
            let Some(q) = corner_subpix(raw, p, hw, 30) else {
                continue;
            };
            if (q - p).norm() > 0.3 * sp {
                continue;
            }
            grid.pts.insert((i, j), (q, None));
            let ok = grid
                .steps(i, j)
                .map(|(d1, d2)| checker_signed(g, q, d1, d2).abs() > 0.4 * typical)
                .unwrap_or(false);
            if !ok {
                grid.pts.remove(&(i, j));
            }
        }
    }
}

/// Drop boundary lines of the grid that are not board: a line (row or column at the edge of the
/// grid's bounds) is kept only while at least half of its slots hold a corner whose four squares
/// alternate with the board's own parity. Growth can step one line past the board where the
/// outer squares meet the white margin (an L-junction row along the edge) or onto background
/// texture next to it (a striped shirt, a keyboard), which made a 9×6 board a "9×7 grid" on real
/// photographs; such a line has at most a few weak, wrongly signed corners.
pub(super) fn trim_weak_lines(g: &Gray, grid: &mut Grid) {
    loop {
        if grid.pts.len() < 9 {
            return;
        }
        // Checker score with the board's parity taken out: one sign over the whole board. On
        // real photographs the board's own edge lines score 0.25–0.7 of the median (one-sided
        // steps, vignetting) and lines past it 0 (their squares do not alternate): 0.12 between.
        let mut scored: Vec<((i32, i32), f32)> = Vec::with_capacity(grid.pts.len());
        for &(i, j) in grid.pts.keys() {
            let (Some((d1, d2)), Some(p)) = (grid.steps(i, j), grid.get(i, j)) else {
                scored.push(((i, j), 0.0));
                continue;
            };
            let parity = if (i + j).rem_euclid(2) == 0 {
                1.0
            } else {
                -1.0
            };
            scored.push(((i, j), parity * checker_signed(g, p, d1, d2)));
        }
        let sum: f32 = scored.iter().map(|s| s.1).sum();
        let sign = if sum >= 0.0 { 1.0 } else { -1.0 };
        let mut mags: Vec<f32> = scored.iter().map(|s| s.1.abs()).collect();
        mags.sort_by(|a, b| a.total_cmp(b));
        let typical = mags[mags.len() / 2];
        let good: std::collections::HashSet<(i32, i32)> = scored
            .iter()
            .filter(|s| sign * s.1 > 0.12 * typical)
            .map(|s| s.0)
            .collect();
        let (i0, i1, j0, j1) = grid.bounds();
        let (ni, nj) = (i1 - i0 + 1, j1 - j0 + 1);
        // (strength, is an i-line, its index); lines along an axis only while 3 remain.
        let mut weakest: Option<(f64, bool, i32)> = None;
        let mut consider = |along_i: bool, at: i32| {
            let (len, count) = if along_i {
                (nj, (j0..=j1).filter(|&j| good.contains(&(at, j))).count())
            } else {
                (ni, (i0..=i1).filter(|&i| good.contains(&(i, at))).count())
            };
            let strength = count as f64 / len as f64;
            if weakest.is_none_or(|w| strength < w.0) {
                weakest = Some((strength, along_i, at));
            }
        };
        if ni > 3 {
            consider(true, i0);
            consider(true, i1);
        }
        if nj > 3 {
            consider(false, j0);
            consider(false, j1);
        }
        match weakest {
            Some((strength, along_i, at)) if strength < 0.5 => {
                grid.pts
                    .retain(|&(i, j), _| if along_i { i != at } else { j != at });
            }
            _ => return,
        }
    }
}
