//! The Foxglove channels of a run, one per topic of docs/foxglove.md's table, on one
//! [`foxglove::Context`]: the MCAP export, the recorder and the live view all log through this
//! struct, so a recording and the live stream carry the same topics, schemas and fields.
//!
//! Log times are the sample's capture time in nanoseconds since the run's start
//! (docs/conventions.md, "Time"); every message's own `timestamp` field is the same instant.

use crate::rundir::{PoseRow, RangeRow, SensorSpec};
use crhf_estimator::{CameraModel, Pose};
use foxglove::messages::{
    self as fm, CameraCalibration, CompressedImage, FrameTransform, FrameTransforms,
    ImageAnnotations, Log, PoseInFrame, Timestamp,
};
use foxglove::{Channel, Context, RawChannel, Schema};
use std::sync::Arc;

/// Frame id of the camera (every pose is in it).
pub const CAMERA_FRAME: &str = "camera";
/// Frame id of the tag (child of the camera in `/tf`, at the fused pose).
pub const TAG_FRAME: &str = "tag";

/// The topics and their schema names, in the order of the issue's table (what layouts bind to).
pub const TOPICS: [(&str, &str); 12] = [
    ("/camera/image", "foxglove.CompressedImage"),
    ("/camera/calibration", "foxglove.CameraCalibration"),
    ("/camera/annotations", "foxglove.ImageAnnotations"),
    ("/pose/crhf", "foxglove.PoseInFrame"),
    ("/pose/atda", "foxglove.PoseInFrame"),
    ("/pose/fused", "foxglove.PoseInFrame"),
    ("/truth", "foxglove.PoseInFrame"),
    ("/tf", "foxglove.FrameTransforms"),
    ("/tof", "crhf.TofReading"),
    ("/platform", "crhf.Platform"),
    ("/mavlink/landing_target", "crhf.LandingTarget"),
    ("/log", "foxglove.Log"),
];

/// JSON schema of `/tof`.
const TOF_SCHEMA: &str = r#"{"type":"object","properties":{"t_s":{"type":"number"},"sensor":{"type":"integer"},"d_m":{"type":["number","null"]},"strength":{"type":["number","null"]}}}"#;
/// JSON schema of `/platform`.
const PLATFORM_SCHEMA: &str = r#"{"type":"object","properties":{"t_s":{"type":"number"},"state":{"type":"string"},"legs_m":{"type":"array","items":{"type":"number"}},"fk":{"type":"object"}}}"#;
/// JSON schema of `/mavlink/landing_target`.
const TARGET_SCHEMA: &str = r#"{"type":"object","properties":{"t_capture_s":{"type":"number"},"t_sent_s":{"type":"number"},"frame":{"type":"integer"},"degradation":{"type":"string"},"x_m":{"type":"number"},"y_m":{"type":"number"},"z_m":{"type":"number"},"qw":{"type":"number"},"qx":{"type":"number"},"qy":{"type":"number"},"qz":{"type":"number"},"range_m":{"type":["number","null"]}}}"#;

/// Nanoseconds since the run's start for `t_s` seconds (negative or non-finite: 0).
pub fn nanos(t_s: f64) -> u64 {
    if t_s.is_finite() && t_s > 0.0 {
        (t_s * 1e9).round() as u64
    } else {
        0
    }
}

/// The message timestamp for `t_s` seconds since the run's start.
pub fn stamp(t_s: f64) -> Timestamp {
    let ns = nanos(t_s);
    Timestamp::new((ns / 1_000_000_000) as u32, (ns % 1_000_000_000) as u32)
}

/// A pose as Foxglove's `Pose` (quaternion x, y, z, w).
pub fn fox_pose(p: &Pose) -> fm::Pose {
    let t = p.translation.vector;
    let q = p.rotation.quaternion();
    fm::Pose {
        position: Some(fm::Vector3 {
            x: t.x,
            y: t.y,
            z: t.z,
        }),
        orientation: Some(fm::Quaternion {
            x: q.i,
            y: q.j,
            z: q.k,
            w: q.w,
        }),
    }
}

/// The camera's intrinsics as `foxglove.CameraCalibration` (plumb_bob, K, identity R, P = [K|0]).
pub fn camera_calibration(t_s: f64, c: &CameraModel) -> CameraCalibration {
    CameraCalibration {
        timestamp: Some(stamp(t_s)),
        frame_id: CAMERA_FRAME.into(),
        width: c.width,
        height: c.height,
        distortion_model: "plumb_bob".into(),
        d: c.dist.to_vec(),
        k: vec![c.fx, 0.0, c.cx, 0.0, c.fy, c.cy, 0.0, 0.0, 1.0],
        r: vec![1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0],
        p: vec![
            c.fx, 0.0, c.cx, 0.0, 0.0, c.fy, c.cy, 0.0, 0.0, 0.0, 1.0, 0.0,
        ],
    }
}

