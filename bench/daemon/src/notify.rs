//! systemd's notify protocol for `crhf run` under `Type=notify` (docs/deploy.md): `READY=1` once
//! the devices are open, `WATCHDOG=1` only while the daemon's own health says it is alive — the
//! camera watch beats [`daemon_liveness`] every tick it sees frames (or is still starting), and
//! marks it stalled while the camera is — and `STOPPING=1` at the end. A datagram to
//! `$NOTIFY_SOCKET` (a path, or `@name` for an abstract socket) is the whole protocol
//! (sd_notify(3)); without the variable nothing is sent. No paper equations.

use std::io;
use std::os::unix::net::UnixDatagram;
use std::path::PathBuf;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Mutex, OnceLock};
use std::time::{Duration, Instant};

/// Where `$NOTIFY_SOCKET` points.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum NotifyAddr {
    /// A socket file.
    Path(PathBuf),
    /// A Linux abstract socket (`@name`).
    Abstract(Vec<u8>),
}

/// Parse `$NOTIFY_SOCKET`: an absolute path, or `@` and an abstract name; anything else is ignored.
pub fn parse_notify_socket(v: &str) -> Option<NotifyAddr> {
    if let Some(name) = v.strip_prefix('@') {
        (!name.is_empty()).then(|| NotifyAddr::Abstract(name.as_bytes().to_vec()))
    } else if v.starts_with('/') {
        Some(NotifyAddr::Path(PathBuf::from(v)))
    } else {
        None
    }
}

/// The watchdog interval from `$WATCHDOG_USEC`, when it is set, positive and (with
/// `$WATCHDOG_PID`) meant for process `pid`.
pub fn parse_watchdog(usec: Option<&str>, wd_pid: Option<&str>, pid: u32) -> Option<Duration> {
    let us: u64 = usec?.trim().parse().ok().filter(|u| *u > 0)?;
    if let Some(p) = wd_pid {
        if p.trim().parse::<u32>().ok()? != pid {
            return None;
        }
    }
    Some(Duration::from_micros(us))
}

/// A connection to the service manager's notify socket.
#[derive(Debug)]
pub struct Notifier {
    sock: UnixDatagram,
    addr: NotifyAddr,
}

impl Notifier {
    /// A notifier for `addr`.
    pub fn new(addr: NotifyAddr) -> io::Result<Self> {
        Ok(Notifier {
            sock: UnixDatagram::unbound()?,
            addr,
        })
    }

    /// The notifier `$NOTIFY_SOCKET` names, if any.
    pub fn from_env() -> Option<io::Result<Self>> {
        let v = std::env::var("NOTIFY_SOCKET").ok()?;
        parse_notify_socket(&v).map(Notifier::new)
    }

    /// Send one state message (`READY=1`, `WATCHDOG=1`, `STATUS=…`; newline-separated lines).
    pub fn send(&self, state: &str) -> io::Result<()> {
        match &self.addr {
            NotifyAddr::Path(p) => self.sock.send_to(state.as_bytes(), p).map(|_| ()),
            NotifyAddr::Abstract(name) => {
                use std::os::linux::net::SocketAddrExt;
                let a = std::os::unix::net::SocketAddr::from_abstract_name(name)?;
                self.sock.send_to_addr(state.as_bytes(), &a).map(|_| ())
            }
        }
    }
}

/// The daemon's liveness as its health sees it: beats while it works, a reason while stalled.
#[derive(Debug, Default)]
pub struct Liveness {
    state: Mutex<(Option<Instant>, Option<String>)>,
}

impl Liveness {
    /// The daemon works now (frames arrive, or it is still starting).
    pub fn beat(&self) {
        let mut s = self.state.lock().unwrap_or_else(|p| p.into_inner());
        *s = (Some(Instant::now()), None);
    }

    /// The daemon is stalled, and why (no beats count until the next [`Liveness::beat`]).
    pub fn stall(&self, why: &str) {
        let mut s = self.state.lock().unwrap_or_else(|p| p.into_inner());
        s.1 = Some(why.to_string());
    }

    /// `Ok` when the last beat is younger than `within` and no stall came after it; else why not.
    pub fn alive(&self, within: Duration) -> Result<(), String> {
        let s = self.state.lock().unwrap_or_else(|p| p.into_inner());
        match &*s {
            (_, Some(why)) => Err(why.clone()),
            (Some(t), None) if t.elapsed() <= within => Ok(()),
            (Some(t), None) => Err(format!(
                "no health beat for {:.1} s",
                t.elapsed().as_secs_f64()
            )),
            (None, None) => Err("no health beat yet".into()),
        }
    }
}

