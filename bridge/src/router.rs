//! Several MAVLink links at once, forwarded between as mavlink-router does (docs/mavlink.md,
//! "Several links and routing"). No paper equations.
//!
//! Every frame that arrives on one link is learned (its sender's system/component was last seen
//! on that link), handed to the bridge, and forwarded as received (bytes, sequence and signature
//! untouched) to the other links: a frame without a target (`target_system` 0 or no such field)
//! to every other link; a targeted one to the link where that system/component was last seen
//! (where the system was seen, when the component has not spoken yet; every other link when
//! the system is unknown). Never back to the link it came from, at most once per link, and a frame
//! whose bytes already arrived within [`DEDUP_WINDOW`] (a loop between links) is dropped. Our own
//! messages go to the links where an autopilot's HEARTBEAT was seen (all links until one is),
//! targeted ones (a TIMESYNC answer) by the table like any other.

use crate::core::Outgoing;
use crate::dialect::{MavAutopilot, MavMessage, MavType};
use crate::link::{Frame, Link, LinkError};
use crate::signing::SigningCounters;
use mavlink::Message;
use std::collections::{BTreeSet, HashMap};
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::{mpsc, Arc, Mutex};
use std::thread::JoinHandle;
use std::time::Duration;

/// Where each system/component was last heard: the routing table.
#[derive(Debug, Default, Clone)]
pub struct RoutingTable {
    last_seen: HashMap<(u32, u8), usize>,
}

impl RoutingTable {
    /// A frame from `(system, component)` arrived on link `link`.
    pub fn learn(&mut self, link: usize, system: u32, component: u8) {
        self.last_seen.insert((system, component), link);
    }

    /// The link `(system, component)` was last seen on.
    pub fn link_of(&self, system: u32, component: u8) -> Option<usize> {
        self.last_seen.get(&(system, component)).copied()
    }

    /// The links a frame for `(target_system, target_component)` (0 = broadcast) arriving on
    /// `from` (`None`: our own) goes to, ascending, each once, never `from`.
    pub fn route(
        &self,
        from: Option<usize>,
        target_system: u8,
        target_component: u8,
        links: usize,
    ) -> Vec<usize> {
        let everyone = || (0..links).filter(|l| Some(*l) != from).collect::<Vec<_>>();
        if target_system == 0 {
            return everyone();
        }
        let sys = u32::from(target_system);
        if target_component != 0 {
            if let Some(l) = self.link_of(sys, target_component) {
                return if Some(l) == from || l >= links {
                    Vec::new()
                } else {
                    vec![l]
                };
            }
        }
        let of_system: BTreeSet<usize> = self
            .last_seen
            .iter()
            .filter(|((s, _), _)| *s == sys)
            .map(|(_, l)| *l)
            .collect();
        if of_system.is_empty() {
            // Nobody has heard that system yet: it may be behind any link.
            return everyone();
        }
        of_system
            .into_iter()
            .filter(|l| Some(*l) != from && *l < links)
            .collect()
    }
}

/// The target a message names: (`target_system`, `target_component`), 0 where it has none.
pub fn target_of(message: &MavMessage) -> (u8, u8) {
    (
        message.target_system_id().unwrap_or(0),
        message.target_component_id().unwrap_or(0),
    )
}

/// Whether a HEARTBEAT is a vehicle's autopilot (not a GCS, companion computer or camera).
pub fn is_autopilot_heartbeat(message: &MavMessage) -> bool {
    let MavMessage::HEARTBEAT(h) = message else {
        return false;
    };
    h.autopilot != MavAutopilot::MAV_AUTOPILOT_INVALID
        && !matches!(
            h.mavtype,
            MavType::MAV_TYPE_GCS | MavType::MAV_TYPE_ONBOARD_CONTROLLER
        )
}

/// Counters of a router.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct RouterCounters {
    /// Frames received on any link.
    pub received: u64,
    /// Frame copies written to another link.
    pub forwarded: u64,
    /// Forwarding writes that failed.
    pub forward_errors: u64,
    /// Frames dropped as the same bytes already received within [`DEDUP_WINDOW`] (a loop
    /// between links, or the same vehicle heard twice).
    pub duplicates: u64,
}

/// The same frame bytes arriving again within this long is a duplicate (sequence numbers make
/// every genuine frame of a sender differ from its previous 255).
pub const DEDUP_WINDOW: std::time::Duration = std::time::Duration::from_millis(250);

/// Frames seen recently, by a hash of their bytes.
#[derive(Default)]
struct Recent {
    seen: HashMap<u64, std::time::Instant>,
    last_prune: Option<std::time::Instant>,
}

