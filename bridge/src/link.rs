//! MAVLink transports by address (docs/mavlink.md, "Transports"): UDP (`udpout:`, `udpin:`/`udp:`,
//! `udp://BIND@REMOTE`), TCP client (`tcp:HOST:PORT`, reconnecting with backoff) and server
//! (`tcpin:PORT`, several clients at once), serial (`serial:DEV:BAUD`).
//! No paper equations. Framing is the `mavlink` crate's; sockets and ports are ours, with timeouts.

use crate::address::{Address, AddressError};
use crate::core::Outgoing;
use crate::signing::{Signer, SigningCounters, Verdict};
use mavlink::dialects::development::MavMessage;
use mavlink::error::MessageReadError;
use mavlink::{MAVLinkMessageRaw, MavHeader, MavlinkReader, MavlinkVersion, Message};
use std::io::{self, Read};
use std::net::{SocketAddr, TcpListener, TcpStream, ToSocketAddrs, UdpSocket};
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::{mpsc, Arc, Mutex};
use std::time::{Duration, Instant};

/// A transport failure, naming the address.
#[derive(Debug, thiserror::Error)]
pub enum LinkError {
    /// The address string does not parse.
    #[error("MAVLink address: {0}")]
    Address(#[from] AddressError),
    /// The address is a device kind that cannot carry MAVLink.
    #[error("MAVLink address {0} is not a UDP, TCP or serial address (udpout:, udpin:, tcp:, tcpin:, serial:)")]
    NotMavlink(String),
    /// The host name did not resolve.
    #[error("MAVLink address {address}: cannot resolve host: {source}")]
    Resolve {
        /// The address as given.
        address: String,
        /// Why.
        source: io::Error,
    },
    /// Opening or using the socket or port failed.
    #[error("MAVLink link {address}: {source}")]
    Io {
        /// The address as given.
        address: String,
        /// Why.
        source: io::Error,
    },
    /// Opening the serial port failed.
    #[error("MAVLink link {address}: {source}")]
    Serial {
        /// The address as given.
        address: String,
        /// Why.
        source: serialport::Error,
    },
}

impl LinkError {
    /// Whether the device or host is unavailable (exit 69: an unresolvable host, a serial port
    /// that is missing or busy, a socket that cannot be bound) rather than the address being bad.
    pub fn is_unavailable(&self) -> bool {
        matches!(
            self,
            LinkError::Resolve { .. } | LinkError::Io { .. } | LinkError::Serial { .. }
        )
    }
}

/// One frame as it arrived: decoded, with the bytes it came as (for forwarding and the tlog).
#[derive(Debug, Clone, PartialEq)]
pub struct Frame {
    /// The sender's header.
    pub header: MavHeader,
    /// The decoded message.
    pub message: MavMessage,
    /// The frame's bytes as received (signature included).
    pub raw: Vec<u8>,
}

/// Something MAVLink messages go over. Sends and receives may run on different threads.
pub trait Link: Send + Sync {
    /// Write one message; `Ok(0)` when there is no peer to send to yet (udpin before any packet).
    fn send(&self, out: &Outgoing) -> Result<usize, LinkError> {
        self.send_seen(out, &mut |_| {})
    }
    /// Write one message and hand `seen` the bytes put on the wire (once, however many peers).
    fn send_seen(&self, out: &Outgoing, seen: &mut dyn FnMut(&[u8])) -> Result<usize, LinkError>;
    /// Write an already-framed message as it is (forwarding: its sender's signature and sequence kept).
    fn send_raw(&self, frame: &[u8]) -> Result<usize, LinkError>;
    /// Wait up to `timeout` for one frame; `Ok(None)` on timeout.
    fn recv_frame(&self, timeout: Duration) -> Result<Option<Frame>, LinkError>;
    /// Wait up to `timeout` for one message; `Ok(None)` on timeout.
    fn recv(&self, timeout: Duration) -> Result<Option<(MavHeader, MavMessage)>, LinkError> {
        Ok(self.recv_frame(timeout)?.map(|f| (f.header, f.message)))
    }
    /// The address, for logs.
    fn describe(&self) -> String;
    /// Whether this link signs what it sends and drops unsigned or badly signed input.
    fn signing(&self) -> bool {
        false
    }
    /// What signature checking has dropped so far (all zero when not signing).
    fn signing_counters(&self) -> SigningCounters {
        SigningCounters::default()
    }
}

/// Open the link an address names.
pub fn open(address: &str) -> Result<Box<dyn Link>, LinkError> {
    open_signed(address, None)
}

/// Open the link an address names; with a signer, MAVLink 2 signing is on (docs/security.md).
pub fn open_signed(address: &str, signer: Option<Signer>) -> Result<Box<dyn Link>, LinkError> {
    let a: Address = address.parse()?;
    open_address(&a, signer)
}

/// Open the link a parsed address names (signed with a signer).
pub fn open_address(a: &Address, signer: Option<Signer>) -> Result<Box<dyn Link>, LinkError> {
    match a {
        Address::UdpOut { .. } | Address::UdpIn { .. } | Address::UdpBound { .. } => {
            Ok(Box::new(UdpLink::open(a)?.with_signer(signer)))
        }
        Address::TcpClient { .. } => Ok(Box::new(TcpClientLink::open(a, signer)?)),
        Address::TcpServer { .. } => Ok(Box::new(TcpServerLink::open(a, signer)?)),
        Address::Serial { .. } => Ok(Box::new(SerialLink::open(a)?.with_signer(signer))),
        _ => Err(LinkError::NotMavlink(a.to_string())),
    }
}

fn raw_bytes(raw: &MAVLinkMessageRaw) -> &[u8] {
    match raw {
        MAVLinkMessageRaw::V1(m) => m.raw_bytes(),
        MAVLinkMessageRaw::V2(m) => m.raw_bytes(),
    }
}

fn encode(out: &Outgoing, signer: Option<&Signer>) -> Vec<u8> {
    let mut buf = Vec::with_capacity(280);
    // Writing into a Vec cannot fail.
    let _ = mavlink::write_versioned_msg_signed(
        &mut buf,
        MavlinkVersion::V2,
        out.header,
        &out.message,
        signer.map(Signer::data),
    );
    buf
}

/// Signature checking on the receive side, shared by both transports.
#[derive(Default)]
struct Verifier {
    signer: Option<Signer>,
    counters: Mutex<SigningCounters>,
    last_log_s: Mutex<Option<std::time::Instant>>,
}

impl Verifier {
    fn new(signer: Option<Signer>) -> Self {
        Verifier {
            signer,
            ..Default::default()
        }
    }

