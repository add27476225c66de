//! Drift (CONVENTIONS §3.2): x += L px, y += L py, τ += −L/(β²γ²) p.

use super::optics::{key_table, read_length, Key, Optics};
use super::species::Relativistic;
use super::Map7;
use crate::core::config::ConfigObject;
use crate::error::Result;

#[derive(Debug, Clone, PartialEq)]
pub struct Drift {
    /// m
    pub length: f64,
}

impl Drift {
    pub fn from_config(obj: &mut ConfigObject) -> Result<Drift> {
        Ok(Drift {
            length: read_length(obj)?,
        })
    }
}

/// The drift map of length L (shared by correctors and sextupoles, which are drifts at first order).
pub fn drift_map(length: f64, rel: &Relativistic) -> Map7 {
    let mut r = Map7::identity();
    r[(0, 1)] = length;
    r[(2, 3)] = length;
    r[(4, 5)] = -length * rel.igamma2 / (rel.beta * rel.beta);
    r
}

/// d(drift_map)/dE: R56 = −L γ⁻² β⁻².
pub fn drift_map_energy_derivative(length: f64, rel: &Relativistic) -> Map7 {
    let d = rel.energy_tangent();
    let beta2 = rel.beta * rel.beta;
    let mut r = Map7::zeros();
    r[(4, 5)] = -length * (d.igamma2 / beta2 - 2.0 * rel.igamma2 * d.beta / (beta2 * rel.beta));
    r
}

/// d(drift_map)/dL (the map is linear in L).
pub fn drift_map_length_derivative(rel: &Relativistic) -> Map7 {
    let mut r = Map7::zeros();
    r[(0, 1)] = 1.0;
    r[(2, 3)] = 1.0;
    r[(4, 5)] = -rel.igamma2 / (rel.beta * rel.beta);
    r
}

impl Optics for Drift {
    key_table!("drift" {
        Length => length
    });
    fn map(&self, rel: &Relativistic) -> Map7 {
        drift_map(self.length, rel)
    }
    fn map_derivative(&self, rel: &Relativistic, _key: Key) -> Map7 {
        drift_map_length_derivative(rel)
    }
    /// R is affine in the length.
    fn map_second_derivative(&self, _rel: &Relativistic, _a: Key, _b: Key) -> Option<Map7> {
        Some(Map7::zeros())
    }
    fn map_energy_derivative(&self, rel: &Relativistic) -> Map7 {
        drift_map_energy_derivative(self.length, rel)
    }
    fn couples_planes(&self, _variable: &[Key]) -> bool {
        false
    }
}
