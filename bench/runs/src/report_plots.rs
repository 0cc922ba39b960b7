//! The figures of `crhf report` (README.md): per-axis estimates vs truth, absolute errors vs time
//! and XY/XZ/YZ/3-D trajectories as PNG (plotters), plus a one-page `index.html`.
//! Invalid rows are gaps; `plane_only` rows are drawn on z, roll and pitch only.

use crate::report::truth_at;
use crate::rundir::{PoseRow, TruthRow};
use crhf_estimator::pose::{euler_error, euler_rpy};
use plotters::coord::Shift;
use plotters::prelude::*;
use std::f64::consts::TAU;
use std::path::{Path, PathBuf};

/// File name of the estimate-vs-truth figure.
pub const ESTIMATES_PNG: &str = "estimates.png";
/// File name of the absolute-error figure.
pub const ERRORS_PNG: &str = "errors.png";
/// File name of the trajectories figure.
pub const TRAJECTORIES_PNG: &str = "trajectories.png";
/// File name of the HTML summary.
pub const INDEX_HTML: &str = "index.html";
/// Pixel size of the two per-axis time figures.
pub const TIME_FIG_SIZE: (u32, u32) = (1800, 1000);
/// Pixel size of the trajectories figure.
pub const TRAJ_FIG_SIZE: (u32, u32) = (1600, 1400);

/// Axis names and units, in the order of [`Series::v`].
const AXES: [(&str, &str); 6] = [
    ("x", "mm"),
    ("y", "mm"),
    ("z", "mm"),
    ("roll", "°"),
    ("pitch", "°"),
    ("yaw", "°"),
];

/// One drawable series: sample times and per-axis values (x, y, z mm; roll, pitch, yaw °).
#[derive(Debug, Clone, PartialEq)]
pub struct Series {
    /// Method name (`truth` for the reference).
    pub name: String,
    /// Sample times, s, increasing.
    pub t: Vec<f64>,
    /// Per-sample values; `None` is a gap (invalid row or an axis the row does not claim).
    pub v: Vec<[Option<f64>; 6]>,
}

/// Everything the figures draw, derived from poses and truth.
#[derive(Debug, Clone, PartialEq)]
pub struct PlotData {
    /// Truth, angles unwrapped to be continuous.
    pub truth: Series,
    /// Estimates per method (paper order: crhf, atda, fused, others).
    pub estimates: Vec<Series>,
    /// Signed errors (estimate − truth) per method, same order and units as `estimates`.
    pub errors: Vec<Series>,
}

/// `a` shifted by whole turns to lie within π of `r`.
fn unwrap_near(a: f64, r: f64) -> f64 {
    a + TAU * ((r - a) / TAU).round()
}

/// Paper order of methods.
fn method_order(m: &str) -> u8 {
    match m {
        "crhf" => 0,
        "atda" => 1,
        "fused" => 2,
        _ => 3,
    }
}