    fn counters(&self) -> SigningCounters {
        *self.counters.lock().unwrap_or_else(|e| e.into_inner())
    }

    /// Whether the frame may be decoded; counts and (rate-limited) logs what is dropped.
    fn admit(&self, raw: &MAVLinkMessageRaw, address: &str) -> bool {
        let Some(signer) = &self.signer else {
            return true;
        };
        let verdict = match raw {
            MAVLinkMessageRaw::V1(_) => Verdict::Unsigned,
            MAVLinkMessageRaw::V2(f) => signer.check(f),
        };
        let mut c = self.counters.lock().unwrap_or_else(|e| e.into_inner());
        match verdict {
            Verdict::Good => {
                c.good += 1;
                return true;
            }
            Verdict::Unsigned => c.unsigned_dropped += 1,
            Verdict::Bad => c.bad_signature_dropped += 1,
        }
        let snapshot = *c;
        drop(c);
        let mut last = self.last_log_s.lock().unwrap_or_else(|e| e.into_inner());
        if last.is_none_or(|t| t.elapsed() >= Duration::from_secs(5)) {
            *last = Some(std::time::Instant::now());
            tracing::warn!(
                link = address,
                sysid = raw.system_id(),
                compid = raw.component_id(),
                msgid = raw.message_id(),
                unsigned_dropped = snapshot.unsigned_dropped,
                bad_signature_dropped = snapshot.bad_signature_dropped,
                "MAVLink signing: dropped a {} frame",
                if verdict == Verdict::Unsigned {
                    "unsigned"
                } else {
                    "badly signed"
                }
            );
        }
        false
    }
}

/// Reads whole datagrams and hands their bytes to the frame decoder.
struct DatagramSource {
    socket: UdpSocket,
    pending: Vec<u8>,
    at: usize,
    last_peer: Option<SocketAddr>,
}

impl Read for DatagramSource {
    fn read(&mut self, dest: &mut [u8]) -> io::Result<usize> {
        if self.at >= self.pending.len() {
            self.pending.resize(65_536, 0);
            let (n, from) = self.socket.recv_from(&mut self.pending)?;
            self.pending.truncate(n);
            self.at = 0;
            self.last_peer = Some(from);
        }
        let n = dest.len().min(self.pending.len() - self.at);
        dest[..n].copy_from_slice(&self.pending[self.at..self.at + n]);
        self.at += n;
        Ok(n)
    }
}

/// UDP link: `udpout` sends to a fixed peer; `udpin` listens and answers whoever spoke last.
pub struct UdpLink {
    address: String,
    socket: UdpSocket,
    fixed_peer: Option<SocketAddr>,
    learned_peer: Mutex<Option<SocketAddr>>,
    reader: Mutex<MavlinkReader<DatagramSource>>,
    verifier: Verifier,
}

fn resolve(address: &str, host: &str, port: u16) -> Result<SocketAddr, LinkError> {
    let hp = format!("{host}:{port}");
    hp.to_socket_addrs()
        .map_err(|source| LinkError::Resolve {
            address: address.to_string(),
            source,
        })?
        .next()
        .ok_or_else(|| LinkError::Resolve {
            address: address.to_string(),
            source: io::Error::new(io::ErrorKind::NotFound, "no address for host"),
        })
}

impl UdpLink {
    /// Bind (udpin) or bind an ephemeral port aimed at the peer (udpout).
    pub fn open(a: &Address) -> Result<Self, LinkError> {
        let address = a.to_string();
        let io_err = |source| LinkError::Io {
            address: address.clone(),
            source,
        };
        let (socket, fixed_peer) = match a {
            Address::UdpIn { host, port } => {
                let local = resolve(&address, host, *port)?;
                (UdpSocket::bind(local).map_err(io_err)?, None)
            }
            Address::UdpBound {
                bind_host,
                bind_port,
                host,
                port,
            } => {
                let local = resolve(&address, bind_host, *bind_port)?;
                let peer = resolve(&address, host, *port)?;
                (UdpSocket::bind(local).map_err(io_err)?, Some(peer))
            }
            Address::UdpOut { host, port } => {
                let peer = resolve(&address, host, *port)?;
                let any: SocketAddr = if peer.is_ipv4() {
                    ([0, 0, 0, 0], 0).into()
                } else {
                    (std::net::Ipv6Addr::UNSPECIFIED, 0).into()
                };
                (UdpSocket::bind(any).map_err(io_err)?, Some(peer))
            }
            _ => return Err(LinkError::NotMavlink(address)),
        };
        let reader_socket = socket.try_clone().map_err(io_err)?;
        Ok(UdpLink {
            socket,
            fixed_peer,
            learned_peer: Mutex::new(None),
            reader: Mutex::new(MavlinkReader::new(DatagramSource {
                socket: reader_socket,
                pending: Vec::new(),
                at: 0,
                last_peer: None,
            })),
            address,
            verifier: Verifier::default(),
        })
    }

    /// Turn MAVLink 2 signing on (with a signer) for this link.
    pub fn with_signer(mut self, signer: Option<Signer>) -> Self {
        self.verifier = Verifier::new(signer);
        self
    }