/// The liveness the running daemon's camera watch keeps (one daemon a process).
pub fn daemon_liveness() -> &'static Liveness {
    static L: OnceLock<Liveness> = OnceLock::new();
    L.get_or_init(Liveness::default)
}

/// The notify session of one run: `READY=1` at start, a watchdog thread, `STOPPING=1` on drop.
pub struct NotifySession {
    notifier: Arc<Notifier>,
    stop: Arc<AtomicBool>,
    thread: Option<std::thread::JoinHandle<()>>,
}

impl NotifySession {
    /// Send `READY=1` (with `status`) and, with a watchdog interval, ping `WATCHDOG=1` every half
    /// interval while `liveness` is alive within that half; while it is not, send the reason as
    /// `STATUS=` once and no ping, so the service manager restarts a stalled daemon.
    pub fn start(
        notifier: Notifier,
        watchdog: Option<Duration>,
        liveness: &'static Liveness,
        status: &str,
    ) -> Self {
        let notifier = Arc::new(notifier);
        if let Err(e) = notifier.send(&format!("READY=1\nSTATUS={status}")) {
            tracing::warn!("sd_notify READY=1: {e}");
        }
        let stop = Arc::new(AtomicBool::new(false));
        let thread = watchdog.map(|wd| {
            let (n, s) = (notifier.clone(), stop.clone());
            std::thread::spawn(move || watchdog_loop(&n, wd / 2, liveness, &s))
        });
        NotifySession {
            notifier,
            stop,
            thread,
        }
    }

    /// Start from `$NOTIFY_SOCKET` / `$WATCHDOG_USEC` with the daemon's liveness; `None` when not
    /// run by a service manager.
    pub fn from_env(status: &str) -> Option<Self> {
        let n = match Notifier::from_env()? {
            Ok(n) => n,
            Err(e) => {
                tracing::warn!("NOTIFY_SOCKET: {e}");
                return None;
            }
        };
        let wd = parse_watchdog(
            std::env::var("WATCHDOG_USEC").ok().as_deref(),
            std::env::var("WATCHDOG_PID").ok().as_deref(),
            std::process::id(),
        );
        daemon_liveness().beat();
        Some(Self::start(n, wd, daemon_liveness(), status))
    }
}

fn watchdog_loop(n: &Notifier, every: Duration, liveness: &Liveness, stop: &AtomicBool) {
    let mut told: Option<String> = None;
    while !stop.load(Ordering::SeqCst) {
        match liveness.alive(every) {
            Ok(()) => {
                let msg = if told.take().is_some() {
                    "WATCHDOG=1\nSTATUS=running"
                } else {
                    "WATCHDOG=1"
                };
                if let Err(e) = n.send(msg) {
                    tracing::debug!("sd_notify WATCHDOG=1: {e}");
                }
            }
            Err(why) => {
                if told.as_deref() != Some(why.as_str()) {
                    tracing::warn!("watchdog not pinged: {why}");
                    let _ = n.send(&format!("STATUS=stalled: {why}"));
                    told = Some(why);
                }
            }
        }
        let until = Instant::now() + every;
        while !stop.load(Ordering::SeqCst) && Instant::now() < until {
            std::thread::sleep(Duration::from_millis(10).min(every));
        }
    }
}

