//! Sparse sensors on the swimmer (`probes`, `pressure_probes`): the readings are the state at the
//! end of the control step (`"probe_sampling": "end"`, the default) or the mean over the sub-steps
//! of the measurement window (`"mean"`), interpolated bilinearly on the MAC grid, and their
//! gradients through a whole control step (500 solver steps on a 32² grid) are exact: central
//! differences on the smooth central scheme, the VJP/JVP dot-product identity on upwind, for both
//! samplings.

#![allow(clippy::type_complexity)]

use std::sync::Arc;

use diffmpc::fluid::probes::{ProbeConfig, Probes};
use diffmpc::fluid::step::{Solver, SolverState, StepControls};
use diffmpc::fluid::SwimmerPlant;
use diffmpc::Plant;
use serde_json::{json, Value};

/// The 32² case of tests/suite/fluid_gradients.rs, with 3 velocity and 2 pressure probes in the wake,
/// off every grid line.
fn config(advection: &str) -> Value {
    json!({"kind": "swimmer",
        "grid": {"nx": 32, "ny": 32, "lx": 3.2, "ly": 3.2}, "dt": 2e-3,
        "background_velocity": 1.0, "rheology": {"model": "newtonian", "viscosity": 2e-3},
        "body": {"semi_major": 0.5, "semi_minor": 0.06, "center": [1.2, 1.6], "markers": 32},
        "gait": {"frequency": 2.0, "modes": 2, "phase_lag": std::f64::consts::FRAC_PI_2, "pitch_offset": 0.05,
                 "initial": {"pitch_sin": [0.1, 0.02], "pitch_cos": [0.03], "heave_sin": [0.08], "heave_cos": [0.01, 0.005]}},
        "periods_per_step": 2, "measure_periods": 1, "warmup_periods": 1,
        "advection": advection, "parameters": ["rheology.log_viscosity"],
        "probes": [[1.93, 1.71], [2.37, 1.44], [0.41, 2.83]],
        "pressure_probes": [[1.87, 1.52], [3.11, 0.07]]})
}

fn random(n: usize, seed: u64) -> Vec<f64> {
    let mut s = seed.wrapping_mul(0x9E3779B97F4A7C15) | 1;
    (0..n)
        .map(|_| {
            s = s
                .wrapping_mul(6364136223846793005)
                .wrapping_add(1442695040888963407);
            ((s >> 11) as f64 / (1u64 << 53) as f64) * 2.0 - 1.0
        })
        .collect()
}

fn dot(a: &[f64], b: &[f64]) -> f64 {
    a.iter().zip(b).map(|(x, y)| x * y).sum()
}

struct Case {
    plant: SwimmerPlant,
    x: Vec<f64>,
    u: Vec<f64>,
    theta: Vec<f64>,
}

fn case(advection: &str) -> Case {
    case_with(config(advection))
}

/// The same case with the probes read as window means.
fn mean_case(advection: &str) -> Case {
    let mut c = config(advection);
    c["probe_sampling"] = json!("mean");
    case_with(c)
}

fn case_with(config: Value) -> Case {
    let mut plant = SwimmerPlant::from_config(&config).unwrap();
    let x = plant.initial_state().unwrap();
    let u: Vec<f64> = plant
        .nominal_input()
        .iter()
        .zip(random(8, 7))
        .map(|(u, r)| u + 0.01 * r)
        .collect();
    let theta = plant.nominal_theta();
    Case { plant, x, u, theta }
}

fn step(c: &mut Case, x: &[f64], u: &[f64], theta: &[f64]) -> (Vec<f64>, Vec<f64>) {
    let d = c.plant.dims();
    let (mut x_next, mut y) = (vec![0.0; d.nx], vec![0.0; d.ny]);
    c.plant.step(x, u, theta, &mut x_next, &mut y).unwrap();
    (y, x_next)
}

