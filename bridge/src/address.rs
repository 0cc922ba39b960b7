//! Device addresses as strings, parsed in one place for the whole project (docs/architecture.md, docs/mavlink.md).
//! No paper equations: `serial:PATH:BAUD`, `udpout:HOST:PORT`, `udpin:HOST:PORT`, `sim:KIND?k=v`, `v4l2:PATH`, `replay:PATH`,
//! and the MAVLink forms other tools use (docs/mavlink.md, "Transports"): pymavlink's `tcp:HOST:PORT`,
//! `tcpin:[HOST:]PORT`, `udp:HOST:PORT` (listen), and MAVROS-style URLs `udp://[BIND]@[REMOTE]`,
//! `tcp://HOST:PORT`, `tcp-l://HOST:PORT`, `serial://PATH:BAUD`.

use std::collections::BTreeMap;
use std::fmt;
use std::str::FromStr;

/// Where a device (or a MAVLink peer) is reached; in config files, the string form.
#[derive(Debug, Clone, PartialEq, Eq, serde::Deserialize)]
#[serde(try_from = "String")]
pub enum Address {
    /// A serial port: `serial:/dev/ttyUSB0:115200`.
    Serial {
        /// Device path (may itself contain `:`; the baud is after the last one).
        path: String,
        /// Baud rate in bit/s.
        baud: u32,
    },
    /// UDP, we send to HOST:PORT: `udpout:127.0.0.1:14550`.
    UdpOut {
        /// Peer host name or IP (IPv6 in brackets).
        host: String,
        /// Peer UDP port.
        port: u16,
    },
    /// UDP, we listen on HOST:PORT: `udpin:0.0.0.0:14550`.
    UdpIn {
        /// Local bind host or IP (IPv6 in brackets).
        host: String,
        /// Local UDP port.
        port: u16,
    },
    /// UDP bound to a local port and sending to a fixed peer: `udp://0.0.0.0:14555@10.0.0.2:14550`.
    UdpBound {
        /// Local bind host or IP.
        bind_host: String,
        /// Local UDP port.
        bind_port: u16,
        /// Peer host name or IP.
        host: String,
        /// Peer UDP port.
        port: u16,
    },
    /// TCP, we connect to HOST:PORT (and reconnect): `tcp:127.0.0.1:5760` (ArduPilot SITL).
    TcpClient {
        /// Server host name or IP.
        host: String,
        /// Server TCP port.
        port: u16,
    },
    /// TCP, we listen on HOST:PORT and serve every client: `tcpin:0.0.0.0:5760`.
    TcpServer {
        /// Local bind host or IP.
        host: String,
        /// Local TCP port.
        port: u16,
    },
    /// A simulated device: `sim:tfmini?hz=100&noise=0.005`.
    Sim {
        /// Which simulated device (`tfmini`, `stewart`, …).
        kind: String,
        /// Its parameters, sorted by name.
        params: BTreeMap<String, String>,
    },
    /// A V4L2 camera: `v4l2:/dev/video0`.
    V4l2 {
        /// Device path.
        path: String,
    },
    /// A recorded run directory played back: `replay:runs/flight-01`.
    Replay {
        /// Run directory.
        path: String,
    },
}

