//! MPC on the linear plant against closed-form answers: the unconstrained quadratic problem is a
//! least-squares solve, the constrained one an independently solved dense QP.

use crate::common;

use common::{random_linear, Rng};
use diffmpc::control::mpc::{Mpc, MpcOptions, MpcSolver};
use diffmpc::control::objective::Objective;
use diffmpc::control::SolveStatus;
use diffmpc::linear::LinearPlant;
use diffmpc::{Error, Plant};
use nalgebra::{DMatrix, DVector};

/// Prediction matrices of y_{0..N-1} = Φ x0 + Γ U built from A, B, C, D by their definition
/// (independent of the library's rollout): y_k = C A^k x0 + Σ_{j<k} C A^{k-1-j} B u_j + D u_k.
fn prediction(
    plant: &LinearPlant,
    a: &DMatrix<f64>,
    b: &DMatrix<f64>,
    c: &DMatrix<f64>,
    d: &DMatrix<f64>,
    n: usize,
) -> (DMatrix<f64>, DMatrix<f64>) {
    let dims = plant.dims();
    let (nx, nu, ny) = (dims.nx, dims.nu, dims.ny);
    let mut phi = DMatrix::zeros(n * ny, nx);
    let mut gamma = DMatrix::zeros(n * ny, n * nu);
    let mut a_pow = vec![DMatrix::<f64>::identity(nx, nx)];
    for k in 1..n {
        a_pow.push(a * &a_pow[k - 1]);
    }
    for k in 0..n {
        phi.view_mut((k * ny, 0), (ny, nx))
            .copy_from(&(c * &a_pow[k]));
        for j in 0..=k {
            let block = if j == k {
                d.clone()
            } else {
                c * &a_pow[k - 1 - j] * b
            };
            gamma.view_mut((k * ny, j * nu), (ny, nu)).copy_from(&block);
        }
    }
    (phi, gamma)
}

struct Lq {
    plant: LinearPlant,
    x0: Vec<f64>,
    u_prev: Vec<f64>,
    reference: Vec<f64>,
    lambda: f64,
    n: usize,
    hessian: DMatrix<f64>,
    linear: DVector<f64>,
}

/// J = (1/N) Σ_k ‖y_k − r‖² + λ (‖u_0 − u_prev‖² + Σ ‖u_k − u_{k−1}‖²) = ½ Uᵀ H U + fᵀ U + const.
fn lq_problem(seed: u64, nx: usize, nu: usize, ny: usize, n: usize) -> Lq {
    let mut rng = Rng(seed);
    let mut plant = random_linear(&mut rng, nx, nu, ny);
    let x0 = plant.initial_state().unwrap();
    let cfg = matrices(&plant, &mut rng);
    let (phi, gamma) = prediction(&plant, &cfg.0, &cfg.1, &cfg.2, &cfg.3, n);
    let reference = rng.vector(ny, -1.0, 1.0);
    let u_prev = rng.vector(nu, -0.5, 0.5);
    let lambda = 0.05;
    let r = DVector::from_iterator(n * ny, (0..n * ny).map(|i| reference[i % ny]));
    let free = &phi * DVector::from_column_slice(&x0);
    // Differencing matrix S with U ↦ (u_0, u_1 − u_0, ...), and s0 = (u_prev, 0, ...).
    let mut s = DMatrix::<f64>::identity(n * nu, n * nu);
    for i in nu..n * nu {
        s[(i, i - nu)] = -1.0;
    }
    let mut s0 = DVector::zeros(n * nu);
    for j in 0..nu {
        s0[j] = u_prev[j];
    }
    let inv_n = 1.0 / n as f64;
    let hessian = gamma.transpose() * &gamma * (2.0 * inv_n) + s.transpose() * &s * (2.0 * lambda);
    let linear =
        gamma.transpose() * (&free - &r) * (2.0 * inv_n) - s.transpose() * s0 * (2.0 * lambda);
    Lq {
        plant,
        x0,
        u_prev,
        reference,
        lambda,
        n,
        hessian,
        linear,
    }
}

