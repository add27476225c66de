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

use rayon::prelude::*;

use super::grid::{row_at, Grid};
use super::real::Real;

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
/// the wake are unpredictable, and a mispredicted branch costs more than the arithmetic).
#[inline(always)]
fn van_leer_slope<T: Real>(p: T, q: T) -> T {
    let pq = p * q;
    let limited = pq * 2.0 / (p + q);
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
            let sign = if a < 0.0 { -1.0 } else { 1.0 };
            let magnitude = a.abs();
            let prefactor = 0.5 * magnitude * (1.0 - magnitude * courant);
            let prefactor_da = 0.5 * sign * (1.0 - 2.0 * magnitude * courant);
            // vl(p, q) = 2pq/(p+q): ∂p = 2q²/(p+q)², ∂q = 2p²/(p+q)²; p is the upstream jump.
            let p = if positive { c0 - cm1 } else { c2 - c1 };
            let q = c1 - c0;
            // Selects, not a 0/1 factor: p + q may be 0 (then pq ≤ 0 and the slope is 0).
            let inv = 1.0 / (p + q);
            let active = p * q > 0.0;
            let vl = if active { 2.0 * p * q * inv } else { 0.0 };
            let dp = if active { 2.0 * q * q * inv * inv } else { 0.0 };
            let dq = if active { 2.0 * p * p * inv * inv } else { 0.0 };
            // Positive: p = c0 − c₋₁. Negative: p = c2 − c1. Both: q = c1 − c0.
            let (kp, kq) = (prefactor * dp, prefactor * dq);
            (
                [
                    -kp * wp,
                    a * wp + kp * wp - kq,
                    a * wn - kp * wn + kq,
                    kp * wn,
                ],
                c0 * wp + c1 * wn + prefactor_da * vl,
            )
        }
    }
}

/// Wrapped column index j + k for |k| ≤ 3 without a division.
#[inline(always)]
fn col(j: usize, k: isize, ny: usize) -> usize {
    if j >= 3 && j + 3 < ny {
        return (j as isize + k) as usize;
    }
    let t = j as isize + k;
    if t < 0 {
        (t + ny as isize) as usize
    } else if t >= ny as isize {
        (t - ny as isize) as usize
    } else {
        t as usize
    }
}

/// (j, j−1, j+1, j+2) wrapped, for every column: the interior first (plain offsets, so the
/// compiler can drop the bounds checks), then the three columns that wrap.
#[inline(always)]
fn columns(ny: usize) -> impl Iterator<Item = (usize, usize, usize, usize)> {
    (1..ny - 2).map(|j| (j, j - 1, j + 1, j + 2)).chain(
        [0, ny - 2, ny - 1]
            .into_iter()
            .map(move |j| (j, col(j, -1, ny), col(j, 1, ny), col(j, 2, ny))),
    )
}

/// Per-task row buffers of the advection operators (fluxes of the previous row on the way
/// forward, Φ̄-weighted face partials of a few rows on the way back), so every face is evaluated
/// once and rows still run in parallel. Owned by the solver: nothing is allocated per step.
#[derive(Debug, Clone)]
pub struct AdvectionScratch<T> {
    tasks: Vec<TaskRows<T>>,
}

#[derive(Debug, Clone)]
struct TaskRows<T> {
    /// Forward: Φ^{x,x} and Φ^{y,x} of the previous row.
    flux_xx: Vec<T>,
    flux_yx: Vec<T>,
    /// Adjoint: rings of face rows, [g₀..g₃, g_a] = Φ̄·∂Φ/∂(c₋₁, c₀, c₁, c₂, a).
    xx: Vec<[f64; 5]>,
    yx: Vec<[f64; 5]>,
    xy: Vec<[f64; 5]>,
    yy: Vec<[f64; 5]>,
}

/// Rows kept by the adjoint's rings: x-families need faces i−2..i+1, (x, y) needs i−1 and i.
const RING_X: usize = 4;
const RING_XY: usize = 2;

