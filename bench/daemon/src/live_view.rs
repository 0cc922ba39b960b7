//! The live view: the run's channels (`crhf_runs::mcap_export::channels::TOPICS`, the same topics
//! and schemas as `run.mcap`) served over the Foxglove WebSocket protocol while the daemon runs
//! (`crhf run --foxglove ADDR`, `[foxglove] listen` in bench.toml, `crhf sim --foxglove ADDR`).
//!
//! It never slows the estimator. It sits between the stages and the recorder as a tee on the
//! record channel (an unbounded `send` that never blocks a stage); what nobody subscribes to is
//! not encoded (`has_sinks`); images are offered at most [`IMAGE_HZ`] times a second and handed
//! to their own encoder thread through a one-slot queue, so a frame that finds the encoder busy
//! is dropped, not queued; the server keeps a bounded backlog per client and drops its oldest
//! messages when a client is slow. No paper equations.

use crate::recorder::Record;
use crhf_estimator::frame::Calibration;
use crhf_estimator::{Image, Pose};
use crhf_runs::mcap_export::annotate::{annotations, projected_corners, touch_pixel, TouchPoint};
use crhf_runs::mcap_export::channels::{LogLevel, RunChannels};
use crhf_runs::mcap_export::mavlink_csv;
use crhf_runs::rundir::{PoseRow, SensorSpec};
use std::sync::mpsc;
use std::sync::Arc;
use std::thread::JoinHandle;

/// Most images a second offered to live clients.
pub const IMAGE_HZ: f64 = 5.0;
/// Messages the server buffers per client before it drops the oldest.
pub const CLIENT_BACKLOG: usize = 256;

/// What the live view shows besides the records: the camera, rig and tag.
#[derive(Clone)]
pub struct LiveScene {
    /// Calibration (intrinsics, rig, ToF tables).
    pub calib: Calibration,
    /// The rig as run.toml gives it (positions, beams, colours).
    pub sensors: Vec<SensorSpec>,
    /// Tag id and edge (m).
    pub tag: (u32, f64),
}

/// A running live view.
pub struct LiveView {
    /// The channels and the server live as long as their context.
    ctx: Arc<foxglove::Context>,
    tee: Option<JoinHandle<()>>,
    server: Option<foxglove::WebSocketServerHandle>,
    /// The address it listens on.
    pub addr: std::net::SocketAddr,
}

/// One image to encode and show.
struct Shot {
    t_s: f64,
    image: Image,
    ann: foxglove::messages::ImageAnnotations,
}

/// Start the server on `listen` (`host:port`; port 0 picks one) and the tee: returns the sender
/// the stages use in place of `rec` (which still gets every record) and the view.
pub fn start(
    listen: &str,
    scene: LiveScene,
    rec: Option<mpsc::Sender<Record>>,
) -> anyhow::Result<(mpsc::Sender<Record>, LiveView)> {
    let addr: std::net::SocketAddr = listen.parse().map_err(|e| {
        crhf_devices::DeviceError::new(
            format!("foxglove listen {listen:?}"),
            crhf_devices::DeviceErrorKind::Config,
            format!("not host:port ({e})"),
        )
    })?;
    let ctx = foxglove::Context::new();
    let ch = Arc::new(RunChannels::new(&ctx)?);
    // The SDK runs its server on a runtime of its own; started off this (async) thread.
    let server = {
        let ctx = ctx.clone();
        std::thread::spawn(move || {
            foxglove::WebSocketServer::new()
                .name("crhf")
                .bind(addr.ip().to_string(), addr.port())
                .context(&ctx)
                .message_backlog_size(CLIENT_BACKLOG)
                .start_blocking()
        })
        .join()
        .map_err(|_| anyhow::anyhow!("live view: server start panicked"))?
        .map_err(|e| {
            crhf_devices::DeviceError::new(
                format!("foxglove listen {listen}"),
                crhf_devices::DeviceErrorKind::Open,
                format!("cannot listen: {e}"),
            )
        })?
    };
    let bound = std::net::SocketAddr::new(addr.ip(), server.port());
    tracing::info!("live view (Foxglove WebSocket) on ws://{bound}");
    let (tx, rx) = mpsc::channel::<Record>();
    let tee = std::thread::Builder::new()
        .name("live-view".into())
        .spawn(move || tee_loop(rx, rec, ch, scene))?;
    Ok((
        tx,
        LiveView {
            ctx,
            tee: Some(tee),
            server: Some(server),
            addr: bound,
        },
    ))
}

impl LiveView {
    /// Wait for the tee to end (every sender dropped), then stop the server.
    pub fn finish(mut self) {
        if let Some(t) = self.tee.take() {
            let _ = t.join();
        }
        if let Some(s) = self.server.take() {
            drop(s.stop());
        }
        drop(self.ctx);
    }
}

