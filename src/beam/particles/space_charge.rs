//! Cheetah 0.8.4's `SpaceChargeKick`: the momentum kick of a bunch's own field over an effect
//! length L, by the integrated Green's function (IGF) method on a 3-D grid (Mayes, Ryne & Sagan,
//! PRSTAB 9, 044204 (2006)), in Cheetah's laboratory-frame form:
//!
//! 1. SI phase space (x, px, y, py, z, pz) [`to_si`]; z = −β τ;
//! 2. cloud-in-cell charge density ρ (charges × survival) on an (nx, ny, nz) grid spanning
//!    ±extent·σ in (x, y, and — as Cheetah — σ_τ for z), cell volume dx dy dz;
//! 3. potential φ = (1/4πε₀) G ⊛ ρ, G the IGF of the cell with the z cell stretched by γ, as a
//!    zero-padded (2n)³ circular convolution by FFT (Hockney's open boundaries);
//! 4. F = −(1/γ²) ∇φ by central differences (zero on the grid's faces), times e (Cheetah's
//!    force is per elementary charge), interpolated back to the particles by trilinear weights on
//!    cell corners (Cheetah's interpolation uses node positions (p + extent)/cell, its deposit
//!    cell centres (p + extent)/cell − ½: copied as is);
//! 5. p += F L/(β c), positions unchanged; back to Cheetah's coordinates [`from_si`].
//!
//! Forward only: its VJP (adjoint of the deposit, the convolution — G is symmetric, so the
//! adjoint is the same convolution — the difference stencil and the interpolation, plus the
//! dependence of the grid on σ) is not implemented, and the tracker refuses to differentiate
//! through a kick. The FFT plans and buffers are made per call (no reuse yet).

use rustfft::num_complex::Complex64;
use rustfft::FftPlanner;

use super::statistics::moments_of;
use super::ParticleBeam;
use crate::beam::species::{Relativistic, Species};
use crate::error::{Error, Result};

/// Elementary charge, C (SI exact).
const E_CHARGE: f64 = 1.602_176_634e-19;
/// Vacuum permittivity, F/m (CODATA 2022, as scipy 1.17).
const EPSILON_0: f64 = 8.854_187_818_8e-12;
/// m/s (exact).
const C_LIGHT: f64 = 299_792_458.0;
/// kg per eV/c² (CODATA 2022, scipy's "electron volt-kilogram relationship").
const EV_TO_KG: f64 = 1.782_661_921_627_897_5e-36;

/// A space-charge kick with Cheetah's parameters.
#[derive(Debug, Clone, PartialEq)]
pub struct SpaceChargeKick {
    /// L, m.
    pub effect_length_m: f64,
    /// (nx, ny, nz) cells.
    pub grid_shape: [usize; 3],
    /// Half-widths of the grid in beam sizes (σ_x, σ_y, σ_τ); Cheetah's default 3.
    pub grid_extent_sigmas: [f64; 3],
}

