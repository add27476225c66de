//! Gradients of the swimmer plant through whole control steps (500 solver steps on a 32² grid):
//! central differences with the smooth central scheme, the VJP/JVP dot-product identity on every
//! scheme, the Taylor remainder, and checkpointed vs stored sweeps.

#![allow(clippy::needless_range_loop)]

use diffmpc::core::checkpoint::MemoryBudget;
use diffmpc::fluid::SwimmerPlant;
use diffmpc::Plant;
use serde_json::{json, Value};

/// 32² cells of h = 0.1 m, dt = 2 ms, f = 2 Hz: 250 steps per period, 2 periods per control step,
/// the second measured.
fn config(advection: &str, parameters: Value) -> Value {
    json!({"kind": "swimmer",
        "grid": {"nx": 32, "ny": 32, "lx": 3.2, "ly": 3.2}, "dt": 2e-3,
        "background_velocity": 1.0, "rheology": {"model": "newtonian", "viscosity": 2e-3},
        "body": {"semi_major": 0.5, "semi_minor": 0.06, "center": [1.2, 1.6], "markers": 32},
        "gait": {"frequency": 2.0, "modes": 2, "phase_lag": std::f64::consts::FRAC_PI_2, "pitch_offset": 0.05,
                 "initial": {"pitch_sin": [0.1, 0.02], "pitch_cos": [0.03], "heave_sin": [0.08], "heave_cos": [0.01, 0.005]}},
        "periods_per_step": 2, "measure_periods": 1, "warmup_periods": 1,
        "advection": advection, "parameters": parameters})
}

/// Deterministic pseudo-random numbers in [-1, 1).
fn random(n: usize, seed: u64) -> Vec<f64> {
    let mut s = seed
        .wrapping_mul(6364136223846793005)
        .wrapping_add(1442695040888963407);
    (0..n)
        .map(|_| {
            s = s
                .wrapping_mul(6364136223846793005)
                .wrapping_add(1442695040888963407);
            ((s >> 11) as f64 / (1u64 << 53) as f64) * 2.0 - 1.0
        })
        .collect()
}

struct Case {
    plant: SwimmerPlant,
    x: Vec<f64>,
    u: Vec<f64>,
    theta: Vec<f64>,
}

fn case(advection: &str, parameters: Value) -> Case {
    case_from(&config(advection, parameters))
}

/// [`case`] with one gait period (250 solver steps) per control step, for the tests of the
/// sweep's bookkeeping, which do not need two.
fn short_case(advection: &str, parameters: Value) -> Case {
    let mut config = config(advection, parameters);
    config["periods_per_step"] = json!(1);
    case_from(&config)
}

fn case_from(config: &Value) -> Case {
    let mut plant = SwimmerPlant::from_config(config).unwrap();
    let x = plant.initial_state().unwrap();
    // A gait away from the nominal one, so no coefficient sits at a symmetric point.
    let u: Vec<f64> = plant
        .nominal_input()
        .iter()
        .zip(random(8, 7))
        .map(|(u, r)| u + 0.01 * r)
        .collect();
    let theta = plant.nominal_theta();
    Case { plant, x, u, theta }
}

fn output(c: &mut Case, x: &[f64], u: &[f64], theta: &[f64]) -> ([f64; 2], Vec<f64>) {
    let d = c.plant.dims();
    let mut x_next = vec![0.0; d.nx];
    let mut y = [0.0; 2];
    c.plant.step(x, u, theta, &mut x_next, &mut y).unwrap();
    (y, x_next)
}

/// A random state direction that is itself a plausible perturbation: a smooth velocity
/// perturbation, pressure, time, centre and ψ_end components.
fn state_direction(c: &Case, seed: u64) -> Vec<f64> {
    let d = c.plant.dims();
    let n = (d.nx - 4) / 3;
    let mut v = random(d.nx, seed);
    for k in 0..3 * n {
        v[k] *= 0.05;
    }
    v
}

fn dot(a: &[f64], b: &[f64]) -> f64 {
    a.iter().zip(b).map(|(x, y)| x * y).sum()
}

