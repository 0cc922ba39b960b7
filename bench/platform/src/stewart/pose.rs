//! Platform poses relative to the platform's home frame, with their rates.
//! Angles are Euler roll/pitch/yaw with R = Rz(yaw)·Ry(pitch)·Rx(roll) (docs/conventions.md); no paper equations.

use nalgebra::{Isometry3, Translation3, UnitQuaternion, Vector3};
use serde::{Deserialize, Serialize};
use std::fmt;

/// One of the six pose axes.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Axis {
    /// Surge, metres.
    X,
    /// Sway, metres.
    Y,
    /// Heave (up), metres.
    Z,
    /// Rotation about x, radians.
    Roll,
    /// Rotation about y, radians.
    Pitch,
    /// Rotation about z, radians.
    Yaw,
}

impl Axis {
    /// All six, in pose order.
    pub const ALL: [Axis; 6] = [
        Axis::X,
        Axis::Y,
        Axis::Z,
        Axis::Roll,
        Axis::Pitch,
        Axis::Yaw,
    ];

    /// Index 0..6 in pose order.
    pub fn index(self) -> usize {
        self as usize
    }

    /// True for roll, pitch, yaw.
    pub fn is_angle(self) -> bool {
        matches!(self, Axis::Roll | Axis::Pitch | Axis::Yaw)
    }

    /// Lower-case name as used in TOML and reports.
    pub fn name(self) -> &'static str {
        match self {
            Axis::X => "x",
            Axis::Y => "y",
            Axis::Z => "z",
            Axis::Roll => "roll",
            Axis::Pitch => "pitch",
            Axis::Yaw => "yaw",
        }
    }

    /// Parse a lower-case axis name.
    pub fn from_name(s: &str) -> Option<Axis> {
        Axis::ALL.into_iter().find(|a| a.name() == s)
    }

    /// Value in edge units (mm for translations, degrees for angles) from SI.
    pub fn to_edge_units(self, v: f64) -> f64 {
        if self.is_angle() {
            v.to_degrees()
        } else {
            v * 1000.0
        }
    }

    /// Unit name at the edge: "mm" or "deg".
    pub fn edge_unit(self) -> &'static str {
        if self.is_angle() {
            "deg"
        } else {
            "mm"
        }
    }
}

impl fmt::Display for Axis {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.name())
    }
}

/// Six numbers, one per axis: a pose (m, rad) or its rates (m/s, rad/s; m/s², rad/s²).
#[derive(Debug, Clone, Copy, PartialEq, Default, Serialize, Deserialize)]
pub struct Pose6 {
    /// Along x.
    pub x: f64,
    /// Along y.
    pub y: f64,
    /// Along z (up).
    pub z: f64,
    /// About x.
    pub roll: f64,
    /// About y.
    pub pitch: f64,
    /// About z.
    pub yaw: f64,
}

impl Pose6 {
    /// The zero pose (home) or zero rate.
    pub const ZERO: Pose6 = Pose6 {
        x: 0.0,
        y: 0.0,
        z: 0.0,
        roll: 0.0,
        pitch: 0.0,
        yaw: 0.0,
    };

    /// From an array in axis order.
    pub fn from_array(a: [f64; 6]) -> Self {
        Pose6 {
            x: a[0],
            y: a[1],
            z: a[2],
            roll: a[3],
            pitch: a[4],
            yaw: a[5],
        }
    }

    /// As an array in axis order.
    pub fn to_array(self) -> [f64; 6] {
        [self.x, self.y, self.z, self.roll, self.pitch, self.yaw]
    }

    /// Component on one axis.
    pub fn get(&self, a: Axis) -> f64 {
        self.to_array()[a.index()]
    }

    /// Set one component.
    pub fn set(&mut self, a: Axis, v: f64) {
        let mut arr = self.to_array();
        arr[a.index()] = v;
        *self = Pose6::from_array(arr);
    }

    /// Component-wise a + k·b.
    pub fn add_scaled(&self, b: &Pose6, k: f64) -> Pose6 {
        let (a, b) = (self.to_array(), b.to_array());
        Pose6::from_array(std::array::from_fn(|i| a[i] + k * b[i]))
    }

    /// Component-wise difference self − b.
    pub fn sub(&self, b: &Pose6) -> Pose6 {
        self.add_scaled(b, -1.0)
    }

    /// Component-wise product by k.
    pub fn scale(&self, k: f64) -> Pose6 {
        Pose6::from_array(self.to_array().map(|v| v * k))
    }

    /// Rotation R = Rz(yaw)·Ry(pitch)·Rx(roll).
    pub fn rotation(&self) -> UnitQuaternion<f64> {
        UnitQuaternion::from_euler_angles(self.roll, self.pitch, self.yaw)
    }

    /// Rigid transform platform → home frame.
    pub fn isometry(&self) -> Isometry3<f64> {
        Isometry3::from_parts(Translation3::new(self.x, self.y, self.z), self.rotation())
    }

    /// Translation part.
    pub fn translation(&self) -> Vector3<f64> {
        Vector3::new(self.x, self.y, self.z)
    }

    /// True when every component is finite.
    pub fn is_finite(&self) -> bool {
        self.to_array().iter().all(|v| v.is_finite())
    }
}

/// A platform pose relative to its home frame, with the rates a profile prescribes at that instant.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct PlatformPose {
    /// Pose (m, rad) of the platform frame in the home frame.
    pub pose: Pose6,
    /// Time derivative of `pose` (m/s, rad/s of each Euler angle).
    pub velocity: Pose6,
    /// Second time derivative of `pose` (m/s², rad/s²).
    pub acceleration: Pose6,
}

impl PlatformPose {
    /// A pose at rest.
    pub fn at_rest(pose: Pose6) -> Self {
        PlatformPose {
            pose,
            velocity: Pose6::ZERO,
            acceleration: Pose6::ZERO,
        }
    }
}
