//! `beam.energy_ev` as a path (issue 15): the entrance reference energy as an input or a
//! parameter of the moment beam plant, on the IPF line and on a line with a cavity.
//!
//! - outputs equal a plant configured at that energy (the path moved after the plant was built);
//! - step_vjp / step_jvp against central differences in every input and parameter (the energy's
//!   step 1e-6 of E) at random points, and the VJP/JVP dot-product identity;
//! - no stale cache: the plant keeps record linearisations by default; moving E after calls at
//!   another E gives a fresh plant's outputs, and the record batch declines;
//! - an estimator recovers the energy from the IPF's sizes; an MPC solve takes E in θ;
//! - config errors: `beam.kinetic_energy_ev` is not a path; a particle beam refuses the energy.

use diffmpc::beam::{plant_from_config, BeamlinePlant, Lattice};
use diffmpc::control::estimation::{
    Estimator, EstimatorOptions, EstimatorSolver, Reparameterization,
};
use diffmpc::control::mpc::{Mpc, MpcOptions, MpcSolver};
use diffmpc::control::objective::Objective;
use diffmpc::core::config::parse_json;
use diffmpc::Plant;
use serde_json::{json, Value};

use crate::common::{self, Rng};

const ELECTRON_MASS_EV: f64 = 510_998.950_69;

fn ipf() -> Value {
    parse_json(diffmpc::beam::IPF_CONFIG).unwrap()
}

/// The IPF line with the entrance energy the last parameter.
fn ipf_with_energy_parameter() -> Value {
    let mut c = ipf();
    c["parameters"]
        .as_array_mut()
        .unwrap()
        .push(json!("beam.energy_ev"));
    c
}

/// A 150 MeV electron line: drift, quadrupole, an off-crest cavity (20 MV), a dipole (its
/// dispersion reads the energy), a drift, a quadrupole, a screen; a correlated beam with an
/// energy spread and offset so the cavity's corrections and the τ–p plane move the readings.
fn cavity_line(energy_ev: f64, energy_path: Option<&str>) -> Value {
    let mut c = json!({
        "kind": "beamline", "species": "electron", "energy_ev": energy_ev,
        "beam": {"sigma_x": 2e-4, "sigma_px": 3e-5, "sigma_y": 1.5e-4, "sigma_py": 2e-5,
                 "sigma_tau": 1e-4, "sigma_p": 2e-3, "mu_x": 1e-4, "mu_p": 1e-3,
                 "mu_tau": 2e-5, "cov_x_px": 1e-9, "cov_tau_p": 5e-8},
        "elements": [
            {"type": "drift", "name": "D1", "length": 0.7},
            {"type": "quadrupole", "name": "Q1", "length": 0.2, "k1": 6.0},
            {"type": "cavity", "name": "C", "length": 1.0, "voltage": 2.0e7, "phase": 25.0,
             "frequency": 1.3e9},
            {"type": "dipole", "name": "B", "length": 0.6, "angle": 0.12},
            {"type": "drift", "name": "D2", "length": 0.9},
            {"type": "quadrupole", "name": "Q2", "length": 0.25, "k1": -5.0},
            {"type": "screen", "name": "SCR"}
        ],
        "inputs": ["Q1.k1", "C.voltage", "Q2.k1"],
        "parameters": ["beam.sigma_x"],
        "measurements": ["SCR.sigma_x", "SCR.sigma_y", "SCR.mu_x", "SCR.cov_x_px",
                         "Q1.sigma_x", "B.sigma_px"],
    });
    match energy_path {
        Some("inputs") => c["inputs"]
            .as_array_mut()
            .unwrap()
            .push(json!("beam.energy_ev")),
        Some("parameters") => c["parameters"]
            .as_array_mut()
            .unwrap()
            .push(json!("beam.energy_ev")),
        None => {}
        Some(other) => panic!("{other}"),
    }
    c
}

fn plant(config: &Value) -> BeamlinePlant {
    BeamlinePlant::from_config(config).unwrap()
}

fn outputs(plant: &mut dyn Plant, u: &[f64], theta: &[f64]) -> Vec<f64> {
    let mut y = vec![0.0; plant.dims().ny];
    plant.step(&[], u, theta, &mut [], &mut y).unwrap();
    y
}

fn worst_relative(a: &[f64], b: &[f64]) -> f64 {
    assert_eq!(a.len(), b.len());
    a.iter()
        .zip(b)
        .map(|(x, y)| common::rel_err(*x, *y, f64::MIN_POSITIVE))
        .fold(0.0, f64::max)
}

