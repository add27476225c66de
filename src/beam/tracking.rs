//! Element-by-element propagation of the full 7-D moments *with the reference energy carried*:
//! what Cheetah's `Segment.track` does on a `ParameterBeam`, and the path the plant takes when the
//! line has a cavity (the fast planes of [`super::engine`] assume a fixed energy and an invariant
//! p, which a cavity breaks). Each element's map is built at the energy at its entrance; a cavity
//! hands E + ΔE downstream and applies its corrections beyond R ([`super::cavity`]).
//!
//! Per element with map R(k, E) and stored entrance (μ, C, E):
//!
//!     forward   μ' = R μ,  C' = R C Rᵀ,  E' = E            (then a cavity's overwrites)
//!     reverse   R̄ = 2 C̄' R C + μ̄' μᵀ,  μ̄ = Rᵀ μ̄',  C̄ = Rᵀ C̄' R,
//!               k̄ = ⟨R̄, ∂R/∂k⟩,  Ē = Ē' + ⟨R̄, ∂R/∂E⟩
//!     tangent   Ṙ = Σ k̇ ∂R/∂k + Ė ∂R/∂E,  μ̇' = R μ̇ + Ṙ μ,  Ċ' = R Ċ Rᵀ + Ṙ C Rᵀ + R C Ṙᵀ
//!
//! and for a cavity's overwritten entries (mean p and τ gain, C44 = C45 = C54, C55, E') the jet
//! gradients of its corrections in (E, keys, μ_τ, μ_p, C44, C45, C55): their cotangents are
//! taken off the linear part and sent to those inputs; their tangents replace it. Covariance
//! cotangents are symmetric (an entry read once, as C45, sends half to each of C45 and C54).

use super::cavity::{self, Cavity, Corrections};
use super::element::Element;
use super::lattice::{Lattice, Measurement, Quantity};
use super::optics::Key;
use super::species::Relativistic;
use super::{Map7, Vec7};
use crate::error::{Error, Result};

/// The moments and reference energy at every element boundary: index e is the entrance of
/// element e, index e + 1 its exit.
#[derive(Debug, Clone)]
pub struct Tracked {
    pub mu: Vec<Vec7>,
    pub cov: Vec<Map7>,
    pub rel: Vec<Relativistic>,
}

/// The active cavity of element `e`, if it is one.
fn active_cavity(element: &Element) -> Option<&Cavity> {
    match element {
        Element::Cavity(c) if c.is_active() => Some(c),
        _ => None,
    }
}

fn corrections(c: &Cavity, rel: &Relativistic, mu: &Vec7, cov: &Map7) -> Corrections {
    c.corrections(rel, [mu[4], mu[5]], [cov[(4, 4)], cov[(4, 5)], cov[(5, 5)]])
}

/// Propagates the beam (μ0, C0) through elements `0..count` of `lattice` from its energy.
pub fn forward(lattice: &Lattice, count: usize, mu0: Vec7, cov0: Map7) -> Result<Tracked> {
    let mut t = Tracked {
        mu: Vec::with_capacity(count + 1),
        cov: Vec::with_capacity(count + 1),
        rel: Vec::with_capacity(count + 1),
    };
    t.mu.push(mu0);
    t.cov.push(cov0);
    t.rel.push(lattice.rel);
    for named in lattice.elements.iter().take(count) {
        let (mu, cov, rel) = (
            *t.mu.last().unwrap(),
            *t.cov.last().unwrap(),
            *t.rel.last().unwrap(),
        );
        let element = &named.element;
        if element.is_identity() {
            t.mu.push(mu);
            t.cov.push(cov);
            t.rel.push(rel);
            continue;
        }
        let r = element.optics().map(&rel);
        let mut mu1 = r * mu;
        let mut cov1 = r * cov * r.transpose();
        let mut rel1 = rel;
        if let Some(c) = active_cavity(element) {
            let k = corrections(c, &rel, &mu, &cov);
            mu1[5] = k.mu_p.v;
            mu1[4] += k.mu_tau_gain.v;
            cov1[(5, 5)] = cov[(5, 5)];
            cov1[(4, 4)] = k.cov_tau.v;
            cov1[(4, 5)] = k.cov_tau.v;
            cov1[(5, 4)] = k.cov_tau.v;
            rel1 = Relativistic::new(k.energy_out.v, &rel.species()).map_err(|_| {
                Error::InvalidArgument(format!(
                    "beamline: cavity {} takes the reference energy from {} eV to {} eV, not above the rest energy {} eV",
                    named.name, rel.energy_ev, k.energy_out.v, rel.mass_ev
                ))
            })?;
        }
        t.mu.push(mu1);
        t.cov.push(cov1);
        t.rel.push(rel1);
    }
    Ok(t)
}

