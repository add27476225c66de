//! The swimmer plant's contract: config validation, embedded defaults, state round trip,
//! progress and cancellation, stability guards and blow-up detection.

#![allow(clippy::needless_range_loop)]

use std::sync::atomic::{AtomicUsize, Ordering};
use std::sync::Arc;

use diffmpc::fluid::SwimmerPlant;
use diffmpc::plants::{default_plant, plant_from_value};
use diffmpc::{Error, Plant};
use serde_json::{json, Value};

fn small() -> Value {
    json!({"kind": "swimmer",
        "grid": {"nx": 32, "ny": 32, "lx": 3.2, "ly": 3.2}, "dt": 2e-3,
        "rheology": {"model": "newtonian", "viscosity": 2e-3},
        "body": {"semi_major": 0.5, "semi_minor": 0.06, "center": [1.2, 1.6], "markers": 32},
        "gait": {"frequency": 2.0, "modes": 2, "initial": {"pitch_sin": [0.1], "heave_sin": [0.08]}},
        "periods_per_step": 2, "measure_periods": 1, "warmup_periods": 0})
}

fn with(mut base: Value, path: &[&str], value: Value) -> Value {
    let mut v = &mut base;
    for key in &path[..path.len() - 1] {
        v = &mut v[*key];
    }
    v[*path.last().unwrap()] = value;
    base
}

fn config_error(config: Value) -> String {
    match plant_from_value(&config) {
        Err(Error::Config(m)) => m,
        Err(e) => panic!("expected a config error, got {e}"),
        Ok(_) => panic!("expected a config error, got a plant"),
    }
}

#[test]
fn bad_configs_are_config_errors_with_the_reason() {
    let cases: Vec<(Value, &str)> = vec![
        (with(small(), &["grid", "ly"], json!(3.0)), "square"),
        (
            with(small(), &["body", "markers"], json!(2)),
            "at least 3 markers",
        ),
        (
            with(small(), &["body", "center"], json!([0.2, 1.6])),
            "inside the box",
        ),
        (
            with(small(), &["rheology", "viscosity"], json!(-1e-3)),
            "negative",
        ),
        (
            with(small(), &["rheology", "viscosity"], json!(3.0)),
            "explicit diffusion",
        ),
        (
            with(
                with(small(), &["dt"], json!(0.025)),
                &["rheology", "viscosity"],
                json!(1e-4),
            ),
            "Courant",
        ),
        (with(small(), &["gait", "modes"], json!(0)), "modes"),
        (
            with(small(), &["advection"], json!("quick")),
            "unknown scheme",
        ),
        (
            with(small(), &["parameters"], json!(["rheology.eta_0"])),
            "unknown path",
        ),
        (
            with(small(), &["dt"], json!(3e-3)),
            "whole number of solver steps",
        ),
        (
            with(small(), &["measure_periods"], json!(3)),
            "measure_periods",
        ),
        (with(small(), &["colour"], json!("red")), "unknown key"),
        (with(small(), &["grid", "nx"], json!(8)), "at least 16"),
        (
            with(
                small(),
                &["rheology"],
                json!({"model": "carreau_yasuda", "eta_0": 1e-3, "eta_inf": -1e-4, "lambda": 1.0, "n": 0.5, "a": 2.0}),
            ),
            "negative",
        ),
    ];
    for (config, reason) in cases {
        let message = config_error(config);
        assert!(
            message.contains(reason),
            "\"{message}\" should mention \"{reason}\""
        );
    }
}

#[test]
fn embedded_defaults_build_with_the_papers_dimensions() {
    let big = default_plant("swimmer").unwrap();
    let d = big.dims();
    assert_eq!((d.nx, d.nu, d.ny, d.ntheta), (3 * 256 * 256 + 4, 24, 2, 1));
    assert_eq!(big.nominal_input()[6], 0.2);
    assert_eq!(big.nominal_input()[18], 0.25);
    assert!((big.nominal_theta()[0] - 1e-3f64.ln()).abs() < 1e-15);
    let small = default_plant("swimmer-small").unwrap();
    assert_eq!(small.dims().nu, 24);
    assert!(small.state_layout().contains("ψ_end"));
}

#[test]
fn swimmer_small_runs_a_control_step_with_sane_outputs() {
    let mut plant = default_plant("swimmer-small").unwrap();
    let x = plant.initial_state().unwrap();
    let d = plant.dims();
    let (u, theta) = (plant.nominal_input(), plant.nominal_theta());
    let mut x_next = vec![0.0; d.nx];
    let mut y = [0.0; 2];
    let start = std::time::Instant::now();
    plant.step(&x, &u, &theta, &mut x_next, &mut y).unwrap();
    eprintln!(
        "swimmer-small control step: {:?}, y = {y:?}, efficiency {}",
        start.elapsed(),
        y[0] / y[1]
    );
    assert!(y.iter().all(|v| v.is_finite()));
    // The heaving, pitching foil does work on the fluid: P_osc > 0.
    assert!(y[1] > 0.0, "P_osc = {}", y[1]);
    // t advanced by two periods (f = 0.5 Hz); ψ_end is the gait's pitch there.
    let n = 64 * 64;
    assert!((x_next[3 * n] - x[3 * n] - 4.0).abs() < 1e-9);
}