/// The readings of the reference propagation (`Lattice::track`: full 7-D moments element by
/// element, the energy carried) of `configured` at (u, θ).
fn reference_outputs(configured: &Value, u: &[f64], theta: &[f64]) -> Vec<f64> {
    let mut lattice = Lattice::from_config(configured).unwrap();
    lattice.load(u, theta);
    lattice.measure(&lattice.track().unwrap())
}

/// `y` of `path_plant` at (u, θ) against a plant configured at the energy the path holds, at
/// (u_fixed, θ_fixed): its reference propagation to `tolerance`, and the plant itself (on the
/// IPF the fast planes, whose products are ordered otherwise) to `plant_tolerance`. Returns the
/// two worst relative differences.
#[allow(clippy::too_many_arguments)]
fn assert_equals_configured(
    path_plant: &mut BeamlinePlant,
    configured: &Value,
    (u, theta): (&[f64], &[f64]),
    (u_fixed, theta_fixed): (&[f64], &[f64]),
    tolerance: f64,
    plant_tolerance: f64,
    what: &str,
) -> (f64, f64) {
    let y = outputs(path_plant, u, theta);
    let y_ref = reference_outputs(configured, u_fixed, theta_fixed);
    let err = worst_relative(&y, &y_ref);
    assert!(
        err <= tolerance,
        "{what}: {y:?} vs the reference {y_ref:?} ({err:e} > {tolerance:e})"
    );
    let y_plant = outputs(&mut plant(configured), u_fixed, theta_fixed);
    let err_plant = worst_relative(&y, &y_plant);
    assert!(
        err_plant <= plant_tolerance,
        "{what}: {y:?} vs the configured plant {y_plant:?} ({err_plant:e} > {plant_tolerance:e})"
    );
    (err, err_plant)
}

#[test]
fn the_ipf_line_with_the_energy_a_parameter_equals_a_plant_configured_at_that_energy() {
    let mut p = plant(&ipf_with_energy_parameter());
    assert!(
        p.carries_energy(),
        "an energy path takes the energy-carrying propagation"
    );
    let nominal_energy = ipf()["energy_ev"].as_f64().unwrap();
    let theta0 = p.nominal_theta();
    assert_eq!(theta0.len(), 5);
    assert_eq!(theta0[4], nominal_energy);
    assert_eq!(p.parameter_names()[4], "beam.energy_ev");
    let u = p.nominal_input();
    let (mut worst, mut worst_plant) = (0.0f64, 0.0f64);
    for energy in [nominal_energy, 1.2e9, 0.96e9, 2.5e9, nominal_energy * 1.03] {
        let mut theta = theta0.clone();
        theta[4] = energy;
        let mut configured = ipf();
        configured["energy_ev"] = json!(energy);
        // The fast planes multiply the same maps in another order: a few ulps of a size.
        let (err, err_plant) = assert_equals_configured(
            &mut p,
            &configured,
            (&u, &theta),
            (&u, &theta0[..4]),
            1e-14,
            1e-13,
            &format!("E = {energy} eV"),
        );
        worst = worst.max(err);
        worst_plant = worst_plant.max(err_plant);
    }
    eprintln!(
        "IPF: worst relative difference from the configured reference {worst:e}, from the configured (planes) plant {worst_plant:e}"
    );
}

#[test]
fn a_cavity_line_with_the_energy_a_path_equals_a_line_configured_at_that_energy() {
    let e0 = 150e6;
    let (mut worst, mut worst_plant) = (0.0f64, 0.0f64);
    for list in ["inputs", "parameters"] {
        let mut p = plant(&cavity_line(e0, Some(list)));
        let (u0, theta0) = (p.nominal_input(), p.nominal_theta());
        for energy in [e0, 90e6, 400e6, 151.7e6] {
            let (mut u, mut theta) = (u0.clone(), theta0.clone());
            if list == "inputs" {
                u[3] = energy;
            } else {
                theta[1] = energy;
            }
            let (err, err_plant) = assert_equals_configured(
                &mut p,
                &cavity_line(energy, None),
                (&u, &theta),
                (&u[..3], &theta[..1]),
                1e-14,
                1e-14,
                &format!("{list}: E = {energy} eV"),
            );
            worst = worst.max(err);
            worst_plant = worst_plant.max(err_plant);
        }
    }
    eprintln!(
        "cavity line: worst relative difference from the configured reference {worst:e}, from the configured plant {worst_plant:e}"
    );
}

