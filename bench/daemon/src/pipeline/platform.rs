//! The platform stage: the motion platform behind the [`Platform`] trait (the Stewart driver on
//! a bench, a fake in tests) — truth recorded from its feedback, its faults as health events,
//! the profile flown (homed first, `$STOP` on a fault, homed again once it answers), and home at
//! the end. No paper equations (the kinematics are in crhf-platform).

use super::stats::{lock, Stats};
use super::{q6, RecordTx};
use crate::health::HealthKind;
use crate::recorder::Record;
use crate::sim_world::tag_in_camera;
use crhf_clock::SharedClock;
use crhf_devices::{
    DeviceError, DriverFault, PlatformController, PlatformFeedback, StewartDriver, StopTiming,
};
use crhf_estimator::Pose;
use crhf_platform::motion::Profile;
use futures::future::BoxFuture;
use std::sync::atomic::Ordering;
use std::sync::Arc;
use std::time::Duration;
use tokio::sync::watch;
use tokio::task::JoinHandle;

/// What the daemon needs of a motion platform: [`PlatformController`] (command, home, stop,
/// feedback) and the driver's fault and feedback watches, its re-send count, the `$STOP`s it
/// sent, and an orderly shutdown.
pub trait Platform: PlatformController {
    /// The latched fault, if any.
    fn fault(&self) -> Option<DriverFault>;
    /// A watch on the latched fault.
    fn fault_watch(&self) -> watch::Receiver<Option<DriverFault>>;
    /// A watch on the latest feedback.
    fn feedback_watch(&self) -> watch::Receiver<Option<PlatformFeedback>>;
    /// Commands re-sent so far (NAK CHECKSUM or no ACK).
    fn resent(&self) -> u64;
    /// Every `$STOP` sent on a fault, with detection and write times.
    fn stop_timings(&self) -> Vec<StopTiming>;
    /// Home if anything was commanded, then stop the driver's tasks.
    fn shutdown(self: Box<Self>) -> BoxFuture<'static, Result<(), DeviceError>>;
}

impl Platform for StewartDriver {
    fn fault(&self) -> Option<DriverFault> {
        StewartDriver::fault(self)
    }
    fn fault_watch(&self) -> watch::Receiver<Option<DriverFault>> {
        StewartDriver::fault_watch(self)
    }
    fn feedback_watch(&self) -> watch::Receiver<Option<PlatformFeedback>> {
        StewartDriver::feedback_watch(self)
    }
    fn resent(&self) -> u64 {
        self.counters().resent
    }
    fn stop_timings(&self) -> Vec<StopTiming> {
        StewartDriver::stop_timings(self)
    }
    fn shutdown(self: Box<Self>) -> BoxFuture<'static, Result<(), DeviceError>> {
        Box::pin(StewartDriver::shutdown(*self))
    }
}

/// What the platform stage is asked to do.
pub(super) struct PlatformPlan {
    /// Profile to fly.
    pub(super) profile: Option<Profile>,
    /// Command rate (Hz).
    pub(super) command_rate_hz: f64,
    /// Platform home frame → camera frame, to put FK truth in the camera frame.
    pub(super) camera_from_home: Option<Pose>,
    /// Tell the pipeline to stop once the profile is flown.
    pub(super) end_with_profile: bool,
}

/// What the platform stage did.
#[derive(Debug, Clone, PartialEq)]
pub(super) struct PlatformOutcome {
    /// Whether the profile ran to its end (`None`: no profile).
    pub(super) completed: Option<bool>,
    /// The fault or error that stopped the profile.
    pub(super) fault: Option<String>,
    /// Whether the platform was homed at the end.
    pub(super) homed: bool,
    /// Every `$STOP` sent on a fault.
    pub(super) stops: Vec<StopTiming>,
}

/// Channels and counters the platform stage shares with the pipeline.
pub(super) struct PlatformLinks {
    /// Turns true when the devices are to stop.
    pub(super) stop: watch::Receiver<bool>,
    /// Where "profile flown" goes with `end_with_profile`.
    pub(super) end_tx: tokio::sync::mpsc::UnboundedSender<String>,
    pub(super) stats: Arc<Stats>,
    pub(super) clock: SharedClock,
    pub(super) rec: RecordTx,
}