impl Recent {
    /// True the first time `raw` is seen within the window.
    fn fresh(&mut self, raw: &[u8]) -> bool {
        use std::hash::{Hash, Hasher};
        let now = std::time::Instant::now();
        if self
            .last_prune
            .is_none_or(|t| now.duration_since(t) > DEDUP_WINDOW)
        {
            self.seen
                .retain(|_, t| now.duration_since(*t) <= DEDUP_WINDOW);
            self.last_prune = Some(now);
        }
        let mut h = std::collections::hash_map::DefaultHasher::new();
        raw.hash(&mut h);
        match self.seen.insert(h.finish(), now) {
            Some(t) => now.duration_since(t) > DEDUP_WINDOW,
            None => true,
        }
    }
}

struct Shared {
    links: Vec<Box<dyn Link>>,
    table: Mutex<RoutingTable>,
    autopilot_links: Mutex<BTreeSet<usize>>,
    stop: AtomicBool,
    received: AtomicU64,
    forwarded: AtomicU64,
    forward_errors: AtomicU64,
    duplicates: AtomicU64,
    recent: Mutex<Recent>,
}

impl Shared {
    /// Learn from a frame that arrived on `from` and forward it; false (nothing done) when the
    /// frame is a duplicate of one already received.
    fn arrived(&self, from: usize, f: &Frame) -> bool {
        if !self
            .recent
            .lock()
            .unwrap_or_else(|e| e.into_inner())
            .fresh(&f.raw)
        {
            self.duplicates.fetch_add(1, Ordering::Relaxed);
            return false;
        }
        self.received.fetch_add(1, Ordering::Relaxed);
        self.table.lock().unwrap_or_else(|e| e.into_inner()).learn(
            from,
            f.header.system_id,
            f.header.component_id,
        );
        if is_autopilot_heartbeat(&f.message) {
            self.autopilot_links
                .lock()
                .unwrap_or_else(|e| e.into_inner())
                .insert(from);
        }
        let (ts, tc) = target_of(&f.message);
        let to = self.table.lock().unwrap_or_else(|e| e.into_inner()).route(
            Some(from),
            ts,
            tc,
            self.links.len(),
        );
        for l in to {
            match self.links[l].send_raw(&f.raw) {
                Ok(0) => {} // that link has no peer yet (udpin before anyone spoke)
                Ok(_) => {
                    self.forwarded.fetch_add(1, Ordering::Relaxed);
                }
                Err(e) => {
                    let n = self.forward_errors.fetch_add(1, Ordering::Relaxed) + 1;
                    if n == 1 || n.is_multiple_of(100) {
                        tracing::warn!(errors = n, "MAVLink forwarding failed: {e}");
                    }
                }
            }
        }
        true
    }
}

/// Open every address (signed with `signer` when given): one link as itself, several behind a
/// [`RouterLink`]. The error names the address that failed.
pub fn open_links(
    addresses: &[crate::address::Address],
    signer: Option<crate::signing::Signer>,
) -> Result<Box<dyn Link>, LinkError> {
    let mut links = Vec::with_capacity(addresses.len());
    for a in addresses {
        links.push(crate::link::open_address(a, signer.clone())?);
    }
    match links.len() {
        0 => Err(LinkError::NotMavlink("(no address)".into())),
        1 => Ok(links.remove(0)),
        _ => Ok(Box::new(RouterLink::new(links)?)),
    }
}

/// Several links behind one [`Link`]: what the bridge sends is routed, what arrives on any link
/// is forwarded to the others and handed to the bridge.
pub struct RouterLink {
    shared: Arc<Shared>,
    frames: Mutex<mpsc::Receiver<Frame>>,
    readers: Vec<JoinHandle<()>>,
}

/// How long a reader thread blocks in one receive before looking at the stop flag.
const READ_TICK: Duration = Duration::from_millis(50);

