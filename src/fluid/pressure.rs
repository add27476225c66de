//! Pressure projection (REFERENCE_SCHEME.md §5.4): ∇²q = div(u**) solved with the *discrete*
//! 5-point eigenvalues λ(k1, k2) = −(4/h²)(sin²(πk1/nx) + sin²(πk2/ny)) by a real FFT along y
//! and a complex FFT along x, the (0, 0) mode dropped (the pseudo-inverse); then
//! uⁿ⁺¹ = u** − ∇q and Pⁿ⁺¹ = Pⁿ + q.
//!
//! Because div = −gradᵀ and the pseudo-inverse is symmetric, the adjoint needs one solve too:
//! q̄ = L⁺(div ū + P̄), ū** = ū − ∇q̄, P̄ unchanged.

use std::sync::Arc;

use rayon::prelude::*;
use realfft::{ComplexToReal, RealFftPlanner, RealToComplex};
use rustfft::num_complex::Complex;
use rustfft::{Fft, FftPlanner};

use super::grid::{divergence_part, par_rows, par_rows3, row_at, Grid};
use super::real::Real;

/// Edge of the square tiles the transposes move (8 complex numbers = two cache lines).
const TILE: usize = 8;

/// Per-task FFT scratch, so rows can be transformed in parallel without allocating.
struct TaskScratch {
    spectrum: Vec<Complex<f64>>,
    r2c: Vec<Complex<f64>>,
    c2r: Vec<Complex<f64>>,
    fft: Vec<Complex<f64>>,
}

/// The periodic Poisson solver with its FFT plans and buffers (owned: no global state).
pub struct PoissonSolver {
    grid: Grid,
    half: usize,
    r2c: Arc<dyn RealToComplex<f64>>,
    c2r: Arc<dyn ComplexToReal<f64>>,
    forward: Arc<dyn Fft<f64>>,
    inverse: Arc<dyn Fft<f64>>,
    /// 1/(λ nx ny) in the transposed layout [k2·nx + k1], 0 for the dropped mode.
    inverse_eigenvalues: Vec<f64>,
    /// Spectrum after the row transforms, [i·half + k2].
    rows: Vec<Complex<f64>>,
    /// The same transposed, [k2·nx + i], so the x transforms run on contiguous memory.
    columns: Vec<Complex<f64>>,
    tasks: Vec<TaskScratch>,
}

impl Clone for PoissonSolver {
    fn clone(&self) -> Self {
        PoissonSolver::new(&self.grid)
    }
}

impl PoissonSolver {
    pub fn new(grid: &Grid) -> Self {
        let (nx, ny) = (grid.nx, grid.ny);
        let half = ny / 2 + 1;
        let mut real_planner = RealFftPlanner::<f64>::new();
        let r2c = real_planner.plan_fft_forward(ny);
        let c2r = real_planner.plan_fft_inverse(ny);
        let mut planner = FftPlanner::<f64>::new();
        let forward = planner.plan_fft_forward(nx);
        let inverse = planner.plan_fft_inverse(nx);
        let h2 = grid.h * grid.h;
        let lambda = |k: usize, n: usize| {
            let s = (std::f64::consts::PI * k as f64 / n as f64).sin();
            -4.0 * s * s / h2
        };
        let mut inverse_eigenvalues = vec![0.0; half * nx];
        for k2 in 0..half {
            for k1 in 0..nx {
                let l = lambda(k1, nx) + lambda(k2, ny);
                // jax-cfd drops |λ| ≤ 10 eps; on this operator that is only the (0, 0) mode.
                inverse_eigenvalues[k2 * nx + k1] = if l.abs() > 10.0 * f64::EPSILON {
                    1.0 / (l * (nx * ny) as f64)
                } else {
                    0.0
                };
            }
        }
        let threads = rayon::current_num_threads().max(1);
        let tasks = (0..threads)
            .map(|_| TaskScratch {
                spectrum: vec![Complex::default(); half],
                r2c: vec![Complex::default(); r2c.get_scratch_len()],
                c2r: vec![Complex::default(); c2r.get_scratch_len()],
                fft: vec![
                    Complex::default();
                    forward
                        .get_inplace_scratch_len()
                        .max(inverse.get_inplace_scratch_len())
                ],
            })
            .collect();
        PoissonSolver {
            grid: *grid,
            half,
            r2c,
            c2r,
            forward,
            inverse,
            inverse_eigenvalues,
            rows: vec![Complex::default(); nx * half],
            columns: vec![Complex::default(); nx * half],
            tasks,
        }
    }