/// Central differences of every column (u and θ) against step_jvp, step_vjp rows against
/// step_jvp, and ⟨ȳ, J v⟩ = ⟨Jᵀȳ, v⟩, at `points` random points near (u0, θ0).
fn check_gradients(config: &Value, energy_index: usize, seed: u64, spread: f64) -> (f64, f64) {
    let mut p = plant(config);
    let dims = p.dims();
    let (nu, ny, ntheta) = (dims.nu, dims.ny, dims.ntheta);
    let mut rng = Rng(seed);
    let (u0, theta0) = (p.nominal_input(), p.nominal_theta());
    let names: Vec<String> = p
        .input_names()
        .into_iter()
        .chain(p.parameter_names())
        .collect();
    assert_eq!(names[energy_index], "beam.energy_ev");
    let (mut worst_fd, mut worst_dot, mut worst_energy) = (0.0f64, 0.0f64, 0.0f64);
    for _ in 0..3 {
        let mut x: Vec<f64> = u0.iter().chain(&theta0).copied().collect();
        for (i, v) in x.iter_mut().enumerate() {
            let s = if i == energy_index { 0.1 } else { spread };
            *v *= 1.0 + rng.uniform(-s, s);
        }
        let split = |x: &[f64]| (x[..nu].to_vec(), x[nu..].to_vec());
        let (u, theta) = split(&x);
        // JVP columns and VJP rows.
        let mut jvp = vec![vec![0.0; ny]; nu + ntheta];
        for (c, column) in jvp.iter_mut().enumerate() {
            let mut dot = vec![0.0; nu + ntheta];
            dot[c] = 1.0;
            let (u_dot, theta_dot) = split(&dot);
            p.step_jvp(&[], &u, &theta, &[], &u_dot, &theta_dot, &mut [], column)
                .unwrap();
        }
        let mut vjp = vec![vec![0.0; nu + ntheta]; ny];
        for (r, row) in vjp.iter_mut().enumerate() {
            let mut y_bar = vec![0.0; ny];
            y_bar[r] = 1.0;
            let (mut u_bar, mut theta_bar) = (vec![0.0; nu], vec![0.0; ntheta]);
            p.step_vjp(
                &[],
                &u,
                &theta,
                &[],
                &y_bar,
                &mut [],
                &mut u_bar,
                &mut theta_bar,
            )
            .unwrap();
            row[..nu].copy_from_slice(&u_bar);
            row[nu..].copy_from_slice(&theta_bar);
        }
        for c in 0..nu + ntheta {
            // Steps of 1e-6 of the value, but 1e-5 for a beam size: its 1e-6 step is ~1e-9
            // absolute, where the readings' rounding shows at ~4e-7 of the column (the sizes
            // enter the covariance quadratically: the larger step's truncation is nil).
            let h = if names[c].starts_with("beam.sigma") {
                1e-5
            } else {
                1e-6
            } * x[c].abs();
            let mut at = |sign: f64| {
                let mut xs = x.clone();
                xs[c] += sign * h;
                let (u, theta) = split(&xs);
                outputs(&mut p, &u, &theta)
            };
            let (plus, minus) = (at(1.0), at(-1.0));
            // Relative to the column's scale: an entry many orders below it is differences' noise.
            let scale = jvp[c].iter().map(|v| v.abs()).fold(0.0, f64::max);
            for r in 0..ny {
                let fd = (plus[r] - minus[r]) / (2.0 * h);
                let err = (fd - jvp[c][r]).abs() / scale;
                worst_fd = worst_fd.max(err);
                if c == energy_index {
                    worst_energy = worst_energy.max(err);
                }
                assert!(
                    err <= 1e-6,
                    "column {c} row {r}: central differences {fd:e}, step_jvp {:e} ({err:e})",
                    jvp[c][r]
                );
                // Two sweeps, one forward and one reverse: rounding of the column's scale.
                let agree = (vjp[r][c] - jvp[c][r]).abs() / scale;
                assert!(
                    agree <= 1e-12,
                    "row {r} column {c}: step_vjp {:e}, step_jvp {:e}",
                    vjp[r][c],
                    jvp[c][r]
                );
            }
        }
        assert!(
            jvp[energy_index].iter().any(|v| *v != 0.0),
            "the energy column moves the readings"
        );
        // The dot-product identity along a random direction and cotangent; the direction's
        // entries are scaled by their values so every key moves comparably.
        let v: Vec<f64> = x.iter().map(|xi| xi * rng.uniform(-1.0, 1.0)).collect();
        let y_bar = rng.vector(ny, -1.0, 1.0);
        let (u_dot, theta_dot) = split(&v);
        let mut y_dot = vec![0.0; ny];
        p.step_jvp(
            &[],
            &u,
            &theta,
            &[],
            &u_dot,
            &theta_dot,
            &mut [],
            &mut y_dot,
        )
        .unwrap();
        let (mut u_bar, mut theta_bar) = (vec![0.0; nu], vec![0.0; ntheta]);
        p.step_vjp(
            &[],
            &u,
            &theta,
            &[],
            &y_bar,
            &mut [],
            &mut u_bar,
            &mut theta_bar,
        )
        .unwrap();
        let lhs = common::dot(&y_bar, &y_dot);
        let rhs = common::dot(&u_bar, &u_dot) + common::dot(&theta_bar, &theta_dot);
        let terms: f64 = y_bar.iter().zip(&y_dot).map(|(a, b)| (a * b).abs()).sum();
        let err = (lhs - rhs).abs() / terms;
        worst_dot = worst_dot.max(err);
        assert!(
            err <= 1e-12,
            "⟨ȳ, Jv⟩ = {lhs:e}, ⟨Jᵀȳ, v⟩ = {rhs:e} ({err:e})"
        );
    }
    eprintln!("  worst central-difference error of the energy column {worst_energy:e}");
    (worst_fd, worst_dot)
}

