//! Stewart-platform controller driver: owns its port, numbers every command and waits for ACK/NAK,
//! turns each 100 Hz `$FB` into an FK pose (the bench's truth), and faults on a 200 ms feedback gap.
//! No paper equations; the protocol is in `stewart_proto.rs` and docs/stewart-protocol.md.

use super::stewart_proto::{
    ControllerMessage, ControllerState, Decoded, FaultCode, HostCodec, HostCommand, LineCounters,
    NakReason,
};
use super::{open_serial, DeviceError, DeviceErrorKind, PlatformController};
use crhf_bridge::address::Address;
use crhf_clock::SharedClock;
use crhf_platform::stewart::{PlatformPose, Pose6, SafetyGuard, Stewart};
use futures::future::BoxFuture;
use futures::{SinkExt, StreamExt};
use std::collections::HashMap;
use std::sync::{Arc, Mutex};
use std::time::Duration;
use tokio::io::{AsyncRead, AsyncWrite};
use tokio::sync::{oneshot, watch};
use tokio::task::JoinHandle;
use tokio::time::Instant;
use tokio_util::codec::{FramedRead, FramedWrite};

/// Driver timing.
#[derive(Debug, Clone, PartialEq)]
pub struct StewartDriverConfig {
    /// How long to wait for an ACK/NAK.
    pub ack_timeout: Duration,
    /// Re-sends after a timeout or a `NAK CHECKSUM`.
    pub retries: u32,
    /// No `$FB` for this long → `$STOP` and a latched fault.
    pub watchdog: Duration,
    /// The first `$FB` must come within this after opening.
    pub first_feedback_timeout: Duration,
    /// Homing must finish within this.
    pub home_timeout: Duration,
    /// Home is reached when every leg is this close to its home length (mm).
    pub home_tolerance_mm: f64,
    /// While waiting (homing), ping this often so the controller's 500 ms watchdog stays fed.
    pub ping_interval: Duration,
}

impl Default for StewartDriverConfig {
    fn default() -> Self {
        StewartDriverConfig {
            ack_timeout: Duration::from_millis(100),
            retries: 2,
            watchdog: Duration::from_millis(200),
            first_feedback_timeout: Duration::from_secs(1),
            home_timeout: Duration::from_secs(15),
            home_tolerance_mm: 0.5,
            ping_interval: Duration::from_millis(100),
        }
    }
}

/// One `$FB`, with the pose it implies.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PlatformFeedback {
    /// Arrival time on the driver's clock (s).
    pub t_s: f64,
    /// Controller uptime (ms).
    pub uptime_ms: u64,
    /// Measured leg lengths (m).
    pub legs_m: [f64; 6],
    /// Controller state.
    pub state: ControllerState,
    /// FK of the measured legs (Newton from the previous pose); `None` if FK failed.
    pub pose: Option<Pose6>,
    /// Newton iterations FK took.
    pub fk_iterations: u32,
}

/// A latched fault on the host side.
#[derive(Debug, Clone, PartialEq)]
pub enum DriverFault {
    /// No `$FB` for longer than the watchdog.
    Watchdog {
        /// How long feedback had been silent (ms).
        silent_ms: u64,
    },
    /// The controller sent `$FAULT`.
    Controller(FaultCode),
    /// The host sent `$STOP`.
    Stopped,
    /// The port closed or failed.
    Disconnected(String),
}

impl std::fmt::Display for DriverFault {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            DriverFault::Watchdog { silent_ms } => write!(f, "watchdog: no $FB for {silent_ms} ms"),
            DriverFault::Controller(c) => write!(f, "controller fault {}", c.word()),
            DriverFault::Stopped => write!(f, "stopped by the host"),
            DriverFault::Disconnected(m) => write!(f, "disconnected: {m}"),
        }
    }
}