impl SpaceChargeKick {
    /// Applies the kick to `beam` in place (reference energy `rel`, `species`).
    pub fn apply(
        &self,
        beam: &mut ParticleBeam,
        rel: &Relativistic,
        species: &Species,
    ) -> Result<()> {
        beam.validate()?;
        if self.grid_shape.iter().any(|&n| n < 3) {
            return Err(Error::InvalidArgument(format!(
                "space charge: grid_shape {:?} needs at least 3 cells per axis (central differences)",
                self.grid_shape
            )));
        }
        if !(self.effect_length_m.is_finite() && self.effect_length_m >= 0.0)
            || self
                .grid_extent_sigmas
                .iter()
                .any(|e| !e.is_finite() || *e <= 0.0)
        {
            return Err(Error::InvalidArgument(format!(
                "space charge: effect length {} m and grid extents {:?} must be finite (length ≥ 0, extents > 0)",
                self.effect_length_m, self.grid_extent_sigmas
            )));
        }
        let (_, cov) = moments_of(&beam.particles, &beam.survival);
        let sigma = [cov[(0, 0)].sqrt(), cov[(2, 2)].sqrt(), cov[(4, 4)].sqrt()];
        let half: [f64; 3] = std::array::from_fn(|k| self.grid_extent_sigmas[k] * sigma[k]);
        if half.iter().any(|h| h.is_nan() || *h <= 0.0) {
            return Err(Error::InvalidArgument(
                "space charge: the beam has zero size in x, y or τ (the grid would be empty)"
                    .into(),
            ));
        }
        let n = self.grid_shape;
        let cell: [f64; 3] = std::array::from_fn(|k| 2.0 * half[k] / n[k] as f64);
        let dt = self.effect_length_m / (C_LIGHT * rel.beta);
        let mass_kg = species.mass_ev * EV_TO_KG;

        let mut si: Vec<[f64; 6]> = beam
            .particles
            .iter()
            .map(|p| to_si(p, rel, mass_kg))
            .collect();
        let weights: Vec<f64> = beam
            .charges_c
            .iter()
            .zip(&beam.survival)
            .map(|(q, w)| q * w)
            .collect();

        let rho = deposit(&si, &weights, n, half, cell);
        let phi = potential(&rho, n, cell, rel.gamma);
        let grad = gradient(&phi, n, cell, rel.igamma2);
        for p in si.iter_mut() {
            let f = interpolate(&grad, n, half, cell, [p[0], p[2], p[4]]);
            p[1] += f[0] * dt;
            p[3] += f[1] * dt;
            p[5] += f[2] * dt;
        }
        for (p, s) in beam.particles.iter_mut().zip(&si) {
            *p = from_si(s, rel, mass_kg);
        }
        Ok(())
    }
}

/// Cheetah's `to_xyz_pxpypz`: (x, px, y, py, z, pz) in m and kg m/s.
fn to_si(p: &[f64; 7], rel: &Relativistic, mass_kg: f64) -> [f64; 6] {
    let p0 = rel.gamma * rel.beta * mass_kg * C_LIGHT;
    let gamma = rel.gamma * (1.0 + p[5] * rel.beta);
    let beta = (1.0 - 1.0 / (gamma * gamma)).sqrt();
    let momentum = gamma * mass_kg * beta * C_LIGHT;
    let px = p[1] * p0;
    let py = p[3] * p0;
    let z = p[4] * -rel.beta;
    let pz = (momentum * momentum - px * px - py * py).sqrt();
    [p[0], px, p[2], py, z, pz]
}

/// Cheetah's `from_xyz_pxpypz`.
fn from_si(s: &[f64; 6], rel: &Relativistic, mass_kg: f64) -> [f64; 7] {
    let p0 = rel.gamma * rel.beta * mass_kg * C_LIGHT;
    let p = (s[1] * s[1] + s[3] * s[3] + s[5] * s[5]).sqrt();
    let ratio = p / (mass_kg * C_LIGHT);
    let gamma = (1.0 + ratio * ratio).sqrt();
    [
        s[0],
        s[1] / p0,
        s[2],
        s[3] / p0,
        -s[4] / rel.beta,
        (gamma - rel.gamma) / (rel.beta * rel.gamma),
        1.0,
    ]
}

fn flat(n: [usize; 3], i: usize, j: usize, k: usize) -> usize {
    (i * n[1] + j) * n[2] + k
}

