//! A simulated Stewart-platform controller on a PTY speaking docs/stewart-protocol.md's line protocol: follows `$LEGS`
//! with a first-order lag and a rate limit, reports `$FB` at 100 Hz, NAKs bad commands, injects faults.
//! An independent implementation of docs/stewart-protocol.md (it shares no code with the host driver).

use crate::device_state::MockWorld;
use crate::pty::{Pty, UartTx};
use crhf_clock::{Clock, MonotonicClock};
use rand::rngs::StdRng;
use rand::SeedableRng;
use rand_distr::{Distribution, Normal};
use std::io;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::mpsc;
use std::sync::{Arc, Mutex};
use std::thread::JoinHandle;
use std::time::{Duration, Instant};

/// How often the legs' actual lengths are told to the shared world (the renderer's and the ToF
/// mocks' deck), independent of the feedback rate.
const WORLD_PERIOD: Duration = Duration::from_millis(2);

/// Settings of the simulated controller.
#[derive(Debug, Clone, PartialEq)]
pub struct StewartMockConfig {
    /// Leg lengths at home (mm).
    pub home_mm: [f64; 6],
    /// Shortest accepted length (mm).
    pub min_mm: f64,
    /// Longest accepted length (mm).
    pub max_mm: f64,
    /// First-order lag time constant (s).
    pub tau_s: f64,
    /// Fastest leg speed (mm/s).
    pub rate_limit_mm_s: f64,
    /// Feedback rate (Hz).
    pub feedback_hz: f64,
    /// Fault with WATCHDOG when no valid command arrives for this long while moving.
    pub watchdog: Duration,
    /// Gaussian noise σ on the measured lengths (mm).
    pub noise_mm: f64,
    /// Line rate (baud).
    pub baud: u32,
    /// Largest write fragment (bytes).
    pub max_fragment: usize,
    /// Random seed.
    pub seed: u64,
}

impl StewartMockConfig {
    /// A controller with these home lengths and limits: 30 ms lag, 300 mm/s, 100 Hz feedback.
    pub fn new(home_mm: [f64; 6], min_mm: f64, max_mm: f64) -> Self {
        StewartMockConfig {
            home_mm,
            min_mm,
            max_mm,
            tau_s: 0.03,
            rate_limit_mm_s: 300.0,
            feedback_hz: 100.0,
            watchdog: Duration::from_millis(500),
            noise_mm: 0.0,
            baud: 115_200,
            max_fragment: 8,
            seed: 7,
        }
    }
}

/// Faults to inject.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum StewartFault {
    /// Latch a fault and report it: `WATCHDOG`, `LIMIT`, `ESTOP` or `DRIVE`.
    Latch(&'static str),
    /// Freeze for this long: no output, input ignored (a hung controller).
    Freeze(Duration),
    /// Stop sending `$FB` for this long, still answering commands (a broken feedback path).
    MuteFeedback(Duration),
    /// The next this-many lines sent go out with a wrong checksum.
    CorruptOutput(usize),
    /// The next this-many `$ACK` lines go out with a wrong checksum.
    CorruptAcks(usize),
    /// Close the port for good.
    Disconnect,
    /// Answer the next this-many `$LEGS` with `$NAK,<seq>,CHECKSUM` instead of taking them (line
    /// noise on the host → controller direction, as the controller sees it).
    NakLegs(usize),
}

/// The controller's state, as it reports it.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum MockState {
    /// At home, nothing commanded.
    #[default]
    Idle,
    /// Moving.
    Moving,
    /// Holding a reached target.
    Hold,
    /// Latched fault.
    Fault,
}

impl MockState {
    fn word(self) -> &'static str {
        match self {
            MockState::Idle => "IDLE",
            MockState::Moving => "MOVING",
            MockState::Hold => "HOLD",
            MockState::Fault => "FAULT",
        }
    }
}

/// What the controller saw and did, for tests.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct StewartMockStats {
    /// Every line received with a good checksum (body only), in order.
    pub received: Vec<String>,
    /// When each of `received` was taken, in µs of controller uptime (the `$FB` clock).
    pub received_us: Vec<u64>,
    /// When each of `received` was taken, on the mock's world clock (s): the run clock when the
    /// mock and the host share an epoch.
    pub received_t_s: Vec<f64>,
    /// Lines received with a bad checksum.
    pub bad_checksum: u64,
    /// ACKs sent.
    pub acks: u64,
    /// NAKs sent, with their reasons.
    pub naks: Vec<String>,
    /// `$FB` sent.
    pub feedback_sent: u64,
    /// `$FAULT` codes sent.
    pub faults_sent: Vec<String>,
    /// When each of `faults_sent` was queued, µs of controller uptime.
    pub faults_sent_us: Vec<u64>,
    /// When the last `$FB` was queued, µs of controller uptime.
    pub last_feedback_us: u64,
    /// State now.
    pub state: MockState,
    /// Commanded target (mm).
    pub target_mm: [f64; 6],
    /// Actual lengths (mm).
    pub actual_mm: [f64; 6],
}