#[test]
fn state_round_trips_and_a_step_is_reproducible() {
    let mut plant = SwimmerPlant::from_config(&small()).unwrap();
    let x = plant.initial_state().unwrap();
    let d = plant.dims();
    let (u, theta) = (plant.nominal_input(), plant.nominal_theta());
    let mut a = vec![0.0; d.nx];
    let mut b = vec![0.0; d.nx];
    let (mut ya, mut yb) = ([0.0; 2], [0.0; 2]);
    plant.step(&x, &u, &theta, &mut a, &mut ya).unwrap();
    let mut clone = plant.clone_box();
    clone.step(&x, &u, &theta, &mut b, &mut yb).unwrap();
    assert_eq!(a, b, "a clone reproduces the step bitwise");
    assert_eq!(ya, yb);
    // Continuing from a unpacked/packed state is the same as continuing from the vector.
    let mut s = diffmpc::fluid::step::SolverState::zeros(&plant.config().solver.grid);
    let psi = plant.unpack(&a, &mut s);
    let mut repacked = vec![0.0; d.nx];
    plant.pack(&s, psi, &mut repacked);
    assert_eq!(repacked, a);
}

#[test]
fn gait_switch_keeps_the_pitch_continuous() {
    let mut plant = SwimmerPlant::from_config(&small()).unwrap();
    let x = plant.initial_state().unwrap();
    let d = plant.dims();
    let theta = plant.nominal_theta();
    let mut u = plant.nominal_input();
    let mut x1 = vec![0.0; d.nx];
    let mut y = [0.0; 2];
    plant.step(&x, &u, &theta, &mut x1, &mut y).unwrap();
    let psi_end = x1[d.nx - 1];
    // A new gait whose own pitch at the switch differs: the offset absorbs the jump.
    u[2] = 0.17;
    let gait = plant.config().solver.gait;
    let t = x1[d.nx - 4];
    let jump = gait.kinematics(&u, 0.0, t).pitch - psi_end;
    assert!(jump.abs() > 0.05);
    let mut x2 = vec![0.0; d.nx];
    plant.step(&x1, &u, &theta, &mut x2, &mut y).unwrap();
    // Over two whole periods the gait returns to its phase: ψ_end is unchanged by the switch.
    assert!(
        (x2[d.nx - 1] - psi_end).abs() < 1e-9,
        "{} vs {psi_end}",
        x2[d.nx - 1]
    );
}

#[test]
fn progress_is_reported_and_cancel_stops_with_cancelled() {
    let mut plant = SwimmerPlant::from_config(&small()).unwrap();
    let x = plant.initial_state().unwrap();
    let d = plant.dims();
    let (u, theta) = (plant.nominal_input(), plant.nominal_theta());
    let calls = Arc::new(AtomicUsize::new(0));
    let seen = Arc::clone(&calls);
    plant.set_progress(Some(Arc::new(move |f: f64| {
        assert!((0.0..=1.0).contains(&f));
        seen.fetch_add(1, Ordering::SeqCst);
        true
    })));
    let mut x_next = vec![0.0; d.nx];
    let mut y = [0.0; 2];
    plant.step(&x, &u, &theta, &mut x_next, &mut y).unwrap();
    assert!(calls.load(Ordering::SeqCst) >= 5);
    plant.set_progress(Some(Arc::new(|f: f64| f < 0.5)));
    match plant.step(&x, &u, &theta, &mut x_next, &mut y) {
        Err(Error::Cancelled(m)) => assert!(m.contains("solver steps")),
        other => panic!("expected cancellation, got {other:?}"),
    }
    let mut xb = vec![0.0; d.nx];
    let mut ub = vec![0.0; d.nu];
    let mut tb = vec![0.0; d.ntheta];
    let r = plant.step_vjp(
        &x,
        &u,
        &theta,
        &vec![0.0; d.nx],
        &[1.0, 0.0],
        &mut xb,
        &mut ub,
        &mut tb,
    );
    assert!(matches!(r, Err(Error::Cancelled(_))));
}

#[test]
fn stability_guards_refuse_a_too_fast_gait_and_blow_up_is_a_numerical_error() {
    let mut plant = SwimmerPlant::from_config(&small()).unwrap();
    let x = plant.initial_state().unwrap();
    let d = plant.dims();
    let theta = plant.nominal_theta();
    let mut u = plant.nominal_input();
    u[3 * 2] = 5.0; // β_1 = 5 m: ḣ up to 63 m/s, Courant > 1.
    let mut x_next = vec![0.0; d.nx];
    let mut y = [0.0; 2];
    match plant.step(&x, &u, &theta, &mut x_next, &mut y) {
        Err(Error::Numerical(m)) => assert!(m.contains("Courant"), "{m}"),
        other => panic!("expected a numerical error, got {other:?}"),
    }
    // Theta pushing the viscosity past the explicit-diffusion bound is refused before stepping.
    match plant.step(
        &x,
        &plant.nominal_input(),
        &[(2.0f64).ln()],
        &mut x_next,
        &mut y,
    ) {
        Err(Error::Numerical(m)) => assert!(m.contains("diffusion"), "{m}"),
        other => panic!("expected a numerical error, got {other:?}"),
    }
    // Noise of ±10 m/s passes the Courant guard (≈ 0.45) but the central scheme with forward
    // Euler amplifies it every step: the blow-up is caught and reported, not returned as NaN.
    let mut central =
        SwimmerPlant::from_config(&with(small(), &["advection"], json!("central"))).unwrap();
    let mut bad = central.initial_state().unwrap();
    let n = 32 * 32;
    let mut seed = 12345u64;
    for v in bad[..2 * n].iter_mut() {
        seed = seed
            .wrapping_mul(6364136223846793005)
            .wrapping_add(1442695040888963407);
        *v += 10.0 * (((seed >> 11) as f64 / (1u64 << 53) as f64) * 2.0 - 1.0);
    }
    match central.step(&bad, &central.nominal_input(), &theta, &mut x_next, &mut y) {
        Err(Error::Numerical(m)) => assert!(m.contains("blew up"), "{m}"),
        Ok(()) => panic!("the noisy central run must blow up, y = {y:?}"),
        Err(e) => panic!("unexpected {e}"),
    }
}