struct Vjp {
    x_bar: Vec<f64>,
    u_bar: Vec<f64>,
    theta_bar: Vec<f64>,
}

fn vjp(c: &mut Case, y_bar: [f64; 2], x_next_bar: &[f64]) -> Vjp {
    let d = c.plant.dims();
    let mut r = Vjp {
        x_bar: vec![0.0; d.nx],
        u_bar: vec![0.0; d.nu],
        theta_bar: vec![0.0; d.ntheta],
    };
    let (x, u, theta) = (c.x.clone(), c.u.clone(), c.theta.clone());
    c.plant
        .step_vjp(
            &x,
            &u,
            &theta,
            x_next_bar,
            &y_bar,
            &mut r.x_bar,
            &mut r.u_bar,
            &mut r.theta_bar,
        )
        .unwrap();
    r
}

#[test]
fn central_scheme_gradient_matches_central_differences_for_every_input_theta_and_a_state_direction()
{
    let mut c = case("central", json!(["rheology.log_viscosity"]));
    let d = c.plant.dims();
    let y_bar = [0.7, -1.3];
    let g = vjp(&mut c, y_bar, &vec![0.0; d.nx]);
    let (x, u, theta) = (c.x.clone(), c.u.clone(), c.theta.clone());
    let objective = |c: &mut Case, x: &[f64], u: &[f64], th: &[f64]| {
        let (y, _) = output(c, x, u, th);
        y_bar[0] * y[0] + y_bar[1] * y[1]
    };
    // Fourth-order central differences with ε = 1e-4 on O(0.1) coefficients: truncation ~ε⁴,
    // round-off ~1e-16·|J|/ε ≈ 1e-11 relative.
    let eps = 1e-4;
    let fd4 = |f: &mut dyn FnMut(f64) -> f64| {
        (-f(2.0 * eps) + 8.0 * f(eps) - 8.0 * f(-eps) + f(-2.0 * eps)) / (12.0 * eps)
    };
    let mut worst = 0.0f64;
    for k in 0..d.nu {
        let fd = fd4(&mut |e| {
            let mut us = u.clone();
            us[k] += e;
            objective(&mut c, &x, &us, &theta)
        });
        let scale = g.u_bar.iter().fold(0.0f64, |m, v| m.max(v.abs()));
        let rel = (fd - g.u_bar[k]).abs() / scale;
        worst = worst.max(rel);
        assert!(
            rel <= 1e-8,
            "u[{k}]: fd {fd} vs adjoint {} (rel {rel:e})",
            g.u_bar[k]
        );
    }
    let fd = fd4(&mut |e| objective(&mut c, &x, &u, &[theta[0] + e]));
    let rel_theta = (fd - g.theta_bar[0]).abs() / g.theta_bar[0].abs();
    assert!(
        rel_theta <= 1e-8,
        "log nu: fd {fd} vs adjoint {} ({rel_theta:e})",
        g.theta_bar[0]
    );
    let v = state_direction(&c, 3);
    let shifted = |s: f64| x.iter().zip(&v).map(|(a, b)| a + s * b).collect::<Vec<_>>();
    let fd = fd4(&mut |e| objective(&mut c, &shifted(e), &u, &theta));
    let ad = dot(&g.x_bar, &v);
    let rel_x = (fd - ad).abs() / ad.abs();
    eprintln!("central FD: worst u {worst:e}, log nu {rel_theta:e}, state direction {rel_x:e}");
    assert!(
        rel_x <= 1e-8,
        "state direction: fd {fd} vs adjoint {ad} ({rel_x:e})"
    );
}

