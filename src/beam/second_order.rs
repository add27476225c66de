//! The beamline's second-order rule (issue 12): forward-over-reverse through the moment
//! propagation, hand-derived. With φ(z) = ⟨c, h(z)⟩ for the outputs' cotangent c, it returns the
//! Hessian-vector product ∇²φ · t = ∇_z ⟨c, ∂h(z)·t⟩ — the derivative of the VJP along t — which is
//! what [`crate::core::plant::Plant::step_jvp_vjp`] asks for.
//!
//! The propagation is the plain element-by-element one of [`super::lattice::Lattice::track`],
//! with each run of fixed elements multiplied once ([`Chain`]): per item with map R and incoming
//! moments (μ, Σ), μ' = R μ, Σ' = R Σ Rᵀ. Its reverse (the VJP) is
//!
//!     R̄ = μ̄' μᵀ + (Σ̄' + Σ̄'ᵀ) R Σ,    μ̄ = Rᵀ μ̄',    Σ̄ = Rᵀ Σ̄' R,    k̄ = ⟨R̄, ∂R/∂k⟩,
//!
//! and this rule is that reverse sweep's tangent along t (a dot is d/dε at z + ε t):
//!
//!     Ṙ = Σ_k ṫ_k ∂R/∂k,   μ̇' = Ṙ μ + R μ̇,   Σ̇' = Ṙ Σ Rᵀ + R Σ̇ Rᵀ + R Σ Ṙᵀ      (forward)
//!     μ̄̇ = Ṙᵀ μ̄' + Rᵀ μ̄̇',   Σ̄̇ = Ṙᵀ Σ̄' R + Rᵀ Σ̄̇' R + Rᵀ Σ̄' Ṙ                     (reverse)
//!     R̄̇ = μ̄̇' μᵀ + μ̄' μ̇ᵀ + (Σ̄̇' + Σ̄̇'ᵀ) R Σ + (Σ̄' + Σ̄'ᵀ)(Ṙ Σ + R Σ̇)
//!     k̄̇ = ⟨R̄̇, ∂R/∂k⟩ + Σ_b ṫ_b ⟨R̄, ∂²R/∂k∂b⟩.
//!
//! The last term is the only one that needs an element's second derivative, and only where the
//! tangent moves that element's keys ([`super::optics::Optics::map_second_derivative`]). A read
//! σ = √Σ_ii seeds Σ̄_ii += c/(2σ) and Σ̄̇_ii += −c Σ̇_ii/(4σ³); centroids and covariances are
//! linear reads. The incoming beam's keys close the sweep with the tangent of
//! [`super::moments::beam_moments_vjp`] (σ̄ = 2σ Σ̄_ii gives σ̄̇ = 2σ̇ Σ̄_ii + 2σ Σ̄̇_ii).

use super::lattice::Lattice;
use super::{Map7, Vec7};

/// The propagation as the second-order rule walks it.
#[derive(Debug, Clone)]
pub(crate) enum Item {
    /// A run of fixed elements, multiplied once (its index in [`Chain::fixed`]).
    Fixed(usize),
    /// The element of varied-key slot `slot`.
    Varied(usize),
    /// The measurements read at this point (indices into the lattice's measurements).
    Read(Vec<usize>),
}

/// The lattice as fixed runs, varied elements and read-out points, in beam order.
#[derive(Debug, Clone)]
pub(crate) struct Chain {
    items: Vec<Item>,
    fixed: Vec<Map7>,
}

impl Chain {
    /// `slot_of[e]`: the varied-key slot of element e, if any. The fixed elements' maps are taken
    /// at the lattice's current values (they never change).
    pub(crate) fn new(lattice: &Lattice, slot_of: &[Option<usize>]) -> Chain {
        let mut items = vec![];
        let mut fixed = vec![];
        let mut run: Option<Map7> = None;
        for (e, named) in lattice.elements.iter().enumerate() {
            if let Some(slot) = slot_of[e] {
                if let Some(m) = run.take() {
                    items.push(Item::Fixed(fixed.len()));
                    fixed.push(m);
                }
                items.push(Item::Varied(slot));
            } else {
                let r = named.element.optics().map(&lattice.rel);
                run = Some(run.map_or(r, |m| r * m));
            }
            let read: Vec<usize> = (0..lattice.measurements.len())
                .filter(|&m| lattice.measurements[m].element == e)
                .collect();
            if !read.is_empty() {
                if let Some(m) = run.take() {
                    items.push(Item::Fixed(fixed.len()));
                    fixed.push(m);
                }
                items.push(Item::Read(read));
            }
        }
        Chain { items, fixed }
    }
}

/// One varied element at this call: its map, its keys' derivatives ∂R/∂k, and Ṙ with the
/// second-order maps Σ_b ṫ_b ∂²R/∂k∂b per key (`None` where the tangent leaves the element alone).
pub(crate) struct VariedMaps {
    pub map: Map7,
    pub derivatives: Vec<Map7>,
    pub tangent: Option<(Map7, Vec<Map7>)>,
}

/// What the sweep returns: per varied slot and key k̄̇ (in slot order), and the incoming beam's
/// (μ̄, Σ̄) and their tangents (μ̄̇, Σ̄̇) for the beam keys.
pub(crate) struct SecondOrderResult {
    pub key_bar_dots: Vec<Vec<f64>>,
    pub beam_bar: (Vec7, Map7),
    pub beam_bar_dot: (Vec7, Map7),
}

