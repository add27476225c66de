//! `MpcOptions::warm_start_moments`: an Adam controller that carries its moments from one solve
//! into the next continues one Adam run (bit for bit), plans continuously where the restarted
//! one jumps by 2 · rate, survives save/restore, and is refused where it means nothing.

use crate::common::{random_linear, Rng};
use diffmpc::control::mpc::{Mpc, MpcOptions, MpcSolver};
use diffmpc::control::objective::Objective;
use diffmpc::linear::LinearPlant;
use diffmpc::optim::adam::{Adam, AdamParameters};
use diffmpc::{Error, Plant};

const NX: usize = 3;
const NU: usize = 2;
const NY: usize = 2;

struct Setup {
    plant: LinearPlant,
    x0: Vec<f64>,
    theta: Vec<f64>,
    u_prev: Vec<f64>,
    objective: String,
}

fn setup(seed: u64) -> Setup {
    let mut rng = Rng(seed);
    let mut plant = random_linear(&mut rng, NX, NU, NY);
    let x0 = plant.initial_state().unwrap();
    let theta = plant.nominal_theta();
    let reference = rng.vector(NY, -1.0, 1.0);
    let u_prev = rng.vector(NU, -0.5, 0.5);
    let objective = format!(
        r#"{{"terms":[{{"type":"track","outputs":[0,1],"reference":[{:e},{:e}]}},{{"type":"smooth","weight":0.05}}]}}"#,
        reference[0], reference[1]
    );
    Setup {
        plant,
        x0,
        theta,
        u_prev,
        objective,
    }
}

fn controller(s: &Setup, solver: MpcSolver, horizon: usize, iterations: usize, carry: bool) -> Mpc {
    let objective = Objective::from_json(&s.objective, NY, NU).unwrap();
    let options = MpcOptions {
        horizon,
        solver,
        max_iterations: iterations,
        learning_rate: 1e-2,
        tolerance: 0.0,
        warm_start_moments: carry,
        ..MpcOptions::default()
    };
    Mpc::new(Box::new(s.plant.clone()), options, objective).unwrap()
}

/// With horizon 1 the receding-horizon shift leaves the plan (and the moments) where they are,
/// so two solves of k iterations from the same state are one Adam run of 2k: the same floating-
/// point operations in the same order. A restarted controller's two solves are not.
#[test]
fn two_carried_solves_are_one_adam_run_bit_for_bit() {
    let s = setup(11);
    let (x, th, u) = (&s.x0, &s.theta, &s.u_prev);
    let mut carried = controller(&s, MpcSolver::ProjectedAdam, 1, 7, true);
    carried.solve(x, th, u).unwrap();
    let (_, _, steps) = carried.moments().unwrap();
    assert_eq!(steps, 7);
    carried.solve(x, th, u).unwrap();
    assert_eq!(carried.moments().unwrap().2, 14);
    let mut long = controller(&s, MpcSolver::ProjectedAdam, 1, 14, false);
    long.solve(x, th, u).unwrap();
    assert_eq!(carried.plan(), long.plan());
    assert!(long.moments().is_none());

    let mut restarted = controller(&s, MpcSolver::ProjectedAdam, 1, 7, false);
    restarted.solve(x, th, u).unwrap();
    restarted.solve(x, th, u).unwrap();
    let gap = (restarted.plan()[0] - long.plan()[0]).abs();
    assert!(gap > 1e-4, "a restart should change the run, gap {gap:e}");

    // Adam with backtracking counts its first evaluation as an iteration, so k steps are k + 1
    // iterations, and two carried solves of k + 1 are one run of 2k + 1.
    let mut carried = controller(&s, MpcSolver::AdamBacktracking, 1, 6, true);
    carried.solve(x, th, u).unwrap();
    carried.solve(x, th, u).unwrap();
    assert_eq!(carried.moments().unwrap().2, 10);
    let mut long = controller(&s, MpcSolver::AdamBacktracking, 1, 11, false);
    long.solve(x, th, u).unwrap();
    assert_eq!(carried.plan(), long.plan());
}

/// The gradient at the warm start is linear in the state (a linear plant, a quadratic J), so
/// two states 2e-6 / |∂g₀/∂x| apart put its first component at +1e-6 and −1e-6. A restarted
/// Adam's first step is −rate · g/(|g| + ε) ≈ ∓rate there: the two plans differ by ≈ 2 · rate
/// in that input. The carried run divides by √v̂ of the gradients already seen, and its plans
/// differ by about as much as the states do.
#[test]
fn a_carried_run_plans_continuously_where_a_restarted_one_jumps() {
    let s = setup(5);
    let (th, u) = (&s.theta, &s.u_prev);
    let rate = 1e-2;
    let mut spread = Vec::new();
    for carry in [false, true] {
        // One Adam step per solve, as a controller with a small budget per cycle; 40 solves from
        // the same state bring the plan near that state's optimum.
        let mut first = controller(&s, MpcSolver::ProjectedAdam, 3, 1, carry);
        for _ in 0..40 {
            first.solve(&s.x0, th, u).unwrap();
        }
        let blob = first.save();
        // The warm start of the next solve: the plan shifted by one stage.
        let plan = first.plan();
        let mut start = plan[NU..].to_vec();
        start.extend_from_slice(&plan[2 * NU..]);
        let mut g = vec![0.0; start.len()];
        let mut gradient_at = |mpc: &mut Mpc, x: &[f64]| {
            mpc.loss_and_gradient(x, th, u, &start, &mut g).unwrap();
            g[0]
        };
        let g0 = gradient_at(&mut first, &s.x0);
        let mut x1 = s.x0.clone();
        x1[0] += 1.0;
        let slope = gradient_at(&mut first, &x1) - g0;
        assert!(
            slope.abs() > 1e-3,
            "∂g₀/∂x₀ = {slope:e} is too small to aim with"
        );
        let mut plans = Vec::new();
        let mut states = Vec::new();
        for target in [1e-6, -1e-6] {
            let mut x = s.x0.clone();
            x[0] += (target - g0) / slope;
            let aimed = gradient_at(&mut first, &x);
            assert!(
                (aimed - target).abs() < 1e-9,
                "aimed at {target:e}, got {aimed:e}"
            );
            // A twin in the first controller's state (plan and, carried, moments).
            let mut twin = controller(&s, MpcSolver::ProjectedAdam, 3, 1, carry);
            twin.restore(&blob).unwrap();
            plans.push(twin.solve(&x, th, u).unwrap().u_apply);
            states.push(x);
        }
        let jump = (plans[0][0] - plans[1][0]).abs();
        let moved = (states[0][0] - states[1][0]).abs();
        spread.push((jump, moved));
    }
    let (restarted, moved) = spread[0];
    assert!(
        restarted > rate,
        "the restarted plans should jump by ≈ 2·rate, {restarted:e} for states {moved:e} apart"
    );
    let (carried, moved) = spread[1];
    assert!(
        carried < 10.0 * moved && carried < 1e-3 * rate,
        "the carried plans moved {carried:e} for states {moved:e} apart"
    );
}