/// Why an address string could not be parsed; each variant names the bad part.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum AddressError {
    /// The string is empty.
    #[error("empty device address")]
    Empty,
    /// No `scheme:` prefix.
    #[error("device address {0:?} has no scheme (expected serial:, udpout:, udpin:, udp:, tcp:, tcpin:, sim:, v4l2: or replay:)")]
    MissingScheme(String),
    /// A bare serial device path (`/dev/ttyUSB0`, `COM3`), which needs `serial:` and a baud rate.
    #[error("device address {given:?} has no scheme: did you mean `{suggestion}`?")]
    BarePath {
        /// The string as given.
        given: String,
        /// The address it probably meant.
        suggestion: String,
    },
    /// The scheme is not one we know.
    #[error("unknown address scheme {0:?} (expected serial, udpout, udpin, udp, tcp, tcpin, sim, v4l2 or replay; or a udp://, tcp://, tcp-l://, serial:// URL)")]
    UnknownScheme(String),
    /// A URL-style address (`udp://…`, `tcp://…`) that does not fit its form.
    #[error("address {address:?}: {why}")]
    BadUrl {
        /// The string as given.
        address: String,
        /// What is wrong and what would be right.
        why: String,
    },
    /// A required part is missing or empty.
    #[error("{scheme}: address is missing its {part}")]
    Missing {
        /// The scheme being parsed.
        scheme: &'static str,
        /// The missing part (`path`, `baud`, `host`, `port`, `kind`).
        part: &'static str,
    },
    /// The baud rate is not a positive integer.
    #[error("serial: baud {0:?} is not a positive integer")]
    BadBaud(String),
    /// The UDP port is not an integer in 1..=65535.
    #[error("{scheme}: port {value:?} is not an integer in 1..=65535")]
    BadPort {
        /// The scheme being parsed.
        scheme: &'static str,
        /// The offending text.
        value: String,
    },
    /// A `sim:` kind contains characters outside `[A-Za-z0-9_-]`.
    #[error("sim: kind {0:?} must be letters, digits, '-' or '_'")]
    BadKind(String),
    /// A `sim:` parameter is not `name=value` with a non-empty name.
    #[error("sim: parameter {0:?} is not name=value")]
    BadParam(String),
    /// A `sim:` parameter is given twice.
    #[error("sim: parameter {0:?} given twice")]
    DuplicateParam(String),
}

impl Address {
    /// The scheme word (`serial`, `udpout`, …).
    pub fn scheme(&self) -> &'static str {
        match self {
            Address::Serial { .. } => "serial",
            Address::UdpOut { .. } => "udpout",
            Address::UdpIn { .. } => "udpin",
            Address::UdpBound { .. } => "udp",
            Address::TcpClient { .. } => "tcp",
            Address::TcpServer { .. } => "tcpin",
            Address::Sim { .. } => "sim",
            Address::V4l2 { .. } => "v4l2",
            Address::Replay { .. } => "replay",
        }
    }

    /// Whether MAVLink can go over this address (UDP, TCP or serial).
    pub fn is_mavlink(&self) -> bool {
        matches!(
            self,
            Address::Serial { .. }
                | Address::UdpOut { .. }
                | Address::UdpIn { .. }
                | Address::UdpBound { .. }
                | Address::TcpClient { .. }
                | Address::TcpServer { .. }
        )
    }

    /// A `sim:` parameter parsed as `T`; `Ok(None)` when absent or not a `sim:` address.
    pub fn sim_param<T: FromStr>(&self, name: &str) -> Result<Option<T>, AddressError> {
        match self {
            Address::Sim { params, .. } => match params.get(name) {
                None => Ok(None),
                Some(v) => v
                    .parse()
                    .map(Some)
                    .map_err(|_| AddressError::BadParam(format!("{name}={v}"))),
            },
            _ => Ok(None),
        }
    }
}

fn split_host_port<'a>(
    scheme: &'static str,
    rest: &'a str,
) -> Result<(&'a str, u16), AddressError> {
    let (host, port) = rest.rsplit_once(':').ok_or(AddressError::Missing {
        scheme,
        part: "port",
    })?;
    if host.is_empty() {
        return Err(AddressError::Missing {
            scheme,
            part: "host",
        });
    }
    if port.is_empty() {
        return Err(AddressError::Missing {
            scheme,
            part: "port",
        });
    }
    let p: u16 = port.parse().map_err(|_| AddressError::BadPort {
        scheme,
        value: port.to_string(),
    })?;
    if p == 0 {
        return Err(AddressError::BadPort {
            scheme,
            value: port.to_string(),
        });
    }
    Ok((host, p))
}

fn nonempty_path(scheme: &'static str, rest: &str) -> Result<String, AddressError> {
    if rest.is_empty() {
        Err(AddressError::Missing {
            scheme,
            part: "path",
        })
    } else {
        Ok(rest.to_string())
    }
}