    /// The local socket address (the bound port of a udpout link, for tests and logs).
    pub fn local_addr(&self) -> io::Result<SocketAddr> {
        self.socket.local_addr()
    }
}

fn is_timeout(e: &io::Error) -> bool {
    matches!(
        e.kind(),
        io::ErrorKind::WouldBlock | io::ErrorKind::TimedOut
    )
}

/// Read one message from `reader`, treating unknown or malformed frames as noise.
fn read_one<R: Read>(
    reader: &mut MavlinkReader<R>,
    deadline: std::time::Instant,
    address: &str,
    verifier: &Verifier,
    mut before_read: impl FnMut(&mut MavlinkReader<R>, Duration) -> io::Result<()>,
) -> Result<Option<Frame>, LinkError> {
    loop {
        let left = deadline.saturating_duration_since(std::time::Instant::now());
        if left.is_zero() {
            return Ok(None);
        }
        before_read(reader, left).map_err(|source| LinkError::Io {
            address: address.to_string(),
            source,
        })?;
        match reader.read_any_raw_message::<MavMessage>() {
            Ok(raw) => {
                if !verifier.admit(&raw, address) {
                    continue;
                }
                match MavMessage::parse(raw.version(), raw.message_id(), raw.payload()) {
                    Ok(message) => {
                        let header = MavHeader {
                            system_id: raw.system_id(),
                            component_id: raw.component_id(),
                            sequence: raw.sequence(),
                        };
                        return Ok(Some(Frame {
                            header,
                            message,
                            raw: raw_bytes(&raw).to_vec(),
                        }));
                    }
                    Err(e) => {
                        tracing::trace!(link = address, "skipped MAVLink frame: {e}");
                        continue;
                    }
                }
            }
            Err(MessageReadError::Io(e)) if is_timeout(&e) => return Ok(None),
            // A datagram or read ended mid-frame: the decoder keeps the partial frame.
            Err(MessageReadError::Io(e)) if e.kind() == io::ErrorKind::UnexpectedEof => continue,
            Err(MessageReadError::Io(e)) if e.kind() == io::ErrorKind::Interrupted => continue,
            // Windows-only UDP quirk and ICMP port-unreachable on Linux: the peer is not up yet.
            Err(MessageReadError::Io(e)) if e.kind() == io::ErrorKind::ConnectionRefused => {
                std::thread::sleep(left.min(Duration::from_millis(5)));
                continue;
            }
            Err(MessageReadError::Io(source)) => {
                return Err(LinkError::Io {
                    address: address.to_string(),
                    source,
                })
            }
            // A message of another dialect or a bad payload: skip it.
            Err(MessageReadError::Parse(e)) => {
                tracing::trace!(link = address, "skipped MAVLink frame: {e}");
                continue;
            }
        }
    }
}

impl UdpLink {
    /// Where a datagram goes: the fixed peer, else whoever spoke last (`None`: nobody yet).
    fn peer(&self) -> Option<SocketAddr> {
        self.fixed_peer
            .or(*self.learned_peer.lock().unwrap_or_else(|e| e.into_inner()))
    }
}

impl Link for UdpLink {
    fn send_seen(&self, out: &Outgoing, seen: &mut dyn FnMut(&[u8])) -> Result<usize, LinkError> {
        if self.peer().is_none() {
            return Ok(0);
        }
        let buf = encode(out, self.verifier.signer.as_ref());
        let n = self.send_raw(&buf)?;
        seen(&buf);
        Ok(n)
    }

    fn send_raw(&self, frame: &[u8]) -> Result<usize, LinkError> {
        let Some(peer) = self.peer() else {
            return Ok(0);
        };
        match self.socket.send_to(frame, peer) {
            Ok(n) => Ok(n),
            // Nobody listening yet on loopback: the datagram is lost, as on a radio.
            Err(e) if e.kind() == io::ErrorKind::ConnectionRefused => Ok(0),
            Err(source) => Err(LinkError::Io {
                address: self.address.clone(),
                source,
            }),
        }
    }

    fn recv_frame(&self, timeout: Duration) -> Result<Option<Frame>, LinkError> {
        let deadline = std::time::Instant::now() + timeout;
        let mut reader = self.reader.lock().unwrap_or_else(|e| e.into_inner());
        let got = read_one(
            &mut reader,
            deadline,
            &self.address,
            &self.verifier,
            |r, left| {
                r.get_mut()
                    .socket
                    .set_read_timeout(Some(left.max(Duration::from_millis(1))))
            },
        )?;
        if got.is_some() {
            if let Some(p) = reader.get_ref().last_peer {
                *self.learned_peer.lock().unwrap_or_else(|e| e.into_inner()) = Some(p);
            }
        }
        Ok(got)
    }

    fn describe(&self) -> String {
        self.address.clone()
    }

    fn signing(&self) -> bool {
        self.verifier.signer.is_some()
    }

    fn signing_counters(&self) -> SigningCounters {
        self.verifier.counters()
    }
}

/// Serial link, 8N1, no flow control.
pub struct SerialLink {
    address: String,
    writer: Mutex<Box<dyn serialport::SerialPort>>,
    reader: Mutex<MavlinkReader<Box<dyn serialport::SerialPort>>>,
    verifier: Verifier,
}

impl SerialLink {
    /// Open the port an address names.
    pub fn open(a: &Address) -> Result<Self, LinkError> {
        let address = a.to_string();
        let Address::Serial { path, baud } = a else {
            return Err(LinkError::NotMavlink(address));
        };
        let serr = |source| LinkError::Serial {
            address: address.clone(),
            source,
        };
        let port = serialport::new(path, *baud)
            .data_bits(serialport::DataBits::Eight)
            .parity(serialport::Parity::None)
            .stop_bits(serialport::StopBits::One)
            .flow_control(serialport::FlowControl::None)
            .timeout(Duration::from_millis(20))
            .open()
            .map_err(serr)?;
        let writer = port.try_clone().map_err(serr)?;
        Ok(SerialLink {
            writer: Mutex::new(writer),
            reader: Mutex::new(MavlinkReader::new(port)),
            address,
            verifier: Verifier::default(),
        })
    }

