//! The rollout VJP is the exact derivative of the rollout: central differences, second-order
//! Taylor remainder, the VJP/JVP dot-product identity, and checkpointing that changes nothing.

use crate::common;

use common::{add_scaled, dot, random_linear, rel_err, Rng};
use diffmpc::core::checkpoint::MemoryBudget;
use diffmpc::core::rollout::{rollout, rollout_jvp, rollout_vjp, RolloutGradient};
use diffmpc::Plant;

/// A scalar functional of the whole rollout: L = ȳ·y + x̄_n·x_n.
fn functional(
    plant: &mut dyn Plant,
    x0: &[f64],
    u: &[f64],
    theta: &[f64],
    yb: &[f64],
    xb: &[f64],
) -> f64 {
    let t = rollout(plant, x0, u, theta).unwrap();
    dot(&t.y, yb) + dot(&t.x_final, xb)
}

struct Case {
    plant: Box<dyn Plant>,
    x0: Vec<f64>,
    u: Vec<f64>,
    theta: Vec<f64>,
    y_bar: Vec<f64>,
    x_bar: Vec<f64>,
}

impl Case {
    /// The VJP of the rollout with both cotangents (ȳ and x̄_n) under `budget`.
    fn vjp(&mut self, budget: MemoryBudget) -> RolloutGradient {
        rollout_vjp(
            self.plant.as_mut(),
            &self.x0,
            &self.u,
            &self.theta,
            &self.y_bar,
            Some(&self.x_bar),
            budget,
        )
        .unwrap()
    }
}

fn case(seed: u64, steps: usize) -> Case {
    let mut rng = Rng(seed);
    let mut plant = random_linear(&mut rng, 4, 2, 3);
    let dims = plant.dims();
    let x0 = plant.initial_state().unwrap();
    // Perturb theta away from the nominal values so nothing sits at a special point.
    let theta: Vec<f64> = plant
        .nominal_theta()
        .iter()
        .map(|t| t + rng.uniform(-0.1, 0.1))
        .collect();
    Case {
        x0,
        u: rng.vector(steps * dims.nu, -1.0, 1.0),
        theta,
        y_bar: rng.vector(steps * dims.ny, -1.0, 1.0),
        x_bar: rng.vector(dims.nx, -1.0, 1.0),
        plant: Box::new(plant),
    }
}

#[test]
fn rollout_vjp_matches_central_differences_in_every_argument() {
    let mut c = case(11, 12);
    let g = c.vjp(MemoryBudget::StoreAll);
    let h = 1e-6;
    let (yb, xb) = (c.y_bar.clone(), c.x_bar.clone());
    let mut f =
        |x0: &[f64], u: &[f64], th: &[f64]| functional(c.plant.as_mut(), x0, u, th, &yb, &xb);
    for i in 0..c.u.len() {
        let mut up = c.u.clone();
        let mut um = c.u.clone();
        up[i] += h;
        um[i] -= h;
        let fd = (f(&c.x0, &up, &c.theta) - f(&c.x0, &um, &c.theta)) / (2.0 * h);
        // Central differences on a polynomial of low degree: truncation ~h², round-off ~1e-16/h.
        assert!(
            rel_err(fd, g.u_bar[i], 1e-3) < 1e-8,
            "u[{i}]: fd {fd} vjp {}",
            g.u_bar[i]
        );
    }
    for i in 0..c.theta.len() {
        let mut tp = c.theta.clone();
        let mut tm = c.theta.clone();
        tp[i] += h;
        tm[i] -= h;
        let fd = (f(&c.x0, &c.u, &tp) - f(&c.x0, &c.u, &tm)) / (2.0 * h);
        assert!(
            rel_err(fd, g.theta_bar[i], 1e-3) < 1e-7,
            "theta[{i}]: fd {fd} vjp {}",
            g.theta_bar[i]
        );
    }
    for i in 0..c.x0.len() {
        let mut xp = c.x0.clone();
        let mut xm = c.x0.clone();
        xp[i] += h;
        xm[i] -= h;
        let fd = (f(&xp, &c.u, &c.theta) - f(&xm, &c.u, &c.theta)) / (2.0 * h);
        assert!(
            rel_err(fd, g.x0_bar[i], 1e-3) < 1e-8,
            "x0[{i}]: fd {fd} vjp {}",
            g.x0_bar[i]
        );
    }
}

