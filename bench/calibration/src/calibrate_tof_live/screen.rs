//! The guided session's terminal: the per-sensor block (pad, distance, stillness), the coverage
//! bar and the next instruction, redrawn in place on a TTY or logged when it changes.

use super::Coverage;
use crate::calibrate_tof::miss_reason;
use crhf_estimator::segment::{PadFound, PadMiss, PadSpec};
use std::io::{IsTerminal, Write};

/// What the session knows about one sensor right now.
#[derive(Debug, Clone, Default)]
pub(super) struct SensorStatus {
    /// The last frame's pad, or why it was missed.
    pub(super) pad: Option<Result<PadFound, PadMiss>>,
    /// Ranges and centroid held still over the window.
    pub(super) still: bool,
    /// The sensor stopped.
    pub(super) lost: bool,
}

/// The guided session's terminal block: redrawn in place on a TTY (ANSI cursor moves), plain
/// log lines otherwise (only when the instruction or the sample count changes).
pub(crate) struct Screen {
    tty: bool,
    drawn: usize,
    last_key: String,
}

impl Default for Screen {
    fn default() -> Self {
        Self::new()
    }
}

impl Screen {
    /// On stderr; ANSI redraws when it is a terminal.
    pub(crate) fn new() -> Self {
        Screen {
            tty: std::io::stderr().is_terminal(),
            drawn: 0,
            last_key: String::new(),
        }
    }

    /// Show the block. `key` is what must change for a non-terminal to print it again.
    pub(crate) fn show(&mut self, lines: &[String], key: &str) {
        let mut err = std::io::stderr().lock();
        if self.tty {
            let mut s = String::new();
            if self.drawn > 0 {
                s.push_str(&format!("\x1b[{}F", self.drawn));
            }
            for l in lines {
                s.push_str("\x1b[2K");
                s.push_str(l);
                s.push('\n');
            }
            s.push_str("\x1b[J");
            let _ = err.write_all(s.as_bytes());
            self.drawn = lines.len();
        } else if key != self.last_key {
            // Plain log lines: the coverage and the instruction (the last two lines).
            for l in &lines[lines.len().saturating_sub(2)..] {
                let _ = writeln!(err, "{}", l.trim_start());
            }
        }
        let _ = err.flush();
        self.last_key = key.to_string();
    }

    /// A line that stays (above the block on a terminal).
    pub(crate) fn event(&mut self, line: &str) {
        let mut err = std::io::stderr().lock();
        if self.tty && self.drawn > 0 {
            let _ = write!(err, "\x1b[{}F\x1b[J", self.drawn);
            self.drawn = 0;
        }
        let _ = writeln!(err, "{line}");
        let _ = err.flush();
    }
}

/// The instruction from the current to the target distance, and whether the rig is there.
fn guidance(current: Option<f64>, target: Option<f64>, tol: f64) -> (String, bool) {
    match (current, target) {
        (_, None) => ("coverage complete — fitting".into(), true),
        (None, Some(t)) => (
            format!("waiting for ranges from every sensor (then move to ~{t:.2} m)"),
            false,
        ),
        (Some(c), Some(t)) => {
            let diff = t - c;
            if diff.abs() <= tol {
                (format!("hold the rig still at ~{t:.2} m"), true)
            } else {
                let cm = (diff.abs() * 100.0).round().max(1.0);
                let verb = if diff > 0.0 { "raise" } else { "lower" };
                (format!("{verb} the rig ~{cm:.0} cm (to ~{t:.2} m)"), false)
            }
        }
    }
}

#[allow(clippy::too_many_arguments)]
/// The block's lines and the key whose change makes a non-terminal print it again.
pub(super) fn draw(
    specs: &[(String, PadSpec)],
    status: &[SensorStatus],
    ds: &[Option<f64>],
    coverage: &Coverage,
    mean_d: Option<f64>,
    target: Option<f64>,
    tol: f64,
    elapsed_s: f64,
) -> (Vec<String>, String) {
    let mut lines = vec![format!(
        "ToF calibration: {}/{} samples, {:.0} s",
        coverage.len(),
        coverage.needed(),
        elapsed_s
    )];
    let mut missing = None;
    for (k, ((color, _), st)) in specs.iter().zip(status).enumerate() {
        let d = ds[k].map_or("  no range".into(), |d| format!("d {d:.3} m"));
        let pad = match &st.pad {
            Some(Ok(p)) => format!("pad found  ({:6.1}, {:6.1}) px", p.centroid.x, p.centroid.y),
            Some(Err(m)) => {
                missing.get_or_insert((k + 1, miss_reason(m)));
                format!("no pad: {:<24}", miss_reason(m))
            }
            None => format!("{:<34}", "no frame yet"),
        };
        let still = if st.lost {
            "LOST"
        } else if st.still {
            "still"
        } else {
            "moving"
        };
        lines.push(format!(
            "  sensor {} {:<7} {pad}  {d}  {still}",
            k + 1,
            color
        ));
    }
    lines.push(format!(
        "  coverage {}   now {}",
        coverage.bar(),
        mean_d.map_or("—".into(), |d| format!("{d:.2} m"))
    ));
    let (mut next, at_target) = guidance(mean_d, target, tol);
    if at_target && target.is_some() {
        if let Some((s, why)) = missing {
            next = format!("sensor {s}: pad not found ({why}) — check its pad and the lighting");
        } else if status.iter().any(|s| !s.still) {
            next = format!("{next} (settling)");
        }
    }
    lines.push(format!("  next: {next}"));
    let key = format!("{} {next}", coverage.len());
    (lines, key)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn guidance_says_which_way_and_how_far() {
        let (g, at) = guidance(Some(0.50), Some(0.60), 0.0125);
        assert_eq!(g, "raise the rig ~10 cm (to ~0.60 m)");
        assert!(!at);
        let (g, _) = guidance(Some(1.00), Some(0.95), 0.0125);
        assert_eq!(g, "lower the rig ~5 cm (to ~0.95 m)");
        let (g, at) = guidance(Some(0.955), Some(0.95), 0.0125);
        assert!(at && g.starts_with("hold the rig still"), "{g}");
        assert!(guidance(Some(1.0), None, 0.01).0.contains("complete"));
    }
}
