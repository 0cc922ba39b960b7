//! Simulated ToF sensors on a PTY: Benewake 9-byte frames or ASCII millimetre lines at the sensor's
//! rate, ranges from the shared world with noise, dropouts, outliers, and injected faults. No paper equations.

use crate::device_state::MockWorld;
use crate::pty::{Pty, UartTx};
use crhf_clock::{Clock, MonotonicClock};
use rand::rngs::StdRng;
use rand::{Rng, SeedableRng};
use rand_distr::{Distribution, Normal};
use std::io;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::mpsc;
use std::sync::{Arc, Mutex};
use std::thread::JoinHandle;
use std::time::{Duration, Instant};

/// What the simulated sensor prints.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum TofWire {
    /// Benewake 9-byte frames; `mm` selects millimetre output (else cm).
    Benewake {
        /// Millimetre output (the `5A 05 05 06` setting) instead of centimetres.
        mm: bool,
        /// Signal strength reported for a good return whose world gives none
        /// (`MockWorld::tof_return`).
        strength: u16,
        /// The model's maximum range (m): beyond it the sensor reports its maximum.
        max_range_m: f64,
    },
    /// ASCII millimetre lines (`1234\r\n`); no return prints nothing.
    Ascii,
}

/// Settings of one simulated sensor.
#[derive(Debug, Clone, PartialEq)]
pub struct TofMockConfig {
    /// Sensor number 1..=4 (which range of the world it reads).
    pub sensor: u8,
    /// Wire protocol.
    pub wire: TofWire,
    /// Output rate (Hz): TFmini 100 by default.
    pub rate_hz: f64,
    /// Gaussian range noise σ (m).
    pub noise_sigma_m: f64,
    /// Probability that a reading is a dropout (weak frame / missing line).
    pub dropout_prob: f64,
    /// Probability that a reading is an outlier (uniform over the range).
    pub outlier_prob: f64,
    /// Line rate (baud).
    pub baud: u32,
    /// Largest write fragment (bytes).
    pub max_fragment: usize,
    /// Random seed.
    pub seed: u64,
}

impl TofMockConfig {
    /// A TFmini-like Benewake sensor in cm at 100 Hz, no noise.
    pub fn benewake(sensor: u8) -> Self {
        TofMockConfig {
            sensor,
            wire: TofWire::Benewake {
                mm: false,
                strength: 800,
                max_range_m: 12.0,
            },
            rate_hz: 100.0,
            noise_sigma_m: 0.0,
            dropout_prob: 0.0,
            outlier_prob: 0.0,
            baud: 115_200,
            max_fragment: 5,
            seed: sensor as u64,
        }
    }

    /// A VL53L1X bridge printing millimetres at 50 Hz, no noise.
    pub fn ascii(sensor: u8) -> Self {
        TofMockConfig {
            wire: TofWire::Ascii,
            rate_hz: 50.0,
            ..Self::benewake(sensor)
        }
    }
}

/// Faults to inject.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum TofFault {
    /// This many garbage bytes (never a Benewake header byte 0x59/0x5A, never a line feed).
    GarbageBurst(usize),
    /// The next this-many frames go out with a wrong checksum (Benewake) or a letter in the digits (ASCII).
    BadChecksum(usize),
    /// Random bytes of any value at the line rate for this long (a sensor at the wrong baud).
    WrongBaud(Duration),
    /// Nothing at all for this long.
    Silence(Duration),
    /// End any silence or wrong-baud period now.
    Resume,
    /// Close the port for good (cable pulled).
    Disconnect,
    /// Unplug for this long, then plug back in: the PTY is closed (the driver's port hangs up),
    /// the stable link (if any) removed, and after the pause a fresh PTY is opened and the link
    /// re-pointed at it, as udev does for a USB adapter that comes back.
    Replug(Duration),
}