/// Cloud-in-cell density (C/m³) on the n grid (Cheetah's `cloud_in_cell_charge_deposition`:
/// bin centres, particles outside ±half carry nothing, corners outside the grid dropped).
fn deposit(
    si: &[[f64; 6]],
    weights: &[f64],
    n: [usize; 3],
    half: [f64; 3],
    cell: [f64; 3],
) -> Vec<f64> {
    let mut grid = vec![0.0; n[0] * n[1] * n[2]];
    for (p, &q) in si.iter().zip(weights) {
        let pos = [p[0], p[2], p[4]];
        if (0..3).any(|a| !(pos[a] >= -half[a] && pos[a] <= half[a])) {
            continue;
        }
        let mut base = [0i64; 3];
        let mut frac = [0.0; 3];
        for a in 0..3 {
            let width = (half[a] - -half[a]) / n[a] as f64;
            let u = (pos[a] - -half[a]) / width - 0.5;
            let f = u.floor();
            base[a] = f as i64;
            frac[a] = u - f;
        }
        for corner in 0..8 {
            let off = [(corner >> 2) & 1, (corner >> 1) & 1, corner & 1];
            let mut w = q;
            let mut idx = [0usize; 3];
            let mut inside = true;
            for a in 0..3 {
                let i = base[a] + off[a] as i64;
                if i < 0 || i >= n[a] as i64 {
                    inside = false;
                    break;
                }
                idx[a] = i as usize;
                w *= if off[a] == 0 { 1.0 - frac[a] } else { frac[a] };
            }
            if inside {
                grid[flat(n, idx[0], idx[1], idx[2])] += w;
            }
        }
    }
    let inv_volume = 1.0 / (cell[0] * cell[1] * cell[2]);
    for v in &mut grid {
        *v *= inv_volume;
    }
    grid
}

/// The integrated potential of Cheetah's `_integrated_potential` (an antiderivative of 1/r over
/// a box corner).
fn integrated_potential(x: f64, y: f64, t: f64) -> f64 {
    let r = (x * x + y * y + t * t).sqrt();
    -0.5 * t * t * (x * y / (t * r)).atan()
        - 0.5 * y * y * (x * t / (y * r)).atan()
        - 0.5 * x * x * (y * t / (x * r)).atan()
        + y * t * (x / (y * y + t * t).sqrt()).asinh()
        + x * t * (y / (x * x + t * t).sqrt()).asinh()
        + x * y * (t / (x * x + y * y).sqrt()).asinh()
}

/// φ on the n grid: the (2n)³ circular convolution of zero-padded ρ with the mirrored IGF.
fn potential(rho: &[f64], n: [usize; 3], cell: [f64; 3], gamma: f64) -> Vec<f64> {
    let m = [2 * n[0], 2 * n[1], 2 * n[2]];
    let (dx, dy, dz) = (cell[0], cell[1], cell[2] * gamma);
    let mut g = vec![Complex64::new(0.0, 0.0); m[0] * m[1] * m[2]];
    let mut r = vec![Complex64::new(0.0, 0.0); m[0] * m[1] * m[2]];
    // Cheetah leaves index n of each axis at 0 and mirrors 1..n into n+1..2n.
    let source = |i: usize, nn: usize| -> Option<usize> {
        if i < nn {
            Some(i)
        } else if i == nn {
            None
        } else {
            Some(2 * nn - i)
        }
    };
    let mut values = vec![0.0; n[0] * n[1] * n[2]];
    for i in 0..n[0] {
        for j in 0..n[1] {
            for k in 0..n[2] {
                let (x, y, t) = (i as f64 * dx, j as f64 * dy, k as f64 * dz);
                let (hx, hy, ht) = (0.5 * dx, 0.5 * dy, 0.5 * dz);
                values[flat(n, i, j, k)] = integrated_potential(x + hx, y + hy, t + ht)
                    - integrated_potential(x - hx, y + hy, t + ht)
                    - integrated_potential(x + hx, y - hy, t + ht)
                    - integrated_potential(x + hx, y + hy, t - ht)
                    + integrated_potential(x + hx, y - hy, t - ht)
                    + integrated_potential(x - hx, y + hy, t - ht)
                    + integrated_potential(x - hx, y - hy, t + ht)
                    - integrated_potential(x - hx, y - hy, t - ht);
            }
        }
    }
    for i in 0..m[0] {
        for j in 0..m[1] {
            for k in 0..m[2] {
                if let (Some(a), Some(b), Some(c)) =
                    (source(i, n[0]), source(j, n[1]), source(k, n[2]))
                {
                    g[flat(m, i, j, k)].re = values[flat(n, a, b, c)];
                }
            }
        }
    }
    for i in 0..n[0] {
        for j in 0..n[1] {
            for k in 0..n[2] {
                r[flat(m, i, j, k)].re = rho[flat(n, i, j, k)];
            }
        }
    }
    let mut planner = FftPlanner::<f64>::new();
    fft3(&mut planner, &mut g, m, false);
    fft3(&mut planner, &mut r, m, false);
    for (a, b) in r.iter_mut().zip(&g) {
        *a *= b;
    }
    fft3(&mut planner, &mut r, m, true);
    let scale = 1.0 / (4.0 * std::f64::consts::PI * EPSILON_0) / (m[0] * m[1] * m[2]) as f64;
    let mut phi = vec![0.0; n[0] * n[1] * n[2]];
    for i in 0..n[0] {
        for j in 0..n[1] {
            for k in 0..n[2] {
                phi[flat(n, i, j, k)] = r[flat(m, i, j, k)].re * scale;
            }
        }
    }
    phi
}

