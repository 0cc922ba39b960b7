//! A latest-value channel: the producer overwrites, the consumer takes the newest, and every value
//! overwritten before it was taken is counted as dropped (a slow estimator drops frames, never queues).

use std::sync::{Condvar, Mutex};

struct State<T> {
    slot: Option<T>,
    closed: bool,
    put: u64,
    dropped: u64,
}

/// One slot shared by a producer and a consumer thread.
pub struct Latest<T> {
    state: Mutex<State<T>>,
    cv: Condvar,
}

impl<T> Default for Latest<T> {
    fn default() -> Self {
        Self::new()
    }
}

impl<T> Latest<T> {
    /// An empty, open channel.
    pub fn new() -> Self {
        Latest {
            state: Mutex::new(State {
                slot: None,
                closed: false,
                put: 0,
                dropped: 0,
            }),
            cv: Condvar::new(),
        }
    }

    fn lock(&self) -> std::sync::MutexGuard<'_, State<T>> {
        self.state.lock().unwrap_or_else(|p| p.into_inner())
    }

    /// Offer a value; returns true when it replaced one the consumer never saw (a drop).
    pub fn put(&self, v: T) -> bool {
        let mut s = self.lock();
        s.put += 1;
        let dropped = s.slot.replace(v).is_some();
        if dropped {
            s.dropped += 1;
        }
        drop(s);
        self.cv.notify_one();
        dropped
    }

    /// Take the newest value, blocking until there is one; `None` once closed and empty.
    pub fn take(&self) -> Option<T> {
        let mut s = self.lock();
        loop {
            if let Some(v) = s.slot.take() {
                return Some(v);
            }
            if s.closed {
                return None;
            }
            s = self.cv.wait(s).unwrap_or_else(|p| p.into_inner());
        }
    }

    /// Take the newest value if there is one, without blocking.
    pub fn try_take(&self) -> Option<T> {
        self.lock().slot.take()
    }

    /// Close: `take` returns what is left, then `None`.
    pub fn close(&self) {
        self.lock().closed = true;
        self.cv.notify_all();
    }

    /// (values offered, values overwritten unseen).
    pub fn counts(&self) -> (u64, u64) {
        let s = self.lock();
        (s.put, s.dropped)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn keeps_the_newest_and_counts_what_it_overwrote() {
        let l = Latest::new();
        assert!(!l.put(1));
        assert!(l.put(2));
        assert!(l.put(3));
        assert_eq!(l.take(), Some(3));
        assert_eq!(l.try_take(), None);
        assert!(!l.put(4));
        l.close();
        assert_eq!(l.take(), Some(4));
        assert_eq!(l.take(), None);
        assert_eq!(l.counts(), (4, 2));
    }

    #[test]
    fn a_blocked_consumer_wakes_on_put_and_on_close() {
        let l = std::sync::Arc::new(Latest::new());
        let c = l.clone();
        let h = std::thread::spawn(move || {
            let mut got = Vec::new();
            while let Some(v) = c.take() {
                got.push(v);
            }
            got
        });
        l.put(7u32);
        l.close();
        let got = h.join().unwrap();
        // Either the consumer saw 7, or it was still there at close: never lost silently.
        assert_eq!(got, vec![7]);
    }
}
