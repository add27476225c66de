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
//! Derivatives: [`SpaceChargeKick::apply_jvp`] and [`SpaceChargeKick::apply_vjp`], hand-derived
//! beside the forward. The reverse sweep runs the forward's steps backwards: from_si's Jacobian,
//! the interpolation's transpose (a cloud-in-cell deposit of the force cotangents on the node
//! grid) plus the motion of each particle's trilinear weights, the difference stencil's
//! transpose, the convolution's adjoint (the padded kernel is mirror symmetric, so the adjoint
//! is the same convolution; the kernel's own cotangent is the correlation of φ̄ with ρ, one FFT
//! product with the conjugate), the deposit's transpose (an interpolation of ρ̄) plus the motion of
//! the deposit weights, and to_si's Jacobian. **The grid depends on the beam** (as Cheetah's, its
//! half-widths are extent·σ of the incoming particles), and that dependence is differentiated
//! too: the grid coordinates u = n(p + h)/(2h) move with h, the density carries 1/V, the stencil
//! 1/cell, and the IGF kernel its cell (∂G/∂cell from the closed-form partial derivatives of the
//! integrated potential); h̄ goes to the particles through the covariance's VJP.
//!
//! **Non-differentiable points.** The CIC deposit and the trilinear interpolation are piecewise
//! linear in the positions: the kick has a kink where a particle crosses a cell boundary of the
//! deposit's centre grid or of the interpolation's node grid, and a jump where it crosses the
//! grid's edge ±extent·σ (it starts or stops depositing charge). The derivative returned there
//! is one side's; tests use random particles, away from these sets (the Taylor test's steps are
//! kept small for that reason).
//!
//! **Parallel, and the same for any thread count.** The per-particle steps run over rayon's
//! threads in particle order (each particle's result is its own, so the answer is bit-identical
//! to a serial loop). The scatters (the deposit, its tangent, the interpolation's transpose) sum
//! into one partial grid per fixed block of particles, [`block_len`], and the partial grids are
//! added in block order: the rounding depends on the particle count only, never on the threads.
//! The IGF kernel runs over rayon by planes and each FFT pass over lines (rustfft's own kernels,
//! with one scratch buffer per task instead of an allocation per line); every value there is
//! computed exactly as serially.

use rayon::prelude::*;
use rustfft::num_complex::Complex64;
use rustfft::{Fft, FftPlanner};
use std::cell::RefCell;
use std::sync::Arc;

thread_local! {
    /// rustfft's planner caches the plans it has made: one per thread serves every kick.
    static PLANNER: RefCell<FftPlanner<f64>> = RefCell::new(FftPlanner::new());
}

use super::statistics::{moments_jvp, moments_of, moments_vjp_at};
use super::{Particle, ParticleBeam};
use crate::beam::species::{Relativistic, Species};
use crate::beam::{Map7, Vec7};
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

/// The grid of one kick: cells, half-widths and the IGF cell (dx, dy, γ dz), all set by the
/// incoming beam's σ_x, σ_y, σ_τ.
#[derive(Debug, Clone, Copy)]
struct Grid {
    n: [usize; 3],
    half: [f64; 3],
    cell: [f64; 3],
    sigma: [f64; 3],
}

/// What the forward pass leaves for the derivatives.
struct Forward {
    grid: Grid,
    mu: Vec7,
    si: Vec<[f64; 6]>,
    weights: Vec<f64>,
    gv: Vec<f64>,
    rho: Vec<f64>,
    field: [Vec<f64>; 3],
    dt: f64,
    mass_kg: f64,
}

impl Forward {
    /// A particle's SI coordinates after the kick: p += F(x) L/(β c), positions unchanged.
    fn kicked(&self, s: &[f64; 6]) -> [f64; 6] {
        let Grid { n, half, cell, .. } = self.grid;
        let f = interpolate(&self.field, n, half, cell, [s[0], s[2], s[4]]);
        let mut out = *s;
        out[1] += f[0] * self.dt;
        out[3] += f[1] * self.dt;
        out[5] += f[2] * self.dt;
        out
    }
}

impl SpaceChargeKick {
    fn forward(
        &self,
        beam: &ParticleBeam,
        rel: &Relativistic,
        species: &Species,
    ) -> Result<Forward> {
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
        let (mu, cov) = moments_of(&beam.particles, &beam.survival);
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
        let grid = Grid {
            n,
            half,
            cell,
            sigma,
        };
        let dt = self.effect_length_m / (C_LIGHT * rel.beta);
        let mass_kg = species.mass_ev * EV_TO_KG;
        let si: Vec<[f64; 6]> = beam
            .particles
            .par_iter()
            .map(|p| to_si(p, rel, mass_kg))
            .collect();
        let weights: Vec<f64> = beam
            .charges_c
            .iter()
            .zip(&beam.survival)
            .map(|(q, w)| q * w)
            .collect();
        let rho = deposit(&si, &weights, n, half, cell);
        let gv = igf_values(n, igf_cell(cell, rel.gamma), None);
        let phi = convolve(&gv, &rho, n);
        let field = gradient(&phi, n, cell, rel.igamma2);
        Ok(Forward {
            grid,
            mu,
            si,
            weights,
            gv,
            rho,
            field,
            dt,
            mass_kg,
        })
    }

