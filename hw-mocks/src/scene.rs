//! Planar textures the renderer paints on a plane: the AprilTag board and the four-pad ToF floor.
//! Tag cells come from the family's own code table; pads are the paper's four colour discs (what its Table 1 thresholds segment).
//!
//! Coordinates are plane coordinates in metres (the plane's z = 0), x right and y down as the
//! AprilTag library prints its tags, so a level plane under a level camera maps plane (x, y)
//! to camera (x, y). Colours are linear 0..255 RGB (the simulated camera has a linear response).

use crhf_estimator::apriltag::{TagCodeImage, TagError, TagFamily};
use serde::{Deserialize, Serialize};
use thiserror::Error;

/// A linear RGB colour, each channel 0..255.
pub type Colour = [f32; 3];

/// What a texture can promise about an axis-aligned box of the plane.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Coverage {
    /// Every point of the box has this colour (`None`: every point is off the texture).
    Uniform(Option<Colour>),
    /// One axis-aligned line crosses the box and the colour is uniform on each side of it:
    /// `below` where the coordinate (x if `vertical`, else y) is `< at`, `above` where `≥ at`
    /// (`None`: off the texture). The renderer then takes the pixel's exact area fraction on
    /// each side instead of sampling it.
    Edge {
        /// The line is x = `at` (else y = `at`).
        vertical: bool,
        /// The line's coordinate, metres.
        at: f64,
        /// Colour where the coordinate is below `at`.
        below: Option<Colour>,
        /// Colour where the coordinate is at or above `at`.
        above: Option<Colour>,
    },
    /// No promise: the renderer samples the box point by point.
    Mixed,
}

/// Something painted on a plane, evaluated at plane coordinates (metres).
///
/// `None` means "not part of the textured area": the renderer shows its background colour
/// there, as it does where a ray misses the plane. The renderer supersamples, so textures need
/// no area-aware (filtered) evaluation: a point sample is all that is asked.
pub trait PlanarTexture {
    /// Colour at plane point (x, y) in metres, or `None` off the textured area.
    fn colour(&self, x: f64, y: f64) -> Option<Colour>;

    /// Optional speed-up: if `colour` is the same over the whole closed box
    /// [x0, x1] × [y0, y1] (or on each side of one axis-aligned line across it), say so, and
    /// the renderer skips supersampling a pixel whose footprint lies in it. The default
    /// (`Mixed`) is always correct, only slower (~10× for a 4×4-supersampled frame). Must
    /// agree exactly with `colour`.
    fn coverage(&self, _x0: f64, _y0: f64, _x1: f64, _y1: f64) -> Coverage {
        Coverage::Mixed
    }
}

impl<T: PlanarTexture + ?Sized> PlanarTexture for &T {
    #[inline]
    fn colour(&self, x: f64, y: f64) -> Option<Colour> {
        (**self).colour(x, y)
    }
    #[inline]
    fn coverage(&self, x0: f64, y0: f64, x1: f64, y1: f64) -> Coverage {
        (**self).coverage(x0, y0, x1, y1)
    }
}

impl<T: PlanarTexture + ?Sized> PlanarTexture for Box<T> {
    #[inline]
    fn colour(&self, x: f64, y: f64) -> Option<Colour> {
        (**self).colour(x, y)
    }
    #[inline]
    fn coverage(&self, x0: f64, y0: f64, x1: f64, y1: f64) -> Coverage {
        (**self).coverage(x0, y0, x1, y1)
    }
}

impl<T: PlanarTexture + ?Sized> PlanarTexture for std::sync::Arc<T> {
    #[inline]
    fn colour(&self, x: f64, y: f64) -> Option<Colour> {
        (**self).colour(x, y)
    }
    #[inline]
    fn coverage(&self, x0: f64, y0: f64, x1: f64, y1: f64) -> Coverage {
        (**self).coverage(x0, y0, x1, y1)
    }
}

