//! The incoming particles of a particle-beam plant as a differentiable function of the beam keys:
//! x = μ + L z, with z fixed standard normal samples (seeded, drawn once) and L the Cholesky
//! factor of the beam's 6×6 covariance Σ = L Lᵀ. Holding z fixed makes every particle a smooth
//! function of (μ, Σ) — the reparameterisation of the moment beam — so gradients with respect to
//! `beam.*` keys flow through L:
//!
//!     forward   L̇ = L Φ(L⁻¹ Σ̇ L⁻ᵀ)
//!     reverse   Σ̄ = sym(L⁻ᵀ Φ(Lᵀ L̄) L⁻¹)
//!
//! with Φ the lower triangle with its diagonal halved and sym(A) = (A + Aᵀ)/2 (Murray 2016,
//! "Differentiation of the Cholesky decomposition", eqs. 7 and 10; Σ̇ is symmetric, so only the
//! symmetric part of Σ̄ pairs with it).
//!
//! The samples come from SplitMix64 + Box–Muller, drawn sequentially: the same seed gives the
//! same particles on every machine and thread count.

use nalgebra::{SMatrix, SVector};

use super::Particle;
use crate::beam::{Map7, Vec7};

/// A 6×6 block (Σ, L and their tangents/cotangents).
pub type Mat6 = SMatrix<f64, 6, 6>;
/// One particle's standard normal sample z.
pub type Normal6 = [f64; 6];

/// `n` samples z (6 standard normals each, in coordinate order) from `seed`.
pub fn standard_normals(n: usize, seed: u64) -> Vec<Normal6> {
    let mut rng = SplitMix64(seed);
    (0..n)
        .map(|_| std::array::from_fn(|_| rng.normal()))
        .collect()
}

/// The 6×6 block of a 7×7 moment matrix (rows/columns 0..6).
pub fn block(cov: &Map7) -> Mat6 {
    cov.fixed_view::<6, 6>(0, 0).into_owned()
}

/// L with Σ = L Lᵀ, or `None` when Σ is not positive definite.
pub fn cholesky(cov: &Mat6) -> Option<Mat6> {
    cov.cholesky().map(|c| c.l())
}

/// x = μ + L z per sample (the affine coordinate 1 appended).
pub fn sample(mu: &Vec7, l: &Mat6, normals: &[Normal6]) -> Vec<Particle> {
    normals
        .iter()
        .map(|z| {
            let x = l * SVector::<f64, 6>::from_column_slice(z);
            let mut p = [0.0; 7];
            for k in 0..6 {
                p[k] = mu[k] + x[k];
            }
            p[6] = 1.0;
            p
        })
        .collect()
}

/// Tangents ẋ = μ̇ + L̇ z (the affine coordinate's tangent 0).
pub fn sample_jvp(mu_dot: &Vec7, l_dot: &Mat6, normals: &[Normal6]) -> Vec<Particle> {
    sample(mu_dot, l_dot, normals)
        .into_iter()
        .map(|mut p| {
            p[6] = 0.0;
            p
        })
        .collect()
}

/// Reverse rule of [`sample`]: (μ̄, L̄) = (Σₙ x̄ₙ, Σₙ x̄ₙ zₙᵀ), L̄ kept on the lower triangle (L has
/// no other entries). μ̄[6] is 0: the affine coordinate is no function of μ.
pub fn sample_vjp(normals: &[Normal6], bar: &[Particle]) -> (Vec7, Mat6) {
    let mut mu_bar = Vec7::zeros();
    let mut l_bar = Mat6::zeros();
    for (z, b) in normals.iter().zip(bar) {
        for i in 0..6 {
            mu_bar[i] += b[i];
            for j in 0..=i {
                l_bar[(i, j)] += b[i] * z[j];
            }
        }
    }
    (mu_bar, l_bar)
}

/// Φ: the lower triangle, diagonal halved.
fn phi(a: &Mat6) -> Mat6 {
    Mat6::from_fn(|i, j| match i.cmp(&j) {
        std::cmp::Ordering::Greater => a[(i, j)],
        std::cmp::Ordering::Equal => 0.5 * a[(i, j)],
        std::cmp::Ordering::Less => 0.0,
    })
}

/// L̇ = L Φ(L⁻¹ Σ̇ L⁻ᵀ) for a symmetric Σ̇.
pub fn cholesky_jvp(l: &Mat6, cov_dot: &Mat6) -> Mat6 {
    // A = L⁻¹ Σ̇; S = A L⁻ᵀ = (L⁻¹ Aᵀ)ᵀ.
    let a = l
        .solve_lower_triangular(cov_dot)
        .expect("L has a non-zero diagonal");
    let s = l
        .solve_lower_triangular(&a.transpose())
        .expect("L has a non-zero diagonal")
        .transpose();
    l * phi(&s)
}

/// Σ̄ = sym(L⁻ᵀ Φ(Lᵀ L̄) L⁻¹): the symmetric cotangent of Σ (full-matrix convention, as
/// [`crate::beam::moments::beam_moments_vjp`] reads it).
pub fn cholesky_vjp(l: &Mat6, l_bar: &Mat6) -> Mat6 {
    let p = phi(&(l.transpose() * l_bar));
    // X = L⁻ᵀ P; Σ̄ = X L⁻¹ = (L⁻ᵀ Xᵀ)ᵀ.
    let x = l
        .tr_solve_lower_triangular(&p)
        .expect("L has a non-zero diagonal");
    let s = l
        .tr_solve_lower_triangular(&x.transpose())
        .expect("L has a non-zero diagonal")
        .transpose();
    (s + s.transpose()) * 0.5
}

/// SplitMix64 (Steele, Lea, Flood 2014): a small, well-mixed, seedable generator.
struct SplitMix64(u64);

impl SplitMix64 {
    fn next_u64(&mut self) -> u64 {
        self.0 = self.0.wrapping_add(0x9E37_79B9_7F4A_7C15);
        let mut z = self.0;
        z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
        z ^ (z >> 31)
    }

    /// Uniform on (0, 1]: 53 random bits, never 0 (the log below).
    fn uniform(&mut self) -> f64 {
        ((self.next_u64() >> 11) + 1) as f64 * (1.0 / (1u64 << 53) as f64)
    }

    /// Standard normal (Box–Muller, the cosine branch only: simple, and speed is irrelevant here).
    fn normal(&mut self) -> f64 {
        let r = (-2.0 * self.uniform().ln()).sqrt();
        r * (2.0 * std::f64::consts::PI * self.uniform()).cos()
    }
}
