//! What every solve promises, for every solver: `final_loss` is the loss of the returned plan or
//! estimate (re-evaluated, bit for bit), the MPC's `predicted_outputs` are the rollout of the
//! returned plan (bit for bit), and a time limit ends the solve with `TimeLimit` and a feasible
//! best iterate (a deliberately slow plant makes the limit bite).

use crate::common;

use std::time::{Duration, Instant};

use common::{random_linear, Rng};
use diffmpc::control::estimation::{Estimator, EstimatorOptions, EstimatorSolver};
use diffmpc::control::mpc::{Mpc, MpcOptions, MpcSolver};
use diffmpc::control::objective::Objective;
use diffmpc::control::SolveStatus;
use diffmpc::core::rollout::rollout;
use diffmpc::linear::LinearPlant;
use diffmpc::{Dims, Plant, Result};

const SOLVERS: [MpcSolver; 3] = [
    MpcSolver::ProjectedAdam,
    MpcSolver::AdamBacktracking,
    MpcSolver::ProjectedQuasiNewton,
];

fn plant() -> LinearPlant {
    random_linear(&mut Rng(7), 3, 2, 2)
}

fn objective(hard: bool) -> Objective {
    let hard_term = if hard {
        r#",{"type":"hard_upper","outputs":[0],"bound":0.2}"#
    } else {
        ""
    };
    let json = format!(
        r#"{{"terms":[{{"type":"track","outputs":[0,1],"reference":[0.5,-0.4]}},{{"type":"smooth","weight":0.05}}{hard_term}]}}"#
    );
    Objective::from_json(&json, 2, 2).unwrap()
}

/// The MPC's predicted outputs after a solve are the bits of rolling its returned plan out
/// again on `plant` from (x0, θ).
fn assert_predicted_outputs_are_the_plans_rollout(
    mpc: &Mpc,
    plant: &mut dyn Plant,
    x0: &[f64],
    theta: &[f64],
    what: &str,
) {
    let predicted = mpc
        .predicted_outputs()
        .unwrap_or_else(|| panic!("{what}: no predicted outputs after a solve"));
    let again = rollout(plant, x0, mpc.plan(), theta).unwrap().y;
    let bits = |v: &[f64]| v.iter().map(|x| x.to_bits()).collect::<Vec<_>>();
    assert_eq!(bits(predicted), bits(&again), "{what}");
}

fn controller(plant: Box<dyn Plant>, solver: MpcSolver, hard: bool, options: MpcOptions) -> Mpc {
    let options = MpcOptions {
        horizon: 6,
        solver,
        learning_rate: 0.05,
        ..options
    };
    let mut mpc = Mpc::new(plant, options, objective(hard)).unwrap();
    mpc.set_bounds(&[-0.6, -0.6], &[0.6, 0.6], &[0.25, 0.25])
        .unwrap();
    mpc
}

#[test]
fn final_loss_is_the_loss_of_the_returned_plan_for_every_mpc_solver() {
    let p = plant();
    let x0 = p.clone().initial_state().unwrap();
    let theta = p.nominal_theta();
    let u_prev = [0.1, -0.1];
    for hard in [false, true] {
        for solver in SOLVERS {
            let mut mpc = controller(Box::new(p.clone()), solver, hard, MpcOptions::default());
            // Two solves: the second starts from the shifted plan (warm start).
            for _ in 0..2 {
                let solution = mpc.solve(&x0, &theta, &u_prev).unwrap();
                let what = format!("{solver:?} (hard constraints: {hard})");
                assert_predicted_outputs_are_the_plans_rollout(
                    &mpc,
                    &mut p.clone(),
                    &x0,
                    &theta,
                    &what,
                );
                let plan = mpc.plan().to_vec();
                let mut gradient = vec![0.0; plan.len()];
                let again = mpc
                    .loss_and_gradient(&x0, &theta, &u_prev, &plan, &mut gradient)
                    .unwrap();
                assert_eq!(
                    solution.info.final_loss.to_bits(),
                    again.to_bits(),
                    "{solver:?} (hard constraints: {hard}): reported {} but the plan scores {again}",
                    solution.info.final_loss
                );
            }
        }
    }
}

