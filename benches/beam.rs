//! The beamline plant's hot paths on the IPF lattice (8 sizes, 7 quadrupole inputs, 4 beam
//! parameters). Every call is at a fresh (u, θ) (the inputs cycle through 64 distinct points, more
//! than the plant keeps forward frames for), so nothing is served from the frames unless the
//! benchmark says so:
//!
//! - `forward`: one y = h(u; θ);
//! - `vjp`: one cold VJP (forward + reverse);
//! - `forward_then_vjp`: a forward and then the VJP at the same point (the VJP reuses the frame):
//!   what one optimiser iteration costs per horizon stage;
//! - `jacobian_8x11`: the full Jacobian (one forward, one reverse sweep per output);
//! - `jvp`: one cold forward-mode directional derivative;
//! - `paper_mpc_step`: one receding-horizon solve as in the paper (projected Adam, 50 iterations,
//!   horizon 5, losses in mm), from a cold plan;
//! - `paper_estimation_adam50_window11`: one estimation as in the paper (Adam, 50 iterations,
//!   θ/θ_guess, 11 records: "ipf estimation 50 Adam × 11 records"), on the record batch (the
//!   window as one linear function of the incoming beam); `…_record_batching_off` one
//!   linearised record at a time; `…_propagation_only` without linearisations (every
//!   evaluation propagates the beam).

use criterion::{black_box, criterion_group, criterion_main, Criterion};
use diffmpc::beam::BeamlinePlant;
use diffmpc::control::estimation::{
    Estimator, EstimatorOptions, EstimatorSolver, Reparameterization,
};
use diffmpc::control::mpc::{Mpc, MpcOptions, MpcSolver};
use diffmpc::control::objective::Objective;
use diffmpc::core::config::parse_json;
use diffmpc::Plant;

fn ipf() -> BeamlinePlant {
    BeamlinePlant::from_config(&parse_json(diffmpc::beam::IPF_CONFIG).unwrap()).unwrap()
}

/// 64 distinct input vectors near the IPF setpoints.
fn inputs() -> Vec<[f64; 7]> {
    (0..64)
        .map(|i| {
            let d = 1e-3 * i as f64;
            [2.9 + d, -2.1 - d, 1.9 + d, -1.6, 2.5 - d, -2.0, 1.4 + d]
        })
        .collect()
}

fn bench(c: &mut Criterion) {
    let mut plant = ipf();
    let us = inputs();
    let theta = [0.0052, 0.0011, 0.0043, 0.0008];
    let y_bar = [0.3, -0.2, 0.5, 0.1, -0.4, 0.7, 1.0, -0.9];
    let mut y = [0.0; 8];
    let mut k = 0;
    c.bench_function("beam/ipf_forward_8_sizes", |b| {
        b.iter(|| {
            k = (k + 1) % us.len();
            plant
                .step(&[], black_box(&us[k]), black_box(&theta), &mut [], &mut y)
                .unwrap();
            black_box(y[7])
        })
    });
    let (mut u_bar, mut theta_bar) = ([0.0; 7], [0.0; 4]);
    c.bench_function("beam/ipf_vjp_cold", |b| {
        b.iter(|| {
            k = (k + 1) % us.len();
            plant
                .step_vjp(
                    &[],
                    black_box(&us[k]),
                    black_box(&theta),
                    &[],
                    black_box(&y_bar),
                    &mut [],
                    &mut u_bar,
                    &mut theta_bar,
                )
                .unwrap();
            black_box(u_bar[0])
        })
    });
    c.bench_function("beam/ipf_forward_then_vjp", |b| {
        b.iter(|| {
            k = (k + 1) % us.len();
            plant
                .step(&[], black_box(&us[k]), black_box(&theta), &mut [], &mut y)
                .unwrap();
            plant
                .step_vjp(
                    &[],
                    &us[k],
                    &theta,
                    &[],
                    black_box(&y_bar),
                    &mut [],
                    &mut u_bar,
                    &mut theta_bar,
                )
                .unwrap();
            black_box(u_bar[0] + y[0])
        })
    });
    let (mut j_u, mut j_theta) = ([0.0; 56], [0.0; 32]);
    c.bench_function("beam/ipf_jacobian_8x11", |b| {
        b.iter(|| {
            k = (k + 1) % us.len();
            plant
                .jacobian(black_box(&us[k]), black_box(&theta), &mut j_u, &mut j_theta)
                .unwrap();
            black_box(j_u[0])
        })
    });
    let u_dot = [0.1, 0.2, -0.3, 0.4, 0.5, -0.6, 0.7];
    let theta_dot = [1e-4, 2e-5, -1e-4, 3e-5];
    c.bench_function("beam/ipf_jvp_cold", |b| {
        b.iter(|| {
            k = (k + 1) % us.len();
            plant
                .step_jvp(
                    &[],
                    black_box(&us[k]),
                    black_box(&theta),
                    &[],
                    &u_dot,
                    &theta_dot,
                    &mut [],
                    &mut y,
                )
                .unwrap();
            black_box(y[0])
        })
    });
}

