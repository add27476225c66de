//! The fast kernels of [`super`]: the same face fluxes over padded rows (no wrap-around in the
//! inner loops), tiled into row blocks per rayon task, each block compiled twice (baseline and
//! AVX2, chosen at run time).

use rayon::prelude::*;
use std::sync::atomic::{AtomicBool, Ordering};

use super::{face_flux, face_flux_partials, Scheme};
use crate::fluid::grid::{row_at, Grid};
use crate::fluid::real::Real;

mod two_part;

/// Wrapped columns kept on each side of a padded row: the y-face stencils reach j − 1 .. j + 2
/// and the adjoint's gather j − 2 .. j + 1, so with the halo every stencil is a plain offset and
/// the loops over a row have no wrap-around, no bounds checks and vectorise.
const HALO: usize = 2;

/// `dst[HALO + j] = src[j wrapped]` for j = −HALO .. ny + HALO.
#[inline(always)]
fn pad_row<X: Copy>(src: &[X], dst: &mut [X]) {
    let ny = src.len();
    dst[HALO..HALO + ny].copy_from_slice(src);
    // Element by element: a library call per two-element copy costs more than the copy.
    for k in 0..HALO {
        dst[k] = src[ny - HALO + k];
        dst[HALO + ny + k] = src[k];
    }
}

/// Fills the halo of a padded row whose interior `HALO .. HALO + ny` is already written.
#[inline(always)]
fn wrap_halo(row: &mut [f64], ny: usize) {
    for k in 0..HALO {
        row[k] = row[ny + k];
        row[ny + HALO + k] = row[HALO + k];
    }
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
    /// The forward operator's split storage for two-part reals ([`two_part`]).
    split: two_part::SplitScratch,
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
    /// Adjoint: face rows, oldest first, rotated as the rows advance. Each is struct of arrays:
    /// entry k of [g₀..g₃, g_a] = Φ̄·∂Φ/∂(c₋₁, c₀, c₁, c₂, a) is the padded row at k·(ny + 2·HALO).
    xx: [Vec<f64>; X_FACE_ROWS],
    yx: [Vec<f64>; X_FACE_ROWS],
    xy: [Vec<f64>; XY_FACE_ROWS],
    yy: Vec<f64>,
    /// Adjoint: padded rows of u_x, u_y, ō_x, ō_y.
    bar_pads: [Vec<f64>; 4],
}

/// Face rows kept by the adjoint: x-families need faces i−2..i+1, (x, y) needs i−1 and i.
const X_FACE_ROWS: usize = 4;
const XY_FACE_ROWS: usize = 2;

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
                    xx: std::array::from_fn(|_| vec![0.0; 5 * w]),
                    yx: std::array::from_fn(|_| vec![0.0; 5 * w]),
                    xy: std::array::from_fn(|_| vec![0.0; 5 * w]),
                    yy: vec![0.0; 5 * w],
                    bar_pads: std::array::from_fn(|_| vec![0.0; w]),
                })
                .collect(),
            split: two_part::SplitScratch::default(),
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

/// Rows m − 1 ..= m + 2 of a field: the x-face stencil of row m.
#[inline(always)]
fn stencil_rows<'a, X>(f: &'a [X], g: &Grid, m: usize) -> [&'a [X]; 4] {
    [
        row_at(f, g, m, -1),
        row_at(f, g, m, 0),
        row_at(f, g, m, 1),
        row_at(f, g, m, 2),
    ]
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
    let [xm1, x0, xp1, xp2] = stencil_rows(ux, g, m);
    let ys = stencil_rows(uy, g, m);
    pad_row(x0, pad_x);
    flux_row::<T, S>(courant, [xm1, x0, xp1, xp2], [x0, xp1], xx);
    flux_row::<T, S>(courant, ys, [x0, shifted(pad_x, 1)], yx);
}

/// Whether the AVX2 compilation of the blocks may be dispatched to (where the CPU has AVX2).
static WIDE: AtomicBool = AtomicBool::new(true);

/// Allows (`true`, the default) or forbids the AVX2 compilation of the advection blocks and
/// returns the previous setting. Both compilations compute the same bits (the same source, only
/// the vector width differs), so this changes speed only; it exists so that a test (and a user
/// who doubts it on their machine) can run both paths through the public operators.
#[doc(hidden)]
pub fn set_wide_kernels(allowed: bool) -> bool {
    WIDE.swap(allowed, Ordering::Relaxed)
}

