//! The Stewart-controller line protocol of docs/stewart-protocol.md as a pure codec in both directions: `$BODY*HH\r\n`
//! with the NMEA checksum (XOR of the bytes between `$` and `*`), sequence numbers, ACK/NAK, `$FB`, `$FAULT`.
//! No paper equations; docs/stewart-protocol.md is the firmware author's specification.

use bytes::{BufMut, BytesMut};
use std::fmt::Write as _;
use std::marker::PhantomData;
use tokio_util::codec::{Decoder, Encoder};

/// Longest line either side sends, terminator included; longer runs are dropped.
pub const MAX_LINE: usize = 128;

/// XOR of the bytes (the body between `$` and `*`).
pub fn nmea_checksum(body: &[u8]) -> u8 {
    body.iter().fold(0u8, |x, b| x ^ b)
}

/// The whole line for a body: `$BODY*HH\r\n`.
pub fn frame_line(body: &str) -> String {
    format!("${body}*{:02X}\r\n", nmea_checksum(body.as_bytes()))
}

/// Why the controller refused a command.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum NakReason {
    /// The line's checksum was wrong.
    Checksum,
    /// The line was not a valid command.
    Syntax,
    /// A leg length is outside the controller's limits.
    Range,
    /// The controller is in a latched fault (send `$HOME`).
    Fault,
}

impl NakReason {
    /// Wire word.
    pub fn word(self) -> &'static str {
        match self {
            NakReason::Checksum => "CHECKSUM",
            NakReason::Syntax => "SYNTAX",
            NakReason::Range => "RANGE",
            NakReason::Fault => "FAULT",
        }
    }

    fn parse(s: &str) -> Option<Self> {
        [
            NakReason::Checksum,
            NakReason::Syntax,
            NakReason::Range,
            NakReason::Fault,
        ]
        .into_iter()
        .find(|r| r.word() == s)
    }
}

/// The controller's state as reported in `$FB`.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum ControllerState {
    /// At home, nothing commanded.
    Idle,
    /// Moving toward a commanded target.
    Moving,
    /// Holding a reached target.
    Hold,
    /// Latched fault: holding position, refusing `$LEGS` until `$HOME`.
    Fault,
}

impl ControllerState {
    /// Wire word.
    pub fn word(self) -> &'static str {
        match self {
            ControllerState::Idle => "IDLE",
            ControllerState::Moving => "MOVING",
            ControllerState::Hold => "HOLD",
            ControllerState::Fault => "FAULT",
        }
    }

    fn parse(s: &str) -> Option<Self> {
        [
            ControllerState::Idle,
            ControllerState::Moving,
            ControllerState::Hold,
            ControllerState::Fault,
        ]
        .into_iter()
        .find(|r| r.word() == s)
    }
}

/// A latched controller fault.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum FaultCode {
    /// No valid command for 500 ms while moving.
    Watchdog,
    /// A limit switch or a measured leg outside its range.
    Limit,
    /// The emergency stop was pressed.
    Estop,
    /// A drive (amplifier, servo) reported an error.
    Drive,
}

impl FaultCode {
    /// Wire word.
    pub fn word(self) -> &'static str {
        match self {
            FaultCode::Watchdog => "WATCHDOG",
            FaultCode::Limit => "LIMIT",
            FaultCode::Estop => "ESTOP",
            FaultCode::Drive => "DRIVE",
        }
    }

    fn parse(s: &str) -> Option<Self> {
        [
            FaultCode::Watchdog,
            FaultCode::Limit,
            FaultCode::Estop,
            FaultCode::Drive,
        ]
        .into_iter()
        .find(|r| r.word() == s)
    }
}