/// Errors building a scene texture.
#[derive(Debug, Error, PartialEq)]
pub enum SceneError {
    /// The tag family or id was refused by the AprilTag library.
    #[error("tag: {0}")]
    Tag(#[from] TagError),
    /// A size or radius is not a positive finite number.
    #[error("scene field {field} = {value} must be positive and finite")]
    NotPositive {
        /// Field at fault.
        field: &'static str,
        /// Offending value.
        value: f64,
    },
    /// The board is smaller than the tag's printed image.
    #[error("board_size_m = {board} is smaller than the tag image ({image} m incl. quiet zone)")]
    BoardTooSmall {
        /// Board edge, metres.
        board: f64,
        /// Tag image edge incl. the white quiet zone, metres.
        image: f64,
    },
    /// A colour name is not one of the pad colours.
    #[error("unknown pad colour {0:?} (known: blue, green, yellow, red, white, black, gray)")]
    UnknownColour(String),
    /// A pad tag's printed image leaves the board or overlaps another tag's.
    #[error("tag id {id}'s image (incl. quiet zone) at ({x_m}, {y_m}) m {why}")]
    PadTagPlace {
        /// The pad tag's id.
        id: u32,
        /// Its centre's x on the board (m).
        x_m: f64,
        /// Its centre's y on the board (m).
        y_m: f64,
        /// What is wrong with the place.
        why: String,
    },
}

/// A tag printed on a [`TagBoard`] — the main one at the centre, or a pad tag
/// (crhf_estimator::pad::PadTag) — its code image centred at (`cx`, `cy`) of the board, all in
/// the same orientation.
#[derive(Debug, Clone, PartialEq)]
struct PrintedTag {
    code: TagCodeImage,
    cell_m: f64,
    half_image_m: f64,
    cx: f64,
    cy: f64,
}

impl PrintedTag {
    /// `code` printed with a black border of edge `size_m`, centred at (`cx`, `cy`).
    fn new(code: TagCodeImage, size_m: f64, cx: f64, cy: f64) -> Self {
        let cell_m = size_m / code.width_at_border as f64;
        Self {
            half_image_m: cell_m * code.total_width as f64 / 2.0,
            cell_m,
            code,
            cx,
            cy,
        }
    }

    /// Cell index along one axis of a coordinate `offset` from its centre, inside the image.
    #[inline]
    fn index(&self, offset: f64) -> usize {
        (((offset + self.half_image_m) / self.cell_m) as usize).min(self.code.total_width - 1)
    }

    #[inline]
    fn cell_colour(&self, col: usize, row: usize, colours: &TagBoardColours) -> Colour {
        if self.code.cell(col, row) >= 128 {
            colours.white
        } else {
            colours.black
        }
    }

    /// Whether board point (x, y) lies on its code image.
    #[inline]
    fn contains(&self, x: f64, y: f64) -> bool {
        (x - self.cx).abs() < self.half_image_m && (y - self.cy).abs() < self.half_image_m
    }

    /// Cell (col, row) under board point (x, y), which must lie on the image.
    #[inline]
    fn cell(&self, x: f64, y: f64) -> (usize, usize) {
        (self.index(x - self.cx), self.index(y - self.cy))
    }

    #[inline]
    fn colour(&self, x: f64, y: f64, colours: &TagBoardColours) -> Colour {
        let (c, r) = self.cell(x, y);
        self.cell_colour(c, r, colours)
    }

