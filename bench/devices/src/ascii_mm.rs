//! ASCII millimetre lines (`1234\r\n`) as VL53L1X-class microcontroller bridges print, as a pure
//! codec: the first (possibly partial) line and any malformed line are dropped and counted. No paper equations.

use super::RangeStatus;
use bytes::{Buf, BufMut, BytesMut};
use tokio_util::codec::{Decoder, Encoder};

/// Longest line accepted, terminator included; longer ones are garbage.
pub const MAX_LINE: usize = 16;

/// Decoder statistics.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct AsciiCounters {
    /// Well-formed lines.
    pub lines: u64,
    /// Lines that were not a number (or were too long).
    pub bad_lines: u64,
    /// Bytes thrown away (bad lines, the first partial line, over-long runs).
    pub dropped_bytes: u64,
}

/// The pure codec: bytes ⇄ millimetre values.
#[derive(Debug, Clone, Default)]
pub struct AsciiMmCodec {
    synced: bool,
    discarding: bool,
    counters: AsciiCounters,
}

impl AsciiMmCodec {
    /// A fresh decoder; it syncs on the first line terminator it sees.
    pub fn new() -> Self {
        Self::default()
    }

    /// A decoder that trusts the first line (the stream is known to start at a line boundary).
    pub fn synced() -> Self {
        AsciiMmCodec {
            synced: true,
            ..Self::default()
        }
    }

    /// Counters so far.
    pub fn counters(&self) -> AsciiCounters {
        self.counters
    }
}

fn parse_mm(line: &[u8]) -> Option<i32> {
    let digits = line.strip_prefix(b"-").unwrap_or(line);
    if digits.is_empty() || digits.len() > 6 || !digits.iter().all(u8::is_ascii_digit) {
        return None;
    }
    std::str::from_utf8(line).ok()?.parse().ok()
}

impl Decoder for AsciiMmCodec {
    type Item = i32;
    type Error = std::io::Error;

    fn decode(&mut self, buf: &mut BytesMut) -> Result<Option<i32>, std::io::Error> {
        loop {
            let Some(nl) = buf.iter().position(|b| *b == b'\n') else {
                if buf.len() > MAX_LINE {
                    self.counters.dropped_bytes += buf.len() as u64;
                    if self.synced && !self.discarding {
                        self.counters.bad_lines += 1;
                    }
                    buf.clear();
                    self.discarding = true;
                }
                return Ok(None);
            };
            let n = nl + 1;
            if !self.synced || self.discarding {
                self.synced = true;
                self.discarding = false;
                self.counters.dropped_bytes += n as u64;
                buf.advance(n);
                continue;
            }
            let line = &buf[..nl];
            let line = line.strip_suffix(b"\r").unwrap_or(line);
            if line.is_empty() {
                self.counters.dropped_bytes += n as u64;
                buf.advance(n);
                continue;
            }
            match parse_mm(line) {
                Some(v) if n <= MAX_LINE => {
                    buf.advance(n);
                    self.counters.lines += 1;
                    return Ok(Some(v));
                }
                _ => {
                    self.counters.bad_lines += 1;
                    self.counters.dropped_bytes += n as u64;
                    buf.advance(n);
                }
            }
        }
    }