/// What the driver counted.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct StewartCounters {
    /// Line decoder counters (messages, bad checksum, bad syntax, dropped bytes).
    pub lines: LineCounters,
    /// `$FB` received.
    pub feedback: u64,
    /// `$FB` whose FK failed.
    pub fk_failures: u64,
    /// Commands re-sent (timeout or NAK CHECKSUM).
    pub resent: u64,
    /// ACK/NAK for no outstanding command.
    pub unmatched_replies: u64,
}

/// One host-side `$STOP` on a fault: when the fault was detected and when the line was written,
/// on the driver's clock (s).
#[derive(Debug, Clone, PartialEq)]
pub struct StopTiming {
    /// The fault that caused it.
    pub reason: String,
    /// When the driver detected the fault.
    pub detected_s: f64,
    /// When `$STOP` was handed to the port (`None`: the write failed).
    pub written_s: Option<f64>,
}

#[derive(Debug)]
enum Reply {
    Ack,
    Nak(NakReason),
}

struct Shared {
    pending: HashMap<u16, oneshot::Sender<Reply>>,
    next_seq: u16,
    fault: Option<DriverFault>,
    last_fb: Instant,
    last_pose: Pose6,
    counters: StewartCounters,
    stops: Vec<StopTiming>,
}

type Writer = Arc<tokio::sync::Mutex<FramedWrite<Box<dyn AsyncWrite + Send + Unpin>, HostCodec>>>;

/// The host side of the Stewart controller protocol.
pub struct StewartDriver {
    device: String,
    shared: Arc<Mutex<Shared>>,
    writer: Writer,
    fb_rx: watch::Receiver<Option<PlatformFeedback>>,
    fault_tx: Arc<watch::Sender<Option<DriverFault>>>,
    guard: SafetyGuard,
    clock: SharedClock,
    cfg: StewartDriverConfig,
    moved: bool,
    tasks: Vec<JoinHandle<()>>,
    _keep: Option<Mutex<Box<dyn std::any::Any + Send>>>,
}

impl std::fmt::Debug for StewartDriver {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("StewartDriver")
            .field("device", &self.device)
            .field("cfg", &self.cfg)
            .finish()
    }
}

fn lock(m: &Mutex<Shared>) -> std::sync::MutexGuard<'_, Shared> {
    // A panicked task cannot leave the map inconsistent in a way that matters here.
    m.lock().unwrap_or_else(|p| p.into_inner())
}

fn latch(
    shared: &Mutex<Shared>,
    fault_tx: &watch::Sender<Option<DriverFault>>,
    f: DriverFault,
) -> bool {
    let mut s = lock(shared);
    if s.fault.is_some() {
        return false;
    }
    s.fault = Some(f.clone());
    drop(s);
    fault_tx.send_replace(Some(f));
    true
}

async fn send_line(writer: &Writer, cmd: HostCommand) -> std::io::Result<()> {
    let mut w = writer.lock().await;
    w.send(cmd).await
}

fn next_seq(shared: &Mutex<Shared>) -> u16 {
    let mut s = lock(shared);
    let seq = s.next_seq;
    s.next_seq = seq.wrapping_add(1);
    seq
}

/// Fire-and-forget `$STOP` (on a fault we do not wait for anyone), timed from `detected_s`. The
/// write comes first: logging (a terminal, a progress bar) must not delay it.
async fn send_stop(
    shared: &Mutex<Shared>,
    writer: &Writer,
    device: &str,
    clock: &SharedClock,
    detected_s: f64,
    reason: &DriverFault,
) {
    let seq = next_seq(shared);
    let r = send_line(writer, HostCommand::Stop { seq }).await;
    let written_s = r.is_ok().then(|| clock.now_s());
    lock(shared).stops.push(StopTiming {
        reason: reason.to_string(),
        detected_s,
        written_s,
    });
    match r {
        Ok(()) => tracing::error!(
            device,
            "{reason}: $STOP written {:.1} ms after detection",
            (written_s.unwrap_or(detected_s) - detected_s) * 1e3
        ),
        Err(e) => tracing::error!(device, "{reason}: could not send $STOP: {e}"),
    }
}