#[cfg(target_arch = "x86_64")]
fn wide_kernels() -> bool {
    WIDE.load(Ordering::Relaxed) && is_x86_feature_detected!("avx2")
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
    let rows_per_task = scratch.rows_per_task(grid);
    if T::PARTS == 2 {
        #[cfg(target_arch = "x86_64")]
        let wide = wide_kernels();
        #[cfg(not(target_arch = "x86_64"))]
        let wide = false;
        let tasks = scratch.tasks.len();
        return two_part::advect::<T, S>(
            grid,
            dt,
            ux,
            uy,
            scale,
            out_x,
            out_y,
            &mut scratch.split,
            rows_per_task,
            tasks,
            wide,
        );
    }
    let block = rows_per_task * ny;
    out_x
        .par_chunks_mut(block)
        .zip(out_y.par_chunks_mut(block))
        .zip(scratch.tasks.par_iter_mut())
        .enumerate()
        .for_each(|(task, ((bx, by), rows))| {
            let first = task * block / ny;
            #[cfg(target_arch = "x86_64")]
            if wide_kernels() {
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
        let [xm1, x0, xp1, xp2] = stencil_rows(ux, &g, i);
        let [ym1, y0, yp1, yp2] = stencil_rows(uy, &g, i);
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

/// The five padded entry rows of a face row of width `w`.
#[inline(always)]
fn entries(face_row: &mut [f64], w: usize) -> [&mut [f64]; 5] {
    let (g0, rest) = face_row[..5 * w].split_at_mut(w);
    let (g1, rest) = rest.split_at_mut(w);
    let (g2, rest) = rest.split_at_mut(w);
    let (g3, ga) = rest.split_at_mut(w);
    [g0, g1, g2, g3, ga]
}

/// Entry k of a face row from column `dj` on (ny values).
#[inline(always)]
fn entry(face_row: &[f64], w: usize, ny: usize, k: usize, dj: isize) -> &[f64] {
    let start = ((k * w + HALO) as isize + dj) as usize;
    &face_row[start..start + ny]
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
    advect_vjp_scheme::<false>(
        grid, scheme, dt, ux, uy, scale, out_bar_x, out_bar_y, ux_bar, uy_bar, scratch,
    )
}

/// [`advect_vjp`] onto its own cotangent: ū_c = ō_c + (scale·∂A/∂u)ᵀ ō (`ux_bar`, `uy_bar`
/// overwritten). The step's adjoint needs exactly this (ū = ū* + Δt (∂A)ᵀū*); it saves the copy
/// of ō into ū that [`advect_vjp`]'s accumulation would need, and gives the same bits (ō + the
/// same sum, where the copy-then-accumulate computes ō + the same sum too).
#[allow(clippy::too_many_arguments)]
pub fn advect_vjp_onto(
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
    advect_vjp_scheme::<true>(
        grid, scheme, dt, ux, uy, scale, out_bar_x, out_bar_y, ux_bar, uy_bar, scratch,
    )
}

/// One monomorphised adjoint per scheme (and per `ONTO`, see [`advect_vjp_onto`]).
#[allow(clippy::too_many_arguments)]
fn advect_vjp_scheme<const ONTO: bool>(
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
    let with = match scheme {
        Scheme::Upwind => advect_vjp_with::<0, ONTO>,
        Scheme::VanLeer => advect_vjp_with::<1, ONTO>,
        Scheme::Central => advect_vjp_with::<2, ONTO>,
    };
    with(
        grid, dt, ux, uy, scale, out_bar_x, out_bar_y, ux_bar, uy_bar, scratch,
    )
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
fn advect_vjp_with<const S: u8, const ONTO: bool>(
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
            if wide_kernels() {
                // SAFETY: the CPU supports AVX2 (checked just above), the only requirement of
                // the target-feature function.
                return unsafe { adjoint_block_avx2::<S, ONTO>(&b, first, bx, by, rows) };
            }
            adjoint_block::<S, ONTO>(&b, first, bx, by, rows)
        });
}

/// [`adjoint_block`] compiled for AVX2, as [`forward_block_avx2`].
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2")]
unsafe fn adjoint_block_avx2<const S: u8, const ONTO: bool>(
    b: &Adjoint,
    first: usize,
    bx: &mut [f64],
    by: &mut [f64],
    rows: &mut TaskRows<f64>,
) {
    adjoint_block::<S, ONTO>(b, first, bx, by, rows)
}

/// Φ̄-weighted partials of the x-faces ((x, x) and (y, x)) of row m.
#[inline(always)]
fn x_face_partials<const S: u8>(
    b: &Adjoint,
    m: usize,
    pad_x: &mut [f64],
    xx: &mut [f64],
    yx: &mut [f64],
) {
    let g = &b.g;
    let (ny, w) = (g.ny, g.ny + 2 * HALO);
    let [xm1, x0, xp1, xp2] = stencil_rows(b.ux, g, m);
    let ys = stencil_rows(b.uy, g, m);
    let ox = [row_at(b.obx, g, m, 0), row_at(b.obx, g, m, 1)];
    let oy = [row_at(b.oby, g, m, 0), row_at(b.oby, g, m, 1)];
    pad_row(x0, pad_x);
    let out = entries(xx, w);
    partials_row::<S>(b.courant, b.c, [xm1, x0, xp1, xp2], [x0, xp1], ox, ny, out);
    let out = entries(yx, w);
    partials_row::<S>(b.courant, b.c, ys, [x0, shifted(pad_x, 1)], oy, ny, out);
}

/// Φ̄-weighted partials of the (x, y) faces of row m.
#[inline(always)]
fn xy_face_partials<const S: u8>(
    b: &Adjoint,
    m: usize,
    pad_x: &mut [f64],
    pad_ox: &mut [f64],
    xy: &mut [f64],
) {
    let g = &b.g;
    let (ny, w) = (g.ny, g.ny + 2 * HALO);
    pad_row(row_at(b.ux, g, m, 0), pad_x);
    pad_row(row_at(b.obx, g, m, 0), pad_ox);
    let a = [row_at(b.uy, g, m, 0), row_at(b.uy, g, m, 1)];
    let o = [shifted(pad_ox, 0), shifted(pad_ox, 1)];
    partials_row::<S>(b.courant, b.c, y_stencil(pad_x), a, o, ny, entries(xy, w));
}

/// The rows `first ..` of ū (`bx`, `by` hold whole rows; with `ONTO` they are overwritten
/// with ō + the gather, else the gather is added to them).
///
/// Cell row i gathers the x-families' entries 0..3 from face rows i+1, i, i−1, i−2 and their
/// entry a from rows i and i−1, so the x-face rows i+1 are computed together with the gather of
/// row i: entry 0 goes straight into the sum and only entries 1..4 are kept for later rows.
#[inline(always)]
fn adjoint_block<const S: u8, const ONTO: bool>(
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
    // Warm up: x-faces of rows first−2, first−1, first; (x, y) faces of row first−1.
    for s in 0..3 {
        let m = g.wrap_i(first, s as isize - 2);
        x_face_partials::<S>(b, m, pad_x, &mut xx[s], &mut yx[s]);
    }
    xy_face_partials::<S>(b, g.im(first), pad_x, pad_ox, &mut xy[0]);
    for (r, (bx, by)) in bx_block
        .chunks_mut(ny)
        .zip(by_block.chunks_mut(ny))
        .enumerate()
    {
        // Here xx, yx hold face rows i−2, i−1, i and a free one; xy holds i−1 and a free one.
        let i = first + r;
        let m = g.ip(i);
        xy_face_partials::<S>(b, i, pad_x, pad_ox, &mut xy[1]);
        pad_row(row_at(b.uy, &g, i, 0), pad_y);
        pad_row(row_at(b.oby, &g, i, 0), pad_oy);
        let a = [shifted(pad_y, 0), shifted(pad_y, 1)];
        let o = [shifted(pad_oy, 0), shifted(pad_oy, 1)];
        partials_row::<S>(b.courant, b.c, y_stencil(pad_y), a, o, ny, entries(yy, w));

        let [xm1, x0, xp1, xp2] = stencil_rows(b.ux, &g, m);
        let ys = stencil_rows(b.uy, &g, m);
        pad_row(x0, pad_x);
        let [xy_m, xy_0] = [&xy[0][..], &xy[1][..]];
        let yy = &yy[..];
        {
            let [xx_m2, xx_m1, xx_0, xx_p1] = &mut *xx;
            let [_, g1, g2, g3, ga] = entries(xx_p1, w);
            partials_and_gather::<S, ONTO>(
                b.courant,
                b.c,
                [xm1, x0, xp1, xp2],
                [x0, xp1],
                [row_at(b.obx, &g, m, 0), row_at(b.obx, &g, m, 1)],
                [g1, g2, g3, ga],
                [
                    entry(xx_0, w, ny, 1, 0),
                    entry(xx_m1, w, ny, 2, 0),
                    entry(xx_m2, w, ny, 3, 0),
                    entry(xy_0, w, ny, 0, 1),
                    entry(xy_0, w, ny, 1, 0),
                    entry(xy_0, w, ny, 2, -1),
                    entry(xy_0, w, ny, 3, -2),
                ],
                [
                    entry(xx_0, w, ny, 4, 0),
                    entry(xx_m1, w, ny, 4, 0),
                    entry(&yx[2], w, ny, 4, 0),
                    entry(&yx[2], w, ny, 4, -1),
                ],
                row_at(b.obx, &g, i, 0),
                &mut bx[..ny],
            );
        }
        {
            let [yx_m2, yx_m1, yx_0, yx_p1] = &mut *yx;
            let [_, g1, g2, g3, ga] = entries(yx_p1, w);
            partials_and_gather::<S, ONTO>(
                b.courant,
                b.c,
                ys,
                [x0, shifted(pad_x, 1)],
                [row_at(b.oby, &g, m, 0), row_at(b.oby, &g, m, 1)],
                [g1, g2, g3, ga],
                [
                    entry(yx_0, w, ny, 1, 0),
                    entry(yx_m1, w, ny, 2, 0),
                    entry(yx_m2, w, ny, 3, 0),
                    entry(yy, w, ny, 0, 1),
                    entry(yy, w, ny, 1, 0),
                    entry(yy, w, ny, 2, -1),
                    entry(yy, w, ny, 3, -2),
                ],
                [
                    entry(xy_0, w, ny, 4, 0),
                    entry(xy_m, w, ny, 4, 0),
                    entry(yy, w, ny, 4, 0),
                    entry(yy, w, ny, 4, -1),
                ],
                row_at(b.oby, &g, i, 0),
                &mut by[..ny],
            );
            // Row i + 1 gathers yx entry a at column j − 1.
            wrap_halo(&mut yx_p1[4 * w..5 * w], ny);
        }
        xx.rotate_left(1);
        yx.rotate_left(1);
        xy.rotate_left(1);
    }
}

/// Φ̄·∂Φ/∂(c₋₁, c₀, c₁, c₂, a) at the x-faces of one family in row i + 1 as in
/// [`partials_row`], entries 1..4 into `next` (padded rows, halo not filled), and the gather
/// of cell row i, summed left to right:
/// out[j] += g₀[j] + t₀[j] + … + t₆[j] + ½(a₀ + a₁)[j] + ½(a₂ + a₃)[j], or with `ONTO`
/// out[j] = base[j] + (the same sum).
#[inline(always)]
#[allow(clippy::too_many_arguments)]
fn partials_and_gather<const S: u8, const ONTO: bool>(
    courant: f64,
    scale: f64,
    c: [&[f64]; 4],
    a: [&[f64]; 2],
    o: [&[f64]; 2],
    next: [&mut [f64]; 4],
    terms: [&[f64]; 7],
    advecting: [&[f64]; 4],
    base: &[f64],
    out: &mut [f64],
) {
    let ny = out.len();
    let base = &base[..ny];
    let (cm1, c0, c1, c2) = (&c[0][..ny], &c[1][..ny], &c[2][..ny], &c[3][..ny]);
    let (a0, a1, o0, o1) = (&a[0][..ny], &a[1][..ny], &o[0][..ny], &o[1][..ny]);
    let [g1, g2, g3, ga] = next;
    let (g1, g2) = (&mut g1[HALO..HALO + ny], &mut g2[HALO..HALO + ny]);
    let (g3, ga) = (&mut g3[HALO..HALO + ny], &mut ga[HALO..HALO + ny]);
    let (t0, t1, t2) = (&terms[0][..ny], &terms[1][..ny], &terms[2][..ny]);
    let (t3, t4, t5, t6) = (
        &terms[3][..ny],
        &terms[4][..ny],
        &terms[5][..ny],
        &terms[6][..ny],
    );
    let (v0, v1) = (&advecting[0][..ny], &advecting[1][..ny]);
    let (v2, v3) = (&advecting[2][..ny], &advecting[3][..ny]);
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
        g1[j] = phi_bar * d[1];
        g2[j] = phi_bar * d[2];
        g3[j] = phi_bar * d[3];
        ga[j] = phi_bar * da;
        let gathered = phi_bar * d[0]
            + t0[j]
            + t1[j]
            + t2[j]
            + t3[j]
            + t4[j]
            + t5[j]
            + t6[j]
            + 0.5 * (v0[j] + v1[j])
            + 0.5 * (v2[j] + v3[j]);
        // `x += e` is x + e: ō copied in and accumulated onto gives the same bits.
        out[j] = if ONTO { base[j] } else { out[j] } + gathered;
    }
}