/// Build the plotted series; poses are matched to truth with [`truth_at`] as the table is.
pub fn plot_data(poses: &[PoseRow], truth: &[TruthRow]) -> PlotData {
    // Truth, angles unwrapped sample to sample.
    let mut tr = Series {
        name: "truth".into(),
        t: Vec::with_capacity(truth.len()),
        v: Vec::with_capacity(truth.len()),
    };
    let mut prev: Option<[f64; 3]> = None;
    for r in truth {
        let t = r.pose.translation.vector * 1000.0;
        let mut e = euler_rpy(&r.pose.rotation);
        if let Some(p) = prev {
            for k in 0..3 {
                e[k] = unwrap_near(e[k], p[k]);
            }
        }
        prev = Some(e);
        tr.t.push(r.t_s);
        tr.v.push([
            Some(t.x),
            Some(t.y),
            Some(t.z),
            Some(e[0].to_degrees()),
            Some(e[1].to_degrees()),
            Some(e[2].to_degrees()),
        ]);
    }
    // Unwrapped truth angle (rad) nearest to time `t`, as the reference turn for estimates.
    let truth_ref = |t: f64| -> Option<[f64; 3]> {
        if tr.t.is_empty() {
            return None;
        }
        let i = tr.t.partition_point(|&s| s < t).min(tr.t.len() - 1);
        let j = if i > 0 && (tr.t[i - 1] - t).abs() < (tr.t[i] - t).abs() {
            i - 1
        } else {
            i
        };
        let v = tr.v[j];
        Some([3, 4, 5].map(|k| v[k].unwrap_or(0.0).to_radians()))
    };

    let mut methods: Vec<&str> = poses.iter().map(|r| r.method.as_str()).collect();
    methods.sort_by_key(|m| (method_order(m), *m));
    methods.dedup();
    let mut estimates = Vec::new();
    let mut errors = Vec::new();
    for m in methods {
        let mut rows: Vec<&PoseRow> = poses.iter().filter(|r| r.method == m).collect();
        rows.sort_by(|a, b| a.t_s.total_cmp(&b.t_s));
        let mut est = Series {
            name: m.to_string(),
            t: Vec::with_capacity(rows.len()),
            v: Vec::with_capacity(rows.len()),
        };
        let mut err = est.clone();
        for r in rows {
            let mut ev = [None; 6];
            let mut rv = [None; 6];
            if let (Some(p), true) = (r.pose, r.valid) {
                let plane_only = r.mode.as_deref() == Some("plane_only");
                let claimed = |k: usize| !plane_only || (2..=4).contains(&k);
                let tm = p.translation.vector * 1000.0;
                let raw = euler_rpy(&p.rotation);
                let truth_pose = truth_at(truth, r.t_s);
                let angles: [f64; 3] = match (truth_pose, truth_ref(r.t_s)) {
                    // Truth's (unwrapped) angle plus the wrapped error: the same turn as truth.
                    (Some(t), Some(u)) => {
                        let e = euler_error(&p.rotation, &t.rotation);
                        let b = euler_rpy(&t.rotation);
                        [0, 1, 2].map(|k| unwrap_near(b[k], u[k]) + e[k])
                    }
                    _ => raw,
                };
                for k in 0..6 {
                    if !claimed(k) {
                        continue;
                    }
                    ev[k] = Some(if k < 3 {
                        tm[k]
                    } else {
                        angles[k - 3].to_degrees()
                    });
                }
                if let Some(t) = truth_pose {
                    let dt = (p.translation.vector - t.translation.vector) * 1000.0;
                    let dr = euler_error(&p.rotation, &t.rotation);
                    for k in 0..6 {
                        if claimed(k) {
                            // Signed (estimate − truth), so a bias shows.
                            rv[k] = Some(if k < 3 { dt[k] } else { dr[k - 3].to_degrees() });
                        }
                    }
                }
            }
            est.t.push(r.t_s);
            est.v.push(ev);
            err.t.push(r.t_s);
            err.v.push(rv);
        }
        estimates.push(est);
        errors.push(err);
    }
    PlotData {
        truth: tr,
        estimates,
        errors,
    }
}

/// Runs of consecutive samples where `f` gives a value: the pieces of a gappy line.
fn segments<P>(n: usize, f: impl Fn(usize) -> Option<P>) -> Vec<Vec<P>> {
    let mut out = Vec::new();
    let mut cur = Vec::new();
    for i in 0..n {
        match f(i) {
            Some(p) => cur.push(p),
            None if !cur.is_empty() => out.push(std::mem::take(&mut cur)),
            None => {}
        }
    }
    if !cur.is_empty() {
        out.push(cur);
    }
    out
}

/// Colour and stroke width of a series.
/// One pixel wide: plotters draws wider strokes as polygons whose joins spike far out of the
/// panel on steep, jagged error series.
fn style_of(name: &str, k: usize) -> ShapeStyle {
    match name {
        "truth" => BLACK.stroke_width(1),
        "crhf" => RGBColor(31, 119, 180).stroke_width(1),
        "atda" => RGBColor(214, 39, 40).stroke_width(1),
        "fused" => RGBColor(44, 160, 44).stroke_width(1),
        _ => Palette99::pick(k).stroke_width(1),
    }
}

/// `lo..hi` padded by 5 %, never empty.
fn padded(lo: f64, hi: f64) -> std::ops::Range<f64> {
    if !lo.is_finite() || !hi.is_finite() {
        return 0.0..1.0;
    }
    let span = hi - lo;
    let pad = if span > 1e-9 {
        0.05 * span
    } else {
        0.5 * lo.abs().max(1.0)
    };
    (lo - pad)..(hi + pad)
}

/// Range over every value of every line.
pub(crate) fn range_of<'a>(vals: impl Iterator<Item = &'a f64>) -> std::ops::Range<f64> {
    let (lo, hi) = vals.fold((f64::INFINITY, f64::NEG_INFINITY), |(a, b), &v| {
        (a.min(v), b.max(v))
    });
    padded(lo, hi)
}

