//! Benewake TFmini / TFmini-S / TFmini Plus / TF-Luna serial protocol as a pure codec: 9-byte data
//! frames `59 59 DL DH SL SH TL TH SUM`, `5A LEN ID … SUM` command frames, byte-wise resync. No paper equations.

use super::RangeStatus;
use bytes::{Buf, BufMut, BytesMut};
use tokio_util::codec::{Decoder, Encoder};

/// Data frame header byte (twice).
pub const DATA_HEADER: u8 = 0x59;
/// Command / response frame header byte.
pub const COMMAND_HEADER: u8 = 0x5A;
/// Length of a data frame.
pub const DATA_LEN: usize = 9;
/// Longest command frame we accept (the protocol's are 4–9 bytes).
pub const MAX_COMMAND_LEN: usize = 16;

/// Distance marker: signal too weak (−1).
pub const DIST_WEAK: u16 = 0xFFFF;
/// Distance marker: receiver saturated (−2).
pub const DIST_SATURATED: u16 = 0xFFFE;
/// Distance marker: ambient light flood (−4).
pub const DIST_AMBIENT: u16 = 0xFFFC;

/// Low byte of the sum of `bytes`: the checksum of both frame kinds.
pub fn checksum(bytes: &[u8]) -> u8 {
    bytes.iter().fold(0u8, |s, b| s.wrapping_add(*b))
}

/// One 9-byte data frame, fields as sent.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub struct BenewakeFrame {
    /// Distance in the sensor's unit (cm or mm), or one of the `DIST_*` markers.
    pub distance: u16,
    /// Signal strength.
    pub strength: u16,
    /// Raw temperature (°C = raw/8 − 256 on TFmini-S/Plus/TF-Luna).
    pub temperature_raw: u16,
}

impl BenewakeFrame {
    /// The 9 bytes on the wire.
    pub fn to_bytes(&self) -> [u8; DATA_LEN] {
        let d = self.distance.to_le_bytes();
        let s = self.strength.to_le_bytes();
        let t = self.temperature_raw.to_le_bytes();
        let mut b = [
            DATA_HEADER,
            DATA_HEADER,
            d[0],
            d[1],
            s[0],
            s[1],
            t[0],
            t[1],
            0,
        ];
        b[8] = checksum(&b[..8]);
        b
    }

    /// Chip temperature (°C).
    pub fn temperature_c(&self) -> f64 {
        self.temperature_raw as f64 / 8.0 - 256.0
    }
}

/// A command sent to the sensor, or its response: `5A LEN ID payload… SUM`.
#[derive(Debug, Clone, PartialEq, Eq, Hash)]
pub struct CommandFrame {
    /// Command identifier.
    pub id: u8,
    /// Payload bytes (LEN − 4 of them).
    pub payload: Vec<u8>,
}

/// Command id: set the output frame rate (payload: Hz, little-endian u16).
pub const ID_FRAME_RATE: u8 = 0x03;
/// Command id: output format (payload: 0x01 = 9-byte cm, 0x06 = 9-byte mm).
pub const ID_OUTPUT_FORMAT: u8 = 0x05;
/// Command id: save settings to flash (response payload: 0 = success).
pub const ID_SAVE: u8 = 0x11;

impl CommandFrame {
    /// Set the frame rate.
    pub fn frame_rate(hz: u16) -> Self {
        CommandFrame {
            id: ID_FRAME_RATE,
            payload: hz.to_le_bytes().to_vec(),
        }
    }

    /// Choose cm or mm 9-byte output.
    pub fn output_format(unit: DistanceUnit) -> Self {
        CommandFrame {
            id: ID_OUTPUT_FORMAT,
            payload: vec![match unit {
                DistanceUnit::Cm => 0x01,
                DistanceUnit::Mm => 0x06,
            }],
        }
    }

    /// Save settings.
    pub fn save() -> Self {
        CommandFrame {
            id: ID_SAVE,
            payload: vec![],
        }
    }

