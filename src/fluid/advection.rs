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

/// Wrapped columns kept on each side of a padded row: the y-face stencils reach j − 1 .. j + 2
/// and the adjoint's gather j − 2 .. j + 1, so with the halo every stencil is a plain offset and
/// the loops over a row have no wrap-around, no bounds checks and vectorise.
const HALO: usize = 2;

/// `dst[HALO + j] = src[j wrapped]` for j = −HALO .. ny + HALO.
#[inline(always)]
fn pad_row<X: Copy>(src: &[X], dst: &mut [X]) {
    let ny = src.len();
    dst[HALO..HALO + ny].copy_from_slice(src);
    dst[..HALO].copy_from_slice(&src[ny - HALO..]);
    dst[HALO + ny..HALO + ny + HALO].copy_from_slice(&src[..HALO]);
}

/// Fills the halo of a padded row whose interior `HALO .. HALO + ny` is already written.
#[inline(always)]
fn wrap_halo(row: &mut [f64], ny: usize) {
    row.copy_within(ny..ny + HALO, 0);
    row.copy_within(HALO..2 * HALO, ny + HALO);
}

/// The stencil rows (c₋₁, c₀, c₁, c₂) of the y-faces of a padded row, aligned at column 0.
#[inline(always)]
fn y_stencil<X>(padded: &[X]) -> [&[X]; 4] {
    [
        &padded[HALO - 1..],
        &padded[HALO..],
        &padded[HALO + 1..],
        &padded[HALO + 2..],
    ]
}

/// Column 0 of a padded row shifted by `k` columns.
#[inline(always)]
fn shifted<X>(padded: &[X], k: isize) -> &[X] {
    &padded[(HALO as isize + k) as usize..]
}

/// Per-task row buffers of the advection operators (fluxes of the previous row on the way
/// forward, Φ̄-weighted face partials of a few rows on the way back, padded copies of the rows
/// whose y-faces are evaluated), so every face is evaluated once and rows still run in
/// parallel. Owned by the solver: nothing is allocated per step.
#[derive(Debug, Clone)]
pub struct AdvectionScratch<T> {
    tasks: Vec<TaskRows<T>>,
}

#[derive(Debug, Clone)]
struct TaskRows<T> {
    /// Forward: Φ^{x,x} and Φ^{y,x} of the previous row.
    flux_xx: Vec<T>,
    flux_yx: Vec<T>,
    /// Forward: Φ^{x,y} and Φ^{y,y} of the current row, slot j + 1 holding face j (slot 0 is
    /// face −1, i.e. ny − 1).
    flux_xy: Vec<T>,
    flux_yy: Vec<T>,
    /// Forward: padded u_x and u_y rows.
    pad_x: Vec<T>,
    pad_y: Vec<T>,
    /// Adjoint: rings of padded face rows, struct of arrays: row `slot`, entry k of
    /// [g₀..g₃, g_a] = Φ̄·∂Φ/∂(c₋₁, c₀, c₁, c₂, a) starts at (5·slot + k)·(ny + 2·HALO).
    xx: Vec<f64>,
    yx: Vec<f64>,
    xy: Vec<f64>,
    yy: Vec<f64>,
    /// Adjoint: padded rows of u_x, u_y, ō_x, ō_y.
    bar_pads: [Vec<f64>; 4],
}

/// Rows kept by the adjoint's rings: x-families need faces i−2..i+1, (x, y) needs i−1 and i.
const RING_X: usize = 4;
const RING_XY: usize = 2;

impl<T: Real> AdvectionScratch<T> {
    pub fn new(grid: &Grid) -> Self {
        let tasks = rayon::current_num_threads().max(1);
        let ny = grid.ny;
        let w = ny + 2 * HALO;
        AdvectionScratch {
            tasks: (0..tasks)
                .map(|_| TaskRows {
                    flux_xx: vec![T::default(); ny],
                    flux_yx: vec![T::default(); ny],
                    flux_xy: vec![T::default(); ny + 1],
                    flux_yy: vec![T::default(); ny + 1],
                    pad_x: vec![T::default(); w],
                    pad_y: vec![T::default(); w],
                    xx: vec![0.0; RING_X * 5 * w],
                    yx: vec![0.0; RING_X * 5 * w],
                    xy: vec![0.0; RING_XY * 5 * w],
                    yy: vec![0.0; 5 * w],
                    bar_pads: std::array::from_fn(|_| vec![0.0; w]),
                })
                .collect(),
        }
    }

