//! `crhf report RUN` on a calibration run: the ToF tables as the paper's Figs. 12, 14, 15 (pixel vs
//! distance per sensor with the PCHIP curve and the a/d + c fit, and the fit residuals), or the
//! camera calibration's per-view reprojection errors; one index.html linking them.

use crate::calib::CalibFile;
use crate::report_plots::{html_escape, panel, range_of, Line};
use crate::rundir::{read_toml, RunDirError, RunKind, RunToml};
use anyhow::Context;
use crhf_estimator::tof::{HyperbolaFit, TofTable};
use plotters::prelude::*;
use std::path::{Path, PathBuf};

/// File name of the ToF fit-residual figure.
pub const TOF_RESIDUALS_PNG: &str = "tof_residuals.png";
/// File name of the per-view reprojection-error bar chart.
pub const VIEWS_PNG: &str = "reprojection_per_view.png";
/// File name the camera calibration's residual plot is copied to.
pub const CAMERA_RESIDUALS_PNG: &str = "camera_residuals.png";
/// Pixel size of one sensor's pixel-vs-distance figure.
pub const SENSOR_FIG_SIZE: (u32, u32) = (1400, 600);
/// Pixel size of the per-view bar chart.
pub const VIEWS_FIG_SIZE: (u32, u32) = (1400, 600);
/// Suffix of the per-view table `crhf calibrate camera` writes beside camera.toml.
pub const VIEWS_CSV_SUFFIX: &str = "_views.csv";
/// Header of that table.
pub const VIEWS_CSV_HEADER: &str = "frame,file,status,rms_px,max_px";

/// Colour of the table samples.
const SAMPLES: RGBColor = RGBColor(0, 0, 0);
/// Colour (RGB) of the PCHIP curve.
pub const PCHIP_RGB: (u8, u8, u8) = (31, 119, 180);
/// Colour (RGB) of the a/d + c fit and of the residual dots.
pub const FIT_RGB: (u8, u8, u8) = (214, 39, 40);
/// Colour (RGB) of a used view's bar.
pub const USED_RGB: (u8, u8, u8) = (31, 119, 180);
const PCHIP_COLOR: RGBColor = RGBColor(PCHIP_RGB.0, PCHIP_RGB.1, PCHIP_RGB.2);
const FIT_COLOR: RGBColor = RGBColor(FIT_RGB.0, FIT_RGB.1, FIT_RGB.2);
const USED_COLOR: RGBColor = RGBColor(USED_RGB.0, USED_RGB.1, USED_RGB.2);
/// Colour of an outlier view's bar.
const OUTLIER_COLOR: RGBColor = RGBColor(214, 39, 40);

/// File name of sensor `s`'s pixel-vs-distance figure.
pub fn sensor_png(s: u8) -> String {
    format!("tof_sensor{s}.png")
}

/// The kind of a run directory, from its run.toml.
pub fn run_kind(run: &Path) -> Result<RunKind, RunDirError> {
    let meta: RunToml = read_toml(&run.join("run.toml"))?;
    Ok(meta.run.kind)
}

/// Each table sample as its own one-point piece: drawn as dots.
fn dots(name: &str, color: RGBColor, pts: impl Iterator<Item = (f64, f64)>) -> Line<(f64, f64)> {
    Line {
        name: name.into(),
        style: color.filled(),
        pieces: pts.filter(|p| p.1.is_finite()).map(|p| vec![p]).collect(),
    }
}

fn curve(name: &str, color: RGBColor, pts: Vec<(f64, f64)>) -> Line<(f64, f64)> {
    Line {
        name: name.into(),
        style: color.stroke_width(1),
        pieces: vec![pts.into_iter().filter(|p| p.1.is_finite()).collect()],
    }
}

/// Dense distances over `[lo, hi]`.
fn grid(lo: f64, hi: f64, n: usize) -> impl Iterator<Item = f64> {
    (0..n).map(move |i| lo + (hi - lo) * i as f64 / (n - 1) as f64)
}

