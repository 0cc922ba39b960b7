//! Progress for long work: an indicatif bar on stderr when it is a terminal, plain lines
//! ("rendering: 120/400 (30%)", one per tenth, then "done") when it is not (CI, pipes, the journal).

use indicatif::{ProgressBar, ProgressDrawTarget, ProgressStyle};
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::{Arc, Mutex};
use std::time::Instant;

/// Progress of `len` steps: a bar on a terminal, plain lines otherwise. Cheap to clone (shared).
#[derive(Clone)]
pub struct Progress {
    bar: ProgressBar,
    plain: Option<Arc<Plain>>,
}

/// The plain-line state: what is counted, how far, and the next tenth to report.
struct Plain {
    what: Mutex<String>,
    len: u64,
    pos: AtomicU64,
    next_tenth: AtomicU64,
    start: Instant,
    out: Mutex<Box<dyn std::io::Write + Send>>,
}

impl Plain {
    fn advance_to(&self, pos: u64) {
        if self.len == 0 {
            return;
        }
        let tenth = (pos.min(self.len) * 10) / self.len;
        // Report each tenth crossed once, whichever thread crosses it.
        let mut next = self.next_tenth.load(Ordering::Relaxed);
        while next >= 1 && tenth >= next && next < 10 {
            match self.next_tenth.compare_exchange(
                next,
                tenth + 1,
                Ordering::Relaxed,
                Ordering::Relaxed,
            ) {
                Ok(_) => {
                    let what = self.what.lock().map(|w| w.clone()).unwrap_or_default();
                    self.line(&format!(
                        "{what}: {}/{} ({}%)",
                        pos.min(self.len),
                        self.len,
                        tenth * 10
                    ));
                    return;
                }
                Err(now) => next = now,
            }
        }
    }

    fn line(&self, s: &str) {
        if let Ok(mut out) = self.out.lock() {
            let _ = writeln!(out, "{s}");
        }
    }

    fn done(&self) {
        // Once: the first finish wins.
        if self.next_tenth.swap(u64::MAX, Ordering::Relaxed) == u64::MAX || self.len == 0 {
            return;
        }
        let what = self.what.lock().map(|w| w.clone()).unwrap_or_default();
        let n = self.pos.load(Ordering::Relaxed).min(self.len);
        self.line(&format!(
            "{what}: done, {n}/{} in {:.1} s",
            self.len,
            self.start.elapsed().as_secs_f64()
        ));
    }
}

impl Progress {
    /// Advance by `n` steps.
    pub fn inc(&self, n: u64) {
        self.bar.inc(n);
        if let Some(p) = &self.plain {
            let pos = p.pos.fetch_add(n, Ordering::Relaxed) + n;
            p.advance_to(pos);
        }
    }

    /// Set the position to `pos` steps.
    pub fn set_position(&self, pos: u64) {
        self.bar.set_position(pos);
        if let Some(p) = &self.plain {
            p.pos.store(pos, Ordering::Relaxed);
            p.advance_to(pos);
        }
    }

    /// Relabel what is being counted.
    pub fn set_message(&self, what: impl Into<String>) {
        let what = what.into();
        if let Some(p) = &self.plain {
            if let Ok(mut w) = p.what.lock() {
                w.clone_from(&what);
            }
        }
        self.bar.set_message(what);
    }

    /// Run `f` (which prints) with the bar hidden, so its lines do not tear the bar.
    pub fn suspend<R>(&self, f: impl FnOnce() -> R) -> R {
        self.bar.suspend(f)
    }

    /// The work is over: clear the bar (a terminal) or print the closing line (plain).
    pub fn finish_and_clear(&self) {
        self.bar.finish_and_clear();
        if let Some(p) = &self.plain {
            p.done();
        }
    }

    /// Plain-line progress written to `out` (what a non-terminal stderr gets); for tests.
    pub fn plain_to(len: u64, what: &str, out: Box<dyn std::io::Write + Send>) -> Progress {
        Progress {
            bar: ProgressBar::hidden(),
            plain: Some(Arc::new(Plain {
                what: Mutex::new(what.to_string()),
                len,
                pos: AtomicU64::new(0),
                next_tenth: AtomicU64::new(1),
                start: Instant::now(),
                out: Mutex::new(out),
            })),
        }
    }
}

/// Progress of `len` steps labelled `what`: a bar when stderr is a terminal, else plain lines.
pub fn bar(len: u64, what: &str) -> Progress {
    if !std::io::IsTerminal::is_terminal(&std::io::stderr()) {
        return Progress::plain_to(len, what, Box::new(std::io::stderr()));
    }
    let pb = ProgressBar::with_draw_target(Some(len), ProgressDrawTarget::stderr());
    pb.set_style(
        ProgressStyle::with_template("{msg:>18} [{bar:40}] {pos}/{len} {per_sec} eta {eta}")
            .unwrap_or_else(|_| ProgressStyle::default_bar())
            .progress_chars("=> "),
    );
    pb.set_message(what.to_string());
    Progress {
        bar: pb,
        plain: None,
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A writer tests read back.
    #[derive(Clone, Default)]
    struct Sink(Arc<Mutex<Vec<u8>>>);

    impl std::io::Write for Sink {
        fn write(&mut self, b: &[u8]) -> std::io::Result<usize> {
            self.0.lock().unwrap().extend_from_slice(b);
            Ok(b.len())
        }
        fn flush(&mut self) -> std::io::Result<()> {
            Ok(())
        }
    }

    #[test]
    fn plain_progress_prints_each_tenth_once_then_done() {
        let sink = Sink::default();
        let p = Progress::plain_to(40, "rendering", Box::new(sink.clone()));
        for _ in 0..40 {
            p.inc(1);
        }
        p.finish_and_clear();
        p.finish_and_clear();
        let text = String::from_utf8(sink.0.lock().unwrap().clone()).unwrap();
        let lines: Vec<&str> = text.lines().collect();
        assert_eq!(lines.len(), 10, "{text}");
        assert_eq!(lines[0], "rendering: 4/40 (10%)");
        assert_eq!(lines[8], "rendering: 36/40 (90%)");
        assert!(lines[9].starts_with("rendering: done, 40/40 in "), "{text}");
        assert!(!text.contains('\x1b'), "no ANSI in plain lines: {text:?}");
    }

    #[test]
    fn plain_progress_jumping_ahead_reports_where_it_landed() {
        let sink = Sink::default();
        let p = Progress::plain_to(7, "export", Box::new(sink.clone()));
        p.set_position(5);
        p.set_message("exporting");
        p.inc(2);
        p.finish_and_clear();
        let text = String::from_utf8(sink.0.lock().unwrap().clone()).unwrap();
        let lines: Vec<&str> = text.lines().collect();
        assert_eq!(lines[0], "export: 5/7 (70%)", "{text}");
        assert_eq!(lines[1], "exporting: 7/7 (100%)", "{text}");
        assert!(lines[2].starts_with("exporting: done, 7/7"), "{text}");
    }
}
