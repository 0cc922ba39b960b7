//! MAVLink telemetry log (`.tlog`), the layout pymavlink's `mavlogfile`, MAVExplorer, MAVProxy and
//! Mission Planner read and write: for every frame, 8 bytes of big-endian microseconds since the
//! Unix epoch, then the raw frame as it went over the wire (docs/mavlink.md, "Telemetry log").
//! No paper equations.

use std::fs::File;
use std::io::{self, BufWriter, Write};
use std::path::{Path, PathBuf};
use std::sync::Mutex;
use std::time::{SystemTime, UNIX_EPOCH};

/// Appends frames to a `.tlog`, each stamped with the wall clock when it is written; stamps never
/// go backwards (a wall-clock step back repeats the last stamp). Flushed after every frame, so a
/// run that ends abruptly keeps what it logged.
pub struct TlogWriter {
    path: PathBuf,
    inner: Mutex<Inner>,
}

struct Inner {
    out: BufWriter<File>,
    last_us: u64,
    frames: u64,
    errors: u64,
}

impl TlogWriter {
    /// Create (truncate) the file at `path`.
    pub fn create(path: &Path) -> io::Result<Self> {
        let out = BufWriter::new(File::create(path)?);
        Ok(TlogWriter {
            path: path.to_path_buf(),
            inner: Mutex::new(Inner {
                out,
                last_us: 0,
                frames: 0,
                errors: 0,
            }),
        })
    }

    /// The file written.
    pub fn path(&self) -> &Path {
        &self.path
    }

    /// Log one frame now.
    pub fn record(&self, frame: &[u8]) {
        let now_us = SystemTime::now()
            .duration_since(UNIX_EPOCH)
            .map_or(0, |d| d.as_micros() as u64);
        self.record_at(now_us, frame);
    }

    /// Log one frame stamped `t_us` (µs since the Unix epoch; raised to the last stamp if below).
    pub fn record_at(&self, t_us: u64, frame: &[u8]) {
        if frame.is_empty() {
            return;
        }
        let mut g = self.inner.lock().unwrap_or_else(|e| e.into_inner());
        let t = t_us.max(g.last_us);
        g.last_us = t;
        let written = g
            .out
            .write_all(&t.to_be_bytes())
            .and_then(|_| g.out.write_all(frame))
            .and_then(|_| g.out.flush());
        match written {
            Ok(()) => g.frames += 1,
            Err(e) => {
                g.errors += 1;
                if g.errors == 1 {
                    tracing::warn!(file = %self.path.display(), "cannot write the MAVLink tlog: {e}");
                }
            }
        }
    }

    /// Frames logged so far.
    pub fn frames(&self) -> u64 {
        self.inner.lock().unwrap_or_else(|e| e.into_inner()).frames
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::dialect::{MavMessage, HEARTBEAT_DATA};
    use mavlink::{MavHeader, MavlinkVersion};

    #[test]
    fn records_are_big_endian_microseconds_then_the_frame_and_never_go_back() {
        let dir = std::env::temp_dir().join(format!("crhf-tlog-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let path = dir.join("t.tlog");
        let w = TlogWriter::create(&path).unwrap();
        let mut frame = Vec::new();
        mavlink::write_versioned_msg(
            &mut frame,
            MavlinkVersion::V2,
            MavHeader::default(),
            &MavMessage::HEARTBEAT(HEARTBEAT_DATA::default()),
        )
        .unwrap();
        w.record_at(0x0102_0304_0506_0708, &frame);
        w.record_at(5, &frame); // a step back: stamped as the last one
        w.record_at(0x0102_0304_0506_0709, &[]); // nothing to log
        assert_eq!(w.frames(), 2);
        let bytes = std::fs::read(&path).unwrap();
        let n = frame.len();
        assert_eq!(bytes.len(), 2 * (8 + n));
        assert_eq!(&bytes[..8], &[1, 2, 3, 4, 5, 6, 7, 8]);
        assert_eq!(&bytes[8..8 + n], &frame[..]);
        assert_eq!(&bytes[8 + n..16 + n], &[1, 2, 3, 4, 5, 6, 7, 8]);
        // Wall-clock stamps are near now.
        let w = TlogWriter::create(&path).unwrap();
        w.record(&frame);
        let bytes = std::fs::read(&path).unwrap();
        assert_eq!(bytes.len(), 8 + n);
        let t = u64::from_be_bytes(bytes[..8].try_into().unwrap());
        let now = SystemTime::now()
            .duration_since(UNIX_EPOCH)
            .unwrap()
            .as_micros() as u64;
        assert!(t <= now && now - t < 5_000_000, "{t} vs {now}");
        let _ = std::fs::remove_dir_all(&dir);
    }
}