impl<T: Real> AdvectionScratch<T> {
    pub fn new(grid: &Grid) -> Self {
        let tasks = rayon::current_num_threads().max(1);
        let ny = grid.ny;
        AdvectionScratch {
            tasks: (0..tasks)
                .map(|_| TaskRows {
                    flux_xx: vec![T::default(); ny],
                    flux_yx: vec![T::default(); ny],
                    xx: vec![[0.0; 5]; RING_X * ny],
                    yx: vec![[0.0; 5]; RING_X * ny],
                    xy: vec![[0.0; 5]; RING_XY * ny],
                    yy: vec![[0.0; 5]; ny],
                })
                .collect(),
        }
    }

    fn rows_per_task(&self, grid: &Grid) -> usize {
        grid.nx.div_ceil(self.tasks.len())
    }
}

/// Φ^{x,x} and Φ^{y,x} (the x-faces) of row m into the two buffers.
#[inline(always)]
#[allow(clippy::too_many_arguments)]
fn x_face_fluxes<T: Real, const S: u8>(
    g: &Grid,
    courant: f64,
    ux: &[T],
    uy: &[T],
    m: usize,
    xx: &mut [T],
    yx: &mut [T],
) {
    let ny = g.ny;
    let (xm1, x0, xp1, xp2) = (
        row_at(ux, g, m, -1),
        row_at(ux, g, m, 0),
        row_at(ux, g, m, 1),
        row_at(ux, g, m, 2),
    );
    let (ym1, y0, yp1, yp2) = (
        row_at(uy, g, m, -1),
        row_at(uy, g, m, 0),
        row_at(uy, g, m, 1),
        row_at(uy, g, m, 2),
    );
    for j in 0..ny {
        let jp = col(j, 1, ny);
        xx[j] = face_flux(
            Scheme::from_code(S),
            courant,
            xm1[j],
            x0[j],
            xp1[j],
            xp2[j],
            (x0[j] + xp1[j]) * 0.5,
        );
        yx[j] = face_flux(
            Scheme::from_code(S),
            courant,
            ym1[j],
            y0[j],
            yp1[j],
            yp2[j],
            (x0[j] + x0[jp]) * 0.5,
        );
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
    scratch: &mut AdvectionScratch<T>,
) {
    // One monomorphised kernel per scheme: the scheme's branch is resolved at compile time.
    match scheme {
        Scheme::Upwind => advect_with::<T, 0>(grid, dt, ux, uy, scale, out_x, out_y, scratch),
        Scheme::VanLeer => advect_with::<T, 1>(grid, dt, ux, uy, scale, out_x, out_y, scratch),
        Scheme::Central => advect_with::<T, 2>(grid, dt, ux, uy, scale, out_x, out_y, scratch),
    }
}

#[allow(clippy::too_many_arguments)]
fn advect_with<T: Real, const S: u8>(
    grid: &Grid,
    dt: f64,
    ux: &[T],
    uy: &[T],
    scale: f64,
    out_x: &mut [T],
    out_y: &mut [T],
    scratch: &mut AdvectionScratch<T>,
) {
    let g = *grid;
    let ny = g.ny;
    let courant = dt / g.h;
    let c = scale / g.h;
    let block = scratch.rows_per_task(grid) * ny;
    out_x
        .par_chunks_mut(block)
        .zip(out_y.par_chunks_mut(block))
        .zip(scratch.tasks.par_iter_mut())
        .enumerate()
        .for_each(|(task, ((bx, by), rows))| {
            let first = task * block / ny;
            let TaskRows {
                flux_xx, flux_yx, ..
            } = rows;
            // Faces of row first − 1, then roll.
            x_face_fluxes::<T, S>(&g, courant, ux, uy, g.im(first), flux_xx, flux_yx);
            for (r, (ox, oy)) in bx.chunks_mut(ny).zip(by.chunks_mut(ny)).enumerate() {
                let i = first + r;
                let (x0, y0, yp1) = (
                    row_at(ux, &g, i, 0),
                    row_at(uy, &g, i, 0),
                    row_at(uy, &g, i, 1),
                );
                let (xm1, xp1, xp2) = (
                    row_at(ux, &g, i, -1),
                    row_at(ux, &g, i, 1),
                    row_at(ux, &g, i, 2),
                );
                let (ym1, yp2) = (row_at(uy, &g, i, -1), row_at(uy, &g, i, 2));
                // (x, y) and (y, y) faces of this row, rolled along j.
                let y_faces = |j: usize| {
                    let (jm1, jp1, jp2) = (col(j, -1, ny), col(j, 1, ny), col(j, 2, ny));
                    (
                        face_flux(
                            Scheme::from_code(S),
                            courant,
                            x0[jm1],
                            x0[j],
                            x0[jp1],
                            x0[jp2],
                            (y0[j] + yp1[j]) * 0.5,
                        ),
                        face_flux(
                            Scheme::from_code(S),
                            courant,
                            y0[jm1],
                            y0[j],
                            y0[jp1],
                            y0[jp2],
                            (y0[j] + y0[jp1]) * 0.5,
                        ),
                    )
                };
                let (mut fxy_m, mut fyy_m) = y_faces(ny - 1);
                for j in 0..ny {
                    let (xm1_, x0_, xp1_, xp2_) = (xm1[j], x0[j], xp1[j], xp2[j]);
                    let (ym1_, yp2_) = (ym1[j], yp2[j]);
                    let jp = col(j, 1, ny);
                    let fxx = face_flux(
                        Scheme::from_code(S),
                        courant,
                        xm1_,
                        x0_,
                        xp1_,
                        xp2_,
                        (x0_ + xp1_) * 0.5,
                    );
                    let fyx = face_flux(
                        Scheme::from_code(S),
                        courant,
                        ym1_,
                        y0[j],
                        yp1[j],
                        yp2_,
                        (x0_ + x0[jp]) * 0.5,
                    );
                    let (fxy, fyy) = y_faces(j);
                    ox[j] -= (fxx - flux_xx[j] + fxy - fxy_m) * c;
                    oy[j] -= (fyx - flux_yx[j] + fyy - fyy_m) * c;
                    flux_xx[j] = fxx;
                    flux_yx[j] = fyx;
                    fxy_m = fxy;
                    fyy_m = fyy;
                }
            }
        });
}

/// Φ̄-weighted partials of the x-faces ((x, x) and (y, x)) of row m.
#[inline(always)]
#[allow(clippy::too_many_arguments)]
fn x_face_partials<const S: u8>(
    g: &Grid,
    courant: f64,
    c: f64,
    ux: &[f64],
    uy: &[f64],
    obx: &[f64],
    oby: &[f64],
    m: usize,
    xx: &mut [[f64; 5]],
    yx: &mut [[f64; 5]],
) {
    let ny = g.ny;
    let (xm1, x0, xp1, xp2) = (
        row_at(ux, g, m, -1),
        row_at(ux, g, m, 0),
        row_at(ux, g, m, 1),
        row_at(ux, g, m, 2),
    );
    let (ym1, y0, yp1, yp2) = (
        row_at(uy, g, m, -1),
        row_at(uy, g, m, 0),
        row_at(uy, g, m, 1),
        row_at(uy, g, m, 2),
    );
    let (ox0, oxp) = (row_at(obx, g, m, 0), row_at(obx, g, m, 1));
    let (oy0, oyp) = (row_at(oby, g, m, 0), row_at(oby, g, m, 1));
    for (j, _, jp, _) in columns(ny) {
        let phi_bar = c * (oxp[j] - ox0[j]);
        let (d, da) = face_flux_partials(
            Scheme::from_code(S),
            courant,
            xm1[j],
            x0[j],
            xp1[j],
            xp2[j],
            0.5 * (x0[j] + xp1[j]),
        );
        xx[j] = [
            phi_bar * d[0],
            phi_bar * d[1],
            phi_bar * d[2],
            phi_bar * d[3],
            phi_bar * da,
        ];
        let phi_bar = c * (oyp[j] - oy0[j]);
        let (d, da) = face_flux_partials(
            Scheme::from_code(S),
            courant,
            ym1[j],
            y0[j],
            yp1[j],
            yp2[j],
            0.5 * (x0[j] + x0[jp]),
        );
        yx[j] = [
            phi_bar * d[0],
            phi_bar * d[1],
            phi_bar * d[2],
            phi_bar * d[3],
            phi_bar * da,
        ];
    }
}

/// Φ̄-weighted partials of the (x, y) faces of row m.
#[inline(always)]
#[allow(clippy::too_many_arguments)]
fn xy_face_partials<const S: u8>(
    g: &Grid,
    courant: f64,
    c: f64,
    ux: &[f64],
    uy: &[f64],
    obx: &[f64],
    m: usize,
    xy: &mut [[f64; 5]],
) {
    let ny = g.ny;
    let (x0, y0, yp1, ox0) = (
        row_at(ux, g, m, 0),
        row_at(uy, g, m, 0),
        row_at(uy, g, m, 1),
        row_at(obx, g, m, 0),
    );
    for (j, jm1, jp1, jp2) in columns(ny) {
        let phi_bar = c * (ox0[jp1] - ox0[j]);
        let (d, da) = face_flux_partials(
            Scheme::from_code(S),
            courant,
            x0[jm1],
            x0[j],
            x0[jp1],
            x0[jp2],
            0.5 * (y0[j] + yp1[j]),
        );
        xy[j] = [
            phi_bar * d[0],
            phi_bar * d[1],
            phi_bar * d[2],
            phi_bar * d[3],
            phi_bar * da,
        ];
    }
}

/// The rows of face partials a cell row gathers from: x-families at rows i−2..=i+1, (x, y) at
/// rows i−1 and i, (y, y) at row i.
struct GatherRows<'a> {
    xx: [&'a [[f64; 5]]; 4],
    yx: [&'a [[f64; 5]]; 4],
    xy: [&'a [[f64; 5]]; 2],
    yy: &'a [[f64; 5]],
}

impl GatherRows<'_> {
    /// (ū_x, ū_y) contributions of cell (i, j): transported entries from faces p − k·e_d
    /// (∂/∂c_k, k = −1..2 ↔ face offsets +1..−2), advecting ones from the two faces whose
    /// velocity average contains the cell.
    #[inline(always)]
    fn gather(&self, j: usize, jm2: usize, jm1: usize, jp1: usize) -> (f64, f64) {
        let [xm2, xm1, x0, xp1] = self.xx;
        let [ym2, ym1, y0, yp1] = self.yx;
        let [xym, xy0] = self.xy;
        let yy = self.yy;
        let gx = xp1[j][0]
            + x0[j][1]
            + xm1[j][2]
            + xm2[j][3]
            + xy0[jp1][0]
            + xy0[j][1]
            + xy0[jm1][2]
            + xy0[jm2][3]
            + 0.5 * (x0[j][4] + xm1[j][4])
            + 0.5 * (y0[j][4] + y0[jm1][4]);
        let gy = yp1[j][0]
            + y0[j][1]
            + ym1[j][2]
            + ym2[j][3]
            + yy[jp1][0]
            + yy[j][1]
            + yy[jm1][2]
            + yy[jm2][3]
            + 0.5 * (xy0[j][4] + xym[j][4])
            + 0.5 * (yy[j][4] + yy[jm1][4]);
        (gx, gy)
    }
}

/// The adjoint of [`advect`] at u: given ō (the cotangent of `out`), ū_c += (scale·∂A/∂u)ᵀ ō.
///
/// Φ̄^{c,d}[p] = scale·(ō_c[p + e_d] − ō_c[p])/h (A_c[p] holds −Φ[p]/h, A_c[p + e_d] +Φ[p]/h);
/// cell p then gathers Φ̄·∂Φ/∂c_k from the faces p − k·e_d of its own component's families and
/// ½Φ̄·∂Φ/∂a from the two faces whose velocity average contains it.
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
    scratch: &mut AdvectionScratch<f64>,
) {
    match scheme {
        Scheme::Upwind => advect_vjp_with::<0>(
            grid, dt, ux, uy, scale, out_bar_x, out_bar_y, ux_bar, uy_bar, scratch,
        ),
        Scheme::VanLeer => advect_vjp_with::<1>(
            grid, dt, ux, uy, scale, out_bar_x, out_bar_y, ux_bar, uy_bar, scratch,
        ),
        Scheme::Central => advect_vjp_with::<2>(
            grid, dt, ux, uy, scale, out_bar_x, out_bar_y, ux_bar, uy_bar, scratch,
        ),
    }
}

#[allow(clippy::too_many_arguments)]
fn advect_vjp_with<const S: u8>(
    grid: &Grid,
    dt: f64,
    ux: &[f64],
    uy: &[f64],
    scale: f64,
    out_bar_x: &[f64],
    out_bar_y: &[f64],
    ux_bar: &mut [f64],
    uy_bar: &mut [f64],
    scratch: &mut AdvectionScratch<f64>,
) {
    let g = *grid;
    let ny = g.ny;
    let courant = dt / g.h;
    let c = scale / g.h;
    let block = scratch.rows_per_task(grid) * ny;
    ux_bar
        .par_chunks_mut(block)
        .zip(uy_bar.par_chunks_mut(block))
        .zip(scratch.tasks.par_iter_mut())
        .enumerate()
        .for_each(|(task, ((bx_block, by_block), rows))| {
            let first = task * block / ny;
            let TaskRows { xx, yx, xy, yy, .. } = rows;
            // Ring slots follow the unwrapped row number, so wrapping never aliases two rows.
            let ring = |t: isize| (t.rem_euclid(RING_X as isize) as usize) * ny;
            let ring_xy = |t: isize| (t.rem_euclid(RING_XY as isize) as usize) * ny;
            // Warm up: x-faces of rows first−2, first−1, first; (x, y) faces of row first−1.
            for s in -2isize..=0 {
                let (a, b) = (ring(first as isize + s), ring(first as isize + s) + ny);
                let m = g.wrap_i(first, s);
                x_face_partials::<S>(
                    &g,
                    courant,
                    c,
                    ux,
                    uy,
                    out_bar_x,
                    out_bar_y,
                    m,
                    &mut xx[a..b],
                    &mut yx[a..b],
                );
            }
            let a = ring_xy(first as isize - 1);
            xy_face_partials::<S>(
                &g,
                courant,
                c,
                ux,
                uy,
                out_bar_x,
                g.im(first),
                &mut xy[a..a + ny],
            );
            for (r, (bx, by)) in bx_block
                .chunks_mut(ny)
                .zip(by_block.chunks_mut(ny))
                .enumerate()
            {
                let i = first + r;
                let t = i as isize;
                let (a, b) = (ring(t + 1), ring(t + 1) + ny);
                x_face_partials::<S>(
                    &g,
                    courant,
                    c,
                    ux,
                    uy,
                    out_bar_x,
                    out_bar_y,
                    g.ip(i),
                    &mut xx[a..b],
                    &mut yx[a..b],
                );
                let a = ring_xy(t);
                xy_face_partials::<S>(&g, courant, c, ux, uy, out_bar_x, i, &mut xy[a..a + ny]);
                // (y, y) faces of row i.
                {
                    let (y0, oy0) = (row_at(uy, &g, i, 0), row_at(out_bar_y, &g, i, 0));
                    for (j, jm1, jp1, jp2) in columns(ny) {
                        let phi_bar = c * (oy0[jp1] - oy0[j]);
                        let (d, da) = face_flux_partials(
                            Scheme::from_code(S),
                            courant,
                            y0[jm1],
                            y0[j],
                            y0[jp1],
                            y0[jp2],
                            0.5 * (y0[j] + y0[jp1]),
                        );
                        yy[j] = [
                            phi_bar * d[0],
                            phi_bar * d[1],
                            phi_bar * d[2],
                            phi_bar * d[3],
                            phi_bar * da,
                        ];
                    }
                }
                let rows = GatherRows {
                    xx: [ring(t - 2), ring(t - 1), ring(t), ring(t + 1)].map(|o| &xx[o..o + ny]),
                    yx: [ring(t - 2), ring(t - 1), ring(t), ring(t + 1)].map(|o| &yx[o..o + ny]),
                    xy: [ring_xy(t - 1), ring_xy(t)].map(|o| &xy[o..o + ny]),
                    yy: &yy[..ny],
                };
                // Interior columns without wrap-around (lets the bounds checks go), then the
                // two wrapped ones at each end.
                for j in 2..ny - 1 {
                    let (gx, gy) = rows.gather(j, j - 2, j - 1, j + 1);
                    bx[j] += gx;
                    by[j] += gy;
                }
                for j in [0, 1, ny - 1] {
                    let (gx, gy) = rows.gather(j, col(j, -2, ny), col(j, -1, ny), col(j, 1, ny));
                    bx[j] += gx;
                    by[j] += gy;
                }
            }
        });
}
