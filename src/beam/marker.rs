//! Marker, screen and BPM (CONVENTIONS §3.5): zero length, identity map. They are read-out points:
//! a measurement `NAME.sigma_x` reads the beam moments there. A screen may have a `misalignment`
//! [dx, dy]: as Cheetah 0.8.4's `Screen` does for a parameter beam, its centroid readings are
//! mu_x − dx and mu_y − dy (sizes and the beam passing on are unchanged); markers and BPMs read raw.

use super::optics::{key_table, read_misalignment, Key, Optics};
use super::species::Relativistic;
use super::Map7;
use crate::core::config::ConfigObject;
use crate::error::Result;

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum MarkerKind {
    Marker,
    Screen,
    Bpm,
    /// Where a `space_charge_kick` sits in a particle-beam line: the identity here; the kick
    /// itself acts at this point's exit (`beam::particles::config`, the tracker's `space_charge`).
    SpaceChargeKick,
}

impl MarkerKind {
    pub fn type_name(self) -> &'static str {
        match self {
            MarkerKind::Marker => "marker",
            MarkerKind::Screen => "screen",
            MarkerKind::Bpm => "bpm",
            MarkerKind::SpaceChargeKick => "space_charge_kick",
        }
    }
}

#[derive(Debug, Clone, PartialEq)]
pub struct Marker {
    pub kind: MarkerKind,
    /// (dx, dy) subtracted from the centroid readings, m (screens only; else zero)
    pub misalignment: [f64; 2],
}

impl Marker {
    pub fn new(kind: MarkerKind) -> Marker {
        Marker {
            kind,
            misalignment: [0.0, 0.0],
        }
    }

    pub fn screen_from_config(obj: &mut ConfigObject) -> Result<Marker> {
        Ok(Marker {
            kind: MarkerKind::Screen,
            misalignment: read_misalignment(obj)?,
        })
    }

    /// What a reading of phase-space component `index` (x 0, y 2) has subtracted.
    pub fn centroid_offset(&self, index: usize) -> f64 {
        match index {
            0 => self.misalignment[0],
            2 => self.misalignment[1],
            _ => 0.0,
        }
    }
}

impl Optics for Marker {
    key_table!("read-out point (marker, screen or bpm)" {});
    fn map(&self, _rel: &Relativistic) -> Map7 {
        Map7::identity()
    }
    fn map_energy_derivative(&self, _rel: &Relativistic) -> Map7 {
        // Energy-independent.
        Map7::zeros()
    }
    fn map_derivative(&self, _rel: &Relativistic, key: Key) -> Map7 {
        unreachable!("a {} has no key {}", self.kind.type_name(), key.name())
    }
    fn couples_planes(&self, _variable: &[Key]) -> bool {
        false
    }
}
