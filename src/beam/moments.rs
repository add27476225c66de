//! The beam as first and second moments (CONVENTIONS §4): mean mu (7, mu[6] = 1) and central
//! covariance cov (7×7, row/column 6 zero), built from the config's beam keys:
//!
//!     mu = (mu_x, mu_px, mu_y, mu_py, mu_tau, mu_p, 1)
//!     cov = diag(sigma_x², …, sigma_p², 0) + the symmetric correlations cov_x_px, cov_y_py,
//!           cov_tau_p, cov_x_p, cov_px_p
//!
//! The covariance must be positive definite (Cheetah's `from_parameters` runs a Cholesky).
//! The derivative of (mu, cov) with respect to each key, and its reverse rule, sit beside the
//! forward rule.

use super::{Map7, Vec7};
use crate::core::config::ConfigObject;
use crate::error::{Error, Result};

/// A beam key, as spelled in configs and `beam.KEY` paths.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum BeamKey {
    /// mu[i]
    Mu(usize),
    /// sqrt(cov[i][i])
    Sigma(usize),
    /// cov[i][j] = cov[j][i], i < j
    Cov(usize, usize),
}

/// Phase-space component names, indices 0..6.
const COMPONENTS: [&str; 6] = ["x", "px", "y", "py", "tau", "p"];
/// The correlations a config may give (SPEC §3).
const CORRELATIONS: [(usize, usize); 5] = [(0, 1), (2, 3), (4, 5), (0, 5), (1, 5)];

impl BeamKey {
    /// Every key, in the order their names are listed in messages.
    pub fn all() -> Vec<BeamKey> {
        let mut keys: Vec<BeamKey> = (0..6).map(BeamKey::Mu).collect();
        keys.extend((0..6).map(BeamKey::Sigma));
        keys.extend(CORRELATIONS.iter().map(|&(i, j)| BeamKey::Cov(i, j)));
        keys
    }

    pub fn name(self) -> String {
        match self {
            BeamKey::Mu(i) => format!("mu_{}", COMPONENTS[i]),
            BeamKey::Sigma(i) => format!("sigma_{}", COMPONENTS[i]),
            BeamKey::Cov(i, j) => format!("cov_{}_{}", COMPONENTS[i], COMPONENTS[j]),
        }
    }

    pub fn from_name(name: &str) -> Option<BeamKey> {
        BeamKey::all().into_iter().find(|k| k.name() == name)
    }
}

/// The incoming beam's moments, by key.
#[derive(Debug, Clone, PartialEq)]
pub struct Beam {
    pub mu: [f64; 6],
    pub sigma: [f64; 6],
    /// Correlations in [`CORRELATIONS`] order.
    pub correlations: [f64; 5],
}

impl Beam {
    pub fn from_config(obj: &mut ConfigObject) -> Result<Beam> {
        let mut beam = Beam {
            mu: [0.0; 6],
            sigma: [0.0; 6],
            correlations: [0.0; 5],
        };
        const MU: [&str; 6] = ["mu_x", "mu_px", "mu_y", "mu_py", "mu_tau", "mu_p"];
        const SIGMA: [&str; 6] = [
            "sigma_x",
            "sigma_px",
            "sigma_y",
            "sigma_py",
            "sigma_tau",
            "sigma_p",
        ];
        const COV: [&str; 5] = ["cov_x_px", "cov_y_py", "cov_tau_p", "cov_x_p", "cov_px_p"];
        for (i, key) in MU.iter().enumerate() {
            beam.mu[i] = obj.f64_or(key, 0.0)?;
        }
        for (i, key) in SIGMA.iter().enumerate() {
            let sigma = obj.required_f64(key)?;
            if sigma <= 0.0 {
                return Err(obj.error(key, format!("must be > 0, got {sigma}")));
            }
            beam.sigma[i] = sigma;
        }
        for (n, key) in COV.iter().enumerate() {
            beam.correlations[n] = obj.f64_or(key, 0.0)?;
        }
        if let Err(why) = beam.check_positive_definite() {
            return Err(Error::Config(format!("{}: {why}", obj.path())));
        }
        Ok(beam)
    }