/// `serial:PATH:BAUD` after the scheme (`rest` is `PATH:BAUD`).
fn parse_serial(rest: &str) -> Result<Address, AddressError> {
    let (path, baud) = rest.rsplit_once(':').ok_or(AddressError::Missing {
        scheme: "serial",
        part: "baud",
    })?;
    if path.is_empty() {
        return Err(AddressError::Missing {
            scheme: "serial",
            part: "path",
        });
    }
    if baud.is_empty() {
        return Err(AddressError::Missing {
            scheme: "serial",
            part: "baud",
        });
    }
    let b: u32 = baud
        .parse()
        .map_err(|_| AddressError::BadBaud(baud.to_string()))?;
    if b == 0 {
        return Err(AddressError::BadBaud(baud.to_string()));
    }
    Ok(Address::Serial {
        path: path.to_string(),
        baud: b,
    })
}

/// The suggestion for a string that is a serial device path without `serial:` (`/dev/ttyUSB0`,
/// `/dev/ttyACM0:115200`, `COM3`), if it is one.
fn bare_serial_path(s: &str) -> Option<AddressError> {
    let (path, baud) = match s.rsplit_once(':') {
        Some((p, b)) if !b.is_empty() && b.bytes().all(|c| c.is_ascii_digit()) => (p, b),
        _ => (s, "57600"),
    };
    let upper = path.to_ascii_uppercase();
    let com = upper.strip_prefix(r"\\.\").unwrap_or(&upper);
    let is_com =
        com.len() > 3 && com.starts_with("COM") && com[3..].bytes().all(|c| c.is_ascii_digit());
    (path.starts_with('/') || is_com).then(|| AddressError::BarePath {
        given: s.to_string(),
        suggestion: format!("serial:{path}:{baud}"),
    })
}

/// `HOST:PORT` of a URL-style address; an empty host is `default_host` when there is one.
fn url_host_port(
    address: &str,
    text: &str,
    default_host: Option<&str>,
) -> Result<(String, u16), AddressError> {
    let bad = |why: String| AddressError::BadUrl {
        address: address.to_string(),
        why,
    };
    let (host, port) = text
        .rsplit_once(':')
        .ok_or_else(|| bad(format!("{text:?} has no :PORT")))?;
    let host = match (host.is_empty(), default_host) {
        (false, _) => host.to_string(),
        (true, Some(d)) => d.to_string(),
        (true, None) => return Err(bad(format!("{text:?} has no host"))),
    };
    match port.parse::<u16>() {
        Ok(p) if p > 0 => Ok((host, p)),
        _ => Err(bad(format!("port {port:?} is not an integer in 1..=65535"))),
    }
}

/// MAVROS-style `udp://[BIND]@[REMOTE]` (or `udp://REMOTE`): listen, send, or both.
fn parse_udp_url(address: &str, rest: &str) -> Result<Address, AddressError> {
    let Some((bind, remote)) = rest.split_once('@') else {
        // `udp://host:port`: we send there.
        let (host, port) = url_host_port(address, rest, None)?;
        return Ok(Address::UdpOut { host, port });
    };
    match (bind.is_empty(), remote.is_empty()) {
        (true, true) => Err(AddressError::BadUrl {
            address: address.to_string(),
            why: "neither a local nor a remote HOST:PORT around '@' (listen: udp://@:14550)".into(),
        }),
        // `udp://@:14550` listens; `udp://@host:port` sends.
        (true, false) => {
            let (host, port) = url_host_port(address, remote, Some(""))?;
            if host.is_empty() {
                Ok(Address::UdpIn {
                    host: "0.0.0.0".into(),
                    port,
                })
            } else {
                Ok(Address::UdpOut { host, port })
            }
        }
        (false, true) => {
            let (host, port) = url_host_port(address, bind, Some("0.0.0.0"))?;
            Ok(Address::UdpIn { host, port })
        }
        (false, false) => {
            let (bind_host, bind_port) = url_host_port(address, bind, Some("0.0.0.0"))?;
            let (host, port) = url_host_port(address, remote, None)?;
            Ok(Address::UdpBound {
                bind_host,
                bind_port,
                host,
                port,
            })
        }
    }
}

/// A `scheme://rest` address (MAVROS / MAVSDK style).
fn parse_url(s: &str, scheme: &str, rest: &str) -> Result<Address, AddressError> {
    match scheme {
        "udp" => parse_udp_url(s, rest),
        "udpin" => {
            let (host, port) = url_host_port(s, rest, Some("0.0.0.0"))?;
            Ok(Address::UdpIn { host, port })
        }
        "udpout" => {
            let (host, port) = url_host_port(s, rest, None)?;
            Ok(Address::UdpOut { host, port })
        }
        "tcp" => {
            let (host, port) = url_host_port(s, rest, None)?;
            Ok(Address::TcpClient { host, port })
        }
        "tcp-l" | "tcpin" => {
            let (host, port) = url_host_port(s, rest, Some("0.0.0.0"))?;
            Ok(Address::TcpServer { host, port })
        }
        "serial" => parse_serial(rest),
        other => Err(AddressError::UnknownScheme(format!("{other}://"))),
    }
}

impl FromStr for Address {
    type Err = AddressError;

    fn from_str(s: &str) -> Result<Self, Self::Err> {
        let s = s.trim();
        if s.is_empty() {
            return Err(AddressError::Empty);
        }
        if let Some(e) = bare_serial_path(s) {
            return Err(e);
        }
        if let Some((scheme, rest)) = s.split_once("://") {
            if !scheme.is_empty() && scheme.bytes().all(|c| c.is_ascii_lowercase() || c == b'-') {
                return parse_url(s, scheme, rest);
            }
        }
        let (scheme, rest) = s
            .split_once(':')
            .ok_or_else(|| AddressError::MissingScheme(s.to_string()))?;
        match scheme {
            "serial" => parse_serial(rest),
            "udpout" => {
                let (host, port) = split_host_port("udpout", rest)?;
                Ok(Address::UdpOut {
                    host: host.to_string(),
                    port,
                })
            }
            // pymavlink: `udp:` listens, as `udpin:` does.
            "udpin" | "udp" => {
                let (host, port) =
                    split_host_port(if scheme == "udp" { "udp" } else { "udpin" }, rest)?;
                Ok(Address::UdpIn {
                    host: host.to_string(),
                    port,
                })
            }
            "tcp" => {
                let (host, port) = split_host_port("tcp", rest)?;
                Ok(Address::TcpClient {
                    host: host.to_string(),
                    port,
                })
            }
            "tcpin" => {
                // pymavlink's `tcpin:PORT` listens on every interface.
                let (host, port) = if rest.contains(':') {
                    split_host_port("tcpin", rest)?
                } else {
                    split_host_port("tcpin", &format!("0.0.0.0:{rest}"))
                        .map(|(_, p)| ("0.0.0.0", p))?
                };
                Ok(Address::TcpServer {
                    host: host.to_string(),
                    port,
                })
            }
            "sim" => {
                let (kind, query) = match rest.split_once('?') {
                    Some((k, q)) => (k, Some(q)),
                    None => (rest, None),
                };
                if kind.is_empty() {
                    return Err(AddressError::Missing {
                        scheme: "sim",
                        part: "kind",
                    });
                }
                if !kind
                    .chars()
                    .all(|c| c.is_ascii_alphanumeric() || c == '-' || c == '_')
                {
                    return Err(AddressError::BadKind(kind.to_string()));
                }
                let mut params = BTreeMap::new();
                if let Some(q) = query {
                    for pair in q.split('&') {
                        if pair.is_empty() {
                            continue;
                        }
                        let (k, v) = pair
                            .split_once('=')
                            .ok_or_else(|| AddressError::BadParam(pair.to_string()))?;
                        if k.is_empty() || k.contains('?') {
                            return Err(AddressError::BadParam(pair.to_string()));
                        }
                        if params.insert(k.to_string(), v.to_string()).is_some() {
                            return Err(AddressError::DuplicateParam(k.to_string()));
                        }
                    }
                }
                Ok(Address::Sim {
                    kind: kind.to_string(),
                    params,
                })
            }
            "v4l2" => Ok(Address::V4l2 {
                path: nonempty_path("v4l2", rest)?,
            }),
            "replay" => Ok(Address::Replay {
                path: nonempty_path("replay", rest)?,
            }),
            other => Err(AddressError::UnknownScheme(other.to_string())),
        }
    }
}

impl TryFrom<String> for Address {
    type Error = AddressError;

    fn try_from(s: String) -> Result<Self, AddressError> {
        s.parse()
    }
}

impl fmt::Display for Address {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            Address::Serial { path, baud } => write!(f, "serial:{path}:{baud}"),
            Address::UdpOut { host, port } => write!(f, "udpout:{host}:{port}"),
            Address::UdpIn { host, port } => write!(f, "udpin:{host}:{port}"),
            Address::UdpBound {
                bind_host,
                bind_port,
                host,
                port,
            } => write!(f, "udp://{bind_host}:{bind_port}@{host}:{port}"),
            Address::TcpClient { host, port } => write!(f, "tcp:{host}:{port}"),
            Address::TcpServer { host, port } => write!(f, "tcpin:{host}:{port}"),
            Address::Sim { kind, params } => {
                write!(f, "sim:{kind}")?;
                for (i, (k, v)) in params.iter().enumerate() {
                    write!(f, "{}{k}={v}", if i == 0 { '?' } else { '&' })?;
                }
                Ok(())
            }
            Address::V4l2 { path } => write!(f, "v4l2:{path}"),
            Address::Replay { path } => write!(f, "replay:{path}"),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn p(s: &str) -> Result<Address, AddressError> {
        s.parse()
    }

    #[test]
    fn parses_every_documented_form() {
        assert_eq!(
            p("serial:/dev/ttyUSB0:115200").unwrap(),
            Address::Serial {
                path: "/dev/ttyUSB0".into(),
                baud: 115200
            }
        );
        assert_eq!(
            p("udpout:127.0.0.1:14550").unwrap(),
            Address::UdpOut {
                host: "127.0.0.1".into(),
                port: 14550
            }
        );
        assert_eq!(
            p("udpin:0.0.0.0:14550").unwrap(),
            Address::UdpIn {
                host: "0.0.0.0".into(),
                port: 14550
            }
        );
        let sim = p("sim:tfmini?hz=100&noise=0.005").unwrap();
        match &sim {
            Address::Sim { kind, params } => {
                assert_eq!(kind, "tfmini");
                assert_eq!(params.get("hz").map(String::as_str), Some("100"));
                assert_eq!(params.get("noise").map(String::as_str), Some("0.005"));
                assert_eq!(params.len(), 2);
            }
            other => panic!("parsed as {other:?}"),
        }
        assert_eq!(sim.sim_param::<f64>("noise").unwrap(), Some(0.005));
        assert_eq!(sim.sim_param::<u32>("hz").unwrap(), Some(100));
        assert_eq!(sim.sim_param::<u32>("absent").unwrap(), None);
        assert!(sim.sim_param::<u32>("noise").is_err());
        assert_eq!(
            p("v4l2:/dev/video0").unwrap(),
            Address::V4l2 {
                path: "/dev/video0".into()
            }
        );
        assert_eq!(
            p("replay:runs/flight-01").unwrap(),
            Address::Replay {
                path: "runs/flight-01".into()
            }
        );
    }

    #[test]
    fn colons_in_paths_and_ipv6_hosts() {
        assert_eq!(
            p("serial:/dev/serial/by-path/pci-0:1:9600").unwrap(),
            Address::Serial {
                path: "/dev/serial/by-path/pci-0:1".into(),
                baud: 9600
            }
        );
        assert_eq!(
            p("udpout:[::1]:14550").unwrap(),
            Address::UdpOut {
                host: "[::1]".into(),
                port: 14550
            }
        );
    }

    #[test]
    fn display_round_trips() {
        for s in [
            "serial:/dev/ttyUSB0:115200",
            "udpout:127.0.0.1:14550",
            "udpin:0.0.0.0:14550",
            "sim:tfmini?hz=100&noise=0.005",
            "sim:stewart",
            "v4l2:/dev/video0",
            "replay:runs/flight-01",
        ] {
            let a = p(s).unwrap();
            assert_eq!(a.to_string(), s);
            assert_eq!(p(&a.to_string()).unwrap(), a);
        }
        // Parameters are printed sorted, so the canonical form may differ but re-parses equal.
        let a = p("sim:tfmini?noise=0.005&hz=100").unwrap();
        assert_eq!(a.to_string(), "sim:tfmini?hz=100&noise=0.005");
        assert_eq!(p(&a.to_string()).unwrap(), a);
    }

    #[test]
    fn errors_name_the_bad_part() {
        assert_eq!(p(""), Err(AddressError::Empty));
        assert_eq!(
            p("ttyUSB0"),
            Err(AddressError::MissingScheme("ttyUSB0".into()))
        );
        assert_eq!(
            p("tcpx:1.2.3.4:5"),
            Err(AddressError::UnknownScheme("tcpx".into()))
        );
        assert_eq!(
            p("serial:/dev/ttyUSB0"),
            Err(AddressError::Missing {
                scheme: "serial",
                part: "baud"
            })
        );
        assert_eq!(
            p("serial::115200"),
            Err(AddressError::Missing {
                scheme: "serial",
                part: "path"
            })
        );
        assert_eq!(
            p("serial:/dev/ttyUSB0:fast"),
            Err(AddressError::BadBaud("fast".into()))
        );
        assert_eq!(
            p("serial:/dev/ttyUSB0:0"),
            Err(AddressError::BadBaud("0".into()))
        );
        assert_eq!(
            p("udpout:127.0.0.1:99999"),
            Err(AddressError::BadPort {
                scheme: "udpout",
                value: "99999".into()
            })
        );
        assert_eq!(
            p("udpin::14550"),
            Err(AddressError::Missing {
                scheme: "udpin",
                part: "host"
            })
        );
        assert_eq!(
            p("udpin:localhost"),
            Err(AddressError::Missing {
                scheme: "udpin",
                part: "port"
            })
        );
        assert_eq!(
            p("sim:?hz=1"),
            Err(AddressError::Missing {
                scheme: "sim",
                part: "kind"
            })
        );
        assert_eq!(
            p("sim:tf mini"),
            Err(AddressError::BadKind("tf mini".into()))
        );
        assert_eq!(p("sim:tfmini?hz"), Err(AddressError::BadParam("hz".into())));
        assert_eq!(
            p("sim:tfmini?hz=1&hz=2"),
            Err(AddressError::DuplicateParam("hz".into()))
        );
        assert_eq!(
            p("v4l2:"),
            Err(AddressError::Missing {
                scheme: "v4l2",
                part: "path"
            })
        );
        let msg = p("serial:/dev/ttyUSB0:fast").unwrap_err().to_string();
        assert!(msg.contains("baud") && msg.contains("fast"), "{msg}");
    }

    fn udp_in(host: &str, port: u16) -> Address {
        Address::UdpIn {
            host: host.into(),
            port,
        }
    }

    fn udp_out(host: &str, port: u16) -> Address {
        Address::UdpOut {
            host: host.into(),
            port,
        }
    }

    #[test]
    fn pymavlink_forms() {
        // ArduPilot SITL listens on TCP 5760: we connect.
        assert_eq!(
            p("tcp:127.0.0.1:5760").unwrap(),
            Address::TcpClient {
                host: "127.0.0.1".into(),
                port: 5760
            }
        );
        // tcpin:PORT listens on every interface; tcpin:HOST:PORT on one.
        assert_eq!(
            p("tcpin:5760").unwrap(),
            Address::TcpServer {
                host: "0.0.0.0".into(),
                port: 5760
            }
        );
        assert_eq!(
            p("tcpin:127.0.0.1:5761").unwrap(),
            Address::TcpServer {
                host: "127.0.0.1".into(),
                port: 5761
            }
        );
        // pymavlink's `udp:` listens, like udpin:.
        assert_eq!(p("udp:0.0.0.0:14550").unwrap(), udp_in("0.0.0.0", 14550));
        assert_eq!(
            p("udpout:10.0.0.2:14550").unwrap(),
            udp_out("10.0.0.2", 14550)
        );
        assert!(p("tcp:127.0.0.1:5760").unwrap().is_mavlink());
        assert!(!p("v4l2:/dev/video0").unwrap().is_mavlink());
    }

    #[test]
    fn mavros_style_urls() {
        assert_eq!(p("udp://@:14550").unwrap(), udp_in("0.0.0.0", 14550));
        assert_eq!(p("udp://0.0.0.0:14540@").unwrap(), udp_in("0.0.0.0", 14540));
        assert_eq!(
            p("udp://127.0.0.1:14550").unwrap(),
            udp_out("127.0.0.1", 14550)
        );
        assert_eq!(
            p("udp://@10.0.0.2:14550").unwrap(),
            udp_out("10.0.0.2", 14550)
        );
        assert_eq!(
            p("udp://:14555@10.0.0.2:14550").unwrap(),
            Address::UdpBound {
                bind_host: "0.0.0.0".into(),
                bind_port: 14555,
                host: "10.0.0.2".into(),
                port: 14550
            }
        );
        assert_eq!(
            p("tcp://192.168.1.5:5760").unwrap(),
            Address::TcpClient {
                host: "192.168.1.5".into(),
                port: 5760
            }
        );
        assert_eq!(
            p("tcp-l://:5760").unwrap(),
            Address::TcpServer {
                host: "0.0.0.0".into(),
                port: 5760
            }
        );
        assert_eq!(
            p("tcp-l://127.0.0.1:5760").unwrap(),
            Address::TcpServer {
                host: "127.0.0.1".into(),
                port: 5760
            }
        );
        assert_eq!(
            p("serial:///dev/ttyACM0:57600").unwrap(),
            Address::Serial {
                path: "/dev/ttyACM0".into(),
                baud: 57600
            }
        );
        assert_eq!(p("udpin://:14540").unwrap(), udp_in("0.0.0.0", 14540));
        assert_eq!(p("udpout://[::1]:14550").unwrap(), udp_out("[::1]", 14550));
    }

    #[test]
    fn new_forms_print_canonically_and_round_trip() {
        for (given, canonical) in [
            ("tcp:127.0.0.1:5760", "tcp:127.0.0.1:5760"),
            ("tcpin:5760", "tcpin:0.0.0.0:5760"),
            ("udp:0.0.0.0:14550", "udpin:0.0.0.0:14550"),
            ("udp://@:14550", "udpin:0.0.0.0:14550"),
            ("udp://h:1", "udpout:h:1"),
            ("tcp-l://:5760", "tcpin:0.0.0.0:5760"),
            ("tcp://h:5760", "tcp:h:5760"),
            (
                "udp://:14555@10.0.0.2:14550",
                "udp://0.0.0.0:14555@10.0.0.2:14550",
            ),
            ("serial:///dev/ttyACM0:57600", "serial:/dev/ttyACM0:57600"),
        ] {
            let a = p(given).unwrap();
            assert_eq!(a.to_string(), canonical, "{given}");
            assert_eq!(p(canonical).unwrap(), a, "{given}");
        }
    }

    #[test]
    fn a_bare_serial_path_gets_a_suggestion() {
        for (given, suggestion) in [
            ("/dev/ttyUSB0", "serial:/dev/ttyUSB0:57600"),
            ("/dev/ttyACM0:115200", "serial:/dev/ttyACM0:115200"),
            ("COM3", "serial:COM3:57600"),
            ("com12:921600", "serial:com12:921600"),
        ] {
            let e = p(given).unwrap_err();
            assert_eq!(
                e,
                AddressError::BarePath {
                    given: given.into(),
                    suggestion: suggestion.into()
                }
            );
            let msg = e.to_string();
            assert!(
                msg.contains(&format!("did you mean `{suggestion}`?")) && msg.contains(given),
                "{msg}"
            );
        }
        // "COMPUTER" is not a port name.
        assert_eq!(
            p("COMPUTER"),
            Err(AddressError::MissingScheme("COMPUTER".into()))
        );
    }

    #[test]
    fn bad_new_forms_name_the_string() {
        for (given, phrase) in [
            ("udp://@", "neither a local nor a remote"),
            ("udp://127.0.0.1", "has no :PORT"),
            ("udp://127.0.0.1:0", "port \"0\""),
            ("tcp://:5760", "has no host"),
            ("tcp-l://:notaport", "port \"notaport\""),
            ("udp://:1@:2", "has no host"),
        ] {
            let msg = p(given).unwrap_err().to_string();
            assert!(
                msg.contains(given) && msg.contains(phrase),
                "{given}: {msg}"
            );
        }
        assert_eq!(
            p("tcp:localhost"),
            Err(AddressError::Missing {
                scheme: "tcp",
                part: "port"
            })
        );
        assert_eq!(
            p("tcpin:70000"),
            Err(AddressError::BadPort {
                scheme: "tcpin",
                value: "70000".into()
            })
        );
        assert_eq!(
            p("udp::14550"),
            Err(AddressError::Missing {
                scheme: "udp",
                part: "host"
            })
        );
        assert_eq!(
            p("zmq://h:1"),
            Err(AddressError::UnknownScheme("zmq://".into()))
        );
    }
}
