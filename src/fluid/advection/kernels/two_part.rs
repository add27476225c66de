//! The forward operator of [`super`] on two-part reals (the dual numbers the plant's JVP runs
//! on), over split storage. A dual field is stored value, tangent, value, tangent, …; a face loop
//! reading it lane by lane does not vectorise (it compiled to scalar code with branches, ≈ 10× the
//! f64 kernel). Here both fields are split once per call into value and tangent planes, every row
//! buffer is a pair of f64 rows, and each face still evaluates [`face_flux`] on the dual number
//! rebuilt from its two planes in registers. The operations per face, and so the bits, are those of
//! the interleaved kernel; only the memory layout differs (`advection_kernels_match_the_cell_by_
//! cell_reference_bit_for_bit` ties both to the cell-by-cell definition).

use rayon::prelude::*;

use super::{pad_row, shifted, stencil_rows, y_stencil, Scheme, HALO};
use crate::fluid::advection::face_flux;
use crate::fluid::grid::Grid;
use crate::fluid::real::Real;

/// The value (0) and tangent (1) planes of u_x and u_y, and per-task row buffers (each a pair of
/// value and tangent rows, as [`super::TaskRows`] holds them interleaved). Empty until the first
/// two-part call; nothing is allocated per step after it.
#[derive(Debug, Clone, Default)]
pub(super) struct SplitScratch {
    ux: [Vec<f64>; 2],
    uy: [Vec<f64>; 2],
    tasks: Vec<SplitRows>,
}

#[derive(Debug, Clone)]
struct SplitRows {
    flux_xx: [Vec<f64>; 2],
    flux_yx: [Vec<f64>; 2],
    flux_xy: [Vec<f64>; 2],
    flux_yy: [Vec<f64>; 2],
    pad_x: [Vec<f64>; 2],
    pad_y: [Vec<f64>; 2],
}

impl SplitScratch {
    fn fit(&mut self, grid: &Grid, tasks: usize) {
        let (cells, ny) = (grid.cells(), grid.ny);
        let w = ny + 2 * HALO;
        if self.ux[0].len() != cells || self.tasks.len() != tasks {
            let pair = |n: usize| [vec![0.0; n], vec![0.0; n]];
            self.ux = pair(cells);
            self.uy = pair(cells);
            self.tasks = (0..tasks)
                .map(|_| SplitRows {
                    flux_xx: pair(ny),
                    flux_yx: pair(ny),
                    flux_xy: pair(ny + 1),
                    flux_yy: pair(ny + 1),
                    pad_x: pair(w),
                    pad_y: pair(w),
                })
                .collect();
        }
    }
}

/// The two-part real with value `v` and tangent `d`.
#[inline(always)]
fn join<T: Real>(v: f64, d: f64) -> T {
    let mut t = T::cst(v);
    t.set_part(1, d);
    t
}

/// Writes the value and tangent planes of `src`.
fn split<T: Real>(src: &[T], planes: &mut [Vec<f64>; 2], ny: usize) {
    let [v, d] = planes;
    v.par_chunks_mut(ny)
        .zip(d.par_chunks_mut(ny))
        .zip(src.par_chunks(ny))
        .for_each(|((v, d), s)| {
            for ((v, d), s) in v.iter_mut().zip(d.iter_mut()).zip(s) {
                *v = s.part(0);
                *d = s.part(1);
            }
        });
}

/// A row as its value and tangent planes.
#[derive(Clone, Copy)]
struct Pair<'a> {
    v: &'a [f64],
    d: &'a [f64],
}

impl<'a> Pair<'a> {
    fn of(planes: &'a [Vec<f64>; 2]) -> Self {
        Pair {
            v: &planes[0],
            d: &planes[1],
        }
    }

