//! Sparse sensors: point probes of the velocity (u_x, u_y) and of the accumulated pressure P,
//! read from the state at the end of each control step by bilinear interpolation on each
//! quantity's own staggered points (periodic, see [`super::grid`]):
//!
//!     u_x[i,j] at ((i+1)h, (j+½)h),   u_y[i,j] at ((i+½)h, (j+1)h),   P[i,j] at ((i+½)h, (j+½)h)
//!
//! A probe is a fixed linear functional of x_{t+1}, y_probe = S x_{t+1} with four weights per
//! reading, so its reverse rule is x̄_{t+1} += Sᵀ ȳ_probe and its forward rule ẏ_probe = S ẋ_{t+1}:
//! the plant's existing adjoint carries the rest. The probe positions are known parameters (phi),
//! not differentiated.

use super::grid::Grid;

/// Where the probes sit, in metres, as the config lists them.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct ProbeConfig {
    /// Each point gives two readings, u_x then u_y.
    pub velocity: Vec<[f64; 2]>,
    /// Each point gives one reading of the accumulated pressure P.
    pub pressure: Vec<[f64; 2]>,
}

/// One reading: four (state index, weight) pairs whose weights sum to 1.
type Stencil = [(usize, f64); 4];

/// The probes of one grid, as interpolation stencils into the state vector.
#[derive(Debug, Clone, Default)]
pub struct Probes {
    stencils: Vec<Stencil>,
    names: Vec<String>,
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
        let mut probes = Probes::default();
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
}

#[cfg(test)]
mod tests {
    use super::*;

    fn grid() -> Grid {
        Grid::new(8, 6, 1.6, 1.2)
    }

    #[test]
    fn a_probe_on_a_node_reads_that_node_and_between_nodes_their_average() {
        let g = grid();
        let n = g.cells();
        let x: Vec<f64> = (0..3 * n).map(|k| (k as f64).sin()).collect();
        let h = g.h;
        // u_x[2,3] sits at (3h, 3.5h); u_y[2,3] at (2.5h, 4h); P[2,3] at (2.5h, 3.5h).
        let config = ProbeConfig {
            velocity: vec![[3.0 * h, 3.5 * h], [3.5 * h, 3.5 * h]],
            pressure: vec![[2.5 * h, 3.5 * h]],
        };
        let probes = Probes::new(&g, &config);
        let mut y = vec![0.0; probes.len()];
        probes.sample(&x, &mut y);
        assert!((y[0] - x[g.idx(2, 3)]).abs() < 1e-15);
        let uy_at = [2.5 * h, 4.0 * h];
        let uy = Probes::new(
            &g,
            &ProbeConfig {
                velocity: vec![uy_at],
                pressure: vec![],
            },
        );
        let mut yy = [0.0; 2];
        uy.sample(&x, &mut yy);
        assert!((yy[1] - x[n + g.idx(2, 3)]).abs() < 1e-15);
        assert!((y[2] - 0.5 * (x[g.idx(2, 3)] + x[g.idx(3, 3)])).abs() < 1e-15);
        assert!((y[4] - x[2 * n + g.idx(2, 3)]).abs() < 1e-15);
    }

    #[test]
    fn probes_wrap_around_the_periodic_box() {
        let g = grid();
        let x: Vec<f64> = (0..3 * g.cells()).map(|k| (0.3 * k as f64).cos()).collect();
        let p = [0.03, 1.19];
        let shifted = [p[0] + g.lx, p[1] - g.ly];
        let (mut a, mut b) = ([0.0; 3], [0.0; 3]);
        let config = |q| ProbeConfig {
            velocity: vec![q],
            pressure: vec![q],
        };
        Probes::new(&g, &config(p)).sample(&x, &mut a);
        Probes::new(&g, &config(shifted)).sample(&x, &mut b);
        for (a, b) in a.iter().zip(&b) {
            assert!((a - b).abs() < 1e-12, "{a} vs {b}");
        }
    }

    #[test]
    fn bilinear_probes_converge_at_second_order_on_a_smooth_field() {
        let point = [0.713, 0.291];
        let f = |x: f64, y: f64| {
            (2.0 * std::f64::consts::PI * x).sin() * (std::f64::consts::PI * y).cos()
        };
        let error = |cells: usize| {
            let g = Grid::new(cells, cells, 2.0, 2.0);
            let mut x = vec![0.0; 3 * g.cells()];
            for i in 0..cells {
                for j in 0..cells {
                    x[g.idx(i, j)] = f((i as f64 + 1.0) * g.h, (j as f64 + 0.5) * g.h);
                }
            }
            let probes = Probes::new(
                &g,
                &ProbeConfig {
                    velocity: vec![point],
                    pressure: vec![],
                },
            );
            let mut y = [0.0; 2];
            probes.sample(&x, &mut y);
            (y[0] - f(point[0], point[1])).abs()
        };
        let (coarse, fine) = (error(32), error(64));
        let order = (coarse / fine).log2();
        // Bilinear interpolation is second order; at one point the leading error terms may
        // partly cancel, so the observed order can exceed 2 (2.5 here) but never fall below it.
        assert!(order > 1.8, "order {order} ({coarse} → {fine})");
    }

    /// ⟨S x, ȳ⟩ = ⟨x, Sᵀ ȳ⟩ at random points and random vectors.
    #[test]
    fn the_probe_adjoint_satisfies_the_dot_product_identity() {
        let g = grid();
        let mut s = 12345u64;
        let mut next = || {
            s = s
                .wrapping_mul(6364136223846793005)
                .wrapping_add(1442695040888963407);
            (s >> 11) as f64 / (1u64 << 53) as f64
        };
        let config = ProbeConfig {
            velocity: (0..5).map(|_| [next() * g.lx, next() * g.ly]).collect(),
            pressure: (0..3).map(|_| [next() * g.lx, next() * g.ly]).collect(),
        };
        let probes = Probes::new(&g, &config);
        let x: Vec<f64> = (0..3 * g.cells()).map(|_| next() - 0.5).collect();
        let y_bar: Vec<f64> = (0..probes.len()).map(|_| next() - 0.5).collect();
        let mut y = vec![0.0; probes.len()];
        probes.sample(&x, &mut y);
        let mut x_bar = vec![0.0; x.len()];
        probes.sample_vjp(&y_bar, &mut x_bar);
        let lhs: f64 = y.iter().zip(&y_bar).map(|(a, b)| a * b).sum();
        let rhs: f64 = x.iter().zip(&x_bar).map(|(a, b)| a * b).sum();
        assert!(
            (lhs - rhs).abs() <= 1e-14 * lhs.abs().max(1.0),
            "{lhs} vs {rhs}"
        );
    }
}
