//! The record stage: the run directory started before anything else (a run that cannot be
//! recorded should not start), and the rows the other stages hand the recorder thread — each
//! estimated frame with its poses, each target sent. No paper equations.

use super::PipelineConfig;
use crate::recorder::{Record, Recorder};
use crhf_bridge::Degradation;
use crhf_estimator::frame::FrameEstimate;
use crhf_estimator::{Image, Pose};
use crhf_runs::rundir::{pose_fields, FrameRow};

/// Create the recording, with the calib.toml and estimator.toml it replays with (`None`: the
/// run is not recorded).
pub(super) fn start(cfg: &PipelineConfig) -> anyhow::Result<Option<Recorder>> {
    let Some((dir, frames)) = &cfg.record else {
        return Ok(None);
    };
    let r = Recorder::start(dir, &cfg.meta, *frames)?;
    if let Some(cf) = &cfg.calib_file {
        cf.save(&dir.join("calib.toml"))?;
    }
    crhf_runs::rundir::write_toml(&dir.join("estimator.toml"), &cfg.opts)?;
    Ok(Some(r))
}

/// With `cfg.live_view`, the live view's tee in front of the recorder: the stages send to the
/// returned sender, the recorder still gets every record (`crate::live_view`).
pub(super) fn live_view(
    cfg: &PipelineConfig,
    rec: Option<std::sync::mpsc::Sender<Record>>,
) -> anyhow::Result<(
    Option<std::sync::mpsc::Sender<Record>>,
    Option<crate::live_view::LiveView>,
)> {
    let Some(listen) = &cfg.live_view else {
        return Ok((rec, None));
    };
    let scene = crate::live_view::LiveScene {
        calib: cfg.calib.clone(),
        sensors: cfg
            .meta
            .rig
            .as_ref()
            .map(|r| r.sensors.clone())
            .unwrap_or_default(),
        tag: (cfg.tag.id, cfg.tag.size_m),
    };
    let (tx, view) = crate::live_view::start(listen, scene, rec)?;
    Ok((Some(tx), Some(view)))
}

/// Frame `n` at `t_s` as recorded: its image and its poses.csv rows (one per method), so
/// `crhf replay RUN` estimates the same frame again.
pub(super) fn frame(n: u64, t_s: f64, image: Image, e: &FrameEstimate) -> Record {
    let row = FrameRow {
        frame: n,
        t_s,
        file: format!("frames/{n:06}.png"),
    };
    let poses = crhf_runs::replay::pose_rows(&row, e).to_vec();
    Record::Frame {
        frame: n,
        t_s,
        image: Box::new(image),
        poses,
    }
}

/// One mavlink.csv row: what went on the wire for frame `n`, captured at `t_capture_s`, sent at
/// `t_sent_s`.
pub(super) fn target(
    t_capture_s: f64,
    t_sent_s: f64,
    n: u64,
    degradation: Degradation,
    pose: &Pose,
    range_m: Option<f64>,
) -> Record {
    Record::Mavlink(format!(
        "{t_capture_s:.6},{t_sent_s:.6},{n},{},{},{}",
        degradation.name(),
        pose_fields(pose),
        range_m.map(|r| format!("{r:.4}")).unwrap_or_default()
    ))
}