#[test]
fn taylor_remainder_shrinks_at_second_order_along_a_random_direction() {
    let mut c = case("central", json!(["rheology.log_viscosity"]));
    let d = c.plant.dims();
    let y_bar = [1.0, 0.4];
    let g = vjp(&mut c, y_bar, &vec![0.0; d.nx]);
    let (x, u, theta) = (c.x.clone(), c.u.clone(), c.theta.clone());
    let du = random(d.nu, 11);
    let dx = state_direction(&c, 12);
    let dth = [0.5];
    let slope = dot(&g.u_bar, &du) + dot(&g.x_bar, &dx) + g.theta_bar[0] * dth[0];
    let f = |c: &mut Case, e: f64| {
        let xs: Vec<f64> = x.iter().zip(&dx).map(|(a, b)| a + e * b).collect();
        let us: Vec<f64> = u.iter().zip(&du).map(|(a, b)| a + e * b).collect();
        let (y, _) = output(c, &xs, &us, &[theta[0] + e * dth[0]]);
        y_bar[0] * y[0] + y_bar[1] * y[1]
    };
    let f0 = f(&mut c, 0.0);
    let mut previous = f64::NAN;
    for e in [2e-3, 1e-3, 5e-4] {
        let remainder = (f(&mut c, e) - f0 - e * slope).abs();
        if previous.is_finite() {
            let order = (previous / remainder).log2();
            eprintln!("eps {e}: remainder {remainder:e}, observed order {order:.3}");
            assert!((order - 2.0).abs() < 0.1, "order {order} at eps {e}");
        }
        previous = remainder;
    }
}

fn dot_product_identity(advection: &str) {
    let mut c = case(advection, json!(["rheology.log_viscosity"]));
    let d = c.plant.dims();
    let (x, u, theta) = (c.x.clone(), c.u.clone(), c.theta.clone());
    let du = random(d.nu, 21);
    let dx = state_direction(&c, 22);
    let dth = [0.3];
    let mut x_next_dot = vec![0.0; d.nx];
    let mut y_dot = [0.0; 2];
    c.plant
        .step_jvp(&x, &u, &theta, &dx, &du, &dth, &mut x_next_dot, &mut y_dot)
        .unwrap();
    let y_bar = [0.9, -0.6];
    let x_next_bar = state_direction(&c, 23);
    let g = vjp(&mut c, y_bar, &x_next_bar);
    let lhs = y_bar[0] * y_dot[0] + y_bar[1] * y_dot[1] + dot(&x_next_bar, &x_next_dot);
    let rhs = dot(&g.u_bar, &du) + dot(&g.x_bar, &dx) + g.theta_bar[0] * dth[0];
    let rel = (lhs - rhs).abs() / lhs.abs().max(rhs.abs());
    eprintln!("{advection}: <ybar, J v> = {lhs}, <J^T ybar, v> = {rhs}, rel {rel:e}");
    assert!(rel <= 1e-10, "{advection}: {lhs} vs {rhs} ({rel:e})");
}

#[test]
fn vjp_and_jvp_satisfy_the_dot_product_identity_with_upwind() {
    dot_product_identity("upwind");
}

#[test]
fn vjp_and_jvp_satisfy_the_dot_product_identity_with_van_leer() {
    dot_product_identity("van_leer");
}

#[test]
fn vjp_and_jvp_satisfy_the_dot_product_identity_with_central() {
    dot_product_identity("central");
}

#[test]
fn van_leer_log_viscosity_derivative_matches_central_differences() {
    // The log-viscosity direction is smooth (no face velocity changes sign along it at this size
    // of step): FD converges as for a smooth map.
    let mut c = case("van_leer", json!(["rheology.log_viscosity"]));
    let d = c.plant.dims();
    let g = vjp(&mut c, [1.0, 0.0], &vec![0.0; d.nx]);
    let (x, u, theta) = (c.x.clone(), c.u.clone(), c.theta.clone());
    let eps = 1e-5;
    let (yp, _) = output(&mut c, &x, &u, &[theta[0] + eps]);
    let (ym, _) = output(&mut c, &x, &u, &[theta[0] - eps]);
    let fd = (yp[0] - ym[0]) / (2.0 * eps);
    let rel = (fd - g.theta_bar[0]).abs() / g.theta_bar[0].abs();
    eprintln!(
        "van Leer d P_thrust / d log nu: adjoint {}, fd {fd}, rel {rel:e}",
        g.theta_bar[0]
    );
    assert!(rel <= 1e-6, "{rel:e}");
}

