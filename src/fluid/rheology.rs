//! Viscous stress divergence ∇·τ (SPEC §4 step 1, paper eq. 26) and its adjoint.
//!
//! - Newtonian: τ = 2νD, whose divergence on a divergence-free field is ν∇²u; we apply the
//!   5-point Laplacian on each component's own points, exactly as jax_ib's `diffuse`.
//! - Carreau–Yasuda: τ = 2η(γ̇)D with η(γ̇) = η∞ + (η0 − η∞)[1 + (λγ̇)^a]^((n−1)/a) and
//!   γ̇ = √(2 D:D + ε²), ε = 1e-6 (Sunol et al.'s jax_rheology). On the MAC grid D_xx and D_yy live
//!   at cell centres, D_xy at corners; γ̇ and η are taken at centres (D_xy averaged from the four
//!   corners), and τ_xy at a corner uses the mean η of its four centres. With η0 = η∞ this is
//!   ν(∇²u + ∇ div u), the Newtonian operator up to the round-off divergence of u.
//!
//! η is not clipped (jax_rheology clips to [1e-3, 1e3]) because a clip would make the
//! derivative with respect to the rheology parameters vanish; the explicit-diffusion guard
//! bounds η by max(η0, η∞) instead.

use rayon::prelude::*;

use super::grid::{
    add_laplacian_row, laplacian_dot_row, par_rows, par_rows2, row_at, row_sums, Grid,
};
use super::real::Real;

/// The γ̇ regulariser of jax_rheology, 1/s.
pub const SHEAR_RATE_EPSILON: f64 = 1e-6;

/// The fluid's constitutive law with its parameters (SI: m²/s for kinematic viscosities, s for λ).
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Rheology<T> {
    Newtonian {
        viscosity: T,
    },
    CarreauYasuda {
        eta_0: T,
        eta_inf: T,
        lambda: T,
        n: T,
        a: T,
    },
}

/// Cotangents of the rheology parameters, in the order of [`Rheology::parameter_names`].
pub type RheologyBar = [f64; 5];

impl<T: Real> Rheology<T> {
    /// The parameter names as they appear in theta paths (`"rheology.<name>"`).
    pub fn parameter_names(&self) -> &'static [&'static str] {
        match self {
            Rheology::Newtonian { .. } => &["viscosity"],
            Rheology::CarreauYasuda { .. } => &["eta_0", "eta_inf", "lambda", "n", "a"],
        }
    }

    pub fn parameters(&self) -> [T; 5] {
        let z = T::cst(0.0);
        match *self {
            Rheology::Newtonian { viscosity } => [viscosity, z, z, z, z],
            Rheology::CarreauYasuda {
                eta_0,
                eta_inf,
                lambda,
                n,
                a,
            } => [eta_0, eta_inf, lambda, n, a],
        }
    }

    pub fn set_parameter(&mut self, k: usize, value: T) {
        match self {
            Rheology::Newtonian { viscosity } => *viscosity = value,
            Rheology::CarreauYasuda {
                eta_0,
                eta_inf,
                lambda,
                n,
                a,
            } => *[eta_0, eta_inf, lambda, n, a][k] = value,
        }
    }

    /// The largest viscosity the law can produce (for the explicit-diffusion bound).
    pub fn max_viscosity(&self) -> f64 {
        match self {
            Rheology::Newtonian { viscosity } => viscosity.value(),
            Rheology::CarreauYasuda { eta_0, eta_inf, .. } => eta_0.value().max(eta_inf.value()),
        }
    }

    pub fn map<U: Real>(&self, f: impl Fn(T) -> U) -> Rheology<U> {
        match *self {
            Rheology::Newtonian { viscosity } => Rheology::Newtonian {
                viscosity: f(viscosity),
            },
            Rheology::CarreauYasuda {
                eta_0,
                eta_inf,
                lambda,
                n,
                a,
            } => Rheology::CarreauYasuda {
                eta_0: f(eta_0),
                eta_inf: f(eta_inf),
                lambda: f(lambda),
                n: f(n),
                a: f(a),
            },
        }
    }
}

/// η(γ̇) of the Carreau–Yasuda law.
#[inline(always)]
pub fn carreau_yasuda<T: Real>(eta_0: T, eta_inf: T, lambda: T, n: T, a: T, gamma: T) -> T {
    let z = ((lambda * gamma).ln() * a).exp();
    let g = ((z + 1.0).ln() * ((n - 1.0) / a)).exp();
    eta_inf + (eta_0 - eta_inf) * g
}

