//! Sextupole at first order (CONVENTIONS §8): a drift of its length. k2, tilt and misalignment act
//! only at second order (particle tracking), so their first-order derivatives are exactly zero.

use super::drift::{drift_map, drift_map_length_derivative};
use super::optics::{key_table, read_length, read_misalignment, Key, Optics};
use super::species::Relativistic;
use super::Map7;
use crate::core::config::ConfigObject;
use crate::error::Result;

#[derive(Debug, Clone, PartialEq)]
pub struct Sextupole {
    /// m
    pub length: f64,
    /// 1/m³
    pub k2: f64,
    /// rad
    pub tilt: f64,
    /// (dx, dy), m
    pub misalignment: [f64; 2],
}

impl Sextupole {
    pub fn from_config(obj: &mut ConfigObject) -> Result<Sextupole> {
        Ok(Sextupole {
            length: read_length(obj)?,
            k2: obj.f64_or("k2", 0.0)?,
            tilt: obj.f64_or("tilt", 0.0)?,
            misalignment: read_misalignment(obj)?,
        })
    }
}

pub fn sextupole_map(s: &Sextupole, rel: &Relativistic) -> Map7 {
    drift_map(s.length, rel)
}

pub fn sextupole_map_derivative(_s: &Sextupole, rel: &Relativistic, key: Key) -> Map7 {
    match key {
        Key::Length => drift_map_length_derivative(rel),
        // Second-order strengths and placement: no first-order effect (see module doc).
        Key::K2 | Key::Tilt | Key::MisalignmentX | Key::MisalignmentY => Map7::zeros(),
        other => unreachable!("a sextupole has no key {}", other.name()),
    }
}

impl Optics for Sextupole {
    key_table!("sextupole" {
        Length => length,
        K2 => k2,
        Tilt => tilt,
        MisalignmentX => misalignment[0],
        MisalignmentY => misalignment[1],
    });
    fn map(&self, rel: &Relativistic) -> Map7 {
        sextupole_map(self, rel)
    }
    fn map_energy_derivative(&self, rel: &Relativistic) -> Map7 {
        // A drift in τ at first order: only its R56 reads the energy.
        super::drift::drift_map_energy_derivative(self.length, rel)
    }
    fn map_derivative(&self, rel: &Relativistic, key: Key) -> Map7 {
        sextupole_map_derivative(self, rel, key)
    }
    fn couples_planes(&self, _variable: &[Key]) -> bool {
        false
    }
}