/// The measurements of a [`forward`] result (exit of each measured element, less its offset).
pub fn measure(measurements: &[Measurement], t: &Tracked, y: &mut [f64]) {
    for (out, m) in y.iter_mut().zip(measurements) {
        *out = m
            .quantity
            .evaluate(&t.mu[m.element + 1], &t.cov[m.element + 1])
            - m.offset;
    }
}

/// Reverse sweep from ȳ. `keys[e]` lists the keys of element e whose cotangents are wanted, in
/// the order they are written to `key_bars[e]`. Returns the incoming beam's (μ̄, C̄).
pub fn reverse(
    lattice: &Lattice,
    t: &Tracked,
    y_bar: &[f64],
    keys: &[Vec<Key>],
    key_bars: &mut [Vec<f64>],
) -> Result<(Vec7, Map7)> {
    reverse_with_energy(lattice, t, y_bar, keys, key_bars).map(|(mu, cov, _)| (mu, cov))
}

/// [`reverse`], and the cotangent Ē of the reference energy at the entrance of the line (the
/// derivative with respect to the `beam.energy_ev` path): what is left of the energy cotangent
/// once the sweep has passed element 0.
pub fn reverse_with_energy(
    lattice: &Lattice,
    t: &Tracked,
    y_bar: &[f64],
    keys: &[Vec<Key>],
    key_bars: &mut [Vec<f64>],
) -> Result<(Vec7, Map7, f64)> {
    let count = t.mu.len() - 1;
    let mut mu_bar = Vec7::zeros();
    let mut cov_bar = Map7::zeros();
    let mut energy_bar = 0.0;
    for bars in key_bars.iter_mut() {
        bars.fill(0.0);
    }
    for e in (0..count).rev() {
        for (i, m) in lattice.measurements.iter().enumerate() {
            if m.element != e || y_bar[i] == 0.0 {
                continue;
            }
            let g = y_bar[i];
            match m.quantity {
                Quantity::Sigma(j) => {
                    let sigma = t.cov[e + 1][(j, j)].sqrt();
                    if sigma.is_nan() || sigma <= 0.0 {
                        return Err(Error::Numerical(format!(
                            "beamline: measurement {i} is a beam size of {sigma}: its derivative is infinite"
                        )));
                    }
                    cov_bar[(j, j)] += 0.5 * g / sigma;
                }
                Quantity::Mu(j) => mu_bar[j] += g,
                Quantity::Cov(j, k) => {
                    cov_bar[(j, k)] += 0.5 * g;
                    cov_bar[(k, j)] += 0.5 * g;
                }
            }
        }
        let element = &lattice.elements[e].element;
        if element.is_identity() {
            continue;
        }
        let (mu, cov, rel) = (&t.mu[e], &t.cov[e], &t.rel[e]);
        let optics = element.optics();
        let r = optics.map(rel);
        // Cotangents of the cavity's overwritten outputs go to its jet inputs.
        let mut direct = [0.0; 10];
        if let Some(c) = active_cavity(element) {
            let k = corrections(c, rel, mu, cov);
            let h_bar = cov_bar[(4, 4)] + cov_bar[(4, 5)] + cov_bar[(5, 4)];
            for (i, d) in direct.iter_mut().enumerate() {
                *d = mu_bar[5] * k.mu_p.g[i]
                    + mu_bar[4] * k.mu_tau_gain.g[i]
                    + h_bar * k.cov_tau.g[i]
                    + energy_bar * k.energy_out.g[i];
            }
            let c55_bar = cov_bar[(5, 5)];
            mu_bar[5] = 0.0;
            for (i, j) in [(4, 4), (4, 5), (5, 4), (5, 5)] {
                cov_bar[(i, j)] = 0.0;
            }
            // E' = E + ΔE: the energy cotangent travels through energy_out's gradient.
            energy_bar = 0.0;
            // C55' = C55.
            direct[cavity::COV_P_P] += c55_bar;
        }
        let r_bar = 2.0 * cov_bar * r * cov + mu_bar * mu.transpose();
        for (key, bar) in keys[e].iter().zip(key_bars[e].iter_mut()) {
            *bar = optics.map_vjp(rel, &r_bar, *key);
        }
        energy_bar += r_bar.dot(&optics.map_energy_derivative(rel));
        mu_bar = r.transpose() * mu_bar;
        cov_bar = r.transpose() * cov_bar * r;
        cov_bar = 0.5 * (cov_bar + cov_bar.transpose());
        if active_cavity(element).is_some() {
            energy_bar += direct[cavity::ENERGY];
            for (key, bar) in keys[e].iter().zip(key_bars[e].iter_mut()) {
                *bar += direct[cavity::key_input(*key)];
            }
            mu_bar[4] += direct[cavity::MU_TAU];
            mu_bar[5] += direct[cavity::MU_P];
            cov_bar[(4, 4)] += direct[cavity::COV_TAU_TAU];
            cov_bar[(4, 5)] += 0.5 * direct[cavity::COV_TAU_P];
            cov_bar[(5, 4)] += 0.5 * direct[cavity::COV_TAU_P];
            cov_bar[(5, 5)] += direct[cavity::COV_P_P];
        }
    }
    Ok((mu_bar, cov_bar, energy_bar))
}