/// Start the platform stage; it ends after homing once `links.stop` turns true.
pub(super) fn spawn(
    mut p: Box<dyn Platform>,
    plan: PlatformPlan,
    links: PlatformLinks,
) -> JoinHandle<PlatformOutcome> {
    tokio::spawn(async move {
        let PlatformLinks {
            mut stop,
            end_tx,
            stats,
            clock,
            rec,
        } = links;
        let fault_events = spawn_fault_events(&*p, stop.clone(), stats.clone(), clock.clone());
        let truth = spawn_truth(&*p, stop.clone(), stats.clone(), plan.camera_from_home, rec);
        let (completed, fault) = match &plan.profile {
            Some(profile) => {
                let flight = Flight {
                    profile,
                    rate_hz: plan.command_rate_hz,
                    end_tx: plan.end_with_profile.then_some(&end_tx),
                };
                match fly_profile(&mut *p, flight, &mut stop, &stats, &clock).await {
                    FlightEnd::Flown => (Some(true), None),
                    FlightEnd::Stopped => (Some(false), None),
                    FlightEnd::Fault(e) => (Some(false), Some(e)),
                }
            }
            None => (None, None),
        };
        if fault.is_some() {
            home_after_fault(&mut *p, &mut stop, &stats, &clock).await;
        }
        let homed = hold_then_home(&mut *p, &mut stop).await;
        let stops = p.stop_timings();
        if let Err(e) = p.shutdown().await {
            tracing::debug!("platform shutdown: {e}");
        }
        fault_events.abort();
        let _ = truth.await;
        PlatformOutcome {
            completed,
            fault,
            homed,
            stops,
        }
    })
}

/// Each newly latched fault is a health event (a host `$STOP` degraded, anything else lost).
fn spawn_fault_events(
    p: &dyn Platform,
    mut stop: watch::Receiver<bool>,
    stats: Arc<Stats>,
    clock: SharedClock,
) -> JoinHandle<()> {
    let mut faults = p.fault_watch();
    tokio::spawn(async move {
        let mut was = false;
        loop {
            tokio::select! {
                biased;
                _ = stop.changed() => break,
                r = faults.changed() => if r.is_err() { break },
            }
            let f = faults.borrow_and_update().clone();
            match f {
                Some(f) if !was => {
                    let kind = match f {
                        DriverFault::Stopped => HealthKind::Degraded,
                        _ => HealthKind::Lost,
                    };
                    stats.health.push(&clock, "platform", kind, f.to_string());
                    was = true;
                }
                // Cleared by $HOME: recovered once homed (the platform task says so).
                None if was => was = false,
                _ => {}
            }
        }
    })
}

/// Feedback counted and shown in the status line; its FK pose recorded as truth in the camera
/// frame (truth.csv) when the mount is known.
fn spawn_truth(
    p: &dyn Platform,
    mut stop: watch::Receiver<bool>,
    stats: Arc<Stats>,
    mount: Option<Pose>,
    rec: RecordTx,
) -> JoinHandle<()> {
    let mut fbw = p.feedback_watch();
    tokio::spawn(async move {
        loop {
            tokio::select! {
                biased;
                _ = stop.changed() => break,
                r = fbw.changed() => if r.is_err() { break },
            }
            let Some(f) = *fbw.borrow_and_update() else {
                continue;
            };
            stats.feedback.fetch_add(1, Ordering::Relaxed);
            let state = format!("{:?}", f.state).to_uppercase();
            *lock(&stats.platform) = state.clone();
            if let Some(tx) = &rec {
                let _ = tx.send(Record::Platform(
                    crhf_runs::mcap_export::platform_csv::PlatformRow {
                        t_s: q6(f.t_s),
                        state,
                        legs_m: f.legs_m,
                        fk: f.pose.map(|p| p.isometry()),
                    },
                ));
            }
            if let (Some(p), Some(m), Some(tx)) = (f.pose, mount, &rec) {
                let _ = tx.send(Record::Truth(q6(f.t_s), tag_in_camera(&m, &p)));
            }
        }
    })
}

