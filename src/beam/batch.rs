//! The record batch: an estimation window's records as one fixed linear function of the incoming
//! beam. While θ is only beam keys, each record's maps are fixed by its inputs, and every output
//! is, per plane (see [`super::records`]),
//!
//!     size     σ = √q,  q = m_iᵀ C m_i = Σ_{a≤b} w_ab C_ab   (w_aa = m_ia², w_ab = 2 m_ia m_ib)
//!     moment   q = m_iᵀ C m_j = Σ_{a≤b} w_ab C_ab            (w_ab = m_ia m_jb + m_ib m_ja)
//!     centroid μ' = m_i · μ + c_i
//!
//! with C in packed upper-triangular storage: the weights w are built once per record (when the
//! window is handed over), and an iteration costs one short dot product per output instead of the
//! stage-by-stage propagation. The reverse rule is the transpose, summed over every output of
//! every record into one packed cotangent C̄ (and μ̄) of the incoming beam,
//!
//!     C̄_ab += q̄ w_ab,  q̄ = ȳ / (2σ) for a size (ȳ for a moment),   μ̄ += ȳ m_i,
//!
//! which the plant turns into θ̄ once per call: the incoming beam is shared by the records. The
//! sums are associated differently from the propagation's: the results agree to rounding.

use nalgebra::SVector;

use super::engine::Moments;
use super::lattice::Quantity;
use super::records::Lines;
use crate::error::{Error, Result};

/// What one output reads.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Kind {
    Size,
    Moment,
    Centroid,
}

/// The outputs of every batch record on one plane, flat: output n is `y[at[n]]` of the batch's
/// record-major y, with its weights in `weights[n * width..]` (`width` = N (N + 1) / 2; a
/// centroid's first N hold m_i).
#[derive(Debug, Clone)]
pub(super) struct PlaneBatch<const N: usize> {
    at: Vec<usize>,
    kinds: Vec<Kind>,
    weights: Vec<f64>,
    offsets: Vec<f64>,
    /// The packed covariance and the mean of the loaded beam.
    cov: Vec<f64>,
    mu: SVector<f64, N>,
    /// Each size output's σ at the loaded beam (set by `outputs`, read by the reverse rule).
    sigma: Vec<f64>,
}

/// (a, b) of packed entry n, a ≤ b, row by row.
fn packed_pairs<const N: usize>() -> impl Iterator<Item = (usize, usize)> {
    (0..N).flat_map(|a| (a..N).map(move |b| (a, b)))
}

impl<const N: usize> Default for PlaneBatch<N> {
    fn default() -> Self {
        PlaneBatch {
            at: vec![],
            kinds: vec![],
            weights: vec![],
            offsets: vec![],
            cov: vec![],
            mu: SVector::zeros(),
            sigma: vec![],
        }
    }
}

impl<const N: usize> PlaneBatch<N> {
    const WIDTH: usize = N * (N + 1) / 2;

    fn clear(&mut self) {
        self.at.clear();
        self.kinds.clear();
        self.weights.clear();
        self.offsets.clear();
        self.sigma.clear();
    }

    /// Appends the outputs of one record's lines on this plane; `base` = record index × ny.
    fn push(&mut self, lines: &Lines<N>, base: usize) {
        for (output, quantity, m_i, m_j, c_i) in lines.each_output() {
            self.at.push(base + output);
            let (kind, offset) = match quantity {
                Quantity::Sigma(_) => (Kind::Size, 0.0),
                Quantity::Cov(..) => (Kind::Moment, 0.0),
                Quantity::Mu(_) => (Kind::Centroid, c_i),
            };
            self.kinds.push(kind);
            self.offsets.push(offset);
            self.sigma.push(0.0);
            if kind == Kind::Centroid {
                self.weights.extend(m_i.iter());
                self.weights
                    .extend(std::iter::repeat_n(0.0, Self::WIDTH - N));
            } else {
                for (a, b) in packed_pairs::<N>() {
                    self.weights.push(if a == b {
                        m_i[a] * m_j[a]
                    } else {
                        m_i[a] * m_j[b] + m_i[b] * m_j[a]
                    });
                }
            }
        }
    }

    fn load_beam(&mut self, beam: &Moments<N>) {
        self.cov.clear();
        self.cov
            .extend(packed_pairs::<N>().map(|(a, b)| beam.cov[(a, b)]));
        self.mu = beam.mu;
    }

    /// Writes every output of this plane into `y` (record-major).
    fn outputs(&mut self, y: &mut [f64]) {
        let width = Self::WIDTH;
        for (n, (&at, &kind)) in self.at.iter().zip(&self.kinds).enumerate() {
            let w = &self.weights[n * width..(n + 1) * width];
            y[at] = match kind {
                Kind::Centroid => {
                    let mut v = self.offsets[n];
                    for a in 0..N {
                        v += w[a] * self.mu[a];
                    }
                    v
                }
                _ => {
                    let q = dot(w, &self.cov);
                    if kind == Kind::Size {
                        let sigma = q.sqrt();
                        self.sigma[n] = sigma;
                        sigma
                    } else {
                        q
                    }
                }
            };
        }
    }