    #[inline(always)]
    fn map(self, f: impl Fn(&'a [f64]) -> &'a [f64]) -> Self {
        Pair {
            v: f(self.v),
            d: f(self.d),
        }
    }

    #[inline(always)]
    fn head(self, n: usize) -> Self {
        Pair {
            v: &self.v[..n],
            d: &self.d[..n],
        }
    }

    #[inline(always)]
    fn at<T: Real>(&self, j: usize) -> T {
        join(self.v[j], self.d[j])
    }
}

/// out[j] = Φ at the faces with stencil (c₋₁, c₀, c₁, c₂)[j] and face velocity ½(a₀ + a₁)[j]
/// (`super::flux_row` on split rows).
#[inline(always)]
fn flux_row<T: Real, const S: u8>(
    courant: f64,
    c: [Pair; 4],
    a: [Pair; 2],
    out_v: &mut [f64],
    out_d: &mut [f64],
) {
    let n = out_v.len();
    let out_d = &mut out_d[..n];
    let [cm1, c0, c1, c2] = c.map(|p| p.head(n));
    let [a0, a1] = a.map(|p| p.head(n));
    for j in 0..n {
        let phi: T = face_flux(
            Scheme::from_code(S),
            courant,
            cm1.at::<T>(j),
            c0.at::<T>(j),
            c1.at::<T>(j),
            c2.at::<T>(j),
            (a0.at::<T>(j) + a1.at::<T>(j)) * 0.5,
        );
        out_v[j] = phi.part(0);
        out_d[j] = phi.part(1);
    }
}

/// Rows m − 1 ..= m + 2 of a split field.
#[inline(always)]
fn stencil<'a>(f: Pair<'a>, g: &Grid, m: usize) -> [Pair<'a>; 4] {
    let [vm1, v0, v1, v2] = stencil_rows(f.v, g, m);
    let [dm1, d0, d1, d2] = stencil_rows(f.d, g, m);
    [
        Pair { v: vm1, d: dm1 },
        Pair { v: v0, d: d0 },
        Pair { v: v1, d: d1 },
        Pair { v: v2, d: d2 },
    ]
}

/// Pads both planes of a row.
#[inline(always)]
fn pad(row: Pair, dst: &mut [Vec<f64>; 2]) {
    pad_row(row.v, &mut dst[0]);
    pad_row(row.d, &mut dst[1]);
}

/// The y-face stencil of a padded split row.
#[inline(always)]
fn y_stencil_pair(padded: Pair) -> [Pair; 4] {
    let [v0, v1, v2, v3] = y_stencil(padded.v);
    let [d0, d1, d2, d3] = y_stencil(padded.d);
    [
        Pair { v: v0, d: d0 },
        Pair { v: v1, d: d1 },
        Pair { v: v2, d: d2 },
        Pair { v: v3, d: d3 },
    ]
}

/// What every task reads.
#[derive(Clone, Copy)]
struct Forward<'a> {
    g: Grid,
    courant: f64,
    c: f64,
    ux: Pair<'a>,
    uy: Pair<'a>,
}

/// out_c += scale · A_c(u) for c = x, y, u two-part reals (`super::advect_with` for them).
#[allow(clippy::too_many_arguments)]
pub(super) fn advect<T: Real, const S: u8>(
    grid: &Grid,
    dt: f64,
    ux: &[T],
    uy: &[T],
    scale: f64,
    out_x: &mut [T],
    out_y: &mut [T],
    scratch: &mut SplitScratch,
    rows_per_task: usize,
    tasks: usize,
    wide: bool,
) {
    debug_assert_eq!(T::PARTS, 2);
    let ny = grid.ny;
    scratch.fit(grid, tasks);
    split(ux, &mut scratch.ux, ny);
    split(uy, &mut scratch.uy, ny);
    let f = Forward {
        g: *grid,
        courant: dt / grid.h,
        c: scale / grid.h,
        ux: Pair::of(&scratch.ux),
        uy: Pair::of(&scratch.uy),
    };
    let block = rows_per_task * ny;
    out_x
        .par_chunks_mut(block)
        .zip(out_y.par_chunks_mut(block))
        .zip(scratch.tasks.par_iter_mut())
        .enumerate()
        .for_each(|(task, ((bx, by), rows))| {
            let first = task * block / ny;
            #[cfg(target_arch = "x86_64")]
            if wide {
                // SAFETY: the caller checked that the CPU supports AVX2, the only requirement
                // of the target-feature function.
                return unsafe { block_avx2::<T, S>(&f, first, bx, by, rows) };
            }
            let _ = wide;
            forward_block::<T, S>(&f, first, bx, by, rows)
        });
}

/// [`forward_block`] compiled for AVX2: same source, same operations, wider vectors.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2")]
unsafe fn block_avx2<T: Real, const S: u8>(
    f: &Forward,
    first: usize,
    bx: &mut [T],
    by: &mut [T],
    rows: &mut SplitRows,
) {
    forward_block::<T, S>(f, first, bx, by, rows)
}