    /// Turn MAVLink 2 signing on (with a signer) for this link.
    pub fn with_signer(mut self, signer: Option<Signer>) -> Self {
        self.verifier = Verifier::new(signer);
        self
    }
}

impl Link for SerialLink {
    fn send_seen(&self, out: &Outgoing, seen: &mut dyn FnMut(&[u8])) -> Result<usize, LinkError> {
        let buf = encode(out, self.verifier.signer.as_ref());
        let n = self.send_raw(&buf)?;
        seen(&buf);
        Ok(n)
    }

    fn send_raw(&self, frame: &[u8]) -> Result<usize, LinkError> {
        let mut w = self.writer.lock().unwrap_or_else(|e| e.into_inner());
        io::Write::write_all(&mut *w, frame)
            .map(|_| frame.len())
            .map_err(|source| LinkError::Io {
                address: self.address.clone(),
                source,
            })
    }

    fn recv_frame(&self, timeout: Duration) -> Result<Option<Frame>, LinkError> {
        let deadline = std::time::Instant::now() + timeout;
        let mut reader = self.reader.lock().unwrap_or_else(|e| e.into_inner());
        read_one(
            &mut reader,
            deadline,
            &self.address,
            &self.verifier,
            |r, left| {
                r.get_mut()
                    .set_timeout(left.max(Duration::from_millis(1)))
                    .map_err(io::Error::other)
            },
        )
    }

    fn describe(&self) -> String {
        self.address.clone()
    }

    fn signing(&self) -> bool {
        self.verifier.signer.is_some()
    }

    fn signing_counters(&self) -> SigningCounters {
        self.verifier.counters()
    }
}

/// A TCP stream as the frame decoder reads it: the peer closing is an error, not a short read.
struct TcpSource(TcpStream);

impl Read for TcpSource {
    fn read(&mut self, dest: &mut [u8]) -> io::Result<usize> {
        match self.0.read(dest)? {
            0 if !dest.is_empty() => Err(io::Error::new(
                io::ErrorKind::ConnectionAborted,
                "connection closed by the peer",
            )),
            n => Ok(n),
        }
    }
}

/// First and longest wait between two connection attempts of a TCP client link.
const BACKOFF_MIN: Duration = Duration::from_millis(100);
const BACKOFF_MAX: Duration = Duration::from_secs(2);
/// A write that cannot go out within this drops the connection (an autopilot that stalled).
const TCP_WRITE_TIMEOUT: Duration = Duration::from_secs(1);

/// When the next connection attempt is due, and how long the one after waits.
struct Backoff {
    next_at: Instant,
    delay: Duration,
    failures: u64,
}

impl Backoff {
    fn failed(&mut self) {
        self.failures += 1;
        self.next_at = Instant::now() + self.delay;
        self.delay = (self.delay * 2).min(BACKOFF_MAX);
    }
}

/// TCP client (`tcp:HOST:PORT`): connects, and when the server goes away (the autopilot or SITL
/// restarts) reconnects with backoff (0.1 s doubling to 2 s, reset once a frame arrives again).
/// Sends while disconnected are dropped (`Ok(0)`).
pub struct TcpClientLink {
    address: String,
    peer: SocketAddr,
    writer: Mutex<Option<TcpStream>>,
    reader: Mutex<Option<MavlinkReader<TcpSource>>>,
    backoff: Mutex<Backoff>,
    connects: AtomicU64,
    verifier: Verifier,
}

impl TcpClientLink {
    /// Resolve the server and try a first connection (a server not up yet is retried, logged).
    pub fn open(a: &Address, signer: Option<Signer>) -> Result<Self, LinkError> {
        let address = a.to_string();
        let Address::TcpClient { host, port } = a else {
            return Err(LinkError::NotMavlink(address));
        };
        let peer = resolve(&address, host, *port)?;
        let link = TcpClientLink {
            address,
            peer,
            writer: Mutex::new(None),
            reader: Mutex::new(None),
            backoff: Mutex::new(Backoff {
                next_at: Instant::now(),
                delay: BACKOFF_MIN,
                failures: 0,
            }),
            connects: AtomicU64::new(0),
            verifier: Verifier::new(signer),
        };
        {
            let mut r = link.reader.lock().unwrap_or_else(|e| e.into_inner());
            link.try_connect(&mut r);
        }
        Ok(link)
    }

    /// How many times a connection was made (1 after the first; more after reconnects).
    pub fn connections(&self) -> u64 {
        self.connects.load(Ordering::Relaxed)
    }

    /// Connect if an attempt is due; true when connected afterwards.
    fn try_connect(&self, reader: &mut Option<MavlinkReader<TcpSource>>) -> bool {
        if reader.is_some() {
            return true;
        }
        let mut b = self.backoff.lock().unwrap_or_else(|e| e.into_inner());
        if Instant::now() < b.next_at {
            return false;
        }
        let connected = TcpStream::connect_timeout(&self.peer, Duration::from_millis(250))
            .and_then(|s| {
                s.set_nodelay(true)?;
                s.set_write_timeout(Some(TCP_WRITE_TIMEOUT))?;
                Ok((s.try_clone()?, s))
            });
        match connected {
            Ok((w, r)) => {
                let n = self.connects.fetch_add(1, Ordering::Relaxed) + 1;
                tracing::info!(link = %self.address, connection = n, "MAVLink TCP connected");
                *self.writer.lock().unwrap_or_else(|e| e.into_inner()) = Some(w);
                *reader = Some(MavlinkReader::new(TcpSource(r)));
                true
            }
            Err(e) => {
                b.failed();
                if b.failures == 1 || b.failures.is_multiple_of(30) {
                    tracing::warn!(
                        link = %self.address,
                        attempts = b.failures,
                        "MAVLink TCP: cannot connect ({e}); retrying every {:.1} s at most",
                        BACKOFF_MAX.as_secs_f64()
                    );
                }
                false
            }
        }
    }