/// A named, styled line made of gap-separated pieces (a one-point piece is drawn as a dot).
pub(crate) struct Line<P> {
    pub(crate) name: String,
    pub(crate) style: ShapeStyle,
    pub(crate) pieces: Vec<Vec<P>>,
}

pub(crate) type Area<'a> = DrawingArea<BitMapBackend<'a>, Shift>;

/// One 2-D panel: every line over shared axes, a legend in the corner.
pub(crate) fn panel(
    area: &Area<'_>,
    title: &str,
    xdesc: &str,
    ydesc: &str,
    x: std::ops::Range<f64>,
    lines: &[Line<(f64, f64)>],
) -> anyhow::Result<()> {
    let y = range_of(
        lines
            .iter()
            .flat_map(|l| l.pieces.iter().flatten().map(|p| &p.1)),
    );
    // Head room above the data for the legend, so it covers no line.
    let y = y.start..(y.end + (0.08 + 0.07 * lines.len() as f64) * (y.end - y.start));
    let mut chart = ChartBuilder::on(area)
        .caption(title, ("sans-serif", 20))
        .margin(10)
        .x_label_area_size(36)
        .y_label_area_size(60)
        .build_cartesian_2d(x, y)?;
    chart
        .configure_mesh()
        .x_desc(xdesc)
        .y_desc(ydesc)
        .light_line_style(BLACK.mix(0.05))
        .draw()?;
    for l in lines {
        let style = l.style;
        chart
            .draw_series(std::iter::empty::<PathElement<(f64, f64)>>())?
            .label(l.name.as_str())
            .legend(move |(x, y)| PathElement::new(vec![(x, y), (x + 20, y)], style));
        for p in &l.pieces {
            if p.len() == 1 {
                chart.draw_series(std::iter::once(Circle::new(p[0], 2, style.filled())))?;
            } else {
                chart.draw_series(LineSeries::new(p.iter().copied(), style))?;
            }
        }
    }
    chart
        .configure_series_labels()
        .position(SeriesLabelPosition::UpperRight)
        .background_style(WHITE.mix(0.8))
        .border_style(BLACK.mix(0.4))
        .label_font(("sans-serif", 14))
        .draw()?;
    Ok(())
}

/// Time span of all series.
fn time_range(d: &PlotData) -> std::ops::Range<f64> {
    let all = std::iter::once(&d.truth)
        .chain(&d.estimates)
        .flat_map(|s| s.t.iter());
    let (lo, hi) = all.fold((f64::INFINITY, f64::NEG_INFINITY), |(a, b), &v| {
        (a.min(v), b.max(v))
    });
    if lo.is_finite() && hi > lo {
        lo..hi
    } else {
        padded(lo, hi)
    }
}

/// The pieces of axis `k` of a series.
fn axis_line(s: &Series, k: usize, idx: usize) -> Line<(f64, f64)> {
    Line {
        name: s.name.clone(),
        style: style_of(&s.name, idx),
        pieces: segments(s.t.len(), |i| {
            s.v[i][k]
                .filter(|v| v.is_finite() && s.t[i].is_finite())
                .map(|v| (s.t[i], v))
        }),
    }
}

/// A 2×3 figure of per-axis panels over time.
fn time_figure(
    path: &Path,
    title: &str,
    series: &[&Series],
    tr: std::ops::Range<f64>,
) -> anyhow::Result<()> {
    let root = BitMapBackend::new(path, TIME_FIG_SIZE).into_drawing_area();
    root.fill(&WHITE)?;
    let root_t = root.titled(title, ("sans-serif", 26))?;
    for (k, area) in root_t.split_evenly((2, 3)).iter().enumerate() {
        let (name, unit) = AXES[k];
        let lines: Vec<_> = series
            .iter()
            .enumerate()
            .map(|(i, s)| axis_line(s, k, i))
            .collect();
        panel(
            area,
            name,
            "t (s)",
            &format!("{name} ({unit})"),
            tr.clone(),
            &lines,
        )?;
    }
    root.present()?;
    Ok(())
}

/// The (x, y, z) mm pieces of a series, where all three are drawn.
fn xyz_pieces(s: &Series) -> Vec<Vec<(f64, f64, f64)>> {
    segments(s.t.len(), |i| match s.v[i] {
        [Some(x), Some(y), Some(z), ..] if x.is_finite() && y.is_finite() && z.is_finite() => {
            Some((x, y, z))
        }
        _ => None,
    })
}

