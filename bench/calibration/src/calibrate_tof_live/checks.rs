//! Judging a finished session: every table monotone, every fit within `max_rmse_px`, then
//! calib.toml written; and the live-vs-offline table comparison of `crhf sim --calibrate-live`.

use super::LiveOutcome;
use crhf_estimator::tof::TofTable;
use crhf_runs::calib::CalibFile;
use std::path::Path;

/// Check, print and write a finished session's calib.toml to `out`; failed checks are errors
/// (nothing is written then; the recorded run stays for an offline `crhf calibrate tof`).
pub(crate) fn finish(o: &LiveOutcome, out: &Path, max_rmse_px: f64) -> anyhow::Result<()> {
    crhf_runs::calib::print_summary(&o.calib);
    println!(
        "{} samples in {:.1} s, {} range readings; run recorded in {}",
        o.samples,
        o.elapsed_s,
        o.ranges,
        o.run_dir.display()
    );
    let problems = check_calibration(&o.calib, max_rmse_px);
    if !problems.is_empty() {
        anyhow::bail!(
            "calibration rejected ({}); not written. Recalibrate offline with `crhf calibrate tof {}` and other --pads, or repeat the session",
            problems.join("; "),
            o.run_dir.display()
        );
    }
    println!("checks: every table monotone, every fit RMSE ≤ {max_rmse_px} px");
    o.calib.save(out)?;
    println!("wrote {}", out.display());
    Ok(())
}

/// Largest difference (px) between two calibrations' tables, each sensor's PCHIP evaluated on
/// 200 distances over the span both cover; `None` when they share no sensor.
pub(crate) fn max_table_difference_px(a: &CalibFile, b: &CalibFile) -> Option<f64> {
    let mut worst: Option<f64> = None;
    for ta in &a.tof {
        let Some(tb) = b.tof.iter().find(|t| t.sensor == ta.sensor) else {
            continue;
        };
        let (Ok(x), Ok(y)) = (
            TofTable::from_columns(ta.sensor, ta.d_m.clone(), ta.u_px.clone(), ta.v_px.clone()),
            TofTable::from_columns(tb.sensor, tb.d_m.clone(), tb.u_px.clone(), tb.v_px.clone()),
        ) else {
            continue;
        };
        let (lo, hi) = (
            x.domain().0.max(y.domain().0),
            x.domain().1.min(y.domain().1),
        );
        if hi < lo {
            return Some(f64::INFINITY);
        }
        for i in 0..200 {
            let d = lo + (hi - lo) * i as f64 / 199.0;
            let (pa, pb) = (x.pixel_at(d), y.pixel_at(d));
            let e = (pa.0 - pb.0).abs().max((pa.1 - pb.1).abs());
            worst = Some(worst.map_or(e, |w: f64| w.max(e)));
        }
    }
    worst
}

/// The checks of a finished calibration: every table monotone, every fit's RMSE under the limit.
/// Returns one line per problem (empty = good).
fn check_calibration(c: &CalibFile, max_rmse_px: f64) -> Vec<String> {
    let mut bad = Vec::new();
    for t in &c.tof {
        match TofTable::from_columns(t.sensor, t.d_m.clone(), t.u_px.clone(), t.v_px.clone()) {
            Ok(tab) if tab.reversal_px() > tab.reversal_tolerance_px() => bad.push(format!(
                "sensor {}: pixel is not monotone in distance (a {:.2} px step back)",
                t.sensor,
                tab.reversal_px()
            )),
            Ok(_) => {}
            Err(e) => bad.push(format!("sensor {}: {e}", t.sensor)),
        }
        for (axis, f) in [("u", t.fit_u), ("v", t.fit_v)] {
            match f {
                Some(f) if f.rmse_px > max_rmse_px => bad.push(format!(
                    "sensor {}: {axis} fit RMSE {:.3} px > {max_rmse_px} px (calibrate_tof.max_rmse_px)",
                    t.sensor, f.rmse_px
                )),
                Some(_) => {}
                None => bad.push(format!("sensor {}: no {axis} fit", t.sensor)),
            }
        }
    }
    bad
}