/// A profile to fly and how.
struct Flight<'a> {
    profile: &'a Profile,
    rate_hz: f64,
    /// Told "profile flown" at the end (`end_with_profile`).
    end_tx: Option<&'a tokio::sync::mpsc::UnboundedSender<String>>,
}

/// How a flight ended.
enum FlightEnd {
    /// The profile ran to its end.
    Flown,
    /// The devices were stopped first.
    Stopped,
    /// A fault or error stopped it (after `$STOP`, or before it began).
    Fault(String),
}

/// Home, then command the profile at its rate to the end (or until stopped, or a fault).
async fn fly_profile(
    p: &mut dyn Platform,
    flight: Flight<'_>,
    stop: &mut watch::Receiver<bool>,
    stats: &Stats,
    clock: &SharedClock,
) -> FlightEnd {
    let prof = flight.profile;
    if let Err(e) = p.home().await {
        tracing::error!("platform: cannot home before the profile: {e}");
        return FlightEnd::Fault(e.to_string());
    }
    tracing::info!(
        "flying profile {:?} ({:.1} s)",
        prof.name(),
        prof.duration()
    );
    let mut tick = tokio::time::interval(Duration::from_secs_f64(1.0 / flight.rate_hz));
    tick.set_missed_tick_behavior(tokio::time::MissedTickBehavior::Skip);
    let t_mono = tokio::time::Instant::now();
    let mut resends = ResendWatch::new(p.resent());
    loop {
        tokio::select! {
            biased;
            _ = stop.changed() => return FlightEnd::Stopped,
            _ = tick.tick() => {}
        }
        let now = clock.now_s();
        // Profile time runs on the monotonic timer, not the run clock: a step of the run clock
        // must not make the platform jump along the profile (the guard still judges each command
        // at its run-clock time).
        let t = t_mono.elapsed().as_secs_f64().min(prof.duration());
        if let Err(e) = p.command(now, &prof.sample(t)).await {
            tracing::error!("platform: profile stopped at t = {t:.2} s: {e}");
            let _ = p.stop().await;
            return FlightEnd::Fault(e.to_string());
        }
        resends.check(p.resent(), stats, clock);
        if t >= prof.duration() {
            tracing::info!("profile {:?} flown", prof.name());
            if let Some(tx) = flight.end_tx {
                let _ = tx.send("profile flown".into());
            }
            return FlightEnd::Flown;
        }
    }
}

/// Commands re-sent (NAK CHECKSUM or no ACK) are a degradation until one goes through first time.
struct ResendWatch {
    resent: u64,
    resending: bool,
}

impl ResendWatch {
    fn new(resent: u64) -> Self {
        ResendWatch {
            resent,
            resending: false,
        }
    }

    fn check(&mut self, n: u64, stats: &Stats, clock: &SharedClock) {
        if n > self.resent {
            stats.health.push(
                clock,
                "platform",
                HealthKind::Degraded,
                format!(
                    "{} command re-send(s) (NAK CHECKSUM or no ACK)",
                    n - self.resent
                ),
            );
            self.resent = n;
            self.resending = true;
        } else if self.resending {
            stats.health.push(
                clock,
                "platform",
                HealthKind::Recovered,
                "commands acknowledged first time again".into(),
            );
            self.resending = false;
        }
    }
}

fn disconnected(p: &dyn Platform) -> bool {
    matches!(p.fault(), Some(DriverFault::Disconnected(_)))
}

