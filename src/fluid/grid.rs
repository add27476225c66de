//! The staggered (MAC, Arakawa-C) periodic grid of REFERENCE_SCHEME.md §1 and its finite-difference
//! operators. A field is a `[T]` of nx·ny values indexed `[i·ny + j]` (i along x, j along y, so a
//! row of fixed i is contiguous); u_x[i,j] sits at ((i+1)h, (j+½)h), u_y[i,j] at ((i+½)h, (j+1)h),
//! centred fields at ((i+½)h, (j+½)h) and corner fields at ((i+1)h, (j+1)h). All index arithmetic
//! wraps. The divergence uses backward differences and the gradient forward ones, so
//! div = −gradᵀ and div∘grad is the 5-point Laplacian: the projection is exact to round-off.

use rayon::prelude::*;

use super::real::Real;

/// Grid geometry: square cells (h = lx/nx = ly/ny), all four sides periodic.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Grid {
    pub nx: usize,
    pub ny: usize,
    /// Box lengths in metres.
    pub lx: f64,
    pub ly: f64,
    /// Cell size in metres.
    pub h: f64,
}

/// Rows per rayon task: large enough that scheduling costs stay far below the work.
pub const MIN_ROWS_PER_TASK: usize = 8;

impl Grid {
    pub fn new(nx: usize, ny: usize, lx: f64, ly: f64) -> Grid {
        Grid {
            nx,
            ny,
            lx,
            ly,
            h: lx / nx as f64,
        }
    }

    pub fn cells(&self) -> usize {
        self.nx * self.ny
    }

    #[inline(always)]
    pub fn idx(&self, i: usize, j: usize) -> usize {
        i * self.ny + j
    }

    #[inline(always)]
    pub fn ip(&self, i: usize) -> usize {
        if i + 1 == self.nx {
            0
        } else {
            i + 1
        }
    }

    #[inline(always)]
    pub fn im(&self, i: usize) -> usize {
        if i == 0 {
            self.nx - 1
        } else {
            i - 1
        }
    }

    #[inline(always)]
    pub fn jp(&self, j: usize) -> usize {
        if j + 1 == self.ny {
            0
        } else {
            j + 1
        }
    }

    #[inline(always)]
    pub fn jm(&self, j: usize) -> usize {
        if j == 0 {
            self.ny - 1
        } else {
            j - 1
        }
    }

    /// Index i + k wrapped (|k| < nx).
    #[inline(always)]
    pub fn wrap_i(&self, i: usize, k: isize) -> usize {
        (i as isize + k).rem_euclid(self.nx as isize) as usize
    }
}

/// Runs `f(i, row)` over the rows of `out` in parallel.
pub fn par_rows<T: Send>(grid: &Grid, out: &mut [T], f: impl Fn(usize, &mut [T]) + Sync) {
    out.par_chunks_mut(grid.ny)
        .enumerate()
        .with_min_len(MIN_ROWS_PER_TASK)
        .for_each(|(i, row)| f(i, row));
}

/// Runs `f(i, row_a, row_b)` over the rows of two fields in parallel.
pub fn par_rows2<T: Send, U: Send>(
    grid: &Grid,
    a: &mut [T],
    b: &mut [U],
    f: impl Fn(usize, &mut [T], &mut [U]) + Sync,
) {
    a.par_chunks_mut(grid.ny)
        .zip(b.par_chunks_mut(grid.ny))
        .enumerate()
        .with_min_len(MIN_ROWS_PER_TASK)
        .for_each(|(i, (ra, rb))| f(i, ra, rb));
}

/// Runs `f(i, a, b, c)` over the rows of three fields in parallel.
pub fn par_rows3<T: Send>(
    grid: &Grid,
    a: &mut [T],
    b: &mut [T],
    c: &mut [T],
    f: impl Fn(usize, &mut [T], &mut [T], &mut [T]) + Sync,
) {
    a.par_chunks_mut(grid.ny)
        .zip(b.par_chunks_mut(grid.ny))
        .zip(c.par_chunks_mut(grid.ny))
        .enumerate()
        .with_min_len(MIN_ROWS_PER_TASK)
        .for_each(|(i, ((ra, rb), rc))| f(i, ra, rb, rc));
}