    /// Forget the connection (the peer closed it or a write failed); the next receive reconnects.
    fn disconnect(
        &self,
        reader: &mut Option<MavlinkReader<TcpSource>>,
        why: &dyn std::fmt::Display,
    ) {
        if reader.take().is_some() {
            tracing::warn!(link = %self.address, "MAVLink TCP connection lost ({why}); reconnecting");
        }
        *self.writer.lock().unwrap_or_else(|e| e.into_inner()) = None;
        self.backoff
            .lock()
            .unwrap_or_else(|e| e.into_inner())
            .failed();
    }
}

impl Link for TcpClientLink {
    fn send_seen(&self, out: &Outgoing, seen: &mut dyn FnMut(&[u8])) -> Result<usize, LinkError> {
        let buf = encode(out, self.verifier.signer.as_ref());
        let n = self.send_raw(&buf)?;
        if n > 0 {
            seen(&buf);
        }
        Ok(n)
    }

    fn send_raw(&self, frame: &[u8]) -> Result<usize, LinkError> {
        let mut w = self.writer.lock().unwrap_or_else(|e| e.into_inner());
        let Some(stream) = w.as_mut() else {
            return Ok(0);
        };
        match io::Write::write_all(stream, frame) {
            Ok(()) => Ok(frame.len()),
            Err(source) => {
                // The receive side sees the close too and reconnects; this write is lost.
                let _ = stream.shutdown(std::net::Shutdown::Both);
                *w = None;
                Err(LinkError::Io {
                    address: self.address.clone(),
                    source,
                })
            }
        }
    }

    fn recv_frame(&self, timeout: Duration) -> Result<Option<Frame>, LinkError> {
        let deadline = Instant::now() + timeout;
        let mut reader = self.reader.lock().unwrap_or_else(|e| e.into_inner());
        if !self.try_connect(&mut reader) {
            let due = self
                .backoff
                .lock()
                .unwrap_or_else(|e| e.into_inner())
                .next_at;
            std::thread::sleep(due.min(deadline).saturating_duration_since(Instant::now()));
            return Ok(None);
        }
        let Some(r) = reader.as_mut() else {
            return Ok(None);
        };
        match read_one(r, deadline, &self.address, &self.verifier, |r, left| {
            r.get_mut()
                .0
                .set_read_timeout(Some(left.max(Duration::from_millis(1))))
        }) {
            Ok(got) => {
                if got.is_some() {
                    let mut b = self.backoff.lock().unwrap_or_else(|e| e.into_inner());
                    b.delay = BACKOFF_MIN;
                    b.failures = 0;
                }
                Ok(got)
            }
            Err(e) => {
                self.disconnect(&mut reader, &e);
                Ok(None)
            }
        }
    }

    fn describe(&self) -> String {
        self.address.clone()
    }

    fn signing(&self) -> bool {
        self.verifier.signer.is_some()
    }

    fn signing_counters(&self) -> SigningCounters {
        self.verifier.counters()
    }
}

/// How long a TCP server's threads block before looking at the stop flag.
const SERVER_TICK: Duration = Duration::from_millis(50);

/// TCP server (`tcpin:[HOST:]PORT`): accepts any number of clients; what we send goes to every
/// connected client, what any client sends is received. A client leaving is forgotten.
pub struct TcpServerLink {
    address: String,
    local: SocketAddr,
    clients: Arc<Mutex<Vec<(u64, TcpStream)>>>,
    frames: Mutex<mpsc::Receiver<Frame>>,
    stop: Arc<AtomicBool>,
    verifier: Arc<Verifier>,
    acceptor: Option<std::thread::JoinHandle<()>>,
}

impl TcpServerLink {
    /// Bind and start accepting clients.
    pub fn open(a: &Address, signer: Option<Signer>) -> Result<Self, LinkError> {
        let address = a.to_string();
        let Address::TcpServer { host, port } = a else {
            return Err(LinkError::NotMavlink(address));
        };
        let io_err = |source| LinkError::Io {
            address: address.clone(),
            source,
        };
        let listener = TcpListener::bind(resolve(&address, host, *port)?).map_err(io_err)?;
        listener.set_nonblocking(true).map_err(io_err)?;
        let local = listener.local_addr().map_err(io_err)?;
        let clients = Arc::new(Mutex::new(Vec::new()));
        let stop = Arc::new(AtomicBool::new(false));
        let verifier = Arc::new(Verifier::new(signer));
        let (tx, rx) = mpsc::channel();
        let acceptor = {
            let (clients, stop, verifier, name) = (
                clients.clone(),
                stop.clone(),
                verifier.clone(),
                address.clone(),
            );
            std::thread::Builder::new()
                .name("mavlink-tcpin".into())
                .spawn(move || accept_clients(listener, &name, &clients, &stop, &verifier, &tx))
                .map_err(io_err)?
        };
        Ok(TcpServerLink {
            address,
            local,
            clients,
            frames: Mutex::new(rx),
            stop,
            verifier,
            acceptor: Some(acceptor),
        })
    }

    /// The bound address.
    pub fn local_addr(&self) -> SocketAddr {
        self.local
    }