/// Host → controller.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum HostCommand {
    /// `$PING,<seq>`: answered `$ACK,<seq>`.
    Ping {
        /// Sequence number.
        seq: u16,
    },
    /// `$HOME,<seq>`: clear a latched fault and move to the home lengths.
    Home {
        /// Sequence number.
        seq: u16,
    },
    /// `$STOP,<seq>`: hold position and latch a fault until `$HOME`.
    Stop {
        /// Sequence number.
        seq: u16,
    },
    /// `$LEGS,<seq>,<l1>,…,<l6>`: move to these actuator lengths (mm, two decimals).
    Legs {
        /// Sequence number.
        seq: u16,
        /// Target lengths (mm), in the configured leg order.
        legs_mm: [f64; 6],
    },
}

impl HostCommand {
    /// The sequence number.
    pub fn seq(&self) -> u16 {
        match self {
            HostCommand::Ping { seq }
            | HostCommand::Home { seq }
            | HostCommand::Stop { seq }
            | HostCommand::Legs { seq, .. } => *seq,
        }
    }
}

/// Controller → host.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum ControllerMessage {
    /// `$ACK,<seq>`.
    Ack {
        /// Echoed sequence number.
        seq: u16,
    },
    /// `$NAK,<seq>,<reason>`.
    Nak {
        /// Echoed sequence number.
        seq: u16,
        /// Why.
        reason: NakReason,
    },
    /// `$FB,<ms>,<l1>,…,<l6>,<state>` at 100 Hz.
    Feedback {
        /// Controller uptime (ms).
        uptime_ms: u64,
        /// Measured lengths (mm).
        legs_mm: [f64; 6],
        /// Controller state.
        state: ControllerState,
    },
    /// `$FAULT,<code>`: a fault latched.
    Fault {
        /// Which.
        code: FaultCode,
    },
}

/// A message type of one direction of the protocol.
pub trait LineMessage: Sized {
    /// Parse the comma-separated fields of a checked body.
    fn parse_fields(fields: &[&str]) -> Result<Self, String>;
    /// The body (between `$` and `*`).
    fn body(&self) -> String;
}

fn parse_seq(s: &str) -> Result<u16, String> {
    if s.is_empty() || !s.bytes().all(|b| b.is_ascii_digit()) {
        return Err(format!("sequence number {s:?} is not 0–65535"));
    }
    s.parse()
        .map_err(|_| format!("sequence number {s:?} is not 0–65535"))
}

fn parse_legs(fields: &[&str]) -> Result<[f64; 6], String> {
    let mut out = [0.0; 6];
    for (i, f) in fields.iter().enumerate() {
        let ok = !f.is_empty()
            && f.bytes().all(|b| b.is_ascii_digit() || b == b'.')
            && f.bytes().filter(|b| *b == b'.').count() <= 1;
        match if ok { f.parse::<f64>().ok() } else { None } {
            Some(v) if v.is_finite() => out[i] = v,
            _ => return Err(format!("leg {} length {f:?} is not a number of mm", i + 1)),
        }
    }
    Ok(out)
}

fn push_legs(s: &mut String, legs: &[f64; 6]) {
    for l in legs {
        let _ = write!(s, ",{l:.2}");
    }
}

impl LineMessage for HostCommand {
    fn parse_fields(f: &[&str]) -> Result<Self, String> {
        match (f.first().copied(), f.len()) {
            (Some("PING"), 2) => Ok(HostCommand::Ping {
                seq: parse_seq(f[1])?,
            }),
            (Some("HOME"), 2) => Ok(HostCommand::Home {
                seq: parse_seq(f[1])?,
            }),
            (Some("STOP"), 2) => Ok(HostCommand::Stop {
                seq: parse_seq(f[1])?,
            }),
            (Some("LEGS"), 8) => Ok(HostCommand::Legs {
                seq: parse_seq(f[1])?,
                legs_mm: parse_legs(&f[2..8])?,
            }),
            (Some(w @ ("PING" | "HOME" | "STOP" | "LEGS")), n) => {
                Err(format!("{w} with {} fields", n - 1))
            }
            (w, _) => Err(format!("unknown command {:?}", w.unwrap_or(""))),
        }
    }