/// One sensor's figure: u and v against distance, samples, PCHIP, fit.
fn sensor_figure(path: &Path, t: &crate::calib::TofTableEntry) -> anyhow::Result<()> {
    let table = TofTable::from_columns(t.sensor, t.d_m.clone(), t.u_px.clone(), t.v_px.clone())?;
    let (lo, hi) = table.domain();
    let xr = crate::report_plots::range_of([lo, hi].iter());
    let root = BitMapBackend::new(path, SENSOR_FIG_SIZE).into_drawing_area();
    root.fill(&WHITE)?;
    let title = format!(
        "sensor {} ({}): touch-point pixel vs distance, {} samples",
        t.sensor,
        t.color.as_deref().unwrap_or("?"),
        t.d_m.len()
    );
    let root_t = root.titled(&title, ("sans-serif", 24))?;
    for (k, area) in root_t.split_evenly((1, 2)).iter().enumerate() {
        let (vals, fit, name) = if k == 0 {
            (&t.u_px, &t.fit_u, "u")
        } else {
            (&t.v_px, &t.fit_v, "v")
        };
        // Drawn in this order: the fit wide underneath, PCHIP over it, the samples on top (the two
        // curves agree to a fraction of a pixel, so the fit shows as PCHIP's border).
        let mut lines = Vec::new();
        if let Some(f) = fit {
            let pts = grid(lo, hi, 400).map(|d| (d, f.eval(d))).collect();
            let mut l = curve(
                &format!("{name} = {:.2}/d + {:.2}", f.a, f.c),
                FIT_COLOR,
                pts,
            );
            // A smooth curve: a wide stroke has no spiky joins here.
            l.style = FIT_COLOR.stroke_width(4);
            lines.push(l);
        }
        let pchip: Vec<(f64, f64)> = grid(lo, hi, 400)
            .map(|d| {
                let (u, v) = table.pixel_at(d);
                (d, if k == 0 { u } else { v })
            })
            .collect();
        lines.push(curve("PCHIP", PCHIP_COLOR, pchip));
        lines.push(dots(
            "samples",
            SAMPLES,
            t.d_m.iter().copied().zip(vals.iter().copied()),
        ));
        panel(
            area,
            &format!("{name} (px) vs d (m)"),
            "d (m)",
            &format!("{name} (px)"),
            xr.clone(),
            &lines,
        )?;
    }
    root.present()?;
    Ok(())
}

/// Residual of each table sample from the fit, px.
fn residuals(d: &[f64], v: &[f64], fit: &HyperbolaFit) -> Vec<(f64, f64)> {
    d.iter()
        .zip(v)
        .map(|(&d, &v)| (d, v - fit.eval(d)))
        .collect()
}

/// All sensors' fit residuals: one row per sensor, u and v.
fn residual_figure(path: &Path, c: &CalibFile) -> anyhow::Result<()> {
    let n = c.tof.len().max(1);
    let root = BitMapBackend::new(path, (1400, 320 * n as u32 + 40)).into_drawing_area();
    root.fill(&WHITE)?;
    let root_t = root.titled(
        "residuals of the robust a/d + c fit (sample − fit)",
        ("sans-serif", 24),
    )?;
    let areas = root_t.split_evenly((n, 2));
    for (i, t) in c.tof.iter().enumerate() {
        for k in 0..2 {
            let (vals, fit, name) = if k == 0 {
                (&t.u_px, &t.fit_u, "u")
            } else {
                (&t.v_px, &t.fit_v, "v")
            };
            let xr = range_of(t.d_m.iter());
            let (lines, title) = match fit {
                Some(f) => {
                    let r = residuals(&t.d_m, vals, f);
                    let zero = curve(
                        "0",
                        RGBColor(120, 120, 120),
                        vec![(xr.start, 0.0), (xr.end, 0.0)],
                    );
                    (
                        vec![zero, dots("residual", FIT_COLOR, r.into_iter())],
                        format!(
                            "sensor {} {name}: RMSE {:.3} px, max {:.3} px",
                            t.sensor, f.rmse_px, f.max_abs_px
                        ),
                    )
                }
                None => (Vec::new(), format!("sensor {} {name}: no fit", t.sensor)),
            };
            panel(
                &areas[2 * i + k],
                &title,
                "d (m)",
                &format!("{name} residual (px)"),
                xr,
                &lines,
            )?;
        }
    }
    root.present()?;
    Ok(())
}

fn html_head(h: &mut String, title: &str) {
    h.push_str("<!DOCTYPE html>\n<html><head><meta charset=\"utf-8\">\n");
    h.push_str(&format!(
        "<title>crhf calibration report: {}</title>\n",
        html_escape(title)
    ));
    h.push_str("<style>body{font-family:sans-serif;margin:2em} img{max-width:100%} pre{background:#f6f6f6;padding:1em;overflow-x:auto} td,th{padding:0.2em 0.8em;text-align:right}</style>\n");
    h.push_str("</head><body>\n");
    h.push_str(&format!(
        "<h1>crhf calibration report: {}</h1>\n",
        html_escape(title)
    ));
}