impl StewartDriver {
    /// Open a controller by `serial:` address.
    pub async fn open(
        addr: &Address,
        stewart: Stewart,
        cfg: StewartDriverConfig,
        clock: SharedClock,
    ) -> Result<Self, DeviceError> {
        let port = open_serial(addr)?;
        StewartDriver::new(port, addr.to_string(), stewart, cfg, clock).await
    }

    /// Take ownership of a byte stream: start the reader, wait for the first `$FB`, start the watchdog.
    pub async fn new<S: AsyncRead + AsyncWrite + Send + Unpin + 'static>(
        port: S,
        device: String,
        stewart: Stewart,
        cfg: StewartDriverConfig,
        clock: SharedClock,
    ) -> Result<Self, DeviceError> {
        let (rd, wr) = tokio::io::split(port);
        let rd: Box<dyn AsyncRead + Send + Unpin> = Box::new(rd);
        let wr: Box<dyn AsyncWrite + Send + Unpin> = Box::new(wr);
        let writer: Writer = Arc::new(tokio::sync::Mutex::new(FramedWrite::new(
            wr,
            HostCodec::new(),
        )));
        let shared = Arc::new(Mutex::new(Shared {
            pending: HashMap::new(),
            next_seq: 0,
            fault: None,
            last_fb: Instant::now(),
            last_pose: Pose6::ZERO,
            counters: StewartCounters::default(),
            stops: Vec::new(),
        }));
        let (fb_tx, mut fb_rx) = watch::channel(None);
        let (fault_tx, _) = watch::channel(None);
        let fault_tx = Arc::new(fault_tx);
        let reader = tokio::spawn(reader_task(
            FramedRead::new(rd, HostCodec::new()),
            shared.clone(),
            fb_tx,
            fault_tx.clone(),
            writer.clone(),
            stewart.clone(),
            clock.clone(),
            device.clone(),
        ));
        let mut tasks = vec![reader];
        let first =
            match tokio::time::timeout(cfg.first_feedback_timeout, fb_rx.wait_for(|f| f.is_some()))
                .await
            {
                Ok(Ok(f)) => Some(f.and_then(|f| f.pose)),
                _ => None,
            };
        let first_pose = match first {
            Some(p) => p,
            None => {
                for t in &tasks {
                    t.abort();
                }
                return Err(DeviceError::new(
                    device,
                    DeviceErrorKind::Timeout,
                    format!(
                        "no $FB within {} ms of opening",
                        cfg.first_feedback_timeout.as_millis()
                    ),
                ));
            }
        };
        tasks.push(tokio::spawn(watchdog_task(
            shared.clone(),
            fault_tx.clone(),
            writer.clone(),
            cfg.watchdog,
            device.clone(),
            clock.clone(),
        )));
        let mut guard = SafetyGuard::new(stewart);
        guard.reset(clock.now_s(), first_pose.unwrap_or(Pose6::ZERO));
        let d = StewartDriver {
            device,
            shared,
            writer,
            fb_rx,
            fault_tx,
            guard,
            clock,
            cfg,
            moved: false,
            tasks,
            _keep: None,
        };
        d.ping().await?;
        Ok(d)
    }

    /// Keep something alive as long as the driver (a simulated controller behind a `sim:` address).
    pub fn keep_alive(mut self, thing: Box<dyn std::any::Any + Send>) -> Self {
        self._keep = Some(Mutex::new(thing));
        self
    }

    /// The platform's kinematics.
    pub fn stewart(&self) -> &Stewart {
        self.guard.stewart()
    }

    /// The latched fault, if any.
    pub fn fault(&self) -> Option<DriverFault> {
        lock(&self.shared).fault.clone()
    }

    /// Watch latched faults as they happen.
    pub fn fault_watch(&self) -> watch::Receiver<Option<DriverFault>> {
        self.fault_tx.subscribe()
    }

    /// Watch feedback as it arrives.
    pub fn feedback_watch(&self) -> watch::Receiver<Option<PlatformFeedback>> {
        self.fb_rx.clone()
    }

    /// Counters so far.
    pub fn counters(&self) -> StewartCounters {
        lock(&self.shared).counters
    }

    /// Every `$STOP` the driver sent on a fault it detected (watchdog, `$FAULT`), with its timing.
    pub fn stop_timings(&self) -> Vec<StopTiming> {
        lock(&self.shared).stops.clone()
    }

    fn err(&self, kind: DeviceErrorKind, detail: impl Into<String>) -> DeviceError {
        DeviceError::new(&self.device, kind, detail)
    }

    /// Send a command and wait for its ACK, re-sending on timeout or `NAK CHECKSUM`.
    async fn request(
        &self,
        make: impl Fn(u16) -> HostCommand + Send + Sync,
    ) -> Result<(), DeviceError> {
        for attempt in 0..=self.cfg.retries {
            if attempt > 0 {
                lock(&self.shared).counters.resent += 1;
            }
            let (tx, rx) = oneshot::channel();
            let seq = {
                let mut s = lock(&self.shared);
                let seq = s.next_seq;
                s.next_seq = seq.wrapping_add(1);
                s.pending.insert(seq, tx);
                seq
            };
            let cmd = make(seq);
            // A fault latched while waiting (watchdog, $FAULT, the port): the $STOP is out and no
            // motion may follow it, not even a re-send of the command it interrupted. Checked
            // under the writer's lock, which a fault's $STOP takes after latching: a $LEGS either
            // goes out before that $STOP or not at all.
            let mut w = self.writer.lock().await;
            if matches!(cmd, HostCommand::Legs { .. }) {
                // Read the fault first: in an `if let` scrutinee the guard would live through the
                // body (edition 2021), and the `pending` lock below would deadlock on it.
                let fault = lock(&self.shared).fault.clone();
                if let Some(f) = fault {
                    drop(w);
                    lock(&self.shared).pending.remove(&seq);
                    return Err(self.err(DeviceErrorKind::Fault, f.to_string()));
                }
            }
            let sent = w.send(cmd).await;
            drop(w);
            if let Err(e) = sent {
                lock(&self.shared).pending.remove(&seq);
                return Err(DeviceError::from_io(&self.device, &e));
            }
            match tokio::time::timeout(self.cfg.ack_timeout, rx).await {
                Ok(Ok(Reply::Ack)) => return Ok(()),
                Ok(Ok(Reply::Nak(NakReason::Checksum))) => continue,
                Ok(Ok(Reply::Nak(NakReason::Range))) => {
                    return Err(
                        self.err(DeviceErrorKind::Rejected, format!("NAK RANGE for {cmd:?}"))
                    )
                }
                Ok(Ok(Reply::Nak(NakReason::Fault))) => {
                    return Err(self.err(
                        DeviceErrorKind::Fault,
                        "NAK FAULT: the controller has a latched fault (home it)",
                    ))
                }
                Ok(Ok(Reply::Nak(NakReason::Syntax))) => {
                    return Err(
                        self.err(DeviceErrorKind::Protocol, format!("NAK SYNTAX for {cmd:?}"))
                    )
                }
                Ok(Err(_)) => {
                    return Err(self.err(DeviceErrorKind::Disconnected, "reader stopped"));
                }
                Err(_) => {
                    lock(&self.shared).pending.remove(&seq);
                }
            }
        }
        Err(self.err(
            DeviceErrorKind::Timeout,
            format!("no ACK after {} attempts", self.cfg.retries + 1),
        ))
    }

    /// `$PING` and wait for the ACK; returns the round-trip time.
    pub async fn ping(&self) -> Result<Duration, DeviceError> {
        let t0 = Instant::now();
        self.request(|seq| HostCommand::Ping { seq }).await?;
        Ok(t0.elapsed())
    }

    /// Command a pose for time `t_s` on the driver's clock: refused whole (nothing sent) when a leg,
    /// velocity, acceleration or jump limit is violated, or while a fault is latched.
    pub async fn command_pose(
        &mut self,
        t_s: f64,
        target: &PlatformPose,
    ) -> Result<(), DeviceError> {
        if let Some(f) = self.fault() {
            return Err(self.err(DeviceErrorKind::Fault, f.to_string()));
        }
        let sol = self
            .guard
            .check(t_s, target)
            .map_err(|v| self.err(DeviceErrorKind::Rejected, format!("pose refused: {v}")))?;
        let legs_mm = sol.lengths_m.map(|l| l * 1000.0);
        self.moved = true;
        self.request(|seq| HostCommand::Legs { seq, legs_mm }).await
    }

    /// `$STOP`: the controller holds and latches a fault until `$HOME`.
    pub async fn stop_platform(&mut self) -> Result<(), DeviceError> {
        latch(&self.shared, &self.fault_tx, DriverFault::Stopped);
        self.request(|seq| HostCommand::Stop { seq }).await
    }

    /// `$HOME`, clear the latched fault, and wait (pinging) until the platform is idle at home.
    pub async fn home_platform(&mut self) -> Result<(), DeviceError> {
        self.request(|seq| HostCommand::Home { seq }).await?;
        // Only feedback sent after the controller took the HOME counts (it follows the ACK on the wire).
        let t_ack = self.clock.now_s();
        {
            let mut s = lock(&self.shared);
            s.fault = None;
            s.last_fb = Instant::now();
        }
        self.fault_tx.send_replace(None);
        let home_mm = self.stewart().home_lengths().map(|l| l * 1000.0);
        let deadline = Instant::now() + self.cfg.home_timeout;
        let mut fb = self.fb_rx.clone();
        loop {
            if let Some(f) = self.fault() {
                return Err(self.err(DeviceErrorKind::Fault, format!("while homing: {f}")));
            }
            let done = fb.borrow_and_update().is_some_and(|f| {
                f.t_s > t_ack
                    && f.state == ControllerState::Idle
                    && f.legs_m
                        .iter()
                        .zip(&home_mm)
                        .all(|(l, h)| (l * 1000.0 - h).abs() <= self.cfg.home_tolerance_mm)
            });
            if done {
                break;
            }
            if Instant::now() > deadline {
                return Err(self.err(
                    DeviceErrorKind::Timeout,
                    format!("not home after {} s", self.cfg.home_timeout.as_secs_f64()),
                ));
            }
            tokio::time::sleep(self.cfg.ping_interval).await;
            self.ping().await?;
        }
        self.guard.reset(self.clock.now_s(), Pose6::ZERO);
        self.moved = false;
        Ok(())
    }

    /// Home (if anything was commanded) and stop the driver's tasks.
    pub async fn shutdown(mut self) -> Result<(), DeviceError> {
        let r = if self.moved {
            self.home_platform().await
        } else {
            Ok(())
        };
        for t in &self.tasks {
            t.abort();
        }
        r
    }
}

