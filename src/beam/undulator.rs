//! Cheetah's `Undulator` (0.8.4): natural focusing of a planar/helical undulator of period λu and
//! deflection parameters Kx, Ky, as a pair of thick focusing planes and a modified R56:
//!
//!     ω_x = √2 π Kx / (λu γ β),   ω_y = √2 π Ky / (λu γ β)
//!     (y, py) plane: [cos ω_x L, sin(ω_x L)/ω_x; −ω_x sin ω_x L, cos ω_x L]
//!     (x, px) plane: the same with ω_y
//!     R56 = −L/γ² (1/β² + (Kx² + Ky²)/2)
//!
//! Kx focuses y and Ky focuses x: that is Cheetah's assignment, kept exactly so its lattices mean
//! the same thing here. The period must be > 0 (Cheetah silently takes ω = 0 otherwise).

use super::optics::{key_table, read_length, Key, Optics};
use super::species::Relativistic;
use super::Map7;
use crate::core::config::ConfigObject;
use crate::error::Result;

#[derive(Debug, Clone, PartialEq)]
pub struct Undulator {
    /// m
    pub length: f64,
    /// undulator period λu, m (> 0)
    pub period: f64,
    /// deflection parameters (dimensionless)
    pub kx: f64,
    pub ky: f64,
}

impl Undulator {
    pub fn from_config(obj: &mut ConfigObject) -> Result<Undulator> {
        Ok(Undulator {
            length: read_length(obj)?,
            period: obj.f64_or("period", 1.0)?,
            kx: obj.f64_or("kx", 0.0)?,
            ky: obj.f64_or("ky", 0.0)?,
        })
    }

    /// √2 π / (λu γ β): ω per unit K.
    fn spatial_frequency(&self, rel: &Relativistic) -> f64 {
        std::f64::consts::SQRT_2 * std::f64::consts::PI / (self.period * rel.gamma * rel.beta)
    }

    fn r56_factor(&self, rel: &Relativistic) -> f64 {
        -rel.igamma2 * (1.0 / (rel.beta * rel.beta) + 0.5 * (self.kx * self.kx + self.ky * self.ky))
    }
}

/// One focusing plane [c, s; t, c] of frequency ω over length L.
fn plane(omega: f64, length: f64) -> [f64; 3] {
    let phase = omega * length;
    let s = if phase == 0.0 {
        length
    } else {
        phase.sin() / phase * length
    };
    [phase.cos(), s, -phase.sin() * omega]
}

/// d(plane)/dL and d(plane)/dω.
fn plane_derivatives(omega: f64, length: f64) -> ([f64; 3], [f64; 3]) {
    let x = omega * length;
    let (sin, cos) = x.sin_cos();
    let d_length = [-omega * sin, cos, -omega * omega * cos];
    // d/dω sin(ωL)/ω = (x cos x − sin x)/ω², cancelling for small x: the series
    // −L³ω/3 (1 − x²/10 + x⁴/280) is exact to rounding below |x| = 1e-3.
    let ds = if x.abs() < 1e-3 {
        let x2 = x * x;
        -length * length * length * omega / 3.0 * (1.0 - x2 / 10.0 + x2 * x2 / 280.0)
    } else {
        (x * cos - sin) / (omega * omega)
    };
    let d_omega = [-length * sin, ds, -sin - x * cos];
    (d_length, d_omega)
}

/// Writes [c, s; t, c] (or its derivative) into the plane starting at `first`.
fn put_plane(r: &mut Map7, first: usize, p: [f64; 3]) {
    r[(first, first)] = p[0];
    r[(first, first + 1)] = p[1];
    r[(first + 1, first)] = p[2];
    r[(first + 1, first + 1)] = p[0];
}

pub fn undulator_map(u: &Undulator, rel: &Relativistic) -> Map7 {
    let f = u.spatial_frequency(rel);
    let mut r = Map7::identity();
    put_plane(&mut r, 0, plane(f * u.ky, u.length));
    put_plane(&mut r, 2, plane(f * u.kx, u.length));
    r[(4, 5)] = u.length * u.r56_factor(rel);
    r
}

pub fn undulator_map_derivative(u: &Undulator, rel: &Relativistic, key: Key) -> Map7 {
    let f = u.spatial_frequency(rel);
    let (omega_x, omega_y) = (f * u.kx, f * u.ky);
    let (dl_x, dw_x) = plane_derivatives(omega_x, u.length);
    let (dl_y, dw_y) = plane_derivatives(omega_y, u.length);
    let scale = |p: [f64; 3], s: f64| [p[0] * s, p[1] * s, p[2] * s];
    let mut r = Map7::zeros();
    match key {
        Key::Length => {
            put_plane(&mut r, 0, dl_y);
            put_plane(&mut r, 2, dl_x);
            r[(4, 5)] = u.r56_factor(rel);
        }
        Key::Period => {
            // dω/dλu = −ω/λu.
            put_plane(&mut r, 0, scale(dw_y, -omega_y / u.period));
            put_plane(&mut r, 2, scale(dw_x, -omega_x / u.period));
        }
        Key::Kx => {
            put_plane(&mut r, 2, scale(dw_x, f));
            r[(4, 5)] = -u.length * rel.igamma2 * u.kx;
        }
        Key::Ky => {
            put_plane(&mut r, 0, scale(dw_y, f));
            r[(4, 5)] = -u.length * rel.igamma2 * u.ky;
        }
        other => unreachable!("an undulator has no key {}", other.name()),
    }
    r
}

/// d(undulator_map)/dE: ω = k √2π/(λu γ β) moves by dω = −ω (dγ/γ + dβ/β), R56 through 1/γ²
/// and 1/β².
pub fn undulator_map_energy_derivative(u: &Undulator, rel: &Relativistic) -> Map7 {
    let d = rel.energy_tangent();
    let f = u.spatial_frequency(rel);
    let df = -f * (d.gamma / rel.gamma + d.beta / rel.beta);
    let (_, dw_x) = plane_derivatives(f * u.kx, u.length);
    let (_, dw_y) = plane_derivatives(f * u.ky, u.length);
    let scale = |p: [f64; 3], s: f64| [p[0] * s, p[1] * s, p[2] * s];
    let mut r = Map7::zeros();
    put_plane(&mut r, 0, scale(dw_y, u.ky * df));
    put_plane(&mut r, 2, scale(dw_x, u.kx * df));
    let beta3 = rel.beta * rel.beta * rel.beta;
    r[(4, 5)] = -u.length
        * (d.igamma2 * (1.0 / (rel.beta * rel.beta) + 0.5 * (u.kx * u.kx + u.ky * u.ky))
            - rel.igamma2 * 2.0 * d.beta / beta3);
    r
}

impl Optics for Undulator {
    key_table!("undulator" {
        Length => length,
        Period => period,
        Kx => kx,
        Ky => ky,
    });
    fn map(&self, rel: &Relativistic) -> Map7 {
        undulator_map(self, rel)
    }
    fn map_derivative(&self, rel: &Relativistic, key: Key) -> Map7 {
        undulator_map_derivative(self, rel, key)
    }
    fn map_energy_derivative(&self, rel: &Relativistic) -> Map7 {
        undulator_map_energy_derivative(self, rel)
    }
    fn couples_planes(&self, _variable: &[Key]) -> bool {
        false
    }
    fn validate(&self) -> std::result::Result<(), (Key, String)> {
        if self.period.is_nan() || self.period <= 0.0 {
            return Err((
                Key::Period,
                format!("the undulator period must be > 0 m, got {}", self.period),
            ));
        }
        Ok(())
    }
}