fn figure(h: &mut String, file: &str, caption: &str) {
    h.push_str(&format!(
        "<h2>{caption}</h2>\n<a href=\"{file}\"><img src=\"{file}\" alt=\"{caption}\"></a>\n"
    ));
}

fn fit_cells(f: &Option<HyperbolaFit>) -> String {
    match f {
        Some(f) => format!(
            "<td>{:.3}</td><td>{:.3}</td><td>{:.4}</td><td>{:.4}</td>",
            f.a, f.c, f.rmse_px, f.max_abs_px
        ),
        None => "<td colspan=\"4\">no fit</td>".into(),
    }
}

/// Write the ToF calibration report of `calib` into `dir`: one figure per sensor, the residuals,
/// index.html. Returns the files written, index.html last.
pub fn write_tof_report(
    dir: &Path,
    title: &str,
    calib: &CalibFile,
) -> anyhow::Result<Vec<PathBuf>> {
    std::fs::create_dir_all(dir).with_context(|| format!("creating {}", dir.display()))?;
    if calib.tof.is_empty() {
        anyhow::bail!("the calibration has no [[tof]] tables to draw");
    }
    let mut out = Vec::new();
    for t in &calib.tof {
        let p = dir.join(sensor_png(t.sensor));
        sensor_figure(&p, t).with_context(|| format!("drawing {}", p.display()))?;
        out.push(p);
    }
    let p = dir.join(TOF_RESIDUALS_PNG);
    residual_figure(&p, calib).with_context(|| format!("drawing {}", p.display()))?;
    out.push(p);

    let mut h = String::new();
    html_head(&mut h, title);
    let pv = &calib.provenance;
    h.push_str(&format!(
        "<p>run {}, {} frames; intrinsics from {}; {} (written {} s after the Unix epoch)</p>\n",
        html_escape(&pv.run),
        pv.frames,
        html_escape(&pv.intrinsics_from),
        html_escape(&pv.tool),
        pv.written_unix_s
    ));
    h.push_str("<h2>Fits u(d), v(d) = a/d + c</h2>\n<table>\n<tr><th>sensor</th><th>colour</th><th>samples</th><th>d range (m)</th><th>a<sub>u</sub></th><th>c<sub>u</sub></th><th>RMSE u</th><th>max u</th><th>a<sub>v</sub></th><th>c<sub>v</sub></th><th>RMSE v</th><th>max v</th></tr>\n");
    for t in &calib.tof {
        h.push_str(&format!(
            "<tr><td>{}</td><td>{}</td><td>{}</td><td>{:.3}–{:.3}</td>{}{}</tr>\n",
            t.sensor,
            html_escape(t.color.as_deref().unwrap_or("")),
            t.d_m.len(),
            t.d_m.first().copied().unwrap_or(f64::NAN),
            t.d_m.last().copied().unwrap_or(f64::NAN),
            fit_cells(&t.fit_u),
            fit_cells(&t.fit_v)
        ));
    }
    h.push_str("</table>\n<p>residuals and RMSE in px.</p>\n");
    let cam = calib.camera_model();
    h.push_str(&format!(
        "<p>intrinsics: fx {:.3} fy {:.3} cx {:.3} cy {:.3}</p>\n",
        cam.fx, cam.fy, cam.cx, cam.cy
    ));
    if let Some(line) = crate::calib::touch_point_intrinsics_line(calib) {
        h.push_str(&format!("<p>{}</p>\n", html_escape(&line)));
    }
    h.push_str(&format!(
        "<p>{}</p>\n",
        html_escape(&crate::calib::tof_latency_line(calib.tof_latency.as_ref()))
    ));
    for t in &calib.tof {
        figure(
            &mut h,
            &sensor_png(t.sensor),
            &format!(
                "Sensor {} ({}): pixel vs distance, PCHIP and a/d + c",
                t.sensor,
                t.color.as_deref().unwrap_or("?")
            ),
        );
    }
    figure(&mut h, TOF_RESIDUALS_PNG, "Fit residuals");
    h.push_str("</body></html>\n");
    let p = dir.join(crate::report_plots::INDEX_HTML);
    std::fs::write(&p, h).with_context(|| format!("writing {}", p.display()))?;
    out.push(p);
    Ok(out)
}