/// A, B, C, D of a plant read back through its JVP (unit directions), so the test's matrices are
/// the plant's own numbers without reaching into private fields.
fn matrices(
    plant: &LinearPlant,
    _rng: &mut Rng,
) -> (DMatrix<f64>, DMatrix<f64>, DMatrix<f64>, DMatrix<f64>) {
    let mut p = plant.clone();
    let dims = p.dims();
    let (nx, nu, ny) = (dims.nx, dims.nu, dims.ny);
    let theta = p.nominal_theta();
    let zeros_th = vec![0.0; dims.ntheta];
    let (mut a, mut b, mut c, mut d) = (
        DMatrix::zeros(nx, nx),
        DMatrix::zeros(nx, nu),
        DMatrix::zeros(ny, nx),
        DMatrix::zeros(ny, nu),
    );
    let (mut xn, mut yd) = (vec![0.0; nx], vec![0.0; ny]);
    let zx = vec![0.0; nx];
    let zu = vec![0.0; nu];
    for j in 0..nx {
        let mut e = vec![0.0; nx];
        e[j] = 1.0;
        p.step_jvp(&zx, &zu, &theta, &e, &zu, &zeros_th, &mut xn, &mut yd)
            .unwrap();
        a.set_column(j, &DVector::from_column_slice(&xn));
        c.set_column(j, &DVector::from_column_slice(&yd));
    }
    for j in 0..nu {
        let mut e = vec![0.0; nu];
        e[j] = 1.0;
        p.step_jvp(&zx, &zu, &theta, &zx, &e, &zeros_th, &mut xn, &mut yd)
            .unwrap();
        b.set_column(j, &DVector::from_column_slice(&xn));
        d.set_column(j, &DVector::from_column_slice(&yd));
    }
    (a, b, c, d)
}

fn objective_json(lq: &Lq) -> String {
    let ny = lq.reference.len();
    let outputs: Vec<String> = (0..ny).map(|i| i.to_string()).collect();
    let reference: Vec<String> = lq.reference.iter().map(|r| format!("{r:e}")).collect();
    format!(
        r#"{{"terms":[{{"type":"track","outputs":[{}],"reference":[{}]}},{{"type":"smooth","weight":{:e}}}]}}"#,
        outputs.join(","),
        reference.join(","),
        lq.lambda
    )
}

fn controller(lq: &Lq, solver: MpcSolver, iterations: usize, lr: f64) -> Mpc {
    let dims = lq.plant.dims();
    let objective = Objective::from_json(&objective_json(lq), dims.ny, dims.nu).unwrap();
    let options = MpcOptions {
        horizon: lq.n,
        solver,
        max_iterations: iterations,
        learning_rate: lr,
        tolerance: 1e-11,
        warm_start: false,
        ..MpcOptions::default()
    };
    Mpc::new(Box::new(lq.plant.clone()), options, objective).unwrap()
}

#[test]
fn unconstrained_quasi_newton_equals_the_least_squares_solution() {
    let lq = lq_problem(21, 3, 2, 2, 6);
    let exact = lq.hessian.clone().cholesky().unwrap().solve(&(-&lq.linear));
    let mut mpc = controller(&lq, MpcSolver::ProjectedQuasiNewton, 300, 0.1);
    let theta = lq.plant.nominal_theta();
    let solution = mpc.solve(&lq.x0, &theta, &lq.u_prev).unwrap();
    let error = mpc
        .plan()
        .iter()
        .zip(exact.iter())
        .map(|(a, b)| (a - b).abs())
        .fold(0.0, f64::max);
    assert!(
        error <= 1e-8,
        "max |u − u*| = {error:e}, status {:?}",
        solution.info
    );
    assert_eq!(
        solution.info.status,
        SolveStatus::Converged,
        "{:?}",
        solution.info
    );
    assert_eq!(solution.u_apply, mpc.plan()[..2].to_vec());
    // Superlinear convergence: far fewer plant evaluations than Adam's hundreds.
    assert!(solution.info.iterations < 60, "{:?}", solution.info);
}