#[test]
fn ipf_energy_derivatives_match_central_differences_and_the_dot_product_identity() {
    let c = ipf_with_energy_parameter();
    let (fd, dot) = check_gradients(&c, 7 + 4, 15, 0.05);
    eprintln!("IPF: worst central-difference error {fd:e}, dot product {dot:e}");
}

#[test]
fn cavity_line_energy_derivatives_match_central_differences_and_the_dot_product_identity() {
    for (list, index) in [("inputs", 3), ("parameters", 3 + 1)] {
        let (fd, dot) = check_gradients(&cavity_line(150e6, Some(list)), index, 16, 0.05);
        eprintln!("cavity line, energy in {list}: worst central-difference error {fd:e}, dot product {dot:e}");
    }
}

#[test]
fn moving_the_energy_after_calls_returns_no_stale_cached_result() {
    let mut p = plant(&ipf_with_energy_parameter());
    let u = p.nominal_input();
    let theta0 = p.nominal_theta();
    // Calls the fast planes would cache (the same u twice: a record linearisation, a frame).
    let (mut u_bar, mut theta_bar) = (vec![0.0; 7], vec![0.0; 5]);
    for _ in 0..3 {
        outputs(&mut p, &u, &theta0);
        p.step_vjp(
            &[],
            &u,
            &theta0,
            &[],
            &[1.0; 8],
            &mut [],
            &mut u_bar,
            &mut theta_bar,
        )
        .unwrap();
    }
    assert_eq!(p.linearised_records(), 0);
    let energy = 1.3e9;
    let mut theta = theta0.clone();
    theta[4] = energy;
    let mut configured = ipf();
    configured["energy_ev"] = json!(energy);
    let (err, err_plant) = assert_equals_configured(
        &mut p,
        &configured,
        (&u, &theta),
        (&u, &theta0[..4]),
        1e-14,
        1e-13,
        "after moving E",
    );
    eprintln!("after moving E: {err:e} from the reference, {err_plant:e} from a fresh plant");
    let mut fresh = plant(&configured);
    let y = outputs(&mut p, &u, &theta);
    let y_before = outputs(&mut plant(&ipf()), &u, &theta0[..4]);
    assert!(
        worst_relative(&y, &y_before) > 1e-6,
        "the readings move with E (or the test proves nothing)"
    );
    // The gradient at the new energy is that of a plant built there (its sizes' partials).
    p.step_vjp(
        &[],
        &u,
        &theta,
        &[],
        &[1.0; 8],
        &mut [],
        &mut u_bar,
        &mut theta_bar,
    )
    .unwrap();
    let (mut u_bar_fresh, mut theta_bar_fresh) = (vec![0.0; 7], vec![0.0; 4]);
    fresh
        .step_vjp(
            &[],
            &u,
            &theta0[..4],
            &[],
            &[1.0; 8],
            &mut [],
            &mut u_bar_fresh,
            &mut theta_bar_fresh,
        )
        .unwrap();
    let err =
        worst_relative(&u_bar, &u_bar_fresh).max(worst_relative(&theta_bar[..4], &theta_bar_fresh));
    eprintln!("the VJP after moving E: {err:e} from a fresh plant's");
    assert!(err <= 1e-12, "VJP after moving E: {err:e}");
    // The record batch (keyed on element-key values) declines.
    let inputs: Vec<&[f64]> = vec![&u, &u];
    assert!(!p.batch_prepare(&[&[], &[]], &inputs, &theta).unwrap());
}

