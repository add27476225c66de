//! Tracking through a first-order (7×7 affine) map, and its reverse rule:
//!
//!     forward   x'ₙ = R xₙ
//!     reverse   x̄ₙ = Rᵀ x̄'ₙ,   R̄ = Σₙ x̄'ₙ xₙᵀ
//!
//! Rayon splits the particles into fixed chunks of [`CHUNK`]; R̄ is summed per chunk and the chunk
//! sums are added in chunk order, so results are bit-identical whatever the thread count.

use rayon::prelude::*;

use super::{Particle, CHUNK};
use crate::beam::Map7;

/// x'ₙ = R xₙ in place.
pub fn track_linear(r: &Map7, particles: &mut [Particle]) {
    particles.par_chunks_mut(CHUNK).for_each(|chunk| {
        for p in chunk {
            *p = apply(r, p);
        }
    });
}

/// R x for one particle (row 6 of R is (0, …, 0, 1), so x[6] stays 1).
#[inline]
pub fn apply(r: &Map7, x: &Particle) -> Particle {
    let mut y = [0.0; 7];
    for (i, yi) in y.iter_mut().enumerate() {
        let mut s = 0.0;
        for (j, xj) in x.iter().enumerate() {
            s += r[(i, j)] * xj;
        }
        *yi = s;
    }
    y
}

/// Reverse rule of [`track_linear`]: given the particles *entering* the map and the cotangents of
/// the exiting ones, overwrites `bar` with the cotangents of the entering particles and returns R̄.
pub fn track_linear_vjp(r: &Map7, entering: &[Particle], bar: &mut [Particle]) -> Map7 {
    assert_eq!(entering.len(), bar.len());
    let partial: Vec<Map7> = entering
        .par_chunks(CHUNK)
        .zip(bar.par_chunks_mut(CHUNK))
        .map(|(xs, bars)| {
            let mut r_bar = [[0.0f64; 7]; 7];
            for (x, b) in xs.iter().zip(bars.iter_mut()) {
                for (i, row) in r_bar.iter_mut().enumerate() {
                    let bi = b[i];
                    for (j, v) in row.iter_mut().enumerate() {
                        *v += bi * x[j];
                    }
                }
                let mut back = [0.0; 7];
                for (j, bj) in back.iter_mut().enumerate() {
                    let mut s = 0.0;
                    for (i, bi) in b.iter().enumerate() {
                        s += r[(i, j)] * bi;
                    }
                    *bj = s;
                }
                *b = back;
            }
            Map7::from_fn(|i, j| r_bar[i][j])
        })
        .collect();
    partial.iter().fold(Map7::zeros(), |acc, m| acc + m)
}

/// Forward rule of [`track_linear`]: ẋ'ₙ = R ẋₙ + Ṙ xₙ, with `entering` the particles before the
/// map; overwrites `dot`.
pub fn track_linear_jvp(r: &Map7, r_dot: &Map7, entering: &[Particle], dot: &mut [Particle]) {
    assert_eq!(entering.len(), dot.len());
    dot.par_chunks_mut(CHUNK)
        .zip(entering.par_chunks(CHUNK))
        .for_each(|(dots, xs)| {
            for (d, x) in dots.iter_mut().zip(xs) {
                let a = apply(r, d);
                let b = apply(r_dot, x);
                *d = std::array::from_fn(|i| a[i] + b[i]);
            }
        });
}
