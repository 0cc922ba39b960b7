//! The ToF latency, estimated while the daemon runs (docs/daemon.md, "ToF latency"): a ToF
//! reading is stamped when its bytes arrive, some milliseconds after the sensor measured; on a
//! heaving deck that shows as a range error of speed × latency. Every few seconds the readings
//! as they arrived are compared with what the camera alone predicts each sensor reads (its beam
//! on the ATDA tag plane of each frame, and where `tof_footprint_deg` is told, its footprint's
//! return over the frame's reflectance) — `crhf_estimator::time_offset`, the same estimate as
//! `crhf replay` — on a worker thread, and a significant estimate is taken off every later
//! reading's stamp (`AlignState::shift_s`). No paper equations.

use super::align::SharedAlign;
use super::stats::lock;
use crhf_estimator::apriltag::FootprintSamples;
use crhf_estimator::crhf::RigSensor;
use crhf_estimator::footprint::{expected_ranges, rig_cones};
use crhf_estimator::time_offset::{estimate_lag, LagChannel, LagEstimate, LagOptions};
use nalgebra::Vector3;
use std::collections::VecDeque;
use std::sync::mpsc;

/// What the daemon does about the ToF latency (bench.toml `tof_latency`).
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub enum TofLatencyMode {
    /// Take the ToF calibration's latency (calib.toml `[tof_latency]`) off every stamp, and an
    /// online estimate joined with it where the two agree; an estimate that disagrees, or any
    /// estimate without a calibration latency, is only said. The default: a measured latency is
    /// applied, an uncorroborated estimate (one came out 14.9 ± 2.0 ms on a profile of holds and
    /// ramps with none) never is.
    #[default]
    Calibration,
    /// Estimate it and say so (log, report); take nothing off the stamps.
    Log,
    /// Estimate it and take a significant estimate off every later stamp.
    Apply,
    /// Take this latency (s) off every stamp; the estimate is still made and logged.
    Fixed(f64),
}

impl<'de> serde::Deserialize<'de> for TofLatencyMode {
    fn deserialize<D: serde::Deserializer<'de>>(d: D) -> Result<Self, D::Error> {
        #[derive(serde::Deserialize)]
        #[serde(untagged)]
        enum Raw {
            Word(String),
            Ms(f64),
        }
        match Raw::deserialize(d)? {
            Raw::Word(w) if w == "calibration" => Ok(Self::Calibration),
            Raw::Word(w) if w == "log" => Ok(Self::Log),
            Raw::Word(w) if w == "apply" => Ok(Self::Apply),
            Raw::Word(w) => Err(serde::de::Error::custom(format!(
                "{w:?}: expected \"calibration\", \"log\", \"apply\" or a latency in milliseconds"
            ))),
            Raw::Ms(ms) if ms.is_finite() && (0.0..=500.0).contains(&ms) => {
                Ok(Self::Fixed(ms / 1000.0))
            }
            Raw::Ms(ms) => Err(serde::de::Error::custom(format!(
                "{ms} ms: a ToF latency is 0 to 500 ms"
            ))),
        }
    }
}

/// Seconds of history an estimate looks at.
pub(super) const WINDOW_S: f64 = 30.0;
/// Seconds between estimates (of frame time).
pub(super) const EVERY_S: f64 = 5.0;
/// An estimate is applied when it moves the shift by at least this (s) …
pub(super) const MIN_CHANGE_S: f64 = 0.001;
/// … and lies beyond this many of its standard errors from zero (as `crhf replay`).
pub(super) const SIGMAS: f64 = 3.0;

/// The camera-predicted ranges of recent frames, and the worker estimating the lag.
pub(super) struct LatencyTracker {
    rig: Vec<RigSensor>,
    /// Each sensor's footprint cone (empty: ranges on the beam axis).
    rays: Vec<Vec<Vector3<f64>>>,
    reference: Vec<VecDeque<(f64, f64)>>,
    next_s: Option<f64>,
    busy: bool,
    jobs: mpsc::Sender<Vec<LagChannel>>,
    results: mpsc::Receiver<Option<LagEstimate>>,
    /// The latency taken off the stamps now (s).
    pub(super) applied_s: f64,
    mode: TofLatencyMode,
    /// The last estimate made.
    pub(super) last: Option<LagEstimate>,
    /// The estimate last logged without applying it.
    last_said: Option<f64>,
    /// The ToF calibration's latency and its standard error (s), applied while no estimate is
    /// significant, joined with one that agrees.
    calibrated: Option<(f64, Option<f64>)>,
}

/// The shift before any estimate: the fixed latency; in `"apply"` and `"calibration"` mode the
/// calibration's.
fn initial_shift(mode: TofLatencyMode, calibrated: Option<(f64, Option<f64>)>) -> f64 {
    match mode {
        TofLatencyMode::Fixed(s) => s,
        TofLatencyMode::Apply | TofLatencyMode::Calibration => calibrated.map_or(0.0, |c| c.0),
        TofLatencyMode::Log => 0.0,
    }
}

