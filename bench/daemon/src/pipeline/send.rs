//! The gate and send stages, on the bridge thread: each estimated frame is judged by the one
//! target gate (`crate::gate`: mode, staleness, coasting, degradation, finiteness), handed to
//! the MAVLink stream, timed and recorded; the output, the vehicle state and the link are
//! watched for health events. Nothing leaves once the pipeline is stopping, nor while a run-clock
//! step is held. No paper equations.

use super::estimate::Estimated;
use super::stats::Stats;
use super::{record, PipelineConfig, RecordTx};
use crate::gate::{GateConfig, Refusal, TargetGate};
use crate::health::{HealthKind, HealthLog, LinkWatch};
use crate::target_stream::TargetStream;
use crhf_bridge::runner::SubmitOutcome;
use crhf_bridge::{Degradation, Suppressed};
use crhf_clock::SharedClock;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{mpsc, Arc};
use std::thread::JoinHandle;

/// The MAVLink output: the stream and the gate in front of it.
pub(super) struct Output {
    stream: TargetStream,
    gate: TargetGate,
}

/// Open the `[mavlink]` output, if configured: its address and links parsed once, here, where the
/// config strings arrive (a bad address fails the run before any device starts); a recorded run
/// gets RUN/mavlink.tlog.
pub(super) fn connect(cfg: &PipelineConfig) -> anyhow::Result<Option<Output>> {
    let Some(m) = &cfg.mavlink else {
        return Ok(None);
    };
    let addresses = m.link_addresses()?;
    anyhow::ensure!(
        !addresses.is_empty(),
        "[mavlink] address (or links) is not set"
    );
    // A recorded run keeps every frame sent and received (docs/mavlink.md, "Telemetry log").
    let tlog = cfg.record.as_ref().map(|(dir, _)| dir.join("mavlink.tlog"));
    let mut stream =
        TargetStream::connect_links(&addresses, m.profile, m, cfg.clock.clone(), tlog.as_deref())?;
    stream.set_tag_size(Some(cfg.tag.size_m));
    Ok(Some(Output {
        stream,
        gate: TargetGate::new(GateConfig::new(m, &cfg.opts).with_residuals(
            cfg.calib.camera,
            cfg.tag.size_m,
            cfg.gate,
        )),
    }))
}

/// Start the bridge thread: every estimate from `estimates` through the gate to the stream
/// until the estimator ends; returns the stream's summary line (`None`: no MAVLink output).
pub(super) fn spawn(
    output: Option<Output>,
    estimates: mpsc::Receiver<Estimated>,
    sending: Arc<AtomicBool>,
    stats: Arc<Stats>,
    clock: SharedClock,
    rec: RecordTx,
) -> std::io::Result<JoinHandle<Option<String>>> {
    std::thread::Builder::new()
        .name("bridge".into())
        .spawn(move || {
            let Some(output) = output else {
                for _ in estimates.iter() {}
                return None;
            };
            let mut sender = Sender {
                output,
                stats,
                clock,
                rec,
                health: OutputHealth::default(),
                vehicle_stale: false,
                link: LinkWatch::default(),
            };
            for m in estimates.iter() {
                sender.frame(&m, &sending);
            }
            Some(sender.output.stream.stats().to_string())
        })
}

/// The bridge thread's state.
struct Sender {
    output: Output,
    stats: Arc<Stats>,
    clock: SharedClock,
    rec: RecordTx,
    health: OutputHealth,
    /// The bridge refused for want of vehicle state and no target went out since.
    vehicle_stale: bool,
    link: LinkWatch,
}