/// XY, XZ, YZ projections and a 3-D view of every series.
fn trajectory_figure(path: &Path, d: &PlotData) -> anyhow::Result<()> {
    let series: Vec<&Series> = d
        .estimates
        .iter()
        .chain(std::iter::once(&d.truth))
        .collect();
    let lines: Vec<Line<(f64, f64, f64)>> = series
        .iter()
        .enumerate()
        .map(|(i, s)| Line {
            name: s.name.clone(),
            style: style_of(&s.name, i),
            pieces: xyz_pieces(s),
        })
        .collect();
    let root = BitMapBackend::new(path, TRAJ_FIG_SIZE).into_drawing_area();
    root.fill(&WHITE)?;
    let root_t = root.titled("trajectories (camera frame)", ("sans-serif", 26))?;
    let areas = root_t.split_evenly((2, 2));
    let proj = |a: usize, b: usize| -> Vec<Line<(f64, f64)>> {
        let pick = |p: &(f64, f64, f64)| {
            let v = [p.0, p.1, p.2];
            (v[a], v[b])
        };
        lines
            .iter()
            .map(|l| Line {
                name: l.name.clone(),
                style: l.style,
                pieces: l
                    .pieces
                    .iter()
                    .map(|p| p.iter().map(pick).collect())
                    .collect(),
            })
            .collect()
    };
    let names = ["x", "y", "z"];
    for (area, (a, b)) in areas.iter().zip([(0, 1), (0, 2), (1, 2)]) {
        let ls = proj(a, b);
        let xr = range_of(
            ls.iter()
                .flat_map(|l| l.pieces.iter().flatten().map(|p| &p.0)),
        );
        panel(
            area,
            &format!("{}{}", names[a].to_uppercase(), names[b].to_uppercase()),
            &format!("{} (mm)", names[a]),
            &format!("{} (mm)", names[b]),
            xr,
            &ls,
        )?;
    }
    // 3-D: plot axes (x, z, y) so the camera's depth z is vertical.
    let all = || lines.iter().flat_map(|l| l.pieces.iter().flatten());
    let xr = range_of(all().map(|p| &p.0));
    let yr = range_of(all().map(|p| &p.1));
    let zr = range_of(all().map(|p| &p.2));
    let mut chart = ChartBuilder::on(&areas[3])
        .caption("3-D (x, y; z vertical), mm", ("sans-serif", 20))
        .margin(10)
        .build_cartesian_3d(xr, zr, yr)?;
    chart.with_projection(|mut pb| {
        pb.yaw = 0.6;
        pb.pitch = 0.35;
        pb.scale = 0.85;
        pb.into_matrix()
    });
    chart
        .configure_axes()
        .light_grid_style(BLACK.mix(0.1))
        .max_light_lines(3)
        .draw()?;
    for l in &lines {
        let style = l.style;
        chart
            .draw_series(std::iter::empty::<PathElement<(f64, f64, f64)>>())?
            .label(l.name.as_str())
            .legend(move |(x, y)| PathElement::new(vec![(x, y), (x + 20, y)], style));
        for p in &l.pieces {
            chart.draw_series(LineSeries::new(p.iter().map(|&(x, y, z)| (x, z, y)), style))?;
        }
    }
    chart
        .configure_series_labels()
        .position(SeriesLabelPosition::UpperRight)
        .background_style(WHITE.mix(0.8))
        .border_style(BLACK.mix(0.4))
        .label_font(("sans-serif", 14))
        .draw()?;
    root.present()?;
    Ok(())
}

/// Escape text for HTML.
pub(crate) fn html_escape(s: &str) -> String {
    s.replace('&', "&amp;")
        .replace('<', "&lt;")
        .replace('>', "&gt;")
}

/// The one-page summary: the accuracy table and the figures.
fn index_html(title: &str, table: &str) -> String {
    let mut h = String::new();
    h.push_str("<!DOCTYPE html>\n<html><head><meta charset=\"utf-8\">\n");
    h.push_str(&format!(
        "<title>crhf report: {}</title>\n",
        html_escape(title)
    ));
    h.push_str("<style>body{font-family:sans-serif;margin:2em} img{max-width:100%} pre{background:#f6f6f6;padding:1em;overflow-x:auto}</style>\n");
    h.push_str("</head><body>\n");
    h.push_str(&format!("<h1>crhf report: {}</h1>\n", html_escape(title)));
    h.push_str("<h2>Accuracy</h2>\n<pre>");
    h.push_str(&html_escape(table));
    h.push_str("</pre>\n");
    for (file, caption) in [
        (ESTIMATES_PNG, "Estimates vs truth per axis"),
        (ERRORS_PNG, "Signed error per axis (estimate − truth)"),
        (TRAJECTORIES_PNG, "Trajectories"),
    ] {
        h.push_str(&format!(
            "<h2>{caption}</h2>\n<a href=\"{file}\"><img src=\"{file}\" alt=\"{caption}\"></a>\n"
        ));
    }
    h.push_str("</body></html>\n");
    h
}