    /// What the box [x0, x1] × [y0, y1] sees of it: `None` when the box misses the image.
    fn coverage(
        &self,
        x0: f64,
        y0: f64,
        x1: f64,
        y1: f64,
        colours: &TagBoardColours,
    ) -> Option<Coverage> {
        let h = self.half_image_m;
        let (l, r, t, b) = (self.cx - h, self.cx + h, self.cy - h, self.cy + h);
        if x1 <= l || x0 >= r || y1 <= t || y0 >= b {
            return None;
        }
        if x0 <= l || x1 >= r || y0 <= t || y1 >= b {
            return Some(Coverage::Mixed);
        }
        let (a, z) = (self.cell(x0, y0), self.cell(x1, y1));
        Some(if a == z {
            Coverage::Uniform(Some(self.colour(x0, y0, colours)))
        } else {
            Coverage::Mixed
        })
    }
}

/// Colours of a [`TagBoard`].
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct TagBoardColours {
    /// The tag's black cells.
    pub black: Colour,
    /// The tag's white cells and quiet zone.
    pub white: Colour,
    /// The board around the tag image (light gray).
    pub board: Colour,
}

impl Default for TagBoardColours {
    fn default() -> Self {
        Self {
            black: [0.0; 3],
            white: [255.0; 3],
            board: [150.0; 3],
        }
    }
}

/// An AprilTag printed at the centre of a light-gray square board.
///
/// Cell edge = `tag_size_m / width_at_border`, so the black border square's edge is the tag
/// size (docs/conventions.md). The tag centre is at the plane origin; cell (col, row) of the code image
/// covers x ∈ [(col − tw/2)·cell, (col − tw/2 + 1)·cell], y likewise with row, tw = total width
/// in cells. The code image carries its own white quiet zone (tag36h11: one cell).
#[derive(Debug, Clone, PartialEq)]
pub struct TagBoard {
    /// The main tag, at the board's centre.
    main: PrintedTag,
    tag_size_m: f64,
    half_board_m: f64,
    colours: TagBoardColours,
    /// What lies around the board (`None`: nothing, the renderer's background).
    deck: Option<crate::clutter::ClutterTexture>,
    /// The pad's other tags printed on the board.
    extra: Vec<PrintedTag>,
}

impl TagBoard {
    /// Tag `id` of `family`, black-border edge `tag_size_m`, on a square board of `board_size_m`.
    pub fn new(
        family: &TagFamily,
        id: u32,
        tag_size_m: f64,
        board_size_m: f64,
        colours: TagBoardColours,
    ) -> Result<Self, SceneError> {
        let code = family.code_image(id)?;
        Self::from_code_image(code, tag_size_m, board_size_m, colours)
    }

    /// The same from a family name (e.g. `tag36h11`).
    pub fn from_family_name(
        family: &str,
        id: u32,
        tag_size_m: f64,
        board_size_m: f64,
        colours: TagBoardColours,
    ) -> Result<Self, SceneError> {
        Self::new(
            &TagFamily::new(family)?,
            id,
            tag_size_m,
            board_size_m,
            colours,
        )
    }

    /// Build from an already extracted code image.
    pub fn from_code_image(
        code: TagCodeImage,
        tag_size_m: f64,
        board_size_m: f64,
        colours: TagBoardColours,
    ) -> Result<Self, SceneError> {
        positive("tag_size_m", tag_size_m)?;
        positive("board_size_m", board_size_m)?;
        let main = PrintedTag::new(code, tag_size_m, 0.0, 0.0);
        let image_m = 2.0 * main.half_image_m;
        if board_size_m < image_m {
            return Err(SceneError::BoardTooSmall {
                board: board_size_m,
                image: image_m,
            });
        }
        Ok(Self {
            main,
            tag_size_m,
            half_board_m: board_size_m / 2.0,
            colours,
            deck: None,
            extra: Vec::new(),
        })
    }

