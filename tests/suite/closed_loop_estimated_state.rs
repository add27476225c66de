//! The closed loop on an estimated state (issue 10, paper §III-E/F) on the linear plant, where
//! every answer is known: the MPC plans from the MHE's x̂ and never reads the true state; once the
//! window determines the state, the loop's inputs are the ones the same controller would choose
//! from the true state; and the coupled MHE's θ̂ is the θ the next solve plans with.

use diffmpc::control::closed_loop::{ClosedLoop, ClosedLoopOptions, StepRecord};
use diffmpc::control::estimation::{Estimator, EstimatorOptions, EstimatorSolver};
use diffmpc::control::mhe::{Mhe, MheOptions, MheSolver};
use diffmpc::control::mpc::{Mpc, MpcOptions, MpcSolver};
use diffmpc::control::objective::Objective;
use diffmpc::linear::LinearPlant;

const THETA_TRUE: f64 = 1.3;
const X0_TRUE: [f64; 2] = [0.4, -0.3];
const OBJECTIVE: &str = r#"{"terms":[{"type":"track","outputs":[0],"reference":[0.5]},{"type":"smooth","weight":1e-3}]}"#;

/// Two states, two inputs, one output y = θ x₀ + 0.3 x₁ + 0.05 u₀, θ = C.0.0: one output cannot
/// give the state from a single record, two records can.
fn plant(x0: [f64; 2]) -> LinearPlant {
    LinearPlant::new(
        vec![0.8, 0.2, -0.1, 0.7],
        vec![0.5, 0.0, 0.1, 0.4],
        vec![THETA_TRUE, 0.3],
        vec![0.05, 0.0],
        2,
        2,
        1,
        &["C.0.0"],
    )
    .unwrap()
    .with_initial_state(x0.to_vec())
}

fn mpc_options() -> MpcOptions {
    MpcOptions {
        horizon: 6,
        solver: MpcSolver::ProjectedQuasiNewton,
        max_iterations: 200,
        tolerance: 1e-12,
        ..MpcOptions::default()
    }
}

fn controller() -> Mpc {
    let mut mpc = Mpc::new(
        Box::new(plant([0.0, 0.0])),
        mpc_options(),
        Objective::from_json(OBJECTIVE, 1, 2).unwrap(),
    )
    .unwrap();
    mpc.set_bounds(&[-1.0, -1.0], &[1.0, 1.0], &[0.2, 0.2])
        .unwrap();
    mpc
}

/// The loop on the true plant, θ̂ = `theta_guess`, planning from an MHE whose prior is x̄ = 0 (the
/// true start is X0_TRUE) with a negligible arrival weight: noise-free records determine the
/// window's states exactly once it holds two.
fn estimated_loop(coupled: bool, theta_guess: f64, estimate_every: usize) -> ClosedLoop {
    let estimator = Estimator::new(
        Box::new(plant([0.0, 0.0])),
        EstimatorOptions {
            solver: EstimatorSolver::LevenbergMarquardt,
            window: 4,
            max_iterations: 30,
            ..EstimatorOptions::default()
        },
    )
    .unwrap();
    let mhe = Mhe::new(
        Box::new(plant([0.0, 0.0])),
        MheOptions {
            window: 4,
            solver: MheSolver::LevenbergMarquardt,
            max_iterations: 50,
            tolerance: 1e-15,
            arrival_weight: 1e-12,
            estimate_theta: coupled,
            ..MheOptions::default()
        },
    )
    .unwrap();
    ClosedLoop::new(
        Box::new(plant(X0_TRUE)),
        &[THETA_TRUE],
        controller(),
        estimator,
        &[theta_guess],
        &[0.0, 0.0],
        ClosedLoopOptions {
            estimate_every,
            ..ClosedLoopOptions::default()
        },
    )
    .unwrap()
    .with_state_estimator(mhe)
    .unwrap()
}

fn max_abs_diff(a: &[f64], b: &[f64]) -> f64 {
    a.iter()
        .zip(b)
        .map(|(p, q)| (p - q).abs())
        .fold(0.0, f64::max)
}

/// The plan the loop's controller, in the state it is in now (its warm start), would make if it
/// planned from `x` instead: a copy restored from its snapshot.
fn plan_from(lp: &ClosedLoop, x: &[f64], theta: &[f64], u_prev: &[f64]) -> Vec<f64> {
    let mut twin = controller();
    twin.restore(&lp.mpc().save()).unwrap();
    twin.solve(x, theta, u_prev).unwrap();
    twin.plan().to_vec()
}