impl Drop for StewartDriver {
    fn drop(&mut self) {
        for t in &self.tasks {
            t.abort();
        }
    }
}

#[allow(clippy::too_many_arguments)]
async fn reader_task(
    mut rd: FramedRead<Box<dyn AsyncRead + Send + Unpin>, HostCodec>,
    shared: Arc<Mutex<Shared>>,
    fb_tx: watch::Sender<Option<PlatformFeedback>>,
    fault_tx: Arc<watch::Sender<Option<DriverFault>>>,
    writer: Writer,
    stewart: Stewart,
    clock: SharedClock,
    device: String,
) {
    let end = loop {
        let item = rd.next().await;
        let lines = rd.decoder().counters();
        lock(&shared).counters.lines = lines;
        match item {
            None => break "end of stream".to_string(),
            Some(Err(e)) => break e.to_string(),
            Some(Ok(Decoded::Bad { error, seq })) => {
                tracing::debug!(device = %device, ?error, ?seq, "bad line from controller");
            }
            Some(Ok(Decoded::Message(m))) => match m {
                ControllerMessage::Ack { seq } | ControllerMessage::Nak { seq, .. } => {
                    let reply = match m {
                        ControllerMessage::Nak { reason, .. } => Reply::Nak(reason),
                        _ => Reply::Ack,
                    };
                    let tx = {
                        let mut s = lock(&shared);
                        let tx = s.pending.remove(&seq);
                        if tx.is_none() {
                            s.counters.unmatched_replies += 1;
                        }
                        tx
                    };
                    if let Some(tx) = tx {
                        let _ = tx.send(reply);
                    }
                }
                ControllerMessage::Feedback {
                    uptime_ms,
                    legs_mm,
                    state,
                } => {
                    let t_s = clock.now_s();
                    let legs_m = legs_mm.map(|l| l / 1000.0);
                    let last = lock(&shared).last_pose;
                    let fk = stewart
                        .fk(&legs_m, &last)
                        .or_else(|_| stewart.fk(&legs_m, &Pose6::ZERO));
                    let (pose, iterations) = match fk {
                        Ok(s) => (Some(s.pose), s.iterations),
                        Err(e) => {
                            tracing::warn!(device = %device, "FK failed on $FB: {e}");
                            (None, 0)
                        }
                    };
                    {
                        let mut s = lock(&shared);
                        s.last_fb = Instant::now();
                        s.counters.feedback += 1;
                        match pose {
                            Some(p) => s.last_pose = p,
                            None => s.counters.fk_failures += 1,
                        }
                    }
                    fb_tx.send_replace(Some(PlatformFeedback {
                        t_s,
                        uptime_ms,
                        legs_m,
                        state,
                        pose,
                        fk_iterations: iterations,
                    }));
                }
                ControllerMessage::Fault { code } => {
                    let detected_s = clock.now_s();
                    let f = DriverFault::Controller(code);
                    latch(&shared, &fault_tx, f.clone());
                    send_stop(&shared, &writer, &device, &clock, detected_s, &f).await;
                }
            },
        }
    };
    latch(&shared, &fault_tx, DriverFault::Disconnected(end));
    // Dropping the senders wakes every waiting request with an error.
    lock(&shared).pending.clear();
}

