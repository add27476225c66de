//! The particle beam as a plant (issue 15): `"beam": {"kind": "particles", …}` on the IPF line.
//! Its outputs against the moment beam (to sampling error, and exactly against the moment
//! propagation of the sample's own moments), its derivatives (Cholesky rule, central differences,
//! JVP/VJP dot products, Taylor order) and an MPC solve against the moment beam's.

use crate::common;
use diffmpc::beam::moments::beam_moments;
use diffmpc::beam::particles::plant::ParticlePlant;
use diffmpc::beam::particles::sampling::{
    block, cholesky, cholesky_jvp, cholesky_vjp, sample, Mat6,
};
use diffmpc::beam::particles::statistics::moments_of;
use diffmpc::beam::{plant_from_config, Lattice};
use diffmpc::control::mpc::{Mpc, MpcOptions, MpcSolver};
use diffmpc::control::objective::Objective;
use diffmpc::core::config::parse_json;
use diffmpc::{Error, Plant};
use serde_json::{json, Value};

fn ipf() -> Value {
    let path = format!("{}/data/ipf/plant.json", env!("CARGO_MANIFEST_DIR"));
    parse_json(&std::fs::read_to_string(path).unwrap()).unwrap()
}

/// The IPF line with a particle beam of `count` particles; `extra` merged into the beam object.
fn ipf_particles(count: usize, extra: Value) -> Value {
    let mut config = ipf();
    let beam = config["beam"].as_object_mut().unwrap();
    beam.insert("kind".into(), json!("particles"));
    beam.insert("count".into(), json!(count));
    beam.insert("seed".into(), json!(7));
    for (k, v) in extra.as_object().unwrap() {
        beam.insert(k.clone(), v.clone());
    }
    config
}

/// A correlated beam, element and beam keys varied, nonlinear tracking on two quadrupoles:
/// every derivative path of the plant.
fn gradient_config(count: usize) -> Value {
    let mut config = ipf_particles(
        count,
        json!({
            "mu_x": 2e-4, "mu_py": -1e-5,
            "cov_x_px": 0.3 * 0.005 * 0.001, "cov_y_py": -0.2 * 0.0045 * 0.0009,
            "cov_x_p": 0.2 * 0.005 * 0.001, "cov_px_p": 0.1 * 0.001 * 0.001,
            "tracking_elements": {"Q3": "second_order", "Q5": "drift_kick_drift"}
        }),
    );
    config["inputs"] = json!(["Q1.k1", "Q3.k1", "Q5.k1", "Q6.misalignment_x"]);
    config["parameters"] = json!([
        "beam.sigma_x",
        "beam.sigma_py",
        "beam.mu_x",
        "beam.cov_x_px",
        "beam.cov_y_py",
        "beam.cov_x_p",
        "beam.cov_px_p",
        "beam.sigma_p"
    ]);
    config["measurements"] = json!([
        "DIAG_A.sigma_x",
        "DIAG_B.sigma_y",
        "DIAG_B.mu_x",
        "DIAG_C.cov_x_px",
        "DIAG_D.sigma_x",
        "DIAG_D.mu_x"
    ]);
    config
}

fn eval(plant: &mut dyn Plant, u: &[f64], theta: &[f64]) -> Vec<f64> {
    let mut y = vec![0.0; plant.dims().ny];
    plant.step(&[], u, theta, &mut [], &mut y).unwrap();
    y
}

/// A deterministic pseudo-random sequence in [−1, 1) (no generator crate in the tests).
fn randoms(n: usize, seed: u64) -> Vec<f64> {
    let mut s = seed;
    (0..n)
        .map(|_| {
            s = s
                .wrapping_mul(6364136223846793005)
                .wrapping_add(1442695040888963407);
            ((s >> 11) as f64 / (1u64 << 53) as f64) * 2.0 - 1.0
        })
        .collect()
}

fn random_spd(seed: u64) -> Mat6 {
    let r = randoms(36, seed);
    let a = Mat6::from_iterator(r);
    a * a.transpose() + Mat6::identity() * 0.5
}

fn random_symmetric(seed: u64) -> Mat6 {
    let r = Mat6::from_iterator(randoms(36, seed));
    r + r.transpose()
}

