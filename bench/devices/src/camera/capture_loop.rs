//! The capture thread's loop, apart from any device: stream until stopped; on a failure — an
//! error, a stall, a refused reopen, a panic — report it on the frame channel (the daemon's
//! health event), wait the backoff, reopen. It ends only when stopped or nobody receives, so
//! the thread never dies silently (docs/daemon.md, "Stalls and reopening"). No paper equations.

use super::negotiate::Backoff;
use crate::{CapturedFrame, DeviceError, DeviceErrorKind};
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::{Duration, Instant};
use tokio::sync::mpsc;

/// The channel the capture thread feeds: frames, and the errors the daemon turns into health.
pub type FrameTx = mpsc::Sender<Result<CapturedFrame, DeviceError>>;

/// What one step of an open stream gave.
#[derive(Debug)]
pub enum Step {
    /// A frame.
    Frame(CapturedFrame),
    /// One unusable buffer: reported, the stream goes on.
    Bad(DeviceError),
    /// `stop` was set.
    Stopped,
}

/// An open stream of frames as the loop drives it.
pub trait FrameStream {
    /// The next step; an `Err` ends this stream (the loop reports it and reopens).
    fn step(&mut self, stop: &AtomicBool) -> Result<Step, DeviceError>;
}

fn panic_text(p: &(dyn std::any::Any + Send)) -> String {
    p.downcast_ref::<&str>()
        .map(|s| s.to_string())
        .or_else(|| p.downcast_ref::<String>().cloned())
        .unwrap_or_else(|| "panic".into())
}

/// Sleep `d` unless `stop` is set first (looked at every 20 ms).
pub fn sleep_unless(d: Duration, stop: &AtomicBool) {
    let until = Instant::now() + d;
    while !stop.load(Ordering::SeqCst) {
        let left = until.saturating_duration_since(Instant::now());
        if left.is_zero() {
            return;
        }
        std::thread::sleep(left.min(Duration::from_millis(20)));
    }
}

