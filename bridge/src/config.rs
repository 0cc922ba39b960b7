//! The bridge's configuration: identity, output profile, camera mounting, gating (docs/mavlink.md).
//! No paper equations; degrees and centimetres appear only here, at the config edge.

use serde::{Deserialize, Serialize};
use std::fmt;
use std::str::FromStr;

/// Which autopilot the landing-target feed is shaped for (see docs/mavlink.md).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, Default)]
#[serde(rename_all = "kebab-case")]
pub enum Profile {
    /// ArduPilot AC_PrecLand (PLND_TYPE=1): LANDING_TARGET in MAV_FRAME_BODY_FRD.
    #[default]
    Ardupilot,
    /// PX4 landing target estimator: LANDING_TARGET in MAV_FRAME_LOCAL_NED, absolute position.
    Px4,
    /// PX4 vision target estimator: TARGET_RELATIVE (development dialect) in body FRD.
    Px4Vte,
}

impl Profile {
    /// The profile's name as written in config and on the command line.
    pub fn name(self) -> &'static str {
        match self {
            Profile::Ardupilot => "ardupilot",
            Profile::Px4 => "px4",
            Profile::Px4Vte => "px4-vte",
        }
    }

    /// Whether this profile needs the vehicle's state at the image time.
    pub fn needs_vehicle_state(self) -> bool {
        !matches!(self, Profile::Ardupilot)
    }
}

impl fmt::Display for Profile {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.name())
    }
}

/// A profile name that is not one of ours.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
#[error("unknown autopilot profile {0:?} (expected ardupilot, px4 or px4-vte)")]
pub struct UnknownProfile(pub String);

impl FromStr for Profile {
    type Err = UnknownProfile;
    fn from_str(s: &str) -> Result<Self, Self::Err> {
        match s.trim().to_ascii_lowercase().as_str() {
            "ardupilot" | "apm" => Ok(Profile::Ardupilot),
            "px4" => Ok(Profile::Px4),
            "px4-vte" | "px4_vte" | "vte" => Ok(Profile::Px4Vte),
            _ => Err(UnknownProfile(s.to_string())),
        }
    }
}

/// How degraded an estimate is, from best to worst (docs/fusion.md "degrade gracefully").
///
/// The bridge only orders these; what each means is the estimator's business.
#[derive(
    Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord, Hash, Serialize, Deserialize, Default,
)]
#[serde(rename_all = "kebab-case")]
pub enum Degradation {
    /// Tag seen, all range sensors used.
    #[default]
    Nominal,
    /// Tag seen, fewer range sensors (e.g. a three-point plane).
    ReducedRange,
    /// Tag seen, no range sensor: camera-only pose (ATDA).
    CameraOnly,
    /// Tag not seen this frame: pose predicted by the tracker through a short occlusion.
    Coasting,
    /// Tag lost: only the plane (height, roll, pitch) is known, no lateral position.
    /// Never sent as a landing target, whatever the config says.
    PlaneOnly,
}

impl Degradation {
    /// The label as written in config and logs.
    pub fn name(self) -> &'static str {
        match self {
            Degradation::Nominal => "nominal",
            Degradation::ReducedRange => "reduced-range",
            Degradation::CameraOnly => "camera-only",
            Degradation::Coasting => "coasting",
            Degradation::PlaneOnly => "plane-only",
        }
    }
}

impl fmt::Display for Degradation {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.name())
    }
}

/// A degradation label that is not one of ours.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
#[error("unknown degradation {0:?} (expected nominal, reduced-range, camera-only, coasting or plane-only)")]
pub struct UnknownDegradation(pub String);

impl FromStr for Degradation {
    type Err = UnknownDegradation;
    fn from_str(s: &str) -> Result<Self, Self::Err> {
        match s.trim().to_ascii_lowercase().replace('_', "-").as_str() {
            "nominal" | "fused" | "crhf" => Ok(Degradation::Nominal),
            "reduced-range" => Ok(Degradation::ReducedRange),
            "camera-only" | "atda" => Ok(Degradation::CameraOnly),
            "coasting" => Ok(Degradation::Coasting),
            "plane-only" => Ok(Degradation::PlaneOnly),
            _ => Err(UnknownDegradation(s.to_string())),
        }
    }
}