#[test]
fn cholesky_jvp_matches_central_differences_and_its_vjp() {
    for seed in 1..4 {
        let sigma = random_spd(seed);
        let sigma_dot = random_symmetric(seed + 100);
        let l = cholesky(&sigma).unwrap();
        let l_dot = cholesky_jvp(&l, &sigma_dot);
        let h = 1e-6;
        let fd = (cholesky(&(sigma + sigma_dot * h)).unwrap()
            - cholesky(&(sigma - sigma_dot * h)).unwrap())
            / (2.0 * h);
        let err = (l_dot - fd).abs().max() / l_dot.abs().max();
        assert!(err < 1e-8, "seed {seed}: L̇ vs central differences {err:e}");
        // L̇ is lower triangular, and L L̇ᵀ + L̇ Lᵀ = Σ̇ exactly.
        assert!((0..6).all(|i| (i + 1..6).all(|j| l_dot[(i, j)] == 0.0)));
        let back = l * l_dot.transpose() + l_dot * l.transpose();
        assert!((back - sigma_dot).abs().max() <= 1e-13 * sigma_dot.abs().max());
        // ⟨L̄, L̇⟩ = ⟨Σ̄, Σ̇⟩ for a random lower-triangular L̄.
        let l_bar = Mat6::from_iterator(randoms(36, seed + 200)).lower_triangle();
        let sigma_bar = cholesky_vjp(&l, &l_bar);
        assert_eq!(sigma_bar, sigma_bar.transpose());
        let lhs = l_bar.dot(&l_dot);
        let rhs = sigma_bar.dot(&sigma_dot);
        assert!(
            (lhs - rhs).abs() <= 1e-13 * lhs.abs().max(rhs.abs()),
            "seed {seed}: ⟨L̄, L̇⟩ = {lhs:e}, ⟨Σ̄, Σ̇⟩ = {rhs:e}"
        );
    }
}

#[test]
fn outputs_equal_the_moment_beam_to_sampling_error() {
    let n = 20_000;
    let mut moment = plant_from_config(&ipf()).unwrap();
    let mut particles = plant_from_config(&ipf_particles(n, json!({}))).unwrap();
    let (u, theta) = (moment.nominal_input(), moment.nominal_theta());
    assert_eq!(particles.nominal_input(), u);
    assert_eq!(particles.dims(), moment.dims());
    let expected = eval(moment.as_mut(), &u, &theta);
    let got = eval(particles.as_mut(), &u, &theta);
    // A size estimated from N Gaussian samples has relative standard deviation 1/√(2N) (0.5% at
    // N = 20 000): five of them.
    let tolerance = 5.0 / (2.0 * n as f64).sqrt();
    let worst = got
        .iter()
        .zip(&expected)
        .map(|(g, e)| (g / e - 1.0).abs())
        .fold(0.0, f64::max);
    eprintln!("largest relative size error {worst:.2e} (tolerance {tolerance:.2e})");
    for (i, (g, e)) in got.iter().zip(&expected).enumerate() {
        let err = (g / e - 1.0).abs();
        assert!(
            err <= tolerance,
            "y[{i}]: {g} vs {e} ({err:.2e} > {tolerance:.2e})"
        );
    }
}

#[test]
fn outputs_equal_the_moment_propagation_of_the_samples_own_moments_to_1e_12() {
    // Linear maps move the sample mean and covariance exactly: μ̂' = R μ̂, Σ̂' = R Σ̂ Rᵀ with
    // (μ̂, Σ̂) the moments of μ + L z themselves.
    let config = ipf_particles(3000, json!({"tracking": "linear"}));
    let lattice = Lattice::from_config(&config).unwrap();
    let mut plant = ParticlePlant::new(lattice.clone()).unwrap();
    let (u, theta) = (plant.nominal_input(), plant.nominal_theta());
    let got = eval(&mut plant, &u, &theta);
    let (mu, cov) = beam_moments(&lattice.beam);
    let incoming = sample(&mu, &cholesky(&block(&cov)).unwrap(), plant.normals());
    let (mu_hat, cov_hat) = moments_of(&incoming, &vec![1.0; incoming.len()]);
    let (mut m, mut c) = (mu_hat, cov_hat);
    let mut at_exit = vec![];
    for r in lattice.maps() {
        m = r * m;
        c = r * c * r.transpose();
        at_exit.push((m, c));
    }
    for (i, (meas, g)) in lattice.measurements.iter().zip(&got).enumerate() {
        let (m, c) = &at_exit[meas.element];
        let e = meas.quantity.evaluate(m, c);
        let err = (g / e - 1.0).abs();
        assert!(err <= 1e-12, "y[{i}]: {g} vs {e} ({err:e})");
    }
}