/// One row of the per-view table of a camera calibration.
#[derive(Debug, Clone, PartialEq)]
pub struct ViewError {
    /// Frame number.
    pub frame: u64,
    /// Image file, relative to the run.
    pub file: String,
    /// `used`, `outlier`, `rejected` or `unread`.
    pub status: String,
    /// RMS reprojection error, px (views with a board).
    pub rms_px: Option<f64>,
    /// Largest corner error, px.
    pub max_px: Option<f64>,
}

/// The per-view table beside a camera.toml (`camera.toml` → `camera_views.csv`).
pub fn views_csv_for(camera_toml: &Path) -> PathBuf {
    let stem = camera_toml
        .file_stem()
        .map(|s| s.to_string_lossy().into_owned())
        .unwrap_or_else(|| "camera".into());
    camera_toml.with_file_name(format!("{stem}{VIEWS_CSV_SUFFIX}"))
}

/// Write the per-view table.
pub fn write_views_csv(path: &Path, views: &[ViewError]) -> anyhow::Result<()> {
    let mut s = format!("{VIEWS_CSV_HEADER}\n");
    let num = |v: Option<f64>| v.map(|x| format!("{x:.6}")).unwrap_or_default();
    for v in views {
        s.push_str(&format!(
            "{},{},{},{},{}\n",
            v.frame,
            v.file.replace(',', "_"),
            v.status,
            num(v.rms_px),
            num(v.max_px)
        ));
    }
    std::fs::write(path, s).with_context(|| format!("writing {}", path.display()))
}

/// Read the per-view table; errors name the file, line and column.
pub fn read_views_csv(path: &Path) -> Result<Vec<ViewError>, RunDirError> {
    let text = std::fs::read_to_string(path)
        .map_err(|e| RunDirError::file(path, format!("cannot read: {e}")))?;
    let mut lines = text.lines();
    if lines.next().map(str::trim) != Some(VIEWS_CSV_HEADER) {
        return Err(RunDirError {
            kind: crhf_platform::ErrorKind::BadInput,
            file: path.to_path_buf(),
            line: Some(1),
            field: None,
            msg: format!("expected the header {VIEWS_CSV_HEADER:?}"),
        });
    }
    let mut out = Vec::new();
    for (i, l) in lines.enumerate() {
        if l.trim().is_empty() {
            continue;
        }
        let bad = |field: &str, msg: String| RunDirError {
            kind: crhf_platform::ErrorKind::BadInput,
            file: path.to_path_buf(),
            line: Some(i + 2),
            field: Some(field.into()),
            msg,
        };
        let f: Vec<&str> = l.split(',').collect();
        if f.len() != 5 {
            return Err(bad("", format!("{} columns, expected 5", f.len())));
        }
        let opt = |k: usize, name: &str| -> Result<Option<f64>, RunDirError> {
            if f[k].is_empty() {
                return Ok(None);
            }
            f[k].parse::<f64>()
                .map(Some)
                .map_err(|_| bad(name, format!("{:?} is not a number", f[k])))
        };
        out.push(ViewError {
            frame: f[0]
                .parse()
                .map_err(|_| bad("frame", format!("{:?} is not a frame number", f[0])))?,
            file: f[1].to_string(),
            status: f[2].to_string(),
            rms_px: opt(3, "rms_px")?,
            max_px: opt(4, "max_px")?,
        });
    }
    Ok(out)
}

