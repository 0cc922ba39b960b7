//! MAVLink transports by address: `udpout:HOST:PORT`, `udpin:HOST:PORT`, `serial:DEV:BAUD` (docs/mavlink.md).
//! No paper equations. Framing is the `mavlink` crate's; sockets and ports are ours, with timeouts.

use crate::address::{Address, AddressError};
use crate::core::Outgoing;
use crate::signing::{Signer, SigningCounters, Verdict};
use mavlink::dialects::development::MavMessage;
use mavlink::error::MessageReadError;
use mavlink::{MAVLinkMessageRaw, MavHeader, MavlinkReader, MavlinkVersion, Message};
use std::io::{self, Read};
use std::net::{SocketAddr, ToSocketAddrs, UdpSocket};
use std::sync::Mutex;
use std::time::Duration;

/// A transport failure, naming the address.
#[derive(Debug, thiserror::Error)]
pub enum LinkError {
    /// The address string does not parse.
    #[error("MAVLink address: {0}")]
    Address(#[from] AddressError),
    /// The address is a device kind that cannot carry MAVLink.
    #[error("MAVLink address {0} is not udpout:, udpin: or serial:")]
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

/// Something MAVLink messages go over. Sends and receives may run on different threads.
pub trait Link: Send + Sync {
    /// Write one message; `Ok(0)` when there is no peer to send to yet (udpin before any packet).
    fn send(&self, out: &Outgoing) -> Result<usize, LinkError>;
    /// Wait up to `timeout` for one message; `Ok(None)` on timeout.
    fn recv(&self, timeout: Duration) -> Result<Option<(MavHeader, MavMessage)>, LinkError>;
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
    match &a {
        Address::UdpOut { .. } | Address::UdpIn { .. } => {
            Ok(Box::new(UdpLink::open(&a)?.with_signer(signer)))
        }
        Address::Serial { .. } => Ok(Box::new(SerialLink::open(&a)?.with_signer(signer))),
        _ => Err(LinkError::NotMavlink(a.to_string())),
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
) -> Result<Option<(MavHeader, MavMessage)>, LinkError> {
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
                    Ok(m) => {
                        let h = MavHeader {
                            system_id: raw.system_id(),
                            component_id: raw.component_id(),
                            sequence: raw.sequence(),
                        };
                        return Ok(Some((h, m)));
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

impl Link for UdpLink {
    fn send(&self, out: &Outgoing) -> Result<usize, LinkError> {
        let peer = match self.fixed_peer {
            Some(p) => p,
            None => match *self.learned_peer.lock().unwrap_or_else(|e| e.into_inner()) {
                Some(p) => p,
                None => return Ok(0),
            },
        };
        let buf = encode(out, self.verifier.signer.as_ref());
        match self.socket.send_to(&buf, peer) {
            Ok(n) => Ok(n),
            // Nobody listening yet on loopback: the datagram is lost, as on a radio.
            Err(e) if e.kind() == io::ErrorKind::ConnectionRefused => Ok(0),
            Err(source) => Err(LinkError::Io {
                address: self.address.clone(),
                source,
            }),
        }
    }

    fn recv(&self, timeout: Duration) -> Result<Option<(MavHeader, MavMessage)>, LinkError> {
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
    fn send(&self, out: &Outgoing) -> Result<usize, LinkError> {
        let buf = encode(out, self.verifier.signer.as_ref());
        let mut w = self.writer.lock().unwrap_or_else(|e| e.into_inner());
        io::Write::write_all(&mut *w, &buf)
            .map(|_| buf.len())
            .map_err(|source| LinkError::Io {
                address: self.address.clone(),
                source,
            })
    }

    fn recv(&self, timeout: Duration) -> Result<Option<(MavHeader, MavMessage)>, LinkError> {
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
}
