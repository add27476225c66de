//! Statistics of a particle beam, as Cheetah's `ParticleBeam` computes them, with their VJPs.
//!
//! With survival probabilities wₙ, normalised weights w̃ₙ = wₙ/Σw and c = 1 − Σ w̃ₙ² (Cheetah's
//! `unbiased_weighted_covariance_matrix`; c = 1 − 1/N for equal weights, i.e. the N − 1 estimate):
//!
//!     μ = Σ w̃ₙ xₙ,   Σ = (1/c) Σₙ w̃ₙ (xₙ − μ)(xₙ − μ)ᵀ
//!     reverse   x̄ₙ = w̃ₙ μ̄ + (w̃ₙ/c)(Σ̄ + Σ̄ᵀ)(xₙ − μ)
//!
//! (the μ-terms of dΣ vanish because Σ w̃ₙ (xₙ − μ) = 0). The weights are constants: survival is
//! not differentiated. Everything a measurement reads — sizes, centroids, correlations,
//! emittances — is then a function of (μ, Σ), with its own reverse rule on (μ̄, Σ̄).

use rayon::prelude::*;

use super::{Particle, ParticleBeam, CHUNK};
use crate::beam::lattice::Quantity;
use crate::beam::species::Relativistic;
use crate::beam::{Map7, Vec7};

/// The weighted mean and unbiased weighted covariance (row/column 6 are 0 up to rounding: the
/// affine coordinate is constant).
pub fn moments(beam: &ParticleBeam) -> (Vec7, Map7) {
    moments_of(&beam.particles, &beam.survival)
}

/// [`moments`] of particles with weights (survival probabilities).
pub fn moments_of(particles: &[Particle], survival: &[f64]) -> (Vec7, Map7) {
    let (wsum, w2) = weight_sums(survival);
    let mu_parts: Vec<Vec7> = particles
        .par_chunks(CHUNK)
        .zip(survival.par_chunks(CHUNK))
        .map(|(xs, ws)| {
            let mut m = Vec7::zeros();
            for (x, w) in xs.iter().zip(ws) {
                let wn = w / wsum;
                for k in 0..7 {
                    m[k] += wn * x[k];
                }
            }
            m
        })
        .collect();
    let mu = mu_parts.iter().fold(Vec7::zeros(), |a, b| a + b);
    let c = 1.0 - w2 / (wsum * wsum);
    let cov_parts: Vec<[[f64; 6]; 6]> = particles
        .par_chunks(CHUNK)
        .zip(survival.par_chunks(CHUNK))
        .map(|(xs, ws)| {
            let mut s = [[0.0; 6]; 6];
            for (x, w) in xs.iter().zip(ws) {
                let wn = w / wsum;
                let d: [f64; 6] = std::array::from_fn(|k| x[k] - mu[k]);
                for i in 0..6 {
                    for j in i..6 {
                        s[i][j] += wn * d[i] * d[j];
                    }
                }
            }
            s
        })
        .collect();
    let mut cov = Map7::zeros();
    for part in &cov_parts {
        for i in 0..6 {
            for j in i..6 {
                cov[(i, j)] += part[i][j];
            }
        }
    }
    for i in 0..6 {
        for j in i..6 {
            cov[(i, j)] /= c;
            cov[(j, i)] = cov[(i, j)];
        }
    }
    (mu, cov)
}

/// Whether weights define the statistics: Σw > 0 and c = 1 − Σw²/(Σw)² > 0 (more than one
/// particle's worth of weight).
pub fn survivor_weights_usable(survival: &[f64]) -> bool {
    let (wsum, w2) = weight_sums(survival);
    wsum > 0.0 && 1.0 - w2 / (wsum * wsum) > 0.0
}

/// (Σ w, Σ w²).
fn weight_sums(survival: &[f64]) -> (f64, f64) {
    survival
        .iter()
        .fold((0.0, 0.0), |(a, b), w| (a + w, b + w * w))
}

/// Reverse rule of [`moments`]: adds to `bar` (one row per particle) the cotangents from
/// (μ̄, Σ̄). Σ̄ is the gradient with respect to the full matrix (either triangle or both).
pub fn moments_vjp(beam: &ParticleBeam, mu_bar: &Vec7, cov_bar: &Map7, bar: &mut [Particle]) {
    let (mu, _) = moments(beam);
    moments_vjp_at(&beam.particles, &beam.survival, &mu, mu_bar, cov_bar, bar)
}