    /// Clients connected now.
    pub fn clients(&self) -> usize {
        self.clients.lock().unwrap_or_else(|e| e.into_inner()).len()
    }
}

/// The acceptor thread: every new client gets a reader thread feeding `tx`.
fn accept_clients(
    listener: TcpListener,
    address: &str,
    clients: &Arc<Mutex<Vec<(u64, TcpStream)>>>,
    stop: &Arc<AtomicBool>,
    verifier: &Arc<Verifier>,
    tx: &mpsc::Sender<Frame>,
) {
    let mut next_id = 0u64;
    while !stop.load(Ordering::SeqCst) {
        let (stream, from) = match listener.accept() {
            Ok(c) => c,
            Err(e) if is_timeout(&e) => {
                std::thread::sleep(SERVER_TICK);
                continue;
            }
            Err(e) => {
                tracing::warn!(link = address, "MAVLink TCP accept failed: {e}");
                std::thread::sleep(SERVER_TICK);
                continue;
            }
        };
        let setup = stream
            .set_nonblocking(false)
            .and_then(|_| stream.set_nodelay(true))
            .and_then(|_| stream.set_write_timeout(Some(TCP_WRITE_TIMEOUT)))
            .and_then(|_| stream.set_read_timeout(Some(SERVER_TICK)))
            .and_then(|_| stream.try_clone());
        let writer = match setup {
            Ok(w) => w,
            Err(e) => {
                tracing::warn!(link = address, %from, "MAVLink TCP client refused: {e}");
                continue;
            }
        };
        next_id += 1;
        let id = next_id;
        clients
            .lock()
            .unwrap_or_else(|e| e.into_inner())
            .push((id, writer));
        tracing::info!(link = address, %from, "MAVLink TCP client connected");
        let (clients, stop, verifier, tx, name) = (
            clients.clone(),
            stop.clone(),
            verifier.clone(),
            tx.clone(),
            address.to_string(),
        );
        let spawned = std::thread::Builder::new()
            .name("mavlink-tcpin-client".into())
            .spawn(move || {
                let mut reader = MavlinkReader::new(TcpSource(stream));
                while !stop.load(Ordering::SeqCst) {
                    let deadline = Instant::now() + SERVER_TICK;
                    match read_one(&mut reader, deadline, &name, &verifier, |_, _| Ok(())) {
                        Ok(Some(f)) => {
                            if tx.send(f).is_err() {
                                break;
                            }
                        }
                        Ok(None) => {}
                        Err(e) => {
                            tracing::info!(link = %name, %from, "MAVLink TCP client left ({e})");
                            break;
                        }
                    }
                }
                clients
                    .lock()
                    .unwrap_or_else(|e| e.into_inner())
                    .retain(|(c, _)| *c != id);
            });
        if let Err(e) = spawned {
            tracing::warn!(link = address, "MAVLink TCP client thread: {e}");
        }
    }
}

impl Drop for TcpServerLink {
    fn drop(&mut self) {
        self.stop.store(true, Ordering::SeqCst);
        for (_, c) in self
            .clients
            .lock()
            .unwrap_or_else(|e| e.into_inner())
            .iter()
        {
            let _ = c.shutdown(std::net::Shutdown::Both);
        }
        if let Some(t) = self.acceptor.take() {
            let _ = t.join();
        }
    }
}

impl Link for TcpServerLink {
    fn send_seen(&self, out: &Outgoing, seen: &mut dyn FnMut(&[u8])) -> Result<usize, LinkError> {
        let buf = encode(out, self.verifier.signer.as_ref());
        let n = self.send_raw(&buf)?;
        if n > 0 {
            seen(&buf);
        }
        Ok(n)
    }

    fn send_raw(&self, frame: &[u8]) -> Result<usize, LinkError> {
        let mut clients = self.clients.lock().unwrap_or_else(|e| e.into_inner());
        let mut bytes = 0;
        clients.retain_mut(|(_, c)| match io::Write::write_all(c, frame) {
            Ok(()) => {
                bytes += frame.len();
                true
            }
            Err(e) => {
                tracing::info!(link = %self.address, "MAVLink TCP client dropped ({e})");
                let _ = c.shutdown(std::net::Shutdown::Both);
                false
            }
        });
        Ok(bytes)
    }

    fn recv_frame(&self, timeout: Duration) -> Result<Option<Frame>, LinkError> {
        let rx = self.frames.lock().unwrap_or_else(|e| e.into_inner());
        match rx.recv_timeout(timeout) {
            Ok(f) => Ok(Some(f)),
            Err(mpsc::RecvTimeoutError::Timeout) => Ok(None),
            Err(mpsc::RecvTimeoutError::Disconnected) => {
                std::thread::sleep(timeout);
                Ok(None)
            }
        }
    }

    fn describe(&self) -> String {
        self.address.clone()
    }

    fn signing(&self) -> bool {
        self.verifier.signer.is_some()
    }