    /// Applies the kick to `beam` in place (reference energy `rel`, `species`).
    pub fn apply(
        &self,
        beam: &mut ParticleBeam,
        rel: &Relativistic,
        species: &Species,
    ) -> Result<()> {
        let fw = self.forward(beam, rel, species)?;
        beam.particles
            .par_iter_mut()
            .zip(fw.si.par_iter())
            .for_each(|(p, s)| {
                *p = from_si(&fw.kicked(s), rel, fw.mass_kg);
            });
        Ok(())
    }

    /// Forward mode: `dot` holds the tangents of the particles of `beam` entering the kick and
    /// is replaced by the tangents of the particles leaving it (charges and survival fixed).
    /// The derivative includes the grid's dependence on σ_x, σ_y, σ_τ (half-widths, cell
    /// volume, the IGF's cell and the difference stencil). The cloud-in-cell and interpolation
    /// weights are piecewise linear: at a particle on a cell boundary (of either the deposit's
    /// centre grid or the interpolation's node grid) and at the grid's edge (±extent·σ, where a
    /// particle starts or stops depositing) the kick is not differentiable; the derivative
    /// returned there is one side's.
    pub fn apply_jvp(
        &self,
        beam: &ParticleBeam,
        rel: &Relativistic,
        species: &Species,
        dot: &mut [Particle],
    ) -> Result<()> {
        check_len(beam, dot.len())?;
        let fw = self.forward(beam, rel, species)?;
        let Grid {
            n,
            half,
            cell,
            sigma,
        } = fw.grid;
        let (_, cov_dot) = moments_jvp(&beam.particles, &beam.survival, &fw.mu, dot);
        let cov_index = [0, 2, 4];
        let half_dot: [f64; 3] = std::array::from_fn(|a| {
            let i = cov_index[a];
            self.grid_extent_sigmas[a] * cov_dot[(i, i)] / (2.0 * sigma[a])
        });
        let cell_dot: [f64; 3] = std::array::from_fn(|a| 2.0 * half_dot[a] / n[a] as f64);
        let s_dot: Vec<[f64; 6]> = beam
            .particles
            .par_iter()
            .zip(dot.par_iter())
            .map(|(p, d)| {
                let j = to_si_jacobian(p, rel, fw.mass_kg);
                std::array::from_fn(|r| (0..7).map(|c| j[r][c] * d[c]).sum())
            })
            .collect();
        // ρ̇: the moving weights, and ρ ∝ 1/V with V̇/V = Σ ḣ/h.
        let inv_volume = 1.0 / (cell[0] * cell[1] * cell[2]);
        let block = block_len(fw.si.len());
        let partials: Vec<Vec<f64>> = fw
            .si
            .par_chunks(block)
            .zip(s_dot.par_chunks(block))
            .zip(fw.weights.par_chunks(block))
            .map(|((si, s_dot), weights)| {
                let mut part = vec![0.0; fw.rho.len()];
                for ((s, sd), &q) in si.iter().zip(s_dot).zip(weights) {
                    let pos = [s[0], s[2], s[4]];
                    let Some((base, frac)) = deposit_cell(pos, n, half) else {
                        continue;
                    };
                    let ud = u_dot(pos, [sd[0], sd[2], sd[4]], half, half_dot, n);
                    for_corners(base, frac, n, |at, _, dw| {
                        let wd: f64 = (0..3).map(|a| dw[a] * ud[a]).sum();
                        part[at] += q * wd * inv_volume;
                    });
                }
                part
            })
            .collect();
        let mut rho_dot = sum_in_order(partials, fw.rho.len());
        let volume_rate: f64 = (0..3).map(|a| half_dot[a] / half[a]).sum();
        for (rd, r) in rho_dot.iter_mut().zip(&fw.rho) {
            *rd -= r * volume_rate;
        }
        // φ̇ = G ⊛ ρ̇ + Ġ ⊛ ρ.
        let d = igf_cell(cell, rel.gamma);
        let d_dot = [cell_dot[0], cell_dot[1], cell_dot[2] * rel.gamma];
        let gv_dot = igf_values(n, d, Some(d_dot));
        let mut phi_dot = convolve(&fw.gv, &rho_dot, n);
        for (a, b) in phi_dot.iter_mut().zip(convolve(&gv_dot, &fw.rho, n)) {
            *a += b;
        }
        let mut field_dot = gradient(&phi_dot, n, cell, rel.igamma2);
        for a in 0..3 {
            for (fd, f) in field_dot[a].iter_mut().zip(&fw.field[a]) {
                *fd -= f * cell_dot[a] / cell[a];
            }
        }
        let field = &fw.field;
        fw.si
            .par_iter()
            .zip(dot.par_iter_mut().zip(s_dot.par_iter()))
            .for_each(|(s, (d, sd))| {
                let pos = [s[0], s[2], s[4]];
                let f_dot = interpolate(&field_dot, n, half, cell, pos);
                let ud = u_dot(pos, [sd[0], sd[2], sd[4]], half, half_dot, n);
                let df = interpolate_du(field, n, half, cell, pos);
                let out = fw.kicked(s);
                let mut out_dot = *sd;
                for k in 0..3 {
                    let chain: f64 = (0..3).map(|a| df[k][a] * ud[a]).sum();
                    out_dot[2 * k + 1] += (f_dot[k] + chain) * fw.dt;
                }
                let j = from_si_jacobian(&out, rel, fw.mass_kg);
                *d = std::array::from_fn(|r| (0..6).map(|c| j[r][c] * out_dot[c]).sum());
            });
        Ok(())
    }

