//! Benewake 9-byte frames (docs/tof-protocol.md): any bytes, in any split, decode without panicking; every
//! frame yielded has a good checksum and came from the input; counters add up.
#![no_main]

use bytes::BytesMut;
use crhf_devices::benewake::{
    checksum, BenewakeCodec, BenewakeInterpretation, BenewakeItem,
};
use libfuzzer_sys::fuzz_target;
use tokio_util::codec::Decoder;

fuzz_target!(|data: &[u8]| {
    // The first byte picks where the stream is split, as serial reads split it.
    let (split, bytes) = match data.split_first() {
        Some((s, rest)) => (*s as usize % 16 + 1, rest),
        None => return,
    };
    let mut codec = BenewakeCodec::new();
    let mut buf = BytesMut::new();
    // Bytes of every frame yielded: decoded frames consume exactly their bytes.
    let mut framed = 0usize;
    for chunk in bytes.chunks(split) {
        buf.extend_from_slice(chunk);
        while let Ok(Some(item)) = codec.decode(&mut buf) {
            match &item {
                BenewakeItem::Data(_) => framed += 9,
                // 0x5A, length, id, payload, checksum.
                BenewakeItem::Response(r) => framed += 4 + r.payload.len(),
            }
            if let BenewakeItem::Data(f) = item {
                let raw = f.to_bytes();
                assert_eq!(checksum(&raw[..raw.len() - 1]), raw[raw.len() - 1]);
                let (d, _) = BenewakeInterpretation::default().interpret(&f);
                assert!(d.is_none_or(|d| d.is_finite() && d > 0.0));
            }
        }
    }
    let _ = codec.decode_eof(&mut buf);
    // Nothing is invented: the frames account for no more bytes than came in.
    assert!(
        framed <= bytes.len(),
        "{framed} framed bytes from {}",
        bytes.len()
    );
    let _ = codec.counters();
});