/// What `"calibration"` mode takes off the stamps after `est`: the estimate joined with the
/// calibration's where the two agree (`time_offset::join_prior`; `true`), else the
/// calibration's (`false`); `None` without one (nothing is applied).
fn calibration_target(
    est: &LagEstimate,
    calibrated: Option<(f64, Option<f64>)>,
) -> Option<(f64, bool)> {
    let c = calibrated?;
    Some(
        crhf_estimator::time_offset::join_prior((est.lag_s, est.std_error_s), c)
            .map_or((c.0, false), |j| (j.0, true)),
    )
}

/// What `"apply"` mode takes off the stamps after `est`: a significant estimate (beyond
/// [`SIGMAS`] standard errors from zero), joined with the calibration's where the two agree
/// (`time_offset::join_prior`, as `crhf replay` does), else the calibration's latency, else
/// nothing.
fn apply_target(est: &LagEstimate, calibrated: Option<(f64, Option<f64>)>) -> f64 {
    if est.lag_s.abs() >= SIGMAS * est.std_error_s {
        calibrated
            .and_then(|c| crhf_estimator::time_offset::join_prior((est.lag_s, est.std_error_s), c))
            .map_or(est.lag_s, |j| j.0)
    } else {
        calibrated.map_or(0.0, |c| c.0)
    }
}

impl LatencyTracker {
    /// A tracker for `rig`'s beams (the calibrated rig the estimator uses), each a cone of
    /// `footprint_deg` (0: a ray), doing what `mode` says with its estimates; a fixed latency
    /// is applied to `align` at once, and so, in `"apply"` mode, is the latency the ToF
    /// calibration took off its own stamps (`calibrated`, calib.toml `[tof_latency]`, with its
    /// standard error) until the run's motion tells one.
    pub(super) fn new(
        rig: Vec<RigSensor>,
        footprint_deg: f64,
        mode: TofLatencyMode,
        calibrated: Option<(f64, Option<f64>)>,
        align: &SharedAlign,
    ) -> Self {
        let applied_s = initial_shift(mode, calibrated);
        if let Some((c, _)) = calibrated {
            tracing::info!(
                "ToF latency from the calibration (calib.toml [tof_latency]) {:.1} ms; applied {:.1} ms until the run's motion tells it",
                c * 1e3,
                applied_s * 1e3
            );
        }
        lock(align).shift_s = applied_s;
        let (jtx, jrx) = mpsc::channel::<Vec<LagChannel>>();
        let (rtx, rrx) = mpsc::channel();
        // The search costs milliseconds: off the estimator's thread, which must not stall.
        let _ = std::thread::Builder::new()
            .name("tof-latency".into())
            .spawn(move || {
                for ch in jrx {
                    if rtx.send(estimate_lag(&ch, &LagOptions::default())).is_err() {
                        break;
                    }
                }
            });
        LatencyTracker {
            rays: rig_cones(&rig, footprint_deg),
            reference: vec![VecDeque::new(); rig.len()],
            rig,
            next_s: None,
            busy: false,
            jobs: jtx,
            results: rrx,
            applied_s,
            mode,
            calibrated,
            last: None,
            last_said: None,
        }
    }

