//! Sector bend and rbend (CONVENTIONS §3.4, §8), hx = angle/length (length = path length):
//!
//!     R = Rot(t)ᵀ · E(e2, fint_exit) · B(L, k1, hx) · E(e1, fint) · Rot(t)
//!
//! with the edge map E identity except E[1,0] = hx tan e and E[3,2] = −hx tan(e − φ),
//! φ = fint · hx · gap · sec e · (1 + sin² e) (MAD's fringe correction with HGAP = gap/2; `gap` is
//! the full gap, at both faces). An rbend is this dipole with pole faces e1 + angle/2 and
//! e2 + angle/2. `fint_exit`, when not given, *is* `fint` (it follows `fint` when `fint` varies).

use super::body::{body_map, body_map_energy_derivative, body_map_jvp};
use super::optics::{key_table, read_length, Key, Optics};
use super::species::Relativistic;
use super::transform::{tilted, tilted_jvp, tilted_tilt_derivative};
use super::Map7;
use crate::core::config::ConfigObject;
use crate::error::Result;

#[derive(Debug, Clone, PartialEq)]
pub struct Dipole {
    /// path length, m (> 0)
    pub length: f64,
    /// bending angle, rad (MAD sign: angle > 0 gives R16 > 0)
    pub angle: f64,
    /// combined-function focusing, 1/m²
    pub k1: f64,
    /// entrance / exit pole-face angles, rad
    pub e1: f64,
    pub e2: f64,
    /// fringe-field integrals
    pub fint: f64,
    pub fint_exit: Option<f64>,
    /// full gap, m
    pub gap: f64,
    /// rad
    pub tilt: f64,
    /// Cheetah's RBend: pole faces measured from the chord (add angle/2 to each).
    pub rbend: bool,
}

impl Dipole {
    pub fn from_config(obj: &mut ConfigObject, rbend: bool) -> Result<Dipole> {
        let dipole = Dipole {
            length: read_length(obj)?,
            angle: obj.f64_or("angle", 0.0)?,
            k1: obj.f64_or("k1", 0.0)?,
            e1: obj.f64_or("e1", 0.0)?,
            e2: obj.f64_or("e2", 0.0)?,
            fint: obj.f64_or("fint", 0.0)?,
            fint_exit: obj.f64("fint_exit")?,
            gap: obj.f64_or("gap", 0.0)?,
            tilt: obj.f64_or("tilt", 0.0)?,
            rbend,
        };
        if dipole.gap < 0.0 {
            return Err(obj.error(
                "gap",
                format!("must be ≥ 0 (the full gap), got {}", dipole.gap),
            ));
        }
        Ok(dipole)
    }

    fn hx(&self) -> f64 {
        self.angle / self.length
    }

    /// The pole-face angles the edge maps use.
    fn faces(&self) -> (f64, f64) {
        if self.rbend {
            (self.e1 + 0.5 * self.angle, self.e2 + 0.5 * self.angle)
        } else {
            (self.e1, self.e2)
        }
    }

    fn fint_exit(&self) -> f64 {
        self.fint_exit.unwrap_or(self.fint)
    }

    /// Once set, `fint_exit` no longer follows `fint`.
    fn set_fint_exit(&mut self, value: f64) {
        self.fint_exit = Some(value);
    }
}

/// The edge map of a pole face at angle e.
pub fn edge_map(hx: f64, e: f64, fint: f64, gap: f64) -> Map7 {
    let (sin_e, cos_e) = e.sin_cos();
    let phi = fint * hx * gap * (1.0 + sin_e * sin_e) / cos_e;
    let mut r = Map7::identity();
    r[(1, 0)] = hx * e.tan();
    r[(3, 2)] = -hx * (e - phi).tan();
    r
}

/// The directional derivative of [`edge_map`].
#[allow(clippy::too_many_arguments)]
pub fn edge_map_jvp(
    hx: f64,
    e: f64,
    fint: f64,
    gap: f64,
    d_hx: f64,
    d_e: f64,
    d_fint: f64,
    d_gap: f64,
) -> Map7 {
    let (sin_e, cos_e) = e.sin_cos();
    // g(e) = (1 + sin² e)/cos e, g'(e) = sin e (2 + cos² e)/cos² e.
    let g = (1.0 + sin_e * sin_e) / cos_e;
    let dg = sin_e * (2.0 + cos_e * cos_e) / (cos_e * cos_e);
    let phi = fint * hx * gap * g;
    let d_phi = d_fint * hx * gap * g
        + fint * d_hx * gap * g
        + fint * hx * d_gap * g
        + fint * hx * gap * dg * d_e;
    let tan_e = e.tan();
    let psi = e - phi;
    let tan_psi = psi.tan();
    let mut r = Map7::zeros();
    r[(1, 0)] = d_hx * tan_e + hx * (1.0 + tan_e * tan_e) * d_e;
    r[(3, 2)] = -d_hx * tan_psi - hx * (1.0 + tan_psi * tan_psi) * (d_e - d_phi);
    r
}

