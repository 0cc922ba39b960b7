//! `/camera/annotations` for one frame: the tag's corners and id, and each ToF sensor's touch
//! point in pixels, coloured as the sensor's pad. No paper equations: corners are the detection's
//! (live) or the estimated pose's corners projected (eq. 1–5, through `CameraModel::project`) when
//! only a run directory is at hand; touch points come from the calibration's distance → pixel
//! table (eq. 36–39's inputs) or, without one, the beam's end projected.

use crhf_estimator::tof::TofTable;
use crhf_estimator::{CameraModel, Pose};
use foxglove::messages::{
    points_annotation, CircleAnnotation, Color, ImageAnnotations, Point2, PointsAnnotation,
    TextAnnotation,
};
use nalgebra::{Point3, Vector3};

use super::channels::stamp;

/// A sensor's touch point for one frame.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct TouchPoint {
    /// Sensor number, 1-based.
    pub sensor: u8,
    /// Pixel (u, v).
    pub px: (f64, f64),
}

/// RGB of a pad colour name (blue, green, yellow, red; anything else grey).
pub fn colour(name: Option<&str>) -> Color {
    let (r, g, b) = match name {
        Some("blue") => (0.2, 0.4, 1.0),
        Some("green") => (0.1, 0.8, 0.2),
        Some("yellow") => (1.0, 0.85, 0.0),
        Some("red") => (1.0, 0.15, 0.1),
        _ => (0.7, 0.7, 0.7),
    };
    Color { r, g, b, a: 1.0 }
}

/// The tag's corners (conventions.md order) projected from `pose`; `None` if any is behind the camera.
pub fn projected_corners(cam: &CameraModel, pose: &Pose, size_m: f64) -> Option<[(f64, f64); 4]> {
    let h = size_m / 2.0;
    let tag = [(-h, h), (h, h), (h, -h), (-h, -h)];
    let mut out = [(0.0, 0.0); 4];
    for (o, (x, y)) in out.iter_mut().zip(tag) {
        let p = pose * Point3::new(x, y, 0.0);
        let px = cam.project(&p.coords)?;
        *o = (px.x, px.y);
    }
    Some(out)
}

/// The touch point of a sensor at `d_m`: the table's pixel within its domain, else the beam's end
/// (`position + d · dir`) projected.
pub fn touch_pixel(
    cam: &CameraModel,
    table: Option<&TofTable>,
    position: Vector3<f64>,
    direction: Vector3<f64>,
    d_m: f64,
) -> Option<(f64, f64)> {
    if let Some(t) = table {
        let (lo, hi) = t.domain();
        if d_m >= lo && d_m <= hi {
            return Some(t.pixel_at(d_m));
        }
    }
    let p = cam.project(&(position + direction * d_m))?;
    Some((p.x, p.y))
}

/// The annotations of one frame at `t_s`: the tag outline and `tag <id>` label when `corners`
/// are known, a dot and `ToF n` label per touch point (`colours[n-1]` its pad colour).
pub fn annotations(
    t_s: f64,
    tag_id: Option<u32>,
    corners: Option<[(f64, f64); 4]>,
    touch: &[TouchPoint],
    colours: &[Option<String>],
) -> ImageAnnotations {
    let ts = Some(stamp(t_s));
    let mut a = ImageAnnotations::default();
    let tag_colour = Color {
        r: 0.0,
        g: 1.0,
        b: 1.0,
        a: 1.0,
    };
    if let Some(c) = corners {
        a.points.push(PointsAnnotation {
            timestamp: ts,
            r#type: points_annotation::Type::LineLoop as i32,
            points: c.iter().map(|&(x, y)| Point2 { x, y }).collect(),
            outline_color: Some(tag_colour),
            thickness: 2.0,
            ..Default::default()
        });
        // Corner 0 marked, so the tag's orientation is visible.
        a.circles.push(CircleAnnotation {
            timestamp: ts,
            position: Some(Point2 {
                x: c[0].0,
                y: c[0].1,
            }),
            diameter: 6.0,
            thickness: 2.0,
            outline_color: Some(tag_colour),
            ..Default::default()
        });
        if let Some(id) = tag_id {
            let (x, y) = c.iter().fold((0.0, 0.0), |s, p| (s.0 + p.0, s.1 + p.1));
            a.texts.push(TextAnnotation {
                timestamp: ts,
                position: Some(Point2 {
                    x: x / 4.0,
                    y: y / 4.0,
                }),
                text: format!("tag {id}"),
                font_size: 14.0,
                text_color: Some(tag_colour),
                ..Default::default()
            });
        }
    }
    for tp in touch {
        let col = colour(
            colours
                .get(tp.sensor as usize - 1)
                .and_then(|c| c.as_deref()),
        );
        let pos = Point2 {
            x: tp.px.0,
            y: tp.px.1,
        };
        a.circles.push(CircleAnnotation {
            timestamp: ts,
            position: Some(pos),
            diameter: 8.0,
            thickness: 2.0,
            fill_color: Some(col),
            outline_color: Some(col),
            ..Default::default()
        });
        a.texts.push(TextAnnotation {
            timestamp: ts,
            position: Some(Point2 {
                x: pos.x + 6.0,
                y: pos.y - 6.0,
            }),
            text: format!("ToF {}", tp.sensor),
            font_size: 12.0,
            text_color: Some(col),
            ..Default::default()
        });
    }
    a
}