/// A running simulated controller. Dropping it stops the thread and closes the PTY.
pub struct StewartMock {
    path: String,
    faults: mpsc::Sender<StewartFault>,
    stats: Arc<Mutex<StewartMockStats>>,
    stop: Arc<AtomicBool>,
    thread: Option<JoinHandle<()>>,
}

impl std::fmt::Debug for StewartMock {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("StewartMock")
            .field("path", &self.path)
            .finish()
    }
}

impl StewartMock {
    /// Start a controller on a fresh PTY, legs at home; `clock` is world time (one epoch for every
    /// mock of a bench).
    pub fn spawn(
        cfg: StewartMockConfig,
        world: Arc<dyn MockWorld>,
        clock: MonotonicClock,
    ) -> io::Result<StewartMock> {
        if !(cfg.tau_s > 0.0 && cfg.rate_limit_mm_s > 0.0 && cfg.feedback_hz > 0.0) {
            return Err(io::Error::new(
                io::ErrorKind::InvalidInput,
                "tau, rate limit and feedback rate must be positive",
            ));
        }
        let pty = Pty::open()?;
        let path = pty.path().to_string();
        let (tx, rx) = mpsc::channel();
        let stats = Arc::new(Mutex::new(StewartMockStats {
            target_mm: cfg.home_mm,
            actual_mm: cfg.home_mm,
            ..Default::default()
        }));
        let stop = Arc::new(AtomicBool::new(false));
        let thread = {
            let (stats, stop) = (stats.clone(), stop.clone());
            std::thread::Builder::new()
                .name("stewart-mock".into())
                .spawn(move || Controller::new(cfg, world, clock, stats).run(pty, rx, stop))?
        };
        Ok(StewartMock {
            path,
            faults: tx,
            stats,
            stop,
            thread: Some(thread),
        })
    }

    /// The port to open: `serial:{path}:115200`.
    pub fn path(&self) -> &str {
        &self.path
    }

    /// Inject a fault.
    pub fn inject(&self, f: StewartFault) {
        let _ = self.faults.send(f);
    }

    /// What the controller saw and did so far.
    pub fn stats(&self) -> StewartMockStats {
        self.stats.lock().unwrap_or_else(|p| p.into_inner()).clone()
    }
}

impl Drop for StewartMock {
    fn drop(&mut self) {
        self.stop.store(true, Ordering::SeqCst);
        if let Some(t) = self.thread.take() {
            let _ = t.join();
        }
    }
}

fn xor(body: &[u8]) -> u8 {
    body.iter().fold(0, |a, b| a ^ b)
}

struct Controller {
    cfg: StewartMockConfig,
    world: Arc<dyn MockWorld>,
    clock: MonotonicClock,
    stats: Arc<Mutex<StewartMockStats>>,
    target: [f64; 6],
    actual: [f64; 6],
    state: MockState,
    homing: bool,
    last_command: Instant,
    started: Instant,
    corrupt_left: usize,
    corrupt_acks: usize,
    nak_legs: usize,
    rng: StdRng,
    /// The line being handled (text, controller µs, world s), published with its effect.
    pending_line: Option<(String, u64, f64)>,
}

impl Controller {
    fn new(
        cfg: StewartMockConfig,
        world: Arc<dyn MockWorld>,
        clock: MonotonicClock,
        stats: Arc<Mutex<StewartMockStats>>,
    ) -> Self {
        let rng = StdRng::seed_from_u64(cfg.seed);
        Controller {
            target: cfg.home_mm,
            actual: cfg.home_mm,
            cfg,
            world,
            clock,
            stats,
            state: MockState::Idle,
            homing: true,
            last_command: Instant::now(),
            started: Instant::now(),
            corrupt_left: 0,
            corrupt_acks: 0,
            pending_line: None,
            nak_legs: 0,
            rng,
        }
    }