#[test]
fn checkpointed_and_stored_sweeps_give_the_same_gradient() {
    let mut c = short_case("van_leer", json!(["rheology.log_viscosity"]));
    let d = c.plant.dims();
    let x_next_bar = state_direction(&c, 31);
    c.plant.set_memory_budget(MemoryBudget::StoreAll);
    let stored = vjp(&mut c, [0.3, 0.8], &x_next_bar);
    let stored_peak = c.plant.last_sweep().peak_states;
    for budget in [MemoryBudget::Auto, MemoryBudget::States(5)] {
        c.plant.set_memory_budget(budget);
        let g = vjp(&mut c, [0.3, 0.8], &x_next_bar);
        let stats = c.plant.last_sweep();
        eprintln!(
            "{budget:?}: peak {} states (stored: {stored_peak}), {} forward steps",
            stats.peak_states, stats.forward_steps
        );
        let diff = |a: &[f64], b: &[f64]| {
            let scale = b.iter().fold(0.0f64, |m, v| m.max(v.abs()));
            a.iter()
                .zip(b)
                .fold(0.0f64, |m, (p, q)| m.max((p - q).abs()))
                / scale
        };
        // The same arithmetic in the same order: recomputed states are bitwise the stored ones.
        assert!(diff(&g.u_bar, &stored.u_bar) <= 1e-12);
        assert!(diff(&g.theta_bar, &stored.theta_bar) <= 1e-12);
        assert!(diff(&g.x_bar, &stored.x_bar) <= 1e-12);
        assert!(stats.peak_states < stored_peak);
        let _ = d;
    }
}

#[test]
fn a_gradient_right_after_the_forward_step_reuses_its_checkpoints_and_is_bitwise_the_same() {
    let mut c = short_case("van_leer", json!(["rheology.log_viscosity"]));
    let x_next_bar = state_direction(&c, 37);
    for budget in [MemoryBudget::Auto, MemoryBudget::States(5)] {
        c.plant.set_memory_budget(budget);
        let cold = vjp(&mut c, [0.4, -0.6], &x_next_bar);
        let cold_stats = c.plant.last_sweep();
        let (x, u, theta) = (c.x.clone(), c.u.clone(), c.theta.clone());
        output(&mut c, &x, &u, &theta);
        let warm = vjp(&mut c, [0.4, -0.6], &x_next_bar);
        let warm_stats = c.plant.last_sweep();
        eprintln!(
            "{budget:?}: forward steps inside the gradient {} cold, {} after the step",
            cold_stats.forward_steps, warm_stats.forward_steps
        );
        assert!(warm_stats.forward_steps < cold_stats.forward_steps);
        assert_eq!(warm.u_bar, cold.u_bar, "{budget:?}");
        assert_eq!(warm.theta_bar, cold.theta_bar, "{budget:?}");
        assert_eq!(warm.x_bar, cold.x_bar, "{budget:?}");
        // At the automatic budget the sweep only read the checkpoints, so a second gradient at
        // the point (here the same cotangent, to compare bits) is warm too; a budget below it
        // consumes them, and the next gradient is cold.
        let again = vjp(&mut c, [0.4, -0.6], &x_next_bar);
        let expected = if warm_stats.checkpoints_kept {
            warm_stats.forward_steps
        } else {
            cold_stats.forward_steps
        };
        assert_eq!(
            warm_stats.checkpoints_kept,
            budget == MemoryBudget::Auto,
            "{budget:?}"
        );
        assert_eq!(c.plant.last_sweep().forward_steps, expected, "{budget:?}");
        assert_eq!(again.u_bar, cold.u_bar);
        // A step at another gait leaves no checkpoints for this point.
        let mut other = u.clone();
        other[0] += 1e-3;
        output(&mut c, &x, &other, &theta);
        vjp(&mut c, [0.4, -0.6], &x_next_bar);
        assert_eq!(c.plant.last_sweep().forward_steps, cold_stats.forward_steps);
    }
}