/// [`moments_vjp`] of particles with weights, μ already known.
pub fn moments_vjp_at(
    particles: &[Particle],
    survival: &[f64],
    mu: &Vec7,
    mu_bar: &Vec7,
    cov_bar: &Map7,
    bar: &mut [Particle],
) {
    let (wsum, w2) = weight_sums(survival);
    let c = 1.0 - w2 / (wsum * wsum);
    let sym = cov_bar + cov_bar.transpose();
    bar.par_chunks_mut(CHUNK)
        .zip(particles.par_chunks(CHUNK))
        .zip(survival.par_chunks(CHUNK))
        .for_each(|((bars, xs), ws)| {
            for ((b, x), w) in bars.iter_mut().zip(xs).zip(ws) {
                let wn = w / wsum;
                let d: [f64; 6] = std::array::from_fn(|k| x[k] - mu[k]);
                for i in 0..6 {
                    let mut s = 0.0;
                    for (j, dj) in d.iter().enumerate() {
                        s += sym[(i, j)] * dj;
                    }
                    b[i] += wn * mu_bar[i] + wn / c * s;
                }
            }
        });
}

/// Forward rule of [`moments_of`]: (μ̇, Σ̇) from the particles' tangents,
/// μ̇ = Σ w̃ₙ ẋₙ, Σ̇ = (1/c) Σₙ w̃ₙ (ẋₙ dₙᵀ + dₙ ẋₙᵀ), dₙ = xₙ − μ.
pub fn moments_jvp(
    particles: &[Particle],
    survival: &[f64],
    mu: &Vec7,
    dot: &[Particle],
) -> (Vec7, Map7) {
    let (wsum, w2) = weight_sums(survival);
    let c = 1.0 - w2 / (wsum * wsum);
    let mut mu_dot = Vec7::zeros();
    let mut cov_dot = Map7::zeros();
    for ((x, d), w) in particles.iter().zip(dot).zip(survival) {
        let wn = w / wsum;
        for i in 0..6 {
            mu_dot[i] += wn * d[i];
            for j in 0..6 {
                cov_dot[(i, j)] += wn / c * (d[i] * (x[j] - mu[j]) + (x[i] - mu[i]) * d[j]);
            }
        }
    }
    (mu_dot, cov_dot)
}

/// Transverse plane for emittances.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Plane {
    X,
    Y,
}

impl Plane {
    /// (position, momentum) indices.
    fn indices(self) -> (usize, usize) {
        match self {
            Plane::X => (0, 1),
            Plane::Y => (2, 3),
        }
    }
}

/// What a particle-beam measurement reads from (μ, Σ).
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum ParticleQuantity {
    /// A moment quantity, as the moment beam's measurements (sizes, centroids, correlations).
    Moment(Quantity),
    /// √(σ_u² σ_pu² − cov_u_pu²) (Cheetah's `projected_emittance_*`), m.
    ProjectedEmittance(Plane),
    /// The dispersion-corrected emittance (Cheetah's `emittance_*`), m.
    Emittance(Plane),
    /// `emittance_*` · βγ (Cheetah's `normalized_emittance_*`), m.
    NormalizedEmittance(Plane),
}

/// The quantity names a particle measurement may use beyond the moment ones.
pub const PARTICLE_QUANTITIES: [(&str, ParticleQuantity); 6] = [
    (
        "projected_emittance_x",
        ParticleQuantity::ProjectedEmittance(Plane::X),
    ),
    (
        "projected_emittance_y",
        ParticleQuantity::ProjectedEmittance(Plane::Y),
    ),
    ("emittance_x", ParticleQuantity::Emittance(Plane::X)),
    ("emittance_y", ParticleQuantity::Emittance(Plane::Y)),
    (
        "normalized_emittance_x",
        ParticleQuantity::NormalizedEmittance(Plane::X),
    ),
    (
        "normalized_emittance_y",
        ParticleQuantity::NormalizedEmittance(Plane::Y),
    ),
];

impl ParticleQuantity {
    /// By name: a moment quantity of [`crate::beam::lattice::QUANTITIES`] or one of
    /// [`PARTICLE_QUANTITIES`].
    pub fn from_name(name: &str) -> Option<ParticleQuantity> {
        crate::beam::lattice::QUANTITIES
            .iter()
            .find(|(n, _)| *n == name)
            .map(|(_, q)| ParticleQuantity::Moment(*q))
            .or_else(|| {
                PARTICLE_QUANTITIES
                    .iter()
                    .find(|(n, _)| *n == name)
                    .map(|(_, q)| *q)
            })
    }

    pub fn evaluate(self, mu: &Vec7, cov: &Map7, rel: &Relativistic) -> f64 {
        match self {
            ParticleQuantity::Moment(q) => q.evaluate(mu, cov),
            ParticleQuantity::ProjectedEmittance(plane) => {
                let (a, b) = plane.indices();
                (cov[(a, a)] * cov[(b, b)] - cov[(a, b)] * cov[(a, b)]).sqrt()
            }
            ParticleQuantity::Emittance(plane) => corrected_determinant(cov, plane)
                .max(f64::MIN_POSITIVE)
                .sqrt(),
            ParticleQuantity::NormalizedEmittance(plane) => {
                ParticleQuantity::Emittance(plane).evaluate(mu, cov, rel) * rel.beta * rel.gamma
            }
        }
    }