/// η, ∂η/∂γ̇ and ∂η/∂(η0, η∞, λ, n, a).
#[inline(always)]
pub fn carreau_yasuda_partials(p: [f64; 5], gamma: f64) -> (f64, f64, [f64; 5]) {
    let [eta_0, eta_inf, lambda, n, a] = p;
    let log_lg = (lambda * gamma).ln();
    let z = (a * log_lg).exp();
    let b = 1.0 + z;
    let log_b = b.ln();
    let e = (n - 1.0) / a;
    let g = (e * log_b).exp();
    let span = eta_0 - eta_inf;
    let eta = eta_inf + span * g;
    let dg_dgamma = g * e * a * z / (gamma * b);
    let dg_dlambda = g * e * a * z / (lambda * b);
    let dg_dn = g * log_b / a;
    let dg_da = g * (-(n - 1.0) / (a * a) * log_b + e * z * log_lg / b);
    (
        eta,
        span * dg_dgamma,
        [g, 1.0 - g, span * dg_dlambda, span * dg_dn, span * dg_da],
    )
}

/// Scratch fields of the Carreau–Yasuda operator (empty for a Newtonian fluid).
#[derive(Debug, Clone, Default)]
pub struct ViscousScratch<T> {
    fields: Vec<Vec<T>>,
    rows: Vec<[f64; 5]>,
}

impl<T: Real> ViscousScratch<T> {
    pub fn new(grid: &Grid, rheology: &Rheology<f64>) -> Self {
        let count = match rheology {
            Rheology::Newtonian { .. } => 0,
            Rheology::CarreauYasuda { .. } => 8,
        };
        ViscousScratch {
            fields: (0..count)
                .map(|_| vec![T::default(); grid.cells()])
                .collect(),
            rows: vec![[0.0; 5]; grid.nx],
        }
    }
}

/// D_xy at corner (i, j) = ((i+1)h, (j+1)h).
#[inline(always)]
fn strain_xy<T: Real>(g: &Grid, ux: &[T], uy: &[T], i: usize, j: usize) -> T {
    let n = g.ny;
    ((ux[i * n + g.jp(j)] - ux[i * n + j]) + (uy[g.ip(i) * n + j] - uy[i * n + j])) * (0.5 / g.h)
}

/// (D_xx, D_yy) at centre (i, j).
#[inline(always)]
fn strain_diagonal<T: Real>(g: &Grid, ux: &[T], uy: &[T], i: usize, j: usize) -> (T, T) {
    let n = g.ny;
    (
        (ux[i * n + j] - ux[g.im(i) * n + j]) / g.h,
        (uy[i * n + j] - uy[i * n + g.jm(j)]) / g.h,
    )
}

/// Mean of the four corners around centre (i, j).
#[inline(always)]
fn corners_to_centre<T: Real>(g: &Grid, f: &[T], i: usize, j: usize) -> T {
    let n = g.ny;
    let (im, jm) = (g.im(i), g.jm(j));
    (f[im * n + jm] + f[i * n + jm] + f[im * n + j] + f[i * n + j]) * 0.25
}

/// Mean of the four centres around corner (i, j).
#[inline(always)]
fn centres_to_corner<T: Real>(g: &Grid, f: &[T], i: usize, j: usize) -> T {
    let n = g.ny;
    let (ip, jp) = (g.ip(i), g.jp(j));
    (f[i * n + j] + f[ip * n + j] + f[i * n + jp] + f[ip * n + jp]) * 0.25
}

#[inline(always)]
fn shear_rate<T: Real>(dxx: T, dyy: T, dxy: T) -> T {
    ((dxx * dxx + dyy * dyy + dxy * dxy * 2.0) * 2.0 + SHEAR_RATE_EPSILON * SHEAR_RATE_EPSILON)
        .sqrt()
}