    /// The bytes on the wire (None if the payload is too long for the LEN byte we accept).
    pub fn to_bytes(&self) -> Option<Vec<u8>> {
        let len = self.payload.len() + 4;
        if len > MAX_COMMAND_LEN {
            return None;
        }
        let mut b = Vec::with_capacity(len);
        b.push(COMMAND_HEADER);
        b.push(len as u8);
        b.push(self.id);
        b.extend_from_slice(&self.payload);
        b.push(checksum(&b));
        Some(b)
    }
}

/// What the decoder yields.
#[derive(Debug, Clone, PartialEq, Eq, Hash)]
pub enum BenewakeItem {
    /// A data frame with a good checksum.
    Data(BenewakeFrame),
    /// A command response (or echo) with a good checksum.
    Response(CommandFrame),
}

/// The sensor's distance unit; in config files `cm` or `mm`.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, serde::Deserialize)]
#[serde(try_from = "String")]
pub enum DistanceUnit {
    /// Centimetres (factory default).
    Cm,
    /// Millimetres.
    Mm,
}

impl std::str::FromStr for DistanceUnit {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, String> {
        match s {
            "cm" => Ok(DistanceUnit::Cm),
            "mm" => Ok(DistanceUnit::Mm),
            other => Err(format!("{other:?} is not cm or mm")),
        }
    }
}

impl TryFrom<String> for DistanceUnit {
    type Error = String;
    fn try_from(s: String) -> Result<Self, String> {
        s.parse()
    }
}

impl DistanceUnit {
    /// Metres per count.
    pub fn metres(self) -> f64 {
        match self {
            DistanceUnit::Cm => 0.01,
            DistanceUnit::Mm => 0.001,
        }
    }
}

/// Decoder statistics.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct BenewakeCounters {
    /// Data frames with a good checksum.
    pub frames: u64,
    /// Command responses with a good checksum.
    pub responses: u64,
    /// Data-frame candidates (59 59 …) whose checksum failed.
    pub bad_checksum: u64,
    /// Bytes thrown away while resynchronising.
    pub dropped_bytes: u64,
}

/// The pure codec: bytes ⇄ frames, resynchronising one byte at a time.
#[derive(Debug, Clone, Default)]
pub struct BenewakeCodec {
    counters: BenewakeCounters,
}

impl BenewakeCodec {
    /// A fresh decoder.
    pub fn new() -> Self {
        Self::default()
    }

    /// Counters so far.
    pub fn counters(&self) -> BenewakeCounters {
        self.counters
    }

    fn drop_one(&mut self, buf: &mut BytesMut) {
        buf.advance(1);
        self.counters.dropped_bytes += 1;
    }
}

impl Decoder for BenewakeCodec {
    type Item = BenewakeItem;
    type Error = std::io::Error;

    fn decode(&mut self, buf: &mut BytesMut) -> Result<Option<BenewakeItem>, std::io::Error> {
        loop {
            let Some(&b0) = buf.first() else {
                return Ok(None);
            };
            match b0 {
                DATA_HEADER => {
                    if buf.len() < 2 {
                        return Ok(None);
                    }
                    if buf[1] != DATA_HEADER {
                        self.drop_one(buf);
                        continue;
                    }
                    if buf.len() < DATA_LEN {
                        return Ok(None);
                    }
                    if checksum(&buf[..8]) != buf[8] {
                        self.counters.bad_checksum += 1;
                        self.drop_one(buf);
                        continue;
                    }
                    let f = BenewakeFrame {
                        distance: u16::from_le_bytes([buf[2], buf[3]]),
                        strength: u16::from_le_bytes([buf[4], buf[5]]),
                        temperature_raw: u16::from_le_bytes([buf[6], buf[7]]),
                    };
                    buf.advance(DATA_LEN);
                    self.counters.frames += 1;
                    return Ok(Some(BenewakeItem::Data(f)));
                }
                COMMAND_HEADER => {
                    if buf.len() < 2 {
                        return Ok(None);
                    }
                    let len = buf[1] as usize;
                    if !(4..=MAX_COMMAND_LEN).contains(&len) {
                        self.drop_one(buf);
                        continue;
                    }
                    if buf.len() < len {
                        return Ok(None);
                    }
                    if checksum(&buf[..len - 1]) != buf[len - 1] {
                        self.drop_one(buf);
                        continue;
                    }
                    let r = CommandFrame {
                        id: buf[2],
                        payload: buf[3..len - 1].to_vec(),
                    };
                    buf.advance(len);
                    self.counters.responses += 1;
                    return Ok(Some(BenewakeItem::Response(r)));
                }
                _ => self.drop_one(buf),
            }
        }
    }