    /// The frame captured at `t_s`, with its camera-only tag pose `atda` (the library's pose of
    /// the raw detection) and the reflectance under each beam's footprint (`footprint`, where
    /// the detect stage sampled it): remember the ranges it predicts; collect a finished
    /// estimate (applying it to `align` when the mode says so) and start the next when due.
    /// Returns what to log.
    pub(super) fn observe(
        &mut self,
        t_s: f64,
        atda: Option<&crhf_estimator::Pose>,
        footprint: Option<&FootprintSamples>,
        align: &SharedAlign,
    ) -> Option<String> {
        if let Some(p) = atda {
            let expected = expected_ranges(p, &self.rig, &self.rays, footprint);
            for (q, r) in self.reference.iter_mut().zip(expected) {
                if let Some(r) = r {
                    q.push_back((t_s, r));
                }
            }
        }
        for q in &mut self.reference {
            while q.front().is_some_and(|f| f.0 < t_s - WINDOW_S) {
                q.pop_front();
            }
        }
        let mut said = None;
        if let Ok(r) = self.results.try_recv() {
            self.busy = false;
            if let Some(est) = r {
                self.last = Some(est);
                // What to take off now, or why nothing changes (said once per estimate moved).
                let (target, why_not) = match self.mode {
                    TofLatencyMode::Apply => (Some(apply_target(&est, self.calibrated)), None),
                    TofLatencyMode::Calibration => match calibration_target(&est, self.calibrated)
                    {
                        Some((t, true)) => (Some(t), None),
                        Some((c, false)) => (
                            None,
                            Some(format!(
                                "tof_latency = \"calibration\": it disagrees with the calibration's {:.1} ms",
                                c * 1e3
                            )),
                        ),
                        None => (
                            None,
                            Some("tof_latency = \"calibration\": calib.toml has none".into()),
                        ),
                    },
                    TofLatencyMode::Fixed(_) => (None, Some("tof_latency = a fixed value".into())),
                    TofLatencyMode::Log => (None, Some("tof_latency = \"log\"".into())),
                };
                if let Some(target) = target {
                    if (target - self.applied_s).abs() >= MIN_CHANGE_S {
                        self.applied_s = target;
                        lock(align).shift_s = target;
                        said = Some(format!(
                            "ToF latency estimated {:.1} ms (± {:.1} ms, {} samples), applied {:.1} ms",
                            est.lag_s * 1e3,
                            est.std_error_s * 1e3,
                            est.samples,
                            target * 1e3
                        ));
                    }
                } else if self
                    .last_said
                    .is_none_or(|l| (l - est.lag_s).abs() >= MIN_CHANGE_S)
                {
                    self.last_said = Some(est.lag_s);
                    said = Some(format!(
                        "ToF latency estimated {:.1} ms (± {:.1} ms, {} samples), not applied ({}; applied {:.1} ms)",
                        est.lag_s * 1e3,
                        est.std_error_s * 1e3,
                        est.samples,
                        why_not.unwrap_or_default(),
                        self.applied_s * 1e3
                    ));
                }
            }
        }
        let due = *self.next_s.get_or_insert(t_s + EVERY_S);
        if t_s >= due && !self.busy {
            self.next_s = Some(t_s + EVERY_S);
            let measured = lock(align).arrivals(t_s - WINDOW_S - 0.2);
            let channels: Vec<LagChannel> = self
                .reference
                .iter()
                .zip(measured)
                .map(|(r, m)| LagChannel {
                    reference: r.iter().copied().collect(),
                    measured: m,
                })
                .collect();
            self.busy = self.jobs.send(channels).is_ok();
        }
        said
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn est(lag_ms: f64, se_ms: f64) -> LagEstimate {
        LagEstimate {
            lag_s: lag_ms / 1e3,
            std_error_s: se_ms / 1e3,
            rms_m: 0.001,
            samples: 100,
        }
    }

    #[test]
    fn apply_mode_starts_from_the_calibrations_latency_and_keeps_it_while_the_run_cannot_tell() {
        let cal = Some((0.0203, Some(0.0006)));
        assert_eq!(initial_shift(TofLatencyMode::Apply, cal), 0.0203);
        assert_eq!(initial_shift(TofLatencyMode::Apply, None), 0.0);
        assert_eq!(
            initial_shift(TofLatencyMode::Log, cal),
            0.0,
            "log applies nothing"
        );
        assert_eq!(initial_shift(TofLatencyMode::Fixed(0.012), cal), 0.012);
        // A significant estimate that agrees is joined (inverse-variance); one that does not
        // wins alone; one not told from zero leaves the calibration's.
        let j = apply_target(&est(19.0, 0.6), cal);
        assert!((j - 0.01965).abs() < 1e-9, "{j}");
        assert_eq!(apply_target(&est(19.0, 0.6), Some((0.0203, None))), 0.019);
        assert_eq!(apply_target(&est(14.0, 0.5), cal), 0.014);
        assert_eq!(apply_target(&est(4.0, 2.0), cal), 0.0203);
        assert_eq!(apply_target(&est(4.0, 2.0), None), 0.0);
    }

    #[test]
    fn calibration_mode_applies_the_calibrations_latency_and_only_estimates_that_agree() {
        let cal = Some((0.0203, Some(0.0006)));
        assert_eq!(TofLatencyMode::default(), TofLatencyMode::Calibration);
        assert_eq!(initial_shift(TofLatencyMode::Calibration, cal), 0.0203);
        assert_eq!(initial_shift(TofLatencyMode::Calibration, None), 0.0);
        let (j, joined) = calibration_target(&est(19.0, 0.6), cal).unwrap();
        assert!(joined && (j - 0.01965).abs() < 1e-9, "{j}");
        // An estimate far from the calibration's (14.9 ± 2.0 ms where a profile tells a lag
        // poorly) is not taken; without a calibration latency none is.
        assert_eq!(
            calibration_target(&est(10.0, 1.0), cal),
            Some((0.0203, false))
        );
        assert_eq!(calibration_target(&est(14.9, 2.0), None), None);
    }

    #[derive(serde::Deserialize)]
    struct Cfg {
        tof_latency: TofLatencyMode,
    }

    fn parse(v: &str) -> Result<TofLatencyMode, String> {
        toml::from_str::<Cfg>(&format!("tof_latency = {v}"))
            .map(|c| c.tof_latency)
            .map_err(|e| e.to_string())
    }

    #[test]
    fn tof_latency_is_log_apply_or_milliseconds() {
        assert_eq!(parse("\"calibration\""), Ok(TofLatencyMode::Calibration));
        assert_eq!(parse("\"log\""), Ok(TofLatencyMode::Log));
        assert_eq!(parse("\"apply\""), Ok(TofLatencyMode::Apply));
        assert_eq!(parse("20"), Ok(TofLatencyMode::Fixed(0.020)));
        assert_eq!(parse("12.5"), Ok(TofLatencyMode::Fixed(0.0125)));
        assert!(parse("\"auto\"").unwrap_err().contains("expected"));
        assert!(parse("-3").unwrap_err().contains("0 to 500 ms"));
        assert!(parse("nan").is_err());
    }
}