/// out += scale · ∇·τ(u).
#[allow(clippy::too_many_arguments)]
pub fn viscous<T: Real>(
    grid: &Grid,
    rheology: &Rheology<T>,
    ux: &[T],
    uy: &[T],
    scale: f64,
    out_x: &mut [T],
    out_y: &mut [T],
    scratch: &mut ViscousScratch<T>,
) {
    let g = *grid;
    let n = g.ny;
    match *rheology {
        Rheology::Newtonian { viscosity } => {
            let c = viscosity * scale;
            par_rows2(grid, out_x, out_y, |i, ox, oy| {
                add_laplacian_row(&g, ux, i, c, ox);
                add_laplacian_row(&g, uy, i, c, oy);
            });
        }
        Rheology::CarreauYasuda {
            eta_0,
            eta_inf,
            lambda,
            n: power,
            a,
        } => {
            let [dxy, eta, txx, tyy, txy, ..] = &mut scratch.fields[..] else {
                unreachable!("Carreau–Yasuda scratch has 8 fields")
            };
            par_rows(grid, dxy, |i, row| {
                for (j, v) in row.iter_mut().enumerate() {
                    *v = strain_xy(&g, ux, uy, i, j);
                }
            });
            let dxy = &*dxy;
            eta.par_chunks_mut(n)
                .zip(txx.par_chunks_mut(n))
                .zip(tyy.par_chunks_mut(n))
                .enumerate()
                .for_each(|(i, ((e, tx), ty))| {
                    for j in 0..n {
                        let (dxx, dyy) = strain_diagonal(&g, ux, uy, i, j);
                        let gamma = shear_rate(dxx, dyy, corners_to_centre(&g, dxy, i, j));
                        e[j] = carreau_yasuda(eta_0, eta_inf, lambda, power, a, gamma);
                        tx[j] = e[j] * dxx * 2.0;
                        ty[j] = e[j] * dyy * 2.0;
                    }
                });
            let eta = &*eta;
            par_rows(grid, txy, |i, row| {
                for (j, v) in row.iter_mut().enumerate() {
                    *v = centres_to_corner(&g, eta, i, j) * dxy[i * n + j] * 2.0;
                }
            });
            let (txx, tyy, txy) = (&*txx, &*tyy, &*txy);
            let c = scale / g.h;
            par_rows2(grid, out_x, out_y, |i, ox, oy| {
                let (ip, im) = (g.ip(i), g.im(i));
                for j in 0..n {
                    let (jp, jm) = (g.jp(j), g.jm(j));
                    ox[j] +=
                        (txx[ip * n + j] - txx[i * n + j] + txy[i * n + j] - txy[i * n + jm]) * c;
                    oy[j] +=
                        (txy[i * n + j] - txy[im * n + j] + tyy[i * n + jp] - tyy[i * n + j]) * c;
                }
            });
        }
    }
}