    /// The same board with the pad's other tags of `family` printed on it, each centred at
    /// its (`x_m`, `y_m`): refused where an image (quiet zone included) leaves the board or
    /// overlaps another tag's.
    pub fn with_extra(
        mut self,
        family: &TagFamily,
        extra: &[crhf_estimator::pad::PadTag],
    ) -> Result<Self, SceneError> {
        for e in extra {
            positive("extra.size_m", e.size_m)?;
            let printed = PrintedTag::new(family.code_image(e.id)?, e.size_m, e.x_m, e.y_m);
            let half = printed.half_image_m;
            let place = |why: String| SceneError::PadTagPlace {
                id: e.id,
                x_m: e.x_m,
                y_m: e.y_m,
                why,
            };
            if !(e.x_m.is_finite() && e.y_m.is_finite()) {
                return Err(place("is not a place".into()));
            }
            if e.x_m.abs() + half > self.half_board_m || e.y_m.abs() + half > self.half_board_m {
                return Err(place(format!(
                    "leaves the {} m board",
                    2.0 * self.half_board_m
                )));
            }
            let clash = |cx: f64, cy: f64, h: f64| {
                (e.x_m - cx).abs() < half + h && (e.y_m - cy).abs() < half + h
            };
            if clash(0.0, 0.0, self.main.half_image_m) {
                return Err(place("overlaps the main tag's".into()));
            }
            if let Some(o) = self
                .extra
                .iter()
                .find(|o| clash(o.cx, o.cy, o.half_image_m))
            {
                return Err(place(format!(
                    "overlaps the tag's at ({}, {}) m",
                    o.cx, o.cy
                )));
            }
            self.extra.push(printed);
        }
        Ok(self)
    }

    /// The same board lying on a cluttered deck (`None`: on nothing).
    pub fn with_deck(
        mut self,
        deck: Option<crate::clutter::DeckClutter>,
    ) -> Result<Self, SceneError> {
        if let Some(d) = &deck {
            if !d.is_valid() {
                return Err(SceneError::NotPositive {
                    field: "deck.cell_m / deck.size_m",
                    value: d.cell_m,
                });
            }
        }
        self.deck = deck.map(|d| d.texture());
        Ok(self)
    }

    /// Edge of the black border square, metres.
    pub fn tag_size_m(&self) -> f64 {
        self.tag_size_m
    }

    /// Edge of one code cell, metres.
    pub fn cell_m(&self) -> f64 {
        self.main.cell_m
    }

    /// The tag's four outer corners in plane coordinates, in the detector's order:
    /// (−s/2, +s/2), (+s/2, +s/2), (+s/2, −s/2), (−s/2, −s/2).
    pub fn corners(&self) -> [[f64; 2]; 4] {
        let h = self.tag_size_m / 2.0;
        crhf_estimator::apriltag::CORNER_TAG_UNITS.map(|[x, y]| [x * h, y * h])
    }
}

impl PlanarTexture for TagBoard {
    #[inline]
    fn colour(&self, x: f64, y: f64) -> Option<Colour> {
        if x.abs() > self.half_board_m || y.abs() > self.half_board_m {
            return self.deck.as_ref().and_then(|d| d.colour(x, y));
        }
        if let Some(e) = self.extra.iter().find(|e| e.contains(x, y)) {
            return Some(e.colour(x, y, &self.colours));
        }
        if x.abs() >= self.main.half_image_m || y.abs() >= self.main.half_image_m {
            return Some(self.colours.board);
        }
        let (col, row) = (self.cell_index(x), self.cell_index(y));
        Some(self.cell_colour(col, row))
    }