/// What the sensor has sent, for tests to compare with what the driver counted.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct TofMockStats {
    /// Good frames (or lines) sent.
    pub frames_sent: u64,
    /// Of which invalid readings (weak frames; ASCII has none).
    pub invalid_sent: u64,
    /// Frames sent with a bad checksum (or spoilt lines).
    pub bad_checksum_sent: u64,
    /// Garbage bytes sent by bursts.
    pub garbage_bytes_sent: u64,
    /// Random bytes sent while at the wrong baud.
    pub noise_bytes_sent: u64,
    /// Command frames received and answered.
    pub commands_answered: u64,
    /// Current output rate (Hz), after any frame-rate command.
    pub rate_hz: f64,
    /// Whether the output is in mm (after any format command).
    pub mm: bool,
    /// Distance field of the last good frame sent (raw counts, or mm for ASCII).
    pub last_raw: Option<u16>,
    /// True while silent.
    pub silent: bool,
    /// True once disconnected.
    pub disconnected: bool,
    /// True while unplugged by [`TofFault::Replug`].
    pub unplugged: bool,
    /// Times plugged back in.
    pub replugs: u64,
}

/// A running simulated sensor. Dropping it stops the thread and closes the PTY.
pub struct TofMock {
    path: String,
    link: Option<std::path::PathBuf>,
    faults: mpsc::Sender<TofFault>,
    stats: Arc<Mutex<TofMockStats>>,
    stop: Arc<AtomicBool>,
    thread: Option<JoinHandle<()>>,
}

impl std::fmt::Debug for TofMock {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("TofMock").field("path", &self.path).finish()
    }
}

impl TofMock {
    /// Start a sensor on a fresh PTY; `clock` is world time (one epoch for every mock of a bench).
    pub fn spawn(
        cfg: TofMockConfig,
        world: Arc<dyn MockWorld>,
        clock: MonotonicClock,
    ) -> io::Result<TofMock> {
        TofMock::spawn_at(cfg, world, clock, None)
    }

    /// Start a sensor on a fresh PTY reachable at the stable path `link` (a symlink to the PTY
    /// slave, replaced if it exists), so a driver can reopen the same path after a
    /// [`TofFault::Replug`]. `None`: the bare `/dev/pts/N` path, as [`TofMock::spawn`].
    pub fn spawn_at(
        cfg: TofMockConfig,
        world: Arc<dyn MockWorld>,
        clock: MonotonicClock,
        link: Option<std::path::PathBuf>,
    ) -> io::Result<TofMock> {
        if !(cfg.rate_hz.is_finite() && cfg.rate_hz > 0.0) {
            return Err(io::Error::new(
                io::ErrorKind::InvalidInput,
                "rate_hz must be positive",
            ));
        }
        let pty = Pty::open()?;
        let path = match &link {
            Some(l) => {
                point_link(l, pty.path())?;
                l.to_string_lossy().into_owned()
            }
            None => pty.path().to_string(),
        };
        let (tx, rx) = mpsc::channel();
        let stats = Arc::new(Mutex::new(TofMockStats {
            rate_hz: cfg.rate_hz,
            mm: matches!(cfg.wire, TofWire::Benewake { mm: true, .. }),
            ..Default::default()
        }));
        let stop = Arc::new(AtomicBool::new(false));
        let thread = {
            let (stats, stop, link) = (stats.clone(), stop.clone(), link.clone());
            std::thread::Builder::new()
                .name(format!("tof-mock-{}", cfg.sensor))
                .spawn(move || run(cfg, pty, link, world, clock, rx, stats, stop))?
        };
        Ok(TofMock {
            path,
            link,
            faults: tx,
            stats,
            stop,
            thread: Some(thread),
        })
    }

    /// The port to open: `serial:{path}:115200` (the stable link when spawned with one).
    pub fn path(&self) -> &str {
        &self.path
    }

    /// Inject a fault.
    pub fn inject(&self, f: TofFault) {
        let _ = self.faults.send(f);
    }

    /// What was sent so far.
    pub fn stats(&self) -> TofMockStats {
        self.stats.lock().unwrap_or_else(|p| p.into_inner()).clone()
    }
}