fn estimator(solver: EstimatorSolver, options: EstimatorOptions) -> Estimator {
    let mut truth = plant();
    let theta_true: Vec<f64> = truth
        .nominal_theta()
        .iter()
        .map(|t| t * 1.1 + 0.05)
        .collect();
    let mut est = Estimator::new(
        Box::new(plant()),
        EstimatorOptions {
            solver,
            max_iterations: 40,
            learning_rate: 0.02,
            ..options
        },
    )
    .unwrap();
    let mut rng = Rng(3);
    let (mut x_next, mut y) = (vec![0.0; 3], vec![0.0; 2]);
    for _ in 0..8 {
        let x = rng.vector(3, -1.0, 1.0);
        let u = rng.vector(2, -1.0, 1.0);
        truth
            .step(&x, &u, &theta_true, &mut x_next, &mut y)
            .unwrap();
        est.push(&x, &u, &y).unwrap();
    }
    est
}

#[test]
fn final_loss_is_the_loss_of_the_returned_estimate_for_every_estimator_solver() {
    for solver in [
        EstimatorSolver::Adam,
        EstimatorSolver::GradientDescent,
        EstimatorSolver::LevenbergMarquardt,
    ] {
        for prior in [false, true] {
            let mut est = estimator(solver, EstimatorOptions::default());
            let mut theta = plant().nominal_theta();
            if prior {
                est.set_prior(&theta.clone(), 0.3).unwrap();
            }
            est.set_bounds(&vec![-0.7; theta.len()], &vec![0.7; theta.len()])
                .unwrap();
            let info = est.estimate(&mut theta).unwrap();
            let again = est.loss(&theta).unwrap();
            assert_eq!(
                info.final_loss.to_bits(),
                again.to_bits(),
                "{solver:?} (prior: {prior}): reported {} but the estimate scores {again}",
                info.final_loss
            );
        }
    }
}

/// The linear plant, sleeping in every step: a simulator slower than the time limit.
#[derive(Clone)]
struct SlowPlant {
    inner: LinearPlant,
    delay: Duration,
}

impl Plant for SlowPlant {
    fn kind(&self) -> &'static str {
        "slow linear"
    }
    fn dims(&self) -> Dims {
        self.inner.dims()
    }
    fn nominal_input(&self) -> Vec<f64> {
        self.inner.nominal_input()
    }
    fn nominal_theta(&self) -> Vec<f64> {
        self.inner.nominal_theta()
    }
    fn initial_state(&mut self) -> Result<Vec<f64>> {
        self.inner.initial_state()
    }
    fn step(
        &mut self,
        x: &[f64],
        u: &[f64],
        theta: &[f64],
        x_next: &mut [f64],
        y: &mut [f64],
    ) -> Result<()> {
        std::thread::sleep(self.delay);
        self.inner.step(x, u, theta, x_next, y)
    }
    fn step_vjp(
        &mut self,
        x: &[f64],
        u: &[f64],
        theta: &[f64],
        x_next_bar: &[f64],
        y_bar: &[f64],
        x_bar: &mut [f64],
        u_bar: &mut [f64],
        theta_bar: &mut [f64],
    ) -> Result<()> {
        self.inner
            .step_vjp(x, u, theta, x_next_bar, y_bar, x_bar, u_bar, theta_bar)
    }
    fn clone_box(&self) -> Box<dyn Plant> {
        Box::new(self.clone())
    }
}

fn slow(delay_ms: u64) -> SlowPlant {
    SlowPlant {
        inner: plant(),
        delay: Duration::from_millis(delay_ms),
    }
}

