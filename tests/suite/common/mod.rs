//! Shared test helpers: a deterministic generator and random linear plants.
#![allow(dead_code)]

use diffmpc::control::closed_loop::SplitMix64;
use diffmpc::linear::LinearPlant;

/// Deterministic, dependency-free random numbers for tests (the library's own SplitMix64).
pub struct Rng(pub u64);

impl Rng {
    pub fn next_u64(&mut self) -> u64 {
        let mut g = SplitMix64(self.0);
        let v = g.next_u64();
        self.0 = g.0;
        v
    }
    /// Uniform in [lo, hi).
    pub fn uniform(&mut self, lo: f64, hi: f64) -> f64 {
        lo + (hi - lo) * ((self.next_u64() >> 11) as f64 / (1u64 << 53) as f64)
    }
    pub fn vector(&mut self, n: usize, lo: f64, hi: f64) -> Vec<f64> {
        (0..n).map(|_| self.uniform(lo, hi)).collect()
    }
    pub fn gaussian(&mut self) -> f64 {
        let (u1, u2) = (self.uniform(1e-12, 1.0), self.uniform(0.0, 1.0));
        (-2.0 * u1.ln()).sqrt() * (2.0 * std::f64::consts::PI * u2).cos()
    }
}

/// A random stable-ish LTI plant (spectral radius < 1 by scaling) with theta entries in every block.
pub fn random_linear(rng: &mut Rng, nx: usize, nu: usize, ny: usize) -> LinearPlant {
    let mut a = rng.vector(nx * nx, -1.0, 1.0);
    // Row-sum scaling bounds the spectral radius by 0.9.
    let max_row = (0..nx)
        .map(|i| a[i * nx..(i + 1) * nx].iter().map(|v| v.abs()).sum::<f64>())
        .fold(0.0, f64::max);
    for v in a.iter_mut() {
        *v *= 0.9 / max_row;
    }
    let b = rng.vector(nx * nu, -1.0, 1.0);
    let c = rng.vector(ny * nx, -1.0, 1.0);
    let d = rng.vector(ny * nu, -0.3, 0.3);
    let d_entry = if ny > 1 { "D.1.0" } else { "D.0.0" };
    let parameters = ["A.0.1", "A.1.1", "B.0.0", "C.0.1", d_entry, "w.1"];
    let plant = LinearPlant::new(a, b, c, d, nx, nu, ny, &parameters).unwrap();
    let x0 = rng.vector(nx, -1.0, 1.0);
    plant.with_initial_state(x0)
}

pub fn dot(a: &[f64], b: &[f64]) -> f64 {
    a.iter().zip(b).map(|(x, y)| x * y).sum()
}

pub fn add_scaled(a: &[f64], t: f64, d: &[f64]) -> Vec<f64> {
    a.iter().zip(d).map(|(x, y)| x + t * y).collect()
}

/// |a − b| / max(|a|, |b|, floor)
pub fn rel_err(a: f64, b: f64, floor: f64) -> f64 {
    (a - b).abs() / a.abs().max(b.abs()).max(floor)
}