impl Drop for TofMock {
    fn drop(&mut self) {
        self.stop.store(true, Ordering::SeqCst);
        if let Some(t) = self.thread.take() {
            let _ = t.join();
        }
        if let Some(l) = &self.link {
            let _ = std::fs::remove_file(l);
        }
    }
}

/// Point the symlink `link` at `target`, replacing whatever is there.
fn point_link(link: &std::path::Path, target: &str) -> io::Result<()> {
    match std::fs::remove_file(link) {
        Ok(()) => {}
        Err(e) if e.kind() == io::ErrorKind::NotFound => {}
        Err(e) => return Err(e),
    }
    std::os::unix::fs::symlink(target, link)
}

fn benewake_bytes(dist: u16, strength: u16, temp: u16, corrupt: bool) -> [u8; 9] {
    let d = dist.to_le_bytes();
    let s = strength.to_le_bytes();
    let t = temp.to_le_bytes();
    let mut b = [0x59, 0x59, d[0], d[1], s[0], s[1], t[0], t[1], 0];
    let sum = b[..8].iter().fold(0u8, |a, x| a.wrapping_add(*x));
    b[8] = if corrupt { sum.wrapping_add(1) } else { sum };
    b
}

/// Answer a Benewake command frame the way the firmware does; returns the reply bytes.
fn answer_command(frame: &[u8], rate_hz: &mut f64, mm: &mut bool) -> Option<Vec<u8>> {
    let id = frame[2];
    let payload = &frame[3..frame.len() - 1];
    match (id, payload) {
        (0x03, [lo, hi]) => {
            let hz = u16::from_le_bytes([*lo, *hi]);
            if hz > 0 {
                *rate_hz = hz as f64;
            }
            Some(frame.to_vec())
        }
        (0x05, [fmt]) => {
            match fmt {
                0x01 => *mm = false,
                0x06 => *mm = true,
                _ => {}
            }
            Some(frame.to_vec())
        }
        (0x11, []) => Some(vec![0x5A, 0x05, 0x11, 0x00, 0x70]),
        _ => None,
    }
}

/// Pull complete `5A LEN …` frames with good checksums out of `input`, dropping anything else.
fn take_commands(input: &mut Vec<u8>) -> Vec<Vec<u8>> {
    let mut out = vec![];
    loop {
        let Some(start) = input.iter().position(|b| *b == 0x5A) else {
            input.clear();
            return out;
        };
        input.drain(..start);
        if input.len() < 2 {
            return out;
        }
        let len = input[1] as usize;
        if !(4..=16).contains(&len) {
            input.drain(..1);
            continue;
        }
        if input.len() < len {
            return out;
        }
        let sum = input[..len - 1].iter().fold(0u8, |a, x| a.wrapping_add(*x));
        if sum == input[len - 1] {
            out.push(input[..len].to_vec());
            input.drain(..len);
        } else {
            input.drain(..1);
        }
    }
}

fn garbage_byte(rng: &mut StdRng, wire: &TofWire) -> u8 {
    loop {
        let b: u8 = rng.gen();
        let bad = match wire {
            TofWire::Benewake { .. } => b == 0x59 || b == 0x5A,
            TofWire::Ascii => b == b'\n',
        };
        if !bad {
            return b;
        }
    }
}