async fn watchdog_task(
    shared: Arc<Mutex<Shared>>,
    fault_tx: Arc<watch::Sender<Option<DriverFault>>>,
    writer: Writer,
    limit: Duration,
    device: String,
    clock: SharedClock,
) {
    // A 2 ms tick: the watchdog's own detection lag stays a small part of the 20 ms budget.
    let mut tick = tokio::time::interval(Duration::from_millis(2));
    tick.set_missed_tick_behavior(tokio::time::MissedTickBehavior::Skip);
    loop {
        tick.tick().await;
        let silent = lock(&shared).last_fb.elapsed();
        if silent > limit {
            let detected_s = clock.now_s();
            let f = DriverFault::Watchdog {
                silent_ms: silent.as_millis() as u64,
            };
            if latch(&shared, &fault_tx, f.clone()) {
                send_stop(&shared, &writer, &device, &clock, detected_s, &f).await;
            }
        }
    }
}

impl PlatformController for StewartDriver {
    fn device(&self) -> &str {
        &self.device
    }

    fn command(
        &mut self,
        t_s: f64,
        target: &PlatformPose,
    ) -> BoxFuture<'_, Result<(), DeviceError>> {
        let target = *target;
        Box::pin(async move { self.command_pose(t_s, &target).await })
    }

    fn home(&mut self) -> BoxFuture<'_, Result<(), DeviceError>> {
        Box::pin(self.home_platform())
    }

    fn stop(&mut self) -> BoxFuture<'_, Result<(), DeviceError>> {
        Box::pin(self.stop_platform())
    }

    fn feedback(&self) -> Option<PlatformFeedback> {
        *self.fb_rx.borrow()
    }
}