    fn coverage(&self, x0: f64, y0: f64, x1: f64, y1: f64) -> Coverage {
        let (hb, hi) = (self.half_board_m, self.main.half_image_m);
        if x0 > hb || x1 < -hb || y0 > hb || y1 < -hb {
            return match &self.deck {
                Some(d) => d.coverage(x0, y0, x1, y1),
                None => Coverage::Uniform(None),
            };
        }
        if x0 < -hb || x1 > hb || y0 < -hb || y1 > hb {
            return Coverage::Mixed;
        }
        if let Some(c) = self
            .extra
            .iter()
            .find_map(|e| e.coverage(x0, y0, x1, y1, &self.colours))
        {
            return c;
        }
        if x0 >= hi || x1 <= -hi || y0 >= hi || y1 <= -hi {
            return Coverage::Uniform(Some(self.colours.board));
        }
        if x0 <= -hi || x1 >= hi || y0 <= -hi || y1 >= hi {
            return Coverage::Mixed;
        }
        // Inside the code image: one cell? (The index is monotonic in x, so equal indices at
        // both ends mean one index over the whole interval.) Two neighbouring cells: one edge.
        let (c0, c1) = (self.cell_index(x0), self.cell_index(x1));
        let (r0, r1) = (self.cell_index(y0), self.cell_index(y1));
        let edge = |vertical, k: usize, below: Colour, above: Colour| {
            if below == above {
                Coverage::Uniform(Some(below))
            } else {
                Coverage::Edge {
                    vertical,
                    at: k as f64 * self.main.cell_m - hi,
                    below: Some(below),
                    above: Some(above),
                }
            }
        };
        if r0 == r1 && c0 == c1 {
            Coverage::Uniform(Some(self.cell_colour(c0, r0)))
        } else if r0 == r1 && c1 == c0 + 1 {
            edge(true, c1, self.cell_colour(c0, r0), self.cell_colour(c1, r0))
        } else if c0 == c1 && r1 == r0 + 1 {
            edge(
                false,
                r1,
                self.cell_colour(c0, r0),
                self.cell_colour(c0, r1),
            )
        } else {
            Coverage::Mixed
        }
    }
}

impl TagBoard {
    /// Cell index along one axis of a coordinate inside the code image.
    #[inline]
    fn cell_index(&self, x: f64) -> usize {
        self.main.index(x)
    }

    #[inline]
    fn cell_colour(&self, col: usize, row: usize) -> Colour {
        self.main.cell_colour(col, row, &self.colours)
    }
}

/// Test support: check what `t.coverage` says of a box against `t.colour` on a 13 × 13 grid of
/// its points (an edge's own line excepted), and return it.
#[cfg(test)]
pub(crate) fn assert_coverage_agrees<T: PlanarTexture>(
    t: &T,
    x0: f64,
    y0: f64,
    x1: f64,
    y1: f64,
) -> Coverage {
    let c = t.coverage(x0, y0, x1, y1);
    for k in 0..=12 {
        for l in 0..=12 {
            let x = x0 + (x1 - x0) * k as f64 / 12.0;
            let y = y0 + (y1 - y0) * l as f64 / 12.0;
            let want = match c {
                Coverage::Uniform(c) => c,
                Coverage::Edge {
                    vertical,
                    at,
                    below,
                    above,
                } => {
                    let q = if vertical { x } else { y };
                    if (q - at).abs() < 1e-9 {
                        continue;
                    }
                    if q < at {
                        below
                    } else {
                        above
                    }
                }
                Coverage::Mixed => return c,
            };
            assert_eq!(
                t.colour(x, y),
                want,
                "{c:?} at ({x}, {y}) in [{x0}, {x1}]×[{y0}, {y1}]"
            );
        }
    }
    c
}

/// One coloured calibration disc on the floor.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Pad {
    /// Disc centre in plane coordinates, metres.
    pub centre_m: [f64; 2],
    /// Disc radius, metres.
    pub radius_m: f64,
    /// Disc colour.
    pub colour: Colour,
}

/// Four (or any number of) pure-colour discs on a flat gray floor, for ToF calibration.
#[derive(Debug, Clone, PartialEq)]
pub struct PadFloor {
    pads: Vec<Pad>,
    floor: Colour,
    half_extent_m: Option<f64>,
}

/// The default floor colour (mid gray).
pub const FLOOR_GRAY: Colour = [128.0; 3];

/// The pad colours of the run files: blue (0,0,255), green (0,200,0), yellow (255,255,0),
/// red (255,0,0), plus white, black and gray.
pub fn named_colour(name: &str) -> Result<Colour, SceneError> {
    Ok(match name.to_ascii_lowercase().as_str() {
        "blue" => [0.0, 0.0, 255.0],
        "green" => [0.0, 200.0, 0.0],
        "yellow" => [255.0, 255.0, 0.0],
        "red" => [255.0, 0.0, 0.0],
        "white" => [255.0; 3],
        "black" => [0.0; 3],
        "gray" | "grey" => FLOOR_GRAY,
        _ => return Err(SceneError::UnknownColour(name.to_string())),
    })
}