    /// q = L⁺ rhs (rhs is overwritten as scratch).
    pub fn solve(&mut self, rhs: &mut [f64], q: &mut [f64]) {
        let (nx, ny, half) = (self.grid.nx, self.grid.ny, self.half);
        let tasks = self.tasks.len();
        let rows_per_task = nx.div_ceil(tasks);
        let (r2c, c2r) = (&self.r2c, &self.c2r);
        // Rows: real FFT along y.
        self.rows
            .par_chunks_mut(rows_per_task * half)
            .zip(rhs.par_chunks_mut(rows_per_task * ny))
            .zip(self.tasks.par_iter_mut())
            .for_each(|((spec, input), t)| {
                for (s, row) in spec.chunks_mut(half).zip(input.chunks_mut(ny)) {
                    r2c.process_with_scratch(row, s, &mut t.r2c)
                        .expect("FFT lengths are fixed at plan time");
                }
            });
        // Transpose, transform along x, divide by λ, transform back, transpose back.
        let rows = &self.rows;
        let columns_per_task = half.div_ceil(tasks);
        let (forward, inverse, inv_eig) = (&self.forward, &self.inverse, &self.inverse_eigenvalues);
        self.columns
            .par_chunks_mut(columns_per_task * nx)
            .zip(self.tasks.par_iter_mut())
            .enumerate()
            .for_each(|(task, (cols, t))| {
                let k0 = task * columns_per_task;
                let width = cols.len() / nx;
                // Tiled gather: a tile's source rows are contiguous runs of TILE bins.
                for i0 in (0..nx).step_by(TILE) {
                    for c0 in (0..width).step_by(TILE) {
                        for i in i0..(i0 + TILE).min(nx) {
                            let source = &rows[i * half + k0 + c0..];
                            for c in c0..(c0 + TILE).min(width) {
                                cols[c * nx + i] = source[c - c0];
                            }
                        }
                    }
                }
                forward.process_with_scratch(cols, &mut t.fft);
                let len = cols.len();
                for (v, s) in cols.iter_mut().zip(&inv_eig[k0 * nx..k0 * nx + len]) {
                    *v *= *s;
                }
                inverse.process_with_scratch(cols, &mut t.fft);
            });
        let columns = &self.columns;
        self.rows
            .par_chunks_mut(TILE * half)
            .enumerate()
            .for_each(|(tile, block)| {
                // Tiled gather back: each column contributes a contiguous run of TILE rows.
                let i0 = tile * TILE;
                let height = block.len() / half;
                for k0 in (0..half).step_by(TILE) {
                    for k2 in k0..(k0 + TILE).min(half) {
                        let source = &columns[k2 * nx + i0..k2 * nx + i0 + height];
                        for (r, &v) in source.iter().enumerate() {
                            block[r * half + k2] = v;
                        }
                    }
                }
            });
        // Rows: inverse real FFT along y.
        self.rows
            .par_chunks_mut(rows_per_task * half)
            .zip(q.par_chunks_mut(rows_per_task * ny))
            .zip(self.tasks.par_iter_mut())
            .for_each(|((spec, out), t)| {
                for (s, row) in spec.chunks(half).zip(out.chunks_mut(ny)) {
                    t.spectrum.copy_from_slice(s);
                    // The imaginary parts of the k2 = 0 (and Nyquist) bins are round-off of a
                    // real signal's spectrum; realfft insists they are exactly zero.
                    t.spectrum[0].im = 0.0;
                    if ny % 2 == 0 {
                        t.spectrum[half - 1].im = 0.0;
                    }
                    c2r.process_with_scratch(&mut t.spectrum, row, &mut t.c2r)
                        .expect("FFT lengths are fixed at plan time");
                }
            });
    }
}

/// Scratch of the projection: the divergence and the potential, f64.
#[derive(Clone)]
pub struct Projection {
    pub solver: PoissonSolver,
    rhs: Vec<f64>,
    pub q: Vec<f64>,
}

impl Projection {
    pub fn new(grid: &Grid) -> Self {
        Projection {
            solver: PoissonSolver::new(grid),
            rhs: vec![0.0; grid.cells()],
            q: vec![0.0; grid.cells()],
        }
    }

    /// u ← u − ∇q, P ← P + q with ∇²q = div u (each part of T separately: the map is linear).
    pub fn project<T: Real>(&mut self, grid: &Grid, ux: &mut [T], uy: &mut [T], p: &mut [T]) {
        for k in 0..T::PARTS {
            divergence_part(grid, ux, uy, k, &mut self.rhs);
            self.solver.solve(&mut self.rhs, &mut self.q);
            subtract_gradient_part(grid, &self.q, k, ux, uy, Some(p));
        }
    }

    /// The adjoint of [`Projection::project`], in place: ū ← ū − ∇L⁺(div ū + P̄); P̄ unchanged.
    pub fn project_vjp(
        &mut self,
        grid: &Grid,
        ux_bar: &mut [f64],
        uy_bar: &mut [f64],
        p_bar: &[f64],
    ) {
        divergence_part(grid, ux_bar, uy_bar, 0, &mut self.rhs);
        par_rows(grid, &mut self.rhs, |i, row| {
            for (r, pb) in row.iter_mut().zip(row_at(p_bar, grid, i, 0)) {
                *r += *pb;
            }
        });
        self.solver.solve(&mut self.rhs, &mut self.q);
        subtract_gradient_part(grid, &self.q, 0, ux_bar, uy_bar, None);
    }
}

/// u_c −= D⁺_c q (and P += q) on part k.
fn subtract_gradient_part<T: Real>(
    grid: &Grid,
    q: &[f64],
    k: usize,
    ux: &mut [T],
    uy: &mut [T],
    p: Option<&mut [T]>,
) {
    let g = *grid;
    let n = g.ny;
    let inv_h = 1.0 / g.h;
    // Zipped row slices (the wrapped column last) so that LLVM vectorises the loops.
    let update = |i: usize, rx: &mut [T], ry: &mut [T]| {
        let (centre, above) = (row_at(q, &g, i, 0), row_at(q, &g, i, 1));
        for ((r, &a), &c) in rx.iter_mut().zip(above).zip(centre) {
            r.set_part(k, r.part(k) - (a - c) * inv_h);
        }
        for ((r, &next), &c) in ry[..n - 1].iter_mut().zip(&centre[1..]).zip(centre) {
            r.set_part(k, r.part(k) - (next - c) * inv_h);
        }
        ry[n - 1].set_part(k, ry[n - 1].part(k) - (centre[0] - centre[n - 1]) * inv_h);
    };
    match p {
        Some(p) => par_rows3(grid, ux, uy, p, |i, rx, ry, rp| {
            update(i, rx, ry);
            for (r, &v) in rp.iter_mut().zip(row_at(q, &g, i, 0)) {
                r.set_part(k, r.part(k) + v);
            }
        }),
        None => super::grid::par_rows2(grid, ux, uy, |i, rx, ry| update(i, rx, ry)),
    }
}