#[test]
fn probes_append_named_readings_of_the_final_state_to_y() {
    let mut c = case("upwind");
    let d = c.plant.dims();
    assert_eq!(d.ny, 2 + 2 * 3 + 2);
    let layout = c.plant.output_layout();
    for name in [
        "thrust_power",
        "probe0.u_x",
        "probe2.u_y",
        "pressure_probe1.p",
    ] {
        assert!(layout.contains(name), "{layout}");
    }
    let (x, u, theta) = (c.x.clone(), c.u.clone(), c.theta.clone());
    let (y, x_next) = step(&mut c, &x, &u, &theta);
    // Bilinear on u_x's points ((i+1)h, (j+½)h), h = 0.1: (1.93, 1.71) → i = 18.3, j = 16.6.
    let n = 32 * 32;
    let at = |field: usize, i: usize, j: usize| x_next[field * n + i * 32 + j];
    let (fa, fb) = (1.93f64 / 0.1 - 1.0 - 18.0, 1.71f64 / 0.1 - 0.5 - 16.0);
    let expected = (1.0 - fa) * (1.0 - fb) * at(0, 18, 16)
        + fa * (1.0 - fb) * at(0, 19, 16)
        + (1.0 - fa) * fb * at(0, 18, 17)
        + fa * fb * at(0, 19, 17);
    assert!((y[2] - expected).abs() < 1e-14, "{} vs {expected}", y[2]);
    // The wake is moving: the readings are not trivially zero, and the powers are unchanged by
    // adding probes.
    assert!(y[2..].iter().all(|v| v.is_finite()) && y[2..].iter().any(|v| v.abs() > 1e-3));
    let mut bare = json!(config("upwind"));
    bare.as_object_mut().unwrap().remove("probes");
    bare.as_object_mut().unwrap().remove("pressure_probes");
    let mut bare = SwimmerPlant::from_config(&bare).unwrap();
    assert_eq!(bare.dims().ny, 2);
    let (mut xb, mut yb) = (vec![0.0; d.nx], vec![0.0; 2]);
    bare.step(&x, &u, &theta, &mut xb, &mut yb).unwrap();
    assert_eq!(yb[..], y[..2]);
    assert_eq!(xb, x_next);
}

/// Central scheme (smooth): the probe readings' gradient with respect to the gait, log η and a
/// state direction equals fourth-order central differences (ε = 1e-4: truncation ~ε⁴).
#[test]
fn probe_gradients_match_central_differences_on_the_central_scheme() {
    central_differences_check(case("central"));
}

/// The window means' gradient, the same way: their adjoint is added sub-step by sub-step inside
/// the reverse sweep, so this checks that part of it.
#[test]
fn window_mean_probe_gradients_match_central_differences_on_the_central_scheme() {
    central_differences_check(mean_case("central"));
}