    /// Reverse mode of [`SpaceChargeKick::apply`]: `bar` holds the cotangents of the particles
    /// leaving the kick and is replaced by those of the particles of `beam` entering it. The
    /// adjoints, in reverse order: the interpolation's transpose (a deposit of the cotangents on
    /// the node grid), the difference stencil's transpose, the convolution's (G is mirror
    /// symmetric on the padded grid, so its adjoint is the same convolution), the deposit's
    /// transpose (an interpolation); plus the motion of every particle's weights, and the grid's
    /// dependence on σ (∂G/∂cell by the IGF's partial derivatives, the 1/V of the density, the 1/cell
    /// of the stencil, the moving nodes), taken to the particles through the covariance's VJP.
    /// Non-differentiable points as for [`SpaceChargeKick::apply_jvp`].
    pub fn apply_vjp(
        &self,
        beam: &ParticleBeam,
        rel: &Relativistic,
        species: &Species,
        bar: &mut [Particle],
    ) -> Result<()> {
        check_len(beam, bar.len())?;
        let fw = self.forward(beam, rel, species)?;
        let Grid {
            n,
            half,
            cell,
            sigma,
        } = fw.grid;
        let size = fw.rho.len();
        let block = block_len(fw.si.len());
        let mut s_bar: Vec<[f64; 6]> = vec![[0.0; 6]; beam.len()];
        // One partial F̄ (and h̄) per block of particles, added in block order below.
        let partials: Vec<([Vec<f64>; 3], [f64; 3])> = fw
            .si
            .par_chunks(block)
            .zip(bar.par_chunks(block))
            .zip(s_bar.par_chunks_mut(block))
            .map(|((si, bar), s_bar)| {
                let mut field_bar = [vec![0.0; size], vec![0.0; size], vec![0.0; size]];
                let mut half_bar = [0.0; 3];
                for ((s, b), sb_out) in si.iter().zip(bar).zip(s_bar.iter_mut()) {
                    let pos = [s[0], s[2], s[4]];
                    let j = from_si_jacobian(&fw.kicked(s), rel, fw.mass_kg);
                    let mut sb: [f64; 6] =
                        std::array::from_fn(|c| (0..7).map(|r| j[r][c] * b[r]).sum());
                    let f_bar = [sb[1] * fw.dt, sb[3] * fw.dt, sb[5] * fw.dt];
                    // Interpolation's transpose, and its weights' motion.
                    let u_bar =
                        interpolate_vjp(&fw.field, &mut field_bar, n, half, cell, pos, f_bar);
                    add_u_bar(pos, u_bar, half, n, &mut sb, &mut half_bar);
                    *sb_out = sb;
                }
                (field_bar, half_bar)
            })
            .collect();
        let mut half_bar = [0.0; 3];
        let mut field_parts: [Vec<Vec<f64>>; 3] = [Vec::new(), Vec::new(), Vec::new()];
        for (part, h) in partials {
            for a in 0..3 {
                half_bar[a] += h[a];
            }
            for (parts, grid) in field_parts.iter_mut().zip(part) {
                parts.push(grid);
            }
        }
        let field_bar = field_parts.map(|parts| sum_in_order(parts, size));
        // The stencil: F_a = −γ⁻² (φ₊ − φ₋)/(2 cell_a) inside.
        let mut cell_bar = [0.0; 3];
        for a in 0..3 {
            cell_bar[a] -= field_bar[a]
                .iter()
                .zip(&fw.field[a])
                .map(|(b, f)| b * f)
                .sum::<f64>()
                / cell[a];
        }
        let phi_bar = gradient_vjp(&field_bar, n, cell, rel.igamma2);
        // The convolution: ρ̄ = G ⊛ φ̄; Ḡ by the correlation of φ̄ and ρ.
        let rho_bar = convolve(&fw.gv, &phi_bar, n);
        let gv_bar = correlate(&phi_bar, &fw.rho, n);
        let d = igf_cell(cell, rel.gamma);
        for (a, dg) in igf_partials(n, d).iter().enumerate() {
            let g: f64 = gv_bar.iter().zip(dg).map(|(x, y)| x * y).sum();
            cell_bar[a] += if a == 2 { g * rel.gamma } else { g };
        }
        // The deposit: ρ = Σ q W / V.
        let inv_volume = 1.0 / (cell[0] * cell[1] * cell[2]);
        let rr: f64 = rho_bar.iter().zip(&fw.rho).map(|(x, y)| x * y).sum();
        for a in 0..3 {
            half_bar[a] -= rr / half[a];
        }
        let half_parts: Vec<[f64; 3]> = fw
            .si
            .par_chunks(block)
            .zip(s_bar.par_chunks_mut(block))
            .zip(fw.weights.par_chunks(block))
            .map(|((si, s_bar), weights)| {
                let mut half_bar = [0.0; 3];
                for ((s, sb), &q) in si.iter().zip(s_bar.iter_mut()).zip(weights) {
                    let pos = [s[0], s[2], s[4]];
                    let Some((base, frac)) = deposit_cell(pos, n, half) else {
                        continue;
                    };
                    let mut u_bar = [0.0; 3];
                    for_corners(base, frac, n, |at, _, dw| {
                        for a in 0..3 {
                            u_bar[a] += q * inv_volume * rho_bar[at] * dw[a];
                        }
                    });
                    add_u_bar(pos, u_bar, half, n, sb, &mut half_bar);
                }
                half_bar
            })
            .collect();
        for h in half_parts {
            for a in 0..3 {
                half_bar[a] += h[a];
            }
        }
        for a in 0..3 {
            half_bar[a] += 2.0 * cell_bar[a] / n[a] as f64;
        }
        // h = extent σ, σ = √cov.
        let mut cov_bar = Map7::zeros();
        for (a, i) in [0, 2, 4].into_iter().enumerate() {
            cov_bar[(i, i)] = half_bar[a] * self.grid_extent_sigmas[a] / (2.0 * sigma[a]);
        }
        beam.particles
            .par_iter()
            .zip(s_bar.par_iter())
            .zip(bar.par_iter_mut())
            .for_each(|((p, sb), b)| {
                let j = to_si_jacobian(p, rel, fw.mass_kg);
                *b = std::array::from_fn(|c| (0..6).map(|r| j[r][c] * sb[r]).sum());
            });
        moments_vjp_at(
            &beam.particles,
            &beam.survival,
            &fw.mu,
            &Vec7::zeros(),
            &cov_bar,
            bar,
        );
        Ok(())
    }
}