    fn decode_eof(&mut self, buf: &mut BytesMut) -> Result<Option<BenewakeItem>, std::io::Error> {
        match self.decode(buf)? {
            Some(item) => Ok(Some(item)),
            None => {
                // An incomplete frame at the end of the stream is dropped, and counted.
                self.counters.dropped_bytes += buf.len() as u64;
                buf.clear();
                Ok(None)
            }
        }
    }
}

impl Encoder<BenewakeFrame> for BenewakeCodec {
    type Error = std::io::Error;

    fn encode(&mut self, f: BenewakeFrame, dst: &mut BytesMut) -> Result<(), std::io::Error> {
        dst.put_slice(&f.to_bytes());
        Ok(())
    }
}

impl Encoder<CommandFrame> for BenewakeCodec {
    type Error = std::io::Error;

    fn encode(&mut self, c: CommandFrame, dst: &mut BytesMut) -> Result<(), std::io::Error> {
        let b = c.to_bytes().ok_or_else(|| {
            std::io::Error::new(
                std::io::ErrorKind::InvalidInput,
                format!(
                    "command 0x{:02X}: payload of {} bytes is too long",
                    c.id,
                    c.payload.len()
                ),
            )
        })?;
        dst.put_slice(&b);
        Ok(())
    }
}

/// How to read distances out of data frames.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct BenewakeInterpretation {
    /// The unit the sensor is set to.
    pub unit: DistanceUnit,
    /// Readings with less strength are "weak" (Benewake: 100).
    pub strength_floor: u16,
    /// The model's maximum range (m): TFmini/-S/Plus 12, TF-Luna 8.
    pub max_range_m: f64,
}

impl Default for BenewakeInterpretation {
    fn default() -> Self {
        BenewakeInterpretation {
            unit: DistanceUnit::Cm,
            strength_floor: 100,
            max_range_m: 12.0,
        }
    }
}