    fn signing_counters(&self) -> SigningCounters {
        self.verifier.counters()
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use mavlink::dialects::development::{HEARTBEAT_DATA, TIMESYNC_DATA};

    fn out(seq: u8, ts1: i64) -> Outgoing {
        Outgoing {
            header: MavHeader {
                system_id: 7,
                component_id: 191,
                sequence: seq,
            },
            message: MavMessage::TIMESYNC(TIMESYNC_DATA {
                tc1: 0,
                ts1,
                target_system: 0,
                target_component: 0,
            }),
        }
    }

    #[test]
    fn rejects_non_mavlink_addresses_by_name() {
        let e = open("v4l2:/dev/video0").err().unwrap();
        assert!(e.to_string().contains("v4l2:/dev/video0"), "{e}");
        let e = open("udpout:127.0.0.1").err().unwrap();
        assert!(e.to_string().contains("port"), "{e}");
        let e = open("serial:/dev/does-not-exist-crhf:57600").err().unwrap();
        assert!(e.to_string().contains("/dev/does-not-exist-crhf"), "{e}");
    }

    #[test]
    fn udpout_to_udpin_and_back() {
        // Pick a free port for the listener.
        let port = UdpSocket::bind("127.0.0.1:0")
            .unwrap()
            .local_addr()
            .unwrap()
            .port();
        let server = open(&format!("udpin:127.0.0.1:{port}")).unwrap();
        let client = open(&format!("udpout:127.0.0.1:{port}")).unwrap();
        // udpin has nobody to answer until someone speaks.
        assert_eq!(server.send(&out(0, 1)).unwrap(), 0);
        assert!(client.send(&out(1, 42)).unwrap() > 0);
        let (h, m) = server.recv(Duration::from_secs(2)).unwrap().unwrap();
        assert_eq!((h.system_id, h.component_id, h.sequence), (7, 191, 1));
        assert_eq!(m, out(1, 42).message);
        // Now the server knows where to answer.
        assert!(server.send(&out(2, 43)).unwrap() > 0);
        let (_, m) = client.recv(Duration::from_secs(2)).unwrap().unwrap();
        assert_eq!(m, out(2, 43).message);
        // Nothing more: a timeout, not an error.
        assert!(client.recv(Duration::from_millis(30)).unwrap().is_none());
    }

    #[test]
    fn garbage_and_unknown_messages_between_frames_are_skipped() {
        let port = UdpSocket::bind("127.0.0.1:0")
            .unwrap()
            .local_addr()
            .unwrap()
            .port();
        let server = open(&format!("udpin:127.0.0.1:{port}")).unwrap();
        let raw = UdpSocket::bind("127.0.0.1:0").unwrap();
        let dest = format!("127.0.0.1:{port}");
        raw.send_to(b"\xfd\x05garbage\x00\x01", &dest).unwrap();
        // Two frames in one datagram.
        let mut two = encode(&out(5, 1), None);
        two.extend(encode(&out(6, 2), None));
        raw.send_to(&two, &dest).unwrap();
        let a = server.recv(Duration::from_secs(2)).unwrap().unwrap();
        let b = server.recv(Duration::from_secs(2)).unwrap().unwrap();
        assert_eq!((a.0.sequence, b.0.sequence), (5, 6));
    }

    #[test]
    fn signed_links_sign_what_they_send_and_drop_unsigned_or_foreign_signed_input() {
        let port = UdpSocket::bind("127.0.0.1:0")
            .unwrap()
            .local_addr()
            .unwrap()
            .port();
        let key = [0x5a; 32];
        let server = open_signed(
            &format!("udpin:127.0.0.1:{port}"),
            Some(Signer::new(key, 1)),
        )
        .unwrap();
        assert!(server.signing());
        let good = open_signed(
            &format!("udpout:127.0.0.1:{port}"),
            Some(Signer::new(key, 2)),
        )
        .unwrap();
        let plain = open(&format!("udpout:127.0.0.1:{port}")).unwrap();
        let foreign = open_signed(
            &format!("udpout:127.0.0.1:{port}"),
            Some(Signer::new([0x33; 32], 3)),
        )
        .unwrap();
        // Signed bytes: incompat flag set and a 13-byte signature after the CRC.
        let signed = encode(&out(1, 5), Some(&Signer::new(key, 2)));
        let unsigned = encode(&out(1, 5), None);
        assert_eq!((signed[2] & 1, unsigned[2] & 1), (1, 0));
        assert_eq!(signed.len(), unsigned.len() + 13);

        plain.send(&out(1, 100)).unwrap();
        foreign.send(&out(2, 200)).unwrap();
        good.send(&out(3, 300)).unwrap();
        let (h, m) = server.recv(Duration::from_secs(2)).unwrap().unwrap();
        assert_eq!((h.sequence, m), (3, out(3, 300).message));
        assert!(server.recv(Duration::from_millis(30)).unwrap().is_none());
        let c = server.signing_counters();
        assert_eq!(
            (c.good, c.unsigned_dropped, c.bad_signature_dropped),
            (1, 1, 1)
        );
        // The answer is signed too: the good peer accepts it.
        server.send(&out(4, 400)).unwrap();
        let (_, m) = good.recv(Duration::from_secs(2)).unwrap().unwrap();
        assert_eq!(m, out(4, 400).message);
        assert_eq!(good.signing_counters().good, 1);
    }

    #[test]
    fn serial_link_carries_real_bytes_over_a_pty() {
        let (mut master, slave) = serialport::TTYPort::pair().expect("pty pair");
        let path = serialport::SerialPort::name(&slave).expect("pty name");
        let link = open(&format!("serial:{path}:57600")).unwrap();
        // Bytes written by "the autopilot" on the master end, split mid-frame.
        let hb = Outgoing {
            header: MavHeader {
                system_id: 1,
                component_id: 1,
                sequence: 9,
            },
            message: MavMessage::HEARTBEAT(HEARTBEAT_DATA::default()),
        };
        let bytes = encode(&hb, None);
        use std::io::Write;
        master.write_all(&bytes[..7]).unwrap();
        master.flush().unwrap();
        assert!(link.recv(Duration::from_millis(50)).unwrap().is_none());
        master.write_all(&bytes[7..]).unwrap();
        let (h, m) = link.recv(Duration::from_secs(2)).unwrap().unwrap();
        assert_eq!(h.sequence, 9);
        assert_eq!(m, hb.message);
        // And ours reach the master end byte for byte.
        let ours = out(3, 77);
        let n = link.send(&ours).unwrap();
        let mut got = vec![0u8; n];
        serialport::SerialPort::set_timeout(&mut master, Duration::from_secs(2)).unwrap();
        std::io::Read::read_exact(&mut master, &mut got).unwrap();
        assert_eq!(got, encode(&ours, None));
        drop(slave);
    }

    fn free_tcp_port() -> u16 {
        TcpListener::bind("127.0.0.1:0")
            .unwrap()
            .local_addr()
            .unwrap()
            .port()
    }

    /// Wait (bounded) for one message on `link`.
    fn wait(link: &dyn Link) -> Frame {
        let t0 = Instant::now();
        loop {
            assert!(
                t0.elapsed() < Duration::from_secs(5),
                "nothing on {}",
                link.describe()
            );
            if let Some(f) = link.recv_frame(Duration::from_millis(50)).unwrap() {
                return f;
            }
        }
    }

    #[test]
    fn tcp_client_and_server_carry_frames_both_ways_with_raw_bytes() {
        let port = free_tcp_port();
        let server = open(&format!("tcpin:127.0.0.1:{port}")).unwrap();
        // No client yet: nothing to write to.
        assert_eq!(server.send(&out(0, 1)).unwrap(), 0);
        let client = open(&format!("tcp:127.0.0.1:{port}")).unwrap();
        assert!(client.send(&out(1, 42)).unwrap() > 0);
        let f = wait(&*server);
        assert_eq!((f.header.sequence, &f.message), (1, &out(1, 42).message));
        assert_eq!(f.raw, encode(&out(1, 42), None));
        let mut seen = Vec::new();
        let n = server
            .send_seen(&out(2, 43), &mut |b| seen.push(b.to_vec()))
            .unwrap();
        assert_eq!((n, seen.len()), (seen[0].len(), 1));
        assert_eq!(wait(&*client).message, out(2, 43).message);
        // A forwarded frame goes out byte for byte.
        let raw = encode(&out(77, 9), None);
        assert_eq!(server.send_raw(&raw).unwrap(), raw.len());
        assert_eq!(wait(&*client).raw, raw);
    }

    #[test]
    fn tcp_server_serves_several_clients_and_forgets_those_that_leave() {
        let port = free_tcp_port();
        let a = Address::TcpServer {
            host: "127.0.0.1".into(),
            port,
        };
        let server = TcpServerLink::open(&a, None).unwrap();
        let c1 = open(&format!("tcp:127.0.0.1:{port}")).unwrap();
        let c2 = open(&format!("tcp:127.0.0.1:{port}")).unwrap();
        c1.send(&out(1, 1)).unwrap();
        c2.send(&out(2, 2)).unwrap();
        let mut got = [wait(&server).header.sequence, wait(&server).header.sequence];
        got.sort();
        assert_eq!(got, [1, 2]);
        assert_eq!(server.clients(), 2);
        server.send(&out(3, 3)).unwrap();
        assert_eq!(wait(&*c1).message, out(3, 3).message);
        assert_eq!(wait(&*c2).message, out(3, 3).message);
        drop(c2);
        let t0 = Instant::now();
        while server.clients() != 1 {
            assert!(
                t0.elapsed() < Duration::from_secs(5),
                "client 2 never forgotten"
            );
            std::thread::sleep(Duration::from_millis(10));
        }
        server.send(&out(4, 4)).unwrap();
        assert_eq!(wait(&*c1).message, out(4, 4).message);
    }

    #[test]
    fn tcp_client_reconnects_when_the_server_restarts() {
        let port = free_tcp_port();
        let addr = Address::TcpServer {
            host: "127.0.0.1".into(),
            port,
        };
        let server = TcpServerLink::open(&addr, None).unwrap();
        let client = TcpClientLink::open(
            &Address::TcpClient {
                host: "127.0.0.1".into(),
                port,
            },
            None,
        )
        .unwrap();
        assert_eq!(client.connections(), 1);
        let t0 = Instant::now();
        while server.clients() == 0 {
            assert!(t0.elapsed() < Duration::from_secs(5), "never accepted");
            std::thread::sleep(Duration::from_millis(5));
        }
        server.send(&out(1, 1)).unwrap();
        assert_eq!(wait(&client).header.sequence, 1);
        // The "autopilot" restarts: the server goes away and comes back on the same port.
        drop(server);
        let t0 = Instant::now();
        while client
            .recv_frame(Duration::from_millis(20))
            .unwrap()
            .is_some()
            || client.writer.lock().unwrap().is_some()
        {
            assert!(t0.elapsed() < Duration::from_secs(5), "close never seen");
        }
        assert_eq!(
            client.send(&out(2, 2)).unwrap(),
            0,
            "sends while down are dropped"
        );
        let server = TcpServerLink::open(&addr, None).unwrap();
        let t0 = Instant::now();
        while client.connections() < 2 {
            assert!(t0.elapsed() < Duration::from_secs(5), "never reconnected");
            client.recv_frame(Duration::from_millis(20)).unwrap();
        }
        assert!(client.send(&out(3, 3)).unwrap() > 0);
        assert_eq!(wait(&server).header.sequence, 3);
    }

    #[test]
    fn udp_bound_sends_from_its_own_port_to_its_peer() {
        let peer = UdpSocket::bind("127.0.0.1:0").unwrap();
        peer.set_read_timeout(Some(Duration::from_secs(2))).unwrap();
        let local = UdpSocket::bind("127.0.0.1:0")
            .unwrap()
            .local_addr()
            .unwrap()
            .port();
        let link = open(&format!(
            "udp://127.0.0.1:{local}@127.0.0.1:{}",
            peer.local_addr().unwrap().port()
        ))
        .unwrap();
        assert!(link.send(&out(1, 5)).unwrap() > 0);
        let mut buf = [0u8; 512];
        let (n, from) = peer.recv_from(&mut buf).unwrap();
        assert_eq!(from.port(), local);
        assert_eq!(&buf[..n], &encode(&out(1, 5), None)[..]);
    }

    #[test]
    fn unresolvable_hosts_and_missing_ports_are_unavailable_not_bad_input() {
        let e = open("tcp:no-such-host.invalid:5760").err().unwrap();
        assert!(
            e.is_unavailable() && e.to_string().contains("no-such-host.invalid"),
            "{e}"
        );
        let e = open("serial:/dev/does-not-exist-crhf:57600").err().unwrap();
        assert!(e.is_unavailable(), "{e}");
        let e = open("tcp:127.0.0.1").err().unwrap();
        assert!(!e.is_unavailable(), "{e}");
    }
}