/// Camera → body FRD mounting.
///
/// `rpy_deg = [0, 0, 0]` is the default mount: camera looking straight down, image top
/// toward the nose (camera x = body right, camera y = body backward, camera z = body down).
/// The angles then tilt that camera in body axes, R = Rz(yaw)·Ry(pitch)·Rx(roll):
/// positive pitch tilts the optical axis forward, positive roll tilts it to the left,
/// positive yaw turns the image top toward the right.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct MountConfig {
    /// Tilt of the camera relative to the default downward mount, degrees [roll, pitch, yaw].
    pub rpy_deg: [f64; 3],
    /// Camera optical centre in body FRD, metres [forward, right, down] from the vehicle's origin.
    pub offset_m: [f64; 3],
}

impl Default for MountConfig {
    fn default() -> Self {
        MountConfig {
            rpy_deg: [0.0; 3],
            offset_m: [0.0; 3],
        }
    }
}

/// Everything the bridge needs; embeddable in the daemon's TOML as `[mavlink]`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct BridgeConfig {
    /// Where the autopilot is (`udpout:HOST:PORT`, `udpin:HOST:PORT`, `serial:DEV:BAUD`).
    /// Used by callers that take the address from config; a command-line address wins.
    pub address: Option<String>,
    /// More links at once (any address form, docs/mavlink.md "Transports"), besides `address`:
    /// messages are routed between all of them as mavlink-router does ("Several links").
    pub links: Vec<String>,
    /// Output profile.
    pub profile: Profile,
    /// Our MAVLink system id; unset: the autopilot's, learned from its HEARTBEAT (1 until then).
    pub sysid: Option<u8>,
    /// Our component id (191 = MAV_COMP_ID_ONBOARD_COMPUTER).
    pub compid: u8,
    /// The only system whose vehicle state and TIMESYNC we trust; unset: `sysid` if set,
    /// else the first vehicle HEARTBEAT's (docs/security.md).
    pub autopilot_sysid: Option<u8>,
    /// The only component whose vehicle state and TIMESYNC we trust; unset: the first vehicle
    /// HEARTBEAT's (1 = MAV_COMP_ID_AUTOPILOT1 until then).
    pub autopilot_compid: Option<u8>,
    /// TIMESYNC requests answered at most this often per second; more are a flood, dropped.
    pub timesync_answer_max_hz: f64,
    /// MAVLink 2 signing key file (32 raw bytes or 64 hex digits, mode 600); unset: no signing.
    /// With a key every message we send is signed and unsigned or badly signed input is dropped.
    pub signing_key_file: Option<std::path::PathBuf>,
    /// Link id written into our signatures.
    pub signing_link_id: u8,
    /// `target_num` / `id` field of the landing target.
    pub target_num: u8,
    /// Camera → body mounting.
    pub mount: MountConfig,
    /// Estimates older than this (now − capture time) are never sent, seconds.
    pub max_age_s: f64,
    /// At most this many targets per second (by capture time); 0 = no cap.
    pub max_rate_hz: f64,
    /// Worst degradation still sent (plane-only is never sent).
    pub max_degradation: Degradation,
    /// Vehicle state is extrapolated (from the last two samples) past its newest sample
    /// by at most this, seconds.
    pub state_max_extrapolation_s: f64,
    /// Two vehicle-state samples further apart than this are not interpolated across, seconds.
    pub state_max_gap_s: f64,
    /// Period of our own TIMESYNC requests, seconds (0 = never send requests).
    pub timesync_period_s: f64,
    /// TIMESYNC round trips longer than this are rejected as outliers, seconds.
    pub timesync_max_rtt_s: f64,
    /// HEARTBEAT status is ACTIVE only if a valid estimate arrived within this, seconds.
    pub health_timeout_s: f64,
    /// No estimate at all (valid or not) for this long means the pipeline is dead:
    /// heartbeats stop, seconds.
    pub pipeline_dead_s: f64,
    /// Heartbeats are sent for this long after start before the first estimate, seconds.
    pub startup_grace_s: f64,
    /// Also send one fused downward range as DISTANCE_SENSOR (off: see docs/mavlink.md).
    pub distance_sensor: bool,
    /// DISTANCE_SENSOR min_distance, centimetres.
    pub distance_min_cm: u16,
    /// DISTANCE_SENSOR max_distance, centimetres.
    pub distance_max_cm: u16,
    /// px4-vte: position standard deviation used when the estimate carries none, metres.
    pub vte_default_pos_std_m: f64,
    /// px4-vte: yaw standard deviation used when the estimate carries none, degrees.
    pub vte_default_yaw_std_deg: f64,
    /// Suppression reasons are logged at most once per this many seconds each.
    pub log_interval_s: f64,
}