    fn body(&self) -> String {
        match self {
            HostCommand::Ping { seq } => format!("PING,{seq}"),
            HostCommand::Home { seq } => format!("HOME,{seq}"),
            HostCommand::Stop { seq } => format!("STOP,{seq}"),
            HostCommand::Legs { seq, legs_mm } => {
                let mut s = format!("LEGS,{seq}");
                push_legs(&mut s, legs_mm);
                s
            }
        }
    }
}

impl LineMessage for ControllerMessage {
    fn parse_fields(f: &[&str]) -> Result<Self, String> {
        match (f.first().copied(), f.len()) {
            (Some("ACK"), 2) => Ok(ControllerMessage::Ack {
                seq: parse_seq(f[1])?,
            }),
            (Some("NAK"), 3) => Ok(ControllerMessage::Nak {
                seq: parse_seq(f[1])?,
                reason: NakReason::parse(f[2]).ok_or_else(|| format!("NAK reason {:?}", f[2]))?,
            }),
            (Some("FB"), 9) => {
                let ms = f[1];
                if ms.is_empty() || !ms.bytes().all(|b| b.is_ascii_digit()) {
                    return Err(format!("FB uptime {ms:?} is not ms"));
                }
                Ok(ControllerMessage::Feedback {
                    uptime_ms: ms
                        .parse()
                        .map_err(|_| format!("FB uptime {ms:?} is not ms"))?,
                    legs_mm: parse_legs(&f[2..8])?,
                    state: ControllerState::parse(f[8])
                        .ok_or_else(|| format!("FB state {:?}", f[8]))?,
                })
            }
            (Some("FAULT"), 2) => Ok(ControllerMessage::Fault {
                code: FaultCode::parse(f[1]).ok_or_else(|| format!("fault code {:?}", f[1]))?,
            }),
            (Some(w @ ("ACK" | "NAK" | "FB" | "FAULT")), n) => {
                Err(format!("{w} with {} fields", n - 1))
            }
            (w, _) => Err(format!("unknown message {:?}", w.unwrap_or(""))),
        }
    }

    fn body(&self) -> String {
        match self {
            ControllerMessage::Ack { seq } => format!("ACK,{seq}"),
            ControllerMessage::Nak { seq, reason } => format!("NAK,{seq},{}", reason.word()),
            ControllerMessage::Feedback {
                uptime_ms,
                legs_mm,
                state,
            } => {
                let mut s = format!("FB,{uptime_ms}");
                push_legs(&mut s, legs_mm);
                let _ = write!(s, ",{}", state.word());
                s
            }
            ControllerMessage::Fault { code } => format!("FAULT,{}", code.word()),
        }
    }
}

/// A line that framed but did not check or parse.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum LineError {
    /// `*HH` did not match the body.
    Checksum,
    /// No `*HH`, or the fields are not a message of this direction.
    Syntax(String),
}

/// What the decoder yields.
#[derive(Debug, Clone, PartialEq)]
pub enum Decoded<M> {
    /// A checked, parsed message.
    Message(M),
    /// A `$…` line that failed; `seq` is the second field where it reads as a number (for NAKs).
    Bad {
        /// What failed.
        error: LineError,
        /// The sequence number, if readable.
        seq: Option<u16>,
    },
}

/// Decoder statistics.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct LineCounters {
    /// Good messages.
    pub messages: u64,
    /// Lines with a bad checksum.
    pub bad_checksum: u64,
    /// Lines with a good checksum that did not parse (or had none).
    pub bad_syntax: u64,
    /// Bytes outside any `$…` line, and over-long runs.
    pub dropped_bytes: u64,
}

/// The codec for messages of type `M` (decode) and any [`LineMessage`] (encode).
#[derive(Debug, Clone)]
pub struct LineCodec<M> {
    counters: LineCounters,
    discarding: bool,
    _m: PhantomData<fn() -> M>,
}

impl<M> Default for LineCodec<M> {
    fn default() -> Self {
        LineCodec {
            counters: LineCounters::default(),
            discarding: false,
            _m: PhantomData,
        }
    }
}