    fn rows_per_task(&self, grid: &Grid) -> usize {
        grid.nx.div_ceil(self.tasks.len())
    }
}

/// out[j] = Φ at the faces with stencil (c₋₁, c₀, c₁, c₂)[j] and face velocity ½(a₀ + a₁)[j].
#[inline(always)]
fn flux_row<T: Real, const S: u8>(courant: f64, c: [&[T]; 4], a: [&[T]; 2], out: &mut [T]) {
    let n = out.len();
    let (cm1, c0, c1, c2) = (&c[0][..n], &c[1][..n], &c[2][..n], &c[3][..n]);
    let (a0, a1) = (&a[0][..n], &a[1][..n]);
    for j in 0..n {
        out[j] = face_flux(
            Scheme::from_code(S),
            courant,
            cm1[j],
            c0[j],
            c1[j],
            c2[j],
            (a0[j] + a1[j]) * 0.5,
        );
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
    pad_x: &mut [T],
    xx: &mut [T],
    yx: &mut [T],
) {
    let [xm1, x0, xp1, xp2] = [-1, 0, 1, 2].map(|k| row_at(ux, g, m, k));
    let ys = [-1, 0, 1, 2].map(|k| row_at(uy, g, m, k));
    pad_row(x0, pad_x);
    flux_row::<T, S>(courant, [xm1, x0, xp1, xp2], [x0, xp1], xx);
    flux_row::<T, S>(courant, ys, [x0, shifted(pad_x, 1)], yx);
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

/// What every task of the forward operator reads.
#[derive(Clone, Copy)]
struct Forward<'a, T> {
    g: Grid,
    courant: f64,
    c: f64,
    ux: &'a [T],
    uy: &'a [T],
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
    let f = Forward {
        g: *grid,
        courant: dt / grid.h,
        c: scale / grid.h,
        ux,
        uy,
    };
    let ny = grid.ny;
    let block = scratch.rows_per_task(grid) * ny;
    out_x
        .par_chunks_mut(block)
        .zip(out_y.par_chunks_mut(block))
        .zip(scratch.tasks.par_iter_mut())
        .enumerate()
        .for_each(|(task, ((bx, by), rows))| {
            let first = task * block / ny;
            #[cfg(target_arch = "x86_64")]
            if is_x86_feature_detected!("avx2") {
                // SAFETY: the CPU supports AVX2 (checked just above), the only requirement of
                // the target-feature function.
                return unsafe { forward_block_avx2::<T, S>(&f, first, bx, by, rows) };
            }
            forward_block::<T, S>(&f, first, bx, by, rows)
        });
}

/// [`forward_block`] compiled for AVX2 (the library ships for generic x86-64, so the wide
/// version is picked at run time). Same source, same operations: only the vector width differs.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2")]
unsafe fn forward_block_avx2<T: Real, const S: u8>(
    f: &Forward<T>,
    first: usize,
    bx: &mut [T],
    by: &mut [T],
    rows: &mut TaskRows<T>,
) {
    forward_block::<T, S>(f, first, bx, by, rows)
}

/// The rows `first ..` of the output (`bx`, `by` hold whole rows).
#[inline(always)]
fn forward_block<T: Real, const S: u8>(
    f: &Forward<T>,
    first: usize,
    bx: &mut [T],
    by: &mut [T],
    rows: &mut TaskRows<T>,
) {
    let Forward {
        g,
        courant,
        c,
        ux,
        uy,
    } = *f;
    let ny = g.ny;
    let TaskRows {
        flux_xx,
        flux_yx,
        flux_xy,
        flux_yy,
        pad_x,
        pad_y,
        ..
    } = rows;
    // Faces of row first − 1, then roll.
    x_face_fluxes::<T, S>(&g, courant, ux, uy, g.im(first), pad_x, flux_xx, flux_yx);
    for (r, (ox, oy)) in bx.chunks_mut(ny).zip(by.chunks_mut(ny)).enumerate() {
        let i = first + r;
        let [xm1, x0, xp1, xp2] = [-1, 0, 1, 2].map(|k| row_at(ux, &g, i, k));
        let [ym1, y0, yp1, yp2] = [-1, 0, 1, 2].map(|k| row_at(uy, &g, i, k));
        pad_row(x0, pad_x);
        pad_row(y0, pad_y);
        // The y-faces of the row first, so the loop below sees faces j − 1 and j unwrapped.
        flux_row::<T, S>(courant, y_stencil(pad_x), [y0, yp1], &mut flux_xy[1..]);
        flux_row::<T, S>(
            courant,
            y_stencil(pad_y),
            [y0, shifted(pad_y, 1)],
            &mut flux_yy[1..],
        );
        flux_xy[0] = flux_xy[ny];
        flux_yy[0] = flux_yy[ny];
        let (xm1, x0, xp1, xp2) = (&xm1[..ny], &x0[..ny], &xp1[..ny], &xp2[..ny]);
        let (ym1, y0, yp1, yp2) = (&ym1[..ny], &y0[..ny], &yp1[..ny], &yp2[..ny]);
        let x0_next = &shifted(pad_x, 1)[..ny];
        let (fxy, fyy) = (&flux_xy[..ny + 1], &flux_yy[..ny + 1]);
        let (prev_xx, prev_yx) = (&mut flux_xx[..ny], &mut flux_yx[..ny]);
        let (ox, oy) = (&mut ox[..ny], &mut oy[..ny]);
        for j in 0..ny {
            let fxx = face_flux(
                Scheme::from_code(S),
                courant,
                xm1[j],
                x0[j],
                xp1[j],
                xp2[j],
                (x0[j] + xp1[j]) * 0.5,
            );
            let fyx = face_flux(
                Scheme::from_code(S),
                courant,
                ym1[j],
                y0[j],
                yp1[j],
                yp2[j],
                (x0[j] + x0_next[j]) * 0.5,
            );
            ox[j] -= (fxx - prev_xx[j] + fxy[j + 1] - fxy[j]) * c;
            oy[j] -= (fyx - prev_yx[j] + fyy[j + 1] - fyy[j]) * c;
            prev_xx[j] = fxx;
            prev_yx[j] = fyx;
        }
    }
}

/// The five entry rows of face-row `slot` in a ring of padded face rows of width `w`.
#[inline(always)]
fn face_row(ring: &mut [f64], slot: usize, w: usize) -> [&mut [f64]; 5] {
    let (g0, rest) = ring[5 * slot * w..5 * (slot + 1) * w].split_at_mut(w);
    let (g1, rest) = rest.split_at_mut(w);
    let (g2, rest) = rest.split_at_mut(w);
    let (g3, ga) = rest.split_at_mut(w);
    [g0, g1, g2, g3, ga]
}

/// Φ̄·∂Φ/∂(c₋₁, c₀, c₁, c₂, a) at the ny faces of a row, into the padded rows `out` (halo
/// filled): stencil `c`, face velocity ½(a₀ + a₁), Φ̄ = `scale`·(o₁ − o₀).
#[inline(always)]
fn partials_row<const S: u8>(
    courant: f64,
    scale: f64,
    c: [&[f64]; 4],
    a: [&[f64]; 2],
    o: [&[f64]; 2],
    ny: usize,
    out: [&mut [f64]; 5],
) {
    let (cm1, c0, c1, c2) = (&c[0][..ny], &c[1][..ny], &c[2][..ny], &c[3][..ny]);
    let (a0, a1, o0, o1) = (&a[0][..ny], &a[1][..ny], &o[0][..ny], &o[1][..ny]);
    let [g0, g1, g2, g3, ga] = out;
    {
        let (g0, g1) = (&mut g0[HALO..HALO + ny], &mut g1[HALO..HALO + ny]);
        let (g2, g3) = (&mut g2[HALO..HALO + ny], &mut g3[HALO..HALO + ny]);
        let ga = &mut ga[HALO..HALO + ny];
        for j in 0..ny {
            let phi_bar = scale * (o1[j] - o0[j]);
            let (d, da) = face_flux_partials(
                Scheme::from_code(S),
                courant,
                cm1[j],
                c0[j],
                c1[j],
                c2[j],
                0.5 * (a0[j] + a1[j]),
            );
            g0[j] = phi_bar * d[0];
            g1[j] = phi_bar * d[1];
            g2[j] = phi_bar * d[2];
            g3[j] = phi_bar * d[3];
            ga[j] = phi_bar * da;
        }
    }
    for row in [g0, g1, g2, g3, ga] {
        wrap_halo(row, ny);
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

/// What every task of the adjoint reads.
#[derive(Clone, Copy)]
struct Adjoint<'a> {
    g: Grid,
    courant: f64,
    c: f64,
    ux: &'a [f64],
    uy: &'a [f64],
    obx: &'a [f64],
    oby: &'a [f64],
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
    let b = Adjoint {
        g: *grid,
        courant: dt / grid.h,
        c: scale / grid.h,
        ux,
        uy,
        obx: out_bar_x,
        oby: out_bar_y,
    };
    let ny = grid.ny;
    let block = scratch.rows_per_task(grid) * ny;
    ux_bar
        .par_chunks_mut(block)
        .zip(uy_bar.par_chunks_mut(block))
        .zip(scratch.tasks.par_iter_mut())
        .enumerate()
        .for_each(|(task, ((bx, by), rows))| {
            let first = task * block / ny;
            #[cfg(target_arch = "x86_64")]
            if is_x86_feature_detected!("avx2") {
                // SAFETY: the CPU supports AVX2 (checked just above), the only requirement of
                // the target-feature function.
                return unsafe { adjoint_block_avx2::<S>(&b, first, bx, by, rows) };
            }
            adjoint_block::<S>(&b, first, bx, by, rows)
        });
}

/// [`adjoint_block`] compiled for AVX2, as [`forward_block_avx2`].
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2")]
unsafe fn adjoint_block_avx2<const S: u8>(
    b: &Adjoint,
    first: usize,
    bx: &mut [f64],
    by: &mut [f64],
    rows: &mut TaskRows<f64>,
) {
    adjoint_block::<S>(b, first, bx, by, rows)
}

/// Φ̄-weighted partials of the x-faces ((x, x) and (y, x)) of row m into ring slot `slot`.
#[inline(always)]
fn x_face_partials<const S: u8>(
    b: &Adjoint,
    m: usize,
    slot: usize,
    pad_x: &mut [f64],
    xx: &mut [f64],
    yx: &mut [f64],
) {
    let g = &b.g;
    let (ny, w) = (g.ny, g.ny + 2 * HALO);
    let [xm1, x0, xp1, xp2] = [-1, 0, 1, 2].map(|k| row_at(b.ux, g, m, k));
    let ys = [-1, 0, 1, 2].map(|k| row_at(b.uy, g, m, k));
    let ox = [0, 1].map(|k| row_at(b.obx, g, m, k));
    let oy = [0, 1].map(|k| row_at(b.oby, g, m, k));
    pad_row(x0, pad_x);
    let out = face_row(xx, slot, w);
    partials_row::<S>(b.courant, b.c, [xm1, x0, xp1, xp2], [x0, xp1], ox, ny, out);
    let out = face_row(yx, slot, w);
    partials_row::<S>(b.courant, b.c, ys, [x0, shifted(pad_x, 1)], oy, ny, out);
}

/// The rows `first ..` of ū (`bx`, `by` hold whole rows).
#[inline(always)]
fn adjoint_block<const S: u8>(
    b: &Adjoint,
    first: usize,
    bx_block: &mut [f64],
    by_block: &mut [f64],
    rows: &mut TaskRows<f64>,
) {
    let g = b.g;
    let (ny, w) = (g.ny, g.ny + 2 * HALO);
    let TaskRows {
        xx,
        yx,
        xy,
        yy,
        bar_pads,
        ..
    } = rows;
    let [pad_x, pad_y, pad_ox, pad_oy] = bar_pads;
    // Ring slots follow the unwrapped row number, so wrapping never aliases two rows.
    let ring = |t: isize| t.rem_euclid(RING_X as isize) as usize;
    let ring_xy = |t: isize| t.rem_euclid(RING_XY as isize) as usize;
    // (x, y) partials of row m into slot `slot` of the xy ring (pads u_x, ō_x of row m).
    let xy_partials =
        |m: usize, slot: usize, xy: &mut [f64], pad_x: &mut [f64], pad_ox: &mut [f64]| {
            pad_row(row_at(b.ux, &g, m, 0), pad_x);
            pad_row(row_at(b.obx, &g, m, 0), pad_ox);
            let a = [row_at(b.uy, &g, m, 0), row_at(b.uy, &g, m, 1)];
            let o = [shifted(pad_ox, 0), shifted(pad_ox, 1)];
            let out = face_row(xy, slot, w);
            partials_row::<S>(b.courant, b.c, y_stencil(pad_x), a, o, ny, out);
        };
    // Warm up: x-faces of rows first−2, first−1, first; (x, y) faces of row first−1.
    for s in -2isize..=0 {
        let slot = ring(first as isize + s);
        x_face_partials::<S>(b, g.wrap_i(first, s), slot, pad_x, xx, yx);
    }
    xy_partials(g.im(first), ring_xy(first as isize - 1), xy, pad_x, pad_ox);
    for (r, (bx, by)) in bx_block
        .chunks_mut(ny)
        .zip(by_block.chunks_mut(ny))
        .enumerate()
    {
        let i = first + r;
        let t = i as isize;
        x_face_partials::<S>(b, g.ip(i), ring(t + 1), pad_x, xx, yx);
        xy_partials(i, ring_xy(t), xy, pad_x, pad_ox);
        // (y, y) faces of row i.
        pad_row(row_at(b.uy, &g, i, 0), pad_y);
        pad_row(row_at(b.oby, &g, i, 0), pad_oy);
        let a = [shifted(pad_y, 0), shifted(pad_y, 1)];
        let o = [shifted(pad_oy, 0), shifted(pad_oy, 1)];
        partials_row::<S>(
            b.courant,
            b.c,
            y_stencil(pad_y),
            a,
            o,
            ny,
            face_row(yy, 0, w),
        );

        let (xx, yx, xy, yy) = (&xx[..], &yx[..], &xy[..], &yy[..]);
        // Transported entries from faces p − k·e_d (∂/∂c_k, k = −1..2 ↔ face offsets +1..−2),
        // advecting ones from the two faces whose velocity average contains the cell.
        {
            let (xp1, x0, xm1, xm2) = (ring(t + 1), ring(t), ring(t - 1), ring(t - 2));
            let (xy0, y0) = (ring_xy(t), ring(t));
            let terms = [
                ring_entry(xx, w, ny, xp1, 0, 0),
                ring_entry(xx, w, ny, x0, 1, 0),
                ring_entry(xx, w, ny, xm1, 2, 0),
                ring_entry(xx, w, ny, xm2, 3, 0),
                ring_entry(xy, w, ny, xy0, 0, 1),
                ring_entry(xy, w, ny, xy0, 1, 0),
                ring_entry(xy, w, ny, xy0, 2, -1),
                ring_entry(xy, w, ny, xy0, 3, -2),
            ];
            let advecting = [
                ring_entry(xx, w, ny, x0, 4, 0),
                ring_entry(xx, w, ny, xm1, 4, 0),
                ring_entry(yx, w, ny, y0, 4, 0),
                ring_entry(yx, w, ny, y0, 4, -1),
            ];
            gather_row(&terms, &advecting, &mut bx[..ny]);
        }
        {
            let (yp1, y0, ym1, ym2) = (ring(t + 1), ring(t), ring(t - 1), ring(t - 2));
            let (xy0, xym) = (ring_xy(t), ring_xy(t - 1));
            let terms = [
                ring_entry(yx, w, ny, yp1, 0, 0),
                ring_entry(yx, w, ny, y0, 1, 0),
                ring_entry(yx, w, ny, ym1, 2, 0),
                ring_entry(yx, w, ny, ym2, 3, 0),
                ring_entry(yy, w, ny, 0, 0, 1),
                ring_entry(yy, w, ny, 0, 1, 0),
                ring_entry(yy, w, ny, 0, 2, -1),
                ring_entry(yy, w, ny, 0, 3, -2),
            ];
            let advecting = [
                ring_entry(xy, w, ny, xy0, 4, 0),
                ring_entry(xy, w, ny, xym, 4, 0),
                ring_entry(yy, w, ny, 0, 4, 0),
                ring_entry(yy, w, ny, 0, 4, -1),
            ];
            gather_row(&terms, &advecting, &mut by[..ny]);
        }
    }
}

/// Entry k of face row `slot` of a ring of padded rows of width `w`, shifted by `dj` columns,
/// from column 0.
#[inline(always)]
fn ring_entry(ring: &[f64], w: usize, ny: usize, slot: usize, k: usize, dj: isize) -> &[f64] {
    let start = ((5 * slot + k) * w + HALO) as isize + dj;
    &ring[start as usize..][..ny]
}

/// out[j] += t₀ + … + t₇ + ½(a₀ + a₁) + ½(a₂ + a₃), summed left to right.
#[inline(always)]
fn gather_row(terms: &[&[f64]; 8], advecting: &[&[f64]; 4], out: &mut [f64]) {
    let n = out.len();
    let [t0, t1, t2, t3, t4, t5, t6, t7] = terms.map(|t| &t[..n]);
    let [a0, a1, a2, a3] = advecting.map(|a| &a[..n]);
    for j in 0..n {
        out[j] += t0[j]
            + t1[j]
            + t2[j]
            + t3[j]
            + t4[j]
            + t5[j]
            + t6[j]
            + t7[j]
            + 0.5 * (a0[j] + a1[j])
            + 0.5 * (a2[j] + a3[j]);
    }
}