fn check_len(beam: &ParticleBeam, len: usize) -> Result<()> {
    if len != beam.len() {
        return Err(Error::InvalidArgument(format!(
            "space charge: {len} tangent rows for {} particles",
            beam.len()
        )));
    }
    Ok(())
}

/// u̇ of a particle's grid coordinate u = n (p + h)/(2h) (− ½ for the deposit), p and h moving.
fn u_dot(
    pos: [f64; 3],
    pos_dot: [f64; 3],
    half: [f64; 3],
    half_dot: [f64; 3],
    n: [usize; 3],
) -> [f64; 3] {
    std::array::from_fn(|a| {
        let m = n[a] as f64;
        m / (2.0 * half[a]) * pos_dot[a] - m * pos[a] / (2.0 * half[a] * half[a]) * half_dot[a]
    })
}

/// The transpose of [`u_dot`]: ū to the positions' cotangents (in `sb`) and to h̄.
fn add_u_bar(
    pos: [f64; 3],
    u_bar: [f64; 3],
    half: [f64; 3],
    n: [usize; 3],
    sb: &mut [f64; 6],
    half_bar: &mut [f64; 3],
) {
    for a in 0..3 {
        let m = n[a] as f64;
        sb[2 * a] += m / (2.0 * half[a]) * u_bar[a];
        half_bar[a] -= m * pos[a] / (2.0 * half[a] * half[a]) * u_bar[a];
    }
}