    /// Reverse rule of [`PlaneBatch::outputs`] (after it, at the same beam): adds the incoming
    /// beam's cotangent into `bar` (full symmetric matrix, each off-diagonal pair holding half
    /// of its packed cotangent, as [`super::moments::beam_moments_vjp`] reads it).
    fn vjp(&self, y_bar: &[f64], bar: &mut Moments<N>) -> Result<()> {
        let width = Self::WIDTH;
        let mut packed = [0.0; 15];
        let mut mu_bar = SVector::<f64, N>::zeros();
        for (n, (&at, &kind)) in self.at.iter().zip(&self.kinds).enumerate() {
            let g = y_bar[at];
            if g == 0.0 {
                continue;
            }
            let w = &self.weights[n * width..(n + 1) * width];
            let q_bar = match kind {
                Kind::Centroid => {
                    for a in 0..N {
                        mu_bar[a] += g * w[a];
                    }
                    continue;
                }
                Kind::Moment => g,
                Kind::Size => {
                    let sigma = self.sigma[n];
                    if sigma.is_nan() || sigma <= 0.0 {
                        return Err(size_error(at, sigma));
                    }
                    0.5 * g / sigma
                }
            };
            for (p, w) in packed.iter_mut().zip(w) {
                *p += q_bar * w;
            }
        }
        unpack(&packed, &mu_bar, bar);
        Ok(())
    }

    /// Each output's row of the Jacobian with respect to the incoming beam, as [`Moments`]
    /// in the layout [`PlaneBatch::vjp`] writes, through `row(at, bar)`.
    fn jacobian(&self, mut row: impl FnMut(usize, &Moments<N>)) -> Result<()> {
        let width = Self::WIDTH;
        let mut packed = [0.0; 15];
        for (n, (&at, &kind)) in self.at.iter().zip(&self.kinds).enumerate() {
            let w = &self.weights[n * width..(n + 1) * width];
            let mut bar = Moments::zeros();
            packed.fill(0.0);
            let mut mu_bar = SVector::<f64, N>::zeros();
            match kind {
                Kind::Centroid => mu_bar.iter_mut().zip(w).for_each(|(m, w)| *m = *w),
                Kind::Moment => packed[..width].copy_from_slice(w),
                Kind::Size => {
                    let sigma = self.sigma[n];
                    if sigma.is_nan() || sigma <= 0.0 {
                        return Err(size_error(at, sigma));
                    }
                    let q_bar = 0.5 / sigma;
                    for (p, w) in packed.iter_mut().zip(w) {
                        *p = q_bar * w;
                    }
                }
            }
            unpack(&packed, &mu_bar, &mut bar);
            row(at, &bar);
        }
        Ok(())
    }
}

fn dot(a: &[f64], b: &[f64]) -> f64 {
    a.iter().zip(b).map(|(x, y)| x * y).sum()
}

fn size_error(at: usize, sigma: f64) -> Error {
    Error::Numerical(format!(
        "beamline: batch output {at} is a beam size of {sigma}: its derivative is infinite"
    ))
}

/// Packed (C̄, μ̄) into full moments: an off-diagonal packed entry is the cotangent of the pair
/// C_ab = C_ba, split evenly over the two.
fn unpack<const N: usize>(packed: &[f64], mu_bar: &SVector<f64, N>, bar: &mut Moments<N>) {
    for (n, (a, b)) in packed_pairs::<N>().enumerate() {
        if a == b {
            bar.cov[(a, a)] = packed[n];
        } else {
            bar.cov[(a, b)] = 0.5 * packed[n];
            bar.cov[(b, a)] = 0.5 * packed[n];
        }
    }
    bar.mu = *mu_bar;
}

/// The batch of both planes (NB = 0 when they are coupled into one).
#[derive(Debug, Clone, Default)]
pub(super) struct Batch<const NA: usize, const NB: usize> {
    a: PlaneBatch<NA>,
    b: PlaneBatch<NB>,
    records: usize,
    /// Whether `outputs` ran at the loaded beam (the reverse rules read its σ).
    evaluated: bool,
}

impl<const NA: usize, const NB: usize> Batch<NA, NB> {
    pub(super) fn clear(&mut self) {
        self.a.clear();
        self.b.clear();
        self.records = 0;
        self.evaluated = false;
    }

    pub(super) fn len(&self) -> usize {
        self.records
    }

    /// Appends one record (its linearisation's lines) for measurements `ny` wide.
    pub(super) fn push(&mut self, a: &Lines<NA>, b: &Lines<NB>, ny: usize) {
        let base = self.records * ny;
        self.a.push(a, base);
        self.b.push(b, base);
        self.records += 1;
        self.evaluated = false;
    }

    pub(super) fn load_beam(&mut self, a: &Moments<NA>, b: &Moments<NB>) {
        self.a.load_beam(a);
        self.b.load_beam(b);
        self.evaluated = false;
    }

    /// Every record's outputs at the loaded beam, record-major.
    pub(super) fn outputs(&mut self, y: &mut [f64]) {
        self.a.outputs(y);
        self.b.outputs(y);
        self.evaluated = true;
    }

    /// Whether [`Batch::outputs`] ran at the loaded beam.
    pub(super) fn evaluated(&self) -> bool {
        self.evaluated
    }

    /// The incoming beam's cotangent from every record's ȳ (record-major), summed.
    pub(super) fn vjp(
        &self,
        y_bar: &[f64],
        bar_a: &mut Moments<NA>,
        bar_b: &mut Moments<NB>,
    ) -> Result<()> {
        debug_assert!(
            self.evaluated,
            "the batch's reverse rule before its outputs"
        );
        self.a.vjp(y_bar, bar_a)?;
        self.b.vjp(y_bar, bar_b)
    }

    /// Each output's Jacobian row with respect to the incoming beam, one plane's at a time:
    /// `row_a(at, bar)` / `row_b(at, bar)`, `at` its place in the record-major y.
    pub(super) fn jacobian(
        &self,
        row_a: impl FnMut(usize, &Moments<NA>),
        row_b: impl FnMut(usize, &Moments<NB>),
    ) -> Result<()> {
        debug_assert!(self.evaluated, "the batch's Jacobian before its outputs");
        self.a.jacobian(row_a)?;
        self.b.jacobian(row_b)
    }
}