#[allow(clippy::too_many_arguments)]
fn run(
    cfg: TofMockConfig,
    pty: Pty,
    link: Option<std::path::PathBuf>,
    world: Arc<dyn MockWorld>,
    clock: MonotonicClock,
    faults: mpsc::Receiver<TofFault>,
    stats: Arc<Mutex<TofMockStats>>,
    stop: Arc<AtomicBool>,
) {
    let mut rng = StdRng::seed_from_u64(cfg.seed);
    let mut tx = UartTx::new(cfg.baud, cfg.max_fragment, cfg.seed ^ 0x5eed);
    let noise = Normal::new(0.0, cfg.noise_sigma_m.max(0.0)).ok();
    let mut rate_hz = cfg.rate_hz;
    let mut mm = matches!(cfg.wire, TofWire::Benewake { mm: true, .. });
    let mut next_frame = Instant::now();
    let mut silent_until: Option<Instant> = None;
    let mut noisy_until: Option<Instant> = None;
    let mut corrupt_left = 0usize;
    let mut input = Vec::new();
    let st = |f: &mut dyn FnMut(&mut TofMockStats)| {
        f(&mut stats.lock().unwrap_or_else(|p| p.into_inner()))
    };
    let mut pty = Some(pty);
    let mut unplugged_until: Option<Instant> = None;
    while !stop.load(Ordering::SeqCst) {
        let now = Instant::now();
        if let Some(back) = unplugged_until {
            if now < back {
                std::thread::sleep(Duration::from_millis(1));
                continue;
            }
            // Plugged back in: a new PTY behind the same stable path.
            let Ok(p) = Pty::open() else { return };
            if let Some(l) = &link {
                if point_link(l, p.path()).is_err() {
                    return;
                }
            }
            pty = Some(p);
            unplugged_until = None;
            tx.clear();
            input.clear();
            next_frame = now;
            st(&mut |s| {
                s.unplugged = false;
                s.replugs += 1;
            });
        }
        let Some(port) = pty.as_mut() else { return };
        while let Ok(f) = faults.try_recv() {
            match f {
                TofFault::GarbageBurst(n) => {
                    let g: Vec<u8> = (0..n).map(|_| garbage_byte(&mut rng, &cfg.wire)).collect();
                    tx.queue(&g);
                    st(&mut |s| s.garbage_bytes_sent += n as u64);
                }
                TofFault::BadChecksum(n) => corrupt_left += n,
                TofFault::WrongBaud(d) => noisy_until = Some(now + d),
                TofFault::Silence(d) => {
                    silent_until = Some(now + d);
                    st(&mut |s| s.silent = true);
                }
                TofFault::Resume => {
                    if silent_until.is_some() {
                        silent_until = Some(now);
                    }
                    noisy_until = None;
                }
                TofFault::Disconnect => {
                    st(&mut |s| s.disconnected = true);
                    return; // dropping the PTY hangs up the driver's side
                }
                TofFault::Replug(d) => {
                    // The link goes first (udev removes the node), then the line hangs up.
                    if let Some(l) = &link {
                        let _ = std::fs::remove_file(l);
                    }
                    unplugged_until = Some(now + d);
                    st(&mut |s| s.unplugged = true);
                }
            }
        }
        if unplugged_until.is_some() {
            pty = None;
            continue;
        }
        if let Ok(n) = port.read_available(&mut input) {
            if n > 0 && matches!(cfg.wire, TofWire::Benewake { .. }) {
                for cmd in take_commands(&mut input) {
                    if let Some(reply) = answer_command(&cmd, &mut rate_hz, &mut mm) {
                        tx.queue(&reply);
                        st(&mut |s| {
                            s.commands_answered += 1;
                            s.rate_hz = rate_hz;
                            s.mm = mm;
                        });
                    }
                }
            }
        }
        let silent = silent_until.is_some_and(|t| now < t);
        if !silent && silent_until.take().is_some() {
            st(&mut |s| s.silent = false);
            next_frame = now;
        }
        if now >= next_frame {
            next_frame += Duration::from_secs_f64(1.0 / rate_hz);
            if now > next_frame + Duration::from_millis(50) {
                next_frame = now; // fell far behind (machine busy): do not burst to catch up
            }
            if silent {
                // nothing
            } else if noisy_until.is_some_and(|t| now < t) {
                let n = (cfg.baud as f64 / 10.0 / rate_hz) as usize;
                let noise_bytes: Vec<u8> = (0..n).map(|_| rng.gen()).collect();
                tx.queue(&noise_bytes);
                st(&mut |s| s.noise_bytes_sent += n as u64);
            } else {
                emit_reading(
                    &cfg,
                    &world,
                    &clock,
                    &mut rng,
                    noise.as_ref(),
                    mm,
                    &mut corrupt_left,
                    &mut tx,
                    &stats,
                );
            }
        }
        if tx.pump(port).is_err() {
            return; // the PTY itself failed: nothing more to simulate
        }
        std::thread::sleep(Duration::from_micros(500));
    }
}