#[test]
fn a_larger_checkpoint_budget_recomputes_fewer_steps_and_reused_buffers_change_no_bit() {
    let mut c = short_case("van_leer", json!(["rheology.log_viscosity"]));
    let (x, u, theta) = (c.x.clone(), c.u.clone(), c.theta.clone());
    let x_next_bar = state_direction(&c, 41);
    let n = c.plant.solver_steps();
    c.plant.set_memory_budget(MemoryBudget::Auto);
    output(&mut c, &x, &u, &theta);
    let reference = vjp(&mut c, [0.7, -0.2], &x_next_bar);
    let auto = c.plant.last_sweep();
    // Between automatic (≈ 2√n) and storing everything.
    let k = n / 3;
    assert!(
        k > auto.peak_states + 10,
        "n = {n}, automatic peak {}",
        auto.peak_states
    );
    c.plant.set_memory_budget(MemoryBudget::States(k));
    // Three forward + gradient pairs: the first allocates the checkpoints, the later ones keep
    // them in the buffers the previous gradient handed back. Before the last, a changed budget
    // leaves the memo stale with its buffers, and a cold gradient uses them as spare states.
    for pair in 0..3 {
        if pair == 2 {
            c.plant.set_memory_budget(MemoryBudget::States(k + 1));
            let cold = vjp(&mut c, [0.7, -0.2], &x_next_bar);
            assert!(!c.plant.last_sweep().checkpoints_kept);
            assert!(c.plant.last_sweep().forward_steps > n, "cold");
            assert_eq!(cold.u_bar, reference.u_bar, "cold");
            assert_eq!(cold.x_bar, reference.x_bar, "cold");
            c.plant.set_memory_budget(MemoryBudget::States(k));
        }
        output(&mut c, &x, &u, &theta);
        let g = vjp(&mut c, [0.7, -0.2], &x_next_bar);
        let stats = c.plant.last_sweep();
        eprintln!(
            "pair {pair}: {} states (budget {k}), {} recomputed steps (automatic: {} states, {})",
            stats.peak_states, stats.forward_steps, auto.peak_states, auto.forward_steps
        );
        assert!(stats.peak_states <= k);
        assert!(stats.forward_steps < auto.forward_steps);
        assert!(stats.checkpoints_kept);
        assert_eq!(g.u_bar, reference.u_bar, "pair {pair}");
        assert_eq!(g.theta_bar, reference.theta_bar, "pair {pair}");
        assert_eq!(g.x_bar, reference.x_bar, "pair {pair}");
        // The checkpoints survived: a second gradient at the point, with another cotangent,
        // recomputes no more than the first and equals a cold one.
        let other = vjp(&mut c, [-0.3, 0.9], &x_next_bar);
        assert_eq!(c.plant.last_sweep().forward_steps, stats.forward_steps);
        if pair == 0 {
            c.plant.set_memory_budget(MemoryBudget::Auto);
            let cold_other = vjp(&mut c, [-0.3, 0.9], &x_next_bar);
            assert_eq!(other.u_bar, cold_other.u_bar);
            assert_eq!(other.x_bar, cold_other.x_bar);
            c.plant.set_memory_budget(MemoryBudget::States(k));
        }
    }
}

#[test]
fn checkpoint_memory_in_the_config_sets_the_gradients_state_budget() {
    let mut config = config("van_leer", json!(["rheology.log_viscosity"]));
    let at = |config: &Value| {
        diffmpc::fluid::config::SwimmerConfig::from_value(config)
            .unwrap()
            .memory_budget()
    };
    assert_eq!(at(&config), MemoryBudget::Auto);
    // This 32² state is 3·32²·8 bytes = 24 KiB: 1 MiB holds 42 of them.
    config["checkpoint_memory_mib"] = json!(1);
    assert_eq!(at(&config), MemoryBudget::States(42));
    config["checkpoint_memory_mib"] = json!(0);
    assert_eq!(at(&config), MemoryBudget::Auto);
    let mut paper: Value =
        serde_json::from_str(diffmpc::plants::default_config("swimmer").unwrap()).unwrap();
    paper["checkpoint_memory_mib"] = json!(768);
    assert_eq!(at(&paper), MemoryBudget::States(512));
    // Beyond the configurable maximum, and beyond this machine's memory (CI: ≤ 24 GiB).
    for bad in [
        json!(-1),
        json!(1.5),
        json!("a lot"),
        json!(1u64 << 40),
        json!(1 << 20),
    ] {
        config["checkpoint_memory_mib"] = bad.clone();
        let err = diffmpc::fluid::config::SwimmerConfig::from_value(&config).unwrap_err();
        assert!(
            err.to_string().contains("checkpoint_memory_mib"),
            "{bad}: {err}"
        );
    }
}