/// div(v)[i,j] = D⁻_x v_x + D⁻_y v_y at cell centres, written as part `k` of the values into `out`.
pub fn divergence_part<T: Real>(grid: &Grid, vx: &[T], vy: &[T], k: usize, out: &mut [f64]) {
    let g = *grid;
    let n = g.ny;
    let inv_h = 1.0 / g.h;
    par_rows(grid, out, |i, row| {
        let (x, xm, y) = (
            row_at(vx, &g, i, 0),
            row_at(vx, &g, i, -1),
            row_at(vy, &g, i, 0),
        );
        row[0] = ((x[0].part(k) - xm[0].part(k)) + (y[0].part(k) - y[n - 1].part(k))) * inv_h;
        // Zipped slices (no wrapped index inside) so that LLVM vectorises the interior.
        let interior = row[1..n]
            .iter_mut()
            .zip(x[1..].iter().zip(&xm[1..]))
            .zip(y[1..].iter().zip(&y[..n - 1]));
        for ((r, (a, b)), (c, d)) in interior {
            *r = ((a.part(k) - b.part(k)) + (c.part(k) - d.part(k))) * inv_h;
        }
    });
}

/// max |div(v)|, for the tests and the per-step diagnostics.
pub fn max_abs_divergence(grid: &Grid, vx: &[f64], vy: &[f64]) -> f64 {
    let mut d = vec![0.0; grid.cells()];
    divergence_part(grid, vx, vy, 0, &mut d);
    d.iter().fold(0.0f64, |m, v| m.max(v.abs()))
}

/// out[j] += c · (L g)[i, j] over row i, L the 5-point Laplacian of a field on its own points,
/// written over zipped row slices (the interior without wrapped indices) so that LLVM vectorises it.
#[inline(always)]
pub fn add_laplacian_row<T: Real>(grid: &Grid, g: &[T], i: usize, c: T, out: &mut [T]) {
    let n = grid.ny;
    let h2 = grid.h * grid.h;
    let (centre, below, above) = (
        row_at(g, grid, i, 0),
        row_at(g, grid, i, -1),
        row_at(g, grid, i, 1),
    );
    let at = |j: usize, jm: usize, jp: usize| {
        (below[j] + above[j] + centre[jm] + centre[jp] - centre[j] * 4.0) / h2 * c
    };
    let interior = out[1..n - 1]
        .iter_mut()
        .zip(&below[1..n - 1])
        .zip(&above[1..n - 1])
        .zip(
            centre[..n - 2]
                .iter()
                .zip(&centre[2..])
                .zip(&centre[1..n - 1]),
        );
    for (((o, &b), &a), ((&l, &r), &m)) in interior {
        *o += (b + a + l + r - m * 4.0) / h2 * c;
    }
    out[0] += at(0, n - 1, 1);
    out[n - 1] += at(n - 1, n - 2, 0);
}

/// Σ_j w[j]·(L g)[i, j] over row i (the Laplacian as in [`add_laplacian_row`]), accumulated in
/// four interleaved partial sums so the additions do not wait on each other.
#[inline(always)]
pub fn laplacian_dot_row(grid: &Grid, g: &[f64], i: usize, w: &[f64]) -> f64 {
    let n = grid.ny;
    let h2 = grid.h * grid.h;
    let (centre, below, above) = (
        row_at(g, grid, i, 0),
        row_at(g, grid, i, -1),
        row_at(g, grid, i, 1),
    );
    let w = &w[..n];
    let mut acc = [0.0; 4];
    let interior = w[1..n - 1]
        .iter()
        .zip(&below[1..n - 1])
        .zip(&above[1..n - 1])
        .zip(
            centre[..n - 2]
                .iter()
                .zip(&centre[2..])
                .zip(&centre[1..n - 1]),
        );
    for (j, (((&wj, &b), &a), ((&l, &r), &m))) in interior.enumerate() {
        acc[j & 3] += wj * ((b + a + l + r - m * 4.0) / h2);
    }
    let end = |j: usize, jm: usize, jp: usize| {
        w[j] * ((below[j] + above[j] + centre[jm] + centre[jp] - centre[j] * 4.0) / h2)
    };
    (acc[0] + acc[1]) + (acc[2] + acc[3]) + end(0, n - 1, 1) + end(n - 1, n - 2, 0)
}

/// Σ_i f(i) over rows in parallel with a fixed summation order (per-row partials in `rows`,
/// then a serial sum), so repeated runs are bitwise identical whatever the scheduling.
pub fn row_sums<const K: usize>(
    rows: &mut [[f64; K]],
    f: impl Fn(usize) -> [f64; K] + Sync,
) -> [f64; K] {
    rows.par_iter_mut()
        .enumerate()
        .with_min_len(MIN_ROWS_PER_TASK)
        .for_each(|(i, r)| *r = f(i));
    let mut total = [0.0; K];
    for r in rows.iter() {
        for k in 0..K {
            total[k] += r[k];
        }
    }
    total
}

/// Row i + k (wrapped) of a field.
#[inline(always)]
pub fn row_at<'a, X>(f: &'a [X], g: &Grid, i: usize, k: isize) -> &'a [X] {
    let r = g.wrap_i(i, k);
    &f[r * g.ny..(r + 1) * g.ny]
}
