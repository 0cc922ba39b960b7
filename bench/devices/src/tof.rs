//! ToF range-sensor driver: owns its serial port, decodes Benewake or ASCII-mm frames, stamps each
//! reading with its arrival time, counts everything, and reports NoData after 200 ms without a valid reading.
//! No paper equations.

use super::ascii_mm::{AsciiInterpretation, AsciiMmCodec};
use super::benewake::{
    BenewakeCodec, BenewakeInterpretation, BenewakeItem, CommandFrame, DistanceUnit,
};
use super::{open_serial, DeviceError, DeviceErrorKind, RangeReading, RangeSource, RangeStatus};
use bytes::BytesMut;
use crhf_bridge::address::Address;
use crhf_clock::SharedClock;
use futures::future::BoxFuture;
use std::collections::VecDeque;
use std::time::Duration;
use tokio::io::{AsyncRead, AsyncReadExt, AsyncWrite, AsyncWriteExt};
use tokio::time::Instant;
use tokio_util::codec::Decoder;

/// Which wire protocol the sensor speaks; in config files `benewake` (the default) or `ascii`.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Default, serde::Deserialize)]
#[serde(try_from = "String")]
pub enum TofProtocol {
    /// Benewake 9-byte frames (TFmini, TFmini-S, TFmini Plus, TF-Luna).
    #[default]
    Benewake,
    /// ASCII millimetre lines.
    Ascii,
}

impl TryFrom<String> for TofProtocol {
    type Error = String;
    fn try_from(s: String) -> Result<Self, String> {
        s.parse()
    }
}

impl std::fmt::Display for TofProtocol {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(match self {
            TofProtocol::Benewake => "benewake",
            TofProtocol::Ascii => "ascii",
        })
    }
}

impl std::str::FromStr for TofProtocol {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, String> {
        match s {
            "benewake" => Ok(TofProtocol::Benewake),
            "ascii" => Ok(TofProtocol::Ascii),
            other => Err(format!(
                "unknown ToF protocol {other:?} (benewake or ascii)"
            )),
        }
    }
}

/// A Benewake model: sets the maximum range.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum BenewakeModel {
    /// TFmini: 12 m.
    TfMini,
    /// TFmini-S: 12 m.
    TfMiniS,
    /// TFmini Plus: 12 m.
    TfMiniPlus,
    /// TF-Luna: 8 m.
    TfLuna,
}

impl BenewakeModel {
    /// The model's maximum range (m).
    pub fn max_range_m(self) -> f64 {
        match self {
            BenewakeModel::TfLuna => 8.0,
            _ => 12.0,
        }
    }
}

/// Driver settings for one sensor.
#[derive(Debug, Clone, PartialEq)]
pub struct TofConfig {
    /// Sensor number 1..=4 (the rig's order).
    pub sensor: u8,
    /// Wire protocol.
    pub protocol: TofProtocol,
    /// Benewake output unit (cm by default).
    pub unit: DistanceUnit,
    /// Benewake strength floor (100 by default).
    pub strength_floor: u16,
    /// Readings at or beyond this are out of range (m).
    pub max_range_m: f64,
    /// NoData after this long without a valid reading.
    pub no_data_timeout: Duration,
    /// Benewake command frames sent at start-up (frame rate, output format, save).
    pub startup: Vec<CommandFrame>,
    /// How long to wait for each start-up command's response.
    pub response_timeout: Duration,
}

impl TofConfig {
    /// Defaults for a protocol: sensor 1, cm, floor 100, 12 m (4 m for ASCII), 200 ms NoData.
    pub fn new(sensor: u8, protocol: TofProtocol) -> Self {
        TofConfig {
            sensor,
            protocol,
            unit: DistanceUnit::Cm,
            strength_floor: 100,
            max_range_m: match protocol {
                TofProtocol::Benewake => 12.0,
                TofProtocol::Ascii => AsciiInterpretation::default().max_range_m,
            },
            no_data_timeout: Duration::from_millis(200),
            startup: vec![],
            response_timeout: Duration::from_millis(100),
        }
    }

    /// Set the maximum range from a Benewake model.
    pub fn with_model(mut self, m: BenewakeModel) -> Self {
        self.max_range_m = m.max_range_m();
        self
    }
}

/// Everything the driver counted.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct TofCounters {
    /// Frames (or lines) decoded with a good checksum (or syntax).
    pub frames: u64,
    /// Benewake frames with a bad checksum.
    pub bad_checksum: u64,
    /// ASCII lines that were not numbers.
    pub bad_lines: u64,
    /// Bytes dropped while resynchronising.
    pub dropped_bytes: u64,
    /// Readings decoded but invalid (weak, saturated, ambient, out of range).
    pub invalid_readings: u64,
    /// NoData readings emitted.
    pub no_data: u64,
    /// Command responses received.
    pub responses: u64,
    /// Start-up commands that got no response.
    pub unanswered_commands: u64,
}