impl RouterLink {
    /// Route between `links` (at least one), a reader thread on each.
    pub fn new(links: Vec<Box<dyn Link>>) -> Result<Self, LinkError> {
        let shared = Arc::new(Shared {
            links,
            table: Mutex::new(RoutingTable::default()),
            autopilot_links: Mutex::new(BTreeSet::new()),
            stop: AtomicBool::new(false),
            received: AtomicU64::new(0),
            forwarded: AtomicU64::new(0),
            forward_errors: AtomicU64::new(0),
            duplicates: AtomicU64::new(0),
            recent: Mutex::new(Recent::default()),
        });
        let (tx, rx) = mpsc::channel();
        let mut readers = Vec::new();
        for i in 0..shared.links.len() {
            let (s, tx) = (shared.clone(), tx.clone());
            let t = std::thread::Builder::new()
                .name(format!("mavlink-link-{i}"))
                .spawn(move || read_link(&s, i, &tx))
                .map_err(|source| LinkError::Io {
                    address: shared.links[i].describe(),
                    source,
                })?;
            readers.push(t);
        }
        Ok(RouterLink {
            shared,
            frames: Mutex::new(rx),
            readers,
        })
    }

    /// Counters so far.
    pub fn counters(&self) -> RouterCounters {
        RouterCounters {
            received: self.shared.received.load(Ordering::Relaxed),
            forwarded: self.shared.forwarded.load(Ordering::Relaxed),
            forward_errors: self.shared.forward_errors.load(Ordering::Relaxed),
            duplicates: self.shared.duplicates.load(Ordering::Relaxed),
        }
    }

    /// The links our own untargeted messages go to: where an autopilot was heard, else all.
    fn own_destinations(&self, out: &Outgoing) -> Vec<usize> {
        let (ts, tc) = target_of(&out.message);
        let n = self.shared.links.len();
        if ts != 0 {
            return self
                .shared
                .table
                .lock()
                .unwrap_or_else(|e| e.into_inner())
                .route(None, ts, tc, n);
        }
        let ap = self
            .shared
            .autopilot_links
            .lock()
            .unwrap_or_else(|e| e.into_inner());
        if ap.is_empty() {
            (0..n).collect()
        } else {
            ap.iter().copied().collect()
        }
    }
}

fn read_link(s: &Shared, i: usize, tx: &mpsc::Sender<Frame>) {
    let mut errors: u64 = 0;
    while !s.stop.load(Ordering::SeqCst) {
        match s.links[i].recv_frame(READ_TICK) {
            Ok(Some(f)) => {
                if s.arrived(i, &f) && tx.send(f).is_err() {
                    return;
                }
            }
            Ok(None) => {}
            Err(e) => {
                errors += 1;
                if errors == 1 || errors.is_multiple_of(100) {
                    tracing::warn!(errors, "MAVLink receive failed: {e}");
                }
                std::thread::sleep(READ_TICK);
            }
        }
    }
}

impl Drop for RouterLink {
    fn drop(&mut self) {
        self.shared.stop.store(true, Ordering::SeqCst);
        for t in self.readers.drain(..) {
            let _ = t.join();
        }
    }
}

impl Link for RouterLink {
    fn send_seen(&self, out: &Outgoing, seen: &mut dyn FnMut(&[u8])) -> Result<usize, LinkError> {
        let mut bytes = 0;
        let mut first_error = None;
        let mut logged = false;
        for l in self.own_destinations(out) {
            let mut once = |b: &[u8]| {
                if !logged {
                    seen(b);
                    logged = true;
                }
            };
            match self.shared.links[l].send_seen(out, &mut once) {
                Ok(n) => bytes += n,
                Err(e) => {
                    first_error.get_or_insert(e);
                }
            }
        }
        match first_error {
            Some(e) if bytes == 0 => Err(e),
            _ => Ok(bytes),
        }
    }

    fn send_raw(&self, frame: &[u8]) -> Result<usize, LinkError> {
        let mut bytes = 0;
        for l in &self.shared.links {
            bytes += l.send_raw(frame)?;
        }
        Ok(bytes)
    }

    fn recv_frame(&self, timeout: Duration) -> Result<Option<Frame>, LinkError> {
        let rx = self.frames.lock().unwrap_or_else(|e| e.into_inner());
        match rx.recv_timeout(timeout) {
            Ok(f) => Ok(Some(f)),
            Err(_) => Ok(None),
        }
    }

    fn describe(&self) -> String {
        self.shared
            .links
            .iter()
            .map(|l| l.describe())
            .collect::<Vec<_>>()
            .join(" + ")
    }

    fn signing(&self) -> bool {
        self.shared.links.iter().all(|l| l.signing())
    }

