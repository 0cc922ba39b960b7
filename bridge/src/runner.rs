//! The thin live runner: one service thread (receive, answer, heartbeat) around a [`BridgeCore`].
//! No paper equations. `submit` is a plain call usable from a sync replay loop or a tokio task.

use crate::config::BridgeConfig;
use crate::core::{BridgeCore, BridgeStats, Outgoing, Suppressed};
use crate::link::{self, Link, LinkError};
use crate::profile::TargetEstimate;
use crate::signing::Signer;
use crate::tlog::TlogWriter;
use crhf_clock::SharedClock;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Mutex, MutexGuard};
use std::thread::JoinHandle;
use std::time::Duration;

/// Why the bridge could not start or send.
#[derive(Debug, thiserror::Error)]
pub enum BridgeError {
    /// Bad configuration.
    #[error(transparent)]
    Config(#[from] crate::config::ConfigError),
    /// The transport failed.
    #[error(transparent)]
    Link(#[from] LinkError),
    /// The service thread could not be spawned.
    #[error("cannot start the MAVLink service thread: {0}")]
    Thread(std::io::Error),
    /// The signing key file was refused.
    #[error(transparent)]
    Key(#[from] crate::signing::KeyError),
    /// A signing key is configured but the link given does not sign.
    #[error("[mavlink] signing_key_file is set but the link {0} does not sign: open it with link::open_signed")]
    UnsignedLink(String),
}

/// What became of one submitted estimate.
#[derive(Debug, Clone, PartialEq)]
pub enum SubmitOutcome {
    /// Written to the link: the target message and any companion (DISTANCE_SENSOR).
    Sent {
        /// Messages written.
        messages: usize,
        /// Bytes written (0 when a udpin link has no peer yet).
        bytes: usize,
    },
    /// Not sent, and why (logged, rate-limited, by the core).
    Suppressed(Suppressed),
}

struct Shared {
    core: Mutex<BridgeCore>,
    link: Box<dyn Link>,
    tlog: Option<TlogWriter>,
    clock: SharedClock,
    stop: AtomicBool,
    send_errors: Mutex<(u64, f64)>,
}

impl Shared {
    fn core(&self) -> MutexGuard<'_, BridgeCore> {
        self.core.lock().unwrap_or_else(|e| e.into_inner())
    }

    fn write(&self, out: &[Outgoing]) -> usize {
        let mut bytes = 0;
        for o in out {
            let sent = match &self.tlog {
                Some(t) => self.link.send_seen(o, &mut |b| t.record(b)),
                None => self.link.send(o),
            };
            match sent {
                Ok(n) => bytes += n,
                Err(e) => {
                    let now = self.clock.now_s();
                    let mut g = self.send_errors.lock().unwrap_or_else(|e| e.into_inner());
                    g.0 += 1;
                    if g.0 == 1 || now - g.1 >= 5.0 {
                        g.1 = now;
                        tracing::warn!(errors = g.0, "MAVLink send failed: {e}");
                    }
                }
            }
        }
        bytes
    }
}

/// A running bridge: a [`BridgeCore`] on a [`Link`], with a service thread.
pub struct Bridge {
    shared: Arc<Shared>,
    thread: Option<JoinHandle<()>>,
}

/// How long the service thread blocks in one receive.
const SERVICE_TICK: Duration = Duration::from_millis(20);

impl Bridge {
    /// Open `address` and start serving it.
    pub fn connect(
        address: &str,
        cfg: BridgeConfig,
        clock: SharedClock,
    ) -> Result<Self, BridgeError> {
        let signer = match &cfg.signing_key_file {
            Some(path) => Some(Signer::from_key_file(path, cfg.signing_link_id)?),
            None => None,
        };
        let link = link::open_signed(address, signer)?;
        Self::start(link, cfg, clock)
    }

    /// Start serving an already-open link.
    pub fn start(
        link: Box<dyn Link>,
        cfg: BridgeConfig,
        clock: SharedClock,
    ) -> Result<Self, BridgeError> {
        Self::start_logged(link, cfg, clock, None)
    }

    /// Start serving an already-open link, every frame sent and received written to `tlog`
    /// (docs/mavlink.md, "Telemetry log").
    pub fn start_logged(
        link: Box<dyn Link>,
        cfg: BridgeConfig,
        clock: SharedClock,
        tlog: Option<TlogWriter>,
    ) -> Result<Self, BridgeError> {
        let core = BridgeCore::new(cfg)?;
        if core.config().signing_key_file.is_some() && !link.signing() {
            return Err(BridgeError::UnsignedLink(link.describe()));
        }
        tracing::info!(
            link = %link.describe(),
            profile = %core.config().profile,
            compid = core.config().compid,
            signing = link.signing(),
            "MAVLink bridge started"
        );
        if core.config().profile == crate::config::Profile::Ardupilot {
            let o = core.config().mount.offset_m;
            tracing::info!(
                "ArduPilot: set PLND_CAM_POS_X/Y/Z = {:.3}/{:.3}/{:.3}, PLND_ORIENT = 25, \
                 PLND_YAW_ALIGN = 0: this feed is already rotated into body axes",
                o[0],
                o[1],
                o[2]
            );
        }
        let shared = Arc::new(Shared {
            core: Mutex::new(core),
            link,
            tlog,
            clock,
            stop: AtomicBool::new(false),
            send_errors: Mutex::new((0, f64::NEG_INFINITY)),
        });
        let s = shared.clone();
        let thread = std::thread::Builder::new()
            .name("mavlink-bridge".into())
            .spawn(move || service(&s))
            .map_err(BridgeError::Thread)?;
        Ok(Bridge {
            shared,
            thread: Some(thread),
        })
    }

    /// Our clock's current time, seconds.
    pub fn now_s(&self) -> f64 {
        self.shared.clock.now_s()
    }

    /// Offer one estimate, judged at our clock's current time.
    pub fn submit(&self, est: &TargetEstimate) -> SubmitOutcome {
        self.submit_at(est, self.now_s())
    }

    /// Offer one estimate, judged at `now_s` (for callers that keep their own clock).
    pub fn submit_at(&self, est: &TargetEstimate, now_s: f64) -> SubmitOutcome {
        // Write while holding the core so sequence numbers reach the wire in order.
        let mut core = self.shared.core();
        match core.submit(est, now_s) {
            Ok(msgs) => SubmitOutcome::Sent {
                messages: msgs.len(),
                bytes: self.shared.write(&msgs),
            },
            Err(why) => SubmitOutcome::Suppressed(why),
        }
    }

    /// The output profile in use.
    pub fn profile(&self) -> crate::config::Profile {
        self.shared.core().config().profile
    }

    /// Counters and figures so far.
    pub fn stats(&self) -> BridgeStats {
        let mut s = self.shared.core().stats();
        let c = self.shared.link.signing_counters();
        s.signing = self.shared.link.signing();
        s.signed_accepted = c.good;
        s.unsigned_dropped = c.unsigned_dropped;
        s.bad_signature_dropped = c.bad_signature_dropped;
        s
    }

    /// Frames written to the telemetry log so far (0 without one).
    pub fn tlog_frames(&self) -> u64 {
        self.shared.tlog.as_ref().map_or(0, TlogWriter::frames)
    }

    /// Send errors so far (the link failing, not suppressed estimates).
    pub fn send_errors(&self) -> u64 {
        self.shared
            .send_errors
            .lock()
            .unwrap_or_else(|e| e.into_inner())
            .0
    }

    /// Stop the service thread and wait for it.
    pub fn shutdown(mut self) {
        self.stop_thread();
    }

    fn stop_thread(&mut self) {
        self.shared.stop.store(true, Ordering::SeqCst);
        if let Some(t) = self.thread.take() {
            let _ = t.join();
        }
    }
}

impl Drop for Bridge {
    fn drop(&mut self) {
        self.stop_thread();
    }
}

fn service(s: &Shared) {
    let mut recv_errors: u64 = 0;
    while !s.stop.load(Ordering::SeqCst) {
        {
            let mut core = s.core();
            let due = core.poll(s.clock.now_s());
            s.write(&due);
        }
        match s.link.recv_frame(SERVICE_TICK) {
            Ok(Some(f)) => {
                if let Some(t) = &s.tlog {
                    t.record(&f.raw);
                }
                let mut core = s.core();
                let replies = core.handle_message(&f.header, &f.message, s.clock.now_s());
                s.write(&replies);
            }
            Ok(None) => {}
            Err(e) => {
                recv_errors += 1;
                if recv_errors == 1 || recv_errors.is_multiple_of(100) {
                    tracing::warn!(errors = recv_errors, "MAVLink receive failed: {e}");
                }
                std::thread::sleep(SERVICE_TICK);
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::dialect::{MavMessage, HEARTBEAT_DATA, TIMESYNC_DATA};
    use crhf_clock::MonotonicClock;
    use mavlink::MavHeader;
    use nalgebra::Isometry3;
    use std::time::Instant;

    /// A loopback link recording what the bridge sends and replaying queued input.
    #[derive(Default)]
    struct MemLink {
        sent: Mutex<Vec<Outgoing>>,
        inbox: Mutex<std::collections::VecDeque<(MavHeader, MavMessage)>>,
    }

    impl Link for Arc<MemLink> {
        fn send_seen(
            &self,
            out: &Outgoing,
            _seen: &mut dyn FnMut(&[u8]),
        ) -> Result<usize, LinkError> {
            self.sent.lock().unwrap().push(out.clone());
            Ok(1)
        }
        fn send_raw(&self, _frame: &[u8]) -> Result<usize, LinkError> {
            Ok(0)
        }
        fn recv_frame(&self, timeout: Duration) -> Result<Option<crate::link::Frame>, LinkError> {
            if let Some((header, message)) = self.inbox.lock().unwrap().pop_front() {
                return Ok(Some(crate::link::Frame {
                    header,
                    message,
                    raw: Vec::new(),
                }));
            }
            std::thread::sleep(timeout.min(Duration::from_millis(2)));
            Ok(None)
        }
        fn describe(&self) -> String {
            "mem".into()
        }
    }

    #[test]
    fn a_configured_signing_key_must_be_private_and_needs_a_signing_link() {
        let dir = std::env::temp_dir().join(format!("crhf-runner-key-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let key = dir.join("key");
        std::fs::write(&key, [0x42u8; 32]).unwrap();
        let clock = || Arc::new(MonotonicClock::new());
        let cfg = BridgeConfig {
            signing_key_file: Some(key.clone()),
            ..Default::default()
        };
        #[cfg(unix)]
        {
            use std::os::unix::fs::PermissionsExt;
            std::fs::set_permissions(&key, std::fs::Permissions::from_mode(0o644)).unwrap();
            let e = Bridge::connect("udpout:127.0.0.1:9", cfg.clone(), clock())
                .err()
                .unwrap();
            assert!(matches!(e, BridgeError::Key(_)), "{e}");
            assert!(e.to_string().contains("chmod 600"), "{e}");
            std::fs::set_permissions(&key, std::fs::Permissions::from_mode(0o600)).unwrap();
        }
        let b = Bridge::connect("udpout:127.0.0.1:9", cfg.clone(), clock()).unwrap();
        assert!(b.stats().signing);
        b.shutdown();
        let e = Bridge::start(Box::new(Arc::new(MemLink::default())), cfg, clock())
            .err()
            .unwrap();
        assert!(matches!(e, BridgeError::UnsignedLink(_)), "{e}");
        let _ = std::fs::remove_dir_all(&dir);
    }

    #[test]
    fn service_thread_answers_and_heartbeats_and_submit_sends() {
        let mem = Arc::new(MemLink::default());
        let autopilot = MavHeader {
            system_id: 4,
            component_id: 1,
            sequence: 0,
        };
        mem.inbox.lock().unwrap().push_back((
            autopilot,
            MavMessage::HEARTBEAT(HEARTBEAT_DATA {
                mavtype: crate::dialect::MavType::MAV_TYPE_QUADROTOR,
                autopilot: crate::dialect::MavAutopilot::MAV_AUTOPILOT_ARDUPILOTMEGA,
                ..Default::default()
            }),
        ));
        mem.inbox.lock().unwrap().push_back((
            autopilot,
            MavMessage::TIMESYNC(TIMESYNC_DATA {
                tc1: 0,
                ts1: 99,
                ..Default::default()
            }),
        ));
        let clock = Arc::new(MonotonicClock::new());
        let bridge = Bridge::start(Box::new(mem.clone()), BridgeConfig::default(), clock).unwrap();
        // Wait (bounded) until the service thread has answered the request.
        let t0 = Instant::now();
        while t0.elapsed() < Duration::from_secs(5) {
            let answered =
                mem.sent.lock().unwrap().iter().any(
                    |o| matches!(&o.message, MavMessage::TIMESYNC(t) if t.ts1 == 99 && t.tc1 > 0),
                );
            if answered {
                break;
            }
            std::thread::sleep(Duration::from_millis(5));
        }
        let now = bridge.now_s();
        let est = TargetEstimate::new(now, Isometry3::translation(0.0, 0.0, 2.0));
        assert!(matches!(
            bridge.submit_at(&est, now),
            SubmitOutcome::Sent { messages: 1, .. }
        ));
        let mut bad = est.clone();
        bad.valid = false;
        bad.capture_t_s = now + 0.001;
        assert_eq!(
            bridge.submit_at(&bad, now + 0.001),
            SubmitOutcome::Suppressed(Suppressed::Invalid)
        );
        bridge.shutdown();
        let sent = mem.sent.lock().unwrap();
        assert!(sent
            .iter()
            .any(|o| matches!(&o.message, MavMessage::TIMESYNC(t) if t.ts1 == 99)));
        assert!(sent
            .iter()
            .any(|o| matches!(o.message, MavMessage::HEARTBEAT(HEARTBEAT_DATA { .. }))));
        assert_eq!(
            sent.iter()
                .filter(|o| matches!(o.message, MavMessage::LANDING_TARGET(_)))
                .count(),
            1
        );
        // Sequence numbers increase by one per message on the link.
        for w in sent.windows(2) {
            assert_eq!(w[1].header.sequence, w[0].header.sequence.wrapping_add(1));
        }
    }
}