fn central_differences_check(mut c: Case) {
    let d = c.plant.dims();
    let (x, u, theta) = (c.x.clone(), c.u.clone(), c.theta.clone());
    // Weight only the probes, so the test is about them and not about the powers.
    let mut y_bar = random(d.ny, 5);
    y_bar[0] = 0.0;
    y_bar[1] = 0.0;
    let (mut x_bar, mut u_bar, mut theta_bar) =
        (vec![0.0; d.nx], vec![0.0; d.nu], vec![0.0; d.ntheta]);
    c.plant
        .step_vjp(
            &x,
            &u,
            &theta,
            &vec![0.0; d.nx],
            &y_bar,
            &mut x_bar,
            &mut u_bar,
            &mut theta_bar,
        )
        .unwrap();
    let eps = 1e-4;
    let mut worst = 0.0f64;
    let du = random(d.nu, 9);
    let dx: Vec<f64> = random(d.nx, 10).iter().map(|v| 0.05 * v).collect();
    let directions: [(&str, Vec<f64>, Vec<f64>, f64, f64); 3] = [
        ("gait", vec![0.0; d.nx], du.clone(), 0.0, dot(&u_bar, &du)),
        (
            "log viscosity",
            vec![0.0; d.nx],
            vec![0.0; d.nu],
            1.0,
            theta_bar[0],
        ),
        ("state", dx.clone(), vec![0.0; d.nu], 0.0, dot(&x_bar, &dx)),
    ];
    for (name, dxs, dus, dth, adjoint) in directions {
        let mut f = |e: f64| {
            let xs: Vec<f64> = x.iter().zip(&dxs).map(|(a, b)| a + e * b).collect();
            let us: Vec<f64> = u.iter().zip(&dus).map(|(a, b)| a + e * b).collect();
            let (y, _) = step(&mut c, &xs, &us, &[theta[0] + e * dth]);
            dot(&y_bar, &y)
        };
        let fd = (-f(2.0 * eps) + 8.0 * f(eps) - 8.0 * f(-eps) + f(-2.0 * eps)) / (12.0 * eps);
        let rel = (fd - adjoint).abs() / adjoint.abs();
        eprintln!("{name}: fd {fd:e} adjoint {adjoint:e} rel {rel:e}");
        worst = worst.max(rel);
        assert!(
            rel <= 1e-6,
            "{name}: fd {fd} vs adjoint {adjoint} ({rel:e})"
        );
    }
    eprintln!("worst relative error {worst:e}");
}

/// ⟨ȳ, ẏ⟩ + ⟨x̄', ẋ'⟩ = ⟨x̄, ẋ⟩ + ⟨ū, u̇⟩ + ⟨θ̄, θ̇⟩ on the kinked upwind scheme, where
/// differences cannot check the adjoint but the forward-mode rule can.
#[test]
fn probe_adjoint_and_forward_mode_satisfy_the_dot_product_identity_on_upwind() {
    dot_product_check(case("upwind"));
}

#[test]
fn window_mean_probe_adjoint_and_forward_mode_satisfy_the_dot_product_identity_on_upwind() {
    dot_product_check(mean_case("upwind"));
}

fn dot_product_check(mut c: Case) {
    let d = c.plant.dims();
    let (x, u, theta) = (c.x.clone(), c.u.clone(), c.theta.clone());
    let y_bar = random(d.ny, 21);
    let x_next_bar: Vec<f64> = random(d.nx, 22).iter().map(|v| 1e-3 * v).collect();
    let (mut x_bar, mut u_bar, mut theta_bar) =
        (vec![0.0; d.nx], vec![0.0; d.nu], vec![0.0; d.ntheta]);
    c.plant
        .step_vjp(
            &x,
            &u,
            &theta,
            &x_next_bar,
            &y_bar,
            &mut x_bar,
            &mut u_bar,
            &mut theta_bar,
        )
        .unwrap();
    let x_dot: Vec<f64> = random(d.nx, 23).iter().map(|v| 0.05 * v).collect();
    let u_dot = random(d.nu, 24);
    let theta_dot = [0.3];
    let (mut x_next_dot, mut y_dot) = (vec![0.0; d.nx], vec![0.0; d.ny]);
    c.plant
        .step_jvp(
            &x,
            &u,
            &theta,
            &x_dot,
            &u_dot,
            &theta_dot,
            &mut x_next_dot,
            &mut y_dot,
        )
        .unwrap();
    let lhs = dot(&y_bar, &y_dot) + dot(&x_next_bar, &x_next_dot);
    let rhs = dot(&x_bar, &x_dot) + dot(&u_bar, &u_dot) + theta_bar[0] * theta_dot[0];
    let rel = (lhs - rhs).abs() / lhs.abs().max(rhs.abs());
    eprintln!("dot-product identity: {lhs:e} vs {rhs:e} (rel {rel:e})");
    assert!(rel <= 1e-12, "{lhs} vs {rhs} ({rel:e})");
}

