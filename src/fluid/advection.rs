//! Advection in flux form, A_c(u) = −Σ_d D⁻_d Φ^{c,d} (REFERENCE_SCHEME.md §5.1, jax-cfd
//! `advect_upwind` / `advect_van_leer` / `advect_linear`), and its adjoint.
//!
//! Family (c, d) is the flux of component u_c through the d-faces of u_c's control volumes: at face
//! p it transports c̃ (u_c interpolated to the face from the stencil u_c[p − e_d .. p + 2e_d]) with
//! the face velocity a = ½(u_d[p] + u_d[p + e_c]), Φ = c̃·a. The schemes differ only in c̃:
//! - upwind: the lower neighbour when a > 0, else the upper one (ties go up, as jax-cfd);
//! - central: the mean of the two neighbours (smooth; the scheme the FD checks use);
//! - van Leer: upwind plus the TVD correction ½|a|(1 − |a|Δt/h)·vl(Δ_up, Δ), with
//!   vl(p, q) = 2pq/(p + q) when pq > 0 and 0 otherwise (jax-cfd's nan-free form).
//!
//! The adjoint is written as a gather: each cell collects Φ̄·∂Φ/∂(its value) from the few faces
//! whose stencil contains it, so rows run in parallel without write conflicts.
//!
//! This file is the scheme: one face's flux and its partials. [`kernels`] applies it to the whole
//! grid fast (padded rows, row tiling over rayon tasks, an AVX2 compilation of the same code);
//! `tests/suite/fluid_operators.rs` ties the two bit for bit to a cell-by-cell transcription of the
//! definition.

use super::real::Real;

mod kernels;

pub use kernels::{advect, advect_vjp, advect_vjp_onto, set_wide_kernels, AdvectionScratch};

/// The face interpolation of the transported component.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Scheme {
    Upwind,
    VanLeer,
    Central,
}

impl Scheme {
    const fn from_code(code: u8) -> Scheme {
        match code {
            0 => Scheme::Upwind,
            1 => Scheme::VanLeer,
            _ => Scheme::Central,
        }
    }

    pub fn parse(name: &str) -> Option<Scheme> {
        match name {
            "upwind" => Some(Scheme::Upwind),
            "van_leer" => Some(Scheme::VanLeer),
            "central" => Some(Scheme::Central),
            _ => None,
        }
    }
}

/// The van Leer limited slope; its kink set (pq = 0) is measure zero. Both sides are computed
/// and one selected (no data-dependent branch: the signs of face velocities near the body and in
/// the wake are unpredictable, and a mispredicted branch costs more than the arithmetic). The
/// quotient is 2pq times the reciprocal of p + q, so that a dual number divides once, as f64
/// does (its tangent's quotient reuses the value's reciprocal).
#[inline(always)]
fn van_leer_slope<T: Real>(p: T, q: T) -> T {
    let pq = p * q;
    let limited = pq * 2.0 * (p + q).recip();
    if pq.value() > 0.0 {
        limited
    } else {
        T::cst(0.0)
    }
}

/// Φ at one face from the transported stencil (c₋₁, c₀, c₁, c₂) and the face velocity `a`;
/// `courant` is Δt/h.
#[inline(always)]
pub fn face_flux<T: Real>(scheme: Scheme, courant: f64, cm1: T, c0: T, c1: T, c2: T, a: T) -> T {
    let positive = a.value() > 0.0;
    match scheme {
        Scheme::Upwind => a * if positive { c0 } else { c1 },
        Scheme::Central => a * (c0 + c1) * 0.5,
        Scheme::VanLeer => {
            let magnitude = a.abs();
            let prefactor = magnitude * (T::cst(1.0) - magnitude * courant) * 0.5;
            let upwind = if positive { c0 } else { c1 };
            let upstream = if positive { c0 - cm1 } else { c2 - c1 };
            a * upwind + prefactor * van_leer_slope(upstream, c1 - c0)
        }
    }
}

/// ∂Φ/∂(c₋₁, c₀, c₁, c₂) and ∂Φ/∂a at one face, on the same branches as [`face_flux`].
#[inline(always)]
pub fn face_flux_partials(
    scheme: Scheme,
    courant: f64,
    cm1: f64,
    c0: f64,
    c1: f64,
    c2: f64,
    a: f64,
) -> ([f64; 4], f64) {
    let positive = a > 0.0;
    let (wp, wn) = if positive { (1.0, 0.0) } else { (0.0, 1.0) };
    match scheme {
        Scheme::Upwind => ([0.0, a * wp, a * wn, 0.0], c0 * wp + c1 * wn),
        Scheme::Central => ([0.0, 0.5 * a, 0.5 * a, 0.0], 0.5 * (c0 + c1)),
        Scheme::VanLeer => {
            let magnitude = a.abs();
            let prefactor = 0.5 * magnitude * (1.0 - magnitude * courant);
            let slope_da = 0.5 * (1.0 - 2.0 * magnitude * courant);
            let prefactor_da = if a < 0.0 { -slope_da } else { slope_da };
            // vl(p, q) = 2pq/(p+q): ∂p = 2q²/(p+q)², ∂q = 2p²/(p+q)²; p is the upstream jump.
            let p = if positive { c0 - cm1 } else { c2 - c1 };
            let q = c1 - c0;
            // 1/(p + q) where the limiter is active and 0 where it is not, so vl and both
            // partials vanish with it (a select, not a 0/1 factor: p + q may be 0 there).
            let inv = if p * q > 0.0 { 1.0 / (p + q) } else { 0.0 };
            let (q_inv, p_inv) = (q * inv, p * inv);
            let vl = 2.0 * p * q_inv;
            let (kp, kq) = (
                prefactor * (2.0 * q_inv * q_inv),
                prefactor * (2.0 * p_inv * p_inv),
            );
            // Positive: p = c0 − c₋₁. Negative: p = c2 − c1. Both: q = c1 − c0.
            let (partials, upwind) = if positive {
                ([-kp, a + kp - kq, kq, 0.0], c0)
            } else {
                ([0.0, -kq, a - kp + kq, kp], c1)
            };
            (partials, upwind + prefactor_da * vl)
        }
    }
}