#[test]
fn the_decoupled_loop_plans_from_the_estimate_and_matches_planning_from_the_true_state() {
    let mut lp = estimated_loop(false, THETA_TRUE, 0);
    let mut u_prev = vec![0.0, 0.0];
    let mut records: Vec<StepRecord> = Vec::new();
    for t in 0..12 {
        let x_hat = lp.state_used().to_vec();
        let x_true = lp.state().to_vec();
        // The controller is given x̂, never x: the first solve plans from the prior x̄ = 0.
        if t == 0 {
            assert_eq!(x_hat, vec![0.0, 0.0]);
        }
        let from_truth = plan_from(&lp, &x_true, &[THETA_TRUE], &u_prev);
        let record = lp.step().unwrap();
        assert_eq!(record.x_used, x_hat, "step {t}: x_used is the estimate");
        assert_eq!(record.x_true, x_true);
        let info = record
            .state_estimation
            .as_ref()
            .expect("an MHE solve per step");
        assert!(info.iterations >= 1);
        // After the solve, x̂ is the MHE's x̂_{t|t}, the state the next solve plans from.
        assert_eq!(
            lp.state_used(),
            lp.state_estimator().unwrap().state_estimate()
        );
        let error = max_abs_diff(lp.state_used(), lp.state());
        if t >= 1 {
            // Two noise-free records determine the state.
            assert!(error < 1e-9, "step {t}: |x̂ − x| = {error:e}");
        }
        assert_eq!(&record.u[..], &lp.mpc().plan()[..2]);
        let gap = max_abs_diff(lp.mpc().plan(), &from_truth);
        match t {
            // Planned from x̄ = 0 against the true (0.4, −0.3): a different plan (its first
            // input sits on the rate limit either way).
            0 => assert!(gap > 1e-3, "step 0 plans from the prior, gap {gap:e}"),
            // x̂ from one record: one output for two states.
            1 => {}
            // From an exact estimate the same controller makes the same plan.
            _ => assert!(gap < 1e-7, "step {t}: |plan(x̂) − plan(x)| = {gap:e}"),
        }
        u_prev.clone_from(&record.u);
        records.push(record);
    }
    // And the loop does its job from the estimate: y tracks 0.5.
    let last = records.last().unwrap();
    assert!(
        (last.y_true[0] - 0.5).abs() < 1e-3,
        "y = {}",
        last.y_true[0]
    );
    // θ known and no parameter estimation: θ̂ never moves.
    assert!(records.iter().all(|r| r.theta_used == vec![THETA_TRUE]));
}

#[test]
fn the_coupled_loop_estimates_state_and_theta_and_plans_with_both() {
    let theta_guess = 0.8;
    let mut lp = estimated_loop(true, theta_guess, 0);
    let mut theta_before = vec![theta_guess];
    for t in 0..12 {
        let record = lp.step().unwrap();
        // The solve plans with the θ̂ the last MHE solve left, and the MHE's new θ̂ is the loop's.
        assert_eq!(record.theta_used, theta_before, "step {t}");
        let mhe = lp.state_estimator().unwrap();
        assert_eq!(record.theta_after, mhe.theta_estimate(), "step {t}");
        assert_eq!(lp.theta_hat(), mhe.theta_estimate());
        theta_before.clone_from(&record.theta_after);
        if t >= 3 {
            // Three outputs for three unknowns (two states and θ) are enough once u varies;
            // from the fourth record on the window holds more.
            let theta_error = (record.theta_after[0] - THETA_TRUE).abs();
            let state_error = max_abs_diff(lp.state_used(), lp.state());
            assert!(
                theta_error < 1e-8 && state_error < 1e-8,
                "step {t}: |θ̂ − θ| = {theta_error:e}, |x̂ − x| = {state_error:e}"
            );
        }
        if t == 11 {
            assert!(
                (record.y_true[0] - 0.5).abs() < 1e-3,
                "y = {}",
                record.y_true[0]
            );
        }
    }
}

/// The decoupled scheme (§III-E): MHE every step with the θ̂ it is given, θ every M = 2 steps by
/// the parameter estimator over its last 4 records (x̂, u, y). Each estimate is biased by the
/// other's error, so the pair converges only linearly — by a factor of 0.42–0.56 per 8 updates, against
/// the coupled MHE's exact answer from the fourth step. The test holds it to that contraction.
#[test]
fn the_decoupled_scheme_estimates_theta_every_m_steps_and_converges_linearly() {
    // θ̂ starts 40 % off.
    let mut lp = estimated_loop(false, 0.8, 2);
    let records = lp.run(200).unwrap();
    let mut errors = Vec::new();
    for (t, r) in records.iter().enumerate() {
        assert_eq!(r.estimation.is_some(), t % 2 == 1, "step {t}");
        if t > 0 {
            assert_eq!(r.theta_used, records[t - 1].theta_after, "step {t}");
        }
        if r.estimation.is_some() {
            errors.push((r.theta_after[0] - THETA_TRUE).abs());
        }
    }
    // From the second update on, every update is closer to the truth, and every 8 updates cut
    // the error to below 0.6 of it (measured 0.42–0.56).
    for k in 2..errors.len() {
        assert!(
            errors[k] < errors[k - 1],
            "update {k}: {:?}",
            &errors[k - 1..=k]
        );
    }
    for k in 2..errors.len() - 8 {
        assert!(
            errors[k + 8] < 0.6 * errors[k],
            "updates {k}..{}: {:e} → {:e}",
            k + 8,
            errors[k],
            errors[k + 8]
        );
    }
    let state_error = max_abs_diff(lp.state_used(), lp.state());
    assert!(
        errors[errors.len() - 1] < 1e-4 && state_error < 1e-5,
        "after 200 steps: |θ̂ − θ| = {:e}, |x̂ − x| = {state_error:e}",
        errors[errors.len() - 1]
    );
    let last = records.last().unwrap();
    assert!(
        (last.y_true[0] - 0.5).abs() < 1e-3,
        "y = {}",
        last.y_true[0]
    );
}
