//! Cheetah's `CombinedCorrector`: a drift of length L with both steering kicks at the exit,
//! px += horizontal_angle, py += vertical_angle (affine column). As for the single-plane
//! correctors (CONVENTIONS §8) there is no L·angle/2 term in x or y. A kick moves mu only.

use super::drift::{drift_map, drift_map_length_derivative};
use super::optics::{key_table, read_length, Key, Optics};
use super::species::Relativistic;
use super::Map7;
use crate::core::config::ConfigObject;
use crate::error::Result;

#[derive(Debug, Clone, PartialEq)]
pub struct CombinedCorrector {
    /// m
    pub length: f64,
    /// px kick, rad
    pub horizontal_angle: f64,
    /// py kick, rad
    pub vertical_angle: f64,
}

impl CombinedCorrector {
    pub fn from_config(obj: &mut ConfigObject) -> Result<CombinedCorrector> {
        Ok(CombinedCorrector {
            length: read_length(obj)?,
            horizontal_angle: obj.f64_or("horizontal_angle", 0.0)?,
            vertical_angle: obj.f64_or("vertical_angle", 0.0)?,
        })
    }
}

pub fn combined_corrector_map(c: &CombinedCorrector, rel: &Relativistic) -> Map7 {
    let mut r = drift_map(c.length, rel);
    r[(1, 6)] = c.horizontal_angle;
    r[(3, 6)] = c.vertical_angle;
    r
}

pub fn combined_corrector_map_derivative(
    _c: &CombinedCorrector,
    rel: &Relativistic,
    key: Key,
) -> Map7 {
    let mut r = Map7::zeros();
    match key {
        Key::Length => return drift_map_length_derivative(rel),
        Key::HorizontalAngle => r[(1, 6)] = 1.0,
        Key::VerticalAngle => r[(3, 6)] = 1.0,
        other => unreachable!("a combined corrector has no key {}", other.name()),
    }
    r
}

impl Optics for CombinedCorrector {
    key_table!("combined corrector" {
        Length => length,
        HorizontalAngle => horizontal_angle,
        VerticalAngle => vertical_angle,
    });
    fn map(&self, rel: &Relativistic) -> Map7 {
        combined_corrector_map(self, rel)
    }
    fn map_energy_derivative(&self, rel: &Relativistic) -> Map7 {
        // A drift in τ at first order: only its R56 reads the energy.
        super::drift::drift_map_energy_derivative(self.length, rel)
    }
    fn map_derivative(&self, rel: &Relativistic, key: Key) -> Map7 {
        combined_corrector_map_derivative(self, rel, key)
    }
    fn couples_planes(&self, _variable: &[Key]) -> bool {
        false
    }
}