/// Φ^{x,x} and Φ^{y,x} (the x-faces) of row m into the two buffers (`super::x_face_fluxes`).
#[inline(always)]
fn x_face_fluxes<T: Real, const S: u8>(f: &Forward, m: usize, rows: &mut SplitRows) {
    let [xm1, x0, xp1, xp2] = stencil(f.ux, &f.g, m);
    let ys = stencil(f.uy, &f.g, m);
    pad(x0, &mut rows.pad_x);
    let x0_next = Pair::of(&rows.pad_x).map(|r| shifted(r, 1));
    let [xx_v, xx_d] = &mut rows.flux_xx;
    flux_row::<T, S>(f.courant, [xm1, x0, xp1, xp2], [x0, xp1], xx_v, xx_d);
    let [yx_v, yx_d] = &mut rows.flux_yx;
    flux_row::<T, S>(f.courant, ys, [x0, x0_next], yx_v, yx_d);
}

/// The rows `first ..` of the output (`super::forward_block` on split storage).
#[inline(always)]
fn forward_block<T: Real, const S: u8>(
    f: &Forward,
    first: usize,
    bx: &mut [T],
    by: &mut [T],
    rows: &mut SplitRows,
) {
    let (g, courant, c) = (f.g, f.courant, f.c);
    let ny = g.ny;
    // Faces of row first − 1, then roll.
    x_face_fluxes::<T, S>(f, g.im(first), rows);
    for (r, (ox, oy)) in bx.chunks_mut(ny).zip(by.chunks_mut(ny)).enumerate() {
        let i = first + r;
        let [xm1, x0, xp1, xp2] = stencil(f.ux, &g, i);
        let [ym1, y0, yp1, yp2] = stencil(f.uy, &g, i);
        pad(x0, &mut rows.pad_x);
        pad(y0, &mut rows.pad_y);
        let (pad_x, pad_y) = (Pair::of(&rows.pad_x), Pair::of(&rows.pad_y));
        // The y-faces of the row first, so the loop below sees faces j − 1 and j unwrapped.
        {
            let [v, d] = &mut rows.flux_xy;
            flux_row::<T, S>(
                courant,
                y_stencil_pair(pad_x),
                [y0, yp1],
                &mut v[1..],
                &mut d[1..],
            );
            let [v, d] = &mut rows.flux_yy;
            let y0_next = pad_y.map(|r| shifted(r, 1));
            flux_row::<T, S>(
                courant,
                y_stencil_pair(pad_y),
                [y0, y0_next],
                &mut v[1..],
                &mut d[1..],
            );
        }
        for fl in [&mut rows.flux_xy, &mut rows.flux_yy] {
            for plane in fl.iter_mut() {
                plane[0] = plane[ny];
            }
        }
        let (xm1, x0, xp1, xp2) = (xm1.head(ny), x0.head(ny), xp1.head(ny), xp2.head(ny));
        let (ym1, y0, yp1, yp2) = (ym1.head(ny), y0.head(ny), yp1.head(ny), yp2.head(ny));
        let x0_next = pad_x.map(|r| shifted(r, 1)).head(ny);
        let fxy = Pair::of(&rows.flux_xy).head(ny + 1);
        let fyy = Pair::of(&rows.flux_yy).head(ny + 1);
        let [pxx_v, pxx_d] = &mut rows.flux_xx;
        let [pyx_v, pyx_d] = &mut rows.flux_yx;
        let (pxx_v, pxx_d) = (&mut pxx_v[..ny], &mut pxx_d[..ny]);
        let (pyx_v, pyx_d) = (&mut pyx_v[..ny], &mut pyx_d[..ny]);
        let (ox, oy) = (&mut ox[..ny], &mut oy[..ny]);
        for j in 0..ny {
            let fxx: T = face_flux(
                Scheme::from_code(S),
                courant,
                xm1.at::<T>(j),
                x0.at::<T>(j),
                xp1.at::<T>(j),
                xp2.at::<T>(j),
                (x0.at::<T>(j) + xp1.at::<T>(j)) * 0.5,
            );
            let fyx: T = face_flux(
                Scheme::from_code(S),
                courant,
                ym1.at::<T>(j),
                y0.at::<T>(j),
                yp1.at::<T>(j),
                yp2.at::<T>(j),
                (x0.at::<T>(j) + x0_next.at::<T>(j)) * 0.5,
            );
            let prev_xx: T = join(pxx_v[j], pxx_d[j]);
            let prev_yx: T = join(pyx_v[j], pyx_d[j]);
            ox[j] -= (fxx - prev_xx + fxy.at::<T>(j + 1) - fxy.at::<T>(j)) * c;
            oy[j] -= (fyx - prev_yx + fyy.at::<T>(j + 1) - fyy.at::<T>(j)) * c;
            pxx_v[j] = fxx.part(0);
            pxx_d[j] = fxx.part(1);
            pyx_v[j] = fyx.part(0);
            pyx_d[j] = fyx.part(1);
        }
    }
}
