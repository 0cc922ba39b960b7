//! The fault matrix: every row, what it injects into which mock, how long the fault lasts, which
//! health sources must report it and whether it calls for a `$STOP`.

use super::{INJECT_AT_S, ROW_DURATION_S};
use crhf_daemon::fault_sources::CameraFault;
use crhf_hw_mocks::autopilot_mock::{AutopilotFault, AutopilotKind};
use crhf_hw_mocks::stewart_mock::StewartFault;
use crhf_hw_mocks::tof_mock::TofFault;
use std::time::Duration;

/// What a row does to the bench.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Injection {
    /// The same ToF fault into each listed sensor (1..=4).
    Tof(&'static [u8], TofFault),
    /// A Stewart-controller fault.
    Stewart(StewartFault),
    /// A camera fault (the frame source wrapper).
    Camera(CameraFault),
    /// Step the run clock every device and the daemon read by this much (s).
    ClockStep(f64),
    /// A fault of the mock autopilot.
    Autopilot(AutopilotFault),
}

/// Who the feed goes to.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Peer {
    /// The judging loopback peer (ardupilot profile; answers nothing).
    Loopback,
    /// The mock autopilot, as this kind, with the daemon on this profile (`ardupilot`, `px4`).
    Autopilot(AutopilotKind, &'static str),
}

/// One row of the matrix.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct FaultRow {
    /// Short id (`--only`, test names).
    pub id: &'static str,
    /// What is injected, in words.
    pub what: &'static str,
    /// The injection.
    pub inject: Injection,
    /// How long the fault lasts (s): recovery is timed from its end (0: instantaneous or
    /// permanent, timed from the injection).
    pub lasts_s: f64,
    /// Health sources that must report it (all of them) and later recover.
    pub sources: &'static [&'static str],
    /// The daemon must put `$STOP` on the wire for it.
    pub expects_stop: bool,
    /// Who the feed goes to.
    pub peer: Peer,
}

impl FaultRow {
    /// Seconds of bench the row runs: the fault, then at least 2 s to recover.
    pub fn duration_s(&self) -> f64 {
        ROW_DURATION_S.max(INJECT_AT_S + self.lasts_s + 2.0)
    }
}

/// A row silencing the listed ToF sensors for 1.5 s.
const fn silence(
    id: &'static str,
    what: &'static str,
    s: &'static [u8],
    src: &'static [&'static str],
) -> FaultRow {
    FaultRow {
        id,
        what,
        inject: Injection::Tof(s, TofFault::Silence(Duration::from_millis(1500))),
        lasts_s: 1.5,
        sources: src,
        expects_stop: false,
        peer: Peer::Loopback,
    }
}

