//! The detect stage: the AprilTag detector on its own thread, taking the newest frame from the
//! capture slot (overlapping the wait for the previous frame's ranges and its solve), and the
//! corner gate that drops a detection jumping off its track (a corrupt image) before the
//! estimator's tracker sees it. No paper equations.

use super::capture::FrameSlot;
use super::stats::Stats;
use crate::health::{CornerGate, HealthKind, JumpVerdict};
use crhf_clock::SharedClock;
use crhf_devices::CapturedFrame;
use crhf_estimator::apriltag::{Detector, DetectorOptions, TagDetection};
use crhf_estimator::frame::TagSpec;
use crhf_estimator::roi::TagFinder;
use std::sync::mpsc;
use std::time::{Duration, Instant};

/// The tracked tag in one image: best decision margin among detections with its id, else
/// placed from the pad's other tags through `cam` (as replay).
pub fn detect_tag(
    det: &mut Detector,
    img: &crhf_estimator::Image,
    tag: &TagSpec,
    cam: &crhf_estimator::CameraModel,
) -> Option<TagDetection> {
    crhf_estimator::pad::main_detection(det.detect(img), tag, cam)
}

/// The tracked tag found by `finder` in a frame captured at `t_s` (`[estimator.detector]
/// mode`: the whole frame, or a window around the tracked corners; every tag of the pad):
/// `TagFinder::find_main`.
pub fn find_tag(
    finder: &mut TagFinder,
    img: &crhf_estimator::Image,
    t_s: f64,
    tag: &TagSpec,
) -> Option<TagDetection> {
    finder.find_main(img, t_s, tag)
}

/// One detected frame: number, frame, the tag's detection, the time detection took.
pub(super) type Detected = (u64, CapturedFrame, Option<TagDetection>, Duration);

/// The detector loop: frames from `latest` until it closes, detections to `out` in frame order.
/// The detector is created here, on the thread that uses it (docs/architecture.md, step 3);
/// luma is taken from the frame here too, so the estimator never waits on a conversion.
pub(super) fn run_detector(
    latest: &FrameSlot,
    tag: &TagSpec,
    opts: &DetectorOptions,
    lens: crhf_estimator::CameraModel,
    probe: Option<crhf_estimator::roi::FootprintProbe>,
    out: mpsc::SyncSender<Detected>,
) -> anyhow::Result<()> {
    let mut finder = TagFinder::new(&tag.family, opts)?
        .with_lens(lens)
        .with_footprint(probe);
    let mut wrong_tag = crate::tag_check::WrongTag::new(&tag.family, tag.ids());
    while let Some((n, f)) = latest.take() {
        let t0 = Instant::now();
        // The capture time as frames.csv stores it: a replay predicts the same windows.
        let d = find_tag(&mut finder, &f.image, super::q6(f.t_s), tag);
        let mut seen = finder.others().to_vec();
        seen.extend(d.clone());
        if let Some(w) = wrong_tag.observe(f.t_s, &seen) {
            tracing::warn!("{w}");
        }
        if out.send((n, f, d, t0.elapsed())).is_err() {
            break;
        }
    }
    Ok(())
}

/// The corner gate with the health events it raises (dropping, back on track, re-anchored).
#[derive(Default)]
pub(super) struct Screen {
    gate: CornerGate,
    dropping: bool,
}

impl Screen {
    /// Frame `n` at `t`: its detection if the corners stay on their track, else `None`.
    pub(super) fn check(
        &mut self,
        n: u64,
        t: f64,
        det: Option<TagDetection>,
        tag_size_m: f64,
        stats: &Stats,
        clock: &SharedClock,
    ) -> Option<TagDetection> {
        let d = det?;
        // A main tag placed from its pad's other tags is gated on the largest tag seen (its
        // own corners, its own size); the gate starts a new track when the tag it follows
        // changes.
        let (id, corners, size) = match d
            .pad
            .as_deref()
            .and_then(|p| crhf_estimator::pad::largest(p))
        {
            Some((t, c)) => (t.id, *c, t.size_m),
            None => (d.id, d.corners, tag_size_m),
        };
        match self.gate.check(t, id, &corners, size) {
            JumpVerdict::Accepted => {
                if self.dropping {
                    stats.health.push(
                        clock,
                        "camera",
                        HealthKind::Recovered,
                        format!("frame {n}: tag corners on their track again"),
                    );
                    self.dropping = false;
                }
                Some(d)
            }
            JumpVerdict::Refused { off_px, gate_px } => {
                stats.health.push(clock, "camera", HealthKind::Degraded, format!("frame {n}: tag corners {off_px:.0} px off their track (gate {gate_px:.0} px): corrupt image, detection dropped"));
                self.dropping = true;
                None
            }
            JumpVerdict::Reanchored(k) => {
                stats.health.push(
                    clock,
                    "camera",
                    HealthKind::Recovered,
                    format!("frame {n}: tag track re-anchored after {k} dropped detections"),
                );
                self.dropping = false;
                Some(d)
            }
        }
    }
}