impl Default for BridgeConfig {
    fn default() -> Self {
        BridgeConfig {
            address: None,
            links: Vec::new(),
            profile: Profile::Ardupilot,
            sysid: None,
            compid: 191,
            autopilot_sysid: None,
            autopilot_compid: None,
            timesync_answer_max_hz: 20.0,
            signing_key_file: None,
            signing_link_id: 0,
            target_num: 0,
            mount: MountConfig::default(),
            max_age_s: 0.25,
            max_rate_hz: 50.0,
            max_degradation: Degradation::Coasting,
            state_max_extrapolation_s: 0.05,
            state_max_gap_s: 0.25,
            timesync_period_s: 1.0,
            timesync_max_rtt_s: 0.2,
            health_timeout_s: 1.0,
            pipeline_dead_s: 3.0,
            startup_grace_s: 10.0,
            distance_sensor: false,
            distance_min_cm: 10,
            distance_max_cm: 1200,
            vte_default_pos_std_m: 0.1,
            vte_default_yaw_std_deg: 5.0,
            log_interval_s: 5.0,
        }
    }
}

/// A configuration value that cannot work; names the field.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum ConfigError {
    /// A number is out of its allowed range.
    #[error("[mavlink] {field} = {value} is invalid: {why}")]
    Invalid {
        /// The offending field.
        field: &'static str,
        /// Its value, printed.
        value: String,
        /// What would be valid.
        why: &'static str,
    },
    /// A link address that does not parse or cannot carry MAVLink.
    #[error("[mavlink] {field} {value:?}: {why}")]
    BadLink {
        /// `address` or `links[i]`.
        field: String,
        /// The address as given.
        value: String,
        /// Why it is refused.
        why: String,
    },
}

fn check(
    ok: bool,
    field: &'static str,
    value: impl fmt::Display,
    why: &'static str,
) -> Result<(), ConfigError> {
    if ok {
        Ok(())
    } else {
        Err(ConfigError::Invalid {
            field,
            value: value.to_string(),
            why,
        })
    }
}

impl BridgeConfig {
    /// Every link to open: `address` (if set) then `links`, each parsed, none twice; empty when
    /// neither is set.
    pub fn link_addresses(&self) -> Result<Vec<crate::address::Address>, ConfigError> {
        let given = self
            .address
            .iter()
            .map(|a| ("address".to_string(), a))
            .chain(
                self.links
                    .iter()
                    .enumerate()
                    .map(|(i, a)| (format!("links[{i}]"), a)),
            );
        let mut out: Vec<crate::address::Address> = Vec::new();
        for (field, text) in given {
            let bad = |why: String| ConfigError::BadLink {
                field: field.clone(),
                value: text.clone(),
                why,
            };
            let a: crate::address::Address = text.parse().map_err(|e| bad(format!("{e}")))?;
            if !a.is_mavlink() {
                return Err(bad("not a UDP, TCP or serial address".into()));
            }
            if out.contains(&a) {
                return Err(bad("given twice (each link once)".into()));
            }
            out.push(a);
        }
        Ok(out)
    }

