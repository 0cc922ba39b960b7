//! The recorder thread: writes the docs/run-directory.md run directory as the daemon runs (frames, optionally
//! decimated or off; ranges; FK truth; poses; the MAVLink out log), append-only, flushed to the
//! OS at a bounded interval and on close, so a killed daemon loses at most that interval.
//!
//! `run.mcap` is written at close, from the closed run directory (`crhf_runs::mcap_export`), not
//! streamed: the CSV files and PNGs are the recording and are on disk first, so a crash loses no
//! row of them (only the MCAP, which `crhf export RUN` rebuilds), and a recorded MCAP is the same
//! file `crhf export` writes.

use crate::health::HealthEvent;
use crhf_estimator::{Image, Pose};
use crhf_runs::rundir::{
    CsvAppender, PoseRow, PosesWriter, RangeRow, RunDirError, RunDirWriter, RunToml,
};
use std::path::{Path, PathBuf};
use std::sync::mpsc;
use std::thread::JoinHandle;
use std::time::{Duration, Instant};

/// Default bound on how long a record may sit in a buffer before it reaches the OS (s).
pub const DEFAULT_FLUSH_INTERVAL_S: f64 = 0.5;

/// One thing to record.
pub enum Record {
    /// A range reading exactly as the aligner received it.
    Range(RangeRow),
    /// An estimated frame: its image (saved when the decimation says so) and its poses.
    Frame {
        /// Frame number.
        frame: u64,
        /// Capture time (s).
        t_s: f64,
        /// The image.
        image: Box<Image>,
        /// poses.csv rows (one per method).
        poses: Vec<PoseRow>,
    },
    /// Platform truth (FK of the measured legs) in the camera frame.
    Truth(f64, Pose),
    /// One line of mavlink.csv (already formatted).
    Mavlink(String),
    /// One Stewart feedback (platform.csv, `/platform`).
    Platform(crhf_runs::mcap_export::platform_csv::PlatformRow),
    /// A health event as it happens (the live view's `/log`; the recording writes events.csv
    /// at close).
    Health(HealthEvent),
}

/// Header of mavlink.csv: what went on the wire per frame.
pub const MAVLINK_HEADER: &str =
    "t_capture_s,t_sent_s,frame,degradation,x_m,y_m,z_m,qw,qx,qy,qz,range_m";

/// Which frames' images are saved.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum FrameRecording {
    /// Every frame estimated (the recording replays bit for bit).
    All,
    /// Every n-th frame (frames.csv lists only the saved ones).
    Every(u64),
    /// No images: frames.csv, frames/ empty.
    Off,
}

/// What the recorder wrote.
#[derive(Debug, Clone, Default)]
pub struct RecordSummary {
    /// Directory.
    pub dir: PathBuf,
    /// Frames saved.
    pub frames: u64,
    /// Range rows.
    pub ranges: u64,
    /// Truth rows.
    pub truth: u64,
    /// Pose rows.
    pub poses: u64,
    /// MAVLink rows.
    pub mavlink: u64,
    /// platform.csv rows.
    pub platform: u64,
    /// `run.mcap`, when it was written.
    pub mcap: Option<PathBuf>,
}

/// A running recorder.
pub struct Recorder {
    tx: Option<mpsc::Sender<Record>>,
    thread: Option<JoinHandle<Result<RecordSummary, RunDirError>>>,
}