    fn decode_eof(&mut self, buf: &mut BytesMut) -> Result<Option<i32>, std::io::Error> {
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

impl Encoder<i32> for AsciiMmCodec {
    type Error = std::io::Error;

    fn encode(&mut self, mm: i32, dst: &mut BytesMut) -> Result<(), std::io::Error> {
        dst.put_slice(format!("{mm}\r\n").as_bytes());
        Ok(())
    }
}

/// How to read millimetre values.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct AsciiInterpretation {
    /// Values at or above this (m) are out of range (VL53L1X long mode: 4 m).
    pub max_range_m: f64,
}

impl Default for AsciiInterpretation {
    fn default() -> Self {
        AsciiInterpretation { max_range_m: 4.0 }
    }
}

impl AsciiInterpretation {
    /// Distance (m) and status: negative values are the bridge's "no target", zero and
    /// values beyond the maximum are out of range.
    pub fn interpret(&self, mm: i32) -> (Option<f64>, RangeStatus) {
        let m = mm as f64 / 1000.0;
        if mm < 0 {
            (None, RangeStatus::Weak)
        } else if mm == 0 || m >= self.max_range_m {
            (None, RangeStatus::OutOfRange)
        } else {
            (Some(m), RangeStatus::Valid)
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;

    fn decode_all(c: &mut AsciiMmCodec, bytes: &[u8]) -> Vec<i32> {
        let mut buf = BytesMut::from(bytes);
        let mut out = vec![];
        while let Some(v) = c.decode(&mut buf).unwrap() {
            out.push(v);
        }
        out
    }

    #[test]
    fn first_partial_line_is_dropped_then_lines_decode() {
        let mut c = AsciiMmCodec::new();
        let v = decode_all(&mut c, b"34\r\n1234\r\n987\n-1\r\n");
        assert_eq!(v, vec![1234, 987, -1]);
        assert_eq!(
            c.counters(),
            AsciiCounters {
                lines: 3,
                bad_lines: 0,
                dropped_bytes: 4
            }
        );
    }

    #[test]
    fn garbage_lines_and_overlong_runs_are_counted() {
        let mut c = AsciiMmCodec::synced();
        let v = decode_all(&mut c, b"12x4\r\n1500\r\nRANGE STATUS 7 SIGMA\r\n1501\r\n");
        assert_eq!(v, vec![1500, 1501]);
        let k = c.counters();
        assert_eq!(k.bad_lines, 2);
        assert_eq!(k.dropped_bytes, 6 + 22);
    }

    #[test]
    fn interpretation() {
        let i = AsciiInterpretation::default();
        assert_eq!(i.interpret(1234), (Some(1.234), RangeStatus::Valid));
        assert_eq!(i.interpret(-1).1, RangeStatus::Weak);
        assert_eq!(i.interpret(0).1, RangeStatus::OutOfRange);
        assert_eq!(i.interpret(4000).1, RangeStatus::OutOfRange);
    }

    proptest! {
        #![proptest_config(ProptestConfig::with_cases(512))]

        #[test]
        fn any_bytes_never_panic_and_yield_only_lines_they_contain(
            bytes in proptest::collection::vec(
                prop_oneof![Just(b'\n'), Just(b'\r'), Just(b'-'), b'0'..=b'9', any::<u8>()], 0..400),
            chunk in 1usize..30,
        ) {
            let mut c = AsciiMmCodec::new();
            let mut buf = BytesMut::new();
            let mut out = vec![];
            for part in bytes.chunks(chunk) {
                buf.extend_from_slice(part);
                while let Some(v) = c.decode(&mut buf).unwrap() {
                    out.push(v);
                }
            }
            while let Some(v) = c.decode_eof(&mut buf).unwrap() {
                out.push(v);
            }
            // Each value must be a whole line of the input that follows a line terminator.
            let lines: Vec<&[u8]> = bytes.split(|b| *b == b'\n').collect();
            let complete = &lines[1..lines.len().saturating_sub(1).max(1)];
            let mut candidates = complete.iter().filter_map(|l| {
                let l = l.strip_suffix(b"\r").unwrap_or(l);
                parse_mm(l)
            });
            for v in &out {
                prop_assert!(candidates.any(|c| c == *v), "{} not a line of the input (in order)", v);
            }
            let k = c.counters();
            prop_assert_eq!(k.lines as usize, out.len());
        }

        #[test]
        fn encoder_then_decoder_round_trips(values in proptest::collection::vec(-999_999i32..999_999, 1..50)) {
            let mut c = AsciiMmCodec::synced();
            let mut buf = BytesMut::new();
            for v in &values {
                c.encode(*v, &mut buf).unwrap();
            }
            let mut out = vec![];
            while let Some(v) = c.decode(&mut buf).unwrap() {
                out.push(v);
            }
            prop_assert_eq!(out, values);
            prop_assert_eq!(c.counters().dropped_bytes, 0);
        }

        #[test]
        fn resyncs_after_garbage_with_exact_counters(
            values in proptest::collection::vec(0i32..9999, 1..20),
            garbage in proptest::collection::vec(
                any::<u8>().prop_filter("no terminator", |b| *b != b'\n'), 1..10),
        ) {
            // Garbage glued before each line spoils exactly that line.
            let mut stream = b"\r\n".to_vec();
            let mut clean = vec![];
            for (k, v) in values.iter().enumerate() {
                if k % 2 == 1 {
                    stream.extend_from_slice(&garbage);
                    let line = format!("{v}\r\n");
                    let spoilt = [garbage.as_slice(), line.as_bytes()].concat();
                    // Garbage of digits can still form a number: then it is a (different) good line.
                    if parse_mm(&spoilt[..spoilt.len() - 2]).is_some() && spoilt.len() <= MAX_LINE {
                        clean.push(parse_mm(&spoilt[..spoilt.len() - 2]).unwrap());
                    }
                } else {
                    clean.push(*v);
                }
                stream.extend_from_slice(format!("{v}\r\n").as_bytes());
            }
            let mut c = AsciiMmCodec::new();
            let out = decode_all(&mut c, &stream);
            prop_assert_eq!(&out, &clean);
            let k = c.counters();
            prop_assert_eq!(k.lines as usize + k.bad_lines as usize, values.len());
        }
    }
}
