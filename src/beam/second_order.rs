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
//!
//! As the engine, the sweep drops τ (τ feeds only τ and is never read; `custom_map` enforces it
//! for a user's map): each map is carried as its 5×5 block A on (x, px, y, py, p) and its affine
//! column b, μ' = A μ + b, Σ' = A Σ Aᵀ, so R̄ = (Ā, b̄ = μ̄') and k̄ = ⟨Ā, ∂A/∂k⟩ + ⟨b̄, ∂b/∂k⟩
//! (5×5 products: 125 multiply-adds instead of 343).

use super::lattice::{Lattice, Quantity};
use super::{Map7, Vec7};

type Map5 = nalgebra::SMatrix<f64, 5, 5>;
type Vec5 = nalgebra::SVector<f64, 5>;

/// The phase-space indices the sweep carries: x, px, y, py, p (τ and the constant dropped).
const KEPT: [usize; 5] = [0, 1, 2, 3, 5];

/// A 7×7 affine map as (A, b): its block on [`KEPT`] and its affine column there.
#[derive(Debug, Clone, Copy)]
struct Affine {
    a: Map5,
    b: Vec5,
}

impl Affine {
    fn of(r: &Map7) -> Affine {
        Affine {
            a: Map5::from_fn(|i, j| r[(KEPT[i], KEPT[j])]),
            b: Vec5::from_fn(|i, _| r[(KEPT[i], 6)]),
        }
    }

    /// ⟨(Ā, b̄), self⟩.
    fn dot(&self, a_bar: &Map5, b_bar: &Vec5) -> f64 {
        a_bar.dot(&self.a) + b_bar.dot(&self.b)
    }
}

/// The propagation as the second-order rule walks it.
#[derive(Debug, Clone)]
enum Item {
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
    fixed: Vec<Affine>,
}