impl Drop for NotifySession {
    fn drop(&mut self) {
        self.stop.store(true, Ordering::SeqCst);
        if let Some(t) = self.thread.take() {
            let _ = t.join();
        }
        let _ = self.notifier.send("STOPPING=1");
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn env_values_parse_as_sd_notify_defines_them() {
        assert_eq!(
            parse_notify_socket("/run/systemd/notify"),
            Some(NotifyAddr::Path("/run/systemd/notify".into()))
        );
        assert_eq!(
            parse_notify_socket("@/org/x"),
            Some(NotifyAddr::Abstract(b"/org/x".to_vec()))
        );
        assert_eq!(parse_notify_socket("relative"), None);
        assert_eq!(parse_notify_socket("@"), None);
        assert_eq!(
            parse_watchdog(Some("10000000"), None, 7),
            Some(Duration::from_secs(10))
        );
        assert_eq!(
            parse_watchdog(Some("500000"), Some("7"), 7),
            Some(Duration::from_millis(500))
        );
        assert_eq!(parse_watchdog(Some("500000"), Some("8"), 7), None);
        assert_eq!(parse_watchdog(Some("0"), None, 7), None);
        assert_eq!(parse_watchdog(Some("x"), None, 7), None);
        assert_eq!(parse_watchdog(None, None, 7), None);
    }

    #[test]
    fn liveness_is_alive_only_between_recent_beats_and_a_stall() {
        let l = Liveness::default();
        assert!(l.alive(Duration::from_secs(1)).is_err());
        l.beat();
        assert_eq!(l.alive(Duration::from_secs(1)), Ok(()));
        l.stall("camera: no frame for 250 ms");
        assert_eq!(
            l.alive(Duration::from_secs(1)),
            Err("camera: no frame for 250 ms".into())
        );
        l.beat();
        assert_eq!(l.alive(Duration::from_secs(1)), Ok(()));
        std::thread::sleep(Duration::from_millis(30));
        assert!(l.alive(Duration::from_millis(10)).is_err());
    }

    /// Receive datagrams for `d`.
    fn drain(sock: &UnixDatagram, d: Duration) -> Vec<String> {
        let until = Instant::now() + d;
        let mut got = Vec::new();
        let mut buf = [0u8; 512];
        while Instant::now() < until {
            if let Ok(n) = sock.recv(&mut buf) {
                got.push(String::from_utf8_lossy(&buf[..n]).into_owned());
            }
        }
        got
    }

    #[test]
    fn ready_then_watchdog_while_healthy_none_while_stalled_then_stopping() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("notify");
        let sock = UnixDatagram::bind(&path).unwrap();
        sock.set_read_timeout(Some(Duration::from_millis(20)))
            .unwrap();
        // A liveness of this test's own (the daemon's global one is for the daemon).
        let live: &'static Liveness = Box::leak(Box::default());
        let beating = Arc::new(AtomicBool::new(true));
        let b2 = beating.clone();
        let beater = std::thread::spawn(move || {
            for _ in 0..400 {
                if b2.load(Ordering::SeqCst) {
                    live.beat();
                }
                std::thread::sleep(Duration::from_millis(5));
            }
        });
        live.beat();
        let n = Notifier::new(NotifyAddr::Path(path.clone())).unwrap();
        let session = NotifySession::start(n, Some(Duration::from_millis(100)), live, "up");
        let first = drain(&sock, Duration::from_millis(300));
        assert_eq!(
            first.first().map(String::as_str),
            Some("READY=1\nSTATUS=up")
        );
        let pings = first.iter().filter(|m| m.starts_with("WATCHDOG=1")).count();
        // Every 50 ms for 300 ms: about 6 (a loaded machine may lose one or two).
        assert!((3..=8).contains(&pings), "{first:?}");

        // Health says stalled: the pings stop and the reason is the status.
        beating.store(false, Ordering::SeqCst);
        std::thread::sleep(Duration::from_millis(20));
        live.stall("camera: no frame for 250 ms");
        let _ = drain(&sock, Duration::from_millis(60)); // a ping already under way
        let stalled = drain(&sock, Duration::from_millis(300));
        assert!(
            !stalled.iter().any(|m| m.contains("WATCHDOG=1")),
            "{stalled:?}"
        );

        // Healthy again: the pings come back.
        beating.store(true, Ordering::SeqCst);
        let back = drain(&sock, Duration::from_millis(300));
        assert!(back.iter().any(|m| m.contains("WATCHDOG=1")), "{back:?}");
        drop(session);
        let end = drain(&sock, Duration::from_millis(100));
        assert_eq!(
            end.last().map(String::as_str),
            Some("STOPPING=1"),
            "{end:?}"
        );
        beater.join().unwrap();
    }

    #[test]
    fn the_stall_reason_is_sent_as_status() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("notify");
        let sock = UnixDatagram::bind(&path).unwrap();
        sock.set_read_timeout(Some(Duration::from_millis(20)))
            .unwrap();
        let live: &'static Liveness = Box::leak(Box::default());
        live.stall("camera: no frame for 250 ms");
        let n = Notifier::new(NotifyAddr::Path(path)).unwrap();
        let session = NotifySession::start(n, Some(Duration::from_millis(100)), live, "up");
        let got = drain(&sock, Duration::from_millis(200));
        drop(session);
        assert!(!got.iter().any(|m| m.contains("WATCHDOG=1")), "{got:?}");
        assert!(
            got.iter()
                .any(|m| m == "STATUS=stalled: camera: no frame for 250 ms"),
            "{got:?}"
        );
    }
}