/// Stream `first` (or what `open` gives) into `tx` until `stop` or `tx` closes. Each failure —
/// `open` or `step` returning an error, or panicking, a stream's drop included — is sent as an
/// error naming `name` and the wait ("reopening in 0.2 s"), then the loop sleeps the backoff
/// (0.2 s doubling to 5 s, back to 0.2 s after a good frame) and opens again.
pub fn run<S: FrameStream>(
    name: &str,
    first: Option<S>,
    mut open: impl FnMut() -> Result<S, DeviceError>,
    tx: &FrameTx,
    stop: &AtomicBool,
) {
    let mut backoff = Backoff::default();
    let mut next = first;
    while !stop.load(Ordering::SeqCst) && !tx.is_closed() {
        let r = std::panic::catch_unwind(std::panic::AssertUnwindSafe(
            || -> Result<(), DeviceError> {
                let mut s = match next.take() {
                    Some(s) => s,
                    None => open()?,
                };
                loop {
                    let item = match s.step(stop)? {
                        Step::Stopped => return Ok(()),
                        Step::Frame(f) => {
                            backoff.good_frame();
                            Ok(f)
                        }
                        Step::Bad(e) => Err(e),
                    };
                    if tx.blocking_send(item).is_err() {
                        return Ok(());
                    }
                }
            },
        ))
        .unwrap_or_else(|p| {
            Err(DeviceError::new(
                name,
                DeviceErrorKind::Io,
                format!("capture panicked: {}", panic_text(&*p)),
            ))
        });
        match r {
            Ok(()) => return,
            Err(_) if stop.load(Ordering::SeqCst) => return,
            Err(e) => {
                let wait = backoff.failed();
                let e = DeviceError::new(
                    e.device(),
                    e.kind(),
                    format!("{}; reopening in {:.1} s", e.detail(), wait.as_secs_f64()),
                );
                tracing::warn!("{e}");
                if tx.blocking_send(Err(e)).is_err() {
                    return;
                }
                sleep_unless(wait, stop);
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crhf_estimator::image::{Image, PixelFormat};
    use std::collections::VecDeque;
    use std::sync::{Arc, Mutex};

    /// What a scripted stream does at each step.
    #[derive(Clone, Debug)]
    enum Do {
        Frame,
        Bad,
        Fail(DeviceErrorKind),
        Panic,
        /// Block until stopped (a stall the stream itself never reports).
        Hang,
    }

    struct Scripted(VecDeque<Do>, u32);

    impl FrameStream for Scripted {
        fn step(&mut self, stop: &AtomicBool) -> Result<Step, DeviceError> {
            let what = self.0.pop_front().unwrap_or(Do::Hang);
            match what {
                Do::Frame => {
                    self.1 += 1;
                    Ok(Step::Frame(CapturedFrame {
                        t_s: self.1 as f64,
                        image: Image {
                            width: 1,
                            height: 1,
                            format: PixelFormat::Gray8,
                            data: vec![0],
                        },
                    }))
                }
                Do::Bad => Ok(Step::Bad(DeviceError::new(
                    "cam",
                    DeviceErrorKind::Protocol,
                    "bad buffer",
                ))),
                Do::Fail(k) => Err(DeviceError::new("cam", k, "failed")),
                Do::Panic => panic!("driver went mad"),
                Do::Hang => {
                    while !stop.load(Ordering::SeqCst) {
                        std::thread::sleep(Duration::from_millis(5));
                    }
                    Ok(Step::Stopped)
                }
            }
        }
    }

    /// Run the loop on a thread over `opens` (each open's script; `None` = open fails with
    /// `Unsupported`, as a refused renegotiation), collect `n` items, stop, join.
    fn drive(
        first: Vec<Do>,
        opens: Vec<Option<Vec<Do>>>,
        n: usize,
    ) -> (Vec<Result<f64, String>>, Duration) {
        let (tx, mut rx) = mpsc::channel(2);
        let stop = Arc::new(AtomicBool::new(false));
        let opens = Arc::new(Mutex::new(VecDeque::from(opens)));
        let (s2, o2) = (stop.clone(), opens.clone());
        let t = std::thread::spawn(move || {
            run(
                "cam",
                Some(Scripted(first.into(), 0)),
                || match o2.lock().unwrap().pop_front() {
                    Some(Some(script)) => Ok(Scripted(script.into(), 100)),
                    Some(None) => Err(DeviceError::new(
                        "cam",
                        DeviceErrorKind::Unsupported,
                        "the driver gave MJPG",
                    )),
                    None => Ok(Scripted(VecDeque::new(), 200)),
                },
                &tx,
                &s2,
            )
        });
        let mut got = Vec::new();
        while got.len() < n {
            match rx.blocking_recv() {
                Some(Ok(f)) => got.push(Ok(f.t_s)),
                Some(Err(e)) => got.push(Err(e.to_string())),
                None => break,
            }
        }
        let t0 = Instant::now();
        stop.store(true, Ordering::SeqCst);
        drop(rx);
        t.join().expect("the capture loop itself never panics");
        (got, t0.elapsed())
    }

    #[test]
    fn failures_are_reported_and_reopened_with_a_backoff_a_good_frame_resets() {
        use DeviceErrorKind::*;
        let (got, stopped_in) = drive(
            vec![Do::Frame, Do::Fail(Timeout)],
            vec![
                Some(vec![Do::Fail(Disconnected)]), // reopened, fails at once: 0.4 s
                Some(vec![Do::Frame, Do::Fail(Io)]), // a good frame: back to 0.2 s
                Some(vec![Do::Frame]),
            ],
            6,
        );
        let want = [
            Ok(1.0),
            Err("cam: timeout: failed; reopening in 0.2 s".to_string()),
            Err("cam: disconnected: failed; reopening in 0.4 s".to_string()),
            Ok(101.0),
            Err("cam: I/O error: failed; reopening in 0.2 s".to_string()),
            Ok(101.0),
        ];
        assert_eq!(got, want);
        // The last stream hangs with no frame: the stop flag still ends the loop at once.
        assert!(stopped_in < Duration::from_millis(500), "{stopped_in:?}");
    }

    #[test]
    fn a_panic_and_a_refused_reopen_do_not_end_capture() {
        let (got, _) = drive(
            vec![Do::Frame, Do::Bad, Do::Panic],
            vec![None, Some(vec![Do::Frame])],
            5,
        );
        assert_eq!(got[0], Ok(1.0));
        assert_eq!(got[1], Err("cam: protocol error: bad buffer".into()));
        let p = got[2].as_ref().unwrap_err();
        assert!(
            p.contains("capture panicked: driver went mad; reopening in 0.2 s"),
            "{p}"
        );
        // A format the pipeline cannot use on reopen (a format change mid-run): reported, retried.
        assert_eq!(
            got[3],
            Err("cam: unsupported: the driver gave MJPG; reopening in 0.4 s".into())
        );
        assert_eq!(got[4], Ok(101.0));
    }

    #[test]
    fn stop_during_the_backoff_ends_the_loop_without_waiting_it_out() {
        use DeviceErrorKind::*;
        // Four failures in a row: the loop is in a 1.6 s wait when stopped.
        let (got, stopped_in) = drive(
            vec![Do::Fail(Timeout)],
            vec![
                Some(vec![Do::Fail(Timeout)]),
                Some(vec![Do::Fail(Timeout)]),
                Some(vec![Do::Fail(Timeout)]),
            ],
            4,
        );
        let last = got[3].as_ref().unwrap_err();
        assert!(last.ends_with("reopening in 1.6 s"), "{last}");
        assert!(stopped_in < Duration::from_millis(500), "{stopped_in:?}");
    }
}