#[test]
fn same_seed_same_outputs_on_any_thread_count_and_another_seed_differs() {
    let config = ipf_particles(5000, json!({}));
    let (u, theta) = {
        let p = plant_from_config(&config).unwrap();
        (p.nominal_input(), p.nominal_theta())
    };
    let run = |threads: usize, config: &Value| {
        let pool = rayon::ThreadPoolBuilder::new()
            .num_threads(threads)
            .build()
            .unwrap();
        pool.install(|| eval(plant_from_config(config).unwrap().as_mut(), &u, &theta))
    };
    let one = run(1, &config);
    let three = run(3, &config);
    assert_eq!(
        one.iter().map(|v| v.to_bits()).collect::<Vec<_>>(),
        three.iter().map(|v| v.to_bits()).collect::<Vec<_>>()
    );
    let mut other = config.clone();
    other["beam"]["seed"] = json!(8);
    assert_ne!(run(1, &other), one);
}

#[test]
fn gradients_match_central_differences_and_jvp_vjp_agree() {
    let mut plant = plant_from_config(&gradient_config(400)).unwrap();
    let dims = plant.dims();
    let (u, theta) = (plant.nominal_input(), plant.nominal_theta());
    // Move off the nominal point so no key sits at a special value (misalignment 0).
    let r = randoms(dims.nu + dims.ntheta, 3);
    let u: Vec<f64> = u
        .iter()
        .zip(&r)
        .map(|(v, r)| {
            if *v == 0.0 {
                1e-4 * r
            } else {
                v * (1.0 + 0.05 * r)
            }
        })
        .collect();
    let theta: Vec<f64> = theta
        .iter()
        .zip(&r[dims.nu..])
        .map(|(v, r)| v * (1.0 + 0.05 * r))
        .collect();
    let y = eval(plant.as_mut(), &u, &theta);
    let mut columns: Vec<Vec<f64>> = vec![];
    for k in 0..dims.nu + dims.ntheta {
        let (mut u_dot, mut theta_dot) = (vec![0.0; dims.nu], vec![0.0; dims.ntheta]);
        let value = if k < dims.nu {
            u[k]
        } else {
            theta[k - dims.nu]
        };
        let h = 1e-5 * value.abs().max(1e-4);
        let (mut up, mut tp, mut um, mut tm) = (u.clone(), theta.clone(), u.clone(), theta.clone());
        if k < dims.nu {
            u_dot[k] = 1.0;
            up[k] += h;
            um[k] -= h;
        } else {
            theta_dot[k - dims.nu] = 1.0;
            tp[k - dims.nu] += h;
            tm[k - dims.nu] -= h;
        }
        let plus = eval(plant.as_mut(), &up, &tp);
        let minus = eval(plant.as_mut(), &um, &tm);
        let mut jvp = vec![0.0; dims.ny];
        plant
            .step_jvp(&[], &u, &theta, &[], &u_dot, &theta_dot, &mut [], &mut jvp)
            .unwrap();
        for i in 0..dims.ny {
            let fd = (plus[i] - minus[i]) / (2.0 * h);
            // Relative to the output's scale per unit of this key's scale.
            let scale = y[i].abs() / value.abs().max(1e-4) + jvp[i].abs();
            let err = (jvp[i] - fd).abs() / scale;
            assert!(
                err <= 1e-6,
                "dy[{i}]/d(key {k}): JVP {} vs central differences {fd} ({err:e})",
                jvp[i]
            );
        }
        columns.push(jvp);
    }
    // ⟨ȳ, J ẋ⟩ = ⟨Jᵀ ȳ, ẋ⟩ at random directions, and every VJP row against the JVP columns.
    for seed in 0..3 {
        let y_bar = randoms(dims.ny, 10 + seed);
        let x_dot = randoms(dims.nu + dims.ntheta, 20 + seed);
        common::assert_vjp_agrees_with_jvp(plant.as_mut(), &u, &theta, &columns, &y_bar, &x_dot);
    }
}

#[test]
fn the_first_order_remainder_falls_as_the_square_of_the_step() {
    let mut plant = plant_from_config(&gradient_config(400)).unwrap();
    let dims = plant.dims();
    let (u, theta) = (plant.nominal_input(), plant.nominal_theta());
    let x: Vec<f64> = u.iter().chain(&theta).copied().collect();
    // A direction of relative size 1 per key (absolute 1e-4 for keys at 0).
    let d: Vec<f64> = randoms(x.len(), 5)
        .iter()
        .zip(&x)
        .map(|(r, v)| r * v.abs().max(1e-4))
        .collect();
    let y0 = eval(plant.as_mut(), &u, &theta);
    let mut jvp = vec![0.0; dims.ny];
    plant
        .step_jvp(
            &[],
            &u,
            &theta,
            &[],
            &d[..dims.nu],
            &d[dims.nu..],
            &mut [],
            &mut jvp,
        )
        .unwrap();
    let remainder = |h: f64, plant: &mut dyn Plant| {
        let xh: Vec<f64> = x.iter().zip(&d).map(|(a, b)| a + h * b).collect();
        let y = eval(plant, &xh[..dims.nu], &xh[dims.nu..]);
        y.iter()
            .zip(&y0)
            .zip(&jvp)
            .map(|((y, y0), j)| ((y - y0 - h * j) / y0.abs().max(1e-6)).powi(2))
            .sum::<f64>()
            .sqrt()
    };
    let mut previous = remainder(2e-3, plant.as_mut());
    for h in [1e-3, 5e-4, 2.5e-4] {
        let r = remainder(h, plant.as_mut());
        let ratio = previous / r;
        eprintln!("h = {h:e}: remainder {r:e}, ratio {ratio}");
        assert!(
            (3.5..4.5).contains(&ratio),
            "h = {h}: the remainder fell by {ratio} on halving h (second order: 4)"
        );
        previous = r;
    }
}