/// ∇²⟨c, h⟩ · t through the chain (module docs). `beam` and `beam_dot` are the incoming (μ, Σ)
/// and their tangent; `c` the outputs' cotangent.
pub(crate) fn hessian_vector(
    chain: &Chain,
    lattice: &Lattice,
    varied: &[VariedMaps],
    beam: (Vec7, Map7),
    beam_dot: (Vec7, Map7),
    c: &[f64],
) -> SecondOrderResult {
    // Forward: the moments and their tangents entering every item.
    let n = chain.items.len();
    let mut entering = Vec::with_capacity(n);
    let (mut mu, mut cov) = beam;
    let (mut mu_dot, mut cov_dot) = beam_dot;
    for item in &chain.items {
        entering.push((mu, cov, mu_dot, cov_dot));
        let (r, r_dot) = match item {
            Item::Read(_) => continue,
            Item::Fixed(f) => (&chain.fixed[*f], None),
            Item::Varied(s) => (&varied[*s].map, varied[*s].tangent.as_ref().map(|t| &t.0)),
        };
        let r_cov = r * cov;
        let mut next_cov_dot = r * cov_dot * r.transpose();
        let mut next_mu_dot = r * mu_dot;
        if let Some(rd) = r_dot {
            let rd_cov_rt = rd * r_cov.transpose();
            next_cov_dot += rd_cov_rt + rd_cov_rt.transpose();
            next_mu_dot += rd * mu;
        }
        mu = r * mu;
        cov = r_cov * r.transpose();
        mu_dot = next_mu_dot;
        cov_dot = next_cov_dot;
    }
    // Reverse, with its tangent.
    let mut key_bar_dots: Vec<Vec<f64>> = varied
        .iter()
        .map(|v| vec![0.0; v.derivatives.len()])
        .collect();
    let (mut mu_bar, mut cov_bar) = (Vec7::zeros(), Map7::zeros());
    let (mut mu_bar_dot, mut cov_bar_dot) = (Vec7::zeros(), Map7::zeros());
    for (item, &(mu, cov, mu_dot, cov_dot)) in chain.items.iter().zip(&entering).rev() {
        let (r, slot) = match item {
            Item::Read(reads) => {
                // The moments at a read-out point are those entering the next item, which are
                // those this (identity) item saw.
                for &m in reads {
                    seed(
                        lattice,
                        m,
                        c[m],
                        &cov,
                        &cov_dot,
                        &mut mu_bar,
                        &mut cov_bar,
                        &mut cov_bar_dot,
                    );
                }
                continue;
            }
            Item::Fixed(f) => (&chain.fixed[*f], None),
            Item::Varied(s) => (&varied[*s].map, Some(*s)),
        };
        let r_dot = slot.and_then(|s| varied[s].tangent.as_ref().map(|t| &t.0));
        if let Some(s) = slot {
            let sym_bar = cov_bar + cov_bar.transpose();
            let sym_bar_dot = cov_bar_dot + cov_bar_dot.transpose();
            let r_cov = r * cov;
            let mut r_bar_dot =
                mu_bar_dot * mu.transpose() + mu_bar * mu_dot.transpose() + sym_bar_dot * r_cov;
            let mut inner = r * cov_dot;
            if let Some(rd) = r_dot {
                inner += rd * cov;
            }
            r_bar_dot += sym_bar * inner;
            let v = &varied[s];
            let r_bar = v
                .tangent
                .as_ref()
                .map(|_| mu_bar * mu.transpose() + sym_bar * r_cov);
            for (k, d) in v.derivatives.iter().enumerate() {
                let mut value = r_bar_dot.dot(d);
                if let (Some((_, second)), Some(rb)) = (&v.tangent, &r_bar) {
                    value += rb.dot(&second[k]);
                }
                key_bar_dots[s][k] = value;
            }
        }
        let rt = r.transpose();
        let mut next_mu_bar_dot = rt * mu_bar_dot;
        let mut next_cov_bar_dot = rt * cov_bar_dot * r;
        if let Some(rd) = r_dot {
            next_mu_bar_dot += rd.transpose() * mu_bar;
            let a = rd.transpose() * cov_bar * r;
            next_cov_bar_dot += a + rt * cov_bar * rd;
        }
        mu_bar = rt * mu_bar;
        cov_bar = rt * cov_bar * r;
        mu_bar_dot = next_mu_bar_dot;
        cov_bar_dot = next_cov_bar_dot;
    }
    SecondOrderResult {
        key_bar_dots,
        beam_bar: (mu_bar, cov_bar),
        beam_bar_dot: (mu_bar_dot, cov_bar_dot),
    }
}

/// A measurement's cotangent into (μ̄, Σ̄) and Σ̄̇ (a centroid or covariance read is linear: no
/// tangent).
#[allow(clippy::too_many_arguments)]
fn seed(
    lattice: &Lattice,
    m: usize,
    c: f64,
    cov: &Map7,
    cov_dot: &Map7,
    mu_bar: &mut Vec7,
    cov_bar: &mut Map7,
    cov_bar_dot: &mut Map7,
) {
    use super::lattice::Quantity;
    match lattice.measurements[m].quantity {
        Quantity::Sigma(i) => {
            let sigma = cov[(i, i)].sqrt();
            cov_bar[(i, i)] += c / (2.0 * sigma);
            cov_bar_dot[(i, i)] -= c * cov_dot[(i, i)] / (4.0 * sigma * sigma * sigma);
        }
        Quantity::Mu(i) => mu_bar[i] += c,
        Quantity::Cov(i, j) => cov_bar[(i, j)] += c,
    }
}