    /// Check every field; the error names the first bad one.
    pub fn validate(&self) -> Result<(), ConfigError> {
        self.link_addresses()?;
        let pos = |v: f64| v.is_finite() && v > 0.0;
        let nonneg = |v: f64| v.is_finite() && v >= 0.0;
        check(self.compid != 0, "compid", self.compid, "must be 1..=255")?;
        check(
            self.sysid != Some(0),
            "sysid",
            0,
            "must be 1..=255 (or unset to learn it)",
        )?;
        check(
            self.autopilot_sysid != Some(0),
            "autopilot_sysid",
            0,
            "must be 1..=255 (or unset to learn it)",
        )?;
        check(
            self.autopilot_compid != Some(0),
            "autopilot_compid",
            0,
            "must be 1..=255 (or unset to learn it)",
        )?;
        check(
            pos(self.timesync_answer_max_hz),
            "timesync_answer_max_hz",
            self.timesync_answer_max_hz,
            "must be > 0",
        )?;
        check(
            pos(self.max_age_s),
            "max_age_s",
            self.max_age_s,
            "must be > 0",
        )?;
        check(
            nonneg(self.max_rate_hz),
            "max_rate_hz",
            self.max_rate_hz,
            "must be >= 0",
        )?;
        check(
            self.max_degradation != Degradation::PlaneOnly,
            "max_degradation",
            self.max_degradation,
            "plane-only estimates have no lateral position and are never sent",
        )?;
        check(
            nonneg(self.state_max_extrapolation_s),
            "state_max_extrapolation_s",
            self.state_max_extrapolation_s,
            "must be >= 0",
        )?;
        check(
            pos(self.state_max_gap_s),
            "state_max_gap_s",
            self.state_max_gap_s,
            "must be > 0",
        )?;
        check(
            nonneg(self.timesync_period_s),
            "timesync_period_s",
            self.timesync_period_s,
            "must be >= 0",
        )?;
        check(
            pos(self.timesync_max_rtt_s),
            "timesync_max_rtt_s",
            self.timesync_max_rtt_s,
            "must be > 0",
        )?;
        check(
            pos(self.health_timeout_s),
            "health_timeout_s",
            self.health_timeout_s,
            "must be > 0",
        )?;
        check(
            pos(self.pipeline_dead_s),
            "pipeline_dead_s",
            self.pipeline_dead_s,
            "must be > 0",
        )?;
        check(
            nonneg(self.startup_grace_s),
            "startup_grace_s",
            self.startup_grace_s,
            "must be >= 0",
        )?;
        check(
            self.distance_min_cm < self.distance_max_cm,
            "distance_min_cm",
            self.distance_min_cm,
            "must be below distance_max_cm",
        )?;
        check(
            pos(self.vte_default_pos_std_m),
            "vte_default_pos_std_m",
            self.vte_default_pos_std_m,
            "must be > 0",
        )?;
        check(
            pos(self.vte_default_yaw_std_deg),
            "vte_default_yaw_std_deg",
            self.vte_default_yaw_std_deg,
            "must be > 0",
        )?;
        check(
            nonneg(self.log_interval_s),
            "log_interval_s",
            self.log_interval_s,
            "must be >= 0",
        )?;
        for (i, v) in self
            .mount
            .rpy_deg
            .iter()
            .chain(self.mount.offset_m.iter())
            .enumerate()
        {
            let field = if i < 3 {
                "mount.rpy_deg"
            } else {
                "mount.offset_m"
            };
            check(v.is_finite(), field, v, "must be finite")?;
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn profiles_parse_and_print() {
        for p in [Profile::Ardupilot, Profile::Px4, Profile::Px4Vte] {
            assert_eq!(p.name().parse::<Profile>().unwrap(), p);
        }
        assert!("inav"
            .parse::<Profile>()
            .unwrap_err()
            .to_string()
            .contains("inav"));
    }

    #[test]
    fn degradations_are_ordered_best_first() {
        assert!(Degradation::Nominal < Degradation::ReducedRange);
        assert!(Degradation::ReducedRange < Degradation::CameraOnly);
        assert!(Degradation::CameraOnly < Degradation::Coasting);
        assert!(Degradation::Coasting < Degradation::PlaneOnly);
        assert_eq!(
            "atda".parse::<Degradation>().unwrap(),
            Degradation::CameraOnly
        );
        assert_eq!(
            "plane_only".parse::<Degradation>().unwrap(),
            Degradation::PlaneOnly
        );
    }

    #[derive(Deserialize)]
    struct Daemon {
        mavlink: BridgeConfig,
    }

    #[test]
    fn embeds_as_a_toml_table_with_defaults_and_rejects_unknown_fields() {
        let d: Daemon = toml::from_str(
            r#"
            [mavlink]
            address = "udpout:127.0.0.1:14550"
            profile = "px4-vte"
            sysid = 3
            max_rate_hz = 20
            [mavlink.mount]
            rpy_deg = [0, 30, 0]
            "#,
        )
        .unwrap();
        assert_eq!(d.mavlink.profile, Profile::Px4Vte);
        assert_eq!(d.mavlink.sysid, Some(3));
        assert_eq!(d.mavlink.compid, 191);
        assert_eq!(d.mavlink.max_rate_hz, 20.0);
        assert_eq!(d.mavlink.mount.rpy_deg, [0.0, 30.0, 0.0]);
        assert_eq!(d.mavlink.mount.offset_m, [0.0; 3]);
        d.mavlink.validate().unwrap();

        let e = toml::from_str::<Daemon>("[mavlink]\nmax_age = 1.0\n")
            .err()
            .unwrap();
        assert!(e.to_string().contains("max_age"), "{e}");
        let e = toml::from_str::<Daemon>("[mavlink.mount]\npitch = 1.0\n")
            .err()
            .unwrap();
        assert!(e.to_string().contains("pitch"), "{e}");
    }

    #[test]
    fn links_are_listed_besides_the_address_and_each_checked() {
        let d: Daemon = toml::from_str(
            "[mavlink]\naddress = \"serial:/dev/ttyACM0:57600\"\nlinks = [\"udp://@:14550\", \"tcpin:5760\"]\n",
        )
        .unwrap();
        let a = d.mavlink.link_addresses().unwrap();
        let s: Vec<String> = a.iter().map(|a| a.to_string()).collect();
        assert_eq!(
            s,
            [
                "serial:/dev/ttyACM0:57600",
                "udpin:0.0.0.0:14550",
                "tcpin:0.0.0.0:5760"
            ]
        );
        let only_links = BridgeConfig {
            links: vec!["udpout:127.0.0.1:14550".into()],
            ..Default::default()
        };
        assert_eq!(only_links.link_addresses().unwrap().len(), 1);
        for (links, phrase) in [
            (
                vec!["udp://@:14550", "udpin:0.0.0.0:14550"],
                "links[1] \"udpin:0.0.0.0:14550\": given twice",
            ),
            (
                vec!["/dev/ttyUSB0"],
                "did you mean `serial:/dev/ttyUSB0:57600`?",
            ),
            (
                vec!["v4l2:/dev/video0"],
                "links[0] \"v4l2:/dev/video0\": not a UDP, TCP or serial",
            ),
        ] {
            let c = BridgeConfig {
                links: links.into_iter().map(String::from).collect(),
                ..Default::default()
            };
            let e = c.validate().unwrap_err().to_string();
            assert!(e.contains(phrase), "{e}");
        }
    }

    #[test]
    fn validation_names_the_field() {
        let mut c = BridgeConfig {
            max_degradation: Degradation::PlaneOnly,
            ..Default::default()
        };
        assert!(c
            .validate()
            .unwrap_err()
            .to_string()
            .contains("max_degradation"));
        c.max_degradation = Degradation::CameraOnly;
        c.max_age_s = 0.0;
        assert!(c.validate().unwrap_err().to_string().contains("max_age_s"));
        c.max_age_s = 0.2;
        c.mount.offset_m[1] = f64::NAN;
        assert!(c
            .validate()
            .unwrap_err()
            .to_string()
            .contains("mount.offset_m"));
        c.mount.offset_m[1] = 0.0;
        c.sysid = Some(0);
        assert!(c.validate().unwrap_err().to_string().contains("sysid"));
    }
}