#[test]
fn taylor_remainder_of_the_rollout_shrinks_at_second_order() {
    let mut c = case(12, 10);
    let mut rng = Rng(99);
    let du = rng.vector(c.u.len(), -1.0, 1.0);
    let dth = rng.vector(c.theta.len(), -1.0, 1.0);
    let dx = rng.vector(c.x0.len(), -1.0, 1.0);
    let g = c.vjp(MemoryBudget::StoreAll);
    let slope = dot(&g.u_bar, &du) + dot(&g.theta_bar, &dth) + dot(&g.x0_bar, &dx);
    let f0 = functional(c.plant.as_mut(), &c.x0, &c.u, &c.theta, &c.y_bar, &c.x_bar);
    let mut remainders = vec![];
    for k in 0..4 {
        let eps = 0.1 / 2f64.powi(k);
        let f = functional(
            c.plant.as_mut(),
            &add_scaled(&c.x0, eps, &dx),
            &add_scaled(&c.u, eps, &du),
            &add_scaled(&c.theta, eps, &dth),
            &c.y_bar,
            &c.x_bar,
        );
        remainders.push((f - f0 - eps * slope).abs());
    }
    for w in remainders.windows(2) {
        let order = (w[0] / w[1]).log2();
        // Halving ε must divide the remainder by ≈ 4 (order 2); 1.8 leaves room for the cubic term.
        assert!(order > 1.8, "remainders {remainders:?}");
    }
}

#[test]
fn vjp_and_jvp_satisfy_the_dot_product_identity() {
    let mut c = case(13, 15);
    let mut rng = Rng(7);
    let du = rng.vector(c.u.len(), -1.0, 1.0);
    let dth = rng.vector(c.theta.len(), -1.0, 1.0);
    let dx = rng.vector(c.x0.len(), -1.0, 1.0);
    let tangent = rollout_jvp(c.plant.as_mut(), &c.x0, &c.u, &c.theta, &dx, &du, &dth).unwrap();
    let g = c.vjp(MemoryBudget::StoreAll);
    let lhs = dot(&c.y_bar, &tangent.y) + dot(&c.x_bar, &tangent.x_final);
    let rhs = dot(&g.u_bar, &du) + dot(&g.theta_bar, &dth) + dot(&g.x0_bar, &dx);
    assert!(
        rel_err(lhs, rhs, 1e-12) < 1e-12,
        "⟨ȳ, J v⟩ = {lhs}, ⟨Jᵀȳ, v⟩ = {rhs}"
    );
}

#[test]
fn checkpointing_gives_the_same_gradient_as_storing_every_state() {
    let mut c = case(14, 333);
    let full = c.vjp(MemoryBudget::StoreAll);
    for budget in [
        MemoryBudget::Auto,
        MemoryBudget::States(5),
        MemoryBudget::States(40),
    ] {
        let g = c.vjp(budget);
        for (a, b) in g
            .u_bar
            .iter()
            .chain(&g.theta_bar)
            .chain(&g.x0_bar)
            .zip(full.u_bar.iter().chain(&full.theta_bar).chain(&full.x0_bar))
        {
            assert!(rel_err(*a, *b, 1e-300) <= 1e-12, "{budget:?}: {a} vs {b}");
        }
        if let MemoryBudget::States(k) = budget {
            assert!(
                g.stats.peak_states <= k,
                "{budget:?} held {}",
                g.stats.peak_states
            );
        }
    }
}

#[test]
fn ten_thousand_step_gradient_stores_order_sqrt_n_states() {
    let n = 10_000;
    let mut c = case(15, n);
    let g = rollout_vjp(
        c.plant.as_mut(),
        &c.x0,
        &c.u,
        &c.theta,
        &c.y_bar,
        None,
        MemoryBudget::Auto,
    )
    .unwrap();
    // 2√n + 2 = 202 states alive at most, and one extra forward pass (< 2n forward steps).
    assert!(
        g.stats.peak_states <= 202,
        "peak {} states",
        g.stats.peak_states
    );
    assert!(
        g.stats.peak_states >= 100,
        "suspiciously few states: {}",
        g.stats.peak_states
    );
    assert!(
        g.stats.forward_steps < 2 * n,
        "{} forward steps",
        g.stats.forward_steps
    );
    let full = rollout_vjp(
        c.plant.as_mut(),
        &c.x0,
        &c.u,
        &c.theta,
        &c.y_bar,
        None,
        MemoryBudget::StoreAll,
    )
    .unwrap();
    assert_eq!(full.stats.peak_states, n);
    for (a, b) in g.u_bar.iter().zip(&full.u_bar) {
        assert!(rel_err(*a, *b, 1e-300) <= 1e-12);
    }
}
