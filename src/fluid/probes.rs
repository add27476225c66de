//! Sparse sensors: point probes of the velocity (u_x, u_y) and of the accumulated pressure P,
//! read by bilinear interpolation on each quantity's own staggered points (periodic, see
//! [`super::grid`]) either from the state at the end of each control step (`"end"`) or as the
//! mean over the solver sub-steps of the measurement window (`"mean"`, the same steps the powers
//! average):
//!
//!     u_x[i,j] at ((i+1)h, (j+½)h),   u_y[i,j] at ((i+½)h, (j+1)h),   P[i,j] at ((i+½)h, (j+½)h)
//!
//! A probe is a fixed linear functional of x_{t+1}, y_probe = S x_{t+1} with four weights per
//! reading, so its reverse rule is x̄_{t+1} += Sᵀ ȳ_probe and its forward rule ẏ_probe = S ẋ_{t+1}:
//! the plant's existing adjoint carries the rest. A window mean is the same functional applied
//! to every sub-step state s_{i+1} of the window and averaged, ȳ = (1/W) Σ S s_{i+1}, so its reverse
//! rule adds (1/W) Sᵀ ȳ to each s̄_{i+1} as the reverse sweep passes it
//! ([`super::rollout::run_vjp_sampling`]). The probe positions are known parameters (phi), not
//! differentiated.

use super::grid::Grid;
use super::real::Real;
use super::step::SolverState;

/// When the probes read the flow.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub enum ProbeSampling {
    /// The state at the end of the control step, x_{t+1}.
    #[default]
    End,
    /// The mean over the states after each solver sub-step of the measurement window (the last
    /// `measure_periods` of the control step, where the powers are averaged too).
    Mean,
}

impl ProbeSampling {
    pub fn parse(name: &str) -> Option<ProbeSampling> {
        match name {
            "end" => Some(ProbeSampling::End),
            "mean" => Some(ProbeSampling::Mean),
            _ => None,
        }
    }
}

/// Where the probes sit, in metres, as the config lists them.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct ProbeConfig {
    /// Each point gives two readings, u_x then u_y.
    pub velocity: Vec<[f64; 2]>,
    /// Each point gives one reading of the accumulated pressure P.
    pub pressure: Vec<[f64; 2]>,
    /// End-of-step readings or window means (`"probe_sampling"`).
    pub sampling: ProbeSampling,
}

/// One reading: four (state index, weight) pairs whose weights sum to 1.
type Stencil = [(usize, f64); 4];

/// The probes of one grid, as interpolation stencils into the state vector.
#[derive(Debug, Clone, Default)]
pub struct Probes {
    stencils: Vec<Stencil>,
    names: Vec<String>,
    sampling: ProbeSampling,
    /// Cells per field: state index k is field k / cells, cell k % cells.
    cells: usize,
}

/// The bilinear stencil of a point on the staggered lattice whose node (i, j) sits at
/// ((i + offset_x) h, (j + offset_y) h), wrapped periodically, into the field starting at `base`.
fn stencil(grid: &Grid, point: [f64; 2], offset: [f64; 2], base: usize) -> Stencil {
    let a = point[0] / grid.h - offset[0];
    let b = point[1] / grid.h - offset[1];
    let (ia, ib) = (a.floor(), b.floor());
    let (fa, fb) = (a - ia, b - ib);
    let wrap = |k: f64, n: usize| (k as i64).rem_euclid(n as i64) as usize;
    let (i0, j0) = (wrap(ia, grid.nx), wrap(ib, grid.ny));
    let (i1, j1) = (grid.ip(i0), grid.jp(j0));
    [
        (base + grid.idx(i0, j0), (1.0 - fa) * (1.0 - fb)),
        (base + grid.idx(i1, j0), fa * (1.0 - fb)),
        (base + grid.idx(i0, j1), (1.0 - fa) * fb),
        (base + grid.idx(i1, j1), fa * fb),
    ]
}

impl Probes {
    /// Stencils for the configured points on `grid`; the state holds u_x, u_y and P in that
    /// order, each `grid.cells()` long.
    pub fn new(grid: &Grid, config: &ProbeConfig) -> Probes {
        let n = grid.cells();
        let mut probes = Probes {
            sampling: config.sampling,
            cells: n,
            ..Probes::default()
        };
        for (k, &p) in config.velocity.iter().enumerate() {
            probes.stencils.push(stencil(grid, p, [1.0, 0.5], 0));
            probes.stencils.push(stencil(grid, p, [0.5, 1.0], n));
            probes.names.push(format!("probe{k}.u_x"));
            probes.names.push(format!("probe{k}.u_y"));
        }
        for (k, &p) in config.pressure.iter().enumerate() {
            probes.stencils.push(stencil(grid, p, [0.5, 0.5], 2 * n));
            probes.names.push(format!("pressure_probe{k}.p"));
        }
        probes
    }

    /// The number of readings (two per velocity probe, one per pressure probe).
    pub fn len(&self) -> usize {
        self.stencils.len()
    }

    pub fn is_empty(&self) -> bool {
        self.stencils.is_empty()
    }

    /// The readings' names, in output order.
    pub fn names(&self) -> &[String] {
        &self.names
    }

    pub fn sampling(&self) -> ProbeSampling {
        self.sampling
    }

    /// y = S x: every reading of the state `x` (or of a tangent of it).
    pub fn sample(&self, x: &[f64], y: &mut [f64]) {
        for (y, s) in y.iter_mut().zip(&self.stencils) {
            *y = s.iter().map(|&(i, w)| w * x[i]).sum();
        }
    }

    /// x̄ += Sᵀ ȳ: the readings' cotangents added to the state's.
    pub fn sample_vjp(&self, y_bar: &[f64], x_bar: &mut [f64]) {
        for (&g, s) in y_bar.iter().zip(&self.stencils) {
            for &(i, w) in s {
                x_bar[i] += w * g;
            }
        }
    }

    /// The field of a solver state that state index `k` falls in, and the cell.
    fn field<'s, T>(&self, s: &'s SolverState<T>, k: usize) -> (&'s [T], usize) {
        let (f, cell) = (k / self.cells, k % self.cells);
        let field = match f {
            0 => &s.ux,
            1 => &s.uy,
            _ => &s.p,
        };
        (field, cell)
    }

    /// y += w S s: `weight` times every reading of a solver state (one sub-step's share of a
    /// window mean), in any [`Real`] (the forward-mode rule runs it on duals).
    pub fn accumulate<T: Real>(&self, s: &SolverState<T>, weight: f64, y: &mut [T]) {
        for (y, stencil) in y.iter_mut().zip(&self.stencils) {
            let mut v = T::cst(0.0);
            for &(k, w) in stencil {
                let (field, cell) = self.field(s, k);
                v += field[cell] * (w * weight);
            }
            *y += v;
        }
    }

    /// s̄ += w Sᵀ ȳ: the adjoint of [`Probes::accumulate`].
    pub fn accumulate_vjp(&self, y_bar: &[f64], weight: f64, s_bar: &mut SolverState<f64>) {
        for (&g, stencil) in y_bar.iter().zip(&self.stencils) {
            for &(k, w) in stencil {
                let (f, cell) = (k / self.cells, k % self.cells);
                let field = match f {
                    0 => &mut s_bar.ux,
                    1 => &mut s_bar.uy,
                    _ => &mut s_bar.p,
                };
                field[cell] += w * weight * g;
            }
        }
    }
}
