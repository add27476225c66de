//! Particle beams (issue 15): N macro-particles in Cheetah's 7-D layout (x, px, y, py, τ, p, 1)
//! and units (CONVENTIONS §1), tracked element by element through the same maps the moment beam
//! uses, with the reverse sweep over particles beside the forward one.
//!
//! - [`linear`]: x' = R x with each element's own first-order map ([`super::optics::Optics::map`],
//!   not a copy), and its VJP x̄ = Rᵀ x̄', R̄ = Σₙ x̄'ₙ xₙᵀ;
//! - [`second_order`]: Cheetah's `second_order` method, x'ᵢ = Σⱼₖ Tᵢⱼₖ xⱼ xₖ (the default of a
//!   sextupole in Cheetah 0.8.4), for drift, quadrupole, sextupole and dipole (`second_order_dipole`);
//! - [`deflecting_cavity`]: Cheetah's transverse deflecting cavity (its one method,
//!   `drift_kick_drift`; the moment beam refuses the element);
//! - [`statistics`]: weighted centroids, covariances (Cheetah's unbiased weighted estimator),
//!   sizes and emittances of a particle beam, each with its VJP; [`histogram`]: screen images;
//! - [`cavity`]: Cheetah's `Cavity.track` on particles (R, then p re-expressed for the new
//!   reference energy and τ's second-order terms); the tracker carries the energy downstream;
//! - [`aperture`]: particle loss at an aperture (survival 0 outside, as Cheetah 0.8.4);
//! - [`tracker`]: the fold over a [`super::Lattice`] and the reverse sweep with checkpoints;
//! - [`sampling`]: the incoming particles μ + L z from the beam keys, and the Cholesky factor's
//!   forward and reverse rules; [`config`]: the `beam.kind = "particles"` keys; [`plant`]: the
//!   particle beam as a [`crate::core::plant::Plant`].
//!
//! Particles are stored row-major, one `[f64; 7]` per particle, as Cheetah's `(N, 7)` tensor.

pub mod aperture;
pub mod cavity;
pub mod config;
pub mod deflecting_cavity;
pub mod drift_kick_drift;
mod drift_kick_drift_dipole;
pub mod histogram;
pub mod linear;
pub mod plant;
pub mod sampling;
mod scalar;
pub mod second_order;
mod second_order_dipole;
pub mod space_charge;
pub mod statistics;
pub mod tracker;

pub use tracker::{ParticleGradient, ParticleTracker, TrackingMethod};

use super::species::Species;
use super::{Map7, Vec7};
use crate::error::{Error, Result};

/// The elementary charge, C (SI exact), for Cheetah's default per-particle charge.
pub const ELEMENTARY_CHARGE_C: f64 = 1.602_176_634e-19;

/// One macro-particle: (x, px, y, py, τ, p, 1).
pub type Particle = [f64; 7];

/// Particles per rayon task: large enough that a task outweighs its scheduling, small enough to
/// balance 10⁵ particles over a few cores. Results never depend on it (see [`linear`]).
pub(crate) const CHUNK: usize = 2048;

/// A particle beam as Cheetah's `ParticleBeam`: coordinates, charge per macro-particle (C) and
/// survival probability per particle (the weights of every statistic).
#[derive(Debug, Clone, PartialEq)]
pub struct ParticleBeam {
    pub particles: Vec<Particle>,
    pub charges_c: Vec<f64>,
    pub survival: Vec<f64>,
}

impl ParticleBeam {
    /// Particles with Cheetah's defaults: each carries the species' charge (`charge_coulomb`) and
    /// survives with probability 1. Every particle's last coordinate must be 1 (the affine
    /// coordinate) and every coordinate finite.
    pub fn new(particles: Vec<Particle>, species: &Species) -> Result<ParticleBeam> {
        let n = particles.len();
        let beam = ParticleBeam {
            particles,
            charges_c: vec![species.charge_e * ELEMENTARY_CHARGE_C; n],
            survival: vec![1.0; n],
        };
        beam.validate()?;
        Ok(beam)
    }

    pub fn len(&self) -> usize {
        self.particles.len()
    }

    pub fn is_empty(&self) -> bool {
        self.particles.is_empty()
    }

    /// Ok, or what makes the beam unusable (no particles, lengths, non-finite or non-affine rows).
    pub fn validate(&self) -> Result<()> {
        let n = self.particles.len();
        if n < 2 {
            return Err(Error::InvalidArgument(format!(
                "a particle beam needs at least 2 particles (its covariance is the unbiased estimate), got {n}"
            )));
        }
        if self.charges_c.len() != n || self.survival.len() != n {
            return Err(Error::InvalidArgument(format!(
                "particle beam: {n} particles but {} charges and {} survival probabilities",
                self.charges_c.len(),
                self.survival.len()
            )));
        }
        for (i, p) in self.particles.iter().enumerate() {
            if let Some(k) = p.iter().position(|v| !v.is_finite()) {
                return Err(Error::InvalidArgument(format!(
                    "particle {i}: coordinate {k} is {}",
                    p[k]
                )));
            }
            if p[6] != 1.0 {
                return Err(Error::InvalidArgument(format!(
                    "particle {i}: the affine coordinate (index 6) must be 1, got {}",
                    p[6]
                )));
            }
        }
        if let Some(i) = self
            .survival
            .iter()
            .position(|w| !w.is_finite() || *w < 0.0)
        {
            return Err(Error::InvalidArgument(format!(
                "particle {i}: survival probability {} is not a finite number ≥ 0",
                self.survival[i]
            )));
        }
        if self.survival.iter().sum::<f64>() <= 0.0 {
            return Err(Error::InvalidArgument(
                "particle beam: every survival probability is 0 (no statistic is defined)".into(),
            ));
        }
        Ok(())
    }

    /// Total charge Σ qₙ wₙ, C (Cheetah's `total_charge`).
    pub fn total_charge_c(&self) -> f64 {
        self.charges_c
            .iter()
            .zip(&self.survival)
            .map(|(q, w)| q * w)
            .sum()
    }

    /// `n` particles drawn from the Gaussian with mean `mu` and covariance `cov` (rows/columns
    /// 0..6; row 6 of `mu` must be 1): x = mu + L z with L the Cholesky factor of cov and z standard
    /// normal from a fixed-seed generator ([`sampling`]), so a seed gives the same particles on
    /// every machine. Cheetah's `from_parameters` draws from torch's generator instead; fixtures
    /// therefore carry their particles.
    pub fn gaussian(
        mu: &Vec7,
        cov: &Map7,
        n: usize,
        seed: u64,
        species: &Species,
    ) -> Result<ParticleBeam> {
        let l = sampling::cholesky(&sampling::block(cov)).ok_or_else(|| {
            Error::InvalidArgument("gaussian particles: cov is not positive definite".into())
        })?;
        let normals = sampling::standard_normals(n, seed);
        ParticleBeam::new(sampling::sample(mu, &l, &normals), species)
    }
}