impl Sender {
    /// One estimated frame: held back (stopping, clock step), refused by the gate, or sent.
    fn frame(&mut self, m: &Estimated, sending: &AtomicBool) {
        let stats = &*self.stats;
        let e = &m.est;
        if !sending.load(Ordering::SeqCst) {
            self.output.gate.observe(e);
            stats.at_stop.fetch_add(1, Ordering::Relaxed);
            return;
        }
        let now = self.clock.now_s();
        // Checked here too (not only by the watch task): a target stamped after a step must not
        // slip out before the watch's next tick.
        if stats.clock_holding(now) {
            self.output.gate.observe(e);
            stats.suppressed.fetch_add(1, Ordering::Relaxed);
            return;
        }
        let sent_before = stats.sent.load(Ordering::Relaxed);
        let judged = self.output.gate.judge(e, now);
        let state = judged.target.as_ref().map(|t| t.degradation);
        self.health.report(now, m.frame, state, &stats.health);
        if let Err(Refusal::Stale { .. }) = judged.verdict {
            stats.stale.fetch_add(1, Ordering::Relaxed);
            return;
        }
        let te = judged.for_bridge(e);
        match self.output.stream.send_estimate(&te, now) {
            SubmitOutcome::Sent { .. } => {
                let t_sent = self.clock.now_s();
                stats.count_sent(m.frame, t_sent, t_sent - te.capture_t_s);
                if let Some(tx) = &self.rec {
                    let _ = tx.send(record::target(
                        te.capture_t_s,
                        t_sent,
                        m.frame,
                        te.degradation,
                        &te.tag_in_camera,
                        te.range_m,
                    ));
                }
            }
            SubmitOutcome::Suppressed(why) => {
                stats.suppressed.fetch_add(1, Ordering::Relaxed);
                if let Suppressed::NoVehicleState(e) = &why {
                    if !self.vehicle_stale {
                        stats.health.push_at(
                            now,
                            "vehicle",
                            HealthKind::Invalid,
                            format!("{e}: nothing sent"),
                        );
                        self.vehicle_stale = true;
                    }
                }
            }
        }
        if self.vehicle_stale && stats.sent.load(Ordering::Relaxed) > sent_before {
            stats.health.push_at(
                now,
                "vehicle",
                HealthKind::Recovered,
                "fresh vehicle state: targets again".into(),
            );
            self.vehicle_stale = false;
        }
        self.link
            .check(now, &self.output.stream.stats().bridge, &stats.health);
    }
}

/// The output state last reported: `None` before the first frame; then the degradation of the
/// frame's candidate target (`None`: no valid pose).
#[derive(Default)]
struct OutputHealth(Option<Option<Degradation>>);

impl OutputHealth {
    /// A health event when frame `n`'s output state differs from the last one reported (the first
    /// state of the run is only news when it is not nominal).
    fn report(&mut self, now: f64, n: u64, state: Option<Degradation>, health: &HealthLog) {
        if self.0 == Some(state) {
            return;
        }
        let (kind, detail) = match state {
            None => (
                HealthKind::Invalid,
                "no valid pose: nothing sent".to_string(),
            ),
            Some(Degradation::Nominal) => (HealthKind::Recovered, "nominal".to_string()),
            Some(d) => (HealthKind::Degraded, d.name().to_string()),
        };
        if self.0.is_some() || kind != HealthKind::Recovered {
            health.push_at(now, "output", kind, format!("frame {n}: {detail}"));
        }
        self.0 = Some(state);
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn output_changes_are_health_events_and_a_nominal_start_is_not_news() {
        let log = HealthLog::default();
        let mut h = OutputHealth::default();
        h.report(0.0, 0, Some(Degradation::Nominal), &log);
        h.report(0.1, 1, Some(Degradation::Nominal), &log);
        h.report(0.2, 2, Some(Degradation::Coasting), &log);
        h.report(0.3, 3, None, &log);
        h.report(0.4, 4, None, &log);
        h.report(0.5, 5, Some(Degradation::Nominal), &log);
        let got: Vec<(String, &str)> = log
            .events()
            .iter()
            .map(|e| (e.detail.clone(), e.kind.name()))
            .collect();
        assert_eq!(
            got,
            [
                ("frame 2: coasting".to_string(), "degraded"),
                (
                    "frame 3: no valid pose: nothing sent".to_string(),
                    "invalid"
                ),
                ("frame 5: nominal".to_string(), "recovered"),
            ]
        );
        let mut bad_start = OutputHealth::default();
        let log = HealthLog::default();
        bad_start.report(0.0, 0, None, &log);
        assert_eq!(log.events().len(), 1);
    }
}
