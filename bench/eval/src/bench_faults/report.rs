//! The matrix as a table: per row what was injected, when it was detected, what the output did,
//! when it recovered, the stale/invalid and out-of-limits counts, `$STOP` timing and the verdict.

use super::{RowResult, STOP_TARGET_S};

/// Seconds as whole milliseconds, `-` for none.
fn ms(v: Option<f64>) -> String {
    v.map_or("-".into(), |s| format!("{:.0} ms", s * 1e3))
}

/// The matrix as a table, one row per fault.
pub(super) fn format_table(results: &[RowResult]) -> String {
    let mut t = format!(
        "{:<32} {:>9} {:<36} {:>10} {:>9} {:>8} {:>15} {}\n",
        "fault",
        "detected",
        "output did",
        "recovered",
        "stale/inv",
        "legs out",
        "$STOP wr/seen",
        "result"
    );
    for r in results {
        let stop = if r.row.expects_stop || r.stop_seen_s.is_some() {
            let seen = r
                .stop_seen_s
                .map_or("-".into(), |s| format!("{:.1}", s * 1e3));
            let wr = r
                .stop_written_s
                .map_or("-".into(), |s| format!("{:.1}", s * 1e3));
            let over = r.stop_seen_s.is_some_and(|s| s > STOP_TARGET_S);
            format!("{wr}/{seen} ms{}", if over { "!" } else { "" })
        } else {
            "-".into()
        };
        let f = r.failures();
        t.push_str(&format!(
            "{:<32} {:>9} {:<36} {:>10} {:>9} {:>8} {:>15} {}\n",
            r.row.what,
            ms(r.detected_after_s),
            r.output,
            ms(r.recovered_after_s),
            format!("{}/{}", r.bad_targets, r.targets),
            format!("{}/{}", r.bad_legs.0, r.legs),
            stop,
            if f.is_empty() {
                "ok".to_string()
            } else {
                format!("FAIL: {}", f.join("; "))
            }
        ));
    }
    t
}