/// The deposit's cell of a particle (`None` outside ±half): base corner and fractions.
fn deposit_cell(pos: [f64; 3], n: [usize; 3], half: [f64; 3]) -> Option<([i64; 3], [f64; 3])> {
    if (0..3).any(|a| !(pos[a] >= -half[a] && pos[a] <= half[a])) {
        return None;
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
    Some((base, frac))
}

/// Visits the in-grid corners of a cell: (flat index, weight Π wₐ, ∂weight/∂uₐ).
fn for_corners(
    base: [i64; 3],
    frac: [f64; 3],
    n: [usize; 3],
    mut visit: impl FnMut(usize, f64, [f64; 3]),
) {
    for corner in 0..8 {
        let off = [(corner >> 2) & 1, (corner >> 1) & 1, corner & 1];
        let mut idx = [0usize; 3];
        let mut w1 = [0.0; 3];
        let mut dw1 = [0.0; 3];
        let mut inside = true;
        for a in 0..3 {
            let i = base[a] + off[a] as i64;
            if i < 0 || i >= n[a] as i64 {
                inside = false;
                break;
            }
            idx[a] = i as usize;
            if off[a] == 0 {
                w1[a] = 1.0 - frac[a];
                dw1[a] = -1.0;
            } else {
                w1[a] = frac[a];
                dw1[a] = 1.0;
            }
        }
        if inside {
            let dw = [
                dw1[0] * w1[1] * w1[2],
                w1[0] * dw1[1] * w1[2],
                w1[0] * w1[1] * dw1[2],
            ];
            visit(flat(n, idx[0], idx[1], idx[2]), w1[0] * w1[1] * w1[2], dw);
        }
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
    let size = n[0] * n[1] * n[2];
    let block = block_len(si.len());
    let partials: Vec<Vec<f64>> = si
        .par_chunks(block)
        .zip(weights.par_chunks(block))
        .map(|(si, weights)| {
            let mut grid = vec![0.0; size];
            deposit_block(si, weights, n, half, &mut grid);
            grid
        })
        .collect();
    let mut grid = sum_in_order(partials, size);
    let inv_volume = 1.0 / (cell[0] * cell[1] * cell[2]);
    grid.par_iter_mut().for_each(|v| *v *= inv_volume);
    grid
}

/// Particles per block of the scatters: a function of the particle count only (so the rounding
/// is the same for any thread count), at most [`MAX_BLOCKS`] blocks (each holds a partial grid)
/// and at least [`super::CHUNK`] particles per block.
fn block_len(particles: usize) -> usize {
    particles.div_ceil(MAX_BLOCKS).max(super::CHUNK)
}

/// Partial grids per scatter, at most: 16 × 32³ doubles is 4 MiB.
const MAX_BLOCKS: usize = 16;

/// Σ of the partial grids, in their order (each grid point's sum is a fixed sequence).
fn sum_in_order(partials: Vec<Vec<f64>>, size: usize) -> Vec<f64> {
    let mut partials = partials.into_iter();
    let Some(mut total) = partials.next() else {
        return vec![0.0; size];
    };
    let rest: Vec<Vec<f64>> = partials.collect();
    total
        .par_chunks_mut(4096)
        .enumerate()
        .for_each(|(c, chunk)| {
            for part in &rest {
                for (t, v) in chunk.iter_mut().zip(&part[c * 4096..]) {
                    *t += v;
                }
            }
        });
    total
}

/// The cloud-in-cell charges (not yet divided by the cell volume) of a block of particles.
fn deposit_block(
    si: &[[f64; 6]],
    weights: &[f64],
    n: [usize; 3],
    half: [f64; 3],
    grid: &mut [f64],
) {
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

/// ∂F/∂x of [`integrated_potential`] (F is symmetric in its three arguments, so ∂F/∂y and ∂F/∂t
/// are this with the arguments swapped): the double antiderivative of 1/r in y and t.
fn integrated_potential_dx(x: f64, y: f64, t: f64) -> f64 {
    let r = (x * x + y * y + t * t).sqrt();
    t * (y / (x * x + t * t).sqrt()).asinh() + y * (t / (x * x + y * y).sqrt()).asinh()
        - x * (y * t / (x * r)).atan()
}

const CORNERS: [[f64; 3]; 8] = [
    [1.0, 1.0, 1.0],
    [-1.0, 1.0, 1.0],
    [1.0, -1.0, 1.0],
    [1.0, 1.0, -1.0],
    [1.0, -1.0, -1.0],
    [-1.0, 1.0, -1.0],
    [-1.0, -1.0, 1.0],
    [-1.0, -1.0, -1.0],
];

/// The IGF's cell (dx, dy, γ dz) (Cheetah stretches the longitudinal cell by γ).
fn igf_cell(cell: [f64; 3], gamma: f64) -> [f64; 3] {
    [cell[0], cell[1], cell[2] * gamma]
}

/// The IGF on the n grid for the cell `d`: Σ over the 8 corners ±F(i dx ± dx/2, …); with
/// `tangent = Some(ḋ)` instead its derivative Σₐ ∂G/∂dₐ ḋₐ (each corner's argument is
/// dₐ (iₐ ± ½), so ∂/∂dₐ brings ∂F/∂aₐ × (iₐ ± ½)). Planes of constant i run in parallel; every
/// value is summed exactly as serially.
fn igf_values(n: [usize; 3], d: [f64; 3], tangent: Option<[f64; 3]>) -> Vec<f64> {
    let mut values = vec![0.0; n[0] * n[1] * n[2]];
    values
        .par_chunks_mut(n[1] * n[2])
        .enumerate()
        .for_each(|(i, plane)| {
            for j in 0..n[1] {
                for k in 0..n[2] {
                    plane[j * n[2] + k] = igf_corners(i, j, k, d, |x, y, t, m| match tangent {
                        None => integrated_potential(x, y, t),
                        Some(dd) => {
                            integrated_potential_dx(x, y, t) * m[0] * dd[0]
                                + integrated_potential_dx(y, x, t) * m[1] * dd[1]
                                + integrated_potential_dx(t, y, x) * m[2] * dd[2]
                        }
                    });
                }
            }
        });
    values
}

/// ∂G/∂dₐ for a = 0, 1, 2 in one pass (what [`igf_values`] gives for ḋ = eₐ, bit for bit: the
/// other two terms it adds are exact zeros), for the reverse sweep's three cell cotangents.
fn igf_partials(n: [usize; 3], d: [f64; 3]) -> [Vec<f64>; 3] {
    let size = n[0] * n[1] * n[2];
    let mut out = [vec![0.0; size], vec![0.0; size], vec![0.0; size]];
    let [g0, g1, g2] = &mut out;
    g0.par_chunks_mut(n[1] * n[2])
        .zip(g1.par_chunks_mut(n[1] * n[2]))
        .zip(g2.par_chunks_mut(n[1] * n[2]))
        .enumerate()
        .for_each(|(i, ((p0, p1), p2))| {
            for j in 0..n[1] {
                for k in 0..n[2] {
                    let mut v = [0.0; 3];
                    for sg in CORNERS {
                        let sign = sg[0] * sg[1] * sg[2];
                        let (x, y, t, m) = corner_point(i, j, k, d, sg);
                        v[0] += sign * (integrated_potential_dx(x, y, t) * m[0]);
                        v[1] += sign * (integrated_potential_dx(y, x, t) * m[1]);
                        v[2] += sign * (integrated_potential_dx(t, y, x) * m[2]);
                    }
                    p0[j * n[2] + k] = v[0];
                    p1[j * n[2] + k] = v[1];
                    p2[j * n[2] + k] = v[2];
                }
            }
        });
    out
}

/// A corner of cell (i, j, k): its point (x, y, t) and the multipliers iₐ ± ½.
fn corner_point(
    i: usize,
    j: usize,
    k: usize,
    d: [f64; 3],
    sg: [f64; 3],
) -> (f64, f64, f64, [f64; 3]) {
    let idx = [i as f64, j as f64, k as f64];
    let m: [f64; 3] = std::array::from_fn(|a| idx[a] + 0.5 * sg[a]);
    (
        idx[0] * d[0] + sg[0] * (0.5 * d[0]),
        idx[1] * d[1] + sg[1] * (0.5 * d[1]),
        idx[2] * d[2] + sg[2] * (0.5 * d[2]),
        m,
    )
}

/// Σ over the eight corners of cell (i, j, k), in Cheetah's order (the forward sum is
/// bit-stable), of sign × `f`(x, y, t, multipliers).
fn igf_corners(
    i: usize,
    j: usize,
    k: usize,
    d: [f64; 3],
    f: impl Fn(f64, f64, f64, [f64; 3]) -> f64,
) -> f64 {
    let mut v = 0.0;
    for sg in CORNERS {
        let sign = sg[0] * sg[1] * sg[2];
        let (x, y, t, m) = corner_point(i, j, k, d, sg);
        v += sign * f(x, y, t, m);
    }
    v
}

/// The potential of `rho` (n grid) by the kernel `values` (n grid, mirrored as Cheetah into the
/// (2n)³ padded grid: index n of each axis left 0, 1..n mirrored into n+1..2n), times 1/(4πε₀):
/// φᵢ = (1/4πε₀) Σⱼ values[|i − j|] ρⱼ (componentwise |·|). The operator is symmetric, so it is
/// its own adjoint.
fn convolve(values: &[f64], rho: &[f64], n: [usize; 3]) -> Vec<f64> {
    let m = [2 * n[0], 2 * n[1], 2 * n[2]];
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
    fft3(&mut g, m, false);
    fft3(&mut r, m, false);
    for (a, b) in r.iter_mut().zip(&g) {
        *a *= b;
    }
    fft3(&mut r, m, true);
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

/// The kernel's cotangent of [`convolve`]: values̄[a, b, c] = (1/4πε₀) Σ_{|i − j| = (a, b, c)}
/// φ̄ᵢ ρⱼ, by the correlation cᵟ = Σᵢ φ̄ᵢ ρ_{i−δ} (one padded FFT product with the conjugate),
/// summed over the distinct sign patterns of δ.
fn correlate(phi_bar: &[f64], rho: &[f64], n: [usize; 3]) -> Vec<f64> {
    let m = [2 * n[0], 2 * n[1], 2 * n[2]];
    let mut p = vec![Complex64::new(0.0, 0.0); m[0] * m[1] * m[2]];
    let mut r = vec![Complex64::new(0.0, 0.0); m[0] * m[1] * m[2]];
    for i in 0..n[0] {
        for j in 0..n[1] {
            for k in 0..n[2] {
                p[flat(m, i, j, k)].re = phi_bar[flat(n, i, j, k)];
                r[flat(m, i, j, k)].re = rho[flat(n, i, j, k)];
            }
        }
    }
    fft3(&mut p, m, false);
    fft3(&mut r, m, false);
    for (a, b) in p.iter_mut().zip(&r) {
        *a *= b.conj();
    }
    fft3(&mut p, m, true);
    let scale = 1.0 / (4.0 * std::f64::consts::PI * EPSILON_0) / (m[0] * m[1] * m[2]) as f64;
    let mut out = vec![0.0; n[0] * n[1] * n[2]];
    out.par_chunks_mut(n[1] * n[2])
        .enumerate()
        .for_each(|(a, plane)| {
            for b in 0..n[1] {
                for c in 0..n[2] {
                    let mut v = 0.0;
                    for sa in signs(a, m[0]) {
                        for sb in signs(b, m[1]) {
                            for sc in signs(c, m[2]) {
                                v += p[flat(m, sa, sb, sc)].re;
                            }
                        }
                    }
                    plane[b * n[2] + c] = v * scale;
                }
            }
        });
    out
}

/// The padded indices of ±a (one when a = 0).
fn signs(a: usize, m: usize) -> impl Iterator<Item = usize> {
    [a, m - a].into_iter().take(if a == 0 { 1 } else { 2 })
}

/// In-place 3-D FFT (unnormalised), one axis at a time, each pass over lines in parallel. The
/// last axis is contiguous: rustfft transforms a whole block of lines per call. The other two
/// are transposed into contiguous lines first (within a plane for the middle axis, across the
/// array for the first), transformed, and transposed back. Each line is transformed by the same
/// rustfft plan as a line-by-line loop would use, so the result is the same to the bit.
fn fft3(data: &mut [Complex64], m: [usize; 3], inverse: bool) {
    let plans: [Arc<dyn Fft<f64>>; 3] = std::array::from_fn(|axis| {
        PLANNER.with(|p| {
            let mut planner = p.borrow_mut();
            if inverse {
                planner.plan_fft_inverse(m[axis])
            } else {
                planner.plan_fft_forward(m[axis])
            }
        })
    });
    let zero = Complex64::new(0.0, 0.0);
    let plane = m[1] * m[2];
    // Last axis: every run of m[2] values is a line.
    let fft = &plans[2];
    data.par_chunks_mut(plane).for_each_init(
        || vec![zero; fft.get_inplace_scratch_len()],
        |scratch, lines| fft.process_with_scratch(lines, scratch),
    );
    // Middle axis: within each plane, the m[2] columns of length m[1].
    let fft = &plans[1];
    data.par_chunks_mut(plane).for_each_init(
        || (vec![zero; plane], vec![zero; fft.get_inplace_scratch_len()]),
        |(lines, scratch), values| {
            for j in 0..m[1] {
                for k in 0..m[2] {
                    lines[k * m[1] + j] = values[j * m[2] + k];
                }
            }
            fft.process_with_scratch(lines, scratch);
            for j in 0..m[1] {
                for k in 0..m[2] {
                    values[j * m[2] + k] = lines[k * m[1] + j];
                }
            }
        },
    );
    // First axis: the m[1]·m[2] columns of length m[0], gathered into contiguous lines.
    let fft = &plans[0];
    let mut lines = vec![zero; data.len()];
    const LINES_PER_TASK: usize = 64;
    let source: &[Complex64] = data;
    lines
        .par_chunks_mut(m[0] * LINES_PER_TASK)
        .enumerate()
        .for_each_init(
            || vec![zero; fft.get_inplace_scratch_len()],
            |scratch, (b, block)| {
                for (c, line) in block.chunks_mut(m[0]).enumerate() {
                    let column = b * LINES_PER_TASK + c;
                    for (i, v) in line.iter_mut().enumerate() {
                        *v = source[i * plane + column];
                    }
                }
                fft.process_with_scratch(block, scratch);
            },
        );
    data.par_chunks_mut(plane).enumerate().for_each(|(i, row)| {
        for (column, v) in row.iter_mut().enumerate() {
            *v = lines[column * m[0] + i];
        }
    });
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

/// The transpose of [`gradient`]'s stencil: φ̄ from F̄.
fn gradient_vjp(
    field_bar: &[Vec<f64>; 3],
    n: [usize; 3],
    cell: [f64; 3],
    igamma2: f64,
) -> Vec<f64> {
    let mut phi_bar = vec![0.0; field_bar[0].len()];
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
                    let c = -igamma2 * (0.5 * (1.0 / cell[a])) * field_bar[a][at];
                    phi_bar[flat(n, hi[0], hi[1], hi[2])] += c;
                    phi_bar[flat(n, lo[0], lo[1], lo[2])] -= c;
                }
            }
        }
    }
    phi_bar
}

/// The interpolation's node cell of a particle: base corner and fractions of u = (p + h)/cell.
fn node_cell(pos: [f64; 3], half: [f64; 3], cell: [f64; 3]) -> ([i64; 3], [f64; 3]) {
    let u: [f64; 3] = std::array::from_fn(|a| (pos[a] + half[a]) / cell[a]);
    let base: [i64; 3] = std::array::from_fn(|a| u[a].floor() as i64);
    (base, std::array::from_fn(|a| u[a] - base[a] as f64))
}

/// ∂fₖ/∂uₐ of [`interpolate`] (the weights' motion with the field fixed).
fn interpolate_du(
    field: &[Vec<f64>; 3],
    n: [usize; 3],
    half: [f64; 3],
    cell: [f64; 3],
    pos: [f64; 3],
) -> [[f64; 3]; 3] {
    let (base, frac) = node_cell(pos, half, cell);
    let mut out = [[0.0; 3]; 3];
    for_corners(base, frac, n, |at, _, dw| {
        for k in 0..3 {
            for a in 0..3 {
                out[k][a] += E_CHARGE * dw[a] * field[k][at];
            }
        }
    });
    out
}

/// The transpose of [`interpolate`] at a particle: F̄ += e W f̄ on the corners (a deposit of the
/// cotangent); returns ū, the cotangent of the particle's node coordinates.
fn interpolate_vjp(
    field: &[Vec<f64>; 3],
    field_bar: &mut [Vec<f64>; 3],
    n: [usize; 3],
    half: [f64; 3],
    cell: [f64; 3],
    pos: [f64; 3],
    f_bar: [f64; 3],
) -> [f64; 3] {
    let (base, frac) = node_cell(pos, half, cell);
    let mut u_bar = [0.0; 3];
    for_corners(base, frac, n, |at, w, dw| {
        let mut dot = 0.0;
        for k in 0..3 {
            field_bar[k][at] += E_CHARGE * w * f_bar[k];
            dot += field[k][at] * f_bar[k];
        }
        for a in 0..3 {
            u_bar[a] += E_CHARGE * dw[a] * dot;
        }
    });
    u_bar
}

/// ∂[`to_si`]/∂p (6 × 7).
fn to_si_jacobian(p: &[f64; 7], rel: &Relativistic, mass_kg: f64) -> [[f64; 7]; 6] {
    let p0 = rel.gamma * rel.beta * mass_kg * C_LIGHT;
    let gamma = rel.gamma * (1.0 + p[5] * rel.beta);
    let beta = (1.0 - 1.0 / (gamma * gamma)).sqrt();
    let momentum = gamma * mass_kg * beta * C_LIGHT;
    let px = p[1] * p0;
    let py = p[3] * p0;
    let pz = (momentum * momentum - px * px - py * py).sqrt();
    let mut j = [[0.0; 7]; 6];
    j[0][0] = 1.0;
    j[1][1] = p0;
    j[2][2] = 1.0;
    j[3][3] = p0;
    j[4][4] = -rel.beta;
    j[5][1] = -px * p0 / pz;
    j[5][3] = -py * p0 / pz;
    // dP/dγ = m c/β, dγ/dδ = γ₀ β₀.
    j[5][5] = momentum / pz * (mass_kg * C_LIGHT / beta) * rel.gamma * rel.beta;
    j
}

/// ∂[`from_si`]/∂s (7 × 6).
fn from_si_jacobian(s: &[f64; 6], rel: &Relativistic, mass_kg: f64) -> [[f64; 6]; 7] {
    let p0 = rel.gamma * rel.beta * mass_kg * C_LIGHT;
    let p = (s[1] * s[1] + s[3] * s[3] + s[5] * s[5]).sqrt();
    let mc = mass_kg * C_LIGHT;
    let ratio = p / mc;
    let gamma = (1.0 + ratio * ratio).sqrt();
    let mut j = [[0.0; 6]; 7];
    j[0][0] = 1.0;
    j[1][1] = 1.0 / p0;
    j[2][2] = 1.0;
    j[3][3] = 1.0 / p0;
    j[4][4] = -1.0 / rel.beta;
    // dγ/dsₖ = sₖ/(γ m² c²).
    for k in [1, 3, 5] {
        j[5][k] = s[k] / (gamma * mc * mc) / (rel.beta * rel.gamma);
    }
    j
}
