//! Device addresses as strings, parsed in one place for the whole project (docs/architecture.md, docs/mavlink.md).
//! No paper equations: `serial:PATH:BAUD`, `udpout:HOST:PORT`, `udpin:HOST:PORT`, `sim:KIND?k=v`, `v4l2:PATH`, `replay:PATH`.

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
    #[error("device address {0:?} has no scheme (expected serial:, udpout:, udpin:, sim:, v4l2: or replay:)")]
    MissingScheme(String),
    /// The scheme is not one we know.
    #[error("unknown address scheme {0:?} (expected serial, udpout, udpin, sim, v4l2 or replay)")]
    UnknownScheme(String),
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
            Address::Sim { .. } => "sim",
            Address::V4l2 { .. } => "v4l2",
            Address::Replay { .. } => "replay",
        }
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

impl FromStr for Address {
    type Err = AddressError;

    fn from_str(s: &str) -> Result<Self, Self::Err> {
        let s = s.trim();
        if s.is_empty() {
            return Err(AddressError::Empty);
        }
        let (scheme, rest) = s
            .split_once(':')
            .ok_or_else(|| AddressError::MissingScheme(s.to_string()))?;
        match scheme {
            "serial" => {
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
            "udpout" => {
                let (host, port) = split_host_port("udpout", rest)?;
                Ok(Address::UdpOut {
                    host: host.to_string(),
                    port,
                })
            }
            "udpin" => {
                let (host, port) = split_host_port("udpin", rest)?;
                Ok(Address::UdpIn {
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
            p("/dev/ttyUSB0"),
            Err(AddressError::MissingScheme("/dev/ttyUSB0".into()))
        );
        assert_eq!(
            p("tcp:1.2.3.4:5"),
            Err(AddressError::UnknownScheme("tcp".into()))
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
}