#[test]
fn a_time_limit_stops_every_mpc_solver_with_a_feasible_plan_and_its_own_loss() {
    // 6 stages × 5 ms: ≥ 30 ms per rollout, so 0.15 s allows a handful of the 1000 iterations.
    let limit = 0.15;
    let p = slow(5);
    let x0 = p.inner.clone().initial_state().unwrap();
    let theta = p.nominal_theta();
    let u_prev = [0.1, -0.1];
    for hard in [false, true] {
        for solver in SOLVERS {
            let options = MpcOptions {
                max_iterations: 1000,
                tolerance: 0.0,
                time_limit_s: Some(limit),
                ..MpcOptions::default()
            };
            let mut mpc = controller(Box::new(p.clone()), solver, hard, options);
            let started = Instant::now();
            let solution = mpc.solve(&x0, &theta, &u_prev).unwrap();
            let wall = started.elapsed().as_secs_f64();
            let info = &solution.info;
            assert_eq!(info.status, SolveStatus::TimeLimit, "{solver:?}: {info:?}");
            // The best iterate, not the last one evaluated: still its own rollout.
            assert_predicted_outputs_are_the_plans_rollout(
                &mpc,
                &mut p.inner.clone(),
                &x0,
                &theta,
                &format!("{solver:?} at the time limit (hard constraints: {hard})"),
            );
            assert!(info.iterations < 1000, "{info:?}");
            // Overrun: at most one trial or gradient evaluation plus the final re-evaluations (a
            // few rollouts of ~35 ms on a loaded machine).
            assert!(wall < limit + 0.6, "{solver:?} took {wall} s");
            // Feasible: box and rate limits hold to round-off.
            let plan = mpc.plan().to_vec();
            let mut previous = u_prev.to_vec();
            for stage in plan.chunks(2) {
                for j in 0..2 {
                    assert!(stage[j].abs() <= 0.6 + 1e-12, "{solver:?}: {plan:?}");
                    assert!((stage[j] - previous[j]).abs() <= 0.25 + 1e-12, "{plan:?}");
                }
                previous = stage.to_vec();
            }
            let mut gradient = vec![0.0; plan.len()];
            let again = mpc
                .loss_and_gradient(&x0, &theta, &u_prev, &plan, &mut gradient)
                .unwrap();
            assert_eq!(info.final_loss.to_bits(), again.to_bits(), "{solver:?}");
            // Best feasible iterate: no worse than the first one evaluated (with hard constraints
            // the history holds augmented losses, which J need not stay below).
            let first = mpc.loss_history()[0];
            assert!(
                hard || info.final_loss <= first,
                "{solver:?}: {info:?} vs {first}"
            );
        }
    }
}

#[test]
fn a_time_limit_stops_every_estimator_solver_inside_the_box() {
    let limit = 0.1;
    for solver in [
        EstimatorSolver::Adam,
        EstimatorSolver::GradientDescent,
        EstimatorSolver::LevenbergMarquardt,
    ] {
        let options = EstimatorOptions {
            tolerance: 0.0,
            time_limit_s: Some(limit),
            ..EstimatorOptions::default()
        };
        let mut est = estimator(solver, options);
        // The records are in; from here every step sleeps 5 ms (8 records: ≥ 40 ms a pass).
        let mut slow_est = Estimator::new(
            Box::new(slow(5)),
            EstimatorOptions {
                solver,
                max_iterations: 1000,
                learning_rate: 0.02,
                tolerance: 0.0,
                time_limit_s: Some(limit),
                ..EstimatorOptions::default()
            },
        )
        .unwrap();
        let mut rng = Rng(3);
        let mut truth = plant();
        let theta_true: Vec<f64> = truth.nominal_theta().iter().map(|t| t * 1.1).collect();
        let (mut x_next, mut y) = (vec![0.0; 3], vec![0.0; 2]);
        for _ in 0..8 {
            let x = rng.vector(3, -1.0, 1.0);
            let u = rng.vector(2, -1.0, 1.0);
            truth
                .step(&x, &u, &theta_true, &mut x_next, &mut y)
                .unwrap();
            slow_est.push(&x, &u, &y).unwrap();
        }
        let n = theta_true.len();
        slow_est.set_bounds(&vec![-0.7; n], &vec![0.7; n]).unwrap();
        let mut theta = plant().nominal_theta();
        let started = Instant::now();
        let info = slow_est.estimate(&mut theta).unwrap();
        let wall = started.elapsed().as_secs_f64();
        assert_eq!(info.status, SolveStatus::TimeLimit, "{solver:?}: {info:?}");
        assert!(info.iterations < 1000, "{info:?}");
        assert!(wall < limit + 0.6, "{solver:?} took {wall} s");
        assert!(theta.iter().all(|t| t.abs() <= 0.7), "{theta:?}");
        assert_eq!(
            info.final_loss.to_bits(),
            slow_est.loss(&theta).unwrap().to_bits()
        );
        // The same data without the limit runs to its iteration limit.
        let mut theta_free = plant().nominal_theta();
        let free = est.estimate(&mut theta_free).unwrap();
        assert_ne!(free.status, SolveStatus::TimeLimit);
    }
}