#[test]
fn projected_adam_approaches_the_least_squares_solution() {
    let lq = lq_problem(21, 3, 2, 2, 6);
    let exact = lq.hessian.clone().cholesky().unwrap().solve(&(-&lq.linear));
    let theta = lq.plant.nominal_theta();
    let err = |iterations: usize| {
        let mut mpc = controller(&lq, MpcSolver::ProjectedAdam, iterations, 1e-2);
        mpc.solve(&lq.x0, &theta, &lq.u_prev).unwrap();
        mpc.plan()
            .iter()
            .zip(exact.iter())
            .map(|(a, b)| (a - b).abs())
            .fold(0.0, f64::max)
    };
    let (e50, e3000) = (err(50), err(3000));
    assert!(
        e3000 < 0.05 * e50,
        "Adam error after 50 iterations {e50:e}, after 3000 {e3000:e}"
    );
    assert!(e3000 < 1e-3, "Adam error after 3000 iterations {e3000:e}");
}

/// The constrained optimum by brute force over active sets: for every set of at most n
/// constraints, solve the equality-constrained KKT system and keep the feasible one with
/// non-negative multipliers. Completely independent of the library's active-set QP.
fn brute_force_qp(
    h: &DMatrix<f64>,
    f: &DVector<f64>,
    a: &DMatrix<f64>,
    b: &DVector<f64>,
) -> DVector<f64> {
    let (n, m) = (h.nrows(), a.nrows());
    let mut best: Option<(f64, DVector<f64>)> = None;
    let mut subset = vec![];
    fn visit(
        start: usize,
        m: usize,
        max: usize,
        subset: &mut Vec<usize>,
        out: &mut dyn FnMut(&[usize]),
    ) {
        out(subset);
        if subset.len() == max {
            return;
        }
        for i in start..m {
            subset.push(i);
            visit(i + 1, m, max, subset, out);
            subset.pop();
        }
    }
    visit(0, m, n, &mut subset, &mut |active: &[usize]| {
        let k = active.len();
        let mut kkt = DMatrix::zeros(n + k, n + k);
        kkt.view_mut((0, 0), (n, n)).copy_from(h);
        let mut rhs = DVector::zeros(n + k);
        rhs.rows_mut(0, n).copy_from(&(-f));
        for (w, &i) in active.iter().enumerate() {
            for j in 0..n {
                kkt[(j, n + w)] = -a[(i, j)];
                kkt[(n + w, j)] = a[(i, j)];
            }
            rhs[n + w] = b[i];
        }
        let Some(sol) = kkt.lu().solve(&rhs) else {
            return;
        };
        let x = sol.rows(0, n).into_owned();
        let feasible = (0..m).all(|i| (a.row(i) * &x)[0] >= b[i] - 1e-9);
        let dual_ok = (0..k).all(|w| sol[n + w] >= -1e-9);
        if feasible && dual_ok {
            let value = 0.5 * x.dot(&(h * &x)) + f.dot(&x);
            if best.as_ref().is_none_or(|(v, _)| value < *v - 1e-12) {
                best = Some((value, x));
            }
        }
    });
    best.expect("a convex feasible QP has a KKT point").1
}

#[test]
fn constrained_solution_is_feasible_and_matches_an_independent_qp() {
    // One input, horizon 4: 16 inequality constraints, small enough to enumerate.
    let lq = lq_problem(33, 2, 1, 1, 4);
    let n = lq.n;
    // Bounds cut into the unconstrained optimum so that box and rate limits are both active.
    let unconstrained = lq.hessian.clone().cholesky().unwrap().solve(&(-&lq.linear));
    let size = unconstrained.amax();
    let (u_min, u_max, du) = (-0.6 * size, 0.5 * size, 0.3 * size);
    // Constraint rows a_i U ≥ b_i: box, then rate with u_{-1} = u_prev.
    let mut rows: Vec<(Vec<f64>, f64)> = vec![];
    for k in 0..n {
        let mut e = vec![0.0; n];
        e[k] = 1.0;
        rows.push((e.clone(), u_min));
        rows.push((e.iter().map(|v| -v).collect(), -u_max));
        let mut r = vec![0.0; n];
        r[k] = 1.0;
        let prev = if k == 0 { lq.u_prev[0] } else { 0.0 };
        if k > 0 {
            r[k - 1] = -1.0;
        }
        rows.push((r.clone(), prev - du));
        rows.push((r.iter().map(|v| -v).collect(), -prev - du));
    }
    let a = DMatrix::from_fn(rows.len(), n, |i, j| rows[i].0[j]);
    let b = DVector::from_iterator(rows.len(), rows.iter().map(|r| r.1));
    let exact = brute_force_qp(&lq.hessian, &lq.linear, &a, &b);
    let active = (0..rows.len())
        .filter(|&i| ((a.row(i) * &exact)[0] - b[i]).abs() < 1e-9)
        .count();
    assert!(
        active >= 2,
        "the test must exercise active constraints (unconstrained {unconstrained})"
    );

    let mut mpc = controller(&lq, MpcSolver::ProjectedQuasiNewton, 300, 0.1);
    mpc.set_bounds(&[u_min], &[u_max], &[du]).unwrap();
    let theta = lq.plant.nominal_theta();
    mpc.solve(&lq.x0, &theta, &lq.u_prev).unwrap();
    for (k, (u, e)) in mpc.plan().iter().zip(exact.iter()).enumerate() {
        assert!((u - e).abs() <= 1e-6, "stage {k}: {u} vs QP {e}");
    }
}

