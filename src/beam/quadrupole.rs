//! Thick quadrupole with tilt and misalignment (CONVENTIONS §3.3; Cheetah has no thin lens):
//!
//!     R = T(+d) Rot(t)ᵀ B(L, k1, hx = 0) Rot(t) T(−d)
//!
//! k1 > 0 focuses x. tilt = π/4 makes a skew quadrupole.

use super::body::{
    body_map, body_map_energy_derivative, body_map_jvp, body_map_k1_second_derivative,
};
use super::optics::{key_table, read_length, read_misalignment, Key, Optics};
use super::species::Relativistic;
use super::transform::{
    misaligned, misaligned_jvp, misaligned_offset_derivative, tilted, tilted_jvp,
    tilted_tilt_derivative,
};
use super::Map7;
use crate::core::config::ConfigObject;
use crate::error::Result;

#[derive(Debug, Clone, PartialEq)]
pub struct Quadrupole {
    /// m
    pub length: f64,
    /// 1/m², geometric (divided by Bρ)
    pub k1: f64,
    /// rad
    pub tilt: f64,
    /// (dx, dy), m
    pub misalignment: [f64; 2],
}

impl Quadrupole {
    pub fn from_config(obj: &mut ConfigObject) -> Result<Quadrupole> {
        Ok(Quadrupole {
            length: read_length(obj)?,
            k1: obj.f64_or("k1", 0.0)?,
            tilt: obj.f64_or("tilt", 0.0)?,
            misalignment: read_misalignment(obj)?,
        })
    }
}

/// The quadrupole map.
pub fn quadrupole_map(q: &Quadrupole, rel: &Relativistic) -> Map7 {
    let [dx, dy] = q.misalignment;
    // The plain case as a tail expression, so the 7×7 result is built in place (no copy).
    if q.tilt == 0.0 && dx == 0.0 && dy == 0.0 {
        body_map(q.length, q.k1, 0.0, rel)
    } else {
        misaligned(&tilted(&body_map(q.length, q.k1, 0.0, rel), q.tilt), dx, dy)
    }
}

/// d(quadrupole_map)/d(key).
pub fn quadrupole_map_derivative(q: &Quadrupole, rel: &Relativistic, key: Key) -> Map7 {
    let [dx, dy] = q.misalignment;
    match key {
        Key::Length | Key::K1 => {
            let (d_length, d_k1) = if key == Key::Length {
                (1.0, 0.0)
            } else {
                (0.0, 1.0)
            };
            if q.tilt == 0.0 && dx == 0.0 && dy == 0.0 {
                body_map_jvp(q.length, q.k1, 0.0, rel, d_length, d_k1, 0.0)
            } else {
                let d_body = body_map_jvp(q.length, q.k1, 0.0, rel, d_length, d_k1, 0.0);
                misaligned_jvp(&tilted_jvp(&d_body, q.tilt), dx, dy)
            }
        }
        Key::Tilt => {
            let body = body_map(q.length, q.k1, 0.0, rel);
            misaligned_jvp(&tilted_tilt_derivative(&body, q.tilt), dx, dy)
        }
        Key::MisalignmentX | Key::MisalignmentY => {
            let inner = tilted(&body_map(q.length, q.k1, 0.0, rel), q.tilt);
            misaligned_offset_derivative(&inner, usize::from(key == Key::MisalignmentY))
        }
        other => unreachable!("a quadrupole has no key {}", other.name()),
    }
}

/// ∂²(quadrupole_map)/∂k1², the one pair of the quadrupole's keys with a hand-derived second
/// derivative (the IPF inputs); tilt and misalignment act linearly on the body map, so they
/// transform it as they transform the first derivative.
pub fn quadrupole_map_k1_second_derivative(q: &Quadrupole, rel: &Relativistic) -> Map7 {
    let [dx, dy] = q.misalignment;
    let d2_body = body_map_k1_second_derivative(q.length, q.k1, rel);
    if q.tilt == 0.0 && dx == 0.0 && dy == 0.0 {
        d2_body
    } else {
        misaligned_jvp(&tilted_jvp(&d2_body, q.tilt), dx, dy)
    }
}

impl Optics for Quadrupole {
    key_table!("quadrupole" {
        Length => length,
        K1 => k1,
        Tilt => tilt,
        MisalignmentX => misalignment[0],
        MisalignmentY => misalignment[1],
    });
    fn map(&self, rel: &Relativistic) -> Map7 {
        quadrupole_map(self, rel)
    }
    fn map_derivative(&self, rel: &Relativistic, key: Key) -> Map7 {
        quadrupole_map_derivative(self, rel, key)
    }
    fn map_second_derivative(&self, rel: &Relativistic, a: Key, b: Key) -> Option<Map7> {
        (a == Key::K1 && b == Key::K1).then(|| quadrupole_map_k1_second_derivative(self, rel))
    }
    fn map_energy_derivative(&self, rel: &Relativistic) -> Map7 {
        // Tilt and misalignment are linear in the body map.
        let [dx, dy] = self.misalignment;
        let d_body = body_map_energy_derivative(self.length, self.k1, 0.0, rel);
        misaligned_jvp(&tilted_jvp(&d_body, self.tilt), dx, dy)
    }
    fn couples_planes(&self, variable: &[Key]) -> bool {
        self.tilt != 0.0 || variable.contains(&Key::Tilt)
    }
}