    /// Forward rule: ẏ = ⟨∂y/∂(μ, Σ), (μ̇, Σ̇)⟩ (the partials read from the reverse rule at ȳ = 1:
    /// y is scalar, so both directions share them).
    pub fn evaluate_jvp(
        self,
        mu: &Vec7,
        cov: &Map7,
        rel: &Relativistic,
        mu_dot: &Vec7,
        cov_dot: &Map7,
    ) -> f64 {
        let mut mu_bar = Vec7::zeros();
        let mut cov_bar = Map7::zeros();
        self.evaluate_vjp(mu, cov, rel, 1.0, &mut mu_bar, &mut cov_bar);
        mu_bar.dot(mu_dot) + cov_bar.dot(cov_dot)
    }

    /// ∂y/∂E at fixed (μ, Σ), E the reference energy: only a normalized emittance reads it
    /// (βγ = √(γ² − 1), d(βγ)/dE = 1/(β m)); a cavity upstream moves E.
    pub fn energy_partial(self, mu: &Vec7, cov: &Map7, rel: &Relativistic) -> f64 {
        match self {
            ParticleQuantity::NormalizedEmittance(plane) => {
                ParticleQuantity::Emittance(plane).evaluate(mu, cov, rel) / (rel.beta * rel.mass_ev)
            }
            _ => 0.0,
        }
    }

    /// Reverse rule: adds ȳ ∂y/∂(μ, Σ) to (μ̄, Σ̄).
    pub fn evaluate_vjp(
        self,
        mu: &Vec7,
        cov: &Map7,
        rel: &Relativistic,
        y_bar: f64,
        mu_bar: &mut Vec7,
        cov_bar: &mut Map7,
    ) {
        match self {
            ParticleQuantity::Moment(Quantity::Mu(i)) => mu_bar[i] += y_bar,
            ParticleQuantity::Moment(Quantity::Sigma(i)) => {
                cov_bar[(i, i)] += y_bar * 0.5 / cov[(i, i)].sqrt()
            }
            ParticleQuantity::Moment(Quantity::Cov(i, j)) => cov_bar[(i, j)] += y_bar,
            ParticleQuantity::ProjectedEmittance(plane) => {
                let (a, b) = plane.indices();
                let e = self.evaluate(mu, cov, rel);
                let g = y_bar * 0.5 / e;
                cov_bar[(a, a)] += g * cov[(b, b)];
                cov_bar[(b, b)] += g * cov[(a, a)];
                cov_bar[(a, b)] -= g * 2.0 * cov[(a, b)];
            }
            ParticleQuantity::Emittance(plane) => {
                let det = corrected_determinant(cov, plane);
                if det <= f64::MIN_POSITIVE {
                    // Cheetah's clamp: a flat region, zero derivative.
                    return;
                }
                let g = y_bar * 0.5 / det.sqrt();
                corrected_determinant_vjp(cov, plane, g, cov_bar);
            }
            ParticleQuantity::NormalizedEmittance(plane) => ParticleQuantity::Emittance(plane)
                .evaluate_vjp(mu, cov, rel, y_bar * rel.beta * rel.gamma, mu_bar, cov_bar),
        }
    }
}

/// D = (Σaa − Σap²/Σpp)(Σbb − Σbp²/Σpp) − (Σab − Σap Σbp/Σpp)², p the energy index 5: the
/// betatron emittance² with the dispersive correlations removed (Cheetah's `emittance_x`).
fn corrected_determinant(cov: &Map7, plane: Plane) -> f64 {
    let (a, b) = plane.indices();
    let spp = cov[(5, 5)];
    let u = cov[(a, a)] - cov[(a, 5)] * cov[(a, 5)] / spp;
    let v = cov[(b, b)] - cov[(b, 5)] * cov[(b, 5)] / spp;
    let w = cov[(a, b)] - cov[(a, 5)] * cov[(b, 5)] / spp;
    u * v - w * w
}

/// Adds g ∂D/∂Σ to Σ̄.
fn corrected_determinant_vjp(cov: &Map7, plane: Plane, g: f64, cov_bar: &mut Map7) {
    let (a, b) = plane.indices();
    let spp = cov[(5, 5)];
    let (sap, sbp) = (cov[(a, 5)], cov[(b, 5)]);
    let u = cov[(a, a)] - sap * sap / spp;
    let v = cov[(b, b)] - sbp * sbp / spp;
    let w = cov[(a, b)] - sap * sbp / spp;
    // D = u v − w²; ū = g v, v̄ = g u, w̄ = −2 g w.
    let (u_bar, v_bar, w_bar) = (g * v, g * u, -2.0 * g * w);
    cov_bar[(a, a)] += u_bar;
    cov_bar[(b, b)] += v_bar;
    cov_bar[(a, b)] += w_bar;
    cov_bar[(a, 5)] += -u_bar * 2.0 * sap / spp - w_bar * sbp / spp;
    cov_bar[(b, 5)] += -v_bar * 2.0 * sbp / spp - w_bar * sap / spp;
    cov_bar[(5, 5)] += (u_bar * sap * sap + v_bar * sbp * sbp + w_bar * sap * sbp) / (spp * spp);
}