/// Severity of a `/log` entry.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum LogLevel {
    /// Informational (a mode back to nominal, the run's start).
    Info,
    /// A degradation.
    Warning,
    /// A fault.
    Error,
}

/// The channels of one run on one context.
pub struct RunChannels {
    image: Channel<CompressedImage>,
    calibration: Channel<CameraCalibration>,
    annotations: Channel<ImageAnnotations>,
    crhf: Channel<PoseInFrame>,
    atda: Channel<PoseInFrame>,
    fused: Channel<PoseInFrame>,
    truth: Channel<PoseInFrame>,
    tf: Channel<FrameTransforms>,
    tof: Arc<RawChannel>,
    platform: Arc<RawChannel>,
    target: Arc<RawChannel>,
    log: Channel<Log>,
}

fn json_channel(
    ctx: &Arc<Context>,
    topic: &str,
    name: &str,
    schema: &'static str,
) -> Result<Arc<RawChannel>, foxglove::FoxgloveError> {
    ctx.channel_builder(topic)
        .message_encoding("json")
        .schema(Schema::new(name, "jsonschema", schema.as_bytes()))
        .build_raw()
}

impl RunChannels {
    /// Advertise every topic of [`TOPICS`] on `ctx`.
    pub fn new(ctx: &Arc<Context>) -> Result<Self, foxglove::FoxgloveError> {
        Ok(Self {
            image: ctx.channel_builder(TOPICS[0].0).build(),
            calibration: ctx.channel_builder(TOPICS[1].0).build(),
            annotations: ctx.channel_builder(TOPICS[2].0).build(),
            crhf: ctx.channel_builder(TOPICS[3].0).build(),
            atda: ctx.channel_builder(TOPICS[4].0).build(),
            fused: ctx.channel_builder(TOPICS[5].0).build(),
            truth: ctx.channel_builder(TOPICS[6].0).build(),
            tf: ctx.channel_builder(TOPICS[7].0).build(),
            tof: json_channel(ctx, TOPICS[8].0, TOPICS[8].1, TOF_SCHEMA)?,
            platform: json_channel(ctx, TOPICS[9].0, TOPICS[9].1, PLATFORM_SCHEMA)?,
            target: json_channel(ctx, TOPICS[10].0, TOPICS[10].1, TARGET_SCHEMA)?,
            log: ctx.channel_builder(TOPICS[11].0).build(),
        })
    }

    /// True when someone listens to `/camera/image` (a live view encodes images only then).
    pub fn wants_images(&self) -> bool {
        self.image.has_sinks()
    }

    /// True when someone listens to `/camera/annotations`.
    pub fn wants_annotations(&self) -> bool {
        self.annotations.has_sinks()
    }

    /// One frame's image, already PNG- or JPEG-encoded (`format` "png" / "jpeg").
    pub fn image(&self, t_s: f64, data: Vec<u8>, format: &str) {
        self.image.log_with_time(
            &CompressedImage {
                timestamp: Some(stamp(t_s)),
                frame_id: CAMERA_FRAME.into(),
                data: data.into(),
                format: format.into(),
            },
            nanos(t_s),
        );
    }

    /// The intrinsics in use.
    pub fn calibration(&self, t_s: f64, c: &CameraModel) {
        self.calibration
            .log_with_time(&camera_calibration(t_s, c), nanos(t_s));
    }

    /// One frame's annotations (see [`super::annotate`]).
    pub fn annotations(&self, t_s: f64, a: &ImageAnnotations) {
        self.annotations.log_with_time(a, nanos(t_s));
    }

    /// A pose on `/pose/<method>` (`crhf`, `atda`, `fused`); other methods are ignored.
    pub fn pose(&self, method: &str, t_s: f64, p: &Pose) {
        let ch = match method {
            "crhf" => &self.crhf,
            "atda" => &self.atda,
            "fused" => &self.fused,
            _ => return,
        };
        ch.log_with_time(&pose_in_frame(t_s, p), nanos(t_s));
    }