impl BenewakeInterpretation {
    /// Distance (m) and status of a frame: markers, saturation, strength floor, then range.
    pub fn interpret(&self, f: &BenewakeFrame) -> (Option<f64>, RangeStatus) {
        let status = match f.distance {
            DIST_WEAK => RangeStatus::Weak,
            DIST_SATURATED => RangeStatus::Saturated,
            DIST_AMBIENT => RangeStatus::AmbientFlood,
            _ if f.strength == 0xFFFF => RangeStatus::Saturated,
            _ if f.strength < self.strength_floor => RangeStatus::Weak,
            0 => RangeStatus::OutOfRange,
            d if d as f64 * self.unit.metres() >= self.max_range_m => RangeStatus::OutOfRange,
            _ => RangeStatus::Valid,
        };
        match status {
            RangeStatus::Valid => (Some(f.distance as f64 * self.unit.metres()), status),
            s => (None, s),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;

    fn decode_all(codec: &mut BenewakeCodec, bytes: &[u8]) -> Vec<BenewakeItem> {
        let mut buf = BytesMut::from(bytes);
        let mut out = vec![];
        while let Some(i) = codec.decode(&mut buf).unwrap() {
            out.push(i);
        }
        out
    }

    #[test]
    fn datasheet_example_frame() {
        // TFmini Plus manual: 59 59 (dist 0x00C8 = 200 cm) … checksum = low byte of the sum.
        let bytes = [0x59, 0x59, 0xC8, 0x00, 0x10, 0x02, 0x00, 0x09, 0];
        let sum: u32 = bytes[..8].iter().map(|b| *b as u32).sum();
        let mut b = bytes;
        b[8] = (sum & 0xFF) as u8;
        let items = decode_all(&mut BenewakeCodec::new(), &b);
        assert_eq!(
            items,
            vec![BenewakeItem::Data(BenewakeFrame {
                distance: 200,
                strength: 0x0210,
                temperature_raw: 0x0900
            })]
        );
        if let BenewakeItem::Data(f) = items[0] {
            assert_eq!(f.temperature_c(), 32.0);
            assert_eq!(f.to_bytes(), b);
        }
    }

    #[test]
    fn command_frames_match_the_manual() {
        // Manual values: frame rate 100 Hz = 5A 06 03 64 00 C7; mm output = 5A 05 05 06 6A;
        // cm output = 5A 05 05 01 65; save = 5A 04 11 6F.
        assert_eq!(
            CommandFrame::frame_rate(100).to_bytes().unwrap(),
            vec![0x5A, 0x06, 0x03, 0x64, 0x00, 0xC7]
        );
        assert_eq!(
            CommandFrame::output_format(DistanceUnit::Mm)
                .to_bytes()
                .unwrap(),
            vec![0x5A, 0x05, 0x05, 0x06, 0x6A]
        );
        assert_eq!(
            CommandFrame::output_format(DistanceUnit::Cm)
                .to_bytes()
                .unwrap(),
            vec![0x5A, 0x05, 0x05, 0x01, 0x65]
        );
        assert_eq!(
            CommandFrame::save().to_bytes().unwrap(),
            vec![0x5A, 0x04, 0x11, 0x6F]
        );
        // The save response 5A 05 11 00 70 decodes as a response.
        let items = decode_all(&mut BenewakeCodec::new(), &[0x5A, 0x05, 0x11, 0x00, 0x70]);
        assert_eq!(
            items,
            vec![BenewakeItem::Response(CommandFrame {
                id: 0x11,
                payload: vec![0]
            })]
        );
    }

    #[test]
    fn interpretation_of_markers_floor_and_range() {
        let i = BenewakeInterpretation::default();
        let f = |distance, strength| BenewakeFrame {
            distance,
            strength,
            temperature_raw: 2048 + 200,
        };
        assert_eq!(i.interpret(&f(153, 500)), (Some(1.53), RangeStatus::Valid));
        assert_eq!(i.interpret(&f(153, 99)), (None, RangeStatus::Weak));
        assert_eq!(i.interpret(&f(153, 100)).1, RangeStatus::Valid);
        assert_eq!(i.interpret(&f(DIST_WEAK, 500)).1, RangeStatus::Weak);
        assert_eq!(
            i.interpret(&f(DIST_SATURATED, 500)).1,
            RangeStatus::Saturated
        );
        assert_eq!(
            i.interpret(&f(DIST_AMBIENT, 500)).1,
            RangeStatus::AmbientFlood
        );
        assert_eq!(i.interpret(&f(153, 0xFFFF)).1, RangeStatus::Saturated);
        assert_eq!(i.interpret(&f(1200, 500)).1, RangeStatus::OutOfRange);
        assert_eq!(i.interpret(&f(0, 500)).1, RangeStatus::OutOfRange);
        let luna_mm = BenewakeInterpretation {
            unit: DistanceUnit::Mm,
            strength_floor: 100,
            max_range_m: 8.0,
        };
        assert_eq!(
            luna_mm.interpret(&f(1530, 500)),
            (Some(1.53), RangeStatus::Valid)
        );
        assert_eq!(luna_mm.interpret(&f(8000, 500)).1, RangeStatus::OutOfRange);
    }

    #[test]
    fn resync_counts_garbage_and_bad_checksums_exactly() {
        let good = BenewakeFrame {
            distance: 150,
            strength: 300,
            temperature_raw: 2300,
        }
        .to_bytes();
        let mut bad = good;
        bad[8] = bad[8].wrapping_add(1);
        // 4 garbage bytes, the last a lone header: with the good frame's 59 59 it makes a
        // 59 59 59 … candidate whose checksum fails, so that counts as a bad checksum too.
        let mut stream = vec![0x00, 0x13, 0xFE, 0x59];
        stream.extend_from_slice(&good);
        stream.extend_from_slice(&bad);
        stream.extend_from_slice(&good);
        let mut c = BenewakeCodec::new();
        let items = decode_all(&mut c, &stream);
        assert_eq!(items.len(), 2);
        assert_eq!(
            c.counters(),
            BenewakeCounters {
                frames: 2,
                responses: 0,
                bad_checksum: 2,
                dropped_bytes: 4 + 9
            }
        );
    }

    #[test]
    fn split_frames_wait_for_the_rest() {
        let good = BenewakeFrame {
            distance: 321,
            strength: 1000,
            temperature_raw: 2300,
        }
        .to_bytes();
        let mut c = BenewakeCodec::new();
        let mut buf = BytesMut::new();
        for (k, b) in good.iter().enumerate() {
            buf.put_u8(*b);
            let r = c.decode(&mut buf).unwrap();
            assert_eq!(r.is_some(), k == 8);
        }
        assert_eq!(c.counters().dropped_bytes, 0);
    }

    fn is_substring(hay: &[u8], needle: &[u8]) -> bool {
        hay.windows(needle.len()).any(|w| w == needle)
    }

    fn frame_strategy() -> impl Strategy<Value = BenewakeFrame> {
        (any::<u16>(), any::<u16>(), any::<u16>()).prop_map(|(d, s, t)| BenewakeFrame {
            distance: d,
            strength: s,
            temperature_raw: t,
        })
    }

    proptest! {
        #![proptest_config(ProptestConfig::with_cases(512))]

        #[test]
        fn any_bytes_never_panic_and_yield_only_frames_they_contain(
            bytes in proptest::collection::vec(any::<u8>(), 0..600),
            chunk in 1usize..40,
        ) {
            let mut c = BenewakeCodec::new();
            let mut buf = BytesMut::new();
            let mut items = vec![];
            for part in bytes.chunks(chunk) {
                buf.extend_from_slice(part);
                while let Some(i) = c.decode(&mut buf).unwrap() {
                    items.push(i);
                }
            }
            while let Some(i) = c.decode_eof(&mut buf).unwrap() {
                items.push(i);
            }
            for i in &items {
                let wire = match i {
                    BenewakeItem::Data(f) => f.to_bytes().to_vec(),
                    BenewakeItem::Response(r) => r.to_bytes().unwrap(),
                };
                prop_assert!(is_substring(&bytes, &wire), "{:?} not in input", i);
            }
            // Every byte is accounted for: consumed in an item or dropped.
            let consumed: usize = items.iter().map(|i| match i {
                BenewakeItem::Data(_) => DATA_LEN,
                BenewakeItem::Response(r) => r.payload.len() + 4,
            }).sum();
            prop_assert_eq!(consumed as u64 + c.counters().dropped_bytes, bytes.len() as u64);
        }

        #[test]
        fn encoder_then_decoder_round_trips(frames in proptest::collection::vec(frame_strategy(), 1..50)) {
            let mut c = BenewakeCodec::new();
            let mut buf = BytesMut::new();
            for f in &frames {
                c.encode(*f, &mut buf).unwrap();
            }
            let mut out = vec![];
            while let Some(BenewakeItem::Data(f)) = c.decode(&mut buf).unwrap() {
                out.push(f);
            }
            prop_assert_eq!(out, frames);
            prop_assert_eq!(c.counters().dropped_bytes, 0);
        }

        #[test]
        fn resyncs_after_garbage_with_exact_counters(
            frames in proptest::collection::vec(frame_strategy(), 1..20),
            garbage in proptest::collection::vec(
                any::<u8>().prop_filter("not a header", |b| *b != DATA_HEADER && *b != COMMAND_HEADER), 0..30),
        ) {
            // Frames whose own bytes hold no header byte, so that no false frame can start inside them.
            let frames: Vec<BenewakeFrame> = frames.into_iter().filter(|f| {
                f.to_bytes()[2..].iter().all(|b| *b != DATA_HEADER && *b != COMMAND_HEADER)
            }).collect();
            let mut stream = garbage.clone();
            for f in &frames {
                stream.extend_from_slice(&f.to_bytes());
                stream.extend_from_slice(&garbage);
            }
            let mut c = BenewakeCodec::new();
            let items = decode_all(&mut c, &stream);
            let expect: Vec<BenewakeItem> = frames.iter().map(|f| BenewakeItem::Data(*f)).collect();
            prop_assert_eq!(items, expect);
            prop_assert_eq!(c.counters().dropped_bytes, (garbage.len() * (frames.len() + 1)) as u64);
            prop_assert_eq!(c.counters().bad_checksum, 0);
        }
    }
}