#[test]
fn moments_are_saved_restored_and_dropped_with_the_plan() {
    let s = setup(23);
    let (x, th, u) = (&s.x0, &s.theta, &s.u_prev);
    let mut a = controller(&s, MpcSolver::ProjectedAdam, 4, 9, true);
    a.solve(x, th, u).unwrap();
    let blob = a.save();
    let mut b = controller(&s, MpcSolver::ProjectedAdam, 4, 9, true);
    b.restore(&blob).unwrap();
    assert_eq!(a.moments(), b.moments());
    let mut x_next = x.clone();
    x_next[1] -= 0.3;
    let (sa, sb) = (
        a.solve(&x_next, th, u).unwrap(),
        b.solve(&x_next, th, u).unwrap(),
    );
    assert_eq!(sa.u_apply, sb.u_apply);
    assert_eq!(a.plan(), b.plan());
    assert_eq!(a.moments().unwrap().2, 18);

    // reset and set_plan start Adam afresh: the next solve is a restarted controller's.
    let mut fresh = controller(&s, MpcSolver::ProjectedAdam, 4, 9, false);
    fresh.set_plan(a.plan()).unwrap();
    let plan = a.plan().to_vec();
    a.set_plan(&plan).unwrap();
    assert!(a.moments().is_none());
    assert_eq!(
        a.solve(x, th, u).unwrap().u_apply,
        fresh.solve(x, th, u).unwrap().u_apply
    );
    a.reset();
    fresh.reset();
    assert!(a.moments().is_none());
    assert_eq!(
        a.solve(x, th, u).unwrap().u_apply,
        fresh.solve(x, th, u).unwrap().u_apply
    );
    // A blob without moments (saved before any solve) restores to none.
    let empty = controller(&s, MpcSolver::ProjectedAdam, 4, 9, true).save();
    a.restore(&empty).unwrap();
    assert!(a.moments().is_none() && !a.has_plan());
}

#[test]
fn carried_moments_without_adam_or_without_a_warm_start_are_refused() {
    let s = setup(3);
    let objective = || Objective::from_json(&s.objective, NY, NU).unwrap();
    let refused = |options: MpcOptions, expected: &str| match Mpc::new(
        Box::new(s.plant.clone()),
        options,
        objective(),
    ) {
        Err(Error::InvalidArgument(m)) => assert!(m.contains(expected), "{m}"),
        Err(e) => panic!("expected an invalid argument, got {e}"),
        Ok(_) => panic!("expected \"{expected}\" to be refused"),
    };
    refused(
        MpcOptions {
            solver: MpcSolver::ProjectedQuasiNewton,
            warm_start_moments: true,
            ..MpcOptions::default()
        },
        "projected_quasi_newton solver has none",
    );
    refused(
        MpcOptions {
            warm_start: false,
            warm_start_moments: true,
            ..MpcOptions::default()
        },
        "needs warm_start",
    );
}

/// The shift moves block k + 1's moments to block k and repeats the last block, as the plan's.
#[test]
fn the_moments_shift_with_the_plan() {
    let parameters = AdamParameters::default();
    let m: Vec<f64> = (0..6).map(|i| i as f64).collect();
    let v: Vec<f64> = (0..6).map(|i| 10.0 + i as f64).collect();
    let mut adam = Adam::from_state(parameters, m, v, 4).unwrap();
    adam.shift(2);
    let (m, v, t) = adam.state();
    assert_eq!(m, [2.0, 3.0, 4.0, 5.0, 4.0, 5.0]);
    assert_eq!(v, [12.0, 13.0, 14.0, 15.0, 14.0, 15.0]);
    assert_eq!(t, 4);
    // One block: nothing to shift.
    let mut one = Adam::from_state(parameters, vec![1.0, 2.0], vec![3.0, 4.0], 1).unwrap();
    one.shift(2);
    assert_eq!(one.state().0, [1.0, 2.0]);
    for (m, v) in [
        (vec![1.0], vec![-1.0]),
        (vec![f64::NAN], vec![1.0]),
        (vec![1.0, 2.0], vec![1.0]),
    ] {
        assert!(Adam::from_state(parameters, m, v, 1).is_err());
    }
}