    /// Each valid row of one frame on its method's topic.
    pub fn pose_rows(&self, rows: &[PoseRow]) {
        for r in rows {
            if let (true, Some(p)) = (r.valid, &r.pose) {
                self.pose(&r.method, r.t_s, p);
            }
        }
    }

    /// The tag's true pose.
    pub fn truth(&self, t_s: f64, p: &Pose) {
        self.truth.log_with_time(&pose_in_frame(t_s, p), nanos(t_s));
    }

    /// `/tf` at `t_s`: camera → each ToF sensor (`tof1`…), and camera → tag at `tag` when known.
    pub fn tf(&self, t_s: f64, sensors: &[SensorSpec], tag: Option<&Pose>) {
        let mut transforms: Vec<FrameTransform> = sensors
            .iter()
            .enumerate()
            .map(|(i, s)| {
                let p = s.position();
                // The sensor frame's z along its beam.
                let r = nalgebra::UnitQuaternion::rotation_between(
                    &nalgebra::Vector3::z(),
                    &s.direction(),
                )
                .unwrap_or_else(nalgebra::UnitQuaternion::identity);
                let q = r.quaternion();
                FrameTransform {
                    timestamp: Some(stamp(t_s)),
                    parent_frame_id: CAMERA_FRAME.into(),
                    child_frame_id: format!("tof{}", i + 1),
                    translation: Some(fm::Vector3 {
                        x: p.x,
                        y: p.y,
                        z: p.z,
                    }),
                    rotation: Some(fm::Quaternion {
                        x: q.i,
                        y: q.j,
                        z: q.k,
                        w: q.w,
                    }),
                }
            })
            .collect();
        if let Some(p) = tag {
            let fp = fox_pose(p);
            transforms.push(FrameTransform {
                timestamp: Some(stamp(t_s)),
                parent_frame_id: CAMERA_FRAME.into(),
                child_frame_id: TAG_FRAME.into(),
                translation: fp.position,
                rotation: fp.orientation,
            });
        }
        self.tf
            .log_with_time(&FrameTransforms { transforms }, nanos(t_s));
    }

    /// One ToF reading.
    pub fn tof(&self, r: &RangeRow) {
        let v = serde_json::json!({
            "t_s": r.t_s, "sensor": r.sensor, "d_m": r.d_m, "strength": r.strength,
        });
        log_json(&self.tof, r.t_s, &v);
    }

    /// The platform's state: `legs_m` measured leg lengths, `state` its controller state,
    /// `fk` the forward-kinematics pose of the tag in the camera frame.
    pub fn platform(&self, t_s: f64, state: &str, legs_m: &[f64], fk: Option<&Pose>) {
        let fk = fk.map(|p| {
            let t = p.translation.vector;
            let q = crhf_estimator::pose::quat_wxyz(p);
            serde_json::json!({"x_m": t.x, "y_m": t.y, "z_m": t.z,
                "qw": q[0], "qx": q[1], "qy": q[2], "qz": q[3]})
        });
        let v = serde_json::json!({"t_s": t_s, "state": state, "legs_m": legs_m, "fk": fk});
        log_json(&self.platform, t_s, &v);
    }

    /// One target put on the wire: the fields of a mavlink.csv row, by column name.
    pub fn landing_target(&self, t_capture_s: f64, fields: &serde_json::Value) {
        log_json(&self.target, t_capture_s, fields);
    }

    /// A health event or degradation.
    pub fn log(&self, t_s: f64, level: LogLevel, message: &str) {
        let level = match level {
            LogLevel::Info => fm::log::Level::Info,
            LogLevel::Warning => fm::log::Level::Warning,
            LogLevel::Error => fm::log::Level::Error,
        };
        self.log.log_with_time(
            &Log {
                timestamp: Some(stamp(t_s)),
                level: level as i32,
                message: message.into(),
                name: "crhf".into(),
                file: String::new(),
                line: 0,
            },
            nanos(t_s),
        );
    }
}

fn pose_in_frame(t_s: f64, p: &Pose) -> PoseInFrame {
    PoseInFrame {
        timestamp: Some(stamp(t_s)),
        frame_id: CAMERA_FRAME.into(),
        pose: Some(fox_pose(p)),
    }
}

fn log_json(ch: &RawChannel, t_s: f64, v: &serde_json::Value) {
    if !ch.has_sinks() {
        return;
    }
    if let Ok(b) = serde_json::to_vec(v) {
        ch.log_with_meta(
            &b,
            foxglove::PartialMetadata {
                log_time: Some(nanos(t_s)),
            },
        );
    }
}