#[test]
fn hard_output_limit_by_augmented_lagrangian_matches_an_independent_qp() {
    let lq = lq_problem(33, 2, 1, 1, 4);
    let n = lq.n;
    let dims = lq.plant.dims();
    let (ka, kb, kc, kd) = matrices(&lq.plant, &mut Rng(0));
    let (phi, gamma) = prediction(&lq.plant, &ka, &kb, &kc, &kd, n);
    let free = &phi * DVector::from_column_slice(&lq.x0);
    let unconstrained = lq.hessian.clone().cholesky().unwrap().solve(&(-&lq.linear));
    let y_free = &gamma * &unconstrained + &free;
    // An output limit below the unconstrained optimum's largest output, so it binds.
    let y_limit = y_free.max() - 0.3 * (y_free.max() - y_free.min());
    let (u_min, u_max, du) = (-10.0, 10.0, 10.0);
    // y_k ≤ limit  ⇔  −Γ_k U ≥ −(limit − Φ_k x0); plus loose box/rate rows as in the MPC.
    let mut rows: Vec<(Vec<f64>, f64)> = vec![];
    for k in 0..n {
        rows.push((
            (0..n).map(|j| -gamma[(k, j)]).collect(),
            -(y_limit - free[k]),
        ));
    }
    let a = DMatrix::from_fn(rows.len(), n, |i, j| rows[i].0[j]);
    let b = DVector::from_iterator(rows.len(), rows.iter().map(|r| r.1));
    let exact = brute_force_qp(&lq.hessian, &lq.linear, &a, &b);
    assert!(
        (&gamma * &exact + &free).max() > y_limit - 1e-9,
        "the limit must bind"
    );

    let base = objective_json(&lq);
    let json = format!(
        r#"{},{{"type":"hard_upper","outputs":[0],"bound":{y_limit:e}}}]}}"#,
        base.strip_suffix("]}").unwrap()
    );
    let objective = Objective::from_json(&json, dims.ny, dims.nu).unwrap();
    let options = MpcOptions {
        horizon: n,
        solver: MpcSolver::ProjectedQuasiNewton,
        max_iterations: 200,
        learning_rate: 0.1,
        tolerance: 1e-11,
        constraint_tolerance: 1e-9,
        warm_start: false,
        ..MpcOptions::default()
    };
    let mut mpc = Mpc::new(Box::new(lq.plant.clone()), options, objective).unwrap();
    mpc.set_bounds(&[u_min], &[u_max], &[du]).unwrap();
    let solution = mpc
        .solve(&lq.x0, &lq.plant.nominal_theta(), &lq.u_prev)
        .unwrap();
    assert_eq!(
        solution.info.status,
        SolveStatus::Converged,
        "{:?}",
        solution.info
    );
    assert!(
        solution.info.optimality <= 1e-9,
        "violation {}",
        solution.info.optimality
    );
    for (k, (u, e)) in mpc.plan().iter().zip(exact.iter()).enumerate() {
        assert!((u - e).abs() <= 1e-6, "stage {k}: {u} vs QP {e}");
    }
}

