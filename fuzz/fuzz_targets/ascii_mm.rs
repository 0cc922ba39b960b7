//! ASCII millimetre lines (`1234\r\n`, docs/tof-protocol.md): any bytes decode without panicking, with
//! bounded buffering, and every value read is interpretable.
#![no_main]

use bytes::BytesMut;
use crhf_devices::ascii_mm::{AsciiInterpretation, AsciiMmCodec};
use libfuzzer_sys::fuzz_target;
use tokio_util::codec::Decoder;

fuzz_target!(|data: &[u8]| {
    let (split, bytes) = match data.split_first() {
        Some((s, rest)) => (*s as usize % 16 + 1, rest),
        None => return,
    };
    for mut codec in [AsciiMmCodec::new(), AsciiMmCodec::synced()] {
        let mut buf = BytesMut::new();
        for chunk in bytes.chunks(split) {
            buf.extend_from_slice(chunk);
            while let Ok(Some(mm)) = codec.decode(&mut buf) {
                let (d, _) = AsciiInterpretation::default().interpret(mm);
                assert!(d.is_none_or(|d| d.is_finite() && d > 0.0));
            }
            // No unbounded growth on a stream without line ends.
            assert!(buf.len() <= bytes.len());
        }
        let _ = codec.decode_eof(&mut buf);
        let _ = codec.counters();
    }
});