/// The untilted map E2 · B · E1.
fn untilted(d: &Dipole, rel: &Relativistic) -> Map7 {
    let hx = d.hx();
    let (e1, e2) = d.faces();
    edge_map(hx, e2, d.fint_exit(), d.gap)
        * body_map(d.length, d.k1, hx, rel)
        * edge_map(hx, e1, d.fint, d.gap)
}

pub fn dipole_map(d: &Dipole, rel: &Relativistic) -> Map7 {
    tilted(&untilted(d, rel), d.tilt)
}

pub fn dipole_map_derivative(d: &Dipole, rel: &Relativistic, key: Key) -> Map7 {
    if key == Key::Tilt {
        return tilted_tilt_derivative(&untilted(d, rel), d.tilt);
    }
    let hx = d.hx();
    let (e1, e2) = d.faces();
    let fint_exit = d.fint_exit();
    // Directions of the primitive quantities (body L, k1, hx; faces; fringe) along `key`.
    let mut d_length = 0.0;
    let mut d_k1 = 0.0;
    let mut d_hx = 0.0;
    let (mut d_e1, mut d_e2) = (0.0, 0.0);
    let (mut d_fint1, mut d_fint2) = (0.0, 0.0);
    let mut d_gap = 0.0;
    match key {
        Key::Length => {
            d_length = 1.0;
            d_hx = -d.angle / (d.length * d.length);
        }
        Key::Angle => {
            d_hx = 1.0 / d.length;
            if d.rbend {
                d_e1 = 0.5;
                d_e2 = 0.5;
            }
        }
        Key::K1 => d_k1 = 1.0,
        Key::E1 => d_e1 = 1.0,
        Key::E2 => d_e2 = 1.0,
        Key::Fint => {
            d_fint1 = 1.0;
            if d.fint_exit.is_none() {
                d_fint2 = 1.0;
            }
        }
        Key::FintExit => d_fint2 = 1.0,
        Key::Gap => d_gap = 1.0,
        other => unreachable!("a dipole has no key {}", other.name()),
    }
    let entry = edge_map(hx, e1, d.fint, d.gap);
    let body = body_map(d.length, d.k1, hx, rel);
    let exit = edge_map(hx, e2, fint_exit, d.gap);
    let d_entry = edge_map_jvp(hx, e1, d.fint, d.gap, d_hx, d_e1, d_fint1, d_gap);
    let d_body = body_map_jvp(d.length, d.k1, hx, rel, d_length, d_k1, d_hx);
    let d_exit = edge_map_jvp(hx, e2, fint_exit, d.gap, d_hx, d_e2, d_fint2, d_gap);
    let d_inner = d_exit * body * entry + exit * d_body * entry + exit * body * d_entry;
    tilted_jvp(&d_inner, d.tilt)
}

impl Optics for Dipole {
    key_table!("dipole" {
        Length => length,
        Angle => angle,
        K1 => k1,
        E1 => e1,
        E2 => e2,
        Fint => fint,
        FintExit => (fint_exit, set_fint_exit),
        Gap => gap,
        Tilt => tilt,
    });
    fn map(&self, rel: &Relativistic) -> Map7 {
        dipole_map(self, rel)
    }
    fn map_derivative(&self, rel: &Relativistic, key: Key) -> Map7 {
        dipole_map_derivative(self, rel, key)
    }
    fn map_energy_derivative(&self, rel: &Relativistic) -> Map7 {
        // The edges are energy-independent, the tilt linear: E2 · dB/dE · E1, tilted.
        let hx = self.hx();
        let (e1, e2) = self.faces();
        let d_inner = edge_map(hx, e2, self.fint_exit(), self.gap)
            * body_map_energy_derivative(self.length, self.k1, hx, rel)
            * edge_map(hx, e1, self.fint, self.gap);
        tilted_jvp(&d_inner, self.tilt)
    }
    fn couples_planes(&self, variable: &[Key]) -> bool {
        self.tilt != 0.0 || variable.contains(&Key::Tilt)
    }
    fn validate(&self) -> std::result::Result<(), (Key, String)> {
        if self.length.is_nan() || self.length <= 0.0 {
            return Err((
                Key::Length,
                format!(
                    "a bend needs a path length > 0 (hx = angle/length), got {}",
                    self.length
                ),
            ));
        }
        let (e1, e2) = self.faces();
        let what = if self.rbend {
            " (with angle/2 added, rbend)"
        } else {
            ""
        };
        for (key, e) in [(Key::E1, e1), (Key::E2, e2)] {
            if e.is_nan() || e.abs() >= 0.5 * std::f64::consts::PI - 1e-9 {
                return Err((
                    key,
                    format!("pole-face angle{what} {e} rad must be inside (−π/2, π/2)"),
                ));
            }
        }
        Ok(())
    }
}