/// Bar chart of each view's RMS reprojection error (outliers in red), the overall RMS as a line.
fn views_figure(path: &Path, views: &[ViewError], rms_px: Option<f64>) -> anyhow::Result<()> {
    let bars: Vec<&ViewError> = views.iter().filter(|v| v.rms_px.is_some()).collect();
    let top = bars
        .iter()
        .filter_map(|v| v.rms_px)
        .chain(rms_px)
        .fold(0.0, f64::max)
        .max(1e-3)
        * 1.15;
    let root = BitMapBackend::new(path, VIEWS_FIG_SIZE).into_drawing_area();
    root.fill(&WHITE)?;
    let n = bars.len().max(1);
    let mut chart = ChartBuilder::on(&root)
        .caption(
            format!(
                "RMS reprojection error per view ({} views{})",
                bars.len(),
                rms_px
                    .map(|r| format!(", overall {r:.4} px"))
                    .unwrap_or_default()
            ),
            ("sans-serif", 24),
        )
        .margin(15)
        .x_label_area_size(40)
        .y_label_area_size(70)
        .build_cartesian_2d(-0.5..(n as f64 - 0.5), 0.0..top)?;
    let labels: Vec<String> = bars.iter().map(|v| v.frame.to_string()).collect();
    chart
        .configure_mesh()
        .x_desc("view (frame number)")
        .y_desc("RMS reprojection error (px)")
        .x_labels(n.min(40))
        .x_label_formatter(&|x| {
            let i = x.round();
            if (x - i).abs() < 1e-6 && i >= 0.0 {
                labels.get(i as usize).cloned().unwrap_or_default()
            } else {
                String::new()
            }
        })
        .light_line_style(BLACK.mix(0.05))
        .draw()?;
    chart
        .draw_series(bars.iter().enumerate().map(|(i, v)| {
            let c = if v.status == "used" {
                USED_COLOR
            } else {
                OUTLIER_COLOR
            };
            Rectangle::new(
                [
                    (i as f64 - 0.4, 0.0),
                    (i as f64 + 0.4, v.rms_px.unwrap_or(0.0)),
                ],
                c.filled(),
            )
        }))?
        .label("view (red: left out as outlier)")
        .legend(|(x, y)| Rectangle::new([(x, y - 5), (x + 15, y + 5)], USED_COLOR.filled()));
    if let Some(r) = rms_px {
        chart
            .draw_series(LineSeries::new(
                [(-0.5, r), (n as f64 - 0.5, r)],
                BLACK.stroke_width(1),
            ))?
            .label(format!("overall RMS {r:.4} px"))
            .legend(|(x, y)| PathElement::new(vec![(x, y), (x + 20, y)], BLACK));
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

/// Write the camera calibration report of `camera_toml` (with its per-view table beside it) into
/// `dir`: the per-view bar chart, the residual plot when `crhf calibrate camera` drew one, index.html.
pub fn write_camera_report(
    dir: &Path,
    title: &str,
    camera_toml: &Path,
) -> anyhow::Result<Vec<PathBuf>> {
    let (cam, meta) = crate::camera_file::read_camera_toml(camera_toml)?;
    let vp = views_csv_for(camera_toml);
    if !vp.exists() {
        anyhow::bail!(
            "{}: no per-view errors beside {} (re-run `crhf calibrate camera` to write them)",
            vp.display(),
            camera_toml.display()
        );
    }
    let views = read_views_csv(&vp)?;
    std::fs::create_dir_all(dir).with_context(|| format!("creating {}", dir.display()))?;
    let rms = meta.as_ref().and_then(|m| m.rms_px);
    let mut out = Vec::new();
    let p = dir.join(VIEWS_PNG);
    views_figure(&p, &views, rms).with_context(|| format!("drawing {}", p.display()))?;
    out.push(p);
    let stem = camera_toml
        .file_stem()
        .map(|s| s.to_string_lossy().into_owned())
        .unwrap_or_else(|| "camera".into());
    let res_src = camera_toml.with_file_name(format!("{stem}_residuals.png"));
    let has_residuals = res_src.is_file();
    if has_residuals {
        let p = dir.join(CAMERA_RESIDUALS_PNG);
        std::fs::copy(&res_src, &p)
            .with_context(|| format!("copying {} to {}", res_src.display(), p.display()))?;
        out.push(p);
    }

    let mut h = String::new();
    html_head(&mut h, title);
    h.push_str(&format!(
        "<p>fx {:.3} fy {:.3} cx {:.3} cy {:.3}; distortion k1 {:.5} k2 {:.5} p1 {:.5} p2 {:.5} k3 {:.5}; {}×{} px</p>\n",
        cam.fx, cam.fy, cam.cx, cam.cy, cam.dist[0], cam.dist[1], cam.dist[2], cam.dist[3], cam.dist[4], cam.width, cam.height
    ));
    if let Some(m) = &meta {
        h.push_str(&format!(
            "<p>RMS {} px; views used {}, rejected {}, outliers {}; board {}; {}; written {}; {}</p>\n",
            m.rms_px.map(|r| format!("{r:.4}")).unwrap_or_else(|| "?".into()),
            m.views_used.map(|v| v.to_string()).unwrap_or_else(|| "?".into()),
            m.views_rejected.map(|v| v.to_string()).unwrap_or_else(|| "?".into()),
            m.views_outliers.map(|v| v.to_string()).unwrap_or_else(|| "?".into()),
            html_escape(m.board.as_deref().unwrap_or("?")),
            html_escape(m.provenance.as_deref().unwrap_or("")),
            html_escape(m.written_utc.as_deref().unwrap_or("?")),
            html_escape(m.tool.as_deref().unwrap_or(""))
        ));
    }
    figure(&mut h, VIEWS_PNG, "RMS reprojection error per view");
    if has_residuals {
        figure(&mut h, CAMERA_RESIDUALS_PNG, "Reprojection residuals");
    }
    h.push_str("<h2>Views</h2>\n<table>\n<tr><th>frame</th><th>file</th><th>status</th><th>RMS (px)</th><th>max (px)</th></tr>\n");
    let num = |v: Option<f64>| v.map(|x| format!("{x:.4}")).unwrap_or_else(|| "–".into());
    for v in &views {
        h.push_str(&format!(
            "<tr><td>{}</td><td>{}</td><td>{}</td><td>{}</td><td>{}</td></tr>\n",
            v.frame,
            html_escape(&v.file),
            html_escape(&v.status),
            num(v.rms_px),
            num(v.max_px)
        ));
    }
    h.push_str("</table>\n</body></html>\n");
    let p = dir.join(crate::report_plots::INDEX_HTML);
    std::fs::write(&p, h).with_context(|| format!("writing {}", p.display()))?;
    out.push(p);
    Ok(out)
}

/// `crhf report` on a calibration run: `calib` (default RUN/calib.toml or RUN/camera.toml) drawn
/// into `plots` (default RUN/report), or only summarised with `no_plots`.
pub fn report_calibration(
    run: &Path,
    kind: RunKind,
    calib: Option<&Path>,
    plots: Option<&Path>,
    no_plots: bool,
) -> anyhow::Result<Vec<PathBuf>> {
    let title = run
        .file_name()
        .map(|n| n.to_string_lossy().into_owned())
        .unwrap_or_else(|| run.display().to_string());
    let dir = plots
        .map(Path::to_path_buf)
        .unwrap_or_else(|| run.join("report"));
    match kind {
        RunKind::TofCalibration => {
            let p = calib
                .map(Path::to_path_buf)
                .unwrap_or_else(|| run.join("calib.toml"));
            if !p.exists() {
                anyhow::bail!(
                    "{}: no calib.toml (run `crhf calibrate tof {}` first, or pass --calib)",
                    p.display(),
                    run.display()
                );
            }
            let c = CalibFile::load(&p)?;
            crate::calib::print_summary(&c);
            if no_plots {
                return Ok(Vec::new());
            }
            write_tof_report(&dir, &title, &c)
        }
        RunKind::CameraCalibration => {
            let p = calib
                .map(Path::to_path_buf)
                .unwrap_or_else(|| run.join("camera.toml"));
            if !p.exists() {
                anyhow::bail!(
                    "{}: no camera.toml (run `crhf calibrate camera {}` first, or pass --calib)",
                    p.display(),
                    run.display()
                );
            }
            let views = read_views_csv(&views_csv_for(&p))?;
            for v in &views {
                println!(
                    "{:>6}  {:<22} {:<9} {:>8} {:>8}",
                    v.frame,
                    v.file,
                    v.status,
                    v.rms_px
                        .map(|x| format!("{x:.4}"))
                        .unwrap_or_else(|| "-".into()),
                    v.max_px
                        .map(|x| format!("{x:.4}"))
                        .unwrap_or_else(|| "-".into())
                );
            }
            if no_plots {
                return Ok(Vec::new());
            }
            write_camera_report(&dir, &title, &p)
        }
        RunKind::Flight => anyhow::bail!("{}: a flight, not a calibration run", run.display()),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn views_csv_round_trips_and_bad_lines_name_the_column() {
        let d = tempfile::tempdir().unwrap();
        let p = d.path().join("camera_views.csv");
        let v = vec![
            ViewError {
                frame: 3,
                file: "frames/3.png".into(),
                status: "used".into(),
                rms_px: Some(0.12),
                max_px: Some(0.4),
            },
            ViewError {
                frame: 4,
                file: "frames/4.png".into(),
                status: "rejected".into(),
                rms_px: None,
                max_px: None,
            },
        ];
        write_views_csv(&p, &v).unwrap();
        assert_eq!(read_views_csv(&p).unwrap(), v);
        std::fs::write(&p, format!("{VIEWS_CSV_HEADER}\n1,a.png,used,zero,1\n")).unwrap();
        let e = read_views_csv(&p).unwrap_err();
        assert_eq!((e.line, e.field.as_deref()), (Some(2), Some("rms_px")));
        assert_eq!(
            views_csv_for(Path::new("/x/cam.toml")),
            PathBuf::from("/x/cam_views.csv")
        );
    }
}
