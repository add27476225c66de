//! A record's outputs as a fixed function of the incoming beam: while the element keys of a call
//! (its inputs u and any element parameters) stay the same, every map of the lattice is fixed, and
//! at a read-out point the moments are those of the incoming beam through one cumulative affine
//! map (M, c) of the plane:
//!
//!     cov' = M C Mᵀ,  mu' = M mu + c        so   cov'_ij = m_iᵀ C m_j,  mu'_i = m_i · mu + c_i
//!
//! with m_i row i of M. An estimator that moves only the beam keys θ re-evaluates its records with
//! this linear function (tens of flops per output) instead of the stage-by-stage propagation. The
//! derivatives with respect to the element keys are kept the same way: for key k, the tangent
//! (Ṁ, ċ) of the cumulative map gives
//!
//!     d cov'_ij/dk = ṁ_i · C m_j + ṁ_j · C m_i,   d mu'_i/dk = ṁ_i · mu + ċ_i
//!
//! and the reverse rule with respect to the beam is the transpose, C̄ += q̄ (m_i m_jᵀ + m_j m_iᵀ)/2,
//! mū += q̄ m_i. The results equal the propagation's to rounding (the products are associated
//! differently); `tests/beam_records.rs` holds the two to 1e-13 relative on random lattices.

use std::ops::Range;

use nalgebra::{SMatrix, SVector};

use super::engine::{Affine, Moments, Plane, Readout, Stage};
use super::lattice::Quantity;
use crate::error::{Error, Result};

/// One output's rows of the cumulative map (m_i, m_j; m_j = m_i for a size, unused for a centroid).
#[derive(Debug, Clone)]
struct Line<const N: usize> {
    output: usize,
    quantity: Quantity,
    m_i: SVector<f64, N>,
    m_j: SVector<f64, N>,
    c_i: f64,
    /// Its key sensitivities in [`Lines::sensitivities`].
    sensitivities: Range<usize>,
}

/// d(m_i, m_j, c_i)/d(key) for one element key upstream of the read-out point.
#[derive(Debug, Clone)]
struct Sensitivity<const N: usize> {
    /// The key's index among the plant's element keys.
    pair: usize,
    dm_i: SVector<f64, N>,
    dm_j: SVector<f64, N>,
    dc_i: f64,
}

/// The outputs of one plane.
#[derive(Debug, Clone, Default)]
pub(super) struct Lines<const N: usize> {
    lines: Vec<Line<N>>,
    sensitivities: Vec<Sensitivity<N>>,
}

/// Every output of one record, per plane.
#[derive(Debug, Clone, Default)]
pub(super) struct Record<const NA: usize, const NB: usize> {
    pub(super) a: Lines<NA>,
    pub(super) b: Lines<NB>,
}

impl<const N: usize> Lines<N> {
    /// Rebuilds the lines of plane `plane_id` from `plane`'s maps at `frame`. `slot_pairs[s]` are
    /// the element-key indices of variable slot s, and `derivatives[k]` is key k's map derivative
    /// on this plane.
    #[allow(clippy::too_many_arguments)]
    pub(super) fn build(
        &mut self,
        plane: &Plane<N>,
        plane_id: usize,
        frame: usize,
        stages: &[Stage],
        readouts: &[Readout],
        reads_at: &[Vec<usize>],
        slot_pairs: &[Range<usize>],
        derivatives: &[Affine<N>],
    ) {
        self.lines.clear();
        self.sensitivities.clear();
        let pairs = derivatives.len();
        let mut m = SMatrix::<f64, N, N>::identity();
        let mut c = SVector::<f64, N>::zeros();
        // The tangent of (M, c) along each key; `touched` once the key's element is upstream.
        let mut dm = vec![SMatrix::<f64, N, N>::zeros(); pairs];
        let mut dc = vec![SVector::<f64, N>::zeros(); pairs];
        let mut touched = vec![false; pairs];
        for (s, reads) in reads_at.iter().enumerate() {
            for &o in reads {
                let r = readouts[o];
                if r.plane != plane_id {
                    continue;
                }
                let (i, j) = match r.quantity {
                    Quantity::Sigma(i) | Quantity::Mu(i) => (i, i),
                    Quantity::Cov(i, j) => (i, j),
                };
                let start = self.sensitivities.len();
                for k in (0..pairs).filter(|&k| touched[k]) {
                    self.sensitivities.push(Sensitivity {
                        pair: k,
                        dm_i: dm[k].row(i).transpose(),
                        dm_j: dm[k].row(j).transpose(),
                        dc_i: dc[k][i],
                    });
                }
                self.lines.push(Line {
                    output: o,
                    quantity: r.quantity,
                    m_i: m.row(i).transpose(),
                    m_j: m.row(j).transpose(),
                    c_i: c[i],
                    sensitivities: start..self.sensitivities.len(),
                });
            }
            let Some(&stage) = stages.get(s) else {
                break;
            };
            let map = plane.map(frame, stage);
            // (M, c) ← (A M, A c + b); its tangent by the product rule, the stage's own
            // derivative entering where the stage is the key's element.
            for k in (0..pairs).filter(|&k| touched[k]) {
                dm[k] = map.a * dm[k];
                dc[k] = map.a * dc[k];
            }
            if let Stage::Variable(slot) = stage {
                for k in slot_pairs[slot].clone() {
                    let d = &derivatives[k];
                    dm[k] += d.a * m;
                    dc[k] += d.a * c + d.b;
                    touched[k] = true;
                }
            }
            m = map.a * m;
            c = map.a * c + map.b;
        }
    }