#[test]
fn time_limits_must_be_positive() {
    for bad in [0.0, -1.0, f64::NAN] {
        let options = MpcOptions {
            time_limit_s: Some(bad),
            ..MpcOptions::default()
        };
        assert!(options.validate().is_err(), "{bad}");
        let options = EstimatorOptions {
            time_limit_s: Some(bad),
            ..EstimatorOptions::default()
        };
        assert!(Estimator::new(Box::new(plant()), options).is_err(), "{bad}");
    }
    let unlimited = MpcOptions {
        time_limit_s: Some(f64::INFINITY),
        ..MpcOptions::default()
    };
    assert!(unlimited.validate().is_ok());
}

#[test]
fn the_progress_callback_counts_gradient_evaluations_and_can_cancel_a_solve() {
    use std::sync::{Arc, Mutex};
    let p = plant();
    let x0 = p.clone().initial_state().unwrap();
    let theta = p.nominal_theta();
    let options = MpcOptions {
        max_iterations: 7,
        tolerance: 0.0,
        ..MpcOptions::default()
    };
    // Projected Adam takes one gradient per iteration: the fractions are exactly k / 7.
    let mut mpc = controller(
        Box::new(p.clone()),
        MpcSolver::ProjectedAdam,
        false,
        options.clone(),
    );
    let seen = Arc::new(Mutex::new(Vec::new()));
    let sink = seen.clone();
    mpc.set_progress(Some(Arc::new(move |f: f64| {
        sink.lock().unwrap().push(f);
        true
    })));
    let solution = mpc.solve(&x0, &theta, &[0.1, -0.1]).unwrap();
    let fractions = seen.lock().unwrap().clone();
    assert_eq!(fractions.len(), solution.info.gradient_evaluations);
    let want: Vec<f64> = (1..=fractions.len())
        .map(|k| (k as f64 / 7.0).min(1.0))
        .collect();
    assert_eq!(fractions, want);
    assert!(
        fractions.len() >= 7,
        "{} gradient evaluations",
        fractions.len()
    );
    // Cancelling at the third report ends every solver's solve with Cancelled.
    for solver in SOLVERS {
        let mut mpc = controller(Box::new(p.clone()), solver, true, options.clone());
        let calls = Arc::new(Mutex::new(0usize));
        let count = calls.clone();
        mpc.set_progress(Some(Arc::new(move |_| {
            let mut n = count.lock().unwrap();
            *n += 1;
            *n < 3
        })));
        match mpc.solve(&x0, &theta, &[0.1, -0.1]) {
            Err(diffmpc::Error::Cancelled(message)) => {
                assert!(message.contains("progress callback"), "{message}")
            }
            other => panic!("{solver:?}: expected Cancelled, got {other:?}"),
        }
        assert_eq!(*calls.lock().unwrap(), 3, "{solver:?}");
        // Removed, the next solve runs to its end.
        mpc.set_progress(None);
        mpc.solve(&x0, &theta, &[0.1, -0.1]).unwrap();
    }
}