    fn signing_counters(&self) -> SigningCounters {
        let mut c = SigningCounters::default();
        for l in &self.shared.links {
            let s = l.signing_counters();
            c.good += s.good;
            c.unsigned_dropped += s.unsigned_dropped;
            c.bad_signature_dropped += s.bad_signature_dropped;
        }
        c
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::dialect::{COMMAND_LONG_DATA, HEARTBEAT_DATA, TIMESYNC_DATA};
    use crate::link::open;
    use mavlink::MavHeader;
    use std::net::UdpSocket;

    #[test]
    fn untargeted_goes_everywhere_but_back() {
        let t = RoutingTable::default();
        assert_eq!(t.route(Some(1), 0, 0, 3), [0, 2]);
        assert_eq!(t.route(None, 0, 0, 3), [0, 1, 2]);
        assert_eq!(t.route(Some(0), 0, 0, 1), Vec::<usize>::new());
    }

    #[test]
    fn targeted_goes_where_the_target_was_last_seen() {
        let mut t = RoutingTable::default();
        t.learn(0, 1, 1); // autopilot on link 0
        t.learn(2, 255, 190); // GCS on link 2
        assert_eq!(t.route(Some(2), 1, 1, 3), [0]);
        assert_eq!(t.route(Some(0), 255, 190, 3), [2]);
        // Component 0: every link the system was seen on.
        t.learn(1, 1, 154); // the vehicle's gimbal, heard on link 1
        assert_eq!(t.route(Some(2), 1, 0, 3), [0, 1]);
        // A component of a known system that has not spoken: the system's links.
        assert_eq!(t.route(Some(2), 1, 100, 3), [0, 1]);
        // Never back where it came from, even when the target lives there.
        assert_eq!(t.route(Some(0), 1, 1, 3), Vec::<usize>::new());
        // An unknown system may be anywhere: every other link.
        assert_eq!(t.route(Some(2), 42, 1, 3), [0, 1]);
        // The last sighting wins: the autopilot moved to link 1.
        t.learn(1, 1, 1);
        assert_eq!(t.route(Some(2), 1, 1, 3), [1]);
        assert_eq!(t.link_of(1, 1), Some(1));
    }

    #[test]
    fn targets_and_autopilots_are_told_apart() {
        let cmd = MavMessage::COMMAND_LONG(COMMAND_LONG_DATA {
            target_system: 1,
            target_component: 1,
            ..Default::default()
        });
        assert_eq!(target_of(&cmd), (1, 1));
        let hb = HEARTBEAT_DATA {
            autopilot: MavAutopilot::MAV_AUTOPILOT_ARDUPILOTMEGA,
            mavtype: MavType::MAV_TYPE_QUADROTOR,
            ..Default::default()
        };
        assert_eq!(target_of(&MavMessage::HEARTBEAT(hb.clone())), (0, 0));
        assert!(is_autopilot_heartbeat(&MavMessage::HEARTBEAT(hb.clone())));
        let gcs = HEARTBEAT_DATA {
            autopilot: MavAutopilot::MAV_AUTOPILOT_INVALID,
            mavtype: MavType::MAV_TYPE_GCS,
            ..hb
        };
        assert!(!is_autopilot_heartbeat(&MavMessage::HEARTBEAT(gcs)));
    }

    fn frame(sys: u8, comp: u8, seq: u8, message: MavMessage) -> Vec<u8> {
        let mut b = Vec::new();
        mavlink::write_versioned_msg(
            &mut b,
            mavlink::MavlinkVersion::V2,
            MavHeader {
                system_id: sys.into(),
                component_id: comp,
                sequence: seq,
            },
            &message,
        )
        .unwrap();
        b
    }

    /// Every datagram `sock` receives within `for_ms`.
    fn drain(sock: &UdpSocket, for_ms: u64) -> Vec<Vec<u8>> {
        sock.set_read_timeout(Some(Duration::from_millis(20)))
            .unwrap();
        let t0 = std::time::Instant::now();
        let mut got = Vec::new();
        let mut buf = [0u8; 2048];
        while t0.elapsed() < Duration::from_millis(for_ms) {
            if let Ok(n) = sock.recv(&mut buf) {
                got.push(buf[..n].to_vec());
            }
        }
        got
    }

    #[test]
    fn forwards_between_udp_links_byte_for_byte_without_echo_or_duplicates() {
        // "autopilot" and "gcs" sockets; the router listens for each on its own port.
        let ap = UdpSocket::bind("127.0.0.1:0").unwrap();
        let gcs = UdpSocket::bind("127.0.0.1:0").unwrap();
        let ports: Vec<u16> = (0..2)
            .map(|_| {
                UdpSocket::bind("127.0.0.1:0")
                    .unwrap()
                    .local_addr()
                    .unwrap()
                    .port()
            })
            .collect();
        let router = RouterLink::new(vec![
            open(&format!("udpin:127.0.0.1:{}", ports[0])).unwrap(),
            open(&format!("udpin:127.0.0.1:{}", ports[1])).unwrap(),
        ])
        .unwrap();
        let hb = frame(
            1,
            1,
            7,
            MavMessage::HEARTBEAT(HEARTBEAT_DATA {
                autopilot: MavAutopilot::MAV_AUTOPILOT_ARDUPILOTMEGA,
                mavtype: MavType::MAV_TYPE_QUADROTOR,
                ..Default::default()
            }),
        );
        let gcs_hb = frame(
            255,
            190,
            3,
            MavMessage::HEARTBEAT(HEARTBEAT_DATA {
                autopilot: MavAutopilot::MAV_AUTOPILOT_INVALID,
                mavtype: MavType::MAV_TYPE_GCS,
                ..Default::default()
            }),
        );
        // The GCS speaks first so its link knows where to answer.
        gcs.send_to(&gcs_hb, ("127.0.0.1", ports[1])).unwrap();
        std::thread::sleep(Duration::from_millis(100));
        ap.send_to(&hb, ("127.0.0.1", ports[0])).unwrap();
        // The autopilot's HEARTBEAT reaches the GCS once, as sent; the GCS's reached the
        // autopilot's link only after the autopilot spoke (udpin answers the last sender).
        let at_gcs = drain(&gcs, 300);
        assert_eq!(at_gcs, vec![hb.clone()]);
        // A command from the GCS to the autopilot reaches it, and only it.
        let cmd = frame(
            255,
            190,
            4,
            MavMessage::COMMAND_LONG(COMMAND_LONG_DATA {
                target_system: 1,
                target_component: 1,
                param1: 1234.0,
                ..Default::default()
            }),
        );
        gcs.send_to(&cmd, ("127.0.0.1", ports[1])).unwrap();
        assert_eq!(drain(&ap, 300), vec![cmd]);
        assert!(drain(&gcs, 100).is_empty(), "echoed back");
        // The bridge saw all three.
        let mut seen = Vec::new();
        while let Some(f) = router.recv_frame(Duration::from_millis(50)).unwrap() {
            seen.push((f.header.system_id, f.header.sequence));
        }
        assert_eq!(seen, [(255, 3), (1, 7), (255, 4)]);
        // Our own broadcast goes to the autopilot's link only; a targeted one by the table.
        let own = |m: MavMessage| Outgoing {
            header: MavHeader {
                system_id: 1,
                component_id: 191,
                sequence: 0,
            },
            message: m,
        };
        let mut logged = 0;
        router
            .send_seen(
                &own(MavMessage::HEARTBEAT(HEARTBEAT_DATA::default())),
                &mut |_| logged += 1,
            )
            .unwrap();
        assert_eq!(logged, 1);
        assert_eq!(drain(&ap, 200).len(), 1);
        assert!(drain(&gcs, 50).is_empty());
        router
            .send(&own(MavMessage::TIMESYNC(TIMESYNC_DATA {
                tc1: 5,
                ts1: 6,
                target_system: 255,
                target_component: 190,
            })))
            .unwrap();
        assert_eq!(drain(&gcs, 200).len(), 1);
        assert!(drain(&ap, 50).is_empty());
        let c = router.counters();
        assert_eq!((c.received, c.forwarded, c.forward_errors), (3, 2, 0));
        // The same frame heard on both links (a loop, or the vehicle on two radios) is taken once:
        // not forwarded again, not handed to the bridge twice.
        let hb2 = frame(1, 1, 8, MavMessage::HEARTBEAT(HEARTBEAT_DATA::default()));
        ap.send_to(&hb2, ("127.0.0.1", ports[0])).unwrap();
        gcs.send_to(&hb2, ("127.0.0.1", ports[1])).unwrap();
        let mut got = Vec::new();
        while let Some(f) = router.recv_frame(Duration::from_millis(100)).unwrap() {
            got.push(f.header.sequence);
        }
        assert_eq!(got, [8]);
        assert_eq!(router.counters().duplicates, 1);
        // One copy forwarded, to the link it did not come from first.
        assert_eq!(drain(&ap, 100).len() + drain(&gcs, 100).len(), 1);
    }

    #[test]
    fn the_same_bytes_are_a_duplicate_only_within_the_window() {
        let mut r = Recent::default();
        assert!(r.fresh(b"abc"));
        assert!(!r.fresh(b"abc"));
        assert!(r.fresh(b"abd"));
        std::thread::sleep(DEDUP_WINDOW + Duration::from_millis(20));
        assert!(r.fresh(b"abc"));
    }
}