/// The adjoint of [`viscous`] at (u, rheology): ū += (scale·∂(∇·τ)/∂u)ᵀ ō and
/// rheology_bar += (scale·∂(∇·τ)/∂params)ᵀ ō.
#[allow(clippy::too_many_arguments)]
pub fn viscous_vjp(
    grid: &Grid,
    rheology: &Rheology<f64>,
    ux: &[f64],
    uy: &[f64],
    scale: f64,
    out_bar_x: &[f64],
    out_bar_y: &[f64],
    ux_bar: &mut [f64],
    uy_bar: &mut [f64],
    rheology_bar: &mut RheologyBar,
    scratch: &mut ViscousScratch<f64>,
) {
    let g = *grid;
    let n = g.ny;
    match *rheology {
        Rheology::Newtonian { viscosity } => {
            // L is symmetric: ū += scale·ν L ō; ν̄ += scale Σ ō·L u.
            let c = viscosity * scale;
            par_rows2(grid, ux_bar, uy_bar, |i, bx, by| {
                add_laplacian_row(&g, out_bar_x, i, c, bx);
                add_laplacian_row(&g, out_bar_y, i, c, by);
            });
            let [dot, ..] = row_sums(&mut scratch.rows, |i| {
                let (wx, wy) = (row_at(out_bar_x, &g, i, 0), row_at(out_bar_y, &g, i, 0));
                let s = laplacian_dot_row(&g, ux, i, wx) + laplacian_dot_row(&g, uy, i, wy);
                [s, 0.0, 0.0, 0.0, 0.0]
            });
            rheology_bar[0] += scale * dot;
        }
        Rheology::CarreauYasuda {
            eta_0,
            eta_inf,
            lambda,
            n: power,
            a,
        } => {
            let params = [eta_0, eta_inf, lambda, power, a];
            let [dxy, eta, eta_n_bar, dxy_bar, dxx_bar, dyy_bar, dxyc_bar, eta_c_bar] =
                &mut scratch.fields[..]
            else {
                unreachable!("Carreau–Yasuda scratch has 8 fields")
            };
            let c = scale / g.h;
            // Cotangents of the stresses from ō (the transposed divergence).
            let txx_bar =
                |i: usize, j: usize| (out_bar_x[g.im(i) * n + j] - out_bar_x[i * n + j]) * c;
            let tyy_bar =
                |i: usize, j: usize| (out_bar_y[i * n + g.jm(j)] - out_bar_y[i * n + j]) * c;
            let txy_bar = |i: usize, j: usize| {
                (out_bar_x[i * n + j] - out_bar_x[i * n + g.jp(j)] + out_bar_y[i * n + j]
                    - out_bar_y[g.ip(i) * n + j])
                    * c
            };
            // Forward intermediates.
            par_rows(grid, dxy, |i, row| {
                for (j, v) in row.iter_mut().enumerate() {
                    *v = strain_xy(&g, ux, uy, i, j);
                }
            });
            let dxy = &*dxy;
            par_rows(grid, eta, |i, row| {
                for (j, v) in row.iter_mut().enumerate() {
                    let (dxx, dyy) = strain_diagonal(&g, ux, uy, i, j);
                    let gamma = shear_rate(dxx, dyy, corners_to_centre(&g, dxy, i, j));
                    *v = carreau_yasuda(eta_0, eta_inf, lambda, power, a, gamma);
                }
            });
            let eta = &*eta;
            // Corners: τ_xy = 2 η_n D_xy.
            par_rows2(grid, eta_n_bar, dxy_bar, |i, en, db| {
                for j in 0..n {
                    let tb = txy_bar(i, j);
                    en[j] = 2.0 * dxy[i * n + j] * tb;
                    db[j] = 2.0 * centres_to_corner(&g, eta, i, j) * tb;
                }
            });
            let eta_n_bar = &*eta_n_bar;
            // Centres: τ_xx = 2ηD_xx, τ_yy = 2ηD_yy, η = η(γ̇(D)).
            dxx_bar
                .par_chunks_mut(n)
                .zip(dyy_bar.par_chunks_mut(n))
                .zip(dxyc_bar.par_chunks_mut(n))
                .zip(eta_c_bar.par_chunks_mut(n))
                .enumerate()
                .for_each(|(i, (((bxx, byy), bxy), be))| {
                    for j in 0..n {
                        let (dxx, dyy) = strain_diagonal(&g, ux, uy, i, j);
                        let dxyc = corners_to_centre(&g, dxy, i, j);
                        let gamma = shear_rate(dxx, dyy, dxyc);
                        let (e, de_dgamma, _) = carreau_yasuda_partials(params, gamma);
                        let (tbx, tby) = (txx_bar(i, j), tyy_bar(i, j));
                        let eb = 2.0 * dxx * tbx
                            + 2.0 * dyy * tby
                            + corners_to_centre(&g, eta_n_bar, i, j);
                        let gb = eb * de_dgamma;
                        be[j] = eb;
                        bxx[j] = 2.0 * e * tbx + gb * 2.0 * dxx / gamma;
                        byy[j] = 2.0 * e * tby + gb * 2.0 * dyy / gamma;
                        bxy[j] = gb * 4.0 * dxyc / gamma;
                    }
                });
            let (dxx_bar, dyy_bar, dxyc_bar, eta_c_bar) =
                (&*dxx_bar, &*dyy_bar, &*dxyc_bar, &*eta_c_bar);
            let sums = row_sums(&mut scratch.rows, |i| {
                let mut s = [0.0; 5];
                for j in 0..n {
                    let (dxx, dyy) = strain_diagonal(&g, ux, uy, i, j);
                    let gamma = shear_rate(dxx, dyy, corners_to_centre(&g, dxy, i, j));
                    let (_, _, dp) = carreau_yasuda_partials(params, gamma);
                    for k in 0..5 {
                        s[k] += eta_c_bar[i * n + j] * dp[k];
                    }
                }
                s
            });
            for k in 0..5 {
                rheology_bar[k] += sums[k];
            }
            // Corners: D_xy at centres is the mean of its four corners.
            par_rows(grid, dxy_bar, |i, row| {
                for (j, v) in row.iter_mut().enumerate() {
                    *v += centres_to_corner(&g, dxyc_bar, i, j);
                }
            });
            let dxy_bar = &*dxy_bar;
            let inv_h = 1.0 / g.h;
            par_rows2(grid, ux_bar, uy_bar, |i, bx, by| {
                let (ip, im) = (g.ip(i), g.im(i));
                for j in 0..n {
                    let (jp, jm) = (g.jp(j), g.jm(j));
                    bx[j] += (dxx_bar[i * n + j] - dxx_bar[ip * n + j]) * inv_h
                        + 0.5 * (dxy_bar[i * n + jm] - dxy_bar[i * n + j]) * inv_h;
                    by[j] += (dyy_bar[i * n + j] - dyy_bar[i * n + jp]) * inv_h
                        + 0.5 * (dxy_bar[im * n + j] - dxy_bar[i * n + j]) * inv_h;
                }
            });
        }
    }
}