#[test]
fn an_estimator_recovers_the_energy_from_the_ipf_sizes() {
    let truth_energy = 1.12e9;
    let mut config = ipf();
    config["parameters"] = json!(["beam.energy_ev"]);
    let mut truth = plant(&config);
    let nominal = truth.nominal_theta()[0];
    let mut estimator = Estimator::new(
        Box::new(plant(&config)),
        EstimatorOptions {
            window: 0,
            solver: EstimatorSolver::LevenbergMarquardt,
            max_iterations: 50,
            output_scale: 1000.0,
            ..EstimatorOptions::default()
        },
    )
    .unwrap();
    estimator
        .set_reparameterization(&[Reparameterization::Scale(nominal)])
        .unwrap();
    let mut y = vec![0.0; 8];
    for i in 0..11 {
        let d = 1e-2 * i as f64;
        let u = [2.9 + d, -2.1 - d, 1.9 + d, -1.6, 2.5 - d, -2.0, 1.4 + d];
        truth
            .step(&[], &u, &[truth_energy], &mut [], &mut y)
            .unwrap();
        estimator.push(&[], &u, &y).unwrap();
    }
    let mut theta = vec![nominal];
    estimator.estimate(&mut theta).unwrap();
    let err = (theta[0] / truth_energy - 1.0).abs();
    eprintln!(
        "estimated E {} eV (truth {truth_energy}): {err:e}",
        theta[0]
    );
    assert!(
        err <= 1e-8,
        "estimated E {} vs {truth_energy} ({err:e})",
        theta[0]
    );
}

#[test]
fn an_mpc_solve_takes_the_energy_in_theta() {
    let objective = r#"{"output_scale": 1000.0, "terms": [
        {"type": "track", "outputs": [6, 7], "reference": [0.01, 0.01], "weight": 1.0},
        {"type": "smooth", "weight": 1e-4}]}"#;
    let p = plant_from_config(&ipf_with_energy_parameter()).unwrap();
    let dims = p.dims();
    let u0 = p.nominal_input();
    let mut theta = p.nominal_theta();
    theta[4] = 1.1e9;
    let objective = Objective::from_json(objective, dims.ny, dims.nu).unwrap();
    let options = MpcOptions {
        horizon: 2,
        solver: MpcSolver::ProjectedQuasiNewton,
        max_iterations: 100,
        ..MpcOptions::default()
    };
    let mut mpc = Mpc::new(p, options, objective).unwrap();
    mpc.set_bounds(&[-4.0; 7], &[4.0; 7], &[f64::INFINITY; 7])
        .unwrap();
    let solution = mpc.solve(&[], &theta, &u0).unwrap();
    // Read on a plant configured at that energy, the solution lands σ_D on 10 mm.
    let mut configured = ipf();
    configured["energy_ev"] = json!(1.1e9);
    let y = outputs(&mut plant(&configured), &solution.u_apply, &theta[..4]);
    for i in [6, 7] {
        assert!(
            (y[i] - 0.01).abs() < 1e-3 * 0.01,
            "the MPC reaches 10 mm at E = 1.1 GeV: y[{i}] = {}",
            y[i]
        );
    }
}

#[test]
fn an_energy_at_or_below_the_rest_energy_is_an_error_not_a_panic() {
    let mut p = plant(&cavity_line(150e6, Some("parameters")));
    let u = p.nominal_input();
    let mut y = vec![0.0; 6];
    for bad in [ELECTRON_MASS_EV, 1.0, -5.0, f64::NAN] {
        let err = p.step(&[], &u, &[2e-4, bad], &mut [], &mut y).unwrap_err();
        let m = err.to_string();
        assert!(
            m.contains("beam.energy_ev") && m.contains("theta[1]"),
            "{m}"
        );
    }
}

#[test]
fn the_kinetic_energy_and_a_particle_beam_are_config_errors() {
    let mut c = ipf();
    c["parameters"] = json!(["beam.kinetic_energy_ev"]);
    let m = BeamlinePlant::from_config(&c).unwrap_err().to_string();
    assert!(
        m.contains("parameters[0]") && m.contains("beam.energy_ev") && m.contains("E = T + mc²"),
        "{m}"
    );
    let mut c = ipf_with_energy_parameter();
    let beam = c["beam"].as_object_mut().unwrap();
    beam.insert("kind".into(), json!("particles"));
    beam.insert("count".into(), json!(100));
    let m = plant_from_config(&c).err().unwrap().to_string();
    assert!(
        m.contains("parameters[4]")
            && m.contains("beam.energy_ev is a path of the moment beam only"),
        "{m}"
    );
}