fn write_loop(
    rx: mpsc::Receiver<Record>,
    mut w: RunDirWriter,
    mut poses: PosesWriter,
    mut mav: CsvAppender,
    frames: FrameRecording,
    dir: PathBuf,
    flush_every: Duration,
) -> Result<RecordSummary, RunDirError> {
    let mut s = RecordSummary {
        dir,
        ..Default::default()
    };
    let mut estimated = 0u64;
    // platform.csv, created with the first feedback (a run without a platform has none).
    let mut plat: Option<CsvAppender> = None;
    // Time of the oldest record not yet flushed to the OS (None: all flushed).
    let mut dirty_since: Option<Instant> = None;
    loop {
        let wait = dirty_since.map_or(Duration::from_secs(3600), |t| {
            flush_every.saturating_sub(t.elapsed())
        });
        let r = match rx.recv_timeout(wait) {
            Ok(r) => Some(r),
            Err(mpsc::RecvTimeoutError::Timeout) => None,
            Err(mpsc::RecvTimeoutError::Disconnected) => break,
        };
        if let Some(r) = r {
            dirty_since.get_or_insert_with(Instant::now);
            write_record(
                r,
                &mut w,
                &mut poses,
                &mut mav,
                &mut plat,
                frames,
                &mut estimated,
                &mut s,
            )?;
        }
        if dirty_since.is_some_and(|t| t.elapsed() >= flush_every) {
            // Bounded loss if the process dies: nothing waits in a buffer longer than this.
            // (To the OS, not to the disk: a killed process loses nothing flushed; a power
            // cut can lose what the kernel had not written back.)
            w.flush()?;
            poses.flush()?;
            mav.flush()?;
            if let Some(p) = plat.as_mut() {
                p.flush()?;
            }
            dirty_since = None;
        }
    }
    w.flush()?;
    poses.flush()?;
    mav.flush()?;
    if let Some(p) = plat.as_mut() {
        p.flush()?;
    }
    Ok(s)
}

// The recorder's writers are separate borrows of one loop's state; a struct would only rename them.
#[allow(clippy::too_many_arguments)]
fn write_record(
    r: Record,
    w: &mut RunDirWriter,
    poses: &mut PosesWriter,
    mav: &mut CsvAppender,
    plat: &mut Option<CsvAppender>,
    frames: FrameRecording,
    estimated: &mut u64,
    s: &mut RecordSummary,
) -> Result<(), RunDirError> {
    {
        match r {
            Record::Range(row) => {
                w.range(&row)?;
                s.ranges += 1;
            }
            Record::Frame {
                frame,
                t_s,
                image,
                poses: rows,
            } => {
                let save = match frames {
                    FrameRecording::All => true,
                    FrameRecording::Every(n) => estimated.is_multiple_of(n.max(1)),
                    FrameRecording::Off => false,
                };
                *estimated += 1;
                if save {
                    w.frame(frame, t_s, &image)?;
                    s.frames += 1;
                }
                for p in &rows {
                    poses.row(p)?;
                    s.poses += 1;
                }
            }
            Record::Truth(t, p) => {
                w.truth(t, &p)?;
                s.truth += 1;
            }
            Record::Mavlink(l) => {
                mav.line(&l)?;
                s.mavlink += 1;
            }
            Record::Platform(row) => {
                if plat.is_none() {
                    *plat = Some(CsvAppender::create(
                        &s.dir.join("platform.csv"),
                        crhf_runs::mcap_export::PLATFORM_HEADER,
                    )?);
                }
                if let Some(p) = plat.as_mut() {
                    p.line(&row.line())?;
                    s.platform += 1;
                }
            }
            // events.csv is written at close, from the health log.
            Record::Health(_) => {}
        }
    }
    Ok(())
}

/// events.csv (`t_s,source,kind,detail`, docs/run-directory.md): the health events of the run.
fn write_events(dir: &Path, events: &[HealthEvent]) -> Result<(), RunDirError> {
    let mut w = CsvAppender::create(
        &dir.join("events.csv"),
        crhf_runs::mcap_export::EVENTS_HEADER,
    )?;
    for e in events {
        // The detail is the last column and may hold commas; newlines would split the row.
        let detail = e.detail.replace(['\n', '\r'], " ");
        w.line(&format!(
            "{:.6},{},{},{detail}",
            e.t_s,
            e.source,
            e.kind.name()
        ))?;
    }
    w.flush()
}

impl Recorder {
    /// Create the run directory (run.toml, CSV headers) and start writing, flushing every
    /// [`DEFAULT_FLUSH_INTERVAL_S`].
    pub fn start(dir: &Path, meta: &RunToml, frames: FrameRecording) -> Result<Self, RunDirError> {
        Self::start_with_flush(
            dir,
            meta,
            frames,
            Duration::from_secs_f64(DEFAULT_FLUSH_INTERVAL_S),
        )
    }