impl PadFloor {
    /// Discs on a floor of colour `floor`; `half_extent_m` bounds the floor (a square of
    /// edge 2·half_extent), `None` = unbounded.
    pub fn new(
        pads: Vec<Pad>,
        floor: Colour,
        half_extent_m: Option<f64>,
    ) -> Result<Self, SceneError> {
        for p in &pads {
            positive("pad radius_m", p.radius_m)?;
            if !(p.centre_m[0].is_finite() && p.centre_m[1].is_finite()) {
                return Err(SceneError::NotPositive {
                    field: "pad centre_m",
                    value: f64::NAN,
                });
            }
        }
        if let Some(h) = half_extent_m {
            positive("floor half_extent_m", h)?;
        }
        Ok(Self {
            pads,
            floor,
            half_extent_m,
        })
    }

    /// The pads.
    pub fn pads(&self) -> &[Pad] {
        &self.pads
    }
}

impl PlanarTexture for PadFloor {
    #[inline]
    fn colour(&self, x: f64, y: f64) -> Option<Colour> {
        if let Some(h) = self.half_extent_m {
            if x.abs() > h || y.abs() > h {
                return None;
            }
        }
        for p in &self.pads {
            let (dx, dy) = (x - p.centre_m[0], y - p.centre_m[1]);
            if dx * dx + dy * dy <= p.radius_m * p.radius_m {
                return Some(p.colour);
            }
        }
        Some(self.floor)
    }

    fn coverage(&self, x0: f64, y0: f64, x1: f64, y1: f64) -> Coverage {
        if let Some(h) = self.half_extent_m {
            if x0 > h || x1 < -h || y0 > h || y1 < -h {
                return Coverage::Uniform(None);
            }
            if x0 < -h || x1 > h || y0 < -h || y1 > h {
                return Coverage::Mixed;
            }
        }
        for p in &self.pads {
            let [cx, cy] = p.centre_m;
            // Nearest and farthest box points from the disc centre.
            let nx = cx.clamp(x0, x1) - cx;
            let ny = cy.clamp(y0, y1) - cy;
            let fx = (x0 - cx).abs().max((x1 - cx).abs());
            let fy = (y0 - cy).abs().max((y1 - cy).abs());
            let r2 = p.radius_m * p.radius_m;
            // Margins of 1e-12 m² keep rounding on the safe (sampling) side.
            if fx * fx + fy * fy < r2 - 1e-12 {
                // Whole box inside this disc; earlier discs do not touch it (checked below).
                return Coverage::Uniform(Some(p.colour));
            }
            if nx * nx + ny * ny <= r2 + 1e-12 {
                return Coverage::Mixed;
            }
        }
        Coverage::Uniform(Some(self.floor))
    }
}

/// One uniform colour everywhere (a test texture and a plain floor).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Uniform(pub Colour);

impl PlanarTexture for Uniform {
    #[inline]
    fn colour(&self, _x: f64, _y: f64) -> Option<Colour> {
        Some(self.0)
    }
    fn coverage(&self, _x0: f64, _y0: f64, _x1: f64, _y1: f64) -> Coverage {
        Coverage::Uniform(Some(self.0))
    }
}