/// The profile stopped on a fault and nothing more of it is commanded; `$STOP` went out. Home
/// once the controller answers again (a feedback stall may outlast the first attempts), unless
/// it is gone; the estimator and the feed go on meanwhile.
async fn home_after_fault(
    p: &mut dyn Platform,
    stop: &mut watch::Receiver<bool>,
    stats: &Stats,
    clock: &SharedClock,
) {
    let mut attempts = 0u32;
    loop {
        attempts += 1;
        if disconnected(p) {
            stats.health.push(
                clock,
                "platform",
                HealthKind::Recovered,
                "profile abandoned, nothing more commanded (controller gone)".into(),
            );
            return;
        }
        match p.home().await {
            Ok(()) => {
                stats.health.push(
                    clock,
                    "platform",
                    HealthKind::Recovered,
                    format!("profile abandoned, platform stopped and homed (attempt {attempts})"),
                );
                return;
            }
            Err(e) => {
                tracing::warn!("platform: homing after the fault failed (attempt {attempts}): {e}")
            }
        }
        tokio::select! {
            biased;
            _ = stop.wait_for(|s| *s) => return,
            _ = tokio::time::sleep(Duration::from_millis(300)) => {}
        }
    }
}

/// Hold home until asked to stop (unless the controller is gone), then home: whether it homed.
async fn hold_then_home(p: &mut dyn Platform, stop: &mut watch::Receiver<bool>) -> bool {
    if !disconnected(p) {
        let _ = stop.wait_for(|s| *s).await;
    }
    match p.home().await {
        Ok(()) => {
            tracing::info!("platform homed");
            true
        }
        Err(e) => {
            tracing::error!("platform: homing failed: {e}");
            false
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crhf_clock::MockClock;
    use crhf_devices::DeviceErrorKind;
    use crhf_platform::stewart::PlatformPose;
    use std::sync::Mutex;

    /// A platform that logs what it is asked and fails the `fail_at`-th command with a fault.
    struct FakePlatform {
        log: Arc<Mutex<Vec<String>>>,
        commands: usize,
        fail_at: Option<usize>,
        fault_tx: Arc<watch::Sender<Option<DriverFault>>>,
        fb_tx: watch::Sender<Option<PlatformFeedback>>,
    }

    impl FakePlatform {
        fn new(fail_at: Option<usize>) -> (Self, Arc<Mutex<Vec<String>>>) {
            let log = Arc::new(Mutex::new(Vec::new()));
            let p = FakePlatform {
                log: log.clone(),
                commands: 0,
                fail_at,
                fault_tx: Arc::new(watch::channel(None).0),
                fb_tx: watch::channel(None).0,
            };
            (p, log)
        }
        fn note(&self, what: &str) {
            self.log.lock().unwrap().push(what.to_string());
        }
    }

    impl PlatformController for FakePlatform {
        fn device(&self) -> &str {
            "fake"
        }
        fn command(
            &mut self,
            _t_s: f64,
            _target: &PlatformPose,
        ) -> BoxFuture<'_, Result<(), DeviceError>> {
            self.commands += 1;
            let fail = self.fail_at == Some(self.commands);
            self.note(if fail { "command (fails)" } else { "command" });
            if fail {
                self.fault_tx
                    .send_replace(Some(DriverFault::Watchdog { silent_ms: 300 }));
            }
            Box::pin(async move {
                if fail {
                    Err(DeviceError::new("fake", DeviceErrorKind::Fault, "watchdog"))
                } else {
                    Ok(())
                }
            })
        }
        fn home(&mut self) -> BoxFuture<'_, Result<(), DeviceError>> {
            self.note("home");
            // Homing takes a while; it clears a latched fault once there, as the driver does.
            let fault = self.fault_tx.clone();
            Box::pin(async move {
                tokio::time::sleep(Duration::from_millis(50)).await;
                fault.send_replace(None);
                Ok(())
            })
        }
        fn stop(&mut self) -> BoxFuture<'_, Result<(), DeviceError>> {
            self.note("stop");
            Box::pin(async { Ok(()) })
        }
        fn feedback(&self) -> Option<PlatformFeedback> {
            None
        }
    }

    impl Platform for FakePlatform {
        fn fault(&self) -> Option<DriverFault> {
            self.fault_tx.borrow().clone()
        }
        fn fault_watch(&self) -> watch::Receiver<Option<DriverFault>> {
            self.fault_tx.subscribe()
        }
        fn feedback_watch(&self) -> watch::Receiver<Option<PlatformFeedback>> {
            self.fb_tx.subscribe()
        }
        fn resent(&self) -> u64 {
            0
        }
        fn stop_timings(&self) -> Vec<StopTiming> {
            Vec::new()
        }
        fn shutdown(self: Box<Self>) -> BoxFuture<'static, Result<(), DeviceError>> {
            self.note("shutdown");
            Box::pin(async { Ok(()) })
        }
    }

    fn short_profile() -> Profile {
        Profile::from_toml(
            "name = \"short\"\n[[segment]]\nkind = \"hold\"\nduration_s = 0.1\n",
            std::path::Path::new("."),
            "test",
        )
        .unwrap()
    }

    /// Run the stage on a fake failing its `fail_at`-th command, flying the short profile; stop
    /// the devices once the profile ended (or 0.4 s passed); the outcome, the log, the health.
    fn fly(
        fail_at: Option<usize>,
    ) -> (
        PlatformOutcome,
        Vec<String>,
        Vec<crate::health::HealthEvent>,
    ) {
        let rt = crate::runtime().unwrap();
        let (p, log) = FakePlatform::new(fail_at);
        let stats = Arc::new(Stats::default());
        let (stop_tx, stop) = watch::channel(false);
        let (end_tx, mut end_rx) = tokio::sync::mpsc::unbounded_channel();
        let clock: SharedClock = Arc::new(MockClock::new(0.0));
        let outcome = rt.block_on(async {
            let task = spawn(
                Box::new(p),
                PlatformPlan {
                    profile: Some(short_profile()),
                    command_rate_hz: 50.0,
                    camera_from_home: None,
                    end_with_profile: true,
                },
                PlatformLinks {
                    stop,
                    end_tx,
                    stats: stats.clone(),
                    clock,
                    rec: None,
                },
            );
            let ended = tokio::time::timeout(Duration::from_millis(400), end_rx.recv()).await;
            let _ = stop_tx.send(true);
            let outcome = tokio::time::timeout(Duration::from_secs(5), task)
                .await
                .expect("the platform stage ends once stopped")
                .unwrap();
            (outcome, ended.ok().flatten())
        });
        let (outcome, ended) = outcome;
        assert_eq!(
            ended.is_some(),
            fail_at.is_none(),
            "\"profile flown\" only when it was: {ended:?}"
        );
        let log = log.lock().unwrap().clone();
        (outcome, log, stats.health.events())
    }

    #[test]
    fn the_platform_is_homed_before_the_profile_and_at_the_end() {
        let (o, log, health) = fly(None);
        assert_eq!(o.completed, Some(true));
        assert_eq!((o.fault, o.homed), (None, true));
        assert_eq!(log[0], "home", "{log:?}");
        let commands = log.iter().filter(|l| *l == "command").count();
        // 0.1 s at 50 Hz: about six (fewer if a loaded host skips ticks).
        assert!((2..=12).contains(&commands), "{commands} commands: {log:?}");
        assert_eq!(&log[log.len() - 2..], ["home", "shutdown"], "{log:?}");
        assert!(!log.contains(&"stop".to_string()), "{log:?}");
        assert!(health.is_empty(), "{health:?}");
    }

    #[test]
    fn a_fault_stops_the_platform_then_it_is_homed_again() {
        let (o, log, health) = fly(Some(3));
        assert_eq!(o.completed, Some(false));
        assert!(o.fault.as_deref().unwrap().contains("watchdog"), "{o:?}");
        assert!(o.homed);
        assert_eq!(
            log,
            [
                "home",
                "command",
                "command",
                "command (fails)",
                "stop",
                "home",
                "home",
                "shutdown"
            ],
            "stopped right after the failing command, nothing commanded after it"
        );
        let lines: Vec<String> = health
            .iter()
            .map(|e| format!("{} {} {}", e.source, e.kind.name(), e.detail))
            .collect();
        assert!(
            lines
                .iter()
                .any(|l| l.starts_with("platform lost watchdog")),
            "{lines:?}"
        );
        assert!(
            lines.iter().any(|l| l
                == "platform recovered profile abandoned, platform stopped and homed (attempt 1)"),
            "{lines:?}"
        );
    }
}
