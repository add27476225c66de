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

/// Random LTI blocks (A, B, C, D), row-major, drawn in that order: A scaled so that its largest
/// absolute row sum, and so its spectral radius, is at most `radius`; B, C in [−1, 1], D in
/// [−0.3, 0.3].
pub fn random_stable_blocks(
    rng: &mut Rng,
    nx: usize,
    nu: usize,
    ny: usize,
    radius: f64,
) -> [Vec<f64>; 4] {
    let mut a = rng.vector(nx * nx, -1.0, 1.0);
    let max_row = (0..nx)
        .map(|i| a[i * nx..(i + 1) * nx].iter().map(|v| v.abs()).sum::<f64>())
        .fold(0.0, f64::max);
    for v in a.iter_mut() {
        *v *= radius / max_row;
    }
    let b = rng.vector(nx * nu, -1.0, 1.0);
    let c = rng.vector(ny * nx, -1.0, 1.0);
    let d = rng.vector(ny * nu, -0.3, 0.3);
    [a, b, c, d]
}

/// A random stable-ish LTI plant (spectral radius < 1 by scaling) with theta entries in every block.
pub fn random_linear(rng: &mut Rng, nx: usize, nu: usize, ny: usize) -> LinearPlant {
    let [a, b, c, d] = random_stable_blocks(rng, nx, nu, ny, 0.9);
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

/// A stateless plant's reverse rule against its forward rule at (u, θ): the dot-product identity
/// ⟨ȳ, J ẋ⟩ = ⟨Jᵀ ȳ, ẋ⟩ for ẋ = `x_dot` (u̇ then θ̇) to 1e-12 of Σ |ȳᵢ (J ẋ)ᵢ|, and every entry of
/// Jᵀ ȳ against ⟨ȳ, column⟩ of the JVP `columns` (one per input, then per parameter) to 1e-12 of
/// its own Σ |ȳᵢ columnᵢ|.
pub fn assert_vjp_agrees_with_jvp<P: diffmpc::Plant + ?Sized>(
    plant: &mut P,
    u: &[f64],
    theta: &[f64],
    columns: &[Vec<f64>],
    y_bar: &[f64],
    x_dot: &[f64],
) {
    let dims = plant.dims();
    let (u_dot, theta_dot) = x_dot.split_at(dims.nu);
    let mut jvp = vec![0.0; dims.ny];
    plant
        .step_jvp(&[], u, theta, &[], u_dot, theta_dot, &mut [], &mut jvp)
        .unwrap();
    let (mut u_bar, mut theta_bar) = (vec![0.0; dims.nu], vec![0.0; dims.ntheta]);
    plant
        .step_vjp(
            &[],
            u,
            theta,
            &[],
            y_bar,
            &mut [],
            &mut u_bar,
            &mut theta_bar,
        )
        .unwrap();
    let lhs = dot(y_bar, &jvp);
    let rhs = dot(&u_bar, u_dot) + dot(&theta_bar, theta_dot);
    let magnitude: f64 = y_bar.iter().zip(&jvp).map(|(a, b)| (a * b).abs()).sum();
    assert!(
        (lhs - rhs).abs() <= 1e-12 * magnitude,
        "⟨ȳ, Jẋ⟩ = {lhs:e}, ⟨Jᵀȳ, ẋ⟩ = {rhs:e}"
    );
    let bars: Vec<f64> = u_bar.iter().chain(&theta_bar).copied().collect();
    for (k, column) in columns.iter().enumerate() {
        let row = dot(y_bar, column);
        let scale: f64 = y_bar.iter().zip(column).map(|(a, b)| (a * b).abs()).sum();
        assert!(
            (bars[k] - row).abs() <= 1e-12 * scale.max(f64::MIN_POSITIVE),
            "key {k}: VJP {} vs ⟨ȳ, column⟩ {row}",
            bars[k]
        );
    }
}
