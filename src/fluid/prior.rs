//! A smooth arrival prior for the swimmer's flow: the square root S of a covariance whose velocity
//! errors are correlated over a few cells, for the moving-horizon estimator
//! ([`crate::core::prior`]).
//!
//! A diagonal P lets a few probes correct only thin streaks of cells (their adjoint footprints:
//! advected, hardly diffused at Re = 1000), so a smooth wake error the probes do see stays almost
//! where it was. Here S w = σ · c · Kᵏ w per velocity component, K the periodic binomial filter
//! (¼, ½, ¼) along x then along y, applied k times: a separable, nearly Gaussian correlation of
//! standard deviation h √(k/2). c = 1 / ‖Kᵏ δ‖ makes the prior standard deviation of every cell
//! exactly σ. The accumulated pressure P gets the same correlation with its own σ_P (it feeds the
//! next predictor, u* = u − ∇P + …, and through u* at the markers the body's forcing), or a zero
//! block with σ_P = 0; the pose (t, x_c, y_c, ψ_end) gets zero rows: it is known and stays at the
//! prior. K is a symmetric circulant, so Sᵀ applies the same filter to the blocks of z̄.

use crate::core::prior::PriorSquareRoot;
use crate::error::{Error, Result};

/// S for the swimmer state [u_x (N) | u_y (N) | P (N) | pose], N = nx · ny cells indexed
/// i · ny + j (i along x), over w = [w_x (N) | w_y (N) | w_P (N), where σ_P > 0].
#[derive(Debug, Clone, PartialEq)]
pub struct SmoothVelocityPrior {
    nx: usize,
    ny: usize,
    passes: usize,
    /// c σ per block (u_x, u_y, and P where σ_P > 0).
    scales: Vec<f64>,
    state_len: usize,
}

impl SmoothVelocityPrior {
    /// A prior of standard deviation `sigma` (m/s) per velocity cell and `sigma_pressure` (m²/s)
    /// per pressure cell (0: P held at the prior), correlated over `passes` binomial passes per
    /// direction, for a state of `state_len` entries (≥ 3 N).
    pub fn new(
        nx: usize,
        ny: usize,
        sigma: f64,
        sigma_pressure: f64,
        passes: usize,
        state_len: usize,
    ) -> Result<SmoothVelocityPrior> {
        if nx < 3 || ny < 3 || state_len < 3 * nx * ny {
            return Err(Error::InvalidArgument(format!(
                "smooth velocity prior: a {nx}×{ny} grid (≥ 3×3) and a state of ≥ 3·cells entries, \
                 got {state_len}"
            )));
        }
        if !(sigma.is_finite()
            && sigma > 0.0
            && sigma_pressure.is_finite()
            && sigma_pressure >= 0.0)
        {
            return Err(Error::InvalidArgument(format!(
                "smooth velocity prior: sigma must be finite and > 0, sigma_pressure finite and ≥ 0, \
                 got {sigma}, {sigma_pressure}"
            )));
        }
        let mut prior = SmoothVelocityPrior {
            nx,
            ny,
            passes,
            scales: Vec::new(),
            state_len,
        };
        // The column norm of Kᵏ: every column is a shifted copy of this one (circulant).
        let mut delta = vec![0.0; nx * ny];
        delta[0] = 1.0;
        prior.smooth(&mut delta);
        let norm = delta.iter().map(|v| v * v).sum::<f64>().sqrt();
        prior.scales = vec![sigma / norm, sigma / norm];
        if sigma_pressure > 0.0 {
            prior.scales.push(sigma_pressure / norm);
        }
        Ok(prior)
    }

    /// The correlation's standard deviation in cells, √(k/2).
    pub fn correlation_cells(&self) -> f64 {
        (self.passes as f64 / 2.0).sqrt()
    }

    /// field ← Kᵏ field (periodic).
    fn smooth(&self, field: &mut [f64]) {
        let (nx, ny) = (self.nx, self.ny);
        let mut tmp = vec![0.0; field.len()];
        for _ in 0..self.passes {
            for i in 0..nx {
                let (im, ip) = ((i + nx - 1) % nx, (i + 1) % nx);
                for j in 0..ny {
                    tmp[i * ny + j] =
                        0.25 * (field[im * ny + j] + field[ip * ny + j]) + 0.5 * field[i * ny + j];
                }
            }
            for i in 0..nx {
                let row = &tmp[i * ny..(i + 1) * ny];
                for j in 0..ny {
                    let (jm, jp) = ((j + ny - 1) % ny, (j + 1) % ny);
                    field[i * ny + j] = 0.25 * (row[jm] + row[jp]) + 0.5 * row[j];
                }
            }
        }
    }

    /// out = c σ Kᵏ input on each block (the first N, 2N or 3N entries of both).
    fn filter_blocks(&self, input: &[f64], out: &mut [f64]) {
        let cells = self.nx * self.ny;
        for (c, scale) in self.scales.iter().enumerate() {
            let part = &mut out[c * cells..(c + 1) * cells];
            part.copy_from_slice(&input[c * cells..(c + 1) * cells]);
            self.smooth(part);
            for v in part.iter_mut() {
                *v *= scale;
            }
        }
    }
}

impl PriorSquareRoot for SmoothVelocityPrior {
    fn whitened_len(&self) -> usize {
        self.scales.len() * self.nx * self.ny
    }

    fn apply(&self, w: &[f64], dz: &mut [f64]) {
        debug_assert_eq!(dz.len(), self.state_len);
        dz.fill(0.0);
        self.filter_blocks(w, dz);
    }

    fn apply_transpose(&self, z_bar: &[f64], w_bar: &mut [f64]) {
        debug_assert_eq!(z_bar.len(), self.state_len);
        self.filter_blocks(z_bar, w_bar);
    }
}