    fn stats(&self) -> std::sync::MutexGuard<'_, StewartMockStats> {
        self.stats.lock().unwrap_or_else(|p| p.into_inner())
    }

    fn send(&mut self, tx: &mut UartTx, body: &str) {
        let mut sum = xor(body.as_bytes());
        if self.corrupt_left > 0 {
            self.corrupt_left -= 1;
            sum ^= 0x01;
        } else if self.corrupt_acks > 0 && body.starts_with("ACK,") {
            self.corrupt_acks -= 1;
            sum ^= 0x01;
        }
        tx.queue(format!("${body}*{sum:02X}\r\n").as_bytes());
    }

    fn latch(&mut self, tx: &mut UartTx, code: &str) {
        self.state = MockState::Fault;
        self.target = self.actual;
        self.homing = false;
        self.send(tx, &format!("FAULT,{code}"));
        let at_us = self.started.elapsed().as_micros() as u64;
        let mut st = self.stats();
        st.faults_sent.push(code.to_string());
        st.faults_sent_us.push(at_us);
    }

    /// Handle one received line (without its terminator), and publish what it changed in the
    /// same breath: a test that sees the line in `received` sees its effect on `state` (a
    /// `$STOP` seen while the state still read `Moving` failed devices_stewart once).
    fn handle_line(&mut self, tx: &mut UartTx, line: &[u8]) {
        self.take_line(tx, line);
        self.publish();
    }

    /// The state, target and actual legs as the stats show them, with the line just taken.
    fn publish(&mut self) {
        let (state, target, actual) = (self.state, self.target, self.actual);
        let line = self.pending_line.take();
        let mut s = self.stats();
        if let Some((text, at_us, at_s)) = line {
            s.received.push(text);
            s.received_us.push(at_us);
            s.received_t_s.push(at_s);
        }
        s.state = state;
        s.target_mm = target;
        s.actual_mm = actual;
    }

    /// [`Self::handle_line`] before publishing.
    fn take_line(&mut self, tx: &mut UartTx, line: &[u8]) {
        let Some(start) = line.iter().rposition(|b| *b == b'$') else {
            return;
        };
        let msg = &line[start + 1..];
        let Some(star) = msg.iter().rposition(|b| *b == b'*') else {
            return; // no checksum: not a command; nothing to answer (no trusted seq)
        };
        let body = &msg[..star];
        let given = std::str::from_utf8(&msg[star + 1..]).ok().and_then(|h| {
            (h.len() == 2)
                .then(|| u8::from_str_radix(h, 16).ok())
                .flatten()
        });
        let text = String::from_utf8_lossy(body).to_string();
        let fields: Vec<&str> = text.split(',').collect();
        let seq: Option<u16> = fields.get(1).and_then(|s| s.parse().ok());
        if given != Some(xor(body)) {
            self.stats().bad_checksum += 1;
            if let Some(seq) = seq {
                self.nak(tx, seq, "CHECKSUM");
            }
            return;
        }
        let at_us = self.started.elapsed().as_micros() as u64;
        let at_s = self.clock.now_s();
        self.pending_line = Some((text.clone(), at_us, at_s));
        let Some(seq) = seq else { return };
        match (fields[0], fields.len()) {
            ("PING", 2) => self.ack(tx, seq),
            ("HOME", 2) => {
                self.last_command = Instant::now();
                self.state = MockState::Moving;
                self.homing = true;
                self.target = self.cfg.home_mm;
                self.ack(tx, seq);
            }
            ("STOP", 2) => {
                self.last_command = Instant::now();
                self.state = MockState::Fault;
                self.homing = false;
                self.target = self.actual;
                self.ack(tx, seq);
            }
            ("LEGS", 8) => {
                let legs: Vec<Option<f64>> = fields[2..]
                    .iter()
                    .map(|f| f.parse::<f64>().ok().filter(|v| v.is_finite()))
                    .collect();
                if legs.iter().any(Option::is_none) {
                    return self.nak(tx, seq, "SYNTAX");
                }
                if self.nak_legs > 0 {
                    self.nak_legs -= 1;
                    return self.nak(tx, seq, "CHECKSUM");
                }
                self.last_command = Instant::now();
                if self.state == MockState::Fault {
                    return self.nak(tx, seq, "FAULT");
                }
                let legs: Vec<f64> = legs.into_iter().flatten().collect();
                if legs
                    .iter()
                    .any(|l| *l < self.cfg.min_mm || *l > self.cfg.max_mm)
                {
                    return self.nak(tx, seq, "RANGE");
                }
                self.target.copy_from_slice(&legs);
                self.homing = false;
                self.state = MockState::Moving;
                self.ack(tx, seq);
            }
            _ => self.nak(tx, seq, "SYNTAX"),
        }
    }

    fn ack(&mut self, tx: &mut UartTx, seq: u16) {
        self.send(tx, &format!("ACK,{seq}"));
        self.stats().acks += 1;
    }

    fn nak(&mut self, tx: &mut UartTx, seq: u16, reason: &str) {
        self.send(tx, &format!("NAK,{seq},{reason}"));
        self.stats().naks.push(reason.to_string());
    }

    /// Advance the legs by `dt` seconds: first-order lag toward the target, rate limited.
    fn step(&mut self, dt: f64) {
        let max_step = self.cfg.rate_limit_mm_s * dt;
        let k = 1.0 - (-dt / self.cfg.tau_s).exp();
        for i in 0..6 {
            let e = self.target[i] - self.actual[i];
            self.actual[i] += (k * e).clamp(-max_step, max_step);
        }
        if self.state != MockState::Fault {
            let moving = self
                .target
                .iter()
                .zip(&self.actual)
                .any(|(t, a)| (t - a).abs() > 0.005);
            self.state = match (moving, self.homing) {
                (true, _) => MockState::Moving,
                (false, true) => MockState::Idle,
                (false, false) => MockState::Hold,
            };
        }
    }

    fn run(mut self, mut pty: Pty, faults: mpsc::Receiver<StewartFault>, stop: Arc<AtomicBool>) {
        let mut tx = UartTx::new(self.cfg.baud, self.cfg.max_fragment, self.cfg.seed ^ 0xfb);
        let noise = Normal::new(0.0, self.cfg.noise_mm.max(0.0)).ok();
        let fb_period = Duration::from_secs_f64(1.0 / self.cfg.feedback_hz);
        let mut next_fb = Instant::now();
        let mut next_world = Instant::now();
        let mut last = Instant::now();
        let mut input: Vec<u8> = Vec::new();
        let mut frozen_until: Option<Instant> = None;
        let mut muted_until: Option<Instant> = None;
        while !stop.load(Ordering::SeqCst) {
            let now = Instant::now();
            while let Ok(f) = faults.try_recv() {
                match f {
                    StewartFault::Latch(code) => self.latch(&mut tx, code),
                    StewartFault::Freeze(d) => frozen_until = Some(now + d),
                    StewartFault::MuteFeedback(d) => muted_until = Some(now + d),
                    StewartFault::CorruptOutput(n) => self.corrupt_left += n,
                    StewartFault::CorruptAcks(n) => self.corrupt_acks += n,
                    StewartFault::Disconnect => return,
                    StewartFault::NakLegs(n) => self.nak_legs += n,
                }
            }
            let frozen = frozen_until.is_some_and(|t| now < t);
            let dt = now.duration_since(last).as_secs_f64();
            last = now;
            // The legs keep moving while the firmware's serial task is frozen.
            self.step(dt);
            // The world sees the legs where they are, every couple of ms whatever the
            // feedback does (a renderer or a ToF asking for "now" need not wait for a report).
            if now >= next_world {
                next_world = now + WORLD_PERIOD;
                self.world.platform_legs(
                    self.clock.now_s(),
                    self.target.map(|l| l / 1000.0),
                    self.actual.map(|l| l / 1000.0),
                );
            }
            if frozen {
                let mut discard = Vec::new();
                let _ = pty.read_available(&mut discard);
                next_fb = now;
            } else {
                if pty.read_available(&mut input).is_err() {
                    return;
                }
                while let Some(nl) = input.iter().position(|b| *b == b'\n') {
                    let line: Vec<u8> = input.drain(..=nl).collect();
                    let line = line.strip_suffix(b"\n").unwrap_or(&line);
                    let line = line.strip_suffix(b"\r").unwrap_or(line).to_vec();
                    self.handle_line(&mut tx, &line);
                }
                if input.len() > 256 {
                    input.clear();
                }
                if self.state == MockState::Moving
                    && now.duration_since(self.last_command) > self.cfg.watchdog
                {
                    self.latch(&mut tx, "WATCHDOG");
                }
                let muted = muted_until.is_some_and(|t| now < t);
                if muted {
                    next_fb = now + fb_period;
                } else if now >= next_fb {
                    next_fb += fb_period;
                    if now > next_fb + Duration::from_millis(50) {
                        next_fb = now;
                    }
                    let uptime_ms = now.duration_since(self.started).as_millis();
                    let mut body = format!("FB,{uptime_ms}");
                    let mut measured = self.actual;
                    if let Some(n) = &noise {
                        for m in &mut measured {
                            *m += n.sample(&mut self.rng);
                        }
                    }
                    for m in &measured {
                        body.push_str(&format!(",{m:.2}"));
                    }
                    body.push(',');
                    body.push_str(self.state.word());
                    self.send(&mut tx, &body);
                    let at_us = self.started.elapsed().as_micros() as u64;
                    let mut st = self.stats();
                    st.feedback_sent += 1;
                    st.last_feedback_us = at_us;
                }
                if tx.pump(&mut pty).is_err() {
                    return;
                }
            }
            self.publish();
            std::thread::sleep(Duration::from_micros(500));
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::device_state::SharedWorld;

    fn controller() -> (Controller, UartTx) {
        let cfg = StewartMockConfig::new([480.0; 6], 400.0, 560.0);
        let stats = Arc::new(Mutex::new(StewartMockStats::default()));
        (
            Controller::new(
                cfg,
                SharedWorld::with_ranges([None; 4]),
                MonotonicClock::new(),
                stats,
            ),
            UartTx::new(115_200, 8, 1),
        )
    }

    fn line(body: &str) -> Vec<u8> {
        format!("${body}*{:02X}", xor(body.as_bytes())).into_bytes()
    }

    #[test]
    fn answers_per_the_protocol() {
        let (mut c, mut tx) = controller();
        c.handle_line(&mut tx, &line("PING,1"));
        c.handle_line(
            &mut tx,
            &line("LEGS,2,480.00,480.00,480.00,480.00,480.00,600.00"),
        );
        c.handle_line(
            &mut tx,
            &line("LEGS,3,481.00,480.00,480.00,480.00,480.00,480.00"),
        );
        c.handle_line(&mut tx, b"$PING,4*00");
        c.handle_line(&mut tx, &line("JUMP,5"));
        c.handle_line(&mut tx, &line("STOP,6"));
        c.handle_line(
            &mut tx,
            &line("LEGS,7,481.00,480.00,480.00,480.00,480.00,480.00"),
        );
        c.handle_line(&mut tx, &line("HOME,8"));
        let s = c.stats().clone();
        assert_eq!(s.acks, 4); // PING 1, LEGS 3, STOP 6, HOME 8
        assert_eq!(s.naks, vec!["RANGE", "CHECKSUM", "SYNTAX", "FAULT"]);
        assert_eq!(c.target, [480.0; 6]);
        assert!(c.homing);
    }

    #[test]
    fn lag_and_rate_limit() {
        let (mut c, mut tx) = controller();
        c.handle_line(
            &mut tx,
            &line("LEGS,1,485.00,480.00,480.00,480.00,480.00,480.00"),
        );
        // One time constant: 63 % of a 5 mm step (its initial 167 mm/s is under the rate limit).
        for _ in 0..30 {
            c.step(0.001);
        }
        let moved = c.actual[0] - 480.0;
        assert!(
            (moved - 5.0 * (1.0 - (-1.0f64).exp())).abs() < 1e-9,
            "{moved}"
        );
        // A 100 mm step is rate limited: 30 ms → 9 mm.
        let (mut c, mut tx) = controller();
        c.handle_line(
            &mut tx,
            &line("LEGS,1,558.00,480.00,480.00,480.00,480.00,480.00"),
        );
        for _ in 0..30 {
            c.step(0.001);
        }
        assert!((c.actual[0] - 489.0).abs() < 1e-9, "{}", c.actual[0]);
        assert_eq!(c.state, MockState::Moving);
    }

    /// Counts the leg reports the world hears.
    #[derive(Default)]
    struct Counting(std::sync::atomic::AtomicU64);

    impl MockWorld for Counting {
        fn tof_range_m(&self, _sensor: u8, _t_s: f64) -> Option<f64> {
            None
        }
        fn platform_legs(&self, _t_s: f64, _commanded_m: [f64; 6], _actual_m: [f64; 6]) {
            self.0.fetch_add(1, Ordering::SeqCst);
        }
    }

    #[test]
    fn the_world_hears_the_legs_while_feedback_is_muted() {
        let world = Arc::new(Counting::default());
        let cfg = StewartMockConfig::new([480.0; 6], 400.0, 560.0);
        let mock = StewartMock::spawn(cfg, world.clone(), MonotonicClock::new()).unwrap();
        mock.inject(StewartFault::MuteFeedback(Duration::from_secs(5)));
        std::thread::sleep(Duration::from_millis(50));
        let (fb0, heard0) = (mock.stats().feedback_sent, world.0.load(Ordering::SeqCst));
        std::thread::sleep(Duration::from_millis(300));
        let (fb1, heard1) = (mock.stats().feedback_sent, world.0.load(Ordering::SeqCst));
        // No feedback goes out while muted, yet the world keeps hearing where the legs are
        // (every 2 ms: some 150 times in 300 ms, far more than 100 Hz feedback would give).
        assert_eq!(fb1, fb0, "feedback while muted");
        assert!(
            heard1 - heard0 > 40,
            "the world heard the legs {} times",
            heard1 - heard0
        );
    }
}