impl<M> LineCodec<M> {
    /// A fresh codec.
    pub fn new() -> Self {
        Self::default()
    }

    /// Counters so far.
    pub fn counters(&self) -> LineCounters {
        self.counters
    }
}

/// The host side decodes controller messages.
pub type HostCodec = LineCodec<ControllerMessage>;
/// The controller side decodes host commands.
pub type ControllerCodec = LineCodec<HostCommand>;

fn hex_val(b: u8) -> Option<u8> {
    (b as char).to_digit(16).map(|v| v as u8)
}

impl<M: LineMessage> Decoder for LineCodec<M> {
    type Item = Decoded<M>;
    type Error = std::io::Error;

    fn decode(&mut self, buf: &mut BytesMut) -> Result<Option<Decoded<M>>, std::io::Error> {
        loop {
            let Some(nl) = buf.iter().position(|b| *b == b'\n') else {
                if buf.len() > MAX_LINE {
                    self.counters.dropped_bytes += buf.len() as u64;
                    buf.clear();
                    self.discarding = true;
                }
                return Ok(None);
            };
            let n = nl + 1;
            let line = buf.split_to(n);
            if std::mem::take(&mut self.discarding) || n > MAX_LINE {
                self.counters.dropped_bytes += n as u64;
                continue;
            }
            let line = &line[..nl];
            let line = line.strip_suffix(b"\r").unwrap_or(line);
            // Resync: the message starts at the last '$'; anything before it is garbage.
            let Some(start) = line.iter().rposition(|b| *b == b'$') else {
                self.counters.dropped_bytes += n as u64;
                continue;
            };
            self.counters.dropped_bytes += start as u64;
            let msg = &line[start + 1..];
            let (body, sum) = match msg.iter().rposition(|b| *b == b'*') {
                Some(star) => (&msg[..star], Some(&msg[star + 1..])),
                None => (msg, None),
            };
            let text = String::from_utf8_lossy(body);
            let fields: Vec<&str> = text.split(',').collect();
            let seq = fields.get(1).and_then(|s| parse_seq(s).ok());
            let checked = match sum {
                Some([h, l]) => match (hex_val(*h), hex_val(*l)) {
                    (Some(h), Some(l)) => Some((h << 4 | l) == nmea_checksum(body)),
                    _ => None,
                },
                _ => None,
            };
            match checked {
                Some(true) => {}
                Some(false) => {
                    self.counters.bad_checksum += 1;
                    return Ok(Some(Decoded::Bad {
                        error: LineError::Checksum,
                        seq,
                    }));
                }
                None => {
                    self.counters.bad_syntax += 1;
                    return Ok(Some(Decoded::Bad {
                        error: LineError::Syntax("no *HH checksum".into()),
                        seq,
                    }));
                }
            }
            if !body.is_ascii() {
                self.counters.bad_syntax += 1;
                return Ok(Some(Decoded::Bad {
                    error: LineError::Syntax("non-ASCII bytes".into()),
                    seq,
                }));
            }
            return Ok(Some(match M::parse_fields(&fields) {
                Ok(m) => {
                    self.counters.messages += 1;
                    Decoded::Message(m)
                }
                Err(e) => {
                    self.counters.bad_syntax += 1;
                    Decoded::Bad {
                        error: LineError::Syntax(e),
                        seq,
                    }
                }
            }));
        }
    }

    fn decode_eof(&mut self, buf: &mut BytesMut) -> Result<Option<Decoded<M>>, std::io::Error> {
        match self.decode(buf)? {
            Some(v) => Ok(Some(v)),
            None => {
                self.counters.dropped_bytes += buf.len() as u64;
                buf.clear();
                Ok(None)
            }
        }
    }
}

impl<M, T: LineMessage> Encoder<T> for LineCodec<M> {
    type Error = std::io::Error;