/// A run without truth (every real landing): the estimates per axis and the trajectories, and
/// index.html with `summary` (validity, modes, what was sent, latency, ToF; `report::flight_summary`).
pub fn write_report_without_truth(
    dir: &Path,
    title: &str,
    poses: &[PoseRow],
    summary: &str,
) -> anyhow::Result<Vec<PathBuf>> {
    use anyhow::Context;
    std::fs::create_dir_all(dir).with_context(|| format!("creating {}", dir.display()))?;
    let d = plot_data(poses, &[]);
    let tr = time_range(&d);
    let mut out = Vec::new();
    let p = dir.join(ESTIMATES_PNG);
    let est: Vec<&Series> = d.estimates.iter().collect();
    time_figure(&p, "estimates per method (no truth)", &est, tr)
        .with_context(|| format!("drawing {}", p.display()))?;
    out.push(p);
    let p = dir.join(TRAJECTORIES_PNG);
    trajectory_figure(&p, &d).with_context(|| format!("drawing {}", p.display()))?;
    out.push(p);
    let mut h = String::new();
    h.push_str("<!DOCTYPE html>\n<html><head><meta charset=\"utf-8\">\n");
    h.push_str(&format!(
        "<title>crhf report: {}</title>\n",
        html_escape(title)
    ));
    h.push_str("<style>body{font-family:sans-serif;margin:2em} img{max-width:100%} pre{background:#f6f6f6;padding:1em;overflow-x:auto}</style>\n");
    h.push_str("</head><body>\n");
    h.push_str(&format!(
        "<h1>crhf report: {} (no truth)</h1>\n<pre>",
        html_escape(title)
    ));
    h.push_str(&html_escape(summary));
    h.push_str("</pre>\n");
    for (file, caption) in [
        (ESTIMATES_PNG, "Estimates per method and axis"),
        (TRAJECTORIES_PNG, "Trajectories"),
    ] {
        h.push_str(&format!(
            "<h2>{caption}</h2>\n<a href=\"{file}\"><img src=\"{file}\" alt=\"{caption}\"></a>\n"
        ));
    }
    h.push_str("</body></html>\n");
    let p = dir.join(INDEX_HTML);
    std::fs::write(&p, h).with_context(|| format!("writing {}", p.display()))?;
    out.push(p);
    Ok(out)
}