/// In-place 3-D FFT (unnormalised), one axis at a time.
fn fft3(planner: &mut FftPlanner<f64>, data: &mut [Complex64], m: [usize; 3], inverse: bool) {
    for axis in 0..3 {
        let len = m[axis];
        let fft = if inverse {
            planner.plan_fft_inverse(len)
        } else {
            planner.plan_fft_forward(len)
        };
        let mut line = vec![Complex64::new(0.0, 0.0); len];
        let strides = [m[1] * m[2], m[2], 1];
        let others: Vec<usize> = (0..3).filter(|&a| a != axis).collect();
        for u in 0..m[others[0]] {
            for v in 0..m[others[1]] {
                let start = u * strides[others[0]] + v * strides[others[1]];
                for (t, slot) in line.iter_mut().enumerate() {
                    *slot = data[start + t * strides[axis]];
                }
                fft.process(&mut line);
                for (t, value) in line.iter().enumerate() {
                    data[start + t * strides[axis]] = *value;
                }
            }
        }
    }
}

/// −(1/γ²) ∇φ by central differences, zero on each axis's first and last plane.
fn gradient(phi: &[f64], n: [usize; 3], cell: [f64; 3], igamma2: f64) -> [Vec<f64>; 3] {
    let mut out = [
        vec![0.0; phi.len()],
        vec![0.0; phi.len()],
        vec![0.0; phi.len()],
    ];
    for i in 0..n[0] {
        for j in 0..n[1] {
            for k in 0..n[2] {
                let at = flat(n, i, j, k);
                let idx = [i, j, k];
                for a in 0..3 {
                    if idx[a] == 0 || idx[a] == n[a] - 1 {
                        continue;
                    }
                    let mut lo = idx;
                    let mut hi = idx;
                    lo[a] -= 1;
                    hi[a] += 1;
                    let d = (phi[flat(n, hi[0], hi[1], hi[2])] - phi[flat(n, lo[0], lo[1], lo[2])])
                        * (0.5 * (1.0 / cell[a]));
                    out[a][at] = -igamma2 * d;
                }
            }
        }
    }
    out
}

/// e × the trilinear interpolation of the force field at a particle (Cheetah's
/// `_compute_forces`: nodes at (p + half)/cell, corners outside the grid dropped).
fn interpolate(
    grad: &[Vec<f64>; 3],
    n: [usize; 3],
    half: [f64; 3],
    cell: [f64; 3],
    pos: [f64; 3],
) -> [f64; 3] {
    let u: [f64; 3] = std::array::from_fn(|a| (pos[a] + half[a]) / cell[a]);
    let base: [i64; 3] = std::array::from_fn(|a| u[a].floor() as i64);
    let mut f = [0.0; 3];
    for corner in 0..8 {
        let off = [(corner >> 2) & 1, (corner >> 1) & 1, corner & 1];
        let idx: [i64; 3] = std::array::from_fn(|a| base[a] + off[a] as i64);
        if (0..3).any(|a| idx[a] < 0 || idx[a] >= n[a] as i64) {
            continue;
        }
        let w: f64 = (0..3)
            .map(|a| 1.0 - (u[a] - idx[a] as f64).abs())
            .product::<f64>()
            * E_CHARGE;
        let at = flat(n, idx[0] as usize, idx[1] as usize, idx[2] as usize);
        for a in 0..3 {
            f[a] += w * grad[a][at];
        }
    }
    f
}