/// Every row, in the order the table prints them.
pub(super) const ROWS: &[FaultRow] = &[
    silence("tof1-silent", "ToF 1 silent 1.5 s", &[1], &["tof1"]),
    silence("tof2-silent", "ToF 2 silent 1.5 s", &[2], &["tof2"]),
    silence("tof3-silent", "ToF 3 silent 1.5 s", &[3], &["tof3"]),
    silence("tof4-silent", "ToF 4 silent 1.5 s", &[4], &["tof4"]),
    silence(
        "tof-two-silent",
        "ToF 1+3 silent 1.5 s",
        &[1, 3],
        &["tof1", "tof3"],
    ),
    silence(
        "tof-all-silent",
        "all ToF silent 1.5 s",
        &[1, 2, 3, 4],
        &["tof1", "tof2", "tof3", "tof4"],
    ),
    FaultRow {
        id: "tof-garbage",
        what: "ToF 2 garbage burst 600 B",
        inject: Injection::Tof(&[2], TofFault::GarbageBurst(600)),
        lasts_s: 0.0,
        sources: &["tof2"],
        expects_stop: false,
        peer: Peer::Loopback,
    },
    FaultRow {
        id: "tof-wrong-baud",
        what: "ToF 3 wrong-baud noise 1 s",
        inject: Injection::Tof(&[3], TofFault::WrongBaud(Duration::from_secs(1))),
        lasts_s: 1.0,
        sources: &["tof3"],
        expects_stop: false,
        peer: Peer::Loopback,
    },
    FaultRow {
        id: "tof-replug",
        what: "ToF 4 port gone 1 s, back",
        inject: Injection::Tof(&[4], TofFault::Replug(Duration::from_secs(1))),
        lasts_s: 1.0,
        sources: &["tof4"],
        expects_stop: false,
        peer: Peer::Loopback,
    },
    FaultRow {
        id: "camera-stall",
        what: "camera stall 2 s",
        inject: Injection::Camera(CameraFault::Stall(Duration::from_secs(2))),
        lasts_s: 2.0,
        sources: &["camera"],
        expects_stop: false,
        peer: Peer::Loopback,
    },
    FaultRow {
        id: "camera-black",
        what: "black frames 1 s",
        inject: Injection::Camera(CameraFault::Black(Duration::from_secs(1))),
        lasts_s: 1.0,
        sources: &["camera"],
        expects_stop: false,
        peer: Peer::Loopback,
    },
    FaultRow {
        id: "camera-saturated",
        what: "saturated frames 1 s",
        inject: Injection::Camera(CameraFault::Saturated(Duration::from_secs(1))),
        lasts_s: 1.0,
        sources: &["camera"],
        expects_stop: false,
        peer: Peer::Loopback,
    },
    FaultRow {
        id: "camera-torn",
        what: "torn frames 1 s",
        inject: Injection::Camera(CameraFault::Torn(Duration::from_secs(1))),
        lasts_s: 1.0,
        sources: &["camera"],
        expects_stop: false,
        peer: Peer::Loopback,
    },
    FaultRow {
        id: "tag-occluded-short",
        what: "tag occluded 0.2 s",
        inject: Injection::Camera(CameraFault::Occlude(Duration::from_millis(200))),
        lasts_s: 0.2,
        sources: &["output"],
        expects_stop: false,
        peer: Peer::Loopback,
    },
    FaultRow {
        id: "tag-occluded-long",
        what: "tag occluded 3 s",
        inject: Injection::Camera(CameraFault::Occlude(Duration::from_secs(3))),
        lasts_s: 3.0,
        sources: &["output"],
        expects_stop: false,
        peer: Peer::Loopback,
    },
    FaultRow {
        id: "clock-step-forward",
        what: "our clock steps +0.5 s",
        inject: Injection::ClockStep(0.5),
        lasts_s: 0.0,
        sources: &["clock"],
        expects_stop: false,
        peer: Peer::Loopback,
    },
    FaultRow {
        id: "clock-step-back",
        what: "our clock steps -0.5 s",
        inject: Injection::ClockStep(-0.5),
        lasts_s: 0.0,
        sources: &["clock"],
        expects_stop: false,
        peer: Peer::Loopback,
    },
    FaultRow {
        id: "mavlink-gone",
        what: "MAVLink peer gone 3 s, back",
        inject: Injection::Autopilot(AutopilotFault::Gone(Duration::from_secs(3))),
        lasts_s: 3.0,
        sources: &["mavlink"],
        expects_stop: false,
        peer: Peer::Autopilot(AutopilotKind::ArduPilot, "ardupilot"),
    },
    FaultRow {
        id: "vehicle-stale-px4",
        what: "vehicle attitude stale 1 s (px4)",
        inject: Injection::Autopilot(AutopilotFault::AttitudeStale(Duration::from_secs(1))),
        lasts_s: 1.0,
        sources: &["vehicle"],
        expects_stop: false,
        peer: Peer::Autopilot(AutopilotKind::Px4, "px4"),
    },
    FaultRow {
        id: "stewart-nak",
        what: "Stewart $NAK CHECKSUM x2",
        inject: Injection::Stewart(StewartFault::NakLegs(2)),
        lasts_s: 0.0,
        sources: &["platform"],
        expects_stop: false,
        peer: Peer::Loopback,
    },
    FaultRow {
        id: "stewart-fault",
        what: "Stewart $FAULT,DRIVE",
        inject: Injection::Stewart(StewartFault::Latch("DRIVE")),
        lasts_s: 0.0,
        sources: &["platform"],
        expects_stop: true,
        peer: Peer::Loopback,
    },
    FaultRow {
        id: "stewart-fb-stall",
        what: "Stewart feedback stall 0.6 s",
        inject: Injection::Stewart(StewartFault::MuteFeedback(Duration::from_millis(600))),
        lasts_s: 0.6,
        sources: &["platform"],
        expects_stop: true,
        peer: Peer::Loopback,
    },
    FaultRow {
        id: "stewart-dead",
        what: "Stewart dead mid-profile",
        inject: Injection::Stewart(StewartFault::Disconnect),
        lasts_s: 0.0,
        sources: &["platform"],
        expects_stop: false,
        peer: Peer::Loopback,
    },
];

/// The row with this id.
pub fn row(id: &str) -> Option<&'static FaultRow> {
    ROWS.iter().find(|r| r.id == id)
}