/// Forward-mode sweep: ẏ from each element's key tangents `dots[e]` (pairs key, k̇) and the
/// incoming beam's tangent.
pub fn tangent(
    lattice: &Lattice,
    t: &Tracked,
    dots: &[Vec<(Key, f64)>],
    beam_dot: &(Vec7, Map7),
    y_dot: &mut [f64],
) {
    tangent_with_energy(lattice, t, dots, beam_dot, 0.0, y_dot)
}

/// [`tangent`] with the tangent Ė of the reference energy at the entrance of the line (the
/// `beam.energy_ev` path's).
pub fn tangent_with_energy(
    lattice: &Lattice,
    t: &Tracked,
    dots: &[Vec<(Key, f64)>],
    beam_dot: &(Vec7, Map7),
    energy_dot: f64,
    y_dot: &mut [f64],
) {
    let at_exit = tangent_states_from(lattice, t, dots, beam_dot, energy_dot);
    for (out, m) in y_dot.iter_mut().zip(&lattice.measurements) {
        let (mu_d, cov_d, _) = &at_exit[m.element];
        let cov = &t.cov[m.element + 1];
        *out = match m.quantity {
            Quantity::Sigma(j) => 0.5 * cov_d[(j, j)] / cov[(j, j)].sqrt(),
            Quantity::Mu(j) => mu_d[j],
            Quantity::Cov(j, k) => cov_d[(j, k)],
        };
    }
}

/// The tangents (μ̇, Ċ, Ė) at the exit of every tracked element.
pub fn tangent_states(
    lattice: &Lattice,
    t: &Tracked,
    dots: &[Vec<(Key, f64)>],
    beam_dot: &(Vec7, Map7),
) -> Vec<(Vec7, Map7, f64)> {
    tangent_states_from(lattice, t, dots, beam_dot, 0.0)
}

/// [`tangent_states`] from an entrance energy tangent `energy_dot`.
pub fn tangent_states_from(
    lattice: &Lattice,
    t: &Tracked,
    dots: &[Vec<(Key, f64)>],
    beam_dot: &(Vec7, Map7),
    energy_dot: f64,
) -> Vec<(Vec7, Map7, f64)> {
    let count = t.mu.len() - 1;
    let (mut mu_dot, mut cov_dot) = *beam_dot;
    let mut energy_dot = energy_dot;
    let mut at_exit: Vec<(Vec7, Map7, f64)> = Vec::with_capacity(count);
    for e in 0..count {
        let element = &lattice.elements[e].element;
        if !element.is_identity() {
            let (mu, cov, rel) = (&t.mu[e], &t.cov[e], &t.rel[e]);
            let optics = element.optics();
            let r = optics.map(rel);
            let mut r_dot = optics.map_jvp(rel, &dots[e]);
            if energy_dot != 0.0 {
                r_dot += optics.map_energy_derivative(rel) * energy_dot;
            }
            let mut mu1 = r * mu_dot + r_dot * mu;
            let cross = r_dot * cov * r.transpose();
            let mut cov1 = r * cov_dot * r.transpose() + cross + cross.transpose();
            if let Some(c) = active_cavity(element) {
                let k = corrections(c, rel, mu, cov);
                let mut x = [0.0; 10];
                x[cavity::ENERGY] = energy_dot;
                for &(key, dot) in &dots[e] {
                    x[cavity::key_input(key)] += dot;
                }
                x[cavity::MU_TAU] = mu_dot[4];
                x[cavity::MU_P] = mu_dot[5];
                x[cavity::COV_TAU_TAU] = cov_dot[(4, 4)];
                x[cavity::COV_TAU_P] = 0.5 * (cov_dot[(4, 5)] + cov_dot[(5, 4)]);
                x[cavity::COV_P_P] = cov_dot[(5, 5)];
                let along = |g: &[f64; 10]| g.iter().zip(&x).map(|(a, b)| a * b).sum::<f64>();
                mu1[5] = along(&k.mu_p.g);
                mu1[4] += along(&k.mu_tau_gain.g);
                let h = along(&k.cov_tau.g);
                cov1[(5, 5)] = cov_dot[(5, 5)];
                cov1[(4, 4)] = h;
                cov1[(4, 5)] = h;
                cov1[(5, 4)] = h;
                energy_dot = along(&k.energy_out.g);
            }
            mu_dot = mu1;
            cov_dot = cov1;
        }
        at_exit.push((mu_dot, cov_dot, energy_dot));
    }
    at_exit
}