    pub fn get(&self, key: BeamKey) -> f64 {
        match key {
            BeamKey::Mu(i) => self.mu[i],
            BeamKey::Sigma(i) => self.sigma[i],
            BeamKey::Cov(i, j) => self.correlations[correlation_slot(i, j)],
        }
    }

    pub fn set(&mut self, key: BeamKey, value: f64) {
        match key {
            BeamKey::Mu(i) => self.mu[i] = value,
            BeamKey::Sigma(i) => self.sigma[i] = value,
            BeamKey::Cov(i, j) => self.correlations[correlation_slot(i, j)] = value,
        }
    }

    /// Whether every correlation is zero (then cov is diagonal and positive definite iff every
    /// sigma is non-zero).
    pub fn is_diagonal(&self) -> bool {
        self.correlations.iter().all(|&c| c == 0.0)
    }

    /// Ok, or a message naming the keys of the first failing Cholesky pivot.
    pub fn check_positive_definite(&self) -> std::result::Result<(), String> {
        let cov = beam_moments(self).1;
        let mut l = [[0.0f64; 6]; 6];
        for j in 0..6 {
            let pivot = cov[(j, j)] - l[j][..j].iter().map(|v| v * v).sum::<f64>();
            if pivot.is_nan() || pivot <= 0.0 {
                let mut involved = vec![format!("sigma_{}", COMPONENTS[j])];
                for &(a, b) in &CORRELATIONS {
                    if (a == j || b == j) && self.correlations[correlation_slot(a, b)] != 0.0 {
                        involved.push(BeamKey::Cov(a, b).name());
                    }
                }
                return Err(format!(
                    "the beam covariance is not positive definite: its Cholesky pivot at {} is {pivot:e} ≤ 0 (check {})",
                    COMPONENTS[j],
                    involved.join(", ")
                ));
            }
            let d = pivot.sqrt();
            l[j][j] = d;
            for i in j + 1..6 {
                let v = cov[(i, j)]
                    - l[i][..j]
                        .iter()
                        .zip(&l[j][..j])
                        .map(|(a, b)| a * b)
                        .sum::<f64>();
                l[i][j] = v / d;
            }
        }
        Ok(())
    }
}

fn correlation_slot(i: usize, j: usize) -> usize {
    CORRELATIONS
        .iter()
        .position(|&c| c == (i, j))
        .expect("a correlation key of SPEC §3")
}

/// (mu, cov) of the beam.
pub fn beam_moments(beam: &Beam) -> (Vec7, Map7) {
    let mut mu = Vec7::zeros();
    mu.fixed_rows_mut::<6>(0).copy_from_slice(&beam.mu);
    mu[6] = 1.0;
    let mut cov = Map7::zeros();
    for i in 0..6 {
        cov[(i, i)] = beam.sigma[i] * beam.sigma[i];
    }
    for (n, &(i, j)) in CORRELATIONS.iter().enumerate() {
        cov[(i, j)] = beam.correlations[n];
        cov[(j, i)] = beam.correlations[n];
    }
    (mu, cov)
}

/// d(mu, cov)/d(key).
pub fn beam_moments_derivative(beam: &Beam, key: BeamKey) -> (Vec7, Map7) {
    let mut mu = Vec7::zeros();
    let mut cov = Map7::zeros();
    match key {
        BeamKey::Mu(i) => mu[i] = 1.0,
        BeamKey::Sigma(i) => cov[(i, i)] = 2.0 * beam.sigma[i],
        BeamKey::Cov(i, j) => {
            cov[(i, j)] = 1.0;
            cov[(j, i)] = 1.0;
        }
    }
    (mu, cov)
}

/// Reverse rule of [`beam_moments`]: key̅ from (mū, cov̄). cov̄ is the gradient with respect to
/// the full matrix, so a correlation collects both of its symmetric entries.
pub fn beam_moments_vjp(beam: &Beam, mu_bar: &Vec7, cov_bar: &Map7, key: BeamKey) -> f64 {
    match key {
        BeamKey::Mu(i) => mu_bar[i],
        BeamKey::Sigma(i) => 2.0 * beam.sigma[i] * cov_bar[(i, i)],
        BeamKey::Cov(i, j) => cov_bar[(i, j)] + cov_bar[(j, i)],
    }
}