fn tee_loop(
    rx: mpsc::Receiver<Record>,
    rec: Option<mpsc::Sender<Record>>,
    ch: Arc<RunChannels>,
    scene: LiveScene,
) {
    let n = scene.sensors.len();
    let mut aligner = crhf_estimator::align::RangeAligner::new(n, 0.05);
    let colours: Vec<Option<String>> = scene.sensors.iter().map(|s| s.color.clone()).collect();
    let (shot_tx, shot_rx) = mpsc::sync_channel::<Shot>(1);
    let encoder = {
        let ch = ch.clone();
        let cam = scene.calib.camera;
        std::thread::Builder::new()
            .name("live-images".into())
            .spawn(move || {
                let mut last_cal = f64::NEG_INFINITY;
                for s in shot_rx {
                    if s.t_s - last_cal >= 1.0 {
                        ch.calibration(s.t_s, &cam);
                        last_cal = s.t_s;
                    }
                    if let Some(png) = encode_png(&s.image) {
                        ch.image(s.t_s, png, "png");
                    }
                    ch.annotations(s.t_s, &s.ann);
                }
            })
    };
    let mut last_image = f64::NEG_INFINITY;
    ch.log(0.0, LogLevel::Info, "live view started");
    for r in rx {
        match &r {
            Record::Range(row) => {
                aligner.push(row.sensor as usize - 1, row.t_s, row.d_m);
                aligner.forget_before(row.t_s - 1.0);
                ch.tof(row);
            }
            Record::Frame {
                t_s, image, poses, ..
            } => {
                ch.pose_rows(poses);
                let fused = valid_pose(poses, &["fused"]);
                ch.tf(*t_s, &scene.sensors, fused.as_ref());
                let wants = ch.wants_images() || ch.wants_annotations();
                if wants && *t_s - last_image >= 1.0 / IMAGE_HZ {
                    let ann = frame_annotations(&scene, &aligner, &colours, *t_s, poses);
                    // One slot: a frame that finds the encoder busy is dropped, never queued.
                    if shot_tx
                        .try_send(Shot {
                            t_s: *t_s,
                            image: (**image).clone(),
                            ann,
                        })
                        .is_ok()
                    {
                        last_image = *t_s;
                    }
                }
            }
            Record::Truth(t, p) => ch.truth(*t, p),
            Record::Platform(row) => ch.platform(row.t_s, &row.state, &row.legs_m, row.fk.as_ref()),
            Record::Health(e) => {
                let level = match e.kind {
                    crate::health::HealthKind::Recovered => LogLevel::Info,
                    crate::health::HealthKind::Degraded => LogLevel::Warning,
                    _ => LogLevel::Error,
                };
                ch.log(
                    e.t_s,
                    level,
                    &format!("{} {}: {}", e.source, e.kind.name(), e.detail),
                );
            }
            Record::Mavlink(line) => {
                if let Ok(row) = mavlink_csv::parse_line(line) {
                    ch.landing_target(row.t_capture_s, &row.json());
                }
            }
        }
        if let Some(tx) = &rec {
            let _ = tx.send(r);
        }
    }
    drop(shot_tx);
    if let Ok(h) = encoder {
        let _ = h.join();
    }
}

/// The first valid pose among `methods`.
fn valid_pose(rows: &[PoseRow], methods: &[&str]) -> Option<Pose> {
    methods.iter().find_map(|m| {
        rows.iter()
            .find(|r| r.method == *m && r.valid)
            .and_then(|r| r.pose)
    })
}

fn frame_annotations(
    scene: &LiveScene,
    aligner: &crhf_estimator::align::RangeAligner,
    colours: &[Option<String>],
    t_s: f64,
    poses: &[PoseRow],
) -> foxglove::messages::ImageAnnotations {
    let cam = &scene.calib.camera;
    let corners = valid_pose(poses, &["fused", "crhf", "atda"])
        .and_then(|p| projected_corners(cam, &p, scene.tag.1));
    let touch: Vec<TouchPoint> = scene
        .sensors
        .iter()
        .enumerate()
        .filter_map(|(k, s)| {
            let d = aligner.at(k, t_s)?;
            let table = scene.calib.tables.get(k).and_then(Option::as_ref);
            let px = touch_pixel(cam, table, s.position(), s.direction(), d)?;
            Some(TouchPoint {
                sensor: k as u8 + 1,
                px,
            })
        })
        .collect();
    annotations(t_s, Some(scene.tag.0), corners, &touch, colours)
}

fn encode_png(img: &Image) -> Option<Vec<u8>> {
    use image::ImageEncoder;
    let (data, colour) = match img.format {
        crhf_estimator::PixelFormat::Gray8 => (img.data.clone(), image::ExtendedColorType::L8),
        crhf_estimator::PixelFormat::Rgb8 => (img.data.clone(), image::ExtendedColorType::Rgb8),
        crhf_estimator::PixelFormat::Yuyv => (img.to_rgb().data, image::ExtendedColorType::Rgb8),
    };
    let mut out = Vec::new();
    image::codecs::png::PngEncoder::new_with_quality(
        &mut out,
        image::codecs::png::CompressionType::Fast,
        image::codecs::png::FilterType::Sub,
    )
    .write_image(&data, img.width, img.height, colour)
    .ok()?;
    Some(out)
}