    /// The outputs of this plane for the incoming beam `beam`.
    pub(super) fn outputs(&self, beam: &Moments<N>, y: &mut [f64]) {
        for line in &self.lines {
            y[line.output] = match line.quantity {
                Quantity::Sigma(_) => line.m_i.dot(&(beam.cov * line.m_i)).sqrt(),
                Quantity::Cov(..) => line.m_i.dot(&(beam.cov * line.m_j)),
                Quantity::Mu(_) => line.m_i.dot(&beam.mu) + line.c_i,
            };
        }
    }

    /// Reverse rule of [`Lines::outputs`]: adds the bars of the element keys marked in `wanted`
    /// into `pair_bars` (the others are left alone: an estimator moving only beam keys skips
    /// the sensitivities, most of the work) and the beam's into `beam_bar`.
    pub(super) fn vjp(
        &self,
        beam: &Moments<N>,
        y_bar: &[f64],
        wanted: &[bool],
        pair_bars: &mut [f64],
        beam_bar: &mut Moments<N>,
    ) -> Result<()> {
        let keys_wanted = wanted.iter().any(|&w| w);
        for line in &self.lines {
            let g = y_bar[line.output];
            if g == 0.0 {
                continue;
            }
            let sensitivities = if keys_wanted {
                &self.sensitivities[line.sensitivities.clone()]
            } else {
                &[]
            };
            let sensitivities = sensitivities.iter().filter(|s| wanted[s.pair]);
            match line.quantity {
                Quantity::Sigma(_) => {
                    let c_m = beam.cov * line.m_i;
                    let sigma = line.m_i.dot(&c_m).sqrt();
                    if sigma.is_nan() || sigma <= 0.0 {
                        return Err(Error::Numerical(format!(
                            "beamline: measurement {} is a beam size of {sigma}: its derivative is infinite",
                            line.output
                        )));
                    }
                    // dσ = dq / (2σ), q = m_iᵀ C m_i.
                    let q_bar = 0.5 * g / sigma;
                    beam_bar.cov += (line.m_i * q_bar) * line.m_i.transpose();
                    for s in sensitivities {
                        pair_bars[s.pair] += 2.0 * q_bar * s.dm_i.dot(&c_m);
                    }
                }
                Quantity::Cov(..) => {
                    let c_mi = beam.cov * line.m_i;
                    let c_mj = beam.cov * line.m_j;
                    let half = (line.m_i * (0.5 * g)) * line.m_j.transpose();
                    beam_bar.cov += half + half.transpose();
                    for s in sensitivities {
                        pair_bars[s.pair] += g * (s.dm_i.dot(&c_mj) + s.dm_j.dot(&c_mi));
                    }
                }
                Quantity::Mu(_) => {
                    beam_bar.mu += line.m_i * g;
                    for s in sensitivities {
                        pair_bars[s.pair] += g * (s.dm_i.dot(&beam.mu) + s.dc_i);
                    }
                }
            }
        }
        Ok(())
    }
}

impl<const N: usize> Lines<N> {
    /// Each output's (measurement index, quantity, m_i, m_j, c_i), for the record batch.
    pub(super) fn each_output(
        &self,
    ) -> impl Iterator<Item = (usize, Quantity, &SVector<f64, N>, &SVector<f64, N>, f64)> {
        self.lines
            .iter()
            .map(|l| (l.output, l.quantity, &l.m_i, &l.m_j, l.c_i))
    }
}
