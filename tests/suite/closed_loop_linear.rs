//! The decoupled closed loop on the linear plant: the controller drives the output to the
//! reference while the estimator finds the mismatched output gain.

use diffmpc::control::closed_loop::{ClosedLoop, ClosedLoopOptions};
use diffmpc::control::estimation::{Estimator, EstimatorOptions, EstimatorSolver};
use diffmpc::control::mpc::{Mpc, MpcOptions, MpcSolver};
use diffmpc::control::objective::Objective;
use diffmpc::linear::LinearPlant;

/// A 2-state plant whose output gain C.0.0 and feedthrough D.0.0 are unknown.
fn plant() -> LinearPlant {
    LinearPlant::new(
        vec![0.8, 0.2, -0.1, 0.7],
        vec![0.5, 0.0, 0.1, 0.4],
        vec![1.0, 0.3],
        vec![0.05, 0.0],
        2,
        2,
        1,
        &["C.0.0", "D.0.0"],
    )
    .unwrap()
    .with_initial_state(vec![0.4, -0.3])
}

fn run(noise: f64) -> (Vec<diffmpc::control::closed_loop::StepRecord>, Vec<f64>) {
    let theta_true = [1.3, 0.12];
    let theta_guess = [0.8, 0.0];
    let objective = r#"{"terms":[{"type":"track","outputs":[0],"reference":[0.5]},{"type":"smooth","weight":1e-3}]}"#;
    let options = MpcOptions {
        horizon: 6,
        solver: MpcSolver::ProjectedQuasiNewton,
        max_iterations: 100,
        tolerance: 1e-10,
        ..MpcOptions::default()
    };
    let mut mpc = Mpc::new(
        Box::new(plant()),
        options,
        Objective::from_json(objective, 1, 2).unwrap(),
    )
    .unwrap();
    mpc.set_bounds(&[-1.0, -1.0], &[1.0, 1.0], &[0.2, 0.2])
        .unwrap();
    let estimator = Estimator::new(
        Box::new(plant()),
        EstimatorOptions {
            solver: EstimatorSolver::LevenbergMarquardt,
            window: 0,
            max_iterations: 20,
            ..EstimatorOptions::default()
        },
    )
    .unwrap();
    let mut lp = ClosedLoop::new(
        Box::new(plant()),
        &theta_true,
        mpc,
        estimator,
        &theta_guess,
        &[0.0, 0.0],
        ClosedLoopOptions {
            estimate_every: 2,
            noise_std: if noise > 0.0 { vec![noise] } else { vec![] },
            seed: 3,
        },
    )
    .unwrap();
    (lp.run(30).unwrap(), theta_true.to_vec())
}

#[test]
fn noise_free_loop_identifies_theta_and_tracks_the_reference() {
    let (records, theta_true) = run(0.0);
    assert_eq!(records.len(), 30);
    // Estimation runs after steps 1, 3, 5, ...: the first update already has 2 records × 1 output
    // for 2 parameters, an exactly determined fit.
    assert!(records[0].estimation.is_none() && records[1].estimation.is_some());
    let last = records.last().unwrap();
    for (a, b) in last.theta_after.iter().zip(&theta_true) {
        assert!((a - b).abs() < 1e-9, "theta {:?}", last.theta_after);
    }
    // With the right model the output settles on the reference.
    let y_end = last.y_true[0];
    assert!((y_end - 0.5).abs() < 1e-3, "final y {y_end}");
    for r in &records {
        assert!(r.time_mpc_s >= 0.0 && !r.mpc_loss_history.is_empty());
    }
}

#[test]
fn noisy_measurements_are_reproducible_from_the_seed_and_still_converge() {
    let (a, theta_true) = run(1e-3);
    let (b, _) = run(1e-3);
    assert_eq!(
        a.last().unwrap().theta_after,
        b.last().unwrap().theta_after,
        "same seed, same run"
    );
    assert_ne!(a[3].y_measured, a[3].y_true);
    let theta = &a.last().unwrap().theta_after;
    // 30 records with σ = 1e-3: the estimate is within a few 1e-3 of the truth.
    assert!(
        theta
            .iter()
            .zip(&theta_true)
            .all(|(x, y)| (x - y).abs() < 2e-2),
        "{theta:?}"
    );
}