    /// As [`Self::start`], no record waiting longer than `flush_every` before it reaches the OS.
    pub fn start_with_flush(
        dir: &Path,
        meta: &RunToml,
        frames: FrameRecording,
        flush_every: Duration,
    ) -> Result<Self, RunDirError> {
        let mut w = RunDirWriter::create(dir, meta, true, true)?;
        let mut poses = PosesWriter::create(&dir.join("poses.csv"), true)?;
        let mut mav = CsvAppender::create(&dir.join("mavlink.csv"), MAVLINK_HEADER)?;
        // Headers on disk at once: a run killed in its first instants still opens.
        w.flush()?;
        poses.flush()?;
        mav.flush()?;
        let (tx, rx) = mpsc::channel();
        let d = dir.to_path_buf();
        let thread = std::thread::Builder::new()
            .name("recorder".into())
            .spawn(move || write_loop(rx, w, poses, mav, frames, d, flush_every))
            .map_err(|e| RunDirError::file(dir, format!("cannot start the recorder: {e}")))?;
        Ok(Recorder {
            tx: Some(tx),
            thread: Some(thread),
        })
    }

    /// A handle to send records with (cheap to clone).
    pub fn sender(&self) -> Option<mpsc::Sender<Record>> {
        self.tx.clone()
    }

    /// Stop accepting records once every sender is dropped, write what is queued, flush, close;
    /// then write `run.mcap` from the closed directory.
    pub fn finish(self) -> Result<RecordSummary, RunDirError> {
        self.finish_with_health(&[])
    }

    /// As [`Self::finish`], the run's health events written to events.csv first (`/log` in the MCAP).
    pub fn finish_with_health(
        mut self,
        events: &[HealthEvent],
    ) -> Result<RecordSummary, RunDirError> {
        self.tx.take();
        match self.thread.take().map(|h| h.join()) {
            Some(Ok(r)) => r.and_then(|mut s| {
                write_events(&s.dir, events)?;
                s.mcap = crhf_runs::mcap_export::write_beside(&s.dir);
                Ok(s)
            }),
            Some(Err(_)) => Err(RunDirError::file(
                Path::new("."),
                "recorder thread panicked",
            )),
            None => Ok(RecordSummary::default()),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crhf_runs::rundir::{CameraSection, RunKind, RunSection};

    fn meta() -> RunToml {
        RunToml {
            camera: CameraSection::from_model(&crhf_estimator::CameraModel::paper_default()),
            tag: None,
            rig: None,
            run: RunSection {
                kind: RunKind::Flight,
                chessboard: None,
                description: None,
            },
            chessboard: None,
        }
    }

    fn range(t_s: f64) -> Record {
        Record::Range(RangeRow {
            t_s,
            sensor: 1,
            d_m: Some(1.5),
            strength: None,
        })
    }

    fn rows(path: &Path) -> usize {
        std::fs::read_to_string(path).unwrap().lines().count() - 1
    }

    #[test]
    fn records_reach_the_os_within_the_flush_interval_while_the_recorder_runs() {
        let d = tempfile::tempdir().unwrap();
        let dir = d.path().join("run");
        let every = Duration::from_millis(150);
        let rec = Recorder::start_with_flush(&dir, &meta(), FrameRecording::Off, every).unwrap();
        let tx = rec.sender().unwrap();
        tx.send(range(0.1)).unwrap();
        tx.send(Record::Mavlink("0.1,0.12,0,nominal,,,,,,,,".into()))
            .unwrap();
        // Buffered, not yet flushed: a handful of rows fill no BufWriter.
        std::thread::sleep(Duration::from_millis(20));
        assert_eq!(rows(&dir.join("ranges.csv")), 0);
        // Flushed by time alone, no more records, the recorder still open.
        std::thread::sleep(every + Duration::from_millis(150));
        assert_eq!(rows(&dir.join("ranges.csv")), 1);
        assert_eq!(rows(&dir.join("mavlink.csv")), 1);
        // A steady stream is flushed at the interval too, not only at a record count.
        for k in 0..20 {
            tx.send(range(0.2 + 0.01 * k as f64)).unwrap();
            std::thread::sleep(Duration::from_millis(20));
        }
        let on_disk = rows(&dir.join("ranges.csv"));
        assert!(on_disk >= 21 - 10, "{on_disk} rows on disk of 21 sent");
        drop(tx);
        let s = rec.finish().unwrap();
        assert_eq!((s.ranges, s.mavlink), (21, 1));
        assert_eq!(rows(&dir.join("ranges.csv")), 21, "all flushed on close");
    }
}
