//! Horizontal and vertical steering correctors (CONVENTIONS §8): a drift of length L, then the kick
//! at the exit, px += angle (or py += angle) through the affine column. No L·angle/2 term in x: that
//! is Cheetah's convention. A kick moves mu only.

use super::drift::{drift_map, drift_map_length_derivative};
use super::optics::{key_table, read_length, Key, Optics};
use super::species::Relativistic;
use super::Map7;
use crate::core::config::ConfigObject;
use crate::error::Result;

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum CorrectorPlane {
    Horizontal,
    Vertical,
}

impl CorrectorPlane {
    /// The momentum component the kick acts on (px = 1, py = 3).
    fn momentum_index(self) -> usize {
        match self {
            CorrectorPlane::Horizontal => 1,
            CorrectorPlane::Vertical => 3,
        }
    }
}

#[derive(Debug, Clone, PartialEq)]
pub struct Corrector {
    /// m
    pub length: f64,
    /// kick, rad
    pub angle: f64,
    pub plane: CorrectorPlane,
}

impl Corrector {
    pub fn from_config(obj: &mut ConfigObject, plane: CorrectorPlane) -> Result<Corrector> {
        Ok(Corrector {
            length: read_length(obj)?,
            angle: obj.f64_or("angle", 0.0)?,
            plane,
        })
    }
}

pub fn corrector_map(c: &Corrector, rel: &Relativistic) -> Map7 {
    let mut r = drift_map(c.length, rel);
    r[(c.plane.momentum_index(), 6)] = c.angle;
    r
}

pub fn corrector_map_derivative(c: &Corrector, rel: &Relativistic, key: Key) -> Map7 {
    match key {
        Key::Length => drift_map_length_derivative(rel),
        Key::Angle => {
            let mut r = Map7::zeros();
            r[(c.plane.momentum_index(), 6)] = 1.0;
            r
        }
        other => unreachable!("a corrector has no key {}", other.name()),
    }
}

impl Optics for Corrector {
    key_table!("corrector" {
        Length => length,
        Angle => angle,
    });
    fn map(&self, rel: &Relativistic) -> Map7 {
        corrector_map(self, rel)
    }
    fn map_energy_derivative(&self, rel: &Relativistic) -> Map7 {
        // A drift in τ at first order: only its R56 reads the energy.
        super::drift::drift_map_energy_derivative(self.length, rel)
    }
    fn map_derivative(&self, rel: &Relativistic, key: Key) -> Map7 {
        corrector_map_derivative(self, rel, key)
    }
    /// R is affine in the length and in the kick, and they sit in different entries.
    fn map_second_derivative(&self, _rel: &Relativistic, _a: Key, _b: Key) -> Option<Map7> {
        Some(Map7::zeros())
    }
    fn couples_planes(&self, _variable: &[Key]) -> bool {
        false
    }
}