#[allow(clippy::too_many_arguments)]
fn emit_reading(
    cfg: &TofMockConfig,
    world: &Arc<dyn MockWorld>,
    clock: &MonotonicClock,
    rng: &mut StdRng,
    noise: Option<&Normal<f64>>,
    mm: bool,
    corrupt_left: &mut usize,
    tx: &mut UartTx,
    stats: &Arc<Mutex<TofMockStats>>,
) {
    let t = clock.now_s();
    let ret = world.tof_return(cfg.sensor, t);
    let truth = ret.map(|r| r.range_m);
    let dropout = rng.gen::<f64>() < cfg.dropout_prob;
    let outlier = rng.gen::<f64>() < cfg.outlier_prob;
    let corrupt = *corrupt_left > 0;
    if corrupt {
        *corrupt_left -= 1;
    }
    let mut s = stats.lock().unwrap_or_else(|p| p.into_inner());
    match cfg.wire {
        TofWire::Benewake {
            strength,
            max_range_m,
            ..
        } => {
            let unit = if mm { 0.001 } else { 0.01 };
            let (dist, strength) = match truth {
                _ if dropout => (0xFFFF, 20),
                None => (0xFFFF, 10),
                Some(d) => {
                    let d = if outlier {
                        rng.gen_range(0.1..max_range_m)
                    } else {
                        d + noise.map(|n| n.sample(rng)).unwrap_or(0.0)
                    };
                    let d = d.clamp(0.0, max_range_m);
                    // The world's strength for its return where it models one (a weak return
                    // goes out as it is: the driver's floor judges it), else the configured one.
                    let strength = ret.and_then(|r| r.strength).unwrap_or(strength);
                    (((d / unit).round() as u32).min(0xFFF0) as u16, strength)
                }
            };
            // 25 °C as the TFmini Plus encodes it: (T + 256) · 8.
            let frame = benewake_bytes(dist, strength, (25 + 256) * 8, corrupt);
            tx.queue(&frame);
            if corrupt {
                s.bad_checksum_sent += 1;
            } else {
                s.frames_sent += 1;
                s.last_raw = Some(dist);
                if dist == 0xFFFF {
                    s.invalid_sent += 1;
                }
            }
        }
        TofWire::Ascii => {
            let Some(d) = truth else { return };
            if dropout {
                return;
            }
            let d = if outlier {
                rng.gen_range(0.05..4.0)
            } else {
                d + noise.map(|n| n.sample(rng)).unwrap_or(0.0)
            };
            let v = (d * 1000.0).round().max(0.0) as u32;
            let line = if corrupt {
                format!("{v}x\r\n")
            } else {
                format!("{v}\r\n")
            };
            tx.queue(line.as_bytes());
            if corrupt {
                s.bad_checksum_sent += 1;
            } else {
                s.frames_sent += 1;
                s.last_raw = Some(v.min(u16::MAX as u32) as u16);
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn command_parser_answers_the_manuals_frames() {
        let mut input = vec![
            0x00, 0x5A, 0x06, 0x03, 0x32, 0x00, 0x95, 0x5A, 0x05, 0x05, 0x06, 0x6A, 0x5A, 0x04,
            0x11, 0x6F,
        ];
        let cmds = take_commands(&mut input);
        assert_eq!(cmds.len(), 3);
        let (mut hz, mut mm) = (100.0, false);
        assert_eq!(
            answer_command(&cmds[0], &mut hz, &mut mm),
            Some(cmds[0].clone())
        );
        assert_eq!(hz, 50.0);
        answer_command(&cmds[1], &mut hz, &mut mm);
        assert!(mm);
        assert_eq!(
            answer_command(&cmds[2], &mut hz, &mut mm),
            Some(vec![0x5A, 0x05, 0x11, 0x00, 0x70])
        );
    }

    /// Read from `path` for `for_ms`, returning the bytes (or the error that ended the read).
    fn read_for(path: &std::path::Path, for_ms: u64) -> Result<Vec<u8>, String> {
        use std::io::Read;
        let mut port = serialport::new(path.to_string_lossy(), 115_200)
            .timeout(Duration::from_millis(20))
            .open_native()
            .map_err(|e| e.to_string())?;
        let (mut got, mut buf) = (Vec::new(), [0u8; 256]);
        let t0 = Instant::now();
        while t0.elapsed() < Duration::from_millis(for_ms) {
            match port.read(&mut buf) {
                Ok(0) => return Err("end of stream".into()),
                Ok(n) => got.extend_from_slice(&buf[..n]),
                Err(e) if e.kind() == io::ErrorKind::TimedOut => {}
                Err(e) => return Err(e.to_string()),
            }
        }
        Ok(got)
    }

    #[test]
    fn replug_drops_the_port_and_brings_it_back_at_the_same_path() {
        let dir = std::env::temp_dir().join(format!("crhf-tof-replug-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let link = dir.join("tof1");
        let world = crate::device_state::SharedWorld::with_ranges([Some(1.5), None, None, None]);
        let mock = TofMock::spawn_at(
            TofMockConfig::benewake(1),
            world,
            MonotonicClock::new(),
            Some(link.clone()),
        )
        .unwrap();
        assert_eq!(mock.path(), link.to_string_lossy());
        assert!(std::fs::read_link(&link).is_ok());
        // Frames through the stable path: 150 cm.
        let got = read_for(&link, 100).unwrap();
        let frame = got
            .windows(9)
            .find(|w| w[0] == 0x59 && w[1] == 0x59)
            .unwrap();
        assert_eq!(u16::from_le_bytes([frame[2], frame[3]]), 150);
        // Unplugged: the open port hangs up and the path is gone …
        let mut port = serialport::new(link.to_string_lossy(), 115_200)
            .timeout(Duration::from_millis(20))
            .open_native()
            .unwrap();
        mock.inject(TofFault::Replug(Duration::from_millis(300)));
        std::thread::sleep(Duration::from_millis(50));
        assert!(mock.stats().unplugged);
        assert!(
            std::fs::symlink_metadata(&link).is_err(),
            "link still there"
        );
        let mut buf = [0u8; 64];
        let mut hung_up = false;
        let t0 = Instant::now();
        while t0.elapsed() < Duration::from_millis(200) && !hung_up {
            use std::io::Read;
            hung_up = match port.read(&mut buf) {
                Ok(0) => true,
                Ok(_) => false,
                Err(e) => e.kind() != io::ErrorKind::TimedOut,
            };
        }
        assert!(hung_up, "the driver's side did not see the hang-up");
        // … and back, behind the same path, on a fresh PTY, sending frames again.
        std::thread::sleep(Duration::from_millis(350));
        let s = mock.stats();
        assert!(!s.unplugged && s.replugs == 1, "{s:?}");
        assert!(std::fs::read_link(&link).is_ok());
        let got = read_for(&link, 100).unwrap();
        assert!(
            got.windows(2).any(|w| w == [0x59, 0x59]),
            "no frames after replug"
        );
        drop(mock);
        assert!(
            std::fs::symlink_metadata(&link).is_err(),
            "link left behind"
        );
        let _ = std::fs::remove_dir_all(&dir);
    }

    #[test]
    fn frame_bytes_by_hand() {
        // 150 cm, strength 800 (0x0320), 25 °C = 2248 (0x08C8).
        let b = benewake_bytes(150, 800, 2248, false);
        assert_eq!(b[..8], [0x59, 0x59, 0x96, 0x00, 0x20, 0x03, 0xC8, 0x08]);
        let sum: u32 = b[..8].iter().map(|x| *x as u32).sum();
        assert_eq!(b[8] as u32, sum & 0xFF);
        assert_ne!(benewake_bytes(150, 800, 2248, true)[8], b[8]);
    }
}