fn positive(field: &'static str, value: f64) -> Result<(), SceneError> {
    if value > 0.0 && value.is_finite() {
        Ok(())
    } else {
        Err(SceneError::NotPositive { field, value })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_pad_tag_off_the_board_or_over_another_is_refused() {
        use crhf_estimator::pad::PadTag;
        let fam = TagFamily::new("tag36h11").unwrap();
        let b = || TagBoard::from_family_name("tag36h11", 3, 0.2, 0.6, Default::default()).unwrap();
        let at = |id, x_m, y_m| PadTag {
            id,
            size_m: 0.08,
            x_m,
            y_m,
        };
        let why = |e: SceneError| match e {
            SceneError::PadTagPlace { why, .. } => why,
            e => panic!("{e}"),
        };
        // 0.25 + 0.05 (half the image incl. quiet zone) leaves the 0.3 m half-board.
        assert!(why(b().with_extra(&fam, &[at(5, 0.26, 0.0)]).unwrap_err()).contains("leaves"));
        assert!(why(b().with_extra(&fam, &[at(5, 0.15, 0.0)]).unwrap_err()).contains("main"));
        let two = [at(5, 0.22, 0.0), at(6, 0.22, 0.09)];
        assert!(why(b().with_extra(&fam, &two).unwrap_err()).contains("(0.22, 0)"));
        let ok = b()
            .with_extra(&fam, &[at(5, 0.22, 0.0), at(6, 0.22, 0.2)])
            .unwrap();
        // A point on tag 5's image is its colour, not the board's.
        assert_ne!(ok.colour(0.22, 0.0), Some(TagBoardColours::default().board));
        assert_eq!(
            b().colour(0.22, 0.0),
            Some(TagBoardColours::default().board)
        );
    }

    fn board() -> TagBoard {
        TagBoard::from_family_name("tag36h11", 3, 0.2, 0.6, TagBoardColours::default()).unwrap()
    }

    #[test]
    fn tag_cells_follow_the_code_image() {
        let b = board();
        let code = TagFamily::new("tag36h11").unwrap().code_image(3).unwrap();
        let cell = 0.2 / 8.0;
        let c = TagBoardColours::default();
        for row in 0..10 {
            for col in 0..10 {
                // Sample the centre of each cell: x = (col − 5 + 0.5)·cell.
                let x = (col as f64 - 5.0 + 0.5) * cell;
                let y = (row as f64 - 5.0 + 0.5) * cell;
                let want = if code.cell(col, row) == 255 {
                    c.white
                } else {
                    c.black
                };
                assert_eq!(b.colour(x, y), Some(want), "cell ({col}, {row})");
            }
        }
        // The black border square's outer edge sits at ±s/2: just inside is black, just
        // outside (quiet zone) is white.
        assert_eq!(b.colour(0.0999, 0.0), Some(c.black));
        assert_eq!(b.colour(0.1001, 0.0), Some(c.white));
        assert_eq!(b.colour(0.0, -0.1001), Some(c.white));
        // Beyond the quiet zone: board; beyond the board: nothing.
        assert_eq!(b.colour(0.2, 0.0), Some(c.board));
        assert_eq!(b.colour(0.31, 0.0), None);
        assert_eq!(b.corners()[0], [-0.1, 0.1]);
    }

    #[test]
    fn bad_sizes_are_refused() {
        assert!(matches!(
            TagBoard::from_family_name("tag36h11", 0, -0.2, 0.6, TagBoardColours::default()),
            Err(SceneError::NotPositive {
                field: "tag_size_m",
                ..
            })
        ));
        assert!(matches!(
            TagBoard::from_family_name("tag36h11", 0, 0.2, 0.2, TagBoardColours::default()),
            Err(SceneError::BoardTooSmall { .. })
        ));
        assert!(matches!(
            TagBoard::from_family_name("tag36h11", 9999, 0.2, 0.6, TagBoardColours::default()),
            Err(SceneError::Tag(_))
        ));
        assert!(named_colour("mauve").is_err());
    }

    /// Every `Uniform` or `Edge` answer must agree with point samples over its box; returns
    /// how many boxes were edges.
    fn check_coverage<T: PlanarTexture>(t: &T, seed: u64, scale: f64) -> usize {
        use rand::{Rng, SeedableRng};
        let mut rng = rand::rngs::StdRng::seed_from_u64(seed);
        let (mut uniform, mut edges) = (0, 0);
        for _ in 0..4000 {
            let (x0, y0) = (rng.gen_range(-0.4..0.4), rng.gen_range(-0.4..0.4));
            let size = scale * rng.gen_range(0.0..1.0f64).powi(3);
            let (x1, y1) = (
                x0 + size * rng.gen_range(0.0..1.0),
                y0 + size * rng.gen_range(0.0..1.0),
            );
            match assert_coverage_agrees(t, x0, y0, x1, y1) {
                Coverage::Uniform(_) => uniform += 1,
                Coverage::Edge { .. } => edges += 1,
                Coverage::Mixed => {}
            }
        }
        assert!(uniform > 1000, "coverage almost never uniform ({uniform})");
        edges
    }

    #[test]
    fn coverage_agrees_with_point_samples() {
        assert!(check_coverage(&board(), 1, 0.05) > 20);
        let on_deck = board()
            .with_deck(Some(crate::clutter::DeckClutter::default()))
            .unwrap();
        assert!(check_coverage(&on_deck, 3, 0.05) > 100);
        assert!(on_deck.colour(0.31, 0.0).is_some());
        // A board carrying two more tags: their cells agree too.
        let fam = TagFamily::new("tag36h11").unwrap();
        let at = |id, x_m, y_m| crhf_estimator::pad::PadTag {
            id,
            size_m: 0.08,
            x_m,
            y_m,
        };
        let pad = board()
            .with_extra(&fam, &[at(5, 0.22, 0.0), at(6, -0.05, 0.22)])
            .unwrap();
        check_coverage(&pad, 4, 0.05);
        let pads = PadFloor::new(
            crate::range_model::paper_rig()
                .iter()
                .zip(["blue", "green", "yellow", "red"])
                .map(|(m, c)| Pad {
                    centre_m: [m.pos[0], m.pos[1]],
                    radius_m: 0.03,
                    colour: named_colour(c).unwrap(),
                })
                .collect(),
            FLOOR_GRAY,
            Some(0.35),
        )
        .unwrap();
        check_coverage(&pads, 2, 0.05);
        // A box across one cell boundary is an edge there (cells 0.025 m, the code image
        // ±0.125 m: boundaries at k·0.025); across two boundaries it is mixed.
        let b = board();
        let (x, y) = (0..9)
            .flat_map(|k| (0..10).map(move |r| (k as f64 * 0.025 - 0.1, r as f64 * 0.025 - 0.1125)))
            .find(|&(x, y)| b.colour(x - 0.004, y) != b.colour(x + 0.004, y))
            .expect("two neighbouring cells of different colour");
        assert_eq!(
            b.coverage(x - 0.004, y, x + 0.004, y + 0.001),
            Coverage::Edge {
                vertical: true,
                at: x,
                below: b.colour(x - 0.004, y),
                above: b.colour(x + 0.004, y),
            }
        );
        assert_eq!(
            b.coverage(x - 0.004, y - 0.02, x + 0.004, y + 0.02),
            Coverage::Mixed
        );
        assert_eq!(
            b.coverage(x - 0.03, y, x + 0.004, y + 0.001),
            Coverage::Mixed
        );
        assert_eq!(b.coverage(0.4, 0.0, 0.5, 0.1), Coverage::Uniform(None));
        assert_eq!(
            b.coverage(0.2, 0.0, 0.25, 0.1),
            Coverage::Uniform(Some(TagBoardColours::default().board))
        );
    }

    #[test]
    fn pads_are_discs_on_the_floor() {
        let blue = named_colour("blue").unwrap();
        let f = PadFloor::new(
            vec![Pad {
                centre_m: [0.1, -0.1],
                radius_m: 0.03,
                colour: blue,
            }],
            FLOOR_GRAY,
            Some(1.0),
        )
        .unwrap();
        assert_eq!(f.colour(0.1, -0.1), Some(blue));
        assert_eq!(f.colour(0.1 + 0.0299, -0.1), Some(blue));
        assert_eq!(f.colour(0.1 + 0.0212, -0.1 + 0.0212), Some(blue));
        assert_eq!(f.colour(0.1 + 0.0213, -0.1 + 0.0213), Some(FLOOR_GRAY));
        assert_eq!(f.colour(1.1, 0.0), None);
    }
}