fn bench_paper_loop(c: &mut Criterion) {
    let objective = Objective::from_json(
        r#"{"output_scale": 1000.0, "terms": [
            {"type": "track", "outputs": [6, 7], "reference": [0.01, 0.01], "weight": 1.0},
            {"type": "smooth", "weight": 1e-4},
            {"type": "soft_upper", "outputs": "all", "bound": 0.014, "weight": 1.0}]}"#,
        8,
        7,
    )
    .unwrap();
    let options = MpcOptions {
        horizon: 5,
        solver: MpcSolver::ProjectedAdam,
        max_iterations: 50,
        learning_rate: 1e-2,
        ..MpcOptions::default()
    };
    let mut mpc = Mpc::new(Box::new(ipf()), options, objective).unwrap();
    mpc.set_bounds(&[-4.0; 7], &[4.0; 7], &[0.1; 7]).unwrap();
    let u0 = [2.8, -2.0, 2.0, -1.7, 2.4, -2.1, 1.5];
    let theta_guess = [0.0065, 0.0007, 0.003375, 0.00126];
    c.bench_function("beam/paper_mpc_step_adam50_horizon5", |b| {
        b.iter(|| {
            mpc.reset();
            black_box(
                mpc.solve(&[], black_box(&theta_guess), &u0)
                    .unwrap()
                    .u_apply[0],
            )
        })
    });

    let mut truth = ipf();
    let theta_true = [0.005, 0.001, 0.0045, 0.0009];
    let mut estimator = Estimator::new(
        Box::new(ipf()),
        EstimatorOptions {
            window: 0,
            solver: EstimatorSolver::Adam,
            max_iterations: 50,
            learning_rate: 1e-3,
            output_scale: 1000.0,
            ..EstimatorOptions::default()
        },
    )
    .unwrap();
    estimator
        .set_bounds(&[1e-4, 1e-5, 1e-4, 1e-5], &[0.05, 0.01, 0.05, 0.01])
        .unwrap();
    let scale: Vec<Reparameterization> = theta_guess
        .iter()
        .map(|&g| Reparameterization::Scale(g))
        .collect();
    estimator.set_reparameterization(&scale).unwrap();
    let mut y = [0.0; 8];
    for u in inputs().iter().take(11) {
        truth.step(&[], u, &theta_true, &mut [], &mut y).unwrap();
        estimator.push(&[], u, &y).unwrap();
    }
    c.bench_function("beam/paper_estimation_adam50_window11", |b| {
        b.iter(|| {
            let mut theta = theta_guess;
            estimator.estimate(&mut theta).unwrap();
            black_box(theta[0])
        })
    });
    // The same with the record batch off: one linearised record at a time (the path before it).
    let mut single = Estimator::new(
        Box::new(ipf()),
        EstimatorOptions {
            window: 0,
            solver: EstimatorSolver::Adam,
            max_iterations: 50,
            learning_rate: 1e-3,
            output_scale: 1000.0,
            ..EstimatorOptions::default()
        },
    )
    .unwrap();
    single
        .set_bounds(&[1e-4, 1e-5, 1e-4, 1e-5], &[0.05, 0.01, 0.05, 0.01])
        .unwrap();
    single.set_reparameterization(&scale).unwrap();
    single.set_record_batching(false);
    for u in inputs().iter().take(11) {
        truth.step(&[], u, &theta_true, &mut [], &mut y).unwrap();
        single.push(&[], u, &y).unwrap();
    }
    c.bench_function(
        "beam/paper_estimation_adam50_window11_record_batching_off",
        |b| {
            b.iter(|| {
                let mut theta = theta_guess;
                single.estimate(&mut theta).unwrap();
                black_box(theta[0])
            })
        },
    );
    // The same without record linearisations: every evaluation propagates the beam (the path
    // before them, bit for bit).
    let mut plant = ipf();
    plant.set_record_linearisation(false);
    let mut propagating = Estimator::new(
        Box::new(plant),
        EstimatorOptions {
            window: 0,
            solver: EstimatorSolver::Adam,
            max_iterations: 50,
            learning_rate: 1e-3,
            output_scale: 1000.0,
            ..EstimatorOptions::default()
        },
    )
    .unwrap();
    propagating
        .set_bounds(&[1e-4, 1e-5, 1e-4, 1e-5], &[0.05, 0.01, 0.05, 0.01])
        .unwrap();
    propagating.set_reparameterization(&scale).unwrap();
    for u in inputs().iter().take(11) {
        truth.step(&[], u, &theta_true, &mut [], &mut y).unwrap();
        propagating.push(&[], u, &y).unwrap();
    }
    c.bench_function(
        "beam/paper_estimation_adam50_window11_propagation_only",
        |b| {
            b.iter(|| {
                let mut theta = theta_guess;
                propagating.estimate(&mut theta).unwrap();
                black_box(theta[0])
            })
        },
    );
}

criterion_group!(benches, bench, bench_paper_loop);
criterion_main!(benches);
