//! Marker, screen and BPM (CONVENTIONS §3.5): zero length, identity map. They are read-out points:
//! a measurement `NAME.sigma_x` reads the beam moments there, raw (no misalignment subtracted).

use super::optics::{key_table, Key, Optics};
use super::species::Relativistic;
use super::Map7;

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum MarkerKind {
    Marker,
    Screen,
    Bpm,
}

impl MarkerKind {
    pub fn type_name(self) -> &'static str {
        match self {
            MarkerKind::Marker => "marker",
            MarkerKind::Screen => "screen",
            MarkerKind::Bpm => "bpm",
        }
    }
}

#[derive(Debug, Clone, PartialEq)]
pub struct Marker {
    pub kind: MarkerKind,
}

impl Marker {
    pub fn new(kind: MarkerKind) -> Marker {
        Marker { kind }
    }
}

impl Optics for Marker {
    key_table!("read-out point (marker, screen or bpm)" {});
    fn map(&self, _rel: &Relativistic) -> Map7 {
        Map7::identity()
    }
    fn map_derivative(&self, _rel: &Relativistic, key: Key) -> Map7 {
        unreachable!("a {} has no key {}", self.kind.type_name(), key.name())
    }
    fn couples_planes(&self, _variable: &[Key]) -> bool {
        false
    }
}