impl Chain {
    /// `slot_of[e]`: the varied-key slot of element e, if any. The fixed elements' maps are taken
    /// at the lattice's current values (they never change).
    pub(crate) fn new(lattice: &Lattice, slot_of: &[Option<usize>]) -> Chain {
        let mut items = vec![];
        let mut fixed = vec![];
        let mut run: Option<Map7> = None;
        let mut flush = |run: &mut Option<Map7>, items: &mut Vec<Item>| {
            if let Some(m) = run.take() {
                items.push(Item::Fixed(fixed.len()));
                fixed.push(Affine::of(&m));
            }
        };
        for (e, named) in lattice.elements.iter().enumerate() {
            if let Some(slot) = slot_of[e] {
                flush(&mut run, &mut items);
                items.push(Item::Varied(slot));
            } else {
                let r = named.element.optics().map(&lattice.rel);
                run = Some(run.map_or(r, |m| r * m));
            }
            let read: Vec<usize> = (0..lattice.measurements.len())
                .filter(|&m| lattice.measurements[m].element == e)
                .collect();
            if !read.is_empty() {
                flush(&mut run, &mut items);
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

/// [`VariedMaps`] on the kept indices.
struct Varied {
    map: Affine,
    derivatives: Vec<Affine>,
    tangent: Option<(Affine, Vec<Affine>)>,
}

/// What the sweep returns: per varied slot and key k̄̇ (in slot order), and the incoming beam's
/// (μ̄, Σ̄) and their tangents (μ̄̇, Σ̄̇) for the beam keys (zero on τ, which no output reads).
pub(crate) struct SecondOrderResult {
    pub key_bar_dots: Vec<Vec<f64>>,
    pub beam_bar: (Vec7, Map7),
    pub beam_bar_dot: (Vec7, Map7),
}

fn kept_vector(v: &Vec7) -> Vec5 {
    Vec5::from_fn(|i, _| v[KEPT[i]])
}

fn kept_matrix(m: &Map7) -> Map5 {
    Map5::from_fn(|i, j| m[(KEPT[i], KEPT[j])])
}

fn full_vector(v: &Vec5) -> Vec7 {
    let mut out = Vec7::zeros();
    for (i, &k) in KEPT.iter().enumerate() {
        out[k] = v[i];
    }
    out
}

fn full_matrix(m: &Map5) -> Map7 {
    let mut out = Map7::zeros();
    for (i, &k) in KEPT.iter().enumerate() {
        for (j, &l) in KEPT.iter().enumerate() {
            out[(k, l)] = m[(i, j)];
        }
    }
    out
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
    let varied: Vec<Varied> = varied
        .iter()
        .map(|v| Varied {
            map: Affine::of(&v.map),
            derivatives: v.derivatives.iter().map(Affine::of).collect(),
            tangent: v.tangent.as_ref().map(|(r_dot, second)| {
                (Affine::of(r_dot), second.iter().map(Affine::of).collect())
            }),
        })
        .collect();
    let map_of = |item: &Item| -> Option<(&Affine, Option<usize>)> {
        match item {
            Item::Read(_) => None,
            Item::Fixed(f) => Some((&chain.fixed[*f], None)),
            Item::Varied(s) => Some((&varied[*s].map, Some(*s))),
        }
    };
    // Forward: the moments and their tangents entering every item.
    let mut entering = Vec::with_capacity(chain.items.len());
    let (mut mu, mut cov) = (kept_vector(&beam.0), kept_matrix(&beam.1));
    let (mut mu_dot, mut cov_dot) = (kept_vector(&beam_dot.0), kept_matrix(&beam_dot.1));
    for item in &chain.items {
        entering.push((mu, cov, mu_dot, cov_dot));
        let Some((r, slot)) = map_of(item) else {
            continue;
        };
        let r_dot = slot.and_then(|s| varied[s].tangent.as_ref().map(|t| &t.0));
        let a_cov = r.a * cov;
        let mut next_cov_dot = r.a * cov_dot * r.a.transpose();
        let mut next_mu_dot = r.a * mu_dot;
        if let Some(rd) = r_dot {
            let rd_cov_at = rd.a * a_cov.transpose();
            next_cov_dot += rd_cov_at + rd_cov_at.transpose();
            next_mu_dot += rd.a * mu + rd.b;
        }
        mu = r.a * mu + r.b;
        cov = a_cov * r.a.transpose();
        mu_dot = next_mu_dot;
        cov_dot = next_cov_dot;
    }
    // Reverse, with its tangent.
    let mut key_bar_dots: Vec<Vec<f64>> = varied
        .iter()
        .map(|v| vec![0.0; v.derivatives.len()])
        .collect();
    let (mut mu_bar, mut cov_bar) = (Vec5::zeros(), Map5::zeros());
    let (mut mu_bar_dot, mut cov_bar_dot) = (Vec5::zeros(), Map5::zeros());
    for (item, &(mu, cov, mu_dot, cov_dot)) in chain.items.iter().zip(&entering).rev() {
        let Some((r, slot)) = map_of(item) else {
            if let Item::Read(reads) = item {
                // A read-out point is an identity item: the moments entering it are those read.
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
            }
            continue;
        };
        let r_dot = slot.and_then(|s| varied[s].tangent.as_ref().map(|t| &t.0));
        if let Some(s) = slot {
            let v = &varied[s];
            let sym_bar = cov_bar + cov_bar.transpose();
            let sym_bar_dot = cov_bar_dot + cov_bar_dot.transpose();
            let a_cov = r.a * cov;
            // (Ā̇, b̄̇); b̄ = μ̄' so b̄̇ = μ̄̇'.
            let mut inner = r.a * cov_dot;
            if let Some(rd) = r_dot {
                inner += rd.a * cov;
            }
            let a_bar_dot = mu_bar_dot * mu.transpose()
                + mu_bar * mu_dot.transpose()
                + sym_bar_dot * a_cov
                + sym_bar * inner;
            let a_bar = v
                .tangent
                .as_ref()
                .map(|_| mu_bar * mu.transpose() + sym_bar * a_cov);
            for (k, d) in v.derivatives.iter().enumerate() {
                let mut value = d.dot(&a_bar_dot, &mu_bar_dot);
                if let (Some((_, second)), Some(a_bar)) = (&v.tangent, &a_bar) {
                    value += second[k].dot(a_bar, &mu_bar);
                }
                key_bar_dots[s][k] = value;
            }
        }
        let at = r.a.transpose();
        let mut next_mu_bar_dot = at * mu_bar_dot;
        let mut next_cov_bar_dot = at * cov_bar_dot * r.a;
        if let Some(rd) = r_dot {
            next_mu_bar_dot += rd.a.transpose() * mu_bar;
            let bar_a = cov_bar * r.a;
            next_cov_bar_dot += rd.a.transpose() * bar_a + at * cov_bar * rd.a;
        }
        mu_bar = at * mu_bar;
        cov_bar = at * cov_bar * r.a;
        mu_bar_dot = next_mu_bar_dot;
        cov_bar_dot = next_cov_bar_dot;
    }
    SecondOrderResult {
        key_bar_dots,
        beam_bar: (full_vector(&mu_bar), full_matrix(&cov_bar)),
        beam_bar_dot: (full_vector(&mu_bar_dot), full_matrix(&cov_bar_dot)),
    }
}

/// A measurement's cotangent into (μ̄, Σ̄) and Σ̄̇ (a centroid or covariance read is linear: no
/// tangent). Read quantities index x, px, y, py: the first four kept indices.
#[allow(clippy::too_many_arguments)]
fn seed(
    lattice: &Lattice,
    m: usize,
    c: f64,
    cov: &Map5,
    cov_dot: &Map5,
    mu_bar: &mut Vec5,
    cov_bar: &mut Map5,
    cov_bar_dot: &mut Map5,
) {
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