#[derive(Debug)]
enum Codec {
    Benewake(BenewakeCodec, BenewakeInterpretation),
    Ascii(AsciiMmCodec, AsciiInterpretation),
}

/// A ToF sensor on a serial port (or any byte stream: a PTY in tests).
pub struct TofDriver<S> {
    device: String,
    port: S,
    buf: BytesMut,
    codec: Codec,
    cfg: TofConfig,
    clock: SharedClock,
    pending: VecDeque<RangeReading>,
    responses: VecDeque<CommandFrame>,
    last_valid: Instant,
    counters: TofCounters,
    /// The `serial:` address it was opened by, so a lost port can be reopened.
    address: Option<Address>,
    _keep: Option<Box<dyn std::any::Any + Send>>,
}

impl<S> std::fmt::Debug for TofDriver<S> {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("TofDriver")
            .field("device", &self.device)
            .field("cfg", &self.cfg)
            .field("counters", &self.counters)
            .finish()
    }
}

impl TofDriver<tokio_serial::SerialStream> {
    /// Open a sensor by `serial:` address and run its start-up commands.
    pub async fn open(
        addr: &Address,
        cfg: TofConfig,
        clock: SharedClock,
    ) -> Result<Self, DeviceError> {
        let port = open_serial(addr)?;
        let mut d = TofDriver::new(port, addr.to_string(), cfg, clock).await?;
        d.address = Some(addr.clone());
        Ok(d)
    }
}

impl<S: AsyncRead + AsyncWrite + Unpin + Send> TofDriver<S> {
    /// Take ownership of a byte stream and run the start-up commands.
    pub async fn new(
        port: S,
        device: String,
        cfg: TofConfig,
        clock: SharedClock,
    ) -> Result<Self, DeviceError> {
        if !(1..=4).contains(&cfg.sensor) {
            return Err(DeviceError::new(
                device,
                DeviceErrorKind::Config,
                format!("sensor number {} is not 1..=4", cfg.sensor),
            ));
        }
        let codec = match cfg.protocol {
            TofProtocol::Benewake => Codec::Benewake(
                BenewakeCodec::new(),
                BenewakeInterpretation {
                    unit: cfg.unit,
                    strength_floor: cfg.strength_floor,
                    max_range_m: cfg.max_range_m,
                },
            ),
            TofProtocol::Ascii => Codec::Ascii(
                AsciiMmCodec::new(),
                AsciiInterpretation {
                    max_range_m: cfg.max_range_m,
                },
            ),
        };
        let mut d = TofDriver {
            device,
            port,
            buf: BytesMut::with_capacity(256),
            codec,
            cfg,
            clock,
            pending: VecDeque::new(),
            responses: VecDeque::new(),
            last_valid: Instant::now(),
            counters: TofCounters::default(),
            address: None,
            _keep: None,
        };
        let startup = d.cfg.startup.clone();
        for cmd in &startup {
            d.send_command(cmd).await?;
        }
        if !startup.is_empty() {
            // Readings that arrived while configuring were made under the old settings (unit, rate).
            d.pending.clear();
        }
        d.last_valid = Instant::now();
        Ok(d)
    }

    /// Keep something alive as long as the driver (a simulated device behind a `sim:` address).
    pub fn keep_alive(mut self, thing: Box<dyn std::any::Any + Send>) -> Self {
        self._keep = Some(thing);
        self
    }

    /// The counters so far.
    pub fn counters(&self) -> TofCounters {
        let mut c = self.counters;
        match &self.codec {
            Codec::Benewake(b, _) => {
                let k = b.counters();
                c.frames = k.frames;
                c.bad_checksum = k.bad_checksum;
                c.dropped_bytes = k.dropped_bytes;
                c.responses = k.responses;
            }
            Codec::Ascii(a, _) => {
                let k = a.counters();
                c.frames = k.lines;
                c.bad_lines = k.bad_lines;
                c.dropped_bytes = k.dropped_bytes;
            }
        }
        c
    }

    /// The configuration.
    pub fn config(&self) -> &TofConfig {
        &self.cfg
    }

