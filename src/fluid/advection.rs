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

use super::grid::{par_rows2, row_at, rows_around, Grid};
use super::real::Real;

/// The face interpolation of the transported component.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Scheme {
    Upwind,
    VanLeer,
    Central,
}

impl Scheme {
    pub fn parse(name: &str) -> Option<Scheme> {
        match name {
            "upwind" => Some(Scheme::Upwind),
            "van_leer" => Some(Scheme::VanLeer),
            "central" => Some(Scheme::Central),
            _ => None,
        }
    }
}

/// The van Leer limited slope; its kink set (pq = 0) is measure zero.
#[inline(always)]
fn van_leer_slope<T: Real>(p: T, q: T) -> T {
    if p.value() * q.value() > 0.0 {
        p * q * 2.0 / (p + q)
    } else {
        T::cst(0.0)
    }
}

/// Φ at one face from the transported stencil (c₋₁, c₀, c₁, c₂) and the face velocity `a`;
/// `courant` is Δt/h.
#[inline(always)]
pub fn face_flux<T: Real>(scheme: Scheme, courant: f64, cm1: T, c0: T, c1: T, c2: T, a: T) -> T {
    match scheme {
        Scheme::Upwind => {
            if a.value() > 0.0 {
                a * c0
            } else {
                a * c1
            }
        }
        Scheme::Central => a * (c0 + c1) * 0.5,
        Scheme::VanLeer => {
            let magnitude = a.abs();
            let prefactor = magnitude * (T::cst(1.0) - magnitude * courant) * 0.5;
            if a.value() > 0.0 {
                a * c0 + prefactor * van_leer_slope(c0 - cm1, c1 - c0)
            } else {
                a * c1 + prefactor * van_leer_slope(c2 - c1, c1 - c0)
            }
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
    match scheme {
        Scheme::Upwind => {
            if a > 0.0 {
                ([0.0, a, 0.0, 0.0], c0)
            } else {
                ([0.0, 0.0, a, 0.0], c1)
            }
        }
        Scheme::Central => ([0.0, 0.5 * a, 0.5 * a, 0.0], 0.5 * (c0 + c1)),
        Scheme::VanLeer => {
            let sign = if a < 0.0 { -1.0 } else { 1.0 };
            let magnitude = a.abs();
            let prefactor = 0.5 * magnitude * (1.0 - magnitude * courant);
            let prefactor_da = 0.5 * sign * (1.0 - 2.0 * magnitude * courant);
            // vl(p, q) = 2pq/(p+q): ∂p = 2q²/(p+q)², ∂q = 2p²/(p+q)².
            let slope = |p: f64, q: f64| -> (f64, f64, f64) {
                if p * q > 0.0 {
                    let s = p + q;
                    (
                        2.0 * p * q / s,
                        2.0 * q * q / (s * s),
                        2.0 * p * p / (s * s),
                    )
                } else {
                    (0.0, 0.0, 0.0)
                }
            };
            if a > 0.0 {
                let (vl, dp, dq) = slope(c0 - cm1, c1 - c0);
                (
                    [
                        -prefactor * dp,
                        a + prefactor * (dp - dq),
                        prefactor * dq,
                        0.0,
                    ],
                    c0 + prefactor_da * vl,
                )
            } else {
                let (vl, dp, dq) = slope(c2 - c1, c1 - c0);
                (
                    [
                        0.0,
                        -prefactor * dq,
                        a + prefactor * (dq - dp),
                        prefactor * dp,
                    ],
                    c1 + prefactor_da * vl,
                )
            }
        }
    }
}

/// out_c += scale · A_c(u) for c = x, y.
#[allow(clippy::too_many_arguments)]
pub fn advect<T: Real>(
    grid: &Grid,
    scheme: Scheme,
    dt: f64,
    ux: &[T],
    uy: &[T],
    scale: f64,
    out_x: &mut [T],
    out_y: &mut [T],
) {
    let g = *grid;
    let n = g.ny;
    let courant = dt / g.h;
    let c = scale / g.h;
    par_rows2(grid, out_x, out_y, |i, ox, oy| {
        let row = |f, k| row_at(f, &g, i, k);
        let (xm2, xm1, x0, xp1, xp2) =
            (row(ux, -2), row(ux, -1), row(ux, 0), row(ux, 1), row(ux, 2));
        let (ym2, ym1, y0, yp1, yp2) =
            (row(uy, -2), row(uy, -1), row(uy, 0), row(uy, 1), row(uy, 2));
        let flux = |cm1, c0, c1, c2, a| face_flux(scheme, courant, cm1, c0, c1, c2, a);
        for j in 0..n {
            let (jm2, jm1, jp1, jp2) = (g.wrap_j(j, -2), g.jm(j), g.jp(j), g.wrap_j(j, 2));
            // (x, x): faces i and i-1 along x, face velocity from u_x.
            let fxx = flux(xm1[j], x0[j], xp1[j], xp2[j], (x0[j] + xp1[j]) * 0.5);
            let fxx_m = flux(xm2[j], xm1[j], x0[j], xp1[j], (xm1[j] + x0[j]) * 0.5);
            // (x, y): faces j and j-1 along y, face velocity from u_y averaged along x.
            let fxy = flux(x0[jm1], x0[j], x0[jp1], x0[jp2], (y0[j] + yp1[j]) * 0.5);
            let fxy_m = flux(x0[jm2], x0[jm1], x0[j], x0[jp1], (y0[jm1] + yp1[jm1]) * 0.5);
            // (y, x): faces i and i-1 along x, face velocity from u_x averaged along y.
            let fyx = flux(ym1[j], y0[j], yp1[j], yp2[j], (x0[j] + x0[jp1]) * 0.5);
            let fyx_m = flux(ym2[j], ym1[j], y0[j], yp1[j], (xm1[j] + xm1[jp1]) * 0.5);
            // (y, y): faces j and j-1 along y.
            let fyy = flux(y0[jm1], y0[j], y0[jp1], y0[jp2], (y0[j] + y0[jp1]) * 0.5);
            let fyy_m = flux(y0[jm2], y0[jm1], y0[j], y0[jp1], (y0[jm1] + y0[j]) * 0.5);
            ox[j] -= (fxx - fxx_m + fxy - fxy_m) * c;
            oy[j] -= (fyx - fyx_m + fyy - fyy_m) * c;
        }
    });
}

/// The adjoint of [`advect`] at u: given ō (the cotangent of `out`), ū_c += (scale·∂A/∂u)ᵀ ō.
#[allow(clippy::too_many_arguments)]
pub fn advect_vjp(
    grid: &Grid,
    scheme: Scheme,
    dt: f64,
    ux: &[f64],
    uy: &[f64],
    scale: f64,
    out_bar_x: &[f64],
    out_bar_y: &[f64],
    ux_bar: &mut [f64],
    uy_bar: &mut [f64],
) {
    let g = *grid;
    let n = g.ny;
    let courant = dt / g.h;
    // Φ̄^{c,d}[p] = scale·(ō_c[p + e_d] − ō_c[p])/h: A_c[p] holds −Φ[p]/h and A_c[p+e_d] +Φ[p]/h.
    let c = scale / g.h;
    par_rows2(grid, ux_bar, uy_bar, |i, bx, by| {
        let (ux_r, uy_r, ox_r, oy_r) = (
            rows_around(ux, &g, i),
            rows_around(uy, &g, i),
            rows_around(out_bar_x, &g, i),
            rows_around(out_bar_y, &g, i),
        );
        // Row offset r in -3..=3 is index r + 3.
        let at = |rows: &[&[f64]; 7], r: isize, j: usize| rows[(r + 3) as usize][j];
        let partials = |cm1, c0, c1, c2, a| face_flux_partials(scheme, courant, cm1, c0, c1, c2, a);
        for j in 0..n {
            let jj = |k: isize| g.wrap_j(j, k);
            let mut gx = 0.0;
            let mut gy = 0.0;
            // (x, x): faces m = i + s, s = -2..=1; cell i is stencil entry k = -s of face m.
            for s in -2isize..=1 {
                let (d, da) = partials(
                    at(&ux_r, s - 1, j),
                    at(&ux_r, s, j),
                    at(&ux_r, s + 1, j),
                    at(&ux_r, s + 2, j),
                    0.5 * (at(&ux_r, s, j) + at(&ux_r, s + 1, j)),
                );
                let phi_bar = c * (at(&ox_r, s + 1, j) - at(&ox_r, s, j));
                gx += phi_bar * d[(1 - s) as usize];
                if s == -1 || s == 0 {
                    gx += 0.5 * phi_bar * da;
                }
            }
            // (x, y): faces (i, j + s); face velocity ½(u_y[i, j+s] + u_y[i+1, j+s]).
            for s in -2isize..=1 {
                let (d, da) = partials(
                    ux_r[3][jj(s - 1)],
                    ux_r[3][jj(s)],
                    ux_r[3][jj(s + 1)],
                    ux_r[3][jj(s + 2)],
                    0.5 * (uy_r[3][jj(s)] + uy_r[4][jj(s)]),
                );
                let phi_bar = c * (ox_r[3][jj(s + 1)] - ox_r[3][jj(s)]);
                gx += phi_bar * d[(1 - s) as usize];
                // u_y[i, j] is the face velocity's first term at face (i, j) and the second
                // at face (i-1, j): handled below with the (x, y) faces of rows i and i-1.
                let _ = da;
            }
            // Advecting u_y through the (x, y) faces (i, j) and (i-1, j).
            for r in [-1isize, 0] {
                let (_, da) = partials(
                    at(&ux_r, r, jj(-1)),
                    at(&ux_r, r, j),
                    at(&ux_r, r, jj(1)),
                    at(&ux_r, r, jj(2)),
                    0.5 * (at(&uy_r, r, j) + at(&uy_r, r + 1, j)),
                );
                let phi_bar = c * (at(&ox_r, r, jj(1)) - at(&ox_r, r, j));
                gy += 0.5 * phi_bar * da;
            }
            // (y, x): faces (i + s, j); face velocity ½(u_x[i+s, j] + u_x[i+s, j+1]).
            for s in -2isize..=1 {
                let (d, _) = partials(
                    at(&uy_r, s - 1, j),
                    at(&uy_r, s, j),
                    at(&uy_r, s + 1, j),
                    at(&uy_r, s + 2, j),
                    0.5 * (at(&ux_r, s, j) + at(&ux_r, s, jj(1))),
                );
                let phi_bar = c * (at(&oy_r, s + 1, j) - at(&oy_r, s, j));
                gy += phi_bar * d[(1 - s) as usize];
            }
            // Advecting u_x through the (y, x) faces (i, j) and (i, j-1).
            for s in [-1isize, 0] {
                let (_, da) = partials(
                    uy_r[2][jj(s)],
                    uy_r[3][jj(s)],
                    uy_r[4][jj(s)],
                    uy_r[5][jj(s)],
                    0.5 * (ux_r[3][jj(s)] + ux_r[3][jj(s + 1)]),
                );
                let phi_bar = c * (oy_r[4][jj(s)] - oy_r[3][jj(s)]);
                gx += 0.5 * phi_bar * da;
            }
            // (y, y): faces (i, j + s); face velocity ½(u_y[i, j+s] + u_y[i, j+s+1]).
            for s in -2isize..=1 {
                let (d, da) = partials(
                    uy_r[3][jj(s - 1)],
                    uy_r[3][jj(s)],
                    uy_r[3][jj(s + 1)],
                    uy_r[3][jj(s + 2)],
                    0.5 * (uy_r[3][jj(s)] + uy_r[3][jj(s + 1)]),
                );
                let phi_bar = c * (oy_r[3][jj(s + 1)] - oy_r[3][jj(s)]);
                gy += phi_bar * d[(1 - s) as usize];
                if s == -1 || s == 0 {
                    gy += 0.5 * phi_bar * da;
                }
            }
            bx[j] += gx;
            by[j] += gy;
        }
    });
}