    fn encode(&mut self, item: T, dst: &mut BytesMut) -> Result<(), std::io::Error> {
        dst.put_slice(frame_line(&item.body()).as_bytes());
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;

    fn decode_all<M: LineMessage>(bytes: &[u8]) -> (Vec<Decoded<M>>, LineCounters) {
        let mut c = LineCodec::<M>::new();
        let mut buf = BytesMut::from(bytes);
        let mut out = vec![];
        while let Some(v) = c.decode(&mut buf).unwrap() {
            out.push(v);
        }
        (out, c.counters())
    }

    #[test]
    fn checksums_by_hand() {
        // XOR of "PING,1": P^I^N^G^,^1 computed by hand = 0x50^0x49^0x4E^0x47^0x2C^0x31.
        let x = 0x50 ^ 0x49 ^ 0x4E ^ 0x47 ^ 0x2C ^ 0x31;
        assert_eq!(frame_line("PING,1"), format!("$PING,1*{x:02X}\r\n"));
        let legs = HostCommand::Legs {
            seq: 7,
            legs_mm: [480.0, 480.5, 481.25, 479.999, 0.004, 560.0],
        };
        assert!(frame_line(&legs.body())
            .starts_with("$LEGS,7,480.00,480.50,481.25,480.00,0.00,560.00*"));
    }

    #[test]
    fn decodes_each_controller_message() {
        let text = [
            frame_line("ACK,65535"),
            frame_line("NAK,12,RANGE"),
            frame_line("FB,123456,480.00,480.01,480.02,480.03,480.04,480.05,MOVING"),
            frame_line("FAULT,WATCHDOG"),
        ]
        .concat();
        let (out, k) = decode_all::<ControllerMessage>(text.as_bytes());
        assert_eq!(
            out,
            vec![
                Decoded::Message(ControllerMessage::Ack { seq: 65535 }),
                Decoded::Message(ControllerMessage::Nak {
                    seq: 12,
                    reason: NakReason::Range
                }),
                Decoded::Message(ControllerMessage::Feedback {
                    uptime_ms: 123456,
                    legs_mm: [480.0, 480.01, 480.02, 480.03, 480.04, 480.05],
                    state: ControllerState::Moving
                }),
                Decoded::Message(ControllerMessage::Fault {
                    code: FaultCode::Watchdog
                }),
            ]
        );
        assert_eq!(k.messages, 4);
        assert_eq!(k.dropped_bytes, 0);
    }

    #[test]
    fn bad_checksum_keeps_the_seq_and_garbage_before_dollar_is_dropped() {
        let mut line = frame_line("LEGS,42,480.00,480.00,480.00,480.00,480.00,480.00");
        // Flip a digit in the body: the checksum no longer matches.
        line = line.replacen("480.00", "481.00", 1);
        let stream = format!("\x01\x02xx{line}zz{}", frame_line("PING,43"));
        let (out, k) = decode_all::<HostCommand>(stream.as_bytes());
        assert_eq!(
            out,
            vec![
                Decoded::Bad {
                    error: LineError::Checksum,
                    seq: Some(42)
                },
                Decoded::Message(HostCommand::Ping { seq: 43 }),
            ]
        );
        assert_eq!(k.dropped_bytes, 4 + 2);
        assert_eq!(k.bad_checksum, 1);
    }

    #[test]
    fn syntax_errors() {
        for body in [
            "LEGS,1,480.00",
            "PING,70000",
            "PING,-1",
            "JUMP,3",
            "LEGS,1,a,b,c,d,e,f",
            "PING",
        ] {
            let (out, _) = decode_all::<HostCommand>(frame_line(body).as_bytes());
            assert!(
                matches!(
                    out.as_slice(),
                    [Decoded::Bad {
                        error: LineError::Syntax(_),
                        ..
                    }]
                ),
                "{body}: {out:?}"
            );
        }
        let (out, _) = decode_all::<HostCommand>(b"$PING,5\r\n");
        assert_eq!(
            out,
            vec![Decoded::Bad {
                error: LineError::Syntax("no *HH checksum".into()),
                seq: Some(5)
            }]
        );
    }

    /// Is there a `$BODY*HH` in `bytes`, inside one line, whose checksum holds and whose body parses to `m`?
    fn input_has_line_for(bytes: &[u8], m: &ControllerMessage) -> bool {
        for (i, _) in bytes.iter().enumerate().filter(|(_, b)| **b == b'$') {
            let rest = &bytes[i + 1..];
            let end = rest.iter().position(|b| *b == b'\n').unwrap_or(rest.len());
            let line = &rest[..end];
            for (j, _) in line.iter().enumerate().filter(|(_, b)| **b == b'*') {
                let body = &line[..j];
                if line.len() < j + 3 || !body.is_ascii() {
                    continue;
                }
                let hh = std::str::from_utf8(&line[j + 1..j + 3]).ok();
                if hh.and_then(|h| u8::from_str_radix(h, 16).ok()) != Some(nmea_checksum(body)) {
                    continue;
                }
                let text = std::str::from_utf8(body).unwrap();
                let fields: Vec<&str> = text.split(',').collect();
                if ControllerMessage::parse_fields(&fields).as_ref() == Ok(m) {
                    return true;
                }
            }
        }
        false
    }

    #[test]
    fn every_line_of_the_documented_example_session_checks_and_parses() {
        let doc = include_str!("../../../docs/stewart-protocol.md");
        let block = doc
            .split("## Example session")
            .nth(1)
            .and_then(|s| s.split("```").nth(1))
            .expect("example block");
        let (mut host, mut ctl, mut bad) = (0, 0, 0);
        for line in block.lines().filter(|l| l.contains('$')) {
            let msg = line
                .split('→')
                .nth(1)
                .unwrap()
                .split_whitespace()
                .next()
                .unwrap();
            let wire = format!("{msg}\r\n");
            if line.starts_with("host") {
                let (out, _) = decode_all::<HostCommand>(wire.as_bytes());
                assert!(
                    matches!(out.as_slice(), [Decoded::Message(_)]),
                    "{line}: {out:?}"
                );
                host += 1;
                // The corrupted line shown beside it really fails its checksum.
                if let Some(arrived) = line.split("arrives as ").nth(1) {
                    let arrived = format!("{}\r\n", arrived.split(':').next().unwrap());
                    let (out, _) = decode_all::<HostCommand>(arrived.as_bytes());
                    assert!(
                        matches!(
                            out.as_slice(),
                            [Decoded::Bad {
                                error: LineError::Checksum,
                                seq: Some(5)
                            }]
                        ),
                        "{out:?}"
                    );
                    bad += 1;
                }
            } else {
                let (out, _) = decode_all::<ControllerMessage>(wire.as_bytes());
                assert!(
                    matches!(out.as_slice(), [Decoded::Message(_)]),
                    "{line}: {out:?}"
                );
                ctl += 1;
            }
        }
        assert!(host >= 6 && ctl >= 10 && bad == 1, "{host} {ctl} {bad}");
    }

    fn legs_strategy() -> impl Strategy<Value = [f64; 6]> {
        proptest::array::uniform6(0u32..10_000_000).prop_map(|a| a.map(|c| c as f64 / 100.0))
    }

    fn host_strategy() -> impl Strategy<Value = HostCommand> {
        prop_oneof![
            any::<u16>().prop_map(|seq| HostCommand::Ping { seq }),
            any::<u16>().prop_map(|seq| HostCommand::Home { seq }),
            any::<u16>().prop_map(|seq| HostCommand::Stop { seq }),
            (any::<u16>(), legs_strategy())
                .prop_map(|(seq, legs_mm)| HostCommand::Legs { seq, legs_mm }),
        ]
    }

    fn controller_strategy() -> impl Strategy<Value = ControllerMessage> {
        let state = prop_oneof![
            Just(ControllerState::Idle),
            Just(ControllerState::Moving),
            Just(ControllerState::Hold),
            Just(ControllerState::Fault)
        ];
        let reason = prop_oneof![
            Just(NakReason::Checksum),
            Just(NakReason::Syntax),
            Just(NakReason::Range),
            Just(NakReason::Fault)
        ];
        let code = prop_oneof![
            Just(FaultCode::Watchdog),
            Just(FaultCode::Limit),
            Just(FaultCode::Estop),
            Just(FaultCode::Drive)
        ];
        prop_oneof![
            any::<u16>().prop_map(|seq| ControllerMessage::Ack { seq }),
            (any::<u16>(), reason).prop_map(|(seq, reason)| ControllerMessage::Nak { seq, reason }),
            (0u64..1 << 40, legs_strategy(), state).prop_map(|(uptime_ms, legs_mm, state)| {
                ControllerMessage::Feedback {
                    uptime_ms,
                    legs_mm,
                    state,
                }
            }),
            code.prop_map(|code| ControllerMessage::Fault { code }),
        ]
    }

    proptest! {
        #![proptest_config(ProptestConfig::with_cases(256))]

        #[test]
        fn host_commands_round_trip(cmds in proptest::collection::vec(host_strategy(), 1..20), chunk in 1usize..50) {
            let mut enc = ControllerCodec::new();
            let mut wire = BytesMut::new();
            for c in &cmds {
                enc.encode(*c, &mut wire).unwrap();
            }
            let mut dec = ControllerCodec::new();
            let mut buf = BytesMut::new();
            let mut out = vec![];
            for part in wire.chunks(chunk) {
                buf.extend_from_slice(part);
                while let Some(Decoded::Message(m)) = dec.decode(&mut buf).unwrap() {
                    out.push(m);
                }
            }
            prop_assert_eq!(out, cmds);
        }

        #[test]
        fn controller_messages_round_trip(msgs in proptest::collection::vec(controller_strategy(), 1..20)) {
            let mut c = HostCodec::new();
            let mut wire = BytesMut::new();
            for m in &msgs {
                c.encode(*m, &mut wire).unwrap();
            }
            let mut out = vec![];
            while let Some(Decoded::Message(m)) = c.decode(&mut wire).unwrap() {
                out.push(m);
            }
            prop_assert_eq!(out, msgs);
        }

        #[test]
        fn any_bytes_never_panic_and_yield_only_lines_they_contain(
            bytes in proptest::collection::vec(
                prop_oneof![Just(b'$'), Just(b'*'), Just(b','), Just(b'\n'), Just(b'\r'), any::<u8>()], 0..500),
            chunk in 1usize..64,
        ) {
            let mut c = HostCodec::new();
            let mut buf = BytesMut::new();
            let mut out = vec![];
            for part in bytes.chunks(chunk) {
                buf.extend_from_slice(part);
                while let Some(d) = c.decode(&mut buf).unwrap() {
                    out.push(d);
                }
            }
            for d in out {
                if let Decoded::Message(m) = d {
                    prop_assert!(input_has_line_for(&bytes, &m), "{:?} not in input", m);
                }
            }
        }

        #[test]
        fn resyncs_after_garbage_with_exact_counters(
            cmds in proptest::collection::vec(host_strategy(), 1..10),
            garbage in proptest::collection::vec(
                any::<u8>().prop_filter("no framing bytes", |b| *b != b'$' && *b != b'\n'), 0..20),
        ) {
            let mut wire = BytesMut::new();
            let mut enc = ControllerCodec::new();
            for c in &cmds {
                wire.extend_from_slice(&garbage);
                enc.encode(*c, &mut wire).unwrap();
            }
            let mut dec = ControllerCodec::new();
            let mut out = vec![];
            while let Some(d) = dec.decode(&mut wire).unwrap() {
                out.push(d);
            }
            let expect: Vec<Decoded<HostCommand>> = cmds.iter().map(|c| Decoded::Message(*c)).collect();
            prop_assert_eq!(out, expect);
            prop_assert_eq!(dec.counters().dropped_bytes, (garbage.len() * cmds.len()) as u64);
        }
    }
}