    /// Send one Benewake command and wait for its response (logged, not fatal, when none comes).
    pub async fn send_command(
        &mut self,
        cmd: &CommandFrame,
    ) -> Result<Option<CommandFrame>, DeviceError> {
        if self.cfg.protocol != TofProtocol::Benewake {
            return Err(DeviceError::new(
                &self.device,
                DeviceErrorKind::Unsupported,
                "ASCII sensors take no commands",
            ));
        }
        let bytes = cmd.to_bytes().ok_or_else(|| {
            DeviceError::new(
                &self.device,
                DeviceErrorKind::Config,
                "command payload too long",
            )
        })?;
        self.port
            .write_all(&bytes)
            .await
            .map_err(|e| DeviceError::from_io(&self.device, &e))?;
        self.port
            .flush()
            .await
            .map_err(|e| DeviceError::from_io(&self.device, &e))?;
        let deadline = Instant::now() + self.cfg.response_timeout;
        loop {
            if let Some(pos) = self.responses.iter().position(|r| r.id == cmd.id) {
                return Ok(self.responses.remove(pos));
            }
            match tokio::time::timeout_at(deadline, self.read_some()).await {
                Ok(r) => r?,
                Err(_) => {
                    self.counters.unanswered_commands += 1;
                    tracing::warn!(device = %self.device, id = cmd.id, "no response to ToF command");
                    return Ok(None);
                }
            }
        }
    }

    /// Read once from the port, stamp, decode everything complete into `pending`.
    async fn read_some(&mut self) -> Result<(), DeviceError> {
        let n = self
            .port
            .read_buf(&mut self.buf)
            .await
            .map_err(|e| DeviceError::from_io(&self.device, &e))?;
        // Stamp at the read's return: the arrival time of the bytes that completed the frames.
        let t_s = self.clock.now_s();
        if n == 0 {
            return Err(DeviceError::new(
                &self.device,
                DeviceErrorKind::Disconnected,
                "end of stream",
            ));
        }
        let sensor = self.cfg.sensor;
        loop {
            let reading = match &mut self.codec {
                Codec::Benewake(c, interp) => match c.decode(&mut self.buf) {
                    Ok(Some(BenewakeItem::Data(f))) => {
                        let (d, status) = interp.interpret(&f);
                        Some(RangeReading {
                            t_s,
                            sensor,
                            distance_m: d,
                            strength: Some(f.strength),
                            status,
                        })
                    }
                    Ok(Some(BenewakeItem::Response(r))) => {
                        self.responses.push_back(r);
                        continue;
                    }
                    Ok(None) => None,
                    Err(e) => return Err(DeviceError::from_io(&self.device, &e)),
                },
                Codec::Ascii(c, interp) => match c.decode(&mut self.buf) {
                    Ok(Some(mm)) => {
                        let (d, status) = interp.interpret(mm);
                        Some(RangeReading {
                            t_s,
                            sensor,
                            distance_m: d,
                            strength: None,
                            status,
                        })
                    }
                    Ok(None) => None,
                    Err(e) => return Err(DeviceError::from_io(&self.device, &e)),
                },
            };
            let Some(r) = reading else { break };
            if r.status == RangeStatus::Valid {
                self.last_valid = Instant::now();
            } else {
                self.counters.invalid_readings += 1;
            }
            self.pending.push_back(r);
        }
        Ok(())
    }

    /// The next reading. After `no_data_timeout` without a valid one, a `NoData` reading (and one
    /// more per timeout while it lasts).
    pub async fn read(&mut self) -> Result<RangeReading, DeviceError> {
        loop {
            if let Some(r) = self.pending.pop_front() {
                return Ok(r);
            }
            let deadline = self.last_valid + self.cfg.no_data_timeout;
            match tokio::time::timeout_at(deadline, self.read_some()).await {
                Ok(r) => r?,
                Err(_) => {
                    self.last_valid = Instant::now();
                    self.counters.no_data += 1;
                    return Ok(RangeReading {
                        t_s: self.clock.now_s(),
                        sensor: self.cfg.sensor,
                        distance_m: None,
                        strength: None,
                        status: RangeStatus::NoData,
                    });
                }
            }
        }
    }
}

impl<S: AsyncRead + AsyncWrite + Unpin + Send> RangeSource for TofDriver<S> {
    fn device(&self) -> &str {
        &self.device
    }

    fn next_reading(&mut self) -> BoxFuture<'_, Result<RangeReading, DeviceError>> {
        Box::pin(self.read())
    }

    fn resync_count(&self) -> Option<u64> {
        let c = self.counters();
        Some(c.dropped_bytes + c.bad_checksum + c.bad_lines)
    }

    fn reopen(&self) -> Option<BoxFuture<'static, Result<Box<dyn RangeSource>, DeviceError>>> {
        let addr = self.address.clone()?;
        let (cfg, clock) = (self.cfg.clone(), self.clock.clone());
        Some(Box::pin(async move {
            let d = TofDriver::open(&addr, cfg, clock).await?;
            Ok(Box::new(d) as Box<dyn RangeSource>)
        }))
    }
}
