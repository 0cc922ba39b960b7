//! Pattern checks and order: the squares between corners must alternate dark/bright, and the
//! complete grid is put in the documented order (see the parent module's docs).

use super::gray::Gray;
use super::BoardRejection;
use nalgebra::Point2;

/// A complete grid, `ni` along the first axis, row-major.
#[derive(Debug, Clone)]
pub(super) struct DenseGrid {
    /// Corners along the first axis.
    pub(super) ni: usize,
    /// Corners along the second axis.
    pub(super) nj: usize,
    /// Corner pixels, `ni` per row.
    pub(super) pts: Vec<Point2<f64>>,
}

impl DenseGrid {
    /// Corner (i, j).
    fn at(&self, i: usize, j: usize) -> Point2<f64> {
        self.pts[j * self.ni + i]
    }
}

/// Check that the squares alternate and return the parity of the dark squares: `true` when the
/// square between corners (i, j) and (i + 1, j + 1) is dark for i + j even.
pub(super) fn checker_parity(g: &Gray, d: &DenseGrid) -> Result<bool, BoardRejection> {
    let (ni, nj) = (d.ni, d.nj);
    let mut cell = vec![0.0f32; (ni - 1) * (nj - 1)];
    for j in 0..nj - 1 {
        for i in 0..ni - 1 {
            let (a, b, c, e) = (
                d.at(i, j),
                d.at(i + 1, j),
                d.at(i, j + 1),
                d.at(i + 1, j + 1),
            );
            let centre = Point2::from((a.coords + b.coords + c.coords + e.coords) * 0.25);
            let r = 0.12 * (b - a).norm().min((c - a).norm());
            cell[j * (ni - 1) + i] = g.patch_mean(centre, r);
        }
    }
    let (mut agree_even_dark, mut total) = (0usize, 0usize);
    for j in 0..nj - 1 {
        for i in 0..ni - 1 {
            let v = cell[j * (ni - 1) + i];
            for (di, dj) in [(1, 0), (0, 1)] {
                let (ii, jj) = (i + di, j + dj);
                if ii < ni - 1 && jj < nj - 1 {
                    let w = cell[jj * (ni - 1) + ii];
                    total += 1;
                    let even = (i + j) % 2 == 0;
                    // Even square darker than its odd neighbour ⇔ "even is dark".
                    if (v < w) == even {
                        agree_even_dark += 1;
                    }
                }
            }
        }
    }
    let frac = agree_even_dark as f64 / total.max(1) as f64;
    if frac >= 0.9 {
        Ok(true)
    } else if frac <= 0.1 {
        Ok(false)
    } else {
        Err(BoardRejection::Ambiguous(format!(
            "squares do not alternate ({:.0}% of neighbouring squares agree): corners from \
             something other than a chessboard",
            100.0 * frac.max(1.0 - frac)
        )))
    }
}

/// A grid in its final order.
pub(super) struct Ordered {
    /// Corners per row.
    cols: usize,
    /// Corner pixels, row-major.
    pts: Vec<Point2<f64>>,
    /// The square colours fixed the order uniquely.
    pub(super) unique: bool,
}

impl Ordered {
    /// Corner (col, row).
    pub(super) fn at(&self, c: usize, r: usize) -> Point2<f64> {
        self.pts[r * self.cols + c]
    }
}

/// Put the grid in the documented order (see the module docs).
pub(super) fn orient(d: &DenseGrid, cols: usize, rows: usize, even_dark: bool) -> Ordered {
    // Every grid symmetry that maps the ni × nj grid onto cols × rows: (c, r) → (i, j).
    type Map = Box<dyn Fn(usize, usize) -> (usize, usize)>;
    let (ni, nj) = (d.ni, d.nj);
    let mut maps: Vec<Map> = Vec::new();
    if (ni, nj) == (cols, rows) {
        maps.push(Box::new(|c, r| (c, r)));
        maps.push(Box::new(move |c, r| (ni - 1 - c, r)));
        maps.push(Box::new(move |c, r| (c, nj - 1 - r)));
        maps.push(Box::new(move |c, r| (ni - 1 - c, nj - 1 - r)));
    }
    if (nj, ni) == (cols, rows) {
        maps.push(Box::new(|c, r| (r, c)));
        maps.push(Box::new(move |c, r| (ni - 1 - r, c)));
        maps.push(Box::new(move |c, r| (r, nj - 1 - c)));
        maps.push(Box::new(move |c, r| (ni - 1 - r, nj - 1 - c)));
    }
    struct Cand {
        pts: Vec<Point2<f64>>,
        black_first: bool,
    }
    let mut cands: Vec<Cand> = Vec::new();
    for m in &maps {
        let pts: Vec<Point2<f64>> = (0..rows)
            .flat_map(|r| (0..cols).map(move |c| (c, r)))
            .map(|(c, r)| {
                let (i, j) = m(c, r);
                d.at(i, j)
            })
            .collect();
        let at = |c: usize, r: usize| pts[r * cols + c];
        // Right-handed in the image (u right, v down): cross(x axis, y axis) > 0.
        let ex = at(cols - 1, 0) - at(0, 0) + (at(cols - 1, rows - 1) - at(0, rows - 1));
        let ey = at(0, rows - 1) - at(0, 0) + (at(cols - 1, rows - 1) - at(cols - 1, 0));
        if ex.x * ey.y - ex.y * ey.x <= 0.0 {
            continue;
        }
        // Colour of the square between (0,0) and (1,1) in this order: its grid cell is the one
        // whose lowest corner indices are min over the mapped corners.
        let (i00, j00) = m(0, 0);
        let (i11, j11) = m(1, 1);
        let (ci, cj) = (i00.min(i11), j00.min(j11));
        let dark = ((ci + cj) % 2 == 0) == even_dark;
        cands.push(Cand {
            pts,
            black_first: dark,
        });
    }
    let n_black = cands.iter().filter(|c| c.black_first).count();
    let unique = n_black == 1;
    let mut pool: Vec<Cand> = if n_black > 0 {
        cands.into_iter().filter(|c| c.black_first).collect()
    } else {
        cands
    };
    pool.sort_by(|a, b| (a.pts[0].x + a.pts[0].y).total_cmp(&(b.pts[0].x + b.pts[0].y)));
    let pts = pool.into_iter().next().map(|c| c.pts).unwrap_or_default();
    Ordered { cols, pts, unique }
}