/// Write the three figures and index.html into `dir` (created); returns the files, in order.
pub fn write_report(
    dir: &Path,
    title: &str,
    poses: &[PoseRow],
    truth: &[TruthRow],
    table: &str,
) -> anyhow::Result<Vec<PathBuf>> {
    use anyhow::Context;
    std::fs::create_dir_all(dir).with_context(|| format!("creating {}", dir.display()))?;
    let d = plot_data(poses, truth);
    let tr = time_range(&d);
    let mut out = Vec::new();
    let p = dir.join(ESTIMATES_PNG);
    // Truth drawn last, above the estimates.
    let est: Vec<&Series> = d
        .estimates
        .iter()
        .chain(std::iter::once(&d.truth))
        .collect();
    time_figure(&p, "estimate vs truth", &est, tr.clone())
        .with_context(|| format!("drawing {}", p.display()))?;
    out.push(p);
    let p = dir.join(ERRORS_PNG);
    let err: Vec<&Series> = d.errors.iter().collect();
    time_figure(&p, "signed error (estimate − truth)", &err, tr)
        .with_context(|| format!("drawing {}", p.display()))?;
    out.push(p);
    let p = dir.join(TRAJECTORIES_PNG);
    trajectory_figure(&p, &d).with_context(|| format!("drawing {}", p.display()))?;
    out.push(p);
    let p = dir.join(INDEX_HTML);
    std::fs::write(&p, index_html(title, table))
        .with_context(|| format!("writing {}", p.display()))?;
    out.push(p);
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crhf_estimator::pose::{from_euler_rpy, pose_from_parts};

    fn row(t: f64, method: &str, valid: bool, mode: Option<&str>) -> PoseRow {
        let q = from_euler_rpy(0.01, -0.02, 3.1);
        PoseRow {
            frame: (t * 10.0) as u64,
            t_s: t,
            method: method.into(),
            valid,
            pose: Some(pose_from_parts([0.01, 0.02, 1.0], [q.w, q.i, q.j, q.k])),
            mode: mode.map(str::to_string),
        }
    }

    #[test]
    fn invalid_rows_are_gaps_and_plane_only_claims_z_roll_pitch() {
        let q = from_euler_rpy(0.0, 0.0, -3.1);
        let truth: Vec<TruthRow> = (0..=10)
            .map(|i| TruthRow {
                t_s: i as f64 * 0.1,
                pose: pose_from_parts([0.0, 0.0, 1.0], [q.w, q.i, q.j, q.k]),
            })
            .collect();
        let poses = vec![
            row(0.0, "atda", true, None),
            row(0.1, "atda", false, None),
            row(0.2, "atda", true, Some("plane_only")),
            row(0.0, "crhf", true, None),
        ];
        let d = plot_data(&poses, &truth);
        assert_eq!(d.estimates[0].name, "crhf");
        let a = &d.estimates[1];
        assert_eq!(a.v[1], [None; 6]);
        assert!(a.v[2][0].is_none() && a.v[2][1].is_none() && a.v[2][5].is_none());
        assert!((a.v[2][2].unwrap() - 1000.0).abs() < 1e-9);
        assert!((d.errors[1].v[0][0].unwrap() - 10.0).abs() < 1e-9);
        // Yaw 3.1 vs truth −3.1: drawn on truth's turn (3.1 − 2π), error 2π − 6.2.
        assert!((a.v[0][5].unwrap() - (3.1 - TAU).to_degrees()).abs() < 1e-6);
        // Signed: estimate − truth wrapped, −(2π − 6.2).
        assert!((d.errors[1].v[0][5].unwrap() + (TAU - 6.2).to_degrees()).abs() < 1e-6);
        let segs = segments(a.t.len(), |i| a.v[i][2]);
        assert_eq!(segs.len(), 2);
        assert_eq!(xyz_pieces(a).len(), 1);
    }

    fn check_png(p: &Path, size: (u32, u32)) {
        let img = image::open(p)
            .unwrap_or_else(|e| panic!("{}: {e}", p.display()))
            .to_luma8();
        assert_eq!(img.dimensions(), size, "{}", p.display());
        let px: Vec<f64> = img.pixels().map(|p| p.0[0] as f64).collect();
        let mean = px.iter().sum::<f64>() / px.len() as f64;
        let var = px.iter().map(|v| (v - mean).powi(2)).sum::<f64>() / px.len() as f64;
        assert!(var > 0.0, "{} is blank", p.display());
    }

    #[test]
    fn renders_a_synthetic_run() {
        let tmp = tempfile::tempdir().unwrap();
        let run = tmp.path().join("flight");
        crate::synth::flight(
            &run,
            &crate::synth::SceneArgs::default(),
            Box::new(crate::synth::dynamic_deck(1.2, 1.0)),
            1.0,
            "report plots test".into(),
        )
        .unwrap();
        crate::replay::replay_to_file(&run, None, None, &run.join("poses.csv"), 2).unwrap();
        let poses = crate::rundir::read_poses(&run.join("poses.csv")).unwrap();
        let truth = crate::rundir::read_truth(&run.join("truth.csv")).unwrap();
        let table = crate::report::format_table(&crate::report::accuracy(&poses, &truth));
        let dir = run.join("report");
        let files = write_report(&dir, "flight", &poses, &truth, &table).unwrap();
        assert_eq!(files.len(), 4);
        check_png(&dir.join(ESTIMATES_PNG), TIME_FIG_SIZE);
        check_png(&dir.join(ERRORS_PNG), TIME_FIG_SIZE);
        check_png(&dir.join(TRAJECTORIES_PNG), TRAJ_FIG_SIZE);
        let html = std::fs::read_to_string(dir.join(INDEX_HTML)).unwrap();
        for f in [ESTIMATES_PNG, ERRORS_PNG, TRAJECTORIES_PNG] {
            assert!(
                html.contains(&format!("src=\"{f}\"")),
                "index.html lacks {f}"
            );
        }
        assert!(html.contains("<pre>") && html.contains("mean absolute error"));
    }
}