#[test]
fn probe_config_errors_name_the_point() {
    let cases = [
        (
            json!([[1.0, 4.0]]),
            "probes[0]: (1, 4) m lies outside the box",
        ),
        (
            json!([[1.0, 1.0], [1.0]]),
            "probes[1]: expected [x, y], got 1 values",
        ),
        (
            json!({"x": 1.0}),
            "probes: expected an array of [x, y] points",
        ),
        (json!([[-0.1, 1.0]]), "lies outside the box"),
    ];
    for (probes, needle) in cases {
        let mut c = config("upwind");
        c["probes"] = probes;
        let err = SwimmerPlant::from_config(&c)
            .err()
            .expect(needle)
            .to_string();
        assert!(err.contains(needle), "{err} (expected {needle:?})");
    }
}

/// The window means equal an independent evaluation: the solver stepped by hand through the
/// control step, each state after a window sub-step packed and read by the (separately tested)
/// end-of-step stencils, and averaged. The powers and x_{t+1} do not depend on the sampling.
#[test]
fn window_mean_probes_average_the_readings_of_every_sub_step_in_the_window() {
    let mut c = mean_case("upwind");
    let d = c.plant.dims();
    let (x, u, theta) = (c.x.clone(), c.u.clone(), c.theta.clone());
    let (y, x_next) = step(&mut c, &x, &u, &theta);
    let mut end = case("upwind");
    let (y_end, x_next_end) = step(&mut end, &x, &u, &theta);
    assert_eq!(x_next, x_next_end);
    assert_eq!(y[..2], y_end[..2]);

    let cfg = c.plant.config().clone();
    let grid = cfg.solver.grid;
    let mut solver = Solver::new(Arc::new(cfg.solver.clone()), &cfg.rheology);
    let mut state = SolverState::<f64>::zeros(&grid);
    let psi_end = c.plant.unpack(&x, &mut state);
    let raw = cfg.solver.gait.kinematics(&u, 0.0, state.time).pitch;
    let controls = StepControls {
        gait: u.clone(),
        pitch_continuity: psi_end - raw,
        rheology: cfg.rheology,
    };
    let probes = Probes::new(
        &grid,
        &ProbeConfig {
            sampling: Default::default(),
            ..cfg.probes.clone()
        },
    );
    let steps = cfg.steps_per_period * cfg.periods_per_step;
    let window_start = steps - cfg.steps_per_period * cfg.measure_periods;
    let (mut next, mut packed) = (SolverState::zeros(&grid), vec![0.0; d.nx]);
    let (mut reading, mut mean) = (vec![0.0; probes.len()], vec![0.0; probes.len()]);
    for i in 0..steps {
        solver.step(&state, &controls, &mut next).unwrap();
        std::mem::swap(&mut state, &mut next);
        if i >= window_start {
            c.plant.pack(&state, 0.0, &mut packed);
            probes.sample(&packed, &mut reading);
            for (m, r) in mean.iter_mut().zip(&reading) {
                *m += r / (steps - window_start) as f64;
            }
        }
    }
    // Same operations in a different summation order: a few ulps of readings of order 1.
    for (k, (a, b)) in y[2..].iter().zip(&mean).enumerate() {
        assert!((a - b).abs() <= 1e-13, "reading {k}: {a} vs {b}");
    }
    // The mean is not the end reading: the flow moves during the window.
    let gap = y[2..]
        .iter()
        .zip(&y_end[2..])
        .map(|(a, b)| (a - b).abs())
        .fold(0.0, f64::max);
    assert!(gap > 1e-4, "window means equal the end readings ({gap:e})");
    assert!(c
        .plant
        .output_layout()
        .contains("averaged over the same window"));
}

#[test]
fn an_unknown_probe_sampling_is_a_config_error_that_names_the_choices() {
    let mut c = config("upwind");
    c["probe_sampling"] = json!("median");
    let err = SwimmerPlant::from_config(&c).err().unwrap().to_string();
    assert!(
        err.contains("probe_sampling") && err.contains("end, mean"),
        "{err}"
    );
}
