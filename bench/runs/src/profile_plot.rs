//! Plot a profile (PNG): translations, angles and leg lengths against time, with leg limits and
//! segment boundaries. No paper equations.

use crhf_platform::motion::Profile;
use crhf_platform::stewart::geometry::Actuator;
use crhf_platform::stewart::{Axis, Stewart};
use plotters::prelude::*;
use std::path::Path;

/// Draw `profile` on `stewart` into a PNG at `path`.
pub fn plot_profile(profile: &Profile, stewart: &Stewart, path: &Path) -> Result<(), String> {
    let err = |e: &dyn std::fmt::Display| format!("{}: {e}", path.display());
    let n = ((profile.duration() * 100.0).ceil() as usize).clamp(2, 20_000);
    let ts: Vec<f64> = (0..=n)
        .map(|k| profile.duration() * k as f64 / n as f64)
        .collect();
    let samples: Vec<_> = ts.iter().map(|t| profile.sample(*t)).collect();
    let legs: Vec<[f64; 6]> = samples
        .iter()
        .map(|s| stewart.leg_lengths(&s.pose).map(|l| l * 1000.0))
        .collect();
    let root = BitMapBackend::new(path, (1200, 1200)).into_drawing_area();
    root.fill(&WHITE).map_err(|e| err(&e))?;
    let title = format!("{} — {:.1} s", profile.name(), profile.duration());
    let root = root
        .titled(&title, ("sans-serif", 24))
        .map_err(|e| err(&e))?;
    let panels = root.split_evenly((3, 1));
    let colors = [RED, GREEN, BLUE, MAGENTA, CYAN, BLACK];
    let boundaries: Vec<f64> = profile
        .segments()
        .iter()
        .skip(1)
        .map(|s| s.start_s)
        .collect();
    let t_max = profile.duration().max(1e-3);
    let groups: [(&str, Vec<Axis>); 2] = [
        ("translation (mm)", vec![Axis::X, Axis::Y, Axis::Z]),
        ("rotation (deg)", vec![Axis::Roll, Axis::Pitch, Axis::Yaw]),
    ];
    for (panel, (label, axes)) in panels.iter().zip(groups.iter()) {
        let series: Vec<(Axis, Vec<(f64, f64)>)> = axes
            .iter()
            .map(|a| {
                let pts = ts
                    .iter()
                    .zip(&samples)
                    .map(|(t, s)| (*t, a.to_edge_units(s.pose.get(*a))))
                    .collect();
                (*a, pts)
            })
            .collect();
        let (lo, hi) = series
            .iter()
            .flat_map(|(_, p)| p.iter().map(|q| q.1))
            .fold((f64::INFINITY, f64::NEG_INFINITY), |(a, b), v| {
                (a.min(v), b.max(v))
            });
        let pad = ((hi - lo) * 0.1).max(0.5);
        let mut chart = ChartBuilder::on(panel)
            .margin(10)
            .x_label_area_size(30)
            .y_label_area_size(60)
            .build_cartesian_2d(0.0..t_max, (lo - pad)..(hi + pad))
            .map_err(|e| err(&e))?;
        chart
            .configure_mesh()
            .x_desc("t (s)")
            .y_desc(*label)
            .draw()
            .map_err(|e| err(&e))?;
        for b in &boundaries {
            chart
                .draw_series(LineSeries::new(
                    vec![(*b, lo - pad), (*b, hi + pad)],
                    RGBColor(180, 180, 180),
                ))
                .map_err(|e| err(&e))?;
        }
        for (k, (axis, pts)) in series.into_iter().enumerate() {
            let c = colors[k];
            chart
                .draw_series(LineSeries::new(pts, c))
                .map_err(|e| err(&e))?
                .label(axis.name())
                .legend(move |(x, y)| PathElement::new(vec![(x, y), (x + 20, y)], c));
        }
        chart
            .configure_series_labels()
            .background_style(WHITE.mix(0.8))
            .border_style(BLACK)
            .draw()
            .map_err(|e| err(&e))?;
    }
    let (mut lo, mut hi) = legs
        .iter()
        .flatten()
        .fold((f64::INFINITY, f64::NEG_INFINITY), |(a, b), v| {
            (a.min(*v), b.max(*v))
        });
    let limits = match &stewart.config().actuator {
        Actuator::Linear { min_mm, max_mm, .. } => Some((*min_mm, *max_mm)),
        Actuator::Rotary { .. } => None,
    };
    if let Some((a, b)) = limits {
        lo = lo.min(a);
        hi = hi.max(b);
    }
    let pad = ((hi - lo) * 0.05).max(0.5);
    let mut chart = ChartBuilder::on(&panels[2])
        .margin(10)
        .x_label_area_size(30)
        .y_label_area_size(60)
        .build_cartesian_2d(0.0..t_max, (lo - pad)..(hi + pad))
        .map_err(|e| err(&e))?;
    chart
        .configure_mesh()
        .x_desc("t (s)")
        .y_desc("leg length (mm)")
        .draw()
        .map_err(|e| err(&e))?;
    if let Some((a, b)) = limits {
        for v in [a, b] {
            chart
                .draw_series(LineSeries::new(
                    vec![(0.0, v), (t_max, v)],
                    RED.stroke_width(2),
                ))
                .map_err(|e| err(&e))?;
        }
    }
    for i in 0..6 {
        let c = colors[i];
        chart
            .draw_series(LineSeries::new(
                ts.iter().zip(&legs).map(|(t, l)| (*t, l[i])),
                c,
            ))
            .map_err(|e| err(&e))?
            .label(format!("leg {}", i + 1))
            .legend(move |(x, y)| PathElement::new(vec![(x, y), (x + 20, y)], c));
    }
    chart
        .configure_series_labels()
        .background_style(WHITE.mix(0.8))
        .border_style(BLACK)
        .draw()
        .map_err(|e| err(&e))?;
    root.present().map_err(|e| err(&e))?;
    Ok(())
}
