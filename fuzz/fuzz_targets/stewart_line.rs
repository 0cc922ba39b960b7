//! Stewart controller lines (`$…*HH\r\n`, docs/stewart-protocol.md), both directions: the host's decoder of
//! controller output and the controller-side decoder of host commands. No panic on any bytes;
//! every `$LEGS` a decoder accepts carries six finite lengths.
#![no_main]

use bytes::BytesMut;
use crhf_devices::stewart_proto::{
    ControllerCodec, ControllerMessage, Decoded, HostCodec, HostCommand,
};
use libfuzzer_sys::fuzz_target;
use tokio_util::codec::Decoder;

fuzz_target!(|data: &[u8]| {
    let (split, bytes) = match data.split_first() {
        Some((s, rest)) => (*s as usize % 32 + 1, rest),
        None => return,
    };
    let mut host = HostCodec::new();
    let mut ctl = ControllerCodec::new();
    let (mut hb, mut cb) = (BytesMut::new(), BytesMut::new());
    for chunk in bytes.chunks(split) {
        hb.extend_from_slice(chunk);
        cb.extend_from_slice(chunk);
        while let Ok(Some(d)) = host.decode(&mut hb) {
            if let Decoded::Message(ControllerMessage::Feedback { legs_mm, .. }) = d {
                assert!(legs_mm.iter().all(|l| l.is_finite()));
            }
        }
        while let Ok(Some(d)) = ctl.decode(&mut cb) {
            if let Decoded::Message(HostCommand::Legs { legs_mm, .. }) = d {
                assert!(legs_mm.iter().all(|l| l.is_finite()));
            }
        }
    }
    let _ = host.decode_eof(&mut hb);
    let _ = ctl.decode_eof(&mut cb);
    let _ = (host.counters(), ctl.counters());
});