#[test]
fn framework_rollout_gradient_over_two_control_steps_satisfies_the_dot_product_identity() {
    // Two control steps with different gaits through the framework's rollout VJP/JVP: the state
    // cotangent crosses a gait switch (the ψ_end continuity offset) between them.
    use diffmpc::core::checkpoint::MemoryBudget;
    use diffmpc::core::rollout::{rollout_jvp, rollout_vjp};
    let mut c = case("van_leer", json!(["rheology.log_viscosity"]));
    let d = c.plant.dims();
    let (x, theta) = (c.x.clone(), c.theta.clone());
    let mut u_seq = c.u.clone();
    u_seq.extend(c.u.iter().zip(random(d.nu, 41)).map(|(u, r)| u + 0.02 * r));
    let du = random(2 * d.nu, 42);
    let dx = state_direction(&c, 43);
    let dth = [0.2];
    let jvp = rollout_jvp(&mut c.plant, &x, &u_seq, &theta, &dx, &du, &dth).unwrap();
    let y_bar = [0.5, -0.2, 0.8, 0.3];
    let xf_bar = state_direction(&c, 44);
    let g = rollout_vjp(
        &mut c.plant,
        &x,
        &u_seq,
        &theta,
        &y_bar,
        Some(&xf_bar),
        MemoryBudget::Auto,
    )
    .unwrap();
    let lhs = dot(&y_bar, &jvp.y) + dot(&xf_bar, &jvp.x_final);
    let rhs = dot(&g.u_bar, &du) + dot(&g.x0_bar, &dx) + g.theta_bar[0] * dth[0];
    let rel = (lhs - rhs).abs() / lhs.abs().max(rhs.abs());
    eprintln!("two-step rollout: {lhs} vs {rhs} (rel {rel:e})");
    assert!(rel <= 1e-10, "{lhs} vs {rhs} ({rel:e})");
}

#[test]
fn the_jvp_with_value_writes_the_forward_steps_bits_and_the_jvps_bits() {
    let mut c = short_case("van_leer", json!(["rheology.log_viscosity"]));
    let d = c.plant.dims();
    let (x, u, theta) = (c.x.clone(), c.u.clone(), c.theta.clone());
    let (du, dx, dth) = (random(d.nu, 31), state_direction(&c, 32), [0.7]);
    let (y, x_next) = output(&mut c, &x, &u, &theta);
    let (mut x_next_dot, mut y_dot) = (vec![0.0; d.nx], [0.0; 2]);
    c.plant
        .step_jvp(&x, &u, &theta, &dx, &du, &dth, &mut x_next_dot, &mut y_dot)
        .unwrap();
    let (mut xv, mut yv) = (vec![f64::NAN; d.nx], [f64::NAN; 2]);
    let (mut xd, mut yd) = (vec![f64::NAN; d.nx], [f64::NAN; 2]);
    c.plant
        .step_jvp_with_value(
            &x, &u, &theta, &dx, &du, &dth, &mut xv, &mut yv, &mut xd, &mut yd,
        )
        .unwrap();
    let bits = |v: &[f64]| v.iter().map(|a| a.to_bits()).collect::<Vec<_>>();
    assert_eq!(bits(&yv), bits(&y), "y {yv:?} vs {y:?}");
    assert!(bits(&xv) == bits(&x_next), "x_next differs");
    assert_eq!(bits(&yd), bits(&y_dot), "y_dot {yd:?} vs {y_dot:?}");
    assert!(bits(&xd) == bits(&x_next_dot), "x_next_dot differs");
    assert!(y_dot[0] != 0.0 && y_dot[1] != 0.0, "{y_dot:?}");
}
