//! Framework hot paths on the linear plant: a rollout with its gradient, and one MPC solve per solver.

use criterion::{black_box, criterion_group, criterion_main, Criterion};
use diffmpc::control::mpc::{Mpc, MpcOptions, MpcSolver};
use diffmpc::control::objective::Objective;
use diffmpc::core::checkpoint::MemoryBudget;
use diffmpc::core::rollout::rollout_vjp;
use diffmpc::linear::LinearPlant;
use diffmpc::Plant;

fn plant() -> LinearPlant {
    // A 4-state, 2-input, 2-output lightly damped system.
    let a = vec![
        0.95, 0.1, 0.0, 0.0, -0.1, 0.95, 0.0, 0.0, 0.0, 0.0, 0.9, 0.2, 0.0, 0.0, -0.2, 0.9,
    ];
    let b = vec![0.0, 0.0, 0.1, 0.0, 0.0, 0.0, 0.0, 0.1];
    let c = vec![1.0, 0.0, 0.0, 0.0, 0.0, 0.0, 1.0, 0.0];
    let d = vec![0.0; 4];
    LinearPlant::new(a, b, c, d, 4, 2, 2, &["A.0.1", "B.1.0"])
        .unwrap()
        .with_initial_state(vec![1.0, 0.0, -1.0, 0.5])
}

fn bench_gradient(c: &mut Criterion) {
    let mut p = plant();
    let x0 = p.initial_state().unwrap();
    let theta = p.nominal_theta();
    for n in [20usize, 1000] {
        let u: Vec<f64> = (0..2 * n).map(|i| (i as f64 * 0.37).sin()).collect();
        let y_bar: Vec<f64> = (0..2 * n).map(|i| (i as f64 * 0.11).cos()).collect();
        for (name, budget) in [
            ("store_all", MemoryBudget::StoreAll),
            ("sqrt_checkpoints", MemoryBudget::Auto),
        ] {
            c.bench_function(&format!("linear rollout+gradient n={n} {name}"), |b| {
                b.iter(|| {
                    rollout_vjp(&mut p, &x0, &u, &theta, black_box(&y_bar), None, budget).unwrap()
                })
            });
        }
    }
}

fn bench_mpc(c: &mut Criterion) {
    let objective = r#"{"terms":[{"type":"track","outputs":[0,1],"reference":[0.2,-0.1]},
                       {"type":"smooth","weight":1e-2}]}"#;
    for (name, solver, iterations) in [
        ("projected_adam 50 it", MpcSolver::ProjectedAdam, 50),
        ("adam_backtracking 50 it", MpcSolver::AdamBacktracking, 50),
        (
            "projected_quasi_newton",
            MpcSolver::ProjectedQuasiNewton,
            100,
        ),
    ] {
        let mut p = plant();
        let x0 = p.initial_state().unwrap();
        let theta = p.nominal_theta();
        let options = MpcOptions {
            horizon: 10,
            solver,
            max_iterations: iterations,
            learning_rate: 0.05,
            warm_start: false,
            tolerance: 1e-9,
            ..MpcOptions::default()
        };
        let mut mpc = Mpc::new(
            Box::new(p.clone()),
            options,
            Objective::from_json(objective, 2, 2).unwrap(),
        )
        .unwrap();
        mpc.set_bounds(&[-1.0, -1.0], &[1.0, 1.0], &[0.2, 0.2])
            .unwrap();
        c.bench_function(&format!("linear mpc solve N=10 {name}"), |b| {
            b.iter(|| mpc.solve(&x0, &theta, black_box(&[0.0, 0.0])).unwrap())
        });
    }
}

/// The SQP under an input-only linear constraint coupling the two inputs of every stage
/// (u_k0 − u_k1 ≤ 0.05; it shapes the iterates but, as the line printed before the run says, binds
/// at no stage of the solution to 1e-6): polytope rows held exactly since the SQP takes them into
/// its QP; an augmented Lagrangian of outer SQP solves before.
fn bench_mpc_input_constraint(c: &mut Criterion) {
    let objective = r#"{"terms":[{"type":"track","outputs":[0,1],"reference":[0.2,-0.1]},
                       {"type":"smooth","weight":1e-2}],
                       "constraints":[{"a_u":[1,-1],"upper":0.05}]}"#;
    let mut p = plant();
    let x0 = p.initial_state().unwrap();
    let theta = p.nominal_theta();
    let options = MpcOptions {
        horizon: 10,
        solver: MpcSolver::ProjectedQuasiNewton,
        max_iterations: 100,
        learning_rate: 0.05,
        warm_start: false,
        tolerance: 1e-9,
        ..MpcOptions::default()
    };
    let mut mpc = Mpc::new(
        Box::new(p.clone()),
        options,
        Objective::from_json(objective, 2, 2).unwrap(),
    )
    .unwrap();
    mpc.set_bounds(&[-1.0, -1.0], &[1.0, 1.0], &[0.2, 0.2])
        .unwrap();
    let s = mpc.solve(&x0, &theta, &[0.0, 0.0]).unwrap();
    let binding = mpc
        .plan()
        .chunks(2)
        .filter(|u| (u[0] - u[1] - 0.05).abs() < 1e-6)
        .count();
    eprintln!(
        "input-constrained sqp: {:?}, iterations {}, loss evaluations {}, violation {:e}, \
         {binding} of 10 stages binding",
        s.info.status, s.info.iterations, s.info.loss_evaluations, s.info.max_constraint_violation
    );
    c.bench_function(
        "linear mpc solve N=10 projected_quasi_newton input-only constraint",
        |b| b.iter(|| mpc.solve(&x0, &theta, black_box(&[0.0, 0.0])).unwrap()),
    );
}

criterion_group!(
    benches,
    bench_gradient,
    bench_mpc,
    bench_mpc_input_constraint
);
criterion_main!(benches);