#[test]
fn every_applied_input_is_feasible_in_closed_loop_for_every_solver() {
    let lq = lq_problem(44, 3, 2, 2, 5);
    let (u_min, u_max, du) = ([-0.3, -0.2], [0.25, 0.3], [0.05, 0.08]);
    for solver in [
        MpcSolver::ProjectedAdam,
        MpcSolver::AdamBacktracking,
        MpcSolver::ProjectedQuasiNewton,
    ] {
        let mut mpc = controller(&lq, solver, 60, 0.02);
        mpc.set_bounds(&u_min, &u_max, &du).unwrap();
        let mut plant = lq.plant.clone();
        let theta = plant.nominal_theta();
        let mut x = lq.x0.clone();
        let mut u_prev = vec![0.0, 0.0];
        for t in 0..10 {
            let s = mpc.solve(&x, &theta, &u_prev).unwrap();
            let plan = mpc.plan();
            for k in 0..lq.n {
                for j in 0..2 {
                    let v = plan[k * 2 + j];
                    let prev = if k == 0 {
                        u_prev[j]
                    } else {
                        plan[(k - 1) * 2 + j]
                    };
                    assert!(
                        v >= u_min[j] - 1e-12 && v <= u_max[j] + 1e-12,
                        "{solver:?} t={t} k={k}"
                    );
                    assert!(
                        (v - prev).abs() <= du[j] + 1e-12,
                        "{solver:?} t={t} k={k}: rate {}",
                        v - prev
                    );
                }
            }
            let mut x_next = vec![0.0; 3];
            let mut y = vec![0.0; 2];
            plant
                .step(&x, &s.u_apply, &theta, &mut x_next, &mut y)
                .unwrap();
            x = x_next;
            u_prev = s.u_apply;
        }
    }
}

#[test]
fn bad_inputs_are_typed_errors() {
    let lq = lq_problem(55, 3, 2, 2, 4);
    let theta = lq.plant.nominal_theta();
    let mut mpc = controller(&lq, MpcSolver::ProjectedAdam, 5, 0.01);
    let e = mpc.solve(&lq.x0[..2], &theta, &lq.u_prev).unwrap_err();
    assert!(
        matches!(e, Error::LengthMismatch(_))
            && e.to_string().contains("x_hat has 2 values, expected 3"),
        "{e}"
    );
    let e = mpc.solve(&lq.x0, &theta, &[f64::NAN, 0.0]).unwrap_err();
    assert!(
        matches!(e, Error::NonFinite(_)) && e.to_string().contains("u_prev[0] is NaN"),
        "{e}"
    );
    let e = mpc
        .set_bounds(&[1.0, 0.0], &[0.0, 1.0], &[0.1, 0.1])
        .unwrap_err();
    assert!(
        matches!(e, Error::InvalidArgument(_)) && e.to_string().contains("inverted"),
        "{e}"
    );
    let e = mpc
        .set_bounds(&[-1.0, -1.0], &[1.0, 1.0], &[0.1, -0.1])
        .unwrap_err();
    assert!(
        matches!(e, Error::InvalidArgument(_)) && e.to_string().contains("du_max -0.1 < 0"),
        "{e}"
    );
    let e = mpc
        .set_bounds(&[-1.0], &[1.0, 1.0], &[0.1, 0.1])
        .unwrap_err();
    assert!(matches!(e, Error::LengthMismatch(_)), "{e}");
    mpc.set_bounds(&[-1.0, -1.0], &[1.0, 1.0], &[0.1, 0.1])
        .unwrap();
    let e = mpc.solve(&lq.x0, &theta, &[3.0, 0.0]).unwrap_err();
    assert!(e.to_string().contains("no feasible plan"), "{e}");
    let dims = lq.plant.dims();
    let objective = Objective::from_json(&objective_json(&lq), dims.ny, dims.nu).unwrap();
    let options = MpcOptions {
        horizon: 0,
        ..MpcOptions::default()
    };
    let e = Mpc::new(Box::new(lq.plant.clone()), options, objective)
        .err()
        .unwrap();
    assert!(
        matches!(e, Error::InvalidArgument(_)) && e.to_string().contains("horizon must be ≥ 1"),
        "{e}"
    );
    let e = mpc.set_learning_rates(&[0.1, 0.0]).unwrap_err();
    assert!(e.to_string().contains("learning rate of input 1"), "{e}");
}