#[test]
fn config_errors_name_the_key() {
    let message = |config: Value| match plant_from_config(&config) {
        Err(Error::Config(m)) => m,
        Err(other) => panic!("expected a config error, got {other:?}"),
        Ok(_) => panic!("expected a config error"),
    };
    let mut c = ipf_particles(100, json!({}));
    c["beam"]["kind"] = json!("cloud");
    assert!(message(c).contains("beam.kind"));
    assert!(message(ipf_particles(1, json!({}))).contains("beam.count"));
    let m = message(ipf_particles(100, json!({"tracking": "exact"})));
    assert!(m.contains("beam.tracking"), "{m}");
    let m = message(ipf_particles(
        100,
        json!({"tracking_elements": {"DIAG_A": "drift_kick_drift"}}),
    ));
    assert!(
        m.contains("tracking_elements.DIAG_A") && m.contains("marker"),
        "{m}"
    );
    let m = message(ipf_particles(
        100,
        json!({"tracking_elements": {"QX": "linear"}}),
    ));
    assert!(m.contains("QX"), "{m}");
    let mut c = ipf();
    c["beam"]["count"] = json!(100);
    let m = message(c);
    assert!(m.contains("unknown key \"count\""), "{m}");
}

#[test]
fn an_mpc_solve_with_a_particle_beam_matches_the_moment_beam_solution_to_sampling_error() {
    let n = 2000;
    let objective = r#"{"output_scale": 1000.0, "terms": [
        {"type": "track", "outputs": [6, 7], "reference": [0.01, 0.01], "weight": 1.0},
        {"type": "smooth", "weight": 1e-4}]}"#;
    let options = MpcOptions {
        horizon: 2,
        solver: MpcSolver::ProjectedQuasiNewton,
        max_iterations: 100,
        ..MpcOptions::default()
    };
    let solve = |plant: Box<dyn Plant>| {
        let dims = plant.dims();
        let u0 = plant.nominal_input();
        let theta = plant.nominal_theta();
        let objective = Objective::from_json(objective, dims.ny, dims.nu).unwrap();
        let mut mpc = Mpc::new(plant, options.clone(), objective).unwrap();
        mpc.set_bounds(&[-4.0; 7], &[4.0; 7], &[f64::INFINITY; 7])
            .unwrap();
        mpc.solve(&[], &theta, &u0).unwrap()
    };
    let moment = solve(plant_from_config(&ipf()).unwrap());
    let particles = solve(plant_from_config(&ipf_particles(n, json!({}))).unwrap());
    // Read on the moment beam, the particle solution lands σ_D where the moment solution does,
    // to the sampling error of a size from N particles (relative 1/√(2N) = 1.6%; three of them).
    let mut reference = plant_from_config(&ipf()).unwrap();
    let theta = reference.nominal_theta();
    let y_moment = eval(reference.as_mut(), &moment.u_apply, &theta);
    let y_particles = eval(reference.as_mut(), &particles.u_apply, &theta);
    let tolerance = 3.0 / (2.0 * n as f64).sqrt();
    for i in [6, 7] {
        assert!(
            (y_moment[i] - 0.01).abs() < 1e-3 * 0.01,
            "the moment MPC reaches 10 mm: y[{i}] = {}",
            y_moment[i]
        );
        let err = (y_particles[i] / y_moment[i] - 1.0).abs();
        eprintln!("y[{i}] of the particle solution: {err:.2e} from the moment solution's");
        assert!(
            err <= tolerance,
            "y[{i}]: {} (particle solution) vs {} ({err:.2e} > {tolerance:.2e})",
            y_particles[i],
            y_moment[i]
        );
    }
    let du: f64 = moment
        .u_apply
        .iter()
        .zip(&particles.u_apply)
        .map(|(a, b)| (a - b).abs())
        .fold(0.0, f64::max);
    eprintln!("max |Δu| between the solutions: {du:.3e} 1/m²");
}
